"""Rendering balls: weighted sums of a pattern stack's patterns on a lenslet-aligned canvas.

:class:`Canvas` is the one image the patterns are added into (the balls of
the source stacks, the cells and beads of a simulated frame):
:meth:`Canvas.add` places weighted patterns anywhere, clipped to the
canvas (:func:`render_weights`); :meth:`Canvas.add_moved` adds patterns moved
by whole lenslets as one fused BLAS ``saxpy`` each, for the ball sweep.
:func:`ball_pattern` and :func:`ball_light_field` render one ball;
:func:`source_light_field` interpolates a ball stack's nodes; the
rectification blur (:func:`blur_as_rectified`) models the spread that
rectifying camera images adds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.linalg import blas as _blas

from ...errors import InputError
from ..stacks import PatternStack
from .weights import BallWeight, ball_weights

__all__ = [
    "Canvas",
    "render_weights",
    "ball_pattern",
    "ball_light_field",
    "source_light_field",
    "image_to_lightfield",
    "blur_as_rectified",
    "RECTIFICATION_BLUR",
]


def image_to_lightfield(image: np.ndarray, n_angular: int) -> np.ndarray:
    """Lenslet-aligned image ``(K q, L q)`` to ``L[i, j, k, l]``, shape ``(q, q, K, L)``."""
    q = int(n_angular)
    h, w = image.shape
    if h % q or w % q:
        raise InputError(f"image shape {image.shape} is not a whole number of {q}-pixel lenslets")
    return image.reshape(h // q, q, w // q, q).transpose(1, 3, 0, 2)


#: Weight of each neighbour in the rectification blur's kernel ``[b, 1 - 2 b, b]``.
RECTIFICATION_BLUR = 1.0 / 12.0


def blur_as_rectified(image: np.ndarray) -> np.ndarray:
    """``image`` blurred by ``[1/12, 5/6, 1/12]`` along its rows and columns (a new array).

    The mean spread that :func:`lfmloc.decode.lightfield.rectify`'s bilinear
    resampling of camera pixels adds: a uniformly distributed sub-pixel phase
    ``f`` spreads by ``E[f (1 - f)] = 1/6`` px^2.
    """
    b = RECTIFICATION_BLUR
    out = image * (1.0 - 2.0 * b)
    out[1:] += b * image[:-1]
    out[:-1] += b * image[1:]
    res = out * (1.0 - 2.0 * b)
    res[:, 1:] += b * out[:, :-1]
    res[:, :-1] += b * out[:, 1:]
    return res


def render_weights(
    stack: PatternStack,
    weights: Sequence[BallWeight],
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
    for m, a, b, k, l, wt in weights:  # BallWeight fields, unpacked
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


def _axpy_in_place() -> bool:
    """Whether SciPy's BLAS ``saxpy`` updates a contiguous float32 view in place."""
    y = np.zeros(8, dtype=np.float32)
    view = y[2:6]
    out = _blas.saxpy(np.ones(4, dtype=np.float32), view, a=2.0)
    return bool(np.shares_memory(out, y) and y[2] == 2.0 and y[1] == 0.0)


_AXPY = _axpy_in_place()


