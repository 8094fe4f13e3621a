"""lfmloc traces: cells found in a simulated recording, traces that follow the truth, bad frames
recorded as NaN rows, outputs in the documented layout (and NWB), an OME-Zarr recording,
refusals before work; the same traces on a dask cluster and after --resume."""

import json
import subprocess
import sys

import numpy as np
import pytest
import tifffile

from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.localize import Settings
from lfmloc.traces.chunks import ChunkTraces, chunk_starts, in_order
from lfmloc.traces.demix import Demixer, crop_footprint
from lfmloc.traces.spikes import score_spikes

N_FRAMES = 50
BAD_BLANK, BAD_SHAPE = 7, 31
CHUNK = 8  # frames per chunk of the dask and --resume tests: 7 chunks, the last one short


@pytest.fixture(scope="module")
def recording(tmp_path_factory, session_cache):
    """4 cells within -10..10 um on a 256 x 256 sensor, 50 frames at 20 Hz, 3 spikes/s, a
    scattering background; and a copy with a blank frame and a frame of another size."""
    out = tmp_path_factory.mktemp("rec")
    assert (
        main(
            [
                "simulate",
                "--out",
                str(out),
                "--sensor-px",
                "256",
                "--n-cells",
                "4",
                "--depth-range-um",
                "-10",
                "10",
                "--min-separation-um",
                "18",
                "--frames",
                str(N_FRAMES),
                "--spike-rate-hz",
                "3",
                "--scattering",
                "--seed",
                "5",
                "--rotation-deg",
                "0.7",
                "--quiet",
            ]
        )
        == 0
    )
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
    return main(
        [
            "traces",
            str(rec / stack),
            "--grid",
            str(rec / "grid.json"),
            "--depths-um",
            "-12",
            "12",
            "1",
            "--offset-adu",
            "100",
            "--out",
            str(out),
            "--quiet",
            *extra,
        ]
    )


def _match(rec, out):
    truth = lio.read_table(rec / "truth.csv")
    cells = lio.read_table(out / "cells.csv")
    p = np.column_stack([cells["x_um"], cells["y_um"], cells["z_um"]])
    q = np.column_stack([truth["x_um"], truth["y_um"], truth["z_um"]])
    d = np.linalg.norm(p[None] - q[:, None], axis=2)  # (truth, found)
    return cells, d.argmin(axis=1), d.min(axis=1)


@pytest.fixture(scope="module")
def serial_bad(recording, tmp_path_factory):
    """The one-process run on the stack with two bad frames, in chunks of CHUNK frames (the
    reference of the dask and --resume tests), with --spikes."""
    out = tmp_path_factory.mktemp("serial") / "tr"
    assert _traces(recording, out, "bad.tif", "--chunk-frames", str(CHUNK), "--spikes") == 0
    return out


def test_cells_are_found_and_traces_follow_the_truth(recording, serial_bad):
    out = serial_bad
    cells, nearest, dist = _match(recording, out)
    assert np.all(dist < 2.0)  # every simulated cell found, within 2 um in 3D
    assert len(set(nearest)) == 4
    # the cells lie within 10 um of the axis on a sensor 66 um wide: all their light is on it
    assert np.all(cells["on_sensor"][nearest] > 0.9) and not np.any(cells["edge"][nearest])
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
    # --spikes: traces.csv's layout, NaN in the failed frames, the true spikes recovered
    spikes = lio.read_table(out / "spikes.csv")
    assert list(spikes) == want and np.array_equal(spikes["frame"], np.arange(N_FRAMES))
    true = lio.read_table(recording / "truth_spikes.csv")
    matched = found = events = 0
    for i, j in enumerate(nearest):
        got = spikes[f"cell_{ids[j]}"]
        assert np.all(np.isnan(got[~ok])) and np.all(got[ok] >= 0)
        r = score_spikes(true["frame"][true["cell"] == i].astype(int), got)
        matched, found, events = matched + r["matched"], found + r["detected"], events + r["true"]
    assert 2 * matched / (found + events) >= 0.8, (matched, found, events)  # F1, 1 frame
    rec = side["spikes"]
    assert rec["decay_s"] == 0.4 and [c["id"] for c in rec["cells"]] == list(ids)
    assert all(c["g"] == pytest.approx(np.exp(-1 / 8)) and c["s_min"] > 0 for c in rec["cells"])
    for col in (
        "id",
        "x_um",
        "y_um",
        "z_um",
        "x_sig_um",
        "y_sig_um",
        "z_sig_um",
        "brightness",
        "brightness_sig",
    ):
        assert col in cells and np.all(np.isfinite(cells[col]))


