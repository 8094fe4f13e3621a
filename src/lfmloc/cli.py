"""Command-line interface: ``lfmloc optics | simulate | calibrate | views | demo``.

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
    p.add_argument("--sensor-px", type=int, default=None, help="square sensor of this many pixels")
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
    from .simulate import Camera

    offset = 0.0 if args.no_noise else Camera().offset_adu
    lf = rectify(np.clip(raw - offset, 0, None), sized, est)
    fg, _ = purify_svd(lf, 1)
    out = Path(args.out) / "views.png"
    if not out.exists() or args.force:
        views_figure(fg, out)
        print(f"   views: {out} (purified light field {' x '.join(map(str, lf.shape))})")
    print("localization is not implemented yet (see docs/status.md); these files are its input")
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