class Canvas:
    """A lenslet-aligned image that patterns of a :class:`PatternStack` are added into.

    ``shape_lenslets`` lenslets of ``q`` samples each along each axis; its
    lenslet ``(0, 0)`` block is lenslet ``origin`` of the frame the weights
    refer to. :attr:`image` is the ``(rows, cols)`` view of a flat buffer with
    a guard row above and below, so that :meth:`add_moved` can add a pattern
    moved by ``l`` lenslets along the rows as one run of the flattened buffer
    starting ``l q`` samples off: each pattern is copied once into rows as wide
    as the canvas, with zero columns on both sides, and the zeros that wrap
    into the neighbouring rows add nothing. 2.5 times faster than a strided
    multiply and add on the patterns of 60 um; the sums agree to float32
    rounding.

    Parameters
    ----------
    shape_lenslets : (int, int)
        Lenslet rows and columns.
    q : int
        Samples per lenslet along each axis (the stack's ``samples_per_lenslet``).
    origin : (int, int)
        Lenslet ``(k, l)`` of the canvas's first block.
    dtype : numpy dtype
        float32 (default; :meth:`add_moved` needs it) or float64.
    """

    def __init__(
        self,
        shape_lenslets: tuple[int, int],
        q: int,
        origin: tuple[int, int] = (0, 0),
        dtype: type = np.float32,
    ) -> None:
        nk, nl = (int(s) for s in shape_lenslets)
        if nk < 1 or nl < 1 or q < 1:
            raise InputError(f"a canvas needs >= 1 lenslet of >= 1 sample (got {nk} x {nl}, {q})")
        self.q = int(q)
        self.shape_lenslets = (nk, nl)
        self.origin = (int(origin[0]), int(origin[1]))
        self.rows, self.cols = nk * self.q, nl * self.q
        self._buf = np.zeros((self.rows + 2) * self.cols, dtype=dtype)
        self.image = self._buf[self.cols : self.cols + self.rows * self.cols].reshape(
            self.rows, self.cols
        )
        self._padded: dict[int, dict[tuple[int, int], np.ndarray]] = {}

    def clear(self) -> np.ndarray:
        """Zero the canvas; returns :attr:`image`."""
        self._buf[:] = 0.0
        return self.image

    def add(self, stack: PatternStack, weights: Sequence[BallWeight], scale: float = 1.0) -> None:
        """Add ``scale * sum w pattern(m, a, b)`` at lenslets ``(k, l)``, clipped to the
        canvas (:func:`render_weights`)."""
        render_weights(stack, weights, self.image, self.origin, scale)

    def _moved_pattern(self, stack: PatternStack, m: int, a: int, b: int) -> np.ndarray:
        """Pattern ``(m, a, b)`` at lenslet ``(0, 0)``'s columns in rows as wide as the canvas."""
        per_depth = self._padded.setdefault(m, {})
        if (a, b) not in per_depth:
            pat = stack.pattern(m, a, b)
            rows = np.zeros((pat.shape[0], self.cols), dtype=self._buf.dtype)
            c = (-self.origin[1] - int(stack.radius_lenslets[m])) * self.q
            rows[:, c : c + pat.shape[1]] = pat
            per_depth[(a, b)] = rows.ravel()
        return per_depth[(a, b)]

    def add_moved(self, stack: PatternStack, m: int, entries: list[tuple], reach: int) -> None:
        """Add ``w * pattern(m, a, b)`` at lenslet ``(k, l)`` for each ``((a, b, k, l), w)`` of
        ``entries`` (``|k|, |l| <= reach``), one fused BLAS ``saxpy`` per pattern.

        One stack per canvas (its padded patterns are kept); a float32 canvas whose
        lenslet ``(0, 0)`` lies at least ``reach`` lenslets plus the depth's pattern
        radius inside every edge.
        """
        q, w, buf = self.q, self.cols, self._buf
        r = int(stack.radius_lenslets[m])
        k0, l0 = self.origin
        nk, nl = self.shape_lenslets
        lim = min(-k0, -l0, nk - 1 + k0, nl - 1 + l0) - r
        if reach > lim or buf.dtype != np.float32:
            raise ValueError("ring entry outside the canvas")  # internal invariant
        padded = self._padded.get(m, {})
        row = ((-k0 - r) * q + 1) * w
        for (a, b, k, l), v in entries:
            src = padded.get((a, b))
            if src is None:
                src = self._moved_pattern(stack, m, a, b)
                padded = self._padded[m]
            start = row + k * q * w + l * q
            if _AXPY:
                _blas.saxpy(src, buf[start : start + src.size], a=v)
            else:  # pragma: no cover - a BLAS that copies y
                buf[start : start + src.size] += np.float32(v) * src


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
            int(stack.radius_lenslets[w.depth_index])
            + max(abs(w.lenslet_row - kl[0]), abs(w.lenslet_col - kl[1]))
            for w in weights
        )
        n_lenslets = 2 * reach + 1
    half = n_lenslets // 2
    canvas = Canvas(
        (n_lenslets, n_lenslets),
        stack.samples_per_lenslet,
        (kl[0] - half, kl[1] - half),
        np.float64,
    )
    canvas.add(stack, weights)
    return canvas.image, kl