def test_a_folder_of_frames_with_the_other_summary_and_solver(
    recording, tmp_path, capsys, monkeypatch
):
    import lfmloc.figures
    from lfmloc.traces import run as traces_run

    drawn = {}
    draw = lfmloc.figures.traces_figure

    def spy(cells, traces, dff, *a, **k):
        drawn.update(ids=cells["id"].tolist(), columns=(traces.shape[1], dff.shape[1]))
        return draw(cells, traces, dff, *a, **k)

    monkeypatch.setattr(lfmloc.figures, "traces_figure", spy)
    # the first cell taken for one at the sensor's edge (the rule: tests/test_traces_edge.py)
    monkeypatch.setattr(traces_run, "edge_cells", lambda on, r, b: np.arange(len(on)) == 0)
    out = tmp_path / "tr"
    assert (
        _traces(
            recording, out, "frames", "--summary", "std", "--solver", "fista", "--chunk-frames", "7"
        )
        == 0
    )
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
    # the edge cell is in the tables, flagged, and left out of the figure
    assert cells["edge"].tolist() == [1] + [0] * (len(cells["id"]) - 1)
    assert len(traces) == 1 + len(cells["id"])
    assert drawn["ids"] == cells["id"][1:].astype(int).tolist()
    assert drawn["columns"] == (len(cells["id"]) - 1,) * 2
    # 50 frames at 20 Hz against the 30 s window: one warning line, saying what to change
    err = capsys.readouterr().err.strip().splitlines()
    [line] = [e for e in err if e.startswith("warning:") and "baseline" in e]
    assert "2.5 s" in line and "(30 s)" in line and "whole recording" in line
    assert "--baseline-window-s below 2.5" in line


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
    s = tmp_path / "s"
    s.mkdir()
    (s / "spikes.csv").write_text("a user's table")
    assert _traces(recording, s, "raw.tif", "--spikes", "estimate") == 2
    assert "spikes.csv exists" in one_line() and not (s / "cells.csv").exists()
    with pytest.raises(SystemExit) as exit_:  # argparse's refusal: usage, then one line
        _traces(recording, s, "raw.tif", "--spikes", "0")
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--spikes" in err and "> 0 seconds" in err
    assert (s / "spikes.csv").read_text() == "a user's table"
    assert (
        main(["traces", str(recording / "raw.tif"), "--out", str(tmp_path / "e"), "--quiet"]) == 2
    )
    assert "--white" in one_line() and not (tmp_path / "e").exists()
    assert (
        main(
            [
                "traces",
                str(tmp_path / "missing.tif"),
                "--grid",
                str(recording / "grid.json"),
                "--out",
                str(tmp_path / "g"),
            ]
        )
        == 2
    )
    assert "does not exist" in one_line()


