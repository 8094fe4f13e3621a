"""``lfmloc optics``: the instrument and the numbers derived from it."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from . import _common as c


def add(sub) -> None:
    p = c.subcommand(
        sub, "optics", "print the instrument's derived numbers (or write a TOML to edit)"
    )
    c.add_optics(p)
    p.add_argument(
        "--wavelength-um",
        type=c.positive_float,
        default=None,
        help="evaluate at another wavelength (default: the optics')",
    )
    p.add_argument("--write", metavar="FILE", help="also write the instrument as TOML")
    p.add_argument("--force", action="store_true", help="overwrite an existing --write file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.write:
        c.check_outputs(args, [args.write])
    scope = c.load_optics(args)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scope.check_f_number()
    rows = scope.derived_table(args.wavelength_um)
    width = max(len(r[0]) for r in rows)
    print(f"# {args.optics or ('preset ' + (args.preset or 'song2020'))}")
    for name, value, unit in rows:
        print(f"{name:<{width}}  {value} {unit}".rstrip())
    for w in caught:
        c.warn(str(w.message))
    if args.write:
        Path(args.write).write_text(scope.to_toml())
        print(f"wrote {args.write}")
    return 0