def ball_light_field(
    stack: PatternStack,
    x_um: float,
    y_um: float,
    z_um: float,
    radius_um: float,
    n_lenslets: int,
    centre_lenslet: tuple[int, int] | None = None,
    *,
    rectification_blur: bool = True,
) -> tuple[np.ndarray, tuple[int, int]]:
    """Light field of a uniform ball (radius 0: a point), per emitted photon.

    Parameters
    ----------
    stack : PatternStack
        Pixel-level point patterns (``level="pixel"``) whose depths cover
        ``z +- radius``.
    x_um, y_um, z_um : float
        Centre in the lenslet frame (um): lenslet ``(k, l)`` is centred at
        ``(x, y) = (l p, k p)``.
    radius_um : float
    n_lenslets : int
        Odd window width in lenslets.
    centre_lenslet : (int, int), optional
        Lenslet at the middle of the window; default the nearest to the centre.
    rectification_blur : bool
        Blur by the kernel ``[1/12, 5/6, 1/12]`` along rows and columns of the
        rectified image: the mean spread that :func:`lfmloc.decode.lightfield.rectify`'s
        bilinear resampling of camera pixels adds (a uniformly distributed
        sub-pixel phase ``f`` spreads by ``E[f (1 - f)] = 1/6`` px^2). On the
        paper's optics it halves the model's mismatch to a rectified
        simulation (10 % -> 5 % relative L2 for a 10 um cell at 15 um).

    Returns
    -------
    lf : ndarray, float64, shape (N, N, n_lenslets, n_lenslets)
        ``L[i, j, k, l]`` in photons per rectified pixel per emitted photon.
    centre_lenslet : (int, int)
    """
    if stack.level != "pixel":
        raise InputError("ball_light_field needs a pixel-level pattern stack")
    if n_lenslets < 1 or n_lenslets % 2 == 0:
        raise InputError(f"n_lenslets = {n_lenslets} must be a positive odd integer")
    p = stack.optics.lenslet_pitch_specimen_um
    if centre_lenslet is None:
        centre_lenslet = (int(np.round(y_um / p)), int(np.round(x_um / p)))
    weights = ball_weights(
        stack.optics, stack.depths_um, len(stack.offsets_um), x_um, y_um, z_um, radius_um
    )
    q = stack.samples_per_lenslet
    half = n_lenslets // 2
    canvas = Canvas(
        (n_lenslets, n_lenslets),
        q,
        (centre_lenslet[0] - half, centre_lenslet[1] - half),
        np.float64,
    )
    canvas.add(stack, weights)
    image = canvas.image
    if rectification_blur:
        image = blur_as_rectified(image)
    return image_to_lightfield(image, q), centre_lenslet


def source_light_field(
    stack: PatternStack,
    x_um: float,
    y_um: float,
    z_um: float,
    n_lenslets: int,
    centre_lenslet: tuple[int, int],
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Light field of the source of a :func:`~lfmloc.forward.balls.sweep.source_stack` at any
    position.

    Trilinear interpolation between the 8 lattice nodes around
    ``(x, y, z)`` (lenslet frame, um).

    Returns
    -------
    ndarray, shape (N, N, n_lenslets, n_lenslets)
        ``L[i, j, k, l]`` per emitted photon, the window centred on lenslet
        ``centre_lenslet``.
    """
    weights = ball_weights(
        stack.optics, stack.depths_um, len(stack.offsets_um), x_um, y_um, z_um, 0.0
    )
    q = stack.samples_per_lenslet
    if out is None:
        out = np.zeros((n_lenslets * q, n_lenslets * q))
    else:
        out[:] = 0.0
    half = n_lenslets // 2
    render_weights(stack, weights, out, (centre_lenslet[0] - half, centre_lenslet[1] - half))
    return image_to_lightfield(out, q)
