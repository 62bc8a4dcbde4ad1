"""Periodic orbits, Floquet multipliers and their checks: published values, Liouville's formula,
independent long simulations, exact linear responses, and CVODES against RK4."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

import casbvp
from casbvp.stability import floquet_multipliers
from reference import van_der_pol_cycle

# Van der Pol at mu = 1 (published to 16 and 15 digits, e.g. in the limit-cycle literature and AUTO demos).
VDP1_PERIOD = 6.663286859323130
VDP1_AMPLITUDE = 2.00861986087484


@pytest.fixture(scope="module")
def vdp1():
    return casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0}, step=1e-3, segments=40)


def test_van_der_pol_period_amplitude_and_multipliers(vdp1):
    # RK4 with h = 1e-3 s: the discretization error is about h^4 ~ 1e-12 relative.
    assert vdp1.success
    assert vdp1.period == pytest.approx(VDP1_PERIOD, rel=1e-11)
    assert vdp1.amplitude["x"] == pytest.approx(VDP1_AMPLITUDE, rel=1e-10)
    nontrivial = vdp1.multipliers[1]
    assert abs(nontrivial) == pytest.approx(8.597e-4, rel=5e-4)
    assert abs(vdp1.trivial_multiplier - 1.0) < 1e-8
    assert vdp1.stability == "stable"
    assert abs(vdp1.liouville["difference"]) < 1e-9


def test_cvodes_and_rk4_multipliers_agree(vdp1):
    # CVODES multi-direction sensitivities have had bugs: the monodromy from CVODES must agree with
    # the fixed-step one (both at a tight setting; RK4's own error is ~1e-12 here).
    tight = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0}, guess=vdp1, integrator="cvodes",
                            rtol=1e-12, atol=1e-12, segments=40)
    assert tight.period == pytest.approx(vdp1.period, rel=1e-9)
    assert abs(tight.trivial_multiplier - 1.0) < 1e-8
    np.testing.assert_allclose(tight.log_multipliers, vdp1.log_multipliers, atol=1e-6)


# Slow (~8 s idle: a CVODES orbit at tight tolerances).  By default multipliers are checked against
# Liouville's formula on every orbit, and a complex pair's modulus against the Poincaré map's in
# test_bifurcation.py::test_forced_response_at_a_labelled_frequency_against_the_poincare_map.
@pytest.mark.slow
def test_cvodes_and_rk4_complex_multipliers_agree():
    # A 2-DOF orbit has a complex pair of multipliers: the periodic iteration's 2x2 blocks.
    model = casbvp.load_system("hopf-2dof").model
    rk4 = casbvp.periodic(model, guess=[0.5, 0.0, 0.8, 0.0], step=2e-3, segments=40)
    cv = casbvp.periodic(model, guess=rk4, integrator="cvodes", rtol=1e-12, atol=1e-12, segments=40)
    assert np.iscomplexobj(rk4.multipliers) and np.any(np.abs(rk4.multipliers.imag) > 1e-3)
    np.testing.assert_allclose(np.sort_complex(cv.multipliers), np.sort_complex(rk4.multipliers), atol=1e-7)
    assert abs(rk4.liouville["difference"]) < 1e-8


@pytest.mark.parametrize("mu, expected_log10", [(3.0, math.log10(7e-16)), (10.0, math.log10(4e-136))])
def test_astronomically_small_multipliers(mu, expected_log10):
    # ~7e-16 (mu = 3) and ~4e-136 (mu = 10): far below what eigvals of the formed product can see.
    orbit = casbvp.periodic(casbvp.van_der_pol(), params={"mu": mu}, step=5e-4, segments=100)
    log10 = orbit.log_multipliers[1] / math.log(10)
    assert log10 == pytest.approx(expected_log10, abs=0.05)
    assert abs(orbit.liouville["difference"]) < 1e-6
    assert abs(orbit.trivial_multiplier - 1.0) < 1e-8


def _ivp_orbit(mu: float):
    """Period and amplitude of van der Pol's limit cycle from a long, tight simulation."""
    def f(t, y):
        return [y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]]

    def jac(t, y):
        return [[0.0, 1.0], [-2 * mu * y[0] * y[1] - 1.0, mu * (1 - y[0] ** 2)]]

    # From (2, 0), next to the cycle; the transient decays like the non-trivial multiplier (≤ 0.53
    # per period here), so the last of 30 periods are on the cycle to rounding.
    horizon = 30 * (6.3 + 1.7 * mu)
    result = solve_ivp(f, (0, horizon), [2.0, 0.0], method="LSODA", jac=jac, rtol=1e-12, atol=1e-12, dense_output=True)
    t = np.linspace(horizon / 2, horizon, 100001)
    v = result.sol(t)[1]
    down = np.nonzero((v[:-1] > 0) & (v[1:] <= 0))[0]  # v = 0 going down: the maximum of x
    times = np.array([brentq(lambda s: result.sol(s)[1], t[j], t[j + 1], xtol=1e-14) for j in down[-4:]])
    return float(np.mean(np.diff(times))), float(np.max(result.sol(times)[0]))


