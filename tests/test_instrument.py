"""Fitting the instrument's PSF parameters to beads (lfmloc.localize.instrument, lfmloc fit-psf)."""

import json

import numpy as np
import pytest

from lfmloc import Camera, Microscope
from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.decode.grid import LensletGrid
from lfmloc.forward.simulate import Scene, simulate


@pytest.fixture(scope="module")
def bead_frame(tmp_path_factory, session_cache):
    """Five point beads imaged by an instrument whose lenslets are 8 % shorter than nominal
    and which adds 0.6 rad of spherical aberration, written as raw.tif and grid.json."""
    nominal = Microscope.preset().replace(sensor_shape_px=(384, 384))
    true = nominal.replace(lenslet_focal_length_um=1150.0, zernike_rad=((11, 0.6),))
    grid = LensletGrid.from_optics(nominal, 0.8, (0.2, -0.3))
    xs = [-35.0, -12.0, 20.0, 36.0, 0.0]
    ys = [-34.0, 30.0, -33.0, 28.0, 2.0]
    zs = [-12.0, -5.0, 3.0, 9.0, 14.0]
    scene = Scene(xs, ys, zs, np.zeros(5), np.full(5, 3e5))
    sim = simulate(true, scene, 5, grid=grid, camera=Camera())
    d = tmp_path_factory.mktemp("beads")
    lio.write_tiff(d / "raw.tif", sim.raw, nominal.pixel_size_um)
    lio.write_json(d / "grid.json", grid.to_dict())
    return d


def test_fit_psf_recovers_the_lenslet_focal_length_and_spherical_aberration(bead_frame, capsys):
    d = bead_frame
    out = d / "fitted.toml"
    assert (
        main(
            [
                "fit-psf",
                str(d / "raw.tif"),
                "--grid",
                str(d / "grid.json"),
                "--depths-um",
                "-20",
                "20",
                "1",
                "--min-snr",
                "30",
                "--max-evaluations",
                "25",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    fitted = Microscope.from_toml(out)
    report = json.loads(out.with_suffix(".json").read_text())
    assert fitted.lenslet_focal_length_um == pytest.approx(1150.0, rel=0.02), report
    assert dict(fitted.zernike_rad)[11] == pytest.approx(0.6, abs=0.15), report
    assert report["beads_fitted"] >= 4
    chi2, expl = report["median_chi2_red"], report["median_explained"]
    assert chi2["fitted"] < 0.5 * chi2["nominal"]
    assert expl["fitted"] > expl["nominal"]
    # the TOML is refused a second time without --force, and is left as it was
    before = out.read_bytes()
    assert (
        main(
            [
                "fit-psf",
                str(d / "raw.tif"),
                "--grid",
                str(d / "grid.json"),
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 2
    )
    assert out.read_bytes() == before


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ("lenslet_focal_length_um,numerical_aperture", "fit one of the two"),
        ("focal", "choose from"),
    ],
)
def test_fit_psf_refuses_parameters_it_cannot_fit(bead_frame, params, message, capsys):
    d = bead_frame
    assert (
        main(
            [
                "fit-psf",
                str(d / "raw.tif"),
                "--grid",
                str(d / "grid.json"),
                "--parameters",
                params,
                "--out",
                str(d / "x.toml"),
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (d / "x.toml").exists()
