"""``lfmloc views``: decode a raw image and draw its views and EPIs.

Of a stack it draws one frame (``--frame``, default the first) and says which. A frame
that is uniform (all zero, say) has nothing to draw and is refused.
"""

from __future__ import annotations

import argparse

from .. import io as lio
from . import _common as c


def add(sub) -> None:
    p = c.subcommand(sub, "views", "decode a raw image and draw its views and EPIs", __doc__)
    p.add_argument("raw", metavar="RAW.tif", help="a raw light-field frame or stack")
    p.add_argument("--grid", required=True, help="grid.json (from lfmloc calibrate)")
    c.add_optics(p)
    p.add_argument(
        "--frame",
        type=c.nonnegative_int,
        default=0,
        help="the frame of a stack to draw (0: the first)",
    )
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import LfmlocError
    from ..figures import views_figure, views_light_field

    scope = c.load_optics(args)
    (out,) = c.check_outputs(args, [args.out])
    info = lio.image_info(args.raw)
    if args.frame >= info.n_frames:
        raise LfmlocError(
            f"{args.raw} holds {info.n_frames} frame(s), 0 to {info.n_frames - 1}; "
            f"--frame {args.frame} is not one of them"
        )
    grid = c.load_grid(args.grid, info.shape, scope, str(args.raw))
    which = f"frame {args.frame} of {info.n_frames}" if info.n_frames > 1 else "its one frame"
    with lio.FrameSource(args.raw) as frames:
        raw = frames[args.frame]
    lf = views_light_field(raw, scope, grid, f"{args.raw} ({which})")
    views_figure(lf, out, title=f"{args.raw}, {which}")
    print(f"wrote {out} ({args.raw}, {which}; light field {' x '.join(map(str, lf.shape))})")
    return 0
