"""Benchmark of the wave-optics light-field PSF and the simulator.

Prints a table: time, peak traced memory and ratios for

1. lfmloc's pattern stack for the paper's optics: 81 depths from -40 to 40 um,
   5 x 5 sub-lenslet offsets (target < 60 s, < 4 GB);
2. pyolaf 0.2.1 computing the same offsets on a subset of those depths
   (``--pyolaf-depths``), at its default spacing (19 px per lenslet) and at the
   3x spacing where its patterns converge (57, binned 3 x 3), with lfmloc on
   the same depths in the same run, the per-depth ratio (target >= 20x at equal
   accuracy) and the agreement of the two models (relative L2 of the binned
   patterns); pyolaf's full 81-depth time is extrapolated from the subset;
3. a 2048 x 2048 raw image of 100 cells (target < 30 s), with a cold and a
   warm pattern cache.

Usage: ``python benchmarks/bench_psf.py [--repeats N] [--skip-pyolaf] [--quick]``
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).parent), str(Path(__file__).parents[1] / "reference")]
from _util import measure, print_table  # noqa: E402
from pyolaf_setup import pyolaf_point_pattern  # noqa: E402

from lfmloc import Microscope, forward  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.forward import simulate as sim  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=1, help="runs per measurement (median)")
    ap.add_argument("--skip-pyolaf", action="store_true")
    ap.add_argument("--pyolaf-depths", type=float, nargs="+", default=[-20.0, 0.0, 20.0])
    ap.add_argument("--quick", action="store_true", help="21 depths and a 512 px sensor")
    args = ap.parse_args()

    scope = Microscope.preset("song2020")
    depths = np.arange(-40.0, 41.0, 1.0)
    sensor = 2048
    n_cells = 100
    if args.quick:
        depths = np.arange(-40.0, 41.0, 4.0)
        sensor, n_cells = 512, 10
    rows = []
    cache_root = tempfile.mkdtemp(prefix="lfmloc-bench-")
    os.environ["LFMLOC_CACHE_DIR"] = cache_root

    # 1. our stack
    t, peak, stack = measure(
        lambda: forward.pattern_stack(scope, depths, 5, cache=False), repeats=args.repeats
    )
    rows.append(
        [f"lfmloc stack, {len(depths)} depths x 5x5 offsets", f"{t:.1f}", f"{peak:.0f}", "", ""]
    )
    t_ours_per_depth = t / len(depths)

    # 2. pyolaf on a subset
    if not args.skip_pyolaf:
        try:
            import pyolaf  # noqa: F401
        except ImportError:
            print("pyolaf is not installed (pip install pyolaf==0.2.1); skipping it")
        else:
            offsets = forward.lattice_offsets_um(scope, 5)
            for spacing in (19, 57):
                # pyolaf's quarter symmetry: whole-pixel shifts for |offset| in 0, 1, 2 um
                px_um = scope.lenslet_pitch_specimen_um / spacing
                quarter = sorted({round(abs(o) / px_um) for o in offsets})
                shifts = [(a, b) for a in quarter for b in quarter if (a, b) != (0, 0)]
                times, ours_t, errs = [], [], []
                for z in args.pyolaf_depths:
                    t0 = time.perf_counter()
                    theirs = pyolaf_point_pattern(scope, z, spacing, 7, shifts_px=shifts)
                    times.append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    forward.pattern_stack(scope, np.array([z]), 5, cache=False)
                    ours_t.append(time.perf_counter() - t0)
                    nl = theirs.shape[0] // scope.rectified_pixels_per_lenslet
                    a, _ = forward.point_pattern(scope, 0.0, 0.0, z, n_lenslets=nl, obliquity=True)
                    a = a / a.sum()
                    errs.append(np.linalg.norm(a - theirs) / np.linalg.norm(theirs))
                per = float(np.mean(times))
                ours_per = float(np.mean(ours_t))
                rows.append(
                    [
                        f"pyolaf {spacing} px/lenslet, per depth (mean of {len(times)})",
                        f"{per:.1f}",
                        "",
                        f"{per / ours_per:.0f}x slower",
                        "L2 vs ours: " + ", ".join(f"{e:.3f}" for e in errs),
                    ]
                )
                rows.append(
                    [
                        f"pyolaf {spacing} px, {len(depths)} depths (extrapolated)",
                        f"{per * len(depths):.0f}",
                        "",
                        f"{per / t_ours_per_depth:.0f}x",
                        "",
                    ]
                )
                rows.append(["lfmloc on the same depths, per depth", f"{ours_per:.2f}", "", "", ""])

    # 3. a raw image
    rng = np.random.default_rng(1)
    optics = scope.replace(sensor_shape_px=(sensor, sensor))
    scene = sim.random_scene(optics, rng, n_cells, depth_range_um=(-40, 40))
    grid = LensletGrid.from_optics(optics, -1.32, (0.31, -0.17))
    os.environ["LFMLOC_CACHE_DIR"] = tempfile.mkdtemp(prefix="lfmloc-bench-sim-")

    def run():
        return sim.simulate(
            scope,
            scene,
            np.random.default_rng(2),
            grid=grid,
            sensor_shape_px=(sensor, sensor),
            camera=sim.Camera(),
            scattering=sim.Scattering(),
        )

    t_cold, peak_cold, _ = measure(run)
    t_warm, peak_warm, _ = measure(run, repeats=args.repeats)
    label = f"raw {sensor}x{sensor}, {n_cells} cells, scattering"
    rows.append([label + ", cold cache", f"{t_cold:.1f}", f"{peak_cold:.0f}", "", ""])
    rows.append([label + ", warm cache", f"{t_warm:.1f}", f"{peak_warm:.0f}", "", ""])

    print()
    print(f"lfmloc bench_psf  ({time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores)")
    print_table(rows, ["stage", "time (s)", "peak (MB)", "ratio", "notes"])


if __name__ == "__main__":
    main()
