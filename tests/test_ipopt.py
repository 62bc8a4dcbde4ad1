"""IPOPT: both objectives, compiled residual with its Jacobian from the sensitivity sweep."""

import numpy as np
import pytest

import casbvp
from reference import TABLE10, manufactured, thesis_chain

YA = np.array([0.01, 0.7, 0.02, 0.8])


@pytest.fixture(scope="module")
def thesis_case():
    model = thesis_chain(TABLE10[1], 4, "d")
    bvp, _ = manufactured(model, YA, 0.0, 100.0, ["x1", "x2"], step=0.02, segments=50)
    return bvp


@pytest.mark.parametrize("objective", ["feasibility", "least-squares"])
def test_objectives_recover_the_manufactured_solution(thesis_case, objective):
    # The IVP's own step, kept: the discrete solution is the manufactured one (accuracy_not_reached
    # says the step is too coarse for the default accuracy).
    sol = casbvp.solve(thesis_case, "ipopt", segments=50, step=0.02, objective=objective, throw=False)
    assert sol.discretely_solved and sol.stats["backend"]["objective"] == objective
    assert np.linalg.norm(sol.y_a - YA) / np.linalg.norm(YA) < 1e-8


def test_jit_ipopt_uses_the_compiled_residual_and_agrees(thesis_case):
    plain = casbvp.solve(thesis_case, "ipopt", segments=50, step=0.02, throw=False)
    compiled = casbvp.solve(thesis_case, "ipopt", segments=50, step=0.02, jit=True, throw=False)
    again = casbvp.solve(thesis_case, "ipopt", segments=50, step=0.02, jit=True, throw=False)
    assert plain.discretely_solved and compiled.discretely_solved and again.discretely_solved
    assert not plain.stats["backend"]["compiled_residual"]
    assert compiled.stats["backend"]["compiled_residual"] and again.stats["backend"]["compiled_residual"]
    # Nearly the same iterates: the compiled Jacobian is the AD one up to rounding, which may move
    # one of IPOPT's step decisions, not the path.
    assert abs(compiled.stats["iterations"] - plain.stats["iterations"]) <= 1
    assert np.max(np.abs(compiled.y_nodes - plain.y_nodes)) < 1e-10
    # The same library, loaded from the cache, on the same inputs in the same process: the same bits
    # (any difference would mean the cache handed back other code).
    assert np.max(np.abs(again.y_nodes - compiled.y_nodes)) == 0.0


def test_jit_ipopt_with_an_unknown_parameter():
    osc = casbvp.Model(["x", "v"], {"x": "v", "v": "-w^2*x"}, {"w": 1.0})
    bc = casbvp.LinearBC.from_values(osc, {"x": 0.0, "v": 1.0}, {"x": 0.0}, extra_rows=1)
    bvp = casbvp.BVP(osc, (0.0, 1.0), bc, unknowns={"w": 3.0})
    sol = casbvp.solve(bvp, "ipopt", guess="simulate", jit=True, step=1e-3, segments=5)
    assert sol.stats["backend"]["compiled_residual"]
    assert sol.unknowns["w"] == pytest.approx(np.pi, rel=1e-9)
