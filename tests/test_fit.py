"""The continuous fit of one cell: analytic derivatives against finite differences, exact
recovery on its own model, and honest standard errors."""

import numpy as np
import pytest

from lfmloc.decode.lightfield import LightField
from lfmloc.localize.fit import CellFitter


@pytest.fixture(scope="module")
def planted(small_case):
    """A light field that is exactly the fit's model: one ball at a known off-lattice
    position plus a background plane, no noise."""
    from lfmloc.decode.lightfield import rectify

    models = small_case["models"]
    photons = small_case["camera"].to_photons(small_case["sim"].raw)
    lf0 = rectify(photons, small_case["optics"], small_case["grid"])
    fitter = CellFitter(lf0, models.stack, 2.56, 5.0)
    p = lf0.optics.lenslet_pitch_specimen_um
    k, l = 9, 11  # a lenslet of the light field well inside it
    theta = np.array(
        [(l + lf0.first_lenslet[1]) * p + 0.37, (k + lf0.first_lenslet[0]) * p - 0.22, 3.41]
    )
    prob = fitter.problem(*theta)
    k0, k1, l0, l1 = prob.box
    q = lf0.n_angular
    beta = 4e5
    src = prob.source(theta).reshape((k1 - k0) * q, (l1 - l0) * q)
    data = np.zeros_like(fitter.data)
    data[k0 * q : k1 * q, l0 * q : l1 * q] = beta * src
    kk, ll = lf0.mask.shape
    data += 3.0 * np.tile(fitter.profile, (kk, ll))  # a flat background everywhere
    lf = LightField.from_rectified_image(
        data, q, lf0.optics, lf0.grid, lf0.first_lenslet, np.ones_like(lf0.mask)
    )
    fitter_profile = fitter.profile
    fitter = CellFitter(lf, models.stack, 2.56, 5.0)
    fitter.profile = fitter_profile  # the background's micro-image, as planted
    return fitter, theta, beta


def test_model_derivative_matches_finite_differences(planted):
    """d(beta s)/d(theta) from the trilinear weights equals central differences of the
    model, inside one lattice cell (where the interpolation is smooth)."""
    fitter, theta, _ = planted
    prob = fitter.problem(*theta)
    probe = theta + np.array([0.11, -0.07, 0.23])  # away from the solution, same lattice cell
    sol = prob.solve(probe)
    h = 1e-4
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (prob.source(probe + e) - prob.source(probe - e)) / (2 * h) * sol.coef[0] * prob.sw
        assert np.allclose(sol.g[a], fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max()), a


def test_variable_projection_jacobian_is_exact_at_a_perfect_fit(planted):
    """Where the residual vanishes, Kaufman's Jacobian is the exact derivative of the
    variable-projection residual: compare with central differences of the residual."""
    fitter, theta, _ = planted
    prob = fitter.problem(*theta)
    assert np.abs(prob.residual(theta)).max() < 1e-6 * np.abs(prob.dv).max()
    jac = prob.jacobian(theta)
    h = 1e-4
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fd = (prob.residual(theta + e) - prob.residual(theta - e)) / (2 * h)
        scale = np.abs(fd).max()
        assert scale > 0
        assert np.allclose(jac[:, a], fd, atol=1e-4 * scale), (a, np.abs(jac[:, a] - fd).max())


def test_fit_recovers_the_planted_cell_from_a_lenslet_away(planted):
    fitter, theta, beta = planted
    start = theta + np.array([1.8, -1.3, 2.6])
    fit = fitter.fit(*start)
    assert np.allclose([fit.x_lenslet_um, fit.y_lenslet_um, fit.z_um], theta, atol=1e-3), fit
    eff = fitter.eff
    assert fit.brightness == pytest.approx(beta * eff, rel=1e-4)
    assert fit.explained > 0.999 and fit.chi2_red < 1e-4


def test_standard_errors_shrink_as_one_over_root_photons(planted):
    """Without noise inflation (chi2 below one) and without read noise, the weights are
    1 / photons and the standard errors scale as 1 / sqrt(photons): four times the light,
    half the error."""
    fitter, theta, _ = planted
    lf = fitter.lf
    quiet = CellFitter(lf, fitter.stack, 0.0, 5.0)
    quiet.profile = fitter.profile
    a = quiet.problem(*theta).result(theta)
    bright = LightField.from_rectified_image(
        4 * lf.rectified_image(), lf.n_angular, lf.optics, lf.grid, lf.first_lenslet, lf.mask
    )
    other = CellFitter(bright, fitter.stack, 0.0, 5.0)
    other.profile = fitter.profile
    b = other.problem(*theta).result(theta)
    for s in ("x_sig_um", "y_sig_um", "z_sig_um"):
        assert getattr(b, s) / getattr(a, s) == pytest.approx(0.5, rel=0.05), s
    assert b.snr / a.snr == pytest.approx(2.0, rel=0.05)


def test_standard_errors_cover_the_errors_on_the_exact_model(planted):
    """Poisson and read noise (1.6 e, the fitter's 2.56 e^2) on the fit's own model: about
    68 % of the errors lie within one reported standard error and about 95 % within two
    (pooled over x, y, z and 30 noise realisations). Too small sigmas (ignoring the
    position's covariance with the linear parameters) or too large ones (a robust term that
    inflates when the model is right) both fail."""
    fitter, theta, _ = planted
    lf = fitter.lf
    rng = np.random.default_rng(7)
    clean = np.clip(np.nan_to_num(lf.rectified_image()), 0.0, None) / 40.0  # 1e4 photons
    ratios = []
    for _ in range(30):
        counts = rng.poisson(clean) + rng.normal(0.0, 1.6, clean.shape)
        noisy = LightField.from_rectified_image(
            counts, lf.n_angular, lf.optics, lf.grid, lf.first_lenslet, lf.mask
        )
        f = CellFitter(noisy, fitter.stack, 2.56, 5.0)
        f.profile = fitter.profile
        fit = f.fit(*theta)
        err = np.array([fit.x_lenslet_um, fit.y_lenslet_um, fit.z_um]) - theta
        ratios.append(np.abs(err) / np.array([fit.x_sig_um, fit.y_sig_um, fit.z_sig_um]))
    r = np.concatenate(ratios)
    assert 0.55 <= np.mean(r <= 1) <= 0.85, np.mean(r <= 1)
    assert np.mean(r <= 2) >= 0.87, np.mean(r <= 2)
