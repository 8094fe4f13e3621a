"""napari layer data (``(data, kwargs, layer_type)`` tuples) of lfmloc's objects.

Plain NumPy: nothing here imports napari, so the reader and the sample data
are built (and tested) without it. Coordinates follow napari's order, the
slowest axis first: ``(z, y, x)`` in um for cells, ``(frame, z, y, x)`` for
a recording; ``(row, col)`` in pixels for raw frames and the lenslet lattice.
The unit is in every layer's name (``cells (um)``, ``raw (px)``), not in napari's
``units``: a viewer holding layers in px and in um warns about inconsistent
units at every layer added, and converts nothing between them anyway.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..decode.grid import LensletGrid

__all__ = [
    "MIN_POINT_SIZE_UM",
    "UNCERTAINTY_SIGMAS",
    "LayerData",
    "cells_layer",
    "is_cells_table",
    "lattice_layer",
    "lattice_nodes_px",
    "raw_layer",
    "central_view_layer",
    "mosaic_layer",
]

#: ``(data, kwargs, layer_type)``: what napari readers, sample data and widgets return.
LayerData = tuple[Any, dict, str]

#: Points are drawn with a diameter of this many standard errors (lateral) ...
UNCERTAINTY_SIGMAS = 6.0
#: ... but never smaller than this (um), so that every cell stays visible.
MIN_POINT_SIZE_UM = 5.0
#: Metadata key under which layers carry lfmloc's objects (the grid, the table's source).
META = "lfmloc"


def is_cells_table(columns) -> bool:
    """Whether a table's columns are lfmloc's cells (or truth) table: ``x_um, y_um, z_um``."""
    return {"x_um", "y_um", "z_um"} <= set(columns)


def _point_sizes_um(table: dict[str, np.ndarray], n: int) -> np.ndarray:
    """Diameters (um): ``UNCERTAINTY_SIGMAS`` lateral standard errors, at least the minimum;
    a table without standard errors (a truth table) draws the cells' diameter."""
    if "x_sig_um" in table and "y_sig_um" in table:
        sig = np.sqrt((table["x_sig_um"] ** 2 + table["y_sig_um"] ** 2) / 2.0)
        size = UNCERTAINTY_SIGMAS * np.nan_to_num(sig, nan=0.0)
    elif "radius_um" in table:
        size = 2.0 * table["radius_um"]
    else:
        size = np.zeros(n)
    return np.maximum(size, MIN_POINT_SIZE_UM)


def cells_layer(
    table: dict[str, np.ndarray], name: str = "cells (um)", *, truth: bool = False
) -> LayerData:
    """A Points layer of a cells table (``cells.csv``, or ``truth.csv`` with ``truth``).

    Parameters
    ----------
    table : dict of str to ndarray
        Columns ``x_um, y_um, z_um`` (sensor frame, um) and any others (they become the
        layer's ``features``); a ``frame`` column adds a leading time axis.
    name : str
        Layer name (with its unit).
    truth : bool
        Draw hollow rings (a ground truth to compare with) instead of filled points.

    Returns
    -------
    (data, kwargs, "points")
        ``data`` of shape (n, 3) ``(z_um, y_um, x_um)``, or (n, 4) with the frame first;
        the depth ``z_um`` is the face (or ring) colour, the size the lateral
        uncertainty (:data:`UNCERTAINTY_SIGMAS` standard errors, at least
        :data:`MIN_POINT_SIZE_UM`).

    Examples
    --------
    >>> data, kw, kind = cells_layer({"x_um": [1.0], "y_um": [2.0], "z_um": [-3.0]})
    >>> kind, data.tolist(), kw["axis_labels"]
    ('points', [[-3.0, 2.0, 1.0]], ('z', 'y', 'x'))
    """
    cols = {k: np.asarray(v, dtype=float).reshape(-1) for k, v in table.items()}
    n = len(cols["x_um"])
    data = np.column_stack([cols["z_um"], cols["y_um"], cols["x_um"]]).reshape(n, 3)
    labels: tuple[str, ...] = ("z", "y", "x")
    if "frame" in cols:
        data = np.column_stack([cols["frame"], data]).reshape(n, 4)
        labels = ("frame",) + labels
    z = cols["z_um"]
    limits = (float(z.min()), float(z.max())) if n else (-1.0, 1.0)
    if limits[1] - limits[0] < 1e-6:
        limits = (limits[0] - 1.0, limits[1] + 1.0)
    colour = {
        "face_color": "z_um",
        "face_colormap": "turbo",
        "face_contrast_limits": limits,
        "border_color": "white",
        "border_width": 0.1,
    }
    if truth:
        colour = {
            "face_color": "transparent",
            "border_color": "z_um",
            "border_colormap": "turbo",
            "border_contrast_limits": limits,
            "border_width": 0.15,
        }
    kwargs = {
        "name": name,
        "features": cols,
        "size": _point_sizes_um(cols, n),
        "axis_labels": labels,
        "symbol": "ring" if truth else "disc",
        "metadata": {META: {"kind": "truth" if truth else "cells"}},
        **colour,
    }
    return data, kwargs, "points"


