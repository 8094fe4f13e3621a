"""The simulator: photon bookkeeping, geometry on a rotated non-integer grid, noise, scattering."""

import math

import numpy as np
import pytest

from lfmloc import forward
from lfmloc.decode.grid import LensletGrid, sensor_px_to_specimen
from lfmloc.errors import InputError
from lfmloc.forward import simulate as sim
from lfmloc.optics import Microscope

SMALL = (160, 160)


@pytest.fixture(scope="module")
def small_scope():
    return Microscope.preset().replace(sensor_shape_px=SMALL)


def test_photons_are_conserved(small_scope):
    scene = sim.Scene([0.4], [-0.8], [6.0], [5.0], [5e4])
    out = sim.simulate(small_scope, scene, None)
    assert out.expected.sum() == pytest.approx(5e4, rel=0.015)
    assert out.raw.dtype == np.float32 and np.array_equal(out.raw, out.expected)


def test_sensor_integration_matches_direct_binning():
    # A sensor whose pixels coincide with the lenslet-aligned grid (19 px per lenslet, no
    # rotation): integrating the fine grid over camera pixels must agree with binning.
    o = Microscope.preset().replace(pixel_size_um=125 / 19, sensor_shape_px=(209, 209))
    grid = LensletGrid.from_optics(o)
    assert grid.origin_px == (104.0, 104.0)
    scene = sim.Scene([1.1], [0.7], [0.0], [0.0], [1e5])
    got = sim.simulate(o, scene, None, grid=grid).expected
    pat, _ = forward.point_pattern(o, 1.1, 0.7, 0.0, n_lenslets=11, centre_lenslet=(0, 0))
    ref = np.zeros((209, 209))
    ref[104 - 104 : 104 + 105, 104 - 104 : 104 + 105] = pat[:209, :209]
    ref *= 1e5 / o.collection_efficiency
    assert np.linalg.norm(got - ref) / np.linalg.norm(ref) < 0.015
    # a wrong placement (one pixel off) is much worse
    assert np.linalg.norm(np.roll(got, 1, axis=1) - ref) / np.linalg.norm(ref) > 0.3


@pytest.mark.parametrize("rotation", [0.0, 3.72, -1.32])
def test_bead_lands_where_the_conventions_say(small_scope, rotation):
    grid = LensletGrid.from_optics(small_scope, rotation, (0.37, -0.21))
    # a bead imaged 0.2 lenslet from the centre of lenslet (-1, 2)
    row, col = grid.lenslet_to_sensor(-1 + 0.2, 2 - 0.15)
    x, y = sensor_px_to_specimen(small_scope, row, col)
    out = sim.simulate(small_scope, sim.Scene([x], [y], [0.0], [0.0], [1e5]), None, grid=grid)
    rr, cc = np.indices(SMALL)
    w = out.expected
    # in focus, the light fills the micro-image of the lenslet under the image point
    centroid = np.array([(rr * w).sum(), (cc * w).sum()]) / w.sum()
    lr, lc = grid.lenslet_to_sensor(-1, 2)
    assert np.hypot(centroid[0] - lr, centroid[1] - lc) < 1.0
    k, l = grid.sensor_to_lenslet(rr, cc)
    mine = (np.round(k) == -1) & (np.round(l) == 2)
    assert w[mine].sum() > 0.9 * w.sum()


def test_white_image_follows_the_grid(small_scope, rng):
    grid = LensletGrid.from_optics(small_scope, 3.72, (0.3, 0.45))
    white = sim.white_image(small_scope, grid, sensor_shape_px=SMALL, vignetting=0.0)
    kr, lr = grid.lenslet_range(SMALL)
    kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
    cr, cc = grid.lenslet_to_sensor(kk, ll)
    corner_r, corner_c = grid.lenslet_to_sensor(kk + 0.5, ll + 0.5)
    inside = (corner_r > 0) & (corner_r < SMALL[0] - 1) & (corner_c > 0) & (corner_c < SMALL[1] - 1)
    centre_vals = white[np.round(cr).astype(int), np.round(cc).astype(int)]
    corner_vals = white[
        np.round(corner_r[inside]).astype(int), np.round(corner_c[inside]).astype(int)
    ]
    assert centre_vals.min() > 10 * corner_vals.max()
    # the micro-image is the pupil: a disc of diameter micro_image_fill lenslets
    lit = np.count_nonzero(white > 0.5 * np.median(centre_vals)) / white.size
    disc = math.pi / 4 * small_scope.micro_image_fill**2
    assert lit == pytest.approx(disc, rel=0.1)


def test_camera_noise_statistics(rng):
    cam = sim.Camera(offset_adu=100.0, read_noise_e=2.0, gain_e_per_adu=1.0)
    frame = cam.record(np.full((400, 400), 50.0), rng)
    assert frame.dtype == np.uint16
    assert frame.mean() == pytest.approx(150.0, abs=0.1)
    assert frame.var() == pytest.approx(50.0 + 4.0 + 1 / 12, rel=0.03)
    with pytest.raises(InputError):
        cam.record(np.array([[-1.0]]), rng)


def test_same_seed_same_image(small_scope):
    scene = sim.Scene([3.0], [2.0], [-4.0], [5.0], [3e4])
    a = sim.simulate(small_scope, scene, np.random.default_rng(7), camera=sim.Camera())
    b = sim.simulate(small_scope, scene, np.random.default_rng(7), camera=sim.Camera())
    c = sim.simulate(small_scope, scene, np.random.default_rng(8), camera=sim.Camera())
    assert np.array_equal(a.raw, b.raw)
    assert not np.array_equal(a.raw, c.raw)


