"""Summary images of a recording, and the frame the localization sees.

Positions come from one image that summarises the recording: its **mean** over
time (:attr:`Summary.mean`) or its **standard deviation** over time
(:attr:`Summary.std`). The mean is the default, by measurement and by
construction:

* it is linear in the cells' light: the mean of frames is a frame of every
  cell at its mean brightness (plus the mean background), exactly what the
  single-frame pipeline models, and its noise is that of the sum of the
  frames' photons, so the fit's likelihood and standard errors stay right
  (:func:`summary_frame`);
* the standard deviation is not linear (overlapping cells add in quadrature),
  has a noise floor of ``sqrt(mean)`` per pixel that carries the lenslet
  structure of every cell and of the background, and holds a silent or slowly
  varying cell at that floor: it misses cells that did not fire.

Measured (``lfmloc simulate --frames 100 --spike-rate-hz 0.5 --scattering``,
512 x 512 px, depths -15..15 um, ``lfmloc traces --depths-um -20 20 1``,
matched within 5 um by ``lfmloc evaluate``; cells found / false / 3D rms):

======================================================  ==================  ==================
recording                                               mean image          std image
======================================================  ==================  ==================
15 cells, 2e4-1e5 photons, background 5 photons/px      15/15, 2, 0.18 um   15/15, 0, 0.23 um
30 cells >= 12 um apart, 5e3-3e4 photons, 20 photons/px 19/30, 0, 0.43 um   16/30, 0, 0.92 um
======================================================  ==================  ==================

Where cells are dim under a bright background the mean finds more of them,
and it is more precise everywhere; its two false cells on the first recording
are dim (6e3 and 1.6e3 photons per frame against at least 1.5e4 for the true
cells), so a brightness cut removes them. The std image still shows cells that
never fired, through their shot noise, but at a ``sqrt`` of their light.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera
from ..errors import InputError

__all__ = ["Summary", "summarize", "summary_frame", "SUMMARIES"]

#: The summary images positions can come from.
SUMMARIES = ("mean", "std")


@dataclass(eq=False)
class Summary:
    """Mean and standard deviation over time of a recording's good frames.

    Attributes
    ----------
    mean, std : ndarray, shape (rows, cols), float64
        Detected photons per pixel per frame, and their spread over time.
    n_frames : int
        Frames that went into them.
    failed : list of dict
        ``{"frame": i, "error": text}`` for every frame that could not be used.
    """

    mean: np.ndarray
    std: np.ndarray
    n_frames: int
    failed: list[dict] = field(default_factory=list)


def summarize(
    source: Sequence[np.ndarray],
    camera: Camera,
    *,
    check: Callable[[np.ndarray, Camera], np.ndarray | None] | None = None,
    progress: bool = False,
) -> Summary:
    """One pass over ``source`` (a :class:`lfmloc.io.FrameSource` or a sequence of frames in
    ADU) for the mean and standard deviation of the detected photons per pixel.

    ``check(raw, camera)`` turns a frame into photons or raises
    :class:`~lfmloc.errors.InputError` for a frame that cannot be used (default
    :func:`lfmloc.localize.pipeline.check_frame`): such frames are listed in
    :attr:`Summary.failed` and left out. Memory: three frames of float64,
    whatever the recording's length.

    >>> import numpy as np
    >>> from lfmloc.camera import Camera
    >>> frames = [np.full((4, 4), 100 + v, np.uint16) for v in (10, 30, 0)]
    >>> frames[1][0, 0] = 0
    >>> s = summarize(frames, Camera(offset_adu=100.0),
    ...               check=lambda raw, cam: cam.to_photons(raw) if raw.max() > 100 else None)
    >>> float(s.mean[1, 1]), s.n_frames, [f["frame"] for f in s.failed]
    (20.0, 2, [2])
    """
    if check is None:
        from ..localize.pipeline import check_frame as check
    index = range(len(source))
    if progress:
        from tqdm import tqdm

        index = tqdm(index, desc="summary (mean, std)", unit="frame")
    acc = sq = None
    shift = None
    n = 0
    failed: list[dict] = []
    for i in index:
        try:
            photons = check(source[i], camera)
            if photons is None:
                raise InputError("the frame holds no light")
            photons = np.asarray(photons, dtype=np.float64)
            if acc is not None and photons.shape != acc.shape:
                raise InputError(f"the frame is {photons.shape}, not {acc.shape}")
        except InputError as exc:
            failed.append({"frame": i, "error": str(exc)})
            continue
        if acc is None:
            shift = photons.copy()  # shifted sums: no cancellation in the variance
            acc = np.zeros_like(photons)
            sq = np.zeros_like(photons)
        d = photons - shift
        acc += d
        sq += d * d
        n += 1
    if n == 0:
        raise InputError(
            "no frame of the recording can be used"
            + (f" (frame 0: {failed[0]['error']})" if failed else "")
        )
    mean = shift + acc / n
    var = np.clip(sq / n - (acc / n) ** 2, 0.0, None) * (n / (n - 1) if n > 1 else 0.0)
    return Summary(mean, np.sqrt(var), n, failed)


def summary_frame(summary: Summary, kind: str, camera: Camera) -> tuple[np.ndarray, Camera]:
    """The summary image as a frame for :func:`lfmloc.localize.localize`, and its camera.

    The frame holds the image in photons per frame; its camera says that one
    ADU is ``n_frames`` photons (the recording's summed photons) with the read
    noise of ``n_frames`` reads and no offset, so the fit weighs the pixels by
    the noise of the summed frames. Brightness (and its standard error) fitted
    on it is photons of the whole recording: divide by ``n_frames`` for photons
    per frame.

    >>> import numpy as np
    >>> s = Summary(np.full((2, 2), 40.0), np.ones((2, 2)), 25)
    >>> frame, cam = summary_frame(s, "mean", Camera(read_noise_e=2.0))
    >>> float(cam.to_photons(frame)[0, 0]), cam.read_noise_e
    (1000.0, 10.0)
    """
    if kind not in SUMMARIES:
        raise InputError(f"summary {kind!r} must be one of {', '.join(SUMMARIES)}")
    img = summary.mean if kind == "mean" else summary.std
    n = summary.n_frames
    cam = Camera(
        offset_adu=0.0,
        gain_e_per_adu=float(n),
        read_noise_e=camera.read_noise_e * math.sqrt(n),
        max_adu=65535,
    )
    return np.clip(img, 0.0, 65000.0).astype(np.float32), cam
