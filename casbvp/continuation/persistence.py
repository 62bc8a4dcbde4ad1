"""A branch on disk: the table, the last point (to resume from) and the events, each replaced
atomically.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._atomic import write_atomically, write_text_atomically
from ..errors import InputError
from .engine import _Point


def _save_state(directory: Path, rows, point: _Point, index: int, start_value: float) -> None:
    import pandas as pd

    directory.mkdir(parents=True, exist_ok=True)
    # In this order (see _load_state): the table, then the state it is resumed from.
    write_atomically({
        directory / "branch.csv": lambda path: pd.DataFrame(rows).to_csv(path, index=False, float_format="%.17g"),
        directory / "branch-state.npz": lambda path: np.savez(path, x=point.x, tangent=point.tangent, ds=point.ds,
                                                              index=index, start=start_value)})


def _load_state(directory: Path, family, x0):
    import pandas as pd

    state_path, csv_path = directory / "branch-state.npz", directory / "branch.csv"
    if not (state_path.exists() and csv_path.exists()):
        raise InputError(f"nothing to resume in {directory}: expected branch.csv and branch-state.npz there")
    data = np.load(state_path)
    x = np.asarray(data["x"], dtype=float)
    if x.shape != x0.shape:
        raise InputError(f"the saved branch in {directory} has {x.size} unknowns; this problem has {x0.size} "
                         "(other segments or another problem): start afresh without resume")
    rows = pd.read_csv(csv_path, float_precision="round_trip").to_dict("records")
    index = int(data["index"])
    # branch.csv is replaced before branch-state.npz: a run killed between the two leaves the table
    # one point ahead of the state it resumes from, and that point is computed again.
    rows = [row for row in rows if int(row.get("point", -1)) <= index]
    start = float(data["start"]) if "start" in data else float(rows[0][family.name]) if rows else float(x[-1])
    return rows, x, np.asarray(data["tangent"], dtype=float), float(data["ds"]), index, start


def _write_events(directory: Path, frame) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"events": frame.attrs["events"], "stop": frame.attrs["stop"], "param": frame.attrs["param"],
                       "kind": frame.attrs["kind"]}, indent=2)
    write_text_atomically(directory / "events.json", text + "\n")
