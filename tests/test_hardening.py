"""Hostile and careless input: what casbvp refuses, and what it never does (issue 15)."""

import contextlib
import datetime
import hashlib
import importlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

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


def _compiler(path: Path, calls: Path, works: bool) -> None:
    """A C compiler that logs each call to ``calls``, and refuses every source unless it ``works``."""
    run = 'exec gcc "$@"' if works else 'echo "fatal error: the assembler ran out of room" >&2; exit 1'
    path.write_text(f'#!/bin/sh\necho call >> "{calls}"\n{run}\n')
    path.chmod(0o755)


def test_a_failed_compile_is_remembered_by_jit_auto_until_the_compiler_changes(tmp_path, monkeypatch, capsys):
    from casbvp import _jit

    calls, compiler, cache = tmp_path / "calls", tmp_path / "cc", tmp_path / "cache"
    _compiler(compiler, calls, works=False)
    monkeypatch.setenv("CC", str(compiler))
    monkeypatch.setenv("CASBVP_CACHE", str(cache))
    problem = tmp_path / "vdp.toml"
    problem.write_text(PROBLEM)

    def compiler_calls():
        return len(calls.read_text().splitlines()) if calls.exists() else 0

    # The command line's default is jit="auto": the failure costs this run one compile (the native
    # flags, then the portable ones), not one per flow map of the run.
    assert main(["solve", str(problem), "-v"]) == 0
    first = capsys.readouterr().err
    assert compiler_calls() == 2
    assert first.count("the assembler ran out of room") == 1, first
    assert len(list((cache / "jit").glob("*.failed"))) == 1
    # A later run of the same model does not compile, and says so once.
    assert main(["solve", str(problem), "-v"]) == 0
    second = capsys.readouterr().err
    assert compiler_calls() == 2
    assert second.count("not compiled") == 1 and second.count("the assembler ran out of room") == 1, second
    plain = casbvp.solve(casbvp.load(str(problem)), jit=False)
    remembered = casbvp.solve(casbvp.load(str(problem)), jit="auto")
    assert not remembered.stats["jit"] and compiler_calls() == 2
    np.testing.assert_array_equal(remembered.y_nodes, plain.y_nodes)
    # Asked for explicitly, it is tried again, and the error reported as before.
    explicit = casbvp.solve(casbvp.load(str(problem)), jit=True)
    assert compiler_calls() > 2 and "jit not used: C compilation failed: fatal error" in explicit.message
    tried = compiler_calls()
    # The memory expires ...
    day = _jit.REMEMBER_FAILURE_SECONDS
    monkeypatch.setattr(_jit, "REMEMBER_FAILURE_SECONDS", 0.0)
    casbvp.solve(casbvp.load(str(problem)), jit="auto")
    assert compiler_calls() > tried
    tried = compiler_calls()
    monkeypatch.setattr(_jit, "REMEMBER_FAILURE_SECONDS", day)
    # ... and ends when the compiler changes: the next build succeeds and the failure is forgotten.
    _compiler(compiler, calls, works=True)
    fixed = casbvp.solve(casbvp.load(str(problem)), jit="auto")
    assert fixed.stats["jit"] and compiler_calls() == tried + 1  # one build, loaded by every flow
    assert not list((cache / "jit").glob("*.failed"))
    np.testing.assert_allclose(fixed.y_nodes, plain.y_nodes, rtol=0, atol=1e-12)


# --- guess files --------------------------------------------------------------------------------

PROBLEM = ('[model]\nkind = "van_der_pol"\n[interval]\na = 0.0\nb = 1.0\n'
           '[bc.a]\nx = 1.0\n[bc.b]\nx = 0.5\n')
SECRET = "root:$6$Zq9x2SECRETHASHvalue0123:19000:0:99999:7:::\ndaemon:*:19000:0:99999:7:::\n"


def _refused(argv, tmp_path, capsys):
    """The single stderr line of a command that must exit 2 and write nothing."""
    out = tmp_path / "out"
    try:
        code = main(argv + ["--out", str(out)])
    except SystemExit as refused:  # argparse's own refusals end the same way
        code = refused.code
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


# --- killed comparisons ----------------------------------------------------------------------------

COMPARISON_FILES = ["comparison.csv", "comparison.md", "comparison.png"]


@pytest.fixture(scope="module")
def small_comparison(small_solution):
    path, _ = small_solution
    return casbvp.compare(casbvp.load(path), ["newton"], segments=4, step=0.01, accuracy=1e-4, isolate=False)


def test_a_comparison_removes_what_killed_runs_left(tmp_path, small_comparison):
    from casbvp.comparison import write_comparison

    stale = _hidden_folder(tmp_path / "out", ".casbvp-killed")
    recent = _hidden_folder(tmp_path / "out", ".casbvp-recent", locked_file=False, age=5.0)
    write_comparison(small_comparison, tmp_path / "out")
    assert not stale.exists() and recent.exists()  # as Solution.save: a folder without a lock only when old
    assert sorted(p.name for p in (tmp_path / "out").iterdir() if p != recent) == COMPARISON_FILES


