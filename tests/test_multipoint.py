"""Conditions at more than two times: exact linear answers, a nonlinear one re-integrated, every
method, continuation in a condition value, problem files, and bad input."""

import json

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

import casbvp
from casbvp.cli import main
from casbvp.multipoint import MultipointBVP

# Thesis Table 4, data set i: a linear self-excited chain, whose flow is the matrix exponential.
TABLE4 = dict(m=[10.0, 10.0], k=[100.0, 100.0], alpha=[0.3, 0.3], beta=[0.3, 0.3])
GRID = np.linspace(0.0, 40.0, 801)


def linear_chain():
    return casbvp.chain(**TABLE4)


def exact_linear(model, rows, C):
    """The exact solution of Σ_k A_k·y(t_k) = C for the linear chain: y(t) = expm(J t)·y0 with y0
    from one dense solve, ``rows`` a list of (time, A_k)."""
    J = model.jacobian(0.0, np.zeros(model.n_states), model.param_values())
    matrix = sum(A @ scipy.linalg.expm(J * t) for t, A in rows)
    y0 = np.linalg.solve(matrix, np.asarray(C, dtype=float))
    return lambda t: np.stack([scipy.linalg.expm(J * ti) @ y0 for ti in np.atleast_1d(t)], axis=1)


def relative_error(solution, exact, t=GRID):
    reference = exact(t)
    return float(np.max(np.max(np.abs(solution(t) - reference), axis=1) / np.max(np.abs(reference), axis=1)))


def unit_rows(n, entries):
    """A_k with one 1 per (row, state) entry."""
    A = np.zeros((n, n))
    for row, state in entries:
        A[row, state] = 1.0
    return A


def test_named_values_at_an_interior_time_match_the_matrix_exponential():
    model = linear_chain()
    bvp = casbvp.BVP(model, (0.0, 40.0), casbvp.MultipointBC({0: {"x1": 0.01, "x2": 0.02}, 12.5: {"x2": 0.0},
                                                               "b": {"v1": 0.07}}))
    assert isinstance(bvp, MultipointBVP) and bvp.times == (0.0, 12.5, 40.0)
    exact = exact_linear(model, [(0.0, unit_rows(4, [(0, 0), (1, 2)])), (12.5, unit_rows(4, [(2, 2)])),
                                 (40.0, unit_rows(4, [(3, 1)]))], [0.01, 0.02, 0.0, 0.07])
    solution = casbvp.solve(bvp)
    assert solution.success
    # Solved means within the accuracy (1e-8) of the ODE's solution, which the exponential gives.
    assert relative_error(solution, exact) <= 1e-8
    assert solution.error_estimate <= 1e-8
    # The interior time is a node: the condition holds there on the node state itself.
    at = solution.at_condition_times()
    assert abs(at[2, 1]) <= 1e-9 * 0.1 and at[1, 2] == pytest.approx(0.07, abs=1e-10)
    assert 12.5 in solution.t_nodes


def test_rows_tying_interior_and_end_states_on_uneven_pieces_to_a_tight_accuracy():
    # Four times, pieces of 3, 9.5 and 27.5 s; one row ties x1(3) to x1(40), one v2(12.5) to v1(0).
    model = linear_chain()
    A0 = unit_rows(4, [(0, 0), (1, 2)])
    A0[3, 1] = -0.5
    A3 = np.zeros((4, 4))
    A3[2, 0] = -1.0
    A1 = unit_rows(4, [(2, 0)])
    A2 = unit_rows(4, [(3, 3)])
    C = [0.01, 0.02, 0.0, 0.05]
    bc = casbvp.MultipointBC(times=[0.0, 3.0, 12.5, 40.0], A=[A0, A1, A2, A3], C=C)
    exact = exact_linear(model, [(0.0, A0), (3.0, A1), (12.5, A2), (40.0, A3)], C)
    solution = casbvp.solve(casbvp.BVP(model, (0.0, 40.0), bc), accuracy=1e-10)
    assert solution.success and solution.error_estimate <= 1e-10
    assert relative_error(solution, exact) <= 1e-10


def test_every_method_and_the_string_and_callable_forms_give_the_same_answer():
    model = linear_chain()
    named = casbvp.BVP(model, (0.0, 40.0), casbvp.MultipointBC({0: {"x1": 0.01, "x2": 0.02}, 12.5: {"x2": 0.0},
                                                                40: {"v1": 0.07}}))
    reference = casbvp.solve(named)
    strings = casbvp.MultipointBC(g=["x1(0) - 0.01", "x2(a) - 0.02", "x2(12.5)", "v1(b) - 0.07"])
    callable_ = casbvp.MultipointBC(times=[0, 12.5, "b"],
                                    g=lambda Y, p: [Y[0]["x1"] - 0.01, Y[0]["x2"] - 0.02, Y[1]["x2"], Y[2]["v1"] - 0.07])
    scale = np.max(np.abs(reference(GRID)), axis=1)
    for bc in (strings, callable_):
        solution = casbvp.solve(casbvp.BVP(model, (0.0, 40.0), bc))
        assert solution.success
        assert np.max(np.abs(solution(GRID) - reference(GRID)).max(axis=1) / scale) <= 2e-8
    for method in ("ipopt", "kalnins-lestingi"):
        solution = casbvp.solve(named, method)
        assert solution.success, method
        # Both within 1e-8 of the true solution, so within 2e-8 of each other.
        assert np.max(np.abs(solution(GRID) - reference(GRID)).max(axis=1) / scale) <= 2e-8, method


