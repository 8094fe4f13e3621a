"""Calibration from a clear frame of a few cells: most lenslets dark, the lit ones hold spots."""

import numpy as np
import pytest

from lfmloc.decode.calibrate import calibrate_grid
from lfmloc.decode.grid import LensletGrid
from lfmloc.forward import simulate as sim
from lfmloc.optics import Microscope

SHAPE = (1024, 1024)


@pytest.fixture(scope="module")
def optics():
    return Microscope.preset().replace(sensor_shape_px=SHAPE)


def _centre_errors(truth: LensletGrid, est: LensletGrid) -> np.ndarray:
    """Distance (px) between each true lenslet centre on the sensor and the estimate's nearest."""
    kr, lr = truth.lenslet_range(SHAPE, whole=True)
    kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
    r, c = truth.lenslet_to_sensor(kk, ll)
    k2, l2 = est.sensor_to_lenslet(r, c)
    r2, c2 = est.lenslet_to_sensor(np.round(k2), np.round(l2))
    return np.hypot(r2 - r, c2 - c)


@pytest.mark.parametrize("seed", [1])
def test_clear_sparse_frame(optics, seed):
    rng = np.random.default_rng(seed)
    # a pitch 1 % off the optics' (within the 2 % that passes silently), a rotation, an offset
    pitch = optics.pixels_per_lenslet * 1.01
    rot = float(rng.uniform(-3, 3))
    origin = tuple(float(x) for x in (np.array(SHAPE) - 1) / 2 + rng.uniform(-9, 9, 2))
    truth = LensletGrid((pitch, pitch), rot, origin).recentred(SHAPE)
    scene = sim.random_scene(optics, rng, 12, depth_range_um=(-40, 40), min_separation_um=10)
    frame = sim.simulate(optics, scene, rng, grid=truth, camera=sim.Camera()).raw.astype(float)
    # the frame is sparse: most lenslet-sized blocks hold only camera noise
    b = 19
    blocks = frame[: SHAPE[0] // b * b, : SHAPE[1] // b * b]
    blocks = blocks.reshape(SHAPE[0] // b, b, SHAPE[1] // b, b).max(axis=(1, 3))
    assert np.mean(blocks > np.median(frame) + 30) < 0.5
    est, report = calibrate_grid(frame, optics, from_data=True)
    err = _centre_errors(truth, est)
    assert err.max() < 0.5, err.max()
    assert max(abs(p - pitch) for p in est.pitch_px) < 0.02
    assert abs(est.rotation_deg - rot) < 0.03
    assert report.n_lenslets_fitted > 0
