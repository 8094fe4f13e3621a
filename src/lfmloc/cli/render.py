"""``lfmloc render``: the noise-free expected image of a list of cells or beads.

The wave-optics forward model of the simulator (:func:`lfmloc.forward.render.render_cells`:
:func:`lfmloc.forward.simulate.simulate` without camera or scattering), in detected
photons per camera pixel, for the cells of a table (``x_um, y_um, z_um, brightness``
in the sensor frame, and ``radius_um`` if present: 0 is a point bead) on a lenslet
grid: what the reported cells of ``lfmloc localize`` should look like on the camera,
to compare with the frame.

One call renders one frame. A table of several frames (``lfmloc localize`` of a
stack) needs ``--frame``: the image of every frame's cells summed would match no
frame of the recording.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .. import io as lio
from ..errors import LfmlocError
from . import _common as c


def add(sub) -> None:
    p = c.subcommand(
        sub, "render", "the noise-free expected image (photons) of a table of cells", __doc__
    )
    p.add_argument(
        "cells",
        metavar="CELLS.csv",
        help="x_um, y_um, z_um (sensor frame), brightness [, radius_um, frame]",
    )
    p.add_argument("--grid", required=True, help="grid.json of the sensor")
    c.add_optics(p)
    p.add_argument(
        "--shape",
        type=c.positive_int,
        nargs=2,
        default=None,
        metavar=("ROWS", "COLS"),
        help="sensor size (px); default: the optics' sensor, or that of the "
        "simulation.json beside the grid when the grid was made for it",
    )
    p.add_argument(
        "--radius-um",
        type=c.nonnegative_float,
        default=5.0,
        help="radius of cells without a radius_um column (um; 0: points)",
    )
    p.add_argument(
        "--frame",
        type=c.nonnegative_int,
        default=None,
        help="the frame of the table to render; needed when it holds several",
    )
    p.add_argument("--out", required=True, help="TIFF to write (float32 photons per pixel)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def sensor_shape(args: argparse.Namespace, scope) -> tuple[tuple[int, int], str]:
    """The sensor (rows, cols) and how the messages name where it came from: ``--shape``,
    else the optics' sensor when the grid fits it, else the sensor of a ``simulation.json``
    beside the grid (what ``lfmloc simulate`` writes) when the grid fits that."""
    from ..decode.grid import LensletGrid

    if args.shape is not None:
        return (args.shape[0], args.shape[1]), "--shape"
    grid = LensletGrid.from_dict(lio.read_json(args.grid))
    candidates = [(tuple(scope.sensor_shape_px), "the optics' sensor")]
    sidecar = Path(args.grid).with_name("simulation.json")
    if sidecar.is_file():
        try:
            shape = lio.read_json(sidecar)["optics"]["sensor_shape_px"]
            candidates.append(((int(shape[0]), int(shape[1])), str(sidecar)))
        except (LfmlocError, KeyError, TypeError, ValueError, IndexError):
            pass
    for shape, what in candidates:
        if grid.lenslets == (0, 0) or grid.recentred(shape).lenslets == grid.lenslets:
            return shape, what
    shape, what = candidates[0]
    raise LfmlocError(
        f"{args.grid} describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets, which "
        f"{what} ({shape[0]} x {shape[1]} px) does not hold; give --shape ROWS COLS"
    )


def run(args: argparse.Namespace) -> int:
    from ..forward.render import render_cells

    scope = c.load_optics(args)
    # the table, the grid, the optics and the simulation.json that may size the sensor
    (out,) = c.check_outputs(args, [args.out], [Path(args.grid).with_name("simulation.json")])
    shape, what = sensor_shape(args, scope)
    grid = c.load_grid(args.grid, shape, scope, what)
    table = lio.read_table(args.cells, required=("x_um", "y_um", "z_um", "brightness"))
    print(c.optics_line(args, scope))
    t0 = time.perf_counter()
    r = render_cells(
        scope,
        table,
        grid,
        sensor_shape_px=shape,
        radius_um=args.radius_um,
        frame=args.frame,
        source=str(args.cells),
        progress=not args.quiet,
    )
    lio.write_tiff(out, r.expected, scope.pixel_size_um, overwrite=args.force)
    which = "" if r.frame is None else f" of frame {r.frame}"
    print(
        f"rendered {r.n_sources} sources{which} ({r.n_points} points) on a {shape[0]} x "
        f"{shape[1]} px sensor in {time.perf_counter() - t0:.1f} s: "
        f"{float(r.expected.sum()):.4g} photons; wrote {out}"
    )
    return 0
