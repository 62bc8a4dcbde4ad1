"""Core benchmark: casbvp against scipy.integrate.solve_bvp at matched accuracy.

What it measures
----------------
The bundled problem ``thesis/table4-set1-fdv``: a linear, undamped 2-DOF chain with a
self-excited force (m = 10 kg, k = 100 N/m, alpha = beta = 0.3) on [0, 100] s with
x1(a) = 0.01, x2(a) = 0.02, v1(b) = -0.6113, v2(b) = -0.8557.  Because the system is linear
and autonomous its exact solution is known: with the constant Jacobian J,
y(a) = solve(A + B expm(100 J), C) and y(t) = expm(J t) y(a).

Error measure (the project's definition): on 2001 uniform points of [0, 100], for each state
max |y - y_exact| divided by that state's max |y_exact|; the error is the largest over the states.

Matched accuracy: each method gets its own best settings that reach an error <= 1e-6.

* casbvp (Newton on RK4 multiple shooting): the RK4 step h is the largest of a few candidates
  (0.02 s, 0.01 s, ... 0.0025 s) whose solution has error <= 1e-6; the error does not depend on the
  number of segments M (the discrete RK4 trajectory is the same), so M is then picked among a few
  values (each a whole number of steps per segment) by the fastest warm jit solve.
* scipy solve_bvp (4th-order collocation, adaptive mesh, analytic Jacobians, zero guess): for
  each uniform initial mesh of a few hundred to a few thousand nodes, ``tol`` is tightened from
  1e-3 by decades (with 5e-7 and 2e-7 in between, where solve_bvp crosses the target; the step
  grid of casbvp is finer than halving too) until the error of ``res.sol`` is <= 1e-6; the
  fastest mesh wins.  As a supplementary line (not used for the headline ratio) larger uniform
  initial meshes are also tried, at which solve_bvp reaches 1e-6 without refining.

Timings (time.perf_counter, medians):

* casbvp runs pass ``estimate_error=False`` (the a-posteriori error estimate costs one more sweep at
  half the step, and solve_bvp computes none); a supplementary line times it switched on.
* casbvp, warm: one ``casbvp.solve(..., jit=True)`` first compiles the flow map to C and fills the
  on-disk cache; then the median of 5 full ``casbvp.solve`` calls (building the transcription,
  generating the code to look up the cached library and loading it, Newton, verification).  The
  same without jit.  ``sol.stats`` is reported for the median run.
* scipy: the median of 3 ``solve_bvp`` calls with the chosen mesh and tol.
* The ratio scipy_time / casbvp_time, for jit and for no jit (the project's target is >= 20 for jit).
* The command line end to end: ``casbvp solve table4-set1-fdv --json --jit --step H --segments M``
  in a subprocess, once to warm up, then the median wall clock of 5 runs including interpreter
  start-up (the project's target is < 2 s); its JSON must report ``"success": true``.

Minimum times and the load average are recorded too: other work on the machine makes single
timings noisy (solve_bvp more than casbvp).

A fresh temporary directory is used as the jit cache (CASBVP_CACHE, set before casbvp is
imported and passed to the subprocesses) and removed at the end.  Results are printed as a table
and written to benchmarks/results/core.json.

Run from the repository root:  .venv/bin/python benchmarks/bench_core.py
"""

from __future__ import annotations

import os
import shutil
import tempfile

CACHE_DIR = tempfile.mkdtemp(prefix="casbvp-bench-cache-")
os.environ["CASBVP_CACHE"] = CACHE_DIR  # before casbvp is imported

import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import casadi  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.linalg  # noqa: E402
from scipy.integrate import solve_bvp  # noqa: E402

import casbvp  # noqa: E402

PROBLEM = "table4-set1-fdv"
TARGET_ERROR = 1e-6
N_ERROR_POINTS = 2001
CASBVP_REPEATS = 5
SCIPY_REPEATS = 3
CLI_REPEATS = 5
TARGET_RATIO_JIT = 20.0
TARGET_CLI_SECONDS = 2.0

