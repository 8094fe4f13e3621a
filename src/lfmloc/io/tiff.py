"""TIFF files: a recording's layout and pixel size, and writing frames and stacks.

Frames of a TIFF are its pages (a multi-page stack), or the planes of its first series along
one axis (a single-page 3-D array, an OME-TIFF or ImageJ stack). A series with more than one
axis of planes (T x Z, T x C, ...) is refused rather than flattened: lfmloc reads one camera
image per frame, and which planes are frames only the writer knows.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import tifffile

from ..errors import InputError
from .atomic import check_writable, write_atomically
from .checks import ImageInfo, check_frame_size, short_error

__all__ = [
    "TIFF_SUFFIXES",
    "TiffLayout",
    "open_tiff",
    "tiff_layout",
    "tiff_info",
    "write_tiff",
    "write_stack",
]

#: File names a folder of single-frame TIFFs is read from (case-insensitive suffixes).
TIFF_SUFFIXES = (".tif", ".tiff")

#: What tifffile's axis letters stand for, in the message refusing a series with several
#: axes of planes.
_AXIS_NAMES = {
    "T": "time",
    "Z": "z",
    "C": "channel",
    "S": "sample",
    "Q": "unlabelled",
    "I": "unlabelled",
    "R": "tile",
    "A": "angle",
    "P": "phase",
    "H": "lifetime",
    "E": "lambda",
    "L": "exposure",
    "V": "view",
    "M": "mosaic",
}


class TiffLayout(NamedTuple):
    """Where a TIFF's frames are.

    ``n_frames``: frames; ``shape``: the first series' shape (frames' axes, then rows,
    columns); ``dtype``: the pixels' type; ``pagewise``: whether frame i is page i (else
    frame i is plane i of the first series' leading axis).
    """

    n_frames: int
    shape: tuple[int, ...]
    dtype: np.dtype
    pagewise: bool


def _pixel_size(tif: tifffile.TiffFile) -> float | None:
    try:
        ij = tif.imagej_metadata or {}
        page = tif.pages[0]
        tag = page.tags.get("XResolution")
        if tag is not None and ij.get("unit") in ("um", "micron", "\\u00B5m", "µm"):
            num, den = tag.value
            if num > 0:
                return float(den) / float(num)
        if tif.is_ome and tif.ome_metadata:
            m = re.search(r'PhysicalSizeX="([0-9.eE+-]+)"', tif.ome_metadata)
            if m:
                return float(m.group(1))
    except Exception:  # unreadable metadata only loses the pixel size
        return None
    return None


def open_tiff(path: Path) -> tifffile.TiffFile:
    """Open a TIFF; a missing, folder or unreadable ``path`` is a one-line :class:`InputError`."""
    if not path.exists():
        raise InputError(f"{path} does not exist")
    if path.is_dir():
        raise InputError(f"{path} is a directory, not an image file")
    try:
        return tifffile.TiffFile(path)
    except Exception as exc:  # a corrupt file can make tifffile raise almost anything
        raise InputError(f"{path} is not a readable TIFF image ({short_error(exc)})") from None


def _refuse_plane_axes(path: Path, axes: str, shape: tuple[int, ...]) -> None:
    """Refuse a series with more than one axis of planes (entries > 1) before y, x (T x Z,
    T x C, ...): which planes are the camera frames is not for lfmloc to guess."""
    lead = [(a, int(n)) for a, n in zip(axes[:-2], shape[:-2], strict=True) if int(n) > 1]
    if len(lead) < 2:
        return
    found = " x ".join(f"{n} {_AXIS_NAMES.get(a, a)} ({a})" for a, n in lead)
    fix = (
        "save the light-field channel alone as a T, Y, X stack"
        if any(a in "CS" for a, _ in lead)
        else "save the raw light-field frames as a T, Y, X stack (one z plane)"
    )
    raise InputError(
        f"{path} holds {found} planes of {shape[-2]} x {shape[-1]} px (axes {axes}); lfmloc "
        f"reads one camera image per frame along one axis: {fix}"
    )


def tiff_layout(tif: tifffile.TiffFile, path: Path) -> TiffLayout:
    """Where the frames of an open TIFF are, without reading pixels.

    A stack whose pages are all single-channel 2-D images is read page by page, even when a
    page of another size or type splits it into several series (that page then fails
    alone); otherwise frames are the planes of the first series' one leading axis (a
    single-page 3-D array, an OME-TIFF or ImageJ stack along T or Z). A colour image, a
    channel axis of more than one entry, or more than one axis of planes (T x Z, ...) is
    refused, naming the axes found.
    """
    series = tif.series[0] if tif.series else None
    n_pages = len(tif.pages)
    if series is None or n_pages == 0:
        raise InputError(f"{path} holds no frames")
    shape = tuple(int(v) for v in series.shape)
    page = tif.pages[0]
    spp = getattr(page, "samplesperpixel", 1)
    dtype = np.dtype(series.dtype)
    if spp > 1 or (len(shape) == 3 and shape[-1] in (3, 4) and n_pages == 1):
        raise InputError(f"{path} is a colour image; give a single-channel camera frame")
    if len(shape) < 2:
        raise InputError(f"{path} has shape {shape}; expected 2-D frames (rows, cols)")
    axes = str(getattr(series, "axes", "") or "")
    if len(axes) != len(shape):
        axes = "Q" * (len(shape) - 2) + "YX"
    _refuse_plane_axes(path, axes, shape)
    n_series = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
    pagewise = (
        n_pages > 1
        and len(getattr(page, "shape", ())) == 2
        and (n_series == n_pages or len(tif.series) > 1)
    )
    return TiffLayout(n_pages if pagewise else n_series, shape, dtype, pagewise)


def tiff_info(path: Path) -> ImageInfo:
    """Frames, frame shape, dtype and pixel size (um, from ImageJ or OME metadata) of a TIFF,
    without reading the pixels (:func:`tiff_layout`)."""
    with open_tiff(path) as tif:
        try:
            layout = tiff_layout(tif, path)
            pixel = _pixel_size(tif)
        except InputError:
            raise
        except Exception as e:  # a corrupt file can make tifffile raise almost anything
            raise InputError(f"{path} is not a readable TIFF image ({short_error(e)})") from None
        check_frame_size(path, layout.shape)
        return ImageInfo(path, layout.n_frames, tuple(layout.shape[-2:]), layout.dtype, pixel)


def _write_tiff_atomically(path: Path, write) -> None:
    write_atomically(path, write, ".tif.tmp")


def write_tiff(
    path: str | Path,
    data: np.ndarray,
    pixel_size_um: float | None = None,
    *,
    description: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a frame or a stack (frames first) as an ImageJ-readable TIFF.

    The pixel size is stored as the resolution in pixels per um with unit
    ``um``; :func:`image_info` reads it back.
    """
    path = check_writable(path, overwrite)
    data = np.asarray(data)
    kwargs: dict[str, Any] = {}
    md: dict[str, Any] = {}
    if pixel_size_um is not None:
        kwargs["resolution"] = (1.0 / pixel_size_um, 1.0 / pixel_size_um)
        md["unit"] = "um"
    if data.dtype not in (np.uint8, np.uint16, np.float32):
        data = data.astype(np.float32)
    if data.ndim in (2, 3):  # a stack's planes are frames (tifffile would label them C)
        md["axes"] = "TYX"[-data.ndim :]
    if description:
        md["lfmloc"] = json.dumps(description)
    _write_tiff_atomically(
        path, lambda tmp: tifffile.imwrite(tmp, data, imagej=True, metadata=md, **kwargs)
    )
    return path


