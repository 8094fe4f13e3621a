"""Experiments 1, 2 and 9: random lateral positions, clear and scattering, every method.

Supplement Fig. 19 (random lateral positions, non-scattering and scattering),
Fig. 18 f-g (multiple cells in scattering tissue, ours against Phase-Space)
and the paper-faithful configuration against lfmloc's default: the same
frames go through lfmloc, the paper's configuration, the phase-space
baseline (ray atoms), point-PSF atoms and pyolaf Richardson-Lucy
deconvolution with 3D peak finding.

Frames: 10 um cells (radius 5 um) at uniform random positions, depths
-40..40 um, at least 15 um apart, 2e4 to 1e5 detected photons; with
scattering: l_s = 100 um below a surface at -60 um, a scattered halo per
cell and a correlated log-normal background (``lfmloc.forward.simulate.Scattering``).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import common as C
import matplotlib.pyplot as plt
import numpy as np

from lfmloc.forward.simulate import random_scene

NAMES = ["lfmloc", "paper", "phase-space", "point", "rl"]
# pyolaf RL: depth planes (um) and iterations (experiments/rl_pyolaf.py)
RL_FULL = (np.arange(-40.0, 40.1, 4.0), 4)
RL_QUICK = (np.arange(-12.0, 12.1, 6.0), 2)
LABEL = {
    "lfmloc": "lfmloc (default)",
    "paper": "paper-faithful (ball, SVD, grid)",
    "phase-space": "phase-space baseline (ray atoms)",
    "point": "point-PSF atoms",
    "rl": "pyolaf RL + 3D peaks",
}


def frames(quick: bool, seed: int) -> dict[str, list[C.Frame]]:
    side, n, seeds = (512, 6, [seed]) if quick else (1024, 25, [seed, seed + 1])
    out: dict[str, list[C.Frame]] = {"clear": [], "scattering": []}
    for s in seeds:
        optics, _ = C.optics_for(side)
        scene = random_scene(optics, np.random.default_rng(s), n, depth_range_um=C.ranges(quick)[1])
        for cond in out:
            out[cond].append(C.make_frame(side, scene, s, scattering=cond == "scattering"))
    return out


def rl_peer(quick: bool):
    """pyolaf RL peer, or None (with the reason) when pyolaf is not installed."""
    try:
        from rl_pyolaf import RLPeer
    except ImportError as e:  # pragma: no cover - pyolaf is in the dev extra
        return None, f"pyolaf not available: {e}"
    return RLPeer, ""


def run(out: Path, quick: bool = False, seed: int = 101, use_rl: bool = True) -> list[C.Section]:
    t0 = time.perf_counter()
    fr = frames(quick, seed)
    drange, crange = C.ranges(quick)
    settings = C.method_settings(drange)
    runner = C.Runner()
    results: dict = {}
    first: dict = {}  # the first frame of each condition alone (where RL ran)
    examples: dict = {}
    rl_cls, rl_note = rl_peer(quick) if use_rl else (None, "not run")
    rl = None
    for cond, flist in fr.items():
        for name in NAMES:
            evals, times = [], []
            for f in flist:
                if name == "rl":
                    # minutes per frame on 2 cores: the first frame of each condition only
                    # (quick: the clear one, with 3 coarse planes and 2 iterations)
                    if rl_cls is None or f is not flist[0] or (quick and cond != "clear"):
                        break
                    if rl is None:
                        planes, n_iter = RL_QUICK if quick else RL_FULL
                        rl = rl_cls(f.optics, planes, n_iter=n_iter)
                    r = rl(f.raw, f.optics, f.grid)
                    pos, sec = r["positions"], r["seconds"]
                else:
                    loc, sec = runner(f, settings[name])
                    pos = loc.positions
                evals.append(C.score(pos, f))
                times.append(sec)
                if f is flist[0]:
                    examples[(cond, name)] = pos
            if evals:
                results[(cond, name)] = {**C.pooled(evals), "time_s": statistics.median(times)}
                first[(cond, name)] = {**C.pooled(evals[:1]), "time_s": times[0]}
    side = fr["clear"][0].optics.sensor_shape_px[0]
    n_frames = len(fr["clear"])
    n_cells = sum(len(f.truth) for f in fr["clear"])

    # ---- headline table
    rows = []
    for cond in ("clear", "scattering"):
        for name in NAMES:
            r = results.get((cond, name))
            if r is None:
                continue
            rows.append(
                [cond, LABEL[name], r["recall"], r["precision"], *r["rmse_um"], r["time_s"]]
            )
        px, py, pz = C.PAPER[cond]
        rows.append([cond, "*paper, reported (Fig. 19)*", np.nan, np.nan, px, py, pz, np.nan])
    px, py, pz = C.PAPER["multi_scattering"]
    rows.append(["scattering", "*paper, reported (Fig. 18 g)*", np.nan, np.nan, px, py, pz, np.nan])
    px, py, pz = C.PAPER["multi_scattering_phase_space"]
    rows.append(
        ["scattering", "*Phase-Space, reported (Fig. 18 f)*", np.nan, np.nan, px, py, pz, np.nan]
    )
    header = [
        "frames",
        "method",
        "recall",
        "precision",
        "RMSE x (um)",
        "RMSE y (um)",
        "RMSE z (um)",
        "time / frame (s)",
    ]
    table = C.md_table(header, rows)
    rows1 = []
    for cond in ("clear", "scattering"):
        if (cond, "rl") not in first:
            continue
        for name in NAMES:
            r = first.get((cond, name))
            if r is not None:
                rows1.append(
                    [cond, LABEL[name], r["recall"], r["precision"], *r["rmse_um"], r["time_s"]]
                )
    table1 = C.md_table(header, rows1) if rows1 else ""

    # ---- figure: truth and detections (x-y and x-z) on the first clear and scattering frames
    figs = []
    shown = [n for n in ("lfmloc", "paper", "phase-space", "rl") if ("clear", n) in examples]
    fig, axes = plt.subplots(
        2, len(shown), figsize=(3.6 * len(shown), 7.0), squeeze=False, constrained_layout=True
    )
    for c, name in enumerate(shown):
        for r_, cond in enumerate(("clear", "scattering")):
            ax = axes[r_, c]
            t = fr[cond][0].xyz
            if (cond, name) not in examples:
                ax.set_axis_off()
                continue
            p = examples[(cond, name)]
            ax.scatter(
                t[:, 0], t[:, 2], s=40, facecolors="none", edgecolors="tab:blue", label="truth"
            )
            ax.scatter(p[:, 0], p[:, 2], s=14, marker="^", c="tab:red", label="found")
            ax.set_title(f"{name}, {cond}", fontsize=9)
            ax.set_xlabel("x (um)")
            ax.set_ylabel("z (um)")
            ax.set_ylim(-62, 62)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    fig.suptitle("Truth (circles) and detections (triangles), x-z projection, first frame")
    figs.append(C.save_figure(fig, out, "e1_detections"))

    # ---- figure: RMSE bars
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4), sharey=True)
    for ax, cond in zip(axes, ("clear", "scattering"), strict=True):
        names = [n for n in NAMES if (cond, n) in results]
        x = np.arange(len(names))
        for a, lab in enumerate("xyz"):
            v = [results[(cond, n)]["rmse_um"][a] for n in names]
            ax.bar(x + (a - 1) * 0.27, v, 0.27, label=f"RMSE {lab}")
        for a, v in enumerate(C.PAPER[cond]):
            ax.axhline(v, color=f"C{a}", ls="--", lw=0.8)
        ax.set_xticks(x, [n + (" *" if n == "rl" else "") for n in names], rotation=20)
        ax.set_yscale("log")
        ax.set_title(f"{cond} (dashed: paper, reported; * first frame only)", fontsize=10)
    axes[0].set_ylabel("RMSE (um)")
    axes[0].legend(fontsize=8)
    figs.append(C.save_figure(fig, out, "e1_rmse"))

    data = {f"{c}/{n}": v for (c, n), v in results.items()}
    intro = (
        f"{n_frames} frame(s) per condition, {side} x {side} px ({side * 0.26:.0f} um across), "
        f"{n_cells} cells in all per condition; seeds {[f.seed for f in fr['clear']]}. "
        f"Matching: Hungarian, gate {C.GATE_UM:g} um. Time: median wall time per frame "
        "(decode to positions; dictionary and operators prepared beforehand)."
    )
    if rl_note:
        intro += f" RL: {rl_note}."
    else:
        planes, n_iter = RL_QUICK if quick else RL_FULL
        intro += (
            f" pyolaf RL (`experiments/rl_pyolaf.py`): {len(planes)} planes "
            f"{planes[0]:g}..{planes[-1]:g} um, {n_iter} iterations, 1 um voxels, pyolaf's "
            "default 19 samples per lenslet; run on the first frame of each condition only "
            "(minutes per frame)" + (", clear only in the quick run" if quick else "") + ", "
            "so its rows are in the second table, beside every method on that frame alone. "
            "Caveats, all against RL: at pyolaf's default sampling its lenslet phase aliases "
            "for these optics, so its operator is not exactly the model that made the frames "
            "(which lfmloc's fit uses; docs/explanation/physics.md); its depth planes are "
            f"{planes[1] - planes[0]:g} um apart; and "
            "its voxel-to-lenslet map follows pyolaf's indices (checked on single voxels to "
            "0.6 px, experiments/rl_pyolaf.py)."
        )
    data.update({f"first frame {c}/{n}": v for (c, n), v in first.items()})
    body = intro + "\n\n" + table
    if table1:
        body += "\n\nThe first frame of each condition alone, with pyolaf RL:\n\n" + table1
    sec = C.Section(
        "Headline: every method on the same frames (experiments 1, 2, 9)",
        body,
        figs,
        data,
        time.perf_counter() - t0,
    )
    return [sec, _e2(results), _e9(results)]


def _ratio_rows(results, cond, ours, other, label):
    a, b = results.get((cond, ours)), results.get((cond, other))
    if a is None or b is None:
        return []
    return [
        [
            cond,
            label,
            *(np.array(b["rmse_um"]) / np.array(a["rmse_um"])),
            a["recall"] - b["recall"],
            a["precision"] - b["precision"],
        ]
    ]


def _e2(results) -> C.Section:
    """Experiment 2: multiple cells in scattering tissue, ours against the phase-space baseline."""
    rows = []
    for name in ("lfmloc", "paper", "phase-space"):
        r = results.get(("scattering", name))
        if r is not None:
            rows.append([LABEL[name], "measured", *r["rmse_um"], r["recall"], r["precision"]])
    rows.append(
        [
            "this method (Song et al.)",
            "reported, Fig. 18 g",
            *C.PAPER["multi_scattering"],
            np.nan,
            np.nan,
        ]
    )
    rows.append(
        [
            "Phase-Space",
            "reported, Fig. 18 f",
            *C.PAPER["multi_scattering_phase_space"],
            np.nan,
            np.nan,
        ]
    )
    text = (
        "The scattering frames of the headline. The paper's experiment used recordings of a "
        "genetically encoded mouse, which we do not have; its numbers are quoted beside ours "
        "on simulated scattering frames.\n\n"
        + C.md_table(
            [
                "method",
                "source",
                "RMSE x (um)",
                "RMSE y (um)",
                "RMSE z (um)",
                "recall",
                "precision",
            ],
            rows,
        )
        + "\n\nThe paper reports Phase-Space about 2x worse than its method on every axis "
        "(4.63 / 4.89 / 4.15 against 2.23 / 2.11 / 1.69 um)."
    )
    return C.Section(
        "Experiment 2: multiple cells in scattering, against the phase-space baseline",
        text,
        [],
        {},
        0.0,
    )


def _e9(results) -> C.Section:
    """Experiment 9: the paper-faithful configuration against lfmloc's default."""
    rows = []
    for cond in ("clear", "scattering"):
        rows += _ratio_rows(results, cond, "lfmloc", "paper", "paper-faithful / lfmloc")
    text = (
        "Same frames; the paper-faithful configuration is ball atoms (r* = 5 um) on the "
        "lenslet grid, rank-1 SVD purification, horizontal EPIs only, positions at the "
        "coefficient clusters (lenslet grid and dictionary depths), no model fit "
        "(`lfmloc.localize.paper_settings()`, `lfmloc localize --paper`). Ratios above 1 mean "
        "lfmloc's default is more accurate; the recall and precision columns are lfmloc's "
        "minus the paper-faithful configuration's. The absolute numbers are in the headline "
        "table.\n\n"
        + C.md_table(
            ["frames", "ratio", "RMSE x", "RMSE y", "RMSE z", "recall gain", "precision gain"], rows
        )
    )
    return C.Section(
        "Experiment 9: paper-faithful configuration against lfmloc's default", text, [], {}, 0.0
    )


if __name__ == "__main__":
    C.script_main(run, __doc__, 101, rl_flag=True)
