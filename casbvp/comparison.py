"""Several methods on one BVP, side by side, judged against one reference trajectory.

Every method solves the same BVP with the same segments, integrator, step and ``tol`` (newton with
the fallback, as :func:`casbvp.solve`); each run's trajectory is then compared with a reference
computed independently of the methods compared (ARCHITECTURE, "Verification"): the same BVP solved
the way ``solve`` would (the problem file's guesses, the fallback) and re-solved by ``newton`` with
CVODES to a tenth of the accuracy asked of the runs (its tolerances tightened until it gets there).  Each row is judged by its error against that reference: it meets
the ``accuracy`` asked for or the ``reason`` column says why not.  With ``isolate=True`` every run
(the reference too) happens in a fresh Python process of its own, so its peak memory is its own and
a crash ends only that run.

Only plain data cross a process boundary: the child is given the problem file's path, the BVP's
values (interval, parameters, unknowns, inputs) and the solve options; it sends back numbers,
strings and numpy arrays (its outcome, its node states, and its trajectory sampled on the
comparison grid).  CasADi objects never leave the process that built them.
"""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ._time_limit import deadline_of, describe, expired, local, wall
from .errors import InputError
from .solution import DISCRETELY_SOLVED
from .solvers import check_accuracy
from .solvers.accuracy import MIN_ACCURACY

DEFAULT_METHODS = ("newton", "ipopt", "kalnins-lestingi", "scipy")
N_POINTS = 2001
# The accuracy a row must meet by default: the matched accuracy of the project's benchmarks.
DEFAULT_ACCURACY = 1e-6
# The reference must be this much more accurate than the accuracy it judges.
REFERENCE_MARGIN = 10.0
COMPARISON_FILES = ("comparison.csv", "comparison.md", "comparison.png")
COLUMNS = ("method", "success", "status", "message", "segments", "max_residual", "error", "meets_accuracy", "reason",
           "error_estimate", "conditioning", "iterations", "build_seconds", "compile_seconds", "solve_seconds",
           "wall_seconds", "peak_rss_mb", "isolated")
# Keywords that compare sets itself and a method's options may not replace.
_RESERVED = {"bvp", "method", "throw"}


class Trajectories:
    """The sampled trajectories of a comparison, kept in ``frame.attrs["trajectories"]``.

    Attributes
    ----------
    t : ndarray, shape (N_POINTS,)
        The comparison grid, uniform on [a, b].
    reference : ndarray, shape (n_states, N_POINTS), or None
        The reference sampled on ``t`` (None when it failed).
    samples : dict
        Method name -> its trajectory sampled on ``t`` (None when there was none).
    states, pairs, labels
        The model's state names, (position, velocity) pairs and axis labels.
    title : str

    The arrays are read-only and shared, not copied, when pandas copies ``attrs``.
    """

    def __init__(self, *, t, reference, samples, states, pairs, labels, title):
        self.t = _frozen(t)
        self.reference = None if reference is None else _frozen(reference)
        self.samples = {name: None if value is None else _frozen(value) for name, value in samples.items()}
        self.states = tuple(states)
        self.pairs = tuple(pairs)
        self.labels = dict(labels)
        self.title = title

    def __deepcopy__(self, memo):  # read-only data: every frame derived from the comparison shares it
        return self

    def __repr__(self):
        has_reference = "yes" if self.reference is not None else "no"
        return f"Trajectories({len(self.samples)} methods, {self.t.size} points, reference={has_reference})"


def _frozen(array) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.setflags(write=False)
    return array


