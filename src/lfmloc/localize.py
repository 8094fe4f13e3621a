"""From a raw light-field frame to one 3D position per cell (method.md sections 4 to 6).

The pipeline:

1. ``photons = (raw - offset_adu) * gain_e_per_adu``, rectified into
   ``L[i, j, k, l]`` on the calibrated lenslet grid (:mod:`lfmloc.lightfield`).
2. Purification (default: each view minus its 10 um Gaussian smoothing;
   the paper's rank-1 SVD of the views is an option, :mod:`lfmloc.purify`)
   removes the scattered background.
3. Horizontal EPIs ``E_k[j, l] = sum_i L[i, j, k, l]`` (one per lenslet row)
   and vertical EPIs ``E_l[i, k] = sum_j L[i, j, k, l]`` (one per lenslet
   column) are coded against the depth dictionary by non-negative
   convolutional basis pursuit (:mod:`lfmloc.csc`), all rows of a frame as
   one batch.
4. Coefficients, converted to photons, become two volumes over
   ``(k, l, depth)``; their geometric mean, smoothed over one lenslet and
   +- 2 um, is the detection score. Its local maxima above ``threshold``
   times the strongest are the candidates (the clustering of method.md
   section 6), each placed at the score-weighted centroid of its
   neighbourhood.
5. Refinement: each candidate's ``(x, y, z)`` is fitted continuously to the
   decoded (not purified) light field, with the brightness and a local
   background (the frame's mean micro-image times a plane over the
   lenslets) solved linearly at every step; the other cells' fitted light is
   subtracted first, brightest first, twice over. The model is the
   wave-optics light field of a ball of radius ``r*``
   (:func:`lfmloc.dictionary.source_stack`), so positions are not tied to
   the lenslet grid (5 um) or the depth grid. Candidates whose fitted
   brightness is not significant (``min_snr``), that the model explains
   poorly (``min_explained``) or that converge onto a brighter cell are
   dropped; a significant but poorly explained fit is first tried again as
   a small ball (``small_radius_um``).

Positions are returned in the sensor frame of the conventions (x along
columns, y along rows, origin at the sensor centre, um; z > 0 deeper).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy import ndimage

from . import csc, dictionary, purify
from .errors import InputError
from .grid import LensletGrid, sensor_px_to_specimen
from .lightfield import LightField, rectify
from .optics import Microscope

__all__ = [
    "Settings",
    "Localization",
    "localize",
    "localize_lightfield",
    "paper_settings",
    "prepare",
]

PURIFY = ("svd", "rpca", "highpass", "svd+highpass", "none")
EPIS = ("both", "horizontal")


@dataclass(frozen=True)
class Settings:
    """Every choice of the pipeline, with the defaults of lfmloc.

    :func:`paper_settings` gives the paper's own configuration.
    """

    kind: str = "ball"
    radius_um: float = 5.0
    depth_min_um: float = -60.0
    depth_max_um: float = 60.0
    depth_step_um: float = 1.0
    purify: str = "highpass"
    purify_rank: int = 1
    highpass_sigma_um: float = 10.0
    epis: str = "both"
    lam_rel: float = 0.02
    csc_tol: float = 1e-3
    csc_max_iter: int = 300
    threshold: float = 0.05
    refine: bool = True
    refine_passes: int = 2
    min_snr: float = 25.0
    min_explained: float = 0.75
    small_radius_um: float | None = 2.0
    merge_um: float = 6.0
    offset_adu: float = 100.0
    gain_e_per_adu: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in dictionary.KINDS:
            raise InputError(f"kind = {self.kind!r} must be one of {', '.join(dictionary.KINDS)}")
        if self.purify not in PURIFY:
            raise InputError(f"purify = {self.purify!r} must be one of {', '.join(PURIFY)}")
        if self.epis not in EPIS:
            raise InputError(f"epis = {self.epis!r} must be one of {', '.join(EPIS)}")
        if not self.depth_min_um < self.depth_max_um:
            raise InputError(
                f"depth range [{self.depth_min_um}, {self.depth_max_um}] um must have min < max"
            )
        if not (self.depth_step_um > 0 and np.isfinite(self.depth_step_um)):
            raise InputError(f"depth_step_um = {self.depth_step_um} must be > 0")
        if not self.radius_um > 0:
            raise InputError(f"radius_um = {self.radius_um} must be > 0")
        if self.small_radius_um is not None and not 0 <= self.small_radius_um < self.radius_um:
            raise InputError(
                f"small_radius_um = {self.small_radius_um} must be >= 0 and below radius_um "
                f"= {self.radius_um} (or None to fit r* only)"
            )
        if not 0 < self.lam_rel < 1:
            raise InputError(f"lam_rel = {self.lam_rel} must be in (0, 1)")
        if not 0 < self.threshold < 1:
            raise InputError(f"threshold = {self.threshold} must be in (0, 1)")
        if not self.gain_e_per_adu > 0:
            raise InputError(f"gain_e_per_adu = {self.gain_e_per_adu} must be > 0")

    @property
    def depths_um(self) -> np.ndarray:
        n = int(round((self.depth_max_um - self.depth_min_um) / self.depth_step_um))
        return self.depth_min_um + np.arange(n + 1) * self.depth_step_um

    def to_dict(self) -> dict:
        return asdict(self)


def paper_settings(**changes) -> Settings:
    """Song et al. 2020: ball atoms, rank-1 SVD, horizontal EPIs, positions on the grids."""
    base = Settings(kind="ball", purify="svd", epis="horizontal", refine=False, threshold=0.25)
    return replace(base, **changes)


@dataclass(eq=False)
class Localization:
    """Cells found in one frame.

    Attributes
    ----------
    x_um, y_um, z_um : ndarray, shape (n,)
        Sensor frame positions (um).
    brightness : ndarray, shape (n,)
        Detected (ballistic) photons of each cell.
    score : ndarray, shape (n,)
        Significance of the cell: fitted brightness over its standard error
        (with refinement), or the detection score relative to the strongest
        (without).
    settings : Settings
    timings_s : dict
        Seconds per stage.
    lightfield, foreground : LightField
        The decoded and the purified light field.
    coef_h, coef_v : ndarray or None, shape (K, L, M)
        Coefficient volumes (photons) from the horizontal and vertical EPIs.
    candidates : ndarray, shape (n_c, 5)
        Detection candidates: lenslet row, lenslet col (fractional LF
        indices), depth (um), relative score, brightness estimate (photons).
    explained : ndarray or None, shape (n,)
        Fraction of the light field's variation around each cell (after the
        background plane) that the fitted cell explains (with refinement).
    model_radius_um : ndarray or None, shape (n,)
        Radius of the ball model each cell was fitted with: ``radius_um``
        (r*), or ``small_radius_um`` for a cell that the r* ball explained
        poorly and the small ball better (with refinement).
    """

    x_um: np.ndarray
    y_um: np.ndarray
    z_um: np.ndarray
    brightness: np.ndarray
    score: np.ndarray
    settings: Settings
    timings_s: dict = field(default_factory=dict)
    lightfield: LightField | None = None
    foreground: LightField | None = None
    coef_h: np.ndarray | None = None
    coef_v: np.ndarray | None = None
    candidates: np.ndarray | None = None
    csc_info: dict = field(default_factory=dict)
    explained: np.ndarray | None = None
    model_radius_um: np.ndarray | None = None
    dictionary: dictionary.Dictionary | None = None

    def __len__(self) -> int:
        return len(self.x_um)

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) array of (x, y, z) in um."""
        return np.column_stack([self.x_um, self.y_um, self.z_um])

    def table(self) -> dict[str, np.ndarray]:
        return {
            "x_um": self.x_um,
            "y_um": self.y_um,
            "z_um": self.z_um,
            "brightness": self.brightness,
            "score": self.score,
        }


