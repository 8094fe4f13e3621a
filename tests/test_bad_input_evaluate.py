"""Evaluation matches within frames, refuses disjoint frames, explains cell-scale efficiency."""

import numpy as np
import pytest

from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.errors import InputError
from lfmloc.localize.evaluate import evaluate, match_frames


def _table(path, xyz, frames=None):
    xyz = np.asarray(xyz, float)
    cols = {"x_um": xyz[:, 0], "y_um": xyz[:, 1], "z_um": xyz[:, 2]}
    if frames is not None:
        cols = {"frame": np.asarray(frames), **cols}
    lio.write_table(path, cols)
    return path


def test_a_detection_never_matches_truth_of_another_frame():
    est = np.array([[0.0, 0, 0], [100.0, 0, 0]])
    tru = np.array([[0.0, 0, 0], [100.0, 0, 0]])
    ev = evaluate(est, tru, estimate_frames=np.array([0, 7]), truth_frames=np.array([7, 0]))
    assert ev.tp == 0 and ev.fp == 2 and ev.fn == 2
    same = evaluate(est, tru, estimate_frames=np.array([0, 7]), truth_frames=np.array([0, 7]))
    assert same.tp == 2 and same.fp == same.fn == 0


def test_frames_only_in_one_table_count_as_misses_or_false_positives():
    est = np.array([[0.0, 0, 0], [0.0, 0, 0]])
    tru = np.array([[0.0, 0, 0], [0.0, 0, 0]])
    ev = evaluate(est, tru, estimate_frames=np.array([0, 1]), truth_frames=np.array([0, 2]))
    assert (ev.tp, ev.fp, ev.fn) == (1, 1, 1)


def test_a_frameless_truth_is_the_scene_of_every_estimated_frame():
    tru = np.array([[0.0, 0, 0], [50.0, 0, 0]])
    est = np.array([[0.5, 0, 0], [50.0, 0, 0], [0.0, 0.5, 0]])
    m = match_frames(est, tru, 10.0, estimate_frames=np.array([3, 3, 4]))
    assert m.n_frames == 2 and m.n_true == 4 and m.n_estimated == 3
    ev = evaluate(est, tru, estimate_frames=np.array([3, 3, 4]))
    assert (ev.tp, ev.fp, ev.fn) == (3, 0, 1)
    assert ev.n_true == 4


def test_disjoint_frames_are_refused_in_one_line():
    p = np.zeros((1, 3))
    with pytest.raises(InputError, match="do not overlap") as exc:
        evaluate(p, p, estimate_frames=np.array([0]), truth_frames=np.array([7]))
    assert "\n" not in str(exc.value)
    with pytest.raises(InputError, match="whole frame"):
        evaluate(p, p, estimate_frames=np.array([0.5]))
    with pytest.raises(InputError, match="one frame each"):
        evaluate(p, p, estimate_frames=np.array([0, 1]))


def test_cli_matches_within_frames_and_refuses_disjoint_ones(tmp_path, capsys):
    est = _table(tmp_path / "est.csv", [[0, 0, 0], [100, 0, 0]], frames=[0, 7])
    tru = _table(tmp_path / "tru.csv", [[0, 0, 0], [100, 0, 0]], frames=[7, 0])
    assert main(["evaluate", str(est), str(tru), "--json"]) == 0
    import json

    ev = json.loads(capsys.readouterr().out)
    assert ev["tp"] == 0 and ev["fn"] == 2
    other = _table(tmp_path / "other.csv", [[0, 0, 0]], frames=[9])
    assert main(["evaluate", str(est), str(other)]) != 0
    err = capsys.readouterr().err
    assert "do not overlap" in err


def test_cell_scale_efficiencies_are_explained_not_printed_as_large_negatives(tmp_path, capsys):
    tru = np.array([[0.0, 0, 0], [50.0, 0, 0]])
    est = tru + [2.0, 1.0, 1.5]  # micrometre errors: the efficiency is far below 0
    ev = evaluate(est, tru)
    assert ev.efficiency_lateral < -100  # the number is still there for JSON
    line = next(x for x in ev.table().splitlines() if x.startswith("efficiency"))
    assert "not shown" in line and "nm" in line
    assert not any(f"{v:.1f}" in line for v in (ev.efficiency_lateral, ev.efficiency_axial))
    fine = evaluate(tru + [0.005, 0, 0.01], tru)
    line = next(x for x in fine.table().splitlines() if x.startswith("efficiency"))
    assert f"{fine.efficiency_lateral:.1f}" in line
    a = _table(tmp_path / "a.csv", est)
    b = _table(tmp_path / "b.csv", tru)
    assert main(["evaluate", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "-" + f"{abs(ev.efficiency_lateral):.1f}" not in out and "not shown" in out
