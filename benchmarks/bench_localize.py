"""Localization: accuracy against the truth and the paper, stage times, peak memory, CSC vs SPORCO.

    python benchmarks/bench_localize.py            # 2048 x 2048, 100 cells
    python benchmarks/bench_localize.py --quick    # 1024 x 1024, 25 cells

Simulated frames (the paper's optics, 10 um cells at -40..40 um, >= 15 um
apart, 2e4-1e5 detected photons, rotated non-integer grid, camera noise)
with and without scattering are made once and cached. Each is localized by
lfmloc's default pipeline and by the paper's configuration (rank-1 SVD,
horizontal EPIs, positions on the grids), with the dictionary and patterns
built beforehand (they are cached on disk and shared by all frames). Times
are medians over ``--repeats`` runs; peak memory is traced in one extra run.
If ``benchmarks/pyolaf_images.py`` has cached frames made by pyolaf's
independent forward model, those are localized too.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).parent), str(Path(__file__).parents[1] / "reference")]
from _util import print_table  # noqa: E402

from lfmloc import localize as lz  # noqa: E402
from lfmloc.cache import cache_dir  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.forward.simulate import Camera, Scattering, random_scene, simulate  # noqa: E402
from lfmloc.localize import csc  # noqa: E402
from lfmloc.localize.detect import epi_signals, padded_length  # noqa: E402
from lfmloc.localize.evaluate import evaluate  # noqa: E402
from lfmloc.optics import Microscope  # noqa: E402

PAPER = {  # method.md section 7: RMSE x, y, z (um)
    "scattering": (2.23, 2.11, 1.69),  # multiple cells in scattering tissue
    "clear": (2.06, 2.12, 2.39),  # random lateral positions, non-scattering
}


def frame(scope: Microscope, side: int, n_cells: int, scattering: bool, seed: int):
    """A simulated frame and its truth, cached on disk."""
    key = f"bench_{side}_{n_cells}_{int(scattering)}_{seed}"
    path = cache_dir() / "bench" / f"{key}.npz"
    sized = scope.replace(sensor_shape_px=(side, side))
    grid = LensletGrid.from_optics(sized, rotation_deg=-1.32, offset_px=(0.31, -0.17))
    if path.exists():
        with np.load(path) as f:
            return f["raw"], f["truth"], sized, grid
    rng = np.random.default_rng(seed)
    scene = random_scene(sized, rng, n_cells, depth_range_um=(-40.0, 40.0))
    t = time.perf_counter()
    sim = simulate(
        sized,
        scene,
        rng,
        grid=grid,
        camera=Camera(),
        scattering=Scattering() if scattering else None,
        progress=True,
    )
    print(f"simulated {key} in {time.perf_counter() - t:.0f} s", flush=True)
    truth = np.column_stack([scene.x_um, scene.y_um, scene.z_um])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, raw=sim.raw, truth=truth)
    return sim.raw, truth, sized, grid


def run(raw, optics, grid, settings, models, repeats: int):
    times, res = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        res = lz.localize(raw, models, grid, Camera(), settings=settings, keep_intermediate=True)
        times.append(time.perf_counter() - t)
    tracemalloc.start()
    lz.localize(raw, models, grid, Camera(), settings=settings)
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return res, statistics.median(times), peak


def csc_versus_sporco(res: lz.Localization, models, settings) -> list[list]:
    """Our CSC and SPORCO's ConvBPDN on the frame's horizontal EPIs, at the same objective."""
    dic = models.dictionary
    sh, _ = epi_signals(res.foreground.data)
    h = dic.centre
    n = sh.shape[2]
    p = padded_length(n, h)
    s = np.zeros((sh.shape[0], sh.shape[1], p), np.float32)
    s[:, :, h : h + n] = sh
    atoms = dic.atoms.astype(np.float32)
    lam = res.csc_info["lam"]  # the weight the pipeline used on this frame
    t = []
    for _ in range(3):
        t0 = time.perf_counter()
        ours = csc.cbpdn(s, atoms, lam, tol=settings.csc_tol, max_iter=settings.csc_max_iter)
        t.append(time.perf_counter() - t0)
    f_ours = csc.objective(s, atoms, ours.coef, lam)
    rows = [
        [
            "lfmloc cbpdn (float32)",
            f"{statistics.median(t):.2f}",
            f"{f_ours:.6g}",
            "1.0",
            str(ours.iterations),
        ]
    ]
    try:
        from sporco.admm import cbpdn as scb
    except ImportError:
        return rows + [["SPORCO ConvBPDN", "not installed", "", "", ""]]
    # SPORCO: signals (L, C, B), dictionary (W, C, M); circular, atom sample 0 at the coefficient
    S = np.transpose(s.astype(np.float64), (2, 1, 0))
    D = np.transpose(dic.atoms.astype(np.float64), (2, 1, 0))
    target = f_ours * (1 + 1e-3)
    t_sp, f_sp, it = None, None, 0
    for iters in (50, 100, 200, 400, 800):
        opt = scb.ConvBPDN.Options(
            {
                "Verbose": False,
                "MaxMainIter": iters,
                "RelStopTol": 1e-9,
                "NonNegCoef": True,
                "AutoRho": {"Enabled": True},
            }
        )
        b = scb.ConvBPDN(D, S, lam, opt=opt, dimK=1, dimN=1)
        t0 = time.perf_counter()
        x = b.solve()
        dt = time.perf_counter() - t0
        x = np.asarray(x).reshape(p, 1, sh.shape[0], dic.n_atoms)  # (L, C=1, K=B, M)
        coef = np.roll(np.transpose(x[:, 0], (1, 2, 0)), h, axis=2)  # centre convention
        f = csc.objective(s.astype(np.float64), dic.atoms.astype(np.float64), coef, lam)
        t_sp, f_sp, it = dt, f, iters
        if f <= target:
            break
    reached = "" if f_sp <= target else " (did not reach)"
    rows.append(
        [
            "SPORCO ConvBPDN (float64)",
            f"{t_sp:.2f}",
            f"{f_sp:.6g}{reached}",
            f"{t_sp / statistics.median(t):.1f}",
            str(it),
        ]
    )
    return rows


def _metrics(ev) -> list[str]:
    return [
        f"{ev.recall:.3f}",
        f"{ev.precision:.3f}",
        f"{ev.rmse_x_um:.2f}, {ev.rmse_y_um:.2f}, {ev.rmse_z_um:.2f}",
    ]


def _bias(ev) -> str:
    return f"{ev.bias_x_um:+.2f}, {ev.bias_y_um:+.2f}, {ev.bias_z_um:+.2f}"


def pyolaf_frames() -> list[Path]:
    d = cache_dir() / "pyolaf_images"
    return sorted(d.glob("*.npz")) if d.exists() else []


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1024 x 1024, 25 cells")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args()
    scope = Microscope.preset("song2020")
    side, n_cells = (1024, 25) if args.quick else (2048, 100)
    settings = lz.Settings()
    paper = lz.paper_settings()
    t = time.perf_counter()
    models = lz.prepare(scope.replace(sensor_shape_px=(side, side)), settings, progress=True)
    t_models = time.perf_counter() - t
    print(f"dictionary and patterns (-60..60 um): {t_models:.1f} s (cached after the first run)")
    acc_rows, time_rows, out = [], [], {}
    first = None
    for scat in (False, True):
        raw, truth, sized, grid = frame(scope, side, n_cells, scat, args.seed)
        label = "scattering" if scat else "clear"
        for name, st in (("lfmloc", settings), ("paper config", paper)):
            res, dt, peak = run(raw, sized, grid, st, models, args.repeats)
            ev = evaluate(res.positions, truth)
            p = PAPER[label]
            acc_rows.append([label, name, *_metrics(ev), f"{p[0]}, {p[1]}, {p[2]}", _bias(ev)])
            tm = res.timings_s
            keys = ("rectify", "purify", "csc", "detect", "refine")
            stages = [f"{tm.get(k, 0):.2f}" for k in keys]
            time_rows.append([label, name, f"{dt:.1f}", *stages, f"{peak:.0f}"])
            out[f"{label}/{name}"] = {
                "eval": ev.to_dict(),
                "time_s": dt,
                "peak_mb": peak,
                "stages_s": tm,
            }
            if first is None and name == "lfmloc" and scat:
                first = res
    for path in pyolaf_frames():
        with np.load(path) as f:
            raw = f["raw"]
            truth = f["truth"][:, :3]
            grid = LensletGrid.from_dict(json.loads(str(f["grid"])))
            optics = Microscope.from_toml_string(str(f["optics"]))
        sized = optics.replace(sensor_shape_px=raw.shape)
        m = lz.prepare(sized, settings)
        for name, st in (("lfmloc", settings), ("paper config", paper)):
            res, dt, _ = run(raw, sized, grid, st, m, 1)
            ev = evaluate(res.positions, truth)
            acc_rows.append([f"pyolaf {path.stem}", name, *_metrics(ev), "", _bias(ev)])
            out[f"pyolaf/{path.stem}/{name}"] = {"eval": ev.to_dict()}
    print(f"\nAccuracy, {side} x {side} px, {n_cells} cells (gate 10 um)")
    print_table(
        acc_rows,
        [
            "frame",
            "method",
            "recall",
            "precision",
            "RMSE x, y, z (um)",
            "paper RMSE x, y, z",
            "bias x, y, z (um)",
        ],
    )
    print(f"\nTime per frame (median of {args.repeats}) and peak traced memory")
    print_table(
        time_rows,
        ["frame", "method", "total s", "rectify", "purify", "csc", "detect", "refine", "peak MB"],
    )
    if first is not None:
        print("\nCSC on the frame's horizontal EPIs (same lam, same objective)")
        rows = csc_versus_sporco(first, models, settings)
        print_table(rows, ["solver", "time s", "objective", "ratio vs ours", "iterations"])
        out["csc"] = rows
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))


if __name__ == "__main__":
    main()
