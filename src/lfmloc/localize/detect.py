"""Candidates from the light field: EPIs, their sparse codes, and the clustering of coefficients.

1. Horizontal EPIs ``E_k[j, l] = sum_i L[i, j, k, l]`` (one per lenslet row)
   and vertical EPIs ``E_l[i, k] = sum_j L[i, j, k, l]`` (one per lenslet
   column) are coded against the depth dictionary by non-negative
   convolutional basis pursuit (:func:`lfmloc.localize.csc.cbpdn`), all rows
   of a frame as one batch (:func:`code_epis`).
2. The coefficients, converted to photons, become two volumes over
   ``(k, l, depth)``; their geometric mean, smoothed over one lenslet and
   +- 2 um, is the detection score. Its local maxima holding enough photons
   are the candidates (method.md section 6), each placed at the
   coefficient-weighted centroid of its neighbourhood, and a candidate near
   a stronger one is the same cell (:func:`detect`).

The sparsity weight and the detection threshold are set by the frame's
noise (:func:`epi_noise`), not by its brightest response, so that a bright
cell does not hide dim ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft
from scipy import ndimage
from scipy.spatial import cKDTree

from ..decode.lightfield import LightField
from ..errors import InputError
from . import csc
from .dictionary import Dictionary

__all__ = ["Candidates", "epi_signals", "epi_noise", "code_epis", "detect", "padded_length"]


@dataclass(frozen=True, eq=False)
class Candidates:
    """Cells suggested by the sparse codes, strongest first.

    Attributes
    ----------
    row_lenslet, col_lenslet : ndarray, shape (n,)
        Fractional lenslet row ``k`` and column ``l`` in the light field's
        own indices (``data[:, :, 0, 0]`` is (0, 0)).
    z_um : ndarray, shape (n,)
        Depth (um, > 0 deeper).
    score_rel : ndarray, shape (n,)
        Detection score relative to the frame's strongest.
    brightness : ndarray, shape (n,)
        Photons the coefficients of the cell add up to (a first estimate).
    """

    row_lenslet: np.ndarray
    col_lenslet: np.ndarray
    z_um: np.ndarray
    score_rel: np.ndarray
    brightness: np.ndarray

    def __len__(self) -> int:
        return len(self.z_um)

    @classmethod
    def empty(cls) -> Candidates:
        return cls(*(np.zeros(0) for _ in range(5)))

    def take(self, index: np.ndarray) -> Candidates:
        """The candidates at ``index`` (an integer or boolean array)."""
        return Candidates(
            self.row_lenslet[index],
            self.col_lenslet[index],
            self.z_um[index],
            self.score_rel[index],
            self.brightness[index],
        )


def epi_signals(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal ``(K, N, L)`` and vertical ``(L, N, K)`` EPIs, summed over the other angle.

    ``data`` is ``L[i, j, k, l]`` (:class:`lfmloc.decode.lightfield.LightField.data`).
    """
    h = np.ascontiguousarray(data.sum(axis=0).transpose(1, 0, 2))  # (K, N_j, L)
    v = np.ascontiguousarray(data.sum(axis=1).transpose(2, 0, 1))  # (L, N_i, K)
    return h, v


def padded_length(n: int, half_width: int) -> int:
    """Length of an EPI of ``n`` lenslets zero-padded by ``half_width`` on each side,
    rounded up to a fast FFT size (no circular wrap-around between the edges)."""
    return scipy.fft.next_fast_len(n + 2 * half_width, real=True)


def epi_noise(lf: LightField, read_variance: float) -> float:
    """The noise of an atom's correlation with an EPI (photons), ``sigma_EPI``.

    An EPI element ``E[j, l] = sum_i L[i, j, k, l]`` holds Poisson photons
    plus read noise, variance ``sum_i (max(L, 0) + read_variance)``; a
    unit-norm atom's correlation with white noise of that variance has that
    standard deviation. The median over the EPIs' elements (of the decoded,
    not purified, light field: purification removes the background's light,
    not its noise) is a robust level for the frame: that of its dim
    background, not of the pixels near bright cells, and, since the angular
    columns at and beyond the pupil's edge hold little light, a little below
    what a pupil-weighted sum would give (``lam_sigma`` and ``detect_sigma``
    were chosen with this definition).
    """
    var = np.clip(lf.data, 0, None).sum(axis=0) + read_variance * lf.n_angular  # (N_j, K, L)
    return float(np.sqrt(np.median(var[:, lf.mask])))


def code_epis(
    signals: list[np.ndarray],
    dic: Dictionary,
    lam: float | None = None,
    lam_rel: float | None = None,
    tol: float = 1e-3,
    max_iter: int = 300,
) -> tuple[list[np.ndarray], dict]:
    """Sparse codes of batches of EPIs ``(B, N, L)`` with the l1 weight ``lam`` (or
    ``lam_rel`` times ``lambda_max`` over all batches, the paper's choice).

    Each EPI is zero-padded by the atoms' half width (:func:`padded_length`).

    Returns
    -------
    coefficients : list of ndarray, shape (B, L, M)
        Per batch, in photons (coefficients over the atoms' norms).
    info : dict
        ``lam``, ``lambda_max`` (the weight above which every code is zero), and per
        batch the ADMM iterations and whether it converged.
    """
    h = dic.centre
    atoms = dic.atoms.astype(np.float32)
    padded = []
    for s in signals:
        n = s.shape[2]
        buf = np.zeros((s.shape[0], s.shape[1], padded_length(n, h)), dtype=np.float32)
        buf[:, :, h : h + n] = s
        padded.append(buf)
    lmax = max(csc.lambda_max(p, atoms) for p in padded)
    if not lmax > 0:
        raise InputError(
            "no EPI correlates positively with any atom: the frame holds no light-field "
            "signal (check the grid, the offset and the optics)"
        )
    if (lam is None) == (lam_rel is None):
        raise InputError("give the sparsity weight as lam or as lam_rel (one of the two)")
    lam = lam_rel * lmax if lam is None else lam
    out = []
    info = {"lam": float(lam), "lambda_max": float(lmax), "iterations": [], "converged": []}
    scale = np.where(dic.norms > 0, dic.norms, 1.0)
    for p, s in zip(padded, signals, strict=True):
        res = csc.cbpdn(p, atoms, lam, tol=tol, max_iter=max_iter)
        coef = np.asarray(res.coef)[:, :, h : h + s.shape[2]]  # (B, M, L)
        out.append(np.ascontiguousarray(coef.transpose(0, 2, 1)) / scale[None, None, :])
        info["iterations"].append(res.iterations)
        info["converged"].append(bool(res.converged))
    return out, info


