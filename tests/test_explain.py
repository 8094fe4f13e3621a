"""Truth-free checks of an answer: the model of the reported cells against the frame, the
split-aperture disagreement, the inverse of rectification, and lfmloc render."""

import json

import numpy as np
import pytest
import tifffile

from lfmloc import localize as lz
from lfmloc.cli import main
from lfmloc.decode.lightfield import rectify, to_sensor
from lfmloc.localize.explain import correlation


def test_to_sensor_inverts_rectification_on_smooth_images(small_case):
    """rectify then to_sensor returns a smooth image to within the bilinear resampling's
    error, conserving the photons of the whole lenslets."""
    from scipy.ndimage import gaussian_filter

    optics, grid = small_case["optics"], small_case["grid"]
    img = gaussian_filter(np.random.default_rng(0).random(optics.sensor_shape_px), 4) * 1e3
    lf = rectify(img, optics, grid)
    back = to_sensor(lf.rectified_image(), lf)
    inner = np.zeros(img.shape, bool)
    inner[40:-40, 40:-40] = True
    assert np.abs(back - img)[inner].max() < 0.01 * img.max()
    assert back[inner].sum() == pytest.approx(img[inner].sum(), rel=1e-3)
    assert float(back.sum()) == pytest.approx(float(lf.data.sum()), rel=0.01)


def test_the_answers_model_explains_an_exact_model_frame(small_case):
    res = lz.localize(
        small_case["sim"].raw,
        small_case["models"],
        small_case["grid"],
        small_case["camera"],
        keep_intermediate=True,
    )
    c = res.correlation
    assert c["cells"] > 0.97 and c["cells_and_background"] >= c["cells"] - 1e-3, c
    fm = res.frame_model
    # what is left is noise: its variance is about the photon noise of the frame
    resid = fm.residual[fm.valid]
    data = fm.data[fm.valid]
    assert np.mean(resid**2) < 1.5 * np.mean(np.clip(data, 0, None) + 2.56)
    # without one of the cells the model explains clearly less
    fewer = [f for f in res.fits[1:]]
    from lfmloc.localize.explain import frame_model

    assert frame_model(res.lightfield, fewer).correlations()["cells"] < c["cells"] - 0.05


def test_split_aperture_halves_agree_within_their_errors(small_case):
    """On the model the fit shares the halves' disagreement is noise: its normalised rms is
    of order one (three cells, three axes: 9 samples), and half the difference is far
    below a micrometre."""
    res = lz.localize(
        small_case["sim"].raw,
        small_case["models"],
        small_case["grid"],
        small_case["camera"],
        split=True,
    )
    e = np.column_stack([res.split_x_um, res.split_y_um, res.split_z_um])
    assert np.all(np.abs(e) < 0.3), e
    z = res.split_normalised
    assert z.shape == (len(res), 3)
    assert 0.2 < np.sqrt(np.mean(z**2)) < 3.0, z


def test_a_wrong_model_explains_the_frame_less(small_case):
    """Lenslets 10 % longer than the instrument's (the micro-images' scale is wrong): the
    answer's model correlates less with the frame, and the fits explain less of their light."""
    wrong = small_case["optics"].replace(lenslet_focal_length_um=1375.0)
    models = lz.prepare(wrong, small_case["settings"])
    bad = lz.localize(small_case["sim"].raw, models, small_case["grid"], small_case["camera"])
    good = lz.localize(
        small_case["sim"].raw, small_case["models"], small_case["grid"], small_case["camera"]
    )
    assert bad.correlation["cells"] < good.correlation["cells"] - 0.01
    assert np.median(bad.explained) < np.median(good.explained)


def test_correlation_is_pearson():
    rng = np.random.default_rng(1)
    a, b = rng.random(100), rng.random(100)
    assert correlation(a, b) == pytest.approx(np.corrcoef(a, b)[0, 1])
    assert np.isnan(correlation(np.ones(5), np.arange(5.0)))


def test_render_reproduces_the_frame_of_its_table(cli_sim, tmp_path, capsys):
    """Rendering the truth table gives the frame's expected photons: it correlates with the
    noisy frame as the noise allows, and holds the cells' photons; points render too."""
    out = tmp_path / "model.tif"
    assert (
        main(
            [
                "render",
                str(cli_sim / "truth.csv"),
                "--grid",
                str(cli_sim / "grid.json"),
                "--shape",
                "384",
                "384",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    model = tifffile.imread(out)
    raw = tifffile.imread(cli_sim / "raw.tif").astype(float) - 100.0
    assert np.corrcoef(model.ravel(), raw.ravel())[0, 1] > 0.95  # 0.967: the noise
    truth = json.loads((cli_sim / "simulation.json").read_text())
    assert truth["noise"] is True
    assert model.sum() == pytest.approx(raw.sum(), rel=0.02)
    # the same cells as points are sharper: more light in the brightest pixels
    t = (cli_sim / "truth.csv").read_text().splitlines()
    (tmp_path / "pts.csv").write_text("\n".join([t[0].replace("radius_um", "r")] + t[1:]) + "\n")
    pts = tmp_path / "pts.tif"
    assert (
        main(
            [
                "render",
                str(tmp_path / "pts.csv"),
                "--grid",
                str(cli_sim / "grid.json"),
                "--shape",
                "384",
                "384",
                "--radius-um",
                "0",
                "--out",
                str(pts),
                "--quiet",
            ]
        )
        == 0
    )
    p = tifffile.imread(pts)
    assert p.max() > 1.5 * model.max()
    assert p.sum() == pytest.approx(model.sum(), rel=0.02)
    capsys.readouterr()
    assert (
        main(
            [
                "render",
                str(tmp_path / "pts.csv"),
                "--grid",
                str(cli_sim / "grid.json"),
                "--shape",
                "200",
                "200",
                "--out",
                str(tmp_path / "x.tif"),
            ]
        )
        == 2
    )
    assert "lenslets" in capsys.readouterr().err
