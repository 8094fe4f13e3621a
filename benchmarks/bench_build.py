"""A new instrument's first run: the one-time build of the dictionary and the fit's stacks
(issue 11, item 8).

Runs ``lfmloc.localize.prepare`` with an empty cache, each time in a fresh
process (so that nothing is cached in memory either and the peak resident
memory is the build's), for the paper's optics over -60..60 um (the
default settings: ball atoms of r* = 5 um, the fit's stacks of 5 and 2 um)
and prints a table: wall time (median of ``--repeats``), peak resident memory,
and the ratio against the first build of the run: with ``--baseline-src DIR``
the same build on another checkout's ``src`` (e.g. a worktree of an earlier
commit, the peer), else this checkout with the first ``--workers`` count.
Target: < 60 s on 2 cores.

Usage: ``python benchmarks/bench_build.py [--depths-um LO HI] [--repeats N]
[--workers N ...] [--baseline-src DIR] [--optics TOML] [--fixed-radius]``

(``--fixed-radius`` adds a first row: this checkout's build with the radius
held at r*, i.e. without the fitted radius's extra ball stacks.)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path[:0] = [str(Path(__file__).parent)]
from _util import print_table  # noqa: E402

_CHILD = r"""
import json, resource, sys, time
from lfmloc import Microscope
from lfmloc.localize import Settings, prepare
lo, hi, kind, toml = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3], sys.argv[4]
fixed = sys.argv[5] == "fixed"
optics = Microscope.from_toml(toml) if toml else Microscope.preset("song2020")
extra = {"radius_range_rel": None} if fixed else {}
t = time.perf_counter()
models = prepare(optics,
                 Settings(kind=kind, depth_min_um=lo, depth_max_um=hi, **extra))
seconds = time.perf_counter() - t
print(json.dumps({"s": seconds, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "atoms": list(models.dictionary.atoms.shape)}))
"""


def build(
    src: Path, lo: float, hi: float, kind: str, workers: int | None, toml: str, fixed: bool = False
) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), MPLBACKEND="Agg")
    env.pop("LFMLOC_WORKERS", None)
    if workers is not None:
        env["LFMLOC_WORKERS"] = str(workers)
    with tempfile.TemporaryDirectory(prefix="lfmloc-build-") as cache:
        env["LFMLOC_CACHE_DIR"] = cache
        out = subprocess.run(
            [
                sys.executable,
                "-c",
                _CHILD,
                str(lo),
                str(hi),
                kind,
                toml,
                "fixed" if fixed else "fitted",
            ],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--depths-um", type=float, nargs=2, default=[-60.0, 60.0])
    ap.add_argument("--kind", default="ball", choices=["ball", "point"])
    ap.add_argument("--optics", default="", help="an instrument's TOML (default the paper's)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument(
        "--baseline-src",
        type=Path,
        default=None,
        help="another checkout's src/ to time the same build with (the peer)",
    )
    ap.add_argument(
        "--fixed-radius",
        action="store_true",
        help="also time this checkout's build with the radius held at r* (no "
        "radius stacks beyond r* and the small ball), as the first row",
    )
    args = ap.parse_args()
    here = Path(__file__).resolve().parents[1] / "src"
    lo, hi = args.depths_um
    configs: list[tuple[str, Path, int | None, bool]] = []
    if args.baseline_src is not None:
        configs.append((f"baseline ({args.baseline_src})", args.baseline_src, None, False))
    if args.fixed_radius:
        w = args.workers[-1]
        configs.append(
            (f"this checkout, radius held, {w} thread{'s' if w > 1 else ''}", here, w, True)
        )
    configs += [
        (f"this checkout, {w} thread{'s' if w > 1 else ''}", here, w, False) for w in args.workers
    ]
    results = {}
    for name, src, w, fixed in configs:
        runs = [build(src, lo, hi, args.kind, w, args.optics, fixed) for _ in range(args.repeats)]
        results[name] = (statistics.median(r["s"] for r in runs), max(r["rss_mb"] for r in runs))
        print(f"{name}: {results[name][0]:.1f} s", flush=True)
    ref = results[configs[0][0]][0]
    rows = [[name, f"{s:.1f}", f"{mb:.0f}", f"{ref / s:.2f}"] for name, (s, mb) in results.items()]
    print(
        f"\ncold build of prepare() for {args.optics or 'song2020'}, {args.kind} atoms, "
        f"{lo:g}..{hi:g} um, {len(os.sched_getaffinity(0))} usable cores, "
        f"median of {args.repeats}"
    )
    print_table(rows, ["build", "time (s)", "peak RSS (MB)", f"speed-up vs {configs[0][0]}"])


if __name__ == "__main__":
    main()
