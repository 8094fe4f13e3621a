"""Figures a person looks at (matplotlib, imported only here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .lightfield import LightField

__all__ = ["views_figure"]


def views_figure(lf: LightField, path: str | Path) -> Path:
    """View mosaic, central view, and a horizontal and a vertical EPI through the brightest cell.

    Axes: lenslets converted to um at the specimen, angular pixels to
    image-side radians behind a lenslet.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, _, kk, ll = lf.shape
    c = n // 2
    centre = lf.view(c, c)
    k0, l0 = np.unravel_index(np.argmax(np.where(lf.mask, centre, -np.inf)), centre.shape)
    um = lf.um_per_lenslet
    rad = lf.rad_per_angular_px
    x = (np.arange(ll) - ll / 2) * um
    y = (np.arange(kk) - kk / 2) * um
    th = (np.arange(n) - c) * rad
    fig, ax = plt.subplots(2, 2, figsize=(12, 10))
    ax[0, 0].imshow(lf.mosaic(), cmap="gray")
    ax[0, 0].set_title(f"view mosaic ({n} x {n} views)")
    ax[0, 0].axis("off")
    ext = [x[0], x[-1] + um, y[-1] + um, y[0]]
    ax[0, 1].imshow(centre, cmap="gray", extent=ext)
    ax[0, 1].plot(x[l0] + um / 2, y[k0] + um / 2, "r+", ms=14)
    ax[0, 1].set_title("central view (+ brightest lenslet)")
    ax[0, 1].set_xlabel("x (um, lenslet grid)")
    ax[0, 1].set_ylabel("y (um, lenslet grid)")
    eh = lf.epi_horizontal(c, int(k0))
    ax[1, 0].imshow(eh, cmap="gray", aspect="auto", extent=[x[0], x[-1] + um, th[-1], th[0]])
    ax[1, 0].set_title(f"horizontal EPI E[j, l], lenslet row {k0}")
    ax[1, 0].set_xlabel("x (um)")
    ax[1, 0].set_ylabel("angle (rad)")
    ev = lf.epi_vertical(c, int(l0))
    ax[1, 1].imshow(ev, cmap="gray", aspect="auto", extent=[y[0], y[-1] + um, th[-1], th[0]])
    ax[1, 1].set_title(f"vertical EPI E[i, k], lenslet column {l0}")
    ax[1, 1].set_xlabel("y (um)")
    ax[1, 1].set_ylabel("angle (rad)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
