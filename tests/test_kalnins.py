"""The thesis's multi-segment method (kalnins-lestingi) as an independent reference.

Its own RK4 sweep and its own linear algebra, with the same RK4 step and segments as the solve,
converge to the same discrete solution as casbvp's Newton method, so the two must agree up to the
conditioning of the problem times their stopping tolerances (observed differences: 1e-15 to 5e-11).
The 1e-8 tolerances below leave that margin several orders of magnitude wide.
"""

import math

import numpy as np
import pytest
from reference import TABLE10, TABLE12, manufactured, thesis_chain

import casbvp
from casbvp import Status
from casbvp.solvers import METHODS
from casbvp.solvers.kalnins import _Sweep, kalnins_lestingi

assert METHODS["kalnins-lestingi"] is kalnins_lestingi  # registered under the CLI's name

KL = "kalnins-lestingi"
YA_2DOF = np.array([0.01, 0.70, 0.02, 0.80])            # Table 5 values
YA_3DOF = np.array([0.01, 0.70, 0.02, 0.80, 0.03, 0.90])


def linear_chain():
    return casbvp.chain(m=[10.0, 10.0], k=[100.0, 100.0], c=[0.5, 0.2], alpha=[0.3, 0.3], beta=[0.3, 0.3])


def both(bvp, segments, step=0.02, guess=None, elimination="auto"):
    """Newton and kalnins-lestingi on the same RK4 step and segments.  The fixed step is kept as
    given, so the verdict is accuracy_not_reached where it is too coarse for the default accuracy:
    what is compared here is the two methods' solutions of the same discrete equations."""
    ref = casbvp.solve(bvp, "newton", segments=segments, step=step, guess=guess, throw=False)
    sol = casbvp.solve(bvp, KL, segments=segments, step=step, guess=guess, elimination=elimination, throw=False)
    assert ref.discretely_solved, ref.message
    return ref, sol


# -- agreement with newton ---------------------------------------------------------------------------
@pytest.mark.parametrize("segments", [1, 10, 100])
@pytest.mark.parametrize("elimination", ["auto", "condensed"])
def test_linear_chains_agree_with_newton(segments, elimination):
    model = linear_chain()
    bc = casbvp.LinearBC.from_values(model, {"x1": 0.01, "x2": 0.02}, {"v1": -0.6, "v2": -0.8})
    for horizon in (10.0, 20.0):
        bvp = casbvp.BVP(model, (0.0, horizon), bc)
        ref, sol = both(bvp, segments, elimination=elimination)
        assert sol.discretely_solved and sol.method == KL
        # A linear problem: the first linear solve is the answer, the second sees no change.
        assert sol.stats["iterations"] == 2
        assert np.max(np.abs(sol.y_nodes - ref.y_nodes)) < 1e-8


@pytest.mark.parametrize("segments", [1, 10, 100])
@pytest.mark.parametrize("at_a, at_b", [
    ({"x1": 0.01, "v1": 0.5, "x2": 0.02}, {"v2": -0.8}),                  # 3 rows at a, 1 at b
    ({}, {"x1": 0.01, "v1": -0.6, "x2": 0.02, "v2": -0.8}),               # all at b
    ({"x1": 0.01, "v1": -0.6, "x2": 0.02, "v2": -0.8}, {}),               # all at a: an IVP
])
def test_separated_conditions_with_any_split(at_a, at_b, segments):
    # The thesis's E_i, C_i recursion needs m/2 conditions at each end; the march does not.
    model = linear_chain()
    bvp = casbvp.BVP(model, (0.0, 10.0), casbvp.LinearBC.from_values(model, at_a, at_b))
    ref, sol = both(bvp, segments)
    assert sol.discretely_solved
    assert np.max(np.abs(sol.y_nodes - ref.y_nodes)) < 1e-8


