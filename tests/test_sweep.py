"""Sweeps: the grid syntax, the same results locally and on a real Dask LocalCluster, nothing lost
when a sweep is killed, stability boundaries against the eigenvalue crossing computed directly,
and the classes of the other kinds of sweep."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import brentq

import casbvp
from casbvp.sweep import sweep_summary, grid_points, parse_param, plot_map, sweep


def test_grid_syntax():
    axis = parse_param("k[1]=10:1000:3")
    assert axis.name == "k[1]" and axis.values == (10.0, 505.0, 1000.0)
    assert parse_param("beta[1]=log:0.01:1:3").values == pytest.approx((0.01, 0.1, 1.0))
    assert parse_param("mu=0.5,1,2").values == (0.5, 1.0, 2.0)
    frame = grid_points([parse_param("a=0:1:2"), parse_param("b=5,6,7")])
    assert list(frame["point"]) == list(range(6)) and list(frame["b"][:3]) == [5.0, 6.0, 7.0]
    lhs = grid_points([parse_param("a=0:1", lhs=True), parse_param("b=log:1:100", lhs=True)], lhs=10, seed=1)
    assert len(lhs) == 10 and lhs["a"].between(0, 1).all() and lhs["b"].between(1, 100).all()
    # A Latin hypercube puts exactly one point in each of the 10 strata of every axis.
    assert sorted(np.floor(lhs["a"] * 10).astype(int)) == list(range(10))
    for bad, message in (("k[1]", "NAME=SPEC"), ("k=1:2", "expected lo:hi:n"), ("k=1:2:0", "positive integer"),
                         ("k=log:-1:2:3", "positive ends"), ("k=1,1", "listed twice")):
        with pytest.raises(casbvp.InputError, match=message):
            parse_param(bad)


def _chain_crossing(system, fixed: dict, name: str, lo: float, hi: float) -> float:
    model = system.model

    def top(value):
        p = model.param_values({**system.params, **fixed, name: value})
        return float(np.max(np.linalg.eigvals(model.jacobian(0.0, np.zeros(model.n_states), p)).real))

    return brentq(top, lo, hi, xtol=1e-14)


@pytest.mark.parametrize("problem, x, y", [("table16-set3-comb1", "c[1]", "beta[1]"),
                                           ("table10-set1-comb4-d", "c[2]", "beta[2]")])
def test_stability_boundary_matches_the_eigenvalue_crossing(problem, x, y):
    xs = np.linspace(0.7, 2.0, 11) if problem.startswith("table16") else np.linspace(20.0, 40.0, 11)
    ys = np.linspace(0.0, 1.0, 201) if problem.startswith("table16") else np.linspace(0.0, 60.0, 241)
    frame = sweep(problem, {x: xs, y: ys}, progress=False, workers=1)
    system = casbvp.load_system(problem)
    dy = ys[1] - ys[0]
    checked = 0
    for value in xs[::3]:
        column = frame[np.isclose(frame[x], value)].sort_values(y)
        flips = np.nonzero(np.diff(np.sign(column["max_real_eig"].to_numpy())))[0]
        if flips.size == 0:
            continue
        j = flips[0]
        crossing = _chain_crossing(system, {x: value}, y, column[y].iloc[j], column[y].iloc[j + 1])
        # The map's boundary lies between the two grid points around the crossing.
        assert column[y].iloc[j] <= crossing <= column[y].iloc[j + 1] + 1e-12
        assert crossing - column[y].iloc[j] <= dy
        checked += 1
    assert checked >= 2
    assert set(frame["stability"]) <= {"stable", "unstable", "marginal"}


# Slow (~14 s idle: a Dask LocalCluster's start).  By default Dask's local workers run in
# test_sweep_robustness.py::test_workers_end_when_the_sweep_is_killed, and the local pool here.
@pytest.mark.slow
def test_local_and_dask_give_the_same_results():
    grid = ["c[1]=0:1:30", "beta[1]=0:1:30"]
    local = sweep("table16-set3-comb1", grid, progress=False, workers=1, chunk_size=100)
    pool = sweep("table16-set3-comb1", grid, progress=False, workers=2, chunk_size=100)
    dask = sweep("table16-set3-comb1", grid, progress=False, scheduler="local:2", chunk_size=100)
    for other in (pool, dask):
        assert list(other["stability"]) == list(local["stability"])
        np.testing.assert_allclose(other["max_real_eig"], local["max_real_eig"], rtol=0, atol=1e-9)
    bvp_grid = ["k[1]=80:120:4"]
    # RK4 (fixed by the file) to 1e-8 over 100 s takes about a second a point: 1e-6 is enough here.
    bvp_local = sweep("table4-set1-fdv", bvp_grid, "bvp", progress=False, workers=1, chunk_size=1, accuracy=1e-6)
    bvp_dask = sweep("table4-set1-fdv", bvp_grid, "bvp", progress=False, scheduler="local:2", chunk_size=1,
                     accuracy=1e-6)
    assert (bvp_local["stability"] == "solved").all() and list(bvp_dask["stability"]) == list(bvp_local["stability"])
    np.testing.assert_allclose(bvp_dask["v1(a)"], bvp_local["v1(a)"], rtol=1e-9, atol=1e-12)


# Slow (~12 s idle: a sweep killed midway and resumed).  By default --resume finishes a sweep a full
# disk stopped in test_sweep_robustness.py::test_a_full_disk_while_writing_results_keeps_the_complete_chunks.
@pytest.mark.slow
def test_a_killed_sweep_resumes_with_every_point_once(tmp_path):
    out = tmp_path / "killed.parquet"
    command = [sys.executable, "-m", "casbvp.cli", "sweep", "table4-set1-fdv", "--what", "bvp", "--param",
               "k[1]=80:120:12", "--chunk-size", "1", "--workers", "1", "--accuracy", "1e-5", "--out", str(out), "-q"]
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("part-*.parquet"))) < 3:
        time.sleep(0.05)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    parts = len(list(out.glob("part-*.parquet")))
    assert 3 <= parts < 12, parts  # killed midway
    resumed = subprocess.run(command + ["--resume", "--json"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    summary = json.loads(resumed.stdout)
    frame = pd.read_parquet(out)
    assert sorted(frame["point"]) == list(range(12)) and summary["points"] == 12
    assert (frame["stability"] == "solved").all()
    # The same sweep run whole gives the same values: nothing depends on where it was interrupted.
    whole = sweep("table4-set1-fdv", ["k[1]=80:120:12"], "bvp", progress=False, workers=1, chunk_size=1,
                  accuracy=1e-5)
    np.testing.assert_allclose(frame.sort_values("point")["v1(a)"], whole["v1(a)"], rtol=1e-9)


def test_resume_refuses_another_sweep(tmp_path):
    out = tmp_path / "s.parquet"
    sweep("table16-set3-comb1", ["c[1]=0:1:5"], out=out, progress=False, workers=1)
    with pytest.raises(casbvp.InputError, match="already holds a sweep"):
        sweep("table16-set3-comb1", ["c[1]=0:1:5"], out=out, progress=False, workers=1)
    with pytest.raises(casbvp.InputError, match="holds another sweep \\(different points, grid"):
        sweep("table16-set3-comb1", ["c[1]=0:1:6"], out=out, resume=True, progress=False, workers=1)


def test_periodic_and_simulate_sweeps_classify_like_direct_computations():
    frame = sweep("hopf-2dof", {"beta[1]": [0.03, 0.15, 0.25]}, "periodic", progress=False, workers=1)
    assert list(frame["stability"]) == ["no_cycle", "stable_cycle", "stable_cycle"]
    assert "decays" in frame["message"].iloc[0]
    direct = casbvp.periodic(casbvp.load_system("hopf-2dof").model, params={"beta[1]": 0.25},
                             guess=[0.1, 0.0, 0.1, 0.0])
    assert frame["amplitude_x1"].iloc[2] == pytest.approx(direct.amplitude["x1"], rel=1e-6)
    assert frame["period"].iloc[2] == pytest.approx(direct.period, rel=1e-8)
    # Table 16's chain grows slowly (e^0.9 over 100 s: "bounded" by the tenfold rule), decays with a
    # strong damper on mass 1, and diverges when alpha[1] outweighs the spring.
    damped = sweep("table16-set3-comb1", {"c[1]": [0.03, 5.0]}, "simulate", progress=False, workers=1)
    assert list(damped["stability"]) == ["bounded", "decays"]
    diverging = sweep("table16-set3-comb1", {"alpha[1]": [300.0]}, "simulate", progress=False, workers=1)
    assert list(diverging["stability"]) == ["grows"]


def _no_equilibrium_model():
    # x' = p + x + x^2 has equilibria only for p <= 1/4; from the origin Newton finds the right one.
    return casbvp.Model(["x"], {"x": "p + x + x^2"}, {"p": 0.0})


def test_a_failing_point_is_recorded_and_the_sweep_goes_on():
    frame = sweep(f"{__name__}:_no_equilibrium_model", {"p": [-2.0, 1.0, -0.75]}, progress=False, workers=1)
    assert list(frame["status"]) == ["ok", "no_equilibrium", "ok"]
    assert list(frame["stability"]) == ["unstable", "failed", "unstable"]
    # Equilibria x = 1 (p = -2) and x = 0.5 (p = -0.75), where f' = 1 + 2x.
    np.testing.assert_allclose(frame["max_real_eig"].to_numpy()[[0, 2]], [3.0, 2.0], rtol=1e-12)
    assert "no equilibrium" in frame["message"].iloc[1]


def test_sweep_bad_input():
    with pytest.raises(casbvp.InputError, match="unknown parameter\\(s\\) \\['q\\[1\\]'\\]"):
        sweep("table16-set3-comb1", ["q[1]=0:1:3"], progress=False)
    with pytest.raises(casbvp.InputError, match="--what bvp needs a problem file with \\[interval\\] and \\[bc\\]"):
        sweep("van-der-pol", ["mu=1:2:2"], "bvp", progress=False)
    with pytest.raises(casbvp.InputError, match="unknown --what"):
        sweep("van-der-pol", ["mu=1:2:2"], "eigen", progress=False)
    with pytest.raises(casbvp.InputError, match="--scheduler must be local:N"):
        sweep("van-der-pol", ["mu=1:2:2"], scheduler="localhost-ish", progress=False)


def test_figures_and_summary(tmp_path):
    frame = sweep("table16-set3-comb1", ["c[1]=0:1:21", "beta[1]=0:1:21"], progress=False, workers=1)
    plot_map(frame, tmp_path / "map.png")
    assert (tmp_path / "map.png").stat().st_size > 10_000
    summary = sweep_summary(frame)
    assert summary["points"].sum() == len(frame) == 441
    line = sweep("hopf-2dof", {"beta[1]": [0.1, 0.2]}, "periodic", progress=False, workers=1)
    plot_map(line, tmp_path / "line.png")
    assert (tmp_path / "line.png").exists()


def test_cli_sweep_writes_results_map_and_summary(tmp_path, capsys):
    from casbvp.cli import main

    out = tmp_path / "t16.parquet"
    code = main(["sweep", "table16-set3-comb1", "--param", "c[1]=0:1:11", "--param", "beta[1]=0:1:11",
                 "--out", str(out), "--json", "-q"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["points"] == 121 and sum(summary["classes"].values()) == 121
    for key in ("summary", "summary_csv", "map"):
        assert Path(summary["files"][key]).exists()
    assert main(["sweep", "table16-set3-comb1", "--param", "c[1]=0:1", "--out", str(tmp_path / "x.parquet")]) == 2
    assert "expected lo:hi:n" in capsys.readouterr().err


def test_chunks_share_one_schema_on_disk(tmp_path):
    # The first chunk has no limit cycle (no amplitude); the dataset must still have the column.
    out = tmp_path / "cycles.parquet"
    frame = sweep("hopf-2dof", {"beta[1]": [0.03, 0.25]}, "periodic", out=out, chunk_size=1, progress=False, workers=1)
    on_disk = pd.read_parquet(out).sort_values("point")
    assert list(on_disk.columns) == list(frame.columns)
    assert np.isnan(on_disk["amplitude_x1"].iloc[0]) and on_disk["amplitude_x1"].iloc[1] > 0.5
