"""The thesis's BVP cases: its tables transcribed, one problem file per case, and
``casbvp reproduce thesis`` which solves every case (with ``solve``'s fallback -- the one machinery
for hard cases) and writes trajectories, figures and a summary table.

Cases (the thesis's own numbering):

* undamped 2-DOF, Table 4 data sets i-viii x Table 2 cases a f(d), b f(v), c f(dv), with the
  Table 3 conditions of the same data set: ``table4-set<i>-<fd|fv|fdv>`` (24 cases);
* damped 2-DOF, Table 10 data sets 1-2 x Table 8 combinations 1-4 x cases a-d, Table 9
  conditions: ``table10-set<s>-comb<c>-<case>`` (32 cases);
* damped 3-DOF, Table 12 x combinations 1-4 x cases a-d, Table 11 conditions:
  ``table12-comb<c>-<case>`` (16 cases);
* the validation on van der Pol's equation, Table 1 conditions, mu = 0, 0.25, 0.5, 1, 2, 3
  (figures 4.2-4.7): ``table1-mu<100 mu>`` (6 cases);
* the initial value problems of Tables 5-6 (case a, data sets i-viii; figures 4.11):
  ``table6-set<i>-ivp`` (8 cases);
* stability, Table 13 (figures 4.20a-f): ``table13-<a-f>`` (6 cases);
* instability, Table 16, combinations 1-4 x data sets 3-4 (figures 4.21-4.24):
  ``table16-set<s>-comb<c>`` (8 cases).

Each case carries what the thesis says of its response over the horizon (decays, steady, grows,
or a limit cycle), which the reproduction checks.

Horizons: 100 s for the 2-DOF cases, 50 s for the 3-DOF ones.  Table 2's case d ("nonlinear
displacement term and both displacement and velocity") keeps alpha, beta and gamma; case c keeps
alpha and beta; a keeps alpha; b keeps beta.
"""

from __future__ import annotations

import fnmatch
import functools
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from ._atomic import write_text_atomically
from ._time_limit import deadline_of, describe, expired, local, wall

from .errors import CasbvpError, InputError
from .solution import DISCRETELY_SOLVED

ROMAN = ["i", "ii", "iii", "iv", "v", "vi", "vii", "viii"]

# Table 3 (conditions of the undamped cases, per data set): y1(a), y3(a) in m; y2(b), y4(b) in m/s.
TABLE3 = {
    "x1_a": [0.01] * 8,
    "x2_a": [0.02] * 8,
    "v1_b": [-0.6113, -0.0477, -0.1875, 0.372, 0.246, 0.165, 0.277, -0.5745],
    "v2_b": [-0.8557, -0.1780, -0.1999, 0.882, 0.411, 0.290, 0.759, -0.605],
}
# Table 4 (undamped 2-DOF), per data set i-viii.
TABLE4 = {
    "m": [10, 10, 10, 10, 100, 100, 100, 10],
    "k": [100, 10, 10, 100, 100, 100, 1000, 1000],
    "alpha": [0.3, 0.3, 0.1, 0.1, 0.1, 0.3, 0.1, 0.1],
    "beta": [0.3, 0.3, 0.1, 0.1, 0.1, 0.3, 0.1, 0.1],
}
# Table 9 (damped 2-DOF conditions) and Table 11 (3-DOF).
TABLE9 = {"x1_a": 0.01, "v1_b": 0.70, "x2_a": 0.02, "v2_b": 0.80}
TABLE11 = {"x1_a": 0.01, "v1_b": 0.70, "x2_a": 0.02, "v2_b": 0.80, "x3_a": 0.80, "v3_b": 0.90}
# Table 10 (damped 2-DOF), data sets 1 and 2.
TABLE10 = {
    1: dict(m=[100.0, 100.0], k=[100.0, 100.0], k3=[0.30, 0.30], c=[0.03, 30.0], c3=[0.003, 0.003],
            alpha=[0.20, 0.25], beta=[0.10, 0.20], gamma=[0.001, 0.002]),
    2: dict(m=[100.0, 1000.0], k=[1000.0, 1000.0], k3=[-0.30, -0.30], c=[0.03, 30.0], c3=[-0.003, -0.003],
            alpha=[0.15, 0.20], beta=[0.15, 0.25], gamma=[0.015, 0.025]),
}
# Table 12 (damped 3-DOF).
TABLE12 = dict(m=[100.0, 100.0, 100.0], k=[100.0, 100.0, 100.0], k3=[0.30, 0.30, 0.30], c=[0.03, 10.0, 30.0],
               c3=[0.003, 0.003, 0.003], alpha=[0.20, 0.25, 0.23], beta=[0.10, 0.20, 0.15],
               gamma=[0.001, 0.002, 0.025])
