"""Experiment 4: two overlapping cells separated in depth (supplement Fig. 23).

Two 10 um cells share one lateral position (each within 2.5 um of a random
point near the frame centre, so their light overlaps completely) and are
``s`` um apart in depth around a random centre depth in -15..15 um; both emit
5e4 detected photons; clear tissue, 384 x 384 px frames. A trial succeeds
when exactly two cells are reported within 10 um laterally of the pair and,
sorted by depth, each is within ``min(s / 2, 5)`` um of its true depth (so a
single merged detection, or two detections at the wrong depths, fail). The
smallest resolved separation is the smallest ``s`` from which on every
tested separation succeeds in at least 3 of 4 trials.
"""

from __future__ import annotations

import time
from pathlib import Path

import common as C
import matplotlib.pyplot as plt
import numpy as np

from lfmloc.forward.simulate import Scene

SIDE = 384


def trial(sep: float, rng: np.random.Generator, zc_max: float = 15.0) -> Scene:
    x0, y0 = rng.uniform(-8, 8, 2)
    zc = rng.uniform(-zc_max, zc_max)
    x = x0 + rng.uniform(-2.5, 2.5, 2)
    y = y0 + rng.uniform(-2.5, 2.5, 2)
    z = np.array([zc - sep / 2, zc + sep / 2])
    return Scene(x, y, z, [5.0, 5.0], [5e4, 5e4])


def judge(pos: np.ndarray, truth: np.ndarray, sep: float) -> tuple[bool, float]:
    c = truth[:, :2].mean(axis=0)
    near = pos[np.linalg.norm(pos[:, :2] - c, axis=1) < 10.0]
    if len(near) != 2:
        return False, np.nan
    dz = np.sort(near[:, 2]) - np.sort(truth[:, 2])
    ok = bool(np.all(np.abs(dz) <= min(sep / 2, 5.0)))
    return ok, float(np.sqrt(np.mean(dz**2)))


def smallest_resolved(seps, rates, need=0.75):
    best = None
    for s, r in sorted(zip(seps, rates, strict=True), reverse=True):
        if r >= need:
            best = s
        else:
            break
    return best


def run(out: Path, quick: bool = False, seed: int = 401) -> list[C.Section]:
    t0 = time.perf_counter()
    seps = [6.0, 10.0, 16.0] if quick else [4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 20.0]
    n_trials = 1 if quick else 4
    drange = C.ranges(quick)[0]
    methods = {k: v for k, v in C.method_settings(drange).items() if k in ("lfmloc", "paper")}
    runner = C.Runner()
    res = {m: {s: [] for s in seps} for m in methods}
    for si, s in enumerate(seps):
        for t in range(n_trials):
            rng = np.random.default_rng([seed, si, t])
            frame = C.make_frame(SIDE, trial(s, rng, 3.0 if quick else 15.0), seed + 1000 * si + t)
            for m, st in methods.items():
                loc, _ = runner(frame, st)
                res[m][s].append(judge(loc.positions, frame.truth, s))
    rows, data = [], {}
    rates = {}
    for m in methods:
        rates[m] = [np.mean([ok for ok, _ in res[m][s]]) for s in seps]
        for s, r in zip(seps, rates[m], strict=True):
            errs = [e for ok, e in res[m][s] if ok]
            rows.append(
                [
                    m,
                    s,
                    f"{int(round(r * n_trials))}/{n_trials}",
                    float(np.mean(errs)) if errs else np.nan,
                ]
            )
        data[m] = {
            "separations_um": seps,
            "success": rates[m],
            "smallest_resolved_um": smallest_resolved(seps, rates[m]),
        }
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for m in methods:
        ax.plot(seps, rates[m], "o-", label=m)
    ax.axvline(10.0, color="gray", ls="--", lw=0.8, label="paper: 10 um")
    ax.set_xlabel("depth separation (um)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=8)
    ax.set_title("Two overlapping 10 um cells")
    figs = [C.save_figure(fig, out, "e4_depth_separation")]
    summary = ", ".join(
        f"{m}: {data[m]['smallest_resolved_um'] if data[m]['smallest_resolved_um'] else 'none'} um"
        for m in methods
    )
    text = (
        f"{n_trials} trial(s) per separation, seeds from {seed}. Smallest separation resolved "
        f"(>= 3/4 of trials from there up): {summary}; the paper reports 10 um (the cell "
        "diameter).\n\n"
        + C.md_table(
            [
                "method",
                "separation (um)",
                "success",
                "depth error when resolved (um, RMS over the pair, mean over trials)",
            ],
            rows,
        )
    )
    return [
        C.Section(
            "Experiment 4: two cells separated in depth", text, figs, data, time.perf_counter() - t0
        )
    ]


if __name__ == "__main__":
    C.script_main(run, __doc__, 401)
