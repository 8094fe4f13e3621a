"""The commands users run: dictionary, localize (single frame, stacks, report), evaluate."""

import json

import numpy as np
import pytest
import tifffile

from lfmloc import io as lio
from lfmloc.cli import main


@pytest.fixture
def simulated(cli_sim):
    return cli_sim


def _localize(sim, out, *extra):
    return main(
        [
            "localize",
            str(sim / "raw.tif"),
            "--out",
            str(out),
            "--depths",
            "-20",
            "20",
            "1",
            "--quiet",
            *extra,
        ]
    )


def test_localize_then_evaluate(simulated, tmp_path, capsys):
    cells = tmp_path / "cells.csv"
    assert _localize(simulated, cells, "--grid", str(simulated / "grid.json")) == 0
    table = lio.read_table(cells, required=("x_um", "y_um", "z_um", "brightness", "score"))
    assert "frame" not in table
    side = json.loads((tmp_path / "cells.json").read_text())
    assert side["settings"]["kind"] == "ball" and side["lfmloc_version"]
    assert side["dictionary"]["depths_um"] == [-20.0, 20.0, 1.0]
    capsys.readouterr()
    assert main(["evaluate", str(cells), str(simulated / "truth.csv"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["recall"] == 1.0 and ev["precision"] == 1.0
    assert ev["rmse_3d_um"] < 1.0
    # the same from the white image, and nothing is overwritten without --force
    before = cells.read_bytes()
    assert _localize(simulated, cells, "--white", str(simulated / "white.tif")) == 2
    assert "exists" in capsys.readouterr().err
    assert cells.read_bytes() == before
    # --force replaces the file: positions on the grids (--no-refine) differ from the fit's
    assert (
        _localize(
            simulated, cells, "--white", str(simulated / "white.tif"), "--no-refine", "--force"
        )
        == 0
    )
    again = lio.read_table(cells)
    assert cells.read_bytes() != before and "x_sig_um" not in again
    assert len(again["x_um"]) >= 2
    assert np.abs(np.sort(again["x_um"]) - np.sort(table["x_um"])).max() < 5.0


def test_stack_is_localized_frame_by_frame_with_a_report(simulated, tmp_path, capsys):
    raw = tifffile.imread(simulated / "raw.tif")
    stack = tmp_path / "stack.tif"
    tifffile.imwrite(stack, np.stack([raw, raw, raw]), photometric="minisblack")
    cells = tmp_path / "cells.csv"
    rep = tmp_path / "report"
    args = [
        "localize",
        str(stack),
        "--grid",
        str(simulated / "grid.json"),
        "--out",
        str(cells),
        "--depths",
        "-20",
        "20",
        "1",
        "--quiet",
        "--report",
        str(rep),
    ]
    assert main(args) == 0
    t = lio.read_table(cells)
    assert sorted(set(t["frame"].astype(int))) == [0, 1, 2]
    per = [t["x_um"][t["frame"] == f] for f in range(3)]
    assert all(np.array_equal(per[0], p) for p in per)  # same frame, same answer
    # the split-aperture summary sets the halves' disagreement beside the fit's own z sigma,
    # not beside z_sig_um, which carries the depth error the halves share
    sa = lio.read_json(cells.with_suffix(".json"))["split_aperture"]
    z_sig = t["z_sig_um"][t["frame"] == 0]
    assert 0 < sa["median_sigma_um"][2] < np.median(z_sig)
    for name in ("detections", "epis", "coefficients", "cells3d"):
        png = rep / f"{name}.png"
        assert png.stat().st_size > 10_000  # a drawn figure, not an empty canvas
    capsys.readouterr()
    # a truth without frames is the scene of every frame: matched in each of the three
    assert main(["evaluate", str(cells), str(simulated / "truth.csv"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    n_true = len(lio.read_table(simulated / "truth.csv")["x_um"])
    assert ev["n_true"] == 3 * n_true and ev["tp"] == 3 * n_true


def test_cli_errors_are_one_line(simulated, tmp_path, capsys):
    cells = tmp_path / "c.csv"
    assert _localize(simulated, cells) == 2  # neither --grid nor --white
    assert (
        _localize(
            simulated, cells, "--grid", str(simulated / "grid.json"), "--depths", "-20", "20", "0"
        )
        == 2
    )
    noise = tmp_path / "noise.tif"
    tifffile.imwrite(noise, np.random.default_rng(0).poisson(200, (384, 384)).astype(np.uint16))
    assert (
        main(
            [
                "localize",
                str(noise),
                "--grid",
                str(simulated / "grid.json"),
                "--out",
                str(cells),
                "--depths",
                "-20",
                "20",
                "1",
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith("lfmloc: error:") for line in err) and len(err) == 3
    assert "no micro-images" in err[-1]


def test_dictionary_command(tmp_path, capsys):
    out = tmp_path / "d.npz"
    png = tmp_path / "d.png"
    args = [
        "dictionary",
        "--kind",
        "ray",
        "--depths",
        "-30",
        "30",
        "5",
        "--out",
        str(out),
        "--png",
        str(png),
        "--quiet",
    ]
    assert main(args) == 0
    from lfmloc.localize.dictionary import Dictionary

    d = Dictionary.load(out)
    assert d.n_atoms == 13 and d.kind == "ray"
    assert png.stat().st_size > 5_000
    assert main(args) == 2  # no overwrite


def test_localize_with_a_saved_dictionary(simulated, tmp_path, capsys):
    d = tmp_path / "ball.npz"
    assert main(["dictionary", "--depths", "-20", "20", "1", "--out", str(d), "--quiet"]) == 0
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    grid = ["--grid", str(simulated / "grid.json")]
    assert _localize(simulated, a, *grid) == 0
    assert (
        main(
            [
                "localize",
                str(simulated / "raw.tif"),
                *grid,
                "--dictionary",
                str(d),
                "--out",
                str(b),
                "--quiet",
            ]
        )
        == 0
    )
    ta, tb = lio.read_table(a), lio.read_table(b)
    assert np.allclose(np.sort(ta["z_um"]), np.sort(tb["z_um"]), atol=1e-3)
    capsys.readouterr()
    assert (
        main(
            [
                "localize",
                str(simulated / "raw.tif"),
                *grid,
                "--dictionary",
                str(d),
                "--depths",
                "-30",
                "30",
                "1",
                "--out",
                str(tmp_path / "c.csv"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "outside the dictionary" in capsys.readouterr().err
