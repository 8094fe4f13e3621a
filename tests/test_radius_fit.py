"""The cell's radius as a fourth fitted parameter: its derivative, recovery on the fit's own
(interpolated) model, and on exactly integrated balls of other radii, which the fixed-r*
fit gets wrong."""

import math

import numpy as np
import pytest

from lfmloc import forward
from lfmloc.decode.lightfield import LightField, rectify
from lfmloc.errors import InputError
from lfmloc.localize import Settings
from lfmloc.localize.fit import CellFitter
from lfmloc.localize.refine import make_fitter


@pytest.fixture(scope="module")
def base(small_case):
    """The small case's light field geometry and a fitter with the radius free (2, 5, 8)."""
    models = small_case["models"]
    assert [r for r, _ in models.radius_stacks] == [2.0, 5.0, 8.0]
    photons = small_case["camera"].to_photons(small_case["sim"].raw)
    lf0 = rectify(photons, small_case["optics"], small_case["grid"])
    return models, lf0


def _planted(lf0, fitter_of, image_of, theta):
    """A noise-free light field: ``image_of(prob, box)`` in the window of ``theta`` plus a flat
    background, and a fresh fitter (``fitter_of(lf)``) with the background's micro-image."""
    probe = fitter_of(lf0)
    prob = probe.problem(*theta[:3], radius_um=theta[3] if len(theta) > 3 else None)
    k0, k1, l0, l1 = prob.box
    q = lf0.n_angular
    data = np.zeros_like(probe.data)
    data[k0 * q : k1 * q, l0 * q : l1 * q] = image_of(prob, (k0, k1, l0, l1))
    kk, ll = lf0.mask.shape
    data += 3.0 * np.tile(probe.profile, (kk, ll))
    lf = LightField.from_rectified_image(
        data, q, lf0.optics, lf0.grid, lf0.first_lenslet, np.ones_like(lf0.mask)
    )
    fitter = fitter_of(lf)
    fitter.profile = probe.profile
    return fitter


def _centre(lf0, k, l, dx, dy, z):
    p = lf0.optics.lenslet_pitch_specimen_um
    return np.array([(l + lf0.first_lenslet[1]) * p + dx, (k + lf0.first_lenslet[0]) * p + dy, z])


def test_radius_derivative_matches_finite_differences(base):
    """d(beta s)/dr of the radius interpolation equals central differences of the model,
    inside one radius interval, and the position derivatives still do."""
    models, lf0 = base
    fitter = make_fitter(lf0, models, 2.56)
    assert fitter.fits_radius and fitter.n_nodes == 16
    theta = np.r_[_centre(lf0, 9, 11, 0.3, -0.2, 4.4), 6.3]
    prob = fitter.problem(*theta[:3], radius_um=theta[3], free_radius=True)
    sol = prob.solve(theta)
    assert sol.g.shape[0] == 4
    h = 1e-4
    for a in range(4):
        e = np.zeros(4)
        e[a] = h
        fd = (prob.source(theta + e) - prob.source(theta - e)) / (2 * h) * sol.coef[0] * prob.sw
        assert np.abs(fd).max() > 0
        assert np.allclose(sol.g[a], fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max()), a


def test_fit_recovers_a_planted_radius_and_position_on_its_own_model(base):
    """A source that is exactly the fit's interpolated model at r = 3.6 um (between the 2
    and 5 um stacks), fitted from r* = 5 um and a lenslet away: radius, position and
    brightness come back exactly."""
    models, lf0 = base
    theta = np.r_[_centre(lf0, 9, 11, 0.37, -0.22, 3.41), 3.6]
    beta = 4e5

    def image(prob, box):
        k0, k1, l0, l1 = box
        q = lf0.n_angular
        return beta * prob.source(theta[:3]).reshape((k1 - k0) * q, (l1 - l0) * q)

    fitter = _planted(lf0, lambda lf: make_fitter(lf, models, 2.56), image, theta)
    fit = fitter.fit(*(theta[:3] + [1.6, -1.2, 2.2]), radius_um=5.0)
    assert fit.radius_um == pytest.approx(3.6, abs=2e-3)
    assert np.allclose([fit.x_lenslet_um, fit.y_lenslet_um, fit.z_um], theta[:3], atol=2e-3)
    assert fit.brightness == pytest.approx(beta * fitter.eff, rel=1e-3)
    assert math.isfinite(fit.radius_sig_um) and fit.radius_sig_um > 0
    # held radius: the same fitter reports what it was told
    held = fitter.fit(*theta[:3], radius_um=5.0, free_radius=False)
    assert held.radius_um == 5.0 and math.isnan(held.radius_sig_um)


