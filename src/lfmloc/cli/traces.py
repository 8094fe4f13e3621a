"""``lfmloc traces``: every cell's position and activity trace from a light-field recording.

1. One pass over the recording for its mean and standard deviation over
   time; the summary image (``--summary``, default the mean: see
   :mod:`lfmloc.traces.summary` for why) is localized with the single-frame
   pipeline (dictionary, coding, continuous fit with standard errors).
2. Each cell's footprint is rendered by the forward model at its fitted
   position, a smooth background basis is added (the white image times
   bumps every ``--background-spacing-lenslets``), and every frame is
   demixed by least squares with the cells' weights >= 0 (:mod:`lfmloc.traces.demix`).
3. ΔF/F against a running low percentile (:mod:`lfmloc.traces.dff`).

Writes into DIR: ``cells.csv`` (``id``, positions, standard errors,
brightness in photons per frame), ``traces.csv`` (``frame``, then
``cell_<id>`` = detected photons; rows written as chunks of frames finish),
``dff.csv`` (same layout), ``traces.json`` (settings, optics, grid, camera,
versions, timings, failed frames) and ``traces.png``. A frame that cannot be
read or used (unreadable, another size, blank, saturated) gets a NaN row and
an entry in ``traces.json``; it does not stop the run.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from .. import __version__
from .. import io as lio
from ..errors import InputError, LfmlocError
from . import _common as c

OUTPUTS = ("cells.csv", "traces.csv", "dff.csv", "traces.json", "traces.png")


def add(sub) -> None:
    from ..traces.demix import SOLVERS
    from ..traces.dff import DFF_PERCENTILE, DFF_WINDOW_S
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
                   help="frames demixed and written together (memory: this many frames)")
    c.add_camera(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--nwb", metavar="FILE", default=None,
                   help="also write the cells, traces and dF/F as a Neurodata Without Borders "
                        "file (pip install 'lfmloc[nwb]'; layout: lfmloc.traces.nwb)")  # fmt: skip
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
    if args.threshold is not None:
        ns.threshold = args.threshold
    return localize_cli.settings_from(ns)


def _versions() -> dict:
    import scipy
    import tifffile

    return {"lfmloc": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "tifffile": tifffile.__version__, "python": platform.python_version()}  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from ..forward.simulate import Scene, cell_footprints, white_image
    from ..localize import localize, prepare
    from ..localize.pipeline import check_frame
    from ..traces.demix import Demixer, crop_footprint
    from ..traces.dff import dff as dff_of
    from ..traces.nwb import check_nwb_output, write_nwb
    from ..traces.summary import summarize, summary_frame
    t_start = time.perf_counter()
    scope = c.load_optics(args)
    if args.radius_um is None:
        args.radius_um = 5.0
    settings = localize_settings(args)
    # ---- everything is checked before the work starts
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise LfmlocError(f"--out {out} is a file; give a directory for the outputs")
    names = {n: out / n for n in OUTPUTS}
    lio.check_outputs(names.values(), args.force)
    nwb = check_nwb_output(args.nwb, args.force)
    if args.baseline_percentile > 100:
        raise LfmlocError(f"--baseline-percentile {args.baseline_percentile:g}: at most 100")
    frames, sized, grid, grid_source, camera, camera_source = c.open_data(
        args, args.stack, scope, settings)
    shape = tuple(frames.info.shape)
    n_frames = len(frames)
    print(c.optics_line(args, scope))
    for line in c.camera_lines(camera, camera_source):
        print(line)
    print(f"recording: {args.stack}, {n_frames} frames of {shape[0]} x {shape[1]} px")
    progress = not args.quiet
    timings: dict[str, float] = {}

    # ---- 1. the summary image and the cells' positions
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

    # ---- 2. footprints, background, the demixer
    t = time.perf_counter()
    radius = loc.model_radius_um if loc.model_radius_um is not None else np.full(
        n_cells, settings.radius_um)  # fmt: skip
    footprints = []
    index = range(n_cells)
    if progress:
        from tqdm import tqdm

        index = tqdm(index, desc="footprints", unit="cell")
    for i in index:
        one = Scene([loc.x_um[i]], [loc.y_um[i]], [loc.z_um[i]], [radius[i]], [1.0])
        footprints.append(crop_footprint(cell_footprints(sized, one, grid=grid)[0]))
    white = white_image(sized, grid, None, sensor_shape_px=shape, vignetting=0.0)
    weights = 1.0 / (np.clip(summ.mean, 0.0, None) + max(camera.read_variance_photons, 1.0))
    spacing_px = args.background_spacing_lenslets * float(np.mean(grid.pitch_px))
    demixer = Demixer(footprints, white, weights, spacing_px,
                      nonnegative_background=args.nonnegative_background)  # fmt: skip
    timings["footprints_s"] = time.perf_counter() - t

    # ---- outputs: cells.csv now, traces.csv as chunks finish
    ids = np.arange(n_cells)
    cells = {
        "id": ids, "x_um": loc.x_um, "y_um": loc.y_um, "z_um": loc.z_um,
        "x_sig_um": loc.x_sig_um, "y_sig_um": loc.y_sig_um, "z_sig_um": loc.z_sig_um,
        "brightness": loc.brightness / n, "brightness_sig": loc.brightness_sig / n,
        "score": loc.score, "explained": loc.explained, "model_radius_um": radius,
        "on_sensor": np.array([f.photons for f in footprints]),
    }  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    lio.write_table(names["cells.csv"], cells, overwrite=args.force)
    sidecar = {
        "lfmloc_version": __version__,
        "versions": _versions(),
        "command": "traces",
        "stack": str(args.stack),
        "frames": n_frames,
        "complete": False,
        "frames_done": 0,
        "failed_frames": [],
        **c.data_record(sized, grid, grid_source, camera, camera_source),
        "settings": {
            "localize": settings.to_dict(),
            "summary": args.summary,
            "summary_frames": n,
            "background_spacing_lenslets": args.background_spacing_lenslets,
            "background_components": demixer.n_background,
            "solver": args.solver,
            "nonnegative_background": args.nonnegative_background,
            "frame_rate_hz": args.frame_rate_hz,
            "baseline_window_s": args.baseline_window_s,
            "baseline_percentile": args.baseline_percentile,
            "chunk_frames": args.chunk_frames,
        },
        "dictionary": models.summary(),
        "summary_correlation": loc.correlation,
        "cells": n_cells,
    }
    lio.write_json(names["traces.json"], sidecar, overwrite=args.force)
    cols = ["frame"] + [f"cell_{i}" for i in ids]
    traces = np.full((n_frames, n_cells), np.nan)
    t = time.perf_counter()
    chunks = frames.chunks(args.chunk_frames)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, total=-(-n_frames // args.chunk_frames), desc="traces",
                      unit="chunk")  # fmt: skip
    t_solve = 0.0
    active_set = 0  # frames whose unconstrained solution broke a bound
    with lio.TableWriter(names["traces.csv"], cols, overwrite=True) as table:
        for idx, block in chunks:
            good, photons = [], []
            for f, raw in zip(idx, block, strict=True):
                try:
                    if isinstance(raw, InputError):
                        raise raw
                    photons.append(check_frame(raw, camera))
                    good.append(f)
                except InputError as exc:
                    sidecar["failed_frames"].append({"frame": f, "error": str(exc)})
                    c.warn(f"frame {f}: {exc}; its row is NaN")
            if good:
                ts = time.perf_counter()
                x = demixer.solve(np.stack(photons), args.solver)
                t_solve += time.perf_counter() - ts
                active_set += getattr(demixer, "last_nnls_frames", 0)
                traces[good] = x[:, :n_cells]
            rows = {"frame": np.array(list(idx))}
            rows.update({f"cell_{i}": traces[list(idx), i] for i in ids})
            table.append(rows)
            sidecar["frames_done"] = idx[-1] + 1
            lio.write_json(names["traces.json"], sidecar, overwrite=True)
    timings["traces_s"] = time.perf_counter() - t
    timings["demix_s"] = t_solve
    done = n_frames - len(sidecar["failed_frames"])
    timings["demix_frames_per_s"] = done / t_solve if t_solve > 0 else None
    sidecar["nnls_active_set_frames"] = active_set if args.solver == "nnls" else None

    # ---- 3. dF/F, the figure, the sidecar
    d = dff_of(traces, args.frame_rate_hz, window_s=args.baseline_window_s,
               percentile=args.baseline_percentile)  # fmt: skip
    dcols = {"frame": np.arange(n_frames), **{f"cell_{i}": d[:, i] for i in ids}}
    lio.write_table(names["dff.csv"], dcols, overwrite=True)
    from ..figures import traces_figure

    half_x = shape[1] * sized.pixel_size_specimen_um / 2
    half_y = shape[0] * sized.pixel_size_specimen_um / 2
    traces_figure(cells, traces, d, args.frame_rate_hz, names["traces.png"],
                  summary=summ.mean, extent_um=[-half_x, half_x, half_y, -half_y])  # fmt: skip
    timings["total_s"] = time.perf_counter() - t_start
    sidecar.update(complete=True, timings=timings)
    lio.write_json(names["traces.json"], {**sidecar, "timings": {
        k: (round(v, 3) if isinstance(v, float) else v) for k, v in timings.items()}},
        overwrite=True)  # fmt: skip
    if nwb is not None:
        write_nwb(nwb, cells, traces, d, args.frame_rate_hz, {
            "session_description": f"lfmloc traces of {args.stack}", **sidecar},
            overwrite=args.force)  # fmt: skip
    failed = len(sidecar["failed_frames"])
    rate = timings["demix_frames_per_s"]
    print(
        f"traces of {n_cells} cells over {n_frames} frames"
        + (f" ({failed} failed, NaN rows, listed in traces.json)" if failed else "")
        + f" in {timings['total_s']:.1f} s"
        + (f" (demixing {rate:.0f} frames/s)" if rate else "")
    )
    for k in OUTPUTS:
        print(f"wrote {names[k]}")
    if nwb is not None:
        print(f"wrote {nwb}")
    return 0
