"""``lfmloc export``: ThunderSTORM CSV and DECODE HDF5 written through the command line and
read back with the csv module and h5py, value by value against cells.csv."""

import csv
import math
import sys
from decimal import Decimal

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfmloc import io as lio
from lfmloc.cli import main

h5py = pytest.importorskip("h5py")

TS_HEADER = [
    "id",
    "frame",
    "x [nm]",
    "y [nm]",
    "z [nm]",
    "intensity [photon]",
    "uncertainty_xy [nm]",
    "uncertainty_z [nm]",
]
#: The keywords of DECODE's ``EmitterSet(...)``, which its ``load`` fills from ``data/*`` and
#: ``meta`` attributes: anything else there would break DECODE's loader.
DECODE_DATA = {
    "xyz",
    "phot",
    "frame_ix",
    "id",
    "prob",
    "bg",
    "xyz_cr",
    "phot_cr",
    "bg_cr",
    "xyz_sig",
    "phot_sig",
    "bg_sig",
}
DECODE_META = {"xy_unit", "px_size"}


def _cells(n=7, frames=True, sigmas=True, seed=3):
    """A table as ``lfmloc localize`` writes it (its columns, its 6-digit text)."""
    rng = np.random.default_rng(seed)
    cols = {}
    if frames:
        cols["frame"] = np.sort(rng.integers(0, 4, n))
    cols.update(
        x_um=rng.uniform(-180, 180, n),
        y_um=rng.uniform(-180, 180, n),
        z_um=rng.uniform(-60, 60, n),
        brightness=rng.uniform(2e4, 1e5, n),
        score=rng.uniform(5, 200, n),
    )
    if sigmas:
        cols.update(
            x_sig_um=rng.uniform(0.01, 0.5, n),
            y_sig_um=rng.uniform(0.01, 0.5, n),
            z_sig_um=rng.uniform(0.05, 2, n),
            brightness_sig=rng.uniform(100, 900, n),
            explained=rng.uniform(0, 1, n),
            model_radius_um=np.full(n, 5.0),
            split_x_um=rng.normal(0, 0.1, n),
            split_y_um=rng.normal(0, 0.1, n),
            split_z_um=rng.normal(0, 0.5, n),
        )
    cols["x_um"][0] = 12.3456  # 12.3456 * 1000 == 12345.599999999999 in floats
    return cols


def _write_cells(path, **kw):
    lio.write_table(path, _cells(**kw))
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))  # the text of every value, as written


def _export(src, to, out, *extra):
    return main(["export", str(src), "--to", to, "--out", str(out), *extra])


def _one_error_line(capsys) -> str:
    """The one error line on standard error (warnings said before it are separate lines)."""
    err = [
        ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("warning: ")
    ]
    assert len(err) == 1 and err[0].startswith("lfmloc: error:"), err
    return err[0]


def _nm(text: str) -> Decimal:
    """The exact nm value of an um value's text."""
    return Decimal(text) * 1000


# ----------------------------------------------------------------------------- ThunderSTORM
def test_thunderstorm_csv_holds_every_value_of_cells_csv(tmp_path, capsys):
    src, out = tmp_path / "cells.csv", tmp_path / "ts.csv"
    rows = _write_cells(src)
    assert _export(src, "thunderstorm", out) == 0
    assert "wrote" in capsys.readouterr().out
    assert out.read_text().splitlines()[0] == ",".join(f'"{h}"' for h in TS_HEADER)
    with open(out, newline="") as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == TS_HEADER
        got = list(reader)
    assert len(got) == len(rows) == 7
    for i, (ts, cell) in enumerate(zip(got, rows, strict=True)):
        assert int(ts["id"]) == i + 1  # ThunderSTORM counts molecules from 1
        assert int(ts["frame"]) == int(cell["frame"]) + 1  # and frames from 1
        for axis in "xyz":  # um -> nm: exactly 1000 times the number in cells.csv
            assert Decimal(ts[f"{axis} [nm]"]) == _nm(cell[f"{axis}_um"])
        assert float(ts["intensity [photon]"]) == float(cell["brightness"])
        assert Decimal(ts["uncertainty_z [nm]"]) == _nm(cell["z_sig_um"])
        rms = math.sqrt((float(cell["x_sig_um"]) ** 2 + float(cell["y_sig_um"]) ** 2) / 2)
        assert math.isclose(float(ts["uncertainty_xy [nm]"]), 1000 * rms, rel_tol=1e-12)
    assert got[0]["x [nm]"] == "12345.6"


