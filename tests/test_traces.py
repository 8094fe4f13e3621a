"""lfmloc traces: cells found in a simulated recording, traces that follow the truth, bad frames
recorded as NaN rows, outputs in the documented layout (and NWB), an OME-Zarr recording,
refusals before work."""

import json
import sys

import numpy as np
import pytest
import tifffile

from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.traces.demix import Demixer, crop_footprint

N_FRAMES = 50
BAD_BLANK, BAD_SHAPE = 7, 31


@pytest.fixture(scope="module")
def recording(tmp_path_factory, session_cache):
    """4 cells within -10..10 um on a 256 x 256 sensor, 50 frames at 20 Hz, 3 spikes/s, a
    scattering background; and a copy with a blank frame and a frame of another size."""
    out = tmp_path_factory.mktemp("rec")
    assert main(["simulate", "--out", str(out), "--sensor-px", "256", "--n-cells", "4",
                 "--depth-range-um", "-10", "10", "--min-separation-um", "18", "--frames",
                 str(N_FRAMES), "--spike-rate-hz", "3", "--scattering", "--seed", "5",
                 "--rotation-deg", "0.7", "--quiet"]) == 0  # fmt: skip
    bad = out / "bad.tif"
    with lio.FrameSource(out / "raw.tif") as src, tifffile.TiffWriter(bad) as tw:
        for i in range(len(src)):
            f = src[i].astype(np.uint16)
            if i == BAD_BLANK:
                f[:] = 0
            if i == BAD_SHAPE:
                f = f[:200]
            tw.write(f, photometric="minisblack")
    folder = out / "frames"
    folder.mkdir()
    with lio.FrameSource(out / "raw.tif") as src:
        for i in range(len(src)):
            tifffile.imwrite(folder / f"f{i}.tif", src[i].astype(np.uint16))
    return out


def _traces(rec, out, stack="raw.tif", *extra):
    return main(["traces", str(rec / stack), "--grid", str(rec / "grid.json"), "--depths-um",
                 "-12", "12", "1", "--offset-adu", "100", "--out", str(out), "--quiet",
                 *extra])  # fmt: skip


def _match(rec, out):
    truth = lio.read_table(rec / "truth.csv")
    cells = lio.read_table(out / "cells.csv")
    p = np.column_stack([cells["x_um"], cells["y_um"], cells["z_um"]])
    q = np.column_stack([truth["x_um"], truth["y_um"], truth["z_um"]])
    d = np.linalg.norm(p[None] - q[:, None], axis=2)  # (truth, found)
    return cells, d.argmin(axis=1), d.min(axis=1)


def test_cells_are_found_and_traces_follow_the_truth(recording, tmp_path):
    out = tmp_path / "tr"
    assert _traces(recording, out, "bad.tif") == 0
    cells, nearest, dist = _match(recording, out)
    assert np.all(dist < 2.0)  # every simulated cell found, within 2 um in 3D
    assert len(set(nearest)) == 4
    truth = lio.read_table(recording / "truth_traces.csv")
    traces = lio.read_table(out / "traces.csv")
    dff = lio.read_table(out / "dff.csv")
    ids = cells["id"].astype(int)
    want = ["frame"] + [f"cell_{i}" for i in ids]
    assert list(traces) == want and list(dff) == want
    assert np.array_equal(traces["frame"], np.arange(N_FRAMES))
    ok = np.ones(N_FRAMES, bool)
    ok[[BAD_BLANK, BAD_SHAPE]] = False
    for i, j in enumerate(nearest):
        got = traces[f"cell_{ids[j]}"]
        assert np.all(np.isnan(got[~ok])) and np.all(np.isfinite(got[ok]))
        r = np.corrcoef(truth[f"cell_{i}"][ok], got[ok])[0, 1]
        assert r >= 0.9, (i, r)
        assert np.all(np.isnan(dff[f"cell_{ids[j]}"][~ok]))
    side = lio.read_json(out / "traces.json")
    assert side["complete"] and side["frames"] == N_FRAMES and side["cells"] == len(ids)
    failed = {f["frame"]: f["error"] for f in side["failed_frames"]}
    assert sorted(failed) == [BAD_BLANK, BAD_SHAPE]
    assert "all zero" in failed[BAD_BLANK] and "200 x 256" in failed[BAD_SHAPE]
    for key in ("settings", "optics", "grid", "camera", "versions", "timings"):
        assert key in side
    assert side["timings"]["demix_frames_per_s"] > 0
    assert (out / "traces.png").stat().st_size > 10_000
    for col in ("id", "x_um", "y_um", "z_um", "x_sig_um", "y_sig_um", "z_sig_um",
                "brightness", "brightness_sig"):  # fmt: skip
        assert col in cells and np.all(np.isfinite(cells[col]))


