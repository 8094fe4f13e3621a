"""Pupil aberrations: Noll-indexed Zernike polynomials and the pupil phase of the optics.

``Microscope.zernike_rad`` gives a pupil phase ``W(rho, phi) = sum_j c_j Z_j``
(Noll-normalised Zernike polynomials, ``c_j`` in radians RMS, ``rho = sin t /
sin a``, ``phi`` the azimuth in the sensor frame). This module evaluates it,
tells whether it is rotationally symmetric (``m = 0`` terms only, so the
native-plane field stays radial), and measures how far it moves light
(the transverse ray aberration that widens the pattern windows) and how much
its radial part varies (which raises the Gauss-Legendre order).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ..errors import InputError
from ..optics import Microscope

__all__ = [
    "noll_to_nm",
    "zernike",
    "aberration_terms",
    "pupil_is_radial",
    "pupil_phase_rad",
    "transverse_aberration_um",
    "radial_phase_variation_rad",
]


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


def aberration_terms(optics: Microscope) -> tuple[tuple[int, float], ...]:
    """The Zernike terms that change the patterns (piston and zero coefficients dropped)."""
    return tuple((j, c) for j, c in optics.zernike_rad if j > 1 and c != 0.0)


def pupil_is_radial(optics: Microscope) -> bool:
    """True when every aberration term is rotationally symmetric (``m = 0``), so the
    native-plane field is radial and the fast 1-D Debye path applies."""
    return all(noll_to_nm(j)[1] == 0 for j, _ in aberration_terms(optics))


def pupil_phase_rad(
    optics: Microscope,
    rho_unit: np.ndarray,
    phi_rad: np.ndarray | None = None,
    *,
    radial_only: bool = False,
) -> np.ndarray:
    """The pupil phase ``W(rho, phi) = sum_j c_j Z_j(rho, phi)`` of the optics (radians).

    ``rho = sin(theta) / sin(alpha)``; ``phi`` the azimuth in the sensor frame
    (see :class:`lfmloc.optics.Microscope`). ``radial_only`` keeps the
    ``m = 0`` terms only (then ``phi_rad`` is not needed).
    """
    rho = np.asarray(rho_unit, dtype=float)
    out = np.zeros(np.broadcast(rho, rho if phi_rad is None else phi_rad).shape)
    for j, c in aberration_terms(optics):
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
    return _transverse_aberration(aberration_terms(optics), k_na)


@functools.lru_cache(maxsize=64)
def radial_phase_variation_rad(terms: tuple[tuple[int, float], ...]) -> float:
    radial = tuple((j, c) for j, c in terms if noll_to_nm(j)[1] == 0)
    if not radial:
        return 0.0
    rho = np.linspace(0.0, 1.0, 4097)
    w = sum(c * zernike(j, rho) for j, c in radial)
    return float(np.abs(np.diff(w)).sum())
