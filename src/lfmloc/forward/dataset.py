"""A simulated data set on disk: what ``lfmloc simulate`` writes, as one library call.

:func:`simulate_dataset` checks everything first (the outputs, disk and memory, the depths),
then simulates a frame or a recording (:mod:`lfmloc.forward.simulate`,
:mod:`lfmloc.forward.activity`) and writes the raw image, the white image, the truth and
the grid beside a sidecar.

With ``frames`` > 1 it simulates a recording: ``raw.tif`` is a stack in which every cell
fires Poisson spikes seen through a calcium indicator, each cell's light field is rendered
once and scaled per frame, the scattering background drifts slowly, and every frame has its
own camera noise. ``truth_traces.csv`` holds each cell's detected photons per frame
(``frame``, then ``cell_<i>``, ``i`` the row of ``truth.csv``) and ``truth_spikes.csv`` the
spikes (``cell``, ``time_s``, ``frame``: the first frame at or after the spike).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import __version__
from .. import io as lio
from ..camera import Camera
from ..decode.grid import LensletGrid
from ..errors import InputError
from ..optics import Microscope
from .activity import Activity, recording_frame, slow_background
from .sampling import check_depths_in_model
from .simulate import (
    MAX_SIMULATED_SIDE_PX,
    Scattering,
    background_image,
    cell_footprints,
    random_scene,
    simulate,
    white_image,
)


@dataclass(frozen=True)
class DatasetSpec:
    """What :func:`simulate_dataset` simulates (the flags of ``lfmloc simulate``).

    Attributes
    ----------
    out : str or Path
        Folder of the outputs.
    n_cells, n_beads : int
        Ball-shaped cells (radius ``radius_um``) and point beads.
    depth_range_um : (float, float)
        Depths the sources are drawn in (um). Named ``depth_range`` (the flag's).
    brightness : (float, float)
        Detected photons per source, drawn uniformly between the two.
    sensor_px : int or None
        Square sensor side (px); None: the optics' sensor.
    frames : int
        1: a frame; more: a recording (spikes through a calcium indicator).
    seed : int
        The random generator's seed (every result is reproducible from it).
    """

    out: str | Path
    n_cells: int = 20
    n_beads: int = 0
    depth_range: tuple[float, float] = (-40.0, 40.0)
    radius_um: float = 5.0
    brightness: tuple[float, float] = (2e4, 1e5)
    min_separation_um: float = 15.0
    sensor_px: int | None = None
    rotation_deg: float = 0.0
    offset_px: tuple[float, float] = (0.0, 0.0)
    scattering: bool = False
    background: float | None = None
    no_noise: bool = False
    cell_level: str = "fine"
    seed: int = 1
    frames: int = 1
    frame_rate_hz: float = 20.0
    spike_rate_hz: float = 1.0
    dff_per_spike: float = 0.2
    tau_rise_s: float = 0.05
    tau_decay_s: float = 0.4
    background_drift: float = 0.1
    quiet: bool = False

    @classmethod
    def from_namespace(cls, ns) -> DatasetSpec:
        """The spec of a parsed command line (options it lacks keep their defaults)."""
        return cls(**{f.name: getattr(ns, f.name) for f in fields(cls) if hasattr(ns, f.name)})


OUTPUTS = ("raw", "white", "truth", "grid", "sidecar")
#: Bytes a number takes in a CSV table (digits, separator), for the size check.
CSV_BYTES_PER_VALUE = 14
#: Share of the free memory and disk a simulation may plan to use.
RESOURCE_SHARE = 0.9


class Needs(NamedTuple):
    """What a simulation will take: bytes on disk (the outputs) and in memory (peak)."""

    disk_bytes: int
    memory_bytes: int


def simulation_needs(
    n_frames: int,
    n_sources: int,
    shape: tuple[int, int],
    noise: bool,
    spike_rate_hz: float = 0.0,
    frame_rate_hz: float = 1.0,
) -> Needs:
    """Bytes of the outputs and peak memory of a simulation, estimated before any work.

    Disk: the raw frames (uint16 with noise, float32 without) and the white image, and
    for a recording the traces table (one value per cell and frame) and the spikes
    table. Memory: a few frame-sized canvases, each source's footprint (a frame each,
    float32), and for a recording the per-frame arrays (ΔF/F and photons of every cell,
    8 bytes each) and the tables' text. Frames are written as they are made: the stack
    itself is never held.
    """
    px = int(shape[0]) * int(shape[1])
    frame = px * (2 if noise else 4)
    disk = n_frames * frame + 4 * px
    memory = 16 * px * 8 + n_sources * px * 4
    if n_frames > 1:
        spikes = n_sources * spike_rate_hz * n_frames / frame_rate_hz
        disk += int(CSV_BYTES_PER_VALUE * (n_frames * (n_sources + 1) + 3 * spikes))
        memory += 8 * n_frames * (2 * n_sources + 4) + 3 * 8 * int(spikes)
        memory += CSV_BYTES_PER_VALUE * n_frames * (n_sources + 1)
    return Needs(int(disk), int(memory))


def _available_memory_bytes() -> int | None:
    """Physical memory free for a new allocation (None where the system does not say)."""
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_resources(needs: Needs, out: Path, what: str) -> None:
    """Refuse, in one line, a simulation whose outputs would not fit the free disk under
    ``out`` or whose memory would not fit the free memory."""
    where = out
    while not where.exists() and where != where.parent:
        where = where.parent
    free = shutil.disk_usage(where).free
    if needs.disk_bytes > RESOURCE_SHARE * free:
        raise InputError(
            f"{what} would write {_size(needs.disk_bytes)} but {where} has "
            f"{_size(free)} free; simulate fewer frames or a smaller sensor"
        )
    mem = _available_memory_bytes()
    if mem is not None and needs.memory_bytes > RESOURCE_SHARE * mem:
        raise InputError(
            f"{what} would need {_size(needs.memory_bytes)} of memory but "
            f"{_size(mem)} is free; simulate fewer frames, sources or a smaller sensor"
        )


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} TB"


RECORDING_OUTPUTS = ("traces", "spikes")


def output_names(out: Path, recording: bool = False) -> dict[str, Path]:
    names = {
        "raw": out / "raw.tif",
        "white": out / "white.tif",
        "truth": out / "truth.csv",
        "grid": out / "grid.json",
        "sidecar": out / "simulation.json",
    }
    if recording:
        names.update(traces=out / "truth_traces.csv", spikes=out / "truth_spikes.csv")
    return names


def simulate_dataset(
    spec: DatasetSpec,
    scope: Microscope,
    *,
    overwrite: bool = False,
    inputs: Iterable[str | Path | None] = (),
    log: Callable[[str], None] = print,
) -> dict[str, Path]:
    """Simulate a frame (or a recording) and write it into ``spec.out``: ``raw.tif``,
    ``white.tif``, ``truth.csv``, ``grid.json``, ``simulation.json`` (and, for a
    recording, ``truth_traces.csv`` and ``truth_spikes.csv``).

    Everything is checked first (outputs against ``inputs``, disk and memory, depths);
    nothing is written on a refusal. Returns the written files by name.
    """
    args = spec

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a directory for the outputs")
    n_frames = getattr(args, "frames", 1)
    recording = n_frames > 1
    names = output_names(out, recording)
    lio.check_outputs(names.values(), overwrite, inputs=inputs)
    activity = None
    if recording:
        try:
            activity = Activity(
                frame_rate_hz=args.frame_rate_hz,
                spike_rate_hz=args.spike_rate_hz,
                dff_per_spike=args.dff_per_spike,
                tau_rise_s=args.tau_rise_s,
                tau_decay_s=args.tau_decay_s,
            )
        except InputError as exc:
            raise InputError(f"--tau-rise-s / --tau-decay-s: {exc}") from None
    if args.background is not None and not args.scattering:
        raise InputError("--background-photons-per-px needs --scattering (it is its background)")
    shape = (args.sensor_px, args.sensor_px) if args.sensor_px else scope.sensor_shape_px
    if max(shape) > MAX_SIMULATED_SIDE_PX:
        raise InputError(
            f"a {shape[0]} x {shape[1]} px sensor is larger than lfmloc simulates "
            f"({MAX_SIMULATED_SIDE_PX} px per side)"
        )
    sized = scope.replace(sensor_shape_px=tuple(shape))
    lo, hi = args.depth_range
    if lo > hi:
        raise InputError(f"--depth-range-um {lo:g} {hi:g}: need LOW <= HIGH")
    needs = simulation_needs(
        n_frames,
        args.n_cells + args.n_beads,
        shape,
        not args.no_noise,
        getattr(args, "spike_rate_hz", 0.0),
        getattr(args, "frame_rate_hz", 1.0),
    )
    check_resources(needs, out, f"{n_frames} frames of {shape[0]} x {shape[1]} px")
    reach = max(abs(lo), abs(hi)) + (args.radius_um if args.n_cells else 0.0)
    check_depths_in_model(sized, [reach], "--depth-range-um (with the cells' radius)")
    if args.brightness[0] > args.brightness[1]:
        raise InputError("--brightness-photons LOW HIGH: need LOW <= HIGH")
    rng = np.random.default_rng(args.seed)
    scene = random_scene(
        sized,
        rng,
        args.n_cells,
        n_beads=args.n_beads,
        depth_range_um=(lo, hi),
        radius_um=args.radius_um,
        brightness_range=tuple(args.brightness),
        min_separation_um=args.min_separation_um,
    )
    grid = LensletGrid.from_optics(sized, args.rotation_deg, tuple(args.offset_px))
    camera = None if args.no_noise else Camera()
    background = 5.0 if args.background is None else args.background
    scattering = Scattering(background_photons_per_px=background) if args.scattering else None
    t0 = time.perf_counter()
    if recording:
        parameters, record = _recording(
            args, sized, scene, grid, camera, scattering, activity, rng, names, overwrite
        )
    else:
        result = simulate(
            scope,
            scene,
            rng,
            grid=grid,
            sensor_shape_px=tuple(shape),
            camera=camera,
            scattering=scattering,
            cell_level=args.cell_level,
            progress=not args.quiet,
        )
        parameters = result.parameters
    white = white_image(scope, grid, rng, sensor_shape_px=tuple(shape), camera=camera)
    out.mkdir(parents=True, exist_ok=True)
    if recording:
        record()
    else:
        lio.write_tiff(names["raw"], result.raw, scope.pixel_size_um, overwrite=overwrite)
    elapsed = time.perf_counter() - t0
    lio.write_tiff(names["white"], white, scope.pixel_size_um, overwrite=overwrite)
    lio.write_table(names["truth"], scene.table(), overwrite=overwrite)
    lio.write_json(names["grid"], grid.to_dict(), overwrite=overwrite)
    sidecar = {
        "lfmloc_version": __version__,
        "command": "simulate",
        "seed": args.seed,
        "optics": sized.to_dict(),
        "grid": grid.to_dict(),
        "camera": None if camera is None else camera.to_dict(),
        "scene": {
            "n_cells": args.n_cells,
            "n_beads": args.n_beads,
            "depth_range_um": [lo, hi],
            "radius_um": args.radius_um,
            "brightness_range_photons": list(args.brightness),
            "min_separation_um": args.min_separation_um,
        },
        "noise": not args.no_noise,
        "simulation": parameters,
        "recording": None
        if activity is None
        else {
            "frames": n_frames,
            **activity.to_dict(),
            "background_drift": args.background_drift if scattering is not None else None,
            "background_timescale_s": BACKGROUND_TIMESCALE_S,
        },
        "elapsed_s": round(elapsed, 3),
        "files": {k: p.name for k, p in names.items() if k != "sidecar"},
    }
    lio.write_json(names["sidecar"], sidecar, overwrite=overwrite)
    what = f"{n_frames} frames of " if recording else ""
    log(
        f"simulated {what}{len(scene)} sources on a {shape[0]} x {shape[1]} sensor in "
        f"{elapsed:.1f} s"
    )
    return names


#: Time scale (s) of the background's slow drift in a simulated recording.
BACKGROUND_TIMESCALE_S = 10.0


def _recording(args, sized, scene, grid, camera, scattering, activity, rng, names, overwrite):
    """The recording's truth (computed now) and a function writing its frames and tables.

    Cells' light fields are rendered once (:func:`~lfmloc.forward.simulate.cell_footprints`)
    and scaled per frame; the random generator draws, in order, the spikes, the background
    volume, the background's drift and then each frame's noise.
    """
    from dataclasses import replace

    n_frames = args.frames
    shape = tuple(sized.sensor_shape_px)
    spikes = activity.spike_times(len(scene), n_frames, rng)
    dff = activity.dff(spikes, n_frames)
    traces = activity.traces(scene.brightness, dff)
    footprints = cell_footprints(
        sized,
        scene,
        grid=grid,
        scattering=scattering,
        cell_level=args.cell_level,
        progress=not args.quiet,
    )
    background, drift = None, np.ones(n_frames)
    params = {
        "sensor_shape_px": list(shape),
        "cell_level": args.cell_level,
        "camera": None if camera is None else camera.to_dict(),
    }
    if scattering is not None:
        slab = scattering.slab_um
        if slab is None and len(scene):
            slab = (float(np.min(scene.z_um)) - 20.0, float(np.max(scene.z_um)) + 20.0)
        scat = replace(scattering, slab_um=slab) if slab is not None else scattering
        background = background_image(sized, scat, rng, grid=grid)
        drift = slow_background(
            n_frames,
            activity.frame_rate_hz,
            rng,
            timescale_s=BACKGROUND_TIMESCALE_S,
            amplitude=args.background_drift,
        )
        params["scattering"] = {k: v for k, v in vars(scat).items()}
    else:
        params["scattering"] = None

    def frames():
        index = range(n_frames)
        if not args.quiet:
            from tqdm import tqdm

            index = tqdm(index, desc="frames", unit="frame")
        for f in index:
            img = recording_frame(footprints, background, traces[f], drift[f])
            yield img if camera is None else camera.record(img, rng)

    def record() -> None:
        dtype = np.float32 if camera is None else np.uint16
        lio.write_stack(
            names["raw"],
            frames(),
            n_frames,
            shape,
            dtype,
            sized.pixel_size_um,
            overwrite=overwrite,
        )
        cols = {"frame": np.arange(n_frames)}
        cols.update({f"cell_{i}": traces[:, i] for i in range(len(scene))})
        lio.write_table(names["traces"], cols, overwrite=overwrite)
        cell = np.concatenate([np.full(len(s), i) for i, s in enumerate(spikes)] or [[]])
        ts = np.concatenate(spikes or [[]]).astype(float)
        frame = np.ceil(ts * activity.frame_rate_hz - 1e-9).astype(int)
        lio.write_table(
            names["spikes"],
            {"cell": cell.astype(int), "time_s": ts, "frame": frame},
            overwrite=overwrite,
        )
        params["background_factor_min_max"] = [float(drift.min()), float(drift.max())]

    return params, record
