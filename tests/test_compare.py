"""casbvp.compare and `casbvp compare`: one BVP, several methods, one independent reference."""

import json
import math
import sys

import numpy as np
import pandas as pd
import pytest

import casbvp
from casbvp.cli import main
from casbvp.plotting import plot_comparison

from casbvp import comparison

SHOOTING = ("newton", "ipopt", "kalnins-lestingi")
COLUMNS = {"method", "success", "status", "message", "max_residual", "error", "conditioning", "iterations",
           "build_seconds", "compile_seconds", "solve_seconds", "peak_rss_mb"}


@pytest.fixture(scope="module")
def table4():
    """newton, ipopt and kalnins-lestingi on Table 4 set i, each in a process of its own."""
    return casbvp.compare(casbvp.load("table4-set1-fdv"), SHOOTING, segments=20, step=0.005)


# Slow (~13 s with its fixture: three isolated runs and the reference).  By default the comparison and its
# reference are checked by test_cli_writes_the_three_files, test_a_failing_method_keeps_its_row_next_to_a_solved_one
# and test_multipoint.py::test_compare_judges_every_method_against_the_reference.
@pytest.mark.slow
def test_shooting_methods_agree_with_the_cvodes_reference(table4):
    frame = table4
    assert COLUMNS <= set(frame.columns)
    assert list(frame["method"]) == list(SHOOTING)
    assert frame["success"].all() and (frame["status"] == "solved").all()
    assert (frame["max_residual"] <= 1e-9).all() and (frame["segments"] == 20).all()
    # With the default step (0.0195 s, h*omega_max = 0.1) the error is 9.3e-5 relative; RK4 is of
    # order 4, so h = 0.005 s divides it by (0.0195/0.005)^4 ~ 230, to about 4e-7.  The bound
    # leaves a factor 25 for the error amplification of the conditions (conditioning ~ 230 here,
    # already inside the 9.3e-5).  The CVODES reference (1e-12) is some 1e5 times more accurate,
    # so what is measured is the RK4 error, and it cannot be tiny either.
    assert (frame["error"] < 1e-5).all() and (frame["error"] > 1e-8).all()
    # The three methods solve the same discrete equations (same RK4 step, same nodes): their
    # solutions differ by at most the conditioning times the residuals they left, and the rounding
    # of the sweeps (about 1e-13 of the states over 1000 RK4 steps) -- far below the errors' size.
    bound = 2 * frame["conditioning"].max() * (frame["max_residual"].max() + 1e-13)
    assert np.ptp(frame["error"]) <= bound < 1e-2 * frame["error"].min()
    assert frame["isolated"].all() and (frame["peak_rss_mb"] > 20).all()
    reference = frame.attrs["reference"]
    # Its CVODES tolerances are tightened until it is ten times more accurate than the runs are asked to be.
    assert reference["success"] and reference["integrator"] == "cvodes" and reference["rtol"] <= 1e-10
    assert reference["error_estimate"] * 10 <= frame.attrs["settings"]["accuracy"]
    assert reference["segments"] >= 20
    # The single number is the max over states of the relative errors kept per state.
    for name, error in zip(frame["method"], frame["error"]):
        assert set(frame.attrs["abs_errors"][name]) == {"x1", "v1", "x2", "v2"}
        assert max(frame.attrs["rel_errors"][name].values()) == error
    data = frame.attrs["trajectories"]
    assert data.t.shape == (2001,) and data.reference.shape == (4, 2001)
    scale = np.max(np.abs(data.reference), axis=1)
    absolute = np.max(np.abs(data.samples["newton"] - data.reference), axis=1)
    assert np.max(absolute / scale) == pytest.approx(frame["error"].iloc[0], rel=1e-12)


