"""Traces: every cell's position and activity from a light-field recording.

The flow (``lfmloc traces``), one module each:

* :mod:`~lfmloc.traces.summary` - one pass over the recording for its mean and
  standard deviation over time (a chunk of frames in memory at a time);
* positions: the summary image localized with the single-frame pipeline
  (:func:`lfmloc.localize.localize`), see :func:`~lfmloc.traces.summary.summary_frame`;
* :mod:`~lfmloc.traces.demix` - each cell's footprint from the forward model at
  its fitted position, a smooth background basis, and per frame the
  non-negative least-squares weights of all of them (the Gram matrix built once);
* :mod:`~lfmloc.traces.dff` - ΔF/F against a running low percentile;
* :mod:`~lfmloc.traces.spikes` - spikes by deconvolution under an AR(1) model of the
  indicator (OASIS's pooling of adjacent violators; ``--spikes``);
* :mod:`~lfmloc.traces.nwb` - the cells, traces and ΔF/F as a Neurodata Without Borders
  file (``--nwb``; the optional ``pynwb``, imported only there).

>>> from lfmloc.traces import Demixer, dff     # doctest: +SKIP
"""

from .demix import Demixer, background_basis
from .dff import DFF_PERCENTILE, DFF_WINDOW_S, dff
from .spikes import SpikeEstimate, deconvolve, infer_spikes
from .summary import Summary, summarize, summary_frame

__all__ = [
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
