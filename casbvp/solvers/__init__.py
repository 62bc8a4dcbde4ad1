"""Methods for BVPs and the one entry point :func:`solve`; plus :func:`simulate` for IVPs."""

from __future__ import annotations

import functools
import inspect
import math
import numbers
import time

import numpy as np

from .._time_limit import TIME_LIMIT_REACHED, deadline_of, describe, expired, report_solve
from ..errors import InputError, SolveError
from ..problem import BVP
from ..solution import Solution, Status
from .ipopt import ipopt
from .kalnins import kalnins_lestingi
from .newton import newton
from .scipy_bvp import scipy_bvp
from ..stability import finite_time_growth
from .accuracy import (DEFAULT_ACCURACY, MAX_REFINEMENTS, MIN_ACCURACY, RK8_BELOW, SAFETY, conditioning_converges,
                       estimate, first_h_omega, refined_settings, residual_error, rounding_floor, state_scales)
from .shooting import (Transcription, conditioning, default_segments, factorize, segment_blocks, simulate_nodes_until,
                       verify)

# Scaled residuals are relative quantities: below a few ulps no method can reach them.
MIN_TOL = 1e-15

# Names used by the CLI and problem files -> implementations.
METHODS = {"newton": newton, "ipopt": ipopt, "kalnins-lestingi": kalnins_lestingi, "scipy": scipy_bvp}

_SOLVE_DEFAULTS = {"method": "newton", "segments": None, "integrator": None, "step": None, "rtol": None,
                   "atol": None, "tol": 1e-9, "accuracy": DEFAULT_ACCURACY, "max_iter": 50, "guess": None, "jit": False}
# Newton converges in tens of iterations when it converges, IPOPT's own default stops at 3000: far
# more only delays the failure report of a problem without a solution, for hours at max_iter=1e9.
MAX_ITER = 10_000


