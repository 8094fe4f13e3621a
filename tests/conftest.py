import numpy as np
import pytest

from lfmloc.optics import Microscope


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test session gets its own pattern cache (never the user's)."""
    d = tmp_path_factory.getbasetemp() / "lfmloc-cache"
    monkeypatch.setenv("LFMLOC_CACHE_DIR", str(d))


@pytest.fixture(scope="session")
def scope():
    return Microscope.preset("song2020")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def session_cache(tmp_path_factory):
    """The session's pattern cache, for session-scoped fixtures (same dir as _isolated_cache)."""
    d = tmp_path_factory.getbasetemp() / "lfmloc-cache"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LFMLOC_CACHE_DIR", str(d))
        yield d


@pytest.fixture(scope="session")
def small_case(session_cache, scope):
    """A small simulated frame (3 cells, depths within -15..15 um, rotated grid, noise)
    and the models for depths -20..20 um, shared by the localization tests."""
    from lfmloc import localize as lz
    from lfmloc.camera import Camera
    from lfmloc.decode.grid import LensletGrid
    from lfmloc.forward.simulate import Scene, simulate

    shape = (384, 384)
    sized = scope.replace(sensor_shape_px=shape)
    grid = LensletGrid.from_optics(sized, rotation_deg=-1.1, offset_px=(0.27, -0.35))
    scene = Scene(
        x_um=[-22.3, 14.1, 27.6],
        y_um=[-18.7, -9.4, 24.2],
        z_um=[-12.4, 3.7, 13.2],
        radius_um=[5.0, 5.0, 5.0],
        brightness=[5e4, 3.5e4, 6e4],
    )
    sim = simulate(sized, scene, 7, grid=grid, camera=Camera())
    settings = lz.Settings(depth_min_um=-20.0, depth_max_um=20.0)
    models = lz.prepare(sized, settings)
    return {
        "optics": sized,
        "grid": grid,
        "scene": scene,
        "sim": sim,
        "camera": Camera(),
        "settings": settings,
        "models": models,
    }


@pytest.fixture(scope="session")
def cli_sim(tmp_path_factory, session_cache):
    """A small simulated sample written by ``lfmloc simulate`` (2 cells within -12..12 um on a
    384 x 384 sensor, grid rotated by 0.7 deg), shared by the command-line tests."""
    from lfmloc.cli import main

    out = tmp_path_factory.mktemp("sim")
    args = [
        "simulate",
        "--out",
        str(out),
        "--sensor-px",
        "384",
        "--n-cells",
        "2",
        "--depth-range-um",
        "-12",
        "12",
        "--min-separation-um",
        "20",
        "--seed",
        "4",
        "--rotation-deg",
        "0.7",
        "--quiet",
    ]
    assert main(args) == 0
    return out


_EXIT = {"status": None}


def pytest_sessionfinish(session, exitstatus):
    _EXIT["status"] = int(exitstatus)


def pytest_unconfigure(config):
    """After a session that loaded Qt (the napari tests), leave without the interpreter's
    teardown: Qt's and OpenGL's finalisers have crashed there (a segmentation fault after
    every test had passed, once in a clean-clone run), which turns a green run red. Output
    is flushed and the session's exit status kept."""
    import os
    import sys

    if _EXIT["status"] is not None and any(m in sys.modules for m in ("PySide6", "PyQt5", "PyQt6")):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT["status"])
