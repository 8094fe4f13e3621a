"""Neural activity over time: spikes, a calcium indicator's response, a slow background.

The temporal half of a simulated recording (``lfmloc simulate --frames N``);
the spatial half (each cell's light field, rendered once) is
:func:`lfmloc.forward.simulate.cell_footprints`, and :func:`recording_frame`
puts the two together frame by frame.

The model, per cell ``i`` with baseline brightness ``F0_i`` (detected photons
per frame, ``truth.csv``'s ``brightness``):

* spikes: a homogeneous Poisson process of rate ``spike_rate_hz`` over the
  recording's duration ``n_frames / frame_rate_hz`` (continuous spike times);
* the indicator: every spike adds ``dff_per_spike * h(t - t_spike)`` to the
  cell's ΔF/F, with the difference-of-exponentials kernel
  ``h(t) = (exp(-t / tau_decay_s) - exp(-t / tau_rise_s)) / peak`` (``h`` peaks
  at 1; :func:`indicator_kernel`), linear in the number of spikes (no
  saturation);
* the trace: ``F_i(t_n) = F0_i * (1 + ΔF/F_i(t_n))`` sampled at the frame times
  ``t_n = n / frame_rate_hz`` (an instantaneous exposure).

Defaults are GCaMP6f-like. Chen et al. 2013 (Nature 499:295-300, "Ultrasensitive
fluorescent proteins for imaging neuronal activity") measured GCaMP6f's
single-spike transients in mouse visual cortex at roughly 10-20 % ΔF/F, rising
within about 50 ms (spikes 50-75 ms apart are resolved as steps) and decaying
within a few hundred ms; spike-inference tools (OASIS, Suite2p) model GCaMP6f
with a decay time constant of 0.5-0.7 s in vivo (Suite2p's documented default
is 0.7 s). We take ``tau_rise_s = 0.05``, ``tau_decay_s = 0.4`` and
``dff_per_spike = 0.2``; change them for other indicators (GCaMP6s: a decay
of about 1.5-2 s).

>>> import numpy as np
>>> act = Activity(frame_rate_hz=20.0, spike_rate_hz=2.0)
>>> spikes = act.spike_times(3, 100, np.random.default_rng(0))
>>> dff = act.dff(spikes, 100)
>>> dff.shape, bool(dff.min() >= 0)
((100, 3), True)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..errors import InputError

__all__ = [
    "Activity",
    "indicator_kernel",
    "kernel_peak_time_s",
    "slow_background",
    "recording_frame",
]


def kernel_peak_time_s(tau_rise_s: float, tau_decay_s: float) -> float:
    """Time (s) at which ``exp(-t / tau_decay_s) - exp(-t / tau_rise_s)`` peaks.

    >>> round(kernel_peak_time_s(0.05, 0.4), 4)
    0.1188
    """
    if tau_rise_s == tau_decay_s:
        return tau_rise_s
    return (
        tau_rise_s * tau_decay_s / (tau_decay_s - tau_rise_s) * math.log(tau_decay_s / tau_rise_s)
    )


def indicator_kernel(t_s: np.ndarray, tau_rise_s: float, tau_decay_s: float) -> np.ndarray:
    """The indicator's response to one spike at ``t = 0``, peak 1, zero for ``t < 0``.

    Parameters
    ----------
    t_s : ndarray
        Times after the spike (s).
    tau_rise_s, tau_decay_s : float
        Rise and decay time constants (s), ``0 < tau_rise_s < tau_decay_s``.

    Returns
    -------
    ndarray, the shape of ``t_s``

    >>> import numpy as np
    >>> h = indicator_kernel(np.array([-0.1, 0.0, 0.1188, 2.0]), 0.05, 0.4)
    >>> [round(float(v), 3) for v in h]
    [0.0, 0.0, 1.0, 0.01]
    """
    if not 0 < tau_rise_s < tau_decay_s:
        raise InputError(
            f"indicator time constants: need 0 < rise ({tau_rise_s:g} s) < decay "
            f"({tau_decay_s:g} s)"
        )
    t = np.asarray(t_s, dtype=float)
    tp = kernel_peak_time_s(tau_rise_s, tau_decay_s)
    peak = math.exp(-tp / tau_decay_s) - math.exp(-tp / tau_rise_s)
    pos = np.clip(t, 0.0, None)
    h = (np.exp(-pos / tau_decay_s) - np.exp(-pos / tau_rise_s)) / peak
    return np.where(t > 0, h, 0.0)


@dataclass(frozen=True)
class Activity:
    """Spiking and indicator settings of a simulated recording.

    Parameters
    ----------
    frame_rate_hz : float
        Frames per second.
    spike_rate_hz : float
        Mean firing rate of every cell (Poisson), spikes per second.
    dff_per_spike : float
        ΔF/F of one spike at the kernel's peak.
    tau_rise_s, tau_decay_s : float
        The indicator's rise and decay time constants (s); GCaMP6f-like defaults
        (see the module docstring).
    """

    frame_rate_hz: float = 20.0
    spike_rate_hz: float = 1.0
    dff_per_spike: float = 0.2
    tau_rise_s: float = 0.05
    tau_decay_s: float = 0.4

    def __post_init__(self) -> None:
        for name in ("frame_rate_hz", "tau_rise_s", "tau_decay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"{name} = {v} must be > 0")
        for name in ("spike_rate_hz", "dff_per_spike"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{name} = {v} must be >= 0")
        if not self.tau_rise_s < self.tau_decay_s:
            raise InputError(
                f"tau_rise_s = {self.tau_rise_s:g} must be shorter than tau_decay_s = "
                f"{self.tau_decay_s:g}"
            )

    def frame_times_s(self, n_frames: int) -> np.ndarray:
        """``t_n = n / frame_rate_hz`` (s), shape (n_frames,)."""
        return np.arange(n_frames) / self.frame_rate_hz

    def spike_times(
        self, n_cells: int, n_frames: int, rng: np.random.Generator | int | None
    ) -> list[np.ndarray]:
        """Poisson spike times (s, sorted) of each cell over ``[0, n_frames / frame_rate_hz)``.

        The count of cell ``i`` is Poisson with mean ``spike_rate_hz * duration``
        and its times are uniform given the count.
        """
        rng = np.random.default_rng(rng)
        duration = n_frames / self.frame_rate_hz
        out = []
        for _ in range(n_cells):
            k = int(rng.poisson(self.spike_rate_hz * duration))
            out.append(np.sort(rng.uniform(0.0, duration, size=k)))
        return out

    def dff(self, spikes: list[np.ndarray], n_frames: int) -> np.ndarray:
        """ΔF/F of each cell at the frame times, shape (n_frames, n_cells).

        The exact sum of the kernels of every spike (no binning of spike times).
        """
        t = self.frame_times_s(n_frames)
        out = np.zeros((n_frames, len(spikes)))
        reach = 12.0 * self.tau_decay_s  # the kernel is below 1e-5 of its peak beyond
        for i, s in enumerate(spikes):
            for ts in np.asarray(s, float):
                n0 = int(math.floor(ts * self.frame_rate_hz)) + 1
                n1 = min(n_frames, int(math.ceil((ts + reach) * self.frame_rate_hz)) + 1)
                if n0 < n1:
                    out[n0:n1, i] += indicator_kernel(
                        t[n0:n1] - ts, self.tau_rise_s, self.tau_decay_s
                    )
        return self.dff_per_spike * out

    def traces(self, baseline_photons: np.ndarray, dff: np.ndarray) -> np.ndarray:
        """Detected photons per frame, ``baseline * (1 + dff)``, shape (n_frames, n_cells)."""
        return np.asarray(baseline_photons, float)[None, :] * (1.0 + dff)

    def to_dict(self) -> dict:
        return asdict(self)


def slow_background(
    n_frames: int,
    frame_rate_hz: float,
    rng: np.random.Generator | int | None,
    *,
    timescale_s: float = 10.0,
    amplitude: float = 0.1,
) -> np.ndarray:
    """A slowly varying positive factor (mean about 1) for the background of each frame.

    Gaussian-smoothed white noise over ``timescale_s`` (the smoothing's sigma),
    scaled to a standard deviation of ``amplitude`` around 1 and clipped at 0.1:
    bleaching, drifting neuropil, lamp flicker slower than the activity.

    >>> f = slow_background(200, 20.0, 0)
    >>> f.shape, bool(abs(f.mean() - 1) < 0.2), bool(f.min() > 0)
    ((200,), True, True)
    """
    rng = np.random.default_rng(rng)
    if n_frames < 1:
        raise InputError(f"n_frames = {n_frames} must be >= 1")
    if not (timescale_s > 0 and amplitude >= 0):
        raise InputError("timescale_s must be > 0 and amplitude >= 0")
    sigma = timescale_s * frame_rate_hz
    pad = int(min(4 * sigma, 10 * n_frames)) + 1
    w = gaussian_filter1d(rng.standard_normal(n_frames + 2 * pad), sigma, mode="wrap")[pad:-pad]
    sd = w.std() if n_frames > 1 else 0.0
    w = (w - w.mean()) / sd if sd > 0 else np.zeros(n_frames)
    return np.clip(1.0 + amplitude * w, 0.1, None)


def recording_frame(
    footprints: np.ndarray,
    background: np.ndarray | None,
    cell_photons: np.ndarray,
    background_factor: float = 1.0,
) -> np.ndarray:
    """Expected photons of one frame: cells' footprints scaled by their photons, plus background.

    Parameters
    ----------
    footprints : ndarray, shape (n_cells, rows, cols)
        Each cell's image per detected photon (sums to about 1; from
        :func:`lfmloc.forward.simulate.cell_footprints`).
    background : ndarray or None, shape (rows, cols)
        The background's expected photons at factor 1.
    cell_photons : ndarray, shape (n_cells,)
        Each cell's detected photons in this frame (a row of ``truth_traces.csv``).
    background_factor : float
        The background's factor in this frame (:func:`slow_background`).

    Returns
    -------
    ndarray, shape (rows, cols), float32
        Expected photons per pixel (feed to :meth:`lfmloc.camera.Camera.record`).

    >>> import numpy as np
    >>> fp = np.zeros((2, 4, 4)); fp[0, 0, 0] = 1.0; fp[1, 3, 3] = 1.0
    >>> img = recording_frame(fp, np.ones((4, 4)), np.array([10.0, 20.0]), 0.5)
    >>> float(img[0, 0]), float(img[3, 3]), float(img[1, 1])
    (10.5, 20.5, 0.5)
    """
    fp = np.asarray(footprints)
    n = fp.shape[0]
    w = np.asarray(cell_photons, dtype=np.float32)
    if w.shape != (n,):
        raise InputError(f"cell_photons has shape {w.shape}; expected ({n},)")
    img = (w @ fp.reshape(n, -1)).reshape(fp.shape[1:]) if n else np.zeros(fp.shape[1:])
    img = np.asarray(img, dtype=np.float32)
    if background is not None:
        img = img + np.float32(background_factor) * np.asarray(background, np.float32)
    return np.clip(img, 0.0, None)
