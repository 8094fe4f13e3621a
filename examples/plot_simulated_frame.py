"""
A simulated frame: raw image, views and EPIs
============================================

Three cells at different depths under the paper's instrument, on a small
256 x 256 px sensor with a rotated lenslet grid. The raw frame is what the
camera records; rectifying it gives the 4D light field ``L[i, j, k, l]``
(angle row, angle column, lenslet row, lenslet column), whose views (fixed
angle) and epipolar images (EPIs: one angle and one lenslet coordinate) are
what the localization codes.
"""

import matplotlib.pyplot as plt

from lfmloc import Camera, Microscope
from lfmloc.decode.grid import LensletGrid
from lfmloc.decode.lightfield import rectify
from lfmloc.forward.simulate import Scene, simulate

scope = Microscope.preset("song2020").replace(sensor_shape_px=(256, 256))
grid = LensletGrid.from_optics(scope, rotation_deg=2.0, offset_px=(0.3, -0.2))
scene = Scene(
    x_um=[-15.0, 12.0, 5.0],
    y_um=[-10.0, 8.0, 20.0],
    z_um=[-8.0, 0.0, 8.0],
    radius_um=[5.0, 5.0, 5.0],
    brightness=[5e4, 5e4, 5e4],
)
camera = Camera()  # the simulator's camera: 100 ADU offset, 1 e/ADU, 1.6 e read noise
sim = simulate(scope, scene, 1, grid=grid, camera=camera)
print(f"raw frame {sim.raw.shape}, {sim.raw.dtype}, counts {sim.raw.min()}..{sim.raw.max()} ADU")

# %%
# Decode: photons from counts, then resample every lenslet to ``N x N``
# pixels (19 for the paper's 19.23 px lenslets).

photons = camera.to_photons(sim.raw)
lf = rectify(photons, scope, grid)
n = lf.n_angular
print(f"light field {lf.shape} (N, N, K, L)")

fig, axes = plt.subplots(1, 3, figsize=(10, 3.4))
axes[0].imshow(sim.raw, cmap="gray")
axes[0].set_title("raw frame (ADU)")
axes[1].imshow(lf.view(n // 2, n // 2), cmap="gray")
axes[1].set_title("central view")
axes[2].imshow(lf.view(n // 2, 2), cmap="gray")
axes[2].set_title("a side view")
for ax in axes:
    ax.set_xticks([])
    ax.set_yticks([])
fig.tight_layout()

# %%
# A horizontal EPI through the lenslet row of the first cell: a cell at depth
# ``z`` draws a line whose slope is set by ``z`` (vertical at the native
# plane), which is why a dictionary of depth atoms can code it.

central = lf.view(n // 2, n // 2)
k0 = int(central.sum(axis=1).argmax())  # the brightest lenslet row
epi = lf.epi_horizontal(k0=k0)  # E[j, l], shape (N, L)
fig, ax = plt.subplots(figsize=(6, 3))
ax.imshow(epi, aspect="auto", cmap="magma", interpolation="nearest")
ax.set_xlabel("lenslet column l")
ax.set_ylabel("angle column j")
ax.set_title(f"horizontal EPI of lenslet row {k0}")
fig.tight_layout()
