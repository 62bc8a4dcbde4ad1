"""How casbvp's construction scales with the size of a chain, and how far solve and the stability
sweep reach in N on this machine.

Each measurement runs in a fresh process of its own (so its peak memory is its own and a run that
exceeds its time cap can be stopped): the chain model, its named-value conditions
(``LinearBC.from_values``) and the BVP for N = 100 ... 10 000 masses; then, once, ``solve`` at
``accuracy=1e-6`` and a stability sweep of a few points for N = 100, 200, 500.

    .venv/bin/python benchmarks/bench_build.py                 # print the tables
    .venv/bin/python benchmarks/bench_build.py --write         # and write them into docs/benchmarks.md
    .venv/bin/python benchmarks/bench_build.py --build-only    # construction only (about a minute)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PAGE = HERE.parent / "docs" / "benchmarks.md"
HEADING = "## Building large chains, and how far solve and the stability sweep reach in N"

BUILD_N = (100, 300, 1000, 3000, 10000)
REACH_N = (100, 200, 500)
SWEEP_POINTS = 4


def chain_problem(n: int = 100):
    """A damped chain of ``n`` unit masses with cubic springs over 10 s; positions given at a,
    velocities at b (2n named values). Importable: the sweep's workers build it by name."""
    import casbvp

    model = casbvp.chain(m=[1.0] * n, k=[1.0] * n, k3=[0.5] * n, c=[0.05] * n, c3=[0.01] * n,
                         alpha=[0.0] * n, beta=[0.02] * n)
    at_a = {f"x{i}": 0.01 * ((i % 7) - 3) for i in range(1, n + 1)}
    at_b = {f"v{i}": 0.0 for i in range(1, n + 1)}
    bc = casbvp.LinearBC.from_values(model, at_a, at_b)
    return casbvp.BVP(model, (0.0, 10.0), bc)


def _rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _child(task: str, n: int) -> None:
    """One measurement; prints one JSON line per finished phase, so a run stopped at its cap still
    says how far it got."""
    import casbvp

    record = {"task": task, "n": n, "rss_after_import_mb": _rss_mb()}

    def report(**values):
        record.update(values)
        record["peak_mb"] = _peak_mb()
        print(json.dumps(record), flush=True)

    if task == "build":
        start = time.perf_counter()
        model = casbvp.chain(m=[1.0] * n, k=[1.0] * n, k3=[0.5] * n, c=[0.05] * n, c3=[0.01] * n,
                             beta=[0.02] * n)
        report(model_s=time.perf_counter() - start)
        start = time.perf_counter()
        at_a = {f"x{i}": 0.01 * ((i % 7) - 3) for i in range(1, n + 1)}
        at_b = {f"v{i}": 0.0 for i in range(1, n + 1)}
        bc = casbvp.LinearBC.from_values(model, at_a, at_b)
        report(bc_s=time.perf_counter() - start)
        start = time.perf_counter()
        casbvp.BVP(model, (0.0, 10.0), bc)
        report(bvp_s=time.perf_counter() - start, done=True)
    elif task == "solve":
        start = time.perf_counter()
        bvp = chain_problem(n)
        report(build_s=time.perf_counter() - start)
        start = time.perf_counter()
        sol = casbvp.solve(bvp, accuracy=1e-6, throw=False)
        report(solve_s=time.perf_counter() - start, status=sol.status.value, segments=len(sol.t_nodes) - 1,
               step=sol.stats.get("step"), done=True)
    elif task == "sweep":
        start = time.perf_counter()
        frame = casbvp.sweep({"builder": "bench_build:chain_problem", "kwargs": {"n": n}},
                             {"beta[1]": [0.0, 0.5, 1.0, 1.5][:SWEEP_POINTS]}, "stability", workers=1,
                             progress=False)
        report(sweep_s=time.perf_counter() - start, points=len(frame),
               verdicts=sorted(set(frame["stability"])), done=True)
    else:
        raise SystemExit(f"unknown task {task!r}")


