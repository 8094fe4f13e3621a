"""Ball stacks: the light fields of balls centred on every node of a source lattice.

:func:`source_stack` renders them from a point-pattern stack, once per
instrument (cached on disk per depth, as the point patterns are). Balls are
swept through the point lattice's depths once (:class:`_BallSweep`): at each
depth the slices of all the balls that reach it are nested discs, summed
from the smallest outwards on one :class:`~lfmloc.forward.balls.render.Canvas`;
points (radius 0) are trilinear weights on the lattice. A ball anywhere is
then the trilinear interpolation of its 8 nearest nodes
(:func:`~lfmloc.forward.balls.render.source_light_field`).
"""

from __future__ import annotations

import numpy as np

from ... import cache as _cache
from ... import parallel
from ...errors import InputError
from ...optics import Microscope
from ..build import PATTERN_MODULES, PatternComputer, optics_key
from ..sampling import Sampling, choose_sampling, footprint_radius_lenslets
from ..stacks import PatternStack, lattice_offsets_um, stored_offset_pairs
from .render import RECTIFICATION_BLUR, Canvas, blur_as_rectified
from .weights import (
    ball_slice_weights,
    ball_strides,
    ball_weights_raw,
    check_lattice_depths,
    stack_depths,
)

__all__ = ["BALL_MODULES", "source_stack", "missing_depths"]

#: The modules whose code renders the balls (with :data:`~lfmloc.forward.build.PATTERN_MODULES`,
#: part of every ball stack's cache key).
BALL_MODULES = ("forward/balls/weights.py", "forward/balls/render.py", "forward/balls/sweep.py")
_BALL_CACHE_VERSION = 1


def _source_key(
    optics: Microscope, sampling: Sampling, radius_um: float, n_offsets: int, z: float
) -> str:
    return _cache.entry_key(
        {
            "what": "source-stack",
            "version": _BALL_CACHE_VERSION,
            "code": _cache.source_digest(*PATTERN_MODULES, *BALL_MODULES),
            "optics": optics_key(optics),
            "radius_um": round(float(radius_um), 6),
            "n_offsets": n_offsets,
            "sampling": sampling.to_dict(),
            "z_um": round(float(z), 6),
            "blur": RECTIFICATION_BLUR,
        }
    )


def missing_depths(
    optics: Microscope,
    depths_um: np.ndarray,
    radius_um: float,
    n_offsets: int = 5,
    sampling: Sampling | None = None,
) -> int:
    """How many depths of :func:`source_stack` are not in the on-disk cache yet
    (each costs a one-time wave-optics computation)."""
    sampling = choose_sampling(optics) if sampling is None else sampling
    n = 0
    for z in np.asarray(depths_um, dtype=float).ravel():
        key = _source_key(optics, sampling, radius_um, n_offsets, float(z))
        n += not (_cache.cache_dir() / "sources" / f"{key}.npz").exists()
    return n


