"""Benchmark suite: newton, ipopt, kalnins-lestingi and scipy at matched accuracy on a set of problems.

Writes CSV files to benchmarks/results/ and the page docs/benchmarks.md with its figures
(docs/benchmarks_chain.png, docs/benchmarks_horizon.png, docs/benchmarks_segments.png).

Problems
--------
(a) ``table4-set1-fdv``: the undamped, linear 2-DOF chain with a self-excited force over 100 s
    (exact solution by matrix exponential).
(b) Table 10 set 1, combination 4, case d (nonlinear, damped 2-DOF) over 100 s, conditions read off
    a CVODES IVP (rtol = atol = 1e-12) from y(a) = (0.01, 0.7, 0.02, 0.8): x1, x2 at a; v1, v2 at b.
(c) Table 12 (3-DOF) combination 4, case d over 50 s, y(a) = (0.01, 0.7, 0.02, 0.8, 0.8, 0.9),
    x1, x2, x3 at a; v1, v2, v3 at b.
(d) chains of N = 2, 5, 10, 20, 50 equal masses over 100 s (parameters in CHAIN below), conditions
    manufactured from an IVP: displacements at a, velocities at b.
(e) problem (b) over 10, 30, 100, 300, 1000 s, manufactured again for each horizon.
Also: one segment against many (where M = 1 fails, the smallest M each method needs; with the
bundled ``divergence-2dof``) and cost against the number of segments at a fixed step.

Error (ARCHITECTURE, "Verification, tolerances and errors"): on 2001 uniform points, per state
max |y - y_ref| / max |y_ref|, the largest over the states.  Reference: newton with CVODES at
rtol = atol = 1e-12; it is checked against the same solve at rtol = atol = 1e-14 and, where the two
differ by more than a tenth of the target, the 1e-14 solve is the reference.

Matched accuracy (target 1e-6): the RK4 methods share one step h (their discrete solution is the
same, whatever the segments): h is predicted from the error of a first solve with the order-4 error
model and refined until the error is <= the target; then each method gets the fastest of a few
segment counts.  scipy: for a few uniform initial meshes, solve_bvp's ``tol`` is tightened down a
ladder until the error is <= the target; the fastest mesh wins.  Timings are medians of warm calls
(jit: after a first, compiling call into the fresh cache of this run).

Run from the repository root:
    .venv/bin/python benchmarks/bench_suite.py            # the full suite, about 20 minutes
    .venv/bin/python benchmarks/bench_suite.py --quick    # a reduced set, a few minutes
"""

from __future__ import annotations

import os
import sys
import tempfile

CHILD = "--child" in sys.argv
if __name__ == "__main__" and not CHILD:  # imported (bench_accuracy.py), it leaves the caller's cache alone
    CACHE_DIR = tempfile.mkdtemp(prefix="casbvp-suite-cache-")
    os.environ["CASBVP_CACHE"] = CACHE_DIR  # before casbvp is imported; children inherit it

import argparse
import datetime
import json
import math
import platform
import resource
import shutil
import signal
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

import casbvp
from casbvp.solvers.shooting import Transcription, default_segments

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
DOCS = ROOT / "docs"
sys.path.insert(0, str(ROOT / "tests"))
from reference import TABLE10, TABLE12, exact_linear, manufactured, thesis_chain

TARGET = 1e-6
N_POINTS = 2001
REF_TOL = 1e-12      # the ARCHITECTURE reference
CHECK_TOL = 1e-14    # its check
RK4_METHODS = ("newton", "ipopt", "kalnins-lestingi")
# newton with casbvp's eighth-order fixed step (integrator="rk8"), measured as a method of its own:
# it solves other discrete equations than the RK4 methods, so it gets its own step.
RK8_METHOD = "newton-rk8"
JIT_METHODS = ("newton", "ipopt", RK8_METHOD)
INTEGRATOR_OF = {RK8_METHOD: "rk8"}
SCIPY_TOLS = (1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 5e-7, 2e-7, 1e-7, 5e-8, 2e-8, 1e-8, 5e-9, 2e-9, 1e-9, 5e-10, 2e-10,
              1e-10)
SCIPY_MAX_NODES = 1_000_000
# Chains: m = 1 kg, k = 100 N/m, c = 0.02 Ns/m, k3 = 100 N/m^3, alpha = beta = 0.01, gamma = 0 on
# every element / mass; y(a): x_i = 0.05 i/N m, v_i = 0.1 i/N m/s (a ramp).
CHAIN = {"m": 1.0, "k": 100.0, "k3": 100.0, "c": 0.02, "c3": 0.0, "alpha": 0.01, "beta": 0.01, "gamma": 0.0}
CHAIN_T = 100.0
CHAIN_X, CHAIN_V = 0.05, 0.1
CHAIN_SEGMENTS = 20
CHAIN_REF_SEGMENTS = 50
CHAIN_MEMORY_LIMIT = 10 * 2**30   # bytes of address space per chain run
CHAIN_LIMIT = 120.0               # s, wall-clock limit of ipopt, kalnins-lestingi and scipy at N = 50
HORIZON_Y0 = (0.01, 0.7, 0.02, 0.8)


def log(message: str) -> None:
    stamp = time.strftime("%H:%M:%S")
    print(f"[{stamp}] {message}", flush=True)


def load_average():
    return [round(x, 2) for x in os.getloadavg()]


# =====================================================================================================
# Problems
# =====================================================================================================
class Problem:
    """A BVP of the suite with what the measurements need to know about it."""

    def __init__(self, key, label, bvp, *, exact=None, ivp=None, spec=None, notes=()):
        self.key, self.label, self.bvp = key, label, bvp
        self.exact, self.ivp, self.spec, self.notes = exact, ivp, spec, list(notes)
        self.a, self.b = bvp.interval
        self.T = self.b - self.a
        self.t = np.linspace(self.a, self.b, N_POINTS)
        omega, growth = bvp.horizon_rates()
        self.omega, self.growth = float(omega), float(growth)
        self.reference = None       # samples (n, 2001) errors are measured against
        self.reference_info = {}


def problem_a() -> Problem:
    bvp = casbvp.load("table4-set1-fdv")
    A, B, C = (np.asarray(x, float) for x in (bvp.bc.A, bvp.bc.B, bvp.bc.C))
    exact = exact_linear(bvp.model, bvp.param_vector, A, B, C, *bvp.interval)
    return Problem("a", "(a) table4-set1-fdv, 2-DOF linear undamped, 100 s", bvp, exact=exact,
                   spec={"kind": "a"})


def problem_b(T: float = 100.0, key: str | None = None) -> Problem:
    model = thesis_chain(TABLE10[1], 4, "d")
    bvp, ivp = manufactured(model, list(HORIZON_Y0), 0.0, float(T), ("x1", "x2"), integrator="cvodes",
                            rtol=1e-12, atol=1e-12)
    bvp = bvp.replace(title=f"Table 10 set 1, combination 4, case d, manufactured, {T:g} s")
    return Problem(key or "b", f"(b) Table 10 set 1 comb. 4 case d, 2-DOF nonlinear, {T:g} s", bvp, ivp=ivp,
                   spec={"kind": "b", "T": float(T)})


def problem_c() -> Problem:
    model = thesis_chain(TABLE12, 4, "d")
    bvp, ivp = manufactured(model, [0.01, 0.7, 0.02, 0.8, 0.8, 0.9], 0.0, 50.0, ("x1", "x2", "x3"),
                            integrator="cvodes", rtol=1e-12, atol=1e-12)
    bvp = bvp.replace(title="Table 12 combination 4, case d, manufactured, 50 s")
    return Problem("c", "(c) Table 12 comb. 4 case d, 3-DOF nonlinear, 50 s", bvp, ivp=ivp, spec={"kind": "c"})


def chain_model(N: int):
    return casbvp.chain(**{key: [value] * N for key, value in CHAIN.items()})


def problem_chain(N: int) -> Problem:
    model = chain_model(N)
    i = np.arange(1, N + 1)
    ya = np.zeros(2 * N)
    ya[0::2] = CHAIN_X * i / N
    ya[1::2] = CHAIN_V * i / N
    bvp, ivp = manufactured(model, ya, 0.0, CHAIN_T, tuple(f"x{j}" for j in i), integrator="cvodes",
                            rtol=1e-12, atol=1e-12)
    bvp = bvp.replace(title=f"chain of {N} masses, manufactured, {CHAIN_T:g} s")
    return Problem(f"chain-{N}", f"(d) chain N = {N}", bvp, ivp=ivp, spec={"kind": "chain", "N": N})


def problem_chain_rejected(which: str, N: int = 5) -> Problem:
    """Chain choices that were tried first and rejected because the reference does not solve them."""
    if which == "c0.5":
        params = dict(CHAIN, c=0.5)
        model = casbvp.chain(**{key: [value] * N for key, value in params.items()})
        i = np.arange(1, N + 1)
        ya = np.zeros(2 * N)
        ya[0::2] = CHAIN_X * i / N
        ya[1::2] = CHAIN_V * i / N
        bvp, ivp = manufactured(model, ya, 0.0, CHAIN_T, tuple(f"x{j}" for j in i), integrator="cvodes",
                                rtol=1e-12, atol=1e-12)
        label = f"chain N = {N} with c = 0.5 Ns/m (manufactured ramp conditions)"
    else:
        model = chain_model(N)
        bc = casbvp.LinearBC.from_values(model, {f"x{j}": 0.01 for j in range(1, N + 1)},
                                         {f"v{j}": 0.05 for j in range(1, N + 1)})
        bvp, ivp = casbvp.BVP(model, (0.0, CHAIN_T), bc), None
        label = f"chain N = {N}, x_i(a) = 0.01 m, v_i(b) = 0.05 m/s given directly"
    return Problem(f"chain-{N}-{which}", label, bvp, ivp=ivp, spec={"kind": "rejected", "which": which, "N": N})


def problem_divergence() -> Problem:
    return Problem("divergence", "divergence-2dof (bundled), 100 s", casbvp.load("divergence-2dof"),
                   spec={"kind": "divergence"})


def build_problem(spec: dict) -> Problem:
    kind = spec["kind"]
    if kind == "a":
        return problem_a()
    if kind == "b":
        return problem_b(spec["T"], spec.get("key"))
    if kind == "c":
        return problem_c()
    if kind == "chain":
        return problem_chain(spec["N"])
    if kind == "divergence":
        return problem_divergence()
    raise ValueError(kind)


# =====================================================================================================
# Errors and references
# =====================================================================================================
def rel_error(samples, reference) -> float:
    """Max over states of max_t |y - y_ref| / max_t |y_ref| (inf when not finite)."""
    if samples is None or reference is None:
        return math.nan
    samples = np.asarray(samples, dtype=float)
    if samples.shape != reference.shape or not np.all(np.isfinite(samples)):
        return math.inf
    scale = np.max(np.abs(reference), axis=1)
    scale = np.where(scale > 0, scale, 1.0)
    return float(np.max(np.max(np.abs(samples - reference), axis=1) / scale))


def sample(sol, t):
    if not np.all(np.isfinite(sol.y_nodes)):
        return None
    try:
        with np.errstate(all="ignore"):
            values = np.array(sol(t), dtype=float)
    except Exception:  # noqa: BLE001 - a failed run's last iterate may not be evaluable
        return None
    return values if np.all(np.isfinite(values)) else None


def make_reference(p: Problem, *, segments=None, guess=None, check=True, only_check=False) -> None:
    """The ARCHITECTURE reference (newton, CVODES 1e-12), its check at 1e-14, and the exact solution.

    ``only_check``: the 1e-14 solve alone is the reference (large chains, where the 1e-12 one has been
    shown too inaccurate on the smaller ones and both would cost minutes).
    """
    segments = segments or max(default_segments(p.bvp), 20)
    if only_check:
        started = time.perf_counter()
        r14 = casbvp.solve(p.bvp, "newton", integrator="cvodes", rtol=CHECK_TOL, atol=CHECK_TOL, segments=segments,
                           guess=guess, throw=False, estimate_error=False)
        seconds = time.perf_counter() - started
        p.reference = sample(r14, p.t) if r14.success else None
        p.reference_info = {"segments": segments, "status_1e-12": "not computed", "status_1e-14": r14.status.value,
                            "seconds_1e-14": seconds, "iterations_1e-14": r14.stats["iterations"],
                            "conditioning": r14.conditioning, "ref12_vs_ref14": math.nan,
                            "guess": "zeros" if guess is None else "RK4 newton solution",
                            "reference": "cvodes 1e-14 (only)" if p.reference is not None else "none (reference failed)"}
        log(f"  reference {p.key}: cvodes 1e-14 only, {r14.status.value} in {seconds:.1f} s, M = {segments}, "
            f"cond {r14.conditioning:.2e}")
        return
    started = time.perf_counter()
    r12 = casbvp.solve(p.bvp, "newton", integrator="cvodes", rtol=REF_TOL, atol=REF_TOL, segments=segments,
                       guess=guess, throw=False, estimate_error=False)
    seconds12 = time.perf_counter() - started
    info = {"segments": segments, "status_1e-12": r12.status.value, "seconds_1e-12": seconds12,
            "iterations_1e-12": r12.stats["iterations"], "conditioning": r12.conditioning,
            "guess": "zeros" if guess is None else "RK4 newton solution"}
    R12 = sample(r12, p.t) if r12.success else None
    chosen, which = R12, "cvodes 1e-12"
    if check and r12.success:
        started = time.perf_counter()
        # From the same guess as the 1e-12 solve, not from its answer: started there, Newton would stop at
        # once (that answer already meets tol = 1e-9 with the 1e-14 flow) however far from the 1e-14
        # solution it is on an ill-conditioned problem.
        r14 = casbvp.solve(p.bvp, "newton", integrator="cvodes", rtol=CHECK_TOL, atol=CHECK_TOL, segments=segments,
                           guess=guess, throw=False, estimate_error=False)
        info.update({"status_1e-14": r14.status.value, "seconds_1e-14": time.perf_counter() - started})
        R14 = sample(r14, p.t) if r14.success else None
        info["ref12_vs_ref14"] = rel_error(R12, R14) if R14 is not None else math.nan
        if R14 is not None and info["ref12_vs_ref14"] > TARGET / 10:
            chosen, which = R14, "cvodes 1e-14"
            p.notes.append(f"the CVODES 1e-12 reference differs from the 1e-14 one by {info['ref12_vs_ref14']:.1e} "
                           f"(conditioning {r12.conditioning:.1e}): errors are measured against the 1e-14 solve")
    else:
        info["ref12_vs_ref14"] = math.nan
    if p.exact is not None:
        E = p.exact(p.t)
        info["ref12_vs_exact"] = rel_error(R12, E)
        info["chosen_vs_exact"] = rel_error(chosen, E)
    if p.ivp is not None and chosen is not None:
        # Not an independent check: the IVP and the reference use the same CVODES.
        info["ivp_vs_reference"] = rel_error(sample(p.ivp, p.t), chosen)
    info["reference"] = which if chosen is not None else "none (reference failed)"
    p.reference, p.reference_info = chosen, info
    log(f"  reference {p.key}: {which}, {info['status_1e-12']} in {seconds12:.1f} s, M = {segments}, "
        f"cond {r12.conditioning:.2e}, 1e-12 vs 1e-14: {info['ref12_vs_ref14']:.1e}")


