"""Optimal control, the LQR baseline, the smallest working bound and passive design.

Tolerances: exact answers where the problem has one (bang-bang minimum time and minimum peak of the
double integrator, the LQR cost y0ᵀPy0 of a linear system whose terminal cost is the Riccati
solution), the convergence order of the grid (piecewise constant O(h²) in the cost, piecewise
linear O(h⁴)), the issue's demands for van der Pol and the Table 16 chain, and an independent
re-simulation written here (not the module's) for the end states.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import casbvp
from casbvp.control import (ControlProblem, LQRBaseline, lqr_comparison, optimal_control, passive_design,
                            smallest_bound, smoothed_abscissa)
from casbvp.errors import InputError, ProblemFileError
from casbvp.io import load_system
from casbvp.solution import Status

ON_CYCLE = {"x": 2.0086, "v": 0.0}
REST = {"x": 0.0, "v": 0.0}


@pytest.fixture(scope="module")
def vdp():
    return casbvp.van_der_pol(1.0, actuated=True)


@pytest.fixture(scope="module")
def vdp_problem(vdp):
    return ControlProblem(vdp, (0.0, 10.0), initial=ON_CYCLE, terminal=REST, umax=1.0)


@pytest.fixture(scope="module")
def vdp_solution(vdp_problem):
    return optimal_control(vdp_problem, intervals=200, substeps=4)


def independent_resimulation(solution):
    """DOP853 at rtol 1e-11 through the intervals under the solution's piecewise input."""
    model, p = solution.model, solution.problem.p
    y = solution.y_a
    t = solution.t_nodes
    for k in range(len(t) - 1):
        u = solution.u_nodes[:, k]

        def rhs(s, x, u=u):
            return np.array(model.rhs_function(s, x, p, u)).reshape(-1)

        y = solve_ivp(rhs, (t[k], t[k + 1]), y, method="DOP853", rtol=1e-11, atol=1e-13).y[:, -1]
    return y


# -- van der Pol: the demands ----------------------------------------------------------------
def test_vdp_brought_to_rest_with_unit_bound(vdp_solution):
    sol = vdp_solution
    assert sol.success, sol.message
    assert sol.stats["ipopt_status"] == "Solve_Succeeded"
    end = independent_resimulation(sol)
    assert np.all(np.abs(end) < 1e-6), end
    # The module's own re-simulation is what it reports; it agrees with the one above.
    assert np.allclose([sol.y_end["x"], sol.y_end["v"]], end, atol=1e-10)
    assert np.max(np.abs(sol.u_nodes)) <= 1.0
    assert sol.max_residual <= 1e-9


def test_vdp_active_bounds_have_multipliers_of_the_right_sign(vdp_solution):
    check = vdp_solution.stats["multipliers"]
    assert check["active_input"] > 10  # the optimal input saturates for about a third of the horizon
    assert check["wrong_sign"] == 0


def test_vdp_half_bound_is_reported_infeasible(vdp_problem):
    sol = optimal_control(vdp_problem.replace(umax=0.5))
    assert not sol.success
    assert sol.status is Status.INFEASIBLE
    assert "infeasible" in sol.message and "not a proof" in sol.message


def test_vdp_coarse_grid_is_caught_by_the_resimulation(vdp_problem):
    # The trial: 50 intervals leave ~3e-2 at t = 10 s.  The NLP is solved on its grid, but
    # the independent re-simulation misses rest, and that is what is reported.
    sol = optimal_control(vdp_problem, intervals=50, substeps=1)
    assert sol.status is Status.RESIMULATION_MISMATCH and not sol.success
    assert sol.max_residual <= 1e-9
    assert max(abs(v) for v in sol.y_end.values()) > 1e-4


