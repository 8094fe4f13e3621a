"""Figures: robust grey scales, one angle unit, colour bars, integer ticks, visible depths."""

import numpy as np
import pytest
import tifffile

from lfmloc import figures
from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.decode.grid import LensletGrid
from lfmloc.decode.lightfield import rectify
from lfmloc.errors import InputError

SHAPE = (192, 192)


@pytest.fixture(scope="module")
def optics():
    from lfmloc.optics import Microscope

    return Microscope.preset().replace(sensor_shape_px=SHAPE)


@pytest.fixture(scope="module")
def grid(optics):
    return LensletGrid.from_optics(optics, -1.32, (0.3, -0.2))


@pytest.fixture(scope="module")
def raw(optics, grid):
    """Dim micro-images everywhere and a few pixels of one 1000 x brighter (a bead in a
    field of dim ones)."""
    rows, cols = np.mgrid[: SHAPE[0], : SHAPE[1]]
    k, l = grid.sensor_to_lenslet(rows, cols)
    dr, dc = k - np.round(k), l - np.round(l)
    img = 10.0 * np.exp(-(dr**2 + dc**2) / 0.05)
    hot = (np.round(k) == 0) & (np.round(l) == 1) & (dr**2 + dc**2 < 0.003)
    img[hot] *= 1000.0
    return img


@pytest.fixture
def captured(monkeypatch):
    """The figures :func:`lfmloc.figures._save` is given, kept open for inspection."""
    figs = []

    def keep(fig, path, dpi=90):
        figs.append(fig)
        return path

    monkeypatch.setattr(figures, "_save", keep)
    return figs


def _images(fig):
    return [im for a in fig.axes for im in a.get_images()]


def test_display_range_ignores_a_few_bright_pixels():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 10, (100, 100))
    img[0, 0] = 1e6
    lo, hi = figures._display_range(img)
    assert lo < 1 and 9 < hi < 11
    sparse = np.zeros((100, 100))
    sparse[::10, ::10] = rng.uniform(5, 10, (10, 10))  # mostly dark gaps
    lo, hi = figures._display_range(sparse)
    assert hi > 5
    assert figures._display_range(np.full((4, 4), np.nan)) == (None, None)


def test_depth_colours_are_never_near_white_or_near_black_and_lightness_is_monotonic():
    cmap = figures.depth_colormap()
    rgb = cmap(np.linspace(0, 1, 64))[:, :3]
    lum = rgb @ np.array([0.2126, 0.7152, 0.0722])
    assert lum.max() < 0.85 and lum.min() > 0.08
    assert np.all(np.diff(lum) > 0)  # ordered: deeper is lighter
    # every colour differs from the grey of the same lightness (visible on grey images)
    assert np.all(np.ptp(rgb, axis=1) > 0.25)


def test_views_figure_uses_mrad_colour_bars_and_a_robust_scale(optics, grid, raw, captured):
    lf = rectify(raw, optics, grid)
    figures.views_figure(lf, "unused.png", title="frame 3 of 5")
    (fig,) = captured
    assert fig._suptitle.get_text() == "frame 3 of 5"
    images = _images(fig)
    assert len(images) == 4
    labels = [a.get_xlabel() + " " + a.get_ylabel() for a in fig.axes]
    text = " ".join(labels)
    assert "mrad" in text and "(rad" not in text
    bars = [a for a in fig.axes if "photons" in a.get_ylabel()]
    assert len(bars) == 4  # every panel has its colour bar
    mosaic = images[0]
    assert mosaic.norm.vmax < 0.05 * float(np.max(lf.mosaic()))  # not scaled to the bead
    assert mosaic.norm.vmax > np.percentile(lf.mosaic()[lf.mosaic() > 0], 50)
    assert "deg from the sensor frame" in fig.axes[2].get_title() or any(
        "deg from the sensor frame" in a.get_title() for a in fig.axes
    )


def test_atoms_figure_ticks_its_sample_axis_at_whole_numbers(captured):
    from types import SimpleNamespace

    from lfmloc.optics import Microscope

    atoms = np.random.default_rng(1).random((5, 7, 9)).astype(np.float32)
    d = SimpleNamespace(
        n_atoms=5,
        centre=4,
        optics=Microscope.preset(),
        atoms=atoms,
        depths_um=np.linspace(-10, 10, 5),
        kind="point",
        radius_um=0.0,
    )
    figures.atoms_figure(d, "unused.png")
    ax = captured[0].axes[0]
    ticks = [t for t in ax.get_yticks() if ax.get_ylim()[1] <= t <= ax.get_ylim()[0]]
    assert ticks and all(float(t).is_integer() for t in ticks)


def test_views_light_field_refuses_uniform_frames(optics, grid):
    with pytest.raises(InputError, match="all zero"):
        figures.views_light_field(np.zeros(SHAPE), optics, grid, "x.tif")
    with pytest.raises(InputError, match="uniform"):
        figures.views_light_field(np.full(SHAPE, 100.0), optics, grid, "x.tif")


def test_views_draws_the_chosen_frame_of_a_stack_and_says_which(
    optics, grid, raw, tmp_path, captured, capsys
):
    stack = np.stack([np.zeros(SHAPE), raw, 2 * raw]).astype(np.float32)
    tifffile.imwrite(tmp_path / "stack.tif", stack, imagej=True, metadata={"axes": "TYX"})
    lio.write_json(tmp_path / "grid.json", grid.to_dict())
    argv = [
        "views",
        str(tmp_path / "stack.tif"),
        "--grid",
        str(tmp_path / "grid.json"),
        "--out",
        str(tmp_path / "v.png"),
        "--preset",
        "song2020",
    ]
    assert main([*argv, "--frame", "2"]) == 0
    assert "frame 2 of 3" in capsys.readouterr().out
    assert "frame 2 of 3" in captured[-1]._suptitle.get_text()
    assert main([*argv, "--frame", "0", "--force"]) == 2  # the all-zero frame
    assert "all zero" in capsys.readouterr().err
    assert main([*argv, "--frame", "3", "--force"]) == 2
    err = capsys.readouterr().err
    assert "3 frame(s)" in err and "--frame 3" in err


def test_report_figures_name_beads_for_point_sources_and_use_the_depth_map(
    small_case, tmp_path, captured
):
    from dataclasses import replace

    from lfmloc import localize as lz

    res = lz.localize(
        small_case["sim"].raw,
        small_case["models"],
        small_case["grid"],
        small_case["camera"],
        keep_intermediate=True,
    )
    figures.report_figures(res, tmp_path)
    titles = " ".join(a.get_title() for f in captured for a in f.axes)
    assert "cells" in titles and "beads" not in titles
    assert "deg from the sensor frame" in titles  # the grid is rotated by -1.1 deg
    detections = captured[0]
    scatter = detections.axes[0].collections[0]
    assert scatter.get_cmap().name == "lfmloc_depth"
    captured.clear()
    points = replace(res, settings=replace(res.settings, kind="point"))
    figures.report_figures(points, tmp_path, overwrite=True)
    titles = " ".join(a.get_title() for f in captured for a in f.axes)
    assert "beads" in titles and "cells" not in titles
