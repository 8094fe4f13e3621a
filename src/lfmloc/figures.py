"""Figures a person looks at (matplotlib, imported only here).

Every axis is in physical units (um at the specimen, mrad of the image-side
ray angle) or, where it counts samples, has whole-number ticks; every colour
has a bar with its unit, and markers have a legend. Positions of cells are in
the sensor frame (um); views are drawn along the lenslet grid, whose rotation
against the sensor frame their titles give. Depth is coloured with
:func:`depth_colormap`, which has no near-white or near-black colour.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .decode.lightfield import LightField

__all__ = [
    "views_figure",
    "views_light_field",
    "atoms_figure",
    "report_figures",
    "REPORT_FIGURES",
    "traces_figure",
    "depth_colormap",
]

#: The files :func:`report_figures` writes (checked free before a run starts).
REPORT_FIGURES = ("detections.png", "epis.png", "coefficients.png", "cells3d.png")


def _robust_max(img: np.ndarray) -> float | None:
    """The grey scale's top: the 99.5th percentile, so that one bright bead in a field of
    hundreds does not leave the others black (None for an empty image)."""
    return _display_range(img)[1]


def _display_range(img: np.ndarray, low: float = 0.5, high: float = 99.5) -> tuple:
    """A grey scale ``(vmin, vmax)`` from the ``low`` and ``high`` percentiles of the finite
    pixels (of the positive ones when most pixels are 0, as in a light field's dark
    gaps between micro-images), so a few bright pixels do not leave the rest black;
    ``(None, None)`` for an empty image."""
    v = np.asarray(img, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return None, None
    positive = v[v > 0]
    if positive.size and positive.size < v.size / 2:
        v = positive
    lo, hi = (float(x) for x in np.percentile(v, [low, high]))
    if hi <= lo:
        hi = float(v.max()) if v.max() > lo else lo + 1.0
    return lo, hi


def depth_colormap():
    """The colour map of depth: plasma without its near-black and near-white ends (blue
    violet to amber), visible on grey images and on white, perceptually uniform."""
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    return ListedColormap(colormaps["plasma"](np.linspace(0.12, 0.88, 256)), name="lfmloc_depth")


def _integer_ticks(axis) -> None:
    """Ticks at whole numbers only (an axis of indices)."""
    from matplotlib.ticker import MaxNLocator

    axis.set_major_locator(MaxNLocator(integer=True))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path, dpi: int = 90) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    _plt().close(fig)
    return path


def _extent_um(lf: LightField) -> tuple[list[float], np.ndarray, np.ndarray]:
    """imshow extent of a view in um at the specimen along the lenslet grid (centred), and
    the lenslet centres."""
    _, _, kk, ll = lf.shape
    um = lf.um_per_lenslet
    x = (np.arange(ll) - (ll - 1) / 2) * um
    y = (np.arange(kk) - (kk - 1) / 2) * um
    return [x[0] - um / 2, x[-1] + um / 2, y[-1] + um / 2, y[0] - um / 2], x, y


#: Axis labels of views (um at the specimen, along the lenslet grid).
X_GRID, Y_GRID = "x (um, along the lenslet grid)", "y (um, along the lenslet grid)"


def _grid_note(lf: LightField) -> str:
    """How the views' axes sit in the sensor frame (empty for an unrotated grid)."""
    rot = float(lf.grid.rotation_deg)
    return f"; axes {rot:+.2f} deg from the sensor frame" if abs(rot) >= 0.005 else ""


def views_light_field(raw: np.ndarray, optics, grid, source: str = "the frame") -> LightField:
    """The light field :func:`views_figure` draws of a raw frame: the frame less its 1st
    percentile (the camera offset and a flat background), rectified.

    Parameters
    ----------
    raw : ndarray, shape (rows, cols)
        The camera frame (counts or photons).
    optics : Microscope
    grid : LensletGrid
        The lenslet grid on this sensor.
    source : str
        How messages name the frame.

    Raises
    ------
    InputError
        For a frame that is not finite or is uniform (all zero, say): nothing to draw.
    """
    from .decode.lightfield import rectify
    from .errors import InputError

    raw = np.asarray(raw, float)
    if raw.ndim != 2 or raw.size == 0:
        raise InputError(f"{source} has shape {raw.shape}; expected one 2-D frame")
    if not np.all(np.isfinite(raw)):
        raise InputError(f"{source} has NaN or infinite pixels; nothing sensible to draw")
    lo, hi = float(raw.min()), float(raw.max())
    if hi == lo:
        what = "all zero" if hi == 0 else f"uniform ({hi:g} everywhere)"
        raise InputError(f"{source} is {what}: no light field to draw; check the file or frame")
    sized = optics.replace(sensor_shape_px=raw.shape)
    return rectify(raw - np.percentile(raw, 1), sized, grid)


