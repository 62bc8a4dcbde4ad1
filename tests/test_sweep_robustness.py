"""A sweep's workers end with it, and a full disk costs one line and exit code 1: what was complete
stays complete, nothing is left half-written, and --resume finishes the job."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from casbvp.cli import main


def _children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry))
    return found


def _running(pid: int) -> bool:
    # A worker that exited but is not reaped yet (a container's pid 1 may never reap) is a zombie.
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("pool", [["--workers", "2"], ["--scheduler", "local:2"]])
def test_workers_end_when_the_sweep_is_killed(tmp_path, pool):
    # 400 points at 1e-8 keep both workers busy for minutes: the kill comes while they compute.
    command = [sys.executable, "-m", "casbvp.cli", "sweep", "table4-set1-fdv", "--what", "bvp", "--param",
               "k[1]=80:120:400", "--chunk-size", "1", *pool, "--out", str(tmp_path / "s.parquet"), "-q"]
    parent = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers = []
    try:
        deadline = time.time() + 120
        while time.time() < deadline and len(workers) < 2:
            time.sleep(0.1)
            workers = _children(parent.pid)
        assert len(workers) >= 2, "the sweep started no workers"
        time.sleep(2.0)  # into their first chunks
        workers = _children(parent.pid)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        deadline = time.time() + 10
        while time.time() < deadline and any(_running(w) for w in workers):
            time.sleep(0.1)
        assert not [w for w in workers if _running(w)], "workers outlived the killed sweep"
    finally:
        for w in workers:
            if _running(w):
                os.kill(w, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()


def _no_space(after: int):
    """A writer that fails with ENOSPC from its (after+1)-th call on, having written half a file."""
    calls = {"n": 0}

    def fail(path):
        calls["n"] += 1
        if calls["n"] > after:
            Path(path).write_bytes(b"PAR1 half a file")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return True

    return fail


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


GRID = ["--param", "c[1]=0:1:40", "--param", "beta[1]=0:1:3", "--chunk-size", "10", "--workers", "1", "-q"]


def test_a_full_disk_while_writing_results_keeps_the_complete_chunks(tmp_path, capsys, monkeypatch):
    out = tmp_path / "t16.parquet"
    to_parquet = pd.DataFrame.to_parquet
    full = _no_space(after=4)

    def writer(frame, path, *args, **kwargs):
        if full(path):
            return to_parquet(frame, path, *args, **kwargs)

    monkeypatch.setattr(pd.DataFrame, "to_parquet", writer)
    code = main(["sweep", "table16-set3-comb1", *GRID, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "No space left on device" in err and "the 4 chunks in it are complete" in err and "--resume" in err
    assert sorted(p.name for p in out.glob("part-*.parquet")) == [f"part-{i:06d}.parquet" for i in range(4)]
    assert _hidden(out) == [] and not (tmp_path / "t16-map.png").exists()
    kept = pd.read_parquet(out)
    assert sorted(kept["point"]) == list(range(40))
    monkeypatch.setattr(pd.DataFrame, "to_parquet", to_parquet)
    assert main(["sweep", "table16-set3-comb1", *GRID, "--out", str(out), "--resume"]) == 0
    assert sorted(pd.read_parquet(out)["point"]) == list(range(120))
    assert (tmp_path / "t16-map.png").stat().st_size > 10_000
    # Written through temporaries, with the permissions the umask gives any file (not mkstemp's 0600).
    umask = os.umask(0)
    os.umask(umask)
    for written in (tmp_path / "t16-map.png", tmp_path / "t16-summary.md", out / "part-000000.parquet"):
        assert written.stat().st_mode & 0o777 == 0o666 & ~umask, written


def test_a_full_disk_while_writing_the_map_leaves_the_results_and_the_old_reports(tmp_path, capsys, monkeypatch):
    module = sys.modules["casbvp.sweep"]  # the package's `sweep` is the function
    out = tmp_path / "t16.parquet"
    assert main(["sweep", "table16-set3-comb1", *GRID, "--out", str(out)]) == 0
    reports = [tmp_path / name for name in ("t16-summary.md", "t16-summary.csv", "t16-map.png")]
    before = [p.read_bytes() for p in reports]
    capsys.readouterr()
    full = _no_space(after=0)

    def plot_map(frame, path, **kwargs):
        full(path)

    monkeypatch.setattr(module, "plot_map", plot_map)
    # A resume with nothing left to run writes the reports again: here the map fills the disk.
    code = main(["sweep", "table16-set3-comb1", *GRID, "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "No space left on device" in err and "all 120 points in it are complete" in err
    # All three reports or none: the summary written before the map failed is not put in place.
    assert [p.read_bytes() for p in reports] == before
    assert _hidden(tmp_path) == [] and _hidden(out) == []
    assert sorted(pd.read_parquet(out)["point"]) == list(range(120))


def test_a_full_disk_before_the_first_point_leaves_nothing(tmp_path, capsys, monkeypatch):
    out = tmp_path / "new" / "t16.parquet"
    full = _no_space(after=0)
    write_text = Path.write_text

    def writer(self, *args, **kwargs):
        if full(self):
            return write_text(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", writer)
    code = main(["sweep", "table16-set3-comb1", *GRID, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "nothing was evaluated" in err, err
    assert not out.exists()
