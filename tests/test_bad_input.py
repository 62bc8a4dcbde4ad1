"""Bad input: a one-line error naming the problem, exit code 2 from the CLI, nothing written."""

import subprocess
import sys
import textwrap

import pytest

import casbvp
from casbvp.cli import main

GOOD = {
    "title": 'title = "ok"',
    "model": textwrap.dedent("""
        [model]
        kind = "chain"
        m = [100.0, 100.0]
        k = [100.0, 100.0]
        c = [0.03, 30.0]"""),
    "interval": "[interval]\na = 0.0\nb = 10.0",
    "bc": "[bc.a]\nx1 = 0.01\nx2 = 0.02\n[bc.b]\nv1 = 0.7\nv2 = 0.8",
}


def problem(**sections):
    parts = dict(GOOD)
    parts.update(sections)
    return "\n".join(text for text in parts.values() if text is not None) + "\n"


ODE = textwrap.dedent("""
    [model]
    kind = "ode"
    states = ["x", "v"]
    [model.rhs]
    x = "v"
    v = "{expr}"
    [params]
    mu = 1.0""")

CASES = [
    ("non-square A", problem(bc="[bc]\nA = [[1,0,0],[0,1,0],[0,0,1],[0,0,0]]\nB = [[0,0,0],[0,0,0],[0,0,0],[1,0,0]]\nC = [0,0,0,0]"),
     "`A` must have shape (4, 4), got (4, 3)"),
    ("rank-deficient", problem(bc="[bc]\nA = [[1,0,0,0],[1,0,0,0],[0,0,1,0],[0,0,0,0]]\nB = [[0,0,0,0],[0,0,0,0],[0,0,0,0],[0,0,0,1]]\nC = [0,0,0,0]"),
     "row(s) 2 of [A B] depend"),
    ("unknown state", problem(bc="[bc.a]\nx1 = 0.01\nx9 = 0.02\n[bc.b]\nv1 = 0.7\nv2 = 0.8"), "unknown state 'x9'"),
    ("a >= b", problem(interval="[interval]\na = 5.0\nb = 5.0"), "a < b"),
    ("zero mass", problem(model=GOOD["model"].replace("m = [100.0, 100.0]", "m = [0.0, 100.0]")), "`m[1]` must be a positive mass"),
    ("negative mass", problem(model=GOOD["model"].replace("m = [100.0, 100.0]", "m = [100.0, -1.0]")), "`m[2]` must be a positive mass"),
    ("NaN parameter", problem(model=GOOD["model"].replace("k = [100.0, 100.0]", "k = [nan, 100.0]")), "`model.k[1]` must be finite"),
    ("lengths disagree", problem(model=GOOD["model"].replace("k = [100.0, 100.0]", "k = [100.0, 100.0, 5.0]")), "`k` has 3 entries but `m` has 2"),
    ("__import__", problem(model=ODE.format(expr="__import__('os').getcwd()"), bc="[bc.a]\nx = 1.0\n[bc.b]\nx = 0.0"), "__import__"),
    ("attribute access", problem(model=ODE.format(expr="x.real"), bc="[bc.a]\nx = 1.0\n[bc.b]\nx = 0.0"), "'x.real' is not allowed"),
    ("missing section", problem(interval=None), "missing section [interval]"),
    ("wrong type", problem(model=GOOD["model"].replace("m = [100.0, 100.0]", 'm = "heavy"')), "`model.m` must be a non-empty list of numbers"),
    ("not TOML", "this is [not toml\n", "not valid TOML"),
    ("unknown kind", problem(model='[model]\nkind = "pendulum"'), "kind must be one of"),
    ("state twice at a", problem(bc="[bc.a]\nx1 = 0.01\ny1 = 0.02\n[bc.b]\nv1 = 0.7\nv2 = 0.8"), "given twice at t = a"),
    ("wrong count", problem(bc="[bc.a]\nx1 = 0.01\n[bc.b]\nv1 = 0.7\nv2 = 0.8"), "expected 4 named condition(s)"),
    ("solver typo", problem(solver="[solver]\nsegmnets = 10"), "unknown key(s) ['segmnets'] in [solver]"),
    ("unknown parameter", problem(params='[params]\n"k[7]" = 1.0'), "unknown parameter 'k[7]'"),
    ("unknown method", problem(solver='[solver]\nmethod = "magic"'), "unknown method 'magic'"),
    ("infinite condition", problem(bc="[bc.a]\nx1 = inf\nx2 = 0.02\n[bc.b]\nv1 = 0.7\nv2 = 0.8"), "must be finite"),
    ("rhs misses a state", problem(model=ODE.replace('v = "{expr}"', ""), bc="[bc.a]\nx = 1.0\n[bc.b]\nx = 0.0"), "no expression for state(s) ['v']"),
    ("unknown name in rhs", problem(model=ODE.format(expr="-omega*x"), bc="[bc.a]\nx = 1.0\n[bc.b]\nx = 0.0"), "unknown name 'omega'"),
]