# Slow (~17 s: a branch to mu = 10 and three long LSODA runs).  By default periodic continuation is
# checked against direct solves in test_integral_phase_condition_gives_the_same_orbit_and_branch,
# and the orbit's accuracy against published values in test_van_der_pol_period_amplitude_and_multipliers.
@pytest.mark.slow
def test_continuation_in_mu_against_long_simulations():
    model = casbvp.van_der_pol()
    start = casbvp.periodic(model, params={"mu": 0.1}, step=2.5e-4, segments=60)
    branch = casbvp.continuation(start, "mu", to=10.0)
    assert branch.attrs["stop"] == "target reached"
    assert branch["mu"].iloc[-1] == pytest.approx(10.0, abs=1e-12)
    # Liouville on every orbit of the branch (the step grows with T: h ≈ 1e-3 s at mu = 10).
    assert np.max(np.abs(branch["liouville_difference"])) < 1e-6
    # The sharp velocity peak of mu = 10 too (sampling alone misses it by about 1%).
    direct = casbvp.periodic(model, params={"mu": 10.0}, step=5e-4, segments=100)
    assert branch["amplitude_v"].iloc[-1] == pytest.approx(direct.amplitude["v"], rel=1e-6)
    assert (branch["stability"] == "stable").all()
    for index in (0, len(branch) // 2, len(branch) - 1):
        row = branch.iloc[index]
        period, amplitude = _ivp_orbit(float(row["mu"]))
        assert row["period"] == pytest.approx(period, rel=1e-7)
        # The branch's amplitude is refined on the trajectory (Brent), like the orbit's own; the IVP
        # measurement itself is good to about its tolerance.
        assert row["amplitude_x"] == pytest.approx(amplitude, rel=1e-8)


def test_point_phase_condition_gives_the_same_orbit(vdp1):
    other = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0}, step=1e-3, segments=40, phase={"v": 0.0})
    assert other.period == pytest.approx(vdp1.period, rel=1e-11)
    assert other.y_a[1] == pytest.approx(0.0, abs=1e-12)
    assert other(np.array([1.234]))[:, 0] is not None
    # Any time is a time on the orbit (periodicity).
    np.testing.assert_allclose(other(np.array([0.3 + other.period])), other(np.array([0.3])), atol=1e-9)


