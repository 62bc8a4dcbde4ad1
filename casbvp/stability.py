"""Stability: Floquet multipliers of periodic orbits, equilibria and their eigenvalues, and the
finite-time growth of BVP solutions.

Floquet multipliers are the eigenvalues of the monodromy matrix ``Φ = S_{M-1} ··· S_0`` (the
product of the segments' sensitivity matrices along the orbit).  Their moduli span hundreds of
orders of magnitude (van der Pol at μ = 10 has a non-trivial multiplier near 4e-136), far below
what an eigenvalue solver sees in the formed product, whose rounding errors are of order
eps·‖Φ‖.  They are computed instead by periodic orthogonal iteration (the periodic QR idea of
Bojanczyk, Golub and Van Dooren): ``S_i Q_i = Q_{i+1} R_i`` around the orbit until ``Q_M`` spans
the same nested subspaces as ``Q_0``; then ``Q_0ᵀ Φ Q_0 = (Q_0ᵀ Q_M) R_{M-1} ··· R_0`` is block upper
triangular and each multiplier's logarithm is a *sum* of logarithms of diagonal entries, exact to
rounding whatever the spread of the moduli.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, NotFoundError

# A complex pair's 2x2 block is recognised by a rotation in Q_0ᵀ Q_M this large.
_BLOCK_THRESHOLD = 1e-7


@dataclass
class Multipliers:
    """Floquet multipliers with their logarithms (``log|λ|`` is exact where ``|λ|`` underflows)."""

    values: np.ndarray          # complex, by decreasing modulus
    log_abs: np.ndarray         # log|λ|, same order
    converged: bool             # the periodic iteration reached its invariant subspaces
    sweeps: int


def floquet_multipliers(blocks: np.ndarray, *, max_sweeps: int = 300, tol: float = 1e-13) -> Multipliers:
    """Eigenvalues of ``S_{M-1} ··· S_0`` with accurate logarithms.

    Parameters
    ----------
    blocks : ndarray, shape (n, n, M)
        The segments' sensitivity matrices ``S_i = ∂y(t_{i+1})/∂y(t_i)`` in order.
    """
    S = np.asarray(blocks, dtype=float)
    if S.ndim != 3 or S.shape[0] != S.shape[1]:
        raise InputError(f"sensitivity blocks must have shape (n, n, M), got {S.shape}")
    n, _, M = S.shape
    if not np.all(np.isfinite(S)):
        raise InputError("sensitivity blocks contain NaN or Inf")
    Q0 = _starting_basis(S)
    sweeps = 0
    converged = False
    while sweeps < max_sweeps:
        sweeps += 1
        Q = Q0
        R = np.empty_like(S)
        for i in range(M):
            Q, R[:, :, i] = np.linalg.qr(S[:, :, i] @ Q)
        C = Q0.T @ Q
        blocks_found = _diagonal_blocks(C)
        off = _off_block_norm(C, blocks_found)
        Q0 = Q
        if off <= tol * max(1.0, n):
            converged = True
            break
    values, logs = [], []
    for block in blocks_found:
        lam, log_abs = _block_eigenvalues(C, R, block)
        values.extend(lam)
        logs.extend(log_abs)
    values = np.asarray(values, dtype=complex)
    logs = np.asarray(logs, dtype=float)
    order = np.argsort(-logs, kind="stable")
    return Multipliers(values[order], logs[order], converged, sweeps)


def _starting_basis(S: np.ndarray) -> np.ndarray:
    """Orthonormal basis ordered by decreasing |eigenvalue| of the (normalized) product: the
    dominant subspaces are right at once; the smallest multipliers' directions are then the
    orthogonal complement, which the first sweep measures accurately."""
    n, _, M = S.shape
    P = np.eye(n)
    for i in range(M):
        P = S[:, :, i] @ P
        P /= max(np.linalg.norm(P), 1e-300)
    try:
        lam, V = np.linalg.eig(P)
    except np.linalg.LinAlgError:
        return np.eye(n)
    if not (np.all(np.isfinite(lam)) and np.all(np.isfinite(V))):
        return np.eye(n)
    order = np.argsort(-np.abs(lam), kind="stable")
    columns, seen = [], set()
    for j in order:
        if j in seen:
            continue
        seen.add(j)
        v = V[:, j]
        if abs(lam[j].imag) > 0:
            partner = int(np.argmin(np.abs(lam - np.conj(lam[j])) + np.where(np.arange(n) == j, np.inf, 0)))
            seen.add(partner)
            columns.extend([v.real, v.imag])
        else:
            columns.append(v.real)
    basis = np.column_stack(columns[:n])
    Q, R = np.linalg.qr(basis)
    if np.min(np.abs(np.diag(R))) < 1e-10 * np.max(np.abs(np.diag(R))):
        return np.eye(n)  # (nearly) defective: no reliable eigenvector basis; start plainly
    return Q


def _diagonal_blocks(C: np.ndarray) -> list[tuple[int, ...]]:
    n = C.shape[0]
    out, j = [], 0
    while j < n:
        if j + 1 < n and abs(C[j + 1, j]) > _BLOCK_THRESHOLD:
            out.append((j, j + 1))
            j += 2
        else:
            out.append((j,))
            j += 1
    return out


def _off_block_norm(C: np.ndarray, blocks) -> float:
    mask = np.tril(np.ones_like(C, dtype=bool), -1)
    for block in blocks:
        if len(block) == 2:
            mask[block[1], block[0]] = False
    return float(np.max(np.abs(C[mask]))) if mask.any() else 0.0


def _block_eigenvalues(C, R, block):
    index = list(block)
    M = R.shape[2]
    if len(index) == 1:
        j = index[0]
        d = R[j, j, :]
        if np.any(d == 0):
            return [0.0], [-math.inf]
        log_abs = float(np.sum(np.log(np.abs(d))) + math.log(abs(C[j, j])))
        sign = np.sign(C[j, j]) * np.prod(np.sign(d))
        return [sign * _safe_exp(log_abs)], [log_abs]
    P = np.eye(2)
    log_scale = 0.0
    for i in range(M):
        P = R[np.ix_(index, index, [i])][:, :, 0] @ P
        s = np.linalg.norm(P)
        if s == 0:
            return [0.0, 0.0], [-math.inf, -math.inf]
        P /= s
        log_scale += math.log(s)
    mu = np.linalg.eigvals(C[np.ix_(index, index)] @ P)
    values, logs = [], []
    for m in mu:
        log_abs = log_scale + (math.log(abs(m)) if m != 0 else -math.inf)
        values.append(_safe_exp(log_abs) * (m / abs(m) if m != 0 else 0.0))
        logs.append(log_abs)
    return values, logs


def _safe_exp(x: float) -> float:
    return math.exp(x) if x < 709.0 else math.inf


# -- verdicts ----------------------------------------------------------------------------------
@dataclass
class Verdict:
    verdict: str                # "stable", "unstable", "inconclusive" (orbits) / "marginal" (equilibria)
    reason: str


def orbit_verdict(multipliers: Multipliers) -> tuple[int, Verdict]:
    """(index of the trivial multiplier, verdict from the others).

    The trivial multiplier (the one closest to 1) measures the accuracy of the computation: the
    others are judged against the unit circle with a margin of ten times its distance from 1.
    """
    values = multipliers.values
    if values.size == 0:
        return -1, Verdict("inconclusive", "no multipliers")
    trivial = int(np.argmin(np.abs(values - 1.0)))
    accuracy = float(abs(values[trivial] - 1.0))
    margin = max(10.0 * accuracy, 1e-9)
    others = np.delete(np.arange(values.size), trivial)
    if not multipliers.converged:
        note = f"; the periodic iteration did not converge in {multipliers.sweeps} sweeps"
    else:
        note = ""
    if accuracy > 1e-3:
        return trivial, Verdict("inconclusive", f"the trivial multiplier is {abs(values[trivial]):.6g}, "
                                f"{accuracy:.1e} from 1: the orbit or its sensitivities are not accurate enough{note}")
    if others.size == 0:
        return trivial, Verdict("stable", "one-dimensional flow: the trivial multiplier is the only one")
    if not np.all(np.isfinite(multipliers.log_abs[others])):
        return trivial, Verdict("inconclusive", "a non-trivial multiplier's logarithm is not finite (its modulus "
                                "under- or overflowed in the sensitivity product): use more segments or a smaller step"
                                f"{note}")
    top_log = float(np.max(multipliers.log_abs[others]))
    largest = math.exp(top_log) if top_log < 709 else math.inf
    text = modulus_text(top_log)
    if largest > 1.0 + margin:
        return trivial, Verdict("unstable", f"a non-trivial multiplier has modulus {text} > 1{note}")
    if largest < 1.0 - margin:
        return trivial, Verdict("stable", f"every non-trivial multiplier has modulus ≤ {text} < 1{note}")
    return trivial, Verdict("inconclusive", f"the largest non-trivial multiplier has modulus {largest:.9g}, within "
                            f"{margin:.1e} of 1 (ten times the trivial multiplier's distance from 1){note}")


def modulus_text(log_abs: float) -> str:
    """|λ| from its logarithm, also where it under- or overflows a double."""
    if -700 < log_abs < 700:
        return f"{math.exp(log_abs):.6g}"
    return f"10^{log_abs / math.log(10):.1f}"


# Relative mismatch of Liouville's formula above which the multipliers' logarithms are reported as
# inaccurate, and above which the verdict is withheld.
LIOUVILLE_WARN = 1e-6
LIOUVILLE_FAIL = 1e-2


def liouville_checked(verdict: Verdict, sum_log: float, trace_integral: float) -> Verdict:
    """The verdict, qualified by Liouville's check Σ log|λ| = ∫ tr ∂f/∂y dt."""
    if not math.isfinite(trace_integral):
        return Verdict("inconclusive", f"the trace integral for Liouville's check is {trace_integral} "
                       f"(the verdict would have been {verdict.verdict}: {verdict.reason})")
    # A flow map is never singular (its determinant is exp of the trace integral): a multiplier whose
    # logarithm under- or overflowed to ±inf is a failure of the computation, not evidence of stability.
    scale = max(1.0, abs(trace_integral))
    mismatch = abs(sum_log - trace_integral) if math.isfinite(sum_log) else math.inf
    if mismatch <= LIOUVILLE_WARN * scale:
        return verdict
    detail = (f"Liouville's check is off by {mismatch:.3g} (Σ log|λ| = {sum_log:.8g}, ∫ tr J dt = {trace_integral:.8g}): "
              "the multipliers' logarithms are accurate to about that; a smaller step or integrator='cvodes' "
              "tightens it")
    if mismatch > LIOUVILLE_FAIL * scale:
        return Verdict("inconclusive", f"{detail} (the verdict would have been {verdict.verdict}: {verdict.reason})")
    return Verdict(verdict.verdict, f"{verdict.reason}; {detail}")


