"""What writing a solution's results costs against solving it, for many segments.

Solves a bundled problem on M segments (fallback off) and times, after the solve, each part of
``Solution.save`` on its own (the trajectory table, its CSV, the x-t and phase figures) and the
whole save.

    .venv/bin/python benchmarks/bench_save.py                     # M = 1000, 10 000, 100 000
    .venv/bin/python benchmarks/bench_save.py --segments 100000 --problem table4-set1-fdv
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import casbvp


def _timed(function):
    start = time.perf_counter()
    value = function()
    return value, time.perf_counter() - start


def measure(problem: str, segments: int) -> dict:
    bvp = casbvp.load(problem)
    sol, solve_s = _timed(lambda: casbvp.solve(bvp, segments=segments, fallback=None, estimate_error=False,
                                               throw=False))
    row = {"problem": problem, "segments": segments, "status": sol.status.value, "solve_s": solve_s}
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        # The whole save first, as `--out` does it; then each part on its own, from scratch (the
        # trajectory a save samples once is kept for its figures: forget it between the parts).
        _, row["save_s"] = _timed(lambda: sol.save(folder / "out"))
        row["csv_mb"] = (folder / "out" / "trajectory.csv").stat().st_size / 2**20
        forget = lambda: sol.__dict__.pop("_trajectory_cache", None)  # noqa: E731
        forget()
        frame, row["table_s"] = _timed(sol.to_dataframe)
        row["rows"] = len(frame)
        write = getattr(casbvp.solution, "_write_csv", lambda frame, path: frame.to_csv(path, index=False))
        _, row["csv_s"] = _timed(lambda: write(frame, folder / "t.csv"))
        forget()
        _, row["xt_s"] = _timed(lambda: sol.plot(folder / "xt.png"))
        forget()
        _, row["phase_s"] = _timed(lambda: sol.phase_plot(folder / "phase.png"))
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problem", default="table4-set1-fdv")
    parser.add_argument("--segments", default="1000,10000,100000")
    args = parser.parse_args(argv)
    print("| M | solve | status | whole save | trajectory rows | table | CSV | x-t figure | phase figure | CSV size |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for segments in map(int, args.segments.split(",")):
        r = measure(args.problem, segments)
        print(f"| {segments} | {r['solve_s']:.2f} s | {r['status']} | {r['save_s']:.2f} s | {r['rows']} | "
              f"{r['table_s']:.2f} s | {r['csv_s']:.2f} s | {r['xt_s']:.2f} s | {r['phase_s']:.2f} s | "
              f"{r['csv_mb']:.1f} MB |", flush=True)


if __name__ == "__main__":
    main()