# Slow: it reads the fixture above.  RK4's order is checked by default in
# test_linear_exact.py::test_rk4_converges_with_order_four.
@pytest.mark.slow
def test_error_falls_with_the_fourth_power_of_the_step(table4):
    # In this process, against the reference of the isolated comparison (given as samples).
    coarse = casbvp.compare(casbvp.load("table4-set1-fdv"), ("newton",), segments=20, step=0.01, isolate=False,
                            reference=table4.attrs["trajectories"].reference)
    assert coarse.attrs["reference"]["source"] == "given"
    assert 12 < coarse["error"].iloc[0] / table4["error"].iloc[0] < 20   # h halved: error / 16
    assert not coarse["isolated"].iloc[0] and np.isnan(coarse["peak_rss_mb"].iloc[0])
    assert any("isolate=False" in note for note in coarse.attrs["notes"])


def test_a_failing_method_keeps_its_row_next_to_a_solved_one():
    # One segment over 100 s cannot carry modes growing by e^160: newton fails (non_finite or
    # not_converged, decided at rounding level: tests/test_failures.py, ONE_SEGMENT_FAILURES);
    # kalnins-lestingi on 80 segments (its own option) solves in the same comparison.
    frame = casbvp.compare(casbvp.load("divergence-2dof"), ("newton", "kalnins-lestingi"), segments=1,
                           fallback=None, method_options={"kalnins-lestingi": {"segments": 80}})
    newton, kalnins = (row for _, row in frame.iterrows())
    assert newton["method"] == "newton" and not newton["success"] and newton["status"] in ("non_finite", "not_converged")
    assert "more segments" in newton["message"] and newton["segments"] == 1
    assert not newton["meets_accuracy"] and newton["reason"]
    assert kalnins["success"] and kalnins["segments"] == 80 and kalnins["error"] < 1e-4
    # The reference is not weakened by the failing run's single segment.
    assert frame.attrs["reference"]["success"] and frame.attrs["reference"]["segments"] >= 80


# Slow (~10 s idle: a whole comparison for one failing run).  By default every row of a comparison
# is judged in test_scipy_is_compared_like_the_others_and_each_row_judged_by_its_error.
@pytest.mark.slow
def test_an_exception_inside_a_run_is_a_row():
    # A guess is user code, whose exceptions pass through solve unchanged; math.factorial can be
    # sent to the child (by name) and raises TypeError there on the array of node times.
    frame = casbvp.compare(casbvp.load("table4-set1-fdv"), ("newton", "kalnins-lestingi"), segments=20,
                           method_options={"newton": {"guess": math.factorial}})
    newton, kalnins = (row for _, row in frame.iterrows())
    assert newton["status"] == "error" and not newton["success"] and newton["isolated"]
    assert newton["message"].startswith("TypeError: ")
    assert np.isnan(newton["error"]) and pd.isna(newton["iterations"])
    assert kalnins["success"] and kalnins["error"] < 1e-3


def test_a_process_that_dies_is_a_row_and_the_missing_reference_is_explained(monkeypatch):
    def dying(request_path, result_path):
        return [sys.executable, "-c", "import sys; sys.stderr.write('out of luck\\n'); sys.exit(3)"]

    monkeypatch.setattr(comparison, "_worker_command", dying)
    frame = casbvp.compare(casbvp.load("table4-set1-fdv"), ("newton", "ipopt"), segments=20)
    assert list(frame["status"]) == ["crashed", "crashed"]
    assert "exited with code 3" in frame["message"].iloc[0] and "out of luck" in frame["message"].iloc[0]
    assert frame["error"].isna().all()
    reference = frame.attrs["reference"]
    assert not reference["success"] and "did not solve" in reference["message"]


def test_a_failed_reference_gives_nan_errors_and_says_why():
    bvp = casbvp.load("divergence-2dof")
    failed = casbvp.solve(bvp, segments=1, throw=False, fallback=None)
    frame = casbvp.compare(bvp, ("kalnins-lestingi",), isolate=False, reference=failed)
    assert frame["success"].all() and frame["error"].isna().all()
    # non_finite or not_converged: decided at rounding level (tests/test_failures.py, ONE_SEGMENT_FAILURES)
    assert not frame.attrs["reference"]["success"] and f"({failed.status.value})" in frame.attrs["reference"]["message"]
    assert "NOT available" in comparison.format_table(frame)


