"""
Localizing a few cells
======================

The whole job on one small simulated frame: simulate three cells, calibrate
the grid from a white image, prepare the models for a narrow depth range (the
wave-optics patterns are computed once per instrument and cached on disk),
localize, and compare with the truth.
"""

import matplotlib.pyplot as plt
import numpy as np

from lfmloc import Camera, Microscope
from lfmloc import localize as lz
from lfmloc.decode.calibrate import calibrate_grid
from lfmloc.decode.grid import LensletGrid
from lfmloc.forward.simulate import Scene, simulate, white_image
from lfmloc.localize.evaluate import evaluate

shape = (256, 256)
scope = Microscope.preset("song2020").replace(sensor_shape_px=shape)
true_grid = LensletGrid.from_optics(scope, rotation_deg=1.5, offset_px=(0.2, -0.3))
scene = Scene(
    x_um=[-14.0, 10.0, 3.0],
    y_um=[-9.0, 12.0, -20.0],
    z_um=[-5.0, 1.0, 6.0],
    radius_um=[5.0, 5.0, 5.0],
    brightness=[5e4, 4e4, 6e4],
)
camera = Camera()
raw = simulate(scope, scene, 2, grid=true_grid, camera=camera).raw
white = white_image(scope, true_grid, 2, sensor_shape_px=shape, camera=camera)

grid, _ = calibrate_grid(white, scope)
# a narrow depth range and one ball radius (r* = 5 um, not fitted) keep the one-time build short
settings = lz.Settings(
    depth_min_um=-8.0, depth_max_um=8.0, radius_range_rel=None, small_radius_um=None
)
models = lz.prepare(scope, settings)
cells = lz.localize(raw, models, grid, camera)

truth = np.column_stack([scene.x_um, scene.y_um, scene.z_um])
for p, s in zip(
    cells.positions, np.column_stack([cells.x_sig_um, cells.y_sig_um, cells.z_sig_um]), strict=True
):
    print(
        "x, y, z = " + ", ".join(f"{v:6.2f} +- {e:.2f}" for v, e in zip(p, s, strict=True)) + " um"
    )
print(evaluate(cells.positions, truth).table())

# %%
# The cells over the central view, coloured by depth; the truth as rings.

fig, ax = plt.subplots(figsize=(4.5, 4))
ax.scatter(truth[:, 0], truth[:, 1], s=160, facecolors="none", edgecolors="k", label="truth")
sc = ax.scatter(
    cells.positions[:, 0],
    cells.positions[:, 1],
    c=cells.positions[:, 2],
    cmap="turbo",
    vmin=-8,
    vmax=8,
    label="lfmloc",
)
fig.colorbar(sc, ax=ax, label="z (um)")
ax.set_xlabel("x (um)")
ax.set_ylabel("y (um)")
ax.invert_yaxis()
ax.set_aspect("equal")
ax.legend(fontsize=8)
fig.tight_layout()
