"""Ball weights: how a uniform ball (or ellipsoid) spreads over a source lattice.

The source lattice of a :class:`~lfmloc.forward.stacks.PatternStack` has
evenly spaced depths and ``n_offsets`` points per lenslet along x and y.
A ball's weight on a lattice point is the fraction of the point's cell inside
it (:func:`ball_weights`, one :class:`BallWeight` per point); a radius of 0
gives trilinear weights of a point source. The weights of one depth slice
(:func:`ball_slice_weights`) are nested discs as the slice nears the centre,
which the ball stacks' sweep uses (:mod:`lfmloc.forward.balls.sweep`); far
from focus on fine lattices a slice is integrated on every other point
(:func:`ball_strides`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ...errors import InputError
from ...optics import Microscope
from ..sampling import footprint_radius_lenslets

__all__ = [
    "MAX_BALL_RADIUS_UM",
    "STRIDE_LATTICE_UM",
    "STRIDE_FOOTPRINT_LENSLETS",
    "BallWeight",
    "ball_weights",
    "ball_weights_raw",
    "ball_slice_weights",
    "ball_strides",
    "stack_depths",
    "check_lattice_depths",
]

#: The largest ball the source lattices are made for (um).
MAX_BALL_RADIUS_UM = 50.0
#: A slice of a ball is integrated on every other lattice point when the lattice is this fine
#: (um, at the specimen; the paper's is 1.0) ...
STRIDE_LATTICE_UM = 0.5
#: ... and the slice's light is spread over at least this many lenslets (its footprint's
#: radius), where the pattern varies slowly enough with the source's position
#: (relative L2 error of a slice <= 0.5 % on the 60x / 1.2 NA GUV optics, 0.05-0.08 % for
#: a whole 5 um ball; nearer focus it is 1-20 %).
STRIDE_FOOTPRINT_LENSLETS = 6.0


class BallWeight(NamedTuple):
    """The weight of one source-lattice point of a ball.

    The point is pattern ``(depth_index, offset_row, offset_col)`` of a
    :class:`~lfmloc.forward.stacks.PatternStack` placed at lenslet
    ``(lenslet_row, lenslet_col)`` (lenslet frame).
    """

    #: Index into the lattice's depths.
    depth_index: int
    #: Index into the stack's offsets along y (rows).
    offset_row: int
    #: Index into the stack's offsets along x (columns).
    offset_col: int
    #: Lenslet row ``k`` the lattice point lies in.
    lenslet_row: int
    #: Lenslet column ``l`` the lattice point lies in.
    lenslet_col: int
    #: Weight (dimensionless: a fraction of the ball, or a raw cell fraction).
    weight: float


def stack_depths(depths_um: np.ndarray, radius_um: float, step_um: float = 1.0) -> np.ndarray:
    """Depth lattice (``step_um`` apart, on multiples of it) that holds balls at ``depths_um``."""
    lo = math.floor((float(np.min(depths_um)) - radius_um) / step_um) - 1
    hi = math.ceil((float(np.max(depths_um)) + radius_um) / step_um) + 1
    return np.arange(lo, hi + 1) * step_um


def check_lattice_depths(depths_um: np.ndarray) -> None:
    """Refuse lattice depths that are not a non-empty, strictly increasing, evenly spaced
    1-D array of finite depths (um)."""
    depths = np.asarray(depths_um)
    if depths.ndim != 1 or len(depths) == 0 or not np.all(np.isfinite(depths)):
        raise InputError("depths_um must be a non-empty 1-D array of finite depths (um)")
    if len(depths) > 1:
        st = np.diff(depths)
        if np.any(st <= 0) or np.ptp(st) > 1e-6 * abs(st[0]):
            raise InputError("depths_um must be strictly increasing and evenly spaced")


def ball_weights(
    optics: Microscope,
    depths_um: np.ndarray,
    n_offsets: int,
    x_um: float,
    y_um: float,
    z_um: float,
    radius_um: float,
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> list[BallWeight]:
    """Anti-aliased weights of a uniform ball (or ellipsoid) on a source lattice.

    The lattice has the given (uniformly spaced) depths and ``n_offsets``
    points per lenslet along x and y (:func:`~lfmloc.forward.stacks.lattice_offsets_um`), the
    lattice of a :class:`PatternStack`; positions are lenslet-frame um. Each
    lattice point gets the fraction of its cell inside the ball (a linear
    ramp one cell wide across the surface), so the ball's
    centroid and volume move continuously with its position and radius. A
    radius of 0 gives a point source, spread over the nearest lattice points
    by trilinear weights. ``axes`` stretches the ball into an ellipsoid with
    semi-axes ``radius_um * axes`` along the lattice's x, y (the lenslet
    grid's axes) and z.

    Returns
    -------
    list of BallWeight
        One per lattice point with a non-zero weight; the weights sum to 1.
    """
    raw, total = ball_weights_raw(optics, depths_um, n_offsets, x_um, y_um, z_um, radius_um, axes)
    return [w._replace(weight=w.weight / total) for w in raw]


def ball_weights_raw(
    optics: Microscope,
    depths_um: np.ndarray,
    n_offsets: int,
    x_um: float,
    y_um: float,
    z_um: float,
    radius_um: float,
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0),
    strides: np.ndarray | None = None,
) -> tuple[list[BallWeight], float]:
    """:func:`ball_weights` before normalisation, and their sum.

    The raw weight of a lattice point is the fraction of its cell inside the
    ball (1 inside, a ramp across the surface), so it depends only on the
    point's position relative to the centre: balls whose centres differ by
    whole lattice steps share them, which :func:`lfmloc.forward.balls.sweep.source_stack`
    uses to render each depth slice of a ball once for all the balls that
    contain it.

    ``strides`` (one integer per lattice depth, default 1) integrates the
    ball's slice at that depth on every ``s``-th lattice point along x and y
    only (cells ``s`` times wider, weights ``s**2``): on instruments whose
    lattice is much finer than a micrometre, far from focus where a slice's
    light field varies slowly with the source's position
    (:func:`ball_strides`).
    """
    if radius_um < 0 or not np.isfinite(radius_um):
        raise InputError(f"radius_um = {radius_um} must be finite and >= 0")
    if radius_um > MAX_BALL_RADIUS_UM:
        raise InputError(
            f"radius_um = {radius_um:g} um is larger than the balls lfmloc models "
            f"(<= {MAX_BALL_RADIUS_UM:g} um)"
        )
    depths = np.asarray(depths_um, dtype=float).ravel()
    if isinstance(n_offsets, bool) or int(n_offsets) != n_offsets or n_offsets < 1:
        raise InputError(f"n_offsets = {n_offsets} must be a positive integer")
    for name, v in (("x_um", x_um), ("y_um", y_um), ("z_um", z_um)):
        if not np.isfinite(v):
            raise InputError(f"{name} = {v} must be finite")
    if len(depths) == 0:
        raise InputError("the source lattice needs at least one depth")
    if len(depths) > 1:
        steps = np.diff(depths)
        if np.any(steps <= 0) or np.ptp(steps) > 1e-6 * max(abs(steps[0]), 1e-12):
            raise InputError("the lattice depths must be strictly increasing and evenly spaced")
    n = int(n_offsets)
    p = optics.lenslet_pitch_specimen_um
    h = p / n
    dz = float(depths[1] - depths[0]) if len(depths) > 1 else 1.0
    # lattice coordinates: x = (L * n + b') * h where b' in 0..n-1 maps to offsets
    c = (n - 1) / 2.0

    def lattice_range(centre: float, reach: float) -> np.ndarray:
        lo = math.floor((centre - reach) / h + c) - 1
        hi = math.ceil((centre + reach) / h + c) + 1
        return np.arange(lo, hi + 1)

    if radius_um == 0:
        gx = (x_um / h) + c
        gy = (y_um / h) + c
        if not depths[0] - 1e-9 <= z_um <= depths[-1] + 1e-9:
            raise InputError(
                f"depth {z_um} um is outside the pattern stack's depths "
                f"[{depths[0]}, {depths[-1]}] um"
            )
        mz = 0.0 if len(depths) == 1 else min((z_um - depths[0]) / dz, len(depths) - 1.0)
        ix0, iy0, iz0 = math.floor(gx), math.floor(gy), min(math.floor(mz), len(depths) - 1)
        fx, fy, fz = gx - ix0, gy - iy0, mz - iz0
        pts = []
        for ddz, wz in ((0, 1 - fz), (1, fz)):
            for ddy, wy in ((0, 1 - fy), (1, fy)):
                for ddx, wx in ((0, 1 - fx), (1, fx)):
                    w = wz * wy * wx
                    if w > 0:
                        pts.append((iz0 + ddz, iy0 + ddy, ix0 + ddx, w))
        out = [BallWeight(iz, iy % n, ix % n, iy // n, ix // n, w) for iz, iy, ix, w in pts]
        return out, 1.0

    ax, ay, az = (float(a) for a in axes)
    if not all(np.isfinite(a) and 0 < a <= 10 for a in (ax, ay, az)):
        raise InputError(f"axes = {axes} must be three factors in (0, 10]")
    if strides is None:
        strides = np.ones(len(depths), dtype=int)
    elif len(strides) != len(depths) or np.any(np.asarray(strides) < 1):
        raise InputError(f"strides: one integer >= 1 per lattice depth ({len(depths)}) expected")
    width = max(h * int(np.max(strides)), dz)  # ramp width across the surface: one cell
    gx = lattice_range(x_um, radius_um * ax + width / 2)
    gy = lattice_range(y_um, radius_um * ay + width / 2)
    rz = radius_um * az
    ms = np.nonzero(np.abs(depths - z_um) <= rz + dz)[0]
    if len(ms) == 0 or z_um - rz < depths[0] - dz / 2 or z_um + rz > depths[-1] + dz / 2:
        raise InputError(
            f"ball at z = {z_um} um with radius {radius_um} um (x {az:g} in z) reaches outside "
            f"the stack's depths [{depths[0]}, {depths[-1]}] um"
        )
    out = []
    total = 0.0
    for m in ms:
        st = int(strides[m])
        ly, lx, w = ball_slice_weights(
            h, n, x_um, y_um, depths[m] - z_um, radius_um, (ax, ay, az), st, max(h * st, dz), gx, gy
        )
        for a_, b_, w_ in zip(ly.tolist(), lx.tolist(), w.tolist(), strict=True):
            out.append(BallWeight(int(m), a_ % n, b_ % n, a_ // n, b_ // n, w_))
            total += w_
    if total <= 0:
        raise InputError(f"radius_um = {radius_um} is too small for the stack's lattice")
    return out, total


def ball_slice_weights(
    step_um: float,
    n_offsets: int,
    x_um: float,
    y_um: float,
    dz_um: float,
    radius_um: float,
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0),
    stride: int = 1,
    ramp_um: float | None = None,
    gx: np.ndarray | None = None,
    gy: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The raw weights of one depth slice of a ball (:func:`ball_weights_raw`).

    The lattice points (lateral step ``step_um``, ``n_offsets`` per lenslet,
    lattice index ``g`` at ``x = (g - (n_offsets - 1) / 2) step_um``) of the
    slice ``dz_um`` from the centre ``(x_um, y_um)`` with a non-zero weight:
    the fraction of the point's cell inside the ball, a ramp ``ramp_um`` wide
    across the surface (default ``step_um * stride``), times ``stride**2`` where
    only every ``stride``-th point is used.

    Returns
    -------
    gy, gx : ndarray of int
        Lattice indices of the points (row, column).
    w : ndarray of float
        Their weights, in ``(0, stride**2]``.
    """
    h, n, st = float(step_um), int(n_offsets), int(stride)
    ax, ay, az = (float(a) for a in axes)
    ramp = h * st if ramp_um is None else float(ramp_um)
    c = (n - 1) / 2.0

    def lattice_range(centre: float, reach: float) -> np.ndarray:
        return np.arange(
            math.floor((centre - reach) / h + c) - 1, math.ceil((centre + reach) / h + c) + 2
        )

    gx = lattice_range(x_um, radius_um * ax + ramp / 2) if gx is None else gx
    gy = lattice_range(y_um, radius_um * ay + ramp / 2) if gy is None else gy
    sy, sx = gy[gy % st == 0], gx[gx % st == 0]
    d = np.sqrt(
        ((((sy - c) * h)[:, None] - y_um) / ay) ** 2
        + ((((sx - c) * h)[None, :] - x_um) / ax) ** 2
        + (dz_um / az) ** 2
    )
    w = np.clip(0.5 + (radius_um - d) / ramp, 0.0, 1.0) * float(st * st)
    iy, ix = np.nonzero(w > 0)
    return sy[iy], sx[ix], w[iy, ix]


def ball_strides(optics: Microscope, depths_um: np.ndarray, n_offsets: int) -> np.ndarray:
    """Lateral strides (1 or 2) of the ball integration per lattice depth
    (:func:`ball_weights_raw`): 2 where the source lattice is
    at most :data:`STRIDE_LATTICE_UM` and the depth's footprint at least
    :data:`STRIDE_FOOTPRINT_LENSLETS` lenslets, else 1."""
    h = optics.lenslet_pitch_specimen_um / n_offsets
    reach = footprint_radius_lenslets(
        optics, np.abs(np.asarray(depths_um, dtype=float) - optics.native_plane_offset_um)
    )
    fine = h <= STRIDE_LATTICE_UM + 1e-12
    return np.where(fine & (reach >= STRIDE_FOOTPRINT_LENSLETS), 2, 1)
