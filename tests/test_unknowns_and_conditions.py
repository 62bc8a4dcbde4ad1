"""Unknown parameters, nonlinear conditions, and the simulate / guess paths."""

import math
import textwrap

import numpy as np
import pytest

import casbvp


def oscillator():
    return casbvp.Model(["x", "v"], {"x": "v", "v": "-w^2*x"}, {"w": 1.0}, pairs=[("x", "v")])


@pytest.mark.parametrize("method", ["newton", "ipopt"])
@pytest.mark.parametrize("integrator", ["rk4", "cvodes", "collocation"])
def test_unknown_frequency_is_pi(method, integrator):
    # x'' = -w^2 x, x(0) = 0, v(0) = 1, x(1) = 0: the first eigenvalue is w = pi, x = sin(pi t)/pi.
    model = oscillator()
    bc = casbvp.LinearBC.from_values(model, {"x": 0.0, "v": 1.0}, {"x": 0.0}, extra_rows=1)
    bvp = casbvp.BVP(model, (0.0, 1.0), bc, unknowns={"w": 3.0})
    options = {"rk4": dict(step=1e-3), "cvodes": dict(rtol=1e-12, atol=1e-12), "collocation": dict(step=1e-2)}[integrator]
    # From zeros the Jacobian column of w vanishes (x = 0 makes -w^2 x independent of w): start
    # from the IVP through the conditions at a instead.
    sol = casbvp.solve(bvp, method, integrator=integrator, segments=5, guess="simulate", **options)
    assert sol.unknowns["w"] == pytest.approx(math.pi, rel=1e-9)
    t = np.linspace(0, 1, 11)
    np.testing.assert_allclose(sol(t)[0], np.sin(math.pi * t) / math.pi, atol=1e-9)


def test_nonlinear_conditions_from_strings_and_callables():
    model = oscillator()
    texts = casbvp.NonlinearBC(["x_a^2 + v_a^2 - 1", "x_b"])
    func = casbvp.NonlinearBC(lambda ya, yb, p: [ya["x"] ** 2 + ya["v"] ** 2 - 1, yb["x"]])
    for bc in (texts, func):
        bvp = casbvp.BVP(model, (0.0, math.pi / 2), bc)
        sol = casbvp.solve(bvp, integrator="cvodes", rtol=1e-12, atol=1e-12, guess=lambda t: [np.cos(t), -np.sin(t)])
        # x = cos t: x(pi/2) = 0 and x(0)^2 + v(0)^2 = 1.
        assert sol.y_a == pytest.approx([1.0, 0.0], abs=1e-9)


def test_problem_file_with_generic_ode_and_unknowns(tmp_path):
    path = tmp_path / "eigen.toml"
    path.write_text(textwrap.dedent("""
        title = "first eigenvalue"
        [model]
        kind = "ode"
        states = ["x", "v"]
        [model.rhs]
        x = "v"
        v = "-w^2*x"
        [interval]
        a = 0.0
        b = 1.0
        [unknowns]
        w = 3.0
        [bc.a]
        x = 0.0
        v = 1.0
        [bc.b]
        x = 0.0
        [solver]
        guess = "simulate"
        integrator = "cvodes"
        rtol = 1e-12
        atol = 1e-12
        segments = 4
    """))
    sol = casbvp.solve(casbvp.load(path))
    assert sol.unknowns["w"] == pytest.approx(math.pi, rel=1e-9)
    assert sol.summary()["unknowns"]["w"] == pytest.approx(math.pi, rel=1e-9)


def test_guess_forms_agree():
    model = casbvp.chain([10.0, 10.0], [100.0, 100.0], alpha=[0.3, 0.3], beta=[0.3, 0.3])
    bc = casbvp.LinearBC.from_values(model, {"x1": 0.01, "x2": 0.02}, {"v1": -0.6113, "v2": -0.8557})
    bvp = casbvp.BVP(model, (0.0, 20.0), bc)
    first = casbvp.solve(bvp, segments=16)
    for guess in ("zeros", 0.1, [0.01, 0.0, 0.02, 0.0], "simulate", ("simulate", [0, 1, 0, 1]),
                  lambda t: np.zeros((4, np.size(t))), first, first.y_nodes):
        sol = casbvp.solve(bvp, segments=16, guess=guess)
        assert np.max(np.abs(sol.y_nodes - first.y_nodes)) < 1e-12
    with pytest.raises(casbvp.InputError, match="guess array must have shape"):
        casbvp.solve(bvp, segments=16, guess=np.zeros((3, 3)))