# ----------------------------------------------------------------------------- input checks
def check_frame(
    raw: np.ndarray, settings: Settings, saturation_adu: float | None = None
) -> np.ndarray:
    """Refuse frames no localization can use; return photons (float32).

    ``saturation_adu`` is the camera's largest value (default: the integer
    dtype's maximum); more than 1 % of pixels there is refused.
    """
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise InputError(f"the frame has shape {raw.shape}; expected one 2-D frame (rows, cols)")
    if not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise InputError(f"the frame has dtype {raw.dtype}; expected integer or real pixels")
    if np.issubdtype(raw.dtype, np.floating) and not np.all(np.isfinite(raw)):
        raise InputError("the frame contains NaN or infinite pixels; fix or drop the frame")
    lo, hi = float(raw.min()), float(raw.max())
    if hi <= 0:
        raise InputError("the frame is all zero; nothing to localize")
    if hi == lo:
        raise InputError(f"the frame is uniform ({hi:g} everywhere); nothing to localize")
    sat = saturation_adu
    if sat is None and np.issubdtype(raw.dtype, np.integer):
        sat = float(np.iinfo(raw.dtype).max)
    if sat is not None:
        if hi >= sat and np.mean(raw >= sat) > 0.01:
            raise InputError(
                f"{100 * np.mean(raw >= sat):.1f} % of the pixels are saturated ({sat:g}); "
                "lower the exposure or the excitation"
            )
    if lo < 0 and np.mean(raw < 0) > 0.01 and settings.offset_adu > 0:
        raise InputError(
            "the frame has negative pixels although a camera offset is subtracted; "
            "pass offset_adu=0 (--offset-adu 0) for offset-corrected frames"
        )
    photons = (raw.astype(np.float32) - np.float32(settings.offset_adu)) * np.float32(
        settings.gain_e_per_adu
    )
    return photons


