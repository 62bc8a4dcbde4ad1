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


def _write_atomically(path: Path, text: str) -> None:
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(handle, "w") as stream:
            stream.write(text)
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        raise


class _Untrusted(Exception):
    """A cached library that is not loaded: no recorded hash, another hash, or a failed load."""


def _load(names: list[str], library: Path) -> list[ca.Function]:
    """The functions from ``library`` -- only when its content has the sha256 that casbvp recorded
    when it built it (nothing else is ever loaded: loading runs the library's code)."""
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
    try:
        return [ca.external(name, str(library)) for name in names]
    except RuntimeError as err:  # CasADi's loader text runs over many lines: its first says what failed
        first = next((line.strip() for line in str(err).splitlines() if line.strip()), "load failed")
        raise _Untrusted(f"load failed: {first[:200]}") from None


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
        return _compile(names, build, stem, identity, started)
    except OSError as err:  # no compiler binary, an unwritable cache folder, ...
        raise RuntimeError(f"{err.__class__.__name__}: {err}") from None


def _compile(names, build, stem, identity, started):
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
            compiled = _load(names, library)
        except _Untrusted as why:
            rebuilt = str(why)  # built again, once: a truncated or foreign file is replaced
        else:
            return compiled, {"compiled": False, "cached": True, "seconds": time.perf_counter() - started,
                              "path": str(library), "flags": None, "c_seconds": None, "rebuilt": None}
    flags, c_seconds = _build(build, stem, compiler, directory, library)
    try:
        compiled = _load(names, library)
    except _Untrusted as why:
        raise RuntimeError(f"the library just built, {library.name}, was not loaded: {why}") from None
    # seconds: code generation and C compilation (or loading); c_seconds: the C compiler alone.
    report = {"compiled": True, "cached": False, "seconds": time.perf_counter() - started, "path": str(library),
              "flags": " ".join(flags), "c_seconds": c_seconds, "rebuilt": rebuilt}
    return compiled, report


def _build(build, stem, compiler, directory, library):
    """Generate and compile the code into ``library``, its sha256 recorded beside it; (flags, seconds)."""
    generator = ca.CodeGenerator(f"{stem}.c", {"with_header": False})
    for function in build():
        generator.add(function)
    source = generator.dump()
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
        _write_atomically(_digest_file(library), _digest(built) + "\n")
        os.replace(built, library)
    return flags, c_seconds
