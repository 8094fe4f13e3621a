"""
Calibrating the lenslet grid from a white image
===============================================

A white (flat-field) image shows every lenslet's micro-image. lfmloc fits the
lattice of their centres (pitch, rotation, origin) and reports how far each
measured centre lies from the fitted lattice. Here the true grid is known, so
the estimate can be checked against it.
"""

import matplotlib.pyplot as plt
import numpy as np

from lfmloc import Camera, Microscope
from lfmloc.decode.calibrate import calibrate_grid
from lfmloc.decode.grid import LensletGrid
from lfmloc.forward.simulate import white_image

scope = Microscope.preset("song2020").replace(sensor_shape_px=(320, 320))
truth = LensletGrid.from_optics(scope, rotation_deg=-1.32, offset_px=(0.31, -0.27))
white = white_image(scope, truth, 3, sensor_shape_px=(320, 320), camera=Camera())

grid, report = calibrate_grid(white, scope)
print(
    f"pitch {grid.pitch_px[0]:.4f} x {grid.pitch_px[1]:.4f} px "
    f"(true {truth.pitch_px[0]:.4f}), rotation {grid.rotation_deg:+.3f} deg "
    f"(true {truth.rotation_deg:+.3f})"
)
print(
    f"{report.n_lenslets_fitted} lenslets fitted, {report.n_rejected} rejected, "
    f"residual {report.residual_rms_px:.3f} px rms"
)

# %%
# The estimated centres against the true ones, over every lenslet wholly on
# the sensor.

rows, cols = grid.lenslet_range((320, 320))
k, l = np.meshgrid(np.array(rows), np.array(cols), indexing="ij")
r_est, c_est = grid.lenslet_to_sensor(k.ravel(), l.ravel())
r_true, c_true = truth.lenslet_to_sensor(k.ravel(), l.ravel())
err = np.hypot(r_est - r_true, c_est - c_true)
print(f"centres within {err.max():.3f} px of the truth (rms {np.sqrt(np.mean(err**2)):.3f} px)")

fig, ax = plt.subplots(figsize=(4.5, 4.5))
ax.imshow(white, cmap="gray")
ax.plot(c_est, r_est, "+", color="tab:orange", ms=5, label="estimated centres")
ax.set_xlim(0, 120)
ax.set_ylim(120, 0)
ax.set_title("white image (a corner) and the fitted lattice")
ax.legend(loc="lower right", fontsize=8)
fig.tight_layout()
