"""The command line and the Solution's exports."""

import json

import numpy as np
import pandas as pd
import pytest

import casbvp
from casbvp.cli import main

JSON_KEYS = {"success", "status", "message", "method", "y_a", "y_b", "max_residual", "iterations", "wall_time",
             "conditioning"}


def test_solve_json(capsys):
    code = main(["solve", "table4-set1-fdv", "--json", "--segments", "40"])
    out = capsys.readouterr().out
    summary = json.loads(out)  # exactly one JSON object on stdout
    assert code == 0
    assert JSON_KEYS <= set(summary)
    assert summary["success"] is True and summary["status"] == "solved"
    assert set(summary["y_a"]) == {"x1", "v1", "x2", "v2"}
    assert summary["y_a"]["x1"] == pytest.approx(0.01, abs=1e-12)
    assert summary["y_b"]["v2"] == pytest.approx(-0.8557, abs=1e-12)
    assert summary["max_residual"] <= 1e-9
    assert summary["segments"] == 40


def test_solve_uses_compiled_code_by_default_and_not_with_no_jit(capsys):
    # By default the flow map of a small model is compiled (or loaded from the cache): the same
    # numbers as CasADi's virtual machine, which --no-jit keeps to.
    summaries = {}
    for flags in ([], ["--no-jit"]):
        assert main(["solve", "table4-set1-fdv", "--json", "--segments", "40", "--accuracy", "1e-6", *flags]) == 0
        summaries[tuple(flags)] = json.loads(capsys.readouterr().out)
    default, plain = summaries[()], summaries[("--no-jit",)]
    assert default["stats"]["jit"] and not plain["stats"]["jit"] and not default["stats"]["notes"]
    assert default["status"] == plain["status"] == "solved"
    # rounding of the flow map moved by the conditioning (see test_jit_gives_the_same_answer_and_is_cached)
    for name, value in plain["y_a"].items():
        assert default["y_a"][name] == pytest.approx(value, rel=0, abs=1e-13)


def test_not_solved_exits_1(capsys):
    code = main(["solve", "divergence-2dof", "--segments", "1", "--json", "--no-fallback"])
    summary = json.loads(capsys.readouterr().out)
    # non_finite or not_converged: decided at rounding level (tests/test_failures.py, ONE_SEGMENT_FAILURES)
    assert code == 1 and summary["success"] is False and summary["status"] in ("non_finite", "not_converged")


def test_flags_override_the_file(capsys):
    main(["solve", "table4-set1-fdv", "--json", "--method", "ipopt", "--integrator", "cvodes", "--segments", "20",
          "--rtol", "1e-10", "--atol", "1e-10", "--accuracy", "1e-6"])
    summary = json.loads(capsys.readouterr().out)
    assert summary["method"] == "ipopt" and summary["stats"]["integrator"] == "cvodes"
    # CVODES at the 1e-10 given is kept; it meets the 1e-6 asked.
    assert summary["stats"]["rtol"] == 1e-10 and summary["success"] and summary["accuracy"] == 1e-6


