"""Fitting all the candidates of a frame: order, neighbours, passes and the small-ball hypothesis.

Candidates are fitted brightest first (:class:`lfmloc.localize.fit.CellFitter`),
each against the light field minus the other cells' fitted light; a later
pass refits the plausible cells whose windows overlap another's, now with
all their neighbours' light known. Candidates far from significant at their
starting position (noise, in a dim frame: hundreds of them) are not
iterated. With a fitted radius (``Settings.radius_range_rel``) every fit has
the radius as a fourth parameter, starting at ``r*``. A significant fit that
its model explains poorly is fitted again as a ball of ``small_radius_um``
(when that is below the fitted radii), and the better explained kept.
"""

from __future__ import annotations

import numpy as np

from ..decode.lightfield import LightField
from .detect import Candidates
from .fit import CellFit, CellFitter
from .models import Models
from .settings import Settings

__all__ = ["refine", "lenslet_index_to_um", "make_fitter"]


def lenslet_index_to_um(
    lf: LightField, row: np.ndarray, col: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Lenslet-frame (x, y) in um of fractional light-field lenslet indices (row, col)."""
    p = lf.optics.lenslet_pitch_specimen_um
    return (np.asarray(col) + lf.first_lenslet[1]) * p, (np.asarray(row) + lf.first_lenslet[0]) * p


def _overlapping(boxes: np.ndarray, i: int, among: np.ndarray) -> bool:
    """Whether window ``i`` overlaps any window of ``among`` (other than itself)."""
    b = boxes[among]
    hit = (
        (b[:, 0] < boxes[i, 1])
        & (boxes[i, 0] < b[:, 1])
        & (b[:, 2] < boxes[i, 3])
        & (boxes[i, 2] < b[:, 3])
    )
    return bool(np.any(hit & (among != i)))


def make_fitter(lf: LightField, models: Models, read_variance: float) -> CellFitter:
    """A :class:`CellFitter` for the models' fit: the radius fitted between
    ``models.radius_stacks`` when there are several, else the r* stack."""
    fitter = CellFitter(lf, models.stack, read_variance, models.settings.fit_radius_um)
    if len(models.radius_stacks) > 1:
        fitter.use_radii(models.radius_stacks, start_um=models.settings.fit_radius_um)
    return fitter


def refine(
    lf: LightField,
    candidates: Candidates,
    models: Models,
    settings: Settings,
    read_variance: float,
    progress: bool = False,
) -> list[CellFit]:
    """Fit every candidate; returns one :class:`CellFit` per candidate, in candidate order.

    Parameters
    ----------
    lf : LightField
        The decoded (not purified) light field.
    candidates : Candidates
    models : Models
        ``models.stack`` is the fit's model (``models.radius_stacks`` with a fitted
        radius); ``models.small_stack`` the small ball.
    settings : Settings
        ``refine_passes``, ``min_snr`` (screening: half of it), ``min_explained``.
    read_variance : float
        Read-noise variance in photons.
    progress : bool
    """
    fitter = make_fitter(lf, models, read_variance)
    x0, y0 = lenslet_index_to_um(lf, candidates.row_lenslet, candidates.col_lenslet)
    starts = [(float(x0[i]), float(y0[i]), float(candidates.z_um[i])) for i in range(len(x0))]
    fits: list[CellFit | None] = [None] * len(starts)
    order = np.argsort(-candidates.brightness, kind="stable")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(order) * settings.refine_passes, desc="refining cells", unit="cell")
    screen = 0.5 * settings.min_snr
    for npass in range(settings.refine_passes):
        if npass:  # later passes: only plausible cells whose windows overlap another's
            boxes = np.array([f.box for f in fits], dtype=int).reshape(-1, 4)
            plausible = np.array([f.snr >= screen for f in fits], bool)
            among = np.nonzero(plausible)[0]
            crowded = [i for i in order if plausible[i] and _overlapping(boxes, i, among)]
            if bar is not None:
                bar.update(len(order) - len(crowded))
            order = np.array(crowded, dtype=int)
        for i in order:
            prev = fits[i]
            x, y, z = (
                starts[i] if prev is None else (prev.x_lenslet_um, prev.y_lenslet_um, prev.z_um)
            )
            new = fitter.fit(
                x,
                y,
                z,
                prev,
                screen=screen,
                radius_um=settings.fit_radius_um if prev is None else None,
            )
            if prev is not None:
                fitter.add(prev.model, prev.box, -1.0)
            fitter.add(new.model, new.box, 1.0)
            fits[i] = new
            if bar is not None:
                bar.update(1)
        order = np.argsort([-f.brightness for f in fits], kind="stable") if fits else order
    if bar is not None:
        bar.close()
    small = settings.small_radius_um
    if models.small_stack is not None and small is not None and small < fitter.radii[0] - 1e-9:
        fitter.use(models.small_stack, small)
        for i, f in enumerate(fits):
            if f.explained >= settings.min_explained or f.snr < settings.min_snr:
                continue
            alt = fitter.fit(f.x_lenslet_um, f.y_lenslet_um, f.z_um, f)
            if alt.explained > f.explained:
                fitter.add(f.model, f.box, -1.0)
                fitter.add(alt.model, alt.box, 1.0)
                fits[i] = alt
    return [f for f in fits if f is not None]
