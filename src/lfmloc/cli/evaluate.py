"""``lfmloc evaluate``: match estimated cells to a ground truth; detection and errors.

Cells are matched within each frame when the tables have a ``frame`` column; a table
without one is the same scene in every frame of the other (the ``truth.csv`` of a
simulated recording), and tables whose frames do not overlap are refused. The counts
and errors are over every frame together.

The localization-microscopy challenge's efficiency is made for nanometre errors: at
the scale of cells it is below 0, and the table says so instead of printing it
(``--json`` has the numbers).
"""

from __future__ import annotations

import argparse

import numpy as np

from .. import io as lio
from . import _common as c


def add(sub) -> None:
    p = c.subcommand(
        sub, "evaluate", "match estimated cells to the truth; detection and errors", __doc__
    )
    p.add_argument("estimate", metavar="EST.csv", help="cells.csv from lfmloc localize")
    p.add_argument("truth", metavar="TRUTH.csv", help="truth.csv (x_um, y_um, z_um columns)")
    p.add_argument(
        "--max-dist-um", type=c.positive_float, default=10.0, help="matching gate (um, 3D)"
    )
    p.add_argument("--json", action="store_true", help="print JSON (NaN as null)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..localize.evaluate import evaluate

    cols = ("x_um", "y_um", "z_um")
    est = lio.read_table(args.estimate, required=cols)
    tru = lio.read_table(args.truth, required=cols)
    ev = evaluate(
        np.column_stack([est[k] for k in cols]),
        np.column_stack([tru[k] for k in cols]),
        args.max_dist_um,
        estimate_frames=est.get("frame"),
        truth_frames=tru.get("frame"),
    )
    print(lio.dumps(ev.to_dict()) if args.json else ev.table())
    return 0