def check_structure(lf: LightField, max_ratio: float = 0.5) -> None:
    """Refuse a light field whose micro-images do not show the pupil.

    On the right grid, light reaches a micro-image only inside the image of
    the objective's pupil (a disc filling 80 % of the lenslet for the paper);
    the corners outside it stay dark. With no lenslet structure, a grid that
    does not fit the image, or an unsubtracted camera offset, the mean
    micro-image's corners are about as bright as its centre.
    """
    n = lf.n_angular
    prof = lf.data[:, :, lf.mask].mean(axis=2)
    c = (n - 1) / 2.0
    ii, jj = np.meshgrid(np.arange(n) - c, np.arange(n) - c, indexing="ij")
    rad = np.hypot(ii, jj) / (n / 2.0)
    fill = lf.optics.micro_image_fill
    inner = prof[rad <= 0.6 * fill].mean()
    outer = prof[rad >= min(fill + 0.25, 1.3)].mean()
    if not inner > 0:
        raise InputError(
            "the micro-images hold no light inside the pupil; check the grid, the camera "
            "offset and the optics"
        )
    if outer > max_ratio * inner:
        raise InputError(
            f"the frame shows no micro-images on this grid (corners {outer / inner:.0%} as "
            "bright as the pupil); check the grid or white image, and the camera offset"
        )


