"""Lenslet-grid calibration: pitch, rotation and origin of the lenslet grid from an image.

The estimate has three steps:

1. **Coarse lattice from the spectrum.** The flat-fielded image's power
   spectrum has peaks at the reciprocal lattice; the two fundamental peaks
   nearest the expected frequency ``1 / pixels_per_lenslet`` (one per axis)
   are refined to sub-bin precision by a parabola through their neighbours.
   They give the two lattice vectors, hence pitch and rotation. An image with
   no such peaks is refused.
2. **Every lenslet centre.** The centre of each micro-image predicted by the
   coarse lattice is refined by an iterated, soft-edged centroid of the
   flat-fielded image in a disc of 0.45 pitch (the micro-images of a white
   image are symmetric discs), which removes the coarse lattice's error.
3. **Least-squares lattice.** An affine lattice ``c(k, l) = o + k u + l v`` is
   fitted to all centres with iterative rejection of outliers (partial
   micro-images at the border, hot pixels, dust), giving the pitch along each
   axis, the rotation and the centre of the lenslet nearest the sensor centre.

Without a white image (``from_data=True``: a frame, or the mean of a stack),
the micro-images are not symmetric discs, and step 2's centroids are biased by
the cells' light. The grid from steps 1 to 3 is then refined with templates:
the sensor is split into tiles, the mean micro-image of each tile is sampled
(sub-pixel) at the current lattice, the centroid of its *support* (the
pupil's disc, above half its plateau, which the diffuse light fills whatever
the cells do) gives the tile's offset, and an affine lattice through the tile
offsets updates the grid (three rounds).

A clear frame of a few cells lights only the lenslets behind them; the rest
hold camera noise, and the lit micro-images hold spots, not discs. The spots
of a cell out of focus repeat with a depth-dependent period, not the lenslet
pitch, so the spectrum gives the lattice's orientation but not its pitch, and
the centroids of step 2 are as far off as the spots. Data are therefore also
calibrated from their lit *footprints*: the grid starts at the optics' pitch,
the spectrum's orientation and the origin given by the phase of the light at
the lattice frequencies; the lit lenslets are grouped into connected
footprints, and the centroid of each footprint's summed micro-image, whose
spots sweep the pupil's disc symmetrically about the lattice node, gives the
footprint's offset; an affine lattice through the footprints' offsets updates
the grid (four rounds). Of the two grids, the one that puts more of the light
above the camera noise inside the pupil's discs is kept.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .._checks import require_array, require_type
from ..errors import InputError
from ..optics import Microscope
from .grid import LensletGrid

__all__ = ["calibrate_grid", "CalibrationReport", "PitchMismatchWarning"]


#: The lattice fit is refused above this rms residual (in pitches), for white images and data
#: alike: a white image fits to about 0.015 pitch, a simulated data frame to 0.03-0.05.
MAX_RESIDUAL_PITCH = 0.1
#: A measured pitch this far (relative) from the optics' is refused; 2 % warns.
MAX_PITCH_ERROR = 0.05
#: The footprints' lattice is refused above this rms residual (in pitches): one footprint's
#: offset scatters by about 0.1 pitch (cells overlap or are cut by the sensor's edge), their
#: lattice fits a simulated clear 2048 x 2048 frame of 20 cells to 0.05 px.
MAX_FOOTPRINT_RESIDUAL_PITCH = 0.25


class PitchMismatchWarning(UserWarning):
    """The measured pitch differs from the optics' pixels per lenslet."""


@dataclass(frozen=True, eq=False)
class CalibrationReport:
    """Diagnostics of a calibration: residuals of the lattice fit and what was used."""

    n_lenslets_fitted: int
    n_rejected: int
    residual_rms_px: float
    spectral_contrast: float


def _flat_field(image: np.ndarray, pitch: float) -> np.ndarray:
    """Remove the camera offset and vignetting: divide by a smooth local mean."""
    img = ndimage.median_filter(image, size=3)  # hot and dead pixels
    img = img - np.percentile(img, 1.0)
    smooth = ndimage.uniform_filter(img, size=int(round(3 * pitch)) | 1)
    floor = max(float(np.percentile(smooth, 50)) * 1e-3, 1e-12)
    return img / np.maximum(smooth, floor)


