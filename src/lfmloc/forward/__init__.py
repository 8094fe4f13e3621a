"""The forward model: what the microscope records from a given specimen.

The wave-optics light-field point-spread function (Broxton et al. 2013; Song
et al. 2020, supplement A), one job a module:

* :mod:`~lfmloc.forward.pupil` - Zernike pupil aberrations;
* :mod:`~lfmloc.forward.sampling` - the model's discretisation, windows and
  depth limits;
* :mod:`~lfmloc.forward.debye` - the Debye field at the native object plane;
* :mod:`~lfmloc.forward.propagate` - lenslets, propagation to the sensor and
  point patterns (the whole chain is described there);
* :mod:`~lfmloc.forward.stacks` - pattern stacks over depths and sub-lenslet
  offsets, and their symmetries;
* :mod:`~lfmloc.forward.build` - the pattern builder and its cache keys;
* :mod:`~lfmloc.forward.balls` - balls on the source lattice: weights,
  rendering, ball stacks.

The names of these modules are exported here. Further modules:

* :mod:`~lfmloc.forward.simulate` - scenes of cells and beads, raw and white
  images, scattering, camera noise; each cell's footprint alone
  (``cell_footprints``) for recordings;
* :mod:`~lfmloc.forward.activity` - spikes, a calcium indicator's response and a
  slowly drifting background over the frames of a recording;
* :mod:`~lfmloc.forward.crlb` - the Cramer-Rao bound of the camera likelihood.
"""

from .balls import (
    MAX_BALL_RADIUS_UM,
    BallWeight,
    Canvas,
    ball_light_field,
    ball_pattern,
    ball_slice_weights,
    ball_strides,
    ball_weights,
    ball_weights_raw,
    blur_as_rectified,
    check_lattice_depths,
    image_to_lightfield,
    missing_depths,
    render_weights,
    source_light_field,
    source_stack,
    stack_depths,
)
from .build import MAX_STACK_BYTES, PSF_FIELDS, PatternComputer, optics_key, pattern_stack
from .debye import debye_profile
from .propagate import point_pattern
from .pupil import noll_to_nm, pupil_is_radial, pupil_phase_rad, transverse_aberration_um, zernike
from .sampling import (
    Sampling,
    check_depths_in_model,
    choose_sampling,
    fft_length,
    footprint_radius_lenslets,
    gauss_legendre_order,
    max_depth_um,
)
from .stacks import PatternStack, lattice_offsets_um, stored_offset_pairs, unique_offset_pairs

__all__ = [
    "MAX_BALL_RADIUS_UM",
    "MAX_STACK_BYTES",
    "PSF_FIELDS",
    "BallWeight",
    "Canvas",
    "PatternComputer",
    "PatternStack",
    "Sampling",
    "ball_light_field",
    "ball_pattern",
    "ball_slice_weights",
    "ball_strides",
    "ball_weights",
    "ball_weights_raw",
    "blur_as_rectified",
    "check_depths_in_model",
    "check_lattice_depths",
    "choose_sampling",
    "debye_profile",
    "fft_length",
    "footprint_radius_lenslets",
    "gauss_legendre_order",
    "image_to_lightfield",
    "lattice_offsets_um",
    "max_depth_um",
    "missing_depths",
    "noll_to_nm",
    "optics_key",
    "pattern_stack",
    "point_pattern",
    "pupil_is_radial",
    "pupil_phase_rad",
    "render_weights",
    "source_light_field",
    "source_stack",
    "stack_depths",
    "stored_offset_pairs",
    "transverse_aberration_um",
    "unique_offset_pairs",
    "zernike",
]
