"""Reference problems for the tests: thesis data, exact linear solutions, manufactured BVPs."""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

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


def van_der_pol_cycle(mu: float) -> dict:
    """Period and amplitudes of van der Pol's limit cycle from a long DOP853 simulation at
    rtol = atol = 1e-13: the period from successive upward crossings of x = 0 (dense output and
    brentq), each amplitude as the largest |state| over the last period (dense output and a bounded
    scalar optimizer)."""
    from scipy.optimize import minimize_scalar

    def f(t, y):
        return [y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]]

    rough = 6.3 + 1.7 * mu  # above the period for every mu here
    # From (2, 0), next to the cycle: the transient decays like the non-trivial multiplier per
    # period (0.04 at mu = 0.5, below 1e-7 from mu = 2); the settledness is checked below.
    periods = 10 if mu < 1 else 2
    settle = solve_ivp(f, (0.0, periods * rough), [2.0, 0.0], method="DOP853", rtol=1e-13, atol=1e-13)
    run = solve_ivp(f, (0.0, 3.5 * rough), settle.y[:, -1], method="DOP853", rtol=1e-13, atol=1e-13,
                    dense_output=True)
    x = run.y[0]
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    times = np.array([brentq(lambda s: run.sol(s)[0], run.t[j], run.t[j + 1], xtol=1e-15, rtol=1e-15) for j in up])
    spacing = np.diff(times)
    assert len(spacing) >= 2 and abs(spacing[-1] - spacing[-2]) < 1e-12 * spacing[-1]  # settled
    grid = np.linspace(times[-2], times[-1], 20001)
    values = np.abs(run.sol(grid))
    amplitude = {}
    for k, state in enumerate(("x", "v")):
        j = int(np.argmax(values[k]))
        found = minimize_scalar(lambda s: -abs(run.sol(s)[k]), bounds=(grid[max(j - 1, 0)], grid[min(j + 1, 20000)]),
                                method="bounded", options={"xatol": 1e-14})
        amplitude[state] = max(float(-found.fun), float(values[k, j]))
    return {"period": float(spacing[-1]), "amplitude": amplitude}
