"""The effective optics from a white image: the lenslet focal length (or, pinned, the NA) that
explains the micro-images' fill, and the optics left alone when they already explain it."""

import json

import numpy as np
import pytest

from lfmloc.decode.effective import (
    ADJUSTABLE,
    MIN_TOLERANCE,
    EffectiveOptics,
    effective_optics,
    flatten_transmission,
    pupil_transmission,
)
from lfmloc.decode.grid import LensletGrid
from lfmloc.errors import InputError
from lfmloc.forward import simulate as sim
from lfmloc.optics import Microscope

#: The half-maximum fill of the model's white image reads the paper's optics' own fill within
#: 0.5 % (tests/test_calibrate.py asserts 0.03 of 0.8); the lenslet focal length is
#: proportional to the fill, so it is recovered within 2 %.
F_TOLERANCE = 0.02


@pytest.fixture(scope="module")
def nominal():
    return Microscope.preset().replace(sensor_shape_px=(384, 384))


@pytest.fixture(scope="module")
def grid(nominal):
    return LensletGrid.from_optics(nominal, 0.7, (0.2, -0.3))


def white_of(optics, grid, seed=3, photons=400.0):
    return sim.white_image(optics, grid, seed, camera=sim.Camera(), mean_photons=photons)


@pytest.mark.parametrize("factor", [0.8, 1.15])
def test_recovers_the_true_lenslet_focal_length(nominal, grid, factor):
    """Micro-images of lenslets 20 % shorter or 15 % longer than the nominal: the lenslet focal
    length comes back within 2 % of the truth, the NA and everything else stay as given."""
    true_f = nominal.lenslet_focal_length_um * factor
    truth = nominal.replace(lenslet_focal_length_um=true_f)
    eff = effective_optics(white_of(truth, grid), grid, nominal)
    assert isinstance(eff, EffectiveOptics)
    assert eff.changed == "lenslet_focal_length_um" and not eff.agrees
    assert eff.after == pytest.approx(true_f, rel=F_TOLERANCE)
    assert eff.optics.lenslet_focal_length_um == eff.after
    assert eff.before == nominal.lenslet_focal_length_um
    assert eff.relative_change == pytest.approx(factor - 1.0, abs=F_TOLERANCE * factor)
    # only the lenslet focal length moved; the NA is the objective's, as given
    others = {k: v for k, v in eff.optics.to_dict().items() if k != "lenslet_focal_length_um"}
    assert others == {k: v for k, v in nominal.to_dict().items() if k in others}
    # the effective optics predict the fill that was measured
    assert eff.optics.micro_image_fill == pytest.approx(eff.measured_fill, rel=1e-9)
    assert eff.predicted_fill == nominal.micro_image_fill
    assert eff.n_lenslets >= 100 and eff.n_tiles >= 4


def test_nominal_white_image_changes_nothing(nominal, grid):
    eff = effective_optics(white_of(nominal, grid), grid, nominal)
    assert eff.agrees and eff.changed is None
    assert eff.optics == nominal and eff.relative_change == 0.0
    assert "unchanged" in eff.summary
    assert eff.measured_fill == pytest.approx(nominal.micro_image_fill, rel=eff.tolerance)


def test_tolerance_follows_the_spread_over_tiles(nominal, grid):
    """A fill difference inside the tolerance (0.5 %) is left alone, one outside it (4 %) is
    not; the tolerance is at least two tile-to-tile spreads, and a noisier white image (fewer
    photons: a larger spread) has the larger one."""
    near = effective_optics(
        white_of(nominal.replace(lenslet_focal_length_um=1256.0), grid), grid, nominal
    )
    far = effective_optics(
        white_of(nominal.replace(lenslet_focal_length_um=1300.0), grid), grid, nominal
    )
    assert near.changed is None and far.changed == "lenslet_focal_length_um"
    for e in (near, far):
        assert e.tolerance >= max(2 * e.fill_spread / e.measured_fill, MIN_TOLERANCE) - 1e-12
    noisy = effective_optics(white_of(nominal, grid, photons=3.0), grid, nominal)
    assert noisy.fill_spread > near.fill_spread
    assert noisy.tolerance >= 2 * noisy.fill_spread / noisy.measured_fill - 1e-12


