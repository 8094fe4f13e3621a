"""pyolaf as an independent reference (tests, benchmarks, experiments; not installed with lfmloc).

pyolaf 0.2.1 (a dev / test dependency, imported only here and only when
called) implements the Broxton et al. 2013 light-field PSF. These helpers
configure it for a :class:`~lfmloc.optics.Microscope` on an ideal lenslet grid
(no white image) and compute its sensor pattern of an on-axis point, with the
conventions aligned to lfmloc's as far as pyolaf allows (docs/explanation/physics.md lists
the differences):

* depth: pyolaf's depth is ``-z``;
* lenslet phase: the vacuum wavenumber (pyolaf uses the medium's);
* sampling: ``spacing_px`` samples per lenslet (57 = 3 x 19 converges; its
  default 19 aliases the lenslet phase for the paper's optics).
"""

from __future__ import annotations

import contextlib
import math
import tempfile
from pathlib import Path

import numpy as np

from lfmloc.errors import LfmlocError
from lfmloc.optics import Microscope

__all__ = [
    "footprint_half_lenslets",
    "pyolaf_camera",
    "pyolaf_fast_masks",
    "pyolaf_point_pattern",
    "pyolaf_sampling_grids",
    "pyolaf_setup",
]


def _import_pyolaf():
    try:
        import yaml
        from pyolaf import geometry, lf
    except ImportError:
        raise LfmlocError(
            "pyolaf is not installed; install the dev extra (pip install -e '.[dev]')"
        ) from None
    return yaml, geometry, lf


