"""casbvp's continuation against AUTO-07p, side by side in one run on this machine.

Two tasks, each asked of both codes at a period error of 1e-10 (relative):

1. van der Pol, the orbit branch from mu = 0.1 to 10, with the period at mu = 1, 2, 5 and 10
   (casbvp: ``periodic(van_der_pol(mu=0.1), guess=(2 cos t, 2π), accuracy=1e-10)`` -- AUTO's
   guess -- then ``continuation(orbit, "mu",
   to=10, accuracy=1e-10, at=[1, 2, 5])``; AUTO: a periodic-orbit run from the orbit guess
   2 cos 2πτ at mu = 0.1 with the user values UZR mu = 1, 2, 5 and UZSTOP mu = 10);
2. the Brusselator (A = 1): the rest state continued in B to 3 with its Hopf point, then the
   orbit branch born there to B = 3 (casbvp: ``continuation`` of the model, ``hopf_orbit``,
   ``continuation(orbit, "B", to=3, grow=True, accuracy=1e-10)``; AUTO: an equilibrium run and
   its restart at the Hopf point onto the orbits, ISW = 1).

Every period is compared with an independent DOP853 value (rtol = atol = 1e-13: van der Pol's
from tests/reference.py, the Brusselator's from the crossings below), and the Hopf point with
B = 1 + A² = 2 exactly.

Timing: each task runs twice in this process and the second run is the one compared (warm: casbvp
has built its CasADi functions once; AUTO through bifpy traces the model with sympy, writes
Fortran, compiles and links it with gfortran and runs the executable on every call, so its two
runs cost the same). AUTO's executable alone is timed too, run again in the output directory that
bifpy kept.

AUTO is an optional peer: ``pip install -e '.[auto]'`` (bifpy compiles AUTO's Fortran on install:
gfortran must be on the machine first). Without bifpy the AUTO columns are skipped, and the script
says so.

    .venv/bin/python benchmarks/bench_auto.py [--jit] [--out benchmarks/results/auto.json]
"""

from __future__ import annotations

import os
import tempfile

# A fresh compiled-code cache, so that the --jit rows' first runs include their C compilation
# (removed at the end unless the caller named one).
OWN_CACHE = None if "CASBVP_CACHE" in os.environ else tempfile.mkdtemp(prefix="casbvp-bench-auto-")
if OWN_CACHE is not None:
    os.environ["CASBVP_CACHE"] = OWN_CACHE

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.optimize import brentq  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import casbvp  # noqa: E402
from reference import van_der_pol_cycle  # noqa: E402

ACCURACY = 1e-10
MU_START, MU_END, MU_LABELS = 0.1, 10.0, (1.0, 2.0, 5.0)
B_END = 3.0
# AUTO's constants. NTST = 100 intervals of NCOL = 4 collocation points with its adaptive mesh
# (IAD = 3); Newton to 1e-10 in the state and parameters (EPSL, EPSU); special points and user
# values located to 1e-12 (EPSS; at 1e-6 the UZ point "mu = 1" landed at 1.0000002, its period 1e-7
# off); the exact Jacobian that bifpy derives with sympy.
AUTO_CONSTANTS = dict(ntst=100, ncol=4, iad=3, epsl=1e-10, epsu=1e-10, epss=1e-12, ds=0.01, dsmin=1e-5, dsmax=0.5,
                      itnw=7, nwtn=3, nmx=2000, npr=10000, iid=2, jac=1)


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def import_auto():
    """bifpy's AUTO module, or the reason it cannot be used here."""
    try:
        from bifpy import auto
    except ImportError as error:
        return None, f"bifpy is not importable ({error}); pip install -e '.[auto]' (needs gfortran) to compare"
    if shutil.which("gfortran") is None:
        return None, "gfortran is not on PATH (bifpy's transpile=True compiles the model with it)"
    return auto, None


