"""Traces against photons and cell density, end to end with the command line.

    python benchmarks/traces_sweep.py                      # 5 recordings, 512 x 512 px, 200 frames
    python benchmarks/traces_sweep.py --quick              # 1 recording, 256 x 256 px, 50 frames
    python benchmarks/traces_sweep.py --photons 1.5e4 --cells 16 --frames 100 --json out.json
    python benchmarks/traces_sweep.py --work /tmp/sweep          # keep the tables and logs
    python benchmarks/traces_sweep.py --work /tmp/sweep --keep   # and the recordings too
    python benchmarks/traces_sweep.py --background-ratio 0       # halos without background
    python benchmarks/traces_sweep.py --no-scattering            # a clear specimen

For every condition a recording is made as a user would make it, with
``lfmloc simulate --frames N`` (the paper's optics, song2020; a square sensor
of ``--sensor-px``; 10 um cells, depths ``--depth-range-um`` (-15..15 um), at
least 15 um apart (simulate's default), all of the same baseline brightness
(``--brightness-photons P P``: P detected photons per cell per frame at
baseline, ballistic and scattered light together); Poisson spikes at
``--spike-rate-hz`` through the GCaMP6f-like kernel at 20 Hz; ``--scattering``
with its background set as bright as the cells in total: ``--background-photons-per-px``
= ``--background-ratio`` x cells x P / pixels, which simulate scales to be the
background's mean photons per camera pixel over the sensor, so that the
background's photons per frame are ``ratio`` x the cells' at baseline (its slow
drift, simulate's default 10 % on 10 s, left as it is); the grid rotated by
0.7 deg; camera noise per frame). Then ``lfmloc traces`` is run on ``raw.tif``
with the grid of ``grid.json`` (positions found from the recording's mean
image, not the truth; ``--depths-um -20 20 1 --offset-adu 100``), each command
in its own process, and its ``cells.csv`` is matched to ``truth.csv`` one to
one within ``--max-dist-um`` (5 um, 3D; :func:`lfmloc.localize.evaluate.evaluate`,
what ``lfmloc evaluate`` does). Per condition it reports cells true / found,
recall, precision, RMSE x / y / z of the matched positions, the median and the
worst (min) Pearson correlation of each matched cell's ``traces.csv`` column
with its ``truth_traces.csv`` column (over every frame), and the seconds of the
two commands. Below the table it lists, for each condition, the true cells not
found, the found cells matching none, and every matched cell below
``--report-below`` (0.95) with what might explain it: its photons, depth,
distance to its nearest true neighbour and to the field's edge.

The conditions are the photon sweep (``--photons`` at ``--cells-at-photons``
cells) and the density sweep (``--cells`` at ``--photons-at-cells``), the
condition they share run once. Every recording uses the same ``--seed``
(printed): the photon sweep's recordings then have the same cells, spikes,
background and drift (their expected images the same up to scale), and a
denser recording's first cells are the sparser one's (the simulator places
them in turn). Each recording's ``raw.tif`` (100 MB at the defaults) is
deleted once its traces are done unless ``--keep``; the tables and logs stay in
``--work`` when it is given (a temporary folder, removed, otherwise). At the
defaults the largest process (a simulation or a traces run) peaked at about
0.5 GB, and the sweep took 4.5 minutes on 2 cores with the cache filled.

The simulated frames share the fit's own forward model (an inverse crime): this
is a validation of the pipeline on its own model, not a set to tune it on.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).parent)]
from _util import match_recording, print_table  # noqa: E402

from lfmloc import io as lio  # noqa: E402
from lfmloc.optics import Microscope  # noqa: E402

_RUN = "import sys; from lfmloc.cli import main; sys.exit(main(sys.argv[1:]))"


def _lfmloc(args: list[str], log: Path) -> float:
    """``lfmloc ARGS`` in its own process (this interpreter), output to ``log``; seconds."""
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        rc = subprocess.call(
            [sys.executable, "-c", _RUN, *args], stdout=fh, stderr=subprocess.STDOUT
        )
    if rc != 0:
        raise SystemExit(
            f"lfmloc {' '.join(args)} failed ({rc}); see {log}:\n" + log.read_text()[-2000:]
        )
    return time.perf_counter() - t0


def conditions(a: argparse.Namespace) -> list[tuple[float, int]]:
    """(photons, cells) of the photon sweep, then the density sweep, each once."""
    out: list[tuple[float, int]] = []
    for cond in [(p, a.cells_at_photons) for p in a.photons] + [
        (a.photons_at_cells, n) for n in a.cells
    ]:
        if cond not in out:
            out.append(cond)
    return out


def run_condition(a, photons: float, n_cells: int, work: Path) -> dict:
    rec = work / f"p{photons:g}_n{n_cells}"
    n_px = a.sensor_px * a.sensor_px
    bg = 0.0 if a.no_scattering else a.background_ratio * n_cells * photons / n_px
    scat = (
        ["--no-scattering"]
        if a.no_scattering
        else ["--scattering", "--background-photons-per-px", f"{bg:.6g}"]
    )
    sim = [
        "simulate",
        "--out",
        str(rec),
        "--sensor-px",
        str(a.sensor_px),
        "--n-cells",
        str(n_cells),
        "--depth-range-um",
        str(a.depth_range_um[0]),
        str(a.depth_range_um[1]),
        "--brightness-photons",
        f"{photons:g}",
        f"{photons:g}",
        *scat,
        "--frames",
        str(a.frames),
        "--frame-rate-hz",
        "20",
        "--spike-rate-hz",
        f"{a.spike_rate_hz:g}",
        "--seed",
        str(a.seed),
        "--rotation-deg",
        "0.7",
        "--force",
        "--quiet",
    ]
    tr = [
        "traces",
        str(rec / "raw.tif"),
        "--grid",
        str(rec / "grid.json"),
        "--depths-um",
        "-20",
        "20",
        "1",
        "--offset-adu",
        "100",
        "--frame-rate-hz",
        "20",
        "--out",
        str(rec / "tr"),
        "--force",
        "--quiet",
    ]
    print(
        f"\n== {photons:g} photons/cell/frame, {n_cells} cells, seed {a.seed}, background "
        f"{bg:.4g} photons/px",
        flush=True,
    )
    print("   lfmloc " + " ".join(sim), flush=True)
    t_sim = _lfmloc(sim, work / f"{rec.name}_simulate.log")
    print("   lfmloc " + " ".join(tr), flush=True)
    t_tr = _lfmloc(tr, work / f"{rec.name}_traces.log")
    if not a.keep:  # 100 MB a recording at 512 px and 200 frames: one on disk at a time
        (rec / "raw.tif").unlink()

    m = match_recording(rec, rec / "tr", a.max_dist_um)
    truth, cells, tt, got, q, p = (
        m[k] for k in ("truth", "cells", "truth_traces", "traces", "q", "p")
    )
    ev, ei, ti = m["ev"], m["ei"], m["ti"]
    side = lio.read_json(rec / "tr" / "traces.json")

    # geometry of each true cell: nearest true neighbour (3D, lateral), distance to the edge
    scope = Microscope.preset("song2020")
    half = a.sensor_px * scope.pixel_size_specimen_um / 2.0
    d3 = np.linalg.norm(q[:, None] - q[None], axis=2)
    dl = np.linalg.norm(q[:, None, :2] - q[None, :, :2], axis=2)
    np.fill_diagonal(d3, np.inf)
    np.fill_diagonal(dl, np.inf)
    edge = half - np.max(np.abs(q[:, :2]), axis=1)
    truth_total = np.column_stack([tt[f"cell_{i}"] for i in range(len(q))]).sum(axis=1)
    bg_total = bg * n_px
    per_cell = []
    for i in range(len(q)):
        row = {
            "truth": i,
            "x_um": q[i, 0],
            "y_um": q[i, 1],
            "z_um": q[i, 2],
            "nearest_um": float(d3[i].min()),
            "nearest_lateral_um": float(dl[i].min()),
            "edge_um": float(edge[i]),
            "found": None,
            "dist_um": None,
            "correlation": None,
        }
        k = np.nonzero(ti == i)[0]
        if len(k):
            j = int(ei[k[0]])
            cid = int(cells["id"][j])
            x, y = got[f"cell_{cid}"], tt[f"cell_{i}"]
            ok = np.isfinite(x)
            r = float(np.corrcoef(x[ok], y[ok])[0, 1]) if y[ok].std() > 0 else float("nan")
            row.update(
                found=cid,
                dist_um=float(np.linalg.norm(p[j] - q[i])),
                correlation=r,
                found_brightness=float(cells["brightness"][j]),
            )
        per_cell.append(row)
    unmatched = sorted(set(range(len(p))) - set(ei.tolist()))
    false = []
    for j in unmatched:
        dn = np.linalg.norm(q - p[j], axis=1)
        false.append(
            {
                "found": int(cells["id"][j]),
                "x_um": p[j, 0],
                "y_um": p[j, 1],
                "z_um": p[j, 2],
                "brightness": float(cells["brightness"][j]),
                "nearest_truth": int(dn.argmin()),
                "nearest_truth_um": float(dn.min()),
            }
        )
    r = np.array([c["correlation"] for c in per_cell if c["correlation"] is not None], float)
    r = r[np.isfinite(r)]
    result = {
        "photons": photons,
        "cells": n_cells,
        "seed": a.seed,
        "background_photons_per_px": bg,
        "background_to_cells_at_baseline": bg_total / (n_cells * photons),
        "background_to_cells_mean": float(bg_total / truth_total.mean()),
        "true": ev.n_true,
        "found": ev.n_estimated,
        "tp": ev.tp,
        "recall": ev.recall,
        "precision": ev.precision,
        "rmse_x_um": ev.rmse_x_um,
        "rmse_y_um": ev.rmse_y_um,
        "rmse_z_um": ev.rmse_z_um,
        "corr_median": float(np.median(r)) if len(r) else float("nan"),
        "corr_min": float(np.min(r)) if len(r) else float("nan"),
        "simulate_s": t_sim,
        "traces_s": t_tr,
        "traces_timings": side.get("timings"),
        "failed_frames": len(side["failed_frames"]),
        "per_cell": per_cell,
        "false_cells": false,
        "simulate_command": "lfmloc " + " ".join(sim),
        "traces_command": "lfmloc " + " ".join(tr),
    }
    print(
        f"   {ev.tp}/{ev.n_true} found, {ev.fp} false; traces median "
        f"{result['corr_median']:.3f}, min {result['corr_min']:.3f}; simulate {t_sim:.0f} s, "
        f"traces {t_tr:.0f} s",
        flush=True,
    )
    return result


def _sci(v: float) -> str:
    """5e3, 1.5e4 (not 5e+03)."""
    return f"{v:.3g}".replace("e+0", "e").replace("e+", "e")


def _f(v, fmt: str) -> str:
    return "-" if v is None or not np.isfinite(v) else format(v, fmt)


def report(results: list[dict], below: float) -> None:
    rows = [
        [
            _sci(r["photons"]),
            r["cells"],
            r["seed"],
            f"{r['background_photons_per_px']:.3g}",
            f"{r['true']} / {r['found']}",
            _f(r["recall"], ".3f"),
            _f(r["precision"], ".3f"),
            f"{_f(r['rmse_x_um'], '.2f')} / {_f(r['rmse_y_um'], '.2f')} / "
            f"{_f(r['rmse_z_um'], '.2f')}",
            _f(r["corr_median"], ".3f"),
            _f(r["corr_min"], ".3f"),
            f"{r['simulate_s']:.0f} + {r['traces_s']:.0f}",
        ]
        for r in results
    ]
    print()
    print_table(
        rows,
        [
            "photons",
            "cells",
            "seed",
            "bg ph/px",
            "true / found",
            "recall",
            "precision",
            "RMSE x / y / z (um)",
            "r median",
            "r min",
            "s (simulate + traces)",
        ],
    )
    for r in results:
        lines = []
        for c in r["per_cell"]:
            why = (
                f"z {c['z_um']:+.1f} um, nearest cell {c['nearest_um']:.1f} um "
                f"({c['nearest_lateral_um']:.1f} lateral), edge {c['edge_um']:.1f} um"
            )
            if c["found"] is None:
                lines.append(f"  missed true {c['truth']}: {why}")
            elif c["correlation"] is not None and not c["correlation"] >= below:
                lines.append(
                    f"  true {c['truth']} (found {c['found']}, {c['dist_um']:.2f} um off, "
                    f"{c['found_brightness']:.3g} ph): r {c['correlation']:.3f}; {why}"
                )
        for f in r["false_cells"]:
            lines.append(
                f"  false found {f['found']}: z {f['z_um']:+.1f} um, "
                f"{f['brightness']:.3g} ph/frame, nearest true {f['nearest_truth']} at "
                f"{f['nearest_truth_um']:.1f} um"
            )
        if lines:
            print(f"\n{_sci(r['photons'])} photons, {r['cells']} cells:")
            print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[1:]),
    )
    ap.add_argument(
        "--photons",
        type=float,
        nargs="+",
        default=None,
        help="photon sweep: detected photons per cell per frame at baseline "
        "(default 5e3 1.5e4 5e4)",
    )
    ap.add_argument(
        "--cells-at-photons", type=int, default=None, help="cells of the photon sweep (default 16)"
    )
    ap.add_argument(
        "--cells",
        type=int,
        nargs="+",
        default=None,
        help="density sweep: cells in the field (default 8 16 32)",
    )
    ap.add_argument(
        "--photons-at-cells", type=float, default=1.5e4, help="photons of the density sweep"
    )
    ap.add_argument(
        "--background-ratio",
        type=float,
        default=1.0,
        help="background's photons per frame / the cells' at baseline",
    )
    ap.add_argument("--sensor-px", type=int, default=None, help="sensor side (default 512)")
    ap.add_argument("--frames", type=int, default=None, help="frames at 20 Hz (default 200)")
    ap.add_argument("--spike-rate-hz", type=float, default=1.0)
    ap.add_argument("--depth-range-um", type=float, nargs=2, default=[-15.0, 15.0])
    ap.add_argument("--seed", type=int, default=12, help="seed of every recording")
    ap.add_argument("--max-dist-um", type=float, default=5.0, help="matching gate (um, 3D)")
    ap.add_argument(
        "--report-below",
        type=float,
        default=0.95,
        help="list the matched cells whose correlation is below this",
    )
    ap.add_argument(
        "--quick",
        action="store_true",
        help="defaults of a short check: 256 px, 50 frames, 4 cells at 1.5e4",
    )
    ap.add_argument(
        "--work",
        type=Path,
        default=None,
        help="folder of the recordings and logs (default a temporary one)",
    )
    ap.add_argument(
        "--no-scattering",
        action="store_true",
        help="a clear specimen instead: no halos, no background (a diagnostic)",
    )
    ap.add_argument(
        "--keep",
        action="store_true",
        help="keep each recording's raw.tif (deleted once its traces are "
        "done otherwise) and the temporary --work",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the results here too")
    a = ap.parse_args()
    q = a.quick
    a.photons = a.photons or ([1.5e4] if q else [5e3, 1.5e4, 5e4])
    a.cells_at_photons = a.cells_at_photons or (4 if q else 16)
    a.cells = a.cells or ([4] if q else [8, 16, 32])
    a.sensor_px = a.sensor_px or (256 if q else 512)
    a.frames = a.frames or (50 if q else 200)

    work = a.work or Path(tempfile.mkdtemp(prefix="traces_sweep_"))
    work.mkdir(parents=True, exist_ok=True)
    conds = conditions(a)
    print(
        f"{len(conds)} recordings of {a.sensor_px} x {a.sensor_px} px, {a.frames} frames at "
        f"20 Hz, {a.spike_rate_hz:g} spikes/s, depths {a.depth_range_um[0]:g}..."
        f"{a.depth_range_um[1]:g} um, seed {a.seed}, background {a.background_ratio:g} x the "
        f"cells' photons at baseline, match within {a.max_dist_um:g} um; in {work}"
    )
    t0 = time.perf_counter()
    try:
        results = [run_condition(a, p, n, work) for p, n in conds]
    finally:
        if not (a.keep or a.work):
            shutil.rmtree(work, ignore_errors=True)
    total = time.perf_counter() - t0
    report(results, a.report_below)
    print(f"\nwall time {total:.0f} s")
    if a.json:
        a.json.write_text(
            lio.dumps(
                {
                    "settings": {
                        k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()
                    },
                    "wall_s": total,
                    "results": results,
                }
            )
        )
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
