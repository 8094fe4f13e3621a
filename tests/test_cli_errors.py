"""Bad input on the command line: one-line errors before any work, nothing left behind,
recordings that survive a bad frame, and no traceback for any generated input."""

import json
import struct

import numpy as np
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.errors import InputError


@pytest.fixture
def simulated(cli_sim):
    return cli_sim


def _one_error_line(capsys) -> str:
    """The one error line on standard error (warnings said before it are separate lines)."""
    err = [
        ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("warning: ")
    ]
    assert len(err) == 1 and err[0].startswith("lfmloc: error:"), err
    return err[0]


def _localize(sim, out, *extra):
    return main(
        [
            "localize",
            str(sim / "raw.tif"),
            "--grid",
            str(sim / "grid.json"),
            "--out",
            str(out),
            "--depths-um",
            "-20",
            "20",
            "1",
            "--offset-adu",
            "100",
            "--quiet",
            *extra,
        ]
    )


# ----------------------------------------------------------------------------- outputs
def test_report_collision_is_found_before_anything_is_written(simulated, tmp_path, capsys):
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / "epis.png").write_bytes(b"a user's figure")
    cells = tmp_path / "cells.csv"
    assert _localize(simulated, cells, "--report", str(rep)) == 2
    assert "epis.png exists" in _one_error_line(capsys)
    assert not cells.exists() and not cells.with_suffix(".json").exists()
    assert (rep / "epis.png").read_bytes() == b"a user's figure"


def test_an_output_that_is_a_directory_is_named_as_such(simulated, tmp_path, capsys):
    d = tmp_path / "cells.csv"
    d.mkdir()
    assert _localize(simulated, d) == 2
    assert "is a directory" in _one_error_line(capsys)
    assert (
        main(
            [
                "dictionary",
                "--kind",
                "ray",
                "--depths-um",
                "-10",
                "10",
                "5",
                "--out",
                str(tmp_path / "d.npz"),
                "--png",
                str(d),
            ]
        )
        == 2
    )
    assert "is a directory" in _one_error_line(capsys)
    assert not (tmp_path / "d.npz").exists()


def test_an_unwritable_place_is_refused_first(simulated, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert _localize(simulated, blocker / "cells.csv") == 2
    assert "is a file, not a directory" in _one_error_line(capsys)


# ----------------------------------------------------------------------------- sizes
def _huge_tiff(path):
    tifffile.imwrite(path, np.zeros((8, 8), np.uint16))
    data = bytearray(path.read_bytes())
    with tifffile.TiffFile(path) as tif:
        tags = tif.pages[0].tags
        offsets = [tags[code].valueoffset for code in (256, 257)]
    for off in offsets:
        data[off : off + 4] = struct.pack("<I", 200000)
    path.write_bytes(bytes(data))


def test_a_tiff_claiming_a_huge_frame_is_refused_before_reading(tmp_path, capsys):
    p = tmp_path / "huge.tif"
    _huge_tiff(p)
    with pytest.raises(InputError, match="200000 x 200000"):
        lio.image_info(p)
    assert main(["calibrate", str(p), "--out", str(tmp_path / "g.json")]) == 2
    assert "200000 x 200000" in _one_error_line(capsys)


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--sensor-px", "100000"], "larger than lfmloc"),
        (["--depth-range-um", "500", "600"], "covers |z| <="),
        (["--radius-um", "500", "--depth-range-um", "-5", "5"], "covers |z| <="),
        (["--background-photons-per-px", "3"], "needs --scattering"),
        (["--brightness-photons", "5e4", "1e4"], "LOW <= HIGH"),
    ],
)
def test_simulate_refuses_what_it_cannot_do_before_computing(tmp_path, capsys, extra, match):
    out = tmp_path / "s"
    assert main(["simulate", "--out", str(out), "--quiet", "--n-cells", "1", *extra]) == 2
    assert match in _one_error_line(capsys)
    assert not out.exists()


