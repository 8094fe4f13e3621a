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
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import percentile_filter

from ..errors import InputError

__all__ = ["dff", "running_baseline", "DFF_WINDOW_S", "DFF_PERCENTILE"]

#: Default window of the running baseline (s).
DFF_WINDOW_S = 30.0
#: Default percentile of the running baseline.
DFF_PERCENTILE = 8.0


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
    if not (frame_rate_hz > 0 and window_s > 0 and 0 <= percentile <= 100):
        raise InputError("need frame_rate_hz > 0, window_s > 0 and 0 <= percentile <= 100")
    n = x.shape[0]
    if n == 0:
        return x.copy()
    size = int(round(window_s * frame_rate_hz)) | 1  # odd, centred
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
