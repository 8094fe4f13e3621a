"""Large defocus: the wave-optics light field against the parallax of geometric optics.

A point at depth ``z`` on the axis, seen through the objective and the lenslets: a ray
leaving it at angle ``t`` in the medium crosses the native object plane at ``z tan t``
(exact, not ``z sin t``), reaches the lenslets at ``X = M z tan t`` with the image-side
direction cosine ``n sin t / M`` (sine condition; outwards for ``z > 0``, a diverging
wave), is deflected by the lenslet's phase by ``-(X - c) / f_ML`` and lands ``f_ML`` later
(exact free propagation, ``f a / sqrt(1 - a^2 - b^2)``). The irradiance-weighted mean
landing point of the rays through one lenslet is where that lenslet's blob sits in its
micro-image: the parallax of the light field, a function of ``z`` alone.

The wave model's blob centre is measured in a symmetric window of +-2 pixels around the
blob (the full micro-image centroid is pulled 0.1-0.2 px towards the micro-image centre by
the lenslet's diffraction tails, which its edges cut asymmetrically, for either model).
The depth that best explains the measured centres by ray optics (``z_par``) must be the
source's depth. A paraxial object side (``x = z sin t``) is 4-16 % off at these
apertures, a flipped depth sign or a medium-index lenslet phase far more, so 1 % catches
them (measured: 0.1-0.3 %, docs/explanation/physics.md, "Large defocus").
"""

import math

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from lfmloc import forward
from lfmloc.optics import Microscope

W_PX = 2.0  # half-width of the blob window, pixels


def _twenty_x_air() -> Microscope:
    # 20x / 0.5 NA in air, 150 um lenslets, micro-image fill 0.8: 23.1 px per lenslet
    return Microscope(
        magnification=20.0,
        numerical_aperture=0.5,
        medium_index=1.0,
        wavelength_um=0.52,
        tube_focal_length_mm=180.0,
        lenslet_pitch_um=150.0,
        lenslet_focal_length_um=2400.0,
        pixel_size_um=6.5,
        sensor_shape_px=(2048, 2048),
    )


def ray_centroids(o: Microscope, z: float, kl: np.ndarray, paraxial: bool = False, ns: int = 33):
    """Irradiance-weighted mean landing point (um at the sensor from each lenslet's centre,
    (row, col)) of the rays from an on-axis point at depth ``z`` through lenslets ``kl``
    (n x 2 lenslet indices). ``paraxial``: the object side as ``x = z sin t`` (wrong)."""
    d, f, m, n = o.lenslet_pitch_um, o.lenslet_focal_length_um, o.magnification, o.medium_index
    s = (np.arange(ns) + 0.5) / ns - 0.5
    yy = (kl[:, 0, None, None] + s[None, :, None]) * d + 0 * s[None, None, :]
    xx = (kl[:, 1, None, None] + s[None, None, :]) * d + 0 * s[None, :, None]
    r = np.hypot(xx, yy)
    if paraxial:
        sin_t = np.minimum(r / (m * abs(z)), 1.0)
        cos_t = np.sqrt(1 - sin_t**2)
        weight = np.ones_like(r)
    else:
        tan_t = r / (m * abs(z))
        cos_t = 1 / np.sqrt(1 + tan_t**2)
        sin_t = tan_t * cos_t
        weight = cos_t**3  # an isotropic emitter's irradiance per unit area
    a = np.sign(z) * n * sin_t / m / r  # image-side direction cosine per unit radius
    cy, cx = yy - kl[:, 0, None, None] * d, xx - kl[:, 1, None, None] * d
    ay, ax = a * yy - cy / f, a * xx - cx / f
    g = np.sqrt(1 - ax**2 - ay**2)
    py, px = cy + f * ay / g, cx + f * ax / g
    w = weight.sum(axis=(1, 2))
    return np.column_stack([(weight * py).sum(axis=(1, 2)) / w, (weight * px).sum(axis=(1, 2)) / w])


