"""A recording's cells and traces in one call: :func:`extract_traces`.

1. One pass over the recording for its mean and standard deviation over
   time; the summary image (default the mean: :mod:`lfmloc.traces.summary`)
   is localized with the single-frame pipeline (dictionary, coding,
   continuous fit with standard errors).
2. Each cell's footprint is rendered by the forward model at its fitted
   position, a smooth background basis is added, and every frame is demixed
   by least squares with the cells' weights >= 0 (:mod:`lfmloc.traces.demix`).
3. ΔF/F against a running low percentile (:class:`~lfmloc.traces.dff.RunningDff`,
   the whole-array result bit for bit), computed as the chunks finish.

With ``out_dir`` the results are written as ``lfmloc traces`` writes them
(:data:`OUTPUTS`; the rows in frame order as chunks finish, the memory a chunk,
the baseline's window and the figure's bins, not the recording's traces), an
interrupted run continues with ``resume=True``, and ``dask`` demixes the chunks
on a dask cluster. Without it the traces are returned in memory (for small
recordings and viewers).

This module is a little over 800 lines because :func:`extract_traces` reads as the run's
steps in order; what each step calls lives in its own module (:mod:`~lfmloc.traces.cluster`,
:mod:`~lfmloc.traces.resume`, :mod:`~lfmloc.traces.outputs`, :mod:`~lfmloc.traces.edge`).
"""

from __future__ import annotations

import contextlib
import platform
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import __version__
from .. import io as lio
from ..errors import InputError, LfmlocError
from ..localize.settings import Settings
from ..optics import Microscope
from .cluster import (
    connect,
    dask_results,
    n_workers,
    parse_dask,
    require_distributed,
)
from .demix import SOLVERS
from .dff import DFF_PERCENTILE, DFF_WINDOW_S
from .edge import ON_SENSOR_MIN, ON_SENSOR_MIN_AT_BOUND, edge_cells, radius_bounds_um
from .outputs import (
    OUTPUTS,
    Binned,
    MemoryTable,
    figure_cells,
    whole_table_outputs,
    write_ready_dff,
)
from .resume import check_same_run, previous_run, resume_tables, resumed_cells
from .summary import SUMMARIES
from .table import trace_columns, trace_rows

if TYPE_CHECKING:
    from .nwb import SessionMetadata

__all__ = [
    "TracesSettings",
    "TracesResult",
    "TracesInterrupted",
    "TracesPlan",
    "check_traces_run",
    "extract_traces",
]


