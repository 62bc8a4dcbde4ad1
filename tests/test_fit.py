"""casbvp.fit: parameters from measurements by multiple-shooting least squares."""

import json
import math

import numpy as np
import pandas as pd
import pytest
import scipy.linalg
from scipy import special

import casbvp
from casbvp.cli import main
from casbvp.fit import FitStatus, fit

TRUTH = {"beta[1]": 0.2, "c3[1]": 0.5, "c3[2]": 0.5}
BOUNDS = {"beta[1]": (0.0, 1.0), "c3[1]": (0.0, 5.0), "c3[2]": (0.0, 5.0)}
START = {"beta[1]": 0.15, "c3[1]": 0.3, "c3[2]": 0.8}


def response(model, y0, t, params=None):
    """States at the times t, from RK8 with a step far below the fit's (its own error ~1e-12)."""
    sim = casbvp.simulate(model, y0, (t[0], t[-1]), params=params, integrator="rk8", step=0.01,
                          segments=len(t) - 1)
    return sim(t)


@pytest.fixture(scope="module")
def chain():
    """The bundled hopf-2dof chain (self-excited on mass 1, cubic dampers) over 50 s from x1 = 0.2,
    its displacements sampled every 0.05 s with 1 % noise (of their largest value)."""
    model = casbvp.load_system("hopf-2dof").model
    t = np.linspace(0.0, 50.0, 1001)
    Y = response(model, [0.2, 0.0, 0.0, 0.0], t)
    rng = np.random.default_rng(20240517)
    sigma = 0.01 * np.abs(Y[[0, 2]]).max(axis=1)
    noisy = pd.DataFrame({"t": t, "x1": Y[0] + sigma[0] * rng.standard_normal(t.size),
                          "x2": Y[2] + sigma[1] * rng.standard_normal(t.size)})
    exact = pd.DataFrame({"t": t, "x1": Y[0], "x2": Y[2]})
    return {"model": model, "t": t, "Y": Y, "noisy": noisy, "exact": exact, "sigma": sigma}


@pytest.fixture(scope="module")
def noisy_fit(chain):
    return fit(chain["model"], chain["noisy"], BOUNDS, params=START)


def test_noisy_chain_recovers_the_parameters_within_their_intervals(chain, noisy_fit):
    result = noisy_fit
    assert result.success and result.status is FitStatus.CONVERGED
    assert result.warnings == []
    for name, true in TRUTH.items():
        lo, hi = result.ci[name]
        assert lo < true < hi, (name, result.estimates[name], result.ci[name])
        # The interval is the estimate ± t(0.975, dof) standard errors, dof = measurements - unknowns.
        dof = result.stats["dof"]
        assert dof == 2 * len(chain["t"]) - 7
        assert hi - lo == pytest.approx(2 * special.stdtrit(dof, 0.975) * result.std_errors[name], rel=1e-12)
    # With no sigmas given, the noise level is estimated from the residuals: 2000 residuals
    # determine it to about 1.6 % (the two states' sigmas differ by 30 %, so ~15 % is the margin).
    assert math.sqrt(result.stats["residual_variance"]) == pytest.approx(np.mean(chain["sigma"]), rel=0.2)
    # The verdict's conditions, as reported.
    assert result.stats["max_defect"] <= 1e-9
    assert result.stats["optimality"] <= 1e-3
    for name, error in result.stats["integration_error"].items():
        assert error <= result.stats["integration_target"][name]
    corr = result.correlation.to_numpy()
    assert np.allclose(np.diag(corr), 1.0) and np.allclose(corr, corr.T) and np.all(np.abs(corr) <= 1 + 1e-12)


@pytest.mark.slow
def test_standard_errors_match_the_spread_over_noise_draws(chain):
    """Over 30 noise draws the estimates scatter as their standard errors say, and the intervals
    cover the truth about 95 % of the time (the sample sd of 30 draws is known to about ±13 %)."""
    Y, sigma, t = chain["Y"], chain["sigma"], chain["t"]
    estimates, errors, covered = [], [], []
    for draw in range(30):
        rng = np.random.default_rng(draw)
        data = pd.DataFrame({"t": t, "x1": Y[0] + sigma[0] * rng.standard_normal(t.size),
                             "x2": Y[2] + sigma[1] * rng.standard_normal(t.size)})
        result = fit(chain["model"], data, BOUNDS, params=START)
        assert result.success
        estimates.append([result.estimates[k] for k in TRUTH])
        errors.append([result.std_errors[k] for k in TRUTH])
        covered.append([result.ci[k][0] < v < result.ci[k][1] for k, v in TRUTH.items()])
    spread = np.std(estimates, axis=0, ddof=1)
    assert np.all(np.abs(spread / np.median(errors, axis=0) - 1) <= 0.4), spread / np.median(errors, axis=0)
    assert np.all(np.sum(covered, axis=0) >= 25)  # P(fewer | 95 %) < 2 % per parameter