KILLED_COMPARISON = """
import os, pickle, signal, sys
from casbvp.comparison import write_comparison
with open(sys.argv[1], "rb") as handle:
    frame = pickle.load(handle)
moves = []
real = os.replace
def replace(*args):  # killed between the renames: the first file is in place, the others not
    moves.append(args)
    if len(moves) == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return real(*args)
os.replace = replace
write_comparison(frame, sys.argv[2])
"""


def test_a_killed_comparison_leaves_no_mixture_and_is_cleaned_up(tmp_path, small_comparison, monkeypatch):
    import pickle

    from casbvp.comparison import write_comparison

    out = tmp_path / "out"
    out.mkdir()
    for name in COMPARISON_FILES:  # an earlier comparison's results
        (out / name).write_text("EARLIER")
    frame_path = tmp_path / "frame.pickle"
    frame_path.write_bytes(pickle.dumps(small_comparison))
    env = dict(os.environ, MPLBACKEND="Agg")
    result = subprocess.run([sys.executable, "-c", KILLED_COMPARISON, str(frame_path), str(out)], env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == -signal.SIGKILL, result.stderr
    # What is in place is this run's own (one file), nothing of the earlier comparison beside it.
    left = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert left == ["comparison.csv"]
    assert "EARLIER" not in (out / "comparison.csv").read_text()
    (hidden,) = out.glob(".casbvp-*")
    # The next run removes the killed run's folder (its lock died with it) and writes complete results.
    import casbvp.solution

    monkeypatch.setattr(casbvp.solution, "_RUN_STARTED", time.time() + 1.0)
    write_comparison(small_comparison, out)
    assert not hidden.exists() and sorted(p.name for p in out.iterdir()) == COMPARISON_FILES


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


# --- wall-time limits ---------------------------------------------------------------------------------
# A deadline passes when the test says so, not when a machine happens to be slow: the clock jumps a
# million seconds ahead at a chosen point of the work (or the limit is far shorter than any build).

class _Clock:
    """time.perf_counter and time.time, moved a million seconds ahead by `jump`."""

    def __init__(self, monkeypatch):
        self.offset = 0.0
        perf, wall = time.perf_counter, time.time
        monkeypatch.setattr(time, "perf_counter", lambda: perf() + self.offset)
        monkeypatch.setattr(time, "time", lambda: wall() + self.offset)
        self._monkeypatch = monkeypatch

    def jump(self):
        self.offset += 1e6

    def jump_after(self, owner, name, calls=1):
        """Jump once `owner.name` has returned `calls` times."""
        original, count = getattr(owner, name), [0]

        def wrapped(*args, **kwargs):
            result = original(*args, **kwargs)
            count[0] += 1
            if count[0] == calls:
                self.jump()
            return result
        self._monkeypatch.setattr(owner, name, wrapped)


@pytest.fixture
def clock(monkeypatch):
    return _Clock(monkeypatch)


AT_ONCE = 1e-6  # shorter than building any transcription: the first safe point finds it passed
TIME_LIMIT_COMMANDS = [
    ["solve", "table4-set1-fdv"], ["simulate", "table4-set1-fdv"], ["periodic", "van-der-pol"],
    ["continue", "hopf-2dof", "--param", "beta[1]", "--to", "0.3"], ["compare", "table4-set1-fdv"],
    ["sweep", "van-der-pol", "--param", "mu=0:1:3"], ["control", "van-der-pol-actuated"], ["reproduce", "thesis"],
]


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "abc"])
@pytest.mark.parametrize("command", TIME_LIMIT_COMMANDS, ids=lambda c: c[0])
def test_every_command_refuses_a_bad_time_limit(tmp_path, capsys, command, value):
    line = _refused([*command, f"--time-limit={value}"], tmp_path, capsys)
    assert f"argument --time-limit: must be a positive number of seconds, got '{value}'" in line


@pytest.mark.parametrize("value", [0, -1.0, math.nan, math.inf, "5", True])
def test_the_api_refuses_a_bad_time_limit(value):
    bvp = casbvp.load("table4-set1-fdv")
    for call in (lambda: casbvp.solve(bvp, time_limit=value),
                 lambda: casbvp.periodic(casbvp.van_der_pol(), time_limit=value),
                 lambda: casbvp.compare(bvp, ["newton"], time_limit=value)):
        with pytest.raises(ValueError, match="`time_limit` must be a positive number of seconds"):
            call()


