"""lfmloc: 3D localization of cells in light-field microscopy.

Conventions used everywhere (see the README):

* Specimen coordinates in micrometres: ``x`` along sensor columns, ``y`` along
  sensor rows, origin on the optical axis at the sensor centre (pixel
  coordinate ``((rows - 1) / 2, (cols - 1) / 2)``), ``z = 0`` at the native
  object plane, ``z > 0`` farther from the objective (deeper).
* Sensor coordinates in pixels, ``(row, col)``, pixel (0, 0)'s centre at (0, 0).
* The 4D light field is indexed ``[i, j, k, l]`` = (angle row, angle col,
  lenslet row, lenslet col).
"""

from .errors import InputError, LfmlocError, OpticsError
from .optics import Microscope

__version__ = "0.1.0"

__all__ = ["Microscope", "LfmlocError", "OpticsError", "InputError", "__version__"]