def source_stack(
    optics: Microscope,
    depths_um: np.ndarray,
    radius_um: float,
    n_offsets: int = 5,
    *,
    sampling: Sampling | None = None,
    points: PatternStack | None = None,
    cache: bool = True,
    progress: bool = False,
) -> PatternStack:
    """Light fields of balls of radius ``radius_um`` centred on a source lattice.

    Like :func:`lfmloc.forward.build.pattern_stack` at the pixel level (the rectified
    grid), with rectification blur, but every lattice node holds a whole ball
    (radius 0: a point). A ball anywhere is then the trilinear interpolation
    of its 8 nearest nodes (:func:`~lfmloc.forward.balls.render.source_light_field`): 8
    pattern additions instead of one per lattice point inside the ball (about 500 for 5 um),
    which is what makes the continuous fit of :mod:`lfmloc.localize` fast.
    Cached on disk per depth, as the point patterns are.

    Parameters
    ----------
    optics : Microscope
    depths_um : array of shape (M,)
        Evenly spaced depths of the lattice (um).
    radius_um : float
    n_offsets : int
        Lattice nodes per lenslet along x and y.
    sampling : Sampling, optional
    points : PatternStack, optional
        Pixel-level point patterns covering ``depths +- radius`` in 1 um steps
        (computed if needed).
    cache, progress : bool

    Returns
    -------
    PatternStack
        ``level == "pixel"``; ``pattern(m, a, b)`` is the ball at depth
        ``depths_um[m]`` and offsets ``(offsets_um[a], offsets_um[b])`` (y, x).
    """
    depths = np.asarray(depths_um, dtype=float).ravel()
    check_lattice_depths(depths)
    if not (np.isfinite(radius_um) and radius_um >= 0):
        raise InputError(f"radius_um = {radius_um} must be finite and >= 0")
    if sampling is None:
        sampling = choose_sampling(optics)
    pairs = stored_offset_pairs(optics, n_offsets)
    q = sampling.pixels_per_lenslet
    offsets = lattice_offsets_um(optics, n_offsets)
    step = optics.lenslet_pitch_specimen_um / n_offsets
    unique: list[np.ndarray | None] = [None] * len(depths)
    radii = np.zeros(len(depths), dtype=int)
    todo = []
    for m, z in enumerate(depths):
        key = _source_key(optics, sampling, radius_um, n_offsets, float(z))
        path = _cache.cache_dir() / "sources" / f"{key}.npz"
        arr = _cache.load_array(path, key) if cache else None
        if (
            arr is not None
            and arr.dtype == np.float32
            and arr.ndim == 3
            and arr.shape[0] == len(pairs)
            and arr.shape[1] == arr.shape[2]
            and arr.shape[1] % q == 0
        ):
            unique[m] = arr
            radii[m] = arr.shape[1] // q // 2
            continue
        todo.append(m)
    if todo:
        if radius_um > 0:
            need = stack_depths(depths[todo], radius_um, 1.0)
        else:  # points sit on the lattice's own depths: an evenly spaced run of them
            need = depths[todo[0] : todo[-1] + 1]
        if points is None or not np.all(
            [np.any(np.abs(points.depths_um - z) < 1e-6) for z in need]
        ):
            points = PatternComputer(optics, sampling).stack(
                need, n_offsets, level="pixel", cache=cache, progress=progress
            )
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc="one-time build: balls", unit="depth")

        def render(run: list[int], stop=None) -> None:  # neighbours share their slices
            def done(b: int, ball: np.ndarray, reach: int) -> None:
                m = run[b]
                arr, reach = _trim(ball, q, reach)
                unique[m] = arr
                radii[m] = reach
                if cache:
                    key = _source_key(optics, sampling, radius_um, n_offsets, float(depths[m]))
                    _cache.save_array(_cache.cache_dir() / "sources" / f"{key}.npz", key, arr)
                if bar is not None:
                    bar.update()

            if radius_um == 0:  # points: trilinear weights on the lattice, nothing to share
                _points_on_lattice(points, n_offsets, step, depths[run], pairs, done, stop)
            else:
                sweep = _BallSweep(
                    points, n_offsets, step, radius_um, depths[run], pairs, depths[todo]
                )
                sweep.run(done, stop)

        # balls: one thread, each ring addition a BLAS saxpy that uses the cores itself (8 um
        # balls of the paper's optics over -60..60 um, 2 cores: 14.5 s; 26 s with BLAS on one
        # core; two threads of it contend, 21.5 s); points: a thread per run of depths
        workers = 1 if radius_um > 0 else min(parallel.n_workers(), len(todo))
        try:
            if workers > 1:
                reach = footprint_radius_lenslets(
                    optics, depths[todo] - optics.native_plane_offset_um
                )
                cost = list((2 * reach + 3) ** 2)  # a ball's cost grows with its window's area
                runs = parallel.split(cost, 2 * workers, contiguous=True)
                parallel.run(
                    render, [([todo[i] for i in r],) for r in runs], workers, with_stop=True
                )
            else:
                render(todo)
        finally:
            if bar is not None:
                bar.close()
    return PatternStack(
        optics,
        sampling,
        "pixel",
        depths,
        offsets,
        radii,
        [u for u in unique],  # type: ignore
    )


