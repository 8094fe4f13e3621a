"""Traces: frames per second of the demixing once positions are known, against per-frame
localize, with peak memory.

    python benchmarks/bench_traces.py                  # 512 x 512, 15 cells, 200 frames
    python benchmarks/bench_traces.py --side 1024 --cells 40 --frames 400

A recording is simulated in memory (the paper's optics, 10 um cells at
-15..15 um, 2e4-1e5 photons, Poisson spikes at 1 Hz through the GCaMP6f-like
kernel, a scattering background of 5 photons per pixel, camera noise per
frame). The cells' footprints are rendered at their true positions (what
``lfmloc traces`` does at the fitted ones) and every frame is demixed by each
solver; the time counts ADU to photons, the right-hand side and the solve,
not the making of the frames. Peak memory (traced) is measured over two
recording lengths to show it does not grow with the number of frames. For
comparison a few frames are localized one by one with ``lfmloc.localize``
(the models built beforehand), whose brightness would be the per-frame
localize trace.

With dask.distributed installed (``pip install 'lfmloc[dask]'``) the recording
is also written to a temporary TIFF and demixed from the file, as ``lfmloc
traces`` does: in this process, and on a ``LocalCluster`` of ``--dask N``
worker processes (one thread each; the demixer scattered once to every worker,
each task reading its own chunk, :func:`lfmloc.traces.chunks.demix_chunk_from_path`).
These two rows count the reading and checking of the frames too, so they are
comparable with each other, not with the in-memory rows; the cluster's start
is not counted (it is printed).

Memory of the traces stage (``--memory-only`` runs just this): the chunk loop of
``lfmloc traces`` (read a chunk of frames, :func:`lfmloc.traces.chunks.demix_chunk`,
append to traces.csv, :class:`lfmloc.traces.dff.RunningDff` and dff.csv as the
window fills, the figure's bins) over ``--memory-frames`` recording lengths,
its peak traced memory (tracemalloc: every numpy and Python allocation of the
stage) beside the same loop done as before this change (the whole traces array
kept, dF/F over it at the end). The second table does the tables and dF/F alone
for ``--wide-cells`` cells of synthetic traces over ``--wide-frames`` lengths,
where the traces array, not the frames, is what grew: the bounded stage holds
at most the baseline's window (30 s, 601 frames) plus two blocks of frames and
the figure's 1000 bins, so it stops growing past about 1000 frames. The third
table is what ``--spikes --nwb`` do after the stage, ``--end-frames`` frames of
each of ``--end-cells`` cells (the tables memory-mapped, the spikes 16 cells
and the NWB series 8 MB of rows at a time).
"""

from __future__ import annotations

import argparse
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).parent)]
from _util import print_table  # noqa: E402

