"""Command-line interface, one module per command.

``lfmloc optics | simulate | calibrate | views | dictionary | localize |
traces | render | fit-psf | evaluate | export | cache | demo``. Errors a user can cause are
printed as one line (``lfmloc: error: ...``) with exit status 2, before any work where they can
be known before; nothing a user wrote is overwritten without ``--force``.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
import warnings

from .. import __version__
from ..errors import LfmlocError
from . import (
    cache,
    calibrate,
    demo,
    dictionary,
    evaluate,
    export,
    fit_psf,
    localize,
    optics,
    render,
    simulate,
    traces,
    views,
)

__all__ = ["main", "build_parser"]

COMMANDS = (
    optics,
    simulate,
    calibrate,
    views,
    dictionary,
    localize,
    traces,
    render,
    fit_psf,
    evaluate,
    export,
    cache,
    demo,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lfmloc", description="3D localization of cells in light-field microscopy."
    )
    parser.add_argument("--version", action="version", version=f"lfmloc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.add(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


_SHOWN: set[str] = set()


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Python warnings raised during a command, as the CLI's own one-line ``warning:``
    (each text once: a check made before the work and again per frame says it once)."""
    text = _one_line(message)
    if text not in _SHOWN:
        _SHOWN.add(text)
        print(f"warning: {text}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status (0 success, 2 bad input, 130 interrupted)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.getLogger("tifffile").setLevel(logging.ERROR)  # its warnings are ours to word
    try:
        with warnings.catch_warnings():
            _SHOWN.clear()
            warnings.showwarning = _show_warning
            return int(args.func(args) or 0)
    except LfmlocError as exc:
        print(f"lfmloc: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except MemoryError:
        print(
            "lfmloc: error: out of memory; use a smaller frame, fewer depths or a narrower "
            "depth range",
            file=sys.stderr,
        )
        return 2
    except BrokenPipeError:
        # the reader went away (``| head``); silence the flush at exit, then say so
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except OSError:
            pass
        print("lfmloc: error: the output pipe was closed before the output ended", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        what = errno.errorcode.get(exc.errno or 0, "") if exc.errno else ""
        print(
            f"lfmloc: error: {exc.strerror or _one_line(exc)}{where}"
            + (f" [{what}]" if what else ""),
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("lfmloc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