def test_newton_stops_at_the_time_limit_and_keeps_its_last_iterate(clock):
    newton_module = importlib.import_module("casbvp.solvers.newton")

    bvp = casbvp.load("divergence-2dof")  # four Newton iterations from zeros when not stopped
    clock.jump_after(newton_module, "_record")  # the time runs out during the first iteration
    sol = casbvp.solve(bvp, throw=False, time_limit=30)
    assert sol.status is casbvp.Status.TIME_LIMIT and not sol.success
    assert sol.stats["iterations"] == 1 and sol.stats["time_limit_reached"] and "fallback" not in sol.stats
    assert "stopped by the time limit of 30 s" in sol.message
    # The iterate kept is the first Newton step's, as a solve limited to one iteration leaves it.
    clock.offset = 0.0
    once = casbvp.solve(bvp, throw=False, max_iter=1, fallback=None)
    assert once.status is casbvp.Status.MAX_ITERATIONS
    assert np.allclose(sol.y_nodes, once.y_nodes, rtol=1e-12, atol=1e-300)
    with pytest.raises(casbvp.SolveError) as raised:  # throw=True raises with the iterate, as any failure
        casbvp.solve(bvp, time_limit=AT_ONCE)
    assert raised.value.solution.status is casbvp.Status.TIME_LIMIT


@pytest.mark.parametrize("method", ["newton", "ipopt", "kalnins-lestingi", "scipy"])
def test_every_method_stops_at_the_time_limit(method):
    bvp = casbvp.load("table4-set1-fdv")
    sol = casbvp.solve(bvp, method, segments=20, throw=False, time_limit=AT_ONCE)
    assert sol.status is casbvp.Status.TIME_LIMIT and not sol.success and sol.stats["time_limit_reached"]
    assert sol.message.startswith("time_limit:") and "stopped by the time limit of 1e-06 s" in sol.message
    assert np.all(sol.y_nodes == 0.0)  # nothing was iterated: the guess (zeros) is what is kept


def test_a_time_limit_stops_the_fallback(clock, monkeypatch):
    fallback = importlib.import_module("casbvp.fallback")

    original = fallback.run_fallback

    def late(*args, **kwargs):  # the direct solve has failed on its own; the time runs out now
        clock.jump()
        return original(*args, **kwargs)
    monkeypatch.setattr(fallback, "run_fallback", late)
    sol = casbvp.solve(casbvp.load("divergence-2dof"), segments=1, throw=False, time_limit=60)
    monkeypatch.setattr(fallback, "run_fallback", original)
    assert sol.status is casbvp.Status.TIME_LIMIT and sol.stats["fallback_limit"] == "time_limit"
    assert all(step["status"] == "skipped" for step in sol.stats["fallback"][1:])
    # The direct solve's own failure: non_finite or not_converged, decided at rounding level
    # (tests/test_failures.py, ONE_SEGMENT_FAILURES).
    assert re.search(r"The direct solve: (non_finite|not_converged)", sol.message)
    assert "time limit of 60 s" in sol.message
    # Without the limit the fallback solves it (more segments).
    assert casbvp.solve(casbvp.load("divergence-2dof"), segments=1, throw=False).success


def test_a_time_limit_stops_the_error_control_and_keeps_the_discrete_solution(clock, small_solution):
    solvers = importlib.import_module("casbvp.solvers")

    path, _ = small_solution
    free = casbvp.solve(casbvp.load(path), throw=False)  # the first solve is refined to reach 1e-8
    assert free.success and len(free.stats["refinements"]) >= 2
    clock.jump_after(solvers, "_solve_once")  # the first solve is done when the time runs out
    sol = casbvp.solve(casbvp.load(path), throw=False, time_limit=60)
    assert sol.status is casbvp.Status.ACCURACY_NOT_REACHED and sol.discretely_solved and not sol.success
    assert sol.stats["accuracy_limit"] == "the time limit" and sol.stats["time_limit_reached"]
    assert sol.message.endswith("limited by the time limit of 60 s")
    assert len(sol.stats["refinements"]) == 1 and sol.max_residual <= sol.tol


def test_simulate_stops_between_segments(clock, monkeypatch):
    shooting = importlib.import_module("casbvp.solvers.shooting")

    bvp = casbvp.load("table4-set1-fdv")
    y0 = [0.01, 0.7, 0.02, 0.8]
    whole = casbvp.simulate(bvp.model, y0, bvp.interval, params=bvp.params, segments=10)
    calls = []
    original = shooting.expired

    def after_three(deadline):
        calls.append(deadline)
        if len(calls) == 4:  # three segments done when the time runs out
            clock.jump()
        return original(deadline)
    monkeypatch.setattr(shooting, "expired", after_three)
    part = casbvp.simulate(bvp.model, y0, bvp.interval, params=bvp.params, segments=10, time_limit=60)
    assert part.status is casbvp.Status.TIME_LIMIT and not part.success
    assert np.allclose(part.y_nodes[:, :4], whole.y_nodes[:, :4], rtol=1e-13, atol=0.0)
    assert np.all(np.isnan(part.y_nodes[:, 4:]))
    assert f"integrated up to t = {whole.t_nodes[3]:g}" in part.message and "time limit of 60 s" in part.message


