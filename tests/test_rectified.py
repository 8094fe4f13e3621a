"""Already rectified frames: the grid, pixel and fill that :func:`rectified_input` reads."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from lfmloc import Microscope
from lfmloc.decode.grid import LensletGrid
from lfmloc.decode.lightfield import rectify
from lfmloc.decode.rectified import rectified_input
from lfmloc.errors import InputError
from lfmloc.forward.simulate import white_image

P = 15  # px per lenslet of the rectified frames
SHAPE = (16 * P, 18 * P)
TRUE_CENTRE = (7.6, 6.3)  # lenslet centre inside each patch (px): off the middle pixel, 7
TRUE_FML_UM = 1400.0  # the instrument's lenslets; the nominal optics say 1250 um


def _nominal() -> Microscope:
    return Microscope.preset()


def _frame(centre: tuple[float, float], seed: int = 0) -> np.ndarray:
    """A tissue-like rectified frame: the pupil's image behind every lenslet of a grid with
    ``P`` px per lenslet and its centres at ``centre`` in every patch, lit unevenly across the
    field (a smooth random brightness) and with photon noise."""
    true = _nominal().replace(
        pixel_size_um=125.0 / P, sensor_shape_px=SHAPE, lenslet_focal_length_um=TRUE_FML_UM
    )
    grid = LensletGrid((float(P), float(P)), 0.0, centre).recentred(SHAPE)
    white = white_image(true, grid, vignetting=0.0, mean_photons=300.0).astype(np.float64)
    rng = np.random.default_rng(seed)
    light = 1.0 + 0.6 * gaussian_filter(rng.standard_normal(SHAPE), 3 * P) / 0.01
    light = np.clip(light, 0.2, None)
    return rng.poisson(white * light).astype(np.float64)


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return _frame(TRUE_CENTRE)


@pytest.fixture(scope="module")
def record(frame):
    return rectified_input(frame, _nominal(), P)


def test_recovers_the_lenslet_centres(record):
    c, s = np.array(record.centre_px), np.array(record.centre_sig_px)
    assert np.all(np.abs(c - TRUE_CENTRE) < 0.15)
    assert np.all(s > 0) and np.all(s < 0.2)
    assert record.centre_measured and record.n_tiles > 1
    off = np.array(record.centre_offset_px)
    assert np.allclose(off, c - (P - 1) / 2.0)


def test_grid_follows_the_measured_centre(record):
    g = record.grid
    assert g.pitch_px == (float(P), float(P)) and g.rotation_deg == 0.0
    inside = np.mod(np.array(g.origin_px) + 0.5, P) - 0.5
    assert np.allclose(inside, record.centre_px)
    # the origin is the lenslet nearest the frame's centre
    mid = (np.array(SHAPE) - 1) / 2.0
    assert np.all(np.abs(np.array(g.origin_px) - mid) <= P / 2.0)
    # centres off the middle cut one patch per axis at the frame's edge
    assert g.lenslets == (SHAPE[0] // P - 1, SHAPE[1] // P - 1)


def test_pixel_from_the_resampling(record):
    o = record.optics
    assert o.sensor_shape_px == SHAPE
    assert o.pixels_per_lenslet == pytest.approx(P)
    assert o.pixel_size_um == pytest.approx(125.0 / P)
    assert o.lenslet_focal_length_um == _nominal().lenslet_focal_length_um


def test_recovers_the_fill_and_the_lenslet_focal_length(record):
    truth = _nominal().replace(lenslet_focal_length_um=TRUE_FML_UM)
    e = record.effective
    assert e.measured_fill == pytest.approx(truth.micro_image_fill, abs=0.03)
    assert e.changed == "lenslet_focal_length_um"
    assert e.after == pytest.approx(TRUE_FML_UM, rel=0.03)
    assert e.optics.pixel_size_um == record.optics.pixel_size_um
    assert "frame" in record.summary and "\n" not in record.summary
    assert f"lenslet focal length {e.before:.0f} um -> {e.after:.0f} um" in record.summary
    d = record.to_dict()
    assert d["fill"]["after"] == pytest.approx(e.after) and "summary" not in d["fill"]


def test_shifting_the_frame_moves_the_centre(frame, record):
    moved = rectified_input(np.roll(frame, (2, -1), axis=(0, 1)), _nominal(), P)
    d = np.array(moved.centre_px) - np.array(record.centre_px)
    assert np.allclose(d, (2.0, -1.0), atol=0.1)


def test_rectified_light_field_is_centred(frame, record):
    lf = rectify(frame, record.optics, record.grid, n_angular=P)
    assert lf.n_angular == P
    mean = lf.data[:, :, lf.mask].mean(axis=2)
    at_mid = rectified_input(np.tile(mean, (6, 6)), _nominal(), P)
    assert np.all(np.abs(np.array(at_mid.centre_offset_px)) < 0.15)


def test_given_centre_is_used(frame):
    rec = rectified_input(frame, _nominal(), P, centre_px=(7.0, 7.0))
    assert rec.centre_px == (7.0, 7.0) and rec.centre_sig_px == (0.0, 0.0)
    assert not rec.centre_measured and rec.n_tiles == 0
    assert np.allclose(np.mod(rec.grid.origin_px, P), 7.0)
    assert rec.grid.lenslets == (SHAPE[0] // P, SHAPE[1] // P)
    d = rec.to_dict()
    assert d["centre_measured"] is False and d["fill_source"] == "frame"


@pytest.mark.parametrize(
    ("args", "kwargs", "words"),
    [
        ((np.ones(SHAPE), 15.2), {}, "whole number"),
        ((np.ones(SHAPE), True), {}, "whole number"),
        ((np.ones(SHAPE), 2), {}, "at least 3"),
        ((np.ones((SHAPE[0] + 1, SHAPE[1])), P), {}, "not a whole number of 15 x 15"),
        ((np.ones((3 * P, 10 * P)), P), {}, "patches"),
        ((np.ones((2, *SHAPE)), P), {}, "2-D"),
        ((np.ones(SHAPE), P), {}, "blank"),
        ((np.full(SHAPE, np.nan), P), {}, "NaN"),
        ((None, P), {"centre_px": (7.0, 15.0)}, "outside"),
        ((None, P), {"centre_px": (7.0,)}, "two finite"),
    ],
)
def test_bad_input_is_refused(frame, args, kwargs, words):
    data = frame if args[0] is None else args[0]
    with pytest.raises(InputError, match=words) as info:
        rectified_input(data, _nominal(), args[1], **kwargs)
    assert "\n" not in str(info.value)
