"""The scipy.integrate.solve_bvp adapter: same BVP, analytic Jacobians, casbvp's own verdict."""

import numpy as np
import pytest

import casbvp
from casbvp import Status
from reference import TABLE10, exact_linear, manufactured, thesis_chain

CHECK = dict(integrator="cvodes", rtol=1e-12, atol=1e-12)  # the flow that judges scipy's nodes


def test_linear_chain_against_the_exact_solution():
    bvp = casbvp.load("table4-set1-fdv")
    # At scipy tol 1e-8 its error is ~2e-8 relative: asked for 1e-7, checked below against the exact one.
    sol = casbvp.solve(bvp, "scipy", scipy_tol=1e-8, accuracy=1e-7, **CHECK)
    assert sol.success and sol.method == "scipy"
    bc = bvp.bc
    t = np.linspace(0.0, 100.0, 2001)
    exact = exact_linear(bvp.model, bvp.param_vector, bc.A, bc.B, bc.C, 0.0, 100.0)(t)
    # sol(t) is scipy's own interpolant; at scipy tol 1e-8 its error is ~2e-8 relative.
    assert np.max(np.abs(sol(t) - exact).max(axis=1) / np.abs(exact).max(axis=1)) < 1e-7
    assert sol.stats["backend"]["final_nodes"] > sol.stats["backend"]["initial_nodes"]


def test_manufactured_nonlinear_problem():
    ya = np.array([0.01, 0.7, 0.02, 0.8])
    model = thesis_chain(TABLE10[1], 4, "d")
    bvp, _ = manufactured(model, ya, 0.0, 100.0, ["x1", "x2"], segments=50, **CHECK)
    sol = casbvp.solve(bvp, "scipy", segments=50, scipy_tol=1e-9, accuracy=1e-7, **CHECK)
    assert sol.success
    assert np.linalg.norm(sol.y_a - ya) / np.linalg.norm(ya) < 1e-8


def test_unknown_parameter_passes_through():
    osc = casbvp.Model(["x", "v"], {"x": "v", "v": "-w^2*x"}, {"w": 1.0})
    bc = casbvp.LinearBC.from_values(osc, {"x": 0.0, "v": 1.0}, {"x": 0.0}, extra_rows=1)
    sol = casbvp.solve(casbvp.BVP(osc, (0.0, 1.0), bc, unknowns={"w": 3.0}), "scipy", guess="simulate",
                       scipy_tol=1e-10, **CHECK)
    assert sol.unknowns["w"] == pytest.approx(np.pi, rel=1e-10)


def test_collocation_solution_judged_by_a_cruder_flow_is_not_called_solved():
    # scipy converges (its status 0), but against casbvp's default RK4 flow its node values leave
    # defects of ~1e-7: the verdict is casbvp's, and says so.
    sol = casbvp.solve(casbvp.load("table4-set1-fdv"), "scipy", throw=False)
    assert sol.stats["backend"]["return_status"] == 0
    assert sol.status is Status.RESIDUAL_ABOVE_TOL and not sol.success


def test_mesh_limit_is_reported():
    sol = casbvp.solve(casbvp.load("table4-set1-fdv"), "scipy", max_nodes=900, scipy_tol=1e-8, throw=False)
    assert sol.status is Status.MAX_ITERATIONS and "max_nodes" in sol.message


def test_adapter_options_are_validated():
    bvp = casbvp.load("table4-set1-fdv")
    with pytest.raises(casbvp.InputError, match="`scipy_tol` must be a positive number"):
        casbvp.solve(bvp, "scipy", scipy_tol=-1.0)
    with pytest.raises(casbvp.InputError, match="`mesh` must be increasing times"):
        casbvp.solve(bvp, "scipy", mesh=[0.0, 50.0, 40.0, 100.0])
