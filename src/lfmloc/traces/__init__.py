"""Traces: every cell's position and activity from a light-field recording.

The flow (``lfmloc traces``, run by :func:`~lfmloc.traces.run.extract_traces`), one
module each:

* :mod:`~lfmloc.traces.summary` - one pass over the recording for its mean and
  standard deviation over time (a chunk of frames in memory at a time);
* positions: the summary image localized with the single-frame pipeline
  (:func:`lfmloc.localize.localize`), see :func:`~lfmloc.traces.summary.summary_frame`;
* :mod:`~lfmloc.traces.demix` - each cell's footprint from the forward model at
  its fitted position, a smooth background basis, and per frame the
  non-negative least-squares weights of all of them (the Gram matrix built once);
* :mod:`~lfmloc.traces.edge` - which cells lie too far off the sensor's edge for their
  traces to be demixed reliably (flagged in cells.csv, left out of the figure);
* :mod:`~lfmloc.traces.dff` - ΔF/F against a running low percentile;
* :mod:`~lfmloc.traces.spikes` - spikes by deconvolution under an AR(1) model of the
  indicator (OASIS's pooling of adjacent violators; ``--spikes``);
* :mod:`~lfmloc.traces.nwb` - the cells, traces and ΔF/F as a Neurodata Without Borders
  file (``--nwb``; the optional ``pynwb``, imported only there);
* :mod:`~lfmloc.traces.table` - the tables' ``frame``, ``cell_<id>`` columns;
* :mod:`~lfmloc.traces.run` - :func:`extract_traces`: all of the above for one
  recording, in memory or written as the chunks finish; what it writes
  (:mod:`~lfmloc.traces.outputs`), how an interrupted run goes on
  (:mod:`~lfmloc.traces.resume`) and the chunks on a dask cluster
  (:mod:`~lfmloc.traces.cluster`) in modules of their own.

A recording (an array here; :func:`lfmloc.data.open_data` opens a file, and
``out_dir`` writes the tables as ``lfmloc traces`` does, a chunk at a time):

>>> import numpy as np
>>> from lfmloc import Microscope
>>> from lfmloc.camera import Camera
>>> from lfmloc.decode.grid import LensletGrid
>>> from lfmloc.forward.simulate import Scene, cell_footprints
>>> from lfmloc.localize import Settings
>>> from lfmloc.traces import TracesSettings, extract_traces
>>> optics = Microscope.preset("song2020").replace(sensor_shape_px=(256, 256))
>>> grid, camera = LensletGrid.from_optics(optics), Camera()
>>> scene = Scene(x_um=[-20.0, 15.0], y_um=[10.0, -15.0], z_um=[-5.0, 6.0],
...               radius_um=[5.0, 5.0], brightness=[5e4, 4e4])
>>> footprints = cell_footprints(optics, scene, grid=grid)  # photons per photon emitted
>>> rng = np.random.default_rng(0)
>>> photons = 4e4 * (1 + rng.random((30, 2)))  # each cell's photons in 30 frames
>>> frames = np.stack([camera.record(np.tensordot(p, footprints, axes=1) + 2.0, rng)
...                    for p in photons])
>>> settings = TracesSettings(localize=Settings(depth_min_um=-12, depth_max_um=12,
...                                             radius_range_rel=None))
>>> res = extract_traces(frames, settings, optics=optics, grid=grid, camera=camera)
>>> res.n_cells, res.traces.shape, res.dff.shape
(2, (30, 2), (30, 2))
>>> order = np.argsort(res.cells["x_um"])  # the cells as the scene lists them
>>> [bool(np.corrcoef(res.traces[:, j], photons[:, i])[0, 1] > 0.99)
...  for i, j in enumerate(order)]
[True, True]
"""

from .demix import Demixer, background_basis
from .dff import DFF_PERCENTILE, DFF_WINDOW_S, dff
from .run import TracesResult, TracesSettings, extract_traces
from .spikes import SpikeEstimate, deconvolve, infer_spikes
from .summary import Summary, summarize, summary_frame

__all__ = [
    "TracesSettings",
    "TracesResult",
    "extract_traces",
    "Demixer",
    "background_basis",
    "dff",
    "DFF_PERCENTILE",
    "DFF_WINDOW_S",
    "SpikeEstimate",
    "deconvolve",
    "infer_spikes",
    "Summary",
    "summarize",
    "summary_frame",
]
