"""The napari plugin in a headless viewer: what a user opening files, calibrating and
localizing would see (layer types, names, data in um), on the simulated sample.

Qt runs offscreen. napari's canvas needs OpenGL, which Qt's offscreen platform
takes from an X server: where ``Xvfb`` is installed (CI installs it) a private
one is started for these tests; without one, the tests that need the Qt window
are skipped and the widgets run against a viewer model (same layers, no canvas).
"""

import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
napari = pytest.importorskip("napari")
pytest.importorskip("magicgui")
pytest.importorskip("pytestqt")

from lfmloc import io as lio  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.napari import _sample  # noqa: E402
from lfmloc.napari._widgets import CalibrateWidget, LocalizeWidget, TracesWidget  # noqa: E402

WORKER_TIMEOUT_MS = 120_000


# Xvfb for as long as this process lives: a watcher ends it after the process exits (ending
# it before would make the Qt application's exit fail; -terminate is no help, as a probing
# client's disconnection would end it early).
_XVFB = (
    'Xvfb -displayfd "$1" -screen 0 1280x1024x24 -nolisten tcp >/dev/null 2>&1 & x=$!; '
    'while kill -0 "$2" 2>/dev/null; do sleep 1; done; kill "$x"'
)


# Qt's offscreen platform draws napari's OpenGL canvas through the X server named by DISPLAY.
_GL_PROBE = (
    "import sys\n"
    "from qtpy.QtGui import QOffscreenSurface, QOpenGLContext\n"
    "from qtpy.QtWidgets import QApplication\n"
    "app = QApplication(['probe'])\n"
    "ctx, surface = QOpenGLContext(), QOffscreenSurface()\n"
    "surface.create()\n"
    "sys.exit(0 if ctx.create() and ctx.makeCurrent(surface) else 1)\n"
)


