"""What :func:`lfmloc.traces.extract_traces` writes as the chunks finish and at the end:
the file names (:data:`OUTPUTS`), the figure's bins of frames (:class:`Binned`), the dF/F
rows appended as the baseline is ready, the tables kept in memory when nothing is written
(:class:`MemoryTable`), and the outputs that need every frame of every cell (the spikes and
the NWB file: :func:`whole_table_outputs`, read from the tables into memory-mapped files).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import io as lio
from ..errors import LfmlocError
from .table import trace_rows

if TYPE_CHECKING:
    from .run import TracesSettings

__all__ = [
    "OUTPUTS",
    "FIGURE_FRAMES",
    "Binned",
    "MemoryTable",
    "write_ready_dff",
    "figure_cells",
    "table_map",
    "whole_table_outputs",
]

#: The files a run writes into its directory (and ``spikes.csv`` with spikes).
OUTPUTS = ("cells.csv", "mean.tif", "traces.csv", "dff.csv", "traces.json", "traces.png")
#: Most bins of frames the figure draws (a longer recording is drawn as means of bins; the
#: heat map is about 800 pixels wide).
FIGURE_FRAMES = 1000


class Binned:
    """Means of the traces and dF/F over bins of ``k`` consecutive frames, at most
    :data:`FIGURE_FRAMES` bins (what the figure draws; NaN frames left out of a bin's
    mean, a bin of NaN frames NaN): the figure of a recording of any length in the memory
    of its bins. For a recording of at most :data:`FIGURE_FRAMES` frames ``k`` is 1 and
    the bins are the frames themselves, exactly.

    >>> b = Binned(5, 1, most=2)
    >>> b.add_traces(np.array([[1.0], [3.0], [np.nan], [4.0], [np.nan]]))
    >>> b.k, b.traces()[:, 0].tolist()
    (3, [2.0, 4.0])
    """

    def __init__(self, n_frames: int, n_cells: int, most: int | None = None):
        most = FIGURE_FRAMES if most is None else most
        self.k = max(1, -(-n_frames // most))
        n_bins = -(-n_frames // self.k)
        self._sums = {w: np.zeros((n_bins, n_cells)) for w in ("traces", "dff")}
        self._counts = {w: np.zeros((n_bins, n_cells), np.int64) for w in ("traces", "dff")}
        self._at = {"traces": 0, "dff": 0}

    def _add(self, what: str, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=float)
        idx = (self._at[what] + np.arange(len(rows))) // self.k
        ok = np.isfinite(rows)
        np.add.at(self._sums[what], idx, np.where(ok, rows, 0.0))
        np.add.at(self._counts[what], idx, ok)
        self._at[what] += len(rows)

    def add_traces(self, rows: np.ndarray) -> None:
        """The traces of the next frames (photons, shape (m, n_cells))."""
        self._add("traces", rows)

    def add_dff(self, rows: np.ndarray) -> None:
        """The dF/F of the next frames (shape (m, n_cells))."""
        self._add("dff", rows)

    def _means(self, what: str) -> np.ndarray:
        n = self._counts[what]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, self._sums[what] / np.maximum(n, 1), np.nan)

    def traces(self) -> np.ndarray:
        """The bins' mean traces (photons), shape (n_bins, n_cells)."""
        return self._means("traces")

    def dff(self) -> np.ndarray:
        """The bins' mean dF/F, shape (n_bins, n_cells)."""
        return self._means("dff")


class MemoryTable:
    """A table kept in memory: what :class:`lfmloc.io.TableWriter` would write, as arrays
    (the values as the tables hold them)."""

    def __init__(self) -> None:
        self.blocks: list[np.ndarray] = []
        self.rows = 0

    def append(self, columns: dict) -> None:
        values = np.column_stack(
            [np.asarray(v, dtype=float) for k, v in columns.items() if k != "frame"]
        )
        self.blocks.append(lio.as_written(values))
        self.rows += len(values)

    def array(self, n_cells: int) -> np.ndarray:
        return np.concatenate(self.blocks) if self.blocks else np.zeros((0, n_cells))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def write_ready_dff(running, dtable, binned: Binned | None) -> None:
    """Append to dff.csv every row of dF/F that is ready."""
    for start, block in running.pop():
        if start != dtable.rows:  # cannot happen: RunningDff returns the frames in order
            raise RuntimeError(f"dF/F of frame {start} came when {dtable.rows} were written")
        dtable.append(trace_rows(start, block))
        if binned is not None:
            binned.add_dff(block)


