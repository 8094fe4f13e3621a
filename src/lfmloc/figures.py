"""Figures a person looks at (matplotlib, imported only here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .lightfield import LightField

__all__ = ["views_figure", "atoms_figure", "report_figures"]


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


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def atoms_figure(dictionary, path: str | Path, n_show: int = 9) -> Path:
    """A row of atoms (EPIs, angle x lenslet) at evenly spaced depths."""
    plt = _plt()
    d = dictionary
    idx = np.unique(np.linspace(0, d.n_atoms - 1, min(n_show, d.n_atoms)).round().astype(int))
    fig, ax = plt.subplots(1, len(idx), figsize=(2.0 * len(idx), 3.2), squeeze=False)
    h = d.centre
    um = d.optics.lenslet_pitch_specimen_um
    for a, m in zip(ax[0], idx, strict=True):
        a.imshow(d.atoms[m], cmap="magma", aspect="auto", extent=[-(h + 0.5) * um, (h + 0.5) * um,
                 d.atoms.shape[1] - 0.5, -0.5])  # fmt: skip
        a.set_title(f"z = {d.depths_um[m]:g} um", fontsize=9)
        a.set_xlabel("x (um)")
        if a is ax[0, 0]:
            a.set_ylabel("angular sample j")
        else:
            a.set_yticks([])
    fig.suptitle(f"{d.kind} atoms (r* = {d.radius_um:g} um)" if d.kind == "ball" else
                 f"{d.kind} atoms")  # fmt: skip
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def report_figures(result, outdir: str | Path, overwrite: bool = False) -> list[Path]:
    """Figures of one localized frame: detections, EPIs, coefficient maps, 3D scatter.

    ``result`` is a :class:`lfmloc.localize.Localization` kept with its
    intermediate arrays.
    """
    from .errors import InputError
    from .grid import specimen_to_sensor_px

    if result.lightfield is None or result.coef_h is None:
        raise InputError("the result holds no intermediate arrays (keep_intermediate=False)")
    plt = _plt()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    names = {k: outdir / f"{k}.png" for k in ("detections", "epis", "coefficients", "cells3d")}
    for p in names.values():
        if p.exists() and not overwrite:
            raise InputError(f"{p} exists; pass --force to overwrite it")
    lf, fg = result.lightfield, result.foreground
    n = lf.n_angular
    c = n // 2
    grid = lf.grid
    optics = lf.optics
    # lenslet-index coordinates of the cells (for drawing on views)
    rows, cols = specimen_to_sensor_px(optics, result.x_um, result.y_um)
    kf, lfc = grid.sensor_to_lenslet(rows, cols)
    kf = kf - lf.first_lenslet[0]
    lfc = lfc - lf.first_lenslet[1]
    # 1. central view with detections
    fig, ax = plt.subplots(1, 2, figsize=(13, 6))
    ax[0].imshow(lf.view(c, c), cmap="gray")
    sc = ax[0].scatter(lfc, kf, c=result.z_um, cmap="coolwarm", s=50, marker="x",
                       vmin=-60, vmax=60)  # fmt: skip
    ax[0].set_title(f"central view, {len(result)} cells (colour: z um)")
    ax[0].set_xlabel("lenslet column l")
    ax[0].set_ylabel("lenslet row k")
    fig.colorbar(sc, ax=ax[0], fraction=0.046)
    ax[1].imshow(fg.view(c, c), cmap="gray")
    ax[1].scatter(lfc, kf, c="r", marker="+", s=40)
    ax[1].set_title("purified central view")
    fig.tight_layout()
    fig.savefig(names["detections"], dpi=80)
    plt.close(fig)
    # 2. EPIs through the brightest cell: data, coefficients, and the fitted atoms
    from .csc import reconstruct
    from .localize import epi_signals

    sh, _ = epi_signals(fg.data)
    kk = int(np.clip(np.round(kf[0]), 0, sh.shape[0] - 1)) if len(result) else sh.shape[0] // 2
    coef = result.coef_h[kk]  # (L, M), photons
    depths = result.settings.depths_um
    fig, ax = plt.subplots(3, 1, figsize=(12, 9), sharex=True)
    ax[0].imshow(sh[kk], cmap="gray", aspect="auto")
    ax[0].set_title(f"horizontal EPI of lenslet row {kk} (purified): angle j x lenslet l")
    ax[1].imshow(coef.T, cmap="magma", aspect="auto", origin="lower",
                 extent=[-0.5, coef.shape[0] - 0.5, depths[0], depths[-1]])  # fmt: skip
    ax[1].set_title("coefficients (photons)")
    ax[1].set_ylabel("depth (um)")
    if result.dictionary is not None:
        d = result.dictionary
        scale = np.where(d.norms > 0, d.norms, 1.0)
        x = (coef * scale[None, :]).T[None].astype(np.float32)  # (1, M, L) unit-atom coefficients
        fit = reconstruct(d.atoms, x)[0]
        ax[2].imshow(fit, cmap="gray", aspect="auto", vmin=0, vmax=float(sh[kk].max()))
        ax[2].set_title("the fitted atoms: sum of atoms x coefficients")
    ax[2].set_xlabel("lenslet column l")
    fig.tight_layout()
    fig.savefig(names["epis"], dpi=80)
    plt.close(fig)
    # 3. coefficient maps
    fig, ax = plt.subplots(1, 2, figsize=(13, 6))
    ax[0].imshow(result.coef_h.max(axis=2), cmap="magma")
    ax[0].set_title("horizontal-EPI coefficients, max over depth")
    if result.coef_v is not None:
        ax[1].imshow(result.coef_v.max(axis=2), cmap="magma")
        ax[1].set_title("vertical-EPI coefficients, max over depth")
    for a in ax:
        a.scatter(lfc, kf, facecolors="none", edgecolors="c", s=80)
        a.set_xlabel("lenslet column l")
        a.set_ylabel("lenslet row k")
    fig.tight_layout()
    fig.savefig(names["coefficients"], dpi=80)
    plt.close(fig)
    # 4. 3D scatter
    fig = plt.figure(figsize=(7, 6))
    a3 = fig.add_subplot(projection="3d")
    s3 = a3.scatter(result.x_um, result.y_um, result.z_um, c=result.z_um, cmap="coolwarm",
                    vmin=-60, vmax=60)  # fmt: skip
    a3.set_xlabel("x (um)")
    a3.set_ylabel("y (um)")
    a3.set_zlabel("z (um, deeper >)")
    a3.invert_zaxis()
    fig.colorbar(s3, fraction=0.03)
    a3.set_title(f"{len(result)} cells")
    fig.savefig(names["cells3d"], dpi=80)
    plt.close(fig)
    return list(names.values())
