"""Agreement with pyolaf 0.2.1, the independent implementation of the same wave-optics model.

Conventions aligned (docs/explanation/physics.md): pyolaf's depth p3 = -z; its integrand has an
extra (1 + cos t) (we pass ``obliquity=True``); its lenslet phase uses the medium's
wavenumber, which we replace by the vacuum one; its normalisation is arbitrary (we
compare shapes); it propagates with the exact angular-spectrum transfer function
(ours is paraxial); at the sensor pitch it aliases, so sensor patterns are compared
at 3x finer spacing (57 samples per lenslet) binned 3 x 3.
"""

import numpy as np
import pytest

from lfmloc import forward

pyolaf = pytest.importorskip("pyolaf")
yaml = pytest.importorskip("yaml")
from pyolaf import lf as olaf_lf  # noqa: E402
from pyolaf_setup import (  # noqa: E402
    footprint_half_lenslets,
    pyolaf_fast_masks,
    pyolaf_point_pattern,
    pyolaf_setup,
)

pytestmark = pytest.mark.reference


def _fit_residual(ours, ref):
    c = np.vdot(ours, ref) / np.vdot(ours, ours)
    return np.linalg.norm(c * ours - ref) / np.linalg.norm(ref)


def test_native_plane_field_matches_pyolaf(scope, tmp_path):
    camera, res, half = pyolaf_setup(scope, 19, [-15.0, 0.0, 15.0])
    y, x = np.meshgrid(res["yspace"], res["xspace"], indexing="ij")
    r_obj = np.hypot(y, x) / scope.magnification
    for p3 in (-15.0, 0.0, 15.0):
        theirs = olaf_lf.LFM_calcPSF(0, 0, p3, camera, res)
        ours = forward.debye_profile(scope, -p3, r_obj.ravel(), obliquity=True).reshape(r_obj.shape)
        print(f"native field p3={p3}: residual {_fit_residual(ours, theirs):.2e}")
        assert _fit_residual(ours, theirs) < 1e-3
        if p3 != 0:  # and the depth sign is really opposite
            flipped = forward.debye_profile(scope, p3, r_obj.ravel(), obliquity=True).reshape(
                r_obj.shape
            )
            assert _fit_residual(flipped, theirs) > 0.1


@pytest.mark.slow  # about 4 minutes: pyolaf's adaptive quadrature on the 57 px grid
def test_sensor_pattern_matches_pyolaf_at_3x_spacing(scope):
    z = 12.0  # ours: deeper than the native plane; pyolaf depth -12
    m = 3  # compare a (2m + 1)-lenslet window around the source's lenslet
    theirs = pyolaf_point_pattern(scope, z, 57, 2 * m + 1)
    ours, _ = forward.point_pattern(scope, 0.0, 0.0, z, n_lenslets=2 * m + 1, obliquity=True)
    ours = ours / ours.sum()
    rel = np.linalg.norm(ours - theirs) / np.linalg.norm(theirs)
    print(f"relative L2 ours vs pyolaf (57 px, binned): {rel:.4f}")
    assert rel < 0.05
    # pyolaf's own lenslet phase (medium wavenumber) is far from both
    medium = pyolaf_point_pattern(scope, z, 57, 2 * m + 1, vacuum_lenslets=False)
    assert np.linalg.norm(ours - medium) / np.linalg.norm(theirs) > 3 * rel


def test_pyolaf_grid_holds_the_exact_cone(scope):
    """pyolaf's own grid (LFM_computePSFsize) is paraxial: for NA 1.0 in water it cuts into
    the light's cone beyond ~70 um; the reference set-up sizes it from ``|z| tan(alpha)``."""
    import io
    from contextlib import redirect_stdout

    for z in (50.0, 70.0, 100.0):
        cone = float(forward.footprint_radius_lenslets(scope, z))
        with redirect_stdout(io.StringIO()), pyolaf_fast_masks():
            camera, res, half = pyolaf_setup(scope, 19, [-z])
            own = float(olaf_lf.LFM_computePSFsize(-z, camera))
        grid = half / 19 - 0.5  # the outermost lenslet is half on the grid
        assert grid >= cone + 1.0 and grid >= footprint_half_lenslets(scope, z) - 0.5
        used = res["usedLensletCenters"]["px"].shape[0] // 2  # lenslets with a lens phase
        assert used >= half / 19
        if z == 100.0:
            assert own - 0.5 < cone  # what the paraxial grid would have cut
