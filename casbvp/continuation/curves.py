"""Curves of equilibria's special points in two parameters: Hopf points and folds, with their
codimension-two points (Bautin, Bogdanov-Takens, zero-Hopf, cusp) as events.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import InputError
from ..models.ode import Model
from ..stability import first_lyapunov_coefficient, hopf_criticality, _multilinear_forms
from .engine import _augmented
from .families import _param_index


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