def test_a_bvp_without_a_file_runs_in_process_and_a_changed_one_keeps_its_values():
    model = casbvp.chain(m=[1.0, 1.0], k=[4.0, 4.0], c=[0.1, 0.1])
    bc = casbvp.LinearBC.from_values(model, at_a={"x1": 0.01, "x2": 0.02}, at_b={"v1": 0.1, "v2": 0.0})
    frame = casbvp.compare(casbvp.BVP(model, (0.0, 10.0), bc), ("newton", "kalnins-lestingi"), segments=10)
    assert frame["success"].all() and not frame["isolated"].any() and frame["peak_rss_mb"].isna().all()
    assert any("no problem file" in note for note in frame.attrs["notes"])
    assert (frame["error"] < 1e-4).all()
    # A BVP replaced from a loaded one still runs isolated, with its own parameter values.
    changed = casbvp.load("table4-set1-fdv").replace(params={"alpha[1]": 0.2}, interval=(0.0, 20.0))
    isolated = casbvp.compare(changed, ("newton",), segments=10)
    assert isolated["isolated"].iloc[0] and isolated["success"].iloc[0]
    here = casbvp.solve(changed, segments=10, integrator="rk4", accuracy=frame.attrs["settings"]["accuracy"])
    np.testing.assert_allclose(isolated.attrs["trajectories"].samples["newton"][:, -1], here.y_b, rtol=0, atol=1e-12)


def test_bad_input_is_refused():
    bvp = casbvp.load("table4-set1-fdv")
    with pytest.raises(casbvp.InputError, match=r"unknown method 'bogus'; expected some of: newton, ipopt"):
        casbvp.compare(bvp, ("newton", "bogus"))
    with pytest.raises(casbvp.InputError, match="more than once"):
        casbvp.compare(bvp, ("newton", "newton"))
    with pytest.raises(casbvp.InputError, match="not compared"):
        casbvp.compare(bvp, ("newton",), method_options={"ipopt": {}})
    with pytest.raises(casbvp.InputError, match="may not set throw"):
        casbvp.compare(bvp, ("newton",), method_options={"newton": {"throw": True}})
    with pytest.raises(casbvp.InputError, match="`segments` must be an integer"):
        casbvp.compare(bvp, ("newton",), segments=0)
    with pytest.raises(casbvp.InputError, match=r"method 'newton': unknown option\(s\) \['no_such_option'\]"):
        casbvp.compare(bvp, ("newton",), segments=20, isolate=False, method_options={"newton": {"no_such_option": 1}})
    with pytest.raises(casbvp.InputError, match="unknown integrator"):
        casbvp.compare(bvp, ("newton",), integrator="euler")
    with pytest.raises(casbvp.InputError, match=r"`reference` must give shape \(4, 2001\)"):
        casbvp.compare(bvp, ("newton",), reference=np.zeros((4, 10)))
    with pytest.raises(casbvp.InputError, match="returned by casbvp.compare"):
        plot_comparison(pd.DataFrame({"method": ["newton"]}))


