"""N-DOF chain of masses with cubic springs, nonlinear dampers and self-excited forces.

Element i joins mass i-1 (mass 0 is the ground) to mass i, with ``dx = x_i - x_{i-1}`` and
``dv = v_i - v_{i-1}``; it carries the force ``k_i*dx + k3_i*dx^3 + c_i*dv + c3_i*dv*dx^2``.
Mass i also feels the self-excited force ``F_i = alpha_i*x_i + beta_i*v_i + gamma_i*x_i^2*v_i``
and, optionally, an input force ``u_i``:

    m_i * dv_i/dt = F_i + u_i - e_i + e_{i+1}

For two masses this is the thesis's system (3.13)-(3.16) term by term.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from ..errors import InputError
from .ode import Model

ELEMENT_PARAMS = ("m", "k", "k3", "c", "c3", "alpha", "beta", "gamma")
# Units of the per-element parameters as axis labels print them (c3 multiplies dv·dx², gamma x²·v).
UNITS = {"m": "kg", "k": "N/m", "k3": "N/m³", "c": "N·s/m", "c3": "N·s/m³", "alpha": "N/m", "beta": "N·s/m",
         "gamma": "N·s/m³"}


def _per_mass(name: str, value, n_dof: int | None) -> list[float]:
    if value is None:
        value = 0.0
    if np.isscalar(value):
        if n_dof is None:
            raise InputError(f"`{name}` must be a list with one entry per mass")
        return [value] * n_dof
    values = list(value)
    if n_dof is not None and len(values) != n_dof:
        raise InputError(f"`{name}` must have {n_dof} entries (one per mass, as `m`), got {len(values)}")
    return values


# Building is linear in N (benchmarks/bench_build.py); beyond this a model is no use on one machine.
MAX_MASSES = 10_000


def chain(
    m: Sequence[float],
    k: Sequence[float] | float,
    k3: Sequence[float] | float = 0.0,
    c: Sequence[float] | float = 0.0,
    c3: Sequence[float] | float = 0.0,
    alpha: Sequence[float] | float = 0.0,
    beta: Sequence[float] | float = 0.0,
    gamma: Sequence[float] | float = 0.0,
    *,
    inputs: bool | Sequence[int] = False,
    name: str | None = None,
) -> Model:
    """Build the N-DOF chain model (N = ``len(m)``).

    Parameters
    ----------
    m : sequence of float
        Masses in kg, one per mass; its length sets N. Must be positive.
    k, k3 : sequence of float or float
        Linear (N/m) and cubic (N/m^3) spring coefficients of elements 1..N.
    c, c3 : sequence of float or float
        Linear (Ns/m) and nonlinear (Ns/m^3) damper coefficients of elements 1..N.
    alpha, beta, gamma : sequence of float or float
        Self-excited force coefficients per mass (N/m, Ns/m, Ns/m^3).
    inputs : bool or sequence of int
        ``True`` adds an input force ``u1..uN`` on every mass; a sequence of 1-based mass indices
        adds them on those masses only.

    Returns
    -------
    Model
        States ``x1, v1, ..., xN, vN`` (aliases ``y1..y2N``), parameters ``m[i]``, ``k[i]``, ...
    """
    masses = _per_mass("m", m, None)
    n_dof = len(masses)
    if n_dof < 1:
        raise InputError("`m` must list at least one mass")
    if n_dof > MAX_MASSES:
        raise InputError(f"a chain of at most {MAX_MASSES} masses can be built (1.1 s and 162 MB at 10 000), got "
                         f"{n_dof}; what limits N further is the solve, measured on a 2-core machine at 107 s and "
                         "2.3 GB for N = 100, 86 s and 7.9 GB for N = 200, over 200 s and 5.9 GB for N = 500 "
                         "(docs/benchmarks.md)")
    values = {"m": masses}
    for key, value in (("k", k), ("k3", k3), ("c", c), ("c3", c3), ("alpha", alpha), ("beta", beta), ("gamma", gamma)):
        values[key] = _per_mass(key, value, n_dof)
    params = {}
    for key in ELEMENT_PARAMS:
        for i, value in enumerate(values[key], start=1):
            params[f"{key}[{i}]"] = value
    for i, mass in enumerate(masses, start=1):
        if not isinstance(mass, (int, float, np.floating, np.integer)) or isinstance(mass, bool):
            raise InputError(f"`m[{i}]` must be a number, got {mass!r}")
        if not mass > 0:
            raise InputError(f"`m[{i}]` must be a positive mass in kg, got {mass}")

    if inputs is True:
        actuated = list(range(1, n_dof + 1))
    elif inputs is False or inputs is None:
        actuated = []
    else:
        actuated = list(inputs)
        wrong = [i for i in actuated if isinstance(i, bool) or not isinstance(i, (int, np.integer))]
        if wrong:
            raise InputError(f"`inputs` must be mass numbers (integers 1..{n_dof}), got {wrong}")
        bad = [i for i in actuated if not 1 <= i <= n_dof]
        if bad:
            raise InputError(f"`inputs` must name masses 1..{n_dof}, got {bad}")
    input_names = [f"u{i}" for i in actuated]

    states = []
    for i in range(1, n_dof + 1):
        states += [f"x{i}", f"v{i}"]

    def rhs(t, y, p, u):
        # Whole-vector operations: the same expressions as the equations above, element by
        # element, built in a few CasADi calls instead of ~30 per mass (seconds for 10 000 masses).
        def per_mass(key):  # parameters are ordered key by key, masses 1..N within each key
            start = ELEMENT_PARAMS.index(key) * n_dof
            return p.vector[start:start + n_dof]

        Y = ca.reshape(y.vector, 2, n_dof)
        x, v = Y[0, :].T, Y[1, :].T
        dx = x - ca.vertcat(ca.SX(1, 1), x[:-1, :])
        dv = v - ca.vertcat(ca.SX(1, 1), v[:-1, :])
        forces = per_mass("k") * dx + per_mass("k3") * dx**3 + per_mass("c") * dv + per_mass("c3") * dv * dx**2
        self_excited = per_mass("alpha") * x + per_mass("beta") * v + per_mass("gamma") * x**2 * v
        drive = ca.SX(n_dof, 1)
        for j, i in enumerate(actuated):
            drive[i - 1] = u.vector[j]
        acceleration = (self_excited + drive - forces + ca.vertcat(forces[1:, :], ca.SX(1, 1))) / per_mass("m")
        return ca.reshape(ca.horzcat(v, acceleration).T, 2 * n_dof, 1)

    units = {}
    for i in range(1, n_dof + 1):
        units[f"x{i}"] = "m"
        units[f"v{i}"] = "m/s"
        for key, unit in UNITS.items():
            units[f"{key}[{i}]"] = unit
    units.update({name: "N" for name in input_names})
    return Model(
        states,
        rhs,
        params,
        input_names,
        name=name or f"chain{n_dof}",
        pairs=[(f"x{i}", f"v{i}") for i in range(1, n_dof + 1)],
        aliases={f"y{j + 1}": s for j, s in enumerate(states)},
        units=units,
        positive=[f"m[{i}]" for i in range(1, n_dof + 1)],
    )