def eigen_verdict(eigenvalues: np.ndarray) -> Verdict:
    """Linearized stability of an equilibrium from its Jacobian's eigenvalues."""
    eigenvalues = np.asarray(eigenvalues, dtype=complex)
    scale = max(1.0, float(np.max(np.abs(eigenvalues)))) if eigenvalues.size else 1.0
    margin = 1e-10 * scale
    top = float(np.max(eigenvalues.real))
    if top < -margin:
        return Verdict("stable", f"largest real part of the eigenvalues {top:.6g} < 0")
    if top > margin:
        return Verdict("unstable", f"largest real part of the eigenvalues {top:.6g} > 0")
    return Verdict("marginal", f"largest real part of the eigenvalues {top:.3g} is zero to rounding: "
                   "linearization does not decide (nonlinear terms do)")


# -- equilibria ------------------------------------------------------------------------------
@dataclass
class Equilibrium:
    """A zero of the right-hand side with its linearization."""

    y: np.ndarray
    eigenvalues: np.ndarray
    verdict: str
    reason: str
    residual: float
    params: dict = field(default_factory=dict)
    states: tuple = ()

    @property
    def max_real(self) -> float:
        return float(np.max(self.eigenvalues.real))

    def summary(self) -> dict:
        return {"y": dict(zip(self.states, map(float, self.y))),
                "eigenvalues": [[float(v.real), float(v.imag)] for v in self.eigenvalues],
                "max_real_part": self.max_real, "verdict": self.verdict, "reason": self.reason,
                "residual": self.residual, "params": self.params}