def _oriented_lattice(flat: np.ndarray, pitch0: float, blob: bool = False):
    """The lattice's two steps from :func:`_spectral_lattice`, oriented so that ``u`` is
    the +row step (k) and ``v`` the +col step (l), and the peak's contrast; refused when no
    lenslet pattern shows."""
    u, v, contrast = _spectral_lattice(flat, pitch0, blob=blob)
    if contrast < 20.0:
        raise InputError(
            f"no lenslet pattern found (spectral peak only {contrast:.1f}x the background "
            "at the expected pitch); is this a light-field image of this microscope?"
        )
    if abs(u[0]) < abs(u[1]):
        u, v = v, u
    if u[0] < 0:
        u = -u
    if v[1] < 0:
        v = -v
    return u, v, contrast


def _spectral_lattice(
    flat: np.ndarray, pitch: float, blob: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Two lattice vectors (row, col) in pixels from the spectrum's fundamental peaks.

    With ``blob`` each peak is the power-weighted centroid of the spectrum above its
    background within 0.15 of the fundamental's radius (a sparse frame's peaks are
    blobs as wide as the inverse of its lit footprints), else the brightest bin
    refined by parabolas.
    """
    rows, cols = flat.shape
    n = 1 << int(math.ceil(math.log2(max(rows, cols))))
    win = np.outer(np.hanning(rows), np.hanning(cols))
    x = (flat - flat.mean()) * win
    spec = np.abs(np.fft.fft2(x, s=(n, n))) ** 2
    spec = np.fft.fftshift(spec)
    c = n // 2
    f0 = n / pitch  # expected fundamental, in bins
    h = min(int(math.ceil(1.2 * f0)) + 2, c - 1)  # search only the box around the ring
    spec = spec[c - h : c + h + 1, c - h : c + h + 1]
    c = h
    yy, xx = np.mgrid[-h : h + 1, -h : h + 1]
    rr = np.hypot(yy, xx)
    ring = (rr > 0.8 * f0) & (rr < 1.2 * f0)
    background = float(np.median(spec[ring]))

    def refine(a, b, cval):
        # sub-bin refinement: parabola through the log power of three bins
        if a <= 0 or b <= 0 or cval <= 0:
            return 0.0
        la, lb, lc = math.log(a), math.log(b), math.log(cval)
        den = la - 2 * lc + lb
        return 0.0 if den == 0 else 0.5 * (la - lb) / den

    def peak(sel):
        idx = np.argmax(np.where(sel, spec, -np.inf))
        py, px = np.unravel_index(idx, spec.shape)
        if blob:
            near = np.hypot(yy - (py - c), xx - (px - c)) <= max(2.0, 0.15 * f0)
            wts = np.clip(spec[near] - background, 0.0, None)
            gy, gx = (wts * yy[near]).sum() / wts.sum(), (wts * xx[near]).sum() / wts.sum()
            return np.array([gy, gx]) / n, spec[py, px], math.atan2(py - c, px - c)
        dy = refine(spec[py - 1, px], spec[py + 1, px], spec[py, px])
        dx = refine(spec[py, px - 1], spec[py, px + 1], spec[py, px])
        return np.array([py - c + dy, px - c + dx]) / n, spec[py, px], math.atan2(py - c, px - c)

    if not ring.any():
        raise InputError("image too small to calibrate the lenslet grid")
    # the strongest fundamental anywhere on the ring, then the strongest about 90 deg from it
    first = peak(ring)
    ang = np.angle(np.exp(1j * (np.arctan2(yy, xx) - first[2] - math.pi / 2)))
    ang2 = np.angle(np.exp(1j * (np.arctan2(yy, xx) - first[2] + math.pi / 2)))
    second = peak(ring & ((np.abs(ang) < math.radians(10)) | (np.abs(ang2) < math.radians(10))))
    peaks = [first, second]
    contrast = float(min(p[1] for p in peaks) / (background + 1e-300))
    # reciprocal vectors g1 (along cols), g2 (along rows) -> real lattice vectors
    g = np.array([peaks[0][0], peaks[1][0]])  # rows: g1, g2 in (row, col) cycles/px
    a = np.linalg.inv(g).T  # a_i . g_j = delta_ij
    return a[0], a[1], contrast


def _refine_centres(
    flat: np.ndarray, centres: np.ndarray, radius: float, n_iter: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Soft-edged iterated centroids of micro-images around ``centres`` (N, 2)."""
    rows, cols = flat.shape
    r_int = int(math.ceil(radius)) + 1
    offs = np.arange(-r_int, r_int + 1)
    oy, ox = np.meshgrid(offs, offs, indexing="ij")
    cur = centres.astype(float).copy()
    mass = np.zeros(len(cur))
    ok = np.ones(len(cur), bool)
    for _ in range(n_iter):
        base = np.round(cur).astype(int)
        inside = (
            (base[:, 0] - r_int >= 0)
            & (base[:, 0] + r_int < rows)
            & (base[:, 1] - r_int >= 0)
            & (base[:, 1] + r_int < cols)
        )
        ok &= inside
        b = base[ok]
        patch = flat[b[:, 0, None, None] + oy[None], b[:, 1, None, None] + ox[None]]
        dy = (b[:, 0, None, None] + oy[None]) - cur[ok, 0, None, None]
        dx = (b[:, 1, None, None] + ox[None]) - cur[ok, 1, None, None]
        w = np.clip(radius + 0.5 - np.hypot(dy, dx), 0.0, 1.0) * np.clip(patch, 0.0, None)
        m = w.sum(axis=(1, 2))
        good = m > 0
        upd = np.zeros((len(b), 2))
        upd[good, 0] = (w * dy).sum(axis=(1, 2))[good] / m[good]
        upd[good, 1] = (w * dx).sum(axis=(1, 2))[good] / m[good]
        idx = np.nonzero(ok)[0]
        cur[idx] += upd
        mass[idx] = m
        ok[idx[~good]] = False
    return cur, np.where(ok, mass, 0.0)


