"""The thesis's multi-segment method of integration (Kalnins and Lestingi 1967), as an independent
reference method ``kalnins-lestingi``.

The interval is divided into the M segments of the transcription. One sweep integrates, on every
segment at once, the state from its trial node value ``y^t_i`` together with the variational
columns ``Y_i(t) = dy(t)/dy(t_i)``, ``Y_i(t_i) = I`` (thesis eqs. 3.36-3.41), by the classical
RK4 method with the step ``h`` and the number of steps per segment of the solve. The continuity
conditions are then linearized about the trial (eq. 3.39)::

    y_{i+1} = Y_i y_i + Z_i,        Z_i = y^t(t_{i+1}) - Y_i y^t_i,

and this linear system, together with the (linearized) conditions, is solved for new node values,
which become the next trial. The sweep is repeated until the node values stop changing. This is
the classical method: there is no damping and no line search (compare ``newton``, which is
globalized). Because the variational columns are integrated by the same RK4 stages as the state,
``Y_i`` is the exact derivative of the discrete RK4 segment map, and the iteration is Newton's
method on the discrete shooting equations (quadratic convergence near a solution).

Independence from the rest of casbvp
------------------------------------
Only the problem data of the transcription are used: the model, the conditions, the node times,
the RK4 step and steps per segment, and the parameter vector. The sweep is its own RK4 loop in
numpy, vectorized over segments: per RK4 stage one call of a ``map(M)`` CasADi function that
returns the model's right-hand side and its Jacobians with respect to ``y`` (and to the unknown
parameters) at all M segments, so a sweep costs ``4 * steps_per_segment`` CasADi calls. The
variational right-hand side ``dY/dt = (df/dy) Y`` comes from the model's automatic-
differentiation Jacobian. The thesis derived it by hand (eqs. 3.17-3.32) and got terms wrong: in
every ``d(Y4j)/dt`` the term ``2 y3 y4 Y3j`` lacks its factor ``gamma_2``. Where this code also
departs from the thesis's Turbo C program (Appendix D), on purpose:

* the variational stages use the Jacobian at each RK4 stage state; the program evaluates it at
  the state of the start of the step in all four stages (and has no gamma terms), so its ``Y`` is
  only a first-order approximation of the RK4 map's derivative and the iteration is no longer
  Newton's;
* the next trial is the whole new iterate; the program resets the trial displacements to
  ``x1(a) = 0.05``, ``x2(a) = 0.07`` at every iteration;
* the convergence test requires every component to settle; the program's
  ``while (c1 > 1e-4 && c2 > 1e-4 && ...)`` stops as soon as one component changes by less than
  1e-4;
* double precision throughout; the program keeps ``Y(b)``, the condensed matrix and its inverse
  (by the Faddeev-LeVerrier trace recursion) in single precision.

casbvp verifies the returned node states with its own flow map (the same RK4 step) and its own
residual, whatever this method reports.

Solving the linear system
-------------------------
Unknown parameters ``p`` are carried as extra states with ``dp/dt = 0``: the state is augmented
to ``w = (y, p)`` of size ``m = n + n_unknowns``, the variational columns include ``dy/dp``
(``dY_p/dt = (df/dy) Y_p + df/dp``) and every linear system below has size m. Conditions are
linearized at the trial each iteration: a linear ``A y(a) + B y(b) = C`` is used as it is; a
nonlinear ``g(y(a), y(b), p) = 0`` becomes ``A_k y(a) + B_k y(b) + P_k p = C_k`` with
``A_k = dg/dya``, ``B_k = dg/dyb``, ``P_k = dg/dp`` and ``C_k = A_k ya + B_k yb + P_k p - g`` at
the trial.

Two eliminations (``elimination="auto"`` picks the first when it applies):

* **Separated conditions** (each row involves one end only: ``k`` rows at a, ``m - k`` at b), the
  case the thesis's elimination is written for (its ``E_i, C_i, A_i, B_i`` recursions with
  ``k = m/2``). The thesis carries the set of solutions that satisfy the conditions at a from node
  to node as a graph ``y2 = C_i y1 + d_i``; this needs ``k = m/2`` and the inverses of ``E_i`` and
  ``C_i``, which fail when a segment is a multiple of a half period of an undamped mode. Here the
  same set is carried as ``w_i = F_i s_i + g_i`` with orthonormal columns ``F_i`` (``m - k`` of
  them): ``Y_i F_i = F_{i+1} R_i`` (QR), ``s_{i+1} = R_i s_i + beta_i``, then ``(B F_M) s_M`` is
  solved from the conditions at b and the ``s_i`` are recovered backwards with the triangular
  ``R_i`` (the "stabilized march"). In exact arithmetic it gives the thesis's result whenever
  the thesis's inverses exist; it works for any split ``k`` and stays accurate on long horizons
  when the growing modes are pinned by the conditions at b (a consistent dichotomy), because the
  backward recursion runs against the growth. Cost: ``O(M m^3)`` flops, M small QR factorizations
  and one ``(m - k) x (m - k)`` solve.

* **General conditions** ``A y_0 + B y_M = C`` by condensing: ``y_M = Phi y_0 + c`` with
  ``Phi = Y_{M-1} ... Y_0`` and ``c`` accumulated through the segments; solve
  ``(A + B Phi) y_0 = C - B c`` (one ``m x m`` solve; numpy's LU with partial pivoting), then
  recover the nodes forward, ``y_{i+1} = Y_i y_i + Z_i``. Cost: ``O(M m^3)`` flops and one
  ``m x m`` solve. Known weakness: condensing is single shooting in its linear algebra, whatever
  M is. ``Phi`` grows like the fundamental solution over the whole interval, the condensed
  matrix loses the subdominant modes to rounding (its relative accuracy is about
  ``eps * ||Phi||``), and the forward recovery amplifies the error of ``y_0`` again by the growth
  of the solution. On a long horizon with growing modes (e.g. the bundled ``divergence-2dof``,
  growth about ``e^160``) it therefore fails, with one segment or with many; more segments only
  keep the trial trajectories finite. The log records ``cond``, the 2-norm condition number of
  the matrix solved, so the loss shows up rather than being hidden.

Convergence test and statuses
-----------------------------
Converged when the new node values (and unknown parameters) differ from the trial by at most
``tol`` relative to ``1 + |trial|``: ``max_j |w_j^{k+1} - w_j^k| / (1 + |w_j^k|) <= tol``; the
new values are returned. ``NewtonResult.log`` holds one entry per iteration with ``iteration``,
``change`` (that maximum), ``defect`` (the largest continuity defect of the trial, scaled by
``1 + |y|`` of the node it lands on), ``conditions`` (largest condition row of the trial) and
``cond``. Statuses: ``NON_FINITE`` when NaN/Inf appears in a sweep (the trial trajectory or its
variational columns blow up over a segment) or in the products of an elimination,
``SINGULAR_JACOBIAN`` when the matrix to solve is
singular (numpy raises ``LinAlgError``, or the solve is not finite), ``MAX_ITERATIONS`` when
``max_iter`` linear solves did not converge, ``SOLVED`` when the test above passes.
"""

