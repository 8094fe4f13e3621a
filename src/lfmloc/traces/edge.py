"""Cells at the sensor's edge: which ones the demixing cannot measure reliably.

The rule: **a cell whose footprint is less than half on the sensor, or less than three
quarters on it with its radius fitted at a bound of the radius range, is an edge cell**.
With most of its light off the sensor the part left is a few lenslets' worth of the
pattern, which the neighbours' footprints and the background can take up in part: its
weight is poorly determined and follows their changes as much as its own; and a radius
fitted at a bound of its range with a quarter or more of the light missing is the fit
making up for the missing light with size, not a measured cell. Edge cells stay in the
demixing (their light is still explained, not pushed onto the other cells) and in the
tables, flagged by cells.csv's ``edge`` column; the figure leaves them out.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ON_SENSOR_MIN", "ON_SENSOR_MIN_AT_BOUND", "edge_cells", "radius_bounds_um"]

#: Least fraction of a cell's light on the sensor for its trace to be kept as measured.
ON_SENSOR_MIN = 0.5
#: The same for a cell whose radius was fitted at a bound of its range.
ON_SENSOR_MIN_AT_BOUND = 0.75
#: Relative distance of a fitted radius from a bound that counts as at it (cells.csv
#: holds 6 digits).
AT_BOUND_REL = 1e-3


def radius_bounds_um(
    radius_um: float, radius_range_rel: tuple[float, float] | None
) -> tuple[float, float] | None:
    """The fitted radius's range (um): ``radius_um`` times ``radius_range_rel``, or None
    for a radius held at ``radius_um``.

    >>> radius_bounds_um(5.0, (0.4, 1.6))
    (2.0, 8.0)
    """
    if radius_range_rel is None:
        return None
    lo, hi = radius_range_rel
    return float(radius_um) * float(lo), float(radius_um) * float(hi)


def edge_cells(
    on_sensor: np.ndarray,
    model_radius_um: np.ndarray | None = None,
    bounds_um: tuple[float, float] | None = None,
) -> np.ndarray:
    """Which cells are edge cells (the module's rule).

    Parameters
    ----------
    on_sensor : ndarray, shape (n_cells,)
        Fraction of each cell's light on the sensor (its footprint's sum, 0..1).
    model_radius_um : ndarray, shape (n_cells,), optional
        Each cell's fitted radius (um).
    bounds_um : (float, float), optional
        The range the radius was fitted in (um; :func:`radius_bounds_um`); None: a radius
        held fixed, only the first part of the rule applies.

    Returns
    -------
    ndarray of bool, shape (n_cells,)

    Examples
    --------
    >>> edge_cells(np.array([0.24, 0.9, 0.6, 0.6]), np.array([8.0, 8.0, 8.0, 5.0]),
    ...            (2.0, 8.0)).tolist()
    [True, False, True, False]
    """
    frac = np.asarray(on_sensor, dtype=float)
    edge = ~(frac >= ON_SENSOR_MIN)  # NaN counts as off the sensor
    if model_radius_um is not None and bounds_um is not None:
        r = np.asarray(model_radius_um, dtype=float)
        at = np.zeros(r.shape, bool)
        for b in bounds_um:
            at |= np.abs(r - b) <= AT_BOUND_REL * abs(b)
        edge |= at & ~(frac >= ON_SENSOR_MIN_AT_BOUND)
    return edge
