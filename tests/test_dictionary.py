"""Dictionary atoms and ball light fields: against rectified simulations, geometry, caching."""

import numpy as np
import pytest

from lfmloc import forward
from lfmloc.decode.grid import LensletGrid
from lfmloc.decode.lightfield import rectify
from lfmloc.errors import InputError
from lfmloc.forward.simulate import Scene, _to_lenslet_frame, simulate
from lfmloc.localize import dictionary as dc


@pytest.fixture(scope="module")
def points(session_cache, scope):
    """Pixel-level point patterns for balls of 5 um at 10 to 14 um."""
    return forward.PatternComputer(scope).stack(np.arange(4.0, 21.0), 5, level="pixel")


@pytest.fixture(scope="module")
def far_points(session_cache, scope):
    """Point patterns at -20 and 20 um."""
    return forward.PatternComputer(scope).stack(np.array([-20.0, 20.0]), 5, level="pixel")


def test_ball_light_field_matches_a_rectified_simulation(scope, points):
    """The light field the fit uses vs the camera simulation decoded by rectify."""
    shape = (384, 384)
    sized = scope.replace(sensor_shape_px=shape)
    grid = LensletGrid.from_optics(sized, rotation_deg=-0.8, offset_px=(0.2, 0.4))
    scene = Scene([3.0], [-2.0], [12.0], [5.0], [1e5])
    sim = simulate(sized, scene, None, grid=grid, camera=None)
    lf = rectify(sim.expected, sized, grid)
    xl, yl = _to_lenslet_frame(sized, grid, scene)
    errs = {}
    for blur in (False, True):
        model, kl = forward.ball_light_field(
            points, xl[0], yl[0], 12.0, 5.0, 11, rectification_blur=blur
        )
        model *= 1e5 / scope.collection_efficiency
        k0 = kl[0] - 5 - lf.first_lenslet[0]
        l0 = kl[1] - 5 - lf.first_lenslet[1]
        data = lf.data[:, :, k0 : k0 + 11, l0 : l0 + 11]
        errs[blur] = np.linalg.norm(data - model) / np.linalg.norm(model)
        assert abs(data.sum() / model.sum() - 1) < 0.015  # photons per rectified pixel
    assert errs[True] < 0.07, errs
    assert errs[True] < 0.7 * errs[False], errs  # the rectification blur is real


def test_source_stack_interpolates_balls(scope, points):
    st = forward.source_stack(scope, np.arange(10.0, 15.0), 5.0, points=points)
    # on a lattice node: exactly the stored ball
    node = forward.source_light_field(st, 1.0, -2.0, 12.0, 11, (0, 0))
    direct, _ = forward.ball_light_field(points, 1.0, -2.0, 12.0, 5.0, 11, (0, 0))
    assert np.linalg.norm(node - direct) / np.linalg.norm(direct) < 5e-3  # trimmed tails only
    # between nodes: trilinear interpolation of balls, close to the ball rendered there
    mid = forward.source_light_field(st, 1.37, -0.61, 12.45, 11, (0, 0))
    ref, _ = forward.ball_light_field(points, 1.37, -0.61, 12.45, 5.0, 11, (0, 0))
    assert np.linalg.norm(mid - ref) / np.linalg.norm(ref) < 0.03
    # energy: the collection efficiency, whatever the position
    assert abs(mid.sum() / scope.collection_efficiency - 1) < 0.02


def test_ray_atoms_follow_the_wave_optics_parallax(scope, far_points):
    """Geometric ray shifts vs the centroid per angular sample of the point-source atoms."""
    pts = dc.build_dictionary(
        scope,
        np.array([-20.0, 20.0]),
        kind="point",
        stack=forward.source_stack(scope, np.array([-20.0, 20.0]), 0.0, points=far_points),
    )
    for m, z in enumerate(pts.depths_um):
        a = pts.atoms[m].astype(float)
        w = np.arange(a.shape[1]) - pts.centre
        cen = (a * w).sum(1) / a.sum(1)
        shift = dc.ray_shift_lenslets(scope, a.shape[0], z)
        inside = np.isfinite(shift) & (np.abs(shift) > 0.5) & (np.abs(shift) < 3.5)
        assert inside.sum() >= 8
        assert np.all(np.sign(cen[inside]) == np.sign(shift[inside]))
        assert np.max(np.abs(cen[inside] - shift[inside])) < 0.3, (cen, shift)


def test_atoms_are_unit_norm_and_hold_the_blur(scope, far_points):
    st = forward.source_stack(scope, np.array([-20.0, 20.0]), 0.0, points=far_points)
    d = dc.build_dictionary(scope, np.array([-20.0, 20.0]), kind="point", stack=st)
    assert np.allclose(np.linalg.norm(d.atoms.reshape(2, -1), axis=1), 1.0, atol=1e-5)
    # light within the atom's width: the first and last lenslet columns are nearly dark
    edge = np.abs(d.atoms[:, :, [0, -1]]).max() / d.atoms.max()
    assert edge < 0.02
    # opposite depths tilt opposite ways
    w = np.arange(d.atoms.shape[2]) - d.centre
    top = (d.atoms[:, :5] * w).sum((1, 2))
    assert top[0] * top[1] < 0
    # norms: photons -> coefficient scale, a point at 20 um spreads light, lower peak
    assert np.all(d.norms > 0)


def test_dictionary_round_trip_and_cache(scope, tmp_path):
    d1 = dc.build_dictionary(scope, np.arange(-20.0, 21.0, 10.0), kind="ray")
    p = tmp_path / "d.npz"
    d1.save(p)
    d2 = dc.Dictionary.load(p)
    assert np.array_equal(d1.atoms, d2.atoms) and d2.kind == "ray"
    assert d2.optics == scope
    d3 = dc.build_dictionary(scope, np.arange(-20.0, 21.0, 10.0), kind="ray")  # from the cache
    assert np.array_equal(d1.atoms, d3.atoms)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not an lfmloc dictionary"):
        dc.Dictionary.load(bad)
    with pytest.raises(InputError, match="no such"):
        dc.Dictionary.load(tmp_path / "missing.npz")
    with pytest.raises(InputError, match="outside the dictionary"):
        d1.check_depths(-30.0, 10.0)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(kind="gauss"), "kind"),
        (dict(depths_um=np.array([0.0, 1.0, 3.0])), "evenly"),
        (dict(depths_um=np.array([np.nan])), "finite"),
        (dict(kind="ball", radius_um=0.0), "radius_um > 0"),
        (dict(half_width_lenslets=0, kind="ray"), "half_width"),
    ],
)
def test_bad_dictionary_requests(scope, kw, match):
    kw.setdefault("depths_um", np.array([0.0, 10.0]))
    with pytest.raises(InputError, match=match):
        dc.build_dictionary(scope, **kw)
