"""Error control: how far a discrete solution is from the ODE's, whether that estimate can be
trusted, and the finer discretization that meets a requested ``accuracy``.

A shooting solution ``z_h`` solves the discrete equations of a flow map with step ``h`` (or CVODES
tolerances).  With a more accurate flow ``F_fine``, one linearized correction ``dz_fine =
J⁻¹ r_fine(z_h)`` is ``z_h - z_fine``; with a less accurate one ``F_coarse`` (twice the step),
``dz_coarse = z_h - z_coarse``.  For a method of order p in its asymptotic range both are
multiples of the error ``e_h = z_h - z``: ``dz_fine = (1 - 2^-p) e_h`` and ``dz_coarse = (1 - 2^p)
e_h``, so their ratio is ``2^p``.  The observed ratio checks the estimate: where it behaves like the
method's order the estimate is trusted (and corrected to ``e_h``); where it does not -- too coarse a
step, a solution that moves as the step changes because the problem has none, rounding -- it is not.

Errors are measured as the project defines them: per state, relative to that state's largest |value|
along the trajectory; unknown parameters (a period, an eigenvalue) relative to ``1 + |p|``.
"""

from __future__ import annotations

import functools
import math

import numpy as np

DEFAULT_ACCURACY = 1e-8
# Relative errors below a few hundred ulps cannot be certified in double precision.
MIN_ACCURACY = 1e-13
# Fixed-step methods' orders at the nodes (Gauss-Legendre collocation of degree s: 2s).
ORDERS = {"rk4": 4, "rk8": 8}
# The accuracy below which the eighth-order step is the cheaper default (see DEFAULT_H_OMEGA).
RK8_BELOW = 1e-6
# An observed order this far below the method's means the error is not in its asymptotic range.
ORDER_SLACK = 1.5
# A solution is accepted when its estimate is within accuracy / SAFETY: the estimate is of the nodes
# and, though checked against the order, not exact; refinements aim at TARGET times the accuracy.
SAFETY = 2.0
TARGET = 0.25
# Refinements solve() may take before it reports what limits the accuracy.
MAX_REFINEMENTS = 8
EPS = float(np.finfo(float).eps)
# Tolerances 100 times looser must change CVODES' solution at least this many times more than
# tolerances 100 times tighter do, for its estimate to be taken as converging.
CVODES_MIN_RATIO = 4.0
# The conditioning with twice the step may differ from the solve's by this factor and still be
# taken as converged (it changes by 2^p when the continuous problem is singular).
CONDITIONING_RATIO = 1.5


def order_of(flow) -> float | None:
    """The order of the flow's global error in its step (None for CVODES: tolerance-controlled)."""
    if flow.name in ORDERS:
        return float(ORDERS[flow.name])
    if flow.name == "collocation":
        return 2.0 * flow.degree
    return None


def _steps(flow) -> int | None:
    return getattr(flow, "steps_per_segment", getattr(flow, "elements", None))


def expected_ratio(flow, coarse, p: float | None) -> float:
    """|z_h - z_coarse| / |z_h - z_fine| for an error C·h^p: (k^p - 1) / (1 - 2^-p), k the coarsening
    factor (2^p for an even step count); 100 for CVODES' tolerances."""
    if p is None:
        return 100.0
    return _ratio(_steps(flow) / _steps(coarse), p)


def _ratio(k: float, p: float) -> float:
    return (k ** p - 1.0) / (1.0 - 2.0 ** -p)


def _observed_order(flow, coarse, ratio: float) -> float | None:
    """The order p whose expected ratio is the observed one: log2 of it for half the steps (the
    ratio is then 2^p), else by bisection (the ratio grows with p) to 1e-7, far finer than the
    order is reported or compared."""
    if not (math.isfinite(ratio) and ratio > 0):
        return None
    low, high = 1e-6, 40.0
    k = _steps(flow) / _steps(coarse)
    if ratio <= _ratio(k, low):
        return 0.0
    if ratio >= _ratio(k, high):
        return high
    if k == 2.0:
        return math.log2(ratio)
    for _ in range(30):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if _ratio(k, middle) < ratio else (low, middle)
    return 0.5 * (low + high)


