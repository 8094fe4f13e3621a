"""Per-frame non-negative demixing of known cells and a smooth background.

Once every cell's position is known, a frame ``y`` (detected photons per pixel)
is modelled as

    y = sum_i a_i(t) f_i + sum_k b_k(t) g_k + noise,   a >= 0,

with ``f_i`` the footprint of cell ``i`` (its light field per detected photon,
rendered by the forward model at its fitted position,
:func:`lfmloc.forward.simulate.cell_footprints`) and ``g_k`` a smooth
background basis: the instrument's white image (the pupil's image behind every
lenslet, no vignetting) times Gaussian bumps on a square lattice of
``spacing_px`` over the sensor (:func:`background_basis`), so the background
keeps the micro-image structure that scattered light has and varies over
lengths no shorter than the spacing. ``a_i(t)`` is cell ``i``'s detected
photons in the frame: its trace.

The weights minimise the weighted squared error ``sum_p w_p (y_p - model_p)^2``
with ``w = 1 / (mean photons + read variance)`` (the recording's noise per
pixel, fixed over time so that the Gram matrix ``G = A W A^T`` is built once).
Per frame only ``b = A W y`` is new; the bounded problem
``min x^T G x - 2 b^T x`` with the cells' weights ``>= 0`` (the background's
free by default, or ``>= 0`` too) is solved on the Cholesky factor of the
(diagonally scaled) Gram matrix: all frames' unconstrained solutions by two
triangular solves, an exact bounded solver only for a frame where one breaks a
bound (``solver="nnls"``), or by accelerated projected gradient on all frames
of a chunk at once (``solver="fista"``; see :meth:`Demixer.solve`).

The background's spacing was chosen by measurement: on two simulated 512 x 512
px recordings (100 frames; 15 cells of 2e4-1e5 photons over 5 background
photons per pixel, and 30 cells of 5e3-3e4 photons over 20), the median
correlation of the found active cells' traces with the truth was 0.987 / 0.930
at a spacing of 2 lenslets, 0.991 / 0.945 at 4 (the default of ``lfmloc
traces``), 0.990 / 0.948 at 8 and 0.941 / (undefined: a flat trace) with one
flat component: finer bumps start to absorb the cells' out-of-focus light,
one flat component leaves the background's structure (correlated over 25 um,
5 lenslets) to the cells; 4 and 8 are equal within the noise.

Footprints are stored cropped to the box where they exceed
:data:`FOOTPRINT_CROP` of their peak, and the background basis is separable
(rows x columns), so memory is the cells' boxes and a few frames, not
``cells x pixels``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, solve_triangular
from scipy.optimize import lsq_linear, nnls

from ..errors import InputError

__all__ = [
    "Footprint",
    "crop_footprint",
    "Demixer",
    "background_basis",
    "SOLVERS",
    "FOOTPRINT_CROP",
]

#: Footprints are cropped to the box of the pixels above this fraction of their peak.
FOOTPRINT_CROP = 1e-4
#: The per-frame solvers of :meth:`Demixer.solve`.
SOLVERS = ("nnls", "fista")


@dataclass(frozen=True, eq=False)
class Footprint:
    """A cell's image per detected photon on the box ``rows[r0:r1], cols[c0:c1]``."""

    box: tuple[int, int, int, int]
    data: np.ndarray  # (r1 - r0, c1 - c0) float32

    @property
    def photons(self) -> float:
        """The fraction of the cell's light on the sensor (the footprint's sum)."""
        return float(self.data.sum(dtype=np.float64))


def crop_footprint(image: np.ndarray, rel: float = FOOTPRINT_CROP) -> Footprint:
    """The box of ``image`` (a full-sensor footprint) where it exceeds ``rel`` of its peak.

    >>> import numpy as np
    >>> img = np.zeros((6, 7), np.float32); img[2:4, 3:5] = 1.0
    >>> crop_footprint(img).box
    (2, 4, 3, 5)
    """
    img = np.asarray(image, dtype=np.float32)
    peak = float(img.max()) if img.size else 0.0
    if not peak > 0:
        return Footprint((0, 0, 0, 0), np.zeros((0, 0), np.float32))
    rows = np.nonzero((img > rel * peak).any(axis=1))[0]
    cols = np.nonzero((img > rel * peak).any(axis=0))[0]
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    return Footprint((r0, r1, c0, c1), np.ascontiguousarray(img[r0:r1, c0:c1]))