def test_exact_data_give_the_true_parameters(chain):
    """Without noise the estimates are the truth, to the integration error of the fit (whose target
    is then 1e-8 relative: the standard errors are at the level of that error)."""
    result = fit(chain["model"], chain["exact"], BOUNDS, params=START)
    assert result.status is FitStatus.CONVERGED
    for name, true in TRUTH.items():
        assert result.estimates[name] == pytest.approx(true, abs=1e-6)
    assert np.allclose(result.y_nodes[:, 0], [0.2, 0.0, 0.0, 0.0], atol=1e-7)


def test_start_far_from_the_truth_reaches_the_same_optimum(chain, noisy_fit):
    far = fit(chain["model"], chain["noisy"], BOUNDS, params={"beta[1]": 0.05, "c3[1]": 2.0, "c3[2]": 0.1})
    assert far.success
    for name in TRUTH:
        assert far.estimates[name] == pytest.approx(noisy_fit.estimates[name], abs=1e-3 * noisy_fit.std_errors[name])


def test_nodes_started_from_a_simulation_reach_the_same_optimum(chain, noisy_fit):
    """guess='simulate' starts every node on single shooting's first trajectory, not at the data."""
    simulated = fit(chain["model"], chain["noisy"], BOUNDS, params=START, guess="simulate")
    assert simulated.success
    for name in TRUTH:
        assert simulated.estimates[name] == pytest.approx(noisy_fit.estimates[name],
                                                          abs=1e-3 * noisy_fit.std_errors[name])


def test_reduced_jacobian_matches_finite_differences(chain, noisy_fit):
    """The condensed sensitivities d r / d (y(a), p) against central differences of the same flow map
    marched from y(a) (the shooting nodes' own derivatives are the flow's, cross-checked here)."""
    from casbvp.solvers.shooting import simulate_nodes

    result = noisy_fit
    problem, flow = result._problem, result.flow
    J = result._lin.J
    z0 = np.concatenate([result.y_nodes[:, 0], list(result.estimates.values())])

    def residual(z):
        Y = simulate_nodes(flow, z[:4], problem.q(z[4:]))
        return problem.measurement_residual(Y).ravel()

    for k in range(len(z0)):
        h = 1e-6 * max(1.0, abs(z0[k]))
        dz = np.zeros_like(z0)
        dz[k] = h
        column = (residual(z0 + dz) - residual(z0 - dz)) / (2 * h)
        # Central differences: truncation ~h² times the third derivative, rounding ~eps/h.
        assert np.max(np.abs(column - J[:, k])) <= 1e-6 * np.max(np.abs(J[:, k])), k