from lfmloc import localize as lz  # noqa: E402
from lfmloc.camera import Camera  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.forward.activity import Activity, recording_frame  # noqa: E402
from lfmloc.forward.simulate import (  # noqa: E402
    Scattering,
    Scene,
    background_image,
    cell_footprints,
    random_scene,
    white_image,
)
from lfmloc.optics import Microscope  # noqa: E402
from lfmloc.traces.demix import Demixer, crop_footprint  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=512, help="sensor side (px)")
    ap.add_argument("--cells", type=int, default=15)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=64, help="frames demixed together")
    ap.add_argument("--localize-frames", type=int, default=3)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument(
        "--dask", type=int, default=2, help="worker processes of the dask rows (0: no dask rows)"
    )
    ap.add_argument(
        "--memory-frames",
        type=int,
        nargs="+",
        default=[100, 2000],
        help="recording lengths of the traces stage's memory table",
    )
    ap.add_argument(
        "--wide-cells",
        type=int,
        default=500,
        help="cells of the tables-and-dF/F memory table (0: none)",
    )
    ap.add_argument(
        "--wide-frames",
        type=int,
        nargs="+",
        default=[100, 2000, 10000],
        help="recording lengths of the tables-and-dF/F memory table",
    )
    ap.add_argument(
        "--end-cells",
        type=int,
        nargs="*",
        default=[20, 200],
        help="cells of the --spikes --nwb memory table (none: no table)",
    )
    ap.add_argument(
        "--end-frames", type=int, default=5000, help="frames of the --spikes --nwb memory table"
    )
    ap.add_argument(
        "--memory-only", action="store_true", help="only the memory tables of the traces stage"
    )
    a = ap.parse_args()

    scope = Microscope.preset("song2020")
    shape = (a.side, a.side)
    sized = scope.replace(sensor_shape_px=shape)
    grid = LensletGrid.from_optics(sized, rotation_deg=0.7, offset_px=(0.31, -0.17))
    rng = np.random.default_rng(a.seed)
    scene = random_scene(sized, rng, a.cells, depth_range_um=(-15.0, 15.0))
    act = Activity(spike_rate_hz=1.0)
    truth = act.traces(scene.brightness, act.dff(act.spike_times(a.cells, a.frames, rng), a.frames))
    t = time.perf_counter()
    scat = Scattering(slab_um=(-35.0, 35.0))
    sim_fp = cell_footprints(sized, scene, grid=grid, scattering=scat)
    bg = background_image(sized, scat, rng, grid=grid)
    t_sim = time.perf_counter() - t
    cam = Camera()

    def frame(f: int) -> np.ndarray:
        return cam.record(recording_frame(sim_fp, bg, truth[f % a.frames]), rng)

    # the demixer from the true positions (ballistic model footprints, as lfmloc traces)
    t = time.perf_counter()
    unit = Scene(scene.x_um, scene.y_um, scene.z_um, scene.radius_um, np.ones(a.cells))
    fps = [crop_footprint(img) for img in cell_footprints(sized, unit, grid=grid)]
    mean = np.mean([recording_frame(sim_fp, bg, truth[f]) for f in range(0, a.frames, 10)], 0)
    white = white_image(sized, grid, None, sensor_shape_px=shape, vignetting=0.0)
    dm = Demixer(fps, white, 1.0 / (mean + 2.56), 4 * float(np.mean(grid.pitch_px)))
    t_setup = time.perf_counter() - t
    box_px = np.mean([f.data.size for f in fps])
    print(
        f"{a.side} x {a.side} px, {a.cells} cells, {a.frames} frames; simulation {t_sim:.1f} s, "
        f"footprints and Gram matrix {t_setup:.1f} s ({dm.n_background} background "
        f"components, mean footprint box {box_px:.0f} px)"
    )
    _stage_memory(a, dm, cam, frame)
    if a.memory_only:
        return

    def run(solver: str, n_frames: int) -> tuple[float, np.ndarray]:
        out = np.zeros((n_frames, a.cells))  # traces: n_frames x cells, the only growth
        spent = 0.0
        for s in range(0, n_frames, a.chunk):
            idx = range(s, min(s + a.chunk, n_frames))
            raw = [frame(f) for f in idx]
            t0 = time.perf_counter()
            x = dm.solve(np.stack([cam.to_photons(r) for r in raw]), solver)
            spent += time.perf_counter() - t0
            out[list(idx)] = x[:, : a.cells]
        return spent, out

    rows = []
    for solver in ("nnls", "fista"):
        spent, out = run(solver, a.frames)
        r = [
            np.corrcoef(out[:, i], truth[:, i])[0, 1]
            for i in range(a.cells)
            if truth[:, i].std() > 0
        ]
        peaks = []
        for n in (a.frames // 2, 2 * a.frames):
            tracemalloc.start()
            run(solver, n)
            peaks.append(tracemalloc.get_traced_memory()[1] / 1e6)
            tracemalloc.stop()
        rows.append(
            [
                f"demix ({solver})",
                f"{a.frames / spent:.0f}",
                f"{1e3 * spent / a.frames:.2f}",
                f"{peaks[0]:.0f} / {peaks[1]:.0f}",
                f"{np.median(r):.3f} (min {np.min(r):.3f})",
            ]
        )

    if a.dask > 0:
        rows += _from_file(a, dm, cam, frame, truth)

    settings = lz.Settings(depth_min_um=-20.0, depth_max_um=20.0)
    models = lz.prepare(sized, settings)
    times = []
    tracemalloc.start()
    for f in range(a.localize_frames):
        raw = frame(f)
        t0 = time.perf_counter()
        lz.localize(raw, models, grid, cam)
        times.append(time.perf_counter() - t0)
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    med = float(np.median(times))
    rows.append(["per-frame localize", f"{1 / med:.2f}", f"{1e3 * med:.0f}", f"{peak:.0f}", "-"])
    print_table(
        rows,
        [
            "method",
            "frames/s",
            "ms/frame",
            f"peak MB ({a.frames // 2} / {2 * a.frames} frames)",
            "trace correlation with truth (median)",
        ],
    )
    print(f"demixing is {med * float(rows[0][1]):.0f}x cheaper per frame than localize (nnls)")


def _stage(n_frames: int, n_cells: int, chunks, out: Path, bounded: bool) -> float:
    """The chunk loop of ``lfmloc traces`` on ``chunks`` (an iterable of (start, traces)),
    writing traces.csv and dff.csv into ``out``; bounded (now) or whole-array (before).
    Returns the peak traced memory (MB) of the loop."""
    from lfmloc import io as lio
    from lfmloc.traces.dff import RunningDff, dff
    from lfmloc.traces.outputs import Binned, write_ready_dff
    from lfmloc.traces.table import trace_rows

    cols = ["frame"] + [f"cell_{i}" for i in range(n_cells)]
    tracemalloc.start()
    with lio.TableWriter(out / "traces.csv", cols, overwrite=True) as table:
        if bounded:
            running, binned = RunningDff(n_frames, n_cells, 20.0), Binned(n_frames, n_cells)
            with lio.TableWriter(out / "dff.csv", cols, overwrite=True) as dtable:
                for start, tr in chunks:
                    w = lio.as_written(tr)
                    table.append(trace_rows(start, w))
                    binned.add_traces(w)
                    running.push(w)
                    write_ready_dff(running, dtable, binned)
                running.finish()
                write_ready_dff(running, dtable, binned)
        else:  # before: the whole array, dF/F at the end
            whole = np.full((n_frames, n_cells), np.nan)
            for start, tr in chunks:
                whole[start : start + len(tr)] = lio.as_written(tr)
                table.append(trace_rows(start, whole[start : start + len(tr)]))
            lio.write_table(out / "dff.csv", trace_rows(0, dff(whole, 20.0)), overwrite=True)
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return peak


def _stage_memory(a, dm, cam, frame) -> None:
    """The memory tables of the traces stage (see the module's doc)."""
    import tempfile

    from lfmloc.traces.chunks import demix_chunk

    def demixed(n):
        for s in range(0, n, a.chunk):
            r = demix_chunk([frame(f) for f in range(s, min(s + a.chunk, n))], s, dm, cam)
            yield r.start, r.traces

    rng = np.random.default_rng(0)

    def synthetic(n, m):
        for s in range(0, n, a.chunk):
            k = min(a.chunk, n - s)
            tr = rng.gamma(2.0, 500.0, (k, m))
            tr[rng.random(k) < 0.01] = np.nan  # a failed frame now and then
            yield s, tr

    lengths = a.memory_frames
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        rows = []
        for bounded in (True, False):
            peaks = [_stage(n, a.cells, demixed(n), out, bounded) for n in lengths]
            rows.append(
                [
                    "bounded (RunningDff, now)" if bounded else "whole array (before)",
                    *[f"{p:.1f}" for p in peaks],
                ]
            )
        print(
            f"traces stage, {a.side} x {a.side} px, {a.cells} cells, chunks of {a.chunk} "
            "frames (read, demix, traces.csv, dF/F, dff.csv):"
        )
        print_table(rows, ["traces stage", *[f"peak MB, {n} frames" for n in lengths]])
        if a.wide_cells > 0:
            rows, lengths = [], a.wide_frames
            for bounded in (True, False):
                peaks = [
                    _stage(n, a.wide_cells, synthetic(n, a.wide_cells), out, bounded)
                    for n in lengths
                ]
                rows.append(
                    [
                        "bounded (RunningDff, now)" if bounded else "whole array (before)",
                        *[f"{p:.1f}" for p in peaks],
                    ]
                )
            print(
                f"tables and dF/F alone, {a.wide_cells} cells of synthetic traces, 30 s "
                "window at 20 Hz:"
            )
            print_table(rows, ["tables and dF/F", *[f"peak MB, {n} frames" for n in lengths]])
        if a.end_cells:
            _end_memory(a, synthetic, out)


def _end_memory(a, synthetic, out: Path) -> None:
    """Peak traced memory of what ``--spikes --nwb`` do after the traces stage (the tables
    memory-mapped, the spikes 16 cells at a time, the NWB series a block of rows at a
    time) for ``--end-frames`` frames and each of ``--end-cells``, beside the size of the
    three tables (traces, dF/F, spikes) held whole, as before."""
    from lfmloc.localize import Settings
    from lfmloc.traces.outputs import whole_table_outputs
    from lfmloc.traces.run import TracesSettings

    try:
        import pynwb  # noqa: F401 - imported before the tracing
    except ImportError:
        print("(no --spikes --nwb rows: pip install 'lfmloc[nwb]')")
        return
    n = a.end_frames
    rows = []
    for m in a.end_cells:
        cells = {
            "id": np.arange(m),
            "x_um": np.linspace(-50, 50, m),
            "y_um": np.zeros(m),
            "z_um": np.zeros(m),
            "model_radius_um": np.full(m, 5.0),
        }
        cols = ["frame"] + [f"cell_{i}" for i in range(m)]
        _stage(n, m, synthetic(n, m), out, True)  # traces.csv and dff.csv to start from
        names = {k: out / k for k in ("traces.csv", "dff.csv", "spikes.csv")}
        settings = TracesSettings(localize=Settings(), spikes=0.4, frame_rate_hz=20.0)
        tracemalloc.start()
        t0 = time.perf_counter()
        whole_table_outputs(
            settings, names, cols, n, out, {}, cells, out / "t.nwb", "synthetic", True
        )
        spent = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
        rows.append([f"{m}", f"{peak:.1f}", f"{3 * 8 * n * m / 1e6:.1f}", f"{spent:.0f}"])
    print(f"--spikes --nwb after the traces stage, {n} frames of synthetic traces:")
    print_table(rows, ["cells", "peak MB (now)", "the three tables (MB)", "s (traced)"])


def _from_file(a, dm, cam, frame, truth) -> list[list[str]]:
    """Rows "from file, serial" and "from file, dask local:N": the recording as a TIFF,
    demixed chunk by chunk by the function ``lfmloc traces`` uses in both cases."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        print("(no dask rows: pip install 'lfmloc[dask]')")
        return []
    import tempfile

    from lfmloc import io as lio
    from lfmloc.traces.chunks import chunk_starts, demix_chunk_from_path, in_order

    def corr(out):
        r = [
            np.corrcoef(out[:, i], truth[:, i])[0, 1]
            for i in range(a.cells)
            if truth[:, i].std() > 0
        ]
        return f"{np.median(r):.3f} (min {np.min(r):.3f})"

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "raw.tif")
        shape = dm.shape
        lio.write_stack(path, (frame(f) for f in range(a.frames)), a.frames, shape, np.uint16)
        spans = chunk_starts(0, a.frames, a.chunk)
        t0 = time.perf_counter()
        res = [demix_chunk_from_path(path, s, e, dm, cam, "nnls") for s, e in spans]
        spent = time.perf_counter() - t0
        serial = np.concatenate([r.traces for r in res])
        rows.append(
            [
                "from file, serial (nnls)",
                f"{a.frames / spent:.0f}",
                f"{1e3 * spent / a.frames:.2f}",
                "-",
                corr(serial),
            ]
        )
        t0 = time.perf_counter()
        cluster = LocalCluster(
            n_workers=a.dask, threads_per_worker=1, processes=True, dashboard_address=None
        )
        with cluster, Client(cluster) as client:
            started = time.perf_counter() - t0
            t0 = time.perf_counter()
            dmf = client.scatter(dm, broadcast=True, hash=False)
            futs = [
                client.submit(demix_chunk_from_path, path, s, e, dmf, cam, "nnls", pure=False)
                for s, e in spans
            ]
            from distributed import as_completed

            got = list(in_order((f.result() for f in as_completed(futs)), 0))
            spent = time.perf_counter() - t0
        out = np.concatenate([r.traces for r in got])
        same = np.allclose(out, serial, rtol=1e-12, atol=0, equal_nan=True)
        rows.append(
            [
                f"from file, dask local:{a.dask} (nnls)",
                f"{a.frames / spent:.0f}",
                f"{1e3 * spent / a.frames:.2f}",
                "-",
                corr(out),
            ]
        )
        print(
            f"dask local:{a.dask}: cluster started in {started:.1f} s; traces "
            f"{'identical to' if same else 'DIFFERENT from'} the serial ones"
        )
    return rows


if __name__ == "__main__":
    main()
