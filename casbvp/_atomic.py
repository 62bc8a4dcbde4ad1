"""Files replaced whole: every file casbvp writes for a user (or for a later run) goes through here.

A file is written under a temporary name beside its path, flushed to the disk and renamed into
place, and its folder flushed after the rename.  Without the flushes a rename can reach the disk
before the data it names: after a power loss the file is there, but empty.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


def write_atomically(writers: dict) -> None:
    """``write(partial)`` for each ``path: write``, each into a temporary file beside its path (a
    ``Path`` of the same suffix, so a figure keeps its format; a leading dot, which Parquet readers
    skip), and all renamed into place (in the order given) only once every one is written.

    A failure while writing (a full disk) leaves every old file as it was and removes the
    temporaries, and the error passes on; no file in place is ever half-written, not even after a
    kill (which may leave a hidden temporary) or a power loss.  The folders must exist."""
    partials = {}
    try:
        for path, write in writers.items():
            path = Path(path)
            partial = _new_file(path.parent, f".{path.stem}.", path.suffix)
            partials[path] = partial
            write(partial)
        put_in_place({path: partial for path, partial in partials.items()})
    finally:
        for partial in partials.values():
            with contextlib.suppress(FileNotFoundError):
                partial.unlink()


def write_text_atomically(path, text: str) -> None:
    """``text`` as the whole content of ``path`` (see :func:`write_atomically`)."""
    write_atomically({path: lambda partial: partial.write_text(text)})


def put_in_place(moves: dict) -> None:
    """Rename each ``path: written`` (a complete file, on the same file system) to its path, in the
    order given, each flushed to the disk before, and the folders they land in after."""
    for written in moves.values():
        _flush(written)
    for path, written in moves.items():
        os.replace(written, path)
    for folder in dict.fromkeys(Path(path).parent for path in moves):
        _flush_folder(folder)


def _flush(path) -> None:
    # Opened again after the writer closed it: writers are given a path (pandas, matplotlib and
    # pyarrow open their own handles), and a flush by any handle flushes the file.
    handle = os.open(path, os.O_RDONLY)
    try:
        os.fsync(handle)
    finally:
        os.close(handle)


def _flush_folder(folder) -> None:
    """Best effort: the rename's own record reaches the disk (POSIX; a folder cannot be opened on
    Windows, and some file systems refuse to flush one)."""
    try:
        handle = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(handle)
    except OSError:
        pass
    finally:
        os.close(handle)


def _new_file(folder: Path, prefix: str, suffix: str) -> Path:
    """A new empty file of a name nobody else has, with the permissions the umask gives a file
    (mkstemp's are 0600: the results would be readable by their owner alone)."""
    import secrets

    while True:
        name = Path(folder) / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return name
        except FileExistsError:
            continue
