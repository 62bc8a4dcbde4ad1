"""Curves of special points in two parameters: Hopf points and folds of equilibria, with their
codimension-two points (Bautin, Bogdanov-Takens, zero-Hopf, cusp) as events; cyclic folds, period
doublings and Neimark-Sacker (torus) points of periodic orbits, with the strong resonances on the last.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import InputError
from ..models.ode import Model
from ..solvers.accuracy import estimate, state_scales
from ..stability import first_lyapunov_coefficient, hopf_criticality, _multilinear_forms
from .engine import _augmented
from .families import ForcedFamily, PeriodicFamily, _param_index, spare_parameter


class _CurveFamily:
    """Shared part of the two-parameter curves of equilibria's special points: an extended system
    F(w) = 0 in CasADi, w = (state, auxiliary unknowns, the free parameter, λ), with its exact
    sparse Jacobian; ``ref`` holds the values a normalization refers to (renewed at every point)."""

    def __init__(self, model: Model, vary: str, free: str, params=None, inputs=None):
        if vary == free:
            raise InputError(f"a two-parameter curve needs two different parameters, got {vary!r} twice")
        self.model, self.name, self.free = model, vary, free
        self.k_vary, self.k_free = _param_index(model, vary), _param_index(model, free)
        self.p = model.param_values(params)
        self.u = model.input_values(inputs)

    def _compile(self, size: int, n_ref: int, build):
        w = ca.SX.sym("w", size)
        ref = ca.SX.sym("ref", n_ref)
        p = ca.SX(ca.DM(self.p))
        p[self.k_free] = w[size - 2]
        p[self.k_vary] = w[size - 1]
        y = w[: self.model.n_states]
        f = self.model.rhs_function(0.0, y, p, ca.DM(self.u))
        J = ca.jacobian(f, y)
        r = build(w, ref, f, J)
        self._F = ca.Function(f"{self.kind}_system", [w, ref], [r, ca.jacobian(r, w)])

    def _p(self, x):
        p = self.p.copy()
        p[self.k_free] = x[-2]
        p[self.k_vary] = x[-1]
        return p

    def residual(self, x):
        return np.array(self._F(x, self.ref)[0]).reshape(-1)

    def jacobian(self, x):
        r, J = self._F(x, self.ref)
        return np.array(r).reshape(-1), J.sparse()

    def row_weights(self, x):
        return np.ones(x.size - 1)

    def variable_scale(self, x):
        return 1.0 + np.abs(x)

    def eigenvalues(self, x):
        eig = np.linalg.eigvals(self.model.jacobian(0.0, x[: self.model.n_states], self._p(x), self.u))
        return eig[np.lexsort((-eig.imag, -eig.real))]

    def polish(self, x, max_iter: int = 20):
        """Newton with λ fixed from a start on (or near) the curve; the point, or InputError."""
        from scipy.sparse.linalg import splu

        for _ in range(max_iter):
            r, J = self.jacobian(x)
            if np.max(np.abs(r)) <= 1e-13 * (1.0 + np.max(np.abs(x))):
                return x
            row = np.zeros(x.size)
            row[-1] = 1.0
            x = x - splu(_augmented(J, row)).solve(np.append(r, 0.0))
        if np.max(np.abs(self.residual(x))) > 1e-9:
            raise InputError(f"the {self.kind.replace('_', ' ')} does not start at the given point: its extended "
                             "system is not solved there (give an event from a continuation of this model)")
        return x

    def locate(self, engine, key, old, new, value_old, value_new):
        x = engine.locate(key, old, new, value_old, value_new)
        row = self.describe(x)
        what = {"bautin": "generalized Hopf (Bautin) point: the first Lyapunov coefficient changes sign, the Hopf "
                          "bifurcation turns from soft to hard",
                "bogdanov_takens": "Bogdanov-Takens point: a double zero eigenvalue",
                "zero_hopf": "zero-Hopf point: a real eigenvalue crosses zero on the curve",
                "cusp": "cusp point: the fold's quadratic coefficient vanishes"}[key]
        return {"kind": key, self.name: float(x[-1]), self.free: float(x[-2]),
                "y": x[: self.model.n_states].tolist(),
                "detail": f"{what}, at {self.name} = {x[-1]:.10g}, {self.free} = {x[-2]:.10g}",
                **{k: v for k, v in row.items() if k in ("omega", "lyapunov_coefficient")}}

    def accept(self, x):
        return x

    def event_state(self, x) -> dict:
        return {}  # the state is in the event's row


class HopfCurveFamily(_CurveFamily):
    """Hopf points of equilibria in two parameters: w = (y, a, b, ω, free, λ) with f = 0,
    J a + ω b = 0, J b - ω a = 0 (q = a + ib, Jq = iωq), |a|² + |b|² = 1 and a phase
    a_refᵀb - b_refᵀa = 0 against the last point's eigenvector."""

    kind = "hopf_curve"

    def __init__(self, model, vary, free, event, params=None, inputs=None):
        super().__init__(model, vary, free, params, inputs)
        n = model.n_states
        v = np.array([complex(re, im) for re, im in event["eigenvector"]])
        v = v / np.linalg.norm(v)
        a, b = v.real, v.imag
        self.ref = np.concatenate([a, b])

        def build(w, ref, f, J):
            a_, b_, omega = w[n:2 * n], w[2 * n:3 * n], w[3 * n]
            return ca.vertcat(f, ca.mtimes(J, a_) + omega * b_, ca.mtimes(J, b_) - omega * a_,
                              ca.dot(a_, a_) + ca.dot(b_, b_) - 1.0,
                              ca.dot(ref[:n], b_) - ca.dot(ref[n:], a_))

        self._compile(3 * n + 3, 2 * n, build)
        self.x0 = np.concatenate([event["y"], a, b, [event["omega"]], [self.p[self.k_free]], [self.p[self.k_vary]]])

    def accept(self, x):
        n = self.model.n_states
        self.ref = x[n:3 * n].copy()
        return x

    def tests(self, x):

        n = self.model.n_states
        omega = float(x[3 * n])
        out = {"bogdanov_takens": omega}
        if abs(omega) > 1e-8:
            out["bautin"] = first_lyapunov_coefficient(self.model, x[:n], self._p(x), self.u, omega=abs(omega))
            if n > 2:
                J = self.model.jacobian(0.0, x[:n], self._p(x), self.u)
                out["zero_hopf"] = float(np.linalg.det(J)) / omega ** 2
        return out

    def describe(self, x):

        n = self.model.n_states
        omega = float(x[3 * n])
        row = {self.name: float(x[-1]), self.free: float(x[-2])}
        row.update({state: float(v) for state, v in zip(self.model.states, x[:n])})
        l1 = first_lyapunov_coefficient(self.model, x[:n], self._p(x), self.u, omega=abs(omega)) \
            if abs(omega) > 1e-8 else math.nan
        row.update(omega=omega, period=2 * math.pi / abs(omega) if omega else math.inf, lyapunov_coefficient=l1,
                   criticality=hopf_criticality(l1), residual=float(np.max(np.abs(self.residual(x)))))
        return row


