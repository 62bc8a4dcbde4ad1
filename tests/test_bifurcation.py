"""Branches and their special points against independent computations: the forced Duffing
frequency response (folds from the Poincaré map's extended system, amplitudes from long
simulations), folds and branch points of scalar equilibria with exact values, the Brusselator's
Hopf point, the van der Pol branch at labelled values against DOP853, and bad input."""

from __future__ import annotations

import math
import re

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve, minimize_scalar

import casbvp

from reference import van_der_pol_cycle

DELTA, GAMMA = 0.1, 0.5
# Scipy's DOP853 at these tolerances reproduces the Poincaré map to about 1e-12.
TIGHT = dict(method="DOP853", rtol=1e-12, atol=1e-12)


def _duffing_rhs(omega):
    def f(t, z):
        x, v = z[0], z[1]
        dx = [v, GAMMA * math.cos(omega * t) - DELTA * v - x - x ** 3]
        if z.size == 2:
            return dx
        # Variational equations: d/dt Φ = A(t) Φ, Φ(0) = I (row-major 2x2).
        a = np.array([[0.0, 1.0], [-1.0 - 3.0 * x ** 2, -DELTA]])
        phi = z[2:].reshape(2, 2)
        return np.concatenate([dx, (a @ phi).reshape(-1)])
    return f


def _poincare(z0, omega):
    """P(z0) after one forcing period and its Jacobian ∂P/∂z0."""
    T = 2 * math.pi / omega
    out = solve_ivp(_duffing_rhs(omega), (0.0, T), np.concatenate([z0, np.eye(2).reshape(-1)]), **TIGHT)
    return out.y[:2, -1], out.y[2:, -1].reshape(2, 2)


def _fixed_point(z0, omega):
    z = fsolve(lambda z: _poincare(z, omega)[0] - z, z0, xtol=1e-13)
    P, DP = _poincare(z, omega)
    assert np.max(np.abs(P - z)) < 1e-11
    return z, DP


def _fold(z0, omega0):
    """A cyclic fold: P(z; ω) = z and det(∂P/∂z - I) = 0, solved for (z, ω)."""
    def F(u):
        P, DP = _poincare(u[:2], u[2])
        return np.append(P - u[:2], np.linalg.det(DP - np.eye(2)))
    u = fsolve(F, np.append(z0, omega0), xtol=1e-13)
    assert np.max(np.abs(F(u))) < 1e-10
    return u


def _amplitude(z0, omega):
    """max |x| over one forcing period from the fixed point z0 (dense output, bounded optimizer)."""
    T = 2 * math.pi / omega
    run = solve_ivp(_duffing_rhs(omega), (0.0, T), z0, dense_output=True, **TIGHT)
    grid = np.linspace(0.0, T, 4001)
    values = np.abs(run.sol(grid)[0])
    j = int(np.argmax(values))
    found = minimize_scalar(lambda s: -abs(run.sol(s)[0]), bounds=(grid[max(j - 1, 0)], grid[min(j + 1, 4000)]),
                            method="bounded", options={"xatol": 1e-13})
    return max(-found.fun, values[j])


@pytest.fixture(scope="module")
def duffing_response():
    model = casbvp.duffing(delta=DELTA, alpha=1.0, beta=1.0, gamma=GAMMA, omega=0.5)
    orbit = casbvp.periodic(model, period=4 * math.pi)
    return casbvp.continuation(orbit, "omega", to=2.5, at=[1.8])


def test_forced_response_keeps_the_forcing_period_and_passes_both_folds(duffing_response):
    branch = duffing_response
    assert branch.attrs["stop"] == "target reached"
    np.testing.assert_allclose(branch["period"], 2 * math.pi / branch["omega"], rtol=1e-14)
    assert branch["error_estimate"].max() <= 0.5e-8  # every point meets the default accuracy
    folds = [e for e in branch.attrs["events"] if e["kind"] == "fold"]
    assert len(folds) == 2 and all(f["located"] for f in folds)
    for fold in folds:
        # The extended system of the Poincaré map, from a start 1e-3 away from casbvp's fold.
        reference = _fold(np.asarray(fold["y"]) + 1e-3, fold["omega"] + 1e-3)
        assert abs(fold["omega"] - reference[2]) <= 1e-8 * (1 + reference[2])
        assert fold["error_estimate"] <= 0.5e-8
    assert [round(f["omega"], 4) for f in folds] == [2.2119, 1.4387]


def test_forced_response_at_a_labelled_frequency_against_the_poincare_map(duffing_response):
    branch = duffing_response
    at = branch[branch["label"] == 1.8]
    assert len(at) == 3 and np.all(at["omega"] == 1.8)  # upper, middle and lower branch
    for _, row in at.iterrows():
        z, DP = _fixed_point(np.array([row["x(0)"], row["v(0)"]]) + 1e-3, 1.8)
        np.testing.assert_allclose([row["x(0)"], row["v(0)"]], z, atol=1e-8 * row["amplitude_x"])
        assert row["amplitude_x"] == pytest.approx(_amplitude(z, 1.8), rel=1e-7)
        stable = bool(np.max(np.abs(np.linalg.eigvals(DP))) < 1.0)
        assert row["stability"] == ("stable" if stable else "unstable")
        assert row["max_multiplier"] == pytest.approx(np.max(np.abs(np.linalg.eigvals(DP))), rel=1e-7)
    assert list(at["stability"]) == ["stable", "unstable", "stable"]


def test_forced_response_stable_branches_are_where_long_simulations_go(duffing_response):
    at = duffing_response[duffing_response["label"] == 1.8]
    stable = at[at["stability"] == "stable"]
    T = 2 * math.pi / 1.8
    for _, row in stable.iterrows():
        # 300 forcing periods from a start 5 % off the orbit: the attractor's own amplitude.
        start = np.array([row["x(0)"], row["v(0)"]]) * 1.05
        settle = solve_ivp(_duffing_rhs(1.8), (0.0, 300 * T), start, method="DOP853", rtol=1e-11, atol=1e-11)
        assert _amplitude(settle.y[:, -1], 1.8) == pytest.approx(row["amplitude_x"], rel=1e-6)


def test_a_fold_of_equilibria_and_a_pitchfork_are_located_at_their_exact_values():
    fold_model = casbvp.Model(["x"], lambda t, y, p: [p["mu"] - y["x"] ** 2], {"mu": 1.0})
    branch = casbvp.continuation(fold_model, "mu", to=-1.0, guess=[1.0], params={"mu": 1.0})
    folds = [e for e in branch.attrs["events"] if e["kind"] == "fold"]
    assert len(folds) == 1 and folds[0]["located"]
    # The fold of μ = x² at μ = 0; located to the corrector's tolerance (1e-9 on the residual μ - x²).
    assert abs(folds[0]["mu"]) < 1e-9 and abs(folds[0]["y"][0]) < 1e-4
    pitchfork = casbvp.Model(["x"], lambda t, y, p: [p["lam"] * y["x"] - y["x"] ** 3], {"lam": -1.0})
    branch = casbvp.continuation(pitchfork, "lam", to=1.0, guess=[0.0], params={"lam": -1.0})
    points = [e for e in branch.attrs["events"] if e["kind"] == "branch_point"]
    assert len(points) == 1 and points[0]["located"] and abs(points[0]["lam"]) < 1e-10
    assert not [e for e in branch.attrs["events"] if e["kind"] == "fold"]


