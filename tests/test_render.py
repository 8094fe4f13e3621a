"""``lfmloc render`` and :func:`lfmloc.forward.render.render_cells`: one frame, checked input."""

import numpy as np
import pytest

from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.decode.grid import LensletGrid
from lfmloc.errors import InputError
from lfmloc.forward.render import OffSensorWarning, render_cells, select_frame

SIDE = 160


@pytest.fixture(scope="module")
def sim(tmp_path_factory, session_cache):
    d = tmp_path_factory.mktemp("render")
    argv = [
        "simulate",
        "--out",
        str(d / "sim"),
        "--sensor-px",
        str(SIDE),
        "--n-cells",
        "2",
        "--n-beads",
        "1",
        "--min-separation-um",
        "5",
        "--depth-range-um",
        "-5",
        "5",
        "--no-noise",
        "--no-scattering",
        "--cell-level",
        "pixel",
        "--quiet",
    ]
    assert main(argv) == 0
    return d


def _render(sim, table, *extra, name="out.tif"):
    cells = sim / f"{name}.csv"
    lio.write_table(cells, table, overwrite=True)
    out = sim / name
    rc = main(
        [
            "render",
            str(cells),
            "--grid",
            str(sim / "sim" / "grid.json"),
            "--out",
            str(out),
            "--quiet",
            "--force",
            *extra,
        ]
    )
    return rc, out


def test_the_sensor_comes_from_the_simulation_beside_the_grid(sim):
    truth = lio.read_table(sim / "sim" / "truth.csv")
    rc, out = _render(sim, truth, name="default.tif")
    assert rc == 0
    img, _ = lio.read_image(out)
    assert img.shape == (SIDE, SIDE) and img.sum() > 0
    rc, given = _render(sim, truth, "--shape", str(SIDE), str(SIDE), name="given.tif")
    assert rc == 0
    np.testing.assert_array_equal(lio.read_image(given)[0], img)
    # a grid the optics' sensor does not fit, with no simulation beside it: say --shape
    lone = sim / "lone"
    lone.mkdir()
    (lone / "grid.json").write_text((sim / "sim" / "grid.json").read_text())
    cells = sim / "t.csv"
    lio.write_table(cells, truth, overwrite=True)
    assert (
        main(
            [
                "render",
                str(cells),
                "--grid",
                str(lone / "grid.json"),
                "--out",
                str(sim / "x.tif"),
                "--quiet",
            ]
        )
        != 0
    )
    assert not (sim / "x.tif").exists()


def test_a_table_of_several_frames_renders_the_chosen_frame_only(sim, capsys):
    truth = lio.read_table(sim / "sim" / "truth.csv")
    n = len(truth["x_um"])
    other = dict(truth, x_um=truth["x_um"][::-1].copy())
    multi = {k: np.concatenate([truth[k], other[k]]) for k in truth}
    multi["frame"] = np.repeat([0, 3], n)
    rc, out = _render(sim, multi, name="multi.tif")
    assert rc != 0 and not out.exists()
    err = capsys.readouterr().err
    assert "2 frames" in err and "--frame" in err
    rc, out = _render(sim, multi, "--frame", "99", name="multi.tif")
    assert rc != 0 and not out.exists()
    err = capsys.readouterr().err
    assert "no frame 99" in err and "0, 3" in err
    rc, f3 = _render(sim, multi, "--frame", "3", name="f3.tif")
    assert rc == 0 and "frame 3" in capsys.readouterr().out
    rc, alone = _render(sim, other, name="alone.tif")
    np.testing.assert_allclose(lio.read_image(f3)[0], lio.read_image(alone)[0])
    rc, f0 = _render(sim, multi, "--frame", "0", name="f0.tif")
    assert not np.allclose(lio.read_image(f0)[0], lio.read_image(f3)[0])


def test_negative_brightness_is_refused_before_anything_is_written(sim, capsys):
    truth = lio.read_table(sim / "sim" / "truth.csv")
    bad = dict(truth, brightness=truth["brightness"] * np.array([1.0, -1.0, 1.0]))
    rc, out = _render(sim, bad, name="neg.tif")
    assert rc != 0 and not out.exists()
    err = capsys.readouterr().err
    assert "negative brightness" in err and len(err.strip().splitlines()) == 1


def test_sources_off_the_sensor_are_counted_in_a_warning(sim, capsys):
    truth = lio.read_table(sim / "sim" / "truth.csv")
    far = dict(truth, x_um=truth["x_um"] + np.array([0.0, 5000.0, -4000.0]))
    rc, out = _render(sim, far, name="far.tif")
    assert rc == 0
    assert "2 of 3 sources lie off" in capsys.readouterr().err
    rc, _ = _render(sim, truth, name="near.tif")
    assert "lie off" not in capsys.readouterr().err


def test_render_cells_is_linear_in_brightness_and_checks_frames(sim, scope):
    truth = lio.read_table(sim / "sim" / "truth.csv")
    grid = LensletGrid.from_dict(lio.read_json(sim / "sim" / "grid.json"))
    one = render_cells(scope, truth, grid, sensor_shape_px=(SIDE, SIDE))
    two = render_cells(
        scope, dict(truth, brightness=2 * truth["brightness"]), grid, sensor_shape_px=(SIDE, SIDE)
    )
    np.testing.assert_allclose(two.expected, 2 * one.expected, rtol=1e-5, atol=1e-6)
    assert one.n_sources == 3 and one.n_points == 1 and one.frame is None
    with pytest.warns(OffSensorWarning, match="1 of 3"):
        render_cells(
            scope,
            dict(truth, y_um=truth["y_um"] + [0, 0, 900.0]),
            grid,
            sensor_shape_px=(SIDE, SIDE),
        )
    with pytest.raises(InputError, match="lacks the column"):
        render_cells(scope, {"x_um": truth["x_um"]}, grid, sensor_shape_px=(SIDE, SIDE))
    with pytest.raises(InputError, match="no frame column"):
        select_frame(truth, 2)
    rows, f = select_frame(dict(truth, frame=np.full(3, 5)), None)
    assert f == 5 and len(rows["x_um"]) == 3
