"""Methods for BVPs and the one entry point :func:`solve`; plus :func:`simulate` for IVPs."""

from __future__ import annotations

import functools
import inspect
import math
import numbers
import time

import numpy as np

from ..errors import InputError, SolveError
from ..problem import BVP
from ..solution import Solution, Status
from .ipopt import ipopt
from .kalnins import kalnins_lestingi
from .newton import newton
from .scipy_bvp import scipy_bvp
from ..stability import finite_time_growth
from .shooting import (Transcription, conditioning, default_segments, discretization_error, factorize, segment_blocks,
                       simulate_nodes, verify)

# Scaled residuals are relative quantities: below a few ulps no method can reach them.
MIN_TOL = 1e-15

# Names used by the CLI and problem files -> implementations.
METHODS = {"newton": newton, "ipopt": ipopt, "kalnins-lestingi": kalnins_lestingi, "scipy": scipy_bvp}

_SOLVE_DEFAULTS = {"method": "newton", "segments": None, "integrator": "rk4", "step": None, "rtol": None,
                   "atol": None, "tol": 1e-9, "max_iter": 50, "guess": None, "jit": False}


def solve(bvp: BVP, method: str | None = None, *, segments: int | None = None, integrator: str | None = None,
          step: float | None = None, rtol: float | None = None, atol: float | None = None, tol: float | None = None,
          max_iter: int | None = None, guess=None, jit: bool | None = None, throw: bool = True, verbose: int = 0,
          estimate_error: bool = True, fallback: str | None = "auto", fallback_budget: float | None = None,
          fallback_max_steps: int | None = None, **method_options) -> Solution:
    """Solve a BVP by multiple shooting.

    Keywords left at ``None`` take the BVP's ``solver_options`` (a problem file's ``[solver]``
    section) and otherwise the defaults: ``method="newton"``, ``integrator="rk4"``,
    ``tol=1e-9``, ``max_iter=50``, segments and step chosen from the model's linearization.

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
        faster choice at tight accuracy); CVODES (adaptive); Gauss-Legendre collocation.
    step : float, optional
        Fixed step (s) of rk4 / rk8 / element length of collocation; by default h·ω_max ≤ 0.1
        (rk8: 0.5).
    rtol, atol : float, optional
        CVODES tolerances (default 1e-10).
    tol : float
        casbvp's success tolerance on every scaled defect and condition row.
    max_iter : int
    guess : None, "zeros", "simulate", ("simulate", free), number, array, callable or Solution
    jit : bool
        Generate C for the rk4 / rk8 flow map, compile it and cache the library on disk.
    throw : bool
        Raise :class:`SolveError` (carrying the Solution) when not solved.
    estimate_error : bool
        Estimate the discretization error of a solved BVP with a flow map about 16x more accurate
        (one more sweep); ``sol.error_estimate``.  The residual check says the discrete equations
        hold; this says how close their solution is to the ODE's.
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
        together (default 20000; each direct solve is bounded by ``max_iter``).
        ``stats["fallback_limit"]`` says which limit, if any, stopped the fallback: ``"steps"``
        or ``"time"``; ``stats["fallback_steps"]`` the continuation steps taken.
    **method_options
        Method-specific options, e.g. ``objective``, ``bounds``, ``ipopt_options`` for IPOPT.

    Returns
    -------
    Solution
    """
    started = time.perf_counter()
    if not isinstance(bvp, BVP):
        raise InputError(f"`bvp` must be a casbvp BVP, got {type(bvp).__name__}")
    given = {"method": method, "segments": segments, "integrator": integrator, "step": step, "rtol": rtol,
             "atol": atol, "tol": tol, "max_iter": max_iter, "guess": guess, "jit": jit}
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
    max_iter = settings["max_iter"]
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise InputError(f"`max_iter` must be a positive integer, got {max_iter!r}")

    for key in ("step", "rtol", "atol"):
        value = settings[key]
        if value is not None and not (_is_number(value) and value > 0 and math.isfinite(value)):
            raise InputError(f"`{key}` must be a positive number, got {value!r}")
    if not isinstance(settings["jit"], (bool, np.bool_)):
        raise InputError(f"`jit` must be True or False, got {settings['jit']!r}")

    if fallback not in ("auto", None):
        raise InputError(f"`fallback` must be 'auto' or None, got {fallback!r}")
    if fallback_budget is not None and not (_is_number(fallback_budget) and fallback_budget >= 0
                                            and math.isfinite(fallback_budget)):
        raise InputError(f"`fallback_budget` must be None or a non-negative number of seconds, got {fallback_budget!r}")
    if fallback_max_steps is not None and (isinstance(fallback_max_steps, bool)
                                           or not isinstance(fallback_max_steps, (int, np.integer))
                                           or fallback_max_steps < 1):
        raise InputError(f"`fallback_max_steps` must be a positive integer, got {fallback_max_steps!r}")
    attempt = dict(segments=settings["segments"], integrator=settings["integrator"], step=settings["step"],
                   rtol=settings["rtol"], atol=settings["atol"], jit=bool(settings["jit"]), tol=tol, max_iter=max_iter,
                   verbose=verbose, estimate_error=estimate_error, method_options=method_options)
    solution = _solve_once(bvp, name, settings["guess"], started=started, **attempt)
    if not solution.success and fallback == "auto" and name == "newton":
        from ..fallback import MAX_STEPS, run_fallback

        solution = run_fallback(bvp, solution, attempt, settings["guess"],
                                budget=None if fallback_budget is None else float(fallback_budget),
                                max_steps=MAX_STEPS if fallback_max_steps is None else int(fallback_max_steps),
                                started=started, solve_once=_solve_once)
    if verbose:
        import sys

        print(f"{name}: {solution.status.value}: {solution.message}", file=sys.stderr)
        growth = solution.stats.get("log10_growth")
        if growth is not None:
            print(f"{name}: finite-time growth over [{bvp.a:g}, {bvp.b:g}] s: 1e{growth:.1f} (largest singular value "
                  "of the segments' sensitivity product)", file=sys.stderr)
    if throw and not solution.success:
        raise SolveError(solution)
    return solution