def _refine_with_templates(
    flat: np.ndarray, grid: LensletGrid, tiles: int = 4, n_iter: int = 3, sub: int = 4
) -> LensletGrid:
    """Refine ``grid`` from the support of tile-averaged micro-images (see module doc)."""
    rows, cols = flat.shape
    g = grid
    for _ in range(n_iter):
        kr, lr = g.lenslet_range(flat.shape, whole=True)
        kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
        pitch = float(np.mean(g.pitch_px))
        h = int(math.ceil(0.6 * pitch))
        off = np.arange(-h * sub, h * sub + 1) / sub
        oy, ox = np.meshgrid(off, off, indexing="ij")
        rc, cc = g.lenslet_to_sensor(kk, ll)
        ok = (rc - h > 0) & (rc + h < rows - 1) & (cc - h > 0) & (cc + h < cols - 1)
        er, ec = np.linspace(0, rows, tiles + 1), np.linspace(0, cols, tiles + 1)
        idx, obs = [], []
        for a in range(tiles):
            for b in range(tiles):
                sel = ok & (rc >= er[a]) & (rc < er[a + 1]) & (cc >= ec[b]) & (cc < ec[b + 1])
                if sel.sum() < 4:
                    continue
                rr = rc[sel][:, None, None] + oy[None]
                ccs = cc[sel][:, None, None] + ox[None]
                vals = ndimage.map_coordinates(flat, [rr.ravel(), ccs.ravel()], order=1)
                tmpl = vals.reshape(rr.shape).mean(axis=0)
                lab, _ = ndimage.label(tmpl > 0.5 * np.percentile(tmpl, 90))
                mid = lab[lab.shape[0] // 2, lab.shape[1] // 2]
                if mid == 0:
                    continue
                supp = lab == mid
                dy, dx = oy[supp].mean(), ox[supp].mean()
                km, lm = kk[sel].mean(), ll[sel].mean()
                r0, c0 = g.lenslet_to_sensor(km, lm)
                idx.append((km, lm))
                obs.append((float(r0) + dy, float(c0) + dx))
        if len(obs) < 3:
            break
        design = np.c_[np.ones(len(obs)), np.array(idx)]
        coef, *_ = np.linalg.lstsq(design, np.array(obs), rcond=None)
        g = _grid_from_affine(coef[0], coef[1], coef[2]).recentred(flat.shape)
    return g


def _noise_clipped(image: np.ndarray) -> np.ndarray:
    """The image above its dark level plus three standard deviations of the camera noise
    (estimated from neighbouring-pixel differences), zero elsewhere; hot pixels removed."""
    d = np.diff(image, axis=1)
    sigma = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2.0)
    img = ndimage.median_filter(image, size=3)
    return np.clip(img - np.percentile(img, 1.0) - 3.0 * sigma, 0.0, None)


