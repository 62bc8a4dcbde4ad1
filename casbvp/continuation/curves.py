"""Curves of special points in two parameters: Hopf points and folds of equilibria, with their
codimension-two points (Bautin, Bogdanov-Takens, zero-Hopf, cusp) as events; cyclic folds and
period doublings of periodic orbits.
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
from .families import ForcedFamily, PeriodicFamily, _param_index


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


class _OrbitCurve:
    """Cyclic folds or period doublings of periodic orbits in two parameters: the orbit's shooting
    system with the second parameter μ free, x = (nodes, T, μ, λ), and one more equation g(x) = 0,
    the minimally augmented test of the discrete Jacobian (Govaerts, *Numerical Methods for
    Bifurcations of Dynamical Equilibria*, 2000; MATCONT's LPC and PD curves): g from

        [A  b] [v]   [0]
        [cᵀ 0] [g] = [1],

    with A the Jacobian of the orbit's equations in (nodes, T) (a fold: A singular) or of the
    nodes' continuity with y_M + y_0 in place of periodicity (a period doubling: a multiplier
    -1), and b, c the last point's null vectors.  Its gradient -wᵀA_x v (w from the transposed
    system) is the derivative of the shooting Jacobian along v, by central differences: one more
    pair of sensitivity sweeps per Newton step, and g itself exact.  The point's error estimate
    includes how a finer flow moves g (so the curve, not only the orbit, meets the accuracy)."""

    def _check_curve(self, model, vary: str, free: str, curve_of: str, phase=None):
        if free == vary:
            raise InputError(f"a two-parameter curve needs two different parameters, got {free!r} twice")
        _param_index(model, free)
        if curve_of not in ("fold", "period_doubling"):
            raise InputError(f"a curve of orbits follows a 'fold' or a 'period_doubling', got {curve_of!r}")
        if curve_of == "period_doubling" and phase == "integral":
            raise InputError("a curve of period doublings follows orbits with the Poincaré phase condition "
                             "(phase='poincare')")

    def _build(self, bvp):
        """The orbit's problem with μ an unknown too, its placeholder row before λ's."""
        from ..bc import NonlinearBC
        from ..problem import BVP

        free, value = self.free, self.free_value
        base = bvp.bc
        states, names = bvp.model.states, bvp.model.param_names

        def g(ya, yb, p_):
            rows = base.residual(ya.vector, yb.vector, p_.vector, (states, names))
            return ca.vertcat(rows[: rows.numel() - 1], p_[free] - value, rows[rows.numel() - 1])

        unknowns = dict(bvp.unknowns)
        lam = unknowns.pop(self.name)
        unknowns.update({free: value, self.name: lam})
        params = {k: v for k, v in bvp.params.items() if k not in unknowns}
        super()._build(BVP(bvp.model, bvp.interval, NonlinearBC(g), params=params, unknowns=unknowns,
                           inputs=dict(bvp.inputs), title=bvp.title))

    # -- the test function and its gradient -------------------------------------------------------
    def _matrix(self, J):
        """A (square, sparse) from the shooting Jacobian: its first rows and columns (_matrix_size)."""
        n, M = self.tr.n, self.tr.M
        size = self._matrix_size()
        if self.curve_of == "fold":
            return J[:size, :size].tocsc()
        A = J[:size, :size].tolil()
        A[n * M:, n * M:] = -A[n * M:, n * M:]  # periodicity y_0 - y_M becomes y_0 + y_M
        return A.tocsc()

    def _bordered(self, A):
        from scipy.sparse import bmat, csc_matrix

        b, c = self._border
        return bmat([[A, csc_matrix(b[:, None])], [csc_matrix(c[None, :]), None]]).tocsc()

    def _initial_border(self, A):
        """Approximate right and left null vectors of A by two steps of inverse iteration."""
        from scipy.sparse.linalg import splu

        size = A.shape[0]
        rng = np.random.default_rng(7)  # fixed: the result must not depend on chance
        v, w = rng.standard_normal(size), rng.standard_normal(size)
        shift = 1e-10 * max(1.0, float(abs(A).max()))
        from scipy.sparse import identity

        lu = splu((A + shift * identity(size, format="csc")).tocsc())
        for _ in range(2):
            v = lu.solve(v)
            v /= np.linalg.norm(v)
            w = lu.solve(w, trans="T")
            w /= np.linalg.norm(w)
        self._border = (w, v)

    def _test(self, J):
        """(g, v, w) at the Jacobian J."""
        from scipy.sparse.linalg import splu

        A = self._matrix(J)
        if self._border is None:
            self._initial_border(A)
        B = self._bordered(A)
        lu = splu(B)
        rhs = np.zeros(B.shape[0])
        rhs[-1] = 1.0
        vg = lu.solve(rhs)
        wh = lu.solve(rhs, trans="T")
        return float(vg[-1]), vg[:-1], wh[:-1]

    def _gradient(self, x, v, w):
        """∇_x g = -wᵀ(∂A/∂x)v, from the Jacobian's derivative along v (central differences)."""
        size = self._matrix_size()
        direction = np.zeros(x.size)
        direction[:size] = v
        eps = 1e-5 * (1.0 + float(np.max(np.abs(x)))) / max(float(np.max(np.abs(v))), 1e-300)
        _, J_plus = self.tr.residual_and_jacobian(x + eps * direction, flow=self.tr.flow)
        _, J_minus = self.tr.residual_and_jacobian(x - eps * direction, flow=self.tr.flow)
        weights = np.zeros(J_plus.shape[0])
        weights[:size] = w
        return -((J_plus - J_minus).T @ weights) / (2.0 * eps)

    def _matrix_size(self) -> int:
        """A fold: the orbit's equations in (nodes, T) -- all but the two placeholders; a period
        doubling: the nodes' continuity and periodicity alone."""
        n, M = self.tr.n, self.tr.M
        return self.tr.size - 2 if self.curve_of == "fold" else n * (M + 1)

    # -- the family's system ----------------------------------------------------------------------
    def residual(self, x):
        _, J = self.tr.residual_and_jacobian(x)
        r = self.tr.residual(x)
        return np.append(r[:-2], self._test(J)[0])

    def jacobian(self, x):
        from scipy.sparse import csr_matrix, vstack

        r, J = self.tr.residual_and_jacobian(x)
        self._last_jacobian = (x.tobytes(), J)
        g, v, w = self._test(J)
        gradient = self._gradient(x, v, w)
        return np.append(r[:-2], g), vstack([J[:-2, :], csr_matrix(gradient[None, :])]).tocsc()

    def row_weights(self, x):
        return np.append(self.tr.weights(x)[:-2], 1.0)

    branch_end = None  # a curve's orbits shrink only at a codimension-two point, which is not checked

    def tests(self, x):
        return {}

    def accept(self, x):
        self.free_value = float(x[-2])
        self.params[self.free] = self.free_value  # the phase condition is renewed at this μ
        x = super().accept(x)
        _, J = self.tr.residual_and_jacobian(x)
        _, v, w = self._test(J)
        self._border = (w / np.linalg.norm(w), v / np.linalg.norm(v))
        return x

    def error(self, x, lu, accuracy):
        Y, pu = self.tr.unpack(x)
        scale = state_scales(self.tr, Y, self.tr.q_of(pu))
        scale[self.answer_states:] = np.inf
        g_here = self._test(self.tr.residual_and_jacobian(x)[1])[0]
        n_rows = self.tr.n_rows_bc

        def extra_rows(flow):
            rows = np.zeros(n_rows)
            with np.errstate(all="ignore"):
                rows[-2] = self._test(self.tr.residual_and_jacobian(x, flow=self._with_sensitivities(flow))[1])[0] \
                    - g_here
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
        return {self.name: row.pop(self.name), self.free: float(x[-2]), **row}

    def event_state(self, x) -> dict:
        return {}

    def polish(self, x, max_iter: int = 30):
        """Newton with λ fixed from the event's point onto the discrete curve; the point, or InputError."""
        from scipy.sparse.linalg import splu

        from .engine import _augmented

        for _ in range(max_iter):
            r, J = self.jacobian(x)
            if np.max(np.abs(r * self.row_weights(x))) <= 1e-12:
                return self.accept(x)
            row = np.zeros(x.size)
            row[-1] = 1.0
            x = x - splu(_augmented(J, row)).solve(np.append(r, 0.0))
        if not np.max(np.abs(self.residual(x) * self.row_weights(x))) <= 1e-9:
            raise InputError(f"the {self.kind.replace('_', ' ')} does not start at the given point: its extended "
                             "system is not solved there (give a fold or period-doubling event of this orbit's branch)")
        return self.accept(x)


class OrbitCurveFamily(_OrbitCurve, PeriodicFamily):
    """A curve of cyclic folds or period doublings of autonomous orbits (see _OrbitCurve)."""

    def __init__(self, model, vary, free, free_value, y_nodes, period, params, inputs=None, *, curve_of,
                 phase="poincare", **options):
        self._check_curve(model, vary, free, curve_of, phase)
        self.free, self.free_value, self.curve_of, self._border = free, float(free_value), curve_of, None
        super().__init__(model, vary, y_nodes, period, params, inputs, phase=phase, **options)
        self.kind = f"{'cyclic_fold' if curve_of == 'fold' else 'period_doubling'}_curve"


class ForcedCurveFamily(_OrbitCurve, ForcedFamily):
    """A curve of cyclic folds or period doublings of forced responses (see _OrbitCurve)."""

    def __init__(self, model, vary, free, free_value, y_nodes, period, params, inputs=None, *, curve_of, **options):
        self._check_curve(model, vary, free, curve_of)
        self.free, self.free_value, self.curve_of, self._border = free, float(free_value), curve_of, None
        super().__init__(model, vary, y_nodes, period, params, inputs, **options)
        self.kind = f"{'cyclic_fold' if curve_of == 'fold' else 'period_doubling'}_curve"