def test_nonlinear_chain_with_an_interior_condition_holds_when_re_integrated():
    # The bundled 2-DOF self-excited chain (cubic springs, gamma x^2 v) with x2(12.5) = 0.
    bvp = casbvp.load("multipoint-2dof")
    solution = casbvp.solve(bvp)
    assert solution.success
    model = bvp.model
    rhs = model.rhs_function
    p, u = model.param_values(dict(bvp.params)), np.zeros(0)
    run = solve_ivp(lambda t, y: np.asarray(rhs(t, y, p, u)).ravel(), (0.0, 40.0), solution.y_a, method="DOP853",
                    rtol=1e-13, atol=1e-15, dense_output=True)
    scale = np.max(np.abs(run.sol(GRID)), axis=1)
    assert np.max(np.abs(solution(GRID) - run.sol(GRID)).max(axis=1) / scale) <= 1e-8
    # The conditions, on the independent trajectory from the returned y(a).
    assert abs(run.sol(12.5)[2]) <= 1e-8 * scale[2]
    assert run.sol(40.0)[1] == pytest.approx(0.07, abs=1e-8 * scale[1])


def test_no_solution_is_never_solved():
    # x'' = -x with x(0) = 0 and x(pi) = 1 at an interior time: x = c sin t has x(pi) = 0.
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-x"})
    bvp = casbvp.BVP(model, (0.0, 4.0), casbvp.MultipointBC({0: {"x": 0.0}, float(np.pi): {"x": 1.0}}))
    for method in casbvp.METHODS:
        solution = casbvp.solve(bvp, method, throw=False)
        assert not solution.success, method


def test_continuation_in_an_interior_condition_value():
    model = linear_chain()
    bvp = casbvp.BVP(model, (0.0, 40.0), casbvp.MultipointBC({0: {"x1": 0.01, "x2": 0.02}, 12.5: {"x2": 0.0},
                                                               40: {"v1": 0.07}}))
    branch = casbvp.continuation(bvp, "x2(12.5)", to=0.01, max_steps=20)
    assert branch.attrs["stop"] == "target reached"
    last = branch.iloc[-1]
    assert last["x2(12.5)"] == pytest.approx(0.01, abs=1e-12)
    exact = exact_linear(model, [(0.0, unit_rows(4, [(0, 0), (1, 2)])), (12.5, unit_rows(4, [(2, 2)])),
                                 (40.0, unit_rows(4, [(3, 1)]))], [0.01, 0.02, 0.01, 0.07])
    expected = exact([12.5])[:, 0]
    got = np.array([last[f"{s}(12.5)"] for s in model.states])
    assert np.max(np.abs(got - expected) / np.max(np.abs(exact(GRID)), axis=1)) <= 1e-8


def test_conditions_at_a_and_b_only_stay_a_two_point_problem():
    bvp = casbvp.BVP(linear_chain(), (0.0, 100.0), casbvp.MultipointBC({"a": {"x1": 0.01, "x2": 0.02},
                                                                         100: {"v1": -0.6113, "v2": -0.8557}}))
    assert type(bvp) is casbvp.BVP
    assert np.array_equal(bvp.bc.C, [0.01, 0.02, -0.6113, -0.8557])


@pytest.mark.parametrize("conditions, fragment", [
    ({0: {"x1": 0.01, "x2": 0.02}, 50: {"x2": 0.0}, 40: {"v1": 0.07}}, "condition time 50 is outside the interval"),
    ({0: {"x1": 0.01, "x2": 0.02}, 12.5: {"x2": 0.0}}, "must have 4 rows (4 states), got 3"),
    ({0: {"x1": 0.01, "x2": 0.02}, 12.5: {"x2": 0.0, "y": 1.0}}, "unknown state 'y'"),
    ({0: {"x1": 0.01, "x2": 0.02}, 12.5: {"x2": "zero"}, 40: {"v1": 0.07}}, "must be a number"),
    ({0: {"x1": 0.01, "x2": 0.02}, "noon": {"x2": 0.0}, 40: {"v1": 0.07}}, "is not a number"),
    ({0: {"x1": 0.01, "x2": float("nan")}, 12.5: {"x2": 0.0}, 40: {"v1": 0.07}}, "must be finite"),
])
def test_bad_named_conditions(conditions, fragment):
    with pytest.raises(casbvp.InputError) as caught:
        casbvp.BVP(linear_chain(), (0.0, 40.0), casbvp.MultipointBC(conditions))
    assert fragment in str(caught.value) and "\n" not in str(caught.value)