def test_forced_linear_response_and_its_multipliers_are_exact():
    # Duffing with a linear spring is the forced damped oscillator x'' + δx' + αx = γ cos ωt: its
    # periodic response has amplitude γ/√((α - ω²)² + (δω)²) and multipliers exp(λ_i T).
    delta, alpha, gamma, omega = 0.3, 2.0, 0.5, 1.3
    model = casbvp.duffing(delta=delta, alpha=alpha, beta=0.0, gamma=gamma, omega=omega)
    T = 2 * math.pi / omega
    orbit = casbvp.periodic(model, period=T, step=1e-3, segments=20)
    assert orbit.success and orbit.period == T
    exact = gamma / math.hypot(alpha - omega ** 2, delta * omega)
    assert orbit.amplitude["x"] == pytest.approx(exact, rel=1e-9)
    eig = np.linalg.eigvals(np.array([[0.0, 1.0], [-alpha, -delta]]))
    np.testing.assert_allclose(np.sort(np.abs(orbit.multipliers)), np.sort(np.abs(np.exp(eig * T))), rtol=1e-9)
    assert orbit.stability == "stable"


def test_floquet_multipliers_of_a_known_product():
    rng = np.random.default_rng(3)
    for spectrum in ([1.0, 1e-100], [2.0, 0.5, 3e-136]):
        n, M = len(spectrum), 30
        V = rng.normal(size=(n, n))
        factor = V @ np.diag(np.array(spectrum) ** (1 / M)) @ np.linalg.inv(V)
        result = floquet_multipliers(np.stack([factor] * M, axis=2))
        np.testing.assert_allclose(np.sort(result.log_abs), np.sort(np.log(spectrum)), atol=1e-9)
        assert result.converged


def test_a_coarse_orbit_fails_liouville_and_a_center_is_not_isolated():
    # mu = 20 with the default step: the sensitivities miss the relaxation jumps, and Liouville's
    # check says so; the verdict is withheld.
    # (RK4 at h = 5 ms, fixed: the step is kept, and the orbit is not accurate to 1e-8 either.)
    coarse = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 20.0}, segments=40, integrator="rk4", step=5e-3,
                             throw=False)
    assert coarse.status is casbvp.Status.ACCURACY_NOT_REACHED and "`step` fixed by the caller" in coarse.message
    assert abs(coarse.liouville["difference"]) > 1e-2 * abs(coarse.liouville["trace_integral"])
    assert coarse.stability == "inconclusive" and "Liouville's check is off" in coarse.stability_reason
    # mu = 0 is the harmonic oscillator: every circle is periodic, none is a limit cycle, and none
    # is determined by the conditions: not solved.
    circle = (lambda t: np.vstack([np.cos(t), -np.sin(t)]), 2 * np.pi)
    center = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 0.0}, guess=circle, throw=False)
    assert center.status is casbvp.Status.ACCURACY_NOT_REACHED
    assert center.stability == "inconclusive" and "not isolated" in center.stability_reason


def test_equilibrium_and_its_verdict():
    eq = casbvp.equilibrium(casbvp.van_der_pol(), params={"mu": 1.0})
    np.testing.assert_allclose(eq.y, 0.0)
    assert eq.verdict == "unstable" and eq.max_real == pytest.approx(0.5)
    damped = casbvp.equilibrium(casbvp.van_der_pol(), params={"mu": -0.5})
    assert damped.verdict == "stable"


def test_periodic_bad_input_and_nothing_found():
    vdp = casbvp.van_der_pol()
    with pytest.raises(casbvp.InputError, match="`phase` must be 'poincare'"):
        casbvp.periodic(vdp, phase="integralish")
    with pytest.raises(casbvp.InputError, match="2 finite entries"):
        casbvp.periodic(vdp, guess=[1.0, 2.0, 3.0])
    with pytest.raises(casbvp.InputError, match="depends on t: give `period`"):
        casbvp.periodic(casbvp.duffing())
    with pytest.raises(casbvp.InputError, match="`period` must be a positive number"):
        casbvp.periodic(vdp, period=-1.0)
    with pytest.raises(casbvp.InputError, match="`segments` must be a positive integer, got 0"):
        casbvp.periodic(vdp, segments=0)
    with pytest.raises(casbvp.InputError, match="`step` must be a positive number of seconds, got -1"):
        casbvp.periodic(vdp, step=-1.0)
    # A point phase condition the orbit never meets is said at once, with the state's range.
    with pytest.raises(casbvp.NotFoundError, match="x = 5 is never met on the orbit .* ranges over \\[-2.00862, 2.00862\\]"):
        casbvp.periodic(vdp, phase={"x": 5.0})
    # A damped oscillator has no limit cycle: the simulated guess says so.
    with pytest.raises(casbvp.NotFoundError, match="decays to an equilibrium"):
        casbvp.periodic(vdp, params={"mu": -0.5})


