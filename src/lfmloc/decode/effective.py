"""The effective optics: the lenslet focal length (or NA) that the white image's micro-images show.

Behind every lenslet the sensor sees the objective's pupil, a disc whose
diameter over the lenslet pitch (the *fill*,
:attr:`lfmloc.optics.Microscope.micro_image_fill`) grows in proportion to the
lenslet focal length times the objective's image-side NA. A real instrument
often differs from its nominal description there: the lenslet-to-sensor
distance is set by hand, an objective is stopped down by the relay. The white
image measures the fill (:func:`lfmloc.decode.microimage.measure_micro_images`);
:func:`effective_optics` changes one parameter of the optics so that their
predicted fill equals the measured one.

The white image cannot tell the lenslet focal length from the NA: both set the
same fill (they differ in the depth scale). An objective's NA is engraved on
it, while the lenslets' distance to the sensor is an adjustment, so the lenslet
focal length is the one changed, unless the caller pins it; then the NA is
changed instead. With both pinned nothing changes and the record says that
the micro-images disagree with the optics.

:func:`pupil_transmission` goes one step further: the ratio of the white
image to the white image the (effective) model predicts, per position inside
the micro-image and averaged over the lenslets, is the instrument's pupil
transmission as the model lacks it (a domed or tilted pupil, a softer disc
edge); :func:`flatten_transmission` divides a raw frame by it, so that the
frame's micro-images look like the model's.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import brentq

from ..errors import InputError, OpticsError
from ..optics import PINNABLE, Microscope
from .grid import LensletGrid
from .microimage import measure_micro_images

__all__ = [
    "ADJUSTABLE",
    "EffectiveOptics",
    "effective_optics",
    "PupilTransmission",
    "pupil_transmission",
    "flatten_transmission",
]

#: The optics parameters :func:`effective_optics` may change, in the order it prefers them:
#: the lenslet focal length (the lenslet-to-sensor distance is set by hand) before the NA
#: (engraved on the objective).
ADJUSTABLE = PINNABLE

#: Tiles per side over which the fill is measured separately; their spread is the
#: measurement's uncertainty.
FILL_TILES = 4

#: A measured fill at or above this reaches the lenslet's cell: the half-maximum disc is
#: cut by the cell's edge and the measurement is a lower bound of the fill.
FULL_FILL = 1.0

#: The smallest relative tolerance of the agreement test: the half-maximum diameter of the
#: model's white image reads the paper's optics' own fill within 0.5 % (a 0.25 px template
#: grid over a 15 px disc); a noise-free white image has no tile-to-tile spread to go by.
MIN_TOLERANCE = 0.01


@dataclass(frozen=True)
class EffectiveOptics:
    """What the white image says about the optics (:func:`effective_optics`).

    Attributes
    ----------
    optics : Microscope
        The optics to use: the given ones with at most one parameter changed.
    nominal : Microscope
        The optics as given.
    changed : str or None
        The parameter changed (one of :data:`ADJUSTABLE`), None when nothing changed.
    before, after : float
        That parameter's value in the given and in the effective optics (its own units,
        um for the lenslet focal length); both the lenslet focal length when nothing changed.
    relative_change : float
        ``after / before - 1`` (0 when nothing changed).
    measured_fill : float
        The white image's fill: disc diameter at half maximum over the pitch, the mean of
        the tiles' fills.
    fill_spread : float
        Standard deviation of the fill over the tiles of the frame.
    predicted_fill : float
        The given optics' fill (:attr:`~lfmloc.optics.Microscope.micro_image_fill`).
    tolerance : float
        Relative difference between measured and predicted fill within which they agree.
    agrees : bool
        Whether the measured fill agrees with the given optics' within ``tolerance``
        (or cannot tell them apart: micro-images that fill their cells, optics that
        predict as much).
    n_lenslets : int
        Lenslets whose whole micro-image was measured.
    n_tiles : int
        Tiles of the frame whose fill was measured separately.
    pinned : tuple of str
        The parameters that were not to change.
    """

    optics: Microscope
    nominal: Microscope
    changed: str | None
    before: float
    after: float
    relative_change: float
    measured_fill: float
    fill_spread: float
    predicted_fill: float
    tolerance: float
    agrees: bool
    n_lenslets: int
    n_tiles: int
    pinned: tuple[str, ...]

    @property
    def summary(self) -> str:
        """One line for the command line and the sidecar."""
        meas = (
            f"the white image's micro-images fill {self.measured_fill:.3f} of the lenslet pitch "
            f"(+-{self.fill_spread:.3f} over {self.n_tiles} tiles, {self.n_lenslets} lenslets)"
        )
        if self.changed is not None:
            name = _LABELS[self.changed]
            return (
                f"effective optics: {meas}, the optics predict {self.predicted_fill:.3f}; "
                f"{name} {_fmt(self.changed, self.before)} -> {_fmt(self.changed, self.after)} "
                f"({self.relative_change:+.1%}) to match"
            )
        if self.agrees:
            return (
                f"effective optics: {meas}, as the optics predict ({self.predicted_fill:.3f}, "
                f"within {self.tolerance:.1%}); optics unchanged"
            )
        return (
            f"effective optics: {meas} but the optics predict {self.predicted_fill:.3f}; "
            f"{' and '.join(_LABELS[p] for p in self.pinned)} pinned, optics unchanged"
        )

    def to_dict(self) -> dict:
        """JSON-safe record (plain floats, ints, strings, lists) for ``cells.json``."""
        return {
            "changed": self.changed,
            "before": float(self.before),
            "after": float(self.after),
            "relative_change": round(float(self.relative_change), 6),
            "measured_fill": round(float(self.measured_fill), 5),
            "fill_spread": round(float(self.fill_spread), 5),
            "predicted_fill": round(float(self.predicted_fill), 5),
            "effective_fill": round(float(self.optics.micro_image_fill), 5),
            "tolerance": round(float(self.tolerance), 5),
            "agrees": bool(self.agrees),
            "n_lenslets": int(self.n_lenslets),
            "n_tiles": int(self.n_tiles),
            "pinned": list(self.pinned),
            "summary": self.summary,
        }


_LABELS = {"lenslet_focal_length_um": "lenslet focal length", "numerical_aperture": "NA"}


def _fmt(name: str, value: float) -> str:
    return f"{value:.0f} um" if name.endswith("_um") else f"{value:.4g}"


def _check_pins(pin: Collection[str] | None, optics: Microscope) -> tuple[str, ...]:
    if pin is None:
        pin = optics.pinned
    if isinstance(pin, str):
        pin = (pin,)
    pins = tuple(pin)
    bad = [p for p in pins if p not in ADJUSTABLE]
    if bad:
        raise InputError(
            f"cannot pin {', '.join(map(repr, bad))}: the white image's fill can only change "
            f"{' or '.join(ADJUSTABLE)}; pin those"
        )
    return tuple(p for p in ADJUSTABLE if p in pins)


def _check_white(white: np.ndarray, grid: LensletGrid, optics: Microscope) -> np.ndarray:
    img = np.asarray(white)
    if img.ndim != 2:
        raise InputError(
            f"the white image has {img.ndim} dimensions ({img.shape}); give one 2-D frame"
        )
    if tuple(img.shape) != tuple(optics.sensor_shape_px):
        raise InputError(
            f"the white image is {img.shape[0]} x {img.shape[1]} px but the optics' sensor "
            f"{optics.sensor_shape_px[0]} x {optics.sensor_shape_px[1]}; use a white image "
            "from the data's camera set-up (or optics.replace(sensor_shape_px=...))"
        )
    if grid.lenslets != (0, 0) and tuple(grid.lenslets) != tuple(
        grid.with_lenslet_count(img.shape).lenslets
    ):
        raise InputError(
            f"the grid describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets but the white "
            f"image holds {grid.with_lenslet_count(img.shape).lenslets}; calibrate the grid on it"
        )
    img = img.astype(np.float64)
    if not np.all(np.isfinite(img)):
        raise InputError("the white image has non-finite pixels; give the camera's raw frame")
    lo, hi = np.percentile(img, [1, 99])
    if not hi > lo:
        raise InputError(
            "the white image is blank (no contrast between micro-images and gaps); "
            "give an evenly lit image of the lenslets"
        )
    return img


def _tile_fills(
    img: np.ndarray, grid: LensletGrid, optics: Microscope, tiles: int
) -> tuple[np.ndarray, int]:
    """The fill measured separately on ``tiles x tiles`` crops of the frame, and the number of
    lenslets whose whole micro-image lies in one of them."""
    rows, cols = img.shape
    pitch = float(np.mean(grid.pitch_px))
    h = int(math.ceil(0.6 * pitch))  # the margin measure_micro_images keeps around a node
    er = np.linspace(0, rows, tiles + 1).round().astype(int)
    ec = np.linspace(0, cols, tiles + 1).round().astype(int)
    fills, count = [], 0
    for a in range(tiles):
        for b in range(tiles):
            r0, r1, c0, c1 = er[a], er[a + 1], ec[b], ec[b + 1]
            crop = img[r0:r1, c0:c1]
            origin = (grid.origin_px[0] - r0, grid.origin_px[1] - c0)
            g = LensletGrid(grid.pitch_px, grid.rotation_deg, origin)
            kr, lr = g.lenslet_range(crop.shape, whole=True)
            kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
            rc, cc = g.lenslet_to_sensor(kk, ll)
            inside_r = (rc - h > 0) & (rc + h < crop.shape[0] - 1)
            ok = inside_r & (cc - h > 0) & (cc + h < crop.shape[1] - 1)
            if ok.sum() < 9:
                continue
            try:
                m = measure_micro_images(crop, g, optics, tiles=1)
            except InputError:
                continue
            fills.append(m.fill)
            count += int(ok.sum())
    return np.array(fills), count


def _solve(optics: Microscope, name: str, target: float) -> Microscope:
    """The optics with ``name`` set so that their fill is ``target`` (the optics' own
    :attr:`~lfmloc.optics.Microscope.micro_image_fill`, solved for that parameter)."""
    value = float(getattr(optics, name))

    def gap(v: float) -> float:
        return optics.replace(**{name: v}).micro_image_fill - target

    ratio = target / optics.micro_image_fill  # the fill grows with either parameter
    lo, hi = value * ratio / 2.0, value * ratio * 2.0
    if name == "numerical_aperture":
        hi = min(hi, optics.medium_index * (1.0 - 1e-9))
    try:
        g_lo, g_hi = gap(lo), gap(hi)
    except OpticsError as exc:
        raise InputError(f"no {_LABELS[name]} explains the fill {target:.3f}: {exc}") from None
    if g_lo * g_hi > 0:
        raise InputError(
            f"no {_LABELS[name]} up to {_fmt(name, hi)} gives micro-images that fill "
            f"{target:.3f} of the pitch; check the optics' magnification and lenslet pitch"
        )
    best = brentq(gap, lo, hi, xtol=1e-12 * value, rtol=1e-12)
    return optics.replace(**{name: float(best)})


def effective_optics(
    white: np.ndarray,
    grid: LensletGrid,
    optics: Microscope,
    *,
    pin: Collection[str] | None = None,
    tiles: int = FILL_TILES,
) -> EffectiveOptics:
    """The optics whose micro-images fill the lenslets as the white image's do.

    Parameters
    ----------
    white : ndarray, shape (rows, cols)
        A white (flat-field) image of the instrument, camera counts (the offset does not
        matter); ``(rows, cols)`` must be ``optics.sensor_shape_px``.
    grid : LensletGrid
        Its lenslet grid (:func:`lfmloc.decode.calibrate.calibrate_grid`).
    optics : Microscope
        The nominal optics, sized to the white image.
    pin : collection of str, optional
        Parameters of :data:`ADJUSTABLE` that must not change (default: the optics'
        :attr:`~lfmloc.optics.Microscope.pinned`). With the lenslet focal length
        pinned the NA changes; with both pinned nothing changes.
    tiles : int
        Tiles per side; the fill is measured on each, and their spread is its uncertainty.

    Returns
    -------
    EffectiveOptics
        The optics to use and what changed (see its attributes).

    Raises
    ------
    InputError
        For a white image that is not a finite 2-D frame of the optics' sensor shape, a
        blank one, one with fewer than 9 whole micro-images per tile in every tile, a pin
        that is not one of :data:`ADJUSTABLE`, or a fill no NA below the medium's index
        explains.

    Notes
    -----
    The measured fill is the mean of the tiles' fills. It agrees with the optics' when
    ``|measured / predicted - 1| <= max(2 * spread / measured, MIN_TOLERANCE)``: each tile
    is an independent reading of the one fill the optics describe, so a difference within
    two tile-to-tile standard deviations is no evidence against the optics. A measured
    fill of :data:`FULL_FILL` or more means discs that reach their cells' edges (the
    half-maximum area is cut by the cell): optics that predict as much agree, optics that
    predict less change to the measured fill (a lower bound).

    Examples
    --------
    >>> from lfmloc import Microscope
    >>> from lfmloc.forward.simulate import white_image
    >>> scope = Microscope.preset().replace(sensor_shape_px=(288, 288))
    >>> true = scope.replace(lenslet_focal_length_um=1000.0)
    >>> grid = LensletGrid.from_optics(scope)
    >>> eff = effective_optics(white_image(true, grid), grid, scope)
    >>> eff.changed, abs(eff.after / 1000.0 - 1) < 0.02
    ('lenslet_focal_length_um', True)
    """
    if isinstance(tiles, bool) or not isinstance(tiles, int) or tiles < 1:
        raise InputError(f"tiles = {tiles!r} must be a positive integer")
    pins = _check_pins(pin, optics)
    img = _check_white(white, grid, optics)
    fills, n_lenslets = _tile_fills(img, grid, optics, tiles)
    if fills.size == 0:
        raise InputError(
            "no tile of the white image holds 9 whole micro-images on this grid; check the "
            "grid, or measure fewer tiles"
        )
    measured = float(fills.mean())
    spread = float(fills.std(ddof=1)) if fills.size > 1 else 0.0
    tol = max(2.0 * spread / measured, MIN_TOLERANCE)
    predicted = optics.micro_image_fill
    if measured >= FULL_FILL:
        agrees = predicted >= measured * (1.0 - tol)
    else:
        agrees = abs(measured / predicted - 1.0) <= tol
    free = [p for p in ADJUSTABLE if p not in pins]
    name = None if agrees or not free else free[0]
    new = optics if name is None else _solve(optics, name, measured)
    shown = name or ADJUSTABLE[0]
    before, after = float(getattr(optics, shown)), float(getattr(new, shown))
    return EffectiveOptics(
        optics=new,
        nominal=optics,
        changed=name,
        before=before,
        after=after,
        relative_change=after / before - 1.0,
        measured_fill=measured,
        fill_spread=spread,
        predicted_fill=predicted,
        tolerance=tol,
        agrees=agrees,
        n_lenslets=n_lenslets,
        n_tiles=int(fills.size),
        pinned=pins,
    )


#: Where the model's white micro-image is below this fraction of its peak, the transmission
#: is not measured (ratios of two small numbers) and is set to 1.
TRANSMISSION_SUPPORT = 0.2


@dataclass(frozen=True)
class PupilTransmission:
    """The white image over the model's white image, per position inside a micro-image
    (:func:`pupil_transmission`).

    Attributes
    ----------
    ratio : ndarray, shape (S, S)
        Measured over modelled micro-image (both offset-free, each scaled to unit mean over
        the support), sampled every ``step_px`` from ``-half_px`` to ``+half_px`` around the
        lenslet's node (row, col); 1 outside ``support``.
    support : ndarray of bool, shape (S, S)
        Where the model's micro-image exceeds :data:`TRANSMISSION_SUPPORT` of its peak.
    step_px : float
        Sample spacing (sensor px).
    half_px : float
        Half-width of the sampled square (sensor px).
    n_lenslets : int
        Lenslets averaged.
    """

    ratio: np.ndarray
    support: np.ndarray
    step_px: float
    half_px: float
    n_lenslets: int

    def at(self, drow_px: np.ndarray, dcol_px: np.ndarray) -> np.ndarray:
        """The transmission at offsets (px) from a lenslet's node, linearly interpolated;
        1 outside the sampled square."""
        i = (np.asarray(drow_px, float) + self.half_px) / self.step_px
        j = (np.asarray(dcol_px, float) + self.half_px) / self.step_px
        return ndimage.map_coordinates(self.ratio, [i, j], order=1, mode="constant", cval=1.0)

    def to_dict(self) -> dict:
        """JSON-safe numbers of the map (its range over the support)."""
        r = self.ratio[self.support]
        return {
            "n_lenslets": int(self.n_lenslets),
            "step_px": float(self.step_px),
            "ratio_min": round(float(r.min()), 4),
            "ratio_max": round(float(r.max()), 4),
            "ratio_rms_deviation": round(float(np.sqrt(np.mean((r - 1.0) ** 2))), 4),
        }


def _mean_micro_image(
    img: np.ndarray, grid: LensletGrid, offsets: np.ndarray, max_lenslets: int
) -> tuple[np.ndarray, int]:
    """The mean of ``img`` over whole lenslets at ``offsets`` (px, one axis) around each node."""
    h = float(np.abs(offsets).max()) + 1.0
    oy, ox = np.meshgrid(offsets, offsets, indexing="ij")
    kr, lr = grid.lenslet_range(img.shape, whole=True)
    kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
    rc, cc = grid.lenslet_to_sensor(kk, ll)
    rows, cols = img.shape
    ok = (rc - h > 0) & (rc + h < rows - 1) & (cc - h > 0) & (cc + h < cols - 1)
    rc, cc = rc[ok], cc[ok]
    if rc.size < 9:
        raise InputError("fewer than 9 whole micro-images on this grid; check the grid")
    if rc.size > max_lenslets:
        pick = np.linspace(0, rc.size - 1, max_lenslets).round().astype(int)
        rc, cc = rc[pick], cc[pick]
    total = np.zeros(oy.shape)
    for a in range(0, rc.size, 100):  # in chunks: memory
        rr = rc[a : a + 100, None, None] + oy[None]
        cs = cc[a : a + 100, None, None] + ox[None]
        vals = ndimage.map_coordinates(img, [rr.ravel(), cs.ravel()], order=1)
        total += vals.reshape(rr.shape).sum(axis=0)
    return total / rc.size, int(rc.size)


def pupil_transmission(
    white: np.ndarray,
    grid: LensletGrid,
    optics: Microscope,
    *,
    offset_adu: float | None = None,
    sub: int = 2,
    max_lenslets: int = 1000,
) -> PupilTransmission:
    """The instrument's pupil transmission relative to the model: measured over modelled white.

    Parameters
    ----------
    white : ndarray, shape (rows, cols)
        The white image (camera counts), of ``optics.sensor_shape_px``.
    grid : LensletGrid
        Its lenslet grid.
    optics : Microscope
        The optics of the model (the effective ones: :func:`effective_optics`).
    offset_adu : float, optional
        The camera offset (ADU); default: the white image's darkest 1 %.
    sub : int
        Samples per pixel of the map.
    max_lenslets : int
        At most this many lenslets, spread over the field, are averaged.

    Returns
    -------
    PupilTransmission
        The ratio map; > 1 where the instrument passes more light than the model.
    """
    from ..forward.simulate import white_image

    img = _check_white(white, grid, optics)
    if isinstance(sub, bool) or not isinstance(sub, int) or sub < 1:
        raise InputError(f"sub = {sub!r} must be a positive integer")
    off = float(np.percentile(img, 1)) if offset_adu is None else float(offset_adu)
    model = white_image(optics, grid, vignetting=0.0, camera=None).astype(np.float64)
    pitch = float(np.mean(grid.pitch_px))
    half = math.ceil(pitch / 2.0)
    offsets = np.arange(-half * sub, half * sub + 1) / sub
    meas, n = _mean_micro_image(img - off, grid, offsets, max_lenslets)
    mod, _ = _mean_micro_image(model, grid, offsets, max_lenslets)
    support = mod > TRANSMISSION_SUPPORT * mod.max()
    if not meas[support].mean() > 0:
        raise InputError("the white image has no light in the model's micro-images; check the grid")
    ratio = np.ones_like(meas)
    ratio[support] = (meas[support] / meas[support].mean()) / (mod[support] / mod[support].mean())
    ratio = np.clip(ratio, 0.05, 20.0)
    return PupilTransmission(ratio, support, 1.0 / sub, float(half), n)


def flatten_transmission(
    frame: np.ndarray,
    grid: LensletGrid,
    transmission: PupilTransmission,
    offset_adu: float,
) -> np.ndarray:
    """A raw frame divided by the pupil transmission behind every lenslet.

    Parameters
    ----------
    frame : ndarray, shape (rows, cols)
        Camera counts.
    grid : LensletGrid
        The frame's lenslet grid (the white image's).
    transmission : PupilTransmission
        From :func:`pupil_transmission`.
    offset_adu : float
        The camera offset (ADU): ``offset + (frame - offset) / T`` is returned.

    Returns
    -------
    ndarray, shape (rows, cols), float32
        The flattened frame, in counts.
    """
    img = np.asarray(frame)
    if img.ndim != 2 or not np.all(np.isfinite(img)):
        raise InputError("the frame to flatten must be a finite 2-D image")
    rows, cols = img.shape
    rr, cc = np.meshgrid(np.arange(rows, dtype=float), np.arange(cols, dtype=float), indexing="ij")
    k, l = grid.sensor_to_lenslet(rr, cc)
    nr, nc = grid.lenslet_to_sensor(np.round(k), np.round(l))
    t = transmission.at(rr - nr, cc - nc)
    out = offset_adu + (img.astype(np.float64) - offset_adu) / t
    return out.astype(np.float32)
