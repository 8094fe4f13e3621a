"""The noise-free expected image of a table of cells or beads (``lfmloc render``).

:func:`render_cells` checks a table of sources (``x_um, y_um, z_um, brightness``,
optionally ``radius_um`` or ``model_radius_um`` and ``frame``) against the optics,
the lenslet grid and the sensor, then renders them with the simulator's wave-optics
forward model (:func:`lfmloc.forward.simulate.simulate` without camera or
scattering), in detected photons per camera pixel.

One call renders one frame: a table holding several frames needs ``frame``, since
an image summing every frame's cells matches no recorded frame.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from ..decode.grid import LensletGrid, specimen_to_sensor_px
from ..errors import InputError
from ..optics import Microscope
from .sampling import check_depths_in_model
from .simulate import MAX_SIMULATED_SIDE_PX, Scene, simulate

__all__ = ["Rendering", "OffSensorWarning", "render_cells", "select_frame", "REQUIRED_COLUMNS"]

#: Columns a table of sources must have.
REQUIRED_COLUMNS = ("x_um", "y_um", "z_um", "brightness")


class OffSensorWarning(UserWarning):
    """Sources whose image lies off the sensor: they add little or no light."""


class Rendering(NamedTuple):
    """What :func:`render_cells` made.

    Attributes
    ----------
    expected : ndarray, shape (rows, cols), float32
        Expected detected photons per camera pixel.
    n_sources, n_points : int
        Sources rendered, and how many of them are points (radius 0).
    n_off_sensor : int
        Sources whose centre images off the sensor.
    frame : int or None
        The table's frame rendered (None for a table without frames).
    """

    expected: np.ndarray
    n_sources: int
    n_points: int
    n_off_sensor: int
    frame: int | None


def select_frame(
    table: dict[str, np.ndarray], frame: int | None, source: str = "the table"
) -> tuple[dict[str, np.ndarray], int | None]:
    """The rows of one frame of ``table`` (columns of equal length).

    A table without a ``frame`` column is one frame (``frame`` must then be None);
    a table with one frame gives it whatever ``frame`` is None; a table with
    several needs ``frame``, which must be one of its frames.

    Returns
    -------
    rows, frame : dict of ndarray, int or None
        The frame's rows and its number.
    """
    if "frame" not in table:
        if frame is not None:
            raise InputError(f"{source} has no frame column; drop the frame ({frame})")
        return table, None
    frames = np.unique(table["frame"])
    if frame is None:
        if frames.size > 1:
            raise InputError(
                f"{source} holds {frames.size} frames ({_list(frames)}); choose one "
                "(--frame N): one expected image per frame"
            )
        if frames.size == 0:
            return table, None
        frame = int(frames[0])
    if frame not in frames:
        raise InputError(f"{source} has no frame {frame}; its frames are {_list(frames)}")
    keep = table["frame"] == frame
    return {k: v[keep] for k, v in table.items()}, int(frame)


def _list(frames: np.ndarray, n: int = 6) -> str:
    f = [str(int(v)) for v in frames]
    return ", ".join(f) if len(f) <= n else f"{', '.join(f[:3])}, ..., {', '.join(f[-2:])}"


def render_cells(
    optics: Microscope,
    table: dict[str, np.ndarray],
    grid: LensletGrid,
    *,
    sensor_shape_px: tuple[int, int] | None = None,
    radius_um: float = 5.0,
    frame: int | None = None,
    source: str = "the table",
    progress: bool = False,
) -> Rendering:
    """The expected image (photons per pixel) of the sources of one frame of ``table``.

    Parameters
    ----------
    optics : Microscope
    table : dict of ndarray
        Columns ``x_um, y_um, z_um`` (sensor frame, um, z > 0 deeper), ``brightness``
        (detected photons, >= 0), optionally ``radius_um`` (um, 0 for a point; else
        ``model_radius_um``, the radius ``lfmloc localize`` fitted, else
        ``radius_um`` below) and ``frame``.
    grid : LensletGrid
        The lenslet grid on the sensor.
    sensor_shape_px : (int, int), optional
        Sensor (rows, cols); default the optics' sensor.
    radius_um : float
        Radius (um) of sources when the table has no radius column; 0 renders points.
    frame : int, optional
        The frame to render (:func:`select_frame`).
    source : str
        How messages name the table (its file).
    progress : bool
        Show progress bars.

    Returns
    -------
    Rendering

    Raises
    ------
    InputError
        Missing columns, non-finite values, negative brightness or radius, a frame
        the table lacks (or none chosen of several), a sensor beyond
        :data:`~lfmloc.forward.simulate.MAX_SIMULATED_SIDE_PX`, or depths beyond
        the wave-optics model. An :class:`OffSensorWarning` names how many
        sources image off the sensor.
    """
    missing = [k for k in REQUIRED_COLUMNS if k not in table]
    if missing:
        raise InputError(f"{source} lacks the column(s) {', '.join(missing)}")
    if not (np.isfinite(radius_um) and radius_um >= 0):
        raise InputError(f"radius_um = {radius_um} must be >= 0 (um; 0 for points)")
    shape = optics.sensor_shape_px if sensor_shape_px is None else sensor_shape_px
    shape = (int(shape[0]), int(shape[1]))
    if max(shape) > MAX_SIMULATED_SIDE_PX:
        raise InputError(
            f"a {shape[0]} x {shape[1]} px sensor is larger than lfmloc renders "
            f"({MAX_SIMULATED_SIDE_PX} px per side)"
        )
    t, frame = select_frame(table, frame, source)
    n = len(t["x_um"])
    if "radius_um" in t:
        radius = np.asarray(t["radius_um"], float)
    elif "model_radius_um" in t:
        radius = np.asarray(t["model_radius_um"], float)
    else:
        radius = np.full(n, float(radius_um))
    columns = {k: np.asarray(t[k], float) for k in REQUIRED_COLUMNS}
    for name, col in (*columns.items(), ("radius_um", radius)):
        if not np.all(np.isfinite(col)):
            raise InputError(f"{source}: column {name} has non-finite values")
    bright = columns["brightness"]
    if np.any(bright < 0):
        bad = int(np.sum(bright < 0))
        raise InputError(
            f"{source}: {bad} source(s) have a negative brightness (as low as "
            f"{bright.min():g}); brightness is detected photons, >= 0"
        )
    if np.any(radius < 0):
        raise InputError(f"{source}: radius_um has negative values; give >= 0 (0: a point)")
    sized = optics.replace(sensor_shape_px=shape)
    check_depths_in_model(sized, np.abs(columns["z_um"]) + radius, f"{source}'s depths")
    rows, cols = specimen_to_sensor_px(sized, columns["x_um"], columns["y_um"])
    off = (rows < -0.5) | (rows > shape[0] - 0.5) | (cols < -0.5) | (cols > shape[1] - 0.5)
    n_off = int(np.sum(off))
    if n_off:
        h, w = sized.field_of_view_um
        warnings.warn(
            f"{n_off} of {n} sources lie off the {shape[0]} x {shape[1]} px sensor (beyond "
            f"x, y = +-{w / 2:.0f}, +-{h / 2:.0f} um); they add little or no light",
            OffSensorWarning,
            stacklevel=2,
        )
    scene = Scene(columns["x_um"], columns["y_um"], columns["z_um"], radius, bright)
    sim = simulate(
        optics, scene, None, grid=grid, sensor_shape_px=shape, camera=None, progress=progress
    )
    return Rendering(
        np.asarray(sim.expected, np.float32), n, int(np.sum(radius == 0)), n_off, frame
    )