@dataclass(frozen=True)
class TracesSettings:
    """Options of :func:`extract_traces` (the flags of ``lfmloc traces`` read their defaults
    here).

    Attributes
    ----------
    localize : lfmloc.localize.Settings
        How the summary image is localized; the radius also sets the footprints'.
    summary : {"mean", ...}
        The image of the recording the cells are localized on
        (:data:`lfmloc.traces.summary.SUMMARIES`). Default the mean.
    background_spacing_lenslets : float
        Lattice of the smooth background's bumps (lenslets; 0: one flat component).
        Default 4, the best of 2, 4 and 8 (:mod:`lfmloc.traces.demix`).
    solver : {"nnls", "fista"}
        Per-frame bounded least squares: exact, or projected gradient over a chunk.
    nonnegative_background : bool
        Constrain the background's weights to >= 0 too (default only the cells'; no better,
        and slower).
    frame_rate_hz : float
        Frames per second (the baseline's window and the time axis). Default 20.
    baseline_window_s, baseline_percentile : float
        Window (s) and percentile of the running baseline of ΔF/F.
    chunk_frames : int
        Frames demixed and written together (memory: this many frames). Default 64.
    spikes : float, "estimate" or None
        Also infer each cell's spikes (AR(1) deconvolution, :mod:`lfmloc.traces.spikes`)
        with this decay time (s) or one estimated from each trace; None: no spikes.
    """

    localize: Settings = field(default_factory=Settings)
    summary: str = "mean"
    background_spacing_lenslets: float = 4.0
    solver: str = "nnls"
    nonnegative_background: bool = False
    frame_rate_hz: float = 20.0
    baseline_window_s: float = DFF_WINDOW_S
    baseline_percentile: float = DFF_PERCENTILE
    chunk_frames: int = 64
    spikes: float | str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.localize, Settings):
            raise InputError("TracesSettings.localize must be an lfmloc.localize.Settings")
        if self.summary not in SUMMARIES:
            raise InputError(f"summary = {self.summary!r} must be one of {', '.join(SUMMARIES)}")
        if self.solver not in SOLVERS:
            raise InputError(f"solver = {self.solver!r} must be one of {', '.join(SOLVERS)}")
        for name in ("frame_rate_hz", "baseline_window_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} = {v!r} must be > 0")
        if not self.background_spacing_lenslets >= 0:
            raise InputError("background_spacing_lenslets must be >= 0 (0: one flat component)")
        if not 0 <= self.baseline_percentile <= 100:
            raise LfmlocError(f"--baseline-percentile {self.baseline_percentile:g}: at most 100")
        if not (isinstance(self.chunk_frames, int | np.integer) and self.chunk_frames >= 1):
            raise InputError(f"chunk_frames = {self.chunk_frames!r} must be a whole number >= 1")
        if self.spikes is not None and self.spikes != "estimate" and not self.spikes > 0:
            raise InputError(f"spikes = {self.spikes!r}: a decay time > 0 s, 'estimate' or None")

    def to_dict(self) -> dict:
        """The settings as traces.json records them (what a resumed run must repeat; the
        spikes are recorded with their own results)."""
        out = {"localize": self.localize.to_dict()}
        out.update(
            {
                f.name: getattr(self, f.name)
                for f in fields(self)
                if f.name not in ("localize", "spikes")
            }
        )
        return out


@dataclass(eq=False)
class TracesResult:
    """What :func:`extract_traces` found.

    Attributes
    ----------
    cells : dict of str to ndarray
        ``cells.csv``'s columns: ``id``, positions and standard errors (um), brightness
        (photons per frame), ``score``, ``explained``, ``model_radius_um``, ``on_sensor``
        (fraction of the light on the sensor) and ``edge`` (1 for a cell at the sensor's
        edge, :mod:`lfmloc.traces.edge`).
    footprints : list of Footprint
        Each cell's footprint (:func:`lfmloc.traces.demix.crop_footprint`), in ``id`` order.
    mean : ndarray, shape (rows, cols)
        The recording's mean (photons per pixel per frame: the demixer's noise weights).
    traces, dff : ndarray, shape (frames, cells), or None
        Each cell's detected photons per frame and their ΔF/F, as the tables hold them
        (NaN rows for failed frames); None when the run wrote them to ``out_dir``
        instead (the tables ``traces.csv`` and ``dff.csv``).
    spikes : ndarray, shape (frames, cells), or None
        The inferred spikes (photons) with ``settings.spikes``, in memory; None otherwise.
    failed_frames : list of dict
        ``{"frame": i, "error": text}`` for each frame that could not be used.
    sidecar : dict
        traces.json's record (settings, optics, grid, camera, versions, timings).
    files : dict of str to Path
        The files written (empty without ``out_dir``).
    complete : bool
        False when the run was stopped (``should_stop``) before its last frame.
    """

    cells: dict[str, np.ndarray]
    footprints: list
    mean: np.ndarray
    traces: np.ndarray | None
    dff: np.ndarray | None
    spikes: np.ndarray | None
    failed_frames: list[dict]
    sidecar: dict
    files: dict[str, Path]
    complete: bool = True

    @property
    def n_cells(self) -> int:
        return len(self.cells["id"])


class TracesInterrupted(KeyboardInterrupt):
    """A run written to a directory was interrupted; ``frames_done`` frames are written in
    ``traces_path`` and ``resume=True`` continues it."""

    def __init__(self, frames_done: int, traces_path: Path) -> None:
        super().__init__(frames_done, traces_path)
        self.frames_done = frames_done
        self.traces_path = traces_path


