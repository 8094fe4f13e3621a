"""The camera: how recorded counts (ADU) relate to detected photons.

An sCMOS or CCD pixel records ``adu = photo-electrons / gain_e_per_adu +
offset_adu`` plus read noise; lfmloc works in detected photons
(photo-electrons), ``photons = (adu - offset_adu) * gain_e_per_adu``, and
weights its fit by the variance ``photons + read_noise_e**2``. The same
:class:`Camera` describes the simulator's camera (:mod:`lfmloc.forward.simulate`)
and the one a frame to localize came from: for real data, give the values of
your camera (its data sheet, a dark frame, or a photon-transfer measurement);
the defaults are the simulator's ORCA Flash 4-like camera and are never right
for a camera they were not measured on.

>>> import numpy as np
>>> from lfmloc.camera import Camera
>>> cam = Camera(offset_adu=100.0, gain_e_per_adu=0.5, read_noise_e=1.5)
>>> cam.to_photons(np.array([100, 300], dtype=np.uint16)).tolist()
[0.0, 100.0]
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass

import numpy as np

from .errors import InputError

__all__ = ["Camera", "CameraWarning", "check_offset"]


#: A frame with more of its pixels below the camera offset is refused ...
MAX_BELOW_OFFSET = 0.5
#: ... and one with more than this fraction warns.
WARN_BELOW_OFFSET = 0.05


class CameraWarning(UserWarning):
    """The camera's values do not look right for a frame."""


