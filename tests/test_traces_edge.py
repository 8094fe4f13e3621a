"""Cells at the sensor's edge: the rule that flags them, the footprints it reads, and the
figure's choice of cells."""

import numpy as np
import pytest

from lfmloc.traces.edge import (
    ON_SENSOR_MIN,
    ON_SENSOR_MIN_AT_BOUND,
    edge_cells,
    radius_bounds_um,
)
from lfmloc.traces.outputs import figure_cells

BOUNDS = radius_bounds_um(5.0, (0.4, 1.6))


def test_a_footprint_mostly_off_the_sensor_is_an_edge_cell_whatever_its_radius():
    on = np.array([0.24, 0.24, 0.24, 0.49, 0.51, 1.0, np.nan])
    r = np.array([8.0, 5.0, 2.0, 5.0, 5.0, 5.0, 5.0])
    assert edge_cells(on, r, BOUNDS).tolist() == [True, True, True, True, False, False, True]
    assert edge_cells(on).tolist() == edge_cells(on, r, None).tolist()  # the radius held fixed
    assert edge_cells(on).tolist() == [True, True, True, True, False, False, True]


def test_a_radius_at_a_bound_needs_more_of_the_light_on_the_sensor():
    mid = (ON_SENSOR_MIN + ON_SENSOR_MIN_AT_BOUND) / 2
    on = np.full(5, mid)
    r = np.array([BOUNDS[1], BOUNDS[0], BOUNDS[1] * (1 - 1e-6), 5.0, BOUNDS[1] * 0.98])
    assert edge_cells(on, r, BOUNDS).tolist() == [True, True, True, False, False]
    assert not edge_cells(on, r, None).any()  # no range: no bound to sit at
    # with three quarters or more of its light on the sensor a cell at a bound is kept
    assert not edge_cells(np.full(2, ON_SENSOR_MIN_AT_BOUND), np.array(BOUNDS), BOUNDS).any()


def test_the_rule_is_monotonic_in_the_light_on_the_sensor():
    on = np.linspace(0, 1, 101)
    for r in (5.0, BOUNDS[1]):
        flag = edge_cells(on, np.full(101, r), BOUNDS)
        first_kept = np.argmin(flag)
        assert flag[:first_kept].all() and not flag[first_kept:].any()


def test_the_figure_leaves_the_edge_cells_out():
    cells = {"id": np.arange(4), "edge": np.array([0, 1, 0, 1])}
    assert figure_cells(cells).tolist() == [0, 2]
    assert figure_cells({"id": np.arange(3)}).tolist() == [0, 1, 2]  # a table without flags
    every = {"id": np.arange(2), "edge": np.ones(2, int)}
    assert figure_cells(every).tolist() == [0, 1]  # something to draw


def test_a_cell_beyond_the_sensors_edge_has_most_of_its_light_off_it(session_cache):
    from lfmloc import Microscope
    from lfmloc.decode.grid import LensletGrid
    from lfmloc.forward.simulate import Scene, cell_footprints
    from lfmloc.traces.demix import crop_footprint

    optics = Microscope.preset("song2020").replace(sensor_shape_px=(256, 256))
    half_um = 128 * optics.pixel_size_specimen_um
    xs = [0.0, half_um - 10.0, half_um + 2.0]
    scene = Scene(
        x_um=xs, y_um=[0.0] * 3, z_um=[0.0] * 3, radius_um=[5.0] * 3, brightness=[1.0] * 3
    )
    fps = cell_footprints(optics, scene, grid=LensletGrid.from_optics(optics))
    on = np.array([crop_footprint(f).photons for f in fps])
    assert on[0] == pytest.approx(1.0, abs=0.02) and on[1] > ON_SENSOR_MIN_AT_BOUND
    assert on[2] < ON_SENSOR_MIN
    assert edge_cells(on, np.full(3, 5.0), BOUNDS).tolist() == [False, False, True]