def _disc_score(clipped: np.ndarray, grid: LensletGrid, fill: float = 0.8) -> float:
    """Fraction of the light above the noise that falls inside the pupil's discs of
    ``grid`` (diameter ``fill`` pitches about each node): near 1 for the right lattice,
    about the discs' share of the area for a wrong one."""
    rows, cols = clipped.shape
    step = 2 if clipped.size > 1 << 20 else 1
    rr, cc = np.mgrid[0:rows:step, 0:cols:step]
    w = clipped[::step, ::step]
    k, l = grid.sensor_to_lenslet(rr, cc)
    dr, dc = grid.lenslet_to_sensor(k - np.round(k), l - np.round(l))
    dist = np.hypot(dr - grid.origin_px[0], dc - grid.origin_px[1])
    total = float(w.sum())
    inside = dist < 0.5 * fill * float(np.mean(grid.pitch_px))
    return float(w[inside].sum()) / total if total > 0 else 0.0


def _refine_with_footprints(
    flat: np.ndarray, grid: LensletGrid, n_iter: int = 4, sub: int = 2
) -> tuple[LensletGrid, int, float]:
    """Refine ``grid`` from the lit footprints of a sparse frame (see module doc).

    Returns the grid, the number of lit lenslets used and the rms residual (px) of
    the footprints' offsets about the fitted lattice.
    """
    rows, cols = flat.shape
    g = grid
    n_used, rms = 0, math.inf
    for _ in range(n_iter):
        kr, lr = g.lenslet_range(flat.shape, whole=True)
        kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
        pitch = float(np.mean(g.pitch_px))
        h = int(math.ceil(0.5 * pitch))
        off = np.arange(-h * sub, h * sub + 1) / sub
        oy, ox = np.meshgrid(off, off, indexing="ij")
        own = (np.abs(oy) <= 0.5 * pitch) & (np.abs(ox) <= 0.5 * pitch)
        rc, cc = g.lenslet_to_sensor(kk, ll)
        ok = (rc - h > 0) & (rc + h < rows - 1) & (cc - h > 0) & (cc + h < cols - 1)
        rr = np.clip(rc[..., None, None] + oy, 0, rows - 1)
        cs = np.clip(cc[..., None, None] + ox, 0, cols - 1)
        vals = ndimage.map_coordinates(flat, [rr.ravel(), cs.ravel()], order=1)
        vals = vals.reshape(rr.shape) * own
        mass = vals.sum(axis=(2, 3)) * ok
        top = float(np.percentile(mass[ok], 99)) if ok.any() else 0.0
        if top <= 0:
            break
        for level in (0.1, 0.2, 0.4):  # split merged footprints until three are apart
            lab, n = ndimage.label(mass > level * top)
            groups = [lab == i for i in range(1, n + 1)]
            groups = [sel for sel in groups if sel.sum() >= 4]
            if len(groups) >= 3:
                break
        if not groups:
            break
        idx, obs, wts = [], [], []
        for sel in groups:
            t = vals[sel].sum(axis=0)
            m = float(t.sum())
            km, lm = float(kk[sel].mean()), float(ll[sel].mean())
            r0, c0 = g.lenslet_to_sensor(km, lm)
            idx.append((km, lm))
            obs.append((float(r0) + (t * oy).sum() / m, float(c0) + (t * ox).sum() / m))
            wts.append(math.sqrt(float(sel.sum())))
        n_used = int(sum(sel.sum() for sel in groups))
        obs_a, w = np.array(obs), np.array(wts)[:, None]
        if len(obs) < 3:  # too few footprints for a lattice: shift the origin only
            pred = np.array([g.lenslet_to_sensor(k, l) for k, l in idx], float)
            shift = np.sum((obs_a - pred) * w, axis=0) / w.sum()
            g = LensletGrid(
                g.pitch_px, g.rotation_deg, (g.origin_px[0] + shift[0], g.origin_px[1] + shift[1])
            ).recentred(flat.shape)
            rms = float(np.sqrt(np.mean(np.sum((obs_a - pred - shift) ** 2, axis=1))))
            continue
        design = np.c_[np.ones(len(obs)), np.array(idx)]
        keep = np.ones(len(obs), bool)
        for _ in range(3):  # footprints of overlapping or clipped cells are lopsided: reject
            coef, *_ = np.linalg.lstsq(design[keep] * w[keep], obs_a[keep] * w[keep], rcond=None)
            d = np.hypot(*(obs_a - design @ coef).T)
            new = d < max(3.0 * 1.4826 * float(np.median(d[keep])), 0.02 * pitch)
            if new.sum() < 3 or np.array_equal(new, keep):
                break
            keep = new
        rms = float(np.sqrt(np.mean(d[keep] ** 2)))
        n_used = int(sum(sel.sum() for sel, k in zip(groups, keep, strict=True) if k))
        g = _grid_from_affine(coef[0], coef[1], coef[2]).recentred(flat.shape)
    return g, n_used, rms


