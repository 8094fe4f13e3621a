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
"""

from __future__ import annotations

import contextlib
import json
import logging
import platform
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from .. import __version__
from .. import io as lio
from ..errors import InputError, LfmlocError
from ..localize.settings import Settings
from ..optics import Microscope
from .demix import SOLVERS
from .dff import DFF_PERCENTILE, DFF_WINDOW_S
from .summary import SUMMARIES
from .table import trace_columns, trace_rows

__all__ = [
    "OUTPUTS",
    "TracesSettings",
    "TracesResult",
    "TracesInterrupted",
    "Binned",
    "TracesPlan",
    "check_traces_run",
    "extract_traces",
    "parse_dask",
]

#: The files a run writes into its directory (and ``spikes.csv`` with spikes).
OUTPUTS = ("cells.csv", "mean.tif", "traces.csv", "dff.csv", "traces.json", "traces.png")
#: Settings in traces.json that follow from the data, not from the run's settings (not
#: compared on resuming).
DERIVED_SETTINGS = ("summary_frames", "background_components")
#: Chunks a dask run keeps submitted per worker (more are submitted as these finish).
IN_FLIGHT_PER_WORKER = 3
#: Seconds a dask run waits for the scheduler to answer.
CONNECT_TIMEOUT_S = 10.0
#: Most bins of frames the figure draws (a longer recording is drawn as means of bins; the
#: heat map is about 800 pixels wide).
FIGURE_FRAMES = 1000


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
        (photons per frame), ``score``, ``explained``, ``model_radius_um``, ``on_sensor``.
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


# ----------------------------------------------------------------------------- dask
def parse_dask(address: str) -> tuple[str, int | str]:
    """``("local", N)`` for ``local:N`` or ``("scheduler", address)`` for ``tcp://HOST:PORT``
    (or ``tls://``); a one-line :class:`LfmlocError` for anything else.

    >>> parse_dask("local:4"), parse_dask("tcp://10.0.0.5:8786")[0]
    (('local', 4), 'scheduler')
    """
    m = re.fullmatch(r"local:(.*)", address)
    if m:
        try:
            n = int(m.group(1))
        except ValueError:
            n = 0
        if n < 1:
            raise LfmlocError(
                f"--dask {address}: N of local:N must be a whole number of worker "
                "processes >= 1, e.g. local:4"
            )
        spec: tuple[str, int | str] = ("local", n)
    elif re.fullmatch(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):\d{1,5}", address):
        spec = ("scheduler", address)
    else:
        raise LfmlocError(
            f"--dask {address!r}: give local:N (N worker processes on this "
            "machine) or tcp://HOST:PORT (a running dask scheduler)"
        )
    return spec


def require_distributed() -> None:
    """A one-line :class:`LfmlocError` when dask.distributed cannot be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise LfmlocError(
            "--dask needs dask.distributed, which is not installed; pip install 'lfmloc[dask]'"
        ) from None


def _connect(spec: tuple[str, int | str], stack: contextlib.ExitStack):
    """A dask client (and, for ``local:N``, its cluster), closed by ``stack``."""
    from distributed import Client, LocalCluster

    kind, value = spec
    if kind == "local":
        try:
            cluster = LocalCluster(
                n_workers=int(value),
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
        except Exception as exc:
            raise LfmlocError(
                f"--dask local:{value}: could not start the local dask workers "
                f"({lio.short_error(exc)})"
            ) from None
        stack.callback(cluster.close)
        client = Client(cluster)
    else:
        try:
            client = Client(value, timeout=CONNECT_TIMEOUT_S)
        except Exception as exc:  # distributed raises OSError, TimeoutError, ValueError ...
            raise LfmlocError(
                f"--dask {value}: no dask scheduler answered within {CONNECT_TIMEOUT_S:g} s "
                f"({lio.short_error(exc)}); start one (dask scheduler, or a dask-jobqueue cluster) "
                "and give its address"
            ) from None
    stack.callback(client.close)
    return client


def _warm_up(client) -> None:
    """Each worker there now imports what the tasks need while this process localizes."""
    from distributed import fire_and_forget

    from .chunks import warm_up

    for w in client.scheduler_info().get("workers", {}):
        fire_and_forget(client.submit(warm_up, workers=[w], pure=False))


def _workers(client) -> int:
    return len(client.scheduler_info().get("workers", {}))


def _dask_results(client, path: str, spans, demixer, camera, solver: str, log):
    """Every chunk demixed by a task on the cluster, yielded as the tasks finish (any
    order), :data:`IN_FLIGHT_PER_WORKER` chunks per worker submitted at a time. The
    demixer goes to every worker once; each task reads its own frames."""
    from distributed import as_completed

    from . import chunks as tc

    if _workers(client) == 0:
        log("waiting for the first dask worker to join the scheduler")
        client.wait_for_workers(1)
    dm = client.scatter(demixer, broadcast=True, hash=False)
    todo = iter(spans)
    span: dict = {}  # key -> (start, stop) of the chunks in flight
    done = as_completed()

    def top_up() -> None:
        # a few chunks per worker in flight, not all of them: the chunks that finish ahead
        # of their turn wait in memory (lfmloc.traces.chunks.in_order), so this bounds them
        # too; counted again each time, so workers that join later get work
        while len(span) < max(4, IN_FLIGHT_PER_WORKER * _workers(client)):
            se = next(todo, None)
            if se is None:
                return
            f = client.submit(tc.demix_chunk_from_path, path, *se, dm, camera, solver, pure=False)
            span[f.key] = se
            done.add(f)

    top_up()
    for fut in done:  # as_completed holds each future until it is yielded
        s, e = span.pop(fut.key)
        try:
            res = fut.result()
        except LfmlocError:
            raise
        except Exception as exc:
            if type(exc).__name__ != "KilledWorker":
                raise
            raise LfmlocError(
                f"a dask worker died demixing frames {s}..{e - 1} ({lio.short_error(exc)}); "
                "the rows written are kept: give the workers more memory (or fewer "
                "--chunk-frames) and run the same command with --resume"
            ) from None
        fut.release()
        top_up()
        yield res


def _serial_results(frames, first: int, size: int, demixer, camera, solver):
    """Every chunk from frame ``first`` demixed here, in order."""
    from . import chunks as tc

    for idx, block in frames.chunks(size, start=first):
        yield tc.demix_chunk(block, idx.start, demixer, camera, solver)


# ----------------------------------------------------------------------------- resuming
def _plain(obj):
    """``obj`` as traces.json holds it (JSON types; NaN as None)."""
    return json.loads(lio.dumps(obj))


def _differences(was, now, where: str = "") -> list[str]:
    if isinstance(was, dict) and isinstance(now, dict):
        out = []
        for k in list(was) + [k for k in now if k not in was]:
            out += _differences(was.get(k), now.get(k), f"{where}.{k}" if where else k)
        return out
    return [] if was == now else [f"{where} {json.dumps(was)} then, {json.dumps(now)} now"]


def _previous_run(out: Path, names: dict[str, Path]) -> dict:
    """The sidecar of the interrupted run in ``out``, or a one-line refusal."""
    side = names["traces.json"]
    if not side.exists():
        raise LfmlocError(
            f"--resume: nothing to resume in {out} (no traces.json); run without --resume"
        )
    try:
        prev = lio.read_json(side)
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    if not isinstance(prev, dict) or prev.get("command") != "traces" or "settings" not in prev:
        raise LfmlocError(
            f"--resume: {side} is not the sidecar of an lfmloc traces run; run without --resume"
        )
    if prev.get("complete"):
        raise LfmlocError(
            f"--resume: the run in {out} is complete ({prev.get('frames')} "
            "frames); nothing to resume (--force runs it again)"
        )
    if "frames_done" not in prev:
        raise LfmlocError(
            f"--resume: {side} does not record the frames done; run again with --force"
        )
    return prev


def _check_same_run(
    prev: dict, stack: str, n_frames: int, now_settings: dict, now_data: dict, side: Path
) -> None:
    was_path = prev.get("stack_path") or str(Path(prev.get("stack", "")).resolve())
    if was_path != str(Path(stack).resolve()):
        raise LfmlocError(
            f"--resume: the run in {side.parent} was of {prev.get('stack')}, not "
            f"{stack}; give the same recording or another --out"
        )
    if prev.get("frames") != n_frames:
        raise LfmlocError(
            f"--resume: {stack} holds {n_frames} frames now, "
            f"{prev.get('frames')} when the run in {side.parent} started; the "
            "recording changed: run again with --force"
        )
    was = {
        "settings": {k: v for k, v in prev["settings"].items() if k not in DERIVED_SETTINGS},
        **{k: prev.get(k) for k in ("grid", "optics", "camera")},
    }
    try:  # optics recorded before a field existed take its default, as their TOML would
        was["optics"] = Microscope.from_dict(was["optics"]).to_dict()
    except (LfmlocError, TypeError, KeyError):
        pass  # compared as recorded
    diff = _differences(
        was,
        _plain(
            {"settings": now_settings, **{k: now_data[k] for k in ("grid", "optics", "camera")}}
        ),
    )
    if diff:
        more = f" (and {len(diff) - 2} more)" if len(diff) > 2 else ""
        raise LfmlocError(
            f"--resume: the run in {side.parent} had other settings: "
            f"{'; '.join(diff[:2])}{more}; resume with the same command, or run "
            "again with --force"
        )


def _resumed_cells(names: dict[str, Path], n_cells: int, shape) -> tuple[dict, np.ndarray]:
    need = ("id", "x_um", "y_um", "z_um", "model_radius_um")
    try:
        cells = lio.read_table(names["cells.csv"], required=need)
        mean, _ = lio.read_image(names["mean.tif"])
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    if len(cells["id"]) != n_cells or not np.array_equal(cells["id"], np.arange(n_cells)):
        raise LfmlocError(
            f"--resume: {names['cells.csv']} does not hold the {n_cells} cells "
            "traces.json records; run again with --force"
        )
    if mean.shape != tuple(shape):
        raise LfmlocError(
            f"--resume: {names['mean.tif']} is {mean.shape[0]} x {mean.shape[1]} "
            f"px, not the recording's {shape[0]} x {shape[1]}; run again with "
            "--force"
        )
    return cells, mean


# ----------------------------------------------------------------------------- pieces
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


class Binned:
    """Means of the traces and dF/F over bins of ``k`` consecutive frames, at most
    :data:`FIGURE_FRAMES` bins (what the figure draws; NaN frames left out of a bin's
    mean, a bin of NaN frames NaN): the figure of a recording of any length in the memory
    of its bins. For a recording of at most :data:`FIGURE_FRAMES` frames ``k`` is 1 and
    the bins are the frames themselves, exactly.

    >>> b = Binned(5, 1, most=2)
    >>> b.add_traces(np.array([[1.0], [3.0], [np.nan], [4.0], [np.nan]]))
    >>> b.k, b.traces()[:, 0].tolist()
    (3, [2.0, 4.0])
    """

    def __init__(self, n_frames: int, n_cells: int, most: int | None = None):
        most = FIGURE_FRAMES if most is None else most
        self.k = max(1, -(-n_frames // most))
        n_bins = -(-n_frames // self.k)
        self._sums = {w: np.zeros((n_bins, n_cells)) for w in ("traces", "dff")}
        self._counts = {w: np.zeros((n_bins, n_cells), np.int64) for w in ("traces", "dff")}
        self._at = {"traces": 0, "dff": 0}

    def _add(self, what: str, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=float)
        idx = (self._at[what] + np.arange(len(rows))) // self.k
        ok = np.isfinite(rows)
        np.add.at(self._sums[what], idx, np.where(ok, rows, 0.0))
        np.add.at(self._counts[what], idx, ok)
        self._at[what] += len(rows)

    def add_traces(self, rows: np.ndarray) -> None:
        """The traces of the next frames (photons, shape (m, n_cells))."""
        self._add("traces", rows)

    def add_dff(self, rows: np.ndarray) -> None:
        """The dF/F of the next frames (shape (m, n_cells))."""
        self._add("dff", rows)

    def _means(self, what: str) -> np.ndarray:
        n = self._counts[what]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, self._sums[what] / np.maximum(n, 1), np.nan)

    def traces(self) -> np.ndarray:
        """The bins' mean traces (photons), shape (n_bins, n_cells)."""
        return self._means("traces")

    def dff(self) -> np.ndarray:
        """The bins' mean dF/F, shape (n_bins, n_cells)."""
        return self._means("dff")


class _Memory:
    """A table kept in memory: what :class:`lfmloc.io.TableWriter` would write, as arrays
    (the values as the tables hold them)."""

    def __init__(self) -> None:
        self.blocks: list[np.ndarray] = []
        self.rows = 0

    def append(self, columns: dict) -> None:
        values = np.column_stack(
            [np.asarray(v, dtype=float) for k, v in columns.items() if k != "frame"]
        )
        self.blocks.append(lio.as_written(values))
        self.rows += len(values)

    def array(self, n_cells: int) -> np.ndarray:
        return np.concatenate(self.blocks) if self.blocks else np.zeros((0, n_cells))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def _write_dff(running, dtable, binned: Binned | None) -> None:
    """Append to dff.csv every row of dF/F that is ready."""
    for start, block in running.pop():
        if start != dtable.rows:  # cannot happen: RunningDff returns the frames in order
            raise RuntimeError(f"dF/F of frame {start} came when {dtable.rows} were written")
        dtable.append(trace_rows(start, block))
        if binned is not None:
            binned.add_dff(block)


def _resume_tables(
    names: dict[str, Path], cols: list[str], first: int, dff_first: int, running, binned: Binned
):
    """Resuming: traces.csv and dff.csv cut to the rows the run recorded, opened for
    appending; the kept dF/F rows and trace rows read back a block at a time (for the
    figure's bins, and to refill the baseline's window: the trace rows are pushed into
    ``running``, which computes nothing before ``dff_first`` and writes the dF/F of the
    frames from there on that the interrupted run had not written)."""
    dff_path = names["dff.csv"]
    try:
        if dff_first > 0 or dff_path.exists():
            dtable, _ = lio.TableWriter.resume(
                dff_path, cols, dff_first, sink=lambda b: binned.add_dff(b[:, 1:])
            )
        else:
            dtable = lio.TableWriter(dff_path, cols, overwrite=True)
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    done = [0]

    def replay(block: np.ndarray) -> None:
        if not np.array_equal(block[:, 0], np.arange(done[0], done[0] + len(block))):
            raise InputError(f"{names['traces.csv']} does not hold frames 0..{first - 1} in order")
        done[0] += len(block)
        binned.add_traces(block[:, 1:])
        running.push(block[:, 1:])
        _write_dff(running, dtable, binned)

    try:
        table, _ = lio.TableWriter.resume(names["traces.csv"], cols, first, sink=replay)
    except InputError as exc:
        dtable.close()
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    return table, dtable


def _table_map(path: Path, cols: list[str], n_frames: int, to: Path) -> np.ndarray:
    """Every row of traces.csv (or dff.csv, spikes.csv) but the frame column, read a block
    at a time into the memory-mapped ``.npy`` file ``to``: shape (n_frames, n_cells), for
    the spikes and the NWB file, which need all of them, in the page cache, not in the
    process's memory."""
    arr = np.lib.format.open_memmap(
        to, mode="w+", dtype=np.float64, shape=(n_frames, len(cols) - 1)
    )
    at = 0
    rows = max(16, (1 << 16) // len(cols))  # parsed as Python floats first: about 2 MB
    for block in lio.read_table_blocks(path, cols, rows):
        if at + len(block) > n_frames:
            raise LfmlocError(f"{path} holds more than the recording's {n_frames} frames")
        arr[at : at + len(block)] = block[:, 1:]
        at += len(block)
    if at != n_frames:
        raise LfmlocError(f"{path} holds {at} rows, not the recording's {n_frames} frames")
    arr.flush()
    return arr


def _whole_table_outputs(
    settings: TracesSettings,
    names,
    cols,
    n_frames,
    out,
    sidecar,
    cells,
    nwb,
    stack: str,
    overwrite: bool,
) -> None:
    """The spikes and the NWB file, which need every frame of every cell: the tables are
    read into memory-mapped files in a temporary folder in ``out`` (removed at the end),
    not into memory. The NWB file is written before the run is marked complete, so that
    a resumed run can still write it."""
    import tempfile

    from .nwb import write_nwb

    n_cells = len(cols) - 1
    with tempfile.TemporaryDirectory(dir=out, prefix=".lfmloc-traces-") as tmp:
        scratch = Path(tmp)
        traces = _table_map(names["traces.csv"], cols, n_frames, scratch / "traces.npy")
        if settings.spikes is not None:
            from .spikes import write_spikes

            spk = np.lib.format.open_memmap(
                scratch / "spikes.npy", mode="w+", dtype=np.float64, shape=(n_frames, n_cells)
            )
            sidecar["spikes"] = write_spikes(
                names["spikes.csv"],
                traces,
                settings.frame_rate_hz,
                settings.spikes,
                np.arange(n_cells),
                overwrite=True,
                out=spk,
            )
            del spk
        if nwb is not None:
            d = _table_map(names["dff.csv"], cols, n_frames, scratch / "dff.npy")
            # the spikes as spikes.csv holds them (6 digits), as the traces and dF/F are
            written = (
                None
                if settings.spikes is None
                else _table_map(names["spikes.csv"], cols, n_frames, scratch / "s.npy")
            )
            write_nwb(
                nwb,
                cells,
                traces,
                d,
                settings.frame_rate_hz,
                {"session_description": f"lfmloc traces of {stack}", **sidecar},
                spikes=written,
                overwrite=overwrite,
            )
            del d, written
        del traces  # the maps closed before their folder is removed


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
        :func:`parse_dask`'s answer.
    """

    files: dict[str, Path]
    previous: dict | None
    nwb: Path | None
    again: bool
    dask: tuple[str, int | str] | None


def check_traces_run(
    settings: TracesSettings,
    *,
    out_dir: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    dask: str | None = None,
    nwb: str | Path | None = None,
) -> TracesPlan:
    """Refuse, before any work, the outputs and options :func:`extract_traces` cannot use
    (one-line errors): existing outputs without ``overwrite``, nothing to resume, an NWB
    file that cannot be written, a dask address that is not one, dask not installed."""
    from .nwb import check_nwb_output

    if resume and overwrite:
        raise LfmlocError(
            "--resume continues the run in --out and --force starts it again; give one of the two"
        )
    if out_dir is None and (resume or dask is not None or nwb is not None):
        raise InputError("resume, dask and nwb write into out_dir: give out_dir")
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
        prev = _previous_run(out, names) if resume else None
        lio.check_outputs(names.values(), overwrite or resume)
        # a resumed run may rewrite the NWB file it was started with (written at the end)
        again = prev is not None and nwb is not None and prev.get("nwb") == str(Path(nwb).resolve())
        nwb = check_nwb_output(nwb, overwrite or again)
        if nwb is not None and nwb.resolve() in {q.resolve() for q in names.values()}:
            raise LfmlocError(
                f"--nwb {nwb} is one of the run's other outputs; give it its own name"
            )
    return TracesPlan(names, prev, nwb, again, spec)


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
    progress : bool
        Progress bars, and lines announcing one-time computations.
    log : callable, optional
        Called with each line of news (cells found, resuming, dask workers).
    warn : callable, optional
        Called with a line for each frame that failed (its row is NaN).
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
    plan = check_traces_run(
        settings, out_dir=out_dir, resume=resume, overwrite=overwrite, dask=dask, nwb=nwb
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
        _check_same_run(prev, stack, n_frames, user_settings, data, names["traces.json"])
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
        client = _connect(spec, ctx) if spec is not None else None
        if client is not None:
            log(f"dask: {dask}, {_workers(client)} worker(s) now")
            _warm_up(client)
        if prev is None:
            cells, footprints, mean, sidecar, timings = _localize_cells(
                frames, sized, grid, camera, settings, stack, data, progress, log
            )
            sidecar["nwb"] = None if nwb is None else str(nwb.resolve())
            if out is not None:
                out.mkdir(parents=True, exist_ok=True)
                lio.write_tiff(names["mean.tif"], mean.astype(np.float32), overwrite=overwrite)
        else:
            cells, mean = _resumed_cells(names, int(prev["cells"]), shape)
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
            table, dtable = _resume_tables(names, cols, first, dff_first, running, binned)
            sidecar["failed_frames"] = [f for f in sidecar["failed_frames"] if f["frame"] < first]
            sidecar.setdefault("resumed_at_frames", []).append(first)
        elif out is not None:
            table = lio.TableWriter(names["traces.csv"], cols, overwrite=True)
            dtable = lio.TableWriter(names["dff.csv"], cols, overwrite=True)
        else:
            table, dtable = _Memory(), _Memory()
        ctx.enter_context(table)
        ctx.enter_context(dtable)
        spans = tc.chunk_starts(first, n_frames, settings.chunk_frames)
        sidecar["dask"] = None if client is None else {"address": dask, "workers": _workers(client)}
        sidecar["stack_path"] = None if stack is None else str(Path(stack).resolve())
        t = time.perf_counter()
        if client is None:
            results = _serial_results(
                frames, first, settings.chunk_frames, demixer, camera, settings.solver
            )
        else:
            results = _dask_results(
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
                _write_dff(running, dtable, binned)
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
                _write_dff(running, dtable, binned)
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
        traces_figure(
            cells,
            binned.traces(),
            binned.dff(),
            settings.frame_rate_hz / binned.k,
            names["traces.png"],
            summary=mean,
            extent_um=[-half_x, half_x, half_y, -half_y],
        )
        if settings.spikes is not None or nwb is not None:
            _whole_table_outputs(
                settings, names, cols, n_frames, out, sidecar, cells, nwb, stack, overwrite or again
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
