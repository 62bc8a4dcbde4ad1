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


def test_not_solved_exits_1(capsys):
    code = main(["solve", "divergence-2dof", "--segments", "1", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 1 and summary["success"] is False and summary["status"] == "non_finite"


def test_flags_override_the_file(capsys):
    main(["solve", "table4-set1-fdv", "--json", "--method", "ipopt", "--integrator", "cvodes", "--segments", "20",
          "--rtol", "1e-10", "--atol", "1e-10"])
    summary = json.loads(capsys.readouterr().out)
    assert summary["method"] == "ipopt" and summary["stats"]["integrator"] == "cvodes"
    assert summary["stats"]["rtol"] == 1e-10 and summary["success"]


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
