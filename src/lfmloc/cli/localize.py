"""``lfmloc localize``: the cells of a raw frame, or of every frame of a stack.

Results are written as frames finish (``cells.csv``, one row per cell, with
a ``frame`` column for a stack), and the sidecar (``cells.json``) says how far
the run got, so an interrupted run keeps what it did and the same command with
``--resume`` continues it from the first frame not done; a frame that cannot
be read or localized is recorded in the sidecar, named in a warning, and
skipped.
"""

from __future__ import annotations

import argparse

from ..errors import LfmlocError
from . import _common as c


def add(sub) -> None:
    p = c.subcommand(
        sub, "localize", "find the cells in a raw image (or every frame of a stack)", __doc__
    )
    p.add_argument(
        "raw",
        metavar="RAW.tif",
        help="a raw light-field frame or stack (TIFF, a folder of TIFFs, .npy, or an "
        "OME-Zarr folder: pip install 'lfmloc[zarr]')",
    )
    p.add_argument("--white", default=None, help="white image to calibrate the grid from")
    p.add_argument("--grid", default=None, help="grid.json (from lfmloc calibrate)")
    c.add_optics(p)
    p.add_argument(
        "--fixed-optics",
        action="store_true",
        help="with --white: keep the optics as given (default: the white image's micro-images "
        "fix the lenslet focal length, or the NA where the optics pin it)",
    )
    g = p.add_argument_group("model and pipeline")
    g.add_argument(
        "--kind", choices=("ball", "point", "ray"), default="ball", help="atoms of the dictionary"
    )
    g.add_argument(
        "--radius-um",
        type=c.nonnegative_float,
        default=None,
        help="radius r* of the cells (um) in the atoms and the fit; 0 fits points "
        "(default: 5, or 0 with --kind point)",
    )
    c.add_radius_fit(g)
    c.add_depths(g, default=None, what="of the atoms and the fit")
    g.add_argument("--dictionary", default=None, help="a dictionary file from lfmloc dictionary")
    g.add_argument(
        "--purify",
        choices=("highpass", "svd", "rpca", "svd+highpass", "none"),
        default=None,
        help="background removal before coding (default highpass)",
    )
    g.add_argument("--horizontal-only", action="store_true", help="code horizontal EPIs only")
    g.add_argument(
        "--no-refine",
        action="store_true",
        help="positions from the coefficients (no continuous fit)",
    )
    g.add_argument(
        "--threshold",
        type=c.fraction,
        default=None,
        help="also a detection threshold relative to the strongest response "
        "(the paper's; default none: thresholds follow the noise)",
    )
    from ..localize.settings import (
        DETECT_SIGMA_FIT,
        DETECT_SIGMA_NO_FIT,
        POINT_DEFAULTS,
        Settings,
    )

    d = Settings()
    g.add_argument(
        "--lam-sigma",
        type=c.positive_float,
        default=None,
        help=f"sparsity weight in units of the frame's noise (default {d.lam_sigma:g})",
    )
    g.add_argument(
        "--detect-sigma",
        type=c.nonnegative_float,
        default=None,
        help="a candidate's photons over one atom's noise-equivalent photons "
        f"(default {DETECT_SIGMA_FIT:g}; {DETECT_SIGMA_NO_FIT:g} with "
        "--no-refine)",
    )
    g.add_argument(
        "--detect-rounds",
        type=c.positive_int,
        default=None,
        help="detection rounds on the residual of the cells found, ending early when a round "
        f"adds little; more find more in dense bead fields (default {d.detect_rounds}; up to "
        f"{POINT_DEFAULTS['detect_rounds']} with --kind point)",
    )
    g.add_argument(
        "--min-snr",
        type=c.nonnegative_float,
        default=None,
        help=f"acceptance: brightness over its standard error (default {d.min_snr:g})",
    )
    g.add_argument(
        "--min-explained",
        type=c.fraction,
        default=None,
        help="acceptance: the fraction of the light around a cell its model explains "
        f"(default {d.min_explained:g}; {POINT_DEFAULTS['min_explained']:g} with --kind point)",
    )
    g.add_argument(
        "--min-blob-delta",
        type=float,
        default=None,
        help="acceptance: how much better a cell explains its window than a diffuse "
        "blob, in chi-square units (default: not applied; 0 with --kind point)",
    )
    g.add_argument(
        "--paper",
        action="store_true",
        help="the paper's configuration: rank-1 SVD, horizontal EPIs, no fit",
    )
    c.add_camera(p)
    p.add_argument("--out", required=True, help="cells.csv to write (and cells.json beside it)")
    p.add_argument(
        "--report",
        default=None,
        metavar="DIR",
        help="write figures, model.tif and residual.tif (the answer's forward model "
        "and what it leaves) into DIR; implies --split-aperture",
    )
    p.add_argument(
        "--split-aperture",
        action="store_true",
        help="also fit every cell from each half of the aperture: half their "
        "disagreement (split_*_um columns) is a truth-free error estimate",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run of a stack: the same command with --resume keeps "
        "the rows of the frames cells.json records as done and localizes the rest "
        "(refused when the data or settings differ)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def settings_from(args: argparse.Namespace):
    """The :class:`~lfmloc.localize.Settings` the flags ask for (what a flag leaves None
    takes the Settings' default)."""
    from ..localize.settings import settings_from_options

    if args.depths is not None:
        c.check_depth_grid(args.depths)
    if args.radius_um == 0 and args.kind == "ball":
        raise LfmlocError("--radius-um 0 fits points: use --kind point (or ray) with it")
    points = args.radius_um == 0 or (args.radius_um is None and args.kind == "point")
    changes: dict = {}
    if not points:
        changes.update(c.radius_fit_changes(args))
    elif getattr(args, "radius_range_rel", None) is not None:
        raise LfmlocError("--radius-range-rel with points (--radius-um 0): points have no radius")
    fixed = "radius_range_rel" in changes and changes.pop("radius_range_rel") is None
    if not args.paper:
        changes.update(
            purify=args.purify,
            epis="horizontal" if args.horizontal_only else None,
            refine=False if args.no_refine else None,
            **{
                name: getattr(args, name)
                for name in (
                    "threshold",
                    "lam_sigma",
                    "detect_sigma",
                    "detect_rounds",
                    "min_snr",
                    "min_explained",
                    "min_blob_delta",
                )
            },
        )
    return settings_from_options(
        kind=args.kind,
        radius_um=args.radius_um,
        depths_um=args.depths,
        paper=args.paper,
        fixed_radius=fixed,
        **changes,
    )


def run(args: argparse.Namespace) -> int:
    from ..localize.files import localize_to_files

    scope = c.load_optics(args)
    settings = settings_from(args)
    localize_to_files(
        args.raw,
        args.out,
        optics=scope,
        settings=settings,
        white=args.white,
        grid=args.grid,
        camera=c.camera_options(args),
        fixed_optics=bool(args.fixed_optics),
        dictionary=args.dictionary,
        dictionary_depths=args.depths is None,
        report=args.report,
        split_aperture=bool(args.split_aperture),
        resume=bool(args.resume),
        overwrite=bool(args.force),
        progress=not args.quiet,
        inputs=c.inputs_of(args),
        log=print,
        warn=c.warn,
        on_ready=lambda data: print(c.optics_line(args, scope)),
    )
    return 0
