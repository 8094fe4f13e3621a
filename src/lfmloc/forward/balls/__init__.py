"""Balls (uniform spheres and ellipsoids of fluorescence) on a source lattice.

* :mod:`~lfmloc.forward.balls.weights` - a ball's weights on the lattice of a
  pattern stack (:class:`BallWeight` records), its depth slices and strides;
* :mod:`~lfmloc.forward.balls.render` - the :class:`Canvas` patterns are
  added into, one ball's pattern or light field, the rectification blur;
* :mod:`~lfmloc.forward.balls.sweep` - ball stacks: a ball on every lattice
  node, swept through the point patterns' depths once and cached.
"""

from .render import (
    RECTIFICATION_BLUR,
    Canvas,
    ball_light_field,
    ball_pattern,
    blur_as_rectified,
    image_to_lightfield,
    render_weights,
    source_light_field,
)
from .sweep import BALL_MODULES, missing_depths, source_stack
from .weights import (
    MAX_BALL_RADIUS_UM,
    STRIDE_FOOTPRINT_LENSLETS,
    STRIDE_LATTICE_UM,
    BallWeight,
    ball_slice_weights,
    ball_strides,
    ball_weights,
    ball_weights_raw,
    check_lattice_depths,
    stack_depths,
)

__all__ = [
    "BALL_MODULES",
    "MAX_BALL_RADIUS_UM",
    "RECTIFICATION_BLUR",
    "STRIDE_FOOTPRINT_LENSLETS",
    "STRIDE_LATTICE_UM",
    "BallWeight",
    "Canvas",
    "ball_light_field",
    "ball_pattern",
    "ball_slice_weights",
    "ball_strides",
    "ball_weights",
    "ball_weights_raw",
    "blur_as_rectified",
    "check_lattice_depths",
    "image_to_lightfield",
    "missing_depths",
    "render_weights",
    "source_light_field",
    "source_stack",
    "stack_depths",
]
