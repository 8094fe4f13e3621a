"""What every reader checks and reports about a recording's frames.

The size limit a file's frames are held to before any pixel memory is allocated, the checks a
decoded frame passes (2-D, one channel, real numbers, finite), the :class:`ImageInfo` record a
reader describes a file with, and the one-line text of an error a decoder raised.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..optics import MAX_SENSOR_PX

__all__ = [
    "MAX_FRAME_PX",
    "ImageInfo",
    "short_error",
    "check_frame_size",
    "check_frame_array",
    "checked_frame",
]

#: The largest frame lfmloc reads (pixels; :data:`lfmloc.optics.MAX_SENSOR_PX`). A file
#: claiming more is refused before any pixel memory is allocated.
MAX_FRAME_PX = MAX_SENSOR_PX


@dataclass(frozen=True)
class ImageInfo:
    """What a recording holds, read from its header or metadata (no pixels).

    Attributes
    ----------
    path : Path
        The file (or folder) described.
    n_frames : int
        Camera frames.
    shape : tuple of int
        A frame's (rows, columns), pixels.
    dtype : numpy.dtype
        The pixels' type as stored (frames are read as float64).
    pixel_size_um : float or None
        The camera pixel size (um) the file records, None when it records none.
    """

    path: Path
    n_frames: int
    shape: tuple[int, int]
    dtype: np.dtype
    pixel_size_um: float | None


def short_error(exc: BaseException) -> str:
    """``exc`` as one short line for a message: its text with whitespace collapsed, cut to
    200 characters, or its type's name when it has no text.

    >>> short_error(ValueError("bad\\n  chunk"))
    'bad chunk'
    >>> short_error(KeyError())
    'KeyError'
    """
    text = " ".join(str(exc).split())
    return (text[:200] + "...") if len(text) > 200 else (text or type(exc).__name__)


def check_frame_size(path: str | Path, shape: tuple[int, ...]) -> None:
    """Refuse a file whose frames (the last two axes of ``shape``, pixels) exceed
    :data:`MAX_FRAME_PX`, before any pixel is read."""
    if len(shape) >= 2 and int(shape[-2]) * int(shape[-1]) > MAX_FRAME_PX:
        raise InputError(
            f"{path} claims frames of {shape[-2]} x {shape[-1]} px, more than lfmloc reads "
            f"({MAX_FRAME_PX // 1_000_000} Mpx); crop or bin the data"
        )


def check_frame_array(arr: np.ndarray, source: str) -> None:
    """Refuse a decoded frame that is not one non-empty 2-D single-channel image of integer
    or real pixels (``source`` names it in the message)."""
    if arr.ndim == 3 and arr.shape[-1] in (3, 4):
        raise InputError(
            f"{source} is a colour image ({arr.shape}); give a single-channel camera frame"
        )
    if arr.ndim != 2:
        raise InputError(f"{source} has shape {arr.shape}; expected a 2-D frame (rows, cols)")
    if arr.size == 0:
        raise InputError(f"{source} is empty")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InputError(f"{source} has dtype {arr.dtype}; expected integer or real pixels")


def checked_frame(arr: np.ndarray, source: str) -> np.ndarray:
    """A decoded frame as float64 after :func:`check_frame_array`; refuses NaN or infinite
    pixels."""
    check_frame_array(arr, source)
    out = np.asarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise InputError(f"{source} contains NaN or infinite pixels")
    return out
