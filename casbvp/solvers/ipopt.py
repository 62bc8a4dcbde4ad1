"""The multiple-shooting residual as NLP constraints for IPOPT.

Feasibility form (default): ``min 0 s.t. r(z) = 0`` -- a square system, so IPOPT's steps are
Newton steps on the constraints with its filter line search; the Hessian does not change them and
a limited-memory approximation is used.  Least-squares form: ``min ½‖W r(z)‖²`` without
constraints.  Optional bounds on named states at every node.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import InputError
from ..solution import Status
from .newton import NewtonResult

_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Feasible_Point_Found"}


def ipopt(tr, z0: np.ndarray, *, tol: float = 1e-9, max_iter: int = 50, verbose: int = 0,
          objective: str = "feasibility", bounds=None, ipopt_options=None) -> NewtonResult:
    """Solve the transcription with ``nlpsol('ipopt')``.

    Parameters
    ----------
    objective : {"feasibility", "least-squares"}
    bounds : mapping of state name -> (lower, upper), optional
        Bounds on that state at every node (``None`` for an open side).
    ipopt_options : mapping, optional
        Passed to IPOPT as ``ipopt.<key>`` (e.g. ``{"tol": 1e-12}``); reported with the result.
    """
    if objective not in ("feasibility", "least-squares"):
        raise InputError(f"`objective` must be 'feasibility' or 'least-squares', got {objective!r}")
    n, M = tr.n, tr.M
    z = ca.MX.sym("z", tr.size)
    Y = ca.reshape(z[: n * (M + 1)], n, M + 1)
    pu = z[n * (M + 1):]
    q = ca.MX(ca.DM(tr.q_base))
    if tr.n_unknowns:
        q = ca.vertcat(*[pu[list(tr.unknown_index).index(i)] if i in tr.unknown_index else q[i] for i in range(q.numel())])
    end = tr.flow.symbolic_flow_map(Y[:, :-1], ca.DM(tr.t_nodes[None, :-1]), q)
    n_p = len(tr.bvp.model.param_names)
    g_bc = tr._bc(Y[:, 0], Y[:, -1], q[:n_p])[0]
    r = ca.vertcat(ca.vec(end - Y[:, 1:]), g_bc)
    w = ca.DM(tr.weights(z0))
    options = {"ipopt.print_level": 5 if verbose else 0, "print_time": False, "ipopt.sb": "yes",
               "ipopt.max_iter": int(max_iter), "ipopt.hessian_approximation": "limited-memory",
               "error_on_fail": False}
    backend = {"tol": tol * 1e-2, "constr_viol_tol": tol * 1e-2}
    backend.update(dict(ipopt_options or {}))
    for key, value in backend.items():
        options[f"ipopt.{key}"] = value
    if objective == "feasibility":
        nlp = {"x": z, "f": 0, "g": r}
        lbg = ubg = np.zeros(tr.size)
    else:
        nlp = {"x": z, "f": 0.5 * ca.sumsqr(w * r)}
        lbg = ubg = np.zeros(0)
    lbx = -np.inf * np.ones(tr.size)
    ubx = np.inf * np.ones(tr.size)
    for name, (lower, upper) in dict(bounds or {}).items():
        i = tr.bvp.model.state_index(name)
        rows = i + n * np.arange(M + 1)
        lbx[rows] = -np.inf if lower is None else float(lower)
        ubx[rows] = np.inf if upper is None else float(upper)
    solver = ca.nlpsol("casbvp_ipopt", "ipopt", nlp, options)
    out = solver(x0=z0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    z_out = np.array(out["x"]).reshape(-1)
    backend_status = str(stats.get("return_status", "unknown"))
    iterations = int(stats.get("iter_count", 0))
    detail = f"IPOPT: {backend_status}"
    if not np.all(np.isfinite(z_out)):
        status = Status.NON_FINITE
    elif backend_status in _SUCCESS:
        status = Status.SOLVED
    elif backend_status == "Maximum_Iterations_Exceeded":
        status = Status.MAX_ITERATIONS
    else:
        status = Status.BACKEND_FAILED
    result = NewtonResult(z_out, status, iterations, detail, [])
    result.backend = {"return_status": backend_status, "options": {k: _plain(v) for k, v in backend.items()},
                      "objective": objective}
    return result


def _plain(value):
    return value if isinstance(value, (int, float, str, bool)) and not (isinstance(value, float) and math.isnan(value)) else str(value)
