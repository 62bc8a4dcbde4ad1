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
from .errors import InputError, NotFoundError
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
    # The error every accepted point of a discretized family (BVP, orbit) must meet; None: the
    # discrete equations only (a path to a guess, as the fallback of solve uses it).
    accuracy: float | None = None
    # Parameter values the branch lands on exactly on its way (labelled points).
    at: tuple = ()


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
        # The determinant's sign of [J; τᵀ] itself (not of the system used to find τ); its
        # factors are kept for the error estimate of the point (nonsingular at a fold, unlike J's
        # square part with λ fixed).
        try:
            self.last_lu = splu(_augmented(J, t * self.weights(x)))
            sign = _det_sign(self.last_lu)
        except RuntimeError:
            self.last_lu = None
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

    def run(self, x0, tangent0=None, ds0=None, on_point=None, start_index: int = 0, grow: bool = False,
            keep_direction: bool = False):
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
        if start_index == 0 and not keep_direction:
            if grow:
                # Away from the small orbit (a Hopf start): the direction in which the states spread.
                flip = float(np.dot(tangent0[:-1], self.family.spread_direction(x0))) < 0
            else:
                flip = tangent0[-1] * direction < 0
            if flip:  # the determinant of [J; τᵀ] changes sign with τ
                tangent0, sign0 = -tangent0, -sign0
        x0, tangent0, sign0, error0, reason = self.controlled(x0, tangent0, sign0, natural=True)
        if reason is not None:
            self.limit = "accuracy"
            self.last = _Point(x0, tangent0, ds0 or s.ds, sign0)
            return [], f"accuracy not reached at the start ({self.family.name} = {x0[-1]:.8g}): {reason}"
        current = _Point(x0, tangent0, ds0 or s.ds, sign0)
        events = []
        index = start_index
        info = {**self.family.describe(x0), **self._accuracy_columns(error0)}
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
            label = None
            if x_pred is not None and s.at and abs(current.tangent[-1]) > 1e-12:
                # A labelled value on the way (before the target, if this step lands there): land on
                # it exactly (a natural step), as AUTO's user values.
                reach = goal if target_crossed else x_pred[-1]
                crossed = [value for value in s.at if (current.x[-1] - value) * (reach - value) < 0]
                if crossed:
                    target_crossed = False
                    label = min(crossed, key=lambda value: abs(value - current.x[-1]))
                    x_pred = current.x + current.tangent * ((label - current.x[-1]) / current.tangent[-1])
                    x_pred[-1] = label  # exactly, not to rounding: the natural corrector keeps it
            natural = (not s.arclength) or target_crossed or label is not None
            x_new, iterations = (None, 0) if x_pred is None else self.correct(x_pred, current.tangent, natural=natural)
            if x_new is not None and not natural:
                # The corrector may carry λ past a label or the target that the prediction fell
                # short of: go back to the nearest one crossed, with a natural step.
                crossed = [value for value in (*s.at, s.to) if (current.x[-1] - value) * (x_new[-1] - value) < 0]
                if crossed:
                    value = min(crossed, key=lambda v: abs(v - current.x[-1]))
                    share = (value - current.x[-1]) / (x_new[-1] - current.x[-1])
                    x_label = current.x + share * (x_new - current.x)
                    x_label[-1] = value
                    landed, extra = self.correct(x_label, current.tangent, natural=True)
                    if landed is not None:
                        x_new, natural = landed, True
                        iterations = max(iterations, extra)
                        if value == s.to:
                            target_crossed, goal = True, s.to
                        else:
                            label = value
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
            x_new, t_new, sign_new, error, reason = self.controlled(x_new, t_new, sign_new, natural=natural)
            if reason is not None:
                stop = f"accuracy not reached at {self.family.name} = {x_new[-1]:.8g}: {reason}"
                self.limit = "accuracy"
                events.append({"kind": "stopped", "index": index, self.family.name: float(current.x[-1]), "detail": stop})
                break
            tests_new = self.family.tests(x_new)
            index += 1
            grow = 1.5 if iterations <= 3 else (1.0 if iterations <= 5 else 0.7)
            new = _Point(x_new, t_new, min(s.ds_max, ds * grow), sign_new)
            found = self._events(current, new, tests, tests_new, index)
            events.extend(found)
            info = {**self.family.describe(x_new), **self._accuracy_columns(error)}
            info.update(ds=ds, corrector_iterations=iterations,
                        event=",".join(e["kind"] for e in found if e["index"] == index) or "")
            if label is not None:
                info["label"] = float(label)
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

    def _accuracy_columns(self, error) -> dict:
        """The estimate a point met and the discretization it was met with, for its row."""
        if error is None:
            return {}
        flow = self.family.tr.flow
        row = {"error_estimate": float(error["max"]), "integrator": flow.name}
        steps = getattr(flow, "steps_per_segment", None)
        if steps is not None:
            row["steps_per_segment"] = int(steps)
        elif getattr(flow, "rtol", None) is not None:
            row["rtol"] = float(flow.rtol)
        return row

    def controlled(self, x, tangent, sign, natural: bool = False, coarsen: bool = True):
        """The point x brought to the accuracy: its error estimated with the factors of [J; τᵀW]
        (so a fold is no obstacle), the family's step refined (from x, on the same arclength plane)
        until the trusted estimate meets it, or lengthened when it is far below.

        Returns (x, tangent, sign, error, reason): ``error`` the estimate met, or None with
        ``reason`` saying what stopped it.
        """
        from .solvers.accuracy import MAX_REFINEMENTS, SAFETY, TARGET, refined_settings

        accuracy = self.s.accuracy
        family = self.family
        if accuracy is None or not hasattr(family, "error"):
            return x, tangent, sign, None, None
        before = None
        polished = False
        for _ in range(MAX_REFINEMENTS + 2):
            lu = getattr(self, "last_lu", None)
            if lu is None:
                return x, tangent, sign, None, "the augmented Jacobian is singular: no error estimate"
            error = family.error(x, lu, accuracy)
            if not polished and not (error["trusted"] and SAFETY * error["max"] <= accuracy):
                # The corrector stops at `tol`; what that residual leaves, times the conditioning, is
                # part of the estimate.  One more Newton step removes it before the step is blamed.
                polished = True
                x, tangent, sign, ok = self._polish(x, tangent, natural)
                if not ok:
                    return x, tangent, sign, None, "the corrector failed to polish the point"
                continue
            if error["trusted"] and SAFETY * error["max"] <= accuracy:
                steps = getattr(family.tr.flow, "steps_per_segment", 0)
                # What twice the step changes the point by: the estimate's own coarse correction.
                coarse_change = error["max"] * error["ratio"] if error.get("ratio") is not None else math.inf
                if coarsen and steps >= 4 and not family.fixed and coarse_change <= 0.25 * TARGET * accuracy:
                    # Twice the step still meets the accuracy with room to spare: the next point uses it
                    # (and its own check refines it again if the branch needs it).
                    family.refine({"step": 2.0 * family.tr.flow.h}, x)
                return x, tangent, sign, error, None
            if family.fixed:
                what = " and ".join(f"`{name}`" for name in sorted(family.fixed))
                return x, tangent, sign, None, (f"estimated error {error['max']:.1e} with {what} fixed by the caller "
                                                f"(leave {what} free to let casbvp refine it)")
            shown = error["max"] if error["trusted"] else math.inf
            if before is not None and not error["max"] < 0.5 * before:
                return x, tangent, sign, None, (f"the estimate ({error['max']:.1e}) does not decrease as the step is "
                                                f"refined{'' if error['trusted'] else ': ' + str(error['reason'])}")
            settings = refined_settings(family.tr.flow, shown if math.isfinite(shown) else error["max"], accuracy)
            if settings is None:
                return x, tangent, sign, None, "the step limit: a finer step would exceed the total number of steps allowed"
            before = error["max"] if math.isfinite(error["max"]) else None
            try:
                x = family.refine(settings, x)
            except InputError as err:
                return x, tangent, sign, None, f"the step limit: {err}"
            x, tangent, sign, ok = self._polish(x, tangent, natural)
            if not ok:
                return x, tangent, sign, None, "the corrector failed at the finer discretization"
        return x, tangent, sign, None, f"{MAX_REFINEMENTS} refinements did not reach the accuracy {accuracy:g}"

    def _polish(self, x, tangent, natural: bool):
        """Newton steps from x on the plane through it (λ fixed when ``natural``): the point of the
        family's current discretization; returns (x, tangent, sign, ok)."""
        corrected, _ = self.correct(x, tangent, natural=natural)
        if corrected is None:
            return x, tangent, 0.0, False
        x = self.family.accept(corrected)
        new_tangent, sign = self.tangent(x, previous=tangent)
        if new_tangent is None:
            return x, tangent, sign, False
        return x, new_tangent, sign, True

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
            # Turning point: dλ/ds changes sign; located where the tangent's λ-part vanishes.
            x, located, accuracy = self._located(old, new, lambda: (old.tangent[-1], new.tangent[-1],
                                                                     self._fold_test(old)))
            events.append({"kind": "fold", "index": index, name: float(x[-1]), "located": located, **accuracy,
                           "detail": f"fold (turning point) at {name} = {x[-1]:.10g}"
                                     f"{'' if located else ' (not refined: between the two points)'}: "
                                     "the branch turns back"})
        if old.det_sign * new.det_sign < 0 and not fold:
            # The determinant of [J; τᵀW] through zero, scaled by its size at the old point.
            def bracket():
                test = self._determinant_test(old, self._log_abs_det(old.x, old.tangent))
                return test(old.x), test(new.x), test

            x, located, accuracy = self._located(old, new, bracket)
            events.append({"kind": "branch_point", "index": index, name: float(x[-1]), "located": located, **accuracy,
                           "tangent": old.tangent.tolist(), **self.family.event_state(x),
                           "detail": f"branch point at {name} = {x[-1]:.10g}"
                                     f"{'' if located else ' (not refined: between the two points)'}: "
                                     "the augmented Jacobian's determinant changes sign without a fold "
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
        """Zero of the family's test function ``key`` between two points (see locate_zero)."""
        return self.locate_zero(old, new, value_old, value_new, lambda x: self.family.tests(x).get(key, math.nan), tol,
                                max_iter)[0]

    def _fold_test(self, old: _Point):
        def test(x):
            tangent, _ = self.tangent(x, previous=old.tangent)
            return math.nan if tangent is None else float(tangent[-1])
        return test

    def _log_abs_det(self, x, previous) -> float:
        self.tangent(x, previous=previous)
        lu = getattr(self, "last_lu", None)
        return math.nan if lu is None else float(np.sum(np.log(np.abs(lu.U.diagonal()))))

    def _determinant_test(self, old: _Point, reference: float):
        def test(x):
            _, sign = self.tangent(x, previous=old.tangent)
            lu = getattr(self, "last_lu", None)
            if lu is None or sign == 0.0:
                return 0.0
            return sign * math.exp(min(float(np.sum(np.log(np.abs(lu.U.diagonal())))) - reference, 700.0))
        return test

    def _located(self, old: _Point, new: _Point, bracket):
        """A special point: the zero of the test that ``bracket()`` gives (with its values at the two
        points), refined until its own error estimate meets the accuracy (the step refined there, then
        the zero located again).  Returns (x, converged, error columns)."""
        from .solvers.accuracy import SAFETY

        for _ in range(3):
            value_old, value_new, test = bracket()
            if not (math.isfinite(value_old) and math.isfinite(value_new)) or value_old * value_new >= 0:
                return new.x, False, self._special_point(new.x)
            x, located = self.locate_zero(old, new, value_old, value_new, test)
            accuracy = self._special_point(x)
            error = accuracy.get("error_estimate")
            if error is None or (accuracy["error_trusted"] and SAFETY * error <= self.s.accuracy) or self.family.fixed:
                return x, located, accuracy
            tangent, sign = self.tangent(x, previous=old.tangent)
            if tangent is None:
                return x, located, accuracy
            _, _, _, met, _ = self.controlled(x, tangent, sign, coarsen=False)  # refines the family's step
            if met is None:
                return x, located, accuracy
        return x, located, accuracy

    def _special_point(self, x) -> dict:
        """The state of a located special point and, for a discretized family, its error estimate
        (the λ error at the point included)."""
        out = {}
        if self.s.accuracy is not None and hasattr(self.family, "error"):
            lu = getattr(self, "last_lu", None)  # locate_zero's last factorization, at x
            if lu is not None:
                error = self.family.error(x, lu, self.s.accuracy)
                out["error_estimate"] = float(error["max"])
                out["error_trusted"] = bool(error["trusted"])
        if hasattr(self.family, "tr"):
            Y, _ = self.family.tr.unpack(x)
            out["y"] = Y[: self.family.answer_states, 0].tolist()  # the state at the start (t = a, or τ = 0)
            if hasattr(self.family, "period_of"):
                out["period"] = self.family.period_of(x)
            if hasattr(self.family, "_multipliers"):
                # The multiplier through +1 at a fold or branch point of orbits (the trivial one of an
                # autonomous orbit aside).
                values = self.family._multipliers(x)
                if not self.family.forced and values.size:
                    values = np.delete(values, int(np.argmin(np.abs(values - 1.0))))
                if values.size:
                    crossing = values[int(np.argmin(np.abs(values - 1.0)))]
                    out["multiplier"] = [float(crossing.real), float(crossing.imag)]
        else:
            out["y"] = x[:-1].tolist()
            if hasattr(self.family, "eigenvalues"):
                eig = self.family.eigenvalues(x)
                crossing = eig[int(np.argmin(np.abs(eig)))]  # the eigenvalue through zero
                out["eigenvalue"] = [float(crossing.real), float(crossing.imag)]
        return out

    def locate_zero(self, old: _Point, new: _Point, value_old, value_new, test, tol=1e-13, max_iter=60):
        """Zero of ``test(x)`` between two points: the Illinois variant of regula falsi in the
        arclength c from ``old`` along its tangent, each trial corrected back onto the branch (on
        the plane ``τᵀW(x - x_old - c·τ) = 0``).  Returns (x, converged)."""
        a, b = 0.0, float(np.sqrt(np.sum(self.weights(old.x) * (new.x - old.x) ** 2)))
        fa, fb = value_old, value_new
        best = new.x
        side = 0
        converged = False
        for _ in range(max_iter):
            c = (a * fb - b * fa) / (fb - fa)
            x_c, _ = self.correct(old.x + c * old.tangent, old.tangent, natural=False)
            if x_c is None:
                break
            fc = test(x_c)
            if not math.isfinite(fc):
                break
            best = x_c
            if abs(fc) <= tol or abs(b - a) <= 1e-15 * max(1.0, abs(b)):
                converged = True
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
        tangent, _ = self.tangent(best, previous=old.tangent)
        if tangent is not None:
            # The trials stop at the corrector's `tol`; one more Newton step on the plane through the
            # point leaves it at the discretization's own zero (a fold's conditioning would amplify it).
            polished, _ = self.correct(best, tangent, natural=False)
            if polished is not None:
                best = polished
        self.tangent(best, previous=old.tangent)  # last_lu back to a factorization at the point
        return best, converged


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
        from .stability import first_lyapunov_coefficient, hopf_criticality

        l1 = first_lyapunov_coefficient(self.model, x[:-1], self._p(x[-1]), self.u, omega=omega)
        criticality = hopf_criticality(l1)
        what = {"supercritical": "a stable cycle is born on the unstable side (a soft loss of stability)",
                "subcritical": "an unstable cycle exists on the stable side (a hard loss of stability: jumps "
                               "and hysteresis)",
                "degenerate": "l1 vanishes: a Bautin point is near, the third-order terms decide nothing"}[criticality]
        return {"kind": "hopf", self.name: float(x[-1]), "y": x[:-1].tolist(), "omega": omega,
                "period": 2 * math.pi / omega, "real_part": float(pairs[j].real),
                "eigenvector": [[float(c.real), float(c.imag)] for c in v],
                "lyapunov_coefficient": l1, "criticality": criticality,
                "detail": f"Hopf point at {self.name} = {x[-1]:.10g}: eigenvalues ±{omega:.6g}i cross the imaginary "
                          f"axis (period of the born oscillation ≈ {2 * math.pi / omega:.6g} s); first Lyapunov "
                          f"coefficient {l1:.4g}, {criticality}: {what}"}

    def event_state(self, x) -> dict:
        return {}  # the state is the event's "y"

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
        from .stability import first_lyapunov_coefficient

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
        from .stability import first_lyapunov_coefficient, hopf_criticality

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
        from .stability import _multilinear_forms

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

    # The discretization settings the caller fixed (kept as given: the accuracy is then only checked).
    fixed: frozenset = frozenset()

    def event_state(self, x) -> dict:
        """What a special point needs to restart from it (a branch switch): the nodes and unknowns."""
        Y, pu = self.tr.unpack(x)
        return {"nodes": Y[: self.answer_states].tolist(), "unknowns": pu.tolist()}

    def error(self, x, lu, accuracy):
        """The estimated global error of the point x (accuracy.estimate), measured on the model's
        states and the unknowns (the period, λ): a phase quadrature state is not part of the answer."""
        from .solvers.accuracy import estimate, state_scales

        Y, pu = self.tr.unpack(x)
        scale = state_scales(self.tr, Y, self.tr.q_of(pu))
        scale[self.answer_states:] = np.inf
        return estimate(self.tr, x, lu, accuracy, scale)

    def refine(self, settings: dict, x):
        """Rebuild the transcription with new discretization settings (step, rtol, atol,
        integrator); returns x for it (the same nodes: the segments do not change)."""
        for key, value in settings.items():
            setattr(self, key, value)
        return self._rebuilt(x)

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
        self.answer_states = model.n_states
        self._build(self.family_bvp)

    def _rebuilt(self, x):
        self._build(self.family_bvp)
        return x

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
        self.answer_states = model.n_states
        self._set_reference(Y, float(period), self.value0, shape=None)

    forced = False

    def _rebuilt(self, x):
        return self.accept(x)  # the reference orbit's conditions rebuilt with the new flow

    def _multipliers(self, x):
        from .stability import floquet_multipliers

        Y, pu = self.tr.unpack(x)
        return floquet_multipliers(self._blocks(x, Y, self.tr.q_of(pu))).values

    def tests(self, x):
        """Period doubling: det(M + I) = Π(1 + μ) changes sign when a real multiplier passes -1
        (a complex pair contributes |1 + μ|² > 0); Neimark-Sacker: Π(|μ|² - 1) over the complex
        pairs, when one crosses the unit circle."""
        try:
            values = self._multipliers(x)
        except InputError:
            return {}
        if not np.all(np.isfinite(values)):
            return {}
        out = {"period_doubling": float(np.prod(1.0 + values).real)}
        pairs = values[values.imag > 1e-7 * np.maximum(1.0, np.abs(values))]
        if pairs.size:
            out["neimark_sacker"] = float(np.prod(np.abs(pairs) ** 2 - 1.0))
        return out

    def locate(self, engine, key, old, new, value_old, value_new):
        x = engine.locate(key, old, new, value_old, value_new)
        values = self._multipliers(x)
        where = f"{self.name} = {x[-1]:.10g}"
        if key == "period_doubling":
            crossing = values[int(np.argmin(np.abs(values + 1.0)))]
            detail = (f"period doubling at {where}: a multiplier passes -1 ({crossing.real:.6g}); an orbit of twice "
                      f"the period ({2 * self.period_of(x):.6g} s) branches off")
        else:
            pairs = values[values.imag > 0]
            crossing = pairs[int(np.argmin(np.abs(np.abs(pairs) - 1.0)))]
            ratio = abs(math.atan2(crossing.imag, crossing.real)) / (2 * math.pi)
            detail = (f"Neimark-Sacker (torus) point at {where}: multipliers {crossing.real:.6g}±{abs(crossing.imag):.6g}i "
                      f"cross the unit circle; a torus with rotation number {ratio:.6g} branches off")
        return {"kind": key, self.name: float(x[-1]), **self.event_state(x), **engine._special_point(x),
                "multiplier": [float(crossing.real), float(crossing.imag)], "detail": detail}

    def period_of(self, x) -> float:
        return float(self.tr.unpack(x)[1][0])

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
        from .periodic import _forced_verdict, refined_amplitudes

        def orbit(tau):
            return self.tr.flow.dense(Y, q, np.mod(tau, 1.0))[:n]

        period = self.period_of(x)
        amplitude = refined_amplitudes(orbit, 1.0, self.model.states, 20 * self.tr.M + 1)
        row = {self.name: float(x[-1]), "period": period}
        row.update({f"{s}(0)": float(v) for s, v in zip(self.model.states, Y[:n, 0])})
        row.update({f"amplitude_{s}": v for s, v in amplitude.items()})
        # The half peak-to-peak about the orbit's mean: what a gauge on an oscillating mass shows
        # when the rest position is offset (a mass on a belt, the Brusselator).
        row.update({f"half_range_{s}": v for s, v in _half_ranges(orbit, self.model.states, 20 * self.tr.M + 1).items()})
        multipliers = floquet_multipliers(self._blocks(x, Y, q))
        if self.forced:
            # The forcing fixes the phase: no multiplier is 1 by construction, every one counts.
            trivial, verdict = None, _forced_verdict(multipliers.values)
            others = multipliers.values
        else:
            trivial, verdict = orbit_verdict(multipliers)
            others = np.delete(multipliers.values, trivial)
        if self.model.n_states <= LIOUVILLE_MAX_STATES:
            from .periodic import trace_integral
            from .stability import liouville_checked

            n_p, n_u = len(self.model.param_names), len(self.model.inputs)
            trace = trace_integral(self.model, self.tr.t_nodes * period, Y[:n], q[:n_p], q[len(q) - n_u:])
            row["liouville_difference"] = float(np.sum(multipliers.log_abs)) - trace
            verdict = liouville_checked(verdict, float(np.sum(multipliers.log_abs)), trace)
        row.update(max_multiplier=float(np.max(np.abs(others))) if others.size else math.nan,
                   trivial_multiplier=math.nan if trivial is None else float(abs(multipliers.values[trivial])),
                   multipliers=" ".join(f"{v.real:.6g}{v.imag:+.6g}j" for v in multipliers.values),
                   stability=verdict.verdict,
                   residual=float(np.max(np.abs(self.residual(x) * self.row_weights(x)))))
        return row


class ForcedFamily(PeriodicFamily):
    """Responses of a periodically forced model with the forcing's period: x = (nodes, λ).

    The period is no unknown: it is the forcing period, which the continuation parameter may change
    (``rule``: "fixed", "inverse" -- T = c/λ, λ a forcing frequency -- or "proportional", T = c·λ).
    The conditions are periodicity alone; the forcing fixes the phase, so no multiplier is trivial."""

    forced = True

    def __init__(self, model: Model, param: str, y_nodes, period, params, inputs=None, *, rule, segments,
                 integrator="rk4", step=None, rtol=None, atol=None, jit=False):
        self.model, self.name, self.lam_name = model, param, param
        self.k = _param_index(model, param)
        self.phase = "forcing"
        self.rule = rule
        self.params = {k: v for k, v in dict(params).items() if k != param and k in model.param_names}
        self.inputs = dict(inputs or {})
        self.segments, self.integrator, self.step, self.rtol, self.atol, self.jit = \
            segments, integrator, step, rtol, atol, jit
        self.value0 = float(dict(params)[param])
        self.constant = {"fixed": float(period), "inverse": float(period) * self.value0,
                         "proportional": float(period) / self.value0}[rule]
        self.start_nodes = np.asarray(y_nodes, dtype=float)
        self.answer_states = model.n_states
        self.scaled, self._constant_name = _forced_scaled(model, param, rule)
        self._set_reference(self.start_nodes, float(period), self.value0, shape=None)

    def forcing_period(self, lam: float) -> float:
        c = self.constant
        return c if self.rule == "fixed" else (c / lam if self.rule == "inverse" else c * lam)

    def period_of(self, x) -> float:
        return self.forcing_period(float(x[-1]))

    def _set_reference(self, Y, T, lam, shape):
        from .periodic import _conditions

        n = self.model.n_states
        eye = np.eye(n)
        lam_name = self.name
        periodicity = _conditions(self.model, None, T, None, None, None, autonomous=False)[0]
        states, names = self.scaled.states, self.scaled.param_names

        def g(ya, yb, p_):
            return ca.vertcat(periodicity.residual(ya.vector, yb.vector, p_.vector, (states, names)), p_[lam_name] - lam)

        del eye
        bvp = BVP(self.scaled, (0.0, 1.0), NonlinearBC(g), params={**self.params, self._constant_name: self.constant},
                  unknowns={self.name: lam}, inputs=self.inputs,
                  title=f"{self.model.name}: forced responses in {self.name}")
        self._build(bvp)

    def accept(self, x):
        return x  # periodicity does not depend on the orbit: nothing to renew

    def _rebuilt(self, x):
        self._set_reference(None, self.period_of(x), float(x[-1]), None)
        return x


def _forced_scaled(model: Model, param: str, rule: str):
    """``dy/dτ = T·f(T·τ, y, p, u)`` with T = c, c/λ or c·λ (c a parameter of its own)."""
    key = f"_forced_scaled_{param}_{rule}"
    name = "forcing_constant"
    while name in model.param_names or name in model.inputs or name in model.states:
        name += "_"
    cached = model.__dict__.get(key)
    if cached is not None:
        return cached, name
    n_p = len(model.param_names)

    def rhs(t, y, p, u):
        c = p[name]
        T = c if rule == "fixed" else (c / p[param] if rule == "inverse" else c * p[param])
        return T * model.rhs_function(T * t, y.vector, p.vector[:n_p], u.vector)

    scaled = Model(model.states, rhs, {**model.defaults, name: 1.0}, model.inputs, name=f"{model.name}_forced",
                   pairs=model.pairs, aliases=model.aliases, units=model.units, positive=model.positive)
    model.__dict__[key] = scaled
    return scaled, name


# The forcing period is inferred from periodicity of f in t at a second parameter value, at these
# sample points (fixed: the verdict must not depend on chance), to this relative tolerance.
_FORCING_SAMPLES = 7
_FORCING_RATIO = 1.2345


def forcing_period_rule(model: Model, param: str, params: dict, inputs, period: float) -> str:
    """How the forcing period depends on ``param``: "fixed", "inverse" (λ is a frequency) or
    "proportional" (λ is a period), checked by periodicity of f(t, y, p) in t at another value of λ."""
    p0 = model.param_values({k: v for k, v in params.items() if k in model.param_names})
    u = model.input_values(inputs)
    k = model.param_names.index(param)
    lam0 = float(p0[k])
    rng = np.random.default_rng(20261217)
    times = rng.uniform(0.0, period, _FORCING_SAMPLES)
    states = rng.normal(size=(_FORCING_SAMPLES, model.n_states))
    candidates = [("fixed", lambda lam: period)]
    if lam0 != 0.0:
        candidates += [("inverse", lambda lam: period * lam0 / lam), ("proportional", lambda lam: period * lam / lam0)]
    lam1 = lam0 * _FORCING_RATIO if lam0 != 0.0 else 0.5
    p1 = p0.copy()
    p1[k] = lam1
    for rule, period_at in candidates:
        T = period_at(lam1)
        ok = True
        for t, y in zip(times, states):
            a = np.array(model.rhs_function(t, y, p1, u)).reshape(-1)
            b = np.array(model.rhs_function(t + T, y, p1, u)).reshape(-1)
            if not np.all(np.abs(a - b) <= 1e-9 * (1.0 + np.abs(a))):
                ok = False
                break
        if ok:
            return rule
    raise InputError(f"the forcing period changes with {param!r} in a way casbvp cannot infer (it is neither fixed, "
                     f"nor proportional to 1/{param} or to {param}): continue the forced response in another parameter")


def _half_ranges(orbit, states, samples: int) -> dict:
    """Half the peak-to-peak range of each state over one period, from a dense sampling."""
    values = orbit(np.linspace(0.0, 1.0, samples))
    return {state: float(0.5 * (values[k].max() - values[k].min())) for k, state in enumerate(states)}


def _kernel(J, size: int) -> np.ndarray:
    """An orthonormal basis (columns) of the two right singular vectors of least singular value of
    the (N-1) x N Jacobian: its null space at a branch point."""
    dense = J.toarray() if hasattr(J, "toarray") else np.asarray(J)
    if dense.shape[1] > 6000:
        raise InputError(f"branch switching here needs the null space of a {dense.shape[0]} x {dense.shape[1]} "
                         "Jacobian: use fewer segments")
    _, _, Vt = np.linalg.svd(dense)
    return Vt[-2:].T


def _switched(problem, param, event, *, params, inputs, segments, integrator, step, rtol, atol, jit):
    """The family of the other branch through ``event`` and a known direction into it: at a branch
    point the null-space direction orthogonal to the branch followed, at a period doubling the
    period-1 orbit taken twice with its flip (Floquet) vector, δ(t + T) = -δ(t)."""
    from .periodic import PeriodicSolution

    kind = event.get("kind") if isinstance(event, dict) else None
    if kind not in ("branch_point", "period_doubling"):
        raise InputError(f"`switch` must be a branch_point or period_doubling event of a continuation, got "
                         f"{kind or type(event).__name__}: there is no branch to switch to there")
    if param not in event:
        raise InputError(f"the {kind} event is not one of parameter {param!r}")
    lam = float(event[param])
    if isinstance(problem, Model):
        if kind != "branch_point":
            raise InputError("a period doubling is an event of orbits: switch from the PeriodicSolution's branch")
        values = {**dict(params or {}), param: lam}
        family = EquilibriumFamily(problem, param, params=values, inputs=inputs)
        x = np.append(np.asarray(event["y"], dtype=float), lam)
        known = np.asarray(event["tangent"], dtype=float)
    elif isinstance(problem, PeriodicSolution):
        if "nodes" not in event:
            raise InputError(f"the {kind} event carries no orbit to switch from (it is not one of a periodic branch)")
        Y = np.asarray(event["nodes"], dtype=float)
        T = float(event["unknowns"][0]) if "unknowns" in event and not isinstance(event["unknowns"], dict) \
            else float(event["period"])
        model = problem.model
        values = {**problem.params, param: lam}
        flow = problem._flow
        integ = integrator or flow.name
        M = Y.shape[1] - 1
        step_tau = flow.h if step is None and integ == flow.name and hasattr(flow, "steps_per_segment") else (
            None if step is None else float(step) / T)
        inputs = dict(problem.bvp.inputs) if problem.bvp is not None else inputs
        if kind == "period_doubling":
            single = PeriodicFamily(model, param, Y, T, values, inputs, segments=M, integrator=integ, step=step_tau,
                                    rtol=rtol or getattr(flow, "rtol", None), atol=atol or getattr(flow, "atol", None),
                                    jit=jit)
            x1 = single.tr.pack(single.start_nodes, np.array([T, lam]))
            blocks = single._blocks(x1, single.start_nodes, single.tr.q_of(np.array([T, lam])))
            monodromy = np.eye(model.n_states)
            for k in range(blocks.shape[2]):
                monodromy = blocks[:, :, k] @ monodromy
            mus, vectors = np.linalg.eig(monodromy)
            v = np.real(vectors[:, int(np.argmin(np.abs(mus + 1.0)))])
            delta = [v]
            for k in range(blocks.shape[2]):
                delta.append(blocks[:, :, k] @ delta[-1])
            delta = np.array(delta).T  # (n, M + 1), delta[:, M] ≈ -v
            Y2 = np.hstack([Y[:, :M], Y[:, :M], Y[:, M:]])
            D2 = np.hstack([delta[:, :M], -delta[:, :M], -delta[:, M:]])
            # On τ ∈ [0, 1] with twice the period, half the step in τ keeps the step in time.
            family = PeriodicFamily(model, param, Y2, 2 * T, values, inputs, segments=2 * M, integrator=integ,
                                    step=None if step_tau is None else step_tau / 2, rtol=rtol or getattr(flow, "rtol", None),
                                    atol=atol or getattr(flow, "atol", None), jit=jit)
            x = family.tr.pack(family.start_nodes, np.array([2 * T, lam]))
            # The doubled system's null space at the point holds the period-1 branch taken twice and
            # the flip direction; the former, from the period-1 family's own tangent, is the one to
            # leave (a projection of the flip vector alone would mix it in: the phase row).
            _, J1 = single.jacobian(x1)
            tangent1 = _kernel(J1, x1.size)[:, -1]
            tY, tpu = single.tr.unpack(tangent1)
            known = family.tr.pack(np.hstack([tY[:, :M], tY[:, :M], tY[:, M:]]), np.array([2 * tpu[0], tpu[1]]))
            flip = family.tr.pack(D2, np.zeros(2))
            _, J = family.jacobian(x)
            K = _kernel(J, x.size)
            along = K.T @ known
            other = K @ np.array([-along[1], along[0]])
            other *= 1.0 if float(other @ flip) >= 0 else -1.0
            return family, x, other / np.linalg.norm(other)
        family = PeriodicFamily(model, param, Y, T, values, inputs, segments=M, integrator=integ, step=step_tau,
                                rtol=rtol or getattr(flow, "rtol", None), atol=atol or getattr(flow, "atol", None), jit=jit)
        x = family.tr.pack(family.start_nodes, np.array([T, lam]))
        known = np.asarray(event["tangent"], dtype=float)
    else:
        raise InputError("`switch` needs the Model (equilibria) or a PeriodicSolution (orbits) the branch came from")
    _, J = family.jacobian(x)
    K = _kernel(J, x.size)
    if known.shape != (x.size,):
        raise InputError("the branch point's tangent does not fit this problem: switch with the problem it came from")
    # The null-space direction orthogonal to the branch that was followed.
    along = K.T @ known
    other = K @ np.array([-along[1], along[0]])
    return family, x, other / np.linalg.norm(other)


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
                 phase: str | None = None, mirror: float | None = None, accuracy: float | None = None,
                 estimate_error: bool = True, at=None, start=None, switch=None, time_limit: float | None = None):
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
    accuracy : float, optional
        The global error every point of a BVP or orbit branch must meet (default 1e-8; see
        docs/accuracy.md): each point's error is estimated and the step refined (or lengthened)
        along the branch; a branch whose point cannot meet it stops there and says why
        (``limit`` "accuracy").  A ``step`` (CVODES: ``rtol``/``atol``) given is kept as given.
        Equilibria have no discretization: they are solved to ``tol``.
    estimate_error : bool
        False: points satisfy the discrete equations only, with the given or default step (a
        path to a guess, not an answer).
    start : dict, optional
        With ``param`` two names ``(vary, free)``: a Hopf or fold event of an equilibrium
        continuation of ``problem`` (a Model), whose curve in the two parameters is followed as
        ``vary`` goes to ``to`` (the stability boundary itself).  Codimension-two points on it are
        events: Bautin (l₁ changes sign), Bogdanov-Takens, zero-Hopf; cusp on a fold curve.
    switch : dict, optional
        A ``branch_point`` event (of equilibria: ``problem`` the Model; of orbits: a
        PeriodicSolution of that branch) or a ``period_doubling`` event: follow the other branch
        through it (at a period doubling, the orbit of twice the period) towards ``to``.
    at : sequence of float, optional
        Parameter values to land on exactly on the way (every time the branch passes one: on
        both sides of a fold, as often as it crosses), marked in the ``label`` column.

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
    if isinstance(param, (list, tuple)) and len(param) == 2 and all(isinstance(p, str) for p in param):
        param = tuple(param)
        if param[0] == param[1]:
            raise InputError(f"a two-parameter curve needs two different parameters, got {param[0]!r} twice")
    elif not isinstance(param, str):
        raise InputError(f"`param` must be a parameter name (or two, for a curve of special points), got {param!r}")
    elif start is not None:
        raise InputError("`start` (a Hopf or fold event) begins a two-parameter curve: give `param` as two names")
    if isinstance(to, bool) or not isinstance(to, (int, float, np.floating)) or not math.isfinite(to):
        raise InputError(f"`to` must be a finite number, got {to!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise InputError(f"`max_steps` must be a positive integer, got {max_steps!r}")
    if resume and out is None:
        raise InputError("`resume` needs `out`, the directory of the branch to resume")
    labels = _labels(at)
    for name, value in (("ds", ds), ("ds_min", ds_min), ("ds_max", ds_max)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float, np.floating))
                                  or not math.isfinite(value) or value <= 0):
            raise InputError(f"`{name}` must be a positive number, got {value!r}")
    if estimate_error:
        from .solvers import check_accuracy
        from .solvers.accuracy import DEFAULT_ACCURACY

        accuracy = DEFAULT_ACCURACY if accuracy is None else check_accuracy(accuracy)
    else:
        accuracy = None
    switched = None
    if switch is not None:
        if not isinstance(param, str) or resume:
            raise InputError("`switch` goes with one parameter name and a fresh branch (no resume)")
        family, x_bp, switched = _switched(problem, param, switch, params=params, inputs=inputs, segments=segments,
                                           integrator=integrator, step=step, rtol=rtol, atol=atol, jit=jit)
        if isinstance(family, _ShootingFamily):
            family.fixed = _fixed_settings(family.integrator, step, rtol, atol)
        x0 = x_bp
    else:
        family, x0 = _family(problem, param, guess=guess, segments=segments, integrator=integrator, step=step,
                             rtol=rtol, atol=atol, tol=tol, params=params, inputs=inputs, jit=jit, phase=phase,
                             accuracy=accuracy, start=start)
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
                        mirror=None if mirror is None else float(mirror), accuracy=accuracy, at=labels)
    engine = Engine(family, settings)

    def on_point(index, point, info):
        if index == start_index and resume:
            return
        rows.append({"point": index, **info})
        if out_dir is not None:
            _save_state(out_dir, rows, point, index, start_value)

    if switched is not None:
        # Off the branch point along the other branch's direction, onto that branch.
        x1, _ = engine.correct(x0 + settings.ds * switched, switched, natural=False)
        if x1 is None:
            raise NotFoundError(f"no branch found off the {switch['kind'].replace('_', ' ')} at {param} = "
                                f"{x0[-1]:.10g} in the switching direction: try a smaller `ds`")
        x0, tangent0 = family.accept(x1), switched
    events, stop = engine.run(x0, tangent0=tangent0, ds0=ds0, on_point=on_point, start_index=start_index, grow=grow,
                              keep_direction=switched is not None)
    if resume and (out_dir / "events.json").exists():
        # The events of the runs before (written when each of them ended) stay with the branch.
        earlier = json.loads((out_dir / "events.json").read_text()).get("events", [])
        events = [e for e in earlier if e.get("kind") not in ("target", "stopped")] + events
    frame = pd.DataFrame(rows)
    model = family.bvp.model if hasattr(family, "bvp") else family.model
    # Units of the model's names (a chain's x1 in m, beta[1] in N·s/m), for the axes of its figures.
    if isinstance(param, tuple):
        frame.attrs["free"] = param[1]
        param = param[0]
    frame.attrs["forced"] = bool(getattr(family, "forced", False))
    frame.attrs.update(events=events, stop=stop, kind=family.kind, param=param, steps=engine.steps, accuracy=accuracy,
                       limit=engine.limit, seconds=time.perf_counter() - started, units=dict(model.units))
    if hasattr(family, "tr"):
        Y, pu = family.tr.unpack(engine.last.x)
        names = list(family.tr.bvp.unknowns)
        frame.attrs.update(last_nodes=Y, last_unknowns={k: float(v) for k, v in zip(names, pu) if k != family.lam_name})
    if out_dir is not None:
        _write_events(out_dir, frame)
    return frame