# casbvp: RK4 step candidates (largest first; all divide a 1 s segment) and segment counts.
STEP_CANDIDATES = (0.02, 0.01, 0.008, 0.00625, 0.005, 0.004, 0.0025)
STEP_SEARCH_SEGMENTS = 100
SEGMENT_CANDIDATES = (25, 50, 100, 200, 400)
SEGMENT_SELECTION_REPEATS = 3
# scipy: uniform initial meshes (nodes) and tolerances (loosest first).
SCIPY_MESHES = (501, 1001, 2001, 5001)
SCIPY_LARGE_MESHES = (8001, 12001, 16001, 20001)  # supplementary, outside the headline's range
# Decades, with 5e-7 and 2e-7 added where solve_bvp crosses the target (as the step grid is finer).
SCIPY_TOLS = (1e-3, 1e-4, 1e-5, 1e-6, 5e-7, 2e-7, 1e-7, 1e-8, 1e-9)
SCIPY_MAX_NODES = 1_000_000

ROOT = Path(__file__).resolve().parent.parent


def _load_average():
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


LOAD_AT_START = _load_average()  # other work on the machine makes the timings noisier
RESULTS = Path(__file__).resolve().parent / "results" / "core.json"


# -- problem and exact solution ---------------------------------------------------------------------
bvp = casbvp.load(PROBLEM)
J = np.asarray(bvp.model.jacobian(0.0, np.zeros(bvp.n_states), bvp.param_vector), dtype=float)
A, B, C = (np.asarray(x, dtype=float) for x in (bvp.bc.A, bvp.bc.B, bvp.bc.C))
a, b = bvp.interval
Y_A_EXACT = np.linalg.solve(A + B @ scipy.linalg.expm(J * (b - a)), C)
T_ERR = np.linspace(a, b, N_ERROR_POINTS)
Y_EXACT = np.column_stack([scipy.linalg.expm(J * (t - a)) @ Y_A_EXACT for t in T_ERR])
Y_EXACT_SCALE = np.max(np.abs(Y_EXACT), axis=1)


def error_of(values: np.ndarray) -> float:
    """Max over states of max_t |y - y_exact| / max_t |y_exact| on the 2001 error points."""
    values = np.asarray(values, dtype=float)
    if values.shape != Y_EXACT.shape or not np.all(np.isfinite(values)):
        return float("inf")
    return float(np.max(np.max(np.abs(values - Y_EXACT), axis=1) / Y_EXACT_SCALE))