from __future__ import annotations

import math
import sys

import casadi as ca
import numpy as np

from .._time_limit import expired
from ..bc import LinearBC
from ..errors import InputError
from ..solution import Status
from .newton import NewtonResult

ELIMINATIONS = ("auto", "separated", "condensed")
# How often (in RK4 steps) a sweep checks for NaN/Inf, to stop early on a blow-up.
_FINITE_CHECK_EVERY = 64


class _Singular(Exception):
    """The linear system of an iteration cannot be solved."""


def kalnins_lestingi(tr, z0: np.ndarray, *, tol: float = 1e-9, max_iter: int = 50, verbose: int = 0,
                     elimination: str = "auto", deadline: float | None = None, **options) -> NewtonResult:
    """Solve the BVP of the transcription ``tr`` by the multi-segment method of integration.

    Parameters
    ----------
    tr : Transcription
        Only its problem data are used (BVP, node times, RK4 step, parameters).
    z0 : ndarray, shape (n_states * (M + 1) + n_unknowns,)
        First trial: node states column by column, then unknown parameters.
    tol : float
        Convergence test on the change of the node values, relative to ``1 + |value|``.
    max_iter : int
        Maximum number of sweeps (linear solves).
    verbose : int
        > 0 prints the iteration log on stderr.
    elimination : {"auto", "separated", "condensed"}
        How the linear system of an iteration is solved (see the module docstring); ``"auto"``
        uses the separated elimination when every condition row involves one end only.
    deadline : float, optional
        ``time.perf_counter()`` value after which no further sweep starts (status ``TIME_LIMIT``).

    Returns
    -------
    NewtonResult
    """
    if options:
        raise InputError(f"unknown option(s) for method 'kalnins-lestingi': {', '.join(sorted(options))}; "
                         "expected: elimination")
    if elimination not in ELIMINATIONS:
        raise InputError(f"`elimination` must be one of {', '.join(ELIMINATIONS)}, got {elimination!r}")
    flow = tr.flow
    if getattr(flow, "name", None) != "rk4":
        raise InputError(f"method 'kalnins-lestingi' integrates with its own RK4 and needs integrator='rk4', "
                         f"got integrator={getattr(flow, 'name', '?')!r}")
    bvp = tr.bvp
    n, M = tr.n, tr.M
    unknown_index = list(tr.unknown_index)
    nu = len(unknown_index)
    m = n + nu
    sweep = _Sweep(bvp.model, tr.t_nodes, float(flow.h), int(flow.steps_per_segment), unknown_index)
    conditions = _Conditions(bvp, unknown_index)
    separated = conditions.separated()
    if elimination == "separated" and separated is None:
        raise InputError("elimination='separated' needs conditions whose rows each involve one end only "
                         "(y(a) or y(b), and unknown parameters); use 'condensed' or 'auto'")
    use_separated = separated is not None and elimination != "condensed"
    # Condition rows are reported relative to 1 + |C_j| (linear conditions), as casbvp scales them.
    scale_bc = 1.0 + np.abs(conditions.C) if conditions.linear else np.ones(n + nu)

    Y, pu = tr.unpack(np.array(z0, dtype=float))
    W = np.vstack([Y, np.repeat(pu[:, None], M + 1, axis=1)]) if nu else Y.copy()  # (m, M+1)
    log: list[dict] = []
    for iteration in range(max_iter):
        if expired(deadline):
            detail = f"stopped after {iteration} iterations"
            return NewtonResult(_pack(tr, W, n), Status.TIME_LIMIT, iteration, detail, log)
        q = tr.q_of(W[n:, 0]) if nu else tr.q_base
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            end, S = sweep(W[:n, :-1], q)
        if not (np.all(np.isfinite(end)) and np.all(np.isfinite(S))):
            detail = (f"NaN/Inf in the RK4 sweep of iteration {iteration} (the trial trajectory or its "
                      f"variational columns blow up over a segment)")
            _record(log, verbose, {"iteration": iteration, "change": math.nan, "defect": math.inf,
                                   "conditions": math.nan, "cond": math.nan})
            return NewtonResult(_pack(tr, W, n), Status.NON_FINITE, iteration, detail, log)
        defect = float(np.max(np.abs(end - W[:n, 1:]) / (1.0 + np.abs(W[:n, 1:])))) if M else 0.0
        # Augmented transition T_i = [[S_i], [0 I]] and Z_i = end_i - S_i w_i (zero in the p rows).
        T = np.zeros((M, m, m))
        T[:, :n, :] = S
        if nu:
            T[:, n:, n:] = np.eye(nu)
        Z = np.zeros((M, m))
        Z[:, :n] = end.T - np.einsum("kij,jk->ki", S, W[:, :-1])
        g, Abar, Bbar, rhs = conditions.linearize(W[:, 0], W[:, -1], q)
        entry = {"iteration": iteration, "defect": defect, "conditions": float(np.max(np.abs(g) / scale_bc))}
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                if use_separated:
                    W_new, cond = _solve_separated(T, Z, Abar, Bbar, rhs, separated)
                else:
                    W_new, cond = _solve_condensed(T, Z, Abar, Bbar, rhs)
        except _Overflow as err:
            entry.update(change=math.nan, cond=math.inf)
            _record(log, verbose, entry)
            return NewtonResult(_pack(tr, W, n), Status.NON_FINITE, iteration, str(err), log)
        except _Singular as err:
            entry.update(change=math.nan, cond=math.inf)
            _record(log, verbose, entry)
            return NewtonResult(_pack(tr, W, n), Status.SINGULAR_JACOBIAN, iteration, str(err), log)
        change = float(np.max(np.abs(W_new - W) / (1.0 + np.abs(W))))
        entry.update(change=change, cond=cond)
        _record(log, verbose, entry)
        W = W_new
        if change <= tol:
            return NewtonResult(_pack(tr, W, n), Status.SOLVED, iteration + 1, "", log)
    last = log[-1]["change"] if log else math.nan
    detail = f"node values still changed by {last:.3e} (relative) after {max_iter} iterations"
    return NewtonResult(_pack(tr, W, n), Status.MAX_ITERATIONS, max_iter, detail, log)


