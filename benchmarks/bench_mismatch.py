"""Localization when the instrument is not the model: frames from perturbed models, localized
with the nominal one.

    python benchmarks/bench_mismatch.py            # every condition, 2 frames each
    python benchmarks/bench_mismatch.py --quick    # 1 frame each, fewer conditions
    python benchmarks/bench_mismatch.py --only radius,focal

Real instruments differ from their nominal optics, real cells are not balls of radius r*,
and a user's camera numbers may be off. Each condition simulates frames with lfmloc's
wave-optics simulator under one perturbation (or takes pyolaf-made frames, an independent
model, from ``benchmarks/pyolaf_images.py``'s cache) and localizes them with the *nominal*
model (the paper's optics, r* = 5 um, the simulator's camera). Frames: 512 x 512 px of the
paper's instrument, 8 cells of radius 5 um (unless the condition changes it) at -30..30 um,
2e4-1e5 detected photons, >= 15 um apart, on a grid rotated by -1.32 deg with a sub-pixel
offset, camera noise, no scattering. They are cached by a digest of the forward model's
code, the condition and the seed.

The table: recall, precision, RMSE and bias per axis over matched cells (10 um gate), and
the uncertainty coverage: the fraction of errors within 1 and 2 of the reported standard
errors (pooled over the three axes; 0.68 and 0.95 for honest Gaussian errors). Targets:
recall and precision >= 0.9 and RMSE <= 1.5 um per axis under every
perturbation; 55-85 % within 1 sigma and >= 85 % within 2 sigma on frames from another
model than the fit's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).parent), str(Path(__file__).parents[1] / "reference")]
from _util import print_table  # noqa: E402

from lfmloc import Camera, Microscope  # noqa: E402
from lfmloc import localize as lz  # noqa: E402
from lfmloc.cache import cache_dir, entry_key, source_digest  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.errors import InputError  # noqa: E402
from lfmloc.forward.balls import BALL_MODULES  # noqa: E402
from lfmloc.forward.build import PATTERN_MODULES  # noqa: E402
from lfmloc.forward.simulate import Scene, random_scene, simulate  # noqa: E402
from lfmloc.localize.evaluate import match  # noqa: E402

SIDE = 512
N_CELLS = 8
DEPTHS = (-30.0, 30.0)
GATE_UM = 10.0
NOMINAL_CAMERA = Camera()


@dataclass
class Condition:
    """One perturbation: how the frames are made (the localization is always nominal)."""

    name: str
    group: str
    optics: dict = field(default_factory=dict)  # Microscope fields changed for the simulation
    radius_um: float = 5.0
    axes: tuple[float, float, float] = (1.0, 1.0, 1.0)  # ellipsoid semi-axes over the radius
    camera: dict = field(default_factory=dict)  # Camera fields of the recording camera
    pyolaf: bool = False


def conditions() -> list[Condition]:
    out = [Condition("nominal (exact model)", "nominal")]
    for r in (2.0, 3.0, 8.0, 10.0, 12.0):
        out.append(Condition(f"cell radius {r:g} um", "radius", radius_um=r))
    for f in (0.9, 1.1):
        out.append(
            Condition(
                f"lenslet focal length x{f:g}",
                "focal",
                optics={"lenslet_focal_length_um": 1250.0 * f},
            )
        )
    out += [
        Condition("camera offset +20 ADU", "camera", camera={"offset_adu": 120.0}),
        Condition("camera offset -20 ADU", "camera", camera={"offset_adu": 80.0}),
        Condition("camera gain x2", "camera", camera={"gain_e_per_adu": 2.0}),
        Condition("ellipsoid 1 : 1 : 1.5 (z)", "ellipsoid", axes=(1.0, 1.0, 1.5)),
        Condition("ellipsoid 1.5 : 1 : 1 (x)", "ellipsoid", axes=(1.5, 1.0, 1.0)),
    ]
    for noll, what in ((11, "spherical"), (5, "astigmatism")):
        for rad in (0.5, 1.0):
            out.append(
                Condition(
                    f"{what} {rad:g} rad rms", "aberration", optics={"zernike_rad": ((noll, rad),)}
                )
            )
    out.append(Condition("pyolaf-made frames", "pyolaf", pyolaf=True))
    return out


def _supported(c: Condition) -> str | None:
    """Why a condition cannot run with this lfmloc (None if it can)."""
    if c.optics:
        try:
            Microscope.preset().replace(**c.optics)
        except TypeError:
            return "this lfmloc has no such Microscope field"
    return None


def _frame(c: Condition, seed: int):
    """(raw, truth (n, 3), grid) for a condition and seed, cached."""
    nominal = Microscope.preset().replace(sensor_shape_px=(SIDE, SIDE))
    grid = LensletGrid.from_optics(nominal, rotation_deg=-1.32, offset_px=(0.31, -0.17))
    key = entry_key(
        {
            "code": source_digest(
                *PATTERN_MODULES,
                *BALL_MODULES,
                "forward/simulate.py",
                "forward/scene.py",
                "camera.py",
                "optics.py",
            ),
            "condition": [c.name, repr(c.optics), c.radius_um, list(c.axes), repr(c.camera)],
            "seed": seed,
            "side": SIDE,
            "n": N_CELLS,
            "depths": list(DEPTHS),
        }
    )
    path = cache_dir() / "bench" / f"mismatch_{key}.npz"
    if path.exists():
        with np.load(path) as f:
            return f["raw"], f["truth"], grid
    rng = np.random.default_rng(seed)
    scene = random_scene(nominal, rng, N_CELLS, depth_range_um=DEPTHS, radius_um=c.radius_um)
    if c.axes != (1.0, 1.0, 1.0):
        scene = Scene(
            scene.x_um,
            scene.y_um,
            scene.z_um,
            scene.radius_um,
            scene.brightness,
            np.tile(np.array(c.axes), (len(scene), 1)),
        )
    optics = nominal.replace(**c.optics)
    camera = Camera(**{**NOMINAL_CAMERA.to_dict(), **c.camera})
    sim = simulate(optics, scene, rng, grid=grid, camera=camera)
    truth = np.column_stack([scene.x_um, scene.y_um, scene.z_um])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, raw=sim.raw, truth=truth)
    return sim.raw, truth, grid


def _pyolaf_frames() -> list:
    d = cache_dir() / "pyolaf_images"
    out = []
    if d.is_dir():
        from pyolaf_images import load_image

        for p in sorted(d.glob("seed*.npz")):
            img = load_image(p)
            out.append((img["raw"], img["truth"][:, :3], img["grid"], img["optics"]))
    return out


def coverage_summary(per_cell: dict) -> str:
    """Coverage per axis, pooled over every condition but the exact model's."""
    pooled = [
        d for name, d in per_cell.items() if not name.startswith("nominal") and len(d["error_um"])
    ]
    if not pooled:
        return ""
    e = np.vstack([d["error_um"] for d in pooled])
    s = np.vstack([d["sigma_um"] for d in pooled])
    r = np.abs(e) / s
    one, two = np.mean(r <= 1, axis=0), np.mean(r <= 2, axis=0)
    return (
        f"coverage pooled over the {len(pooled)} perturbed conditions ({len(e)} cells): "
        f"within 1 sigma x/y/z {one[0]:.2f} / {one[1]:.2f} / {one[2]:.2f} "
        f"(all {np.mean(r <= 1):.2f}), within 2 sigma {two[0]:.2f} / {two[1]:.2f} / "
        f"{two[2]:.2f} (all {np.mean(r <= 2):.2f})"
    )


