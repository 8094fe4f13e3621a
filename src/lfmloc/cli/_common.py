"""Pieces shared by the commands: argument types, the optics, the camera, the grid, outputs."""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from .. import io as lio
from ..camera import Camera
from ..errors import InputError, LfmlocError
from ..optics import PRESETS, Microscope

#: A grid whose pitch is this far (relative) from the optics' pixels per lenslet is refused.
PITCH_TOLERANCE = 0.05


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """``--help`` shows every default, and descriptions keep their line breaks.

    A flag whose default is None (its help says what applies instead, often a
    setting's default) gets no ``(default: None)``."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


# ----------------------------------------------------------------------------- argument types
def _number(kind: type, ok, words: str):
    """An argparse type: ``kind`` parsed from the text, finite, and ``ok(value)`` or the
    one-line refusal ``'TEXT' must be WORDS``."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a {'whole number' if kind is int else 'number'}"
            ) from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r} must be finite")
        if not ok(v):
            raise argparse.ArgumentTypeError(f"{text!r} must be {words}")
        return v

    parse.__name__ = f"{kind.__name__} {words}"
    return parse


finite_float = _number(float, lambda v: True, "finite")
positive_float = _number(float, lambda v: v > 0, "> 0")
nonnegative_float = _number(float, lambda v: v >= 0, ">= 0")
nonnegative_int = _number(int, lambda v: v >= 0, ">= 0")
positive_int = _number(int, lambda v: v >= 1, ">= 1")
fraction = _number(float, lambda v: 0 < v < 1, "between 0 and 1")


def subcommand(sub, name: str, help: str, description: str | None = None):
    """A command's parser: its help line, its description, every default shown."""
    return sub.add_parser(name, help=help, description=description or help,
                          formatter_class=Formatter)  # fmt: skip


# ----------------------------------------------------------------------------- the optics
def add_optics(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", choices=PRESETS, default=None,
                   help="built-in instrument (default: song2020, the paper's)")  # fmt: skip
    g.add_argument("--optics", metavar="FILE", help="instrument description (TOML)")


def load_optics(args: argparse.Namespace) -> Microscope:
    if getattr(args, "optics", None):
        return Microscope.from_toml(args.optics)
    return Microscope.preset(getattr(args, "preset", None) or "song2020")


def optics_line(args: argparse.Namespace, scope: Microscope) -> str:
    """One line saying which instrument a run uses."""
    src = args.optics if getattr(args, "optics", None) else f"preset {args.preset or 'song2020'}"
    return (
        f"optics: {src} ({scope.magnification:g}x / NA {scope.numerical_aperture:g}, "
        f"n {scope.medium_index:g}, {scope.lenslet_pitch_um:g} um lenslets f "
        f"{scope.lenslet_focal_length_um:g} um, {scope.pixels_per_lenslet:.2f} px per lenslet)"
    )


# ----------------------------------------------------------------------------- the camera
def add_camera(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "camera", "how ADU become photons; without these the simulator's camera is assumed "
        "(and said so)",
    )  # fmt: skip
    g.add_argument("--offset-adu", type=nonnegative_float, default=None,
                   help="camera offset (ADU); 0 for offset-corrected frames")  # fmt: skip
    g.add_argument("--dark", metavar="DARK.tif", default=None,
                   help="a dark frame (or stack): its mean is the offset, its spread the read "
                        "noise")  # fmt: skip
    g.add_argument("--gain-e-per-adu", "--gain", dest="gain_e_per_adu", type=positive_float,
                   default=None, help="photo-electrons per ADU (--gain: old spelling)")  # fmt: skip
    g.add_argument("--read-noise-e", type=nonnegative_float, default=None,
                   help="read noise (electrons rms)")  # fmt: skip
    g.add_argument("--saturation-adu", type=positive_int, default=None,
                   help="saturation level (ADU; default the file's integer maximum)")