# =====================================================================================================
# Timing helpers
# =====================================================================================================
def forget_kept_sweeps(result) -> None:
    """Drop the last sensitivity sweep that a casbvp solution's flow maps keep for reuse within a
    solve (solvers/shooting.py: the corrector's last Jacobian serves the tangent, the estimate and
    the multipliers).  The flow maps outlive the solve, so a repeat of the very same solve would
    find its final sweeps there and take less time than any solve of a new problem does: the
    conditioning check's coarser Jacobian (5 % of (b)), and on a linear problem such as (a) its one
    Newton sweep, from the same guess every time (more than half of the solve)."""
    from casbvp.solvers.shooting import forget_sweep

    flow = getattr(result, "_flow", None)
    if flow is None:
        return
    for each in (flow, flow.__dict__.get("_refined"), flow.__dict__.get("_coarsened")):  # accuracy._companion's
        if each is not None:
            forget_sweep(each)


def median_run(call, repeats: int):
    """(median seconds, all seconds, result of the median run); each run as a first solve."""
    times, results = [], []
    for _ in range(max(1, repeats)):
        started = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - started)
        results.append(result)
        forget_kept_sweeps(result)
    order = np.argsort(times)
    return float(statistics.median(times)), times, results[int(order[len(times) // 2])]


def nice_divisors(K: int, candidates) -> list[int]:
    return [M for M in candidates if K % M == 0]


def round_up(K: float, L: int) -> int:
    return int(max(L, math.ceil(K / L - 1e-9) * L))


def solve_rk4(bvp, method, M, K, jit, **extra):
    """A fixed-step solve with K steps in all over M segments (`RK8_METHOD`: newton with rk8).

    Without newton's fallback: a failed solve at these settings is measured as a failure, not as
    whatever more segments or continuation would have rescued."""
    a, b = bvp.interval
    if method in INTEGRATOR_OF:
        method, extra = "newton", {"integrator": INTEGRATOR_OF[method], **extra}
    return casbvp.solve(bvp, method, segments=M, step=(b - a) / K, jit=jit, throw=False, estimate_error=False,
                        fallback=None, **extra)


def run_summary(sol, seconds, times, p: Problem, first=None, first_seconds=None) -> dict:
    s = sol.stats
    samples = sample(sol, p.t)
    row = {"status": sol.status.value, "success": bool(sol.success), "segments": len(sol.t_nodes) - 1,
           "max_residual": float(sol.max_residual), "iterations": int(s.get("iterations", 0)),
           "jacobian_evaluations": int(s.get("jacobian_evaluations", 0)),
           "wall_median_s": seconds, "wall_min_s": min(times), "repeats": len(times),
           "build_s": float(s.get("build_seconds", math.nan)), "solve_s": float(s.get("solve_seconds", math.nan)),
           "error": rel_error(samples, p.reference) if p.reference is not None else math.nan,
           "conditioning": float(sol.conditioning)}
    if p.exact is not None:
        row["error_vs_exact"] = rel_error(samples, p.exact(p.t))
    if first is not None:
        row["first_call_s"] = first_seconds
        row["compile_s"] = float(first.stats.get("compile_seconds", 0.0))
        row["compile_c_s"] = first.stats.get("compile_c_seconds")
        row["compiled"] = bool(first.stats.get("compiled", False))
    return row


def time_rk4(p: Problem, method, M, K, jit, repeats, slow_after=math.inf, **extra) -> tuple[dict, object]:
    """A first call (compiling with jit), then the median of ``repeats`` warm calls -- none when the
    first call took longer than ``slow_after`` seconds (its time then stands for the run)."""
    started = time.perf_counter()
    first = solve_rk4(p.bvp, method, M, K, jit, **extra)
    first_seconds = time.perf_counter() - started
    if first_seconds > slow_after:
        seconds, times, sol = first_seconds, [first_seconds], first
    else:
        # Calls of a second or more: one warm call is enough (and keeps the suite's run time in bounds).
        warm = repeats if first_seconds - float(first.stats.get("compile_seconds", 0.0)) < 0.7 else 1
        seconds, times, sol = median_run(lambda: solve_rk4(p.bvp, method, M, K, jit, **extra), warm)
    row = run_summary(sol, seconds, times, p, first, first_seconds)
    row["warm_repeats"] = 0 if first_seconds > slow_after else len(times)
    row.update({"method": method, "jit": jit, "step": p.T / K, "steps": K,
                "first_call_extra_s": first_seconds - seconds})
    return row, sol


def limit_ratio(row) -> float:
    """Solve time over the sensitivity sweeps it took (iterations that reused a Jacobian take none)."""
    sweeps = row.get("jacobian_evaluations") or row.get("iterations")
    return row["solve_s"] / (sweeps * row["sweep_s"]) if sweeps else math.nan


def sweep_seconds(p: Problem, M, K, Y, integrator="rk4") -> float:
    """Median time of one state-plus-sensitivity sweep over [a, b] with the compiled flow."""
    tr = Transcription(p.bvp, segments=M, integrator=integrator, step=p.T / K, jit=True)
    q = tr.q_base
    started = time.perf_counter()
    tr.flow.sensitivities(Y, q)
    once = time.perf_counter() - started
    if once > 1.0:  # long sweeps: one is enough (the library was already loaded and run by the solve)
        return once
    repeats = int(min(7, max(3, 2.0 / max(once, 1e-6))))
    seconds, _, _ = median_run(lambda: tr.flow.sensitivities(Y, q), repeats)
    return seconds


# =====================================================================================================
# Matched accuracy: RK4 step, segments, scipy settings
# =====================================================================================================
def step_multiple(K: float, candidates=(10, 20, 50, 100, 200, 400)) -> int:
    """Total RK4 steps are a multiple of this, so that (most of) the segment candidates divide them:
    the least common multiple of the candidates, without the largest ones while it exceeds K / 8."""
    wanted = sorted(candidates)
    while wanted:
        L = math.lcm(*wanted)
        if L <= max(40, K / 8):
            return L
        wanted.pop()
    return 40


def tune_steps(p: Problem, jit: bool, trials_out: list, target=TARGET, max_trials=7, start_K=None,
               candidates=(10, 20, 50, 100, 200, 400), method="newton", order=4, start_h_omega=0.1,
               max_h_omega=1.0) -> dict:
    """Total fixed steps K with error <= target (the first that reaches it), or the best reached.

    Starts at casbvp's default step for the integrator (h * omega_max = 0.1 for RK4, 0.5 for RK8)
    and predicts K with the model err ~ K^-order (aiming at 0.7 target); a floor (error no longer
    falling like K^-order) ends the search.  Steps stay within h * omega_max <= max_h_omega.
    """
    def multiple(K):
        return step_multiple(K, candidates)

    K = start_K or round_up(p.T * p.omega / start_h_omega, multiple(p.T * p.omega / start_h_omega))
    K_min = round_up(p.T * p.omega / max_h_omega, 20)
    tried = {}
    best = None
    for _ in range(max_trials):
        M = max(nice_divisors(K, (20, 10, 8, 5, 4, 2, 1)))
        started = time.perf_counter()
        sol = solve_rk4(p.bvp, method, M, K, jit)
        seconds = time.perf_counter() - started
        err = rel_error(sample(sol, p.t), p.reference)
        tried[K] = err
        trials_out.append({"problem": p.key, "what": f"step (order {order})", "method": method, "steps": K, "step": p.T / K,
                           "segments": M, "status": sol.status.value, "error": err, "seconds": seconds})
        log(f"    {p.key} {method}: h = {p.T / K:.5g} s (K = {K}) error {err:.2e} {sol.status.value}")
        if sol.success and math.isfinite(err) and (best is None or err < best[1]):
            best = (K, err)
        ok = sol.success and err <= target
        if not (sol.success and math.isfinite(err) and err > 0):
            K = round_up(K * 2, multiple(K * 2))
            continue
        predicted = K * (err / (0.7 * target)) ** (1.0 / order)
        if ok:
            smaller = [k for k in tried if k < K]
            if predicted < 0.8 * K and max(K_min, predicted) < 0.8 * K and not smaller:
                K = round_up(max(predicted, K_min), multiple(predicted))
                if K in tried:
                    break
                continue
            break
        previous = [k for k in tried if k < K]
        if previous:
            k0 = max(previous)
            # Halving h should divide the error by 2^order; less than a third of that is a floor (the
            # reference's own accuracy), once the error is small enough to be in the asymptotic range.
            if tried[k0] / err < (K / k0) ** order / 3 and err < 1e-3:
                break
        K_next = round_up(min(max(predicted, 1.25 * K), 4 * K), multiple(predicted))
        if K_next in tried or K_next > 4_000_000:
            break
        K = K_next
    reached = [k for k, e in tried.items() if e <= target]
    if reached:
        K_chosen = min(reached)
        return {"steps": K_chosen, "error": tried[K_chosen], "reached": True}
    K_chosen, err = best if best else (max(tried), math.nan)
    return {"steps": K_chosen, "error": err, "reached": False}


def tune_rk8_steps(p: Problem, trials_out: list, candidates=(10, 20, 50, 100, 200, 400), jit=True) -> dict:
    """`tune_steps` for newton with rk8: order 8, from casbvp's default h * omega_max = 0.5, within
    h * omega_max <= 3 (RK8 is stable to about 6 on the imaginary axis)."""
    return tune_steps(p, jit, trials_out, candidates=candidates, method=RK8_METHOD, order=8, start_h_omega=0.5,
                      max_h_omega=3.0)


def segment_candidates(K: int, T: float, wanted) -> list[int]:
    return [M for M in wanted if K % M == 0 and T / M >= 0.05]


def measure_rk4_methods(p: Problem, K: int, seg_wanted, repeats, rows_out, trials_out, methods=RK4_METHODS,
                        nojit=("newton", "ipopt")) -> dict:
    """Fastest segment count per method (warm, jit for newton and ipopt), then no-jit at that count."""
    best = {}
    candidates = segment_candidates(K, p.T, seg_wanted)
    for method in methods:
        jit = method in JIT_METHODS
        variants = []
        fastest = math.inf
        for M in candidates:
            row, sol = time_rk4(p, method, M, K, jit, repeats, slow_after=max(2.0, 20 * fastest))
            trials_out.append({"problem": p.key, "what": "segments", "method": method, "jit": jit, "segments": M,
                               "steps": K, "status": row["status"], "error": row["error"],
                               "seconds": row["wall_median_s"], "compile_s": row.get("compile_s")})
            log(f"    {p.key} {method:16s} jit={jit!s:5s} M = {M:5d}: {row['wall_median_s'] * 1e3:9.2f} ms "
                f"{row['status']} error {row['error']:.2e}")
            variants.append((row, sol))
            if row["success"]:
                fastest = min(fastest, row["wall_median_s"])
            if row["wall_median_s"] > 10 * fastest:
                break  # the cost grows with M from here on: larger counts are not tried
        # Solved, and as accurate as the others (on an ill-conditioned problem `solved` can be far off).
        good = [v for v in variants if v[0]["success"]]
        if good:
            best_error = min(v[0]["error"] for v in good)
            good = [v for v in good if v[0]["error"] <= 2 * best_error + 1e-300]
        row, sol = min(good or variants, key=lambda v: v[0]["wall_median_s"])
        row = dict(row, problem=p.key, segment_candidates=" ".join(map(str, candidates)))
        if method in ("newton", RK8_METHOD) and sol.success:
            Y = sol.y_nodes[:, :-1]
            row["sweep_s"] = sweep_seconds(p, row["segments"], K, Y, INTEGRATOR_OF.get(method, "rk4"))
            row["limit_ratio"] = limit_ratio(row)
        rows_out.append(row)
        best[(method, jit)] = row
        if method in nojit:
            r2, _ = time_rk4(p, method, row["segments"], K, False, repeats)
            r2 = dict(r2, problem=p.key, segment_candidates=str(row["segments"]))
            rows_out.append(r2)
            best[(method, False)] = r2
            log(f"    {p.key} {method:16s} jit=False M = {row['segments']:5d}: {r2['wall_median_s'] * 1e3:9.2f} ms")
    return best


# -- scipy -----------------------------------------------------------------------------------------------
def numpy_chain(model, params):
    """Vectorized right-hand side and analytic Jacobian of a casbvp chain in numpy (for solve_bvp)."""
    N = model.n_states // 2

    def get(key):
        return np.array([params[f"{key}[{i}]"] for i in range(1, N + 1)], dtype=float)[:, None]

    m, k, k3, c, c3, al, be, ga = (get(key) for key in ("m", "k", "k3", "c", "c3", "alpha", "beta", "gamma"))
    ix, iv = np.arange(0, 2 * N, 2), np.arange(1, 2 * N, 2)

    def parts(y):
        x, v = y[ix], y[iv]
        zero = np.zeros((1, y.shape[1]))
        return x, v, x - np.vstack([zero, x[:-1]]), v - np.vstack([zero, v[:-1]]), zero

    def fun(t, y):
        x, v, dx, dv, zero = parts(y)
        e = k * dx + k3 * dx**3 + c * dv + c3 * dv * dx**2
        out = np.empty_like(y)
        out[ix] = v
        out[iv] = (al * x + be * v + ga * x**2 * v - e + np.vstack([e[1:], zero])) / m
        return out

    def fun_jac(t, y):
        x, v, dx, dv, zero = parts(y)
        P = k + 3 * k3 * dx**2 + 2 * c3 * dv * dx
        Q = c + c3 * dx**2
        J = np.zeros((2 * N, 2 * N, y.shape[1]))
        J[ix, iv] = 1.0
        J[iv, ix] = (al + 2 * ga * x * v - P - np.vstack([P[1:], zero])) / m
        J[iv, iv] = (be + ga * x**2 - Q - np.vstack([Q[1:], zero])) / m
        J[iv[1:], ix[:-1]] = P[1:] / m[1:]
        J[iv[1:], iv[:-1]] = Q[1:] / m[1:]
        J[iv[:-1], ix[1:]] = P[1:] / m[:-1]
        J[iv[:-1], iv[1:]] = Q[1:] / m[:-1]
        return J

    return fun, fun_jac


def check_numpy_chain(bvp, fun, fun_jac) -> float:
    import casadi as ca

    model = bvp.model
    f = ca.Function("f", [model.t, model.y, model.p, model.u], [model.f, ca.jacobian(model.f, model.y)])
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(3):
        y = rng.normal(scale=0.5, size=(model.n_states, 1))
        fv, Jv = f(0.0, y, bvp.param_vector, ca.DM(0, 1))
        worst = max(worst, float(np.max(np.abs(np.array(fv) - fun(0.0, y)))),
                    float(np.max(np.abs(np.array(Jv) - fun_jac(0.0, y)[:, :, 0]))))
    return worst


class DirectScipy:
    """solve_bvp called directly with numpy functions and analytic Jacobians (no casbvp in the loop)."""

    def __init__(self, p: Problem):
        from scipy.integrate import solve_bvp

        self.solve_bvp = solve_bvp
        bvp = p.bvp
        self.fun, self.fun_jac = numpy_chain(bvp.model, bvp.params)
        self.check = check_numpy_chain(bvp, self.fun, self.fun_jac)
        assert self.check < 1e-9, f"numpy chain differs from the casbvp model by {self.check}"
        A, B, C = (np.asarray(x, float) for x in (bvp.bc.A, bvp.bc.B, bvp.bc.C))
        self.bc = lambda ya, yb: A @ ya + B @ yb - C
        self.bc_jac = lambda ya, yb: (A, B)
        self.n, self.a, self.b = bvp.n_states, p.a, p.b

    def __call__(self, nodes: int, tol: float):
        x = np.linspace(self.a, self.b, nodes)
        return self.solve_bvp(self.fun, self.bc, x, np.zeros((self.n, nodes)), fun_jac=self.fun_jac,
                              bc_jac=self.bc_jac, tol=tol, max_nodes=SCIPY_MAX_NODES)


def scipy_meshes(p: Problem, densities) -> list[int]:
    periods = p.T * p.omega / (2 * math.pi)
    return sorted({round(d * periods) + 1 for d in densities})


def tune_scipy(p: Problem, densities, repeats, trials_out, target=TARGET, tols=SCIPY_TOLS,
               max_seconds=60.0) -> dict | None:
    """Per initial mesh the loosest tol reaching the target (direct solve_bvp), timed; the fastest mesh.

    When no mesh reaches the target, the setting with the smallest error is timed and returned with
    ``reached=False``.
    """
    direct = DirectScipy(p)
    timed, unreached = [], []
    spent_start = time.perf_counter()
    start = 0
    for nodes in scipy_meshes(p, densities):
        history = []   # (error, final nodes, tol)
        reached = False
        # A finer initial mesh needs at most the tol the previous one needed: start three rungs looser.
        for index, tol in enumerate(tols[start:], start=start):
            started = time.perf_counter()
            res = direct(nodes, tol)
            seconds = time.perf_counter() - started
            err = rel_error(res.sol(p.t), p.reference) if res.sol is not None else math.inf
            if res.status == 0:
                history.append((err, int(res.x.size), tol))
            trials_out.append({"problem": p.key, "what": "scipy", "method": "scipy-direct", "initial_nodes": nodes,
                               "scipy_tol": tol, "status": int(res.status), "final_nodes": int(res.x.size),
                               "error": err, "seconds": seconds})
            log(f"    {p.key} scipy mesh {nodes:7d} tol {tol:<6g} -> {res.x.size:7d} nodes, status {res.status}, "
                f"error {err:.2e}, {seconds:.2f} s")
            if res.status == 0 and err <= target:
                med, times, res = median_run(lambda nodes=nodes, tol=tol: direct(nodes, tol), repeats)
                timed.append({"initial_nodes": nodes, "scipy_tol": tol, "direct_median_s": med,
                              "direct_min_s": min(times), "final_nodes": int(res.x.size), "niter": int(res.niter),
                              "error": rel_error(res.sol(p.t), p.reference), "reached": True})
                start = max(0, index - 3)
                reached = True
                break
            # A floor: the mesh doubled over the last three tolerances but the error did not halve (the
            # reference's own accuracy, or rounding).
            floor = False
            if len(history) >= 4:
                e_old, n_old, _ = history[-4]
                floor = history[-1][1] >= 2 * n_old and min(e for e, _, _ in history[-3:]) > 0.5 * e_old
            if floor or res.status != 0 or seconds > max_seconds / 4:
                break
        if not reached and history:
            err, final, tol = min(history)
            unreached.append({"initial_nodes": nodes, "scipy_tol": tol, "error": err, "final_nodes": final,
                              "reached": False})
        if time.perf_counter() - spent_start > max_seconds:
            break
    if timed:
        return min(timed, key=lambda t: t["direct_median_s"])
    if not unreached:
        return None
    best = min(unreached, key=lambda t: t["error"])
    med, times, res = median_run(lambda: direct(best["initial_nodes"], best["scipy_tol"]), repeats)
    best.update({"direct_median_s": med, "direct_min_s": min(times), "final_nodes": int(res.x.size),
                 "niter": int(res.niter), "error": rel_error(res.sol(p.t), p.reference)})
    return best


def scipy_adapter_options(nodes, tol, segments):
    return {"integrator": "cvodes", "rtol": 1e-12, "atol": 1e-12, "scipy_tol": tol, "mesh": nodes,
            "segments": segments}


def time_scipy_adapter(p: Problem, nodes, tol, repeats, segments=None) -> dict:
    segments = segments or max(default_segments(p.bvp), 20)
    options = scipy_adapter_options(nodes, tol, segments)

    def call():
        return casbvp.solve(p.bvp, "scipy", throw=False, estimate_error=False, **options)

    started = time.perf_counter()
    first = call()
    first_seconds = time.perf_counter() - started
    seconds, times, sol = median_run(call, repeats)
    row = run_summary(sol, seconds, times, p, first, first_seconds)
    backend = sol.stats.get("backend", {})
    # The time that is scipy's: solve_seconds (solve_bvp and sampling the nodes); the wall time adds
    # casbvp's CVODES check of the result, which is the judge's cost, not scipy's.
    row.update({"method": "scipy", "jit": False, "initial_nodes": nodes, "scipy_tol": tol,
                "final_nodes": backend.get("final_nodes"), "scipy_status": backend.get("return_status"),
                "time_s": row["solve_s"]})
    return row


# =====================================================================================================
# Child processes (chains: time limits, memory limit, peak memory of their own)
# =====================================================================================================
def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB: VmHWM of the address space exec created.

    Not ``getrusage(RUSAGE_SELF).ru_maxrss``: on Linux that keeps the high-water mark of the forked copy
    of the parent across ``execve``, so a child would report at least its parent's memory.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def child_main(spec: dict) -> None:
    resource.setrlimit(resource.RLIMIT_AS, (CHAIN_MEMORY_LIMIT, CHAIN_MEMORY_LIMIT))
    p = build_problem(spec["problem"])
    method, M, K = spec["method"], spec.get("segments"), spec.get("steps")
    out = {"method": method}
    try:
        if method == "scipy-direct":
            direct = DirectScipy(p)
            started = time.perf_counter()
            res = direct(spec["initial_nodes"], spec["scipy_tol"])
            seconds = time.perf_counter() - started
            samples = res.sol(p.t) if res.sol is not None else None
            out.update({"status": "solved" if res.status == 0 else f"scipy status {res.status}",
                        "success": bool(res.status == 0), "iterations": int(res.niter), "time_s": seconds,
                        "wall_median_s": seconds, "initial_nodes": spec["initial_nodes"],
                        "scipy_tol": spec["scipy_tol"], "final_nodes": int(res.x.size), "scipy_status": int(res.status),
                        "message": str(res.message)})
            if samples is not None and np.all(np.isfinite(samples)):
                np.save(spec["samples_file"], samples)
            out["peak_rss_mb"] = peak_rss_mb()
            print("RESULT " + json.dumps(out, default=float), flush=True)
            return
        if method == "scipy":
            options = scipy_adapter_options(spec["initial_nodes"], spec["scipy_tol"], M)
            started = time.perf_counter()
            sol = casbvp.solve(p.bvp, "scipy", throw=False, estimate_error=False, **options)
            seconds = time.perf_counter() - started
            out.update(run_summary(sol, seconds, [seconds], p))
            backend = sol.stats.get("backend", {})
            out.update({"initial_nodes": spec["initial_nodes"], "scipy_tol": spec["scipy_tol"],
                        "final_nodes": backend.get("final_nodes"), "scipy_status": backend.get("return_status"),
                        "time_s": out["solve_s"]})
        else:
            jit = bool(spec["jit"])
            started = time.perf_counter()
            first = solve_rk4(p.bvp, method, M, K, jit)
            first_seconds = time.perf_counter() - started
            repeats = spec["repeats"]
            if first.stats["solve_seconds"] > spec.get("long_solve_s", 5.0):
                # Long solves: one warm call after a compiling first call; without jit the first call
                # is already warm (nothing is compiled) and stands for the run.
                repeats = 1 if jit else 0
            if repeats:
                seconds, times, sol = median_run(lambda: solve_rk4(p.bvp, method, M, K, jit), repeats)
            else:
                seconds, times, sol = first_seconds, [first_seconds], first
            out.update(run_summary(sol, seconds, times, p, first, first_seconds))
            out["warm_repeats"] = repeats
            out.update({"jit": jit, "step": p.T / K, "steps": K})
            if spec.get("sweep") and sol.success:
                out["sweep_s"] = sweep_seconds(p, M, K, sol.y_nodes[:, :-1], INTEGRATOR_OF.get(method, "rk4"))
                out["limit_ratio"] = limit_ratio(out)
        samples = sample(sol, p.t)
        if samples is not None:
            np.save(spec["samples_file"], samples)
            if spec.get("guess_file"):
                np.save(spec["guess_file"], sol(np.linspace(p.a, p.b, spec["guess_nodes"] + 1)))
    except MemoryError:
        out.update({"status": "memory", "success": False,
                    "message": f"MemoryError with an address-space limit of {CHAIN_MEMORY_LIMIT / 2**30:.0f} GiB"})
    out["peak_rss_mb"] = peak_rss_mb()
    print("RESULT " + json.dumps(out, default=float), flush=True)


def run_child(spec: dict, limit: float) -> dict:
    result = _run_child(spec, limit)
    for key in ("jit", "initial_nodes", "scipy_tol", "segments"):
        if key in spec and result.get(key) is None:
            result[key] = spec[key]
    return result


def _run_child(spec: dict, limit: float) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)]
    started = time.perf_counter()
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=limit)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return {"method": spec["method"], "status": "time_limit", "success": False, "time_limit_s": limit,
                "process_seconds": time.perf_counter() - started}
    for line in reversed(stdout.splitlines()):
        if line.startswith("RESULT "):
            result = json.loads(line[len("RESULT "):])
            result["process_seconds"] = time.perf_counter() - started
            result["time_limit_s"] = limit
            return result
    last = next((x for x in reversed(stderr.splitlines()) if x.strip()), "")
    return {"method": spec["method"], "status": "crashed", "success": False, "time_limit_s": limit,
            "message": f"exit code {proc.returncode}: {last[:300]}", "process_seconds": time.perf_counter() - started}


