"""Reference problems for the tests: thesis data, exact linear solutions, manufactured BVPs."""

from __future__ import annotations

import numpy as np
import scipy.linalg

import casbvp

# Thesis Table 10 (damped 2-DOF), data sets 1 and 2.
TABLE10 = {
    1: dict(m=[100.0, 100.0], k=[100.0, 100.0], k3=[0.30, 0.30], c=[0.03, 30.0], c3=[0.003, 0.003],
            alpha=[0.20, 0.25], beta=[0.10, 0.20], gamma=[0.001, 0.002]),
    2: dict(m=[100.0, 1000.0], k=[1000.0, 1000.0], k3=[-0.30, -0.30], c=[0.03, 30.0], c3=[-0.003, -0.003],
            alpha=[0.15, 0.20], beta=[0.15, 0.25], gamma=[0.015, 0.025]),
}
# Thesis Table 12 (damped 3-DOF).
TABLE12 = dict(m=[100.0, 100.0, 100.0], k=[100.0, 100.0, 100.0], k3=[0.30, 0.30, 0.30], c=[0.03, 10.0, 30.0],
               c3=[0.003, 0.003, 0.003], alpha=[0.20, 0.25, 0.23], beta=[0.10, 0.20, 0.15],
               gamma=[0.001, 0.002, 0.025])
# Table 8 combinations: which nonlinear elements are kept.
COMBINATIONS = {1: (False, False), 2: (False, True), 3: (True, False), 4: (True, True)}  # (k3, c3)
# Table 2 cases: which self-excited coefficients are kept.
CASES = {"a": ("alpha",), "b": ("beta",), "c": ("alpha", "beta"), "d": ("alpha", "beta", "gamma")}


def thesis_chain(data: dict, combination: int, case: str) -> casbvp.Model:
    """The chain of a thesis data set with the elements of a Table 8 combination and Table 2 case."""
    keep_k3, keep_c3 = COMBINATIONS[combination]
    zeros = [0.0] * len(data["m"])
    kwargs = dict(m=data["m"], k=data["k"], c=data["c"],
                  k3=data["k3"] if keep_k3 else zeros, c3=data["c3"] if keep_c3 else zeros)
    for name in ("alpha", "beta", "gamma"):
        kwargs[name] = data[name] if name in CASES[case] else zeros
    return casbvp.chain(**kwargs)


def thesis_pattern(n_states: int) -> tuple[np.ndarray, np.ndarray]:
    """Tables 3, 9, 11: displacements at a, velocities at b."""
    A = np.zeros((n_states, n_states))
    B = np.zeros((n_states, n_states))
    for j in range(n_states):
        (A if j % 2 == 0 else B)[j, j] = 1.0
    return A, B


def exact_linear(model: casbvp.Model, params: np.ndarray, A, B, C, a: float, b: float):
    """Exact solution of a linear autonomous BVP: y(a) from (A + B·e^{J(b-a)}) y(a) = C."""
    J = model.jacobian(a, np.zeros(model.n_states), params)
    ya = np.linalg.solve(A + B @ scipy.linalg.expm(J * (b - a)), C)
    return lambda t: np.column_stack([scipy.linalg.expm(J * (ti - a)) @ ya for ti in np.atleast_1d(t)])


def manufactured(model, ya, a, b, at_a, *, integrator="rk4", step=None, segments=None, rtol=None, atol=None):
    """A BVP whose exact (discrete) solution is the IVP from ``ya``: the states listed in ``at_a``
    are fixed at a, the others at b, both read off the IVP integrated with the given integrator."""
    ivp = casbvp.simulate(model, ya, (a, b), integrator=integrator, step=step, segments=segments, rtol=rtol, atol=atol)
    assert ivp.success
    yb = ivp.y_b
    values_a = {s: float(ya[model.states.index(s)]) for s in at_a}
    values_b = {s: float(yb[i]) for i, s in enumerate(model.states) if s not in at_a}
    bvp = casbvp.BVP(model, (a, b), casbvp.LinearBC.from_values(model, values_a, values_b))
    return bvp, ivp