def _solve_once(bvp, name, guess, *, segments, integrator, step, rtol, atol, jit, tol, max_iter, verbose,
                estimate_error, method_options, started=None) -> Solution:
    """One solve with fixed settings (no fallback)."""
    started = time.perf_counter() if started is None else started
    tr = Transcription(bvp, segments=segments, integrator=integrator, step=step, rtol=rtol, atol=atol, jit=jit)
    z0 = tr.initial(guess)
    build_done = time.perf_counter()
    lazy_before = tr.flow.build_seconds
    result = METHODS[name](tr, z0, tol=tol, max_iter=max_iter, verbose=verbose, **method_options)
    solve_done = time.perf_counter()
    # The flow's CasADi graphs are built on first use, inside the method: count that as building.
    lazy = tr.flow.build_seconds - lazy_before
    build_done += lazy
    return _make_solution(tr, result, name, tol, started, build_done, solve_done, estimate_error)


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


_SHARED = {"tr", "z0", "tol", "max_iter", "verbose"}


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


def _make_solution(tr, result, method, tol, started, build_done, solve_done, estimate_error=True) -> Solution:
    check = verify(tr, result.z)
    status = result.status
    if status is Status.SOLVED and not check["finite"]:
        status = Status.NON_FINITE
    elif status is Status.SOLVED and check["max"] > tol:
        status = Status.RESIDUAL_ABOVE_TOL
    cond, error, growth = math.inf, None, None
    if check["finite"] and np.all(np.isfinite(result.z)):
        # Newton's factors are from its last iterate, which a converged solve barely moved from.
        reuse = status is Status.SOLVED and result.lu is not None and getattr(result, "J", None) is not None
        lu, J = (result.lu, result.J) if reuse else factorize(tr, result.z, with_jacobian=True)
        if J is not None:
            growth = finite_time_growth(segment_blocks(tr, J))
        if lu is not None:
            cond = conditioning(tr, result.z, lu=lu)
            if estimate_error and status is Status.SOLVED:
                error = discretization_error(tr, result.z, lu)
    Y, pu = tr.unpack(result.z)
    bvp = tr.bvp
    params = dict(bvp.params)
    unknowns = {name: float(value) for name, value in zip(bvp.unknowns, pu)}
    params.update(unknowns)
    message = f"{status.value}: max scaled residual {check['max']:.3e} (tol {tol:g}); {status.advice}"
    if error is not None:
        message += (f"; estimated discretization error {error['max']:.1e} (relative to each state's largest value;"
                    " a smaller step or tighter tolerances reduce it)")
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
        "solve_seconds": solve_done - build_done,
        "wall_time": time.perf_counter() - started,
        **flow.describe(),
        "notes": notes,
        "error_estimate": error["max"] if error else None,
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
             jit: bool = False, title: str | None = None) -> Solution:
    """Integrate the initial value problem ``y(t_span[0]) = y0`` with the same models and integrators.

    Returns a Solution whose nodes are the segment ends; ``sol(t)`` re-integrates from them.
    ``success`` means the trajectory stayed finite.
    """
    from ..bc import LinearBC

    started = time.perf_counter()
    y0 = np.asarray(y0, dtype=float).reshape(-1)
    if y0.shape != (model.n_states,):
        raise InputError(f"`y0` must have {model.n_states} entries (one per state), got {y0.size}")
    if not np.all(np.isfinite(y0)):
        raise InputError("`y0` must be finite")
    # An IVP is the BVP with A = I, B = 0, C = y0; this reuses its validation and default segments.
    bvp = BVP(model, t_span, LinearBC(np.eye(model.n_states), np.zeros((model.n_states,) * 2), y0),
              params=params, inputs=inputs, title=title or f"{model.name}: initial value problem")
    if segments is None:
        segments = default_segments(bvp)
    tr = Transcription(bvp, segments=segments, integrator=integrator, step=step, rtol=rtol, atol=atol, jit=jit)
    build_done = time.perf_counter()
    Y = simulate_nodes(tr.flow, y0, tr.q_base)
    done = time.perf_counter()
    finite = bool(np.all(np.isfinite(Y)))
    status = Status.SIMULATED if finite else Status.NON_FINITE
    message = f"{status.value}: {status.advice}"
    if not finite:
        bad = int(np.argmax(~np.all(np.isfinite(Y), axis=0)))
        message += f" (first non-finite node at t = {tr.t_nodes[bad]:g})"
    stats = {"iterations": 0, "build_seconds": build_done - started, "solve_seconds": done - build_done,
             "wall_time": done - started, **tr.flow.describe()}
    residuals = verify(tr, tr.pack(Y, np.zeros(0)))
    return Solution(model=model, flow=tr.flow, q=tr.q_base, t_nodes=tr.t_nodes, y_nodes=Y, params=dict(bvp.params),
                    unknowns={}, status=status, message=message, method="simulate", residuals=residuals, tol=0.0,
                    stats=stats, conditioning=math.nan, bvp=None, title=bvp.title)