def measure(task: str, n: int, cap: float, memory_cap_gb: float = 8.0) -> dict:
    """Run one measurement in a fresh process, stopped after ``cap`` seconds, its address space
    limited to ``memory_cap_gb``."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))

    def limit_memory():  # the machine is shared: a run that would take it all fails instead
        resource.setrlimit(resource.RLIMIT_AS, (int(memory_cap_gb * 2**30),) * 2)

    start = time.perf_counter()
    process = subprocess.Popen([sys.executable, __file__, "--child", task, str(n)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env, preexec_fn=limit_memory)
    peak = 0.0
    capped = False
    while process.poll() is None:
        # The peak resident set as the kernel keeps it, so that a run stopped at its cap has one too.
        try:
            with open(f"/proc/{process.pid}/status") as status:
                for line in status:
                    if line.startswith("VmHWM:"):
                        peak = max(peak, int(line.split()[1]) / 1024)
        except OSError:
            pass
        if time.perf_counter() - start > cap:
            process.kill()
            capped = True
            break
        time.sleep(0.2)
    out, err = process.communicate()
    lines = [line for line in out.splitlines() if line.startswith("{")]
    record = json.loads(lines[-1]) if lines else {"task": task, "n": n}
    record["peak_mb"] = max(peak, record.get("peak_mb", 0.0))
    record["wall_s"] = time.perf_counter() - start
    record["capped"] = capped
    if not capped and process.returncode != 0:
        record["error"] = (err.strip().splitlines() or ["exit %d" % process.returncode])[-1]
    return record


def _t(seconds) -> str:
    if seconds is None:
        return "–"
    return f"{seconds * 1e3:.0f} ms" if seconds < 1 else f"{seconds:.2f} s"


def build_table(records) -> list[str]:
    lines = ["| N | states | model | conditions | BVP | total | peak memory (RSS) | above the import |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in records:
        parts = [r.get("model_s"), r.get("bc_s"), r.get("bvp_s")]
        total = sum(p for p in parts if p is not None)
        note = "" if r.get("done") else f" (stopped at the {r['cap']:.0f} s cap)" if r["capped"] else \
            f" ({r.get('error', 'failed')})"
        lines.append(f"| {r['n']} | {2 * r['n']} | {_t(parts[0])} | {_t(parts[1])} | {_t(parts[2])} | "
                     f"{_t(total)}{note} | {r.get('peak_mb', float('nan')):.0f} MB | "
                     f"{r.get('peak_mb', float('nan')) - r.get('rss_after_import_mb', float('nan')):.0f} MB |")
    return lines


def reach_table(records) -> list[str]:
    lines = ["| N | states | solve (accuracy 1e-6) | outcome | peak memory | stability sweep "
             f"({SWEEP_POINTS} points, 1 worker) | peak memory |", "| --- | --- | --- | --- | --- | --- | --- |"]
    by_n = {}
    for r in records:
        by_n.setdefault(r["n"], {})[r["task"]] = r
    for n, tasks in sorted(by_n.items()):
        cells = []
        for task, key in (("solve", "solve_s"), ("sweep", "sweep_s")):
            r = tasks.get(task)
            if r is None:
                cells += ["–"] * (3 if task == "solve" else 2)
                continue
            if r.get("done"):
                time_cell = _t(r[key])
            elif r["capped"]:
                time_cell = f"> {r['cap']:.0f} s (stopped)"
            elif "MemoryError" in r.get("error", "") or "bad_alloc" in r.get("error", ""):
                time_cell = f"out of memory (> {r['memory_cap']:.0f} GB cap)"
            else:
                time_cell = f"failed: {r.get('error', '?')}"
            cells.append(time_cell)
            if task == "solve":
                cells.append(f"{r['status']}, {r['segments']} segments" if r.get("done") else "–")
            cells.append(f"{r.get('peak_mb', float('nan')):.0f} MB")
        lines.append(f"| {n} | {2 * n} | " + " | ".join(cells) + " |")
    return lines


def write_section(text: str) -> None:
    """Replace this benchmark's section of the page (or append it), leaving the rest as it is."""
    page = PAGE.read_text()
    pattern = re.compile(re.escape(HEADING) + r".*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(page):
        page = pattern.sub(lambda _: text, page)
    else:
        page = page.rstrip("\n") + "\n\n" + text
    PAGE.write_text(page)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--child", nargs=2, metavar=("TASK", "N"), help=argparse.SUPPRESS)
    parser.add_argument("--build-only", action="store_true", help="measure construction only")
    parser.add_argument("--build-n", default=",".join(map(str, BUILD_N)))
    parser.add_argument("--reach-n", default=",".join(map(str, REACH_N)))
    parser.add_argument("--build-cap", type=float, default=120.0, help="seconds per construction run")
    parser.add_argument("--reach-cap", type=float, default=240.0, help="seconds per solve or sweep run")
    parser.add_argument("--memory-cap", type=float, default=8.0, help="GB of address space per run")
    parser.add_argument("--write", action="store_true", help=f"write the section into {PAGE}")
    args = parser.parse_args(argv)
    if args.child:
        _child(args.child[0], int(args.child[1]))
        return

    load_start = os.getloadavg()
    started = time.perf_counter()
    build = []
    for n in map(int, args.build_n.split(",")):
        record = measure("build", n, args.build_cap, args.memory_cap)
        record["cap"] = args.build_cap
        build.append(record)
        print(json.dumps(record), file=sys.stderr, flush=True)
    reach = []
    if not args.build_only:
        for n in map(int, args.reach_n.split(",")):
            for task in ("solve", "sweep"):
                record = measure(task, n, args.reach_cap, args.memory_cap)
                record["cap"], record["memory_cap"] = args.reach_cap, args.memory_cap
                reach.append(record)
                print(json.dumps(record), file=sys.stderr, flush=True)

    import casadi
    import numpy

    import casbvp

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=HERE).stdout.strip()
    lines = [HEADING, "",
             "`benchmarks/bench_build.py` measured, each number in a fresh process of its own "
             f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {commit}, casbvp {casbvp.__version__}, "
             f"CasADi {casadi.__version__}, NumPy {numpy.__version__}, Python {platform.python_version()}, "
             f"{os.cpu_count()} cores, load average {load_start[0]:.2f} at the start and "
             f"{os.getloadavg()[0]:.2f} at the end, {time.perf_counter() - started:.0f} s in all), "
             "the damped chain of N unit masses with cubic springs of `chain_problem` in that script: "
             "the model (`casbvp.chain`), its 2N named values (`LinearBC.from_values`, positions at a, "
             "velocities at b, including the rank check of the conditions) and the `BVP` (validated on "
             "construction). Peak memory is the process's peak resident set; *above the import* subtracts "
             "what `import casbvp` alone holds.", ""]
    lines += build_table(build)
    if reach:
        lines += ["", "How far the work goes in N, measured once (each run stopped at "
                  f"{args.reach_cap:.0f} s or at {args.memory_cap:.0f} GB of address space): `casbvp.solve(bvp, accuracy=1e-6)` on that chain over 10 s with "
                  "its defaults (newton, fallback on), and a stability sweep (`casbvp.sweep(..., \"stability\", "
                  f"workers=1)`) of {SWEEP_POINTS} values of `beta[1]` (equilibrium, Jacobian and eigenvalues "
                  "per point). The solve's time leaves out building the problem (above); the sweep's includes "
                  "it.", ""]
        lines += reach_table(reach)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_section(text)


if __name__ == "__main__":
    main()