def score(results) -> tuple[dict, dict]:
    """Pooled metrics over (estimate positions, sigmas, truth, fitted radii) per frame, and
    every matched cell's error, reported sigma and true position (um)."""
    n_est = n_true = tp = 0
    errs, sigs, truths, radii = [], [], [], []
    for pos, sig, truth, rad in results:
        n_est += len(pos)
        n_true += len(truth)
        ie, it = match(pos, truth, GATE_UM)
        tp += len(ie)
        if len(ie):
            errs.append(pos[ie] - truth[it])
            sigs.append(sig[ie])
            truths.append(truth[it])
            radii.append(rad[ie])
    e = np.vstack(errs) if errs else np.zeros((0, 3))
    s = np.vstack(sigs) if sigs else np.ones((0, 3))
    cells = {
        "error_um": e,
        "sigma_um": s,
        "truth_um": np.vstack(truths) if truths else np.zeros((0, 3)),
    }
    z = np.abs(e) / np.where(s > 0, s, np.inf)
    return cells, {
        "recall": tp / n_true if n_true else float("nan"),
        "precision": tp / n_est if n_est else float("nan"),
        "rmse_um": np.sqrt(np.mean(e**2, axis=0)).tolist() if len(e) else [np.nan] * 3,
        "bias_um": e.mean(axis=0).tolist() if len(e) else [np.nan] * 3,
        "within_1sigma": float(np.mean(z <= 1)) if len(e) else float("nan"),
        "within_2sigma": float(np.mean(z <= 2)) if len(e) else float("nan"),
        "n_true": n_true,
        "radius_median_um": float(np.median(np.concatenate(radii))) if radii else float("nan"),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one frame per condition")
    ap.add_argument("--only", default=None, help="comma-separated groups (radius, focal, ...)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        help="the frames' seeds (default 11 12; 11 with --quick): others give "
        "frames the defaults were not chosen on",
    )
    ap.add_argument(
        "--cells",
        type=Path,
        default=None,
        help="also write every matched cell (errors, sigmas, truth) to this .npz",
    )
    ap.add_argument(
        "--fixed-radius",
        action="store_true",
        help="fit with the radius held at r* (lfmloc before the fitted radius)",
    )
    ap.add_argument(
        "--radius-range-rel",
        type=float,
        nargs=2,
        default=None,
        metavar=("LOW", "HIGH"),
        help="the fitted radius's range over r*",
    )
    args = ap.parse_args(argv)
    seeds = args.seeds or ([11] if args.quick else [11, 12])
    nominal = Microscope.preset().replace(sensor_shape_px=(SIDE, SIDE))
    settings = lz.Settings(depth_min_um=-40.0, depth_max_um=40.0)
    if args.fixed_radius:
        settings = replace(settings, radius_range_rel=None)
    elif args.radius_range_rel:
        settings = replace(settings, radius_range_rel=tuple(args.radius_range_rel))
    print(f"radius stacks: {settings.radius_nodes_um or 'none (fixed r*)'}", flush=True)
    t = time.perf_counter()
    models = lz.prepare(nominal, settings, progress=True, log=print)
    print(f"models: {time.perf_counter() - t:.0f} s", flush=True)
    rows, out, per_cell = [], {}, {}
    for c in conditions():
        if args.only and c.group not in args.only.split(","):
            continue
        why = _supported(c)
        if why:
            print(f"{c.name}: skipped ({why})")
            continue
        results, times = [], []
        if c.pyolaf:
            frames = _pyolaf_frames()
            if not frames:
                print(f"{c.name}: skipped (no cached frames; run benchmarks/pyolaf_images.py)")
                continue
            for raw, truth, grid, optics in frames:
                m = lz.prepare(optics, settings)
                t = time.perf_counter()
                res = lz.localize(raw, m, grid, NOMINAL_CAMERA)
                times.append(time.perf_counter() - t)
                sig = np.column_stack([res.x_sig_um, res.y_sig_um, res.z_sig_um])
                results.append((res.positions, sig, truth, res.model_radius_um))
        else:
            for seed in seeds:
                raw, truth, grid = _frame(c, seed)
                t = time.perf_counter()
                try:
                    res = lz.localize(raw, models, grid, NOMINAL_CAMERA)
                except InputError as exc:  # refused: nothing found, and say why
                    print(f"{c.name}, seed {seed}: refused: {exc}")
                    results.append((np.zeros((0, 3)), np.ones((0, 3)), truth, np.zeros(0)))
                    continue
                times.append(time.perf_counter() - t)
                sig = np.column_stack([res.x_sig_um, res.y_sig_um, res.z_sig_um])
                results.append((res.positions, sig, truth, res.model_radius_um))
        per_cell[c.name], s = score(results)
        s["s_per_frame"] = statistics.median(times) if times else float("nan")
        out[c.name] = s
        rows.append(
            [
                c.name,
                str(s["n_true"]),
                f"{s['recall']:.2f}",
                f"{s['precision']:.2f}",
                " / ".join(f"{v:.2f}" for v in s["rmse_um"]),
                " / ".join(f"{v:+.2f}" for v in s["bias_um"]),
                f"{s['within_1sigma']:.2f}",
                f"{s['within_2sigma']:.2f}",
                f"{s['radius_median_um']:.1f}",
                f"{s['s_per_frame']:.1f}",
            ]
        )
        print(f"{c.name}: done", flush=True)
    print_table(
        rows,
        [
            "condition",
            "cells",
            "recall",
            "precision",
            "RMSE x/y/z (um)",
            "bias x/y/z (um)",
            "<=1 sigma",
            "<=2 sigma",
            "fitted radius (um)",
            "s/frame",
        ],
    )
    print(coverage_summary(per_cell))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    if args.cells:
        flat = {f"{name}|{k}": v for name, d in per_cell.items() for k, v in d.items()}
        np.savez(args.cells, **flat)


if __name__ == "__main__":
    main()