@pytest.mark.parametrize("segments", [1, 10, 100])
@pytest.mark.parametrize("label, model, ya, at_a", [
    ("table10-set1-comb4-d", thesis_chain(TABLE10[1], 4, "d"), YA_2DOF, ["x1", "x2"]),
    ("table10-set2-comb4-d", thesis_chain(TABLE10[2], 4, "d"), YA_2DOF, ["x1", "v2"]),
    ("table12-comb4-d", thesis_chain(TABLE12, 4, "d"), YA_3DOF, ["x1", "x2", "x3"]),
])
def test_manufactured_nonlinear_problems_agree_with_newton(label, model, ya, at_a, segments):
    # 20 s is short enough for one segment. The exact discrete solution is the IVP from ya (same
    # RK4 step): both methods recover it to the rounding level (observed 1e-13).
    bvp, ivp = manufactured(model, ya, 0.0, 20.0, at_a, step=0.02, segments=segments)
    for guess in (None, "simulate"):
        ref, sol = both(bvp, segments, guess=guess)
        assert sol.discretely_solved, (label, guess, sol.message)
        assert np.max(np.abs(sol.y_nodes - ref.y_nodes)) < 1e-8
        assert np.max(np.abs(sol.y_a - ivp.y_a)) < 1e-8
        # Undamped Newton on the discrete equations: quadratic, a handful of iterations.
        assert sol.stats["iterations"] <= 8


@pytest.mark.parametrize("segments", [1, 8])
def test_time_dependent_model(segments):
    # Forced Duffing, x'' + 0.2 x' + x + x^3 = 0.5 cos(1.3 t) on [0.5, 10.5]: the stage times of the
    # sweep matter. From guess="simulate" both methods find the same one of its two solutions
    # (observed: v(a) = 0.0589, not the manufactured 0.1, with both methods and any M).
    model = casbvp.duffing(delta=0.2, gamma=0.5, omega=1.3)
    bvp, _ = manufactured(model, np.array([0.3, 0.1]), 0.5, 10.5, ["x"], step=0.01, segments=segments)
    ref, sol = both(bvp, segments, step=0.01, guess="simulate")
    assert sol.discretely_solved
    assert np.max(np.abs(sol.y_nodes - ref.y_nodes)) < 1e-8


def mixed_conditions(n, seed=3):
    """Random coupled rows A, B (every row involves both ends), well conditioned over the horizon."""
    rng = np.random.default_rng(seed)
    return np.eye(n) + 0.3 * rng.normal(size=(n, n)), 0.5 * np.eye(n) + 0.3 * rng.normal(size=(n, n))


@pytest.mark.parametrize("segments", [1, 10, 100])
def test_general_coupled_linear_conditions(segments):
    model = linear_chain()
    A, B = mixed_conditions(4)
    bvp = casbvp.BVP(model, (0.0, 15.0), casbvp.LinearBC(A, B, [0.01, -0.2, 0.02, 0.3]))
    ref, sol = both(bvp, segments)
    assert sol.discretely_solved
    assert np.max(np.abs(sol.y_nodes - ref.y_nodes)) < 1e-8
    with pytest.raises(casbvp.InputError, match="elimination='separated' needs"):
        casbvp.solve(bvp, KL, segments=segments, elimination="separated")


@pytest.mark.parametrize("segments", [1, 10])
def test_general_nonlinear_conditions_on_a_nonlinear_chain(segments):
    # g mixes both ends in nonlinear rows; its values are read off an IVP, so the IVP is a solution.
    model = thesis_chain(TABLE10[1], 4, "d")
    ivp = casbvp.simulate(model, YA_2DOF, (0.0, 20.0), step=0.02, segments=segments)
    ya, yb = ivp.y_a, ivp.y_b
    texts = ["x1_a - x1_b^2", "x2_a*x2_b + v1_b", "v1_a + v2_b^3", "v2_a - x1_b"]
    values = [ya[0] - yb[0] ** 2, ya[2] * yb[2] + yb[1], ya[1] + yb[3] ** 3, ya[3] - yb[0]]
    g = casbvp.NonlinearBC([f"{text} - ({value!r})" for text, value in zip(texts, map(float, values))])
    bvp = casbvp.BVP(model, (0.0, 20.0), g)
    guess = ("simulate", [0.0, 0.65, 0.0, 0.75])   # near the solution: both methods are local here
    ref, sol = both(bvp, segments, guess=guess)
    assert sol.discretely_solved
    assert np.max(np.abs(sol.y_nodes - ref.y_nodes)) < 1e-8
    assert np.max(np.abs(sol.y_a - ya)) < 1e-8


def oscillator():
    return casbvp.Model(["x", "v"], {"x": "v", "v": "-w^2*x"}, {"w": 1.0}, pairs=[("x", "v")])


