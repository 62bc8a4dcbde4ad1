"""Branch switching: the other branch through a branch point, the doubled orbit from a period
doubling.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..models.ode import Model
from ..periodic import PeriodicSolution
from .families import EquilibriumFamily, PeriodicFamily


def _kernel(J) -> np.ndarray:
    """An orthonormal basis (columns) of the two right singular vectors of least singular value of
    the (N-1) x N Jacobian: its null space at a branch point."""
    dense = J.toarray() if hasattr(J, "toarray") else np.asarray(J)
    if dense.shape[1] > 6000:
        raise InputError(f"branch switching here needs the null space of a {dense.shape[0]} x {dense.shape[1]} "
                         "Jacobian: use fewer segments")
    _, _, Vt = np.linalg.svd(dense)
    return Vt[-2:].T


def _switched(problem, param, event, *, params, inputs, segments, integrator, step, rtol, atol, jit):
    """The family of the other branch through ``event`` and a known direction into it: at a branch
    point the null-space direction orthogonal to the branch followed, at a period doubling the
    period-1 orbit taken twice with its flip (Floquet) vector, δ(t + T) = -δ(t)."""

    kind = event.get("kind") if isinstance(event, dict) else None
    if kind not in ("branch_point", "period_doubling"):
        raise InputError(f"`switch` must be a branch_point or period_doubling event of a continuation, got "
                         f"{kind or type(event).__name__}: there is no branch to switch to there")
    if param not in event:
        raise InputError(f"the {kind} event is not one of parameter {param!r}")
    lam = float(event[param])
    if isinstance(problem, Model):
        if kind != "branch_point":
            raise InputError("a period doubling is an event of orbits: switch from the PeriodicSolution's branch")
        values = {**dict(params or {}), param: lam}
        family = EquilibriumFamily(problem, param, params=values, inputs=inputs)
        x = np.append(np.asarray(event["y"], dtype=float), lam)
        known = np.asarray(event["tangent"], dtype=float)
    elif isinstance(problem, PeriodicSolution):
        if "nodes" not in event:
            raise InputError(f"the {kind} event carries no orbit to switch from (it is not one of a periodic branch)")
        Y = np.asarray(event["nodes"], dtype=float)
        T = float(event["unknowns"][0]) if "unknowns" in event and not isinstance(event["unknowns"], dict) \
            else float(event["period"])
        model = problem.model
        values = {**problem.params, param: lam}
        flow = problem._flow
        integ = integrator or flow.name
        M = Y.shape[1] - 1
        step_tau = flow.h if step is None and integ == flow.name and hasattr(flow, "steps_per_segment") else (
            None if step is None else float(step) / T)
        inputs = dict(problem.bvp.inputs) if problem.bvp is not None else inputs
        if kind == "period_doubling":
            single = PeriodicFamily(model, param, Y, T, values, inputs, segments=M, integrator=integ, step=step_tau,
                                    rtol=rtol or getattr(flow, "rtol", None), atol=atol or getattr(flow, "atol", None),
                                    jit=jit)
            x1 = single.tr.pack(single.start_nodes, np.array([T, lam]))
            blocks = single._blocks(x1, single.start_nodes, single.tr.q_of(np.array([T, lam])))
            monodromy = np.eye(model.n_states)
            for k in range(blocks.shape[2]):
                monodromy = blocks[:, :, k] @ monodromy
            mus, vectors = np.linalg.eig(monodromy)
            v = np.real(vectors[:, int(np.argmin(np.abs(mus + 1.0)))])
            delta = [v]
            for k in range(blocks.shape[2]):
                delta.append(blocks[:, :, k] @ delta[-1])
            delta = np.array(delta).T  # (n, M + 1), delta[:, M] ≈ -v
            Y2 = np.hstack([Y[:, :M], Y[:, :M], Y[:, M:]])
            D2 = np.hstack([delta[:, :M], -delta[:, :M], -delta[:, M:]])
            # On τ ∈ [0, 1] with twice the period, half the step in τ keeps the step in time.
            family = PeriodicFamily(model, param, Y2, 2 * T, values, inputs, segments=2 * M, integrator=integ,
                                    step=None if step_tau is None else step_tau / 2, rtol=rtol or getattr(flow, "rtol", None),
                                    atol=atol or getattr(flow, "atol", None), jit=jit)
            x = family.tr.pack(family.start_nodes, np.array([2 * T, lam]))
            # The doubled system's null space at the point holds the period-1 branch taken twice and
            # the flip direction; the former, from the period-1 family's own tangent, is the one to
            # leave (a projection of the flip vector alone would mix it in: the phase row).
            _, J1 = single.jacobian(x1)
            tangent1 = _kernel(J1)[:, -1]
            tY, tpu = single.tr.unpack(tangent1)
            known = family.tr.pack(np.hstack([tY[:, :M], tY[:, :M], tY[:, M:]]), np.array([2 * tpu[0], tpu[1]]))
            flip = family.tr.pack(D2, np.zeros(2))
            _, J = family.jacobian(x)
            K = _kernel(J)
            along = K.T @ known
            other = K @ np.array([-along[1], along[0]])
            other *= 1.0 if float(other @ flip) >= 0 else -1.0
            return family, x, other / np.linalg.norm(other)
        family = PeriodicFamily(model, param, Y, T, values, inputs, segments=M, integrator=integ, step=step_tau,
                                rtol=rtol or getattr(flow, "rtol", None), atol=atol or getattr(flow, "atol", None), jit=jit)


        x = family.tr.pack(family.start_nodes, np.array([T, lam]))
        known = np.asarray(event["tangent"], dtype=float)
    else:
        raise InputError("`switch` needs the Model (equilibria) or a PeriodicSolution (orbits) the branch came from")
    _, J = family.jacobian(x)
    K = _kernel(J)
    if known.shape != (x.size,):
        raise InputError("the branch point's tangent does not fit this problem: switch with the problem it came from")
    # The null-space direction orthogonal to the branch that was followed.
    along = K.T @ known
    other = K @ np.array([-along[1], along[0]])
    return family, x, other / np.linalg.norm(other)
