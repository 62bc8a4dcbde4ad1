"""Manufactured nonlinear BVPs from the thesis's data: conditions read off an IVP, then solved.

y(a) is chosen, an IVP is integrated to b, half of the conditions are kept at a and half at b.
With the same flow map on both sides the BVP's exact discrete solution is that IVP, so y(a) must be
recovered up to rounding (consistency); with CVODES on both sides, up to CVODES's accuracy.
"""

import itertools

import numpy as np
import pytest

import casbvp
from reference import CASES, COMBINATIONS, TABLE10, TABLE12, manufactured, thesis_chain

YA_2DOF = np.array([0.01, 0.70, 0.02, 0.80])           # Table 5 values
YA_3DOF = np.array([0.01, 0.70, 0.02, 0.80, 0.80, 0.90])  # Table 11 values
PATTERNS_2DOF = {"table9": ["x1", "x2"], "velocities-at-a": ["v1", "v2"], "mass1-at-a": ["x1", "v1"]}
PATTERNS_3DOF = {"table11": ["x1", "x2", "x3"], "mixed": ["x1", "v2", "x3"]}
SETS = list(itertools.product(COMBINATIONS, CASES))
# IPOPT solves the same residual as newton (both objectives recover the 4-d manufactured solution in
# test_ipopt.py; it agrees with newton in test_compare.py), at several seconds a set: by default it
# runs here on the set with every nonlinear element (4, d); the other 15 sets of each table run with
# `-m slow` (newton runs on all 16 by default).
REPRESENTATIVE_SETS = {(4, "d")}


def by_method(sets):
    """(combination, case, method) for newton and ipopt, the ipopt sets outside REPRESENTATIVE_SETS marked slow."""
    return [pytest.param(combination, case, method,
                         marks=pytest.mark.slow if method == "ipopt" and (combination, case) not in REPRESENTATIVE_SETS
                         else ())
            for method in ("newton", "ipopt") for combination, case in sets]


def relative_error(sol, ya):
    return float(np.linalg.norm(sol.y_a - ya) / np.linalg.norm(ya))


@pytest.mark.parametrize("combination, case, method", by_method(SETS))
def test_table10_set1_rk4_consistency(combination, case, method):
    model = thesis_chain(TABLE10[1], combination, case)
    for pattern, at_a in PATTERNS_2DOF.items():
        bvp, _ = manufactured(model, YA_2DOF, 0.0, 100.0, at_a, step=0.02, segments=50)
        for guess in (None, "simulate"):
            # The discrete solution at the IVP's own step is what consistency is about; that step is
            # far too coarse for the default accuracy, which the verdict says (accuracy_not_reached).
            sol = casbvp.solve(bvp, method, segments=50, step=0.02, guess=guess, throw=False)
            assert sol.discretely_solved and sol.max_residual <= 1e-9
            assert relative_error(sol, YA_2DOF) < 1e-8, (pattern, guess)


@pytest.mark.parametrize("combination, case, method", by_method(SETS))
def test_table12_3dof_rk4_consistency(combination, case, method):
    model = thesis_chain(TABLE12, combination, case)
    for pattern, at_a in PATTERNS_3DOF.items():
        bvp, _ = manufactured(model, YA_3DOF, 0.0, 50.0, at_a, step=0.02, segments=25)
        sol = casbvp.solve(bvp, method, segments=25, step=0.02, guess="simulate", throw=False)
        assert sol.discretely_solved and sol.max_residual <= 1e-9
        assert relative_error(sol, YA_3DOF) < 1e-8, pattern


CVODES = dict(integrator="cvodes", rtol=1e-12, atol=1e-12)
# CVODES at 1e-12 over these horizons is good to a few 1e-9 (its estimate says so): the accuracy these
# tests ask of it, and check against the manufactured y(a).
CVODES_ACCURACY = 1e-7


@pytest.mark.parametrize("combination, case, method", by_method(SETS))
def test_table10_set1_cvodes(combination, case, method):
    model = thesis_chain(TABLE10[1], combination, case)
    bvp, _ = manufactured(model, YA_2DOF, 0.0, 100.0, PATTERNS_2DOF["table9"], segments=50, **CVODES)
    sol = casbvp.solve(bvp, method, segments=50, accuracy=CVODES_ACCURACY, **CVODES)
    assert sol.success
    assert relative_error(sol, YA_2DOF) < 1e-7


