"""``lfmloc dictionary``: build the depth dictionary of EPI atoms (and draw it)."""

from __future__ import annotations

import argparse
import time

from ..errors import LfmlocError
from . import _common as c


def add(sub) -> None:
    p = c.subcommand(sub, "dictionary", "build the depth dictionary of EPI atoms")
    c.add_optics(p)
    p.add_argument("--kind", choices=("ball", "point", "ray"), default="ball", help="atoms")
    p.add_argument(
        "--radius-um", type=c.positive_float, default=5.0, help="ball radius r* of the atoms (um)"
    )
    c.add_depths(p)
    p.add_argument("--out", required=True, help="dictionary file to write (.npz)")
    p.add_argument("--png", default=None, help="also draw the atoms into this PNG")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import forward
    from ..localize.dictionary import build_dictionary
    from ..localize.settings import MAX_DEPTHS

    scope = c.load_optics(args)
    depths = c.check_depth_grid(args.depths)
    if not str(args.out).endswith(".npz"):
        raise LfmlocError(f"--out {args.out}: the dictionary is written as .npz; name it *.npz")
    outs = [args.out] + ([args.png] if args.png else [])
    c.check_outputs(args, outs)
    if len(depths) > MAX_DEPTHS:
        raise LfmlocError(f"{len(depths)} depths is more than {MAX_DEPTHS}; use a larger step")
    reach = float(max(abs(depths[0]), abs(depths[-1])))
    forward.check_depths_in_model(
        scope, [reach + (args.radius_um if args.kind == "ball" else 0)], "--depths-um"
    )
    print(c.optics_line(args, scope))
    t0 = time.perf_counter()
    d = build_dictionary(
        scope, depths, kind=args.kind, radius_um=args.radius_um, progress=not args.quiet
    )
    d.save(args.out)
    lo, hi, step = args.depths
    print(
        f"{d.kind} dictionary: {d.n_atoms} atoms at {lo:g}..{hi:g} um every {step:g} um, "
        f"{d.atoms.shape[1]} angular samples x {d.atoms.shape[2]} lenslets, "
        f"{time.perf_counter() - t0:.1f} s; wrote {args.out}"
    )
    if args.png:
        from ..figures import atoms_figure

        atoms_figure(d, args.png)
        print(f"wrote {args.png}")
    return 0
