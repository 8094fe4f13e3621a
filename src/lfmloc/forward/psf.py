"""Wave-optics light-field point-spread function (Broxton et al. 2013; Song et al. 2020, suppl. A).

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
radians RMS, ``rho = sin t / sin a``, ``phi`` the azimuth in the image frame)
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

import dataclasses
import functools
import math
import numbers
import threading
from dataclasses import dataclass

import numpy as np
import scipy.fft
from scipy.interpolate import CubicSpline
from scipy.special import j0, roots_legendre

from .. import cache as _cache
from ..errors import InputError
from ..optics import Microscope

__all__ = [
    "Sampling",
    "choose_sampling",
    "gauss_legendre_order",
    "debye_profile",
    "footprint_radius_lenslets",
    "point_pattern",
    "PatternStack",
    "pattern_stack",
    "PatternComputer",
    "lattice_offsets_um",
    "ball_weights",
    "ball_slice_weights",
    "render_weights",
    "ball_pattern",
    "PSF_FIELDS",
    "optics_key",
    "unique_offset_pairs",
    "max_depth_um",
    "check_depths_in_model",
    "noll_to_nm",
    "zernike",
    "pupil_phase_rad",
    "pupil_is_radial",
    "transverse_aberration_um",
    "stored_offset_pairs",
]

_CACHE_VERSION = 2
#: Samples per side of the largest propagation grid (0.6 GB per complex128 copy); it sets
#: the largest depth the model computes (:func:`max_depth_um`).
_MAX_GRID = 6144

#: Threads of each FFT (-1: all cores); while a build's threads run, their share of the
#: cores (:mod:`lfmloc.parallel`).
FFT_WORKERS = -1
#: The most memory one pattern stack may take (bytes).
MAX_STACK_BYTES = 8e9
#: The largest ball the source lattices are made for (um).
MAX_BALL_RADIUS_UM = 50.0
#: Microscope fields that the light-field patterns depend on (the cache key).
PSF_FIELDS = (
    "magnification",
    "numerical_aperture",
    "medium_index",
    "wavelength_um",
    "lenslet_pitch_um",
    "lenslet_focal_length_um",
    "lenslet_shape",
    "zernike_rad",
    "native_plane_offset_um",
)


# ----------------------------------------------------------------------------- pupil aberrations
@functools.lru_cache(maxsize=1024)
def noll_to_nm(noll: int) -> tuple[int, int]:
    """Radial order ``n`` and signed azimuthal frequency ``m`` of Noll index ``noll``.

    ``m > 0`` is the ``cos(m phi)`` term (even Noll indices), ``m < 0`` the
    ``sin(|m| phi)`` term (odd ones), ``m = 0`` rotationally symmetric (Noll
    1, 4, 11, 22, 37, ...). Noll (1976), J. Opt. Soc. Am. 66:207.

    >>> [noll_to_nm(j) for j in (1, 2, 3, 4, 5, 6, 11)]
    [(0, 0), (1, 1), (1, -1), (2, 0), (2, -2), (2, 2), (4, 0)]
    """
    if isinstance(noll, bool) or int(noll) != noll or noll < 1:
        raise InputError(f"Noll index {noll!r} must be an integer >= 1")
    j = int(noll)
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    k = j - n * (n + 1) // 2 - 1  # position inside the radial order, from 0
    m_abs = 2 * ((k + 1) // 2) if n % 2 == 0 else 2 * (k // 2) + 1
    if m_abs == 0:
        return n, 0
    return (n, m_abs) if j % 2 == 0 else (n, -m_abs)


@functools.lru_cache(maxsize=1024)
def _radial_coefficients(n: int, m_abs: int) -> tuple[tuple[int, float], ...]:
    """``(power, coefficient)`` of the Zernike radial polynomial ``R_n^m(rho)``."""
    f = math.factorial
    return tuple(
        (
            n - 2 * k,
            (-1) ** k * f(n - k) / (f(k) * f((n + m_abs) // 2 - k) * f((n - m_abs) // 2 - k)),
        )
        for k in range((n - m_abs) // 2 + 1)
    )


def _radial(n: int, m_abs: int, rho: np.ndarray, derivative: bool = False) -> np.ndarray:
    out = np.zeros_like(rho)
    for power, c in _radial_coefficients(n, m_abs):
        if derivative:
            if power > 0:
                out += c * power * rho ** (power - 1)
        else:
            out += c * rho**power
    return out


def zernike(noll: int, rho_unit: np.ndarray, phi_rad: np.ndarray | None = None) -> np.ndarray:
    """Noll-normalised Zernike polynomial ``Z_noll(rho, phi)`` (unit RMS over the unit disc).

    Parameters
    ----------
    noll : int
        Noll index (>= 1).
    rho_unit : array
        Normalised pupil radius (0 at the centre, 1 at the rim).
    phi_rad : array, optional
        Pupil azimuth (radians), broadcast against ``rho_unit``; needed for
        terms with ``m != 0``.

    Returns
    -------
    ndarray, float64
        ``sqrt(n + 1) R_n^0`` for ``m = 0``, ``sqrt(2 (n + 1)) R_n^|m| cos(m phi)``
        (``m > 0``) or ``... sin(|m| phi)`` (``m < 0``).
    """
    n, m = noll_to_nm(noll)
    rho = np.asarray(rho_unit, dtype=float)
    r = _radial(n, abs(m), rho)
    if m == 0:
        out = math.sqrt(n + 1.0) * r
        return out if phi_rad is None else np.broadcast_to(out, np.broadcast(rho, phi_rad).shape)
    if phi_rad is None:
        raise InputError(f"Zernike term {noll} is not rotationally symmetric: give phi_rad")
    phi = np.asarray(phi_rad, dtype=float)
    ang = np.cos(m * phi) if m > 0 else np.sin(-m * phi)
    return math.sqrt(2.0 * (n + 1)) * r * ang


def _terms(optics: Microscope) -> tuple[tuple[int, float], ...]:
    """The Zernike terms that change the patterns (piston and zero coefficients dropped)."""
    return tuple((j, c) for j, c in optics.zernike_rad if j > 1 and c != 0.0)


def pupil_is_radial(optics: Microscope) -> bool:
    """True when every aberration term is rotationally symmetric (``m = 0``), so the
    native-plane field is radial and the fast 1-D Debye path applies."""
    return all(noll_to_nm(j)[1] == 0 for j, _ in _terms(optics))


def pupil_phase_rad(
    optics: Microscope,
    rho_unit: np.ndarray,
    phi_rad: np.ndarray | None = None,
    *,
    radial_only: bool = False,
) -> np.ndarray:
    """The pupil phase ``W(rho, phi) = sum_j c_j Z_j(rho, phi)`` of the optics (radians).

    ``rho = sin(theta) / sin(alpha)``; ``phi`` the azimuth in the image frame
    (see :class:`lfmloc.optics.Microscope`). ``radial_only`` keeps the
    ``m = 0`` terms only (then ``phi_rad`` is not needed).
    """
    rho = np.asarray(rho_unit, dtype=float)
    out = np.zeros(np.broadcast(rho, rho if phi_rad is None else phi_rad).shape)
    for j, c in _terms(optics):
        if radial_only and noll_to_nm(j)[1] != 0:
            continue
        out = out + c * zernike(j, rho, phi_rad)
    return out


@functools.lru_cache(maxsize=64)
def _transverse_aberration(terms: tuple[tuple[int, float], ...], k_na: float) -> float:
    if not terms:
        return 0.0
    rho = np.linspace(0.0, 1.0, 257)[1:, None]
    phi = np.linspace(0.0, 2 * math.pi, 256, endpoint=False)[None, :]
    d_rho = np.zeros((rho.size, phi.size))
    d_phi = np.zeros_like(d_rho)
    for j, c in terms:
        n, m = noll_to_nm(j)
        norm = math.sqrt(n + 1.0) if m == 0 else math.sqrt(2.0 * (n + 1))
        if m == 0:
            d_rho += c * norm * _radial(n, 0, rho, derivative=True)
            continue
        ang = np.cos(m * phi) if m > 0 else np.sin(-m * phi)
        dang = -m * np.sin(m * phi) if m > 0 else -m * np.cos(-m * phi)
        d_rho += c * norm * _radial(n, abs(m), rho, derivative=True) * ang
        d_phi += c * norm * _radial(n, abs(m), rho) / rho * dang
    return float(np.sqrt(d_rho**2 + d_phi**2).max()) / k_na


def transverse_aberration_um(optics: Microscope) -> float:
    """Largest transverse ray aberration at the specimen, ``max |grad_rho W| / (k0 NA)`` (um).

    How far the aberrations move light from its ideal place in the native
    object plane (stationary phase of the pupil integral); the pattern
    windows grow by it. 0 for ideal optics; tilt ``c_2`` moves the whole
    pattern by ``2 c_2 / (k0 NA)``.
    """
    k_na = 2 * math.pi / optics.wavelength_um * optics.numerical_aperture
    return _transverse_aberration(_terms(optics), k_na)


@functools.lru_cache(maxsize=64)
def _radial_phase_variation(terms: tuple[tuple[int, float], ...]) -> float:
    radial = tuple((j, c) for j, c in terms if noll_to_nm(j)[1] == 0)
    if not radial:
        return 0.0
    rho = np.linspace(0.0, 1.0, 4097)
    w = sum(c * zernike(j, rho) for j, c in radial)
    return float(np.abs(np.diff(w)).sum())


def _model_depth(optics: Microscope, z_um: float | np.ndarray) -> float | np.ndarray:
    """Distance from the instrument's true native plane of a source at reported depth ``z``."""
    off = optics.native_plane_offset_um
    return z_um - off if off else z_um