def test_integral_phase_condition_gives_the_same_orbit_and_branch(vdp1):
    model = casbvp.van_der_pol()
    orbit = casbvp.periodic(model, params={"mu": 1.0}, step=1e-3, segments=40, phase="integral")
    assert orbit.period == pytest.approx(vdp1.period, rel=1e-11)
    assert orbit.amplitude["x"] == pytest.approx(vdp1.amplitude["x"], rel=1e-10)
    assert orbit.y_nodes.shape == vdp1.y_nodes.shape  # the quadrature state stays inside
    assert "integral" in orbit.stats["phase"]
    branch = casbvp.continuation(orbit, "mu", to=2.0)
    assert branch.attrs["stop"] == "target reached"
    direct = casbvp.periodic(model, params={"mu": 2.0}, step=1e-3, segments=40)
    assert branch["period"].iloc[-1] == pytest.approx(direct.period, rel=1e-9)


# -- accuracy -------------------------------------------------------------------------------------
# The DOP853 references below are reproducible to about this (relative): rtol = 1e-13 and 2.3e-14
# agree to 3e-14 in period and amplitude, but the sharp velocity peak of mu = 10 moves by ~3e-12
# between integrations from different starts (rounding in the jump).
REFERENCE_ACCURACY = 5e-12


@pytest.fixture(scope="module")
def dop853_orbits():
    return {mu: van_der_pol_cycle(mu) for mu in (0.5, 2.0, 5.0, 10.0)}


def _assert_honest(orbit, period: float, amplitude: dict, slack: float) -> None:
    """The reported estimates bound the true errors (within a factor 3 of them or above) and meet
    the accuracy asked (solve accepts at half of it)."""
    accuracy = orbit.stats["accuracy"]
    true_period = abs(orbit.period - period) / (1.0 + period)  # the period is measured relative to 1 + T
    assert true_period <= 3.0 * orbit.period_error + slack
    assert orbit.period_error <= accuracy / 2
    for state, value in amplitude.items():
        assert abs(orbit.amplitude[state] / value - 1.0) <= 3.0 * orbit.amplitude_error[state] + slack
        assert orbit.amplitude_error[state] <= accuracy / 2


def test_defaults_give_van_der_pol_to_the_default_accuracy():
    orbit = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0})
    assert orbit.success and orbit.stats["accuracy"] == 1e-8 and orbit.stats["integrator"] == "rk8"
    assert orbit.period == pytest.approx(VDP1_PERIOD, rel=1e-8)
    assert orbit.amplitude["x"] == pytest.approx(VDP1_AMPLITUDE, rel=1e-8)
    # The published values are rounded at 1e-15 relative.
    _assert_honest(orbit, VDP1_PERIOD, {"x": VDP1_AMPLITUDE}, 1e-14)
    assert orbit.multiplier_accuracy["trivial"] == pytest.approx(abs(orbit.trivial_multiplier - 1.0))
    assert orbit.multiplier_accuracy["liouville"] == pytest.approx(abs(orbit.liouville["difference"]))
    summary = orbit.summary()
    assert summary["period_error"] == orbit.period_error and summary["amplitude_error"] == orbit.amplitude_error