def test_contradicting_conditions_at_one_time_are_refused():
    # x2(12.5) = 0 and x2(12.5) = 1 as two rows of the matrix form: rank 3 where 4 are needed.
    A1 = np.zeros((4, 4))
    A1[2, 2] = A1[3, 2] = 1.0
    with pytest.raises(casbvp.InputError, match="rank-deficient: condition\\(s\\) 4"):
        casbvp.BVP(linear_chain(), (0.0, 40.0),
                   casbvp.MultipointBC(times=[0, 12.5], A=[unit_rows(4, [(0, 0), (1, 2)]), A1], C=[0.01, 0.02, 0, 1]))
    with pytest.raises(casbvp.InputError, match="'x2' is given twice at t = 0"):
        casbvp.BVP(linear_chain(), (0.0, 40.0),
                   casbvp.MultipointBC({"a": {"x1": 0.01, "x2": 0.02}, 0.0: {"x2": 0.03}, 12.5: {"x2": 0.0}}))


FILE = """title = "multipoint"
[model]
kind = "chain"
m = [10.0, 10.0]
k = [100.0, 100.0]
alpha = [0.3, 0.3]
beta = [0.3, 0.3]
[interval]
a = 0.0
b = 40.0
[bc.a]
x1 = 0.01
x2 = 0.02
[bc.at."{when}"]
x2 = 0.0
[bc.b]
v1 = 0.07
"""


def test_problem_file_solves_and_reports_the_interior_states(tmp_path, capsys):
    path = tmp_path / "multipoint.toml"
    path.write_text(FILE.format(when="12.5"))
    assert main(["solve", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["success"] and [row["t"] for row in summary["y_at"]] == [0.0, 12.5, 40.0]
    assert abs(summary["y_at"][1]["x2"]) <= 1e-10 and summary["y_b"]["v1"] == pytest.approx(0.07, abs=1e-12)


def test_problem_file_with_a_time_outside_the_interval_exits_2_and_writes_nothing(tmp_path, capsys):
    path = tmp_path / "multipoint.toml"
    path.write_text(FILE.format(when="52.5"))
    out = tmp_path / "out"
    assert main(["solve", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "condition time 52.5 is outside the interval [0, 40]" in err[0]
    assert not out.exists()


def test_compare_judges_every_method_against_the_reference():
    bvp = casbvp.BVP(linear_chain(), (0.0, 40.0), casbvp.MultipointBC({0: {"x1": 0.01, "x2": 0.02}, 12.5: {"x2": 0.0},
                                                                        40: {"v1": 0.07}}))
    frame = casbvp.compare(bvp, ("newton", "kalnins-lestingi"), isolate=False, accuracy=1e-6)
    assert frame.attrs["reference"]["success"]
    assert frame["meets_accuracy"].all() and (frame["error"] <= 1e-6).all()


def test_sweep_warm_starts_agree_with_direct_solves():
    frame = casbvp.sweep("multipoint-2dof", {"beta[1]": [0.2, 0.25, 0.3]}, what="bvp", workers=1, progress=False)
    assert list(frame["stability"]) == ["solved"] * 3
    assert "previous_step" in set(frame["start"])  # started from the previous point's nodes
    bvp = casbvp.load("multipoint-2dof")
    for beta, v1 in zip(frame["beta[1]"], frame["v1(a)"]):
        direct = casbvp.solve(bvp.replace(params={"beta[1]": float(beta)}))
        # Two answers each within 1e-8 (relative to v1's largest value, about 0.25) of the truth.
        assert abs(direct.y_a[1] - v1) <= 2e-8 * np.max(np.abs(direct.y_nodes[1]))


def test_a_solution_as_guess_keeps_its_unknowns_and_a_file_s_segments_are_shared():
    # x'' = -k x with x(0) = 0.1, v(0) = 0 and x(1.5) = -0.05 has a root for every branch of
    # cos(1.5·sqrt(k)) = -1/2; the root near k = 7.8 must stay the one found from it.
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-k*x"}, params={"k": 1.0})
    bc = casbvp.MultipointBC({0: {"x": 0.1, "v": 0.0}, 1.5: {"x": -0.05}})
    bvp = casbvp.BVP(model, (0.0, 3.0), bc, unknowns={"k": 7.0})
    first = casbvp.solve(bvp)
    expected = (4 * np.pi / 3 / 1.5) ** 2  # 1.5·sqrt(k) = 4π/3 (2π/3 is the other root, k = 1.95)
    assert first.unknowns["k"] == pytest.approx(expected, rel=1e-8)
    again = casbvp.solve(bvp.replace(unknowns={"k": 1.0}), guess=first)
    assert again.unknowns["k"] == pytest.approx(expected, rel=1e-8) and again.stats["iterations"] <= 1
    shared = bvp.replace(solver_options={"segments": 10})
    assert len(casbvp.solve(shared).t_nodes) - 1 == 10


def test_continuable_condition_values_are_named_as_given():
    bvp = casbvp.load("multipoint-2dof")
    with pytest.raises(casbvp.InputError) as caught:
        casbvp.continuation(bvp, "x1(12.5)", to=0.01, max_steps=2)
    assert "no condition fixes x1(12.5) alone" in str(caught.value)
    assert "x1(a), x2(a), x2(12.5), v1(b)" in str(caught.value)