@pytest.mark.parametrize("ds, at", [(0.5, ()), (1.0, ()), (0.8, (-0.2,))])
def test_a_long_step_does_not_jump_over_a_pair_of_folds(ds, at):
    # x' = β + x - x³: the S-shaped branch β = x³ - x folds at x = ∓1/√3, β = ±2/(3√3).  A step of
    # 0.5 from the lower fold lands past the upper one, where both tangents (and the determinant)
    # have their old signs again: only λ going back against them shows the two folds inside it.
    # With a label at -0.2 the step that carries λ back past it lands on it by a natural step,
    # which must be checked as well.
    model = casbvp.Model(["x"], lambda t, y, p: [p["b"] + y["x"] - y["x"] ** 3], {"b": -1.0})
    branch = casbvp.continuation(model, "b", to=1.0, guess=[-1.3], params={"b": -1.0}, ds=ds, ds_max=ds, at=at)
    assert branch.attrs["stop"] == "target reached"
    folds = [e["b"] for e in branch.attrs["events"] if e["kind"] == "fold"]
    beta = 2 / (3 * math.sqrt(3))
    assert len(folds) == 2 and abs(folds[0] - beta) < 1e-9 and abs(folds[1] + beta) < 1e-9
    # Every accepted point is on the branch.
    np.testing.assert_allclose(branch["b"], branch["x"] ** 3 - branch["x"], atol=1e-10)


@pytest.mark.parametrize("ds", [None, 0.2])
def test_a_pair_of_hopf_points_inside_one_step_is_not_jumped_over(ds):
    # x' = a x - y, y' = x + a y with a = (μ - 1)(μ - 1.1): eigenvalues a ± i, Hopf points at μ = 1
    # and 1.1.  The equilibrium branch is straight, so the steps grow to where one (0.66 -> 1.17 by
    # default) has a > 0 at both ends: the parabola through the test function's last three values,
    # dipping below zero inside the step, is what shows them.
    def f(t, y, p):
        a = (p["mu"] - 1.0) * (p["mu"] - 1.1)
        return [a * y["x"] - y["y"], y["x"] + a * y["y"]]

    model = casbvp.Model(["x", "y"], f, {"mu": 0.0})
    options = {} if ds is None else {"ds": ds}
    branch = casbvp.continuation(model, "mu", to=2.0, guess=[0.0, 0.0], params={"mu": 0.0}, **options)
    assert branch.attrs["stop"] == "target reached"
    hopf = [e["mu"] for e in branch.attrs["events"] if e["kind"] == "hopf"]
    assert len(hopf) == 2 and abs(hopf[0] - 1.0) < 1e-9 and abs(hopf[1] - 1.1) < 1e-9


def test_a_resumed_branch_still_sees_a_pair_of_hopf_points(tmp_path):
    # The same pair, the run stopped at μ = 0.66 where its step has grown: a resumed run has no
    # point before its first to check the next step against, so it starts with a first step.
    def f(t, y, p):
        a = (p["mu"] - 1.0) * (p["mu"] - 1.1)
        return [a * y["x"] - y["y"], y["x"] + a * y["y"]]

    model = casbvp.Model(["x", "y"], f, {"mu": 0.0})
    first = casbvp.continuation(model, "mu", to=2.0, guess=[0.0, 0.0], params={"mu": 0.0}, out=tmp_path, max_steps=5)
    assert first["mu"].iloc[-1] < 1.0
    branch = casbvp.continuation(model, "mu", to=2.0, guess=[0.0, 0.0], params={"mu": 0.0}, out=tmp_path, resume=True)
    hopf = [e["mu"] for e in branch.attrs["events"] if e["kind"] == "hopf"]
    assert branch.attrs["stop"] == "target reached" and len(hopf) == 2
    assert abs(hopf[0] - 1.0) < 1e-9 and abs(hopf[1] - 1.1) < 1e-9


@pytest.mark.parametrize("options", [{}, {"ds": 0.2, "ds_max": 0.8, "ds_min": 0.1}])
def test_a_test_function_that_only_comes_close_to_zero_costs_no_steps(options):
    # a = (μ - 1)² + 1e-4 comes within 1e-4 of zero and turns back: no pair of zeros, and no reason
    # to shorten a step or, with a ds_min the halving would pass, to stop.
    def f(t, y, p):
        a = (p["mu"] - 1.0) ** 2 + 1e-4
        return [a * y["x"] - y["y"], y["x"] + a * y["y"]]

    model = casbvp.Model(["x", "y"], f, {"mu": 0.0})
    branch = casbvp.continuation(model, "mu", to=2.0, guess=[0.0, 0.0], params={"mu": 0.0}, **options)
    assert branch.attrs["stop"] == "target reached"
    assert not [e for e in branch.attrs["events"] if e["kind"] == "hopf"]
    # The straight branch's steps grow by 1.5 each (ds_max caps them): none was rejected.
    assert branch.attrs["steps"] == len(branch) - 1


def test_brusselator_hopf_point():
    model = _brusselator()
    branch = casbvp.continuation(model, "B", to=3.0, guess=[1.0, 1.5], params={"A": 1.0, "B": 1.5})
    hopf = [e for e in branch.attrs["events"] if e["kind"] == "hopf"]
    assert len(hopf) == 1 and abs(hopf[0]["B"] - 2.0) <= 1e-10  # B = 1 + A²
    assert hopf[0]["omega"] == pytest.approx(1.0, rel=1e-9)  # ω² = A² at the Hopf point


def test_van_der_pol_branch_at_labelled_values_against_dop853():
    orbit = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0})
    branch = casbvp.continuation(orbit, "mu", to=5.0, at=[2.0, 3.0])
    assert branch.attrs["stop"] == "target reached"
    assert branch["error_estimate"].max() <= 0.5e-8
    for mu in (2.0, 3.0, 5.0):
        row = branch[branch["mu"] == mu].iloc[-1]
        reference = van_der_pol_cycle(mu)
        # The period is measured relative to 1 + T; 3x the estimate bounds the true error.
        assert abs(row["period"] - reference["period"]) / (1 + reference["period"]) <= 1e-8
        assert row["amplitude_x"] == pytest.approx(reference["amplitude"]["x"], rel=1e-8)
    assert not [e for e in branch.attrs["events"] if e["kind"] in ("fold", "branch_point")]


def test_a_fixed_step_that_misses_the_accuracy_stops_the_branch_and_says_why():
    orbit = casbvp.periodic(casbvp.van_der_pol(), params={"mu": 1.0})
    branch = casbvp.continuation(orbit, "mu", to=5.0, integrator="rk4", step=0.2)
    assert branch.attrs["limit"] == "accuracy"
    assert "`step` fixed by the caller" in branch.attrs["stop"] and branch.attrs["stop"].startswith("accuracy not reached")
    # Without the error control the same step gives a branch, said to be discrete only.
    discrete = casbvp.continuation(orbit, "mu", to=2.0, integrator="rk4", step=0.2, estimate_error=False)
    assert discrete.attrs["stop"] == "target reached" and discrete.attrs["accuracy"] is None
    assert "error_estimate" not in discrete.columns


