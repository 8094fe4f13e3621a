"""Crowded small cells: recall, precision and RMSE against the number of cells in a ganglion.

    python benchmarks/bench_crowded.py                      # 5 .. 100 cells
    python benchmarks/bench_crowded.py --cells 5 20 --seed 3

Simulated frames of the instrument in ``instrument_40x_095_air.toml`` (40x /
NA 0.95 air, 3.75 um lenslets at the specimen, 15 px per lenslet, micro-images
filling the pitch): cells of radius 1-2 um packed into a ball (a ganglion, 30
um across by default) at the frame's centre, no two closer than their radii
plus a gap, each of a detected brightness drawn uniformly in ``--photons``,
over a uniform background of ``--background`` photons per pixel, with Poisson
and read noise. Every frame is localized by lfmloc's pipeline with the models
for these cells: balls of ``--radius-um`` (fitted in 0.4-1.6 of it), the depth
range kept to what the ganglion needs, and ``merge_um`` scaled to the cells'
size. Frames are cached on disk; the models are built once per instrument and
cached too.

Printed: one row per cell count (recall, precision, RMSE x, y, z within
``--gate-um``, the true cells' median nearest-neighbour distance, candidates and
time), the largest count at which recall and precision both stay at or above
``--good``, and for the densest frame where the cells are lost: true cells
without a candidate near them, candidates shared by several true cells
(neighbours merged by the detection), and the fits the acceptance rejects, by
reason.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path[:0] = [str(Path(__file__).parent)]
from _util import print_table  # noqa: E402

from lfmloc import localize as lz  # noqa: E402
from lfmloc.cache import cache_dir  # noqa: E402
from lfmloc.decode.grid import LensletGrid, sensor_px_to_specimen  # noqa: E402
from lfmloc.forward.simulate import Camera, Scene, simulate  # noqa: E402
from lfmloc.localize.detect import detect  # noqa: E402
from lfmloc.localize.evaluate import evaluate  # noqa: E402
from lfmloc.localize.refine import refine  # noqa: E402
from lfmloc.optics import Microscope  # noqa: E402

INSTRUMENT = Path(__file__).parent / "instrument_40x_095_air.toml"


def ganglion(
    rng: np.random.Generator,
    n_cells: int,
    diameter_um: float,
    radius_range_um: tuple[float, float],
    photons: tuple[float, float],
    gap_um: float,
) -> Scene:
    """``n_cells`` balls inside a ball of ``diameter_um`` centred at the origin (z = 0 the
    native plane), none closer to another than the sum of their radii plus ``gap_um``."""
    half = diameter_um / 2.0
    pos: list[np.ndarray] = []
    radii: list[float] = []
    tries = 0
    while len(pos) < n_cells:
        tries += 1
        if tries > 200_000:
            raise SystemExit(
                f"cannot pack {n_cells} cells into a {diameter_um:g} um ball with a "
                f"{gap_um:g} um gap; use fewer cells or a larger --diameter-um"
            )
        r = float(rng.uniform(*radius_range_um))
        p = rng.uniform(-half, half, 3)
        if np.linalg.norm(p) > half - r:
            continue
        if pos and np.min(np.linalg.norm(np.array(pos) - p, axis=1) - np.array(radii)) < r + gap_um:
            continue
        pos.append(p)
        radii.append(r)
    q = np.array(pos)
    return Scene(q[:, 0], q[:, 1], q[:, 2], np.array(radii), rng.uniform(*photons, n_cells))


def frame(scope: Microscope, grid: LensletGrid, args, n_cells: int, camera: Camera):
    """A simulated frame of ``n_cells`` and its truth (n, 3), cached on disk."""
    key = (
        f"crowded_{scope.sensor_shape_px[0]}_{n_cells}_{args.seed}_{args.diameter_um:g}_"
        f"{args.cell_radius_um[0]:g}-{args.cell_radius_um[1]:g}_{args.photons[0]:g}-"
        f"{args.photons[1]:g}_{args.background:g}_{args.gap_um:g}"
    )
    path = cache_dir() / "bench" / f"{key}.npz"
    if path.exists():
        with np.load(path) as f:
            return f["raw"], f["truth"]
    rng = np.random.default_rng([args.seed, n_cells])
    scene = ganglion(rng, n_cells, args.diameter_um, tuple(args.cell_radius_um),
                     tuple(args.photons), args.gap_um)  # fmt: skip
    t = time.perf_counter()
    sim = simulate(scope, scene, rng, grid=grid, camera=None)
    expected = sim.expected.astype(np.float64) + args.background
    raw = camera.record(expected.astype(np.float32), rng)
    print(f"simulated {n_cells} cells in {time.perf_counter() - t:.0f} s", flush=True)
    truth = np.column_stack([scene.x_um, scene.y_um, scene.z_um])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, raw=raw, truth=truth)
    return raw, truth


def nearest_neighbour_um(truth: np.ndarray) -> float:
    """Median distance (um) from a true cell to its nearest neighbour."""
    if len(truth) < 2:
        return float("nan")
    d, _ = cKDTree(truth).query(truth, k=2)
    return float(np.median(d[:, 1]))


def _sensor_um(lf, row_lenslet: np.ndarray, col_lenslet: np.ndarray) -> np.ndarray:
    """Sensor-frame (x, y) um of fractional light-field lenslet indices, shape (n, 2)."""
    k = np.asarray(row_lenslet, float) + lf.first_lenslet[0]
    l = np.asarray(col_lenslet, float) + lf.first_lenslet[1]
    x, y = sensor_px_to_specimen(lf.optics, *lf.grid.lenslet_to_sensor(k, l))
    return np.column_stack([x, y])


def _near(points: np.ndarray, truth: np.ndarray, gate_um: float) -> int:
    """True cells with a point within ``gate_um`` (3D)."""
    if not len(points):
        return 0
    d, _ = cKDTree(points).query(truth)
    return int(np.sum(d <= gate_um))


def diagnose(res: lz.Localization, truth: np.ndarray, models, settings, camera, gate_um: float):
    """Where the true cells of one frame are lost: at the detection's peaks, in its
    suppression of neighbouring peaks, or in the acceptance of the fits (each fit of the
    candidates counted under the first rule it fails)."""
    lf, cands, dic = res.lightfield, res.candidates, res.dictionary
    sigma = res.csc_info["sigma_epi"]
    min_photons = (
        settings.detect_sigma_used
        * sigma
        / float(np.median(np.where(dic.norms > 0, dic.norms, 1.0)))
    )
    peaks = detect(res.coef_h, res.coef_v, dic.depths_um, settings.threshold, min_photons,
                   merge_lenslets=0.0, merge_um=0.0)  # fmt: skip
    peak_pos = np.column_stack([_sensor_um(lf, peaks.row_lenslet, peaks.col_lenslet), peaks.z_um])
    cand_pos = np.column_stack([_sensor_um(lf, cands.row_lenslet, cands.col_lenslet), cands.z_um])
    fits = refine(lf, cands, models, settings, camera.read_variance_photons) if len(cands) else []
    pitch = lf.optics.lenslet_pitch_specimen_um
    if fits:
        fitted = np.column_stack([
            _sensor_um(lf, np.array([f.y_lenslet_um for f in fits]) / pitch - lf.first_lenslet[0],
                       np.array([f.x_lenslet_um for f in fits]) / pitch - lf.first_lenslet[1]),
            [f.z_um for f in fits],
        ])  # fmt: skip
        d, idx = cKDTree(fitted).query(truth)
        found = d <= gate_um
        counts = np.bincount(idx[found], minlength=len(fits))
        shared, n_shared = int(np.sum(counts > 1)), int(counts[counts > 1].sum())
    else:
        fitted, found, shared, n_shared = np.zeros((0, 3)), np.zeros(len(truth), bool), 0, 0
    g = f"{gate_um:g} um"
    rows = [
        ["true cells", str(len(truth))],
        ["peaks of the detection score (no suppression) / true cells within " + g,
         f"{len(peaks)} / {_near(peak_pos, truth, gate_um)}"],
        ["candidates after suppression (2 lenslets, 8 um) / true cells within " + g,
         f"{len(cands)} / {_near(cand_pos, truth, gate_um)}"],
        ["fitted candidates / true cells within " + g, f"{len(fits)} / {int(found.sum())}"],
        ["fits nearest to 2+ true cells (the cells they stand for)", f"{shared} ({n_shared})"],
    ]  # fmt: skip
    edge = 0.25 * settings.depth_step_um
    nodes = settings.radius_nodes_um
    grown = nodes[-1] - 0.5 if settings.fits_radius else np.inf
    reasons = dict.fromkeys(("score below min_snr", "explained below min_explained",
                             "radius at the upper bound, blob-like",
                             "depth at the range's edge"), 0)  # fmt: skip
    for f in fits:
        if not (f.snr >= settings.min_snr and f.brightness > 0):
            reasons["score below min_snr"] += 1
        elif f.explained < settings.min_explained:
            reasons["explained below min_explained"] += 1
        elif f.radius_um > grown and f.blob_delta < settings.min_snr**2:
            reasons["radius at the upper bound, blob-like"] += 1
        elif not settings.depth_min_um + edge < f.z_um < settings.depth_max_um - edge:
            reasons["depth at the range's edge"] += 1
    passed = len(fits) - sum(reasons.values())
    rows += [[f"fits rejected: {k}", str(v)] for k, v in reasons.items()]
    rows.append(["fits passing every test (before merging)", str(passed)])
    rows.append([f"merged into a brighter fit (within {settings.merge_um:g} um)",
                 str(passed - len(res))])  # fmt: skip
    if fits:
        q = np.percentile([f.explained for f in fits], [10, 50, 90])
        rows.append(["explained fraction of the fits (10 / 50 / 90 %)",
                     " / ".join(f"{v:.2f}" for v in q)])  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[5, 10, 20, 40, 80, 100])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--optics", default=str(INSTRUMENT), help="instrument TOML")
    ap.add_argument("--lenslets", type=int, default=40, help="frame side in lenslets")
    ap.add_argument("--diameter-um", type=float, default=30.0, help="the ganglion's diameter")
    ap.add_argument("--cell-radius-um", type=float, nargs=2, default=[1.0, 2.0])
    ap.add_argument("--gap-um", type=float, default=0.5, help="least gap between cells")
    ap.add_argument(
        "--photons",
        type=float,
        nargs=2,
        default=[1e4, 5e4],
        help="detected photons per cell (uniform range)",
    )
    ap.add_argument("--background", type=float, default=2.0, help="photons per pixel")
    ap.add_argument("--radius-um", type=float, default=1.5, help="r* of the models")
    ap.add_argument("--depths-um", type=float, nargs=2, default=[-20.0, 20.0])
    ap.add_argument("--merge-um", type=float, default=2.0)
    ap.add_argument("--detect-rounds", type=int, default=1, help="Settings.detect_rounds")
    ap.add_argument("--gate-um", type=float, default=3.0, help="match distance")
    ap.add_argument("--good", type=float, default=0.9, help="recall and precision that work")
    args = ap.parse_args()

    side = args.lenslets * 15
    scope = Microscope.from_toml(args.optics).replace(sensor_shape_px=(side, side))
    p = scope.pixels_per_lenslet
    if abs(p - round(p)) > 1e-9:
        raise SystemExit(f"the optics have {p:.3f} px per lenslet; this benchmark wants whole")
    grid = LensletGrid((p, p), 0.0, ((side - 1) / 2.0, (side - 1) / 2.0)).recentred((side, side))
    settings = lz.Settings(radius_um=args.radius_um, small_radius_um=None,
                           depth_min_um=args.depths_um[0], depth_max_um=args.depths_um[1],
                           merge_um=args.merge_um, detect_rounds=args.detect_rounds)  # fmt: skip
    camera = Camera()
    t = time.perf_counter()
    models = lz.prepare(scope, settings, progress=True, log=print)
    print(f"models ({args.depths_um[0]:g}..{args.depths_um[1]:g} um, r* {args.radius_um:g} um, "
          f"radius nodes {settings.radius_nodes_um}): {time.perf_counter() - t:.0f} s")  # fmt: skip
    rows, results = [], {}
    for n in args.cells:
        raw, truth = frame(scope, grid, args, n, camera)
        t = time.perf_counter()
        res = lz.localize(raw, models, grid, camera, keep_intermediate=True)
        dt = time.perf_counter() - t
        ev = evaluate(res.positions, truth, max_dist_um=args.gate_um)
        results[n] = (res, truth, ev)
        rows.append([
            str(n), f"{nearest_neighbour_um(truth):.1f}", str(len(res.candidates)), str(len(res)),
            f"{ev.recall:.2f}", f"{ev.precision:.2f}",
            f"{ev.rmse_x_um:.2f}, {ev.rmse_y_um:.2f}, {ev.rmse_z_um:.2f}",
            f"{res.correlation.get('cells', float('nan')):.3f}", f"{dt:.0f}",
        ])  # fmt: skip
    print(f"\n{args.diameter_um:g} um ganglion, cells of radius {args.cell_radius_um[0]:g}-"
          f"{args.cell_radius_um[1]:g} um, {args.photons[0]:.0e}-{args.photons[1]:.0e} photons, "
          f"background {args.background:g} photons/px, {side} x {side} px, seed {args.seed}, "
          f"gate {args.gate_um:g} um")  # fmt: skip
    print_table(rows, ["cells", "NN um", "candidates", "found", "recall", "precision",
                       "RMSE x, y, z (um)", "model corr", "s"])  # fmt: skip
    ok = {n: min(results[n][2].recall, results[n][2].precision) >= args.good for n in args.cells}
    good = [n for n in args.cells if ok[n]]
    first_bad = next((n for n in args.cells if n not in good), None)
    if first_bad is None:
        print(f"\nrecall and precision >= {args.good:g} at every count up to {args.cells[-1]}")
    else:
        last = max([n for n in good if n < first_bad], default=None)
        upto = f"up to {last} cells" if last is not None else "at no count"
        print(f"\nrecall and precision >= {args.good:g} {upto}; not at {first_bad} cells")
    worst = min(args.cells, key=lambda n: (results[n][2].recall, -n))
    res, truth, _ = results[worst]
    print(f"\nWhere the cells are lost ({worst} cells)")
    print_table(diagnose(res, truth, models, settings, camera, args.gate_um), ["", "count"])


if __name__ == "__main__":
    main()
