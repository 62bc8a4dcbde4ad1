"""`casbvp ...`: a thin shell over the public API.

Exit codes: 0 solved, 1 not solved, 2 bad input (one line on stderr, no traceback, nothing written).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2, like every other bad input
        print(f"casbvp: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="casbvp", description="Boundary value problems of nonlinear vibrating systems.",
                     epilog="Exit codes: 0 solved, 1 not solved, 2 bad input. `casbvp COMMAND --help` for details.")
    parser.add_argument("--version", action="version", version=f"casbvp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="{solve,simulate,compare,list}")

    solve = sub.add_parser("solve", help="solve a problem file (or a bundled problem by name)")
    solve.add_argument("file", help="problem file, or a bundled problem name (see `casbvp list`)")
    from .solvers import METHODS

    solve.add_argument("--method", choices=list(METHODS), help="solver (default: the file's, else newton)")
    solve.add_argument("--segments", type=int, help="number of shooting segments (default: from the linearization)")
    solve.add_argument("--integrator", choices=["rk4", "cvodes", "collocation"], help="flow map of each segment (default rk4)")
    solve.add_argument("--step", type=float, help="fixed step in s (rk4, collocation)")
    solve.add_argument("--rtol", type=float, help="CVODES relative tolerance")
    solve.add_argument("--atol", type=float, help="CVODES absolute tolerance")
    solve.add_argument("--tol", type=float, help="success tolerance on scaled residuals (default 1e-9)")
    solve.add_argument("--max-iter", type=int, dest="max_iter", help="iteration limit (default 50)")
    solve.add_argument("--guess", help="zeros | simulate | a number")
    solve.add_argument("--jit", action="store_true", default=None, help="compile the flow map to C (cached)")
    solve.add_argument("--out", help="directory for trajectory.csv, summary.json, xt.png, phase.png")
    solve.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    solve.add_argument("-v", "--verbose", action="count", default=0)

    simulate = sub.add_parser("simulate", help="integrate the IVP from y(a) of a problem file")
    simulate.add_argument("file", help="problem file, or a bundled problem name (its model, parameters and interval)")
    simulate.add_argument("--y0", help="comma-separated initial state in the model's state order, e.g. x1,v1,x2,v2 "
                                       "(default: the conditions at a, zeros elsewhere)")
    simulate.add_argument("--integrator", choices=["rk4", "cvodes", "collocation"], help="default rk4")
    simulate.add_argument("--step", type=float, help="fixed step in s")
    simulate.add_argument("--segments", type=int, help="output nodes are the segment ends")
    simulate.add_argument("--out", help="directory for trajectory.csv, summary.json, xt.png, phase.png")
    simulate.add_argument("--json", action="store_true", help="print one JSON summary on stdout")

    compare = sub.add_parser("compare", help="solve a problem with several methods and compare them with a reference",
                             epilog="Exit codes: 0 every method solved, 1 some did not, 2 bad input.")
    compare.add_argument("file", help="problem file, or a bundled problem name (see `casbvp list`)")
    from .comparison import DEFAULT_METHODS

    compare.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                         help=f"comma-separated, of: {', '.join(METHODS)} (default {','.join(DEFAULT_METHODS)})")
    compare.add_argument("--segments", type=int,
                         help="shooting segments of every run (default: from the linearization)")
    compare.add_argument("--integrator", choices=["rk4", "cvodes", "collocation"], default="rk4",
                         help="flow map of every run (default rk4)")
    compare.add_argument("--step", type=float, help="fixed step in s (rk4, collocation)")
    compare.add_argument("--out", help="directory for comparison.csv, comparison.md, comparison.png")
    compare.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    sub.add_parser("list", help="list the bundled problems with their titles")
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from .errors import InputError

    try:
        if args.command == "list":
            return _list()
        if args.command == "solve":
            return _solve(args)
        if args.command == "compare":
            return _compare(args)
        return _simulate(args)
    except InputError as err:
        print(f"casbvp: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("casbvp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `casbvp list | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _list() -> int:
    from .errors import CasbvpError
    from .io import bundled_problems, load

    for name, path in bundled_problems().items():
        try:
            title = load(path).title
        except CasbvpError as err:  # a broken bundled file is listed, not fatal for the listing
            title = f"(cannot load: {err})"
        print(f"{name:40s} {title}")
    return 0


def _guess(text):
    if text is None:
        return None
    if text in ("zeros", "simulate"):
        return text
    try:
        return float(text)
    except ValueError:
        from .errors import InputError

        raise InputError(f"--guess must be 'zeros', 'simulate' or a number, got {text!r}") from None


def _check_out(path):
    """Refuse an --out that cannot become a writable directory, before any work and without
    creating anything."""
    if path is None:
        return
    import os
    from pathlib import Path

    from .errors import InputError

    target = Path(path).absolute()
    if target.exists() and not target.is_dir():
        raise InputError(f"--out {path!r} exists and is not a directory")
    existing = target
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"--out {path!r}: {str(existing)!r} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"--out {path!r}: no permission to write in {str(existing)!r}")


def _solve(args) -> int:
    from . import load, solve

    started = time.perf_counter()
    _check_out(args.out)
    bvp = load(args.file)
    solution = solve(bvp, args.method, segments=args.segments, integrator=args.integrator, step=args.step,
                     rtol=args.rtol, atol=args.atol, tol=args.tol, max_iter=args.max_iter, guess=_guess(args.guess),
                     jit=args.jit, throw=False, verbose=args.verbose)
    return _report(solution, args, started)


def _simulate(args) -> int:
    import numpy as np

    from . import load, simulate
    from .bc import LinearBC
    from .errors import InputError

    started = time.perf_counter()
    _check_out(args.out)
    bvp = load(args.file)
    n = bvp.n_states
    if args.y0 is not None:
        try:
            y0 = np.array([float(x) for x in args.y0.split(",")])
        except ValueError:
            raise InputError(f"--y0 must be {n} comma-separated numbers, got {args.y0!r}") from None
    else:
        y0 = bvp.bc.state_at_a(np.zeros(n)) if isinstance(bvp.bc, LinearBC) else np.zeros(n)
    # The file's [solver] integrator settings apply to its IVP too; flags override them.
    options = {k: v for k, v in bvp.solver_options.items() if k in ("integrator", "step", "segments", "rtol", "atol")}
    options.update({k: v for k, v in (("integrator", args.integrator), ("step", args.step), ("segments", args.segments))
                    if v is not None})
    solution = simulate(bvp.model, y0, bvp.interval, params={k: v for k, v in bvp.params.items()},
                        inputs=dict(bvp.inputs), title=f"{bvp.title} (initial value problem)", **options)
    return _report(solution, args, started)


def _compare(args) -> int:
    from . import load
    from .comparison import compare, format_table, to_json, write_comparison

    started = time.perf_counter()
    _check_out(args.out)
    bvp = load(args.file)
    methods = [name.strip() for name in args.methods.split(",")]
    frame = compare(bvp, methods, segments=args.segments, integrator=args.integrator, step=args.step)
    files = {}
    if args.out:
        try:
            files = write_comparison(frame, args.out)
        except OSError as err:
            from .errors import InputError

            raise InputError(f"--out {args.out!r}: cannot write the results ({err.strerror or err})") from None
    if args.json:
        summary = to_json(frame)
        summary["wall_time"] = time.perf_counter() - started
        summary["files"] = files
        print(json.dumps(summary))
    else:
        print(format_table(frame))
        print(f"wall time {time.perf_counter() - started:.1f} s")
        if files:
            print(f"wrote {', '.join(files.values())}")
    return 0 if bool(frame["success"].all()) else 1


def _report(solution, args, started) -> int:
    summary = solution.summary()
    summary["wall_time"] = time.perf_counter() - started
    if args.out:
        try:
            summary["files"] = solution.save(args.out)
        except OSError as err:
            from .errors import InputError

            raise InputError(f"--out {args.out!r}: cannot write the results ({err.strerror or err})") from None
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{solution.title}")
        print(f"  {solution.method}: {solution.message}")
        print(f"  segments {summary['segments']}, iterations {summary['iterations']}, "
              f"conditioning {_fmt(solution.conditioning)}, "
              f"wall time {summary['wall_time']:.2f} s")
        width = max(len(s) for s in solution.states)
        if not solution.success:
            print("  last iterate (NOT a solution):")
        print(f"  {'state':{width}s} {'y(a)':>14s} {'y(b)':>14s}")
        for name, ya, yb in zip(solution.states, solution.y_a, solution.y_b):
            print(f"  {name:{width}s} {ya:14.6g} {yb:14.6g}")
        if args.out:
            print(f"  wrote {', '.join(summary['files'].values())}")
    return 0 if solution.success else 1


def _fmt(value: float) -> str:
    return "n/a" if value != value else f"{value:.3g}"  # NaN: not estimated (an IVP)


if __name__ == "__main__":
    raise SystemExit(main())
