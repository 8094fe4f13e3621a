"""Spike inference (lfmloc.traces.spikes): spike detection on synthetic traces, the noise
estimators, the least spike size, the decay estimate, speed, and the OASIS reference
(the tables of docs/benchmarks/traces.md's "Spikes").

    python benchmarks/bench_spikes.py                 # synthetic traces, about a minute
    python benchmarks/bench_spikes.py --recording REC --traces REC/tr
                                                      # score lfmloc traces --spikes on a simulation

Synthetic traces: 150 s at 20 Hz (3000 frames), Poisson spikes at 1 or 3 per
second, Gaussian noise; "AR(1)" traces are the model itself (every spike a jump
of 1 decaying by g = exp(-1/8) per frame, 0.4 s), "indicator" traces are the
simulator's GCaMP6f-like kernel (lfmloc.forward.activity: 50 ms rise, 0.4 s
decay, continuous spike times, 1000 photons of baseline, 200 at a spike's peak).
The spike-to-noise ratio is the spike's jump (AR(1)) or peak (indicator) over
the noise's standard deviation. Scores: lfmloc.traces.spikes.score_spikes (events
matched one to one within 1 frame), summed over 5 traces each.

With the GPL-3.0 ``oasis-deconv`` installed (the dev extra; used here and in the
tests only), the same traces are deconvolved by its ``deconvolve`` (AR(1), the
L0 penalty with its noise-constrained threshold; and AR(2) with the rise given).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

sys.path[:0] = [str(Path(__file__).parent)]
from _util import print_table  # noqa: E402

from lfmloc import io as lio  # noqa: E402
from lfmloc.forward.activity import Activity  # noqa: E402
from lfmloc.traces.spikes import (  # noqa: E402
    DECAY_S,
    deconvolve,
    estimate_decay_s,
    noise_level,
    score_spikes,
)

FPS = 20.0
G = math.exp(-1.0 / (DECAY_S * FPS))
N = 3000
SEEDS = range(5)


def trace(kind: str, snr: float, rate: float, seed: int):
    """One synthetic trace, its true spike frames and its noise's standard deviation."""
    rng = np.random.default_rng(seed)
    if kind == "AR(1)":
        on = rng.random(N) < rate / FPS
        sd = 1.0 / snr
        return (
            10.0 + lfilter([1.0], [1.0, -G], on * 1.0) + rng.normal(0, sd, N),
            np.flatnonzero(on),
            sd,
        )
    act = Activity(frame_rate_hz=FPS, spike_rate_hz=rate)
    times = act.spike_times(1, N, rng)
    f0 = 1000.0
    sd = f0 * act.dff_per_spike / snr
    y = f0 * (1.0 + act.dff(times, N)[:, 0]) + rng.normal(0, sd, N)
    return y, np.ceil(times[0] * FPS - 1e-9).astype(int), sd


def summed(results: list[dict]) -> tuple[float, float, float, float]:
    m = sum(r["matched"] for r in results)
    t = sum(r["true"] for r in results)
    d = sum(r["detected"] for r in results)
    err = [r["timing_mean_frames"] * r["matched"] for r in results if r["matched"]]
    return m / t, (m / d if d else math.nan), 2 * m / (t + d), sum(err) / max(m, 1)