def _versions() -> dict:
    import scipy
    import tifffile

    return {
        "lfmloc": __version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "tifffile": tifffile.__version__,
        "python": platform.python_version(),
    }


def _serial_results(frames, first: int, size: int, demixer, camera, solver):
    """Every chunk from frame ``first`` demixed here, in order."""
    from . import chunks as tc

    for idx, block in frames.chunks(size, start=first):
        yield tc.demix_chunk(block, idx.start, demixer, camera, solver)


def _footprints(sized, grid, cells: dict, progress: bool) -> list:
    """Each cell's cropped footprint at its position and radius as cells.csv holds them."""
    from ..forward.simulate import Scene, cell_footprints
    from .demix import crop_footprint

    index = range(len(cells["x_um"]))
    if progress:
        from tqdm import tqdm

        index = tqdm(index, desc="footprints", unit="cell")
    out = []
    for i in index:
        one = Scene(
            [cells["x_um"][i]],
            [cells["y_um"][i]],
            [cells["z_um"][i]],
            [cells["model_radius_um"][i]],
            [1.0],
        )
        out.append(crop_footprint(cell_footprints(sized, one, grid=grid)[0]))
    return out


def _localize_cells(
    frames,
    sized,
    grid,
    camera,
    settings: TracesSettings,
    stack: str | None,
    data: dict,
    progress: bool,
    log,
):
    """Steps 1 and 2 of a new run: the summary, the cells' positions (as cells.csv holds
    them), their footprints rendered there (so that a resumed run renders the same).
    Returns ``(cells, footprints, mean, sidecar, timings)``."""
    from ..localize import localize, prepare
    from . import summary as ts

    timings: dict[str, float] = {}
    t = time.perf_counter()
    summ = ts.summarize(frames, camera, progress=progress)
    timings["summary_s"] = time.perf_counter() - t
    t = time.perf_counter()
    models = prepare(sized, settings.localize, progress=progress, log=log if progress else None)
    timings["models_s"] = time.perf_counter() - t
    t = time.perf_counter()
    frame, sum_camera = ts.summary_frame(summ, settings.summary, camera)
    try:
        loc = localize(frame, models, grid, sum_camera, progress=progress)
    except InputError as exc:
        raise LfmlocError(f"the {settings.summary} image of the recording: {exc}") from None
    timings["localize_s"] = time.perf_counter() - t
    n_cells = len(loc)
    if n_cells == 0:
        raise LfmlocError(
            f"no cells found in the {settings.summary} image of the recording; check the grid, "
            "the camera and the depth range"
        )
    n = summ.n_frames
    log(
        f"{n_cells} cells in the {settings.summary} image of {n} frames "
        f"({timings['localize_s']:.1f} s)"
    )
    radius = (
        loc.model_radius_um
        if loc.model_radius_um is not None
        else np.full(n_cells, settings.localize.radius_um)
    )
    cells = {
        "id": np.arange(n_cells),
        "x_um": loc.x_um,
        "y_um": loc.y_um,
        "z_um": loc.z_um,
        "x_sig_um": loc.x_sig_um,
        "y_sig_um": loc.y_sig_um,
        "z_sig_um": loc.z_sig_um,
        "brightness": loc.brightness / n,
        "brightness_sig": loc.brightness_sig / n,
        "score": loc.score,
        "explained": loc.explained,
        "model_radius_um": radius,
    }
    # the footprints are rendered where cells.csv says the cells are (6 digits, 1e-4 um at
    # 100 um, far below the fit's errors): a resumed run renders the very same ones
    cells = {
        k: (lio.as_written(v) if np.issubdtype(np.asarray(v).dtype, np.floating) else v)
        for k, v in cells.items()
    }
    # the mean is kept as float32 (mean.tif), and the weights are made from that in every
    # run, so that a resumed one weighs the pixels exactly as the interrupted one did
    mean = summ.mean.astype(np.float32).astype(np.float64)
    sidecar = {
        "lfmloc_version": __version__,
        "versions": _versions(),
        "command": "traces",
        "stack": stack,
        "stack_path": None if stack is None else str(Path(stack).resolve()),
        "frames": len(frames),
        "complete": False,
        "frames_done": 0,
        "failed_frames": [],
        **data,
        "settings": {**settings.to_dict(), "summary_frames": n, "background_components": None},
        "dictionary": models.summary(),
        "summary_correlation": loc.correlation,
        "cells": n_cells,
    }
    t = time.perf_counter()
    footprints = _footprints(sized, grid, cells, progress)
    timings["footprints_s"] = time.perf_counter() - t
    return cells, footprints, mean, sidecar, timings


