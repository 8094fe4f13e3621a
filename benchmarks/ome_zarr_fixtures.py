"""Write the two small OME-Zarr recordings of ``tests/data/`` with ome-zarr's own writer.

The reader of :func:`lfmloc.io.open_ome_zarr` reads the metadata itself (no ome-zarr at run
time, see ``docs/benchmarks/traces.md``), so its tests read files written by the reference
implementation, not only files written by lfmloc's tests:

* ``tyx-v04.ome.zarr``: OME-NGFF 0.4 on Zarr v2 (``.zattrs``), axes t, y, x, 6 frames of
  12 x 16 px in chunks of 4 frames (the last chunk short), x scale 0.26 micrometer;
* ``tczyx-v05.ome.zarr``: OME-NGFF 0.5 on Zarr v3 (``zarr.json``), axes t, c, z, y, x with
  c = z = 1, 5 frames of 12 x 16 px, a frame per chunk, x scale 325 nanometer.

Both have a second, half-size resolution level (a reader taking it would see 6 x 8 px).
Pixel ``(t, y, x)`` is ``1000 t + 16 y + x + 1`` (uint16); the tests compute it again.

Usage (needs ``pip install ome-zarr``; tested with ome-zarr 0.18.0, zarr 3.1.6)::

    python benchmarks/ome_zarr_fixtures.py tests/data
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np


def pixels(n_frames: int, rows: int = 12, cols: int = 16) -> np.ndarray:
    """The fixtures' frames: pixel ``(t, y, x)`` = ``1000 t + 16 y + x + 1`` (uint16)."""
    t, y, x = np.meshgrid(np.arange(n_frames), np.arange(rows), np.arange(cols), indexing="ij")
    return (1000 * t + 16 * y + x + 1).astype(np.uint16)


def main() -> None:
    import zarr
    from ome_zarr.format import FormatV04, FormatV05
    from ome_zarr.writer import write_image

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    out = ap.parse_args().out
    cases = [
        (
            "tyx-v04.ome.zarr",
            FormatV04(),
            pixels(6),
            "tyx",
            (4, 12, 16),
            {"t": 0.05, "y": 0.26, "x": 0.26},
            {"t": "second", "y": "micrometer", "x": "micrometer"},
        ),
        (
            "tczyx-v05.ome.zarr",
            FormatV05(),
            pixels(5)[:, None, None],
            "tczyx",
            (1, 1, 1, 12, 16),
            {"t": 0.05, "c": 1.0, "z": 1.0, "y": 325.0, "x": 325.0},
            {"t": "second", "z": "nanometer", "y": "nanometer", "x": "nanometer"},
        ),
    ]
    for name, fmt, data, axes, chunks, scale, units in cases:
        path = out / name
        if path.exists():
            shutil.rmtree(path)
        group = zarr.open_group(str(path), mode="w", zarr_format=fmt.zarr_format)
        write_image(
            data,
            group=group,
            axes=axes,
            fmt=fmt,
            scale_factors=[2],
            storage_options={"chunks": chunks},
            scale=scale,
            axes_units=units,
        )
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
