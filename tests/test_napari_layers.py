"""The napari plugin's reader, layers and sample data, without a viewer: what the user
would get, in the units and axis order napari shows (``(z, y, x)`` in um for cells,
``(row, col)`` px for frames and the lattice). These need no napari (npe2 for the
manifest)."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import tifffile

from lfmloc import io as lio
from lfmloc.decode.grid import LensletGrid
from lfmloc.napari import _layers, _reader
from lfmloc.napari._layers import MIN_POINT_SIZE_UM, UNCERTAINTY_SIGMAS


def _cells_table(n=4, frames=False):
    rng = np.random.default_rng(3)
    t = {
        "x_um": rng.uniform(-30, 30, n),
        "y_um": rng.uniform(-30, 30, n),
        "z_um": np.linspace(-10, 10, n),
        "brightness": rng.uniform(1e4, 5e4, n),
        "score": rng.uniform(50, 200, n),
        "x_sig_um": [0.02, 0.5, 1.0, 0.01][:n],
        "y_sig_um": [0.02, 0.5, 1.0, 0.01][:n],
        "z_sig_um": np.full(n, 0.05),
    }
    if frames:
        t = {"frame": np.arange(n) % 2, **t}
    return {k: np.asarray(v, dtype=float) for k, v in t.items()}


def test_cells_become_3d_points_in_um_coloured_by_depth_sized_by_uncertainty():
    t = _cells_table()
    data, kw, kind = _layers.cells_layer(t)
    assert kind == "points" and kw["name"] == "cells (um)"
    np.testing.assert_array_equal(data, np.column_stack([t["z_um"], t["y_um"], t["x_um"]]))
    assert kw["axis_labels"] == ("z", "y", "x")
    assert kw["face_color"] == "z_um" and kw["face_contrast_limits"] == (-10.0, 10.0)
    np.testing.assert_array_equal(kw["features"]["z_um"], t["z_um"])
    # the diameter is 6 lateral standard errors, never below the minimum
    np.testing.assert_allclose(
        kw["size"],
        [MIN_POINT_SIZE_UM, MIN_POINT_SIZE_UM, UNCERTAINTY_SIGMAS * 1.0, MIN_POINT_SIZE_UM],
    )


def test_a_recording_gets_the_frame_as_its_first_axis():
    t = _cells_table(frames=True)
    data, kw, _ = _layers.cells_layer(t)
    assert data.shape == (4, 4) and kw["axis_labels"] == ("frame", "z", "y", "x")
    np.testing.assert_array_equal(data[:, 0], t["frame"])
    np.testing.assert_array_equal(data[:, 1:], np.column_stack([t["z_um"], t["y_um"], t["x_um"]]))


def test_an_empty_table_is_an_empty_layer():
    data, kw, _ = _layers.cells_layer({"x_um": [], "y_um": [], "z_um": []})
    assert data.shape == (0, 3) and len(kw["size"]) == 0


def test_lattice_nodes_are_the_lenslet_centres_on_the_sensor():
    g = LensletGrid((19.2, 19.3), -1.1, (127.8, 127.2)).with_lenslet_count((256, 256))
    nodes = _layers.lattice_nodes_px(g, (256, 256))
    assert np.all((nodes >= -0.5) & (nodes <= 255.5))
    k, l = g.sensor_to_lenslet(nodes[:, 0], nodes[:, 1])  # every node is a whole lenslet
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)
    np.testing.assert_allclose(l, np.round(l), atol=1e-9)
    assert len(nodes) >= g.lenslets[0] * g.lenslets[1]


# ----------------------------------------------------------------------------- the reader
def _write_raw(tmp_path, shape=(256, 256), frames=1, grid=True):
    d = tmp_path / "rec"
    d.mkdir()
    data = np.random.default_rng(1).integers(100, 200, (frames, *shape)).astype(np.uint16)
    tifffile.imwrite(d / "raw.tif", data[0] if frames == 1 else data, photometric="minisblack")
    g = LensletGrid((19.23, 19.23), 0.5, (127.3, 127.6)).with_lenslet_count(shape)
    if grid:
        (d / "grid.json").write_text(json.dumps(g.to_dict()))
    return d / "raw.tif", data, g


def test_reader_opens_a_raw_frame_in_px_with_the_lattice_of_its_grid_json(tmp_path):
    path, data, g = _write_raw(tmp_path)
    reader = _reader.get_reader(str(path))
    assert reader is not None
    (img, ikw, itype), (nodes, pkw, ptype) = reader(str(path))
    assert itype == "image" and ptype == "points" and ikw["name"] == "raw (px)"
    np.testing.assert_array_equal(img, data[0])
    assert img.dtype == np.uint16  # not inflated to float64
    np.testing.assert_allclose(nodes, _layers.lattice_nodes_px(g, (256, 256)))
    assert LensletGrid.from_dict(pkw["metadata"]["lfmloc"]["grid"]) == g


def test_reader_opens_a_stack_as_frames_and_skips_a_grid_of_another_sensor(tmp_path):
    path, data, _ = _write_raw(tmp_path, frames=3, grid=False)
    other = LensletGrid((19.23, 19.23), 0.0, (250.0, 250.0)).with_lenslet_count((501, 501))
    (path.parent / "grid.json").write_text(json.dumps(other.to_dict()))
    with pytest.warns(UserWarning, match="no lattice drawn"):
        layers = _reader.get_reader(str(path))(str(path))
    assert len(layers) == 1 and layers[0][0].shape == (3, 256, 256)
    assert layers[0][1]["axis_labels"] == ("frame", "y", "x")


def test_reader_opens_cells_and_truth_tables_as_points_in_um(tmp_path):
    t = _cells_table(frames=True)
    lio.write_table(tmp_path / "cells.csv", t)
    truth = {
        "x_um": [1.0, 2.0],
        "y_um": [3.0, 4.0],
        "z_um": [-5.0, 6.0],
        "radius_um": [5.0, 4.0],
        "brightness": [1e4, 2e4],
    }
    lio.write_table(tmp_path / "truth.csv", {k: np.asarray(v) for k, v in truth.items()})
    cells_csv = str(tmp_path / "cells.csv")
    [(data, kw, kind)] = _reader.get_reader(cells_csv)(cells_csv)
    assert kind == "points" and kw["name"] == "cells (um)" and data.shape == (4, 4)
    np.testing.assert_allclose(
        data[:, 1:], np.column_stack([t["z_um"], t["y_um"], t["x_um"]]), rtol=1e-5
    )
    [(tdata, tkw, _)] = _reader.read_table(str(tmp_path / "truth.csv"))
    assert tkw["name"] == "truth (um)" and tkw["symbol"] == "ring"
    np.testing.assert_allclose(tdata, [[-5.0, 3.0, 1.0], [6.0, 4.0, 2.0]])
    np.testing.assert_allclose(tkw["size"], [10.0, 8.0])  # the cells' diameters


def test_reader_declines_what_it_does_not_read(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    lio.write_table(tmp_path / "other.csv", {"a": np.arange(3.0), "b": np.arange(3.0)})
    (tmp_path / "broken.tif").write_bytes(b"not a tiff at all")
    tifffile.imwrite(tmp_path / "colour.tif", np.zeros((32, 32, 3), np.uint8), photometric="rgb")
    (tmp_path / "grid.json").write_text("{}")
    for name in ("notes.txt", "other.csv", "broken.tif", "colour.tif", "grid.json", "missing.tif"):
        assert _reader.get_reader(str(tmp_path / name)) is None, name
    assert _reader.get_reader([str(tmp_path / "notes.txt")]) is None
    assert _reader.get_reader(str(tmp_path)) is None  # a directory


def test_reader_opens_an_ome_zarr_recording_lazily(tmp_path):
    zarr = pytest.importorskip("zarr")
    pytest.importorskip("dask")
    path = Path(__file__).parent / "data" / "tyx-v04.ome.zarr"  # 6 frames of 12 x 16 px
    [(data, kw, kind)] = _reader.get_reader(str(path))(str(path))
    assert kind == "image" and kw["name"] == "tyx-v04 (px)"
    assert kw["axis_labels"] == ("frame", "y", "x") and data.shape == (6, 12, 16)
    assert not isinstance(data, np.ndarray)  # lazy: napari decodes the frames it shows
    assert np.array_equal(
        np.asarray(data[4]), 4000 + 16 * np.arange(12)[:, None] + np.arange(16) + 1
    )
    group = zarr.open_group(str(tmp_path / "c2.zarr"), mode="w")  # two channels: declined
    group.create_array("0", shape=(2, 2, 8, 8), dtype=np.uint16)
    group.attrs["ome"] = {
        "version": "0.5",
        "multiscales": [
            {
                "datasets": [{"path": "0"}],
                "axes": [
                    {"name": "t", "type": "time"},
                    {"name": "c", "type": "channel"},
                    {"name": "y"},
                    {"name": "x"},
                ],
            }
        ],
    }
    assert _reader.get_reader(str(tmp_path / "c2.zarr")) is None


def test_reader_reads_several_files_dropped_at_once(tmp_path):
    path, _, _ = _write_raw(tmp_path)
    lio.write_table(tmp_path / "cells.csv", _cells_table())
    paths = [str(path), str(tmp_path / "cells.csv")]
    layers = _reader.get_reader(paths)(paths)
    assert [layer[2] for layer in layers] == ["image", "points", "points"]


# ----------------------------------------------------------------------------- traces
def _write_recording(tmp_path, stem="cells"):
    """cells.csv with ids 3, 5, 9 and its traces (the layout of a recording's outputs)."""
    cells = {
        "id": np.array([3.0, 5.0, 9.0]),
        "x_um": np.array([1.0, 2.0, 3.0]),
        "y_um": np.zeros(3),
        "z_um": np.array([-4.0, 0.0, 4.0]),
        "score": np.full(3, 80.0),
    }
    frames = np.arange(6.0)
    traces = {"frame": frames, **{f"cell_{i}": (i + 1) * np.sin(frames + i) for i in (3, 5, 9)}}
    traces_name = "traces.csv" if stem == "cells" else f"{stem}_traces.csv"
    lio.write_table(tmp_path / f"{stem}.csv", cells)
    lio.write_table(tmp_path / traces_name, traces)
    return tmp_path / f"{stem}.csv", tmp_path / traces_name, traces


def test_cells_with_ids_carry_the_traces_beside_them(tmp_path):
    from lfmloc.napari._traces import Traces

    cells_csv, traces_csv, traces = _write_recording(tmp_path)
    for path in (cells_csv, traces_csv):  # opening either opens the pair
        [(data, kw, kind)] = _reader.get_reader(str(path))(str(path))
        assert kind == "points" and kw["name"] == "cells (um)" and data.shape == (3, 3)
        t = kw["metadata"]["lfmloc"]["traces"]
        assert isinstance(t, Traces) and t.ids.tolist() == [3, 5, 9]
        np.testing.assert_allclose(t.of(5), traces["cell_5"], rtol=1e-5)
        np.testing.assert_array_equal(kw["features"]["id"], [3, 5, 9])


def test_traces_pair_by_stem_and_a_lone_traces_table_is_declined(tmp_path):
    cells_csv, traces_csv, _ = _write_recording(tmp_path, stem="rec")
    [(_, kw, _)] = _reader.get_reader(str(traces_csv))(str(traces_csv))
    assert kw["name"] == "rec (um)" and "traces" in kw["metadata"]["lfmloc"]
    cells_csv.unlink()
    assert _reader.get_reader(str(traces_csv)) is None


# ----------------------------------------------------------------------------- sample data
def test_sample_is_a_simulated_frame_with_its_truth(session_cache):
    from lfmloc.napari import _sample

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning for the user opening the sample
        layers = _sample.make_sample()
    names = [kw["name"] for _, kw, _ in layers]
    assert names == ["raw (px)", "white (px)", "true lattice (px)", "truth (um)"]
    raw, white = layers[0][0], layers[1][0]
    assert raw.shape == white.shape == _sample.SAMPLE_SHAPE_PX and raw.dtype == np.uint16
    assert raw.max() > 200 and not layers[1][1]["visible"]
    scene = _sample.sample_scene()
    np.testing.assert_allclose(layers[3][0], np.column_stack([scene.z_um, scene.y_um, scene.x_um]))
    # the same seed, the same frame
    np.testing.assert_array_equal(_sample.simulate_sample().raw, raw)


def test_manifest_is_valid_and_its_commands_import():
    npe2 = pytest.importorskip("npe2")
    pytest.importorskip("magicgui")
    pm = npe2.PluginManifest.from_distribution("lfmloc")
    assert pm.name == "lfmloc"
    pm.validate_imports()
    assert {w.display_name for w in pm.contributions.widgets} == {"Calibrate", "Localize", "Traces"}
    assert [s.key for s in pm.contributions.sample_data] == ["three_cells"]


def test_lfmloc_and_the_reader_import_without_napari():
    import subprocess
    import sys

    code = (
        "import sys\n"
        "for m in ('napari', 'magicgui', 'qtpy', 'PySide6', 'PyQt5', 'npe2'):\n"
        "    sys.modules[m] = None  # importing them fails\n"
        "import lfmloc, lfmloc.cli, lfmloc.napari, lfmloc.napari._reader, lfmloc.napari._sample\n"
        "assert lfmloc.napari._reader.get_reader('x.txt') is None\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
