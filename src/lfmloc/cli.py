"""Command-line interface: ``lfmloc optics | simulate | calibrate | views | dictionary | localize |
evaluate | demo``.

Errors a user can cause are printed as one line (``lfmloc: error: ...``)
with exit status 2; nothing a user wrote is overwritten without ``--force``.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from . import __version__
from . import io as lio
from .errors import LfmlocError
from .optics import PRESETS, Microscope

__all__ = ["main"]


def _optics_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--preset", choices=PRESETS, default=None, help="built-in instrument (default song2020)"
    )
    g.add_argument("--optics", metavar="FILE", help="instrument description (TOML)")


def _load_optics(args: argparse.Namespace) -> Microscope:
    if getattr(args, "optics", None):
        return Microscope.from_toml(args.optics)
    return Microscope.preset(args.preset or "song2020")


def cmd_optics(args: argparse.Namespace) -> int:
    scope = _load_optics(args)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scope.check_f_number()
    rows = scope.derived_table(args.wavelength_um)
    width = max(len(r[0]) for r in rows)
    print(f"# {args.optics or ('preset ' + (args.preset or 'song2020'))}")
    for name, value, unit in rows:
        print(f"{name:<{width}}  {value} {unit}".rstrip())
    for w in caught:
        print(f"warning: {w.message}")
    if args.write:
        lio.check_writable(args.write, args.force)
        Path(args.write).write_text(scope.to_toml())
        print(f"wrote {args.write}")
    return 0


def _simulate_to_dir(args: argparse.Namespace, scope: Microscope) -> dict[str, Path]:
    from .grid import LensletGrid
    from .simulate import Camera, Scattering, random_scene, simulate, white_image

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise LfmlocError(f"--out {out} is a file; give a directory for the outputs")
    names = {
        "raw": out / "raw.tif",
        "white": out / "white.tif",
        "truth": out / "truth.csv",
        "grid": out / "grid.json",
        "sidecar": out / "simulation.json",
    }
    for p in names.values():
        lio.check_writable(p, args.force)
    shape = (args.sensor_px, args.sensor_px) if args.sensor_px else scope.sensor_shape_px
    sized = scope.replace(sensor_shape_px=tuple(shape))
    rng = np.random.default_rng(args.seed)
    scene = random_scene(
        sized,
        rng,
        args.n_cells,
        n_beads=args.n_beads,
        depth_range_um=tuple(args.depth_range),
        radius_um=args.radius_um,
        brightness_range=tuple(args.brightness),
        min_separation_um=args.min_separation_um,
    )
    grid = LensletGrid.from_optics(sized, args.rotation_deg, tuple(args.offset_px))
    camera = None if args.no_noise else Camera()
    scattering = Scattering(background_photons_per_px=args.background) if args.scattering else None
    t0 = time.perf_counter()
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
    white = white_image(scope, grid, rng, sensor_shape_px=tuple(shape), camera=camera)
    elapsed = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    lio.write_tiff(names["raw"], result.raw, scope.pixel_size_um, overwrite=args.force)
    lio.write_tiff(names["white"], white, scope.pixel_size_um, overwrite=args.force)
    lio.write_table(names["truth"], scene.table(), overwrite=args.force)
    lio.write_json(names["grid"], grid.to_dict(), overwrite=args.force)
    sidecar = {
        "lfmloc_version": __version__,
        "command": "simulate",
        "seed": args.seed,
        "optics": sized.to_dict(),
        "grid": grid.to_dict(),
        "scene": {
            "n_cells": args.n_cells,
            "n_beads": args.n_beads,
            "depth_range_um": list(args.depth_range),
            "radius_um": args.radius_um,
            "brightness_range_photons": list(args.brightness),
            "min_separation_um": args.min_separation_um,
        },
        "noise": not args.no_noise,
        "simulation": result.parameters,
        "elapsed_s": round(elapsed, 3),
        "files": {k: p.name for k, p in names.items() if k != "sidecar"},
    }
    lio.write_json(names["sidecar"], sidecar, overwrite=args.force)
    if not args.quiet:
        print(
            f"simulated {len(scene)} sources on a {shape[0]} x {shape[1]} sensor in {elapsed:.1f} s"
        )
    return names


def _simulate_args(p: argparse.ArgumentParser, demo: bool = False) -> None:
    _optics_args(p)
    p.add_argument(
        "--out", required=not demo, default="demo_output" if demo else None, help="output directory"
    )
    if demo:
        p.add_argument("--grid", default=None, help=argparse.SUPPRESS)
    p.add_argument("--n-cells", type=int, default=20)
    p.add_argument("--n-beads", type=int, default=0)
    p.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        default=[-40.0, 40.0],
        metavar=("LOW", "HIGH"),
        help="depths of the sources (um, > 0 deeper)",
    )
    p.add_argument("--radius-um", type=float, default=5.0, help="cell radius (um)")
    p.add_argument(
        "--brightness",
        type=float,
        nargs=2,
        default=[2e4, 1e5],
        metavar=("LOW", "HIGH"),
        help="detected photons per cell",
    )
    p.add_argument("--min-separation-um", type=float, default=15.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument(
        "--sensor-px",
        type=int,
        default=1024 if demo else None,
        help="square sensor of this many pixels" + (" (demo: 1024)" if demo else ""),
    )
    p.add_argument(
        "--rotation-deg",
        type=float,
        default=-1.32 if demo else 0.0,
        help="rotation of the lenslet grid on the sensor",
    )
    p.add_argument(
        "--offset-px",
        type=float,
        nargs=2,
        default=[0.31, -0.17] if demo else [0.0, 0.0],
        metavar=("ROW", "COL"),
        help="sub-pixel offset of the central lenslet",
    )
    p.add_argument("--no-noise", action="store_true", help="write the noise-free expected photons")
    sc = p.add_mutually_exclusive_group()
    sc.add_argument("--scattering", dest="scattering", action="store_true", default=demo)
    sc.add_argument("--no-scattering", dest="scattering", action="store_false")
    p.add_argument(
        "--background", type=float, default=5.0, help="scattering background, photons per pixel"
    )
    p.add_argument(
        "--cell-level",
        choices=("fine", "pixel"),
        default="fine",
        help="render cells on the wave-optics grid (fine, default) or, 9x faster and "
        "blurrier, on the lenslet-aligned pixel grid",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def cmd_simulate(args: argparse.Namespace) -> int:
    scope = _load_optics(args)
    names = _simulate_to_dir(args, scope)
    for k in ("raw", "white", "truth", "grid", "sidecar"):
        print(f"{k:>8}: {names[k]}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    scope = _load_optics(args)
    if not args.quiet:
        print(
            "lfmloc demo: simulating the paper's instrument (song2020), 20 cells at -40..40 um, "
            "scattering on, seed 1"
        )
    names = _simulate_to_dir(args, scope)
    for k in ("raw", "white", "truth", "grid", "sidecar"):
        print(f"{k:>8}: {names[k]}")
    # decode what was simulated: calibrate from the white image, rectify, purify
    from .calibrate import calibrate_grid
    from .figures import views_figure
    from .grid import LensletGrid
    from .lightfield import rectify
    from .purify import purify_svd

    white, _ = lio.read_image(names["white"])
    raw, _ = lio.read_image(names["raw"])
    sized = scope.replace(sensor_shape_px=raw.shape)
    truth = LensletGrid.from_dict(lio.read_json(names["grid"]))
    est, report = calibrate_grid(white, sized)
    kk, ll = np.meshgrid(np.arange(-40, 41), np.arange(-40, 41), indexing="ij")
    a = np.array(truth.lenslet_to_sensor(kk, ll))
    b = np.array(est.lenslet_to_sensor(kk, ll))
    inside = (a[0] > 0) & (a[0] < raw.shape[0] - 1) & (a[1] > 0) & (a[1] < raw.shape[1] - 1)
    err = np.hypot(*(a - b))[inside]
    print(
        f"calibration from the white image: pitch {est.pitch_px[0]:.4f} px "
        f"(true {truth.pitch_px[0]:.4f}), rotation {est.rotation_deg:+.4f} deg "
        f"(true {truth.rotation_deg:+.4f}), lenslet centres within {err.max():.3f} px of the truth"
    )
    from .evaluate import evaluate
    from .localize import Settings, localize, prepare
    from .simulate import Camera

    offset = 0.0 if args.no_noise else Camera().offset_adu
    lf = rectify(np.clip(raw - offset, 0, None), sized, est)
    fg, _ = purify_svd(lf, 1)
    out = Path(args.out) / "views.png"
    if not out.exists() or args.force:
        views_figure(fg, out)
        print(f"   views: {out} (purified light field {' x '.join(map(str, lf.shape))})")
    lo, hi = args.depth_range
    settings = Settings(  # the atoms reach 10 um beyond the simulated depths
        depth_min_um=float(np.floor(lo)) - 10.0,
        depth_max_um=float(np.ceil(hi)) + 10.0,
        offset_adu=offset,
    )
    t0 = time.perf_counter()
    models = prepare(sized, settings, progress=not args.quiet)
    t_models = time.perf_counter() - t0
    res = localize(raw, sized, est, settings, models=models, progress=not args.quiet)
    cells = Path(args.out) / "cells.csv"
    lio.write_table(cells, res.table(), overwrite=True)
    tru = lio.read_table(names["truth"])
    ev = evaluate(res.positions, np.column_stack([tru["x_um"], tru["y_um"], tru["z_um"]]))
    print(f"   cells: {cells}")
    t = res.timings_s
    print(
        f"localized {len(res)} cells in {t['total']:.1f} s (rectify {t['rectify']:.2f}, purify "
        f"{t['purify']:.2f}, CSC {t['csc']:.2f}, detection {t['detect']:.2f}, refinement "
        f"{t['refine']:.2f} s) after {t_models:.1f} s for the dictionary and patterns"
    )
    print("\nagainst the truth (matching gate 10 um):")
    print(ev.table())
    print(
        "\nSong et al. 2020, multiple cells in scattering tissue: RMSE x, y, z = 2.23, 2.11, "
        "1.69 um"
    )
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from .calibrate import calibrate_grid

    scope = _load_optics(args)
    if (args.white is None) == (args.from_data is None):
        raise LfmlocError("give either a white image or --from-data RAW.tif (one of the two)")
    out = lio.check_writable(args.out, args.force)
    source = args.white or args.from_data
    if args.white is not None:
        image, _ = lio.read_image(source)
    else:  # a frame or the mean of a stack, read one frame at a time
        image, n = None, 0
        for frame in lio.iter_frames(source):
            image = frame if image is None else image + frame
            n += 1
        if image is None:
            raise LfmlocError(f"{source} holds no frames")
        image = image / n
    sized = scope.replace(sensor_shape_px=image.shape)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid, report = calibrate_grid(image, sized, from_data=args.white is None)
    d = grid.to_dict()
    d["source"] = str(source)
    d["from_data"] = args.white is None
    d["fit"] = {
        "lenslets_fitted": report.n_lenslets_fitted,
        "rejected": report.n_rejected,
        "residual_rms_px": round(report.residual_rms_px, 4),
    }
    lio.write_json(out, d, overwrite=args.force)
    print(
        f"pitch {grid.pitch_px[0]:.4f} x {grid.pitch_px[1]:.4f} px, rotation "
        f"{grid.rotation_deg:+.4f} deg, origin "
        f"({grid.origin_px[0]:.3f}, {grid.origin_px[1]:.3f}) px, "
        f"{grid.lenslets[0]} x {grid.lenslets[1]} lenslets; residual "
        f"{report.residual_rms_px:.3f} px rms over {report.n_lenslets_fitted} lenslets"
    )
    for w in caught:
        print(f"warning: {w.message}")
    print(f"wrote {out}")
    return 0


def cmd_views(args: argparse.Namespace) -> int:
    from .figures import views_figure
    from .grid import LensletGrid
    from .lightfield import rectify

    scope = _load_optics(args)
    out = lio.check_writable(args.out, args.force)
    raw, info = lio.read_image(args.raw)
    grid = LensletGrid.from_dict(lio.read_json(args.grid))
    expected = grid.recentred(raw.shape).lenslets
    if grid.lenslets != (0, 0) and tuple(grid.lenslets) != tuple(expected):
        raise LfmlocError(
            f"{args.grid} describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets but "
            f"{args.raw} ({raw.shape[0]} x {raw.shape[1]} px) holds {expected[0]} x {expected[1]}; "
            "was the grid made for another camera or binning?"
        )
    sized = scope.replace(sensor_shape_px=raw.shape)
    lf = rectify(raw - np.percentile(raw, 1), sized, grid)
    views_figure(lf, out)
    print(
        f"wrote {out} (light field {lf.shape[0]} x {lf.shape[1]} x {lf.shape[2]} x {lf.shape[3]})"
    )
    return 0


def _depth_args(p: argparse.ArgumentParser, default_depths=(-60.0, 60.0, 1.0)) -> None:
    p.add_argument("--kind", choices=("ball", "point", "ray"), default="ball", help="atoms")
    p.add_argument("--radius-um", type=float, default=5.0, help="ball radius r* of the atoms (um)")
    p.add_argument(
        "--depths",
        type=float,
        nargs=3,
        default=None if default_depths is None else list(default_depths),
        metavar=("LOW", "HIGH", "STEP"),
        help="depth grid of the atoms (um; default -60 60 1)",
    )


def _check_depth_grid(depths: list[float]) -> None:
    lo, hi, step = depths
    if not (lo < hi and step > 0):
        raise LfmlocError(f"--depths {lo:g} {hi:g} {step:g}: need LOW < HIGH and STEP > 0")
    if abs((hi - lo) / step - round((hi - lo) / step)) > 1e-6:
        raise LfmlocError(f"--depths: {hi:g} - {lo:g} is not a whole number of {step:g} um steps")


def cmd_dictionary(args: argparse.Namespace) -> int:
    from .dictionary import build_dictionary

    scope = _load_optics(args)
    _check_depth_grid(args.depths)
    out = lio.check_writable(args.out, args.force)
    png = lio.check_writable(args.png, args.force) if args.png else None
    lo, hi, step = args.depths
    depths = lo + np.arange(int(round((hi - lo) / step)) + 1) * step
    t0 = time.perf_counter()
    d = build_dictionary(
        scope, depths, kind=args.kind, radius_um=args.radius_um, progress=not args.quiet
    )
    if not str(out).endswith(".npz"):
        raise LfmlocError(f"--out {out}: the dictionary is written as .npz; name it *.npz")
    d.save(out)
    print(
        f"{d.kind} dictionary: {d.n_atoms} atoms at {lo:g}..{hi:g} um every {step:g} um, "
        f"{d.atoms.shape[1]} angular samples x {d.atoms.shape[2]} lenslets, "
        f"{time.perf_counter() - t0:.1f} s; wrote {out}"
    )
    if png is not None:
        from .figures import atoms_figure

        atoms_figure(d, png)
        print(f"wrote {png}")
    return 0


def _grid_for(args: argparse.Namespace, scope: Microscope, shape: tuple[int, int]):
    from .grid import LensletGrid

    if (args.white is None) == (args.grid is None):
        raise LfmlocError("give either --white WHITE.tif or --grid grid.json (one of the two)")
    sized = scope.replace(sensor_shape_px=tuple(shape))
    if args.white is not None:
        from .calibrate import calibrate_grid

        white, _ = lio.read_image(args.white)
        if white.shape != tuple(shape):
            raise LfmlocError(
                f"the white image is {white.shape[0]} x {white.shape[1]} px but the data "
                f"{shape[0]} x {shape[1]}; use a white image from the same camera set-up"
            )
        grid, _ = calibrate_grid(white, sized)
        return grid, str(args.white)
    grid = LensletGrid.from_dict(lio.read_json(args.grid))
    expected = grid.recentred(tuple(shape)).lenslets
    if grid.lenslets != (0, 0) and tuple(grid.lenslets) != tuple(expected):
        raise LfmlocError(
            f"{args.grid} describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets but the "
            f"data ({shape[0]} x {shape[1]} px) holds {expected[0]} x {expected[1]}; "
            "was the grid made for another camera or binning?"
        )
    return grid, str(args.grid)


def _settings_from(args: argparse.Namespace):
    from .localize import Settings, paper_settings

    depths = args.depths if args.depths is not None else [-60.0, 60.0, 1.0]
    _check_depth_grid(depths)
    lo, hi, step = depths
    changes = dict(
        kind=args.kind,
        radius_um=args.radius_um,
        depth_min_um=lo,
        depth_max_um=hi,
        depth_step_um=step,
        offset_adu=args.offset_adu,
        gain_e_per_adu=args.gain,
    )
    if args.paper:
        return paper_settings(**changes)
    if args.purify is not None:
        changes["purify"] = args.purify
    if args.horizontal_only:
        changes["epis"] = "horizontal"
    if args.no_refine:
        changes["refine"] = False
    if args.threshold is not None:
        changes["threshold"] = args.threshold
    return Settings(**changes)


def cmd_localize(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .localize import localize, prepare

    scope = _load_optics(args)
    out = lio.check_writable(args.out, args.force)
    side = out.with_suffix(".json")
    lio.check_writable(side, args.force)
    if args.report:
        rep = Path(args.report)
        if rep.exists() and not rep.is_dir():
            raise LfmlocError(f"--report {rep} is a file; give a directory for the figures")
    settings = _settings_from(args)
    info = lio.image_info(args.raw)
    shape = tuple(info.shape[-2:])
    grid, grid_source = _grid_for(args, scope, shape)
    dic = None
    if args.dictionary:
        from dataclasses import replace

        from .dictionary import Dictionary

        dic = Dictionary.load(args.dictionary)
        if args.depths is None:  # the dictionary's own grid
            d = dic.depths_um
            settings = replace(settings, depth_min_um=float(d[0]), depth_max_um=float(d[-1]),
                               depth_step_um=dic.depth_step_um or 1.0)  # fmt: skip
        settings = replace(settings, kind=dic.kind, radius_um=dic.radius_um or settings.radius_um)
    t0 = time.perf_counter()
    models = prepare(
        scope.replace(sensor_shape_px=shape), settings, progress=not args.quiet, dictionary=dic
    )
    t_models = time.perf_counter() - t0
    n_frames = info.n_frames
    saturation = float(np.iinfo(info.dtype).max) if np.issubdtype(info.dtype, np.integer) else None
    keys = ("frame", "x_um", "y_um", "z_um", "brightness", "score")
    rows: dict[str, list] = {k: [] for k in keys}
    frames = lio.iter_frames(args.raw)
    if n_frames > 1 and not args.quiet:
        frames = tqdm(frames, total=n_frames, desc="frames", unit="frame")
    timings = []
    first = None
    for f, frame in enumerate(frames):
        res = localize(
            frame, scope, grid, settings, models=models, progress=not args.quiet and n_frames == 1,
            keep_intermediate=f == 0 and bool(args.report), saturation_adu=saturation,
        )  # fmt: skip
        if f == 0:
            first = res
        timings.append(res.timings_s)
        for k, v in res.table().items():
            rows[k].extend(np.asarray(v).tolist())
        rows["frame"].extend([f] * len(res))
    if n_frames == 1:
        rows.pop("frame")
    table = {k: np.asarray(v, dtype=float if k != "frame" else int) for k, v in rows.items()}
    lio.write_table(out, table, overwrite=args.force)
    elapsed = time.perf_counter() - t0
    sidecar = {
        "lfmloc_version": __version__,
        "command": "localize",
        "raw": str(args.raw),
        "frames": n_frames,
        "grid_source": grid_source,
        "grid": grid.to_dict(),
        "optics": scope.replace(sensor_shape_px=shape).to_dict(),
        "settings": settings.to_dict(),
        "dictionary": {
            "kind": models.dictionary.kind,
            "radius_um": models.dictionary.radius_um,
            "depths_um": [float(models.dictionary.depths_um[0]),
                          float(models.dictionary.depths_um[-1]),
                          models.dictionary.depth_step_um],
            "atoms": list(models.dictionary.atoms.shape),
            "file": args.dictionary,
        },
        "solver": first.csc_info if first is not None else {},
        "elapsed_s": round(elapsed, 3),
        "dictionary_s": round(t_models, 3),
        "timings_s": [{k: round(v, 3) for k, v in t.items()} for t in timings],
    }  # fmt: skip
    lio.write_json(side, sidecar, overwrite=args.force)
    n = len(table["x_um"])
    print(
        f"{n} cells in {n_frames} frame{'s' if n_frames > 1 else ''} "
        f"({elapsed:.1f} s, of which {t_models:.1f} s dictionary); wrote {out} and {side}"
    )
    if args.report and first is not None:
        from .figures import report_figures

        for p in report_figures(first, Path(args.report), overwrite=args.force):
            print(f"wrote {p}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    import json

    from .evaluate import evaluate

    cols = ("x_um", "y_um", "z_um")
    est = lio.read_table(args.estimate, required=cols)
    tru = lio.read_table(args.truth, required=cols)
    if "frame" in est and len(np.unique(est["frame"])) > 1 and "frame" not in tru:
        raise LfmlocError(
            f"{args.estimate} holds several frames but {args.truth} has no frame column; "
            "evaluate one frame at a time"
        )
    ev = evaluate(
        np.column_stack([est[c] for c in cols]),
        np.column_stack([tru[c] for c in cols]),
        args.max_dist_um,
    )
    if args.json:
        print(json.dumps(ev.to_dict(), indent=2))
    else:
        print(ev.table())
    return 0


def _localize_args(p: argparse.ArgumentParser) -> None:
    _depth_args(p, default_depths=None)
    p.add_argument("--dictionary", default=None, help="a dictionary file from lfmloc dictionary")
    p.add_argument(
        "--purify",
        choices=("highpass", "svd", "rpca", "svd+highpass", "none"),
        default=None,
        help="background removal before coding (default highpass)",
    )
    p.add_argument("--horizontal-only", action="store_true", help="code horizontal EPIs only")
    p.add_argument("--no-refine", action="store_true", help="positions from the coefficients")
    p.add_argument("--threshold", type=float, default=None, help="detection threshold (0..1)")
    p.add_argument(
        "--paper",
        action="store_true",
        help="the paper's configuration: rank-1 SVD, horizontal EPIs, no refinement",
    )
    p.add_argument("--offset-adu", type=float, default=100.0, help="camera offset (ADU)")
    p.add_argument("--gain", type=float, default=1.0, help="camera gain (photo-electrons per ADU)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lfmloc", description="3D localization of cells in light-field microscopy."
    )
    parser.add_argument("--version", action="version", version=f"lfmloc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("optics", help="print the instrument's derived numbers")
    _optics_args(p)
    p.add_argument(
        "--wavelength-um", type=float, default=None, help="evaluate at another wavelength"
    )
    p.add_argument("--write", metavar="FILE", help="also write the instrument as TOML")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_optics)

    p = sub.add_parser("simulate", help="simulate a raw light-field image, white image and truth")
    _simulate_args(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("calibrate", help="estimate the lenslet grid from a white image or data")
    p.add_argument("white", metavar="WHITE.tif", nargs="?", help="white (flat-field) image")
    p.add_argument("--from-data", metavar="RAW.tif", help="no white image: use a frame or a stack")
    _optics_args(p)
    p.add_argument("--out", required=True, help="grid.json to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("views", help="decode a raw image and draw its views and EPIs")
    p.add_argument("raw", metavar="RAW.tif")
    p.add_argument("--grid", required=True, help="grid.json (from lfmloc calibrate)")
    _optics_args(p)
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=cmd_views)

    p = sub.add_parser("dictionary", help="build the depth dictionary of EPI atoms")
    _optics_args(p)
    _depth_args(p)
    p.add_argument("--out", required=True, help="dictionary file to write (.npz)")
    p.add_argument("--png", default=None, help="also draw the atoms into this PNG")
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_dictionary)

    p = sub.add_parser("localize", help="find the cells in a raw image (or every frame of a stack)")
    p.add_argument("raw", metavar="RAW.tif")
    p.add_argument("--white", default=None, help="white image to calibrate the grid from")
    p.add_argument("--grid", default=None, help="grid.json (from lfmloc calibrate)")
    _optics_args(p)
    _localize_args(p)
    p.add_argument("--out", required=True, help="cells.csv to write (and cells.json beside it)")
    p.add_argument("--report", default=None, metavar="DIR", help="write figures into DIR")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_localize)

    p = sub.add_parser("evaluate", help="match estimated cells to the truth; detection and errors")
    p.add_argument("estimate", metavar="EST.csv")
    p.add_argument("truth", metavar="TRUTH.csv")
    p.add_argument("--max-dist-um", type=float, default=10.0, help="matching gate (um)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("demo", help="the main job on the built-in default")
    _simulate_args(p, demo=True)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except LfmlocError as exc:
        print(f"lfmloc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lfmloc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