# ----------------------------------------------------------------------------- EPIs and CSC
def epi_signals(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal ``(K, N, L)`` and vertical ``(L, N, K)`` EPIs, summed over the other angle."""
    h = np.ascontiguousarray(data.sum(axis=0).transpose(1, 0, 2))  # (K, N_j, L)
    v = np.ascontiguousarray(data.sum(axis=1).transpose(2, 0, 1))  # (L, N_i, K)
    return h, v


def _fast_length(n: int) -> int:
    m = n
    while True:
        r = m
        for p in (2, 3, 5):
            while r % p == 0:
                r //= p
        if r == 1:
            return m
        m += 1


def code_epis(
    signals: list[np.ndarray], dic: dictionary.Dictionary, settings: Settings
) -> tuple[list[np.ndarray], dict]:
    """CSC of each batch of EPIs (shared ``lam``); coefficients in photons ``(B, L, M)``."""
    h = dic.centre
    atoms = dic.atoms.astype(np.float32)
    padded = []
    for s in signals:
        n = s.shape[2]
        p = _fast_length(n + 2 * h)
        buf = np.zeros((s.shape[0], s.shape[1], p), dtype=np.float32)
        buf[:, :, h : h + n] = s
        padded.append(buf)
    lmax = max(csc.lambda_max(p, atoms) for p in padded)
    if not lmax > 0:
        raise InputError(
            "no EPI correlates positively with any atom: the frame holds no light-field "
            "signal (check the grid, the offset and the optics)"
        )
    lam = settings.lam_rel * lmax
    out, info = [], {"lam": lam, "iterations": [], "converged": []}
    scale = np.where(dic.norms > 0, dic.norms, 1.0)
    for p, s in zip(padded, signals, strict=True):
        res = csc.cbpdn(p, atoms, lam, tol=settings.csc_tol, max_iter=settings.csc_max_iter)
        coef = np.asarray(res.coef)[:, :, h : h + s.shape[2]]  # (B, M, L)
        out.append(np.ascontiguousarray(coef.transpose(0, 2, 1)) / scale[None, None, :])
        info["iterations"].append(res.iterations)
        info["converged"].append(bool(res.converged))
    return out, info


# ----------------------------------------------------------------------------- detection
def detect(
    coef_h: np.ndarray,
    coef_v: np.ndarray | None,
    depths_um: np.ndarray,
    threshold: float,
    merge_lenslets: float = 2.0,
    merge_um: float = 8.0,
) -> np.ndarray:
    """Candidates from the coefficient volumes ``(K, L, M)``.

    Local maxima of the score above ``threshold`` times the strongest; a
    candidate within ``merge_lenslets`` laterally and ``merge_um`` in depth of
    a stronger one is the same cell and is dropped.

    Returns
    -------
    ndarray, shape (n, 5)
        Fractional lenslet row, column (LF indices), depth (um), score
        (relative to the strongest) and a brightness estimate (photons).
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
        return np.zeros((0, 5))
    wz = max(1, int(round(6.0 / step)))
    peaks = (score == ndimage.maximum_filter(score, size=(3, 3, 2 * wz + 1), mode="constant")) & (
        score > threshold * top
    )
    idx = np.argwhere(peaks)
    kk, ll, mm = score.shape
    out = []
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
        out.append((kc, lc, zc, float(score[k, l, m]) / top, b))
    out = np.array(out, dtype=float).reshape(-1, 5)
    out = out[np.argsort(-out[:, 3])]
    return _suppress(out, merge_lenslets, merge_um)


def _suppress(cands: np.ndarray, lateral: float, axial: float) -> np.ndarray:
    """Greedy non-maximum suppression: drop candidates near a stronger one (one cell
    lights up the EPIs of several neighbouring rows and columns)."""
    keep: list[int] = []
    for i in range(len(cands)):
        ok = True
        for j in keep:
            d_lat = math.hypot(cands[i, 0] - cands[j, 0], cands[i, 1] - cands[j, 1])
            if d_lat <= lateral and abs(cands[i, 2] - cands[j, 2]) <= axial:
                ok = False
                break
        if ok:
            keep.append(i)
    return cands[keep]


# ----------------------------------------------------------------------------- refinement
class _Fitter:
    """Continuous fit of cells to a decoded light field (see the module docstring).

    Works on the rectified image (``[k q + i, l q + j]``, the layout the
    patterns are rendered in), so windows are plain 2-D slices.
    """

    def __init__(self, lf: LightField, stack, read_var: float = 3.0) -> None:
        self.lf = lf
        self.stack = stack
        n = lf.n_angular
        self.q = n
        kk, ll = lf.mask.shape
        self.shape_kl = (kk, ll)
        self.data = lf.data.transpose(2, 0, 3, 1).reshape(kk * n, ll * n).astype(np.float64)
        mask_img = np.repeat(np.repeat(lf.mask, n, axis=0), n, axis=1)
        self.eff = lf.optics.collection_efficiency
        self.p = lf.optics.lenslet_pitch_specimen_um
        prof = lf.data[:, :, lf.mask].mean(axis=2).astype(np.float64)
        self.profile = prof / max(float(prof.max()), 1e-12)  # mean micro-image (i, j)
        self.sqrt_w = np.sqrt(1.0 / (np.clip(self.data, 0, None) + read_var)) * mask_img
        self.valid = mask_img
        self.model = np.zeros_like(self.data)
        self.z_lo = float(stack.depths_um[0])
        self.z_hi = float(stack.depths_um[-1])

    def _window(self, z: float, k: int, l: int):
        reach = int(self.stack.radius_lenslets[int(np.argmin(np.abs(self.stack.depths_um - z)))])
        reach = max(reach, 2)
        kk, ll = self.shape_kl
        k0, k1 = max(k - reach, 0), min(k + reach + 1, kk)
        l0, l1 = max(l - reach, 0), min(l + reach + 1, ll)
        return reach, (k0, k1, l0, l1)

    def _nodes(self, theta, box, out):
        """The 8 lattice-node patterns around ``theta`` cropped to the window, their
        trilinear weights ``w`` (8,) and the weights' derivatives ``dw`` (3, 8) in x, y, z."""
        st = self.stack
        n = len(st.offsets_um)
        h = self.p / n
        c = (n - 1) / 2.0
        d = st.depths_um
        dz = float(d[1] - d[0])
        gx, gy = theta[0] / h + c, theta[1] / h + c
        mz = (theta[2] - d[0]) / dz
        ix0, iy0 = math.floor(gx), math.floor(gy)
        iz0 = min(max(math.floor(mz), 0), len(d) - 2)
        fx, fy, fz = gx - ix0, gy - iy0, mz - iz0
        k0, k1, l0, l1 = box
        q = self.q
        first = self.lf.first_lenslet
        ok, ol = k0 + first[0], l0 + first[1]  # frame lenslet of the window's corner
        hh, ww = (k1 - k0) * q, (l1 - l0) * q
        out[:] = 0.0
        w = np.empty(8)
        dw = np.empty((3, 8))
        i = 0
        for ddz in (0, 1):
            wz, dwz = (1.0 - fz, -1.0 / dz) if ddz == 0 else (fz, 1.0 / dz)
            for ddy in (0, 1):
                wy, dwy = (1.0 - fy, -1.0 / h) if ddy == 0 else (fy, 1.0 / h)
                for ddx in (0, 1):
                    wx, dwx = (1.0 - fx, -1.0 / h) if ddx == 0 else (fx, 1.0 / h)
                    w[i] = wz * wy * wx
                    dw[:, i] = (dwx * wy * wz, wx * dwy * wz, wx * wy * dwz)
                    m, ly, lx = iz0 + ddz, iy0 + ddy, ix0 + ddx
                    pat = st.pattern(m, ly % n, lx % n)
                    r = int(st.radius_lenslets[m])
                    top = (ly // n - ok - r) * q
                    left = (lx // n - ol - r) * q
                    ph, pw = pat.shape
                    r0, c0 = max(top, 0), max(left, 0)
                    r1, c1 = min(top + ph, hh), min(left + pw, ww)
                    if r1 > r0 and c1 > c0:
                        out[i].reshape(hh, ww)[r0:r1, c0:c1] = pat[
                            r0 - top : r1 - top, c0 - left : c1 - left
                        ]
                    i += 1
        return w, dw

    def fit(
        self, x_l: float, y_l: float, z: float, own: np.ndarray | None, own_box, iters=6,
        screen: float = 0.0,
    ):  # fmt: skip
        """Fit one cell; returns (x_l, y_l, z, brightness, snr, box, own_model, explained).

        ``screen``: if the brightness at the starting position is less significant
        than this (brightness / standard error), the position is not iterated.
        """
        first = self.lf.first_lenslet
        q = self.q
        kc = int(round(y_l / self.p)) - first[0]
        lc = int(round(x_l / self.p)) - first[1]
        kk, ll = self.shape_kl
        kc = min(max(kc, 0), kk - 1)
        lc = min(max(lc, 0), ll - 1)
        reach, box = self._window(z, kc, lc)
        k0, k1, l0, l1 = box
        rows, cols_ = slice(k0 * q, k1 * q), slice(l0 * q, l1 * q)
        d = self.data[rows, cols_] - self.model[rows, cols_]
        if own is not None:  # add back this cell's own previous model where the boxes overlap
            ok0, ok1, ol0, ol1 = own_box
            a0, a1 = max(k0, ok0), min(k1, ok1)
            b0, b1 = max(l0, ol0), min(l1, ol1)
            if a1 > a0 and b1 > b0:
                d[(a0 - k0) * q : (a1 - k0) * q, (b0 - l0) * q : (b1 - l0) * q] += own[
                    (a0 - ok0) * q : (a1 - ok0) * q, (b0 - ol0) * q : (b1 - ol0) * q
                ]
        sw = self.sqrt_w[rows, cols_].ravel()
        dv = d.ravel() * sw
        prof = np.tile(self.profile, (k1 - k0, l1 - l0))
        gk = np.repeat(np.arange(k0, k1) - kc, q).astype(float)[:, None]
        gl = np.repeat(np.arange(l0, l1) - lc, q).astype(float)[None, :]
        bgm = np.empty((3, dv.size))
        bgm[0] = prof.ravel() * sw
        bgm[1] = (prof * gk).ravel() * sw
        bgm[2] = (prof * gl).ravel() * sw
        g_bb = bgm @ bgm.T
        b_d = bgm @ dv
        lo = np.array([x_l - 1.5 * self.p, y_l - 1.5 * self.p, self.z_lo])
        hi = np.array([x_l + 1.5 * self.p, y_l + 1.5 * self.p, self.z_hi])
        n_valid = int(self.valid[rows, cols_].sum())
        nodes = np.empty((8, dv.size))
        z_hi = min(hi[2], float(self.stack.depths_um[-1]) - 1e-9)
        hi[2] = z_hi

        def solve(theta, derivatives=False):
            w, dw = self._nodes(theta, box, nodes)
            sv = (w @ nodes) * sw
            gram = np.empty((4, 4))
            gram[0, 0] = sv @ sv
            gram[0, 1:] = gram[1:, 0] = bgm @ sv
            gram[1:, 1:] = g_bb
            rhs = np.r_[sv @ dv, b_d]
            sc = np.sqrt(np.clip(np.diag(gram), 1e-300, None))  # equilibrate the columns
            ginv = np.linalg.pinv(gram / np.outer(sc, sc), rcond=1e-10) / np.outer(sc, sc)
            coef = ginv @ rhs
            r = dv - coef[0] * sv - coef[1:] @ bgm
            if not derivatives:
                return r, coef, sv, gram, None
            # Kaufman's variable-projection Jacobian: the derivative of the model,
            # projected off the linear columns [sv, background]
            g = coef[0] * ((dw @ nodes) * sw[None, :])  # (3, n)
            amat = np.vstack([sv[None, :], bgm])  # (4, n)
            jac = g - (g @ amat.T) @ ginv @ amat  # d(model)/d(theta), projected
            return r, coef, sv, gram, jac

        theta = np.clip(np.array([x_l, y_l, z], float), lo, hi)
        r0, c0, _, a0, jac = solve(theta, True)
        cost = float(r0 @ r0)
        mu = 1e-3
        if screen > 0:
            try:
                cov0 = np.linalg.inv(a0) * max(cost / max(n_valid - 7, 1), 1.0)
                if c0[0] < screen * math.sqrt(max(cov0[0, 0], 1e-30)):
                    iters = 0
            except np.linalg.LinAlgError:
                iters = 0
        for _ in range(iters):
            gvec = -(jac @ r0)  # gradient of cost/2 is -J r (r = data - model)
            hmat = jac @ jac.T
            improved = False
            for _try in range(4):
                try:
                    delta = -np.linalg.solve(hmat + mu * np.diag(np.diag(hmat) + 1e-12), gvec)
                except np.linalg.LinAlgError:
                    break
                tn = np.clip(theta + delta, lo, hi)
                rn, cn, _, an, jn = solve(tn, True)
                cn_cost = float(rn @ rn)
                if cn_cost < cost:
                    step = np.abs(tn - theta)
                    theta, r0, c0, a0, jac, cost = tn, rn, cn, an, jn, cn_cost
                    mu = max(mu / 3.0, 1e-6)
                    improved = True
                    break
                mu *= 4.0
            if not improved or np.all(step < 0.02):
                break
        w0, _ = self._nodes(theta, box, nodes)
        src0 = (w0 @ nodes).reshape((k1 - k0) * q, (l1 - l0) * q)
        # brightness and its standard error (weighted least squares)
        try:
            cov = np.linalg.inv(a0) * max(cost / max(n_valid - 7, 1), 1.0)
            se = math.sqrt(max(cov[0, 0], 1e-30))
        except np.linalg.LinAlgError:
            se = float("inf")
        beta = float(c0[0])
        own_model = beta * src0
        # how well the cell explains the light where it should be: over the pixels that
        # hold its brightest 80 % of light, the fraction of the weighted variation around the
        # background, beyond the noise, that the fitted cell accounts for
        sv = src0.ravel()
        order = np.argsort(sv)[::-1]
        csum = np.cumsum(sv[order])
        sel = order[: int(np.searchsorted(csum, 0.8 * csum[-1])) + 1]
        bgfit = c0[1:] @ bgm[:, sel]
        rb = dv[sel] - bgfit
        rr = r0[sel]
        # residuals are weighted to about unit variance: take the noise's share (one per
        # pixel) out of both sums, so a dim cell is not penalised for its photon noise
        ns = float(len(sel))
        explained = 1.0 - max(float(rr @ rr) - ns, 0.0) / max(float(rb @ rb) - ns, 1e-30)
        return theta[0], theta[1], theta[2], beta * self.eff, beta / se, box, own_model, explained

    def add(self, model: np.ndarray, box, sign: float = 1.0) -> None:
        k0, k1, l0, l1 = box
        q = self.q
        self.model[k0 * q : k1 * q, l0 * q : l1 * q] += sign * model


def _lf_to_lenslet_um(lf: LightField, k: np.ndarray, l: np.ndarray, p: float):
    return (np.asarray(l) + lf.first_lenslet[1]) * p, (np.asarray(k) + lf.first_lenslet[0]) * p


def _lenslet_um_to_sensor(lf: LightField, x_l: np.ndarray, y_l: np.ndarray):
    p = lf.optics.lenslet_pitch_specimen_um
    r, c = lf.grid.lenslet_to_sensor(np.asarray(y_l) / p, np.asarray(x_l) / p)
    return sensor_px_to_specimen(lf.optics, r, c)


def refine(
    lf: LightField,
    candidates: np.ndarray,
    stack,
    settings: Settings,
    progress: bool = False,
    small_stack=None,
) -> np.ndarray:
    """Fit the candidates.

    Returns rows (x_l, y_l, z, brightness, snr, explained, radius) in the lenslet
    frame. With ``small_stack`` (balls of ``settings.small_radius_um``), a
    significant fit that the r* ball explains poorly is fitted again as a small
    cell, and the better explained of the two is kept.
    """
    fitter = _Fitter(lf, stack)
    p = lf.optics.lenslet_pitch_specimen_um
    x0, y0 = _lf_to_lenslet_um(lf, candidates[:, 0], candidates[:, 1], p)
    state = [
        [float(x0[i]), float(y0[i]), float(candidates[i, 2]), None, None, 0.0, 0.0, 0.0]
        for i in range(len(candidates))
    ]
    order = np.argsort(-candidates[:, 4]) if len(candidates) else np.zeros(0, int)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(order) * settings.refine_passes, desc="refining cells", unit="cell")
    for npass in range(settings.refine_passes):
        if npass:  # later passes: only plausible cells whose windows overlap another's
            boxes = [st[4] for st in state]
            plausible = [j for j in range(len(state)) if state[j][6] >= 0.5 * settings.min_snr]
            crowded = [
                i for i in order
                if state[i][6] >= 0.5 * settings.min_snr
                and any(j != i and _overlap(boxes[i], boxes[j]) for j in plausible)
            ]  # fmt: skip
            if bar is not None:
                bar.update(len(order) - len(crowded))
            order = np.array(crowded, dtype=int)
        for i in order:
            x, y, z, own, box = state[i][:5]
            # candidates far from significant where they start (noise, in a dim frame:
            # hundreds of them) are not iterated; they are dropped by min_snr below
            xn, yn, zn, b, snr, nbox, model, expl = fitter.fit(
                x, y, z, own, box, screen=0.5 * settings.min_snr
            )
            if own is not None:
                fitter.add(own, box, -1.0)
            fitter.add(model, nbox, 1.0)
            state[i] = [xn, yn, zn, model, nbox, b, snr, expl]
            if bar is not None:
                bar.update(1)
        order = np.argsort([-s[5] for s in state]) if state else order
    if bar is not None:
        bar.close()
    radius = np.full(len(state), settings.radius_um)
    if small_stack is not None:
        big = fitter.stack
        fitter.stack = small_stack
        for i, st in enumerate(state):
            if st[7] >= settings.min_explained or st[6] < settings.min_snr:
                continue
            x, y, z, own, box = st[:5]
            xn, yn, zn, b, snr, nbox, model, expl = fitter.fit(x, y, z, own, box)
            if expl > st[7]:
                fitter.add(own, box, -1.0)
                fitter.add(model, nbox, 1.0)
                state[i] = [xn, yn, zn, model, nbox, b, snr, expl]
                radius[i] = settings.small_radius_um
        fitter.stack = big
    rows = np.array([[s[0], s[1], s[2], s[5], s[6], s[7]] for s in state], dtype=float)
    return np.column_stack([rows.reshape(-1, 6), radius])


def _overlap(a, b) -> bool:
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def _prune(rows: np.ndarray, min_snr: float, min_explained: float, merge_um: float) -> np.ndarray:
    """Drop insignificant or poorly explained fits and fits that landed on a brighter cell."""
    keep = (rows[:, 4] >= min_snr) & (rows[:, 3] > 0) & (rows[:, 5] >= min_explained)
    rows = rows[keep]
    rows = rows[np.argsort(-rows[:, 3])]
    out: list[np.ndarray] = []
    for r in rows:
        if out and np.min(np.linalg.norm(np.array(out)[:, :3] - r[:3], axis=1)) < merge_um:
            continue
        out.append(r)
    return np.array(out).reshape(-1, rows.shape[1])


# ----------------------------------------------------------------------------- the pipeline
class _Models:
    """Dictionary and source stack, built once per settings and optics."""

    def __init__(
        self,
        optics: Microscope,
        settings: Settings,
        progress: bool = False,
        dic: dictionary.Dictionary | None = None,
    ) -> None:
        depths = settings.depths_um
        r = settings.radius_um if settings.kind == "ball" else 0.0
        self.stack = None
        self.stack_dict = None
        t = time.perf_counter()
        if dic is not None:
            self.dictionary = _checked_dictionary(dic, optics, settings)
        else:
            if settings.kind != "ray":
                self.stack_dict = dictionary.source_stack(optics, depths, r, progress=progress)
            self.dictionary = dictionary.build_dictionary(
                optics, depths, kind=settings.kind, radius_um=settings.radius_um,
                stack=self.stack_dict, progress=progress,
            )  # fmt: skip
        self.small_stack = None
        if settings.refine:
            if settings.kind == "ball" and self.stack_dict is not None:
                self.stack = self.stack_dict
            else:  # the fit always uses balls of r*, whatever the atoms
                self.stack = dictionary.source_stack(
                    optics, depths, settings.radius_um, progress=progress
                )
            if settings.small_radius_um is not None:
                self.small_stack = dictionary.source_stack(
                    optics, depths, settings.small_radius_um, progress=progress
                )
        self.seconds = time.perf_counter() - t


def _checked_dictionary(
    dic: dictionary.Dictionary, optics: Microscope, settings: Settings
) -> dictionary.Dictionary:
    """A user's dictionary: the same optics, covering the depths; its atoms in that range."""
    from .psf import _PSF_FIELDS

    diff = [f for f in _PSF_FIELDS if getattr(dic.optics, f) != getattr(optics, f)]
    if diff:
        raise InputError(
            f"the dictionary was built for other optics ({', '.join(diff)} differ); "
            "build one for this microscope with `lfmloc dictionary`"
        )
    dic.check_depths(settings.depth_min_um, settings.depth_max_um)
    keep = (dic.depths_um >= settings.depth_min_um - 1e-9) & (
        dic.depths_um <= settings.depth_max_um + 1e-9
    )
    return dictionary.Dictionary(
        dic.atoms[keep], dic.depths_um[keep], dic.norms[keep], dic.kind, dic.radius_um, dic.optics
    )


def _one_blas_thread():
    """The CSC and the fit make thousands of small matrix products: BLAS threads only add
    synchronisation, and on a loaded machine they make those products 30-60 x slower."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a declared dependency
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def localize_lightfield(
    lf: LightField,
    settings: Settings | None = None,
    *,
    models: _Models | None = None,
    progress: bool = False,
    keep_intermediate: bool = True,
) -> Localization:
    """Localize cells in a decoded light field (steps 2 to 5 of the module docstring)."""
    with _one_blas_thread():
        return _localize_lightfield(lf, settings, models, progress, keep_intermediate)


def _localize_lightfield(lf, settings, models, progress, keep_intermediate) -> Localization:
    settings = Settings() if settings is None else settings
    timings: dict[str, float] = {}
    if models is None:
        models = _Models(lf.optics, settings, progress)
        timings["dictionary"] = models.seconds
    dic = models.dictionary
    dic.check_depths(settings.depth_min_um, settings.depth_max_um)
    check_structure(lf)
    if dic.atoms.shape[1] != lf.n_angular:
        raise InputError(
            f"the dictionary has {dic.atoms.shape[1]} angular samples but the light field "
            f"{lf.n_angular}; build the dictionary for these optics"
        )
    t = time.perf_counter()
    if settings.purify == "svd":
        fg, _bg = purify.purify_svd(lf, rank=settings.purify_rank)
    elif settings.purify == "rpca":
        fg, _bg = purify.purify_rpca(lf)
    elif settings.purify == "highpass":
        fg, _bg = purify.purify_highpass(lf, settings.highpass_sigma_um)
    elif settings.purify == "svd+highpass":
        fg, _bg = purify.purify_svd(lf, rank=settings.purify_rank)
        fg, _bg = purify.purify_highpass(fg, settings.highpass_sigma_um)
    else:
        fg = lf
    timings["purify"] = time.perf_counter() - t
    t = time.perf_counter()
    sh, sv = epi_signals(fg.data)
    batches = [sh] if settings.epis == "horizontal" else [sh, sv]
    coefs, info = code_epis(batches, dic, settings)
    coef_h = coefs[0]  # (K, L, M)
    coef_v = coefs[1].transpose(1, 0, 2) if len(coefs) > 1 else None  # (L, K, M) -> (K, L, M)
    timings["csc"] = time.perf_counter() - t
    t = time.perf_counter()
    cands = detect(coef_h, coef_v, dic.depths_um, settings.threshold)
    timings["detect"] = time.perf_counter() - t
    t = time.perf_counter()
    p = lf.optics.lenslet_pitch_specimen_um
    if settings.refine and len(cands):
        rows = refine(lf, cands, models.stack, settings, progress, models.small_stack)
        rows = _prune(rows, settings.min_snr, settings.min_explained, settings.merge_um)
        x, y = _lenslet_um_to_sensor(lf, rows[:, 0], rows[:, 1])
        z, bright, score = rows[:, 2], rows[:, 3], rows[:, 4]
        explained, model_radius = rows[:, 5], rows[:, 6]
    else:
        # the paper's positions: coefficient-weighted centroids on the lenslet and depth grids
        xl, yl = _lf_to_lenslet_um(lf, cands[:, 0], cands[:, 1], p)
        x, y = _lenslet_um_to_sensor(lf, xl, yl)
        z, bright, score = cands[:, 2], cands[:, 4], cands[:, 3]
        order = np.argsort(-bright)
        x, y, z, bright, score = x[order], y[order], z[order], bright[order], score[order]
    timings["refine"] = time.perf_counter() - t
    res = Localization(
        np.asarray(x, float), np.asarray(y, float), np.asarray(z, float),
        np.asarray(bright, float), np.asarray(score, float), settings, timings,
    )  # fmt: skip
    res.csc_info = info
    if settings.refine and len(cands):
        res.explained = explained
        res.model_radius_um = model_radius
    if keep_intermediate:
        res.lightfield, res.foreground = lf, fg
        res.coef_h, res.coef_v, res.candidates = coef_h, coef_v, cands
        res.dictionary = dic
    return res


def localize(
    raw: np.ndarray,
    optics: Microscope,
    grid: LensletGrid,
    settings: Settings | None = None,
    *,
    models: _Models | None = None,
    progress: bool = False,
    keep_intermediate: bool = True,
    saturation_adu: float | None = None,
) -> Localization:
    """Localize the cells in one raw frame.

    Parameters
    ----------
    raw : ndarray, shape (rows, cols)
        Camera frame in ADU (``settings.offset_adu`` and
        ``settings.gain_e_per_adu`` turn it into photons).
    optics : Microscope
        The sensor shape is taken from the frame.
    grid : LensletGrid
        From :func:`lfmloc.calibrate.calibrate_grid`.
    settings : Settings, optional
        Default :class:`Settings` (lfmloc's pipeline); :func:`paper_settings`
        for the paper's.
    models : optional
        Dictionary and patterns from an earlier call with the same optics and
        settings (:func:`prepare`), to skip rebuilding them per frame.
    progress : bool
        Progress bars.
    keep_intermediate : bool
        Keep the light fields and coefficients in the result (for figures).
    saturation_adu : float, optional
        The camera's saturation level (:func:`check_frame`).

    Returns
    -------
    Localization
    """
    settings = Settings() if settings is None else settings
    t0 = time.perf_counter()
    photons = check_frame(raw, settings, saturation_adu)
    if tuple(grid.lenslets) != (0, 0):
        expected = grid.recentred(tuple(photons.shape)).lenslets
        if tuple(expected) != tuple(grid.lenslets):
            raise InputError(
                f"the grid describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets but the "
                f"{photons.shape[0]} x {photons.shape[1]} px frame holds {expected[0]} x "
                f"{expected[1]}; calibrate a grid for this sensor (or crop)"
            )
    sized = optics.replace(sensor_shape_px=tuple(photons.shape))
    t = time.perf_counter()
    lf = rectify(photons, sized, grid)
    t_rect = time.perf_counter() - t
    res = localize_lightfield(
        lf, settings, models=models, progress=progress, keep_intermediate=keep_intermediate
    )
    res.timings_s = {"rectify": t_rect, **res.timings_s}
    res.timings_s["total"] = time.perf_counter() - t0
    return res


def prepare(
    optics: Microscope,
    settings: Settings | None = None,
    progress: bool = False,
    dictionary: dictionary.Dictionary | None = None,
):
    """Build (or load from the cache) the dictionary and the fit's patterns once.

    ``dictionary``: use this one (from :func:`lfmloc.dictionary.build_dictionary`
    or ``lfmloc dictionary``) instead; it must be for the same optics and
    cover the settings' depth range (its atoms outside the range are dropped).
    """
    return _Models(optics, Settings() if settings is None else settings, progress, dictionary)
