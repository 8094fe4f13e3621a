"""The continuous fit of one cell to the decoded light field.

Each cell's position ``theta = (x, y, z)`` (lenslet frame, um) is fitted by
weighted least squares over a window of lenslets that holds its light::

    minimise over theta:  sum_p w_p (d_p - beta s_p(theta) - B_p(c))^2
    w_p = 1 / (max(d_p, 0) + read_variance)

where ``d`` is the rectified light field (photons per rectified pixel) minus
the other cells' fitted light, ``s(theta)`` the light field of the fit's
source (a ball of radius ``r*``, or a point) per emitted photon, ``beta``
its emitted photons, and ``B(c) = (c_0 + c_1 dk + c_2 dl) m + c_3`` a local
background: the frame's mean micro-image ``m`` times a plane over the
window's lenslets (diffuse light fills the pupil's image), plus a constant
(stray light reaching the gaps between micro-images, or an error in the
camera offset). The linear parameters ``(beta, c)`` are solved exactly at
every ``theta`` (variable projection), so the problem handed to
:func:`scipy.optimize.least_squares` (trust-region reflective, with bounds)
has three unknowns; its Jacobian is Kaufman's variable-projection Jacobian,
from the analytic derivatives of the trilinear interpolation of ``s`` on the
source stack's lattice (:func:`lfmloc.forward.source_stack`).

With a fitted radius (:meth:`CellFitter.use_radii`) ``theta = (x, y, z, r)``
and ``s(theta)`` is interpolated linearly in ``r`` between the ball stacks
of the two radii that bracket it (16 lattice nodes)::

    s(x, y, z, r) = (1 - t) s_a(x, y, z) + t s_b(x, y, z),  t = (r - r_a) / (r_b - r_a)

a mixture of two balls, which follows a ball of radius ``r`` to 5-8 %
relative L2 for stacks 3 um apart where a single ball of the wrong size is
15-60 % off (:attr:`lfmloc.localize.settings.Settings.radius_step_rel`).

Bounds: +-1.5 lenslets laterally around the starting position, the source
stack's depths in ``z``, the stacks' radii in ``r``.

The standard errors come from the full covariance of all the parameters:
the larger, per parameter, of the model's ``(J^T W J)^-1`` inflated by the
reduced chi-square when it is above one, and the cluster-robust (sandwich)
covariance ``A^-1 (sum_g s_g s_g^T) A^-1`` with ``A = J^T W J`` and ``s_g``
the score of lenslet ``g`` (the weighted residuals times the Jacobian, summed
over its pixels). A model that does not explain the data must not claim the
noise's precision: where it errs, the lenslets disagree about the
parameters, coherently within each lenslet, and the sandwich sees it. On
benchmarks/bench_mismatch.py's frames, with this and the noise-scaled
detection together (docs/benchmarks/index.md), the fraction of errors within one
sigma rose from 0.54 to 0.65 on pyolaf-made frames and from 0.25 to 0.42
under 1 rad of spherical aberration. These are the fit's own: the
:class:`~lfmloc.localize.pipeline.Localization` adds to ``z`` the error every
cell shares, which no fit can see (:meth:`lfmloc.optics.Microscope.depth_sigma_um`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from .. import forward
from ..decode.lightfield import LightField

__all__ = ["CellFit", "CellFitter", "WindowProblem", "explained_fraction"]

#: Lateral bound of the fit around its start, in lenslets.
LATERAL_REACH_LENSLETS = 1.5
#: Widths (lenslets) of the diffuse blobs a cell is compared with (:attr:`CellFit.blob_delta`).
BLOB_SIGMA_LENSLETS = (1.5, 3.0)


@dataclass(eq=False)
class CellFit:
    """The fit of one cell.

    Attributes
    ----------
    x_lenslet_um, y_lenslet_um, z_um : float
        Position in the lenslet frame (um at the specimen; lenslet ``(k, l)``
        of the grid is centred at ``(l p, k p)``), ``z > 0`` deeper.
    brightness : float
        Detected photons (emitted photons times the collection efficiency).
    brightness_sig : float
        Its standard error (photons), from the full covariance.
    x_sig_um, y_sig_um, z_sig_um : float
        Standard errors of the position (um).
    snr : float
        ``brightness`` over the standard error of the brightness with the
        position held at its fitted value (the significance of the cell).
    explained : float
        Fraction of the light's variation around the cell (beyond the noise)
        that the cell explains (:func:`explained_fraction`).
    radius_um : float
        Radius of the model it was fitted with (um): the fitted radius where the
        radius is a parameter.
    box : (int, int, int, int)
        Its window, lenslets ``k0:k1, l0:l1`` of the light field.
    model : ndarray, shape ((k1 - k0) N, (l1 - l0) N)
        Its fitted light on the rectified image over the window.
    chi2_red : float
        Reduced chi-square of the window's fit.
    nfev : int
        Model evaluations.
    blob_delta : float
        How much better the cell explains its window than a diffuse blob of light
        would (:meth:`WindowProblem.blob_cost`): the difference of the two fits'
        chi-squares, in units of the cell fit's reduced chi-square.
    radius_sig_um : float
        Standard error of a fitted radius (um); NaN where the radius was held.
    """

    x_lenslet_um: float
    y_lenslet_um: float
    z_um: float
    brightness: float
    brightness_sig: float
    x_sig_um: float
    y_sig_um: float
    z_sig_um: float
    snr: float
    explained: float
    radius_um: float
    box: tuple[int, int, int, int]
    model: np.ndarray
    chi2_red: float = 1.0
    nfev: int = 0
    blob_delta: float = math.inf
    radius_sig_um: float = math.nan


class CellFitter:
    """Fits cells one at a time to a light field, keeping the sum of their fitted light.

    Works on the rectified image (``[k N + i, l N + j]``, the layout the
    patterns are rendered in), so windows are plain 2-D slices.

    Parameters
    ----------
    lf : LightField
    stack : PatternStack
        The fit's source stack (pixel level).
    read_variance : float
        Read-noise variance in photons (``Camera.read_variance_photons``).
    radius_um : float
        Radius of ``stack``'s source (recorded in the fits).

    :meth:`use_radii` switches to a fitted radius.
    """

    def __init__(
        self, lf: LightField, stack: forward.PatternStack, read_variance: float, radius_um: float
    ) -> None:
        self.lf = lf
        n = lf.n_angular
        self.q = n
        kk, ll = lf.mask.shape
        self.shape_kl = (kk, ll)
        self.data = lf.rectified_image().astype(np.float64)
        mask_img = np.repeat(np.repeat(lf.mask, n, axis=0), n, axis=1)
        self.eff = lf.optics.collection_efficiency
        self.p = lf.optics.lenslet_pitch_specimen_um
        prof = lf.data[:, :, lf.mask].mean(axis=2).astype(np.float64)
        self.profile = prof / max(float(prof.max()), 1e-12)  # mean micro-image (i, j)
        var = np.clip(self.data, 0, None) + max(float(read_variance), 1e-3)
        self.sqrt_w = np.sqrt(1.0 / var) * mask_img
        self.valid = mask_img
        self.model = np.zeros_like(self.data)
        self.use(stack, radius_um)

    def use(self, stack: forward.PatternStack, radius_um: float) -> None:
        """Fit with another source stack from now on (e.g. the small ball), radius fixed."""
        self.use_radii([(float(radius_um), stack)])

    def use_radii(
        self,
        stacks: list[tuple[float, forward.PatternStack]] | tuple,
        start_um: float | None = None,
    ) -> None:
        """Fit the radius too, between the radii of these ``(radius_um, stack)`` pairs
        (increasing radii, stacks on the same lattice); one pair fixes the radius.
        ``start_um``: where fits start (default the middle radius), e.g. r*."""
        stacks = [(float(r), st) for r, st in stacks]
        if not stacks:
            raise ValueError("use_radii needs at least one (radius_um, stack)")
        radii = np.array([r for r, _ in stacks])
        if np.any(np.diff(radii) <= 0):
            raise ValueError(f"the stacks' radii {radii.tolist()} must increase")
        d0 = stacks[0][1].depths_um
        for _, st in stacks[1:]:
            if (
                st.depths_um.shape != d0.shape
                or not np.allclose(st.depths_um, d0)
                or len(st.offsets_um) != len(stacks[0][1].offsets_um)
            ):
                raise ValueError("the radius stacks must share one source lattice")
        self.stacks = [st for _, st in stacks]
        self.radii = radii
        start = float(np.median(radii)) if start_um is None else float(start_um)
        start = float(np.clip(start, radii[0], radii[-1]))
        self.stack = self.stacks[int(np.argmin(np.abs(radii - start)))]
        self.radius_um = start
        self.z_lo = float(d0[0])
        self.z_hi = float(d0[-1])

    @property
    def fits_radius(self) -> bool:
        """Whether the radius is a fitted parameter (more than one stack)."""
        return len(self.radii) > 1

    # ------------------------------------------------------------------ the model
    def window(
        self, z: float, k: int, l: int, radius_um: float | None = None
    ) -> tuple[int, int, int, int]:
        """Lenslets ``k0:k1, l0:l1`` holding the light of a source at depth ``z`` near (k, l):
        the reach of the smallest stack at least ``radius_um`` large (default the fitter's
        radius; the window is set where a fit starts, and a later pass starting from a
        larger fitted radius gets a larger one)."""
        m = int(np.argmin(np.abs(self.stacks[0].depths_um - z)))
        r = self.radius_um if radius_um is None else float(radius_um)
        j = min(int(np.searchsorted(self.radii, r - 1e-9)), len(self.radii) - 1)
        reach = max(int(self.stacks[j].radius_lenslets[m]), 2)
        kk, ll = self.shape_kl
        return max(k - reach, 0), min(k + reach + 1, kk), max(l - reach, 0), min(l + reach + 1, ll)

    @property
    def n_nodes(self) -> int:
        """Lattice-node patterns per evaluation: 8, or 16 with a fitted radius."""
        return 16 if self.fits_radius else 8

    def nodes(
        self, theta: np.ndarray, box, out: np.ndarray, memo: dict | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The lattice-node patterns around ``theta = (x, y, z[, r])`` cropped to the window
        (into ``out``, shape (:attr:`n_nodes`, window pixels)), their weights ``w`` and
        the weights' derivatives ``dw`` (4, n_nodes) in x, y, z (per um) and r (per um; 0
        when the radius is fixed). Fixed radius: the 8 trilinear nodes of the stack. Fitted
        radius: the 8 of each of the two stacks whose radii bracket ``r``, weighted
        ``1 - t`` and ``t``.

        ``memo`` (a dict kept with ``out``, e.g. per :class:`WindowProblem`): which nodes
        ``out`` holds, so that an evaluation in the same lattice cell as the last one (most
        of a fit's steps) does not copy its patterns again."""
        if not self.fits_radius:
            w, dw3 = self._nodes_one(self.stacks[0], theta, box, out, memo, 0)
            return w, np.vstack([dw3, np.zeros((1, 8))])
        radii = self.radii
        r = float(theta[3]) if len(theta) > 3 else self.radius_um
        j = int(min(max(np.searchsorted(radii, r, side="right") - 1, 0), len(radii) - 2))
        dr = float(radii[j + 1] - radii[j])
        t = min(max((r - float(radii[j])) / dr, 0.0), 1.0)
        wa, dwa = self._nodes_one(self.stacks[j], theta, box, out[:8], memo, 0)
        wb, dwb = self._nodes_one(self.stacks[j + 1], theta, box, out[8:], memo, 8)
        w = np.r_[(1.0 - t) * wa, t * wb]
        dw = np.zeros((4, 16))
        dw[:3, :8] = (1.0 - t) * dwa
        dw[:3, 8:] = t * dwb
        dw[3, :8] = -wa / dr
        dw[3, 8:] = wb / dr
        return w, dw

    def _nodes_one(
        self,
        st: forward.PatternStack,
        theta: np.ndarray,
        box,
        out: np.ndarray,
        memo: dict | None = None,
        slot: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The 8 trilinear nodes of one stack: patterns into ``out`` (8, n) unless ``memo``
        says ``out`` holds them already, ``w`` (8,) and ``dw`` (3, 8)."""
        n = len(st.offsets_um)
        h = self.p / n
        c = (n - 1) / 2.0
        d = st.depths_um
        dz = float(d[1] - d[0]) if len(d) > 1 else 1.0
        gx, gy = theta[0] / h + c, theta[1] / h + c
        mz = (theta[2] - d[0]) / dz
        ix0, iy0 = math.floor(gx), math.floor(gy)
        iz0 = min(max(math.floor(mz), 0), max(len(d) - 2, 0))
        fx, fy, fz = gx - ix0, gy - iy0, mz - iz0
        k0, k1, l0, l1 = box
        q = self.q
        first = self.lf.first_lenslet
        ok, ol = k0 + first[0], l0 + first[1]  # frame lenslet of the window's corner
        hh, ww = (k1 - k0) * q, (l1 - l0) * q
        key = (id(st), iz0, iy0, ix0, tuple(box))
        copy = memo is None or memo.get(slot) != key
        if copy:
            out[:] = 0.0
            if memo is not None:
                memo[slot] = key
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
                    if not copy:
                        i += 1
                        continue
                    m, ly, lx = min(iz0 + ddz, len(d) - 1), iy0 + ddy, ix0 + ddx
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

    def add(self, model: np.ndarray, box, sign: float = 1.0) -> None:
        """Add (``sign`` 1) or remove (-1) a cell's fitted light from the sum of the fits."""
        k0, k1, l0, l1 = box
        q = self.q
        self.model[k0 * q : k1 * q, l0 * q : l1 * q] += sign * model

    # ------------------------------------------------------------------ one cell
    def problem(
        self,
        x_l: float,
        y_l: float,
        z: float,
        previous: CellFit | None = None,
        *,
        radius_um: float | None = None,
        free_radius: bool = False,
    ) -> WindowProblem:
        """The least-squares problem of a cell near lenslet-frame ``(x_l, y_l, z)``: its
        window, the data there less the other cells' light (this cell's ``previous`` fit
        added back), the weights and the background columns. With ``free_radius`` its
        parameters are ``(x, y, z, r)``, else ``(x, y, z)`` with the radius held at
        ``radius_um`` (default the fitter's)."""
        first = self.lf.first_lenslet
        q = self.q
        kk, ll = self.shape_kl
        kc = min(max(int(round(y_l / self.p)) - first[0], 0), kk - 1)
        lc = min(max(int(round(x_l / self.p)) - first[1], 0), ll - 1)
        box = self.window(z, kc, lc, radius_um)
        k0, k1, l0, l1 = box
        rows, cols = slice(k0 * q, k1 * q), slice(l0 * q, l1 * q)
        d = self.data[rows, cols] - self.model[rows, cols]
        if previous is not None:  # add back this cell's own light where the windows overlap
            ok0, ok1, ol0, ol1 = previous.box
            a0, a1 = max(k0, ok0), min(k1, ok1)
            b0, b1 = max(l0, ol0), min(l1, ol1)
            if a1 > a0 and b1 > b0:
                d[(a0 - k0) * q : (a1 - k0) * q, (b0 - l0) * q : (b1 - l0) * q] += previous.model[
                    (a0 - ok0) * q : (a1 - ok0) * q, (b0 - ol0) * q : (b1 - ol0) * q
                ]
        sw = self.sqrt_w[rows, cols].ravel()
        prof = np.tile(self.profile, (k1 - k0, l1 - l0))
        gk = np.repeat(np.arange(k0, k1) - kc, q).astype(float)[:, None]
        gl = np.repeat(np.arange(l0, l1) - lc, q).astype(float)[None, :]
        bgm = np.empty((4, sw.size))
        bgm[0] = prof.ravel() * sw
        bgm[1] = (prof * gk).ravel() * sw
        bgm[2] = (prof * gl).ravel() * sw
        bgm[3] = sw  # a constant: uniform stray light, or an error in the camera offset
        n_valid = int(self.valid[rows, cols].sum())
        r = self.radius_um if radius_um is None else float(radius_um)
        return WindowProblem(self, box, d.ravel() * sw, sw, bgm, n_valid, r, free_radius)

    def fit(
        self,
        x_l: float,
        y_l: float,
        z: float,
        previous: CellFit | None = None,
        *,
        screen: float = 0.0,
        max_nfev: int = 15,
        radius_um: float | None = None,
        free_radius: bool | None = None,
    ) -> CellFit:
        """Fit one cell starting at lenslet-frame ``(x_l, y_l, z)``.

        ``previous``: this cell's earlier fit, whose light is in the sum of
        the fits and is added back before fitting. ``screen``: when the
        brightness at the starting position is less significant than this
        (brightness over its standard error), the position is not iterated
        (a cheap rejection of noise candidates). ``max_nfev``: model
        evaluations of the least-squares solver. ``radius_um``: the starting
        radius with a fitted radius (default ``previous``'s, else the middle
        stack's), or the radius held when ``free_radius`` is False (default:
        fitted whenever :attr:`fits_radius`).
        """
        free = self.fits_radius if free_radius is None else bool(free_radius) and self.fits_radius
        r0 = (
            radius_um
            if radius_um is not None
            else (previous.radius_um if previous is not None else self.radius_um)
        )
        r0 = float(np.clip(r0, self.radii[0], self.radii[-1]))
        prob = self.problem(x_l, y_l, z, previous, radius_um=r0, free_radius=free)
        reach = LATERAL_REACH_LENSLETS * self.p
        z_hi = self.z_hi - 1e-6 if self.z_hi > self.z_lo else self.z_hi
        lo = [x_l - reach, y_l - reach, self.z_lo]
        hi = [x_l + reach, y_l + reach, max(z_hi, self.z_lo + 1e-9)]
        start = [x_l, y_l, z]
        if free:
            lo.append(float(self.radii[0]))
            hi.append(float(self.radii[-1]))
            start.append(r0)
        lo, hi = np.array(lo), np.array(hi)
        theta0 = np.clip(np.array(start, float), lo, hi)
        sol0 = prob.solve(theta0)
        cost0 = float(sol0.r @ sol0.r)
        iterate = max_nfev > 0
        if screen > 0:
            se = prob.brightness_se(sol0)
            iterate &= sol0.coef[0] >= screen * se
        theta, nfev = theta0, 1
        if iterate:
            # the unknowns are the offsets from the start, so that xtol is in um
            start = np.clip(theta0, lo + 1e-6, hi - 1e-6)
            sol = least_squares(
                lambda u: prob.residual(start + u),
                np.zeros(len(start)),
                jac=lambda u: prob.jacobian(start + u),
                bounds=(lo - start, hi - start),
                method="trf",
                xtol=1e-3,
                ftol=1e-6,
                gtol=1e-8,
                max_nfev=max_nfev,
            )
            nfev = int(sol.nfev)
            if 2.0 * float(sol.cost) <= cost0:
                theta = start + sol.x
        return prob.result(theta, nfev)


@dataclass(frozen=True, eq=False)
class _Solution:
    """The linear solve at one ``theta``: weighted residual ``r``, linear coefficients
    ``coef = (beta, c0, c1, c2, c3)``, the weighted source ``sv``, the Gram matrix of the
    linear columns and its inverse, and ``g = d(beta s w) / d(theta)`` (3, n)."""

    r: np.ndarray
    coef: np.ndarray
    sv: np.ndarray
    gram: np.ndarray
    ginv: np.ndarray
    g: np.ndarray


class WindowProblem:
    """One cell's weighted least-squares problem in its window (the module docstring).

    ``residual(theta)`` is the weighted residual with the linear parameters
    solved exactly; ``jacobian(theta)`` its Kaufman variable-projection
    Jacobian (exact where the residual vanishes), shape (n, 3), or (n, 4) with
    ``free_radius`` (``theta = (x, y, z, r)``); otherwise the radius is held at
    ``radius_um``.
    """

    def __init__(
        self,
        fitter: CellFitter,
        box,
        dv,
        sw,
        bgm,
        n_valid: int,
        radius_um: float | None = None,
        free_radius: bool = False,
    ) -> None:
        self.fitter = fitter
        self.radius_um = fitter.radius_um if radius_um is None else float(radius_um)
        self.free_radius = bool(free_radius) and fitter.fits_radius
        self.n_free = 4 if self.free_radius else 3
        self.box = box
        self.dv = dv
        self.sw = sw
        self.bgm = bgm
        self.n_valid = n_valid
        self._g_bb = bgm @ bgm.T
        self._b_d = bgm @ dv
        # x, y, z (and r), brightness and the background's
        self.n_params = self.n_free + 1 + len(bgm)
        self._nodes = np.empty((fitter.n_nodes, dv.size))
        self._memo: dict = {}  # which lattice nodes self._nodes holds
        self._last: tuple[bytes, _Solution] | None = None

    def _full(self, theta: np.ndarray) -> np.ndarray:
        """``(x, y, z, r)`` of the free parameters."""
        theta = np.asarray(theta, float)
        return theta if self.free_radius else np.r_[theta[:3], self.radius_um]

    def source(self, theta: np.ndarray) -> np.ndarray:
        """The unit source's light field in the window (photons per emitted photon), flat."""
        w, _ = self.fitter.nodes(self._full(theta), self.box, self._nodes, self._memo)
        return w @ self._nodes

    def solve(self, theta: np.ndarray) -> _Solution:
        theta = np.asarray(theta, float)
        key = theta.tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        w, dw = self.fitter.nodes(self._full(theta), self.box, self._nodes, self._memo)
        sv = (w @ self._nodes) * self.sw
        bgm = self.bgm
        nb = 1 + len(bgm)
        gram = np.empty((nb, nb))
        gram[0, 0] = sv @ sv
        gram[0, 1:] = gram[1:, 0] = bgm @ sv
        gram[1:, 1:] = self._g_bb
        rhs = np.r_[sv @ self.dv, self._b_d]
        sc = np.sqrt(np.clip(np.diag(gram), 1e-300, None))  # equilibrate the columns
        ginv = np.linalg.pinv(gram / np.outer(sc, sc), rcond=1e-10) / np.outer(sc, sc)
        coef = ginv @ rhs
        r = self.dv - coef[0] * sv - coef[1:] @ bgm
        g = coef[0] * ((dw[: self.n_free] @ self._nodes) * self.sw[None, :])
        sol = _Solution(r, coef, sv, gram, ginv, g)
        self._last = (key, sol)
        return sol

    def residual(self, theta: np.ndarray) -> np.ndarray:
        return self.solve(theta).r

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """``d r / d theta`` (n, 3 or 4): minus the model's derivative projected off the linear
        columns ``[s, background]`` (Kaufman 1975)."""
        sol = self.solve(theta)
        amat = np.vstack([sol.sv[None, :], self.bgm])  # (5, n)
        g = sol.g
        return -(g - (g @ amat.T) @ sol.ginv @ amat).T

    def _inflation(self, sol: _Solution) -> float:
        return max(float(sol.r @ sol.r) / max(self.n_valid - self.n_params, 1), 1.0)

    def brightness_se(self, sol: _Solution) -> float:
        """Standard error of ``beta`` with the position held (emitted photons)."""
        try:
            return math.sqrt(max(np.linalg.inv(sol.gram)[0, 0] * self._inflation(sol), 1e-30))
        except np.linalg.LinAlgError:
            return math.inf

    def result(self, theta: np.ndarray, nfev: int = 0) -> CellFit:
        """The :class:`CellFit` at ``theta``: brightness, standard errors, explained light."""
        f = self.fitter
        k0, k1, l0, l1 = self.box
        q = f.q
        sol = self.solve(theta)
        inflate = self._inflation(sol)
        beta = float(sol.coef[0])
        se_lin = self.brightness_se(sol)
        full = np.vstack([sol.g, sol.sv[None, :], self.bgm])  # (x, y, z[, r], beta, c0 .. c3)
        try:
            a_inv = np.linalg.inv(full @ full.T)
            var = np.diag(a_inv) * inflate
            # cluster-robust (sandwich) covariance, one cluster per lenslet
            scores = (full * sol.r).reshape(len(full), k1 - k0, q, l1 - l0, q).sum(axis=(2, 4))
            scores = scores.reshape(len(full), -1)
            g = scores.shape[1]
            meat = scores @ scores.T * (g / max(g - 1, 1))
            var = np.maximum(var, np.diag(a_inv @ meat @ a_inv))
            sig = np.sqrt(np.clip(var, 0.0, None))
        except np.linalg.LinAlgError:
            sig = np.full(self.n_params, math.inf)
        src = self.source(theta)
        model = (beta * src).reshape((k1 - k0) * q, (l1 - l0) * q)
        expl = explained_fraction(src, self.dv, sol.coef, self.bgm, sol.r)
        cost = float(sol.r @ sol.r)
        chi2_red = cost / max(self.n_valid - self.n_params, 1)
        blob = (self.blob_cost(theta) - cost) / max(chi2_red, 1.0)
        nf = self.n_free
        full_theta = self._full(theta)
        return CellFit(
            float(theta[0]),
            float(theta[1]),
            float(theta[2]),
            beta * f.eff,
            float(sig[nf]) * f.eff,
            float(sig[0]),
            float(sig[1]),
            float(sig[2]),
            beta / se_lin,
            expl,
            float(full_theta[3]),
            self.box,
            model,
            chi2_red,
            nfev,
            blob,
            float(sig[3]) if self.free_radius else math.nan,
        )

    def blob_cost(self, theta: np.ndarray) -> float:
        """The weighted residual sum of squares of the alternative: no cell, but a diffuse
        blob of light (the mean micro-image times Gaussian bumps over the lenslets, of
        :data:`BLOB_SIGMA_LENSLETS`, at the cell's place) on the same background."""
        f = self.fitter
        k0, k1, l0, l1 = self.box
        q = f.q
        kf = theta[1] / f.p - f.lf.first_lenslet[0]  # fractional light-field lenslet indices
        lf_ = theta[0] / f.p - f.lf.first_lenslet[1]
        kk = np.arange(k0, k1) - kf
        ll = np.arange(l0, l1) - lf_
        prof = np.tile(f.profile, (k1 - k0, l1 - l0))
        cols = [self.bgm]
        for s in BLOB_SIGMA_LENSLETS:
            g = np.exp(-0.5 * (kk[:, None] ** 2 + ll[None, :] ** 2) / s**2)
            cols.append((prof * np.kron(g, np.ones((q, q)))).ravel()[None, :] * self.sw)
        a = np.vstack(cols)
        coef, *_ = np.linalg.lstsq(a.T, self.dv, rcond=None)
        r = self.dv - coef @ a
        return float(r @ r)


def explained_fraction(
    src: np.ndarray, dv: np.ndarray, coef: np.ndarray, bgm: np.ndarray, r: np.ndarray
) -> float:
    """How well a fitted cell explains the light where it should be.

    Over the pixels that hold the brightest 80 % of the cell's model light
    ``src``, the fraction of the weighted variation of the data ``dv`` around
    the fitted background (``coef[1:] @ bgm``) that the cell accounts for,
    beyond the noise: residuals are weighted to about unit variance, so the
    noise's share (one per pixel) is taken out of both sums and a dim cell is
    not penalised for its photon noise. 1 for a perfect model, about 0 for a
    cell that explains nothing.
    """
    order = np.argsort(src)[::-1]
    csum = np.cumsum(src[order])
    sel = order[: int(np.searchsorted(csum, 0.8 * csum[-1])) + 1]
    rb = dv[sel] - coef[1:] @ bgm[:, sel]
    rr = r[sel]
    ns = float(len(sel))
    return 1.0 - max(float(rr @ rr) - ns, 0.0) / max(float(rb @ rb) - ns, 1e-30)