def test_radius_bound_in_the_model():
    from lfmloc import forward
    from lfmloc.optics import Microscope

    with pytest.raises(InputError, match="larger than the balls"):
        forward.ball_weights(Microscope.preset(), np.arange(-5.0, 6.0), 5, 0, 0, 0, 500.0)


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--depths-um", "-5000", "5000", "1"], "depth planes"),
        (["--depths-um", "-300", "300", "5"], "covers |z| <="),
        (["--depths-um", "-20", "20", "0"], "STEP > 0"),
        (["--threshold", "1.5"], "between 0 and 1"),
        (["--offset-adu", "nan"], "finite"),
        (["--radius-um", "0"], "--kind point"),
        (["--radius-range-rel", "1.2", "1.6"], "LOW <= 1 <= HIGH"),
        (["--radius-range-rel", "0.5"], "expected 2 arguments"),
        (["--radius-range-rel", "0.5", "1.5", "--fixed-radius"], "give one of them"),
        (["--kind", "point", "--radius-range-rel", "0.5", "1.5"], "points have no radius"),
    ],
)
def test_localize_refuses_settings_before_any_work(simulated, tmp_path, capsys, extra, match):
    cells = tmp_path / "c.csv"
    code = None
    try:
        code = main(
            [
                "localize",
                str(simulated / "raw.tif"),
                "--grid",
                str(simulated / "grid.json"),
                "--out",
                str(cells),
                "--quiet",
                *extra,
            ]
        )
    except SystemExit as exc:  # argparse's own refusal of a value
        code = exc.code
    assert code == 2
    assert match in capsys.readouterr().err
    assert not cells.exists()


