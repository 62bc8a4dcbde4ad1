"""What :func:`casbvp.solve` tries when the direct Newton solve fails (``fallback="auto"``).

In order, each within what is left of the budget -- counted in work, ``max_steps`` continuation
steps for all continuations together (each direct solve is bounded by its own ``max_iter``), so the
same problem gets the same verdict on a slow machine, only later; a wall-clock limit in seconds
applies only when the caller sets one:

1. more segments: four times as many, and at least the default count from the linearization
   (shorter segments keep the sensitivities moderate);
2. a simulated guess (the IVP from y(a) completed by zeros in the free states);
3. pseudo-arclength continuation (on at least the default number of segments, then on four times as
   many) in the conditions' values, C → s·C from s = 0 -- valid where
   y ≡ 0 solves the s = 0 problem: an autonomous model with f(0) = 0 (an equilibrium at the
   origin, zero inputs); where casbvp picks the step, every point of the path is kept within
   ``PATH_ACCURACY`` of the ODE's solutions (the step refined and coarsened along it);
4. pseudo-arclength continuation in the nonlinear terms, from the linear problem at s = 0.

A continuation that reaches s = 1 hands its last point to a final direct solve of the original
BVP, so the result is verified exactly like any other solve.  For an odd model (f(-y) = -f(y), as
every chain of springs, dampers and self-excited forces) with linear conditions, s = -1 is as good:
its negated nodes solve s = 1.  Every step is recorded, and ``stats["fallback_limit"]`` says which
limit, if any, stopped the fallback before it had tried every step: ``"steps"`` (the continuation
step budget), ``"time"`` (the fallback's own wall-clock budget) or ``"time_limit"`` (the solve's
time limit, ``attempt["deadline"]``).
"""

from __future__ import annotations

import math
import sys
import time

import casadi as ca
import numpy as np

from ._time_limit import earliest, expired
from .errors import InputError
from .solvers.shooting import MAX_SEGMENTS, default_segments


def _applicable_bc_homotopy(bvp) -> str | None:
    """None when continuation from C = 0 applies, else why not."""
    model = bvp.model
    if ca.depends_on(model.f, model.t):
        return "the model depends on t"
    f0 = np.array(model.rhs_function(bvp.a, np.zeros(model.n_states), bvp.param_vector, bvp.input_vector)).reshape(-1)
    if not np.all(np.abs(f0) <= 1e-14):
        return "y ≡ 0 is not an equilibrium (f(0) ≠ 0): it does not solve the problem with C = 0"
    return None


def _odd(bvp) -> bool:
    """Whether f(t, -y) = -f(t, y) for the BVP's parameters (checked at random states)."""
    from .bc import LinearBC

    if not isinstance(bvp.bc, LinearBC) or np.any(bvp.input_vector != 0):
        return False
    rng = np.random.default_rng(0)
    model = bvp.model
    for _ in range(4):
        y = rng.normal(size=model.n_states) * 3.0
        f_plus = np.array(model.rhs_function(bvp.a, y, bvp.param_vector, bvp.input_vector)).reshape(-1)
        f_minus = np.array(model.rhs_function(bvp.a, -y, bvp.param_vector, bvp.input_vector)).reshape(-1)
        if not np.allclose(f_plus, -f_minus, rtol=1e-12, atol=1e-12 * (1.0 + np.abs(f_plus).max())):
            return False
    return True


def _applicable_nonlinear_homotopy(bvp) -> str | None:
    model = bvp.model
    if not ca.depends_on(ca.jacobian(model.f, model.y), model.y):
        return "the model is linear"
    return None


# Continuation steps (attempted, accepted or not) the fallback may take by default, all its
# continuations together.  The hardest bundled cases need 2775 (table10-set2-comb3-a) and 2728
# (table10-set2-comb3-b), table12-comb4-a with its 39 folds 1028; seven times the hardest leaves
# room for harder problems while bounding an unsolvable one (a few minutes of continuation).
MAX_STEPS = 20_000

# The error every point of a continuation path is kept within, where casbvp picks the step (see
# _continue): loose, since the path only leads to the final solve's guess, which is controlled to
# the requested accuracy.
PATH_ACCURACY = 1e-4
# At most this many times the first steps per segment on a path: the large 3-DOF solutions of the
# thesis need 9 (table12-comb4-a: 104 against 12), and a path to no solution (tests/test_accuracy.py)
# must not refine towards the total step limit at every point, as it did (minutes and gigabytes of
# flow maps); past it the discrete path alone is tried.
PATH_MAX_REFINEMENT = 16


