"""Wall-time limits (``time_limit=`` in the API, ``--time-limit`` on the command line).

A limit of so many seconds becomes a *deadline*, a ``time.perf_counter()`` value -- the form
continuation's ``deadline`` and the fallback's budget already take -- that work compares with the
clock only at its safe points: between Newton (or IPOPT, Kalnins-Lestingi) iterations, between
refinements of the step, fallback steps and continuation steps, between the methods of a
comparison, the probes of a bisection, the cases of a reproduction and the chunks of a sweep.
Work that finds its deadline passed stops there and keeps what it completed; the run reports the
limit and counts as failed.  Nothing is interrupted in between (a CasADi build, one integrator
call), so a run can overrun its limit by one step.

Other processes get the deadline as a wall-clock time (:func:`wall` / :func:`local`): a
perf_counter value means nothing outside the process that read it.
"""

from __future__ import annotations

import math
import numbers
import time

from .errors import InputError

# What is left of a deadline that has passed, for a backend that takes its own wall-time limit
# (IPOPT's max_wall_time): it stops at its first check.  Not zero, which such options may refuse.
AT_ONCE = 1e-9


def check_time_limit(value, name: str = "time_limit") -> float | None:
    """``value`` validated: None (no limit) or a positive, finite number of seconds."""
    if value is None:
        return None
    if not (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value) and value > 0):
        raise InputError(f"`{name}` must be a positive number of seconds, got {value!r}")
    return float(value)


def deadline_of(time_limit, deadline: float | None = None, start: float | None = None) -> float | None:
    """The deadline of a call given ``time_limit`` (seconds from ``start``, default now; validated)
    and its caller's own ``deadline``, if any: the earlier of the two.  Messages name
    ``time_limit``, the limit the user gave, even where the caller's deadline is the one that applies."""
    return earliest(deadline, deadline_after(check_time_limit(time_limit), start))


def deadline_after(seconds: float | None, start: float | None = None) -> float | None:
    """The deadline ``seconds`` after ``start`` (default now); None without a limit."""
    if seconds is None:
        return None
    return (time.perf_counter() if start is None else start) + seconds


def earliest(*deadlines) -> float | None:
    """The first of the deadlines given (None ones ignored); None when there is none."""
    given = [d for d in deadlines if d is not None]
    return min(given) if given else None


def expired(deadline: float | None) -> bool:
    """Whether the deadline has passed (never, without one): the test at a safe point."""
    return deadline is not None and time.perf_counter() > deadline


def left(deadline: float | None) -> float | None:
    """The seconds left before the deadline, for a backend's own wall-time option (at least
    :data:`AT_ONCE`); None without a deadline."""
    if deadline is None:
        return None
    return max(deadline - time.perf_counter(), AT_ONCE)


def wall(deadline: float | None) -> float | None:
    """The deadline as a ``time.time()`` value, to hand to another process."""
    if deadline is None:
        return None
    return time.time() + (deadline - time.perf_counter())


def local(wall_deadline: float | None) -> float | None:
    """A ``time.time()`` deadline from another process as this process's perf_counter value."""
    if wall_deadline is None:
        return None
    return time.perf_counter() + (wall_deadline - time.time())


def describe(seconds: float | None) -> str:
    """How messages name the limit (a limit given as a deadline has no length of its own)."""
    return "the time limit" if seconds is None else f"the time limit of {seconds:g} s"


# The refinement's limit (``stats["accuracy_limit"]``) when the deadline stopped it.
TIME_LIMIT_REACHED = "the time limit"


def report_solve(solution, seconds: float | None) -> None:
    """Say on a solve's Solution whether its time limit (of ``seconds``, when given as a length)
    stopped it, and how.

    A limit that stopped the iterations leaves their status ``TIME_LIMIT``; one that stopped the
    fallback before it found a solution makes it ``TIME_LIMIT`` (the direct solve's outcome stays in
    the message); one that stopped the error control leaves ``ACCURACY_NOT_REACHED``, whose
    discrete equations hold.  ``stats["time_limit"]`` and ``stats["time_limit_reached"]`` record it.
    """
    from .solution import Status

    stats = solution.stats
    fallback = stats.get("fallback_limit") == "time_limit"
    reached = (solution.status is Status.TIME_LIMIT or fallback
               or stats.get("accuracy_limit") == TIME_LIMIT_REACHED)
    stats["time_limit"] = seconds
    stats["time_limit_reached"] = bool(reached and not solution.success)
    if not stats["time_limit_reached"]:
        return
    if solution.status is not Status.TIME_LIMIT and not solution.discretely_solved:
        solution.message = (f"{Status.TIME_LIMIT.value}: the fallback was stopped before it found a solution; "
                            f"{Status.TIME_LIMIT.advice}. The direct solve: {solution.message}")
        solution.status = Status.TIME_LIMIT
    if stats.get("accuracy_limit") == TIME_LIMIT_REACHED:
        if seconds is not None:
            solution.message += f" of {seconds:g} s"  # the message ends "limited by the time limit"
    else:
        solution.message += f" (stopped by {describe(seconds)})"
