"""How well the reported cells explain the frame, and a truth-free error estimate.

On real data there is no ground truth. Two checks need none:

* **The model of the answer against the data.** The fitted light of the
  reported cells, plus a smooth background, is the forward model of what was
  reported (:func:`frame_model`); its correlation with the decoded light field
  (:func:`correlation`) says how much of the frame the answer explains, and
  the residual image shows what it leaves (cells missed, a model that does not
  fit the instrument, background structure).
* **Split-aperture disagreement.** Each cell is fitted again from two disjoint
  halves of the aperture (the angular columns left and right of the centre,
  :func:`split_aperture`): each half sees the cell from another direction, so
  the two positions differ by the noise of two half-aperture fits and by any
  model error that depends on the viewing direction. Half their difference is
  an estimate of the full fit's error that no simulation went into.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from ..decode.lightfield import LightField
from .fit import CellFit, CellFitter

__all__ = ["FrameModel", "frame_model", "correlation", "SplitAperture", "split_aperture"]

#: Smoothing of the background's lenslet map (lenslets).
BACKGROUND_SIGMA_LENSLETS = 2.0


@dataclass(frozen=True, eq=False)
class FrameModel:
    """The forward model of an answer on the rectified image (photons per rectified pixel).

    Attributes
    ----------
    cells : ndarray, shape (K N, L N)
        The fitted light of the reported cells.
    background : ndarray, shape (K N, L N)
        A smooth background: the frame's mean micro-image times the residual's
        light per lenslet smoothed over :data:`BACKGROUND_SIGMA_LENSLETS`.
    data : ndarray, shape (K N, L N)
        The decoded frame.
    valid : ndarray of bool, shape (K N, L N)
        Pixels of whole lenslets.
    """

    cells: np.ndarray
    background: np.ndarray
    data: np.ndarray
    valid: np.ndarray

    @property
    def model(self) -> np.ndarray:
        return self.cells + self.background

    @property
    def residual(self) -> np.ndarray:
        return (self.data - self.model) * self.valid

    def correlations(self) -> dict[str, float]:
        """Pearson correlation of the data with the cells alone and with cells + background."""
        return {
            "cells": correlation(self.data, self.cells, self.valid),
            "cells_and_background": correlation(self.data, self.model, self.valid),
        }


def correlation(data: np.ndarray, model: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Pearson correlation of ``data`` and ``model`` over ``valid`` pixels (NaN if constant).

    >>> import numpy as np
    >>> x = np.arange(10.0)
    >>> round(correlation(x, 2 * x + 1), 6), round(correlation(x, -x), 6)
    (1.0, -1.0)
    """
    d = np.asarray(data, dtype=np.float64)
    m = np.asarray(model, dtype=np.float64)
    if valid is not None:
        d, m = d[valid], m[valid]
    d = d - d.mean()
    m = m - m.mean()
    den = float(np.sqrt((d @ d) * (m @ m)))
    return float(d @ m / den) if den > 0 else float("nan")


def frame_model(lf: LightField, fits: list[CellFit]) -> FrameModel:
    """The reported cells' fitted light plus a smooth background (see :class:`FrameModel`)."""
    n = lf.n_angular
    kk, ll = lf.mask.shape
    data = lf.rectified_image().astype(np.float64)
    cells = np.zeros_like(data)
    for f in fits:
        k0, k1, l0, l1 = f.box
        cells[k0 * n : k1 * n, l0 * n : l1 * n] += f.model
    valid = np.repeat(np.repeat(lf.mask, n, axis=0), n, axis=1)
    resid = (data - cells) * valid
    per = resid.reshape(kk, n, ll, n).sum(axis=(1, 3))
    m = lf.mask.astype(float)
    norm = gaussian_filter(m, BACKGROUND_SIGMA_LENSLETS, mode="constant")
    smooth = gaussian_filter(per * m, BACKGROUND_SIGMA_LENSLETS, mode="constant")
    smooth = np.where(lf.mask, smooth / np.maximum(norm, 1e-12), 0.0)
    prof = lf.data[:, :, lf.mask].mean(axis=2).astype(np.float64)
    prof = prof / max(float(prof.sum()), 1e-30)
    background = np.kron(smooth, prof)
    return FrameModel(cells, background, data, valid)