def compare(bvp, methods=DEFAULT_METHODS, *, segments=None, integrator="rk4", step=None, tol=1e-9,
            accuracy=DEFAULT_ACCURACY, fallback="auto", isolate=True, reference=None, method_options=None,
            time_limit=None, deadline=None):
    """Solve one BVP with several methods and measure each against a common reference.

    Parameters
    ----------
    bvp : BVP
    methods : sequence of str
        Names from :data:`casbvp.METHODS`, each at most once (a single name may be given as a str).
    segments : int, optional
        Shooting segments of every run (default: the problem file's, else from the linearization).
    integrator : {"rk4", "cvodes", "collocation"}
        Flow map of every run; None takes the problem file's.
    step : float, optional
        RK4 step / collocation element length in s (default: from the linearization).
    tol : float
        casbvp's success tolerance on every scaled defect and condition row.
    accuracy : float
        The error against the reference (``error`` below) a run must not exceed to meet the
        accuracy (column ``meets_accuracy``); default 1e-6.
    fallback : "auto" or None
        As in :func:`casbvp.solve`: a failed direct newton run falls back to more segments, a
        simulated guess and continuation (the other methods have no fallback).  None: direct only.
    isolate : bool
        Run every solve (the reference too) in a Python process of its own and measure that
        process's peak resident memory.  Needs the problem's file (``bvp.source``, set by
        :func:`casbvp.load`) and a model and conditions that still match it; otherwise the runs
        happen in this process, ``peak_rss_mb`` is NaN and ``frame.attrs["notes"]`` says why.
    reference : Solution, callable or ndarray, optional
        The trajectory to measure against.  Default: the same BVP solved by ``newton`` with
        ``integrator="cvodes"`` to a tenth of ``accuracy`` and as many segments as the most of the
        runs and of the default (or the problem file's) segment count, from the guess of the
        file's ``[solver]`` section (``guess`` or ``guess_file``; its ``max_iter`` too); when that
        direct solve fails, from the solution :func:`casbvp.solve` finds with the file's settings
        and its fallback (``frame.attrs["reference"]["how"]`` says which).  A callable ``t -> y`` (a
        Solution is one) or an array of shape (n_states, 2001) sampled on the comparison grid
        (``frame.attrs["trajectories"].reference`` of an earlier comparison) are used as given.
    method_options : mapping, optional
        Method name -> extra keyword arguments of :func:`casbvp.solve` for that method only
        (its backend options, e.g. ``{"scipy": {"scipy_tol": 1e-8}}``, or ``rtol``, ``guess``,
        even ``segments``, which replace the common ones).  Options must be picklable to run
        isolated; a method whose options are not runs in this process.
    time_limit : float, optional
        A wall-clock limit in seconds on the whole comparison.  Each run gets what is left of it
        (as :func:`casbvp.solve`'s ``time_limit``); a run it stops has status ``time_limit`` and does
        not meet the accuracy, the runs (and the reference) not started by then are not made, and
        the comparison fails (:func:`all_meet_accuracy`); ``frame.attrs["time_limit_reached"]``.
    deadline : float, optional
        The same limit as a ``time.perf_counter()`` value (for a caller whose own limit covers the
        comparison); the earlier of the two applies.

    Returns
    -------
    pandas.DataFrame
        One row per method, in the order given, with columns

        ``method, success, status, message, segments, max_residual``
            the Solution's outcome; ``status`` is a :class:`casbvp.Status` value, or
            ``"error"`` (an exception inside the solve, ``message`` names it) or ``"crashed"``
            (the isolated process died without an answer: exit code or signal in ``message``).
        ``error``
            max over states of ``max_t |y(t) - y_ref(t)| / max_t |y_ref(t)|`` on 2001 uniform
            points of [a, b] (a state whose reference is identically zero counts absolutely);
            NaN without a reference or a finite trajectory.  A run that did not solve is
            measured too (its last iterate).
        ``meets_accuracy, reason``
            the row's verdict: True when the reference is available (solved, and its own
            estimated error ten times below ``accuracy``) and ``error <= accuracy``, whatever
            ``success`` says (casbvp's residual check on the run's own nodes at ``tol``: a
            collocation run may miss ``tol`` there and still be accurate); otherwise ``reason``
            says why not (no reference, no finite trajectory, or the error above the accuracy).
            ``reason`` is empty for a row that meets it.
        ``error_estimate``
            the run's own estimate of its discretization error (``Solution.error_estimate``).
        ``conditioning, iterations``
            as in the Solution.
        ``build_seconds, compile_seconds, solve_seconds, wall_seconds``
            the Solution's timings; ``wall_seconds`` includes the residual check and the error
            estimate, not the process start nor the sampling.
        ``peak_rss_mb``
            peak resident memory of the run's own process, in MiB (interpreter and imports
            included); NaN for runs in this process.
        ``isolated``
            whether the run had a process of its own.

        ``frame.attrs`` holds ``title``, ``reference`` (how it was made, ``success``,
        ``status``, ``message``: why the errors are NaN when it failed), ``abs_errors`` and
        ``rel_errors`` (method -> {state: max absolute / relative deviation}), ``settings``,
        ``notes`` and ``trajectories`` (a :class:`Trajectories`, for
        :func:`casbvp.plotting.plot_comparison`).

    Raises
    ------
    InputError
        An unknown or repeated method name, a bad setting, or a run that rejected its input
        (the message names the method).
    """
    import pandas as pd

    from .problem import BVP
    from .solvers import METHODS

    from .multipoint import MultipointBVP

    started = time.perf_counter()
    if not isinstance(bvp, (BVP, MultipointBVP)):
        raise InputError(f"`bvp` must be a casbvp BVP, got {type(bvp).__name__}")
    methods = _check_methods(methods, METHODS)
    common = _check_settings(segments=segments, integrator=integrator, step=step, tol=tol)
    accuracy = check_accuracy(accuracy)
    if fallback not in ("auto", None):
        raise InputError(f"`fallback` must be 'auto' or None, got {fallback!r}")
    common["fallback"] = fallback
    # Every method is tuned to the accuracy it is judged by (scipy's collocation through its own tol).
    common["accuracy"] = accuracy
    per_method = _check_method_options(method_options, methods)
    if not isinstance(isolate, bool):
        raise InputError(f"`isolate` must be True or False, got {isolate!r}")
    deadline = deadline_of(time_limit, deadline, started)
    if time_limit is not None:
        common["time_limit"] = time_limit  # each run's message names the comparison's limit
    times = np.linspace(bvp.a, bvp.b, N_POINTS)
    given_reference = _given_reference(reference, bvp, times) if reference is not None else None

    notes = []
    source, reason = _isolation_source(bvp) if isolate else (None, "isolate=False")
    if source is None:
        notes.append(f"runs in this process ({reason}); peak_rss_mb is not measured")

    results = {}
    for name in methods:
        if expired(deadline):
            results[name] = _not_started(name, time_limit)
            continue
        options = {**common, **per_method.get(name, {})}
        if name == "scipy":
            options.setdefault("scipy_tol", accuracy / 10)
        result = _run(bvp, source, name, options, times, notes, deadline=deadline)
        if result.get("input_error"):
            raise InputError(f"method {name!r}: {result['input_error']}")
        results[name] = result

    if given_reference is not None:
        ref_samples, ref_info = given_reference
    elif expired(deadline):
        ref_samples, ref_info = None, {"source": "computed", "method": "newton", "integrator": "cvodes", "rtol": None,
                                       "atol": None, "segments": None, "success": False, "status": "time_limit",
                                       "message": f"not computed: {describe(time_limit)} was reached first; errors "
                                                  "are NaN", "max_residual": None}
    else:
        ref_samples, ref_info = _reference(bvp, source, results, segments, times, notes, accuracy, deadline,
                                          time_limit)

    rows, abs_errors, rel_errors = [], {}, {}
    for name in methods:
        result = results[name]
        row = {key: result.get(key) for key in COLUMNS}
        row["method"] = name
        absolute, relative = _deviation(result.get("samples"), ref_samples, bvp.n_states)
        abs_errors[name] = dict(zip(bvp.model.states, absolute.tolist()))
        rel_errors[name] = dict(zip(bvp.model.states, relative.tolist()))
        row["error"] = float(np.max(relative)) if np.all(np.isfinite(relative)) else math.nan
        row["meets_accuracy"], row["reason"] = _verdict(row["error"], result, ref_info, accuracy)
        rows.append(row)

    frame = pd.DataFrame(rows, columns=list(COLUMNS))
    for column in ("segments", "iterations"):
        frame[column] = frame[column].astype("Int64")
    for column in ("max_residual", "error", "error_estimate", "conditioning", "build_seconds", "compile_seconds",
                   "solve_seconds", "wall_seconds", "peak_rss_mb"):
        frame[column] = frame[column].astype(float)
    for column in ("success", "meets_accuracy", "isolated"):
        frame[column] = frame[column].astype(bool)
    model = bvp.model
    frame.attrs = {
        "title": bvp.title,
        "source": bvp.source,
        "states": list(model.states),
        "reference": ref_info,
        "abs_errors": abs_errors,
        "rel_errors": rel_errors,
        "settings": {"methods": list(methods), "segments": segments, "integrator": integrator, "step": step,
                     "tol": tol, "accuracy": accuracy, "fallback": fallback, "isolate": isolate,
                     "points": N_POINTS, "time_limit": time_limit},
        "notes": notes,
        "time_limit": time_limit,
        "time_limit_reached": any(r.get("status") == "time_limit" for r in [*results.values(), ref_info]),
        "trajectories": Trajectories(t=times, reference=ref_samples,
                                     samples={name: results[name].get("samples") for name in methods},
                                     states=model.states, pairs=model.pairs,
                                     labels={s: model.state_label(s) for s in model.states}, title=bvp.title),
    }
    return frame