def twice(task, discard=None):
    """(first run's seconds, second run's seconds, second run's result); ``discard`` is given the
    first run's result."""
    started = time.perf_counter()
    result = task()
    first = time.perf_counter() - started
    if discard is not None:
        discard(result)
    started = time.perf_counter()
    result = task()
    return first, time.perf_counter() - started, result


def remove_output(*results):
    for result in results:
        shutil.rmtree(result.output_directory, ignore_errors=True)


def executable_seconds(*results, repeats=3) -> float:
    """AUTO's compiled executable alone, run again in each kept output directory (median of repeats),
    summed over the runs of a task; the directories are removed afterwards."""
    total = 0.0
    for result in results:
        directory = Path(result.output_directory)
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            subprocess.run([str(directory / "model_exe")], cwd=directory, capture_output=True, check=True)
            times.append(time.perf_counter() - started)
        total += statistics.median(times)
    remove_output(*results)
    return total


def relative(value, reference) -> float:
    return abs(value - reference) / abs(reference)


def error_cell(name: str, value: float, error: float, scale: float) -> str:
    """The error, and for AUTO what rounding its output to 11 significant digits (fort.7, fort.8) allows:
    an error below that half unit is not resolved by what AUTO writes."""
    if not name.startswith("AUTO") or not math.isfinite(value) or value == 0:
        return f"{error:.1e}"
    rounding = 0.5 * 10.0 ** (math.floor(math.log10(abs(value))) - 10) / scale
    return f"{error:.1e} (its output rounds to ±{rounding:.0e})"


# -- references ------------------------------------------------------------------------------------
def brusselator_period(A: float, B: float) -> float:
    """The Brusselator's cycle period from a long DOP853 simulation at rtol = atol = 1e-13: the spacing
    of successive upward crossings of x = A (the rest state's x, inside the cycle), located on the
    dense output by brentq, once two spacings agree to 1e-12."""

    def f(t, z):
        return [A - (B + 1) * z[0] + z[0] ** 2 * z[1], B * z[0] - z[0] ** 2 * z[1]]

    # From next to the unstable rest state the cycle is reached in a few periods; its non-trivial
    # multiplier (2.5e-4 at B = 3) damps what is left by that factor every further period.
    settle = solve_ivp(f, (0.0, 300.0), [A + 0.1, B / A], method="DOP853", rtol=1e-13, atol=1e-13)
    run = solve_ivp(f, (0.0, 40.0), settle.y[:, -1], method="DOP853", rtol=1e-13, atol=1e-13, dense_output=True)
    x = run.y[0] - A
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    times = [brentq(lambda s: run.sol(s)[0] - A, run.t[j], run.t[j + 1], xtol=1e-15, rtol=1e-15) for j in up]
    spacing = np.diff(times)
    if len(spacing) < 2 or abs(spacing[-1] - spacing[-2]) > 1e-12 * spacing[-1]:
        raise RuntimeError(f"the Brusselator simulation at B = {B} did not settle: spacings {spacing}")
    return float(spacing[-1])


def landed(point, values):
    """The value of ``values`` at which AUTO labelled ``point`` (its output has 11 digits), else None."""
    if not (point.is_labeled and point.periodic_orbit is not None):
        return None
    return next((v for v in values if abs(point.parameters[0] - v) <= 1e-9 * (1 + abs(v))), None)


# -- task 1: van der Pol ---------------------------------------------------------------------------
def _mu_zero_cycle(t):
    """x = 2 cos t, the mu -> 0 cycle: the guess AUTO starts from, given to casbvp too."""
    t = np.asarray(t, dtype=float)
    return np.vstack([2.0 * np.cos(t), -2.0 * np.sin(t)])


