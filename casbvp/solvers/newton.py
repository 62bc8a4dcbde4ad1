"""Globalized Newton on the multiple-shooting residual.

Damping follows Deuflhard's natural monotonicity test (the error-oriented globalization used by
multiple-shooting codes such as MUSN and BOUNDSCO): a trial step ``z + λ·Δz`` is accepted when the
simplified Newton correction ``Δz̄ = -J(z)^{-1} r(z + λΔz)`` is smaller than ``(1 - λ/4)·Δz`` in
the scaled norm; otherwise λ is reduced using the estimate of the nonlinearity.  The test is
affine invariant, so badly scaled condition rows do not distort it, and it costs one back-solve
with the LU factors already at hand.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field

import numpy as np

from .._linear import all_finite, factor
from .._time_limit import expired
from ..solution import Status


@dataclass
class NewtonResult:
    z: np.ndarray
    status: Status
    iterations: int
    detail: str = ""
    log: list = field(default_factory=list)
    lu: object = None
    J: object = None


def _norm(x: np.ndarray, scale: np.ndarray) -> float:
    with np.errstate(over="ignore"):  # a diverging trial step is inf, which the tests handle
        return float(np.sqrt(np.mean((x / scale) ** 2)))


# Quasi-Newton steps reuse the last Jacobian's factors (with Broyden updates) while that pays: one
# Jacobian costs about as many residual sweeps as it has sensitivity columns plus the state, and
# the observed contraction must predict convergence in at most half that many residual-only steps.
# Below this cost, a full step's residual is evaluated with the next Jacobian (one sweep for both),
# unless the contraction predicts that the factors at hand finish the solve in that many steps.
QUASI_NEWTON_MIN_COST = 8
QUASI_NEWTON_MAX_CONTRACTION = 0.5  # Deuflhard's bound for the quasi-Newton iteration to converge


def newton(tr, z0: np.ndarray, *, tol: float = 1e-9, max_iter: int = 50, step_tol: float = 1e-10,
           lambda_min: float = 1e-8, verbose: int = 0, deadline: float | None = None) -> NewtonResult:
    """Solve ``r(z) = 0`` for the transcription ``tr`` from ``z0``.

    Converged when every scaled residual is ≤ ``tol`` and the next correction is small (scaled
    RMS ≤ ``step_tol``), or no longer reduces the residual (the rounding floor).  The correction
    at an accepted iterate is the simplified Newton step that the monotonicity test has already
    computed, so a converged iterate costs no new Jacobian.  Where Jacobians are expensive (many
    states) and the iteration already contracts fast, further steps reuse the last factors with
    Broyden updates (`_quasi_newton_steps`), each kept only while it contracts.  Past
    ``deadline`` (a ``time.perf_counter()`` value) no further iteration starts: the status is
    ``TIME_LIMIT`` and the last iterate is kept.
    """
    z = np.array(z0, dtype=float)
    log: list[dict] = []
    lam = 1.0
    lu = J = None
    # A Jacobian sweep carries the state and its sensitivity columns: about that many residual sweeps.
    jacobian_cost = 1 + tr.flow.n_sens
    contraction, previous_step = math.inf, 0.0  # of the last full step; none yet
    r, J = tr.residual_and_jacobian(z)
    iteration = 0
    while True:
        scaled = np.abs(r * tr.weights(z))
        if not np.all(np.isfinite(scaled)) or not all_finite(J):
            return NewtonResult(z, Status.NON_FINITE, iteration, "non-finite residual or Jacobian at the current iterate", log)
        res = float(scaled.max())
        if iteration >= max_iter and res <= tol:
            return NewtonResult(z, Status.SOLVED, iteration, "residual within tol at the iteration limit", log, None, J)
        if iteration >= max_iter:
            return NewtonResult(z, Status.MAX_ITERATIONS, iteration, f"max scaled residual {res:.3e} after {iteration} iterations", log, lu, J)
        if expired(deadline):  # even within tol: a run its limit stopped is not one that finished
            return NewtonResult(z, Status.TIME_LIMIT, iteration,
                                f"stopped after {iteration} iterations",
                                log, lu, J)
        try:
            lu = factor(J)
        except RuntimeError as err:
            return NewtonResult(z, Status.SINGULAR_JACOBIAN, iteration, str(err), log)
        dz = -lu.solve(r)
        if not np.all(np.isfinite(dz)):
            return NewtonResult(z, Status.SINGULAR_JACOBIAN, iteration, "Newton step is not finite (numerically singular Jacobian)", log, lu, J)
        scale = tr.variable_scale(z)
        step_norm = _norm(dz, scale)
        entry = {"iteration": iteration, "residual": res, "step": step_norm}

        if res <= tol:
            # Within tolerance already (e.g. a previous solution as guess): one full step, kept if it helps.
            z_try = z + dz
            r_try = tr.residual(z_try)
            res_try = float(np.max(np.abs(r_try * tr.weights(z_try))))
            improved = bool(np.isfinite(res_try) and res_try <= res)
            entry.update(lam=1.0 if improved else 0.0)
            _record(log, verbose, entry)
            if not improved:
                return NewtonResult(z, Status.SOLVED, iteration, "rounding floor reached", log, lu, J)
            if step_norm <= step_tol:
                return NewtonResult(z_try, Status.SOLVED, iteration + 1, "", log, lu, J)
            z = z_try
            iteration += 1
            r, J = tr.residual_and_jacobian(z)
            continue

        # Damped step with the natural monotonicity test.
        lam = min(1.0, lam * 4.0) if iteration else 1.0
        # In the region of full steps the first trial is almost always accepted and, unless it
        # converges, needs a Jacobian next: evaluating both at once saves the separate residual
        # sweep.  Convergence is predicted from the contraction θ, which grows like the step.
        # Not for expensive Jacobians, where the next steps may reuse this one.
        speculate = False
        if lam == 1.0 and jacobian_cost < QUASI_NEWTON_MIN_COST:
            if previous_step:
                predicted_contraction = contraction * step_norm / previous_step
                predicted = predicted_contraction * step_norm
            else:  # no full step yet: only an affine residual is known to be solved by this one
                predicted_contraction, predicted = math.inf, 0.0 if tr.affine else math.inf
            # The last Jacobian of a quadratically converging solve is often not needed: from a
            # correction this small, steps with the factors at hand finish it for a residual sweep each.
            speculate = predicted > step_tol and not _quasi_newton_pays(predicted_contraction, predicted, step_tol,
                                                                          jacobian_cost)
        J_try = None
        accepted = False
        while lam >= lambda_min:
            z_try = z + lam * dz
            if speculate:
                r_try, J_try = tr.residual_and_jacobian(z_try)
                speculate = False
            else:
                r_try, J_try = tr.residual(z_try), None
            if not np.all(np.isfinite(r_try)):
                lam *= 0.1
                continue
            dz_bar = -lu.solve(r_try)
            theta = _norm(dz_bar, scale) / max(step_norm, 1e-300)
            if theta <= 1.0 - lam / 4.0:
                accepted = True
                break
            # Nonlinearity estimate -> the λ that the local model predicts, at most half the current one.
            gap = _norm(dz_bar - (1.0 - lam) * dz, scale)
            mu = 0.5 * step_norm * lam * lam / max(gap, 1e-300)
            lam = min(mu, 0.5 * lam)
        entry.update(lam=lam if accepted else 0.0)
        _record(log, verbose, entry)
        if not accepted:
            finite = bool(np.all(np.isfinite(r_try)))
            what = "no damped step passed the monotonicity test" if finite else "every trial step gave NaN/Inf"
            status = Status.NOT_CONVERGED if finite else Status.NON_FINITE
            return NewtonResult(z, status, iteration, f"{what} (λ < {lambda_min:g}); max scaled residual {res:.3e}", log, lu, J)
        z = z_try
        iteration += 1
        res_new = float(np.max(np.abs(r_try * tr.weights(z))))
        if lam == 1.0 and res_new <= tol and _norm(dz_bar, tr.variable_scale(z)) <= step_tol:
            return NewtonResult(z, Status.SOLVED, iteration, "", log, lu, J)
        # A Jacobian evaluated with the trial's residual is used; otherwise the factors at hand may be.
        if lam == 1.0 and J_try is None and _quasi_newton_pays(theta, _norm(dz_bar, scale), step_tol, jacobian_cost):
            z, steps, solved = _quasi_newton_steps(tr, z, r_try, dz, dz_bar, lu, scale, tol=tol, step_tol=step_tol,
                                                   budget=max_iter - iteration, cost=jacobian_cost, log=log,
                                                   verbose=verbose, first_iteration=iteration, deadline=deadline)
            iteration += steps
            if solved:
                return NewtonResult(z, Status.SOLVED, iteration, "", log, lu, J)
            J_try = None  # a fresh Jacobian at the last accepted point
            theta = math.inf if steps else theta
        contraction, previous_step = (theta, step_norm) if lam == 1.0 else (math.inf, 0.0)
        r, J = (r_try, J_try) if J_try is not None else tr.residual_and_jacobian(z)


def _quasi_newton_pays(theta: float, correction: float, step_tol: float, cost: float) -> bool:
    """Whether steps contracting like ``theta`` are predicted (at that linear rate, a pessimistic
    bound for the superlinear quasi-Newton steps) to converge in at most half the residual sweeps
    that a fresh Jacobian costs."""
    if not (0.0 <= theta < QUASI_NEWTON_MAX_CONTRACTION):
        return False
    if correction <= step_tol or theta == 0.0:
        return True
    steps = math.ceil(math.log(step_tol / correction) / math.log(theta))
    return steps <= cost / 2


def _quasi_newton_steps(tr, z, r, newton_step, dz_bar, lu, scale, *, tol, step_tol, budget, cost, log, verbose,
                        first_iteration, deadline=None):
    """Quasi-Newton steps from the Newton step that led to ``z``, with the factors ``lu`` of that
    step's Jacobian and Broyden's good rank-1 updates in the error-oriented form of Deuflhard's
    QNERR (P. Deuflhard, *Newton Methods for Nonlinear Problems*, Springer 2004, sec. 2.1.4):
    v = -J0^{-1} r(z) corrected by the earlier steps, s_next = v / (1 - <s, v>/<s, s>), all inner
    products scaled by ``scale``.  Each step costs a residual sweep and a back-solve, and is kept
    only while θ = |v|/|s| < 1/2.

    Returns (last accepted point, steps accepted, whether it converged).
    """
    weight = 1.0 / scale**2

    def dot(a, b):
        return float(np.sum(a * b * weight))

    steps_taken = [np.asarray(newton_step, dtype=float)]
    v = dz_bar
    s_next = v / (1.0 - dot(steps_taken[0], v) / dot(steps_taken[0], steps_taken[0]))
    accepted = 0
    while accepted < budget and not expired(deadline):
        steps_taken.append(s_next)
        step = s_next
        step_norm = _norm(step, scale)
        entry = {"iteration": first_iteration + accepted, "residual": float(np.max(np.abs(r * tr.weights(z)))),
                 "step": step_norm, "jacobian": "broyden"}
        r_try = tr.residual(z + step)
        theta = math.inf
        if np.all(np.isfinite(r_try)):
            v = -lu.solve(r_try)
            for earlier, later in zip(steps_taken[:-1], steps_taken[1:]):  # B_k^-1 from B_0^-1
                v = v + later * (dot(earlier, v) / dot(earlier, earlier))
            theta = _norm(v, scale) / max(step_norm, 1e-300)
        if not theta < QUASI_NEWTON_MAX_CONTRACTION:
            entry.update(lam=0.0, theta=theta)
            _record(log, verbose, entry)
            return z, accepted, False
        entry.update(lam=1.0, theta=theta)
        _record(log, verbose, entry)
        z, r = z + step, r_try
        accepted += 1
        s_next = v / (1.0 - dot(step, v) / dot(step, step))
        correction = _norm(s_next, scale)
        if float(np.max(np.abs(r * tr.weights(z)))) <= tol and correction <= step_tol:
            return z, accepted, True
        if not _quasi_newton_pays(theta, correction, step_tol, cost):
            return z, accepted, False
    return z, accepted, False


def _record(log: list, verbose: int, entry: dict) -> None:
    log.append(entry)
    _report(verbose, entry)


def _report(verbose: int, entry: dict) -> None:
    if verbose:
        print(f"newton {entry['iteration']:3d}  residual {entry['residual']:.3e}  step {entry['step']:.3e}  "
              f"lambda {entry.get('lam', 1.0):.3g}", file=sys.stderr)