def detect(
    coef_h: np.ndarray,
    coef_v: np.ndarray | None,
    depths_um: np.ndarray,
    threshold: float | None = None,
    min_photons: float = 0.0,
    merge_lenslets: float = 2.0,
    merge_um: float = 8.0,
) -> Candidates:
    """Candidates from the coefficient volumes ``(K, L, M)`` (photons).

    Local maxima of the score (3 x 3 lenslets x +-6 um) whose photons (the
    coefficients around them) are at least ``min_photons``, and, if
    ``threshold`` is given, whose score is above ``threshold`` times the
    strongest (the paper's relative threshold); a candidate within
    ``merge_lenslets`` laterally and ``merge_um`` in depth of a stronger one is
    the same cell (a defocused cell lights up the EPIs of several neighbouring
    rows) and is dropped.

    Examples
    --------
    >>> import numpy as np
    >>> c = np.zeros((9, 9, 21)); c[4, 4, 10] = 100.0; c[4, 5, 10] = 50.0
    >>> cand = detect(c, c, np.linspace(-10, 10, 21), min_photons=50.0)
    >>> len(cand), round(float(cand.col_lenslet[0]), 3), float(cand.brightness[0])
    (1, 4.333, 150.0)
    """
    step = float(depths_um[1] - depths_um[0]) if len(depths_um) > 1 else 1.0
    dz = max(1, int(round(2.0 / step)))
    size = (3, 3, 2 * dz + 1)
    sh = ndimage.uniform_filter(coef_h, size=size, mode="constant")
    if coef_v is None:
        score = sh
    else:
        sv = ndimage.uniform_filter(coef_v, size=size, mode="constant")
        score = np.sqrt(np.clip(sh, 0, None) * np.clip(sv, 0, None))
    top = float(score.max())
    if top <= 0:
        return Candidates.empty()
    wz = max(1, int(round(6.0 / step)))
    peaks = (score == ndimage.maximum_filter(score, size=(3, 3, 2 * wz + 1), mode="constant")) & (
        score > (1e-6 if threshold is None else threshold) * top  # 1e-6: the filters' roundoff
    )
    idx = np.argwhere(peaks)
    kk, ll, mm = score.shape
    rows = []
    for k, l, m in idx:
        k0, k1 = max(k - 1, 0), min(k + 2, kk)
        l0, l1 = max(l - 1, 0), min(l + 2, ll)
        m0, m1 = max(m - 2 * dz, 0), min(m + 2 * dz + 1, mm)
        # centroid of the coefficients themselves (the smoothed score is only for finding)
        w = coef_h[k0:k1, l0:l1, m0:m1] + (0.0 if coef_v is None else coef_v[k0:k1, l0:l1, m0:m1])
        tot = w.sum()
        gk, gl, gm = np.meshgrid(
            np.arange(k0, k1), np.arange(l0, l1), np.arange(m0, m1), indexing="ij"
        )
        kc = float((w * gk).sum() / tot)
        lc = float((w * gl).sum() / tot)
        zc = float(np.interp((w * gm).sum() / tot, np.arange(mm), depths_um))
        # photons: the coefficients of one cell spread over neighbouring depths
        b = float(coef_h[k0:k1, l0:l1, m0:m1].sum())
        if coef_v is not None:
            b = 0.5 * (b + float(coef_v[k0:k1, l0:l1, m0:m1].sum()))
        rows.append((kc, lc, zc, float(score[k, l, m]) / top, b))
    arr = np.array(rows, dtype=float).reshape(-1, 5)
    arr = arr[arr[:, 4] >= min_photons]
    arr = arr[np.argsort(-arr[:, 3], kind="stable")]
    keep = _suppress(arr[:, :3], merge_lenslets, merge_um)
    return Candidates(*(np.ascontiguousarray(arr[keep, c]) for c in range(5)))


def _suppress(klz: np.ndarray, lateral: float, axial: float) -> np.ndarray:
    """Greedy non-maximum suppression of rows sorted strongest first: a row within
    ``lateral`` lenslets and ``axial`` um in depth of a kept one is dropped."""
    n = len(klz)
    if n == 0:
        return np.zeros(0, int)
    tree = cKDTree(klz[:, :2])
    kept = np.zeros(n, bool)
    for i in range(n):
        near = tree.query_ball_point(klz[i, :2], lateral)
        if not any(kept[j] and abs(klz[i, 2] - klz[j, 2]) <= axial for j in near):
            kept[i] = True
    return np.nonzero(kept)[0]