# Table 1 (van der Pol validation): y1(a) in m, y2(b) in m/s; the mu of figures 4.2-4.7.
TABLE1 = {"x_a": 0.01, "v_b": 0.70}
TABLE1_MU = [0.0, 0.25, 0.5, 1.0, 2.0, 3.0]
# Table 5 (the IVP's initial state) for the Table 6 data sets (= Table 4's m, k, alpha; case a).
TABLE5 = {"x1": 0.01, "v1": 0.70, "x2": 0.02, "v2": 0.80}
# Table 13 (stability): figure -> (m1, m2, k1, k2, c1).
TABLE13 = {"a": (1, 1, 10, 10, 0.5), "b": (10, 10, 10, 10, 0.5), "c": (1000, 10, 1000, 10, 2.5),
           "d": (100, 100, 100, 100, 2.5), "e": (100, 100, 1000, 1000, 2.5), "f": (10, 10, 100, 1000, 2.5)}
# Table 16 (instability, case d only): combination -> data set -> (k, k3, c, c3), both masses alike;
# a blank cell of set 4 repeats set 3's value.  m = 10 kg, alpha = beta = 0.3, gamma = 0.001/0.002.
TABLE16 = {1: {3: (100.0, 0.0, 0.03, 0.0), 4: (10.0, 0.0, 0.03, 0.0)},
           2: {3: (100.0, 0.0, 0.003, 0.003), 4: (10.0, 0.0, 0.3, 0.003)},
           3: {3: (100.0, 0.30, 0.003, 0.0), 4: (10.0, 0.30, 0.30, 0.0)},
           4: {3: (100.0, 0.3, 0.003, 0.003), 4: (10.0, 0.3, 0.30, 0.003)}}
TABLE16_COMMON = dict(m=[10.0, 10.0], alpha=[0.3, 0.3], beta=[0.3, 0.3], gamma=[0.001, 0.002])
# Table 16 combination 1 gives c2 = 0.30 Ns/m (c1 = .03); its other combinations give c1 = c2.
TABLE16_COMB1_C2 = 0.30
# What the thesis says of each response over its horizon (Tables 14 and 15, sections 4.1-4.3, 4.8-4.9).
UNDAMPED_SAYS = {  # (case suffix, data set 1-8) -> decays/steady/grows
    "fd": {s: "steady" for s in range(1, 9)},                                       # section 4.3.1
    "fv": {1: "grows", 2: "grows", 3: "grows", 4: "grows", 5: "steady", 6: "steady", 7: "steady", 8: "grows"},
    "fdv": {1: "grows", 2: "grows", 3: "grows", 4: "grows", 5: "steady", 6: "steady", 7: "steady", 8: "grows"},
}
TABLE14_SAYS = {  # (data set, combination) -> per case, from Table 14
    (1, 1): dict.fromkeys("abcd", "decays"),
    (2, 1): {"a": "decays", "b": "decays", "c": "decays", "d": "steady"},
    (1, 2): dict.fromkeys("abcd", "decays"),
    (2, 2): dict.fromkeys("abcd", "steady"),
    (1, 3): {"a": "decays", "b": "steady", "c": "decays", "d": "decays"},
    (2, 3): dict.fromkeys("abcd", "steady"),
    (1, 4): dict.fromkeys("abcd", "decays"),
    (2, 4): dict.fromkeys("abcd", "steady"),
}


# Table 8: which nonlinear elements a combination keeps (cubic springs, cubic dampers).
COMBINATIONS = {1: (False, False), 2: (False, True), 3: (True, False), 4: (True, True)}
# Table 2: which self-excited coefficients a case keeps.
CASES = {"a": ("alpha",), "b": ("beta",), "c": ("alpha", "beta"), "d": ("alpha", "beta", "gamma")}
CASE_NAMES = {"a": "f(d)", "b": "f(v)", "c": "f(dv)", "d": "f(n)"}
UNDAMPED_SUFFIX = {"a": "fd", "b": "fv", "c": "fdv"}
UNITS = {"m": "kg", "k": "N/m", "k3": "N/m^3", "c": "Ns/m", "c3": "Ns/m^3", "alpha": "N/m", "beta": "Ns/m",
         "gamma": "Ns/m^3"}