# -- input checks -------------------------------------------------------------------------------------
def _check_methods(methods, registry) -> tuple[str, ...]:
    if isinstance(methods, str):
        methods = (methods,)
    try:
        methods = tuple(methods)
    except TypeError:
        raise InputError(f"`methods` must be a sequence of method names, got {type(methods).__name__}") from None
    if not methods:
        raise InputError(f"`methods` must name at least one method; expected some of: {', '.join(registry)}")
    for name in methods:
        if not isinstance(name, str) or name not in registry:
            raise InputError(f"unknown method {name!r}; expected some of: {', '.join(registry)}")
    repeated = sorted({name for name in methods if methods.count(name) > 1})
    if repeated:
        raise InputError(f"method(s) {', '.join(map(repr, repeated))} given more than once; name each method once")
    return methods


def _check_settings(*, segments, integrator, step, tol) -> dict:
    """The common settings that can be judged without solving, judged before any run starts."""
    from .integrators import INTEGRATORS
    from .solvers import MIN_TOL
    from .solvers.shooting import MAX_SEGMENTS

    if segments is not None:
        integral = isinstance(segments, (int, np.integer)) and not isinstance(segments, bool)
        if not integral or not 1 <= segments <= MAX_SEGMENTS:
            raise InputError(f"`segments` must be an integer from 1 to {MAX_SEGMENTS}, got {segments!r}")
        segments = int(segments)
    if integrator is not None and integrator not in INTEGRATORS:
        raise InputError(f"unknown integrator {integrator!r}; expected one of: {', '.join(INTEGRATORS)}")
    if step is not None:
        if isinstance(step, bool) or not isinstance(step, (int, float)) or not (step > 0 and math.isfinite(step)):
            raise InputError(f"`step` must be a positive number of seconds, got {step!r}")
        step = float(step)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (tol > 0 and math.isfinite(tol)):
        raise InputError(f"`tol` must be a positive number, got {tol!r}")
    if tol < MIN_TOL:
        raise InputError(f"`tol` {tol:g} cannot be met in double precision; expected at least {MIN_TOL:g}")
    return {"segments": segments, "integrator": integrator, "step": step, "tol": float(tol)}