def test_scattering(small_scope):
    scat = sim.Scattering(background_photons_per_px=0.0, surface_um=-60.0)
    assert scat.ballistic_fraction(40.0) == pytest.approx(math.exp(-1.0))
    scene = sim.Scene([0.0], [0.0], [40.0], [5.0], [1e5])
    clear = sim.simulate(small_scope, scene, np.random.default_rng(1)).expected
    turbid = sim.simulate(small_scope, scene, np.random.default_rng(1), scattering=scat).expected
    # the ballistic part is the clear image times exp(-depth / l_s); the rest is a
    # non-negative halo that holds at most the scattered photons
    fb = math.exp(-1.0)
    halo = turbid - fb * clear
    assert halo.min() > -1e-4 * clear.max()
    assert 0.05 * (1 - fb) * 1e5 < halo.sum() <= (1 - fb) * 1e5
    assert np.corrcoef(clear.ravel(), halo.ravel())[0, 1] < 0.9  # it is blurred
    # the random background: the requested mean, with the lenslet structure
    bg = sim.Scattering(background_photons_per_px=8.0)
    empty = sim.Scene([], [], [], [], [])
    back = sim.simulate(small_scope, empty, np.random.default_rng(2), scattering=bg).expected
    assert back.mean() == pytest.approx(8.0, rel=0.25)
    white = sim.white_image(small_scope, LensletGrid.from_optics(small_scope), vignetting=0.0)
    assert np.corrcoef(back.ravel(), white.ravel())[0, 1] > 0.3


def test_random_scene(small_scope, rng):
    big = Microscope.preset()
    s = sim.random_scene(big, rng, 30, n_beads=5, depth_range_um=(-30, 20), min_separation_um=15)
    pts = np.c_[s.x_um, s.y_um, s.z_um]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 1e9
    assert d.min() >= 15
    assert s.z_um.min() >= -30 and s.z_um.max() <= 20
    assert np.count_nonzero(s.radius_um == 0) == 5
    again = sim.random_scene(
        big,
        np.random.default_rng(12345),
        30,
        n_beads=5,
        depth_range_um=(-30, 20),
        min_separation_um=15,
    )
    assert np.array_equal(again.x_um, s.x_um)
    with pytest.raises(InputError, match="cannot place"):
        sim.random_scene(small_scope, rng, 500, min_separation_um=15)
    with pytest.raises(InputError, match="non-finite"):
        sim.Scene([np.nan], [0], [0], [5], [1])
    with pytest.raises(InputError, match="same length"):
        sim.Scene([0, 1], [0], [0], [5], [1])


def test_pixel_level_cells_are_a_blurred_approximation(small_scope):
    grid = LensletGrid.from_optics(small_scope, 3.72, (0.3, -0.2))
    scene = sim.Scene([2.3], [-1.1], [2.0], [5.0], [1e5])
    fine = sim.simulate(small_scope, scene, grid=grid, cell_level="fine").expected
    pix = sim.simulate(small_scope, scene, grid=grid, cell_level="pixel").expected
    assert pix.sum() == pytest.approx(fine.sum(), rel=0.005)
    diff = np.linalg.norm(pix - fine) / np.linalg.norm(fine)
    assert 0.005 < diff < 0.12
    with pytest.raises(InputError, match="cell_level"):
        sim.simulate(small_scope, scene, grid=grid, cell_level="coarse")


def test_ellipsoids_stretch_balls_along_their_axes(scope):
    """Axes (1, 1, 1) are the ball itself; an ellipsoid stretched along x is the one stretched
    along y transposed (a square lenslet, a source on a lenslet centre); both hold the ball's
    light, spread wider."""
    from lfmloc import forward

    depths = np.arange(-9.0, 10.0)
    st = forward.pattern_stack(scope, depths, 5, cache=False)

    def render(axes):
        w = forward.ball_weights(scope, depths, 5, 0.0, 0.0, 0.0, 4.0, axes)
        img = np.zeros((15 * 19, 15 * 19))
        forward.render_weights(st, w, img, (-7, -7))
        return img

    ball = render((1.0, 1.0, 1.0))
    assert np.array_equal(ball, render((1, 1, 1)))
    wx, wy = render((1.5, 1.0, 1.0)), render((1.0, 1.5, 1.0))
    # the stack is computed in single precision (lfmloc.forward.propagate.Propagator): a
    # diagonal offset's pattern is its own transpose to about 1e-7 of the peak; swapped axes
    # would be off by several per cent of it (the last assertion)
    assert np.allclose(wx, wy.T, rtol=1e-6, atol=1e-6 * wx.max())
    assert wx.sum() == pytest.approx(ball.sum(), rel=1e-3)
    assert not np.allclose(wx, ball, atol=0.05 * ball.max())
    sc = sim.Scene([0.0], [0.0], [0.0], [5.0], [1e4], [[1.0, 1.0, 1.5]])
    assert "axis_z" in sc.table() and sc.table()["axis_z"][0] == 1.5
    with pytest.raises(InputError, match="axes"):
        sim.Scene([0.0], [0.0], [0.0], [5.0], [1e4], [[1.0, 0.0, 1.0]])
