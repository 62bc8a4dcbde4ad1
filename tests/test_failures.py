"""Honest failure: each status reproduced on purpose, with the message that says what to try."""

import numpy as np
import pytest

import casbvp
from casbvp import Status
from reference import TABLE10, manufactured, thesis_chain


def test_long_horizon_one_segment_fails_and_enough_segments_solve():
    bvp = casbvp.load("divergence-2dof")
    one = casbvp.solve(bvp, segments=1, throw=False, fallback=None)
    assert not one.success
    assert one.status is Status.NON_FINITE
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
    assert failed.status is Status.NON_FINITE and not failed.success
    assert failed.y_nodes.shape == (4, 2)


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


def test_a_deadline_stops_newton_within_one_iteration():
    import time

    from casbvp.solvers.newton import newton
    from casbvp.solvers.shooting import Transcription

    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-x - x^3"})
    bvp = casbvp.BVP(model, (0.0, 2.0), casbvp.LinearBC.from_values(model, {"x": 0.0}, {"x": 0.5}))
    tr = Transcription(bvp, segments=4, step=0.01)
    z0 = tr.initial(None)
    free = newton(tr, z0)
    assert free.status is Status.SOLVED and free.iterations >= 3
    stopped = newton(tr, z0, deadline=time.perf_counter())
    assert stopped.status is Status.NOT_CONVERGED and stopped.iterations == 0
    assert "time limit" in stopped.detail
    np.testing.assert_array_equal(stopped.z, z0)  # the iterate it had
    # An iterate within tol is no less solved after the deadline.
    assert newton(tr, free.z, deadline=time.perf_counter()).status is Status.SOLVED


def test_the_fallback_time_limit_reaches_into_its_newton_solves(monkeypatch):
    # van der Pol, mu = 1: direct Newton and the fallback's "more segments" and "simulated guess"
    # solves fail, the continuation in the conditions' values solves it.  Newton's clock is made to
    # say that every deadline has passed: the direct solve has none and runs as before; the
    # fallback's own solves get the fallback's deadline and stop at the first iterate that is not
    # within tol, and the continuation (on the real clock, within its budget) still solves.
    import math
    import types

    import casbvp.solvers
    import sys

    newton_module = sys.modules["casbvp.solvers.newton"]  # the attribute `newton` of casbvp.solvers is the function

    calls = []
    plain = casbvp.solvers.METHODS["newton"]

    def spy(tr, z0, **options):
        result = plain(tr, z0, **options)
        calls.append((options.get("deadline"), result))
        return result

    monkeypatch.setitem(casbvp.solvers.METHODS, "newton", spy)
    monkeypatch.setattr(newton_module, "time", types.SimpleNamespace(perf_counter=lambda: math.inf))
    sol = casbvp.solve(casbvp.load("table1-mu100"), throw=False, fallback_budget=1e6)
    assert sol.success and "continuation" in sol.stats["fallback"][-1]["step"]
    assert calls[0][0] is None and calls[0][1].status is not Status.SOLVED  # the direct solve
    limited = [result for deadline, result in calls if deadline is not None]
    assert len(limited) >= 3  # more segments, simulated guess, the continuation's final solve
    for result in limited:
        assert result.status is Status.SOLVED or (result.iterations == 0 and "time limit" in result.detail)
    assert any(result.status is not Status.SOLVED for result in limited)
