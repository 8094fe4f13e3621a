"""The instrument from its own beads: the optical parameters real instruments get wrong.

A real microscope differs from its nominal numbers: the lenslets' focal
length (or the distance to the camera) is not the catalogue's, the objective's
aperture is clipped, an index mismatch adds spherical aberration. Isolated
point-like beads of a calibration frame show the instrument's true
light-field PSF; :func:`fit_psf` fits those parameters to them by maximum
likelihood, jointly with every bead's position and brightness::

    minimise over theta, (x_b, y_b, z_b):
        sum_b sum_p w_p (d_p - beta_b s_p(x_b, y_b, z_b; theta) - B_p(c_b))^2

with the weights, background and variable projection of the per-cell fit
(:mod:`lfmloc.localize.fit`), ``s`` the exact wave-optics pattern of a point
(:func:`lfmloc.forward.point_pattern`, blurred as rectification does),
and ``theta`` the chosen instrument parameters (:data:`PARAMETERS`). The
Jacobian is taken by finite differences; a bead's residuals depend only on
its own position and on ``theta`` (a sparse Jacobian), so one step costs a few
renders of every bead whatever their number.

What cannot be fitted from one frame of beads at unknown depths: a shift of
the native plane (``native_plane_offset_um``) moves every bead's fitted depth
by the same amount and changes nothing else, and the lenslets' focal length
and the objective's NA trade against each other up to the depth scale (both
set the micro-images' size; docs/benchmarks/real-data.md). Fit one of the two, and give
the depth scale from a bead of known depth or a z-stack if it matters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from .. import forward
from ..decode.lightfield import LightField
from ..errors import InputError
from ..optics import Microscope
from .fit import CellFit

__all__ = ["PARAMETERS", "PSFFit", "select_beads", "too_few_beads", "fit_psf"]

#: Fittable instrument parameters: (Microscope field, or a Zernike term), and the bounds as
#: factors of the nominal value (fields) or in radians (Zernike terms).
PARAMETERS = {
    "lenslet_focal_length_um": ("field", (0.6, 1.4)),
    "numerical_aperture": ("field", (0.5, 1.0)),
    "spherical_rad": ("zernike", 11),
    "astigmatism_0_rad": ("zernike", 6),
    "astigmatism_45_rad": ("zernike", 5),
}
_ZERNIKE_BOUND_RAD = 3.0


@dataclass(frozen=True, eq=False)
class PSFFit:
    """The result of :func:`fit_psf`.

    Attributes
    ----------
    optics : Microscope
        The nominal optics with the fitted parameters.
    values, sigmas : dict
        Each fitted parameter's value and standard error (um for lengths, rad
        for phases, none for the NA).
    nominal : dict
        Their nominal values.
    positions_um : ndarray, shape (n, 3)
        The beads' fitted lenslet-frame (x, y, z).
    chi2_red_nominal, chi2_red_fitted : ndarray, shape (n,)
        Each bead's reduced chi-square with the nominal and the fitted optics.
    explained_nominal, explained_fitted : ndarray, shape (n,)
        Each bead's explained fraction with the nominal and the fitted optics.
    nfev : int
    """

    optics: Microscope
    values: dict
    sigmas: dict
    nominal: dict
    positions_um: np.ndarray
    chi2_red_nominal: np.ndarray
    chi2_red_fitted: np.ndarray
    explained_nominal: np.ndarray
    explained_fitted: np.ndarray
    nfev: int = 0
    notes: list = field(default_factory=list)

    def table(self) -> str:
        lines = [
            f"{len(self.positions_um)} beads; median reduced chi-square "
            f"{np.median(self.chi2_red_nominal):.2f} (nominal) -> "
            f"{np.median(self.chi2_red_fitted):.2f} (fitted), median explained "
            f"{np.median(self.explained_nominal):.3f} -> "
            f"{np.median(self.explained_fitted):.3f}"
        ]
        for k, v in self.values.items():
            sig = self.sigmas[k]
            lines.append(f"  {k:<26} {self.nominal[k]:>10.4g} -> {v:>10.4g} +- {sig:.2g}")
        return "\n".join(lines)


def select_beads(
    fits: list[CellFit],
    lf: LightField,
    n_max: int = 24,
    isolation_lenslets: float = 4.0,
    min_snr: float = 50.0,
) -> list[int]:
    """Indices of the fits fit for calibration: significant, and with no other fit brighter
    than a fifth of them within ``isolation_lenslets`` (their light does not mix); the
    brightest ``n_max``, spread over depth."""
    p = lf.optics.lenslet_pitch_specimen_um
    xy = np.array([[f.x_lenslet_um, f.y_lenslet_um] for f in fits]).reshape(-1, 2) / p
    bright = np.array([f.brightness for f in fits])
    keep = []
    for i, f in enumerate(fits):
        if f.snr < min_snr or f.brightness <= 0:
            continue
        d = np.hypot(*(xy - xy[i]).T)
        near = (d < isolation_lenslets) & (np.arange(len(fits)) != i)
        if np.any(bright[near] > 0.2 * bright[i]):
            continue
        keep.append(i)
    keep.sort(key=lambda i: -bright[i])
    if len(keep) > n_max:  # spread over depth: the brightest of each depth bin
        z = np.array([fits[i].z_um for i in keep])
        bins = np.digitize(z, np.quantile(z, np.linspace(0, 1, n_max + 1)[1:-1]))
        picked = []
        for b in range(n_max):
            members = [i for i, bb in zip(keep, bins, strict=True) if bb == b]
            if members:
                picked.append(members[0])
        keep = picked
    return keep


def too_few_beads(fits: list[CellFit], lf: LightField, min_snr: float, need: int = 3) -> str:
    """One line on why fewer than ``need`` beads can be fitted to, for an error.

    It gives what was measured (the beads found at all, their best SNR, how many
    reach ``min_snr``, how many have no bright neighbour) and what helps: a
    larger field of view (more beads) or a lower ``min_snr`` (half the best
    SNR, or of ``min_snr`` if lower).
    """
    snrs = np.array([f.snr for f in fits], float)
    best = float(snrs.max()) if snrs.size else 0.0
    n_bright = int(np.sum(snrs >= min_snr))
    n_all = max(len(fits), 1)
    n_fit = len(select_beads(fits, lf, n_max=n_all, min_snr=min_snr)) if fits else 0
    n_isolated = len(select_beads(fits, lf, n_max=n_all, min_snr=-np.inf)) if fits else 0
    lower = max(0.5 * min(best, min_snr), 1.0)
    return (
        f"only {n_fit} isolated beads with a brightness of at least --min-snr {min_snr:g} "
        f"standard errors; need {need}: of the {len(fits)} beads found, {n_bright} reach that "
        f"SNR (the best {best:.0f}), {n_isolated} without a bright neighbour; give a larger "
        "field of view (a bigger crop or the whole frame) for more beads, or a lower "
        f"--min-snr (e.g. {lower:.0f})"
    )


def _with(optics: Microscope, names: tuple[str, ...], theta: np.ndarray) -> Microscope:
    changes: dict = {}
    zern = dict(optics.zernike_rad)
    for name, v in zip(names, theta, strict=True):
        kind, arg = PARAMETERS[name]
        if kind == "field":
            changes[name] = float(v)
        else:
            zern[arg] = float(v)
    changes["zernike_rad"] = tuple(sorted((j, c) for j, c in zern.items() if c != 0.0))
    return optics.replace(**changes)


def _nominal_value(optics: Microscope, name: str) -> float:
    kind, arg = PARAMETERS[name]
    if kind == "field":
        return float(getattr(optics, name))
    return float(dict(optics.zernike_rad).get(arg, 0.0))


def _bounds(optics: Microscope, name: str) -> tuple[float, float]:
    kind, arg = PARAMETERS[name]
    if kind == "zernike":
        return -_ZERNIKE_BOUND_RAD, _ZERNIKE_BOUND_RAD
    lo, hi = arg
    v = float(getattr(optics, name))
    if name == "numerical_aperture":
        return v * lo, min(v * hi, 0.99 * optics.medium_index)
    return v * lo, v * hi


class _Bead:
    """One bead's window: data (others' light removed), weights, background columns."""

    def __init__(self, lf: LightField, fit: CellFit, others: np.ndarray, read_var: float):
        q = lf.n_angular
        k0, k1, l0, l1 = fit.box
        data = lf.rectified_image().astype(np.float64)[k0 * q : k1 * q, l0 * q : l1 * q]
        d = data - others[k0 * q : k1 * q, l0 * q : l1 * q]
        valid = np.repeat(np.repeat(lf.mask, q, axis=0), q, axis=1)[
            k0 * q : k1 * q, l0 * q : l1 * q
        ]
        self.n_valid = int(valid.sum())  # masked lenslets (outside the sensor) carry no data
        self.sw = (np.sqrt(1.0 / (np.clip(data, 0, None) + max(read_var, 1e-3))) * valid).ravel()
        self.dv = d.ravel() * self.sw
        prof = lf.data[:, :, lf.mask].mean(axis=2).astype(np.float64)
        prof = np.tile(prof / max(float(prof.max()), 1e-12), (k1 - k0, l1 - l0))
        p = lf.optics.lenslet_pitch_specimen_um
        kc = int(round(fit.y_lenslet_um / p)) - lf.first_lenslet[0]  # the bead's lenslet
        lc = int(round(fit.x_lenslet_um / p)) - lf.first_lenslet[1]
        gk = np.repeat(np.arange(k0, k1) - kc, q).astype(float)[:, None]
        gl = np.repeat(np.arange(l0, l1) - lc, q).astype(float)[None, :]
        self.bgm = np.vstack(
            [
                (prof * self.sw.reshape(prof.shape)).ravel(),
                (prof * gk).ravel() * self.sw,
                (prof * gl).ravel() * self.sw,
                self.sw,
            ]
        )
        # the pattern's window: centred on the bead's lenslet, wide enough for the box
        self.half = max(kc - k0, k1 - 1 - kc, lc - l0, l1 - 1 - lc, 0)
        self.box = fit.box
        self.kl = (kc, lc)
        self.centre = (kc + lf.first_lenslet[0], lc + lf.first_lenslet[1])
        self.start = np.array([fit.x_lenslet_um, fit.y_lenslet_um, fit.z_um])
        self.q = q

    def source(self, optics: Microscope, xyz: np.ndarray, sampling: forward.Sampling) -> np.ndarray:
        """The unit point's light field in the window (weighted), flat."""
        half = self.half
        pat, _ = forward.point_pattern(
            optics,
            float(xyz[0]),
            float(xyz[1]),
            float(xyz[2]),
            sampling,
            n_lenslets=2 * half + 1,
            centre_lenslet=self.centre,
        )
        pat = forward.blur_as_rectified(pat)
        k0, k1, l0, l1 = self.box
        kc, lc = self.kl
        q = self.q
        rows = slice((k0 - kc + half) * q, (k1 - kc + half) * q)
        cols = slice((l0 - lc + half) * q, (l1 - lc + half) * q)
        return pat[rows, cols].ravel() * self.sw

    def residual(self, sv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weighted residual with the brightness and background solved, and the coefficients."""
        a = np.vstack([sv[None, :], self.bgm])
        coef, *_ = np.linalg.lstsq(a.T, self.dv, rcond=None)
        return self.dv - coef @ a, coef


def fit_psf(
    lf: LightField,
    fits: list[CellFit],
    beads: list[int],
    *,
    parameters: tuple[str, ...] = ("lenslet_focal_length_um", "spherical_rad"),
    read_variance: float = 2.56,
    max_nfev: int = 40,
    log=None,
) -> PSFFit:
    """Fit instrument ``parameters`` to the beads ``fits[beads]`` (see the module docstring).

    Parameters
    ----------
    lf : LightField
        The decoded calibration frame (photons), on the optics to correct.
    fits : list of CellFit
        Every accepted fit of a point-source localization of the frame (their
        light is removed from each bead's window; their positions start the fit).
    beads : list of int
        The fits to calibrate on (:func:`select_beads`).
    parameters : tuple of str
        Names from :data:`PARAMETERS`.
    read_variance : float
        Read-noise variance (photons).
    max_nfev : int
        Evaluations of all beads' residuals by the solver.
    """
    unknown = [p for p in parameters if p not in PARAMETERS]
    if unknown:
        raise InputError(
            f"unknown PSF parameter(s) {', '.join(unknown)}; choose from {', '.join(PARAMETERS)}"
        )
    if not beads:
        raise InputError("no isolated, significant beads to fit the PSF to")
    if "numerical_aperture" in parameters and "lenslet_focal_length_um" in parameters:
        raise InputError(
            "numerical_aperture and lenslet_focal_length_um set the same micro-image size and "
            "cannot both be fitted from one frame; fit one of them"
        )
    optics = lf.optics
    names = tuple(parameters)
    q = lf.n_angular
    others = np.zeros(lf.rectified_image().shape)
    for f in fits:
        k0, k1, l0, l1 = f.box
        others[k0 * q : k1 * q, l0 * q : l1 * q] += f.model
    windows = []
    for i in beads:
        f = fits[i]
        k0, k1, l0, l1 = f.box
        own = np.zeros_like(others)
        own[k0 * q : k1 * q, l0 * q : l1 * q] = f.model
        windows.append(_Bead(lf, f, others - own, read_variance))
    lo_hi = [_bounds(optics, n) for n in names]
    # one sampling for every evaluation (a change of sampling would make the objective jump):
    # the finest the parameter range needs (shortest lenslets, largest NA, largest phases)
    extreme = np.array(
        [
            lo if n == "lenslet_focal_length_um" else hi
            for n, (lo, hi) in zip(names, lo_hi, strict=True)
        ]
    )
    fine = forward.choose_sampling(_with(optics, names, extreme), pixels_per_lenslet=q)
    base = forward.choose_sampling(optics, pixels_per_lenslet=q)
    sampling = forward.Sampling(
        q, max(fine.oversampling, base.oversampling), max(fine.theta_order, base.theta_order)
    )
    theta0 = np.array([_nominal_value(optics, n) for n in names])
    nb = len(windows)
    x0 = np.r_[theta0, np.concatenate([w.start for w in windows])]
    lo = np.r_[[a for a, _ in lo_hi], np.concatenate([w.start - [7.5, 7.5, 15.0] for w in windows])]
    hi = np.r_[[b for _, b in lo_hi], np.concatenate([w.start + [7.5, 7.5, 15.0] for w in windows])]
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    sizes = [w.dv.size for w in windows]
    offsets = np.r_[0, np.cumsum(sizes)]
    k = len(names)

    def residuals(x):
        o = _with(optics, names, x[:k])
        out = np.empty(offsets[-1])
        for b, w in enumerate(windows):
            sv = w.source(o, x[k + 3 * b : k + 3 * b + 3], sampling)
            out[offsets[b] : offsets[b + 1]] = w.residual(sv)[0]
        return out

    sparsity = lil_matrix((offsets[-1], k + 3 * nb), dtype=int)
    sparsity[:, :k] = 1
    for b in range(nb):
        sparsity[offsets[b] : offsets[b + 1], k + 3 * b : k + 3 * b + 3] = 1
    scale = np.r_[
        [
            max(abs(t), 1.0) * 0.02 if PARAMETERS[n][0] == "field" else 0.1
            for n, t in zip(names, theta0, strict=True)
        ],
        np.tile([0.2, 0.2, 0.5], nb),
    ]

    def chi2(x):
        r = residuals(x)
        per = [
            float(r[offsets[b] : offsets[b + 1]] @ r[offsets[b] : offsets[b + 1]])
            / max(windows[b].n_valid - 8, 1)
            for b in range(nb)
        ]
        return np.array(per)

    before = chi2(x0)
    sol = least_squares(
        residuals,
        x0,
        jac="2-point",
        jac_sparsity=sparsity,
        bounds=(lo, hi),
        x_scale=scale,
        diff_step=1e-3,
        max_nfev=max_nfev,
        xtol=1e-4,
    )
    after = chi2(sol.x)
    jac = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
    try:
        cov = np.linalg.inv(jac.T @ jac) * max(float(np.median(after)), 1.0)
        sig = np.sqrt(np.clip(np.diag(cov)[:k], 0, None))
    except np.linalg.LinAlgError:
        sig = np.full(k, math.inf)
    fitted = _with(optics, names, sol.x[:k])

    def explained(o, x):
        out = []
        for b, w in enumerate(windows):
            sv = w.source(o, x[k + 3 * b : k + 3 * b + 3], sampling)
            r, coef = w.residual(sv)
            rb = w.dv - coef[1:] @ w.bgm
            out.append(1.0 - float(r @ r) / max(float(rb @ rb), 1e-30))
        return np.array(out)

    notes = []
    for n, v, (a, b) in zip(names, sol.x[:k], lo_hi, strict=True):
        if min(v - a, b - v) < 1e-3 * (b - a):
            notes.append(
                f"{n} ended on its bound ({v:.4g}, range {a:.4g}..{b:.4g}): the "
                "instrument may be outside what this fit explores, or the beads do "
                "not constrain it"
            )
    if sol.status == 0:
        notes.append(
            f"the solver stopped after {int(sol.nfev)} evaluations before converging; "
            "allow more (--max-evaluations)"
        )
    return PSFFit(
        fitted,
        dict(zip(names, sol.x[:k].tolist(), strict=True)),
        dict(zip(names, sig.tolist(), strict=True)),
        dict(zip(names, theta0.tolist(), strict=True)),
        sol.x[k:].reshape(nb, 3),
        before,
        after,
        explained(optics, x0),
        explained(fitted, sol.x),
        int(sol.nfev),
        notes,
    )