class FoldCurveFamily(_CurveFamily):
    """Folds (saddle-nodes) of equilibria in two parameters: w = (y, v, free, λ) with f = 0,
    J v = 0 and v_refᵀv = 1 against the last point's null vector."""


    kind = "fold_curve"

    def __init__(self, model, vary, free, event, params=None, inputs=None):
        super().__init__(model, vary, free, params, inputs)
        n = model.n_states
        y = np.asarray(event["y"], dtype=float)
        J = model.jacobian(0.0, y, self.p, self.u)
        _, _, Vt = np.linalg.svd(J)
        v = Vt[-1]
        self.ref = v.copy()

        def build(w, ref, f, J):
            v_ = w[n:2 * n]
            return ca.vertcat(f, ca.mtimes(J, v_), ca.dot(ref, v_) - 1.0)

        self._compile(2 * n + 2, n, build)
        self.x0 = np.concatenate([y, v, [self.p[self.k_free]], [self.p[self.k_vary]]])
        self.w_ref = None
        self.w_ref = self._left(self.x0)

    def accept(self, x):
        n = self.model.n_states
        v = x[n:2 * n]
        self.ref = v / float(v @ v)  # v_refᵀv = 1 holds at the accepted point
        self.w_ref = self._left(x)
        return x

    def _left(self, x):
        """The unit left null vector of J, oriented like the last point's (so tests stay continuous)."""
        n = self.model.n_states
        J = self.model.jacobian(0.0, x[:n], self._p(x), self.u)
        U, _, _ = np.linalg.svd(J)
        w = U[:, -1]
        return -w if self.w_ref is not None and float(w @ self.w_ref) < 0 else w

    def tests(self, x):

        n = self.model.n_states
        v = x[n:2 * n] / np.linalg.norm(x[n:2 * n])
        w = self._left(x)
        B, _ = _multilinear_forms(self.model)
        # Cusp: the normal form's quadratic coefficient wᵀB(v, v) through zero; Bogdanov-Takens: the
        # null vectors orthogonal (the zero eigenvalue becomes double).
        out = {"cusp": float(w @ np.array(B(x[:n], self._p(x), self.u, v, v)).reshape(-1))}
        if n > 1:
            out["bogdanov_takens"] = float(w @ v)
        return out

    def describe(self, x):
        n = self.model.n_states
        row = {self.name: float(x[-1]), self.free: float(x[-2])}
        row.update({state: float(v) for state, v in zip(self.model.states, x[:n])})
        row.update(residual=float(np.max(np.abs(self.residual(x)))))
        return row


