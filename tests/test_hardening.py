"""Hostile and careless input: what casbvp refuses, and what it never does (issue 15)."""

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import casbvp
from casbvp.cli import main
from casbvp.solvers.stored import MAX_BYTES, StoredGuess


# --- the compiled-code cache ------------------------------------------------------------------

def _jit_problem():
    # A new model object each time: flows are cached per model, so each call looks in the disk cache.
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-x - 0.2*v + 0.1*x^3"})
    return casbvp.BVP(model, (0.0, 1.0), casbvp.LinearBC.from_values(model, {"x": 0.1}, {"x": 0.05}))


def _solve_jit():
    return casbvp.solve(_jit_problem(), segments=2, step=0.05, jit=True, accuracy=1e-4, fallback=None, throw=False)


def _library_names(tmp_path, monkeypatch):
    """The file names under which the cache keeps the compiled flows of `_jit_problem` (the flow and
    those of the error estimate), built once in a cache of their own, so that the files later
    planted elsewhere under these names were never loaded by this process."""
    monkeypatch.setenv("CASBVP_CACHE", str(tmp_path / "first"))
    assert _solve_jit().stats["compiled"]
    names = sorted(library.name for library in (tmp_path / "first" / "jit").glob("*.so"))
    assert names
    return names


def _planted_library(tmp_path, marker):
    """A shared object whose constructor writes `marker` as soon as anything loads it."""
    source = tmp_path / "plant.c"
    source.write_text('#include <stdio.h>\n__attribute__((constructor)) static void run(void) '
                      f'{{ FILE *f = fopen("{marker}", "w"); if (f) {{ fputs("ran", f); fclose(f); }} }}\n')
    library = tmp_path / "plant.so"
    subprocess.run([shutil.which("cc") or "gcc", "-shared", "-fPIC", str(source), "-o", str(library)], check=True)
    return library


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """(a fresh private cache folder with an empty jit folder, the libraries' expected names)."""
    names = _library_names(tmp_path, monkeypatch)
    folder = tmp_path / "cache"
    (folder / "jit").mkdir(parents=True, mode=0o700)
    monkeypatch.setenv("CASBVP_CACHE", str(folder))
    return folder / "jit", names


def test_jit_cache_folders_are_created_private(tmp_path, monkeypatch):
    monkeypatch.setenv("CASBVP_CACHE", str(tmp_path / "new" / "cache"))
    sol = _solve_jit()
    assert sol.stats["jit"] and sol.stats["compiled"]
    for folder in (tmp_path / "new", tmp_path / "new" / "cache", tmp_path / "new" / "cache" / "jit"):
        assert folder.stat().st_mode & 0o777 == 0o700


def test_a_planted_library_is_never_loaded(cache, tmp_path):
    folder, names = cache
    marker = tmp_path / "marker"
    planted = _planted_library(tmp_path, marker)
    for name in names:
        shutil.copy(planted, folder / name)
    sol = _solve_jit()
    assert not marker.exists()
    # Not the one casbvp built: replaced by a build of its own, and the solve is compiled and solved.
    assert sol.success and sol.stats["jit"] and sol.stats["compiled"]
    assert "jit not used" not in sol.message
    assert _solve_jit().stats["compiled"] is False  # the rebuilt library is trusted next time
    assert not marker.exists()


@pytest.mark.parametrize("how", ["writable by group", "owned by another user"])
def test_a_cache_others_can_write_into_is_refused(cache, tmp_path, monkeypatch, how):
    folder, names = cache
    marker = tmp_path / "marker"
    planted = _planted_library(tmp_path, marker)
    for name in names:
        shutil.copy(planted, folder / name)
        # Whoever can write into the folder can also write the hash beside the library.
        (folder / (name + ".sha256")).write_text(hashlib.sha256(planted.read_bytes()).hexdigest() + "\n")
    if how == "writable by group":
        folder.chmod(0o770)
    else:
        real = os.geteuid()
        monkeypatch.setattr(os, "geteuid", lambda: real + 1)
    sol = _solve_jit()
    assert not marker.exists()
    assert sol.success and not sol.stats["jit"]
    assert "jit not used: jit cache folder" in sol.message and "\n" not in sol.message
    assert ("writable by group or others (mode 0770)" if how == "writable by group" else "owned by user id") \
        in sol.message