def test_seed_must_be_a_natural_number(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--out", str(tmp_path / "s"), "--seed", "-1"])
    assert exc.value.code == 2
    assert "--seed: '-1' must be >= 0" in capsys.readouterr().err


# ----------------------------------------------------------------------------- the data
def test_a_negative_frame_is_not_called_all_zero(simulated, tmp_path, capsys):
    raw = tifffile.imread(simulated / "raw.tif").astype(np.float32)
    neg = tmp_path / "neg.tif"
    tifffile.imwrite(neg, -raw)
    assert (
        main(
            [
                "localize",
                str(neg),
                "--grid",
                str(simulated / "grid.json"),
                "--out",
                str(tmp_path / "c.csv"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "no positive pixels" in _one_error_line(capsys)


def test_python_warnings_are_one_warning_line(simulated, tmp_path, capsys):
    """A library warning during a command (here: many pixels below a too-high offset) is
    printed as the CLI's own ``warning:`` line, not as Python's file:line and source."""
    assert _localize(simulated, tmp_path / "c.csv", "--offset-adu", "103") == 0
    out = capsys.readouterr()
    lines = [ln for ln in out.err.splitlines() if "below the camera offset" in ln]
    assert len(lines) == 1 and lines[0].startswith("warning: "), out.err
    assert "CameraWarning" not in out.err + out.out and ".py:" not in out.err + out.out


def test_a_frame_mostly_below_the_offset_is_refused(simulated, tmp_path, capsys):
    """An offset above most of the frame (photons would be negative) is refused in one line
    before any work, naming the fraction below and the frame's median."""
    assert _localize(simulated, tmp_path / "c.csv", "--offset-adu", "2000") == 2
    line = _one_error_line(capsys)
    assert "below the camera offset of 2000 ADU" in line and "median" in line
    assert not (tmp_path / "c.csv").exists()


def test_a_frame_without_cells_gives_an_empty_table_not_a_traceback(simulated, tmp_path, capsys):
    """A uniformly lit frame (the white image: micro-images, no cell) has no candidate at
    the noise-scaled threshold: localize writes the header and no rows; fit-psf says it
    found too few beads, in one line."""
    cells = tmp_path / "c.csv"
    assert (
        main(
            [
                "localize",
                str(simulated / "white.tif"),
                "--grid",
                str(simulated / "grid.json"),
                "--out",
                str(cells),
                "--depths-um",
                "-20",
                "20",
                "1",
                "--offset-adu",
                "100",
                "--split-aperture",
                "--quiet",
            ]
        )
        == 0
    )
    lines = cells.read_text().splitlines()
    assert len(lines) == 1 and "x_sig_um" in lines[0] and "split_z_um" in lines[0], lines
    capsys.readouterr()
    assert (
        main(
            [
                "fit-psf",
                str(simulated / "white.tif"),
                "--grid",
                str(simulated / "grid.json"),
                "--depths-um",
                "-20",
                "20",
                "1",
                "--offset-adu",
                "100",
                "--out",
                str(tmp_path / "f.toml"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "isolated beads" in _one_error_line(capsys)
    assert not (tmp_path / "f.toml").exists() and not (tmp_path / "f.json").exists()


def test_fit_psf_never_overwrites_its_inputs(simulated, tmp_path, capsys):
    grid = tmp_path / "grid.json"
    grid.write_bytes((simulated / "grid.json").read_bytes())
    before = grid.read_bytes()
    assert (
        main(
            [
                "fit-psf",
                str(simulated / "raw.tif"),
                "--grid",
                str(grid),
                "--out",
                str(tmp_path / "grid.toml"),
                "--force",
                "--quiet",
            ]
        )
        == 2
    )
    assert f"{grid} is also an input" in _one_error_line(capsys)
    assert grid.read_bytes() == before


def test_a_bad_grid_file_is_named(simulated, tmp_path, capsys):
    g = tmp_path / "grid.json"
    g.write_text(json.dumps({"pitch_px": [19.2], "rotation_deg": 0}))
    assert _localize(simulated, tmp_path / "c.csv", "--grid", str(g)) == 2
    assert str(g) in _one_error_line(capsys)


def test_views_and_localize_check_the_grid_against_the_optics(simulated, tmp_path, capsys):
    d = json.loads((simulated / "grid.json").read_text())
    d["pitch_px"] = [23.0, 23.0]
    g = tmp_path / "grid.json"
    g.write_text(json.dumps(d))
    assert (
        main(
            [
                "views",
                str(simulated / "raw.tif"),
                "--grid",
                str(g),
                "--out",
                str(tmp_path / "v.png"),
            ]
        )
        == 2
    )
    err = _one_error_line(capsys)
    assert "23.000 px" in err and "19.231" in err
    assert _localize(simulated, tmp_path / "c.csv", "--grid", str(g)) == 2
    assert "pixels per lenslet" in _one_error_line(capsys)


def test_calibrate_from_sparse_in_focus_data_finds_the_true_lattice(tmp_path, capsys):
    """A frame of a few in-focus cells lights a few lenslets fully: their footprints give
    the lattice (the centroid lattice of the white-image rules does not fit it)."""
    from lfmloc.decode.grid import LensletGrid

    out = tmp_path / "s"
    assert (
        main(
            [
                "simulate",
                "--out",
                str(out),
                "--sensor-px",
                "448",
                "--n-cells",
                "6",
                "--depth-range-um",
                "-2",
                "2",
                "--seed",
                "3",
                "--quiet",
            ]
        )
        == 0
    )
    capsys.readouterr()
    g = tmp_path / "g.json"
    assert main(["calibrate", "--from-data", str(out / "raw.tif"), "--out", str(g)]) == 0
    truth = LensletGrid.from_dict(json.loads((out / "grid.json").read_text()))
    est = LensletGrid.from_dict(json.loads(g.read_text()))
    kr, lr = truth.lenslet_range((448, 448))
    kk, ll = np.meshgrid(np.array(kr), np.array(lr), indexing="ij")
    r, c = truth.lenslet_to_sensor(kk, ll)
    k2, l2 = est.sensor_to_lenslet(r, c)
    r2, c2 = est.lenslet_to_sensor(np.round(k2), np.round(l2))
    assert np.hypot(r2 - r, c2 - c).max() < 0.5  # every lenslet centre (0.22 px measured)


def test_evaluate_json_is_valid_when_nothing_matches(tmp_path, capsys):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    lio.write_table(a, {"x_um": np.array([0.0]), "y_um": np.array([0.0]), "z_um": np.array([0.0])})
    lio.write_table(b, {"x_um": np.array([99.0]), "y_um": np.array([0.0]), "z_um": np.array([0.0])})
    assert main(["evaluate", str(a), str(b), "--json"]) == 0
    out = capsys.readouterr().out
    ev = json.loads(out, parse_constant=lambda c: pytest.fail(f"invalid JSON constant {c}"))
    assert ev["rmse_x_um"] is None and ev["tp"] == 0


# ----------------------------------------------------------------------------- recordings
def test_a_bad_frame_in_a_stack_is_recorded_and_skipped(simulated, tmp_path, capsys):
    raw = tifffile.imread(simulated / "raw.tif")
    stack = tmp_path / "stack.tif"
    tifffile.imwrite(stack, np.stack([raw, np.zeros_like(raw), raw]), photometric="minisblack")
    cells = tmp_path / "cells.csv"
    assert (
        main(
            [
                "localize",
                str(stack),
                "--grid",
                str(simulated / "grid.json"),
                "--out",
                str(cells),
                "--depths-um",
                "-20",
                "20",
                "1",
                "--offset-adu",
                "100",
                "--quiet",
            ]
        )
        == 0
    )
    out = capsys.readouterr().err
    assert "frame 1 skipped" in out and "all zero" in out
    t = lio.read_table(cells)
    assert sorted(set(t["frame"].astype(int))) == [0, 2]
    side = json.loads(cells.with_suffix(".json").read_text())
    assert side["complete"] and side["frames_done"] == 2
    assert [f["frame"] for f in side["failed_frames"]] == [1]


def test_small_sensor_report_and_small_cells(tmp_path, capsys, session_cache):
    """A sensor narrower than the atoms (10 lenslets against 19) still gets its report,
    and radius 2 um cells are accepted (no small-ball hypothesis below r*)."""
    out = tmp_path / "s"
    assert (
        main(
            [
                "simulate",
                "--out",
                str(out),
                "--sensor-px",
                "192",
                "--n-cells",
                "1",
                "--depth-range-um",
                "-5",
                "5",
                "--seed",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    rep = tmp_path / "rep"
    for radius in ("5", "2"):
        assert (
            main(
                [
                    "localize",
                    str(out / "raw.tif"),
                    "--grid",
                    str(out / "grid.json"),
                    "--out",
                    str(tmp_path / f"c{radius}.csv"),
                    "--depths-um",
                    "-20",
                    "20",
                    "1",
                    "--radius-um",
                    radius,
                    "--offset-adu",
                    "100",
                    "--quiet",
                    "--force",
                    "--report",
                    str(rep),
                ]
            )
            == 0
        )
        assert (rep / "epis.png").stat().st_size > 10_000
    side = json.loads((tmp_path / "c2.json").read_text())
    assert side["settings"]["radius_um"] == 2.0 and side["settings"]["small_radius_um"] is None


# ----------------------------------------------------------------------------- main()
@pytest.mark.parametrize(
    "exc, match",
    [
        (OSError(28, "No space left on device", "/data/cells.csv"), "No space left on device"),
        (MemoryError(), "out of memory"),
        (BrokenPipeError(32, "Broken pipe"), "pipe was closed"),
    ],
)
def test_system_errors_become_one_line(monkeypatch, capsys, exc, match):
    from lfmloc.cli import optics

    def boom(args):
        raise exc

    monkeypatch.setattr(optics, "run", boom)  # add() picks it up when main builds the parser
    if isinstance(exc, BrokenPipeError):
        monkeypatch.setattr("os.dup2", lambda *a: None)
    assert main(["optics"]) == 2
    assert match in _one_error_line(capsys)


# ----------------------------------------------------------------------------- properties
_fuzz = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@_fuzz
@given(st.binary(min_size=0, max_size=600))
def test_no_bytes_make_the_loaders_raise_anything_but_a_one_line_error(tmp_path, data):
    for name, load in (
        ("f.tif", lio.read_image),
        ("f.npy", lio.read_image),
        ("f.csv", lio.read_table),
        ("f.json", lio.read_json),
    ):
        p = tmp_path / name
        header = b"II*\x00" if name == "f.tif" else b""
        p.write_bytes(header + data)
        try:
            load(p)
        except InputError as e:
            assert "\n" not in str(e)


_cell = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4))


@_fuzz
@given(
    st.lists(st.lists(_cell, min_size=0, max_size=4), min_size=0, max_size=4),
    st.sampled_from(["x_um,y_um,z_um", "x_um,y_um", "", "x_um,y_um,z_um,frame"]),
    st.one_of(st.floats(), st.just(10.0)),
)
def test_no_table_makes_evaluate_crash(tmp_path, capsys, rows, header, gate):
    est, tru = tmp_path / "e.csv", tmp_path / "t.csv"
    est.write_text("\n".join([header] + [",".join(map(str, r)) for r in rows]) + "\n")
    tru.write_text("x_um,y_um,z_um\n0,0,0\n")
    try:
        code = main(["evaluate", str(est), str(tru), "--max-dist-um", repr(gate), "--json"])
    except SystemExit as exc:
        code = exc.code
    assert code in (0, 2)
    out = capsys.readouterr()
    if code == 0:
        json.loads(out.out)


@_fuzz
@given(
    st.dictionaries(
        st.sampled_from(
            [
                "magnification",
                "numerical_aperture",
                "medium_index",
                "wavelength_um",
                "lenslet_pitch_um",
                "pixel_size_um",
                "sensor_shape_px",
                "extra",
            ]
        ),
        st.one_of(
            st.floats(allow_nan=True),
            st.integers(-10, 10**9),
            st.text(max_size=3),
            st.lists(st.integers(-5, 10**6), max_size=3),
        ),
        max_size=4,
    )
)
def test_no_optics_file_makes_optics_crash(tmp_path, capsys, changes):
    from lfmloc.optics import Microscope

    d = Microscope.preset().to_dict()
    d.update(changes)
    lines = ["[microscope]"]
    for k, v in d.items():
        text = "nan" if isinstance(v, float) and not np.isfinite(v) else json.dumps(v)
        lines.append(f"{k} = {text}")
    p = tmp_path / "o.toml"
    p.write_text("\n".join(lines) + "\n")
    assert main(["optics", "--optics", str(p)]) in (0, 2)
    capsys.readouterr()
