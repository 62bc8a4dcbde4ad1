"""C code generation and compilation of CasADi functions, cached on disk by a hash of the code.

The generated source depends only on the problem's structure (model expressions, step, number of
steps and segments); parameter values and node times are inputs.  So a second run of the same
problem, or of the same model with other parameter values, loads the shared object without
compiling again -- and without generating the code, since the key is a hash of a description
of that structure rather than of the code itself.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca

from ._atomic import put_in_place, write_text_atomically

# The generated maps are loops that gcc vectorizes for the machine it runs on: -O3 -march=native
# runs the sensitivity sweeps of a 2-DOF problem 12 % (rk8) to 24 % (RK4) faster than -O2
# (interleaved repeats on one machine); on the N = 50 chain the flags make no measurable
# difference (benchmarks/bench_compile.py).  Code for this CPU only, so the CPU is part of the
# cache key; a compiler that refuses -march=native gets the portable flags.
# -ffp-contract=off: on CPUs with FMA gcc fuses a*b + c into one rounding, so the compiled map's
# results differed from CasADi's virtual machine (and from the same code on a CPU without FMA) at
# rounding level: 1e-14 in the nodes of a 2-DOF solve on an AMD EPYC, more where the conditioning
# amplifies it, so --jit could change a verdict near a threshold.  Without the fusion the compiled
# code gives the VM's numbers bit for bit (vectorization keeps the order of the operations without
# -ffast-math).  It costs 5-7 % of a 2-DOF RK4 sweep and 13-15 % of an rk8 one (about 0.1 ms of
# 1.4 ms, interleaved CPU-time repeats) and nothing measurable on a 20-DOF chain.
CFLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fPIC", "-shared")
# gcc's optimization time grows steeply with the size of one generated function: the N = 50
# chain's 1.5 MB RK4 source takes 56 s at -O2 and 5 s at -O1, whose code is 6 % slower there.
# Large sources are compiled at -O1 (with vectorization, which costs little compile time).
LARGE_SOURCE_BYTES = 500_000
LARGE_SOURCE_CFLAGS = ("-O1", "-ftree-vectorize", "-march=native", "-ffp-contract=off", "-fPIC", "-shared")
PORTABLE = {"-march=native": None, "-O3": "-O2"}  # the fallback for compilers without -march=native
# Part of the cache key: the flags follow from the source, and the source from the identity.
FLAGS_POLICY = f"{' '.join(CFLAGS)}; above {LARGE_SOURCE_BYTES} bytes {' '.join(LARGE_SOURCE_CFLAGS)}"


def flags_for(source: str) -> tuple[str, ...]:
    return LARGE_SOURCE_CFLAGS if len(source.encode()) > LARGE_SOURCE_BYTES else CFLAGS


def portable(flags: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(PORTABLE.get(flag, flag) for flag in flags if PORTABLE.get(flag, flag) is not None)


@functools.lru_cache(maxsize=1)
def cpu_identity() -> str:
    """What code compiled with -march=native depends on: the architecture and the CPU's model and
    instruction-set flags (from /proc/cpuinfo where there is one)."""
    import platform

    parts = [platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as info:
            for line in info:
                key = line.split(":", 1)[0].strip().lower()
                if key in ("model name", "flags", "features", "cpu part", "cpu implementer"):
                    parts.append(line.strip())
                elif not line.strip() and len(parts) > 2:
                    break  # the first processor describes them all
    except OSError:
        pass
    return "\n".join(parts)


def cache_dir() -> Path:
    return _cache_root() / "jit"


def _cache_root() -> Path:
    root = os.environ.get("CASBVP_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "casbvp")
    return Path(root)


def private_cache_dir() -> Path:
    """The cache folder, created 0700 where it is missing, after checking that nobody else can
    write into it: a library placed there runs with the rights of whoever loads it.

    Checked are the folders that are casbvp's own (``$CASBVP_CACHE`` or ``~/.cache/casbvp``, and
    its ``jit``): each must be a folder owned by this user and not writable by group or others.
    Raises ``RuntimeError`` (one line) when they are not; jit is then off for that solve.
    """
    directory = cache_dir()
    missing = [folder for folder in (directory, *directory.parents) if not folder.exists()]
    for folder in reversed(missing):
        try:
            folder.mkdir(mode=0o700)
        except FileExistsError:  # a concurrent run made it: it is checked below like any other
            pass
    for folder in (_cache_root(), directory):
        _check_private(folder, "jit cache folder")
    return directory


def _check_private(path: Path, what: str) -> None:
    info = os.stat(path)
    if info.st_uid != os.geteuid():
        raise RuntimeError(f"{what} {path} is owned by user id {info.st_uid}, not by this user "
                           f"({os.geteuid()}); set CASBVP_CACHE to a private folder")
    if info.st_mode & 0o022:
        raise RuntimeError(f"{what} {path} is writable by group or others (mode {info.st_mode & 0o777:04o}); "
                           f"make it private (chmod 700) or set CASBVP_CACHE to a private folder")


def _digest(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _digest_file(library: Path) -> Path:
    return library.with_name(library.name + ".sha256")


class _Untrusted(Exception):
    """A cached library that is not loaded: no recorded hash, another hash, or a failed load."""


class NotCached(RuntimeError):
    """No usable library in the cache, where the caller asked not to compile one."""


class FailedBefore(NotCached):
    """Not compiled: the same build failed recently with the same compiler (see ``_compile``)."""


# How long a failed build is remembered (when the compiler itself does not change).  A failure
# may come from outside the compiler -- missing headers, a full disk, a broken linker -- that is
# mended without the compiler changing: a day bounds what a mended machine goes on missing, and
# a machine that stays broken pays one failed compile per model a day instead of one per run.
REMEMBER_FAILURE_SECONDS = 86400.0


def _failure_file(library: Path) -> Path:
    return library.with_suffix(".failed")


def _compiler_identity(compiler: list[str]) -> str:
    """The compiler binary as it is now (its path, size and modification time): an upgraded or
    replaced compiler is another one, whose builds have not failed yet."""
    found = shutil.which(compiler[0])
    if found is None:
        return "missing"
    found = os.path.realpath(found)
    info = os.stat(found)
    return f"{found} {info.st_size} {info.st_mtime_ns}"


def _remembered_failure(library: Path, compiler: list[str]) -> str | None:
    """The message of the last failed build of ``library``, while it still counts."""
    import json

    try:
        failure = json.loads(_failure_file(library).read_text())
        age = time.time() - float(failure["time"])
        if failure["compiler"] != _compiler_identity(compiler) or not 0 <= age < REMEMBER_FAILURE_SECONDS:
            return None
        return str(failure["message"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _remember_failure(library: Path, compiler: list[str], message: str) -> None:
    import json

    # Best effort: a failure that cannot be remembered (a full disk) is paid again next time.
    with contextlib.suppress(OSError):
        write_text_atomically(_failure_file(library), json.dumps(
            {"compiler": _compiler_identity(compiler), "time": time.time(), "message": message}) + "\n")


def _check_trusted(library: Path) -> None:
    """Raises _Untrusted unless ``library`` has the sha256 that casbvp recorded when it built it
    (nothing else is ever loaded: loading runs the library's code)."""
    recorded = _digest_file(library)
    try:
        _check_private(library, "library")
        expected = recorded.read_text().strip()
    except FileNotFoundError:
        raise _Untrusted("no recorded content hash") from None
    except RuntimeError as err:
        raise _Untrusted(str(err)) from None
    if _digest(library) != expected:
        raise _Untrusted("content differs from the hash recorded when it was built")


def _first_line(err: Exception) -> str:
    # Loader texts run over many lines: the first says what failed.
    first = next((line.strip() for line in str(err).splitlines() if line.strip()), "load failed")
    return f"load failed: {first[:200]}"


def _load(names: list[str], library: Path) -> list[ca.Function]:
    """The functions ``names`` from a trusted ``library``."""
    _check_trusted(library)
    try:
        return [ca.external(name, str(library)) for name in names]
    except RuntimeError as err:
        raise _Untrusted(_first_line(err)) from None


def compile_functions(names: list[str], build, stem: str, identity: str) -> tuple[list[ca.Function], dict]:
    """Compiled functions ``names`` and a report {compiled, cached, seconds, path}.

    ``identity`` is a description of everything the generated code depends on; the library is
    looked up by its hash, and ``build()`` (returning the CasADi functions to generate) is called
    only when it is not in the cache, or when the cached library is not the one casbvp built (its
    content hash differs from the one recorded) or does not load: then it is built again, once.
    Raises ``RuntimeError`` (one line) when no compiler is usable or the cache folder is not private.
    """
    started = time.perf_counter()
    try:
        return _compile(lambda: _casadi_source(build(), stem), lambda library: _load(names, library), stem, identity,
                        started)
    except OSError as err:  # no compiler binary, an unwritable cache folder, ...
        raise RuntimeError(f"{err.__class__.__name__}: {err}") from None


def _casadi_source(functions, stem: str) -> str:
    generator = ca.CodeGenerator(f"{stem}.c", {"with_header": False})
    for function in functions:
        generator.add(function)
    return generator.dump()


def _compile(generate, load, stem, identity, started, build_missing=True, retry_failed=True):
    """(compiled, report) as for `compile_functions`.  A build that fails is remembered beside the
    library it would have made; with ``retry_failed`` False that build is not tried again (raising
    ``FailedBefore``) until the compiler changes or ``REMEMBER_FAILURE_SECONDS`` have passed."""
    compiler = shlex.split(os.environ.get("CC", "")) or [shutil.which("cc") or shutil.which("gcc") or ""]
    if not compiler[0]:
        raise RuntimeError("no C compiler found (set CC or install gcc)")
    key = hashlib.sha256("\n".join([ca.__version__, *compiler, FLAGS_POLICY, cpu_identity(), stem,
                                    identity]).encode()).hexdigest()[:24]
    directory = private_cache_dir()
    library = directory / f"{stem}_{key}.so"
    rebuilt = None
    if library.exists():
        try:
            compiled = load(library)
        except _Untrusted as why:
            rebuilt = str(why)  # built again, once: a truncated or foreign file is replaced
        else:
            return compiled, {"compiled": False, "cached": True, "seconds": time.perf_counter() - started,
                              "path": str(library), "flags": None, "c_seconds": None, "rebuilt": None}
    if not build_missing:
        raise NotCached(f"no compiled library in the cache{f' ({rebuilt})' if rebuilt else ''}")
    if not retry_failed:
        failure = _remembered_failure(library, compiler)
        if failure is not None:
            raise FailedBefore(f"{failure} (an earlier build with this compiler; tried again once "
                               f"{REMEMBER_FAILURE_SECONDS / 3600:g} h have passed or the compiler changes, or "
                               f"now with jit=True or by removing {_failure_file(library)})")
    try:
        flags, c_seconds = _build(generate, stem, compiler, directory, library)
        try:
            compiled = load(library)
        except _Untrusted as why:
            raise RuntimeError(f"the library just built, {library.name}, was not loaded: {why}") from None
    except RuntimeError as err:
        _remember_failure(library, compiler, str(err))
        raise
    with contextlib.suppress(FileNotFoundError):
        _failure_file(library).unlink()
    # seconds: code generation and C compilation (or loading); c_seconds: the C compiler alone.
    report = {"compiled": True, "cached": False, "seconds": time.perf_counter() - started, "path": str(library),
              "flags": " ".join(flags), "c_seconds": c_seconds, "rebuilt": rebuilt}
    return compiled, report


def _build(generate, stem, compiler, directory, library):
    """Compile the source ``generate()`` into ``library``, its sha256 recorded beside it; (flags, seconds)."""
    source = generate()
    with tempfile.TemporaryDirectory(dir=directory) as work:
        c_file = Path(work) / f"{stem}.c"
        c_file.write_text(source)
        built = Path(work) / f"{stem}.so"
        flags = flags_for(source)
        c_started = time.perf_counter()
        result = subprocess.run([*compiler, *flags, str(c_file), "-o", str(built), "-lm"],
                                capture_output=True, text=True, check=False)
        if result.returncode != 0 and portable(flags) != flags:
            flags = portable(flags)
            result = subprocess.run([*compiler, *flags, str(c_file), "-o", str(built), "-lm"],
                                    capture_output=True, text=True, check=False)
        if result.returncode != 0:
            last = (result.stderr.strip().splitlines() or ["(no message)"])[-1]
            raise RuntimeError(f"C compilation failed: {last}")
        c_seconds = time.perf_counter() - c_started
        built.chmod(0o700)
        # The hash first, then the library, each by an atomic rename: a concurrent run sees either
        # the old pair, or a hash that its library does not match yet (and builds again) -- never a
        # library taken for checked that is not.
        write_text_atomically(_digest_file(library), _digest(built) + "\n")
        put_in_place({library: built})
    return flags, c_seconds


# -- repeated steps with run-time counts ------------------------------------------------------------
# A fixed-step flow map is one step function repeated: generated with CasADi's mapaccum, the step and
# segment counts are constants of the code, so every refined step (and the error estimate's finer
# and coarser flows) compiled a library of its own.  Here the step function alone is generated and a
# small C loop repeats it with the counts and the step length given at run time: one library per
# model serves every discretization.  The loop calls the generated function exactly as CasADi's own
# map would, so the numbers are the same.
_STEPPER_C = r"""
#include <stdlib.h>
#include <string.h>

typedef int (*casbvp_eval)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
typedef int (*casbvp_work)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);

/* From each of the M start states (rows of `starts`, `width` entries each), `steps` steps of the
   step function (state, q, h) -> state, of length h or, where `hs` is given, hs[i] from start i:
   the last state of each start in row i of `out` or, with `record`, every state in rows
   i*steps ... (i+1)*steps - 1.  Returns 0, or nonzero when a step failed or memory ran out. */
static int casbvp_repeat(casbvp_eval eval, casbvp_work work, casadi_int width, const casadi_real* starts,
                         const casadi_real* q, casadi_real h, const casadi_real* hs, casadi_int M,
                         casadi_int steps, int record, casadi_real* out) {
  casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0, i, k;
  const casadi_real** arg = 0;
  casadi_real **res = 0, *w = 0, *a, *b, *swap;
  casadi_int* iw = 0;
  int flag = 0;
  if (work(&sz_arg, &sz_res, &sz_iw, &sz_w)) return 1;
  if (sz_arg < 3) sz_arg = 3;
  if (sz_res < 1) sz_res = 1;
  arg = malloc(sz_arg * sizeof *arg);
  res = malloc(sz_res * sizeof *res);
  iw = malloc((sz_iw + 1) * sizeof *iw);
  w = malloc((sz_w + 2 * width) * sizeof *w);
  if (!arg || !res || !iw || !w) {
    flag = 2;
    goto done;
  }
  for (i = 0; i < M; ++i) {
    a = w + sz_w;  /* the generated code reads its input while it writes its output: two buffers */
    b = a + width;
    memcpy(a, starts + i * width, width * sizeof *a);
    for (k = 0; k < steps; ++k) {
      arg[0] = a;
      arg[1] = q;
      arg[2] = hs ? hs + i : &h;
      res[0] = b;
      if (eval(arg, res, iw, w, 0)) {
        flag = 1;
        goto done;
      }
      swap = a;
      a = b;
      b = swap;
      if (record) memcpy(out + (i * steps + k) * width, a, width * sizeof *a);
    }
    if (!record) memcpy(out + i * width, a, width * sizeof *a);
  }
done:
  free(arg);
  free(res);
  free(iw);
  free(w);
  return flag;
}
"""
_STEPPER_KIND_C = r"""
CASADI_SYMBOL_EXPORT int casbvp_steps_{kind}(const casadi_real* starts, const casadi_real* q, casadi_real h,
                                          const casadi_real* hs, casadi_int M, casadi_int steps, int record,
                                          casadi_real* out) {{
  return casbvp_repeat({name}, {name}_work, {width}, starts, q, h, hs, M, steps, record, out);
}}
CASADI_SYMBOL_EXPORT casadi_int casbvp_width_{kind}(void) {{ return {width}; }}
CASADI_SYMBOL_EXPORT casadi_int casbvp_n_q_{kind}(void) {{ return {n_q}; }}
"""
# Part of the cache key: the driver is part of the code.
_STEPPER_DIGEST = hashlib.sha256((_STEPPER_C + _STEPPER_KIND_C).encode()).hexdigest()[:16]
# Steppers loaded in this process, by library path: each flow of a model (every refinement, the
# estimate's finer and coarser flows) uses the one library, checked and loaded once.
_STEPPERS: dict[str, "Stepper"] = {}


class Stepper:
    """The compiled step functions of one library: ``run(kind, starts, q, h, steps, record)``."""

    def __init__(self, library: Path, kinds):
        import ctypes

        try:
            handle = ctypes.CDLL(str(library))
            self._run, self.width, self._n_q = {}, {}, {}
            for kind in kinds:
                run = getattr(handle, f"casbvp_steps_{kind}")
                run.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p,
                                ctypes.c_longlong, ctypes.c_longlong, ctypes.c_int, ctypes.c_void_p]
                run.restype = ctypes.c_int
                self._run[kind] = run
                for table, what in ((self.width, "width"), (self._n_q, "n_q")):
                    size = getattr(handle, f"casbvp_{what}_{kind}")
                    size.restype = ctypes.c_longlong
                    table[kind] = int(size())
        except (OSError, AttributeError) as err:
            raise _Untrusted(_first_line(err)) from None
        self._handle = handle  # kept: the functions live as long as the library stays loaded

    def run(self, kind: str, starts, q, h, steps: int, record: bool = False):
        """``steps`` steps of length ``h`` (a number, or one per start) from each row of ``starts``
        (M x width): the last states (M x width) or, with ``record``, every state (M·steps x width)."""
        import numpy as np

        starts = np.ascontiguousarray(starts, dtype=float)
        q = np.ascontiguousarray(q, dtype=float).reshape(-1)
        width = self.width[kind]
        if starts.ndim != 2 or starts.shape[1] != width or q.size != self._n_q[kind]:
            raise ValueError(f"compiled {kind} steps take starts of shape (M, {width}) and {self._n_q[kind]} "
                             f"parameters, got {starts.shape} and {q.size}")
        M, steps = starts.shape[0], int(steps)
        hs = None
        if np.ndim(h):
            hs = np.ascontiguousarray(h, dtype=float).reshape(-1)
            if hs.size != M:
                raise ValueError(f"one step length per start: {M} expected, got {hs.size}")
        out = np.empty((M * steps if record else M, width))
        if M and steps:
            flag = self._run[kind](starts.ctypes.data, q.ctypes.data, 0.0 if hs is not None else float(h),
                                   None if hs is None else hs.ctypes.data, M, steps, int(record), out.ctypes.data)
            if flag:
                raise RuntimeError(f"compiled {kind} steps failed ({'out of memory' if flag == 2 else 'a step'})")
        elif not record:
            out[:] = starts
        return out