def test_periodic_stops_at_the_time_limit(clock, monkeypatch):
    periodic_module = importlib.import_module("casbvp.periodic")

    orbit = casbvp.periodic(casbvp.van_der_pol(), throw=False, time_limit=AT_ONCE)
    assert orbit.status is casbvp.Status.TIME_LIMIT and orbit.stability == "inconclusive"
    assert "time limit of 1e-06 s" in orbit.message and orbit.stats["time_limit"] == AT_ONCE
    # A guess still being simulated: no orbit to keep, said as such.
    monkeypatch.setattr(periodic_module, "_crossings", lambda *args: clock.jump())  # never settles
    with pytest.raises(casbvp.NotFoundError, match="the time limit was reached before the motion"):
        casbvp.periodic(casbvp.van_der_pol(), time_limit=60)


def test_continuation_stops_at_the_time_limit_and_resumes(clock, tmp_path, capsys):
    continuation_module = importlib.import_module("casbvp.continuation")

    out = tmp_path / "branch"
    argv = ["continue", "hopf-2dof", "--of", "equilibrium", "--param", "beta[1]", "--from", "0", "--to", "0.3",
            "--out", str(out), "-q"]
    clock.jump_after(continuation_module, "_save_state", calls=3)  # three points, then the time is up
    assert main([*argv, "--time-limit", "60"]) == 1
    printed = capsys.readouterr().out
    assert "3 points: time limit reached at beta[1] =" in printed
    assert len(pd_read(out / "branch.csv")) == 3
    assert main([*argv, "--resume"]) == 0  # no limit now: the branch goes on from its third point
    branch = pd_read(out / "branch.csv")
    assert branch["point"].tolist() == list(range(len(branch))) and branch["beta[1]"].iloc[-1] == pytest.approx(0.3)
    api = casbvp.continuation(casbvp.load_system("hopf-2dof").model, "beta[1]", to=0.3, time_limit=AT_ONCE)
    assert len(api) == 1 and api.attrs["limit"] == "time"


def test_a_hopf_branch_the_time_limit_stopped_fails_the_command(clock, tmp_path, capsys):
    # The equilibrium branch arrives; the time is up once the orbit at its Hopf point is found.
    clock.jump_after(importlib.import_module("casbvp.periodic"), "hopf_orbit")
    argv = ["continue", "hopf-2dof", "--of", "equilibrium", "--param", "beta[1]", "--from", "0", "--to", "0.3",
            "--follow-hopf", "--time-limit", "60", "--json", "-q"]
    assert main(argv) == 1
    summary = json.loads(capsys.readouterr().out)
    assert summary["stop"][0] == "target reached" and summary["stop"][1].startswith("time limit reached at")
    assert not summary["success"] and summary["time_limit_reached"]


def pd_read(path):
    import pandas as pd

    return pd.read_csv(path)


def test_compare_stops_at_the_time_limit(clock, tmp_path, capsys, small_solution):
    comparison = importlib.import_module("casbvp.comparison")

    path, _ = small_solution
    clock.jump_after(comparison, "run_solve")  # the first method's run is done, then the time is up
    frame = casbvp.compare(casbvp.load(path), ["newton", "scipy"], segments=4, step=0.01, accuracy=1e-4,
                           isolate=False, time_limit=60)
    rows = frame.set_index("method")
    assert rows.loc["newton", "status"] == "solved"
    assert rows.loc["scipy", "status"] == "time_limit" and "time limit of 60 s" in rows.loc["scipy", "message"]
    assert frame.attrs["reference"]["status"] == "time_limit" and frame.attrs["time_limit_reached"]
    assert not comparison.all_meet_accuracy(frame)
    clock.offset = 0.0
    out = tmp_path / "out"
    assert main(["compare", str(path), "--methods", "newton", "--time-limit", "1e-6", "--out", str(out)]) == 1
    assert "not computed: the time limit of 1e-06 s was reached first" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == COMPARISON_FILES


def test_a_comparison_run_whose_time_ran_out_while_its_process_started_builds_nothing(small_solution):
    from casbvp.comparison import _values, run_request

    path, _ = small_solution
    bvp = casbvp.load(path)
    request = {"source": str(path), "values": _values(bvp), "method": "newton", "options": {"time_limit": 5.0},
               "times": np.linspace(bvp.a, bvp.b, 11), "task": "solve", "deadline": time.time() - 1.0}
    result = run_request(request)
    assert result["status"] == "time_limit" and result["segments"] is None  # no transcription was made
    assert result["message"] == "not run: the time limit of 5 s was reached before it started"


