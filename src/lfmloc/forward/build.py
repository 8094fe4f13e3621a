"""The pattern builder: pattern stacks computed once per instrument and cached on disk.

:class:`PatternComputer` (and :func:`pattern_stack`, its one-call form)
computes the point patterns of every stored offset pair at each depth,
shares one Bessel matrix between depths, computes opposite depths of an
aberration-free instrument from one native-plane field, spreads depths over
threads (:mod:`lfmloc.parallel`), and keeps each depth in the cache
(:mod:`lfmloc.cache`) under a key of the optics fields the patterns depend
on (:data:`PSF_FIELDS`, :func:`optics_key`), the sampling, the level and the
code of the modules that compute them (:data:`PATTERN_MODULES`).
"""

from __future__ import annotations

import math
import threading

import numpy as np
import scipy.fft

from .. import cache as _cache
from .. import parallel
from ..errors import InputError
from ..optics import Microscope
from ..parallel import fft_workers
from .debye import DebyeEngine
from .propagate import Propagator, bin_samples, binning_factor
from .pupil import aberration_terms, pupil_is_radial
from .sampling import (
    Sampling,
    check_depths_in_model,
    choose_sampling,
    crop_radius_lenslets,
    gauss_legendre_order,
    model_depth_um,
)
from .stacks import PatternStack, lattice_offsets_um, stored_offset_pairs

__all__ = [
    "PSF_FIELDS",
    "PATTERN_MODULES",
    "MAX_STACK_BYTES",
    "optics_key",
    "PatternComputer",
    "pattern_stack",
]

_CACHE_VERSION = 2
#: The most memory one pattern stack may take (bytes).
MAX_STACK_BYTES = 8e9
#: Microscope fields that the light-field patterns depend on (the cache key).
PSF_FIELDS = (
    "magnification",
    "numerical_aperture",
    "medium_index",
    "wavelength_um",
    "lenslet_pitch_um",
    "lenslet_focal_length_um",
    "lenslet_shape",
    "zernike_rad",
    "native_plane_offset_um",
)
#: The modules whose code computes the point patterns (part of every cache key).
PATTERN_MODULES = (
    "forward/pupil.py",
    "forward/sampling.py",
    "forward/debye.py",
    "forward/propagate.py",
    "forward/stacks.py",
    "forward/build.py",
)


def optics_key(optics: Microscope) -> dict:
    """The optics fields the patterns depend on (:data:`PSF_FIELDS`), for cache keys and
    for checking that a dictionary or pattern stack belongs to an instrument."""
    return {f: getattr(optics, f) for f in PSF_FIELDS}


def _depth_key(optics: Microscope, sampling: Sampling, level: str, n_offsets: int, z: float) -> str:
    return _cache.entry_key(
        {
            "version": _CACHE_VERSION,
            "code": _cache.source_digest(*PATTERN_MODULES),
            "optics": optics_key(optics),
            "sampling": sampling.to_dict(),
            "level": level,
            "n_offsets": n_offsets,
            "z_um": round(float(z), 6),
        }
    )


def _depth_path(optics: Microscope, sampling: Sampling, level: str, n_offsets: int, z: float):
    """Where the cache keeps one depth's patterns."""
    return _cache.cache_dir() / "psf" / f"{_depth_key(optics, sampling, level, n_offsets, z)}.npz"


def _cache_load(path, key: str, n_unique: int, side: int) -> np.ndarray | None:
    arr = _cache.load_array(path, key)
    if (
        arr is None
        or arr.dtype != np.float32
        or arr.shape != (n_unique, side, side)
        or not np.all(np.isfinite(arr))
        or arr.min() < 0
    ):
        return None
    return arr


