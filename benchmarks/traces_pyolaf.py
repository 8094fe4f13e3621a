"""Traces on a recording whose cells' light comes from pyolaf's independent model.

    python benchmarks/traces_pyolaf.py                        # 8 cells, 448 px, 250 frames
    python benchmarks/traces_pyolaf.py --work /tmp/pyolaf_rec --frames 300 --json out.json

The simulator of ``lfmloc simulate`` shares its forward model with the footprints
``lfmloc traces`` fits (an inverse crime). Here every cell's footprint is made
by :func:`pyolaf_images.make_pyolaf_image` instead (pyolaf 0.2.1's wave-optics
patterns of 5 um balls, projected on its own object grid and resampled onto the
rotated, non-integer lenslet grid of the camera; see that module): one
noise-free camera image per cell at unit brightness, alternately at
``--cell-depths`` (default -15 and +15 um, whose pyolaf patterns
``benchmarks/pyolaf_images.py`` has already cached: four depths, 11.25-18.75 um;
other depths cost 2-4 minutes of pyolaf each). The recording is then:

* each cell's photons per frame from :mod:`lfmloc.forward.activity` (Poisson
  spikes at ``--spike-rate-hz`` through the GCaMP6f-like kernel at 20 Hz; a
  baseline of ``--photons`` detected photons per cell per frame);
* a smooth background as bright as the cells in total at baseline
  (``--background-ratio`` 1): two random fields of broad Gaussian blobs (60-150 px)
  over the sensor, each under the micro-images of the lenslets (a white image:
  light that fills every micro-image evenly, what out-of-focus scattered light
  does), drifting independently (10 % on 10 s and 7 s);
* Poisson noise and the camera's (``lfmloc.camera.Camera().record``: 100 ADU
  offset, read noise 1.6 e).

``lfmloc traces raw.tif --grid grid.json --depths-um -20 20 1 --offset-adu 100``
is run on it in its own process, with the nominal lfmloc model (its own
footprints, dictionary and fit; the true grid), and its ``cells.csv`` is matched
to the truth one to one within ``--max-dist-um`` (5 um, 3D) as ``lfmloc
evaluate`` does. Printed: recall, precision, the position errors, and the
correlation of each matched cell's ``traces.csv`` column with its true photons
(median, worst). What is not independent: the background's micro-image
pattern is lfmloc's white image (the demixer's background basis is that white
image times smooth bumps, so it can represent this background), and the camera
model is lfmloc's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).parent)]
from _util import match_recording  # noqa: E402

from lfmloc import io as lio  # noqa: E402
from lfmloc.camera import Camera  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.forward.activity import Activity  # noqa: E402
from lfmloc.forward.simulate import white_image  # noqa: E402
from lfmloc.optics import Microscope  # noqa: E402

_RUN = "import sys; from lfmloc.cli import main; sys.exit(main(sys.argv[1:]))"


@contextlib.contextmanager
def _cache_at(path: str | None):
    """``$LFMLOC_CACHE_DIR`` set to ``path`` (the pyolaf patterns' cache) for a while."""
    old = os.environ.get("LFMLOC_CACHE_DIR")
    if path:
        os.environ["LFMLOC_CACHE_DIR"] = path
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("LFMLOC_CACHE_DIR", None)
        else:
            os.environ["LFMLOC_CACHE_DIR"] = old


def pyolaf_footprints(a, work: Path) -> dict:
    """Each cell's noise-free camera image per detected photon from pyolaf, the truth and
    the grid (cached in ``work/footprints.npz``)."""
    path = work / "footprints.npz"
    if path.exists():
        with np.load(path) as z:
            return {
                "fp": z["fp"],
                "truth": z["truth"],
                "grid": json.loads(str(z["grid"])),
                "seconds": float(z["seconds"]),
            }
    from pyolaf_images import make_pyolaf_image

    t0 = time.perf_counter()
    with _cache_at(a.pyolaf_cache):
        d = make_pyolaf_image(
            a.seed,
            n_cells=a.cells,
            sensor_px=a.sensor_px,
            cell_depths_um=tuple(a.cell_depths),
            brightness_range=(1.0, 1.0),
            min_separation_um=a.min_separation_um,
            keep_cells=tuple(range(a.cells)),
            camera=Camera(),
        )
    secs = time.perf_counter() - t0
    fp = np.stack([d["cell_images"][i] for i in range(a.cells)]).astype(np.float32)
    out = {"fp": fp, "truth": d["truth"], "grid": d["grid"].to_dict(), "seconds": secs}
    np.savez(path, fp=fp, truth=d["truth"], grid=json.dumps(out["grid"]), seconds=secs)
    return out


def _blobs(rng: np.random.Generator, shape: tuple[int, int], n: int = 6) -> np.ndarray:
    """A smooth random field: ``n`` Gaussian blobs of 60-150 px, positive, mean 1."""
    r, c = np.mgrid[: shape[0], : shape[1]].astype(float)
    f = np.full(shape, 0.2)
    for _ in range(n):
        r0, c0 = rng.uniform(0, shape[0]), rng.uniform(0, shape[1])
        s = rng.uniform(60.0, 150.0)
        f += rng.uniform(0.5, 1.5) * np.exp(-((r - r0) ** 2 + (c - c0) ** 2) / (2 * s * s))
    return f / f.mean()


def make_recording(a, work: Path) -> dict:
    """raw.tif, grid.json, truth.csv and truth_traces.csv in ``work``."""
    fps = pyolaf_footprints(a, work)
    fp, truth = fps["fp"], fps["truth"]
    grid = LensletGrid.from_dict(fps["grid"])
    shape = fp.shape[1:]
    sized = Microscope.preset("song2020").replace(sensor_shape_px=shape)
    rng = np.random.default_rng(a.seed + 1000)
    act = Activity(frame_rate_hz=20.0, spike_rate_hz=a.spike_rate_hz)
    spikes = act.spike_times(a.cells, a.frames, rng)
    photons = act.traces(np.full(a.cells, a.photons), act.dff(spikes, a.frames))
    white = white_image(sized, grid, None, sensor_shape_px=shape, mean_photons=1.0)
    fields = [white * _blobs(rng, shape), white * _blobs(rng, shape)]
    total = a.background_ratio * a.cells * a.photons  # background photons per frame
    fields = [f * (total / 2 / f.sum()) for f in fields]
    t = np.arange(a.frames) / 20.0
    drift = np.column_stack(
        [1 + 0.1 * np.sin(2 * np.pi * t / 10.0), 1 + 0.1 * np.cos(2 * np.pi * t / 7.0)]
    )
    cam = Camera()
    flat = fp.reshape(a.cells, -1)

    def frames():
        for k in range(a.frames):
            img = (photons[k] @ flat).reshape(shape)
            img = img + drift[k, 0] * fields[0] + drift[k, 1] * fields[1]
            yield cam.record(img, rng)

    lio.write_stack(work / "raw.tif", frames(), a.frames, shape, np.uint16)
    lio.write_json(work / "grid.json", grid.to_dict(), overwrite=True)
    lio.write_table(
        work / "truth.csv",
        {k: truth[:, i] for i, k in enumerate(("x_um", "y_um", "z_um", "radius_um", "brightness"))},
        overwrite=True,
    )
    tt = {"frame": np.arange(a.frames), **{f"cell_{i}": photons[:, i] for i in range(a.cells)}}
    lio.write_table(work / "truth_traces.csv", tt, overwrite=True)
    on_sensor = flat.sum(axis=1)
    return {
        "pyolaf_s": fps["seconds"],
        "footprint_photons_on_sensor": on_sensor.tolist(),
        "background_photons_per_frame": float(sum(f.sum() for f in fields)),
        "cells_photons_per_frame_at_baseline": float(a.cells * a.photons * on_sensor.mean()),
    }


def score(a, work: Path) -> dict:
    m = match_recording(work, work / "tr", a.max_dist_um)
    cells, tt, got, q, p = m["cells"], m["truth_traces"], m["traces"], m["q"], m["p"]
    ev, ei, ti = m["ev"], m["ei"], m["ti"]
    per_cell = []
    for j, i in zip(ei.tolist(), ti.tolist(), strict=True):
        x, y = got[f"cell_{int(cells['id'][j])}"], tt[f"cell_{i}"]
        ok = np.isfinite(x)
        per_cell.append(
            {
                "truth": i,
                "found": int(cells["id"][j]),
                "z_um": float(q[i, 2]),
                "dist_um": float(np.linalg.norm(p[j] - q[i])),
                "correlation": float(np.corrcoef(x[ok], y[ok])[0, 1]),
                "photons_ratio": float(np.nanmean(x) / np.mean(y)),
            }
        )
    r = np.array([c["correlation"] for c in per_cell])
    return {
        "true": ev.n_true,
        "found": ev.n_estimated,
        "tp": ev.tp,
        "recall": ev.recall,
        "precision": ev.precision,
        "rmse_x_um": ev.rmse_x_um,
        "rmse_y_um": ev.rmse_y_um,
        "rmse_z_um": ev.rmse_z_um,
        "corr_median": float(np.median(r)) if r.size else float("nan"),
        "corr_min": float(np.min(r)) if r.size else float("nan"),
        "per_cell": per_cell,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=8)
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--sensor-px", type=int, default=448)
    ap.add_argument(
        "--cell-depths",
        type=float,
        nargs="+",
        default=[-15.0, 15.0],
        help="depths the cells alternate between (um, > 0 deeper)",
    )
    ap.add_argument(
        "--min-separation-um",
        type=float,
        default=20.0,
        help="least lateral distance between cells (um)",
    )
    ap.add_argument(
        "--photons", type=float, default=1.5e4, help="baseline detected photons per cell per frame"
    )
    ap.add_argument(
        "--background-ratio",
        type=float,
        default=1.0,
        help="background photons per frame over the cells' at baseline",
    )
    ap.add_argument("--spike-rate-hz", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-dist-um", type=float, default=5.0)
    ap.add_argument(
        "--pyolaf-cache",
        default=str(Path.home() / ".cache" / "lfmloc"),
        help="cache folder holding pyolaf_patterns/ (the patterns are read from there)",
    )
    ap.add_argument("--work", default=None, help="folder kept for the recording and tables")
    ap.add_argument("--json", default=None, help="write the results as JSON")
    a = ap.parse_args()
    with contextlib.ExitStack() as stack:
        work = Path(a.work) if a.work else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        work.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        made = make_recording(a, work)
        t_rec = time.perf_counter() - t0
        print(
            f"recording: {a.cells} cells at {a.cell_depths} um (pyolaf footprints, "
            f"{made['pyolaf_s']:.0f} s), {a.frames} frames of {a.sensor_px} px, "
            f"{a.photons:g} photons/cell/frame at baseline, background "
            f"{made['background_photons_per_frame']:.3g} photons/frame; {t_rec:.0f} s",
            flush=True,
        )
        cmd = [
            "traces",
            str(work / "raw.tif"),
            "--grid",
            str(work / "grid.json"),
            "--depths-um",
            "-20",
            "20",
            "1",
            "--offset-adu",
            "100",
            "--frame-rate-hz",
            "20",
            "--out",
            str(work / "tr"),
            "--force",
            "--quiet",
        ]
        print("lfmloc " + " ".join(cmd), flush=True)
        t0 = time.perf_counter()
        with open(work / "traces.log", "w") as fh:
            rc = subprocess.call(
                [sys.executable, "-c", _RUN, *cmd], stdout=fh, stderr=subprocess.STDOUT
            )
        t_tr = time.perf_counter() - t0
        if rc != 0:
            raise SystemExit(f"lfmloc traces failed ({rc}):\n{(work / 'traces.log').read_text()}")
        res = score(a, work)
        res.update(made, traces_s=t_tr, recording_s=t_rec, settings=vars(a))
        print(
            f"{res['tp']}/{res['true']} cells found, {res['found'] - res['tp']} false: recall "
            f"{res['recall']:.3f}, precision {res['precision']:.3f}; RMSE x/y/z "
            f"{res['rmse_x_um']:.2f}/{res['rmse_y_um']:.2f}/{res['rmse_z_um']:.2f} um; trace "
            f"correlation median {res['corr_median']:.3f}, worst {res['corr_min']:.3f}; "
            f"traces {t_tr:.0f} s"
        )
        for c in res["per_cell"]:
            print(
                f"  truth {c['truth']} (z {c['z_um']:+.0f} um) -> cell {c['found']}: "
                f"{c['dist_um']:.2f} um, r = {c['correlation']:.3f}, photons "
                f"x{c['photons_ratio']:.2f}"
            )
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