def load_camera(args: argparse.Namespace, dtype: np.dtype | None = None) -> tuple[Camera, dict]:
    """The camera from the flags (and a dark frame), and a record of where each value came
    from, for the sidecar; what is assumed is listed under ``"assumed"``."""
    default = Camera()
    source: dict = {"assumed": []}
    offset, read = args.offset_adu, args.read_noise_e
    if args.dark is not None:
        if offset is not None:
            raise LfmlocError("give either --dark or --offset-adu, not both")
        offset, spread_adu, n_dark = dark_statistics(args.dark)
        source["offset_adu"] = f"dark frame {args.dark} (median of {n_dark} frame(s))"
        if read is None:
            read = spread_adu * (args.gain_e_per_adu or default.gain_e_per_adu)
            source["read_noise_e"] = (
                f"dark frames {args.dark} (median temporal spread)" if n_dark > 1
                else f"dark frame {args.dark} (spatial spread: an upper bound)"
            )  # fmt: skip
    elif offset is not None:
        source["offset_adu"] = "--offset-adu"
    gain = args.gain_e_per_adu
    if gain is not None:
        source["gain_e_per_adu"] = "--gain-e-per-adu"
    if read is not None and "read_noise_e" not in source:
        source["read_noise_e"] = "--read-noise-e"
    for name, v in (("offset_adu", offset), ("gain_e_per_adu", gain), ("read_noise_e", read)):
        if v is None:
            source["assumed"].append(name)
    max_adu = args.saturation_adu
    if max_adu is None:
        max_adu = 65535
        if dtype is not None and np.issubdtype(dtype, np.integer):
            max_adu = int(min(np.iinfo(dtype).max, 65535))
        source["max_adu"] = "the file's data type"
    cam = Camera(
        offset_adu=default.offset_adu if offset is None else offset,
        gain_e_per_adu=default.gain_e_per_adu if gain is None else gain,
        read_noise_e=default.read_noise_e if read is None else read,
        max_adu=max_adu,
    )
    return cam, source


def camera_lines(cam: Camera, source: dict) -> list[str]:
    lines = [f"camera: {cam.describe()}"]
    if source["assumed"]:
        lines.append(
            "warning: assumed the simulator's camera for " + ", ".join(source["assumed"])
            + "; give --offset-adu (or --dark), --gain-e-per-adu and --read-noise-e for real data"
        )
    return lines


def dark_statistics(path: str) -> tuple[float, float, int]:
    """Offset (median ADU), noise (ADU rms) and frame count of a dark frame or stack.

    With two frames or more the noise is the median over pixels of each
    pixel's spread over time (the read noise); with one it is the robust
    spread over the pixels (which adds the pixels' fixed pattern).
    """
    src = lio.FrameSource(path)
    n = min(len(src), 100)
    acc = sq = None
    for i in range(n):
        f = src[i]
        acc = f.copy() if acc is None else acc + f
        sq = f**2 if sq is None else sq + f**2
    mean = acc / n
    offset = float(np.median(mean))
    if n > 1:
        var = np.clip(sq / n - mean**2, 0, None) * n / (n - 1)
        spread = float(np.sqrt(np.median(var)))
    else:
        spread = 1.4826 * float(np.median(np.abs(mean - offset)))
    return offset, spread, n


# ----------------------------------------------------------------------------- depths
def add_depths(p: argparse.ArgumentParser, default=(-60.0, 60.0, 1.0), what="of the atoms"):
    p.add_argument("--depths-um", "--depths", dest="depths", type=finite_float, nargs=3,
                   default=None if default is None else list(default),
                   metavar=("LOW", "HIGH", "STEP"),
                   help=f"depth grid {what} (um, > 0 deeper; --depths: old spelling)"
                   + ("" if default is not None else "; default -60 60 1"))  # fmt: skip


def add_radius_fit(p) -> None:
    """``--radius-range-rel LOW HIGH`` and ``--fixed-radius`` (the fitted radius)."""
    from ..localize.settings import Settings

    lo, hi = Settings().radius_range_rel
    p.add_argument("--radius-range-rel", type=positive_float, nargs=2, default=None,
                   metavar=("LOW", "HIGH"),
                   help="the cells' radius is fitted in this range relative to --radius-um "
                        f"(default {lo:g} {hi:g}: {5 * lo:g}-{5 * hi:g} um for 5 um; a ball "
                        "stack per 0.6 r* to build once)")  # fmt: skip
    p.add_argument("--fixed-radius", action="store_true",
                   help="hold every cell's radius at --radius-um (and try a 2 um ball where "
                        "that explains a cell poorly) instead of fitting it")


def radius_fit_changes(args: argparse.Namespace) -> dict:
    """The Settings changes of :func:`add_radius_fit`'s flags (one-line errors)."""
    rng = getattr(args, "radius_range_rel", None)
    if getattr(args, "fixed_radius", False):
        if rng is not None:
            raise LfmlocError("--fixed-radius and --radius-range-rel: give one of them")
        return {"radius_range_rel": None}
    if rng is not None:
        lo, hi = rng
        if not lo <= 1.0 <= hi or lo == hi:
            raise LfmlocError(
                f"--radius-range-rel {lo:g} {hi:g}: need LOW <= 1 <= HIGH and LOW < HIGH "
                "(relative to --radius-um)"
            )
        return {"radius_range_rel": (float(lo), float(hi))}
    return {}