def lattice_nodes_px(grid: LensletGrid, shape: tuple[int, int]) -> np.ndarray:
    """Sensor ``(row, col)`` (px) of every lenslet centre that lies on a sensor of ``shape``.

    >>> g = LensletGrid((10.0, 10.0), 0.0, (24.5, 24.5))
    >>> lattice_nodes_px(g, (50, 50)).shape
    (25, 2)
    """
    kr, lr = grid.lenslet_range(tuple(shape), whole=False)
    kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
    r, c = grid.lenslet_to_sensor(kk.ravel(), ll.ravel())
    rows, cols = shape
    inside = (r >= -0.5) & (r <= rows - 0.5) & (c >= -0.5) & (c <= cols - 0.5)
    return np.column_stack([r[inside], c[inside]])


def lattice_layer(
    grid: LensletGrid, shape: tuple[int, int], name: str = "lattice (px)", source: str = ""
) -> LayerData:
    """A Points layer of the lenslet centres in sensor pixels; its ``metadata["lfmloc"]``
    holds the grid (``grid.json``'s layout) for the Localize widget."""
    nodes = lattice_nodes_px(grid, shape)
    kwargs = {
        "name": name,
        "size": max(1.0, 0.2 * float(np.mean(grid.pitch_px))),
        "face_color": "cyan",
        "border_width": 0.0,
        "opacity": 0.8,
        "axis_labels": ("y", "x"),
        "metadata": {
            META: {
                "kind": "lattice",
                "grid": grid.to_dict(),
                "source": source,
                "shape_px": [int(shape[0]), int(shape[1])],
            }
        },
    }
    return nodes, kwargs, "points"


def raw_layer(data: np.ndarray, name: str, source: str = "") -> LayerData:
    """An Image layer of a raw frame ``(rows, cols)`` or stack ``(frames, rows, cols)``, px."""
    labels = ("y", "x") if data.ndim == 2 else ("frame", "y", "x")
    kwargs = {
        "name": name,
        "colormap": "gray",
        "axis_labels": labels,
        "metadata": {META: {"kind": "raw", "source": source}},
    }
    return data, kwargs, "image"


def central_view_layer(lightfield, name: str = "central view (um)") -> LayerData:
    """An Image layer of the central sub-aperture view, placed in the specimen frame (um).

    Pixel ``(a, b)`` of the view is lenslet ``first_lenslet + (a, b)``; an affine
    transform puts it at that lenslet's centre in um (``y`` rows, ``x`` columns),
    so the view lies under the cells, rotated with the grid.
    """
    c = lightfield.n_angular // 2
    view = np.asarray(lightfield.view(c, c), dtype=np.float32)
    y0, x0, dy_a, dy_b, dx_a, dx_b = _lenslet_affine_um(lightfield)
    affine = np.array([[dy_a, dy_b, y0], [dx_a, dx_b, x0], [0.0, 0.0, 1.0]])
    kwargs = {
        "name": name,
        "colormap": "magma",
        "affine": affine,
        "axis_labels": ("y", "x"),
        "blending": "additive",  # in 3D, cells behind the view's plane show through
        "metadata": {META: {"kind": "central view"}},
    }
    return view, kwargs, "image"


def _lenslet_affine_um(lightfield) -> tuple[float, ...]:
    """``y, x`` (um) of view pixel (0, 0) and their steps per view row ``a`` and column ``b``."""
    from ..decode.grid import sensor_px_to_specimen

    k0, l0 = lightfield.first_lenslet
    r, c = lightfield.grid.lenslet_to_sensor(
        np.array([k0, k0 + 1, k0], float), np.array([l0, l0, l0 + 1], float)
    )
    x, y = sensor_px_to_specimen(lightfield.optics, r, c)
    return (
        float(y[0]),
        float(x[0]),
        float(y[1] - y[0]),
        float(y[2] - y[0]),
        float(x[1] - x[0]),
        float(x[2] - x[0]),
    )


def mosaic_layer(lightfield, name: str = "views mosaic") -> LayerData:
    """An Image layer of all views tiled (block ``(i, j)`` is view ``(i, j)``), hidden at first:
    it is not in the specimen frame."""
    mosaic = np.asarray(lightfield.mosaic(), dtype=np.float32)
    kwargs = {
        "name": name,
        "colormap": "magma",
        "visible": False,
        "metadata": {META: {"kind": "views mosaic"}},
    }
    return mosaic, kwargs, "image"
