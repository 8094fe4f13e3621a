"""The instrument model: the supplement's printed numbers, validation, TOML round trip."""

import math
import warnings

import numpy as np
import pytest

from lfmloc.errors import OpticsError
from lfmloc.optics import FNumberMismatchWarning, Microscope, levoy_depth_of_field_um


def test_supplement_numbers_at_650nm(scope):
    # Supplement B and C.5, evaluated at lambda = 0.65 um as the supplement does.
    wl = 0.65
    assert round(scope.sparrow_limit_um(wl), 2) == 7.64
    # The supplement divides by its rounded 7.64 um: 125 / 7.64 = 16.36 and, with that N,
    # DOF = 87.64 um. Unrounded, the same formulas give 16.37 and 87.71 um: the deviation
    # is the supplement's intermediate rounding, accepted here and stated in
    # docs/explanation/physics.md.
    n_printed = scope.lenslet_pitch_um / round(scope.sparrow_limit_um(wl), 2)
    assert round(n_printed, 2) == 16.36
    assert round(levoy_depth_of_field_um(round(n_printed, 2), wl, 1.0, 1.0), 2) == 87.64
    assert round(scope.angular_samples_per_lenslet(wl), 2) == 16.37
    assert round(scope.depth_of_field_um(wl, index=1.0), 2) == 87.71
    assert scope.lenslet_pitch_specimen_um == pytest.approx(5.0, abs=1e-12)
    assert round(scope.pixels_per_lenslet, 1) == 19.2
    assert scope.rectified_pixels_per_lenslet == 19
    assert round(scope.sensor_size_um[0] / 1000, 2) == 13.31
    assert round(scope.field_of_view_um[0], 2) == 532.48
    assert scope.lenslets_across == (106, 106)
    assert round(scope.lenslet_pitch_um / scope.lenslet_focal_length_um, 4) == 0.1
    assert round(math.degrees(scope.angular_range_rad), 2) == 5.72  # exact 2 atan(d / 2f)
    assert round(math.degrees(scope.lenslet_pitch_um / scope.lenslet_focal_length_um), 2) == 5.73
    # the angle per pixel: the supplement's 0.1 rad / 19.2 px = 0.2984 deg, printed 0.2986
    # (its rounding); ours from pixel / f_ML is 0.2979 deg, within 0.001 deg of both
    assert abs(math.degrees(scope.angular_step_rad) - 0.2986) < 1e-3
    assert round(math.degrees(scope.angular_step_rad), 4) == 0.2979
    assert scope.objective_focal_length_mm == pytest.approx(7.2)
    assert scope.image_side_na == pytest.approx(0.04)
    assert scope.objective_image_f_number == pytest.approx(12.5)
    assert scope.lenslet_f_number == pytest.approx(10.0)


def test_aperture_and_collection(scope):
    alpha = scope.aperture_half_angle_rad
    assert math.sin(alpha) * scope.medium_index == pytest.approx(scope.numerical_aperture)
    # solid-angle fraction of a cone of half-angle alpha
    assert scope.collection_efficiency == pytest.approx(
        2 * math.pi * (1 - math.cos(alpha)) / (4 * math.pi)
    )


def test_f_number_check(scope):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert scope.check_f_number()  # the paper's f/10 behind f/12.5 does not warn
    slow = scope.replace(lenslet_focal_length_um=2000.0)  # f/16: micro-images overlap
    with pytest.warns(FNumberMismatchWarning, match="overlap"):
        assert not slow.check_f_number()
    fast = scope.replace(lenslet_focal_length_um=500.0)
    with pytest.warns(FNumberMismatchWarning, match="fills only"):
        assert not fast.check_f_number()


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"numerical_aperture": 1.4}, "numerical_aperture = 1.4 is not below medium_index"),
        ({"numerical_aperture": 1.33}, "not below medium_index"),
        ({"wavelength_um": 520.0}, "looks like nanometres"),
        ({"lenslet_pitch_um": 0.0}, "lenslet_pitch_um = 0 is out of range"),
        ({"pixel_size_um": -6.5}, "pixel_size_um"),
        ({"magnification": float("nan")}, "magnification must be finite"),
        ({"sensor_shape_px": (2048, 0)}, "sensor_shape_px"),
        ({"sensor_shape_px": (2048.5, 2048)}, "sensor_shape_px"),
        ({"lenslet_shape": "hexagonal"}, "lenslet_shape"),
        ({"medium_index": "water"}, "medium_index must be a number"),
    ],
)
def test_bad_optics_one_line_error(scope, changes, match):
    with pytest.raises(OpticsError, match=match) as exc:
        scope.replace(**changes)
    assert "\n" not in str(exc.value)


