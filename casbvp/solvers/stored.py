"""A starting guess from a stored trajectory (an earlier verified run, a measurement): for a BVP
(``[solver] guess_file``, ``solve --guess FILE``) and for a periodic orbit (``guess=``, ``[periodic]
guess``, ``periodic --guess FILE``)."""

from __future__ import annotations

import io
import os
import re
import stat
from pathlib import Path

import numpy as np

from ..errors import InputError, ProblemFileError

# A trajectory of 100 000 nodes of a 20-DOF chain is about 40 MB as CSV; more is not a guess a
# solve can use, and reading it would only cost memory and time.
MAX_BYTES = 64 * 2**20


class StoredGuess:
    """States at any t by linear interpolation of a trajectory with a ``t`` column and one column per
    state: a CSV file (the ``trajectory.csv`` that ``Solution.save`` writes) or a DataFrame of the
    same columns.  A guess only: the solve verifies what it converges to like from any other guess.
    ``label`` names where the trajectory came from in messages (the problem file's key, or the
    command line's ``--guess``)."""

    def __init__(self, source, model, *, label: str = "[solver] guess_file"):
        frame = source if is_dataframe(source) else None
        if frame is not None:
            error, where = InputError, f"the {label} trajectory"
            names = tuple(str(c) for c in frame.columns)
            column = _frame_column(frame)
        else:
            path = Path(source)
            error, where = ProblemFileError, f"{label} {str(path)!r}"
            text = _read_text(path, label)
            try:
                table = np.genfromtxt(io.StringIO(text), delimiter=",", names=True, dtype=float)
            except ValueError as err:
                # numpy's messages quote the offending line: a file that is not a trajectory (a key
                # file, say) must not have its content printed, so say only where.
                line = re.search(r"Line #(\d+)", str(err))
                at = f" (line {line.group(1)})" if line else ""
                raise ProblemFileError(f"{where}: not a trajectory CSV{at}; expected a header "
                                       f"t,{','.join(model.states)} and one row of numbers per line") from None
            names = table.dtype.names or ()

            def column(name):
                return np.atleast_1d(table[name])
        missing = [s for s in ("t", *model.states) if s not in names]
        if missing:
            raise error(f"{where} lacks column(s) {missing}; expected t and {', '.join(model.states)}")
        t = column("t")
        values = np.vstack([column(s) for s in model.states])
        # Text where a number belongs reads as NaN, so one check covers both.
        bad = ~np.isfinite(np.vstack([t, values]))
        if bad.any():
            row, k = np.argwhere(bad.T)[0]
            raise error(f"{where}: row {row + 1} of the data has a value that is not a finite number (text, NaN "
                        f"or Inf) in column {('t', *model.states)[k]!r}; expected finite numbers")
        if t.size < 2 or not np.all(np.diff(t) > 0):
            raise error(f"{where}: `t` must increase, with at least two rows (got {t.size} row(s)"
                        + ("" if t.size < 2 else ", not increasing") + ")")
        self.path = None if frame is not None else str(path)
        self.t, self.values = t, values

    @property
    def span(self) -> float:
        """Length of the trajectory in time (s)."""
        return float(self.t[-1] - self.t[0])

    def __call__(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.vstack([np.interp(t, self.t, row) for row in self.values])


def is_dataframe(value) -> bool:
    """Whether ``value`` is a pandas DataFrame, without importing pandas (a DataFrame exists only
    once pandas is imported)."""
    import sys

    pandas = sys.modules.get("pandas")
    return pandas is not None and isinstance(value, pandas.DataFrame)


def _frame_column(frame):
    import pandas as pd

    def column(name):
        data = frame[name]
        if isinstance(data, pd.DataFrame):  # a repeated column name
            raise InputError(f"the trajectory has column {name!r} more than once; expected one column per state")
        return pd.to_numeric(data, errors="coerce").to_numpy(dtype=float)
    return column


def _read_text(path: Path, label: str) -> str:
    """The file's text, read only when it is a regular file below MAX_BYTES (a FIFO would block,
    /dev/zero never ends); its content never appears in a message."""
    try:
        # O_NONBLOCK: a FIFO swapped in after a check must not hang the open; fstat then refuses it.
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as err:
        raise ProblemFileError(f"{label} {str(path)!r}: cannot read it ({err.strerror}); expected a trajectory "
                               f"CSV file (t and one column per state)") from None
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