# Slow (~11 s: some 20 optimal-control solves on 200 and 400 intervals).  By default the bisection,
# its doubled grid and its bracket are checked on the double integrator in
# test_bisection_widens_to_the_given_lower_end and test_bisection_needs_a_finite_bracket.
@pytest.mark.slow
def test_smallest_working_bound_by_bisection(vdp_problem):
    search = smallest_bound(vdp_problem, low=0.5, high=1.0, intervals=200, substeps=4)
    assert 0.70 < search["bound"] < 0.72  # the trial: about 0.711
    assert search["bound"] - search["infeasible_below"] <= 1e-3
    probes = search["probes"]
    first = probes[probes.intervals == 200]
    assert first[first.umax == search["bound"]].feasible.all()
    assert not first[first.umax == search["infeasible_below"]].feasible.any()
    doubled = search["doubled"]
    assert doubled["bound"] - doubled["infeasible_below"] <= 1e-3
    assert abs(search["shift"]) < 5e-3


def test_warm_start_from_a_solution_converges_at_once(vdp_problem, vdp_solution):
    again = optimal_control(vdp_problem, guess=vdp_solution)
    assert again.success
    assert again.stats["iterations"] <= 3 < vdp_solution.stats["iterations"]  # primal-dual warm start
    assert again.cost == pytest.approx(vdp_solution.cost, rel=1e-8)


def test_state_bounds_hold_at_every_node(vdp_problem):
    bounded = vdp_problem.replace(state_bounds={"x": (-0.02, None)})
    sol = optimal_control(bounded)
    assert sol.success, sol.message
    assert sol.y_nodes[0].min() >= -0.02 - 1e-9
    free = optimal_control(vdp_problem)
    assert free.y_nodes[0].min() < -0.05  # the bound is active: without it x dips below
    assert sol.cost > free.cost


def test_mixed_time_condition(vdp):
    # x(a) = 1, v(a) = 0, x(b) - 0.5 x(a) = 0, v(b) = 0: the end position is tied to the start.
    bc = casbvp.LinearBC([[1, 0], [0, 1], [-0.5, 0], [0, 0]], [[0, 0], [0, 0], [1, 0], [0, 1]], [1.0, 0.0, 0.0, 0.0])
    sol = optimal_control(ControlProblem(vdp, (0.0, 6.0), bc=bc, umax=2.0))
    assert sol.success, sol.message
    end = independent_resimulation(sol)
    assert end[0] == pytest.approx(0.5, abs=1e-6) and abs(end[1]) < 1e-6


# -- exact answers ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def double_integrator():
    return casbvp.Model(["x", "v"], {"x": "v", "v": "u"}, inputs=["u"], name="double_integrator", pairs=[("x", "v")])


def test_minimum_time_is_bang_bang(double_integrator):
    # From x = 1 at rest to the origin at rest with |u| <= 1: T* = 2 (full brake, then full stop).
    problem = ControlProblem(double_integrator, (0.0, 5.0), initial={"x": 1, "v": 0}, terminal=REST, umax=1.0,
                             objective="min-time")
    sol = optimal_control(problem, intervals=100)
    assert sol.success, sol.message
    assert sol.horizon == pytest.approx(2.0, abs=1e-7)


def test_minimum_peak_force(double_integrator):
    # Rest to rest over distance d in time T needs at least |u| = 4 d / T^2 (= 0.25 for d = 1, T = 4).
    problem = ControlProblem(double_integrator, (0.0, 4.0), initial={"x": 1, "v": 0}, terminal=REST, umax=1.0,
                             objective="min-peak")
    sol = optimal_control(problem, intervals=100)
    assert sol.success, sol.message
    assert sol.peak == pytest.approx(0.25, abs=1e-7)


@pytest.fixture(scope="module")
def linear_problem():
    oscillator = casbvp.Model(["x", "v"], {"x": "v", "v": "-x - 0.1*v + u"}, inputs=["u"], name="oscillator")
    return ControlProblem(oscillator, (0.0, 10.0), initial={"x": 1.0, "v": 0.0}, terminal_cost="lqr")


