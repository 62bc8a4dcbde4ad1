"""A starting guess stored with a problem file: a trajectory from an earlier verified run."""

from __future__ import annotations

import io
import os
import re
import stat
from pathlib import Path

import numpy as np

from ..errors import ProblemFileError

# A trajectory of 100 000 nodes of a 20-DOF chain is about 40 MB as CSV; more is not a guess a
# solve can use, and reading it would only cost memory and time.
MAX_BYTES = 64 * 2**20


class StoredGuess:
    """States at any t by linear interpolation of a CSV with a ``t`` column and one column per state
    (the ``trajectory.csv`` that ``Solution.save`` writes).  A guess only: the solve verifies what it
    converges to like from any other guess.  ``label`` names where the path came from in messages
    (the problem file's key, or the command line's ``--guess``)."""

    def __init__(self, path, model, *, label: str = "[solver] guess_file"):
        path = Path(path)
        text = _read_text(path, label)
        try:
            table = np.genfromtxt(io.StringIO(text), delimiter=",", names=True, dtype=float)
        except ValueError as err:
            # numpy's messages quote the offending line: a file that is not a trajectory (a key
            # file, say) must not have its content printed, so say only where.
            line = re.search(r"Line #(\d+)", str(err))
            where = f" (line {line.group(1)})" if line else ""
            raise ProblemFileError(f"{label} {str(path)!r}: not a trajectory CSV{where}; expected a header "
                                   f"t,{','.join(model.states)} and one row of numbers per line") from None
        names = table.dtype.names or ()
        missing = [s for s in ("t", *model.states) if s not in names]
        if missing:
            raise ProblemFileError(f"{label} {str(path)!r} lacks column(s) {missing}; expected t and "
                                   f"{', '.join(model.states)}")
        t = np.atleast_1d(table["t"])
        if t.size < 2 or not np.all(np.diff(t) > 0):
            raise ProblemFileError(f"{label} {str(path)!r}: `t` must increase, with at least two rows")
        values = np.vstack([np.atleast_1d(table[s]) for s in model.states])
        if not np.all(np.isfinite(values)):
            raise ProblemFileError(f"{label} {str(path)!r} contains NaN or Inf")
        self.path, self.t, self.values = str(path), t, values

    def __call__(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.vstack([np.interp(t, self.t, row) for row in self.values])


def _read_text(path: Path, label: str) -> str:
    """The file's text, read only when it is a regular file below MAX_BYTES (a FIFO would block,
    /dev/zero never ends); its content never appears in a message."""
    try:
        # O_NONBLOCK: a FIFO swapped in after a check must not hang the open; fstat then refuses it.
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as err:
        raise ProblemFileError(f"{label} {str(path)!r}: cannot read it ({err.strerror})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise ProblemFileError(f"{label} {str(path)!r} is not a regular file; expected a trajectory CSV "
                                   f"(as `solve --out` writes)")
        if info.st_size > MAX_BYTES:
            raise ProblemFileError(f"{label} {str(path)!r} has {info.st_size / 2**20:.0f} MB; a guess file "
                                   f"may have at most {MAX_BYTES // 2**20} MB")
        chunks, size = [], 0
        while size <= MAX_BYTES and (chunk := os.read(fd, 1 << 20)):
            chunks.append(chunk)
            size += len(chunk)
        data = b"".join(chunks)
    finally:
        os.close(fd)
    if len(data) > MAX_BYTES:  # grew after the check
        raise ProblemFileError(f"{label} {str(path)!r} has more than {MAX_BYTES // 2**20} MB; a guess file "
                               f"may have at most {MAX_BYTES // 2**20} MB")
    try:
        return data.decode("utf-8-sig")  # a byte-order mark is not part of the header
    except UnicodeDecodeError as err:
        raise ProblemFileError(f"{label} {str(path)!r} is not UTF-8 text (byte {err.start}); expected a "
                               f"trajectory CSV") from None