@pytest.mark.parametrize("method", ["newton", "ipopt"])
@pytest.mark.parametrize("combination", COMBINATIONS)
def test_table12_3dof_cvodes(combination, method):
    model = thesis_chain(TABLE12, combination, "d")
    bvp, _ = manufactured(model, YA_3DOF, 0.0, 50.0, PATTERNS_3DOF["table11"], segments=25, **CVODES)
    sol = casbvp.solve(bvp, method, segments=25, accuracy=CVODES_ACCURACY, **CVODES)
    assert sol.success
    assert relative_error(sol, YA_3DOF) < 1e-7


# The bound is the same statement for every set; by default it is checked on the plainest and the
# fullest (REPRESENTATIVE_SETS), the other 14 with `-m slow`.
@pytest.mark.parametrize("combination, case", [
    pytest.param(combination, case, marks=() if (combination, case) in REPRESENTATIVE_SETS else pytest.mark.slow)
    for combination, case in SETS])
def test_table10_set2_error_is_bounded_by_conditioning(combination, case):
    # Data set 2 under the Table 9 pattern amplifies errors by about 1e5: the error achieved with
    # CVODES is reported beside casbvp's conditioning estimate.  The manufactured nodes are exact
    # for this flow map, so the error comes from the residual left at the solution (CVODES's
    # step selection makes the flow non-smooth at ~1e-13) and must stay within conditioning x residual.
    model = thesis_chain(TABLE10[2], combination, case)
    bvp, ivp = manufactured(model, YA_2DOF, 0.0, 100.0, PATTERNS_2DOF["table9"], segments=50, **CVODES)
    # The discrete solution of the fixed CVODES flow is what is bounded here (on this family CVODES at
    # 1e-12 is 1e-7 off the ODE's solution, which the verdict says: accuracy_not_reached).
    sol = casbvp.solve(bvp, segments=50, throw=False, **CVODES)
    assert sol.discretely_solved
    exact = ivp.y_nodes
    scaled_error = np.max(np.abs(sol.y_nodes - exact) / (1 + np.abs(exact)))
    print(f"set 2, combination {combination}, case {case}: error(y(a)) {relative_error(sol, YA_2DOF):.2e}, "
          f"conditioning {sol.conditioning:.2e}, residual {sol.max_residual:.1e}")
    assert sol.conditioning > 1e4  # this family is ill-conditioned, and the estimate says so
    assert scaled_error <= 2 * sol.conditioning * max(sol.max_residual, 1e-16)


def test_newton_spends_one_sweep_per_iteration_in_the_region_of_full_steps():
    """Each accepted full step's residual comes with the Jacobian of the next iteration (one sweep,
    not a residual sweep and then a sensitivity sweep), until the contraction predicts that the
    factors at hand finish the solve: the last steps are then residual sweeps alone.  An affine
    problem (linear model and conditions) takes one Jacobian and one residual."""
    model = thesis_chain(TABLE10[1], 4, "d")
    bvp, _ = manufactured(model, YA_2DOF, 0.0, 100.0, PATTERNS_2DOF["table9"], step=0.02, segments=20)
    sol = casbvp.solve(bvp, segments=20, step=0.02, guess="simulate", estimate_error=False)
    assert sol.success and relative_error(sol, YA_2DOF) < 1e-8
    log = sol.stats["log"]
    assert [entry["lam"] for entry in log] == [1.0] * len(log) and sol.stats["iterations"] >= 3
    assert sol.stats["residual_evaluations"] == sol.stats["iterations"] + 1
    # Quadratic convergence: from the third step on, a correction is small enough for the factors of
    # the step before to finish the solve in one or two residual sweeps.
    reused = [entry.get("jacobian") == "broyden" for entry in log]
    assert 1 <= sum(reused) <= 2 and all(reused[-sum(reused):])
    assert sol.stats["jacobian_evaluations"] == sol.stats["iterations"] - sum(reused)

    linear = casbvp.chain(m=[1.0, 1.0], k=[100.0, 100.0], c=[0.1, 0.1])
    assert linear.affine_in_states(linear.param_values()) and not model.affine_in_states(model.param_values())
    bvp, _ = manufactured(linear, YA_2DOF, 0.0, 20.0, PATTERNS_2DOF["table9"], step=0.01, segments=20)
    sol = casbvp.solve(bvp, segments=20, step=0.01, estimate_error=False)
    assert sol.success and sol.stats["iterations"] == 1
    assert (sol.stats["jacobian_evaluations"], sol.stats["residual_evaluations"]) == (1, 2)
