"""The continuation engine, one for every family.

The unknowns ``x`` end with the continuation parameter λ; the family supplies ``F(x)`` (one row
fewer than unknowns) and its sparse Jacobian, and the engine follows ``F(x) = 0`` by

* pseudo-arclength (Keller): tangent predictor, Newton corrector on ``[F(x); τᵀW(x - x_pred)]``,
  so folds (turning points) are passed: the tangent's λ-component changes sign there;
* natural parameter: λ fixed at each step, which stops at a fold.

Step-size control halves a failed step and lengthens an easy one; every point of a discretized
family is brought to the accuracy (``Engine.controlled``).  Events are sign changes between two
points: folds (dλ/ds), branch points (the augmented Jacobian's determinant without a fold) and the
family's test functions (Hopf points, period doublings, ...), each located along the branch by the
Illinois variant of regula falsi; labelled values and the target are landed on exactly.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..solvers.accuracy import MAX_REFINEMENTS, refined_settings, SAFETY, TARGET


# -- the engine -------------------------------------------------------------------------------------
# A point's estimate is polished before the step is refined only when the Newton step left at it
# is at least this share of the estimate: a smaller one can only move the estimate by as much.
POLISH_SHARE = 0.01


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
    # Largest factor by which the accuracy control may multiply the steps per segment of the
    # branch's first discretization (None: up to the total step limit).
    max_refinement: float | None = None


def _determinant(lu) -> tuple[float, float]:
    """(sign, log |det|) of the matrix factorized by scipy's splu (P_r A P_c = L U, L unit lower)."""
    diag = lu.U.diagonal()
    sign = float(np.prod(np.sign(diag)))
    with np.errstate(divide="ignore"):
        log_abs = float(np.sum(np.log(np.abs(diag))))
    return sign * _parity(lu.perm_r) * _parity(lu.perm_c), log_abs


def _parity(perm: np.ndarray) -> float:
    """Sign of a permutation, (-1)^(n - its number of cycles).  Each index is labelled with the
    smallest index of its cycle by pointer doubling (log2 n array passes, not a Python loop over
    the indices: 0.02 ms against 0.08 ms for a 296-unknown system, twice per continuation step)."""
    perm = np.asarray(perm)
    label = np.arange(perm.size)
    jump = perm.copy()
    for _ in range(max(1, perm.size.bit_length())):
        label = np.minimum(label, label[jump])
        jump = jump[jump]
    cycles = int(np.count_nonzero(label == np.arange(perm.size)))
    return -1.0 if (perm.size - cycles) % 2 else 1.0


def _augmented(J, row):
    """[J; row] in CSC for J with one row fewer than columns: the row's nonzeros appended to J's
    columns, entry for entry the matrix scipy's vstack makes, without its format conversions
    (which cost several times the factorization of a small orbit's system)."""
    from scipy.sparse import csc_matrix

    J = J.tocsc()
    if not J.has_sorted_indices:
        J = J.sorted_indices()
    m, n = J.shape
    row = np.asarray(row, dtype=float).reshape(-1)
    keep = row != 0
    indptr = J.indptr.copy()
    indptr[1:] += np.cumsum(keep)
    data = np.empty(indptr[-1])
    indices = np.empty(indptr[-1], dtype=J.indices.dtype)
    moved = np.arange(J.nnz) + np.repeat(indptr[:-1] - J.indptr[:-1], np.diff(J.indptr))
    data[moved], indices[moved] = J.data, J.indices
    last = indptr[1:][keep] - 1  # the new row is the last one of each column it has an entry in
    data[last], indices[last] = row[keep], m
    return csc_matrix((data, indices, indptr), shape=(m + 1, n))


# Index maps of _with_last_row, by Jacobian layout and pattern of the new row: a branch's Jacobians
# share their layout (the transcription's), and an arclength row's pattern rarely changes.
_LAST_ROW_MAPS: dict = {}
_LAST_ROW_MAPS_KEPT = 16