def test_no_output_overwrites_an_input_even_with_force(recording, tmp_path, capsys):
    import shutil

    pytest.importorskip("pynwb")
    raw, grid = recording / "raw.tif", recording / "grid.json"
    meta = {"session_description": "s", "subject": {"subject_id": "fish-1"}}

    def refused(out, stack, *extra, grid_flag=("--grid", str(grid))):
        before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
        code = main(
            ["traces", str(stack), *grid_flag, "--offset-adu", "100", "--out", str(out)]
            + ["--force", "--quiet", *extra]
        )
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith("lfmloc: error:"), err
        assert "input" in err[0]
        after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
        assert after == before  # every input byte-identical, nothing written

    def copy(src, dst):
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
        return dst

    # the recording is DIR/mean.tif
    refused(tmp_path / "a", copy(raw, tmp_path / "a" / "mean.tif"))
    # --nwb names the recording
    stack = copy(raw, tmp_path / "b" / "rec.tif")
    refused(tmp_path / "b" / "out", stack, "--nwb", str(stack))
    # --white is DIR/traces.png, --grid is DIR/traces.json
    white = copy(raw, tmp_path / "c" / "traces.png")
    refused(tmp_path / "c", raw, grid_flag=("--white", str(white)))
    refused(
        tmp_path / "d", raw, grid_flag=("--grid", str(copy(grid, tmp_path / "d" / "traces.json")))
    )
    # --optics and --dark
    toml = tmp_path / "e" / "cells.csv"
    toml.parent.mkdir()
    toml.write_text("preset = 'song2020'\n")
    refused(tmp_path / "e", raw, "--optics", str(toml))
    refused(tmp_path / "f", raw, "--dark", str(copy(raw, tmp_path / "f" / "mean.tif")))
    # the NWB metadata is DIR/traces.json, or the --nwb file itself
    m = tmp_path / "g" / "traces.json"
    m.parent.mkdir()
    m.write_text(json.dumps(meta))
    refused(tmp_path / "g", raw, "--nwb", str(tmp_path / "g.nwb"), "--nwb-metadata", str(m))
    m = tmp_path / "h.json"
    m.write_text(json.dumps(meta))
    refused(tmp_path / "h", raw, "--nwb", str(m), "--nwb-metadata", str(m))


def test_nwb_metadata_is_refused_without_nwb_and_read_before_work(recording, tmp_path, capsys):
    pytest.importorskip("pynwb")
    m = tmp_path / "m.json"
    m.write_text(json.dumps({"session_description": "s"}))
    assert _traces(recording, tmp_path / "a", "raw.tif", "--nwb-metadata", str(m)) == 2
    assert "give --nwb FILE" in _one_line(capsys) and not (tmp_path / "a").exists()
    m.write_text(json.dumps({"session_description": "s", "subjekt": {}}))
    nwb = ("--nwb", str(tmp_path / "x.nwb"))
    assert _traces(recording, tmp_path / "b", "raw.tif", *nwb, "--nwb-metadata", str(m)) == 2
    assert "subjekt" in _one_line(capsys) and not (tmp_path / "b").exists()
    missing = str(tmp_path / "missing.yaml")
    assert _traces(recording, tmp_path / "c", "raw.tif", *nwb, "--nwb-metadata", missing) == 2
    assert "missing.yaml" in _one_line(capsys) and not (tmp_path / "c").exists()


def _as_ome_zarr(rec, path):
    """raw.tif as an OME-Zarr image (NGFF 0.5, axes t, c, y, x; a frame per chunk)."""
    zarr = pytest.importorskip("zarr")
    with lio.FrameSource(rec / "raw.tif") as src:
        group = zarr.open_group(str(path), mode="w", zarr_format=3)
        arr = group.create_array(
            "0",
            shape=(len(src), 1, *src.info.shape),
            chunks=(1, 1, *src.info.shape),
            dtype=np.uint16,
        )
        for i in range(len(src)):
            arr[i, 0] = src[i].astype(np.uint16)
    group.attrs["ome"] = {
        "version": "0.5",
        "multiscales": [
            {
                "axes": [
                    {"name": "t", "type": "time"},
                    {"name": "c", "type": "channel"},
                    {"name": "y", "type": "space"},
                    {"name": "x", "type": "space"},
                ],
                "datasets": [
                    {
                        "path": "0",
                        "coordinateTransformations": [
                            {"type": "scale", "scale": [1.0, 1.0, 1.0, 1.0]}
                        ],
                    }
                ],
            }
        ],
    }
    return path


