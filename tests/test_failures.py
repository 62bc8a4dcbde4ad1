"""Honest failure: each status reproduced on purpose, with the message that says what to try."""

import numpy as np
import pytest

import casbvp
from casbvp import Status
from reference import TABLE10, manufactured, thesis_chain


# One segment over divergence-2dof's 100 s carries modes growing by e^160: Newton's trial points lie
# within rounding of the overflow, so whether a flow overflows (non_finite) or every trial step fails
# the monotonicity test (not_converged) is decided at rounding level (it has flipped with the BLAS
# kernel and with rounding-level changes of the RK step); either is a failure that says to use more
# segments.  A flow that overflows for certain: test_a_flow_that_blows_up_over_a_segment_is_non_finite.
ONE_SEGMENT_FAILURES = (Status.NON_FINITE, Status.NOT_CONVERGED)


def test_long_horizon_one_segment_fails_and_enough_segments_solve():
    bvp = casbvp.load("divergence-2dof")
    one = casbvp.solve(bvp, segments=1, throw=False, fallback=None)
    assert not one.success
    assert one.status in ONE_SEGMENT_FAILURES
    assert "more segments" in one.message
    many = casbvp.solve(bvp, throw=False)
    assert many.success and many.max_residual <= 1e-9
    assert len(many.t_nodes) - 1 >= 50
    # The verified solution meets its conditions and is continuous between segments.
    assert many.y_a[[0, 2]] == pytest.approx([0.01, 0.02], abs=1e-12)
    assert many.y_b[[1, 3]] == pytest.approx([0.70, 0.80], abs=1e-12)
    assert np.max(many.residuals["continuity"]) <= 1e-9
    # Cross-check the default (RK4) answer with CVODES on the same segments.
    reference = casbvp.solve(bvp, segments=len(many.t_nodes) - 1, integrator="cvodes", rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(many.y_nodes - reference.y_nodes)) < 1e-5


def test_throw_raises_solve_error_that_carries_the_last_iterate():
    bvp = casbvp.load("divergence-2dof")
    with pytest.raises(casbvp.SolveError) as err:
        casbvp.solve(bvp, segments=1, fallback=None)
    failed = err.value.solution
    assert failed.status in ONE_SEGMENT_FAILURES and not failed.success
    assert failed.y_nodes.shape == (4, 2)


def test_a_flow_that_blows_up_over_a_segment_is_non_finite():
    # x' = x^2 from the guess x = 1 blows up at t = 1: the flow over the one segment of [0, 2] overflows.
    model = casbvp.Model(["x"], {"x": "x^2"})
    bvp = casbvp.BVP(model, (0.0, 2.0), casbvp.LinearBC([[1.0]], [[0.0]], [1.0]))
    sol = casbvp.solve(bvp, segments=1, guess=1.0, throw=False, fallback=None)
    assert sol.status is Status.NON_FINITE and sol.stats["iterations"] == 0
    assert "more segments" in sol.message


def test_iteration_limit():
    bvp = casbvp.load("table10-set1-comb4-d")
    sol = casbvp.solve(bvp, segments=1, max_iter=2, throw=False, fallback=None)
    assert sol.status is Status.MAX_ITERATIONS and "max_iter" in sol.message
    assert sol.stats["iterations"] == 2


def test_newton_that_cannot_reduce_the_residual():
    # The thesis's damped case with cubic springs over 100 s: from a zero guess on 26 segments,
    # Newton stalls (its solutions have amplitudes of hundreds of m/s; continuation is the remedy).
    bvp = casbvp.load("table10-set1-comb4-d")
    sol = casbvp.solve(bvp, segments=26, throw=False, fallback=None)
    assert sol.status is Status.NOT_CONVERGED
    assert "continuation" in sol.message and sol.max_residual > 1e-3


def test_singular_jacobian():
    # x' = 0, v' = 0 with x fixed at both ends: v is not determined by the conditions.
    model = casbvp.Model(["x", "v"], {"x": "0", "v": "0"})
    bc = casbvp.LinearBC([[1, 0], [0, 0]], [[0, 0], [1, 0]], [1.0, 1.0])
    sol = casbvp.solve(casbvp.BVP(model, (0.0, 1.0), bc), segments=4, throw=False)
    assert sol.status is Status.SINGULAR_JACOBIAN and "determine" in sol.message