# ----------------------------------------------------------------------------- sampling
@dataclass(frozen=True)
class Sampling:
    """How the wave-optics model is discretised.

    Parameters
    ----------
    pixels_per_lenslet : int
        Pixels per lenslet on the lenslet-aligned output grid (odd).
    oversampling : int
        Simulation samples per output pixel along each axis (odd for an
        on-centre sample; even values are allowed for convergence checks).
    theta_order : int
        Order of the Gauss-Legendre rule over the aperture angle.
    radial_step_um : float
        Spacing of the radial Debye profile at the specimen (um); the profile
        is interpolated with a cubic spline.
    margin_lenslets : int
        Lenslets kept around the geometric footprint (diffraction, spill of
        light into neighbouring micro-images).
    pad_lenslets : int
        Lenslets of padding around the cropped area for the FFT propagation.
    """

    pixels_per_lenslet: int
    oversampling: int
    theta_order: int
    radial_step_um: float = 0.025
    margin_lenslets: int = 1
    pad_lenslets: int = 1

    def __post_init__(self) -> None:
        for name in (
            "pixels_per_lenslet",
            "oversampling",
            "theta_order",
            "margin_lenslets",
            "pad_lenslets",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise InputError(f"{name} = {v!r} must be an integer")
        if self.pixels_per_lenslet < 3 or self.pixels_per_lenslet % 2 == 0:
            raise InputError(
                f"pixels_per_lenslet = {self.pixels_per_lenslet} must be an odd integer >= 3"
            )
        if self.oversampling < 1:
            raise InputError(f"oversampling = {self.oversampling} must be >= 1")
        if self.theta_order < 8:
            raise InputError(f"theta_order = {self.theta_order} must be >= 8")
        if not self.radial_step_um > 0:
            raise InputError(f"radial_step_um = {self.radial_step_um} must be > 0")
        if self.margin_lenslets < 0 or self.pad_lenslets < 0:
            raise InputError("margin_lenslets and pad_lenslets must be >= 0")

    @property
    def samples_per_lenslet(self) -> int:
        """Simulation samples across one lenslet."""
        return self.pixels_per_lenslet * self.oversampling

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _max_field_frequency(optics: Microscope) -> float:
    """Highest spatial frequency (cycles/um, image side) of the field behind a lenslet."""
    wl = optics.wavelength_um
    f_field = optics.image_side_na / wl
    f_lens = (optics.lenslet_pitch_um / 2.0) / (wl * optics.lenslet_focal_length_um)
    return f_field + f_lens


def gauss_legendre_order(optics: Microscope, max_depth_um: float, max_radius_um: float) -> int:
    """Gauss-Legendre order that resolves the Debye integrand up to ``|z|``, ``r``.

    The integrand's phase runs through ``k0 n |z| (1 - cos a)`` radians, the
    Bessel factor through ``k0 NA r`` and a rotationally symmetric pupil
    phase ``W(rho)`` through its total variation over the pupil; the rule
    takes about 0.6 nodes per radian of the sum plus 48, which the test
    suite checks against adaptive quadrature to 1e-6 relative (and that a
    quarter of it fails). ``max_depth_um`` is the distance from the true
    native plane (the model depth).
    """
    k0 = 2 * math.pi / optics.wavelength_um
    alpha = optics.aperture_half_angle_rad
    phase = k0 * (
        optics.medium_index * abs(max_depth_um) * (1 - math.cos(alpha))
        + optics.numerical_aperture * max_radius_um
    )
    variation = _radial_phase_variation(_terms(optics))
    if variation:
        phase += variation
    return int(math.ceil(0.6 * phase + 48))


def footprint_radius_lenslets(optics: Microscope, z_um: float | np.ndarray) -> np.ndarray:
    """Geometric radius of a point source's light on the lenslet array, in lenslets.

    ``|z| tan(alpha) / (d / M)``: the cone of half-angle ``alpha`` cut by the
    native object plane, imaged onto the lenslets. ``z_um`` is the distance
    from the instrument's true native plane (``z - native_plane_offset_um``
    for a reported depth); aberrations are not included
    (:func:`transverse_aberration_um` adds to it).
    """
    return (
        np.abs(z_um) * math.tan(optics.aperture_half_angle_rad) / optics.lenslet_pitch_specimen_um
    )


def _crop_radius_model(optics: Microscope, z_model_um: float, sampling: Sampling) -> int:
    """Half-width (lenslets) of the window of a source ``z_model_um`` from the true native plane:
    the cone's footprint, half a lenslet, three Airy radii, the aberrations' spread, a margin."""
    airy = 3.0 * optics.wavelength_um / optics.numerical_aperture / optics.lenslet_pitch_specimen_um
    r = float(footprint_radius_lenslets(optics, z_model_um)) + 0.5 + airy
    spread = transverse_aberration_um(optics)
    if spread:
        r += spread / optics.lenslet_pitch_specimen_um
    return int(math.ceil(r)) + sampling.margin_lenslets


def _crop_radius_lenslets(optics: Microscope, z_um: float, sampling: Sampling) -> int:
    """:func:`_crop_radius_model` for a reported depth ``z_um``."""
    return _crop_radius_model(optics, float(_model_depth(optics, z_um)), sampling)


def max_depth_um(optics: Microscope, sampling: Sampling | None = None) -> float:
    """The largest ``|z|`` (um) whose light-field pattern this model computes.

    A pattern's propagation grid grows with the light's footprint, ``|z|
    tan(alpha)`` (plus the aberrations' spread, :func:`transverse_aberration_um`);
    it is limited to ``_MAX_GRID`` samples per side (about 210 um for the
    paper's optics, 660 um for 22x / NA 0.5). Depths beyond it are refused
    before any memory is allocated. ``|z|`` is measured from the instrument's
    true native plane: reported depths ``z`` must satisfy
    ``|z - native_plane_offset_um| <= max_depth_um``.

    >>> from lfmloc.optics import Microscope
    >>> round(max_depth_um(Microscope.preset("song2020")))
    211
    """
    sampling = choose_sampling(optics) if sampling is None else sampling
    n_lens = _MAX_GRID // sampling.samples_per_lenslet - 2 * sampling.pad_lenslets
    airy = 3.0 * optics.wavelength_um / optics.numerical_aperture / optics.lenslet_pitch_specimen_um
    # the crop radius, less a lenslet for an off-centre source (point_pattern's ``extra``)
    reach = (n_lens - 1) // 2 - 1 - sampling.margin_lenslets - 1.0 - 0.5 - airy
    spread = transverse_aberration_um(optics)
    if spread:
        reach -= spread / optics.lenslet_pitch_specimen_um
    return max(reach, 0.0) * optics.lenslet_pitch_specimen_um / math.tan(
        optics.aperture_half_angle_rad
    )


def check_depths_in_model(optics: Microscope, depths_um, what: str = "depths") -> None:
    """Refuse reported depths farther than :func:`max_depth_um` from the true native
    plane (``|z - native_plane_offset_um|``), in one line."""
    z = np.abs(np.asarray(_model_depth(optics, np.asarray(depths_um, dtype=float))))
    if z.size and (not np.all(np.isfinite(z)) or z.max() > max_depth_um(optics)):
        off = optics.native_plane_offset_um
        where = f"the true native plane (z = {off:g} um)" if off else "the native plane"
        raise InputError(
            f"{what} reach {z.max():g} um from {where}; the wave-optics model of these "
            f"optics covers |z{f' - {off:g}' if off else ''}| <= {max_depth_um(optics):.0f} um"
        )


def choose_sampling(
    optics: Microscope,
    max_depth_um: float = 120.0,
    *,
    pixels_per_lenslet: int | None = None,
    oversampling: int | None = None,
    theta_order: int | None = None,
    radial_step_um: float = 0.025,
    margin_lenslets: int = 1,
    pad_lenslets: int = 1,
) -> Sampling:
    """Choose the discretisation from the optics; any part can be overridden.

    The oversampling is the smallest odd factor for which the simulation grid
    samples the field behind a lenslet at Nyquist: its highest frequency is
    the objective's image-side band ``NA / (M lambda)`` plus the lenslet
    phase's local frequency at the lenslet edge ``d / (2 lambda f_ML)``
    (3 for the paper's optics; aberrations do not widen that band, they
    move light inside it). The Gauss-Legendre order is chosen for the
    largest depth and radius the patterns reach up to reported depths
    ``+-max_depth_um`` (so up to ``max_depth_um + |native_plane_offset_um|``
    from the true native plane), and for the radial pupil phase.
    """
    n_px = optics.rectified_pixels_per_lenslet if pixels_per_lenslet is None else pixels_per_lenslet
    if oversampling is None:
        need = optics.lenslet_pitch_um * 2.0 * _max_field_frequency(optics) / n_px
        oversampling = int(math.ceil(need - 1e-9))
        if oversampling % 2 == 0:
            oversampling += 1
    provisional = Sampling(n_px, oversampling, 64, radial_step_um, margin_lenslets, pad_lenslets)
    if theta_order is None:
        z_far = abs(max_depth_um) + abs(optics.native_plane_offset_um)
        rl = _crop_radius_model(optics, z_far, provisional) + pad_lenslets + 1
        r_max = math.sqrt(2.0) * rl * optics.lenslet_pitch_specimen_um + 2.0
        theta_order = gauss_legendre_order(optics, z_far, r_max)
    return Sampling(n_px, oversampling, theta_order, radial_step_um, margin_lenslets, pad_lenslets)


def fft_length(n: int) -> int:
    """The smallest length ``>= n`` of ``n``'s parity whose prime factors are all 2, 3, 5, 7
    or 11 (the radices pocketfft is fastest on).

    The propagation grids are whole lenslets of an odd number of samples
    (57 for the paper's optics), so their lengths carry the factor 19 and
    often a large prime (2337 = 3 x 19 x 41); an FFT of the next such length
    (2401 = 7 ** 4) takes about 0.6 of the time. The same parity keeps a
    sample on the grid's centre (or keeps it off, for even lengths), so the
    grid's samples stay where they were and the grid only grows by whole
    samples on each side.

    >>> fft_length(2337), fft_length(1083), fft_length(1024)
    (2401, 1089, 1024)
    """
    m = int(n)
    if m < 1:
        raise ValueError("n must be >= 1")
    while True:
        k = m
        for f in (2, 3, 5, 7, 11):
            while k % f == 0:
                k //= f
        if k == 1:
            return m
        m += 2


# ----------------------------------------------------------------------------- Debye field
def _theta_rule(optics: Microscope, order: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = roots_legendre(order)
    alpha = optics.aperture_half_angle_rad
    theta = 0.5 * alpha * (x + 1.0)
    return theta, 0.5 * alpha * w


def _apodisation(theta: np.ndarray, obliquity: bool) -> np.ndarray:
    """Pupil amplitude: ``sqrt(cos t)`` (sine condition); times ``(1 + cos t) / 2`` with
    ``obliquity`` (the Broxton / pyolaf convention, for comparison only)."""
    a = np.sqrt(np.cos(theta))
    return a * (1.0 + np.cos(theta)) / 2.0 if obliquity else a


def _debye_norm(optics: Microscope) -> float:
    return math.sqrt(math.pi) * optics.medium_index / optics.wavelength_um


def _radial_pupil_factor(optics: Microscope, theta: np.ndarray) -> np.ndarray | None:
    """``exp(i W(rho))`` at the quadrature angles, or None for ideal optics (no work, and
    bitwise the ideal weights); refuses optics whose field is not radial."""
    if not pupil_is_radial(optics):
        bad = ", ".join(str(j) for j, _ in _terms(optics) if noll_to_nm(j)[1] != 0)
        raise InputError(
            f"the pupil phase has terms that are not rotationally symmetric (Noll {bad}): the "
            "native-plane field is not radial; use point_pattern or pattern_stack (2-D pupil path)"
        )
    if not _terms(optics):
        return None
    rho = np.sin(theta) / math.sin(optics.aperture_half_angle_rad)
    return np.exp(1j * pupil_phase_rad(optics, rho, radial_only=True))


class _DebyeEngine:
    """Radial Debye profiles for many depths from one shared Bessel matrix."""

    def __init__(
        self,
        optics: Microscope,
        order: int,
        r_max_um: float,
        step_um: float,
        obliquity: bool = False,
    ) -> None:
        self.optics = optics
        theta, w = _theta_rule(optics, order)
        k0 = 2 * math.pi / optics.wavelength_um
        n = optics.medium_index
        self.order = order
        self.radii = np.arange(0.0, r_max_um + 4 * step_um, step_um)
        self._phase_coef = -k0 * n * (1.0 - np.cos(theta))
        self._weights = w * _apodisation(theta, obliquity) * np.sin(theta) * _debye_norm(optics)
        aberration = _radial_pupil_factor(optics, theta)
        if aberration is not None:
            self._weights = self._weights * aberration
        self._bessel = j0(np.outer(self.radii, k0 * n * np.sin(theta)))

    def profile(self, z_um: float, r_max_um: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Radii (um) and field at model depth ``z_um`` (from the true native plane)."""
        n_r = len(self.radii)
        if r_max_um is not None:
            n_r = min(n_r, int(np.searchsorted(self.radii, r_max_um)) + 4)
        vec = self._weights * np.exp(1j * self._phase_coef * z_um)
        b = self._bessel[:n_r]  # real: two real products, not a complex copy of the matrix
        return self.radii[:n_r], (b @ vec.real) + 1j * (b @ vec.imag)


def debye_profile(
    optics: Microscope,
    z_um: float | np.ndarray,
    r_um: np.ndarray,
    order: int | None = None,
    *,
    obliquity: bool = False,
) -> np.ndarray:
    """Debye field ``U(r, z)`` at the native object plane (1 / um, complex).

    Includes the rotationally symmetric (``m = 0``) part of the optics' pupil
    phase, ``exp(i W(rho))`` in the integrand; optics with other terms have no
    radial field and are refused.

    Parameters
    ----------
    optics : Microscope
    z_um : float or array of shape (n_z,)
        Source depth(s), reported frame (um, > 0 deeper): the field is that of a
        source ``z - native_plane_offset_um`` from the true native plane.
    r_um : array of shape (n_r,)
        Lateral distances from the source (um, specimen side).
    order : int, optional
        Gauss-Legendre order; by default :func:`gauss_legendre_order` for the
        largest ``|z|`` and ``r``.
    obliquity : bool
        Multiply the integrand by ``(1 + cos t) / 2`` as Broxton et al. and
        pyolaf do (for comparisons; the energy is then no longer normalised).

    Returns
    -------
    ndarray, complex128, shape (n_z, n_r) (or (n_r,) for scalar ``z_um``)
        Normalised so that ``int |U|^2 dA = (1 - cos alpha) / 2``.

    Examples
    --------
    >>> import numpy as np
    >>> from lfmloc.optics import Microscope
    >>> from lfmloc.forward.psf import debye_profile
    >>> scope = Microscope.preset("song2020")
    >>> u = debye_profile(scope, 0.0, np.array([0.0, 0.3]))
    >>> bool(abs(u[1]) < abs(u[0]))
    True
    """
    z = np.atleast_1d(np.asarray(_model_depth(optics, np.asarray(z_um, dtype=float))))
    r = np.asarray(r_um, dtype=float)
    if order is None:
        order = gauss_legendre_order(optics, float(np.max(np.abs(z))), float(np.max(r, initial=0)))
    theta, w = _theta_rule(optics, order)
    k0 = 2 * math.pi / optics.wavelength_um
    n = optics.medium_index
    weights = w * _apodisation(theta, obliquity) * np.sin(theta) * _debye_norm(optics)
    aberration = _radial_pupil_factor(optics, theta)
    if aberration is not None:
        weights = weights * aberration
    bessel = j0(np.outer(r.ravel(), k0 * n * np.sin(theta)))
    phase = np.exp(-1j * k0 * n * np.outer(z, 1.0 - np.cos(theta)))
    out = (phase * weights) @ bessel.T
    out = out.reshape((len(z),) + r.shape)
    return out[0] if np.ndim(z_um) == 0 else out


# ----------------------------------------------------------------------------- propagation
class _Propagator:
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
        return fast if fast <= _MAX_GRID else n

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
            full[:h, :] = full[: h : -1, :]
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
        return scipy.fft.ifft2(moved, workers=FFT_WORKERS, overwrite_x=True)[c:n - c, c:n - c]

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
        spec = scipy.fft.fft2(field, workers=FFT_WORKERS, overwrite_x=True)
        spec *= tf
        out = scipy.fft.ifft2(spec, workers=FFT_WORKERS, overwrite_x=True)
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
            amp = weight * _apodisation(np.arcsin(sin_t), obliquity) / cos_t
            if _terms(o):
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
        field = scipy.fft.ifft2(full, workers=FFT_WORKERS, overwrite_x=True)
        # 2 pi C / (M (k0 n)^2 delta^2): the sum's d^2 kappa = (2 pi / (n delta))^2 and
        # ifft2's 1 / n^2; 1 / M from the specimen to the native image plane
        field *= 2 * math.pi * _debye_norm(o) / (o.magnification * kn**2 * delta**2)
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


def _bin(image: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return image
    h, w = image.shape
    return image.reshape(h // factor, factor, w // factor, factor).sum(axis=(1, 3))


# ----------------------------------------------------------------------------- public patterns
def _levels(sampling: Sampling, level: str) -> int:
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
        n_lenslets = 2 * (_crop_radius_lenslets(optics, z_um, sampling) + extra) + 1
    if n_lenslets < 1 or n_lenslets % 2 == 0:
        raise InputError(f"n_lenslets = {n_lenslets} must be a positive odd integer")
    z_model = float(_model_depth(optics, z_um))
    prop = _Propagator(optics, sampling)
    side = prop.window(n_lenslets)
    if side > _MAX_GRID:
        off = optics.native_plane_offset_um
        zs = f"z - {off:g}" if off else "z"
        raise InputError(
            f"a {side} x {side} simulation grid is too large (|{zs}| = {abs(z_model):g} um needs "
            f"{n_lenslets} lenslets); the model covers |{zs}| <= {max_depth_um(optics):.0f} um"
        )
    binf = _levels(sampling, level)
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
        return _bin(inten, binf), kl
    half = side / sampling.samples_per_lenslet / 2.0  # lenslets
    r_max = math.sqrt(2.0) * half * p + abs(dx) + abs(dy) + 1.0
    order = max(sampling.theta_order, gauss_legendre_order(optics, z_model, r_max))
    engine = _DebyeEngine(optics, order, r_max, sampling.radial_step_um, obliquity)
    r, u = engine.profile(z_model)
    inten = prop.sensor_intensity(r, u, dx, dy, n_lenslets)
    return _bin(inten, binf), kl


def lattice_offsets_um(optics: Microscope, n_offsets: int) -> np.ndarray:
    """Sub-lenslet source offsets (um at the specimen), ``n_offsets`` evenly inside a lenslet.

    Symmetric about the lenslet centre: ``(a - (n - 1) / 2) p / n`` for
    ``a = 0 .. n - 1`` (for 5: -2, -1, 0, 1, 2 um with the paper's optics).
    """
    if n_offsets < 1:
        raise InputError(f"n_offsets = {n_offsets} must be >= 1")
    p = optics.lenslet_pitch_specimen_um
    return (np.arange(n_offsets) - (n_offsets - 1) / 2.0) * p / n_offsets


@dataclass(eq=False)
class PatternStack:
    """Patterns of point sources over depths and sub-lenslet offsets.

    ``pattern(m, a, b)`` is the pattern of a source at depth ``depths_um[m]``,
    ``y = offsets_um[a]``, ``x = offsets_um[b]`` from the centre of the middle
    lenslet of its window (``2 radius_lenslets[m] + 1`` lenslets square).
    For a rotationally symmetric pupil only the patterns not related by the
    square lenslet's mirror and diagonal symmetries are stored
    (:func:`unique_offset_pairs`); the others are views (flips, transposes).
    With other aberrations (Zernike ``m != 0``) those symmetries do not hold
    and every offset is stored, ``unique[m][a * n + b]``
    (:func:`stored_offset_pairs`); the layout is told by the number stored.

    Raises
    ------
    InputError
        When the optics' pupil is not rotationally symmetric but only the
        symmetric offsets are stored (views of them would be wrong).
    """

    optics: Microscope
    sampling: Sampling
    level: str
    depths_um: np.ndarray
    offsets_um: np.ndarray
    radius_lenslets: np.ndarray
    unique: list[np.ndarray]  # per depth: (n_unique, H, W) float32

    def __post_init__(self) -> None:
        n = len(self.offsets_um)
        if n > 1 and not pupil_is_radial(self.optics):
            if any(len(u) != n * n for u in self.unique):
                raise InputError(
                    "this pattern stack stores only the mirror-symmetric sub-lenslet offsets, "
                    "but the optics' aberrations are not rotationally symmetric; compute every "
                    "offset (psf.stored_offset_pairs)"
                )

    @property
    def samples_per_lenslet(self) -> int:
        return self.sampling.pixels_per_lenslet * (
            1 if self.level == "pixel" else self.sampling.oversampling
        )

    def pattern(self, m: int, a: int, b: int) -> np.ndarray:
        """Pattern for depth index ``m``, row-offset index ``a``, column-offset index ``b``."""
        n = len(self.offsets_um)
        if not (0 <= m < len(self.unique) and 0 <= a < n and 0 <= b < n):
            raise InputError(
                f"pattern index (m={m}, a={a}, b={b}) out of range: {len(self.unique)} depths, "
                f"{n} offsets"
            )
        if n > 1 and len(self.unique[m]) == n * n:  # every offset stored
            return self.unique[m][a * n + b]
        c = (n - 1) / 2.0
        ua, ub = abs(a - c), abs(b - c)
        swap = ua > ub
        if swap:
            ua, ub = ub, ua
        idx = _unique_index(n)[(ua, ub)]
        arr = self.unique[m][idx]
        if swap:
            arr = arr.T
        if a < c:
            arr = arr[::-1, :]
        if b < c:
            arr = arr[:, ::-1]
        return arr

    def depth_index(self, z_um: float) -> int:
        m = int(np.argmin(np.abs(self.depths_um - z_um)))
        if abs(self.depths_um[m] - z_um) > 1e-6:
            raise InputError(f"depth {z_um} um is not in this pattern stack")
        return m

    @property
    def nbytes(self) -> int:
        return int(sum(u.nbytes for u in self.unique))


def unique_offset_pairs(n: int) -> list[tuple[float, float]]:
    """Offset index pairs ``(|a - c|, |b - c|)`` with ``|a - c| <= |b - c|`` (``c = (n - 1) / 2``):
    the patterns not related by the square lenslet's mirror and diagonal symmetries."""
    c = (n - 1) / 2.0
    vals = sorted({abs(a - c) for a in range(n)})
    return [(u, v) for i, u in enumerate(vals) for v in vals[i:]]


def stored_offset_pairs(optics: Microscope, n: int) -> list[tuple[float, float]]:
    """The offset pairs ``(a - c, b - c)`` (row, column, in offset steps from the lenslet
    centre) whose patterns a :class:`PatternStack` of these optics stores, in order.

    :func:`unique_offset_pairs` for a rotationally symmetric pupil; every pair
    (``a`` major) when an aberration breaks the square lenslet's symmetries.
    """
    if pupil_is_radial(optics):
        return unique_offset_pairs(n)
    c = (n - 1) / 2.0
    return [(a - c, b - c) for a in range(n) for b in range(n)]


@functools.lru_cache(maxsize=16)
def _unique_index(n: int) -> dict[tuple[float, float], int]:
    return {p: i for i, p in enumerate(unique_offset_pairs(n))}


# ----------------------------------------------------------------------------- cache
def optics_key(optics: Microscope) -> dict:
    """The optics fields the patterns depend on (:data:`PSF_FIELDS`), for cache keys and
    for checking that a dictionary or pattern stack belongs to an instrument."""
    return {f: getattr(optics, f) for f in PSF_FIELDS}


def _depth_key(optics: Microscope, sampling: Sampling, level: str, n_offsets: int, z: float) -> str:
    return _cache.entry_key(
        {
            "version": _CACHE_VERSION,
            "code": _cache.source_digest("forward/psf.py"),
            "optics": optics_key(optics),
            "sampling": sampling.to_dict(),
            "level": level,
            "n_offsets": n_offsets,
            "z_um": round(float(z), 6),
        }
    )


def _depth_path(optics: Microscope, sampling: Sampling, level: str, n_offsets: int, z: float):
    """Where the cache keeps one depth's patterns."""
    return _cache.cache_dir() / "psf" / f"{_depth_key(optics, sampling, level, n_offsets, z)}.npz"


def _cache_load(path, key: str, n_unique: int, side: int) -> np.ndarray | None:
    arr = _cache.load_array(path, key)
    if (
        arr is None
        or arr.dtype != np.float32
        or arr.shape != (n_unique, side, side)
        or not np.all(np.isfinite(arr))
        or arr.min() < 0
    ):
        return None
    return arr


class PatternComputer:
    """Computes and caches pattern stacks for one optics and sampling.

    Holds the shared Bessel matrix and the propagation grids, so that calling
    :meth:`stack` for several depth ranges (for instance streaming over
    depths) costs no more than one call for all of them (the grids of a
    threaded build are each thread's own and are not kept).
    """

    def __init__(self, optics: Microscope, sampling: Sampling | None = None) -> None:
        self.optics = optics
        self.sampling = choose_sampling(optics) if sampling is None else sampling
        self._engine: _DebyeEngine | None = None
        self._prop = _Propagator(optics, self.sampling, single=True)

    def _engine_for(self, z_max: float, r_max: float) -> _DebyeEngine:
        order = max(self.sampling.theta_order, gauss_legendre_order(self.optics, z_max, r_max))
        e = self._engine
        if e is None or e.order < order or e.radii[-1] < r_max:
            if e is not None:
                order = max(order, e.order)
                r_max = max(r_max, float(e.radii[-1]))
            e = _DebyeEngine(self.optics, order, r_max, self.sampling.radial_step_um)
            self._engine = e
        return e

    def stack(
        self,
        depths_um: np.ndarray,
        n_offsets: int = 5,
        *,
        level: str = "pixel",
        cache: bool = True,
        progress: bool = False,
    ) -> PatternStack:
        """See :func:`pattern_stack`."""
        optics, sampling = self.optics, self.sampling
        depths = np.asarray(depths_um, dtype=float).ravel()
        if depths.size == 0 or not np.all(np.isfinite(depths)):
            raise InputError("depths_um must be a non-empty array of finite depths (um)")
        check_depths_in_model(optics, depths, "pattern depths")
        binf = _levels(sampling, level)
        offsets = lattice_offsets_um(optics, n_offsets)
        radial = pupil_is_radial(optics)
        pairs = stored_offset_pairs(optics, n_offsets)
        q = sampling.samples_per_lenslet // binf
        radii = np.array([_crop_radius_lenslets(optics, z, sampling) for z in depths], dtype=int)
        nbytes = 4.0 * len(pairs) * float(np.sum(((2 * radii + 1) * q) ** 2.0))
        if nbytes > MAX_STACK_BYTES:
            raise InputError(
                f"patterns at {len(depths)} depths ({depths.min():g}..{depths.max():g} um) would "
                f"take {nbytes / 1e9:.0f} GB; use fewer depths or a narrower range"
            )
        p = optics.lenslet_pitch_specimen_um
        # the centred field of the shifted ones is on the wider grid
        half_all = self._prop.wide_window(2 * int(radii.max()) + 1) / sampling.samples_per_lenslet
        r_all = math.sqrt(2.0) * (half_all / 2.0 * p + p / 2.0) + 1.0
        z_all = float(np.max(np.abs(_model_depth(optics, depths))))
        unique: list[np.ndarray | None] = [None] * len(depths)
        missing = []
        for m, z in enumerate(depths):
            side = (2 * int(radii[m]) + 1) * q
            key = _depth_key(optics, sampling, level, n_offsets, float(z))
            arr = _cache_load(_depth_path(optics, sampling, level, n_offsets, float(z)), key,
                              len(pairs), side) if cache else None  # fmt: skip
            if arr is None:
                missing.append(m)
            unique[m] = arr
        engine = self._engine_for(z_all, r_all) if missing and radial else None
        # depths computed together: opposite model depths share their field when nothing
        # but defocus is complex in the pupil
        units: list[list[int]] = []
        mirror = engine is not None and not _terms(optics)
        model = {round(float(_model_depth(optics, depths[m])), 6): m for m in missing}
        paired: set[int] = set()
        for m in missing:
            if m in paired:
                continue
            zm = round(float(_model_depth(optics, depths[m])), 6)
            other = model.get(-zm) if mirror and zm != 0 else None
            if other is not None and other not in paired and radii[other] == radii[m]:
                units.append([m, other])
                paired.add(other)
            else:
                units.append([m])
            paired.add(m)
        bar = None
        if missing and progress:
            from tqdm import tqdm

            bar = tqdm(total=len(missing), desc="one-time build: point patterns", unit="depth")

        def compute(group: list[list[int]], prop: _Propagator) -> None:
            for unit in group:
                arrs = self._depths([float(depths[m]) for m in unit], int(radii[unit[0]]),
                                    n_offsets, level, cache, engine, prop)  # fmt: skip
                for m, arr in zip(unit, arrs, strict=True):
                    unique[m] = arr
                if bar is not None:
                    bar.update(len(unit))

        from .. import parallel

        workers = min(parallel.n_workers(), len(units)) if units else 1
        if workers > 1:  # each grid takes about 96 bytes a sample while it is computed
            side = self._prop.window(2 * int(radii.max()) + 1)
            workers = parallel.memory_cap(workers, 96.0 * side**2)
        try:
            if workers > 1:  # one task per unit, the costliest (largest grid) first
                local = threading.local()

                def one(unit: list[int]) -> None:
                    if not hasattr(local, "prop"):  # each thread its own grids
                        local.prop = _Propagator(optics, sampling, single=True)
                    compute([unit], local.prop)

                order = sorted(units, key=lambda u: -(len(u) * int(radii[u[0]])))
                parallel.run(one, [(u,) for u in order], workers)
            elif units:
                compute(units, self._prop)
        finally:
            if bar is not None:
                bar.close()
        return PatternStack(optics, sampling, level, depths, offsets, radii, unique)  # type: ignore

    def _depths(self, zs: list[float], radius: int, n_offsets: int, level: str, cache: bool,
                engine: _DebyeEngine | None, prop: _Propagator) -> list[np.ndarray]:  # fmt: skip
        """The patterns (every stored offset pair) at one depth, or at two whose model depths
        are opposite on an aberration-free instrument; computed and cached.

        At opposite depths the Debye field is the complex conjugate
        (``exp(-i k n z (1 - cos t))`` the only complex factor), so the
        native-plane field is evaluated once for both; the light fields differ,
        as the lenslets and their propagation to the sensor are not symmetric
        about the native plane.
        """
        optics, sampling = self.optics, self.sampling
        binf = _levels(sampling, level)
        pairs = stored_offset_pairs(optics, n_offsets)
        step = optics.lenslet_pitch_specimen_um / n_offsets
        p = optics.lenslet_pitch_specimen_um
        nl = 2 * radius + 1
        side = nl * (sampling.samples_per_lenslet // binf)
        z_model = float(_model_depth(optics, zs[0]))
        # without aberrations U(-z) = conj(U(z)): the field is computed at |z| and conjugated
        # behind the native plane, so a depth computed alone has the patterns (to the bit)
        # it has when computed with its opposite
        conj = engine is not None and not _terms(optics)
        flip = [conj and float(_model_depth(optics, z)) < 0 for z in zs]
        shift = engine is not None and any(ua or ub for ua, ub in pairs)
        if engine is not None:
            grid = prop.wide_window(nl) if shift else prop.window(nl)
            half = grid / sampling.samples_per_lenslet / 2.0  # lenslets
            r, u = engine.profile(abs(z_model) if conj else z_model,
                                  math.sqrt(2.0) * (half * p + p / 2.0) + 1.0)  # fmt: skip
        arrs = [np.empty((len(pairs), side, side), dtype=np.float32) for _ in zs]
        pixs: list[np.ndarray | None] = [None] * len(zs)
        if level == "fine" and cache:
            q_pix = sampling.pixels_per_lenslet
            pixs = [np.empty((len(pairs), nl * q_pix, nl * q_pix), dtype=np.float32) for _ in zs]
        if shift:  # the centred source's field, one lenslet wider; the others moved from it
            wide = prop.native_field(r, u, 0.0, 0.0, nl, n=prop.wide_window(nl))
            wide = wide.astype(prop.dtype)
            c = (wide.shape[0] - prop.window(nl)) // 2
            centred = wide[c:-c, c:-c].copy()
            spectrum = scipy.fft.fft2(wide, workers=FFT_WORKERS, overwrite_x=True)
        for i, (ua, ub) in enumerate(pairs):
            if engine is not None:
                if not shift:
                    field = prop.native_field(r, u, ub * step, ua * step, nl)
                elif ua or ub:
                    field = prop.shifted_field(spectrum, ub * step, ua * step, nl)
                else:
                    field = centred.copy()
                fields = [np.conj(field) if f else field for f in flip]
            else:
                fields = [prop.pupil_field(z_model, ub * step, ua * step, nl)]
            for arr, pix, field in zip(arrs, pixs, fields, strict=True):
                if pix is None:
                    arr[i] = prop._to_sensor_binned(field, nl, binf)
                    continue
                inten = prop._to_sensor(field, nl)
                arr[i] = _bin(inten, binf)
                pix[i] = _bin(inten, sampling.oversampling)
        if cache:
            for z, arr, pix in zip(zs, arrs, pixs, strict=True):
                key = _depth_key(optics, sampling, level, n_offsets, z)
                _cache.save_array(_depth_path(optics, sampling, level, n_offsets, z), key, arr)
                if pix is not None:  # the pixel level comes for free: keep it too
                    pkey = _depth_key(optics, sampling, "pixel", n_offsets, z)
                    path = _depth_path(optics, sampling, "pixel", n_offsets, z)
                    _cache.save_array(path, pkey, pix)
        return arrs


def pattern_stack(
    optics: Microscope,
    depths_um: np.ndarray,
    n_offsets: int = 5,
    sampling: Sampling | None = None,
    *,
    level: str = "pixel",
    cache: bool = True,
    progress: bool = False,
) -> PatternStack:
    """Point-source patterns over depths and a grid of sub-lenslet offsets.

    The Debye profile is computed once per depth from one shared Bessel
    matrix (once for two opposite depths without aberrations: the field at
    -z is the complex conjugate of the field at z); depths are spread over
    threads (:mod:`lfmloc.parallel`, ``LFMLOC_WORKERS``); offsets related by
    the square lenslet's symmetries are computed once (for a pupil phase with
    ``m != 0`` Zernike terms every offset is computed from the 2-D pupil,
    :func:`stored_offset_pairs`); each depth is
    cropped to its geometric footprint plus the aberrations' spread. Results are cached
    on disk per depth (:func:`lfmloc.cache.cache_dir`), keyed by a hash of the optics, the
    sampling, the level and the offsets; an unreadable or mismatched entry is
    recomputed.

    Parameters
    ----------
    optics : Microscope
    depths_um : array of shape (n_z,)
        Depths relative to the nominal native object plane (um; see
        ``Microscope.native_plane_offset_um``).
    n_offsets : int
        Offsets per lateral axis inside a lenslet (:func:`lattice_offsets_um`).
    sampling : Sampling, optional
        Default :func:`choose_sampling` (the same for every depth range, so
        cached depths are shared between calls).
    level : {"pixel", "fine"}
        Integrate over output pixels, or keep the simulation grid.
    cache : bool
        Read and write the on-disk cache.
    progress : bool
        Show a progress bar.

    Returns
    -------
    PatternStack

    Examples
    --------
    >>> import numpy as np
    >>> from lfmloc.optics import Microscope
    >>> from lfmloc.forward.psf import pattern_stack
    >>> scope = Microscope.preset("song2020")
    >>> stack = pattern_stack(scope, np.array([0.0]), n_offsets=3, cache=False)
    >>> stack.pattern(0, 0, 2).shape      # 5 x 5 lenslets of 19 x 19 pixels
    (95, 95)
    """
    return PatternComputer(optics, sampling).stack(
        depths_um, n_offsets, level=level, cache=cache, progress=progress
    )


# ----------------------------------------------------------------------------- extended sources
def ball_weights(
    optics: Microscope,
    depths_um: np.ndarray,
    n_offsets: int,
    x_um: float,
    y_um: float,
    z_um: float,
    radius_um: float,
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> list[tuple[int, int, int, int, int, float]]:
    """Anti-aliased weights of a uniform ball (or ellipsoid) on a source lattice.

    The lattice has the given (uniformly spaced) depths and ``n_offsets``
    points per lenslet along x and y (:func:`lattice_offsets_um`), the
    lattice of a :class:`PatternStack`; positions are lenslet-frame um. Each
    lattice point gets the fraction of its cell inside the ball (a linear
    ramp one cell wide across the surface), so the ball's
    centroid and volume move continuously with its position and radius. A
    radius of 0 gives a point source, spread over the nearest lattice points
    by trilinear weights. ``axes`` stretches the ball into an ellipsoid with
    semi-axes ``radius_um * axes`` along the lattice's x, y (the lenslet
    grid's axes) and z.

    Returns
    -------
    list of (m, a, b, k, l, w)
        Depth index, row and column offset indices, lenslet (k, l) the
        lattice point lies in, and weight; the weights sum to 1.
    """
    raw, total = ball_weights_raw(optics, depths_um, n_offsets, x_um, y_um, z_um, radius_um, axes)
    return [(m, a, b, k, l, w / total) for (m, a, b, k, l, w) in raw]


def ball_weights_raw(
    optics: Microscope,
    depths_um: np.ndarray,
    n_offsets: int,
    x_um: float,
    y_um: float,
    z_um: float,
    radius_um: float,
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0),
    strides: np.ndarray | None = None,
) -> tuple[list[tuple[int, int, int, int, int, float]], float]:
    """:func:`ball_weights` before normalisation, and their sum.

    The raw weight of a lattice point is the fraction of its cell inside the
    ball (1 inside, a ramp across the surface), so it depends only on the
    point's position relative to the centre: balls whose centres differ by
    whole lattice steps share them, which :func:`lfmloc.localize.dictionary.source_stack`
    uses to render each depth slice of a ball once for all the balls that
    contain it.

    ``strides`` (one integer per lattice depth, default 1) integrates the
    ball's slice at that depth on every ``s``-th lattice point along x and y
    only (cells ``s`` times wider, weights ``s**2``): on instruments whose
    lattice is much finer than a micrometre, far from focus where a slice's
    light field varies slowly with the source's position
    (:func:`lfmloc.localize.dictionary.ball_strides`).
    """
    if radius_um < 0 or not np.isfinite(radius_um):
        raise InputError(f"radius_um = {radius_um} must be finite and >= 0")
    if radius_um > MAX_BALL_RADIUS_UM:
        raise InputError(
            f"radius_um = {radius_um:g} um is larger than the balls lfmloc models "
            f"(<= {MAX_BALL_RADIUS_UM:g} um)"
        )
    depths = np.asarray(depths_um, dtype=float).ravel()
    if isinstance(n_offsets, bool) or int(n_offsets) != n_offsets or n_offsets < 1:
        raise InputError(f"n_offsets = {n_offsets} must be a positive integer")
    for name, v in (("x_um", x_um), ("y_um", y_um), ("z_um", z_um)):
        if not np.isfinite(v):
            raise InputError(f"{name} = {v} must be finite")
    if len(depths) == 0:
        raise InputError("the source lattice needs at least one depth")
    if len(depths) > 1:
        steps = np.diff(depths)
        if np.any(steps <= 0) or np.ptp(steps) > 1e-6 * max(abs(steps[0]), 1e-12):
            raise InputError("the lattice depths must be strictly increasing and evenly spaced")
    n = int(n_offsets)
    p = optics.lenslet_pitch_specimen_um
    h = p / n
    dz = float(depths[1] - depths[0]) if len(depths) > 1 else 1.0
    # lattice coordinates: x = (L * n + b') * h where b' in 0..n-1 maps to offsets
    c = (n - 1) / 2.0

    def lattice_range(centre: float, reach: float) -> np.ndarray:
        lo = math.floor((centre - reach) / h + c) - 1
        hi = math.ceil((centre + reach) / h + c) + 1
        return np.arange(lo, hi + 1)

    if radius_um == 0:
        gx = (x_um / h) + c
        gy = (y_um / h) + c
        if not depths[0] - 1e-9 <= z_um <= depths[-1] + 1e-9:
            raise InputError(
                f"depth {z_um} um is outside the pattern stack's depths "
                f"[{depths[0]}, {depths[-1]}] um"
            )
        mz = 0.0 if len(depths) == 1 else min((z_um - depths[0]) / dz, len(depths) - 1.0)
        ix0, iy0, iz0 = math.floor(gx), math.floor(gy), min(math.floor(mz), len(depths) - 1)
        fx, fy, fz = gx - ix0, gy - iy0, mz - iz0
        pts = []
        for ddz, wz in ((0, 1 - fz), (1, fz)):
            for ddy, wy in ((0, 1 - fy), (1, fy)):
                for ddx, wx in ((0, 1 - fx), (1, fx)):
                    w = wz * wy * wx
                    if w > 0:
                        pts.append((iz0 + ddz, iy0 + ddy, ix0 + ddx, w))
        out = [(iz, iy % n, ix % n, iy // n, ix // n, w) for iz, iy, ix, w in pts]
        return out, 1.0

    ax, ay, az = (float(a) for a in axes)
    if not all(np.isfinite(a) and 0 < a <= 10 for a in (ax, ay, az)):
        raise InputError(f"axes = {axes} must be three factors in (0, 10]")
    if strides is None:
        strides = np.ones(len(depths), dtype=int)
    elif len(strides) != len(depths) or np.any(np.asarray(strides) < 1):
        raise InputError(f"strides: one integer >= 1 per lattice depth ({len(depths)}) expected")
    width = max(h * int(np.max(strides)), dz)  # ramp width across the surface: one cell
    gx = lattice_range(x_um, radius_um * ax + width / 2)
    gy = lattice_range(y_um, radius_um * ay + width / 2)
    rz = radius_um * az
    ms = np.nonzero(np.abs(depths - z_um) <= rz + dz)[0]
    if len(ms) == 0 or z_um - rz < depths[0] - dz / 2 or z_um + rz > depths[-1] + dz / 2:
        raise InputError(
            f"ball at z = {z_um} um with radius {radius_um} um (x {az:g} in z) reaches outside "
            f"the stack's depths [{depths[0]}, {depths[-1]}] um"
        )
    out = []
    total = 0.0
    for m in ms:
        st = int(strides[m])
        ly, lx, w = ball_slice_weights(h, n, x_um, y_um, depths[m] - z_um, radius_um,
                                       (ax, ay, az), st, max(h * st, dz), gx, gy)  # fmt: skip
        for a_, b_, w_ in zip(ly.tolist(), lx.tolist(), w.tolist(), strict=True):
            out.append((int(m), a_ % n, b_ % n, a_ // n, b_ // n, w_))
            total += w_
    if total <= 0:
        raise InputError(f"radius_um = {radius_um} is too small for the stack's lattice")
    return out, total


def ball_slice_weights(
    step_um: float,
    n_offsets: int,
    x_um: float,
    y_um: float,
    dz_um: float,
    radius_um: float,
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0),
    stride: int = 1,
    ramp_um: float | None = None,
    gx: np.ndarray | None = None,
    gy: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The raw weights of one depth slice of a ball (:func:`ball_weights_raw`).

    The lattice points (lateral step ``step_um``, ``n_offsets`` per lenslet,
    lattice index ``g`` at ``x = (g - (n_offsets - 1) / 2) step_um``) of the
    slice ``dz_um`` from the centre ``(x_um, y_um)`` with a non-zero weight:
    the fraction of the point's cell inside the ball, a ramp ``ramp_um`` wide
    across the surface (default ``step_um * stride``), times ``stride**2`` where
    only every ``stride``-th point is used.

    Returns
    -------
    gy, gx : ndarray of int
        Lattice indices of the points (row, column).
    w : ndarray of float
        Their weights, in ``(0, stride**2]``.
    """
    h, n, st = float(step_um), int(n_offsets), int(stride)
    ax, ay, az = (float(a) for a in axes)
    ramp = h * st if ramp_um is None else float(ramp_um)
    c = (n - 1) / 2.0

    def lattice_range(centre: float, reach: float) -> np.ndarray:
        return np.arange(math.floor((centre - reach) / h + c) - 1,
                         math.ceil((centre + reach) / h + c) + 2)  # fmt: skip

    gx = lattice_range(x_um, radius_um * ax + ramp / 2) if gx is None else gx
    gy = lattice_range(y_um, radius_um * ay + ramp / 2) if gy is None else gy
    sy, sx = gy[gy % st == 0], gx[gx % st == 0]
    d = np.sqrt(((((sy - c) * h)[:, None] - y_um) / ay) ** 2
                + ((((sx - c) * h)[None, :] - x_um) / ax) ** 2 + (dz_um / az) ** 2)  # fmt: skip
    w = np.clip(0.5 + (radius_um - d) / ramp, 0.0, 1.0) * float(st * st)
    iy, ix = np.nonzero(w > 0)
    return sy[iy], sx[ix], w[iy, ix]


def render_weights(
    stack: PatternStack,
    weights: list[tuple[int, int, int, int, int, float]],
    image: np.ndarray,
    origin_lenslet: tuple[int, int] = (0, 0),
    scale: float = 1.0,
) -> None:
    """Add ``scale * sum w pattern(m, a, b)`` placed at lenslets ``(k, l)`` into ``image``.

    ``image`` is a lenslet-aligned array at the stack's level
    (``samples_per_lenslet`` per lenslet) whose lenslet (0, 0) block is
    lenslet ``origin_lenslet`` of the frame the weights refer to. Parts
    outside ``image`` are dropped.
    """
    q = stack.samples_per_lenslet
    h, w = image.shape
    side = max(u.shape[-1] for u in stack.unique)
    scratch = np.empty(side * side, dtype=image.dtype)  # no temporary per add
    for m, a, b, k, l, wt in weights:
        pat = stack.pattern(m, a, b)
        r = int(stack.radius_lenslets[m])
        top = (k - origin_lenslet[0] - r) * q
        left = (l - origin_lenslet[1] - r) * q
        ph, pw = pat.shape
        r0, c0 = max(top, 0), max(left, 0)
        r1, c1 = min(top + ph, h), min(left + pw, w)
        if r1 <= r0 or c1 <= c0:
            continue
        dst = image[r0:r1, c0:c1]
        src = pat[r0 - top : r1 - top, c0 - left : c1 - left]
        if scale * wt == 1.0:  # the inside of a ball: no product to form
            dst += src
            continue
        tmp = scratch[: dst.size].reshape(dst.shape)
        np.multiply(src, scale * wt, out=tmp)
        dst += tmp


def ball_pattern(
    stack: PatternStack,
    x_um: float,
    y_um: float,
    z_um: float,
    radius_um: float = 5.0,
    n_lenslets: int | None = None,
) -> tuple[np.ndarray, tuple[int, int]]:
    """Pattern of a uniform ball (incoherent sum of point sources filling it).

    Parameters
    ----------
    stack : PatternStack
        Point patterns whose depths cover ``z +- radius`` (1 um steps and 5
        offsets per lenslet for the paper's optics converge to about 1 %).
    x_um, y_um, z_um : float
        Centre, lenslet frame (um).
    radius_um : float
        Ball radius (um); 0 gives a point source interpolated on the lattice.
    n_lenslets : int, optional
        Odd window width; default the largest pattern's window plus the ball.

    Returns
    -------
    pattern : ndarray, float64
        Photons per pixel per emitted photon, window centred on lenslet
        ``centre_lenslet``; sums to the collection efficiency when the window
        holds all the light.
    centre_lenslet : (int, int)
    """
    weights = ball_weights(
        stack.optics, stack.depths_um, len(stack.offsets_um), x_um, y_um, z_um, radius_um
    )
    p = stack.optics.lenslet_pitch_specimen_um
    kl = (int(np.round(y_um / p)), int(np.round(x_um / p)))
    if n_lenslets is None:
        reach = max(
            int(stack.radius_lenslets[m]) + max(abs(k - kl[0]), abs(l - kl[1]))
            for m, _a, _b, k, l, _w in weights
        )
        n_lenslets = 2 * reach + 1
    q = stack.samples_per_lenslet
    image = np.zeros((n_lenslets * q, n_lenslets * q))
    half = n_lenslets // 2
    render_weights(stack, weights, image, (kl[0] - half, kl[1] - half))
    return image, kl