def _points_on_lattice(
    points: PatternStack,
    n_offsets: int,
    step_um: float,
    depths_um: np.ndarray,
    pairs: list[tuple[float, float]],
    done,
    stop=None,
) -> None:
    """Point sources at ``depths_um`` on each offset pair, trilinearly interpolated on the
    point lattice (:func:`~lfmloc.forward.balls.weights.ball_weights_raw` with radius 0), handed to
    ``done(b, arr, reach)`` as :meth:`_BallSweep.run` does."""
    q, rl = points.samples_per_lenslet, points.radius_lenslets
    for b, z in enumerate(np.asarray(depths_um, dtype=float)):
        if stop is not None and stop.is_set():
            return
        raw = [
            ball_weights_raw(
                points.optics,
                points.depths_um,
                n_offsets,
                ub * step_um,
                ua * step_um,
                float(z),
                0.0,
            )
            for ua, ub in pairs
        ]
        reach = max(
            int(rl[e.depth_index]) + max(abs(e.lenslet_row), abs(e.lenslet_col))
            for w, _ in raw
            for e in w
        )
        side = (2 * reach + 1) * q
        arr = np.empty((len(pairs), side, side), dtype=np.float32)
        canvas = Canvas((2 * reach + 1, 2 * reach + 1), q, (-reach, -reach))
        for i, (w, total) in enumerate(raw):
            img = canvas.clear()
            canvas.add(points, w, scale=1.0 / total)
            arr[i] = blur_as_rectified(img)
        done(b, arr, reach)


