"""A recording's traces (``traces.csv``) beside its cells (``cells.csv`` with an ``id`` column).

The layout: ``traces.csv`` holds one row per frame, a ``frame`` column, then
one column ``cell_<id>`` per cell, whose ``id`` is the cell's in ``cells.csv``.
The reader attaches the traces to the cells layer (``metadata["lfmloc"]["traces"]``)
and the Traces widget plots those of the selected cells. Plain NumPy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import io as lio
from ..errors import InputError
from ..traces.table import cell_ids, is_traces_table

__all__ = ["Traces", "is_traces_table", "read_traces", "traces_beside"]


@dataclass(frozen=True, eq=False)
class Traces:
    """Traces of a recording: ``values[:, i]`` is cell ``ids[i]``'s signal at ``frames``."""

    frames: np.ndarray
    ids: np.ndarray
    values: np.ndarray
    source: str = ""

    def of(self, cell_id: int) -> np.ndarray:
        """The trace of one cell (by its ``id``)."""
        hit = np.flatnonzero(self.ids == int(cell_id))
        if not len(hit):
            raise InputError(f"no trace for cell {cell_id} in {self.source or 'the traces'}")
        return self.values[:, hit[0]]


def read_traces(path: str | Path) -> Traces:
    """Read a ``traces.csv`` (one row per frame: ``frame``, ``cell_<id>`` columns)."""
    table = lio.read_table(path, required=("frame",))
    if not is_traces_table(table):
        raise InputError(
            f"{path}: expected the columns frame, cell_<id>, ...; it has {', '.join(table)}"
        )
    names = [c for c in table if c != "frame"]
    ids = cell_ids(list(table))
    values = np.column_stack([table[c] for c in names]) if names else np.zeros((0, 0))
    return Traces(table["frame"], ids, values, str(path))


def traces_beside(cells_path: str | Path) -> Traces | None:
    """The ``traces.csv`` beside a ``cells.csv`` (``<stem>_traces.csv`` or ``traces.csv``),
    if there is one that reads."""
    p = Path(cells_path)
    for name in (f"{p.stem}_traces.csv", "traces.csv"):
        candidate = p.parent / name
        if candidate.is_file():
            try:
                return read_traces(candidate)
            except InputError:
                continue
    return None
