"""Cramer-Rao bounds: the analytic Gaussian limit, Poisson scaling, symmetry, noise."""

import numpy as np
import pytest

from lfmloc.decode.grid import LensletGrid
from lfmloc.errors import InputError
from lfmloc.forward.crlb import crlb, fisher_information, footprint_radius_um
from lfmloc.forward.simulate import Camera, Scene
from lfmloc.optics import Microscope


def _spot(n_photons, sigma=1.3, bg=0.0):
    x = np.linspace(-12, 12, 2401)
    dx = x[1] - x[0]
    shape = np.exp(-(x**2) / (2 * sigma**2)) / (np.sqrt(2 * np.pi) * sigma) * dx
    mu = n_photons * shape
    jac = np.column_stack([mu * x / sigma**2, shape])  # d/dx0, d/dN
    return fisher_information(jac, mu, background=bg)


def test_gaussian_spot_limit():
    # fine pixels, no background: var(x0) = sigma^2 / N, var(N) = N
    info = _spot(2e4)
    cov = np.linalg.inv(info)
    assert np.sqrt(cov[0, 0]) == pytest.approx(1.3 / np.sqrt(2e4), rel=1e-3)
    assert np.sqrt(cov[1, 1]) == pytest.approx(np.sqrt(2e4), rel=1e-3)
    # a background adds variance: the bound gets worse
    assert np.linalg.inv(_spot(2e4, bg=0.5))[0, 0] > cov[0, 0] * 1.05


def test_fisher_input_errors():
    with pytest.raises(InputError, match="same P"):
        fisher_information(np.ones((3, 2)), np.ones(4))
    with pytest.raises(InputError, match="zero variance"):
        fisher_information(np.ones((2, 1)), np.zeros(2))


@pytest.fixture(scope="module")
def frame256():
    o = Microscope.preset("song2020").replace(sensor_shape_px=(256, 256))
    return o, LensletGrid.from_optics(o)


def test_crlb_poisson_scaling_and_symmetry(frame256, session_cache):
    o, g = frame256
    quiet = Camera(read_noise_e=0.0)
    lo = crlb(o, Scene([0.0], [0.0], [0.0], [5.0], [1e4]), grid=g, camera=quiet)
    hi = crlb(o, Scene([0.0], [0.0], [0.0], [5.0], [4e4]), grid=g, camera=quiet)
    # pure Poisson: information is proportional to the photons
    np.testing.assert_allclose(lo.std_xyz_um / hi.std_xyz_um, 2.0, rtol=1e-6)
    # on-axis cell, square lenslets, unrotated grid: x and y are equivalent
    assert lo.std[0, 0] == pytest.approx(lo.std[0, 1], rel=1e-4)
    # order of magnitude: tens of nm laterally for 1e4 photons (5 um lenslets)
    assert 0.01 < lo.std[0, 0] < 0.2 and 0.01 < lo.std[0, 2] < 0.3
    # read noise and background only lose information
    noisy = crlb(o, Scene([0.0], [0.0], [0.0], [5.0], [1e4]), grid=g, camera=Camera(read_noise_e=3))
    bg = crlb(
        o,
        Scene([0.0], [0.0], [0.0], [5.0], [1e4]),
        grid=g,
        camera=quiet,
        background_photons_per_px=5.0,
    )
    assert np.all(noisy.std_xyz_um > lo.std_xyz_um) and np.all(bg.std_xyz_um > lo.std_xyz_um)


def test_crlb_separate_cells_share_renders(frame256, session_cache):
    o, g = frame256
    far = Scene([-20.0, 20.0], [0.0, 0.0], [0.0, 3.0], [5.0, 5.0], [1e4, 3e4])
    assert 40.0 > footprint_radius_um(o, 0.0, 5.0) + footprint_radius_um(o, 3.0, 5.0)
    both = crlb(o, far, grid=g)
    alone = crlb(o, Scene([20.0], [0.0], [3.0], [5.0], [3e4]), grid=g)
    np.testing.assert_allclose(both.std[1], alone.std[0], rtol=2e-3)


def test_crlb_cells_of_different_depths_keep_their_own_light(session_cache):
    o = Microscope.preset("song2020").replace(sensor_shape_px=(384, 384))
    g = LensletGrid.from_optics(o)
    # a deep cell's wide light disc reaches past the midpoint towards a cell in focus:
    # a nearest-centre split would credit the deep cell's outer light to the other one
    deep, focus = (-30.0, 0.0, 12.0), (20.0, 0.0, 0.0)
    both = Scene([deep[0], focus[0]], [0.0, 0.0], [deep[2], focus[2]], [5.0, 5.0], [2e4, 2e4])
    r_deep, r_focus = footprint_radius_um(o, 12.0, 5.0), footprint_radius_um(o, 0.0, 5.0)
    assert r_deep + r_focus < 50.0 and r_deep > 25.0 + 2.0  # disjoint, but past the midpoint
    shared = crlb(o, both, grid=g)
    alone = [crlb(o, Scene([c[0]], [0.0], [c[2]], [5.0], [2e4]), grid=g) for c in (deep, focus)]
    for i in range(2):
        np.testing.assert_allclose(shared.std[i], alone[i].std[0], rtol=2e-3)


def test_crlb_input_errors(frame256):
    o, g = frame256
    one = Scene([0.0], [0.0], [0.0], [5.0], [1e4])
    with pytest.raises(InputError, match="radius > 0"):
        crlb(o, Scene([0.0], [0.0], [0.0], [0.0], [1e4]), grid=g)
    with pytest.raises(InputError, match="step_um"):
        crlb(o, one, grid=g, step_um=0)
    with pytest.raises(InputError, match="must be a number"):
        crlb(o, one, grid=g, step_um="half")
    with pytest.raises(InputError, match="finite"):
        crlb(o, one, grid=g, background_photons_per_px=np.inf)
    with pytest.raises(InputError, match="photons"):
        crlb(o, one, grid=g, photons=[])
    with pytest.raises(InputError, match="outside the sensor"):
        crlb(o, Scene([500.0], [0.0], [0.0], [5.0], [1e4]), grid=g)
    with pytest.raises(InputError, match="Scene"):
        crlb(o, [0.0, 0.0, 0.0], grid=g)


def test_crlb_photon_levels_match_separate_calls(frame256, session_cache):
    o, g = frame256
    scene = Scene([1.0], [-2.0], [4.0], [5.0], [1.0])
    levels = crlb(o, scene, grid=g, photons=[3e3, 3e4])
    one = crlb(o, Scene([1.0], [-2.0], [4.0], [5.0], [3e4]), grid=g)
    assert levels.std.shape == (2, 1, 4)
    np.testing.assert_allclose(levels.std[1], one.std, rtol=1e-9)
    # with read noise, ten times the photons gains a bit more than sqrt(10)
    assert np.all(levels.std_xyz_um[0] / levels.std_xyz_um[1] >= np.sqrt(10) * (1 - 1e-9))