class PatternComputer:
    """Computes and caches pattern stacks for one optics and sampling.

    Holds the shared Bessel matrix and the propagation grids, so that calling
    :meth:`stack` for several depth ranges (for instance streaming over
    depths) costs no more than one call for all of them (the grids of a
    threaded build are each thread's own and are not kept).
    """

    def __init__(self, optics: Microscope, sampling: Sampling | None = None) -> None:
        self.optics = optics
        self.sampling = choose_sampling(optics) if sampling is None else sampling
        self._engine: DebyeEngine | None = None
        self._prop = Propagator(optics, self.sampling, single=True)

    def _engine_for(self, z_max: float, r_max: float) -> DebyeEngine:
        order = max(self.sampling.theta_order, gauss_legendre_order(self.optics, z_max, r_max))
        e = self._engine
        if e is None or e.order < order or e.radii[-1] < r_max:
            if e is not None:
                order = max(order, e.order)
                r_max = max(r_max, float(e.radii[-1]))
            e = DebyeEngine(self.optics, order, r_max, self.sampling.radial_step_um)
            self._engine = e
        return e

    def stack(
        self,
        depths_um: np.ndarray,
        n_offsets: int = 5,
        *,
        level: str = "pixel",
        cache: bool = True,
        progress: bool = False,
    ) -> PatternStack:
        """See :func:`pattern_stack`."""
        optics, sampling = self.optics, self.sampling
        depths = np.asarray(depths_um, dtype=float).ravel()
        if depths.size == 0 or not np.all(np.isfinite(depths)):
            raise InputError("depths_um must be a non-empty array of finite depths (um)")
        check_depths_in_model(optics, depths, "pattern depths")
        binf = binning_factor(sampling, level)
        offsets = lattice_offsets_um(optics, n_offsets)
        radial = pupil_is_radial(optics)
        pairs = stored_offset_pairs(optics, n_offsets)
        q = sampling.samples_per_lenslet // binf
        radii = np.array([crop_radius_lenslets(optics, z, sampling) for z in depths], dtype=int)
        nbytes = 4.0 * len(pairs) * float(np.sum(((2 * radii + 1) * q) ** 2.0))
        if nbytes > MAX_STACK_BYTES:
            raise InputError(
                f"patterns at {len(depths)} depths ({depths.min():g}..{depths.max():g} um) would "
                f"take {nbytes / 1e9:.0f} GB; use fewer depths or a narrower range"
            )
        p = optics.lenslet_pitch_specimen_um
        # the centred field of the shifted ones is on the wider grid
        half_all = self._prop.wide_window(2 * int(radii.max()) + 1) / sampling.samples_per_lenslet
        r_all = math.sqrt(2.0) * (half_all / 2.0 * p + p / 2.0) + 1.0
        z_all = float(np.max(np.abs(model_depth_um(optics, depths))))
        unique: list[np.ndarray | None] = [None] * len(depths)
        missing = []
        for m, z in enumerate(depths):
            side = (2 * int(radii[m]) + 1) * q
            key = _depth_key(optics, sampling, level, n_offsets, float(z))
            arr = (
                _cache_load(
                    _depth_path(optics, sampling, level, n_offsets, float(z)), key, len(pairs), side
                )
                if cache
                else None
            )
            if arr is None:
                missing.append(m)
            unique[m] = arr
        engine = self._engine_for(z_all, r_all) if missing and radial else None
        # depths computed together: opposite model depths share their field when nothing
        # but defocus is complex in the pupil
        units: list[list[int]] = []
        mirror = engine is not None and not aberration_terms(optics)
        model = {round(float(model_depth_um(optics, depths[m])), 6): m for m in missing}
        paired: set[int] = set()
        for m in missing:
            if m in paired:
                continue
            zm = round(float(model_depth_um(optics, depths[m])), 6)
            other = model.get(-zm) if mirror and zm != 0 else None
            if other is not None and other not in paired and radii[other] == radii[m]:
                units.append([m, other])
                paired.add(other)
            else:
                units.append([m])
            paired.add(m)
        bar = None
        if missing and progress:
            from tqdm import tqdm

            bar = tqdm(total=len(missing), desc="one-time build: point patterns", unit="depth")

        def compute(group: list[list[int]], prop: Propagator) -> None:
            for unit in group:
                arrs = self._depths(
                    [float(depths[m]) for m in unit],
                    int(radii[unit[0]]),
                    n_offsets,
                    level,
                    cache,
                    engine,
                    prop,
                )
                for m, arr in zip(unit, arrs, strict=True):
                    unique[m] = arr
                if bar is not None:
                    bar.update(len(unit))

        workers = min(parallel.n_workers(), len(units)) if units else 1
        if workers > 1:  # each grid takes about 96 bytes a sample while it is computed
            side = self._prop.window(2 * int(radii.max()) + 1)
            workers = parallel.memory_cap(workers, 96.0 * side**2)
        try:
            if workers > 1:  # one task per unit, the costliest (largest grid) first
                local = threading.local()

                def one(unit: list[int]) -> None:
                    if not hasattr(local, "prop"):  # each thread its own grids
                        local.prop = Propagator(optics, sampling, single=True)
                    compute([unit], local.prop)

                order = sorted(units, key=lambda u: -(len(u) * int(radii[u[0]])))
                parallel.run(one, [(u,) for u in order], workers)
            elif units:
                compute(units, self._prop)
        finally:
            if bar is not None:
                bar.close()
        return PatternStack(optics, sampling, level, depths, offsets, radii, unique)  # type: ignore

    def _depths(
        self,
        zs: list[float],
        radius: int,
        n_offsets: int,
        level: str,
        cache: bool,
        engine: DebyeEngine | None,
        prop: Propagator,
    ) -> list[np.ndarray]:
        """The patterns (every stored offset pair) at one depth, or at two whose model depths
        are opposite on an aberration-free instrument; computed and cached.

        At opposite depths the Debye field is the complex conjugate
        (``exp(-i k n z (1 - cos t))`` the only complex factor), so the
        native-plane field is evaluated once for both; the light fields differ,
        as the lenslets and their propagation to the sensor are not symmetric
        about the native plane.
        """
        optics, sampling = self.optics, self.sampling
        binf = binning_factor(sampling, level)
        pairs = stored_offset_pairs(optics, n_offsets)
        step = optics.lenslet_pitch_specimen_um / n_offsets
        p = optics.lenslet_pitch_specimen_um
        nl = 2 * radius + 1
        side = nl * (sampling.samples_per_lenslet // binf)
        z_model = float(model_depth_um(optics, zs[0]))
        # without aberrations U(-z) = conj(U(z)): the field is computed at |z| and conjugated
        # behind the native plane, so a depth computed alone has the patterns (to the bit)
        # it has when computed with its opposite
        conj = engine is not None and not aberration_terms(optics)
        flip = [conj and float(model_depth_um(optics, z)) < 0 for z in zs]
        shift = engine is not None and any(ua or ub for ua, ub in pairs)
        if engine is not None:
            grid = prop.wide_window(nl) if shift else prop.window(nl)
            half = grid / sampling.samples_per_lenslet / 2.0  # lenslets
            r, u = engine.profile(
                abs(z_model) if conj else z_model, math.sqrt(2.0) * (half * p + p / 2.0) + 1.0
            )
        arrs = [np.empty((len(pairs), side, side), dtype=np.float32) for _ in zs]
        pixs: list[np.ndarray | None] = [None] * len(zs)
        if level == "fine" and cache:
            q_pix = sampling.pixels_per_lenslet
            pixs = [np.empty((len(pairs), nl * q_pix, nl * q_pix), dtype=np.float32) for _ in zs]
        if shift:  # the centred source's field, one lenslet wider; the others moved from it
            wide = prop.native_field(r, u, 0.0, 0.0, nl, n=prop.wide_window(nl))
            wide = wide.astype(prop.dtype)
            c = (wide.shape[0] - prop.window(nl)) // 2
            centred = wide[c:-c, c:-c].copy()
            spectrum = scipy.fft.fft2(wide, workers=fft_workers(), overwrite_x=True)
        for i, (ua, ub) in enumerate(pairs):
            if engine is not None:
                if not shift:
                    field = prop.native_field(r, u, ub * step, ua * step, nl)
                elif ua or ub:
                    field = prop.shifted_field(spectrum, ub * step, ua * step, nl)
                else:
                    field = centred.copy()
                fields = [np.conj(field) if f else field for f in flip]
            else:
                fields = [prop.pupil_field(z_model, ub * step, ua * step, nl)]
            for arr, pix, field in zip(arrs, pixs, fields, strict=True):
                if pix is None:
                    arr[i] = prop._to_sensor_binned(field, nl, binf)
                    continue
                inten = prop._to_sensor(field, nl)
                arr[i] = bin_samples(inten, binf)
                pix[i] = bin_samples(inten, sampling.oversampling)
        if cache:
            for z, arr, pix in zip(zs, arrs, pixs, strict=True):
                key = _depth_key(optics, sampling, level, n_offsets, z)
                _cache.save_array(_depth_path(optics, sampling, level, n_offsets, z), key, arr)
                if pix is not None:  # the pixel level comes for free: keep it too
                    pkey = _depth_key(optics, sampling, "pixel", n_offsets, z)
                    path = _depth_path(optics, sampling, "pixel", n_offsets, z)
                    _cache.save_array(path, pkey, pix)
        return arrs


def pattern_stack(
    optics: Microscope,
    depths_um: np.ndarray,
    n_offsets: int = 5,
    sampling: Sampling | None = None,
    *,
    level: str = "pixel",
    cache: bool = True,
    progress: bool = False,
) -> PatternStack:
    """Point-source patterns over depths and a grid of sub-lenslet offsets.

    The Debye profile is computed once per depth from one shared Bessel
    matrix (once for two opposite depths without aberrations: the field at
    -z is the complex conjugate of the field at z); depths are spread over
    threads (:mod:`lfmloc.parallel`, ``LFMLOC_WORKERS``); offsets related by
    the square lenslet's symmetries are computed once (for a pupil phase with
    ``m != 0`` Zernike terms every offset is computed from the 2-D pupil,
    :func:`stored_offset_pairs`); each depth is
    cropped to its geometric footprint plus the aberrations' spread. Results are cached
    on disk per depth (:func:`lfmloc.cache.cache_dir`), keyed by a hash of the optics, the
    sampling, the level and the offsets; an unreadable or mismatched entry is
    recomputed.

    Parameters
    ----------
    optics : Microscope
    depths_um : array of shape (n_z,)
        Depths relative to the nominal native object plane (um; see
        ``Microscope.native_plane_offset_um``).
    n_offsets : int
        Offsets per lateral axis inside a lenslet (:func:`lattice_offsets_um`).
    sampling : Sampling, optional
        Default :func:`choose_sampling` (the same for every depth range, so
        cached depths are shared between calls).
    level : {"pixel", "fine"}
        Integrate over output pixels, or keep the simulation grid.
    cache : bool
        Read and write the on-disk cache.
    progress : bool
        Show a progress bar.

    Returns
    -------
    PatternStack

    Examples
    --------
    >>> import numpy as np
    >>> from lfmloc.optics import Microscope
    >>> from lfmloc.forward import pattern_stack
    >>> scope = Microscope.preset("song2020")
    >>> stack = pattern_stack(scope, np.array([0.0]), n_offsets=3, cache=False)
    >>> stack.pattern(0, 0, 2).shape      # 5 x 5 lenslets of 19 x 19 pixels
    (95, 95)
    """
    return PatternComputer(optics, sampling).stack(
        depths_um, n_offsets, level=level, cache=cache, progress=progress
    )
