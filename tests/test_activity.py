"""Simulated recordings: Poisson spikes, the indicator's kernel, frames built from footprints."""

import math

import numpy as np
import pytest

from lfmloc import io as lio
from lfmloc.camera import Camera
from lfmloc.cli import main
from lfmloc.decode.grid import LensletGrid
from lfmloc.errors import InputError
from lfmloc.forward.activity import (
    Activity,
    indicator_kernel,
    kernel_peak_time_s,
    recording_frame,
    slow_background,
)
from lfmloc.forward.simulate import Scene, cell_footprints


def test_spike_counts_are_poisson_at_the_rate():
    act = Activity(frame_rate_hz=20.0, spike_rate_hz=2.0)
    spikes = act.spike_times(4000, 100, np.random.default_rng(1))  # 5 s each: mean 10
    counts = np.array([len(s) for s in spikes])
    assert counts.mean() == pytest.approx(10.0, abs=3 * math.sqrt(10 / 4000))
    assert counts.var() / counts.mean() == pytest.approx(1.0, abs=0.07)  # Poisson: var = mean
    times = np.concatenate(spikes)
    assert times.min() >= 0 and times.max() < 5.0
    # uniform in time: each second holds a fifth of the spikes
    hist = np.histogram(times, bins=5, range=(0, 5))[0] / len(times)
    assert np.allclose(hist, 0.2, atol=0.01)
    # reproducible from the seed
    again = act.spike_times(4000, 100, np.random.default_rng(1))
    assert all(np.array_equal(a, b) for a, b in zip(spikes, again, strict=True))


def test_the_kernel_rises_and_decays_with_its_time_constants():
    rise, decay = 0.05, 0.4
    tp = kernel_peak_time_s(rise, decay)
    t = np.linspace(0, 3, 30001)
    h = indicator_kernel(t, rise, decay)
    assert t[np.argmax(h)] == pytest.approx(tp, abs=1e-3) and h.max() == pytest.approx(1.0)
    # the tail decays with tau_decay; the rise approaches with tau_rise
    late = (t > 1.0) & (t < 2.5)
    slope = np.polyfit(t[late], np.log(h[late]), 1)[0]
    assert -1 / slope == pytest.approx(decay, rel=1e-3)
    peak = math.exp(-tp / decay) - math.exp(-tp / rise)
    early = (t > 0.002) & (t < 0.1)
    gap = np.exp(-t[early] / decay) - h[early] * peak  # = exp(-t / tau_rise)
    assert -1 / np.polyfit(t[early], np.log(gap), 1)[0] == pytest.approx(rise, rel=1e-3)
    with pytest.raises(InputError):
        indicator_kernel(t, 0.5, 0.4)


def test_one_spike_gives_the_kernel_at_the_frame_times():
    act = Activity(frame_rate_hz=50.0, dff_per_spike=0.3)
    dff = act.dff([np.array([0.105]), np.array([])], 100)
    t = act.frame_times_s(100)
    want = 0.3 * indicator_kernel(t - 0.105, act.tau_rise_s, act.tau_decay_s)
    assert np.allclose(dff[:, 0], want, atol=1e-6) and not dff[:, 1].any()
    assert dff[:6, 0].max() == 0 and dff[6, 0] > 0  # nothing before the spike
    assert dff[:, 0].max() == pytest.approx(0.3, rel=0.02)
    tr = act.traces(np.array([1000.0, 50.0]), dff)
    assert np.allclose(tr[:, 0], 1000 * (1 + dff[:, 0])) and np.all(tr[:, 1] == 50)


def test_slow_background_is_slow_and_seeded():
    f = slow_background(2000, 20.0, 5, timescale_s=10.0, amplitude=0.1)
    assert f.std() == pytest.approx(0.1, rel=0.05) and abs(f.mean() - 1) < 1e-9
    assert np.abs(np.diff(f)).max() < 0.01  # frame-to-frame change far below its spread
    assert np.array_equal(f, slow_background(2000, 20.0, 5, timescale_s=10.0, amplitude=0.1))


