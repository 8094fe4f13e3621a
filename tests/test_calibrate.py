"""Lenslet-grid calibration on simulated white images and data: accuracy and refusals."""

import numpy as np
import pytest

from lfmloc.decode.calibrate import PitchMismatchWarning, calibrate_grid
from lfmloc.decode.grid import LensletGrid
from lfmloc.errors import InputError
from lfmloc.forward import simulate as sim
from lfmloc.optics import Microscope

SHAPE = (448, 448)


@pytest.fixture(scope="module")
def optics():
    return Microscope.preset().replace(sensor_shape_px=SHAPE)


def _centre_errors(truth, est, shape):
    kk, ll = np.meshgrid(np.arange(-14, 15), np.arange(-14, 15), indexing="ij")
    a = np.array(truth.lenslet_to_sensor(kk, ll))
    b = np.array(est.lenslet_to_sensor(kk, ll))
    inside = (a[0] > 0) & (a[0] < shape[0] - 1) & (a[1] > 0) & (a[1] < shape[1] - 1)
    return np.hypot(*(a - b))[inside]


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_white_image_accuracy(optics, seed):
    rng = np.random.default_rng(seed)
    truth = LensletGrid.from_optics(optics, rng.uniform(-5, 5), tuple(rng.uniform(-9, 9, 2)))
    white = sim.white_image(optics, truth, rng, camera=sim.Camera(), mean_photons=400.0)
    white = white.astype(float)
    hot = rng.integers(0, SHAPE[0], size=(30, 2))
    white[hot[:, 0], hot[:, 1]] = 65535  # hot pixels
    white[hot[:5, 1], hot[:5, 0]] = 0  # dead pixels
    est, report = calibrate_grid(white, optics)
    assert abs(est.pitch_px[0] - truth.pitch_px[0]) < 0.005
    assert abs(est.pitch_px[1] - truth.pitch_px[1]) < 0.005
    assert abs(est.rotation_deg - truth.rotation_deg) < 0.02
    assert _centre_errors(truth, est, SHAPE).max() < 0.1
    assert report.n_lenslets_fitted > 300


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda rng: np.zeros(SHAPE), "uniform"),
        (lambda rng: np.full(SHAPE, 500.0), "uniform"),
        (lambda rng: rng.poisson(100.0, SHAPE).astype(float), "no lenslet pattern"),
        (lambda rng: np.zeros((40, 40)), "smaller than 6 lenslets"),
        (lambda rng: np.full(SHAPE, np.nan), "NaN"),
        (lambda rng: np.zeros((3, 100, 100)), "2-D"),
    ],
)
def test_refusals(optics, make, match):
    with pytest.raises(InputError, match=match) as exc:
        calibrate_grid(make(np.random.default_rng(0)), optics)
    assert "\n" not in str(exc.value)


def test_pitch_mismatch_warns_then_is_refused(optics):
    """2-5 % from the optics' pitch warns (the grid is still measured right); more is refused:
    the optics file is wrong and positions would be scaled wrong."""
    truth = LensletGrid.from_optics(optics, 1.0)
    white = sim.white_image(optics, truth, vignetting=0.1)
    near = optics.replace(pixel_size_um=6.7)  # expects 18.66 px per lenslet: 3 % off
    with pytest.warns(PitchMismatchWarning, match="19.2"):
        est, _ = calibrate_grid(white, near)
    assert abs(est.pitch_px[0] - truth.pitch_px[0]) < 0.005
    wrong = optics.replace(pixel_size_um=6.9)  # expects 18.1 px per lenslet: 6 % off
    with pytest.raises(InputError, match="19.231 px is 6% from the optics' 18.116"):
        calibrate_grid(white, wrong)