def test_an_ome_zarr_recording_with_a_missing_chunk_and_its_nwb_file(recording, tmp_path):
    pynwb = pytest.importorskip("pynwb")
    path = _as_ome_zarr(recording, tmp_path / "raw.ome.zarr")
    (path / "0" / "c" / str(BAD_BLANK) / "0" / "0" / "0").unlink()  # Zarr reads it as 0
    out, nwb = tmp_path / "tr", tmp_path / "cells.nwb"
    meta = tmp_path / "session.json"
    session = {
        "session_description": "spontaneous activity of four simulated cells",
        "experimenter": ["Doe, Jane"],
        "institution": "Example Institute",
        "lab": "Light-field lab",
        "keywords": ["light-field microscopy"],
        "subject": {"subject_id": "sim-1", "species": "Danio rerio", "sex": "U", "age": "P6D"},
    }
    meta.write_text(json.dumps(session))
    assert _traces(recording, out, path, "--nwb", str(nwb), "--nwb-metadata", str(meta)) == 0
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
        assert f.session_description == session["session_description"]
        assert list(f.experimenter) == session["experimenter"] and f.lab == session["lab"]
        assert f.institution == session["institution"]
        assert list(f.keywords[:]) == session["keywords"]
        for k, v in session["subject"].items():
            assert getattr(f.subject, k) == v, k
    assert pynwb.validate(path=str(nwb)) == []
    try:
        import nwbinspector
    except ImportError:
        return
    critical = [
        m
        for m in nwbinspector.inspect_nwbfile(nwbfile_path=str(nwb))
        if m.importance == nwbinspector.Importance.CRITICAL
    ]
    assert critical == [], critical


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


# ----------------------------------------------------------------------------- dask, --resume
def _one_line(capsys) -> str:
    """The one error line on standard error (``warning:`` lines, e.g. the assumed camera's,
    may come before it)."""
    err = [
        ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("warning:")
    ]
    assert len(err) == 1 and err[0].startswith("lfmloc: error:"), err
    return err[0]


def _same_traces(a, b, rtol=1e-4):
    """traces.csv of two runs: the same frames, NaN rows and values within rtol."""
    ta, tb = lio.read_table(a / "traces.csv"), lio.read_table(b / "traces.csv")
    assert list(ta) == list(tb)
    assert np.array_equal(ta["frame"], np.arange(N_FRAMES))
    assert np.array_equal(tb["frame"], np.arange(N_FRAMES))
    for k in list(ta)[1:]:
        assert np.all(np.isnan(ta[k][[BAD_BLANK, BAD_SHAPE]]))
        np.testing.assert_allclose(tb[k], ta[k], rtol=rtol, atol=0, equal_nan=True)
        assert np.isnan(tb[k]).sum() == 2


def test_dask_local_cluster_gives_the_serial_traces(recording, serial_bad, tmp_path):
    pytest.importorskip("distributed")  # in the dev extra, so CI runs this
    out = tmp_path / "dask"
    assert (
        _traces(recording, out, "bad.tif", "--chunk-frames", str(CHUNK), "--dask", "local:2") == 0
    )
    _same_traces(serial_bad, out)
    for name in ("cells.csv", "dff.csv"):
        assert (out / name).read_bytes() == (serial_bad / name).read_bytes(), name
    side, ref = lio.read_json(out / "traces.json"), lio.read_json(serial_bad / "traces.json")
    assert side["complete"] and side["frames_done"] == N_FRAMES
    assert side["failed_frames"] == ref["failed_frames"]  # both bad frames, in frame order
    assert side["dask"] == {"address": "local:2", "workers": 2} and ref["dask"] is None
    assert side["nnls_active_set_frames"] == ref["nnls_active_set_frames"]


def test_dask_scheduler_address_with_threaded_workers(recording, serial_bad, tmp_path):
    """tcp://: a running scheduler, one worker of two threads (each thread its own open
    recording); the same traces."""
    LocalCluster = pytest.importorskip("distributed").LocalCluster

    with LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, protocol="tcp", dashboard_address=None
    ) as cluster:
        out = tmp_path / "tcp"
        assert cluster.scheduler_address.startswith("tcp://")
        assert (
            _traces(
                recording,
                out,
                "bad.tif",
                "--chunk-frames",
                "4",
                "--dask",
                cluster.scheduler_address,
            )
            == 0
        )
    _same_traces(serial_bad, out)