def solve(bvp: BVP, method: str | None = None, *, segments: int | None = None, integrator: str | None = None,
          step: float | None = None, rtol: float | None = None, atol: float | None = None, tol: float | None = None,
          accuracy: float | None = None, max_iter: int | None = None, guess=None, jit: bool | None = None,
          throw: bool = True, verbose: int = 0, estimate_error: bool = True, fallback: str | None = "auto",
          fallback_budget: float | None = None, fallback_max_steps: int | None = None, time_limit: float | None = None,
          deadline: float | None = None, **method_options) -> Solution:
    """Solve a BVP by multiple shooting.

    Keywords left at ``None`` take the BVP's ``solver_options`` (a problem file's ``[solver]``
    section) and otherwise the defaults: ``method="newton"``, ``tol=1e-9``, ``accuracy=1e-8``,
    ``max_iter=50``, the integrator by the accuracy (``rk8`` below 1e-6, else ``rk4``; ``rk4``
    when a step is given), segments and a first step chosen from the model's linearization.

    A solution is ``solved`` only when casbvp's recomputed residual is within ``tol`` *and* the
    estimated global error of what is returned -- the trajectory, per state relative to that
    state's largest value, and the unknown parameters relative to 1 + |p| -- is within
    ``accuracy``, with the estimate checked against the method's order (see
    :mod:`casbvp.solvers.accuracy`).  Until then the step (CVODES: the tolerances) is refined,
    each solve starting from the last; a step or tolerance the caller fixes is kept, and the
    verdict still applies.  What limits a solution that does not get there -- rounding, an
    estimate that does not converge (no solution, or one the conditions do not determine), the
    step limit, settings fixed by the caller -- is in its message, with ``Status.ACCURACY_NOT_REACHED``;
    ``stats["refinements"]`` records every solve of the refinement.

    Parameters
    ----------
    bvp : BVP
    method : {"newton", "ipopt", "kalnins-lestingi", "scipy"}
        Globalized Newton on the shooting system; IPOPT on the same residual; the thesis's
        multi-segment method (its own RK4 and elimination, an independent reference); or
        ``scipy.integrate.solve_bvp`` (collocation), judged at casbvp's nodes like the others.
    segments : int, optional
        Number of shooting segments M.
    integrator : {"rk4", "rk8", "cvodes", "collocation"}
        Fixed-step RK4; the fixed-step eighth-order Runge-Kutta of DOP853 (fewer, costlier steps: the
        faster choice at tight accuracy, and the default below 1e-6); CVODES (adaptive);
        Gauss-Legendre collocation.
    step : float, optional
        Fixed step (s) of rk4 / rk8 / element length of collocation; by default h·ω_max ≤ 0.1
        (rk8: 0.5).
    rtol, atol : float, optional
        CVODES tolerances (default 1e-10).
    tol : float
        casbvp's tolerance on every scaled defect and condition row (the discrete equations).
    accuracy : float
        The target for the estimated global error of the returned solution (default 1e-8).
    max_iter : int
    guess : None, "zeros", "simulate", ("simulate", free), number, array, callable or Solution
    jit : bool or "auto"
        Generate C for the rk4 / rk8 flow map, compile it and cache the library on disk.
        ``"auto"`` (the command line's default) compiles it only where that is cheap (at most 6
        states, a few seconds at most) and otherwise uses a library already in the cache; where neither
        applies, or no compiler is usable, CasADi's virtual machine evaluates it without a note
        (verbose output says why where a compile was tried).  A failed build is remembered in the
        cache: "auto" does not try it again until the compiler changes or a day has passed
        (``True`` always tries).
        The compiled code gives the virtual machine's numbers bit for bit (casbvp/_jit.py).
    throw : bool
        Raise :class:`SolveError` (carrying the Solution) when not solved.
    estimate_error : bool
        Estimate (and control) the global error; ``sol.error_estimate``.  ``False`` judges the
        discrete equations only -- for clients that check accuracy their own way -- and the
        status then says ``solved`` for them alone.
    verbose : int
        > 0 prints the iteration log on stderr.
    fallback : "auto" or None
        With ``"auto"`` (newton only), when the direct solve fails, try in turn: four times the
        segments, a simulated guess, pseudo-arclength continuation in the conditions' values from
        C = 0 (where y ≡ 0 solves that problem), and continuation in the nonlinear terms from the
        linear problem; each step is recorded in ``stats["fallback"]``, and the result is verified
        like any other.  ``None``: the direct solve only.
    fallback_budget : float, optional
        A wall-clock limit in seconds on the fallback steps together; None (default): none.  What
        decides the outcome by default is work, not time (``fallback_max_steps``), so a slow machine
        gives the same verdict, only later.
    fallback_max_steps : int, optional
        Continuation steps (attempted, accepted or not) the fallback's continuations may take
        together (default 20000; each direct solve is bounded by ``max_iter``); with the integrator
        left free, the first run (rk8) takes at most half, and the rk4 retry the rest.
        ``stats["fallback_limit"]`` says which limit, if any, stopped the fallback: ``"steps"``,
        ``"time"`` (``fallback_budget``) or ``"time_limit"``; ``stats["fallback_steps"]`` the
        continuation steps taken.
    time_limit : float, optional
        A wall-clock limit in seconds on the whole solve (default: none).  It is checked between
        iterations, refinements and fallback steps; where it stops the solve before a solution is
        found the status is ``TIME_LIMIT`` (the last iterate kept), and where it stops the error
        control, ``ACCURACY_NOT_REACHED`` limited by the time limit.  ``stats["time_limit_reached"]``
        says whether it stopped anything.
    deadline : float, optional
        The same limit as a ``time.perf_counter()`` value, as :func:`casbvp.continuation` takes it:
        for a caller whose own time limit covers this solve.  The earlier of the two applies.
    **method_options
        Method-specific options, e.g. ``objective``, ``bounds``, ``ipopt_options`` for IPOPT.

    Returns
    -------
    Solution
    """
    started = time.perf_counter()
    if not isinstance(bvp, BVP):
        from ..multipoint import MultipointBVP, solve_multipoint

        if isinstance(bvp, MultipointBVP):  # its pieces stacked are a two-point problem solved here
            return solve_multipoint(bvp, method=method, segments=segments, integrator=integrator, step=step,
                                    rtol=rtol, atol=atol, tol=tol, accuracy=accuracy, max_iter=max_iter, guess=guess,
                                    jit=jit, throw=throw, verbose=verbose, estimate_error=estimate_error,
                                    fallback=fallback, fallback_budget=fallback_budget,
                                    fallback_max_steps=fallback_max_steps, time_limit=time_limit, deadline=deadline,
                                    **method_options)
        raise InputError(f"`bvp` must be a casbvp BVP, got {type(bvp).__name__}")
    given = {"method": method, "segments": segments, "integrator": integrator, "step": step, "rtol": rtol,
             "atol": atol, "tol": tol, "accuracy": accuracy, "max_iter": max_iter, "guess": guess, "jit": jit}
    settings = dict(_SOLVE_DEFAULTS)
    file_options = dict(bvp.solver_options)
    guess_file = file_options.pop("guess_file", None)
    extra = {k: v for k, v in file_options.items() if k not in settings}
    settings.update({k: v for k, v in file_options.items() if k in settings})
    settings.update({k: v for k, v in given.items() if v is not None})
    if guess_file is not None and settings["guess"] is None:
        from .stored import StoredGuess

        settings["guess"] = StoredGuess(guess_file, bvp.model)
    name = settings["method"]
    if name not in METHODS:
        raise InputError(f"unknown method {name!r}; expected one of: {', '.join(METHODS)}")
    # A problem file's method-specific keys (IPOPT's `objective`) serve the method they belong to;
    # the caller's own keywords are checked strictly.
    _check_method_options(name, method_options)
    accepted = _accepted_options(name)
    method_options = {**{k: v for k, v in extra.items() if accepted is None or k in accepted}, **method_options}
    tol = settings["tol"]
    if not (_is_number(tol) and tol > 0 and math.isfinite(tol)):
        raise InputError(f"`tol` must be a positive number, got {tol!r}")
    if tol < MIN_TOL:
        raise InputError(f"`tol` {tol:g} cannot be met in double precision; expected at least {MIN_TOL:g}")
    accuracy = check_accuracy(settings["accuracy"])
    max_iter = check_max_iter(settings["max_iter"])
    deadline = deadline_of(time_limit, deadline, started)

    for key in ("step", "rtol", "atol"):
        value = settings[key]
        if value is not None and not (_is_number(value) and value > 0 and math.isfinite(value)):
            raise InputError(f"`{key}` must be a positive number, got {value!r}")
    if not (isinstance(settings["jit"], (bool, np.bool_)) or (isinstance(settings["jit"], str)
                                                              and settings["jit"] == "auto")):
        raise InputError(f"`jit` must be True or False (or 'auto'), got {settings['jit']!r}")

    if fallback not in ("auto", None):
        raise InputError(f"`fallback` must be 'auto' or None, got {fallback!r}")
    if fallback_budget is not None and not (_is_number(fallback_budget) and fallback_budget >= 0
                                            and math.isfinite(fallback_budget)):
        raise InputError(f"`fallback_budget` must be None or a non-negative number of seconds, got {fallback_budget!r}")
    if fallback_max_steps is not None and (isinstance(fallback_max_steps, bool)
                                           or not isinstance(fallback_max_steps, (int, np.integer))
                                           or fallback_max_steps < 1):
        raise InputError(f"`fallback_max_steps` must be a positive integer, got {fallback_max_steps!r}")
    integrator = settings["integrator"]
    if integrator is None:
        # The thesis's method has its own RK4; a given step is an RK4 step unless said otherwise.
        rk4 = name == "kalnins-lestingi" or settings["step"] is not None or accuracy >= RK8_BELOW
        integrator = "rk4" if rk4 else "rk8"
    attempt = dict(segments=settings["segments"], integrator=integrator, step=settings["step"],
                   rtol=settings["rtol"], atol=settings["atol"], jit=settings["jit"] if settings["jit"] == "auto" else bool(settings["jit"]), tol=tol, accuracy=accuracy,
                   max_iter=max_iter, verbose=verbose, estimate_error=estimate_error, method_options=method_options,
                   deadline=deadline,
                   h_omega=_first_h_omega(bvp, integrator, settings["step"], accuracy, estimate_error))
    solution = _solve_once(bvp, name, settings["guess"], started=started, **attempt)
    # The fallback's limits cover its steps together: every run of the fallback in this solve (the
    # retry with rk4, a refined step solved afresh) gets the seconds and continuation steps that
    # the earlier ones left.
    used = {"seconds": 0.0, "steps": 0}

    def run_fallback_within_budget(first, tried, share=1.0):
        """The fallback within what the earlier runs left: of the steps, at most ``share`` of the
        whole (the eighth-order run leaves half to the rk4 retry after it)."""
        from ..fallback import MAX_STEPS, run_fallback

        budget = None if fallback_budget is None else max(0.0, float(fallback_budget) - used["seconds"])
        total = MAX_STEPS if fallback_max_steps is None else int(fallback_max_steps)
        steps = min(total - used["steps"], math.ceil(share * total))
        begun = time.perf_counter()
        try:
            found = run_fallback(bvp, first, tried, settings["guess"], budget=budget, max_steps=max(0, steps),
                                 started=started, solve_once=_solve_once)
        finally:
            used["seconds"] += time.perf_counter() - begun
        used["steps"] += found.stats.get("fallback_steps", 0)
        return found

    if not solution.discretely_solved and fallback == "auto" and name == "newton" and not expired(deadline):
        retry = settings["integrator"] is None and integrator == "rk8"
        # A continuation that loses its way at rk8's long step (the thesis's table12-comb4-a: 925 folds
        # in 20 000 steps) must not leave the rk4 retry, which solves it in 1 028, no steps at all.
        solution = run_fallback_within_budget(solution, attempt, share=0.5 if retry else 1.0)
        if not solution.discretely_solved and retry and not expired(deadline):
            # The eighth-order step chosen for the accuracy is long: on large-amplitude nonlinear
            # solutions (the thesis's 3-DOF chains at 1e4 m/s) Newton and the continuation lose their
            # way where RK4's shorter default step keeps them; the error control then refines it.
            attempt = {**attempt, "integrator": "rk4",
                       "h_omega": _first_h_omega(bvp, "rk4", settings["step"], accuracy, estimate_error)}
            second = run_fallback_within_budget(_solve_once(bvp, name, settings["guess"], started=started, **attempt),
                                                attempt)
            if second.discretely_solved:
                second.message += " (the eighth-order default step did not solve it; solved with rk4)"
                solution = second
            else:
                solution.message += f" [retried with rk4: {second.status.value}]"
            solution.stats["fallback_steps"] = used["steps"]  # both runs' together
            if not solution.discretely_solved and second.stats.get("fallback_limit"):
                solution.stats["fallback_limit"] = second.stats["fallback_limit"]
    if estimate_error and solution.discretely_solved:
        fixed = {key for key in ("step", "rtol", "atol") if settings[key] is not None}
        if fallback == "auto" and name == "newton":
            def afresh(finer):
                """A solve from the caller's guess, fallback and all, at finer settings: the coarse
                solution may be a spurious one of the discrete equations with nothing near it."""
                first = _solve_once(bvp, name, settings["guess"], started=started, **finer)
                if first.discretely_solved:
                    return first
                return run_fallback_within_budget(first, finer)
        else:
            afresh = None
        solution = _refine_to_accuracy(bvp, name, solution, attempt, fixed, started, afresh)
    if deadline is not None:
        report_solve(solution, time_limit)
    if verbose:
        import sys

        if solution.stats.get("jit_auto_note"):
            print(f"{name}: {solution.stats['jit_auto_note']}", file=sys.stderr)
        print(f"{name}: {solution.status.value}: {solution.message}", file=sys.stderr)
        growth = solution.stats.get("log10_growth")
        if growth is not None:
            print(f"{name}: finite-time growth over [{bvp.a:g}, {bvp.b:g}] s: 1e{growth:.1f} (largest singular value "
                  "of the segments' sensitivity product)", file=sys.stderr)
    if throw and not solution.success:
        raise SolveError(solution)
    return solution


