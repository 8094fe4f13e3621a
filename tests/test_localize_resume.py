"""An interrupted localize of a stack records how far it got, and ``--resume`` continues it
to the table an uninterrupted run writes; warnings go to standard error."""

import json

import numpy as np
import pytest
import tifffile

import lfmloc.localize
from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.localize import files as localize_files


@pytest.fixture
def stack(cli_sim, tmp_path):
    raw = tifffile.imread(cli_sim / "raw.tif")
    path = tmp_path / "stack.tif"
    frames = [raw, raw + 3, raw, raw + 6]  # different frames, different rows
    tifffile.imwrite(path, np.stack(frames), photometric="minisblack")
    return path, cli_sim / "grid.json"


def _argv(stack, out, *extra):
    path, grid = stack
    return [
        "localize",
        str(path),
        "--grid",
        str(grid),
        "--out",
        str(out),
        "--depths",
        "-20",
        "20",
        "1",
        "--quiet",
        *extra,
    ]


def _stopping_after(n_frames, exc):
    """localize_stack that stops the run (raises ``exc``) after ``n_frames`` frames."""
    real = lfmloc.localize.localize_stack

    def stack(*args, **kwargs):
        for i, r in enumerate(real(*args, **kwargs)):
            if i == n_frames:
                raise exc
            yield r

    return stack


def test_a_stopped_run_resumes_to_the_uninterrupted_table(stack, tmp_path, monkeypatch, capsys):
    full = tmp_path / "full.csv"
    assert main(_argv(stack, full)) == 0
    captured = capsys.readouterr()
    # the assumed camera is a warning: on standard error, never among the results
    assert not [line for line in captured.out.splitlines() if "warning:" in line]
    assert "warning: assumed the simulator's camera" in captured.err
    rows = lio.read_table(full)
    assert sorted(set(rows["frame"].astype(int))) == [0, 1, 2, 3]

    # a run killed after two frames (no chance to tidy up): the sidecar says how far it got
    cells = tmp_path / "cells.csv"
    monkeypatch.setattr(localize_files, "SIDECAR_INTERVAL_S", 0.0)
    monkeypatch.setattr(lfmloc.localize, "localize_stack", _stopping_after(2, RuntimeError("kill")))
    with pytest.raises(RuntimeError, match="kill"):
        main(_argv(stack, cells))
    side = json.loads(cells.with_suffix(".json").read_text())
    done = lio.read_table(cells)
    assert side["complete"] is False and side["frames_done"] == 2 and side["next_frame"] == 2
    assert side["rows"] == len(done["frame"]) == int(np.sum(rows["frame"] < 2))

    # a resume with other settings is refused, naming what differs, the table untouched
    monkeypatch.undo()
    before = cells.read_bytes()
    assert main(_argv(stack, cells, "--resume", "--lam-sigma", "12")) == 2
    errors = [e for e in capsys.readouterr().err.splitlines() if e.startswith("lfmloc: error")]
    assert len(errors) == 1 and "settings.lam_sigma (10.0 before, 12.0 now)" in errors[0]
    assert cells.read_bytes() == before

    # rows written after the sidecar last recorded progress are dropped, then redone
    with open(cells, "a") as fh:
        fh.write("2,1.0,2.0\n")
    assert main(_argv(stack, cells, "--resume")) == 0
    assert cells.read_bytes() == full.read_bytes()
    side = json.loads(cells.with_suffix(".json").read_text())
    assert side["complete"] is True and side["frames_done"] == 4 and side["resumed_at_frame"] == 2
    # a complete run has nothing left to resume
    capsys.readouterr()
    assert main(_argv(stack, cells, "--resume")) == 0
    assert "nothing to resume" in capsys.readouterr().out
    assert cells.read_bytes() == full.read_bytes()


def test_an_interrupted_run_records_its_progress(stack, tmp_path, monkeypatch):
    cells = tmp_path / "cells.csv"
    monkeypatch.setattr(lfmloc.localize, "localize_stack", _stopping_after(1, KeyboardInterrupt()))
    assert main(_argv(stack, cells)) == 130
    side = json.loads(cells.with_suffix(".json").read_text())
    assert side["next_frame"] == 1 and side["frames_done"] == 1
    assert side["rows"] == len(lio.read_table(cells)["frame"]) > 0


def test_resume_needs_an_earlier_run(stack, tmp_path, capsys):
    cells = tmp_path / "cells.csv"
    assert main(_argv(stack, cells, "--resume")) == 2
    err = capsys.readouterr().err
    assert "no " in err and "run without --resume" in err
    assert not cells.exists()
    assert main(_argv(stack, cells, "--resume", "--force")) == 2
    assert "give one" in capsys.readouterr().err
