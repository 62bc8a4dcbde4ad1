"""What "solved" guarantees: the answer is within `accuracy` of the ODE's solution.

Problems without a solution, or blowing up inside the interval, or whose conditions do not
determine the solution, are never solved, whatever the method, integrator or segments; on
problems with known solutions, a solved answer is within the accuracy and its estimate is within a
factor 3 of the true error or above it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import casbvp
from reference import exact_linear

PI = math.pi


def oscillator(omega: float = 1.0) -> casbvp.Model:
    return casbvp.Model(["y", "v"], {"y": "v", "v": f"-{omega**2!r}*y"})


def no_solution() -> casbvp.BVP:
    """y'' = -y on [0, pi] with y(0) = 0, y(pi) = 1: every solution B sin t has y(pi) = 0."""
    model = oscillator()
    return casbvp.BVP(model, (0.0, PI), casbvp.LinearBC.from_values(model, {"y": 0.0}, {"y": 1.0}))


def blow_up(x0: float = 0.0, b: float = 2.0) -> casbvp.BVP:
    """x' = 1 + x^2 from x(0) = tan(c): x = tan(t + c) blows up at pi/2 - c."""
    model = casbvp.Model(["x"], {"x": "1 + x^2"})
    return casbvp.BVP(model, (0.0, b), casbvp.LinearBC([[1.0]], [[0.0]], [x0]))


@pytest.mark.parametrize("method", ["newton", "ipopt", "kalnins-lestingi", "scipy"])
def test_a_problem_without_a_solution_is_not_solved_by_any_method(method):
    sol = casbvp.solve(no_solution(), method, throw=False)
    assert not sol.success, sol.message


@pytest.mark.parametrize("integrator", ["rk4", "rk8", "cvodes", "collocation"])
@pytest.mark.parametrize("segments", [1, 4, 20])
def test_a_problem_without_a_solution_is_not_solved_by_any_integrator(integrator, segments):
    # The direct solve and its refinement only (the fallback's continuations on CVODES take minutes
    # to fail here; the default path, fallback included, is the test above).
    sol = casbvp.solve(no_solution(), integrator=integrator, segments=segments, throw=False, fallback=None)
    assert not sol.success, sol.message


def test_the_answer_to_no_solution_says_what_limits_it():
    # RK4's discrete problem has a solution (v(a) ~ 4e5, from the step's phase error); its estimate
    # does not shrink as the step does.
    sol = casbvp.solve(no_solution(), integrator="rk4", throw=False, fallback=None)
    assert sol.status is casbvp.Status.ACCURACY_NOT_REACHED
    assert sol.error_estimate > 0.1 and sol.stats["accuracy_limit"]
    assert "limited by" in sol.message
    # The conditioning now sees how near singular it is (the old per-component scaling said 6).
    assert sol.conditioning > 1e5


def test_a_blow_up_inside_the_interval_is_not_solved():
    # With a coarse fixed step the discrete map stays finite (x(b) ~ 1e80) and once said "solved".
    fixed = casbvp.solve(blow_up(), segments=4, step=0.25, throw=False)
    assert not fixed.success
    free = casbvp.solve(blow_up(), throw=False)
    assert not free.success


def test_conditions_that_do_not_determine_the_solution_are_not_solved():
    # y(0) = y(pi) = 0: every B sin t solves it; the discrete problem is only nearly singular, and
    # its conditioning grows by 2^p as the step halves.
    model = oscillator()
    bvp = casbvp.BVP(model, (0.0, PI), casbvp.LinearBC.from_values(model, {"y": 0.0}, {"y": 0.0}))
    for integrator in ("rk4", "rk8"):
        sol = casbvp.solve(bvp, integrator=integrator, throw=False)
        assert sol.status is casbvp.Status.ACCURACY_NOT_REACHED, (integrator, sol.message)
        assert "do not determine" in sol.message


