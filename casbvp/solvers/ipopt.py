"""The multiple-shooting residual as NLP constraints for IPOPT.

Feasibility form (default): ``min 0 s.t. r(z) = 0`` -- a square system, so IPOPT's steps are
Newton steps on the constraints with its filter line search; the Hessian does not change them and
a limited-memory approximation is used.  Least-squares form: ``min ½‖e‖² s.t. W r(z) = e`` with
the exact Hessian.  Optional bounds on named states at every node.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .._time_limit import left
from ..errors import InputError
from ..solution import Status
from .newton import NewtonResult

_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Feasible_Point_Found"}


def ipopt(tr, z0: np.ndarray, *, tol: float = 1e-9, max_iter: int = 50, verbose: int = 0,
          objective: str = "feasibility", bounds=None, ipopt_options=None,
          deadline: float | None = None) -> NewtonResult:
    """Solve the transcription with ``nlpsol('ipopt')``.

    Parameters
    ----------
    objective : {"feasibility", "least-squares"}
    bounds : mapping of state name -> (lower, upper), optional
        Bounds on that state at every node (``None`` for an open side).
    ipopt_options : mapping, optional
        Passed to IPOPT as ``ipopt.<key>`` (e.g. ``{"tol": 1e-12}``); reported with the result.
    deadline : float, optional
        ``time.perf_counter()`` value: what is left of it becomes IPOPT's ``max_wall_time``, which
        IPOPT checks between its iterations (status ``TIME_LIMIT`` when it stops there).
    """
    if objective not in ("feasibility", "least-squares"):
        raise InputError(f"`objective` must be 'feasibility' or 'least-squares', got {objective!r}")
    # The least-squares form needs the exact Hessian (with a limited-memory one IPOPT crawls:
    # 300 iterations did not reach 1e-2 on a thesis case that takes 4 exact ones), hence second
    # derivatives, which only the AD graph has -- not the compiled residual.
    least_squares = objective == "least-squares"
    residual_function, compile_report = _residual_function(tr, compiled=not least_squares)
    r = residual_function(ca.MX.sym("z", tr.size), ca.DM(tr.q_base))
    z = ca.symvar(r)[0]
    w = ca.DM(tr.weights(z0))
    options = {"ipopt.print_level": 5 if verbose else 0, "print_time": False, "ipopt.sb": "yes",
               "ipopt.max_iter": int(max_iter),
               "ipopt.hessian_approximation": "exact" if least_squares else "limited-memory",
               "error_on_fail": False,
               # NaN in a trial point is part of IPOPT's line search (it backs off); the outcome is reported.
               "show_eval_warnings": False}
    backend = {"tol": tol * 1e-2, "constr_viol_tol": tol * 1e-2}
    backend.update(dict(ipopt_options or {}))
    for key, value in backend.items():
        options[f"ipopt.{key}"] = value
    if deadline is not None:
        options["ipopt.max_wall_time"] = left(deadline)
    lbg = ubg = np.zeros(tr.size)
    x0 = np.asarray(z0, dtype=float)
    if objective == "feasibility":
        nlp = {"x": z, "f": 0, "g": r}
    else:
        # min ½‖e‖² s.t. W r(z) = e: the objective's Hessian is exact (the identity on e), and the
        # constraint Jacobian [W J, -I] keeps the steps Newton-like on the residual.
        e = ca.MX.sym("e", tr.size)
        nlp = {"x": ca.vertcat(z, e), "f": 0.5 * ca.sumsqr(e), "g": w * r - e}
        x0 = np.concatenate([x0, np.array(w).reshape(-1) * tr.residual(x0)])
    n, M = tr.n, tr.M
    lbx = -np.inf * np.ones(x0.size)
    ubx = np.inf * np.ones(x0.size)
    for name, (lower, upper) in dict(bounds or {}).items():
        i = tr.bvp.model.state_index(name)
        rows = i + n * np.arange(M + 1)
        lbx[rows] = -np.inf if lower is None else float(lower)
        ubx[rows] = np.inf if upper is None else float(upper)
    solver = ca.nlpsol("casbvp_ipopt", "ipopt", nlp, options)
    out = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    z_out = np.array(out["x"]).reshape(-1)[: tr.size]
    backend_status = str(stats.get("return_status", "unknown"))
    iterations = int(stats.get("iter_count", 0))
    detail = f"IPOPT: {backend_status}"
    if not np.all(np.isfinite(z_out)):
        status = Status.NON_FINITE
    elif backend_status in _SUCCESS:
        status = Status.SOLVED
    elif backend_status == "Maximum_Iterations_Exceeded":
        status = Status.MAX_ITERATIONS
    elif backend_status == "Maximum_WallTime_Exceeded":
        status = Status.TIME_LIMIT
    else:
        status = Status.BACKEND_FAILED
    result = NewtonResult(z_out, status, iterations, detail, [])
    result.backend = {"return_status": backend_status, "options": {k: _plain(v) for k, v in backend.items()},
                      "objective": objective, "compiled_residual": compile_report is not None}
    return result


def _residual_graph(tr, sens: bool):
    """(z, q) -> r as MX expressions; with ``sens`` also the sparse Jacobian dr/dz from the
    segments' sensitivity matrices, laid out as `Transcription.residual_and_jacobian` lays it."""
    n, M = tr.n, tr.M
    z = ca.MX.sym("z", tr.size)
    q_in = ca.MX.sym("q", len(tr.q_base))
    Y = ca.reshape(z[: n * (M + 1)], n, M + 1)
    pu = z[n * (M + 1):]
    unknown = list(tr.unknown_index)
    q = ca.vertcat(*[pu[unknown.index(i)] if i in unknown else q_in[i] for i in range(q_in.numel())])
    n_p = len(tr.bvp.model.param_names)
    t0 = ca.DM(tr.t_nodes[None, :-1])
    g, ga, gb, gp = tr._bc(Y[:, 0], Y[:, -1], q[:n_p])
    if not sens:
        end = tr.flow.symbolic_flow_map(Y[:, :-1], t0, q)
        return z, q_in, ca.vertcat(ca.vec(end - Y[:, 1:]), g), None
    end, S = tr.flow.symbolic_sens_map(Y[:, :-1], t0, q)
    r = ca.vertcat(ca.vec(end - Y[:, 1:]), g)
    n_sens = n + tr.n_unknowns
    # vec(S_i) is column-major; the Jacobian data wants, per segment, row by row.
    order = [i * n * n_sens + c * n + row for i in range(M) for row in range(n) for c in range(n_sens)]
    data = ca.vertcat(ca.vec(S)[order], ca.DM(tr._minus_ones), ca.vec(ga.T), ca.vec(gb.T), ca.vec(gp.T))
    sparsity = ca.Sparsity(tr.size, tr.size, tr._csc_indptr.tolist(), tr._csc_indices.tolist())
    J = ca.MX(sparsity, data[tr._csc_order.tolist()])
    return z, q_in, r, J


