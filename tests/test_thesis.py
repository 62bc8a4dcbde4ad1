"""The thesis's cases: every problem file equals the tables (transcribed here again, by hand), and
`casbvp reproduce thesis` on a small selection writes verified solutions, figures and the summary."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

import casbvp
from casbvp.cli import main
from casbvp.thesis import bvp_case_ids, case_ids

from reference import CASES, COMBINATIONS, TABLE10, TABLE12

# Tables 3 and 4 (undamped 2-DOF), data sets i..viii: (m, k, alpha = beta, v1(b), v2(b)).
TABLE4_AND_3 = [(10, 100, 0.3, -0.6113, -0.8557), (10, 10, 0.3, -0.0477, -0.1780), (10, 10, 0.1, -0.1875, -0.1999),
                (10, 100, 0.1, 0.372, 0.882), (100, 100, 0.1, 0.246, 0.411), (100, 100, 0.3, 0.165, 0.290),
                (100, 1000, 0.1, 0.277, 0.759), (10, 1000, 0.1, -0.5745, -0.605)]
UNDAMPED = {"fd": ("alpha",), "fv": ("beta",), "fdv": ("alpha", "beta")}


def _values(bvp, name, n):
    return [bvp.params[f"{name}[{i + 1}]"] for i in range(n)]


def _conditions(bvp):
    A, B, C = bvp.bc.A, bvp.bc.B, bvp.bc.C
    out = {}
    for row in range(len(C)):
        for matrix, end in ((A, "a"), (B, "b")):
            if np.count_nonzero(matrix[row]) == 1:
                state = bvp.model.states[int(np.flatnonzero(matrix[row])[0])]
                out[f"{state}({end})"] = C[row] / matrix[row][np.flatnonzero(matrix[row])[0]]
    return out


def test_there_are_72_bvp_cases_and_28_others_with_files():
    bvp = bvp_case_ids()
    assert len(bvp) == len(set(bvp)) == 72
    assert sum(i.startswith("table4-") for i in bvp) == 24
    assert sum(i.startswith("table10-") for i in bvp) == 32
    assert sum(i.startswith("table12-") for i in bvp) == 16
    ids = case_ids()
    assert len(ids) == len(set(ids)) == 100
    for prefix, count in (("table1-", 6), ("table6-", 8), ("table13-", 6), ("table16-", 8)):
        assert sum(i.startswith(prefix) for i in ids) == count
    for case_id in ids:
        casbvp.load(f"thesis/{case_id}")


# Table 1 (van der Pol): x(0) = 0.01 m, v(100) = 0.70 m/s, mu of figures 4.2-4.7.
@pytest.mark.parametrize("mu", [0.0, 0.25, 0.5, 1.0, 2.0, 3.0])
def test_van_der_pol_files_equal_table_1(mu):
    bvp = casbvp.load(f"thesis/table1-mu{round(100 * mu):03d}")
    assert bvp.model.name == "van_der_pol" and bvp.params == {"mu": mu}
    assert _conditions(bvp) == {"x(a)": 0.01, "v(b)": 0.70} and bvp.interval == (0.0, 100.0)


@pytest.mark.parametrize("data_set", range(1, 9))
def test_ivp_files_equal_tables_5_and_6(data_set):
    m, k, alpha, _, _ = TABLE4_AND_3[data_set - 1]
    bvp = casbvp.load(f"thesis/table6-set{data_set}-ivp")
    assert _values(bvp, "m", 2) == [m, m] and _values(bvp, "k", 2) == [k, k] and _values(bvp, "alpha", 2) == [alpha] * 2
    for name in ("beta", "gamma", "c", "c3", "k3"):
        assert _values(bvp, name, 2) == [0.0, 0.0]
    assert _conditions(bvp) == {"x1(a)": 0.01, "v1(a)": 0.70, "x2(a)": 0.02, "v2(a)": 0.80}


# Table 13: figure -> (m1, m2, k1, k2, c1); c2 = c1 and the rest are the files' stated assumptions.
TABLE13 = {"a": (1, 1, 10, 10, 0.5), "b": (10, 10, 10, 10, 0.5), "c": (1000, 10, 1000, 10, 2.5),
           "d": (100, 100, 100, 100, 2.5), "e": (100, 100, 1000, 1000, 2.5), "f": (10, 10, 100, 1000, 2.5)}


@pytest.mark.parametrize("figure", sorted(TABLE13))
def test_stability_files_equal_table_13(figure):
    m1, m2, k1, k2, c1 = TABLE13[figure]
    bvp = casbvp.load(f"thesis/table13-{figure}")
    assert _values(bvp, "m", 2) == [m1, m2] and _values(bvp, "k", 2) == [k1, k2] and _values(bvp, "c", 2) == [c1, c1]
    assert _values(bvp, "alpha", 2) == [0.3, 0.3] and _values(bvp, "beta", 2) == [0.3, 0.3]
    assert _values(bvp, "gamma", 2) == [0.001, 0.002]
    assert "c2 = c1" in open(bvp.source).read()  # the assumption is written in the file


# Table 16 by combination and data set: (k, k3, c1, c2, c3); m = 10, alpha = beta = 0.3, gamma 0.001/0.002.
TABLE16 = {(1, 3): (100, 0.0, 0.03, 0.30, 0.0), (1, 4): (10, 0.0, 0.03, 0.30, 0.0),
           (2, 3): (100, 0.0, 0.003, 0.003, 0.003), (2, 4): (10, 0.0, 0.3, 0.3, 0.003),
           (3, 3): (100, 0.30, 0.003, 0.003, 0.0), (3, 4): (10, 0.30, 0.30, 0.30, 0.0),
           (4, 3): (100, 0.3, 0.003, 0.003, 0.003), (4, 4): (10, 0.3, 0.30, 0.30, 0.003)}


@pytest.mark.parametrize("combination, data_set", sorted(TABLE16))
def test_instability_files_equal_table_16(combination, data_set):
    k, k3, c1, c2, c3 = TABLE16[(combination, data_set)]
    bvp = casbvp.load(f"thesis/table16-set{data_set}-comb{combination}")
    assert _values(bvp, "m", 2) == [10.0, 10.0] and _values(bvp, "k", 2) == [k, k]
    assert _values(bvp, "k3", 2) == [k3, k3] and _values(bvp, "c", 2) == [c1, c2] and _values(bvp, "c3", 2) == [c3, c3]
    assert _values(bvp, "alpha", 2) == [0.3, 0.3] and _values(bvp, "beta", 2) == [0.3, 0.3]
    assert _values(bvp, "gamma", 2) == [0.001, 0.002]
    assert _conditions(bvp) == {"x1(a)": 0.01, "x2(a)": 0.02, "v1(b)": 0.70, "v2(b)": 0.80}


@pytest.mark.parametrize("data_set", range(1, 9))
def test_undamped_files_equal_tables_3_and_4(data_set):
    m, k, coefficient, v1b, v2b = TABLE4_AND_3[data_set - 1]
    for suffix, kept in UNDAMPED.items():
        bvp = casbvp.load(f"thesis/table4-set{data_set}-{suffix}")
        assert _values(bvp, "m", 2) == [m, m] and _values(bvp, "k", 2) == [k, k]
        for name in ("alpha", "beta"):
            assert _values(bvp, name, 2) == ([coefficient] * 2 if name in kept else [0.0, 0.0])
        for name in ("k3", "c", "c3", "gamma"):
            assert _values(bvp, name, 2) == [0.0, 0.0]
        assert _conditions(bvp) == {"x1(a)": 0.01, "x2(a)": 0.02, "v1(b)": v1b, "v2(b)": v2b}
        assert bvp.interval == (0.0, 100.0)


@pytest.mark.parametrize("prefix, data, conditions, horizon", [
    ("table10-set1", TABLE10[1], {"x1(a)": 0.01, "x2(a)": 0.02, "v1(b)": 0.70, "v2(b)": 0.80}, 100.0),
    ("table10-set2", TABLE10[2], {"x1(a)": 0.01, "x2(a)": 0.02, "v1(b)": 0.70, "v2(b)": 0.80}, 100.0),
    ("table12", TABLE12, {"x1(a)": 0.01, "x2(a)": 0.02, "x3(a)": 0.80, "v1(b)": 0.70, "v2(b)": 0.80, "v3(b)": 0.90}, 50.0),
])
def test_damped_files_equal_tables_8_to_12(prefix, data, conditions, horizon):
    n = len(data["m"])
    for combination, (keep_k3, keep_c3) in COMBINATIONS.items():
        for case, kept in CASES.items():
            bvp = casbvp.load(f"thesis/{prefix}-comb{combination}-{case}")
            for name in ("m", "k", "c"):
                assert _values(bvp, name, n) == data[name]
            assert _values(bvp, "k3", n) == (data["k3"] if keep_k3 else [0.0] * n)
            assert _values(bvp, "c3", n) == (data["c3"] if keep_c3 else [0.0] * n)
            for name in ("alpha", "beta", "gamma"):
                assert _values(bvp, name, n) == (data[name] if name in kept else [0.0] * n)
            assert _conditions(bvp) == pytest.approx(conditions, abs=0) and bvp.interval == (0.0, horizon)


def test_reproduce_a_selection(tmp_path, capsys):
    out = tmp_path / "thesis"
    code = main(["reproduce", "thesis", "--only", "table4-set2-fd,table10-set1-comb1-c", "--out", str(out),
                 "--workers", "1", "--json", "-q"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["cases"] == 2 and summary["solved"] == 2
    table = pd.read_csv(out / "summary.csv")
    assert (table["max_residual"] <= 1e-9).all() and table["solved"].all()
    assert set(table["linear_stability"]) <= {"stable", "unstable", "marginal"}
    for case in table["case"]:
        for name in ("trajectory.csv", "summary.json", "xt.png", "phase.png"):
            assert (out / case / name).exists()
    assert "2 of 2 solved" in (out / "summary.md").read_text()
    assert main(["reproduce", "thesis", "--only", "nothing-*", "--out", str(tmp_path / "x")]) == 2
    assert "selects no case" in capsys.readouterr().err


# Slow (~8 s idle).  By default a reproduction's cases are kept as done or not in
# test_hardening.py::test_a_reproduced_case_the_time_limit_cut_is_not_kept_as_done.
@pytest.mark.slow
def test_reproduce_resumes_finished_cases(tmp_path, capsys):
    out = tmp_path / "thesis"
    assert main(["reproduce", "thesis", "--only", "table6-set3-ivp", "--out", str(out), "--workers", "1", "-q"]) == 0
    first = pd.read_csv(out / "summary.csv")
    (out / "table6-set3-ivp" / "xt.png").unlink()  # the resumed run must not redo the case
    assert main(["reproduce", "thesis", "--only", "table6-set3-ivp", "--out", str(out), "--workers", "1", "-q",
                 "--resume"]) == 0
    assert not (out / "table6-set3-ivp" / "xt.png").exists()
    again = pd.read_csv(out / "summary.csv")
    pd.testing.assert_frame_equal(first.drop(columns=["seconds"]), again.drop(columns=["seconds"]))
    capsys.readouterr()


def test_stored_guess_file_is_a_guess_verified_like_any(tmp_path):
    from casbvp.errors import ProblemFileError

    source = casbvp.load("thesis/table4-set2-fd")
    solved = casbvp.solve(source, fallback=None)
    solved.save(tmp_path / "run")
    text = open(source.source).read() + '\n[solver]\nguess_file = "run/trajectory.csv"\n'
    (tmp_path / "case.toml").write_text(text)
    bvp = casbvp.load(tmp_path / "case.toml")
    again = casbvp.solve(bvp, fallback=None)
    # It starts on the (refined) solution; the first solve, at the default step, is one or two Newton
    # steps from it (their discretization errors differ by ~1e-5), and each refinement starts there.
    assert again.success and again.stats["iterations"] <= 2
    assert np.allclose(again.y_a, solved.y_a, atol=1e-9)
    wrong = casbvp.solve(bvp, fallback=None, guess="zeros")  # an explicit guess wins over the stored one
    assert wrong.stats["iterations"] >= again.stats["iterations"]
    (tmp_path / "bad.toml").write_text(text.replace("run/trajectory.csv", "nowhere.csv"))
    with pytest.raises(ProblemFileError, match="guess_file"):
        casbvp.load(tmp_path / "bad.toml")
    (tmp_path / "cols.csv").write_text("t,x1\n0,1\n1,2\n")
    (tmp_path / "cols.toml").write_text(text.replace("run/trajectory.csv", "cols.csv"))
    with pytest.raises(ProblemFileError, match="lacks column"):
        casbvp.load(tmp_path / "cols.toml")
