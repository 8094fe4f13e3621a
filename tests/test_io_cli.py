"""File I/O and the command line: round trips, refusals with one-line errors, no overwrites."""

import json
import re

import numpy as np
import pytest
import tifffile

from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.errors import InputError


def test_tiff_round_trip_with_pixel_size(tmp_path, rng):
    frame = rng.integers(0, 4000, size=(40, 50)).astype(np.uint16)
    path = lio.write_tiff(tmp_path / "a.tif", frame, pixel_size_um=6.5)
    arr, info = lio.read_image(path)
    assert np.array_equal(arr, frame) and arr.dtype == np.float64
    assert info.pixel_size_um == pytest.approx(6.5)
    assert info.dtype == np.uint16 and info.shape == (40, 50) and info.n_frames == 1


def test_stack_is_read_frame_by_frame(tmp_path, rng):
    stack = rng.random((3, 20, 30)).astype(np.float32)
    path = lio.write_tiff(tmp_path / "s.tif", stack)
    frames = list(lio.iter_frames(path))
    assert len(frames) == 3
    assert all(np.allclose(f, s) for f, s in zip(frames, stack, strict=True))
    assert lio.image_info(path).n_frames == 3


def test_npy(tmp_path, rng):
    a = rng.random((12, 13))
    np.save(tmp_path / "a.npy", a)
    arr, info = lio.read_image(tmp_path / "a.npy")
    assert np.array_equal(arr, a) and info.n_frames == 1


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: None, "does not exist"),
        (lambda p: p.write_text("hello, not a tiff"), "not a readable TIFF"),
        (
            lambda p: tifffile.imwrite(p, np.zeros((10, 10, 3), np.uint8), photometric="rgb"),
            "colour",
        ),
        (lambda p: tifffile.imwrite(p, np.full((5, 5), np.nan, np.float32)), "NaN"),
    ],
)
def test_bad_images_are_refused(tmp_path, make, match):
    p = tmp_path / "bad.tif"
    make(p)
    with pytest.raises(InputError, match=match) as exc:
        lio.read_image(p)
    assert "\n" not in str(exc.value)


def test_truncated_tiff(tmp_path, rng):
    p = tmp_path / "t.tif"
    tifffile.imwrite(p, rng.integers(0, 100, (64, 64)).astype(np.uint16))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError):
        lio.read_image(p)


def test_writers_do_not_overwrite(tmp_path):
    p = tmp_path / "t.csv"
    lio.write_table(p, {"x_um": np.array([1.0, 2.5])})
    with pytest.raises(InputError, match="exists"):
        lio.write_table(p, {"x_um": np.array([9.0])})
    assert lio.read_table(p)["x_um"].tolist() == [1.0, 2.5]
    lio.write_table(p, {"x_um": np.array([9.0])}, overwrite=True)
    assert lio.read_table(p)["x_um"].tolist() == [9.0]
    with pytest.raises(InputError, match="lacks column"):
        lio.read_table(p, required=("y_um",))
    with pytest.raises(InputError, match="exists"):
        lio.write_tiff(p, np.zeros((4, 4)))


def test_cli_optics(capsys, tmp_path):
    assert main(["optics"]) == 0
    out = capsys.readouterr().out
    assert "19.2308" in out and "532.48" in out and "106 x 106" in out
    bad = tmp_path / "bad.toml"
    main(["optics", "--write", str(tmp_path / "scope.toml")])
    good = (tmp_path / "scope.toml").read_text()
    bad.write_text(good.replace("numerical_aperture = 1.0", "numerical_aperture = 1.5"))
    assert main(["optics", "--optics", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lfmloc: error:") and "numerical_aperture" in err and "\n" not in err


def test_cli_simulate(tmp_path, capsys):
    out = tmp_path / "sim"
    args = [
        "simulate",
        "--n-cells",
        "2",
        "--sensor-px",
        "96",
        "--depth-range",
        "-5",
        "5",
        "--min-separation-um",
        "5",
        "--seed",
        "4",
        "--quiet",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    for name in ("raw.tif", "white.tif", "truth.csv", "grid.json", "simulation.json"):
        assert (out / name).exists()
    truth = lio.read_table(out / "truth.csv", ("x_um", "y_um", "z_um", "radius_um", "brightness"))
    assert len(truth["x_um"]) == 2
    side = json.loads((out / "simulation.json").read_text())
    assert side["seed"] == 4 and side["optics"]["sensor_shape_px"] == [96, 96]
    raw, info = lio.read_image(out / "raw.tif")
    assert info.dtype == np.uint16 and info.pixel_size_um == pytest.approx(6.5)
    before = (out / "raw.tif").read_bytes()
    capsys.readouterr()
    assert main(args) == 2  # refuses to overwrite
    assert "exists" in capsys.readouterr().err
    assert (out / "raw.tif").read_bytes() == before


def test_ome_tiff_pixel_size(tmp_path, rng):
    p = tmp_path / "frame.ome.tif"
    frame = rng.integers(0, 1000, (32, 48)).astype(np.uint16)
    tifffile.imwrite(p, frame, ome=True, metadata={"PhysicalSizeX": 6.5, "PhysicalSizeY": 6.5})
    arr, info = lio.read_image(p)
    assert np.array_equal(arr, frame)
    assert info.pixel_size_um == pytest.approx(6.5)


def test_cli_demo_small(tmp_path, capsys):
    out = tmp_path / "demo"
    args = [
        "demo",
        "--out",
        str(out),
        "--sensor-px",
        "320",
        "--n-cells",
        "2",
        "--depth-range",
        "-3",
        "3",
        "--min-separation-um",
        "5",
        "--quiet",
    ]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "calibration from the white image" in text
    err = float(text.split("lenslet centres within ")[1].split(" px")[0])
    assert err < 0.25  # a small sensor; accuracy itself is tested in test_calibrate
    assert (out / "views.png").exists() and (out / "raw.tif").exists()
    # the whole job: both cells found, positions against the truth
    assert re.search(r"^recall +1\.000$", text, re.M) and re.search(
        r"^precision +1\.000$", text, re.M
    )
    rmse = float(text.split("RMSE 3D (um)")[1].split()[0])
    assert rmse < 1.0