def casbvp_van_der_pol(jit: bool = False, simulated: bool = False):
    """The task; ``simulated``: the first orbit from periodic()'s default guess (a simulation from
    0.1 in every state until the motion repeats) instead of AUTO's."""
    started = time.perf_counter()
    guess = None if simulated else (_mu_zero_cycle, 2 * math.pi)
    orbit = casbvp.periodic(casbvp.van_der_pol(mu=MU_START), guess=guess, accuracy=ACCURACY, jit=jit)
    orbit_seconds = time.perf_counter() - started
    branch = casbvp.continuation(orbit, "mu", to=MU_END, accuracy=ACCURACY, at=list(MU_LABELS), jit=jit)
    periods = {}
    for mu in MU_LABELS:
        rows = branch[branch["label"] == mu]
        periods[mu] = float(rows["period"].iloc[-1]) if len(rows) else math.nan
    last = branch.iloc[-1]
    periods[MU_END] = float(last["period"]) if last["mu"] == MU_END else math.nan
    at = {mu: branch[branch["mu"] == mu].iloc[-1] for mu in periods if (branch["mu"] == mu).any()}
    return {"orbit_seconds": orbit_seconds, "orbit_status": orbit.status.value, "orbit_period": orbit.period,
            "stop": branch.attrs["stop"], "points": len(branch), "steps": branch.attrs.get("steps"),
            "periods": periods,
            "estimates": {mu: float(row["error_estimate"]) for mu, row in at.items()},
            "multiplier": {mu: float(row["max_multiplier"]) for mu, row in at.items()},
            "liouville": {mu: float(row["liouville_difference"]) for mu, row in at.items()},
            "max_estimate": float(branch["error_estimate"].max()),
            "steps_per_segment": int(branch["steps_per_segment"].max()), "integrator": str(last["integrator"])}


def auto_van_der_pol(auto, keep: bool):
    def vdp(u, p):
        return [u[1], p[0] * (1 - u[0] ** 2) * u[1] - u[0]]

    def start(u, p, t):
        # The mu -> 0 cycle, x = 2 cos t: AUTO starts its branch from this guess as given.
        u[0] = 2.0 * math.cos(2 * math.pi * t)
        u[1] = -2.0 * math.sin(2 * math.pi * t)
        p[0] = MU_START
        p[10] = 2 * math.pi

    settings = dict(AUTO_CONSTANTS, ips=auto.IPS_PERIODIC_ORBIT, ndim=2, npar=11, rl0=0.0, rl1=MU_END)
    result = auto.run(vdp, start, settings, icu=[1, auto.PERIOD_INDEX], uzr={1: list(MU_LABELS)},
                      uzstop={1: MU_END}, jac=auto.AUTO_JACOBIAN, transpile=True, keep_output=keep)
    points = [p for branch in result.branches for p in branch.points]
    periods, multipliers = {}, {}
    for p in points:
        mu = landed(p, (*MU_LABELS, MU_END))
        if mu is not None:
            periods[mu] = p.periodic_orbit.period
            if p.floquet_multipliers:
                multipliers[mu] = min(abs(m) for m in p.floquet_multipliers)
    first = points[0]
    return {"result": result, "points": len(points), "periods": periods, "multiplier": multipliers,
            "first_period": first.periodic_orbit.period if first.periodic_orbit else math.nan,
            "last_type": points[-1].point_type.name}


# -- task 2: the Brusselator -----------------------------------------------------------------------
def casbvp_brusselator(jit: bool = False):
    system = casbvp.load_system("brusselator")
    started = time.perf_counter()
    rest = casbvp.continuation(system.model, "B", to=B_END, params=system.params, guess=system.equilibrium_guess)
    hopf = [e for e in rest.attrs["events"] if e["kind"] == "hopf"][0]
    rest_seconds = time.perf_counter() - started
    small = casbvp.hopf_orbit(system.model, hopf, "B", params=system.params, jit=jit)
    orbits = casbvp.continuation(small, "B", to=B_END, grow=True, accuracy=ACCURACY, jit=jit)
    last = orbits.iloc[-1]
    return {"rest_seconds": rest_seconds, "rest_points": len(rest), "hopf": float(hopf["B"]),
            "criticality": hopf["criticality"], "lyapunov": float(hopf["lyapunov_coefficient"]),
            "stop": orbits.attrs["stop"], "points": len(orbits), "steps": orbits.attrs.get("steps"),
            "period": float(last["period"]) if last["B"] == B_END else math.nan,
            "estimate": float(last["error_estimate"]), "multiplier": float(last["max_multiplier"]),
            "integrator": str(last["integrator"]), "steps_per_segment": int(last["steps_per_segment"])}


