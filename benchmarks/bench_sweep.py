"""Sweep throughput on this machine, measured in one run (never part of the test suite).

(a) an eigenvalue stability map of the 2-DOF chain (Table 16 set 3, combination 1, over c[1] and
    beta[1]): points per second with one and two local workers (target ≥ 1000 points/s);
(b) a BVP sweep over 400 points (Table 4 set i, 100 s, over k[1]): wall time with one and two local
    workers, and the ratio (target ≥ 1.7x).

    python benchmarks/bench_sweep.py [--out benchmarks/results/sweep.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import casbvp  # noqa: E402
from casbvp.sweep import sweep  # noqa: E402


def timed(**kwargs):
    started = time.perf_counter()
    frame = sweep(progress=False, **kwargs)
    return time.perf_counter() - started, frame


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "sweep.json"))
    parser.add_argument("--map-points", type=int, default=300, help="points per axis of the map (default 300)")
    parser.add_argument("--bvp-points", type=int, default=400)
    args = parser.parse_args()

    n = args.map_points
    grid = [f"c[1]=0:2:{n}", f"beta[1]=0:1:{n}"]
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "casbvp": casbvp.__version__}}
    # A first small run builds the CasADi functions of the worker process (the map's own cost).
    sweep("table16-set3-comb1", ["c[1]=0:2:10", "beta[1]=0:1:10"], progress=False, workers=1)
    for workers in (1, 2):
        seconds, frame = timed(problem="table16-set3-comb1", grid=grid, workers=workers)
        result[f"map_{workers}_workers"] = {"points": len(frame), "seconds": seconds,
                                            "points_per_second": len(frame) / seconds,
                                            "unstable": int((frame["stability"] == "unstable").sum())}
        print(f"(a) stability map, {workers} worker(s): {len(frame)} points in {seconds:.2f} s = "
              f"{len(frame) / seconds:,.0f} points/s", flush=True)

    bvp_grid = [f"k[1]=80:120:{args.bvp_points}"]
    times = {}
    for workers in (1, 2):
        seconds, frame = timed(problem="table4-set1-fdv", grid=bvp_grid, what="bvp", workers=workers)
        times[workers] = seconds
        solved = int((frame["stability"] == "solved").sum())
        result[f"bvp_{workers}_workers"] = {"points": len(frame), "seconds": seconds, "solved": solved}
        print(f"(b) BVP sweep, {workers} worker(s): {len(frame)} points ({solved} solved) in {seconds:.2f} s", flush=True)
    result["bvp_speedup_1_to_2"] = times[1] / times[2]
    print(f"(b) speed-up from 1 to 2 workers: {times[1] / times[2]:.2f}x (target ≥ 1.7x)")
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