def views_figure(lf: LightField, path: str | Path, *, title: str | None = None) -> Path:
    """View mosaic, central view, and a horizontal and a vertical EPI through the brightest lenslet.

    The mosaic's tile ``(i, j)`` is the view of angular pixel ``(i, j)``
    (labelled by its image-side angle, mrad); views and EPIs have axes in um at the
    specimen along the lenslet grid (centred) and mrad. Every panel has a colour bar;
    grey scales run from the 0.5th to the 99.5th percentile (:func:`_display_range`).
    ``title`` (e.g. which frame of a stack) heads the figure.
    """
    plt = _plt()
    n, _, kk, ll = lf.shape
    c = n // 2
    centre = lf.view(c, c)
    k0, l0 = np.unravel_index(np.argmax(np.where(lf.mask, centre, -np.inf)), centre.shape)
    ext, x, y = _extent_um(lf)
    um = lf.um_per_lenslet
    mrad = lf.rad_per_angular_px * 1e3
    th = (np.arange(n) - c) * mrad
    unit = "photons per rectified pixel"
    fig, ax = plt.subplots(2, 2, figsize=(14, 11), layout="constrained")
    mosaic = lf.mosaic()
    lo, hi = _display_range(mosaic)
    mos = ax[0, 0].imshow(
        mosaic,
        cmap="gray",
        extent=[-0.5, n - 0.5, n - 0.5, -0.5],
        vmin=lo,
        vmax=hi,
        interpolation="nearest",
    )
    ticks = np.unique(np.linspace(0, n - 1, 5).round().astype(int))
    ax[0, 0].set_xticks(ticks, [f"{th[t]:.0f}" for t in ticks])
    ax[0, 0].set_yticks(ticks, [f"{th[t]:.0f}" for t in ticks])
    ax[0, 0].set_xlabel("view: angle j (mrad, image side)")
    ax[0, 0].set_ylabel("view: angle i (mrad, image side)")
    ax[0, 0].set_title(f"view mosaic: tile (i, j) = view of angular pixel (i, j), {n} x {n}")
    fig.colorbar(mos, ax=ax[0, 0], fraction=0.046, label=unit)
    lo, hi = _display_range(centre)
    im = ax[0, 1].imshow(centre, cmap="gray", extent=ext, vmin=lo, vmax=hi)
    ax[0, 1].plot(x[l0], y[k0], "r+", ms=14, label="brightest lenslet (EPIs below)")
    ax[0, 1].legend(loc="upper right", fontsize=8)
    ax[0, 1].set_title(f"central view (i, j) = ({c}, {c}){_grid_note(lf)}")
    ax[0, 1].set_xlabel(X_GRID)
    ax[0, 1].set_ylabel(Y_GRID)
    fig.colorbar(im, ax=ax[0, 1], fraction=0.046, label=unit)
    half = mrad / 2
    for a, epi, across, where, label in (
        (ax[1, 0], lf.epi_horizontal(c, int(k0)), x, f"y = {y[k0]:.0f} um", "horizontal"),
        (ax[1, 1], lf.epi_vertical(c, int(l0)), y, f"x = {x[l0]:.0f} um", "vertical"),
    ):
        lo, hi = _display_range(epi)
        im = a.imshow(
            epi,
            cmap="gray",
            aspect="auto",
            vmin=lo,
            vmax=hi,
            extent=[across[0] - um / 2, across[-1] + um / 2, th[-1] + half, th[0] - half],
        )
        ij = "j" if label == "horizontal" else "i"
        a.set_title(f"{label} EPI E[{ij}, {'l' if ij == 'j' else 'k'}] at {where}")
        a.set_xlabel(X_GRID if label == "horizontal" else Y_GRID)
        a.set_ylabel(f"angle {ij} (mrad, image side)")
        fig.colorbar(im, ax=a, fraction=0.046, label=unit)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def atoms_figure(dictionary, path: str | Path, n_show: int = 9) -> Path:
    """A row of atoms (EPIs, angle x lenslet) at evenly spaced depths."""
    plt = _plt()
    d = dictionary
    idx = np.unique(np.linspace(0, d.n_atoms - 1, min(n_show, d.n_atoms)).round().astype(int))
    fig, ax = plt.subplots(1, len(idx), figsize=(2.0 * len(idx) + 1, 3.4), squeeze=False)
    h = d.centre
    um = d.optics.lenslet_pitch_specimen_um
    im = None
    for a, m in zip(ax[0], idx, strict=True):
        im = a.imshow(
            d.atoms[m],
            cmap="magma",
            aspect="auto",
            vmin=0,
            vmax=float(d.atoms[idx].max()),
            extent=[-(h + 0.5) * um, (h + 0.5) * um, d.atoms.shape[1] - 0.5, -0.5],
        )
        a.set_title(f"z = {d.depths_um[m]:g} um", fontsize=9)
        a.set_xlabel("x (um)")
        if a is ax[0, 0]:
            a.set_ylabel("angular sample j")
            _integer_ticks(a.yaxis)
        else:
            a.set_yticks([])
    fig.colorbar(im, ax=list(ax[0]), fraction=0.02, label="unit-norm atom")
    fig.suptitle(
        f"{d.kind} atoms (r* = {d.radius_um:g} um)" if d.kind == "ball" else f"{d.kind} atoms"
    )
    return _save(fig, path)