def _verdict(error, result, ref_info, accuracy) -> tuple[bool, str]:
    """Whether a row meets the accuracy against the reference, and if not, why not."""
    if result.get("status") == "time_limit":
        return False, "the time limit was reached before it finished"
    if not ref_info.get("success"):
        return False, "no reference to measure against (see the reference line)"
    ref_error = ref_info.get("error_estimate")
    if ref_error is not None and not ref_error * REFERENCE_MARGIN <= accuracy:
        return False, (f"the reference's estimated error {ref_error:.1e} is not {REFERENCE_MARGIN:g} times below the "
                       f"accuracy {accuracy:g}: it cannot judge it")
    if result.get("samples") is None:
        return False, f"no trajectory to measure ({result.get('status')})"
    if not math.isfinite(error):
        return False, f"its trajectory is not finite ({result.get('status')})"
    if error > accuracy:
        return False, f"error {error:.1e} > accuracy {accuracy:g}"
    return True, ""


def _check_method_options(method_options, methods) -> dict:
    if method_options is None:
        return {}
    if not isinstance(method_options, Mapping):
        raise InputError("`method_options` must be a mapping of method name -> options, "
                         f"got {type(method_options).__name__}")
    out = {}
    for name, options in method_options.items():
        if name not in methods:
            raise InputError(f"`method_options` names {name!r}, which is not compared; compared: {', '.join(methods)}")
        if not isinstance(options, Mapping):
            raise InputError(f"`method_options[{name!r}]` must be a mapping of keyword arguments, "
                             f"got {type(options).__name__}")
        reserved = sorted(_RESERVED & set(options))
        if reserved:
            raise InputError(f"`method_options[{name!r}]` may not set {', '.join(reserved)}: compare sets them")
        out[name] = dict(options)
    return out


def _given_reference(reference, bvp, times):
    from .solution import Solution

    info = {"source": "given", "method": getattr(reference, "method", None), "integrator": None, "rtol": None,
            "atol": None, "segments": None, "success": True, "status": "given",
            "message": "reference given by the caller", "max_residual": None}
    if isinstance(reference, Solution):
        def differs(x, y):
            return abs(x - y) > 1e-12 * max(1.0, abs(y))

        if differs(reference.a, bvp.a) or differs(reference.b, bvp.b):
            raise InputError(f"`reference` spans [{reference.a:g}, {reference.b:g}]; "
                             f"the BVP spans [{bvp.a:g}, {bvp.b:g}]")
        info.update(integrator=reference.stats.get("integrator"), rtol=reference.stats.get("rtol"),
                    atol=reference.stats.get("atol"), segments=len(reference.t_nodes) - 1, success=reference.success,
                    status=reference.status.value, message=reference.message, max_residual=reference.max_residual)
        if not reference.success:
            info["message"] = f"the given reference is not a solution ({reference.status.value}): {reference.message}"
            return None, info
        samples = reference(times)
    elif callable(reference):
        samples = np.asarray(reference(times), dtype=float)
    else:
        try:
            samples = np.array(reference, dtype=float)
        except (TypeError, ValueError):
            raise InputError("`reference` must be a Solution, a callable of t or an array, "
                             f"got {type(reference).__name__}") from None
    expected = (bvp.n_states, times.size)
    if samples.shape != expected:
        raise InputError(f"`reference` must give shape {expected} (states x {times.size} uniform points of [a, b]), "
                         f"got {samples.shape}")
    if not np.all(np.isfinite(samples)):
        info.update(success=False, status="non_finite", message="the given reference has NaN or Inf values")
        return None, info
    return samples, info


def _isolation_source(bvp):
    """The problem file a child can load the same BVP from, or (None, why not)."""
    from .errors import CasbvpError
    from .io import load

    if not bvp.source:
        return None, "the BVP has no problem file (built in Python)"
    try:
        fresh = load(bvp.source)
    except CasbvpError as err:
        return None, f"its problem file cannot be loaded again: {err}"
    if not _same_model_and_conditions(bvp, fresh):
        return None, f"the model or conditions differ from those of its problem file {bvp.source}"
    return bvp.source, None


def _same_model_and_conditions(bvp, fresh) -> bool:
    """Whether ``fresh`` (loaded from the file) has the model and conditions of ``bvp``; the
    values (interval, parameters, unknowns, inputs) are sent to the child anyway."""
    from .bc import LinearBC, NonlinearBC

    stacked, fresh_stacked = getattr(bvp, "stacked", None), getattr(fresh, "stacked", None)
    if (stacked is None) != (fresh_stacked is None):
        return False
    if stacked is not None:  # multipoint: the same times and the same stacked conditions
        return bvp.times == fresh.times and _same_model_and_conditions(stacked, fresh_stacked)
    m, f = bvp.model, fresh.model
    if (m.states, m.param_names, m.inputs) != (f.states, f.param_names, f.inputs) or str(m.f) != str(f.f):
        return False
    if isinstance(bvp.bc, LinearBC) and isinstance(fresh.bc, LinearBC):
        return all(np.array_equal(getattr(bvp.bc, key), getattr(fresh.bc, key)) for key in ("A", "B", "C"))
    if isinstance(bvp.bc, NonlinearBC) and isinstance(fresh.bc, NonlinearBC):
        return not callable(bvp.bc.g) and list(bvp.bc.g) == list(fresh.bc.g)
    return False