def test_lqr_cost_of_a_linear_system_is_the_riccati_form(linear_problem):
    # With the Riccati P as terminal cost the finite-horizon cost to go stays y0ᵀPy0, and LQR attains it.
    exact = float(np.array([1.0, 0.0]) @ linear_problem.P @ np.array([1.0, 0.0]))
    assert LQRBaseline(linear_problem).cost == pytest.approx(exact, rel=1e-9)


@pytest.mark.parametrize("shape, order", [("constant", 2), ("linear", 4)])
def test_grid_cost_converges_to_the_optimum_at_its_order(linear_problem, shape, order):
    exact = float(np.array([1.0, 0.0]) @ linear_problem.P @ np.array([1.0, 0.0]))
    errors = [optimal_control(linear_problem, intervals=N, control=shape).cost - exact for N in (100, 200)]
    assert all(e > 0 for e in errors)  # the grid's input class is a subset: never below the optimum
    observed = math.log2(errors[0] / errors[1])
    assert abs(observed - order) < 0.3, (errors, observed)


# -- against LQR --------------------------------------------------------------------------------------------
def test_optimal_control_beats_saturated_lqr_on_vdp(vdp_problem):
    result = lqr_comparison(vdp_problem)
    assert result["optimal"].success, result["optimal"].message
    assert result["optimal_cost"] <= result["lqr_cost"]
    assert result["lqr_cost"] / result["optimal_cost"] > 1.05  # saturation and the nonlinearity matter here


# Slow (~14 s idle: two 4-DOF problems).  By default the LQR baseline is beaten on van der Pol in
# test_optimal_control_beats_saturated_lqr_on_vdp.
@pytest.mark.slow
def test_optimal_control_beats_saturated_lqr_on_the_table16_chain():
    control = load_system("control/table16-set3-2dof").control
    result = lqr_comparison(control["problem"], **control["options"])
    assert result["optimal"].success, result["optimal"].message
    assert result["optimal_cost"] <= result["lqr_cost"]


# Slow (~11 s idle: the 4-DOF chain on 400 intervals).  By default control to rest is checked on van
# der Pol in test_vdp_brought_to_rest_with_unit_bound and its neighbours.
@pytest.mark.slow
def test_table16_chain_brought_to_rest():
    control = load_system("control/table16-set3-2dof").control
    sol = optimal_control(control["problem"], **control["options"])
    assert sol.success, sol.message
    assert np.all(np.abs(independent_resimulation(sol)) < 1e-6)


# -- passive design -------------------------------------------------------------------------------------------
def test_smoothed_abscissa_bounds_the_abscissa_and_has_the_right_gradient():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 4)) - 2.0 * np.eye(4)
    alpha = float(np.max(np.linalg.eigvals(A).real))
    values = [smoothed_abscissa(A, eps)[0] for eps in (1e-1, 1e-3, 1e-5)]
    assert all(v > alpha for v in values) and values[0] > values[1] > values[2]
    assert values[2] - alpha < 1e-3
    value, gradient = smoothed_abscissa(A, 1e-2)
    step = 1e-6
    for i, j in [(0, 0), (1, 2), (3, 1)]:
        E = np.zeros_like(A)
        E[i, j] = step
        numeric = (smoothed_abscissa(A + E, 1e-2)[0] - smoothed_abscissa(A - E, 1e-2)[0]) / (2 * step)
        assert gradient[i, j] == pytest.approx(numeric, rel=1e-5, abs=1e-9)


def test_design_finds_critical_damping_at_the_kink():
    # x'' + c x' + x = 0: the abscissa is -c/2 up to c = 2 and -c/2 + sqrt(c²/4 - 1) beyond: its
    # minimum -1 sits at the double eigenvalue, where it is not differentiable.
    oscillator = casbvp.Model(["x", "v"], {"x": "v", "v": "-x - c*v"}, {"c": 0.1}, name="oscillator")
    result = passive_design(oscillator, {"c": (0.0, 10.0)})
    assert result.values["c"] == pytest.approx(2.0, abs=1e-6)
    assert result.abscissa == pytest.approx(-1.0, abs=1e-3)  # α ≈ -1 + sqrt(c - 2) just past the kink
    assert result.abscissa <= min(result.abscissa_function(np.array([c])) for c in np.linspace(0, 10, 1001)) + 1e-9