@dataclass(frozen=True)
class _ArrayInfo:
    n_frames: int
    shape: tuple[int, int]
    dtype: np.dtype


class _ArrayFrames:
    """An in-memory stack ``(frames, rows, cols)`` read like a :class:`lfmloc.io.FrameSource`."""

    def __init__(self, stack: np.ndarray) -> None:
        self._stack = stack
        self.info = _ArrayInfo(len(stack), tuple(stack.shape[1:]), stack.dtype)

    def __len__(self) -> int:
        return len(self._stack)

    def __getitem__(self, i: int) -> np.ndarray:
        return self._stack[i]

    def chunks(self, size: int, *, start: int = 0, stop: int | None = None):
        stop = len(self) if stop is None else min(stop, len(self))
        for first in range(start, stop, size):
            idx = range(first, min(first + size, stop))
            yield idx, [self._stack[i] for i in idx]

    def close(self) -> None:
        pass


# ----------------------------------------------------------------------------- the run
@dataclass(frozen=True)
class TracesPlan:
    """What :func:`check_traces_run` found: the outputs and the run to resume.

    Attributes
    ----------
    files : dict of str to Path
        The files the run writes into ``out_dir`` (empty without it).
    previous : dict or None
        The interrupted run's traces.json (when resuming).
    nwb : Path or None
    again : bool
        Whether the NWB file is the one the resumed run was started with (it is rewritten).
    dask : tuple or None
        :func:`~lfmloc.traces.cluster.parse_dask`'s answer.
    session : SessionMetadata or None
        The NWB file's session metadata (:mod:`lfmloc.traces.nwb`), read and checked.
    """

    files: dict[str, Path]
    previous: dict | None
    nwb: Path | None
    again: bool
    dask: tuple[str, int | str] | None
    session: SessionMetadata | None = None


