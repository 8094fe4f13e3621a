"""Spike inference: each trace deconvolved under a first-order autoregressive model of the
calcium indicator, by pooling adjacent violators (OASIS, Friedrich, Zhou & Paninski 2017,
"Fast online deconvolution of calcium imaging data", PLoS Comput Biol 13:e1005423).

The model
---------
A trace ``y_t`` (detected photons per frame, frames ``t = 0 .. T-1``) is a
constant baseline ``b``, the indicator's signal ``c_t`` and noise::

    y_t = b + c_t + noise_t,      c_t = g c_{t-1} + s_t,      s_t >= 0,

``g = exp(-1 / (decay_s * frame_rate_hz))`` the fraction of the signal left one
frame later and ``s_t`` the signal's jump in frame ``t``: the spikes, in the
trace's units (photons per frame; a spike of the simulator adds
``brightness * dff_per_spike`` at the kernel's peak). ``c_0 >= 0`` is the signal
carried in from before the recording, not a spike (``s_0 = 0``), so a recording
that starts during a transient does not begin with a false spike.

The objective
-------------
:func:`deconvolve` solves, over ``c`` (and ``b`` unless it is given)::

    minimize    1/2 sum_t w_t (y_t - b - c_t)^2  +  lam sum_{t>=1} s_t
    subject to  s_t = c_t - g c_{t-1} >= 0                                (t >= 1),
                s_t = 0  or  s_t >= max(s_min, s_min_fraction g c_{t-1}),
                c_0 >= 0,

``w_t = 1`` for a finite frame and ``0`` for a NaN one (a frame that could not
be used carries no data: the model runs through it and its spike is NaN).

* ``s_min = s_min_fraction = 0``: the convex problem (OASIS's L1 form), solved
  exactly in O(T). The frames are grouped into pools, each one jump followed
  by a pure decay ``c_{start+k} = v g^k``; a pool's value ``v`` minimizes the
  pool's own terms, ``v = sum_k g^k (w_t (y_t - b) - lam k_t) / sum_k w_t
  g^(2k)`` (``k_t`` the weight of ``c_t`` in ``sum s_t``: ``1 - g``, ``-g`` at
  ``t = 0``, ``1`` at the end), and a pool whose value breaks the constraint
  against the pool before it is merged into it, backwards until none does.
* ``s_min > 0`` or ``s_min_fraction > 0``: a least spike size, absolute or
  relative to the decaying signal the spike lands on (a jump below it is noise
  or model error in the decay, not a spike). The problem is no longer convex;
  the same pooling with the larger bound is OASIS's greedy "thresholded"
  solution (``s_min_fraction`` is ours).
* ``b`` (not given): alternating ``c`` for a fixed ``b`` with the ``b`` that
  minimizes the squared error for that ``c`` (the weighted mean of ``y - c``),
  from the trace's 10th percentile, until ``b`` moves by less than
  ``1e-3 sigma``.

``c`` is rebuilt from ``s`` by the recursion ``c_t = g c_{t-1} + s_t``, so that
``c[t] >= g * c[t-1]`` holds exactly in floating point.

Defaults, and why
-----------------
Measured on 150 s synthetic traces, AR(1) ones and the simulator's indicator
(``benchmarks/bench_spikes.py``; the tables are in ``docs/traces.md``).

* ``decay_s``: the simulator's GCaMP6f-like decay, :data:`DECAY_S` = 0.4 s
  (``Activity.tau_decay_s``, :mod:`lfmloc.forward.activity`), so that inference
  and simulation use one indicator; ``decay_s="estimate"`` fits it to the
  trace's autocovariance instead (:func:`estimate_decay_s`; 0.43 +- 0.1 s on
  150 s of 1 spike/s).
* ``sigma``, the noise's standard deviation per frame (:func:`noise_level`): the
  median absolute deviation of the AR(1) innovations ``y_t - g y_{t-1}``,
  which are the noise (``sigma sqrt(1 + g^2)``) except in the few frames with a
  spike. The power-spectrum estimate of OASIS and CaImAn (``method="psd"``)
  counts the power of the spikes' steps at high frequencies as noise: on AR(1)
  traces it was 1.7 times the true noise at a spike-to-noise ratio of 10 and 4
  times at 30, the innovations 1.07 times.
* ``s_min = S_MIN_PER_SIGMA * sigma`` = 1.5 sigma and ``s_min_fraction =``
  :data:`S_MIN_FRACTION` = 0.3: the sparsity. Of 1.25, 1.5, 1.75 and 2 sigma,
  1.25 and 1.5 tied for the best spike-detection F1 averaged over
  spike-to-noise ratios 3 to 30 and 1 and 3 spikes/s (0.942), and 1.5 makes a
  quarter of the false spikes from pure noise (0.28 per 1000 frames, against
  1.18); 2 sigma loses spikes at a ratio of 3. The relative bound is for
  strong cells: the indicator is not one exponential (it rises over a frame and
  its decay starts slower), so after a spike the AR(1) model leaves jumps of 5
  to 15 % of it for a few frames, far above ``s_min`` at high ratios; 0.3 raised
  the mean F1 from 0.917 to 0.942 (0.87 to 0.97 on the indicator at a ratio of
  30) and changed nothing at low ratios, where ``s_min`` is the larger bound.
* ``lam = 0``: with the least spike size setting the sparsity, an L1 weight of
  0.5 to 2 sigma on top lowered the mean F1 (0.930 to 0.899), and an L1 weight
  alone (``s_min = 0``) left tens to hundreds of false spikes per 1000 frames of
  noise. ``lam`` stays for the convex form.

Every default is proportional to ``sigma`` or follows the data, so scaling a
trace by ``k > 0`` scales ``c``, ``s``, ``b``, ``sigma`` and ``s_min`` by ``k``.

Limits: one exponential decay (AR(1)); the indicator's rise (50 ms for GCaMP6f,
a frame at 20 Hz) is not modelled, so a spike is often split over two or three
consecutive frames (:func:`score_spikes` counts a run of frames as one event);
a constant baseline (bleaching or a drifting background are read as slow
signal); linear in the number of spikes (no saturation); a spike that lands on
a transient more than 3 times its own size is not told from the transient.
``s`` is the model's jumps in photons, not a count of spikes and not a spike
sorter's ground truth. Speed: pure Python pooling, about 1e5 frames a second
per cell (OASIS's Cython is about 4 times faster).

>>> import numpy as np
>>> from scipy.signal import lfilter
>>> rng = np.random.default_rng(1)
>>> jumps = np.zeros(400); jumps[[50, 120, 300]] = 10.0
>>> y = 100 + lfilter([1], [1, -np.exp(-1 / (0.4 * 20.0))], jumps) + rng.normal(0, 1, 400)
>>> est = deconvolve(y, 20.0)
>>> [int(t) for t in np.flatnonzero(est.s > 0)], np.round(est.s[est.s > 0], 1), round(est.b)
([50, 120, 300], array([10. ,  9.8,  9.9]), 100)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

from ..errors import InputError
from ..forward.activity import Activity
from .table import trace_rows

__all__ = [
    "SpikeEstimate",
    "deconvolve",
    "infer_spikes",
    "noise_level",
    "estimate_decay_s",
    "score_spikes",
    "write_spikes",
    "parse_decay",
    "DECAY_S",
    "S_MIN_PER_SIGMA",
    "S_MIN_FRACTION",
    "MIN_FRAMES",
]

#: Default decay time constant (s): the simulator's GCaMP6f-like indicator.
DECAY_S: float = Activity.tau_decay_s
#: Default least spike size, in units of the noise level ``sigma``.
S_MIN_PER_SIGMA: float = 1.5
#: Default least spike size as a fraction of the (decayed) signal it lands on.
S_MIN_FRACTION: float = 0.3
#: Fewest finite frames a trace needs for its noise level and spikes.
MIN_FRAMES: int = 8


@dataclass(frozen=True)
class SpikeEstimate:
    """One trace deconvolved (:func:`deconvolve`).

    Attributes
    ----------
    c : ndarray, shape (n_frames,)
        The denoised signal above the baseline (the trace's units);
        ``c[t] >= g * c[t-1]``; NaN before the first finite frame.
    s : ndarray, shape (n_frames,)
        The spikes ``c[t] - g * c[t-1]`` (the trace's units): 0, or at least
        ``max(s_min, s_min_fraction * g * c[t-1])``; 0 at the first finite frame
        (the signal carried in is ``c`` there); NaN where the trace is NaN.
    b : float
        The baseline (the trace's units).
    g : float
        The AR(1) coefficient, ``exp(-1 / (decay_s * frame_rate_hz))``.
    sigma : float
        The noise level used (the trace's units, per frame).
    lam : float
        The L1 weight used (the trace's units).
    s_min : float
        The least spike size used (the trace's units).
    s_min_fraction : float
        The least spike size used, as a fraction of the signal it lands on.
    decay_s : float
        The decay time constant used (s).
    """

    c: np.ndarray
    s: np.ndarray
    b: float
    g: float
    sigma: float
    lam: float
    s_min: float
    s_min_fraction: float
    decay_s: float

    def info(self) -> dict:
        """The settings and the count of frames with a spike, as plain numbers (for JSON)."""
        return {
            "decay_s": self.decay_s,
            "g": self.g,
            "b": self.b,
            "sigma": self.sigma,
            "lam": self.lam,
            "s_min": self.s_min,
            "s_min_fraction": self.s_min_fraction,
            "spike_frames": int(np.sum(self.s > 0)),
        }


def _one_trace(trace) -> np.ndarray:
    y = np.asarray(trace, dtype=float)
    if y.ndim != 1:
        raise InputError(f"the trace has shape {y.shape}; give one trace of shape (n_frames,)")
    return y


def _check_rate(frame_rate_hz: float) -> None:
    if not (math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
        raise InputError(f"frame_rate_hz = {frame_rate_hz}; give frames per second, > 0")


def noise_level(trace: np.ndarray, g: float, method: str = "innovations") -> float:
    """The standard deviation (per frame, the trace's units) of the white noise in a trace.

    ``method="innovations"`` (the default): the innovations ``e_t = y_t - g y_{t-1}``
    are ``s_t + n_t - g n_{t-1}``, the noise's ``n`` with standard deviation
    ``sigma sqrt(1 + g^2)`` except in the frames with a spike; their median
    absolute deviation (divided by 0.6745, a Gaussian's) is robust to those few.
    Pairs of frames with a NaN are left out.

    ``method="psd"`` (OASIS's and CaImAn's estimate, for comparison): the median
    over 0.25 to 0.5 cycles per frame of the periodogram ``|FFT(y - mean)|^2 / T``
    over ``ln 2`` (white noise's periodogram is exponential with mean ``sigma^2``
    at every frequency); the finite frames taken as consecutive. It counts the
    power of the spikes' steps at those frequencies as noise.

    Parameters
    ----------
    trace : ndarray, shape (n_frames,)
    g : float
        The AR(1) coefficient (unused by ``"psd"``).
    method : {"innovations", "psd"}

    Returns
    -------
    float
        NaN with fewer than :data:`MIN_FRAMES` usable frames.

    >>> import numpy as np
    >>> y = np.random.default_rng(1).normal(5.0, 2.0, 4000)
    >>> round(noise_level(y, 0.9), 1), round(noise_level(y, 0.9, "psd"), 1)
    (2.0, 1.9)
    """
    y = _one_trace(trace)
    if method == "innovations":
        e = y[1:] - g * y[:-1]
        e = e[np.isfinite(e)]
        if len(e) < MIN_FRAMES:
            return math.nan
        mad = float(np.median(np.abs(e - np.median(e))))
        return mad / 0.6744897501960817 / math.sqrt(1.0 + g * g)
    if method == "psd":
        y = y[np.isfinite(y)]
        if len(y) < MIN_FRAMES:
            return math.nan
        p = np.abs(np.fft.rfft(y - y.mean())) ** 2 / len(y)
        f = np.fft.rfftfreq(len(y))
        high = p[(f >= 0.25) & (f < 0.5)]  # Nyquist (real: twice the variance) left out
        return math.sqrt(float(np.median(high)) / math.log(2.0))
    raise InputError(f"noise method {method!r}: give 'innovations' or 'psd'")


def estimate_decay_s(trace: np.ndarray, frame_rate_hz: float) -> float:
    """The decay time constant (s) of a trace's signal, from its autocovariance.

    For ``y = b + c + noise``, ``c`` AR(1) driven by sparse spikes and white
    noise, the autocovariance at lag ``k >= 1`` is ``A g^k`` (the noise adds to
    lag 0 only). ``g`` is the least-squares fit of ``A g^k`` to lags 1 to ``K``
    (``K`` the last lag before the autocovariance falls below a tenth of lag
    1's, at least 2, at most 100) over ``g`` = 0.010, 0.011, ..., 0.999; the
    decay is ``-1 / (frame_rate_hz ln g)``. Its error is that of a sample
    autocovariance of a few hundred transients: about 25 % on 150 s at 1
    spike/s. NaN frames are left out (the finite ones taken as consecutive).

    Parameters
    ----------
    trace : ndarray, shape (n_frames,)
    frame_rate_hz : float
        Frames per second.

    Returns
    -------
    float
        Seconds; NaN with fewer than 16 finite frames or no positive
        autocovariance at lag 1.

    >>> import numpy as np
    >>> from scipy.signal import lfilter
    >>> rng = np.random.default_rng(2)
    >>> jumps = (rng.random(20000) < 0.05) * 5.0
    >>> y = lfilter([1], [1, -np.exp(-1 / 8)], jumps) + rng.normal(0, 1, 20000)
    >>> round(estimate_decay_s(y, 20.0), 1)
    0.4
    """
    _check_rate(frame_rate_hz)
    y = _one_trace(trace)
    y = y[np.isfinite(y)]
    n = len(y)
    if n < 16:
        return math.nan
    x = y - y.mean()
    kmax = min(100, n // 4)
    acov = np.fft.irfft(np.abs(np.fft.rfft(x, 2 * n)) ** 2)[: kmax + 1] / n
    if not acov[1] > 0:
        return math.nan
    below = np.flatnonzero(acov[1:] < 0.1 * acov[1])
    k_end = max(2, int(below[0]) if len(below) else kmax)
    lags = np.arange(1, k_end + 1)
    a = acov[1 : k_end + 1]
    grid = np.arange(10, 1000) / 1000.0
    basis = grid[:, None] ** lags[None, :]
    amp = (basis @ a) / np.sum(basis**2, axis=1)
    err = np.sum((a[None, :] - amp[:, None] * basis) ** 2, axis=1)
    return -1.0 / (frame_rate_hz * math.log(float(grid[np.argmin(err)])))


def _pools(y: np.ndarray, w: np.ndarray, g: float, lam: float, s_min: float, fraction: float):
    """Pool adjacent violators over ``y`` (the trace minus its baseline; ``w[0] > 0``):
    the pools' starts, lengths and values."""
    n = len(y)
    k = np.full(n, 1.0 - g)  # lam sum_{t>=1} s_t = lam sum_t k_t c_t
    k[0] = -g
    k[-1] = 1.0
    if n == 1:
        k[0] = 0.0
    a = (w * y - lam * k).tolist()
    wl = w.tolist()
    gk = (g ** np.arange(n + 1)).tolist()
    g2k = (g ** (2.0 * np.arange(n + 1))).tolist()
    # each pool: start, length, numerator sum_k g^k a_t and denominator sum_k w_t g^2k
    start: list[int] = []
    length: list[int] = []
    num: list[float] = []
    den: list[float] = []
    for t in range(n):
        start.append(t)
        length.append(1)
        num.append(a[t])
        den.append(wl[t])
        while len(start) > 1:
            j = len(start) - 1
            i = j - 1
            if den[j] > 0:  # a pool of NaN frames alone has no value: merged
                vi = num[i] / den[i]
                if i == 0 and vi < 0:
                    vi = 0.0  # c_0 >= 0
                prev = gk[length[i]] * vi
                if num[j] / den[j] >= prev + max(s_min, fraction * prev):
                    break
            li = length[i]
            num[i] += gk[li] * num[j]
            den[i] += g2k[li] * den[j]
            length[i] = li + length[j]
            del start[j], length[j], num[j], den[j]
    v = np.array(num) / np.array(den)
    v[0] = max(v[0], 0.0)
    return np.array(start, dtype=int), np.array(length, dtype=int), v


def _solve(y: np.ndarray, w: np.ndarray, g: float, lam: float, s_min: float, fraction: float):
    """``(c, s)`` of the pooled solution, ``s[0] = 0`` and ``c`` rebuilt from ``s``."""
    starts, lengths, v = _pools(y, w, g, lam, s_min, fraction)
    x = np.zeros(len(y))
    x[starts[1:]] = np.maximum(v[1:] - (g ** lengths[:-1]) * v[:-1], 0.0)
    s = x.copy()
    x[0] = v[0]
    return lfilter([1.0], [1.0, -g], x), s


def parse_decay(text: str) -> float | str:
    """A decay time constant in seconds (> 0) or ``"estimate"`` from text; a one-line
    :class:`~lfmloc.errors.InputError` for anything else.

    >>> parse_decay("Estimate"), parse_decay("0.4")
    ('estimate', 0.4)
    """
    if text.strip().lower() == "estimate":
        return "estimate"
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{text!r} is not a decay time in seconds nor 'estimate'") from None
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{text!r}: the decay time must be > 0 seconds")
    return v


def deconvolve(
    trace: np.ndarray,
    frame_rate_hz: float,
    decay_s: float | str | None = None,
    *,
    sigma: float | None = None,
    s_min: float | None = None,
    lam: float = 0.0,
    baseline: float | None = None,
    s_min_fraction: float | None = None,
    iterations: int = 20,
) -> SpikeEstimate:
    """The denoised signal and the spikes of one trace under the AR(1) model (see the module).

    Parameters
    ----------
    trace : ndarray, shape (n_frames,)
        Photons per frame (or any units: the outputs are in the same); NaN
        frames carry no data (weight 0) and get a NaN spike.
    frame_rate_hz : float
        Frames per second.
    decay_s : float, "estimate" or None
        The indicator's decay time constant (s); None: :data:`DECAY_S` (0.4 s,
        the simulator's GCaMP6f-like indicator); "estimate":
        :func:`estimate_decay_s` of the trace (:data:`DECAY_S` where it fails).
    sigma : float, optional
        The noise level (trace units, per frame); default :func:`noise_level`.
    s_min : float, optional
        The least spike size (trace units); default ``S_MIN_PER_SIGMA * sigma``
        (1.5 sigma).
    s_min_fraction : float, optional
        The least spike size as a fraction of the decayed signal it lands on;
        default :data:`S_MIN_FRACTION` (0.3). A spike must exceed both bounds.
    lam : float
        The L1 weight (trace units); default 0 (the sparsity is ``s_min``'s).
    baseline : float, optional
        The baseline ``b`` (trace units); default estimated with ``c``.
    iterations : int
        Most alternations of ``c`` and ``b``.

    Returns
    -------
    SpikeEstimate

    Raises
    ------
    InputError
        Fewer than :data:`MIN_FRAMES` finite frames, or a setting out of range.

    >>> import numpy as np
    >>> y = 5.0 + np.r_[np.zeros(20), 8.0 * 0.9 ** np.arange(40)]  # a jump of 8 at frame 20
    >>> est = deconvolve(y, 20.0, -1 / (20.0 * np.log(0.9)), sigma=0.5)
    >>> int(np.argmax(est.s)), round(float(est.s.max()), 6), round(est.b, 6), est.s_min
    (20, 8.0, 5.0, 0.75)
    """
    y = _one_trace(trace)
    _check_rate(frame_rate_hz)
    ok = np.isfinite(y)
    n_ok = int(ok.sum())
    if n_ok < MIN_FRAMES:
        raise InputError(
            f"the trace has {n_ok} finite frames; spike inference needs at least {MIN_FRAMES}"
        )
    if decay_s is None:
        decay_s = DECAY_S
    elif isinstance(decay_s, str):
        if decay_s != "estimate":
            raise InputError(f"decay_s = {decay_s!r}: give seconds, None or 'estimate'")
        decay_s = estimate_decay_s(y, frame_rate_hz)
        if not math.isfinite(decay_s):
            decay_s = DECAY_S
    decay_s = float(decay_s)
    if not (math.isfinite(decay_s) and decay_s > 0):
        raise InputError(f"decay_s = {decay_s}; give the indicator's decay time in seconds, > 0")
    g = math.exp(-1.0 / (decay_s * frame_rate_hz))
    if sigma is None:
        sigma = noise_level(y, g)
    sigma = float(sigma)
    s_min = S_MIN_PER_SIGMA * sigma if s_min is None else float(s_min)
    fraction = S_MIN_FRACTION if s_min_fraction is None else float(s_min_fraction)
    lam = float(lam)
    for name, v in (("sigma", sigma), ("s_min", s_min), ("s_min_fraction", fraction), ("lam", lam)):
        if not (math.isfinite(v) and v >= 0):
            raise InputError(f"{name} = {v}; it must be a finite number >= 0")
    first = int(np.argmax(ok))  # NaN frames before the first finite one are left out
    w = ok[first:].astype(float)
    yy = np.where(ok, y, 0.0)[first:]
    if baseline is None:
        b = float(np.percentile(y[ok], 10))
        for _ in range(iterations):
            c, s = _solve(yy - b, w, g, lam, s_min, fraction)
            b_new = float(np.sum(w * (yy - c)) / n_ok)
            moved = abs(b_new - b)
            b = b_new
            if moved <= 1e-3 * sigma:
                break
    else:
        b = float(baseline)
        if not math.isfinite(b):
            raise InputError(f"baseline = {b}; give a finite number or None")
    c, s = _solve(yy - b, w, g, lam, s_min, fraction)
    c_out = np.full(len(y), np.nan)
    s_out = np.full(len(y), np.nan)
    c_out[first:] = c
    s_out[first:] = np.where(w > 0, s, np.nan)
    return SpikeEstimate(
        c=c_out,
        s=s_out,
        b=b,
        g=g,
        sigma=sigma,
        lam=lam,
        s_min=s_min,
        s_min_fraction=fraction,
        decay_s=decay_s,
    )


def infer_spikes(
    traces: np.ndarray, frame_rate_hz: float, decay_s: float | str | None = None, **options
) -> tuple[np.ndarray, list[dict]]:
    """:func:`deconvolve` every column of ``traces``.

    Parameters
    ----------
    traces : ndarray, shape (n_frames, n_cells)
        Photons per frame (``traces.csv``'s columns); NaN rows for frames that
        could not be used.
    frame_rate_hz : float
        Frames per second.
    decay_s : float, "estimate" or None
        As for :func:`deconvolve`.
    **options
        :func:`deconvolve`'s keywords (``sigma``, ``s_min``, ``lam``, ...).

    Returns
    -------
    spikes : ndarray, shape (n_frames, n_cells)
        Each frame's spike (trace units, 0 where none); NaN where the trace is
        NaN and in every frame of a column that could not be deconvolved (all
        NaN, or fewer than :data:`MIN_FRAMES` finite frames).
    info : list of dict
        Per column, :meth:`SpikeEstimate.info`, or ``{"error": message}``.

    >>> import numpy as np
    >>> x = np.zeros((50, 2)); x[20:, 0] = 9.0 * 0.88 ** np.arange(30); x[:, 1] = np.nan
    >>> spikes, info = infer_spikes(x, 20.0, sigma=1.0)
    >>> int(np.nanargmax(spikes[:, 0])), bool(np.isnan(spikes[:, 1]).all()), "error" in info[1]
    (20, True, True)
    """
    x = np.asarray(traces, dtype=float)
    if x.ndim != 2:
        raise InputError(f"traces have shape {x.shape}; give an array (n_frames, n_cells)")
    out = np.full(x.shape, np.nan)
    info: list[dict] = []
    for j in range(x.shape[1]):
        try:
            est = deconvolve(x[:, j], frame_rate_hz, decay_s, **options)
        except InputError as exc:
            info.append({"error": str(exc)})
            continue
        out[:, j] = est.s
        info.append(est.info())
    return out, info


def _events(frames: np.ndarray) -> np.ndarray:
    """The first frame of every run of consecutive frames among ``frames``."""
    f = np.unique(frames)
    return f[np.r_[True, np.diff(f) > 1]] if len(f) else f


def score_spikes(true_frames: np.ndarray, s: np.ndarray, tolerance_frames: int = 1) -> dict:
    """Spike detection against known spike frames: recall, precision, F1 and timing.

    An event is a run of consecutive frames with a spike, timed at its first
    frame, on both sides: an AR(1) model often splits a spike over the
    indicator's rise, and that cannot be told from two spikes a frame apart.
    Events are matched one to one within ``tolerance_frames`` (greedily in
    time, which is a largest matching for windows of equal width).

    Parameters
    ----------
    true_frames : ndarray of int
        The frame of every true spike (``truth_spikes.csv``'s ``frame``: the
        first frame at or after the spike).
    s : ndarray, shape (n_frames,)
        Inferred spikes (NaN frames count as none).
    tolerance_frames : int
        Largest timing error of a match (frames).

    Returns
    -------
    dict
        ``true``, ``detected``, ``matched`` (counts of events), ``recall``,
        ``precision``, ``f1`` (NaN where undefined), ``timing_mean_frames`` and
        ``timing_rms_frames`` (detected minus true, over the matches).

    >>> import numpy as np
    >>> s = np.zeros(30); s[[5, 6, 15, 25]] = 1.0   # events at 5, 15 and 25
    >>> r = score_spikes(np.array([5, 16, 17]), s)  # true events at 5 and 16
    >>> r["matched"], r["detected"], round(r["f1"], 3), r["timing_mean_frames"]
    (2, 3, 0.8, -0.5)
    """
    t = _events(np.asarray(true_frames, dtype=int))
    d = _events(np.flatnonzero(np.nan_to_num(np.asarray(s, dtype=float)) > 0))
    errs = []
    j = 0
    for tt in t:  # each true event takes the earliest free detection in its window
        while j < len(d) and d[j] < tt - tolerance_frames:
            j += 1
        if j < len(d) and d[j] <= tt + tolerance_frames:
            errs.append(int(d[j] - tt))
            j += 1
    m = len(errs)
    recall = m / len(t) if len(t) else math.nan
    precision = m / len(d) if len(d) else math.nan
    f1 = 2 * m / (len(t) + len(d)) if len(t) + len(d) else math.nan
    e = np.array(errs, dtype=float)
    return {
        "true": len(t),
        "detected": len(d),
        "matched": m,
        "recall": recall,
        "precision": precision,
        "f1": f1,
        "timing_mean_frames": float(e.mean()) if m else math.nan,
        "timing_rms_frames": float(np.sqrt(np.mean(e**2))) if m else math.nan,
    }


def write_spikes(
    path: str | Path,
    traces: np.ndarray,
    frame_rate_hz: float,
    decay_s: float | str | None,
    ids: np.ndarray,
    *,
    overwrite: bool = False,
    out: np.ndarray | None = None,
    block_cells: int = 16,
) -> dict:
    """``lfmloc traces --spikes``: :func:`infer_spikes` of ``traces`` written as ``spikes.csv``.

    The table has ``traces.csv``'s layout: ``frame``, then ``cell_<id>``, each
    value the frame's spike in photons (0 where none, NaN in a frame that
    failed). Returns the record for ``traces.json``: the method, the defaults,
    the time taken and, per cell, its ``id``, ``decay_s``, ``g``, ``b``,
    ``sigma``, ``lam``, ``s_min`` and ``spike_frames`` (or ``error``).

    The cells are deconvolved ``block_cells`` at a time (each independently, so
    the result does not depend on it), the spikes put into ``out`` (an array of
    ``traces``' shape, e.g. memory-mapped) when it is given: with a memory-mapped
    ``traces`` too, memory is a block of cells, not the table.
    """
    from .. import io as lio

    t0 = time.perf_counter()
    spikes = np.full(np.shape(traces), np.nan) if out is None else out
    info: list[dict] = []
    for j in range(0, spikes.shape[1], max(1, block_cells)):
        block = np.asarray(traces[:, j : j + block_cells], dtype=float)
        s_j, info_j = infer_spikes(block, frame_rate_hz, decay_s)
        spikes[:, j : j + block_cells] = s_j
        info += info_j
    lio.write_table(path, trace_rows(0, spikes, ids), overwrite=overwrite)
    return {
        "method": "AR(1) deconvolution (OASIS), lfmloc.traces.spikes",
        "decay_s": "estimate" if decay_s == "estimate" else float(decay_s or DECAY_S),
        "s_min_per_sigma": S_MIN_PER_SIGMA,
        "s_min_fraction": S_MIN_FRACTION,
        "lam": 0.0,
        "noise": "innovations",
        "time_s": round(time.perf_counter() - t0, 3),
        "cells": [{"id": int(i), **rec} for i, rec in zip(ids, info, strict=True)],
    }
