"""Continuation of equilibria, periodic orbits and BVP solutions in one parameter.

One engine for every family: the unknowns ``x`` end with the continuation parameter λ, the
family supplies ``F(x)`` (one row fewer than unknowns) and its sparse Jacobian, and the engine
follows ``F(x) = 0`` by

* pseudo-arclength (Keller): tangent predictor, Newton corrector on ``[F(x); τᵀW(x - x_pred)]``,
  so folds (turning points) are passed: the tangent's λ-component changes sign there;
* natural parameter: λ fixed at each step, which stops at a fold.

Step-size control halves a failed step and lengthens an easy one.  Events: folds (sign change of
dλ/ds), branch points (sign change of the augmented Jacobian's determinant without a fold),
Hopf points of equilibria (a complex pair crossing the imaginary axis, located by the Illinois
method along the branch to a tenth of a nano-unit in the real part), and reaching the target.
The branch is a pandas DataFrame, one row per point; it can be resumed from its last point.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ._time_limit import deadline_of
from .bc import LinearBC, NonlinearBC
from .errors import InputError
from .models.ode import Model
from .problem import BVP


# -- parameters -----------------------------------------------------------------------------------
HOMOTOPIES = ("homotopy:bc", "homotopy:nonlinear")
# Above this many states the Liouville check of each orbit on a branch (a tight integration of
# the trace of the Jacobian) costs more than the point itself and is left out.
LIOUVILLE_MAX_STATES = 20


def _param_index(model: Model, name: str) -> int:
    if name not in model.param_names:
        raise InputError(f"unknown parameter {name!r} to continue in; expected one of: "
                         f"{', '.join(model.param_names) or '(none)'}; for a BVP also " + ", ".join(HOMOTOPIES)
                         + " or a boundary value such as v1(b)")
    return model.param_names.index(name)


def homotopy_model(model: Model, kind: str) -> Model:
    """The model with one more parameter ``homotopy`` (s):

    * ``"bc"``: the same right-hand side (s only scales the conditions' values);
    * ``"nonlinear"``: ``f(0) + J₀·y + s·(f(y) - f(0) - J₀·y)`` with J₀ the Jacobian at y = 0 — the
      linear problem at s = 0, the model at s = 1 (for a chain: k3, c3 and gamma scaled by s).
    """
    key = f"_homotopy_{kind}"
    cached = model.__dict__.get(key)
    if cached is not None:
        return cached
    name = "homotopy"
    while name in model.param_names or name in model.states or name in model.inputs:
        name += "_"
    n_p = len(model.param_names)
    zero = ca.DM.zeros(model.n_states)

    def rhs(t, y, p, u):
        s = p[name]
        base = p.vector[:n_p]
        f = model.rhs_function(t, y.vector, base, u.vector)
        if kind == "bc":
            return f
        f0 = model.rhs_function(t, zero, base, u.vector)
        J0 = ca.substitute(ca.jacobian(model.rhs_function(t, y.vector, base, u.vector), y.vector), y.vector, zero)
        linear = f0 + ca.mtimes(J0, y.vector)
        return linear + s * (f - linear)

    wrapped = Model(model.states, rhs, {**model.defaults, name: 1.0}, model.inputs, name=f"{model.name}_{kind}_homotopy",
                    pairs=model.pairs, aliases=model.aliases, units=model.units, positive=model.positive)
    model.__dict__[key] = wrapped
    return wrapped


# -- the engine -------------------------------------------------------------------------------------
@dataclass
class _Point:
    x: np.ndarray
    tangent: np.ndarray
    ds: float
    det_sign: float


@dataclass
class Settings:
    to: float
    ds: float
    ds_min: float
    ds_max: float
    max_steps: int
    arclength: bool
    tol: float
    max_corrector: int = 8
    progress: bool = False
    deadline: float | None = None
    window: tuple | None = None
    max_norm: float = 1e8
    mirror: float | None = None


def _det_sign(lu) -> float:
    """Sign of det of the matrix factorized by scipy's splu (P_r A P_c = L U, L unit lower)."""
    diag = lu.U.diagonal()
    sign = float(np.prod(np.sign(diag)))
    return sign * _parity(lu.perm_r) * _parity(lu.perm_c)


def _parity(perm: np.ndarray) -> float:
    perm = np.asarray(perm)
    seen = np.zeros(perm.size, dtype=bool)
    sign = 1.0
    for i in range(perm.size):
        if seen[i]:
            continue
        j, length = i, 0
        while not seen[j]:
            seen[j] = True
            j = perm[j]
            length += 1
        if length % 2 == 0:
            sign = -sign
    return sign


def _augmented(J, row):
    from scipy.sparse import csr_matrix, vstack

    return vstack([J, csr_matrix(row.reshape(1, -1))]).tocsc()


class Engine:
    """Pseudo-arclength / natural continuation of ``family`` (see the module docstring)."""

    def __init__(self, family, settings: Settings):
        self.family = family
        self.s = settings

    def weights(self, x) -> np.ndarray:
        """Squared inverse scales of the inner product: the states count as their RMS, λ as itself."""
        d = self.family.variable_scale(x)
        w = 1.0 / d ** 2
        w[:-1] /= max(1, x.size - 1)
        return w

    def tangent(self, x, previous=None, direction: float = 1.0):
        from scipy.sparse.linalg import splu

        _, J = self.family.jacobian(x)
        if previous is None:
            row = np.zeros(x.size)
            row[-1] = 1.0
            rhs_last = direction
        else:
            row = previous * self.weights(x)
            rhs_last = 1.0
        try:
            lu = splu(_augmented(J, row))
        except RuntimeError:
            return None, 0.0
        b = np.zeros(x.size)
        b[-1] = rhs_last
        t = lu.solve(b)
        norm = math.sqrt(float(np.sum(self.weights(x) * t * t)))
        if not (norm > 0 and math.isfinite(norm)):
            return None, 0.0
        t /= norm
        # The determinant's sign of [J; τᵀ] itself (not of the system used to find τ).
        try:
            sign = _det_sign(splu(_augmented(J, t * self.weights(x))))
        except RuntimeError:
            sign = 0.0
        return t, sign

    def correct(self, x_pred, tangent, natural: bool):
        """Newton on [F; constraint] from the prediction; the converged x or None."""
        from scipy.sparse.linalg import splu

        x = x_pred.copy()
        w = self.weights(x_pred)
        previous = math.inf
        for iteration in range(self.s.max_corrector):
            F, J = self.family.jacobian(x)
            if not (np.all(np.isfinite(F)) and np.all(np.isfinite(J.data))):
                return None, iteration
            size = float(np.max(np.abs(F * self.family.row_weights(x)))) if F.size else 0.0
            if natural:
                row = np.zeros(x.size)
                row[-1] = 1.0
                constraint = x[-1] - x_pred[-1]
            else:
                row = tangent * w
                constraint = float(row @ (x - x_pred))
            if size <= self.s.tol and abs(constraint) <= 1e-12 * (1.0 + abs(x[-1])) and iteration > 0:
                return x, iteration
            if iteration > 1 and size > 0.5 * previous:
                return None, iteration  # not contracting: the step is too long
            previous = size
            try:
                lu = splu(_augmented(J, row))
            except RuntimeError:
                return None, iteration
            dx = -lu.solve(np.append(F, constraint))
            if not np.all(np.isfinite(dx)):
                return None, iteration
            x = x + dx
            scaled_step = float(np.max(np.abs(dx) / self.family.variable_scale(x)))
            if scaled_step <= 1e-13:
                F = self.family.residual(x)
                size = float(np.max(np.abs(F * self.family.row_weights(x)))) if F.size else 0.0
                return (x, iteration + 1) if size <= self.s.tol else (None, iteration + 1)
        F = self.family.residual(x)
        size = float(np.max(np.abs(F * self.family.row_weights(x)))) if F.size else 0.0
        return (x, self.s.max_corrector) if np.isfinite(size) and size <= self.s.tol else (None, self.s.max_corrector)

    def run(self, x0, tangent0=None, ds0=None, on_point=None, start_index: int = 0, grow: bool = False):
        """Follow the branch from the solved point x0; calls ``on_point(index, x, info)``.

        Returns the list of events (dicts) and the reason the run stopped.
        """
        s = self.s
        self.steps = 0  # attempted steps, accepted or not: the work a run is budgeted in
        self.limit = None  # "steps" or "time" when max_steps or the deadline ended the run
        direction = 1.0 if s.to >= x0[-1] else -1.0
        x0 = self.family.accept(x0)
        if tangent0 is None:
            tangent0, sign0 = self.tangent(x0, direction=direction)
        else:
            _, sign0 = self.tangent(x0, previous=tangent0)
        if tangent0 is None:
            return [], "the Jacobian at the starting point is singular: no tangent"
        if start_index == 0:
            if grow:
                # Away from the small orbit (a Hopf start): the direction in which the states spread.
                flip = float(np.dot(tangent0[:-1], self.family.spread_direction(x0))) < 0
            else:
                flip = tangent0[-1] * direction < 0
            if flip:  # the determinant of [J; τᵀ] changes sign with τ
                tangent0, sign0 = -tangent0, -sign0
        current = _Point(x0, tangent0, ds0 or s.ds, sign0)
        events = []
        index = start_index
        info = self.family.describe(x0)
        tests = self.family.tests(x0)
        if on_point:
            on_point(index, current, {**info, "ds": current.ds, "corrector_iterations": 0})
        stop = f"{s.max_steps} steps made (max_steps)"
        if start_index > 0 and abs(x0[-1] - s.to) <= 1e-12 * (1.0 + abs(s.to)):
            self.last = current  # a resumed branch that had already arrived
            events.append({"kind": "target", "index": start_index, self.family.name: float(x0[-1]),
                           "detail": f"{self.family.name} = {s.to:g} reached"})
            return events, "target reached"
        for _ in range(s.max_steps):
            if s.deadline is not None and time.perf_counter() > s.deadline:
                stop = f"time limit reached at {self.family.name} = {current.x[-1]:.8g}"
                self.limit = "time"
                events.append({"kind": "stopped", "index": index, self.family.name: float(current.x[-1]), "detail": stop})
                break
            self.steps += 1
            ds = current.ds
            if s.arclength:
                x_pred = current.x + ds * current.tangent
            elif abs(current.tangent[-1]) > 1e-12:
                x_pred = current.x + current.tangent * (ds * direction / current.tangent[-1])
            else:
                x_pred = None  # at a fold: no step in λ exists
            target_crossed = False
            goal = s.to
            if x_pred is not None and s.mirror is not None and (current.x[-1] - s.mirror) * (x_pred[-1] - s.mirror) < 0:
                goal = s.mirror  # the mirror image of the target (a symmetric problem): as good
            if x_pred is not None and ((x_pred[-1] - s.to) * direction > 0 or goal != s.to):
                # Land on the target exactly: a natural step there.
                x_pred = current.x + current.tangent * ((goal - current.x[-1]) / current.tangent[-1]) \
                    if abs(current.tangent[-1]) > 1e-12 else x_pred
                target_crossed = True
            x_new, iterations = (None, 0) if x_pred is None else self.correct(
                x_pred, current.tangent, natural=(not s.arclength) or target_crossed)
            where = f"{self.family.name} = {current.x[-1]:.8g}"

            def shrink(reason: str, restore: bool) -> bool:
                """Halve the step for another try; False (and the stop recorded) at the smallest one."""
                nonlocal stop
                if ds * 0.5 < s.ds_min:
                    stop = reason
                    events.append({"kind": "stopped", "index": index, self.family.name: float(current.x[-1]),
                                   "detail": reason})
                    return False
                current.ds = ds * 0.5
                if restore:
                    self.family.accept(current.x)  # back to the reference of the last accepted point
                return True

            if x_new is None:
                if shrink(f"the corrector failed with the smallest step ({s.ds_min:g}) at {where}"
                          + ("; natural continuation cannot pass a fold: use arclength" if not s.arclength else ""),
                          restore=False):
                    continue
                break
            try:
                x_new = self.family.accept(x_new)
            except InputError:
                x_new = None  # e.g. a trial orbit with a negative period: not a point of the branch
            if x_new is None:
                if shrink(f"the corrector left the valid region at {where}", restore=True):
                    continue
                break
            size = float(np.max(np.abs(x_new[:-1]))) if x_new.size > 1 else 0.0
            if size > s.max_norm:
                stop = (f"the branch runs off to |state| = {size:.3g} at {self.family.name} = {x_new[-1]:.8g} "
                        f"(beyond {s.max_norm:g}): it is unbounded here")
                events.append({"kind": "stopped", "index": index, self.family.name: float(x_new[-1]), "detail": stop})
                break
            t_new, sign_new = self.tangent(x_new, previous=current.tangent)
            if t_new is None:
                stop = f"singular Jacobian at {self.family.name} = {x_new[-1]:.8g}"
                events.append({"kind": "stopped", "index": index + 1, self.family.name: float(x_new[-1]), "detail": stop})
                break
            if s.arclength and not target_crossed and not self._close_enough(current, x_new, x_pred, t_new, ds):
                # The corrector landed far from the prediction or on a turned branch: a step this
                # long risks jumping to another part of the curve.
                if shrink(f"the branch turns too sharply to follow at {where}", restore=True):
                    continue
                break
            if s.window is not None and not (s.window[0] <= x_new[-1] <= s.window[1]):
                stop = (f"{self.family.name} = {x_new[-1]:.8g} left the window [{s.window[0]:g}, {s.window[1]:g}]: "
                        "the branch does not reach the target there")
                events.append({"kind": "stopped", "index": index, self.family.name: float(current.x[-1]), "detail": stop})
                break
            tests_new = self.family.tests(x_new)
            index += 1
            grow = 1.5 if iterations <= 3 else (1.0 if iterations <= 5 else 0.7)
            new = _Point(x_new, t_new, min(s.ds_max, ds * grow), sign_new)
            found = self._events(current, new, tests, tests_new, index)
            events.extend(found)
            info = self.family.describe(x_new)
            info.update(ds=ds, corrector_iterations=iterations,
                        event=",".join(e["kind"] for e in found if e["index"] == index) or "")
            if on_point:
                on_point(index, new, info)
            if s.progress:
                print(f"continuation ({self.family.kind}) {self.family.name}: point {index}, {self.family.name} = {x_new[-1]:.8g} "
                      f"(target {s.to:g}), ds {ds:.3g}", file=sys.stderr)
            current, tests = new, tests_new
            if target_crossed or abs(x_new[-1] - s.to) <= 1e-12 * (1.0 + abs(s.to)):
                events.append({"kind": "target", "index": index, self.family.name: float(x_new[-1]),
                               "detail": f"{self.family.name} = {goal:g} reached"})
                stop = "target reached" if goal == s.to else "mirror target reached"
                break
        else:
            self.limit = "steps"
        self.last = current
        return events, stop

    # Largest turn of the tangent in one step (60°) and largest corrector move (in units of ds): a
    # guard against jumping across to another part of the curve, loose enough not to crawl
    # through the sharp turns of long-horizon BVP branches.
    MIN_TANGENT_COSINE = 0.5
    MAX_CORRECTION = 1.5

    def _close_enough(self, current: _Point, x_new, x_pred, t_new, ds) -> bool:
        w = self.weights(current.x)
        cosine = float(np.sum(w * current.tangent * t_new))
        moved = math.sqrt(float(np.sum(w * (x_new - x_pred) ** 2)))
        return cosine >= self.MIN_TANGENT_COSINE and moved <= self.MAX_CORRECTION * ds

    def _events(self, old: _Point, new: _Point, tests_old, tests_new, index):
        events = []
        name = self.family.name
        fold = old.tangent[-1] * new.tangent[-1] < 0
        if fold:
            # Turning point: dλ/ds changes sign; λ there from the secant of the two tangents' λ-parts.
            w = old.tangent[-1] / (old.tangent[-1] - new.tangent[-1])
            value = (1 - w) * old.x[-1] + w * new.x[-1]
            events.append({"kind": "fold", "index": index, name: float(value),
                           "detail": f"fold (turning point) between {name} = {old.x[-1]:.8g} and {new.x[-1]:.8g}: "
                                     "the branch turns back"})
        if old.det_sign * new.det_sign < 0 and not fold:
            events.append({"kind": "branch_point", "index": index, name: float(new.x[-1]),
                           "detail": f"possible branch point between {name} = {old.x[-1]:.8g} and {new.x[-1]:.8g}: "
                                     "the augmented Jacobian's determinant changed sign without a fold "
                                     "(another branch crosses this one)"})
        for key, value_old in tests_old.items():
            value_new = tests_new.get(key)
            if value_new is None or not (np.isfinite(value_old) and np.isfinite(value_new)):
                continue
            if value_old * value_new < 0:
                located = self.family.locate(self, key, old, new, value_old, value_new)
                located["index"] = index
                events.append(located)
        return events

    def locate(self, key, old: _Point, new: _Point, value_old, value_new, tol=1e-13, max_iter=60):
        """Zero of test function ``key`` between two points: the Illinois variant of regula falsi in
        the arclength c from ``old`` along its tangent, each trial corrected back onto the branch
        (on the plane ``τᵀW(x - x_old - c·τ) = 0``)."""
        a, b = 0.0, float(np.sqrt(np.sum(self.weights(old.x) * (new.x - old.x) ** 2)))
        fa, fb = value_old, value_new
        best = new.x
        side = 0
        for _ in range(max_iter):
            c = (a * fb - b * fa) / (fb - fa)
            x_c, _ = self.correct(old.x + c * old.tangent, old.tangent, natural=False)
            if x_c is None:
                break
            fc = self.family.tests(x_c)[key]
            best = x_c
            if abs(fc) <= tol or abs(b - a) <= 1e-15 * max(1.0, abs(b)):
                break
            if fc * fb > 0:
                b, fb = c, fc
                if side == -1:
                    fa *= 0.5
                side = -1
            else:
                a, fa = c, fc
                if side == 1:
                    fb *= 0.5
                side = 1
        return best


# -- families ---------------------------------------------------------------------------------------
class EquilibriumFamily:
    """x = (y, λ), F = f(t0, y, p(λ), u)."""

    kind = "equilibrium"

    def __init__(self, model: Model, param: str, params=None, inputs=None):
        self.model = model
        self.name = param
        self.k = _param_index(model, param)
        self.p = model.param_values(params)
        self.u = model.input_values(inputs)
        y, p = model.y, model.p
        f = model.rhs_function(0.0, y, p, ca.DM(self.u))
        self._F = ca.Function("equilibrium_family", [y, p], [f, ca.jacobian(f, y), ca.jacobian(f, p)[:, self.k]])

    def _p(self, lam):
        p = self.p.copy()
        p[self.k] = lam
        return p

    def residual(self, x):
        return np.array(self._F(x[:-1], self._p(x[-1]))[0]).reshape(-1)

    def jacobian(self, x):
        from scipy.sparse import csc_matrix

        f, jy, jp = self._F(x[:-1], self._p(x[-1]))
        return np.array(f).reshape(-1), csc_matrix(np.hstack([np.array(jy), np.array(jp)]))

    def row_weights(self, x):
        return np.full(x.size - 1, 1.0)

    def variable_scale(self, x):
        return 1.0 + np.abs(x)

    def eigenvalues(self, x):
        J = np.array(self._F(x[:-1], self._p(x[-1]))[1])
        eig = np.linalg.eigvals(J)
        return eig[np.lexsort((-eig.imag, -eig.real))]

    def tests(self, x):
        eig = self.eigenvalues(x)
        scale = max(1.0, float(np.max(np.abs(eig))))
        pairs = eig[np.abs(eig.imag) > 1e-8 * scale]
        out = {}
        if pairs.size:
            out["hopf"] = float(np.max(pairs.real))
        return out

    def locate(self, engine, key, old, new, value_old, value_new):
        x = engine.locate(key, old, new, value_old, value_new)
        eig = self.eigenvalues(x)
        scale = max(1.0, float(np.max(np.abs(eig))))
        pairs = eig[np.abs(eig.imag) > 1e-8 * scale]
        j = int(np.argmax(pairs.real))
        omega = float(abs(pairs[j].imag))
        J = np.array(self._F(x[:-1], self._p(x[-1]))[1])
        lam, V = np.linalg.eig(J)
        v = V[:, int(np.argmin(np.abs(lam - complex(pairs[j].real, omega))))]
        return {"kind": "hopf", self.name: float(x[-1]), "y": x[:-1].tolist(), "omega": omega,
                "period": 2 * math.pi / omega, "real_part": float(pairs[j].real),
                "eigenvector": [[float(c.real), float(c.imag)] for c in v],
                "detail": f"Hopf point at {self.name} = {x[-1]:.10g}: eigenvalues ±{omega:.6g}i cross the imaginary "
                          f"axis (period of the born oscillation ≈ {2 * math.pi / omega:.6g} s)"}

    def describe(self, x):
        from .stability import eigen_verdict

        eig = self.eigenvalues(x)
        verdict = eigen_verdict(eig)
        row = {self.name: float(x[-1])}
        row.update({state: float(v) for state, v in zip(self.model.states, x[:-1])})
        row.update(max_real=float(np.max(eig.real)), eigenvalues=" ".join(f"{v.real:.6g}{v.imag:+.6g}j" for v in eig),
                   stability=verdict.verdict, residual=float(np.max(np.abs(self.residual(x)))))
        return row

    def accept(self, x):
        return x


class _ShootingFamily:
    """Shared part of the BVP and periodic families: a Transcription whose last unknown is λ and
    whose last condition row (a placeholder ``λ - λ₀``) is dropped -- the engine's own row
    (arclength or natural) takes its place."""

    def _build(self, bvp):
        from .solvers.shooting import Transcription

        self.tr = Transcription(bvp, segments=self.segments, integrator=self.integrator, step=self.step,
                                rtol=self.rtol, atol=self.atol, jit=self.jit)

    def residual(self, x):
        return self.tr.residual(x)[:-1]

    def jacobian(self, x):
        r, J = self.tr.residual_and_jacobian(x)
        self._last_jacobian = (x.tobytes(), J)
        return r[:-1], J[:-1, :]

    def row_weights(self, x):
        return self.tr.weights(x)[:-1]

    def variable_scale(self, x):
        return 1.0 + np.abs(x)

    def tests(self, x):
        return {}

    def spread_direction(self, x):
        """Direction in which the node states move apart from their mean (an orbit grows)."""
        Y, pu = self.tr.unpack(x)
        spread = Y - Y.mean(axis=1, keepdims=True)
        return np.concatenate([spread.T.reshape(-1), np.zeros(pu.size - 1)])


def _with_placeholder(bc, model: Model, param: str, value: float, scale_values: bool = False) -> NonlinearBC:
    """The conditions of ``bc`` (values scaled by the homotopy parameter if asked) plus ``param - value``."""
    states, names = model.states, model.param_names

    def g(ya, yb, p):
        base = bc.residual(ya.vector, yb.vector, p.vector, (states, names))
        if scale_values:
            if isinstance(bc, LinearBC):
                base = base + (1 - p[param]) * ca.DM(bc.C)
            else:
                zero = ca.DM.zeros(len(states))
                base = base - (1 - p[param]) * bc.residual(zero, zero, p.vector, (states, names))
        return ca.vertcat(base, p[param] - value)

    return NonlinearBC(g)


_BOUNDARY_VALUE = re.compile(r"^(?P<state>[A-Za-z_][A-Za-z0-9_]*(\[[0-9]+\])?)\((?P<end>a|b)\)$")


def _boundary_row(bvp, state: str, end: str, param: str):
    """(row, coefficient) of the linear condition that fixes ``state`` at ``end`` alone."""
    if not isinstance(bvp.bc, LinearBC):
        raise InputError(f"continuation in the boundary value {param!r} needs linear conditions A·y(a) + B·y(b) = C")
    k = bvp.model.state_index(state)
    here, there = (bvp.bc.A, bvp.bc.B) if end == "a" else (bvp.bc.B, bvp.bc.A)
    rows = [j for j in range(here.shape[0])
            if here[j, k] != 0 and np.count_nonzero(here[j]) == 1 and not np.any(there[j])]
    if len(rows) != 1:
        fixed = [f"{bvp.model.states[int(np.flatnonzero(M[j])[0])]}({e})" for j in range(bvp.bc.A.shape[0])
                 for M, other, e in ((bvp.bc.A, bvp.bc.B, "a"), (bvp.bc.B, bvp.bc.A, "b"))
                 if np.count_nonzero(M[j]) == 1 and not np.any(other[j])]
        raise InputError(f"no condition fixes {param} alone; boundary values that can be continued: "
                         f"{', '.join(fixed) or '(none)'}")
    return rows[0], float(here[rows[0], k])


def _boundary_value_bc(bc: LinearBC, model: Model, lam_name: str, row: int, coefficient: float, value: float):
    """A·y(a) + B·y(b) = C with C[row] = coefficient·λ, plus the placeholder ``λ - value``."""
    states, names = model.states, model.param_names
    C = ca.DM(bc.C)

    def g(ya, yb, p):
        rows = ca.mtimes(ca.DM(bc.A), ya.vector) + ca.mtimes(ca.DM(bc.B), yb.vector) - C
        rows[row] = rows[row] + C[row] - coefficient * p[lam_name]
        return ca.vertcat(rows, p[lam_name] - value)

    del states, names
    return NonlinearBC(g)


class BVPFamily(_ShootingFamily):
    """Solutions of a BVP as a model parameter, one boundary value (``"v1(b)"``: the value a
    linear condition fixes), the conditions' values (``homotopy:bc``: C → s·C) or the nonlinear
    terms (``homotopy:nonlinear``) change."""

    kind = "bvp"

    def __init__(self, bvp: BVP, param: str, *, segments=None, integrator="rk4", step=None, rtol=None, atol=None,
                 jit=False, start_value=None):
        self.bvp, self.name = bvp, param
        self.segments, self.integrator, self.step, self.rtol, self.atol, self.jit = \
            segments, integrator, step, rtol, atol, jit
        model = bvp.model
        params = dict(bvp.params)
        for unknown in bvp.unknowns:
            params.pop(unknown, None)
        boundary = _BOUNDARY_VALUE.match(param)
        if param in HOMOTOPIES:
            kind = param.split(":")[1]
            model = homotopy_model(model, kind)
            lam_name = model.param_names[-1]
            value = 0.0 if start_value is None else float(start_value)
            bc = _with_placeholder(bvp.bc, model, lam_name, value, scale_values=(kind == "bc"))
        elif boundary and param not in model.param_names:
            row, coefficient = _boundary_row(bvp, boundary.group("state"), boundary.group("end"), param)
            model = homotopy_model(model, "bc")  # one spare parameter (the rhs does not use it) carries λ
            lam_name = model.param_names[-1]
            value = float(bvp.bc.C[row]) / coefficient if start_value is None else float(start_value)
            bc = _boundary_value_bc(bvp.bc, model, lam_name, row, coefficient, value)
        else:
            _param_index(model, param)
            if param in bvp.unknowns:
                raise InputError(f"{param!r} is an unknown of the BVP; continue in another parameter")
            lam_name = param
            value = float(params.pop(param)) if start_value is None else float(start_value)
            params.pop(param, None)
            bc = _with_placeholder(bvp.bc, model, lam_name, value)
        self.lam_name = lam_name
        self.start_value = value
        unknowns = {**dict(bvp.unknowns), lam_name: value}
        self.family_bvp = BVP(model, (bvp.a, bvp.b), bc, params=params, unknowns=unknowns, inputs=dict(bvp.inputs),
                              title=f"{bvp.title} (continuation in {param})")
        self._build(self.family_bvp)

    def initial(self, guess):
        return self.tr.initial(guess)

    def describe(self, x):
        Y, pu = self.tr.unpack(x)
        row = {self.name: float(x[-1])}
        states = self.bvp.model.states
        row.update({f"{s}(a)": float(v) for s, v in zip(states, Y[:, 0])})
        row.update({f"{s}(b)": float(v) for s, v in zip(states, Y[:, -1])})
        row.update({name: float(v) for name, v in zip(self.bvp.unknowns, pu[:-1])})
        row["max_abs_state"] = float(np.max(np.abs(Y)))
        row["residual"] = float(np.max(np.abs(self.residual(x) * self.row_weights(x))))
        return row

    def accept(self, x):
        return x


class PeriodicFamily(_ShootingFamily):
    """Periodic orbits as a model parameter changes: x = (nodes, T, λ).  The phase condition is
    renewed against every accepted orbit, which keeps consecutive orbits in phase: the Poincaré
    plane through its start orthogonal to the flow there, or the integral condition
    ∫⟨y, ŷ'⟩dτ = 0 with ŷ the accepted orbit (AUTO-07p's and MATCONT's choice)."""

    kind = "periodic"

    def __init__(self, model: Model, param: str, y_nodes, period, params, inputs=None, *, segments,
                 integrator="rk4", step=None, rtol=None, atol=None, jit=False, phase="poincare"):
        from .periodic import period_name, time_scaled

        if phase not in ("poincare", "integral"):
            raise InputError(f"`phase` of a periodic branch must be 'poincare' or 'integral', got {phase!r}")
        self.model, self.name, self.lam_name = model, param, param
        self.k = _param_index(model, param)
        self.phase = phase
        self.scaled = time_scaled(model)
        self.T_name = period_name(model)
        self.params = {k: v for k, v in dict(params).items() if k != param}
        self.inputs = dict(inputs or {})
        self.segments, self.integrator, self.step, self.rtol, self.atol, self.jit = \
            segments, integrator, step, rtol, atol, jit
        self.value0 = float(dict(params)[param])
        Y = np.asarray(y_nodes, dtype=float)
        if phase == "integral" and Y.shape[0] == model.n_states:
            Y = np.vstack([Y, np.zeros((1, Y.shape[1]))])
        self.start_nodes = Y
        self._set_reference(Y, float(period), self.value0, shape=None)

    def _set_reference(self, Y, T, lam, shape):
        from .periodic import _integral_conditions, integral_phase_model, reference_coefficients

        n = self.model.n_states
        p = self.model.param_values({**self.params, self.name: lam})
        u = self.model.input_values(self.inputs)
        lam_name = self.name
        if self.phase == "integral":
            model = integral_phase_model(self.model)
            if shape is None:
                shape = _node_shape(Y[:n])
            coefficients = reference_coefficients(self.model, shape, T, p, u)
            values = {f"phase_coef[{i + 1}]": float(c) for i, c in enumerate(coefficients)}
            base = _integral_conditions(n)
            states, names = model.states, model.param_names

            def g(ya, yb, p_):
                return ca.vertcat(base.residual(ya.vector, yb.vector, p_.vector, (states, names)), p_[lam_name] - lam)
            params = {**self.params, **values}
        else:
            model = self.scaled
            y0 = Y[:n, 0]
            direction = T * np.array(self.model.rhs_function(0.0, y0, p, u)).reshape(-1)
            direction /= max(float(np.linalg.norm(direction)), 1e-300)
            row, value = direction, float(direction @ y0)

            def g(ya, yb, p_):
                return ca.vertcat(ya.vector - yb.vector, ca.dot(ca.DM(row), ya.vector) - value, p_[lam_name] - lam)
            params = self.params
        bvp = BVP(model, (0.0, 1.0), NonlinearBC(g), params=params, unknowns={self.T_name: T, self.name: lam},
                  inputs=self.inputs, title=f"{self.model.name}: periodic orbits in {self.name}")
        self._build(bvp)

    def accept(self, x):
        """Renew the phase condition against the orbit x; returns x consistent with it (for the
        integral condition the quadrature state's node values are recomputed for the new reference)."""
        Y, pu = self.tr.unpack(x)
        if self.phase != "integral":
            self._set_reference(Y, float(pu[0]), float(pu[1]), None)
            return x
        q = self.tr.q_of(pu)
        n = self.model.n_states
        old_flow = self.tr.flow
        self._set_reference(Y, float(pu[0]), float(pu[1]), lambda tau: old_flow.dense(Y, q, np.asarray(tau))[:n])
        Y = Y.copy()
        Y[n, :] = 0.0
        increments = self.tr.flow.propagate(Y[:, :-1], self.tr.q_of(pu))[n]
        Y[n, 1:] = np.cumsum(increments)
        return self.tr.pack(Y, pu)

    def _blocks(self, x, Y, q):
        """The segments' sensitivity matrices at x: from the Jacobian the engine has just evaluated
        there (for the tangent), else from a sweep of their own."""
        from .solvers.shooting import segment_blocks

        n = self.model.n_states
        last = getattr(self, "_last_jacobian", None)
        if last is not None and last[0] == x.tobytes():
            return segment_blocks(self.tr, last[1])[:n, :n]
        _, S = self.tr.flow.sensitivities(Y[:, :-1], q)
        return S[:n, :n, :]

    def describe(self, x):
        from .stability import floquet_multipliers, orbit_verdict

        Y, pu = self.tr.unpack(x)
        q = self.tr.q_of(pu)
        n = self.model.n_states
        from .periodic import refined_amplitudes

        def orbit(tau):
            return self.tr.flow.dense(Y, q, np.mod(tau, 1.0))[:n]

        amplitude = refined_amplitudes(orbit, 1.0, self.model.states, 20 * self.tr.M + 1)
        row = {self.name: float(x[-1]), "period": float(pu[0])}
        row.update({f"amplitude_{s}": v for s, v in amplitude.items()})
        multipliers = floquet_multipliers(self._blocks(x, Y, q))
        trivial, verdict = orbit_verdict(multipliers)
        others = np.delete(multipliers.values, trivial)
        if self.model.n_states <= LIOUVILLE_MAX_STATES:
            from .periodic import trace_integral
            from .stability import liouville_checked

            n_p, n_u = len(self.model.param_names), len(self.model.inputs)
            trace = trace_integral(self.model, self.tr.t_nodes * float(pu[0]), Y[:n], q[:n_p], q[len(q) - n_u:])
            row["liouville_difference"] = float(np.sum(multipliers.log_abs)) - trace
            verdict = liouville_checked(verdict, float(np.sum(multipliers.log_abs)), trace)
        row.update(max_multiplier=float(np.max(np.abs(others))) if others.size else math.nan,
                   trivial_multiplier=float(abs(multipliers.values[trivial])),
                   multipliers=" ".join(f"{v.real:.6g}{v.imag:+.6g}j" for v in multipliers.values),
                   stability=verdict.verdict,
                   residual=float(np.max(np.abs(self.residual(x) * self.row_weights(x)))))
        return row


def _node_shape(Y):
    """A periodic interpolant through node states (the last node repeats the first), for a
    reference orbit known only at its nodes."""
    from scipy.interpolate import CubicSpline

    tau = np.linspace(0.0, 1.0, Y.shape[1])
    Y = Y.copy()
    Y[:, -1] = Y[:, 0]
    spline = CubicSpline(tau, Y, axis=1, bc_type="periodic")
    return lambda t: spline(np.mod(np.asarray(t), 1.0))


# -- the public entry point ---------------------------------------------------------------------------
def continuation(problem, param: str, *, to: float, guess=None, arclength: bool = True, ds: float | None = None,
                 ds_min: float | None = None, ds_max: float | None = None, max_steps: int = 200,
                 segments=None, integrator: str | None = None, step=None, rtol=None, atol=None, tol: float = 1e-9,
                 params=None, inputs=None, jit: bool = False, progress: bool = False, out=None,
                 resume: bool = False, deadline: float | None = None, grow: bool = False, window=None,
                 phase: str | None = None, mirror: float | None = None, time_limit: float | None = None):
    """Follow a branch of solutions in one parameter from its current value to ``to``.

    Parameters
    ----------
    problem : Model, PeriodicSolution or BVP
        A Model: its equilibria (from ``guess``, default the origin), with Hopf detection; a
        PeriodicSolution: the orbit's family; a BVP: its solutions.
    param : str
        A model parameter (``"mu"``, ``"beta[1]"``); for a BVP also a boundary value that a linear
        condition fixes (``"v1(b)"``, ``"x2(a)"``), ``"homotopy:bc"`` (the
        conditions' values C → s·C, s from 0, where y ≡ 0 solves the s = 0 problem) or
        ``"homotopy:nonlinear"`` (nonlinear terms scaled by s from the linear problem, s = 0).
    to : float
        Target value of the parameter.
    guess
        Equilibria: a state vector; BVPs: anything :func:`casbvp.solve` takes as a guess for the
        starting problem (default: solve it from zeros, or y ≡ 0 for a homotopy's s = 0).
    arclength : bool
        Pseudo-arclength (passes folds) or natural-parameter steps (stop at a fold).
    ds, ds_min, ds_max : float
        Step sizes: in λ for natural continuation, in the scaled arclength otherwise.
    max_steps : int
    out : path, optional
        Directory: ``branch.csv`` and ``branch-state.npz`` (the last point, for ``resume``) are
        rewritten atomically after every point.
    resume : bool
        Continue from ``out``'s last point instead of starting again.
    deadline : float, optional
        ``time.perf_counter()`` value after which no new step is started: a wall-clock limit the
        caller sets (``max_steps`` is the budget that does not depend on the machine's speed).
    time_limit : float, optional
        The same in seconds from the call (the earlier of the two applies); the branch computed
        until then is kept (and saved in ``out``, so ``resume`` continues it).
    grow : bool
        Start in the direction in which the solution grows rather than towards ``to`` (for the
        small orbit born at a Hopf point, which exists on one side only).
    window : (float, float), optional
        Stop when the parameter leaves this range.
    mirror : float, optional
        A second value that ends the branch (``stop`` is then "mirror target reached"): for a problem
        symmetric under (y, λ) → (−y, −λ), a solution at λ = −to is (negated) one at to.
    phase : {"poincare", "integral"}, optional
        Phase condition of a periodic branch, renewed at every point (default: the orbit's own
        if it was solved with the integral condition, else the Poincaré plane).

    Returns
    -------
    pandas.DataFrame
        One row per point (``attrs``: ``events``, ``stop``, ``kind``, ``param``, ``steps`` -- the
        steps attempted, accepted or not --, and ``limit``: ``"steps"`` when ``max_steps``, ``"time"``
        when ``deadline`` ended the run, else None).
    """
    import pandas as pd

    started = time.perf_counter()
    deadline = deadline_of(time_limit, deadline, started)
    if not isinstance(param, str):
        raise InputError(f"`param` must be a parameter name, got {param!r}")
    if isinstance(to, bool) or not isinstance(to, (int, float, np.floating)) or not math.isfinite(to):
        raise InputError(f"`to` must be a finite number, got {to!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise InputError(f"`max_steps` must be a positive integer, got {max_steps!r}")
    if resume and out is None:
        raise InputError("`resume` needs `out`, the directory of the branch to resume")
    for name, value in (("ds", ds), ("ds_min", ds_min), ("ds_max", ds_max)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float, np.floating))
                                  or not math.isfinite(value) or value <= 0):
            raise InputError(f"`{name}` must be a positive number, got {value!r}")
    family, x0 = _family(problem, param, guess=guess, segments=segments, integrator=integrator, step=step, rtol=rtol,
                         atol=atol, tol=tol, params=params, inputs=inputs, jit=jit, phase=phase)
    span = abs(float(to) - float(x0[-1]))
    if ds is None:
        ds = max(span, 1e-3 * (1 + abs(float(to)))) / 50.0
    rows = []
    tangent0 = ds0 = None
    start_index = 0
    start_value = float(x0[-1])
    out_dir = Path(out) if out is not None else None
    if resume:
        rows, x0, tangent0, ds0, start_index, start_value = _load_state(out_dir, family, x0)
    if window is None:
        # A branch that wanders a whole span beyond its start and target is not going there.
        span = max(abs(float(to) - start_value), 1e-3 * (1.0 + abs(float(to))))
        window = (min(start_value, float(to)) - span, max(start_value, float(to)) + span)
    settings = Settings(to=float(to), ds=float(ds), ds_min=float(ds_min if ds_min is not None else ds * 1e-6),
                        ds_max=float(ds_max if ds_max is not None else 20 * ds), max_steps=int(max_steps),
                        arclength=bool(arclength), tol=tol, progress=progress, deadline=deadline,
                        window=(float(min(window)), float(max(window))),
                        mirror=None if mirror is None else float(mirror))
    engine = Engine(family, settings)

    def on_point(index, point, info):
        if index == start_index and resume:
            return
        rows.append({"point": index, **info})
        if out_dir is not None:
            _save_state(out_dir, rows, point, index, start_value)

    events, stop = engine.run(x0, tangent0=tangent0, ds0=ds0, on_point=on_point, start_index=start_index, grow=grow)
    if resume and (out_dir / "events.json").exists():
        # The events of the runs before (written when each of them ended) stay with the branch.
        earlier = json.loads((out_dir / "events.json").read_text()).get("events", [])
        events = [e for e in earlier if e.get("kind") not in ("target", "stopped")] + events
    frame = pd.DataFrame(rows)
    model = family.bvp.model if hasattr(family, "bvp") else family.model
    # Units of the model's names (a chain's x1 in m, beta[1] in N·s/m), for the axes of its figures.
    frame.attrs.update(events=events, stop=stop, kind=family.kind, param=param, steps=engine.steps,
                       limit=engine.limit, seconds=time.perf_counter() - started, units=dict(model.units))
    if hasattr(family, "tr"):
        Y, pu = family.tr.unpack(engine.last.x)
        names = list(family.tr.bvp.unknowns)
        frame.attrs.update(last_nodes=Y, last_unknowns={k: float(v) for k, v in zip(names, pu) if k != family.lam_name})
    if out_dir is not None:
        _write_events(out_dir, frame)
    return frame