def check_max_iter(max_iter, name: str = "max_iter") -> int:
    """``max_iter`` validated: a positive integer, at most :data:`MAX_ITER`."""
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise InputError(f"`{name}` must be a positive integer, got {max_iter!r}")
    if max_iter > MAX_ITER:
        raise InputError(f"`{name}` must be at most {MAX_ITER}, got {max_iter}")
    return int(max_iter)


def check_accuracy(accuracy) -> float:
    """``accuracy`` validated: a number in [MIN_ACCURACY, 1)."""
    if not (_is_number(accuracy) and math.isfinite(accuracy) and 0 < accuracy < 1):
        raise InputError(f"`accuracy` must be a number between 0 and 1 (a relative error), got {accuracy!r}")
    if accuracy < MIN_ACCURACY:
        raise InputError(f"`accuracy` {accuracy:g} cannot be certified in double precision; expected at least "
                         f"{MIN_ACCURACY:g}")
    return float(accuracy)


def _refinement_record(solution: Solution, started: float) -> dict:
    stats = solution.stats
    return {"integrator": stats.get("integrator"), "segments": len(solution.t_nodes) - 1, "step": stats.get("step"),
            "rtol": stats.get("rtol"), "atol": stats.get("atol"), "status": solution.status.value,
            "error_estimate": stats.get("error_estimate"), "trusted": stats.get("error_trusted"),
            "observed_order": stats.get("observed_order"), "seconds": round(time.perf_counter() - started, 4)}