def cases() -> list[dict]:
    """Every BVP case: id, title, chain coefficients, interval, named conditions, notes."""
    out = []
    for s in range(8):
        for case in ("a", "b", "c"):
            n = 2
            coefficients = {"m": [float(TABLE4["m"][s])] * n, "k": [float(TABLE4["k"][s])] * n}
            for name in ("alpha", "beta"):
                coefficients[name] = [float(TABLE4[name][s])] * n if name in CASES[case] else [0.0] * n
            out.append({
                "id": f"table4-set{s + 1}-{UNDAMPED_SUFFIX[case]}",
                "title": (f"2-DOF, undamped, self-excited force {CASE_NAMES[case]} (case {case}), Table 4 data set "
                          f"{ROMAN[s]}, Table 3 set {ROMAN[s]} conditions"),
                "coefficients": coefficients, "interval": (0.0, 100.0),
                "at_a": {"x1": TABLE3["x1_a"][s], "x2": TABLE3["x2_a"][s]},
                "at_b": {"v1": TABLE3["v1_b"][s], "v2": TABLE3["v2_b"][s]},
                "family": "undamped 2-DOF (Tables 2-4)",
                "thesis_says": UNDAMPED_SAYS[UNDAMPED_SUFFIX[case]][s + 1],
                "notes": [f"Thesis Table 4, data set {ROMAN[s]}; Table 2 case {case} {CASE_NAMES[case]}; conditions of "
                          f"Table 3, data set {ROMAN[s]}."],
            })
    for data_set in (1, 2):
        for combination in (1, 2, 3, 4):
            for case in ("a", "b", "c", "d"):
                out.append(_damped(f"table10-set{data_set}-comb{combination}-{case}", TABLE10[data_set], combination,
                                   case, TABLE9, (0.0, 100.0), "damped 2-DOF (Tables 8-10)",
                                   f"Table 10, data set {data_set}", "Table 9"))
                out[-1]["thesis_says"] = TABLE14_SAYS[(data_set, combination)][case]
    for combination in (1, 2, 3, 4):
        for case in ("a", "b", "c", "d"):
            out.append(_damped(f"table12-comb{combination}-{case}", TABLE12, combination, case, TABLE11, (0.0, 50.0),
                               "damped 3-DOF (Tables 11-12)", "Table 12", "Table 11"))
            out[-1]["thesis_says"] = "decays"  # Table 15: every case "approaching stability"
    return out + other_cases()


def bvp_case_ids() -> list[str]:
    """The 72 BVP cases of the thesis's chains (Tables 3-4, 9-10, 11-12)."""
    return [case["id"] for case in cases() if case["id"].startswith(("table4-", "table10-", "table12-"))]


def other_cases() -> list[dict]:
    """Van der Pol (Table 1), the IVPs (Tables 5-6), stability (Table 13) and instability (Table 16)."""
    out = []
    for mu in TABLE1_MU:
        figure = {0.0: "4.3", 0.25: "4.4", 0.5: "4.5", 1.0: "4.2", 2.0: "4.6", 3.0: "4.7"}[mu]
        out.append({
            "id": f"table1-mu{round(100 * mu):03d}",
            "title": f"Van der Pol, mu = {mu:g}, Table 1 conditions (figure {figure})",
            "model": {"kind": "van_der_pol", "mu": mu}, "interval": (0.0, 100.0),
            "at_a": {"x": TABLE1["x_a"]}, "at_b": {"v": TABLE1["v_b"]},
            "family": "van der Pol validation (Table 1)",
            "thesis_says": "steady" if mu == 0 else "limit cycle",
            "notes": [f"Thesis Table 1: y1(a) = x(0) = 0.01 m, y2(b) = v(100 s) = 0.70 m/s; mu = {mu:g} (figure {figure}).",
                      "x'' - mu (1 - x^2) x' + x = 0; the thesis reads a limit cycle off the phase plane for mu > 0 "
                      "and a circle for mu = 0."],
        })
    for s in range(8):
        m, k, a = float(TABLE4["m"][s]), float(TABLE4["k"][s]), float(TABLE4["alpha"][s])
        out.append({
            "id": f"table6-set{s + 1}-ivp",
            "title": (f"2-DOF, undamped, f(d) (case a), Table 6 data set {ROMAN[s]}, initial value problem from "
                      "Table 5 (figure 4.11)"),
            "coefficients": {"m": [m, m], "k": [k, k], "alpha": [a, a]}, "interval": (0.0, 100.0),
            "at_a": dict(TABLE5), "at_b": {},
            "family": "initial value problems (Tables 5-6)",
            "thesis_says": "steady",
            "notes": [f"Thesis Table 6, data set {ROMAN[s]} (Table 4's m, k, alpha); Table 5 initial state; all four "
                      "conditions at a: an initial value problem."],
        })
    for figure, (m1, m2, k1, k2, c1) in TABLE13.items():
        out.append({
            "id": f"table13-{figure}",
            "title": (f"2-DOF, damped, Table 13 (figure 4.20({figure})): m = {m1:g}/{m2:g} kg, k = {k1:g}/{k2:g} N/m, "
                      f"c = {c1:g} Ns/m, case d, Table 9 conditions"),
            "coefficients": {"m": [float(m1), float(m2)], "k": [float(k1), float(k2)], "c": [float(c1), float(c1)],
                             **{k: list(v) for k, v in TABLE16_COMMON.items() if k != "m"}},
            "interval": (0.0, 100.0), "at_a": {"x1": TABLE9["x1_a"], "x2": TABLE9["x2_a"]},
            "at_b": {"v1": TABLE9["v1_b"], "v2": TABLE9["v2_b"]},
            "family": "stability (Table 13)", "thesis_says": "decays",
            "notes": [f"Thesis Table 13, figure 4.20({figure}): m1, m2, k1, k2 and c1 as tabulated.",
                      "Assumed (Table 13 gives nothing else): c2 = c1; linear springs and dampers; the self-excited "
                      "force of case d with Table 16's alpha = beta = 0.3, gamma = 0.001/0.002; Table 9 conditions "
                      "(those of section 4.9); 100 s."],
        })
    for combination in (1, 2, 3, 4):
        for data_set in (3, 4):
            k, k3, c, c3 = TABLE16[combination][data_set]
            c2 = TABLE16_COMB1_C2 if combination == 1 else c
            keep_k3, keep_c3 = COMBINATIONS[combination]
            springs, dampers = ("cubic" if keep_k3 else "linear"), ("cubic" if keep_c3 else "linear")
            figure = {1: "4.21", 2: "4.22", 3: "4.23", 4: "4.24"}[combination] + ("(a)" if data_set == 3 else "(b)")
            notes = [f"Thesis Table 16, combination {combination} ({springs} springs, {dampers} dampers), data set "
                     f"{data_set} (figure {figure}); case d f(n); Table 9 conditions; 100 s."]
            if data_set == 4:
                notes.append("Table 16 leaves set 4's cells blank where they repeat set 3; set 3's values are used.")
            if combination == 1:
                notes.append("Table 16 gives c2 = 0.30 Ns/m; the captions of figures 4.21(a)-(b) say 0.03. The table "
                             "is used.")
            out.append({
                "id": f"table16-set{data_set}-comb{combination}",
                "title": (f"2-DOF, damped, combination {combination} ({springs} springs, {dampers} dampers), Table 16 "
                          f"data set {data_set} (unstable), Table 9 conditions"),
                "coefficients": {"m": list(TABLE16_COMMON["m"]), "k": [k, k], "k3": [k3, k3], "c": [c, c2],
                                 "c3": [c3, c3], "alpha": list(TABLE16_COMMON["alpha"]),
                                 "beta": list(TABLE16_COMMON["beta"]), "gamma": list(TABLE16_COMMON["gamma"])},
                "interval": (0.0, 100.0), "at_a": {"x1": TABLE9["x1_a"], "x2": TABLE9["x2_a"]},
                "at_b": {"v1": TABLE9["v1_b"], "v2": TABLE9["v2_b"]},
                "family": "instability (Table 16)", "thesis_says": "grows", "notes": notes,
            })
    return out