def test_linear_model_gives_the_exact_regression():
    """x'' + 2ζωx' + ω²x = f is linear in (x(a), v(a), f): the fit is linear regression on the
    matrix exponential's columns, with its exact estimate and covariance."""
    omega, zeta = 1.3, 0.05
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "f - 2*zeta*omega*v - omega^2*x"},
                         {"f": 0.0, "omega": omega, "zeta": zeta})
    t = np.linspace(0.0, 20.0, 401)
    A = np.array([[0.0, 1.0], [-omega**2, -2 * zeta * omega]])
    columns = []
    for ti in t:
        E = scipy.linalg.expm(A * ti)
        forced = np.linalg.solve(A, (E - np.eye(2)) @ [0.0, 1.0])
        columns.append([E[0, 0], E[0, 1], forced[0]])
    X = np.array(columns)
    truth = np.array([0.3, -0.2, 0.4])
    rng = np.random.default_rng(5)
    x = X @ truth + 0.01 * rng.standard_normal(t.size)
    beta, rss = np.linalg.lstsq(X, x, rcond=None)[:2]
    variance = rss[0] / (t.size - 3)
    cov = variance * np.linalg.inv(X.T @ X)

    result = fit(model, pd.DataFrame({"t": t, "x": x}), {"f": None})
    assert result.success
    # Gauss-Newton on a linear problem: the first step lands on the optimum, the second iteration
    # only confirms it.
    assert result.stats["refinements"][0]["iterations"] <= 2
    se = np.sqrt(np.diag(cov))
    got = np.array([result.initial_state["x"], result.initial_state["v"], result.estimates["f"]])
    # Within the integration error the fit claims: at most 1 % of each standard error.
    assert np.all(np.abs(got - beta) <= 0.02 * se)
    got_se = np.array([result.initial_std_errors["x"], result.initial_std_errors["v"], result.std_errors["f"]])
    assert got_se == pytest.approx(se, rel=1e-3)
    # The band of the fitted x(t) is sqrt(X_k Σ X_kᵀ) at every grid point.
    band = result.band()[0]
    assert band == pytest.approx(np.sqrt(np.einsum("ki,ij,kj->k", X, cov, X)), rel=2e-3)


def test_two_parameters_only_through_their_sum_are_not_identifiable():
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-(k1 + k2)*x - 0.1*v"}, {"k1": 0.6, "k2": 0.5})
    t = np.linspace(0.0, 30.0, 601)
    Y = response(model, [1.0, 0.0], t, params={"k1": 0.6, "k2": 0.4})
    rng = np.random.default_rng(3)
    data = pd.DataFrame({"t": t, "x": Y[0] + 0.01 * rng.standard_normal(t.size)})
    result = fit(model, data, {"k1": (0, 5), "k2": (0, 5)})
    assert result.status is FitStatus.NOT_IDENTIFIABLE and not result.success
    assert "not identifiable: k1, k2" in result.message
    assert any("only a combination of k1, k2" in w for w in result.warnings)
    (direction,) = result.stats["null_directions"]
    assert direction["k1"] == pytest.approx(-direction["k2"], rel=1e-6)  # k1 + δ, k2 - δ: the same sum
    assert all(math.isnan(result.std_errors[k]) for k in ("k1", "k2"))
    # The sum is determined all the same: it is what the data fix.
    assert result.estimates["k1"] + result.estimates["k2"] == pytest.approx(1.0, abs=0.01)


def test_chain_damping_against_self_excitation_is_not_identifiable(chain):
    """beta[1]·v1 and c[1]·v1 act on mass 1 alone: only beta[1] - c[1] is in the response."""
    result = fit(chain["model"], chain["noisy"], {"beta[1]": None, "c[1]": None})
    assert result.status is FitStatus.NOT_IDENTIFIABLE
    (direction,) = result.stats["null_directions"]
    assert direction["beta[1]"] == pytest.approx(direction["c[1]"], rel=1e-6)
    assert result.estimates["beta[1]"] - result.estimates["c[1]"] == pytest.approx(0.15, abs=0.01)


def test_a_bound_holds_a_parameter(chain):
    result = fit(chain["model"], chain["noisy"], {"beta[1]": (0.0, 1.0), "c3[1]": (0.6, 5)}, params={"c3[1]": 1.0})
    assert result.success
    assert result.estimates["c3[1]"] == 0.6
    assert "(c3[1] held at a bound, not by the data)" in result.message
    assert any("c3[1] is held at its lower bound 0.6" in w for w in result.warnings)
    assert math.isnan(result.std_errors["c3[1]"]) and all(map(math.isnan, result.ci["c3[1]"]))
    assert math.isfinite(result.std_errors["beta[1]"])
    # The projected gradient vanishes: the bound's direction is left out of it.
    assert result.stats["gradient"] <= 1e-6