def _calibrate_sparse(clipped: np.ndarray, pitch0: float) -> tuple[LensletGrid, CalibrationReport]:
    """The grid of a clear frame that lights only some lenslets (see module doc)."""
    rows, cols = clipped.shape
    smooth = ndimage.uniform_filter(clipped, size=int(round(3 * pitch0)) | 1)
    floor = max(0.1 * float(np.percentile(smooth, 99)), 1e-12)
    flat = clipped / np.maximum(smooth, floor)  # every lit region weighs alike, the dark ones 0
    u, v, contrast = _oriented_lattice(flat, pitch0, blob=True)
    # orientation only: the spots' period depends on the cells' depths, not the pitch
    r1, r2 = math.atan2(u[1], u[0]), math.atan2(-v[0], v[1])
    rot = math.atan2(math.sin(r1) + math.sin(r2), math.cos(r1) + math.cos(r2))
    centre = ((rows - 1) / 2.0, (cols - 1) / 2.0)
    g0 = LensletGrid((pitch0, pitch0), math.degrees(rot), centre)
    recip = np.linalg.inv(g0.basis)  # rows: the reciprocal vectors (cycles per px)
    yy = np.arange(rows, dtype=float)[:, None] - centre[0]
    xx = np.arange(cols, dtype=float)[None, :] - centre[1]
    phase = []
    for gr, gc in recip:
        z = np.sum(flat * np.exp(-2j * np.pi * gr * yy) * np.exp(-2j * np.pi * gc * xx))
        phase.append(-np.angle(z) / (2.0 * np.pi))
    o = np.array(centre) + g0.basis @ np.array(phase)
    start = LensletGrid((pitch0, pitch0), g0.rotation_deg, (float(o[0]), float(o[1])))
    grid, n_used, rms = _refine_with_footprints(flat, start.recentred(clipped.shape))
    if n_used == 0:
        raise InputError("no lit micro-images found; is the frame lit above the camera noise?")
    if rms > MAX_FOOTPRINT_RESIDUAL_PITCH * pitch0:
        raise InputError(
            f"the lenslet lattice does not fit this image (residual {rms:.2f} px rms over "
            f"{n_used} lit lenslets); check that the optics' {pitch0:.3f} pixels per lenslet "
            "(pixel size, relay, binning) match the camera"
        )
    return grid, CalibrationReport(n_used, 0, rms, contrast)


def _check_pitch(grid: LensletGrid, pitch0: float) -> None:
    """Refuse a measured pitch more than 5 % from the optics'; warn beyond 2 %."""
    for p in grid.pitch_px:
        if abs(p - pitch0) > MAX_PITCH_ERROR * pitch0:
            raise InputError(
                f"the measured lenslet pitch {p:.3f} px is {abs(p / pitch0 - 1):.0%} from the "
                f"optics' {pitch0:.3f} pixels per lenslet; correct the optics file (pixel size, "
                "lenslet pitch, relay magnification) or check the image"
            )
    for p in grid.pitch_px:
        if abs(p - pitch0) > 0.02 * pitch0:
            warnings.warn(
                f"measured lenslet pitch {p:.3f} px differs from the optics' "
                f"{pitch0:.3f} pixels per lenslet by more than 2 %; check the optics file",
                PitchMismatchWarning,
                stacklevel=4,
            )
            break


def _grid_from_affine(o: np.ndarray, u: np.ndarray, v: np.ndarray) -> LensletGrid:
    """LensletGrid of the lattice ``o + k u + l v`` (rotation: mean of both axes')."""
    r1 = math.atan2(u[1], u[0])
    r2 = math.atan2(-v[0], v[1])
    rot = math.degrees(math.atan2(math.sin(r1) + math.sin(r2), math.cos(r1) + math.cos(r2)))
    return LensletGrid((float(np.hypot(*u)), float(np.hypot(*v))), rot, (float(o[0]), float(o[1])))


