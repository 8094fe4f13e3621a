"""Experiment 3: ball against point against ray atoms on the same ball-shaped cells.

Supplement Fig. 20-21. The clear frames of the headline experiment are coded
with each dictionary kind under each pipeline's sparsity weight, in two
pipelines: the paper's (rank-1 SVD, horizontal EPIs, positions on the grid)
and lfmloc's detection stage without the model fit (high-pass purification,
both EPI directions, coefficient-weighted centroids), so that the positions
come from the coefficients alone. Besides RMSE, recall and precision, two
numbers describe the coefficients: the fraction of their mass (photons)
within 1 lenslet and 3 um of a true cell ("on cells"), and the number of
non-zero coefficients (> 1e-3 of the largest) per cell.
"""

from __future__ import annotations

import time
from pathlib import Path

import common as C
import e1_headline
import matplotlib.pyplot as plt
import numpy as np

from lfmloc import localize as lz
from lfmloc.decode.grid import specimen_to_sensor_px

KINDS = ("ball", "point", "ray")


def truth_lf(frame: C.Frame, loc) -> np.ndarray:
    """True cells in light-field coordinates: (k, l) fractional indices and z (um)."""
    r, c = specimen_to_sensor_px(frame.optics, frame.xyz[:, 0], frame.xyz[:, 1])
    k, l = frame.grid.sensor_to_lenslet(r, c)
    f = loc.lightfield.first_lenslet
    return np.column_stack([k - f[0], l - f[1], frame.xyz[:, 2]])


def coefficient_stats(frame: C.Frame, loc) -> tuple[float, float]:
    """Fraction of coefficient mass near true cells, non-zeros per cell."""
    t = truth_lf(frame, loc)
    z = loc.dictionary.depths_um
    mass, near, nnz = 0.0, 0.0, 0
    for coef in (loc.coef_h, loc.coef_v):
        if coef is None:
            continue
        k, l, m = np.nonzero(coef > 1e-3 * coef.max())
        w = coef[k, l, m]
        nnz += len(w)
        mass += w.sum()
        d = (
            (np.abs(k[:, None] - t[None, :, 0]) <= 1.0)
            & (np.abs(l[:, None] - t[None, :, 1]) <= 1.0)
            & (np.abs(z[m][:, None] - t[None, :, 2]) <= 3.0)
        ).any(axis=1)
        near += w[d].sum()
    n_dirs = sum(c is not None for c in (loc.coef_h, loc.coef_v))
    return near / mass if mass else np.nan, nnz / n_dirs / len(t)


def run(out: Path, quick: bool = False, seed: int = 101) -> list[C.Section]:
    t0 = time.perf_counter()
    frames = e1_headline.frames(quick, seed)["clear"]
    runner = C.Runner()
    lo, hi = C.ranges(quick)[0]
    pipelines = {
        "paper pipeline": lambda k: lz.paper_settings(kind=k, depth_min_um=lo, depth_max_um=hi),
        "lfmloc detection (no fit)": lambda k: lz.Settings(
            kind=k, refine=False, depth_min_um=lo, depth_max_um=hi
        ),
    }
    rows, data, example = [], {}, {}
    for pname, make in pipelines.items():
        for kind in KINDS:
            evals, near, nnz = [], [], []
            for f in frames:
                loc, _ = runner(f, make(kind), keep=True)
                evals.append(C.score(loc.positions, f))
                a, b = coefficient_stats(f, loc)
                near.append(a)
                nnz.append(b)
                if f is frames[0] and pname.startswith("lfmloc"):
                    example[kind] = (loc, truth_lf(f, loc))
            p = C.pooled(evals)
            row = [
                pname,
                kind,
                p["recall"],
                p["precision"],
                *p["rmse_um"],
                float(np.mean(near)),
                float(np.mean(nnz)),
            ]
            rows.append(row)
            data[f"{pname}/{kind}"] = {**p, "mass_on_cells": row[7], "nonzeros_per_cell": row[8]}
    header = [
        "pipeline",
        "atoms",
        "recall",
        "precision",
        "RMSE x",
        "RMSE y",
        "RMSE z",
        "coef. mass on cells",
        "non-zeros / cell",
    ]

    # figure: horizontal-EPI coefficients (lenslet col x depth) at the row of the brightest cell
    figs = []
    fig, axes = plt.subplots(1, len(KINDS), figsize=(4.2 * len(KINDS), 3.6), squeeze=False)
    for ax, kind in zip(axes[0], KINDS, strict=True):
        loc, t = example[kind]
        frame = frames[0]
        i = int(np.argmax(frame.truth[:, 4]))
        k = int(round(t[i, 0]))
        img = loc.coef_h[k].T  # (M, L)
        z = loc.dictionary.depths_um
        ax.imshow(
            img,
            aspect="auto",
            origin="lower",
            cmap="magma",
            extent=[-0.5, img.shape[1] - 0.5, z[0], z[-1]],
        )
        on_row = np.abs(t[:, 0] - k) < 1.0
        ax.scatter(t[on_row, 1], t[on_row, 2], s=60, facecolors="none", edgecolors="cyan")
        ax.set_title(f"{kind} atoms", fontsize=10)
        ax.set_xlabel("lenslet column l")
        ax.set_ylabel("z (um)")
    fig.suptitle("CSC coefficients of one horizontal EPI (circles: true cells on that row)")
    figs.append(C.save_figure(fig, out, "e3_coefficients"))

    text = (
        f"Same clear frames as the headline ({len(frames)} frame(s), seed {seed}); "
        "sparsity weight as each pipeline's default (paper: 0.02 of lambda_max; lfmloc: 10 "
        "times the frame's noise sigma_EPI; the same for all kinds). "
        "Coefficient mass on cells: share of the coefficients' photons within 1 lenslet and "
        "3 um of a true cell (higher is cleaner).\n\n" + C.md_table(header, rows)
    )
    return [
        C.Section(
            "Experiment 3: dictionary kinds (ball, point, ray)",
            text,
            figs,
            data,
            time.perf_counter() - t0,
        )
    ]


if __name__ == "__main__":
    C.script_main(run, __doc__, 101)
