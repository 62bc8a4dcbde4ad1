"""`casbvp ...`: a thin shell over the public API.

Exit codes: 0 solved, 1 not solved, 2 bad input (one line on stderr, no traceback, nothing written).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        # `--seg 40` must not silently become `--segments 40`: a prefix that a later flag shares
        # would change meaning without a word.  Every parser and subparser is built by this class.
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line and exit code 2, like every other bad input
        print(f"casbvp: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _seconds(text: str) -> float:
    """``--time-limit``'s value, refused by argparse (one line, exit 2) unless positive and finite."""
    from ._time_limit import check_time_limit
    from .errors import InputError

    try:
        return check_time_limit(float(text))
    except (ValueError, InputError):  # not a number; or zero, negative, NaN, infinite
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}") from None


def _add_time_limit(command, what: str) -> None:
    command.add_argument("--time-limit", type=_seconds, dest="time_limit", metavar="SECONDS",
                         help=f"wall-clock limit on the whole run (default: none): {what}; the run then exits 1 and "
                              "says so")


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="casbvp", description="Boundary value problems of nonlinear vibrating systems.",
                     epilog="Exit codes: 0 solved, 1 not solved, 2 bad input. `casbvp COMMAND --help` for details.")
    parser.add_argument("--version", action="version", version=f"casbvp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="{solve,simulate,compare,periodic,stability,continue,sweep,control,fit,reproduce,list}")

    solve = sub.add_parser("solve", help="solve a problem file (or a bundled problem by name)")
    solve.add_argument("file", help="problem file, or a bundled problem name (see `casbvp list`)")
    from .control import CONTROL_MAX_ITER
    from .solvers import MAX_ITER, METHODS

    solve.add_argument("--method", choices=list(METHODS), help="solver (default: the file's, else newton)")
    solve.add_argument("--segments", type=int, help="number of shooting segments (default: from the linearization)")
    solve.add_argument("--integrator", choices=["rk4", "rk8", "cvodes", "collocation"],
                       help="flow map of each segment (default: rk8 for an accuracy below 1e-6, rk4 otherwise or "
                            "when a step is given)")
    solve.add_argument("--step", type=float, help="fixed step in s (rk4, rk8, collocation)")
    solve.add_argument("--rtol", type=float, help="CVODES relative tolerance")
    solve.add_argument("--atol", type=float, help="CVODES absolute tolerance")
    solve.add_argument("--tol", type=float, help="tolerance on the scaled residuals of the discrete equations "
                                                  "(default 1e-9)")
    solve.add_argument("--accuracy", type=float, help="target for the estimated global error, relative to each "
                                                       "state's largest value (default 1e-8); the step is refined "
                                                       "until it is met")
    solve.add_argument("--max-iter", type=int, dest="max_iter", help="iteration limit (default 50)")
    solve.add_argument("--guess", help="zeros | simulate | a number | a trajectory CSV file (t and one column per "
                                       "state, e.g. the trajectory.csv of an earlier `solve --out`)")
    compiled = solve.add_mutually_exclusive_group()
    compiled.add_argument("--jit", action="store_true", default=None,
                          help="compile the rk4/rk8 flow map to C, cached on disk (default: compiled where that is "
                               "cheap, at most 6 states, or already cached; the same numbers either way)")
    compiled.add_argument("--no-jit", action="store_false", dest="jit", help="evaluate the flow map in CasADi's "
                                                                             "virtual machine only")
    solve.add_argument("--no-fallback", action="store_true", dest="no_fallback",
                       help="direct solve only (by default a failed newton solve tries more segments, a simulated "
                            "guess and continuation)")
    solve.add_argument("--fallback-budget", type=float, dest="fallback_budget", metavar="SECONDS",
                       help="wall-clock limit on the fallback steps together (default: none; the outcome is decided "
                            "by --fallback-steps, so a slow machine gives the same answer, only later)")
    solve.add_argument("--fallback-steps", type=int, dest="fallback_steps", metavar="N",
                       help="continuation steps the fallback may take together (default 20000)")
    _add_time_limit(solve, "it stops between iterations, refinements and fallback steps, keeping the last iterate "
                           "(status time_limit)")
    solve.add_argument("--out", help="directory for trajectory.csv, summary.json, xt.png, phase.png")
    solve.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    solve.add_argument("-v", "--verbose", action="count", default=0,
                       help="print Newton's iteration log and each fallback step on stderr")

    simulate = sub.add_parser("simulate", help="integrate the IVP from y(a) of a problem file")
    simulate.add_argument("file", help="problem file, or a bundled problem name (its model, parameters and interval)")
    simulate.add_argument("--y0", help="comma-separated initial state in the model's state order, e.g. x1,v1,x2,v2 "
                                       "(default: the conditions at a, zeros elsewhere)")
    simulate.add_argument("--integrator", choices=["rk4", "rk8", "cvodes", "collocation"], help="default rk4")
    simulate.add_argument("--step", type=float, help="fixed step in s")
    simulate.add_argument("--segments", type=int, help="output nodes are the segment ends")
    _add_time_limit(simulate, "it stops between segments, keeping the nodes computed")
    simulate.add_argument("--out", help="directory for trajectory.csv, summary.json, xt.png, phase.png")
    simulate.add_argument("--json", action="store_true", help="print one JSON summary on stdout")

    compare = sub.add_parser("compare", help="solve a problem with several methods and compare them with a reference",
                             epilog="Exit codes: 0 the reference solved and every method meets --accuracy against "
                                    "it, 1 not, 2 bad input.")
    compare.add_argument("file", help="problem file, or a bundled problem name (see `casbvp list`)")
    from .comparison import DEFAULT_ACCURACY, DEFAULT_METHODS

    compare.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                         help=f"comma-separated, of: {', '.join(METHODS)} (default {','.join(DEFAULT_METHODS)})")
    compare.add_argument("--segments", type=int,
                         help="shooting segments of every run (default: from the linearization)")
    compare.add_argument("--integrator", choices=["rk4", "rk8", "cvodes", "collocation"], default="rk4",
                         help="flow map of every run (default rk4)")
    compare.add_argument("--step", type=float, help="fixed step in s (rk4, rk8, collocation)")
    compare.add_argument("--accuracy", type=float, default=DEFAULT_ACCURACY,
                         help="largest error against the reference (relative to each state's largest value) a "
                              f"method may have to meet the accuracy (default {DEFAULT_ACCURACY:g})")
    compare.add_argument("--no-fallback", action="store_true", dest="no_fallback",
                         help="direct newton only (by default a failed newton run falls back as in `solve`)")
    _add_time_limit(compare, "each run gets what is left of it, and the runs (and the reference) not started by then "
                             "are not made")
    compare.add_argument("--out", help="directory for comparison.csv, comparison.md, comparison.png")
    compare.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    periodic = sub.add_parser("periodic", help="find a periodic orbit (limit cycle), its period and Floquet multipliers")
    periodic.add_argument("file", help="problem file (its model and parameters; [periodic] options), or a bundled name")
    periodic.add_argument("--guess", help="comma-separated start state of the simulated guess (default: the file's, "
                                          "else 0.1 in every state), or a trajectory CSV over one period (t and one "
                                          "column per state, as --out writes): Newton from it, no simulation, so "
                                          "an unstable orbit too; its time span is the period guess")
    periodic.add_argument("--period", type=float, help="first guess of the period (s); for a forced model the forcing period")
    periodic.add_argument("--phase", help="poincare (default), integral, or STATE=VALUE (e.g. v1=0)")
    periodic.add_argument("--segments", type=int, help="shooting segments around the orbit (default ≥ 20)")
    periodic.add_argument("--integrator", choices=["rk4", "rk8", "cvodes", "collocation"],
                          help="default: rk8 for an accuracy below 1e-6, rk4 otherwise or when a step is given")
    periodic.add_argument("--step", type=float, help="fixed step in s (rk4, rk8, collocation)")
    periodic.add_argument("--rtol", type=float, help="CVODES relative tolerance")
    periodic.add_argument("--atol", type=float, help="CVODES absolute tolerance")
    periodic.add_argument("--accuracy", type=float, help="target for the estimated error of the orbit, its period "
                                                          "(relative to 1 + T) and amplitudes (default 1e-8); the step "
                                                          "is refined until it is met")
    periodic.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                          help="override a parameter, e.g. --param mu=3 (repeatable)")
    _add_time_limit(periodic, "it stops as solve does, or while the guess is simulated")
    periodic.add_argument("--out", help="directory for trajectory.csv, summary.json, xt.png, phase.png, multipliers.png")
    periodic.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    periodic.add_argument("-v", "--verbose", action="count", default=0,
                          help="print Newton's iteration log on stderr")

    stability = sub.add_parser("stability", help="equilibrium, eigenvalues and the linearized stability verdict")
    stability.add_argument("file", help="problem file (its model and parameters), or a bundled name")
    stability.add_argument("--guess", help="comma-separated start of the search for the equilibrium (default: the origin)")
    stability.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                           help="override a parameter (repeatable)")
    stability.add_argument("--json", action="store_true", help="print one JSON summary on stdout")

    cont = sub.add_parser("continue", help="follow equilibria, periodic orbits or BVP solutions in a parameter",
                          epilog="Exit codes: 0 the target was reached, 1 the branch stopped before it, 2 bad input.")
    cont.add_argument("file", help="problem file, or a bundled problem name")
    cont.add_argument("--param", required=True, help="a model parameter (mu, beta[1]); for BVPs also a boundary value "
                                                      "fixed by a condition (v1(b)), homotopy:bc or homotopy:nonlinear "
                                                      "(from 0 to 1)")
    cont.add_argument("--from", type=float, dest="start", metavar="VALUE",
                      help="starting value of the (model) parameter (default: the file's)")
    cont.add_argument("--to", required=True, type=float, help="target value of the parameter")
    cont.add_argument("--of", choices=["bvp", "equilibrium", "periodic"],
                      help="what to follow (default: the BVP when the file has [bc], else equilibria)")
    cont.add_argument("--arclength", action="store_true", default=True,
                      help="pseudo-arclength steps, which pass folds (the default)")
    cont.add_argument("--natural", action="store_true", help="natural-parameter steps instead (stop at a fold)")
    cont.add_argument("--follow-hopf", action="store_true", dest="follow_hopf",
                      help="with --of equilibrium: start the periodic branch at the first Hopf point and follow it to --to")
    cont.add_argument("--ds", type=float, help="first step (default: 1/50 of the way)")
    cont.add_argument("--max-steps", type=int, default=200, dest="max_steps", help="default 200")
    cont.add_argument("--segments", type=int, help="shooting segments (BVPs, orbits)")
    cont.add_argument("--step", type=float, help="fixed RK4 step in s (BVPs, orbits); kept as given, so --accuracy "
                                                 "is then only checked")
    cont.add_argument("--accuracy", type=float, help="global error every point of a BVP or orbit branch must meet, "
                                                     "relative to each state's largest value (default 1e-8)")
    cont.add_argument("--at", type=float, nargs="+", metavar="VALUE",
                      help="parameter values to land on exactly on the way (the rows with a `label`)")
    cont.add_argument("--guess", help="comma-separated state: where the equilibrium search starts (--of equilibrium) or "
                                      "where the simulated orbit guess starts (--of periodic); with --of periodic also "
                                      "a trajectory CSV over one period (no simulation); default: the file's")
    cont.add_argument("--switch", choices=["branch_point", "period_doubling"],
                      help="then follow the other branch through the first such point of the branch, to --to")
    cont.add_argument("--curve", choices=["hopf", "fold", "period_doubling", "neimark_sacker"],
                      help="then follow the first Hopf point (or fold) of the equilibrium branch, or the first fold "
                           "(cyclic fold), period doubling or Neimark-Sacker (torus) point of the orbit branch, in "
                           "two parameters: --param free, --along varied to --along-to (the stability boundary "
                           "itself; a Neimark-Sacker curve's rows carry kappa = cos(theta), theta and the rotation "
                           "number, and it ends at a 1:1 or 1:2 resonance)")
    cont.add_argument("--along", metavar="PARAM", help="the varied parameter of --curve")
    cont.add_argument("--along-to", type=float, dest="along_to", metavar="VALUE", help="where --along goes")
    cont.add_argument("--map", metavar="SWEEP", help="a `casbvp sweep` output (Parquet) of the same plane: "
                                                    "boundary.png draws the --curve over its stability map")
    _add_time_limit(cont, "no continuation step starts after it, and the branch so far is kept (--resume continues it)")
    cont.add_argument("--out", help="directory for branch.csv, events.json, bifurcation.png (and the resume state)")
    cont.add_argument("--resume", action="store_true", help="continue the branch saved in --out from its last point")
    cont.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    cont.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")

    sw = sub.add_parser("sweep", help="evaluate a problem over a parameter grid: stability maps, BVP sweeps",
                        epilog="Exit codes: 0 every point evaluated, 1 some points failed, 2 bad input.")
    sw.add_argument("file", help="problem file, a bundled problem name, or MODULE:FUNCTION -- a builder that "
                                 "returns a Model, BVP or System; it is imported and run, with your rights, so "
                                 "name only code you trust (standard-library modules are refused)")
    sw.add_argument("--param", action="append", default=[], required=True, metavar="SPEC",
                    help="NAME=lo:hi:n, NAME=log:lo:hi:n or NAME=v1,v2,... (with --lhs: NAME=lo:hi); repeatable")
    sw.add_argument("--what", choices=["stability", "bvp", "periodic", "simulate"], default="stability",
                    help="what to evaluate at each point (default stability: the equilibrium's eigenvalues)")
    sw.add_argument("--lhs", type=int, metavar="N", help="N points of a Latin hypercube over the --param ranges")
    sw.add_argument("--seed", type=int, default=0, help="seed of the Latin hypercube (default 0)")
    sw.add_argument("--out", default="sweep.parquet", help="Parquet dataset (a directory, one file per chunk) "
                                                           "(default sweep.parquet); the map and summary go beside it")
    sw.add_argument("--resume", action="store_true", help="continue the sweep in --out, skipping the chunks done")
    _add_time_limit(sw, "no chunk starts after it (those running finish), and the chunks done are kept "
                        "(--resume continues)")
    sw.add_argument("--workers", type=int, help="local worker processes (default: the machine's cores)")
    sw.add_argument("--scheduler", help="local:N for a Dask LocalCluster of N workers, or a scheduler address "
                                        "(tcp://host:8786)")
    sw.add_argument("--chunk-size", type=int, dest="chunk_size", help="points per task (default by --what)")
    sw.add_argument("--no-fallback", action="store_true", dest="no_fallback",
                    help="--what bvp: direct solves only (by default a failed point tries the fallback steps)")
    sw.add_argument("--accuracy", type=float,
                    help="--what bvp or periodic: target for each point's estimated global error (default: the "
                         "file's [solver] or [periodic] accuracy, else 1e-8); a point is solved only when it is met")
    sw.add_argument("--color", help="column that colours the map (default: the figure of merit, e.g. max_real_eig; "
                                    "amplitude_x1 for a limit-cycle amplitude map)")
    sw.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    ctl = sub.add_parser("control", help="optimal control to rest (IPOPT), LQR baseline, smallest working bound, "
                                         "passive design of a file with [control] / [design]",
                         description="Solve the file's optimal-control problem by multiple shooting and IPOPT, check "
                                     "it by casbvp's residuals and a DOP853 re-simulation, and optionally compare with "
                                     "saturated LQR (--lqr), bisect for the smallest working input bound (--bisect), "
                                     "and choose design parameters for the largest stability margin (--design).",
                         epilog="Exit codes: 0 solved, 1 not solved (the message says \"infeasible\" when IPOPT found "
                                "the problem locally infeasible), 2 bad input.")
    ctl.add_argument("file", help="problem file with [control] and/or [design], or a bundled name (control/...)")
    ctl.add_argument("--umax", type=float, help="bound |u| <= UMAX on every input (default: the file's)")
    ctl.add_argument("--horizon", type=float, help="horizon in s (default: the file's)")
    ctl.add_argument("--intervals", type=int, help="control intervals (default: the file's, else 200)")
    ctl.add_argument("--substeps", type=int, help="RK4 steps per interval (default: the file's, else 4)")
    ctl.add_argument("--control", choices=["constant", "linear"], dest="shape",
                     help="piecewise constant or piecewise linear input (default: the file's, else constant)")
    ctl.add_argument("--objective", choices=["quadratic", "min-time", "min-peak"], help="default: the file's")
    ctl.add_argument("--lqr", action="store_true", help="also compare with saturated LQR in the same objective "
                                                        "(terminal cost instead of terminal conditions for both)")
    ctl.add_argument("--bisect", action="store_true", help="also find the smallest working bound to 1e-3 by bisection, "
                                                           "on the grid and on twice the intervals")
    ctl.add_argument("--design", action="store_true", help="run the file's [design] (the default when it has no [control])")
    ctl.add_argument("--max-iter", type=int, dest="max_iter",
                     help=f"IPOPT iterations of each optimal-control solve (default {CONTROL_MAX_ITER}, at most "
                          f"{MAX_ITER})")
    _add_time_limit(ctl, "IPOPT stops between its iterations, the bisection and the design between their "
                         "evaluations, keeping what they have")
    ctl.add_argument("--out", help="directory for trajectory.csv, summary.json and the figures")
    ctl.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    ctl.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    ctl.add_argument("-v", "--verbose", action="count", default=0,
                     help="print IPOPT's iteration log on stdout (not with --json)")

    fit = sub.add_parser("fit", help="estimate model parameters (and the initial state) from measurements",
                         description="Fit the file's model to measured states by multiple-shooting least squares "
                                     "(generalized Gauss-Newton): estimates with standard errors, 95 % confidence "
                                     "intervals and correlations, residuals, the fitted trajectory and a figure.",
                         epilog="Exit codes: 0 converged (estimate determined), 1 not converged or not identifiable, "
                                "2 bad input.")
    fit.add_argument("file", help="problem file (its model; its parameter values start the estimated ones), or a "
                                  "bundled name")
    fit.add_argument("--data", required=True, help="CSV with a column t, measured states (x1, ...) and optional "
                                                   "sigma_<state> standard deviations")
    fit.add_argument("--estimate", action="append", required=True, metavar="NAME[=LO:HI]",
                     help="a parameter to estimate, with bounds (a side may be empty), e.g. 'beta[1]=0:1' (repeatable)")
    fit.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                     help="a parameter value: fixed ones, and the start of estimated ones (repeatable)")
    fit.add_argument("--initial", help="'free' (default: y(a) is estimated) or known initial values STATE=VALUE,...")
    fit.add_argument("--weight", action="append", default=[], metavar="STATE=W",
                     help="relative weight of a measured state when the data give no sigmas (repeatable)")
    fit.add_argument("--interval", metavar="A:B", help="time interval (default: the file's, else the data's)")
    fit.add_argument("--method", choices=["gauss-newton", "ipopt"], help="generalized Gauss-Newton (default) or "
                                                                         "IPOPT; either is verified by casbvp")
    fit.add_argument("--integrator", choices=["rk4", "rk8"], help="fixed-step flow map (default rk4)")
    fit.add_argument("--step", type=float, help="fixed step in s, kept as given (default: refined until the "
                                                "integration error is 1 %% of each standard error)")
    fit.add_argument("--max-iter", type=int, dest="max_iter", help="Gauss-Newton iterations per step (default 50)")
    fit.add_argument("--out", help="directory for trajectory.csv, residuals.csv, fit.png and summary.json")
    fit.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    fit.add_argument("-v", "--verbose", action="count", default=0, help="print the iteration log on stderr")
    _add_time_limit(fit, "no iteration or refinement starts after it, and the last iterate is kept (status time_limit)")

    rep = sub.add_parser("reproduce", help="solve every case of the thesis and write trajectories, figures and a summary",
                         epilog="Exit codes: 0 every selected case solved and verified, 1 some not, 2 bad input.")
    rep.add_argument("what", choices=["thesis"], help="what to reproduce")
    rep.add_argument("--out", default="results/thesis", help="directory (default results/thesis): one folder per case, "
                                                             "summary.csv and summary.md")
    rep.add_argument("--only", metavar="GLOB", help="comma-separated patterns of case ids, e.g. 'table4-*,table12-comb1-*'")
    rep.add_argument("--workers", type=int, help="local worker processes (default: the machine's cores)")
    rep.add_argument("--budget", type=float, metavar="SECONDS",
                     help="wall-clock limit on each case's fallback (default: none; the fallback's budget of "
                          "continuation steps decides, so the verdicts do not depend on the machine's speed)")
    rep.add_argument("--accuracy", type=float, help="target for each case's estimated global error (default 1e-8, "
                                                     "as solve)")
    _add_time_limit(rep, "no case starts after it, and a case it stops is not kept as done (--resume solves it "
                         "again)")
    rep.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    rep.add_argument("--resume", action="store_true", help="keep the cases an earlier run into --out finished (same "
                                                           "problem file and casbvp source); solve the rest")
    rep.add_argument("--stored-guesses", action="store_true", dest="stored_guesses",
                     help="start from the guesses stored with the problem files ([solver] guess_file); by default "
                          "they are ignored, so the counts come from a run without them")
    rep.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    sub.add_parser("list", help="list the bundled problems with their titles")
    parser.commands = sub.choices
    return parser


