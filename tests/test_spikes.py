"""Spike inference (lfmloc.traces.spikes): the pooling solves its objective exactly, spikes are
recovered from a synthetic AR(1) trace at a stated noise, none come from noise alone, the
outputs scale with the trace, NaN frames carry no data, and (where the GPL reference package
oasis-deconv is installed, the dev extra) the pooling agrees with OASIS's own."""

import math

import numpy as np
import pytest
from scipy.optimize import nnls
from scipy.signal import lfilter

from lfmloc.errors import InputError
from lfmloc.forward.activity import Activity
from lfmloc.traces.spikes import (
    DECAY_S,
    deconvolve,
    estimate_decay_s,
    infer_spikes,
    noise_level,
    parse_decay,
    score_spikes,
)

FPS = 20.0
G = math.exp(-1.0 / (DECAY_S * FPS))


def ar1_trace(n, rate_hz, amplitude, sigma, seed, baseline=50.0):
    """Spikes (Poisson per frame) of ``amplitude`` through c_t = G c_{t-1} + s_t, plus
    Gaussian noise; returns the trace and the spike frames."""
    rng = np.random.default_rng(seed)
    spikes = (rng.random(n) < rate_hz / FPS) * amplitude
    y = baseline + lfilter([1.0], [1.0, -G], spikes) + rng.normal(0.0, sigma, n)
    return y, np.flatnonzero(spikes)


def _objective(y, c, g, lam, w):
    s = c[1:] - g * c[:-1]
    return 0.5 * np.sum(w * (y - c) ** 2) + lam * np.sum(s)


def test_pooling_solves_the_convex_problem_exactly():
    """No least spike size: the same minimum as a general non-negative least-squares solve of the
    objective written in the spikes (c = K [c_0, s_1, ..., s_T-1])."""
    rng = np.random.default_rng(3)
    n = 150
    t = np.arange(n)
    k = np.where(t[:, None] >= t[None, :], G ** (t[:, None] - t[None, :]), 0.0)
    for trial in range(4):
        y, _ = ar1_trace(n, 2.0, 3.0, 0.7, seed=trial, baseline=0.0)
        y += 2.0 * G**t  # signal carried in from before the recording
        lam = float(rng.uniform(0.1, 2.0))
        w = np.ones(n)
        if trial >= 2:  # missing frames, L1 off (NNLS has no linear term with zero rows)
            lam = 0.0
            w[rng.choice(np.arange(1, n), 12, replace=False)] = 0.0
        yn = np.where(w > 0, y, np.nan)
        est = deconvolve(yn, FPS, sigma=1.0, s_min=0.0, s_min_fraction=0.0, lam=lam, baseline=0.0)
        if lam > 0:  # 1/2 |y - K x|^2 + lam 1'x[1:] = 1/2 |y - K^-T l - K x|^2 + const
            lv = np.r_[0.0, np.full(n - 1, lam)]
            x, _ = nnls(k, y - np.linalg.solve(k.T, lv), maxiter=50 * n)
        else:
            sw = np.sqrt(w)
            x, _ = nnls(sw[:, None] * k, sw * y, maxiter=50 * n)
        ref = k @ x
        assert np.allclose(est.c, ref, atol=1e-8), trial
        assert _objective(y, est.c, G, lam, w) <= _objective(y, ref, G, lam, w) + 1e-9


