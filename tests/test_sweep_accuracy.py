"""Sweeps meet the accuracy like solve and periodic do: every point called solved is within the
accuracy of the exact solution, a point where the problem has none is never solved, an orbit's
period is to the accuracy, and the step a point ended on is the next point's first try."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import casbvp
from casbvp.sweep import sweep


def _harmonic(integrator=None):
    # y'' = -k y, y(0) = 0, y(1) = 1: y = sin(√k t) / sin(√k), v(0) = √k / sin(√k).
    model = casbvp.Model(["y", "v"], {"y": "v", "v": "-k*y"}, {"k": 1.0})
    return casbvp.BVP(model, (0.0, 1.0), casbvp.LinearBC.from_values(model, {"y": 0.0}, {"y": 1.0}),
                      solver_options={"integrator": integrator} if integrator else {})


def _harmonic_rk4():
    # RK4's default step (h·ω = 0.1) leaves an error of about 1e-6 here: refined to the accuracy.
    return _harmonic("rk4")


def _resonant(integrator=None):
    # y'' = -k² y, y(0) = 0, y(π) = 1: y = sin(k t) / sin(kπ); at k = 1 every solution B sin t has
    # y(π) = 0, so there is none.
    model = casbvp.Model(["y", "v"], {"y": "v", "v": "-k^2*y"}, {"k": 1.0})
    bc = casbvp.LinearBC.from_values(model, {"y": 0.0}, {"y": 1.0})
    return casbvp.BVP(model, (0.0, math.pi), bc, solver_options={"integrator": integrator} if integrator else {})


def _resonant_rk4():
    return _resonant("rk4")


def _true_error(frame, exact_va):
    # |v| is largest at t = 0 on both intervals (√k ≤ 2 < π; |cos(k t)| ≤ 1): the error of v(a)
    # relative to it is the project's relative error of that state there.
    return np.abs(frame["v(a)"].to_numpy() - exact_va) / np.abs(exact_va)


@pytest.mark.parametrize("builder", ["_harmonic", "_harmonic_rk4"])
def test_every_solved_point_is_within_the_accuracy_of_the_exact_solution(builder):
    accuracy = 1e-8
    k = np.linspace(1.0, 4.0, 7)
    frame = sweep(f"{__name__}:{builder}", {"k": k}, "bvp", progress=False, workers=1, chunk_size=7)
    assert (frame["stability"] == "solved").all() and (frame["status"] == "solved").all()
    true = _true_error(frame, np.sqrt(k) / np.sin(np.sqrt(k)))
    assert np.all(true <= accuracy), true
    # The reported estimate is the error's, not a bound far below it (as in docs/accuracy.md).
    assert np.all(frame["error_estimate"] <= 0.5 * accuracy) and np.all(frame["error_estimate"] >= true / 3)
    assert frame.attrs["accuracy"] == accuracy


def test_a_point_without_a_solution_is_never_solved():
    # rk8 by default at 1e-8; rk4's discrete equations have a solution at k = 1 (v(a) ~ 4e5).
    k = np.array([0.5, 0.75, 0.9, 1.0, 1.1, 1.25, 1.5])
    for builder in ("_resonant", "_resonant_rk4"):
        frame = sweep(f"{__name__}:{builder}", {"k": k}, "bvp", progress=False, workers=1, chunk_size=7)
        at_one = frame[frame["k"] == 1.0].iloc[0]
        assert at_one["stability"] != "solved" and at_one["status"] != "solved", builder
        assert not at_one["error_estimate"] <= 1e-8 and at_one["message"]
        others = frame[frame["k"] != 1.0]
        assert (others["stability"] == "solved").all(), (builder, list(frame["stability"]))
        true = _true_error(others, others["k"].to_numpy() / np.sin(np.pi * others["k"].to_numpy()))
        assert np.all(true <= 1e-8), (builder, true)


def test_the_step_a_point_ended_on_is_the_next_ones_first_try():
    frame = sweep(f"{__name__}:_harmonic", {"k": np.linspace(1.0, 1.3, 4)}, "bvp", accuracy=1e-10,
                  progress=False, workers=1, chunk_size=4)
    assert (frame["stability"] == "solved").all()
    assert frame["start"].iloc[0] == "cold"  # the chunk's first point has no neighbour
    reused = np.nonzero((frame["start"] == "previous_step").to_numpy())[0]
    assert reused.size >= 1
    for i in reused:  # solved at once at the previous point's step: one solve, the same step
        assert frame["solves"].iloc[i] == 1 and frame["step"].iloc[i] == pytest.approx(frame["step"].iloc[i - 1],
                                                                                       rel=1e-12)
    assert frame.attrs["solves"] == frame["solves"].sum()
    assert sum(frame.attrs["starts"].values()) == len(frame)
    true = _true_error(frame, np.sqrt(frame["k"]) / np.sin(np.sqrt(frame["k"])))
    assert np.all(true <= 1e-10)


# Slow (~8 s).  By default periodic sweep points are checked against direct computations by
# test_sweep.py::test_periodic_and_simulate_sweeps_classify_like_direct_computations.
@pytest.mark.slow
def test_periodic_points_meet_the_accuracy():
    accuracy = 1e-9
    frame = sweep("hopf-2dof", {"beta[1]": [0.15, 0.25]}, "periodic", accuracy=accuracy, progress=False, workers=1)
    assert list(frame["stability"]) == ["stable_cycle", "stable_cycle"]
    assert np.all(frame["period_error"] <= accuracy) and np.all(frame["worst_amplitude_error"] <= accuracy)
    model = casbvp.load_system("hopf-2dof").model
    for _, row in frame.iterrows():
        # The same orbit to a hundred times the accuracy: the sweep's period is within its own.
        tight = casbvp.periodic(model, params={"beta[1]": row["beta[1]"]}, guess=[0.1, 0.0, 0.1, 0.0],
                                accuracy=accuracy / 100)
        assert abs(row["period"] - tight.period) <= accuracy * (1 + tight.period)
        assert abs(row["amplitude_x1"] - tight.amplitude["x1"]) <= accuracy * tight.amplitude["x1"]


def _hopf_with_a_fixed_coarse_step():
    system = casbvp.load_system("hopf-2dof")
    system.periodic = {**system.periodic, "integrator": "rk4", "step": 0.5}
    return system


def test_an_orbit_short_of_the_accuracy_is_not_classified():
    frame = sweep(f"{__name__}:_hopf_with_a_fixed_coarse_step", {"beta[1]": [0.2, 0.25]}, "periodic",
                  progress=False, workers=1)
    assert list(frame["stability"]) == ["accuracy_not_reached"] * 2
    assert (frame["status"] == "accuracy_not_reached").all() and frame["period"].isna().all()
    assert frame["message"].str.contains("fixed by the caller").all()
    assert (frame["error_estimate"] > 0.5e-8).all()


def test_accuracy_from_the_file_the_flag_and_bad_input(tmp_path, capsys):
    from casbvp.cli import main

    path = tmp_path / "harmonic.toml"
    path.write_text('[model]\nkind = "ode"\nstates = ["y", "v"]\nrhs = { y = "v", v = "-k*y" }\n[params]\nk = 2.0\n'
                    '[interval]\na = 0.0\nb = 1.0\n[bc.a]\ny = 0.0\n[bc.b]\ny = 1.0\n[solver]\naccuracy = 1e-5\n')
    frame = sweep(path, {"k": [1.0, 2.0]}, "bvp", progress=False, workers=1)
    assert frame.attrs["accuracy"] == 1e-5 and np.all(frame["error_estimate"] <= 0.5e-5)
    out = tmp_path / "flag.parquet"
    code = main(["sweep", str(path), "--what", "bvp", "--param", "k=1:2:2", "--accuracy", "1e-9", "--out", str(out),
                 "--json", "-q"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["accuracy"] == 1e-9 and summary["classes"] == {"solved": 2}
    assert sum(summary["starts"].values()) == 2 and summary["solves"] >= 2
    true = _true_error(casbvp.sweep(path, {"k": [1.0, 2.0]}, "bvp", accuracy=1e-9, progress=False, workers=1),
                       np.sqrt([1.0, 2.0]) / np.sin(np.sqrt([1.0, 2.0])))
    assert np.all(true <= 1e-9)
    # Another accuracy is another sweep: not resumed into this one.
    code = main(["sweep", str(path), "--what", "bvp", "--param", "k=1:2:2", "--out", str(out), "--resume", "-q"])
    assert code == 2 and "different accuracy" in capsys.readouterr().err
    for extra, fragment in ((["--what", "stability", "--accuracy", "1e-6"], "takes none"),
                            (["--what", "bvp", "--accuracy", "0"], "`accuracy` must be a number between 0 and 1"),
                            (["--what", "bvp", "--accuracy", "1e-15"], "cannot be certified")):
        target = tmp_path / "bad.parquet"
        assert main(["sweep", str(path), "--param", "k=1:2:2", *extra, "--out", str(target)]) == 2
        err = capsys.readouterr().err
        assert fragment in err and err.count("\n") == 1 and not target.exists()


def test_error_maps_are_centred_on_the_accuracy():
    import pandas as pd

    from casbvp.sweep import plot_map

    a, b = np.meshgrid([0.0, 1.0, 2.0], [0.0, 1.0], indexing="ij")
    errors = np.array([1e-10, 3e-9, 2e-9, 1e-11, 4e-9, 1e-12])
    frame = pd.DataFrame({"point": range(6), "a": a.ravel(), "b": b.ravel(), "stability": "solved",
                          "error_estimate": errors, "status": "solved"})
    frame.attrs.update(params=["a", "b"], what="bvp", accuracy=1e-8)
    # Every point within the accuracy: every colour on the blue side of the accuracy's white.
    mesh = plot_map(frame).axes[0].collections[0]
    assert mesh.norm.vcenter == pytest.approx(-8.0) and np.all(mesh.norm(np.log10(errors)) < 0.5)
    frame.loc[4, ["stability", "status", "error_estimate"]] = ["accuracy_not_reached", "accuracy_not_reached", 0.3]
    ax = plot_map(frame).axes[0]
    assert ax.collections[0].norm(np.log10(0.3)) > 0.5
    marked = [line for line in ax.get_lines() if line.get_label() == "accuracy not reached"]
    assert len(marked) == 1 and list(marked[0].get_xdata()) == [2.0] and list(marked[0].get_ydata()) == [0.0]
    line = frame[frame["b"] == 1.0].reset_index(drop=True)
    line.attrs.update(params=["a"], what="bvp", accuracy=1e-8)
    ax = plot_map(line).axes[0]
    assert ax.get_yscale() == "log" and any(h.get_label() == "accuracy 1e-08" for h in ax.get_lines())
