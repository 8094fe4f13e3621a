"""What the widgets run, without Qt: the library's calibration and localization, the same
functions the command line calls (:func:`lfmloc.data.check_grid_pitch`,
:func:`lfmloc.localize.settings_from_options`, :func:`lfmloc.data.camera_from`,
:func:`lfmloc.localize.localize_stack`).

:func:`localize_frames` is a generator, so that a napari ``thread_worker`` can
report its progress and stop it between two steps (models, then each frame).
"""

from __future__ import annotations

import warnings
from collections.abc import Generator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..decode.grid import LensletGrid
from ..errors import InputError
from ..optics import Microscope

__all__ = [
    "load_optics",
    "calibrate_image",
    "localize_settings",
    "camera_from",
    "LocalizeOutput",
    "localize_frames",
]


def load_optics(preset: str = "song2020", toml: str | Path | None = None) -> Microscope:
    """The instrument: a TOML file (``lfmloc optics --write``) if given, else the preset."""
    if toml not in (None, "") and str(toml) != ".":
        return Microscope.from_toml(toml)
    return Microscope.preset(preset)


def calibrate_image(
    image: np.ndarray, optics: Microscope, *, from_data: bool = False
) -> tuple[LensletGrid, object, list[str]]:
    """The lenslet grid of a white image (or of data), as ``lfmloc calibrate`` finds it.

    Returns
    -------
    grid : LensletGrid
    report : CalibrationReport
        ``residual_rms_px``, ``n_lenslets_fitted``, ...
    warnings : list of str
        What the calibration warned about (a pitch off the optics', micro-images that do
        not fill the pitch as the optics predict).
    """
    from ..data import check_grid_pitch
    from ..decode.calibrate import calibrate_grid

    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 3:  # a stack: its mean, as --from-data does
        img = img.mean(axis=0)
    sized = optics.replace(sensor_shape_px=img.shape)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid, report = calibrate_grid(img, sized, from_data=from_data)
        if not from_data:
            from ..decode.microimage import check_fill, measure_micro_images

            check_fill(measure_micro_images(img, grid, sized).fill, sized, "the white image")
    check_grid_pitch(grid, sized, "the calibrated grid")
    return grid, report, [str(w.message) for w in caught]


def localize_settings(
    *,
    kind: str = "ball",
    radius_um: float | None = None,
    depths_um: tuple[float, float, float] | None = None,
    horizontal_only: bool = False,
    no_refine: bool = False,
    **changes,
):
    """The :class:`~lfmloc.localize.Settings` of the form
    (:func:`~lfmloc.localize.settings_from_options`: what is not given takes its default;
    ``changes``: any other setting, e.g. ``purify="svd"``).

    >>> s = localize_settings(kind="ball", radius_um=5.0, depths_um=(-10.0, 10.0, 1.0))
    >>> s.depth_min_um, s.depth_max_um, s.radius_um
    (-10.0, 10.0, 5.0)
    """
    from ..localize.settings import settings_from_options

    if horizontal_only:
        changes["epis"] = "horizontal"
    if no_refine:
        changes["refine"] = False
    return settings_from_options(kind=kind, radius_um=radius_um, depths_um=depths_um, **changes)


def camera_from(
    dtype: np.dtype | None,
    offset_adu: float | None = None,
    gain_e_per_adu: float | None = None,
    read_noise_e: float | None = None,
) -> tuple[Camera, dict]:
    """The camera (and where each value came from) as ``lfmloc localize`` builds it: what is
    not given is the simulator's camera, listed under ``"assumed"``."""
    from .. import data

    choice = data.camera_from(
        dtype, offset_adu=offset_adu, gain_e_per_adu=gain_e_per_adu, read_noise_e=read_noise_e
    )
    return choice.camera, choice.source


@dataclass(eq=False)
class LocalizeOutput:
    """What a localization run hands the viewer.

    Attributes
    ----------
    table : dict of str to ndarray
        ``cells.csv``'s columns (``frame`` first for a stack).
    lightfield : LightField or None
        The first localized frame's decoded light field (views, mosaic).
    failed_frames : list of (int, str)
        Frames skipped, with the reason.
    n_frames : int
    stopped : bool
        Whether the run was stopped before its last frame.
    """

    table: dict[str, np.ndarray]
    lightfield: object | None
    failed_frames: list[tuple[int, str]] = field(default_factory=list)
    n_frames: int = 1
    stopped: bool = False


class _Float64Frames:
    """A stack's frames as float64, one at a time (as the viewer's layers hold any dtype)."""

    def __init__(self, stack: np.ndarray) -> None:
        self._stack = stack

    def __len__(self) -> int:
        return len(self._stack)

    def __getitem__(self, i: int) -> np.ndarray:
        return self._stack[i].astype(np.float64)


def localize_frames(
    frames: np.ndarray,
    grid: LensletGrid,
    optics: Microscope,
    settings,
    camera: Camera,
    *,
    log=None,
) -> Generator[tuple[str, int, int], None, LocalizeOutput]:
    """Localize a frame ``(rows, cols)`` or every frame of a stack ``(frames, rows, cols)``.

    Yields ``(stage, done, total)`` after the models and after each frame (where the run
    can be stopped), and returns a :class:`LocalizeOutput`. A frame of a stack that cannot
    be localized is skipped and listed, as ``lfmloc localize`` does; a single frame that
    cannot be localized raises :class:`~lfmloc.errors.InputError`.
    """
    from ..data import check_grid_pitch
    from ..forward import check_depths_in_model
    from ..localize import localize_stack, prepare

    stack = np.asarray(frames)
    if stack.ndim not in (2, 3):
        raise InputError(f"the image has shape {stack.shape}; expected a frame or a stack")
    single = stack.ndim == 2
    if single:
        stack = stack[None]
    shape = tuple(stack.shape[1:])
    sized = optics.replace(sensor_shape_px=shape)
    check_grid_pitch(grid, sized, "the lattice")
    grid = grid.recentred(shape)
    reach = max(abs(settings.depth_min_um), abs(settings.depth_max_um)) + settings.radius_um
    check_depths_in_model(sized, [reach], "the depths (with the cells' radius)")
    n = len(stack)
    yield ("models", 0, n)
    models = prepare(sized, settings, log=log)
    yield ("frames", 0, n)
    columns: dict[str, list] = {}
    failed: list[tuple[int, str]] = []
    first = None
    results = localize_stack(
        _Float64Frames(stack), models, grid, camera, keep_first=True, skip_failed=not single
    )
    for r in results:
        if r.localization is None:
            failed.append((r.index, r.error))
        else:
            first = r.localization if first is None else first
            rows = r.table() if not single else r.localization.table()
            for k, v in rows.items():
                columns.setdefault(k, []).append(np.asarray(v, dtype=float))
        yield ("frames", r.index + 1, n)
    table = {k: np.concatenate(v) for k, v in columns.items()}
    if not table:
        table = {k: np.zeros(0) for k in ("x_um", "y_um", "z_um")}
    return LocalizeOutput(table, first.lightfield if first is not None else None, failed, n)