def _residual_function(tr, compiled: bool = True):
    """The residual as a CasADi function of (z, q) for the NLP, and the compile report or None.

    Without jit it is a CasADi graph that IPOPT differentiates by AD.  With jit (RK4) it is
    generated C together with ``jac_<name>``, which CasADi uses as its Jacobian: the derivative
    then comes from the compiled sensitivity sweep instead of AD through thousands of steps.
    The Jacobian with respect to q is declared structurally zero: q is fixed within one NLP.
    """
    # Compiled only when asked for: "auto" compiles the flow map alone, whose code serves every
    # segment count, not this residual's, which is compiled for each.
    if not (compiled and tr.jit is True and getattr(tr.flow, "_jitted", False)):
        z, q, r, _ = _residual_graph(tr, sens=False)
        return ca.Function("casbvp_nlp_residual", [z, q], [r]), None
    from .._jit import compile_functions

    name = f"casbvp_nlp_residual_{tr.M}"

    def build():
        z, q, r, J = _residual_graph(tr, sens=True)
        out = ca.MX.sym("out", r.sparsity())
        return [ca.Function(name, [z, q], [r]),
                ca.Function(f"jac_{name}", [z, q, out], [J, ca.MX(tr.size, q.numel())])]

    # The node times are constants of this code (the flow's own code takes them as an input).
    identity = "|".join([tr.flow._code_identity(), "nlp", tr._bc.serialize(), str(tr.unknown_index),
                         repr(tr.t_nodes[0]), repr(tr.t_nodes[-1])])
    (function,), report = compile_functions([name], build, "casbvp_nlp", identity)
    return function, report


def _plain(value):
    return value if isinstance(value, (int, float, str, bool)) and not (isinstance(value, float) and math.isnan(value)) else str(value)
