"""Solution: node states, dense evaluation, recomputed residuals, statistics, export and plots."""

from __future__ import annotations

import contextlib
import json
import math
import tempfile
import time
from enum import Enum
from pathlib import Path

import numpy as np

from ._atomic import put_in_place


class Status(Enum):
    """Outcome of a solve; ``advice`` says what to try next."""

    SOLVED = "solved"
    MAX_ITERATIONS = "max_iterations"
    NOT_CONVERGED = "not_converged"
    SINGULAR_JACOBIAN = "singular_jacobian"
    NON_FINITE = "non_finite"
    BACKEND_FAILED = "backend_failed"
    RESIDUAL_ABOVE_TOL = "residual_above_tol"
    ACCURACY_NOT_REACHED = "accuracy_not_reached"
    SIMULATED = "simulated"
    INFEASIBLE = "infeasible"
    RESIMULATION_MISMATCH = "resimulation_mismatch"
    TIME_LIMIT = "time_limit"

    @property
    def advice(self) -> str:
        return _ADVICE[self]


_ADVICE = {
    Status.SOLVED: "every scaled continuity defect and condition row is within tol, and the estimated error, "
                   "checked against the method's order, is within the accuracy",
    Status.ACCURACY_NOT_REACHED: "the discrete equations hold, but their solution is not shown to be within the "
                                 "accuracy of the ODE's (what limits it is said next)",
    Status.SIMULATED: "initial value problem integrated; the trajectory is finite",
    Status.MAX_ITERATIONS: "the iteration limit was reached first: raise max_iter, use more segments, "
                           "or start from a better guess (guess='simulate' or a previous Solution)",
    Status.NOT_CONVERGED: "Newton could not reduce the residual from this guess: use more segments, "
                          "guess='simulate', or continuation from an easier problem",
    Status.SINGULAR_JACOBIAN: "the shooting Jacobian is singular: check that the conditions determine the "
                              "solution (rows of [A B]), or start from another guess",
    Status.NON_FINITE: "NaN or Inf appeared: the flow blows up over a segment; use more segments, a smaller "
                       "step, or a guess closer to the solution",
    Status.BACKEND_FAILED: "the backend stopped without a solution; try method='newton', more segments or "
                           "a better guess",
    Status.INFEASIBLE: "IPOPT converged to a point of local infeasibility: no input history within the bounds "
                       "was found that meets the conditions on this grid (this is not a proof that none "
                       "exists); widen the bounds, lengthen the horizon, or search the smallest working bound",
    Status.RESIMULATION_MISMATCH: "the optimizer's solution holds on its grid, but an independent re-simulation "
                                  "of the model under the computed input misses the conditions: use more "
                                  "intervals or substeps",
    Status.TIME_LIMIT: "the time limit was reached first: what is kept is the last iterate, not a solution; allow "
                       "more time (time_limit, --time-limit) or start from it (guess=)",
    Status.RESIDUAL_ABOVE_TOL: "the method stopped, but casbvp's recomputed residual exceeds tol: tighten the "
                               "backend's tolerance or use more segments",
}


# The statuses whose discrete equations hold (see Solution.discretely_solved), by value, as logs record them.
DISCRETELY_SOLVED = (Status.SOLVED.value, Status.ACCURACY_NOT_REACHED.value)