def test_simulate_matches_the_solution_it_started_from():
    bvp = casbvp.load("divergence-2dof")
    sol = casbvp.solve(bvp, integrator="cvodes", rtol=1e-12, atol=1e-12)
    ivp = casbvp.simulate(bvp.model, sol.y_a, (0.0, 5.0), params=dict(bvp.params), integrator="cvodes",
                          rtol=1e-12, atol=1e-12)
    assert ivp.success and ivp.method == "simulate"
    t = np.linspace(0.0, 5.0, 51)
    np.testing.assert_allclose(ivp(t), sol(t), atol=1e-8)


def test_jit_gives_the_same_answer_and_is_cached():
    bvp = casbvp.load("table4-set1-fdv")
    plain = casbvp.solve(bvp, segments=40, step=0.01, accuracy=1e-5)
    first = casbvp.solve(bvp, segments=40, step=0.01, jit=True, accuracy=1e-5)
    second = casbvp.solve(bvp, segments=40, step=0.01, jit=True, accuracy=1e-5)
    assert first.stats["jit"] and second.stats["jit"]
    assert not second.stats["compiled"]  # loaded from the on-disk cache
    # The compiled code does the VM's arithmetic (no FMA contraction, casbvp/_jit.py): with gcc the
    # nodes agree to the last bit.  The tolerance is for a compiler that fuses anyway: rounding-level
    # changes of the flow map move the nodes by about eps x conditioning x |y| = 2.2e-16 x 450 x 0.86
    # = 9e-14 at most (1e-14 was seen with FMA on an AMD EPYC).
    np.testing.assert_allclose(first.y_nodes, plain.y_nodes, rtol=0, atol=1e-13)
    np.testing.assert_allclose(second.y_nodes, plain.y_nodes, rtol=0, atol=1e-13)
    # Other parameter values reuse the same compiled library: parameters are inputs, not constants.
    other = casbvp.solve(bvp.replace(params={"beta[1]": 0.1}), segments=40, step=0.01, jit=True, accuracy=1e-5)
    assert other.success and not other.stats["compiled"]


def test_one_compiled_library_serves_every_step_and_segment_count(tmp_path, monkeypatch):
    # The step count is a loop bound at run time, not a constant of the code: refined steps, the error
    # estimate's finer and coarser flows and other segment counts load the library compiled once.
    monkeypatch.setenv("CASBVP_CACHE", str(tmp_path))
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-x - 0.2*v + 0.1*x^3"}, {})
    bvp = casbvp.BVP(model, (0.0, 3.0), casbvp.LinearBC.from_values(model, {"x": 0.1}, {"x": 0.05}))
    for integrator in ("rk4", "rk8"):
        first = casbvp.solve(bvp, segments=4, integrator=integrator, step=0.01, jit=True, accuracy=1e-6)
        assert first.stats["jit"] and first.stats["compiled"]
        for segments, step in ((4, 0.005), (7, 0.03), (1, 0.001)):
            compiled = casbvp.solve(bvp, segments=segments, integrator=integrator, step=step, jit=True, accuracy=1e-6,
                                    throw=False)
            plain = casbvp.solve(bvp, segments=segments, integrator=integrator, step=step, accuracy=1e-6, throw=False)
            assert compiled.stats["jit"] and not compiled.stats["compiled"]
            assert compiled.status is plain.status
            # The loop calls the generated step as CasADi's map does (no FMA contraction): the same
            # numbers, up to eps x conditioning x |y| for a compiler that fuses anyway (see above).
            np.testing.assert_allclose(compiled.y_nodes, plain.y_nodes, rtol=0, atol=1e-13)
            assert compiled.error_estimate == pytest.approx(plain.error_estimate, rel=1e-6, abs=1e-14)
            t = np.linspace(0.0, 3.0, 301)
            np.testing.assert_allclose(compiled(t), plain(t), rtol=0, atol=1e-13)
    assert len(list((tmp_path / "jit").glob("*.so"))) == 2  # one library per integrator


@pytest.mark.parametrize("flow, sens_index, masses",
                         [("rk4", (), 2), ("rk8", (2, 5), 2), ("rk4", (3,), 7), ("rk8", (), 7)])
