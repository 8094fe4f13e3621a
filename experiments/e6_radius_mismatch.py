"""Experiment 6: radius mismatch, true radius 1 to 13 um with r* = 5 um (supplement Fig. 25).

One cell of radius ``r`` (5e4 detected photons) near the centre of a clear
384 x 384 px frame, depth uniform in -20..20 um; the dictionary and the fit
assume r* = 5 um. Reported: the error of the nearest reported cell (within
10 um), how often the cell is found, and the extra cells reported (a large
cell that the r* = 5 um model cannot explain breaks into several).
"""

from __future__ import annotations

import time
from pathlib import Path

import common as C
import matplotlib.pyplot as plt
import numpy as np

from lfmloc.forward.simulate import Scene

SIDE = 384


def run(out: Path, quick: bool = False, seed: int = 611) -> list[C.Section]:
    t0 = time.perf_counter()
    radii = [1.0, 5.0, 9.0] if quick else [1.0, 3.0, 5.0, 7.0, 9.0, 11.0, 13.0]
    n_trials = 1 if quick else 3
    drange = C.ranges(quick)[0]
    zmax = 10.0 if quick else 20.0
    methods = {k: v for k, v in C.method_settings(drange).items() if k in ("lfmloc", "paper")}
    runner = C.Runner()
    agg = {m: {r: {"err": [], "found": 0, "fp": 0} for r in radii} for m in methods}
    for ri, r in enumerate(radii):
        for t in range(n_trials):
            rng = np.random.default_rng([seed, ri, t])
            x, y = rng.uniform(-5, 5, 2)
            z = rng.uniform(-zmax, zmax)
            frame = C.make_frame(SIDE, Scene([x], [y], [z], [r], [5e4]), seed + 100 * ri + t)
            for m, st in methods.items():
                loc, _ = runner(frame, st)
                e = C.score(loc.positions, frame)
                a = agg[m][r]
                a["fp"] += int(e.fp)
                if e.tp:
                    p = loc.positions
                    j = int(np.argmin(np.linalg.norm(p - frame.xyz[0], axis=1)))
                    a["err"].append((p[j] - frame.xyz[0]).tolist())
                    a["found"] += 1
    rows, data = [], {}
    for m in methods:
        data[m] = {"radius_um": radii, "rmse_xyz_um": [], "found": [], "extra": []}
        for r in radii:
            a = agg[m][r]
            err = np.array(a["err"], float).reshape(-1, 3)
            rm = np.sqrt(np.mean(err**2, axis=0)) if len(err) else np.full(3, np.nan)
            data[m]["rmse_xyz_um"].append(rm.tolist())
            data[m]["found"].append(a["found"] / n_trials)
            data[m]["extra"].append(a["fp"] / n_trials)
            rows.append([m, r, r - 5.0, f"{a['found']}/{n_trials}", *rm, a["fp"] / n_trials])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for c, m in enumerate(methods):
        rm = np.array(data[m]["rmse_xyz_um"])
        d = np.array(radii) - 5.0
        col = f"C{c}"
        axes[0].plot(d, np.sqrt(rm[:, 0] ** 2 + rm[:, 1] ** 2), "o-", c=col, label=f"{m} lateral")
        axes[0].plot(d, rm[:, 2], "s--", c=col, label=f"{m} depth")
        axes[1].plot(d, data[m]["extra"], "o-", c=col, label=m)
    axes[0].set_ylabel("RMSE (um)")
    axes[0].set_yscale("log")
    axes[1].set_ylabel("extra cells reported per frame")
    for ax in axes:
        ax.set_xlabel("r - r* (um)")
        ax.axvspan(-5, 5, color="0.9", zorder=0)
        ax.legend(fontsize=8)
    fig.suptitle("Radius mismatch (r* = 5 um; shaded: the paper's tolerated range)")
    figs = [C.save_figure(fig, out, "e6_radius_mismatch")]
    text = f"{n_trials} trial(s) per radius, seeds from {seed}.\n\n" + C.md_table(
        [
            "method",
            "r (um)",
            "r - r* (um)",
            "found",
            "RMSE x",
            "RMSE y",
            "RMSE z",
            "extra cells / frame",
        ],
        rows,
    )
    return [C.Section("Experiment 6: radius mismatch", text, figs, data, time.perf_counter() - t0)]


if __name__ == "__main__":
    C.script_main(run, __doc__, 611)