class _BallSweep:
    """Renders balls centred on source-lattice nodes, sweeping the point lattice's depths once.

    A ball's raw lattice weights (:func:`~lfmloc.forward.balls.weights.ball_slice_weights`)
    on the point lattice's depth ``p`` depend only on the lateral offset of the
    centre and on ``d = |p - z|``, and they do not decrease as ``d`` shrinks:
    the slices at one depth of all the balls that reach it are nested discs.
    So at each depth ``p`` (increasing) and offset pair the slices are summed
    from the smallest disc (largest ``d``) outwards, each one the previous plus
    the ring of weights that grew, and each is added to the balls at
    ``p - d`` and ``p + d``: about two pattern additions per lattice point of
    the largest disc (a point's weight ramps up over a few slices), where
    rendering every slice by itself costs one per point of every disc; 1.8-2.3
    times faster for the 5 and 8 um balls of the paper's optics. The rings are
    added on a :class:`~lfmloc.forward.balls.render.Canvas` per depth (one fused BLAS ``saxpy`` per
    pattern over contiguous memory: 4-6 times faster than a strided multiply
    and add). The sums are
    those of rendering each ball alone to float32 rounding (7e-7 relative L2
    at most on tests/test_build.py's balls). A ball is finished
    (normalised, rectification-blurred, handed on) as soon as the sweep is past
    its last slice. On lattices finer than
    :data:`~lfmloc.forward.balls.weights.STRIDE_LATTICE_UM` the slices
    far from focus are integrated on every other lattice point
    (:func:`~lfmloc.forward.balls.weights.ball_strides`).
    """

    def __init__(
        self,
        points: PatternStack,
        n_offsets: int,
        step_um: float,
        radius_um: float,
        ball_depths_um: np.ndarray,
        pairs: list[tuple[float, float]],
        chain_depths_um: np.ndarray,
    ) -> None:
        self.points, self.n, self.step, self.radius = points, n_offsets, step_um, radius_um
        self.pairs = pairs
        # the discs are summed through the slices of all the balls being built, not only
        # this sweep's: the same sums (to the bit) however the balls are split into runs
        # (source_stack now sweeps them in one run: two threads were slower than one)
        self.chain = np.asarray(chain_depths_um, dtype=float)
        self.q = points.samples_per_lenslet
        depths = points.depths_um
        self.dz = float(depths[1] - depths[0]) if len(depths) > 1 else 1.0
        self.strides = ball_strides(points.optics, depths, n_offsets)
        self._weights: dict[tuple, tuple[np.ndarray, ...]] = {}
        self._rings: dict[tuple, list[tuple]] = {}
        self.balls = np.asarray(ball_depths_um, dtype=float)
        self.slices: list[np.ndarray] = []  # per ball: the lattice depths it covers
        for z in self.balls:
            ms = np.nonzero(np.abs(depths - z) <= radius_um + self.dz)[0]
            if (
                len(ms) == 0
                or z - radius_um < depths[0] - self.dz / 2
                or (z + radius_um > depths[-1] + self.dz / 2)
            ):
                raise InputError(
                    f"ball at z = {z} um with radius {radius_um} um reaches outside the "
                    f"stack's depths [{depths[0]}, {depths[-1]}] um"
                )
            self.slices.append(ms)
        for b in range(len(self.balls)):
            if any(self.total(b, i) <= 0 for i in range(len(pairs))):
                raise InputError(f"radius_um = {radius_um} is too small for the stack's lattice")

    def _d(self, m: int, z: float) -> float:
        return round(abs(float(self.points.depths_um[m]) - z), 6)

    def weights(self, i: int, d: float, stride: int) -> tuple[dict, int]:
        """Slice ``d`` from the centre of pair ``i``'s ball: its weights keyed by
        ``(a, b, k, l)`` (offset indices, lenslets) and its lateral reach in lenslets."""
        key = (i, d, stride)
        if key not in self._weights:
            ua, ub = self.pairs[i]
            gy, gx, w = ball_slice_weights(
                self.step,
                self.n,
                ub * self.step,
                ua * self.step,
                d,
                self.radius,
                stride=stride,
                ramp_um=max(self.step * stride, self.dz),
            )
            n = self.n
            keys = zip(
                (gy % n).tolist(),
                (gx % n).tolist(),
                (gy // n).tolist(),
                (gx // n).tolist(),
                strict=True,
            )
            ext = int(max(np.max(np.abs(gy // n)), np.max(np.abs(gx // n)))) if len(w) else 0
            self._weights[key] = (dict(zip(keys, w.tolist(), strict=True)), ext)
        return self._weights[key]

    def ring(self, m: int, i: int, d: float, d_prev: float | None) -> tuple[list[tuple], int]:
        """The weights ``((a, b, k, l), w)`` (offset indices, lenslets) that take the slice
        ``d_prev`` (a smaller disc; None: nothing) of depth ``m`` to the slice ``d``, and
        their lateral reach in lenslets."""
        st = int(self.strides[m])
        key = (i, d, d_prev, st)
        if key not in self._rings:
            grown = dict(self.weights(i, d, st)[0])
            if d_prev is not None:
                for kk, v in self.weights(i, d_prev, st)[0].items():
                    grown[kk] = grown.get(kk, 0.0) - v
            entries = [(kk, v) for kk, v in grown.items() if v != 0.0]
            ext = max((max(abs(kk[2]), abs(kk[3])) for kk, _ in entries), default=0)
            self._rings[key] = (entries, ext)
        return self._rings[key]

    def reach(self, b: int) -> int:
        """Lateral reach (lenslets) of ball ``b``'s window: its widest slice."""
        z = float(self.balls[b])
        rl = self.points.radius_lenslets
        return max(
            int(rl[m]) + self.weights(i, self._d(m, z), int(self.strides[m]))[1]
            for m in self.slices[b]
            for i in range(len(self.pairs))
            if self.weights(i, self._d(m, z), int(self.strides[m]))[0]
        )

    def total(self, b: int, i: int) -> float:
        z = float(self.balls[b])
        return float(
            sum(
                sum(self.weights(i, self._d(m, z), int(self.strides[m]))[0].values())
                for m in self.slices[b]
            )
        )

    def run(self, done, stop=None) -> None:
        """Render every ball; ``done(b, arr, reach)`` gets ball ``b`` when it is finished:
        ``(len(pairs), side, side)`` float32, ``reach`` lenslets from the middle."""
        q, rl = self.q, self.points.radius_lenslets
        last = {b: int(ms[-1]) for b, ms in enumerate(self.slices)}
        users: dict[int, list[int]] = {}
        for b, ms in enumerate(self.slices):
            for m in ms:
                users.setdefault(int(m), []).append(b)
        acc: dict[int, tuple[np.ndarray, int]] = {}
        for m in sorted(users):
            if stop is not None and stop.is_set():
                return
            for b in users[m]:
                if b not in acc:
                    r = self.reach(b)
                    acc[b] = (
                        np.zeros(
                            (len(self.pairs), (2 * r + 1) * q, (2 * r + 1) * q), dtype=np.float32
                        ),
                        r,
                    )
            st = int(self.strides[m])
            by_d: dict[float, list[int]] = {}
            for b in users[m]:
                by_d.setdefault(self._d(m, float(self.balls[b])), []).append(b)
            p = float(self.points.depths_um[m])
            near = self.chain[np.abs(self.chain - p) <= self.radius + self.dz]
            ds = sorted({self._d(m, float(z)) for z in near} | set(by_d), reverse=True)
            ds = [d for d in ds if d >= min(by_d)]  # smallest disc first, to the largest used
            ds_by = [[d for d in ds if self.weights(i, d, st)[0]] for i in range(len(self.pairs))]
            # one canvas for every pair at this depth, wide enough for the largest disc
            big = int(rl[m]) + max(
                (self.weights(i, di[-1], st)[1] for i, di in enumerate(ds_by) if di), default=0
            )
            canvas = Canvas((2 * big + 1, 2 * big + 1), q, (-big, -big))
            for i, ds_i in enumerate(ds_by):
                if not ds_i:
                    continue
                img = canvas.clear()
                prev = None
                for d in ds_i:
                    canvas.add_moved(self.points, m, *self.ring(m, i, d, prev))
                    prev = d
                    r = int(rl[m]) + self.weights(i, d, st)[1]
                    part = img[(big - r) * q : (big + r + 1) * q, (big - r) * q : (big + r + 1) * q]
                    for b in by_d.get(d, ()):
                        arr, rb = acc[b]
                        o = (rb - r) * q
                        arr[i, o : o + part.shape[0], o : o + part.shape[1]] += part
            for b in users[m]:
                if last[b] == m:
                    arr, rb = acc.pop(b)
                    for i in range(len(self.pairs)):
                        arr[i] *= np.float32(1.0 / self.total(b, i))
                        arr[i] = blur_as_rectified(arr[i])
                    done(b, arr, rb)


def _trim(arr: np.ndarray, q: int, reach: int, rel: float = 5e-4) -> tuple[np.ndarray, int]:
    """Drop the outer rings of lenslets that together hold less than ``rel`` of the light."""
    n = 2 * reach + 1
    per = arr.reshape(arr.shape[0], n, q, n, q).sum(axis=(2, 4)).max(axis=0)
    kk, ll = np.meshgrid(np.arange(n) - reach, np.arange(n) - reach, indexing="ij")
    ring = np.maximum(np.abs(kk), np.abs(ll))
    energy = np.bincount(ring.ravel(), weights=per.ravel(), minlength=reach + 1)
    outside = np.cumsum(energy[::-1])[::-1]  # outside[r]: light in rings >= r
    total = max(float(outside[0]), 1e-30)
    keep = reach
    while keep > 1 and outside[keep] < rel * total:
        keep -= 1
    cut = (reach - keep) * q
    if cut == 0:
        return arr, reach
    return np.ascontiguousarray(arr[:, cut:-cut, cut:-cut]), keep
