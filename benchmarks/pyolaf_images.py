"""Light-field test images from pyolaf's independent forward model (no inverse crime).

lfmloc's own simulator shares its PSF code with the localizer; these images are
made with pyolaf 0.2.1 (Broxton et al. 2013 wave-optics model) instead:

1. pyolaf is set up for ``Microscope.preset("song2020")`` as in
   `reference/pyolaf_setup.py` (depth = ``-z``; the lenslets' phase with the vacuum
   wavenumber), at ``newSpacingPx = 57`` (3 x 19 samples per lenslet, a
   lenslet-aligned grid) and ``superResFactor = 19`` (object voxels of
   5 um / 19 = 0.263 um, 19 sub-lenslet source positions per axis).
2. Per depth plane its forward patterns are computed by pyolaf itself:
   ``LFM_calcPSFAllDepths`` (native-plane field; ``+d`` and ``-d`` share one
   integral, pyolaf conjugates), ``LFM_ulensTransmittance`` /
   ``LFM_mlaTransmittance``, ``LFM_computeForwardPatternsWaves`` and
   ``ignoreSmallVals`` (its 0.5 % clamp, each pattern normalised to unit sum),
   i.e. the ``H`` of ``LFM_computeLFMatrixOperators`` without its backward
   patterns. Each pattern is binned 3 x 3 at the lenslet-aligned phase
   (19 px per lenslet) and cached on disk.
3. The volume: uniform balls (radius 5 um) voxelised on pyolaf's object grid
   (4 x 4 lateral and 8 axial sub-samples per voxel), on thin planes
   (``plane_step_um`` apart; each plane stands for its slab). It is projected
   as ``LFM_forwardProject`` does (a voxel at sub-lenslet offset ``a`` of
   lenslet ``n`` adds its weight times ``H[a]``, the quarter patterns flipped
   for the other quadrants, centred on the voxel's image point, ``57 n + 3 a``
   fine pixels), but by direct sparse accumulation of the binned patterns: the
   same linear map, minutes instead of hours (``--validate`` compares it with
   ``pyolaf.project.LFM_forwardProject`` on one cell and one plane).
4. Resampling onto the camera: the lenslet-aligned image (photons per
   rectified pixel) is put on a sensor canvas (:mod:`lfmloc.forward.simulate`) of the
   rotated, non-integer (19.23 px per lenslet) grid with a sub-pixel offset
   and integrated over every camera pixel (3 x 3 Gauss rule, bilinear
   interpolation; photons conserved). The patterns sum to one and the voxels
   of a cell to its brightness, so a cell's detected photons equal its
   brightness when all its light falls on the sensor. Noise:
   ``lfmloc.forward.simulate.Camera().record``.

Output (``make_pyolaf_image``): a dict with ``raw`` (uint16), ``expected``
(float32 photons), ``truth`` (n x 5: x_um, y_um, z_um, radius_um, brightness;
lfmloc's sensor frame, z > 0 deeper), ``grid`` (LensletGrid), ``optics``
(sized Microscope) and ``meta``. ``python benchmarks/pyolaf_images.py`` writes
``seed<k>.npz`` (keys raw, truth, grid, optics, meta) to
``$LFMLOC_CACHE_DIR/pyolaf_images/`` (default ``~/.cache/lfmloc/pyolaf_images``),
prints the sanity check against lfmloc's own simulation of one cell per depth
(relative L2, per-lenslet light centroids) and, with ``--localize``, runs
lfmloc's localizer on each image and prints the metrics.

Cost: pyolaf's native-plane integral dominates (minutes per ``|depth|`` at
57 px per lenslet); cells therefore share a few depths (default -15 and
+15 um, four planes 2.5 um apart each, i.e. four integrals).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import math
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from lfmloc.cache import cache_dir
from lfmloc.decode.grid import LensletGrid
from lfmloc.forward import simulate as sim
from lfmloc.optics import Microscope

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reference"))

BIN = 3  # pyolaf samples per rectified pixel along each axis (57 -> 19 px per lenslet)
TOL = 0.005  # pyolaf's tolLFpsf in LFM_computeLFMatrixOperators
# 2: the grid holds the exact cone (pyolaf's LFM_computePSFsize is paraxial), and the
# sampling follows the optics' pixels per lenslet (was fixed at 57 / 19, the paper's)
PATTERN_VERSION = 2


def spacing_px(optics: Microscope) -> int:
    """pyolaf ``newSpacingPx``: 3 samples per rectified pixel (57 for the paper's 19 px)."""
    return BIN * optics.rectified_pixels_per_lenslet


def tex(optics: Microscope) -> int:
    """pyolaf ``superResFactor``: one object voxel per rectified pixel (19 for the paper)."""
    return optics.rectified_pixels_per_lenslet


# ----------------------------------------------------------------------------- pyolaf setup
def _import_pyolaf():
    import yaml
    from pyolaf import geometry, lf

    return yaml, geometry, lf


def _fast_masks(geometry):
    """pyolaf's ``LFM_fixMask`` on a regular grid, without the minutes
    (`pyolaf_setup.pyolaf_fast_masks` (reference/pyolaf_setup.py))."""
    from pyolaf_setup import pyolaf_fast_masks

    return pyolaf_fast_masks()


def _quiet():
    """Silence pyolaf's prints (progress bars go to stderr and stay)."""
    return contextlib.redirect_stdout(io.StringIO())


def pyolaf_camera(optics: Microscope) -> dict:
    """pyolaf's Camera for ``optics`` (`pyolaf_setup.pyolaf_camera`), quietly."""
    from pyolaf_setup import pyolaf_camera as camera

    with _quiet():
        return camera(optics, spacing_px(optics))


def pyolaf_geometry(
    optics: Microscope, depths_pyolaf: np.ndarray, n_lenslets: int | None = None
) -> tuple[dict, dict, dict, int]:
    """Camera, Resolution and lenslet centres (``n_lenslets`` odd, image of
    ``spacing_px n_lenslets`` px; default enough for the grid), with the sampling grids of
    ``LFM_computeLFMatrixOperators`` filled in for ``depths_pyolaf``; and the half-width of
    the pattern grid, which holds the exact cone of the deepest depth
    (`pyolaf_setup.footprint_half_lenslets`)."""
    from pyolaf_setup import footprint_half_lenslets

    _, geometry, lf = _import_pyolaf()
    cam = pyolaf_camera(optics)
    d = np.sort(np.asarray(depths_pyolaf, float))
    step = float(np.diff(d).min()) if len(d) > 1 else 1.0
    size = footprint_half_lenslets(optics, float(np.abs(d).max()))
    if n_lenslets is None:
        n_lenslets = 2 * (size + 4) + 1  # pyolaf's MLA uses the centres within size + 3
    with _quiet(), _fast_masks(geometry):
        centres, res, _, _ = geometry.LFM_computeGeometryParameters(
            cam,
            np.array([]),
            [float(d.min()), float(d.max())],
            step,
            tex(optics),
            False,
            imgSize=np.array([spacing_px(optics) * n_lenslets] * 2),
        )
    from pyolaf_setup import pyolaf_sampling_grids

    with _quiet():
        half = pyolaf_sampling_grids(cam, res, centres, min_size=size)
    res["depths"] = d.copy()
    return cam, res, centres, half


def _bin_pattern(p: np.ndarray) -> np.ndarray:
    """Bin a (2 half + 1)^2 fine pattern (centre = the source's image point, at a
    lenslet-phase ``28 + 3 a`` fine pixel) 3 x 3 onto the 19 px grid: pad one sample
    each side so the bins are the rectified pixels; the binned centre is ``half / 3``."""
    q = np.pad(p, 1)
    s = q.shape[0] // BIN
    return q.reshape(s, BIN, s, BIN).sum(axis=(1, 3))


def pyolaf_patterns(
    optics: Microscope,
    abs_depth: float,
    depths_pyolaf_all: np.ndarray,
    *,
    cache: bool = True,
    log=print,
) -> tuple[np.ndarray, np.ndarray, float]:
    """pyolaf's forward patterns at pyolaf depths ``+abs_depth`` and ``-abs_depth``.

    Returns ``(patterns, depths, seconds)``: ``patterns[j, i1, i2]`` is the binned
    (19 px per lenslet) unit-sum light field of a source at sub-lenslet voxel
    ``(i1, i2)`` of the quarter (``i - 9`` voxels from the lenslet centre,
    ``i = 0..9``) at pyolaf depth ``depths[j]``, centred on the source's image
    point. The grid size is set by the deepest of ``depths_pyolaf_all``.
    """
    _, _, lf = _import_pyolaf()

    dmax = float(np.max(np.abs(depths_pyolaf_all)))
    depths = np.array([-abs_depth, abs_depth]) if abs_depth > 0 else np.array([0.0])
    key = json.dumps(
        {
            "v": PATTERN_VERSION,
            "optics": optics.replace(sensor_shape_px=(8, 8)).to_toml(),
            "depths": depths.tolist(),
            "dmax": dmax,
            "spacing": spacing_px(optics),
            "tex": tex(optics),
            "tol": TOL,
        },
        sort_keys=True,
    )
    h = hashlib.sha1(key.encode()).hexdigest()[:16]
    path = cache_dir() / "pyolaf_patterns" / f"{h}.npz"
    if cache and path.exists():
        with np.load(path) as z:
            return z["patterns"], z["depths"], float(z["seconds"])
    t0 = time.perf_counter()
    cam, res, _, half = pyolaf_geometry(optics, [-dmax, dmax])
    res["depths"] = depths.copy()
    with _quiet():
        stack = lf.LFM_calcPSFAllDepths(cam, res)
    t1 = time.perf_counter()
    log(f"  pyolaf native-plane field |depth| {abs_depth:g} um: {t1 - t0:.0f} s")
    vac = dict(cam)
    vac["k"] = 2 * math.pi / optics.wavelength_um  # lenslets in air (reference/pyolaf_setup.py)
    mla = lf.LFM_mlaTransmittance(vac, res, lf.LFM_ulensTransmittance(vac, res))
    with _quiet():
        H = lf.LFM_computeForwardPatternsWaves(stack, mla, vac, res)
        H = lf.ignoreSmallVals(H, TOL)
    n1, n2, nd = H.shape
    s = _bin_pattern(np.zeros((2 * half + 1, 2 * half + 1))).shape[0]
    out = np.zeros((nd, n1, n2, s, s), np.float32)
    for j in range(nd):
        for a in range(n1):
            for b in range(n2):
                out[j, a, b] = _bin_pattern(H[a, b, j].toarray())
    secs = time.perf_counter() - t0
    log(f"  pyolaf forward patterns |depth| {abs_depth:g} um: {secs - (t1 - t0):.0f} s")
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, patterns=out, depths=res["depths"], seconds=secs)
        os.replace(tmp, path)
    return out, np.asarray(res["depths"], float), secs


