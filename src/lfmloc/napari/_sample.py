"""napari's File > Open Sample: a small light-field frame simulated on the fly, with its truth.

Nothing is stored or downloaded: :func:`make_sample` simulates a 256 x 256 px
frame of three cells with the paper's instrument from a fixed seed (a few
seconds; the first time, the wave-optics patterns are computed and cached,
some 20 s on two cores).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from ._layers import LayerData, cells_layer, lattice_layer, raw_layer

if TYPE_CHECKING:
    import numpy as np

    from ..decode.grid import LensletGrid
    from ..forward.simulate import Scene
    from ..optics import Microscope

__all__ = [
    "SAMPLE_SHAPE_PX",
    "SAMPLE_SEED",
    "Sample",
    "sample_scene",
    "simulate_sample",
    "make_sample",
]

SAMPLE_SHAPE_PX = (256, 256)
SAMPLE_SEED = 7


def sample_scene():
    """The three cells of the sample (sensor frame, um; 5 um radius; depths -8..9 um)."""
    from ..forward.simulate import Scene

    return Scene(
        x_um=[-15.0, 10.0, 16.0],
        y_um=[-12.0, -6.0, 14.0],
        z_um=[-8.0, 3.0, 9.0],
        radius_um=[5.0, 5.0, 5.0],
        brightness=[5e4, 4e4, 6e4],
    )


@dataclass(frozen=True, eq=False)
class Sample:
    """The simulated sample and its truth.

    Attributes
    ----------
    raw : ndarray of uint16, shape (256, 256)
        The frame (ADU) from the simulator's camera: 100 ADU offset, 1 e/ADU.
    white : ndarray of uint16, shape (256, 256)
        The white image (ADU) of the same grid.
    grid : LensletGrid
        The true lenslet grid, rotated by -1.1 deg.
    scene : Scene
        The cells simulated (:func:`sample_scene`).
    optics : Microscope
        The ``song2020`` preset on a 256 x 256 px sensor.
    """

    raw: np.ndarray
    white: np.ndarray
    grid: LensletGrid
    scene: Scene
    optics: Microscope


def simulate_sample() -> Sample:
    """The sample's raw frame, white image, grid, truth and optics (a few seconds).

    Returns
    -------
    Sample
    """
    from ..camera import Camera
    from ..decode.grid import LensletGrid
    from ..forward.simulate import simulate, white_image
    from ..optics import Microscope

    optics = Microscope.preset("song2020").replace(sensor_shape_px=SAMPLE_SHAPE_PX)
    grid = LensletGrid.from_optics(optics, rotation_deg=-1.1, offset_px=(0.27, -0.35))
    scene = sample_scene()
    sim = simulate(optics, scene, SAMPLE_SEED, grid=grid, camera=Camera())
    white = white_image(optics, grid, SAMPLE_SEED + 1, camera=Camera())
    return Sample(raw=sim.raw, white=white, grid=grid, scene=scene, optics=optics)


def make_sample() -> list[LayerData]:
    """The sample as napari layers: ``raw (px)``, ``white (px)``, the true ``lattice (px)``
    and ``truth (um)`` (rings coloured by depth)."""
    s = simulate_sample()
    return [
        raw_layer(s.raw, "raw (px)", "lfmloc sample"),
        _hidden(raw_layer(s.white, "white (px)", "lfmloc sample")),
        lattice_layer(s.grid, SAMPLE_SHAPE_PX, "true lattice (px)", "lfmloc sample"),
        cells_layer(s.scene.table(), "truth (um)", truth=True),
    ]


def _hidden(layer: LayerData) -> LayerData:
    data, kwargs, kind = layer
    return data, {**kwargs, "visible": False}, kind
