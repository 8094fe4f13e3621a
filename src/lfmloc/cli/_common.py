"""Pieces shared by the commands: argument types, the optics, the camera, the grid, outputs."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from .. import data
from ..camera import Camera
from ..data import (  # noqa: F401  (the commands' names for them)
    CameraChoice,
    OpenedData,
    calibrated_grid,
    camera_from,
    check_grid_pitch,
    load_grid,
)
from ..errors import LfmlocError
from ..optics import PRESETS, Microscope


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """``--help`` shows every default, and descriptions keep their line breaks.

    A flag whose default is None (its help says what applies instead, often a
    setting's default) gets no ``(default: None)``, and an on/off switch (``--force``)
    no ``(default: False)``: off unless given."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or isinstance(
            action, argparse._StoreTrueAction | argparse._StoreFalseAction
        ):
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


def decay_time(text: str) -> float | str:
    """``--spikes``'s value: a decay time in seconds, > 0, or ``estimate``
    (:func:`lfmloc.traces.spikes.parse_decay`)."""
    from ..errors import InputError
    from ..traces.spikes import parse_decay

    try:
        return parse_decay(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def subcommand(sub, name: str, help: str, description: str | None = None):
    """A command's parser: its help line, its description, every default shown."""
    return sub.add_parser(
        name, help=help, description=description or help, formatter_class=Formatter
    )


# ----------------------------------------------------------------------------- the optics
def add_optics(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--preset",
        choices=PRESETS,
        default=None,
        help="built-in instrument (default: song2020, the paper's)",
    )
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
    d = Camera()
    g = p.add_argument_group(
        "camera",
        "how ADU become photons; without these the simulator's camera is assumed (and said so)",
    )
    g.add_argument(
        "--offset-adu",
        type=nonnegative_float,
        default=None,
        help="camera offset (ADU); 0 for offset-corrected frames (default: the simulator's "
        f"{d.offset_adu:g} ADU, with a warning)",
    )
    g.add_argument(
        "--dark",
        metavar="DARK.tif",
        default=None,
        help="a dark frame (or stack) of the data's size, instead of --offset-adu: the median "
        "over the pixels of each pixel's mean is the offset, the spread the read noise",
    )
    g.add_argument(
        "--gain-e-per-adu",
        "--gain",
        dest="gain_e_per_adu",
        type=positive_float,
        default=None,
        help="photo-electrons per ADU (--gain: old spelling; default: the simulator's "
        f"{d.gain_e_per_adu:g}, with a warning)",
    )
    g.add_argument(
        "--read-noise-e",
        type=nonnegative_float,
        default=None,
        help="read noise (electrons rms; default: from --dark, else the simulator's "
        f"{d.read_noise_e:g}, with a warning)",
    )
    g.add_argument(
        "--saturation-adu",
        type=positive_int,
        default=None,
        help="saturation level (ADU; default the file's integer maximum)",
    )


def camera_options(args: argparse.Namespace) -> dict:
    """:func:`lfmloc.data.camera_from`'s keyword arguments from the camera flags."""
    return {
        k: getattr(args, k)
        for k in ("offset_adu", "dark", "gain_e_per_adu", "read_noise_e", "saturation_adu")
    }


def load_camera(
    args: argparse.Namespace,
    dtype: np.dtype | None = None,
    shape: tuple[int, int] | None = None,
) -> tuple[Camera, dict]:
    """The camera from the flags (and a dark frame, refused unless its frames are ``shape``
    ``(rows, cols)`` px), and a record of where each value came from, for the sidecar; what
    is assumed is listed under ``"assumed"``."""
    choice = camera_from(dtype, shape=shape, **camera_options(args))
    return choice.camera, choice.source


def camera_lines(cam: Camera, source: dict) -> list[str]:
    """The camera in one line, and a ``warning:`` line when values were assumed
    (:meth:`lfmloc.data.CameraChoice.lines`); print them with :func:`say`."""
    return CameraChoice(cam, source).lines()


def say(lines: str | list[str]) -> None:
    """Print lines of a command's report: a ``warning:`` line on standard error, the
    others on standard output."""
    for line in [lines] if isinstance(lines, str) else lines:
        print(line, file=sys.stderr if line.startswith("warning:") else sys.stdout)


# ----------------------------------------------------------------------------- depths
def _settings_depths() -> tuple[float, float, float]:
    """The depth grid ``(low, high, step)`` um of :class:`lfmloc.localize.Settings`."""
    from ..localize.settings import Settings

    s = Settings()
    return (s.depth_min_um, s.depth_max_um, s.depth_step_um)


def add_depths(p: argparse.ArgumentParser, default="settings", what="of the atoms"):
    """``--depths-um LOW HIGH STEP``; ``default``: the grid shown as the flag's default
    (``"settings"``: :class:`lfmloc.localize.Settings`'), or None for a flag left None
    whose help names the Settings' grid."""
    if isinstance(default, str):
        default = _settings_depths()
    shown = " ".join(f"{v:g}" for v in _settings_depths())
    p.add_argument(
        "--depths-um",
        "--depths",
        dest="depths",
        type=finite_float,
        nargs=3,
        default=None if default is None else list(default),
        metavar=("LOW", "HIGH", "STEP"),
        help=f"depth grid {what} (um, > 0 deeper; --depths: old spelling)"
        + ("" if default is not None else f"; default {shown}"),
    )


def add_radius_fit(p) -> None:
    """``--radius-range-rel LOW HIGH`` and ``--fixed-radius`` (the fitted radius)."""
    from ..localize.settings import Settings

    lo, hi = Settings().radius_range_rel
    p.add_argument(
        "--radius-range-rel",
        type=positive_float,
        nargs=2,
        default=None,
        metavar=("LOW", "HIGH"),
        help="the cells' radius is fitted in this range relative to --radius-um "
        f"(default {lo:g} {hi:g}: {5 * lo:g}-{5 * hi:g} um for 5 um; a ball "
        "stack per 0.6 r* to build once)",
    )
    p.add_argument(
        "--fixed-radius",
        action="store_true",
        help="hold every cell's radius at --radius-um (and try a 2 um ball where "
        "that explains a cell poorly) instead of fitting it",
    )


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


# ----------------------------------------------------------------------------- outputs
#: The flags (argparse ``dest``) that name what a command reads.
INPUT_FLAGS = (
    "raw",
    "stack",
    "white",
    "from_data",
    "grid",
    "optics",
    "dark",
    "dictionary",
    "cells",
    "estimate",
    "truth",
)


def inputs_of(args: argparse.Namespace) -> list[str]:
    """The files and folders a command reads (its :data:`INPUT_FLAGS` that are given): what
    none of its outputs may be, whatever ``--force`` says (:func:`lfmloc.io.check_outputs`)."""
    return [str(v) for k in INPUT_FLAGS if (v := getattr(args, k, None)) not in (None, "")]


def check_outputs(
    args: argparse.Namespace, paths, extra_inputs=(), *, overwrite: bool | None = None
) -> list[Path]:
    """:func:`lfmloc.io.check_outputs` of ``paths`` with ``--force`` (or ``overwrite``) and
    the command's inputs (:func:`inputs_of`, and ``extra_inputs``): an output that is an
    input is refused whatever ``--force`` says."""
    from .. import io as lio

    force = getattr(args, "force", False) if overwrite is None else overwrite or args.force
    inputs = inputs_of(args) + [str(p) for p in extra_inputs]
    return lio.check_outputs(paths, force, inputs=inputs)


def report_names(directory: str | Path, names: tuple[str, ...]) -> list[Path]:
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise LfmlocError(f"--report {d} is a file; give a directory for the figures")
    return [d / n for n in names]


def warn(message: str) -> None:
    """One ``warning:`` line on standard error (standard output stays the command's result,
    e.g. ``evaluate --json``)."""
    print(f"warning: {message}", file=sys.stderr)


def open_data(args: argparse.Namespace, path: str, scope: Microscope, settings) -> OpenedData:
    """:func:`lfmloc.data.open_data` with the flags ``--grid``, ``--white``, ``--fixed-optics``
    and the camera's."""
    return data.open_data(
        path,
        scope,
        settings,
        grid=args.grid,
        white=args.white,
        camera=camera_options(args),
        fixed_optics=bool(getattr(args, "fixed_optics", False)),
    )