def _family(problem, param, *, guess, segments, integrator, step, rtol, atol, tol, params, inputs, jit, phase=None):
    from .periodic import PeriodicSolution
    from .stability import equilibrium

    if isinstance(problem, PeriodicSolution):
        if param not in problem.params:
            raise InputError(f"unknown parameter {param!r} to continue in; expected one of: {', '.join(problem.params)}")
        flow = problem._flow
        integ = integrator or flow.name
        if integ == "rk4" and step is None and getattr(flow, "name", "") == "rk4":
            step_tau = flow.h
        else:
            step_tau = None if step is None else float(step) / problem.period
        if phase is None:
            phase = "integral" if str(problem.stats.get("phase", "")).startswith("phase: integral") else "poincare"
        family = PeriodicFamily(problem.model, param, problem.y_nodes, problem.period, problem.params,
                                dict(problem.bvp.inputs) if problem.bvp is not None else None,
                                segments=segments if segments is not None else len(problem.t_nodes) - 1,
                                integrator=integ, step=step_tau,
                                rtol=rtol or getattr(flow, "rtol", None), atol=atol or getattr(flow, "atol", None), jit=jit,
                                phase=phase)
        x0 = family.tr.pack(family.start_nodes, np.array([problem.period, problem.params[param]]))
        return family, x0
    if isinstance(problem, Model):
        eq = equilibrium(problem, params=params, inputs=inputs, guess=guess)
        family = EquilibriumFamily(problem, param, params=params, inputs=inputs)
        return family, np.append(eq.y, family.p[family.k])
    if isinstance(problem, BVP):
        from .solvers import solve

        options = dict(problem.solver_options)
        def pick(value, key, default=None):
            return value if value is not None else options.get(key, default)

        family = BVPFamily(problem, param, segments=pick(segments, "segments"), integrator=pick(integrator, "integrator", "rk4"),
                           step=pick(step, "step"), rtol=pick(rtol, "rtol"), atol=pick(atol, "atol"), jit=jit)
        # The starting point, solved as a BVP of its own (λ fixed by the placeholder row).
        start = family.family_bvp
        first = solve(start, "newton", segments=family.tr.M, integrator=family.integrator, step=family.step,
                      rtol=family.rtol, atol=family.atol, tol=tol, guess=guess, throw=False, estimate_error=False,
                      fallback=None)
        if not first.success:
            raise InputError(f"the starting problem ({param} = {family.start_value:g}) was not solved: {first.message}")
        x0 = family.tr.pack(first.y_nodes, np.array(list(first.unknowns.values())))
        return family, x0
    raise InputError(f"`problem` must be a Model, a PeriodicSolution or a BVP, got {type(problem).__name__}")