def test_scipy_is_compared_like_the_others_and_each_row_judged_by_its_error():
    if "scipy" not in casbvp.METHODS:
        pytest.skip("method 'scipy' is not registered")
    # Table 4 set i on 20 segments: newton's RK4 held at the default step (h*omega_max = 0.1, 0.0195 s)
    # is 9e-5 off the reference (RK4's error at that step), scipy's collocation held at tolerance 1e-6
    # 1e-5 off, though casbvp's residual check at tol = 1e-9 on scipy's nodes fails.  An accuracy of
    # 3e-5, a factor 3 from either error, is met by scipy and not by newton: the verdict follows the
    # error (left free, each would be tuned to the accuracy and meet it).
    held = {"newton": {"step": 100.0 / 20 / 256}, "scipy": {"scipy_tol": 1e-6}}
    frame = casbvp.compare(casbvp.load("table4-set1-fdv"), ("newton", "scipy"), segments=20, accuracy=3e-5,
                           method_options=held)
    newton, scipy_row = (row for _, row in frame.iterrows())
    assert scipy_row["status"] in {status.value for status in casbvp.Status} and scipy_row["isolated"]
    # newton's own verdict agrees: its held step is too coarse for the accuracy asked.
    assert newton["status"] == "accuracy_not_reached" and 5e-5 < newton["error"] < 2e-4
    assert not newton["meets_accuracy"] and newton["reason"] == f"error {newton['error']:.1e} > accuracy 3e-05"
    assert not scipy_row["success"] and scipy_row["status"] == "residual_above_tol"
    assert scipy_row["error"] < 2e-5 and scipy_row["meets_accuracy"] and scipy_row["reason"] == ""
    assert frame.attrs["settings"]["accuracy"] == 3e-5 and not comparison.all_meet_accuracy(frame)
    summary = comparison.to_json(frame)
    assert summary["all_meet_accuracy"] is False and summary["methods"][1]["meets_accuracy"] is True
    text = comparison.format_table(frame)
    assert "meets_accuracy" in text and "newton: does not meet the accuracy: error" in text


def test_the_reference_is_solved_the_way_solve_would():
    # Van der Pol, mu = 1, over 100 s (Table 1): direct newton does not converge (non_finite), the
    # fallback's continuation does; the CVODES reference starts from what `solve` finds.  The
    # reference is CVODES at 1e-12 on at least the default segments: its own estimated error is far
    # below any accuracy a comparison asks for.
    frame = casbvp.compare(casbvp.load("table1-mu100"), ("kalnins-lestingi",), isolate=False)
    reference = frame.attrs["reference"]
    assert reference["success"] and "continuation" in reference["how"]
    assert reference["error_estimate"] * 10 <= frame.attrs["settings"]["accuracy"] and reference["max_residual"] <= 1e-9
    # kalnins-lestingi has no fallback: from zeros its iterate blows up, and the row says so.
    row = frame.iloc[0]
    assert not row["success"] and not row["meets_accuracy"]
    status = row["status"]
    assert np.isnan(row["error"]) and status == "non_finite"
    assert row["reason"] in (f"no trajectory to measure ({status})", f"its trajectory is not finite ({status})")


# Slow (~8 s idle: a full comparison from a stored guess).  By default the guess path of solve is
# tested in test_cli.py and the comparison itself in test_cli_writes_the_three_files.
@pytest.mark.slow
def test_a_stored_guess_serves_the_rows_and_the_reference(tmp_path):
    # The guess a problem file stores (guess_file) is where `solve` starts, for the rows and for the
    # reference alike: newton then converges directly, without the fallback.
    bvp = casbvp.load("table1-mu100")
    solved = casbvp.solve(bvp, estimate_error=False)
    solved.save(tmp_path / "earlier")
    source = (casbvp.io.problems_dir() / "thesis" / "table1-mu100.toml").read_text()
    problem = tmp_path / "stored.toml"
    problem.write_text(source + '\n[solver]\nguess_file = "earlier/trajectory.csv"\n')
    frame = casbvp.compare(casbvp.load(problem), ("newton",), fallback=None, isolate=False)
    newton, reference = frame.iloc[0], frame.attrs["reference"]
    assert newton["success"] and "fallback" not in newton["message"]
    assert reference["success"] and reference["how"] == "from the solution `solve` finds with the file's settings " \
                                                         "(direct newton)"
    # The reference (CVODES 1e-12) and newton (RK4 at the default step) solve the same BVP: they
    # agree to RK4's error there, which the run's own estimate bounds within a factor 10.
    assert newton["error"] <= 10 * max(newton["error_estimate"], 1e-9)


