"""``lfmloc traces``: every cell's position and activity trace from a light-field recording.

1. One pass over the recording for its mean and standard deviation over
   time; the summary image (``--summary``, default the mean: see
   :mod:`lfmloc.traces.summary` for why) is localized with the single-frame
   pipeline (dictionary, coding, continuous fit with standard errors).
2. Each cell's footprint is rendered by the forward model at its fitted
   position, a smooth background basis is added (the white image times
   bumps every ``--background-spacing-lenslets``), and every frame is
   demixed by least squares with the cells' weights >= 0 (:mod:`lfmloc.traces.demix`).
3. ΔF/F against a running low percentile (:mod:`lfmloc.traces.dff`), computed
   as the chunks finish (:class:`~lfmloc.traces.dff.RunningDff`, the whole-array
   result bit for bit) and written with a lag of half the baseline's window: the
   run holds a chunk of frames, the window's traces and the figure's bins
   (:class:`Binned`), not the recording's traces (``--spikes`` and ``--nwb``,
   which need every frame of every cell, read the tables at the end into
   memory-mapped files in a temporary folder in DIR).

Writes into DIR: ``cells.csv`` (``id``, positions, standard errors,
brightness in photons per frame), ``mean.tif`` (the recording's mean, photons
per pixel per frame: the demixer's noise weights), ``traces.csv`` (``frame``,
then ``cell_<id>`` = detected photons; rows written in frame order as chunks
of frames finish), ``dff.csv`` (same layout, written as the baseline's window
fills), ``traces.json`` (settings,
optics, grid, camera, versions, timings, failed frames, frames done) and
``traces.png``; with ``--spikes`` also ``spikes.csv`` (same layout: each
frame's inferred spike in photons, :mod:`lfmloc.traces.spikes`). A frame that
cannot be read or used (unreadable, another size, blank, saturated) gets a NaN
row and an entry in ``traces.json``; it does not stop the run.

``--dask local:N`` demixes the chunks on N worker processes of this machine,
``--dask tcp://HOST:PORT`` on the workers of a running dask scheduler (a
cluster's, e.g. dask-jobqueue's on SLURM): the demixer (footprints, background,
Gram matrix) is sent once to every worker, each task reads its own frames from
the recording's path and returns its chunk's traces. ``--resume`` continues an
interrupted run in the same DIR (the same command): the rows written are kept,
the positions and the mean come from cells.csv and mean.tif, the tables are
read back a block at a time (to refill the baseline's window and the figure's
bins), and the demixing goes on from the first frame not written.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np

from .. import __version__
from .. import io as lio
from ..errors import InputError, LfmlocError
from ..optics import Microscope
from . import _common as c

OUTPUTS = ("cells.csv", "mean.tif", "traces.csv", "dff.csv", "traces.json", "traces.png")
#: Settings in traces.json that follow from the data, not from the command line (not compared
#: by ``--resume``).
DERIVED_SETTINGS = ("summary_frames", "background_components")
#: Chunks ``--dask`` keeps submitted per worker (more are submitted as these finish).
IN_FLIGHT_PER_WORKER = 3
#: Seconds ``--dask tcp://...`` waits for the scheduler to answer.
CONNECT_TIMEOUT_S = 10.0
#: Most bins of frames the figure draws (a longer recording is drawn as means of bins; the
#: heat map is about 800 pixels wide).
FIGURE_FRAMES = 1000


def add(sub) -> None:
    from ..traces.demix import SOLVERS
    from ..traces.dff import DFF_PERCENTILE, DFF_WINDOW_S
    from ..traces.spikes import DECAY_S, decay_arg
    from ..traces.summary import SUMMARIES

    p = c.subcommand(
        sub, "traces", "every cell's position and activity trace from a recording", __doc__
    )
    p.add_argument("stack", metavar="STACK",
                   help="the recording: a TIFF stack (multi-page, ImageJ, OME-TIFF), a folder "
                        "of single-frame TIFFs, or a .npy")  # fmt: skip
    p.add_argument("--white", default=None, help="white image to calibrate the grid from")
    p.add_argument("--grid", default=None, help="grid.json (from lfmloc calibrate)")
    c.add_optics(p)
    g = p.add_argument_group("positions")
    g.add_argument("--radius-um", type=c.positive_float, default=None,
                   help="radius r* of the cells (um) in the atoms, the fit and the footprints "
                        "(default 5)")  # fmt: skip
    c.add_radius_fit(g)
    c.add_depths(g, default=None, what="of the atoms and the fit")
    g.add_argument("--summary", choices=SUMMARIES, default="mean",
                   help="the image of the recording the cells are localized on")  # fmt: skip
    g.add_argument("--threshold", type=c.fraction, default=None,
                   help="also a detection threshold relative to the strongest response, as "
                        "for lfmloc localize (default: lfmloc localize's)")
    g = p.add_argument_group("traces")
    g.add_argument("--background-spacing-lenslets", type=c.nonnegative_float, default=4.0,
                   help="lattice of the smooth background's bumps (lenslets; 0: one flat "
                        "component; 4 measured best of 2, 4, 8: lfmloc.traces.demix)")  # fmt: skip
    g.add_argument("--nonnegative-background", action="store_true",
                   help="constrain the background's weights to >= 0 too (default: only the "
                        "cells'; measured no better, and slower)")  # fmt: skip
    g.add_argument("--solver", choices=SOLVERS, default="nnls",
                   help="per-frame bounded least squares (nnls: exact; fista: projected "
                        "gradient over a chunk)")  # fmt: skip
    g.add_argument("--frame-rate-hz", type=c.positive_float, default=20.0,
                   help="frames per second (the baseline's window and the time axis)")
    g.add_argument("--baseline-window-s", type=c.positive_float, default=DFF_WINDOW_S,
                   help="window of the running baseline of dF/F (s)")  # fmt: skip
    g.add_argument("--baseline-percentile", type=c.nonnegative_float, default=DFF_PERCENTILE,
                   help="percentile of the running baseline")  # fmt: skip
    g.add_argument("--chunk-frames", type=c.positive_int, default=64,
                   help="frames demixed and written together (memory: this many frames, with "
                        "the dF/F baseline's window of traces)")
    g.add_argument("--spikes", nargs="?", const=DECAY_S, default=None, type=decay_arg,
                   metavar="DECAY_S",
                   help="also infer each cell's spikes into spikes.csv (AR(1) deconvolution, "
                        f"lfmloc.traces.spikes) with the indicator's decay time (s; default "
                        f"{DECAY_S:g}, GCaMP6f-like) or 'estimate' (from each trace)")  # fmt: skip
    c.add_camera(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--nwb", metavar="FILE", default=None,
                   help="also write the cells, traces and dF/F (and the spikes, with "
                        "--spikes) as a Neurodata Without Borders file (pip install "
                        "'lfmloc[nwb]'; layout: lfmloc.traces.nwb)")  # fmt: skip
    g = p.add_argument_group("runs")
    g.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="demix the chunks with dask.distributed: local:N (N worker processes "
                        "here, one thread each) or tcp://HOST:PORT (a running scheduler whose "
                        "workers see STACK at the same path); pip install 'lfmloc[dask]'")
    g.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in --out: the same command, the rows "
                        "already written kept, no new localization")  # fmt: skip
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def localize_settings(args: argparse.Namespace):
    """The localization's :class:`~lfmloc.localize.Settings`: ``lfmloc localize``'s defaults
    (read from its own parser, so that a flag added there needs nothing here) with this
    command's ``--radius-um``, ``--depths-um`` and ``--threshold``."""
    from . import localize as localize_cli

    parser = argparse.ArgumentParser(add_help=False)
    localize_cli.add(parser.add_subparsers())
    ns = parser.parse_args(["localize", "RAW.tif", "--out", "cells.csv"])
    ns.radius_um, ns.depths = args.radius_um, args.depths
    ns.radius_range_rel, ns.fixed_radius = args.radius_range_rel, args.fixed_radius
    if args.threshold is not None:
        ns.threshold = args.threshold
    return localize_cli.settings_from(ns)