# The strong resonances a Neimark-Sacker curve can meet: κ = cos(2π/q) at 1:q.  At 1:1 and 1:2 the
# multipliers e^{±iθ} meet on the real axis and go on as a real pair μ, 1/μ (a neutral saddle, which
# solves the same equations): the curve ends there; 1:3 and 1:4 are events on the way.
RESONANCES = {"resonance_1_1": 1.0, "resonance_1_2": -1.0, "resonance_1_3": -0.5, "resonance_1_4": 0.0}
ENDING_RESONANCES = ("resonance_1_1", "resonance_1_2")


def _angle(kappa: float) -> float:
    """θ = arccos κ in [0, π]; NaN for a neutral saddle's κ.  A curve's last point, at a 1:1 or 1:2
    resonance, has κ = ±1 to within the corrector's tolerance and the discretization's error, on
    either side: that much past ±1 is the resonance itself."""
    if abs(kappa) > 1.0 + RESONANCE_SLACK:
        return math.nan
    return math.acos(min(1.0, max(-1.0, kappa)))


RESONANCE_SLACK = 1e-6


def _orthonormal(V):
    """An orthonormal basis of the columns of V, each column turned towards V's own (so the
    borders stay continuous along the curve)."""
    Q, R = np.linalg.qr(V)
    return Q * np.where(np.diag(R) < 0, -1.0, 1.0)