@pytest.mark.parametrize("label, text, fragment", CASES, ids=[c[0] for c in CASES])
def test_bad_problem_file(tmp_path, capsys, label, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    code = main(["solve", str(path), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert fragment in lines[0] and "bad.toml" in lines[0]
    assert captured.out == ""
    assert not out.exists()  # nothing written
    # The Python API raises the same error, as a ValueError.
    with pytest.raises(ValueError, match="bad.toml"):
        casbvp.load(path)


@pytest.mark.parametrize("argv, fragment", [
    (["solve", "table4-set1-fdv", "--segments", "-3"], "`segments` must be a positive integer"),
    (["solve", "table4-set1-fdv", "--step", "-0.1"], "`step` must be a positive number"),
    (["solve", "table4-set1-fdv", "--tol", "0"], "`tol` must be a positive number"),
    (["solve", "no-such-problem"], "no such file or bundled problem"),
    (["solve", "table4-set1-fdv", "--method", "magic"], "invalid choice"),
    (["solve", "table4-set1-fdv", "--guess", "banana"], "got 'banana': not a number, and no such file"),
    (["simulate", "table4-set1-fdv", "--y0", "1,2"], "`y0` must have 4 entries"),
])
def test_bad_command_line(tmp_path, capsys, argv, fragment):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) if "invalid choice" in fragment else _no_exit():
        code = main(argv + ["--out", str(out)])
        assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0]
    assert not out.exists()


class _no_exit:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_real_process_exit_code_and_no_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(problem(interval="[interval]\na = 1.0\nb = 0.0"))
    result = subprocess.run([sys.executable, "-m", "casbvp.cli", "solve", str(path), "--json"],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stdout == ""
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_python_api_validation_messages():
    model = casbvp.chain([1.0, 1.0], [1.0, 1.0])
    with pytest.raises(casbvp.InputError, match=r"`B` must have the shape of `A` \(4, 4\), got \(4, 3\)"):
        casbvp.LinearBC([[0] * 4] * 4, [[0] * 3] * 4, [0] * 4)
    with pytest.raises(casbvp.InputError, match="`C` must have 4 entries"):
        casbvp.LinearBC(__import__("numpy").eye(4), __import__("numpy").zeros((4, 4)), [0, 0])
    with pytest.raises(casbvp.InputError, match="must have 4 rows"):
        casbvp.BVP(model, (0, 1), casbvp.NonlinearBC(["x1_a", "x2_a", "v1_b"]))
    with pytest.raises(casbvp.InputError, match="unknown parameter 'zeta' to solve for"):
        casbvp.BVP(model, (0, 1), casbvp.LinearBC.from_values(model, {"x1": 0, "x2": 0}, {"v1": 0, "v2": 0}),
                   unknowns={"zeta": 1.0})
    with pytest.raises(casbvp.InputError, match="unknown integrator 'euler'"):
        casbvp.solve(casbvp.BVP(model, (0, 1), casbvp.LinearBC.from_values(model, {"x1": 0, "x2": 0}, {"v1": 0, "v2": 0})),
                     integrator="euler")


@pytest.mark.parametrize("call, fragment", [
    (lambda bvp: casbvp.solve(bvp, guess=float("nan")), "guess contains NaN or Inf"),
    (lambda bvp: casbvp.solve(bvp, guess={"x1": 1.0}), "guess must be"),
    (lambda bvp: casbvp.solve(bvp, guess=("simulate",)), "('simulate', free_values)"),
    (lambda bvp: casbvp.solve(bvp, objective="least-squares"), "unknown option(s) ['objective'] for method 'newton'"),
    (lambda bvp: casbvp.solve(bvp, step="0.1"), "`step` must be a positive number"),
    (lambda bvp: casbvp.solve(bvp, rtol=-1.0), "`rtol` must be a positive number"),
    (lambda bvp: casbvp.solve(bvp, tol=True), "`tol` must be a positive number"),
    (lambda bvp: casbvp.solve(bvp, jit="no"), "`jit` must be True or False"),
    (lambda bvp: casbvp.solve(bvp, segments=10**6), "`segments` must be at most"),
])
def test_solve_keyword_validation(call, fragment):
    bvp = casbvp.load("table4-set1-fdv")
    with pytest.raises(casbvp.InputError) as err:
        call(bvp)
    assert fragment in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("expr, fragment", [
    ("10**400*x", "cannot evaluate"), ("1/0 + x", "cannot evaluate"), ("(-8)**0.5*x", "finite real number"),
    ("1e999*x", "finite real number"), ("-" * 20000 + "x", "at most 10000"),
])
def test_expressions_that_cannot_be_numbers(expr, fragment):
    with pytest.raises(casbvp.ExpressionError, match=fragment.replace("(", r"\(")):
        casbvp.Model(["x", "v"], {"x": "v", "v": expr})


def test_other_model_and_condition_checks():
    with pytest.raises(casbvp.InputError, match="mass numbers"):
        casbvp.chain([1.0, 1.0], [1.0, 1.0], inputs=["a"])
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-x"}, {"x_b": 7.0})
    with pytest.raises(casbvp.InputError, match="'x_b' has the name of a boundary value"):
        casbvp.BVP(model, (0, 1), casbvp.NonlinearBC(["x_a", "x_b"]))
    chain = casbvp.chain([1.0], [1.0])
    bc = casbvp.LinearBC.from_values(chain, {"x1": 0.0, "v1": 1.0}, {"x1": 1.0}, extra_rows=1)
    with pytest.raises(casbvp.InputError, match="'m\\[1\\]' must be positive"):
        casbvp.BVP(chain, (0, 1), bc, unknowns={"m[1]": -1.0})
    sol = casbvp.solve(casbvp.load("table4-set1-fdv"), segments=10)
    with pytest.raises(casbvp.InputError, match="finite"):
        sol([float("nan")])
