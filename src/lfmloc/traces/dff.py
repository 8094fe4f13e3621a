"""ΔF/F against a running baseline.

The baseline ``F0(t)`` of a trace is its running ``percentile`` over a window
of ``window_s`` seconds centred on ``t`` (:func:`scipy.ndimage.percentile_filter`,
the ends reflected, NaN frames filled from their neighbours for the filter and
left NaN in the output). A low percentile follows the cell's resting
fluorescence between transients and the slow drifts (bleaching, a drifting
background) that a constant baseline would read as activity. Defaults: the 8th
percentile over 30 s, a common choice for GCaMP recordings of sparsely firing
cells (a cell spends most of any 30 s window at rest); lower the window when the
baseline drifts faster, raise the percentile for cells active most of the time.
A recording shorter than the window gets its percentile over the whole length.

:class:`RunningDff` computes the same numbers from traces that arrive a block of
frames at a time (``lfmloc traces`` writes ``dff.csv`` as chunks finish): the
baseline at frame ``t`` needs the frames ``t - W/2 .. t + W/2`` of a window of ``W``
frames, so the ΔF/F of a frame comes out about ``W/2`` frames after the frame
itself, and only the last ``W`` frames (plus a block) are held, whatever the
recording's length.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.ndimage import percentile_filter

from ..errors import InputError

__all__ = ["dff", "running_baseline", "RunningDff", "DFF_WINDOW_S", "DFF_PERCENTILE"]

#: Default window of the running baseline (s).
DFF_WINDOW_S = 30.0
#: Default percentile of the running baseline.
DFF_PERCENTILE = 8.0
#: Fewest frames :class:`RunningDff` computes together (or the window, if longer): each block
#: also filters the window's frames on either side of it, so a block much shorter than the
#: window would filter every frame many times.
DFF_BLOCK_FRAMES = 256


def _window_frames(frame_rate_hz: float, window_s: float, percentile: float) -> int:
    """The baseline's window in frames (odd, centred); a one-line error for bad settings."""
    if not (frame_rate_hz > 0 and window_s > 0 and 0 <= percentile <= 100):
        raise InputError("need frame_rate_hz > 0, window_s > 0 and 0 <= percentile <= 100")
    return int(round(window_s * frame_rate_hz)) | 1


def running_baseline(
    traces: np.ndarray,
    frame_rate_hz: float,
    *,
    window_s: float = DFF_WINDOW_S,
    percentile: float = DFF_PERCENTILE,
) -> np.ndarray:
    """The running low percentile of each column of ``traces`` (n_frames, n_cells).

    >>> import numpy as np
    >>> t = np.ones((50, 1)); t[20:23] = 3.0
    >>> float(running_baseline(t, 10.0, window_s=2.0)[21, 0])
    1.0
    """
    x = np.asarray(traces, dtype=float)
    if x.ndim != 2:
        raise InputError(f"traces have shape {x.shape}; expected (n_frames, n_cells)")
    size = _window_frames(frame_rate_hz, window_s, percentile)
    n = x.shape[0]
    if n == 0:
        return x.copy()
    filled = x.copy()
    for j in range(x.shape[1]):
        col = filled[:, j]
        bad = ~np.isfinite(col)
        if bad.all():
            continue
        if bad.any():
            idx = np.arange(n)
            col[bad] = np.interp(idx[bad], idx[~bad], col[~bad])
    if size >= n:
        base = np.nanpercentile(filled, percentile, axis=0, keepdims=True)
        return np.broadcast_to(base, x.shape).copy()
    return percentile_filter(filled, percentile, size=(size, 1), mode="reflect")


def dff(
    traces: np.ndarray,
    frame_rate_hz: float,
    *,
    window_s: float = DFF_WINDOW_S,
    percentile: float = DFF_PERCENTILE,
) -> np.ndarray:
    """``(F - F0) / F0`` of each trace with :func:`running_baseline`'s ``F0``; NaN where the
    trace is NaN or its baseline is not positive.

    Parameters
    ----------
    traces : ndarray, shape (n_frames, n_cells)
        Detected photons per frame.
    frame_rate_hz : float
        Frames per second (sets the window in frames).
    window_s, percentile : float
        The baseline's window (s) and percentile.

    Returns
    -------
    ndarray, shape (n_frames, n_cells)

    >>> import numpy as np
    >>> t = np.full((40, 1), 100.0); t[10] = 150.0; t[30] = np.nan
    >>> d = dff(t, 20.0, window_s=1.0)
    >>> float(d[10, 0]), float(d[0, 0]), bool(np.isnan(d[30, 0]))
    (0.5, 0.0, True)
    """
    x = np.asarray(traces, dtype=float)
    base = running_baseline(x, frame_rate_hz, window_s=window_s, percentile=percentile)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (x - base) / base
    out[~(base > 0)] = np.nan
    return out


