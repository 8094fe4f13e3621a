"""The specimen a simulation renders: a scene of cells and beads, and tissue scattering.

:class:`Scene` lists the sources (positions in um, radii, brightness in detected photons),
:func:`random_scene` draws one from a seeded generator, and :class:`Scattering` describes the
tissue (:func:`lfmloc.forward.simulate.simulate` renders all three).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..optics import Microscope

__all__ = ["Scene", "random_scene", "Scattering"]


# ----------------------------------------------------------------------------- scenes
@dataclass(frozen=True, eq=False)
class Scene:
    """Sources in the specimen, sensor frame (um); ``radius_um == 0`` marks a point bead.

    ``axes`` (optional, shape (n, 3)) stretches each cell into an ellipsoid of
    semi-axes ``radius_um * axes`` along (x, y, z); default balls.
    """

    x_um: np.ndarray
    y_um: np.ndarray
    z_um: np.ndarray
    radius_um: np.ndarray
    brightness: np.ndarray
    axes: np.ndarray | None = None

    def __post_init__(self) -> None:
        arrs = [np.atleast_1d(np.asarray(getattr(self, n), dtype=float)) for n in self.columns()]
        n = len(arrs[0])
        if any(a.ndim != 1 or len(a) != n for a in arrs):
            raise InputError("scene columns must be 1-D arrays of the same length")
        for name, a in zip(self.columns(), arrs, strict=True):
            if not np.all(np.isfinite(a)):
                raise InputError(f"scene column {name} has non-finite values")
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if np.any(self.radius_um < 0) or np.any(self.brightness < 0):
            raise InputError("scene radius_um and brightness must be >= 0")
        axes = np.ones((n, 3)) if self.axes is None else np.asarray(self.axes, dtype=float)
        if axes.shape != (n, 3) or not np.all(np.isfinite(axes)) or np.any(axes <= 0):
            raise InputError(f"scene axes must be positive factors of shape ({n}, 3)")
        axes = axes.copy()
        axes.setflags(write=False)
        object.__setattr__(self, "axes", axes)

    @staticmethod
    def columns() -> tuple[str, ...]:
        return ("x_um", "y_um", "z_um", "radius_um", "brightness")

    def __len__(self) -> int:
        return len(self.x_um)

    def table(self) -> dict[str, np.ndarray]:
        """The columns of ``truth.csv`` (with ``axis_x``, ``axis_y``, ``axis_z`` for
        ellipsoids)."""
        out = {c: getattr(self, c) for c in self.columns()}
        if np.any(self.axes != 1.0):
            out.update({f"axis_{a}": self.axes[:, i] for i, a in enumerate("xyz")})
        return out


def random_scene(
    optics: Microscope,
    rng: np.random.Generator | int | None,
    n_cells: int = 20,
    *,
    n_beads: int = 0,
    depth_range_um: tuple[float, float] = (-40.0, 40.0),
    radius_um: float = 5.0,
    brightness_range: tuple[float, float] = (2e4, 1e5),
    min_separation_um: float = 15.0,
    margin_um: float = 10.0,
    sensor_shape_px: tuple[int, int] | None = None,
) -> Scene:
    """Cells (balls) and beads at random positions, at least ``min_separation_um`` apart.

    Lateral positions are uniform over the field of view less ``margin_um``;
    depths uniform in ``depth_range_um``; brightness (detected photons)
    uniform in ``brightness_range``. Beads have radius 0.
    """
    rng = np.random.default_rng(rng)
    if n_cells < 0 or n_beads < 0:
        raise InputError("n_cells and n_beads must be >= 0")
    lo, hi = depth_range_um
    if not lo <= hi:
        raise InputError(f"depth_range_um = {depth_range_um} must be (low, high) with low <= high")
    shape = optics.sensor_shape_px if sensor_shape_px is None else sensor_shape_px
    half = np.array(shape, float) * optics.pixel_size_specimen_um / 2.0 - margin_um
    if np.any(half <= 0):
        raise InputError(
            f"the sensor's field of view ({2 * (half + margin_um).min():.1f} um) is no larger "
            f"than twice the margin of {margin_um} um; use a larger sensor"
        )
    total = n_cells + n_beads
    pts = np.empty((0, 3))
    tries = 0
    while len(pts) < total:
        tries += 1
        if tries > 200 * total + 1000:
            raise InputError(
                f"cannot place {total} sources {min_separation_um} um apart in the volume; "
                "lower the number of cells or the minimum separation"
            )
        p = np.array(
            [rng.uniform(-half[1], half[1]), rng.uniform(-half[0], half[0]), rng.uniform(lo, hi)]
        )
        if len(pts) and np.min(np.linalg.norm(pts - p, axis=1)) < min_separation_um:
            continue
        pts = np.vstack([pts, p])
    radius = np.r_[np.full(n_cells, float(radius_um)), np.zeros(n_beads)]
    bright = rng.uniform(brightness_range[0], brightness_range[1], size=total)
    return Scene(pts[:, 0], pts[:, 1], pts[:, 2], radius, bright)


# ----------------------------------------------------------------------------- models
@dataclass(frozen=True)
class Scattering:
    """Tissue scattering.

    Parameters
    ----------
    scattering_length_um : float
        ``l_s``: ballistic fraction ``exp(-depth / l_s)`` (100 um, brain tissue).
    surface_um : float
        ``z`` of the tissue surface; depth below it is ``z - surface_um``.
    halo_spread : float
        Width of a cell's scattered light, as a fraction of its depth below
        the surface (lateral and axial Gaussian sigma).
    background_photons_per_px : float
        Mean detected photons per camera pixel from the random background.
    correlation_length_um : float
        Correlation length of the random background emission.
    slab_um : (float, float) or None
        Depths of the background emitters; default the scene's depths +- 20 um.
    slice_step_um : float
        Spacing of the background's depth slices.
    """

    scattering_length_um: float = 100.0
    surface_um: float = -60.0
    halo_spread: float = 0.25
    background_photons_per_px: float = 5.0
    correlation_length_um: float = 25.0
    slab_um: tuple[float, float] | None = None
    slice_step_um: float = 5.0

    def __post_init__(self) -> None:
        for name in ("scattering_length_um", "correlation_length_um", "slice_step_um"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} = {v} must be > 0")
        for name in ("halo_spread", "background_photons_per_px"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"{name} = {v} must be >= 0")
        if self.slab_um is not None and not self.slab_um[0] < self.slab_um[1]:
            raise InputError(f"slab_um = {self.slab_um} must be (low, high) with low < high")

    def ballistic_fraction(self, z_um: np.ndarray) -> np.ndarray:
        depth = np.clip(np.asarray(z_um, float) - self.surface_um, 0.0, None)
        return np.exp(-depth / self.scattering_length_um)