MAX_LABELS = 10_000


def _labels(at) -> tuple:
    if at is None:
        return ()
    values = [at] if isinstance(at, (int, float, np.floating)) and not isinstance(at, bool) else at
    try:
        values = list(values)
    except TypeError:
        raise InputError(f"`at` must be a list of parameter values, got {at!r}") from None
    if len(values) > MAX_LABELS:
        raise InputError(f"`at` holds {len(values)} values; at most {MAX_LABELS} are allowed")
    for value in values:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not math.isfinite(value):
            raise InputError(f"`at` must hold finite numbers (parameter values), got {value!r}")
    return tuple(sorted({float(v) for v in values}))


def _fixed_settings(integrator, step, rtol, atol) -> frozenset:
    """The discretization settings the caller gave for this integrator (kept as given)."""
    given = {"step": step} if integrator != "cvodes" else {"rtol": rtol, "atol": atol}
    return frozenset(name for name, value in given.items() if value is not None)


def _family(problem, param, *, guess, segments, integrator, step, rtol, atol, tol, params, inputs, jit, phase=None,
            accuracy=None, start=None):
    from .periodic import PeriodicSolution
    from .stability import equilibrium

    if isinstance(problem, PeriodicSolution):
        if param not in problem.params:
            raise InputError(f"unknown parameter {param!r} to continue in; expected one of: {', '.join(problem.params)}")
        flow = problem._flow
        integ = integrator or flow.name
        if step is None and integ == flow.name and hasattr(flow, "steps_per_segment"):
            step_tau = flow.h  # the orbit's own step (refined to its accuracy): the branch starts from it
        else:
            step_tau = None if step is None else float(step) / problem.period
        from .periodic import is_autonomous

        if not is_autonomous(problem.model):
            if phase is not None:
                raise InputError("a forced response has the forcing's period and phase: `phase` does not apply")
            rule = forcing_period_rule(problem.model, param, problem.params, dict(problem.bvp.inputs)
                                       if problem.bvp is not None else None, problem.period)
            family = ForcedFamily(problem.model, param, problem.y_nodes, problem.period, problem.params,
                                  dict(problem.bvp.inputs) if problem.bvp is not None else None, rule=rule,
                                  segments=segments if segments is not None else len(problem.t_nodes) - 1,
                                  integrator=integ, step=step_tau, rtol=rtol or getattr(flow, "rtol", None),
                                  atol=atol or getattr(flow, "atol", None), jit=jit)
            family.fixed = _fixed_settings(integ, step, rtol, atol)
            return family, family.tr.pack(family.start_nodes, np.array([problem.params[param]]))
        if phase is None:
            phase = "integral" if str(problem.stats.get("phase", "")).startswith("phase: integral") else "poincare"
        family = PeriodicFamily(problem.model, param, problem.y_nodes, problem.period, problem.params,
                                dict(problem.bvp.inputs) if problem.bvp is not None else None,
                                segments=segments if segments is not None else len(problem.t_nodes) - 1,
                                integrator=integ, step=step_tau,
                                rtol=rtol or getattr(flow, "rtol", None), atol=atol or getattr(flow, "atol", None), jit=jit,
                                phase=phase)
        family.fixed = _fixed_settings(integ, step, rtol, atol)
        x0 = family.tr.pack(family.start_nodes, np.array([problem.period, problem.params[param]]))
        return family, x0
    if isinstance(param, tuple):
        vary, free = param
        if not isinstance(problem, Model):
            raise InputError("a two-parameter curve follows special points of a Model's equilibria: give the Model")
        if not (isinstance(start, dict) and start.get("kind") in ("hopf", "fold")):
            raise InputError("a two-parameter curve starts at a Hopf or fold event of an equilibrium continuation: "
                             "give it as `start`")
        for name in (vary, free):
            _param_index(problem, name)
        values = dict(params or {})
        found_in = [name for name in (vary, free) if name in start]
        if len(found_in) != 1:
            raise InputError(f"the {start['kind']} event must come from a continuation in {vary!r} or {free!r}")
        values[found_in[0]] = float(start[found_in[0]])
        cls = HopfCurveFamily if start["kind"] == "hopf" else FoldCurveFamily
        family = cls(problem, vary, free, start, params=values, inputs=inputs)
        return family, family.accept(family.polish(family.x0))
    if isinstance(problem, Model):
        eq = equilibrium(problem, params=params, inputs=inputs, guess=guess)
        family = EquilibriumFamily(problem, param, params=params, inputs=inputs)
        return family, np.append(eq.y, family.p[family.k])
    if isinstance(problem, BVP):
        from .solvers import solve

        options = dict(problem.solver_options)
        def pick(value, key, default=None):
            return value if value is not None else options.get(key, default)

        chosen = pick(integrator, "integrator")
        if chosen is None and accuracy is None:
            chosen = "rk4"
        family = BVPFamily(problem, param, segments=pick(segments, "segments"), integrator=chosen or "rk4",
                           step=pick(step, "step"), rtol=pick(rtol, "rtol"), atol=pick(atol, "atol"), jit=jit)
        family.fixed = _fixed_settings(family.integrator, family.step, family.rtol, family.atol)
        # The starting point, solved as a BVP of its own (λ fixed by the placeholder row), to the
        # accuracy when one is asked: the branch then starts from the discretization that met it.
        start = family.family_bvp
        first = solve(start, "newton", segments=family.tr.M, integrator=chosen, step=family.step,
                      rtol=family.rtol, atol=family.atol, tol=tol, guess=guess, throw=False,
                      estimate_error=accuracy is not None, accuracy=accuracy, fallback=None)
        if not first.discretely_solved:
            raise InputError(f"the starting problem ({param} = {family.start_value:g}) was not solved: {first.message}")
        # One whose accuracy is not shown (a step fixed by the caller) is judged by the engine at
        # the start of the branch, which then stops there and says why.
        if accuracy is not None:
            flow = first._flow
            settings = {"integrator": flow.name}
            if hasattr(flow, "steps_per_segment"):
                settings["step"] = flow.h
            elif flow.name == "cvodes":
                settings.update(rtol=flow.rtol, atol=flow.atol)
            if any(getattr(family, key) != value for key, value in settings.items()):
                family.refine(settings, None)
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
    index = int(data["index"])
    # branch.csv is replaced before branch-state.npz: a run killed between the two leaves the table
    # one point ahead of the state it resumes from, and that point is computed again.
    rows = [row for row in rows if int(row.get("point", -1)) <= index]
    start = float(data["start"]) if "start" in data else float(rows[0][family.name]) if rows else float(x[-1])
    return rows, x, np.asarray(data["tangent"], dtype=float), float(data["ds"]), index, start


def _write_events(directory: Path, frame) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"events": frame.attrs["events"], "stop": frame.attrs["stop"], "param": frame.attrs["param"],
                       "kind": frame.attrs["kind"]}, indent=2)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".events.", suffix=".json")
    with os.fdopen(fd, "w") as handle:
        handle.write(text + "\n")
    os.replace(tmp, directory / "events.json")