def _full_pattern(quarter: np.ndarray, a: int, b: int) -> np.ndarray:
    """Pattern of sub-lenslet voxel ``(a, b)`` (0..18) from the quarter (0..9), as
    pyolaf's ``get_filters_forward`` does (flip for the other quadrants)."""
    nh = quarter.shape[0]  # 10
    n = 2 * nh - 1  # 19
    p = quarter[min(a, n - 1 - a), min(b, n - 1 - b)]
    if a >= nh:
        p = p[::-1, :]
    if b >= nh:
        p = p[:, ::-1]
    return p


# ----------------------------------------------------------------------------- volume
def ball_voxels(
    k_c: float,
    l_c: float,
    z_c: float,
    radius_um: float,
    brightness: float,
    planes_z: np.ndarray,
    pitch_um: float,
    tex: int = 19,
    sub_xy: int = 4,
    sub_z: int = 8,
) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Voxel weights of a uniform ball on pyolaf's object grid.

    ``(k_c, l_c)``: centre in lenslet units of the lfmloc grid, ``z_c`` lfmloc depth.
    Voxel ``r`` (integer) along a lenslet axis is centred at ``r / tex`` lenslets;
    plane ``j`` (lfmloc depth ``planes_z[j]``) holds the slab of half the plane
    spacing either side. Returns ``(j, r_k, r_l, w)`` per plane, the weights summing
    to ``brightness`` over all planes.
    """
    dz = float(np.min(np.diff(np.sort(planes_z)))) if len(planes_z) > 1 else 2 * radius_um
    lo, hi = float(planes_z.min()) - dz / 2, float(planes_z.max()) + dz / 2
    if z_c - radius_um < lo - 1e-9 or z_c + radius_um > hi + 1e-9:
        raise ValueError(f"ball at z = {z_c} um is not covered by the planes {planes_z}")
    vox = pitch_um / tex
    rv = radius_um / vox
    rk = np.arange(math.floor(k_c * tex - rv) - 1, math.ceil(k_c * tex + rv) + 2)
    rl = np.arange(math.floor(l_c * tex - rv) - 1, math.ceil(l_c * tex + rv) + 2)
    s_xy = (np.arange(sub_xy) + 0.5) / sub_xy - 0.5
    yk = ((rk[:, None] + s_xy[None, :]) / tex - k_c) * pitch_um  # um from the centre
    xl = ((rl[:, None] + s_xy[None, :]) / tex - l_c) * pitch_um
    r2_lat = yk[:, :, None, None] ** 2 + xl[None, None, :, :] ** 2
    out = []
    total = 0.0
    for j, zp in enumerate(planes_z):
        s_z = zp + ((np.arange(sub_z) + 0.5) / sub_z - 0.5) * dz - z_c
        inside = (r2_lat[..., None] + s_z**2 <= radius_um**2).sum(axis=(1, 3, 4))
        w = inside.astype(float)
        if w.sum() == 0:
            continue
        ii, jj = np.nonzero(w)
        out.append((j, rk[ii], rl[jj], w[ii, jj]))
        total += w.sum()
    return [(j, a, b, w * brightness / total) for j, a, b, w in out]


# ----------------------------------------------------------------------------- scene
def _place_cells(
    rng: np.random.Generator,
    n_cells: int,
    fov_half_um: float,
    margin_um: float,
    min_sep_um: float,
    cell_depths_um: tuple[float, ...],
) -> np.ndarray:
    half = fov_half_um - margin_um
    pts: list[np.ndarray] = []
    tries = 0
    while len(pts) < n_cells:
        tries += 1
        if tries > 100000:
            raise RuntimeError("cannot place the cells; lower n_cells or min_separation_um")
        p = np.array([rng.uniform(-half, half), rng.uniform(-half, half)])
        if pts and np.min(np.linalg.norm(np.array(pts) - p, axis=1)) < min_sep_um:
            continue
        pts.append(p)
    z = np.array([cell_depths_um[i % len(cell_depths_um)] for i in range(n_cells)], float)
    return np.column_stack([np.array(pts), z])


def _planes_for(cell_depths_um, radius_um: float, step_um: float) -> np.ndarray:
    """lfmloc depths of the planes: ``ceil(2 R / step)`` slabs centred on each cell depth."""
    n = max(1, math.ceil(2 * radius_um / step_um - 1e-9))
    rel = (np.arange(n) - (n - 1) / 2) * step_um
    return np.unique(np.round(np.concatenate([z + rel for z in cell_depths_um]), 9))


# ----------------------------------------------------------------------------- image
def make_pyolaf_image(
    seed: int,
    n_cells: int = 8,
    sensor_px: int = 448,
    *,
    optics: Microscope | None = None,
    rotation_deg: float = -1.3,
    offset_px: tuple[float, float] | None = None,
    cell_depths_um: tuple[float, ...] = (-15.0, 15.0),
    radius_um: float = 5.0,
    plane_step_um: float = 2.5,
    brightness_range: tuple[float, float] = (3e4, 8e4),
    min_separation_um: float = 20.0,
    margin_um: float = 15.0,
    camera: sim.Camera | None = None,
    keep_cells: tuple[int, ...] = (),
    cache: bool = True,
    log=print,
) -> dict:
    """A raw light-field frame of ``n_cells`` balls made with pyolaf's forward model.

    Cells sit at random lateral positions (at least ``min_separation_um`` apart
    laterally, ``margin_um`` from the edges), alternately at the depths
    ``cell_depths_um`` (lfmloc convention, z > 0 deeper), brightness uniform in
    ``brightness_range`` detected photons. ``offset_px`` (default random in
    +-0.5 px) shifts the lenslet grid on the sensor. ``keep_cells`` lists cells
    whose own noise-free camera images are returned in ``cell_images``.
    """
    t_start = time.perf_counter()
    rng = np.random.default_rng(seed)
    base = Microscope.preset("song2020") if optics is None else optics
    shape = (int(sensor_px), int(sensor_px))
    sized = base.replace(sensor_shape_px=shape)
    if offset_px is None:
        offset_px = tuple(float(v) for v in rng.uniform(-0.5, 0.5, 2))
    grid = LensletGrid.from_optics(sized, rotation_deg, offset_px)
    p_um = sized.lenslet_pitch_specimen_um
    fov_half = sensor_px * sized.pixel_size_specimen_um / 2.0
    xyz = _place_cells(rng, n_cells, fov_half, margin_um, min_separation_um, cell_depths_um)
    bright = rng.uniform(*brightness_range, size=n_cells)
    truth = np.column_stack([xyz, np.full(n_cells, radius_um), bright])
    scene = sim.Scene(*truth.T)
    x_l, y_l = sim._to_lenslet_frame(sized, grid, scene)
    k_c, l_c = y_l / p_um, x_l / p_um

    planes_z = _planes_for(cell_depths_um, radius_um, plane_step_um)  # lfmloc z
    depths_pyolaf = -planes_z
    abs_depths = np.unique(np.abs(np.round(depths_pyolaf, 9)))

    # canvas of the lenslets touching the sensor, padded by the patterns' reach
    cv = sim._sensor_canvas(grid, shape, sized.rectified_pixels_per_lenslet)
    q = cv.q
    timings: dict = {"patterns_s": {}}
    rect = None
    pad = 0
    cell_canvases: dict[int, np.ndarray] = {}
    per_cell_sum = np.zeros(n_cells)
    voxels = [
        ball_voxels(k_c[i], l_c[i], truth[i, 2], radius_um, bright[i], planes_z, p_um, tex(sized))
        for i in range(n_cells)
    ]
    nv = tex(sized)  # voxels per lenslet
    hv = (nv - 1) // 2  # the centre voxel
    for ad in abs_depths:
        pats, pdepths, secs = pyolaf_patterns(sized, float(ad), depths_pyolaf, cache=cache, log=log)
        timings["patterns_s"][f"{ad:g}"] = secs
        s = pats.shape[-1]
        c = (s - 1) // 2  # binned index of the source's image point
        if rect is None:
            pad = c + q
            rect = np.zeros((cv.image.shape[0] + 2 * pad, cv.image.shape[1] + 2 * pad))
            cell_canvases = {i: np.zeros_like(rect) for i in keep_cells}
        for jd, dp in enumerate(pdepths):
            zp = -dp
            jplane = np.nonzero(np.isclose(planes_z, zp))[0]
            if len(jplane) == 0:
                continue
            for i in range(n_cells):
                for j, rk, rl, w in voxels[i]:
                    if j != jplane[0]:
                        continue
                    # rectified pixel of voxel r: 19 (n - kr.start) + 9 + a = r + 19 kr0 + 9
                    ok = rk - q * cv.origin[0] + (q - 1) // 2 + pad - c
                    ol = rl - q * cv.origin[1] + (q - 1) // 2 + pad - c
                    target = cell_canvases.get(i)
                    for t in range(len(w)):
                        a = int((rk[t] + hv) % nv)  # sub-lenslet voxel 0..18 (9 = centre)
                        b = int((rl[t] + hv) % nv)
                        pat = w[t] * _full_pattern(pats[jd], a, b)
                        rect[ok[t] : ok[t] + s, ol[t] : ol[t] + s] += pat
                        if target is not None:
                            target[ok[t] : ok[t] + s, ol[t] : ol[t] + s] += pat
                    per_cell_sum[i] += w.sum()
    t_proj = time.perf_counter()

    def to_camera(img: np.ndarray) -> np.ndarray:
        cv.image[:] = img[pad:-pad, pad:-pad].astype(np.float32)
        return sim._integrate(cv, grid, shape)

    expected = to_camera(rect).astype(np.float32)
    cam = sim.Camera() if camera is None else camera
    raw = cam.record(expected, rng)
    cell_images = {i: to_camera(img).astype(np.float32) for i, img in cell_canvases.items()}
    timings["total_s"] = time.perf_counter() - t_start
    timings["projection_and_resampling_s"] = time.perf_counter() - t_proj
    meta = {
        "seed": int(seed),
        "generator": "benchmarks/pyolaf_images.py",
        "pyolaf": {
            "version": _pyolaf_version(),
            "newSpacingPx": spacing_px(sized),
            "superResFactor": tex(sized),
            "binning": BIN,
            "tolLFpsf": TOL,
            "lenslet_wavenumber": "vacuum (2 pi / lambda)",
            "depth_convention": "pyolaf depth = -z",
            "planes_z_um": planes_z.tolist(),
            "abs_depths_um": abs_depths.tolist(),
            "projector": "direct accumulation of H (as LFM_forwardProject), binned 3 x 3",
        },
        "scene": {
            "cell_depths_um": list(cell_depths_um),
            "radius_um": radius_um,
            "plane_step_um": plane_step_um,
            "brightness_range": list(brightness_range),
            "min_separation_um": min_separation_um,
            "margin_um": margin_um,
        },
        "grid": grid.to_dict(),
        "rotation_deg": rotation_deg,
        "offset_px": list(offset_px),
        "camera": {
            "offset_adu": cam.offset_adu,
            "read_noise_e": cam.read_noise_e,
            "gain_e_per_adu": cam.gain_e_per_adu,
        },
        "voxel_photons": per_cell_sum.tolist(),
        "timings": timings,
    }
    return {
        "raw": raw,
        "expected": expected,
        "truth": truth,
        "grid": grid,
        "optics": sized,
        "meta": meta,
        "cell_images": cell_images,
    }


def _pyolaf_version() -> str:
    try:
        from importlib.metadata import version

        return version("pyolaf")
    except Exception:  # noqa: BLE001
        return "unknown"


def save_image(d: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(
        tmp,
        raw=d["raw"],
        truth=d["truth"],
        grid=json.dumps(d["grid"].to_dict()),
        optics=d["optics"].to_toml(),
        meta=json.dumps(d["meta"]),
    )
    os.replace(tmp, path)


def load_image(path: Path) -> dict:
    """Read a cached image back: raw, truth, grid (LensletGrid), optics, meta."""
    with np.load(path) as z:
        optics = Microscope.from_toml_string(str(z["optics"]))
        return {
            "raw": z["raw"],
            "truth": z["truth"],
            "grid": LensletGrid.from_dict(json.loads(str(z["grid"]))),
            "optics": optics,
            "meta": json.loads(str(z["meta"])),
        }


def output_dir() -> Path:
    return cache_dir() / "pyolaf_images"


# ----------------------------------------------------------------------------- checks
def lenslet_centroids(img: np.ndarray, grid: LensletGrid, frac: float = 0.02) -> dict:
    """Per-lenslet light and its centroid (px, relative to the lenslet centre) for the
    lenslets holding more than ``frac`` of the brightest lenslet's light."""
    rows, cols = np.indices(img.shape)
    k, l = grid.sensor_to_lenslet(rows, cols)
    kk, ll = np.round(k).astype(int), np.round(l).astype(int)
    keys = (kk - kk.min()) * (ll.max() - ll.min() + 1) + (ll - ll.min())
    n = keys.max() + 1
    tot = np.bincount(keys.ravel(), img.ravel(), n)
    r0, c0 = grid.lenslet_to_sensor(kk, ll)
    cr = np.bincount(keys.ravel(), (img * (rows - r0)).ravel(), n)
    cc = np.bincount(keys.ravel(), (img * (cols - c0)).ravel(), n)
    sel = np.nonzero(tot > frac * tot.max())[0]
    return {int(s): (float(tot[s]), float(cr[s] / tot[s]), float(cc[s] / tot[s])) for s in sel}