def test_continuation_bad_input_for_labels_and_forced_responses():
    model = casbvp.duffing(delta=DELTA, gamma=GAMMA, omega=1.0)
    orbit = casbvp.periodic(model, period=2 * math.pi, segments=20)
    with pytest.raises(casbvp.InputError, match="`at` must hold finite numbers"):
        casbvp.continuation(orbit, "omega", to=1.1, at=[1.05, math.nan])
    with pytest.raises(casbvp.InputError, match="`at` must be a list of parameter values"):
        casbvp.continuation(orbit, "omega", to=1.1, at=object())
    with pytest.raises(casbvp.InputError, match="`phase` does not apply"):
        casbvp.continuation(orbit, "omega", to=1.1, phase="integral")
    squared = casbvp.Model(["x", "v"], lambda t, y, p: [y["v"], p["g"] * ca.cos(p["w"] ** 2 * t)
                                                       - 0.1 * y["v"] - y["x"]], {"g": 0.5, "w": 1.0})
    forced = casbvp.periodic(squared, period=2 * math.pi, segments=20)
    with pytest.raises(casbvp.InputError, match="the forcing period changes with 'w' in a way casbvp cannot infer"):
        casbvp.continuation(forced, "w", to=1.1)
    # The amplitude of the forcing does not change its period: a branch in it keeps T.
    branch = casbvp.continuation(forced, "g", to=1.0)
    assert branch.attrs["stop"] == "target reached"
    np.testing.assert_allclose(branch["period"], 2 * math.pi, rtol=1e-15)
    # Linear: the response amplitude is proportional to g.
    np.testing.assert_allclose(branch["amplitude_x"] / branch["g"], branch["amplitude_x"].iloc[0] / 0.5, rtol=1e-8)


def _brusselator():
    return casbvp.Model(["x", "y"], lambda t, y, p: [p["A"] - (p["B"] + 1) * y["x"] + y["x"] ** 2 * y["y"],
                                                     p["B"] * y["x"] - y["x"] ** 2 * y["y"]], {"A": 1.0, "B": 1.5})


@pytest.mark.parametrize("s, omega", [(-1.0, 1.0), (0.5, 2.0), (-0.3, 3.0)])
def test_first_lyapunov_coefficient_of_the_hopf_normal_form(s, omega):
    # x' = μx - ωy + s·x·r², y' = ωx + μy + s·y·r²: z' = (μ + iω)z + s·z|z|², and with Kuznetsov's
    # unit eigenvector (z = (x + iy)/√2 in his coordinates) l₁ = 2s/ω exactly.
    model = casbvp.Model(["x", "y"], lambda t, y, p: [
        p["mu"] * y["x"] - p["w"] * y["y"] + p["s"] * y["x"] * (y["x"] ** 2 + y["y"] ** 2),
        p["w"] * y["x"] + p["mu"] * y["y"] + p["s"] * y["y"] * (y["x"] ** 2 + y["y"] ** 2)],
        {"mu": -0.5, "s": s, "w": omega})
    branch = casbvp.continuation(model, "mu", to=0.5, guess=[0.0, 0.0])
    hopf = [e for e in branch.attrs["events"] if e["kind"] == "hopf"]
    assert len(hopf) == 1 and abs(hopf[0]["mu"]) < 1e-12
    assert hopf[0]["lyapunov_coefficient"] == pytest.approx(2 * s / omega, rel=1e-12)
    assert hopf[0]["criticality"] == ("supercritical" if s < 0 else "subcritical")


def test_brusselator_criticality_agrees_with_the_orbit_branch_born_there():
    model = _brusselator()
    branch = casbvp.continuation(model, "B", to=3.0, guess=[1.0, 1.5], params={"A": 1.0, "B": 1.5})
    hopf = [e for e in branch.attrs["events"] if e["kind"] == "hopf"][0]
    assert hopf["criticality"] == "supercritical" and hopf["lyapunov_coefficient"] < 0
    # Supercritical: the small orbit lies on the unstable side (B > 2) and is stable.
    orbit = casbvp.hopf_orbit(model, hopf, "B", params={"A": 1.0, "B": 1.5})
    assert orbit.params["B"] > hopf["B"] and orbit.stability == "stable"


# -- two-parameter curves --------------------------------------------------------------------------
def _hopf_event(model, param, to, **kwargs):
    branch = casbvp.continuation(model, param, to=to, **kwargs)
    return [e for e in branch.attrs["events"] if e["kind"] == "hopf"][0]


@pytest.mark.parametrize("to", [2.0, 0.5])
def test_brusselator_hopf_curve_is_b_equals_one_plus_a_squared(to):
    model = _brusselator()
    hopf = _hopf_event(model, "B", 3.0, guess=[1.0, 1.5], params={"A": 1.0, "B": 1.5})
    curve = casbvp.continuation(model, ("A", "B"), to=to, start=hopf, params={"A": 1.0})
    assert curve.attrs["stop"] == "target reached" and curve.attrs["kind"] == "hopf_curve"
    assert curve["A"].iloc[-1] == to and len(curve) >= 5
    np.testing.assert_allclose(curve["B"], 1 + curve["A"] ** 2, rtol=0, atol=1e-8)
    np.testing.assert_allclose(curve["omega"], curve["A"], rtol=1e-8)  # ω² = det J = A² on the curve
    assert (curve["criticality"] == "supercritical").all()


def test_chain_hopf_curve_against_the_eigenvalue_crossing():
    from scipy.optimize import brentq

    model = casbvp.load_system("hopf-2dof").model
    hopf = _hopf_event(model, "beta[1]", 0.3, params={"beta[1]": 0.0})
    curve = casbvp.continuation(model, ("c[2]", "beta[1]"), to=0.5, start=hopf, params={"beta[1]": 0.0},
                                at=np.linspace(0.1, 0.45, 8))
    assert curve.attrs["stop"] == "target reached" and len(curve) >= 10

    def crossing(c2):
        def largest(beta):
            p = model.param_values({"c[2]": c2, "beta[1]": beta})
            return float(np.max(np.linalg.eigvals(model.jacobian(0.0, np.zeros(4), p)).real))
        return brentq(largest, 0.0, 2.0, xtol=1e-15)

    for _, row in curve.iterrows():
        assert abs(row["beta[1]"] - crossing(row["c[2]"])) <= 1e-8
    assert (curve["criticality"] == "supercritical").all()  # the cubic dampers: soft everywhere
    assert not [e for e in curve.attrs["events"] if e["kind"] == "bautin"]


def test_bautin_point_where_the_lyapunov_coefficient_changes_sign():
    # r' = μr + νr³ - r⁵ in Cartesian form: the Hopf curve is μ = 0, with l₁ = 2ν/ω (ω = 1).
    def rhs(t, y, p):
        r2 = y["x"] ** 2 + y["y"] ** 2
        g = p["nu"] * r2 - r2 ** 2
        return [p["mu"] * y["x"] - y["y"] + g * y["x"], y["x"] + p["mu"] * y["y"] + g * y["y"]]

    model = casbvp.Model(["x", "y"], rhs, {"mu": -0.5, "nu": -1.0})
    hopf = _hopf_event(model, "mu", 0.5, guess=[0.0, 0.0])
    curve = casbvp.continuation(model, ("nu", "mu"), to=1.0, start=hopf, params={"mu": 0.0, "nu": -1.0})
    assert curve.attrs["stop"] == "target reached"
    np.testing.assert_allclose(curve["mu"], 0.0, atol=1e-12)
    bautin = [e for e in curve.attrs["events"] if e["kind"] == "bautin"]
    assert len(bautin) == 1 and abs(bautin[0]["nu"]) < 1e-10
    assert set(curve.loc[curve["nu"] < 0, "criticality"]) == {"supercritical"}
    assert set(curve.loc[curve["nu"] > 0, "criticality"]) == {"subcritical"}