def pyolaf_camera(optics: Microscope, spacing_px: int) -> dict:
    """pyolaf's ``Camera`` for ``optics`` at ``spacing_px`` samples per lenslet."""
    yaml, geometry, _ = _import_pyolaf()
    cfg = dict(
        gridType="reg",
        focus="single",
        plenoptic=1,
        M=optics.magnification,
        NA=optics.numerical_aperture,
        n=optics.medium_index,
        ftl=optics.tube_focal_length_mm * 1000.0,
        lensPitch=optics.lenslet_pitch_um,
        pixelPitch=optics.pixel_size_um,
        fm=optics.lenslet_focal_length_um,
        uLensMask=1,
        WaveLength=optics.wavelength_um,
        tube2mla=0,
        mla2sensor=0,
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "camera.yaml"
        path.write_text(yaml.safe_dump(cfg))
        return geometry.LFM_setCameraParams(str(path), spacing_px)


def footprint_half_lenslets(optics: Microscope, max_abs_depth_um: float) -> int:
    """Half-width (lenslets) of a pattern grid that holds all the light of an on-axis point
    ``max_abs_depth_um`` from the native plane: the exact cone ``|z| tan(alpha)``, half a
    lenslet, three Airy radii and one lenslet of margin (lfmloc's own window rule).

    pyolaf sizes its grid with ``LFM_computePSFsize``, a paraxial estimate (``|z| NA / n``
    instead of ``|z| tan(alpha)``) plus two lenslets: enough at NA 0.5 in air (tan / sin =
    1.15), but for the paper's NA 1.0 in water (tan / sin = 1.51) the grid ends at the
    cone's rim near 50-70 um and cuts into it beyond (22 lenslets against 22.8 at 100 um)."""
    airy = 3.0 * optics.wavelength_um / optics.numerical_aperture
    r = abs(max_abs_depth_um) * math.tan(optics.aperture_half_angle_rad) + airy
    return int(math.ceil(r / optics.lenslet_pitch_specimen_um + 0.5)) + 1


def pyolaf_setup(optics: Microscope, spacing_px: int, depths_pyolaf_um) -> tuple[dict, dict, int]:
    """pyolaf ``Camera`` and ``Resolution`` for ``optics`` and the half-width of its grid.

    ``depths_pyolaf_um`` are in pyolaf's convention (``-z``). The sampling grids
    that ``LFM_computeLFMatrixOperators`` would set are filled in, so
    ``LFM_calcPSF`` and ``LFM_mlaTransmittance`` can be called directly; the grid
    is at least :func:`footprint_half_lenslets` wide (pyolaf's own is paraxial).
    """
    _, geometry, lf = _import_pyolaf()
    camera = pyolaf_camera(optics, spacing_px)
    depths = np.atleast_1d(np.asarray(depths_pyolaf_um, float))
    step = float(np.diff(np.sort(depths)).min()) if len(depths) > 1 else 1.0
    size = footprint_half_lenslets(optics, float(np.abs(depths).max()))
    n_img = max(41, 2 * (size + 4) + 1)  # lenslet centres for the grid (pyolaf uses size + 3)
    centres, res, _, _ = geometry.LFM_computeGeometryParameters(
        camera,
        np.array([]),
        [depths.min(), depths.max()],
        step,
        "default",
        False,
        imgSize=np.array([spacing_px * n_img, spacing_px * n_img]),
    )
    res["depths"] = depths.copy()
    half = pyolaf_sampling_grids(camera, res, centres, min_size=size)
    return camera, res, half


def pyolaf_sampling_grids(camera: dict, res: dict, centres, min_size: int = 0) -> int:
    """Fill in the sampling grids of ``res`` that ``LFM_computeLFMatrixOperators`` sets
    (used lenslet centres, PSF and lenslet sample coordinates); returns the PSF
    grid's half-width in samples. ``min_size``: the least half-width in lenslets
    (:func:`footprint_half_lenslets`; pyolaf's ``LFM_computePSFsize`` is paraxial)."""
    _, _, lf = _import_pyolaf()
    dr = np.array(res["depthRange"]) + camera["offsetFobj"]
    size = max(float(lf.LFM_computePSFsize(dr[np.argmax(np.abs(dr))], camera)), float(min_size))
    res["usedLensletCenters"] = lf.LFM_getUsedCenters(size, centres)
    half = int(max(res["Nnum"][1] * size, 2 * res["Nnum"][1]))
    sr, nh = res["sensorRes"], res["Nnum_half"]
    res["yspace"] = sr[0] * np.arange(-half, half + 1)
    res["xspace"] = sr[1] * np.arange(-half, half + 1)
    res["yMLspace"] = sr[0] * np.arange(-nh[0] + 1, nh[0])
    res["xMLspace"] = sr[1] * np.arange(-nh[1] + 1, nh[1])
    return half


@contextlib.contextmanager
def pyolaf_fast_masks():
    """Replace pyolaf's ``LFM_fixMask`` by its result on a regular grid, for the block.

    ``LFM_fixMask`` fills the holes of the round patch mask pixel by pixel, a
    full 2-D convolution per pixel (minutes at 57 px per lenslet). On a regular
    grid whose spacing equals the mask's size the patches tile the plane without
    overlap, so every pixel ends up filled: the result is all ones. Other grids
    go to the original.
    """
    _, geometry, _ = _import_pyolaf()
    original = geometry.LFM_fixMask

    def fix(mask, spacing, grid_type):
        if grid_type == "reg" and tuple(int(s) for s in spacing) == tuple(mask.shape):
            return np.ones_like(mask)
        return original(mask, spacing, grid_type)

    geometry.LFM_fixMask = fix
    try:
        yield
    finally:
        geometry.LFM_fixMask = original


def pyolaf_point_pattern(
    optics: Microscope,
    z_um: float,
    spacing_px: int = 57,
    n_lenslets: int = 7,
    *,
    vacuum_lenslets: bool = True,
    shifts_px: list[tuple[int, int]] | None = None,
) -> np.ndarray:
    """pyolaf's sensor pattern of an on-axis point at depth ``z_um`` (lfmloc's convention).

    The steps of pyolaf's ``LFM_computeForwardPatternsWaves`` for one source:
    native-plane field (``LFM_calcPSF``), lenslet array
    (``LFM_mlaTransmittance``), ``prop2Sensor``; binned to
    ``rectified_pixels_per_lenslet`` pixels per lenslet, a window of
    ``n_lenslets`` (odd) lenslets centred on the source's lenslet, normalised to
    unit sum. ``shifts_px`` adds pyolaf's whole-pixel source shifts, computed
    as its forward loop does (for timing; only the on-axis pattern is returned).
    """
    _, _, lf = _import_pyolaf()
    camera, res, half = pyolaf_setup(optics, spacing_px, [-z_um])
    field = lf.LFM_calcPSF(0, 0, -z_um, camera, res)
    cam = dict(camera)
    if vacuum_lenslets:
        cam["k"] = 2 * math.pi / optics.wavelength_um
    mla = lf.LFM_mlaTransmittance(cam, res, lf.LFM_ulensTransmittance(cam, res))
    for sy, sx in shifts_px or []:
        shifted = lf.imShift2(field, sy, sx)
        lf.prop2Sensor(
            shifted * mla, res["sensorRes"], camera["mla2sensor"], camera["WaveLength"], False
        )
    sensor = lf.prop2Sensor(
        field * mla, res["sensorRes"], camera["mla2sensor"], camera["WaveLength"], False
    )
    inten = np.abs(sensor) ** 2
    n_px = optics.rectified_pixels_per_lenslet
    if spacing_px % n_px:
        raise LfmlocError(f"spacing_px = {spacing_px} must be a multiple of {n_px}")
    m = min(n_lenslets // 2, (half - spacing_px // 2) // spacing_px)
    lo, hi = half - spacing_px // 2 - m * spacing_px, half + spacing_px // 2 + 1 + m * spacing_px
    f = spacing_px // n_px
    w = inten[lo:hi, lo:hi]
    out = w.reshape((2 * m + 1) * n_px, f, (2 * m + 1) * n_px, f).sum(axis=(1, 3))
    return out / out.sum()
