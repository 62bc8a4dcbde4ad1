"""Adapter to ``scipy.integrate.solve_bvp`` (4th-order collocation with mesh adaptation), the peer
most Python users would reach for.

The same BVP is handed to scipy with a vectorized right-hand side and analytic Jacobians from
CasADi (``df/dy``, ``df/dp`` of the unknown parameters, and the condition Jacobians).  scipy's
solution is then judged like any other: casbvp samples it at its own shooting nodes and checks the
continuity defects with its own flow map and the condition rows -- so a collocation solution
whose defects against the RK4/CVODES flow exceed ``tol`` is reported as such
(``residual_above_tol``), not as solved.  ``sol(t)`` of the returned Solution evaluates scipy's
own C1 interpolant, which is the trajectory scipy computed.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .._time_limit import expired
from ..errors import InputError
from ..solution import Status
from .newton import NewtonResult

_STATUS = {
    1: (Status.MAX_ITERATIONS, "the maximum number of mesh nodes was exceeded: raise max_nodes or loosen scipy_tol"),
    2: (Status.SINGULAR_JACOBIAN, "a singular Jacobian was met in the collocation system: try another guess"),
    3: (Status.BACKEND_FAILED, "the solver could not satisfy the conditions to bc_tol: loosen bc_tol or give a better guess"),
}


class _Vectorized:
    """Right-hand side and Jacobians of the model on m collocation points at once (CasADi ``map``)."""

    def __init__(self, tr):
        model = tr.bvp.model
        self.n = model.n_states
        self.n_p = len(model.param_names)
        self.index = list(tr.unknown_index)
        self.q_base = tr.q_base
        p_unknown = ca.SX.sym("pu", len(self.index))
        q = ca.SX(tr.q_base.reshape(-1, 1)) if len(tr.q_base) else ca.SX(0, 1)
        q = ca.vertcat(*[p_unknown[self.index.index(i)] if i in self.index else q[i] for i in range(q.numel())])
        f = model.rhs_function(model.t, model.y, q[: self.n_p], q[self.n_p:])
        outputs = [f, ca.jacobian(f, model.y), ca.jacobian(f, p_unknown)]
        self._point = ca.Function("scipy_point", [model.t, model.y, p_unknown], outputs)
        self._maps: dict[int, ca.Function] = {}

    def _map(self, m: int) -> ca.Function:
        if m not in self._maps:
            self._maps[m] = self._point.map(m)
        return self._maps[m]

    def evaluate(self, t, y, p):
        m = np.size(t)
        return self._map(m)(np.asarray(t, dtype=float)[None, :], y, np.tile(np.asarray(p, float)[:, None], (1, m)))

    def fun(self, t, y, p=()):
        return np.array(self.evaluate(t, y, p)[0])

    def fun_jac(self, t, y, p=()):
        _, dfdy, dfdp = self.evaluate(t, y, p)
        m, n, k = np.size(t), self.n, len(self.index)
        # The mapped Jacobians are horizontally stacked (n, n*m); scipy wants (n, n, m).
        df_dy = np.array(dfdy).reshape(n, m, n).transpose(0, 2, 1)
        if not k:
            return df_dy
        return df_dy, np.array(dfdp).reshape(n, m, k).transpose(0, 2, 1)


def scipy_bvp(tr, z0: np.ndarray, *, tol: float = 1e-9, max_iter: int = 50, verbose: int = 0,
              scipy_tol: float | None = None, bc_tol: float | None = None, max_nodes: int = 100_000,
              mesh=None, deadline: float | None = None) -> NewtonResult:
    """Solve the BVP of the transcription with ``scipy.integrate.solve_bvp``.

    Parameters
    ----------
    scipy_tol : float, optional
        solve_bvp's ``tol`` (its relative collocation residual); default ``max(tol, 1e-6)``, since
        solve_bvp's mesh grows quickly below that.  Judge its nodes with a flow at least as
        accurate (e.g. ``integrator="cvodes", rtol=atol=1e-12``), or the check measures the
        judge's error rather than scipy's.
    bc_tol : float, optional
        solve_bvp's ``bc_tol`` (default: its own, equal to ``tol``).
    max_nodes : int
        Largest mesh scipy may build.
    mesh : int or array, optional
        Initial mesh: a number of uniform nodes, or the node times.  Default: the shooting nodes
        refined to about 10 points per period of the fastest linearized mode.
    max_iter : int
        Not used: solve_bvp has no iteration limit of its own (``max_nodes`` bounds its work).
    deadline : float, optional
        ``time.perf_counter()`` value: solve_bvp has no stopping hook, so the right-hand side
        checks it at every evaluation and ends the solve there (status ``TIME_LIMIT``, the guess
        kept: solve_bvp's own iterate does not leave it).
    """
    from scipy.integrate import solve_bvp

    bvp = tr.bvp
    scipy_tol = max(tol, 1e-6) if scipy_tol is None else float(scipy_tol)
    if not (scipy_tol > 0 and math.isfinite(scipy_tol)):
        raise InputError(f"`scipy_tol` must be a positive number, got {scipy_tol}")
    if isinstance(max_nodes, bool) or not isinstance(max_nodes, (int, np.integer)) or max_nodes < 2:
        raise InputError(f"`max_nodes` must be an integer of at least 2, got {max_nodes!r}")
    x = _initial_mesh(tr, mesh)
    Y0, p0 = tr.unpack(np.asarray(z0, dtype=float))
    y_guess = np.vstack([np.interp(x, tr.t_nodes, row) for row in Y0])

    rhs = _Vectorized(tr)
    n_p = len(bvp.model.param_names)
    unknown = list(tr.unknown_index)

    def q_for(p):
        q = tr.q_base.copy()
        q[unknown] = p
        return q[:n_p]

    def bc(ya, yb, p=()):
        return tr._bc_values(ya, yb, q_for(p))[0].reshape(-1)

    def bc_jac(ya, yb, p=()):
        _, ga, gb, gp = tr._bc_values(ya, yb, q_for(p))
        return (ga, gb, gp) if unknown else (ga, gb)

    kwargs = {"tol": scipy_tol, "max_nodes": int(max_nodes), "verbose": min(int(verbose), 2)}
    if bc_tol is not None:
        kwargs["bc_tol"] = float(bc_tol)
    if unknown:
        kwargs["p"] = p0
    def timed(function):
        def checked(*args):
            if expired(deadline):
                raise _TimeUp
            return function(*args)
        return checked

    try:
        result = solve_bvp(timed(rhs.fun), bc, x, y_guess, fun_jac=timed(rhs.fun_jac), bc_jac=bc_jac, **kwargs)
    except _TimeUp:
        out = NewtonResult(np.asarray(z0, dtype=float), Status.TIME_LIMIT, 0,
                           "scipy solve_bvp: stopped before it finished", [])
        out.backend = {"return_status": None, "message": "stopped at the time limit", "tol": scipy_tol,
                       "initial_nodes": int(x.size), "final_nodes": None, "max_nodes": int(max_nodes)}
        return out

    p_out = np.asarray(result.p, dtype=float) if unknown and result.p is not None else p0
    nodes = result.sol(tr.t_nodes)
    z = tr.pack(nodes, p_out)
    if result.status == 0:
        status, advice = Status.SOLVED, ""
    else:
        status, advice = _STATUS.get(result.status, (Status.BACKEND_FAILED, "unknown scipy status"))
    if not np.all(np.isfinite(z)):
        status = Status.NON_FINITE
    detail = f"scipy solve_bvp status {result.status}: {result.message}" + (f"; {advice}" if advice else "")
    out = NewtonResult(z, status, int(result.niter), detail, [])
    out.backend = {"return_status": int(result.status), "message": str(result.message), "tol": scipy_tol,
                   "initial_nodes": int(x.size), "final_nodes": int(result.x.size), "max_nodes": int(max_nodes)}
    out.interpolant = result.sol
    return out


class _TimeUp(Exception):
    """Raised inside solve_bvp's right-hand side to end it at the deadline."""


def _initial_mesh(tr, mesh) -> np.ndarray:
    a, b = tr.bvp.a, tr.bvp.b
    if mesh is None:
        try:
            omega, _ = tr.bvp.horizon_rates()
        except InputError:
            omega = 0.0
        count = int(min(20_000, max(tr.M + 1, 10 * (b - a) * omega / (2 * math.pi) + 1)))
        return np.linspace(a, b, count)
    if np.isscalar(mesh):
        if isinstance(mesh, bool) or int(mesh) != mesh or mesh < 2:
            raise InputError(f"`mesh` must be a node count of at least 2 or an array of times, got {mesh!r}")
        return np.linspace(a, b, int(mesh))
    x = np.asarray(mesh, dtype=float)
    if x.ndim != 1 or x.size < 2 or abs(x[0] - a) > 1e-12 or abs(x[-1] - b) > 1e-12 or np.any(np.diff(x) <= 0):
        raise InputError(f"`mesh` must be increasing times from a = {a:g} to b = {b:g}")
    return x