@pytest.mark.parametrize("segments", [1, 5])
@pytest.mark.parametrize("elimination", ["auto", "condensed"])
def test_unknown_parameter_eigenvalue_is_pi(segments, elimination):
    # x'' = -w^2 x, x(0) = 0, v(0) = 1, x(1) = 0: w = pi, carried as an extra state dw/dt = 0.
    model = oscillator()
    bc = casbvp.LinearBC.from_values(model, {"x": 0.0, "v": 1.0}, {"x": 0.0}, extra_rows=1)
    bvp = casbvp.BVP(model, (0.0, 1.0), bc, unknowns={"w": 3.0})
    ref, sol = both(bvp, segments, step=1e-3, guess="simulate", elimination=elimination)
    assert sol.discretely_solved
    # RK4 with h = 1e-3 puts the discrete eigenvalue within ~1e-12 of pi (newton's test uses 1e-9).
    # Newton stops on its residual (observed 2e-11), which leaves w off by ~3e-11; kalnins-lestingi
    # stops one quadratically convergent step later (observed |w - pi| = 2.5e-12).
    assert sol.unknowns["w"] == pytest.approx(math.pi, rel=1e-9)
    assert abs(sol.unknowns["w"] - ref.unknowns["w"]) < 1e-9
    assert np.max(np.abs(sol.y_nodes - ref.y_nodes)) < 1e-8


def test_nonlinear_separated_conditions():
    # x = cos t on [0, pi/2]: x(0)^2 + v(0)^2 = 1 at a, x(pi/2) = 0 at b (the separated elimination).
    bvp = casbvp.BVP(oscillator(), (0.0, math.pi / 2), casbvp.NonlinearBC(["x_a^2 + v_a^2 - 1", "x_b"]),
                     params={"w": 1.0})
    ref, sol = both(bvp, 4, step=1e-3, guess=lambda t: [np.cos(t), -np.sin(t)])
    assert sol.discretely_solved
    assert sol.y_a == pytest.approx([1.0, 0.0], abs=1e-9)
    assert np.max(np.abs(sol.y_nodes - ref.y_nodes)) < 1e-8


# -- the thesis's own numbers -----------------------------------------------------------------------
# Table 3 velocities at b = 100 s for the undamped data sets iii, iv, v of Table 4 coincide with the
# IVP of case a (alpha*x only, beta = 0) from the Table 5 state (0.01, 0.70, 0.02, 0.80), RK4,
# h = 0.02: the IVP gives v(b) = (-0.18754, -0.19991), (0.37219, 0.88287), (0.24621, 0.41105).
# So the thesis's BVP, x(a) = (0.01, 0.02) and the printed v(b), must give back v(a) = (0.70, 0.80)
# up to what the printed digits allow. The printed values are consistent with truncation to the
# digits shown (0.88287 is printed 0.882), so the allowance is one unit of the last digit in each
# v(b): |dv(a)/dv1(b)| + |dv(a)/dv2(b)| times that unit, measured here by perturbing each condition.
# Observed: set iii error (1.6e-4, 5.8e-5) within (3.6e-4, 3.8e-4); set iv (7.7e-4, 6.0e-4) within
# (1.5e-3, 1.5e-3); set v (6.5e-3, 4.4e-3) within (6.0e-2, 3.6e-2).
TABLE3 = {  # set: (m, k, printed v1(b), v2(b), unit of the last printed digit)
    "iii": (10.0, 10.0, -0.1875, -0.1999, 1e-4),
    "iv": (10.0, 100.0, 0.372, 0.882, 1e-3),
    "v": (100.0, 100.0, 0.246, 0.411, 1e-3),
}


@pytest.mark.parametrize("data_set", sorted(TABLE3))
def test_thesis_table3_one_segment(data_set):
    m, k, v1b, v2b, unit = TABLE3[data_set]
    model = casbvp.chain(m=[m, m], k=[k, k], alpha=[0.1, 0.1])

    def v_a(v1, v2):
        bc = casbvp.LinearBC.from_values(model, {"x1": 0.01, "x2": 0.02}, {"v1": v1, "v2": v2})
        # The thesis's step, kept as given (too coarse for the default accuracy, which the verdict says).
        sol = casbvp.solve(casbvp.BVP(model, (0.0, 100.0), bc), KL, segments=1, step=0.02, throw=False)
        assert sol.discretely_solved and sol.stats["steps_per_segment"] == 5000
        return sol.y_a[[1, 3]]

    found = v_a(v1b, v2b)
    allowance = np.abs(v_a(v1b + unit, v2b) - found) + np.abs(v_a(v1b, v2b + unit) - found)
    assert np.all(np.abs(found - [0.70, 0.80]) <= allowance), (found, allowance)
    assert np.all(allowance < 0.07)  # the check is not vacuous: v(a) is pinned to better than 10 %