def test_a_truncated_library_is_rebuilt_once(cache, tmp_path):
    folder, names = cache
    for name in names:
        built = tmp_path / "first" / "jit" / name
        (folder / name).write_bytes(built.read_bytes()[: built.stat().st_size // 2])
        recorded = built.with_name(name + ".sha256")
        if recorded.exists():  # the recorded hash comes along: the file is damaged, not unknown
            shutil.copy(recorded, folder / recorded.name)
    sol = _solve_jit()
    assert sol.success and sol.stats["jit"] and sol.stats["compiled"]
    assert "jit not used" not in sol.message and len(sol.message) < 600
    for name in names:
        recorded = (folder / (name + ".sha256")).read_text().strip()
        assert recorded == hashlib.sha256((folder / name).read_bytes()).hexdigest()


# --- guess files --------------------------------------------------------------------------------

PROBLEM = ('[model]\nkind = "van_der_pol"\n[interval]\na = 0.0\nb = 1.0\n'
           '[bc.a]\nx = 1.0\n[bc.b]\nx = 0.5\n')
SECRET = "root:$6$Zq9x2SECRETHASHvalue0123:19000:0:99999:7:::\ndaemon:*:19000:0:99999:7:::\n"


def _refused(argv, tmp_path, capsys):
    """The single stderr line of a command that must exit 2 and write nothing."""
    out = tmp_path / "out"
    code = main(argv + ["--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert not out.exists()
    return err[0]


@contextlib.contextmanager
def _at_most(seconds):
    """Fail instead of hanging (a FIFO without a writer blocks an open for ever)."""
    def expire(*_):
        raise TimeoutError(f"still blocked after {seconds} s")
    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def test_guess_file_content_never_appears_in_a_message(tmp_path, capsys):
    secret = tmp_path / "shadow"
    secret.write_text(SECRET)
    line = _refused(["solve", "table4-set1-fdv", "--guess", str(secret)], tmp_path, capsys)
    assert "not a trajectory CSV" in line and "SECRET" not in line and "daemon" not in line
    problem_file = tmp_path / "p.toml"
    problem_file.write_text(PROBLEM + '[solver]\nguess_file = "shadow"\n')
    with pytest.raises(ValueError, match="not a trajectory CSV") as err:
        casbvp.load(problem_file)
    assert "SECRET" not in str(err.value) and "daemon" not in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("kind", ["fifo", "/dev/zero", "folder"])
def test_guess_file_must_be_a_regular_file(tmp_path, capsys, kind):
    path = {"fifo": tmp_path / "fifo", "/dev/zero": Path("/dev/zero"), "folder": tmp_path}[kind]
    if kind == "fifo":
        os.mkfifo(path)
    line = _refused(["solve", "table4-set1-fdv", "--guess", str(path)], tmp_path, capsys)
    assert f"--guess {str(path)!r} is not a regular file" in line
    with _at_most(10), pytest.raises(ValueError, match="is not a regular file"):
        StoredGuess(path, casbvp.van_der_pol())


def test_guess_file_size_is_bounded_before_reading(tmp_path):
    big = tmp_path / "big.csv"
    with open(big, "wb") as stream:
        stream.truncate(MAX_BYTES + 1)  # sparse: nothing is allocated
    with pytest.raises(ValueError, match=f"at most {MAX_BYTES // 2**20} MB"):
        StoredGuess(big, casbvp.van_der_pol())


def test_guess_file_with_a_byte_order_mark(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_text("t,x,v\n0,1,2\n1,3,4\n", encoding="utf-8-sig")
    guess = StoredGuess(path, casbvp.van_der_pol())
    assert guess([0.5]).ravel().tolist() == pytest.approx([2.0, 3.0], abs=1e-15)


# --- sweep builders ------------------------------------------------------------------------------

def not_a_problem():
    return 42


def needs_an_argument(size):
    return casbvp.van_der_pol()


@pytest.mark.parametrize("builder, fragment", [
    ("os:system", "names the standard-library module 'os'"),
    ("this:x", "names the standard-library module 'this'"),  # importing it prints the Zen of Python
    ("os.path:join", "names the standard-library module 'os'"),
    ("builtins:exec", "names the standard-library module 'builtins'"),
    ("sys:exit", "names the standard-library module 'sys'"),
    ("casbvp:__version__", "is a str, not a function"),
    ("test_hardening:needs_an_argument", "cannot be called with no arguments"),
    ("test_hardening:not_a_problem", "returned a int; expected a Model, BVP or System"),
])
def test_sweep_builders_that_are_not_problem_builders(tmp_path, capsys, builder, fragment):
    out = tmp_path / "sweep.parquet"
    code = main(["sweep", builder, "--param", "mu=0:1:2", "--out", str(out)])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert code == 2 and len(err) == 1 and fragment in err[0], captured.err
    assert captured.out == "" and not out.exists()


def test_sweep_refuses_a_standard_library_function_from_python():
    with pytest.raises(ValueError, match="names the standard-library module"):
        casbvp.sweep(os.system, ["mu=0:1:2"])


def test_sweep_help_says_that_a_builder_is_run(capsys):
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    assert "imported and run" in " ".join(capsys.readouterr().out.split())


# --- names ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, char, code", [("ｘ1", "ｘ", "U+FF58"), ("𝑥", "𝑥", "U+1D465"), ("xé", "é", "U+00E9")])
def test_state_and_parameter_names_must_be_ascii(name, char, code):
    with pytest.raises(ValueError) as err:
        casbvp.Model([name, "v"], {name: "v", "v": "-v"})
    assert str(err.value).startswith(f"state name {name!r} has the non-ASCII character {char!r} ({code}")
    assert "names must be ASCII identifiers" in str(err.value)
    with pytest.raises(ValueError, match=f"parameter name {name!r} has the non-ASCII character"):
        casbvp.Model(["x", "v"], {"x": "v", "v": "-x"}, params={name: 1.0})


def test_an_expression_is_not_folded_onto_an_ascii_state(tmp_path, capsys):
    # Python's parser reads the full-width 'ｘ' as 'x': the model would be x'' = -x, silently.
    with pytest.raises(ValueError, match=r"has the non-ASCII character 'ｘ' \(U\+FF58, which Python would read as 'x'\)"):
        casbvp.Model(["x", "v"], {"x": "v", "v": "-ｘ"})
    path = tmp_path / "p.toml"
    path.write_text('[model]\nkind = "ode"\nstates = ["x", "v"]\n[model.rhs]\nx = "v"\nv = "-𝑥"\n'
                    '[interval]\na = 0.0\nb = 1.0\n[bc.a]\nx = 1.0\n[bc.b]\nx = 0.5\n', encoding="utf-8")
    line = _refused(["solve", str(path)], tmp_path, capsys)
    assert "model.rhs.v" in line and "U+1D465" in line


# --- problem files that once gave a traceback ----------------------------------------------------

def test_a_toml_nested_too_deeply_is_one_line(tmp_path, capsys):
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n" + PROBLEM)
    line = _refused(["solve", str(path)], tmp_path, capsys)
    assert line.endswith("deep.toml: not valid TOML: arrays or inline tables nested too deeply")
    line = _refused(["sweep", str(path), "--param", "mu=0:1:2"], tmp_path, capsys)
    assert "nested too deeply" in line


def test_a_problem_file_with_a_byte_order_mark_is_read(tmp_path):
    plain, marked = tmp_path / "plain.toml", tmp_path / "marked.toml"
    plain.write_text('title = "marked"\n' + PROBLEM, encoding="utf-8")
    marked.write_text('title = "marked"\n' + PROBLEM, encoding="utf-8-sig")
    assert marked.read_bytes().startswith(b"\xef\xbb\xbf")
    bvp, reference = casbvp.load(marked), casbvp.load(plain)
    assert bvp.title == reference.title == "marked" and bvp.interval == reference.interval


def test_a_title_that_is_not_mathtext_does_not_lose_the_results(tmp_path):
    # Two dollars make matplotlib parse what is between them as mathtext, and '\frac{m1' is not.
    path = tmp_path / "title.toml"
    path.write_text('title = "mass ratio $\\\\frac{m1$ of the chain"\n' + PROBLEM)
    sol = casbvp.solve(casbvp.load(path), segments=4, step=0.01, accuracy=1e-4, throw=False)
    assert sol.success
    sol.save(tmp_path / "out")
    for name in ("trajectory.csv", "summary.json", "xt.png", "phase.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0


# --- killed saves ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_solution(tmp_path_factory):
    path = tmp_path_factory.mktemp("problem") / "p.toml"
    path.write_text(PROBLEM)
    sol = casbvp.solve(casbvp.load(path), segments=4, step=0.01, accuracy=1e-4)
    return path, sol


def _hidden_folder(directory, name, *, locked_file=True, age=3600.0):
    """A `.casbvp-*` folder as a killed save leaves it, last changed `age` seconds before this run."""
    from casbvp.solution import _RUN_STARTED

    work = directory / name
    work.mkdir(parents=True)
    (work / "summary.json").write_text('{"success": true}\n')
    if locked_file:
        (work / ".in-use").write_text("")
    os.utime(work, (_RUN_STARTED - age, _RUN_STARTED - age))
    return work


@pytest.mark.parametrize("locked_file, age", [(True, 5.0), (False, 3600.0)])
def test_a_save_removes_what_killed_saves_left(tmp_path, small_solution, locked_file, age):
    stale = _hidden_folder(tmp_path / "out", ".casbvp-killed", locked_file=locked_file, age=age)
    small_solution[1].save(tmp_path / "out")
    assert not stale.exists()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["phase.png", "summary.json", "trajectory.csv",
                                                                     "xt.png"]


def test_a_save_leaves_folders_in_use_or_too_recent(tmp_path, small_solution):
    import fcntl

    busy = _hidden_folder(tmp_path / "out", ".casbvp-busy")
    recent = _hidden_folder(tmp_path / "out", ".casbvp-recent", locked_file=False, age=5.0)
    with open(busy / ".in-use") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # as a save running in another process holds it
        small_solution[1].save(tmp_path / "out")
        assert busy.exists() and recent.exists()


KILLED_SAVE = """
import os, signal, sys
import casbvp
sol = casbvp.solve(casbvp.load(sys.argv[1]), segments=4, step=0.01, accuracy=1e-4)
assert sol.success
os.replace = lambda *args: os.kill(os.getpid(), signal.SIGKILL)  # killed as it starts moving files in
sol.save(sys.argv[2])
"""


def test_a_killed_save_leaves_no_verdict(tmp_path, small_solution, monkeypatch):
    path, sol = small_solution
    out = tmp_path / "out"
    sol.save(out)  # an earlier run's results
    env = dict(os.environ, MPLBACKEND="Agg")
    result = subprocess.run([sys.executable, "-c", KILLED_SAVE, str(path), str(out)], env=env, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == -signal.SIGKILL, result.stderr
    # The earlier summary is gone (it would vouch for files being replaced); none in the hidden folder.
    assert not (out / "summary.json").exists()
    (hidden,) = out.glob(".casbvp-*")
    assert not any("success" in p.read_text(errors="replace") for p in hidden.rglob("*") if p.is_file())
    # The next run cleans the folder up and writes complete results.
    import casbvp.solution

    monkeypatch.setattr(casbvp.solution, "_RUN_STARTED", time.time() + 1.0)
    sol.save(out)
    assert not list(out.glob(".casbvp-*")) and json.loads((out / "summary.json").read_text())["success"] is True


# --- sizes bounded before any work ------------------------------------------------------------------

@pytest.mark.parametrize("extra, fragment", [
    (["--param", "mu=0:1:1000000000"], "--param mu gives 1e+09 points; a sweep may have at most 2,000,000"),
    (["--param", "mu=0:1:100000", "--param", "mu2=0:1:100000"], "the grid of 100000 mu × 100000 mu2 gives 1e+10"),
    (["--lhs", "1000000000", "--param", "mu=0:1"], "--lhs gives 1e+09 points"),
    (["--workers", "1000", "--param", "mu=0:1:3"], "`workers` must be at most {cores} (the cores this machine has"),
    (["--scheduler", "local:1000", "--param", "mu=0:1:3"], "local:N needs 1 ≤ N ≤ {cores}"),
])
def test_sweep_sizes_are_bounded(tmp_path, capsys, extra, fragment):
    from casbvp.sweep import max_workers

    line = _refused(["sweep", "van-der-pol", *extra], tmp_path, capsys)
    assert fragment.format(cores=max_workers()) in line


@pytest.mark.parametrize("extra, fragment", [
    (["--intervals", "1000000000"], "`intervals` must be at most 100000, got 1000000000"),
    (["--substeps", "1000000000"], "`intervals` × `substeps` = 2e+11 RK4 steps; at most 1e+07"),
])
def test_control_grid_sizes_are_bounded(tmp_path, capsys, extra, fragment):
    assert fragment in _refused(["control", "van-der-pol-actuated", *extra], tmp_path, capsys)


def test_periodic_segments_are_bounded(tmp_path, capsys):
    line = _refused(["periodic", "van-der-pol", "--segments", "1000000000"], tmp_path, capsys)
    assert "`segments` must be at most 100000, got 1000000000" in line
    with pytest.raises(ValueError, match="`segments` must be at most 100000"):
        casbvp.periodic(casbvp.van_der_pol(), segments=10**9)


def test_max_iter_is_bounded(tmp_path, capsys):
    from casbvp.solvers import MAX_ITER

    line = _refused(["solve", "table4-set1-fdv", "--max-iter", "1000000000"], tmp_path, capsys)
    assert f"`max_iter` must be at most {MAX_ITER}, got 1000000000" in line
    with pytest.raises(ValueError, match=f"at most {MAX_ITER}"):
        casbvp.solve(casbvp.load("table4-set1-fdv"), max_iter=MAX_ITER + 1)
