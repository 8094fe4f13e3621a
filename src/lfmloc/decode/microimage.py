"""What the micro-images show about the instrument: the pupil's image behind every lenslet.

Behind each lenslet the sensor sees an image of the objective's pupil: a disc
whose diameter over the lenslet pitch is the *fill*, ``f_ML / d`` over the
objective's image-side f-number (:attr:`lfmloc.optics.Microscope.micro_image_fill`).
A real instrument's effective NA, lenslet focal length or relay can differ
from the nominal numbers, and then the fill differs; a frame from another
microscope than the optics file describes shows another fill. This module
measures, from a white image (or the mean micro-image of a frame):

* the disc's area-equivalent diameter at half maximum within the lenslet's
  own cell (``fill``; at most 1.13, a fully lit cell), and its edge width
  (20 to 80 % of the rise);
* the disc's centre relative to the lattice node across the field, per tile
  (a non-telecentric relay shifts it outwards with the field position);
* the vignetting, the disc's brightness per tile relative to the centre.

:func:`check_fill` compares the measured fill with the optics' and warns
with both numbers when they differ.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..errors import InputError
from ..optics import Microscope
from .grid import LensletGrid
from .lightfield import LightField

__all__ = [
    "MicroImages",
    "measure_micro_images",
    "lightfield_fill",
    "check_fill",
    "FillMismatchWarning",
]

#: The fill is said to disagree with the optics beyond this relative difference.
FILL_TOLERANCE = 0.1


class FillMismatchWarning(UserWarning):
    """The micro-images fill the lenslets differently from what the optics predict."""


@dataclass(frozen=True)
class MicroImages:
    """Measured micro-images (:func:`measure_micro_images`).

    Attributes
    ----------
    fill : float
        Area-equivalent diameter of the disc at half maximum, over the pitch.
    diameter_px : float
        The same diameter in sensor pixels.
    edge_px : float
        Width of the disc's edge, 20 % to 80 % of the rise (px), along the radius
        (median over the tiles).
    predicted_fill : float
        The optics' :attr:`~lfmloc.optics.Microscope.micro_image_fill`.
    tile_centres_px : ndarray, shape (T, 2)
        Sensor (row, col) of each tile's centre.
    centre_offset_px : ndarray, shape (T, 2)
        Per tile, the disc's centroid minus the lattice node (row, col px).
    telecentricity_px : float
        How far the disc's centre moves per 100 lenslets from the sensor centre,
        along the radius (px; 0 for a telecentric relay, > 0 outwards).
    vignetting : ndarray, shape (T,)
        Per tile, the disc's mean brightness over the brightest tile's.
    """

    fill: float
    diameter_px: float
    edge_px: float
    predicted_fill: float
    tile_centres_px: np.ndarray
    centre_offset_px: np.ndarray
    telecentricity_px: float
    vignetting: np.ndarray

    def to_dict(self) -> dict:
        return {
            "fill": round(self.fill, 4),
            "diameter_px": round(self.diameter_px, 3),
            "edge_px": round(self.edge_px, 3),
            "predicted_fill": round(self.predicted_fill, 4),
            "telecentricity_px_per_100_lenslets": round(self.telecentricity_px, 3),
            "centre_offset_px_max": round(float(np.abs(self.centre_offset_px).max()), 3),
            "vignetting_min": round(float(self.vignetting.min()), 3),
        }

    def summary(self) -> str:
        """One line for the command line."""
        return (
            f"micro-images: fill {self.fill:.3f} of the pitch ({self.diameter_px:.2f} px at half "
            f"maximum; the optics predict {self.predicted_fill:.3f}), edge {self.edge_px:.1f} px, "
            f"centre within {np.abs(self.centre_offset_px).max():.2f} px of the lattice "
            f"({self.telecentricity_px:+.2f} px per 100 lenslets outwards), vignetting down to "
            f"{self.vignetting.min():.2f}"
        )


def _disc(
    template: np.ndarray, step_px: float, pitch_px: float
) -> tuple[float, float, tuple[float, float]]:
    """Diameter at half maximum (area-equivalent, px), 20-80 % edge width (px) and
    centroid (row, col px from the template's centre) of a disc sampled every ``step_px``."""
    lo = float(np.percentile(template, 5))
    hi = float(np.percentile(template, 95))
    if not hi > lo:
        raise InputError("the micro-images have no contrast; is this a lit light-field image?")
    norm = (template - lo) / (hi - lo)
    c = (np.array(template.shape) - 1) / 2.0
    ii, jj = np.indices(template.shape)
    half = pitch_px / 2.0
    own = (np.abs(ii - c[0]) * step_px <= half) & (np.abs(jj - c[1]) * step_px <= half)
    lab, _ = ndimage.label((norm > 0.5) & own)  # within the lenslet's own cell: discs may touch
    mid = lab[int(round(c[0])), int(round(c[1]))]
    if mid == 0:
        raise InputError("no micro-image disc at the lattice nodes; check the grid")
    supp = lab == mid
    area = float(supp.sum()) * step_px**2
    yy, xx = np.nonzero(supp)
    cy, cx = (yy.mean() - c[0]) * step_px, (xx.mean() - c[1]) * step_px
    # edge: the binned radial profile around the disc's centroid, from the centre outwards
    # to its first crossings of 80 % and 20 % (before any neighbour's light)
    r = np.hypot((ii - c[0]) * step_px - cy, (jj - c[1]) * step_px - cx)
    width = 0.25
    b = (r / width).astype(int).ravel()
    counts = np.bincount(b)
    prof = np.bincount(b, weights=norm.ravel()) / np.maximum(counts, 1)
    prof = prof[counts > 0]
    radii = (np.nonzero(counts > 0)[0] + 0.5) * width
    top = int(np.argmax(prof))
    try:
        r80 = radii[top + np.nonzero(prof[top:] < 0.8)[0][0]]
        r20 = radii[top + np.nonzero(prof[top:] < 0.2)[0][0]]
        edge = float(r20 - r80)
    except IndexError:
        edge = math.nan
    return 2.0 * math.sqrt(area / math.pi), edge, (cy, cx)


def measure_micro_images(
    image: np.ndarray,
    grid: LensletGrid,
    optics: Microscope,
    *,
    tiles: int = 5,
    sub: int = 4,
) -> MicroImages:
    """Measure the micro-images of a white image (see the module docstring).

    Parameters
    ----------
    image : ndarray, shape (rows, cols)
        A white (flat-field) image; the camera offset is estimated from its
        darkest 1 % and does not matter.
    grid : LensletGrid
        Its lenslet grid (:func:`lfmloc.decode.calibrate.calibrate_grid`).
    optics : Microscope
        For the predicted fill.
    tiles : int
        Tiles per side for the field-dependent numbers.
    sub : int
        Samples per pixel of the mean micro-images (sub-pixel, from many lenslets).

    Examples
    --------
    >>> from lfmloc import Microscope
    >>> from lfmloc.decode.grid import LensletGrid
    >>> from lfmloc.forward.simulate import white_image
    >>> scope = Microscope.preset().replace(sensor_shape_px=(384, 384))
    >>> grid = LensletGrid.from_optics(scope)
    >>> m = measure_micro_images(white_image(scope, grid, 0), grid, scope)
    >>> round(m.predicted_fill, 2), abs(m.fill - m.predicted_fill) < 0.05
    (0.8, True)
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or not np.all(np.isfinite(img)):
        raise InputError("the white image must be a finite 2-D frame")
    img = img - np.percentile(img, 1)
    pitch = float(np.mean(grid.pitch_px))
    h = int(math.ceil(0.6 * pitch))
    off = np.arange(-h * sub, h * sub + 1) / sub
    oy, ox = np.meshgrid(off, off, indexing="ij")
    kr, lr = grid.lenslet_range(img.shape, whole=True)
    kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
    rc, cc = grid.lenslet_to_sensor(kk, ll)
    rows, cols = img.shape
    ok = (rc - h > 0) & (rc + h < rows - 1) & (cc - h > 0) & (cc + h < cols - 1)
    if ok.sum() < 9:
        raise InputError("fewer than 9 whole micro-images on this grid; check the grid")

    def template(sel: np.ndarray) -> np.ndarray:
        idx = np.nonzero(sel)
        if len(idx[0]) > 400:  # enough lenslets for a sub-pixel template
            pick = np.linspace(0, len(idx[0]) - 1, 400).round().astype(int)
            idx = (idx[0][pick], idx[1][pick])
        rr = rc[idx][:, None, None] + oy[None]
        cs = cc[idx][:, None, None] + ox[None]
        vals = ndimage.map_coordinates(img, [rr.ravel(), cs.ravel()], order=1)
        return vals.reshape(rr.shape).mean(axis=0)

    whole = template(ok)
    d_px, edge, _ = _disc(whole, 1.0 / sub, pitch)
    er, ec = np.linspace(0, rows, tiles + 1), np.linspace(0, cols, tiles + 1)
    centres, offsets, levels, edges = [], [], [], []
    for a in range(tiles):
        for b in range(tiles):
            sel = ok & (rc >= er[a]) & (rc < er[a + 1]) & (cc >= ec[b]) & (cc < ec[b + 1])
            if sel.sum() < 4:
                continue
            t = template(sel)
            try:
                _, e, (dy, dx) = _disc(t, 1.0 / sub, pitch)
            except InputError:
                continue
            edges.append(e)
            centres.append((float(rc[sel].mean()), float(cc[sel].mean())))
            offsets.append((dy, dx))
            levels.append(float(np.percentile(t, 95)))
    centres_a = np.array(centres).reshape(-1, 2)
    offsets_a = np.array(offsets).reshape(-1, 2)
    levels_a = np.array(levels)
    # telecentricity: the radial component of the offset against the field radius
    mid = np.array([(rows - 1) / 2.0, (cols - 1) / 2.0])
    rad = centres_a - mid
    dist = np.hypot(rad[:, 0], rad[:, 1])
    far = dist > 0.5 * pitch
    slope = 0.0
    if far.sum() >= 2:
        radial = np.sum(offsets_a[far] * rad[far], axis=1) / dist[far]
        slope = float(np.sum(radial * dist[far]) / np.sum(dist[far] ** 2)) * 100 * pitch
    if edges and np.isfinite(edges).any():  # per tile: the field-dependent shift blurs the mean
        edge = float(np.nanmedian(edges))
    return MicroImages(
        fill=d_px / pitch,
        diameter_px=d_px,
        edge_px=edge,
        predicted_fill=optics.micro_image_fill,
        tile_centres_px=centres_a,
        centre_offset_px=offsets_a,
        telecentricity_px=slope,
        vignetting=levels_a / max(float(levels_a.max()), 1e-30) if levels_a.size else levels_a,
    )


def lightfield_fill(lf: LightField) -> float:
    """The fill of a decoded light field's mean micro-image (over its whole lenslets).

    Coarser than :func:`measure_micro_images` (one sample per rectified pixel)
    and, on a frame of cells rather than a white image, only as good as the
    diffuse light that fills the pupil; it tells a frame of another
    instrument from one of these optics.
    """
    prof = lf.data[:, :, lf.mask].mean(axis=2).astype(np.float64)
    pitch = float(np.mean(lf.grid.pitch_px))
    d_px, _, _ = _disc(prof, pitch / lf.n_angular, pitch)
    return d_px / pitch


def check_fill(measured: float, optics: Microscope, what: str = "the white image") -> bool:
    """Warn (:class:`FillMismatchWarning`) when a measured fill disagrees with the optics';
    returns True when they agree within :data:`FILL_TOLERANCE`."""
    want = optics.micro_image_fill
    if abs(measured / want - 1.0) <= FILL_TOLERANCE:
        return True
    # the pupil's image behind a lenslet is f_ML * 2 NA / M wide: the fill grows with f_ML
    f_ml = optics.lenslet_focal_length_um * measured / want
    warnings.warn(
        f"the micro-images of {what} fill {measured:.3f} of the lenslet pitch but the optics "
        f"predict {want:.3f} (NA {optics.numerical_aperture:g}, lenslets f/"
        f"{optics.lenslet_f_number:.3g}, {optics.magnification:g}x); the NA is engraved on "
        f"the objective but the lenslet-to-sensor distance is set by hand: a lenslet focal "
        f"length of {f_ml:.0f} um (not {optics.lenslet_focal_length_um:g}) explains them; fit "
        "it first (lfmloc fit-psf --parameters lenslet_focal_length_um)",
        FillMismatchWarning,
        stacklevel=2,
    )
    return False