def _unrecognized(parser, command, extras) -> str:
    """argparse's message for unknown arguments, with the full flags an abbreviation stands for."""
    message = f"unrecognized arguments: {' '.join(extras)}"
    flags = [flag for action in parser.commands[command]._actions for flag in action.option_strings]
    for token in extras:
        prefix = token.partition("=")[0]
        if prefix.startswith("--") and prefix not in flags:
            matches = [flag for flag in flags if flag.startswith(prefix)]
            if matches:
                return message + f" (abbreviated flags are not accepted: did you mean {' or '.join(matches)}?)"
    return message


def main(argv=None) -> int:
    parser = _parser()
    args, extras = parser.parse_known_args(argv)
    if extras:
        parser.error(_unrecognized(parser, args.command, extras))
    from .errors import InputError, NotFoundError

    try:
        commands = {"list": lambda a: _list(), "solve": _solve, "compare": _compare, "periodic": _periodic,
                    "stability": _stability, "continue": _continue, "sweep": _sweep, "reproduce": _reproduce,
                    "control": _control, "simulate": _simulate, "fit": _fit}
        return commands[args.command](args)
    except InputError as err:
        print(f"casbvp: error: {err}", file=sys.stderr)
        return 2
    except NotFoundError as err:
        print(f"casbvp: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("casbvp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `casbvp list | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _list() -> int:
    from .errors import CasbvpError
    from .io import bundled_problems, load_system

    for name, path in bundled_problems().items():
        try:
            title = load_system(path).title
        except CasbvpError as err:  # a broken bundled file is listed, not fatal for the listing
            title = f"(cannot load: {err})"
        print(f"{name:40s} {title}")
    return 0


def _guess(text, model):
    if text is None:
        return None
    if text in ("zeros", "simulate"):
        return text
    try:
        return float(text)
    except ValueError:
        pass
    from pathlib import Path

    if Path(text).exists():  # StoredGuess refuses what is not a regular file, and says so
        from .solvers.stored import StoredGuess

        return StoredGuess(text, model, label="--guess")
    from .errors import InputError

    raise InputError(f"--guess must be 'zeros', 'simulate', a number or a trajectory CSV file (t and one column "
                     f"per state, as `solve --out` writes), got {text!r}: not a number, and no such file") from None


def _orbit_guess(text, model):
    """--guess of an orbit: a trajectory when the value names a CSV file (or any existing file),
    else a start state of comma-separated numbers."""
    from pathlib import Path

    if text.lower().endswith(".csv") or Path(text).exists():  # StoredGuess says what is wrong with the file
        from .solvers.stored import StoredGuess

        return StoredGuess(text, model, label="--guess")
    try:
        [float(x) for x in text.split(",")]
    except ValueError:
        from .errors import InputError

        raise InputError(f"--guess must be {model.n_states} comma-separated numbers (a start state) or a trajectory "
                         f"CSV file (t and one column per state), got {text!r}: not numbers, and no such file") from None
    return _vector(text, model.n_states, "--guess")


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
    from ._linear import CLI_DENSE_UP_TO, dense_below

    started = time.perf_counter()
    _check_out(args.out)
    bvp = load(args.file)
    # A repeated run loads the library the first one compiled: the interpreter's start-up is then
    # most of the time.  A problem file's own `jit` is kept.
    jit = args.jit if args.jit is not None or "jit" in bvp.solver_options else "auto"
    # One small problem solved once: dense linear algebra spares loading SciPy's sparse LU (0.3 s).
    with dense_below(CLI_DENSE_UP_TO):
        solution = solve(bvp, args.method, segments=args.segments, integrator=args.integrator, step=args.step,
                         rtol=args.rtol, atol=args.atol, tol=args.tol, accuracy=args.accuracy,
                         max_iter=args.max_iter, guess=_guess(args.guess, bvp.model),
                         jit=jit, throw=False, verbose=args.verbose, fallback=None if args.no_fallback else "auto",
                         fallback_budget=args.fallback_budget, fallback_max_steps=args.fallback_steps,
                         time_limit=args.time_limit)
    changed = solution.stats.get("settings_changed")
    if changed:
        print(f"casbvp: note: {_changed_settings(changed)} (solved by the fallback; see stats.fallback)",
              file=sys.stderr)
    return _report(solution, args, started)


def _changed_settings(changed: dict) -> str:
    """One clause per setting the fallback changed, e.g. 'segments 70 instead of the 1 asked for'."""
    parts = []
    for key, change in changed.items():
        fmt = (lambda v: f"{v:d}") if key == "segments" else (lambda v: f"{v:.6g} s")
        whose = "asked for" if change["requested"] is not None else "of the direct solve"
        parts.append(f"{key} {fmt(change['used'])} instead of the {fmt(change['direct'])} {whose}")
    return "; ".join(parts)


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
        start = bvp.bc if isinstance(bvp.bc, LinearBC) else bvp if hasattr(bvp, "state_at_a") else None  # multipoint
        y0 = start.state_at_a(np.zeros(n)) if start is not None else np.zeros(n)
    # The file's [solver] integrator settings apply to its IVP too; flags override them.
    options = {k: v for k, v in bvp.solver_options.items() if k in ("integrator", "step", "segments", "rtol", "atol")}
    options.update({k: v for k, v in (("integrator", args.integrator), ("step", args.step), ("segments", args.segments))
                    if v is not None})
    solution = simulate(bvp.model, y0, bvp.interval, params={k: v for k, v in bvp.params.items()},
                        inputs=dict(bvp.inputs), title=f"{bvp.title} (initial value problem)", source=bvp.source,
                        time_limit=args.time_limit, **options)
    return _report(solution, args, started)


def _compare(args) -> int:
    from . import load
    from .comparison import all_meet_accuracy, compare, format_table, to_json, write_comparison

    started = time.perf_counter()
    _check_out(args.out)
    bvp = load(args.file)
    methods = [name.strip() for name in args.methods.split(",")]
    frame = compare(bvp, methods, segments=args.segments, integrator=args.integrator, step=args.step,
                    accuracy=args.accuracy, fallback=None if args.no_fallback else "auto", time_limit=args.time_limit)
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
    return 0 if all_meet_accuracy(frame) else 1


def _vector(text, n, flag):
    import numpy as np

    from .errors import InputError

    try:
        values = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise InputError(f"{flag} must be {n} comma-separated numbers, got {text!r}") from None
    if values.size != n:
        raise InputError(f"{flag} must have {n} entries (one per state), got {values.size}")
    return values


def _overrides(items, system):
    from .errors import InputError

    out = dict(system.params)
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise InputError(f"--param must be NAME=VALUE, got {item!r}")
        name = name.strip()
        if name not in system.model.param_names:
            raise InputError(f"unknown parameter {name!r}; expected one of: {', '.join(system.model.param_names)}")
        try:
            out[name] = float(value)
        except ValueError:
            raise InputError(f"--param {name} must be a number, got {value!r}") from None
    return out


def _phase(text):
    from .errors import InputError

    if text is None or text in ("poincare", "integral"):
        return text
    name, sep, value = text.partition("=")
    if sep:
        try:
            return {name.strip(): float(value)}
        except ValueError:
            pass
    raise InputError(f"--phase must be 'poincare', 'integral' or STATE=VALUE (e.g. v1=0), got {text!r}")


def _periodic(args) -> int:
    from .io import load_system
    from .periodic import periodic

    started = time.perf_counter()
    _check_out(args.out)
    system = load_system(args.file)
    options = dict(system.periodic)
    guess = options.pop("guess", None)
    if args.guess is not None:
        guess = _orbit_guess(args.guess, system.model)
    for key in ("period", "segments", "integrator", "step", "rtol", "atol", "accuracy"):
        if getattr(args, key) is not None:
            options[key] = getattr(args, key)
    phase = _phase(args.phase)
    if phase is not None:
        from .errors import InputError
        from .periodic import is_autonomous

        if not is_autonomous(system.model):
            raise InputError("the model depends on t (a forced response): its period and phase are the forcing's, "
                             "so --phase does not apply")
        options["phase"] = phase
    params = _overrides(args.param, system)
    changed = ", ".join(f"{k} = {v:g}" for k, v in params.items() if v != system.params.get(k))
    title = f"{system.title}: periodic orbit" + (f" ({changed})" if changed else "")
    solution = periodic(system.model, guess=guess, params=params, inputs=system.inputs, throw=False,
                        verbose=args.verbose, title=title, time_limit=args.time_limit, **options)
    code = _report(solution, args, started)
    if not args.json and solution.discretely_solved:
        error = "" if solution.period_error is None else f" (estimated error {solution.period_error:.1e} of 1 + T)"
        print(f"  period {solution.period:.12g} s{error}; {solution.stability}: {solution.stability_reason}")
        print("  amplitude " + ", ".join(f"{k} {v:.10g}" + ("" if solution.amplitude_error[k] is None else
                                                            f" (±{solution.amplitude_error[k]:.1e} relative)")
                                         for k, v in solution.amplitude.items()))
        trivial = solution.multiplier_accuracy["trivial"]
        print("  multipliers " + ", ".join(_complex(v) for v in solution.multipliers)
              + ("" if trivial is None else f"; trivial one {trivial:.1e} from 1"))
        lv = solution.liouville
        print(f"  Liouville: Σ log|λ| = {lv['sum_log']:.10g}, ∫ tr J dt = {lv['trace_integral']:.10g}")
    return code


def _complex(value) -> str:
    return f"{value.real:.6g}" if value.imag == 0 else f"{value.real:.6g}{value.imag:+.6g}i"


def _stability(args) -> int:
    from .io import load_system
    from .stability import equilibrium

    system = load_system(args.file)
    guess = system.equilibrium_guess if args.guess is None else _vector(args.guess, system.model.n_states, "--guess")
    eq = equilibrium(system.model, params=_overrides(args.param, system), inputs=system.inputs, guess=guess)
    if args.json:
        print(json.dumps({"title": system.title, **eq.summary()}))
    else:
        print(system.title)
        print("  equilibrium " + ", ".join(f"{k} = {v:.6g}" for k, v in zip(system.model.states, eq.y))
              + f" (|f| = {eq.residual:.1e})")
        print("  eigenvalues " + ", ".join(_complex(v) for v in eq.eigenvalues))
        print(f"  {eq.verdict}: {eq.reason}")
    return 0


def _continue(args) -> int:
    from . import continuation
    from .errors import InputError, NotFoundError
    from .io import load_system
    from .periodic import hopf_orbit, periodic

    started = time.perf_counter()
    _check_out(args.out)
    if args.resume and args.out is None:
        raise InputError("--resume needs --out, the directory of the branch to resume")
    if args.max_steps < 1:
        raise InputError(f"--max-steps must be a positive integer, got {args.max_steps}")
    for flag, value in (("--ds", args.ds), ("--step", args.step)):
        if value is not None and not (value > 0 and value < float("inf")):
            raise InputError(f"{flag} must be a positive number, got {value:g}")
    if args.segments is not None and args.segments < 1:
        raise InputError(f"--segments must be a positive integer, got {args.segments}")
    if args.accuracy is not None:
        from .solvers import check_accuracy

        check_accuracy(args.accuracy)
    for flag, value in (("--along", args.along), ("--along-to", args.along_to)):
        if (value is None) != (args.curve is None):
            raise InputError(f"--curve needs --along and --along-to (and they go with --curve only): {flag} is "
                             f"{'missing' if value is None else 'given without --curve'}")
    if args.curve is not None and args.along == args.param:
        raise InputError(f"--along must be another parameter than --param ({args.param!r}): a curve needs two")
    if args.map is not None and (args.curve is None or args.out is None):
        raise InputError("--map draws a --curve over a sweep's map: it needs --curve and --out")
    system = load_system(args.file)
    what = args.of or ("bvp" if system.bvp is not None else "equilibrium")
    if what == "bvp" and system.bvp is None:
        raise InputError(f"{args.file}: --of bvp needs [interval] and [bc] in the file")
    if args.follow_hopf and what != "equilibrium":
        raise InputError("--follow-hopf goes with --of equilibrium")
    if args.curve == "hopf" and what != "equilibrium":
        raise InputError("--curve hopf follows Hopf points of equilibria: it goes with --of equilibrium")
    if args.curve == "period_doubling" and what != "periodic":
        raise InputError("--curve period_doubling follows period doublings of orbits: it goes with --of periodic")
    if args.curve == "neimark_sacker" and what != "periodic":
        raise InputError("--curve neimark_sacker follows Neimark-Sacker (torus) points of orbits: it goes with "
                         "--of periodic")
    if args.curve is not None and what == "bvp":
        raise InputError("--curve goes with --of equilibrium or --of periodic")
    if args.curve is not None and args.along not in system.model.param_names:
        raise InputError(f"unknown parameter {args.along!r} for --along; expected one of: "
                         f"{', '.join(system.model.param_names)}")
    if args.switch == "period_doubling" and what != "periodic":
        raise InputError("--switch period_doubling goes with --of periodic (a period doubling is an event of orbits)")
    if args.switch is not None and what == "bvp":
        raise InputError("--switch goes with --of equilibrium or --of periodic")
    if args.guess is None:
        guess = None
    elif what == "periodic":
        guess = _orbit_guess(args.guess, system.model)
    elif args.guess.lower().endswith(".csv"):
        raise InputError(f"--guess {args.guess!r}: a trajectory guess goes with --of periodic; an equilibrium's search "
                         f"starts from a state ({system.model.n_states} comma-separated numbers)")
    else:
        guess = _vector(args.guess, system.model.n_states, "--guess")
    if what != "bvp" and args.param not in system.model.param_names:
        raise InputError(f"unknown parameter {args.param!r} to continue in; expected one of: "
                         f"{', '.join(system.model.param_names)}")
    params = dict(system.params)
    if args.start is not None:
        if what == "bvp" and args.param not in system.model.param_names:
            raise InputError("--from sets a model parameter's starting value; a homotopy starts at 0 and a boundary "
                             "value at the file's value")
        params[args.param] = args.start
    from ._time_limit import deadline_after

    # One limit for the whole command: the orbit to start from, the branch, and a Hopf branch after it.
    options = dict(to=args.to, arclength=not args.natural, ds=args.ds, max_steps=args.max_steps,
                   progress=not args.quiet, out=args.out, resume=args.resume, accuracy=args.accuracy, at=args.at,
                   deadline=deadline_after(args.time_limit, started))
    branches = []
    orbit = None
    if what == "bvp":
        bvp = system.bvp if args.start is None else system.bvp.replace(params={args.param: args.start})
        branch = continuation(bvp, args.param, segments=args.segments, step=args.step, **options)
    elif what == "equilibrium":
        branch = continuation(system.model, args.param, params=params, inputs=system.inputs,
                              guess=guess if guess is not None else system.equilibrium_guess, **options)
    else:
        settings = {k: v for k, v in system.periodic.items() if k != "guess"}
        settings.update({k: v for k, v in (("segments", args.segments), ("step", args.step),
                                           ("accuracy", args.accuracy)) if v is not None})
        orbit = periodic(system.model, guess=guess if guess is not None else system.periodic.get("guess"),
                         params=params, inputs=system.inputs, time_limit=args.time_limit, deadline=options["deadline"],
                         throw=False, **settings)
        if not orbit.success:  # an outcome (the time limit among them), not bad input
            raise NotFoundError(f"the periodic orbit to start the branch from was not solved: {orbit.message}")
        branch = continuation(orbit, args.param, segments=args.segments, step=args.step, **options)
    branches.append(branch)
    extra = {}  # name -> (branch, subfolder)
    if args.switch is not None:
        points = [e for e in branch.attrs["events"] if e["kind"] == args.switch]
        if not points:
            raise InputError(f"--switch {args.switch}: the branch has no {args.switch.replace('_', ' ')} between "
                             f"{args.param} = {branch[args.param].iloc[0]:g} and {branch[args.param].iloc[-1]:g}")
        sub_out = None if args.out is None else f"{args.out}/switched"
        extra["switched"] = continuation(orbit if orbit is not None else system.model, args.param, switch=points[0],
                                         params=params, inputs=system.inputs,
                                         **{**options, "out": sub_out, "resume": False})
        branches.append(extra["switched"])
    curve = None
    if args.curve is not None:
        points = [e for e in branch.attrs["events"] if e["kind"] == args.curve]
        if not points:
            raise InputError(f"--curve {args.curve}: the branch has no {args.curve} point between {args.param} = "
                             f"{branch[args.param].iloc[0]:g} and {branch[args.param].iloc[-1]:g}")
        # A curve of orbits starts from the orbit of its branch (its model, parameters, discretization).
        curve = continuation(orbit if orbit is not None else system.model, (args.along, args.param), to=args.along_to,
                             start=points[0], params=None if orbit is not None else params,
                             inputs=None if orbit is not None else system.inputs, ds=None, max_steps=args.max_steps,
                             progress=not args.quiet, accuracy=args.accuracy if orbit is not None else None,
                             out=None if args.out is None else f"{args.out}/curve", deadline=options["deadline"])
    hopf = [e for e in branch.attrs["events"] if e["kind"] == "hopf"]
    if args.follow_hopf and not hopf and not args.json:
        print(f"no Hopf point on the equilibrium branch between {args.param} = {branch[args.param].iloc[0]:g} and "
              f"{branch[args.param].iloc[-1]:g}: no periodic branch to follow", file=sys.stderr)
    sub = None if args.out is None else f"{args.out}/periodic"
    if args.follow_hopf and hopf:
        orbit = hopf_orbit(system.model, hopf[0], args.param, params=params, inputs=system.inputs)
        start = float(branch[args.param].iloc[0])
        margin = 0.1 * abs(args.to - start)
        window = (min(start, args.to) - margin, max(start, args.to) + margin)
        branches.append(continuation(orbit, args.param, grow=True, window=window,
                                     **{**options, "out": sub, "resume": False}))
    files = {}
    if args.out:
        from pathlib import Path

        from .plotting import plot_bifurcation

        path = Path(args.out) / "bifurcation.png"
        kinds = list(dict.fromkeys(b.attrs["kind"] for b in branches))
        what = (f"BVP solutions in {args.param}" if kinds == ["bvp"] else
                f"{' and '.join(kinds)} branch{'es' if len(kinds) > 1 else ''} in {args.param}; solid: stable, "
                "dashed: unstable")
        plot_bifurcation(branches, path, title=f"{system.title}\n{what}")
        files = {"branch": str(Path(args.out) / "branch.csv"), "events": str(Path(args.out) / "events.json"),
                 "bifurcation": str(path)}
        if args.follow_hopf and hopf:
            files.update(periodic_branch=f"{sub}/branch.csv", periodic_events=f"{sub}/events.json")
        if "switched" in extra:
            files.update(switched_branch=f"{args.out}/switched/branch.csv",
                         switched_events=f"{args.out}/switched/events.json")
        if curve is not None:
            from .plotting import plot_boundary

            sweep_map = None
            if args.map is not None:
                import pandas as pd

                try:
                    sweep_map = pd.read_parquet(args.map)
                except (OSError, ValueError) as err:
                    raise InputError(f"--map {args.map}: not a sweep output that can be read ({type(err).__name__})") \
                        from None
                sweep_map.attrs["params"] = [c for c in (args.along, args.param) if c in sweep_map.columns]
            boundary = Path(args.out) / "boundary.png"
            plot_boundary(curve, boundary, sweep=sweep_map,
                          title=f"{system.title}\n{args.curve.replace('_', ' ')} curve in ({args.along}, "
                                f"{args.param})")
            files.update(curve=f"{args.out}/curve/branch.csv", curve_events=f"{args.out}/curve/events.json",
                         boundary=str(boundary))
    if curve is not None:
        branches.append(curve)
    reached = [b.attrs["stop"] == "target reached" for b in branches]
    # The branch asked for, and the switched branch or the curve asked for after it, must arrive (the
    # periodic branch of --follow-hopf ends where its window does); a branch the time limit stopped,
    # that one too, is a run cut short.
    counted = [branch, *extra.values(), *([curve] if curve is not None else [])]
    stopped = any(b.attrs.get("limit") == "time" for b in [*branches, *counted])
    ok = all(b.attrs["stop"] == "target reached" for b in counted) and not stopped
    if args.json:
        print(json.dumps({"title": system.title, "param": args.param, "success": reached[0] and ok,
                          "time_limit_reached": stopped, "reached": reached,
                          "kind": [b.attrs["kind"] for b in branches],
                          "points": [len(b) for b in branches], "stop": [b.attrs["stop"] for b in branches],
                          "events": [b.attrs["events"] for b in branches], "files": files,
                          "wall_time": time.perf_counter() - started}, default=float))
    else:
        for b in branches:
            plane = f"({b.attrs['param']}, {b.attrs['free']})" if "free" in b.attrs else b.attrs["param"]
            print(f"{system.title}: {b.attrs['kind'].replace('_', ' ')} branch in {plane}, {len(b)} points: "
                  f"{b.attrs['stop']}")
            for event in b.attrs["events"]:
                print(f"  {event['kind']}: {event['detail']}")
        if files:
            print(f"  wrote {', '.join(files.values())}")
    return 0 if ok else 1


def _sweep(args) -> int:
    from pathlib import Path

    from ._atomic import write_atomically
    from .sweep import SweepWriteError, plot_map, sweep, sweep_summary

    started = time.perf_counter()
    out = Path(args.out)
    _check_out(str(out))
    if args.color is not None:
        from .errors import InputError
        from .sweep import _system, parse_param, problem_spec, result_columns

        names = [parse_param(text, lhs=args.lhs is not None).name for text in args.param]
        columns = [c for c in result_columns(_system(problem_spec(args.file)), names, args.what)
                   if c not in ("point", "stability", "status", "message", "start")]
        if args.color not in columns:
            raise InputError(f"--color {args.color!r} is not a column of a {args.what} sweep; expected one of: "
                             f"{', '.join(columns)}")
    try:
        frame = sweep(args.file, args.param, args.what, lhs=args.lhs, seed=args.seed, out=out, resume=args.resume,
                      workers=args.workers, scheduler=args.scheduler, chunk_size=args.chunk_size,
                      progress=not args.quiet, accuracy=args.accuracy, fallback=None if args.no_fallback else "auto",
                      time_limit=args.time_limit)
    except SweepWriteError as err:  # a full disk: what is on disk stays, and --resume goes on from it
        print(f"casbvp: {err}", file=sys.stderr)
        return 1
    stopped = frame.attrs["time_limit_reached"]
    if stopped:
        print(f"casbvp: stopped by the time limit of {args.time_limit:g} s: {len(frame)} points evaluated, "
              f"{frame.attrs['points_left']} not; `--resume` evaluates the rest", file=sys.stderr)
        if not len(frame):
            return 1  # nothing to summarize or map
    stem = out.with_suffix("") if out.suffix == ".parquet" else out
    summary = sweep_summary(frame)
    files = {"results": str(out), "summary": f"{stem}-summary.md", "summary_csv": f"{stem}-summary.csv",
             "map": f"{stem}-map.png"}
    title = f"{Path(args.file).stem}: {args.what} over {', '.join(frame.attrs['params'])}"
    try:
        write_atomically({files["summary_csv"]: lambda path: summary.to_csv(path, index=False),
                          files["summary"]: lambda path: Path(path).write_text(_markdown(summary) + "\n"),
                          files["map"]: lambda path: plot_map(frame, path, value=args.color, title=title)})
    except OSError as err:
        print(f"casbvp: cannot write the summary and map beside {str(out)!r} ({err.strerror or err}); the results "
              f"of all {len(frame)} points in it are complete: make room and run the same command with --resume "
              "to write them", file=sys.stderr)
        return 1
    failed = int((frame["stability"] == "failed").sum())
    solves = {key: frame.attrs[key] for key in ("accuracy", "starts", "solves") if frame.attrs.get(key) is not None}
    if args.json:
        print(json.dumps({"points": int(len(frame)), "classes": {r["class"]: r["points"] for r in summary.to_dict("records")},
                          "failed": failed, "points_left": frame.attrs["points_left"],
                          "time_limit_reached": stopped, "files": files, "wall_time": time.perf_counter() - started,
                          "points_per_second": frame.attrs["points_per_second"], **solves}))
    else:
        print(f"{len(frame)} points ({args.what}), {frame.attrs['points_per_second']:.3g} points/s")
        if "starts" in solves:
            print(f"accuracy {solves['accuracy']:g}; {_starts(solves['starts'])}; {solves['solves']} solves in all")
        print(summary.to_string(index=False))
        print(f"wrote {', '.join(files.values())}")
    return 0 if failed == 0 and not stopped else 1


def _starts(starts: dict) -> str:
    said = {"previous_step": "solved at the step the previous point ended on",
            "refined_step": "at the step that first try's error estimate asked for",
            "previous_solution": "from the previous solution, the step refined from the default",
            "cold": "from the problem's own guess"}
    return ", ".join(f"{starts[key]} {text}" for key, text in said.items() if starts.get(key))


def _reproduce(args) -> int:
    from .errors import InputError
    from .thesis import reproduce, select

    started = time.perf_counter()
    _check_out(args.out)
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be a positive integer, got {args.workers}")
    if args.budget is not None and not args.budget >= 0:
        raise InputError(f"--budget must be a non-negative number of seconds, got {args.budget:g}")
    select(args.only)  # a bad selection is said before any work
    if args.accuracy is not None:
        from .solvers import check_accuracy

        check_accuracy(args.accuracy)
    frame = reproduce(args.out, only=args.only, workers=args.workers, budget=args.budget, progress=not args.quiet,
                      resume=args.resume, stored_guesses=args.stored_guesses, accuracy=args.accuracy,
                      time_limit=args.time_limit)
    solved = int(frame["solved"].sum())
    # Cases the time limit stopped or never started (rows a resumed run kept have no such column).
    stopped = frame["time_limit_reached"].eq(True) if "time_limit_reached" in frame else frame["solved"] & False
    if args.json:
        print(json.dumps({"cases": int(len(frame)), "solved": solved,
                          "unsolved": [r for r in frame.loc[~frame["solved"], "case"]],
                          "stopped_by_time_limit": [r for r in frame.loc[stopped, "case"]],
                          "files": {"summary": f"{args.out}/summary.md", "summary_csv": f"{args.out}/summary.csv"},
                          "wall_time": time.perf_counter() - started}))
    else:
        print(f"{solved} of {len(frame)} cases solved and verified in {time.perf_counter() - started:.0f} s")
        for record in frame.loc[~frame["solved"] & ~stopped].to_dict("records"):
            print(f"  not solved: {record['case']}: {record.get('status')}")
        if stopped.any():
            print(f"  stopped by the time limit of {args.time_limit:g} s: {int(stopped.sum())} case(s) not finished or "
                  "not started (`--resume` solves them)")
        print(f"wrote {args.out}/summary.md, {args.out}/summary.csv and one folder per solved case")
    return 0 if solved == len(frame) else 1


def _control(args) -> int:
    from .errors import InputError
    from .io import load_system

    started = time.perf_counter()
    _check_out(args.out)
    for flag, value in (("--umax", args.umax), ("--horizon", args.horizon)):
        if value is not None and not (value >= 0 if flag == "--umax" else value > 0):
            raise InputError(f"{flag} must be {'non-negative' if flag == '--umax' else 'positive'}, got {value:g}")
    if args.max_iter is not None:
        from .solvers import check_max_iter

        check_max_iter(args.max_iter)
    from ._time_limit import deadline_after

    # One limit for everything the command does: the optimal control, the LQR comparison, the
    # bisection and the design.
    args.deadline = deadline_after(args.time_limit, started)
    system = load_system(args.file)
    if system.control is None and system.design is None:
        raise InputError(f"{args.file}: the file has neither [control] nor [design]")
    run_design = args.design or system.control is None
    if run_design and system.design is None:
        raise InputError(f"{args.file}: --design needs a [design] section")
    control_flags = {"--umax": args.umax, "--horizon": args.horizon, "--lqr": args.lqr or None,
                     "--bisect": args.bisect or None, "--intervals": args.intervals, "--substeps": args.substeps,
                     "--control": args.shape, "--objective": args.objective, "--max-iter": args.max_iter}
    given = [flag for flag, value in control_flags.items() if value is not None]
    if system.control is None and given:
        raise InputError(f"{args.file}: {', '.join(given)} need(s) a [control] section")
    report = lambda text: None if (args.quiet or args.json) else print(text, file=sys.stderr)  # noqa: E731
    summary, files, ok = {}, {}, True
    if system.control is not None:
        outcome = _control_problem(args, system, report)
        summary.update(outcome["summary"])
        files.update(outcome["files"])
        ok = outcome["ok"]
    if run_design:
        outcome = _design_study(args, system, report)
        summary["design"] = outcome["summary"]
        files.update(outcome["files"])
        ok = ok and outcome["ok"]
        if system.control is None:
            summary.update({"success": outcome["ok"], "status": "solved" if outcome["ok"] else "not_solved",
                            "message": outcome["summary"]["message"]})
    summary["wall_time"] = time.perf_counter() - started
    if args.out:
        from pathlib import Path

        from .solution import _jsonable

        # One summary of everything this run did (the solution's own summary, extended).
        files.update(_written(lambda: {"summary": _atomic_text(json.dumps(_jsonable(summary), indent=2) + "\n",
                                                               Path(args.out) / "summary.json")}, args.out))
    summary["files"] = files
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"  wall time {summary['wall_time']:.1f} s")
        if files:
            print(f"  wrote {', '.join(dict.fromkeys(files.values()))}")
    return 0 if ok else 1


def _control_problem(args, system, report) -> dict:
    from .control import CONTROL_MAX_ITER, check_grid, lqr_comparison, optimal_control, smallest_bound
    from .errors import InputError
    from .plotting import plot_lqr_comparison

    problem = system.control["problem"]
    options = dict(system.control["options"])
    bisect_low = options.pop("bisect_low", 0.0)
    changes = {}
    if args.umax is not None:
        changes["umax"] = args.umax
    if args.horizon is not None:
        changes["horizon"] = args.horizon
    if args.objective is not None:
        changes["objective"] = args.objective
    if changes:
        problem = problem.replace(**changes)
    for key, value in (("intervals", args.intervals), ("substeps", args.substeps), ("control", args.shape),
                       ("max_iter", args.max_iter)):
        if value is not None:
            options[key] = value
    # Everything that can be refused is refused before the first solve.
    check_grid(options.get("intervals", 200), options.get("substeps", 4), options.get("control", "constant"))
    if args.lqr and problem.objective != "quadratic":
        raise InputError(f"--lqr compares in the quadratic objective; this problem's is {problem.objective!r}")
    if args.bisect:
        high = float(problem.upper.max())
        if not (math.isfinite(high) and float(problem.lower.min()) > -math.inf):
            raise InputError("--bisect needs a finite bound on every input (--umax or the file's umax)")
        if not 0 <= bisect_low < high:
            raise InputError(f"--bisect needs 0 <= bisect_low < umax, got bisect_low = {bisect_low:g}, umax = {high:g}")
    report(f"optimal control over [{problem.a:g}, {problem.b:g}] s, {problem.objective} objective, "
           + ", ".join(f"{name} in [{lo:g}, {hi:g}]" for name, lo, hi in zip(problem.model.inputs, problem.lower, problem.upper)))
    # IPOPT's log goes to stdout, which --json reserves for the summary.
    solution = optimal_control(problem, verbose=bool(args.verbose) and not args.json, **_limits(args), **options)
    summary = solution.summary()
    files = {}
    if args.out:
        files.update(_written(lambda: solution.save(args.out), args.out))
    ok = solution.success
    if not args.json:
        print(solution.title)
        print(f"  {solution.message}")
        print(f"  cost {solution.cost:.10g} (re-simulated; on the grid {solution.cost_grid:.10g}), peak |u| "
              f"{solution.peak:.6g}, horizon {solution.horizon:g} s, {solution.grid.N} intervals x "
              f"{solution.grid.substeps} RK4 steps, {solution.stats['iterations']} IPOPT iterations")
        print("  re-simulated y(b): " + ", ".join(f"{k} {v:.3e}" for k, v in solution.y_end.items()))
    if args.lqr and _out_of_time(args, "--lqr", summary):
        ok = False
    elif args.lqr:
        report("LQR comparison: saturated LQR, then the optimal control warm-started from it")
        comparison = lqr_comparison(problem, **_limits(args), **options)
        optimal = comparison["optimal"]
        summary["lqr"] = {**comparison["lqr"].summary(), "optimal_cost": _json_number(optimal.cost),
                          "optimal_success": optimal.success, "optimal_message": optimal.message,
                          "ratio": _json_number(comparison["ratio"])}
        ok = ok and optimal.success
        if args.out:
            from pathlib import Path

            files.update(_written(lambda: {"lqr": _atomic_figure(lambda p: plot_lqr_comparison(comparison, p),
                                                                 Path(args.out) / "lqr.png")}, args.out))
        if not args.json:
            print(f"  LQR comparison (terminal cost, no terminal condition): saturated LQR cost "
                  f"{comparison['lqr_cost']:.10g}, optimal control {optimal.cost:.10g} ({optimal.status.value})")
    if args.bisect and _out_of_time(args, "--bisect", summary):
        ok = False
    elif args.bisect:
        report(f"bisection for the smallest working bound in [{bisect_low:g}, {high:g}]")
        search = smallest_bound(problem, low=bisect_low, high=high, intervals=options.get("intervals", 200),
                                substeps=options.get("substeps", 4), control=options.get("control", "constant"),
                                max_iter=options.get("max_iter", CONTROL_MAX_ITER), progress=report,
                                **_limits(args))
        ok = ok and not search.get("time_limit_reached")
        summary["bisection"] = {k: _json_number(v) if isinstance(v, float) else v
                                for k, v in search.items() if k != "probes"}
        summary["bisection"]["probes"] = search["probes"].to_dict(orient="records")
        if args.out:
            files.update(_written(lambda: {"bisection": _atomic_csv(search["probes"], Path(args.out) / "bisection.csv")},
                                  args.out))
        if not args.json:
            print(f"  {search['message']}")
            if "doubled" in search:
                print(f"  {search['doubled']['message']}"
                      + (f" (shift {search['shift']:+.4f})" if "shift" in search else ""))
    return {"summary": summary, "files": files, "ok": ok}


def _design_study(args, system, report) -> dict:
    from pathlib import Path

    from .control import passive_design
    from .plotting import plot_decay, plot_design

    summary = {}
    if _out_of_time(args, "--design", summary):
        message = f"not run: the time limit of {args.time_limit:g} s was reached first"
        return {"summary": {"success": False, "message": message, **summary}, "files": {}, "ok": False}
    report("passive design: smoothed spectral abscissa, then the exact one")
    result = passive_design(system.model, progress=report, **_limits(args), **system.design)
    files = {}
    if args.out:
        def figures():
            out = {"design": _atomic_figure(lambda p: plot_design(result, p), Path(args.out) / "design.png")}
            if result.verification is not None:
                out["design_decay"] = _atomic_figure(lambda p: plot_decay(result, p), Path(args.out) / "design-decay.png")
            return out

        files.update(_written(figures, args.out))
    if not args.json:
        print(f"  design: {result.message}")
    return {"summary": result.summary(), "files": files, "ok": result.success}


def _fit(args) -> int:
    from .errors import InputError
    from .fit import estimate_from_text, fit, initial_from_text, weights_from_text
    from .io import load_system

    started = time.perf_counter()
    _check_out(args.out)
    system = load_system(args.file)
    interval = system.bvp.interval if system.bvp is not None else None
    if args.interval is not None:
        lo, sep, hi = args.interval.partition(":")
        try:
            interval = (float(lo), float(hi)) if sep else None
        except ValueError:
            interval = None
        if interval is None:
            raise InputError(f"--interval must be A:B (two numbers), got {args.interval!r}")
    options = {"integrator": args.integrator, "step": args.step, "max_iter": args.max_iter, "method": args.method}
    result = fit(system.model, args.data, estimate_from_text(args.estimate), initial=initial_from_text(args.initial),
                 weights=weights_from_text(args.weight), params=_overrides(args.param, system), inputs=system.inputs,
                 interval=interval, title=f"{system.title}: fit", verbose=args.verbose, time_limit=args.time_limit,
                 **{k: v for k, v in options.items() if v is not None})
    summary = result.summary()
    summary["wall_time"] = time.perf_counter() - started
    if args.out:
        summary["files"] = _written(lambda: result.save(args.out), args.out)
    if args.json:
        print(json.dumps(summary))
        return 0 if result.success else 1
    print(result.title)
    print(f"  {result.message}")
    width = max(len(k) for k in [*result.names, "parameter"])
    print(f"  {'parameter':{width}s} {'estimate':>13s} {'std. error':>11s}   95 % confidence interval")
    for k in result.names:
        lo, hi = result.ci[k]
        interval_text = "n/a" if math.isnan(lo) else f"[{lo:.8g}, {hi:.8g}]"
        print(f"  {k:{width}s} {result.estimates[k]:13.8g} {_fmt(result.std_errors[k]):>11s}   {interval_text}")
    print("  y(a): " + ", ".join(f"{s} {v:.6g}" + ("" if not result.initial_std_errors[s] > 0 else  # held, or none
                                                    f" ± {_fmt(result.initial_std_errors[s])}")
                                 for s, v in result.initial_state.items()))
    print("  residuals: " + ", ".join(f"{s} rms {v['rms']:.3g}" for s, v in summary["residuals"].items()))
    for warning in result.warnings:
        print(f"  warning: {warning}")
    stats = result.stats
    print(f"  iterations {stats['iterations']}, {stats['integrator']} step {stats['step']:.4g} s, "
          f"{stats['segments']} segments, wall time {summary['wall_time']:.2f} s")
    if args.out:
        print(f"  wrote {', '.join(summary['files'].values())}")
    return 0 if result.success else 1


def _limits(args) -> dict:
    """The command's time limit for a piece of its work: named as given, counted from the start."""
    return {"time_limit": args.time_limit, "deadline": args.deadline}


def _out_of_time(args, what: str, summary: dict) -> bool:
    """Whether the command's time limit has passed before ``what`` could start; if so it is said
    (stderr, and ``summary["not_run"]``)."""
    from ._time_limit import expired

    if not expired(args.deadline):
        return False
    summary.setdefault("not_run", []).append(what)
    if not args.json:
        print(f"  {what}: not run: the time limit of {args.time_limit:g} s was reached first")
    return True


def _written(write, out) -> dict:
    from .errors import InputError

    try:
        return write()
    except OSError as err:
        raise InputError(f"--out {out!r}: cannot write the results ({err.strerror or err})") from None


def _atomic_file(write, path) -> str:
    """``write(partial)`` into a temporary file beside ``path``, renamed into place (an interrupted or
    failed run leaves the old file or the new one, and no temporary); the path written."""
    from pathlib import Path

    from ._atomic import write_atomically

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically({path: write})
    return str(path)


def _atomic_figure(plot, path) -> str:
    return _atomic_file(plot, path)


def _atomic_text(text, path) -> str:
    return _atomic_file(lambda partial: partial.write_text(text), path)


def _atomic_csv(frame, path) -> str:
    return _atomic_file(lambda partial: frame.to_csv(partial, index=False), path)


def _json_number(value):
    import math

    return value if isinstance(value, float) and math.isfinite(value) else None


def _markdown(frame) -> str:
    from .comparison import markdown_table

    rows = [[f"{v:.4g}" if isinstance(v, float) else v for v in row] for row in frame.itertuples(index=False)]
    return "\n".join(markdown_table(list(frame.columns), rows))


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
        if solution.method == "simulate":  # an IVP has no iterations and no conditions to condition
            print(f"  {_discretization(solution.stats)}, wall time {summary['wall_time']:.2f} s")
        else:
            print(f"  segments {summary['segments']}, iterations {summary['iterations']}, "
                  f"conditioning {_fmt(solution.conditioning)}, "
                  f"wall time {summary['wall_time']:.2f} s")
        width = max(len(s) for s in solution.states)
        if not solution.success and solution.method != "simulate":
            print("  last iterate (NOT a solution):")
        ends = ("y(a)", "y(b)")
        if solution.method == "simulate":  # the start and the end of the trajectory, at their times
            ends = tuple(f"y({t:g} s)" for t in (solution.t_nodes[0], solution.t_nodes[-1]))
        columns = [solution.y_a, solution.y_b]
        interior = getattr(solution.bvp, "times", ())[1:-1]
        if interior:  # a multipoint problem: the states at every time a condition is given
            ends = (ends[0], *(f"y({t:g} s)" for t in interior), ends[1])
            columns = list(solution.at_condition_times().T)
        print(f"  {'state':{width}s} " + " ".join(f"{end:>14s}" for end in ends))
        for i, name in enumerate(solution.states):
            print(f"  {name:{width}s} " + " ".join(f"{column[i]:14.6g}" for column in columns))
        if args.out:
            print(f"  wrote {', '.join(summary['files'].values())}")
    return 0 if solution.success else 1


def _discretization(stats: dict) -> str:
    """'segments 70, rk4 step 0.0595 s' or 'segments 20, cvodes rtol 1e-10 atol 1e-10'."""
    text = f"segments {stats['segments']}, {stats['integrator']}"
    if stats.get("step") is not None:
        text += f" step {stats['step']:.4g} s"
    if stats.get("rtol") is not None:
        text += f" rtol {stats['rtol']:g} atol {stats['atol']:g}"
    return text


def _fmt(value: float) -> str:
    return "n/a" if value != value else f"{value:.3g}"  # NaN: not estimated (an IVP)


if __name__ == "__main__":
    raise SystemExit(main())