def _versions() -> dict:
    import scipy
    import tifffile

    return {"lfmloc": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "tifffile": tifffile.__version__, "python": platform.python_version()}  # fmt: skip


def run_settings(args: argparse.Namespace, settings) -> dict:
    """The settings of a run as given on the command line (traces.json's ``settings``
    without :data:`DERIVED_SETTINGS`): what ``--resume`` requires to be the same."""
    return {
        "localize": settings.to_dict(),
        "summary": args.summary,
        "background_spacing_lenslets": args.background_spacing_lenslets,
        "solver": args.solver,
        "nonnegative_background": args.nonnegative_background,
        "frame_rate_hz": args.frame_rate_hz,
        "baseline_window_s": args.baseline_window_s,
        "baseline_percentile": args.baseline_percentile,
        "chunk_frames": args.chunk_frames,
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
            raise LfmlocError(f"--dask {address}: N of local:N must be a whole number of worker "
                              "processes >= 1, e.g. local:4")  # fmt: skip
        spec: tuple[str, int | str] = ("local", n)
    elif re.fullmatch(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):\d{1,5}", address):
        spec = ("scheduler", address)
    else:
        raise LfmlocError(f"--dask {address!r}: give local:N (N worker processes on this "
                          "machine) or tcp://HOST:PORT (a running dask scheduler)")  # fmt: skip
    return spec


def require_distributed() -> None:
    """A one-line :class:`LfmlocError` when dask.distributed cannot be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise LfmlocError("--dask needs dask.distributed, which is not installed; "
                          "pip install 'lfmloc[dask]'") from None  # fmt: skip


def _connect(spec: tuple[str, int | str], stack: contextlib.ExitStack):
    """A dask client (and, for ``local:N``, its cluster), closed by ``stack``."""
    from distributed import Client, LocalCluster

    kind, value = spec
    if kind == "local":
        try:
            cluster = LocalCluster(n_workers=int(value), threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)  # fmt: skip
        except Exception as exc:
            raise LfmlocError(f"--dask local:{value}: could not start the local dask workers "
                              f"({lio._short(exc)})") from None  # fmt: skip
        stack.callback(cluster.close)
        client = Client(cluster)
    else:
        try:
            client = Client(value, timeout=CONNECT_TIMEOUT_S)
        except Exception as exc:  # distributed raises OSError, TimeoutError, ValueError ...
            raise LfmlocError(
                f"--dask {value}: no dask scheduler answered within {CONNECT_TIMEOUT_S:g} s "
                f"({lio._short(exc)}); start one (dask scheduler, or a dask-jobqueue cluster) "
                "and give its address"
            ) from None
    stack.callback(client.close)
    return client


def _warm_up(client) -> None:
    """Each worker there now imports what the tasks need while this process localizes."""
    from distributed import fire_and_forget

    from ..traces.chunks import warm_up

    for w in client.scheduler_info().get("workers", {}):
        fire_and_forget(client.submit(warm_up, workers=[w], pure=False))


def _workers(client) -> int:
    return len(client.scheduler_info().get("workers", {}))


def _dask_results(client, path: str, spans, demixer, camera, solver: str, log):
    """Every chunk demixed by a task on the cluster, yielded as the tasks finish (any
    order), :data:`IN_FLIGHT_PER_WORKER` chunks per worker submitted at a time. The
    demixer goes to every worker once; each task reads its own frames."""
    from distributed import as_completed

    if _workers(client) == 0:
        log("waiting for the first dask worker to join the scheduler")
        client.wait_for_workers(1)
    from ..traces import chunks as tc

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
            f = client.submit(tc.demix_chunk_from_path, path, *se, dm, camera, solver,
                              pure=False)  # fmt: skip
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
                f"a dask worker died demixing frames {s}..{e - 1} ({lio._short(exc)}); the rows "
                "written are kept: give the workers more memory (or fewer --chunk-frames) and "
                "run the same command with --resume"
            ) from None
        fut.release()
        top_up()
        yield res


def _serial_results(frames: lio.FrameSource, first: int, size: int, demixer, camera, solver):
    """Every chunk from frame ``first`` demixed here, in order."""
    from ..traces import chunks as tc

    for idx, block in frames.chunks(size, start=first):
        yield tc.demix_chunk(block, idx.start, demixer, camera, solver)


# ----------------------------------------------------------------------------- --resume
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
        raise LfmlocError(f"--resume: nothing to resume in {out} (no traces.json); run without "
                          "--resume")  # fmt: skip
    try:
        prev = lio.read_json(side)
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    if not isinstance(prev, dict) or prev.get("command") != "traces" or "settings" not in prev:
        raise LfmlocError(f"--resume: {side} is not the sidecar of an lfmloc traces run; "
                          "run without --resume")  # fmt: skip
    if prev.get("complete"):
        raise LfmlocError(f"--resume: the run in {out} is complete ({prev.get('frames')} "
                          "frames); nothing to resume (--force runs it again)")  # fmt: skip
    if "frames_done" not in prev:
        raise LfmlocError(f"--resume: {side} does not record the frames done; run again with "
                          "--force")  # fmt: skip
    return prev


def _check_same_run(prev: dict, args, n_frames: int, now_settings: dict, now_data: dict,
                    side: Path) -> None:  # fmt: skip
    was_path = prev.get("stack_path") or str(Path(prev.get("stack", "")).resolve())
    if was_path != str(Path(args.stack).resolve()):
        raise LfmlocError(f"--resume: the run in {side.parent} was of {prev.get('stack')}, not "
                          f"{args.stack}; give the same recording or another --out")  # fmt: skip
    if prev.get("frames") != n_frames:
        raise LfmlocError(f"--resume: {args.stack} holds {n_frames} frames now, "
                          f"{prev.get('frames')} when the run in {side.parent} started; the "
                          "recording changed: run again with --force")  # fmt: skip
    was = {"settings": {k: v for k, v in prev["settings"].items() if k not in DERIVED_SETTINGS},
           **{k: prev.get(k) for k in ("grid", "optics", "camera")}}  # fmt: skip
    try:  # optics recorded before a field existed take its default, as their TOML would
        was["optics"] = Microscope.from_dict(was["optics"]).to_dict()
    except (LfmlocError, TypeError, KeyError):
        pass  # compared as recorded
    diff = _differences(was, _plain({"settings": now_settings,
                                     **{k: now_data[k] for k in ("grid", "optics", "camera")}}))
    if diff:
        more = f" (and {len(diff) - 2} more)" if len(diff) > 2 else ""
        raise LfmlocError(f"--resume: the run in {side.parent} had other settings: "
                          f"{'; '.join(diff[:2])}{more}; resume with the same command, or run "
                          "again with --force")  # fmt: skip


def _resumed_cells(names: dict[str, Path], n_cells: int, shape) -> tuple[dict, np.ndarray]:
    need = ("id", "x_um", "y_um", "z_um", "model_radius_um")
    try:
        cells = lio.read_table(names["cells.csv"], required=need)
        mean, _ = lio.read_image(names["mean.tif"])
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    if len(cells["id"]) != n_cells or not np.array_equal(cells["id"], np.arange(n_cells)):
        raise LfmlocError(f"--resume: {names['cells.csv']} does not hold the {n_cells} cells "
                          "traces.json records; run again with --force")  # fmt: skip
    if mean.shape != tuple(shape):
        raise LfmlocError(f"--resume: {names['mean.tif']} is {mean.shape[0]} x {mean.shape[1]} "
                          f"px, not the recording's {shape[0]} x {shape[1]}; run again with "
                          "--force")  # fmt: skip
    return cells, mean


# ----------------------------------------------------------------------------- the command
def _footprints(sized, grid, cells: dict, progress: bool) -> list:
    """Each cell's cropped footprint at its position and radius as cells.csv holds them."""
    from ..forward.simulate import Scene, cell_footprints
    from ..traces.demix import crop_footprint

    index = range(len(cells["x_um"]))
    if progress:
        from tqdm import tqdm

        index = tqdm(index, desc="footprints", unit="cell")
    out = []
    for i in index:
        one = Scene([cells["x_um"][i]], [cells["y_um"][i]], [cells["z_um"][i]],
                    [cells["model_radius_um"][i]], [1.0])  # fmt: skip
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


def _rows(start: int, values: np.ndarray) -> dict[str, np.ndarray]:
    """traces.csv's (or dff.csv's) columns for the frames from ``start``."""
    rows = {"frame": np.arange(start, start + len(values))}
    rows.update({f"cell_{i}": values[:, i] for i in range(values.shape[1])})
    return rows


def _write_dff(running, dtable, binned: Binned) -> None:
    """Append to dff.csv every row of dF/F that is ready."""
    for start, block in running.pop():
        if start != dtable.rows:  # cannot happen: RunningDff returns the frames in order
            raise RuntimeError(f"dF/F of frame {start} came when {dtable.rows} were written")
        dtable.append(_rows(start, block))
        binned.add_dff(block)


def _resume_tables(names: dict[str, Path], cols: list[str], first: int, dff_first: int,
                   running, binned: Binned):  # fmt: skip
    """``--resume``: traces.csv and dff.csv cut to the rows the run recorded, opened for
    appending; the kept dF/F rows and trace rows read back a block at a time (for the
    figure's bins, and to refill the baseline's window: the trace rows are pushed into
    ``running``, which computes nothing before ``dff_first`` and writes the dF/F of the
    frames from there on that the interrupted run had not written)."""
    dff_path = names["dff.csv"]
    try:
        if dff_first > 0 or dff_path.exists():
            dtable, _ = lio.TableWriter.resume(dff_path, cols, dff_first,
                                               sink=lambda b: binned.add_dff(b[:, 1:]))
        else:
            dtable = lio.TableWriter(dff_path, cols, overwrite=True)
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    done = [0]

    def replay(block: np.ndarray) -> None:
        if not np.array_equal(block[:, 0], np.arange(done[0], done[0] + len(block))):
            raise InputError(f"{names['traces.csv']} does not hold frames 0..{first - 1} "
                             "in order")  # fmt: skip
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


def _whole_table_outputs(args, names, cols, n_frames, out, sidecar, cells, nwb,
                         again) -> None:  # fmt: skip
    """``--spikes`` and ``--nwb``, which need every frame of every cell: the tables are
    read into memory-mapped files in a temporary folder in ``out`` (removed at the end),
    not into memory. The NWB file is written before the run is marked complete, so that
    ``--resume`` can still write it."""
    import tempfile

    from ..traces.nwb import write_nwb

    n_cells = len(cols) - 1
    with tempfile.TemporaryDirectory(dir=out, prefix=".lfmloc-traces-") as tmp:
        scratch = Path(tmp)
        traces = _table_map(names["traces.csv"], cols, n_frames, scratch / "traces.npy")
        if args.spikes is not None:
            from ..traces.spikes import write_spikes

            spk = np.lib.format.open_memmap(scratch / "spikes.npy", mode="w+",
                                            dtype=np.float64, shape=(n_frames, n_cells))
            sidecar["spikes"] = write_spikes(names["spikes.csv"], traces, args.frame_rate_hz,
                                             args.spikes, np.arange(n_cells), overwrite=True,
                                             out=spk)  # fmt: skip
            del spk
        if nwb is not None:
            d = _table_map(names["dff.csv"], cols, n_frames, scratch / "dff.npy")
            # the spikes as spikes.csv holds them (6 digits), as the traces and dF/F are
            written = (None if args.spikes is None
                       else _table_map(names["spikes.csv"], cols, n_frames, scratch / "s.npy"))
            write_nwb(nwb, cells, traces, d, args.frame_rate_hz, {
                "session_description": f"lfmloc traces of {args.stack}", **sidecar},
                spikes=written, overwrite=args.force or again)  # fmt: skip
            del d, written
        del traces  # the maps closed before their folder is removed


def _table_map(path: Path, cols: list[str], n_frames: int, to: Path) -> np.ndarray:
    """Every row of traces.csv (or dff.csv, spikes.csv) but the frame column, read a block
    at a time into the memory-mapped ``.npy`` file ``to``: shape (n_frames, n_cells), for
    ``--spikes`` and ``--nwb``, which need all of them, in the page cache, not in the
    process's memory."""
    arr = np.lib.format.open_memmap(to, mode="w+", dtype=np.float64,
                                    shape=(n_frames, len(cols) - 1))  # fmt: skip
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


def run(args: argparse.Namespace) -> int:
    from ..forward.simulate import white_image
    from ..traces.demix import Demixer
    from ..traces.nwb import check_nwb_output

    t_start = time.perf_counter()
    # ---- everything is checked before the work starts
    if args.resume and args.force:
        raise LfmlocError("--resume continues the run in --out and --force starts it again; "
                          "give one of the two")  # fmt: skip
    spec = parse_dask(args.dask) if args.dask is not None else None
    if spec is not None:
        require_distributed()
    scope = c.load_optics(args)
    if args.radius_um is None:
        args.radius_um = 5.0
    settings = localize_settings(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise LfmlocError(f"--out {out} is a file; give a directory for the outputs")
    names = {n: out / n for n in OUTPUTS + ("spikes.csv",) * (args.spikes is not None)}
    prev = _previous_run(out, names) if args.resume else None
    lio.check_outputs(names.values(), args.force or args.resume)
    # a resumed run may rewrite the NWB file it was started with (it is written at the end)
    again = prev is not None and args.nwb is not None and prev.get("nwb") == str(
        Path(args.nwb).resolve())  # fmt: skip
    nwb = check_nwb_output(args.nwb, args.force or again)
    if nwb is not None and nwb.resolve() in {q.resolve() for q in names.values()}:
        raise LfmlocError(f"--nwb {nwb} is one of the run's other outputs; give it its own name")
    if args.baseline_percentile > 100:
        raise LfmlocError(f"--baseline-percentile {args.baseline_percentile:g}: at most 100")
    opened = c.open_data(args, args.stack, scope, settings)
    frames, sized, grid, camera = opened.frames, opened.optics, opened.grid, opened.camera
    camera_source = opened.camera_source
    shape = tuple(frames.info.shape)
    n_frames = len(frames)
    data = opened.record()
    user_settings = run_settings(args, settings)
    if prev is not None:
        _check_same_run(prev, args, n_frames, user_settings, data, names["traces.json"])
    print(c.optics_line(args, scope))
    for line in c.camera_lines(camera, camera_source):
        print(line)
    print(f"recording: {args.stack}, {n_frames} frames of {shape[0]} x {shape[1]} px")
    progress = not args.quiet
    log = (lambda *a: None) if args.quiet else print
    with contextlib.ExitStack() as stack:
        stack.callback(frames.close)
        client = _connect(spec, stack) if spec is not None else None
        if client is not None:
            print(f"dask: {args.dask}, {_workers(client)} worker(s) now")
            _warm_up(client)
        if prev is None:
            cells, mean, sidecar, timings = _localize_cells(
                args, frames, sized, grid, camera, settings, names, data, user_settings,
                progress)  # fmt: skip
            sidecar["nwb"] = None if nwb is None else str(nwb.resolve())
        else:
            cells, mean = _resumed_cells(names, int(prev["cells"]), shape)
            sidecar, timings = prev, {}
            print(f"resuming {out} at frame {prev['frames_done']} of {n_frames} "
                  f"({prev['cells']} cells from {names['cells.csv']})")  # fmt: skip
        n_cells = len(cells["id"])
        # ---- 2. footprints, background, the demixer
        t = time.perf_counter()
        footprints = cells.pop("_footprints", None)
        if footprints is None:
            footprints = _footprints(sized, grid, cells, progress)
        white = white_image(sized, grid, None, sensor_shape_px=shape, vignetting=0.0)
        weights = 1.0 / (np.clip(mean, 0.0, None) + max(camera.read_variance_photons, 1.0))
        spacing_px = args.background_spacing_lenslets * float(np.mean(grid.pitch_px))
        demixer = Demixer(footprints, white, weights, spacing_px,
                          nonnegative_background=args.nonnegative_background)  # fmt: skip
        timings["footprints_s"] = timings.get("footprints_s", 0.0) + time.perf_counter() - t
        if prev is None:
            cells["on_sensor"] = np.array([f.photons for f in footprints])
            lio.write_table(names["cells.csv"], cells, overwrite=args.force)
            sidecar["settings"]["background_components"] = demixer.n_background
            lio.write_json(names["traces.json"], sidecar, overwrite=args.force)

        # ---- the traces and their dF/F, written in frame order as chunks finish: memory is
        # a chunk, the baseline's window and the figure's bins, not the recording
        from ..traces.dff import RunningDff

        cols = ["frame"] + [f"cell_{i}" for i in range(n_cells)]
        first = int(sidecar["frames_done"])
        dff_first = min(int(sidecar.get("dff_frames_done") or 0), first)
        running = RunningDff(n_frames, n_cells, args.frame_rate_hz,
                             window_s=args.baseline_window_s,
                             percentile=args.baseline_percentile, skip=dff_first)  # fmt: skip
        binned = Binned(n_frames, n_cells)
        if prev is not None and (first > 0 or names["traces.csv"].exists()):
            table, dtable = _resume_tables(names, cols, first, dff_first, running, binned)
            sidecar["failed_frames"] = [f for f in sidecar["failed_frames"]
                                        if f["frame"] < first]  # fmt: skip
            sidecar.setdefault("resumed_at_frames", []).append(first)
        else:
            table = lio.TableWriter(names["traces.csv"], cols, overwrite=True)
            dtable = lio.TableWriter(names["dff.csv"], cols, overwrite=True)
        stack.enter_context(table)
        stack.enter_context(dtable)
        from ..traces import chunks as tc

        spans = tc.chunk_starts(first, n_frames, args.chunk_frames)
        sidecar["dask"] = None if client is None else {"address": args.dask,
                                                       "workers": _workers(client)}
        sidecar["stack_path"] = str(Path(args.stack).resolve())
        t = time.perf_counter()
        if client is None:
            results = _serial_results(frames, first, args.chunk_frames, demixer, camera,
                                      args.solver)  # fmt: skip
        else:
            results = _dask_results(client, str(Path(args.stack).resolve()), spans, demixer,
                                    camera, args.solver, log)  # fmt: skip
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(spans), desc="traces", unit="chunk")
        t_solve = 0.0
        sidecar["nnls_active_set_frames"] = sidecar.get("nnls_active_set_frames") or 0
        try:
            for r in tc.in_order(results, first):
                for f in r.failed:
                    c.warn(f"frame {f['frame']}: {f['error']}; its row is NaN")
                written = lio.as_written(r.traces)  # dF/F from the values as traces.csv holds
                table.append(_rows(r.start, written))
                binned.add_traces(written)
                running.push(written)
                _write_dff(running, dtable, binned)
                sidecar["failed_frames"] += r.failed
                sidecar["nnls_active_set_frames"] += r.bounded_frames
                sidecar["frames_done"] = r.stop
                sidecar["dff_frames_done"] = running.ready
                lio.write_json(names["traces.json"], sidecar, overwrite=True)
                t_solve += r.solve_s
                if bar is not None:
                    bar.update()
            running.finish()
            _write_dff(running, dtable, binned)
            sidecar["dff_frames_done"] = running.ready
            timings["traces_s"] = time.perf_counter() - t  # not the cluster's closing
        except KeyboardInterrupt:
            print(f"lfmloc: {sidecar['frames_done']} frames are written in "
                  f"{names['traces.csv']}; the same command with --resume continues",
                  file=sys.stderr)  # fmt: skip
            raise
        finally:
            if bar is not None:
                bar.close()
    timings["demix_s"] = t_solve
    new = n_frames - first
    done = new - sum(1 for f in sidecar["failed_frames"] if f["frame"] >= first)
    timings["demix_frames_per_s"] = done / t_solve if t_solve > 0 else None
    timings["traces_frames_per_s"] = new / timings["traces_s"] if timings["traces_s"] > 0 else None
    if args.solver != "nnls":
        sidecar["nnls_active_set_frames"] = None

    # ---- 3. spikes, the figure, the NWB file, the sidecar
    from ..figures import traces_figure

    half_x = shape[1] * sized.pixel_size_specimen_um / 2
    half_y = shape[0] * sized.pixel_size_specimen_um / 2
    traces_figure(cells, binned.traces(), binned.dff(), args.frame_rate_hz / binned.k,
                  names["traces.png"], summary=mean,
                  extent_um=[-half_x, half_x, half_y, -half_y])  # fmt: skip
    if args.spikes is not None or nwb is not None:
        _whole_table_outputs(args, names, cols, n_frames, out, sidecar, cells, nwb, again)
    timings["total_s"] = time.perf_counter() - t_start
    sidecar.update(complete=True)
    lio.write_json(names["traces.json"], {**sidecar, "timings": {
        k: (round(v, 3) if isinstance(v, float) else v) for k, v in timings.items()}},
        overwrite=True)  # fmt: skip
    failed = len(sidecar["failed_frames"])
    rate = timings["demix_frames_per_s"]
    where = ""
    if client is not None:
        where = (f" per worker, {timings['traces_frames_per_s']:.0f} frames/s on "
                 f"{sidecar['dask']['workers']} dask worker(s)")  # fmt: skip
    print(
        f"traces of {n_cells} cells over {n_frames} frames"
        + (f" ({failed} failed, NaN rows, listed in traces.json)" if failed else "")
        + (f", resumed at frame {first}" if prev is not None else "")
        + f" in {timings['total_s']:.1f} s"
        + (f" (demixing {rate:.0f} frames/s{where})" if rate else "")
    )
    for k in names:
        print(f"wrote {names[k]}")
    if nwb is not None:
        print(f"wrote {nwb}")
    return 0


def _localize_cells(args, frames, sized, grid, camera, settings, names, data, user_settings,
                    progress):  # fmt: skip
    """Steps 1 and 2 of a new run: the summary, the cells' positions, their footprints;
    writes mean.tif and a first traces.json (``complete: false``). Returns ``(cells,
    mean, sidecar, timings)``; ``cells["_footprints"]`` holds the footprints, rendered at
    the positions as cells.csv will hold them (so that ``--resume`` renders the same)."""
    from ..localize import localize, prepare
    from ..traces.summary import summarize, summary_frame

    timings: dict[str, float] = {}
    t = time.perf_counter()
    summ = summarize(frames, camera, progress=progress)
    timings["summary_s"] = time.perf_counter() - t
    t = time.perf_counter()
    models = prepare(sized, settings, progress=progress, log=None if args.quiet else print)
    timings["models_s"] = time.perf_counter() - t
    t = time.perf_counter()
    frame, sum_camera = summary_frame(summ, args.summary, camera)
    try:
        loc = localize(frame, models, grid, sum_camera, progress=progress)
    except InputError as exc:
        raise LfmlocError(f"the {args.summary} image of the recording: {exc}") from None
    timings["localize_s"] = time.perf_counter() - t
    n_cells = len(loc)
    if n_cells == 0:
        raise LfmlocError(
            f"no cells found in the {args.summary} image of the recording; check the grid, "
            "the camera and the depth range"
        )
    n = summ.n_frames
    print(f"{n_cells} cells in the {args.summary} image of {n} frames "
          f"({timings['localize_s']:.1f} s)")  # fmt: skip
    radius = loc.model_radius_um if loc.model_radius_um is not None else np.full(
        n_cells, settings.radius_um)  # fmt: skip
    cells = {
        "id": np.arange(n_cells), "x_um": loc.x_um, "y_um": loc.y_um, "z_um": loc.z_um,
        "x_sig_um": loc.x_sig_um, "y_sig_um": loc.y_sig_um, "z_sig_um": loc.z_sig_um,
        "brightness": loc.brightness / n, "brightness_sig": loc.brightness_sig / n,
        "score": loc.score, "explained": loc.explained, "model_radius_um": radius,
    }  # fmt: skip
    # the footprints are rendered where cells.csv says the cells are (6 digits, 1e-4 um at
    # 100 um, far below the fit's errors): a resumed run renders the very same ones
    cells = {k: (lio.as_written(v) if np.issubdtype(np.asarray(v).dtype, np.floating) else v)
             for k, v in cells.items()}  # fmt: skip
    # the mean is kept as float32 (mean.tif), and the weights are made from that in every
    # run, so that a resumed one weighs the pixels exactly as the interrupted one did
    mean = summ.mean.astype(np.float32).astype(np.float64)
    out = names["cells.csv"].parent
    out.mkdir(parents=True, exist_ok=True)
    lio.write_tiff(names["mean.tif"], mean.astype(np.float32), overwrite=args.force)
    sidecar = {
        "lfmloc_version": __version__,
        "versions": _versions(),
        "command": "traces",
        "stack": str(args.stack),
        "stack_path": str(Path(args.stack).resolve()),
        "frames": len(frames),
        "complete": False,
        "frames_done": 0,
        "failed_frames": [],
        **data,
        "settings": {**user_settings, "summary_frames": n, "background_components": None},
        "dictionary": models.summary(),
        "summary_correlation": loc.correlation,
        "cells": n_cells,
    }
    t = time.perf_counter()
    cells["_footprints"] = _footprints(sized, grid, cells, progress)
    timings["footprints_s"] = time.perf_counter() - t
    return cells, mean, sidecar, timings