def background_basis(shape: tuple[int, int], spacing_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Separable smooth bumps over the sensor: ``(B_rows (n_r, rows), B_cols (n_c, cols))``.

    Gaussian bumps of sigma ``spacing_px`` (px) centred on a lattice of that
    spacing that spans the sensor with its edges, so their sum is nearly flat;
    component ``(i, j)`` of the background is ``white * outer(B_rows[i], B_cols[j])``.
    ``spacing_px = 0`` gives one flat component.

    >>> br, bc = background_basis((100, 60), 40.0)
    >>> br.shape, bc.shape
    ((4, 100), (3, 60))
    """
    rows, cols = shape
    if spacing_px < 0 or not math.isfinite(spacing_px):
        raise InputError(f"background spacing {spacing_px} px must be >= 0")

    def axis(n: int) -> np.ndarray:
        if spacing_px == 0 or spacing_px >= n:
            return np.ones((1, n)) if spacing_px == 0 else _bumps(n, np.array([(n - 1) / 2]))
        k = int(math.ceil((n - 1) / spacing_px))
        return _bumps(n, np.linspace(0, n - 1, k + 1))

    def _bumps(n: int, centres: np.ndarray) -> np.ndarray:
        x = np.arange(n, dtype=float)
        s = spacing_px if spacing_px > 0 else float(n)
        return np.exp(-0.5 * ((x[None, :] - centres[:, None]) / s) ** 2)

    return axis(rows), axis(cols)


class Demixer:
    """The weights (cells >= 0) of cells' footprints and a smooth background in each frame.

    Parameters
    ----------
    footprints : list of Footprint
        One per cell (:func:`crop_footprint` of
        :func:`lfmloc.forward.simulate.cell_footprints`), per detected photon.
    white : ndarray, shape (rows, cols)
        The background's micro-image pattern (the model's white image; its
        scale does not matter).
    weights : ndarray, shape (rows, cols)
        ``1 / variance`` of each pixel (photons^-2), fixed over time.
    spacing_px : float
        Lattice of the background bumps (px); 0 for one flat component.
    nonnegative_background : bool
        Constrain the background's weights to >= 0 as well. Default ``False``:
        only the cells are constrained; the background's bumps may take
        negative weights (their sum is what must be smooth). Measured on three
        simulated recordings, the same cells demixed both ways: the same median
        correlation with the truth (0.949 against 0.950, 0.991 against 0.992,
        0.995 and 0.995) and a better worst cell (0.854 against 0.763 on the dim,
        crowded one), and since the cells' unconstrained weights were then
        positive in every frame, no bounded solve at all.

    Examples
    --------
    Two cells and a flat background on a 20 x 20 sensor, recovered exactly from
    a noise-free frame:

    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> imgs = np.zeros((2, 20, 20), np.float32)
    >>> imgs[0, 2:9, 3:10] = rng.random((7, 7)); imgs[1, 6:15, 8:16] = rng.random((9, 8))
    >>> fps = [crop_footprint(i / i.sum()) for i in imgs]
    >>> dm = Demixer(fps, np.ones((20, 20)), np.ones((20, 20)), 0.0)
    >>> frame = 300 * imgs[0] / imgs[0].sum() + 50 * imgs[1] / imgs[1].sum() + 2.0
    >>> x = dm.solve(frame[None])
    >>> np.round(x[0], 3).tolist()
    [300.0, 50.0, 2.0]
    """

    def __init__(
        self,
        footprints: list[Footprint],
        white: np.ndarray,
        weights: np.ndarray,
        spacing_px: float,
        *,
        nonnegative_background: bool = False,
    ) -> None:
        white = np.asarray(white, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64)
        if white.ndim != 2 or w.shape != white.shape:
            raise InputError("white and weights must be 2-D images of the same shape")
        if not (np.all(np.isfinite(w)) and np.all(w >= 0)):
            raise InputError("weights must be finite and >= 0")
        self.shape = white.shape
        self.footprints = list(footprints)
        self.white = (white / max(float(white.mean()), 1e-30)).astype(np.float32)
        self.weights = w.astype(np.float32)
        self.b_rows, self.b_cols = background_basis(self.shape, spacing_px)
        self.b_rows = self.b_rows.astype(np.float32)
        self.b_cols = self.b_cols.astype(np.float32)
        self._ww = self.weights * self.white  # (rows, cols) float32
        self.n_cells = len(self.footprints)
        self.n_background = self.b_rows.shape[0] * self.b_cols.shape[0]
        self.n = self.n_cells + self.n_background
        self.nonnegative_background = bool(nonnegative_background)
        #: Lower bound of every weight: 0 for the cells, -inf for a free background.
        self.lower = np.zeros(self.n)
        if not self.nonnegative_background:
            self.lower[self.n_cells :] = -np.inf
        #: Frames of the last ``solve(..., "nnls")`` that needed the active-set solver.
        self.last_nnls_frames = 0
        self._gram()

    # ------------------------------------------------------------------ set-up
    def _gram(self) -> None:
        nc, nr_, ncb = self.n_cells, self.b_rows.shape[0], self.b_cols.shape[0]
        g = np.zeros((self.n, self.n))
        w = self.weights.astype(np.float64)
        wf = [
            w[r0:r1, c0:c1] * f.data
            for f, (r0, r1, c0, c1) in ((f, f.box) for f in self.footprints)
        ]
        self._wf = [x.astype(np.float32) for x in wf]
        for i, (fi, wfi) in enumerate(zip(self.footprints, wf, strict=True)):
            r0, r1, c0, c1 = fi.box
            for j in range(i, nc):
                s0, s1, d0, d1 = self.footprints[j].box
                a0, a1, b0, b1 = max(r0, s0), min(r1, s1), max(c0, d0), min(c1, d1)
                if a0 >= a1 or b0 >= b1:
                    continue
                v = float(
                    np.sum(
                        wfi[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]
                        * self.footprints[j].data[a0 - s0 : a1 - s0, b0 - d0 : b1 - d0]
                    )
                )
                g[i, j] = g[j, i] = v
            q = wfi * self.white[r0:r1, c0:c1]
            cross = self.b_rows[:, r0:r1].astype(np.float64) @ q @ self.b_cols[:, c0:c1].T
            g[i, nc:] = g[nc:, i] = cross.ravel()
        q = w * self.white.astype(np.float64) ** 2
        br = self.b_rows.astype(np.float64)
        bc = self.b_cols.astype(np.float64)
        pr = (br[:, None, :] * br[None, :, :]).reshape(nr_ * nr_, -1)
        pc = (bc[:, None, :] * bc[None, :, :]).reshape(ncb * ncb, -1)
        t = (pr @ q @ pc.T).reshape(nr_, nr_, ncb, ncb).transpose(0, 2, 1, 3)
        g[nc:, nc:] = t.reshape(self.n_background, self.n_background)
        d = np.sqrt(np.clip(np.diag(g), 0.0, None))
        self.active = d > 1e-12 * max(float(d.max()), 1e-300)
        self.scale = np.where(self.active, d, 1.0)
        gs = g / np.outer(self.scale, self.scale)
        gs[~self.active, :] = 0.0
        gs[:, ~self.active] = 0.0
        # unit diagonal (active components are scaled to it; inactive ones get weight 0 from
        # a zero right-hand side) plus a ridge far below the noise that keeps it definite
        np.fill_diagonal(gs, 1.0 + 1e-9)
        self.gram = g
        self._gs = gs
        self._chol = np.tril(cho_factor(gs, lower=True)[0])
        self._lipschitz = float(np.linalg.eigvalsh(gs)[-1])

    # ------------------------------------------------------------------ per frame
    def rhs(self, frames: np.ndarray) -> np.ndarray:
        """``b = A W y`` of each frame, shape (m, n): ``frames`` (m, rows, cols) in photons."""
        y = np.asarray(frames, dtype=np.float32)
        if y.ndim != 3 or y.shape[1:] != self.shape:
            raise InputError(
                f"frames have shape {y.shape}; expected (m, {self.shape[0]}, {self.shape[1]})"
            )
        m = y.shape[0]
        out = np.zeros((m, self.n))
        for i, (f, wf) in enumerate(zip(self.footprints, self._wf, strict=True)):
            r0, r1, c0, c1 = f.box
            if r1 > r0 and c1 > c0:  # einsum reads the box in place (no copy of the slice)
                out[:, i] = np.einsum("mij,ij->m", y[:, r0:r1, c0:c1], wf)
        # the background, frame by frame into one buffer (a chunk-sized temporary costs
        # more in page faults than the products)
        buf = np.empty(self.shape, dtype=np.float32)
        for k in range(m):
            np.multiply(y[k], self._ww, out=buf)
            out[k, self.n_cells :] = (self.b_rows @ (buf @ self.b_cols.T)).ravel()
        return out

    def solve(
        self,
        frames: np.ndarray,
        solver: str = "nnls",
        *,
        iterations: int = 300,
        start: np.ndarray | None = None,
    ) -> np.ndarray:
        """Weights of every component in each frame: cells >= 0, the background free (or
        >= 0 with ``nonnegative_background``).

        Parameters
        ----------
        frames : ndarray, shape (m, rows, cols)
            Detected photons.
        solver : {"nnls", "fista"}
            ``"nnls"``: the unconstrained solution of every frame by two triangular
            solves on the Gram matrix's Cholesky factor, and for the frames where
            it breaks a bound an exact bounded solve on that factor
            (:func:`scipy.optimize.lsq_linear`'s BVLS, or :func:`scipy.optimize.nnls`
            when every weight is constrained). ``"fista"``: accelerated projected
            gradient on all ``m`` frames at once (matrix products only),
            ``iterations`` steps from ``start`` (default the unconstrained
            solution clipped at the bounds).
        iterations : int
            FISTA steps.
        start : ndarray, shape (m, n), optional
            FISTA's starting weights (e.g. the previous frames').

        Returns
        -------
        ndarray, shape (m, n)
            Cells first (photons of each cell, in footprint order), then the
            background's weights.
        """
        x, bounded = self.solve_counted(frames, solver, iterations=iterations, start=start)
        if solver == "nnls":
            self.last_nnls_frames = bounded
        return x

    def solve_counted(
        self,
        frames: np.ndarray,
        solver: str = "nnls",
        *,
        iterations: int = 300,
        start: np.ndarray | None = None,
    ) -> tuple[np.ndarray, int]:
        """:meth:`solve`, and the number of frames that needed the exact bounded solver
        (0 for ``"fista"``), without changing the demixer (safe from several threads).
        """
        if solver not in SOLVERS:
            raise InputError(f"solver {solver!r} must be one of {', '.join(SOLVERS)}")
        b = self.rhs(frames) / self.scale[None, :]
        b[:, ~self.active] = 0.0
        bounded = 0
        if solver == "nnls":
            lt = self._chol.T
            z = solve_triangular(self._chol, b.T, lower=True)  # L^-1 b, (n, m)
            # the unconstrained solutions of all frames at once; where one is within the
            # bounds it is the bounded solution too (the KKT conditions hold with zero
            # multipliers), so the bounded solver runs only on the other frames
            xs = solve_triangular(lt, z, lower=False).T
            lower = self.lower * self.scale  # 0 or -inf: the scale does not change them
            for k in np.nonzero((xs < lower[None, :]).any(axis=1))[0]:
                if self.nonnegative_background:
                    xs[k] = nnls(lt, z[:, k], maxiter=50 * self.n)[0]
                else:
                    xs[k] = lsq_linear(lt, z[:, k], bounds=(lower, np.inf), method="bvls").x
                bounded += 1
        else:
            xs = self._fista(b, iterations, None if start is None else start * self.scale)
        return xs / self.scale[None, :], bounded

    def _fista(self, b: np.ndarray, iterations: int, start: np.ndarray | None) -> np.ndarray:
        gs = self._gs
        step = 1.0 / self._lipschitz
        if start is None:
            from scipy.linalg import cho_solve

            start = np.maximum(cho_solve((self._chol, True), b.T).T, self.lower[None, :])
        x = start.copy()
        yk = x.copy()
        tk = 1.0
        for _ in range(iterations):
            x_new = np.maximum(yk - step * (yk @ gs - b), self.lower[None, :])
            t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * tk * tk))
            yk = x_new + ((tk - 1.0) / t_new) * (x_new - x)
            x, tk = x_new, t_new
        return x

    def model(self, coefficients: np.ndarray) -> np.ndarray:
        """The model image (rows, cols) of one frame's weights (n,)."""
        c = np.asarray(coefficients, dtype=np.float64)
        img = np.zeros(self.shape)
        for f, a in zip(self.footprints, c[: self.n_cells], strict=True):
            r0, r1, c0, c1 = f.box
            img[r0:r1, c0:c1] += a * f.data
        bg = c[self.n_cells :].reshape(self.b_rows.shape[0], self.b_cols.shape[0])
        img += self.white * (self.b_rows.T @ bg @ self.b_cols)
        return img
