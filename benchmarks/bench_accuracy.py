"""What the accuracy control costs, and how fast casbvp reaches 1e-8 against solve_bvp.

On the bundled table4-set1-fdv (linear 2-DOF chain over 100 s, exact by the matrix exponential):

* ``casbvp.solve(bvp, accuracy=1e-8, jit=True)`` with the integrator left free (rk8), warm cache:
  the refinement picks the step; the true error is measured on 2001 points;
* the same solve at the step it ended on, given by hand (one solve, error estimate included), and
  the ratio of the two: the accuracy control's overhead;
* scipy's solve_bvp with analytic Jacobians, its tol tightened until its true error is <= 1e-8,
  over a few uniform initial meshes (the fastest that meets it);
* ``casbvp solve table4-set1-fdv --json --jit`` end to end (warm cache).

Every figure comes from one run on one machine; the load average is printed beside them.
Run from the repository root:  .venv/bin/python benchmarks/bench_accuracy.py
"""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("CASBVP_CACHE", tempfile.mkdtemp(prefix="casbvp-bench-accuracy-"))

import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
from scipy.integrate import solve_bvp  # noqa: E402

import casbvp  # noqa: E402

ACCURACY = 1e-8
REPEATS = 5

bvp = casbvp.load("table4-set1-fdv")
free = bvp.replace(solver_options={})  # the file fixes rk4; leave the integrator to the accuracy
J = np.asarray(bvp.model.jacobian(0.0, np.zeros(4), bvp.param_vector), dtype=float)
A, B, C = (np.asarray(x, dtype=float) for x in (bvp.bc.A, bvp.bc.B, bvp.bc.C))
YA = np.linalg.solve(A + B @ scipy.linalg.expm(100.0 * J), C)
T = np.linspace(0.0, 100.0, 2001)
EXACT = np.column_stack([scipy.linalg.expm(t * J) @ YA for t in T])
SCALE = np.abs(EXACT).max(axis=1)


def error(values) -> float:
    values = np.asarray(values, dtype=float)
    return float(np.max(np.abs(values - EXACT).max(axis=1) / SCALE)) if np.all(np.isfinite(values)) else np.inf


def median(call):
    times, result = [], None
    for _ in range(REPEATS):
        started = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - started)
    return statistics.median(times), result


def scipy_at_accuracy():
    n = bvp.n_states

    def fun(t, y):
        return J @ y

    def fun_jac(t, y):
        return np.repeat(J[:, :, None], y.shape[1], axis=2)

    def bc(ya, yb):
        return A @ ya + B @ yb - C

    def bc_jac(ya, yb):
        return A, B

    best = None
    for nodes in (2001, 5001, 10001):
        x = np.linspace(0.0, 100.0, nodes)
        for tol in (1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
            seconds, res = median(lambda: solve_bvp(fun, bc, x, np.zeros((n, nodes)), fun_jac=fun_jac,
                                                     bc_jac=bc_jac, tol=tol, max_nodes=2_000_000))
            if res.success and error(res.sol(T)) <= ACCURACY:
                if best is None or seconds < best[0]:
                    best = (seconds, nodes, tol, error(res.sol(T)), res.x.size)
                break
    return best


def main():
    print(f"load average at start: {os.getloadavg()}")
    casbvp.solve(free, accuracy=ACCURACY, jit=True)  # compile and fill the cache
    seconds, sol = median(lambda: casbvp.solve(free, accuracy=ACCURACY, jit=True))
    step, integrator, M = sol.stats["step"], sol.stats["integrator"], len(sol.t_nodes) - 1
    print(f"casbvp accuracy={ACCURACY:g}: {seconds * 1e3:.1f} ms, {integrator} step {step:.4g} s, {M} segments, "
          f"{len(sol.stats['refinements'])} solves, estimate {sol.error_estimate:.2e}, true error {error(sol(T)):.2e}")
    casbvp.solve(free, integrator=integrator, step=step, segments=M, accuracy=ACCURACY, jit=True)
    hand_seconds, hand = median(lambda: casbvp.solve(free, integrator=integrator, step=step, segments=M,
                                                     accuracy=ACCURACY, jit=True))
    print(f"the same step by hand: {hand_seconds * 1e3:.1f} ms ({hand.status.value}); accuracy control "
          f"costs {seconds / hand_seconds:.2f}x a single solve (goal <= 2)")
    best = scipy_at_accuracy()
    if best is None:
        print("solve_bvp: no mesh and tol reached 1e-8")
    else:
        scipy_seconds, nodes, tol, scipy_error, final_nodes = best
        print(f"solve_bvp: {scipy_seconds * 1e3:.1f} ms (initial mesh {nodes}, tol {tol:g}, final mesh {final_nodes}, "
              f"true error {scipy_error:.2e}); casbvp is {scipy_seconds / seconds:.1f}x faster (goal >= 50)")
    command = [sys.executable, "-m", "casbvp.cli", "solve", "table4-set1-fdv", "--json", "--jit"]
    subprocess.run(command, capture_output=True, check=False)
    runs = []
    for _ in range(REPEATS):
        started = time.perf_counter()
        out = subprocess.run(command, capture_output=True, text=True, check=False)
        runs.append(time.perf_counter() - started)
    summary = json.loads(out.stdout)
    print(f"casbvp solve table4-set1-fdv --json --jit: {statistics.median(runs):.2f} s end to end "
          f"(status {summary['status']}, goal < 0.5 s)")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
