"""Localization: from a decoded light field to one 3D position per cell.

The flow, one module each:

* :mod:`~lfmloc.localize.settings` - every choice, with its default and why;
* :mod:`~lfmloc.localize.dictionary` - EPI atoms over depth and the fit's
  source stacks, from the wave-optics patterns;
* :mod:`~lfmloc.localize.models` - :func:`prepare`: build them once per
  instrument;
* :mod:`~lfmloc.localize.csc` - non-negative convolutional sparse coding;
* :mod:`~lfmloc.localize.detect` - EPIs, their codes, candidates;
* :mod:`~lfmloc.localize.fit` - the continuous fit of one cell;
* :mod:`~lfmloc.localize.refine` - fitting all candidates of a frame;
* :mod:`~lfmloc.localize.accept` - which fits are cells;
* :mod:`~lfmloc.localize.pipeline` - :func:`localize`, per frame;
* :mod:`~lfmloc.localize.evaluate` - matching against a ground truth.

>>> from lfmloc.localize import Settings, prepare, localize   # doctest: +SKIP
>>> models = prepare(optics, Settings())                       # doctest: +SKIP
>>> cells = localize(raw, models, grid, camera)                # doctest: +SKIP
"""

from .detect import Candidates
from .fit import CellFit
from .models import Models, prepare
from .pipeline import FrameResult, Localization, localize, localize_lightfield, localize_stack
from .settings import Settings, paper_settings, settings_from_options

__all__ = [
    "Settings",
    "paper_settings",
    "settings_from_options",
    "Models",
    "prepare",
    "localize",
    "localize_lightfield",
    "localize_stack",
    "FrameResult",
    "Localization",
    "Candidates",
    "CellFit",
]
