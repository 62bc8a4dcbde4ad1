"""What the accuracy control costs, and how fast casbvp reaches 1e-8 against solve_bvp.

On the benchmark suite's problems (a) and (b) (benchmarks/bench_suite.py):

(a) the bundled table4-set1-fdv (linear 2-DOF chain over 100 s, exact by the matrix exponential);
(b) Table 10 set 1, combination 4, case d (nonlinear, damped 2-DOF) over 100 s, conditions read off an
    IVP; its reference is newton with CVODES at rtol = atol = 1e-14, checked against an rk8 solve to
    1e-11 (the difference is printed).

For each:

* ``casbvp.solve(bvp, accuracy=1e-8, jit=True)`` with the integrator left free (rk8), warm cache: the
  error control picks the step; the true error is measured on 2001 points;
* the same solve at the step it ended on, given by hand (one solve, error estimate included), and
  the ratio of the two: the accuracy control's overhead;
* scipy's solve_bvp with analytic Jacobians (the suite's DirectScipy), its tol tightened until its
  true error is <= 1e-8, over uniform initial meshes of 20 to 160 nodes per period (the fastest that
  meets it, as the suite tunes it at 1e-6).

Then ``casbvp solve table4-set1-fdv --json`` end to end by default, with ``--jit`` and with
``--no-jit``, warm caches, and what its imports cost alone (benchmarks/bench_startup.py).

Every figure comes from one run on one machine; the load average is printed beside them.
Run from the repository root:  .venv/bin/python benchmarks/bench_accuracy.py
"""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("CASBVP_CACHE", tempfile.mkdtemp(prefix="casbvp-bench-accuracy-"))

import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


import casbvp  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_startup  # noqa: E402
import bench_suite as suite  # noqa: E402

ACCURACY = 1e-8
REPEATS = 21  # a solve takes milliseconds and the machine's speed wanders: many, for a steady median
SCIPY_REPEATS = 3
CLI_REPEATS = 5  # a process each: seconds apiece
SCIPY_DENSITIES = (20, 40, 80, 160)  # initial mesh nodes per period of the fastest mode
SCIPY_TOLS = (1e-7, 5e-8, 2e-8, 1e-8, 5e-9, 2e-9, 1e-9, 5e-10, 2e-10, 1e-10)


def median(call, repeats=REPEATS):
    times, result = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - started)
        suite.forget_kept_sweeps(result)  # each repeat a first solve, not a replay of the last one
    return statistics.median(times), result


def reference_b(p) -> None:
    """Problem (b)'s reference on its 2001 points: CVODES at 1e-14, checked against rk8 to 1e-11."""
    segments = max(suite.default_segments(p.bvp), 20)
    cvodes = casbvp.solve(p.bvp, "newton", integrator="cvodes", rtol=1e-14, atol=1e-14, segments=segments,
                          throw=False, estimate_error=False)
    rk8 = casbvp.solve(p.bvp, accuracy=1e-11, jit=True, throw=False)
    assert cvodes.discretely_solved, cvodes.message
    p.reference = suite.sample(cvodes, p.t)
    check = suite.rel_error(suite.sample(rk8, p.t), p.reference)
    print(f"  reference (b): CVODES 1e-14 on {segments} segments; rk8 at accuracy 1e-11 ({rk8.status.value}, "
          f"estimate {rk8.error_estimate:.1e}) differs from it by {check:.1e}")


def measure(p) -> dict:
    bvp = p.bvp.replace(solver_options={})  # a file's integrator (rk4) would be kept: leave it to the accuracy
    suite.forget_kept_sweeps(casbvp.solve(bvp, accuracy=ACCURACY, jit=True))  # compile and fill the cache
    seconds, sol = median(lambda: casbvp.solve(bvp, accuracy=ACCURACY, jit=True))
    step, integrator, M = sol.stats["step"], sol.stats["integrator"], len(sol.t_nodes) - 1
    error = suite.rel_error(suite.sample(sol, p.t), p.reference)
    solves = ", ".join(f"h = {entry['step']:.4g} s" for entry in sol.stats["refinements"])
    print(f"  casbvp accuracy={ACCURACY:g}: {seconds * 1e3:.1f} ms, {integrator}, {M} segments, "
          f"{len(sol.stats['refinements'])} solve(s) ({solves}), estimate {sol.error_estimate:.2e}, "
          f"true error {error:.2e} ({sol.status.value})")
    by_hand = dict(integrator=integrator, step=step, segments=M, accuracy=ACCURACY, jit=True)
    suite.forget_kept_sweeps(casbvp.solve(bvp, **by_hand))
    hand_seconds, hand = median(lambda: casbvp.solve(bvp, **by_hand))
    print(f"  the same step by hand: {hand_seconds * 1e3:.1f} ms ({hand.status.value}); the accuracy control "
          f"costs {seconds / hand_seconds:.2f}x a single solve (goal <= 2)")
    trials = []
    best = suite.tune_scipy(p, SCIPY_DENSITIES, SCIPY_REPEATS, trials, target=ACCURACY, tols=SCIPY_TOLS,
                            max_seconds=240.0)
    out = {"seconds": seconds, "hand_seconds": hand_seconds, "error": error, "scipy": best}
    if best is None or not best["reached"]:
        print("  solve_bvp: no mesh and tol reached 1e-8" + (f" (best error {best['error']:.1e})" if best else ""))
    else:
        print(f"  solve_bvp: {best['direct_median_s'] * 1e3:.1f} ms (initial mesh {best['initial_nodes']}, tol "
              f"{best['scipy_tol']:g}, final mesh {best['final_nodes']}, true error {best['error']:.2e}); casbvp is "
              f"{best['direct_median_s'] / seconds:.1f}x faster (goal >= 50)")
    return out


def main():
    print(f"load average at start: {os.getloadavg()}")
    for factory in (suite.problem_a, suite.problem_b):
        p = factory()
        print(p.label)
        if p.exact is not None:
            p.reference = p.exact(p.t)
        else:
            reference_b(p)
        measure(p)
    bench_startup.end_to_end(repeats=CLI_REPEATS)
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