def test_a_single_frame_table_is_frame_1_in_thunderstorm_and_0_in_decode(tmp_path, capsys):
    src = tmp_path / "cells.csv"
    _write_cells(src, n=3, frames=False)
    assert _export(src, "thunderstorm", tmp_path / "ts.csv") == 0
    assert _export(src, "decode", tmp_path / "d.h5") == 0
    with open(tmp_path / "ts.csv", newline="") as fh:
        assert [r["frame"] for r in csv.DictReader(fh)] == ["1", "1", "1"]
    with h5py.File(tmp_path / "d.h5", "r") as f:
        assert f["data/frame_ix"][:].tolist() == [0, 0, 0]


# ----------------------------------------------------------------------------- DECODE
def test_decode_h5_holds_every_value_of_cells_csv(tmp_path, capsys):
    src, out = tmp_path / "cells.csv", tmp_path / "emitters.h5"
    rows = _write_cells(src)
    assert _export(src, "decode", out) == 0
    n = len(rows)

    def exact(col):
        return np.array([float(_nm(r[col])) for r in rows])

    def plain(col):
        return np.array([float(r[col]) for r in rows])

    with h5py.File(out, "r") as f:
        # DECODE's layout: what its EmitterSet.load reads, and nothing it would choke on
        assert set(f) == {"meta", "decode", "data", "lfmloc"}
        assert set(f["data"]) <= DECODE_DATA and set(f["meta"].attrs) <= DECODE_META
        assert f["meta"].attrs["xy_unit"] == "nm"
        d = {k: f["data"][k][()] for k in f["data"]}
        units = {k: f["data"][k].attrs["unit"] for k in f["data"]}
        extra = {k: f["lfmloc"][k][()] for k in f["lfmloc"]}
        attrs = dict(f["lfmloc"].attrs)
    assert d["xyz"].shape == d["xyz_sig"].shape == (n, 3)
    assert d["phot"].shape == d["phot_sig"].shape == d["frame_ix"].shape == (n,)
    assert d["frame_ix"].dtype == np.int64 and d["id"].tolist() == list(range(n))
    for j, axis in enumerate("xyz"):
        np.testing.assert_array_equal(d["xyz"][:, j], exact(f"{axis}_um"))
        np.testing.assert_array_equal(d["xyz_sig"][:, j], exact(f"{axis}_sig_um"))
    # the factor is 1000; the exact decimal shift differs from the float product in the last bit
    np.testing.assert_allclose(d["xyz"][:, 0], plain("x_um") * 1000, rtol=2e-16, atol=0)
    np.testing.assert_array_equal(d["phot"], plain("brightness"))
    np.testing.assert_array_equal(d["phot_sig"], plain("brightness_sig"))
    np.testing.assert_array_equal(d["frame_ix"], plain("frame").astype(int))  # DECODE: from 0
    assert units["xyz"] == units["xyz_sig"] == "nm" and units["phot"] == "photon"
    assert attrs["z_unit"] == "nm" and attrs["source"] == str(src)
    for col in ("score", "explained", "model_radius_um", "split_x_um", "split_z_um"):
        np.testing.assert_array_equal(extra[col], plain(col))


def test_an_empty_table_exports_no_rows(tmp_path, capsys):
    src = tmp_path / "cells.csv"
    src.write_text("x_um,y_um,z_um,brightness,score,x_sig_um,y_sig_um,z_sig_um,brightness_sig\n")
    assert _export(src, "thunderstorm", tmp_path / "ts.csv") == 0
    assert _export(src, "decode", tmp_path / "d.h5") == 0
    assert len((tmp_path / "ts.csv").read_text().splitlines()) == 1
    with h5py.File(tmp_path / "d.h5", "r") as f:
        assert f["data/xyz"].shape == (0, 3)


# ----------------------------------------------------------------------------- missing sigmas
def test_missing_sigmas_are_nan_with_a_warning(tmp_path, capsys):
    src = tmp_path / "paper.csv"  # as localize --paper / --no-refine writes it
    rows = _write_cells(src, n=4, sigmas=False)
    assert _export(src, "thunderstorm", tmp_path / "ts.csv") == 0
    out = capsys.readouterr().err
    assert "warning:" in out and "x_sig_um" in out and "brightness_sig" in out
    with open(tmp_path / "ts.csv", newline="") as fh:
        got = list(csv.DictReader(fh))
    assert len(got) == 4
    assert all(r["uncertainty_xy [nm]"] == r["uncertainty_z [nm]"] == "NaN" for r in got)
    assert [Decimal(r["x [nm]"]) for r in got] == [_nm(r["x_um"]) for r in rows]
    assert _export(src, "decode", tmp_path / "d.h5") == 0
    assert "warning:" in capsys.readouterr().err
    with h5py.File(tmp_path / "d.h5", "r") as f:
        assert f["data/xyz_sig"].shape == (4, 3) and np.all(np.isnan(f["data/xyz_sig"][()]))
        assert np.all(np.isnan(f["data/phot_sig"][()]))