_NOT_FINITE = np.array([np.nan, np.nan, np.inf, -np.inf])


class RunningDff:
    """:func:`dff` of a recording whose traces arrive a block of frames at a time.

    Feed the frames in order with :meth:`push`, call :meth:`finish` after the
    last, and take the ΔF/F out with :meth:`pop` after each push (the work is
    done there, a block at a time, so that only a block is held): the
    same numbers as :func:`dff` of the whole array (the same NaN filling, the
    same order statistic of the same window, the ends reflected the same way;
    tested to be bit for bit equal).

    Parameters
    ----------
    n_frames, n_cells : int
        The recording's length (frames) and number of traces.
    frame_rate_hz, window_s, percentile : float
        As for :func:`dff` (Hz, s, percent).
    skip : int
        Frames whose ΔF/F is not wanted (a resumed run has written them): they are
        still pushed, for the baseline of the frames after them, but :meth:`pop`
        starts at frame ``skip`` and computes nothing before it.

    Notes
    -----
    Memory. The ΔF/F of frame ``t`` is ready once frame ``t + W // 2`` has been
    pushed (``W`` = the window in frames), and a NaN frame's filling (linear
    between the good frames on either side of it) once the next good frame
    has: the object holds the last ``W`` frames and those not yet ready, a few
    blocks of ``max(W, DFF_BLOCK_FRAMES)`` frames at most, however long the recording. A run
    of frames that are NaN in every cell (failed frames) is held as its length
    only. A recording of at most ``W`` frames has one baseline (the percentile
    over all of it), so it is held whole (at most ``W`` frames) until
    :meth:`finish`. The one case that is not bounded: a cell that is NaN for a
    long run of frames in which other cells are not (``lfmloc traces`` never
    writes that: a frame fails for every cell) holds those frames until the
    cell has a good frame again.

    >>> import numpy as np
    >>> t = np.full((40, 2), 100.0); t[10] = 150.0; t[30] = np.nan
    >>> r = RunningDff(40, 2, 20.0, window_s=1.0)
    >>> for s in range(0, 40, 7):
    ...     r.push(t[s:s + 7])
    >>> r.finish()
    >>> out = np.concatenate([block for _, block in r.pop()])
    >>> bool(np.array_equal(out, dff(t, 20.0, window_s=1.0), equal_nan=True))
    True
    """

    def __init__(
        self,
        n_frames: int,
        n_cells: int,
        frame_rate_hz: float,
        *,
        window_s: float = DFF_WINDOW_S,
        percentile: float = DFF_PERCENTILE,
        skip: int = 0,
    ):
        self.size = _window_frames(frame_rate_hz, window_s, percentile)
        if n_frames < 0 or n_cells < 0 or not 0 <= skip <= n_frames:
            raise InputError(
                f"need n_frames, n_cells >= 0 and 0 <= skip <= n_frames; got "
                f"{n_frames}, {n_cells}, {skip}"
            )
        self.n_frames, self.n_cells, self.skip = int(n_frames), int(n_cells), int(skip)
        self.frame_rate_hz, self.window_s, self.percentile = frame_rate_hz, window_s, percentile
        self.half = self.size // 2
        self.block = max(self.size, DFF_BLOCK_FRAMES)
        self.whole = self.size >= self.n_frames  # one baseline: dff() of all of it at the end
        self.pushed = 0  # frames received
        self.finished = False
        # stage 1, the NaN filling: frames [self._filled, self.pushed) as (start, rows) or
        # (start, count) for a run of rows NaN in every cell
        self._raw: list[tuple[int, np.ndarray | int]] = []
        self._filled = 0
        self._open = np.full(self.n_cells, -1, dtype=np.int64)  # start of a trailing NaN run
        self._last_i = np.full(self.n_cells, -1, dtype=np.int64)  # last good frame filled
        self._last_v = np.full(self.n_cells, np.nan)
        # stage 2, the baseline: filled and raw rows of frames [self._lo, self._filled)
        self._f = np.empty((0, self.n_cells))
        self._ok = np.empty((0, self.n_cells), np.int8)  # what the trace was where not finite
        self._lo = 0
        self._out = self.skip  # next frame pop() returns

    # ------------------------------------------------------------------ feeding
    def push(self, rows: np.ndarray) -> None:
        """The traces of the next ``len(rows)`` frames, shape (m, n_cells) (photons, or any
        unit: ΔF/F has none)."""
        x = np.array(rows, dtype=float, ndmin=2)
        if self.finished:
            raise InputError("RunningDff.push after finish()")
        if x.ndim != 2 or x.shape[1] != self.n_cells:
            raise InputError(f"rows have shape {x.shape}; expected (m, {self.n_cells})")
        if self.pushed + len(x) > self.n_frames:
            raise InputError(
                f"{self.pushed + len(x)} frames pushed into a RunningDff of {self.n_frames}"
            )
        if len(x) == 0:
            return
        start = self.pushed
        if self.whole:
            self._raw.append((start, x))
            self.pushed += len(x)
            return
        good = np.isfinite(x)
        dead = np.isnan(x).all(axis=1)  # rows NaN in every cell: kept as a count
        edges = np.flatnonzero(np.diff(dead.astype(np.int8))) + 1
        for a, b in zip(np.r_[0, edges], np.r_[edges, len(x)], strict=True):
            if dead[a]:
                if self._raw and isinstance(self._raw[-1][1], int):
                    s0, k = self._raw[-1]
                    self._raw[-1] = (s0, int(k + b - a))
                else:
                    self._raw.append((int(start + a), int(b - a)))
            else:
                self._raw.append((int(start + a), x[a:b]))
        # the trailing NaN run of each cell
        has = good.any(axis=0)
        last = len(x) - 1 - np.argmax(good[::-1], axis=0)
        ends_bad = has & (last < len(x) - 1)
        self._open = np.where(
            has,
            np.where(ends_bad, start + last + 1, -1),
            np.where(self._open >= 0, self._open, start),
        )
        self.pushed += len(x)

    def finish(self) -> None:
        """No more frames: every frame pushed becomes ready (all ``n_frames`` must be)."""
        if self.pushed != self.n_frames:
            raise InputError(f"RunningDff.finish after {self.pushed} of {self.n_frames} frames")
        self.finished = True

    # ------------------------------------------------------------------ output
    def pop(self) -> Iterator[tuple[int, np.ndarray]]:
        """``(first_frame, dff_rows)`` blocks of the frames that are ready, in frame order,
        each at most a few thousand rows (consume it: nothing is computed until then)."""
        if self.whole:
            if self.finished and self._raw:
                x = np.concatenate([r for _, r in self._raw])
                self._raw = []
                d = dff(x, self.frame_rate_hz, window_s=self.window_s, percentile=self.percentile)
                if self.skip < self.n_frames:
                    yield self.skip, d[self.skip :]
                self._out = self.n_frames
            return
        while True:  # a block of filled frames at a time, so that no more than that is held
            block = self._baseline_block()
            if block is not None:
                yield block
            elif not self._fill_block():
                return

    @property
    def ready(self) -> int:
        """Frames whose ΔF/F has been returned by :meth:`pop` (from ``skip`` on)."""
        return self._out

    @property
    def held_frames(self) -> int:
        """Rows of traces held now (the memory: this times ``n_cells`` floats and bytes,
        about; a run of frames NaN in every cell counts nothing)."""
        dense = sum(len(r) for _, r in self._raw if isinstance(r, np.ndarray))
        return dense + len(self._f)

    # ------------------------------------------------------------------ stage 1
    def _known(self) -> int:
        if self.finished:
            return self.n_frames
        open_ = self._open[self._open >= 0]
        return int(open_.min()) if open_.size else self.pushed

    def _fill_block(self) -> bool:
        """Fill the NaN of the next block of frames whose neighbours are known and hand the
        filled rows to stage 2; False when there is none."""
        known = self._known()
        if self._filled >= known:
            return False
        stop = min(known, self._filled + self.block)
        x = self._take(stop)
        f = x.copy()
        bad = ~np.isfinite(x)
        cols = np.flatnonzero(bad.any(axis=0))
        if cols.size:
            idx = np.arange(self._filled, stop)
            nxt_i, nxt_v = self._next_good(cols, stop)
            for k, j in enumerate(cols):
                ok = ~bad[:, j]
                xp, fp = idx[ok], x[ok, j]
                if self._last_i[j] >= 0:
                    xp, fp = np.r_[self._last_i[j], xp], np.r_[self._last_v[j], fp]
                if nxt_i[k] >= 0:
                    xp, fp = np.r_[xp, nxt_i[k]], np.r_[fp, nxt_v[k]]
                if xp.size:  # as running_baseline: linear between good frames
                    f[bad[:, j], j] = np.interp(idx[bad[:, j]], xp, fp)
        good = ~bad
        anyg = good.any(axis=0)
        lastk = len(x) - 1 - np.argmax(good[::-1], axis=0)
        self._last_i = np.where(anyg, self._filled + lastk, self._last_i)
        self._last_v = np.where(anyg, x[lastk, np.arange(self.n_cells)], self._last_v)
        self._add_filled(f, x)
        self._filled = stop
        return True

    def _take(self, stop: int) -> np.ndarray:
        """The raw rows of frames [self._filled, stop), removed from the held ones."""
        parts = []
        while self._raw and self._raw[0][0] < stop:
            s0, r = self._raw.pop(0)
            k = r if isinstance(r, int) else len(r)
            use = min(k, stop - s0)
            parts.append(np.full((use, self.n_cells), np.nan) if isinstance(r, int) else r[:use])
            if use < k:
                rest: np.ndarray | int = k - use if isinstance(r, int) else r[use:]
                self._raw.insert(0, (s0 + use, rest))
        return np.concatenate(parts) if parts else np.empty((0, self.n_cells))

    def _next_good(self, cols: np.ndarray, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """The first good frame at or after ``stop`` (and its value) of each cell in ``cols``
        among the held rows; -1 where there is none."""
        at = np.full(cols.size, -1, dtype=np.int64)
        val = np.full(cols.size, np.nan)
        for s0, r in self._raw:
            if isinstance(r, int):
                continue
            need = at < 0
            if not need.any():
                break
            g = np.isfinite(r[:, cols[need]])
            hit = g.any(axis=0)
            first = np.argmax(g, axis=0)
            sel = np.flatnonzero(need)[hit]
            at[sel] = s0 + first[hit]
            val[sel] = r[first[hit], cols[sel]]
        return at, val

    # ------------------------------------------------------------------ stage 2
    def _add_filled(self, f: np.ndarray, x: np.ndarray) -> None:
        start = self._filled
        keep = max(self._out - self.half, self._lo, start)  # older frames are not needed
        f, x = f[keep - start :], x[keep - start :]
        # the trace is the filled value where it is finite: keep only what it was elsewhere
        # (0 finite, 1 NaN, 2 +inf, 3 -inf), a byte, not another float
        ok = np.where(np.isfinite(x), 0, np.where(np.isnan(x), 1, np.where(x > 0, 2, 3)))
        ok = ok.astype(np.int8)
        if keep > self._lo + len(self._f):  # nothing held reaches this block
            self._f, self._ok, self._lo = f, ok, keep
        else:
            self._f = np.concatenate([self._f, f])
            self._ok = np.concatenate([self._ok, ok])

    def _baseline_block(self) -> tuple[int, np.ndarray] | None:
        """The next block of ΔF/F, or None when not enough frames are filled yet."""
        end = self._filled if self._filled >= self.n_frames else self._filled - self.half
        if end <= self._out or (end - self._out < self.block and self._filled < self.n_frames):
            return None
        end = min(end, self._out + self.block)
        a = max(0, self._out - self.half)  # the segment the windows of [out, end) lie in
        b = min(self.n_frames, end + self.half)
        seg = self._f[a - self._lo : b - self._lo]
        base = np.empty((end - self._out, self.n_cells))
        off = self._out - a
        finite = np.isfinite(seg).all(axis=0)
        for j in range(self.n_cells):
            if finite[j]:  # a 1-D filter: the same order statistic as dff()'s, much faster
                b_j = percentile_filter(seg[:, j], self.percentile, size=self.size, mode="reflect")
            else:  # a cell with no finite frame at all: dff()'s own 2-D filter, whose order
                # of NaN and infinities the 1-D one need not share
                b_j = percentile_filter(
                    seg[:, j : j + 1], self.percentile, size=(self.size, 1), mode="reflect"
                )[:, 0]
            base[:, j] = b_j[off : off + len(base)]
        rows = slice(self._out - self._lo, end - self._lo)
        code = self._ok[rows]
        x = np.where(code == 0, self._f[rows], _NOT_FINITE[code])  # the trace itself
        with np.errstate(invalid="ignore", divide="ignore"):
            out = (x - base) / base
        out[~(base > 0)] = np.nan
        start, self._out = self._out, end
        drop = max(0, self._out - self.half - self._lo)  # frames no window needs any more
        self._f, self._ok, self._lo = self._f[drop:], self._ok[drop:], self._lo + drop
        return start, out