def test_ipopt_reaches_the_same_estimates_and_is_judged_alike(chain):
    sparse = chain["noisy"].iloc[::5]  # every 0.25 s: IPOPT's exact Hessian over fewer nodes
    gauss_newton = fit(chain["model"], sparse, BOUNDS, params=START)
    result = fit(chain["model"], sparse, BOUNDS, params=START, method="ipopt")
    assert result.success and result.stats["method"] == "ipopt"
    assert result.stats["backend"][-1]["return_status"] == "Solve_Succeeded"
    # Two solutions of the same problem, each verified to within 1e-3 of a standard error (and
    # each integrated within 1 % of one, possibly on different steps).
    for name in TRUTH:
        assert result.estimates[name] == pytest.approx(gauss_newton.estimates[name],
                                                       abs=0.011 * gauss_newton.std_errors[name])
        assert result.std_errors[name] == pytest.approx(gauss_newton.std_errors[name], rel=1e-2)
    held = fit(chain["model"], sparse, {"beta[1]": (0.0, 1.0), "c3[1]": (0.6, 5)}, params={"c3[1]": 1.0},
               method="ipopt")
    # An interior point stops a little inside the bound; the bound is recognized all the same.
    assert held.estimates["c3[1]"] == pytest.approx(0.6, abs=1e-3 * held.std_errors["beta[1]"] + 1e-6)
    assert "(c3[1] held at a bound, not by the data)" in held.message


def test_given_sigmas_scale_the_covariance_and_are_checked(chain, noisy_fit):
    data = chain["noisy"].assign(sigma_x1=chain["sigma"][0], sigma_x2=chain["sigma"][1])
    result = fit(chain["model"], data, BOUNDS, params=START)
    assert result.success and result.warnings == []
    assert result.quantile == pytest.approx(special.ndtri(0.975))
    for name, true in TRUTH.items():
        assert result.ci[name][0] < true < result.ci[name][1]
    tenfold = data.assign(sigma_x1=chain["sigma"][0] / 10, sigma_x2=chain["sigma"][1] / 10)
    small = fit(chain["model"], tenfold, BOUNDS, params=START)
    assert any("do not match the given standard deviations" in w for w in small.warnings)
    # The same estimates (only the weights' common scale changed), with standard errors ten times
    # smaller; they differ by the two fits' integration errors, each within 1 % of its standard error.
    for name in TRUTH:
        assert small.estimates[name] == pytest.approx(result.estimates[name], abs=0.011 * result.std_errors[name])
        assert small.std_errors[name] == pytest.approx(result.std_errors[name] / 10, rel=1e-3)


def test_known_initial_state_is_held(chain):
    y0 = {"x1": 0.2, "v1": 0.0, "x2": 0.0, "v2": 0.0}
    result = fit(chain["model"], chain["noisy"], {"beta[1]": (0, 1), "c3[1]": (0, 5)}, initial=y0)
    assert result.success
    assert result.initial_state == y0 and all(v == 0.0 for v in result.initial_std_errors.values())
    assert result.stats["dof"] == 2 * len(chain["t"]) - 2
    for name in ("beta[1]", "c3[1]"):
        assert result.ci[name][0] < TRUTH[name] < result.ci[name][1]


def test_one_measured_state_and_sparse_samples(chain):
    """Only x1, every 0.5 s: the other states start from a simulation, several steps per segment."""
    sparse = chain["noisy"].iloc[::10][["t", "x1"]]
    result = fit(chain["model"], sparse, {"beta[1]": (0, 1), "c3[1]": (0, 5)})
    assert result.success
    assert result.stats["steps_per_segment"] > 1
    for name in ("beta[1]", "c3[1]"):
        assert result.ci[name][0] < TRUTH[name] < result.ci[name][1]


def test_a_coarse_fixed_step_is_reported(chain):
    sparse = chain["noisy"].iloc[::10]
    coarse = fit(chain["model"], sparse, {"beta[1]": (0, 1)}, step=0.5)
    assert coarse.status is FitStatus.ACCURACY_NOT_REACHED and not coarse.success
    assert coarse.stats["step"] == 0.5
    assert any("fixed by the caller" in w for w in coarse.warnings)
    free = fit(chain["model"], sparse, {"beta[1]": (0, 1)})
    assert free.success and free.stats["step"] < 0.5


def test_iterations_run_out(chain):
    result = fit(chain["model"], chain["noisy"], BOUNDS, params=START, max_iter=1)
    assert result.status is FitStatus.MAX_ITER and not result.success
    assert "raise max_iter" in result.message
    assert all(math.isnan(v) for v in result.std_errors.values())
    ipopt = fit(chain["model"], chain["noisy"].iloc[::5], BOUNDS, params=START, method="ipopt", max_iter=1)
    assert ipopt.status is FitStatus.NOT_CONVERGED and "Maximum_Iterations_Exceeded" in ipopt.message


