"""The public Python functions refuse arguments of the wrong kind with a one-line InputError
naming the argument, what it must be and what was given, before any work."""

import numpy as np
import pytest

from lfmloc.camera import Camera, CameraWarning, check_offset
from lfmloc.decode.calibrate import calibrate_grid
from lfmloc.decode.grid import LensletGrid
from lfmloc.errors import InputError
from lfmloc.localize.models import prepare
from lfmloc.localize.settings import Settings
from lfmloc.optics import Microscope

SCOPE = Microscope.preset().replace(sensor_shape_px=(192, 192))


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize(
    "image, optics, match",
    [
        ("white.tif", SCOPE, r"image must be a 2-D array of numbers \(got str 'white.tif'\)"),
        (None, SCOPE, r"image must be a 2-D array .*\(got None\)"),
        (np.ones((192, 192)), "song2020", r"optics must be a Microscope \(got str 'song2020'\)"),
        (SCOPE, np.ones((192, 192)), r"image must be a 2-D array .*Microscope"),  # swapped
        (np.ones(192), SCOPE, r"image must be a 2-D array \(got shape \(192,\)\)"),
    ],
)
def test_calibrate_grid_argument_kinds(image, optics, match):
    with pytest.raises(InputError, match=match) as exc:
        calibrate_grid(image, optics)
    assert ":" in _one_line(exc)  # says what to do


@pytest.mark.parametrize(
    "args, match",
    [
        ((None, Settings()), r"optics must be a Microscope \(got None\)"),
        ((SCOPE, {"kind": "ray"}), r"settings must be a Settings \(got dict .*Settings\(\*\*"),
        ((Settings(), SCOPE), r"optics must be a Microscope \(got Settings"),  # swapped
        (("song2020", None), r"optics must be a Microscope \(got str 'song2020'\)"),
    ],
)
def test_prepare_argument_kinds(args, match):
    with pytest.raises(InputError, match=match) as exc:
        prepare(*args)
    _one_line(exc)


def test_prepare_refuses_a_dictionary_of_another_kind():
    with pytest.raises(InputError, match=r"dictionary must be a Dictionary \(got str"):
        prepare(SCOPE, Settings(), dictionary="dict.npz")


def test_check_offset_refuses_a_frame_mostly_below_the_offset():
    rng = np.random.default_rng(0)
    frame = rng.normal(100.0, 1.6, (64, 64)).round()
    frame[:8] += 2400  # a few lit rows, above the offset given
    with pytest.raises(InputError, match=r"of 2000 ADU \(the frame's median is 10\d") as exc:
        check_offset(frame, Camera(offset_adu=2000.0))
    assert "88 %" in _one_line(exc)  # the fraction below, measured
    # the right offset passes silently, a slightly high one warns
    assert check_offset(frame, Camera(offset_adu=100.0)) < 0.01
    with pytest.warns(CameraWarning, match="below the camera offset"):
        assert 0.05 < check_offset(frame, Camera(offset_adu=104.0)) < 0.5


@pytest.fixture(scope="module")
def cheap_models():
    return prepare(
        Microscope.preset(),
        Settings(kind="ray", depth_min_um=-10, depth_max_um=10, depth_step_um=5, refine=False),
    )


def test_localize_refuses_a_grid_path(cheap_models):
    from lfmloc.localize.pipeline import localize

    with pytest.raises(InputError, match=r"grid must be a LensletGrid \(got str 'grid.json'\)"):
        localize(np.ones((192, 192)), cheap_models, "grid.json", Camera())


def test_localize_refuses_a_frame_path(cheap_models):
    from lfmloc.localize.pipeline import localize

    grid = LensletGrid.from_optics(SCOPE)
    with pytest.raises(InputError, match=r"raw must be a 2-D array of numbers \(got str"):
        localize("raw.tif", cheap_models, grid, Camera())


def test_localize_refuses_swapped_and_none_arguments(cheap_models):
    from lfmloc.localize.pipeline import localize

    grid = LensletGrid.from_optics(SCOPE)
    with pytest.raises(InputError, match=r"camera must be a Camera \(got None\)"):
        localize(np.ones((192, 192)), cheap_models, grid, None)
    with pytest.raises(InputError, match=r"models must be a Models \(got LensletGrid"):
        localize(np.ones((192, 192)), grid, cheap_models, Camera())


def test_point_pattern_refuses_a_string_position():
    from lfmloc.forward import point_pattern

    with pytest.raises(InputError, match=r"x_um must be a number \(got str 'a'\)"):
        point_pattern(SCOPE, "a", 0, 12)
    with pytest.raises(InputError, match=r"optics must be a Microscope \(got str"):
        point_pattern("song2020", 0, 0, 12)
