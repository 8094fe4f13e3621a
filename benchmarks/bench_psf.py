"""Benchmark of the wave-optics light-field PSF and the simulator (issue 2, section 6).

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
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _util import measure, print_table  # noqa: E402

from lfmloc import Microscope, psf  # noqa: E402
from lfmloc import simulate as sim  # noqa: E402
from lfmloc.grid import LensletGrid  # noqa: E402


def _olaf_setup(scope, spacing_px, depths_olaf, workdir):
    """pyolaf Camera / Resolution for ``scope`` on an ideal grid (no white image)."""
    import yaml
    from pyolaf import geometry, lf

    cfg = dict(
        gridType="reg",
        focus="single",
        plenoptic=1,
        M=scope.magnification,
        NA=scope.numerical_aperture,
        n=scope.medium_index,
        ftl=scope.tube_focal_length_mm * 1000.0,
        lensPitch=scope.lenslet_pitch_um,
        pixelPitch=scope.pixel_size_um,
        fm=scope.lenslet_focal_length_um,
        uLensMask=1,
        WaveLength=scope.wavelength_um,
        tube2mla=0,
        mla2sensor=0,
    )
    path = Path(workdir) / f"camera{spacing_px}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    camera = geometry.LFM_setCameraParams(str(path), spacing_px)
    depths = np.asarray(depths_olaf, float)
    step = float(np.diff(np.sort(depths)).min()) if len(depths) > 1 else 1.0
    centres, res, _, _ = geometry.LFM_computeGeometryParameters(
        camera,
        np.array([]),
        [depths.min(), depths.max()],
        step,
        "default",
        False,
        imgSize=np.array([spacing_px * 41, spacing_px * 41]),
    )
    res["depths"] = depths.copy()
    dr = np.array(res["depthRange"]) + camera["offsetFobj"]
    size = lf.LFM_computePSFsize(dr[np.argmax(np.abs(dr))], camera)
    res["usedLensletCenters"] = lf.LFM_getUsedCenters(size, centres)
    half = int(max(res["Nnum"][1] * size, 2 * res["Nnum"][1]))
    sr, nh = res["sensorRes"], res["Nnum_half"]
    res["yspace"] = sr[0] * np.arange(-half, half + 1)
    res["xspace"] = sr[1] * np.arange(-half, half + 1)
    res["yMLspace"] = sr[0] * np.arange(-nh[0] + 1, nh[0])
    res["xMLspace"] = sr[1] * np.arange(-nh[1] + 1, nh[1])
    return camera, res, half


def _olaf_patterns(scope, spacing_px, z_ours, offsets_um, workdir):
    """pyolaf's forward patterns (its LFM_computeForwardPatternsWaves steps: native-plane
    field, shift, MLA with the vacuum wavenumber, prop2Sensor) for the quarter of the
    offsets its 'quarter' symmetry computes; returns the on-axis pattern and the time."""
    from pyolaf import lf

    t0 = time.perf_counter()
    camera, res, half = _olaf_setup(scope, spacing_px, [-z_ours], workdir)
    field = lf.LFM_calcPSF(0, 0, -z_ours, camera, res)
    vac = dict(camera)
    vac["k"] = 2 * math.pi / scope.wavelength_um
    mla = lf.LFM_mlaTransmittance(vac, res, lf.LFM_ulensTransmittance(vac, res))
    px_um = res["sensorRes"][0] / scope.magnification  # object-side sample
    quarter = sorted({round(abs(o) / px_um) for o in offsets_um})
    on_axis = None
    for sy in quarter:
        for sx in quarter:
            shifted = lf.imShift2(field, sy, sx)
            sensor = lf.prop2Sensor(
                shifted * mla, res["sensorRes"], camera["mla2sensor"], camera["WaveLength"], False
            )
            inten = np.abs(sensor) ** 2
            if sy == 0 and sx == 0:
                on_axis = inten
    elapsed = time.perf_counter() - t0
    return on_axis, half, elapsed


def _binned_window(inten, half, spacing_px, m, n_px=19):
    q = spacing_px
    lo, hi = half - q // 2 - m * q, half + q // 2 + 1 + m * q
    f = q // n_px
    w = inten[lo:hi, lo:hi]
    return w.reshape((2 * m + 1) * n_px, f, (2 * m + 1) * n_px, f).sum(axis=(1, 3))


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
        lambda: psf.pattern_stack(scope, depths, 5, cache=False), repeats=args.repeats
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
            offsets = psf.lattice_offsets_um(scope, 5)
            work = tempfile.mkdtemp(prefix="olaf-")
            for spacing in (19, 57):
                times, ours_t, errs = [], [], []
                for z in args.pyolaf_depths:
                    theirs, half, dt = _olaf_patterns(scope, spacing, z, offsets, work)
                    times.append(dt)
                    t0 = time.perf_counter()
                    psf.pattern_stack(scope, np.array([z]), 5, cache=False)
                    ours_t.append(time.perf_counter() - t0)
                    m = min(3, (half - spacing // 2) // spacing)
                    b = _binned_window(theirs, half, spacing, m)
                    a, _ = psf.point_pattern(
                        scope, 0.0, 0.0, z, n_lenslets=2 * m + 1, obliquity=True
                    )
                    a, b = a / a.sum(), b / b.sum()
                    errs.append(np.linalg.norm(a - b) / np.linalg.norm(b))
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
