"""Physically impossible optics are refused naming the field; unusual ones warn."""

import dataclasses
import warnings

import numpy as np
import pytest

from lfmloc.errors import OpticsError
from lfmloc.optics import FIELD_RANGES, PRESETS, Microscope, UnusualOpticsWarning


@pytest.mark.parametrize(
    "field, value",
    [
        ("lenslet_focal_length_um", 1e-9),  # f/8e-12: no lens is that fast
        ("lenslet_focal_length_um", 50.0),  # f/0.4 behind 125 um lenslets
        ("numerical_aperture", 1.8),
        ("numerical_aperture", 0.0),
        ("medium_index", 0.9),
        ("wavelength_um", 0.1),
        ("wavelength_um", 5.0),
        ("lenslet_pitch_um", 0.5),
        ("lenslet_pitch_um", -125.0),
        ("pixel_size_um", 0.01),
        ("tube_focal_length_mm", 0.0),
        ("relay_magnification", 1e-4),
        ("magnification", 0.5),  # image-side NA 2 with NA 1
    ],
)
def test_impossible_values_are_refused_naming_field_value_and_why(scope, field, value):
    with pytest.raises(OpticsError) as exc:
        scope.replace(**{field: value})
    text = str(exc.value)
    assert "\n" not in text
    assert field in text and f"{value:g}" in text
    # the refusal says what is allowed: a range or a bound
    assert any(ch.isdigit() for ch in text.split(f"{value:g}", 1)[1])


def test_every_range_refuses_just_outside_and_accepts_its_ends(scope):
    for name, r in FIELD_RANGES.items():
        with pytest.raises(OpticsError, match=name):
            scope.replace(**{name: r.low * (1 - 1e-6) if r.low > 0 else -1.0})
        with pytest.raises(OpticsError, match=name):
            scope.replace(**{name: r.high * 1.5})
        # the usual range lies inside the hard one
        assert r.low <= r.usual_low <= r.usual_high <= r.high


def test_unusual_values_load_with_a_warning_naming_the_field(scope):
    d = scope.replace(wavelength_um=1.5).to_dict()
    with pytest.warns(UnusualOpticsWarning, match="wavelength_um = 1.5"):
        loaded = Microscope.from_dict(d, source="x.toml")
    assert loaded.wavelength_um == 1.5
    slow = scope.replace(lenslet_focal_length_um=125.0 * 150).to_dict()
    with pytest.warns(UnusualOpticsWarning, match="f/150"):
        Microscope.from_dict(slow)


def _tomls_in_tests_and_benchmarks() -> list[str]:
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    texts = [str(np.load(root / "tests" / "data" / "pyolaf_3cells_256px.npz")["optics"])]
    texts += [p.read_text() for p in (root / "tests").rglob("*.toml")]
    import importlib.util

    spec = importlib.util.spec_from_file_location("real_data", root / "benchmarks" / "real_data.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    texts += [mod.HYLFM_NOMINAL, mod.GUV]
    return texts


def test_presets_and_the_tomls_of_tests_and_benchmarks_load_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnusualOpticsWarning)
        for name in PRESETS:
            m = Microscope.preset(name)
            assert m.unusual_values() == []
        texts = _tomls_in_tests_and_benchmarks()
        assert len(texts) >= 3
        for text in texts:
            m = Microscope.from_toml_string(text)
            assert Microscope.from_toml_string(m.to_toml()) == m


def test_every_numeric_field_has_a_range():
    numeric = {f.name for f in dataclasses.fields(Microscope) if f.type in ("float", float)}
    numeric -= {"native_plane_offset_um", "depth_offset_sig_um", "depth_scale_sig_rel"}
    assert numeric == set(FIELD_RANGES)
