"""A starting guess stored with a problem file: a trajectory from an earlier verified run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ProblemFileError


class StoredGuess:
    """States at any t by linear interpolation of a CSV with a ``t`` column and one column per state
    (the ``trajectory.csv`` that ``Solution.save`` writes).  A guess only: the solve verifies what it
    converges to like from any other guess.  ``label`` names where the path came from in messages
    (the problem file's key, or the command line's ``--guess``)."""

    def __init__(self, path, model, *, label: str = "[solver] guess_file"):
        path = Path(path)
        try:
            table = np.genfromtxt(path, delimiter=",", names=True, dtype=float, encoding="utf-8")
        except (OSError, ValueError) as err:
            raise ProblemFileError(f"{label} {str(path)!r}: cannot read it ({err})") from None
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
