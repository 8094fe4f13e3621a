"""
The instrument's numbers
========================

A :class:`~lfmloc.optics.Microscope` holds what a microscopist reads off the
components (objective, tube lens, microlens array, camera) and derives every
quantity the rest of lfmloc needs. Here, the paper's instrument (Song et al.
2020), the numbers that follow from it, and the same instrument with another
emission wavelength.
"""

import matplotlib.pyplot as plt
import numpy as np

from lfmloc import Microscope

scope = Microscope.preset("song2020")
print(
    f"objective {scope.magnification:g}x / NA {scope.numerical_aperture:g}, "
    f"medium index {scope.medium_index:g}"
)
print(
    f"lenslets: pitch {scope.lenslet_pitch_um:g} um, focal length "
    f"{scope.lenslet_focal_length_um:g} um"
)
print(f"camera pixels: {scope.pixel_size_um:g} um, {scope.pixels_per_lenslet:.2f} per lenslet")
print(
    f"emission wavelength {scope.wavelength_um:g} um; collection efficiency "
    f"{scope.collection_efficiency:.3f} of the emitted photons"
)

# %%
# An instrument is frozen: :meth:`~lfmloc.optics.Microscope.replace` gives a
# changed copy, validated like the original. The fraction of the light the
# objective collects depends on its NA only; the pixels per lenslet on the
# lenslet pitch, the magnification and the pixel size.

nas = np.linspace(0.3, 1.0, 8)
eff = [scope.replace(numerical_aperture=na).collection_efficiency for na in nas]
fig, ax = plt.subplots(figsize=(4, 3))
ax.plot(nas, eff, "o-")
ax.set_xlabel("numerical aperture")
ax.set_ylabel("collection efficiency")
ax.set_title("water immersion (n = 1.33)")
fig.tight_layout()
