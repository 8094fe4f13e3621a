"""Experiment 7: density, recall and precision against cells per (100 um)^3.

10 um cells at uniform random positions (depths -40..40 um, 2e4 to 1e5
photons) in clear 768 x 768 px frames (200 um across; cells at least 10 um
from the frame edge), at least 10 um apart (they may touch), at increasing
density until localization breaks down.
"""

from __future__ import annotations

import time
from pathlib import Path

import common as C
import matplotlib.pyplot as plt
import numpy as np

from lfmloc.forward.simulate import random_scene


def volume_per_100um3(side: int, margin_um: float = 10.0, depth_um: float = 80.0) -> float:
    o, _ = C.optics_for(side)
    w = side * o.pixel_size_specimen_um - 2 * margin_um
    return w * w * depth_um / 1e6


def run(out: Path, quick: bool = False, seed: int = 701) -> list[C.Section]:
    t0 = time.perf_counter()
    side = 512 if quick else 768
    densities = [5.0, 20.0] if quick else [2.0, 5.0, 10.0, 20.0, 40.0]
    vol = volume_per_100um3(side, depth_um=C.ranges(quick)[1][1] - C.ranges(quick)[1][0])
    drange, crange = C.ranges(quick)
    methods = {k: v for k, v in C.method_settings(drange).items() if k in ("lfmloc", "paper")}
    runner = C.Runner()
    rows, data = (
        [],
        {m: {"density": densities, "recall": [], "precision": [], "rmse_um": []} for m in methods},
    )
    for i, d in enumerate(densities):
        n = max(1, int(round(d * vol)))
        optics, _ = C.optics_for(side)
        scene = random_scene(
            optics,
            np.random.default_rng([seed, i]),
            n,
            depth_range_um=crange,
            min_separation_um=10.0,
        )
        frame = C.make_frame(side, scene, seed + i)
        for m, st in methods.items():
            loc, sec = runner(frame, st)
            p = C.pooled([C.score(loc.positions, frame)])
            for k in ("recall", "precision", "rmse_um"):
                data[m][k].append(p[k])
            rows.append([m, d, n, p["recall"], p["precision"], *p["rmse_um"], sec])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for c, m in enumerate(methods):
        col = f"C{c}"
        axes[0].plot(densities, data[m]["recall"], "o-", c=col, label=f"{m} recall")
        axes[0].plot(densities, data[m]["precision"], "s--", c=col, label=f"{m} precision")
        axes[1].plot(densities, [r[2] for r in data[m]["rmse_um"]], "o-", c=col, label=f"{m} z")
        axes[1].plot(
            densities,
            [np.hypot(r[0], r[1]) for r in data[m]["rmse_um"]],
            "s--",
            c=col,
            label=f"{m} lateral",
        )
    axes[0].set_ylim(-0.05, 1.05)
    axes[1].set_yscale("log")
    axes[1].set_ylabel("RMSE (um)")
    for ax in axes:
        ax.set_xlabel("cells per (100 um)^3")
        ax.set_xscale("log")
        ax.set_xticks(densities, [f"{d:g}" for d in densities])
        ax.minorticks_off()
        ax.legend(fontsize=7)
    fig.suptitle("Density (clear)")
    figs = [C.save_figure(fig, out, "e7_density")]
    text = (
        f"{side} x {side} px frames ({vol:.2f} (100 um)^3 of specimen), one frame per "
        f"density, seeds from {seed}.\n\n"
        + C.md_table(
            [
                "method",
                "cells / (100 um)^3",
                "cells",
                "recall",
                "precision",
                "RMSE x",
                "RMSE y",
                "RMSE z",
                "time (s)",
            ],
            rows,
        )
    )
    return [C.Section("Experiment 7: density", text, figs, data, time.perf_counter() - t0)]


if __name__ == "__main__":
    C.script_main(run, __doc__, 701)