# -- long horizon: one segment fails, many segments solve ---------------------------------------------
def test_long_horizon_one_segment_fails_and_many_segments_agree_with_newton():
    bvp = casbvp.load("divergence-2dof")   # 100 s, growing modes ~e^160
    one = casbvp.solve(bvp, KL, segments=1, throw=False)
    assert not one.success
    assert one.status in (Status.NON_FINITE, Status.SINGULAR_JACOBIAN, Status.MAX_ITERATIONS,
                          Status.RESIDUAL_ABOVE_TOL)
    # With one segment the very first linear solve is already garbage: the fundamental matrix over
    # 100 s cannot be computed accurately enough to separate the modes (change ~1e51 with OpenBLAS's
    # Haswell kernels, NaN with its Nehalem ones: which garbage depends on the BLAS kernel's
    # rounding, so "not a small number" is what holds on every CPU).
    assert not one.stats["log"][0]["change"] <= 1e10
    # Condensing with one segment: its matrix A + B·Phi has cond ~1e33 (observed), and it fails too.
    one_condensed = casbvp.solve(bvp, KL, segments=1, elimination="condensed", throw=False)
    assert not one_condensed.success and not one_condensed.stats["log"][0]["cond"] <= 1e20
    ref = casbvp.solve(bvp, integrator="rk4")  # default segments (70); the same RK4 refinements as KL's
    many = casbvp.solve(bvp, KL)
    assert len(many.t_nodes) - 1 >= 50 and many.success
    assert np.max(np.abs(many.y_nodes - ref.y_nodes)) < 1e-8
    # Condensing (the general-condition elimination) stays single shooting in its linear algebra:
    # with the same 70 segments its condensed matrix has cond ~1e32 and the recovery blows up.
    condensed = casbvp.solve(bvp, KL, elimination="condensed", throw=False)
    assert not condensed.success
    assert not condensed.stats["log"][0]["cond"] <= 1e20  # inf or NaN would be as bad


# -- failure statuses and input errors --------------------------------------------------------------------
@pytest.mark.parametrize("elimination", ["auto", "condensed"])
def test_singular_linear_system(elimination):
    # x' = 0, v' = 0 with x fixed at both ends: v is not determined by the conditions.
    model = casbvp.Model(["x", "v"], {"x": "0", "v": "0"})
    bc = casbvp.LinearBC([[1, 0], [0, 0]], [[0, 0], [1, 0]], [1.0, 1.0])
    sol = casbvp.solve(casbvp.BVP(model, (0.0, 1.0), bc), KL, segments=4, elimination=elimination, throw=False)
    assert sol.status is Status.SINGULAR_JACOBIAN and "singular" in sol.message
    assert sol.stats["iterations"] == 0


# Slow (~8 s idle).  By default the Kalnins-Lestingi loop is checked against exact and manufactured
# solutions in the tests above.
@pytest.mark.slow
def test_no_globalization_needs_a_good_guess():
    # The thesis's damped case with cubic springs (Table 10 set 1, combination 4, case d, Table 9
    # conditions), one segment, h = 0.02 as in its problem file. Its solution starts at
    # v(a) = (-313, 191) m/s. Damped Newton reaches it from zeros (16 iterations); the undamped
    # classical iteration overshoots into a blow-up (observed: non_finite after 10 iterations), and
    # converges from a guess within 10 % of the solution (observed: 8 iterations).
    bvp = casbvp.load("table10-set1-comb4-d")
    ref = casbvp.solve(bvp, throw=False)  # the file's step is kept: the discrete solution is the reference
    assert ref.discretely_solved
    cold = casbvp.solve(bvp, KL, throw=False)
    assert not cold.discretely_solved and cold.status in (Status.NON_FINITE, Status.MAX_ITERATIONS)
    warm = casbvp.solve(bvp, KL, guess=0.9 * ref.y_nodes, throw=False)
    assert warm.discretely_solved
    # Relative to the 313 m/s of the solution: both stop at tol = 1e-9 (observed 3e-11).
    assert np.max(np.abs(warm.y_nodes - ref.y_nodes)) < 1e-9 * np.max(np.abs(ref.y_nodes))