def _damped(case_id, data, combination, case, conditions, interval, family, data_name, bc_name):
    keep_k3, keep_c3 = COMBINATIONS[combination]
    n = len(data["m"])
    zeros = [0.0] * n
    coefficients = {"m": data["m"], "k": data["k"], "k3": data["k3"] if keep_k3 else zeros, "c": data["c"],
                    "c3": data["c3"] if keep_c3 else zeros}
    for name in ("alpha", "beta", "gamma"):
        coefficients[name] = data[name] if name in CASES[case] else zeros
    springs = "cubic" if keep_k3 else "linear"
    dampers = "cubic" if keep_c3 else "linear"
    return {
        "id": case_id,
        "title": (f"{n}-DOF, damped, combination {combination} ({springs} springs, {dampers} dampers), case {case} "
                  f"{CASE_NAMES[case]}, {data_name}, {bc_name} conditions"),
        "coefficients": {k: [float(v) for v in values] for k, values in coefficients.items()},
        "interval": interval,
        "at_a": {key[:-2]: value for key, value in conditions.items() if key.endswith("_a")},
        "at_b": {key[:-2]: value for key, value in conditions.items() if key.endswith("_b")},
        "family": family,
        "notes": [f"Thesis {data_name}; Table 8 combination {combination} ({springs} springs, {dampers} dampers: the "
                  "cubic coefficients of the other kind are 0); Table 2 case "
                  f"{case} {CASE_NAMES[case]} (the self-excited coefficients it does not use are 0); conditions of "
                  f"{bc_name}."],
    }


def problem_text(case: dict) -> str:
    """The TOML problem file of a case."""
    lines = [f'title = "{case["title"]}"']
    lines += [f"# {note}" for note in case["notes"]]
    lines += ["# Written by `python -m casbvp.thesis`; the values are the thesis's tables.", "", "[model]"]
    if "model" in case:
        lines += [f'kind = "{case["model"]["kind"]}"', f"mu = {_number(case['model']['mu'])}"]
    else:
        lines.append('kind = "chain"')
        for name, values in case["coefficients"].items():
            text = "[" + ", ".join(_number(v) for v in values) + "]"
            lines.append(f"{name} = {text:<24s}# {UNITS[name]}")
    a, b = case["interval"]
    lines += ["", "[interval]", f"a = {_number(a):<22s}# s", f"b = {_number(b):<22s}# s", "", "[bc.a]"]
    lines += [f"{k} = {_number(v):<21s}# {'m/s' if k.startswith('v') else 'm'}" for k, v in case["at_a"].items()]
    if case["at_b"]:
        lines += ["", "[bc.b]"]
        lines += [f"{k} = {_number(v):<21s}# m/s" for k, v in case["at_b"].items()]
    return "\n".join(lines) + "\n"