def test_compiled_sensitivities_equal_the_virtual_machine_s(flow, sens_index, masses):
    # 2 masses: the step's Jacobian inlined; 7 (14 states): the large chains' sparse form.
    from casbvp.integrators import RK4Flow, RK8Flow

    model = casbvp.chain([1.0 + i for i in range(masses)], [2.0] * masses, k3=[0.5] * masses, c=[0.1] * masses,
                         gamma=[0.05] * masses)  # nonlinear: the sensitivities depend on the state
    q = np.concatenate([model.param_values(), np.zeros(len(model.inputs))])
    Y = np.random.default_rng(5).normal(size=(model.n_states, 6)) * 0.5
    flow_class = {"rk4": RK4Flow, "rk8": RK8Flow}[flow]
    plain = flow_class(model, np.linspace(0.0, 12.0, 7), 30, sens_index)
    compiled = flow_class(model, np.linspace(0.0, 12.0, 7), 30, sens_index)
    compiled.jit()
    end, S = plain.sensitivities(Y, q)
    end_c, S_c = compiled.sensitivities(Y, q)
    assert S_c.shape == S.shape == (model.n_states, model.n_states + len(sens_index), 6)
    np.testing.assert_allclose(end_c, end, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(S_c, S, rtol=1e-13, atol=1e-14 * np.abs(S).max())
    np.testing.assert_allclose(compiled.propagate(Y, q), end, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(compiled.propagate_one(Y[:, 2], 2, q), end[:, 2], rtol=1e-14, atol=1e-15)


def test_the_eighth_order_tableau_is_scipy_s_dop853():
    # casbvp keeps DOP853's coefficients as text (importing scipy.integrate costs more than a solve).
    from scipy.integrate._ivp import dop853_coefficients as dop853

    from casbvp.integrators import _DOP853_A, _DOP853_B, _DOP853_C

    stages = dop853.N_STAGES
    A = np.zeros((stages, stages))
    for i, row in _DOP853_A.items():
        for j, value in row.items():
            A[i, j] = value
    B = np.zeros(stages)
    for i, value in _DOP853_B.items():
        B[i] = value
    # Decimal literals parse to the same doubles everywhere.
    np.testing.assert_array_equal(A, dop853.A[:stages, :stages])
    np.testing.assert_array_equal(B, dop853.B)
    np.testing.assert_array_equal(np.array(_DOP853_C), dop853.C[:stages])


def test_step_that_does_not_divide_the_segment_is_reported():
    bvp = casbvp.load("table4-set1-fdv")
    sol = casbvp.solve(bvp, segments=10, step=0.03, throw=False)
    assert sol.discretely_solved and sol.stats["step"] == pytest.approx(10.0 / 333)
    assert "does not divide" in sol.message


def test_jit_cache_tells_apart_constants_that_differ_in_the_seventh_digit():
    def bvp(c):
        model = casbvp.Model(["x", "v"], {"x": "v", "v": f"-x + {c} - 1000000"})
        return casbvp.BVP(model, (0.0, 2.0), casbvp.LinearBC.from_values(model, {"x": 0.0}, {"x": 0.0}))
    for c in ("1000000.1", "1000000.4"):
        compiled = casbvp.solve(bvp(c), segments=4, step=0.01, jit=True)
        plain = casbvp.solve(bvp(c), segments=4, step=0.01)
        assert compiled.stats["compiled"]  # a new library for each constant
        np.testing.assert_allclose(compiled.y_a, plain.y_a, rtol=0, atol=1e-12)


def test_jit_auto_compiles_small_models_and_otherwise_uses_only_what_is_cached(tmp_path, monkeypatch):
    from casbvp.integrators import RK4Flow

    monkeypatch.setenv("CASBVP_CACHE", str(tmp_path))

    def bvp():  # a new model each time: flows are cached per model, so each solve looks in the disk cache
        model = casbvp.Model(["x", "v"], {"x": "v", "v": "-x - 0.3*v + 0.2*x^3"})
        return casbvp.BVP(model, (0.0, 2.0), casbvp.LinearBC.from_values(model, {"x": 0.1}, {"x": 0.05}))

    settings = dict(segments=4, step=0.01, accuracy=1e-6)
    plain = casbvp.solve(bvp(), **settings)
    small = casbvp.solve(bvp(), jit="auto", **settings)
    assert small.stats["jit"] and small.stats["compiled"] and not small.stats["notes"]
    # The same arithmetic as the virtual machine (see test_jit_gives_the_same_answer_and_is_cached).
    np.testing.assert_allclose(small.y_nodes, plain.y_nodes, rtol=0, atol=1e-13)
    assert small.error_estimate == pytest.approx(plain.error_estimate, rel=1e-6, abs=1e-14)
    assert small.status is plain.status

    # A flow that is not cheap to compile: compiled code only from the cache, and no note without it.
    monkeypatch.setattr(RK4Flow, "cheap_to_compile", lambda self: False)
    monkeypatch.setenv("CASBVP_CACHE", str(tmp_path / "other"))
    missing = casbvp.solve(bvp(), jit="auto", **settings)
    assert not missing.stats["jit"] and not missing.stats["notes"] and "jit" not in missing.message
    np.testing.assert_array_equal(missing.y_nodes, plain.y_nodes)  # the virtual machine, as without jit
    assert casbvp.solve(bvp(), jit=True, **settings).stats["compiled"]
    cached = casbvp.solve(bvp(), jit="auto", **settings)
    assert cached.stats["jit"] and not cached.stats["compiled"]
    np.testing.assert_allclose(cached.y_nodes, plain.y_nodes, rtol=0, atol=1e-13)
    # CVODES has no compiled form: "auto" runs it as it is, without a note.
    ode = casbvp.solve(bvp(), integrator="cvodes", segments=4, jit="auto", accuracy=1e-6)
    assert ode.success and not ode.stats["jit"] and not ode.stats["notes"]
    with pytest.raises(casbvp.InputError, match=r"`jit` must be True or False \(or 'auto'\), got 'yes'"):
        casbvp.solve(bvp(), jit="yes", **settings)


@pytest.mark.parametrize("integrator", ["cvodes", "collocation"])
def test_integrator_failure_is_a_status_not_an_exception(integrator):
    # x' = x^2 from x(0) = 1 blows up at t = 1: CVODES gives up, the collocation Newton fails.  (CVODES
    # used to run all of its 1e6 steps at the singularity, 19 s a call; its floor on the step, 1e-14
    # of the segment, stops it at once.)
    model = casbvp.Model(["x"], {"x": "x^2"})
    bvp = casbvp.BVP(model, (0.0, 2.0), casbvp.LinearBC([[1.0]], [[0.0]], [1.0]))
    sol = casbvp.solve(bvp, integrator=integrator, segments=1, step=0.01, max_iter=5, throw=False, fallback=None)
    assert not sol.success
    ivp = casbvp.simulate(model, [1.0], (0.0, 2.0), integrator=integrator, segments=1, step=0.01)
    assert not ivp.success and ivp.status is casbvp.Status.NON_FINITE


def test_jit_falls_back_to_portable_flags_when_the_compiler_has_no_native_target(tmp_path, monkeypatch):
    # A compiler that refuses -march=native (as some cross or older compilers do).
    wrapper = tmp_path / "cc-without-native"
    wrapper.write_text('#!/bin/sh\nfor a in "$@"; do [ "$a" = "-march=native" ] && { echo "error: unsupported '
                       '-march=native" >&2; exit 1; }; done\nexec gcc "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    monkeypatch.setenv("CASBVP_CACHE", str(tmp_path / "cache"))
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-x - 0.1*v + 0.3*x^3"})
    bvp = casbvp.BVP(model, (0.0, 2.0), casbvp.LinearBC.from_values(model, {"x": 0.1}, {"x": 0.05}))
    compiled = casbvp.solve(bvp, segments=4, step=0.01, jit=True)
    plain = casbvp.solve(bvp, segments=4, step=0.01)
    assert compiled.stats["jit"] and compiled.stats["compiled"] and "jit not used" not in compiled.message
    assert compiled.stats["compile_flags"] and "-march=native" not in compiled.stats["compile_flags"]
    assert 0 < compiled.stats["compile_c_seconds"] <= compiled.stats["compile_seconds"]
    np.testing.assert_allclose(compiled.y_a, plain.y_a, rtol=0, atol=1e-12)


def test_replace_keeps_the_unknowns_and_their_guesses():
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-k*x"}, params={"k": 1.0})
    bc = casbvp.LinearBC.from_values(model, {"x": 0.1, "v": 0.0}, {"x": -0.05}, extra_rows=1)
    bvp = casbvp.BVP(model, (0.0, 3.0), bc, unknowns={"k": 7.0})
    renamed = bvp.replace(title="renamed")
    assert dict(renamed.unknowns) == {"k": 7.0} and renamed.title == "renamed"
    with pytest.raises(casbvp.InputError, match="given both as a parameter value and as an unknown"):
        bvp.replace(params={"k": 5.0})