def write_stack(
    path: str | Path,
    frames: Iterator[np.ndarray],
    n_frames: int,
    shape: tuple[int, int],
    dtype: np.dtype | type,
    pixel_size_um: float | None = None,
    *,
    overwrite: bool = False,
) -> Path:
    """Write ``n_frames`` frames from an iterator as one ImageJ TIFF stack (axes TYX).

    Frames are written as the iterator yields them, so memory is one frame
    whatever the length of the recording; the file appears (atomically) only
    when every frame is written. ``dtype``: uint8, uint16 or float32.

    >>> import numpy as np, tempfile
    >>> from lfmloc.io import FrameSource
    >>> path = tempfile.mktemp(suffix=".tif")
    >>> _ = write_stack(path, (np.full((4, 5), i, np.uint16) for i in range(3)), 3, (4, 5),
    ...                 np.uint16)
    >>> src = FrameSource(path)
    >>> len(src), float(src[2][0, 0])
    (3, 2.0)
    """
    path = check_writable(path, overwrite)
    dtype = np.dtype(dtype)
    if dtype not in (np.uint8, np.uint16, np.float32):
        raise InputError(f"a stack is written as uint8, uint16 or float32, not {dtype}")
    kwargs: dict[str, Any] = {}
    md: dict[str, Any] = {"axes": "TYX"}
    if pixel_size_um is not None:
        kwargs["resolution"] = (1.0 / pixel_size_um, 1.0 / pixel_size_um)
        md["unit"] = "um"

    def checked() -> Iterator[np.ndarray]:
        for i, f in enumerate(frames):
            if i >= n_frames:
                raise InputError(f"more than the {n_frames} frames announced")
            f = np.asarray(f)
            if f.shape != tuple(shape):
                raise InputError(f"frame {i} has shape {f.shape}, not {tuple(shape)}")
            yield f.astype(dtype, copy=False)

    _write_tiff_atomically(
        path,
        lambda tmp: tifffile.imwrite(
            tmp,
            checked(),
            shape=(n_frames, *shape),
            dtype=dtype,
            imagej=True,
            metadata=md,
            **kwargs,
        ),
    )
    return path
