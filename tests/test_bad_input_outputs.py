"""Outputs that are inputs are refused whatever --force says, before any work; a dark frame
of another size than the data is refused; warnings go to standard error; the help texts show
each default once, and the defaults that apply."""

import re
import shutil

import pytest

from lfmloc.cli import build_parser, main


@pytest.fixture
def sample(cli_sim, tmp_path):
    """A private copy of the simulated sample (a wrong refusal must not spoil the shared one)."""
    d = tmp_path / "sample"
    d.mkdir()
    for name in ("raw.tif", "white.tif", "grid.json", "truth.csv"):
        shutil.copy(cli_sim / name, d / name)
    return d


def _cases(d):
    """(argv, the input that an output would overwrite) for each command."""
    from lfmloc.optics import Microscope

    rep = d / "rep"
    rep.mkdir()
    shutil.copy(d / "raw.tif", rep / "model.tif")
    shutil.copy(d / "white.tif", rep / "residual.tif")
    shutil.copy(d / "grid.json", d / "gg.json")
    shutil.copy(d / "truth.csv", d / "cells.csv")
    shutil.copy(d / "raw.tif", d / "in.png")
    (d / "dark.json").write_bytes((d / "grid.json").read_bytes())
    (d / "o.toml").write_text(Microscope.preset("song2020").to_toml())
    g = ["--grid", str(d / "grid.json")]
    return {
        "calibrate white as its grid": (
            ["calibrate", str(d / "white.tif"), "--out", str(d / "white.tif")],
            d / "white.tif",
        ),
        "localize sidecar is the grid": (
            [
                "localize",
                str(d / "raw.tif"),
                "--grid",
                str(d / "gg.json"),
                "--out",
                str(d / "gg.csv"),
            ],
            d / "gg.json",
        ),
        "localize report overwrites the raw": (
            [
                "localize",
                str(rep / "model.tif"),
                *g,
                "--out",
                str(d / "c.csv"),
                "--report",
                str(rep),
            ],
            rep / "model.tif",
        ),
        "localize report overwrites the white": (
            [
                "localize",
                str(d / "raw.tif"),
                "--white",
                str(rep / "residual.tif"),
                "--out",
                str(d / "c.csv"),
                "--report",
                str(rep),
            ],
            rep / "residual.tif",
        ),
        "localize sidecar is the dark frame": (
            [
                "localize",
                str(d / "raw.tif"),
                *g,
                "--out",
                str(d / "dark.csv"),
                "--dark",
                str(d / "dark.json"),
            ],
            d / "dark.json",
        ),
        "render over its table": (
            ["render", str(d / "cells.csv"), *g, "--out", str(d / "cells.csv")],
            d / "cells.csv",
        ),
        "views over its frame": (
            ["views", str(d / "in.png"), *g, "--out", str(d / "in.png")],
            d / "in.png",
        ),
        "export over its table": (
            ["export", str(d / "cells.csv"), "--to", "thunderstorm", "--out", str(d / "cells.csv")],
            d / "cells.csv",
        ),
        "fit-psf sidecar is the grid": (
            [
                "fit-psf",
                str(d / "raw.tif"),
                "--grid",
                str(d / "gg.json"),
                "--out",
                str(d / "gg.toml"),
            ],
            d / "gg.json",
        ),
        "optics written over its description": (
            ["optics", "--optics", str(d / "o.toml"), "--write", str(d / "o.toml")],
            d / "o.toml",
        ),
    }


CASES = (
    "calibrate white as its grid",
    "localize sidecar is the grid",
    "localize report overwrites the raw",
    "localize report overwrites the white",
    "localize sidecar is the dark frame",
    "render over its table",
    "views over its frame",
    "export over its table",
    "fit-psf sidecar is the grid",
    "optics written over its description",
)