def sanity_check(d: dict, i: int, log=print) -> dict:
    """Compare cell ``i``'s pyolaf image with lfmloc's own simulation of that cell
    (and of the cell at the opposite depth, to show a sign error would stand out)."""
    optics, grid, t = d["optics"], d["grid"], d["truth"][i]
    ours = d["cell_images"][i].astype(float)

    def lfmloc_image(z: float) -> np.ndarray:
        sc = sim.Scene([t[0]], [t[1]], [z], [t[3]], [t[4]])
        return sim.simulate(optics, sc, None, grid=grid, camera=None).expected.astype(float)

    ref = lfmloc_image(t[2])
    flip = lfmloc_image(-t[2])
    rel = float(np.linalg.norm(ours - ref) / np.linalg.norm(ref))
    rel_flip = float(np.linalg.norm(ours - flip) / np.linalg.norm(ref))
    c = float(np.vdot(ref, ours) / np.vdot(ref, ref))
    rel_fit = float(np.linalg.norm(c * ref - ours) / np.linalg.norm(ours))
    a, b = lenslet_centroids(ours, grid), lenslet_centroids(ref, grid)
    common = sorted(set(a) & set(b))
    w = np.array([b[s][0] for s in common])
    dc = np.array([[a[s][1] - b[s][1], a[s][2] - b[s][2]] for s in common])
    ca = np.array([[a[s][1], a[s][2]] for s in common])
    cb = np.array([[b[s][1], b[s][2]] for s in common])
    out = {
        "cell": i,
        "z_um": float(t[2]),
        "sum_pyolaf": float(ours.sum()),
        "sum_lfmloc": float(ref.sum()),
        "rel_l2": rel,
        "rel_l2_best_scale": rel_fit,
        "best_scale": c,
        "rel_l2_vs_flipped_depth": rel_flip,
        "n_lenslets": len(common),
        "centroid_diff_px_weighted_rms": float(np.sqrt(np.sum(w[:, None] * dc**2) / w.sum())),
        "centroid_spread_px_weighted_rms": float(np.sqrt(np.sum(w[:, None] * cb**2) / w.sum())),
        "centroid_corr": float(np.corrcoef(ca.ravel(), cb.ravel())[0, 1]),
    }
    log(
        f"  cell {i} (z = {t[2]:+.1f} um): photons pyolaf {out['sum_pyolaf']:.0f} / lfmloc "
        f"{out['sum_lfmloc']:.0f}; relative L2 {rel:.3f} (best scale {c:.3f}: {rel_fit:.3f}); "
        f"vs lfmloc at -z {rel_flip:.3f}"
    )
    log(
        f"    per-lenslet centroids over {len(common)} lenslets: pyolaf - lfmloc rms "
        f"{out['centroid_diff_px_weighted_rms']:.3f} px (centroid spread "
        f"{out['centroid_spread_px_weighted_rms']:.3f} px, correlation {out['centroid_corr']:.3f})"
    )
    order = np.argsort(-w)[:5]
    for s in order:
        log(
            f"    lenslet {common[s]}: light {a[common[s]][0]:.0f} / {b[common[s]][0]:.0f}, "
            f"centroid pyolaf ({ca[s, 0]:+.2f}, {ca[s, 1]:+.2f}) lfmloc "
            f"({cb[s, 0]:+.2f}, {cb[s, 1]:+.2f}) px"
        )
    return out


