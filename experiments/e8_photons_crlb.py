"""Experiment 8: photon budget, RMSE against photons per cell beside the Cramer-Rao bound.

Well separated 10 um cells (a 3 x 3 pattern 95 um apart, each jittered by up
to 2.5 um, depths uniform in -25..25 um, so that no two light discs overlap)
in a clear 1024 x 1024 px frame, all with the same number of detected
photons ``N``. The noise-free image is rendered once at unit brightness and
scaled (it is linear in ``N``); every realization draws the camera noise
afresh (Poisson, 1.6 e read noise). The bound comes from
:func:`lfmloc.forward.crlb.crlb`: the Fisher information of the camera's Poisson +
read-noise likelihood for (x, y, z, N) of each cell, from the same forward
model (wave-optics patterns integrated over the camera pixels). The bound
per axis is the root mean of the cells' variance bounds; the ratio is RMSE
over bound (1 is the best any unbiased estimator can do).
"""

from __future__ import annotations

import time
from pathlib import Path

import common as C
import matplotlib.pyplot as plt
import numpy as np

from lfmloc.forward.crlb import crlb
from lfmloc.forward.simulate import Camera


def run(out: Path, quick: bool = False, seed: int = 801) -> list[C.Section]:
    t0 = time.perf_counter()
    if quick:
        side, centres, zr = 512, [(-30.0, 0.0), (30.0, 0.0)], (-12.0, 12.0)
        levels, n_real = [3e3, 3e4], 1
    else:
        side = 1024
        centres = [(x, y) for y in (-95.0, 0.0, 95.0) for x in (-95.0, 0.0, 95.0)]
        zr = (-25.0, 25.0)
        levels, n_real = [1e3, 3e3, 1e4, 3e4, 1e5, 3e5], 3
    rng = np.random.default_rng(seed)
    shape = C.grid_scene(rng, centres, zr, 1.0)
    mu, optics, grid = C.expected_unit(side, shape)
    t = time.perf_counter()
    bound = crlb(optics, shape, grid=grid, photons=levels)
    t_crlb = time.perf_counter() - t
    bound_axis = np.sqrt(np.mean(bound.std_xyz_um**2, axis=1))  # (levels, 3)
    methods = {
        k: v for k, v in C.method_settings(C.ranges(quick)[0]).items() if k in ("lfmloc", "paper")
    }
    runner = C.Runner()
    cam = Camera()
    truth = np.column_stack([shape.x_um, shape.y_um, shape.z_um])
    res = {m: [] for m in methods}
    for a, n in enumerate(levels):
        for r in range(n_real):
            raw = cam.record(mu * n, np.random.default_rng([seed, a, r]))
            frame = C.Frame(
                raw,
                np.column_stack([truth, np.full(len(truth), 5.0), np.full(len(truth), n)]),
                optics,
                grid,
                False,
                seed,
            )
            for m, st in methods.items():
                loc, _ = runner(frame, st)
                res[m].append((a, C.score(loc.positions, truth, gate_um=10.0)))
    rows, data = [], {"photons": levels, "crlb_um": bound_axis.tolist(), "crlb_seconds": t_crlb}
    for m in methods:
        rm, rec, prec = [], [], []
        for a in range(len(levels)):
            p = C.pooled([e for i, e in res[m] if i == a])
            rm.append(p["rmse_um"])
            rec.append(p["recall"])
            prec.append(p["precision"])
        rm = np.array(rm)
        data[m] = {
            "rmse_um": rm.tolist(),
            "recall": rec,
            "precision": prec,
            "ratio": (rm / bound_axis).tolist(),
        }
        for a, n in enumerate(levels):
            ratio = [f"{v:.3g}" + ("*" if rec[a] < 1 else "") for v in rm[a] / bound_axis[a]]
            rows.append([m, n, rec[a], prec[a], *rm[a], *bound_axis[a], *ratio])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), sharey=True)
    for ax, k, lab in zip(axes, range(3), "xyz", strict=True):
        ax.plot(levels, bound_axis[:, k], "k-", lw=2, label="CRLB")
        for m, mk in zip(methods, ("o", "s"), strict=False):
            ax.plot(levels, np.array(data[m]["rmse_um"])[:, k], mk + "--", label=m)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("detected photons per cell")
        ax.set_title(f"{lab}")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("RMSE (um)")
    fig.suptitle("Precision against the photon budget, beside the Cramer-Rao lower bound")
    figs = [C.save_figure(fig, out, "e8_photons_crlb")]
    header = [
        "method",
        "photons / cell",
        "recall",
        "precision",
        "RMSE x",
        "RMSE y",
        "RMSE z",
        "CRLB x",
        "CRLB y",
        "CRLB z",
        "ratio x",
        "ratio y",
        "ratio z",
    ]
    n_fits = len(centres) * n_real
    text = (
        f"{len(centres)} cells per frame, {n_real} noise realization(s) per level, "
        f"{side} x {side} px, seed {seed}; the bound took {t_crlb:.0f} s. RMSE in um over the "
        f"matched cells (gate 10 um): {n_fits} cell fits per level, so each RMSE carries about "
        f"+-{100 / np.sqrt(2 * n_fits):.0f} % statistical uncertainty. * marks levels where "
        "some cells were not found: there the RMSE covers the found (brighter-looking) cells "
        "only, while the bound is the mean over all cells. The bound assumes the background is "
        "known and the cell a 5 um ball; lfmloc also fits a background plane.\n\n"
        + C.md_table(header, rows)
    )
    return [
        C.Section(
            "Experiment 8: photon budget and the Cramer-Rao bound",
            text,
            figs,
            data,
            time.perf_counter() - t0,
        )
    ]


if __name__ == "__main__":
    C.script_main(run, __doc__, 801)
