"""What a run reads, checked before any work: the frames, the lenslet grid, the camera.

:func:`open_data` opens a recording (or a frame) lazily and checks it against
the lenslet grid (a ``grid.json`` or a white image to calibrate one from), the
depths of the settings and the camera; it returns an :class:`OpenedData`, whose
:meth:`~OpenedData.record` is what the sidecars store about the data. With a
white image the optics are the effective ones
(:func:`lfmloc.decode.effective.effective_optics`): the white image's
micro-images fix the lenslet focal length (or, pinned, the NA) before the depths
are checked and the models are built.
:func:`camera_from` builds the camera from what is known about it and says
where each value came from. The messages name the command line's flags
(``--grid``, ``--offset-adu``), which the library's keyword arguments mirror.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import io as lio
from .camera import Camera, dark_statistics
from .errors import InputError, LfmlocError
from .optics import Microscope

__all__ = [
    "PITCH_TOLERANCE",
    "CameraChoice",
    "camera_from",
    "check_dark_shape",
    "check_grid_pitch",
    "load_grid",
    "calibrated_grid",
    "white_effective_optics",
    "OpenedData",
    "open_data",
]

#: A grid whose pitch is this far (relative) from the optics' pixels per lenslet is refused.
PITCH_TOLERANCE = 0.05


@dataclass
class CameraChoice:
    """A camera and where each of its values came from.

    Attributes
    ----------
    camera : Camera
    source : dict
        For the sidecar: each value's origin (``"offset_adu": "--offset-adu"``, a dark
        frame, ...); the values assumed from the simulator's camera are listed under
        ``"assumed"``.
    """

    camera: Camera
    source: dict = field(default_factory=lambda: {"assumed": []})

    def lines(self) -> list[str]:
        """The camera in one line, and a warning line when values were assumed."""
        lines = [f"camera: {self.camera.describe()}"]
        if self.source["assumed"]:
            lines.append(
                "warning: assumed the simulator's camera for "
                + ", ".join(self.source["assumed"])
                + "; give --offset-adu (or --dark), --gain-e-per-adu and --read-noise-e for "
                "real data"
            )
        return lines


def camera_from(
    dtype: np.dtype | None = None,
    *,
    offset_adu: float | None = None,
    dark: str | Path | None = None,
    gain_e_per_adu: float | None = None,
    read_noise_e: float | None = None,
    saturation_adu: int | None = None,
    shape: tuple[int, int] | None = None,
) -> CameraChoice:
    """The camera from what is known about it; what is not given (None) is the simulator's
    camera, listed as assumed.

    Parameters
    ----------
    dtype : numpy dtype, optional
        The frames' data type: an integer type's maximum (at most 65535) is the saturation
        level when ``saturation_adu`` is not given.
    offset_adu, gain_e_per_adu, read_noise_e : float, optional
        Offset (ADU), photo-electrons per ADU, read noise (electrons rms).
    dark : path, optional
        A dark frame or stack (instead of ``offset_adu``): the median over its pixels of
        each pixel's mean is the offset and, unless ``read_noise_e`` is given, its spread
        the read noise (:func:`lfmloc.camera.dark_statistics`).
    saturation_adu : int, optional
    shape : (int, int), optional
        The data's frame size ``(rows, cols)`` px: a dark frame of another size is refused
        (one line naming both) before it is read.

    Examples
    --------
    >>> choice = camera_from(np.dtype(np.uint16), offset_adu=100.0)
    >>> choice.camera.offset_adu, choice.source["assumed"]
    (100.0, ['gain_e_per_adu', 'read_noise_e'])
    """
    default = Camera()
    source: dict = {"assumed": []}
    offset, read = offset_adu, read_noise_e
    if dark is not None:
        if offset is not None:
            raise LfmlocError("give either --dark or --offset-adu, not both")
        if shape is not None:
            check_dark_shape(dark, shape)
        stats = dark_statistics(dark)
        offset = stats.offset_adu
        source["offset_adu"] = f"dark frame {dark} (median of {stats.n_frames} frame(s))"
        if read is None:
            read = stats.spread_adu * (gain_e_per_adu or default.gain_e_per_adu)
            source["read_noise_e"] = (
                f"dark frames {dark} (median temporal spread)"
                if stats.n_frames > 1
                else f"dark frame {dark} (spatial spread: an upper bound)"
            )
    elif offset is not None:
        source["offset_adu"] = "--offset-adu"
    gain = gain_e_per_adu
    if gain is not None:
        source["gain_e_per_adu"] = "--gain-e-per-adu"
    if read is not None and "read_noise_e" not in source:
        source["read_noise_e"] = "--read-noise-e"
    for name, v in (("offset_adu", offset), ("gain_e_per_adu", gain), ("read_noise_e", read)):
        if v is None:
            source["assumed"].append(name)
    max_adu = saturation_adu
    if max_adu is None:
        max_adu = 65535
        if dtype is not None and np.issubdtype(dtype, np.integer):
            max_adu = int(min(np.iinfo(dtype).max, 65535))
        source["max_adu"] = "the file's data type"
    cam = Camera(
        offset_adu=default.offset_adu if offset is None else offset,
        gain_e_per_adu=default.gain_e_per_adu if gain is None else gain,
        read_noise_e=default.read_noise_e if read is None else read,
        max_adu=max_adu,
    )
    return CameraChoice(cam, source)


def check_dark_shape(dark: str | Path, shape: tuple[int, int]) -> None:
    """Refuse a dark frame whose frames are not the data's ``(rows, cols)`` px (a one-line
    :class:`InputError` naming both sizes)."""
    got = tuple(lio.image_info(dark).shape)
    if got != tuple(shape):
        raise InputError(
            f"the dark frame {dark} is {got[0]} x {got[1]} px but the data {shape[0]} x "
            f"{shape[1]}; record the dark frame with the same camera settings (size, binning)"
        )


# ----------------------------------------------------------------------------- the grid
def check_grid_pitch(grid, optics: Microscope, source: str) -> None:
    """Refuse a grid whose pitch is more than :data:`PITCH_TOLERANCE` off the optics'
    pixels per lenslet (a one-line error naming ``source``)."""
    want = optics.pixels_per_lenslet
    for p in grid.pitch_px:
        if abs(p - want) > PITCH_TOLERANCE * want:
            raise LfmlocError(
                f"{source}: lenslet pitch {p:.3f} px is not the optics' {want:.3f} pixels per "
                "lenslet; check the optics (pixel size, lenslet pitch, relay) or the grid"
            )


def load_grid(path: str | Path, shape: tuple[int, int], optics: Microscope, what: str = "the data"):
    """A grid.json, checked against the frame size ``(rows, cols)`` px and the optics' pitch
    (one-line errors naming the file)."""
    from .decode.grid import LensletGrid

    try:
        grid = LensletGrid.from_dict(lio.read_json(path))
    except InputError as exc:
        msg = str(exc)
        raise LfmlocError(msg if str(path) in msg else f"{path}: {msg}") from None
    check_grid_pitch(grid, optics, str(path))
    expected = grid.recentred(tuple(shape)).lenslets
    if grid.lenslets != (0, 0) and tuple(grid.lenslets) != tuple(expected):
        raise LfmlocError(
            f"{path} describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets but {what} "
            f"({shape[0]} x {shape[1]} px) holds {expected[0]} x {expected[1]}; was the grid "
            "made for another camera or binning?"
        )
    return grid


def calibrated_grid(white_path: str | Path, shape: tuple[int, int], optics: Microscope):
    """The grid from a white image of the same size ``(rows, cols)`` px."""
    return _white_and_grid(white_path, shape, optics)[1]


def _white_and_grid(white_path: str | Path, shape: tuple[int, int], optics: Microscope):
    """The white image (ADU) and the grid calibrated on it."""
    from .decode.calibrate import calibrate_grid

    white, _ = lio.read_image(white_path)
    if white.shape != tuple(shape):
        raise LfmlocError(
            f"the white image is {white.shape[0]} x {white.shape[1]} px but the data "
            f"{shape[0]} x {shape[1]}; use a white image from the same camera set-up"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        grid, _ = calibrate_grid(white, optics.replace(sensor_shape_px=tuple(shape)))
    check_grid_pitch(grid, optics, str(white_path))
    return white, grid


def white_effective_optics(white: np.ndarray, grid, optics: Microscope, *, fixed: bool = False):
    """The effective optics of a white image (:func:`lfmloc.decode.effective.effective_optics`),
    measured on as many tiles as hold enough whole micro-images (4, 2 or 1 per side).

    Parameters
    ----------
    white : ndarray, shape (rows, cols)
        The white image (ADU), of ``optics.sensor_shape_px``.
    grid : LensletGrid
        Its grid.
    optics : Microscope
        The optics as given; their :attr:`~lfmloc.optics.Microscope.pinned` parameters stay.
    fixed : bool
        Pin every parameter: the fill is measured and compared, the optics stay as given.

    Returns
    -------
    EffectiveOptics or None
        None when no tiling of the frame holds 9 whole micro-images (a frame of a few
        lenslets): the optics stay as given.
    """
    from .decode.effective import ADJUSTABLE, FILL_TILES, effective_optics

    pin = ADJUSTABLE if fixed else None
    for tiles in sorted({FILL_TILES, 2, 1}, reverse=True):
        try:
            return effective_optics(white, grid, optics, pin=pin, tiles=tiles)
        except InputError as exc:
            if "whole micro-images" not in str(exc):
                raise
    return None


# ----------------------------------------------------------------------------- the data
@dataclass(eq=False)
class OpenedData:
    """A recording opened for a run, with what it is read with.

    Attributes
    ----------
    frames : lfmloc.io.FrameSource
        The frames, read lazily (close it, or use the record as a context manager).
    optics : Microscope
        The instrument, sized to the frames (``sensor_shape_px``).
    grid : LensletGrid
    grid_source : str
        The grid.json or white image it came from.
    camera : Camera
    camera_source : dict
        Where each camera value came from (:class:`CameraChoice`).
    path : str
        The recording's path as given.
    effective : EffectiveOptics or None
        What the white image said about the optics (``optics`` are its
        :attr:`~lfmloc.decode.effective.EffectiveOptics.optics`); None with a grid.json.
    """

    frames: lio.FrameSource
    optics: Microscope
    grid: object
    grid_source: str
    camera: Camera
    camera_source: dict
    path: str = ""
    effective: object = None

    @property
    def shape(self) -> tuple[int, int]:
        """A frame's ``(rows, cols)`` in pixels."""
        return tuple(self.frames.info.shape)

    def record(self) -> dict:
        """The sidecar's record of what the data were read with: grid, optics, camera."""
        rec = {
            "grid_source": self.grid_source,
            "grid": self.grid.to_dict(),
            "optics": self.optics.to_dict(),
            "camera": self.camera.to_dict(),
            "camera_source": self.camera_source,
        }
        if self.effective is not None:
            rec["effective_optics"] = self.effective.to_dict()
        return rec

    def close(self) -> None:
        self.frames.close()

    def __enter__(self) -> OpenedData:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_data(
    path: str | Path,
    optics: Microscope,
    settings,
    *,
    grid: str | Path | None = None,
    white: str | Path | None = None,
    camera: CameraChoice | dict | None = None,
    fixed_optics: bool = False,
) -> OpenedData:
    """Open the frames of ``path`` lazily and check them, before any work, against the
    lenslet grid (``grid``, a grid.json, or ``white``, a white image to calibrate one from:
    one of the two), the depths of ``settings`` (with the cells' largest radius) and the
    camera.

    Parameters
    ----------
    path : path
        A frame or a recording (what :class:`lfmloc.io.FrameSource` reads).
    optics : Microscope
    settings : lfmloc.localize.Settings
    grid, white : path, optional
    camera : CameraChoice or dict, optional
        The camera, or the keyword arguments of :func:`camera_from` (the frames' data
        type is added); default: the simulator's camera, assumed.
    fixed_optics : bool
        With ``white``: keep the optics as given (the fill is still measured and recorded);
        default False: the effective optics of the white image (:func:`white_effective_optics`;
        the optics' ``pinned`` parameters stay).

    Returns
    -------
    OpenedData
    """
    from .forward import check_depths_in_model

    frames = lio.FrameSource(path)
    try:
        if (white is None) == (grid is None):
            raise LfmlocError("give either --white WHITE.tif or --grid grid.json (one of the two)")
        shape = tuple(frames.info.shape)
        sized = optics.replace(sensor_shape_px=shape)
        reach = max(abs(settings.depth_min_um), abs(settings.depth_max_um)) + settings.max_radius_um
        effective = None
        if grid is not None:
            check_depths_in_model(sized, [reach], "--depths-um (with the cells' radius)")
            lattice, grid_source = load_grid(grid, shape, optics), str(grid)
        else:
            image, lattice = _white_and_grid(white, shape, optics)
            grid_source = str(white)
            effective = white_effective_optics(image, lattice, sized, fixed=fixed_optics)
            if effective is not None:
                sized = effective.optics
            check_depths_in_model(sized, [reach], "--depths-um (with the cells' radius)")
        if not isinstance(camera, CameraChoice):
            camera = camera_from(frames.info.dtype, shape=shape, **(camera or {}))
    except BaseException:
        frames.close()
        raise
    return OpenedData(
        frames, sized, lattice, grid_source, camera.camera, camera.source, str(path), effective
    )