def validate_projector(optics: Microscope, z_um: float, planes_z, log=print) -> float:
    """Relative L2 between this module's projector and ``pyolaf.project.LFM_forwardProject``
    for one off-centre ball on one plane (binned 3 x 3)."""
    _, geometry, lf = _import_pyolaf()
    from pyolaf.project import LFM_forwardProject

    depths_pyolaf = -np.asarray(planes_z)
    dp = float(-z_um)
    pats, pdepths, _ = pyolaf_patterns(optics, abs(dp), depths_pyolaf, log=log)
    jd = int(np.argmin(np.abs(pdepths - dp)))
    cam, res, _, half = pyolaf_geometry(optics, [-np.max(np.abs(depths_pyolaf)), 0.0])
    sp, nv = spacing_px(optics), tex(optics)
    hv = (nv - 1) // 2
    nl = 2 * (half // sp) + 5
    with _quiet(), _fast_masks(geometry):
        centres, res2, _, _ = geometry.LFM_computeGeometryParameters(
            cam, np.array([]), [dp, dp], 1.0, nv, False, imgSize=np.array([sp * nl] * 2)
        )
    res2.update({k: res[k] for k in ("yspace", "xspace", "yMLspace", "xMLspace")})
    res2["usedLensletCenters"] = res["usedLensletCenters"]
    res2["depths"] = np.array([dp])
    # H at that one depth (recomputed: pyolaf's LFM_forwardProject needs its csr patterns)
    with _quiet():
        stack = lf.LFM_calcPSFAllDepths(cam, res2)
    vac = dict(cam)
    vac["k"] = 2 * math.pi / optics.wavelength_um
    mla = lf.LFM_mlaTransmittance(vac, res2, lf.LFM_ulensTransmittance(vac, res2))
    with _quiet():
        H = lf.ignoreSmallVals(lf.LFM_computeForwardPatternsWaves(stack, mla, vac, res2), TOL)
    # a ball 0.37 lenslet off the centre, its weights on the nearest plane only
    k_c, l_c = 0.37, -0.21
    vox = ball_voxels(
        k_c, l_c, z_um, 5.0, 1.0, np.array([z_um]), optics.lenslet_pitch_specimen_um, nv
    )
    _, rk, rl, w = vox[0]
    n_vox = nv * nl
    vol = np.zeros((n_vox, n_vox, 1), np.float32)
    off_v = (n_vox + 1) // 2  # pyolaf: voxel index of the centre lenslet's centre
    vol[off_v + rk, off_v + rl, 0] = w
    with _quiet():
        proj = np.asarray(
            LFM_forwardProject(H, vol, centres, res2, np.array([sp * nl] * 2), "quarter")
        )
    theirs = proj.reshape(nl * nv, BIN, nl * nv, BIN).sum(axis=(1, 3))
    s = pats.shape[-1]
    c = (s - 1) // 2
    ours = np.zeros((nl * nv + 2 * s, nl * nv + 2 * s))
    k0 = (nl - 1) // 2 * nv + hv + s - c  # rectified index of voxel 0, padded
    for t in range(len(w)):
        a, b = int((rk[t] + hv) % nv), int((rl[t] + hv) % nv)
        ours[k0 + rk[t] : k0 + rk[t] + s, k0 + rl[t] : k0 + rl[t] + s] += w[t] * _full_pattern(
            pats[jd], a, b
        )
    ours = ours[s:-s, s:-s]
    rel = float(np.linalg.norm(ours - theirs) / np.linalg.norm(theirs))
    log(
        f"  projector vs LFM_forwardProject (z {z_um:+g} um, one plane): relative L2 {rel:.2e}; "
        f"sums {ours.sum():.4f} / {theirs.sum():.4f}"
    )
    return rel


def run_localizer(d: dict, log=print) -> dict | None:
    from lfmloc import localize as lz
    from lfmloc.localize.evaluate import evaluate

    try:
        settings = lz.Settings(depth_min_um=-50, depth_max_um=50)
        t0 = time.perf_counter()
        models = lz.prepare(d["optics"], settings)
        res = lz.localize(d["raw"], models, d["grid"], sim.Camera())
        secs = time.perf_counter() - t0
        ev = evaluate(res.positions, d["truth"][:, :3])
    except Exception:  # noqa: BLE001
        log("  localize failed:\n" + traceback.format_exc())
        return None
    log(f"  localize: {secs:.0f} s, {len(res)} cells found")
    log("\n".join("    " + line for line in ev.table().splitlines()))
    pos = np.asarray(res.positions)
    for row in d["truth"]:
        if len(pos):
            j = int(np.argmin(np.linalg.norm(pos - row[:3], axis=1)))
            e = pos[j] - row[:3]
            log(
                f"    truth ({row[0]:+6.1f}, {row[1]:+6.1f}, {row[2]:+6.1f}) nearest estimate "
                f"error ({e[0]:+.2f}, {e[1]:+.2f}, {e[2]:+.2f}) um"
            )
    return {"seconds": secs, **ev.to_dict()}


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--n-cells", type=int, default=8)
    ap.add_argument("--sensor-px", type=int, default=448)
    ap.add_argument("--depths", type=float, nargs="+", default=[-15.0, 15.0])
    ap.add_argument("--plane-step", type=float, default=2.5)
    ap.add_argument("--rotation", type=float, default=-1.3)
    ap.add_argument("--localize", action="store_true", help="run lfmloc's localizer on each")
    ap.add_argument("--validate", action="store_true", help="check the projector (slow)")
    ap.add_argument("--no-check", action="store_true", help="skip the lfmloc comparison")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    out = output_dir() if args.out is None else args.out
    log = print
    summary = []
    for seed in args.seeds:
        log(f"seed {seed}: generating ({args.n_cells} cells, {args.sensor_px} px)")
        depths = tuple(args.depths)
        keep = () if args.no_check else tuple(range(min(len(depths), args.n_cells)))
        d = make_pyolaf_image(
            seed,
            args.n_cells,
            args.sensor_px,
            rotation_deg=args.rotation,
            cell_depths_um=depths,
            plane_step_um=args.plane_step,
            keep_cells=keep,
            log=log,
        )
        t = d["meta"]["timings"]
        log(f"  done in {t['total_s']:.0f} s; pattern times {t['patterns_s']}")
        if keep:
            d["meta"]["sanity_check"] = [sanity_check(d, i, log) for i in keep]
        if args.validate and seed == args.seeds[0]:
            planes = np.array(d["meta"]["pyolaf"]["planes_z_um"])
            d["meta"]["projector_vs_LFM_forwardProject"] = validate_projector(
                d["optics"], float(planes[0]), planes, log
            )
        path = out / f"seed{seed}.npz"
        save_image(d, path)
        log(f"  wrote {path}")
        if args.localize:
            ev = run_localizer(d, log)
            summary.append((seed, ev))
    if summary:
        log("summary (seed: recall, precision, RMSE x/y/z, bias x/y/z um)")
        for seed, ev in summary:
            if ev is None:
                log(f"  {seed}: localize failed")
                continue
            log(
                f"  {seed}: {ev['recall']:.2f}, {ev['precision']:.2f}, "
                f"{ev['rmse_x_um']:.2f}/{ev['rmse_y_um']:.2f}/{ev['rmse_z_um']:.2f}, "
                f"{ev['bias_x_um']:+.2f}/{ev['bias_y_um']:+.2f}/{ev['bias_z_um']:+.2f}"
            )


if __name__ == "__main__":
    sys.exit(main())