def test_a_comparison_figure_names_why_a_stopped_run_is_not_drawn(clock, small_solution):
    from casbvp.plotting import plot_comparison

    path, _ = small_solution
    clock.jump_after(importlib.import_module("casbvp.solvers.newton"), "_record")  # after one iteration
    frame = casbvp.compare(casbvp.load(path), ["newton"], segments=4, step=0.01, accuracy=1e-4, isolate=False,
                           time_limit=60)
    assert frame["status"].tolist() == ["time_limit"]
    assert np.all(np.isfinite(frame.attrs["trajectories"].samples["newton"]))
    figure = plot_comparison(frame)
    title = figure._suptitle.get_text().replace("\n", " ")
    # Its last iterate is finite; what is missing is a reference to measure it against.
    assert "newton (time_limit: not solved, error not measured)" in title and "no finite trajectory" not in title
    import matplotlib.pyplot as plt

    plt.close(figure)


def test_control_stops_at_the_time_limit(clock, tmp_path, capsys):
    control = importlib.import_module("casbvp.control")

    system = casbvp.load_system("van-der-pol-actuated")
    problem = system.control["problem"]
    cut = casbvp.optimal_control(problem, time_limit=AT_ONCE)
    assert cut.status is casbvp.Status.TIME_LIMIT and not cut.success and "time limit of 1e-06 s" in cut.message
    # A bisection stopped after two finished probes reports its bracket, never a bound.
    clock.jump_after(control, "_solve_nlp", calls=2)
    search = casbvp.smallest_bound(problem, time_limit=60)
    assert search["time_limit_reached"] and "bound" not in search and "doubled" not in search
    assert "stopped by the time limit of 60 s after 2 finished probe(s)" in search["message"]
    assert search["probes"]["feasible"].tolist() == [True, False]  # umax itself, then the lower end 0
    clock.offset = 0.0
    assert main(["control", "van-der-pol-actuated", "--time-limit", "1e-6", "--bisect", "--out", str(tmp_path / "o"),
                 "-q"]) == 1
    printed = capsys.readouterr().out
    assert "--bisect: not run: the time limit of 1e-06 s was reached first" in printed
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["status"] == "time_limit"


def test_passive_design_stops_at_the_time_limit(clock):
    control = importlib.import_module("casbvp.control")

    system = casbvp.load_system("table16-set3-2dof")
    clock.jump_after(control, "smoothed_abscissa")  # during the first start's first stage
    result = casbvp.passive_design(system.model, time_limit=60, **system.design)
    assert not result.success and result.time_limit_reached and result.verification is None
    assert result.message.startswith("stopped by the time limit of 60 s before the search ended")
    assert result.summary()["time_limit_reached"] is True
    from casbvp.plotting import plot_design  # the figure's star is no optimum either

    figure = plot_design(result, points=5)
    assert "the best point when the time limit stopped the search (not verified)" in \
        figure._suptitle.get_text().replace("\n", " ")
    import matplotlib.pyplot as plt

    plt.close(figure)


def test_a_sweep_stops_between_chunks_and_resumes(clock, tmp_path, capsys):
    sweep_module = importlib.import_module("casbvp.sweep")

    out = tmp_path / "s.parquet"
    argv = ["sweep", "van-der-pol", "--param", "mu=0:1:6", "--chunk-size", "2", "--workers", "1", "--out", str(out),
            "-q"]
    clock.jump_after(sweep_module, "_write_part")  # one chunk of three done, then the time is up
    assert main([*argv, "--time-limit", "60"]) == 1
    assert "stopped by the time limit of 60 s: 2 points evaluated, 4 not; `--resume`" in capsys.readouterr().err
    assert sorted(p.name for p in out.glob("part-*")) == ["part-000000.parquet"]
    assert main([*argv, "--resume"]) == 0
    assert len(list(out.glob("part-*"))) == 3


@pytest.mark.parametrize("until, before", [("solve", "its files"), ("save", "its long-time behaviour")])
def test_a_reproduced_case_the_time_limit_cut_is_not_kept_as_done(clock, tmp_path, until, before):
    from casbvp.thesis import reproduce

    # Solved and verified; the time is up before its files are written, or before the IVP over ten horizons.
    owner = importlib.import_module("casbvp.solvers") if until == "solve" else casbvp.Solution
    clock.jump_after(owner, until)
    frame = reproduce(tmp_path / "thesis", only="table4-set1-fd", workers=1, progress=False, time_limit=60)
    (row,) = frame.to_dict("records")
    assert not row["solved"] and row["status"] == "time_limit" and row["time_limit_reached"]
    assert row["message"].startswith(f"solved and verified (solved), but the time limit of 60 s was reached before "
                                     f"{before}")
    assert (tmp_path / "thesis" / "table4-set1-fd").exists() == (until == "save")
    assert not (tmp_path / "thesis" / ".rows").exists()  # --resume solves it again