def _save_state(directory: Path, rows, point: _Point, index: int, start_value: float) -> None:
    import pandas as pd

    directory.mkdir(parents=True, exist_ok=True)
    for name, write in (("branch.csv", lambda path: pd.DataFrame(rows).to_csv(path, index=False, float_format="%.17g")),
                        ("branch-state.npz", lambda path: np.savez(path, x=point.x, tangent=point.tangent,
                                                                   ds=point.ds, index=index, start=start_value))):
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{name}.", suffix=Path(name).suffix)
        os.close(fd)
        try:
            write(tmp)
            os.replace(tmp, directory / name)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


def _load_state(directory: Path, family, x0):
    import pandas as pd

    state_path, csv_path = directory / "branch-state.npz", directory / "branch.csv"
    if not (state_path.exists() and csv_path.exists()):
        raise InputError(f"nothing to resume in {directory}: expected branch.csv and branch-state.npz there")
    data = np.load(state_path)
    x = np.asarray(data["x"], dtype=float)
    if x.shape != x0.shape:
        raise InputError(f"the saved branch in {directory} has {x.size} unknowns; this problem has {x0.size} "
                         "(other segments or another problem): start afresh without resume")
    rows = pd.read_csv(csv_path, float_precision="round_trip").to_dict("records")
    start = float(data["start"]) if "start" in data else float(rows[0][family.name]) if rows else float(x[-1])
    return rows, x, np.asarray(data["tangent"], dtype=float), float(data["ds"]), int(data["index"]), start


def _write_events(directory: Path, frame) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"events": frame.attrs["events"], "stop": frame.attrs["stop"], "param": frame.attrs["param"],
                       "kind": frame.attrs["kind"]}, indent=2)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".events.", suffix=".json")
    with os.fdopen(fd, "w") as handle:
        handle.write(text + "\n")
    os.replace(tmp, directory / "events.json")
