"""What ``casbvp solve <problem> --json`` costs end to end on the command line, and where it goes.

Each command runs in a fresh interpreter, as a user runs it: by default (the flow map compiled where
that is cheap, or loaded from the cache), with ``--jit`` and with ``--no-jit``; every variant once
first to warm what a repeated run finds (the interpreter's bytecode, written to a temporary
PYTHONPYCACHEPREFIX as an installed package has it, and the compiled library, in a temporary
CASBVP_CACHE), then interleaved repeats, so that a change of the machine's load hits every variant
alike.  Then what the imports alone cost.

``--against REF`` runs the same commands on the tree of a git revision (extracted to a temporary
folder, put first on PYTHONPATH) interleaved with this one: before and after under the same load.
``--no-bytecode`` measures without bytecode (PYTHONDONTWRITEBYTECODE=1: every module compiled from
source at every start).

    .venv/bin/python benchmarks/bench_startup.py
    .venv/bin/python benchmarks/bench_startup.py --against main --repeats 7
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROBLEM = "table4-set1-fdv"
GOAL_SECONDS = 0.5
VARIANTS = {"default": [], "--jit": ["--jit"], "--no-jit": ["--no-jit"]}
IMPORTS = ("pass", "import numpy, casadi", "import casbvp", "import casbvp.cli", "import scipy.sparse.linalg")


def environment(bytecode: bool, source: Path | None) -> dict:
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if bytecode:
        env["PYTHONPYCACHEPREFIX"] = tempfile.mkdtemp(prefix="casbvp-bench-pyc-")
    else:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    env["CASBVP_CACHE"] = tempfile.mkdtemp(prefix="casbvp-bench-startup-")
    if source is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(source), *filter(None, [env.get("PYTHONPATH")])])
    return env


def extract(revision: str) -> Path:
    """The tree of ``revision`` in a temporary folder (its package and bundled problems)."""
    folder = Path(tempfile.mkdtemp(prefix="casbvp-bench-tree-"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", revision], capture_output=True, check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder, filter="data")
    # The package finds its problem files as casbvp/problems, where an installed package has them.
    (folder / "casbvp" / "problems").symlink_to(folder / "problems", target_is_directory=True)
    return folder


# Run from a folder of no tree: `python -m` puts the working directory first on sys.path.
NEUTRAL = tempfile.mkdtemp(prefix="casbvp-bench-cwd-")


def wall(command: list[str], env: dict) -> tuple[float, subprocess.CompletedProcess]:
    started = time.perf_counter()
    out = subprocess.run(command, capture_output=True, text=True, check=False, env=env, cwd=NEUTRAL)
    return time.perf_counter() - started, out


def end_to_end(problem: str = PROBLEM, repeats: int = 5, against: str | None = None, bytecode: bool = True) -> int:
    """Print the command's wall times (and, with ``against``, those of that revision's tree beside
    them) and what the imports cost; 0, or 2 when a command failed."""
    trees = {"this tree": None}
    if against:
        trees[against] = extract(against)
    envs = {name: environment(bytecode, source) for name, source in trees.items()}
    command = [sys.executable, "-m", "casbvp.cli", "solve", problem, "--json"]
    runs = {(tree, variant): [] for tree in trees for variant in VARIANTS}
    summaries = {}
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
          f"bytecode {'cached' if bytecode else 'off'}")
    for tree, variant in list(runs):
        _, out = wall(command + VARIANTS[variant], envs[tree])  # warm: bytecode, compiled library
        if out.returncode == 2 and variant != "default":  # an older tree without the option
            print(f"{tree}: {variant} not known there")
            del runs[(tree, variant)]
        elif out.returncode not in (0, 1):
            print(f"{tree} {variant}: exit {out.returncode}: {out.stderr.strip()[-300:]}")
            return 2
    for _ in range(repeats):
        for key in runs:
            seconds, out = wall(command + VARIANTS[key[1]], envs[key[0]])
            runs[key].append(seconds)
            summaries[key] = json.loads(out.stdout)
    for (tree, variant), times in runs.items():
        summary = summaries[(tree, variant)]
        print(f"{tree:>10s}  casbvp solve {problem} --json {VARIANTS[variant] and variant or '':8s} "
              f"median {statistics.median(times):.3f} s, min {min(times):.3f} s, max {max(times):.3f} s "
              f"(status {summary['status']}, compiled code {'used' if summary['stats']['jit'] else 'not used'}, "
              f"solve {summary['wall_time']:.3f} s)")
    print(f"goal < {GOAL_SECONDS} s for the default")
    for tree, env in envs.items():
        for what in IMPORTS:
            times = [wall([sys.executable, "-c", what], env)[0] for _ in range(repeats)]
            print(f"{tree:>10s}  python -c {what!r}: median {statistics.median(times) * 1e3:.0f} ms")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--problem", default=PROBLEM)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--against", metavar="REF", help="also time the tree of this git revision, interleaved")
    parser.add_argument("--no-bytecode", action="store_true", dest="no_bytecode")
    args = parser.parse_args(argv)
    return end_to_end(args.problem, args.repeats, args.against, not args.no_bytecode)


if __name__ == "__main__":
    sys.exit(main())