def test_fold_curves_with_a_cusp_and_a_bogdanov_takens_point():
    # x' = β1 + β2 x - x³: folds where β2 = 3x², β1 = -2x³; the cusp at the origin.
    cusp_model = casbvp.Model(["x"], lambda t, y, p: [p["b1"] + p["b2"] * y["x"] - y["x"] ** 3], {"b1": -1.0, "b2": 1.0})
    branch = casbvp.continuation(cusp_model, "b1", to=1.0, guess=[-1.2], params={"b1": -1.0, "b2": 1.0})
    fold = [e for e in branch.attrs["events"] if e["kind"] == "fold"][0]
    curve = casbvp.continuation(cusp_model, ("b1", "b2"), to=-1.0, start=fold, params={"b2": 1.0}, max_steps=400)
    cusp = [e for e in curve.attrs["events"] if e["kind"] == "cusp"]
    assert len(cusp) == 1 and abs(cusp[0]["b1"]) < 1e-10 and abs(cusp[0]["b2"]) < 1e-6
    np.testing.assert_allclose(curve["b1"], -2 * curve["x"] ** 3, atol=1e-10)
    np.testing.assert_allclose(curve["b2"], 3 * curve["x"] ** 2, atol=1e-10)
    # x' = y, y' = β1 + β2 x + x² - xy: the fold curve β1 = β2²/4 has a Bogdanov-Takens point at 0.
    bt_model = casbvp.Model(["x", "y"], lambda t, y, p: [y["y"], p["b1"] + p["b2"] * y["x"] + y["x"] ** 2
                                                          - y["x"] * y["y"]], {"b1": -1.0, "b2": -1.0})
    branch = casbvp.continuation(bt_model, "b1", to=1.0, guess=[1.6, 0.0], params={"b1": -1.0, "b2": -1.0})
    fold = [e for e in branch.attrs["events"] if e["kind"] == "fold"][0]
    assert fold["b1"] == pytest.approx(0.25, abs=1e-9)
    curve = casbvp.continuation(bt_model, ("b2", "b1"), to=1.0, start=fold, params={"b1": 0.25})
    np.testing.assert_allclose(curve["b1"], curve["b2"] ** 2 / 4, atol=1e-10)
    bt = [e for e in curve.attrs["events"] if e["kind"] == "bogdanov_takens"]
    assert len(bt) == 1 and abs(bt[0]["b2"]) < 1e-10 and abs(bt[0]["b1"]) < 1e-10


def test_two_parameter_bad_input():
    model = _brusselator()
    hopf = _hopf_event(model, "B", 3.0, guess=[1.0, 1.5], params={"A": 1.0, "B": 1.5})
    with pytest.raises(casbvp.InputError, match="two different parameters, got 'A' twice"):
        casbvp.continuation(model, ("A", "A"), to=2.0, start=hopf)
    with pytest.raises(casbvp.InputError, match="starts at a Hopf or fold event"):
        casbvp.continuation(model, ("A", "B"), to=2.0)
    with pytest.raises(casbvp.InputError, match="unknown parameter"):
        casbvp.continuation(model, ("A", "C"), to=2.0, start=hopf)
    with pytest.raises(casbvp.InputError, match="give `param` as two names"):
        casbvp.continuation(model, "A", to=2.0, start=hopf)


# -- period doubling and branch switching ------------------------------------------------------------
A_ROSSLER = B_ROSSLER = 0.2


def _rossler():
    return casbvp.Model(["x", "y", "z"], lambda t, y, p: [-y["y"] - y["z"], y["x"] + p["a"] * y["y"],
                                                          p["b"] + y["z"] * (y["x"] - p["c"])],
                        {"a": A_ROSSLER, "b": B_ROSSLER, "c": 2.5})


def _rossler_rhs(c):
    def f(t, w):
        x, y, z = w[:3]
        dw = [-y - z, x + A_ROSSLER * y, B_ROSSLER + z * (x - c)]
        if w.size == 3:
            return dw
        a = np.array([[0.0, -1.0, -1.0], [1.0, A_ROSSLER, 0.0], [z, 0.0, x - c]])
        return np.concatenate([dw, (a @ w[3:].reshape(3, 3)).reshape(-1)])
    return f


def _rossler_return(u, c, returns=1):
    """From (x, 0, z) on the plane y = 0 (crossed upwards) to its ``returns``-th return: the point,
    the time, and the monodromy matrix over that time."""
    def section(t, w):
        return w[1]
    section.direction = 1.0
    w = np.concatenate([[u[0], 0.0, u[1]], np.eye(3).reshape(-1)])
    elapsed = 0.0
    for _ in range(returns):
        # Leave the plane first (0.5 s is well under a period), then stop at the next crossing.
        start = solve_ivp(_rossler_rhs(c), (0.0, 0.5), w, **TIGHT)
        run = solve_ivp(_rossler_rhs(c), (0.5, 20.0), start.y[:, -1], events=section, **TIGHT)
        elapsed += run.t_events[0][0]
        w = run.y_events[0][0]
    return np.array([w[0], w[2]]), elapsed, w[3:].reshape(3, 3)


def _rossler_orbit(guess, c, returns=1):
    u = fsolve(lambda u: _rossler_return(u, c, returns)[0] - u, guess, xtol=1e-13)
    _, T, monodromy = _rossler_return(u, c, returns)
    return u, T, monodromy


@pytest.fixture(scope="module")
def rossler_branch():
    orbit = casbvp.periodic(_rossler(), guess=[1.0, 1.0, 0.0])
    return orbit, casbvp.continuation(orbit, "c", to=3.5)


# Slow (~12 s idle: the Rössler branch and scipy's monodromy at 1e-12 in a brentq).  By default
# docs/bifurcation.md's examples run the Duffing folds and the pitchfork switch; this and the next
# test show the period doubling against an independent computation.
@pytest.mark.slow
def test_period_doubling_of_the_rossler_orbit_against_its_monodromy(rossler_branch):
    from scipy.optimize import brentq

    _, branch = rossler_branch
    doubling = [e for e in branch.attrs["events"] if e["kind"] == "period_doubling"]
    assert len(doubling) == 1 and doubling[0]["multiplier"][0] == pytest.approx(-1.0, abs=1e-9)
    assert doubling[0]["error_estimate"] <= 0.5e-8
    guess = [-4.0, 0.03]

    def flip(c):
        nonlocal guess
        guess, _, monodromy = _rossler_orbit(guess, c)
        return float(np.linalg.det(monodromy + np.eye(3)))  # 2(1 + μ2)(1 + μ3)

    reference = brentq(flip, 2.82, 2.84, xtol=1e-13)
    assert abs(doubling[0]["c"] - reference) <= 1e-8 * (1 + reference)
    before = branch[branch["c"] < reference]
    after = branch[branch["c"] > reference]
    assert (before["stability"] == "stable").all() and (after["stability"] == "unstable").all()


# Slow (~14 s idle: the doubled branch and scipy's second return map).
@pytest.mark.slow
def test_switch_at_the_period_doubling_onto_the_doubled_orbit(rossler_branch):
    orbit, branch = rossler_branch
    doubling = [e for e in branch.attrs["events"] if e["kind"] == "period_doubling"][0]
    doubled = casbvp.continuation(orbit, "c", to=3.2, switch=doubling, at=[3.0])
    assert doubled.attrs["stop"] == "target reached"
    # The first point is one step (ds) off the period-doubling point along the new branch.
    assert doubled["period"].iloc[0] == pytest.approx(2 * doubling["period"], rel=1e-4)
    assert doubled["c"].iloc[0] == pytest.approx(doubling["c"], abs=1e-3)
    assert doubled["error_estimate"].max() <= 0.5e-8
    row = doubled[doubled["label"] == 3.0].iloc[0]
    # The doubled orbit at c = 3 as the fixed point of the second return to y = 0.
    _, T, monodromy = _rossler_orbit([-4.0, 0.03], 3.0, returns=2)
    single, _, _ = _rossler_orbit([-4.0, 0.03], 3.0, returns=1)
    assert abs(_rossler_return(single, 3.0)[1] * 2 - T) > 1e-3  # not the period-1 orbit taken twice
    assert row["period"] == pytest.approx(T, rel=1e-8)
    assert row["stability"] == "stable" and np.sort(np.abs(np.linalg.eigvals(monodromy)))[1] < 1.0