# -- runs -----------------------------------------------------------------------------------------------
def _run(bvp, source, method, options, times, notes, task="solve", deadline=None) -> dict:
    """One solve (``task="reference"``: the reference's, :func:`run_reference`): in a child process
    when ``source`` is given (and the options can be sent), else here.  ``deadline`` (this
    process's perf_counter) reaches a child as a wall-clock time."""
    if source is not None:
        request = {"source": source, "values": _values(bvp), "method": method, "options": options, "times": times,
                   "task": task, "deadline": wall(deadline)}
        try:
            payload = pickle.dumps(request)
        except (pickle.PicklingError, TypeError, AttributeError) as err:
            notes.append(f"{method}: runs in this process (its options cannot be sent to another: {err})")
        else:
            return _run_isolated(payload, method)
    if deadline is not None:
        options = {**options, "deadline": deadline}
    result = run_reference(bvp, options, times) if task == "reference" else run_solve(bvp, method, options, times)
    result["isolated"] = False
    result["peak_rss_mb"] = math.nan
    return result


def _values(bvp) -> dict:
    return {"interval": (bvp.a, bvp.b), "params": dict(bvp.params), "unknowns": dict(bvp.unknowns),
            "inputs": dict(bvp.inputs), "title": bvp.title, "solver_options": dict(bvp.solver_options)}


def _worker_command(request_path: str, result_path: str) -> list[str]:
    return [sys.executable, "-m", "casbvp._comparison_worker", request_path, result_path]


def _run_isolated(payload: bytes, method: str) -> dict:
    package_root = str(Path(__file__).resolve().parent.parent)
    env = dict(os.environ)
    # The child imports this very casbvp, even when it is not installed in the interpreter.
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    with tempfile.TemporaryDirectory(prefix="casbvp-compare-") as work:
        request_path, result_path = os.path.join(work, "request.pickle"), os.path.join(work, "result.pickle")
        with open(request_path, "wb") as handle:
            handle.write(payload)
        # stdout is captured and dropped: backends (IPOPT) print banners there.
        done = subprocess.run(_worker_command(request_path, result_path), stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, env=env, check=False)
        if os.path.exists(result_path):
            with open(result_path, "rb") as handle:
                result = pickle.load(handle)
            result["isolated"] = True
            return result
    if done.returncode < 0:
        import signal

        try:
            how = f"was killed by signal {signal.Signals(-done.returncode).name}"
        except ValueError:
            how = f"was killed by signal {-done.returncode}"
    else:
        how = f"exited with code {done.returncode}"
    last = next((line.strip() for line in reversed(done.stderr.splitlines()) if line.strip()), "")
    message = f"the process of this run {how} without an answer" + (f": {last}" if last else "")
    return _failed_result(method, "crashed", message, isolated=True)


def _not_started(method, time_limit) -> dict:
    return _failed_result(method, "time_limit", f"not run: {describe(time_limit)} was reached before it started",
                          isolated=False)


def _failed_result(method, status, message, *, isolated) -> dict:
    return {"method": method, "success": False, "status": status, "message": message, "segments": None,
            "max_residual": math.nan, "error_estimate": math.nan, "conditioning": math.nan, "iterations": None,
            "build_seconds": math.nan, "compile_seconds": math.nan, "solve_seconds": math.nan,
            "wall_seconds": math.nan, "peak_rss_mb": math.nan, "isolated": isolated, "samples": None,
            "t_nodes": None, "y_nodes": None, "unknowns": {}, "input_error": None}


def run_solve(bvp, method, options, times) -> dict:
    """Solve and reduce the Solution to plain data: outcome, statistics, nodes and ``sol(times)``.

    Used in this process and in the child (:mod:`casbvp._comparison_worker`); an exception in the
    solve becomes status ``"error"``, bad input is returned as ``input_error``.
    """
    from .solvers import solve

    return _guarded(method, lambda: solve(bvp, method, throw=False, **{"fallback": None, **options}), times)