def check_depth_grid(depths: list[float]) -> np.ndarray:
    lo, hi, step = depths
    if not (lo < hi and step > 0):
        raise LfmlocError(f"--depths-um {lo:g} {hi:g} {step:g}: need LOW < HIGH and STEP > 0")
    n = (hi - lo) / step
    if abs(n - round(n)) > 1e-6:
        raise LfmlocError(
            f"--depths-um: {hi:g} - {lo:g} is not a whole number of {step:g} um steps"
        )
    return lo + np.arange(int(round(n)) + 1) * step


# ----------------------------------------------------------------------------- the grid
def load_grid(path: str, shape: tuple[int, int], scope: Microscope, what: str = "the data"):
    """A grid.json, checked against the frame size and the optics' pitch (one-line errors
    naming the file)."""
    from ..decode.grid import LensletGrid

    try:
        grid = LensletGrid.from_dict(lio.read_json(path))
    except InputError as exc:
        msg = str(exc)
        raise LfmlocError(msg if str(path) in msg else f"{path}: {msg}") from None
    check_grid_pitch(grid, scope, str(path))
    expected = grid.recentred(tuple(shape)).lenslets
    if grid.lenslets != (0, 0) and tuple(grid.lenslets) != tuple(expected):
        raise LfmlocError(
            f"{path} describes {grid.lenslets[0]} x {grid.lenslets[1]} lenslets but {what} "
            f"({shape[0]} x {shape[1]} px) holds {expected[0]} x {expected[1]}; was the grid "
            "made for another camera or binning?"
        )
    return grid


def check_grid_pitch(grid, scope: Microscope, source: str) -> None:
    want = scope.pixels_per_lenslet
    for p in grid.pitch_px:
        if abs(p - want) > PITCH_TOLERANCE * want:
            raise LfmlocError(
                f"{source}: lenslet pitch {p:.3f} px is not the optics' {want:.3f} pixels per "
                "lenslet; check the optics (pixel size, lenslet pitch, relay) or the grid"
            )


def calibrated_grid(white_path: str, shape: tuple[int, int], scope: Microscope):
    """The grid from a white image of the same size (for ``--white``)."""
    from ..decode.calibrate import calibrate_grid

    white, _ = lio.read_image(white_path)
    if white.shape != tuple(shape):
        raise LfmlocError(
            f"the white image is {white.shape[0]} x {white.shape[1]} px but the data "
            f"{shape[0]} x {shape[1]}; use a white image from the same camera set-up"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        grid, _ = calibrate_grid(white, scope.replace(sensor_shape_px=tuple(shape)))
    check_grid_pitch(grid, scope, str(white_path))
    return grid


# ----------------------------------------------------------------------------- outputs
def report_names(directory: str | Path, names: tuple[str, ...]) -> list[Path]:
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise LfmlocError(f"--report {d} is a file; give a directory for the figures")
    return [d / n for n in names]


def warn(message: str) -> None:
    """One ``warning:`` line on standard error (standard output stays the command's result,
    e.g. ``evaluate --json``)."""
    print(f"warning: {message}", file=sys.stderr)


def open_data(args: argparse.Namespace, path: str, scope: Microscope, settings):
    """The frames of ``path`` (lazily), checked against the lenslet grid (``--grid`` or
    ``--white``, one of the two), the depths (with the cells' radius) and the camera flags,
    before any work. Returns ``(frames, sized optics, grid, grid source, camera, camera
    source)``."""
    from .. import io as lio
    from ..forward import check_depths_in_model

    frames = lio.FrameSource(path)
    shape = tuple(frames.info.shape)
    if (args.white is None) == (args.grid is None):
        raise LfmlocError("give either --white WHITE.tif or --grid grid.json (one of the two)")
    sized = scope.replace(sensor_shape_px=shape)
    reach = max(abs(settings.depth_min_um), abs(settings.depth_max_um)) + settings.max_radius_um
    check_depths_in_model(sized, [reach], "--depths-um (with the cells' radius)")
    if args.grid is not None:
        grid, grid_source = load_grid(args.grid, shape, scope), str(args.grid)
    else:
        grid, grid_source = calibrated_grid(args.white, shape, scope), str(args.white)
    camera, camera_source = load_camera(args, frames.info.dtype)
    return frames, sized, grid, grid_source, camera, camera_source


def data_record(sized: Microscope, grid, grid_source: str, camera, camera_source: dict) -> dict:
    """The sidecar's record of what a run's data were read with: grid, optics, camera."""
    return {"grid_source": grid_source, "grid": grid.to_dict(), "optics": sized.to_dict(),
            "camera": camera.to_dict(), "camera_source": camera_source}  # fmt: skip
