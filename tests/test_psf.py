"""The wave-optics light-field PSF: analytic limits, quadrature, energy, symmetry, geometry."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import j0, j1

from lfmloc import forward
from lfmloc.errors import InputError
from lfmloc.optics import Microscope


def _debye_quad(optics, r, z):
    """Independent adaptive quadrature of the Debye integral (method.md section 1)."""
    alpha = optics.aperture_half_angle_rad
    k0 = 2 * math.pi / optics.wavelength_um
    n = optics.medium_index
    v = k0 * optics.numerical_aperture * r
    u = 8 * math.pi / optics.wavelength_um * n * z * math.sin(alpha / 2) ** 2

    def integrand(t, part):
        phase = -u * math.sin(t / 2) ** 2 / (2 * math.sin(alpha / 2) ** 2)
        trig = math.cos if part == 0 else math.sin
        return (
            math.sqrt(math.cos(t))
            * j0(v * math.sin(t) / math.sin(alpha))
            * trig(phase)
            * math.sin(t)
        )

    kw = dict(limit=5000, epsabs=1e-14, epsrel=1e-12)
    re = quad(integrand, 0, alpha, args=(0,), **kw)[0]
    im = quad(integrand, 0, alpha, args=(1,), **kw)[0]
    return math.sqrt(math.pi) * n / optics.wavelength_um * (re + 1j * im)


def test_airy_limit_at_focus():
    # Low-NA air objective: the in-focus Debye intensity is the Airy pattern.
    low = Microscope.preset().replace(numerical_aperture=0.05, medium_index=1.0)
    k0 = 2 * math.pi / low.wavelength_um
    v = np.linspace(0.05, 12, 400)
    r = v / (k0 * low.numerical_aperture)
    u = forward.debye_profile(low, 0.0, r)
    inten = np.abs(u) ** 2 / np.abs(forward.debye_profile(low, 0.0, np.array([0.0]))[0]) ** 2
    airy = (2 * j1(v) / v) ** 2
    assert np.max(np.abs(inten - airy)) < 2e-3
    # first zero at v = 3.8317
    vv = np.linspace(3.7, 3.95, 2501)
    first_zero = vv[
        np.argmin(np.abs(forward.debye_profile(low, 0.0, vv / (k0 * low.numerical_aperture))))
    ]
    assert abs(first_zero - 3.8317) < 2e-3


@pytest.mark.parametrize("z", [-100.0, -37.0, 0.0, 12.5, 100.0])
def test_gauss_legendre_matches_quad(scope, z):
    radii = np.array([0.0, 0.37, 2.9, 21.0, 64.0, 110.0])
    order = forward.gauss_legendre_order(scope, 100.0, 110.0)
    ours = forward.debye_profile(scope, z, radii, order)
    ref = np.array([_debye_quad(scope, r, z) for r in radii])
    assert np.all(np.abs(ours - ref) <= 1e-6 * np.abs(ref))


def test_gauss_legendre_order_is_needed(scope):
    # The chosen order is not wastefully high: a quarter of it fails at 100 um.
    radii = np.array([64.0, 110.0])
    ref = np.array([_debye_quad(scope, r, 100.0) for r in radii])
    order = forward.gauss_legendre_order(scope, 100, 110) // 4
    low = forward.debye_profile(scope, 100.0, radii, order)
    assert np.max(np.abs(low - ref) / np.abs(ref)) > 1e-3


@pytest.mark.parametrize("z", [0.0, -15.0, 25.0])
def test_energy_equals_power_through_pupil(scope, z):
    pat, _ = forward.point_pattern(scope, 0.4, -0.3, z)
    assert pat.sum() == pytest.approx(scope.collection_efficiency, rel=0.01)
    assert pat.min() >= 0


def test_on_axis_symmetry(scope):
    pat, kl = forward.point_pattern(scope, 0.0, 0.0, 13.0)
    assert kl == (0, 0)
    scale = pat.max()
    assert np.max(np.abs(pat - pat[::-1, :])) < 1e-6 * scale
    assert np.max(np.abs(pat - pat[:, ::-1])) < 1e-6 * scale
    assert np.max(np.abs(pat - pat.T)) < 1e-6 * scale


def _micro_centroid(pat, n_px, dk, dl):
    nl = pat.shape[0] // n_px
    c = nl // 2
    mi = pat[(c + dk) * n_px : (c + dk + 1) * n_px, (c + dl) * n_px : (c + dl + 1) * n_px]
    x = np.arange(n_px) - (n_px - 1) / 2
    return (mi.sum(0) * x).sum() / mi.sum(), (mi.sum(1) * x).sum() / mi.sum()


def test_depth_sign_tilts_micro_images(scope):
    # z > 0 (deeper): light lands on the side of each micro-image facing away
    # from the source; z < 0 towards it.
    n = scope.rectified_pixels_per_lenslet
    deep, _ = forward.point_pattern(scope, 0.0, 0.0, 20.0)
    shallow, _ = forward.point_pattern(scope, 0.0, 0.0, -20.0)
    for dk, dl in [(0, 3), (0, -3), (2, 0), (-2, 0)]:
        cx_d, cy_d = _micro_centroid(deep, n, dk, dl)
        cx_s, cy_s = _micro_centroid(shallow, n, dk, dl)
        away = np.array([dl, dk]) / math.hypot(dl, dk)
        assert np.dot([cx_d, cy_d], away) > 2.0  # pixels
        assert np.dot([cx_s, cy_s], away) < -2.0


def test_shift_by_one_lenslet(scope):
    n = scope.rectified_pixels_per_lenslet
    p = scope.lenslet_pitch_specimen_um
    a, _ = forward.point_pattern(scope, 0.6, -0.8, 9.0, n_lenslets=9, centre_lenslet=(0, 0))
    b, _ = forward.point_pattern(scope, 0.6 + p, -0.8, 9.0, n_lenslets=9, centre_lenslet=(0, 0))
    # b is a moved one lenslet (n pixels) to +x (columns), away from the window edges
    inner = slice(2 * n, -2 * n)
    diff = b[inner, 2 * n : -2 * n] - a[inner, n : -3 * n]
    assert np.max(np.abs(diff)) < 1e-5 * a.max()
    # and not trivially: the pattern is not invariant to a sub-lenslet move
    c, _ = forward.point_pattern(scope, 0.6 + p / 2, -0.8, 9.0, n_lenslets=9, centre_lenslet=(0, 0))
    assert np.max(np.abs(c[:, n:] - a[:, :-n])) > 0.05 * a.max()


@pytest.mark.parametrize("z", [-40.0, -20.0, 30.0])
def test_footprint_radius(scope, z):
    n = scope.rectified_pixels_per_lenslet
    pat, _ = forward.point_pattern(scope, 0.0, 0.0, z)
    nl = pat.shape[0] // n
    energy = pat.reshape(nl, n, nl, n).sum(axis=(1, 3))
    # radius of the disc of lenslets receiving more than 10 % of the peak lenslet energy
    measured = math.sqrt(np.count_nonzero(energy > 0.1 * energy.max()) / math.pi)
    predicted = abs(z) * math.tan(scope.aperture_half_angle_rad) / scope.lenslet_pitch_specimen_um
    assert abs(measured - predicted) <= 1.0


def test_oversampling_convergence(scope):
    s3 = forward.choose_sampling(scope, 15.0)
    s6 = forward.choose_sampling(scope, 15.0, oversampling=2 * s3.oversampling)
    assert s3.oversampling == 3
    a, _ = forward.point_pattern(scope, 0.7, 0.2, 15.0, s3)
    b, _ = forward.point_pattern(scope, 0.7, 0.2, 15.0, s6)
    assert np.linalg.norm(a - b) / np.linalg.norm(b) < 0.01
    # and under-sampling is visibly wrong: the check can fail
    s1 = forward.choose_sampling(scope, 15.0, oversampling=1)
    c, _ = forward.point_pattern(scope, 0.7, 0.2, 15.0, s1)
    assert np.linalg.norm(c - b) / np.linalg.norm(b) > 0.05


def test_stack_matches_direct_patterns(scope):
    depths = np.array([-6.0, 11.0])
    stack = forward.pattern_stack(scope, depths, n_offsets=5, cache=False)
    offs = stack.offsets_um
    for m, z in enumerate(depths):
        for a, b in [(0, 4), (3, 1), (4, 4), (2, 2), (1, 0), (4, 3), (0, 2), (3, 0)]:
            direct, _ = forward.point_pattern(
                scope,
                offs[b],
                offs[a],
                z,
                stack.sampling,
                n_lenslets=2 * int(stack.radius_lenslets[m]) + 1,
                centre_lenslet=(0, 0),
            )
            got = stack.pattern(m, a, b)
            assert np.max(np.abs(got - direct)) < 1e-5 * direct.max()


def test_cache_reuse_and_corruption(scope, monkeypatch, tmp_path):
    monkeypatch.setenv("LFMLOC_CACHE_DIR", str(tmp_path))
    depths = np.array([3.0])
    first = forward.pattern_stack(scope, depths, n_offsets=3)
    files = list((tmp_path / "psf").glob("*.npz"))
    assert len(files) == 1

    def boom(*args, **kwargs):
        raise AssertionError("recomputed although cached")

    with monkeypatch.context() as m:
        m.setattr(forward.propagate.Propagator, "_sensor_field", boom)
        again = forward.pattern_stack(scope, depths, n_offsets=3)
    assert np.array_equal(again.unique[0], first.unique[0])
    # a different optics does not reuse it
    other = scope.replace(wavelength_um=0.6)
    with monkeypatch.context() as m:
        m.setattr(forward.propagate.Propagator, "_sensor_field", boom)
        with pytest.raises(AssertionError, match="recomputed"):
            forward.pattern_stack(other, depths, n_offsets=3)
    # a corrupt file is recomputed, not trusted
    files[0].write_bytes(b"not a zip file")
    fixed = forward.pattern_stack(scope, depths, n_offsets=3)
    assert np.array_equal(fixed.unique[0], first.unique[0])


def test_ball_pattern(scope):
    depths = np.arange(-1.0, 22.0, 1.0)
    stack = forward.pattern_stack(scope, depths, n_offsets=5, cache=False)
    ball, kl = forward.ball_pattern(stack, 1.3, -0.4, 10.2, radius_um=5.0)
    assert kl == (0, 0)
    assert ball.sum() == pytest.approx(scope.collection_efficiency, rel=0.01)
    # a ball is smoother than a point at its centre, and a tiny ball tends to the point
    point, _ = forward.point_pattern(
        scope, 1.3, -0.4, 10.2, stack.sampling, n_lenslets=ball.shape[0] // 19
    )
    assert ball.max() < 0.5 * point.max()
    # radius 0 interpolates point patterns on the lattice: close to the exact point
    # between lattice points, exact on one
    nl = ball.shape[0] // 19
    small, _ = forward.ball_pattern(stack, 1.3, -0.4, 10.2, radius_um=0.0, n_lenslets=nl)
    assert np.linalg.norm(small - point) / np.linalg.norm(point) < 0.35
    on, _ = forward.ball_pattern(stack, 1.0, -1.0, 10.0, radius_um=0.0, n_lenslets=nl)
    exact, _ = forward.point_pattern(scope, 1.0, -1.0, 10.0, stack.sampling, n_lenslets=nl)
    assert np.max(np.abs(on - exact)) < 1e-3 * exact.max()  # the stack crops its tails
    # mirror symmetry of a centred ball
    centred, _ = forward.ball_pattern(stack, 0.0, 0.0, 10.0, radius_um=4.0)
    assert np.max(np.abs(centred - centred[:, ::-1])) < 1e-6 * centred.max()
    with pytest.raises(InputError, match="outside the stack"):
        forward.ball_pattern(stack, 0.0, 0.0, 19.0, radius_um=5.0)


def test_bad_inputs(scope):
    with pytest.raises(InputError, match="must be finite"):
        forward.point_pattern(scope, float("nan"), 0.0, 0.0)
    with pytest.raises(InputError, match="odd"):
        forward.Sampling(pixels_per_lenslet=18, oversampling=3, theta_order=100)
    with pytest.raises(InputError, match="non-empty"):
        forward.pattern_stack(scope, np.array([]))


def test_ball_weights_invariants(scope):
    depths = np.arange(0.0, 21.0, 1.0)
    offs = forward.lattice_offsets_um(scope, 5)
    p = scope.lenslet_pitch_specimen_um
    for x, y, z, r in [(0.3, -1.7, 9.6, 5.0), (2.49, 0.0, 10.0, 3.0), (-7.2, 4.4, 11.1, 4.5)]:
        w = forward.ball_weights(scope, depths, 5, x, y, z, r)
        wt = np.array([t.weight for t in w])
        assert wt.sum() == pytest.approx(1.0) and wt.min() > 0
        px = np.array([t.lenslet_col * p + offs[t.offset_col] for t in w])
        py = np.array([t.lenslet_row * p + offs[t.offset_row] for t in w])
        pz = np.array([depths[t.depth_index] for t in w])
        # the weights' centroid is the ball's centre; their spread is a ball's (r^2 / 5)
        assert np.allclose([wt @ px, wt @ py, wt @ pz], [x, y, z], atol=0.02)
        assert wt @ (px - x) ** 2 == pytest.approx(r**2 / 5, rel=0.1)
    with pytest.raises(InputError, match="evenly spaced"):
        forward.ball_weights(scope, np.array([0.0, 1.0, 3.0]), 5, 0, 0, 1.0, 0.0)
    with pytest.raises(InputError, match="outside"):
        forward.ball_weights(scope, depths, 5, 0, 0, 100.0, 0.0)
    with pytest.raises(InputError, match="positive integer"):
        forward.ball_weights(scope, depths, 0, 0, 0, 1.0, 1.0)


def test_stack_index_errors(scope):
    stack = forward.pattern_stack(scope, np.array([0.0]), n_offsets=3, cache=False)
    with pytest.raises(InputError, match="out of range"):
        stack.pattern(0, 3, 0)
    with pytest.raises(InputError, match="out of range"):
        stack.pattern(1, 0, 0)


# ----------------------------------------------------------------------------- aberrations
def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _fingerprint(pat):
    v = pat.ravel()
    i = np.arange(v.size)
    h, w = pat.shape
    return np.array(
        [
            v.sum(),
            v.max(),
            (v * np.cos(0.37 * i)).sum(),
            pat[h // 2, w // 2],
            pat[h // 3, (2 * w) // 3],
            pat[5, w - 9],
        ]
    )


# Computed with lfmloc before the pupil phase existed (commit 528a546): the ideal model
# must not move.
_IDEAL_POINTS = [
    (
        (0.0, 0.0, 0.0, 3),
        [
            0.16898634113596597,
            0.0011160124736722718,
            0.001770096967156571,
            0.000767983788454081,
            9.298565419095315e-09,
            1.2559979858310812e-08,
        ],
    ),
    (
        (0.7, -1.2, 8.0, 5),
        [
            0.1686440213456501,
            0.0015095679731373314,
            -0.0014675442656696086,
            0.0011026937454350263,
            9.875632459580946e-08,
            6.893585861982616e-08,
        ],
    ),
    (
        (-1.9, 0.4, -14.0, 7),
        [
            0.16809513046292313,
            0.001748378861282135,
            0.00269636944469947,
            0.0005666866922172762,
            1.4278222165253698e-08,
            8.698313853186727e-11,
        ],
    ),
]
_IDEAL_STACK = [  # depths (-6, 4) um, 3 offsets: (m, a, b)
    (
        (0, 0, 2),
        [
            0.16985506559807925,
            0.0015768976882100105,
            0.041185616667826316,
            0.0007628625608049333,
            8.376971116774712e-09,
            7.009068325736223e-11,
        ],
    ),
    (
        (1, 1, 1),
        [
            0.16972991746713195,
            0.0013648886233568192,
            -0.003251047960070314,
            0.0006427382468245924,
            2.293674242537236e-06,
            3.882969501489697e-10,
        ],
    ),
    (
        (1, 2, 0),
        [
            0.16972174588592315,
            0.0013801227323710918,
            -0.005685668676434862,
            0.0009764570277184248,
            5.7880210846406044e-08,
            2.463868276070258e-10,
        ],
    ),
]


def test_zero_aberration_reproduces_ideal_patterns(scope, monkeypatch):
    # zero coefficients and piston change nothing, bitwise; the ideal model is today's, on
    # the grids it was pinned on (the window and its padding, not grown to a fast FFT
    # length: test_fast_fft_grids_move_patterns_towards_wider_padding)
    monkeypatch.setattr(forward.propagate, "fft_length", lambda n: n)
    nothing = scope.replace(zernike_rad=((1, 0.7), (5, 0.0), (11, 0.0)))
    assert forward.pupil_is_radial(nothing)
    for (x, y, z, nl), ref in _IDEAL_POINTS:
        pat, _ = forward.point_pattern(scope, x, y, z, n_lenslets=nl)
        same, _ = forward.point_pattern(nothing, x, y, z, n_lenslets=nl)
        assert np.array_equal(pat, same)
        got = _fingerprint(pat)
        assert np.all(np.abs(got - ref) <= 1e-12 * pat.sum())
    stack = forward.pattern_stack(scope, np.array([-6.0, 4.0]), 3, cache=False)
    other = forward.pattern_stack(nothing, np.array([-6.0, 4.0]), 3, cache=False)
    assert len(stack.unique[0]) == len(forward.unique_offset_pairs(3))
    for (m, a, b), ref in _IDEAL_STACK:
        pat = stack.pattern(m, a, b).astype(np.float64)
        assert np.array_equal(pat, other.pattern(m, a, b))
        assert np.all(np.abs(_fingerprint(pat) - ref) <= 2e-7 * pat.sum())  # float32 storage


@pytest.mark.parametrize(
    ("x", "y", "z", "nl", "path"),
    [
        (0.3, -0.2, -6.0, 5, "radial"),
        (0.7, 0.4, 11.0, 9, "radial"),
        (0.0, 0.0, 60.0, None, "radial"),
        (0.7, 0.4, 11.0, 9, "pupil"),
    ],
)
def test_fast_fft_grids_move_patterns_towards_wider_padding(scope, monkeypatch, x, y, z, nl, path):
    # growing a propagation grid to a fast FFT length adds field the window's padding had
    # cut: the pattern moves towards that of a grid with 4 lenslets of padding, not away
    assert forward.fft_length(2337) == 2401 and forward.fft_length(1024) == 1024
    if path == "pupil":  # the 2-D pupil's sampling also follows the grid
        scope = scope.replace(zernike_rad=((11, 0.5), (5, 0.3)))
    fast, _ = forward.point_pattern(scope, x, y, z, n_lenslets=nl, path=path)
    monkeypatch.setattr(forward.propagate, "fft_length", lambda n: n)
    base, _ = forward.point_pattern(scope, x, y, z, n_lenslets=nl, path=path)
    s = forward.choose_sampling(scope)
    wide = dataclasses.replace(s, pad_lenslets=4)
    ref, _ = forward.point_pattern(scope, x, y, z, sampling=wide, n_lenslets=nl, path=path)
    err_fast, err_base = _rel(fast, ref), _rel(base, ref)
    assert err_fast < err_base < (2e-3 if path == "pupil" else 1e-4)
    assert _rel(fast, base) < (5e-4 if path == "pupil" else 3e-5)


def test_zernike_polynomials():
    assert [forward.noll_to_nm(j) for j in (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 22, 37)] == [
        (0, 0),
        (1, 1),
        (1, -1),
        (2, 0),
        (2, -2),
        (2, 2),
        (3, -1),
        (3, 1),
        (3, -3),
        (3, 3),
        (4, 0),
        (6, 0),
        (8, 0),
    ]
    rho = np.array([0.0, 0.3, 0.77, 1.0])[:, None]
    phi = np.array([0.1, 1.3, 2.9])[None, :]
    s3, s6, s8 = math.sqrt(3), math.sqrt(6), math.sqrt(8)
    expected = {
        2: 2 * rho * np.cos(phi),
        4: s3 * (2 * rho**2 - 1) + 0 * phi,
        5: s6 * rho**2 * np.sin(2 * phi),
        6: s6 * rho**2 * np.cos(2 * phi),
        7: s8 * (3 * rho**3 - 2 * rho) * np.sin(phi),
        11: math.sqrt(5) * (6 * rho**4 - 6 * rho**2 + 1) + 0 * phi,
    }
    for j, want in expected.items():
        assert np.allclose(forward.zernike(j, rho, phi) * np.ones_like(want), want, atol=1e-13)
    # orthonormal over the unit disc (unit RMS: coefficients are RMS radians)
    x, w = np.polynomial.legendre.leggauss(40)
    r = (x + 1) / 2
    wr = w / 2 * r
    ph = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    zs = np.array([forward.zernike(j, r[:, None], ph[None, :]) for j in range(1, 29)])
    gram = np.einsum("iab,jab,a->ij", zs, zs, wr) * (2 * np.pi / 64) / np.pi
    assert np.max(np.abs(gram - np.eye(len(zs)))) < 1e-10
    with pytest.raises(InputError, match="phi_rad"):
        forward.zernike(5, rho)


def test_tilt_is_a_lateral_shift(scope):
    # W = c Z2 = 2 c rho cos(phi) is the phase ramp exp(i kappa_x 2 c / (k0 NA)): the
    # pattern of a source at x is the ideal one at x - 2 c / (k0 NA); Z3 the same along y.
    # (Also pins the pupil's azimuth to the sensor frame.)
    c = 1.5
    shift = 2 * c / (2 * math.pi / scope.wavelength_um * scope.numerical_aperture)
    for j, (dx, dy) in ((2, (shift, 0.0)), (3, (0.0, shift))):
        tilted = scope.replace(zernike_rad=((j, c),))
        assert forward.transverse_aberration_um(tilted) == pytest.approx(shift, rel=1e-9)
        pat, _ = forward.point_pattern(tilted, 0.4, -0.2, 5.0, n_lenslets=5, centre_lenslet=(0, 0))
        ref, _ = forward.point_pattern(
            scope, 0.4 - dx, -0.2 - dy, 5.0, n_lenslets=5, centre_lenslet=(0, 0), path="pupil"
        )
        assert np.max(np.abs(pat - ref)) < 1e-9 * ref.max()
        wrong, _ = forward.point_pattern(
            scope, 0.4 + dx, -0.2 + dy, 5.0, n_lenslets=5, centre_lenslet=(0, 0), path="pupil"
        )
        assert _rel(wrong, ref) > 0.1


def test_defocus_term_is_a_depth_shift():
    # Debye defocus phase -k0 n dz (1 - cos t) = -k0 dz NA^2 rho^2 / (2 n) + O(NA^4 rho^4);
    # c Z4 = 2 sqrt(3) c rho^2 - sqrt(3) c; equal (up to piston) for
    # dz = -4 sqrt(3) c n / (k0 NA^2). Exact only paraxially: the residual is a
    # spherical phase sqrt(3) c NA^2 rho^4 / (2 n^2) (0.039 rad at the rim here), which
    # costs < 1 % relative L2 at 20x / NA 0.3 in air; the wrong sign or no shift is > 10 %.
    low = Microscope(
        magnification=20.0, numerical_aperture=0.3, medium_index=1.0, lenslet_focal_length_um=3333.0
    )
    sampling = forward.choose_sampling(low, 30.0)
    c = 0.5
    dz = -4 * math.sqrt(3) * c * low.medium_index / (2 * math.pi / low.wavelength_um * 0.3**2)
    assert dz == pytest.approx(-3.185, abs=1e-3)
    defocused = low.replace(zernike_rad=((4, c),))
    for z0 in (0.0, 12.0):
        kw = dict(n_lenslets=9, centre_lenslet=(0, 0))
        ref, _ = forward.point_pattern(low, 0.4, -0.3, z0 + dz, sampling, **kw)
        for path in ("radial", "pupil"):
            pat, _ = forward.point_pattern(defocused, 0.4, -0.3, z0, sampling, path=path, **kw)
            assert _rel(pat, ref) < 0.01
        wrong, _ = forward.point_pattern(low, 0.4, -0.3, z0 - dz, sampling, **kw)
        same, _ = forward.point_pattern(low, 0.4, -0.3, z0, sampling, **kw)
        assert _rel(pat, wrong) > 0.1 and _rel(pat, same) > 0.1


def _symmetry_errors(pat):
    s = pat.max()
    return {
        "rows": np.max(np.abs(pat - pat[::-1, :])) / s,
        "cols": np.max(np.abs(pat - pat[:, ::-1])) / s,
        "transpose": np.max(np.abs(pat - pat.T)) / s,
        "anti": np.max(np.abs(pat - pat[::-1, ::-1].T)) / s,
        "rot90": np.max(np.abs(pat - np.rot90(pat))) / s,
    }


def test_symmetric_aberrations_keep_on_axis_symmetry(scope):
    sym = scope.replace(zernike_rad=((4, 0.4), (11, 0.8), (22, -0.3)))
    assert forward.pupil_is_radial(sym)
    for path in ("radial", "pupil"):
        pat, _ = forward.point_pattern(sym, 0.0, 0.0, 6.0, n_lenslets=5, path=path)
        assert max(_symmetry_errors(pat).values()) < 1e-10
    # and the aberration does change the pattern
    ideal, _ = forward.point_pattern(scope, 0.0, 0.0, 6.0, n_lenslets=5)
    assert _rel(pat, ideal) > 0.05


def test_astigmatism_breaks_the_square_symmetry(scope):
    # Z6 ~ cos(2 phi) is even in x and in y but odd under x <-> y; Z5 ~ sin(2 phi) the other
    # way round: mirror symmetric about the diagonals, not about the axes
    for j, kept, broken in (
        (6, ("rows", "cols"), ("transpose", "anti", "rot90")),
        (5, ("transpose", "anti"), ("rows", "cols", "rot90")),
    ):
        astig = scope.replace(zernike_rad=((j, 0.8),))
        assert not forward.pupil_is_radial(astig)
        pat, _ = forward.point_pattern(astig, 0.0, 0.0, 6.0, n_lenslets=5)
        err = _symmetry_errors(pat)
        assert all(err[k] < 1e-10 for k in kept)
        assert all(err[k] > 0.05 for k in broken)


@pytest.mark.parametrize("z", [0.0, 9.0, -14.0])
def test_pupil_path_matches_radial_path(scope, z):
    # The 2-D pupil integral (FFT) against the 1-D Debye integral, pixel level: unaberrated
    # and with spherical aberration (m = 0); 0.05-0.17 % measured
    sph = scope.replace(zernike_rad=((11, 1.2),))
    sampling = forward.choose_sampling(scope, 20.0)
    for optics in (scope, sph):
        for x, y in ((0.0, 0.0), (1.3, -0.7)):
            radial, _ = forward.point_pattern(optics, x, y, z, sampling, path="radial")
            pupil, _ = forward.point_pattern(optics, x, y, z, sampling, path="pupil")
            assert _rel(pupil, radial) < 3e-3
    # the check can fail: the opposite aberration is another pattern
    flipped, _ = forward.point_pattern(
        scope.replace(zernike_rad=((11, -1.2),)), x, y, z, sampling, path="pupil"
    )
    assert _rel(flipped, radial) > 0.05
    with pytest.raises(InputError, match="rotationally symmetric"):
        forward.point_pattern(scope.replace(zernike_rad=((7, 0.3),)), 0, 0, z, path="radial")


def test_aberrations_conserve_energy(scope):
    # |exp(i W)| = 1: the collected light is the same, only its shape changes (the
    # 9-lenslet window holds the light of all of these)
    kw = dict(n_lenslets=9, centre_lenslet=(0, 0))
    ideal, _ = forward.point_pattern(scope, 0.3, 0.2, 4.0, path="pupil", **kw)
    for terms in (((5, 1.0),), ((7, 0.8), (6, -0.5)), ((11, 2.0),), ((9, 1.0), (22, 0.5))):
        pat, _ = forward.point_pattern(scope.replace(zernike_rad=terms), 0.3, 0.2, 4.0, **kw)
        assert pat.sum() == pytest.approx(ideal.sum(), rel=2e-3)
        assert pat.sum() == pytest.approx(scope.collection_efficiency, rel=0.01)
        assert _rel(pat, ideal) > 0.05
        assert pat.min() >= 0


def test_stack_with_non_symmetric_aberrations(scope):
    coma = scope.replace(zernike_rad=((5, 0.4), (8, 0.6)))
    depths = np.array([-3.0, 5.0])
    stack = forward.pattern_stack(coma, depths, n_offsets=3, cache=False)
    assert all(len(u) == 9 for u in stack.unique)  # every offset: no symmetry to use
    assert forward.stored_offset_pairs(coma, 3)[1] == (-1.0, 0.0)
    offs = stack.offsets_um
    for m, z in enumerate(depths):
        for a, b in [(0, 0), (0, 2), (2, 0), (1, 2), (2, 1), (1, 1)]:
            direct, _ = forward.point_pattern(
                coma,
                offs[b],
                offs[a],
                z,
                stack.sampling,
                n_lenslets=2 * int(stack.radius_lenslets[m]) + 1,
                centre_lenslet=(0, 0),
            )
            assert np.max(np.abs(stack.pattern(m, a, b) - direct)) < 1e-5 * direct.max()
    # the mirror views of the ideal stack would be wrong here
    mirrored = stack.pattern(1, 0, 0)[:, ::-1]
    assert np.max(np.abs(mirrored - stack.pattern(1, 0, 2))) > 0.05 * mirrored.max()
    # a stack that keeps only the symmetric offsets cannot hold these optics
    with pytest.raises(InputError, match="not rotationally symmetric"):
        forward.PatternStack(
            coma,
            stack.sampling,
            "pixel",
            depths,
            offs,
            stack.radius_lenslets,
            [u[:3] for u in stack.unique],
        )


def _zernike_radial_test(rho):
    # independent of forward.zernike: sqrt(9) R_8^0 (Noll 37)
    return 3.0 * (70 * rho**8 - 140 * rho**6 + 90 * rho**4 - 20 * rho**2 + 1)


def test_gauss_legendre_with_spherical_aberration(scope):
    c = 20.0  # the largest coefficient accepted
    sph = scope.replace(zernike_rad=((37, c),))
    alpha = scope.aperture_half_angle_rad
    k0 = 2 * math.pi / scope.wavelength_um
    n = scope.medium_index

    def ref(r, z):
        def f(t, part):
            ph = -k0 * n * z * (1 - math.cos(t)) + c * _zernike_radial_test(
                math.sin(t) / math.sin(alpha)
            )
            trig = math.cos if part == 0 else math.sin
            return math.sqrt(math.cos(t)) * j0(k0 * n * r * math.sin(t)) * trig(ph) * math.sin(t)

        kw = dict(limit=5000, epsabs=1e-14, epsrel=1e-12)
        re = quad(f, 0, alpha, args=(0,), **kw)[0]
        im = quad(f, 0, alpha, args=(1,), **kw)[0]
        return math.sqrt(math.pi) * n / scope.wavelength_um * (re + 1j * im)

    radii = np.array([0.0, 2.9, 21.0])
    order = forward.gauss_legendre_order(sph, 12.5, 21.0)
    assert order > forward.gauss_legendre_order(scope, 12.5, 21.0) + 100  # the phase's variation
    for z in (0.0, 12.5):
        want = np.array([ref(r, z) for r in radii])
        got = forward.debye_profile(sph, z, radii, order)
        assert np.all(np.abs(got - want) <= 1e-6 * np.abs(want))
        low = forward.debye_profile(sph, z, radii, order // 4)
        assert np.max(np.abs(low - want) / np.abs(want)) > 1e-3
    with pytest.raises(InputError, match="not radial"):
        forward.debye_profile(scope.replace(zernike_rad=((6, 0.1),)), 0.0, radii)


def test_native_plane_offset(scope):
    # a pattern at reported depth z is the ideal one at z - offset: the sharpest
    # micro-images (the true native plane) are reported at z = offset
    off = 7.5
    shifted = scope.replace(native_plane_offset_um=off)
    sampling = forward.choose_sampling(scope, 20.0)
    for z in (off, 0.0, 13.0):
        pat, _ = forward.point_pattern(shifted, 0.6, -0.4, z, sampling, n_lenslets=5)
        ref, _ = forward.point_pattern(scope, 0.6, -0.4, z - off, sampling, n_lenslets=5)
        assert np.array_equal(pat, ref)
    # the light stays in the bead's own micro-image only at the true native plane
    q = sampling.pixels_per_lenslet
    own = [
        forward.point_pattern(shifted, 0.0, 0.0, z, sampling, n_lenslets=5)[0][
            2 * q : 3 * q, 2 * q : 3 * q
        ].sum()
        for z in (off - 4, off, off + 4)
    ]
    assert own[1] > 0.95 * scope.collection_efficiency > max(own[0], own[2])
    stack = forward.pattern_stack(shifted, np.array([off]), 3, sampling, cache=False)
    ideal = forward.pattern_stack(scope, np.array([0.0]), 3, sampling, cache=False)
    assert np.array_equal(stack.unique[0], ideal.unique[0])
    assert np.array_equal(
        forward.debye_profile(shifted, 3.0, np.array([0.0, 1.0])),
        forward.debye_profile(scope, 3.0 - off, np.array([0.0, 1.0])),
    )
    # the model's depth range moves with the true native plane
    reach = forward.max_depth_um(scope)
    forward.check_depths_in_model(shifted, [off + reach - 1.0])
    with pytest.raises(InputError, match="true native plane"):
        forward.check_depths_in_model(shifted, [off - reach - 1.0])