def test_design_of_table16_chain_meets_the_margin_and_decays():
    system = load_system("control/table16-set3-2dof")
    result = passive_design(system.model, **system.design)
    assert result.success, result.message
    for name in ("c[1]", "c[2]"):
        assert 0.0 <= result.values[name] <= 10.0
    assert result.abscissa <= -0.01
    assert np.all(result.eigenvalues.real <= -0.01)
    # An independent 1000 s simulation from Table 5's initial state decays.
    p = system.model.param_values(result.values)
    rhs = system.model.rhs_function
    run = solve_ivp(lambda t, y: np.array(rhs(t, y, p, [])).reshape(-1), (0.0, 1000.0), [0.01, 0.70, 0.02, 0.80],
                    method="DOP853", rtol=1e-10, atol=1e-14)
    assert np.max(np.abs(run.y[:, -1])) < 1e-6 * 0.8
    assert result.verification["decays"]
    # The envelope decays at the designed rate (the slowest mode dominates).
    assert result.verification["envelope_rate"] == pytest.approx(result.abscissa, rel=0.05)


def test_design_with_an_interior_optimum_beats_a_fine_scan():
    chain = casbvp.chain(m=[10.0, 10.0], k=[100.0, 100.0], c=[0.03, 0.30], alpha=[0.3, 0.3], beta=[0.3, 0.3],
                         gamma=[0.001, 0.002])
    result = passive_design(chain, {"c[2]": (0.0, 200.0)})
    scan = min(result.abscissa_function(np.array([c])) for c in np.linspace(0.0, 200.0, 2001))
    assert 0.0 < result.values["c[2]"] < 200.0
    assert result.abscissa <= scan + 1e-9


@pytest.fixture(scope="module")
def damped_vdp():
    # x'' - mu (1 - x²) x' + c x' + x = 0: with x = sqrt((mu - c)/mu) z it is van der Pol in z with
    # mu - c, so the amplitude is sqrt((mu - c)/mu) times van der Pol's at mu - c, and c >= mu quenches.
    return casbvp.Model(["x", "v"], {"x": "v", "v": "mu*(1 - x^2)*v - c*v - x"}, {"mu": 1.0, "c": 0.0},
                        name="damped_van_der_pol", pairs=[("x", "v")])


# The amplitude design ends with a decay check by simulation (1000 s of DOP853 with a Python
# right-hand side by default: most of such a test's time).  Where the cycle is only shrunk, that
# run cannot change what is asserted (success needs the cycle quenched), so a 50 s run does.
SHORT_CHECK = {"duration": 50.0}


def test_amplitude_design_matches_the_scaling_law(damped_vdp):
    result = passive_design(damped_vdp, {"c": (0.0, 0.5)}, objective="amplitude", verify=SHORT_CHECK)
    reference = casbvp.periodic(casbvp.van_der_pol(0.5), guess=[0.1, 0.0]).amplitude["x"]
    assert result.values["c"] == pytest.approx(0.5, abs=1e-6)
    assert result.amplitude == pytest.approx(math.sqrt(0.5) * reference, rel=1e-7)
    assert not result.quenched and not result.success  # the cycle is smaller, not removed
    assert result.baseline_amplitude == pytest.approx(2.00861986, rel=1e-6)  # periodic()'s default grid


# Slow (~25 s: the quenched design points are found by simulating until the motion decays).  By
# default the amplitude objective runs in the two tests around this one, and a design verified to
# decay in test_design_of_table16_chain_meets_the_margin_and_decays.
@pytest.mark.slow
def test_amplitude_design_quenches_the_cycle(damped_vdp):
    # The linearization decays at (c - mu)/2 1/s: past c = 1.1 a 200 s run shrinks the motion by
    # e^-10 or more, far past the verdict's "last tenth at most half the first".
    result = passive_design(damped_vdp, {"c": (0.0, 2.0)}, objective="amplitude", verify={"duration": 200.0})
    assert result.quenched and result.success, result.message
    assert result.values["c"] > 1.0  # c >= mu removes the cycle
    assert result.verification["decays"]