def test_dask_refusals_come_before_the_work(recording, tmp_path, capsys, monkeypatch):
    from lfmloc.traces import cluster

    out = tmp_path / "d"
    for address, words in (
        ("local:x", "local:N must be a whole number"),
        ("local:0", "local:N must be a whole number"),
        ("127.0.0.1:8786", "tcp://HOST:PORT"),
    ):
        assert _traces(recording, out, "raw.tif", "--dask", address) == 2
        assert words in _one_line(capsys)
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 0.5)
    assert _traces(recording, out, "raw.tif", "--dask", "tcp://127.0.0.1:9") == 2
    assert "no dask scheduler answered" in _one_line(capsys)
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if it were not installed
    assert _traces(recording, out, "raw.tif", "--dask", "local:2") == 2
    assert "pip install 'lfmloc[dask]'" in _one_line(capsys)
    assert not out.exists()  # every refusal before the localization wrote anything


def test_a_server_that_accepts_and_never_answers_is_refused_in_time(
    recording, tmp_path, capsys, monkeypatch
):
    import socket
    import threading
    import time

    pytest.importorskip("distributed")
    from lfmloc.traces import cluster

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    held = []  # the connections accepted, never answered

    def accept() -> None:
        while True:
            try:
                held.append(server.accept()[0])
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 2.0)
    address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
    out = tmp_path / "d"
    t0 = time.perf_counter()
    try:
        assert _traces(recording, out, "raw.tif", "--dask", address) == 2
    finally:
        server.close()
        for c in held:
            c.close()
    assert time.perf_counter() - t0 < 30
    line = _one_line(capsys)
    assert address in line and "no dask scheduler answered within 2 s" in line
    assert "start one" in line and not out.exists()


def test_the_dask_refusal_shows_only_what_is_about_the_connection():
    from lfmloc.traces.cluster import _connection_detail

    refused = ConnectionRefusedError(111, "Connection refused")
    assert "Connection refused" in _connection_detail(refused)
    # a timeout repeats the message; what a server that is not a scheduler sends back fails
    # in ways that say nothing about the connection
    assert _connection_detail(OSError("Timed out trying to connect to tcp://h:1 after 2 s")) == ""
    assert _connection_detail(TimeoutError()) == ""
    assert _connection_detail(MemoryError("Unable to allocate 3.07 EiB for an array")) == ""
    assert _connection_detail(ValueError("bad frame header")) == ""