def _refine_to_accuracy(bvp, name, solution: Solution, attempt: dict, fixed: set, started: float,
                        afresh=None) -> Solution:
    """Refine the step (CVODES: the tolerances) from the last solution until the trusted estimate
    meets the accuracy, or say what stops it.  ``afresh(settings)``, where given, solves anew at the
    finer settings when starting from the last solution does not."""
    accuracy = attempt["accuracy"]
    first = solution
    history = [_refinement_record(solution, started)]
    limit = before = None
    stalled = False  # the last refinement did not halve the estimate
    while solution.status is Status.ACCURACY_NOT_REACHED:
        if expired(attempt["deadline"]):
            limit = TIME_LIMIT_REACHED
            break
        stats = solution.stats
        error, floor = stats.get("error_estimate"), stats.get("rounding_floor")
        integrator = stats.get("integrator")
        if name == "scipy":
            limit = ("scipy's collocation is judged at casbvp's nodes, and a finer judge does not change it: "
                     "tighten `scipy_tol`")
            break
        if (integrator == "cvodes" and fixed & {"rtol", "atol"}) or (integrator != "cvodes" and "step" in fixed):
            what = "`rtol` and `atol`" if integrator == "cvodes" else "`step`"
            limit = f"{what} fixed by the caller (leave {what} free to let casbvp refine it)"
            break
        if len(history) > MAX_REFINEMENTS:
            limit = f"{MAX_REFINEMENTS} refinements did not reach the accuracy"
            break
        # Rounding limits only where the estimate is down at its level; above it, refining still helps.
        if floor is not None and error is not None and floor > 0.5 * accuracy and error <= 10.0 * floor:
            tighter = _tighter_tol(solution, attempt["tol"], accuracy)
            if tighter is None:
                limit = (f"rounding: the conditioning {solution.conditioning:.2g} times what the discrete equations "
                         f"can be solved to gives errors of about {floor:.1e}; the answer is not determined to the "
                         "accuracy asked")
                break
            # The discrete equations are solved further at the same discretization.
            attempt = {**attempt, "tol": tighter}
            settings = _current_discretization(solution)
        else:
            decreased = before is None or error is None or not math.isfinite(before) or error < 0.5 * before
            if not decreased and stalled:
                limit = ("the estimate does not decrease as the step is refined: the problem may have no "
                         "solution, one that blows up inside the interval, or one its conditions do not determine")
                break
            # One refinement that does not halve the estimate may be short of the asymptotic range
            # (table1-mu300, van der Pol over 100 s: the true error 1.03e-8 at rk8's step 0.088 and
            # 8.8e-9 at 0.055, then 2.9e-10 at 0.034): the next one at least halves the step, and a
            # second such refinement in a row is the verdict.
            stalled = not decreased
            settings = refined_settings(solution._flow, error if error is not None else math.inf, accuracy,
                                        at_most=0.5 if stalled else 0.7)
            if settings is None:
                limit = "the step limit: a finer step would exceed the total number of steps allowed"
                break
            before = error  # what the next, finer discretization must improve on
        finer = {**attempt, "segments": len(solution.t_nodes) - 1, **settings}
        try:
            candidate = _solve_once(bvp, name, solution, started=started, **finer)
        except InputError as err:  # a refined step beyond a limit that is checked when the flow is built
            limit = f"the step limit: {err}"
            break
        if not candidate.discretely_solved and afresh is not None:
            history.append(_refinement_record(candidate, started))
            candidate = afresh(finer)
            candidate.stats["solved_afresh"] = candidate.discretely_solved
        history.append(_refinement_record(candidate, started))
        if not candidate.discretely_solved:
            if expired(attempt["deadline"]):  # the finer solve was stopped, not refuted
                limit = TIME_LIMIT_REACHED
                break
            limit = (f"the finer discretization ({_describe_settings(settings)}) did not solve: "
                     f"{candidate.status.value}")
            if error is None or not error < LARGE_ERROR:
                shown = "none" if error is None else f"{error:.2g}"
                limit += (f", from an estimate of {shown}: the solution moves with the step, so the problem may "
                          "have no solution, one that blows up inside the interval, or one its conditions do not "
                          "determine")
            break
        solution = candidate
    if solution is not first:
        # How the first solution was found stays with the refined one (it started from there).
        for key in ("fallback", "fallback_steps", "fallback_limit", "settings_changed"):
            if key in first.stats:
                solution.stats[key] = first.stats[key]
        how = first.message.rfind("(direct newton failed")
        if how >= 0:
            solution.message += "; refined from the first solution " + first.message[how:]
    solution.stats["refinements"] = history
    solution.stats["accuracy_limit"] = limit
    if limit is not None:
        solution.message += f"; limited by {limit}"
    return solution


