"""Frames that other software has already rectified: the grid and optics they imply.

A recording may come already resampled so that the lenslets are axis-aligned
and every lenslet covers a whole number of pixels (15 or 19, say), often 8-bit
and background-subtracted, with no white image to calibrate from. Such a frame
is a sensor of its own: its pixel, referred to the lenslets, is the lenslet
pitch at the sensor over the pixels per lenslet (``lenslet_pitch_um *
relay_magnification / px_per_lenslet``), and its lenslet grid has an integer
pitch and no rotation. What the frame does not say is where, inside each
``p x p`` patch, the lenslet centre lies (the resampling software need not
centre it on the patch's middle pixel), nor how far the micro-images fill the
pitch.

:func:`rectified_input` measures both from the frame itself. The mean
micro-image over the frame is the image of the objective's pupil behind every
lenslet, lit by whatever light the specimen sends (diffuse background, cells at
all depths): the centroid of its disc at half maximum (per tile of the frame,
:func:`lfmloc.decode.microimage.measure_micro_images`) is the lenslet centre,
and the disc's diameter is the fill, from which
:func:`lfmloc.decode.effective.effective_optics` solves the lenslet focal length
that explains it.

A frame's fill is a noisier reading than a white image's: the pupil is lit
unevenly by the specimen (bright cells near the native plane pile light at the
micro-image's centre, a cell off to one side lights one side of the pupil), so
the disc's half-maximum edge moves with the scene. The tile-to-tile spread in
the record measures the part that varies across the frame, not a bias shared
by all tiles; a white image of the instrument, where one exists, is the better
reading.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..optics import Microscope
from .effective import FILL_TILES, EffectiveOptics, effective_optics
from .grid import LensletGrid
from .microimage import measure_micro_images

__all__ = ["RectifiedInput", "rectified_input", "MIN_LENSLETS", "CENTRE_PASSES"]

#: Whole patches (lenslets) needed along each side of the frame.
MIN_LENSLETS = 4

#: Passes of the centre measurement: each measures the disc's offset from the current
#: guess; the second measures with the disc inside its own cell (the first guess, the
#: patch's middle, may cut the disc where the centre lies far from it).
CENTRE_PASSES = 2


@dataclass(frozen=True)
class RectifiedInput:
    """What an already rectified frame implies (:func:`rectified_input`).

    Attributes
    ----------
    grid : LensletGrid
        The frame's lenslet grid: pitch ``(px_per_lenslet, px_per_lenslet)``, rotation 0,
        origin on the lenslet centre nearest the frame's centre (frame px, row, col);
        ``lenslets`` counts the whole lenslets on the frame (one fewer per axis than the
        patches where the centre lies off the patch's middle).
    optics : Microscope
        The given optics with the frame's pixel: ``pixel_size_um = lenslet_pitch_um *
        relay_magnification / px_per_lenslet`` and ``sensor_shape_px`` the frame's shape;
        every other parameter as given.
    effective : EffectiveOptics
        The frame's micro-image fill against ``optics``' and the effective optics that
        explain it (``effective.optics``: the lenslet focal length changed, or the NA where
        the focal length is pinned); read from the frame, not a white image (see the
        module's notes).
    px_per_lenslet : int
        Pixels per lenslet along each axis (the patch size).
    patches : (int, int)
        Patches (rows, cols) the frame is made of.
    centre_px : (float, float)
        Where the lenslet centre lies inside each patch: (row, col) frame px from the
        patch's first pixel's centre; ``(p - 1) / 2`` is the middle pixel.
    centre_sig_px : (float, float)
        The centre's standard error (px): the spread of the per-tile centres over the
        square root of their number; 0 when the centre was given.
    centre_measured : bool
        Whether the centre was measured from the frame (False: given by the caller).
    n_tiles : int
        Tiles of the frame whose disc centre was measured (0 when the centre was given).
    """

    grid: LensletGrid
    optics: Microscope
    effective: EffectiveOptics
    px_per_lenslet: int
    patches: tuple[int, int]
    centre_px: tuple[float, float]
    centre_sig_px: tuple[float, float]
    centre_measured: bool
    n_tiles: int

    @property
    def centre_offset_px(self) -> tuple[float, float]:
        """The lenslet centre minus the patch's middle, ``centre_px - (p - 1) / 2`` (px)."""
        mid = (self.px_per_lenslet - 1) / 2.0
        return (self.centre_px[0] - mid, self.centre_px[1] - mid)

    @property
    def summary(self) -> str:
        """One line for the command line and the sidecar."""
        p = self.px_per_lenslet
        dr, dc = self.centre_offset_px
        if self.centre_measured:
            where = (
                f"lenslet centres at ({self.centre_px[0]:.2f} +- {self.centre_sig_px[0]:.2f}, "
                f"{self.centre_px[1]:.2f} +- {self.centre_sig_px[1]:.2f}) px in each patch "
                f"({dr:+.2f}, {dc:+.2f} px from its middle; {self.n_tiles} tiles)"
            )
        else:
            where = (
                f"lenslet centres at ({self.centre_px[0]:.2f}, {self.centre_px[1]:.2f}) px in "
                "each patch (given)"
            )
        e = self.effective
        if e.changed == "lenslet_focal_length_um":
            change = f"lenslet focal length {e.before:.0f} um -> {e.after:.0f} um to match"
        elif e.changed is not None:
            change = f"NA {e.before:.4g} -> {e.after:.4g} to match"
        else:
            change = "optics unchanged"
        return (
            f"rectified input: {self.patches[0]} x {self.patches[1]} patches of {p} x {p} px, "
            f"pixel {self.optics.pixel_size_um:.4g} um; {where}; the frame's micro-images "
            f"fill {e.measured_fill:.3f} of the pitch (+-{e.fill_spread:.3f} over {e.n_tiles} "
            f"tiles, a frame's reading, noisier than a white image's), the optics predict "
            f"{e.predicted_fill:.3f}: {change}"
        )

    def to_dict(self) -> dict:
        """JSON-safe record (plain floats, ints, strings, lists)."""
        return {
            "px_per_lenslet": int(self.px_per_lenslet),
            "patches": [int(self.patches[0]), int(self.patches[1])],
            "pixel_size_um": float(self.optics.pixel_size_um),
            "centre_px": [round(float(c), 4) for c in self.centre_px],
            "centre_sig_px": [round(float(c), 4) for c in self.centre_sig_px],
            "centre_offset_px": [round(float(c), 4) for c in self.centre_offset_px],
            "centre_measured": bool(self.centre_measured),
            "n_tiles": int(self.n_tiles),
            "grid": self.grid.to_dict(),
            "fill": {k: v for k, v in self.effective.to_dict().items() if k != "summary"},
            "fill_source": "frame",
            "summary": self.summary,
        }


def _check_patch(px_per_lenslet: object) -> int:
    if isinstance(px_per_lenslet, bool) or not isinstance(px_per_lenslet, numbers.Real):
        raise InputError(
            f"px_per_lenslet = {px_per_lenslet!r} must be a whole number of pixels, e.g. 15"
        )
    p = float(px_per_lenslet)
    if not math.isfinite(p) or p != round(p):
        raise InputError(
            f"px_per_lenslet = {px_per_lenslet!r} is not a whole number of pixels; a rectified "
            "frame has an integer number per lenslet: calibrate a raw frame with a white image"
        )
    if p < 3:
        raise InputError(f"px_per_lenslet = {int(p)} must be at least 3 pixels")
    return int(p)


def _check_frame(frame: np.ndarray, p: int) -> np.ndarray:
    img = np.asarray(frame)
    if img.ndim != 2:
        raise InputError(
            f"the frame has {img.ndim} dimensions ({img.shape}); give one 2-D rectified frame"
        )
    if not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise InputError(f"the frame has dtype {img.dtype}; expected integer or real pixels")
    rows, cols = img.shape
    if rows % p or cols % p:
        raise InputError(
            f"the frame is {rows} x {cols} px, not a whole number of {p} x {p} px patches; "
            "check px_per_lenslet or crop the frame to whole patches"
        )
    if min(rows, cols) // p < MIN_LENSLETS:
        raise InputError(
            f"the frame holds {rows // p} x {cols // p} patches; at least {MIN_LENSLETS} along "
            "each side are needed to measure the micro-images"
        )
    img = img.astype(np.float64)
    if not np.all(np.isfinite(img)):
        raise InputError("the frame has NaN or infinite pixels; give the camera's frame")
    lo, hi = np.percentile(img, [1, 99])
    if not hi > lo:
        raise InputError("the frame is blank (no contrast); give a frame with light in it")
    return img


def _check_centre(centre_px: object, p: int) -> tuple[float, float]:
    try:
        c = tuple(float(v) for v in centre_px)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        c = ()
    if len(c) != 2 or not all(math.isfinite(v) for v in c):
        raise InputError(f"centre_px = {centre_px!r} must be two finite numbers (row, col) px")
    if not all(-0.5 <= v <= p - 0.5 for v in c):
        raise InputError(
            f"centre_px = {centre_px!r} lies outside the {p} x {p} px patch; give the lenslet "
            f"centre in px from the patch's first pixel (0 to {p - 1})"
        )
    return (c[0], c[1])


def _grid(p: int, centre: tuple[float, float], shape: tuple[int, int]) -> LensletGrid:
    return LensletGrid((float(p), float(p)), 0.0, centre).recentred(shape)


def _tiles(patches: tuple[int, int], across: int) -> int:
    """Tiles per side: at most :data:`FILL_TILES`, each at least ``across`` patches across."""
    return max(1, min(FILL_TILES, min(patches) // across))


def rectified_input(
    frame: np.ndarray,
    optics: Microscope,
    px_per_lenslet: int,
    *,
    centre_px: tuple[float, float] | None = None,
) -> RectifiedInput:
    """The lenslet grid and optics of a frame already rectified to whole pixels per lenslet.

    Parameters
    ----------
    frame : ndarray, shape (rows, cols)
        The rectified frame (counts; an offset or a subtracted background does not matter):
        axis-aligned lenslets, ``px_per_lenslet`` px each, ``rows`` and ``cols`` whole
        multiples of it.
    optics : Microscope
        The instrument's nominal optics (objective, lenslets); their pixel and sensor are
        replaced by the frame's.
    px_per_lenslet : int
        Pixels per lenslet of the rectified frame (e.g. 15 or 19).
    centre_px : (float, float), optional
        Where the lenslet centre lies inside each patch, (row, col) px from the patch's
        first pixel, when known; default: measured from the frame's micro-images.

    Returns
    -------
    RectifiedInput
        The grid, the optics with the frame's pixel, the measured centre and fill and the
        effective optics they imply (see its attributes).

    Raises
    ------
    InputError
        For a ``px_per_lenslet`` that is not a whole number >= 3, a frame that is not a
        finite 2-D array of whole patches (at least :data:`MIN_LENSLETS` per side) or is
        blank, a ``centre_px`` outside the patch, or micro-images too faint to measure.

    Notes
    -----
    The centre is measured in :data:`CENTRE_PASSES` passes: each takes the disc centroid
    per tile (``min(4, patches // 4)`` tiles per side) relative to the current guess, the
    first guess being the patch's middle, and moves the guess by the tiles' mean offset.
    The fill is measured on the grid through the final centre, per tile of at least 6
    patches across (``min(4, patches // 6)`` tiles per side; the fill needs 9 whole
    micro-images inside a tile). Both read the frame's own
    light: see the module's notes on why a frame's fill is noisier than a white image's.

    Examples
    --------
    >>> from lfmloc import Microscope
    >>> from lfmloc.forward.simulate import white_image
    >>> scope = Microscope.preset().replace(pixel_size_um=125 / 15, sensor_shape_px=(240, 240))
    >>> grid = LensletGrid((15.0, 15.0), 0.0, (127.5, 126.8)).recentred((240, 240))
    >>> frame = white_image(scope, grid, vignetting=0.0)
    >>> rec = rectified_input(frame, Microscope.preset(), 15)
    >>> [round(c, 1) for c in rec.centre_px]
    [7.5, 6.8]
    """
    p = _check_patch(px_per_lenslet)
    img = _check_frame(frame, p)
    shape = (int(img.shape[0]), int(img.shape[1]))
    patches = (shape[0] // p, shape[1] // p)
    sized = optics.replace(
        pixel_size_um=optics.lenslet_pitch_um * optics.relay_magnification / p,
        sensor_shape_px=shape,
    )
    if centre_px is not None:
        centre = _check_centre(centre_px, p)
        sig, measured, n_tiles = (0.0, 0.0), False, 0
    else:
        mid = (p - 1) / 2.0
        centre = (mid, mid)
        offsets = np.zeros((0, 2))
        for _ in range(CENTRE_PASSES):
            grid = _grid(p, centre, shape)
            try:
                m = measure_micro_images(img, grid, sized, tiles=_tiles(patches, 4))
            except InputError as exc:
                raise InputError(f"cannot measure the frame's micro-images: {exc}") from None
            offsets = m.centre_offset_px
            if offsets.shape[0] == 0:
                raise InputError(
                    "no tile of the frame shows a micro-image disc; is this a light-field "
                    "frame with px_per_lenslet px per lenslet?"
                )
            shift = offsets.mean(axis=0)
            centre = (centre[0] + float(shift[0]), centre[1] + float(shift[1]))
            if not all(-0.5 <= v <= p - 0.5 for v in centre):
                raise InputError(
                    f"the frame's micro-images centre at ({centre[0]:.2f}, {centre[1]:.2f}) px, "
                    f"outside the {p} x {p} px patch; check px_per_lenslet"
                )
        n_tiles = int(offsets.shape[0])
        if n_tiles > 1:
            s = offsets.std(axis=0, ddof=1) / math.sqrt(n_tiles)
            sig = (float(s[0]), float(s[1]))
        else:
            sig = (math.nan, math.nan)
        measured = True
    grid = _grid(p, centre, shape)
    eff = effective_optics(img, grid, sized, tiles=_tiles(patches, 6))
    return RectifiedInput(
        grid=grid,
        optics=sized,
        effective=eff,
        px_per_lenslet=p,
        patches=patches,
        centre_px=centre,
        centre_sig_px=sig,
        centre_measured=measured,
        n_tiles=n_tiles,
    )