def test_pinned_lenslet_focal_length_changes_the_na(nominal, grid):
    """With the lenslet focal length pinned the NA takes the change (NA and f_ML set the fill
    alike: 0.8 x the fill is 0.8 x the NA); with both pinned nothing changes and the record
    says the optics disagree."""
    truth = nominal.replace(lenslet_focal_length_um=1000.0)
    white = white_of(truth, grid)
    eff = effective_optics(white, grid, nominal, pin=["lenslet_focal_length_um"])
    assert eff.changed == "numerical_aperture"
    assert eff.optics.lenslet_focal_length_um == nominal.lenslet_focal_length_um
    assert eff.after == pytest.approx(0.8 * nominal.numerical_aperture, rel=F_TOLERANCE)
    assert eff.optics.numerical_aperture == eff.after
    assert eff.pinned == ("lenslet_focal_length_um",)
    both = effective_optics(white, grid, nominal, pin=ADJUSTABLE)
    assert both.changed is None and not both.agrees and both.optics == nominal
    assert "pinned" in both.summary and "unchanged" in both.summary
    # pinning the NA alone is the default's choice
    na = effective_optics(white, grid, nominal, pin="numerical_aperture")
    assert na.changed == "lenslet_focal_length_um"
    assert na.optics.numerical_aperture == nominal.numerical_aperture


def test_record_is_json_safe_and_says_what_changed(nominal, grid):
    truth = nominal.replace(lenslet_focal_length_um=1000.0)
    eff = effective_optics(white_of(truth, grid), grid, nominal)
    d = json.loads(json.dumps(eff.to_dict()))
    assert d["changed"] == "lenslet_focal_length_um"
    assert d["before"] == nominal.lenslet_focal_length_um
    assert d["after"] == pytest.approx(eff.after)
    assert d["measured_fill"] == pytest.approx(eff.measured_fill, abs=1e-4)
    assert d["effective_fill"] == pytest.approx(eff.measured_fill, abs=1e-4)
    assert d["n_lenslets"] == eff.n_lenslets and d["summary"] == eff.summary
    line = eff.summary
    assert "\n" not in line and f"{eff.before:.0f} um" in line and f"{eff.after:.0f} um" in line
    assert f"{eff.measured_fill:.3f}" in line and f"{nominal.micro_image_fill:.3f}" in line


def test_bad_input_is_refused_in_one_line(nominal, grid):
    white = white_of(nominal, grid)
    cases = [
        (white[:300], "300 x 384"),  # another camera's frame
        (np.stack([white, white]), "2-D"),
        (np.full(white.shape, 100.0), "blank"),
        (np.where(np.eye(384, dtype=bool), np.nan, white), "non-finite"),
    ]
    for img, words in cases:
        with pytest.raises(InputError, match=words) as err:
            effective_optics(img, grid, nominal)
        assert "\n" not in str(err.value)
    with pytest.raises(InputError, match="cannot pin 'magnification'"):
        effective_optics(white, grid, nominal, pin=["magnification"])


def _offsets_from_nodes(grid, shape):
    rr, cc = np.meshgrid(
        np.arange(shape[0], dtype=float), np.arange(shape[1], dtype=float), indexing="ij"
    )
    k, l = grid.sensor_to_lenslet(rr, cc)
    nr, nc = grid.lenslet_to_sensor(np.round(k), np.round(l))
    return rr - nr, cc - nc


def test_pupil_transmission_recovers_a_tilted_pupil_and_flattens_it(nominal, grid):
    """The model's own white image has a flat transmission (1 within 2 % over the support);
    a white image whose pupil passes light along a tilt (0.7 to 1.3 across the disc) gives
    that tilt back, and dividing the tilted white by it restores the model's micro-images."""
    model = sim.white_image(nominal, grid, vignetting=0.0).astype(float)
    flat = pupil_transmission(model + 100.0, grid, nominal, offset_adu=100.0)
    assert np.abs(flat.ratio[flat.support] - 1.0).max() < 0.02
    assert flat.n_lenslets >= 100
    dr, dc = _offsets_from_nodes(grid, model.shape)
    half = nominal.micro_image_fill * nominal.pixels_per_lenslet / 2
    tilt = 1.0 + 0.3 * np.clip(dc / half, -1, 1)  # brighter towards +col
    tilted = model * tilt + 100.0
    t = pupil_transmission(tilted, grid, nominal, offset_adu=100.0)
    want = t.at(np.zeros(5), np.linspace(-0.6, 0.6, 5) * half)
    assert want == pytest.approx(1.0 + 0.3 * np.linspace(-0.6, 0.6, 5), abs=0.03)
    assert t.at(np.linspace(-0.6, 0.6, 5) * half, np.zeros(5)) == pytest.approx(1.0, abs=0.03)
    back = flatten_transmission(tilted, grid, t, 100.0) - 100.0
    inside = model > 0.5 * model.max()
    assert np.abs(back[inside] / model[inside] - 1.0).max() < 0.05
    assert np.abs(tilted[inside] - 100.0 - model[inside]).max() / model.max() > 0.2
    json.dumps(t.to_dict())
    with pytest.raises(InputError, match="2-D"):
        flatten_transmission(tilted[None], grid, t, 100.0)
