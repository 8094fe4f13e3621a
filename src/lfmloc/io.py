"""Reading and writing files: TIFF images, CSV tables, JSON sidecars.

The only module that touches the file system (besides the pattern cache).
Writers never overwrite an existing file unless ``overwrite=True``.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from .errors import InputError

__all__ = [
    "ImageInfo",
    "read_image",
    "iter_frames",
    "write_tiff",
    "write_table",
    "read_table",
    "write_json",
    "read_json",
    "check_writable",
]


@dataclass(frozen=True)
class ImageInfo:
    """What a file holds: number of frames, frame shape, dtype, pixel size (um) if recorded."""

    path: Path
    n_frames: int
    shape: tuple[int, int]
    dtype: np.dtype
    pixel_size_um: float | None


def check_writable(path: str | Path, overwrite: bool) -> Path:
    """Refuse to replace an existing file unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise InputError(f"{path} exists; choose another output or pass --force to overwrite it")
    if path.exists() and path.is_dir():
        raise InputError(f"{path} is a directory, not a file")
    return path


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
            import re

            m = re.search(r'PhysicalSizeX="([0-9.eE+-]+)"', tif.ome_metadata)
            if m:
                return float(m.group(1))
    except (KeyError, TypeError, ValueError, ZeroDivisionError, IndexError):
        return None
    return None


def _check_frame_array(arr: np.ndarray, source: str) -> None:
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


def _open_tiff(path: Path) -> tifffile.TiffFile:
    if not path.exists():
        raise InputError(f"{path} does not exist")
    if path.is_dir():
        raise InputError(f"{path} is a directory, not an image file")
    try:
        return tifffile.TiffFile(path)
    except (tifffile.TiffFileError, ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path} is not a readable TIFF image ({exc})") from None


def read_image(path: str | Path) -> tuple[np.ndarray, ImageInfo]:
    """Read the first frame of a TIFF (or a 2-D ``.npy``) as float64 with its info."""
    path = Path(path)
    frames = iter_frames(path)
    try:
        first = next(frames)
    except StopIteration:
        raise InputError(f"{path} holds no frames") from None
    return first, image_info(path)


def image_info(path: str | Path) -> ImageInfo:
    """Frames, shape, dtype and pixel size of an image file without reading the pixels."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        if not path.exists():
            raise InputError(f"{path} does not exist")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise InputError(f"{path} is not a readable .npy array ({exc})") from None
        n = 1 if arr.ndim == 2 else (arr.shape[0] if arr.ndim == 3 else 0)
        shape = arr.shape[-2:] if arr.ndim >= 2 else arr.shape
        return ImageInfo(path, n, tuple(shape), arr.dtype, None)
    with _open_tiff(path) as tif:
        series = tif.series[0] if tif.series else None
        if series is None or len(tif.pages) == 0:
            raise InputError(f"{path} holds no frames")
        shape = series.shape
        page = tif.pages[0]
        if getattr(page, "samplesperpixel", 1) > 1:
            raise InputError(f"{path} is a colour image; give a single-channel camera frame")
        n = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
        return ImageInfo(path, n, tuple(shape[-2:]), np.dtype(series.dtype), _pixel_size(tif))


def iter_frames(path: str | Path) -> Iterator[np.ndarray]:
    """Yield the frames of a TIFF stack (or ``.npy``) one at a time, as float64.

    Raises :class:`InputError` for a missing or unreadable file, an empty
    stack, a colour image, or non-finite pixels.
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        info = image_info(path)
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or info.n_frames == 0:
            raise InputError(
                f"{path} has shape {arr.shape}; expected (rows, cols) or (frames, rows, cols)"
            )
        for f in arr:
            yield _checked(np.asarray(f), f"{path}")
        return
    info = image_info(path)
    if info.n_frames == 0:
        raise InputError(f"{path} holds no frames")
    with _open_tiff(path) as tif:
        for page in tif.pages:
            try:
                arr = page.asarray()
            except (ValueError, OSError, EOFError, tifffile.TiffFileError) as exc:
                raise InputError(
                    f"{path}: a frame cannot be decoded ({exc}); the file may be truncated"
                ) from None
            yield _checked(arr, str(path))


def _checked(arr: np.ndarray, source: str) -> np.ndarray:
    _check_frame_array(arr, source)
    out = np.asarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise InputError(f"{source} contains NaN or infinite pixels")
    return out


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
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tif.tmp")
    os.close(fd)
    try:
        if description:
            md["lfmloc"] = json.dumps(description)
        tifffile.imwrite(tmp, data, imagej=True, metadata=md, **kwargs)
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_table(
    path: str | Path, columns: dict[str, np.ndarray], *, overwrite: bool = False
) -> Path:
    """Write equal-length columns as CSV with a header row."""
    path = check_writable(path, overwrite)
    names = list(columns)
    arrs = [np.asarray(columns[n]) for n in names]
    if len({len(a) for a in arrs}) > 1:
        raise InputError("table columns have different lengths")
    import io as _io

    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for row in zip(*arrs, strict=True):
        w.writerow([f"{v:.6g}" if isinstance(v, float | np.floating) else v for v in row])
    _atomic_write_bytes(path, buf.getvalue().encode())
    return path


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


def write_json(path: str | Path, obj: Any, *, overwrite: bool = False) -> Path:
    path = check_writable(path, overwrite)
    _atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())
    return path


def read_json(path: str | Path) -> Any:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path} is not valid JSON ({exc})") from None