def detection_table(oasis) -> None:
    rows = []
    for kind in ("AR(1)", "indicator"):
        for rate in (1.0, 3.0):
            for snr in (2, 3, 5, 10, 30):
                ours, ref, ref2, sig_i, sig_p = [], [], [], [], []
                for seed in SEEDS:
                    y, frames, sd = trace(kind, snr, rate, seed)
                    est = deconvolve(y, FPS)
                    ours.append(score_spikes(frames, est.s))
                    sig_i.append(est.sigma / sd)
                    sig_p.append(noise_level(y, G, "psd") / sd)
                    if oasis is not None:
                        r = oasis.deconvolve(y, tau_d=DECAY_S, framerate=FPS, penalty=0)
                        ref.append(score_spikes(frames, np.where(r[1] > 1e-9 * sd, 1.0, 0.0)))
                        r2 = oasis.deconvolve(
                            y, tau_d=DECAY_S, tau_r=0.05, framerate=FPS, penalty=0
                        )
                        ref2.append(score_spikes(frames, np.where(r2[1] > 1e-9 * sd, 1.0, 0.0)))
                rec, prec, f1, lag = summed(ours)
                row = [
                    kind,
                    f"{rate:g}",
                    snr,
                    f"{rec:.3f}",
                    f"{prec:.3f}",
                    f"{f1:.3f}",
                    f"{lag:+.2f}",
                    f"{np.mean(sig_i):.2f}",
                    f"{np.mean(sig_p):.2f}",
                ]
                if oasis is not None:
                    row += [f"{summed(ref)[2]:.3f}", f"{summed(ref2)[2]:.3f}"]
                rows.append(row)
    header = [
        "traces",
        "spikes/s",
        "SNR",
        "recall",
        "precision",
        "F1",
        "lag (frames)",
        "sigma/true",
        "psd sigma/true",
    ]
    if oasis is not None:
        header += ["OASIS AR(1) F1", "OASIS AR(2) F1"]
    print_table(rows, header)


def _grid_f1(**options) -> list[float]:
    """F1 over the 16 cases (AR(1) and indicator traces, 1 and 3 spikes/s, SNR 3 to 30, 3
    traces each); ``s_min`` and ``lam`` given per sigma."""
    f1s = []
    for kind in ("AR(1)", "indicator"):
        for rate in (1.0, 3.0):
            for snr in (3, 5, 10, 30):
                res = []
                for seed in range(3):
                    y, frames, _ = trace(kind, snr, rate, seed)
                    sigma = noise_level(y, G)
                    opts = dict(options)
                    for k in ("s_min", "lam"):
                        if k in opts:
                            opts[k] = opts[k] * sigma
                    res.append(score_spikes(frames, deconvolve(y, FPS, **opts).s))
                f1s.append(summed(res)[2])
    return f1s


def _false_per_1000(**options) -> float:
    rng = np.random.default_rng(1)
    false = 0
    for _ in range(20):
        y = 5.0 + rng.normal(0.0, 1.0, 2000)
        sigma = noise_level(y, G)
        opts = {k: (v * sigma if k in ("s_min", "lam") else v) for k, v in options.items()}
        false += int(np.sum(deconvolve(y, FPS, **opts).s > 0))
    return false / 40


def s_min_table() -> None:
    rows = []
    for k in (1.25, 1.5, 1.75, 2.0):
        for frac in (0.0, 0.2, 0.3, 0.4):
            f1s = _grid_f1(s_min=k, s_min_fraction=frac)
            rows.append(
                [
                    k,
                    frac,
                    f"{np.mean(f1s):.3f}",
                    f"{min(f1s):.3f}",
                    f"{_false_per_1000(s_min=k, s_min_fraction=frac):.2f}",
                ]
            )
    print_table(
        rows,
        [
            "s_min / sigma",
            "s_min_fraction",
            "mean F1 (16 cases)",
            "worst F1",
            "false spikes per 1000 frames of noise",
        ],
    )


def lam_table() -> None:
    rows = []
    for lam in (0.0, 0.5, 1.0, 2.0):
        f1s = _grid_f1(lam=lam)
        rows.append(
            [
                f"{lam:g}",
                "defaults",
                f"{np.mean(f1s):.3f}",
                f"{min(f1s):.3f}",
                f"{_false_per_1000(lam=lam):.2f}",
            ]
        )
    for lam in (1.0, 3.0):
        opts = {"lam": lam, "s_min": 0.0, "s_min_fraction": 0.0}
        f1s = _grid_f1(**opts)
        rows.append(
            [
                f"{lam:g}",
                "0 (L1 alone)",
                f"{np.mean(f1s):.3f}",
                f"{min(f1s):.3f}",
                f"{_false_per_1000(**opts):.2f}",
            ]
        )
    print_table(
        rows,
        [
            "lam / sigma",
            "s_min",
            "mean F1 (16 cases)",
            "worst F1",
            "false spikes per 1000 frames of noise",
        ],
    )


