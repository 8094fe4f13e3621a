"""Agreement with pyolaf 0.2.1, the independent implementation of the same wave-optics model.

Conventions aligned (docs/physics.md): pyolaf's depth p3 = -z; its integrand has an
extra (1 + cos t) (we pass ``obliquity=True``); its lenslet phase uses the medium's
wavenumber, which we replace by the vacuum one; its normalisation is arbitrary (we
compare shapes); it propagates with the exact angular-spectrum transfer function
(ours is paraxial); at the sensor pitch it aliases, so sensor patterns are compared
at 3x finer spacing (57 samples per lenslet) binned 3 x 3.
"""

import math

import numpy as np
import pytest

from lfmloc import psf

pyolaf = pytest.importorskip("pyolaf")
yaml = pytest.importorskip("yaml")
from pyolaf import geometry as olaf_geometry  # noqa: E402
from pyolaf import lf as olaf_lf  # noqa: E402

pytestmark = pytest.mark.reference


def _olaf_setup(scope, spacing_px, depths_olaf, tmp_path):
    cfg = dict(
        gridType="reg",
        focus="single",
        plenoptic=1,
        M=scope.magnification,
        NA=scope.numerical_aperture,
        n=scope.medium_index,
        ftl=scope.tube_focal_length_mm * 1000.0,
        lensPitch=scope.lenslet_pitch_um,
        pixelPitch=scope.pixel_size_um,
        fm=scope.lenslet_focal_length_um,
        uLensMask=1,
        WaveLength=scope.wavelength_um,
        tube2mla=0,
        mla2sensor=0,
    )
    path = tmp_path / f"camera{spacing_px}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    camera = olaf_geometry.LFM_setCameraParams(str(path), spacing_px)
    depths = np.asarray(depths_olaf, float)
    step = float(np.diff(depths).min()) if len(depths) > 1 else 1.0
    centres, res, _, _ = olaf_geometry.LFM_computeGeometryParameters(
        camera,
        np.array([]),
        [depths.min(), depths.max()],
        step,
        "default",
        False,
        imgSize=np.array([spacing_px * 41, spacing_px * 41]),
    )
    res["depths"] = depths.copy()
    # the sampling grids LFM_computeLFMatrixOperators would set
    dr = np.array(res["depthRange"]) + camera["offsetFobj"]
    size = olaf_lf.LFM_computePSFsize(dr[np.argmax(np.abs(dr))], camera)
    res["usedLensletCenters"] = olaf_lf.LFM_getUsedCenters(size, centres)
    half = int(max(res["Nnum"][1] * size, 2 * res["Nnum"][1]))
    sr, nh = res["sensorRes"], res["Nnum_half"]
    res["yspace"] = sr[0] * np.arange(-half, half + 1)
    res["xspace"] = sr[1] * np.arange(-half, half + 1)
    res["yMLspace"] = sr[0] * np.arange(-nh[0] + 1, nh[0])
    res["xMLspace"] = sr[1] * np.arange(-nh[1] + 1, nh[1])
    return camera, res, half


def _fit_residual(ours, ref):
    c = np.vdot(ours, ref) / np.vdot(ours, ours)
    return np.linalg.norm(c * ours - ref) / np.linalg.norm(ref)


def test_native_plane_field_matches_pyolaf(scope, tmp_path):
    camera, res, half = _olaf_setup(scope, 19, [-15.0, 0.0, 15.0], tmp_path)
    y, x = np.meshgrid(res["yspace"], res["xspace"], indexing="ij")
    r_obj = np.hypot(y, x) / scope.magnification
    for p3 in (-15.0, 0.0, 15.0):
        theirs = olaf_lf.LFM_calcPSF(0, 0, p3, camera, res)
        ours = psf.debye_profile(scope, -p3, r_obj.ravel(), obliquity=True).reshape(r_obj.shape)
        print(f"native field p3={p3}: residual {_fit_residual(ours, theirs):.2e}")
        assert _fit_residual(ours, theirs) < 1e-3
        if p3 != 0:  # and the depth sign is really opposite
            flipped = psf.debye_profile(scope, p3, r_obj.ravel(), obliquity=True).reshape(
                r_obj.shape
            )
            assert _fit_residual(flipped, theirs) > 0.1


@pytest.mark.slow  # about 4 minutes: pyolaf's adaptive quadrature on the 57 px grid
def test_sensor_pattern_matches_pyolaf_at_3x_spacing(scope, tmp_path):
    z = 12.0  # ours: deeper than the native plane; pyolaf depth -12
    camera, res, half = _olaf_setup(scope, 57, [-z], tmp_path)
    field = olaf_lf.LFM_calcPSF(0, 0, -z, camera, res)
    vac = dict(camera)
    vac["k"] = 2 * math.pi / scope.wavelength_um  # the lenslets are in air
    mla = olaf_lf.LFM_mlaTransmittance(vac, res, olaf_lf.LFM_ulensTransmittance(vac, res))
    sensor = olaf_lf.prop2Sensor(
        field * mla, res["sensorRes"], camera["mla2sensor"], camera["WaveLength"], False
    )
    inten = np.abs(sensor) ** 2
    m = 3  # compare a (2m + 1)-lenslet window around the source's lenslet
    lo, hi = half - 28 - m * 57, half + 29 + m * 57
    theirs = inten[lo:hi, lo:hi].reshape(2 * m + 1, 19, 3, 2 * m + 1, 19, 3).sum(axis=(2, 5))
    theirs = theirs.reshape((2 * m + 1) * 19, (2 * m + 1) * 19)
    ours, _ = psf.point_pattern(scope, 0.0, 0.0, z, n_lenslets=2 * m + 1, obliquity=True)
    a, b = ours / ours.sum(), theirs / theirs.sum()
    rel = np.linalg.norm(a - b) / np.linalg.norm(b)
    print(f"relative L2 ours vs pyolaf (57 px, binned): {rel:.4f}")
    assert rel < 0.05
    # pyolaf's own lenslet phase (medium wavenumber) is far from both
    mla_n = olaf_lf.LFM_mlaTransmittance(camera, res, olaf_lf.LFM_ulensTransmittance(camera, res))
    s_n = olaf_lf.prop2Sensor(
        field * mla_n, res["sensorRes"], camera["mla2sensor"], camera["WaveLength"], False
    )
    i_n = (np.abs(s_n) ** 2)[lo:hi, lo:hi]
    t_n = i_n.reshape(2 * m + 1, 19, 3, 2 * m + 1, 19, 3).sum(axis=(2, 5)).reshape(a.shape)
    assert np.linalg.norm(a - t_n / t_n.sum()) / np.linalg.norm(b) > 3 * rel