def run_reference(bvp, options, times) -> dict:
    """The reference, solved the way :func:`casbvp.solve` would and then as accurately as asked.

    ``options`` are the precise settings (newton, CVODES, its tolerances, segments).  First
    :func:`casbvp.solve` with the problem file's own settings (its guesses, ``guess_file`` too) and
    the fallback, as ``casbvp solve FILE`` (but always newton): cheap at the file's fixed step; the
    precise solve starts from what it finds.  When it finds nothing, the precise solve starts from
    the file's guess.  The result says how (``how``).
    """
    from .solvers import solve

    file_options = dict(bvp.solver_options)
    # Of the file's [solver] section only what makes the problem solvable (its guesses, its
    # iteration limit) serves the precise solve; no method or backend option.
    kept = bvp.replace(solver_options={key: file_options[key] for key in ("guess", "guess_file", "max_iter")
                                       if key in file_options})
    how = {}

    def reference():
        own = {key: value for key, value in file_options.items() if key != "method"}
        limits = {key: options[key] for key in ("time_limit", "deadline") if key in options}
        rough = solve(bvp.replace(solver_options=own), "newton", throw=False, fallback="auto", estimate_error=False,
                      **limits)
        if rough.success:
            steps = rough.stats.get("fallback") or []
            by = next((e["step"] for e in reversed(steps) if e.get("status") in DISCRETELY_SOLVED), "direct newton")
            segments = max(int(options.get("segments") or 1), len(rough.t_nodes) - 1)
            precise = solve(kept, "newton", throw=False, **{**options, "segments": segments, "guess": rough,
                                                            "fallback": None})
            how["how"] = f"from the solution `solve` finds with the file's settings ({by})"
            if precise.success:
                return precise
        guessed = "guess" in file_options or "guess_file" in file_options
        direct = solve(kept, "newton", throw=False, **{**options, "fallback": None})
        how["how"] = ("from the problem file's guess" if guessed else "from zeros") + (
            "" if rough.success else f" (`solve` with the file's settings did not solve it: {rough.status.value})")
        return direct

    result = _guarded("newton", reference, times)
    result["how"] = how.get("how", "")
    return result


def _guarded(method, call, times) -> dict:
    """``call()``'s Solution reduced to plain data; its exceptions become rows, not crashes."""
    try:
        sol = call()
    except InputError as err:
        result = _failed_result(method, "error", f"bad input: {err}", isolated=False)
        result["input_error"] = str(err)
        return result
    except Exception as err:  # one run's failure must not take the other rows with it
        return _failed_result(method, "error", f"{type(err).__name__}: {err}", isolated=False)
    stats = sol.stats
    result = {
        "method": method, "success": bool(sol.success), "status": sol.status.value, "message": sol.message,
        "segments": len(sol.t_nodes) - 1, "max_residual": _float(sol.max_residual),
        "error_estimate": _float(sol.error_estimate), "conditioning": _float(sol.conditioning),
        "iterations": int(stats.get("iterations", 0)), "build_seconds": _float(stats.get("build_seconds")),
        "compile_seconds": _float(stats.get("compile_seconds")), "solve_seconds": _float(stats.get("solve_seconds")),
        "wall_seconds": _float(stats.get("wall_time")), "rtol": stats.get("rtol"), "atol": stats.get("atol"),
        "t_nodes": np.array(sol.t_nodes),
        "y_nodes": np.array(sol.y_nodes), "unknowns": {k: float(v) for k, v in sol.unknowns.items()},
        "samples": None, "input_error": None,
    }
    if np.all(np.isfinite(sol.y_nodes)):
        try:
            with np.errstate(all="ignore"):  # the last iterate of a failed run may overflow
                result["samples"] = np.array(sol(times), dtype=float)
        except Exception as err:  # keep the row; the error column says NaN
            result["message"] += f" (could not evaluate the trajectory: {type(err).__name__}: {err})"
    return result


def run_request(request: dict) -> dict:
    """The child's side: rebuild the BVP from its file and values, then :func:`run_solve`."""
    from .errors import CasbvpError
    from .io import load

    values = request["values"]
    try:
        bvp = load(request["source"]).replace(**values)
    except CasbvpError as err:
        return _failed_result(request["method"], "error", f"cannot rebuild the BVP from {request['source']}: {err}",
                              isolated=True)
    options = dict(request["options"])
    if request.get("deadline") is not None:
        options["deadline"] = local(request["deadline"])
        if expired(options["deadline"]):  # passed while this process started: build nothing
            result = _not_started(request["method"], options.get("time_limit"))
            result["isolated"] = True
            return result
    if request.get("task") == "reference":
        return run_reference(bvp, options, request["times"])
    return run_solve(bvp, request["method"], options, request["times"])


def _float(value) -> float:
    return math.nan if value is None else float(value)


def _reference(bvp, source, results, segments, times, notes, accuracy=None, deadline=None, time_limit=None):
    """The CVODES reference: newton, at a tenth of the runs' accuracy, at least as many segments as any run."""
    accuracy = DEFAULT_ACCURACY if accuracy is None else accuracy
    from .solvers.shooting import default_segments

    # "Enough" segments: never fewer than the default count (or the file's), which keeps every
    # segment's sensitivity moderate even when the runs compared use a single segment.
    counts = [r["segments"] for r in results.values() if r.get("segments")]
    default = bvp.solver_options.get("segments")
    if default is None:
        try:
            # A multipoint problem's count is over all its pieces, as its Solution's is.
            default = default_segments(getattr(bvp, "stacked", bvp)) * getattr(bvp, "n_pieces", 1)
        except InputError:
            default = 1
    count = int(max([default, segments or 1, *counts]))
    # CVODES' tolerances are left to the accuracy control, which starts loose and tightens them until
    # the reference is REFERENCE_MARGIN times more accurate than the runs are asked to be.
    accuracy = max(MIN_ACCURACY, accuracy / REFERENCE_MARGIN)
    options = {"segments": count, "integrator": "cvodes", "tol": 1e-9, "step": None, "accuracy": accuracy}
    if time_limit is not None:
        options["time_limit"] = time_limit
    result = _run(bvp, source, "newton", options, times, notes, task="reference", deadline=deadline)
    info = {"source": "computed", "method": "newton", "integrator": "cvodes", "rtol": result.get("rtol"),
            "atol": result.get("atol"), "accuracy": accuracy, "segments": result.get("segments") or count,
            "success": bool(result["success"]),
            "status": result["status"], "message": result["message"], "how": result.get("how", ""),
            "max_residual": result["max_residual"], "error_estimate": _finite_or_none(result.get("error_estimate")),
            "peak_rss_mb": result["peak_rss_mb"], "wall_seconds": result["wall_seconds"]}
    samples = result.get("samples")
    if not result["success"]:
        info["message"] = f"the reference did not solve ({result['status']}): {result['message']}; errors are NaN"
        return None, info
    if samples is None or not np.all(np.isfinite(samples)):
        info.update(success=False,
                    message="the reference trajectory is not finite on the comparison grid; errors are NaN")
        return None, info
    return samples, info