def test_reproduce_keeps_no_case_the_time_limit_stopped(tmp_path, capsys):
    out = tmp_path / "thesis"
    assert main(["reproduce", "thesis", "--only", "table4-set1-fd,table4-set1-fv", "--time-limit", "1e-6",
                 "--out", str(out), "--workers", "1", "-q"]) == 1
    printed = capsys.readouterr().out
    assert "0 of 2 cases solved" in printed and "stopped by the time limit of 1e-06 s: 2 case(s)" in printed
    assert not (out / ".rows").exists()  # nothing for --resume to skip
    assert "not started: the time limit of 1e-06 s was reached first" in (out / "summary.md").read_text()
    from casbvp.thesis import _store_row

    _store_row(out, {"case": "table4-set1-fd", "time_limit_reached": True}, False)
    assert not (out / ".rows").exists()


# --- the control command's iterations --------------------------------------------------------------

def test_control_iterations_are_bounded(tmp_path, capsys):
    from casbvp.io import problems_dir
    from casbvp.solvers import MAX_ITER

    line = _refused(["control", "van-der-pol-actuated", "--max-iter", "1000000000"], tmp_path, capsys)
    assert f"`max_iter` must be at most {MAX_ITER}, got 1000000000" in line
    problem = casbvp.load_system("van-der-pol-actuated").control["problem"]
    for call in (casbvp.optimal_control, casbvp.smallest_bound):
        with pytest.raises(ValueError, match=f"`max_iter` must be at most {MAX_ITER}, got {10**9}"):
            call(problem, max_iter=10**9)
    # The design's evaluations (orbit solves, for the amplitude objective) likewise.
    text = (problems_dir() / "control" / "hopf-2dof-quench.toml").read_text()
    path = tmp_path / "quench.toml"
    path.write_text(text.replace('objective = "amplitude"', 'objective = "amplitude"\nmax_evaluations = 1000000000'))
    line = _refused(["control", str(path)], tmp_path, capsys)
    assert f"[design] `max_evaluations` must be at most {MAX_ITER}, got 1000000000" in line


def test_control_max_iter_reaches_ipopt(tmp_path, capsys):
    import inspect

    from casbvp.solvers import MAX_ITER

    assert main(["control", "van-der-pol-actuated", "--max-iter", "3", "--json"]) == 1
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "max_iterations" and summary["stats"]["iterations"] == 3
    assert summary["stats"]["ipopt_options"]["max_iter"] == 3
    # The default (which solves this problem in tens of iterations) is within the cap.
    default = inspect.signature(casbvp.optimal_control).parameters["max_iter"].default
    assert default == inspect.signature(casbvp.smallest_bound).parameters["max_iter"].default <= MAX_ITER


# --- fuzzing problem files and expressions ------------------------------------------------------------
# Every generated file or expression below is wrong by construction (a broken line, a wrong type, a
# missing or unknown key, an impossible value, a name or construct the expression language does not
# have), so each must be refused: exit 2, one line on stderr, no traceback, nothing in --out, and no
# payload run.  derandomize makes the examples the same on every machine; the default run tries
# 200 in all, `-m slow` ten times as many.


