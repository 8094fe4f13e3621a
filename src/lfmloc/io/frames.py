"""Reading a recording's frames one at a time, whatever holds them.

A TIFF stack (:mod:`lfmloc.io.tiff`), a folder of single-frame TIFFs, a ``.npy`` array, or an
OME-Zarr image (:mod:`lfmloc.io.omezarr`): :class:`FrameSource` reads each as frames of
float64, one frame (or one Zarr chunk) in memory, a bad frame failing alone.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from ..errors import InputError
from .checks import ImageInfo, check_frame_size, checked_frame, short_error
from .omezarr import (
    ZARR_BLOCK_BYTES,
    ZarrLayout,
    is_zarr,
    open_ome_zarr,
    read_zarr_frames,
    zarr_info,
)
from .tiff import TIFF_SUFFIXES, tiff_info, tiff_layout

__all__ = ["FrameSource", "iter_frames", "read_image", "image_info", "folder_frames"]


def _natural_key(name: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def folder_frames(path: str | Path) -> list[Path]:
    """The TIFF files of a folder in natural order (``f2.tif`` before ``f10.tif``); hidden
    files are skipped."""
    path = Path(path)
    files = [
        p
        for p in path.iterdir()
        if p.is_file() and p.suffix.lower() in TIFF_SUFFIXES and not p.name.startswith(".")
    ]
    return sorted(files, key=lambda p: _natural_key(p.name))


def read_image(path: str | Path) -> tuple[np.ndarray, ImageInfo]:
    """Read the first frame of a TIFF (or a 2-D ``.npy``) as float64 with its info."""
    path = Path(path)
    with FrameSource(path) as frames:
        if len(frames) == 0:
            raise InputError(f"{path} holds no frames")
        first = frames[0]
    return first, image_info(path)


def image_info(path: str | Path) -> ImageInfo:
    """Frames, shape, dtype and pixel size of an image file (or a folder of single-frame
    TIFFs, or an OME-Zarr image: :func:`open_ome_zarr`) without reading the pixels."""
    path = Path(path)
    if is_zarr(path):
        return zarr_info(path, *open_ome_zarr(path))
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
            raise InputError(f"{path} is not a readable .npy array ({short_error(exc)})") from None
        n = 1 if arr.ndim == 2 else (arr.shape[0] if arr.ndim == 3 else 0)
        shape = arr.shape[-2:] if arr.ndim >= 2 else arr.shape
        check_frame_size(path, tuple(shape))
        return ImageInfo(path, n, tuple(shape), arr.dtype, None)
    return tiff_info(path)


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
    frame alone (:func:`lfmloc.localize.pipeline.check_frame`); a frame some of whose
    chunks are missing (an incomplete copy of the store) raises :class:`InputError` for
    that frame alone (:func:`lfmloc.io.omezarr.incomplete_frames`), so it is skipped,
    not read as a patchwork of data and fill value.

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
        # (first frame, decoded frames, incomplete frames: omezarr.incomplete_frames)
        self._block: tuple[int, np.ndarray, dict[int, tuple[int, int]]] | None = None
        if self._is_zarr:
            self._zarr = open_ome_zarr(self.path)
            self.info = zarr_info(self.path, *self._zarr)
        else:
            self.info = image_info(self.path)
        if self.info.n_frames == 0:
            raise InputError(f"{self.path} holds no frames")
        self._npy = self.path.suffix.lower() == ".npy" and not self.path.is_dir()
        self._files = folder_frames(self.path) if self.path.is_dir() and not self._is_zarr else None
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
            self._pagewise = tiff_layout(self._tif, self.path).pagewise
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
                raise InputError(f"{where} cannot be decoded ({short_error(e)})") from None
            return self._sized(checked_frame(arr, where), where)
        if self._is_zarr:
            return self._sized(checked_frame(self._zarr_frame(index, where), where), where)
        if self._npy:
            try:
                arr = np.load(self.path, mmap_mode="r", allow_pickle=False)
                arr = np.array(arr if arr.ndim == 2 else arr[index])
            except Exception as e:  # a truncated file
                raise InputError(f"{where} cannot be read ({short_error(e)})") from None
            return checked_frame(arr, where)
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
                f"{where} cannot be decoded ({short_error(e)}); the file may be truncated"
            ) from None
        return self._sized(checked_frame(arr, where), where)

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
            data, incomplete = read_zarr_frames(self.path, arr, layout, block_start, stop, where)
            self._block = (block_start, data, incomplete)
        if index in self._block[2]:
            missing, n = self._block[2][index]
            raise InputError(
                f"{where} lacks {missing} of the {n} Zarr chunks it spans (they would read as "
                "the fill value); the store is incomplete: copy the recording again"
            )
        return self._block[1][index - self._block[0]]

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
    with FrameSource(path) as frames:
        yield from frames
