"""Depth-aware EPI dictionaries (method.md section 4).

An atom is the epipolar image (EPI) of one source at the centre of a lenslet
and at one depth: the light field ``L[i, j, k, l]`` of the source on its own
lenslet row ``k``, summed over the angular rows ``i``, as a function of the
angular column ``j`` (the channel) and the lenslet column ``l`` (the
convolution axis). Lateral position is handled by shifting the atom along
``l`` (convolution), so only depth needs atoms. The same atoms serve the
vertical EPIs (``j`` and ``l`` swapped for ``i`` and ``k``): a source at a
lenslet centre is symmetric under that transpose for square lenslets.

Kinds of atoms:

``"ball"``
    A uniform ball of radius ``r*`` (the paper's, default 5 um), from the
    wave-optics patterns of :mod:`lfmloc.forward.psf`.
``"point"``
    The wave-optics pattern of a point source.
``"ray"``
    Straight sheared lines: the ray of each angular sample crosses the native
    object plane ``z tan(theta_j)`` from the source (the phase-space-style
    baseline), one lenslet wide.

Light fields of sources (:func:`ball_light_field`) come out in photons per
rectified pixel per emitted photon, the unit of :func:`lfmloc.decode.lightfield.rectify`.
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.linalg import blas as _blas

from .. import cache as _cache
from ..errors import InputError
from ..forward import psf
from ..optics import Microscope

__all__ = [
    "Dictionary",
    "build_dictionary",
    "ball_light_field",
    "image_to_lightfield",
    "ray_shift_lenslets",
    "stack_depths",
    "KINDS",
    "source_stack",
    "source_light_field",
    "missing_depths",
]

KINDS = ("ball", "point", "ray")
_DICT_VERSION = 1


def image_to_lightfield(image: np.ndarray, n_angular: int) -> np.ndarray:
    """Lenslet-aligned image ``(K q, L q)`` to ``L[i, j, k, l]``, shape ``(q, q, K, L)``."""
    q = int(n_angular)
    h, w = image.shape
    if h % q or w % q:
        raise InputError(f"image shape {image.shape} is not a whole number of {q}-pixel lenslets")
    return image.reshape(h // q, q, w // q, q).transpose(1, 3, 0, 2)


def stack_depths(depths_um: np.ndarray, radius_um: float, step_um: float = 1.0) -> np.ndarray:
    """Depth lattice (``step_um`` apart, on multiples of it) that holds balls at ``depths_um``."""
    lo = math.floor((float(np.min(depths_um)) - radius_um) / step_um) - 1
    hi = math.ceil((float(np.max(depths_um)) + radius_um) / step_um) + 1
    return np.arange(lo, hi + 1) * step_um


def ball_light_field(
    stack: psf.PatternStack,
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
    weights = psf.ball_weights(
        stack.optics, stack.depths_um, len(stack.offsets_um), x_um, y_um, z_um, radius_um
    )
    q = stack.samples_per_lenslet
    image = np.zeros((n_lenslets * q, n_lenslets * q))
    half = n_lenslets // 2
    psf.render_weights(
        stack, weights, image, (centre_lenslet[0] - half, centre_lenslet[1] - half)
    )
    if rectification_blur:
        image = _blur(image)
    return image_to_lightfield(image, q), centre_lenslet


_BLUR = 1.0 / 12.0


def _blur(image: np.ndarray) -> np.ndarray:
    out = image * (1.0 - 2.0 * _BLUR)
    out[1:] += _BLUR * image[:-1]
    out[:-1] += _BLUR * image[1:]
    res = out * (1.0 - 2.0 * _BLUR)
    res[:, 1:] += _BLUR * out[:, :-1]
    res[:, :-1] += _BLUR * out[:, 1:]
    return res


def ray_shift_lenslets(optics: Microscope, n_angular: int, z_um: float) -> np.ndarray:
    """Lenslet shift of each angular sample's ray at depth ``z_um`` (ray atoms).

    Angular pixel ``j`` samples the pupil at ``rho = (j - c) / R`` with ``R``
    the pupil's radius in rectified pixels; its ray leaves the source at
    ``sin(theta) = rho NA / n`` and crosses the native object plane
    ``z tan(theta)`` away, i.e. ``z tan(theta) / p`` lenslets. Samples outside
    the pupil get NaN.
    """
    c = (n_angular - 1) / 2.0
    radius_px = optics.micro_image_fill * n_angular / 2.0
    rho = (np.arange(n_angular) - c) / radius_px
    s = rho * optics.numerical_aperture / optics.medium_index
    out = np.full(n_angular, np.nan)
    inside = np.abs(rho) <= 1.0
    t = s[inside] / np.sqrt(1.0 - s[inside] ** 2)
    out[inside] = z_um * t / optics.lenslet_pitch_specimen_um
    return out


def _source_key(optics: Microscope, sampling: psf.Sampling, radius_um: float, n_offsets: int,
                z: float) -> str:
    return _cache_key(
        optics,
        {
            "what": "source-stack",
            "radius_um": round(float(radius_um), 6),
            "n_offsets": n_offsets,
            "sampling": sampling.to_dict(),
            "z_um": round(float(z), 6),
            "blur": _BLUR,
        },
    )


def missing_depths(
    optics: Microscope,
    depths_um: np.ndarray,
    radius_um: float,
    n_offsets: int = 5,
    sampling: psf.Sampling | None = None,
) -> int:
    """How many depths of :func:`source_stack` are not in the on-disk cache yet
    (each costs a one-time wave-optics computation)."""
    sampling = psf.choose_sampling(optics) if sampling is None else sampling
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
    sampling: psf.Sampling | None = None,
    points: psf.PatternStack | None = None,
    cache: bool = True,
    progress: bool = False,
) -> psf.PatternStack:
    """Light fields of balls of radius ``radius_um`` centred on a source lattice.

    Like :func:`lfmloc.forward.psf.pattern_stack` at the pixel level (the rectified
    grid), with rectification blur, but every lattice node holds a whole ball
    (radius 0: a point). A ball anywhere is then the trilinear interpolation
    of its 8 nearest nodes (:func:`source_light_field`): 8 pattern additions
    instead of one per lattice point inside the ball (about 500 for 5 um),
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
    sampling : psf.Sampling, optional
    points : psf.PatternStack, optional
        Pixel-level point patterns covering ``depths +- radius`` in 1 um steps
        (computed if needed).
    cache, progress : bool

    Returns
    -------
    psf.PatternStack
        ``level == "pixel"``; ``pattern(m, a, b)`` is the ball at depth
        ``depths_um[m]`` and offsets ``(offsets_um[a], offsets_um[b])`` (y, x).
    """
    depths = np.asarray(depths_um, dtype=float).ravel()
    _check_depths(depths)
    if not (np.isfinite(radius_um) and radius_um >= 0):
        raise InputError(f"radius_um = {radius_um} must be finite and >= 0")
    if sampling is None:
        sampling = psf.choose_sampling(optics)
    pairs = psf.stored_offset_pairs(optics, n_offsets)
    q = sampling.pixels_per_lenslet
    offsets = psf.lattice_offsets_um(optics, n_offsets)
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
            points = psf.PatternComputer(optics, sampling).stack(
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
                sweep = _BallSweep(points, n_offsets, step, radius_um, depths[run], pairs,
                                   depths[todo])  # fmt: skip
                sweep.run(done, stop)

        from .. import parallel

        # balls: one thread, each ring addition a BLAS saxpy that uses the cores itself (8 um
        # balls of the paper's optics over -60..60 um, 2 cores: 14.5 s; 26 s with BLAS on one
        # core; two threads of it contend, 21.5 s); points: a thread per run of depths
        workers = 1 if radius_um > 0 else min(parallel.n_workers(), len(todo))
        try:
            if workers > 1:
                reach = psf.footprint_radius_lenslets(
                    optics, depths[todo] - optics.native_plane_offset_um
                )
                cost = list((2 * reach + 3) ** 2)  # a ball's cost grows with its window's area
                runs = parallel.split(cost, 2 * workers, contiguous=True)
                parallel.run(render, [([todo[i] for i in r],) for r in runs], workers,
                             with_stop=True)  # fmt: skip
            else:
                render(todo)
        finally:
            if bar is not None:
                bar.close()
    return psf.PatternStack(
        optics, sampling, "pixel", depths, offsets, radii, [u for u in unique]  # type: ignore
    )


#: A slice of a ball is integrated on every other lattice point when the lattice is this fine
#: (um, at the specimen; the paper's is 1.0) ...
STRIDE_LATTICE_UM = 0.5
#: ... and the slice's light is spread over at least this many lenslets (its footprint's
#: radius), where the pattern varies slowly enough with the source's position
#: (relative L2 error of a slice <= 0.5 % on the 60x / 1.2 NA GUV optics, 0.05-0.08 % for
#: a whole 5 um ball; nearer focus it is 1-20 %).
STRIDE_FOOTPRINT_LENSLETS = 6.0


def ball_strides(optics: Microscope, depths_um: np.ndarray, n_offsets: int) -> np.ndarray:
    """Lateral strides (1 or 2) of the ball integration per lattice depth
    (:func:`lfmloc.forward.psf.ball_weights_raw`): 2 where the source lattice is
    at most :data:`STRIDE_LATTICE_UM` and the depth's footprint at least
    :data:`STRIDE_FOOTPRINT_LENSLETS` lenslets, else 1."""
    h = optics.lenslet_pitch_specimen_um / n_offsets
    reach = psf.footprint_radius_lenslets(
        optics, np.abs(np.asarray(depths_um, dtype=float) - optics.native_plane_offset_um)
    )
    fine = h <= STRIDE_LATTICE_UM + 1e-12
    return np.where(fine & (reach >= STRIDE_FOOTPRINT_LENSLETS), 2, 1)


def _points_on_lattice(points: psf.PatternStack, n_offsets: int, step_um: float,
                       depths_um: np.ndarray, pairs: list[tuple[float, float]], done,
                       stop=None) -> None:  # fmt: skip
    """Point sources at ``depths_um`` on each offset pair, trilinearly interpolated on the
    point lattice (:func:`lfmloc.forward.psf.ball_weights_raw` with radius 0), handed to
    ``done(b, arr, reach)`` as :meth:`_BallSweep.run` does."""
    q, rl = points.samples_per_lenslet, points.radius_lenslets
    for b, z in enumerate(np.asarray(depths_um, dtype=float)):
        if stop is not None and stop.is_set():
            return
        raw = [psf.ball_weights_raw(points.optics, points.depths_um, n_offsets, ub * step_um,
                                    ua * step_um, float(z), 0.0) for ua, ub in pairs]  # fmt: skip
        reach = max(int(rl[e[0]]) + max(abs(e[3]), abs(e[4])) for w, _ in raw for e in w)
        side = (2 * reach + 1) * q
        arr = np.empty((len(pairs), side, side), dtype=np.float32)
        for i, (w, total) in enumerate(raw):
            img = np.zeros((side, side), dtype=np.float32)
            psf.render_weights(points, w, img, (-reach, -reach), scale=1.0 / total)
            arr[i] = _blur(img)
        done(b, arr, reach)


class _BallSweep:
    """Renders balls centred on source-lattice nodes, sweeping the point lattice's depths once.

    A ball's raw lattice weights (:func:`lfmloc.forward.psf.ball_slice_weights`)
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
    added on a :class:`_Canvas` per depth (one fused BLAS ``saxpy`` per
    pattern over contiguous memory: 4-6 times faster than a strided multiply
    and add). The sums are
    those of rendering each ball alone to float32 rounding (7e-7 relative L2
    at most on tests/test_build.py's balls). A ball is finished
    (normalised, rectification-blurred, handed on) as soon as the sweep is past
    its last slice. On lattices finer than :data:`STRIDE_LATTICE_UM` the slices
    far from focus are integrated on every other lattice point
    (:func:`ball_strides`).
    """

    def __init__(self, points: psf.PatternStack, n_offsets: int, step_um: float,
                 radius_um: float, ball_depths_um: np.ndarray,
                 pairs: list[tuple[float, float]],
                 chain_depths_um: np.ndarray) -> None:  # fmt: skip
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
            if len(ms) == 0 or z - radius_um < depths[0] - self.dz / 2 or (
                    z + radius_um > depths[-1] + self.dz / 2):  # fmt: skip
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
            gy, gx, w = psf.ball_slice_weights(
                self.step, self.n, ub * self.step, ua * self.step, d, self.radius,
                stride=stride, ramp_um=max(self.step * stride, self.dz),
            )  # fmt: skip
            n = self.n
            keys = zip((gy % n).tolist(), (gx % n).tolist(), (gy // n).tolist(),
                       (gx // n).tolist(), strict=True)  # fmt: skip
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
            for m in self.slices[b] for i in range(len(self.pairs))
            if self.weights(i, self._d(m, z), int(self.strides[m]))[0]
        )  # fmt: skip

    def total(self, b: int, i: int) -> float:
        z = float(self.balls[b])
        return float(sum(
            sum(self.weights(i, self._d(m, z), int(self.strides[m]))[0].values())
            for m in self.slices[b]
        ))  # fmt: skip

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
                    acc[b] = (np.zeros((len(self.pairs), (2 * r + 1) * q, (2 * r + 1) * q),
                                       dtype=np.float32), r)  # fmt: skip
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
            big = int(rl[m]) + max((self.weights(i, di[-1], st)[1] for i, di in
                                    enumerate(ds_by) if di), default=0)  # fmt: skip
            canvas = _Canvas(self.points, m, big)
            for i, ds_i in enumerate(ds_by):
                if not ds_i:
                    continue
                img = canvas.clear()
                prev = None
                for d in ds_i:
                    canvas.add(self.ring(m, i, d, prev))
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
                        arr[i] = _blur(arr[i])
                    done(b, arr, rb)


def _axpy_in_place() -> bool:
    """Whether SciPy's BLAS ``saxpy`` updates a contiguous float32 view in place."""
    y = np.zeros(8, dtype=np.float32)
    view = y[2:6]
    out = _blas.saxpy(np.ones(4, dtype=np.float32), view, a=2.0)
    return bool(np.shares_memory(out, y) and y[2] == 2.0 and y[1] == 0.0)


_AXPY = _axpy_in_place()


class _Canvas:
    """A lenslet-aligned float32 image at one depth of a point stack, square and ``2 big + 1``
    lenslets wide (lenslet ``(0, 0)`` of the ring entries at its middle), that adds the
    stack's patterns moved by whole lenslets as one fused ``y += w x`` (BLAS ``saxpy``)
    over contiguous memory each.

    Each sub-lenslet class's pattern is copied once into rows as wide as the canvas,
    with zero columns on both sides; a pattern moved by ``l`` lenslets along the rows is
    then a run of the flattened canvas starting ``l q`` samples off, and the zeros that
    wrap into the neighbouring rows add nothing (a guard row above and below takes the
    ones before the first row and after the last). 2.5 times faster than a strided
    multiply and add on the patterns of 60 um; the sums agree to float32 rounding.
    """

    def __init__(self, points: psf.PatternStack, m: int, big: int) -> None:
        self.points, self.m, self.big = points, m, big
        self.q = q = points.samples_per_lenslet
        self.r = int(points.radius_lenslets[m])
        self.w = (2 * big + 1) * q
        self.buf = np.zeros((self.w + 2) * self.w, dtype=np.float32)
        self._padded: dict[tuple[int, int], np.ndarray] = {}

    def clear(self) -> np.ndarray:
        """Zero the canvas; returns it as a ``(w, w)`` view."""
        self.buf[:] = 0.0
        return self.buf[self.w : self.w + self.w * self.w].reshape(self.w, self.w)

    def _pattern(self, a: int, b: int) -> np.ndarray:
        key = (a, b)
        if key not in self._padded:
            pat = self.points.pattern(self.m, a, b)
            rows = np.zeros((pat.shape[0], self.w), dtype=np.float32)
            c = (self.big - self.r) * self.q
            rows[:, c : c + pat.shape[1]] = pat
            self._padded[key] = rows.ravel()
        return self._padded[key]

    def add(self, ring: tuple[list[tuple], int]) -> None:
        """Add ``w * pattern(m, a, b)`` at lenslet ``(k, l)`` for each ``((a, b, k, l), w)`` of
        a :meth:`_BallSweep.ring` whose reach is at most ``big - r`` lenslets."""
        entries, ext = ring
        q, w, lim, buf = self.q, self.w, self.big - self.r, self.buf
        if ext > lim:
            raise ValueError("ring entry outside the canvas")  # internal invariant
        padded, row = self._padded, (lim * q + 1) * w
        for (a, b, k, l), v in entries:
            src = padded.get((a, b))
            if src is None:
                src = self._pattern(a, b)
            start = row + k * q * w + l * q  # w + (k + lim) q w + l q
            if _AXPY:
                _blas.saxpy(src, buf[start : start + src.size], a=v)
            else:  # pragma: no cover - a BLAS that copies y
                buf[start : start + src.size] += np.float32(v) * src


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


def source_light_field(
    stack: psf.PatternStack,
    x_um: float,
    y_um: float,
    z_um: float,
    n_lenslets: int,
    centre_lenslet: tuple[int, int],
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Light field of the source of a :func:`source_stack` at any position.

    Trilinear interpolation between the 8 lattice nodes around
    ``(x, y, z)`` (lenslet frame, um).

    Returns
    -------
    ndarray, shape (N, N, n_lenslets, n_lenslets)
        ``L[i, j, k, l]`` per emitted photon, the window centred on lenslet
        ``centre_lenslet``.
    """
    weights = psf.ball_weights(
        stack.optics, stack.depths_um, len(stack.offsets_um), x_um, y_um, z_um, 0.0
    )
    q = stack.samples_per_lenslet
    if out is None:
        out = np.zeros((n_lenslets * q, n_lenslets * q))
    else:
        out[:] = 0.0
    half = n_lenslets // 2
    psf.render_weights(stack, weights, out, (centre_lenslet[0] - half, centre_lenslet[1] - half))
    return image_to_lightfield(out, q)


@dataclass(frozen=True, eq=False)
class Dictionary:
    """EPI atoms over depth.

    Attributes
    ----------
    atoms : ndarray, float32, shape (M, N, W)
        ``atoms[m, j, w]``: channel ``j`` (angular sample), lenslet
        ``w - W // 2`` from the source's lenslet; unit L2 norm.
    depths_um : ndarray, shape (M,)
    norms : ndarray, shape (M,)
        L2 norm of each atom before normalisation, for a source emitting one
        detected photon (``0`` marks a unit-less kind, ``ray``): a coefficient
        ``c`` is ``c / norms[m]`` detected photons.
    kind : str
    radius_um : float
    optics : Microscope
    """

    atoms: np.ndarray
    depths_um: np.ndarray
    norms: np.ndarray
    kind: str
    radius_um: float
    optics: Microscope

    def __post_init__(self) -> None:
        a = self.atoms
        if a.ndim != 3 or a.shape[2] % 2 == 0:
            raise InputError(f"atoms have shape {a.shape}; expected (M, N, W) with W odd")
        if len(self.depths_um) != a.shape[0] or len(self.norms) != a.shape[0]:
            raise InputError("a dictionary needs one depth and one norm per atom")
        if self.kind not in KINDS:
            raise InputError(f"kind = {self.kind!r} must be one of {', '.join(KINDS)}")

    @property
    def centre(self) -> int:
        """Index along ``W`` of the source's lenslet."""
        return self.atoms.shape[2] // 2

    @property
    def n_atoms(self) -> int:
        return int(self.atoms.shape[0])

    @property
    def depth_step_um(self) -> float:
        d = self.depths_um
        return float(d[1] - d[0]) if len(d) > 1 else 0.0

    def check_depths(self, low_um: float, high_um: float) -> None:
        """Refuse a requested depth range the atoms do not cover."""
        d0, d1 = float(self.depths_um[0]), float(self.depths_um[-1])
        if low_um < d0 - 1e-9 or high_um > d1 + 1e-9:
            raise InputError(
                f"depth range [{low_um:g}, {high_um:g}] um is outside the dictionary's "
                f"[{d0:g}, {d1:g}] um; build a dictionary with --depths covering it"
            )

    def save(self, path: str | os.PathLike) -> None:
        """Write an ``.npz`` file (atoms, depths, norms, kind, radius, optics TOML)."""
        np.savez(
            path,
            atoms=self.atoms,
            depths_um=self.depths_um,
            norms=self.norms,
            kind=np.array(self.kind),
            radius_um=np.array(self.radius_um),
            optics=np.array(self.optics.to_toml()),
            version=np.array(_DICT_VERSION),
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> Dictionary:
        """Read a file written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as f:
                optics = Microscope.from_toml_string(str(f["optics"]))
                return cls(
                    f["atoms"].astype(np.float32),
                    f["depths_um"].astype(float),
                    f["norms"].astype(float),
                    str(f["kind"]),
                    float(f["radius_um"]),
                    optics,
                )
        except FileNotFoundError:
            raise InputError(f"{path}: no such dictionary file") from None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise InputError(
                f"{path}: not an lfmloc dictionary ({type(exc).__name__}); "
                "make one with `lfmloc dictionary`"
            ) from None


def _half_width(optics: Microscope, depths: np.ndarray, radius_um: float) -> int:
    dist = np.abs(np.asarray(depths) - optics.native_plane_offset_um) + radius_um
    reach = float(np.max(psf.footprint_radius_lenslets(optics, dist)))
    return int(math.ceil(reach + radius_um / optics.lenslet_pitch_specimen_um + 0.5)) + 1


def _cache_key(optics: Microscope, payload: dict) -> str:
    payload = dict(payload)
    payload.update({"version": _DICT_VERSION,
                    "code": _cache.source_digest("forward/psf.py", "localize/dictionary.py"),
                    "optics": psf.optics_key(optics)})  # fmt: skip
    return _cache.entry_key(payload)


def _check_depths(depths: np.ndarray) -> None:
    if depths.ndim != 1 or len(depths) == 0 or not np.all(np.isfinite(depths)):
        raise InputError("depths_um must be a non-empty 1-D array of finite depths (um)")
    if len(depths) > 1:
        st = np.diff(depths)
        if np.any(st <= 0) or np.ptp(st) > 1e-6 * abs(st[0]):
            raise InputError("depths_um must be strictly increasing and evenly spaced")


def build_dictionary(
    optics: Microscope,
    depths_um: np.ndarray | None = None,
    *,
    kind: str = "ball",
    radius_um: float = 5.0,
    half_width_lenslets: int | None = None,
    n_offsets: int = 5,
    sampling: psf.Sampling | None = None,
    stack: psf.PatternStack | None = None,
    cache: bool = True,
    progress: bool = False,
) -> Dictionary:
    """Atoms for every depth in ``depths_um``.

    Parameters
    ----------
    optics : Microscope
    depths_um : array of shape (M,), optional
        Evenly spaced depths (um); default -60 to 60 um in 1 um steps.
    kind : {"ball", "point", "ray"}
    radius_um : float
        Ball radius ``r*`` (um); ignored by the other kinds.
    half_width_lenslets : int, optional
        Atoms span ``2 h + 1`` lenslets; default the largest footprint plus
        the ball plus one lenslet.
    n_offsets : int
        Source lattice of the ball (offsets per lenslet; :func:`lfmloc.forward.psf.ball_weights`).
    sampling : psf.Sampling, optional
    stack : psf.PatternStack, optional
        The :func:`source_stack` to take the atoms from (its depths must be
        ``depths_um``, with an odd ``n_offsets``); default computed (and
        cached) here.
    cache : bool
        Read and write the on-disk caches (patterns and atoms).
    progress : bool

    Returns
    -------
    Dictionary

    Examples
    --------
    >>> import numpy as np
    >>> from lfmloc.optics import Microscope
    >>> from lfmloc.localize.dictionary import build_dictionary
    >>> d = build_dictionary(Microscope.preset("song2020"), np.arange(-20.0, 21.0, 10.0),
    ...                      kind="ray")
    >>> d.atoms.shape                  # 5 depths, 19 angular samples, 15 lenslets
    (5, 19, 15)
    >>> bool(np.allclose(np.linalg.norm(d.atoms.reshape(5, -1), axis=1), 1.0))
    True
    """
    if kind not in KINDS:
        raise InputError(f"kind = {kind!r} must be one of {', '.join(KINDS)}")
    depths = np.arange(-60.0, 61.0, 1.0) if depths_um is None else np.asarray(depths_um, float)
    _check_depths(depths)
    if not (np.isfinite(radius_um) and radius_um >= 0):
        raise InputError(f"radius_um = {radius_um} must be finite and >= 0")
    if kind == "ball" and radius_um == 0:
        raise InputError("a ball dictionary needs radius_um > 0 (use kind='point' for points)")
    r = radius_um if kind == "ball" else 0.0
    h = _half_width(optics, depths, r) if half_width_lenslets is None else int(half_width_lenslets)
    if h < 1:
        raise InputError(f"half_width_lenslets = {h} must be >= 1")
    nw = 2 * h + 1
    if sampling is None:
        sampling = psf.choose_sampling(optics)
    n = sampling.pixels_per_lenslet
    key = _cache_key(
        optics,
        {
            "kind": kind,
            "radius_um": r,
            "depths": [round(float(z), 6) for z in depths],
            "h": h,
            "n_offsets": n_offsets,
            "sampling": sampling.to_dict(),
        },
    )
    path = _cache.cache_dir() / "dictionary" / f"{key}.npz"
    if cache and stack is None and path.exists():
        try:
            d = Dictionary.load(path)
            if d.atoms.shape == (len(depths), n, nw) and d.kind == kind:
                return d
        except InputError:
            pass  # recompute
    atoms = np.zeros((len(depths), n, nw))
    norms = np.zeros(len(depths))
    if kind == "ray":
        for m, z in enumerate(depths):
            shift = ray_shift_lenslets(optics, n, float(z))
            for j in np.nonzero(np.isfinite(shift))[0]:
                pos = h + shift[j]
                i0 = math.floor(pos)
                f = pos - i0
                for idx, wt in ((i0, 1.0 - f), (i0 + 1, f)):
                    if 0 <= idx < nw:
                        atoms[m, j, idx] += wt
            norms[m] = 0.0
    else:
        if stack is None:
            stack = source_stack(
                optics, depths, r, n_offsets, sampling=sampling, cache=cache, progress=progress
            )
        eff = optics.collection_efficiency
        c = (n_offsets - 1) // 2
        for m in range(len(depths)):
            pat = stack.pattern(m, c, c)
            rm = int(stack.radius_lenslets[m])
            lf = image_to_lightfield(pat, n)  # (N, N, 2 rm + 1, 2 rm + 1), source at rm
            row = lf[:, :, rm, :].sum(axis=0)  # (N, 2 rm + 1)
            lo, hi = max(rm - h, 0), min(rm + h + 1, 2 * rm + 1)
            atoms[m, :, lo - (rm - h) : hi - (rm - h)] = row[:, lo:hi] / eff
    nrm = np.linalg.norm(atoms.reshape(len(depths), -1), axis=1)
    if np.any(nrm == 0):
        raise InputError("an atom is empty; widen half_width_lenslets")
    if kind != "ray":
        norms = nrm
    d = Dictionary(
        (atoms / nrm[:, None, None]).astype(np.float32), depths, norms, kind, r, optics
    )
    if cache:
        _save_cached(d, path)
    return d


def _save_cached(d: Dictionary, path: Path) -> None:
    _cache.write_atomically(path, d.save)