def median_time(call, repeats: int):
    """(median seconds, all seconds, result of the median run) of ``repeats`` calls."""
    times, results = [], []
    for _ in range(repeats):
        started = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - started)
        results.append(result)
    order = np.argsort(times)
    mid = int(order[len(times) // 2])
    return statistics.median(times), times, results[mid]


def stats_of(sol) -> dict:
    keys = ("build_seconds", "compile_seconds", "solve_seconds", "wall_time", "iterations", "compiled", "jit",
            "residual_evaluations", "jacobian_evaluations", "segments", "step", "steps_per_segment")
    return {key: sol.stats[key] for key in keys if key in sol.stats}


# -- casbvp -------------------------------------------------------------------------------------------
def casbvp_solve(segments: int, step: float, jit: bool, estimate_error: bool = False):
    # The headline runs skip casbvp's a-posteriori error estimate (an extra sweep at half the
    # step): the peer computes none either.  It is measured separately below.
    return casbvp.solve(bvp, segments=segments, step=step, jit=jit, estimate_error=estimate_error)


def choose_step() -> tuple[float, list[dict]]:
    """Largest candidate step whose solution error is <= TARGET_ERROR (errors shrink with h)."""
    trials = []
    for h in STEP_CANDIDATES:
        sol = casbvp_solve(STEP_SEARCH_SEGMENTS, h, jit=False)
        err = error_of(sol(T_ERR))
        trials.append({"step": h, "segments": STEP_SEARCH_SEGMENTS, "success": sol.success, "error": err})
        print(f"  casbvp step {h:<8g} M={STEP_SEARCH_SEGMENTS:<4d} error {err:.3e}  {sol.status.value}")
        if sol.success and err <= TARGET_ERROR:
            return h, trials
    raise SystemExit(f"no RK4 step candidate reached error {TARGET_ERROR:g}: {trials}")


def whole_steps(segments: int, step: float) -> bool:
    count = (b - a) / segments / step
    return abs(count - round(count)) < 1e-9 * max(1.0, count)


def choose_segments(step: float) -> tuple[int, list[dict]]:
    """Segment count with the fastest warm jit solve (each compiled once first, into an empty cache)."""
    trials = []
    for M in SEGMENT_CANDIDATES:
        if not whole_steps(M, step):
            continue
        started = time.perf_counter()
        cold = casbvp_solve(M, step, jit=True)  # compile and cache
        cold_seconds = time.perf_counter() - started
        seconds, _, sol = median_time(lambda: casbvp_solve(M, step, jit=True), SEGMENT_SELECTION_REPEATS)
        trials.append({"segments": M, "warm_jit_median_seconds": seconds, "success": sol.success,
                       "cold_call_seconds": cold_seconds, "cold_call_stats": stats_of(cold)})
        print(f"  casbvp segments {M:<4d} warm jit median of {SEGMENT_SELECTION_REPEATS}: {seconds * 1e3:8.2f} ms")
    good = [trial for trial in trials if trial["success"]]
    if not good:
        raise SystemExit(f"no segment candidate solved: {trials}")
    return min(good, key=lambda trial: trial["warm_jit_median_seconds"])["segments"], trials


def measure_casbvp(segments: int, step: float, jit: bool, estimate_error: bool = False) -> dict:
    first_started = time.perf_counter()
    first = casbvp_solve(segments, step, jit, estimate_error)  # warm-up; with jit it compiles unless cached
    first_seconds = time.perf_counter() - first_started
    seconds, times, sol = median_time(lambda: casbvp_solve(segments, step, jit, estimate_error), CASBVP_REPEATS)
    return {
        "jit": jit,
        "segments": segments,
        "step": step,
        "median_seconds": seconds,
        "min_seconds": min(times),
        "times": times,
        "warmup_call_seconds": first_seconds,
        "warmup_call_stats": stats_of(first),
        "success": bool(sol.success),
        "status": sol.status.value,
        "error": error_of(sol(T_ERR)),
        "max_residual": sol.max_residual,
        "stats": stats_of(sol),
        "y_a": sol.y_a.tolist(),
    }


# -- scipy solve_bvp ----------------------------------------------------------------------------------
def fun(t, y):
    return J @ y


def fun_jac(t, y):
    return np.broadcast_to(J[:, :, None], (J.shape[0], J.shape[1], y.shape[1]))


def bc(ya, yb):
    return A @ ya + B @ yb - C


def bc_jac(ya, yb):
    return A, B


def scipy_solve(nodes: int, tol: float):
    x = np.linspace(a, b, nodes)
    return solve_bvp(fun, bc, x, np.zeros((bvp.n_states, nodes)), fun_jac=fun_jac, bc_jac=bc_jac, tol=tol,
                     max_nodes=SCIPY_MAX_NODES)


def measure_scipy(meshes) -> tuple[dict | None, list[dict], list[dict]]:
    """For each initial mesh the loosest tol that reaches TARGET_ERROR, timed; the fastest mesh."""
    trials, timed = [], []
    for nodes in meshes:
        for tol in SCIPY_TOLS:
            res = scipy_solve(nodes, tol)
            err = error_of(res.sol(T_ERR)) if res.sol is not None else float("inf")
            entry = {"initial_nodes": nodes, "tol": tol, "status": int(res.status), "final_nodes": int(res.x.size),
                     "niter": int(res.niter), "error": err}
            trials.append(entry)
            reached = res.status == 0 and err <= TARGET_ERROR
            print(f"  scipy nodes {nodes:<6d} tol {tol:<6g} status {res.status} final nodes {res.x.size:<7d} "
                  f"error {err:.3e}{'  <- reaches target' if reached else ''}")
            if reached:
                seconds, times, res = median_time(lambda: scipy_solve(nodes, tol), SCIPY_REPEATS)
                timed.append({"initial_nodes": nodes, "tol": tol, "median_seconds": seconds, "min_seconds": min(times),
                              "times": times, "status": int(res.status), "message": res.message, "final_nodes": int(res.x.size),
                              "niter": int(res.niter), "error": error_of(res.sol(T_ERR)),
                              "max_rms_residual": float(np.max(res.rms_residuals))})
                print(f"    timed: median of {SCIPY_REPEATS} {seconds * 1e3:8.2f} ms")
                break
    best = min(timed, key=lambda entry: entry["median_seconds"]) if timed else None
    return best, timed, trials


# -- command line -------------------------------------------------------------------------------------
def cli_executable() -> str:
    candidate = Path(sys.executable).parent / "casbvp"
    if candidate.exists():
        return str(candidate)
    found = shutil.which("casbvp")
    if found is None:
        raise SystemExit("the casbvp command is not installed next to this Python")
    return found


def measure_cli(segments: int, step: float) -> dict:
    command = [cli_executable(), "solve", PROBLEM, "--json", "--jit", "--step", repr(step), "--segments", str(segments)]
    env = dict(os.environ, CASBVP_CACHE=CACHE_DIR)

    def run():
        done = subprocess.run(command, capture_output=True, text=True, env=env, cwd=ROOT)
        try:
            summary = json.loads(done.stdout)
        except json.JSONDecodeError:
            summary = None
        return done.returncode, summary, done.stderr.strip()

    warm_code, warm_summary, warm_err = run()
    seconds, times, (code, summary, err) = median_time(run, CLI_REPEATS)
    ok = code == 0 and summary is not None and summary.get("success") is True
    return {
        "command": command,
        "median_seconds": seconds,
        "min_seconds": min(times),
        "times": times,
        "returncode": code,
        "success": bool(summary and summary.get("success") is True),
        "ok": ok,
        "stderr": err,
        "warmup_returncode": warm_code,
        "warmup_compiled": bool(warm_summary and warm_summary.get("stats", {}).get("compiled")),
        "warmup_stderr": warm_err,
        "reported_wall_time": summary.get("wall_time") if summary else None,
        "compiled_in_timed_run": bool(summary and summary.get("stats", {}).get("compiled")),
        "y_a": list(summary["y_a"].values()) if summary else None,
    }


# -- report -------------------------------------------------------------------------------------------
def environment() -> dict:
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--", "casbvp"], capture_output=True, text=True,
                                    cwd=ROOT).stdout.strip())
    except OSError:
        commit, dirty = None, None
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15min_at_start": LOAD_AT_START,
        "load_average_1_5_15min_at_end": _load_average(),
        "casbvp": casbvp.__version__,
        "casadi": casadi.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "git_commit": commit or None,
        "casbvp_sources_modified": dirty,
    }


