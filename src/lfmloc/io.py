"""Reading and writing files: TIFF images, OME-Zarr recordings, CSV tables, JSON sidecars.

The only module that reads recordings and writes tables and sidecars (besides the pattern
cache, and :mod:`lfmloc.traces.nwb`'s NWB files). Writers never overwrite an existing file
unless ``overwrite=True``. OME-Zarr needs the optional ``zarr`` package
(``pip install 'lfmloc[zarr]'``), imported only when a ``.zarr`` is opened.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from .errors import InputError
from .optics import MAX_SENSOR_PX

__all__ = [
    "ImageInfo",
    "FrameSource",
    "ZarrLayout",
    "is_zarr",
    "open_ome_zarr",
    "MAX_FRAME_PX",
    "read_image",
    "iter_frames",
    "write_tiff",
    "write_stack",
    "write_table",
    "read_table",
    "write_json",
    "read_json",
    "write_bytes",
    "check_writable",
    "check_outputs",
    "TableWriter",
    "as_written",
]

#: The largest frame lfmloc reads (pixels; :data:`lfmloc.optics.MAX_SENSOR_PX`). A file
#: claiming more is refused before any pixel memory is allocated.
MAX_FRAME_PX = MAX_SENSOR_PX


@dataclass(frozen=True)
class ImageInfo:
    """What a file holds: number of frames, frame shape, dtype, pixel size (um) if recorded."""

    path: Path
    n_frames: int
    shape: tuple[int, int]
    dtype: np.dtype
    pixel_size_um: float | None


def check_writable(path: str | Path, overwrite: bool) -> Path:
    """Refuse an output that cannot be written, before any work is done.

    An existing file is refused unless ``overwrite``; a directory, a path
    under a file, or a folder without write permission always are. Nothing
    is created.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path} is a directory; give a file name for this output")
    if path.exists() and not overwrite:
        raise InputError(f"{path} exists; choose another output or pass --force to overwrite it")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"cannot write {path}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise InputError(f"cannot write {path}: no write permission in {parent}")
    return path


def check_outputs(paths, overwrite: bool) -> list[Path]:
    """:func:`check_writable` for every output of a command, and no name given twice."""
    out = [check_writable(p, overwrite) for p in paths]
    seen: set[Path] = set()
    for p in out:
        r = p.resolve()
        if r in seen:
            raise InputError(f"{p} is named for two outputs; give each output its own name")
        seen.add(r)
    return out


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _write_atomically(path: Path, write, suffix: str = ".tmp") -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then move it into place with
    the usual permissions: a reader, or an interrupted run, sees the old file or the whole
    new one. Errors are raised, the temporary file removed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    _write_atomically(path, lambda tmp: Path(tmp).write_bytes(data))


def _write_tiff_atomically(path: Path, write) -> None:
    """:func:`_write_atomically` for a TIFF (``write(tmp)`` writes it)."""
    _write_atomically(path, write, ".tif.tmp")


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
    except Exception:  # unreadable metadata only loses the pixel size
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


def _short(exc: BaseException) -> str:
    """An exception as one short line (its type when it has no message)."""
    text = " ".join(str(exc).split())
    return (text[:200] + "...") if len(text) > 200 else (text or type(exc).__name__)


def _open_tiff(path: Path) -> tifffile.TiffFile:
    if not path.exists():
        raise InputError(f"{path} does not exist")
    if path.is_dir():
        raise InputError(f"{path} is a directory, not an image file")
    try:
        return tifffile.TiffFile(path)
    except Exception as exc:  # a corrupt file can make tifffile raise almost anything
        raise InputError(f"{path} is not a readable TIFF image ({_short(exc)})") from None


def read_image(path: str | Path) -> tuple[np.ndarray, ImageInfo]:
    """Read the first frame of a TIFF (or a 2-D ``.npy``) as float64 with its info."""
    path = Path(path)
    frames = iter_frames(path)
    try:
        first = next(frames)
    except StopIteration:
        raise InputError(f"{path} holds no frames") from None
    return first, image_info(path)


