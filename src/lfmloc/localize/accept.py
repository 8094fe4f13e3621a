"""Which fits are cells: significance, explained light, and one fit per cell.

A fit is kept when

* its brightness is significant: at least ``min_snr`` standard errors
  (:attr:`CellFit.snr`, the ``score`` column of the output);
* the cell explains the light where it should be: at least
  ``min_explained`` of the weighted variation around it, beyond the noise
  (:func:`lfmloc.localize.fit.explained_fraction`). This is what rejects
  blobs of background fluorescence, which a ball fits only in part;
* if ``min_blob_delta`` is set, it explains its window better than a diffuse
  blob of light at its place would (:attr:`CellFit.blob_delta`);
* a fit whose fitted radius grew to the range's upper end must beat the blob
  in any case, and by as much as a cell must beat nothing: ``blob_delta >=
  min_snr**2``, i.e. the ball is better than the blob by ``min_snr`` standard
  errors (``blob_delta`` is a chi-square difference; ``snr**2`` is the
  chi-square a cell gains over no cell). The largest ball is diffuse enough
  to imitate a blob of scattered light. Measured with ``detect_sigma`` 3:
  over 30 noise seeds of the small scattering frame of tests/test_localize.py
  every false fit had radius 8 um (the upper end), ``score`` 22-95 and
  ``blob_delta`` below 280 (three of them above 0, which ``blob_delta > 0``
  alone lets through); on the headline's scattering frames one
  had ``blob_delta`` 387. The cells that grew to the upper end in
  bench_mismatch.py (radius 8-12 um against the range's 8) and passed
  ``blob_delta > 0`` had ``blob_delta`` 1040 to 70000;
* it did not end on the edge of the depth range (within a quarter of a
  depth step of ``depth_min_um`` or ``depth_max_um``): the fit's bound holds
  a cell outside the range, or a blob, whose depth is not known;
* it did not converge onto a brighter cell: a fit within ``merge_um`` (3D)
  of a brighter kept one is the same cell.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .fit import CellFit
from .settings import Settings

__all__ = ["accept", "count_at_depth_edge", "BIG_RADIUS_MARGIN_UM"]

#: A fitted radius within this much (um) of the range's upper end counts as grown to it
#: (see the module docstring).
BIG_RADIUS_MARGIN_UM = 0.5


def _inside(f: CellFit, settings: Settings) -> bool:
    """Whether a fit ended inside the depth range (not on its edge)."""
    edge = 0.25 * settings.depth_step_um
    return settings.depth_min_um + edge < f.z_um < settings.depth_max_um - edge


def count_at_depth_edge(fits: list[CellFit], settings: Settings) -> int:
    """How many significant fits (brightness at least ``min_snr`` standard errors) ended on
    the edge of the depth range: sources beyond it, which a wider range would report."""
    significant = [f for f in fits if f.snr >= settings.min_snr and f.brightness > 0]
    return sum(1 for f in significant if not _inside(f, settings))


def accept(fits: list[CellFit], settings: Settings) -> list[CellFit]:
    """The fits that are cells, brightest first (see the module docstring)."""
    nodes = settings.radius_nodes_um
    grown = nodes[-1] - BIG_RADIUS_MARGIN_UM if settings.fits_radius else np.inf
    good = [
        f
        for f in fits
        if f.snr >= settings.min_snr
        and f.brightness > 0
        and f.explained >= settings.min_explained
        and (settings.min_blob_delta is None or f.blob_delta > settings.min_blob_delta)
        and (f.radius_um <= grown or f.blob_delta >= settings.min_snr**2)
        and _inside(f, settings)
    ]
    good.sort(key=lambda f: -f.brightness)
    if not good:
        return []
    xyz = np.array([[f.x_lenslet_um, f.y_lenslet_um, f.z_um] for f in good])
    tree = cKDTree(xyz)
    kept = np.zeros(len(good), bool)
    for i in range(len(good)):
        near = tree.query_ball_point(xyz[i], settings.merge_um)
        if not any(kept[j] and np.linalg.norm(xyz[j] - xyz[i]) < settings.merge_um for j in near):
            kept[i] = True
    return [f for f, k in zip(good, kept, strict=True) if k]