def _with_last_row(J, row):
    """The square CSC matrix J (rows ascending in each column) with its last row replaced by
    ``row``'s nonzeros: entry for entry ``_augmented(J[:-1, :], row)``, without building the slice
    (each sparse matrix scipy builds costs about as much as these few array passes)."""
    from scipy.sparse import csc_matrix

    m, n = J.shape
    row = np.asarray(row, dtype=float).reshape(-1)
    new = row != 0
    key = (id(J.indptr), m, n, new.tobytes())
    maps = _LAST_ROW_MAPS.get(key)
    if maps is None or maps[0] is not J.indptr or not np.array_equal(maps[1], J.indices):
        indptr, indices = J.indptr, J.indices
        keep = indices != m - 1
        kept_before = np.zeros(indices.size + 1, dtype=np.int64)
        np.cumsum(keep, out=kept_before[1:])
        kept = np.diff(kept_before[indptr])
        new_indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(kept + new, out=new_indptr[1:])
        moved = np.arange(kept_before[-1]) + np.repeat(new_indptr[:-1] - kept_before[indptr[:-1]], kept)
        last = new_indptr[1:][new] - 1
        new_indices = np.empty(new_indptr[-1], dtype=indices.dtype)
        new_indices[moved], new_indices[last] = indices[keep], m - 1
        # The layout's arrays are kept with the maps, so their identities are not reused meanwhile.
        maps = (indptr, indices.copy(), np.flatnonzero(keep), moved, last, new_indices,
                new_indptr.astype(indptr.dtype))
        if len(_LAST_ROW_MAPS) >= _LAST_ROW_MAPS_KEPT:
            _LAST_ROW_MAPS.pop(next(iter(_LAST_ROW_MAPS)))
        _LAST_ROW_MAPS[key] = maps
    _, _, keep_at, moved, last, new_indices, new_indptr = maps
    data = np.empty(new_indices.size)
    data[moved], data[last] = J.data[keep_at], row[new]
    return csc_matrix((data, new_indices.copy(), new_indptr.copy()), shape=(m, n))


# The tangent's system [J; r] and the point's [J; τᵀW] differ in their last row only; the second
# is solved from the first's factors (Sherman-Morrison) while the weighted norm of the first's
# solution, 1 / cos of the angle between r and τ for r = the previous tangent, stays below this: its
# rounding is amplified by about the square of it.  Beyond (a sharp turn) it is factorized itself.
ROW_UPDATE_MAX_NORM = 4.0