def test_a_folder_of_frames_with_the_other_summary_and_solver(recording, tmp_path):
    out = tmp_path / "tr"
    assert _traces(recording, out, "frames", "--summary", "std", "--solver", "fista",
                   "--chunk-frames", "7") == 0  # fmt: skip
    cells, nearest, dist = _match(recording, out)
    assert np.all(dist < 2.0)
    truth = lio.read_table(recording / "truth_traces.csv")
    traces = lio.read_table(out / "traces.csv")
    assert len(traces["frame"]) == N_FRAMES  # 8 chunks of 7 frames, the last one short
    for i, j in enumerate(nearest):
        got = traces[f"cell_{int(cells['id'][j])}"]
        assert np.corrcoef(truth[f"cell_{i}"], got)[0, 1] >= 0.9
    s = lio.read_json(out / "traces.json")["settings"]
    assert (s["summary"], s["solver"], s["chunk_frames"]) == ("std", "fista", 7)


def test_outputs_are_checked_before_work(recording, tmp_path, capsys):
    def one_line():
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("lfmloc: error:"), err
        return err[0]

    f = tmp_path / "file"
    f.write_text("x")
    assert _traces(recording, f) == 2
    assert "is a file" in one_line()
    d = tmp_path / "d"
    d.mkdir()
    (d / "traces.csv").write_text("a user's table")
    assert _traces(recording, d) == 2
    assert "traces.csv exists" in one_line()
    assert (d / "traces.csv").read_text() == "a user's table" and not (d / "cells.csv").exists()
    assert main(["traces", str(recording / "raw.tif"), "--out", str(tmp_path / "e"),
                 "--quiet"]) == 2  # fmt: skip
    assert "--white" in one_line() and not (tmp_path / "e").exists()
    assert main(["traces", str(tmp_path / "missing.tif"), "--grid",
                 str(recording / "grid.json"), "--out", str(tmp_path / "g")]) == 2  # fmt: skip
    assert "does not exist" in one_line()


def _as_ome_zarr(rec, path):
    """raw.tif as an OME-Zarr image (NGFF 0.5, axes t, c, y, x; a frame per chunk)."""
    zarr = pytest.importorskip("zarr")
    with lio.FrameSource(rec / "raw.tif") as src:
        group = zarr.open_group(str(path), mode="w", zarr_format=3)
        arr = group.create_array("0", shape=(len(src), 1, *src.info.shape),
                                 chunks=(1, 1, *src.info.shape), dtype=np.uint16)  # fmt: skip
        for i in range(len(src)):
            arr[i, 0] = src[i].astype(np.uint16)
    group.attrs["ome"] = {"version": "0.5", "multiscales": [{
        "axes": [{"name": "t", "type": "time"}, {"name": "c", "type": "channel"},
                 {"name": "y", "type": "space"}, {"name": "x", "type": "space"}],
        "datasets": [{"path": "0", "coordinateTransformations": [
            {"type": "scale", "scale": [1.0, 1.0, 1.0, 1.0]}]}]}]}  # fmt: skip
    return path