@pytest.mark.parametrize("case", CASES)
def test_an_output_that_is_an_input_is_refused_even_with_force(sample, case, capsys):
    argv, victim = _cases(sample)[case]
    before = victim.read_bytes()
    files_before = sorted(p.name for p in sample.rglob("*"))
    assert main([*argv, "--force"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("lfmloc: error:")
    assert str(victim) in err and "input" in err
    assert victim.read_bytes() == before
    assert sorted(p.name for p in sample.rglob("*")) == files_before  # nothing written


def test_outputs_in_an_input_folder_are_refused(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "a.tif").write_bytes(b"")
    argv = ["calibrate", "--from-data", str(frames), "--out", str(frames / "grid.json")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "inside the input folder" in err
    assert sorted(p.name for p in frames.iterdir()) == ["a.tif"]


def test_simulate_and_demo_outputs_are_not_their_optics(tmp_path, capsys):
    from lfmloc.optics import Microscope

    out = tmp_path / "sim"
    out.mkdir()
    toml = out / "grid.json"  # an optics description at the path of an output
    toml.write_text(Microscope.preset("song2020").to_toml())
    before = toml.read_bytes()
    for command in ("simulate", "demo"):
        assert main([command, "--out", str(out), "--optics", str(toml), "--force", "--quiet"]) == 2
        assert "input" in capsys.readouterr().err
        assert toml.read_bytes() == before


def test_a_dark_frame_of_another_size_is_refused(sample, tmp_path, capsys):
    import numpy as np
    import tifffile

    dark = tmp_path / "dark.tif"
    tifffile.imwrite(dark, np.full((8, 8), 100, np.uint16))
    argv = ["localize", str(sample / "raw.tif"), "--grid", str(sample / "grid.json")]
    assert main([*argv, "--out", str(tmp_path / "c.csv"), "--dark", str(dark), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "8 x 8" in err and "384 x 384" in err
    assert not (tmp_path / "c.csv").exists() and not (tmp_path / "c.json").exists()


def test_a_dark_frame_of_the_data_size_gives_the_offset(tmp_path):
    import numpy as np
    import tifffile

    from lfmloc.data import camera_from

    dark = tmp_path / "dark.tif"
    rng = np.random.default_rng(1)
    tifffile.imwrite(dark, (97 + rng.poisson(3, (2, 16, 16))).astype(np.uint16))
    choice = camera_from(np.dtype(np.uint16), dark=dark, shape=(16, 16))
    assert 99 <= choice.camera.offset_adu <= 101
    with pytest.raises(Exception, match="16 x 16 px but the data 16 x 17"):
        camera_from(np.dtype(np.uint16), dark=dark, shape=(16, 17))


# ----------------------------------------------------------------------------- help texts
def _subparsers():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return sub.choices


COMMANDS = sorted(_subparsers())

#: Options without a default that applies: files to read or write, choices to make.
NO_DEFAULT = {
    "--optics",
    "--out",
    "--write",
    "--png",
    "--report",
    "--grid",
    "--white",
    "--from-data",
    "--dictionary",
    "--dark",
    "--to",
    "--nwb",
    "--nwb-metadata",
    "--write-optics",
    "--dask",
    "--frame",
}


@pytest.mark.parametrize("command", COMMANDS)
def test_every_help_shows_each_default_once_and_the_defaults_that_apply(command, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")
    text = _subparsers()[command].format_help()
    options = re.split(r"\n  (?=-)", text.split("options:", 1)[1])
    for opt in options:
        flat = " ".join(opt.split())
        assert len(re.findall(r"\bdefault\b", flat)) <= 1, flat
    for action in _subparsers()[command]._actions:
        if not action.option_strings or action.nargs == 0 or action.default is not None:
            continue
        if action.option_strings[0] in NO_DEFAULT:
            continue
        assert "default" in (action.help or ""), (command, action.option_strings[0])


def test_camera_and_depth_defaults_come_from_the_library(monkeypatch):
    from lfmloc.camera import Camera
    from lfmloc.localize import Settings

    monkeypatch.setenv("COLUMNS", "300")
    text = " ".join(_subparsers()["localize"].format_help().split())
    cam, s = Camera(), Settings()
    assert f"the simulator's {cam.offset_adu:g} ADU, with a warning" in text
    assert f"the simulator's {cam.gain_e_per_adu:g}" in text
    assert f"the simulator's {cam.read_noise_e:g}" in text
    assert f"default {s.depth_min_um:g} {s.depth_max_um:g} {s.depth_step_um:g}" in text
    assert "median over the pixels of each pixel's mean" in text


def test_the_demo_builds_the_models_localize_uses_by_default():
    from lfmloc.cli.demo import demo_settings
    from lfmloc.localize import Settings

    d = Settings()
    s = demo_settings(-40.0, 40.0)
    assert s == d  # the same models: a following lfmloc localize reuses them
    wide = demo_settings(d.depth_min_um - 5.0, 10.0)
    assert wide.depth_min_um == d.depth_min_um - 15.0 and wide.depth_max_um == d.depth_max_um