def _finite_or_none(value):
    return float(value) if value is not None and math.isfinite(value) else None


def _deviation(samples, reference, n_states: int):
    """Per state: max |y - y_ref| and that divided by max |y_ref| (NaN where not measurable)."""
    if (reference is None or samples is None or samples.shape != reference.shape
            or not np.all(np.isfinite(samples))):
        return np.full(n_states, math.nan), np.full(n_states, math.nan)
    absolute = np.max(np.abs(samples - reference), axis=1)
    scale = np.max(np.abs(reference), axis=1)
    relative = absolute / np.where(scale > 0, scale, 1.0)
    return absolute, relative


# -- reporting -----------------------------------------------------------------------------------------
_TABLE = [  # column, header, format
    ("method", "method", "{}"),
    ("success", "success", "{}"),
    ("status", "status", "{}"),
    ("segments", "segments", "{}"),
    ("max_residual", "max_residual", "{:.1e}"),
    ("error", "error", "{:.1e}"),
    ("meets_accuracy", "meets_accuracy", "{}"),
    ("error_estimate", "error_estimate", "{:.1e}"),
    ("conditioning", "conditioning", "{:.3g}"),
    ("iterations", "iterations", "{}"),
    ("build_seconds", "build_s", "{:.2f}"),
    ("compile_seconds", "compile_s", "{:.2f}"),
    ("solve_seconds", "solve_s", "{:.2f}"),
    ("peak_rss_mb", "peak_rss_mb", "{:.0f}"),
]


def _cells(frame) -> tuple[list[str], list[list[str]]]:
    headers = [header for _, header, _ in _TABLE]
    rows = []
    for record in frame.to_dict("records"):
        cells = []
        for column, _, fmt in _TABLE:
            value = record[column]
            if _missing(value):
                cells.append("n/a")
            elif isinstance(value, (bool, np.bool_)):
                cells.append("yes" if value else "no")
            else:
                cells.append(fmt.format(value))
        rows.append(cells)
    return headers, rows


def _missing(value) -> bool:
    """None, NaN or pandas' NA (an Int64 cell without a value)."""
    import pandas as pd

    return value is None or (not isinstance(value, str) and bool(pd.isna(value)))


def _reference_line(frame) -> str:
    ref = frame.attrs.get("reference", {})
    if ref.get("source") == "given":
        head = "reference: given by the caller"
    else:
        # A reference that was never computed (or whose process died) has no tolerances to show.
        rtol, segments = ref.get("rtol"), ref.get("segments")
        head = (f"reference: {ref.get('method')}, {ref.get('integrator')}"
                + ("" if rtol is None else f" rtol = atol = {rtol:g}")
                + ("" if segments is None else f", {segments} segments"))
    if ref.get("success"):
        residual, estimate = ref.get("max_residual"), ref.get("error_estimate")
        facts = [f"max residual {residual:.1e}" if residual is not None and math.isfinite(residual) else "",
                 f"estimated error {estimate:.1e}" if estimate is not None else "", ref.get("how") or ""]
        tail = "solved" + (f" ({'; '.join(f for f in facts if f)})" if any(facts) else "")
    else:
        tail = f"NOT available: {ref.get('message')}"
    return f"{head}: {tail}"