# =====================================================================================================
# Sections
# =====================================================================================================
class Suite:
    def __init__(self, quick: bool):
        self.quick = quick
        self.repeats = 2 if quick else 3
        self.seg_wanted = (10, 50, 200) if quick else (10, 20, 50, 100, 200, 400)
        self.scipy_densities = (20, 60) if quick else (10, 20, 40, 80)
        self.matched = []       # one row per problem x method (and no-jit variants)
        self.trials = []        # every tuning trial
        self.references = []
        self.problems = {}
        self.summary = {}
        self.one_segment = []
        self.segments_rows = []
        self.chain_rows = []
        self.horizon_rows = []
        self.started = time.perf_counter()
        self.load_start = load_average()
        self.work = Path(tempfile.mkdtemp(prefix="casbvp-suite-work-"))

    # -- matched accuracy on one small problem ------------------------------------------------------
    def matched_problem(self, p: Problem, *, seg_wanted=None, densities=None, section="matched") -> dict:
        log(f"{p.label}")
        self.problems[p.key] = p
        make_reference(p)
        self.references.append({"problem": p.key, "label": p.label, **p.reference_info,
                                "omega_max": p.omega, "growth": p.growth})
        seg_wanted = seg_wanted or self.seg_wanted
        tuned = tune_steps(p, jit=False, trials_out=self.trials, candidates=seg_wanted)
        K = tuned["steps"]
        rows = []
        best = measure_rk4_methods(p, K, seg_wanted, self.repeats, rows, self.trials)
        tuned8 = tune_rk8_steps(p, self.trials, seg_wanted)
        best.update(measure_rk4_methods(p, tuned8["steps"], seg_wanted, self.repeats, rows, self.trials,
                                        methods=(RK8_METHOD,), nojit=()))
        sc = tune_scipy(p, densities or self.scipy_densities, self.repeats, self.trials,
                        target=TARGET if tuned["reached"] else max(TARGET, 1.5 * tuned["error"]),
                        max_seconds=45.0)
        if sc is not None:
            row = time_scipy_adapter(p, sc["initial_nodes"], sc["scipy_tol"], self.repeats)
            row.update({"problem": p.key, "direct_median_s": sc.get("direct_median_s"),
                        "direct_error": sc.get("error"), "direct_final_nodes": sc.get("final_nodes"),
                        "reached": sc["reached"]})
            rows.append(row)
            log(f"    {p.key} scipy adapter: solve {row['solve_s']:.3f} s (wall incl. check {row['wall_median_s']:.3f} s),"
                f" direct solve_bvp {sc.get('direct_median_s', math.nan):.3f} s, error {row['error']:.2e}, "
                f"casbvp status {row['status']}")
        for row in rows:
            row.setdefault("section", section)
            row["rk4_target_reached"] = tuned["reached"]
            row["step_target_reached"] = (tuned8 if row["method"] == RK8_METHOD else tuned)["reached"]
            row["label"] = p.label
        self.matched.extend(rows)
        return {"K": K, "tuned": tuned, "K8": tuned8["steps"], "tuned8": tuned8, "rows": rows, "best": best,
                "scipy": sc}

    # -- (a), (b), (c) --------------------------------------------------------------------------------
    def section_matched(self):
        for factory in (problem_a, problem_b, problem_c):
            p = factory()
            self.summary[p.key] = self.matched_problem(p)
            self.one_segment_study(p, self.summary[p.key]["K"])

    # -- one segment against many ------------------------------------------------------------------------
    def one_segment_study(self, p: Problem, K: int, ladder=(1, 2, 5, 10, 20, 50, 100, 200, 500)):
        log(f"  segments needed: {p.key}")
        candidates = [M for M in ladder if K % M == 0]
        methods = ("newton", "ipopt", "kalnins-lestingi", "scipy")
        sc = self.summary.get(p.key, {}).get("scipy")
        for method in methods:
            if method == "scipy" and sc is None:
                continue
            first_ok = None
            for M in candidates:
                started = time.perf_counter()
                if method == "scipy":
                    sol = casbvp.solve(p.bvp, "scipy", throw=False, estimate_error=False,
                                       **scipy_adapter_options(sc["initial_nodes"], sc["scipy_tol"], M))
                else:
                    sol = solve_rk4(p.bvp, method, M, K, method in JIT_METHODS)
                seconds = time.perf_counter() - started
                err = rel_error(sample(sol, p.t), p.reference)
                self.one_segment.append({"problem": p.key, "label": p.label, "method": method, "segments": M,
                                         "status": sol.status.value, "success": bool(sol.success), "error": err,
                                         "iterations": sol.stats.get("iterations"),
                                         "max_residual": float(sol.max_residual),
                                         "conditioning": float(sol.conditioning), "seconds": seconds,
                                         "steps": K if method != "scipy" else None})
                log(f"    {p.key} {method:16s} M = {M:4d}: {sol.status.value:20s} error {err:.2e}")
                if sol.success:
                    first_ok = M
                    break
            if first_ok is None:
                log(f"    {p.key} {method}: no segment count in {candidates} solved")

    # -- cost against segments ---------------------------------------------------------------------------
    def section_segments(self):
        p = problem_b(100.0, key="b-segments")
        log("cost against the number of segments, (b) 100 s, h = 0.01 s")
        make_reference(p, check=False)
        K = 10_000
        Ms = (1, 10, 100, 1000) if self.quick else (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)
        for method, jit in (("newton", True), ("newton", False), ("ipopt", True), ("kalnins-lestingi", False)):
            for M in Ms:
                if method == "ipopt" and M > 2000:
                    continue
                row, _ = time_rk4(p, method, M, K, jit, self.repeats)
                row.update({"problem": p.key})
                self.segments_rows.append(row)
                log(f"    {method:16s} jit={jit!s:5s} M = {M:5d}: wall {row['wall_median_s'] * 1e3:9.2f} ms, "
                    f"solve {row['solve_s'] * 1e3:9.2f} ms, {row['status']}, {row['iterations']} it, error {row['error']:.1e}")

    # -- (e) horizons --------------------------------------------------------------------------------------
    def section_horizons(self):
        horizons = (10.0, 100.0) if self.quick else (10.0, 30.0, 100.0, 300.0, 1000.0)
        for T in horizons:
            if T == 100.0 and "b" in self.summary:
                # Problem (b) itself: reuse its measurements.
                self.summary["b-100s"] = self.summary["b"]
                for row in [r for r in self.matched if r["problem"] == "b"]:
                    self.matched.append(dict(row, problem="b-100s", section="horizon"))
                for row in [r for r in self.one_segment if r["problem"] == "b"]:
                    self.one_segment.append(dict(row, problem="b-100s"))
                self.problems["b-100s"] = self.problems["b"]
                continue
            p = problem_b(T, key=f"b-{T:g}s")
            result = self.matched_problem(p, seg_wanted=self.horizon_segments(T), section="horizon",
                                          densities=self.scipy_densities)
            self.summary[p.key] = result
            if T >= 100:
                self.one_segment_study(p, result["K"])

    def horizon_segments(self, T):
        """Segment candidates with the same segment lengths at every horizon: 10, 5, 2, 1, 0.5, 0.25 s."""
        lengths = (10.0, 2.0, 0.5) if self.quick else (10.0, 5.0, 2.0, 1.0, 0.5, 0.25)
        return tuple(sorted({max(1, round(T / length)) for length in lengths}))

    # -- one-segment failure on the bundled divergence problem -------------------------------------------
    def section_divergence(self):
        p = problem_divergence()
        log(p.label)
        make_reference(p)
        self.references.append({"problem": p.key, "label": p.label, **p.reference_info, "omega_max": p.omega,
                                "growth": p.growth})
        K = round_up(p.T * p.omega / 0.1, 200)
        self.problems[p.key] = p
        self.one_segment_study(p, K)

    # -- (d) chains ---------------------------------------------------------------------------------------
    def section_chains(self):
        Ns = (2, 5) if self.quick else (2, 5, 10, 20, 50)
        if not self.quick:
            for which in ("c0.5", "direct"):
                p = problem_chain_rejected(which)
                log(f"  rejected choice: {p.label}")
                make_reference(p, segments=CHAIN_REF_SEGMENTS, check=False)
                self.references.append({"problem": p.key, "label": p.label, **p.reference_info,
                                        "omega_max": p.omega, "growth": p.growth, "rejected": True})
        tune_N = 2 if self.quick else 5
        log(f"chains: step tuned on N = {tune_N}")
        p10 = problem_chain(tune_N)
        guess_sol = solve_rk4(p10.bvp, "newton", CHAIN_REF_SEGMENTS,
                              round_up(p10.T * p10.omega / 0.1, 200), False)
        make_reference(p10, segments=CHAIN_REF_SEGMENTS, guess=guess_sol)
        tuned = tune_steps(p10, jit=False, trials_out=self.trials)
        K = tuned["steps"]
        if K % CHAIN_SEGMENTS:
            K = round_up(K, 200)
        # Without jit: every trial step is other generated code, and the compiles would cost more than the solves.
        tuned8 = tune_rk8_steps(p10, self.trials, jit=False)
        K8 = tuned8["steps"] if tuned8["steps"] % CHAIN_SEGMENTS == 0 else round_up(tuned8["steps"], CHAIN_SEGMENTS)
        sc = tune_scipy(p10, (20,), 1, self.trials, max_seconds=60.0, tols=SCIPY_TOLS[4:])
        self.summary["chain_tuning"] = {"N": tune_N, "K": K, "tuned": tuned, "K8": K8, "tuned8": tuned8, "scipy": sc}
        for N in Ns:
            spec_p = {"kind": "chain", "N": N}
            p = problem_chain(N)
            self.problems[p.key] = p
            default_K = round_up(p.T * p.omega / 0.1, 200)  # casbvp's default step, h * omega_max = 0.1
            limit = CHAIN_LIMIT if N >= 50 else 300.0
            results = []
            samples = {}
            runs = [("newton", True, K, True, "matched"), (RK8_METHOD, True, K8, True, "matched"),
                    ("newton", False, K, False, "matched"), ("ipopt", True, K, False, "matched"),
                    ("kalnins-lestingi", False, K, False, "matched")]
            if N >= 20:  # a sweep without jit costs too much here: see the note on the page
                runs = [r for r in runs if r[0] != "newton" or r[1]]
            if N >= 50 or (self.quick and N == tune_N):
                runs.insert(1, ("newton", True, default_K, True, "default"))
            for method, jit, steps, sweep, step_kind in runs:
                tag = f"{method}-{'jit' if jit else 'nojit'}-{steps}"
                run_limit = 300.0 if method in ("newton", RK8_METHOD) else limit
                spec = {"problem": spec_p, "method": method, "jit": jit, "segments": CHAIN_SEGMENTS, "steps": steps,
                        "repeats": self.repeats, "sweep": sweep, "samples_file": str(self.work / f"{p.key}-{tag}.npy"),
                        "guess_file": (str(self.work / f"{p.key}-guess.npy")
                                       if (method == "newton" and jit and step_kind == "matched") else None),
                        "guess_nodes": CHAIN_REF_SEGMENTS}
                log(f"  chain N = {N}: {method} jit={jit} K = {steps} (limit {run_limit:g} s)")
                result = run_child(spec, run_limit)
                result.update({"N": N, "tag": tag, "steps": steps, "step": CHAIN_T / steps, "step_kind": step_kind})
                results.append(result)
                samples[tag] = spec["samples_file"]
                log(f"    -> {result.get('status')} wall {result.get('wall_median_s', math.nan):.2f} s, first call "
                    f"{result.get('first_call_s', math.nan):.2f} s (compile {result.get('compile_s', math.nan):.2f} s), "
                    f"{result.get('iterations')} it, peak {result.get('peak_rss_mb', math.nan):.0f} MiB")
            # scipy: solve_bvp called directly for every N (casbvp's `scipy` method, which evaluates the
            # Jacobians on every right-hand-side call, only up to N = 5).
            for method in ("scipy-direct", "scipy") if (sc is not None) else ():
                if method == "scipy" and N > 5:
                    continue
                spec = {"problem": spec_p, "method": method, "segments": CHAIN_REF_SEGMENTS,
                        "initial_nodes": sc["initial_nodes"], "scipy_tol": sc["scipy_tol"],
                        "samples_file": str(self.work / f"{p.key}-{method}.npy")}
                log(f"  chain N = {N}: {method} mesh {sc['initial_nodes']} tol {sc['scipy_tol']:g} (limit {limit:g} s)")
                result = run_child(spec, limit)
                result.update({"N": N, "tag": method, "step_kind": "matched"})
                results.append(result)
                samples[method] = spec["samples_file"]
                log(f"    -> {result.get('status')} solve {result.get('time_s', math.nan):.2f} s, "
                    f"peak {result.get('peak_rss_mb', math.nan):.0f} MiB")
            # The reference, started from the newton solution.
            guess_path = self.work / f"{p.key}-guess.npy"
            guess = np.load(guess_path) if guess_path.exists() else None
            make_reference(p, segments=CHAIN_REF_SEGMENTS, guess=guess, check=not self.quick, only_check=N >= 20)
            self.references.append({"problem": p.key, "label": p.label, **p.reference_info, "omega_max": p.omega,
                                    "growth": p.growth})
            for result in results:
                path = Path(samples[result["tag"]])
                result["error"] = rel_error(np.load(path), p.reference) if path.exists() and p.reference is not None \
                    else math.nan
                result["reference_seconds"] = p.reference_info.get("seconds_1e-12")
                self.chain_rows.append(result)
            log(f"  chain N = {N} errors: " + ", ".join(f"{r['tag']} {r['error']:.1e}" for r in results))

    # -- run everything ------------------------------------------------------------------------------------
    def run(self, only=None):
        sections = [("matched", self.section_matched), ("segments", self.section_segments),
                    ("divergence", self.section_divergence), ("horizons", self.section_horizons),
                    ("chains", self.section_chains)]
        self.section_seconds = {}
        for name, call in sections:
            if only and name not in only:
                continue
            started = time.perf_counter()
            call()
            self.section_seconds[name] = time.perf_counter() - started
            log(f"section {name} took {self.section_seconds[name]:.0f} s")
        self.total_seconds = time.perf_counter() - self.started
        self.load_end = load_average()


