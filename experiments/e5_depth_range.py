"""Experiment 5: a single cell at depths 0 to 120 um (supplement Fig. 24).

One 10 um cell (5e4 detected photons) near the centre of a clear
1024 x 1024 px frame (266 um across), at each depth; both methods use a
dictionary (and, for lfmloc, the fit's source patterns) over -5..125 um in
2 um steps (half the atoms of a 1 um step; the fit is continuous in depth).
The frames are rendered at the simulator's pixel level (``cell_level=
"pixel"``): wave-optics patterns on the fine grid beyond 60 um would take
tens of minutes per depth to compute; the pixel level's resampling blur (6
to 16 % relative L2) is a model mismatch the methods must absorb.
Beyond about 60 um the cell's light cone (radius z tan(48.8 deg), 137 um at
120 um) no longer fits on the frame, as on a real sensor of this size. The
error is that of the reported cell nearest the truth (within 10 um); a
trial also counts the cells reported elsewhere (false positives).
"""

from __future__ import annotations

import time
from pathlib import Path

import common as C
import matplotlib.pyplot as plt
import numpy as np

from lfmloc.forward.simulate import Scene

DEPTHS = (-5.0, 125.0)


def run(out: Path, quick: bool = False, seed: int = 501) -> list[C.Section]:
    t0 = time.perf_counter()
    side = 512 if quick else 1024
    depths = [0.0, 15.0] if quick else [0.0, 10.0, 20.0, 30.0, 45.0, 60.0, 75.0, 90.0, 105.0, 120.0]
    drange = C.ranges(True)[0] if quick else DEPTHS
    methods = {k: v for k, v in C.method_settings(drange, 2.0).items() if k in ("lfmloc", "paper")}
    runner = C.Runner()
    rows, data = [], {m: {"z_um": depths, "err_xyz_um": [], "fp": []} for m in methods}
    for i, z in enumerate(depths):
        rng = np.random.default_rng([seed, i])
        x, y = rng.uniform(-2.5, 2.5, 2)
        frame = C.make_frame(side, Scene([x], [y], [z], [5.0], [5e4]), seed + i, cell_level="pixel")
        for m, st in methods.items():
            loc, _ = runner(frame, st)
            e = C.score(loc.positions, frame)
            if e.tp:
                p = loc.positions
                j = int(np.argmin(np.linalg.norm(p - frame.xyz[0], axis=1)))
                err = (p[j] - frame.xyz[0]).tolist()
            else:
                err = [np.nan] * 3
            data[m]["err_xyz_um"].append(err)
            data[m]["fp"].append(int(e.fp))
            rows.append([m, z, "yes" if e.tp else "no", *np.abs(err), int(e.fp)])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for m in methods:
        err = np.array(data[m]["err_xyz_um"], float)
        axes[0].plot(depths, np.hypot(err[:, 0], err[:, 1]), "o-", label=m)
        axes[1].plot(depths, np.abs(err[:, 2]), "o-", label=m)
    for ax, lab in zip(axes, ("lateral error (um)", "|depth error| (um)"), strict=True):
        ax.set_xlabel("true depth z (um)")
        ax.set_ylabel(lab)
        ax.set_yscale("log")
        ax.legend(fontsize=8)
    fig.suptitle("Single cell, clear, 0 to 120 um")
    figs = [C.save_figure(fig, out, "e5_depth_range")]
    text = (
        f"{side} x {side} px frames, one trial per depth, seeds from {seed}; dictionary "
        f"{drange[0]:g}..{drange[1]:g} um. Missing points on the log plot are zero error or "
        "not found.\n\n"
        + C.md_table(
            ["method", "z (um)", "found", "|dx| (um)", "|dy| (um)", "|dz| (um)", "false positives"],
            rows,
        )
    )
    return [
        C.Section(
            "Experiment 5: a single cell at depths 0 to 120 um",
            text,
            figs,
            data,
            time.perf_counter() - t0,
        )
    ]


if __name__ == "__main__":
    C.script_main(run, __doc__, 501)