def test_spikes_are_recovered_at_a_signal_to_noise_ratio_of_4():
    """150 s at 20 Hz, 1 spike/s, each spike 4 noise standard deviations: >= 95 % of the
    spikes found within 1 frame, >= 93 % of the detections true, and the denoised signal
    never decays faster than the model (non-negative spikes), exactly."""
    y, frames = ar1_trace(3000, 1.0, 4.0, 1.0, seed=11)
    est = deconvolve(y, FPS)
    r = score_spikes(frames, est.s)
    assert r["recall"] >= 0.95 and r["precision"] >= 0.93, r
    assert abs(r["timing_mean_frames"]) < 0.15
    hit = np.isin(frames, np.flatnonzero(est.s > 0))  # mostly in the very frame
    assert hit.mean() >= 0.9
    assert est.g == pytest.approx(G) and est.decay_s == DECAY_S
    assert np.all(est.c[1:] >= est.g * est.c[:-1])  # exact, no tolerance
    assert np.all(est.s >= 0) and est.s[0] == 0
    s_on = est.s[est.s > 0]
    assert s_on.min() >= est.s_min * (1 - 1e-12) and est.s_min == pytest.approx(1.5 * est.sigma)
    assert np.median(s_on) == pytest.approx(4.0, rel=0.15)  # in the trace's units
    assert est.sigma == pytest.approx(1.0, rel=0.15) and est.b == pytest.approx(50.0, abs=0.2)
    assert np.allclose(est.c, lfilter([1.0], [1.0, -est.g], np.r_[est.c[0], est.s[1:]]))


def test_a_bright_cells_spikes_through_the_indicator_are_counted_once():
    """The simulator's indicator (a 50 ms rise, not one exponential) at 30 noise standard
    deviations a spike: the AR(1) model's error after each spike (jumps of 5-15 % of it
    for a few frames) is not read as more spikes, thanks to the relative least size."""
    act = Activity(frame_rate_hz=FPS, spike_rate_hz=1.0)
    rng = np.random.default_rng(0)
    times = act.spike_times(1, 3000, rng)
    y = 1000.0 * (1 + act.dff(times, 3000)[:, 0]) + rng.normal(0.0, 200.0 / 30, 3000)
    frames = np.ceil(times[0] * FPS - 1e-9).astype(int)
    r = score_spikes(frames, deconvolve(y, FPS).s)
    assert r["precision"] >= 0.93 and r["recall"] >= 0.93, r
    r0 = score_spikes(frames, deconvolve(y, FPS, s_min_fraction=0.0).s)
    assert r0["precision"] < 0.9  # without it, the tails are spikes


def test_noise_alone_gives_almost_no_spikes():
    rng = np.random.default_rng(5)
    y = 200.0 + rng.normal(0.0, 3.0, 4000)
    est = deconvolve(y, FPS)
    assert np.sum(est.s > 0) <= 3  # 0.3 per 1000 frames measured
    flat = deconvolve(np.full(100, 7.0), FPS)  # no noise at all: no spike, no crash
    assert flat.sigma == 0 and np.all(flat.s == 0) and flat.b == 7.0


def test_the_noise_level_ignores_the_spikes():
    """The innovations' deviation finds the noise under strong spikes; the power spectrum's
    upper half (OASIS's and CaImAn's estimate) counts the spikes' steps as noise."""
    y, _ = ar1_trace(3000, 1.0, 30.0, 1.0, seed=2)
    assert noise_level(y, G) == pytest.approx(1.0, rel=0.15)
    assert noise_level(y, G, "psd") > 2.0


def test_outputs_scale_with_the_trace_and_ignore_its_offset():
    y, _ = ar1_trace(800, 2.0, 5.0, 1.0, seed=4)
    a = deconvolve(y, FPS)
    b = deconvolve(8.0 * y, FPS)  # a power of two: every step scales exactly
    assert np.array_equal(b.s, 8.0 * a.s) and np.array_equal(b.c, 8.0 * a.c)
    assert (b.b, b.sigma, b.s_min) == (8.0 * a.b, 8.0 * a.sigma, 8.0 * a.s_min)
    c = deconvolve(3.7 * y, FPS)
    assert np.allclose(c.s, 3.7 * a.s, rtol=1e-9, atol=1e-9)
    d = deconvolve(y + 1000.0, FPS)
    assert np.array_equal(np.flatnonzero(d.s > 0), np.flatnonzero(a.s > 0))
    assert d.b == pytest.approx(a.b + 1000.0)