def test_switch_at_a_pitchfork_onto_the_other_branch():
    model = casbvp.Model(["x"], lambda t, y, p: [p["lam"] * y["x"] - y["x"] ** 3], {"lam": -1.0})
    branch = casbvp.continuation(model, "lam", to=1.0, guess=[0.0], params={"lam": -1.0})
    point = [e for e in branch.attrs["events"] if e["kind"] == "branch_point"][0]
    other = casbvp.continuation(model, "lam", to=1.0, switch=point, params={"lam": -1.0})
    assert other.attrs["stop"] == "target reached"
    assert np.all(np.abs(other["x"]) > 0) and abs(abs(other["x"].iloc[-1]) - 1.0) < 1e-9
    np.testing.assert_allclose(other["x"] ** 2, other["lam"], atol=1e-8)  # x = ±√λ
    assert (other["stability"] == "stable").all() and (branch.loc[branch["lam"] > 1e-6, "stability"] == "unstable").all()
    with pytest.raises(casbvp.InputError, match="no branch to switch to there"):
        casbvp.continuation(model, "lam", to=1.0, switch={"kind": "fold", "lam": 0.0}, params={"lam": -1.0})


# -- a torus bifurcation and a pitchfork of orbits, exactly -----------------------------------------
# Plane 1 carries the orbit: r1' = r1(1 - r1²) in polar form, the unit circle of period 2π with the
# multipliers 1 and e^{-4π}, whatever the other states do while they stay at rest.
OMEGA_TORUS = 0.37 * math.sqrt(2)  # an irrational rotation: no resonance at the crossing


def _plane1(y):
    r2 = y["x1"] ** 2 + y["y1"] ** 2
    return [-y["y1"] + y["x1"] * (1 - r2), y["x1"] + y["y1"] * (1 - r2)]


def _unit_circle(extra):
    def circle(t):
        t = np.asarray(t)
        return np.vstack([np.cos(t), np.sin(t), *([np.zeros_like(t)] * extra)])
    return circle, 2 * math.pi


def test_neimark_sacker_point_of_an_orbit_at_its_exact_value_and_multiplier():
    # Plane 2 at rest linearizes to eigenvalues ν ± iω, so the orbit's other multipliers are
    # e^{2π(ν ± iω)}: a complex pair through the unit circle at exactly ν = 0, at angle ±2πω.
    def f(t, y, p):
        s2 = y["x2"] ** 2 + y["y2"] ** 2
        return [*_plane1(y), p["nu"] * y["x2"] - p["omega"] * y["y2"] - y["x2"] * s2,
                p["omega"] * y["x2"] + p["nu"] * y["y2"] - y["y2"] * s2]
    model = casbvp.Model(["x1", "y1", "x2", "y2"], f, {"nu": -0.3, "omega": OMEGA_TORUS})
    orbit = casbvp.periodic(model, guess=_unit_circle(2))
    branch = casbvp.continuation(orbit, "nu", to=0.3)
    assert branch.attrs["stop"] == "target reached"
    torus = [e for e in branch.attrs["events"] if e["kind"] == "neimark_sacker"]
    assert len(torus) == 1 and abs(torus[0]["nu"]) <= 1e-8
    assert not [e for e in branch.attrs["events"] if e["kind"] in ("fold", "branch_point", "period_doubling")]
    crossing = complex(*torus[0]["multiplier"])
    assert abs(crossing) == pytest.approx(1.0, abs=1e-8)
    angle = math.atan2(crossing.imag, crossing.real)
    # The pair is e^{±2πiω}: either sign of the angle, modulo 2π.
    assert min(abs(math.remainder(angle - sign * 2 * math.pi * OMEGA_TORUS, 2 * math.pi)) for sign in (1, -1)) <= 1e-6
    assert (branch.loc[branch["nu"] < 0, "stability"] == "stable").all()
    assert (branch.loc[branch["nu"] > 0, "stability"] == "unstable").all()


def test_switch_at_a_branch_point_of_orbits_onto_the_other_branch():
    # z' = z(ν - z²) beside plane 1: the orbit with z = 0 has the multiplier e^{2πν}, through +1 at
    # ν = 0, where the orbits with z = ±√ν (multiplier e^{-4πν}) branch off: a pitchfork of orbits.
    model = casbvp.Model(["x1", "y1", "z"], lambda t, y, p: [*_plane1(y), y["z"] * (p["nu"] - y["z"] ** 2)],
                         {"nu": -0.3})
    orbit = casbvp.periodic(model, guess=_unit_circle(1))
    branch = casbvp.continuation(orbit, "nu", to=0.3)
    points = [e for e in branch.attrs["events"] if e["kind"] == "branch_point"]
    assert len(points) == 1 and points[0]["located"] and abs(points[0]["nu"]) <= 1e-8
    assert points[0]["multiplier"] == [pytest.approx(1.0, abs=1e-7), 0.0]
    other = casbvp.continuation(orbit, "nu", to=0.3, switch=points[0], at=[0.1])
    assert other.attrs["stop"] == "target reached"
    z = other["z(0)"]
    assert (np.sign(z) == np.sign(z.iloc[-1])).all() and (z != 0).all()  # one side of the pitchfork
    for nu in (0.1, 0.3):
        row = other[other["nu"] == nu].iloc[0]
        assert abs(abs(row["z(0)"]) - math.sqrt(nu)) <= 1e-8
        assert row["period"] == pytest.approx(2 * math.pi, abs=1e-8)
    assert (other["stability"] == "stable").all()


def test_special_points_carry_the_eigenvalue_or_multiplier_that_crossed(duffing_response):
    fold_model = casbvp.Model(["x"], lambda t, y, p: [p["mu"] - y["x"] ** 2], {"mu": 1.0})
    branch = casbvp.continuation(fold_model, "mu", to=-1.0, guess=[1.0])
    fold = [e for e in branch.attrs["events"] if e["kind"] == "fold"][0]
    assert abs(fold["eigenvalue"][0]) < 1e-4 and fold["eigenvalue"][1] == 0.0  # -2x at x ≈ 0
    for fold in [e for e in duffing_response.attrs["events"] if e["kind"] == "fold"]:
        assert fold["multiplier"] == [pytest.approx(1.0, abs=1e-6), 0.0]  # a cyclic fold: a multiplier through +1


# -- curves of special points of orbits ----------------------------------------------------------------
BAUTIN_FILE = """title = "Bautin normal form"
[model]
kind = "ode"
states = ["x", "y"]
[model.rhs]
x = "x*(b1 + b2*(x^2 + y^2) - (x^2 + y^2)^2) - y"
y = "y*(b1 + b2*(x^2 + y^2) - (x^2 + y^2)^2) + x"
[params]
b1 = -0.2
b2 = 1.0
[periodic]
guess = [0.9, 0.0]
period = 6.283185307179586
"""