def test_the_core_imports_without_dask():
    code = (
        "import sys; sys.modules['distributed'] = sys.modules['dask'] = None\n"
        "import lfmloc.cli, lfmloc.traces, lfmloc.traces.chunks, lfmloc.cli.traces\n"
        "from lfmloc.cli import build_parser\n"
        "a = build_parser().parse_args(['traces', 's.tif', '--out', 'o', '--dask', 'local:2'\n"
        "                               ])\n"
        "assert a.dask == 'local:2'\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_chunks_finishing_in_any_order_are_written_in_frame_order():
    rng = np.random.default_rng(1)
    spans = chunk_starts(5, 47, 6)
    assert spans[0] == (5, 11) and spans[-1] == (41, 47)
    rs = [ChunkTraces(s, np.full((e - s, 2), float(s))) for s, e in spans]
    order = rng.permutation(len(rs))
    got = list(in_order([rs[k] for k in order], 5))
    assert [r.start for r in got] == [s for s, _ in spans]
    with pytest.raises(RuntimeError, match="never arrived"):
        list(in_order(rs[:2] + rs[3:], 5))


def test_a_task_reads_its_own_frames_and_says_when_it_cannot(recording, tmp_path):
    from lfmloc.errors import InputError
    from lfmloc.traces.chunks import read_chunk

    block = read_chunk(recording / "bad.tif", 30, 33)
    assert isinstance(block[1], InputError) and "200 x 256" in str(block[1])
    with lio.FrameSource(recording / "bad.tif") as src:
        assert np.array_equal(block[0], src[30]) and np.array_equal(block[2], src[32])
    with pytest.raises(InputError, match="every dask worker must see the recording"):
        read_chunk(tmp_path / "elsewhere.tif", 0, 4)
    with pytest.raises(InputError, match="was the recording changed"):
        read_chunk(recording / "bad.tif", 48, 52)


def test_resume_continues_an_interrupted_run(recording, serial_bad, tmp_path, capsys, monkeypatch):
    import lfmloc.localize
    import lfmloc.traces.chunks as tc

    out = tmp_path / "tr"
    args = ("bad.tif", "--chunk-frames", str(CHUNK))
    real, calls = tc.demix_chunk, []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) > 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    # an NWB file from before, to be replaced by this run (--force), which is interrupted
    nwb = tmp_path / "cells.nwb"
    nwb.write_bytes(b"an earlier run's file")
    with monkeypatch.context() as m:
        m.setattr(tc, "demix_chunk", interrupted)
        assert _traces(recording, out, *args, "--nwb", str(nwb), "--force") == 130
    assert nwb.read_bytes() == b"an earlier run's file"  # written only at the end
    assert "--resume continues" in capsys.readouterr().err
    side = lio.read_json(out / "traces.json")
    assert not side["complete"] and side["frames_done"] == 2 * CHUNK
    assert [f["frame"] for f in side["failed_frames"]] == [BAD_BLANK]
    written = (out / "traces.csv").read_bytes()
    assert written.count(b"\n") == 1 + 2 * CHUNK
    # a crash while a row was being written leaves a line cut short
    with open(out / "traces.csv", "ab") as fh:
        fh.write(b"16,4113")
    torn = (out / "traces.csv").read_bytes()

    # refused, one line each, nothing changed
    assert _traces(recording, out, *args, "--resume", "--solver", "fista") == 2
    msg = _one_line(capsys)
    assert "other settings" in msg and "solver" in msg
    assert _traces(recording, out, "raw.tif", "--chunk-frames", str(CHUNK), "--resume") == 2
    assert "was of" in _one_line(capsys)
    assert _traces(recording, out, *args, "--resume", "--force") == 2
    assert "give one of the two" in _one_line(capsys)
    assert (out / "traces.csv").read_bytes() == torn

    # a sidecar written before the optics had their depth-uncertainty fields resumes too
    old = lio.read_json(out / "traces.json")
    for k in ("depth_offset_sig_um", "depth_scale_sig_rel"):
        del old["optics"][k]
    lio.write_json(out / "traces.json", old, overwrite=True)

    def no_localization(*a, **k):
        raise AssertionError("--resume localized again")

    with monkeypatch.context() as m:
        m.setattr(lfmloc.localize, "localize", no_localization)
        m.setattr(lfmloc.traces.summary, "summarize", no_localization)
        assert _traces(recording, out, *args, "--resume", "--spikes", "--nwb", str(nwb)) == 0
    capsys.readouterr()
    assert nwb.read_bytes()[:8] == b"\x89HDF\r\n\x1a\n"  # the resumed run wrote its NWB file
    import pynwb

    spikes = lio.read_table(out / "spikes.csv")
    with pynwb.NWBHDF5IO(str(nwb), "r") as io:  # --spikes --nwb: the spikes in the file too
        ophys = io.read().processing["ophys"]
        got = ophys["Deconvolved"]["spikes"].data[:]
        tr = ophys["Fluorescence"]["traces"].data[:]
    want = np.column_stack([spikes[c] for c in spikes if c != "frame"])
    assert np.array_equal(got, want, equal_nan=True) and np.nansum(want) > 0
    assert np.isnan(tr[BAD_BLANK]).all() and np.isfinite(tr[0]).all()
    assert not list(out.glob(".lfmloc-traces-*"))  # the memory-mapped tables are removed
    # the resumed run's outputs are those of the run that was never interrupted (the spikes
    # from every frame's trace, the rows kept and the new)
    for name in ("traces.csv", "dff.csv", "cells.csv", "spikes.csv"):
        assert (out / name).read_bytes() == (serial_bad / name).read_bytes(), name
    assert (out / "traces.csv").read_bytes().startswith(written)
    side, ref = lio.read_json(out / "traces.json"), lio.read_json(serial_bad / "traces.json")
    assert side["complete"] and side["resumed_at_frames"] == [2 * CHUNK]
    assert side["failed_frames"] == ref["failed_frames"]
    assert _traces(recording, out, *args, "--resume") == 2
    assert "is complete" in _one_line(capsys)
    assert _traces(recording, tmp_path / "empty", *args, "--resume") == 2
    assert "nothing to resume" in _one_line(capsys)


