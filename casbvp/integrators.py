"""Per-segment flow maps ``y(t_i) -> y(t_{i+1})`` with exact sensitivities.

Every flow map works on uniform segments of length ``H`` and evaluates all segments at once
(CasADi ``map``).  It offers

* ``propagate(Y0, q)``: end states of every segment (no sensitivities);
* ``sensitivities(Y0, q)``: end states and ``S_i = d y_{i+1} / d (y_i, p_unknown)``;
* ``dense(Y_nodes, q, t)``: states at arbitrary times, re-integrated from the node that precedes
  each time with the same integrator (never interpolated between nodes);
* ``samples(Y_nodes, q, per_segment)``: states along the whole trajectory, at least that many per
  segment (a fixed-step map's own steps where they are as many).

``q`` is the vector of all parameter values followed by the input values.

The fixed-step RK4 map is one RK4 step repeated with ``mapaccum`` (a loop, not an unrolled
expression), with the sensitivity carried along as forward directional derivatives of the step.
CVODES and collocation use CasADi's integrators and their own sensitivity machinery.
"""

from __future__ import annotations

import functools
import hashlib
import math
import time
from pathlib import Path

import casadi as ca
import numpy as np

from ._numeric_call import NumericCall
from .errors import InputError

INTEGRATORS = ("rk4", "rk8", "cvodes", "collocation")
# The default step per integrator, as h·ω_max (ω_max: the largest |eigenvalue| of the
# linearization): RK4's 0.1 gives a local error ~1e-7 per step on an oscillation, the eighth-order
# step's 0.5 about 1e-10 -- five times fewer steps, three times the work per step.
DEFAULT_H_OMEGA = {"rk4": 0.1, "rk8": 0.5, "collocation": 0.1}
# Largest h·ω on the imaginary axis before the step goes unstable (|R(iω h)| > 1), with margin:
# RK4 2.83, the eighth-order step about 6.
STABILITY_H_OMEGA = {"rk4": 2.5, "rk8": 5.5}
DENSE_STEP_JACOBIAN_MAX_STATES = 12
# Generated code depends on how this module builds it: part of the compiled-code cache key.
_SOURCE_DIGEST = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:16]


def _selection(n_q: int, index) -> ca.DM:
    selection = np.zeros((n_q, len(index)))
    for column, row in enumerate(index):
        selection[row, column] = 1.0
    return ca.DM(selection)


def _nan_on_failure(evaluate, shape):
    try:
        with _native_stderr_silenced():
            return evaluate()
    except RuntimeError:
        return np.full(shape, np.nan)


class _native_stderr_silenced:
    """Redirect file descriptor 2 to /dev/null for a CasADi call whose failure casbvp reports itself:
    on a blow-up CasADi dumps every input of every nested function to the C-level stderr."""

    def __enter__(self):
        import os
        import sys

        try:
            sys.stderr.flush()
            self._saved = os.dup(2)
        except (OSError, ValueError):
            self._saved = None
            return self
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)
        return self

    def __exit__(self, *exc):
        import os

        if self._saved is not None:
            os.dup2(self._saved, 2)
            os.close(self._saved)
        return False


def _renamed(function: ca.Function, name: str) -> ca.Function:
    # A stable, descriptive name: it becomes the C symbol when the function is compiled.
    inputs = function.mx_in()
    return ca.Function(name, inputs, function.call(inputs))