def test_cli_calibrate(optics, tmp_path, capsys):
    import json

    from lfmloc import io as lio
    from lfmloc.cli import main

    truth = LensletGrid.from_optics(optics, -1.32, (2.0, -3.0))
    white = sim.white_image(optics, truth, 1, camera=sim.Camera())
    lio.write_tiff(tmp_path / "white.tif", white, 6.5)
    out = tmp_path / "grid.json"
    assert main(["calibrate", str(tmp_path / "white.tif"), "--out", str(out)]) == 0
    got = LensletGrid.from_dict(json.loads(out.read_text()))
    assert abs(got.rotation_deg + 1.32) < 0.02
    assert np.allclose(got.origin_px, truth.origin_px, atol=0.1)
    capsys.readouterr()
    assert main(["calibrate", str(tmp_path / "white.tif"), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    # --from-data with a stack (its mean is used); neither or both inputs are refused
    lio.write_tiff(tmp_path / "stack.tif", np.stack([white, white]), 6.5)
    out3 = tmp_path / "g3.json"
    assert main(["calibrate", "--from-data", str(tmp_path / "stack.tif"), "--out", str(out3)]) == 0
    assert json.loads(out3.read_text())["from_data"] is True
    capsys.readouterr()
    assert main(["calibrate", "--out", str(tmp_path / "g4.json")]) == 2
    assert "either a white image" in capsys.readouterr().err
    noise = np.random.default_rng(0).poisson(50, SHAPE).astype(np.uint16)
    lio.write_tiff(tmp_path / "noise.tif", noise)
    assert main(["calibrate", str(tmp_path / "noise.tif"), "--out", str(tmp_path / "g2.json")]) == 2
    assert "no lenslet pattern" in capsys.readouterr().err


@pytest.mark.parametrize("rotation", [20.0, -33.0])
def test_large_rotations(optics, rotation):
    truth = LensletGrid.from_optics(optics, rotation, (1.0, 2.0))
    est, _ = calibrate_grid(sim.white_image(optics, truth, vignetting=0.1), optics)
    assert abs(est.rotation_deg - rotation) < 0.02
    assert _centre_errors(truth, est, SHAPE).max() < 0.1


def test_anisotropic_pitch(optics):
    truth = LensletGrid((19.0, 19.6), 2.5, (224.1, 223.7)).recentred(SHAPE)
    est, _ = calibrate_grid(sim.white_image(optics, truth, vignetting=0.1), optics)
    assert abs(est.pitch_px[0] - 19.0) < 0.005 and abs(est.pitch_px[1] - 19.6) < 0.005
    assert _centre_errors(truth, est, SHAPE).max() < 0.1


def test_wrong_optics_by_a_factor_two_is_refused(optics):
    binned = optics.replace(pixel_size_um=3.25)  # 38.5 px per lenslet on this camera
    white = sim.white_image(binned, LensletGrid.from_optics(binned, 1.0), vignetting=0.1)
    with pytest.raises(InputError, match="does not fit|no lenslet pattern"):
        calibrate_grid(white, optics)


@pytest.mark.parametrize("seed, background", [(0, 5.0), (1, 20.0), (2, 5.0)])
def test_from_data_without_white_image(optics, seed, background):
    rng = np.random.default_rng(seed)
    rot = rng.uniform(-5, 5)
    truth = LensletGrid.from_optics(optics, rot, tuple(rng.uniform(-9, 9, 2)))
    scene = sim.random_scene(optics, rng, 8, depth_range_um=(-30, 30), min_separation_um=10)
    frame = sim.simulate(
        optics,
        scene,
        rng,
        grid=truth,
        camera=sim.Camera(),
        scattering=sim.Scattering(background_photons_per_px=background),
    ).raw.astype(float)
    est, _ = calibrate_grid(frame, optics, from_data=True)
    err = _centre_errors(truth, est, SHAPE)
    # measured on such 448 x 448 frames: <= 0.55 px, 0.03 px pitch, 0.01 deg; the
    # centroid step alone (no templates) is off by up to 1.8 px
    assert err.max() < 0.7
    assert max(abs(p - truth.pitch_px[0]) for p in est.pitch_px) < 0.04
    assert abs(est.rotation_deg - rot) < 0.03


def test_micro_images_measure_the_pupil_and_tell_another_instrument():
    """The fill measured on a simulated white image equals the optics' (0.80 for the paper's
    f/10 lenslets behind f/12.5); a 20x / NA 0.5 instrument with f/20 lenslets (fill 1.0, the
    same 19.23 px per lenslet) is told apart, with both numbers in the warning."""
    import warnings as w

    from lfmloc.decode.lightfield import rectify
    from lfmloc.decode.microimage import (
        FillMismatchWarning,
        check_fill,
        lightfield_fill,
        measure_micro_images,
    )

    paper = Microscope.preset().replace(sensor_shape_px=(384, 384))
    other = paper.replace(
        magnification=20.0, numerical_aperture=0.5, lenslet_focal_length_um=2500.0
    )
    for scope, fill in ((paper, 0.8), (other, 1.0)):
        grid = LensletGrid.from_optics(scope, 0.7, (0.2, -0.3))
        white = sim.white_image(scope, grid, 3, camera=sim.Camera())
        m = measure_micro_images(white, grid, scope)
        assert scope.micro_image_fill == pytest.approx(fill)
        assert m.fill == pytest.approx(fill, abs=0.03), m.summary()
        assert np.abs(m.centre_offset_px).max() < 0.1 and abs(m.telecentricity_px) < 0.1
        lf = rectify(white.astype(float) - 100.0, scope, grid)
        assert lightfield_fill(lf) == pytest.approx(fill, abs=0.05)
        with w.catch_warnings():
            w.simplefilter("error")
            assert check_fill(m.fill, scope)
    want = r"fill 0\.9\d+ of the lenslet pitch but the optics predict 0\.800"
    with pytest.warns(FillMismatchWarning, match=want):
        assert not check_fill(m.fill, paper, "the data")
