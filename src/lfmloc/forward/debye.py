"""The Debye field of a point source at the native object plane (step 1 of the chain in
:mod:`lfmloc.forward.propagate`).

``U(r, z) = C int_0^alpha sqrt(cos t) J0(k0 n r sin t) exp(-i k0 n z (1 - cos t)) sin t dt``
on a fixed Gauss-Legendre rule over the aperture angle, with the rotationally
symmetric part of the pupil phase in the weights: :func:`debye_profile` for
given depths and radii, :class:`DebyeEngine` for many depths from one shared
Bessel matrix (the pattern builds). The apodisation and the field's
normalisation constant are shared with the 2-D pupil path.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import j0, roots_legendre

from ..errors import InputError
from ..optics import Microscope
from .pupil import aberration_terms, noll_to_nm, pupil_is_radial, pupil_phase_rad
from .sampling import gauss_legendre_order, model_depth_um

__all__ = ["debye_profile", "DebyeEngine", "apodisation", "debye_norm"]


def _theta_rule(optics: Microscope, order: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = roots_legendre(order)
    alpha = optics.aperture_half_angle_rad
    theta = 0.5 * alpha * (x + 1.0)
    return theta, 0.5 * alpha * w


def apodisation(theta: np.ndarray, obliquity: bool) -> np.ndarray:
    """Pupil amplitude: ``sqrt(cos t)`` (sine condition); times ``(1 + cos t) / 2`` with
    ``obliquity`` (the Broxton / pyolaf convention, for comparison only)."""
    a = np.sqrt(np.cos(theta))
    return a * (1.0 + np.cos(theta)) / 2.0 if obliquity else a


def debye_norm(optics: Microscope) -> float:
    return math.sqrt(math.pi) * optics.medium_index / optics.wavelength_um


def _radial_pupil_factor(optics: Microscope, theta: np.ndarray) -> np.ndarray | None:
    """``exp(i W(rho))`` at the quadrature angles, or None for ideal optics (no work, and
    bitwise the ideal weights); refuses optics whose field is not radial."""
    if not pupil_is_radial(optics):
        bad = ", ".join(str(j) for j, _ in aberration_terms(optics) if noll_to_nm(j)[1] != 0)
        raise InputError(
            f"the pupil phase has terms that are not rotationally symmetric (Noll {bad}): the "
            "native-plane field is not radial; use point_pattern or pattern_stack (2-D pupil path)"
        )
    if not aberration_terms(optics):
        return None
    rho = np.sin(theta) / math.sin(optics.aperture_half_angle_rad)
    return np.exp(1j * pupil_phase_rad(optics, rho, radial_only=True))


class DebyeEngine:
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
        self._weights = w * apodisation(theta, obliquity) * np.sin(theta) * debye_norm(optics)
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
    >>> from lfmloc.forward import debye_profile
    >>> scope = Microscope.preset("song2020")
    >>> u = debye_profile(scope, 0.0, np.array([0.0, 0.3]))
    >>> bool(abs(u[1]) < abs(u[0]))
    True
    """
    z = np.atleast_1d(np.asarray(model_depth_um(optics, np.asarray(z_um, dtype=float))))
    r = np.asarray(r_um, dtype=float)
    if order is None:
        order = gauss_legendre_order(optics, float(np.max(np.abs(z))), float(np.max(r, initial=0)))
    theta, w = _theta_rule(optics, order)
    k0 = 2 * math.pi / optics.wavelength_um
    n = optics.medium_index
    weights = w * apodisation(theta, obliquity) * np.sin(theta) * debye_norm(optics)
    aberration = _radial_pupil_factor(optics, theta)
    if aberration is not None:
        weights = weights * aberration
    bessel = j0(np.outer(r.ravel(), k0 * n * np.sin(theta)))
    phase = np.exp(-1j * k0 * n * np.outer(z, 1.0 - np.cos(theta)))
    out = (phase * weights) @ bessel.T
    out = out.reshape((len(z),) + r.shape)
    return out[0] if np.ndim(z_um) == 0 else out