class FlowMap:
    """Common part of the flow maps (see the module docstring)."""

    name = "?"

    def __init__(self, model, t_nodes, sens_index=()):
        self.model = model
        self.t_nodes = np.asarray(t_nodes, dtype=float)
        self.n_segments = len(self.t_nodes) - 1
        self.H = float(self.t_nodes[1] - self.t_nodes[0])
        self.n = model.n_states
        self.sens_index = tuple(sens_index)
        self.n_sens = self.n + len(self.sens_index)
        self.n_q = len(model.param_names) + len(model.inputs)
        self.build_seconds = 0.0
        self.compile_report = None
        self.n_flow_evaluations = 0
        self.n_sensitivity_evaluations = 0
        self._q = ca.SX.sym("q", self.n_q)

    def _rhs(self, t, y, q):
        n_p = len(self.model.param_names)
        return self.model.rhs_function(t, y, q[:n_p], q[n_p:])

    # -- evaluation ---------------------------------------------------------------------------
    # Whether the mapped functions are evaluated on preallocated buffers (NumericCall) rather than
    # by CasADi's ordinary call; CasADi's own integrators keep the ordinary call, whose exceptions
    # carry why they gave up.
    _numeric_buffers = False

    def _evaluate(self, name: str, *args) -> list[np.ndarray]:
        function = getattr(self, name)
        if not self._numeric_buffers:
            values = function(*args)  # one output: a DM; several: a tuple
            return [np.array(value) for value in (values if isinstance(values, (list, tuple)) else [values])]
        calls = self.__dict__.setdefault("_numeric_calls", {})
        call = calls.get(name)
        if call is None or call.function is not function:  # first use, or replaced by jit
            call = calls[name] = NumericCall(function)
        return call(*args)

    def propagate(self, Y0: np.ndarray, q: np.ndarray) -> np.ndarray:
        self.n_flow_evaluations += 1
        return self._evaluate("_flow_map", Y0, self.t_nodes[None, :-1], q)[0]

    def propagate_one(self, y0: np.ndarray, segment: int, q: np.ndarray) -> np.ndarray:
        """End state of one segment (used to march an IVP node by node)."""
        return np.array(self._flow_segment(y0, self.t_nodes[segment], q)).reshape(-1)

    def sensitivities(self, Y0: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.n_sensitivity_evaluations += 1
        end, sens = self._evaluate("_sens_map", Y0, self.t_nodes[None, :-1], q)
        # Column i of `sens` is vec(S_i) in column-major order.
        S = sens.reshape(self.n, self.n_sens, self.n_segments, order="F")
        return end, S

    def samples(self, Y_nodes: np.ndarray, q: np.ndarray, per_segment: int) -> np.ndarray:
        """States along the trajectory from the nodes, at least ``per_segment`` per segment (n x k):
        dense output at evenly spaced times."""
        t = np.linspace(self.t_nodes[0], self.t_nodes[-1], per_segment * self.n_segments + 1)
        return self.dense(Y_nodes, q, t)

    def segment_of(self, t: np.ndarray) -> np.ndarray:
        index = np.searchsorted(self.t_nodes, t, side="right") - 1
        return np.clip(index, 0, self.n_segments - 1)

    @property
    def symbolic_flow_map(self) -> ca.Function:
        """The mapped flow as a CasADi graph (differentiable), even after ``jit``."""
        return getattr(self, "_symbolic_flow_map", self._flow_map)

    def jit(self, build_missing: bool = True, retry_failed: bool = True) -> None:
        raise RuntimeError(f"jit applies to the fixed-step rk4 integrator; {self.name} runs in CasADi's own code")

    def cheap_to_compile(self) -> bool:
        """Whether compiling this flow map takes about a second at most (what ``jit="auto"`` compiles)."""
        return False

    def describe(self) -> dict:
        return {"integrator": self.name, "segments": self.n_segments}


class RK4Flow(FlowMap):
    """Classical fixed-step RK4 with step ``h = H / steps_per_segment``.

    One step is a CasADi function of the state, the parameters and the step length; a segment
    repeats it ``steps_per_segment`` times (``mapaccum``).  The step functions depend on neither
    the step length nor the count, so they are built once per model and shared by every flow of
    it (the refined steps, the error estimate's finer and coarser flows), and with ``jit`` one
    compiled library of them serves every step and segment count, which are loop bounds given at
    run time (`casbvp._jit.compile_stepper`).  The mapped graphs are built on first use: a solve
    whose compiled library is already in the cache never builds the symbolic sensitivity graph.
    """

    name = "rk4"
    _numeric_buffers = True

    def __init__(self, model, t_nodes, steps_per_segment: int, sens_index=()):
        super().__init__(model, t_nodes, sens_index)
        started = time.perf_counter()
        self.steps_per_segment = int(steps_per_segment)
        self.h = self.H / self.steps_per_segment
        shared = model.__dict__.setdefault("_step_graphs", {})
        key = (self.name, self.sens_index)
        if key not in shared:
            shared[key] = self._step_graphs()
        self._graphs = shared[key]
        self._y, self._t, self._hs, self._q = (self._graphs[name] for name in ("y", "t", "h", "q"))
        self._y_next = self._graphs["y_next"]
        self._step_h = self._graphs["step_h"]
        self._stepper = None  # the compiled steps, after jit()
        self.build_seconds = time.perf_counter() - started

    def _step_graphs(self) -> dict:
        y, t, h, q = ca.SX.sym("y", self.n), ca.SX.sym("t"), ca.SX.sym("h"), self._q
        y_next = self._step(y, t, q, h)
        return {"y": y, "t": t, "h": h, "q": q, "y_next": y_next,
                "step_h": ca.Function("rk4_step_h", [y, t, h, q], [y_next]),
                "step": ca.Function("rk4_step", [ca.vertcat(y, t), q, h], [ca.vertcat(y_next, t + h)])}

    def _timed(self, build):
        started = time.perf_counter()
        value = build()
        self.build_seconds += time.perf_counter() - started
        return value

    @property
    def _sens_step(self) -> ca.Function:
        """One step of the state and its sensitivities: ((y, t, vec(S)), q, h) -> the same after it."""
        graphs = self._graphs
        if "sens_step" not in graphs:
            graphs["sens_step"] = self._timed(self._build_sens_step)
        return graphs["sens_step"]

    def _build_sens_step(self) -> ca.Function:
        n, y, t, h, q = self.n, self._y, self._t, self._hs, self._q
        if n > DENSE_STEP_JACOBIAN_MAX_STATES:
            return self._large_sens_step()
        # Small systems: the step's Jacobian times S, inlined as one expression, is about 20%
        # cheaper than n directional derivatives.
        S = ca.SX.sym("S", n, self.n_sens)
        S_next = ca.mtimes(ca.jacobian(self._y_next, y), S)
        if self.sens_index:
            S_next[:, n:] += ca.jtimes(self._y_next, q, _selection(self.n_q, self.sens_index))
        return ca.Function("rk4_sens_step", [ca.vertcat(y, t, ca.vec(S)), q, h],
                           [ca.vertcat(self._y_next, t + h, ca.vec(S_next))])

    @functools.cached_property
    def _trajectory(self) -> ca.Function:
        """((y0, t0), q, h) -> the states and times after each of the segment's steps."""
        return self._timed(lambda: self._graphs["step"].mapaccum("rk4_steps", self.steps_per_segment))

    @functools.cached_property
    def _flow_segment(self) -> ca.Function:
        def build():
            y0, t0, qm = ca.MX.sym("y0", self.n), ca.MX.sym("t0"), ca.MX.sym("q", self.n_q)
            end = self._trajectory(ca.vertcat(y0, t0), qm, self.h)[: self.n, -1]
            return ca.Function("rk4_flow_segment", [y0, t0, qm], [end])
        return self._timed(build)

    @functools.cached_property
    def _flow_map(self) -> ca.Function:
        return self._timed(lambda: _renamed(self._flow_segment.map(self.n_segments), f"rk4_flow_{self.n_segments}"))

    @functools.cached_property
    def _sens_map(self) -> ca.Function:
        return self._timed(lambda: _renamed(self._sens_segment.map(self.n_segments), f"rk4_sens_{self.n_segments}"))

    @functools.cached_property
    def _sens_segment(self) -> ca.Function:
        def build():
            n = self.n
            sens_steps = self._sens_step.mapaccum("rk4_sens_steps", self.steps_per_segment)
            y0, t0, qm = ca.MX.sym("y0", n), ca.MX.sym("t0"), ca.MX.sym("q", self.n_q)
            start = ca.vertcat(y0, t0, ca.vec(ca.horzcat(ca.DM.eye(n), ca.DM.zeros(n, len(self.sens_index)))))
            last = sens_steps(start, qm, self.h)[:, -1]
            return ca.Function("rk4_sens_segment", [y0, t0, qm], [last[:n], last[n + 1:]])
        return self._timed(build)

    def _large_sens_step(self) -> ca.Function:
        """Sensitivity step for large chains: the step's sparse (banded) Jacobian as its own small
        function, multiplied into S by CasADi's sparse product at run time.  Inlining that product
        symbolically (or n directional derivatives) for N = 50 masses generated code that took
        about 6 minutes to compile; this form compiles in seconds and runs about 5x faster."""
        n, y, t, h, q = self.n, self._y, self._t, self._hs, self._q
        outputs = [self._y_next, ca.jacobian(self._y_next, y)]
        if self.sens_index:
            outputs.append(ca.jtimes(self._y_next, q, _selection(self.n_q, self.sens_index)))
        parts = ca.Function("rk4_step_parts", [y, t, q, h], outputs)
        state = ca.MX.sym("state", n + 1 + n * self.n_sens)
        qm, hm = ca.MX.sym("q", self.n_q), ca.MX.sym("h")
        ym, tm = state[:n], state[n]
        S = ca.reshape(state[n + 1:], n, self.n_sens)
        values = parts(ym, tm, qm, hm)
        S_next = ca.mtimes(values[1], S)
        if self.sens_index:
            S_next = ca.horzcat(S_next[:, :n], S_next[:, n:] + values[2])
        return ca.Function("rk4_sens_step", [state, qm, hm], [ca.vertcat(values[0], tm + hm, ca.vec(S_next))])

    def _step_identity(self) -> str:
        """Everything the compiled steps depend on: the step's expressions, the sensitivities it
        carries, this file.  serialize() is exact: printing the expression rounds its constants to
        ~6 digits, and two models differing in the 7th digit would share one compiled library."""
        graphs = self._graphs
        if "identity" not in graphs:
            graphs["identity"] = "|".join([self.name, graphs["step"].serialize(), str(self.sens_index), str(self.n_q),
                                           _SOURCE_DIGEST])
        return graphs["identity"]

    def _code_identity(self) -> str:
        """Everything code that unrolls this flow's segments depends on (the steps, their length and
        count, the segments): the key of the NLP residual compiled for IPOPT."""
        return "|".join([self._step_identity(), repr(self.h), str(self.steps_per_segment), str(self.n_segments)])

    def jit(self, build_missing: bool = True, retry_failed: bool = True) -> None:
        """Evaluate the flow and its sensitivities with compiled steps (one library per model, for
        every step and segment count), bit for bit the numbers of CasADi's virtual machine.  With
        ``build_missing`` False only a library already in the cache is used (``NotCached`` otherwise);
        with ``retry_failed`` False a build that failed recently is not tried again (``FailedBefore``)."""
        from ._jit import compile_stepper

        # Serial loops: generated OpenMP maps from this CasADi build crashed when called (the work
        # memory it reports is sized for one thread).
        self._stepper, self.compile_report = compile_stepper(
            lambda: {"flow": self._graphs["step"], "sens": self._sens_step}, ("flow", "sens"), f"casbvp_{self.name}",
            self._step_identity(), build_missing, retry_failed)
        self._jitted = True

    # The dense sensitivity step of a 2-DOF chain compiles in 0.4 s (RK4) to 1 s (rk8)
    # (docs/benchmarks.md), and its code grows like the square of the states: a two-piece
    # multipoint stack of that chain (8 states) took 16 s on a busy machine.
    CHEAP_TO_COMPILE_STATES = 6

    def cheap_to_compile(self) -> bool:
        return self.n <= self.CHEAP_TO_COMPILE_STATES

    def _compiled(self, kind: str, Y0: np.ndarray, t0: np.ndarray, q: np.ndarray, steps: int | None = None,
                  record: bool = False, h=None) -> np.ndarray:
        """The compiled steps (of length ``h``: the flow's, or one per start) from the states Y0
        (n x M) at the times t0: the last state of each start (M x width), or with ``record`` every
        one (M·steps x width)."""
        n = self.n
        Y0 = np.asarray(Y0, dtype=float).reshape(n, -1)
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.size != self.n_q:
            raise ValueError(f"q must have {self.n_q} entries, got {q.size}")
        starts = np.empty((Y0.shape[1], self._stepper.width[kind]))
        starts[:, :n] = Y0.T
        starts[:, n] = t0
        if kind == "sens":
            starts[:, n + 1:] = np.vstack([np.eye(n), np.zeros((len(self.sens_index), n))]).reshape(-1)
        return self._stepper.run(kind, starts, q, self.h if h is None else h,
                                 self.steps_per_segment if steps is None else steps, record)

    def propagate(self, Y0: np.ndarray, q: np.ndarray) -> np.ndarray:
        if self._stepper is None:
            return super().propagate(Y0, q)
        self.n_flow_evaluations += 1
        return self._compiled("flow", Y0, self.t_nodes[:-1], q)[:, : self.n].T

    def propagate_one(self, y0: np.ndarray, segment: int, q: np.ndarray) -> np.ndarray:
        if self._stepper is None:
            return super().propagate_one(y0, segment, q)
        return self._compiled("flow", y0, self.t_nodes[segment: segment + 1], q)[0, : self.n]

    def sensitivities(self, Y0: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._stepper is None:
            return super().sensitivities(Y0, q)
        self.n_sensitivity_evaluations += 1
        out = self._compiled("sens", Y0, self.t_nodes[:-1], q)
        n, M = self.n, out.shape[0]
        # Row i holds vec(S_i), column-major: S[r, c, i] = out[i, n + 1 + c·n + r].
        return out[:, :n].T, out[:, n + 1:].reshape(M, self.n_sens, n).transpose(2, 1, 0)

    def symbolic_sens_map(self, *args):
        """The mapped sensitivity sweep as a CasADi graph (for code generation)."""
        return self._sens_map(*args)

    def _step(self, y, t, q, h):
        """One classical RK4 step."""
        k1 = self._rhs(t, y, q)
        k2 = self._rhs(t + h / 2, y + h / 2 * k1, q)
        k3 = self._rhs(t + h / 2, y + h / 2 * k2, q)
        k4 = self._rhs(t + h, y + h * k3, q)
        return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def _grids(self, Y_nodes: np.ndarray, segments: np.ndarray, q: np.ndarray, steps: int) -> np.ndarray:
        """The states after each of the first ``steps`` steps of the given segments, n x steps x len(segments)."""
        if segments.size == 1:
            # One segment at a time is what a search along the trajectory asks for (the maximum of a
            # state, by Brent's method): each of its steps is taken once, not at every evaluation.
            key = (int(segments[0]), Y_nodes[:, segments[0]].tobytes(), np.asarray(q, dtype=float).tobytes())
            last = self.__dict__.get("_last_segment")
            if last is None or last[0] != key:
                last = (key, self._grids_of(Y_nodes, segments, q, self.steps_per_segment))
                self.__dict__["_last_segment"] = last
            return last[1][:, :steps]
        return self._grids_of(Y_nodes, segments, q, steps)

    def _grids_of(self, Y_nodes: np.ndarray, segments: np.ndarray, q: np.ndarray, steps: int) -> np.ndarray:
        n = self.n
        if self._stepper is not None:  # a call for as many segments as about 16 MB of states hold
            chunk = max(1, 2_000_000 // (steps * (n + 1)))
            parts = []
            for first in range(0, segments.size, chunk):
                part = segments[first: first + chunk]
                out = self._compiled("flow", Y_nodes[:, part], self.t_nodes[part], q, steps=steps, record=True)
                parts.append(out[:, :n].reshape(part.size, steps, n).transpose(2, 1, 0))
            return np.concatenate(parts, axis=2)
        # One call for all the segments (the CasADi call costs as much as a short segment's steps).
        starts = np.vstack([Y_nodes[:, segments], self.t_nodes[segments][None, :]])
        states = self._mapped("_trajectory", segments.size)(starts, q, self.h)[0][:n]
        return states.reshape(n, segments.size, self.steps_per_segment)[:, :, :steps].transpose(0, 2, 1)

    def samples(self, Y_nodes: np.ndarray, q: np.ndarray, per_segment: int) -> np.ndarray:
        # Every step's end, where the steps are at least as many: one sweep, and no partial steps.
        if self.steps_per_segment < per_segment:
            return super().samples(Y_nodes, q, per_segment)
        grids = self._grids_of(Y_nodes, np.arange(self.n_segments), q, self.steps_per_segment)
        return np.concatenate([Y_nodes[:, :1], grids.transpose(0, 2, 1).reshape(self.n, -1)], axis=1)

    # Mapped functions kept per flow, by how many columns they take (a flow's dense output is asked
    # for a few counts: all its segments, one time, a sampling grid).
    MAPPED_KEPT = 8

    def _mapped(self, name: str, count: int) -> NumericCall:
        """``name``'s function mapped over ``count`` columns, built once per count, evaluated on
        buffers (see _evaluate)."""
        kept = self.__dict__.setdefault("_mapped_functions", {})
        key = (name, count)
        call = kept.get(key)
        if call is None:
            function = getattr(self, name)
            call = NumericCall(function.map(count) if count > 1 else function)
            if len(kept) >= self.MAPPED_KEPT:
                kept.pop(next(iter(kept)))
            kept[key] = call
        return call

    def _partial_steps(self, Y0: np.ndarray, t0: np.ndarray, h: np.ndarray, q: np.ndarray) -> np.ndarray:
        """One step of its own length from each column of Y0 at the times t0."""
        if self._stepper is not None:
            return self._compiled("flow", Y0, t0, q, steps=1, h=h)[:, : self.n].T
        return self._mapped("_step_h", h.size)(Y0, t0[None, :], h[None, :], q)[0]

    def dense(self, Y_nodes: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        segments = self.segment_of(t)
        t_i = self.t_nodes[segments]
        k = np.clip(np.floor((t - t_i) / self.h + 1e-9).astype(int), 0, self.steps_per_segment)
        remainder = t - (t_i + k * self.h)
        remainder[np.abs(remainder) < 1e-12 * max(1.0, self.h)] = 0.0
        out = Y_nodes[:, segments].astype(float)
        # Whole steps from the node that precedes each time, as many as the latest time of a segment
        # needs (none for times at a node: a guess read from a solution on the same nodes).
        later = k > 0
        if np.any(later):
            touched, where = np.unique(segments[later], return_inverse=True)
            grids = self._grids(Y_nodes, touched, q, int(k[later].max()))
            out[:, later] = grids[:, k[later] - 1, where]
        # Then one partial step for the times between the steps' ends, all at once.
        need = remainder != 0.0
        if np.any(need):
            out[:, need] = self._partial_steps(out[:, need], t_i[need] + k[need] * self.h, remainder[need], q)
        return out

    def describe(self) -> dict:
        return {"integrator": self.name, "segments": self.n_segments, "step": self.h,
                "steps_per_segment": self.steps_per_segment}


# DOP853's propagating formula (its stages 0-11 and weights b) as scipy ships it in
# scipy/integrate/_ivp/dop853_coefficients.py (from Hairer's DOP853), the decimal literals copied so
# the doubles are the same (a test checks them against scipy's): importing scipy.integrate for them
# costs more than an eighth-order solve.  _DOP853_A[i] = {j: a_ij} for the nonzero a_ij.
_DOP853_C = (0.0, 0.526001519587677318785587544488e-01, 0.789002279381515978178381316732e-01,
             0.118350341907227396726757197510, 0.281649658092772603273242802490, 0.333333333333333333333333333333,
             0.25, 0.307692307692307692307692307692, 0.651282051282051282051282051282, 0.6,
             0.857142857142857142857142857142, 1.0)
_DOP853_A = {
    1: {0: 5.26001519587677318785587544488e-2},
    2: {0: 1.97250569845378994544595329183e-2, 1: 5.91751709536136983633785987549e-2},
    3: {0: 2.95875854768068491816892993775e-2, 2: 8.87627564304205475450678981324e-2},
    4: {0: 2.41365134159266685502369798665e-1, 2: -8.84549479328286085344864962717e-1, 3:
        9.24834003261792003115737966543e-1},
    5: {0: 3.7037037037037037037037037037e-2, 3: 1.70828608729473871279604482173e-1, 4:
        1.25467687566822425016691814123e-1},
    6: {0: 3.7109375e-2, 3: 1.70252211019544039314978060272e-1, 4: 6.02165389804559606850219397283e-2, 5:
        -1.7578125e-2},
    7: {0: 3.70920001185047927108779319836e-2, 3: 1.70383925712239993810214054705e-1, 4:
        1.07262030446373284651809199168e-1, 5: -1.53194377486244017527936158236e-2, 6:
        8.27378916381402288758473766002e-3},
    8: {0: 6.24110958716075717114429577812e-1, 3: -3.36089262944694129406857109825, 4:
        -8.68219346841726006818189891453e-1, 5: 2.75920996994467083049415600797e1, 6:
        2.01540675504778934086186788979e1, 7: -4.34898841810699588477366255144e1},
    9: {0: 4.77662536438264365890433908527e-1, 3: -2.48811461997166764192642586468, 4:
        -5.90290826836842996371446475743e-1, 5: 2.12300514481811942347288949897e1, 6:
        1.52792336328824235832596922938e1, 7: -3.32882109689848629194453265587e1, 8:
        -2.03312017085086261358222928593e-2},
    10: {0: -9.3714243008598732571704021658e-1, 3: 5.18637242884406370830023853209, 4:
        1.09143734899672957818500254654, 5: -8.14978701074692612513997267357, 6: -1.85200656599969598641566180701e1,
        7: 2.27394870993505042818970056734e1, 8: 2.49360555267965238987089396762, 9: -3.0467644718982195003823669022},
    11: {0: 2.27331014751653820792359768449, 3: -1.05344954667372501984066689879e1, 4:
        -2.00087205822486249909675718444, 5: -1.79589318631187989172765950534e1, 6: 2.79488845294199600508499808837e1,
        7: -2.85899827713502369474065508674, 8: -8.87285693353062954433549289258, 9:
        1.23605671757943030647266201528e1, 10: 6.43392746015763530355970484046e-1},
}
_DOP853_B = {0: 5.42937341165687622380535766363e-2, 5: 4.45031289275240888144113950566, 6:
             1.89151789931450038304281599044, 7: -5.8012039600105847814672114227, 8:
             3.1116436695781989440891606237e-1, 9: -1.52160949662516078556178806805e-1, 10:
             2.01365400804030348374776537501e-1, 11: 4.47106157277725905176885569043e-2}


class RK8Flow(RK4Flow):
    """Fixed-step explicit Runge-Kutta of order 8: the 12-stage propagating formula of Dormand and
    Prince's DOP853 (Hairer, Nørsett, Wanner, *Solving ODEs I*, 2nd ed.), with the coefficients
    scipy ships for its DOP853; no step-size control.  Everything else -- mapped segments,
    sensitivities by directional derivatives, jit, dense output -- is RK4Flow's."""

    name = "rk8"

    def _step(self, y, t, q, h):
        zero = ca.SX.zeros(self.n) if isinstance(y, ca.SX) else ca.MX.zeros(self.n)
        k = [self._rhs(t, y, q)]
        for i in range(1, len(_DOP853_C)):
            increment = sum((a * k[j] for j, a in _DOP853_A[i].items()), zero)
            k.append(self._rhs(t + _DOP853_C[i] * h, y + h * increment, q))
        return y + h * sum((b * k[i] for i, b in _DOP853_B.items()), zero)

    def _large_sens_step(self) -> ca.Function:
        """Sensitivity step for large chains, stage by stage: dK_i = J(Y_i)·dY_i with the model's own
        sparse (banded) Jacobian, called as a function at each stage.  The Jacobian of the whole
        12-stage step as one expression (RK4's way) has a band 12 times wider and, for N = 50
        masses, 15 MB of C that gcc needs minutes and gigabytes for."""
        n, y, t, q = self.n, self._y, self._t, self._q
        f = self._rhs(t, y, q)
        outputs = [f, ca.jacobian(f, y)]
        if self.sens_index:
            outputs.append(ca.jtimes(f, q, _selection(self.n_q, self.sens_index)))
        parts = ca.Function("rk8_stage_parts", [y, t, q], outputs)
        state = ca.MX.sym("state", n + 1 + n * self.n_sens)
        qm, h = ca.MX.sym("q", self.n_q), ca.MX.sym("h")
        ym, tm = state[:n], state[n]
        S = ca.reshape(state[n + 1:], n, self.n_sens)
        k, dk = [], []
        for i in range(len(_DOP853_C)):
            row = _DOP853_A.get(i, {})
            Yi = ym + h * sum((a * k[j] for j, a in row.items()), ca.MX.zeros(n))
            dYi = S + h * sum((a * dk[j] for j, a in row.items()), ca.MX.zeros(n, self.n_sens))
            values = parts(Yi, tm + _DOP853_C[i] * h, qm)
            dKi = ca.mtimes(values[1], dYi)
            if self.sens_index:
                dKi = ca.horzcat(dKi[:, :n], dKi[:, n:] + values[2])
            k.append(values[0])
            dk.append(dKi)
        y_next = ym + h * sum((b * k[i] for i, b in _DOP853_B.items()), ca.MX.zeros(n))
        S_next = S + h * sum((b * dk[i] for i, b in _DOP853_B.items()), ca.MX.zeros(n, self.n_sens))
        return ca.Function("rk4_sens_step", [state, qm, h], [ca.vertcat(y_next, tm + h, ca.vec(S_next))])


class _CasadiIntegratorFlow(FlowMap):
    """CVODES or collocation through ``casadi.integrator`` on each segment."""

    plugin = "?"

    def __init__(self, model, t_nodes, sens_index=(), options=None):
        super().__init__(model, t_nodes, sens_index)
        started = time.perf_counter()
        self.options = dict(options or {})
        n = self.n
        y = ca.SX.sym("y", n)
        tau = ca.SX.sym("tau")
        t0 = ca.SX.sym("t0")
        dt = ca.SX.sym("dt")
        q = self._q
        # Local time tau in [0, 1] so one integrator serves every segment and every partial span.
        dae = {"x": y, "p": ca.vertcat(q, t0, dt), "t": tau, "ode": dt * self._rhs(t0 + dt * tau, y, q)}
        self._integrator = ca.integrator(f"{self.plugin}_F", self.plugin, dae, 0.0, 1.0, self.options)
        y0 = ca.MX.sym("y0", n)
        t0m = ca.MX.sym("t0")
        qm = ca.MX.sym("q", self.n_q)
        end = self._integrator(x0=y0, p=ca.vertcat(qm, t0m, self.H))["xf"]
        columns = [ca.jacobian(end, y0)]
        if self.sens_index:
            columns.append(ca.jtimes(end, qm, _selection(self.n_q, self.sens_index)))
        S = ca.horzcat(*columns)
        M = self.n_segments
        flow = ca.Function(f"{self.plugin}_flow_segment", [y0, t0m, qm], [end])
        sens = ca.Function(f"{self.plugin}_sens_segment", [y0, t0m, qm], [end, ca.vec(S)])
        self._flow_segment = flow
        self._flow_map = flow.map(M)
        self._sens_map = sens.map(M)
        dtm = ca.MX.sym("dt")
        partial = self._integrator(x0=y0, p=ca.vertcat(qm, t0m, dtm))["xf"]
        self._partial = ca.Function(f"{self.plugin}_partial", [y0, t0m, dtm, qm], [partial])
        self.build_seconds = time.perf_counter() - started

    # CVODES and the collocation rootfinder raise when they give up (too many steps, a failed
    # Newton solve); for the shooting methods that is a non-finite flow, like an RK4 blow-up.
    def propagate(self, Y0, q):
        return _nan_on_failure(lambda: super(_CasadiIntegratorFlow, self).propagate(Y0, q), (self.n, self.n_segments))

    def propagate_one(self, y0, segment, q):
        return _nan_on_failure(lambda: super(_CasadiIntegratorFlow, self).propagate_one(y0, segment, q), (self.n,))

    def sensitivities(self, Y0, q):
        try:
            with _native_stderr_silenced():
                return super().sensitivities(Y0, q)
        except RuntimeError:
            return np.full((self.n, self.n_segments), np.nan), np.full((self.n, self.n_sens, self.n_segments), np.nan)

    # Points per chain: each chain starts at its segment's node, so a point's error is one
    # integration from the node plus at most this many restarts, not one per point of a segment.
    CHAIN = 16

    def dense(self, Y_nodes: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
        """States at t in chains of up to CHAIN points, each from its segment's node through its
        points in time order: a segment is integrated about once per chain, not once per point
        from the node (a sample of 20 001 points over 200 segments was 100 times the solve)."""
        t = np.asarray(t, dtype=float)
        segments = self.segment_of(t)
        out = Y_nodes[:, segments].astype(float).copy()
        need = np.flatnonzero(t - self.t_nodes[segments] > 0)
        if not need.size:
            return out
        order = need[np.lexsort((t[need], segments[need]))]  # by segment, then in time
        seg = segments[order]
        # A new chain where the segment changes or every CHAIN points within one.
        position = np.arange(order.size) - np.searchsorted(seg, seg, side="left")
        begins = np.flatnonzero((position % self.CHAIN) == 0)
        lengths = np.diff(np.append(begins, order.size))
        K = int(lengths.max())
        chain_segment = seg[begins]
        times = np.empty((begins.size, K))
        for row, (begin, count) in enumerate(zip(begins, lengths)):
            times[row, :count] = t[order[begin:begin + count]]
            times[row, count:] = times[row, count - 1]  # padding: zero spans
        starts = np.empty_like(times)
        starts[:, 0] = self.t_nodes[chain_segment]
        starts[:, 1:] = times[:, :-1]
        chain = self._chain(K).map(begins.size)
        values = _nan_on_failure(lambda: np.array(chain(Y_nodes[:, chain_segment], starts.reshape(1, -1),
                                                        (times - starts).reshape(1, -1), q)),
                                 (self.n, begins.size * K)).reshape(self.n, begins.size, K)
        for row, (begin, count) in enumerate(zip(begins, lengths)):
            out[:, order[begin:begin + count]] = values[:, row, :count]
        return out

    def through(self, y0, t0: float, times, q) -> np.ndarray:
        """The states at ``times`` (increasing, after t0) of one integration from y0 at t0 that
        passes through them all, shape (n, len(times)): the integrator is not restarted at each
        time, as dense output from the nodes restarts it (a sample every eighth of a period over
        100 s of a 10 rad/s chain: 1280 restarts, seconds, against one run)."""
        times = [float(value) for value in times]
        if not times:
            return np.zeros((self.n, 0))
        y, t = ca.SX.sym("y", self.n), ca.SX.sym("t")
        dae = {"x": y, "p": self._q, "t": t, "ode": self._rhs(t, y, self._q)}
        run = ca.integrator(f"{self.plugin}_through", self.plugin, dae, float(t0), times, self.options)
        return _nan_on_failure(lambda: np.array(run(x0=np.asarray(y0, dtype=float), p=q)["xf"]).reshape(self.n, -1),
                               (self.n, len(times)))

    def _chain(self, K: int) -> ca.Function:
        """(y at the node, K start times, K spans, q) -> the K states, each from the one before."""
        cache = self.__dict__.setdefault("_chains", {})
        if K not in cache:
            cache[K] = self._partial.mapaccum(f"{self.plugin}_chain_{K}", K)
        return cache[K]


class CvodesFlow(_CasadiIntegratorFlow):
    """SUNDIALS CVODES (BDF/Adams, variable step) with tolerances ``rtol`` and ``atol``."""

    name = plugin = "cvodes"

    def __init__(self, model, t_nodes, rtol: float, atol: float, sens_index=()):
        self.rtol, self.atol = float(rtol), float(atol)
        options = {"reltol": self.rtol, "abstol": self.atol, "max_num_steps": 1_000_000,
                   # Steps are in the segment's local time tau in [0, 1].  Approaching a blow-up
                   # inside a segment (a Newton trial point of a softening chain), the steps shrink
                   # until t + h == t and CVODES then ran all of max_num_steps without progress:
                   # 12-20 s per such segment, 129 s for one 292-segment solve.  With a floor of
                   # 1e-14 it fails within milliseconds; the shortest step seen on the bundled
                   # problems' solutions, the first at rtol = 1e-14, is 7e-11.
                   "min_step_size": 1e-14,
                   "fsens_err_con": True, "scale_abstol": False, "show_eval_warnings": False,
                   # A blow-up is reported as a non-finite flow; SUNDIALS' per-step warnings on the
                   # way there only flood stderr.
                   "disable_internal_warnings": True,
                   # Adams (orders up to 12) suits the oscillatory, non-stiff chains far better than
                   # the BDF default: node errors at rtol = 1e-12 drop about tenfold.
                   "linear_multistep_method": "adams"}
        super().__init__(model, t_nodes, sens_index, options)

    def describe(self) -> dict:
        return {"integrator": "cvodes", "segments": self.n_segments, "rtol": self.rtol, "atol": self.atol}


class CollocationFlow(_CasadiIntegratorFlow):
    """Gauss-Legendre collocation (implicit, fixed step) with ``elements`` finite elements per segment."""

    name = plugin = "collocation"

    def __init__(self, model, t_nodes, elements: int, degree: int = 3, sens_index=()):
        self.elements, self.degree = int(elements), int(degree)
        options = {"number_of_finite_elements": self.elements, "interpolation_order": self.degree,
                   "collocation_scheme": "legendre", "show_eval_warnings": False}
        super().__init__(model, t_nodes, sens_index, options)

    def describe(self) -> dict:
        return {"integrator": "collocation", "segments": self.n_segments, "step": self.H / self.elements,
                "elements_per_segment": self.elements, "degree": self.degree}


def refined(flow: FlowMap, sens_index=()) -> FlowMap:
    """The same kind of flow map on the same segments, about 16x more accurate: half the RK4 step,
    twice the collocation elements, or CVODES tolerances divided by 100 (down to 1e-14).  Used to
    estimate the discretization error of a solution."""
    if isinstance(flow, RK4Flow):  # RK4 or RK8: half the step, 16 (256) times more accurate
        return type(flow)(flow.model, flow.t_nodes, 2 * flow.steps_per_segment, sens_index)
    if isinstance(flow, CollocationFlow):
        return CollocationFlow(flow.model, flow.t_nodes, 2 * flow.elements, flow.degree, sens_index)
    return CvodesFlow(flow.model, flow.t_nodes, max(flow.rtol / 100, 1e-14), max(flow.atol / 100, 1e-14), sens_index)


def choose_step(omega_max: float, H: float, step: float | None, h_omega: float = 0.1) -> tuple[int, float, str | None]:
    """Steps per segment and the step used; a note when the requested step had to change.

    With no ``step``, h is picked so that h·ω_max ≤ ``h_omega`` (ω_max: largest |eigenvalue| of the
    linearization; see DEFAULT_H_OMEGA).  A segment that is not a whole number of steps uses the
    nearest step that divides it.
    """
    if step is None:
        wanted = h_omega / omega_max if omega_max > 0 else H / 100
        wanted = min(wanted, H)
        count = max(1, math.ceil(H / wanted - 1e-9))
        return count, H / count, None
    if isinstance(step, bool) or not isinstance(step, (int, float, np.integer, np.floating)) or not step > 0 \
            or not math.isfinite(step):
        raise InputError(f"`step` must be a positive number of seconds, got {step!r}")
    count = max(1, round(H / step))
    used = H / count
    note = None
    if abs(used - step) > 1e-12 * max(1.0, step):
        note = f"step {step:g} s does not divide the segment length {H:g} s; used {used:.6g} s ({count} steps per segment)"
    return count, used, note


MAX_TOTAL_STEPS = 10_000_000


@functools.cache
def _error_series(integrator: str) -> tuple[tuple[int, float], ...]:
    """(k, d_k) with exp(z) - R(z) = sum over k > p of d_k z^k, R the stability polynomial of the
    fixed-step method of order p: d_k = 1/k! - b^T A^(k-1) 1 (no cancellation of the leading terms
    that agree, as in evaluating exp(z) - R(z) directly)."""
    if integrator == "rk4":
        A = {1: {0: 0.5}, 2: {1: 0.5}, 3: {2: 1.0}}
        b, stages, order = {0: 1 / 6, 1: 1 / 3, 2: 1 / 3, 3: 1 / 6}, 4, 4
    elif integrator == "rk8":
        A, b, stages, order = _DOP853_A, _DOP853_B, len(_DOP853_C), 8
    else:
        raise ValueError(f"no stability function for {integrator!r}")
    power = [1.0] * stages  # A^(k-1) 1, stage by stage
    series = []
    for k in range(1, 31):
        if k > 1:
            power = [sum(a * power[j] for j, a in A.get(i, {}).items()) for i in range(stages)]
        if k > order:
            series.append((k, 1.0 / math.factorial(k) - sum(weight * power[i] for i, weight in b.items())))
    return tuple(series)


def rk_step_error(integrator: str, z: complex) -> float:
    """|exp(z) - R(z)| at z = hλ: the error one step of the fixed-step method (R its stability
    function) makes on y' = λy from y = 1 -- on a harmonic oscillation of unit amplitude for λ = iω."""
    return abs(sum(d * z**k for k, d in _error_series(integrator)))


def step_count(integrator: str, t_nodes, *, step=None, rtol=None, atol=None, omega_max: float = 1.0,
               h_omega: float | None = None) -> tuple[int, float, str | None]:
    """(steps or elements per segment, the step, a note about the step or None) of a fixed-step
    flow map; see make_flow."""
    H = float(t_nodes[1] - t_nodes[0])
    count, used, note = choose_step(omega_max, H, step, h_omega or DEFAULT_H_OMEGA[integrator])
    total = count * (len(t_nodes) - 1)
    if total > MAX_TOTAL_STEPS:
        raise InputError(f"`step` {used:.3g} s over {t_nodes[-1] - t_nodes[0]:g} s means {total:.2e} steps in all; "
                         f"at most {MAX_TOTAL_STEPS:.0e} are allowed (give a larger step)")
    limit = STABILITY_H_OMEGA.get(integrator)
    if limit is not None and omega_max * used > limit:
        stability = (f"h·ω_max = {omega_max * used:.2g} is beyond {integrator}'s stability limit (about "
                     f"{limit + 0.3:.2g}): use a smaller step")
        note = f"{note}; {stability}" if note else stability
    if rtol is not None or atol is not None:
        ignored = f"rtol/atol apply to cvodes only; ignored by {integrator}"
        note = f"{note}; {ignored}" if note else ignored
    return count, used, note


def make_flow(model, t_nodes, integrator: str = "rk4", *, step=None, rtol=None, atol=None, sens_index=(),
              omega_max: float = 1.0, degree: int = 3, h_omega: float | None = None):
    """Build the flow map named ``integrator``; returns (flow, note about the step or None).
    Without ``step``, the step is h·ω_max = ``h_omega`` (default: DEFAULT_H_OMEGA's)."""
    if integrator not in INTEGRATORS:
        raise InputError(f"unknown integrator {integrator!r}; expected one of: {', '.join(INTEGRATORS)}")
    if integrator == "cvodes":
        rtol = 1e-10 if rtol is None else float(rtol)
        atol = 1e-10 if atol is None else float(atol)
        for name, value in (("rtol", rtol), ("atol", atol)):
            if not (value > 0 and math.isfinite(value)):
                raise InputError(f"`{name}` must be a positive number, got {value}")
        return CvodesFlow(model, t_nodes, rtol, atol, sens_index), None
    count, _, note = step_count(integrator, t_nodes, step=step, rtol=rtol, atol=atol, omega_max=omega_max,
                                h_omega=h_omega)
    if integrator in ("rk4", "rk8"):
        return {"rk4": RK4Flow, "rk8": RK8Flow}[integrator](model, t_nodes, count, sens_index), note
    return CollocationFlow(model, t_nodes, count, degree, sens_index), note
