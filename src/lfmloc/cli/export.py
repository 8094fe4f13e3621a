"""``lfmloc export``: a cells table in another tool's format.

--to thunderstorm  a ThunderSTORM results table (CSV; Import results in ThunderSTORM):
                   id, frame (from 1), x, y, z [nm], intensity [photon],
                   uncertainty_xy [nm] (rms of the x and y standard errors),
                   uncertainty_z [nm]
--to decode        a DECODE emitter set (HDF5, as DECODE's EmitterSet.save writes it):
                   data/xyz, xyz_sig (nm), phot, phot_sig (photons), frame_ix (from 0);
                   needs h5py (pip install 'lfmloc[formats]')

Lengths are converted from um to nm exactly (a decimal shift); positions stay in
lfmloc's specimen frame (origin on the optical axis, z > 0 deeper). Missing
standard errors are written as NaN, with a warning.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from .. import io as lio
from ..errors import LfmlocError
from . import _common as c


def add(sub) -> None:
    from ..export import FORMATS

    p = c.subcommand(
        sub, "export", "write a cells table as a ThunderSTORM CSV or a DECODE HDF5 file", __doc__
    )
    p.add_argument(
        "cells",
        metavar="CELLS.csv",
        help="cells.csv from lfmloc localize (or truth.csv from lfmloc simulate)",
    )
    p.add_argument("--to", required=True, choices=tuple(FORMATS), help="the format to write")
    p.add_argument(
        "--out",
        required=True,
        metavar="FILE",
        help="the file to write: .csv for thunderstorm, .h5 or .hdf5 for decode",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..export import FORMATS, check_cells, require_h5py, write_export

    # everything is checked before the table is read
    out, src = Path(args.out), Path(args.cells)
    if out.suffix.lower() not in FORMATS[args.to]:
        raise LfmlocError(
            f"--out {out}: --to {args.to} is written as {' or '.join(FORMATS[args.to])}; "
            "name the file so"
        )
    if args.to == "decode":
        require_h5py()
    c.check_outputs(args, [out])
    if not out.parent.is_dir():
        raise LfmlocError(f"--out {out}: the folder {out.parent} does not exist; create it first")
    table = lio.read_table(src)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cells = check_cells(table, str(src))
    for w in caught:
        c.warn(str(w.message))
    write_export(out, cells, args.to, overwrite=args.force, source=str(src))
    n, frames = len(cells["x_um"]), len(set(cells["frame"].tolist()))
    what = (
        "ThunderSTORM CSV (nm, frames from 1)"
        if args.to == "thunderstorm"
        else "DECODE HDF5 emitter set (nm, frame_ix from 0)"
    )
    print(
        f"wrote {out}: {n} cell{'s' if n != 1 else ''} from {frames} "
        f"frame{'s' if frames != 1 else ''}, {what}"
    )
    return 0