def equilibrium(model, *, params=None, inputs=None, guess=None, t: float = 0.0, tol: float = 1e-12,
                max_iter: int = 50) -> Equilibrium:
    """Find an equilibrium ``f(t, y, p, u) = 0`` by damped Newton from ``guess`` (default: the
    origin) and judge it by the eigenvalues of the Jacobian there.

    Raises InputError when no equilibrium is found from the guess (the message says how far it got).
    """
    p = model.param_values(params)
    u = model.input_values(inputs)
    y = np.zeros(model.n_states) if guess is None else np.asarray(guess, dtype=float).reshape(-1)
    if y.shape != (model.n_states,):
        raise InputError(f"equilibrium guess must have {model.n_states} entries, got {y.size}")
    y = _newton_equilibrium(model, y, p, u, t, tol, max_iter)
    f = np.array(model.rhs_function(t, y, p, u)).reshape(-1)
    eig = np.linalg.eigvals(model.jacobian(t, y, p, u))
    eig = eig[np.lexsort((-eig.imag, -eig.real))]
    verdict = eigen_verdict(eig)
    return Equilibrium(y, eig, verdict.verdict, verdict.reason, float(np.max(np.abs(f))),
                       dict(zip(model.param_names, p.tolist())), model.states)


def _newton_equilibrium(model, y, p, u, t, tol, max_iter):
    def residual(x):
        return np.array(model.rhs_function(t, x, p, u)).reshape(-1)

    f = residual(y)
    for _ in range(max_iter):
        size = float(np.max(np.abs(f)))
        if size <= tol * (1.0 + float(np.max(np.abs(y)))):
            return y
        J = model.jacobian(t, y, p, u)
        try:
            dy = -np.linalg.solve(J, f)
        except np.linalg.LinAlgError:
            raise NotFoundError("no equilibrium found: the Jacobian is singular at the current point "
                             f"{np.array2string(y, precision=4)}; give another guess") from None
        lam = 1.0
        while lam > 1e-8:
            trial = y + lam * dy
            f_trial = residual(trial)
            if np.all(np.isfinite(f_trial)) and np.max(np.abs(f_trial)) < (1 - 1e-4 * lam) * size:
                break
            lam *= 0.5
        else:
            break
        y, f = trial, f_trial
    size = float(np.max(np.abs(f)))
    if size <= tol * (1.0 + float(np.max(np.abs(y)))):
        return y
    raise NotFoundError(f"no equilibrium found from the guess: |f| = {size:.3e} after {max_iter} Newton steps "
                     f"(at {np.array2string(y, precision=4)}); give another guess")