def ms(seconds) -> str:
    return "-" if seconds is None else f"{seconds * 1e3:9.2f} ms"


def main() -> int:
    print(f"problem {PROBLEM}: {bvp.title}")
    print(f"exact y(a) = {np.array2string(Y_A_EXACT, precision=6)}; eigenvalues of J: "
          f"{np.array2string(np.linalg.eigvals(J), precision=4)}")

    print("\n[casbvp] step search (no jit, error vs exact solution)")
    step, step_trials = choose_step()
    print(f"\n[casbvp] segment choice for step {step:g}")
    segments, segment_trials = choose_segments(step)
    print(f"  chosen: M = {segments}, h = {step:g} s")
    jit_run = measure_casbvp(segments, step, jit=True)
    nojit_run = measure_casbvp(segments, step, jit=False)
    estimate_run = measure_casbvp(segments, step, jit=True, estimate_error=True)

    print("\n[scipy] solve_bvp, initial meshes of a few hundred to a few thousand nodes")
    scipy_best, scipy_timed, scipy_trials = measure_scipy(SCIPY_MESHES)
    print("\n[scipy] supplementary: larger uniform initial meshes")
    scipy_large, scipy_large_timed, scipy_large_trials = measure_scipy(SCIPY_LARGE_MESHES)

    print("\n[cli] end to end")
    cli = measure_cli(segments, step)

    ratio_jit = ratio_nojit = ratio_jit_large = None
    if scipy_best:
        ratio_jit = scipy_best["median_seconds"] / jit_run["median_seconds"]
        ratio_nojit = scipy_best["median_seconds"] / nojit_run["median_seconds"]
    if scipy_large:
        ratio_jit_large = scipy_large["median_seconds"] / jit_run["median_seconds"]

    # -- table --
    print("\n" + "=" * 113)
    print(f"{'method':44s} {'settings':28s} {'error':>10s} {'median time':>12s} {'min time':>12s}")
    print("-" * 113)
    for run, label in ((jit_run, "casbvp newton/rk4, jit (warm cache)"), (nojit_run, "casbvp newton/rk4, no jit"),
                       (estimate_run, "casbvp jit + error estimate (suppl.)")):
        print(f"{label:44s} {f'M={segments}, h={step:g} s':28s} {run['error']:10.3e} {ms(run['median_seconds']):>12s} "
              f"{ms(run['min_seconds']):>12s}")
    for entry, label in ((scipy_best, "scipy solve_bvp"), (scipy_large, "scipy solve_bvp (large initial mesh, suppl.)")):
        if entry:
            settings = f"{entry['initial_nodes']}->{entry['final_nodes']} nodes, tol={entry['tol']:g}"
            print(f"{label:44s} {settings:28s} {entry['error']:10.3e} "
                  f"{ms(entry['median_seconds']):>12s} {ms(entry['min_seconds']):>12s}")
        else:
            print(f"{label:44s} {'(no setting reached 1e-6)':28s}")
    print(f"{'casbvp CLI solve --json --jit (wall clock)':44s} {f'M={segments}, h={step:g} s':28s} {'':>10s} "
          f"{ms(cli['median_seconds']):>12s} {ms(cli['min_seconds']):>12s}")
    print("-" * 113)
    fmt = lambda r: "-" if r is None else f"{r:.1f}x"  # noqa: E731
    print(f"ratio scipy / casbvp (jit):     {fmt(ratio_jit)}   (target >= {TARGET_RATIO_JIT:g}x: "
          f"{'met' if ratio_jit is not None and ratio_jit >= TARGET_RATIO_JIT else 'NOT met'})")
    print(f"ratio scipy / casbvp (no jit):  {fmt(ratio_nojit)}")
    print(f"ratio scipy (large initial mesh, suppl.) / casbvp (jit): {fmt(ratio_jit_large)}")
    print(f"CLI median {cli['median_seconds']:.3f} s (target < {TARGET_CLI_SECONDS:g} s: "
          f"{'met' if cli['median_seconds'] < TARGET_CLI_SECONDS else 'NOT met'}); JSON success: {cli['success']}; "
          f"return code {cli['returncode']}")
    for run, label in ((jit_run, "jit"), (nojit_run, "no jit")):
        s = run["stats"]
        print(f"casbvp {label:6s} stats (median run): build {ms(s['build_seconds'])} (of which compile/load "
              f"{ms(s['compile_seconds'])}), solve {ms(s['solve_seconds'])}, wall {ms(s['wall_time'])}, "
              f"iterations {s['iterations']}, compiled {s['compiled']}")
    cold = next(trial for trial in segment_trials if trial["segments"] == segments)
    jit_run["cold_call_seconds"] = cold["cold_call_seconds"]
    jit_run["cold_call_stats"] = cold["cold_call_stats"]
    cs = cold["cold_call_stats"]
    print(f"casbvp jit cold call (empty cache, C compilation): {ms(cold['cold_call_seconds'])}, of which "
          f"compile {ms(cs['compile_seconds'])}, compiled {cs['compiled']}")
    if scipy_best:
        print(f"scipy: status {scipy_best['status']} ({scipy_best['message']}), tol {scipy_best['tol']:g}, "
              f"initial nodes {scipy_best['initial_nodes']}, final nodes {scipy_best['final_nodes']}, "
              f"iterations {scipy_best['niter']}")
    print(f"load average (1, 5, 15 min) at start {LOAD_AT_START}, at end {_load_average()}")
    print("=" * 113)

    results = {
        "problem": PROBLEM,
        "title": bvp.title,
        "target_error": TARGET_ERROR,
        "error_definition": f"max over states of max|y - y_exact| / max|y_exact| on {N_ERROR_POINTS} uniform points",
        "exact_y_a": Y_A_EXACT.tolist(),
        "environment": environment(),
        "casbvp": {
            "step": step,
            "segments": segments,
            "step_search": step_trials,
            "segment_search": segment_trials,
            "jit": jit_run,
            "no_jit": nojit_run,
            "jit_with_error_estimate": estimate_run,
            "repeats": CASBVP_REPEATS,
        },
        "scipy": {
            "best": scipy_best,
            "timed": scipy_timed,
            "trials": scipy_trials,
            "repeats": SCIPY_REPEATS,
            "max_nodes": SCIPY_MAX_NODES,
            "supplementary_large_initial_mesh": {"best": scipy_large, "timed": scipy_large_timed,
                                                 "trials": scipy_large_trials},
        },
        "ratios": {
            "scipy_over_casbvp_jit": ratio_jit,
            "scipy_over_casbvp_nojit": ratio_nojit,
            "scipy_large_initial_mesh_over_casbvp_jit": ratio_jit_large,
            "target_jit": TARGET_RATIO_JIT,
            "target_jit_met": bool(ratio_jit is not None and ratio_jit >= TARGET_RATIO_JIT),
        },
        "cli": {**cli, "repeats": CLI_REPEATS, "target_seconds": TARGET_CLI_SECONDS,
                "target_met": bool(cli["median_seconds"] < TARGET_CLI_SECONDS)},
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2, default=float) + "\n")
    print(f"wrote {RESULTS}")
    ok = jit_run["success"] and nojit_run["success"] and cli["ok"] and scipy_best is not None
    return 0 if ok else 1


if __name__ == "__main__":
    try:
        code = main()
    finally:
        shutil.rmtree(CACHE_DIR, ignore_errors=True)
    raise SystemExit(code)