def auto_brusselator(auto, keep: bool):
    from bifpy.results import PointType

    def bru(u, p):
        x, y = u[0], u[1]
        return [p[0] - (p[1] + 1) * x + x ** 2 * y, p[1] * x - x ** 2 * y]

    def start(u, p, t):
        p[0], p[1] = 1.0, 1.5
        u[0], u[1] = 1.0, 1.5

    rest_settings = dict(AUTO_CONSTANTS, ips=auto.IPS_EQUILIBRIUM, ndim=2, npar=11, rl0=0.0, rl1=B_END)
    rest = auto.run(bru, start, rest_settings, icu=[2], uzstop={2: B_END}, jac=auto.AUTO_JACOBIAN, transpile=True,
                    keep_output=keep)
    hopfs = [p for b in rest.branches for p in b.points if p.point_type == PointType.HOPF_BIFURCATION]
    orbit_settings = dict(rest_settings, ips=auto.IPS_PERIODIC_ORBIT)
    orbits = auto.restart(bru, orbit_settings, hopfs[0], icu=[2, auto.PERIOD_INDEX],
                          isw=auto.ISW_HOPF_TO_PERIODIC_ORBIT, source_ips=auto.IPS_EQUILIBRIUM, stpnt=start,
                          uzstop={2: B_END}, jac=auto.AUTO_JACOBIAN, transpile=True, keep_output=keep)
    points = [p for b in orbits.branches for p in b.points]
    end = [p for p in points if landed(p, (B_END,)) is not None]
    return {"results": (rest, orbits), "rest_points": sum(len(b.points) for b in rest.branches),
            "hopfs": len(hopfs), "hopf": hopfs[0].parameters[0], "points": len(points),
            "period": end[-1].periodic_orbit.period if end else math.nan,
            "multiplier": min(abs(m) for m in end[-1].floquet_multipliers) if end and end[-1].floquet_multipliers
            else math.nan}