CHAIN_PROBLEM = {
    "model": {"kind": "chain", "m": [1.0, 2.0], "k": [1.0, 1.0], "c": [0.1, 0.1]},
    "interval": {"a": 0.0, "b": 1.0},
    "bc": {"a": {"x1": 0.01, "x2": 0.02}, "b": {"v1": 0.0, "v2": 0.0}},
}
ODE_PROBLEM = ('[model]\nkind = "ode"\nstates = ["x", "v"]\n[model.rhs]\nx = "v"\nv = {rhs}\n[params]\nmu = 1.0\n'
               '[interval]\na = 0.0\nb = 1.0\n[bc.a]\nx = 1.0\n[bc.b]\nx = 0.5\n')


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(value), repr(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(value, list):
        return "[" + ", ".join(map(_toml_value, value)) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    return str(value)  # a date or time, written bare


def _toml(tables: dict) -> str:
    lines = []

    def table(prefix, content):
        scalars = {k: v for k, v in content.items() if not isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        lines.extend(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in scalars.items())
        for key, sub in content.items():
            if key not in scalars:
                table(f"{prefix}.{json.dumps(key)}" if prefix else json.dumps(key), sub)

    table("", tables)
    return "\n".join(lines) + "\n"


def _copy(tables):
    return json.loads(json.dumps(tables))


def _get(tables, path):
    for key in path:
        tables = tables[key]
    return tables


_NUMBER_LEAVES = [("interval", "a"), ("interval", "b"), ("bc", "a", "x1"), ("bc", "b", "v2")]
_NOT_A_NUMBER = st.one_of(st.text(max_size=8), st.booleans(), st.lists(st.integers(), max_size=3),
                          st.dictionaries(st.sampled_from(["a", "x"]), st.integers(), min_size=1, max_size=2),
                          st.just(datetime.date(1979, 5, 27)))
_NAME = st.from_regex(r"zz_[a-z0-9_]{0,6}", fullmatch=True)  # no key, state or parameter is called zz_*


@st.composite
def broken_problems(draw) -> bytes:
    """A chain problem made wrong in one way, as the bytes of a file."""
    tables = _copy(CHAIN_PROBLEM)
    how = draw(st.sampled_from(["type", "missing", "unknown", "value", "syntax", "bytes", "mass", "length"]))
    if how == "type":
        path = draw(st.sampled_from(_NUMBER_LEAVES + [("model", "kind"), ("model", "m")]))
        if path[-1] == "kind":
            value = draw(st.one_of(st.integers(), st.text(max_size=8).filter(
                lambda s: s not in ("chain", "ode", "van_der_pol", "rayleigh", "duffing"))))
        elif path[-1] == "m":  # a list of numbers would be masses: anything but
            value = draw(st.one_of(st.text(max_size=8), st.booleans(), st.lists(st.text(max_size=3), min_size=1,
                                                                                 max_size=2)))
        else:
            value = draw(_NOT_A_NUMBER)
        _get(tables, path[:-1])[path[-1]] = value
    elif how == "missing":
        path = draw(st.sampled_from([("model",), ("interval",), ("bc",), ("model", "kind"), ("model", "m"),
                                     ("interval", "a"), ("interval", "b"), ("bc", "a", "x1"), ("bc", "b", "v2")]))
        del _get(tables, path[:-1])[path[-1]]
    elif how == "unknown":
        where = draw(st.sampled_from([(), ("model",), ("interval",), ("bc",), ("bc", "a"), ("bc", "b")]))
        _get(tables, where)[draw(_NAME)] = draw(st.one_of(st.floats(allow_nan=False, width=32), st.text(max_size=5)))
    elif how == "value":
        path = draw(st.sampled_from(_NUMBER_LEAVES))
        value = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        if path[0] == "interval":
            value = draw(st.sampled_from([value, -1.0 if path[1] == "b" else 2.0, 1.0 if path[1] == "a" else 0.0]))
        _get(tables, path[:-1])[path[-1]] = value
    elif how == "mass":
        tables["model"]["m"][draw(st.integers(0, 1))] = draw(st.sampled_from([0.0, -1.0, -1e-300, math.nan]))
    elif how == "length":
        key = draw(st.sampled_from(["m", "k", "c"]))
        tables["model"][key] = draw(st.lists(st.floats(0.5, 2.0), min_size=3, max_size=5))
        if key == "m":  # more masses than conditions: the count of named values is wrong
            tables["model"]["k"] = tables["model"]["c"] = tables["model"]["m"]
    text = _toml(tables)
    if how == "syntax":
        lines = text.splitlines()
        broken = draw(st.sampled_from(["= 1", "[model", "x = ", "a = 1 2", "[[", "key = [1, 2", '"open = 1',
                                       "[interval]", "kind = \"chain\"", "a.b = 1\na = 2", "x = 1\nx = 2"]))
        at = draw(st.integers(0, len(lines)))
        # Each of them breaks TOML wherever it goes (a second [interval] or kind redefines one).
        if broken in ("[interval]", 'kind = "chain"'):
            at = len(lines) if broken == "[interval]" else 1
        text = "\n".join(lines[:at] + [broken] + lines[at:]) + "\n"
    data = text.encode()
    if how == "bytes":
        data = draw(st.sampled_from([b"\xff\xfe", b"\x80", b"\xc3(", b"\x00"])) + data[draw(st.integers(0, 40)):]
    return data


_EXPRESSION_PARTS = st.sampled_from(["x", "v", "mu", "t", "1", "2.5", "1e-3", "sin(x)", "x^2", "(1 - x^2)*v",
                                     "max(x, v)", "-x"])
# Wrong wherever they stand in an expression: names and functions it does not have, Python it
# does not speak, payloads that would leave a marker file if anything ran them.
_CONSTRUCTS = st.one_of(
    _NAME,
    _NAME.map(lambda name: f"{name}(x)"),
    st.sampled_from([
        "__import__('os').system('touch {marker}')", "open('{marker}', 'w')", "exec(\"open('{marker}','w')\")",
        "eval('1')", "(lambda: open('{marker}', 'w'))()", "x.__class__", "[x for x in (1,)]", "'text'", "x[0]",
        "sin(x)(1)", "sin()", "max(x)", "sin(x, v)", "x\u00b2", "\u00b5*x", "{x}", "x if v else 1", "not x",
        "x < v", "x and v", "sin", "x" + " + x" * 3500,
    ]),
)
# Wrong as they stand, but a neighbour could complete them (`x*` + `* x` is `x** x`): alone or in
# parentheses only.
_FRAGMENTS = st.sampled_from(["x +", "* x", "(x", "x)", "x ** ** v", "1 +* 2", "x = 1", "x; v", "@x", "$x", "",
                              "   "])


@st.composite
def broken_expressions(draw) -> str:
    """An expression with one thing in it the expression language refuses, inside valid parts."""
    left, right = draw(_EXPRESSION_PARTS), draw(_EXPRESSION_PARTS)
    if draw(st.booleans()):
        poison = draw(_CONSTRUCTS)
        form = draw(st.sampled_from(["{p}", "{l} + ({p})", "{l}*{p}", "{p} - {r}", "sin({p})", "{l} + {p}*{r}"]))
    else:
        poison = draw(_FRAGMENTS)
        form = draw(st.sampled_from(["{p}", "{l} + ({p})"])) if poison.strip() else "{p}"
    return form.format(l=left, r=right, p=poison)


def _refused_in_process(data: bytes, tmp: Path, marker: Path) -> None:
    import io

    path, out = tmp / "problem.toml", tmp / "out"
    path.write_bytes(data)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["solve", str(path), "--no-fallback", "--out", str(out)])
    lines = err.getvalue().strip().splitlines()
    assert code == 2 and len(lines) == 1, (data[:300], code, lines[:5])
    assert "Traceback" not in lines[0] and lines[0].startswith("casbvp: error: ")
    assert not out.exists() and not marker.exists()


_SETTINGS = dict(deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow])