def test_cyclic_fold_curve_of_the_bautin_normal_form_from_the_command_line(tmp_path, capsys):
    # r' = r(b1 + b2 r² - r⁴), θ' = 1: cycles where b1 + b2 r² - r⁴ = 0, which fold where b1 = -b2²/4,
    # at r² = b2/2, with period 2π.
    import pandas as pd

    from casbvp.cli import main

    path = tmp_path / "bautin.toml"
    path.write_text(BAUTIN_FILE)
    out = tmp_path / "out"
    main(["continue", str(path), "--of", "periodic", "--param", "b1", "--to", "-0.3", "--max-steps", "12",
          "--curve", "fold", "--along", "b2", "--along-to", "2", "--out", str(out), "-q"])
    curve = pd.read_csv(out / "curve" / "branch.csv")
    assert curve["b2"].iloc[0] == pytest.approx(1.0, abs=1e-12) and curve["b2"].iloc[-1] == pytest.approx(2.0, abs=1e-12)
    assert np.max(np.abs(curve["b1"] + curve["b2"] ** 2 / 4)) <= 1e-8
    assert np.max(np.abs(curve["amplitude_x"] - np.sqrt(curve["b2"] / 2))) <= 1e-8
    assert np.max(np.abs(curve["half_range_y"] - np.sqrt(curve["b2"] / 2))) <= 1e-8  # refined like the amplitude
    assert np.max(np.abs(curve["period"] - 2 * np.pi)) <= 1e-8 * 2 * np.pi
    assert (curve["error_estimate"] <= 1e-8).all()
    assert (out / "boundary.png").exists()


def twisted_band_model():
    """A unit circle (period 2π) whose transverse plane (r - 1, z) turns half a turn per period:
    the monodromy is R(π)·diag(e^{2πa}, e^{-2π}), so a multiplier passes -1 exactly where
    a = nu - mu² vanishes -- a curve of period doublings nu = mu²."""
    xi, c, s = "(sqrt(x^2 + y^2) - 1)", "(x/sqrt(x^2 + y^2))", "(y/sqrt(x^2 + y^2))"
    a = "(nu - mu^2)"
    dxi = f"(-0.5*z + 0.5*({a} - 1)*{xi} + 0.5*({a} + 1)*({c}*{xi} + {s}*z))"
    dz = f"(0.5*{xi} + 0.5*({a} - 1)*z + 0.5*({a} + 1)*({s}*{xi} - {c}*z))"
    return casbvp.Model(["x", "y", "z"], {"x": f"{dxi}*{c} - y", "y": f"{dxi}*{s} + x", "z": dz},
                        params={"nu": -0.05, "mu": 0.0})


def test_period_doubling_curve_is_exact_on_the_twisted_band():
    # With q' = (mu - 0.5)q, a multiplier e^{2π(mu - 0.5)} passes +1 on the curve at mu = 0.5,
    # nu = 0.25: a fold-flip point.
    twisted = twisted_band_model()
    model = casbvp.Model(["x", "y", "z", "q"], {**twisted.equations, "q": "(mu - 0.5)*q"},
                         params={"nu": -0.05, "mu": 0.0})
    # sqrt(x² + y²) has no finite Jacobian at the origin, where the default step is chosen: give it.
    orbit = casbvp.periodic(model, guess=[1.0, 0.0, 0.0, 0.0], period=2 * np.pi, segments=20, integrator="rk8",
                            step=0.05)
    branch = casbvp.continuation(orbit, "nu", to=0.05, max_steps=20)
    (event,) = [e for e in branch.attrs["events"] if e["kind"] == "period_doubling"]
    assert abs(event["nu"]) <= 1e-9  # located to a tenth of the accuracy (the bracket may decide it)
    curve = casbvp.continuation(orbit, ("mu", "nu"), start=event, to=0.6, max_steps=40)
    assert curve.attrs["stop"] == "target reached" and curve.attrs["kind"] == "period_doubling_curve"
    assert np.max(np.abs(curve["nu"] - curve["mu"] ** 2)) <= 1e-8
    assert np.max(np.abs(curve["period"] - 2 * np.pi)) <= 1e-8 * 2 * np.pi
    assert (curve["error_estimate"] <= 1e-8).all()
    (point,) = [e for e in curve.attrs["events"] if e["kind"] == "fold_flip"]
    assert abs(point["mu"] - 0.5) <= 1e-9 * (1 + 0.5) and abs(point["nu"] - 0.25) <= 1e-8
    assert point["multiplier"][0] == pytest.approx(1.0, abs=1e-8)


def test_fold_flip_point_on_a_curve_of_cyclic_folds():
    """A codimension-two point where a second multiplier reaches the unit circle, exactly: the
    Bautin cycle (folds at b1 = -b2²/4) with the twisted band's transverse plane at the rate
    b2 - 1.5, so that a multiplier -e^{2π(b2 - 1.5)} passes -1 on the fold curve at b2 = 1.5,
    b1 = -0.5625 (the twisted band's own test below has the fold-flip of a period-doubling curve)."""
    r2, a = "(x^2 + y^2)", "(b2 - 1.5)"
    c, s, g = f"(x/sqrt{r2})", f"(y/sqrt{r2})", f"(b1 + b2*{r2} - {r2}^2)"
    flip = casbvp.Model(["x", "y", "u", "w"],
                        {"x": f"x*{g} - y", "y": f"y*{g} + x",
                         "u": f"0.5*(({a} - 1) + ({a} + 1)*{c})*u + 0.5*(-1 + ({a} + 1)*{s})*w",
                         "w": f"0.5*(1 + ({a} + 1)*{s})*u + 0.5*(({a} - 1) - ({a} + 1)*{c})*w"},
                        params={"b1": -0.2, "b2": 1.0})
    orbit = casbvp.periodic(flip, guess=[0.85, 0.0, 0.0, 0.0], period=2 * np.pi, segments=20, integrator="rk8",
                            step=0.05)
    branch = casbvp.continuation(orbit, "b1", to=-0.3, max_steps=30)
    fold = next(e for e in branch.attrs["events"] if e["kind"] == "fold")
    curve = casbvp.continuation(orbit, ("b2", "b1"), start=fold, to=1.6, max_steps=40)
    (point,) = [e for e in curve.attrs["events"] if e["kind"] == "fold_flip"]
    # Located to a tenth of the accuracy, like every zero of a test function.
    assert abs(point["b2"] - 1.5) <= 1e-9 * (1 + 1.5) and abs(point["b1"] + 0.5625) <= 1e-8
    assert point["multiplier"][0] == pytest.approx(-1.0, abs=1e-8)


