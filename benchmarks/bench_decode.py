"""Benchmark of decoding: calibrate, rectify and purify a 2048 x 2048 frame.

Prints time (median of ``--repeats``) and peak traced memory per stage:
calibration from a white image, rectification into L[i, j, k, l] (target with
calibration: < 2 s), rank-1 SVD purification (target < 5 s) and robust PCA.
The frames are simulated once (cells on the pixel grid, which does not change
the timings) with the paper's optics and a grid rotated by -1.32 deg.

Usage: ``python benchmarks/bench_decode.py [--repeats N] [--sensor-px 2048]``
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

from lfmloc import Microscope  # noqa: E402
from lfmloc.decode.calibrate import calibrate_grid  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.decode.lightfield import rectify  # noqa: E402
from lfmloc.decode.purify import purify_rpca, purify_svd  # noqa: E402
from lfmloc.forward import simulate as sim  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sensor-px", type=int, default=2048)
    args = ap.parse_args()
    os.environ.setdefault("LFMLOC_CACHE_DIR", tempfile.mkdtemp(prefix="lfmloc-bench-"))
    n = args.sensor_px
    optics = Microscope.preset().replace(sensor_shape_px=(n, n))
    truth = LensletGrid.from_optics(optics, -1.32, (0.31, -0.17))
    rng = np.random.default_rng(1)
    white = sim.white_image(optics, truth, rng, camera=sim.Camera()).astype(float)
    scene = sim.random_scene(optics, rng, 20, depth_range_um=(-30, 30))
    raw = (
        sim.simulate(
            optics,
            scene,
            rng,
            grid=truth,
            camera=sim.Camera(),
            scattering=sim.Scattering(background_photons_per_px=50.0),
            cell_level="pixel",
        ).raw.astype(float)
        - 100.0
    )

    rows = []
    t_cal, m_cal, (grid, _) = measure(lambda: calibrate_grid(white, optics), args.repeats)
    rows.append(["calibrate (white image)", f"{t_cal:.2f}", f"{m_cal:.0f}", ""])
    t_rect, m_rect, lf = measure(lambda: rectify(raw, optics, grid), args.repeats)
    rows.append(
        [
            "rectify -> L[i, j, k, l] " + "x".join(map(str, lf.shape)),
            f"{t_rect:.2f}",
            f"{m_rect:.0f}",
            "",
        ]
    )
    rows.append(
        [
            "decoding total (calibrate + rectify)",
            f"{t_cal + t_rect:.2f}",
            "",
            "target < 2 s: " + ("met" if t_cal + t_rect < 2 else "missed"),
        ]
    )
    t_svd, m_svd, _ = measure(lambda: purify_svd(lf, 1), args.repeats)
    rows.append(
        [
            "purify, rank-1 SVD",
            f"{t_svd:.2f}",
            f"{m_svd:.0f}",
            "target < 5 s: " + ("met" if t_svd < 5 else "missed"),
        ]
    )
    t_rp, m_rp, _ = measure(lambda: purify_rpca(lf), 1)
    rows.append(
        [
            "purify, robust PCA (inexact ALM)",
            f"{t_rp:.2f}",
            f"{m_rp:.0f}",
            f"{t_rp / t_svd:.0f}x the SVD",
        ]
    )
    print()
    print(
        f"lfmloc bench_decode  ({time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, "
        f"{n} x {n} frame, median of {args.repeats})"
    )
    print_table(rows, ["stage", "time (s)", "peak (MB)", "notes"])


if __name__ == "__main__":
    main()
