"""lfmloc.traces.nwb: what is written reads back through pynwb, where NWB readers look for it."""

import numpy as np
import pytest

from lfmloc.errors import InputError
from lfmloc.optics import Microscope

pynwb = pytest.importorskip("pynwb")

from lfmloc.traces.nwb import VOXEL_UM, write_nwb  # noqa: E402


def _cells():
    return {
        "id": np.array([3.0, 0.0, 7.0]),  # not 0..n-1: the ids are cells.csv's
        "x_um": np.array([-31.25, 4.5, 40.0]),
        "y_um": np.array([12.0, -8.75, 0.5]),
        "z_um": np.array([-20.5, 0.25, 33.0]),
        "z_sig_um": np.array([0.4, 0.2, 0.9]),
        "brightness": np.array([1.5e3, 2.5e3, 600.0]),
        "model_radius_um": np.array([5.0, 3.0, 1.0]),
    }


def test_cells_traces_and_dff_round_trip_and_the_masks_sit_on_the_cells(tmp_path, rng):
    cells = _cells()
    traces = rng.random((40, 3)) * 1e3
    traces[11] = np.nan  # a frame that could not be used
    dff = traces / 400.0 - 1.0
    path = tmp_path / "r.nwb"
    md = {
        "session_description": "three cells",
        "optics": Microscope.preset("song2020").to_dict(),
        "indicator": "GCaMP6s",
        "stack": "raw.tif",
    }
    spikes = np.where(rng.random((40, 3)) < 0.1, rng.random((40, 3)) * 300, 0.0)
    spikes[11] = np.nan
    write_nwb(path, cells, traces, dff, 12.5, md, spikes=spikes)
    with pynwb.NWBHDF5IO(str(path), "r") as io:
        f = io.read()
        sp = f.processing["ophys"]["Deconvolved"]["spikes"]
        assert sp.unit == "photons" and sp.rate == 12.5 and list(sp.rois.table.id[:]) == [3, 0, 7]
        assert np.array_equal(sp.data[:], spikes, equal_nan=True)
        assert f.session_description == "three cells" and f.session_start_time.tzinfo
        assert "stack" in f.notes and "optics" not in f.notes  # other keys kept as notes
        seg = f.processing["ophys"]["ImageSegmentation"]["cells"]
        table = seg.to_dataframe()
        assert list(table.index) == [3, 0, 7]
        for c in ("x_um", "y_um", "z_um", "z_sig_um", "brightness", "model_radius_um"):
            assert np.array_equal(table[c], cells[c]), c
        for name, want in (("Fluorescence", traces), ("DfOverF", dff)):
            [series] = f.processing["ophys"][name].roi_response_series.values()
            assert series.rate == 12.5 and series.starting_time == 0.0
            assert np.array_equal(series.data[:], want, equal_nan=True)
            assert list(series.rois.table.id[:]) == [3, 0, 7]
        plane = f.imaging_planes["light_field_volume"]
        assert plane.indicator == "GCaMP6s" and plane.optical_channel[0].emission_lambda == 520
        assert "NA 1 " in plane.device.description and "25x" in plane.device.description
        origin, spacing = np.asarray(plane.origin_coords), np.asarray(plane.grid_spacing)
        assert np.all(spacing == VOXEL_UM)
        for i in range(3):
            vox = np.array([list(v)[:3] for v in seg["voxel_mask"][i]], float)
            centres = origin + spacing * vox  # um, x y z
            p = np.array([cells["x_um"][i], cells["y_um"][i], cells["z_um"][i]])
            r = cells["model_radius_um"][i]
            dist = np.linalg.norm(centres - p, axis=1)
            assert np.all(dist <= max(r, np.sqrt(3) * VOXEL_UM / 2) + 1e-9)  # on the cell
            assert np.linalg.norm(centres.mean(axis=0) - p) < VOXEL_UM  # and around it
            assert (len(vox) > 40) == (r == 5.0)  # a ball of the radius, not one voxel
    assert pynwb.validate(path=str(path)) == []


def test_an_existing_file_is_kept_unless_overwrite_and_bad_input_writes_nothing(tmp_path):
    cells, t = _cells(), np.ones((5, 3))
    path = tmp_path / "r.nwb"
    path.write_text("a user's file")
    with pytest.raises(InputError, match="exists"):
        write_nwb(path, cells, t, t, 20.0)
    assert path.read_text() == "a user's file"
    write_nwb(path, cells, t, t, 20.0, overwrite=True)
    with pynwb.NWBHDF5IO(str(path), "r") as io:
        assert io.read().processing["ophys"]["Fluorescence"]["traces"].data.shape == (5, 3)
    other = tmp_path / "o.nwb"
    with pytest.raises(InputError, match=r"must both be \(n_frames, 3\)"):
        write_nwb(other, cells, np.ones((5, 2)), np.ones((5, 2)), 20.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.nwb"]  # no partial file left