def _tighter_tol(solution: Solution, tol: float, accuracy: float) -> float | None:
    """A tolerance on the discrete equations that makes the conditioning times the residual small
    against the accuracy, or None where rounding itself (not the residual) is the floor."""
    conditioning = solution.conditioning
    if not math.isfinite(conditioning) or rounding_floor(conditioning, 0.0, solution._flow) > 0.25 * accuracy:
        return None
    # The residual's share of the floor falls with it: aim it at a tenth of the accuracy.
    share = max(solution.stats["rounding_floor"] - rounding_floor(conditioning, 0.0, solution._flow), 1e-300)
    tighter = max(TIGHTEST_TOL, solution.max_residual * min(0.5, 0.1 * accuracy / share))
    return tighter if tighter < 0.5 * min(tol, solution.max_residual) else None


def _current_discretization(solution: Solution) -> dict:
    """The step (or CVODES tolerances) the solution was computed with, to solve again at it."""
    stats = solution.stats
    if stats.get("integrator") == "cvodes":
        return {"rtol": stats["rtol"], "atol": stats["atol"]}
    return {"step": stats["step"]}


# Tolerances on the discrete equations below this are rounding themselves.
TIGHTEST_TOL = 1e-14
# An estimated relative error this large is no discretization error of a solution that exists.
LARGE_ERROR = 0.01