# -- finite-time growth -----------------------------------------------------------------------
def finite_time_growth(blocks: np.ndarray) -> float:
    """log10 of the largest singular value of ``S_{M-1} ··· S_0``: how much the most amplified
    perturbation of y(a) grows over the horizon (an instability and conditioning indicator).

    Accumulated with log-scaling, so it never overflows.
    """
    S = np.asarray(blocks, dtype=float)
    n, _, M = S.shape
    if not np.all(np.isfinite(S)):
        return math.inf
    # The product as a tree of pairwise products (a few batched matmuls instead of M small ones),
    # every partial product renormalized (its scale kept as a log): the directions that shrink are
    # lost to rounding, but the largest singular value -- the one wanted -- is not.
    P = np.array(np.moveaxis(S[:, :n, :], 2, 0), order="C")  # P[i] = S_i, a copy scaled in place
    log_scale = 0.0
    while True:
        size = np.abs(P).max(axis=(1, 2))
        if not size.all():
            return -math.inf
        P /= size[:, None, None]
        log_scale += float(np.log(size).sum())
        if len(P) == 1:
            break
        # Later segments multiply from the left: (S_1 S_0), (S_3 S_2), ...; an odd last one waits.
        paired = P[1::2] @ P[0:len(P) - 1:2]
        P = np.concatenate([paired, P[-1:]]) if len(P) % 2 else paired
    return (log_scale + math.log(float(np.linalg.norm(P[0], 2)))) / math.log(10.0)