class _RowReplaced:
    """Solves with ``A + e_n vᵀ`` from the factors ``lu`` of A (Sherman-Morrison), given
    ``w = A⁻¹e_n / (1 + vᵀA⁻¹e_n)``: the solution is ``A⁻¹b - w·(vᵀA⁻¹b)``."""

    def __init__(self, lu, w, v):
        self.lu, self.w, self.v = lu, w, v

    def solve(self, b):
        y = self.lu.solve(b)
        return y - np.multiply.outer(self.w, self.v @ y)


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

    def _jacobian(self, x):
        """(F, J, bordered): F and J from the family, and ``bordered(row)``, [J; row] in CSC.  A
        family that offers its full Jacobian (its last row a placeholder the engine's row replaces)
        has that row replaced, not J sliced and then bordered."""
        full = getattr(self.family, "full_jacobian", None)
        if full is None:
            F, J = self.family.jacobian(x)
            return F, J, lambda row: _augmented(J, row)
        F, J = full(x)
        return F, J, lambda row: _with_last_row(J, row)

    def tangent(self, x, previous=None, direction: float = 1.0):
        from scipy.sparse.linalg import splu

        _, J, bordered = self._jacobian(x)
        if previous is None:
            row = np.zeros(x.size)
            row[-1] = 1.0
            rhs_last = direction
        else:
            row = previous * self.weights(x)
            rhs_last = 1.0
        try:
            lu = splu(bordered(row))
        except RuntimeError:
            return None, 0.0
        b = np.zeros(x.size)
        b[-1] = rhs_last
        t = lu.solve(b)
        norm = math.sqrt(float(np.sum(self.weights(x) * t * t)))
        if not (norm > 0 and math.isfinite(norm)):
            return None, 0.0
        t /= norm
        # The determinant of [J; τᵀW] itself (not of the system used to find τ) and factors that
        # solve with it are kept for the error estimate of the point (nonsingular at a fold, unlike
        # J's square part with λ fixed).  By the matrix determinant lemma, with u = t_raw / rhs_last
        # and v = τᵀW - r: det [J; τᵀW] = det [J; r] · (1 + vᵀu) = det [J; r] · norm / rhs_last.
        new_row = t * self.weights(x)
        if norm <= ROW_UPDATE_MAX_NORM:
            sign, log_abs = _determinant(lu)
            sign *= math.copysign(1.0, rhs_last)
            self.last_log_abs_det = log_abs + math.log(norm / abs(rhs_last))
            # A⁻¹e_n = t_raw / rhs_last over 1 + vᵀu = norm / rhs_last: the unit tangent t itself.
            self.last_lu = _RowReplaced(lu, t, new_row - row)
            return t, sign
        try:
            self.last_lu = splu(bordered(new_row))
            sign, self.last_log_abs_det = _determinant(self.last_lu)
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
            F, J, bordered = self._jacobian(x)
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
                lu = splu(bordered(row))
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
        flow = getattr(getattr(self.family, "tr", None), "flow", None)
        self._first_steps = getattr(flow, "steps_per_segment", None)
        self.limit = None  # "steps" or "time" when max_steps or the deadline ended the run
        direction = 1.0 if s.to >= x0[-1] else -1.0
        x0 = self.family.accept(x0)
        if tangent0 is None:
            tangent0, sign0 = self.tangent(x0, direction=direction)
        else:
            # The tangent at x0 itself, oriented along the one given and of unit length in the
            # weighted norm that steps and turn checks measure in: a direction off a branch point
            # is neither (the other branch's direction at the point, of unit Euclidean length).
            tangent0, sign0 = self.tangent(x0, previous=tangent0)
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
        # A resumed run has no point before its first, which the predictor's bend and the check for
        # a hidden pair of zeros need: its first step is at most a new run's first step.
        current = _Point(x0, tangent0, min(ds0, s.ds) if ds0 and start_index > 0 else ds0 or s.ds, sign0)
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
        before = None  # the point before the current one: with it, the predictor follows the curve's bend
        tests_before = {}  # the test functions there
        for _ in range(s.max_steps):
            if s.deadline is not None and time.perf_counter() > s.deadline:
                stop = f"time limit reached at {self.family.name} = {current.x[-1]:.8g}"
                self.limit = "time"
                events.append({"kind": "stopped", "index": index, self.family.name: float(current.x[-1]), "detail": stop})
                break
            self.steps += 1
            ds = current.ds
            if s.arclength:
                x_pred = current.x + ds * current.tangent + self._bend(before, current, ds)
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
            # Also after a natural step onto a label: it may carry on what the arclength corrector did.
            if s.arclength and self._folds_twice(current, x_new, t_new):
                if shrink(f"the branch folds twice within the smallest step ({s.ds_min:g}) at {where}", restore=True):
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
            hidden = self._hidden_pair(before, tests_before, current, tests, x_new, tests_new, ds)
            if hidden is not None:
                if shrink(f"the {hidden} test function dips through zero and back within the smallest step at {where}",
                          restore=True):
                    continue
                break
            index += 1
            grow = 1.5 if iterations <= 3 else (1.0 if iterations <= 5 else 0.7)
            new = _Point(x_new, t_new, min(s.ds_max, ds * grow), sign_new)
            found = self._events(current, new, tests, tests_new, index)
            events.extend(found)
            ends = [(e, e.pop("end_point")) for e in found if "end_point" in e]
            if ends:
                # The family ends at this special point (beyond it its points are not what it follows:
                # a Neimark-Sacker curve's past a strong resonance are neutral saddles): its last row
                # is the point itself, brought to the accuracy like any other.
                end, x_end = ends[0]
                t_end, sign_end = self.tangent(x_end, previous=current.tangent)
                if t_end is not None:
                    x_end, t_end, sign_end, error, reason = self.controlled(x_end, t_end, sign_end, coarsen=False)
                if t_end is None or reason is not None:
                    stop = f"{end['detail']} (its point not brought to the accuracy: {reason or 'no tangent'})"
                else:
                    new = _Point(x_end, t_end, new.ds, sign_end)
                    info = {**self.family.describe(x_end), **self._accuracy_columns(error)}
                    info.update(ds=ds, corrector_iterations=iterations,
                                event=",".join(e["kind"] for e in found if e["index"] == index))
                    if on_point:
                        on_point(index, new, info)
                    current = new
                    stop = end["detail"]
                events.append({"kind": "stopped", "index": index, self.family.name: float(current.x[-1]),
                               "detail": stop})
                break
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
            (before, tests_before), (current, tests) = (current, tests), (new, tests_new)
            if target_crossed or abs(x_new[-1] - s.to) <= 1e-12 * (1.0 + abs(s.to)):
                events.append({"kind": "target", "index": index, self.family.name: float(x_new[-1]),
                               "detail": f"{self.family.name} = {goal:g} reached"})
                stop = "target reached" if goal == s.to else "mirror target reached"
                break
            ending = getattr(self.family, "branch_end", None)
            reason = ending(x_new) if ending is not None else None
            if reason is not None:
                stop = reason
                events.append({"kind": "stopped", "index": index, self.family.name: float(x_new[-1]), "detail": stop})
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
            met = error["trusted"] and SAFETY * error["max"] <= accuracy
            if not polished and not met and error.get("newton", math.inf) < POLISH_SHARE * error["max"]:
                # What is left is the discretization's: a polish would not change the estimate, and
                # the refinement below polishes at the finer step anyway.
                polished = True
            if not polished and not met:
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
            first = getattr(self, "_first_steps", None)
            limit = self.s.max_refinement
            if limit is not None and first and "step" in settings and \
                    family.tr.flow.H / settings["step"] > limit * first * (1 + 1e-9):
                return x, tangent, sign, None, (f"the step limit: the accuracy needs more than {limit:g} times the "
                                                f"first {first} steps per segment")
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

    # The bend is followed only where the tangent turned this little between the last two points
    # (cos of the angle), and its term is at most this share of the step.
    BEND_COSINE = 0.9
    BEND_SHARE = 0.5

    def _bend(self, before, current: _Point, ds: float) -> np.ndarray:
        """The second-order term of the predictor, ds²/2 · dτ/ds, with the tangent's change from the
        point before: the tangent alone leaves the prediction O(ds²) off the curve where the branch
        bends (a van der Pol orbit as μ grows), which costs the corrector one or two sweeps more."""
        zero = np.zeros_like(current.x)
        if before is None:
            return zero
        w = self.weights(current.x)
        distance = math.sqrt(float(np.sum(w * (current.x - before.x) ** 2)))
        if not (distance > 0 and float(np.sum(w * current.tangent * before.tangent)) >= self.BEND_COSINE):
            return zero
        term = 0.5 * ds * ds * (current.tangent - before.tangent) / distance
        size = math.sqrt(float(np.sum(w * term * term)))
        return term if math.isfinite(size) and size <= self.BEND_SHARE * ds else zero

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

    def _folds_twice(self, old: _Point, x_new, t_new) -> bool:
        """Whether the step went back in λ against both tangents.  On a smooth arc λ then turns
        twice inside the step: two folds, whose signs cancel in the tangents and the determinant, so
        neither would be seen (an S-shaped branch jumped over by one long step); or the corrector
        left the arc for another part of the curve.  Either way the step is too long."""
        lam_old, lam_new = float(old.x[-1]), float(x_new[-1])
        if old.tangent[-1] * t_new[-1] <= 0:
            return False  # one fold (or the tangent's λ-part at zero): the events find it
        # λ of a converged point is known to about the corrector's tolerance, or the accuracy.
        margin = 10.0 * max(self.s.tol, self.s.accuracy or 0.0) * (1.0 + abs(lam_old))
        return (lam_new - lam_old) * old.tangent[-1] < 0 and abs(lam_new - lam_old) > margin

    # A step is not shortened for a hidden pair of zeros below this share of ds_max (nor below
    # ds_min): a pair closer than that can still be missed.  The parabola's test is specific enough
    # (a convex approach that levels off does not trip it) that the share can be small.
    HIDDEN_PAIR_MIN_SHARE = 1.0 / 64.0

    def _hidden_pair(self, before, tests_before, current, tests, x_new, tests_new, ds) -> str | None:
        """The test function (if any) whose parabola through the point before, this one and the
        new one dips through zero inside the step while both ends have the same sign: two zeros
        there, such as a pair of Hopf points between two points of an equilibrium branch, would
        cancel in the signs the events look at.  (A function that levels off, or only touches
        zero, is a parabola that does not.)  The step is then halved, down to HIDDEN_PAIR_MIN_SHARE
        · ds_max, and never below ds_min."""
        s = self.s
        if before is None or ds <= self.HIDDEN_PAIR_MIN_SHARE * s.ds_max or 0.5 * ds < s.ds_min:
            return None
        w = self.weights(current.x)
        behind = math.sqrt(float(np.sum(w * (current.x - before.x) ** 2)))
        ahead = math.sqrt(float(np.sum(w * (x_new - current.x) ** 2)))
        if not (behind > 0 and ahead > 0 and math.isfinite(behind + ahead)):
            return None
        for key, value in tests.items():
            old, new = tests_before.get(key), tests_new.get(key)
            if old is None or new is None or not all(map(math.isfinite, (old, value, new))) or value * new <= 0:
                continue  # a sign change (or a zero) is the events' to find
            # p(σ) = value + β σ + γ σ² through (-behind, old), (0, value), (ahead, new).
            gamma = ((new - value) / ahead + (old - value) / behind) / (ahead + behind)
            beta = (new - value) / ahead - gamma * ahead
            if gamma == 0.0:
                continue
            vertex = -beta / (2.0 * gamma)
            if 0.0 < vertex < ahead and (value - beta * beta / (4.0 * gamma)) * value < 0:
                return key
        return None

    def _events(self, old: _Point, new: _Point, tests_old, tests_new, index):
        events = []
        name = self.family.name
        fold = old.tangent[-1] * new.tangent[-1] < 0
        if fold:
            # Turning point: dλ/ds changes sign; located where the tangent's λ-part vanishes.
            x, located, accuracy = self._located(old, new, lambda: (old.tangent[-1], new.tangent[-1],
                                                                     self._fold_test(old)))
            events.append({"kind": "fold", "index": index, name: float(x[-1]), "located": located, **accuracy,
                           **self.family.event_state(x),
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
        return math.nan if getattr(self, "last_lu", None) is None else self.last_log_abs_det

    def _determinant_test(self, old: _Point, reference: float):
        def test(x):
            _, sign = self.tangent(x, previous=old.tangent)
            lu = getattr(self, "last_lu", None)
            if lu is None or sign == 0.0:
                return 0.0
            return sign * math.exp(min(self.last_log_abs_det - reference, 700.0))
        return test

    def _located(self, old: _Point, new: _Point, bracket):
        """A special point: the zero of the test that ``bracket()`` gives (with its values at the two
        points), refined until its own error estimate meets the accuracy (the step refined there, then
        the zero located again).  Returns (x, converged, error columns)."""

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
            out["y"] = x[: self.family.model.n_states].tolist()  # a curve's unknowns go on past the state
            if hasattr(self.family, "eigenvalues"):
                eig = self.family.eigenvalues(x)
                crossing = eig[int(np.argmin(np.abs(eig)))]  # the eigenvalue through zero
                out["eigenvalue"] = [float(crossing.real), float(crossing.imag)]
        return out

    # A zero bracketed this closely (in arclength, a fraction of the accuracy) is located, even where
    # the test cannot be evaluated inside the bracket: a point's λ moves by at most (1 + |λ|)·ds.
    BRACKET_SHARE = 0.1

    def _bracket_tolerance(self) -> float:
        return self.BRACKET_SHARE * (self.s.accuracy if self.s.accuracy is not None else self.s.tol)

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
            fc = math.nan if x_c is None else test(x_c)
            if not math.isfinite(fc) and abs(b - a) > self._bracket_tolerance():
                # Regula falsi aimed (nearly) at the singular point itself: the midpoint of the
                # longer part of the bracket is far enough from it to be corrected, and halves it.
                c = 0.5 * (a + c) if c - a > b - c else 0.5 * (c + b)
                x_c, _ = self.correct(old.x + c * old.tangent, old.tangent, natural=False)
                fc = math.nan if x_c is None else test(x_c)
            if not math.isfinite(fc):
                # Next to the special point the corrector's matrix may be singular (at a branch point
                # [J; τᵀW] is, and regula falsi on an odd test aims right at it): the bracket, whose
                # ends are points of the branch, is then how well the zero is located.
                converged = bool(abs(b - a) <= self._bracket_tolerance())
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