def test_a_figure_with_every_method_failed_says_so_without_warnings(recwarn):
    bvp = casbvp.load("divergence-2dof")
    frame = casbvp.compare(bvp, ("newton",), segments=1, fallback=None, isolate=False,
                           reference=np.zeros((bvp.n_states, comparison.N_POINTS)))
    assert not frame["success"].any() and not frame["meets_accuracy"].any()
    fig = plot_comparison(frame)
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    # non_finite or not_converged: decided at rounding level (tests/test_failures.py, ONE_SEGMENT_FAILURES)
    assert any(t.startswith("every method failed; nothing to draw:")
               and ("newton (non_finite" in t or "newton (not_converged" in t) for t in texts)
    assert not [w for w in recwarn if "matplotlib" in str(w.filename) or "legend" in str(w.message).lower()]


# -- command line ---------------------------------------------------------------------------------------
def test_cli_writes_the_three_files(tmp_path, capsys):
    out = tmp_path / "cmp"
    # RK4 at the default step is 9e-5 off the reference here: an accuracy of 1e-3 is met.
    code = main(["compare", "table4-set1-fdv", "--methods", "newton,kalnins-lestingi", "--segments", "20",
                 "--accuracy", "1e-3", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert "reference: newton, cvodes" in text and "kalnins-lestingi" in text and "solved" in text
    assert sorted(p.name for p in out.iterdir()) == ["comparison.csv", "comparison.md", "comparison.png"]
    table = pd.read_csv(out / "comparison.csv")
    assert list(table["method"]) == ["newton", "kalnins-lestingi"] and COLUMNS <= set(table.columns)
    assert {"abs_error_x1", "abs_error_v2"} <= set(table.columns) and (table["error"] < 1e-3).all()
    markdown = (out / "comparison.md").read_text()
    assert "| method | success | status |" in markdown and "| --- |" in markdown
    assert "| newton | yes | solved |" in markdown and "meets_accuracy" in markdown
    assert table["meets_accuracy"].all() and (table["reason"].isna() | (table["reason"] == "")).all()
    png = (out / "comparison.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_cli_exit_code_1_when_a_method_does_not_solve(capsys):
    code = main(["compare", "divergence-2dof", "--methods", "newton", "--segments", "1", "--no-fallback", "--json"])
    summary = json.loads(capsys.readouterr().out)  # one JSON object on stdout
    assert code == 1 and summary["all_solved"] is False and summary["all_meet_accuracy"] is False
    # non_finite or not_converged: decided at rounding level (tests/test_failures.py, ONE_SEGMENT_FAILURES)
    assert summary["methods"][0]["status"] in ("non_finite", "not_converged")
    assert summary["reference"]["success"] is True
    assert summary["methods"][0]["meets_accuracy"] is False and summary["methods"][0]["reason"]


def test_cli_accuracy_must_be_a_positive_number(tmp_path, capsys):
    out = tmp_path / "never"
    for value in ("0", "-1e-6", "nan"):
        code = main(["compare", "table4-set1-fdv", f"--accuracy={value}", "--out", str(out)])
        captured = capsys.readouterr()
        assert code == 2 and captured.out == "" and captured.err.count("\n") == 1
        assert "`accuracy` must be a number between 0 and 1" in captured.err
    assert not out.exists()
    with pytest.raises(casbvp.InputError, match="`accuracy` must be a number between 0 and 1"):
        casbvp.compare(casbvp.load("table4-set1-fdv"), ("newton",), accuracy=True)


def test_cli_unknown_method_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    code = main(["compare", "table4-set1-fdv", "--methods", "newton,bogus", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    assert captured.err.count("\n") == 1 and "unknown method 'bogus'" in captured.err
    assert not out.exists()