def test_toml_round_trip(scope, tmp_path):
    path = tmp_path / "scope.toml"
    path.write_text(scope.to_toml())
    assert Microscope.from_toml(path) == scope
    other = scope.replace(numerical_aperture=0.8, sensor_shape_px=(512, 640))
    assert Microscope.from_toml_string(other.to_toml()) == other


def test_toml_errors(scope, tmp_path):
    text = scope.to_toml()
    with pytest.raises(OpticsError, match="unknown key.*focal_mm"):
        Microscope.from_toml_string(text + "focal_mm = 3\n")
    with pytest.raises(OpticsError, match="missing key.*wavelength_um"):
        Microscope.from_toml_string(
            "\n".join(line for line in text.splitlines() if "wavelength" not in line)
        )
    with pytest.raises(OpticsError, match="not valid TOML"):
        Microscope.from_toml_string("[microscope\n")
    with pytest.raises(OpticsError, match="does not exist"):
        Microscope.from_toml(tmp_path / "nope.toml")
    with pytest.raises(OpticsError, match="unknown preset"):
        Microscope.preset("broxton2013")


def test_aberrations_toml_round_trip(scope):
    ab = scope.replace(zernike_rad=[[11, 0.5], [5, -0.3], [1, 0.1]], native_plane_offset_um=-4.25)
    assert ab.zernike_rad == ((1, 0.1), (5, -0.3), (11, 0.5))  # sorted tuples
    text = ab.to_toml()
    assert "zernike_rad = [[1, 0.1], [5, -0.3], [11, 0.5]]" in text
    assert "native_plane_offset_um = -4.25" in text
    back = Microscope.from_toml_string(text)
    assert back == ab and back.to_toml() == text
    assert Microscope.from_dict(ab.to_dict()) == ab
    ideal = Microscope.from_toml_string(scope.to_toml())
    assert ideal == scope and ideal.zernike_rad == () and "zernike_rad = []" in scope.to_toml()
    rows = dict((q, v) for q, v, _ in ab.derived_table())
    assert rows["pupil aberrations (Noll, RMS phase)"] == "Z1 0.1, Z5 -0.3, Z11 0.5"
    assert len(ab.derived_table()) == len(scope.derived_table()) + 2
    assert hash(ab) != hash(scope)


