"""``lfmloc render``: the noise-free expected image of a list of cells or beads.

The wave-optics forward model of the simulator (:func:`lfmloc.forward.simulate.simulate`
without camera or scattering), in detected photons per camera pixel, for the cells of a
table (``x_um, y_um, z_um, brightness``, and ``radius_um`` if present: 0 is a point
bead) on a lenslet grid: what the reported cells of ``lfmloc localize`` should look
like on the camera, to compare with the frame.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from .. import io as lio
from ..errors import LfmlocError
from . import _common as c


def add(sub) -> None:
    p = c.subcommand(
        sub, "render", "the noise-free expected image (photons) of a table of cells", __doc__
    )
    p.add_argument("cells", metavar="CELLS.csv", help="x_um, y_um, z_um, brightness [, radius_um]")
    p.add_argument("--grid", required=True, help="grid.json of the sensor")
    c.add_optics(p)
    p.add_argument("--shape", type=c.positive_int, nargs=2, required=True,
                   metavar=("ROWS", "COLS"), help="sensor size (px)")  # fmt: skip
    p.add_argument("--radius-um", type=c.nonnegative_float, default=5.0,
                   help="radius of cells without a radius_um column (um; 0: points)")
    p.add_argument("--frame", type=c.nonnegative_int, default=None,
                   help="render only the rows of this frame (a table from a stack)")
    p.add_argument("--out", required=True, help="TIFF to write (float32 photons per pixel)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import forward
    from ..forward.simulate import MAX_SIMULATED_SIDE_PX, Scene, simulate

    scope = c.load_optics(args)
    out = lio.check_writable(args.out, args.force)
    shape = tuple(args.shape)
    if max(shape) > MAX_SIMULATED_SIDE_PX:
        raise LfmlocError(f"--shape {shape[0]} {shape[1]}: at most {MAX_SIMULATED_SIDE_PX} px")
    sized = scope.replace(sensor_shape_px=shape)
    grid = c.load_grid(args.grid, shape, scope, "--shape")
    t = lio.read_table(args.cells, required=("x_um", "y_um", "z_um", "brightness"))
    if args.frame is not None:
        if "frame" not in t:
            raise LfmlocError(f"{args.cells} has no frame column; drop --frame")
        keep = t["frame"] == args.frame
        t = {k: v[keep] for k, v in t.items()}
    n = len(t["x_um"])
    radius = t["radius_um"] if "radius_um" in t else np.full(n, args.radius_um)
    if "model_radius_um" in t and "radius_um" not in t:
        radius = t["model_radius_um"]  # what lfmloc localize fitted each cell with
    for name, col in (("x_um", t["x_um"]), ("y_um", t["y_um"]), ("z_um", t["z_um"]),
                      ("brightness", t["brightness"]), ("radius_um", radius)):  # fmt: skip
        if not np.all(np.isfinite(col)):
            raise LfmlocError(f"{args.cells}: column {name} has non-finite values")
    bright = np.clip(t["brightness"], 0.0, None)
    forward.check_depths_in_model(sized, np.abs(t["z_um"]) + radius, f"{args.cells}'s depths")
    print(c.optics_line(args, scope))
    t0 = time.perf_counter()
    scene = Scene(t["x_um"], t["y_um"], t["z_um"], radius, bright)
    sim = simulate(scope, scene, None, grid=grid, sensor_shape_px=shape, camera=None,
                   progress=not args.quiet)  # fmt: skip
    lio.write_tiff(out, sim.expected, scope.pixel_size_um, overwrite=args.force)
    print(
        f"rendered {n} sources ({int(np.sum(radius == 0))} points) in "
        f"{time.perf_counter() - t0:.1f} s: {float(sim.expected.sum()):.4g} photons; wrote {out}"
    )
    return 0