def test_iteration_limit():
    model = thesis_chain(TABLE10[1], 4, "d")
    bvp, _ = manufactured(model, YA_2DOF, 0.0, 20.0, ["x1", "x2"], step=0.02, segments=10)
    sol = casbvp.solve(bvp, KL, segments=10, step=0.02, max_iter=2, throw=False)
    assert sol.status is Status.MAX_ITERATIONS and "after 2 iterations" in sol.message
    assert sol.stats["iterations"] == 2 and len(sol.stats["log"]) == 2


def test_input_errors():
    bvp = casbvp.load("table4-set1-fdv")
    with pytest.raises(casbvp.InputError, match="own RK4 and needs integrator='rk4'"):
        casbvp.solve(bvp, KL, segments=10, integrator="cvodes")
    with pytest.raises(casbvp.InputError, match="unknown option"):
        casbvp.solve(bvp, KL, segments=10, damping=0.5)
    with pytest.raises(casbvp.InputError, match="`elimination` must be one of"):
        casbvp.solve(bvp, KL, segments=10, elimination="thesis")


def test_verbose_log_on_stderr(capsys):
    model = linear_chain()
    bc = casbvp.LinearBC.from_values(model, {"x1": 0.01, "x2": 0.02}, {"v1": -0.6, "v2": -0.8})
    sol = casbvp.solve(casbvp.BVP(model, (0.0, 10.0), bc), KL, segments=10, step=0.02, verbose=1, throw=False)
    err = capsys.readouterr().err
    assert err.count("kalnins-lestingi   ") == 2 and "change" in err and "defect" in err
    log = sol.stats["log"]
    assert [entry["iteration"] for entry in log] == [0, 1]
    assert set(log[0]) == {"iteration", "change", "defect", "conditions", "cond"}
    assert log[-1]["change"] <= 1e-9 and log[-1]["defect"] < 1e-12


def test_sweep_without_the_buffer_interface_gives_the_same_result():
    # The fallback for CasADi builds without Function.buffer: ordinary calls, same numbers.
    model = thesis_chain(TABLE10[1], 4, "d")
    q = casbvp.BVP(model, (0.0, 1.0), casbvp.LinearBC(np.eye(4), np.zeros((4, 4)), np.zeros(4))).param_vector
    Y0 = np.random.default_rng(0).normal(scale=0.5, size=(4, 3))
    fast = _Sweep(model, np.linspace(0.0, 3.0, 4), 0.05, 20, [])
    slow = _Sweep(model, np.linspace(0.0, 3.0, 4), 0.05, 20, [])
    slow._trigger = None
    for a, b in zip(fast(Y0, q), slow(Y0, q)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)


@pytest.mark.parametrize("conditions", [["x_a - 0.1", "v_a", "x_b - 0.5*gamma"], ["x_a - 0.5*gamma", "v_a", "x_b - 0.2"]],
                         ids=["parameter-in-a-row-at-b", "parameter-in-a-row-at-a"])
@pytest.mark.parametrize("elimination", ["separated", "condensed"])
def test_unknown_parameter_in_separated_conditions(conditions, elimination):
    # The unknown's column must stay with the end its row belongs to, or the separated
    # elimination converges to a point that violates the conditions.
    model = casbvp.duffing(delta=0.2, alpha=1.0, beta=0.5, gamma=0.3, omega=1.2)
    bvp = casbvp.BVP(model, (0.0, 3.0), casbvp.NonlinearBC(conditions), unknowns={"gamma": 0.1})
    reference = casbvp.solve(bvp, segments=6, step=0.01, throw=False)
    sol = casbvp.solve(bvp, "kalnins-lestingi", segments=6, step=0.01, elimination=elimination, throw=False)
    assert reference.discretely_solved and sol.discretely_solved
    assert sol.unknowns["gamma"] == pytest.approx(reference.unknowns["gamma"], abs=1e-10)