def test_old_toml_without_aberrations_loads(scope):
    # a file written before the pupil phase existed has neither key
    old = "\n".join(
        line
        for line in scope.to_toml().splitlines()
        if not line.startswith(("zernike_rad", "native_plane_offset_um"))
    )
    assert "zernike_rad" not in old
    got = Microscope.from_toml_string(old)
    assert got == scope and got.zernike_rad == () and got.native_plane_offset_um == 0.0
    # the other keys are still required
    with pytest.raises(OpticsError, match="missing key.*pixel_size_um"):
        Microscope.from_toml_string(old.replace("pixel_size_um = 6.5", ""))


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"zernike_rad": ((0, 0.1),)}, "Noll index must be an integer >= 1"),
        ({"zernike_rad": ((4.5, 0.1),)}, "Noll index must be an integer >= 1"),
        ({"zernike_rad": ((True, 0.1),)}, "Noll index must be an integer"),
        ({"zernike_rad": ((5, float("nan")),)}, "coefficient must be a finite number"),
        ({"zernike_rad": ((5, "x"),)}, "coefficient must be a finite number"),
        ({"zernike_rad": ((5, 20.5),)}, "above 20 rad"),
        ({"zernike_rad": ((5, -25.0),)}, "above 20 rad"),
        ({"zernike_rad": ((5, 0.1), (5, 0.2))}, "Noll index 5 twice"),
        ({"zernike_rad": ((5, 0.1, 2),)}, "not a pair"),
        ({"zernike_rad": (5, 0.1)}, "not a pair"),
        ({"zernike_rad": "11 0.5"}, "not a list of pairs"),
        ({"zernike_rad": ((500, 0.1),)}, "Noll index above 231"),
        ({"native_plane_offset_um": float("inf")}, "native_plane_offset_um must be a finite"),
        ({"native_plane_offset_um": "5"}, "native_plane_offset_um must be a finite"),
        ({"native_plane_offset_um": 2000.0}, "native_plane_offset_um = 2000 um is out of range"),
    ],
)
def test_bad_aberrations_one_line_error(scope, changes, match):
    with pytest.raises(OpticsError, match=match) as exc:
        scope.replace(**changes)
    assert "\n" not in str(exc.value)


def test_aberrations_accepted_at_the_limits(scope):
    ok = scope.replace(zernike_rad=((1, 3.0), (231, -20.0), (2, 20.0)), native_plane_offset_um=-1e3)
    assert ok.zernike_rad[-1] == (231, -20.0)
    text = ok.to_toml().replace("zernike_rad = [[1, 3.0]", "zernike_rad = [[1, 3]")  # TOML int
    assert Microscope.from_toml_string(text) == ok


def test_depth_uncertainty_round_trips_and_old_files_get_the_defaults(scope):
    from lfmloc.optics import DEPTH_OFFSET_SIG_UM, DEPTH_SCALE_SIG_REL

    known = scope.replace(depth_offset_sig_um=0.05, depth_scale_sig_rel=0.0)
    back = Microscope.from_toml_string(known.to_toml())
    assert back == known and back.depth_scale_sig_rel == 0.0
    old = "\n".join(line for line in scope.to_toml().splitlines() if "_sig_" not in line)
    got = Microscope.from_toml_string(old)
    assert (got.depth_offset_sig_um, got.depth_scale_sig_rel) == (
        DEPTH_OFFSET_SIG_UM,
        DEPTH_SCALE_SIG_REL,
    )
    # the patterns do not depend on how well the depth is known: same cache keys
    from lfmloc import forward

    assert forward.optics_key(known) == forward.optics_key(scope)


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(depth_offset_sig_um=-0.1), "depth_offset_sig_um must be a number from 0"),
        (dict(depth_scale_sig_rel=1.5), "depth_scale_sig_rel must be a number from 0 to 1"),
        (dict(depth_scale_sig_rel=math.nan), "depth_scale_sig_rel must be a number"),
        (dict(depth_offset_sig_um=True), "depth_offset_sig_um must be a number"),
    ],
)
def test_bad_depth_uncertainty_one_line_error(scope, changes, match):
    with pytest.raises(OpticsError, match=match):
        scope.replace(**changes)


def test_depth_sigma_adds_the_shared_error_in_quadrature_from_the_native_plane(scope):
    m = scope.replace(depth_offset_sig_um=0.3, depth_scale_sig_rel=0.02, native_plane_offset_um=5.0)
    z = np.array([5.0, 25.0, -15.0, 5.0])
    fit = np.array([0.0, 0.0, 0.0, 0.4])
    got = m.depth_sigma_um(z, fit)
    # at the native plane only the origin's error; 20 um away the scale's 0.4 um joins it
    np.testing.assert_allclose(got, [0.3, 0.5, 0.5, 0.5])
    none = m.replace(depth_offset_sig_um=0.0, depth_scale_sig_rel=0.0)
    np.testing.assert_array_equal(none.depth_sigma_um(z, fit), fit)
    assert np.all(m.depth_sigma_um(z, fit) >= fit)