def calibrate_grid(
    image: np.ndarray,
    optics: Microscope,
    *,
    from_data: bool = False,
    reject_sigma: float = 4.0,
) -> tuple[LensletGrid, CalibrationReport]:
    """Estimate the lenslet grid of a white (flat-field) image, or of data.

    Parameters
    ----------
    image : ndarray, shape (rows, cols)
        White (flat-field) image, camera counts (offset, vignetting, hot
        pixels are handled); with ``from_data`` a frame or the mean of a stack.
    from_data : bool
        No white image: refine with tile templates, and for a clear frame of
        a few cells from their lit footprints (module docstring). Less
        precise than a white image (simulated frames with scattering: centres
        within 0.25 px on 1024 x 1024, 0.55 px on 448 x 448; clear frames:
        0.05 px on the 2048 x 2048 frame of 20 cells, 0.2-0.6 px on 448 x 448).
    optics : Microscope
        Gives the expected pixels per lenslet (used as a starting point and
        checked: a measured pitch more than 2 % away warns, more than 5 %
        is refused).
    reject_sigma : float
        Outlier threshold of the lattice fit, in robust standard deviations.

    Returns
    -------
    grid : LensletGrid
        ``pitch_px`` (row, col), ``rotation_deg``, ``origin_px`` of the
        lenslet nearest the sensor centre, ``lenslets``.
    report : CalibrationReport

    Raises
    ------
    InputError
        For an ``image`` that is not an array (a path: read it first) or an
        ``optics`` that is not a :class:`Microscope`, a non-2-D or non-finite
        image, one too small for a few lenslets, one without a lenslet
        pattern (uniform, pure noise, all zero), a lattice that does not fit
        it (residual above 0.1 pitch) or a pitch more than 5 % from the optics'.
    """
    require_array(image, "image", ndim=2, hint="read a TIFF with lfmloc.io.read_image(path)")
    require_type(
        optics,
        Microscope,
        "optics",
        "give Microscope.preset('song2020') or Microscope.from_toml(path)",
    )
    img = np.asarray(image)
    if not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise InputError(f"image has dtype {img.dtype}; expected integer or real pixels")
    img = img.astype(np.float64)
    if img.ndim != 2:
        raise InputError(f"image has shape {img.shape}; expected a 2-D frame (rows, cols)")
    if not np.all(np.isfinite(img)):
        raise InputError("image contains NaN or infinite pixels")
    pitch0 = optics.pixels_per_lenslet
    if min(img.shape) < 6 * pitch0:
        raise InputError(
            f"image {img.shape} is smaller than 6 lenslets ({6 * pitch0:.0f} px) across"
        )
    if float(img.max() - img.min()) <= 0:
        raise InputError("image is uniform: no lenslet pattern to calibrate from")
    fill = min(optics.micro_image_fill, 1.0)
    if not from_data:
        return _calibrate_lattice(img, pitch0, False, reject_sigma)
    # data: the centroid lattice and the footprints' lattice; the one whose discs hold
    # more of the light is kept, with its warnings
    clipped = _noise_clipped(img)
    tries: list[tuple[float, LensletGrid, CalibrationReport, list]] = []
    errors: list[InputError] = []
    for attempt in ("lattice", "footprints"):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                if attempt == "lattice":
                    grid, report = _calibrate_lattice(img, pitch0, True, reject_sigma)
                else:
                    grid, report = _calibrate_sparse(clipped, pitch0)
                    _check_pitch(grid, pitch0)
            except InputError as exc:
                errors.append(exc)
                continue
        tries.append((_disc_score(clipped, grid, fill), grid, report, list(caught)))
    if not tries:
        raise errors[0]
    _, grid, report, caught = max(tries, key=lambda t: t[0])
    for w in caught:
        warnings.warn(w.message, w.category, stacklevel=2)
    return grid, report