# ----------------------------------------------------------------------------- bounded dF/F
def test_dff_is_written_as_chunks_finish_and_resumes_bit_for_bit(recording, tmp_path, monkeypatch):
    """A baseline window shorter than the recording: dff.csv grows during the run (a lag of
    half the window), holds the whole-array dff() of traces.csv (failed frames, both ends),
    and an interrupted run resumed from the tail of its tables gives the same bytes."""
    import importlib

    import lfmloc.traces.chunks as tc

    tdff = importlib.import_module("lfmloc.traces.dff")  # the module, not lfmloc.traces.dff()
    monkeypatch.setattr(tdff, "DFF_BLOCK_FRAMES", 4)  # blocks of the window (11 frames)
    args = ("bad.tif", "--chunk-frames", str(CHUNK), "--baseline-window-s", "0.5")
    ref = tmp_path / "ref"
    real, lines = tc.demix_chunk, []

    def counting(*a, **k):
        p = ref / "dff.csv"
        lines.append(p.read_bytes().count(b"\n") if p.exists() else 0)
        return real(*a, **k)

    with monkeypatch.context() as m:
        m.setattr(tc, "demix_chunk", counting)
        assert _traces(recording, ref, *args) == 0
    # rows of dF/F were on disk before the last chunk was demixed, behind the traces
    assert 1 < lines[-1] < 1 + N_FRAMES - CHUNK
    traces = lio.read_table(ref / "traces.csv")
    got = lio.read_table(ref / "dff.csv")
    cols = [c for c in traces if c != "frame"]
    x = np.column_stack([traces[c] for c in cols])
    want = lio.as_written(tdff.dff(x, 20.0, window_s=0.5))
    assert np.array_equal(np.column_stack([got[c] for c in cols]), want, equal_nan=True)
    assert np.isnan(want[[BAD_BLANK, BAD_SHAPE]]).all() and np.isfinite(want[0]).all()
    assert np.isfinite(want[-1]).all() and np.nanstd(want) > 0.01

    out, calls = tmp_path / "tr", []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) > 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    with monkeypatch.context() as m:
        m.setattr(tc, "demix_chunk", interrupted)
        assert _traces(recording, out, *args) == 130
    side = lio.read_json(out / "traces.json")
    assert side["frames_done"] == 3 * CHUNK
    assert 0 < side["dff_frames_done"] < side["frames_done"]  # written with a lag
    assert (out / "dff.csv").read_bytes().count(b"\n") == 1 + side["dff_frames_done"]
    with open(out / "dff.csv", "ab") as fh:  # rows written after the progress was recorded
        fh.write(b"99,1,2,3,4\n")
    assert _traces(recording, out, *args, "--resume") == 0
    for name in ("traces.csv", "dff.csv"):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name
    assert lio.read_json(out / "traces.json")["dff_frames_done"] == N_FRAMES


def test_the_figure_bins_a_long_recording():
    from lfmloc.traces.outputs import Binned

    rng = np.random.default_rng(1)
    x = rng.normal(100, 10, (1000, 3))
    x[10:13] = np.nan
    short, long = Binned(1000, 3, most=1000), Binned(1000, 3, most=300)
    for s in range(0, 1000, 64):
        short.add_traces(x[s : s + 64])
        long.add_traces(x[s : s + 64])
    assert np.array_equal(short.traces(), x, equal_nan=True)  # bins of one frame: the frames
    assert long.k == 4 and long.traces().shape == (250, 3)
    assert np.allclose(long.traces()[4], x[16:20].mean(0))
    assert np.allclose(long.traces()[3], x[13:16].mean(0))  # NaN frames left out of the mean


# ----------------------------------------------------------------------------- the library
def _opened(rec, stack="raw.tif"):
    from lfmloc import Microscope
    from lfmloc.data import open_data
    from lfmloc.traces import TracesSettings

    settings = TracesSettings(
        localize=Settings(depth_min_um=-12.0, depth_max_um=12.0), chunk_frames=CHUNK
    )
    data = open_data(
        rec / stack,
        Microscope.preset("song2020"),
        settings.localize,
        grid=rec / "grid.json",
        camera={"offset_adu": 100.0},
    )
    return data, settings