def test_a_time_limit_keeps_the_last_iterate(chain):
    result = fit(chain["model"], chain["noisy"], BOUNDS, params=START, time_limit=1e-9)
    assert result.status is FitStatus.TIME_LIMIT and not result.success
    assert result.stats["iterations"] == 0  # stopped before the first step, at the start
    assert result.estimates == START
    # The last iterate is not an estimate: no standard errors, no intervals.
    assert all(math.isnan(v) for v in result.std_errors.values())
    with pytest.raises(casbvp.InputError, match="`time_limit` must be a positive number of seconds"):
        fit(chain["model"], chain["noisy"], BOUNDS, time_limit=0)


def test_a_trajectory_through_a_singularity_is_non_finite():
    model = casbvp.Model(["x"], {"x": "p/(x - 1)"}, {"p": 1.0})
    t = np.linspace(0.0, 2.0, 21)  # the data pass through x = 1, where the right-hand side is infinite
    result = fit(model, pd.DataFrame({"t": t, "x": t}), {"p": None})
    assert result.status is FitStatus.NON_FINITE and not result.success
    assert all(math.isnan(v) for v in result.std_errors.values())
    json.dumps(result.summary())  # what is not finite is reported as null


def test_result_exports(chain, noisy_fit, tmp_path):
    result = noisy_fit
    summary = json.loads(json.dumps(result.summary()))
    assert summary["status"] == "converged" and summary["success"] is True
    assert set(summary["estimates"]) == set(TRUTH)
    assert summary["estimates"]["beta[1]"]["ci95"] == pytest.approx(list(result.ci["beta[1]"]))
    assert summary["correlation"]["beta[1]"]["beta[1]"] == pytest.approx(1.0)
    # The fitted trajectory re-integrated between the nodes passes through the nodes.
    t = result.t_nodes[[0, 7, 500]]
    assert result(t) == pytest.approx(result.y_nodes[:, [0, 7, 500]], abs=1e-12)
    assert result.residuals["x1"].to_numpy() == pytest.approx(
        chain["noisy"]["x1"].to_numpy() - result.trajectory["x1"].to_numpy(), abs=1e-15)
    paths = result.save(tmp_path / "out")
    assert {"trajectory", "residuals", "fit", "summary"} <= set(paths)
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["status"] == "converged"
    assert pd.read_csv(tmp_path / "out" / "trajectory.csv").shape == (len(chain["t"]), 5)