def _calibrate_lattice(
    img: np.ndarray, pitch0: float, from_data: bool, reject_sigma: float
) -> tuple[LensletGrid, CalibrationReport]:
    """Steps 1 to 3 of the module docstring, and the templates for data."""
    flat = _flat_field(img, pitch0)
    u, v, contrast = _oriented_lattice(flat, pitch0)
    rows, cols = img.shape
    centre = np.array([(rows - 1) / 2.0, (cols - 1) / 2.0])
    # seed: the micro-image centre nearest the sensor centre (a maximum of the
    # image smoothed over about a micro-image)
    basis = np.column_stack([u, v])
    h = int(math.ceil(pitch0))
    r0, c0 = int(round(centre[0])), int(round(centre[1]))
    pad = 3 * h
    sub = flat[max(r0 - pad, 0) : r0 + pad + 1, max(c0 - pad, 0) : c0 + pad + 1]
    blur = ndimage.gaussian_filter(sub, 0.3 * pitch0)
    br, bc = r0 - max(r0 - pad, 0), c0 - max(c0 - pad, 0)
    win = blur[br - h : br + h + 1, bc - h : bc + h + 1]
    yy, xx = np.mgrid[-h : h + 1, -h : h + 1]
    maxima = (win == ndimage.maximum_filter(win, size=int(0.6 * pitch0) | 1)) & (
        win > np.median(win)
    )
    if not maxima.any():
        raise InputError("no micro-image found near the sensor centre; is the image lit?")
    dist = np.where(maxima, np.hypot(yy, xx), np.inf)
    iy, ix = np.unravel_index(np.argmin(dist), dist.shape)
    seed, _ = _refine_centres(
        flat, np.array([[r0 + yy[iy, ix], c0 + xx[iy, ix]]], float), 0.45 * pitch0
    )
    o = seed[0]
    # all lenslets predicted inside the sensor
    inv = np.linalg.inv(basis)
    corners = np.array([[0, 0], [0, cols - 1], [rows - 1, 0], [rows - 1, cols - 1]], float) - o
    kl = corners @ inv.T
    kk, ll = np.meshgrid(
        np.arange(math.floor(kl[:, 0].min()) - 1, math.ceil(kl[:, 0].max()) + 2),
        np.arange(math.floor(kl[:, 1].min()) - 1, math.ceil(kl[:, 1].max()) + 2),
        indexing="ij",
    )
    idx = np.c_[kk.ravel(), ll.ravel()].astype(float)
    pred = o + idx @ basis.T
    margin = 0.6 * pitch0
    inside = (
        (pred[:, 0] > margin)
        & (pred[:, 0] < rows - 1 - margin)
        & (pred[:, 1] > margin)
        & (pred[:, 1] < cols - 1 - margin)
    )
    idx, pred = idx[inside], pred[inside]
    found, mass = _refine_centres(flat, pred, 0.45 * pitch0)
    keep = mass > 0
    if keep.sum() < 9:
        raise InputError("too few lenslets could be located; is the image lit?")
    # least squares c = o + k u + l v with iterative rejection
    design = np.c_[np.ones(len(idx)), idx]
    n_rejected = 0
    for _ in range(6):
        coef, *_ = np.linalg.lstsq(design[keep], found[keep], rcond=None)
        res = found - design @ coef
        d = np.hypot(res[:, 0], res[:, 1])
        mad = float(np.median(d[keep])) * 1.4826 + 1e-9
        new = keep & (d < reject_sigma * mad + 0.05)
        if new.sum() == keep.sum() or new.sum() < 9:
            break
        n_rejected += int(keep.sum() - new.sum())
        keep = new
    coef, *_ = np.linalg.lstsq(design[keep], found[keep], rcond=None)
    res = found - design @ coef
    rms = float(np.sqrt(np.mean(np.sum(res[keep] ** 2, axis=1))))
    if rms > MAX_RESIDUAL_PITCH * pitch0 or keep.sum() < 0.5 * len(idx):
        raise InputError(
            f"the lenslet lattice does not fit this image (residual {rms:.2f} px rms, "
            f"{int(keep.sum())} of {len(idx)} lenslets); check that the optics' "
            f"{pitch0:.3f} pixels per lenslet (pixel size, relay, binning) match the camera"
        )
    # rotation: k-step = rp (cos r, sin r), l-step = cp (-sin r, cos r); average both
    grid = _grid_from_affine(coef[0], coef[1], coef[2]).recentred(img.shape)
    if from_data:
        grid = _refine_with_templates(flat, grid)
    _check_pitch(grid, pitch0)
    return grid, CalibrationReport(int(keep.sum()), n_rejected, rms, contrast)