def test_frames_are_footprints_times_traces_plus_background_within_noise(scope):
    shape = (160, 160)
    sized = scope.replace(sensor_shape_px=shape)
    grid = LensletGrid.from_optics(sized, 0.8, (0.2, -0.1))
    scene = Scene([-12.0, 15.0], [8.0, -10.0], [-6.0, 9.0], [5.0, 5.0], [3e4, 5e4])
    fp = cell_footprints(sized, scene, grid=grid)
    assert fp.shape == (2, *shape)
    s = fp.sum(axis=(1, 2))  # per detected photon; the second cell spills over the edge
    assert s[0] == pytest.approx(1.0, abs=0.03) and 0.5 < s[1] < s[0]
    act = Activity(spike_rate_hz=3.0)
    rng = np.random.default_rng(3)
    traces = act.traces(scene.brightness, act.dff(act.spike_times(2, 40, rng), 40))
    bg = np.full(shape, 4.0, np.float32)
    drift = slow_background(40, act.frame_rate_hz, rng)
    cam = Camera()
    chi2 = []
    for f in (0, 17, 39):
        expected = recording_frame(fp, bg, traces[f], drift[f])
        want = (traces[f][:, None, None] * fp).sum(0) + 4.0 * drift[f]
        assert np.allclose(expected, want, rtol=1e-4, atol=1e-3)
        photons = cam.to_photons(cam.record(expected, rng))
        chi2.append(np.mean((photons - expected) ** 2 / (expected + cam.read_variance_photons)))
    assert np.allclose(chi2, 1.0, atol=0.05)


def test_simulate_writes_a_recording(tmp_path, scope):
    out = tmp_path / "rec"
    args = [
        "simulate",
        "--out",
        str(out),
        "--sensor-px",
        "160",
        "--n-cells",
        "2",
        "--depth-range-um",
        "-10",
        "10",
        "--min-separation-um",
        "20",
        "--seed",
        "2",
        "--frames",
        "12",
        "--frame-rate-hz",
        "10",
        "--spike-rate-hz",
        "4",
        "--quiet",
    ]
    assert main(args) == 0
    src = lio.FrameSource(out / "raw.tif")
    assert len(src) == 12 and src.info.shape == (160, 160) and src.info.dtype == np.uint16
    truth = lio.read_table(out / "truth.csv")
    tr = lio.read_table(out / "truth_traces.csv")
    assert list(tr) == ["frame", "cell_0", "cell_1"] and np.array_equal(tr["frame"], range(12))
    sp = lio.read_table(out / "truth_spikes.csv", required=("cell", "time_s", "frame"))
    for i in range(2):
        base = truth["brightness"][i]
        mine = sp["time_s"][sp["cell"] == i]
        # the trace sits at its baseline until the cell's first spike, and above it after
        first = int(np.ceil(mine.min() * 10)) if len(mine) else 12
        assert np.allclose(tr[f"cell_{i}"][:first], base, rtol=1e-5)
        assert np.all(tr[f"cell_{i}"][first:] > base)
    # every frame's photons add up to the cells' photons of that frame
    scene = Scene(
        truth["x_um"], truth["y_um"], truth["z_um"], truth["radius_um"], truth["brightness"]
    )
    grid = LensletGrid.from_dict(lio.read_json(out / "grid.json"))
    fp = cell_footprints(scope.replace(sensor_shape_px=(160, 160)), scene, grid=grid)
    cam = Camera()
    for f in (0, 11):
        photons = cam.to_photons(src[f])
        expected = np.tensordot([tr["cell_0"][f], tr["cell_1"][f]], fp, axes=1)
        chi2 = np.mean((photons - expected) ** 2 / (expected + cam.read_variance_photons))
        assert chi2 == pytest.approx(1.0, abs=0.05)
    side = lio.read_json(out / "simulation.json")
    assert side["recording"]["frames"] == 12 and side["recording"]["tau_decay_s"] == 0.4


def test_a_recording_with_a_drifting_background(tmp_path):
    out = tmp_path / "rec"
    assert (
        main(
            [
                "simulate",
                "--out",
                str(out),
                "--sensor-px",
                "128",
                "--n-cells",
                "1",
                "--depth-range-um",
                "-5",
                "5",
                "--frames",
                "5",
                "--scattering",
                "--background-photons-per-px",
                "8",
                "--seed",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    side = lio.read_json(out / "simulation.json")
    lo, hi = side["simulation"]["background_factor_min_max"]
    assert 0.5 < lo <= hi < 1.5
    src = lio.FrameSource(out / "raw.tif")
    tr = lio.read_table(out / "truth_traces.csv")
    extra = (Camera().to_photons(src[0]).sum() - tr["cell_0"][0]) / 128**2
    assert lo * 8 * 0.8 < extra < hi * 8 * 1.2


def test_bad_indicator_times_are_one_line_errors(tmp_path, capsys):
    assert (
        main(
            [
                "simulate",
                "--out",
                str(tmp_path / "x"),
                "--sensor-px",
                "128",
                "--frames",
                "3",
                "--tau-rise-s",
                "1",
                "--tau-decay-s",
                "0.5",
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tau" in err[0]
    assert not (tmp_path / "x").exists()
