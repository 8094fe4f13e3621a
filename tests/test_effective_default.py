"""The effective optics on the white-image path: a run from nominal optics whose lenslet focal
length is wrong uses the lenslet focal length the white image shows, records it, and localizes
beads as well as the true optics do; pins and --fixed-optics keep what they name."""

import json

import numpy as np
import pytest

from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.data import open_data
from lfmloc.errors import OpticsError
from lfmloc.forward.build import PSF_FIELDS, optics_key
from lfmloc.localize.evaluate import evaluate
from lfmloc.localize.settings import settings_from_options
from lfmloc.optics import PINNABLE, Microscope

#: The lenslet focal length the white image shows is recovered within 2 % of the truth
#: (tests/test_effective_optics.py).
F_TOLERANCE = 0.02
DEPTHS = ["-12", "12", "1"]


@pytest.fixture(scope="module")
def bench(tmp_path_factory, session_cache):
    """Three beads within -8..8 um simulated with lenslets 0.8 x as long as the nominal
    optics say (f_ML 1000 against 1250 um), with their white image."""
    d = tmp_path_factory.mktemp("eff")
    nominal = Microscope.preset().replace(sensor_shape_px=(384, 384))
    true = nominal.replace(lenslet_focal_length_um=0.8 * nominal.lenslet_focal_length_um)
    (d / "nominal.toml").write_text(nominal.to_toml())
    (d / "true.toml").write_text(true.to_toml())
    (d / "pinned.toml").write_text(nominal.replace(pinned=("lenslet_focal_length_um",)).to_toml())
    args = ["simulate", "--optics", str(d / "true.toml"), "--out", str(d / "sim")]
    args += [
        "--sensor-px",
        "384",
        "--n-cells",
        "0",
        "--n-beads",
        "3",
        "--depth-range-um",
        "-8",
        "8",
    ]
    args += ["--min-separation-um", "25", "--seed", "5", "--rotation-deg", "0.4", "--quiet"]
    assert main(args) == 0
    return {"dir": d, "nominal": nominal, "true": true, "sim": d / "sim"}


def _localize(bench, name, optics, *extra):
    out = bench["dir"] / name / "beads.csv"
    args = ["localize", str(bench["sim"] / "raw.tif"), "--white", str(bench["sim"] / "white.tif")]
    args += ["--optics", str(bench["dir"] / optics), "--kind", "point", "--depths-um", *DEPTHS]
    assert main([*args, "--out", str(out), "--quiet", *extra]) == 0
    table = lio.read_table(out)
    truth = lio.read_table(bench["sim"] / "truth.csv")
    est = np.column_stack([table["x_um"], table["y_um"], table["z_um"]])
    ref = np.column_stack([truth["x_um"], truth["y_um"], truth["z_um"]])
    side = json.loads(out.with_suffix(".json").read_text())
    return side, evaluate(est, ref, max_dist_um=5.0)


def test_localize_from_nominal_optics_uses_and_records_the_effective_ones(bench, capsys):
    side, ev = _localize(bench, "nominal", "nominal.toml")
    printed = capsys.readouterr().out
    eff = side["effective_optics"]
    true_f = bench["true"].lenslet_focal_length_um
    assert eff["changed"] == "lenslet_focal_length_um" and not eff["agrees"]
    assert eff["before"] == bench["nominal"].lenslet_focal_length_um
    assert eff["after"] == pytest.approx(true_f, rel=F_TOLERANCE)
    # the optics the models were built for are the effective ones, and the NA is the given one
    assert side["optics"]["lenslet_focal_length_um"] == eff["after"]
    assert side["optics"]["numerical_aperture"] == bench["nominal"].numerical_aperture
    assert eff["summary"] in printed
    # as good as the true optics (given and left alone)
    side_true, ev_true = _localize(bench, "true", "true.toml", "--fixed-optics")
    assert side_true["optics"]["lenslet_focal_length_um"] == true_f
    assert ev_true.recall == 1.0
    assert ev.recall == ev_true.recall and ev.precision == ev_true.precision
    # a 2 % depth scale over beads within 8 um moves them by at most 0.16 um
    assert ev.rmse_3d_um <= ev_true.rmse_3d_um + 0.25


def test_fixed_optics_change_nothing_and_still_say_what_the_white_image_shows(bench, capsys):
    side, ev = _localize(bench, "fixed", "nominal.toml", "--fixed-optics")
    assert side["optics"] == bench["nominal"].to_dict()
    eff = side["effective_optics"]
    assert eff["changed"] is None and not eff["agrees"] and eff["pinned"] == list(PINNABLE)
    assert "pinned, optics unchanged" in capsys.readouterr().out
    # and the true optics are left alone by the adjustment too (the fill agrees)
    settings = settings_from_options(kind="point", depths_um=(-12.0, 12.0, 1.0))
    with open_data(
        bench["sim"] / "raw.tif", bench["true"], settings, white=bench["sim"] / "white.tif"
    ) as data:
        assert data.effective.agrees and data.optics == bench["true"]


