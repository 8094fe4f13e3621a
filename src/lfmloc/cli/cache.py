"""``lfmloc cache info | clear``: what the pattern cache holds, and reclaiming it."""

from __future__ import annotations

import argparse

from .. import cache
from . import _common as c


def add(sub) -> None:
    p = c.subcommand(
        sub,
        "cache",
        "show or clear the on-disk cache of wave-optics patterns",
        "Patterns, source stacks and dictionaries are computed once per instrument and kept "
        "in $LFMLOC_CACHE_DIR (default ~/.cache/lfmloc), held to $LFMLOC_CACHE_MAX_GB "
        f"gigabytes (default {cache.DEFAULT_MAX_GB:g}; 0 or none: no cap) by deleting the "
        "least recently used entries.",
    )
    p.add_argument(
        "action", choices=("info", "clear"), help="show the sizes and the cap, or delete them"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.action == "info":
        print(cache.info().table())
        return 0
    freed = cache.clear()
    print(f"cleared {cache.cache_dir()} ({freed / 1e6:.1f} MB freed)")
    return 0
