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
   (:class:`~lfmloc.traces.outputs.Binned`), not the recording's traces (``--spikes`` and ``--nwb``,
   which need every frame of every cell, read the tables at the end into
   memory-mapped files in a temporary folder in DIR).

Writes into DIR: ``cells.csv`` (``id``, positions, standard errors,
brightness in photons per frame, ``on_sensor``: the fraction of the cell's light
on the sensor, ``edge``: 1 for a cell less than half on the sensor, or less than
three quarters with its radius at a bound of its range, whose trace cannot be
demixed reliably: :mod:`lfmloc.traces.edge`; such cells stay in the tables and
are left out of ``traces.png``), ``mean.tif`` (the recording's mean, photons
per pixel per frame: the demixer's noise weights), ``traces.csv`` (``frame``,
then ``cell_<id>`` = detected photons; rows written in frame order as chunks
of frames finish), ``dff.csv`` (same layout, written as the baseline's window
fills), ``traces.json`` (settings,
optics, grid, camera, versions, timings, failed frames, frames done) and
``traces.png``; with ``--spikes`` also ``spikes.csv`` (same layout: each
frame's inferred spike in photons, :mod:`lfmloc.traces.spikes`). A frame that
cannot be read or used (unreadable, another size, blank, saturated) gets a NaN
row and an entry in ``traces.json``; it does not stop the run.
With ``--nwb FILE`` the cells, traces and dF/F (and spikes) also go into a
Neurodata Without Borders file, its session described by ``--nwb-metadata``
(a JSON or YAML file: :func:`lfmloc.traces.nwb.read_session_metadata`). No
output may be one of the inputs (the recording, ``--white``, ``--grid``,
``--optics``, ``--dark``, ``--nwb-metadata``), ``--force`` or not. A recording
shorter than ``--baseline-window-s`` gets a warning: its baseline is then one
percentile of the whole recording.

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
import sys

from ..errors import LfmlocError
from ..traces.run import TracesInterrupted
from . import _common as c


def add(sub) -> None:
    from ..traces.demix import SOLVERS
    from ..traces.run import TracesSettings
    from ..traces.spikes import DECAY_S
    from ..traces.summary import SUMMARIES

    d = TracesSettings()

    p = c.subcommand(
        sub, "traces", "every cell's position and activity trace from a recording", __doc__
    )
    p.add_argument(
        "stack",
        metavar="STACK",
        help="the recording: a TIFF stack (multi-page, ImageJ, OME-TIFF), a folder "
        "of single-frame TIFFs, a .npy, or an OME-Zarr image (.ome.zarr)",
    )
    p.add_argument("--white", default=None, help="white image to calibrate the grid from")
    p.add_argument("--grid", default=None, help="grid.json (from lfmloc calibrate)")
    c.add_optics(p)
    p.add_argument(
        "--fixed-optics",
        action="store_true",
        help="with --white: keep the optics as given (default: the white image's micro-images "
        "fix the lenslet focal length, or the NA where the optics pin it)",
    )
    g = p.add_argument_group("positions")
    g.add_argument(
        "--radius-um",
        type=c.positive_float,
        default=None,
        help="radius r* of the cells (um) in the atoms, the fit and the footprints "
        f"(default {d.localize.radius_um:g})",
    )
    c.add_radius_fit(g)
    c.add_depths(g, default=None, what="of the atoms and the fit")
    g.add_argument(
        "--summary",
        choices=SUMMARIES,
        default=d.summary,
        help="the image of the recording the cells are localized on",
    )
    g.add_argument(
        "--threshold",
        type=c.fraction,
        default=None,
        help="also a detection threshold relative to the strongest response, as "
        "for lfmloc localize (default: lfmloc localize's)",
    )
    g = p.add_argument_group("traces")
    g.add_argument(
        "--background-spacing-lenslets",
        type=c.nonnegative_float,
        default=d.background_spacing_lenslets,
        help="lattice of the smooth background's bumps (lenslets; 0: one flat "
        "component; 4 measured best of 2, 4, 8: lfmloc.traces.demix)",
    )
    g.add_argument(
        "--nonnegative-background",
        action="store_true",
        help="constrain the background's weights to >= 0 too (default: only the "
        "cells'; measured no better, and slower)",
    )
    g.add_argument(
        "--solver",
        choices=SOLVERS,
        default=d.solver,
        help="per-frame bounded least squares (nnls: exact; fista: projected "
        "gradient over a chunk)",
    )
    g.add_argument(
        "--frame-rate-hz",
        type=c.positive_float,
        default=d.frame_rate_hz,
        help="frames per second (the baseline's window and the time axis)",
    )
    g.add_argument(
        "--baseline-window-s",
        type=c.positive_float,
        default=d.baseline_window_s,
        help="window of the running baseline of dF/F (s)",
    )
    g.add_argument(
        "--baseline-percentile",
        type=c.nonnegative_float,
        default=d.baseline_percentile,
        help="percentile of the running baseline",
    )
    g.add_argument(
        "--chunk-frames",
        type=c.positive_int,
        default=d.chunk_frames,
        help="frames demixed and written together (memory: this many frames, with "
        "the dF/F baseline's window of traces)",
    )
    g.add_argument(
        "--spikes",
        nargs="?",
        const=DECAY_S,
        default=None,
        type=c.decay_time,
        metavar="DECAY_S",
        help="also infer each cell's spikes into spikes.csv (AR(1) deconvolution, "
        f"lfmloc.traces.spikes) with the indicator's decay time (s; default "
        f"{DECAY_S:g}, GCaMP6f-like) or 'estimate' (from each trace)",
    )
    c.add_camera(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--nwb",
        metavar="FILE",
        default=None,
        help="also write the cells, traces and dF/F (and the spikes, with "
        "--spikes) as a Neurodata Without Borders file (pip install "
        "'lfmloc[nwb]'; layout: lfmloc.traces.nwb)",
    )
    p.add_argument(
        "--nwb-metadata",
        metavar="FILE",
        default=None,
        help="the session's metadata for --nwb (JSON or YAML: session_description, "
        "experimenter, institution, lab, keywords, subject: {subject_id, species, sex, age})",
    )
    g = p.add_argument_group("runs")
    g.add_argument(
        "--dask",
        metavar="ADDRESS",
        default=None,
        help="demix the chunks with dask.distributed: local:N (N worker processes "
        "here, one thread each) or tcp://HOST:PORT (a running scheduler whose "
        "workers see STACK at the same path); pip install 'lfmloc[dask]'",
    )
    g.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run in --out: the same command, the rows "
        "already written kept, no new localization",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def traces_settings(args: argparse.Namespace):
    """The run's :class:`~lfmloc.traces.run.TracesSettings`: the localization's settings are
    ``lfmloc localize``'s defaults with this command's ``--radius-um``, ``--depths-um``, radius
    flags and ``--threshold``."""
    from ..localize.settings import settings_from_options
    from ..traces.run import TracesSettings

    if args.depths is not None:
        c.check_depth_grid(args.depths)
    changes = c.radius_fit_changes(args)
    fixed = "radius_range_rel" in changes and changes.pop("radius_range_rel") is None
    loc = settings_from_options(
        radius_um=args.radius_um,
        depths_um=args.depths,
        fixed_radius=fixed,
        threshold=args.threshold,
        **changes,
    )
    if args.baseline_percentile > 100:
        raise LfmlocError(f"--baseline-percentile {args.baseline_percentile:g}: at most 100")
    return TracesSettings(
        localize=loc,
        summary=args.summary,
        background_spacing_lenslets=args.background_spacing_lenslets,
        solver=args.solver,
        nonnegative_background=args.nonnegative_background,
        frame_rate_hz=args.frame_rate_hz,
        baseline_window_s=args.baseline_window_s,
        baseline_percentile=args.baseline_percentile,
        chunk_frames=args.chunk_frames,
        spikes=args.spikes,
    )


def run(args: argparse.Namespace) -> int:
    from ..traces.run import check_traces_run, extract_traces

    # ---- everything is checked before the work starts
    settings = traces_settings(args)
    where = dict(
        out_dir=args.out,
        resume=args.resume,
        overwrite=args.force,
        dask=args.dask,
        nwb=args.nwb,
        nwb_session=args.nwb_metadata,
        inputs=[args.stack, args.white, args.grid, args.optics, args.dark],
    )
    check_traces_run(settings, **where)
    scope = c.load_optics(args)
    opened = c.open_data(args, args.stack, scope, settings.localize)

    def ready(plan: dict) -> None:
        print(c.optics_line(args, scope))
        if opened.effective is not None:
            print(opened.effective.summary)
        c.say(c.camera_lines(opened.camera, opened.camera_source))
        shape = plan["shape"]
        print(f"recording: {args.stack}, {plan['frames']} frames of {shape[0]} x {shape[1]} px")

    try:
        res = extract_traces(
            opened,
            settings,
            progress=not args.quiet,
            log=print,
            warn=c.warn,
            on_ready=ready,
            **where,
        )
    except TracesInterrupted as stop:
        print(
            f"lfmloc: {stop.frames_done} frames are written in {stop.traces_path}; the same "
            "command with --resume continues",
            file=sys.stderr,
        )
        raise
    side = res.sidecar
    timings = side["timings"]
    n_frames, failed = side["frames"], len(res.failed_frames)
    resumed = side.get("resumed_at_frames") if args.resume else None
    rate = timings["demix_frames_per_s"]
    on = ""
    if side["dask"] is not None:
        on = (
            f" per worker, {timings['traces_frames_per_s']:.0f} frames/s on "
            f"{side['dask']['workers']} dask worker(s)"
        )
    print(
        f"traces of {res.n_cells} cells over {n_frames} frames"
        + (f" ({failed} failed, NaN rows, listed in traces.json)" if failed else "")
        + (f", resumed at frame {resumed[-1]}" if resumed else "")
        + f" in {timings['total_s']:.1f} s"
        + (f" (demixing {rate:.0f} frames/s{on})" if rate else "")
    )
    for path in res.files.values():
        print(f"wrote {path}")
    return 0