def _check_size(path: Path, shape: tuple[int, ...]) -> None:
    if len(shape) >= 2 and int(shape[-2]) * int(shape[-1]) > MAX_FRAME_PX:
        raise InputError(
            f"{path} claims frames of {shape[-2]} x {shape[-1]} px, more than lfmloc reads "
            f"({MAX_FRAME_PX // 1_000_000} Mpx); crop or bin the data"
        )


#: File names a folder of single-frame TIFFs is read from (case-insensitive suffixes).
TIFF_SUFFIXES = (".tif", ".tiff")


def _natural_key(name: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``."""
    import re

    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def folder_frames(path: str | Path) -> list[Path]:
    """The TIFF files of a folder in natural order (``f2.tif`` before ``f10.tif``); hidden
    files are skipped."""
    path = Path(path)
    files = [
        p for p in path.iterdir()
        if p.is_file() and p.suffix.lower() in TIFF_SUFFIXES and not p.name.startswith(".")
    ]  # fmt: skip
    return sorted(files, key=lambda p: _natural_key(p.name))


def _tiff_layout(tif: tifffile.TiffFile, path: Path) -> tuple[int, tuple[int, ...], np.dtype, bool]:
    """(frames, shape of the first series, dtype, whether frame i is page i).

    A stack whose pages are all single-channel 2-D images is read page by page,
    even when a page of another size or type splits it into several series (that
    page then fails alone); otherwise frames are the first series' leading axes
    flattened (a single-page 3-D array, OME-TIFF T/Z/C planes).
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
    n_series = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
    pagewise = n_pages > 1 and len(getattr(page, "shape", ())) == 2 and (
        n_series == n_pages or len(tif.series) > 1
    )
    return (n_pages if pagewise else n_series), shape, dtype, pagewise


#: A folder read as OME-Zarr: its name ends with this (``.ome.zarr`` does too), or it holds
#: Zarr metadata (``zarr.json`` for Zarr v3, ``.zattrs``/``.zgroup`` for v2).
ZARR_SUFFIX = ".zarr"
_ZARR_MARKERS = ("zarr.json", ".zattrs", ".zgroup")

#: A Zarr chunk spanning several frames (along t) is decoded once and kept while its frames
#: are read when it takes at most this many bytes; a larger one is read a frame at a time
#: (each read decodes the chunks the frame touches).
ZARR_BLOCK_BYTES = 64 * 2**20

#: Micrometres per unit of the OME-NGFF length units a microscope image is given in (and a few
#: spellings writers use instead of the specification's names).
_NGFF_UM = {
    "angstrom": 1e-4, "picometer": 1e-6, "nanometer": 1e-3, "micrometer": 1.0,
    "millimeter": 1e3, "centimeter": 1e4, "decimeter": 1e5, "meter": 1e6,
    "um": 1.0, "µm": 1.0, "micron": 1.0, "nm": 1e-3, "mm": 1e3,
}  # fmt: skip


def is_zarr(path: str | Path) -> bool:
    """Whether ``path`` is read as an OME-Zarr recording: a name ending in ``.zarr``
    (``.ome.zarr``), or a folder holding Zarr metadata. Nothing is imported or opened."""
    p = Path(path)
    if p.suffix.lower() == ZARR_SUFFIX:
        return True
    return p.is_dir() and any((p / m).is_file() for m in _ZARR_MARKERS)


@dataclass(frozen=True)
class ZarrLayout:
    """Where the frames of an OME-Zarr image lie in its full-resolution array.

    ``axes``: the axis names of the array (a subset of t, c, z, y, x in that order, the last
    two y, x); ``frame_axis``: the index of t (frames), or None for a single frame;
    ``dataset``: the array's path in the group; ``pixel_size_um``: the x scale of the
    array's coordinate transformations in um, None when no length unit is given.
    """

    dataset: str
    axes: tuple[str, ...]
    shape: tuple[int, ...]
    frame_axis: int | None
    pixel_size_um: float | None

    @property
    def n_frames(self) -> int:
        return 1 if self.frame_axis is None else self.shape[self.frame_axis]

    def selection(self, frames: int | slice) -> tuple:
        """The array index of ``frames`` (a frame or a range of frames along t), the first
        (only) entry of every other axis but y and x."""
        sel: list = [0] * (len(self.axes) - 2) + [slice(None), slice(None)]
        if self.frame_axis is not None:
            sel[self.frame_axis] = frames
        return tuple(sel)


def _ngff_axes(path: Path, axes, ndim: int) -> tuple[list[str], list[dict]]:
    """The axis names and descriptions of a multiscales entry (v0.3: names; v0.4, v0.5:
    dicts with ``name``, ``type``, ``unit``; v0.1, v0.2: none, t c z y x implied)."""
    if axes is None:
        if ndim != 5:
            raise InputError(
                f"{path}: the multiscales metadata names no axes and the array is {ndim}-D; "
                "write the axes (t, y, x) into the metadata (OME-NGFF 0.4 or later)"
            )
        axes = ["t", "c", "z", "y", "x"]
    if not isinstance(axes, list) or len(axes) != ndim:
        raise InputError(
            f"{path}: the multiscales metadata lists {len(axes) if isinstance(axes, list) else 0}"
            f" axes for a {ndim}-D array; the OME-Zarr metadata is inconsistent"
        )
    meta = [a if isinstance(a, dict) else {"name": a} for a in axes]
    names = [str(a.get("name", "")).lower() for a in meta]
    if len(set(names)) != len(names) or names[-2:] != ["y", "x"]:
        raise InputError(
            f"{path} has axes ({', '.join(names)}); lfmloc reads frames whose last two axes "
            "are y, x (rows, columns): write the recording with axes t, y, x"
        )
    return names, meta


def _ngff_pixel_size(dataset: dict, multiscale: dict, x_axis: dict, ndim: int) -> float | None:
    """The pixel size (um) along x of the full-resolution array: the product of its
    ``scale`` transformations and the multiscale's, in the x axis's unit (None when the
    unit is not a length or is missing: a scale without a unit says nothing in um)."""
    try:
        factor = _NGFF_UM.get(str(x_axis.get("unit", "")).lower())
        if factor is None:
            return None
        value = 1.0
        found = False
        for transforms in (dataset.get("coordinateTransformations"),
                           multiscale.get("coordinateTransformations")):  # fmt: skip
            for t in transforms or []:
                if isinstance(t, dict) and t.get("type") == "scale" and "scale" in t:
                    scale = t["scale"]
                    if len(scale) == ndim:
                        value *= float(scale[-1])
                        found = True
        if not found or not (np.isfinite(value) and value > 0):
            return None
        return value * factor
    except (TypeError, ValueError, AttributeError):  # malformed metadata only loses the size
        return None


def _refuse_axis(path: Path, name: str, kind: str, n: int) -> InputError:
    if name == "c" or kind == "channel":
        return InputError(
            f"{path} has {n} channels (axis {name}); lfmloc reads one camera channel: write "
            f"the light-field channel alone (axis {name} of size 1, or no {name} axis)"
        )
    if name == "z":
        return InputError(
            f"{path} has {n} planes along z; a light-field recording is one camera image per "
            "frame: give the raw camera frames (z of size 1, or no z axis), not a volume"
        )
    return InputError(
        f"{path} has {n} entries along axis {name}; lfmloc reads frames (axis t) of one y, x "
        f"image: write one entry of {name} (size 1) or put the frames along t"
    )


def open_ome_zarr(path: str | Path):
    """Open the full-resolution array of an OME-Zarr (OME-NGFF) image lazily.

    The first image of the multiscales metadata (``zarr.json`` for OME-NGFF 0.5 on Zarr v3,
    ``.zattrs`` for 0.4 and earlier on Zarr v2; a bioformats2raw folder's image ``0``), its
    first (full-resolution) dataset; the axes from the metadata: frames along t, every
    other axis but y, x of size 1 (a channel or a z axis with more is refused, saying which).
    No pixel is read.

    Returns
    -------
    (zarr.Array, ZarrLayout)

    Raises
    ------
    InputError
        Without the ``zarr`` package (saying how to install it), for a folder that is not
        OME-Zarr, for axes lfmloc cannot read as frames, or for frames larger than
        :data:`MAX_FRAME_PX`.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist")
    if not path.is_dir():
        raise InputError(
            f"{path} is not a folder; an OME-Zarr recording is a folder with zarr.json or "
            ".zattrs inside (unzip a zipped store first)"
        )
    try:
        import zarr
    except ImportError:
        raise InputError(
            f"{path} is an OME-Zarr recording; reading it needs zarr: pip install 'lfmloc[zarr]'"
        ) from None
    no_ngff = InputError(
        f"{path} has no OME-NGFF multiscales metadata; write the recording as OME-Zarr "
        "(axes t, y, x) or as a TIFF stack"
    )
    try:
        group = zarr.open_group(str(path), mode="r")
        attrs = group.attrs.asdict()
        ome = attrs.get("ome", attrs)
        if "multiscales" not in ome and "bioformats2raw.layout" in ome and "0" in group:
            group = group["0"]
            attrs = group.attrs.asdict()
            ome = attrs.get("ome", attrs)
    except Exception as exc:  # a bare array, broken JSON, a foreign folder: zarr raises several
        if (path / ".zarray").is_file() or "array" in str(exc).lower():
            raise no_ngff from None
        raise InputError(
            f"{path} is not a readable Zarr group ({_short(exc)}); give an OME-Zarr image"
        ) from None
    multiscales = ome.get("multiscales") if isinstance(ome, dict) else None
    if not (isinstance(multiscales, list) and multiscales and isinstance(multiscales[0], dict)):
        raise no_ngff
    m = multiscales[0]
    datasets = m.get("datasets")
    if not (isinstance(datasets, list) and datasets and isinstance(datasets[0], dict)
            and "path" in datasets[0]):  # fmt: skip
        raise InputError(f"{path}: the multiscales metadata lists no datasets; the image is "
                         "incomplete")  # fmt: skip
    dataset = str(datasets[0]["path"])
    try:
        arr = group[dataset]
        shape = tuple(int(s) for s in arr.shape)
    except Exception as exc:  # a missing or unreadable array
        raise InputError(
            f"{path}: its full-resolution array {dataset!r} cannot be opened ({_short(exc)})"
        ) from None
    if not isinstance(arr, zarr.Array):
        raise InputError(f"{path}: {dataset!r} is a group, not the image's array")
    if len(shape) < 2:
        raise InputError(f"{path} has shape {shape}; expected frames (t, y, x)")
    names, meta = _ngff_axes(path, m.get("axes"), len(shape))
    frame_axis = None
    for i, (name, a) in enumerate(zip(names[:-2], meta[:-2], strict=True)):
        if name == "t" or a.get("type") == "time":
            if frame_axis is not None:
                raise InputError(f"{path} has two time axes ({names[frame_axis]}, {name}); "
                                 "write the frames along one axis t")  # fmt: skip
            frame_axis = i
        elif shape[i] != 1:
            raise _refuse_axis(path, name, str(a.get("type", "")), shape[i])
    _check_size(path, shape)
    pixel = _ngff_pixel_size(datasets[0], m, meta[-1], len(shape))
    return arr, ZarrLayout(dataset, tuple(names), shape, frame_axis, pixel)


def _zarr_info(path: Path, arr, layout: ZarrLayout) -> ImageInfo:
    try:
        dtype = np.dtype(arr.dtype)
    except TypeError:  # a Zarr v3 data type numpy does not know (strings, structs)
        raise InputError(f"{path} has pixels of type {arr.dtype}; expected integer or real "
                         "pixels") from None  # fmt: skip
    return ImageInfo(path, layout.n_frames, tuple(layout.shape[-2:]), dtype, layout.pixel_size_um)


def image_info(path: str | Path) -> ImageInfo:
    """Frames, shape, dtype and pixel size of an image file (or a folder of single-frame
    TIFFs, or an OME-Zarr image: :func:`open_ome_zarr`) without reading the pixels."""
    path = Path(path)
    if is_zarr(path):
        return _zarr_info(path, *open_ome_zarr(path))
    if path.is_dir():
        files = folder_frames(path)
        if not files:
            raise InputError(f"{path} is a folder without TIFF files (*.tif, *.tiff)")
        first = image_info(files[0])
        if first.n_frames != 1:
            raise InputError(
                f"{files[0]} holds {first.n_frames} frames; a folder is read as one frame per file"
            )
        return ImageInfo(path, len(files), first.shape, first.dtype, first.pixel_size_um)
    if path.suffix.lower() == ".npy":
        if not path.exists():
            raise InputError(f"{path} does not exist")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:  # a corrupt header can make numpy raise several kinds
            raise InputError(f"{path} is not a readable .npy array ({_short(exc)})") from None
        n = 1 if arr.ndim == 2 else (arr.shape[0] if arr.ndim == 3 else 0)
        shape = arr.shape[-2:] if arr.ndim >= 2 else arr.shape
        _check_size(path, tuple(shape))
        return ImageInfo(path, n, tuple(shape), arr.dtype, None)
    with _open_tiff(path) as tif:
        try:
            n, shape, dtype, _ = _tiff_layout(tif, path)
            pixel = _pixel_size(tif)
        except InputError:
            raise
        except Exception as e:  # a corrupt file can make tifffile raise almost anything
            raise InputError(f"{path} is not a readable TIFF image ({_short(e)})") from None
        _check_size(path, shape)
        return ImageInfo(path, n, tuple(shape[-2:]), dtype, pixel)


class FrameSource:
    """The frames of a recording, read one at a time: a TIFF stack (multi-page, ImageJ or
    OME-TIFF), a folder of single-frame TIFFs (natural order of the names), a ``.npy``, or
    an OME-Zarr image (``.zarr`` / ``.ome.zarr`` folder: :func:`open_ome_zarr`).

    ``len(source)`` frames; ``source[i]`` reads frame ``i`` as float64 and
    raises :class:`InputError` for that frame alone when it cannot be
    decoded, is not finite or has another size than the first frame, so a
    recording with one bad frame can skip it. The file stays open between
    frames (a stack's pages are indexed once, not once per frame) and only the
    frame asked for is read: memory is one frame, whatever the length of the
    recording. :meth:`close` (or ``with``) releases the file.

    OME-Zarr: memory is one Zarr chunk. A chunk holding several frames (along t) is
    decoded once and its frames served from it (up to :data:`ZARR_BLOCK_BYTES`; a
    larger one is read a frame at a time); a chunk that cannot be decoded fails its
    frames alone. A chunk missing from the store reads as the array's fill value, as
    the Zarr specification defines (writers leave out chunks that are all fill value):
    a frame without any chunk is uniform, which the pipelines refuse as blank for that
    frame alone (:func:`lfmloc.localize.pipeline.check_frame`).

    >>> import numpy as np, tempfile, tifffile
    >>> path = tempfile.mktemp(suffix=".tif")
    >>> tifffile.imwrite(path, np.arange(30, dtype=np.uint16).reshape(2, 3, 5))
    >>> with FrameSource(path) as src:
    ...     len(src), src[1].shape, float(src[1][0, 0])
    (2, (3, 5), 15.0)
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._is_zarr = is_zarr(self.path)
        self._zarr: tuple[Any, ZarrLayout] | None = None
        self._block: tuple[int, np.ndarray] | None = None  # (first frame, decoded frames)
        if self._is_zarr:
            self._zarr = open_ome_zarr(self.path)
            self.info = _zarr_info(self.path, *self._zarr)
        else:
            self.info = image_info(self.path)
        if self.info.n_frames == 0:
            raise InputError(f"{self.path} holds no frames")
        self._npy = self.path.suffix.lower() == ".npy" and not self.path.is_dir()
        self._files = (
            folder_frames(self.path) if self.path.is_dir() and not self._is_zarr else None
        )
        self._tif: tifffile.TiffFile | None = None
        self._pagewise = False

    def __len__(self) -> int:
        return self.info.n_frames

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the open file (reading a frame again reopens it)."""
        if self._tif is not None:
            self._tif.close()
            self._tif = None
        self._zarr = self._block = None

    def _open(self) -> tifffile.TiffFile:
        if self._tif is None:
            self._tif = tifffile.TiffFile(self.path)
            self._pagewise = _tiff_layout(self._tif, self.path)[3]
        return self._tif

    def __getitem__(self, index: int) -> np.ndarray:
        if not 0 <= index < len(self):
            raise IndexError(index)
        where = f"{self.path} frame {index}" if len(self) > 1 else str(self.path)
        if self._files is not None:
            f = self._files[index]
            where = f"{self.path} frame {index} ({f.name})"
            try:
                with tifffile.TiffFile(f) as tif:
                    if len(tif.pages) != 1:
                        raise InputError(f"{where} holds {len(tif.pages)} pages, not one frame")
                    arr = tif.pages[0].asarray()
            except InputError:
                raise
            except Exception as e:  # a corrupt file can make tifffile raise almost anything
                raise InputError(f"{where} cannot be decoded ({_short(e)})") from None
            return self._sized(_checked(arr, where), where)
        if self._is_zarr:
            return self._sized(_checked(self._zarr_frame(index, where), where), where)
        if self._npy:
            try:
                arr = np.load(self.path, mmap_mode="r", allow_pickle=False)
                arr = np.array(arr if arr.ndim == 2 else arr[index])
            except Exception as e:  # a truncated file
                raise InputError(f"{where} cannot be read ({_short(e)})") from None
            return _checked(arr, where)
        try:
            tif = self._open()
            if self._pagewise:
                arr = tif.pages[index].asarray()
            elif len(tif.pages) > 1:
                arr = tif.series[0].asarray(key=index)
            else:
                arr = tif.asarray()
                if arr.ndim > 2:
                    arr = arr.reshape((-1,) + arr.shape[-2:])[index]
        except InputError:
            raise
        except Exception as e:  # a corrupt file can make tifffile raise almost anything
            self.close()
            raise InputError(
                f"{where} cannot be decoded ({_short(e)}); the file may be truncated"
            ) from None
        return self._sized(_checked(arr, where), where)

    def _zarr_frame(self, index: int, where: str) -> np.ndarray:
        """Frame ``index`` of the OME-Zarr array, from the decoded chunk row that holds it."""
        if self._zarr is None:
            self._zarr = open_ome_zarr(self.path)
        arr, layout = self._zarr
        if layout.frame_axis is None:
            block_start, n_block = 0, 1
        else:
            try:
                n_block = max(1, int(arr.chunks[layout.frame_axis]))
            except Exception:  # a chunk grid without a regular chunk shape
                n_block = 1
            frame_bytes = layout.shape[-2] * layout.shape[-1] * self.info.dtype.itemsize
            if n_block * frame_bytes > ZARR_BLOCK_BYTES:
                n_block = 1
            block_start = index - index % n_block
        if self._block is None or self._block[0] != block_start:
            self._block = None  # the previous chunk row goes before the next is decoded
            stop = min(block_start + n_block, len(self))
            try:
                if layout.frame_axis is None:
                    data = np.asarray(arr[layout.selection(0)])[None]
                else:
                    data = np.asarray(arr[layout.selection(slice(block_start, stop))])
            except Exception as e:  # a corrupt chunk can make a codec raise almost anything
                raise InputError(
                    f"{where} cannot be decoded ({_short(e)}); a chunk of the Zarr store may "
                    "be corrupt or truncated"
                ) from None
            self._block = (block_start, data)
        return self._block[1][index - block_start]

    def _sized(self, arr: np.ndarray, where: str) -> np.ndarray:
        if arr.shape != tuple(self.info.shape):
            raise InputError(
                f"{where} is {arr.shape[0]} x {arr.shape[1]} px, not "
                f"{self.info.shape[0]} x {self.info.shape[1]} like the first frame"
            )
        return arr

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self[i]

    def chunks(
        self, size: int, *, start: int = 0, stop: int | None = None
    ) -> Iterator[tuple[range, list[np.ndarray | InputError]]]:
        """The frames ``start .. stop - 1`` (default all) in consecutive blocks of ``size``:
        ``(indices, frames)`` where a frame that cannot be read is its :class:`InputError`
        instead. Memory: one block.

        >>> import numpy as np, tempfile, tifffile
        >>> path = tempfile.mktemp(suffix=".tif")
        >>> tifffile.imwrite(path, np.ones((5, 6, 7), np.uint16))
        >>> [(list(r), len(b)) for r, b in FrameSource(path).chunks(2)]
        [([0, 1], 2), ([2, 3], 2), ([4], 1)]
        >>> [list(r) for r, b in FrameSource(path).chunks(2, start=1, stop=4)]
        [[1, 2], [3]]
        """
        if size < 1:
            raise InputError(f"chunk size {size} must be >= 1")
        stop = len(self) if stop is None else min(stop, len(self))
        for first in range(start, stop, size):
            idx = range(first, min(first + size, stop))
            block: list[np.ndarray | InputError] = []
            for i in idx:
                try:
                    block.append(self[i])
                except InputError as exc:
                    block.append(exc)
            yield idx, block


def iter_frames(path: str | Path) -> Iterator[np.ndarray]:
    """Yield the frames of a TIFF stack (or ``.npy``, or OME-Zarr) one at a time, as float64.

    Raises :class:`InputError` for a missing or unreadable file, an empty
    stack, a colour image, or non-finite pixels (:class:`FrameSource` lets a
    caller skip a bad frame instead).
    """
    yield from FrameSource(path)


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

    _write_tiff_atomically(path, lambda tmp: tifffile.imwrite(
        tmp, checked(), shape=(n_frames, *shape), dtype=dtype, imagej=True, metadata=md,
        **kwargs))  # fmt: skip
    return path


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
                w.writerow(_fmt(row))

    _write_atomically(path, write)
    return path


def _fmt(row) -> list:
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


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN and infinities as None and numpy scalars and arrays as plain
    Python, so that :func:`json.dumps` writes valid JSON."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps(obj: Any) -> str:
    """Valid JSON text of ``obj`` (:func:`json_safe`), indented."""
    return json.dumps(json_safe(obj), indent=2, allow_nan=False)


def write_json(path: str | Path, obj: Any, *, overwrite: bool = False) -> Path:
    """Write ``obj`` as valid JSON (NaN as null), atomically."""
    path = check_writable(path, overwrite)
    _atomic_write_bytes(path, (dumps(obj) + "\n").encode())
    return path


def write_bytes(path: str | Path, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically: a reader (or an interrupted run) sees the old
    file or the whole new one, never a part."""
    path = check_writable(path, overwrite)
    _atomic_write_bytes(path, bytes(data))
    return path


def read_json(path: str | Path) -> Any:
    """Read a JSON file; one-line errors naming the file."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist")
    if path.is_dir():
        raise InputError(f"{path} is a directory, not a JSON file")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"{path} is not valid JSON ({exc})") from None


#: Rows :meth:`TableWriter.resume` hands its ``sink`` at a time.
RESUME_BLOCK_ROWS = 1024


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
            raise InputError(f"{path} has columns {', '.join(header[:4])}"
                             f"{', ...' if len(header) > 4 else ''}, not the {len(columns)} "
                             "expected")  # fmt: skip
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
        self, path: str | Path, columns: list[str], *, overwrite: bool = False,
        _append_rows: int | None = None,
    ):  # fmt: skip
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
        cls, path: str | Path, columns: list[str], rows: int,
        sink: Callable[[np.ndarray], None] | None = None,
    ) -> tuple[TableWriter, np.ndarray]:  # fmt: skip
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
                        raise InputError(f"{path} holds {i} complete rows, not the {rows} the "
                                         "run recorded")  # fmt: skip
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

            _write_atomically(path, keep)
        kept = values if sink is None else np.empty((0, len(columns)))
        return cls(path, columns, _append_rows=rows), kept

    def append(self, columns: dict[str, np.ndarray]) -> None:
        arrs = [np.asarray(columns[c]) for c in self.columns]
        for row in zip(*arrs, strict=True):
            self._writer.writerow(_fmt(row))
            self.rows += 1
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> TableWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
