"""Depth at large defocus on pyolaf-made frames: does lfmloc agree with pyolaf beyond +-30 um?

    python benchmarks/pyolaf_large_depth.py                          # 20x / 0.5 air, +-40 55 70
    python benchmarks/pyolaf_large_depth.py --instruments 20x0.5air_23.1 20x0.5water_22.6
    python benchmarks/pyolaf_large_depth.py --stage frames           # only make the frames
    python benchmarks/pyolaf_large_depth.py --paper-frame F.npz      # also an older frame

lfmloc's depth beyond +-30 um on pyolaf-made frames of a 20x / 0.5 NA instrument (about
23 px per lenslet), where frames sampled too coarsely put cells 1-5 um off pyolaf's truth.
This makes such frames with the generator (`pyolaf_images.make_pyolaf_image`:
the instrument's own sampling, 3 x 23 = 69 pyolaf samples per lenslet binned 3 x 3, a
pattern grid that holds the exact cone) and localizes them with lfmloc's nominal model.

Per instrument (``bench_instruments.INSTRUMENTS``) one frame: ``2 len(--depths)`` balls of
radius 5 um (the fit's r*), one at ``-d`` and one at ``+d`` for each depth ``d``, at random
lateral positions (seed ``--seed``) at least ``--min-sep`` um apart and ``--margin`` um
from the edges (default: the deepest cell's cone radius, so its light stays on the
sensor), 3e4-8e4 detected photons, on ``--sensor-px`` square frames with the grid rotated
by -1.3 deg and a random sub-pixel offset, the simulator's camera. Each ball is voxelised
on pyolaf planes ``--plane-step`` um apart (2 planes per ball at the default 5 um).
lfmloc: ``Settings(depth_min_um=-80, depth_max_um=80, radius_range_rel=None)`` (a fixed
r* = 5 um ball, cheap to build) unless ``--fit-radius``; cells matched to the truth
within 10 um. The table: per cell the truth's z, the error x / y / z (estimate - truth,
um), the fitted over the true brightness, the pyolaf seconds of that cell's ``|z|``
(summed over its planes) and lfmloc's seconds for the whole frame.

``--paper-frame`` also localizes an older frame of the paper's optics
(``Microscope.preset()``, 640 x 640 px, keys raw and truth only, made by
``make_pyolaf_image(seed, 2, 640, cell_depths_um=(-d, d), margin_um=640 * 0.26 / 2 - 28)``
before the generator's fix: 57 px per lenslet, which is right for those optics, on pyolaf's
paraxial grid, which at +-46..54 um ends at the cone's rim); its grid is rebuilt from the
seed as ``make_pyolaf_image`` draws it, and checked by replaying the cells' placement;
lfmloc's depth range for it is ``--paper-depth-range`` (default -70..70 um).

Cost (measured on a 2-core machine at load 5-10): pyolaf dominates, 5-17 minutes per
``|depth|`` plane at 69 samples per lenslet (its native-plane integral and, most, the
144 forward patterns per sign); the default frame has 6 planes: 65 minutes. lfmloc's models
for -80..80 um: 7 (air) and 13 (water) minutes cold per instrument, 48 minutes for the
paper's optics at -70..70; the localization 5-8 s per frame. Later runs read everything
from the cache in seconds. Frames and pyolaf patterns are cached under
``$LFMLOC_CACHE_DIR`` (``pyolaf_images/``, ``pyolaf_patterns/``).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).parent)]
import pyolaf_images as pi  # noqa: E402
from _util import print_table  # noqa: E402
from bench_instruments import INSTRUMENTS  # noqa: E402

from lfmloc import localize as lz  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.forward import simulate as sim  # noqa: E402
from lfmloc.localize.evaluate import match  # noqa: E402
from lfmloc.optics import Microscope  # noqa: E402

RADIUS_UM = 5.0
_pyolaf_patterns = pi.pyolaf_patterns
GATE_UM = 10.0


def frame_path(name: str, seed: int, depths, plane_step: float, sensor_px: int) -> Path:
    """Where the frame of these arguments is cached."""
    tag = re.sub(r"[^A-Za-z0-9._-]+", "_", name)
    d = "_".join(f"{v:g}" for v in depths)
    return pi.output_dir() / f"large_depth_{tag}_s{seed}_z{d}_p{plane_step:g}_{sensor_px}.npz"


def make_frame(name: str, args) -> tuple[dict, Path]:
    """The pyolaf-made frame of instrument ``name`` (made once, then read from the cache)."""
    path = frame_path(name, args.seed, args.depths, args.plane_step, args.sensor_px)
    if path.exists() and not args.regenerate:
        d = pi.load_image(path)
        print(f"{name}: frame from {path}", flush=True)
        return d, path
    optics = INSTRUMENTS[name][0]
    depths = tuple(s * v for v in args.depths for s in (-1.0, 1.0))
    dmax = max(abs(v) for v in depths)
    margin = args.margin
    if margin is None:
        margin = dmax * math.tan(optics.aperture_half_angle_rad) + RADIUS_UM
    print(f"{name}: making the frame (cells at {depths} um, margin {margin:.1f} um)", flush=True)
    if args.grid_depth is not None:
        # pyolaf's pattern grid sized for |z| = grid_depth (a wider grid than the cells need,
        # the same light: it reuses the patterns of a frame with deeper cells)
        def patterns(optics, abs_depth, depths_all, **kw):
            wider = np.append(np.asarray(depths_all, float), args.grid_depth)
            return _pyolaf_patterns(optics, abs_depth, wider, **kw)

        pi.pyolaf_patterns = patterns
    d = pi.make_pyolaf_image(
        args.seed,
        len(depths),
        args.sensor_px,
        optics=optics,
        cell_depths_um=depths,
        radius_um=RADIUS_UM,
        plane_step_um=args.plane_step,
        min_separation_um=args.min_sep,
        margin_um=margin,
        log=lambda s: print(s, flush=True),
    )
    pi.pyolaf_patterns = _pyolaf_patterns
    pi.save_image(d, path)
    print(f"{name}: frame made in {d['meta']['timings']['total_s']:.0f} s -> {path}", flush=True)
    return d, path


def paper_frame(path: Path, seed: int) -> dict:
    """The older paper-optics frame, its grid rebuilt as ``make_pyolaf_image`` drew it."""
    with np.load(path) as z:
        raw, truth = z["raw"], z["truth"]
    side = raw.shape[0]
    sized = Microscope.preset().replace(sensor_shape_px=raw.shape)
    rng = np.random.default_rng(seed)
    offset = tuple(float(v) for v in rng.uniform(-0.5, 0.5, 2))
    grid = LensletGrid.from_optics(sized, -1.3, offset)
    # replay the placement: the same draws must give the recorded cells
    depth = float(np.max(np.abs(truth[:, 2])))
    fov_half = side * sized.pixel_size_specimen_um / 2.0
    xyz = pi._place_cells(rng, len(truth), fov_half, side * 0.26 / 2 - 28, 20.0, (-depth, depth))
    dev = float(np.max(np.abs(xyz - truth[:, :3])))
    if dev > 1e-9:
        raise RuntimeError(f"{path}: the seed does not reproduce the cells ({dev:.3g} um off)")
    print(f"paper frame {path.name}: grid rebuilt (offset {offset}), cells replayed", flush=True)
    return {"raw": raw, "truth": truth, "grid": grid, "optics": sized, "meta": {}}


def localize(d: dict, settings: lz.Settings) -> tuple[list[dict], float, int]:
    """Per-truth-cell errors of lfmloc's nominal model, its seconds and the cells found."""
    models = lz.prepare(d["optics"], settings)
    t0 = time.perf_counter()
    res = lz.localize(d["raw"], models, d["grid"], sim.Camera(), settings=settings)
    secs = time.perf_counter() - t0
    truth = d["truth"]
    ie, it = match(res.positions, truth[:, :3], GATE_UM)
    rows = []
    for i, t in enumerate(truth):
        k = np.nonzero(it == i)[0]
        row = {"truth": t[:3].tolist(), "brightness": float(t[4]), "found": bool(len(k))}
        if len(k):
            j = int(ie[k[0]])
            row["error"] = (res.positions[j] - t[:3]).tolist()
            row["brightness_ratio"] = float(res.brightness[j] / t[4])
            if res.z_sig_um is not None:
                row["sigma"] = [
                    float(res.x_sig_um[j]),
                    float(res.y_sig_um[j]),
                    float(res.z_sig_um[j]),
                ]
        rows.append(row)
    return rows, secs, len(res)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--instruments",
        nargs="*",
        default=["20x0.5air_23.1"],
        help="names from bench_instruments.INSTRUMENTS",
    )
    ap.add_argument(
        "--depths",
        type=float,
        nargs="+",
        default=[40.0, 55.0, 70.0],
        help="|z| of the cells (um); one cell at each sign",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sensor-px", type=int, default=768)
    ap.add_argument("--plane-step", type=float, default=5.0)
    ap.add_argument("--min-sep", type=float, default=40.0)
    ap.add_argument("--margin", type=float, default=None)
    ap.add_argument(
        "--grid-depth",
        type=float,
        default=None,
        help="size pyolaf's pattern grid for this |z| (um; default the deepest plane)",
    )
    ap.add_argument("--depth-range", type=float, default=80.0, help="lfmloc's -R..R (um)")
    ap.add_argument("--fit-radius", action="store_true", help="the default radius fit")
    ap.add_argument("--stage", choices=("all", "frames", "localize"), default="all")
    ap.add_argument("--regenerate", action="store_true")
    ap.add_argument("--paper-frame", type=Path, default=None)
    ap.add_argument("--paper-seed", type=int, default=0)
    ap.add_argument(
        "--paper-depth-range",
        type=float,
        default=70.0,
        help="lfmloc's -R..R (um) for --paper-frame",
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    kw = {} if args.fit_radius else {"radius_range_rel": None}
    settings = lz.Settings(
        depth_min_um=-args.depth_range, depth_max_um=args.depth_range, radius_um=RADIUS_UM, **kw
    )
    paper_settings = replace(
        settings, depth_min_um=-args.paper_depth_range, depth_max_um=args.paper_depth_range
    )
    frames = []
    for name in args.instruments:
        if args.stage == "localize":
            path = frame_path(name, args.seed, args.depths, args.plane_step, args.sensor_px)
            frames.append((name, pi.load_image(path), settings))
        else:
            frames.append((name, make_frame(name, args)[0], settings))
    if args.paper_frame is not None:
        d = paper_frame(args.paper_frame, args.paper_seed)
        frames.append(("25x1.0water_19.2 (paper), old grid", d, paper_settings))
    if args.stage == "frames":
        return 0
    table, out = [], []
    for name, d, st in frames:
        rows, secs, n_found = localize(d, st)
        pats = d["meta"].get("timings", {}).get("patterns_s", {})
        print(f"{name}: {n_found} cells reported for {len(rows)} in {secs:.0f} s", flush=True)
        for r in sorted(rows, key=lambda r: r["truth"][2]):
            z = r["truth"][2]
            # the pyolaf seconds of this cell's planes (|z| +- the slab offsets)
            p_s = sum(v for k, v in pats.items() if abs(float(k) - abs(z)) < RADIUS_UM)
            err = r.get("error")
            table.append(
                [
                    name,
                    f"{z:+.1f}",
                    " / ".join(f"{v:+.2f}" for v in err) if err else "missed",
                    f"{r['brightness_ratio']:.3f}" if err else "",
                    f"{p_s:.0f}" if pats else "",
                    f"{secs:.0f}",
                ]
            )
        out.append(
            {
                "instrument": name,
                "cells": rows,
                "localize_s": secs,
                "reported": n_found,
                "pyolaf_patterns_s": pats,
                "settings": str(st),
            }
        )
    print_table(
        table,
        [
            "instrument",
            "true z (um)",
            "error x / y / z (um)",
            "brightness ratio",
            "pyolaf s",
            "lfmloc s (frame)",
        ],
    )
    if args.json is not None:
        args.json.write_text(json.dumps({"frames": out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