def _start_xvfb() -> str | None:
    """Start Xvfb, return its display once OpenGL works there (None if it does not)."""
    read, write = os.pipe()
    subprocess.Popen(
        ["sh", "-c", _XVFB, "sh", str(write), str(os.getpid())],
        pass_fds=(write,),
        start_new_session=True,
    )
    os.close(write)
    number = b""
    deadline = time.monotonic() + 20
    while not number.endswith(b"\n") and time.monotonic() < deadline:
        chunk = os.read(read, 16)
        if not chunk:
            break
        number += chunk
    os.close(read)
    if not number.strip().isdigit():
        return None
    display = f":{number.strip().decode()}"
    env = {**os.environ, "DISPLAY": display, "QT_QPA_PLATFORM": "offscreen"}
    probe = subprocess.run(
        [sys.executable, "-c", _GL_PROBE],
        env=env,
        timeout=60,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return display if probe.returncode == 0 else None


# Started when this module is collected, before anything in the process touches Qt or
# OpenGL (the Qt application binds to the display it finds when it is created).
_DISPLAY = os.environ.get("DISPLAY")
if not _DISPLAY and shutil.which("Xvfb") is not None:
    _DISPLAY = _start_xvfb() or _start_xvfb()  # a second try
    if _DISPLAY is not None:
        os.environ["DISPLAY"] = _DISPLAY


@pytest.fixture(scope="session")
def _x_display():
    """The X display for OpenGL, or None."""
    return _DISPLAY


@pytest.fixture
def window(_x_display, request):
    """A napari viewer with its Qt window and canvas (needs OpenGL)."""
    if _x_display is None:
        pytest.skip("no X server for OpenGL (install Xvfb)")
    return request.getfixturevalue("make_napari_viewer")()


@pytest.fixture
def viewer(_x_display, request, qapp):
    """The Qt viewer where OpenGL is available, else a viewer model (what widgets use)."""
    if _x_display is not None:
        return request.getfixturevalue("make_napari_viewer")()
    from napari.components import ViewerModel

    return ViewerModel()


@pytest.fixture(scope="session")
def sample(session_cache):
    return _sample.simulate_sample()


def _add_sample(viewer):
    for data, kwargs, kind in _sample_layers():
        getattr(viewer, f"add_{kind}")(data, **kwargs)


_CACHE: dict = {}


def _sample_layers():
    if "layers" not in _CACHE:
        _CACHE["layers"] = _sample.make_sample()
    return _CACHE["layers"]


def _wait(qtbot, widget):
    qtbot.waitUntil(
        lambda: widget.run_button.enabled and widget.worker is not None, timeout=WORKER_TIMEOUT_MS
    )


# ----------------------------------------------------------------------------- opening files
def test_opening_a_raw_frame_and_cells_shows_px_and_um_layers(window, sample, tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "raw.tif", sample.raw)
    lio.write_json(tmp_path / "grid.json", sample.grid.to_dict())
    table = {k: np.asarray(v) for k, v in sample.scene.table().items()}
    cells = {
        **table,
        "score": np.full(3, 100.0),
        "x_sig_um": np.full(3, 0.1),
        "y_sig_um": np.full(3, 0.1),
        "z_sig_um": np.full(3, 0.2),
    }
    lio.write_table(tmp_path / "cells.csv", cells)
    window.open(str(tmp_path / "raw.tif"), plugin="lfmloc")
    window.open(str(tmp_path / "cells.csv"), plugin="lfmloc")
    raw, lattice, pts = window.layers
    assert type(raw).__name__ == "Image" and raw.name == "raw (px)"
    np.testing.assert_array_equal(raw.data, sample.raw)
    assert type(lattice).__name__ == "Points" and lattice.name == "lattice (px)"
    assert type(pts).__name__ == "Points" and pts.name == "cells (um)" and pts.ndim == 3
    np.testing.assert_allclose(
        pts.data, np.column_stack([cells["z_um"], cells["y_um"], cells["x_um"]]), rtol=1e-5
    )
    assert window.dims.axis_labels == ("z", "y", "x")
    np.testing.assert_allclose(pts.features["z_um"], cells["z_um"], rtol=1e-5)
    # depth as colour: the deepest and the shallowest cell differ in colour
    assert not np.allclose(
        pts.face_color[np.argmin(cells["z_um"])], pts.face_color[np.argmax(cells["z_um"])]
    )


def test_a_recording_opens_with_a_time_axis(window, tmp_path):
    t = {
        "frame": np.array([0.0, 0.0, 1.0, 2.0]),
        "x_um": np.array([1.0, 2.0, 3.0, 4.0]),
        "y_um": np.zeros(4),
        "z_um": np.array([-1.0, 0.0, 1.0, 2.0]),
        "score": np.full(4, 50.0),
    }
    lio.write_table(tmp_path / "cells.csv", t)
    [layer] = window.open(str(tmp_path / "cells.csv"), plugin="lfmloc")
    assert layer.ndim == 4 and window.dims.axis_labels[0] == "frame"
    assert window.dims.range[0].stop == 2.0


def test_sample_and_widgets_are_in_napari_menus(window):
    layers = window.open_sample("lfmloc", "three_cells")
    assert [layer.name for layer in layers] == [
        "raw (px)",
        "white (px)",
        "true lattice (px)",
        "truth (um)",
    ]
    _, calibrate = window.window.add_plugin_dock_widget("lfmloc", "Calibrate")
    _, localize = window.window.add_plugin_dock_widget("lfmloc", "Localize")
    _, traces = window.window.add_plugin_dock_widget("lfmloc", "Traces")
    assert isinstance(calibrate, CalibrateWidget) and isinstance(localize, LocalizeWidget)
    assert isinstance(traces, TracesWidget) and traces.plotted_ids == []
    assert [layer.name for layer in localize.image.choices] == ["raw (px)", "white (px)"]
    assert [layer.name for layer in localize.lattice.choices] == ["true lattice (px)"]


# ----------------------------------------------------------------------------- widgets
def test_calibrate_finds_the_pitch_of_a_simulated_white_image(viewer, sample, tmp_path):
    viewer.add_image(sample.white, name="white (px)")
    w = CalibrateWidget(viewer)
    w.image.value = viewer.layers["white (px)"]
    w.button.clicked.emit()
    truth: LensletGrid = sample.grid
    assert w.grid is not None, w.result.value
    np.testing.assert_allclose(w.grid.pitch_px, truth.pitch_px, atol=0.01)
    assert abs(w.grid.rotation_deg - truth.rotation_deg) < 0.02
    lattice = viewer.layers["lattice (px)"]
    assert type(lattice).__name__ == "Points"
    # the nodes drawn are the true lenslet centres (within 0.1 px)
    k, l = truth.sensor_to_lenslet(lattice.data[:, 0], lattice.data[:, 1])
    r, c = truth.lenslet_to_sensor(np.round(k), np.round(l))
    assert np.max(np.hypot(r - lattice.data[:, 0], c - lattice.data[:, 1])) < 0.1
    assert "residual" in w.result.value and "px rms" in w.result.value
    assert f"{w.report.residual_rms_px:.3f}" in w.result.value
    w.grid_json.value = tmp_path / "grid.json"  # the grid, for lfmloc localize --grid
    w.save_button.clicked.emit()
    assert LensletGrid.from_dict(lio.read_json(tmp_path / "grid.json")) == w.grid


def test_calibrate_says_why_it_cannot(viewer):
    viewer.add_image(np.zeros((128, 128)), name="blank")
    w = CalibrateWidget(viewer)
    w.button.clicked.emit()
    assert w.grid is None and w.result.value.startswith("failed:")
    assert "lattice (px)" not in viewer.layers


def test_localize_finds_the_sample_cells_in_um(viewer, sample, qtbot):
    _add_sample(viewer)
    w = LocalizeWidget(viewer)
    w.image.value = viewer.layers["raw (px)"]
    w.lattice.value = viewer.layers["true lattice (px)"]
    w.depth_min_um.value, w.depth_max_um.value, w.depth_step_um.value = -12.0, 12.0, 1.0
    w.run_button.clicked.emit()
    _wait(qtbot, w)
    assert w.output is not None, w.status.value
    cells = viewer.layers["cells (um)"]
    assert type(cells).__name__ == "Points" and cells.ndim == 3
    scene = sample.scene
    truth = np.column_stack([scene.z_um, scene.y_um, scene.x_um])
    assert len(cells.data) == len(truth), w.status.value
    d = np.linalg.norm(cells.data[:, None, :] - truth[None], axis=2)
    assert np.all(d.min(axis=1) < 0.5)  # every cell within half a micrometre of the truth
    np.testing.assert_allclose(cells.data[:, 0], cells.features["z_um"])
    assert w.progress.value == w.progress.max and w.status.value.startswith("3 cells")
    # the central view lies under the cells: its pixels sit at the lenslet centres (um)
    view = viewer.layers["central view (um)"]
    lf = w.output.lightfield
    x_um, y_um = lf.lenslet_centres_um()
    a, b = 4, 7
    world = view.data_to_world((a, b))
    np.testing.assert_allclose(world, (y_um[a, b], x_um[a, b]), atol=1e-9)
    mosaic = viewer.layers["views mosaic"]
    assert mosaic.data.shape == (lf.n_angular * lf.shape[2], lf.n_angular * lf.shape[3])


def test_localize_can_be_stopped(viewer, qtbot):
    _add_sample(viewer)
    frames = np.stack([viewer.layers["raw (px)"].data] * 3)
    viewer.add_image(frames, name="stack (px)")
    w = LocalizeWidget(viewer)
    w.image.value = viewer.layers["stack (px)"]
    w.lattice.value = viewer.layers["true lattice (px)"]
    w.depth_min_um.value, w.depth_max_um.value = -12.0, 12.0
    w.run_button.clicked.emit()
    w.stop_button.clicked.emit()
    _wait(qtbot, w)
    assert w.output is None and w.status.value == "stopped"
    assert "cells (um)" not in viewer.layers


def test_localize_refuses_without_a_lattice(viewer):
    viewer.add_image(np.zeros((64, 64), np.uint16), name="raw (px)")
    w = LocalizeWidget(viewer)
    w.run_button.clicked.emit()
    assert w.worker is None and "no lattice" in w.status.value


def test_traces_of_the_selected_cells_are_plotted(viewer, tmp_path):
    from lfmloc.napari import _reader

    cells = {
        "id": np.array([3.0, 5.0, 9.0]),
        "x_um": np.array([1.0, 2.0, 3.0]),
        "y_um": np.zeros(3),
        "z_um": np.array([-4.0, 0.0, 4.0]),
        "score": np.full(3, 80.0),
    }
    frames = np.arange(6.0)
    traces = {"frame": frames, **{f"cell_{i}": (i + 1) * np.cos(frames * i) for i in (3, 5, 9)}}
    lio.write_table(tmp_path / "cells.csv", cells)
    lio.write_table(tmp_path / "traces.csv", traces)
    for data, kwargs, kind in _reader.read_table(str(tmp_path / "cells.csv")):
        layer = getattr(viewer, f"add_{kind}")(data, **kwargs)
    viewer.add_points(np.zeros((1, 3)), name="other points")  # no traces: not offered
    w = TracesWidget(viewer)
    assert [lay.name for lay in w.cells.choices] == ["cells (um)"]
    assert w.plotted_ids == [3, 5, 9]  # nothing selected: all of them
    layer.selected_data = {1, 2}
    assert w.plotted_ids == [5, 9] and w.status.value.startswith("2 selected")
    lines = [ln for ln in w.axes.get_lines() if ln.get_label().startswith("cell")]
    assert [ln.get_label() for ln in lines] == ["cell 5", "cell 9"]
    np.testing.assert_allclose(lines[0].get_ydata(), traces["cell_5"], rtol=1e-5)
    np.testing.assert_allclose(lines[0].get_xdata(), frames)
