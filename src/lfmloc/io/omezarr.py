"""OME-Zarr (OME-NGFF) recordings: finding the frames in the metadata, and reading them.

Needs the optional ``zarr`` package (``pip install 'lfmloc[zarr]'``), imported only when a
``.zarr`` is opened. The metadata (multiscales, axes, scales) is read here, not through
ome-zarr.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .checks import ImageInfo, check_frame_size, short_error

__all__ = [
    "ZARR_SUFFIX",
    "ZARR_BLOCK_BYTES",
    "ZarrLayout",
    "is_zarr",
    "open_ome_zarr",
    "zarr_info",
    "read_zarr_frames",
    "incomplete_frames",
]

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
    "angstrom": 1e-4,
    "picometer": 1e-6,
    "nanometer": 1e-3,
    "micrometer": 1.0,
    "millimeter": 1e3,
    "centimeter": 1e4,
    "decimeter": 1e5,
    "meter": 1e6,
    "um": 1.0,
    "µm": 1.0,
    "micron": 1.0,
    "nm": 1e-3,
    "mm": 1e3,
}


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
        for transforms in (
            dataset.get("coordinateTransformations"),
            multiscale.get("coordinateTransformations"),
        ):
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
            f"{path} is not a readable Zarr group ({short_error(exc)}); give an OME-Zarr image"
        ) from None
    multiscales = ome.get("multiscales") if isinstance(ome, dict) else None
    if not (isinstance(multiscales, list) and multiscales and isinstance(multiscales[0], dict)):
        raise no_ngff
    m = multiscales[0]
    datasets = m.get("datasets")
    if not (
        isinstance(datasets, list)
        and datasets
        and isinstance(datasets[0], dict)
        and "path" in datasets[0]
    ):
        raise InputError(
            f"{path}: the multiscales metadata lists no datasets; the image is incomplete"
        )
    dataset = str(datasets[0]["path"])
    try:
        arr = group[dataset]
        shape = tuple(int(s) for s in arr.shape)
    except Exception as exc:  # a missing or unreadable array
        raise InputError(
            f"{path}: its full-resolution array {dataset!r} cannot be opened ({short_error(exc)})"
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
                raise InputError(
                    f"{path} has two time axes ({names[frame_axis]}, {name}); "
                    "write the frames along one axis t"
                )
            frame_axis = i
        elif shape[i] != 1:
            raise _refuse_axis(path, name, str(a.get("type", "")), shape[i])
    check_frame_size(path, shape)
    pixel = _ngff_pixel_size(datasets[0], m, meta[-1], len(shape))
    return arr, ZarrLayout(dataset, tuple(names), shape, frame_axis, pixel)


def zarr_info(path: Path, arr: Any, layout: ZarrLayout) -> ImageInfo:
    """Frames, frame shape, dtype and pixel size (um) of an opened OME-Zarr image."""
    try:
        dtype = np.dtype(arr.dtype)
    except TypeError:  # a Zarr v3 data type numpy does not know (strings, structs)
        raise InputError(
            f"{path} has pixels of type {arr.dtype}; expected integer or real pixels"
        ) from None
    return ImageInfo(path, layout.n_frames, tuple(layout.shape[-2:]), dtype, layout.pixel_size_um)


#: An inner chunk a shard's index marks as absent (offset and length both this value).
_EMPTY_INNER = 2**64 - 1


def _shard_index_reader(arr: Any) -> Any:
    """A function reading the index of a shard file of a sharded Zarr v3 array (the offset
    and length of each inner chunk, in C order of the shard's chunk grid, as an ``(n, 2)``
    uint64 array), or None when the array is not sharded or its index is encoded otherwise
    than as plain bytes with an optional CRC32C checksum."""
    codecs = getattr(arr.metadata, "codecs", ())
    if len(codecs) != 1 or type(codecs[0]).__name__ != "ShardingCodec":
        return None
    codec = codecs[0]
    names = [type(c).__name__ for c in codec.index_codecs]
    if names not in (["BytesCodec"], ["BytesCodec", "Crc32cCodec"]):
        return None
    endian = getattr(getattr(codec.index_codecs[0], "endian", None), "value", "little")
    dtype = np.dtype("<u8" if endian != "big" else ">u8")
    shard = arr.shards
    n_inner = int(np.prod([s // c for s, c in zip(shard, codec.chunk_shape, strict=True)]))
    size = 16 * n_inner + 4 * (len(names) == 2)
    at_end = str(getattr(codec.index_location, "value", codec.index_location)) == "end"

    def read(file: Path) -> np.ndarray:
        with open(file, "rb") as fh:
            if at_end:
                fh.seek(-size, 2)
            raw = fh.read(size)
        return np.frombuffer(raw[: 16 * n_inner], dtype).reshape(n_inner, 2)

    return read


def incomplete_frames(
    root: Path, arr: Any, layout: ZarrLayout, start: int, stop: int
) -> dict[int, tuple[int, int]]:
    """The frames ``start .. stop - 1`` some, but not all, of whose chunks are missing from
    the store: frame -> (chunks missing, chunks the frame spans).

    Zarr reads a missing chunk as the array's fill value, so such a frame would read as a
    patchwork of data and fill value without an error. A chunk is missing when its file is
    absent or, in a sharded array (Zarr v3), when its shard is absent or the shard's index
    marks it empty. A frame none of whose chunks is stored is not listed (it reads as
    uniform fill value, which the pipelines refuse as blank). ``root`` is the folder the
    store was opened from. Only a local folder store with a regular chunk grid is
    inspected; for anything else the result is empty.
    """
    try:
        inner = tuple(int(c) for c in arr.chunks)
        shards = getattr(arr, "shards", None)
        outer = tuple(int(c) for c in shards) if shards else inner
        folder = Path(root) / str(arr.path)
        encode = arr.metadata.encode_chunk_key
        index_of = _shard_index_reader(arr) if shards else None
    except Exception:  # an irregular chunk grid, a store other than a local folder
        return {}
    nd = len(layout.shape)
    if len(outer) != nd or len(inner) != nd or min(inner, default=1) < 1:
        return {}
    if shards and index_of is None:
        return {}
    ax = layout.frame_axis
    per_shard = [o // i for o, i in zip(outer, inner, strict=True)]
    yx = range(nd - 2, nd)

    def counts(frame: int) -> tuple[int, int]:  # (chunks stored, chunks spanned) of a frame
        t = 0 if ax is None else frame
        stored = total = 0
        shard_ranges = [
            range(-(-layout.shape[i] // outer[i])) if i in yx else range(1) for i in range(nd)
        ]
        if ax is not None:
            shard_ranges[ax] = range(t // outer[ax], t // outer[ax] + 1)
        for sc in product(*shard_ranges):
            # the inner chunks of this shard the frame spans, inside the array
            ranges = []
            for i in range(nd):
                if i in yx:
                    n_in = -(-(min(outer[i], layout.shape[i] - sc[i] * outer[i])) // inner[i])
                    ranges.append(range(n_in))
                elif i == ax:
                    j = (t - sc[i] * outer[i]) // inner[i]
                    ranges.append(range(j, j + 1))
                else:
                    ranges.append(range(1))
            n = int(np.prod([len(r) for r in ranges]))
            total += n
            file = folder / encode(tuple(int(c) for c in sc))
            if not file.is_file():
                continue
            if index_of is None:
                stored += n
                continue
            try:
                index = index_of(file)
            except (OSError, ValueError):  # a truncated shard fails when it is decoded
                stored += n
                continue
            flat = [int(np.ravel_multi_index(c, per_shard)) for c in product(*ranges)]
            stored += int(np.sum(index[flat, 1] != _EMPTY_INNER))
        return stored, total

    out: dict[int, tuple[int, int]] = {}
    seen: dict[int, tuple[int, int]] = {}  # inner chunk row along t -> counts
    for frame in range(start, stop):
        row = 0 if ax is None else frame // inner[ax]
        if row not in seen:
            seen[row] = counts(frame)
        stored, total = seen[row]
        if 0 < stored < total:
            out[frame] = (total - stored, total)
    return out


def read_zarr_frames(
    root: Path, arr: Any, layout: ZarrLayout, start: int, stop: int, where: str
) -> tuple[np.ndarray, dict[int, tuple[int, int]]]:
    """Decode the frames ``start .. stop - 1`` of an OME-Zarr array (axes as ``layout``).

    Returns
    -------
    frames : ndarray of shape (stop - start, rows, cols)
        In the array's dtype.
    incomplete : dict
        :func:`incomplete_frames`: the frames a reader must not trust, frame ->
        (chunks missing, chunks spanned).

    Raises
    ------
    InputError
        When a chunk cannot be decoded (``where`` names the frames in the message).
    """
    try:
        if layout.frame_axis is None:
            data = np.asarray(arr[layout.selection(0)])[None]
        else:
            data = np.asarray(arr[layout.selection(slice(start, stop))])
    except Exception as e:  # a corrupt chunk can make a codec raise almost anything
        raise InputError(
            f"{where} cannot be decoded ({short_error(e)}); a chunk of the Zarr store may "
            "be corrupt or truncated"
        ) from None
    return data, incomplete_frames(root, arr, layout, start, stop)
