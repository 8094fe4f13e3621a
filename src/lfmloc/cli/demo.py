"""``lfmloc demo``: the main job on the built-in default, end to end.

Simulates the paper's instrument (20 cells at -40..40 um in scattering
tissue, a rotated grid), calibrates the grid from the white image, decodes
the frame (``views.png``), localizes the cells (``cells.csv``) and compares
them with the truth beside the paper's numbers.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .. import io as lio
from . import _common as c
from .simulate import OUTPUTS, add_arguments, simulate_to_dir


def add(sub) -> None:
    p = c.subcommand(
        sub,
        "demo",
        "the main job on the built-in default: simulate, calibrate, localize, evaluate",
        __doc__,
    )
    add_arguments(p, demo=True)
    p.set_defaults(func=run)


def demo_settings(low_um: float, high_um: float):
    """The :class:`~lfmloc.localize.Settings` of ``lfmloc localize`` by default, so that the
    demo's models serve the commands that follow it; a depth range is widened only where
    the simulated depths ``low_um..high_um`` (and 10 um beyond them) leave it."""
    from ..localize import Settings

    d = Settings()
    return replace(
        d,
        depth_min_um=min(d.depth_min_um, float(np.floor(low_um)) - 10.0),
        depth_max_um=max(d.depth_max_um, float(np.ceil(high_um)) + 10.0),
    )


def run(args: argparse.Namespace) -> int:
    from ..camera import Camera
    from ..decode.calibrate import calibrate_grid
    from ..decode.grid import LensletGrid
    from ..localize import localize, prepare
    from ..localize.evaluate import evaluate

    scope = c.load_optics(args)
    out = Path(args.out)
    c.check_outputs(args, [out / "cells.csv", out / "views.png"])
    print(
        f"lfmloc demo: {args.n_cells} cells at {args.depth_range[0]:g}..{args.depth_range[1]:g} "
        f"um, scattering {'on' if args.scattering else 'off'}, seed {args.seed}"
    )
    print(c.optics_line(args, scope))
    names = simulate_to_dir(args, scope)
    for k in OUTPUTS:
        print(f"{k:>8}: {names[k]}")
    white, _ = lio.read_image(names["white"])
    raw, _ = lio.read_image(names["raw"])
    sized = scope.replace(sensor_shape_px=raw.shape)
    truth = LensletGrid.from_dict(lio.read_json(names["grid"]))
    est, _report = calibrate_grid(white, sized)
    kk, ll = np.meshgrid(np.arange(-40, 41), np.arange(-40, 41), indexing="ij")
    a = np.array(truth.lenslet_to_sensor(kk, ll))
    b = np.array(est.lenslet_to_sensor(kk, ll))
    inside = (a[0] > 0) & (a[0] < raw.shape[0] - 1) & (a[1] > 0) & (a[1] < raw.shape[1] - 1)
    err = np.hypot(*(a - b))[inside]
    print(
        f"calibration from the white image: pitch {est.pitch_px[0]:.4f} px "
        f"(true {truth.pitch_px[0]:.4f}), rotation {est.rotation_deg:+.4f} deg "
        f"(true {truth.rotation_deg:+.4f}), lenslet centres within {err.max():.3f} px of the truth"
    )
    camera = Camera(offset_adu=0.0) if args.no_noise else Camera()
    print(f"camera: the simulator's, known here ({camera.describe()})")
    settings = demo_settings(*args.depth_range)
    t0 = time.perf_counter()
    models = prepare(sized, settings, progress=not args.quiet, log=print)
    t_models = time.perf_counter() - t0
    res = localize(raw, models, est, camera, progress=not args.quiet, keep_intermediate=True)
    from ..figures import views_figure

    views = out / "views.png"
    views_figure(res.foreground, views, title="the simulated frame's purified light field")
    print(f"   views: {views} (purified light field {' x '.join(map(str, res.lightfield.shape))})")
    cells = out / "cells.csv"
    lio.write_table(cells, res.table(), overwrite=True)
    tru = lio.read_table(names["truth"])
    ev = evaluate(res.positions, np.column_stack([tru["x_um"], tru["y_um"], tru["z_um"]]))
    print(f"   cells: {cells}")
    t = res.timings_s
    print(
        f"localized {len(res)} cells in {t['total']:.1f} s (rectify {t['rectify']:.2f}, purify "
        f"{t['purify']:.2f}, CSC {t['csc']:.2f}, detection {t['detect']:.2f}, refinement "
        f"{t['refine']:.2f} s) after {t_models:.1f} s for the dictionary and patterns"
    )
    print("\nagainst the truth (matching gate 10 um):")
    print(ev.table())
    print(
        "\nSong et al. 2020, multiple cells in scattering tissue: RMSE x, y, z = 2.23, 2.11, "
        "1.69 um"
    )
    return 0