def coarsened(flow):
    """The same kind of flow map on the same segments, less accurate: half the steps or elements
    (rounded down), CVODES tolerances times 100; None when the flow has one step per segment."""
    from ..integrators import CollocationFlow, CvodesFlow, RK4Flow

    if isinstance(flow, RK4Flow):
        if flow.steps_per_segment < 2:
            return None
        return type(flow)(flow.model, flow.t_nodes, flow.steps_per_segment // 2, flow.sens_index)
    if isinstance(flow, CollocationFlow):
        if flow.elements < 2:
            return None
        return CollocationFlow(flow.model, flow.t_nodes, flow.elements // 2, flow.degree, flow.sens_index)
    if isinstance(flow, CvodesFlow):
        return CvodesFlow(flow.model, flow.t_nodes, min(flow.rtol * 100, 1e-4), min(flow.atol * 100, 1e-4),
                          flow.sens_index)
    return None


def _companion(tr, attribute: str, make):
    """A refined or coarsened flow kept with the (cached) flow it belongs to, compiled like it."""
    flow = tr.flow
    other = flow.__dict__.get(attribute)
    if other is None:
        other = make(flow)
        if other is not None and getattr(flow, "_jitted", False):
            try:
                other.jit()
            except RuntimeError:
                pass
        flow.__dict__[attribute] = other
    return other


def state_scales(tr, Y: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Each state's largest |value| along the trajectory: the nodes, and between them where the
    nodes are too few to show it (a single segment over half an oscillation)."""
    scale = np.abs(Y).max(axis=1)
    if tr.M < 50:
        with np.errstate(all="ignore"):
            dense = tr.flow.samples(Y, q, 10)
        if np.all(np.isfinite(dense)):
            scale = np.maximum(scale, np.abs(dense).max(axis=1))
    # A state that vanishes everywhere is measured against a millionth of the largest one; a
    # solution that vanishes everywhere, in absolute terms.
    largest = float(scale.max(initial=0.0))
    return np.maximum(scale, 1e-6 * largest if largest > 0 else 1.0)


def _relative(tr, dz: np.ndarray, scale: np.ndarray, pu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dY, dp = tr.unpack(dz)
    with np.errstate(all="ignore"):
        per_state = np.abs(dY).max(axis=1) / scale if dY.size else np.zeros(tr.n)
        per_unknown = np.abs(dp) / (1.0 + np.abs(pu))
    return per_state, per_unknown


def _norm(per_state, per_unknown) -> float:
    values = np.concatenate([per_state, per_unknown])
    return float(values.max(initial=0.0)) if np.all(np.isfinite(values)) else math.inf


def estimate(tr, z: np.ndarray, lu, accuracy: float, scale: np.ndarray | None = None, extra_rows=None) -> dict:
    """The estimated global error of the discrete solution ``z`` and whether it is trusted.

    Returns a dict with ``max`` (the estimate: per state relative to its largest value, unknowns
    relative to 1 + |p|; the corrected estimate when trusted), ``per_state``, ``per_unknown``,
    ``trusted``, ``observed_order`` and ``order`` (None for CVODES), ``ratio`` (coarse over fine
    correction, 2^p expected), ``reason`` (why not trusted) and ``reference`` (the finer flow).
    ``extra_rows(flow)``, where given, is what the other flow changes in the rows after the
    continuity defects (a curve's test function of the discrete Jacobian); by default nothing.
    """
    from ..integrators import refined

    Y, pu = tr.unpack(z)
    q = tr.q_of(pu)
    scale = state_scales(tr, Y, q) if scale is None else scale
    fine = _companion(tr, "_refined", refined)
    corrections = {}
    for label, flow in (("fine", fine), ("coarse", _companion(tr, "_coarsened", coarsened))):
        if flow is None:
            continue
        with np.errstate(all="ignore"):
            defects = flow.propagate(Y[:, :-1], q) - Y[:, 1:]
        rest = np.zeros(tr.n_rows_bc) if extra_rows is None else np.asarray(extra_rows(flow), dtype=float)
        r = np.concatenate([defects.T.reshape(-1), rest])
        dz = lu.solve(r) if np.all(np.isfinite(r)) else np.full(tr.size, np.inf)
        corrections[label] = _relative(tr, dz, scale, pu)
    per_state, per_unknown = corrections["fine"]
    fine_error = _norm(per_state, per_unknown)
    p = order_of(tr.flow)
    coarse_flow = tr.flow.__dict__.get("_coarsened")
    out = {"max": fine_error, "per_state": per_state, "per_unknown": per_unknown, "trusted": False,
           "order": p, "observed_order": None, "ratio": None, "reason": None, "reference": fine.describe()}
    if not math.isfinite(fine_error):
        out["reason"] = "the finer flow map is not finite at the solution (the flow blows up over a segment)"
        return out
    if "coarse" not in corrections:
        out["reason"] = ("one step per segment leaves no coarser flow map to check the estimate against: "
                         "use a smaller step or fewer segments")
        return out
    coarse_error = _norm(*corrections["coarse"])
    # Two corrections at rounding level say nothing about the order, but that three discretizations
    # agree to within the accuracy: the estimate then bounds the error.
    expected = expected_ratio(tr.flow, coarse_flow, p)
    ratio = coarse_error / fine_error if fine_error > 0 else math.inf
    out["ratio"] = ratio
    if p is not None:
        out["observed_order"] = _observed_order(tr.flow, coarse_flow, ratio)
    if not math.isfinite(coarse_error):
        out["reason"] = "the coarser flow map is not finite at the solution: the step is near its stability limit"
        return out
    if coarse_error <= accuracy:
        out.update(trusted=True, max=max(fine_error, coarse_error / expected))
        return out
    if p is not None and ratio >= expected_ratio(tr.flow, coarse_flow, p - ORDER_SLACK):
        # Asymptotic: dz_fine = (1 - 2^-p) e_h, corrected to e_h itself.
        out.update(trusted=True, max=fine_error / (1.0 - 2.0 ** -p))
        return out
    if p is None and ratio >= CVODES_MIN_RATIO:
        # CVODES' error is not proportional to its tolerances; taking the reduction seen from the
        # looser tolerances as the one to the tighter: dz_fine = (1 - 1/ratio) e_h.
        out.update(trusted=True, max=fine_error / (1.0 - 1.0 / ratio))
        return out
    if p is not None:
        observed = out["observed_order"]
        observed = "none" if observed is None else f"{observed:.2g}"
        out["reason"] = (f"halving the step changes the solution by {fine_error:.1e} and doubling it by "
                         f"{coarse_error:.1e}: observed order {observed} where the method has {p:g}")
    else:
        out["reason"] = (f"tighter tolerances change the solution by {fine_error:.1e} and looser ones by "
                         f"{coarse_error:.1e}: it does not converge as the tolerances tighten")
    return out


def conditioning_converges(tr, z: np.ndarray, conditioning: float, scale: np.ndarray) -> dict:
    """The conditioning of the same equations with the coarser flow map, and whether it agrees.

    A problem whose conditions determine its solution has a conditioning that converges as the
    step shrinks; one whose conditions do not (y'' = -y, y(0) = y(pi) = 0: every B sin t) has a
    discrete problem that is only nearly singular, by the discretization error, so its
    conditioning grows like h^-p.  Agreement within ``CONDITIONING_RATIO`` is required.
    """
    from .._linear import all_finite, factor
    from .shooting import conditioning as conditioning_of

    coarse = tr.flow.__dict__.get("_coarsened")
    if coarse is None:
        return {"coarse": None, "agrees": True}
    _, J = tr.residual_and_jacobian(z, flow=coarse)
    try:
        value = conditioning_of(tr, z, lu=factor(J), scale=scale) if all_finite(J) else math.inf
    except RuntimeError:
        value = math.inf
    agrees = math.isfinite(value) and math.isfinite(conditioning) and \
        max(value, conditioning) <= CONDITIONING_RATIO * min(value, conditioning)
    return {"coarse": value, "agrees": bool(agrees)}


def residual_error(tr, z: np.ndarray, lu, scale: np.ndarray, residual: np.ndarray | None = None) -> float:
    """The error the residual left at z causes: the next Newton correction J⁻¹ r(z), measured like
    the error (a sharper bound than the conditioning times the residual).  ``residual``: the rows
    ``lu`` factorizes, where they are not the transcription's own (a continuation's)."""
    r = tr.residual(z) if residual is None else residual
    if not np.all(np.isfinite(r)):
        return math.inf
    _, pu = tr.unpack(z)
    return _norm(*_relative(tr, lu.solve(r), scale, pu))


def rounding_floor(conditioning: float, residual_error: float, flow) -> float:
    """The error rounding alone can cause: what the residual left causes, and the conditioning times
    the rounding of a segment's steps (a few ulps, growing like the square root of their number)."""
    steps = _steps(flow) or 1
    return residual_error + conditioning * EPS * math.sqrt(steps)


def refined_settings(flow, error: float, accuracy: float, at_most: float = 0.7) -> dict | None:
    """Settings of the next solve: a step (fixed-step flows) or CVODES tolerances aimed at TARGET
    times the accuracy by the method's order, or None when the flow cannot be refined any further;
    a fixed step becomes at most ``at_most`` times what it was."""
    from ..integrators import MAX_TOTAL_STEPS

    p = order_of(flow)
    if p is None:
        factor = min(0.1, max(1e-3, TARGET * accuracy / error)) if math.isfinite(error) else 1e-2
        rtol = max(flow.rtol * factor, 1e-14)
        atol = max(flow.atol * factor, 1e-14)
        if rtol == flow.rtol and atol == flow.atol:
            return None
        return {"rtol": rtol, "atol": atol}
    factor = (TARGET * accuracy / error) ** (1.0 / p) if math.isfinite(error) and error > 0 else 0.5
    factor = min(at_most, max(1.0 / 16.0, factor))
    per_segment = math.ceil(_steps(flow) / factor - 1e-9)
    per_segment += per_segment % 2  # even: the check against half as many steps is then exactly 2^p
    if per_segment * flow.n_segments > MAX_TOTAL_STEPS:
        return None
    return {"step": flow.H / per_segment}


@functools.lru_cache(maxsize=256)  # the same problem solved again (sweeps, continuation, benchmarks)
def first_h_omega(integrator: str, accuracy: float, eigenvalues: tuple[complex, ...], length: float) -> float | None:
    """The h·ω_max of the error control's first solve where it is predicted to save a refinement;
    None: the integrator's default (DEFAULT_H_OMEGA).

    ``eigenvalues`` are the linearization's (ω_max the largest modulus).  The prediction is that
    each of its modes drifts, relative to its amplitude, by the method's error per step on it,
    ``|exp(hλ) - R(hλ)|``, times the steps over the time it lives: the interval, or 1/|Re λ| for a
    decaying mode (its error dies with it); the largest over the modes.  That bounds the errors
    seen rather than estimating them (table4-set1-fdv, undamped: 7x above the estimate, for RK4 and
    rk8 alike), so it is trusted only to shorten the default step, by at most half: where it asks
    for more, the default step's solve costs at most half the final one, and its measured error
    aims the refinement better than the prediction.  Where it shortens the step, the first solve
    is usually the last (rk8 at 1e-8 on table4-set1-fdv: the default step's solve, 1.2e-8, was
    thrown away).
    """
    from ..integrators import DEFAULT_H_OMEGA, rk_step_error

    modes = [complex(lam) for lam in eigenvalues if complex(lam).imag >= 0 and lam != 0]  # one of each pair
    omega = max((abs(lam) for lam in modes), default=0.0)
    if integrator not in ORDERS or not (omega > 0 and math.isfinite(omega) and length > 0):
        return None
    default = DEFAULT_H_OMEGA[integrator]
    target = TARGET * accuracy

    def predicted(theta: float) -> float:
        h = theta / omega
        return max(min(length, 1.0 / -lam.real if lam.real < 0 else math.inf) / h * rk_step_error(integrator, h * lam)
                   for lam in modes)

    if predicted(default) <= target or predicted(0.5 * default) > target:
        return None
    low, high = 0.5 * default, default  # predicted(low) <= target < predicted(high)
    for _ in range(24):  # to 3e-8 of the step: far finer than whole steps per segment
        middle = 0.5 * (low + high)
        low, high = (middle, high) if predicted(middle) <= target else (low, middle)
    return low
