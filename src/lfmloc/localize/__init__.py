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
* :mod:`~lfmloc.localize.evaluate` - matching against a ground truth;
* :mod:`~lfmloc.localize.files` - :func:`localize_to_files`: a run that writes
  ``cells.csv``, its sidecar and a report.

A frame: the models are built once per instrument and settings (cached on
disk), then each frame is localized against them.

>>> import numpy as np
>>> from lfmloc import Microscope
>>> from lfmloc.camera import Camera
>>> from lfmloc.decode.grid import LensletGrid
>>> from lfmloc.forward.simulate import Scene, simulate
>>> from lfmloc.localize import Settings, localize, localize_stack, prepare
>>> optics = Microscope.preset("song2020").replace(sensor_shape_px=(256, 256))
>>> grid, camera = LensletGrid.from_optics(optics), Camera()
>>> scene = Scene(x_um=[-20.0, 15.0], y_um=[10.0, -15.0], z_um=[-5.0, 6.0],
...               radius_um=[5.0, 5.0], brightness=[5e4, 4e4])
>>> raw = simulate(optics, scene, 1, grid=grid, camera=camera).raw
>>> models = prepare(optics, Settings(depth_min_um=-12, depth_max_um=12,
...                                   radius_range_rel=None))
>>> cells = localize(raw, models, grid, camera)
>>> truth = np.column_stack([scene.x_um, scene.y_um, scene.z_um])
>>> len(cells), bool(np.abs(cells.positions[np.argsort(cells.x_um)] - truth).max() < 1)
(2, True)

A stack (an array, or an :class:`lfmloc.io.FrameSource` read a frame at a
time): each frame as it finishes, a frame that cannot be used recorded and
skipped.

>>> stack = np.stack([raw, np.zeros_like(raw)])
>>> [(r.index, len(r.localization) if r.ok else r.error)
...  for r in localize_stack(stack, models, grid, camera)]
[(0, 2), (1, 'the frame is all zero; nothing to localize')]
"""

from .detect import Candidates
from .files import LocalizeRunResult, localize_to_files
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
    "localize_to_files",
    "LocalizeRunResult",
    "FrameResult",
    "Localization",
    "Candidates",
    "CellFit",
]