def test_nan_frames_carry_no_data():
    y, frames = ar1_trace(1000, 1.0, 6.0, 1.0, seed=8)
    full = deconvolve(y, FPS)
    gaps = np.array([0, 1, 2, 100, 101, 400, 999])
    inside = frames[~np.isin(frames, gaps)][3]  # a spike, hidden in a NaN frame below
    gaps = np.r_[gaps, inside]
    yg = y.copy()
    yg[gaps] = np.nan
    est = deconvolve(yg, FPS)
    assert np.all(np.isnan(est.s[gaps])) and np.all(np.isfinite(np.delete(est.s, gaps)))
    assert np.all(np.isnan(est.c[:3])) and np.isfinite(est.c[100])  # the model runs through
    assert est.s[inside + 1] > 0  # the hidden spike lands in the next frame
    away = np.ones(1000, bool)
    for f in gaps:
        away[max(f - 2, 0) : f + 3] = False
    assert np.array_equal(est.s[away] > 0, full.s[away] > 0)

    x = np.column_stack([y, np.full(1000, np.nan), np.where(np.arange(1000) < 5, y, np.nan)])
    spikes, info = infer_spikes(x, FPS)
    assert np.array_equal(spikes[:, 0], full.s)
    assert np.all(np.isnan(spikes[:, 1:]))
    assert "0 finite frames" in info[1]["error"] and "5 finite frames" in info[2]["error"]
    assert info[0]["g"] == pytest.approx(G) and info[0]["spike_frames"] == np.sum(full.s > 0)


def test_the_decay_is_estimated_from_the_autocovariance():
    y, _ = ar1_trace(20000, 1.0, 4.0, 1.0, seed=9)
    assert estimate_decay_s(y, FPS) == pytest.approx(DECAY_S, rel=0.1)
    slow = 1.5  # a GCaMP6s-like decay, given or estimated
    g = math.exp(-1 / (slow * FPS))
    rng = np.random.default_rng(1)
    ys = lfilter([1.0], [1.0, -g], (rng.random(20000) < 0.02) * 4.0) + rng.normal(0, 1, 20000)
    est = deconvolve(ys, FPS, "estimate")
    assert est.decay_s == pytest.approx(slow, rel=0.15)
    assert deconvolve(ys, FPS, slow).g == pytest.approx(g)


def test_bad_input_is_refused_in_one_line():
    with pytest.raises(InputError, match="shape"):
        deconvolve(np.zeros((10, 2)), FPS)
    with pytest.raises(InputError, match="frames per second"):
        deconvolve(np.zeros(10), 0.0)
    with pytest.raises(InputError, match="'estimate'"):
        deconvolve(np.zeros(10), FPS, "fast")
    with pytest.raises(InputError, match="> 0"):
        deconvolve(np.zeros(10), FPS, -1.0)
    with pytest.raises(InputError, match="at least 8"):
        deconvolve(np.r_[np.zeros(5), np.full(20, np.nan)], FPS)
    with pytest.raises(InputError, match="n_frames, n_cells"):
        infer_spikes(np.zeros(10), FPS)
    assert parse_decay("estimate") == "estimate" and parse_decay("1.5") == 1.5
    for bad in ("0", "-2", "nan", "fast"):
        with pytest.raises(InputError, match="decay time"):
            parse_decay(bad)


def test_the_pooling_agrees_with_the_oasis_reference():
    """oasis-deconv (GPL-3.0; the dev extra, tests only) pools the same problem; our first
    frame carries signal in instead of being a spike, which changes nothing with lam = 0."""
    oasis = pytest.importorskip("oasis.oasis_methods")
    for seed, s_min in ((0, 0.0), (1, 1.5), (2, 3.0)):
        y, _ = ar1_trace(2000, 1.0, 5.0, 1.0, seed=seed, baseline=0.0)
        y[:10] = 0.0  # start at rest
        c_ref, _ = oasis.oasisAR1(y.copy(), G, lam=0.0, s_min=s_min)
        est = deconvolve(y, FPS, sigma=1.0, s_min=s_min, s_min_fraction=0.0, baseline=0.0)
        assert np.allclose(est.c, c_ref, rtol=0, atol=1e-9), s_min