def test_an_ome_zarr_recording_with_a_missing_chunk_and_its_nwb_file(recording, tmp_path):
    pynwb = pytest.importorskip("pynwb")
    path = _as_ome_zarr(recording, tmp_path / "raw.ome.zarr")
    (path / "0" / "c" / str(BAD_BLANK) / "0" / "0" / "0").unlink()  # Zarr reads it as 0
    out, nwb = tmp_path / "tr", tmp_path / "cells.nwb"
    assert _traces(recording, out, path, "--nwb", str(nwb)) == 0
    cells, nearest, dist = _match(recording, out)
    assert np.all(dist < 2.0) and len(set(nearest)) == 4
    side = lio.read_json(out / "traces.json")
    [failed] = side["failed_frames"]
    assert failed["frame"] == BAD_BLANK and "all zero" in failed["error"]
    traces, dff = lio.read_table(out / "traces.csv"), lio.read_table(out / "dff.csv")
    ids = cells["id"].astype(int)
    with pynwb.NWBHDF5IO(str(nwb), "r") as io:
        f = io.read()
        table = f.processing["ophys"]["ImageSegmentation"]["cells"].to_dataframe()
        series = f.processing["ophys"]["Fluorescence"]["traces"]
        ratio = f.processing["ophys"]["DfOverF"]["dff"]
        assert list(table.index) == list(ids)  # the ROIs are cells.csv's cells, same ids
        for c in ("x_um", "y_um", "z_um", "z_sig_um", "brightness"):
            assert np.allclose(table[c], cells[c], rtol=1e-5, atol=1e-4), c  # csv: 6 digits
        for got, csv in ((series, traces), (ratio, dff)):
            assert got.rate == 20.0 and got.data.shape == (N_FRAMES, len(ids))
            want = np.column_stack([csv[f"cell_{i}"] for i in ids])
            assert np.allclose(got.data[:], want, rtol=1e-5, atol=1e-6, equal_nan=True)
        assert series.unit == "photons" and np.all(np.isnan(series.data[BAD_BLANK]))
        assert json.loads(f.notes)["failed_frames"][0]["frame"] == BAD_BLANK
        assert f.imaging_planes["light_field_volume"].optical_channel[0].emission_lambda == 520
    assert pynwb.validate(path=str(nwb)) == []


def test_nwb_output_is_checked_before_work(recording, tmp_path, capsys, monkeypatch):
    nwb = tmp_path / "cells.nwb"
    nwb.write_text("a user's file")
    assert _traces(recording, tmp_path / "a", "raw.tif", "--nwb", str(nwb)) == 2
    assert "cells.nwb exists" in capsys.readouterr().err and not (tmp_path / "a").exists()
    monkeypatch.setitem(sys.modules, "pynwb", None)  # as without the nwb extra
    assert _traces(recording, tmp_path / "b", "raw.tif", "--nwb", str(tmp_path / "n.nwb")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'lfmloc[nwb]'" in err[0]
    assert not (tmp_path / "b").exists() and nwb.read_text() == "a user's file"


def test_demixing_solvers_agree_and_stay_non_negative():
    rng = np.random.default_rng(4)
    shape = (40, 40)
    imgs = np.zeros((3, *shape), np.float32)
    for k, (r, c) in enumerate([(5, 5), (15, 12), (22, 25)]):
        imgs[k, r : r + 14, c : c + 14] = rng.random((14, 14))
        imgs[k] /= imgs[k].sum()
    fps = [crop_footprint(i) for i in imgs]
    white = 1.0 + 0.5 * rng.random(shape)
    a = np.array([[5e4, 0.0, 1.2e4], [4e3, 3e4, 0.0]])
    frames = np.einsum("mk,kij->mij", a, imgs) + 3.0 * white
    frames = rng.poisson(frames).astype(np.float32)
    for nonneg in (False, True):
        dm = Demixer(fps, white, np.ones(shape), 20.0, nonnegative_background=nonneg)
        x_nnls = dm.solve(frames, "nnls")
        x_fista = dm.solve(frames, "fista", iterations=3000)
        bounded = slice(None) if nonneg else slice(0, 3)  # the cells, or every weight
        assert np.all(x_nnls[:, bounded] >= 0) and np.all(x_fista[:, bounded] >= 0)
        assert np.allclose(x_nnls, x_fista, atol=0.05 * np.abs(x_nnls).max())
        assert np.allclose(x_nnls[:, :3], a, atol=1500)
        assert dm.last_nnls_frames >= 1  # the absent cells made the bounded solver run
    model = dm.model(x_nnls[0])
    assert model.shape == shape and abs(model.sum() - frames[0].sum()) < 0.05 * frames[0].sum()
