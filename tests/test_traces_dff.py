"""RunningDff: dF/F written as chunks finish is the whole-array dff(), bit for bit, with memory
bounded by the window whatever the recording's length."""

import warnings

import numpy as np
import pytest

from lfmloc.errors import InputError
from lfmloc.traces.dff import RunningDff, dff


def _stream(x, rate, blocks, **kw):
    """Push ``x`` in the given block sizes, popping as it goes; the blocks popped and the most
    rows held at any time."""
    r = RunningDff(len(x), x.shape[1], rate, **kw)
    got, held, s = [], 0, 0
    for k in blocks:
        r.push(x[s : s + k])
        s += k
        held = max(held, r.held_frames)
        got += list(r.pop())
    assert s == len(x)
    r.finish()
    got += list(r.pop())
    return got, held


def _joined(got, first, n_cells):
    if not got:
        return np.empty((0, n_cells))
    starts = [s for s, _ in got]
    sizes = [len(b) for _, b in got]
    assert starts == list(first + np.cumsum([0] + sizes[:-1]))  # in order, no gap or overlap
    return np.concatenate([b for _, b in got])


def _recording(rng, n, m):
    """Traces with transients, a slow drift, tied values and NaN runs of whole frames and of
    single cells, at the start, in the middle and at the end."""
    t = np.arange(n)[:, None]
    x = 200 + 30 * np.sin(t / 97.0 + np.arange(m)) + rng.gamma(1.0, 20.0, (n, m))
    x[rng.random((n, m)) < 0.05] += 400  # transients
    x[: n // 3, 0] = np.round(x[: n // 3, 0] / 25) * 25  # ties
    x[:3] = np.nan  # failed frames at the start
    x[n // 2 : n // 2 + 40] = np.nan  # a run of failed frames longer than half the window
    x[n // 4 : n // 4 + 7, 1] = np.nan  # one cell alone
    x[-2:] = np.nan  # and at the end
    x[n // 5] = np.nan
    return x


@pytest.mark.parametrize("blocks", [(1,), (7,), (64,), (500,)])
def test_chunks_give_the_whole_array_dff_bit_for_bit(blocks):
    rng = np.random.default_rng(4)
    n, m, rate = 1000, 3, 20.0
    x = _recording(rng, n, m)
    ref = dff(x, rate, window_s=3.0, percentile=8.0)
    sizes = list(blocks) * (n // blocks[0]) + [n % blocks[0]] * (n % blocks[0] > 0)
    got, held = _stream(x, rate, sizes, window_s=3.0, percentile=8.0)
    out = _joined(got, 0, m)
    assert np.array_equal(out, ref, equal_nan=True)
    assert np.isfinite(out[3 : n // 2]).sum() > 0.9 * m * (n // 2 - 3)  # not all NaN
    # held: the window (61 frames) and a block (256) at most twice, not the recording
    assert held <= 2 * 256 + 61 + blocks[0]


def test_random_recordings_edges_and_settings():
    """Windows shorter and longer than the recording, percentiles 0 and 100, a cell NaN
    throughout, zero rows, infinities, random block sizes: always the whole-array result."""
    rng = np.random.default_rng(11)
    for _ in range(150):
        n, m = int(rng.integers(1, 300)), int(rng.integers(1, 4))
        x = rng.gamma(2.0, 50.0, (n, m))
        for _ in range(int(rng.integers(0, 4))):
            a = int(rng.integers(0, n))
            x[a : a + int(rng.integers(1, 60))] = np.nan
        if rng.random() < 0.2:
            x[:, 0] = np.nan
        if rng.random() < 0.2:
            x[int(rng.integers(0, n))] = 0.0  # baseline 0: NaN
        if rng.random() < 0.1:
            x[int(rng.integers(0, n)), -1] = rng.choice([np.inf, -np.inf])  # not finite: filled
        kw = {
            "window_s": float(rng.choice([0.1, 1.0, 2.5, 40.0])),
            "percentile": float(rng.choice([0.0, 8.0, 50.0, 100.0])),
        }
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # nanpercentile of an all-NaN cell
            ref = dff(x, 10.0, **kw)
            sizes = []
            while sum(sizes) < n:
                sizes.append(min(int(rng.integers(1, 90)), n - sum(sizes)))
            got, _ = _stream(x, 10.0, sizes, **kw)
        assert np.array_equal(_joined(got, 0, m), ref, equal_nan=True), (n, m, kw)


def test_skip_returns_the_rest_without_computing_the_first_frames():
    rng = np.random.default_rng(2)
    x = _recording(rng, 600, 2)
    ref = dff(x, 20.0, window_s=2.0)
    for skip in (0, 1, 299, 301, 599, 600):
        r = RunningDff(600, 2, 20.0, window_s=2.0, skip=skip)
        got = []
        for s in range(0, 600, 50):
            r.push(x[s : s + 50])
            got += list(r.pop())
        r.finish()
        got += list(r.pop())
        assert np.array_equal(_joined(got, skip, 2), ref[skip:], equal_nan=True)
        assert r.ready == 600


def test_memory_does_not_grow_with_the_recording_or_a_long_run_of_failed_frames():
    rng = np.random.default_rng(0)
    held = []
    for n in (2_000, 20_000):
        x = rng.gamma(2.0, 50.0, (n, 2))
        x[n // 3 : n // 3 + n // 4] = np.nan  # a run of failed frames a quarter of it long
        _, h = _stream(x, 20.0, [64] * (n // 64) + [n % 64], window_s=3.0)
        held.append(h)
    assert held[0] == held[1] <= 2 * 256 + 61 + 64


def test_bad_use_is_refused_in_one_line():
    r = RunningDff(10, 2, 20.0)
    with pytest.raises(InputError, match="expected"):
        r.push(np.ones((3, 3)))
    with pytest.raises(InputError, match="11 frames pushed"):
        r.push(np.ones((11, 2)))
    with pytest.raises(InputError, match="after 0 of 10"):
        r.finish()
    with pytest.raises(InputError, match="window_s > 0"):
        RunningDff(10, 2, 20.0, window_s=0.0)
    with pytest.raises(InputError, match="skip"):
        RunningDff(10, 2, 20.0, skip=11)
