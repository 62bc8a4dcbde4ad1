"""How much of a verified solve of the suite's (a) and (b) is compiled work, against solve_bvp.

``casbvp.solve(bvp, accuracy=1e-8, jit=True)`` on each (benchmarks/bench_suite.py) is recorded once:
every call of the compiled steppers (the Newton sweeps, the residual sweeps, the error estimate's
finer and coarser flows, the states' scales, the conditioning check's coarser Jacobian) with its
inputs, and every matrix handed to SuperLU.  Those calls are then replayed alone, interleaved with
whole solves and with solve_bvp at its fastest setting for 1e-8 as bench_accuracy.py tunes it
((a): initial mesh 13 023, tol 5e-9; (b): 4103, tol 2e-9).  The replay is what the solve would cost if everything between the
compiled calls (Newton's and the verification's Python) took no time: the bound on the ratio that
the present design can reach at this discretization.

Run from the repository root:  .venv/bin/python benchmarks/bench_compiled_share.py
"""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("CASBVP_CACHE", tempfile.mkdtemp(prefix="casbvp-bench-share-"))

import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import casbvp  # noqa: E402
from casbvp import _jit, _linear  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_suite as suite  # noqa: E402

ROUNDS = 5
SOLVES_PER_ROUND = 20
SCIPY_SETTING = {"a": (13023, 5e-9), "b": (4103, 2e-9)}  # initial mesh, tol
# The modules that call the LU factorization by a name of their own.
FACTOR_USERS = ("casbvp.solvers.newton", "casbvp.solvers.shooting", "casbvp._linear")


def record(bvp):
    """(stepper calls, matrices factorized) of one solve, and the solution."""
    calls, matrices = [], []
    run, factor = _jit.Stepper.run, _linear.factor

    def recording_run(self, *args, **kwargs):
        calls.append((self, args, kwargs))
        return run(self, *args, **kwargs)

    def recording_factor(J):
        matrices.append(J.copy())
        return factor(J)

    _jit.Stepper.run = recording_run
    for name in FACTOR_USERS:
        setattr(sys.modules[name], "factor", recording_factor)
    try:
        solution = casbvp.solve(bvp, accuracy=1e-8, jit=True)
    finally:
        _jit.Stepper.run = run
        for name in FACTOR_USERS:
            setattr(sys.modules[name], "factor", factor)
    suite.forget_kept_sweeps(solution)
    return calls, matrices, solution


def measure(p):
    bvp = p.bvp.replace(solver_options={})
    suite.forget_kept_sweeps(casbvp.solve(bvp, accuracy=1e-8, jit=True))  # compile and fill the cache
    calls, matrices, solution = record(bvp)
    print(f"{p.label}: {solution.status.value}, {solution.stats['integrator']}, {len(solution.t_nodes) - 1} segments "
          f"x {solution.stats['steps_per_segment']} steps; {len(calls)} compiled sweeps, {len(matrices)} factorizations")

    def whole_solve():
        suite.forget_kept_sweeps(casbvp.solve(bvp, accuracy=1e-8, jit=True))

    def compiled_alone():
        for stepper, args, kwargs in calls:
            _jit.Stepper.run(stepper, *args, **kwargs)
        for J in matrices:
            _linear.factor(J)

    direct = suite.DirectScipy(p)
    timings = {"casbvp solve": [], "its compiled calls alone": [], "solve_bvp": []}
    for _ in range(ROUNDS):
        for label, call, repeats in (("casbvp solve", whole_solve, SOLVES_PER_ROUND),
                                     ("its compiled calls alone", compiled_alone, SOLVES_PER_ROUND),
                                     ("solve_bvp", lambda: direct(*SCIPY_SETTING[p.key]), 1)):
            for _ in range(repeats):
                started = time.perf_counter()
                call()
                timings[label].append(time.perf_counter() - started)
    median = {label: statistics.median(times) for label, times in timings.items()}
    for label, seconds in median.items():
        print(f"  {label:26s} {seconds * 1e3:8.2f} ms (median of {len(timings[label])})")
    scipy = median["solve_bvp"]
    solve, compiled = median["casbvp solve"], median["its compiled calls alone"]
    print(f"  solve_bvp / casbvp: {scipy / solve:.1f}x; with no time between the compiled calls it would be "
          f"{scipy / compiled:.1f}x; 50x needs {scipy / 50 * 1e3:.2f} ms, so at most "
          f"{(scipy / 50 - compiled) * 1e3:.2f} ms between them (now {(solve - compiled) * 1e3:.2f} ms)")


def main():
    print(f"load average at start: {os.getloadavg()}")
    for factory in (suite.problem_a, suite.problem_b):
        measure(factory())
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