def check_traces_run(
    settings: TracesSettings,
    *,
    out_dir: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    dask: str | None = None,
    nwb: str | Path | None = None,
    nwb_session: SessionMetadata | dict | str | Path | None = None,
    inputs: Iterable[str | Path | None] = (),
) -> TracesPlan:
    """Refuse, before any work, the outputs and options :func:`extract_traces` cannot use
    (one-line errors): existing outputs without ``overwrite``, an output that is one of the
    run's ``inputs`` (the recording, white image, grid, optics, dark frame, metadata
    files: whatever ``overwrite`` says), nothing to resume, an NWB file that cannot be
    written, session metadata without an NWB file or that does not read, a dask address
    that is not one, dask not installed.

    ``nwb_session`` is a :class:`~lfmloc.traces.nwb.SessionMetadata`, a dict of its
    fields or the path of a JSON or YAML file of them
    (:func:`~lfmloc.traces.nwb.read_session_metadata`)."""
    from .nwb import check_nwb_output, read_session_metadata, session_metadata

    inputs = [q for q in inputs if q is not None and str(q) != ""]
    if resume and overwrite:
        raise LfmlocError(
            "--resume continues the run in --out and --force starts it again; give one of the two"
        )
    if out_dir is None and (resume or dask is not None or nwb is not None):
        raise InputError("resume, dask and nwb write into out_dir: give out_dir")
    if nwb_session is not None and nwb is None:
        raise InputError(
            "--nwb-metadata describes the session of the --nwb file: give --nwb FILE too, "
            "or leave --nwb-metadata out"
        )
    session_file = isinstance(nwb_session, str | Path)
    if session_file:
        inputs.append(nwb_session)
    spec = parse_dask(dask) if dask is not None else None
    if spec is not None:
        require_distributed()
    names: dict[str, Path] = {}
    prev = None
    again = False
    if out_dir is not None:
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise LfmlocError(f"--out {out} is a file; give a directory for the outputs")
        names = {n: out / n for n in OUTPUTS + ("spikes.csv",) * (settings.spikes is not None)}
        prev = previous_run(out, names) if resume else None
        lio.check_outputs(names.values(), overwrite or resume, inputs=inputs)
        # a resumed run may rewrite the NWB file it was started with (written at the end)
        again = prev is not None and nwb is not None and prev.get("nwb") == str(Path(nwb).resolve())
        nwb = check_nwb_output(nwb, overwrite or again, inputs=inputs)
        if nwb is not None and nwb.resolve() in {q.resolve() for q in names.values()}:
            raise LfmlocError(
                f"--nwb {nwb} is one of the run's other outputs; give it its own name"
            )
    session = read_session_metadata(nwb_session) if session_file else session_metadata(nwb_session)
    return TracesPlan(names, prev, nwb, again, spec, session)