class Solution:
    """Result of :func:`casbvp.solve` or :func:`casbvp.simulate`.

    Attributes
    ----------
    success : bool
        True only when casbvp's recomputed residuals are finite and within ``tol`` and the
        estimated global error is trusted and within the accuracy asked (``Status.SOLVED``),
        or, for an IVP, when the trajectory stayed finite.
    status : Status
    message : str
    method : str
    t_nodes : ndarray, shape (M+1,)
    y_nodes : ndarray, shape (n_states, M+1)
    params : dict
        All parameter values, unknowns at their solved values.
    residuals : dict
        ``continuity`` (max scaled defect per segment), ``conditions`` (scaled, per row), ``max``.
    stats["log10_growth"] : float
        log10 of the largest singular value of the product of the segments' sensitivity matrices:
        how much the most amplified perturbation of y(a) grows over [a, b] (an instability and
        conditioning indicator; also in the JSON summary).
    conditioning : float
        Estimate of ||(W J D)^-1||_inf at the returned point: how much the largest scaled residual
        is amplified into the largest relative error of the node states.
    stats : dict
        Iterations, evaluations, build/compile/solve seconds, integrator settings, Newton log.
        ``stats["log"]`` has one entry per iteration (scaled residual, step, damping ``lam``);
        entries with ``"jacobian": "broyden"`` are quasi-Newton steps that reused an earlier
        Jacobian (systems with many states, once the iteration contracts fast), with their
        contraction ``theta``; ``jacobian_evaluations`` counts the sensitivity sweeps.
    """

    def __init__(self, *, model, flow, q, t_nodes, y_nodes, params, unknowns, status, message, method,
                 residuals, tol, stats, conditioning=math.nan, bvp=None, title=None, interpolant=None):
        self.model = model
        self.bvp = bvp
        self._flow = flow
        self._q = np.asarray(q, dtype=float)
        self.t_nodes = np.asarray(t_nodes, dtype=float)
        self.y_nodes = np.asarray(y_nodes, dtype=float)
        self.params = dict(params)
        self.unknowns = dict(unknowns)
        self.status = status
        self.method = method
        self.residuals = residuals
        self.tol = tol
        self.stats = stats
        self.conditioning = conditioning
        self.title = title or (bvp.title if bvp is not None else model.name)
        self.message = message
        # A method with a continuous solution of its own (scipy's collocation polynomial) is
        # evaluated by it; shooting methods re-integrate from their nodes.
        self._interpolant = interpolant

    # -- values -------------------------------------------------------------------------------
    @property
    def success(self) -> bool:
        """Read off the status, so a status a check changes later (an orbit's amplitude that misses
        the accuracy) is the verdict too: a stored flag once stayed True there."""
        return self.status in (Status.SOLVED, Status.SIMULATED)

    @property
    def discretely_solved(self) -> bool:
        """Whether the discrete shooting equations hold within ``tol`` (solved, or solved to an
        accuracy that is not reached): a starting point for refinement, not an answer."""
        return self.status.value in DISCRETELY_SOLVED

    @property
    def states(self) -> tuple[str, ...]:
        return self.model.states

    @property
    def y_a(self) -> np.ndarray:
        return self.y_nodes[:, 0].copy()

    @property
    def y_b(self) -> np.ndarray:
        return self.y_nodes[:, -1].copy()

    @property
    def a(self) -> float:
        return float(self.t_nodes[0])

    @property
    def b(self) -> float:
        return float(self.t_nodes[-1])

    @property
    def error_estimate(self) -> float | None:
        """Estimated discretization error of the nodes, relative to each state's largest value
        (None when not estimated: a failed solve, ``estimate_error=False``, or an IVP)."""
        return self.stats.get("error_estimate")

    @property
    def max_residual(self) -> float:
        return float(self.residuals["max"])

    def __call__(self, t) -> np.ndarray:
        """States at times ``t``, shape (n_states, len(t)): re-integrated from the preceding node with
        the solve's integrator (for ``method="scipy"``: scipy's own C1 interpolant)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        from .errors import InputError

        if t.ndim != 1:
            raise InputError(f"times must be a 1-D array, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise InputError("times must be finite")
        if t.size and (t.min() < self.a - 1e-12 * max(1.0, abs(self.a)) or t.max() > self.b + 1e-12 * max(1.0, abs(self.b))):
            raise InputError(f"times must lie in [{self.a:g}, {self.b:g}], got [{t.min():g}, {t.max():g}]")
        t = np.clip(t, self.a, self.b)
        if self._interpolant is not None:
            return np.asarray(self._interpolant(t), dtype=float).reshape(self.model.n_states, t.size)
        return self._flow.dense(self.y_nodes, self._q, t)

    def default_times(self) -> np.ndarray:
        """Times of the saved trajectory: every node, and points inside the segments -- the
        integrator's own steps (every one, or every k-th for at most about 20 001 points) where it
        has a fixed step and they are 2001 or more, else evenly spaced points (at least 2001 in all,
        20 a segment up to 20 001); beyond 2000 segments the nodes alone, already a sample finer
        than 2001 points."""
        return self._trajectory_times()[0]

    def _trajectory_times(self) -> tuple[np.ndarray, np.ndarray]:
        """(times, positions of the nodes among them)."""
        t_nodes = np.asarray(self.t_nodes, dtype=float)
        segments = len(t_nodes) - 1
        if segments < 1:
            return t_nodes.copy(), np.arange(t_nodes.size)
        if segments > 2000:
            per = 1
            offsets = np.zeros((segments, 1))
        else:
            steps, h = self._fixed_steps()
            if steps is not None and segments * steps >= 2000:
                # On the step grid the trajectory is read off each segment's one integration,
                # with no partial step: a third of the cost of points in between.
                stride = math.ceil(segments * steps / 20000)
                offsets = (np.arange(0, steps, stride) * h)[None, :]
            else:
                per = max(math.ceil(2000 / segments), min(20, 20000 // segments))
                offsets = np.diff(t_nodes)[:, None] * (np.arange(per) / per)[None, :]
            per = offsets.shape[1]
        t = (t_nodes[:-1, None] + offsets).ravel()
        return np.append(t, t_nodes[-1]), np.arange(0, segments * per + 1, per)

    def _fixed_steps(self):
        """(steps per segment, step) of a fixed-step integrator on this solution's nodes, else (None, None)."""
        flow = self._flow
        if self._interpolant is not None or flow is None:
            return None, None
        described = flow.describe()
        steps, h = described.get("steps_per_segment"), described.get("step")
        same_nodes = np.array_equal(np.asarray(getattr(flow, "t_nodes", ()), dtype=float), self.t_nodes)
        return (int(steps), float(h)) if steps and h and same_nodes else (None, None)

    def _trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, y) of the saved trajectory: at the nodes the node states themselves (the solution
        that was checked, at no cost), between them re-integrated from the preceding node.  Kept
        for the figures, which draw from it too, until the nodes are replaced."""
        cached = self.__dict__.get("_trajectory_cache")
        if cached is not None and cached[0] is self.t_nodes and cached[1] is self.y_nodes:
            return cached[2]
        t, at_nodes = self._trajectory_times()
        if (type(self).__call__ is not Solution.__call__ or self._interpolant is not None
                or self.y_nodes.shape[1] != at_nodes.size):
            # A trajectory that is not the re-integration from these nodes (a control
            # re-simulated from y(a), scipy's interpolant, an orbit by periodicity): its own
            # values everywhere.
            result = (t, self(t))
        else:
            y = np.empty((self.model.n_states, t.size))
            y[:, at_nodes] = self.y_nodes
            inside = np.ones(t.size, dtype=bool)
            inside[at_nodes] = False
            if inside.any():
                y[:, inside] = self(t[inside])
            result = (t, y)
        self.__dict__["_trajectory_cache"] = (self.t_nodes, self.y_nodes, result)
        return result

    def to_dataframe(self, t=None):
        """A DataFrame with a ``t`` column and one column per state name; by default at
        :meth:`default_times`, with the node states at the nodes."""
        import pandas as pd

        if t is None:
            t, values = self._trajectory()
        else:
            t = np.atleast_1d(np.asarray(t, dtype=float))
            values = self(t)
        frame = pd.DataFrame(values.T, columns=list(self.states))
        frame.insert(0, "t", t)
        return frame

    # -- reporting ------------------------------------------------------------------------------
    def summary(self) -> dict:
        """JSON-ready summary: outcome, end values keyed by state name, residual, conditioning, stats."""
        stats = {key: value for key, value in self.stats.items() if key != "log"}
        return {
            "title": self.title,
            "success": self.success,
            "status": self.status.value,
            "message": self.message,
            "method": self.method,
            "y_a": dict(zip(self.states, map(_json_float, self.y_a))),
            "y_b": dict(zip(self.states, map(_json_float, self.y_b))),
            **self._states_at_condition_times(),
            "unknowns": {k: _json_float(v) for k, v in self.unknowns.items()},
            "max_residual": _json_float(self.max_residual),
            "tol": self.tol,
            "conditioning": _json_float(self.conditioning),
            "error_estimate": None if self.error_estimate is None else _json_float(self.error_estimate),
            "error_trusted": self.stats.get("error_trusted"),
            "accuracy": self.stats.get("accuracy"),
            "log10_growth": None if self.stats.get("log10_growth") is None else _json_float(self.stats["log10_growth"]),
            "iterations": int(self.stats.get("iterations", 0)),
            "wall_time": float(self.stats.get("wall_time", 0.0)),
            "segments": len(self.t_nodes) - 1,
            "stats": _jsonable(stats),
        }

    def at_condition_times(self) -> np.ndarray:
        """States at the times of a multipoint problem's conditions, shape (n_states, len(times)):
        the node states there, which the conditions were checked on (each such time is a node)."""
        times = np.asarray(getattr(self.bvp, "times", (self.a, self.b)), dtype=float)
        index = np.clip(np.searchsorted(self.t_nodes, times), 0, self.t_nodes.size - 1)
        values = self.y_nodes[:, index].copy()
        off = self.t_nodes[index] != times
        if off.any():
            values[:, off] = self(times[off])
        return values

    def _states_at_condition_times(self) -> dict:
        """``y_at``: the states at every time of a multipoint problem's conditions (none else)."""
        times = getattr(self.bvp, "times", ())
        if len(times) <= 2:
            return {}
        values = self.at_condition_times()
        return {"y_at": [{"t": float(t), **dict(zip(self.states, map(_json_float, values[:, j])))}
                         for j, t in enumerate(times)]}

    def plot(self, path=None, *, t=None):
        """x-t curves, one panel per mass (or per state for a generic model)."""
        from .plotting import plot_xt

        return plot_xt(self, path, t=t)

    def phase_plot(self, path=None, *, t=None):
        """Phase planes (v against x), one panel per mass."""
        from .plotting import plot_phase

        return plot_phase(self, path, t=t)

    def save(self, directory) -> dict:
        """Write ``trajectory.csv``, ``summary.json``, ``xt.png`` and ``phase.png`` into ``directory``.

        Every file is written under a temporary name (in a hidden ``.casbvp-*`` folder) and renamed
        into place, so an interrupted save leaves either the previous file or the complete new one.
        ``summary.json``, which says whether the problem was solved, comes last: it is removed
        first when an earlier save left one, and written only once every other file is in place,
        so a killed save never leaves a verdict beside results it does not describe -- nor one in
        the hidden folder.  Hidden folders that killed saves left behind are removed by the next.
        """
        directory = Path(directory)
        paths = {}
        with work_folder(directory) as work:
            _write_csv(self.to_dataframe(), work / "trajectory.csv")
            self.plot(work / "xt.png")
            if self.model.pairs or self.model.n_states >= 2:
                self.phase_plot(work / "phase.png")
            self._save_extra(work)
            summary = json.dumps(self.summary(), indent=2) + "\n"
            with contextlib.suppress(FileNotFoundError):
                (directory / "summary.json").unlink()
            files = {directory / item.name: item for item in written(work)}
            put_in_place(files)
            paths.update({path.stem: str(path) for path in files})
            (work / "summary.json").write_text(summary)
            put_in_place({directory / "summary.json": work / "summary.json"})
            paths["summary"] = str(directory / "summary.json")
        # A figure an earlier save wrote but this one does not (a model without phase planes)
        # would otherwise sit beside results it does not belong to.
        for name in _SAVED_FILES:
            if Path(name).stem not in paths and (directory / name).exists():
                (directory / name).unlink()
        return paths

    def _save_extra(self, work: Path) -> None:
        """Figures of a subclass, written with the others (same atomic rename)."""

    def __repr__(self):
        return (f"Solution(success={self.success}, status={self.status.value}, method={self.method!r}, "
                f"segments={len(self.t_nodes) - 1}, max_residual={self.max_residual:.3e})")