def _pack(tr, W: np.ndarray, n: int) -> np.ndarray:
    return tr.pack(W[:n], W[n:, 0] if W.shape[0] > n else np.zeros(0))


# -- the sweep ------------------------------------------------------------------------------------
class _Sweep:
    """RK4 of the state and its variational columns on all segments at once (numpy + CasADi map).

    Arrays are kept segment-first, ``y[i]`` (M, n) and ``S[i]`` (M, n, n+nu), which is the memory
    layout of CasADi's column-major (n, M) mapped inputs and outputs: the mapped function is
    evaluated through its buffer interface on these arrays, without conversions.
    """

    def __init__(self, model, t_nodes, h: float, steps: int, unknown_index):
        self.n = n = model.n_states
        self.M = M = len(t_nodes) - 1
        self.nu = nu = len(unknown_index)
        self.n_p = n_p = len(model.param_names)
        self.n_u = n_u = len(model.inputs)
        self.h = h
        self.steps = steps
        self.t0 = np.asarray(t_nodes[:-1], dtype=float)
        jac_p = ca.jacobian(model.f, model.p)[:, unknown_index] if nu else ca.SX(n, 0)
        # Dense outputs: the buffer interface writes the structural nonzeros only.
        rhs_jac = ca.Function("kl_rhs_jac", [model.t, model.y, model.p, model.u],
                              [ca.densify(model.f), ca.densify(ca.jacobian(model.f, model.y)), ca.densify(jac_p)])
        self._mapped = rhs_jac.map(M)
        # Inputs and outputs in CasADi's memory order (column-major blocks, one per segment).
        self._t = np.zeros(M)
        self._y = np.zeros((M, n))
        self._p = np.zeros((M, n_p))
        self._u = np.zeros((M, n_u))
        self._f = np.zeros((M, n))
        self._jy = np.zeros((M, n, n))    # [i, c, r] = d f_r / d y_c on segment i
        self._jp = np.zeros((M, nu, n))   # [i, c, r] = d f_r / d p_c
        self._trigger = None
        buffer = getattr(self._mapped, "buffer", None)
        if buffer is not None:
            self._buffer, self._trigger = buffer()
            for index, array in enumerate((self._t, self._y, self._p, self._u)):
                self._buffer.set_arg(index, memoryview(array))
            for index, array in enumerate((self._f, self._jy, self._jp)):
                self._buffer.set_res(index, memoryview(array))

    def _evaluate(self):
        if self._trigger is not None:
            self._trigger()
            return
        # CasADi builds without the buffer interface: an ordinary call, copied into the outputs.
        f, jy, jp = self._mapped(self._t[None, :], self._y.T, self._p.T, self._u.T)
        self._f[...] = np.array(f).T
        self._jy[...] = np.array(jy).T.reshape(self.M, self.n, self.n)
        self._jp[...] = np.array(jp).T.reshape(self.M, self.nu, self.n)

    def _stage(self, t, y, S):
        self._t[...] = t
        self._y[...] = y
        self._evaluate()
        K = np.matmul(self._jy.transpose(0, 2, 1), S)
        if self.nu:
            K[:, :, self.n:] += self._jp.transpose(0, 2, 1)
        return self._f.copy(), K

    def __call__(self, Y0: np.ndarray, q: np.ndarray):
        """End states (n, M) and transitions S_i = d y_{i+1} / d (y_i, p_unknown), shape (M, n, n+nu)."""
        n, h = self.n, self.h
        self._p[...] = q[: self.n_p]
        self._u[...] = q[self.n_p:]
        y = np.array(Y0, dtype=float).T.copy()
        S = np.zeros((self.M, n, n + self.nu))
        S[:, :, :n] = np.eye(n)
        t = self.t0.copy()
        for step in range(self.steps):
            k1, K1 = self._stage(t, y, S)
            k2, K2 = self._stage(t + h / 2, y + h / 2 * k1, S + h / 2 * K1)
            k3, K3 = self._stage(t + h / 2, y + h / 2 * k2, S + h / 2 * K2)
            k4, K4 = self._stage(t + h, y + h * k3, S + h * K3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            S = S + h / 6 * (K1 + 2 * K2 + 2 * K3 + K4)
            t = t + h
            if step % _FINITE_CHECK_EVERY == 0 and not (np.all(np.isfinite(y)) and np.all(np.isfinite(S))):
                break
        return y.T, S


# -- the conditions ---------------------------------------------------------------------------------
class _Conditions:
    """Linearized conditions in the augmented state w = (y, p_unknown):
    ``Abar w_0 + Bbar w_M = rhs`` (the p columns of rows at b are put in Bbar, of the others in Abar)."""

    def __init__(self, bvp, unknown_index):
        self.n = bvp.model.n_states
        self.nu = len(unknown_index)
        self.n_p = len(bvp.model.param_names)
        self.linear = isinstance(bvp.bc, LinearBC)
        if self.linear:
            self.A, self.B, self.C = (np.asarray(x, dtype=float) for x in (bvp.bc.A, bvp.bc.B, bvp.bc.C))
            self.pattern_a = self.A != 0.0
            self.pattern_b = self.B != 0.0
        else:
            self._g = bvp.bc_derivatives()
            # Structural nonzeros: which rows depend on y(a), which on y(b).
            self.pattern_a = np.array(ca.DM(self._g.sparsity_out(1), 1)) != 0.0
            self.pattern_b = np.array(ca.DM(self._g.sparsity_out(2), 1)) != 0.0

    def separated(self):
        """(rows at a, rows at b) when every row involves one end only, else None."""
        at_a = self.pattern_a.any(axis=1)
        at_b = self.pattern_b.any(axis=1)
        if np.any(at_a & at_b):
            return None
        rows_b = np.where(at_b)[0]
        rows_a = np.where(~at_b)[0]  # rows with y(a) only, or parameters only
        return rows_a, rows_b

    def linearize(self, w_a: np.ndarray, w_b: np.ndarray, q: np.ndarray):
        n, nu = self.n, self.nu
        ya, yb = w_a[:n], w_b[:n]
        if self.linear:
            ga, gb, gp = self.A, self.B, np.zeros((self.A.shape[0], nu))
            g = ga @ ya + gb @ yb - self.C
        else:
            g, ga, gb, gp = (np.array(x, dtype=float) for x in self._g(ya, yb, q[: self.n_p]))
            g = g.reshape(-1)
            gp = gp.reshape(g.size, nu)
        # p is constant along the interval, so its columns may sit with either end: rows that
        # involve y(b) keep them with B (the separated elimination solves those rows at b).
        at_b = self.pattern_b.any(axis=1)[:, None]
        Abar = np.hstack([ga, np.where(at_b, 0.0, gp)])
        Bbar = np.hstack([gb, np.where(at_b, gp, 0.0)])
        rhs = Abar @ w_a + Bbar @ w_b - g
        return g, Abar, Bbar, rhs


# -- the two eliminations ---------------------------------------------------------------------------
class _Overflow(Exception):
    """The condensed products overflow (the fundamental solution is not representable)."""


def _cond(matrix: np.ndarray) -> float:
    if matrix.size == 0:
        return 1.0
    value = float(np.linalg.cond(matrix))
    return value if math.isfinite(value) else math.inf


def _solve(matrix: np.ndarray, rhs: np.ndarray, what: str) -> np.ndarray:
    try:
        x = np.linalg.solve(matrix, rhs)
    except np.linalg.LinAlgError as err:
        raise _Singular(f"{what} is singular (LinAlgError: {err})") from None
    if not np.all(np.isfinite(x)):
        raise _Singular(f"{what} is numerically singular (its solve is not finite)")
    return x


def _solve_condensed(T, Z, Abar, Bbar, rhs):
    """General conditions: (Abar + Bbar Phi) w_0 = rhs - Bbar c, then w_{i+1} = T_i w_i + Z_i."""
    M, m, _ = T.shape
    Phi = np.eye(m)
    c = np.zeros(m)
    for i in range(M):
        Phi = T[i] @ Phi
        c = T[i] @ c + Z[i]
    if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(c))):
        raise _Overflow("the condensed product Phi = Y_{M-1}...Y_0 overflows: the fundamental solution over "
                        "the interval is not representable")
    K = Abar + Bbar @ Phi
    cond = _cond(K)
    W = np.empty((m, M + 1))
    W[:, 0] = _solve(K, rhs - Bbar @ c, "the condensed matrix A + B·Phi")
    for i in range(M):
        W[:, i + 1] = T[i] @ W[:, i] + Z[i]
    if not np.all(np.isfinite(W)):
        raise _Overflow("the forward recovery y_{i+1} = Y_i y_i + Z_i overflows")
    return W, cond