def test_out_writes_csv_png_json(tmp_path, capsys):
    out = tmp_path / "result"
    assert main(["solve", "table4-set1-fdv", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "solved" in text and "x1" in text
    names = sorted(p.name for p in out.iterdir())
    assert names == ["phase.png", "summary.json", "trajectory.csv", "xt.png"]
    frame = pd.read_csv(out / "trajectory.csv")
    assert list(frame.columns) == ["t", "x1", "v1", "x2", "v2"]
    assert frame["t"].iloc[0] == 0.0 and frame["t"].iloc[-1] == 100.0
    assert frame["x1"].iloc[0] == pytest.approx(0.01, abs=1e-12)
    assert json.loads((out / "summary.json").read_text())["success"] is True
    for png in ("xt.png", "phase.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (out / png).stat().st_size > 20_000


def test_simulate_and_list(capsys):
    assert main(["simulate", "table4-set1-fdv", "--json", "--y0", "0.01,0.7,0.02,0.8"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["method"] == "simulate" and summary["y_a"]["v1"] == 0.7
    assert main(["list"]) == 0
    listing = capsys.readouterr().out
    assert "thesis/table4-set1-fdv" in listing and "reference/divergence-2dof" in listing


def test_dataframe_and_dense_evaluation_agree():
    sol = casbvp.solve(casbvp.load("table4-set1-fdv"), segments=40)
    t = np.array([0.0, 1.234, 50.0, 100.0])
    frame = sol.to_dataframe(t)
    np.testing.assert_array_equal(frame[["x1", "v1", "x2", "v2"]].to_numpy().T, sol(t))
    assert sol(t).shape == (4, 4)
    with pytest.raises(casbvp.InputError, match=r"times must lie in \[0, 100\]"):
        sol([-1.0])


def test_file_method_options_serve_their_method(tmp_path, capsys):
    text = (casbvp.io.resolve("table4-set1-fdv").read_text()
            + '\n[solver]\nobjective = "least-squares"\nsegments = 20\n').replace('[solver]\nmethod = "newton"\nintegrator = "rk4"\n', "")
    path = tmp_path / "lsq.toml"
    path.write_text(text)
    assert main(["solve", str(path), "--json", "--method", "newton"]) == 0  # IPOPT's key is not newton's
    capsys.readouterr()
    assert main(["solve", str(path), "--json", "--method", "ipopt"]) == 0
    assert json.loads(capsys.readouterr().out)["stats"]["backend"]["objective"] == "least-squares"


def test_solve_falls_back_unless_told_not_to(capsys):
    assert main(["solve", "divergence-2dof", "--segments", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["success"] and summary["stats"]["fallback"][1]["step"] == "more segments"
    assert summary["segments"] == 70  # the default count from the linearization (more than 4 x 1)
    assert summary["log10_growth"] is not None


def test_periodic_command(tmp_path, capsys):
    out = tmp_path / "orbit"
    assert main(["periodic", "van-der-pol", "--json", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["period"] == pytest.approx(6.6632868593231, rel=1e-10)
    assert summary["amplitude"]["x"] == pytest.approx(2.00861986087484, rel=1e-9)
    assert summary["stability"] == "stable"
    assert abs(summary["liouville"]["difference"]) < 1e-9
    assert sorted(p.name for p in out.iterdir()) == ["multipliers.png", "phase.png", "summary.json", "trajectory.csv",
                                                     "xt.png"]
    trajectory = pd.read_csv(out / "trajectory.csv")
    assert trajectory["t"].iloc[-1] == pytest.approx(summary["period"])


def test_periodic_command_bad_input_and_nothing_found(capsys):
    assert main(["periodic", "van-der-pol", "--phase", "v"]) == 2
    assert "--phase must be" in capsys.readouterr().err
    assert main(["periodic", "van-der-pol", "--param", "nu=2"]) == 2
    assert "unknown parameter 'nu'" in capsys.readouterr().err
    assert main(["periodic", "van-der-pol", "--param", "mu=-0.5"]) == 1
    assert "no periodic orbit found" in capsys.readouterr().err


def test_stability_command(capsys):
    assert main(["stability", "hopf-2dof", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["verdict"] == "unstable" and summary["max_real_part"] > 0
    assert main(["stability", "hopf-2dof", "--param", "beta[1]=0.0"]) == 0
    assert "stable: largest real part" in capsys.readouterr().out


def test_continue_command_with_hopf(tmp_path, capsys):
    out = tmp_path / "branch"
    code = main(["continue", "hopf-2dof", "--param", "beta[1]", "--from", "0", "--to", "0.3", "--of", "equilibrium", "--follow-hopf",
                 "--out", str(out), "--json", "-q"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["kind"] == ["equilibrium", "periodic"] and summary["reached"] == [True, True]
    hopf = [e for e in summary["events"][0] if e["kind"] == "hopf"]
    assert hopf[0]["beta[1]"] == pytest.approx(0.0690769556, abs=1e-9)
    for name in ("branch.csv", "events.json", "bifurcation.png", "periodic/branch.csv"):
        assert (out / name).exists()
    # Resuming an arrived branch adds nothing and keeps its events.
    rows = len(pd.read_csv(out / "branch.csv"))
    assert main(["continue", "hopf-2dof", "--param", "beta[1]", "--from", "0", "--to", "0.3", "--of", "equilibrium",
                 "--out", str(out), "--resume", "--json", "-q"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert len(pd.read_csv(out / "branch.csv")) == rows
    assert [e["kind"] for e in again["events"][0]] == ["hopf", "target"]
    for flags, message in ((["--ds", "0"], "--ds must be a positive number"),
                           (["--max-steps", "0"], "--max-steps must be a positive integer"),
                           (["--resume"], "--resume needs --out")):
        assert main(["continue", "hopf-2dof", "--param", "beta[1]", "--to", "0.3", *flags]) == 2
        assert message in capsys.readouterr().err


def test_continue_command_bvp_and_exit_codes(capsys):
    assert main(["continue", "table10-set1-comb3-a", "--param", "homotopy:bc", "--to", "1", "--natural", "-q"]) == 1
    assert "natural continuation cannot pass a fold" in capsys.readouterr().out
    assert main(["continue", "van-der-pol", "--param", "mu", "--to", "2", "--of", "bvp"]) == 2
    assert "needs [interval] and [bc]" in capsys.readouterr().err


# Slow (~60 s: 107 points over 100 s, each to the accuracy).  By default arclength passes the folds of
# the same problem over 40 s in test_continuation.py::test_arclength_passes_the_folds_and_the_bvp_is_then_solved.
@pytest.mark.slow
def test_continue_command_bvp_passes_the_folds(capsys):
    assert main(["continue", "table10-set1-comb3-a", "--param", "homotopy:bc", "--to", "1", "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["stop"] == ["target reached"]
    assert sum(1 for e in summary["events"][0] if e["kind"] == "fold") >= 2


def test_continue_command_curve_over_a_sweep_map_and_labels(tmp_path, capsys):
    # The Brusselator's rest state, its Hopf point, and the Hopf curve B = 1 + A² drawn over the map
    # of a sweep of the same plane.
    sweep = tmp_path / "map.parquet"
    assert main(["sweep", "brusselator", "--param", "A=0.5:1.5:6", "--param", "B=1:3:6", "--out", str(sweep),
                 "--workers", "1"]) == 0
    capsys.readouterr()
    out = tmp_path / "boundary"
    code = main(["continue", "brusselator", "--param", "B", "--to", "3", "--at", "2.5", "--curve", "hopf",
                 "--along", "A", "--along-to", "1.5", "--map", str(sweep), "--out", str(out), "--json", "-q"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["kind"] == ["equilibrium", "hopf_curve"]
    curve = pd.read_csv(out / "curve" / "branch.csv")
    np.testing.assert_allclose(curve["B"], 1 + curve["A"] ** 2, atol=1e-8)
    branch = pd.read_csv(out / "branch.csv")
    assert (branch["label"] == 2.5).sum() == 1
    assert (out / "boundary.png").stat().st_size > 10_000
    for flags, message in ((["--curve", "hopf"], "--curve needs --along and --along-to"),
                           (["--curve", "hopf", "--along", "B", "--along-to", "2"], "another parameter than --param"),
                           (["--curve", "hopf", "--along", "C", "--along-to", "2"], "unknown parameter 'C' for --along"),
                           (["--switch", "period_doubling"], "goes with --of periodic"),
                           (["--switch", "branch_point"], "the branch has no branch point"),
                           (["--accuracy", "0"], "`accuracy` must be a number between 0 and 1"),
                           (["--map", str(sweep)], "--map draws a --curve")):
        assert main(["continue", "brusselator", "--param", "B", "--to", "3", "-q", *flags]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1


def test_continue_command_forced_response(tmp_path, capsys):
    # The forced Duffing response keeps the forcing period 2π/ω and passes both folds.
    out = tmp_path / "response"
    code = main(["continue", "duffing-forced", "--of", "periodic", "--param", "omega", "--to", "2.5", "--out", str(out),
                 "--json", "-q"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["stop"] == ["target reached"]
    folds = [e["omega"] for e in summary["events"][0] if e["kind"] == "fold"]
    assert folds == [pytest.approx(2.2119353, abs=1e-6), pytest.approx(1.4386701, abs=1e-6)]
    branch = pd.read_csv(out / "branch.csv")
    np.testing.assert_allclose(branch["period"], 2 * np.pi / branch["omega"], rtol=1e-13)
    assert (out / "bifurcation.png").exists()
    assert main(["periodic", "duffing-forced", "--phase", "integral"]) == 2
    assert "--phase does not apply" in capsys.readouterr().err


def test_bundled_problem_names_are_unique_by_file_name():
    # `casbvp solve NAME` resolves a bare file name across folders: two files of one name would
    # make both unreachable by it.
    from casbvp.io import bundled_problems

    stems = [name.split("/")[-1] for name in bundled_problems()]
    assert len(stems) == len(set(stems)), sorted(s for s in stems if stems.count(s) > 1)


# -- the command line says what it does (issue 13, item 5) ---------------------------------------
def test_abbreviated_flags_are_refused(capsys):
    from casbvp.cli import _parser

    parser = _parser()
    assert not parser.allow_abbrev and all(not sub.allow_abbrev for sub in parser.commands.values())
    with pytest.raises(SystemExit) as exit_:
        main(["solve", "table4-set1-fdv", "--seg", "40", "--json"])
    assert exit_.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.strip().splitlines() == [
        "casbvp: error: unrecognized arguments: --seg 40 (abbreviated flags are not accepted: did you mean --segments?)"]


def test_fallback_says_it_changed_the_segments(capsys):
    assert main(["solve", "divergence-2dof", "--segments", "1", "--json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    changed = summary["stats"]["settings_changed"]["segments"]
    assert changed == {"requested": 1, "direct": 1, "used": summary["segments"]} and summary["segments"] > 1
    notes = [line for line in captured.err.splitlines() if line.startswith("casbvp: note:")]
    assert notes == [notes[0]] and f"segments {summary['segments']} instead of the 1 asked for" in notes[0]
    # A direct solve changes nothing and says nothing.
    assert main(["solve", "table4-set1-fdv", "--segments", "40", "--json"]) == 0
    captured = capsys.readouterr()
    assert "settings_changed" not in json.loads(captured.out)["stats"] and "note:" not in captured.err


def test_guess_takes_a_trajectory_file(tmp_path, capsys):
    out = tmp_path / "first"
    assert main(["solve", "divergence-2dof", "--no-fallback", "--out", str(out), "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    # From its own (sampled) trajectory Newton needs fewer iterations than from zeros (4 on this
    # nonlinear chain), and lands on the same verified solution.
    assert main(["solve", "divergence-2dof", "--json", "--no-fallback", "--guess", str(out / "trajectory.csv")]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["success"] and again["iterations"] < first["iterations"]
    for name, value in first["y_a"].items():
        assert again["y_a"][name] == pytest.approx(value, rel=1e-7, abs=1e-9)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x1\n0,1\n100,2\n")
    assert main(["solve", "divergence-2dof", "--guess", str(bad)]) == 2
    assert capsys.readouterr().err.strip() == (f"casbvp: error: --guess {str(bad)!r} lacks column(s) "
                                               "['v1', 'x2', 'v2']; expected t and x1, v1, x2, v2")


def test_help_texts(capsys):
    for command, flag, text in (("solve", "-v, --verbose", "print Newton's iteration log and each fallback step"),
                                ("solve", "--step STEP", "fixed step in s (rk4, rk8, collocation)"),
                                ("periodic", "-v, --verbose", "print Newton's iteration log"),
                                ("control", "-v, --verbose", "print IPOPT's iteration log")):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        help_text = " ".join(capsys.readouterr().out.split())  # argparse wraps to the terminal's width
        options = help_text[help_text.index("options:"):]  # past the usage line, which names flags too
        entry = options[options.index(flag) + len(flag):]
        assert entry.startswith(f" {text}"), (command, flag, entry[:80])


def test_simulate_prints_what_an_ivp_has(capsys):
    assert main(["simulate", "table4-set1-fdv", "--y0", "0.01,0.7,0.02,0.8", "--segments", "50"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert not any("iterations" in line or "conditioning" in line for line in lines)
    assert lines[2].startswith("  segments 50, rk4 step ") and "wall time" in lines[2]
    assert lines[3].split() == ["state", "y(0", "s)", "y(100", "s)"]


def test_a_singular_expression_names_file_equation_and_cause(tmp_path, capsys):
    path = tmp_path / "typo.toml"
    path.write_text('[model]\nkind = "ode"\nstates = ["x1", "v1"]\n[model.rhs]\nx1 = "v1"\n'
                    'v1 = "50*x1** - 0.5*v1"\n[interval]\na = 0.0\nb = 1.0\n[bc.a]\nx1 = 0.1\n[bc.b]\nx1 = 0.2\n')
    for command in ("solve", "simulate"):
        assert main([command, str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1
        assert err[0].startswith(f"casbvp: error: in {path}, the equation of v1 (`50*x1** - 0.5*v1`): its Jacobian "
                                 "at y = 0 is not finite")
        # Python's grammar reads `x1** - 0.5*v1` as x1 ** (-0.5), times v1: the message shows that.
        assert "likely cause: `x1 ** (-0.5)` (a power of a state with exponent -0.5" in err[0]