def _number(value: float) -> str:
    text = repr(float(value))
    return text


def write_problems(directory: Path, overwrite: bool = False) -> list[Path]:
    """Write the problem file of every case that has none (hand-written files are kept)."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for case in cases():
        path = directory / f"{case['id']}.toml"
        if path.exists() and not overwrite:
            continue
        path.write_text(problem_text(case))
        written.append(path)
    return written


# -- reproduce ---------------------------------------------------------------------------------------
def case_ids() -> list[str]:
    return [case["id"] for case in cases()]


def select(only: str | None) -> list[str]:
    ids = case_ids()
    if only is None:
        return ids
    chosen = [i for i in ids if any(fnmatch.fnmatch(i, pattern.strip()) for pattern in only.split(","))]
    if not chosen:
        raise InputError(f"--only {only!r} selects no case; case ids look like table4-set1-fd, table10-set2-comb3-b, "
                         "table12-comb4-d")
    return chosen


def reproduce_case(case_id: str, out: str, budget: float | None = None, stored_guesses: bool = False,
                   accuracy: float | None = None, time_limit: float | None = None,
                   deadline: float | None = None) -> dict:
    """Solve one case to ``accuracy`` (solve's default when None), write its trajectory and figures;
    the summary row.  ``budget``: an optional
    wall-clock limit in seconds on each fallback (by default its work budget alone decides).  A problem file's stored
    guess (``[solver] guess_file``) is used only with ``stored_guesses``: the report's counts come
    from runs without them.  ``time_limit`` and ``deadline`` bound the solve as in :func:`casbvp.solve`;
    the row's ``time_limit_reached`` says whether they stopped it."""
    from .io import load, problems_dir
    from .solvers import solve
    from .stability import eigen_verdict

    started = time.perf_counter()
    # The bundled file by its own path: a folder named like the case where this runs must not shadow it.
    bvp = load(problems_dir() / "thesis" / f"{case_id}.toml")
    stored = "guess_file" in bvp.solver_options
    if stored and not stored_guesses:
        bvp = bvp.replace(solver_options={k: v for k, v in bvp.solver_options.items() if k != "guess_file"})
    row = {"case": case_id, "title": bvp.title, "stored_guess": bool(stored and stored_guesses)}
    model = bvp.model
    eig = np.linalg.eigvals(model.jacobian(bvp.a, np.zeros(bvp.n_states), bvp.param_vector))
    verdict = eigen_verdict(eig)
    row.update(max_real_eig=float(np.max(eig.real)), linear_stability=verdict.verdict)
    try:
        # Compiled flow maps: the hard cases spend their time in thousands of continuation steps.
        sol = solve(bvp, throw=False, fallback="auto", fallback_budget=budget, jit=True, accuracy=accuracy,
                    time_limit=time_limit, deadline=deadline)
    except CasbvpError as err:
        row.update(solved=False, status="error", message=str(err), seconds=time.perf_counter() - started)
        return row
    # How it was solved is the first solve's story (a refinement starts from its solution).
    steps = sol.stats.get("fallback") or []
    # A fallback step's solution is a starting point for the error control: solved or not yet accurate.
    solved_by = next((e["step"] for e in reversed(steps) if e.get("status") in DISCRETELY_SOLVED),
                     "direct" if sol.success else "")
    # Which limit, if any, stopped the fallback: "steps" (its work budget) or "time" (--budget).
    row.update(fallback_steps=int(sol.stats.get("fallback_steps", 0)), fallback_limit=sol.stats.get("fallback_limit"),
               time_limit_reached=bool(sol.stats.get("time_limit_reached")))
    # solve refines the step to the accuracy (and solves afresh at a finer step where the coarse
    # solution was a spurious one of the discrete equations: table12-comb3-a).
    row["step_refinements"] = max(0, len(sol.stats.get("refinements") or [None]) - 1)
    if sol.stats.get("solved_afresh"):
        solved_by += "; solved afresh at a finer step"
    row.update(solved=bool(sol.success), status=sol.status.value, method=sol.method, solved_by=solved_by,
               segments=len(sol.t_nodes) - 1, max_residual=sol.max_residual, conditioning=sol.conditioning,
               error_estimate=sol.error_estimate, accuracy=sol.stats.get("accuracy"),
               accuracy_limit=sol.stats.get("accuracy_limit"), integrator=sol.stats.get("integrator"),
               step=sol.stats.get("step"))
    for name, value in zip(model.states, sol.y_a):
        row[f"{name}(a)"] = float(value)
    for name, value in zip(model.states, sol.y_b):
        row[f"{name}(b)"] = float(value)
    if not sol.success:
        folds = [e for e in steps if "folds" in e or "points" in e]
        row["message"] = sol.message
        row["branch"] = "; ".join(f"{e['step']}: {e['status']}" + (f" ({e.get('detail')})" if e.get("detail") else "")
                                  for e in folds)
        row["seconds"] = time.perf_counter() - started
        return row

    def out_of_time(what: str) -> bool:
        """Whether the time limit has passed before ``what``, part of the case (the row then says so)."""
        if not expired(deadline):
            return False
        row.update(solved=False, status="time_limit", time_limit_reached=True, seconds=time.perf_counter() - started,
                   message=f"solved and verified ({sol.status.value}), but {describe(time_limit)} was reached before "
                           f"{what}")
        return True

    if out_of_time("its files and long-time behaviour were written"):
        return row
    directory = Path(out) / case_id
    sol.save(directory)
    t = np.linspace(bvp.a, bvp.b, 4001)
    Y = sol(t)
    positions = [model.states.index(x) for x, _ in model.pairs]
    row["max_abs_x"] = float(np.max(np.abs(Y[positions])))
    tenth = t >= bvp.b - 0.1 * (bvp.b - bvp.a)
    row["end_envelope"] = float(np.max(np.abs(Y[positions][:, tenth])))
    first = float(np.max(np.abs(Y[positions][:, t <= bvp.a + 0.1 * (bvp.b - bvp.a)])))
    row["horizon_trend"] = _trend(row["end_envelope"] / first if first > 0 else math.inf)
    if out_of_time("its long-time behaviour (an IVP over ten horizons) was computed"):
        return row
    # Long-time behaviour of the IVP from the solved y(a): ten horizons, by LSODA (it switches to a
    # stiff method where the cubic dampers at these velocities would make a fixed step unstable).
    row["ivp_long_time"] = _long_time(model, bvp, sol.y_a, positions, 10 * (bvp.b - bvp.a))
    case = _cases_by_id()[case_id]
    row["thesis_says"] = case.get("thesis_says", "")
    row.update(_thesis_check(case, row, sol))
    row["seconds"] = time.perf_counter() - started
    return row


def _trend(ratio: float) -> str:
    """The envelope over the last tenth of a run against the first tenth: a factor 2 either way."""
    return "decays" if ratio < 0.5 else ("grows" if ratio > 2.0 else "steady")


def agreement(says: str, over_horizon: str, long_time: str) -> str:
    """The thesis's word on a response against the computed one: "yes" (over the horizon it showed
    and over ten horizons), "horizon only" (what it showed, but not what follows), "long-time" (not
    visible over its horizon, true beyond it), "no"."""
    if over_horizon == says:
        return "yes" if long_time == says else "horizon only"
    return "long-time" if long_time == says else "no"


def _thesis_check(case: dict, row: dict, sol) -> dict:
    """Whether the thesis's statement about the case holds for the computed solution.

    decays / steady / grows are compared with the solution's own envelope over the horizon; a
    limit cycle (van der Pol) with the amplitude of the periodic orbit at that mu, which the
    envelope at the end of the horizon must match to 1 %.  The IVPs are also compared with Table 3:
    its y2(b), y4(b) look like the IVP's velocities at 100 s.
    """
    out = {}
    says = case.get("thesis_says")
    if case.get("model", {}).get("mu") == 0.0:
        exact = (TABLE1["v_b"] + TABLE1["x_a"] * math.sin(100.0)) / math.cos(100.0)
        # Within three times the solve's own estimate of its discretization error (relative to max |v|).
        allowed = 3.0 * (sol.error_estimate or 0.0) * row["max_abs_x"] + 1e-9
        out["check"] = (f"v(0) = {sol.y_a[1]:.10g} vs the exact {exact:.10g} (x = 0.01 cos t + v(0) sin t; allowed "
                        f"{allowed:.1e} by the estimated error)")
        close = abs(sol.y_a[1] - exact) <= allowed
        out["thesis_agrees"] = "yes" if row["horizon_trend"] == "steady" and close else "no"
    elif says == "limit cycle":
        from .models import van_der_pol
        from .periodic import periodic

        orbit = periodic(van_der_pol(case["model"]["mu"]), guess=[0.1, 0.0])
        amplitude = float(orbit.amplitude["x"])
        out["limit_cycle_amplitude"] = amplitude
        agrees = abs(row["end_envelope"] - amplitude) <= 0.01 * amplitude
        out["thesis_agrees"] = "yes" if agrees else "no"
        out["check"] = (f"end envelope {row['end_envelope']:.5g} vs limit-cycle amplitude {amplitude:.5g} "
                        f"(period {orbit.period:.5g} s)")
    elif says:
        out["thesis_agrees"] = agreement(says, row["horizon_trend"], row["ivp_long_time"].split(" ")[0])
        out["check"] = (f"over the horizon the envelope {row['horizon_trend']}; long-time IVP {row['ivp_long_time']}; "
                        f"linearization {row['linear_stability']}")
    if case["id"].startswith("table6-"):
        s = int(case["id"].split("-set")[1].split("-")[0]) - 1
        table3 = np.array([TABLE3["v1_b"][s], TABLE3["v2_b"][s]])
        computed = np.array([sol.y_b[1], sol.y_b[3]])
        out["table3_v_b_difference"] = float(np.max(np.abs(computed - table3) / np.abs(table3)))
        out["check"] = (out.get("check", "") + f"; v1(100), v2(100) = {computed[0]:.4f}, {computed[1]:.4f} vs Table 3's "
                        f"{table3[0]}, {table3[1]}")
    return out


def _long_time(model, bvp, y0, positions, horizon) -> str:
    """decays / steady / grows of the IVP from y0 over ``horizon``, by CVODES (adaptive: a fixed
    step goes unstable with cubic dampers at the velocities these solutions have)."""
    from .solvers import simulate

    ivp = simulate(model, y0, (bvp.a, bvp.a + horizon), params=dict(bvp.params), inputs=dict(bvp.inputs),
                   segments=200, integrator="cvodes", rtol=1e-8, atol=1e-10)
    if not ivp.success:
        bad = int(np.argmax(~np.all(np.isfinite(ivp.y_nodes), axis=0)))
        return f"grows (blows up by t = {ivp.t_nodes[bad]:.4g} s)"
    # Eight samples per period of the fastest mode at most: the largest |x| over a tenth of the
    # run (dozens of periods) within cos(π/8) of the envelope, for a verdict by factors of ten.
    omega, _ = bvp.horizon_rates()
    count = int(min(20001, max(2001, 8 * horizon * omega / (2 * math.pi) + 1)))
    t = np.linspace(bvp.a, bvp.a + horizon, count)
    first = float(np.max(np.abs(_samples(ivp, t[t <= bvp.a + 0.1 * horizon])[positions])))
    last = float(np.max(np.abs(_samples(ivp, t[t >= bvp.a + 0.9 * horizon])[positions])))
    ratio = last / first if first > 0 else math.inf
    return "decays" if ratio < 0.1 else ("grows" if ratio > 10 else "steady")


def _samples(ivp, t) -> np.ndarray:
    """The IVP's states at the increasing times t, in one integration from the node at or before
    the first of them (dense output from every node restarts the integrator at every time)."""
    k = int(np.searchsorted(ivp.t_nodes, t[0], side="right")) - 1
    start = ivp.t_nodes[k]
    after = t > start
    Y = np.empty((ivp.y_nodes.shape[0], t.size))
    Y[:, ~after] = ivp.y_nodes[:, [k]]
    Y[:, after] = ivp._flow.through(ivp.y_nodes[:, k], start, t[after], ivp._q)
    return Y


def reproduce(out="results/thesis", only: str | None = None, workers: int | None = None, budget: float | None = None,
              progress: bool = True, resume: bool = False, stored_guesses: bool = False, accuracy: float | None = None,
              time_limit: float | None = None):
    """Solve the selected cases; returns the summary DataFrame (also written as CSV and Markdown).

    Every finished case leaves its summary row in ``out/.rows/<case>.json``, keyed by the problem
    file's content and casbvp's source; with ``resume`` a case whose row matches is not solved again,
    so an interrupted run continues where it stopped.  Every fallback is bounded by its work budget
    (continuation steps, Newton iterations), so the verdicts do not depend on the machine's speed;
    ``budget`` adds a wall-clock limit in seconds per fallback (None: none).  Every case is solved
    to ``accuracy`` (solve's default 1e-8 when None); the summary says what each reached.
    ``time_limit`` (seconds) bounds the whole run: no case starts after it, a case it stops is
    reported with the limit and not kept as done (``resume`` solves it again), and the cases not
    started are rows with status ``time_limit``.
    """
    import pandas as pd

    started = time.perf_counter()
    until = wall(deadline_of(time_limit, None, started))  # workers are other processes
    ids = select(only)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    todo = []
    for case_id in ids:
        done = _stored_row(out, case_id, stored_guesses, accuracy) if resume else None
        if done is not None:
            rows.append(done)
        else:
            todo.append(case_id)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(ids), initial=len(rows), unit="case", desc="reproduce thesis", file=sys.stderr)
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(todo) <= 1:
        for case_id in todo:
            rows.append(_store_row(out, _case_until(case_id, str(out), budget, stored_guesses, accuracy, time_limit,
                                                    until), stored_guesses, accuracy))
            if bar is not None:
                bar.update(1)
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(_case_until, case_id, str(out), budget, stored_guesses, accuracy, time_limit, until)
                       for case_id in todo]
            for future in as_completed(futures):
                rows.append(_store_row(out, future.result(), stored_guesses, accuracy))
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    order = {case_id: i for i, case_id in enumerate(ids)}
    frame = pd.DataFrame(rows).sort_values("case", key=lambda s: s.map(order)).reset_index(drop=True)
    frame.to_csv(out / "summary.csv", index=False)
    (out / "summary.md").write_text(summary_markdown(frame))
    return frame