def _describe_settings(settings: dict) -> str:
    return ", ".join(f"{key} {value:.3g}" for key, value in settings.items())


# Above this many states the linearization's eigenvalues cost more than the solve they would save.
FIRST_STEP_MAX_STATES = 64


def _first_h_omega(bvp, integrator, step, accuracy, estimate_error) -> float | None:
    """The first step's h·ω_max when the error control picks the step (see accuracy.first_h_omega)."""
    if step is not None or not estimate_error or bvp.n_states > FIRST_STEP_MAX_STATES:
        return None
    eigenvalues = bvp.start_eigenvalues()
    if eigenvalues is None:
        return None  # said where the step is chosen
    return first_h_omega(integrator, accuracy, eigenvalues, bvp.b - bvp.a)


def _solve_once(bvp, name, guess, *, segments, integrator, step, rtol, atol, jit, tol, accuracy, max_iter, verbose,
                estimate_error, method_options, started=None, deadline=None, h_omega=None) -> Solution:
    """One solve with fixed settings (no fallback); ``h_omega`` sets the step where none is given."""
    started = time.perf_counter() if started is None else started
    tr = Transcription(bvp, segments=segments, integrator=integrator, step=step, rtol=rtol, atol=atol, jit=jit,
                       h_omega=h_omega)
    z0 = tr.initial(guess)
    build_done = time.perf_counter()
    lazy_before = tr.flow.build_seconds
    result = METHODS[name](tr, z0, tol=tol, max_iter=max_iter, verbose=verbose, deadline=deadline, **method_options)
    solve_done = time.perf_counter()
    # The flow's CasADi graphs are built on first use, inside the method: count that as building.
    lazy = tr.flow.build_seconds - lazy_before
    build_done += lazy
    return _make_solution(tr, result, name, tol, started, build_done, solve_done, estimate_error, accuracy)


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


_SHARED = {"tr", "z0", "tol", "max_iter", "verbose", "deadline"}


@functools.lru_cache(maxsize=None)  # a method's signature does not change; inspect is slow per solve
def _accepted_options(name: str) -> tuple[str, ...] | None:
    """Keyword options of a method (None when it takes any)."""
    parameters = inspect.signature(METHODS[name]).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return None
    return tuple(key for key in parameters if key not in _SHARED)


