"""``lfmloc localize``: the cells of a raw frame, or of every frame of a stack.

Results are written as frames finish (``cells.csv``, one row per cell, with
a ``frame`` column for a stack), and the sidecar (``cells.json``) says how far
the run got, so an interrupted run keeps what it did and the same command with
``--resume`` continues it from the first frame not done; a frame that cannot
be read or localized is recorded in the sidecar, named in a warning, and
skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .. import __version__
from .. import io as lio
from ..errors import InputError, LfmlocError
from . import _common as c

#: Significant fits on the depth range's edge that make ``localize`` warn: at least this many
#: and this fraction of the cells reported (a few are fits that wandered off a crowded spot).
EDGE_WARN_MIN = 3
EDGE_WARN_REL = 0.05


def add(sub) -> None:
    p = c.subcommand(
        sub, "localize", "find the cells in a raw image (or every frame of a stack)", __doc__
    )
    p.add_argument(
        "raw",
        metavar="RAW.tif",
        help="a raw light-field frame or stack (TIFF, a folder of TIFFs, .npy, or an "
        "OME-Zarr folder: pip install 'lfmloc[zarr]')",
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
    g = p.add_argument_group("model and pipeline")
    g.add_argument(
        "--kind", choices=("ball", "point", "ray"), default="ball", help="atoms of the dictionary"
    )
    g.add_argument(
        "--radius-um",
        type=c.nonnegative_float,
        default=None,
        help="radius r* of the cells (um) in the atoms and the fit; 0 fits points "
        "(default: 5, or 0 with --kind point)",
    )
    c.add_radius_fit(g)
    c.add_depths(g, default=None, what="of the atoms and the fit")
    g.add_argument("--dictionary", default=None, help="a dictionary file from lfmloc dictionary")
    g.add_argument(
        "--purify",
        choices=("highpass", "svd", "rpca", "svd+highpass", "none"),
        default=None,
        help="background removal before coding (default highpass)",
    )
    g.add_argument("--horizontal-only", action="store_true", help="code horizontal EPIs only")
    g.add_argument(
        "--no-refine",
        action="store_true",
        help="positions from the coefficients (no continuous fit)",
    )
    g.add_argument(
        "--threshold",
        type=c.fraction,
        default=None,
        help="also a detection threshold relative to the strongest response "
        "(the paper's; default none: thresholds follow the noise)",
    )
    from ..localize.settings import (
        DETECT_SIGMA_FIT,
        DETECT_SIGMA_NO_FIT,
        POINT_DEFAULTS,
        Settings,
    )

    d = Settings()
    g.add_argument(
        "--lam-sigma",
        type=c.positive_float,
        default=None,
        help=f"sparsity weight in units of the frame's noise (default {d.lam_sigma:g})",
    )
    g.add_argument(
        "--detect-sigma",
        type=c.nonnegative_float,
        default=None,
        help="a candidate's photons over one atom's noise-equivalent photons "
        f"(default {DETECT_SIGMA_FIT:g}; {DETECT_SIGMA_NO_FIT:g} with "
        "--no-refine)",
    )
    g.add_argument(
        "--detect-rounds",
        type=c.positive_int,
        default=None,
        help="detection rounds on the residual of the cells found, ending early when a round "
        f"adds little; more find more in dense bead fields (default {d.detect_rounds}; up to "
        f"{POINT_DEFAULTS['detect_rounds']} with --kind point)",
    )
    g.add_argument(
        "--min-snr",
        type=c.nonnegative_float,
        default=None,
        help=f"acceptance: brightness over its standard error (default {d.min_snr:g})",
    )
    g.add_argument(
        "--min-explained",
        type=c.fraction,
        default=None,
        help="acceptance: the fraction of the light around a cell its model explains "
        f"(default {d.min_explained:g}; {POINT_DEFAULTS['min_explained']:g} with --kind point)",
    )
    g.add_argument(
        "--min-blob-delta",
        type=float,
        default=None,
        help="acceptance: how much better a cell explains its window than a diffuse "
        "blob, in chi-square units (default: not applied; 0 with --kind point)",
    )
    g.add_argument(
        "--paper",
        action="store_true",
        help="the paper's configuration: rank-1 SVD, horizontal EPIs, no fit",
    )
    c.add_camera(p)
    p.add_argument("--out", required=True, help="cells.csv to write (and cells.json beside it)")
    p.add_argument(
        "--report",
        default=None,
        metavar="DIR",
        help="write figures, model.tif and residual.tif (the answer's forward model "
        "and what it leaves) into DIR; implies --split-aperture",
    )
    p.add_argument(
        "--split-aperture",
        action="store_true",
        help="also fit every cell from each half of the aperture: half their "
        "disagreement (split_*_um columns) is a truth-free error estimate",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run of a stack: the same command with --resume keeps "
        "the rows of the frames cells.json records as done and localizes the rest "
        "(refused when the data or settings differ)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def settings_from(args: argparse.Namespace):
    """The :class:`~lfmloc.localize.Settings` the flags ask for (what a flag leaves None
    takes the Settings' default)."""
    from ..localize.settings import settings_from_options

    if args.depths is not None:
        c.check_depth_grid(args.depths)
    if args.radius_um == 0 and args.kind == "ball":
        raise LfmlocError("--radius-um 0 fits points: use --kind point (or ray) with it")
    points = args.radius_um == 0 or (args.radius_um is None and args.kind == "point")
    changes: dict = {}
    if not points:
        changes.update(c.radius_fit_changes(args))
    elif getattr(args, "radius_range_rel", None) is not None:
        raise LfmlocError("--radius-range-rel with points (--radius-um 0): points have no radius")
    fixed = "radius_range_rel" in changes and changes.pop("radius_range_rel") is None
    if not args.paper:
        changes.update(
            purify=args.purify,
            epis="horizontal" if args.horizontal_only else None,
            refine=False if args.no_refine else None,
            **{
                name: getattr(args, name)
                for name in (
                    "threshold",
                    "lam_sigma",
                    "detect_sigma",
                    "detect_rounds",
                    "min_snr",
                    "min_explained",
                    "min_blob_delta",
                )
            },
        )
    return settings_from_options(
        kind=args.kind,
        radius_um=args.radius_um,
        depths_um=args.depths,
        paper=args.paper,
        fixed_radius=fixed,
        **changes,
    )


#: The sidecar is rewritten after a frame when this long (s) has passed since it last was
#: (and at the end, and on an interruption): it says how far the run got without slowing
#: small frames.
SIDECAR_INTERVAL_S = 1.0

#: The sidecar's entries that a resumed run must share with the run it continues.
RUN_IDENTITY = (
    "raw",
    "frames",
    "grid_source",
    "grid",
    "optics",
    "camera",
    "camera_source",
    "settings",
    "columns",
    "dictionary_file",
)
_PATHS = ("raw", "grid_source", "dictionary_file")


def _same_path(a, b) -> bool:
    if a == b:
        return True
    try:
        return a is not None and b is not None and os.path.samefile(a, b)
    except OSError:
        return False


def identity_differences(previous: dict, current: dict) -> list[str]:
    """The :data:`RUN_IDENTITY` entries (and settings, by name) in which two sidecars
    differ, e.g. ``["settings.lam_sigma (10 before, 12 now)", "grid"]``."""

    def norm(v):
        return json.loads(lio.dumps(v))

    out = []
    for key in RUN_IDENTITY:
        a, b = previous.get(key), norm(current.get(key))
        if key in _PATHS:
            if not _same_path(a, b):
                out.append(f"{key} ({a} before, {b} now)")
        elif key == "settings" and isinstance(a, dict) and isinstance(b, dict):
            for name in sorted(set(a) | set(b)):
                if a.get(name) != b.get(name):
                    out.append(f"settings.{name} ({a.get(name)} before, {b.get(name)} now)")
        elif a != b:
            out.append(key if isinstance(b, dict | list) else f"{key} ({a} before, {b} now)")
    return out


def previous_run(side: Path, out: Path) -> dict:
    """The sidecar of the run ``--resume`` continues (one-line refusals when there is none)."""
    if not side.is_file() or not out.is_file():
        raise InputError(
            f"--resume: no {out} and {side} of an earlier run to continue; run without --resume"
        )
    previous = lio.read_json(side)
    if previous.get("command") != "localize" or "next_frame" not in previous:
        raise InputError(
            f"--resume: {side} does not record how far a run of lfmloc localize got; "
            "run again without --resume (--force)"
        )
    return previous


class _FramesFrom:
    """The frames of a source from ``start`` on (``len`` and ``[i]``), for a resumed run."""

    def __init__(self, frames, start: int):
        self.frames, self.start = frames, start

    def __len__(self) -> int:
        return len(self.frames) - self.start

    def __getitem__(self, i: int):
        return self.frames[self.start + i]


def run(args: argparse.Namespace) -> int:
    from ..figures import REPORT_FIGURES, report_figures

    report_files = REPORT_FIGURES + ("model.tif", "residual.tif")
    from ..localize import localize_stack, prepare

    scope = c.load_optics(args)
    settings = settings_from(args)
    dic = None
    if args.dictionary:
        from ..localize.dictionary import Dictionary

        dic = Dictionary.load(args.dictionary)
        if args.depths is None:  # the dictionary's own grid
            d = dic.depths_um
            settings = replace(
                settings,
                depth_min_um=float(d[0]),
                depth_max_um=float(d[-1]),
                depth_step_um=dic.depth_step_um or 1.0,
            )
        settings = replace(settings, kind=dic.kind, radius_um=dic.radius_um or settings.radius_um)
    # everything is checked before the work starts
    out = Path(args.out)
    side = out.with_suffix(".json")
    outputs = [out, side]
    if args.report:
        outputs += c.report_names(args.report, report_files)
    resume = bool(getattr(args, "resume", False))
    if resume and args.force:
        raise LfmlocError(
            "--resume continues the run in --out and --force starts it again: give one"
        )
    if resume and args.report:
        raise LfmlocError(
            "--resume with --report: the report draws the first frame, localized by the earlier "
            "run; resume without --report"
        )
    c.check_outputs(args, outputs, overwrite=resume)
    if out.suffix.lower() != ".csv":
        raise LfmlocError(f"--out {out}: cells are written as CSV; name the file *.csv")
    previous = previous_run(side, out) if resume else None
    data = c.open_data(args, args.raw, scope, settings)
    frames, sized, grid, camera = data.frames, data.optics, data.grid, data.camera
    camera_source = data.camera_source
    shape = tuple(frames.info.shape)
    mismatch: list[str] = []
    if len(frames) == 1:  # a frame that cannot be localized is refused before the models
        from ..localize.pipeline import check_before_models

        assumed = "offset_adu" in camera_source["assumed"]
        found = check_before_models(frames[0], sized, grid, camera, offset_hints=assumed)
        mismatch = found.warnings
        if assumed:
            camera_source["frame_darkest_0.1%_adu"] = found.darkest_adu
            if found.gaps_median_adu is not None:
                camera_source["gaps_median_adu"] = found.gaps_median_adu
    print(c.optics_line(args, scope))
    if data.effective is not None:
        print(data.effective.summary)
    for line in mismatch:
        c.warn(line)
    c.say(c.camera_lines(camera, camera_source))
    if "frame_darkest_0.1%_adu" in camera_source:
        gaps = camera_source.get("gaps_median_adu")
        c.warn(
            f"the frame's darkest 0.1 % of pixels read {camera_source['frame_darkest_0.1%_adu']:g}"
            " ADU"
            + (
                f" and the gaps between its micro-images {gaps:g} ADU (stray light makes "
                "that an upper bound on the offset)"
                if gaps is not None
                else ""
            )
            + f", against the assumed offset of {camera.offset_adu:g} ADU"
        )
    n_frames = len(frames)
    split = bool(args.split_aperture or args.report) and settings.refine
    cols = (
        (["frame"] if n_frames > 1 else [])
        + [
            "x_um",
            "y_um",
            "z_um",
            "brightness",
            "score",
        ]
        + (
            ["x_sig_um", "y_sig_um", "z_sig_um", "brightness_sig", "explained", "model_radius_um"]
            if settings.refine
            else []
        )
        + (["radius_sig_um"] if settings.refine and settings.fits_radius else [])
        + (["split_x_um", "split_y_um", "split_z_um"] if split else [])
    )
    sidecar = {
        "lfmloc_version": __version__,
        "command": "localize",
        "raw": str(args.raw),
        "frames": n_frames,
        "complete": False,
        "frames_done": 0,
        "next_frame": 0,
        "rows": 0,
        "failed_frames": [],
        **data.record(),
        "settings": settings.to_dict(),
        "columns": cols,
        "dictionary_file": args.dictionary,
    }
    start = 0
    if previous is not None:  # the same run, continued: checked before the models
        if n_frames == 1:
            raise LfmlocError(f"--resume: {args.raw} holds one frame; run it without --resume")
        differ = identity_differences(previous, sidecar)
        if differ:
            raise LfmlocError(
                f"--resume: {side} was written for other data or settings: "
                + "; ".join(differ[:4])
                + ("; ..." if len(differ) > 4 else "")
                + "; give the same command, or start again with --force"
            )
        if previous.get("complete"):
            print(f"nothing to resume: {side} records all {n_frames} frames as done")
            return 0
        start = int(previous["next_frame"])
        lio.TableWriter.resume(out, cols, int(previous["rows"]), sink=lambda rows: None)[0].close()
        sidecar.update(
            frames_done=int(previous["frames_done"]),
            next_frame=start,
            rows=int(previous["rows"]),
            failed_frames=[f for f in previous["failed_frames"] if f["frame"] < start],
            resumed_at_frame=start,
        )
    t0 = time.perf_counter()
    models = prepare(sized, settings, progress=not args.quiet, dictionary=dic, log=print)
    t_models = time.perf_counter() - t0
    sidecar.update(
        dictionary={**models.summary(), "file": args.dictionary}, dictionary_s=round(t_models, 3)
    )
    lio.write_json(side, sidecar, overwrite=True)
    first, first_index = None, -1
    timings = []
    correlations: list[dict] = []
    n_cells = sidecar["rows"]
    results = localize_stack(
        _FramesFrom(frames, start) if start else frames,
        models,
        grid,
        camera,
        progress=not args.quiet,
        keep_first=bool(args.report),
        split=split,
        skip_failed=n_frames > 1,
    )
    if start:
        table = lio.TableWriter.resume(out, cols, sidecar["rows"], sink=lambda rows: None)[0]
    else:
        table = lio.TableWriter(out, cols, overwrite=True)
    last_write = time.perf_counter()
    with table:
        try:
            for r in results:
                f, res = r.index + start, r.localization
                sidecar["next_frame"] = f + 1
                if res is None:
                    sidecar["failed_frames"].append({"frame": f, "error": r.error})
                    c.warn(f"frame {f} skipped: {r.error}")
                    continue
                if first is None:
                    first, first_index = res, f
                timings.append({k: round(v, 3) for k, v in res.timings_s.items()})
                if res.correlation:
                    correlations.append({"frame": f, **res.correlation})
                rows = res.table()
                if n_frames > 1:
                    rows = {"frame": [f] * len(res), **rows}
                table.append(rows)
                n_cells += len(res)
                sidecar["frames_done"] += 1
                sidecar["rows"] = table.rows
                if time.perf_counter() - last_write >= SIDECAR_INTERVAL_S:
                    lio.write_json(side, sidecar, overwrite=True)  # the rows are on disk
                    last_write = time.perf_counter()
        except KeyboardInterrupt:  # what is done is recorded for --resume
            sidecar["rows"] = table.rows
            lio.write_json(side, sidecar, overwrite=True)
            raise
        except InputError:  # a refused frame (of one) leaves nothing behind
            table.close()
            out.unlink(missing_ok=True)
            side.unlink(missing_ok=True)
            raise
    elapsed = time.perf_counter() - t0
    sidecar.update(
        complete=True,
        solver=first.csc_info if first is not None else {},
        elapsed_s=round(elapsed, 3),
        timings_s=timings,
        model_correlation=correlations,
    )
    if first is not None and first.split_x_um is not None and len(first):
        e = np.column_stack([first.split_x_um, first.split_y_um, first.split_z_um])
        # the fit's own sigmas: the halves share the instrument's depth error
        sig = np.column_stack([first.x_sig_um, first.y_sig_um, first.z_sig_fit_um])
        sidecar["split_aperture"] = {
            "frame": first_index,
            "rms_um": np.sqrt(np.mean(e**2, axis=0)).round(4).tolist(),
            "median_sigma_um": np.median(sig, axis=0).round(4).tolist(),
            "normalised_rms": np.sqrt(np.mean(first.split_normalised**2, axis=0)).round(3).tolist(),
        }
    lio.write_json(side, sidecar, overwrite=True)
    failed = len(sidecar["failed_frames"])
    print(
        f"{n_cells} cells in {n_frames - failed} frame{'s' if n_frames - failed != 1 else ''}"
        + (f" ({failed} skipped, listed in {side})" if failed else "")
        + f" ({elapsed:.1f} s, of which {t_models:.1f} s models); wrote {out} and {side}"
    )
    if correlations:
        cc = correlations[0]
        where = " (first frame)" if n_frames > 1 else ""
        if np.isfinite(cc["cells"]):
            print(
                f"the reported cells' model correlates {cc['cells']:.3f} with the frame "
                f"({cc['cells_and_background']:.3f} with a smooth background){where}"
            )
        else:
            print(
                f"no cells to model{where}: a smooth background alone correlates "
                f"{cc['cells_and_background']:.3f} with the frame"
            )
    edge = first.csc_info.get("at_depth_edge", 0) if first is not None else 0
    if edge >= max(EDGE_WARN_MIN, EDGE_WARN_REL * len(first)):
        from ..forward import max_depth_um

        c.warn(
            f"{edge} significant fits{' of the first frame' if n_frames > 1 else ''} ended on "
            f"the edge of the depth range ({settings.depth_min_um:g} or "
            f"{settings.depth_max_um:g} um) and are not reported: sources lie beyond it; give "
            f"a wider --depths-um (the model of these optics covers |z| <= "
            f"{max_depth_um(sized):.0f} um)"
        )
    if "split_aperture" in sidecar:
        sa = sidecar["split_aperture"]
        print(
            "split-aperture error estimate (rms of half the disagreement between the two halves "
            f"of the aperture): x {sa['rms_um'][0]:.3f}, y {sa['rms_um'][1]:.3f}, "
            f"z {sa['rms_um'][2]:.3f} um; the fit's median sigma x {sa['median_sigma_um'][0]:.3f}"
            f", y {sa['median_sigma_um'][1]:.3f}, z {sa['median_sigma_um'][2]:.3f} um; the "
            "halves disagree by {:.2f} / {:.2f} / {:.2f} of their expected spread (1 when the "
            "model fits)".format(*sa["normalised_rms"])
        )
    if args.report and first is not None:
        for p in report_figures(first, Path(args.report), overwrite=True):
            print(f"wrote {p}")
        if first.frame_model is not None:
            from ..decode.lightfield import to_sensor

            fm = first.frame_model
            lf = first.lightfield
            for name, img in (("model.tif", fm.model), ("residual.tif", fm.residual)):
                p = Path(args.report) / name
                lio.write_tiff(p, to_sensor(img, lf, shape), scope.pixel_size_um, overwrite=True)
                print(f"wrote {p} (photons per pixel)")
    return 0