def test_a_tighter_accuracy_gives_ten_digits_and_the_trivial_multiplier():
    orbit = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0}, accuracy=1e-11)
    assert orbit.success and orbit.stats["accuracy"] == 1e-11
    assert orbit.period == pytest.approx(VDP1_PERIOD, rel=1e-10)
    assert orbit.amplitude["x"] == pytest.approx(VDP1_AMPLITUDE, rel=1e-10)
    assert abs(orbit.trivial_multiplier - 1.0) < 1e-9
    _assert_honest(orbit, VDP1_PERIOD, {"x": VDP1_AMPLITUDE}, 1e-14)


@pytest.mark.parametrize("mu", [0.5, 2.0, 5.0, 10.0])
def test_default_accuracy_against_long_dop853_simulations(mu, dop853_orbits):
    reference = dop853_orbits[mu]
    orbit = casbvp.periodic(casbvp.van_der_pol(), params={"mu": mu})
    assert orbit.success
    assert orbit.period == pytest.approx(reference["period"], rel=1e-8)
    for state in ("x", "v"):  # v's sharp peak at mu = 10 lies between the nodes
        assert orbit.amplitude[state] == pytest.approx(reference["amplitude"][state], rel=1e-8)
    _assert_honest(orbit, reference["period"], reference["amplitude"], REFERENCE_ACCURACY)


def test_a_fixed_step_is_kept_and_its_errors_are_reported(vdp1):
    # RK4 with h = 0.05 s (a step given: rk4, kept): about 1e-6 off, said, and measured honestly.
    coarse = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0}, guess=vdp1, step=0.05, segments=40,
                             throw=False)
    assert coarse.status is casbvp.Status.ACCURACY_NOT_REACHED and "`step` fixed by the caller" in coarse.message
    assert coarse.stats["integrator"] == "rk4" and len(coarse.stats["refinements"]) == 1
    true_period = abs(coarse.period - VDP1_PERIOD) / (1.0 + VDP1_PERIOD)
    assert true_period > 1e-8  # the accuracy is really not reached
    assert coarse.period_error / 3.0 <= true_period <= 3.0 * coarse.period_error
    assert abs(coarse.amplitude["x"] / VDP1_AMPLITUDE - 1.0) <= 3.0 * coarse.amplitude_error["x"]
    with pytest.raises(casbvp.SolveError, match="accuracy_not_reached"):
        casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0}, guess=vdp1, step=0.05, segments=40)