def _table(path):
    t = lio.read_table(path)
    return np.column_stack([t[c] for c in t if c != "frame"])


def test_extract_traces_in_memory_are_the_tables_of_the_written_run(recording, serial_bad):
    """The library's run of the same recording and settings: in memory it holds what the
    command wrote (cells, traces, dF/F, spikes), whatever the chunks' size."""
    from dataclasses import replace

    from lfmloc.traces import extract_traces

    data, settings = _opened(recording, "bad.tif")
    with data:
        raw = np.stack(
            [
                np.asarray(data.frames[i]) if i != BAD_SHAPE else np.zeros(data.shape, np.uint16)
                for i in range(N_FRAMES)
            ]
        )
    optics, grid, camera = data.optics, data.grid, data.camera
    res = extract_traces(
        raw, replace(settings, spikes=0.4), optics=optics, grid=grid, camera=camera
    )
    assert res.complete and not res.files and res.traces.shape == (N_FRAMES, res.n_cells)
    written = lio.read_table(serial_bad / "cells.csv")
    for k, v in res.cells.items():  # the table holds 6 digits
        np.testing.assert_array_equal(lio.as_written(v), written[k], err_msg=k)
    assert len(res.footprints) == res.n_cells
    assert [f["frame"] for f in res.failed_frames] == [BAD_BLANK, BAD_SHAPE]
    assert np.array_equal(res.traces, _table(serial_bad / "traces.csv"), equal_nan=True)
    assert np.array_equal(res.dff, _table(serial_bad / "dff.csv"), equal_nan=True)
    np.testing.assert_allclose(
        res.spikes, _table(serial_bad / "spikes.csv"), rtol=1e-5, atol=1e-3, equal_nan=True
    )
    # the recording in one chunk: the traces of its chunks concatenated
    whole = extract_traces(
        raw, replace(settings, chunk_frames=N_FRAMES), optics=optics, grid=grid, camera=camera
    )
    np.testing.assert_allclose(whole.traces, res.traces, rtol=1e-5, equal_nan=True)


def test_extract_traces_stops_when_asked_and_resumes_to_the_same_tables(
    recording, serial_bad, tmp_path
):
    from dataclasses import replace

    from lfmloc.traces import extract_traces

    data, settings = _opened(recording, "bad.tif")
    settings = replace(settings, spikes=0.4)
    asked, lines = [], []
    res = extract_traces(
        data,
        settings,
        out_dir=tmp_path / "tr",
        log=lines.append,
        should_stop=lambda: asked.append(1) or len(asked) >= 2,
    )
    assert not res.complete and res.traces is None
    side = lio.read_json(tmp_path / "tr" / "traces.json")
    assert not side["complete"] and side["frames_done"] == 2 * CHUNK
    assert any("cells in the mean image" in line for line in lines)
    data, _ = _opened(recording, "bad.tif")
    res = extract_traces(data, settings, out_dir=tmp_path / "tr", resume=True)
    assert res.complete and res.sidecar["resumed_at_frames"] == [2 * CHUNK]
    for name in ("cells.csv", "traces.csv", "dff.csv", "spikes.csv"):
        assert (tmp_path / "tr" / name).read_bytes() == (serial_bad / name).read_bytes(), name
    assert set(res.files) >= {"traces.csv", "dff.csv", "traces.png", "spikes.csv"}


def test_traces_settings_are_checked_and_give_the_flags_defaults():
    from lfmloc.cli import build_parser
    from lfmloc.cli.traces import traces_settings
    from lfmloc.errors import InputError
    from lfmloc.traces import TracesSettings

    flags = build_parser().parse_args(["traces", "s.tif", "--out", "o"])
    assert traces_settings(flags) == TracesSettings()
    for bad in (
        dict(solver="lsq"),
        dict(chunk_frames=0),
        dict(frame_rate_hz=0.0),
        dict(summary="median-ish"),
        dict(spikes=-1.0),
    ):
        with pytest.raises(InputError):
            TracesSettings(**bad)
