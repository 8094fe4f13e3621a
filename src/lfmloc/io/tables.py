"""CSV tables: written whole or block by block (resumable), read whole or block by block.

Every value is written with 6 significant digits (:func:`as_written` gives what a value reads
back as).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import check_writable, write_atomically

__all__ = [
    "RESUME_BLOCK_ROWS",
    "write_table",
    "format_row",
    "as_written",
    "read_table",
    "read_table_blocks",
    "TableWriter",
]

#: Rows :meth:`TableWriter.resume` hands its ``sink`` at a time.
RESUME_BLOCK_ROWS = 1024


def write_table(
    path: str | Path, columns: dict[str, np.ndarray], *, overwrite: bool = False
) -> Path:
    """Write equal-length columns as CSV with a header row, atomically (the rows go
    straight into a temporary file beside ``path``, not through a copy of the text in
    memory)."""
    path = check_writable(path, overwrite)
    names = list(columns)
    arrs = [np.asarray(columns[n]) for n in names]
    if len({len(a) for a in arrs}) > 1:
        raise InputError("table columns have different lengths")

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(names)
            for row in zip(*arrs, strict=True):
                w.writerow(format_row(row))

    write_atomically(path, write)
    return path


def format_row(row) -> list:
    """A table row as written: floats with 6 significant digits, other values as they are.

    >>> format_row([1, 2.0 / 3, "a"])
    [1, '0.666667', 'a']
    """
    return [f"{v:.6g}" if isinstance(v, float | np.floating) else v for v in row]


def as_written(values: np.ndarray) -> np.ndarray:
    """``values`` (floats) as a table written by :func:`write_table` or :class:`TableWriter`
    holds them, read back: rounded to 6 significant digits, so that a result computed from
    them is the same whether they come from memory or from the file.

    >>> as_written(np.array([1.23456789, np.nan, 2e-7 / 3])).tolist()
    [1.23457, nan, 6.66667e-08]
    """
    a = np.asarray(values, dtype=np.float64)
    flat = [float(f"{v:.6g}") for v in a.ravel().tolist()]
    return np.array(flat, dtype=np.float64).reshape(a.shape)


def read_table(path: str | Path, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read a CSV written by :func:`write_table` into float columns."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist")
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path} is not a readable CSV table ({exc})") from None
    if not rows:
        raise InputError(f"{path} is empty; expected a header row")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"{path} lacks column(s) {', '.join(missing)}; it has {', '.join(header)}")
    out: dict[str, list[float]] = {h: [] for h in header}
    for i, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise InputError(f"{path} line {i}: {len(row)} fields, header has {len(header)}")
        for h, v in zip(header, row, strict=True):
            try:
                out[h].append(float(v))
            except ValueError:
                raise InputError(f"{path} line {i}: {h} = {v!r} is not a number") from None
    return {h: np.array(v, dtype=float) for h, v in out.items()}


def read_table_blocks(
    path: str | Path, columns: list[str], block_rows: int = RESUME_BLOCK_ROWS
) -> Iterator[np.ndarray]:
    """The rows of a table written by :class:`TableWriter` (header ``columns``), a block
    of at most ``block_rows`` rows at a time as a float array ``(k, len(columns))``: a
    table of any length read in the memory of a block.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "t.csv"
    >>> with TableWriter(p, ["frame", "a"]) as t:
    ...     t.append({"frame": np.arange(5), "a": np.arange(5) / 2})
    >>> [b[:, 1].tolist() for b in read_table_blocks(p, ["frame", "a"], 2)]
    [[0.0, 0.5], [1.0, 1.5], [2.0]]
    """
    path = Path(path)
    try:
        fh = open(path, newline="")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise InputError(f"cannot read {path} ({exc.strerror or exc})") from None
    with fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        if header != list(columns):
            raise InputError(
                f"{path} has columns {', '.join(header[:4])}"
                f"{', ...' if len(header) > 4 else ''}, not the {len(columns)} "
                "expected"
            )
        buf: list[list[float]] = []
        for i, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                if len(row) != len(header):
                    raise ValueError
                buf.append([float(v) for v in row])
            except ValueError:
                raise InputError(f"{path} line {i} is not {len(header)} numbers") from None
            if len(buf) == block_rows:
                yield np.array(buf, dtype=float)
                buf = []
        if buf:
            yield np.array(buf, dtype=float)


class TableWriter:
    """A CSV table written row block by row block, so that an interrupted run keeps
    what it did (each block is flushed to disk).

    The file is created (header row) on construction; :meth:`append` adds
    rows of the same columns.
    """

    def __init__(
        self,
        path: str | Path,
        columns: list[str],
        *,
        overwrite: bool = False,
        _append_rows: int | None = None,
    ):
        self.columns = list(columns)
        if _append_rows is not None:  # TableWriter.resume: the file holds that many rows
            self.path = Path(path)
            self._fh = open(self.path, "a", newline="")  # noqa: SIM115 - closed in close()
            self._writer = csv.writer(self._fh, lineterminator="\n")
            self.rows = _append_rows
            return
        self.path = check_writable(path, overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "w", newline="")  # noqa: SIM115 - closed in close()
        self._writer = csv.writer(self._fh, lineterminator="\n")
        self._writer.writerow(self.columns)
        self._fh.flush()
        self.rows = 0

    @classmethod
    def resume(
        cls,
        path: str | Path,
        columns: list[str],
        rows: int,
        sink: Callable[[np.ndarray], None] | None = None,
    ) -> tuple[TableWriter, np.ndarray]:
        """Continue a table an interrupted run wrote: keep its first ``rows`` rows, drop
        what follows them (rows written after the run last recorded its progress, or a
        line cut short), and append after them.

        Refuses (:class:`InputError`, the file unchanged) when the header is not
        ``columns`` or fewer than ``rows`` complete numeric rows are there. Returns
        the writer and the kept rows' values, shape ``(rows, len(columns))``; with a
        ``sink``, the values are handed to it instead, in order, a block of at most
        :data:`RESUME_BLOCK_ROWS` rows (shape ``(k, len(columns))``) at a time, and
        the array returned is empty: memory is a block, not the table (an exception
        the sink raises stops the resume, the file unchanged).
        Whatever follows the kept rows is dropped by writing the kept part to a
        new file and moving it into place, so an interruption here loses nothing.

        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "t.csv"
        >>> with TableWriter(p, ["frame", "a"]) as t:
        ...     t.append({"frame": np.arange(3), "a": np.array([0.5, 1.5, 2.5])})
        >>> with open(p, "a") as fh:
        ...     _ = fh.write("3,3.")        # a line cut short
        >>> w, kept = TableWriter.resume(p, ["frame", "a"], 2)
        >>> w.append({"frame": np.array([2]), "a": np.array([9.0])}); w.close()
        >>> kept.tolist(), p.read_text().splitlines()[1:]
        ([[0.0, 0.5], [1.0, 1.5]], ['0,0.5', '1,1.5', '2,9'])
        """
        path = Path(path)
        columns = list(columns)
        block = rows if sink is None else min(rows, RESUME_BLOCK_ROWS)
        values = np.empty((block, len(columns)))
        end = None  # byte offset after the kept rows
        try:
            with open(path, "rb") as fh:
                header = fh.readline()
                got = [h.strip() for h in header.decode("utf-8", "replace").strip().split(",")]
                if not header.endswith(b"\n") or got != columns:
                    raise InputError(
                        f"{path} has columns {', '.join(got[:4])}{', ...' if len(got) > 4 else ''}"
                        f", not the {len(columns)} columns of this run"
                    )
                for i in range(rows):
                    line = fh.readline()
                    fields = line.decode("utf-8", "replace").strip().split(",")
                    if not line.endswith(b"\n") or len(fields) != len(columns):
                        raise InputError(
                            f"{path} holds {i} complete rows, not the {rows} the run recorded"
                        )
                    try:
                        values[i % block] = [float(v) for v in fields]
                    except ValueError:
                        raise InputError(f"{path} line {i + 2} is not numbers") from None
                    if sink is not None and (i + 1) % block == 0:
                        sink(values.copy())
                if sink is not None and rows % max(block, 1):
                    sink(values[: rows % block].copy())
                end = fh.tell()
                more = fh.read(1) != b""
        except OSError as exc:
            raise InputError(f"cannot read {path} ({exc.strerror or exc})") from None
        if more:

            def keep(tmp: str) -> None:  # the rows up to ``end``, copied a block at a time
                with open(path, "rb") as src, open(tmp, "wb") as dst:
                    left = end
                    while left > 0:
                        block = src.read(min(left, 1 << 20))
                        if not block:
                            break
                        dst.write(block)
                        left -= len(block)
                    dst.flush()
                    os.fsync(dst.fileno())

            write_atomically(path, keep)
        kept = values if sink is None else np.empty((0, len(columns)))
        return cls(path, columns, _append_rows=rows), kept

    def append(self, columns: dict[str, np.ndarray]) -> None:
        arrs = [np.asarray(columns[c]) for c in self.columns]
        for row in zip(*arrs, strict=True):
            self._writer.writerow(format_row(row))
            self.rows += 1
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> TableWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