def test_friction_model_flutters_past_its_analytic_critical_friction():
    system = load_system("control/friction-mode-coupling")
    p = dict(system.params, cx=0.0, cy=0.0)
    k11 = p["k1"] * math.cos(p["a1"]) ** 2 + p["k2"] * math.cos(p["a2"]) ** 2
    k12 = p["k1"] * math.cos(p["a1"]) * math.sin(p["a1"]) + p["k2"] * math.cos(p["a2"]) * math.sin(p["a2"])
    k22 = p["k1"] * math.sin(p["a1"]) ** 2 + p["k2"] * math.sin(p["a2"]) ** 2 + p["kH"]
    # The undamped modes merge where (k11 - k22)² + 4 k12 (k12 - mu kH) = 0.
    critical = (k12 + (k11 - k22) ** 2 / (4 * k12)) / p["kH"]
    below = casbvp.equilibrium(system.model, params=dict(p, mu=critical - 1e-3)).max_real
    above = casbvp.equilibrium(system.model, params=dict(p, mu=critical + 1e-3)).max_real
    assert abs(below) < 1e-9 and above > 1e-3
    assert casbvp.equilibrium(system.model, params=system.params).max_real > 0  # the bundled mu is past it


# -- bad input ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("changes, text", [
    ({"umax": -1.0}, "non-negative"),
    ({"Q": [1.0]}, "`Q` as a diagonal must have 2 entries"),
    ({"R": 0.0}, "`R` must be positive definite"),
    ({"objective": "fast"}, "`objective` must be one of"),
    ({"umax": {"w": 1.0}}, "unknown input 'w'"),
    ({"initial": {"z": 1.0}}, "unknown state 'z'"),
    ({"terminal_cost": "riccati"}, "`terminal_cost` must be"),
    ({"interval": (1.0, 0.0)}, "a < b"),
])
def test_bad_problems_are_refused(vdp_problem, changes, text):
    with pytest.raises(InputError, match=text.replace("(", r"\(").replace("[", r"\[")):
        vdp_problem.replace(**changes)


def test_model_without_inputs_is_refused():
    with pytest.raises(InputError, match="has no inputs"):
        ControlProblem(casbvp.van_der_pol(), (0, 1), initial=ON_CYCLE, umax=1.0)


def test_min_time_needs_bounds(double_integrator):
    with pytest.raises(InputError, match="finite bounds"):
        ControlProblem(double_integrator, (0, 5), initial={"x": 1, "v": 0}, terminal=REST, objective="min-time")


def test_bad_grid_is_refused(vdp_problem):
    with pytest.raises(InputError, match="`intervals` must be a positive integer"):
        optimal_control(vdp_problem, intervals=0)
    with pytest.raises(InputError, match="`control` must be one of"):
        optimal_control(vdp_problem, control="cubic")


def test_design_bad_parameter_is_refused(vdp):
    with pytest.raises(InputError, match="unknown design parameter 'c'"):
        passive_design(vdp, {"c": (0.0, 1.0)})


def test_problem_file_control_errors(tmp_path):
    base = (tmp_path / "p.toml")
    base.write_text('[model]\nkind = "ode"\nstates = ["x", "v"]\ninputs = ["u"]\n[model.rhs]\nx = "v"\nv = "u"\n'
                    '[control]\nhorizon = 1.0\numax = 1.0\nspeed = 3\n[control.initial]\nx = 1.0\nv = 0.0\n')
    with pytest.raises(ProblemFileError, match=r"unknown key\(s\) \['speed'\] in \[control\]"):
        load_system(base)
    base.write_text(base.read_text().replace("speed = 3\n", "").replace("horizon = 1.0", "horizon = -1.0"))
    with pytest.raises(ProblemFileError, match="`horizon` must be positive"):
        load_system(base)