def _window_centroid(profile: np.ndarray, start: float, half_um: float, px: float) -> float:
    c = (np.arange(len(profile)) - (len(profile) - 1) / 2) * px
    u = start
    for _ in range(30):
        cover = np.minimum(c + px / 2, u + half_um) - np.maximum(c - px / 2, u - half_um)
        w = np.clip(cover, 0, None) / px * profile
        new = float((w * c).sum() / w.sum())
        if abs(new - u) < 1e-7 * px:
            break
        u = new
    return u


def blob_centres(o: Microscope, z: float, pattern: np.ndarray):
    """Lenslets fully inside the light's cone (half a lenslet inside its rim, blob clear of
    the micro-image edge) and their blob centres (um, (row, col)) from the pixel pattern."""
    q = o.rectified_pixels_per_lenslet
    d = o.lenslet_pitch_um
    px = d / q
    nl = pattern.shape[0] // q
    lf = pattern.reshape(nl, q, nl, q).transpose(0, 2, 1, 3)
    rim = abs(z) * math.tan(o.aperture_half_angle_rad) / o.lenslet_pitch_specimen_um - 0.5
    ks = np.arange(nl) - nl // 2
    kl = np.array(
        [
            (a, b)
            for a in ks
            for b in ks
            if (a, b) != (0, 0) and math.hypot(abs(a) + 0.5, abs(b) + 0.5) <= rim
        ]
    )
    geo = ray_centroids(o, z, kl)
    keep = np.abs(geo).max(axis=1) < d / 2 - (W_PX + 1) * px
    kl, geo = kl[keep], geo[keep]
    u = (np.arange(q) - (q - 1) / 2) * px
    meas = []
    for a, b in kl:
        m = lf[a + nl // 2, b + nl // 2]
        start = [(m.sum(axis=1) * u).sum() / m.sum(), (m.sum(axis=0) * u).sum() / m.sum()]
        meas.append(
            [
                _window_centroid(m.sum(axis=ax), s0, W_PX * px, px)
                for ax, s0 in ((1, start[0]), (0, start[1]))
            ]
        )
    return kl, geo, np.array(meas)


def parallax_depth(o: Microscope, z0: float, kl, meas, paraxial: bool = False) -> float:
    """The depth whose ray-optics blob centres best fit ``meas`` (least squares)."""

    def cost(z):
        return float(np.sum((ray_centroids(o, z, kl, paraxial) - meas) ** 2))

    lo, hi = sorted((0.7 * z0, 1.3 * z0))
    return float(minimize_scalar(cost, bounds=(lo, hi), method="bounded").x)


@pytest.mark.parametrize(
    ("which", "z"),
    [
        ("20x", 50.0),
        ("20x", -50.0),
        ("paper", 50.0),
        # the same check deeper and for the other sign of the paper's optics: make test-all
        pytest.param("20x", 70.0, marks=pytest.mark.slow),
        pytest.param("20x", -70.0, marks=pytest.mark.slow),
        pytest.param("paper", -50.0, marks=pytest.mark.slow),
    ],
)
def test_defocused_point_has_the_parallax_of_ray_optics(which, z, scope):
    o = _twenty_x_air() if which == "20x" else scope
    pattern, _ = forward.point_pattern(o, 0.0, 0.0, z)
    kl, geo, meas = blob_centres(o, z, pattern)
    assert len(kl) >= 12
    px = o.lenslet_pitch_um / o.rectified_pixels_per_lenslet
    rms_px = float(np.sqrt(np.mean((meas - geo) ** 2)) / px)
    z_par = parallax_depth(o, z, kl, meas)
    z_parax = parallax_depth(o, z, kl, meas, paraxial=True)
    print(
        f"{which} z {z:+g}: {len(kl)} lenslets, rms {rms_px:.3f} px, z_par {z_par:+.3f}, "
        f"paraxial rays {z_parax:+.3f}"
    )
    assert rms_px < 0.1  # measured 0.02 (20x) / 0.055 (paper)
    assert abs(z_par - z) < 0.01 * abs(z)  # measured 0.1-0.3 %
    # the test can tell: paraxial ray optics explains the same pattern with a depth > 3 % off
    assert abs(z_parax - z) > 0.03 * abs(z)
    # a wrong depth sign would put every blob on the other side of its micro-image
    assert np.sum(meas * geo) > 0.9 * np.sum(geo * geo)
