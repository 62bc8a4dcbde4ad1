"""Files are replaced whole: a write that fails halfway (a full disk) leaves the previous file as it
was and no temporary behind, and the error surfaces; a renamed file's data is flushed to the disk
before the rename (else a power loss can leave it empty)."""

from __future__ import annotations

import errno
import json
import os
import stat
from pathlib import Path

import pytest

import casbvp
from casbvp._atomic import write_atomically, write_text_atomically
from casbvp.cli import main


def _full_disk(path):
    Path(path).write_bytes(b"half a fi")
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_a_write_that_fails_halfway_changes_nothing(tmp_path):
    first, second = tmp_path / "a.csv", tmp_path / "b.png"
    first.write_text("old a\n")
    with pytest.raises(OSError, match="No space left on device"):
        write_atomically({first: lambda partial: partial.write_text("new a\n"), second: _full_disk})
    # All or nothing: the first file, written completely, is not put in place without the second.
    assert first.read_text() == "old a\n" and not second.exists()
    assert _hidden(tmp_path) == []
    write_atomically({first: lambda partial: partial.write_text("new a\n"),
                      second: lambda partial: partial.write_bytes(b"png")})
    assert first.read_text() == "new a\n" and second.read_bytes() == b"png" and _hidden(tmp_path) == []


@pytest.fixture
def flushes(monkeypatch):
    """The file system calls in order: ("fsync", inode, is a folder) and ("replace", inode, target)."""
    calls = []
    fsync, replace = os.fsync, os.replace

    def recorded_fsync(handle):
        info = os.fstat(handle)
        calls.append(("fsync", info.st_ino, stat.S_ISDIR(info.st_mode)))
        return fsync(handle)

    def recorded_replace(source, target, *args, **kwargs):
        calls.append(("replace", os.stat(source).st_ino, Path(target)))
        return replace(source, target, *args, **kwargs)

    monkeypatch.setattr(os, "fsync", recorded_fsync)
    monkeypatch.setattr(os, "replace", recorded_replace)
    return calls


def _flushed_before_renamed(calls, target: Path) -> None:
    """``target`` was renamed into place after its data was flushed, and its folder flushed after."""
    renames = [i for i, call in enumerate(calls) if call[0] == "replace" and call[2] == target]
    assert renames, f"{target.name} was not renamed into place"
    at = renames[-1]
    inode = calls[at][1]
    assert ("fsync", inode, False) in calls[:at], f"{target.name} renamed before its data was flushed"
    folder = os.stat(target.parent).st_ino
    assert ("fsync", folder, True) in calls[at:], f"{target.parent} not flushed after {target.name} was renamed"


def test_the_helper_flushes_the_file_before_the_rename_and_the_folder_after(tmp_path, flushes):
    write_text_atomically(tmp_path / "a.json", "{}\n")
    _flushed_before_renamed(flushes, tmp_path / "a.json")


def test_solution_save_flushes_every_file_it_renames(tmp_path, flushes):
    model = casbvp.Model(["x", "v"], {"x": "v", "v": "-x"})
    bvp = casbvp.BVP(model, (0.0, 1.0), casbvp.LinearBC.from_values(model, {"x": 0.0}, {"x": 0.5}))
    paths = casbvp.solve(bvp, segments=2, step=0.05, accuracy=1e-6).save(tmp_path / "out")
    assert {"trajectory", "summary", "xt", "phase"} <= set(paths)
    for path in paths.values():
        _flushed_before_renamed(flushes, Path(path))


def test_the_cli_keeps_the_old_file_when_writing_its_summary_fails(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    write_text = Path.write_text
    seen = {}

    def writer(self, text, *args, **kwargs):
        # The command's own summary, written last beside the solution's files (under a hidden name).
        if self.parent == out and self.name.startswith(".summary"):
            seen["before"] = (out / "summary.json").read_text()
            write_text(self, text[: len(text) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
        return write_text(self, text, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", writer)
    code = main(["control", "control/van-der-pol-actuated", "--umax", "1", "--horizon", "10", "--out", str(out), "-q"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "cannot write the results" in err and "No space left on device" in err
    assert _hidden(out) == []
    assert (out / "summary.json").read_text() == seen["before"]  # the solution's summary, whole
    json.loads(seen["before"])


def test_a_reproduced_case_row_that_fails_to_write_leaves_no_temporary(tmp_path, monkeypatch):
    from casbvp.thesis import _store_row, _stored_row, cases

    case = cases()[0]["id"]
    _store_row(tmp_path, {"case": case, "solved": True}, False)
    write_text = Path.write_text

    def writer(self, text, *args, **kwargs):
        write_text(self, text[:5])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))

    monkeypatch.setattr(Path, "write_text", writer)
    with pytest.raises(OSError, match="No space left on device"):
        _store_row(tmp_path, {"case": case, "solved": False}, False)
    assert _hidden(tmp_path / ".rows") == []
    assert _stored_row(tmp_path, case, False) == {"case": case, "solved": True}


def test_a_sweep_flushes_its_checkpoints_and_resumes_from_them(tmp_path, flushes):
    from casbvp import sweep

    out = tmp_path / "s.parquet"
    first = sweep("table16-set3-comb1", ["c[1]=0:1:5"], out=out, progress=False, workers=1, chunk_size=2)
    parts = sorted(out.glob("part-*.parquet"))
    assert len(parts) == 3
    for path in (out / "_sweep.json", *parts):
        _flushed_before_renamed(flushes, path)
    parts[-1].unlink()  # as if killed before the last chunk was written
    resumed = sweep("table16-set3-comb1", ["c[1]=0:1:5"], out=out, resume=True, progress=False, workers=1,
                    chunk_size=2)
    assert sorted(resumed["point"]) == sorted(first["point"]) == list(range(5))
    _flushed_before_renamed(flushes, parts[-1])
    assert _hidden(out) == []