# -- Hopf criticality ---------------------------------------------------------------------------------
def _multilinear_forms(model):
    """CasADi functions of the second and third derivative forms of f in y at (y, p, u):
    B(y, p, u, a, b) = Σ ∂²f/∂y_j∂y_k a_j b_k and C(y, p, u, a, b, c) likewise, exact by AD."""
    import casadi as ca

    cached = model.__dict__.get("_multilinear_forms")
    if cached is not None:
        return cached
    y, p, u, t = model.y, model.p, model.u, model.t
    n = model.n_states
    a, b, c = (ca.SX.sym(name, n) for name in ("a", "b", "c"))
    f = ca.substitute(model.f, t, ca.SX(0.0))
    first = ca.jtimes(f, y, a)
    second = ca.jtimes(first, y, b)
    third = ca.jtimes(second, y, c)
    forms = (ca.Function("hopf_B", [y, p, u, a, b], [second]), ca.Function("hopf_C", [y, p, u, a, b, c], [third]))
    model.__dict__["_multilinear_forms"] = forms
    return forms


def first_lyapunov_coefficient(model, y, p, u=None, omega: float | None = None) -> float:
    """The first Lyapunov coefficient l₁ at a Hopf point (y, p) of dy/dt = f(y, p, u) (Kuznetsov,
    Elements of Applied Bifurcation Theory, (3.20)): with A q = iωq, Aᵀp = -iωp, p̄ᵀq = 1,

        l₁ = Re[p̄ᵀC(q, q, q̄) - 2 p̄ᵀB(q, A⁻¹B(q, q̄)) + p̄ᵀB(q̄, (2iωI - A)⁻¹B(q, q))] / (2ω),

    from the model's exact second and third derivatives.  l₁ < 0: supercritical (a stable cycle
    is born on the unstable side of the equilibrium); l₁ > 0: subcritical (an unstable cycle
    exists on the stable side: a hard loss of stability)."""
    u = np.zeros(len(model.inputs)) if u is None else np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    p = np.asarray(p, dtype=float)
    A = model.jacobian(0.0, y, p, u)
    values, vectors = np.linalg.eig(A)
    if omega is None:
        k = int(np.argmax(np.where(values.imag > 0, -np.abs(values.real), -np.inf)))
    else:
        k = int(np.argmin(np.abs(values - 1j * abs(omega))))
    lam = values[k]
    omega = abs(lam.imag)
    q = vectors[:, k] if lam.imag > 0 else vectors[:, k].conj()
    left_values, left_vectors = np.linalg.eig(A.T)
    pk = int(np.argmin(np.abs(left_values + 1j * omega)))
    pv = left_vectors[:, pk]
    pv = pv / np.conj(np.vdot(pv, q))  # p̄ᵀq = 1 (np.vdot conjugates its first argument)
    B_form, C_form = _multilinear_forms(model)

    def B(a, b):
        real = lambda x, z: np.array(B_form(y, p, u, x, z)).reshape(-1)  # noqa: E731
        return (real(a.real, b.real) - real(a.imag, b.imag)) + 1j * (real(a.real, b.imag) + real(a.imag, b.real))

    def C(a, b, c):
        real = lambda x, z, w: np.array(C_form(y, p, u, x, z, w)).reshape(-1)  # noqa: E731
        out = np.zeros(y.size, dtype=complex)
        for pa, xa in ((1, a.real), (1j, a.imag)):
            for pb, xb in ((1, b.real), (1j, b.imag)):
                for pc, xc in ((1, c.real), (1j, c.imag)):
                    out += pa * pb * pc * real(xa, xb, xc)
        return out

    n = y.size
    h11 = np.linalg.solve(A, B(q, q.conj()))
    h20 = np.linalg.solve(2j * omega * np.eye(n) - A, B(q, q))
    value = np.vdot(pv, C(q, q, q.conj())) - 2.0 * np.vdot(pv, B(q, h11)) + np.vdot(pv, B(q.conj(), h20))
    return float(value.real / (2.0 * omega))


def hopf_criticality(l1: float, scale: float = 1.0) -> str:
    """'supercritical', 'subcritical', or 'degenerate' when l₁ is zero to rounding (a Bautin point
    is near: the third-order terms decide nothing)."""
    if not math.isfinite(l1) or abs(l1) <= 1e-10 * max(scale, 1.0):
        return "degenerate"
    return "supercritical" if l1 < 0 else "subcritical"