# -- command line ------------------------------------------------------------------------------------------------
def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "casbvp.cli", *args], capture_output=True, text=True)


def test_cli_json_contract_solved_and_infeasible(tmp_path):
    solved = run_cli("control", "control/van-der-pol-actuated", "--umax", "1", "--horizon", "10", "--json")
    assert solved.returncode == 0, solved.stderr
    summary = json.loads(solved.stdout)
    assert summary["success"] and summary["status"] == "solved"
    assert set(summary["y_end"]) == {"x", "v"} and max(abs(v) for v in summary["y_end"].values()) < 1e-6
    assert summary["cost"] == pytest.approx(9.0803, abs=1e-3)
    assert len(summary["control"]["t"]) == len(summary["control"]["u"]) == 200
    infeasible = run_cli("control", "control/van-der-pol-actuated", "--umax", "0.5", "--horizon", "10", "--json",
                         "--out", str(tmp_path / "half"))
    assert infeasible.returncode == 1
    assert "infeasible" in json.loads(infeasible.stdout)["message"]


def test_cli_bad_input_exit_2_and_nothing_written(tmp_path):
    out = tmp_path / "never"
    result = run_cli("control", "control/van-der-pol-actuated", "--umax", "-1", "--out", str(out))
    assert result.returncode == 2 and "--umax must be non-negative" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    result = run_cli("control", "reference/van-der-pol", "--out", str(out))
    assert result.returncode == 2 and "neither [control] nor [design]" in result.stderr
    assert not out.exists()


# Slow (~18 s: a passive design and its verification through the CLI).  By default the control CLI
# is run by test_cli_json_contract_solved_and_infeasible and the control figures by docs/control.md's examples.
@pytest.mark.slow
def test_cli_writes_the_figures(tmp_path):
    out = tmp_path / "friction"
    result = run_cli("control", "control/friction-mode-coupling", "--design", "--out", str(out), "-q")
    assert result.returncode == 0, result.stderr + result.stdout
    for name in ("xt.png", "control.png", "phase.png", "design.png", "design-decay.png", "summary.json",
                 "trajectory.csv"):
        assert (out / name).stat().st_size > 0, name
    frame = __import__("pandas").read_csv(out / "trajectory.csv")
    assert list(frame.columns) == ["t", "x", "vx", "y", "vy", "u"]


# -- the review's cases -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def offset_oscillator():
    # x'' + c x' + x³ = q: the equilibrium x* = q^(1/3) moves with q, its stiffness is 3 q^(2/3).
    return casbvp.Model(["x", "v"], {"x": "v", "v": "q - x^3 - c*v"}, {"q": 1.0, "c": 0.1}, name="offset",
                        pairs=[("x", "v")])


def test_design_uses_the_given_parameters_and_the_moving_equilibrium(offset_oscillator):
    # Critical damping of the stiffness 12 at q = 8: c = 2 sqrt(12), abscissa -sqrt(12).
    result = passive_design(offset_oscillator, {"c": (0.0, 20.0)}, params={"q": 8.0}, equilibrium_state=[1.0, 0.0],
                            verify={"initial": {"x": 2.2}, "duration": 50.0})
    assert result.values["c"] == pytest.approx(2 * math.sqrt(12), abs=1e-5)
    assert result.abscissa == pytest.approx(-math.sqrt(12), abs=1e-3)
    assert result.verification["decays"]  # towards x* = 2, not the origin
    assert result.verification["equilibrium"]["x"] == pytest.approx(2.0, abs=1e-12)


def test_design_gradient_includes_the_equilibrium_shift(offset_oscillator):
    # With q free too, a larger q stiffens the equilibrium: the optimum is q = 8 on its bound.
    result = passive_design(offset_oscillator, {"q": (1.0, 8.0), "c": (0.0, 20.0)}, equilibrium_state=[1.0, 0.0])
    assert result.values["q"] == pytest.approx(8.0, abs=1e-6)
    assert result.abscissa == pytest.approx(-math.sqrt(12), abs=1e-3)