def test_periodic_accuracy_in_problem_files_and_on_the_command_line(tmp_path, capsys, vdp1):
    import json

    from casbvp.cli import main

    def problem(accuracy) -> str:
        path = tmp_path / f"vdp-{len(list(tmp_path.iterdir()))}.toml"
        path.write_text(f'[model]\nkind = "van_der_pol"\nmu = 1.0\n[periodic]\nguess = [2.0, 0.0]\n'
                        f"segments = 20\naccuracy = {accuracy}\n")
        return str(path)

    assert casbvp.load_system(problem("1e-10")).periodic["accuracy"] == 1e-10
    for value, message in (("0.0", "between 0 and 1"), ("1e-20", "cannot be certified"), ("nan", "must be finite"),
                           ('"tight"', "must be a number")):
        with pytest.raises(casbvp.ProblemFileError, match=r"accuracy.* " + message):
            casbvp.load_system(problem(value))
    with pytest.raises(casbvp.InputError, match="`accuracy` must be a number between 0 and 1"):
        casbvp.periodic(casbvp.van_der_pol(), accuracy=1.5)
    out = tmp_path / "out"
    assert main(["periodic", problem("1e-10"), "--accuracy", "-1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "`accuracy`" in err and not out.exists()
    # The command line's accuracy overrides the file's.
    assert main(["periodic", problem("1e-6"), "--accuracy", "1e-10", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["stats"]["accuracy"] == 1e-10 and summary["period_error"] <= 5e-11
    assert summary["period"] == pytest.approx(VDP1_PERIOD, rel=1e-9)


# -- a trajectory as the guess: an unstable orbit with no simulation --------------------------------
def _reversed_van_der_pol():
    """Van der Pol in reverse time, dy/ds = -f(y): the same cycle, traversed backwards and unstable."""
    return casbvp.Model(["x", "v"], lambda t, y, p: [-y["v"], -(p["mu"] * (1 - y["x"] ** 2) * y["v"] - y["x"])],
                        {"mu": 1.0}, name="reversed_van_der_pol")


def _reversed_trajectory(orbit):
    """The stable cycle's trajectory in reverse time, s = T - t (the columns of trajectory.csv)."""
    frame = orbit.to_dataframe().iloc[::-1].reset_index(drop=True)
    frame["t"] = orbit.period - frame["t"]
    return frame


@pytest.fixture
def no_simulation(monkeypatch):
    import sys

    def refuse(*args, **kwargs):
        raise AssertionError("the orbit guess was simulated")
    monkeypatch.setattr(sys.modules["casbvp.periodic"], "simulated_orbit", refuse)


def test_an_unstable_orbit_from_a_trajectory_csv_without_simulation(vdp1, tmp_path, no_simulation):
    path = tmp_path / "orbit.csv"
    _reversed_trajectory(vdp1).to_csv(path, index=False)
    orbit = casbvp.periodic(_reversed_van_der_pol(), guess=str(path))
    assert orbit.success and orbit.stability == "unstable"
    # The same cycle: the period (estimated error ≤ 1e-8 of 1 + T, the forward one's 1e-11).
    assert abs(orbit.period - vdp1.period) <= 1e-8 and abs(orbit.period - VDP1_PERIOD) <= 1e-8
    # Reversing time inverts the monodromy matrix: the non-trivial multiplier is the forward one's
    # reciprocal (both checked by Liouville's formula to about 1e-10 in log |λ|).
    assert abs(orbit.multipliers[0]) * abs(vdp1.multipliers[1]) == pytest.approx(1.0, rel=1e-6)
    assert orbit.amplitude["x"] == pytest.approx(VDP1_AMPLITUDE, rel=1e-8)
    # A DataFrame does the same, and a point phase condition starts inside it (rounding the orbit).
    again = casbvp.periodic(_reversed_van_der_pol(), guess=_reversed_trajectory(vdp1), phase={"v": 1.0})
    assert again.success and abs(again.period - VDP1_PERIOD) <= 1e-8 and again.y_a[1] == pytest.approx(1.0, abs=1e-12)


def test_a_trajectory_longer_than_the_orbit_with_its_period_given(vdp1, no_simulation):
    import pandas as pd

    # One and a half cycles starting at t = 100 s: the span (1.5 T) is not the period, so it is
    # given (a rough value); the guess is the trajectory's first stretch of that length.
    frame = vdp1.to_dataframe()
    more = frame[frame["t"] > 0].head(len(frame) // 2).assign(t=lambda f: f["t"] + vdp1.period)
    longer = pd.concat([frame, more]).assign(t=lambda f: f["t"] + 100.0)
    orbit = casbvp.periodic(vdp1.model, guess=longer, period=6.5)
    assert orbit.success and orbit.stability == "stable" and abs(orbit.period - VDP1_PERIOD) <= 1e-8


def test_trajectory_guess_bad_input(vdp1, tmp_path):
    model = casbvp.van_der_pol()
    frame = vdp1.to_dataframe()
    nan = frame.copy()
    nan.loc[3, "v"] = math.nan
    text = frame.astype(object)
    text.loc[2, "x"] = "two"
    backwards = frame.iloc[::-1]
    for guess, message in ((tmp_path / "missing.csv", r"cannot read it \(No such file or directory\); expected a trajectory CSV"),
                           (frame[["t", "x"]], r"lacks column\(s\) \['v'\]; expected t and x, v"),
                           (nan, "row 4 of the data has a value that is not a finite number .* in column 'v'"),
                           (text, "row 3 of the data has a value that is not a finite number .* in column 'x'"),
                           (frame.iloc[:1], r"`t` must increase, with at least two rows \(got 1 row"),
                           (backwards, r"`t` must increase, with at least two rows \(got 2001 row\(s\), not increasing")):
        with pytest.raises(casbvp.InputError, match=message):
            casbvp.periodic(model, guess=guess)


def test_trajectory_guess_in_problem_files_and_on_the_command_line(vdp1, tmp_path, capsys, monkeypatch, no_simulation):
    import json

    from casbvp.cli import main

    _reversed_trajectory(vdp1).to_csv(tmp_path / "orbit.csv", index=False)
    problem = tmp_path / "reversed.toml"
    body = ('[model]\nkind = "ode"\nstates = ["x", "v"]\n[model.rhs]\nx = "-v"\nv = "-(mu*(1 - x^2)*v - x)"\n'
            "[params]\nmu = 1.0\n")
    problem.write_text(body + '[periodic]\nguess = "orbit.csv"\n')  # relative to the problem file
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "orbit.csv").write_text("t,x\n0,1\n1,2\n")  # not the one meant: the file's folder counts
    with monkeypatch.context() as m:
        m.chdir(elsewhere)
        assert main(["periodic", str(problem), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["success"] and summary["stability"] == "unstable"
    assert abs(summary["period"] - VDP1_PERIOD) <= 1e-8
    bare = tmp_path / "bare.toml"
    bare.write_text(body)
    assert main(["periodic", str(bare), "--guess", str(tmp_path / "orbit.csv"), "--json"]) == 0
    assert abs(json.loads(capsys.readouterr().out)["period"] - VDP1_PERIOD) <= 1e-8
    assert main(["continue", str(bare), "--of", "periodic", "--guess", str(tmp_path / "orbit.csv"), "--param", "mu",
                 "--to", "1.1", "--max-steps", "1", "--quiet", "--json"]) == 1  # stopped at max_steps, as asked
    branch = json.loads(capsys.readouterr().out)
    assert branch["kind"] == ["periodic"] and branch["points"] == [2] and branch["stop"][0].endswith("(max_steps)")
    # Bad input: one line naming what is wrong, exit 2, nothing written.
    (tmp_path / "short.csv").write_text("t,x,v\n0,2,0\n")
    for argv, message in (
            (["periodic", str(bare), "--guess", str(tmp_path / "none.csv")], "cannot read it (No such file or directory)"),
            (["periodic", str(bare), "--guess", str(elsewhere / "orbit.csv")], "lacks column(s) ['v']; expected t and x, v"),
            (["periodic", str(bare), "--guess", str(tmp_path / "short.csv")], "`t` must increase, with at least two rows"),
            (["periodic", str(bare), "--guess", "1,zz"], "must be 2 comma-separated numbers (a start state)"),
            (["continue", str(bare), "--of", "periodic", "--guess", str(tmp_path / "none.csv"), "--param", "mu", "--to",
              "2"], "cannot read it"),
            (["continue", str(bare), "--of", "equilibrium", "--guess", str(tmp_path / "orbit.csv"), "--param", "mu",
              "--to", "2"], "a trajectory guess goes with --of periodic")):
        out = tmp_path / "out"
        assert main([*argv, "--out", str(out)]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err and not out.exists(), (argv, err)
    problem.write_text(body + '[periodic]\nguess = "none.csv"\n')
    assert main(["periodic", str(problem)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"casbvp: error: {problem}: [periodic] guess ") and "none.csv" in err and "cannot read" in err


def test_a_status_changed_after_the_solve_is_the_verdict():
    # periodic() turns "solved" into accuracy_not_reached when the amplitude between the nodes
    # misses the accuracy; success must follow (it once stayed True: a false success).
    orbit = casbvp.periodic(casbvp.van_der_pol(mu=1.0))
    assert orbit.success and orbit.status is casbvp.Status.SOLVED
    orbit.status = casbvp.Status.ACCURACY_NOT_REACHED
    assert not orbit.success and orbit.discretely_solved


def test_the_simulated_guess_is_the_trajectory_and_its_failures_are_named():
    """The orbit guess's simulation (CVODES, sampled and Hermite-interpolated) against scipy's
    DOP853 at 1e-12 on the van der Pol cycle; a blow-up at t = π/2 - atan(0.1) (CVODES gives up; a
    bisection finds where) and
    unbounded growth are NotFoundError with what to do."""
    periodic_module = sys.modules["casbvp.periodic"]
    model = casbvp.van_der_pol(mu=1.0)
    dense, start, period = periodic_module.simulated_orbit(model, np.full(2, 0.1), np.array([1.0]), np.zeros(0))
    # Accepted when three spacings of the crossings agree to 1e-6: the period is that close.
    assert abs(period - van_der_pol_cycle(1.0)["period"]) <= 1e-5
    t = start + np.linspace(0.0, period, 37)
    exact = solve_ivp(lambda s, y: [y[1], (1 - y[0] ** 2) * y[1] - y[0]], (0.0, t[-1]), [0.1, 0.1], method="DOP853",
                      rtol=1e-12, atol=1e-12, dense_output=True).sol(t)
    # CVODES at rtol 1e-10 over ~45 periods, and the interpolant within 1e-7 of the range (4 here).
    assert np.max(np.abs(dense(t) - exact)) <= 1e-6
    blow_up = casbvp.Model(["x", "y"], {"x": "1 + x^2", "y": "-y"})
    with pytest.raises(casbvp.NotFoundError, match=r"simulation for the orbit guess failed at t = 1\.47\d* s \(CVODES: CV_TOO_MUCH_WORK"):
        casbvp.periodic(blow_up)
    spiral_out = casbvp.Model(["x", "y"], {"x": "0.5*x + y", "y": "-x + 0.5*y"})
    with pytest.raises(casbvp.NotFoundError, match="grows without bound .* unstable orbit needs a guess"):
        casbvp.periodic(spiral_out)


def test_a_trajectory_guess_over_several_periods_gives_the_least_period():
    """A simulation over 3.4 periods as the guess, no period given: its span is no period at all;
    the shift after which it repeats is (it was taken as the span, and Newton found the orbit
    three times round, "solved" at T = 19.99)."""
    import pandas as pd

    reference = van_der_pol_cycle(1.0)["period"]
    settled = solve_ivp(lambda s, y: [y[1], (1 - y[0] ** 2) * y[1] - y[0]], (0.0, 200.0), [2.0, 0.0], rtol=1e-10,
                        atol=1e-12, dense_output=True).sol
    t = np.linspace(150.0, 150.0 + 3.4 * reference, 700)
    frame = pd.DataFrame({"t": t - t[0], "x": settled(t)[0], "v": settled(t)[1]})
    orbit = casbvp.periodic(casbvp.van_der_pol(mu=1.0), guess=frame)
    assert abs(orbit.period - reference) <= 1e-8 * reference


def test_a_guess_several_periods_long_is_solved_again_at_the_least_period(vdp1):
    """(the orbit, 3T) as the guess converges to the orbit three times round, which is periodic
    too; casbvp sees that it repeats after T/3 and solves again there, saying so."""
    reference = van_der_pol_cycle(1.0)["period"]
    orbit = casbvp.periodic(casbvp.van_der_pol(mu=1.0), guess=(vdp1, 3 * vdp1.period))
    assert abs(orbit.period - reference) <= 1e-8 * reference
    assert orbit.stats["turns_of_the_first_solve"] == 3 and "the orbit 3 times round" in orbit.message
