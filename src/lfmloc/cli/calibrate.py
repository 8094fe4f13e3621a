"""``lfmloc calibrate``: the lenslet grid (``grid.json``) from a white image or from the data."""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from .. import io as lio
from ..errors import LfmlocError
from . import _common as c


def add(sub) -> None:
    p = c.subcommand(sub, "calibrate", "estimate the lenslet grid from a white image or data")
    p.add_argument("white", metavar="WHITE.tif", nargs="?", help="white (flat-field) image")
    p.add_argument(
        "--from-data", metavar="RAW.tif", help="no white image: use a frame, or the mean of a stack"
    )
    c.add_optics(p)
    p.add_argument("--out", required=True, help="grid.json to write")
    p.add_argument(
        "--write-optics",
        metavar="FILE.toml",
        default=None,
        help="also write the effective optics (the lenslet focal length, or the NA where the "
        "optics pin it, that the white image's micro-images show) for --optics",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..decode.calibrate import calibrate_grid

    scope = c.load_optics(args)
    if (args.white is None) == (args.from_data is None):
        raise LfmlocError("give either a white image or --from-data RAW.tif (one of the two)")
    if args.write_optics is not None and args.white is None:
        raise LfmlocError("--write-optics needs a white image (the micro-images' fill)")
    outputs = [args.out] + ([args.write_optics] if args.write_optics else [])
    out = c.check_outputs(args, outputs)[0]
    print(c.optics_line(args, scope))
    source = args.white or args.from_data
    if args.white is not None:
        image, _ = lio.read_image(source)
    else:  # a frame or the mean of a stack, read one frame at a time
        frames = lio.FrameSource(source)
        image = np.zeros(frames.info.shape)
        for frame in frames:
            image += frame
        image /= len(frames)
    sized = scope.replace(sensor_shape_px=image.shape)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid, report = calibrate_grid(image, sized, from_data=args.white is None)
        micro = effective = None
        if args.white is not None:  # the pupil's image: what the optics predict, and what is
            from ..data import white_effective_optics
            from ..decode.microimage import check_fill, measure_micro_images

            micro = measure_micro_images(image, grid, sized)
            check_fill(micro.fill, sized, str(source))
            effective = white_effective_optics(image, grid, sized)
    d = grid.to_dict()
    d["source"] = str(source)
    if micro is not None:
        d["micro_images"] = micro.to_dict()
        if effective is not None:
            d["effective_optics"] = effective.to_dict()
    d["from_data"] = args.white is None
    d["fit"] = {
        "lenslets_fitted": report.n_lenslets_fitted,
        "rejected": report.n_rejected,
        "residual_rms_px": round(report.residual_rms_px, 4),
    }
    lio.write_json(out, d, overwrite=args.force)
    print(
        f"pitch {grid.pitch_px[0]:.4f} x {grid.pitch_px[1]:.4f} px, rotation "
        f"{grid.rotation_deg:+.4f} deg, origin ({grid.origin_px[0]:.3f}, "
        f"{grid.origin_px[1]:.3f}) px, {grid.lenslets[0]} x {grid.lenslets[1]} lenslets; "
        f"residual {report.residual_rms_px:.3f} px rms over {report.n_lenslets_fitted} lenslets"
    )
    if micro is not None:
        print(micro.summary())
        if effective is not None:
            print(effective.summary)
    for w in caught:
        c.warn(str(w.message))
    print(f"wrote {out}")
    if args.write_optics:
        if effective is None:
            raise LfmlocError(
                "--write-optics: the white image holds too few whole micro-images to measure "
                "their fill; give a larger white image"
            )
        text = effective.optics.to_toml()
        lio.write_bytes(args.write_optics, text.encode(), overwrite=True)
        print(f"wrote {args.write_optics} ({effective.summary.split('; ')[-1]})")
    return 0