def figure_cells(cells: dict[str, np.ndarray]) -> np.ndarray:
    """The indices of the cells traces.png draws: all but the edge cells (cells.csv's
    ``edge`` column, :mod:`lfmloc.traces.edge`), or all of them when every cell is one.

    >>> figure_cells({"id": np.arange(3), "edge": np.array([0, 1, 0])}).tolist()
    [0, 2]
    """
    n = len(cells["id"])
    if "edge" not in cells:
        return np.arange(n)
    keep = np.flatnonzero(np.asarray(cells["edge"]) == 0)
    return keep if len(keep) else np.arange(n)


def table_map(path: Path, cols: list[str], n_frames: int, to: Path) -> np.ndarray:
    """Every row of traces.csv (or dff.csv, spikes.csv) but the frame column, read a block
    at a time into the memory-mapped ``.npy`` file ``to``: shape (n_frames, n_cells), for
    the spikes and the NWB file, which need all of them, in the page cache, not in the
    process's memory."""
    arr = np.lib.format.open_memmap(
        to, mode="w+", dtype=np.float64, shape=(n_frames, len(cols) - 1)
    )
    at = 0
    rows = max(16, (1 << 16) // len(cols))  # parsed as Python floats first: about 2 MB
    for block in lio.read_table_blocks(path, cols, rows):
        if at + len(block) > n_frames:
            raise LfmlocError(f"{path} holds more than the recording's {n_frames} frames")
        arr[at : at + len(block)] = block[:, 1:]
        at += len(block)
    if at != n_frames:
        raise LfmlocError(f"{path} holds {at} rows, not the recording's {n_frames} frames")
    arr.flush()
    return arr


def whole_table_outputs(
    settings: TracesSettings,
    names,
    cols,
    n_frames,
    out,
    sidecar,
    cells,
    nwb,
    stack: str,
    overwrite: bool,
    session=None,
) -> None:
    """The spikes and the NWB file, which need every frame of every cell: the tables are
    read into memory-mapped files in a temporary folder in ``out`` (removed at the end),
    not into memory. The NWB file is written before the run is marked complete, so that
    a resumed run can still write it; ``session`` (a
    :class:`~lfmloc.traces.nwb.SessionMetadata` or None) is its session's metadata."""
    import tempfile

    from .nwb import write_nwb

    n_cells = len(cols) - 1
    with tempfile.TemporaryDirectory(dir=out, prefix=".lfmloc-traces-") as tmp:
        scratch = Path(tmp)
        traces = table_map(names["traces.csv"], cols, n_frames, scratch / "traces.npy")
        if settings.spikes is not None:
            from .spikes import write_spikes

            spk = np.lib.format.open_memmap(
                scratch / "spikes.npy", mode="w+", dtype=np.float64, shape=(n_frames, n_cells)
            )
            sidecar["spikes"] = write_spikes(
                names["spikes.csv"],
                traces,
                settings.frame_rate_hz,
                settings.spikes,
                np.arange(n_cells),
                overwrite=True,
                out=spk,
            )
            del spk
        if nwb is not None:
            d = table_map(names["dff.csv"], cols, n_frames, scratch / "dff.npy")
            # the spikes as spikes.csv holds them (6 digits), as the traces and dF/F are
            written = (
                None
                if settings.spikes is None
                else table_map(names["spikes.csv"], cols, n_frames, scratch / "s.npy")
            )
            write_nwb(
                nwb,
                cells,
                traces,
                d,
                settings.frame_rate_hz,
                {"session_description": f"lfmloc traces of {stack}", **sidecar},
                session=session,
                spikes=written,
                overwrite=overwrite,
            )
            del d, written
        del traces  # the maps closed before their folder is removed
