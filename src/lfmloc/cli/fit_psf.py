"""``lfmloc fit-psf``: the instrument's optics from a frame of beads, written as a TOML.

Localizes the frame's beads as points with the given (nominal) optics, picks
the isolated, significant ones, and fits the parameters real instruments get
wrong -- the lenslets' focal length (or the objective's effective NA: one of
the two, they set the same micro-image size), spherical aberration,
astigmatism -- jointly with every bead's position, by maximum likelihood
(:func:`lfmloc.localize.instrument.fit_psf`). The TOML it writes is the
nominal one with the fitted values; ``lfmloc localize --optics fitted.toml``
takes it. The native plane's offset cannot be fitted from beads at unknown
depths (it shifts every depth alike) and is left as it was.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .. import io as lio
from ..errors import LfmlocError
from . import _common as c


def add(sub) -> None:
    from ..localize.instrument import PARAMETERS

    p = c.subcommand(sub, "fit-psf", "fit the instrument's optics to a frame of beads", __doc__)
    p.add_argument("raw", metavar="RAW.tif", help="a raw light-field frame of sparse beads")
    p.add_argument("--grid", required=True, help="grid.json of the sensor (lfmloc calibrate)")
    c.add_optics(p)
    c.add_camera(p)
    c.add_depths(p, default=(-40.0, 40.0, 1.0), what="searched for beads")
    p.add_argument(
        "--parameters",
        default="lenslet_focal_length_um,spherical_rad",
        help=f"comma-separated, from: {', '.join(PARAMETERS)}",
    )
    p.add_argument(
        "--max-beads",
        type=c.positive_int,
        default=24,  # at least 3 (checked)
        help="at most this many isolated beads, spread over depth",
    )
    p.add_argument(
        "--min-snr",
        type=c.positive_float,
        default=50.0,
        help="a bead's brightness over its standard error",
    )
    p.add_argument(
        "--min-explained",
        type=c.fraction,
        default=0.3,
        help="acceptance of the beads found with the given optics: lower than "
        "localize's, since the optics to correct explain real beads poorly",
    )
    p.add_argument(
        "--max-evaluations",
        type=c.positive_int,
        default=40,
        help="evaluations of all beads' residuals by the solver",
    )
    p.add_argument("--out", required=True, help="the fitted optics (TOML)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import forward
    from ..decode.lightfield import rectify
    from ..localize import Settings, localize, prepare
    from ..localize.instrument import PARAMETERS, fit_psf, select_beads, too_few_beads
    from ..localize.pipeline import check_frame, check_structure

    scope = c.load_optics(args)
    names = tuple(n.strip() for n in args.parameters.split(",") if n.strip())
    unknown = [n for n in names if n not in PARAMETERS]
    if not names or unknown:
        raise LfmlocError(f"--parameters {args.parameters!r}: choose from {', '.join(PARAMETERS)}")
    if "numerical_aperture" in names and "lenslet_focal_length_um" in names:
        raise LfmlocError(
            "--parameters: numerical_aperture and lenslet_focal_length_um set the "
            "same micro-image size; fit one of the two"
        )
    out = Path(args.out)
    if out.suffix.lower() != ".toml":
        raise LfmlocError(f"--out {out}: the optics are written as TOML; name the file *.toml")
    side = out.with_suffix(".json")
    if args.max_beads < 3:
        raise LfmlocError(f"--max-beads {args.max_beads}: the fit needs at least 3 beads")
    c.check_outputs(args, [out, side])
    frames = lio.FrameSource(args.raw)
    if len(frames) != 1:
        raise LfmlocError(f"{args.raw} holds {len(frames)} frames; give one frame of beads")
    shape = tuple(frames.info.shape)
    sized = scope.replace(sensor_shape_px=shape)
    c.check_depth_grid(args.depths)
    lo, hi, step = args.depths
    forward.check_depths_in_model(sized, [max(abs(lo), abs(hi))], "--depths-um")
    grid = c.load_grid(args.grid, shape, scope)
    camera, camera_source = c.load_camera(args, frames.info.dtype, shape)
    settings = Settings(
        kind="point",
        radius_um=0.0,
        small_radius_um=None,
        depth_min_um=lo,
        depth_max_um=hi,
        depth_step_um=step,
        min_explained=args.min_explained,
    )
    raw = frames[0]
    check_structure(rectify(check_frame(raw, camera), sized, grid))  # before the models
    print(c.optics_line(args, scope))
    c.say(c.camera_lines(camera, camera_source))
    t0 = time.perf_counter()
    models = prepare(sized, settings, progress=not args.quiet, log=print)
    res = localize(
        raw,
        models,
        grid,
        camera,
        settings=settings,
        keep_intermediate=True,
        progress=not args.quiet,
    )
    beads = select_beads(res.fits or [], res.lightfield, n_max=args.max_beads, min_snr=args.min_snr)
    print(
        f"{len(res)} beads localized with the given optics; {len(beads)} isolated and "
        f"significant enough to fit to"
    )
    if len(beads) < 3:
        raise LfmlocError(too_few_beads(res.fits or [], res.lightfield, args.min_snr))
    fit = fit_psf(
        res.lightfield,
        res.fits or [],
        beads,
        parameters=names,
        read_variance=camera.read_variance_photons,
        max_nfev=args.max_evaluations,
    )
    print(fit.table())
    for note in fit.notes:
        c.warn(note)
    changes = ", ".join(f"{k} {fit.nominal[k]:.6g} -> {v:.6g}" for k, v in fit.values.items())
    header = f"# fitted by lfmloc fit-psf to {len(beads)} beads of {args.raw}\n# {changes}\n"
    lio.write_bytes(out, (header + fit.optics.to_toml()).encode(), overwrite=args.force)
    record = {
        "raw": str(args.raw),
        "grid": str(args.grid),
        "optics_in": c.optics_line(args, scope),
        "camera": camera.to_dict(),
        "camera_source": camera_source,
        "beads_localized": len(res),
        "beads_fitted": len(beads),
        "nominal": fit.nominal,
        "fitted": fit.values,
        "standard_errors": fit.sigmas,
        "median_chi2_red": {
            "nominal": float(_median(fit.chi2_red_nominal)),
            "fitted": float(_median(fit.chi2_red_fitted)),
        },
        "median_explained": {
            "nominal": float(_median(fit.explained_nominal)),
            "fitted": float(_median(fit.explained_fitted)),
        },
        "evaluations": fit.nfev,
        "notes": list(fit.notes),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    lio.write_json(side, record, overwrite=args.force)
    print(f"wrote {out} and {side}; use it with: lfmloc localize ... --optics {out}")
    return 0


def _median(a) -> float:
    import numpy as np

    return float(np.median(a)) if len(a) else float("nan")
