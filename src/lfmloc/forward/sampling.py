"""How the wave-optics model is discretised, and how far from focus it reaches.

:class:`Sampling` (samples per lenslet, quadrature order, radial step,
margins) and :func:`choose_sampling`, which derives it from the optics; the
Gauss-Legendre order that resolves the Debye integrand; the geometric
footprint of a point source's light on the lenslets and the window each
depth's pattern is cropped to; the largest depth the model computes
(:func:`max_depth_um`, set by :data:`MAX_GRID_SAMPLES`) and the check that
refuses depths beyond it; fast FFT lengths for the propagation grids.

Depths are *reported* depths (from the nominal native plane) unless a name
says *model* depth: the distance from the instrument's true native plane,
``z - native_plane_offset_um`` (:func:`model_depth_um`).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..optics import Microscope
from .pupil import aberration_terms, radial_phase_variation_rad, transverse_aberration_um

__all__ = [
    "MAX_GRID_SAMPLES",
    "Sampling",
    "choose_sampling",
    "gauss_legendre_order",
    "footprint_radius_lenslets",
    "crop_radius_lenslets",
    "crop_radius_model_lenslets",
    "max_depth_um",
    "check_depths_in_model",
    "fft_length",
    "model_depth_um",
]

#: Samples per side of the largest propagation grid (0.6 GB per complex128 copy); it sets
#: the largest depth the model computes (:func:`max_depth_um`).
MAX_GRID_SAMPLES = 6144


def model_depth_um(optics: Microscope, z_um: float | np.ndarray) -> float | np.ndarray:
    """Distance from the instrument's true native plane of a source at reported depth ``z``."""
    off = optics.native_plane_offset_um
    return z_um - off if off else z_um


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
    variation = radial_phase_variation_rad(aberration_terms(optics))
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


def crop_radius_model_lenslets(optics: Microscope, z_model_um: float, sampling: Sampling) -> int:
    """Half-width (lenslets) of the window of a source ``z_model_um`` from the true native plane:
    the cone's footprint, half a lenslet, three Airy radii, the aberrations' spread, a margin."""
    airy = 3.0 * optics.wavelength_um / optics.numerical_aperture / optics.lenslet_pitch_specimen_um
    r = float(footprint_radius_lenslets(optics, z_model_um)) + 0.5 + airy
    spread = transverse_aberration_um(optics)
    if spread:
        r += spread / optics.lenslet_pitch_specimen_um
    return int(math.ceil(r)) + sampling.margin_lenslets


def crop_radius_lenslets(optics: Microscope, z_um: float, sampling: Sampling) -> int:
    """:func:`crop_radius_model_lenslets` for a reported depth ``z_um``."""
    return crop_radius_model_lenslets(optics, float(model_depth_um(optics, z_um)), sampling)


def max_depth_um(optics: Microscope, sampling: Sampling | None = None) -> float:
    """The largest ``|z|`` (um) whose light-field pattern this model computes.

    A pattern's propagation grid grows with the light's footprint, ``|z|
    tan(alpha)`` (plus the aberrations' spread, :func:`transverse_aberration_um`);
    it is limited to ``MAX_GRID_SAMPLES`` samples per side (about 210 um for the
    paper's optics, 660 um for 22x / NA 0.5). Depths beyond it are refused
    before any memory is allocated. ``|z|`` is measured from the instrument's
    true native plane: reported depths ``z`` must satisfy
    ``|z - native_plane_offset_um| <= max_depth_um``.

    >>> from lfmloc.optics import Microscope
    >>> round(max_depth_um(Microscope.preset("song2020")))
    211
    """
    sampling = choose_sampling(optics) if sampling is None else sampling
    n_lens = MAX_GRID_SAMPLES // sampling.samples_per_lenslet - 2 * sampling.pad_lenslets
    airy = 3.0 * optics.wavelength_um / optics.numerical_aperture / optics.lenslet_pitch_specimen_um
    # the crop radius, less a lenslet for an off-centre source (point_pattern's ``extra``)
    reach = (n_lens - 1) // 2 - 1 - sampling.margin_lenslets - 1.0 - 0.5 - airy
    spread = transverse_aberration_um(optics)
    if spread:
        reach -= spread / optics.lenslet_pitch_specimen_um
    return (
        max(reach, 0.0)
        * optics.lenslet_pitch_specimen_um
        / math.tan(optics.aperture_half_angle_rad)
    )


def check_depths_in_model(optics: Microscope, depths_um, what: str = "depths") -> None:
    """Refuse reported depths farther than :func:`max_depth_um` from the true native
    plane (``|z - native_plane_offset_um|``), in one line."""
    z = np.abs(np.asarray(model_depth_um(optics, np.asarray(depths_um, dtype=float))))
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
        rl = crop_radius_model_lenslets(optics, z_far, provisional) + pad_lenslets + 1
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
