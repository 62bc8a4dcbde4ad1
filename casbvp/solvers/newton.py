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
    return float(np.sqrt(np.mean((x / scale) ** 2)))


def newton(tr, z0: np.ndarray, *, tol: float = 1e-9, max_iter: int = 50, step_tol: float = 1e-10,
           lambda_min: float = 1e-8, verbose: int = 0) -> NewtonResult:
    """Solve ``r(z) = 0`` for the transcription ``tr`` from ``z0``.

    Converged when every scaled residual is ≤ ``tol`` and the last Newton correction is small
    (scaled RMS ≤ ``step_tol``) or no longer reduces the residual (rounding floor).
    """
    from scipy.sparse.linalg import splu

    z = np.array(z0, dtype=float)
    log: list[dict] = []
    lam = 1.0
    lu = J = None
    for iteration in range(max_iter + 1):
        r, J = tr.residual_and_jacobian(z)
        w = tr.weights(z)
        scaled = np.abs(r * w)
        if not np.all(np.isfinite(scaled)) or not np.all(np.isfinite(J.data)):
            return NewtonResult(z, Status.NON_FINITE, iteration, "non-finite residual or Jacobian at the current iterate", log)
        res = float(scaled.max())
        if iteration == max_iter:
            return NewtonResult(z, Status.MAX_ITERATIONS, iteration, f"max scaled residual {res:.3e} after {iteration} iterations", log, lu, J)
        try:
            lu = splu(J.tocsc())
        except RuntimeError as err:
            return NewtonResult(z, Status.SINGULAR_JACOBIAN, iteration, str(err), log)
        dz = -lu.solve(r)
        if not np.all(np.isfinite(dz)):
            return NewtonResult(z, Status.SINGULAR_JACOBIAN, iteration, "Newton step is not finite (numerically singular Jacobian)", log, lu, J)
        scale = tr.variable_scale(z)
        step_norm = _norm(dz, scale)
        entry = {"iteration": iteration, "residual": res, "step": step_norm}
        if res <= tol:
            z_try = z + dz
            r_try = tr.residual(z_try)
            res_try = float(np.max(np.abs(r_try * tr.weights(z_try))))
            polished = bool(np.isfinite(res_try) and res_try <= res)
            entry.update(lam=1.0 if polished else 0.0)
            log.append(entry)
            _report(verbose, entry)
            if polished:
                z = z_try
                if step_norm <= step_tol:
                    return NewtonResult(z, Status.SOLVED, iteration + 1, "", log, lu, J)
                continue
            return NewtonResult(z, Status.SOLVED, iteration, "rounding floor reached", log, lu, J)

        # Damped step with the natural monotonicity test.
        lam = min(1.0, lam * 4.0) if iteration else 1.0
        accepted = False
        while lam >= lambda_min:
            z_try = z + lam * dz
            r_try = tr.residual(z_try)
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
        if not accepted:
            entry.update(lam=0.0)
            log.append(entry)
            _report(verbose, entry)
            what = "every trial step gave NaN/Inf" if not np.all(np.isfinite(r_try)) else "no damped step passed the monotonicity test"
            status = Status.NON_FINITE if not np.all(np.isfinite(r_try)) else Status.NOT_CONVERGED
            return NewtonResult(z, status, iteration, f"{what} (λ < {lambda_min:g}); max scaled residual {res:.3e}", log, lu, J)
        entry.update(lam=lam)
        log.append(entry)
        _report(verbose, entry)
        z = z_try
    raise AssertionError("unreachable")


def _report(verbose: int, entry: dict) -> None:
    if verbose:
        print(f"newton {entry['iteration']:3d}  residual {entry['residual']:.3e}  step {entry['step']:.3e}  "
              f"lambda {entry.get('lam', 1.0):.3g}", file=sys.stderr)