def _problems_without_a_solution():
    """Twenty and more BVPs that have no solution or whose solution blows up inside the interval."""
    problems = []
    # Dirichlet conditions at a resonance: y'' = -w^2 y, y(0) = 0, y(n pi / w) = c != 0.
    for omega, n, c in [(1.0, 1, 1.0), (2.0, 1, 0.5), (2.0, 2, -1.0), (0.5, 1, 3.0), (3.0, 2, 0.1), (1.0, 3, 2.0)]:
        model = oscillator(omega)
        problems.append((f"dirichlet w={omega} n={n}", casbvp.BVP(
            model, (0.0, n * PI / omega), casbvp.LinearBC.from_values(model, {"y": 0.0}, {"y": c}))))
    # Neumann at a resonance: v(0) = 0, v(pi / w) = c != 0.
    for omega, c in [(1.0, 1.0), (2.0, -0.5), (1.5, 2.0)]:
        model = oscillator(omega)
        problems.append((f"neumann w={omega}", casbvp.BVP(
            model, (0.0, PI / omega), casbvp.LinearBC.from_values(model, {"v": 0.0}, {"v": c}))))
    # Periodic-type conditions at a resonance: y(0) = 1, y(2 pi / w) = 2 (every solution has y(T) = y(0)).
    for omega in (1.0, 2.0):
        model = oscillator(omega)
        problems.append((f"periodic w={omega}", casbvp.BVP(
            model, (0.0, 2 * PI / omega), casbvp.LinearBC.from_values(model, {"y": 1.0}, {"y": 2.0}))))
    # A 2-DOF chain (m = k = 1) at the resonance of its slower mode, x1 and x2 fixed at both ends.
    chain = casbvp.chain([1.0, 1.0], [1.0, 1.0])
    slow = math.sqrt((3 - math.sqrt(5)) / 2)
    problems.append(("chain resonance", casbvp.BVP(chain, (0.0, PI / slow), casbvp.LinearBC.from_values(
        chain, {"x1": 0.0, "x2": 0.0}, {"x1": 0.3, "x2": 0.1}))))
    # Blow-ups inside the interval: x' = 1 + x^2 from tan(c), x' = x^2 from 1/T.
    for c, b in [(0.0, 2.0), (0.5, 1.5), (-0.3, 2.5), (1.0, 1.0)]:
        problems.append((f"tan blow-up c={c}", blow_up(math.tan(c), b)))
    riccati = casbvp.Model(["x"], {"x": "x^2"})
    for T, b in [(1.0, 2.0), (0.5, 1.0), (2.0, 3.0)]:
        problems.append((f"x^2 blow-up T={T}", casbvp.BVP(riccati, (0.0, b), casbvp.LinearBC([[1.0]], [[0.0]], [1.0 / T]))))
    # A blow-up reached from conditions at the end: x(b) given, x' = x^2 backwards from it passes a pole.
    problems.append(("x^2 pole from the end", casbvp.BVP(riccati, (0.0, 2.0), casbvp.LinearBC([[0.0]], [[1.0]], [-1.0]))))
    # A nonlinear one: x' = -x^3 keeps x(0) = 0 at 0 for ever, so x(1) = 1 cannot be met (w' = x
    # only carries a second state for the second condition).
    cubic = casbvp.Model(["x", "w"], {"x": "-x^3", "w": "x"})
    problems.append(("x' = -x^3 from 0 to 1", casbvp.BVP(
        cubic, (0.0, 1.0), casbvp.LinearBC([[1.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [1.0, 0.0]], [0.0, 1.0]))))
    return problems


PROBLEMS_WITHOUT_A_SOLUTION = _problems_without_a_solution()


def test_there_are_twenty_problems_without_a_solution():
    assert len(PROBLEMS_WITHOUT_A_SOLUTION) >= 20


@pytest.mark.parametrize("name, bvp", PROBLEMS_WITHOUT_A_SOLUTION, ids=[name for name, _ in PROBLEMS_WITHOUT_A_SOLUTION])
def test_problems_without_a_solution_are_never_solved(name, bvp):
    # The direct solve and its error control (the fallback is the slow test below).
    sol = casbvp.solve(bvp, throw=False, fallback=None)
    assert not sol.success, sol.message


@pytest.mark.slow
@pytest.mark.parametrize("name, bvp", PROBLEMS_WITHOUT_A_SOLUTION, ids=[name for name, _ in PROBLEMS_WITHOUT_A_SOLUTION])
def test_problems_without_a_solution_are_never_solved_with_every_default(name, bvp):
    # Fallback included: its continuations and the retry with RK4 find nothing to call solved either.
    sol = casbvp.solve(bvp, throw=False)
    assert not sol.success, sol.message


# -- honest estimates on problems with known answers -----------------------------------------------
def _linear_chains():
    """Linear chains with mixed-time conditions: exact by the matrix exponential."""
    rng = np.random.default_rng(2024)
    cases = []
    for index in range(12):
        n_dof = 2 + index % 2
        m = rng.uniform(1.0, 10.0, n_dof).tolist()
        k = rng.uniform(50.0, 200.0, n_dof).tolist()
        c = rng.uniform(0.0, 0.5, n_dof).tolist()
        beta = rng.uniform(-0.2, 0.2, n_dof).tolist()
        model = casbvp.chain(m, k, c=c, beta=beta)
        at_a = {f"x{i + 1}": float(rng.uniform(-0.05, 0.05)) for i in range(n_dof)}
        at_b = {f"v{i + 1}": float(rng.uniform(-0.5, 0.5)) for i in range(n_dof)}
        b = float(rng.choice([5.0, 10.0, 20.0]))
        bc = casbvp.LinearBC.from_values(model, at_a, at_b)
        bvp = casbvp.BVP(model, (0.0, b), bc)
        accuracy = [1e-6, 1e-8, 1e-10][index % 3]
        cases.append((f"linear chain {index}", bvp, _exponential(bvp), accuracy))
    return cases


def _exponential(bvp):
    """The exact solution of a linear chain's BVP on a uniform grid: y(a) from the matrix exponential
    over the horizon, then expm_multiply (Al-Mohy and Higham) at all the grid's times at once."""
    from scipy.sparse.linalg import expm_multiply

    exact = exact_linear(bvp.model, bvp.param_vector, bvp.bc.A, bvp.bc.B, bvp.bc.C, bvp.a, bvp.b)
    ya = exact(bvp.a)[:, 0]
    J = bvp.model.jacobian(bvp.a, np.zeros(bvp.n_states), bvp.param_vector)

    def at(t):
        t = np.asarray(t, dtype=float)
        return expm_multiply(J, ya, start=t[0] - bvp.a, stop=t[-1] - bvp.a, num=t.size, endpoint=True).T
    return at


def _manufactured_nonlinear_chains():
    """Nonlinear self-excited chains whose conditions are read off an IVP solved at tolerances far
    tighter than any accuracy asked (DOP853, rtol 1e-13)."""
    rng = np.random.default_rng(7)
    cases = []
    for index in range(10):
        model = casbvp.chain([1.0, 2.0], [100.0, 150.0], k3=[50.0, 20.0], c=[0.1, 0.05], c3=[0.5, 0.0],
                             alpha=[0.2, -0.1], beta=[0.05, 0.02], gamma=[0.1, 0.0])
        ya = rng.uniform(-0.05, 0.05, 4)
        b = float(rng.choice([2.0, 5.0]))
        f = model.rhs_function
        p = model.param_values()
        u = model.input_values()
        ivp = solve_ivp(lambda t, y: np.asarray(f(t, y, p, u)).reshape(-1), (0.0, b), ya, method="DOP853",
                        rtol=1e-13, atol=1e-15, dense_output=True)
        yb = ivp.y[:, -1]
        bc = casbvp.LinearBC.from_values(model, {"x1": ya[0], "x2": ya[2]}, {"v1": yb[1], "v2": yb[3]})
        bvp = casbvp.BVP(model, (0.0, b), bc)
        accuracy = [1e-6, 1e-8][index % 2]
        cases.append((f"manufactured chain {index}", bvp, ivp.sol, accuracy))
    return cases


KNOWN = _linear_chains() + _manufactured_nonlinear_chains()


def _true_error(sol, exact) -> float:
    t = np.linspace(sol.a, sol.b, 2001)
    reference = exact(t)
    scale = np.abs(reference).max(axis=1)
    return float(np.max(np.abs(sol(t) - reference).max(axis=1) / scale))


@pytest.mark.parametrize("name, bvp, exact, accuracy", KNOWN, ids=[case[0] for case in KNOWN])
def test_solved_means_within_the_accuracy_and_the_estimate_is_honest(name, bvp, exact, accuracy):
    sol = casbvp.solve(bvp, accuracy=accuracy, throw=False)
    assert sol.success, sol.message  # each of these has a solution the default settings reach
    true = _true_error(sol, exact)
    assert true <= accuracy, (true, sol.error_estimate)
    # Within a factor 3 of the truth, or above it; the truth below 1e-12 is rounding, not a test.
    assert sol.error_estimate >= true / 3 or true < 1e-12, (true, sol.error_estimate)


MATHIEU_A0_Q5 = -5.800046020851  # ce_0 characteristic value a_0(q = 5), Abramowitz & Stegun Table 20.1


def test_an_unknown_parameter_is_an_answer_too_the_mathieu_eigenvalue():
    # y'' + (a - 2q cos 2t) y = 0, even and pi-periodic: y(0) = 1, y'(0) = 0, y'(pi/2) = 0.
    model = casbvp.Model(["y", "v"], {"y": "v", "v": "-(a - 2*q*cos(2*t))*y"}, params={"a": -5.0, "q": 5.0})
    bc = casbvp.LinearBC([[1, 0], [0, 1], [0, 0]], [[0, 0], [0, 0], [0, 1]], [1.0, 0.0, 0.0])
    bvp = casbvp.BVP(model, (0.0, PI / 2), bc, unknowns={"a": -5.5})
    sol = casbvp.solve(bvp, accuracy=1e-10)
    error = abs(sol.unknowns["a"] - MATHIEU_A0_Q5) / (1 + abs(MATHIEU_A0_Q5))
    assert error <= 1e-10
    assert sol.stats["error_per_unknown"]["a"] >= error / 3 or error < 2e-13  # the table's last digit


def test_refinement_is_recorded_and_starts_from_the_last_solution():
    bvp = casbvp.load("table4-set1-fdv")  # its file fixes rk4: the step is refined from the default
    sol = casbvp.solve(bvp)
    steps = [entry["step"] for entry in sol.stats["refinements"]]
    assert sol.success and len(steps) >= 2 and steps == sorted(steps, reverse=True)
    assert all(entry["integrator"] == "rk4" for entry in sol.stats["refinements"])
    assert sol.stats["refinements"][-1]["error_estimate"] <= 1e-8 < sol.stats["refinements"][0]["error_estimate"]
    # Each refinement starts from the last solution: Newton needs a step or two, not a fresh solve.
    assert sol.stats["iterations"] <= 3


def _eigenvalues(bvp):
    J = bvp.model.jacobian(bvp.a, np.zeros(bvp.n_states), bvp.param_vector, bvp.input_vector)
    return tuple(complex(value) for value in np.linalg.eigvals(J))


def test_the_first_step_is_predicted_where_that_saves_a_solve():
    from casbvp.integrators import DEFAULT_H_OMEGA
    from casbvp.solvers.accuracy import first_h_omega

    bvp = casbvp.load("table4-set1-fdv").replace(solver_options={})  # the integrator left to the accuracy: rk8
    omega, _ = bvp.horizon_rates()
    predicted = first_h_omega("rk8", 1e-8, _eigenvalues(bvp), 100.0)
    # Undamped: the default step's error is tens of times the accuracy: shortened, by at most half.
    assert 0.5 * DEFAULT_H_OMEGA["rk8"] <= predicted < DEFAULT_H_OMEGA["rk8"]
    # RK4's default step is far from what 1e-8 needs (its solve is cheap, and its measured error aims
    # the refinement); at 1e-6 the default step is fine.
    assert first_h_omega("rk4", 1e-8, _eigenvalues(bvp), 100.0) is None
    assert first_h_omega("rk8", 1e-6, _eigenvalues(bvp), 100.0) is None
    # Damped (Table 10 set 1): the fast mode decays within 4 s, and with it its error; the default
    # step suffices at 1e-8 (estimate 3e-10), and only 1e-10 shortens it.
    damped = casbvp.load("table10-set1-comb4-d")
    assert first_h_omega("rk8", 1e-8, _eigenvalues(damped), 100.0) is None
    assert first_h_omega("rk8", 1e-10, _eigenvalues(damped), 100.0) is not None
    sol = casbvp.solve(bvp, accuracy=1e-8)
    assert sol.stats["integrator"] == "rk8" and len(sol.stats["refinements"]) == 1
    assert sol.stats["step"] * omega == pytest.approx(predicted, rel=0.1)  # whole steps per segment
    bc = bvp.bc
    exact = exact_linear(bvp.model, bvp.param_vector, bc.A, bc.B, bc.C, 0.0, 100.0)
    assert sol.success and _true_error(sol, exact) <= 1e-8


def test_a_fixed_step_is_kept_and_the_verdict_still_applies():
    bvp = casbvp.load("table4-set1-fdv")
    sol = casbvp.solve(bvp, step=0.02, throw=False)
    assert sol.stats["step"] == pytest.approx(100.0 / round(100.0 / 0.02 / sol.stats["segments"]) / sol.stats["segments"])
    assert sol.status is casbvp.Status.ACCURACY_NOT_REACHED and "leave `step` free" in sol.message
    loose = casbvp.solve(bvp, step=0.02, accuracy=1e-3)
    assert loose.success and loose.error_estimate <= 1e-3


def _segment_defects(sol) -> float:
    """The largest defect of the solution's nodes under DOP853 (rtol 1e-13) over each segment,
    relative to each state's largest value: an independent check that the nodes lie on one
    solution of the ODE (a solution within the accuracy has defects of at most about that size)."""
    bvp = sol.bvp
    f, p, u = bvp.model.rhs_function, bvp.param_vector, bvp.input_vector
    scale = np.abs(sol.y_nodes).max(axis=1)
    worst = 0.0
    for i in range(len(sol.t_nodes) - 1):
        run = solve_ivp(lambda t, y: np.asarray(f(t, y, p, u)).reshape(-1), (sol.t_nodes[i], sol.t_nodes[i + 1]),
                        sol.y_nodes[:, i], method="DOP853", rtol=1e-13, atol=1e-13 * scale)
        worst = max(worst, float(np.max(np.abs(run.y[:, -1] - sol.y_nodes[:, i + 1]) / scale)))
    return worst


# Slow (about 20 s each with compiled flow maps).  By default the fallback's accuracy-controlled
# path is exercised by every fallback test (tests/test_failures.py, tests/test_continuation.py).
@pytest.mark.slow
@pytest.mark.parametrize("case", ["table12-comb4-a", "table12-comb4-b"])
def test_a_large_3dof_solution_is_reached_by_the_first_path(case):
    """At rk8's first step these solutions (velocities of 1e3 m/s) lie beyond what the step
    resolves; the fallback's path, kept to 1e-4 of the ODE's solutions, reaches them at rk8 itself
    (before, table12-comb4-a needed 10 000 steps and the rk4 retry, table12-comb4-b a fresh solve at
    a finer step)."""
    sol = casbvp.solve(casbvp.load(case), jit=True, throw=False)
    assert sol.success, sol.message
    assert sol.stats["integrator"] == "rk8" and "solved with rk4" not in sol.message
    assert not sol.stats.get("solved_afresh")
    # By a path in the conditions' values (on the default segments or four times as many: which one
    # a 39-fold path ends on may turn on rounding), not by the rk4 retry or a fresh solve.
    assert [e["step"] for e in sol.stats["fallback"]][-2].startswith("continuation in the conditions' values")
    assert _segment_defects(sol) <= 1e-8
    assert np.abs(sol.bvp.bc.A @ sol.y_a + sol.bvp.bc.B @ sol.y_b - sol.bvp.bc.C).max() <= 1e-9


# Slow (about 10 s).  The rule that two refinements in a row that do not halve the estimate are the
# verdict is exercised by default by every problem without a solution above.
@pytest.mark.slow
def test_a_refinement_short_of_the_asymptotic_range_is_not_the_verdict():
    """Van der Pol (mu = 3) over 100 s: one refinement may barely move the error (rk8 from 0.088 to
    0.055: 1.03e-8 to 8.8e-9), which alone once ended the solve as 'the estimate does not decrease'."""
    sol = casbvp.solve(casbvp.load("table1-mu300"), jit=True, throw=False)
    assert sol.success, sol.message
    assert _segment_defects(sol) <= 1e-8


@pytest.mark.parametrize("value, message", [
    (0.0, "between 0 and 1"), (-1e-3, "between 0 and 1"), (float("nan"), "between 0 and 1"), (1.0, "between 0 and 1"),
    (1e-16, "cannot be certified in double precision"), ("1e-8", "between 0 and 1"), (True, "between 0 and 1"),
])
def test_bad_accuracy_is_refused_with_one_line(value, message):
    with pytest.raises(casbvp.InputError, match=message):
        casbvp.solve(casbvp.load("table4-set1-fdv"), accuracy=value)