def extract_traces(
    recording,
    settings: TracesSettings | None = None,
    *,
    optics: Microscope | None = None,
    grid=None,
    camera=None,
    out_dir: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    dask: str | None = None,
    nwb: str | Path | None = None,
    nwb_session: SessionMetadata | dict | str | Path | None = None,
    inputs: Iterable[str | Path | None] = (),
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    warn: Callable[[str], None] | None = None,
    on_ready: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> TracesResult:
    """Every cell's position and activity trace from a light-field recording.

    Parameters
    ----------
    recording : OpenedData or ndarray, shape (frames, rows, cols)
        A recording opened by :func:`lfmloc.data.open_data` (its optics, grid and camera
        are used, and its path recorded), or the raw frames (ADU) in memory, with
        ``optics``, ``grid`` and ``camera``.
    settings : TracesSettings, optional
        Default :class:`TracesSettings`.
    optics, grid, camera : Microscope, LensletGrid, Camera
        For a recording given as an array.
    out_dir : path, optional
        Write :data:`OUTPUTS` (and ``spikes.csv``) there as ``lfmloc traces`` does, the
        tables as the chunks finish; without it nothing is written and the traces are
        returned.
    resume : bool
        Continue the interrupted run in ``out_dir`` (the same recording and settings): the
        rows written are kept and the demixing goes on from the first frame not written.
    overwrite : bool
        Replace the outputs of an earlier run in ``out_dir``.
    dask : str, optional
        ``"local:N"`` or ``"tcp://HOST:PORT"``: demix the chunks with dask.distributed
        (each task reads its frames from the recording's path; needs ``out_dir`` and a
        recording read from a file).
    nwb : path, optional
        Also write a Neurodata Without Borders file (needs ``out_dir``).
    nwb_session : SessionMetadata, dict or path, optional
        The NWB file's session metadata (description, experimenters, institution, lab,
        keywords, subject: :mod:`lfmloc.traces.nwb`), or the JSON or YAML file of them;
        read and checked before the work starts (needs ``nwb``).
    inputs : iterable of paths, optional
        The run's other input files (white image, optics TOML, dark frame ...): no output
        may be one of them, nor the recording or its grid.json.
    progress : bool
        Progress bars, and lines announcing one-time computations.
    log : callable, optional
        Called with each line of news (cells found, resuming, dask workers).
    warn : callable, optional
        Called with a line for each frame that failed (its row is NaN), and, before the
        work starts, when the recording is shorter than the baseline's window.
    on_ready : callable, optional
        Called with a summary (``frames``, ``shape``, ``resumed_at``) once everything has
        been checked, before the work starts.
    should_stop : callable, optional
        Asked between chunks; True stops the run (``complete`` False; with ``out_dir``
        the run can be resumed).

    Returns
    -------
    TracesResult

    Raises
    ------
    TracesInterrupted
        A run with ``out_dir`` was interrupted (Ctrl-C); it can be resumed.
    """
    from ..data import OpenedData
    from ..forward.simulate import white_image
    from . import chunks as tc
    from .demix import Demixer
    from .dff import RunningDff

    t_start = time.perf_counter()
    settings = TracesSettings() if settings is None else settings
    log = log or (lambda line: None)
    warn = warn or (lambda line: None)
    # ---- everything is checked before the work starts
    given = list(inputs)
    if isinstance(recording, OpenedData):
        given += [recording.path, recording.grid_source]
    plan = check_traces_run(
        settings,
        out_dir=out_dir,
        resume=resume,
        overwrite=overwrite,
        dask=dask,
        nwb=nwb,
        nwb_session=nwb_session,
        inputs=given,
    )
    spec, names, prev, nwb, again = plan.dask, plan.files, plan.previous, plan.nwb, plan.again
    out = None if out_dir is None else Path(out_dir)
    if isinstance(recording, OpenedData):
        frames, sized, grid, camera = (
            recording.frames,
            recording.optics,
            recording.grid,
            recording.camera,
        )
        stack = recording.path
        data = recording.record()
    else:
        arr = np.asarray(recording)
        if arr.ndim != 3 or optics is None or grid is None or camera is None:
            raise InputError(
                "give the recording as lfmloc.data.open_data's record, or as "
                "frames (frames, rows, cols) with optics, grid and camera"
            )
        if spec is not None:
            raise InputError(
                "dask reads the recording from its file: open it with lfmloc.data.open_data"
            )
        frames = _ArrayFrames(arr)
        sized = optics.replace(sensor_shape_px=tuple(arr.shape[1:]))
        stack = None
        data = {
            "grid_source": None,
            "grid": grid.to_dict(),
            "optics": sized.to_dict(),
            "camera": camera.to_dict(),
            "camera_source": None,
        }
    shape = tuple(frames.info.shape)
    n_frames = len(frames)
    user_settings = settings.to_dict()
    if prev is not None:
        check_same_run(prev, stack, n_frames, user_settings, data, names["traces.json"])
    if on_ready is not None:
        on_ready(
            {
                "frames": n_frames,
                "shape": shape,
                "resumed_at": None if prev is None else int(prev["frames_done"]),
            }
        )
    result_spikes = None
    complete = True
    with contextlib.ExitStack() as ctx:
        ctx.callback(frames.close)
        client = connect(spec, ctx) if spec is not None else None
        if client is not None:
            log(f"dask: {dask}, {n_workers(client)} worker(s) now")
        duration_s = n_frames / settings.frame_rate_hz
        if duration_s < settings.baseline_window_s:
            warn(
                f"the recording ({n_frames} frames, {duration_s:.3g} s at "
                f"{settings.frame_rate_hz:g} Hz) is shorter than the dF/F baseline's window "
                f"({settings.baseline_window_s:g} s): each cell's baseline is then its "
                f"percentile {settings.baseline_percentile:g} over the whole recording, not a "
                f"running one; give --baseline-window-s below {duration_s:.3g} for a running "
                "baseline"
            )
        if prev is None:
            cells, footprints, mean, sidecar, timings = _localize_cells(
                frames, sized, grid, camera, settings, stack, data, progress, log
            )
            sidecar["nwb"] = None if nwb is None else str(nwb.resolve())
            if out is not None:
                out.mkdir(parents=True, exist_ok=True)
                lio.write_tiff(names["mean.tif"], mean.astype(np.float32), overwrite=overwrite)
        else:
            cells, mean = resumed_cells(names, int(prev["cells"]), shape)
            footprints = None
            sidecar, timings = prev, {}
            log(
                f"resuming {out} at frame {prev['frames_done']} of {n_frames} "
                f"({prev['cells']} cells from {names['cells.csv']})"
            )
        n_cells = len(cells["id"])
        # ---- 2. footprints, background, the demixer
        t = time.perf_counter()
        if footprints is None:
            footprints = _footprints(sized, grid, cells, progress)
        white = white_image(sized, grid, None, sensor_shape_px=shape, vignetting=0.0)
        weights = 1.0 / (np.clip(mean, 0.0, None) + max(camera.read_variance_photons, 1.0))
        spacing_px = settings.background_spacing_lenslets * float(np.mean(grid.pitch_px))
        demixer = Demixer(
            footprints,
            white,
            weights,
            spacing_px,
            nonnegative_background=settings.nonnegative_background,
        )
        timings["footprints_s"] = timings.get("footprints_s", 0.0) + time.perf_counter() - t
        if prev is None:
            cells["on_sensor"] = np.array([f.photons for f in footprints])
            bounds = radius_bounds_um(
                settings.localize.radius_um, settings.localize.radius_range_rel
            )
            flag = edge_cells(cells["on_sensor"], cells["model_radius_um"], bounds)
            cells["edge"] = flag.astype(np.int64)
            if flag.any():
                log(
                    f"{int(flag.sum())} of {n_cells} cells lie at the sensor's edge (less than "
                    f"{ON_SENSOR_MIN:g} of the light on it, or {ON_SENSOR_MIN_AT_BOUND:g} with "
                    "the radius at a bound of its range): kept in the tables, flagged in "
                    "cells.csv's edge column, left out of traces.png"
                )
            sidecar["settings"]["background_components"] = demixer.n_background
            if out is not None:
                lio.write_table(names["cells.csv"], cells, overwrite=overwrite)
                lio.write_json(names["traces.json"], sidecar, overwrite=overwrite)

        # ---- the traces and their dF/F, written in frame order as chunks finish: memory is
        # a chunk, the baseline's window and the figure's bins, not the recording
        cols = trace_columns(range(n_cells))
        first = int(sidecar["frames_done"])
        dff_first = min(int(sidecar.get("dff_frames_done") or 0), first)
        running = RunningDff(
            n_frames,
            n_cells,
            settings.frame_rate_hz,
            window_s=settings.baseline_window_s,
            percentile=settings.baseline_percentile,
            skip=dff_first,
        )
        binned = Binned(n_frames, n_cells) if out is not None else None
        if prev is not None and (first > 0 or names["traces.csv"].exists()):
            table, dtable = resume_tables(names, cols, first, dff_first, running, binned)
            sidecar["failed_frames"] = [f for f in sidecar["failed_frames"] if f["frame"] < first]
            sidecar.setdefault("resumed_at_frames", []).append(first)
        elif out is not None:
            table = lio.TableWriter(names["traces.csv"], cols, overwrite=True)
            dtable = lio.TableWriter(names["dff.csv"], cols, overwrite=True)
        else:
            table, dtable = MemoryTable(), MemoryTable()
        ctx.enter_context(table)
        ctx.enter_context(dtable)
        spans = tc.chunk_starts(first, n_frames, settings.chunk_frames)
        sidecar["dask"] = (
            None if client is None else {"address": dask, "workers": n_workers(client)}
        )
        sidecar["stack_path"] = None if stack is None else str(Path(stack).resolve())
        t = time.perf_counter()
        if client is None:
            results = _serial_results(
                frames, first, settings.chunk_frames, demixer, camera, settings.solver
            )
        else:
            results = dask_results(
                client,
                str(Path(stack).resolve()),
                spans,
                demixer,
                camera,
                settings.solver,
                log if progress else (lambda line: None),
            )
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(spans), desc="traces", unit="chunk")
        t_solve = 0.0
        sidecar["nnls_active_set_frames"] = sidecar.get("nnls_active_set_frames") or 0
        try:
            for r in tc.in_order(results, first):
                for f in r.failed:
                    warn(f"frame {f['frame']}: {f['error']}; its row is NaN")
                written = lio.as_written(r.traces)  # dF/F from the values as traces.csv holds
                table.append(trace_rows(r.start, written))
                if binned is not None:
                    binned.add_traces(written)
                running.push(written)
                write_ready_dff(running, dtable, binned)
                sidecar["failed_frames"] += r.failed
                sidecar["nnls_active_set_frames"] += r.bounded_frames
                sidecar["frames_done"] = r.stop
                sidecar["dff_frames_done"] = running.ready
                if out is not None:
                    lio.write_json(names["traces.json"], sidecar, overwrite=True)
                t_solve += r.solve_s
                if bar is not None:
                    bar.update()
                if should_stop is not None and r.stop < n_frames and should_stop():
                    complete = False
                    break
            if complete:
                running.finish()
                write_ready_dff(running, dtable, binned)
                sidecar["dff_frames_done"] = running.ready
            timings["traces_s"] = time.perf_counter() - t  # not the cluster's closing
        except KeyboardInterrupt:
            if out is None:
                raise
            raise TracesInterrupted(int(sidecar["frames_done"]), names["traces.csv"]) from None
        finally:
            if bar is not None:
                bar.close()
    timings["demix_s"] = t_solve
    new = int(sidecar["frames_done"]) - first
    done = new - sum(1 for f in sidecar["failed_frames"] if f["frame"] >= first)
    timings["demix_frames_per_s"] = done / t_solve if t_solve > 0 else None
    timings["traces_frames_per_s"] = new / timings["traces_s"] if timings["traces_s"] > 0 else None
    if settings.solver != "nnls":
        sidecar["nnls_active_set_frames"] = None
    traces = dff = None
    if out is None:
        traces, dff = table.array(n_cells), dtable.array(n_cells)
        if not complete:
            dff = None  # the baseline's window was not filled
        elif settings.spikes is not None:
            from .spikes import infer_spikes

            result_spikes, info = infer_spikes(traces, settings.frame_rate_hz, settings.spikes)
            sidecar["spikes"] = {
                "decay_s": settings.spikes,
                "cells": [{"id": i, **rec} for i, rec in enumerate(info)],
            }
    if not complete:
        return TracesResult(
            cells,
            footprints,
            mean,
            traces,
            dff,
            None,
            list(sidecar["failed_frames"]),
            sidecar,
            names,
            complete=False,
        )

    # ---- 3. spikes, the figure, the NWB file, the sidecar
    if out is not None:
        from ..figures import traces_figure

        half_x = shape[1] * sized.pixel_size_specimen_um / 2
        half_y = shape[0] * sized.pixel_size_specimen_um / 2
        shown = figure_cells(cells)
        traces_figure(
            {k: np.asarray(v)[shown] for k, v in cells.items()},
            binned.traces()[:, shown],
            binned.dff()[:, shown],
            settings.frame_rate_hz / binned.k,
            names["traces.png"],
            summary=mean,
            extent_um=[-half_x, half_x, half_y, -half_y],
        )
        if settings.spikes is not None or nwb is not None:
            whole_table_outputs(
                settings,
                names,
                cols,
                n_frames,
                out,
                sidecar,
                cells,
                nwb,
                stack,
                overwrite or again,
                session=plan.session,
            )
    timings["total_s"] = time.perf_counter() - t_start
    sidecar.update(complete=True)
    sidecar = {
        **sidecar,
        "timings": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in timings.items()},
    }
    if out is not None:
        lio.write_json(names["traces.json"], sidecar, overwrite=True)
        if nwb is not None:
            names = {**names, "nwb": nwb}
    return TracesResult(
        cells,
        footprints,
        mean,
        traces,
        dff,
        result_spikes,
        list(sidecar["failed_frames"]),
        sidecar,
        names,
    )
