"""The forward model: what the microscope records from a given specimen.

* :mod:`~lfmloc.forward.psf` - the wave-optics light-field point-spread
  function (Broxton et al. 2013; Song et al. 2020, supplement A), pattern
  stacks over depths and sub-lenslet offsets, balls;
* :mod:`~lfmloc.forward.simulate` - scenes of cells and beads, raw and white
  images, scattering, camera noise; each cell's footprint alone
  (``cell_footprints``) for recordings;
* :mod:`~lfmloc.forward.activity` - spikes, a calcium indicator's response and a
  slowly drifting background over the frames of a recording;
* :mod:`~lfmloc.forward.crlb` - the Cramer-Rao bound of the camera likelihood.
"""