@pytest.mark.parametrize("radius_um", [pytest.param(3.0, marks=pytest.mark.slow), 7.0])
def test_fitted_radius_recovers_the_size_of_exact_balls(base, radius_um):
    """Balls integrated exactly (every lattice point inside them, not the interpolation)
    of radius 3 and 7 um, noise-free and off the lattice: the fitted radius comes within
    0.6 um of the truth, explains the light far better than r* = 5 um held, and is placed
    as well or better (crowded fields, where a neighbour's light is mis-modelled, show
    the larger gain: benchmarks/bench_mismatch.py)."""
    models, lf0 = base
    theta = _centre(lf0, 9, 10, -0.41, 0.29, 7.3)
    beta = 3e5
    q = lf0.n_angular
    points = models.stack  # for the lattice geometry only
    pts = forward.PatternComputer(points.optics, points.sampling).stack(
        forward.stack_depths(np.array([theta[2]]), radius_um),
        len(points.offsets_um),
        level="pixel",
    )
    first = lf0.first_lenslet

    def image(prob, box):
        k0, k1, l0, l1 = box
        assert k1 - k0 == l1 - l0 and (k1 - k0) % 2 == 1
        n = k1 - k0
        centre = (k0 + first[0] + n // 2, l0 + first[1] + n // 2)
        lfw, _ = forward.ball_light_field(pts, theta[0], theta[1], theta[2], radius_um, n, centre)
        return beta * lfw.transpose(2, 0, 3, 1).reshape(n * q, n * q)

    fitter = _planted(lf0, lambda lf: make_fitter(lf, models, 2.56), image, theta)
    free = fitter.fit(*theta, radius_um=5.0)
    held = fitter.fit(*theta, radius_um=5.0, free_radius=False)
    e_free = np.hypot(
        np.hypot(free.x_lenslet_um - theta[0], free.y_lenslet_um - theta[1]), free.z_um - theta[2]
    )
    e_held = np.hypot(
        np.hypot(held.x_lenslet_um - theta[0], held.y_lenslet_um - theta[1]), held.z_um - theta[2]
    )
    assert free.radius_um == pytest.approx(radius_um, abs=0.6), free.radius_um
    # the wrong size leaves structure a right-sized model explains: chi-square falls
    # several-fold (0.29 -> 0.009 for 3 um); the held 5 um ball misplaces the 7 um one by
    # 0.18 um, the fitted radius by 0.01 um (the 3 um one: 0.03-0.05 um either way)
    assert free.chi2_red < 0.2 * held.chi2_red, (free.chi2_red, held.chi2_red)
    assert free.explained > held.explained
    assert e_free < 0.06 and e_free <= e_held + 0.02, (e_free, e_held)


def test_radius_nodes_and_bad_ranges():
    assert Settings().radius_nodes_um == (2.0, 5.0, 8.0)
    assert Settings(radius_um=10.0).radius_nodes_um == (4.0, 10.0, 16.0)
    assert Settings(radius_range_rel=(1.0, 1.6)).radius_nodes_um == (5.0, 8.0)
    assert Settings(radius_range_rel=None).radius_nodes_um == ()
    assert not Settings(radius_range_rel=None).fits_radius
    assert Settings(kind="point", radius_um=0.0, small_radius_um=None).radius_nodes_um == ()
    nodes = Settings(radius_range_rel=(0.4, 2.4), radius_step_rel=0.6).radius_nodes_um
    assert nodes[0] == 2.0 and nodes[-1] == 12.0 and 5.0 in nodes
    assert np.max(np.diff(nodes)) <= 3.0 + 1e-9
    assert Settings(radius_range_rel=(0.4, 2.4)).max_radius_um == 12.0
    for bad in [
        (1.2, 1.6),
        (0.4, 0.9),
        (0.0, 1.6),
        (0.5, 0.5),
        (0.4,),
        ("a", 1.6),
        (0.4, float("nan")),
    ]:
        with pytest.raises(InputError, match="radius_range_rel"):
            Settings(radius_range_rel=bad)
    with pytest.raises(InputError, match="radius_step_rel"):
        Settings(radius_step_rel=0.0)


def test_use_radii_refuses_stacks_that_do_not_share_a_lattice(base):
    models, lf0 = base
    fitter = CellFitter(lf0, models.stack, 2.56, 5.0)
    assert not fitter.fits_radius
    (_, s2), (_, s5), _ = models.radius_stacks
    with pytest.raises(ValueError, match="increase"):
        fitter.use_radii([(5.0, s5), (2.0, s2)])
    other = forward.source_stack(lf0.optics, np.arange(-3.0, 4.0), 2.0)
    with pytest.raises(ValueError, match="lattice"):
        fitter.use_radii([(2.0, other), (5.0, s5)])


def test_a_grown_radius_must_beat_a_diffuse_blob_by_min_snr_standard_errors():
    """A fit whose radius grew to the range's upper end (8 um) is kept only if it explains its
    window better than a diffuse blob by ``min_snr**2`` in chi-square (the ball better than
    the blob by min_snr standard errors, as a cell must be better than nothing); below the
    upper end the blob test stays off by default; with the radius held it never applies."""
    from lfmloc.localize.accept import accept
    from lfmloc.localize.fit import CellFit

    def fit(radius, blob, x):
        return CellFit(
            x,
            0.0,
            0.0,
            1e4,
            1.0,
            0.1,
            0.1,
            0.1,
            100.0,
            0.95,
            radius,
            (0, 1, 0, 1),
            np.zeros((1, 1)),
            1.0,
            3,
            blob,
        )

    # min_snr 25: the grown fit must beat the blob by 625; 277 is what a scattering blob
    # reached on the small scattering frame (module docstring of lfmloc.localize.accept)
    fits = [
        fit(8.0, -100.0, 0.0),
        fit(8.0, 277.0, 40.0),
        fit(8.0, 700.0, 60.0),
        fit(5.0, -100.0, 80.0),
        fit(7.2, -100.0, 120.0),
    ]
    kept = accept(fits, Settings())
    assert sorted(f.x_lenslet_um for f in kept) == [60.0, 80.0, 120.0]
    # the bar moves with the significance asked of every cell
    lenient = accept(fits, Settings(min_snr=15.0))
    assert sorted(f.x_lenslet_um for f in lenient) == [40.0, 60.0, 80.0, 120.0]
    held = accept(fits, Settings(radius_range_rel=None))
    assert len(held) == 5