# -- report ----------------------------------------------------------------------------------------
def seconds(value: float) -> str:
    return f"{value:.2f} s" if value >= 0.1 else f"{value * 1e3:.0f} ms"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "auto.json"))
    parser.add_argument("--jit", action="store_true",
                        help="also time casbvp with jit=True (its first runs compile C: about a minute more)")
    args = parser.parse_args()
    auto, why_not = import_auto()
    import casadi
    import scipy

    gfortran = subprocess.run(["gfortran", "--version"], capture_output=True, text=True).stdout.split("\n")[0] \
        if shutil.which("gfortran") else "not installed"
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    bifpy_version = "not installed"
    if auto is not None:
        from importlib.metadata import version

        bifpy_version = version("bifpy")
    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {cpu}, {os.cpu_count()} cores; uptime: {uptime}")
    print(f"casbvp {casbvp.__version__}, CasADi {casadi.__version__}, SciPy {scipy.__version__}, NumPy "
          f"{np.__version__}, Python {platform.python_version()}; bifpy {bifpy_version}, {gfortran}")
    if auto is None:
        print(f"AUTO-07p skipped: {why_not}")
    record = {"load_start": load(), "uptime": uptime, "cpu": cpu, "bifpy": bifpy_version, "gfortran": gfortran}
    begun = time.perf_counter()

    references = {mu: van_der_pol_cycle(mu)["period"] for mu in (*MU_LABELS, MU_END)}
    b_reference = brusselator_period(1.0, B_END)
    print(f"references (DOP853, 1e-13): van der Pol "
          f"{', '.join(f'T({mu:g}) = {t:.13f}' for mu, t in references.items())}; "
          f"Brusselator T(B = {B_END:g}) = {b_reference:.13f}", flush=True)

    # Each entry: (task, code, first run, second run, what part of it, points, the run's numbers).
    runs = {"vdp": [], "bru": []}
    for jit in (False, True) if args.jit else (False,):
        name = "casbvp (jit)" if jit else "casbvp"
        first, warm, out = twice(lambda: casbvp_van_der_pol(jit))
        # The first orbit from periodic()'s own default guess, simulated (warm: its second call).
        casbvp.periodic(casbvp.van_der_pol(mu=MU_START), accuracy=ACCURACY, jit=jit)
        started = time.perf_counter()
        simulated = casbvp.periodic(casbvp.van_der_pol(mu=MU_START), accuracy=ACCURACY, jit=jit)
        out["simulated_orbit_seconds"] = time.perf_counter() - started
        out["simulated_orbit_period"] = simulated.period
        runs["vdp"].append((name, first, warm, f"first orbit {seconds(out['orbit_seconds'])} (simulated guess: "
                            f"{seconds(out['simulated_orbit_seconds'])})",
                            f"{out['points']} ({out['steps']} steps tried)", out))
        print(f"{name} van der Pol: first run {first:.2f} s, second {warm:.2f} s ({out['stop']})", flush=True)
        first, warm, out = twice(lambda: casbvp_brusselator(jit))
        runs["bru"].append((name, first, warm, f"rest state {seconds(out['rest_seconds'])}",
                            f"{out['rest_points']} + {out['points']} ({out['steps']} steps tried)", out))
        print(f"{name} Brusselator: first run {first:.2f} s, second {warm:.2f} s ({out['stop']})", flush=True)
    if auto is not None:
        first, warm, out = twice(lambda: auto_van_der_pol(auto, keep=True),
                                 discard=lambda out: remove_output(out["result"]))
        out["executable"] = executable_seconds(out.pop("result"))
        runs["vdp"].append(("AUTO (NTST = 100)", first, warm, f"executable {seconds(out['executable'])}",
                            str(out["points"]), out))
        print(f"AUTO van der Pol: first run {first:.2f} s, second {warm:.2f} s, executable "
              f"{out['executable']:.2f} s", flush=True)
        first, warm, out = twice(lambda: auto_brusselator(auto, keep=True),
                                 discard=lambda out: remove_output(*out["results"]))
        out["executable"] = executable_seconds(*out.pop("results"))
        runs["bru"].append(("AUTO (NTST = 100)", first, warm, f"executables {seconds(out['executable'])}",
                            f"{out['rest_points']} + {out['points']}", out))
        print(f"AUTO Brusselator: first run {first:.2f} s, second {warm:.2f} s, executables "
              f"{out['executable']:.2f} s", flush=True)
    record["load_end"] = load()
    record["seconds"] = time.perf_counter() - begun

    titles = {"vdp": f"van der Pol, mu {MU_START:g} → {MU_END:g}",
              "bru": f"Brusselator, Hopf + orbits to B = {B_END:g}"}
    print()
    print("| task | code | first run | second run (compared) | of which | points | ÷ AUTO's second run |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for task, entries in runs.items():
        auto_warm = entries[-1][2] if auto is not None else None
        for k, (name, first, warm, part, points, _) in enumerate(entries):
            ratio = f"{warm / auto_warm:.1f}×" if auto_warm else "–"
            print(f"| {titles[task] if k == 0 else ''} | {name} | {seconds(first)} | {seconds(warm)} | {part} | "
                  f"{points} | {ratio} |")

    print()
    # Per branch point: casbvp's branch without its first orbit (the simulated guess and its solve),
    # AUTO's executable alone (its points include the first, the guess as given).
    for name, _, warm, _, _, out in runs["vdp"]:
        if "orbit_seconds" in out:
            branch = warm - out["orbit_seconds"]
            print(f"{name}, van der Pol branch alone: {seconds(branch)}, {branch / (out['points'] - 1) * 1e3:.0f} ms a point")
        elif "executable" in out:
            print(f"{name}, van der Pol executable: {out['executable'] / out['points'] * 1e3:.1f} ms a point")

    print()
    print("| value | DOP853 / exact | code | value | error | estimate |")
    print("| --- | --- | --- | --- | --- | --- |")
    for mu, ref in references.items():
        for k, (name, *_, out) in enumerate(runs["vdp"]):
            value = out["periods"].get(mu, math.nan)
            estimate = out.get("estimates", {}).get(mu)
            print(f"| {f'T, van der Pol mu = {mu:g}' if k == 0 else ''} | {f'{ref:.12f}' if k == 0 else ''} | {name} | "
                  f"{value:.13g} | {error_cell(name, value, relative(value, ref), ref)} | "
                  f"{'–' if estimate is None else f'{estimate:.1e}'} |")
    for k, (name, *_, out) in enumerate(runs["bru"]):
        print(f"| {'Hopf point B' if k == 0 else ''} | {'2 (1 + A²)' if k == 0 else ''} | {name} | {out['hopf']!r} | "
              f"{error_cell(name, out['hopf'], abs(out['hopf'] - 2), 1.0)} | – |")
    for k, (name, *_, out) in enumerate(runs["bru"]):
        estimate = out.get("estimate")
        print(f"| {f'T, Brusselator B = {B_END:g}' if k == 0 else ''} | {f'{b_reference:.12f}' if k == 0 else ''} | "
              f"{name} | {out['period']:.13g} | "
              f"{error_cell(name, out['period'], relative(out['period'], b_reference), b_reference)} | "
              f"{'–' if estimate is None else f'{estimate:.1e}'} |")

    print()
    print("Non-trivial Floquet multiplier (casbvp's Liouville check: log|Πλ| − ∫tr ∂f/∂y dt):")
    for name, *_, out in runs["vdp"]:
        liouville = out.get("liouville", {})
        print(f"  {name}, van der Pol: " + ", ".join(
            f"mu = {mu:g} {out['multiplier'].get(mu, math.nan):.6e}"
            + (f" (Liouville {liouville[mu]:.1e})" if mu in liouville else "") for mu in (5.0, MU_END)))
    for name, *_, out in runs["bru"]:
        print(f"  {name}, Brusselator B = {B_END:g}: {out['multiplier']:.6e}")
    for name, *_, out in runs["vdp"]:
        if "orbit_status" in out:
            print(f"{name}: van der Pol first orbit {out['orbit_status']} at T = {out['orbit_period']:.12f}, branch "
                  f"{out['integrator']} up to {out['steps_per_segment']} steps per segment, largest estimate "
                  f"{out['max_estimate']:.1e}")
        else:
            print(f"{name}: van der Pol first point (the guess as given) T = {out['first_period']:.10f}, last point "
                  f"{out['last_type']}")
    for name, *_, out in runs["bru"]:
        if "criticality" in out:
            print(f"{name}: Brusselator Hopf l1 = {out['lyapunov']:.6f} ({out['criticality']}), orbits "
                  f"{out['integrator']} {out['steps_per_segment']} steps per segment at B = {B_END:g}")
        else:
            print(f"{name}: Brusselator {out['hopfs']} Hopf point(s) on the rest branch")
    print(f"load average {record['load_start']} at the start, {record['load_end']} at the end; "
          f"{record['seconds']:.0f} s in all")

    record["references"] = {"van_der_pol": references, "brusselator": b_reference}
    record["runs"] = {task: [{"code": name, "first": first, "warm": warm, **out}
                             for name, first, warm, _, _, out in entries] for task, entries in runs.items()}
    if auto is None:
        record["auto"] = f"skipped: {why_not}"
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2, default=str) + "\n")
    print(f"wrote {path}")
    if OWN_CACHE is not None:
        shutil.rmtree(OWN_CACHE, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