# =====================================================================================================
# Output
# =====================================================================================================
def environment() -> dict:
    import casadi
    import scipy

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=ROOT, check=False).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--", "casbvp"], capture_output=True, text=True,
                                    cwd=ROOT, check=False).stdout.strip())
    except OSError:
        commit, dirty = "", None
    compiler = subprocess.run(["cc", "--version"], capture_output=True, text=True, check=False).stdout.splitlines()
    return {"date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"), "cpu": cpu,
            "cores": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "casbvp": casbvp.__version__, "casadi": casadi.__version__, "scipy": scipy.__version__,
            "numpy": np.__version__, "compiler": compiler[0] if compiler else "?", "commit": commit,
            "casbvp_modified": dirty}


def write_csv(name: str, rows: list[dict]) -> Path:
    import pandas as pd

    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / name
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


# =====================================================================================================
# The page and its figures
# =====================================================================================================
METHOD_LABEL = {("scipy-direct", False): "solve_bvp direct", ("newton", True): "newton (jit)", ("newton", False): "newton (no jit)",
                (RK8_METHOD, True): "newton (jit, rk8)", ("ipopt", True): "ipopt (jit)",
                ("ipopt", False): "ipopt (no jit)", ("kalnins-lestingi", False): "kalnins-lestingi",
                ("scipy", False): "scipy (casbvp method)"}


