"""The layout of the per-frame tables (``traces.csv``, ``dff.csv``, ``spikes.csv``).

One row per frame: a ``frame`` column, then one column ``cell_<id>`` per
cell, whose ``id`` is the cell's in ``cells.csv``. These functions are the one
place that writes and parses the names.

>>> trace_columns([0, 3])
['frame', 'cell_0', 'cell_3']
>>> cell_ids(["frame", "cell_0", "cell_3"]).tolist(), is_traces_table(["frame", "x_um"])
([0, 3], False)
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence

import numpy as np

from ..errors import InputError

__all__ = ["FRAME", "cell_column", "trace_columns", "cell_ids", "is_traces_table", "trace_rows"]

#: The first column: the frame's index in the recording.
FRAME = "frame"
_CELL = re.compile(r"^cell_(\d+)$")


def cell_column(cell_id: int) -> str:
    """The column of cell ``cell_id``: ``cell_<id>``."""
    return f"cell_{int(cell_id)}"


def trace_columns(ids: Iterable[int]) -> list[str]:
    """The header of a table of the cells ``ids``: ``frame``, then ``cell_<id>`` each."""
    return [FRAME] + [cell_column(i) for i in ids]


def is_traces_table(columns: Iterable[str]) -> bool:
    """Whether a header is a traces table: ``frame``, then ``cell_<id>`` columns."""
    cols = list(columns)
    return len(cols) >= 2 and cols[0] == FRAME and all(_CELL.match(c) for c in cols[1:])


def cell_ids(columns: Sequence[str]) -> np.ndarray:
    """The cells' ids of a traces table's header (the ``cell_<id>`` columns, in order); a
    one-line :class:`~lfmloc.errors.InputError` for another header."""
    cols = list(columns)
    if not (cols and cols[0] == FRAME and all(_CELL.match(c) for c in cols[1:])):
        raise InputError(f"expected the columns frame, cell_<id>, ...; got {', '.join(cols)}")
    return np.array([int(_CELL.match(c).group(1)) for c in cols[1:]], dtype=int)


def trace_rows(start: int, values: np.ndarray, ids: Iterable[int] | None = None) -> dict:
    """A table's columns for the frames from ``start``: ``values`` shape (frames, cells),
    the cells ``ids`` (default ``0 .. cells - 1``)."""
    values = np.asarray(values)
    ids = range(values.shape[1]) if ids is None else ids
    rows = {FRAME: np.arange(start, start + len(values))}
    rows.update({cell_column(i): values[:, j] for j, i in enumerate(ids)})
    return rows
