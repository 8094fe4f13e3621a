"""localize_to_files: the library's run of ``lfmloc localize`` writes the command's files."""

import json

import pytest

from lfmloc import Microscope
from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.errors import LfmlocError
from lfmloc.localize import LocalizeRunResult, Settings, localize_to_files

DEPTHS = dict(depth_min_um=-20.0, depth_max_um=20.0, depth_step_um=1.0)


def test_the_library_run_writes_the_commands_table(cli_sim, tmp_path, capsys):
    grid = cli_sim / "grid.json"
    by_cli = tmp_path / "cli" / "cells.csv"
    by_cli.parent.mkdir()
    argv = ["localize", str(cli_sim / "raw.tif"), "--grid", str(grid), "--out", str(by_cli)]
    assert main([*argv, "--depths", "-20", "20", "1", "--quiet"]) == 0
    printed = capsys.readouterr()

    out = tmp_path / "lib" / "cells.csv"
    out.parent.mkdir()
    lines, warnings, ready = [], [], []
    res = localize_to_files(
        cli_sim / "raw.tif",
        out,
        optics=Microscope.preset("song2020"),
        settings=Settings(**DEPTHS),
        grid=grid,
        progress=False,
        log=lines.append,
        warn=warnings.append,
        on_ready=ready.append,
    )
    assert isinstance(res, LocalizeRunResult)
    assert out.read_bytes() == by_cli.read_bytes()
    rows = lio.read_table(out)
    assert res.cells == len(rows["x_um"]) >= 1 and res.frames == 1 and not res.failed_frames
    assert res.files[:2] == (out, out.with_suffix(".json"))
    side = json.loads(out.with_suffix(".json").read_text())
    cli_side = json.loads(by_cli.with_suffix(".json").read_text())
    assert side["complete"] and side["columns"] == cli_side["columns"]
    assert side["settings"] == cli_side["settings"] and side["rows"] == res.cells
    assert res.correlation is not None and res.correlation["cells"] > 0.5
    # one call of on_ready with the opened data, lines and warnings as the command prints them
    assert len(ready) == 1 and ready[0].grid_source == str(grid)
    assert warnings and all(not w.startswith("warning:") for w in warnings)
    assert all(f"warning: {w}" in printed.err for w in warnings)
    timed = [line for line in lines if " s models); wrote " in line]
    assert len(timed) == 1
    assert all(line in printed.out for line in lines if line not in timed)


def test_an_existing_table_is_refused_before_the_work(cli_sim, tmp_path):
    out = tmp_path / "cells.csv"
    out.write_text("keep\n")
    opened = []
    with pytest.raises(LfmlocError, match="exists"):
        localize_to_files(
            cli_sim / "raw.tif",
            out,
            optics=Microscope.preset("song2020"),
            settings=Settings(**DEPTHS),
            grid=cli_sim / "grid.json",
            progress=False,
            on_ready=opened.append,
        )
    assert out.read_text() == "keep\n" and not opened
    # the recording itself is never an output, whatever overwrite says
    raw = cli_sim / "raw.tif"
    before = raw.read_bytes()
    with pytest.raises(LfmlocError, match="input"):
        localize_to_files(
            raw,
            raw,
            optics=Microscope.preset("song2020"),
            settings=Settings(**DEPTHS),
            grid=cli_sim / "grid.json",
            overwrite=True,
            progress=False,
        )
    assert raw.read_bytes() == before