def _check_method_options(name: str, options: dict) -> None:
    """Options a method does not take are bad input, said before any work is done."""
    accepted = _accepted_options(name)
    if accepted is None:
        return
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise InputError(f"unknown option(s) {unknown} for method {name!r}; it takes: {', '.join(accepted) or '(none)'}")


def _make_solution(tr, result, method, tol, started, build_done, solve_done, estimate_error=True,
                   accuracy=DEFAULT_ACCURACY) -> Solution:
    check = verify(tr, result.z)
    status = result.status
    if status is Status.SOLVED and not check["finite"]:
        status = Status.NON_FINITE
    elif status is Status.SOLVED and check["max"] > tol:
        status = Status.RESIDUAL_ABOVE_TOL
    cond, error, growth, floor = math.inf, None, None, None
    Y, pu = tr.unpack(result.z)
    if check["finite"] and np.all(np.isfinite(result.z)):
        # Newton's factors are from its last iterate, which a converged solve barely moved from.
        reuse = status is Status.SOLVED and result.lu is not None and getattr(result, "J", None) is not None
        lu, J = (result.lu, result.J) if reuse else factorize(tr, result.z, with_jacobian=True)
        if J is not None:
            growth = finite_time_growth(segment_blocks(tr, J))
        if lu is not None:
            scale = state_scales(tr, Y, tr.q_of(pu))
            cond = conditioning(tr, result.z, lu=lu, scale=scale)
            if estimate_error and status is Status.SOLVED:
                error = estimate(tr, result.z, lu, accuracy, scale)
                floor = rounding_floor(cond, residual_error(tr, result.z, lu, scale), tr.flow)
                if not (error["trusted"] and SAFETY * error["max"] <= accuracy):
                    status = Status.ACCURACY_NOT_REACHED
                else:
                    determined = conditioning_converges(tr, result.z, cond, scale)
                    error["coarse_conditioning"] = determined["coarse"]
                    if not determined["agrees"]:
                        status = Status.ACCURACY_NOT_REACHED
                        error["trusted"] = False
                        error["reason"] = (f"the conditioning is {cond:.3g} with this step and {determined['coarse']:.3g} "
                                           "with twice the step: it does not converge, so the conditions do not "
                                           "determine the solution (or the step is far too coarse)")
                    elif floor > 0.5 * accuracy:
                        status = Status.ACCURACY_NOT_REACHED
                        error["trusted"] = False
                        error["reason"] = (f"the conditioning {cond:.3g} times the residual reached allows errors of "
                                           f"{floor:.1e}, more than the accuracy")
        elif estimate_error and status is Status.SOLVED:
            status = Status.ACCURACY_NOT_REACHED  # a singular Jacobian at the solution determines nothing
    bvp = tr.bvp
    params = dict(bvp.params)
    unknowns = {name: float(value) for name, value in zip(bvp.unknowns, pu)}
    params.update(unknowns)
    message = f"{status.value}: max scaled residual {check['max']:.3e} (tol {tol:g})"
    if error is not None:
        trust = "" if error["trusted"] else f", not trusted: {error['reason']}"
        message += (f"; estimated error {error['max']:.1e} (accuracy {accuracy:g}; relative to each state's largest "
                    f"value{trust})")
    elif status is Status.ACCURACY_NOT_REACHED:
        message += "; the shooting Jacobian is singular at the solution: the conditions do not determine it"
    message += f"; {status.advice}"
    if result.detail:
        message += f" [{result.detail}]"
    notes = [note for note in (tr.step_note, tr.jit_note) if note]
    if notes:
        message += " (" + "; ".join(notes) + ")"
    flow = tr.flow
    stats = {
        "iterations": result.iterations,
        "residual_evaluations": tr.n_residual_evaluations,
        "jacobian_evaluations": tr.n_jacobian_evaluations,
        "build_seconds": build_done - started,
        "compile_seconds": tr.compile_report["seconds"] if tr.compile_report else 0.0,
        "compiled": bool(tr.compile_report and tr.compile_report["compiled"]),
        # When this solve compiled (a library from the cache says none): the C compiler's flags and
        # its share of compile_seconds (the rest is CasADi's code generation).
        "compile_flags": tr.compile_report.get("flags") if tr.compile_report else None,
        "compile_c_seconds": tr.compile_report.get("c_seconds") if tr.compile_report else None,
        "jit": tr.compile_report is not None,
        # Why jit="auto" left the flow map interpreted, where it tried (verbose output says it).
        "jit_auto_note": tr.jit_auto_note,
        "solve_seconds": solve_done - build_done,
        "wall_time": time.perf_counter() - started,
        **flow.describe(),
        "notes": notes,
        "error_estimate": error["max"] if error else None,
        "error_trusted": error["trusted"] if error else None,
        "observed_order": error["observed_order"] if error else None,
        "error_per_state": dict(zip(bvp.model.states, map(float, error["per_state"]))) if error else None,
        "error_per_unknown": dict(zip(bvp.unknowns, map(float, error["per_unknown"]))) if error else None,
        "accuracy": accuracy if estimate_error else None,
        "rounding_floor": floor,
        "log10_growth": growth,
        "log": result.log,
    }
    if hasattr(result, "backend"):
        stats["backend"] = result.backend
    return Solution(model=bvp.model, flow=flow, q=tr.q_of(pu), t_nodes=tr.t_nodes, y_nodes=Y, params=params,
                    unknowns=unknowns, status=status, message=message, method=method,
                    residuals=check, tol=tol, stats=stats, conditioning=cond, bvp=bvp,
                    interpolant=getattr(result, "interpolant", None))