def _solve_separated(T, Z, Abar, Bbar, rhs, rows):
    """Separated conditions: the set of solutions of the conditions at a, w_i = F_i s_i + g_i with
    orthonormal F_i, is marched to b; s_M from the conditions at b; s_i recovered backwards."""
    M, m, _ = T.shape
    rows_a, rows_b = rows
    Aa, ca_ = Abar[rows_a], rhs[rows_a]
    Bb, cb = Bbar[rows_b], rhs[rows_b]
    k = len(rows_a)
    # Conditions at a: Aa w_0 = ca.  Aa^T = Q R  =>  Q1^T w_0 = R1^-T ca, free part along Q2.
    if k:
        Q, R = np.linalg.qr(Aa.T, mode="complete")
        R1 = R[:k, :k]
        alpha = _solve(R1.T, ca_, "the conditions at a (their rows are dependent)")
        g = Q[:, :k] @ alpha
        F = Q[:, k:]
    else:
        g = np.zeros(m)
        F = np.eye(m)
    Fs, gs, Rs, betas = [F], [g], [], []
    for i in range(M):
        Ti = T[i]
        if F.shape[1]:
            F, R = np.linalg.qr(Ti @ F)
        else:
            R = np.zeros((0, 0))
        gp = Ti @ g + Z[i]
        beta = F.T @ gp
        g = gp - F @ beta
        Fs.append(F)
        gs.append(g)
        Rs.append(R)
        betas.append(beta)
    if not all(np.all(np.isfinite(x)) for x in (F, g)):
        raise _Overflow("the march of the conditions at a overflows")
    K = Bb @ F
    cond = _cond(K)
    s = _solve(K, cb - Bb @ g, "the matrix of the conditions at b on the marched solutions (B·F_M)") \
        if F.shape[1] else np.zeros(0)
    W = np.empty((m, M + 1))
    W[:, M] = F @ s + g
    for i in range(M - 1, -1, -1):
        if s.size:
            s = _solve(Rs[i], s - betas[i], f"the march factor R_{i} of segment {i}")
        W[:, i] = Fs[i] @ s + gs[i]
    return W, cond


# -- log ----------------------------------------------------------------------------------------------
def _record(log: list, verbose: int, entry: dict) -> None:
    log.append(entry)
    if verbose:
        print(f"kalnins-lestingi {entry['iteration']:3d}  change {entry['change']:.3e}  defect {entry['defect']:.3e}  "
              f"conditions {entry['conditions']:.3e}  cond {entry['cond']:.3e}", file=sys.stderr)