class _OrbitCurve:
    """Cyclic folds, period doublings or Neimark-Sacker (torus) points of periodic orbits in two
    parameters: the orbit's shooting system with the second parameter μ free, x = (nodes, T, μ, λ),
    and one more equation g(x) = 0, the minimally augmented test of the discrete Jacobian
    (Govaerts, *Numerical Methods for Bifurcations of Dynamical Equilibria*, 2000; MATCONT's LPC
    and PD curves): g from

        [A  b] [v]   [0]
        [cᵀ 0] [g] = [1],

    with A the Jacobian of the orbit's equations in (nodes, T) (a fold: A singular) or of the
    nodes' continuity with y_M + y_0 in place of periodicity (a period doubling: a multiplier
    -1), and b, c the last point's null vectors.  Its gradient -wᵀA_x v (w from the transposed
    system) is the derivative of the shooting Jacobian along v, by central differences: one more
    pair of sensitivity sweeps per Newton step, and g itself exact.  The point's error estimate
    includes how a finer flow moves g (so the curve, not only the orbit, meets the accuracy).

    **Neimark-Sacker.**  Multipliers e^{±iθ} make M² − 2κM + I singular, κ = cos θ one more unknown
    (Govaerts, Kuznetsov & Dhooge, SIAM J. Sci. Comput. 27, 2005; MATCONT's NS curve):
    x = (nodes, T, κ, μ, λ) and two equations.  In shooting form, over two periods, with S_i the
    segment blocks of the orbit's Jacobian (the model's states; a phase quadrature state aside),

        A(κ) v:  S_{i mod M} v_i − v_{i+1}  (i = 0 … 2M−1),   v_2M − 2κ v_M + v_0,

    a sparse matrix of size n(2M+1), each block used twice (the orbit's node i carries both
    periods' segment i).  Its null space is two-dimensional at the point (v_0 in the real span of
    the multiplier's eigenvector, v_M = M v_0, v_2M = M² v_0), so the border has two columns each
    side and G is 2×2:

        [A  B] [V]   [0 ]
        [Cᵀ 0] [G] = [I₂],       ∂G_ij = −w_iᵀ (∂A) v_j  (W from the transposed system).

    G vanishes on the curve.  There A restricted to the pair's invariant plane commutes with the
    quarter turn J, so dG = P(dα·I + dβ·J)Q with P, Q fixed by the borders: of G's four entries
    only two are independent, and any one column of G is a regular pair (a rotation-scaling of a
    nonzero vector determines it).  The first column (g₁₁, g₂₁) is used: its gradient needs the
    derivative along v₁ alone — each period's copy of the segments perturbed along its own part of
    v₁ (two central differences of the sweep, four sweeps in all, where the two-entry choice of
    MATCONT's diagonal would need eight) — and ∂A/∂κ = −2I in the last rows, exactly.  The
    borders are the last point's orthonormalized V and W.  κ through ±1 is a strong resonance
    (1:1, 1:2): the curve ends on it (beyond, the equations go on as a neutral saddle's, real
    multipliers μ, 1/μ); κ = −1/2, 0 (1:3, 1:4) are events."""

    def _check_curve(self, model, vary: str, free: str, curve_of: str, phase=None):
        if free == vary:
            raise InputError(f"a two-parameter curve needs two different parameters, got {free!r} twice")
        _param_index(model, free)
        if curve_of not in ("fold", "period_doubling", "neimark_sacker"):
            raise InputError("a curve of orbits follows a 'fold', a 'period_doubling' or a 'neimark_sacker', got "
                             f"{curve_of!r}")
        if curve_of == "period_doubling" and phase == "integral":
            raise InputError("a curve of period doublings follows orbits with the Poincaré phase condition "
                             "(phase='poincare')")

    def _setup(self, free, free_value, curve_of, kappa):
        """What _build reads (it runs inside the orbit family's constructor)."""
        if curve_of == "neimark_sacker" and not (kappa is not None and -1.0 < kappa < 1.0):
            raise InputError(f"a Neimark-Sacker curve starts from multipliers e^(±iθ) with κ = cos θ in (-1, 1), got "
                             f"κ = {kappa!r}: a real pair (a neutral saddle) is no torus bifurcation")
        self.free, self.free_value, self.curve_of, self._border = free, float(free_value), curve_of, None
        self.kappa_value = None if kappa is None else float(kappa)
        self.n_tests = 2 if curve_of == "neimark_sacker" else 1

    def _curve_kind(self) -> str:
        return f"{'cyclic_fold' if self.curve_of == 'fold' else self.curve_of}_curve"

    def _build(self, bvp):
        """The orbit's problem with μ an unknown too (and κ, for a Neimark-Sacker curve, on a spare
        parameter), their placeholder rows before λ's."""
        from ..bc import NonlinearBC
        from ..problem import BVP

        base = bvp.bc
        model = bvp.model
        placeholders = {self.free: self.free_value}
        if self.curve_of == "neimark_sacker":
            model = spare_parameter(model, "kappa", "torus")
            placeholders = {model.param_names[-1]: self.kappa_value, **placeholders}
        states, names = bvp.model.states, bvp.model.param_names

        def g(ya, yb, p_):
            rows = base.residual(ya.vector, yb.vector, p_.vector[: len(names)], (states, names))
            return ca.vertcat(rows[: rows.numel() - 1], *[p_[k] - v for k, v in placeholders.items()],
                              rows[rows.numel() - 1])

        unknowns = dict(bvp.unknowns)
        lam = unknowns.pop(self.name)
        unknowns.update({**placeholders, self.name: lam})
        params = {k: v for k, v in bvp.params.items() if k not in unknowns}
        super()._build(BVP(model, bvp.interval, NonlinearBC(g), params=params, unknowns=unknowns,
                           inputs=dict(bvp.inputs), title=bvp.title))

    # -- the test function and its gradient -------------------------------------------------------
    def _matrix(self, J, x):
        """A (square, sparse) from the shooting Jacobian."""
        n, M = self.tr.n, self.tr.M
        if self.curve_of == "neimark_sacker":
            return self._two_periods(J, float(x[-3]))
        size = self._matrix_size()
        if self.curve_of == "fold":
            return J[:size, :size].tocsc()
        A = J[:size, :size].tolil()
        A[n * M:, n * M:] = -A[n * M:, n * M:]  # periodicity y_0 - y_M becomes y_0 + y_M
        return A.tocsc()

    def _model_rows(self):
        """Rows (= node columns) of the model's states in the continuity defects, nodes 0 … M (a
        phase quadrature state, which no multiplier of the orbit belongs to, left out)."""
        n, M, m = self.tr.n, self.tr.M, self.answer_states
        return (np.arange(M + 1)[:, None] * n + np.arange(m)[None, :]).reshape(-1)

    def _two_periods(self, J, kappa):
        """A(κ) of the Neimark-Sacker condition (see the class docstring), size m(2M+1)."""
        from scipy.sparse import coo_matrix

        M, m = self.tr.M, self.answer_states
        index = self._model_rows()
        D = J[index[: m * M], :][:, index].tocoo()  # S_i v_i - v_{i+1}, one period
        k = np.arange(m)
        last = 2 * m * M + k
        size = m * (2 * M + 1)
        rows = np.concatenate([D.row, D.row + m * M, last, last, last])
        cols = np.concatenate([D.col, D.col + m * M, k, m * M + k, 2 * m * M + k])
        data = np.concatenate([D.data, D.data, np.ones(m), np.full(m, -2.0 * kappa), np.ones(m)])
        return coo_matrix((data, (rows, cols)), shape=(size, size)).tocsc()

    def _bordered(self, A):
        from scipy.sparse import bmat, csc_matrix

        B, C = self._border
        return bmat([[A, csc_matrix(B)], [csc_matrix(C.T), None]]).tocsc()

    def _initial_border(self, A):
        """Approximate right and left null vectors of A (n_tests of each) by two steps of inverse
        iteration."""
        from scipy.sparse import identity
        from scipy.sparse.linalg import splu

        size, k = A.shape[0], self.n_tests
        rng = np.random.default_rng(7)  # fixed: the result must not depend on chance
        V, W = rng.standard_normal((size, k)), rng.standard_normal((size, k))
        shift = 1e-10 * max(1.0, float(abs(A).max()))
        lu = splu((A + shift * identity(size, format="csc")).tocsc())
        for _ in range(2):
            V = _orthonormal(lu.solve(V))
            W = _orthonormal(lu.solve(W, trans="T"))
        self._border = (W, V)

    def _test(self, J, x):
        """(g, V, W) at the Jacobian J: the tests (one, or the first column of G), the right
        and left solutions (a column each per test)."""
        from scipy.sparse.linalg import splu

        A = self._matrix(J, x)
        if self._border is None:
            self._initial_border(A)
        B = self._bordered(A)
        k = self.n_tests
        lu = splu(B)
        rhs = np.zeros((B.shape[0], k))
        rhs[-k:, :] = np.eye(k)
        VG = lu.solve(rhs)
        WH = lu.solve(rhs, trans="T")
        return VG[-k:, 0].copy(), VG[:-k, :], WH[:-k, :]

    def _gradient(self, x, V, W):
        """∇_x g_i = -w_iᵀ(∂A/∂x)v₁, from the Jacobian's derivative along v₁ (central differences):
        one direction per copy of the segments in A (a Neimark-Sacker curve's two periods)."""
        if self.curve_of != "neimark_sacker":
            size = self._matrix_size()
            parts = [(np.arange(size), V[:, 0], np.arange(size), W)]
        else:
            M, m = self.tr.M, self.answer_states
            index = self._model_rows()
            # Period c's copy: its nodes are v₁'s entries m·cM … m·(cM + M + 1), its rows W's m·cM … m·(c + 1)M.
            parts = [(index, V[c * m * M: c * m * M + m * (M + 1), 0], index[: m * M], W[c * m * M: (c + 1) * m * M])
                     for c in (0, 1)]
        gradient = np.zeros((W.shape[1], x.size))
        for columns, v, rows, w in parts:
            direction = np.zeros(x.size)
            direction[columns] = v
            eps = 1e-5 * (1.0 + float(np.max(np.abs(x)))) / max(float(np.max(np.abs(v))), 1e-300)
            _, J_plus = self.tr.residual_and_jacobian(x + eps * direction, flow=self.tr.flow)
            _, J_minus = self.tr.residual_and_jacobian(x - eps * direction, flow=self.tr.flow)
            weights = np.zeros((J_plus.shape[0], W.shape[1]))
            weights[rows] = w
            gradient -= ((J_plus - J_minus).T @ weights).T / (2.0 * eps)
        if self.curve_of == "neimark_sacker":
            # ∂A/∂κ: -2I on v_M in the last rows.
            M, m = self.tr.M, self.answer_states
            gradient[:, x.size - 3] += 2.0 * W[2 * m * M:, :].T @ V[m * M: m * (M + 1), 0]
        return gradient

    def _matrix_size(self) -> int:
        """A fold: the orbit's equations in (nodes, T) -- all but the two placeholders; a period
        doubling: the nodes' continuity and periodicity alone."""
        n, M = self.tr.n, self.tr.M
        return self.tr.size - 2 if self.curve_of == "fold" else n * (M + 1)

    # -- the family's system ----------------------------------------------------------------------
    # Its Jacobian has the test functions' rows in place of the placeholders: the engine borders it
    # as it is (not the transcription's whole Jacobian with its last row replaced).
    full_jacobian = None

    def residual(self, x):
        _, J = self.tr.residual_and_jacobian(x)
        r = self.tr.residual(x)
        return np.append(r[: -1 - self.n_tests], self._test(J, x)[0])

    def jacobian(self, x):
        from scipy.sparse import csr_matrix, vstack

        r, J = self.tr.residual_and_jacobian(x)
        self._last_jacobian = (x.tobytes(), J)
        g, V, W = self._test(J, x)
        gradient = self._gradient(x, V, W)
        return np.append(r[: -1 - self.n_tests], g), vstack([J[: -1 - self.n_tests, :], csr_matrix(gradient)]).tocsc()

    def row_weights(self, x):
        return np.append(self.tr.weights(x)[: -1 - self.n_tests], np.ones(self.n_tests))

    branch_end = None  # a curve's orbits shrink only at a codimension-two point, which is not checked

    def tests(self, x):
        out = {} if self.curve_of != "neimark_sacker" else \
            {key: float(x[-3]) - value for key, value in RESONANCES.items()}
        out.update(self._codimension_two_tests(x))
        return out

    def _other_multipliers(self, x):
        """The multipliers less the trivial one (an autonomous orbit's) and those the curve holds on
        the unit circle (a fold's second 1, a period doubling's -1, a torus's pair); None when they
        are not known."""
        try:
            values = np.asarray(self._multipliers(x), dtype=complex)
        except InputError:
            return None
        if not np.all(np.isfinite(values)):
            return None
        values = list(values)

        def drop_nearest(target):
            values.pop(int(np.argmin([abs(v - target) for v in values])))
        if not self.forced:
            drop_nearest(1.0)
        if self.curve_of == "fold":
            drop_nearest(1.0)
        elif self.curve_of == "period_doubling":
            drop_nearest(-1.0)
        else:
            kappa = float(x[-3])
            pair = complex(kappa, math.sqrt(max(0.0, 1.0 - kappa * kappa)))
            drop_nearest(pair)
            drop_nearest(pair.conjugate())
        return np.array(values, dtype=complex)

    def _codimension_two_tests(self, x) -> dict:
        """Where a second multiplier reaches the unit circle along the curve: through -1 (a fold-flip
        point on a curve of folds, a flip-Neimark-Sacker point on a torus curve), through +1 (a
        fold-flip point on a curve of period doublings, a fold-Neimark-Sacker point on a torus
        curve), or a complex pair across it (a fold- or flip-Neimark-Sacker point on the others):
        Π(1 + μ), Π(μ - 1) and Π(|μ|² - 1) over the other multipliers change sign there."""
        values = self._other_multipliers(x)
        if values is None or not values.size:
            return {}
        out = {}
        if self.curve_of != "period_doubling":
            out["fold_flip" if self.curve_of == "fold" else "flip_neimark_sacker"] = float(np.prod(1.0 + values).real)
        if self.curve_of != "fold":
            out["fold_flip" if self.curve_of == "period_doubling" else "fold_neimark_sacker"] = \
                float(np.prod(values - 1.0).real)
        pairs = values[values.imag > 1e-7 * np.maximum(1.0, np.abs(values))]
        if pairs.size and self.curve_of != "neimark_sacker":
            key = "fold_neimark_sacker" if self.curve_of == "fold" else "flip_neimark_sacker"
            out[key] = float(np.prod(np.abs(pairs) ** 2 - 1.0))
        return out

    CODIMENSION_TWO = {"fold_flip": "fold-flip", "fold_neimark_sacker": "fold-Neimark-Sacker",
                       "flip_neimark_sacker": "flip-Neimark-Sacker"}

    def locate(self, engine, key, old, new, value_old, value_new):
        """A strong resonance on a Neimark-Sacker curve (at 1:1 and 1:2 the curve ends on it), or a
        codimension-two point where a second multiplier reaches the unit circle."""
        x = engine.locate(key, old, new, value_old, value_new)
        if key in self.CODIMENSION_TWO:
            values = self._other_multipliers(x)
            # What crossed: a real multiplier through ±1, or (a torus branching off a fold or a
            # period doubling) a complex pair across the unit circle.
            real_target = {("fold_flip", "fold"): -1.0, ("fold_flip", "period_doubling"): 1.0,
                           ("flip_neimark_sacker", "neimark_sacker"): -1.0,
                           ("fold_neimark_sacker", "neimark_sacker"): 1.0}.get((key, self.curve_of))
            if values is None or not values.size:
                crossing = complex(math.nan, math.nan)
            elif real_target is not None:
                crossing = values[int(np.argmin(np.abs(values - real_target)))]
            else:
                crossing = values[int(np.argmin(np.abs(np.abs(values) - 1.0) + (values.imag <= 0)))]
            where = f"{self.name} = {x[-1]:.10g}, {self.free} = {x[-2]:.10g}"
            point = engine._special_point(x)
            point.pop("multiplier", None)
            detail = (f"{self.CODIMENSION_TWO[key]} point at {where}: a second multiplier reaches the unit circle on "
                      f"the {self.kind.replace('_', ' ')} ({crossing.real:.6g}{crossing.imag:+.6g}i)")
            return {"kind": key, self.name: float(x[-1]), self.free: float(x[-2]), **self.event_state(x), **point,
                    "multiplier": [float(crossing.real), float(crossing.imag)], "detail": detail}
        q = key.rsplit("_", 1)[1]
        kappa = float(x[-3])
        where = f"{self.name} = {x[-1]:.10g}, {self.free} = {x[-2]:.10g}"
        point = engine._special_point(x)
        point.pop("multiplier", None)  # the one nearest +1 (a fold's): not the pair that resonates
        angle = {"1": "0", "2": "π", "3": "2π/3", "4": "π/2"}[q]
        detail = f"1:{q} resonance at {where}: the multipliers e^(±iθ) reach θ = {angle} (κ = {kappa:.10g})"
        event = {"kind": key, self.name: float(x[-1]), self.free: float(x[-2]), "kappa": kappa,
                 "theta": _angle(kappa), **self.event_state(x), **point}
        if key in ENDING_RESONANCES:
            detail += (f": they meet at {'+' if q == '1' else '-'}1 and go on as a real pair μ, 1/μ (a neutral saddle, "
                       "no torus bifurcation); the Neimark-Sacker curve ends here")
            if q == "1" and not self.forced:
                # κ = 1 with the trivial multiplier solves the same equations along the curve of
                # cyclic folds (a double multiplier 1), which crosses this one here.
                detail += " (the curve of cyclic folds crosses it: the branch point reported with it)"
            event["end_point"] = x  # read (and removed) by the engine: the branch ends on this point
        event["detail"] = detail
        return event

    def accept(self, x):
        self.free_value = float(x[-2])
        self.params[self.free] = self.free_value  # the phase condition is renewed at this μ
        if self.curve_of == "neimark_sacker":
            self.kappa_value = float(x[-3])
        x = super().accept(x)
        _, J = self.tr.residual_and_jacobian(x)
        _, V, W = self._test(J, x)
        self._border = (_orthonormal(W), _orthonormal(V))
        return x

    def error(self, x, lu, accuracy):
        Y, pu = self.tr.unpack(x)
        scale = state_scales(self.tr, Y, self.tr.q_of(pu))
        scale[self.answer_states:] = np.inf
        n_rows, k = self.tr.n_rows_bc, self.n_tests

        def extra_rows(flow):
            # The tests with the other flow, whole: what they leave at x counts like the defects'
            # residual does (the corrector's tolerance on g can leave κ 1e-8 off on its own).
            rows = np.zeros(n_rows)
            with np.errstate(all="ignore"):
                rows[-1 - k:-1] = self._test(self.tr.residual_and_jacobian(x, flow=self._with_sensitivities(flow))[1],
                                             x)[0]
            return rows

        return estimate(self.tr, x, lu, accuracy, scale, extra_rows=extra_rows)

    def _with_sensitivities(self, flow):
        """``flow``, or its twin with the unknowns' sensitivities (g reads the period's column too;
        the error estimate's finer flow is built without them)."""
        if tuple(flow.sens_index) == tuple(self.tr.unknown_index):
            return flow
        own = self.tr.flow.__dict__.get("_refined_with_sensitivities")
        if own is None:
            from ..integrators import refined

            own = refined(self.tr.flow, self.tr.unknown_index)
            self.tr.flow.__dict__["_refined_with_sensitivities"] = own
        return own

    def describe(self, x):
        row = super().describe(x)
        out = {self.name: row.pop(self.name), self.free: float(x[-2])}
        if self.curve_of == "neimark_sacker":
            kappa = float(x[-3])
            theta = _angle(kappa)
            out.update(period=row.pop("period"), kappa=kappa, theta=theta, rotation_number=theta / (2 * math.pi))
        return {**out, **row}

    def event_state(self, x) -> dict:
        return {}

    def polish(self, x, max_iter: int = 30):
        """Newton with λ fixed from the event's point onto the discrete curve; the point, or InputError."""
        from scipy.sparse.linalg import splu

        from .engine import _augmented

        for _ in range(max_iter):
            r, J = self.jacobian(x)
            if np.max(np.abs(r * self.row_weights(x))) <= 1e-12:
                break
            row = np.zeros(x.size)
            row[-1] = 1.0
            x = x - splu(_augmented(J, row)).solve(np.append(r, 0.0))
        else:
            if not np.max(np.abs(self.residual(x) * self.row_weights(x))) <= 1e-9:
                raise InputError(f"the {self.kind.replace('_', ' ')} does not start at the given point: its extended "
                                 "system is not solved there (give a fold, period-doubling or Neimark-Sacker event of "
                                 "this orbit's branch)")
        if self.curve_of == "neimark_sacker" and not -1.0 < x[-3] < 1.0:
            raise InputError(f"the Neimark-Sacker curve does not start at the given point: its equations are solved "
                             f"there by κ = {x[-3]:.6g}, real multipliers μ, 1/μ (a neutral saddle, no torus "
                             "bifurcation)")
        return self.accept(x)


class OrbitCurveFamily(_OrbitCurve, PeriodicFamily):
    """A curve of cyclic folds, period doublings or Neimark-Sacker points of autonomous orbits (see
    _OrbitCurve; ``kappa``: the starting cos θ of a Neimark-Sacker curve)."""

    def __init__(self, model, vary, free, free_value, y_nodes, period, params, inputs=None, *, curve_of,
                 phase="poincare", kappa=None, **options):
        self._check_curve(model, vary, free, curve_of, phase)
        self._setup(free, free_value, curve_of, kappa)
        super().__init__(model, vary, y_nodes, period, params, inputs, phase=phase, **options)
        self.kind = self._curve_kind()


class ForcedCurveFamily(_OrbitCurve, ForcedFamily):
    """A curve of cyclic folds, period doublings or Neimark-Sacker points of forced responses (see
    _OrbitCurve)."""

    def __init__(self, model, vary, free, free_value, y_nodes, period, params, inputs=None, *, curve_of, kappa=None,
                 **options):
        self._check_curve(model, vary, free, curve_of)
        self._setup(free, free_value, curve_of, kappa)
        super().__init__(model, vary, y_nodes, period, params, inputs, **options)
        self.kind = self._curve_kind()