def test_a_pinned_lenslet_focal_length_moves_the_na(bench):
    settings = settings_from_options(kind="point", depths_um=(-12.0, 12.0, 1.0))
    pinned = Microscope.from_toml(bench["dir"] / "pinned.toml")
    with open_data(
        bench["sim"] / "raw.tif", pinned, settings, white=bench["sim"] / "white.tif"
    ) as data:
        assert data.effective.changed == "numerical_aperture"
        assert data.optics.lenslet_focal_length_um == bench["nominal"].lenslet_focal_length_um
        na = 0.8 * bench["nominal"].numerical_aperture  # the fill is proportional to NA x f_ML
        assert data.optics.numerical_aperture == pytest.approx(na, rel=F_TOLERANCE)
        assert data.record()["effective_optics"]["pinned"] == ["lenslet_focal_length_um"]
    # a grid.json path has no white image: the optics stay as given, nothing is recorded
    with open_data(
        bench["sim"] / "raw.tif", bench["nominal"], settings, grid=bench["sim"] / "grid.json"
    ) as data:
        assert data.effective is None and "effective_optics" not in data.record()
        assert data.optics == bench["nominal"]


def test_calibrate_writes_the_effective_optics(bench, tmp_path, capsys):
    toml = tmp_path / "effective.toml"
    white = str(bench["sim"] / "white.tif")
    args = ["calibrate", white, "--optics", str(bench["dir"] / "nominal.toml")]
    assert main([*args, "--out", str(tmp_path / "grid.json"), "--write-optics", str(toml)]) == 0
    out = capsys.readouterr().out
    assert "effective optics:" in out and "lenslet focal length 1250 um ->" in out
    written = Microscope.from_toml(toml)
    true_f = bench["true"].lenslet_focal_length_um
    assert written.lenslet_focal_length_um == pytest.approx(true_f, rel=F_TOLERANCE)
    grid = json.loads((tmp_path / "grid.json").read_text())
    assert grid["effective_optics"]["after"] == written.lenslet_focal_length_um
    # calibrating again with the written optics leaves them alone
    again = ["calibrate", white, "--optics", str(toml), "--out", str(tmp_path / "g2.json")]
    assert main(again) == 0
    assert "optics unchanged" in capsys.readouterr().out
    # without a white image there is no fill to measure
    bad = ["calibrate", "--from-data", str(bench["sim"] / "raw.tif"), "--out"]
    assert main([*bad, str(tmp_path / "g3.json"), "--write-optics", str(tmp_path / "x.toml")]) == 2
    assert "--write-optics needs a white image" in capsys.readouterr().err


def test_pins_are_written_read_checked_and_no_part_of_the_model_key():
    scope = Microscope.preset()
    pinned = scope.replace(pinned=["numerical_aperture", "lenslet_focal_length_um"])
    assert pinned.pinned == PINNABLE  # in PINNABLE's order
    assert Microscope.from_toml_string(pinned.to_toml()) == pinned
    assert 'pinned = ["lenslet_focal_length_um", "numerical_aperture"]' in pinned.to_toml()
    assert Microscope.from_toml_string(scope.to_toml()).pinned == ()
    old = {k: v for k, v in scope.to_dict().items() if k != "pinned"}  # files without the key
    assert Microscope.from_dict(old) == scope
    assert "pinned" not in PSF_FIELDS and optics_key(pinned) == optics_key(scope)
    for bad in (["magnification"], [3], 7):
        with pytest.raises(OpticsError, match="pinned") as exc:
            scope.replace(pinned=bad)
        assert "\n" not in str(exc.value)


def test_beads_beyond_the_depth_range_are_named_in_a_warning(bench, monkeypatch, capsys):
    """A range that stops short of the deepest bead leaves its fit on the edge: localize does
    not report it and warns naming --depths-um."""
    from lfmloc.localize import files as localize_files

    monkeypatch.setattr(localize_files, "EDGE_WARN_MIN", 1)
    truth = lio.read_table(bench["sim"] / "truth.csv")
    deepest = float(np.max(np.abs(truth["z_um"])))
    reach = float(np.floor(deepest - 2.0))
    assert reach >= 2.0  # the fixture's beads reach beyond a range of a few um
    out = bench["dir"] / "narrow" / "beads.csv"
    args = ["localize", str(bench["sim"] / "raw.tif"), "--white", str(bench["sim"] / "white.tif")]
    args += ["--optics", str(bench["dir"] / "true.toml"), "--kind", "point", "--fixed-optics"]
    args += ["--depths-um", str(-reach), str(reach), "1", "--out", str(out), "--quiet"]
    assert main(args) == 0
    err = capsys.readouterr().err
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["solver"]["at_depth_edge"] >= 1
    assert "ended on the edge of the depth range" in err and "--depths-um" in err
    assert len(lio.read_table(out)["z_um"]) < len(truth["z_um"])