def _case_until(case_id, out, budget, stored_guesses, accuracy, time_limit, until) -> dict:
    """:func:`reproduce_case` within the run's time limit (``until``, a wall-clock time): a row
    saying so, without solving, when it has passed."""
    deadline = local(until)
    if expired(deadline):
        return {"case": case_id, "solved": False, "status": "time_limit", "time_limit_reached": True,
                "message": f"not started: {describe(time_limit)} was reached first"}
    return reproduce_case(case_id, out, budget, stored_guesses, accuracy, time_limit=time_limit, deadline=deadline)


def _row_key(case_id: str, stored_guesses: bool, accuracy: float | None = None) -> str:
    """What a stored row depends on: the case's problem file, whether stored guesses were used, and
    casbvp's own source."""
    import hashlib

    from .io import problems_dir

    digest = hashlib.sha256((problems_dir() / "thesis" / f"{case_id}.toml").read_bytes())
    digest.update(b"stored guesses" if stored_guesses else b"no stored guesses")
    digest.update(f"accuracy {accuracy!r}".encode())
    digest.update(_source_digest().encode())
    return digest.hexdigest()


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    """casbvp's own source, read once per process (not once per case)."""
    import hashlib

    digest = hashlib.sha256()
    for source in sorted(Path(__file__).resolve().parent.rglob("*.py")):
        digest.update(source.read_bytes())
    return digest.hexdigest()