def run_fallback(bvp, first, attempt: dict, guess, *, budget: float | None, max_steps: int, started: float,
                 solve_once):
    """The fallback steps in turn, until one solves; ``budget`` seconds (None: no wall-clock limit),
    the solve's own deadline (``attempt["deadline"]``) and ``max_steps`` continuation steps bound
    them together."""
    own = None if budget is None else time.perf_counter() + budget
    deadline = earliest(own, attempt.get("deadline"))
    M = len(first.t_nodes) - 1
    log = [{"step": "direct", "segments": M, "status": first.status.value,
            "seconds": round(time.perf_counter() - started, 3)}]
    verbose = attempt["verbose"]
    spent = {"steps": 0, "limit": None}

    def record(step, outcome, t0, **extra):
        entry = {"step": step, "status": outcome, "seconds": round(time.perf_counter() - t0, 3), **extra}
        log.append(entry)
        if verbose:
            print(f"fallback: {step}: {outcome}" + (f" ({extra['detail']})" if extra.get("detail") else ""),
                  file=sys.stderr)

    def keep_stats(solution):
        solution.stats["fallback"] = log
        changed = _settings_changed(first, solution, attempt)
        if changed:
            solution.stats["settings_changed"] = changed
        solution.stats["fallback_steps"] = spent["steps"]
        solution.stats["fallback_limit"] = spent["limit"]
        solution.stats["wall_time"] = time.perf_counter() - started

    def finish(solution, step):
        keep_stats(solution)
        solution.message += f" (direct newton failed: {first.status.value}; solved by the fallback step '{step}')"
        return solution

    def run(step, segments, guess_, discretization=None):
        t0 = time.perf_counter()
        # The fallback's own budget too, not only the solve's time limit, stops the solve's
        # iterations: a time limit kept to within one Newton iteration.
        options = {**attempt, "segments": segments, "deadline": deadline, **(discretization or {})}
        try:
            solution = solve_once(bvp, "newton", guess_, **options)
        except InputError as err:
            record(step, "not applicable", t0, detail=str(err))
            return None
        record(step, solution.status.value, t0, segments=segments)
        return solution if solution.discretely_solved else None

    def follow(param, not_applicable, segments, step):
        return _continue(bvp, param, not_applicable, attempt, segments, deadline, max_steps, spent, record, run, step)

    try:
        default = default_segments(bvp)
    except InputError:
        default = M
    more = min(MAX_SEGMENTS, max(4 * M, default))
    steady = max(M, default)
    steps = []
    if more > M:
        steps.append(("more segments", lambda: run("more segments", more, guess)))
    if not (isinstance(guess, str) and guess == "simulate"):
        steps.append(("simulated guess", lambda: run("simulated guess", M, "simulate")))
    steps.append(("continuation in the conditions' values",
                  lambda: follow("homotopy:bc", _applicable_bc_homotopy(bvp), steady,
                                 "continuation in the conditions' values")))
    if more > steady:
        # Shorter segments keep the large-amplitude solutions of a branch within the corrector's reach.
        steps.append((f"continuation in the conditions' values on {more} segments",
                      lambda: follow("homotopy:bc", _applicable_bc_homotopy(bvp), more,
                                     f"continuation in the conditions' values on {more} segments")))
    steps.append(("continuation in the nonlinear terms",
                  lambda: follow("homotopy:nonlinear", _applicable_nonlinear_homotopy(bvp), steady,
                                 "continuation in the nonlinear terms")))
    for step, action in steps:
        if expired(deadline):
            spent["limit"] = _time_limit_kind(attempt)
            detail = f"time limit of {budget:g} s used up" if spent["limit"] == "time" else "the time limit was reached"
            log.append({"step": step, "status": "skipped", "detail": detail})
            continue
        if step.startswith("continuation") and spent["steps"] >= max_steps:
            spent["limit"] = "steps"
            log.append({"step": step, "status": "skipped",
                        "detail": f"budget of {max_steps} continuation steps used up"})
            continue
        solution = action()
        if solution is not None:
            return finish(solution, step)
    keep_stats(first)
    tried = "; ".join(f"{e['step']}: {e['status']}" + (f" ({e['detail']})" if e.get("detail") else "") for e in log[1:])
    first.message += f" [fallback tried -- {tried}; the last iterate of the direct solve is kept]"
    return first


def _time_limit_kind(attempt) -> str:
    """Which wall-clock limit has passed: the solve's time limit ("time_limit") or else the
    fallback's own budget ("time")."""
    return "time_limit" if expired(attempt.get("deadline")) else "time"


