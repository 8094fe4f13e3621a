"""The napari reader: raw light-field TIFFs and OME-Zarr recordings (with ``grid.json`` beside
them) and cells tables.

:func:`get_reader` answers napari's question "can lfmloc open this path?":
a function for a TIFF lfmloc can read (a frame or a stack), an OME-Zarr folder
lfmloc can read (``.zarr``, ``.ome.zarr``; read lazily), a ``cells.csv``
or ``truth.csv`` (columns ``x_um, y_um, z_um``), a ``traces.csv`` (with its
``cells.csv`` beside it); ``None`` for anything else, so that napari asks another plugin.
"""

from __future__ import annotations

import csv
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .. import io as lio
from ..decode.grid import LensletGrid
from ..errors import InputError
from ._layers import LayerData, cells_layer, is_cells_table, lattice_layer, raw_layer
from ._traces import is_traces_table, read_traces, traces_beside

__all__ = ["get_reader", "read_tiff", "read_zarr", "read_table"]

TIFF_SUFFIXES = (".tif", ".tiff")


def get_reader(path: str | list[str]) -> Callable[[str], list[LayerData]] | None:
    """The function that reads ``path`` into layers, or ``None`` where lfmloc does not read it.

    Parameters
    ----------
    path : str or list of str
        One path (napari passes a list only for several files dropped at once:
        lfmloc reads them when it reads each).

    Returns
    -------
    callable or None
        Called with the path (or the list), it returns a list of ``(data, kwargs,
        layer_type)`` tuples.

    Examples
    --------
    >>> get_reader("notes.txt") is None
    True
    """
    if isinstance(path, list | tuple):
        readers = [get_reader(p) for p in path]
        if not path or any(r is None for r in readers):
            return None
        return lambda paths: [layer for p in paths for layer in _reader_of(p)(p)]
    return _reader_of(path)


def _reader_of(path: str) -> Callable[[str], list[LayerData]] | None:
    p = Path(path)
    if p.is_dir() and lio.is_zarr(p):
        try:
            lio.image_info(p)
        except InputError:  # not OME-Zarr, axes lfmloc does not read, or no zarr package
            return None
        return read_zarr
    if not p.is_file():
        return None
    suffix = p.suffix.lower()
    if suffix in TIFF_SUFFIXES:
        try:
            lio.image_info(p)
        except InputError:  # a colour picture, a corrupt file: not a camera frame
            return None
        return read_tiff
    if suffix == ".csv":
        header = _header(p)
        if is_cells_table(header):
            return read_table
        if is_traces_table(header):
            cells = _cells_beside(p)
            if cells is not None:
                return lambda _path: read_table(str(cells), traces=str(p))
    return None


def _cells_beside(traces_path: Path) -> Path | None:
    """The cells table (with an ``id`` column) a traces table belongs to: ``cells.csv``
    beside ``traces.csv``, ``X.csv`` beside ``X_traces.csv``."""
    stem = traces_path.stem
    name = "cells.csv" if stem == "traces" else f"{stem.removesuffix('_traces')}.csv"
    cells = traces_path.parent / name
    if cells.is_file() and cells != traces_path and "id" in _header(cells):
        return cells
    return None


def _header(path: Path) -> list[str]:
    try:
        with open(path, newline="") as fh:
            return [h.strip() for h in next(csv.reader(fh), [])]
    except (OSError, UnicodeDecodeError, csv.Error):
        return []


def read_tiff(path: str) -> list[LayerData]:
    """A raw frame or stack as an Image layer (px); with a ``grid.json`` beside it that fits
    the frame, the lenslet lattice as a Points layer (px) too."""
    import tifffile

    p = Path(path)
    info = lio.image_info(p)
    data = np.asarray(tifffile.imread(p))
    data = data.reshape((-1,) + tuple(info.shape)) if data.ndim > 2 else data
    if data.ndim == 3 and data.shape[0] == 1:
        data = data[0]
    return _with_lattice(raw_layer(data, f"{p.stem} (px)", str(p)), p, tuple(info.shape))


def read_zarr(path: str) -> list[LayerData]:
    """An OME-Zarr recording (:func:`lfmloc.io.open_ome_zarr`) as an Image layer of its
    frames (px), read lazily (a dask array over the Zarr chunks: napari decodes the frames
    it shows); with a ``grid.json`` beside it, the lattice too."""
    import dask.array as da

    p = Path(path)
    arr, layout = lio.open_ome_zarr(p)
    data = da.from_zarr(arr)[layout.selection(slice(None))]
    if data.ndim == 3 and data.shape[0] == 1:
        data = data[0]
    name = p.name[: -len(".ome.zarr")] if p.name.lower().endswith(".ome.zarr") else p.stem
    return _with_lattice(raw_layer(data, f"{name} (px)", str(p)), p, tuple(layout.shape[-2:]))


def _with_lattice(raw: LayerData, p: Path, shape: tuple[int, int]) -> list[LayerData]:
    """The raw layer, and the lattice of the ``grid.json`` beside ``p`` if it fits."""
    layers = [raw]
    grid_path = p.parent / "grid.json"
    if grid_path.is_file():
        grid = _fitting_grid(grid_path, shape)
        if grid is not None:
            layers.append(lattice_layer(grid, shape, source=str(grid_path)))
    return layers


def _fitting_grid(path: Path, shape: tuple[int, int]) -> LensletGrid | None:
    """The grid of ``path`` if it describes a sensor of ``shape`` (else a warning, None)."""
    try:
        grid = LensletGrid.from_dict(lio.read_json(path))
    except (InputError, AttributeError, TypeError) as exc:
        warnings.warn(f"{path} is not a lenslet grid ({exc}); no lattice drawn", stacklevel=3)
        return None
    expected = grid.recentred(shape).lenslets
    if grid.lenslets != (0, 0) and tuple(grid.lenslets) != tuple(expected):
        warnings.warn(
            f"{path} describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets, not the "
            f"{expected[0]} x {expected[1]} of a {shape[0]} x {shape[1]} px frame; no lattice "
            "drawn",
            stacklevel=3,
        )
        return None
    return grid


def read_table(path: str, traces: str | None = None) -> list[LayerData]:
    """``cells.csv`` (or ``truth.csv``: no ``score`` column) as a 3D Points layer in um; a
    ``frame`` column (a recording) makes the frame the first axis.

    A cells table with an ``id`` column carries the traces of its recording in
    ``metadata["lfmloc"]["traces"]`` (a :class:`~lfmloc.napari._traces.Traces`): those of
    ``traces`` if given, else of the ``traces.csv`` (or ``<stem>_traces.csv``) beside it.
    """
    p = Path(path)
    table = lio.read_table(p, required=("x_um", "y_um", "z_um"))
    truth = "score" not in table
    kind = "truth" if truth else "cells"
    name = f"{kind} (um)" if p.stem in ("cells", "truth") else f"{p.stem} (um)"
    data, kwargs, layer_type = cells_layer(table, name, truth=truth)
    meta = kwargs["metadata"]["lfmloc"]
    meta["source"] = str(p)
    if "id" in table:
        found = read_traces(traces) if traces is not None else traces_beside(p)
        if found is not None:
            meta["traces"] = found
    return [(data, kwargs, layer_type)]