@functools.lru_cache(maxsize=1)
def _cases_by_id() -> dict:
    return {case["id"]: case for case in cases()}


def _store_row(out: Path, row: dict, stored_guesses: bool, accuracy: float | None = None) -> dict:
    """Keep a finished case's row for ``resume``; a case the time limit stopped is not finished."""
    import json

    if row.get("time_limit_reached"):
        return row

    directory = out / ".rows"
    directory.mkdir(exist_ok=True)
    plain = lambda value: value.item() if hasattr(value, "item") else str(value)  # numpy scalars  # noqa: E731
    write_text_atomically(directory / f"{row['case']}.json",
                          json.dumps({"key": _row_key(row["case"], stored_guesses, accuracy), "row": row}, default=plain))
    return row


def _stored_row(out: Path, case_id: str, stored_guesses: bool, accuracy: float | None = None) -> dict | None:
    import json

    path = out / ".rows" / f"{case_id}.json"
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return stored["row"] if stored.get("key") == _row_key(case_id, stored_guesses, accuracy) else None


def summary_markdown(frame) -> str:
    from .comparison import markdown_table

    columns = [c for c in ("case", "solved", "solved_by", "segments", "max_residual", "error_estimate", "v(a)", "v1(a)",
                           "v2(a)", "v3(a)", "max_abs_x", "end_envelope", "linear_stability", "max_real_eig",
                           "ivp_long_time", "thesis_says", "horizon_trend", "thesis_agrees")
               if c in frame]
    rows = [[_cell(record.get(c)) for c in columns] for record in frame.to_dict("records")]
    solved = int(frame["solved"].sum())
    lines = [f"# Thesis cases: {solved} of {len(frame)} solved and verified", ""]
    if "accuracy" in frame and frame["accuracy"].notna().any():
        lines += [f"Each case solved to an estimated global error within the accuracy "
                  f"{float(frame['accuracy'].dropna().iloc[0]):g} (relative to each state's largest value); "
                  "a case that is not says what limits it.", ""]
    if "stored_guess" in frame and frame["stored_guess"].eq(True).any():  # NaN in rows of cases not started
        lines += [f"{int(frame['stored_guess'].eq(True).sum())} case(s) started from a guess stored with the "
                  "problem file (column stored_guess); the counts of a run without them can differ.", ""]
    if "thesis_agrees" in frame:
        counts = frame["thesis_agrees"].value_counts()
        judged = int(counts.sum())
        lines += [f"The thesis's statement about the response, in {judged} judged cases: holds over its horizon and "
                  f"beyond in {counts.get('yes', 0)}, over its horizon only in {counts.get('horizon only', 0)}, only "
                  f"beyond its horizon in {counts.get('long-time', 0)}, not at all in {counts.get('no', 0)}.", ""]
    lines += markdown_table(columns, rows)
    unsolved = frame[~frame["solved"]]
    if len(unsolved):
        lines += ["", "## Not solved", ""]
        lines += [f"- **{r['case']}**: {_cell(r.get('message'))} {_cell(r.get('branch'))}" + _stopped_by(r)
                  for r in unsolved.to_dict("records")]
    return "\n".join(lines) + "\n"


def _stopped_by(record) -> str:
    reached = record.get("time_limit_reached")
    if isinstance(reached, (bool, np.bool_)) and reached:  # NaN in rows stored before the column existed
        return " (stopped by the time limit --time-limit)"
    limit = record.get("fallback_limit")
    if limit == "time":
        return " (stopped by the wall-clock limit --budget)"
    if limit == "steps":
        return f" (stopped by the fallback's budget of continuation steps, {record.get('fallback_steps')} taken)"
    return ""


def _cell(value):
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.4g}"
    return "" if value is None else value


if __name__ == "__main__":
    from .io import problems_dir

    written = write_problems(problems_dir() / "thesis", overwrite="--overwrite" in sys.argv)
    print(f"wrote {len(written)} problem files")