def _settings_changed(first, solution, attempt) -> dict:
    """The discretization settings in which the returned solution differs from the direct solve's:
    a caller who asked for 40 segments must learn that the answer lives on 160."""
    changed = {}
    for key in ("segments", "step"):
        before, after = first.stats.get(key), solution.stats.get(key)
        if before is not None and after is not None and not math.isclose(before, after, rel_tol=1e-9):
            changed[key] = {"requested": attempt[key], "direct": before, "used": after}
    return changed


def _continue(bvp, param, not_applicable, attempt, M, deadline, max_steps, spent, record, run, step):
    from .continuation import continuation

    t0 = time.perf_counter()
    if not_applicable:
        record(step, "not applicable", t0, detail=not_applicable)
        return None
    # For an odd model (f(-y) = -f(y)) and linear conditions, (y, s) -> (-y, -s) maps the branch onto
    # itself: reaching s = -1 gives the solution -y, and the branch may wander to either side.
    symmetric = param == "homotopy:bc" and not bvp.unknowns and _odd(bvp)
    free = attempt["estimate_error"] and all(attempt[key] is None for key in ("step", "rtol", "atol"))

    def path(accuracy):
        return continuation(bvp, param, to=1.0, segments=M, integrator=attempt["integrator"], step=attempt["step"],
                            rtol=attempt["rtol"], atol=attempt["atol"], jit=attempt["jit"], tol=attempt["tol"],
                            max_steps=max_steps - spent["steps"], ds=0.01, deadline=deadline,
                            mirror=-1.0 if symmetric else None, window=(-1.5, 2.0) if not symmetric else (-1.5, 1.5),
                            accuracy=accuracy, estimate_error=accuracy is not None,
                            max_refinement=PATH_MAX_REFINEMENT if accuracy is not None else None)

    try:
        # A path to the guess of the final solve, which is error-controlled.  Where the step is
        # casbvp's to choose, the path's points are kept within PATH_ACCURACY of the ODE's solutions:
        # at a step too long for the large solutions on the way, the discrete branch is another
        # curve (table12-comb4-a: no end in 10 000 steps at rk8's first step; 39 folds and s = 1
        # in 1 165 steps when its points are kept to 1e-4), and where the solutions are smooth the
        # path lengthens the step beyond the final solve's.
        branch = path(max(attempt["accuracy"], PATH_ACCURACY) if free else None)
        if free and branch.attrs.get("limit") == "accuracy":
            # The estimate cannot be met somewhere on the way (a rounding floor, the step limit):
            # the discrete branch alone, as a path, may still reach s = 1.
            spent["steps"] += branch.attrs["steps"]
            branch = path(None)
    except InputError as err:
        record(step, "failed", t0, detail=str(err))
        return None
    spent["steps"] += branch.attrs["steps"]
    limit = branch.attrs.get("limit")
    if limit is not None:
        spent["limit"] = _time_limit_kind(attempt) if limit == "time" else limit
    folds = sum(1 for e in branch.attrs["events"] if e["kind"] == "fold")
    if branch.attrs["stop"] not in ("target reached", "mirror target reached"):
        record(step, "failed", t0, detail=f"{branch.attrs['stop']} after {len(branch)} points, {folds} fold(s)",
               points=len(branch), continuation_steps=branch.attrs["steps"])
        return None
    mirrored = branch.attrs["stop"] == "mirror target reached"
    record(step, "branch reached s = -1 (the mirror image of s = 1)" if mirrored else "branch reached s = 1", t0,
           points=len(branch), folds=folds, continuation_steps=branch.attrs["steps"])
    nodes = -branch.attrs["last_nodes"] if mirrored else branch.attrs["last_nodes"]
    unknowns = branch.attrs["last_unknowns"]
    guess = _NodeGuess(nodes, unknowns)
    # At the step the path ended on, where its last point is a solution (the first step may be far
    # too long for it: table12-comb4-b's is, whose final solve there gave non-finite values); the
    # error control goes on from there.
    controlled = branch.attrs.get("accuracy") is not None
    return run(f"{step}: final solve", M, guess, branch.attrs.get("last_discretization") if controlled else None)


class _NodeGuess:
    """A guess that carries node states and unknown parameters (what a Solution gives a solve)."""

    def __init__(self, nodes, unknowns):
        self.y_nodes = np.asarray(nodes, dtype=float)
        self.params = dict(unknowns)

    def __call__(self, t):
        return self.y_nodes