@dataclass(frozen=True)
class Camera:
    """Offset, gain, read noise and saturation of a camera.

    Parameters
    ----------
    offset_adu : float
        Mean value of a pixel that received no light (ADU). Default 100, the
        simulator's (ORCA Flash 4 sCMOS cameras ship with 100).
    gain_e_per_adu : float
        Photo-electrons per ADU. Default 1 (the simulator's).
    read_noise_e : float
        Read-noise standard deviation (electrons). Default 1.6 (ORCA Flash 4
        v2, median pixel).
    max_adu : int
        Saturation level (ADU): 65535 for a 16-bit camera, 255 for 8-bit,
        4095 for 12-bit.
    """

    offset_adu: float = 100.0
    gain_e_per_adu: float = 1.0
    read_noise_e: float = 1.6
    max_adu: int = 65535

    def __post_init__(self) -> None:
        for name in ("offset_adu", "gain_e_per_adu", "read_noise_e"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
                raise InputError(f"camera {name} = {v!r} must be a number")
            if not math.isfinite(float(v)):
                raise InputError(f"camera {name} = {v} must be finite")
            object.__setattr__(self, name, float(v))
        if self.offset_adu < 0:
            raise InputError(f"camera offset_adu = {self.offset_adu:g} must be >= 0")
        if not self.gain_e_per_adu > 0:
            raise InputError(f"camera gain_e_per_adu = {self.gain_e_per_adu:g} must be > 0")
        if self.read_noise_e < 0:
            raise InputError(f"camera read_noise_e = {self.read_noise_e:g} must be >= 0")
        if isinstance(self.max_adu, bool) or int(self.max_adu) != self.max_adu:
            raise InputError(f"camera max_adu = {self.max_adu!r} must be an integer")
        object.__setattr__(self, "max_adu", int(self.max_adu))
        if not 0 < self.max_adu <= 65535:
            raise InputError(f"camera max_adu = {self.max_adu} must be in (0, 65535]")
        if self.offset_adu >= self.max_adu:
            raise InputError(
                f"camera offset_adu = {self.offset_adu:g} is not below max_adu = {self.max_adu}"
            )

    @property
    def read_variance_photons(self) -> float:
        """Read-noise variance in photon units (``read_noise_e**2``)."""
        return self.read_noise_e**2

    def to_photons(self, adu: np.ndarray) -> np.ndarray:
        """Detected photons (float32) of a frame in ADU."""
        return (np.asarray(adu, dtype=np.float32) - np.float32(self.offset_adu)) * np.float32(
            self.gain_e_per_adu
        )

    def record(self, photons: np.ndarray, rng: np.random.Generator | int | None) -> np.ndarray:
        """Simulate a frame: Poisson photon noise, read noise, gain, offset, clipping.

        Returns uint16 counts (uint8 when ``max_adu <= 255``).
        """
        rng = np.random.default_rng(rng)
        photons = np.asarray(photons)
        if np.any(photons < 0) or not np.all(np.isfinite(photons)):
            raise InputError("expected photon counts must be finite and >= 0")
        electrons = rng.poisson(photons).astype(np.float64)
        electrons += rng.normal(0.0, self.read_noise_e, size=photons.shape)
        adu = np.round(electrons / self.gain_e_per_adu + self.offset_adu)
        dtype = np.uint8 if self.max_adu <= 255 else np.uint16
        return np.clip(adu, 0, self.max_adu).astype(dtype)

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        """One line for logs: offset, gain, read noise, saturation."""
        return (
            f"offset {self.offset_adu:g} ADU, gain {self.gain_e_per_adu:g} e/ADU, "
            f"read noise {self.read_noise_e:g} e, saturation {self.max_adu} ADU"
        )


def check_offset(raw: np.ndarray, camera: Camera) -> float:
    """Check a frame (ADU) against the camera's offset; return the fraction below it.

    A pixel counts as below the offset when it is more than three read-noise
    standard deviations (at least 1 e) under ``camera.offset_adu``. With a
    right offset that is about 0.1 % of the pixels of a dark region.

    Raises
    ------
    InputError
        When more than :data:`MAX_BELOW_OFFSET` (half) of the pixels are below
        the offset: the offset is wrong (too high, or the frames are already
        offset-corrected), and photons would be negative.

    Warns
    -----
    CameraWarning
        When more than :data:`WARN_BELOW_OFFSET` of them are.
    """
    raw = np.asarray(raw)
    margin = 3.0 * max(camera.read_noise_e, 1.0) / camera.gain_e_per_adu
    below = float(np.mean(raw < camera.offset_adu - margin))
    if below > MAX_BELOW_OFFSET:
        raise InputError(
            f"{100 * below:.0f} % of the pixels are below the camera offset of "
            f"{camera.offset_adu:g} ADU (the frame's median is {float(np.median(raw)):g} ADU); "
            "give the camera's offset (--offset-adu, or --dark), 0 for offset-corrected frames"
        )
    if below > WARN_BELOW_OFFSET:
        warnings.warn(
            f"{100 * below:.0f} % of the pixels are below the camera offset of "
            f"{camera.offset_adu:g} ADU (median {float(np.median(raw)):g}): the offset looks too "
            "high; the fit's background absorbs a small error, but give the camera's offset",
            CameraWarning,
            stacklevel=2,
        )
    return below


@dataclass(frozen=True)
class DarkStatistics:
    """What a dark frame (or stack) says about the camera.

    Attributes
    ----------
    offset_adu : float
        The median over pixels of the frames' mean (ADU).
    spread_adu : float
        The noise (ADU rms): with two frames or more the median over pixels of each pixel's
        spread over time (the read noise); with one the robust spread over the pixels (which
        adds the pixels' fixed pattern: an upper bound).
    n_frames : int
        The frames used (at most 100).
    """

    offset_adu: float
    spread_adu: float
    n_frames: int


def dark_statistics(path: str) -> DarkStatistics:
    """Offset, noise and frame count of a dark frame or stack (a path, str or
    :class:`pathlib.Path`, that :class:`lfmloc.io.FrameSource` reads; its first 100
    frames)."""
    from . import io as lio

    src = lio.FrameSource(path)
    n = min(len(src), 100)
    acc = sq = None
    for i in range(n):
        f = src[i]
        acc = f.copy() if acc is None else acc + f
        sq = f**2 if sq is None else sq + f**2
    mean = acc / n
    offset = float(np.median(mean))
    if n > 1:
        var = np.clip(sq / n - mean**2, 0, None) * n / (n - 1)
        spread = float(np.sqrt(np.median(var)))
    else:
        spread = 1.4826 * float(np.median(np.abs(mean - offset)))
    return DarkStatistics(offset, spread, n)