def _fuzz_problem_files(data):
    with tempfile.TemporaryDirectory() as tmp:
        _refused_in_process(data, Path(tmp), Path(tmp) / "marker")


def _fuzz_expressions(expression):
    with tempfile.TemporaryDirectory() as tmp:
        marker = Path(tmp) / "marker"
        text = expression.replace("{marker}", str(marker))
        _refused_in_process(ODE_PROBLEM.format(rhs=json.dumps(text)).encode(), Path(tmp), marker)


@pytest.fixture
def long_fuzz(request):
    """Skips the long fuzz runs unless they are selected (`-m slow`)."""
    expression = request.config.getoption("markexpr") or ""
    if "slow" not in expression or "not slow" in expression:
        pytest.skip("the long fuzz run: select it with -m slow")


@settings(max_examples=100, **_SETTINGS)
@given(broken_problems())
def test_fuzzed_problem_files_are_refused_in_one_line(data):
    _fuzz_problem_files(data)


@settings(max_examples=100, **_SETTINGS)
@given(broken_expressions())
def test_fuzzed_expressions_are_refused_in_one_line(expression):
    _fuzz_expressions(expression)


_LONG = dict(_SETTINGS, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.mark.slow
@settings(max_examples=1000, **_LONG)
@given(data=broken_problems())
def test_fuzzed_problem_files_long(long_fuzz, data):
    _fuzz_problem_files(data)


@pytest.mark.slow
@settings(max_examples=1000, **_LONG)
@given(expression=broken_expressions())
def test_fuzzed_expressions_long(long_fuzz, expression):
    _fuzz_expressions(expression)


def test_a_continuation_killed_between_its_two_saves_resumes_without_a_duplicate(tmp_path, monkeypatch):
    # branch.csv is replaced first, branch-state.npz second: a kill between them leaves the table
    # one point ahead of the state.  Resuming must not repeat that point.
    import importlib

    continuation_module = importlib.import_module("casbvp.continuation")
    model = casbvp.load_system("hopf-2dof").model
    out = tmp_path / "branch"
    real_save = continuation_module._save_state
    saves = {"count": 0}

    def save_then_die(directory, rows, point, index, start_value):
        saves["count"] += 1
        if saves["count"] == 4:  # the table of point 3 written, its state not
            import pandas as pd

            pd.DataFrame(rows).to_csv(directory / "branch.csv", index=False, float_format="%.17g")
            raise KeyboardInterrupt
        real_save(directory, rows, point, index, start_value)

    monkeypatch.setattr(continuation_module, "_save_state", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        casbvp.continuation(model, "beta[1]", to=0.3, params={"beta[1]": 0.0}, out=out)
    monkeypatch.setattr(continuation_module, "_save_state", real_save)
    assert list(pd_read(out / "branch.csv")["point"]) == [0, 1, 2, 3]
    whole = casbvp.continuation(model, "beta[1]", to=0.3, params={"beta[1]": 0.0}, out=out, resume=True)
    assert whole.attrs["stop"] == "target reached"
    assert list(whole["point"]) == list(range(len(whole)))  # point 3 once, not twice


def test_a_chain_beyond_the_size_cap_is_refused_with_what_limits_n():
    from casbvp.models.chain import MAX_MASSES

    with pytest.raises(casbvp.InputError, match=r"at most 10000 masses .* the solve, measured .* N = 200"):
        casbvp.chain([1.0] * (MAX_MASSES + 1), 1.0)
