"""Continuation: Hopf points against the eigenvalue crossing, the periodic branch born there
against long simulations, folds of a thesis BVP passed by pseudo-arclength, the fallback of
`solve`, resuming, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

import casbvp

from casbvp.fallback import _NodeGuess
from reference import TABLE10, manufactured, thesis_chain


@pytest.fixture(scope="module")
def hopf_model():
    return casbvp.load_system("hopf-2dof").model


def _largest_real_part(model, beta):
    p = model.param_values({"beta[1]": beta})
    return float(np.max(np.linalg.eigvals(model.jacobian(0.0, np.zeros(model.n_states), p)).real))


@pytest.fixture(scope="module")
def equilibria(hopf_model):
    return casbvp.continuation(hopf_model, "beta[1]", to=0.3, params={"beta[1]": 0.0})


def test_hopf_point_equals_the_eigenvalue_crossing(hopf_model, equilibria):
    hopf = [e for e in equilibria.attrs["events"] if e["kind"] == "hopf"]
    assert len(hopf) == 1
    direct = brentq(lambda b: _largest_real_part(hopf_model, b), 0.0, 0.3, xtol=1e-15)
    assert hopf[0]["beta[1]"] == pytest.approx(direct, abs=1e-9)
    assert abs(hopf[0]["real_part"]) < 1e-12
    below = equilibria[equilibria["beta[1]"] < direct]
    above = equilibria[equilibria["beta[1]"] > direct]
    assert (below["stability"] == "stable").all() and (above["stability"] == "unstable").all()


def _simulated_amplitude(model, beta):
    """Amplitude of x1 after a long simulation from a small disturbance (independent of the orbit solver)."""
    sim = casbvp.simulate(model, [0.1, 0.0, 0.0, 0.0], (0.0, 1000.0), params={"beta[1]": beta}, integrator="cvodes",
                          rtol=1e-10, atol=1e-12, segments=100)
    t = np.linspace(900.0, 1000.0, 20001)
    return float(np.max(np.abs(sim(t)[0])))


# Slow (~17 s, most of it the 1000 s reference simulation).  By default the periodic branch born at
# the Hopf point is followed to its target by test_cli.py::test_continue_command_with_hopf.
@pytest.mark.slow
def test_periodic_branch_from_the_hopf_point(hopf_model, equilibria):
    hopf = [e for e in equilibria.attrs["events"] if e["kind"] == "hopf"][0]
    orbit = casbvp.hopf_orbit(hopf_model, hopf, "beta[1]", params={"beta[1]": 0.0})
    # The small orbit lies just past the Hopf point, with the period of the crossing eigenvalues.
    assert orbit.params["beta[1]"] == pytest.approx(hopf["beta[1]"], abs=1e-4)
    assert orbit.period == pytest.approx(hopf["period"], rel=1e-3)
    branch = casbvp.continuation(orbit, "beta[1]", to=0.25, grow=True)
    assert branch.attrs["stop"] == "target reached"
    assert not [e for e in branch.attrs["events"] if e["kind"] in ("branch_point", "fold")]
    assert (branch["stability"] == "stable").all()
    # Supercritical: the amplitude grows from zero, and the stable orbit is where simulations go.
    assert np.all(np.diff(branch["amplitude_x1"]) > 0)
    last = branch.iloc[-1]
    assert last["amplitude_x1"] == pytest.approx(_simulated_amplitude(hopf_model, 0.25), rel=2e-3)


@pytest.fixture(scope="module")
def comb3_40s():
    return casbvp.load("table10-set1-comb3-a").replace(interval=(0.0, 40.0))


def test_natural_continuation_stops_at_the_fold(comb3_40s):
    branch = casbvp.continuation(comb3_40s, "homotopy:bc", to=1.0, arclength=False, ds=0.01)
    assert branch.attrs["stop"].startswith("the corrector failed")
    assert 0.03 < branch["homotopy:bc"].iloc[-1] < 0.06


def test_arclength_passes_the_folds_and_the_bvp_is_then_solved(comb3_40s):
    branch = casbvp.continuation(comb3_40s, "homotopy:bc", to=1.0, ds=0.01, max_steps=400)
    folds = [e for e in branch.attrs["events"] if e["kind"] == "fold"]
    assert branch.attrs["stop"] == "target reached" and len(folds) >= 1
    assert folds[0]["homotopy:bc"] == pytest.approx(0.047, abs=0.005)
    guess = _NodeGuess(branch.attrs["last_nodes"], branch.attrs["last_unknowns"])
    sol = casbvp.solve(comb3_40s, segments=branch.attrs["last_nodes"].shape[1] - 1, guess=guess, fallback=None)
    assert sol.success and sol.stats["iterations"] <= 2
    np.testing.assert_allclose(sol.y_a[[0, 2]], [0.01, 0.02], atol=1e-12)
    np.testing.assert_allclose(sol.y_b[[1, 3]], [0.70, 0.80], atol=1e-9)


# Slow (~16 s).  By default the fallback's continuation in the conditions' values solves van der Pol's
# table1-mu100 in test_the_fallback_verdict_does_not_depend_on_the_speed_of_the_machine.
@pytest.mark.slow
def test_solve_falls_back_to_continuation_over_the_full_100_s():
    # With RK4 (the eighth-order default of accuracy 1e-8 solves it directly) direct Newton fails.
    bvp = casbvp.load("table10-set1-comb3-a")
    direct = casbvp.solve(bvp, integrator="rk4", throw=False, fallback=None)
    assert not direct.discretely_solved
    sol = casbvp.solve(bvp, integrator="rk4")
    steps = [entry["step"] for entry in sol.stats["fallback"]]
    assert steps[0] == "direct" and "continuation in the conditions' values" in steps
    assert sol.success and "fallback" in sol.message
    cont = [e for e in sol.stats["fallback"] if e["step"] == "continuation in the conditions' values"][0]
    assert cont["folds"] >= 2
    np.testing.assert_allclose(sol.y_b[[1, 3]], [0.70, 0.80], atol=1e-9)
    # The same answer from the IVP of the solved y(a): a solution, not an artefact of the nodes.
    ivp = casbvp.simulate(bvp.model, sol.y_a, bvp.interval, params=dict(bvp.params), integrator="cvodes",
                          rtol=1e-12, atol=1e-12, segments=100)
    assert ivp.y_b[1] == pytest.approx(0.70, abs=1e-3) and ivp.y_b[3] == pytest.approx(0.80, abs=1e-3)


def test_nonlinear_homotopy_reaches_the_manufactured_solution():
    # Table 10 set 1, combination 4, case d over 50 s with conditions read off the IVP from
    # (0.01, 0.7, 0.02, 0.8): from the linear problem (s = 0) to the model (s = 1), the branch ends
    # on the IVP's trajectory (the BVP's exact discrete solution).
    model = thesis_chain(TABLE10[1], 4, "d")
    bvp, ivp = manufactured(model, np.array([0.01, 0.7, 0.02, 0.8]), 0.0, 50.0, ["x1", "x2"], step=0.01, segments=10)
    # The discrete solutions of the IVP's step are what is compared: the discrete verdict.
    branch = casbvp.continuation(bvp, "homotopy:nonlinear", to=1.0, segments=10, step=0.01, estimate_error=False)
    assert branch.attrs["stop"] == "target reached"
    np.testing.assert_allclose(branch.attrs["last_nodes"], ivp.y_nodes, rtol=0, atol=1e-8)


# Slow (~55 s: 400 one-segment continuation steps over 100 s).  By default the nonlinear homotopy
# runs in test_nonlinear_homotopy_reaches_the_manufactured_solution and folds are passed in
# test_arclength_passes_the_folds_and_the_bvp_is_then_solved.
@pytest.mark.slow
def test_a_homotopy_that_ends_at_another_solution_is_still_verified():
    # Over 100 s the thesis BVP has several solutions: the nonlinear homotopy folds four times and
    # ends at one far from the direct one-segment solution.  Both satisfy the conditions.
    bvp = casbvp.load("table10-set1-comb4-d")
    # The file's step is kept: the discrete solutions of that step are what is compared.
    direct = casbvp.solve(bvp, segments=1, fallback=None, throw=False)
    assert direct.discretely_solved
    branch = casbvp.continuation(bvp, "homotopy:nonlinear", to=1.0, segments=1, max_steps=400, estimate_error=False)
    assert branch.attrs["stop"] == "target reached"
    guess = _NodeGuess(branch.attrs["last_nodes"], {})
    other = casbvp.solve(bvp, segments=1, guess=guess, fallback=None, throw=False)
    assert other.discretely_solved and np.max(np.abs(other.y_a - direct.y_a)) > 1.0
    for sol in (direct, other):
        np.testing.assert_allclose(sol.y_b[[1, 3]], [0.70, 0.80], atol=1e-9)


def test_resume_continues_from_the_last_point(tmp_path, hopf_model):
    out = tmp_path / "branch"
    first = casbvp.continuation(hopf_model, "beta[1]", to=0.3, params={"beta[1]": 0.0}, max_steps=3, out=out)
    assert first.attrs["stop"].startswith("3 steps") and len(first) == 4
    assert (out / "branch.csv").exists() and (out / "branch-state.npz").exists()
    whole = casbvp.continuation(hopf_model, "beta[1]", to=0.3, params={"beta[1]": 0.0}, out=out, resume=True)
    assert whole.attrs["stop"] == "target reached"
    assert list(whole["point"]) == list(range(len(whole)))
    np.testing.assert_allclose(whole["beta[1]"].iloc[:4], first["beta[1]"], rtol=0, atol=0)
    with pytest.raises(casbvp.InputError, match="has 5 unknowns"):
        casbvp.continuation(casbvp.van_der_pol(), "mu", to=2.0, out=out, resume=True)


def test_continuation_bad_input(hopf_model):
    with pytest.raises(casbvp.InputError, match="unknown parameter 'bogus'"):
        casbvp.continuation(hopf_model, "bogus", to=1.0)
    with pytest.raises(casbvp.InputError, match="`to` must be a finite number"):
        casbvp.continuation(hopf_model, "beta[1]", to=float("nan"))
    with pytest.raises(casbvp.InputError, match="`resume` needs `out`"):
        casbvp.continuation(hopf_model, "beta[1]", to=1.0, resume=True)
    for bad in (0.5, float("nan"), True, "16"):
        with pytest.raises(casbvp.InputError, match="`max_refinement` must be a number of at least 1"):
            casbvp.continuation(hopf_model, "beta[1]", to=1.0, max_refinement=bad)
    with pytest.raises(casbvp.InputError, match="`fallback` must be 'auto' or None"):
        casbvp.solve(casbvp.load("table4-set1-fdv"), fallback="always")


# Slow (~8 s).  By default continuation in a boundary value is checked against the exact answer by
# test_multipoint.py::test_continuation_in_an_interior_condition_value (the same BVP family).
@pytest.mark.slow
def test_continuation_in_a_boundary_value_matches_direct_solves():
    # The linear Table 4 problem: every point of the branch in v1(b) is the BVP with that value.
    bvp = casbvp.load("table4-set1-fdv")
    # The file asks for RK4, which needs some 1500 steps a segment for 1e-8 here; RK8 needs 30.
    branch = casbvp.continuation(bvp, "v1(b)", to=1.5, integrator="rk8")
    assert branch.attrs["stop"] == "target reached" and branch["v1(b)"].iloc[-1] == pytest.approx(1.5, abs=1e-12)
    C = bvp.bc.C.copy()
    C[2] = 1.5
    # Both the branch's point and the direct solve are within the accuracy (1e-8 of each state's
    # largest value) of the ODE's solution, so within twice that of each other.
    assert branch["error_estimate"].max() <= 0.5e-8
    direct = casbvp.solve(bvp.replace(bc=casbvp.LinearBC(bvp.bc.A, bvp.bc.B, C)),
                          segments=int(branch.attrs["last_nodes"].shape[1] - 1))
    scale = np.abs(direct.y_nodes).max(axis=1, keepdims=True)
    assert np.all(np.abs(branch.attrs["last_nodes"] - direct.y_nodes) <= 2e-8 * scale)
    with pytest.raises(casbvp.InputError, match="no condition fixes v1\\(a\\) alone; boundary values that can be "
                                               "continued: x1\\(a\\), x2\\(a\\), v1\\(b\\), v2\\(b\\)"):
        casbvp.continuation(bvp, "v1(a)", to=1.0)


# Slow (~11 s: a continuation through s = 0 to s = -1).  By default the fallback's continuation in the
# conditions' values solves table1-mu100 in test_the_fallback_verdict_does_not_depend_on_the_speed_of_the_machine.
@pytest.mark.slow
def test_an_odd_model_reaches_its_solution_through_the_mirror_image():
    # The chain's forces are odd (k x + k3 x^3, c v + c3 v^3, alpha x + beta v + gamma x^2 v) and the
    # conditions linear, so (y, s) -> (-y, -s) maps the C -> s·C branch onto itself: Table 10 set 2,
    # combination 2, case a folds back through s = 0 and reaches s = -1, whose negated nodes solve s = 1.
    bvp = casbvp.load("thesis/table10-set2-comb2-a")
    assert not casbvp.solve(bvp, integrator="rk4", throw=False, fallback=None).discretely_solved
    sol = casbvp.solve(bvp, integrator="rk4", throw=False)
    steps = {e["step"]: e["status"] for e in sol.stats["fallback"]}
    assert steps["continuation in the conditions' values"].startswith("branch reached s = -1")
    assert sol.success
    np.testing.assert_allclose(sol.y_a[[0, 2]], [0.01, 0.02], atol=1e-12)
    np.testing.assert_allclose(sol.y_b[[1, 3]], [0.70, 0.80], atol=1e-9)


def test_the_fallback_verdict_does_not_depend_on_the_speed_of_the_machine(monkeypatch):
    # van der Pol, mu = 1 (Table 1): direct Newton and more segments blow up, the continuation in the
    # conditions' values solves it in some 80 steps.  On a machine 1000 times slower (a clock that
    # runs 1000 times fast, where the former 300 s time budget ran out inside the continuation) the
    # fallback takes the same steps to the same verdict: by default it is bounded by work
    # (continuation steps, Newton iterations), not by seconds.
    import time

    bvp = casbvp.load("table1-mu100")
    normal = casbvp.solve(bvp, throw=False)
    real = time.perf_counter
    monkeypatch.setattr(time, "perf_counter", lambda: 1000.0 * real())
    slow = casbvp.solve(bvp, throw=False)
    assert normal.success and slow.success
    assert slow.stats["fallback_steps"] == normal.stats["fallback_steps"] > 0
    assert [(e["step"], e["status"]) for e in slow.stats["fallback"]] == \
        [(e["step"], e["status"]) for e in normal.stats["fallback"]]
    assert normal.stats["fallback_limit"] is None and slow.stats["fallback_limit"] is None
    np.testing.assert_allclose(slow.y_a, normal.y_a, rtol=1e-9, atol=1e-12)
    # The fast clock is in effect: a wall-clock limit the user sets, 1 s (1 ms at this speed, where
    # the continuation takes over a second), stops the fallback, and the stats say which limit did.
    limited = casbvp.solve(bvp, throw=False, fallback_budget=1.0)
    assert not limited.success and limited.stats["fallback_limit"] == "time"
    assert any(e["status"] == "skipped" or "time limit" in e.get("detail", "") for e in limited.stats["fallback"])
    # The work budget on any clock: ten continuation steps are not enough, and exactly ten are taken.
    few = casbvp.solve(bvp, throw=False, fallback_max_steps=10)
    assert not few.success and few.stats["fallback_limit"] == "steps" and few.stats["fallback_steps"] == 10
    # Half of them at rk8's step, half left to the retry with rk4 after it.
    assert "5 steps made" in few.message and "retried with rk4" in few.message


@pytest.mark.parametrize("angle", [0.3, 1.2, 1.4])
def test_the_points_bordered_system_from_the_tangents_factors_is_the_direct_one(comb3_40s, angle):
    """[J; τᵀW] is solved from the factors of [J; rᵀ] by Sherman-Morrison and its determinant by the
    matrix determinant lemma while 1/cos(angle(r, τ)) ≤ 4 (angles 0.3 and 1.2 rad), factorized
    itself beyond (1.4 rad): solves, sign and log|det| agree with a factorization of [J; τᵀW]."""
    from scipy.sparse.linalg import splu

    from casbvp.continuation import _family
    from casbvp.continuation.engine import ROW_UPDATE_MAX_NORM, Engine, Settings, _augmented, _determinant

    family, x0 = _family(comb3_40s, "homotopy:bc", guess=None, segments=None, integrator=None, step=None, rtol=None,
                         atol=None, tol=1e-9, params=None, inputs=None, jit=False)
    engine = Engine(family, Settings(to=1.0, ds=0.01, ds_min=1e-8, ds_max=0.2, max_steps=10, arclength=True, tol=1e-9))
    tangent, _ = engine.tangent(x0, direction=1.0)
    w = engine.weights(x0)
    # A unit vector (in the W norm) at the given angle from the tangent: the previous tangent.
    other = np.random.default_rng(3).normal(size=x0.size)
    other -= (np.sum(w * other * tangent)) * tangent
    other /= np.sqrt(np.sum(w * other * other))
    previous = np.cos(angle) * tangent + np.sin(angle) * other
    t, sign = engine.tangent(x0, previous=previous)
    assert np.sqrt(np.sum(w * (t - tangent) ** 2)) < 1e-8  # the same null direction, oriented alike
    updated = (1.0 / np.cos(angle)) <= ROW_UPDATE_MAX_NORM
    assert (type(engine.last_lu).__name__ == "_RowReplaced") == updated
    _, J = family.jacobian(x0)
    direct = splu(_augmented(J, t * w))
    direct_sign, direct_log = _determinant(direct)
    assert sign == direct_sign and engine.last_log_abs_det == pytest.approx(direct_log, rel=1e-12, abs=1e-10)
    b = np.random.default_rng(4).normal(size=(x0.size, 2))
    expected = direct.solve(b)
    # Measured 1e-15 of the largest entry; rounding amplified by (1/cos)^2 and the conditioning.
    scale = np.abs(expected).max()
    np.testing.assert_allclose(engine.last_lu.solve(b), expected, rtol=0, atol=1e-11 * scale)
    np.testing.assert_allclose(engine.last_lu.solve(b[:, 0]), expected[:, 0], rtol=0, atol=1e-11 * scale)


def test_a_jacobians_last_row_replaced_is_the_slice_bordered(comb3_40s):
    """The corrector's [J; r] built by replacing the placeholder row of the family's full Jacobian
    is, entry for entry, J without that row bordered by r: for a dense row, a natural one (e_λ) and
    a sparse one, and again from the index maps kept for the layout."""
    from casbvp.continuation import _family
    from casbvp.continuation.engine import _augmented, _with_last_row

    family, x0 = _family(comb3_40s, "homotopy:bc", guess=None, segments=None, integrator=None, step=None, rtol=None,
                         atol=None, tol=1e-9, params=None, inputs=None, jit=False)
    _, J = family.full_jacobian(x0)
    _, sliced = family.jacobian(x0)
    assert (sliced != J[:-1, :]).nnz == 0
    rng = np.random.default_rng(5)
    rows = [rng.normal(size=x0.size), np.eye(x0.size)[-1], np.where(rng.random(x0.size) < 0.3, 1.0, 0.0)]
    for _ in range(2):
        for row in rows:
            built, expected = _with_last_row(J, row), _augmented(J[:-1, :], row)
            assert built.shape == expected.shape and built.has_sorted_indices
            np.testing.assert_array_equal(built.indptr, expected.indptr)
            np.testing.assert_array_equal(built.indices, expected.indices)
            np.testing.assert_array_equal(built.data, expected.data)