_SAVED_FILES = ("trajectory.csv", "summary.json", "xt.png", "phase.png", "multipliers.png")

# The hidden folders saves write in, and the file each save holds locked in its own while it runs.
WORK_PREFIX = ".casbvp-"
_LOCK = ".in-use"
# When this process began (near enough: when casbvp was imported): a hidden folder last changed
# before then belongs to an earlier run.
_RUN_STARTED = time.time()
# A folder without a lock file (from an older casbvp, or a writer that holds none) is removed only
# once it is also this old: no save takes that long between two files.
_UNLOCKED_STALE_SECONDS = 600.0


@contextlib.contextmanager
def work_folder(directory: Path):
    """A hidden ``.casbvp-*`` folder in ``directory`` (created if need be) to write results in
    before they are renamed into place, held locked while in use and removed afterwards; the
    folders that killed runs left in ``directory`` are removed first (:func:`remove_stale_work`).
    Every writer of results into an output folder goes through it."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    remove_stale_work(directory)
    with tempfile.TemporaryDirectory(dir=directory, prefix=WORK_PREFIX) as work, _claimed(Path(work)):
        yield Path(work)


def written(work: Path) -> list[Path]:
    """The files written in a :func:`work_folder`, by name (its lock left out)."""
    return sorted(item for item in work.iterdir() if item.name != _LOCK)


@contextlib.contextmanager
def _claimed(work: Path):
    """Hold ``work``'s lock for the save: while a process lives and saves, its folder is in use."""
    import fcntl

    with open(work / _LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def remove_stale_work(directory: Path) -> list[Path]:
    """Remove the hidden ``.casbvp-*`` folders in ``directory`` that killed saves left: last changed
    before this run began and not in use (nobody holds their lock); the removed folders."""
    import fcntl
    import shutil

    removed = []
    for work in directory.glob(WORK_PREFIX + "*"):
        try:
            if not work.is_dir() or work.is_symlink() or work.stat().st_mtime >= _RUN_STARTED:
                continue
            lock_path = work / _LOCK
            if not lock_path.exists():
                if time.time() - work.stat().st_mtime < _UNLOCKED_STALE_SECONDS:
                    continue
                shutil.rmtree(work)
            else:
                with open(lock_path) as lock:
                    try:
                        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        continue  # a live save holds it
                    shutil.rmtree(work)
        except OSError:  # removed meanwhile by another run, or not ours to remove: leave it
            continue
        removed.append(work)
    return removed


def _write_csv(frame, path: Path) -> None:
    """``frame`` as CSV by pyarrow's writer: eight times faster than pandas' for 200 001 rows of
    floats, and like it the shortest text that reads back to the same double."""
    import pyarrow as pa
    import pyarrow.csv as csv

    with open(path, "wb") as file:
        # The header as pandas writes it (pyarrow quotes every name).
        file.write((",".join(map(str, frame.columns)) + "\n").encode())
        csv.write_csv(pa.Table.from_pandas(frame, preserve_index=False), file,
                      csv.WriteOptions(include_header=False, quoting_style="none"))


def _json_float(value: float):
    value = float(value)
    return value if math.isfinite(value) else None


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return _json_float(value)
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    return value