def test_backend_success_is_not_trusted():
    # IPOPT with a loose constraint tolerance reports success; casbvp's residual says otherwise.
    model = thesis_chain(TABLE10[1], 4, "d")
    bvp, _ = manufactured(model, np.array([0.01, 0.7, 0.02, 0.8]), 0.0, 100.0, ["x1", "x2"], step=0.02, segments=50)
    sol = casbvp.solve(bvp, "ipopt", segments=50, step=0.02, throw=False,
                       ipopt_options={"tol": 1e-1, "constr_viol_tol": 1e-3, "acceptable_tol": 1e-1})
    assert sol.stats["backend"]["return_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert sol.status is Status.RESIDUAL_ABOVE_TOL and not sol.success
    assert sol.max_residual > 1e-9


def test_backend_failure_is_reported():
    model = casbvp.chain([10.0, 10.0], [100.0, 100.0], alpha=[0.3, 0.3], beta=[0.3, 0.3])
    bc = casbvp.LinearBC.from_values(model, {"x1": 0.01, "x2": 0.02}, {"v1": -0.6113, "v2": -0.8557})
    bvp = casbvp.BVP(model, (0.0, 10.0), bc)
    # x1 is fixed at 0.01 at t = a, so a bound x1 <= 0.001 at every node is infeasible.
    sol = casbvp.solve(bvp, "ipopt", bounds={"x1": (None, 0.001)}, throw=False)
    assert sol.status in (Status.BACKEND_FAILED, Status.MAX_ITERATIONS) and not sol.success
    assert "IPOPT" in sol.message


def test_ipopt_bounds_that_hold_at_the_solution_do_not_change_it():
    model = casbvp.chain([10.0, 10.0], [100.0, 100.0], alpha=[0.3, 0.3], beta=[0.3, 0.3])
    bc = casbvp.LinearBC.from_values(model, {"x1": 0.01, "x2": 0.02}, {"v1": -0.6113, "v2": -0.8557})
    bvp = casbvp.BVP(model, (0.0, 10.0), bc)
    free = casbvp.solve(bvp)
    bounded = casbvp.solve(bvp, "ipopt", bounds={"x1": (-1.0, 1.0), "v2": (-5.0, None)})
    assert np.max(np.abs(free.y_nodes - bounded.y_nodes)) < 1e-9


def test_the_fallback_time_limit_reaches_into_its_newton_solves(monkeypatch):
    # van der Pol, mu = 1: direct Newton and the fallback's "more segments" and "simulated guess"
    # solves fail, the continuation in the conditions' values solves it.  Newton's clock is made to
    # say that every deadline has passed: the direct solve has none (no time limit) and runs as
    # before; each of the fallback's own solves gets the fallback's deadline (`fallback_budget`)
    # and stops before its first iteration, where it used to run all of max_iter.
    import math
    import sys

    import casbvp.solvers

    newton_module = sys.modules["casbvp.solvers.newton"]  # the attribute `newton` of casbvp.solvers is the function
    limit_module = sys.modules["casbvp._time_limit"]
    calls = []
    plain = casbvp.solvers.METHODS["newton"]

    def spy(tr, z0, **options):
        result = plain(tr, z0, **options)
        calls.append((options.get("deadline"), result))
        return result

    def expired(deadline):
        return deadline is not None and math.inf > deadline

    monkeypatch.setitem(casbvp.solvers.METHODS, "newton", spy)
    monkeypatch.setattr(newton_module, "expired", expired)
    assert limit_module.expired is not expired  # the fallback itself keeps the real clock
    sol = casbvp.solve(casbvp.load("table1-mu100"), throw=False, fallback_budget=1e6)
    assert calls[0][0] is None and calls[0][1].status is not Status.SOLVED  # the direct solve
    limited = [result for deadline, result in calls if deadline is not None]
    assert len(limited) >= 2  # more segments, simulated guess (and a continuation's final solve)
    assert all(result.status is Status.TIME_LIMIT and result.iterations == 0 for result in limited)
    assert not sol.success