def compile_stepper(build, kinds: tuple[str, ...], stem: str, identity: str,
                    build_missing: bool = True, retry_failed: bool = True) -> tuple[Stepper, dict]:
    """The compiled step functions ``build()`` ({kind: CasADi function (state, q, h) -> state} for
    each of ``kinds``) in one library, repeated by a C loop with run-time counts (see ``Stepper``),
    and a report like `compile_functions`' (the same cache and trust rules).  ``identity`` describes
    everything the step functions depend on; ``build`` is called only when the library is built.
    With ``build_missing`` False nothing is compiled: ``NotCached`` when the cache has no trusted
    library for them; with ``retry_failed`` False a build that failed recently is not tried again
    (``FailedBefore``)."""
    started = time.perf_counter()

    def generate():
        functions = build()
        source = _casadi_source(functions.values(), stem) + _STEPPER_C
        for kind, function in functions.items():
            source += _STEPPER_KIND_C.format(kind=kind, name=function.name(), width=function.nnz_in(0),
                                             n_q=function.nnz_in(1))
        return source

    def load(library: Path) -> Stepper:
        known = _STEPPERS.get(str(library))
        if known is not None:
            return known
        _check_trusted(library)
        stepper = _STEPPERS[str(library)] = Stepper(library, kinds)
        return stepper

    try:
        return _compile(generate, load, stem, f"{identity}|{kinds}|stepper {_STEPPER_DIGEST}", started,
                        build_missing, retry_failed)
    except OSError as err:
        raise RuntimeError(f"{err.__class__.__name__}: {err}") from None
