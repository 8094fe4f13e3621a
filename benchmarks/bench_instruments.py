"""Accuracy over instruments: lfmloc's own frames of other microscopes, localized with their optics.

    python benchmarks/bench_instruments.py              # every instrument, 2 frames each
    python benchmarks/bench_instruments.py --only 20x0.5air_23.1,60x1.2water_15.4 --frames 1

Each instrument is a TOML-equivalent ``Microscope`` (magnification, NA, medium, lenslet pitch;
lenslet focal length from a micro-image fill of 0.8), so that the pixels per lenslet run from
15 to 28, odd and even, at NA 0.5 to 1.2, in air and water. Frames: 448 x 448 px (384 for the
60x), 8 cells (4 for the 60x) of radius 4 um against the fit's r* = 5 um, 2e4-1e5 detected
photons, >= 15 um apart, at -30..30 um (-12..12 for the 60x), on a grid rotated by -1.32 deg
with a sub-pixel offset, the simulator's camera. Every instrument's models are built on its
first run (cached after). The table: recall, precision, bias and RMSE per axis over matched
cells (10 um gate), the coverage of the reported standard errors (pooled over the axes), and
seconds per frame. Frames are made by lfmloc's own model: this isolates what the fit does on
other optics (its sampling, the cells' size against the lenslets), not model error; the
mismatch benchmark (bench_mismatch.py) and the pyolaf-made frames cover that.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).parent)]
from _util import print_table  # noqa: E402

from lfmloc import Camera, Microscope  # noqa: E402
from lfmloc import localize as lz  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.forward.simulate import random_scene, simulate  # noqa: E402
from lfmloc.localize.evaluate import evaluate, match  # noqa: E402

CELL_RADIUS_UM = 4.0
R_STAR_UM = 5.0


def scope(mag, na, n, pitch_um, pixel_um=6.5, fill=0.8, tube_mm=180.0, wl=0.52) -> Microscope:
    """An instrument whose micro-images fill ``fill`` of the pitch: ``f_ML = fill d M / (2 NA)``."""
    return Microscope(
        magnification=mag,
        numerical_aperture=na,
        medium_index=n,
        wavelength_um=wl,
        tube_focal_length_mm=tube_mm,
        lenslet_pitch_um=pitch_um,
        lenslet_focal_length_um=fill * pitch_um * mag / (2 * na),
        pixel_size_um=pixel_um,
        sensor_shape_px=(2048, 2048),
    )


# name: (optics, half depth range of the cells (um), sensor side (px), cells)
INSTRUMENTS = {
    "25x1.0water_19.2 (paper)": (Microscope.preset("song2020"), 30.0, 448, 8),
    "20x0.5air_23.1": (scope(20, 0.5, 1.0, 150.0), 30.0, 448, 8),
    "20x0.5water_22.6": (scope(20, 0.5, 1.33, 146.9), 30.0, 448, 8),
    "20x0.5air_23.9": (scope(20, 0.5, 1.0, 155.35), 30.0, 448, 8),
    "20x0.5water_27.7": (scope(20, 0.5, 1.33, 180.05), 30.0, 448, 8),
    "40x0.8water_24.3": (scope(40, 0.8, 1.33, 157.95), 30.0, 448, 6),
    "40x0.8water_17.8": (scope(40, 0.8, 1.33, 115.7), 30.0, 448, 6),
    "60x1.2water_15.4": (scope(60, 1.2, 1.33, 150.0, pixel_um=9.74), 12.0, 384, 4),
}


def run(name: str, n_frames: int) -> dict:
    optics, zr, side, n_cells = INSTRUMENTS[name]
    sized = optics.replace(sensor_shape_px=(side, side))
    settings = lz.Settings(depth_min_um=-(zr + 10), depth_max_um=zr + 10, radius_um=R_STAR_UM)
    t0 = time.perf_counter()
    models = lz.prepare(sized, settings)
    t_models = time.perf_counter() - t0
    errs, sigs, times, tp, fp, fn = [], [], [], 0, 0, 0
    for seed in range(n_frames):
        rng = np.random.default_rng(1000 + seed)
        off = tuple(float(v) for v in rng.uniform(-0.5, 0.5, 2))
        grid = LensletGrid.from_optics(sized, rotation_deg=-1.32, offset_px=off)
        scene = random_scene(
            sized,
            rng,
            n_cells,
            depth_range_um=(-zr, zr),
            radius_um=CELL_RADIUS_UM,
            brightness_range=(2e4, 1e5),
            min_separation_um=15.0,
            margin_um=max(12.0, 2 * sized.lenslet_pitch_specimen_um),
        )
        raw = simulate(sized, scene, rng, grid=grid, camera=Camera()).raw
        t = time.perf_counter()
        res = lz.localize(raw, models, grid, Camera(), settings=settings)
        times.append(time.perf_counter() - t)
        truth = np.column_stack([scene.x_um, scene.y_um, scene.z_um])
        ev = evaluate(res.positions, truth, 10.0)
        tp, fp, fn = tp + ev.tp, fp + ev.fp, fn + ev.fn
        ie, it = match(res.positions, truth, 10.0)
        errs.append(res.positions[ie] - truth[it])
        sigs.append(np.column_stack([res.x_sig_um[ie], res.y_sig_um[ie], res.z_sig_um[ie]]))
    e = np.concatenate(errs) if errs else np.zeros((0, 3))
    s = np.concatenate(sigs) if sigs else np.zeros((0, 3))
    ratio = np.abs(e) / np.where(s > 0, s, np.inf)
    return {
        "name": name,
        "px_per_lenslet": sized.pixels_per_lenslet,
        "pitch_specimen_um": sized.lenslet_pitch_specimen_um,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "bias": e.mean(axis=0) if len(e) else np.full(3, np.nan),
        "rmse": np.sqrt((e**2).mean(axis=0)) if len(e) else np.full(3, np.nan),
        "within1": float(np.mean(ratio <= 1)) if len(e) else np.nan,
        "within2": float(np.mean(ratio <= 2)) if len(e) else np.nan,
        "s_frame": float(np.median(times)),
        "s_models": t_models,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--only", default=None, help="comma-separated instrument names")
    ap.add_argument("--frames", type=int, default=2, help="frames per instrument")
    args = ap.parse_args()
    names = list(INSTRUMENTS) if args.only is None else args.only.split(",")
    rows = []
    for name in names:
        r = run(name, args.frames)
        print(f"{name}: done", flush=True)
        rows.append(
            [
                r["name"],
                f"{r['px_per_lenslet']:.1f}",
                f"{r['pitch_specimen_um']:.2f}",
                f"{r['tp']}/{r['fp']}/{r['fn']}",
                " / ".join(f"{v:+.3f}" for v in r["bias"]),
                " / ".join(f"{v:.3f}" for v in r["rmse"]),
                f"{r['within1']:.2f}",
                f"{r['within2']:.2f}",
                f"{r['s_frame']:.1f}",
                f"{r['s_models']:.0f}",
            ]
        )
    print_table(
        rows,
        [
            "instrument",
            "px/lenslet",
            "pitch at specimen (um)",
            "TP/FP/FN",
            "bias x/y/z (um)",
            "RMSE x/y/z (um)",
            "<=1 sigma",
            "<=2 sigma",
            "s/frame",
            "models (s)",
        ],
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