def decay_table() -> None:
    rows = []
    for kind in ("AR(1)", "indicator"):
        for rate in (1.0, 3.0):
            est = [estimate_decay_s(trace(kind, 10, rate, s)[0], FPS) for s in range(10)]
            rows.append([kind, f"{rate:g}", f"{np.mean(est):.3f}", f"{np.std(est):.3f}"])
    print_table(rows, ["traces (SNR 10, 150 s)", "spikes/s", "decay mean (s)", "std (s)"])


def speed(oasis) -> None:
    y, _, _ = trace("indicator", 10, 1.0, 0)
    y = np.tile(y, 10)  # 30000 frames
    t = time.perf_counter()
    deconvolve(y, FPS)
    ours = time.perf_counter() - t
    line = f"deconvolve: {len(y)} frames in {ours:.2f} s ({len(y) / ours:.0f} frames/s)"
    if oasis is not None:
        t = time.perf_counter()
        oasis.deconvolve(y, tau_d=DECAY_S, framerate=FPS, penalty=0)
        line += f"; oasis-deconv (Cython) {time.perf_counter() - t:.2f} s"
    print(line)


def score_recording(rec: Path, out: Path) -> None:
    """Cells of ``lfmloc traces --spikes`` matched to the simulation's nearest in 3D (within
    5 um), scored against truth_spikes.csv."""
    truth = lio.read_table(rec / "truth.csv")
    cells = lio.read_table(out / "cells.csv")
    spikes = lio.read_table(out / "spikes.csv")
    true = lio.read_table(rec / "truth_spikes.csv")
    p = np.column_stack([cells["x_um"], cells["y_um"], cells["z_um"]])
    q = np.column_stack([truth["x_um"], truth["y_um"], truth["z_um"]])
    d = np.linalg.norm(p[None] - q[:, None], axis=2)
    rows, res = [], []
    for i in range(len(q)):
        j = int(d[i].argmin())
        if d[i, j] > 5.0:
            rows.append([i, "not found", "", "", "", ""])
            continue
        r = score_spikes(
            true["frame"][true["cell"] == i].astype(int), spikes[f"cell_{int(cells['id'][j])}"]
        )
        res.append(r)
        rows.append(
            [
                i,
                int(cells["id"][j]),
                r["true"],
                r["detected"],
                f"{r['f1']:.3f}",
                f"{r['timing_mean_frames']:+.2f}",
            ]
        )
    print_table(rows, ["true cell", "found cell", "true events", "detected", "F1", "lag"])
    if res:
        rec_, prec, f1, lag = summed(res)
        rms = math.sqrt(
            sum(r["timing_rms_frames"] ** 2 * r["matched"] for r in res)
            / max(sum(r["matched"] for r in res), 1)
        )
        print(
            f"all cells: recall {rec_:.3f}, precision {prec:.3f}, F1 {f1:.3f}, "
            f"timing {lag:+.2f} frames (rms {rms:.2f})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", type=Path, help="a simulate --frames output directory")
    ap.add_argument("--traces", type=Path, help="its lfmloc traces --spikes output directory")
    args = ap.parse_args()
    if args.recording is not None:
        score_recording(args.recording, args.traces or args.recording / "tr")
        return
    try:
        import oasis.functions as oasis
    except ImportError:
        oasis = None
        print("(oasis-deconv not installed: no reference columns)")
    detection_table(oasis)
    print()
    s_min_table()
    print()
    lam_table()
    print()
    decay_table()
    print()
    speed(oasis)


if __name__ == "__main__":
    main()
