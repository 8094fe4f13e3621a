"""Simulated light-field data: scenes of cells and beads, raw and white images, noise, scattering.

The raw image is built in two steps.

1. The sources' light on a fine lenslet-aligned grid (the wave-optics
   simulation grid of :mod:`lfmloc.forward.propagate`, ``pixels_per_lenslet x oversampling``
   samples per lenslet): each ball-shaped cell is the incoherent sum of point
   sources filling it, placed on the pattern stack's lattice (1 um depth
   steps, 5 offsets per lenslet) with anti-aliased weights; each bead is a
   point source computed exactly at its position.
2. Integration over the real camera pixels: the lenslet grid sits on the
   sensor with a sub-pixel offset and a rotation and a non-integer pitch
   (19.23 px), so every camera pixel is integrated with a 3 x 3 Gauss rule on
   the (bilinearly interpolated) fine grid.

Scattering (optional) has two parts: each cell keeps a ballistic fraction
``exp(-depth / l_s)`` of its light (``depth`` below the tissue surface); the
rest, and a smooth random background emitting through the volume, are
forward-projected with the light-field patterns of lenslet-sized patches, so
the background carries the lenslet structure. Camera noise: Poisson photon
noise, Gaussian read noise, an offset, 16-bit clipping.

Brightness is the expected number of detected photons of a cell (ballistic
plus scattered) when all its light falls on the sensor.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.signal import fftconvolve

from .. import parallel
from ..camera import Camera
from ..decode.grid import LensletGrid, specimen_to_sensor_px
from ..errors import InputError
from ..optics import Microscope
from .balls import BallWeight, Canvas, ball_weights, render_weights
from .build import PatternComputer, pattern_stack
from .propagate import point_pattern
from .sampling import Sampling, choose_sampling
from .scene import Scattering, Scene, random_scene
from .stacks import PatternStack

#: Largest simulated sensor side (px): the wave-optics canvas holds 9x the sensor's pixels.
MAX_SIMULATED_SIDE_PX = 8192

__all__ = [
    "MAX_SIMULATED_SIDE_PX",
    "Scene",
    "random_scene",
    "Camera",
    "Scattering",
    "Simulation",
    "simulate",
    "white_image",
    "cell_footprints",
    "background_image",
]


@dataclass(eq=False)
class Simulation:
    """The output of :func:`simulate`."""

    raw: np.ndarray  # uint16 counts (camera) or float32 expected photons (no camera)
    expected: np.ndarray  # float32 expected photons per pixel, before noise and offset
    grid: LensletGrid
    scene: Scene
    parameters: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- rendering
_GAUSS3 = (np.array([-math.sqrt(0.15), 0.0, math.sqrt(0.15)]), np.array([5.0, 8.0, 5.0]) / 18.0)


def _sensor_canvas(grid: LensletGrid, shape: tuple[int, int], q: int) -> Canvas:
    """A canvas of ``q`` samples per lenslet over every lenslet touching the sensor."""
    kr, lr = grid.lenslet_range(shape, whole=False)
    return Canvas((len(kr), len(lr)), q, (kr.start, lr.start))


def _integrate(
    canvas: Canvas, grid: LensletGrid, shape: tuple[int, int], chunk_rows: int = 128
) -> np.ndarray:
    """The canvas integrated over the camera pixels (3 x 3 Gauss rule, bilinear samples).

    The canvas holds photons per sample; sample centres are at
    ``(k + (i - (q - 1) / 2) / q)`` lenslets. Returns float64 photons per pixel,
    shape ``shape``.
    """
    rows, cols = shape
    q = canvas.q
    k0, l0 = canvas.origin
    g, w = _GAUSS3
    rp, cp = grid.pitch_px
    scale = q**2 / (rp * cp)  # samples per camera pixel
    out = np.zeros(shape, dtype=np.float64)
    c = np.arange(cols, dtype=float)
    for r0 in range(0, rows, chunk_rows):
        r = np.arange(r0, min(r0 + chunk_rows, rows), dtype=float)
        acc = np.zeros((len(r), cols))
        for gi, wi in zip(g, w, strict=True):
            for gj, wj in zip(g, w, strict=True):
                rr, cc = np.meshgrid(r + gi, c + gj, indexing="ij")
                k, l = grid.sensor_to_lenslet(rr, cc)
                fr = (k - k0) * q + (q - 1) / 2.0
                fc = (l - l0) * q + (q - 1) / 2.0
                vals = map_coordinates(canvas.image, [fr, fc], order=1, mode="constant", cval=0.0)
                acc += (wi * wj) * vals
        out[int(r[0]) : int(r[-1]) + 1] = acc * scale
    return out


class _SensorCanvases:
    """The sensor's canvases, one per level (``"pixel"``, ``"fine"``), each made when first
    used; :meth:`integrate` sums them over the camera pixels in that order."""

    def __init__(self, grid: LensletGrid, shape: tuple[int, int], sampling: Sampling) -> None:
        self.grid, self.shape = grid, shape
        self._q = {"pixel": sampling.pixels_per_lenslet, "fine": sampling.samples_per_lenslet}
        self._made: dict[str, Canvas] = {}

    def __call__(self, level: str) -> Canvas:
        if level not in self._made:
            self._made[level] = _sensor_canvas(self.grid, self.shape, self._q[level])
        return self._made[level]

    def integrate(self) -> np.ndarray:
        """Expected photons per camera pixel (float64) of everything rendered."""
        expected = np.zeros(self.shape)
        for cv in self._made.values():
            expected += _integrate(cv, self.grid, self.shape)
        return expected


def _render_threaded(stack: PatternStack, weights: list[BallWeight], cv: Canvas) -> None:
    """Render ``weights`` into ``cv`` on :func:`lfmloc.parallel.n_workers` threads (numpy
    frees the GIL; ``LFMLOC_WORKERS=1`` renders in this thread)."""
    n = parallel.n_workers()
    if n == 1 or len(weights) < 64:
        cv.add(stack, weights)
        return
    parts = [weights[i::n] for i in range(n)]
    extra = [np.zeros_like(cv.image) for _ in range(n - 1)]
    targets = [cv.image, *extra]
    with ThreadPoolExecutor(max_workers=n) as pool:
        jobs = [
            pool.submit(render_weights, stack, p, t, cv.origin)
            for p, t in zip(parts, targets, strict=True)
        ]
        for job in jobs:
            job.result()
    for e in extra:
        cv.image += e


def _to_lenslet_frame(
    optics: Microscope, grid: LensletGrid, scene: Scene
) -> tuple[np.ndarray, np.ndarray]:
    row, col = specimen_to_sensor_px(optics, scene.x_um, scene.y_um)
    k, l = grid.sensor_to_lenslet(row, col)
    p = optics.lenslet_pitch_specimen_um
    return l * p, k * p


def _depth_lattice(zmin: float, zmax: float, step: float) -> np.ndarray:
    lo = math.floor(zmin / step) - 1
    hi = math.ceil(zmax / step) + 1
    return np.arange(lo, hi + 1) * step


def _patch_pattern(stack: PatternStack, m: int) -> np.ndarray:
    """Light field of a uniform lenslet-sized patch at depth ``m`` (mean over offsets)."""
    n = len(stack.offsets_um)
    acc = np.zeros_like(stack.pattern(m, 0, 0), dtype=np.float64)
    for a in range(n):
        for b in range(n):
            acc += stack.pattern(m, a, b)
    return acc / n**2


def _project_volume(
    stack: PatternStack, volume: np.ndarray, reach: int, out_shape_lenslets: tuple[int, int]
) -> np.ndarray:
    """Pixel-level light field of emitters on the lenslet lattice.

    ``volume[m, k, l]``: detected photons emitted at depth ``m`` by the patch
    of lenslet ``(k - reach, l - reach)`` relative to the output's first
    lenslet. Returns the lenslet-aligned pixel image of the output lenslets.
    """
    q = stack.samples_per_lenslet
    eff = stack.optics.collection_efficiency
    kk, ll = out_shape_lenslets
    out = np.zeros((kk, q, ll, q))
    for m in range(volume.shape[0]):
        w = volume[m]
        if not np.any(w):
            continue
        pat = _patch_pattern(stack, m) / eff
        r = int(stack.radius_lenslets[m])
        nl = 2 * r + 1
        p4 = pat.reshape(nl, q, nl, q)
        # keep the emitters that reach the output: w rows [reach - r, reach + kk + r)
        sub = w[reach - r : reach + kk + r, reach - r : reach + ll + r]
        conv = fftconvolve(sub[:, None, :, None], p4, mode="valid", axes=(0, 2))
        out += np.clip(conv, 0.0, None)
    return out.reshape(kk * q, ll * q)


def _background_volume(
    optics: Microscope,
    scat: Scattering,
    rng: np.random.Generator,
    n_slices: int,
    n_k: int,
    n_l: int,
) -> np.ndarray:
    p = optics.lenslet_pitch_specimen_um
    white = rng.standard_normal((n_slices, n_k, n_l))
    sig = (
        scat.correlation_length_um / scat.slice_step_um,
        scat.correlation_length_um / p,
        scat.correlation_length_um / p,
    )
    field_ = gaussian_filter(white, sig, mode="wrap")
    field_ /= field_.std() + 1e-30
    return np.exp(field_)


def simulate(
    optics: Microscope,
    scene: Scene,
    rng: np.random.Generator | int | None = None,
    *,
    grid: LensletGrid | None = None,
    sensor_shape_px: tuple[int, int] | None = None,
    camera: Camera | None = None,
    scattering: Scattering | None = None,
    n_offsets: int = 5,
    depth_step_um: float = 1.0,
    cell_level: str = "fine",
    sampling: Sampling | None = None,
    cache: bool = True,
    progress: bool = False,
) -> Simulation:
    """Raw light-field image of ``scene``.

    Parameters
    ----------
    optics : Microscope
    scene : Scene
        Sources in the sensor frame (um).
    rng : numpy.random.Generator or int, optional
        Seed or generator for the background field and the noise (the
        sources' light is deterministic).
    grid : LensletGrid, optional
        Lenslet grid on the sensor; default :meth:`LensletGrid.from_optics`.
    sensor_shape_px : (int, int), optional
        Sensor size; default the optics' sensor.
    camera : Camera, optional
        Noise model; ``None`` returns the noise-free expected photons.
    scattering : Scattering, optional
        Tissue scattering; ``None`` for a clear specimen.
    n_offsets, depth_step_um : int, float
        Source lattice of the cells (offsets per lenslet, depth step).
    cell_level : {"fine", "pixel"}
        Grid the cells are rendered on before integration over camera pixels:
        ``"fine"`` (default) the wave-optics simulation grid; ``"pixel"`` the
        lenslet-aligned pixel grid, about 9 x faster but blurred by the
        resampling from one pixel grid to another (6 to 16 % relative L2 for
        10 um cells on a rotated grid): for quick looks only. Beads always use
        the fine grid.
    sampling : Sampling, optional
        Wave-optics discretisation; default :func:`lfmloc.forward.choose_sampling`.
    cache, progress : bool
        Use the on-disk pattern cache; show progress bars.

    Returns
    -------
    Simulation
        ``raw`` (uint16 with a camera, float32 expected photons without) and
        ``expected`` photons per pixel, shape ``sensor_shape_px``.
    """
    rng = np.random.default_rng(rng)
    shape = tuple(optics.sensor_shape_px if sensor_shape_px is None else sensor_shape_px)
    sized, grid = _checked_setup(optics, grid, shape, n_offsets, depth_step_um, cell_level)
    x_l, y_l = _to_lenslet_frame(sized, grid, scene)
    fb = np.ones(len(scene)) if scattering is None else scattering.ballistic_fraction(scene.z_um)
    if sampling is None:
        sampling = choose_sampling(optics)
    computer = PatternComputer(optics, sampling)
    canvases = _SensorCanvases(grid, shape, sampling)
    sources = _Sources(x_l, y_l, fb)
    _render_cells(
        computer, scene, sources, canvases, cell_level, n_offsets, depth_step_um, cache, progress
    )
    _render_beads(optics, sampling, scene, sources, canvases)
    params: dict = {}
    if scattering is not None and (len(scene) or scattering.background_photons_per_px > 0):
        slices = _render_scattering(
            computer,
            scattering,
            scene,
            sources,
            canvases("pixel"),
            grid,
            shape,
            rng,
            n_offsets,
            cache,
            progress,
        )
        params["background_slices_um"] = slices.tolist()
    expected = canvases.integrate().astype(np.float32)
    raw = expected if camera is None else camera.record(expected, rng)
    params.update(
        {
            "sensor_shape_px": list(shape),
            "n_offsets": n_offsets,
            "depth_step_um": depth_step_um,
            "cell_level": cell_level,
            "sampling": sampling.to_dict(),
            "camera": None if camera is None else asdict(camera),
            "scattering": None if scattering is None else asdict(scattering),
        }
    )
    return Simulation(raw, expected, grid, scene, params)


class _Sources(NamedTuple):
    """Where the scene's sources are in the lenslet frame, and how much of their light is
    ballistic."""

    #: Lenslet-frame x of each source (um).
    x_um: np.ndarray
    #: Lenslet-frame y of each source (um).
    y_um: np.ndarray
    #: Ballistic fraction of each source's light (1 without scattering).
    ballistic: np.ndarray


def _checked_setup(
    optics: Microscope,
    grid: LensletGrid | None,
    shape: tuple[int, ...],
    n_offsets: int,
    depth_step_um: float,
    cell_level: str,
) -> tuple[Microscope, LensletGrid]:
    """Refuse bad :func:`simulate` arguments; the optics on the sensor of ``shape`` and the
    lenslet grid (default :meth:`LensletGrid.from_optics`)."""
    if len(shape) != 2 or min(shape) < 8:
        raise InputError(f"sensor_shape_px = {shape} must be two integers >= 8")
    if not (np.isfinite(depth_step_um) and depth_step_um > 0):
        raise InputError(f"depth_step_um = {depth_step_um} must be > 0")
    if isinstance(n_offsets, bool) or int(n_offsets) != n_offsets or n_offsets < 1:
        raise InputError(f"n_offsets = {n_offsets} must be a positive integer")
    sized = optics.replace(sensor_shape_px=shape)
    if grid is None:
        grid = LensletGrid.from_optics(sized)
    if any(
        abs(p - optics.pixels_per_lenslet) > 0.05 * optics.pixels_per_lenslet for p in grid.pitch_px
    ):
        raise InputError(
            f"grid pitch {grid.pitch_px} px does not match the optics' "
            f"{optics.pixels_per_lenslet:.3f} pixels per lenslet (more than 5 % off)"
        )
    if cell_level not in ("pixel", "fine"):
        raise InputError(f"cell_level = {cell_level!r} must be 'pixel' or 'fine'")
    return sized, grid


def _render_cells(
    computer: PatternComputer,
    scene: Scene,
    sources: _Sources,
    canvases: _SensorCanvases,
    level: str,
    n_offsets: int,
    depth_step_um: float,
    cache: bool,
    progress: bool,
) -> None:
    """Add the cells (balls, radius > 0) to the canvas of ``level``: their weights on the
    source lattice, rendered from the point patterns of ``level``, eight depths at a time at
    the fine level (the patterns are streamed over depths)."""
    cells = np.nonzero(scene.radius_um > 0)[0]
    if not len(cells):
        return
    optics = computer.optics
    eff = optics.collection_efficiency
    zc = scene.z_um[cells]
    rc = scene.radius_um[cells] * scene.axes[cells, 2]
    depths = _depth_lattice(float(np.min(zc - rc)), float(np.max(zc + rc)), depth_step_um)
    by_depth: dict[int, list[BallWeight]] = {}
    for i in cells:
        for w in ball_weights(
            optics,
            depths,
            n_offsets,
            sources.x_um[i],
            sources.y_um[i],
            scene.z_um[i],
            scene.radius_um[i],
            tuple(scene.axes[i]),
        ):
            scaled = w._replace(weight=w.weight * scene.brightness[i] * sources.ballistic[i] / eff)
            by_depth.setdefault(w.depth_index, []).append(scaled)
    used = sorted(by_depth)
    cv = canvases(level)
    chunk = len(used) if level == "pixel" else 8  # fine patterns: stream over depths
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(used), desc="cells (patterns and rendering)", unit="depth")
    for c0 in range(0, len(used), chunk):
        ms = used[c0 : c0 + chunk]
        st = computer.stack(depths[ms], n_offsets, level=level, cache=cache)
        local = {m: j for j, m in enumerate(ms)}
        weights = [w._replace(depth_index=local[m]) for m in ms for w in by_depth[m]]
        _render_threaded(st, weights, cv)
        if bar is not None:
            bar.update(len(ms))
    if bar is not None:
        bar.close()


def _render_beads(
    optics: Microscope,
    sampling: Sampling,
    scene: Scene,
    sources: _Sources,
    canvases: _SensorCanvases,
) -> None:
    """Add the beads (radius 0) to the fine canvas: each one's exact point pattern."""
    eff = optics.collection_efficiency
    q_fine = sampling.samples_per_lenslet
    for i in np.nonzero(scene.radius_um == 0)[0]:
        pat, kl = point_pattern(
            optics, sources.x_um[i], sources.y_um[i], scene.z_um[i], sampling, level="fine"
        )
        nl = pat.shape[0] // q_fine
        one = PatternStack(
            optics,
            sampling,
            "fine",
            np.array([scene.z_um[i]]),
            np.zeros(1),
            np.array([nl // 2]),
            [pat[None].astype(np.float32)],
        )
        photons = scene.brightness[i] * sources.ballistic[i] / eff
        canvases("fine").add(one, [BallWeight(0, 0, 0, kl[0], kl[1], photons)])


def _render_scattering(
    computer: PatternComputer,
    scattering: Scattering,
    scene: Scene,
    sources: _Sources,
    cv: Canvas,
    grid: LensletGrid,
    shape: tuple[int, int],
    rng: np.random.Generator,
    n_offsets: int,
    cache: bool,
    progress: bool,
) -> np.ndarray:
    """Add the scattered light of the sources and the random background to the pixel-level
    canvas ``cv``, projected through the patterns of lenslet-sized patches on depth slices;
    returns the slices' depths (um)."""
    optics = computer.optics
    slab = scattering.slab_um
    if slab is None:
        slab = (
            (float(np.min(scene.z_um)) - 20.0, float(np.max(scene.z_um)) + 20.0)
            if len(scene)
            else (-40.0, 40.0)
        )
    step = scattering.slice_step_um
    slices = np.arange(math.floor(slab[0] / step), math.ceil(slab[1] / step) + 1) * step
    bstack = computer.stack(slices, n_offsets, level="pixel", cache=cache, progress=progress)
    reach = int(bstack.radius_lenslets.max())
    nk, nlen = cv.shape_lenslets
    vol = _background_volume(optics, scattering, rng, len(slices), nk + 2 * reach, nlen + 2 * reach)
    # scale: mean background per camera pixel over the sensor's own lenslets
    inner = vol[:, reach : reach + nk, reach : reach + nlen]
    n_px = shape[0] * shape[1]
    n_lens_sensor = n_px / (grid.pitch_px[0] * grid.pitch_px[1])
    vol *= scattering.background_photons_per_px * n_px / (inner.sum() / (nk * nlen) * n_lens_sensor)
    p = optics.lenslet_pitch_specimen_um
    kc = np.arange(nk + 2 * reach) + cv.origin[0] - reach
    lc = np.arange(nlen + 2 * reach) + cv.origin[1] - reach
    for i in range(len(scene)):
        lost = scene.brightness[i] * (1.0 - sources.ballistic[i])
        if lost <= 0:
            continue
        depth = max(scene.z_um[i] - scattering.surface_um, 0.0)
        sig = max(scattering.halo_spread * depth, scene.radius_um[i], p)
        g = (
            np.exp(-0.5 * ((slices - scene.z_um[i]) / sig) ** 2)[:, None, None]
            * np.exp(-0.5 * ((kc * p - sources.y_um[i]) / sig) ** 2)[None, :, None]
            * np.exp(-0.5 * ((lc * p - sources.x_um[i]) / sig) ** 2)[None, None, :]
        )
        if g.sum() > 0:
            vol += lost * g / g.sum()
    cv.image += _project_volume(bstack, vol, reach, (nk, nlen)).astype(np.float32)
    return slices


def white_image(
    optics: Microscope,
    grid: LensletGrid,
    rng: np.random.Generator | int | None = None,
    *,
    sensor_shape_px: tuple[int, int] | None = None,
    mean_photons: float = 2000.0,
    vignetting: float = 0.2,
    camera: Camera | None = None,
    n_offsets: int = 5,
    sampling: Sampling | None = None,
    cache: bool = True,
) -> np.ndarray:
    """Flat-field image of the lenslet grid: a uniform fluorescent sheet at the native plane.

    Every micro-image is the image of the objective's pupil (a disc of
    diameter ``micro_image_fill`` lenslets, blurred by diffraction); the
    brightness falls off towards the corners by ``vignetting`` (fraction).
    Returns uint16 counts with a camera, else float32 expected photons.
    """
    shape = tuple(optics.sensor_shape_px if sensor_shape_px is None else sensor_shape_px)
    if not 0 <= vignetting < 1:
        raise InputError(f"vignetting = {vignetting} must be in [0, 1)")
    if not (np.isfinite(mean_photons) and mean_photons > 0):
        raise InputError(f"mean_photons = {mean_photons} must be > 0")
    if sampling is None:
        sampling = choose_sampling(optics)
    st = pattern_stack(optics, np.array([0.0]), n_offsets, sampling, level="fine", cache=cache)
    patch = _patch_pattern(st, 0)
    q = st.samples_per_lenslet
    nl = patch.shape[0] // q
    tile = patch.reshape(nl, q, nl, q).sum(axis=(0, 2))
    cv = _sensor_canvas(grid, shape, q)
    cv.image[:] = np.tile(tile, cv.shape_lenslets).astype(np.float32)
    img = _integrate(cv, grid, shape)
    rows, cols = shape
    rr, cc = np.meshgrid(
        np.arange(rows) - (rows - 1) / 2, np.arange(cols) - (cols - 1) / 2, indexing="ij"
    )
    rho2 = (rr**2 + cc**2) / (((rows - 1) / 2) ** 2 + ((cols - 1) / 2) ** 2)
    img *= 1.0 - vignetting * rho2
    img *= mean_photons / img.mean()
    img = img.astype(np.float32)
    if camera is None:
        return img
    return camera.record(img, rng)


def cell_footprints(
    optics: Microscope,
    scene: Scene,
    *,
    grid: LensletGrid | None = None,
    sensor_shape_px: tuple[int, int] | None = None,
    scattering: Scattering | None = None,
    cell_level: str = "fine",
    sampling: Sampling | None = None,
    cache: bool = True,
    progress: bool = False,
) -> np.ndarray:
    """Each source's expected image per detected photon, rendered alone.

    The light field of source ``i`` (at its brightness, with its scattered
    halo under ``scattering``; the random background is left out) divided by
    its brightness: ``footprints[i].sum()`` is about 1 when all its light falls
    on the sensor. A recording is then ``sum_i footprints[i] * photons_i(t)``
    plus a background (:func:`lfmloc.forward.activity.recording_frame`), so the
    wave optics run once per cell, not once per frame.

    Parameters
    ----------
    optics, scene, grid, sensor_shape_px, cell_level, sampling, cache
        As for :func:`simulate`.
    scattering : Scattering, optional
        Ballistic loss and halos; its background is ignored here (see
        :func:`background_image`).
    progress : bool
        A progress bar over the sources.

    Returns
    -------
    ndarray, shape (len(scene), rows, cols), float32
        Photons per pixel per detected photon of each source.
    """
    shape = tuple(optics.sensor_shape_px if sensor_shape_px is None else sensor_shape_px)
    if scattering is not None:
        from dataclasses import replace as _replace

        scattering = _replace(scattering, background_photons_per_px=0.0)
    out = np.zeros((len(scene), *shape), dtype=np.float32)
    index = range(len(scene))
    if progress and len(scene):
        from tqdm import tqdm

        index = tqdm(index, desc="cell light fields", unit="cell")
    for i in index:
        if scene.brightness[i] <= 0:
            continue
        one = Scene(
            [scene.x_um[i]],
            [scene.y_um[i]],
            [scene.z_um[i]],
            [scene.radius_um[i]],
            [1.0],
            axes=scene.axes[i : i + 1],
        )
        sim = simulate(
            optics,
            one,
            0,
            grid=grid,
            sensor_shape_px=shape,
            camera=None,
            scattering=scattering,
            cell_level=cell_level,
            sampling=sampling,
            cache=cache,
        )
        out[i] = sim.expected
    return out


def background_image(
    optics: Microscope,
    scattering: Scattering,
    rng: np.random.Generator | int | None,
    *,
    grid: LensletGrid | None = None,
    sensor_shape_px: tuple[int, int] | None = None,
    sampling: Sampling | None = None,
    cache: bool = True,
) -> np.ndarray:
    """The scattering background alone (expected photons per pixel, float32): the random
    emitting volume of ``scattering`` (set ``slab_um`` to the scene's depths), forward-
    projected as in :func:`simulate`."""
    empty = Scene(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
    sim = simulate(
        optics,
        empty,
        rng,
        grid=grid,
        sensor_shape_px=sensor_shape_px,
        camera=None,
        scattering=scattering,
        sampling=sampling,
        cache=cache,
    )
    return sim.expected
