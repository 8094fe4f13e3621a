"""The simulated data set on disk is one library call, the same files as the command."""

import numpy as np
import tifffile

from lfmloc.cli import main
from lfmloc.errors import InputError
from lfmloc.forward.dataset import DatasetSpec, simulate_dataset
from lfmloc.optics import Microscope


def test_the_library_writes_what_the_command_writes(tmp_path):
    flags = ["--sensor-px", "192", "--n-cells", "3", "--depth-range-um", "-5", "5", "--seed", "4"]
    assert main(["simulate", *flags, "--quiet", "--out", str(tmp_path / "cli")]) == 0
    spec = DatasetSpec(
        out=tmp_path / "lib", sensor_px=192, n_cells=3, depth_range=(-5.0, 5.0), seed=4, quiet=True
    )
    lines = []
    names = simulate_dataset(spec, Microscope.preset("song2020"), log=lines.append)
    assert len(lines) == 1 and lines[0].startswith("simulated 3 sources on a 192 x 192 sensor")
    for key in ("raw", "white"):
        a = tifffile.imread(tmp_path / "cli" / names[key].name)
        assert np.array_equal(a, tifffile.imread(names[key]))
    for key in ("truth", "grid"):
        assert (tmp_path / "cli" / names[key].name).read_bytes() == names[key].read_bytes()


def test_an_output_that_is_an_input_is_refused_before_any_work(tmp_path):
    optics_file = tmp_path / "out" / "grid.json"
    optics_file.parent.mkdir()
    optics_file.write_text("{}")
    spec = DatasetSpec(out=tmp_path / "out", sensor_px=192, n_cells=1, quiet=True)
    try:
        simulate_dataset(spec, Microscope.preset("song2020"), overwrite=True, inputs=[optics_file])
    except InputError as exc:
        assert "is also an input" in str(exc)
    else:
        raise AssertionError("an output that is an input was not refused")
    assert optics_file.read_text() == "{}" and not (tmp_path / "out" / "raw.tif").exists()


def test_the_command_line_defaults_are_the_specs():
    import argparse

    from lfmloc.cli import simulate as sim_cli

    spec = DatasetSpec(out="x")
    frame, recording = argparse.ArgumentParser(), argparse.ArgumentParser()
    sim_cli.add_arguments(frame)
    sim_cli.add_recording_arguments(recording)
    for ns in (frame.parse_args(["--out", "x"]), recording.parse_args([])):
        for name, value in vars(ns).items():
            if hasattr(spec, name) and name != "out":
                want = getattr(spec, name)
                assert (list(want) if isinstance(want, tuple) else want) == value, name