def report_figures(result, outdir: str | Path, overwrite: bool = False) -> list[Path]:
    """Figures of one localized frame (:data:`REPORT_FIGURES`): detections on the central
    view, the EPI through the brightest cell with its coefficients and fitted atoms, the
    coefficient maps, and the cells in 3D.

    ``result`` is a :class:`lfmloc.localize.Localization` kept with its intermediate
    arrays (``keep_intermediate=True``).
    """
    from .decode.grid import specimen_to_sensor_px
    from .errors import InputError
    from .localize.csc import reconstruct
    from .localize.detect import epi_signals, padded_length

    if result.lightfield is None or result.coef_h is None:
        raise InputError("the result holds no intermediate arrays (keep_intermediate=True)")
    plt = _plt()
    outdir = Path(outdir)
    names = [outdir / n for n in REPORT_FIGURES]
    for p in names:
        if p.exists() and not overwrite:
            raise InputError(f"{p} exists; pass --force to overwrite it")
    lf, fg = result.lightfield, result.foreground
    n = lf.n_angular
    c = n // 2
    optics = lf.optics
    ext, xs, ys = _extent_um(lf)
    um = lf.um_per_lenslet
    # the cells (sensor frame) in the views' coordinates: um along the lenslet grid, centred
    # like the extent
    rows, cols = specimen_to_sensor_px(optics, result.x_um, result.y_um)
    kf, lfc = lf.grid.sensor_to_lenslet(rows, cols)
    kf = np.asarray(kf) - lf.first_lenslet[0]
    lfc = np.asarray(lfc) - lf.first_lenslet[1]
    _, _, kk, ll = lf.shape
    cx = (lfc - (ll - 1) / 2) * um
    cy = (kf - (kk - 1) / 2) * um
    depths = result.settings.depths_um
    zlim = (float(depths[0]), float(depths[-1]))
    what = "beads" if result.settings.kind == "point" else "cells"
    cmap = depth_colormap()
    # 1. central view with detections
    fig, ax = plt.subplots(1, 2, figsize=(15, 6.5), layout="constrained")
    im = ax[0].imshow(lf.view(c, c), cmap="gray", extent=ext, vmax=_robust_max(lf.view(c, c)))
    fig.colorbar(im, ax=ax[0], fraction=0.046, label="photons per rectified pixel")
    sc = ax[0].scatter(
        cx,
        cy,
        c=result.z_um,
        cmap=cmap,
        s=60,
        marker="X",
        edgecolors="k",
        linewidths=0.5,
        vmin=zlim[0],
        vmax=zlim[1],
        label=f"{what} (colour: depth)",
    )
    fig.colorbar(
        sc,
        ax=ax[0],
        location="bottom",
        fraction=0.05,
        pad=0.02,
        aspect=40,
        label=f"depth z of the {what} (um, > 0 deeper)",
    )
    ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"central view, {len(result)} {what}{_grid_note(lf)}")
    im = ax[1].imshow(fg.view(c, c), cmap="gray", extent=ext, vmax=_robust_max(fg.view(c, c)))
    fig.colorbar(im, ax=ax[1], fraction=0.046, label="photons per rectified pixel")
    ax[1].scatter(cx, cy, c="r", marker="+", s=40, label=what)
    ax[1].legend(loc="upper right", fontsize=8)
    ax[1].set_title("purified central view (what is coded)")
    for a in ax:
        a.set_xlabel(X_GRID)
        a.set_ylabel(Y_GRID)
    _save(fig, names[0], 80)
    # 2. EPI through the brightest cell: data, coefficients, and the fitted atoms
    sh, _ = epi_signals(fg.data)
    kr = int(np.clip(np.round(kf[0]), 0, sh.shape[0] - 1)) if len(result) else sh.shape[0] // 2
    coef = result.coef_h[kr]  # (L, M), photons
    epi_ext = [xs[0] - um / 2, xs[-1] + um / 2, n - 0.5, -0.5]
    fig, ax = plt.subplots(3, 1, figsize=(12, 10), sharex=True, layout="constrained")
    im = ax[0].imshow(sh[kr], cmap="gray", aspect="auto", extent=epi_ext)
    fig.colorbar(im, ax=ax[0], fraction=0.03, label="photons")
    ax[0].set_title(f"horizontal EPI at y = {ys[kr]:.0f} um (purified), angle j x x")
    ax[0].set_ylabel("angular sample j")
    _integer_ticks(ax[0].yaxis)
    im = ax[1].imshow(
        coef.T,
        cmap="magma",
        aspect="auto",
        origin="lower",
        extent=[xs[0] - um / 2, xs[-1] + um / 2, zlim[0], zlim[1]],
    )
    fig.colorbar(im, ax=ax[1], fraction=0.03, label="photons")
    on_row = np.abs(kf - kr) < 0.5
    ax[1].scatter(
        cx[on_row],
        result.z_um[on_row],
        facecolors="none",
        edgecolors="c",
        s=80,
        label=f"fitted {what} on this row",
    )
    if on_row.any():
        ax[1].legend(loc="upper right", fontsize=8)
    ax[1].set_title("sparse code: coefficients over depth")
    ax[1].set_ylabel("z (um)")
    if result.dictionary is not None:
        d = result.dictionary
        scale = np.where(d.norms > 0, d.norms, 1.0)
        h = d.centre
        width = padded_length(coef.shape[0], h)  # pad as the coding does: no wrap-around
        x = np.zeros((1, d.n_atoms, width), dtype=np.float32)
        x[0, :, h : h + coef.shape[0]] = (coef * scale[None, :]).T
        fit = reconstruct(d.atoms, x)[0][:, h : h + coef.shape[0]]
        im = ax[2].imshow(
            fit, cmap="gray", aspect="auto", vmin=0, vmax=float(sh[kr].max()), extent=epi_ext
        )
        fig.colorbar(im, ax=ax[2], fraction=0.03, label="photons")
        ax[2].set_title("the fitted atoms: sum of atoms x coefficients")
        ax[2].set_ylabel("angular sample j")
        _integer_ticks(ax[2].yaxis)
    ax[2].set_xlabel(X_GRID)
    _save(fig, names[1], 80)
    # 3. coefficient maps
    fig, ax = plt.subplots(1, 2, figsize=(15, 6.5), layout="constrained")
    maps = [("horizontal", result.coef_h), ("vertical", result.coef_v)]
    for a, (epis, vol) in zip(ax, maps, strict=True):
        if vol is None:
            a.set_axis_off()
            a.set_title(f"{epis} EPIs not coded")
            continue
        im = a.imshow(vol.max(axis=2), cmap="magma", extent=ext)
        fig.colorbar(im, ax=a, fraction=0.046, label="photons (max over depth)")
        a.scatter(cx, cy, facecolors="none", edgecolors="c", s=80, label=what)
        a.legend(loc="upper right", fontsize=8)
        a.set_title(f"{epis}-EPI coefficients, max over depth")
        a.set_xlabel(X_GRID)
        a.set_ylabel(Y_GRID)
    _save(fig, names[2], 80)
    # 4. 3D scatter
    fig = plt.figure(figsize=(8, 7))
    a3 = fig.add_subplot(projection="3d")
    s3 = a3.scatter(
        result.x_um,
        result.y_um,
        result.z_um,
        c=result.z_um,
        cmap=cmap,
        vmin=zlim[0],
        vmax=zlim[1],
        s=60,
        edgecolors="k",
        depthshade=False,
    )
    a3.set_xlabel("x (um, sensor frame)")
    a3.set_ylabel("y (um, sensor frame)")
    a3.set_zlabel("z (um, deeper >)")
    a3.set_zlim(zlim)
    a3.invert_zaxis()
    fig.colorbar(s3, fraction=0.03, pad=0.1, label="z (um)")
    a3.set_title(f"{len(result)} {what} (sensor frame)")
    _save(fig, names[3], 80)
    return names


