"""What lfmloc reports on the real light-field images in ../shared/data.

The page docs/benchmarks/real-data.md reads its output.

    python benchmarks/real_data.py --out /tmp/real          # both sets
    python benchmarks/real_data.py --out /tmp/real --only guv

No ground truth comes with these images; what is printed is what needs none: the
calibration's residual, the white image's micro-images against the optics, the number of
beads reported, the correlation of their model with the frame, and the split-aperture
disagreement. The data folder is ../shared/data beside the repository (set LFMLOC_DATA to
use another); a set that is absent is skipped with a note.

* HyLFM beads (20x / 0.5 NA, 125 um lenslets): with the nominal optics (to show how they
  fail) and with the effective optics the white image asks for (lenslet focal length
  2500 um instead of 3125), as points, -120..120 um, three detection rounds and the bead
  settings.
* napari-LF GUV (60x / 1.2 NA, 100 um lenslets, 15.4 px per lenslet, a dark frame): a vesicle
  membrane, not point-like: calibration, the micro-images, the camera from the dark frame,
  and how far 5 um balls explain it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from lfmloc.cli import main

DATA = Path(os.environ.get("LFMLOC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))

HYLFM_NOMINAL = """[microscope]
magnification = 22.2
numerical_aperture = 0.5
medium_index = 1.33
wavelength_um = 0.52
tube_focal_length_mm = 200.0
lenslet_pitch_um = 125.0
lenslet_focal_length_um = 3125.0
lenslet_shape = "square"
pixel_size_um = 6.5
sensor_shape_px = [1201, 1601]
relay_magnification = 1.0
"""

GUV = """[microscope]
magnification = 60.0
numerical_aperture = 1.2
medium_index = 1.35
wavelength_um = 0.593
tube_focal_length_mm = 200.0
lenslet_pitch_um = 100.0
lenslet_focal_length_um = 2500.0
lenslet_shape = "square"
pixel_size_um = 6.5
sensor_shape_px = [436, 436]
relay_magnification = 1.0
"""


def _run(argv: list[str]) -> tuple[int, float]:
    print("$ lfmloc " + " ".join(argv), flush=True)
    t = time.perf_counter()
    rc = main(argv)
    return rc, time.perf_counter() - t


def hylfm(out: Path) -> None:
    d = DATA / "hylfm-beads"
    if not (d / "raw.tif").exists():
        print(f"skipped: {d} is absent")
        return
    out.mkdir(parents=True, exist_ok=True)
    nominal = out / "hylfm_nominal.toml"
    nominal.write_text(HYLFM_NOMINAL)
    effective = out / "hylfm_effective.toml"
    effective.write_text(
        HYLFM_NOMINAL.replace(
            "lenslet_focal_length_um = 3125.0", "lenslet_focal_length_um = 2500.0"
        )
    )
    _run(
        [
            "calibrate",
            str(d / "white.tif"),
            "--optics",
            str(effective),
            "--out",
            str(out / "grid.json"),
            "--force",
        ]
    )
    _run(
        [
            "localize",
            str(d / "raw.tif"),
            "--grid",
            str(out / "grid.json"),
            "--optics",
            str(nominal),
            "--kind",
            "point",
            "--depths-um",
            "-40",
            "40",
            "1",
            "--out",
            str(out / "cells_nominal.csv"),
            "--force",
            "--quiet",
        ]
    )
    rc, dt = _run(
        [
            "localize",
            str(d / "raw.tif"),
            "--grid",
            str(out / "grid.json"),
            "--optics",
            str(effective),
            "--kind",
            "point",
            "--depths-um",
            "-120",
            "120",
            "1",
            "--detect-rounds",
            "3",
            "--min-explained",
            "0.6",
            "--min-blob-delta",
            "0",
            "--report",
            str(out / "report_effective"),
            "--out",
            str(out / "cells_effective.csv"),
            "--force",
            "--quiet",
        ]
    )
    print(f"effective optics: exit {rc}, {dt:.0f} s")


def guv(out: Path) -> None:
    d = DATA / "napari-lf-guv"
    if not (d / "raw.tif").exists():
        print(f"skipped: {d} is absent")
        return
    out.mkdir(parents=True, exist_ok=True)
    optics = out / "guv.toml"
    optics.write_text(GUV)
    _run(
        [
            "calibrate",
            str(d / "white.tif"),
            "--optics",
            str(optics),
            "--out",
            str(out / "guv_grid.json"),
            "--force",
        ]
    )
    _run(
        [
            "views",
            str(d / "raw.tif"),
            "--grid",
            str(out / "guv_grid.json"),
            "--optics",
            str(optics),
            "--out",
            str(out / "guv_views.png"),
            "--force",
        ]
    )
    rc, dt = _run(
        [
            "localize",
            str(d / "raw.tif"),
            "--grid",
            str(out / "guv_grid.json"),
            "--optics",
            str(optics),
            "--dark",
            str(d / "dark.tif"),
            "--depths-um",
            "-20",
            "20",
            "1",
            "--report",
            str(out / "guv_report"),
            "--out",
            str(out / "guv_cells.csv"),
            "--force",
            "--quiet",
        ]
    )
    print(f"GUV: exit {rc}, {dt:.0f} s")


def cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="a folder for the outputs")
    ap.add_argument("--only", choices=("hylfm", "guv"), default=None)
    args = ap.parse_args(argv)
    if args.only in (None, "hylfm"):
        hylfm(args.out)
    if args.only in (None, "guv"):
        guv(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
