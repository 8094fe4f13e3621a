"""Point patterns: the light of a point source through the lenslets to the sensor.

The wave-optics light-field point-spread function (Broxton et al. 2013; Song
et al. 2020, suppl. A). This module holds steps 2 to 5 of the chain
(:class:`Propagator`: lenslet phase, Fresnel propagation, pixel integration;
the 2-D pupil path of the native-plane field) and :func:`point_pattern`;
step 1 is :mod:`lfmloc.forward.debye`, the pupil phase
:mod:`lfmloc.forward.pupil`, the grids' sizes :mod:`lfmloc.forward.sampling`.

The chain, for a point source at ``(x, y, z)`` in the specimen:

1. Debye field at the native object plane (``z`` is the source's distance
   from that plane, ``z > 0`` deeper)::

       U(r, z) = C * int_0^alpha sqrt(cos t) J0(k0 n r sin t)
                       exp(-i k0 n z (1 - cos t)) sin t dt

   (the same integral as ``J0(v sin t / sin a) exp(-i u sin^2(t/2) /
   (2 sin^2(a/2)))`` with ``v = k0 NA r`` and ``u = 4 k0 n z sin^2(a/2)``),
   with ``C = sqrt(pi) n / lambda0`` so that the power through the plane is the
   objective's collection efficiency ``(1 - cos a) / 2`` of a unit-power
   isotropic emitter. One radial profile per depth, from a fixed
   Gauss-Legendre rule; the Bessel matrix is shared by all depths.
2. Native image plane: ``U_i(X) = U(|X / M - s|, z) / M`` (``s`` the source's
   lateral position; the 1 / M keeps the power). Positions are given in the
   image frame (see :mod:`lfmloc`), so the optical inversion is not undone.
3. Square lenslets (100 % fill) at pitch ``d``: ``exp(-i k0 |X - c|^2 / (2 f_ML))``
   with the vacuum wavenumber (the array is in air).
4. Fresnel propagation over ``f_ML`` by FFT with the transfer function
   ``exp(-i pi lambda0 f_ML (fx^2 + fy^2))``, on a grid that samples each
   lenslet with an odd number of points (``pixels_per_lenslet x oversampling``),
   Nyquist for the field times the lenslet phase, padded by whole lenslets.
5. Intensity integrated over each pixel: pattern values are the expected
   number of photons on each pixel per photon the source emits.

**Pupil phase (aberrations).** ``Microscope.zernike_rad`` gives a pupil phase
``W(rho, phi) = sum_j c_j Z_j`` (Noll-normalised Zernike polynomials, ``c_j`` in
radians RMS, ``rho = sin t / sin a``, ``phi`` the azimuth in the sensor frame)
that multiplies the integrand by ``exp(i W)``. Two paths compute the
native-plane field:

* *radial* (ideal optics, or only ``m = 0`` terms: Noll 4, 11, 22, 37, ...):
  the field stays radial; ``exp(i W(rho(t)))`` enters the Gauss-Legendre
  weights of step 1, whose order grows by 0.6 per radian of the total
  variation of ``W(rho)``. Same cost as the ideal model, and for ideal
  optics bitwise the patterns of the unaberrated model.
* *pupil* (any ``m != 0`` term): the 2-D angular-spectrum form of the same
  integral. With ``sin t dt = kappa dkappa / ((k0 n)^2 cos t)`` and
  ``J0(kappa r) = (1 / 2 pi) int exp(i kappa . x) dphi``, step 1 is
  ``U(x) = C / (2 pi (k0 n)^2) int_{|kappa| <= k0 NA} sqrt(cos t) / cos t
  exp(-i k0 n z (1 - cos t)) exp(i W) exp(i kappa . (x - s)) d^2 kappa``,
  summed on the grid's own DFT frequencies by one inverse FFT (rim samples
  weighted by the fraction of their cell inside the pupil), so the energy
  convention is the same (Parseval: ``int |U|^2 = (1 - cos a) / 2`` for any
  ``W``). It agrees with the radial path to 0.05-0.2 % relative L2 at the
  pixel level. Per pattern it costs about as much as the radial path
  (three FFTs of the window instead of a spline evaluation and two), but
  sub-lenslet offsets are no longer related by the square's mirror
  symmetries, so a stack of 5 x 5 offsets computes and stores 25 patterns
  per depth instead of 6 (2-3 x the time per depth, 4 x the memory).

Windows grow by the aberration's largest transverse ray error
``max |grad_rho W| / (k0 NA)`` (:func:`transverse_aberration_um`); the
sampling band ``NA / (M lambda)`` does not change. ``native_plane_offset_um``
moves the true native plane: a source at reported depth ``z`` is modelled
``z - native_plane_offset_um`` from it.

Patterns live on a *lenslet-aligned* grid: ``pixels_per_lenslet`` (odd) pixels
per lenslet, the centre pixel of every micro-image on its lenslet's centre
(what an ideal rectification gives). Arrays are indexed ``[row, col]`` = (y, x).

Lenslet-frame coordinates: ``(x, y)`` in um at the specimen, measured from the
centre of lenslet (0, 0) along the lenslet grid's columns and rows; lenslet
``(k, l)`` has its centre at ``(x, y) = (l p, k p)`` with ``p = d / M``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft
from scipy.interpolate import CubicSpline

from .._checks import require_real, require_type
from ..errors import InputError
from ..optics import Microscope
from ..parallel import fft_workers
from .debye import DebyeEngine, apodisation, debye_norm
from .pupil import aberration_terms, pupil_is_radial, pupil_phase_rad
from .sampling import (
    MAX_GRID_SAMPLES,
    Sampling,
    choose_sampling,
    crop_radius_lenslets,
    fft_length,
    gauss_legendre_order,
    max_depth_um,
    model_depth_um,
)

__all__ = ["point_pattern", "Propagator", "bin_samples", "binning_factor"]


class Propagator:
    """Lenslet phase and Fresnel transfer function on grids of a given size."""

    def __init__(self, optics: Microscope, sampling: Sampling, single: bool = False) -> None:
        self.optics = optics
        self.sampling = sampling
        # single precision (the pattern stacks, stored as float32): complex64 FFTs take 0.6
        # of the time and change the intensity by about 1e-7 of its peak
        self.dtype = np.complex64 if single else np.complex128
        self.spacing_um = optics.lenslet_pitch_um / sampling.samples_per_lenslet
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._pupils: dict[tuple[int, bool], tuple[np.ndarray, ...]] = {}
        self._depth_key: tuple | None = None
        self._depth: np.ndarray | None = None
        self._plane_key: int | None = None
        self._plane: tuple[np.ndarray, np.ndarray] | None = None

    def axis(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image-side coordinates, lenslet phase and transfer function for an ``n``-sample axis."""
        if n not in self._cache:
            o = self.optics
            k0 = 2 * math.pi / o.wavelength_um
            x = (np.arange(n) - (n - 1) / 2.0) * self.spacing_um
            centre = o.lenslet_pitch_um * np.round(x / o.lenslet_pitch_um)
            lens = np.exp(-1j * k0 * (x - centre) ** 2 / (2.0 * o.lenslet_focal_length_um))
            f = scipy.fft.fftfreq(n, d=self.spacing_um)
            tf = np.exp(-1j * math.pi * o.wavelength_um * o.lenslet_focal_length_um * f**2)
            self._cache[n] = (x, lens.astype(self.dtype), tf.astype(self.dtype))
        return self._cache[n]

    def sensor_intensity(
        self,
        profile_r: np.ndarray,
        profile_u: np.ndarray,
        x_um: float,
        y_um: float,
        n_lenslets: int,
    ) -> np.ndarray:
        """Sensor intensity (photons per emitted photon per sample) on ``n_lenslets`` lenslets.

        The source sits at lenslet-frame ``(x_um, y_um)`` relative to the
        centre of the middle lenslet of an odd ``n_lenslets`` wide square.
        """
        field = self.native_field(profile_r, profile_u, x_um, y_um, n_lenslets)
        return self._to_sensor(field, n_lenslets)

    def window(self, n_lenslets: int) -> int:
        """Samples across the propagation grid of ``n_lenslets`` lenslets: the window and
        ``pad_lenslets`` on each side, grown to a fast FFT length (:func:`fft_length`) while
        that stays within the largest grid."""
        s = self.sampling
        n = (n_lenslets + 2 * s.pad_lenslets) * s.samples_per_lenslet
        fast = fft_length(n)
        return fast if fast <= MAX_GRID_SAMPLES else n

    def wide_window(self, n_lenslets: int) -> int:
        """Samples across the grid whose field :meth:`shifted_field` moves: at least a lenslet
        wider on each side than :meth:`window`, at a fast FFT length."""
        return fft_length(self.window(n_lenslets) + 2 * self.sampling.samples_per_lenslet)

    def native_field(
        self,
        profile_r: np.ndarray,
        profile_u: np.ndarray,
        x_um: float,
        y_um: float,
        n_lenslets: int,
        n: int | None = None,
    ) -> np.ndarray:
        """The field at the native image plane on the grid of :meth:`sensor_intensity`
        (:meth:`window`; ``n`` samples if given), from the radial profile (a cubic spline
        of it)."""
        o = self.optics
        n = self.window(n_lenslets) if n is None else int(n)
        x = self.axis(n)[0]
        m = o.magnification
        spline = CubicSpline(profile_r, profile_u)
        centred = x_um == 0 and y_um == 0 and n % 2 == 1
        if centred:  # the grid is symmetric about the source: a quadrant, mirrored
            x = x[(n - 1) // 2 :]
        dx = (x / m - x_um) ** 2
        dy = (x / m - y_um) ** 2
        r = np.sqrt(dy[:, None] + dx[None, :])
        if r.max() > profile_r[-1]:
            raise RuntimeError("radial profile too short for the grid")  # internal invariant
        field = spline(r)
        field /= m
        if centred:
            h = (n - 1) // 2
            full = np.empty((n, n), dtype=field.dtype)
            full[h:, h:] = field
            full[h:, :h] = field[:, :0:-1]
            full[:h, :] = full[:h:-1, :]
            field = full
        return field

    def shifted_field(
        self, spectrum: np.ndarray, x_um: float, y_um: float, n_lenslets: int
    ) -> np.ndarray:
        """The native-plane field on the :meth:`window` of ``n_lenslets`` of a source moved
        by ``(x_um, y_um)`` (specimen um, at most a lenslet) from the one whose field, on
        the grid of :meth:`wide_window` (at least a lenslet wider on every side), has the
        2-D DFT ``spectrum``.

        A phase ramp on the spectrum: the field is band-limited to NA / lambda, a third of
        the grid's Nyquist frequency, so the move is exact but for the light it wraps
        round the wider grid, which the crop to the window drops. One FFT instead of
        evaluating the radial profile's spline on the grid (2.5 times slower); the sensor
        intensity differs from the spline's by at most 5e-6 of its peak (measured for the
        paper's optics at -6, 0, 10 and 60 um; tests/test_psf.py asserts 1e-5 at -6 and
        11 um)."""
        n = spectrum.shape[0]
        c = (n - self.window(n_lenslets)) // 2
        f = scipy.fft.fftfreq(n, d=self.spacing_um / self.optics.magnification)
        ex = np.exp(-2j * math.pi * f * x_um).astype(self.dtype)
        ey = np.exp(-2j * math.pi * f * y_um).astype(self.dtype)
        moved = spectrum * ey[:, None]
        moved *= ex[None, :]
        return scipy.fft.ifft2(moved, workers=fft_workers(), overwrite_x=True)[c : n - c, c : n - c]

    def _planes(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The lenslet phase and the transfer function on the ``n x n`` grid, as 2-D arrays
        (one multiplication each instead of two); kept for the last grid size only (a
        depth's twelve propagations share it; 46 MB each at 2401 samples)."""
        if self._plane_key != n:
            self._plane = None  # free the old pair first
            _, lens, tf = self.axis(n)
            self._plane = (np.multiply.outer(lens, lens), np.multiply.outer(tf, tf))
            self._plane_key = n
        return self._plane

    def _sensor_field(self, field: np.ndarray, n_lenslets: int) -> np.ndarray:
        """Lenslet phase and Fresnel propagation of a native-image-plane field (overwritten
        when it has the propagator's precision): the sensor's field, cropped of its padding
        to the ``n_lenslets`` window."""
        s = self.sampling
        n = field.shape[0]
        lens, tf = self._planes(n)
        field = field.astype(self.dtype, copy=False)
        field *= lens
        spec = scipy.fft.fft2(field, workers=fft_workers(), overwrite_x=True)
        spec *= tf
        out = scipy.fft.ifft2(spec, workers=fft_workers(), overwrite_x=True)
        c = (n - n_lenslets * s.samples_per_lenslet) // 2
        return out[c : n - c, c : n - c]

    def _to_sensor(self, field: np.ndarray, n_lenslets: int) -> np.ndarray:
        """:meth:`_sensor_field`'s intensity: photons per emitted photon per sample (float64)."""
        out = self._sensor_field(field, n_lenslets)
        inten = np.square(out.real, dtype=np.float64)
        inten += np.square(out.imag, dtype=np.float64)
        inten *= self.spacing_um**2
        return inten

    def _to_sensor_binned(self, field: np.ndarray, n_lenslets: int, factor: int) -> np.ndarray:
        """:meth:`_to_sensor` summed over ``factor x factor`` samples, in the propagator's
        precision (float32 for a single-precision one): the squares summed along the rows
        in one pass and the rows by strided additions, a fifth of the time of the float64
        intensity and a reshaped sum."""
        out = self._sensor_field(field, n_lenslets)
        real = np.float32 if self.dtype == np.complex64 else np.float64
        v = out.view(real)  # re, im interleaved along the rows
        v = v.reshape(v.shape[0], -1, 2 * factor)  # a pixel's column of samples per row
        cols = np.einsum("ijk,ijk->ij", v, v)  # one pass: the sum of squares
        rows = cols[0::factor].copy()
        for k in range(1, factor):
            rows += cols[k::factor]
        rows *= real(self.spacing_um**2)
        return rows

    # ------------------------------------------------------------------ 2-D pupil path
    def _pupil_block(self, n: int, obliquity: bool) -> tuple[np.ndarray, ...]:
        """The pupil on the frequency samples of an ``n``-sample grid that it covers.

        Returns the signed frequency indices ``p`` (``-K..K``, the same along
        both axes), the frequencies ``p / (n delta)`` (cycles/um at the
        specimen), ``cos(theta)`` and the depth-independent factor
        ``apodisation / cos(theta) * exp(i W(rho, phi))``, all ``(2K + 1)``-square
        blocks with rows along ``f_y``. Samples whose cell straddles the rim
        are weighted by the fraction of the cell inside the pupil (apodisation
        and defocus taken at the rim, ``W`` continued to the sample). This
        anti-aliasing keeps most of the periodised copies of the rim's
        diffraction tails out of the window: in focus, 0.6 % relative L2
        against the radial path with a sharp rim, 0.17 % with it.
        """
        key = (n, obliquity)
        if key not in self._pupils:
            if len(self._pupils) >= 4:
                self._pupils.clear()
            o = self.optics
            delta = self.spacing_um / o.magnification  # sample spacing at the specimen (um)
            df = 1.0 / (n * delta)
            f_max = o.numerical_aperture / o.wavelength_um
            k_max = min(int(math.floor(f_max / df)) + 1, (n - 1) // 2)
            p = np.arange(-k_max, k_max + 1)
            f = p * df
            fr = np.hypot(f[:, None], f[None, :])
            weight = _cell_fraction_inside(f, df, f_max, fr)
            sin_t = o.wavelength_um * np.minimum(fr, f_max) / o.medium_index
            cos_t = np.sqrt(1.0 - sin_t**2)
            amp = weight * apodisation(np.arcsin(sin_t), obliquity) / cos_t
            if aberration_terms(o):
                phi = np.arctan2(f[:, None], f[None, :])
                rho = np.where(weight > 0, fr / f_max, 0.0)  # <= 1 + df / f_max on the rim
                base = amp * np.exp(1j * pupil_phase_rad(o, rho, phi))
            else:
                base = amp.astype(np.complex128)
            self._pupils[key] = (p, f, cos_t, base)
        return self._pupils[key]

    def pupil_field(
        self,
        z_model_um: float,
        x_um: float,
        y_um: float,
        n_lenslets: int,
        obliquity: bool = False,
    ) -> np.ndarray:
        """Native-image-plane field on the padded ``n_lenslets`` grid from the 2-D pupil.

        ``U(x) = C / (2 pi (k0 n)^2) int P(kappa) exp(i kappa . (x - s)) d^2 kappa``
        with ``P = apodisation / cos(theta) exp(-i k0 n z (1 - cos theta))
        exp(i W(rho, phi))`` inside ``|kappa| <= k0 NA``: the Debye integral
        before its azimuthal integration (``sin t dt = kappa dkappa / ((k0 n)^2
        cos t)``). Summed over the grid's DFT frequencies by one inverse FFT,
        which gives the field periodised over the window (the window holds the
        light, so the copies only add tails). ``z_model_um`` is measured from
        the true native plane; ``(x_um, y_um)`` lenslet-frame specimen um from
        the centre of the middle lenslet.
        """
        o = self.optics
        n = self.window(n_lenslets)
        p, f, cos_t, base = self._pupil_block(n, obliquity)
        k0 = 2 * math.pi / o.wavelength_um
        kn = k0 * o.medium_index
        if self._depth_key != (n, obliquity, z_model_um):
            self._depth = base * np.exp(-1j * kn * z_model_um * (1.0 - cos_t))
            self._depth_key = (n, obliquity, z_model_um)
        delta = self.spacing_um / o.magnification
        x0 = -(n - 1) / 2.0 * delta  # first sample, specimen um
        ex = np.exp(2j * math.pi * f * (x0 - x_um))
        ey = np.exp(2j * math.pi * f * (x0 - y_um))
        full = np.zeros((n, n), dtype=np.complex128)
        idx = p % n
        full[np.ix_(idx, idx)] = self._depth * ey[:, None] * ex[None, :]
        field = scipy.fft.ifft2(full, workers=fft_workers(), overwrite_x=True)
        # 2 pi C / (M (k0 n)^2 delta^2): the sum's d^2 kappa = (2 pi / (n delta))^2 and
        # ifft2's 1 / n^2; 1 / M from the specimen to the native image plane
        field *= 2 * math.pi * debye_norm(o) / (o.magnification * kn**2 * delta**2)
        return field

    def sensor_intensity_pupil(
        self,
        z_model_um: float,
        x_um: float,
        y_um: float,
        n_lenslets: int,
        obliquity: bool = False,
    ) -> np.ndarray:
        """As :meth:`sensor_intensity`, from the 2-D pupil (:meth:`pupil_field`)."""
        field = self.pupil_field(z_model_um, x_um, y_um, n_lenslets, obliquity)
        return self._to_sensor(field, n_lenslets)


def _cell_fraction_inside(
    f: np.ndarray, df: float, f_max: float, fr: np.ndarray, sub: int = 16
) -> np.ndarray:
    """Fraction of each frequency cell (side ``df``, centred on the samples ``(f_y, f_x)``)
    inside the disc ``|f| <= f_max``: 1 or 0 away from the rim, from ``sub x sub``
    sub-samples on it."""
    frac = (fr <= f_max).astype(float)
    iy, ix = np.nonzero(np.abs(fr - f_max) < 0.75 * df)  # cells the rim can cross
    u = df * ((np.arange(sub) + 0.5) / sub - 0.5)
    sy = f[iy][:, None, None] + u[None, :, None]
    sx = f[ix][:, None, None] + u[None, None, :]
    frac[iy, ix] = (sy**2 + sx**2 <= f_max**2).mean(axis=(1, 2))
    return frac


def bin_samples(image: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return image
    h, w = image.shape
    return image.reshape(h // factor, factor, w // factor, factor).sum(axis=(1, 3))


def binning_factor(sampling: Sampling, level: str) -> int:
    if level == "pixel":
        return sampling.oversampling
    if level == "fine":
        return 1
    raise InputError(f"level = {level!r} must be 'pixel' or 'fine'")


def point_pattern(
    optics: Microscope,
    x_um: float,
    y_um: float,
    z_um: float,
    sampling: Sampling | None = None,
    *,
    level: str = "pixel",
    n_lenslets: int | None = None,
    centre_lenslet: tuple[int, int] | None = None,
    obliquity: bool = False,
    path: str = "auto",
) -> tuple[np.ndarray, tuple[int, int]]:
    """Sensor-plane pattern of a point source at lenslet-frame ``(x, y, z)`` um.

    Parameters
    ----------
    optics : Microscope
    x_um, y_um : float
        Lateral position at the specimen in the lenslet frame (um).
    z_um : float
        Depth relative to the nominal native object plane (um, > 0 deeper);
        modelled ``z - native_plane_offset_um`` from the true one.
    sampling : Sampling, optional
        Default :func:`choose_sampling` (the same for all depths).
    level : {"pixel", "fine"}
        ``"pixel"``: integrated over the pixels of the lenslet-aligned
        (rectified) grid, ``pixels_per_lenslet`` per lenslet (d / 19 = 6.58 um
        for the paper, not the camera's 6.5 um); ``"fine"``: the simulation grid.
    n_lenslets : int, optional
        Odd width of the square window in lenslets; default from the
        geometric footprint at this depth.
    centre_lenslet : (int, int), optional
        Lenslet (k, l) at the middle of the window; default the lenslet
        nearest the source.
    obliquity : bool
        Use the Broxton / pyolaf integrand (see :func:`debye_profile`).
    path : {"auto", "radial", "pupil"}
        How the native-plane field is computed: ``"radial"`` the 1-D Debye
        profile (rotationally symmetric pupils only), ``"pupil"`` the 2-D
        pupil integral by FFT (any aberration), ``"auto"`` the radial one
        whenever the optics allow it.

    Returns
    -------
    pattern : ndarray, float64, shape (n_lenslets * q, n_lenslets * q)
        Expected photons per pixel per emitted photon (``q`` pixels or
        samples per lenslet).
    centre_lenslet : (int, int)
        Lenslet (k, l) of the window's middle lenslet.
    """
    hint = "give Microscope.preset('song2020') or Microscope.from_toml(path)"
    require_type(optics, Microscope, "optics", hint)
    x_um = require_real(x_um, "x_um", "give the source's position in um")
    y_um = require_real(y_um, "y_um", "give the source's position in um")
    z_um = require_real(z_um, "z_um", "give the source's depth in um")
    for name, v in (("x_um", x_um), ("y_um", y_um), ("z_um", z_um)):
        if not np.isfinite(v):
            raise InputError(f"{name} = {v} must be finite")
    if sampling is None:
        sampling = choose_sampling(optics)
    p = optics.lenslet_pitch_specimen_um
    if centre_lenslet is None:
        kl = (int(np.round(y_um / p)), int(np.round(x_um / p)))
    else:
        kl = (int(centre_lenslet[0]), int(centre_lenslet[1]))
    dy, dx = y_um - kl[0] * p, x_um - kl[1] * p
    if n_lenslets is None:
        extra = int(math.ceil(max(abs(dx), abs(dy)) / p))
        n_lenslets = 2 * (crop_radius_lenslets(optics, z_um, sampling) + extra) + 1
    if n_lenslets < 1 or n_lenslets % 2 == 0:
        raise InputError(f"n_lenslets = {n_lenslets} must be a positive odd integer")
    z_model = float(model_depth_um(optics, z_um))
    prop = Propagator(optics, sampling)
    side = prop.window(n_lenslets)
    if side > MAX_GRID_SAMPLES:
        off = optics.native_plane_offset_um
        zs = f"z - {off:g}" if off else "z"
        raise InputError(
            f"a {side} x {side} simulation grid is too large (|{zs}| = {abs(z_model):g} um needs "
            f"{n_lenslets} lenslets); the model covers |{zs}| <= {max_depth_um(optics):.0f} um"
        )
    binf = binning_factor(sampling, level)
    radial = pupil_is_radial(optics)
    if path not in ("auto", "radial", "pupil"):
        raise InputError(f"path = {path!r} must be 'auto', 'radial' or 'pupil'")
    if path == "radial" and not radial:
        raise InputError(
            "path = 'radial' needs a rotationally symmetric pupil (Zernike m = 0 terms only); "
            "use path = 'auto' or 'pupil'"
        )
    if path == "pupil" or not radial:
        inten = prop.sensor_intensity_pupil(z_model, dx, dy, n_lenslets, obliquity)
        return bin_samples(inten, binf), kl
    half = side / sampling.samples_per_lenslet / 2.0  # lenslets
    r_max = math.sqrt(2.0) * half * p + abs(dx) + abs(dy) + 1.0
    order = max(sampling.theta_order, gauss_legendre_order(optics, z_model, r_max))
    engine = DebyeEngine(optics, order, r_max, sampling.radial_step_um, obliquity)
    r, u = engine.profile(z_model)
    inten = prop.sensor_intensity(r, u, dx, dy, n_lenslets)
    return bin_samples(inten, binf), kl