def format_table(frame) -> str:
    """The comparison as a fixed-width text table, the reference and, per unsolved run, its message."""
    headers, rows = _cells(frame)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    left = {0, 2}  # method and status read better left-aligned
    lines = [frame.attrs.get("title", ""), _reference_line(frame), ""]

    def line(cells):
        padded = (c.ljust(w) if i in left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
        return "  ".join(padded).rstrip()

    lines.append(line(headers))
    lines.extend(line(r) for r in rows)
    lines.append("error: max over states of max_t |y - y_ref| / max_t |y_ref| on "
                 f"{frame.attrs.get('settings', {}).get('points', N_POINTS)} points; " + _accuracy_legend(frame)
                 + "; times in seconds; peak_rss_mb: peak resident memory of the run's own process in MiB")
    for record in frame.to_dict("records"):
        if not record["meets_accuracy"]:
            lines.append(f"{record['method']}: does not meet the accuracy: {record['reason']}")
        if not record["success"]:
            lines.append(f"{record['method']}: {record['message']}")
    lines.extend(f"note: {note}" for note in frame.attrs.get("notes", []))
    return "\n".join(lines)


def _accuracy_legend(frame) -> str:
    accuracy = frame.attrs.get("settings", {}).get("accuracy", DEFAULT_ACCURACY)
    return (f"meets_accuracy: error <= {accuracy:g} (the row's verdict); success: casbvp's residual check at tol "
            "on the run's own nodes")


def _escape(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown_table(headers, rows) -> list[str]:
    """Lines of a Markdown table (cells escaped)."""
    out = ["| " + " | ".join(_escape(h) for h in headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    out += ["| " + " | ".join(_escape(c) for c in r) + " |" for r in rows]
    return out


def to_markdown(frame) -> str:
    """The comparison as a Markdown page: the table, per-state absolute errors and every message."""
    escape, table = _escape, markdown_table
    headers, rows = _cells(frame)
    lines = [f"# {escape(frame.attrs.get('title', 'comparison'))}", "", escape(_reference_line(frame)), ""]
    lines += table(headers, rows)
    points = frame.attrs.get("settings", {}).get("points", N_POINTS)
    lines += ["", (f"`error`: max over states of max_t |y(t) - y_ref(t)| / max_t |y_ref(t)| on {points} uniform "
                   f"points of [a, b]; {escape(_accuracy_legend(frame))}; times in seconds; peak_rss_mb: peak "
                   "resident memory of the run's own process in MiB."), ""]
    states = frame.attrs.get("states", [])
    abs_errors = frame.attrs.get("abs_errors", {})
    if states:
        lines += ["## Absolute error per state", ""]
        body = [[name, *(_fmt_number(abs_errors.get(name, {}).get(s)) for s in states)] for name in frame["method"]]
        lines += table(["method", *states], body)
        lines.append("")
    lines += ["## Messages", ""]
    lines += [f"- **{escape(r['method'])}**: {escape(r['message'])}"
              + ("" if r["meets_accuracy"] else f" Does not meet the accuracy: {escape(r['reason'])}.")
              for r in frame.to_dict("records")]
    for note in frame.attrs.get("notes", []):
        lines.append(f"- note: {escape(note)}")
    return "\n".join(lines) + "\n"


def _fmt_number(value) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.2e}"


def to_json(frame) -> dict:
    """JSON-ready summary: title, reference, settings, notes and one object per method."""
    from .solution import _jsonable

    methods = []
    for record in frame.to_dict("records"):
        entry = {key: (None if _missing(value) else value) for key, value in record.items()}
        entry["abs_errors"] = frame.attrs.get("abs_errors", {}).get(record["method"], {})
        entry["rel_errors"] = frame.attrs.get("rel_errors", {}).get(record["method"], {})
        methods.append(entry)
    return _jsonable({"title": frame.attrs.get("title"), "source": frame.attrs.get("source"),
                      "all_solved": bool(frame["success"].all()), "all_meet_accuracy": all_meet_accuracy(frame),
                      "accuracy": frame.attrs.get("settings", {}).get("accuracy"),
                      "reference": frame.attrs.get("reference"),
                      "settings": frame.attrs.get("settings"), "notes": frame.attrs.get("notes", []),
                      "methods": methods})


def all_meet_accuracy(frame) -> bool:
    """The comparison's verdict (``casbvp compare`` exits 0 on it): the reference is available,
    every method's row meets the accuracy, and the time limit (if any) stopped nothing."""
    return bool(frame.attrs.get("reference", {}).get("success") and frame["meets_accuracy"].all()
                and not frame.attrs.get("time_limit_reached"))


def write_comparison(frame, directory) -> dict:
    """Write ``comparison.csv``, ``comparison.md`` and ``comparison.png`` into ``directory``.

    The CSV has the frame's columns and one ``abs_error_<state>`` column per state.  The files are
    written in a hidden work folder, as :meth:`Solution.save` writes (locked while in use; the
    folders killed runs left are removed first), and renamed into place once all are written; an
    earlier comparison's files are removed just before, so a run killed between the renames leaves
    some of its own files, never a mixture of two comparisons.  Returns name -> path.
    """
    from ._atomic import put_in_place
    from .plotting import plot_comparison
    from .solution import work_folder, written

    directory = Path(directory)
    table = frame.copy()
    abs_errors = frame.attrs.get("abs_errors", {})
    for state in frame.attrs.get("states", []):
        table[f"abs_error_{state}"] = [abs_errors.get(name, {}).get(state, math.nan) for name in frame["method"]]
    paths = {}
    with work_folder(directory) as work:
        table.to_csv(work / "comparison.csv", index=False)
        (work / "comparison.md").write_text(to_markdown(frame), encoding="utf-8")
        plot_comparison(frame, work / "comparison.png")
        for name in COMPARISON_FILES:
            with contextlib.suppress(FileNotFoundError):
                (directory / name).unlink()
        files = {directory / item.name: item for item in written(work)}
        put_in_place(files)
        paths.update({path.name: str(path) for path in files})
    return paths


def _peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (NaN where the platform does not say)."""
    try:
        import resource
    except ImportError:  # Windows
        return math.nan
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KiB on Linux