def _ok(value) -> bool:
    return value is not None and not (isinstance(value, float) and not math.isfinite(value))


def fmt_s(value) -> str:
    if not _ok(value):
        return "–"
    value = float(value)
    if value < 1e-3:
        return f"{value * 1e6:.0f} µs"
    if value < 1.0:
        return f"{value * 1e3:.1f} ms"
    return f"{value:.2f} s"


def fmt_e(value) -> str:
    return f"{float(value):.1e}" if _ok(value) else "–"


def fmt_x(value) -> str:
    return f"{float(value):.1f}×" if _ok(value) else "–"


def fmt_g(value, digits=3) -> str:
    return f"{float(value):.{digits}g}" if _ok(value) else "–"


def md_table(headers, rows) -> list[str]:
    def cell(x):
        return str(x).replace("|", "\\|").replace("\n", " ")

    out = ["| " + " | ".join(cell(h) for h in headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    out += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return out + [""]


def _rows(suite, problem, section=None):
    return [r for r in suite.matched if r["problem"] == problem and (section is None or r.get("section") == section)]


def _pick(rows, method, jit=None):
    for r in rows:
        if r["method"] == method and (jit is None or bool(r.get("jit")) == jit):
            return r
    return None


def _compile_cell(r) -> str:
    if not r.get("jit"):
        return "–"
    if not r.get("compiled") and r.get("method") == "ipopt":
        return "flow cached; NLP in first call"
    if not r.get("compiled"):
        return "cached"
    return fmt_s(r.get("compile_s"))


def _iterations_cell(r) -> str:
    """Iterations, with the Jacobians they took where quasi-Newton steps reused some."""
    iterations, jacobians = r.get("iterations"), r.get("jacobian_evaluations")
    if iterations is None:
        return "–"
    if jacobians and r.get("method") in ("newton", RK8_METHOD) and jacobians < iterations:
        return f"{iterations} ({jacobians} Jacobians)"
    return str(iterations)


def _sweeps_text(r) -> str:
    """'4 iterations', or '6 iterations, 2 Jacobians' where quasi-Newton steps reused some."""
    iterations, jacobians = r.get("iterations"), r.get("jacobian_evaluations")
    text = f"{iterations} iterations"
    return text + (f", {jacobians} Jacobians" if jacobians and jacobians < (iterations or 0) else "")


def _settings(r) -> str:
    if r["method"] == "scipy":
        return (f"mesh {r['initial_nodes']} → {r.get('final_nodes')} nodes, scipy_tol {r['scipy_tol']:g}")
    return f"M = {r['segments']}, h = {r['step']:.4g} s"


def headline(suite, key) -> dict:
    rows = _rows(suite, key)
    nj, nn, sc = _pick(rows, "newton", True), _pick(rows, "newton", False), _pick(rows, "scipy")
    n8 = _pick(rows, RK8_METHOD, True)
    out = {"newton_jit": nj, "newton_nojit": nn, "newton_rk8": n8, "scipy": sc}
    if nj and sc:
        out["ratio_direct"] = sc["direct_median_s"] / nj["wall_median_s"] if _ok(sc.get("direct_median_s")) else math.nan
        out["ratio_adapter"] = sc["time_s"] / nj["wall_median_s"]
    if n8 and sc:
        out["ratio_direct_rk8"] = (sc["direct_median_s"] / n8["wall_median_s"] if _ok(sc.get("direct_median_s"))
                                   else math.nan)
        out["ratio_adapter_rk8"] = sc["time_s"] / n8["wall_median_s"]
    if nn and sc:
        out["ratio_direct_nojit"] = sc["direct_median_s"] / nn["wall_median_s"] if _ok(sc.get("direct_median_s")) else math.nan
        out["ratio_adapter_nojit"] = sc["time_s"] / nn["wall_median_s"]
    return out


def segments_fit(suite) -> dict:
    """Power-law exponent of the solve time per iteration against M, per method (M >= 10)."""
    out = {}
    for (method, jit) in (("newton", True), ("newton", False), ("ipopt", True), ("kalnins-lestingi", False)):
        rows = [r for r in suite.segments_rows if r["method"] == method and bool(r["jit"]) == jit and r["success"]]
        if len(rows) < 3:
            continue
        M = np.array([r["segments"] for r in rows], float)
        per_it = np.array([r["solve_s"] / max(r["iterations"], 1) for r in rows])
        total = np.array([r["wall_median_s"] for r in rows])
        big = M >= 100
        slope = float(np.polyfit(np.log(M[big]), np.log(per_it[big]), 1)[0]) if big.sum() >= 2 else math.nan
        # Linear model t = alpha + beta * M fitted to M >= 10: the marginal cost of a segment (M = 1 is
        # off the line for kalnins-lestingi, whose small-M cost is Python overhead per RK4 stage).
        sel = M >= 10
        beta, alpha = np.polyfit(M[sel], per_it[sel], 1) if sel.sum() >= 2 else (math.nan, math.nan)
        out[(method, jit)] = {"M": M, "per_it": per_it, "total": total, "slope_large_M": slope,
                              "alpha": float(alpha), "beta": float(beta),
                              "ratio_last": float(per_it[-1] / per_it[M.argsort()[-2]]) if len(M) > 1 else math.nan,
                              "M_last": (int(M[M.argsort()[-2]]), int(M.max()))}
    return out


def figure_chain(suite, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5))
    series = [("newton-jit", "newton (jit), warm", "C0", "o-"), (RK8_METHOD, "newton (jit, rk8), warm", "C6", "P-"),
              ("newton-nojit", "newton (no jit)", "C1", "s-"),
              ("ipopt-jit", "ipopt (jit), warm", "C2", "^-"), ("kalnins-lestingi-nojit", "kalnins-lestingi", "C3", "v-"),
              ("scipy-direct", "solve_bvp direct", "C5", "D:"), ("scipy", "scipy (solve_bvp via casbvp)", "C4", "D-")]
    rows = suite.chain_rows
    matched = [r for r in rows if r.get("step_kind") == "matched"]
    for prefix, label, color, style in series:
        def mine(r, prefix=prefix):
            return r["tag"] == prefix if prefix.startswith("scipy") else r["tag"].startswith(prefix)

        pts = [(r["N"], r.get("time_s") if r["method"].startswith("scipy") else r["wall_median_s"]) for r in matched
               if mine(r) and r.get("success")]
        if pts:
            x, y = zip(*sorted(pts))
            ax.plot(x, y, style, color=color, label=label)
        stopped = [(r["N"], r["time_limit_s"]) for r in matched if mine(r)
                   and r.get("status") in ("time_limit", "memory", "crashed")]
        for N, limit in stopped:
            ax.plot([N], [limit], "x", color=color, markersize=11, markeredgewidth=2.5)
            ax.annotate("limit", (N, limit), textcoords="offset points", xytext=(6, -4), fontsize=8, color=color)
    comp = sorted((r["N"], r["compile_s"]) for r in matched if r["tag"].startswith("newton-jit") and _ok(r.get("compile_s")))
    if comp:
        x, y = zip(*comp)
        ax.plot(x, y, "o--", color="C0", alpha=0.6, label="newton: code generation + C compile (first call)")
    default = [r for r in rows if r.get("step_kind") == "default" and r.get("success")]
    for r in default:
        ax.plot([r["N"]], [r["wall_median_s"]], "*", color="C0", markersize=13,
                label=f"newton (jit), casbvp's default step h = {r['step']:.3g} s")
    ax.axhline(10.0, color="gray", linestyle=":", linewidth=1)
    Ns = sorted({r["N"] for r in rows})
    ax.text(Ns[-1], 11.5, "10 s target (N = 50)", color="gray", fontsize=8, ha="right")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(Ns)
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.get_xaxis().set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("number of masses N (states 2N)")
    ax.set_ylabel("time of one solve [s]")
    step = next((r["step"] for r in matched if r["tag"].startswith("newton-jit") and _ok(r.get("step"))), math.nan)
    step8 = next((r["step"] for r in matched if r["tag"].startswith(RK8_METHOD) and _ok(r.get("step"))), None)
    ax.set_title(f"Chains over 100 s at matched accuracy (RK4 h = {step:.3g} s"
                 + (f", rk8 h = {step8:.3g} s" if step8 else "") + f", M = {CHAIN_SEGMENTS})", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def figure_horizon(suite, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({r["problem"] for r in suite.matched if r.get("section") == "horizon"},
                  key=lambda k: float(k.split("-")[1][:-1]))
    Ts = [float(k.split("-")[1][:-1]) for k in keys]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    series = [("newton", True, "newton (jit)", "C0", "o-"), (RK8_METHOD, True, "newton (jit, rk8)", "C6", "P-"),
              ("newton", False, "newton (no jit)", "C1", "s-"), ("ipopt", True, "ipopt (jit)", "C2", "^-"), ("kalnins-lestingi", False, "kalnins-lestingi", "C3", "v-"),
              ("scipy", False, "scipy (solve_bvp via casbvp)", "C4", "D-"), ("direct", False, "solve_bvp direct", "C5", "D:")]
    for method, jit, label, color, style in series:
        xs, ys, es = [], [], []
        for T, key in zip(Ts, keys):
            rows = _rows(suite, key, "horizon") or _rows(suite, key)
            r = _pick(rows, "scipy" if method == "direct" else method, jit if method != "direct" else None)
            if r is None:
                continue
            t = r.get("direct_median_s") if method == "direct" else (r["time_s"] if method == "scipy" else r["wall_median_s"])
            e = r.get("direct_error") if method == "direct" else r.get("error")
            if _ok(t):
                xs.append(T)
                ys.append(t)
                es.append(e)
        if xs:
            ax.plot(xs, ys, style, color=color, label=label)
            ax2.plot(xs, es, style, color=color, label=label)
    ax2.axhline(TARGET, color="gray", linestyle=":", linewidth=1)
    # Limits from the data (the linear autoscale's lower limit can be negative, which a log axis
    # cannot show): a decade around the errors and the target.
    errors = [e for line in ax2.get_lines() for e in np.asarray(line.get_ydata(), float) if np.isfinite(e) and e > 0]
    ax2.set_ylim(min(errors + [TARGET]) / 3, max(errors + [TARGET]) * 3)
    ax2.text(Ts[0] if Ts else 10, TARGET * 1.2, "target 1e-6", color="gray", fontsize=8)
    for a, ylabel, title in ((ax, "time of one solve [s]", "Time at matched accuracy"),
                             (ax2, "max relative error (vs reference)", "Error reached")):
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("horizon b − a [s]")
        a.set_ylabel(ylabel)
        a.set_title(f"{title}, problem (b)", fontsize=10)
        a.grid(True, which="both", alpha=0.3)
        a.set_xticks(Ts)
        a.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
        a.get_xaxis().set_minor_formatter(matplotlib.ticker.NullFormatter())
        a.get_yaxis().set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def figure_segments(suite, fit, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    styles = {("newton", True): ("C0", "o-"), ("newton", False): ("C1", "s-"), ("ipopt", True): ("C2", "^-"),
              ("kalnins-lestingi", False): ("C3", "v-")}
    for key, data in fit.items():
        color, style = styles[key]
        order = np.argsort(data["M"])
        ax.plot(data["M"][order], data["per_it"][order], style, color=color, label=METHOD_LABEL[key])
    if fit:
        M = np.array(sorted({m for d in fit.values() for m in d["M"]}))
        ref = fit.get(("newton", True))
        if ref is not None:
            anchor = ref["per_it"][np.argsort(ref["M"])][-1]
            ax.plot(M, anchor * M / M.max(), "k:", linewidth=1, label="∝ M (linear)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("number of segments M")
    ax.set_ylabel("solve time per iteration [s]")
    ax.set_title("Problem (b), 100 s, fixed RK4 step h = 0.01 s (10 000 steps)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def write_page(suite, env, meta):
    DOCS.mkdir(parents=True, exist_ok=True)
    paths = []
    fit = segments_fit(suite)
    if suite.chain_rows:
        figure_chain(suite, DOCS / "benchmarks_chain.png")
        paths.append(DOCS / "benchmarks_chain.png")
    if any(r.get("section") == "horizon" for r in suite.matched):
        figure_horizon(suite, DOCS / "benchmarks_horizon.png")
        paths.append(DOCS / "benchmarks_horizon.png")
    if fit:
        figure_segments(suite, fit, DOCS / "benchmarks_segments.png")
        paths.append(DOCS / "benchmarks_segments.png")
    text = page_text(suite, env, meta, fit)
    page = DOCS / "benchmarks.md"
    page.write_text(text, encoding="utf-8")
    return [page, *paths]


def page_text(suite, env, meta, fit) -> str:
    L = []
    add = L.append
    quick = meta["quick"]
    add("# Benchmarks")
    add("")
    add("Speed of the four methods of casbvp — `newton`, `ipopt`, `kalnins-lestingi` and `scipy` (the adapter to "
        "`scipy.integrate.solve_bvp`) — measured as ratios at matched accuracy in one run of "
        "`benchmarks/bench_suite.py`, which wrote this page, its figures and the CSV files in `benchmarks/results/` "
        "(not kept in git). Every number below comes from that run" + (" (**--quick**: a reduced set)" if quick else "")
        + ".")
    add("")
    add("```sh")
    add(".venv/bin/python benchmarks/bench_suite.py           # the full suite (this page)")
    add(".venv/bin/python benchmarks/bench_suite.py --quick   # a reduced set, a few minutes")
    add("```")
    add("")
    add("## Machine and run")
    add("")
    total = meta["total_seconds"]
    rows = [("date", env["date"]), ("CPU", f"{env['cpu']}, {env['cores']} cores"),
            ("software", (f"casbvp {env['casbvp']}, CasADi {env['casadi']}, SciPy {env['scipy']}, "
                          f"NumPy {env['numpy']}, Python {env['python']}")),
            ("C compiler (jit)", env["compiler"]),
            ("commit", f"{env['commit']}" + (" (casbvp/ with uncommitted changes)" if env.get("casbvp_modified") else "")),
            ("load average (1, 5, 15 min)", f"{meta['load_start']} at the start, {meta['load_end']} at the end"),
            ("run time of the script", f"{total / 60:.1f} min (" + ", ".join(
                f"{k} {v:.0f} s" for k, v in meta["section_seconds"].items()) + ")")]
    L += md_table(["", ""], rows)
    add("The machine was shared: a load average near 1 before the run means another process kept about one of "
        "the two cores busy, so single timings are noisy (medians of warm repeats are given).")
    add("")

    # ---------------------------------------------------------------- targets
    add("## The project's targets")
    add("")
    ha, hb = headline(suite, "a"), headline(suite, "b")
    target_rows = []
    for key, h, name in (("a", ha, "(a) table4-set1-fdv"), ("b", hb, "(b) Table 10 comb. 4 d, 100 s")):
        nj, sc = h.get("newton_jit"), h.get("scipy")
        if not (nj and sc):
            continue
        n8 = h.get("newton_rk8")
        reached8 = bool(n8 and n8.get("step_target_reached") and n8.get("success"))
        ratios = {"rk4": h.get("ratio_direct") if nj.get("step_target_reached", True) else math.nan,
                  "rk8": h.get("ratio_direct_rk8") if reached8 else math.nan}
        met = sc.get("reached", True) and any(_ok(v) and v >= 20 for v in ratios.values())
        measured = (f"{fmt_x(h.get('ratio_direct'))} against solve_bvp called directly "
                    f"({fmt_s(sc.get('direct_median_s'))} / {fmt_s(nj['wall_median_s'])}); "
                    f"{fmt_x(h.get('ratio_adapter'))} against casbvp's `scipy` method; without jit "
                    f"{fmt_x(h.get('ratio_direct_nojit'))} (direct), {fmt_x(h.get('ratio_adapter_nojit'))} (method)")
        if n8:
            measured = (f"with `integrator=\"rk8\"` {fmt_x(h.get('ratio_direct_rk8'))} against solve_bvp called "
                        f"directly ({fmt_s(sc.get('direct_median_s'))} / {fmt_s(n8['wall_median_s'])}, error "
                        f"{fmt_e(n8.get('error'))}" + ("" if reached8 else ", target not reached") + "), "
                        f"{fmt_x(h.get('ratio_adapter_rk8'))} against casbvp's `scipy` method; with RK4 " + measured)
        verdict = "not met"
        if met:
            verdict = "met" + ("" if _ok(ratios["rk4"]) and ratios["rk4"] >= 20 else " with rk8")
        target_rows.append((f"newton (jit) ≥ 20× faster than scipy at max error 1e-6, {name}", measured, verdict))
    limit_rows = []
    for r in suite.matched:
        if r["method"] == "newton" and r.get("jit") and _ok(r.get("sweep_s")) and r.get("section") != "horizon-dup":
            limit_rows.append((r["problem"], r["sweep_s"], r.get("limit_ratio"), _sweeps_text(r)))
    for r in suite.chain_rows:
        if r["method"] == "newton" and r.get("jit") and _ok(r.get("sweep_s")):
            limit_rows.append((f"chain-{r['N']}" + ("" if r["step_kind"] == "matched" else " (default h)"),
                               r["sweep_s"], r.get("limit_ratio"), _sweeps_text(r)))
    seen, unique = set(), []
    for row in limit_rows:
        if row[0] not in seen and not row[0].startswith("b-100s"):
            seen.add(row[0])
            unique.append(row)
    heavy = [r for r in unique if r[1] >= 0.010 and _ok(r[2])]
    if unique:
        measured = (", ".join(f"{name}: {ratio:.2f} (sweep {fmt_s(sweep)}, {its})" for name, sweep, ratio, its in heavy)
                    if heavy else "no problem of this run has a sweep ≥ 10 ms")
        light = [r for r in unique if r[1] < 0.010 and _ok(r[2])]
        if light:
            measured += ("; below 10 ms (target does not apply): " +
                         ", ".join(f"{name} {ratio:.2f}" for name, sweep, ratio, its in light))
        verdict = ("met" if all(r[2] <= 2 for r in heavy) else "not met") if heavy else "n/a"
        target_rows.append(("limit ratio ≤ 2 for newton (RK4) where one sweep costs ≥ 10 ms", measured, verdict))
    c50 = [r for r in suite.chain_rows if r["N"] == 50]
    n50 = next((r for r in c50 if r["tag"].startswith("newton-jit") and r["step_kind"] == "matched"), None)
    d50 = next((r for r in c50 if r["tag"].startswith("newton-jit") and r["step_kind"] == "default"), None)
    r50 = next((r for r in c50 if r["tag"].startswith(RK8_METHOD)), None)
    if n50 or r50:
        def chain_text(r, what):
            return (f"{what} (h = {r['step']:.3g} s, error {fmt_e(r.get('error'))}): "
                    + (f"{fmt_s(r.get('wall_median_s'))} warm" if r.get("success") else f"{r.get('status')}"))

        def fast(r):
            return bool(r and r.get("success") and r["wall_median_s"] < 10)

        def accurate(r):
            return bool(r and _ok(r.get("error")) and r["error"] <= 1.5 * TARGET)

        parts = []
        if r50:
            parts.append(chain_text(r50, "newton (jit, rk8) at its matched step"))
        if n50:
            parts.append(chain_text(n50, "newton (jit, RK4) at the matched step"))
        if d50:
            parts.append(chain_text(d50, "RK4 at casbvp's default step"))
        best = [r for r in (r50, n50) if fast(r) and accurate(r)]
        if best:
            verdict = "met" + (" with rk8" if best[0] is r50 else "")
        elif any(fast(r) for r in (r50, n50, d50)):
            verdict = "met only at an error above 1e-6"
        else:
            verdict = "not met"
        target_rows.append(("chain N = 50 over 100 s solved in under 10 s", "; ".join(parts), verdict))
        # Judged on the configuration that met the 10 s (the target is about that solve); all are listed.
        def compile_text(name, r):
            c_alone = f", C compiler alone {fmt_s(r['compile_c_s'])}" if _ok(r.get("compile_c_s")) else ""
            return f"{name} {fmt_s(r['compile_s'])} (CasADi's code generation and C{c_alone})"

        comp = [(name, r) for name, r in (("rk8", r50), ("RK4", n50), ("RK4 default step", d50))
                if r and _ok(r.get("compile_s")) and r.get("compiled")]
        judged = best[0] if best else None
        verdict = "not met"
        if judged is not None and judged.get("compiled") and _ok(judged.get("compile_s")):
            verdict = ("met" if judged["compile_s"] < 30 else "not met") + (" with rk8" if judged is r50 else "")
        target_rows.append(("compile time of N = 50 reported separately and under 30 s",
                            "first call in a fresh cache: " + "; ".join(compile_text(name, r) for name, r in comp),
                            verdict))
    nf = fit.get(("newton", True))
    if nf:
        slopes = {METHOD_LABEL[k]: v["slope_large_M"] for k, v in fit.items()}
        met = all(_ok(s_) and s_ <= 1.15 for s_ in slopes.values())
        target_rows.append(("cost growing no faster than linearly in the number of segments",
                            "log-log slope of solve time per iteration against M (M ≥ 100): " +
                            ", ".join(f"{k} {v:.2f}" for k, v in slopes.items()),
                            "met" if met else "not met"))
    L += md_table(["target", "measured", "verdict"], target_rows)
    L += compile_flags_section()
    # 50x
    for key, h in (("a", ha), ("b", hb)):
        sc = h.get("scipy")
        rows = [(name, r) for name, r in (("RK4", h.get("newton_jit")), ("rk8", h.get("newton_rk8")))
                if r and r.get("success") and _ok(r.get("sweep_s"))]
        if not (sc and _ok(sc.get("direct_median_s")) and rows):
            continue
        need = sc["direct_median_s"] / 50
        parts = []
        for name, r in rows:
            sweeps = r["iterations"] * r["sweep_s"]
            parts.append(f"with {name} it takes {fmt_s(r['wall_median_s'])} ({sc['direct_median_s'] / r['wall_median_s']:.0f}×): "
                         f"{r['iterations']} iteration(s) × {fmt_s(r['sweep_s'])} per state-plus-sensitivity sweep make "
                         f"{fmt_s(sweeps)}, everything else {fmt_s(max(r['wall_median_s'] - sweeps, 0))}")
        name, r = min(rows, key=lambda nr: nr[1]["wall_median_s"])
        sweeps = r["iterations"] * r["sweep_s"]
        if r["wall_median_s"] <= need:
            verdict = f"50× is reached with {name}."
        elif sweeps > need:
            verdict = (f"Even with nothing but {name}'s sweeps the ratio would be {sc['direct_median_s'] / sweeps:.0f}×: "
                       "50× needs a cheaper sweep (fewer steps for the error: a higher order; or faster generated "
                       "code: the map is compiled serial, without SIMD) or fewer sweeps (a Jacobian reused across "
                       "iterations).")
        else:
            verdict = (f"{name}'s sweeps alone would allow {sc['direct_median_s'] / sweeps:.0f}×: what stands in the way "
                       "is the fixed cost of a solve (the sparse LU, building the transcription, the line search's "
                       "residual sweep, casbvp's residual check, Python between the calls).")
        add(f"*What 50× would take on ({key}).* solve_bvp takes {fmt_s(sc['direct_median_s'])}, so 50× means a "
            f"newton solve of {fmt_s(need)}; " + "; ".join(parts) + ". " + verdict)
        add("")

    # ---------------------------------------------------------------- method
    add("## How it was measured")
    add("")
    add("* **Error** (ARCHITECTURE, *Verification, tolerances and errors*): the trajectory `sol(t)` on 2001 uniform "
        "points of [a, b]; per state the largest |y − y_ref| divided by that state's largest |y_ref|; the largest over "
        "the states. For (a) the error against the exact solution (matrix exponential) is given as well.")
    add("* **Reference**: the same BVP solved by `newton` with CVODES at rtol = atol = 1e-12 with at least casbvp's "
        "default number of segments (one per period of the fastest linearized mode; 50 for the chains, started from "
        "the newton/RK4 solution). It is *checked* by the same solve at rtol = atol = 1e-14 started from the same guess; "
        "where the two differ by more than a tenth of the target (1e-7), errors are measured against the 1e-14 solve "
        "(the table of references says where). For the manufactured problems the IVP they were read off is not an "
        "independent check: the reference repeats the IVP's own CVODES error (they agree to ~1e-13 even where both are "
        "1e-3 off).")
    add("* **RK4 methods** (newton, ipopt, kalnins-lestingi) solve the same discrete equations, so they share one "
        "step: starting from casbvp's default step (h·ω_max = 0.1), newton is solved, the order-4 model "
        "err ∝ h⁴ predicts the step for 0.7 × target, and the prediction is solved again (at most 7 solves) until the "
        "error is ≤ 1e-6; the total number of steps is rounded up to a multiple of the segment candidates. If halving "
        "h no longer divides the error by about 16 (a floor set by the reference's own accuracy), the best error "
        "reached is reported instead and scipy is tuned to 1.5 × that floor. Each method then gets the fastest of the "
        "segment counts " + ", ".join(map(str, suite.seg_wanted)) + " (that divide the steps; a count stops being "
        "tried once one is 10× slower than the best). newton and ipopt run with `jit=True` (the RK4 flow map compiled "
        "to C); no-jit rows use the segment count of the jit row. `estimate_error=False` everywhere (solve_bvp has no "
        "such estimate).")
    add("* **newton (jit, rk8)**: `integrator=\"rk8\"`, casbvp's fixed-step eighth-order Runge–Kutta (the 12-stage "
        "formula of DOP853) in the same shooting machinery; its discrete equations are not RK4's, so its step is "
        "tuned on its own in the same way, from casbvp's default for it (h·ω_max = 0.5) with the order-8 model "
        "err ∝ h⁸ (and h·ω_max ≤ 3); then the fastest of the same segment counts.")
    add("* **scipy**: `solve_bvp` (4th-order collocation with mesh refinement) with analytic Jacobians, zero guess. "
        "For initial uniform meshes of " + ", ".join(map(str, suite.scipy_densities)) + " nodes per period of the "
        "fastest linearized mode, its `tol` goes down the ladder " + ", ".join(f"{t:g}" for t in SCIPY_TOLS) +
        " until the error is ≤ the target (or stops improving while the mesh doubles); the fastest mesh is kept. The "
        "tuning calls solve_bvp directly with numpy right-hand sides (checked against the casbvp model to 1e-9), and "
        "both that **direct** call and casbvp's **`scipy` method** (`scipy_tol`, `mesh=` node count) are timed at the "
        "chosen setting. The method is judged with `integrator=\"cvodes\", rtol = atol = 1e-12`, so that casbvp's check "
        "of the collocation solution (its defects at the shooting nodes against that flow, success ≤ tol = 1e-9) is not "
        "limited by the judge's own integrator; its time is `solve_seconds` (solve_bvp plus sampling the nodes), not "
        "the check.")
    add("* **Timing**: `time.perf_counter` around a full `casbvp.solve` call; a first call (with jit it generates C, "
        "compiles it into this run's fresh `CASBVP_CACHE` and loads it), then the median of "
        f"{suite.repeats} warm calls. *compile* is the C compilation of the first call (`stats['compile_seconds']`); "
        "*first call* is that call's wall time (for ipopt it includes compiling the NLP residual, which casbvp does not "
        "count as compile time); *build* and *solve* are `stats['build_seconds']` and `stats['solve_seconds']` of the "
        "median warm call; *total* is its wall time (build, solve and casbvp's residual check). The measured solves "
        "run with `fallback=None`: a failure at the given settings counts as one, not as what newton's fallback "
        "(more segments, continuation) would have rescued.")
    add("* **Limit ratio** (newton; the target is for RK4, rk8 rows show it too): solve time ÷ (sensitivity sweeps "
        "× one sweep), the sweep being `Transcription(bvp, segments=M, integrator=..., step=h, jit=True)"
        ".flow.sensitivities(Y, q)` at the solution's nodes with the same compiled library (median of several calls), "
        "and the sweeps counted by `stats['jacobian_evaluations']`. Where every iteration takes a Jacobian (small "
        "systems) that count is the number of iterations, as in the target's definition; on systems with many states "
        "newton continues on quasi-Newton (Broyden) steps once it contracts fast, which take a residual sweep and no "
        "Jacobian — counting them as sweeps would push the ratio below what the Jacobians cost. 1 means nothing but "
        "sensitivity sweeps; residual sweeps, the sparse LU and the convergence test add to it.")
    add("")

    # ---------------------------------------------------------------- matched tables
    def method_rows(rows, base):
        out = []
        for r in rows:
            label = METHOD_LABEL.get((r["method"], bool(r.get("jit"))), r["method"])
            if r["method"] == "scipy":
                t = r["time_s"]
                out.append((label, _settings(r), fmt_e(r["error"]), r.get("iterations"), "–", fmt_s(r.get("first_call_s")),
                            fmt_s(r.get("build_s")), fmt_s(r["solve_s"]), fmt_s(r["wall_median_s"]) + " (incl. check)",
                            fmt_x(t / base) if base else "–", f"{r['status']}"))
                if _ok(r.get("direct_median_s")):
                    out.append(("solve_bvp direct", f"same; {r.get('direct_final_nodes')} final nodes", fmt_e(r.get("direct_error")),
                                "", "–", "–", "–", fmt_s(r["direct_median_s"]), fmt_s(r["direct_median_s"]),
                                fmt_x(r["direct_median_s"] / base) if base else "–", "status 0" if r.get("reached") else
                                "target not reached"))
                continue
            t = r["wall_median_s"]
            extra = f"; limit ratio {r['limit_ratio']:.2f} (sweep {fmt_s(r['sweep_s'])})" if _ok(r.get("limit_ratio")) else ""
            out.append((label, _settings(r), fmt_e(r["error"]), _iterations_cell(r), _compile_cell(r),
                        fmt_s(r.get("first_call_s")), fmt_s(r["build_s"]), fmt_s(r["solve_s"]), fmt_s(t),
                        fmt_x(t / base) if base else "–", r["status"] + extra))
        return out

    headers = ["method", "settings", "error", "iterations", "compile", "first call", "build", "solve", "total",
               "÷ newton (jit)", "status"]
    add("## Matched accuracy: (a), (b), (c)")
    add("")
    add("Times are per solve; *÷ newton (jit)* is the time divided by newton's (jit) total: the speed-up of newton "
        "over that row. For scipy the time compared is solve_bvp's own (`solve_seconds`), not casbvp's check.")
    add("")
    for key in ("a", "b", "c"):
        rows = _rows(suite, key, "matched")
        if not rows:
            continue
        p = suite.problems[key]
        nj = _pick(rows, "newton", True)
        base = nj["wall_median_s"] if nj else None
        info = p.reference_info
        add(f"### {p.label}")
        add("")
        extra = ""
        if p.exact is not None:
            ex = [r.get("error_vs_exact") for r in rows if _ok(r.get("error_vs_exact"))]
            extra = (f" Against the exact solution the errors are {', '.join(fmt_e(e) for e in ex)} (same order as the "
                     f"table); the reference itself is {fmt_e(info.get('ref12_vs_exact'))} from it.")
        add(f"`{p.bvp.title}`: ω_max = {p.omega:.3g} rad/s, conditioning of the reference "
            f"{fmt_g(info.get('conditioning'))}; reference {info.get('reference')}.{extra}")
        add("")
        L += md_table(headers, method_rows(rows, base))
    # no-target rows
    add("scipy rows: *status* is casbvp's verdict on the collocation solution (its defects at the shooting nodes against "
        "CVODES 1e-12, tol = 1e-9); `residual_above_tol` there means solve_bvp's trajectory, though within the error "
        "target, is not continuous to 1e-9 at the nodes — it is not a failure of solve_bvp (which reports status 0).")
    add("")

    # ---------------------------------------------------------------- references
    add("## References")
    add("")
    ref_rows = []
    for r in suite.references:
        ref_rows.append((r["label"], r.get("status_1e-12"), r.get("segments"), fmt_s(r.get("seconds_1e-12")),
                         fmt_g(r.get("conditioning")), fmt_e(r.get("ref12_vs_ref14")), fmt_e(r.get("ref12_vs_exact")),
                         r.get("reference") + (" — choice rejected" if r.get("rejected") else "")))
    L += md_table(["problem", "CVODES 1e-12 status", "segments", "time", "conditioning", "1e-12 vs 1e-14",
                   "1e-12 vs exact", "errors measured against"], ref_rows)
    add("*conditioning* is casbvp's estimate of how much the scaled residual is amplified into relative errors of the "
        "node values. With tol = 1e-9 and a CVODES error near 1e-12 per segment, a conditioning of 1e9 leaves the "
        "1e-12 reference with errors of order 1e-3: exactly what the 1e-14 check shows at 1000 s.")
    add("")

    # ---------------------------------------------------------------- chains
    if suite.chain_rows:
        add("## (d) Chains of N masses over 100 s")
        add("")
        add(f"Every element: m = {CHAIN['m']:g} kg, k = {CHAIN['k']:g} N/m, k3 = {CHAIN['k3']:g} N/m³, "
            f"c = {CHAIN['c']:g} Ns/m, c3 = 0; every mass: alpha = {CHAIN['alpha']:g} N/m, beta = {CHAIN['beta']:g} Ns/m, "
            f"gamma = 0. Conditions: x_i(a) = {CHAIN_X:g}·i/N m at a and v_i(b) at b, read off a CVODES IVP "
            f"(rtol = atol = 1e-12) from x_i(a) = {CHAIN_X:g}·i/N m, v_i(a) = {CHAIN_V:g}·i/N m/s. "
            f"The fastest mode has ω ≈ 20 rad/s (about 320 periods over 100 s). RK4: {CHAIN_SEGMENTS} segments; "
            f"scipy's casbvp check: {CHAIN_REF_SEGMENTS} segments.")
        add("")
        ct = suite.summary.get("chain_tuning", {})
        tuned = ct.get("tuned", {})
        sc = ct.get("scipy") or {}
        add(f"Matched accuracy: the RK4 step was tuned on N = {ct.get('N')} (h = {CHAIN_T / ct['K']:.4g} s, error "
            f"{fmt_e(tuned.get('error'))}) and solve_bvp's setting on the same chain (mesh {sc.get('initial_nodes')}, "
            f"scipy_tol {sc.get('scipy_tol', math.nan):g}, error {fmt_e(sc.get('error'))})"
            + (f", and rk8's step on it too (h = {CHAIN_T / ct['K8']:.4g} s, error {fmt_e(ct['tuned8'].get('error'))})"
               if ct.get("K8") else "") + "; these are then used for "
            "every N, and each N's own error is listed. Every run is a process of its own with a wall-clock limit "
            f"(300 s; {CHAIN_LIMIT:g} s for ipopt, kalnins-lestingi and scipy at N = 50) and an address-space limit of "
            f"{CHAIN_MEMORY_LIMIT / 2**30:.0f} GiB; *peak RSS* is that process's peak memory. newton without jit "
            "was run up to N = 10 only (its sweep is 5–10× slower than the compiled one, see (a)–(c)).")
        add("")
        if any(r.get("rejected") for r in suite.references):
            add("Well-posedness: the first choices were rejected because the reference does not solve them (see the "
                "references table): with c = 0.5 Ns/m the upper modes decay by e^-40 to e^-90 over 100 s, so the "
                "velocities at b say almost nothing about those modes and the mixed conditions are ill-conditioned "
                "(conditioning ~1e20); with the displacements and velocities given directly (0.01 m, 0.05 m/s for every "
                "mass) the solution has large upper-mode amplitudes at a, the cubic springs dominate and Newton does "
                "not converge. Lighter damping (c = 0.02) and conditions manufactured from an IVP fixed both.")
            add("")
        rows = []
        order = ["newton-jit", RK8_METHOD, "newton-nojit", "ipopt", "kalnins", "scipy-direct", "scipy"]

        def chain_key(r):
            rank = next((i for i, prefix in enumerate(order) if r["tag"].startswith(prefix)), 9)
            return (r["N"], rank, r.get("step_kind") != "matched")

        for r in sorted(suite.chain_rows, key=chain_key):
            label = METHOD_LABEL.get((r["method"], bool(r.get("jit"))), r["method"])
            if r.get("step_kind") == "default":
                label += ", default h"
            settings = (f"mesh {r.get('initial_nodes')} → {r.get('final_nodes')}, tol {r.get('scipy_tol', math.nan):g}"
                        if r["method"].startswith("scipy") else f"h = {r.get('step', math.nan):.3g} s")
            status = r.get("status")
            if status == "time_limit":
                status = f"**not finished within {r['time_limit_s']:g} s**"
            elif status in ("crashed", "memory"):
                status = f"**{status}**: {r.get('message', '')}"
            t = r.get("time_s") if r["method"].startswith("scipy") else r.get("wall_median_s")
            lr = f"{r['limit_ratio']:.2f} ({fmt_s(r['sweep_s'])})" if _ok(r.get("limit_ratio")) else "–"
            rows.append((r["N"], label, settings, status, fmt_e(r.get("error")), _iterations_cell(r),
                         _compile_cell(r), fmt_s(r.get("first_call_s")),
                         fmt_s(t), lr, fmt_g(r.get("peak_rss_mb"), 4)))
        L += md_table(["N", "method", "settings", "status", "error", "iterations", "compile", "first call",
                       "warm solve", "limit ratio (sweep)", "peak RSS MiB"], rows)
        add("![Time against N](benchmarks_chain.png)")
        add("")
        add("*warm solve*: median total of warm calls (one warm call when a solve takes over 5 s; without jit the "
            "first call stands for it); scipy: solve_bvp's `solve_seconds`.")
        add("")

    # ---------------------------------------------------------------- horizons
    keys = sorted({r["problem"] for r in suite.matched if r.get("section") == "horizon"},
                  key=lambda k: float(k.split("-")[1][:-1]))
    if keys:
        add("## (e) Horizons: problem (b) over 10 s to 1000 s")
        add("")
        add("Manufactured again for each horizon (IVP from y(a) = (0.01, 0.7, 0.02, 0.8)); tuned as in (a)–(c), with "
            "segment candidates scaled with the horizon. The solution decays (rates 0.28 and 0.015 1/s), so over 1000 s "
            "the velocities at b are ~1e-7 m/s and determine y(a) only through a factor e^-15: the BVP itself becomes "
            "ill-conditioned, and the accuracy any method can be shown to reach is set by the reference.")
        add("")
        rows = []
        for key in keys:
            p = suite.problems[key]
            hr = _rows(suite, key, "horizon")
            nj = _pick(hr, "newton", True)
            base = nj["wall_median_s"] if nj else None
            for r in hr:
                label = METHOD_LABEL.get((r["method"], bool(r.get("jit"))), r["method"])
                t = r["time_s"] if r["method"] == "scipy" else r["wall_median_s"]
                rows.append((f"{p.T:g} s", label, _settings(r), fmt_e(r["error"]), _iterations_cell(r), fmt_s(t),
                             fmt_x(t / base) if base else "–", r["status"]))
                if r["method"] == "scipy" and _ok(r.get("direct_median_s")):
                    rows.append((f"{p.T:g} s", "solve_bvp direct", "same", fmt_e(r.get("direct_error")), "",
                                 fmt_s(r["direct_median_s"]), fmt_x(r["direct_median_s"] / base) if base else "–",
                                 "" if r.get("reached") else "target not reached"))
        L += md_table(["horizon", "method", "settings", "error", "iterations", "time", "÷ newton (jit)", "status"], rows)
        notes = [(k, n) for k in keys for n in suite.problems[k].notes]
        for k, n in notes:
            add(f"* {k}: {n}.")
        for key in keys:
            t = suite.summary.get(key, {}).get("tuned", {})
            if t and not t.get("reached"):
                add(f"* {key}: the RK4 error stopped falling at {fmt_e(t.get('error'))} (h⁴ no longer holds: the "
                    "reference's own accuracy); that floor is the best reached, and scipy was tuned to 1.5 × it.")
        if notes:
            add("")
        add("![Time against horizon](benchmarks_horizon.png)")
        add("")

    # ---------------------------------------------------------------- one segment
    if suite.one_segment:
        add("## One segment, and how many each method needs")
        add("")
        add("For each problem at its matched-accuracy step, the segment counts 1, 2, 5, 10, 20, 50, … (those dividing "
            "the steps) are tried in turn until casbvp reports `solved`. For scipy the count only sets casbvp's check "
            "of the collocation solution (CVODES 1e-12 on each segment): its trajectory is the same.")
        add("")
        rows = []
        by = {}
        for r in suite.one_segment:
            by.setdefault((r["problem"], r["method"]), []).append(r)
        for (problem, method), rs in by.items():
            if problem == "b-100s":
                continue
            rs = sorted(rs, key=lambda r: r["segments"])
            one = rs[0]
            ok = next((r for r in rs if r["success"]), None)
            rows.append((suite.problems[problem].label if problem in suite.problems else problem, method,
                         f"{one['status']} (error {fmt_e(one['error'])})" if one["segments"] == 1 else "–",
                         str(ok["segments"]) if ok else f"none of {', '.join(str(r['segments']) for r in rs)}",
                         fmt_e(ok["error"]) if ok else "–", fmt_g(ok["conditioning"]) if ok else "–"))
        L += md_table(["problem", "method", "M = 1", "smallest M solved", "its error", "conditioning"], rows)
        add("")

    # ---------------------------------------------------------------- segments
    if suite.segments_rows:
        add("## Cost against the number of segments")
        add("")
        add("Problem (b) over 100 s with a fixed step h = 0.01 s (10 000 RK4 steps, error ~2e-8) and M from 1 to "
            f"{max(r['segments'] for r in suite.segments_rows)}: the integration work is the same for every M, so what "
            "grows with M is the per-segment work (the sparse LU of the shooting system, per-segment overheads).")
        add("")
        Ms = sorted({r["segments"] for r in suite.segments_rows})
        keys_ = [("newton", True), ("newton", False), ("ipopt", True), ("kalnins-lestingi", False)]
        rows = []
        for M in Ms:
            cells = [M]
            for method, jit in keys_:
                r = next((x for x in suite.segments_rows if x["method"] == method and bool(x["jit"]) == jit
                          and x["segments"] == M), None)
                cells.append(f"{fmt_s(r['wall_median_s'])} ({r['iterations']} it)" + ("" if r["success"] else f", {r['status']}")
                             if r else "–")
            rows.append(cells)
        L += md_table(["M", *[METHOD_LABEL[k] for k in keys_]], rows)
        if fit:
            add("Fits of the solve time per iteration against M: " + "; ".join(
                f"{METHOD_LABEL[k]}: slope {v['slope_large_M']:.2f} for M ≥ 100 in log-log, about "
                f"{v['beta'] * 1e6:.1f} µs per segment and iteration" for k, v in fit.items()) + ".")
            add("")
        add("![Cost against segments](benchmarks_segments.png)")
        add("")

    # ---------------------------------------------------------------- findings
    add("## Observations")
    add("")
    for line in observations(suite, fit):
        add(f"* {line}")
    add("")
    return "\n".join(L).rstrip() + "\n"


def observations(suite, fit) -> list[str]:
    out = []
    # scipy adapter overhead
    ratios = [(r["problem"], r["time_s"] / r["direct_median_s"]) for r in suite.matched
              if r["method"] == "scipy" and _ok(r.get("direct_median_s")) and r.get("section") == "matched"]
    if ratios:
        out.append("casbvp's `scipy` method is slower than calling solve_bvp directly at the same setting ("
                   + ", ".join(f"{k}: {v:.1f}×" for k, v in ratios) + "): its vectorized right-hand side evaluates the "
                   "Jacobians too on every call (solve_bvp calls `fun` far more often than `fun_jac`) and converts "
                   "CasADi matrices to numpy each time. The headline ratios use the direct call.")
    # ill-conditioned success
    bad = [r for r in suite.one_segment + suite.matched if r.get("success") and _ok(r.get("error")) and r["error"] > 1e-2]
    for r in suite.trials:
        if r.get("what") == "segments" and r.get("status") == "solved" and _ok(r.get("error")) and r["error"] > 1e-2:
            bad.append(r)
    if bad:
        r = bad[0]
        out.append(f"`solved` is not always right on ill-conditioned problems: {r['method']} on {r['problem']} with "
                   f"M = {r.get('segments')} passed casbvp's residual check (≤ 1e-9) with an error of "
                   f"{fmt_e(r['error'])}. The conditioning estimate (~1e9 there) multiplied by tol says this can "
                   "happen; the Solution's `error_estimate` also flags it (~1), but the status stays `solved`.")
    # one segment
    one = [r for r in suite.one_segment if r["segments"] == 1]
    fails = sorted({(r["problem"], r["method"]) for r in one if not r["success"] and r["method"] != "scipy"})
    if one:
        out.append("One segment fails (RK4 methods) on: " + (", ".join(f"{m} on {p}" for p, m in fails) if fails else
                   "none of the problems") + "; on the others M = 1 solves, though with the conditioning growing with "
                   "the horizon.")
    nf = fit.get(("newton", True))
    if nf:
        order = np.argsort(nf["M"])
        per_it, Ms = nf["per_it"][order], nf["M"][order]
        if Ms[0] == 1 and per_it[0] > 1.3 * per_it.min():
            out.append(f"newton (jit) is slower with one segment than with a few ({fmt_s(per_it[0])} against "
                       f"{fmt_s(per_it.min())} per iteration at M = {int(Ms[per_it.argmin()])}), although the RK4 work "
                       "is the same: one long sequential loop over all steps in one map call costs more than the same "
                       "steps split into segments.")
    kl = fit.get(("kalnins-lestingi", False))
    if kl:
        order = np.argsort(kl["M"])
        out.append(f"kalnins-lestingi pays for a small M with Python-level work: 4 CasADi calls per RK4 step of a "
                   f"segment (M = 1: {fmt_s(kl['per_it'][order][0])} per iteration, "
                   f"M = {int(kl['M'][order][kl['per_it'][order].argmin()])}: {fmt_s(kl['per_it'].min())}).")
    return out





def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


STATE_KEYS = ("matched", "trials", "references", "one_segment", "segments_rows", "chain_rows")


def save_state(suite, path: Path) -> None:
    """Everything the page is written from, so that ``--page-only`` can rewrite it without measuring."""
    state = {key: getattr(suite, key) for key in STATE_KEYS}
    state["summary"] = {k: {kk: vv for kk, vv in v.items() if kk in ("N", "K", "tuned", "K8", "tuned8", "scipy")}
                        for k, v in suite.summary.items()}
    state["problems"] = {k: {"label": p.label, "title": p.bvp.title, "omega": p.omega, "T": p.T, "notes": p.notes,
                             "reference_info": p.reference_info, "exact": p.exact is not None}
                         for k, p in suite.problems.items()}
    state.update({"quick": suite.quick, "repeats": suite.repeats, "seg_wanted": list(suite.seg_wanted),
                  "scipy_densities": list(suite.scipy_densities)})
    path.write_text(json.dumps(state, default=_json_default) + "\n")


def load_state(path: Path):
    from types import SimpleNamespace

    state = json.loads(path.read_text())
    suite = SimpleNamespace(**{key: state[key] for key in STATE_KEYS})
    suite.summary = state["summary"]
    suite.problems = {k: SimpleNamespace(label=v["label"], bvp=SimpleNamespace(title=v["title"]), omega=v["omega"],
                                         T=v["T"], notes=v["notes"], reference_info=v["reference_info"],
                                         exact=True if v["exact"] else None)
                      for k, v in state["problems"].items()}
    suite.quick, suite.repeats = state["quick"], state["repeats"]
    suite.seg_wanted, suite.scipy_densities = tuple(state["seg_wanted"]), tuple(state["scipy_densities"])
    return suite


def compile_flags_section() -> list[str]:
    """The separate measurement of benchmarks/bench_compile.py, when it has been run."""
    path = Path(__file__).resolve().parent / "results" / "compile.json"
    if not path.exists():
        return []
    data = json.loads(path.read_text())
    rows = [[r.get("integrator", "rk4"), f"{r.get('step', data.get('step'))} s", r["flags"],
             f"{r['source_bytes'] / 1e6:.2f} MB", fmt_s(r["first_jit_s"]), fmt_s(r["gcc_s"]), fmt_s(r["sweep_median_s"])]
            for r in data["rows"]]
    from casbvp import _jit

    lines = ["", f"*Compile flags* (`benchmarks/bench_compile.py`, run {data['date']}, load average "
                 f"{[round(x, 2) for x in data['load_average']]}): the N = {data['N']} chain's generated C "
                 f"({data['segments']} segments) in a fresh cache. casbvp compiles with {' '.join(_jit.CFLAGS[:2])}, "
                 f"and sources over {_jit.LARGE_SOURCE_BYTES // 1000} kB with {' '.join(_jit.LARGE_SOURCE_CFLAGS[:3])} "
                 "(code for this CPU; the CPU is part of the compiled-code cache key, and a compiler without "
                 "-march=native gets -O2 / -O1).", ""]
    lines += md_table(["integrator", "step", "flags", "source", "first call with jit (code generation + C)",
                       "C compilation alone", "one sweep"], rows)
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a reduced set (a few minutes)")
    parser.add_argument("--only", default="", help="comma-separated sections (matched, segments, divergence, "
                                                   "horizons, chains); for development")
    parser.add_argument("--no-page", action="store_true", help="write the CSV files only")
    parser.add_argument("--page-only", action="store_true",
                        help="rewrite the page and figures from benchmarks/results/suite_state.json, measuring nothing")
    args = parser.parse_args()
    if args.page_only:
        meta = json.loads((RESULTS / "suite_meta.json").read_text())
        suite = load_state(RESULTS / "suite_state.json")
        for path in write_page(suite, meta["environment"], meta):
            log(f"wrote {path.relative_to(ROOT)}")
        return 0
    only = [s for s in args.only.split(",") if s]
    suite = Suite(args.quick)
    env = environment()
    log(f"casbvp {env['casbvp']}, casadi {env['casadi']}, scipy {env['scipy']}, numpy {env['numpy']}; "
        f"{env['cores']} cores, {env['cpu']}; load {suite.load_start}; cache {CACHE_DIR}")
    try:
        suite.run(only)
    finally:
        shutil.rmtree(suite.work, ignore_errors=True)
    files = [write_csv("suite_matched.csv", suite.matched), write_csv("suite_tuning.csv", suite.trials),
             write_csv("suite_horizons.csv", [r for r in suite.matched if r.get("section") == "horizon"]),
             write_csv("suite_references.csv", suite.references), write_csv("suite_one_segment.csv", suite.one_segment),
             write_csv("suite_segments.csv", suite.segments_rows), write_csv("suite_chains.csv", suite.chain_rows)]
    meta = {"environment": env, "quick": args.quick, "only": only, "total_seconds": suite.total_seconds,
            "section_seconds": suite.section_seconds, "load_start": suite.load_start, "load_end": suite.load_end,
            "summary": {k: {kk: vv for kk, vv in v.items() if kk in ("K", "tuned", "K8", "tuned8", "scipy")} for k, v in
                        suite.summary.items()},
            "notes": {k: p.notes for k, p in suite.problems.items()}}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "suite_meta.json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
    save_state(suite, RESULTS / "suite_state.json")
    for path in files:
        log(f"wrote {path.relative_to(ROOT)}")
    if not args.no_page:
        for path in write_page(suite, env, meta):
            log(f"wrote {path.relative_to(ROOT)}")
    log(f"total {suite.total_seconds:.0f} s")
    return 0


if __name__ == "__main__":
    if CHILD:
        child_main(json.loads(sys.argv[sys.argv.index("--child") + 1]))
        raise SystemExit(0)
    try:
        code = main()
    finally:
        shutil.rmtree(CACHE_DIR, ignore_errors=True)
    raise SystemExit(code)