@dataclass(frozen=True, eq=False)
class SplitAperture:
    """Positions from two disjoint halves of the aperture.

    Attributes
    ----------
    half_a, half_b : ndarray, shape (n, 3)
        Lenslet-frame (x, y, z) um from the angular columns ``j < c`` and
        ``j > c`` (``c`` the centre column; it belongs to neither).
    sig_a, sig_b : ndarray, shape (n, 3)
        The half fits' standard errors (um).
    """

    half_a: np.ndarray
    half_b: np.ndarray
    sig_a: np.ndarray
    sig_b: np.ndarray

    @property
    def normalised(self) -> np.ndarray:
        """The disagreement in units of its expected spread, ``(a - b) / sqrt(sa^2 + sb^2)``,
        (n, 3): about unit rms when the model and its noise model are right; larger when
        the model does not fit the instrument (a truth-free consistency check)."""
        return (self.half_a - self.half_b) / np.sqrt(self.sig_a**2 + self.sig_b**2)

    @property
    def error_estimate_um(self) -> np.ndarray:
        """Half the disagreement per axis, (n, 3): an estimate of each cell's full-aperture
        error (its sign is unknown)."""
        return 0.5 * (self.half_a - self.half_b)

    def rms_um(self) -> np.ndarray:
        """Root mean square of :attr:`error_estimate_um` per axis, (3,)."""
        e = self.error_estimate_um
        return np.sqrt(np.mean(e**2, axis=0)) if len(e) else np.full(3, np.nan)


def split_aperture(
    lf: LightField,
    fits: list[CellFit],
    models,
    read_variance: float,
) -> SplitAperture:
    """Fit every reported cell again from each half of the aperture, the others' light
    subtracted (their full-aperture fits), starting at its full-aperture position, its
    radius held at the full-aperture fit's.

    ``models``: the :class:`~lfmloc.localize.models.Models` the cells were fitted with.
    """
    from .refine import make_fitter

    n = lf.n_angular
    c = (n - 1) // 2
    out = []
    for half in (np.arange(n) < c, np.arange(n) > c):
        cols = np.tile(half, lf.mask.shape[1])  # the rectified image's columns of this half
        positions = []
        sigmas = []
        ranged = make_fitter(lf, models, read_variance)
        lo, hi = float(ranged.radii[0]), float(ranged.radii[-1])
        # the cells whose radius the (fitted-radius) models span, and each fixed radius else
        groups: dict[float | None, list[int]] = {}
        for i, f in enumerate(fits):
            inside = ranged.fits_radius and lo - 1e-9 <= f.radius_um <= hi + 1e-9
            groups.setdefault(None if inside else float(f.radius_um), []).append(i)
        for radius, members in groups.items():
            if radius is None:
                fitter = ranged
            else:
                stack = models.stack_for(radius)
                if stack is None:
                    raise ValueError(f"no source stack of radius {radius:g} um in the models")
                fitter = CellFitter(lf, stack, read_variance, radius)
            fitter.sqrt_w = fitter.sqrt_w * cols[None, :]
            for f in fits:
                fitter.add(f.model, f.box, 1.0)
            for i in members:
                f = fits[i]
                g = fitter.fit(
                    f.x_lenslet_um,
                    f.y_lenslet_um,
                    f.z_um,
                    f,
                    radius_um=f.radius_um,
                    free_radius=False,
                )
                positions.append((i, (g.x_lenslet_um, g.y_lenslet_um, g.z_um)))
                sigmas.append((i, (g.x_sig_um, g.y_sig_um, g.z_sig_um)))
        arr = np.zeros((len(fits), 3))
        sig = np.zeros((len(fits), 3))
        for (i, p), (_, q) in zip(positions, sigmas, strict=True):
            arr[i] = p
            sig[i] = q
        out.append((arr, sig))
    return SplitAperture(out[0][0], out[1][0], out[0][1], out[1][1])