def test_cli_fit(chain, tmp_path, capsys):
    path = tmp_path / "measurements.csv"
    chain["noisy"].to_csv(path, index=False)
    out = tmp_path / "fit"
    code = main(["fit", "hopf-2dof", "--data", str(path), "--estimate", "beta[1]=0:1", "--estimate", "c3[1]=0:",
                 "--param", "beta[1]=0.15", "--out", str(out), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["status"] == "converged"
    assert summary["estimates"]["c3[1]"]["upper"] is None  # no upper bound (inf is not JSON)
    for name in ("beta[1]", "c3[1]"):
        lo, hi = summary["estimates"][name]["ci95"]
        assert lo < TRUTH[name] < hi
    assert sorted(p.name for p in out.iterdir()) == ["fit.png", "residuals.csv", "summary.json", "trajectory.csv"]
    code = main(["fit", "hopf-2dof", "--data", str(path), "--estimate", "beta[1]", "--estimate", "c[1]"])
    text = capsys.readouterr().out
    assert code == 1 and "not_identifiable" in text and "only a combination of beta[1], c[1]" in text


# -- bad input ----------------------------------------------------------------------------------------
def _frame(chain, change):
    frame = chain["noisy"].copy()
    change(frame)
    return frame


def _set(column, row, value):
    def change(frame):
        if isinstance(value, str):
            frame[column] = frame[column].astype(object)
        frame.loc[row, column] = value
    return change


BAD_DATA = [
    (_set("x1", 5, np.nan), "column 'x1', row 6: NaN (missing) is not a finite number"),
    (_set("x2", 8, "abc"), "column 'x2', row 9: 'abc' is not a finite number"),
    (_set("t", 4, 0.1), "times must be strictly increasing; row 5 (t = 0.1) follows t = 0.15"),
    (lambda f: f.rename(columns={"x2": "x9"}, inplace=True), "unknown column 'x9'"),
    (lambda f: f.drop(columns=["t"], inplace=True), "needs a time column `t`"),
    (lambda f: f.insert(3, "sigma_v1", 0.01), "'sigma_v1' gives the standard deviation of 'v1', which is not measured"),
    (lambda f: f.insert(3, "sigma_x1", 0.01), "standard deviations are given for some states only"),
    (lambda f: f.insert(3, "sigma_x1", 0.0) or f.insert(4, "sigma_x2", 0.01), "standard deviations must be positive"),
    (lambda f: f.__setitem__("t", f["t"] + 0.01 * math.sqrt(2) * (np.arange(len(f)) % 3 == 1)),
     "the times are not on a uniform grid"),
]


@pytest.mark.parametrize("change, message", BAD_DATA, ids=[m.split(":")[0][:40] for _, m in BAD_DATA])
def test_bad_data_is_refused(chain, change, message):
    with pytest.raises(casbvp.InputError, match=_literal(message)):
        fit(chain["model"], _frame(chain, change), {"beta[1]": (0, 1)})


BAD_ARGUMENTS = [
    ({"estimate": {"beta[3]": (0, 1)}}, "cannot estimate 'beta[3]': the model has no such parameter"),
    ({"estimate": {"beta[1]": (1, 0)}}, "bounds of 'beta[1]' must have lo < hi, got (1, 0)"),
    ({"estimate": {"beta[1]": (0.5, 0.5)}}, "bounds of 'beta[1]' must have lo < hi"),
    ({"estimate": {"beta[1]": (0.5, 1)}}, "the start value of 'beta[1]', 0.2, is outside its bounds (0.5, 1)"),
    ({"estimate": {"beta[1]": ("a", 1)}}, "lower bound of 'beta[1]' must be a number"),
    ({"estimate": {}}, "`estimate` must name at least one parameter"),
    ({"interval": (0.0, 40.0)}, "times must lie in the interval [0, 40]; row 802 (t = 40.05) is outside"),
    ({"initial": {"x7": 0.0}}, "unknown state 'x7'"),
    ({"weights": {"v1": 2.0}}, "`weights` names 'v1', which is not a measured state"),
    ({"integrator": "cvodes"}, "`integrator` must be one of rk4, rk8"),
]


@pytest.mark.parametrize("kwargs, message", BAD_ARGUMENTS, ids=[m[:40] for _, m in BAD_ARGUMENTS])
def test_bad_arguments_are_refused(chain, kwargs, message):
    kwargs = {"estimate": {"beta[1]": (0, 1)}, **kwargs}
    estimate = kwargs.pop("estimate")
    with pytest.raises(casbvp.InputError, match=_literal(message)):
        fit(chain["model"], chain["noisy"], estimate, **kwargs)


def test_too_few_measurements_are_refused(chain):
    with pytest.raises(casbvp.InputError, match="3 measurements for 5 unknowns"):
        fit(chain["model"], chain["noisy"].iloc[:3][["t", "x1"]], {"beta[1]": (0, 1)})


@pytest.mark.parametrize("change, flags, message", [
    (_set("x1", 5, np.nan), [], "NaN (missing) is not a finite number"),
    (lambda f: f.rename(columns={"x2": "x9"}, inplace=True), [], "unknown column 'x9'"),
    (None, ["--estimate", "beta[3]=0:1"], "cannot estimate 'beta[3]'"),
    (None, ["--estimate", "beta[1]=1:0"], "must have lo < hi"),
    (None, ["--estimate", "beta[1]=0:1", "--interval", "0:40"], "is outside"),
    (None, ["--estimate", "beta[1]=a:b"], "bounds must be numbers LO:HI"),
    (None, ["--estimate", "beta[1]=0:1", "--initial", "x1"], "--initial must be 'free' or STATE=VALUE"),
])
def test_cli_bad_input_exits_2_and_writes_nothing(chain, tmp_path, capsys, change, flags, message):
    path = tmp_path / "measurements.csv"
    (chain["noisy"] if change is None else _frame(chain, change)).to_csv(path, index=False)
    out = tmp_path / "never"
    flags = flags or ["--estimate", "beta[1]=0:1"]
    code = main(["fit", "hopf-2dof", "--data", str(path), *flags, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def _literal(text):
    import re

    return re.escape(text)