# Slow (~7 s idle).  By default the amplitude design runs in test_amplitude_design_matches_the_scaling_law.
@pytest.mark.slow
def test_amplitude_design_uses_the_given_parameters(damped_vdp):
    result = passive_design(damped_vdp, {"c": (0.0, 0.5)}, params={"mu": 2.0}, objective="amplitude",
                            max_evaluations=2, verify=SHORT_CHECK)
    reference = casbvp.periodic(casbvp.van_der_pol(2.0), guess=[0.1, 0.0]).amplitude["x"]
    assert result.baseline_amplitude == pytest.approx(reference, rel=1e-6)
    assert result.evaluations <= 2


def test_wrong_multiplier_signs_are_not_reported_as_solved(vdp_problem, monkeypatch):
    from casbvp import control

    real = control._solve_nlp

    def flipped(*args, **kwargs):
        raw = real(*args, **kwargs)
        raw["lam_x"] = -raw["lam_x"]
        return raw

    monkeypatch.setattr(control, "_solve_nlp", flipped)
    sol = optimal_control(vdp_problem)
    assert sol.stats["multipliers"]["wrong_sign"] > 0
    assert not sol.success and sol.status is Status.NOT_CONVERGED and "not a minimum" in sol.message


def test_bisection_needs_a_finite_bracket(vdp_problem):
    with pytest.raises(InputError, match="unbounded"):
        smallest_bound(vdp_problem.replace(umax=math.inf))
    with pytest.raises(InputError, match="finite"):
        smallest_bound(vdp_problem, high=math.inf)


def test_bisection_widens_to_the_given_lower_end(double_integrator):
    # On 3 intervals the bound is about 0.30; on 6 it is lower than the narrowed bracket, and the
    # given lower end 0.26 is feasible there: that is what must be reported.
    problem = ControlProblem(double_integrator, (0.0, 4.0), initial={"x": 1, "v": 0}, terminal=REST, umax=1.0)
    search = smallest_bound(problem, low=0.26, high=1.0, intervals=3)
    doubled = search["doubled"]
    assert doubled["bound"] <= search["bound"]
    feasible = search["probes"][(search["probes"].intervals == 6) & search["probes"].feasible]
    assert doubled["bound"] == pytest.approx(feasible.umax.min())


def test_guess_of_another_model_is_refused():
    two = casbvp.chain(m=[1.0, 1.0], k=[1.0, 1.0], inputs=True)
    one = casbvp.chain(m=[1.0, 1.0], k=[1.0, 1.0], inputs=[1])
    start = {"x1": 0.1, "v1": 0.0, "x2": 0.0, "v2": 0.0}
    first = optimal_control(ControlProblem(two, (0.0, 5.0), initial=start, umax=1.0), intervals=20)
    with pytest.raises(InputError, match="input"):
        optimal_control(ControlProblem(one, (0.0, 5.0), initial=start, umax=1.0), intervals=20, guess=first)


# Slow (~10 s idle).  By default the control command's JSON contract is tested in
# test_cli_json_contract_solved_and_infeasible.
@pytest.mark.slow
def test_cli_failed_resimulation_is_not_solved_and_json_survives_verbose(tmp_path):
    blowing = tmp_path / "blow.toml"
    blowing.write_text('[model]\nkind = "ode"\nstates = ["x", "v"]\ninputs = ["u"]\n[model.rhs]\nx = "v"\n'
                       'v = "exp(50*x) - 1 + u"\n[control]\nhorizon = 4.0\numax = 1.0\nintervals = 40\n'
                       '[control.initial]\nx = 1.0\nv = 0.0\n[control.terminal]\nx = 0.0\nv = 0.0\n')
    result = run_cli("control", str(blowing), "--out", str(tmp_path / "out"))
    assert result.returncode == 1, result.stderr
    verbose = run_cli("control", "control/van-der-pol-actuated", "--json", "-v")
    assert verbose.returncode == 0 and json.loads(verbose.stdout)["success"]