def traces_figure(
    cells: dict[str, np.ndarray],
    traces: np.ndarray,
    dff: np.ndarray,
    frame_rate_hz: float,
    path: str | Path,
    *,
    summary: np.ndarray | None = None,
    extent_um: list[float] | None = None,
    n_show: int = 6,
) -> Path:
    """The cells and their activity: positions over the summary image (x-y) and in depth
    (x-z), a heat map of every cell's ΔF/F, and the traces (photons) of the
    ``n_show`` most active cells.

    ``cells``: ``id, x_um, y_um, z_um`` columns; ``traces`` and ``dff`` (n_frames,
    n_cells) in cells' order; ``summary`` (rows, cols) drawn under the x-y panel
    with ``extent_um`` ``[x0, x1, y1, y0]``.
    """
    plt = _plt()
    n_frames, n_cells = traces.shape
    t = np.arange(n_frames) / frame_rate_hz
    fig = plt.figure(figsize=(15, 9), layout="constrained")
    grid = fig.add_gridspec(2, 3, height_ratios=[1.0, 1.0], width_ratios=[1.5, 1.0, 1.4])
    ax_xy = fig.add_subplot(grid[0, 0])
    ax_xz = fig.add_subplot(grid[0, 1])
    ax_heat = fig.add_subplot(grid[0, 2])
    ax_tr = fig.add_subplot(grid[1, :])
    ids = cells["id"].astype(int)
    if summary is not None and extent_um is not None:
        im = ax_xy.imshow(summary, cmap="gray", extent=extent_um)
        fig.colorbar(im, ax=ax_xy, fraction=0.046, label="mean photons per pixel per frame")
    sc = ax_xy.scatter(
        cells["x_um"],
        cells["y_um"],
        c=cells["z_um"],
        cmap=depth_colormap(),
        s=50,
        edgecolors="k",
        label="cells",
    )
    for i, x, y in zip(ids, cells["x_um"], cells["y_um"], strict=True):
        ax_xy.annotate(
            str(i),
            (x, y),
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=8,
            color="y" if summary is not None else "k",
        )
    if summary is None:
        ax_xy.invert_yaxis()
    ax_xy.set(
        xlabel="x (um, sensor frame)",
        ylabel="y (um, sensor frame)",
        title="cells over the mean image",
        aspect="equal",
    )
    fig.colorbar(sc, ax=ax_xy, fraction=0.046, label="z (um, > 0 deeper)")
    ax_xz.scatter(
        cells["x_um"], cells["z_um"], c=cells["z_um"], cmap=depth_colormap(), s=50, edgecolors="k"
    )
    for i, x, z in zip(ids, cells["x_um"], cells["z_um"], strict=True):
        ax_xz.annotate(str(i), (x, z), xytext=(4, 4), textcoords="offset points", fontsize=8)
    ax_xz.invert_yaxis()
    ax_xz.set(
        xlabel="x (um, sensor frame)", ylabel="z (um, > 0 deeper)", title="cells in depth (x-z)"
    )
    ax_xz.set_box_aspect(1.0)
    finite = dff[np.isfinite(dff)]
    vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
    hm = ax_heat.imshow(
        dff.T,
        aspect="auto",
        cmap="magma",
        vmin=min(0.0, vmax),
        vmax=vmax,
        extent=[t[0], t[-1] + 1 / frame_rate_hz, n_cells - 0.5, -0.5],
        interpolation="nearest",
    )
    ax_heat.set(xlabel="time (s)", ylabel="cell (row of cells.csv)", title="ΔF/F of every cell")
    fig.colorbar(hm, ax=ax_heat, label="ΔF/F", shrink=0.9, pad=0.01)
    spread = np.nanstd(dff, axis=0) if n_frames > 1 else np.zeros(n_cells)
    order = np.argsort(-np.nan_to_num(spread))[: min(n_show, n_cells)]
    offset = 0.0
    for j in order[::-1]:
        tr = traces[:, j]
        ok = np.isfinite(tr)
        if not ok.any():
            continue
        lo, hi = float(np.nanmin(tr)), float(np.nanmax(tr))
        norm = (tr - lo) / (hi - lo) if hi > lo else tr * 0
        ax_tr.plot(t, norm + offset, lw=1.0, label=f"cell {ids[j]} ({lo:.3g}-{hi:.3g} photons)")
        bad = ~ok
        if bad.any():
            ax_tr.plot(t[bad], np.full(int(bad.sum()), offset), "rx", ms=5)
        offset += 1.2
    ax_tr.set(
        xlabel="time (s)",
        ylabel="photons, each trace scaled to its range",
        title=f"the {len(order)} most active cells (red x: frames that failed)",
    )
    ax_tr.set_yticks([])
    ax_tr.legend(loc="upper left", fontsize=8, framealpha=0.8, ncols=min(3, max(1, len(order))))
    ax_tr.set_ylim(-0.2, max(offset, 1.2) + 0.5)
    return _save(fig, path)