def test_orbit_curve_bad_input(capsys, tmp_path):
    model = twisted_band_model()
    orbit = casbvp.periodic(model, guess=[1.0, 0.0, 0.0], period=2 * np.pi, segments=20, integrator="rk8", step=0.05)
    with pytest.raises(casbvp.InputError, match="starts at a fold, period-doubling or Neimark-Sacker event"):
        casbvp.continuation(orbit, ("mu", "nu"), start={"kind": "hopf"}, to=1.0)
    with pytest.raises(casbvp.InputError, match="unknown parameter 'eta'"):
        casbvp.continuation(orbit, ("eta", "nu"), start={"kind": "period_doubling", "nodes": [], "nu": 0.0}, to=1.0)
    from casbvp.cli import main

    path = tmp_path / "bautin.toml"
    path.write_text(BAUTIN_FILE)
    code = main(["continue", str(path), "--of", "equilibrium", "--param", "b1", "--to", "0.1",
                 "--curve", "period_doubling", "--along", "b2", "--along-to", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "goes with --of periodic" in err[0]


def test_an_orbit_branch_that_runs_into_its_hopf_point_ends_there():
    # The Bautin normal form's small unstable cycles shrink to the equilibrium as b1 -> 0-: the
    # branch ends there and says so, where before it turned back through a fold that is none.
    model = casbvp.Model(["x", "y"], {"x": "x*(b1 + b2*(x^2 + y^2) - (x^2 + y^2)^2) - y",
                                      "y": "y*(b1 + b2*(x^2 + y^2) - (x^2 + y^2)^2) + x"},
                         params={"b1": -0.2, "b2": 1.0})
    r2 = (1 - math.sqrt(1 - 0.8)) / 2  # the small cycle: r⁴ - r² + 0.2 = 0
    radius = math.sqrt(r2)
    # Unstable: from the circle itself (a simulation would go to the large stable cycle).
    orbit = casbvp.periodic(model, guess=(lambda t: np.array([radius * np.cos(t), radius * np.sin(t)]), 2 * math.pi))
    assert orbit.success and np.max(np.abs(orbit.y_nodes)) == pytest.approx(radius, rel=1e-8)
    branch = casbvp.continuation(orbit, "b1", to=0.1, max_steps=40)
    assert branch.attrs["stop"].startswith("the orbits shrink onto an equilibrium")
    hopf = float(branch.attrs["stop"].split("≈")[1].split(";")[0])
    assert abs(hopf) <= 1e-3 and branch["b1"].iloc[-1] < 0
    assert not [e for e in branch.attrs["events"] if e["kind"] == "fold"]


# -- curves of Neimark-Sacker (torus) points -----------------------------------------------------------
# Plane 1 carries the unit circle (period 2π, multipliers 1 and e^{-4π}); plane 2 at rest turns at the
# rate ω and grows at ν - μ², so the other multipliers are e^{2π(ν - μ²)}e^{±2πiω}: a Neimark-Sacker
# curve ν = μ² with θ = 2πω along it.  ω = √2/6 puts θ near π/2, where θ = arccos κ is as accurate
# as κ (its error is κ's divided by sin θ).
OMEGA_CURVE = math.sqrt(2) / 6
TORUS_FILE = f"""title = "circle times a rotation"
[model]
kind = "ode"
states = ["x1", "y1", "x2", "y2"]
[model.rhs]
x1 = "-y1 + x1*(1 - x1^2 - y1^2)"
y1 = "x1 + y1*(1 - x1^2 - y1^2)"
x2 = "(nu - mu^2)*x2 - omega*y2 - x2*(x2^2 + y2^2)"
y2 = "omega*x2 + (nu - mu^2)*y2 - y2*(x2^2 + y2^2)"
[params]
nu = -0.3
mu = 0.0
omega = {OMEGA_CURVE!r}
[periodic]
guess = [1.0, 0.0, 0.0, 0.0]
period = 6.283185307179586
"""


def _theta_bound(kappa, accuracy=1e-8):
    """How far θ = arccos κ may be off when κ meets the accuracy (relative to 1 + |κ|)."""
    return accuracy * (1 + np.abs(kappa)) / np.sqrt(1 - np.asarray(kappa) ** 2)


def test_neimark_sacker_curve_of_a_cycle_times_a_rotation_from_the_command_line(tmp_path, capsys):
    import pandas as pd

    from casbvp.cli import main

    path = tmp_path / "torus.toml"
    path.write_text(TORUS_FILE)
    out = tmp_path / "out"
    code = main(["continue", str(path), "--of", "periodic", "--param", "nu", "--to", "0.3", "--curve",
                 "neimark_sacker", "--along", "mu", "--along-to", "0.8", "--out", str(out), "-q"])
    assert code == 0
    (event,) = [e for e in pd.read_json(out / "events.json", typ="series")["events"] if e["kind"] == "neimark_sacker"]
    assert abs(event["nu"]) <= 1e-9  # located to a tenth of the accuracy
    curve = pd.read_csv(out / "curve" / "branch.csv")
    assert len(curve) >= 5 and curve["mu"].iloc[-1] == pytest.approx(0.8, abs=1e-12)
    # ν and κ are unknowns of the curve: each within the accuracy relative to 1 + |value|.
    assert np.max(np.abs(curve["nu"] - curve["mu"] ** 2) / (1 + curve["nu"])) <= 1e-8
    kappa = math.cos(2 * math.pi * OMEGA_CURVE)
    assert np.max(np.abs(curve["kappa"] - kappa)) <= 1e-8 * (1 + abs(kappa))
    assert np.max(np.abs(curve["theta"] - 2 * math.pi * OMEGA_CURVE)) <= _theta_bound(kappa)  # 1.1e-8
    assert np.max(np.abs(curve["rotation_number"] - OMEGA_CURVE)) <= _theta_bound(kappa) / (2 * math.pi)
    assert np.max(np.abs(curve["period"] - 2 * np.pi)) <= 1e-8 * 2 * np.pi
    assert (curve["error_estimate"] <= 1e-8).all()
    assert not [e for e in pd.read_json(out / "curve" / "events.json", typ="series")["events"]
                if e["kind"].startswith("resonance")]  # θ is constant: no resonance on the way
    assert (out / "boundary.png").exists()
    printed = capsys.readouterr().out
    assert "neimark sacker curve branch in (mu, nu)" in printed and "target reached" in printed


def twisted_torus_model(twist=True, beta=0.3, mu_resonance=0.5):
    """Plane 1's unit circle with plane 2 linear in a frame that turns half a turn per period (``twist``)
    or not: w' = K/2·w + R(φ/2)·C·R(-φ/2)·w, C = [[a, -1], [c, a]], a = ν - μ², c = β²(1 - μ/μ_R), φ the
    angle on the circle (cos φ = x1, sin φ = y1 on it).  Its monodromy is -exp(2πC) (twisted) or
    exp(2πC), with eigenvalues ∓e^{2πa}e^{±2πi√c}: a Neimark-Sacker curve ν = μ² with θ = π - 2π√c
    (twisted) or 2π√c, which reaches a 1:2 (1:1) resonance at μ = μ_R, where C is a Jordan block, and
    beyond it real multipliers (a neutral saddle) on ν = μ²."""
    def f(t, y, p):
        r2 = y["x1"] ** 2 + y["y1"] ** 2
        a = p["nu"] - p["mu"] ** 2
        c = beta ** 2 * (1 - p["mu"] / mu_resonance)
        P, Q = (c - 1) / 2, (c + 1) / 2  # C = aI + P·[[0, 1], [1, 0]] + Q·[[0, -1], [1, 0]]
        cos, sin, turn = (y["x1"], y["y1"], 0.5) if twist else (1.0, 0.0, 0.0)
        return [-y["y1"] + y["x1"] * (1 - r2), y["x1"] + y["y1"] * (1 - r2),
                (a - P * sin) * y["x2"] + (P * cos - Q - turn) * y["y2"],
                (Q + turn + P * cos) * y["x2"] + (a + P * sin) * y["y2"]]
    return casbvp.Model(["x1", "y1", "x2", "y2"], f, {"nu": -0.1, "mu": 0.0})


def _torus_curve(model, **options):
    orbit = casbvp.periodic(model, guess=_unit_circle(2))
    branch = casbvp.continuation(orbit, "nu", to=0.1)
    (event,) = [e for e in branch.attrs["events"] if e["kind"] == "neimark_sacker"]
    return orbit, event, casbvp.continuation(orbit, ("mu", "nu"), start=event, to=0.8, **options)


def _assert_stops_at_resonance(stop: str, q: int, mu_r: float):
    # The stop names the resonance where the curve ends, located to the accuracy (1e-8) on ν = μ².
    found = re.match(rf"1:{q} resonance at mu = ([-+0-9.e]+), nu = ([-+0-9.e]+)", stop)
    assert found, stop
    mu, nu = map(float, found.groups())
    assert abs(mu - mu_r) <= 1e-8 and abs(nu - mu_r ** 2) <= 1e-8 * (1 + mu_r ** 2)


def test_neimark_sacker_curve_ends_at_its_one_to_two_resonance():
    beta, mu_r = 0.3, 0.5
    _, _, curve = _torus_curve(twisted_torus_model(beta=beta, mu_resonance=mu_r))
    assert curve.attrs["kind"] == "neimark_sacker_curve"
    stop = curve.attrs["stop"]
    _assert_stops_at_resonance(stop, 2, mu_r)
    assert "ends here" in stop
    events = {e["kind"]: e for e in curve.attrs["events"]}
    # 1:q where θ = π - 2π√c reaches 2π/q: √c = 1/2 - 1/q, at μ = μ_R(1 - (1/2 - 1/q)²/β²).  Along the
    # curve |dκ/dμ| > 2, so an event's μ is off by at most half κ's error (the accuracy, 2e-8 at |κ| = 1).
    for q in (4, 3, 2):
        event = events[f"resonance_1_{q}"]
        exact = mu_r * (1 - (0.5 - 1 / q) ** 2 / beta ** 2)
        assert abs(event["mu"] - exact) <= 1e-8
        assert abs(event["nu"] - exact ** 2) <= 1e-8 * (1 + exact ** 2)
        assert abs(event["kappa"] - math.cos(2 * math.pi / q)) <= 1e-8 * (1 + abs(event["kappa"]))
    # The curve ends on the resonance: its last row is that point, and no row is a neutral saddle.
    last = curve.iloc[-1]
    # A row's event lists every event of the step that led to it (1:3 too, after a long step).
    assert "resonance_1_2" in last["event"].split(",") and last["mu"] == pytest.approx(events["resonance_1_2"]["mu"], abs=1e-9)
    assert abs(last["kappa"] + 1) <= 2e-8
    assert abs(last["theta"] - math.pi) <= math.sqrt(2 * 2e-8)  # θ ≈ π - √(2(1 + κ)) there
    assert (curve["kappa"] >= -1 - 2e-8).all() and (curve["mu"] <= mu_r + 1e-8).all()
    assert np.max(np.abs(curve["nu"] - curve["mu"] ** 2) / (1 + curve["nu"])) <= 1e-8
    inner = curve.iloc[:-1]
    exact = math.pi - 2 * math.pi * np.sqrt(beta ** 2 * (1 - inner["mu"] / mu_r))
    assert np.all(np.abs(inner["theta"] - exact) <= _theta_bound(inner["kappa"]))
    assert (curve["error_estimate"] <= 1e-8).all()


def test_neimark_sacker_curve_ends_at_its_one_to_one_resonance():
    # Untwisted: the pair meets at +1, where the trivial multiplier is too (and the curve of cyclic
    # folds, κ = 1, crosses the curve: a branch point of its equations).
    beta, mu_r = 0.3, 0.5
    _, _, curve = _torus_curve(twisted_torus_model(twist=False, beta=beta, mu_resonance=mu_r))
    _assert_stops_at_resonance(curve.attrs["stop"], 1, mu_r)
    events = {e["kind"]: e for e in curve.attrs["events"]}
    assert "resonance_1_3" not in events  # θ = 2π√c runs from 0.6π down to 0
    exact = mu_r * (1 - (1 / 4) ** 2 / beta ** 2)  # 1:4: √c = 1/4
    assert abs(events["resonance_1_4"]["mu"] - exact) <= 1e-8
    assert abs(events["resonance_1_1"]["mu"] - mu_r) <= 1e-8
    assert abs(curve["kappa"].iloc[-1] - 1) <= 2e-8 and (curve["kappa"] <= 1 + 2e-8).all()
    assert "the curve of cyclic folds crosses it" in curve.attrs["stop"] and "branch_point" in events
    inner = curve.iloc[:-1]
    exact = 2 * math.pi * np.sqrt(beta ** 2 * (1 - inner["mu"] / mu_r))
    assert np.all(np.abs(inner["theta"] - exact) <= _theta_bound(inner["kappa"]))


def test_neimark_sacker_curve_of_a_forced_response():
    # x' = -x + cos t has the response (cos t + sin t)/2 (multiplier e^{-2π}); beside it plane 2 at rest,
    # e^{2π(ν - μ²)}e^{±2πiω}: the forced response's Neimark-Sacker curve ν = μ², θ = 2πω.
    def f(t, y, p):
        a = p["nu"] - p["mu"] ** 2
        return [-y["x"] + ca.cos(t), a * y["x2"] - OMEGA_CURVE * y["y2"], OMEGA_CURVE * y["x2"] + a * y["y2"]]
    model = casbvp.Model(["x", "x2", "y2"], f, {"nu": -0.2, "mu": 0.0})
    orbit = casbvp.periodic(model, period=2 * math.pi)
    branch = casbvp.continuation(orbit, "nu", to=0.2)
    (event,) = [e for e in branch.attrs["events"] if e["kind"] == "neimark_sacker"]
    curve = casbvp.continuation(orbit, ("mu", "nu"), start=event, to=-0.6, max_steps=30)
    assert curve.attrs["stop"] == "target reached" and curve.attrs["forced"]
    assert np.max(np.abs(curve["nu"] - curve["mu"] ** 2) / (1 + curve["nu"])) <= 1e-8
    kappa = math.cos(2 * math.pi * OMEGA_CURVE)
    assert np.max(np.abs(curve["kappa"] - kappa)) <= 1e-8 * (1 + abs(kappa))
    assert np.max(np.abs(curve["theta"] - 2 * math.pi * OMEGA_CURVE)) <= _theta_bound(kappa)
    assert np.max(np.abs(curve["amplitude_x"] - math.sqrt(0.5))) <= 1e-8  # |(cos t + sin t)/2| peaks at 1/√2
    assert (curve["error_estimate"] <= 1e-8).all()


def test_neimark_sacker_curve_bad_input(capsys, tmp_path):
    model = twisted_torus_model()
    orbit, event, _ = _torus_curve(model, max_steps=1)
    with pytest.raises(casbvp.InputError, match="two different parameters"):
        casbvp.continuation(orbit, ("nu", "nu"), start=event, to=0.5)
    real = {**event, "multiplier": [-1.0, 0.0]}
    with pytest.raises(casbvp.InputError, match="is real: a Neimark-Sacker point has a complex pair"):
        casbvp.continuation(orbit, ("mu", "nu"), start=real, to=0.5)
    # At μ = 0.6 the multipliers on ν = μ² are real, -e^{±2π·0.3464}: the equations are solved there by
    # a neutral saddle (κ = -cosh(2.177)), which is no torus bifurcation.
    saddle = casbvp.periodic(model, guess=_unit_circle(2), params={"mu": 0.6, "nu": 0.36})
    fake = {**event, "nodes": saddle.y_nodes.tolist(), "nu": 0.36, "mu": 0.6}
    with pytest.raises(casbvp.InputError, match="neutral saddle"):
        casbvp.continuation(saddle, ("mu", "nu"), start={k: v for k, v in fake.items() if k != "mu"}, to=0.7)
    from casbvp.cli import main

    path = tmp_path / "torus.toml"
    path.write_text(TORUS_FILE)
    for args, message in ((["--of", "equilibrium"], "goes with --of periodic"),
                          (["--of", "periodic", "--along", "nu"], "--along must be another parameter")):
        argv = ["continue", str(path), "--param", "nu", "--to", "0.3", "--curve", "neimark_sacker", "--along", "mu",
                "--along-to", "0.8", *args]
        code = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0], err