def simulate(model, y0, t_span, *, params=None, inputs=None, integrator: str = "rk4", step: float | None = None,
             rtol: float | None = None, atol: float | None = None, segments: int | None = None,
             jit: bool = False, title: str | None = None, source: str | None = None,
             time_limit: float | None = None) -> Solution:
    """Integrate the initial value problem ``y(t_span[0]) = y0`` with the same models and integrators.

    Returns a Solution whose nodes are the segment ends; ``sol(t)`` re-integrates from them.
    ``success`` means the trajectory stayed finite.  ``source``, the problem file the model came
    from, is named in error messages.  ``time_limit`` (seconds) is checked between segments: the
    status is then ``TIME_LIMIT``, the nodes computed are kept and the others are NaN.
    """
    from ..bc import LinearBC

    started = time.perf_counter()
    deadline = deadline_of(time_limit, None, started)
    y0 = np.asarray(y0, dtype=float).reshape(-1)
    if y0.shape != (model.n_states,):
        raise InputError(f"`y0` must have {model.n_states} entries (one per state), got {y0.size}")
    if not np.all(np.isfinite(y0)):
        raise InputError("`y0` must be finite")
    # An IVP is the BVP with A = I, B = 0, C = y0; this reuses its validation and default segments.
    bvp = BVP(model, t_span, LinearBC(np.eye(model.n_states), np.zeros((model.n_states,) * 2), y0),
              params=params, inputs=inputs, title=title or f"{model.name}: initial value problem", source=source)
    if segments is None:
        segments = default_segments(bvp)
    tr = Transcription(bvp, segments=segments, integrator=integrator, step=step, rtol=rtol, atol=atol, jit=jit)
    build_done = time.perf_counter()
    Y, stopped = simulate_nodes_until(tr.flow, y0, tr.q_base, deadline)
    done = time.perf_counter()
    finite = bool(np.all(np.isfinite(Y)))
    status = Status.SIMULATED if finite else Status.NON_FINITE if stopped is None else Status.TIME_LIMIT
    message = f"{status.value}: {status.advice}"
    if stopped is not None:
        message = (f"{status.value}: integrated up to t = {tr.t_nodes[stopped - 1]:g}, where {describe(time_limit)} "
                   "stopped it; the nodes up to there are kept, the later ones are NaN")
    elif not finite:
        bad = int(np.argmax(~np.all(np.isfinite(Y), axis=0)))
        message += f" (first non-finite node at t = {tr.t_nodes[bad]:g})"
    stats = {"iterations": 0, "build_seconds": build_done - started, "solve_seconds": done - build_done,
             "wall_time": done - started, **tr.flow.describe(), "time_limit": time_limit,
             "time_limit_reached": stopped is not None}
    residuals = verify(tr, tr.pack(Y, np.zeros(0)))
    return Solution(model=model, flow=tr.flow, q=tr.q_base, t_nodes=tr.t_nodes, y_nodes=Y, params=dict(bvp.params),
                    unknowns={}, status=status, message=message, method="simulate", residuals=residuals, tol=0.0,
                    stats=stats, conditioning=math.nan, bvp=None, title=bvp.title)