def test_a_truth_table_exports_too(tmp_path, capsys):
    src = tmp_path / "truth.csv"  # lfmloc simulate's columns
    lio.write_table(
        src,
        {
            "x_um": np.array([1.0, -2.5]),
            "y_um": np.array([0.5, 3.0]),
            "z_um": np.array([-10.0, 12.0]),
            "radius_um": np.array([5.0, 5.0]),
            "brightness": np.array([3e4, 5e4]),
        },
    )
    assert _export(src, "decode", tmp_path / "t.h5") == 0
    with h5py.File(tmp_path / "t.h5", "r") as f:
        np.testing.assert_array_equal(f["data/xyz"][:, 2], [-10000.0, 12000.0])
        np.testing.assert_array_equal(f["lfmloc/radius_um"][()], [5.0, 5.0])


# ----------------------------------------------------------------------------- refusals
@pytest.mark.parametrize("to, name", [("thunderstorm", "ts.csv"), ("decode", "d.h5")])
def test_an_existing_output_is_refused_untouched_unless_forced(tmp_path, capsys, to, name):
    src, out = tmp_path / "cells.csv", tmp_path / name
    _write_cells(src)
    out.write_bytes(b"a user's file")
    assert _export(src, to, out) == 2
    line = _one_error_line(capsys)
    assert "exists" in line and "--force" in line
    assert out.read_bytes() == b"a user's file"
    assert _export(src, to, out, "--force") == 0
    assert out.read_bytes() != b"a user's file"


def test_bad_inputs_and_outputs_are_one_line_errors_before_any_work(tmp_path, capsys):
    src = tmp_path / "cells.csv"
    _write_cells(src)
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    nonfinite = tmp_path / "nan.csv"
    nonfinite.write_text("x_um,y_um,z_um,brightness\n1,2,nan,4\n")
    badframe = tmp_path / "frame.csv"
    badframe.write_text("frame,x_um,y_um,z_um,brightness\n1.5,1,2,3,4\n")
    (tmp_path / "dir.csv").mkdir()
    cases = [
        (tmp_path / "missing.csv", "thunderstorm", tmp_path / "a.csv", "does not exist"),
        (other, "decode", tmp_path / "b.h5", "not a cells table"),
        (nonfinite, "thunderstorm", tmp_path / "c.csv", "not finite"),
        (badframe, "thunderstorm", tmp_path / "d.csv", "not a whole number"),
        (src, "thunderstorm", tmp_path / "no" / "such" / "e.csv", "does not exist"),
        (src, "thunderstorm", tmp_path / "f.h5", "written as .csv"),
        (src, "decode", tmp_path / "g.csv", "written as .h5 or .hdf5"),
        (src, "thunderstorm", tmp_path / "dir.csv", "is a directory"),
    ]
    for inp, to, out, words in cases:
        assert _export(inp, to, out) == 2, (inp, out)
        assert words in _one_error_line(capsys), (inp, out, words)
        assert out.is_dir() or not out.exists()
    assert not (tmp_path / "no").exists()
    before = src.read_bytes()
    assert _export(src, "thunderstorm", src, "--force") == 2
    assert f"{src} is also an input" in _one_error_line(capsys)
    assert src.read_bytes() == before


def test_decode_without_h5py_names_the_extra(tmp_path, capsys, monkeypatch):
    src, out = tmp_path / "cells.csv", tmp_path / "d.h5"
    _write_cells(src)
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py now raises ImportError
    assert _export(src, "decode", out) == 2
    assert "pip install 'lfmloc[formats]'" in _one_error_line(capsys)
    assert not out.exists()
    assert _export(src, "thunderstorm", tmp_path / "ts.csv") == 0  # needs nothing extra


_cell = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 3), st.text(max_size=3)
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.lists(st.lists(_cell, min_size=0, max_size=5), max_size=4),
    st.sampled_from(
        [
            "x_um,y_um,z_um,brightness",
            "frame,x_um,y_um,z_um,brightness",
            "x_um,y_um,z_um,brightness,x_sig_um",
            "x_um,y_um",
            "",
        ]
    ),
    st.sampled_from([("thunderstorm", "o.csv"), ("decode", "o.h5")]),
)
def test_no_table_makes_export_crash(tmp_path, capsys, rows, header, fmt):
    src, out = tmp_path / "cells.csv", tmp_path / fmt[1]
    src.write_text("\n".join([header] + [",".join(map(str, r)) for r in rows]) + "\n")
    out.unlink(missing_ok=True)
    code = _export(src, fmt[0], out)
    assert code in (0, 2)
    err = capsys.readouterr().err
    if code == 2:
        assert err.startswith("lfmloc: error:") and len(err.strip().splitlines()) == 1
        assert not out.exists()
    else:
        assert out.exists()
