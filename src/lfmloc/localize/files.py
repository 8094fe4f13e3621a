"""A localization run that writes its files: the cells of a raw frame, or of every frame of a
stack, into ``cells.csv`` with its sidecar ``cells.json`` (and, on request, a report).

Rows are written as frames finish (one row per cell, with a ``frame`` column for a stack),
and the sidecar says how far the run got, so an interrupted run keeps what it did and the
same call with ``resume=True`` continues it from the first frame not done; a frame that
cannot be read or localized is recorded in the sidecar, named in a warning, and skipped.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .. import __version__
from .. import io as lio
from ..errors import InputError, LfmlocError
from ..optics import Microscope

#: Significant fits on the depth range's edge that make a run warn: at least this many
#: and this fraction of the cells reported (a few are fits that wandered off a crowded spot).
EDGE_WARN_MIN = 3
EDGE_WARN_REL = 0.05

#: The sidecar is rewritten after a frame when this long (s) has passed since it last was
#: (and at the end, and on an interruption): it says how far the run got without slowing
#: small frames.
SIDECAR_INTERVAL_S = 1.0

#: The sidecar's entries that a resumed run must share with the run it continues.
RUN_IDENTITY = (
    "raw",
    "frames",
    "grid_source",
    "grid",
    "optics",
    "camera",
    "camera_source",
    "settings",
    "columns",
    "dictionary_file",
)
_PATHS = ("raw", "grid_source", "dictionary_file")


@dataclass(frozen=True)
class LocalizeRunResult:
    """What :func:`localize_to_files` did.

    Attributes
    ----------
    frames : int
        Frames of the data.
    cells : int
        Rows of ``cells.csv`` (cells over all frames done, those of an earlier run included).
    failed_frames : list of dict
        ``{"frame": index, "error": message}`` of each frame skipped.
    correlation : dict or None
        The first frame localized here: its reported cells' model's correlation with the
        frame (``"cells"``, ``"cells_and_background"``); None without one.
    files : tuple of Path
        The files written: ``cells.csv``, ``cells.json``, then the report's.
    elapsed_s : float
        Seconds from the models on (0 when nothing was left to resume).
    models_s : float
        Seconds of those spent building the models.
    sidecar : dict
        The sidecar as written.
    """

    frames: int
    cells: int
    failed_frames: list
    correlation: dict | None
    files: tuple
    elapsed_s: float
    models_s: float
    sidecar: dict


def _same_path(a, b) -> bool:
    if a == b:
        return True
    try:
        return a is not None and b is not None and os.path.samefile(a, b)
    except OSError:
        return False


def identity_differences(previous: dict, current: dict) -> list[str]:
    """The :data:`RUN_IDENTITY` entries (and settings, by name) in which two sidecars
    differ, e.g. ``["settings.lam_sigma (10 before, 12 now)", "grid"]``."""

    def norm(v):
        return json.loads(lio.dumps(v))

    out = []
    for key in RUN_IDENTITY:
        a, b = previous.get(key), norm(current.get(key))
        if key in _PATHS:
            if not _same_path(a, b):
                out.append(f"{key} ({a} before, {b} now)")
        elif key == "settings" and isinstance(a, dict) and isinstance(b, dict):
            for name in sorted(set(a) | set(b)):
                if a.get(name) != b.get(name):
                    out.append(f"settings.{name} ({a.get(name)} before, {b.get(name)} now)")
        elif a != b:
            out.append(key if isinstance(b, dict | list) else f"{key} ({a} before, {b} now)")
    return out


def _previous_run(side: Path, out: Path) -> dict:
    """The sidecar of the run a resumed run continues (one-line refusals when there is none)."""
    if not side.is_file() or not out.is_file():
        raise InputError(
            f"--resume: no {out} and {side} of an earlier run to continue; run without --resume"
        )
    previous = lio.read_json(side)
    if previous.get("command") != "localize" or "next_frame" not in previous:
        raise InputError(
            f"--resume: {side} does not record how far a run of lfmloc localize got; "
            "run again without --resume (--force)"
        )
    return previous


class _FramesFrom:
    """The frames of a source from ``start`` on (``len`` and ``[i]``), for a resumed run."""

    def __init__(self, frames, start: int):
        self.frames, self.start = frames, start

    def __len__(self) -> int:
        return len(self.frames) - self.start

    def __getitem__(self, i: int):
        return self.frames[self.start + i]


def _report_names(directory: Path, names: tuple[str, ...]) -> list[Path]:
    if directory.exists() and not directory.is_dir():
        raise LfmlocError(f"--report {directory} is a file; give a directory for the figures")
    return [directory / n for n in names]


def _camera_lines(camera, source: dict, log, warn) -> None:
    from ..data import CameraChoice

    for line in CameraChoice(camera, source).lines():
        if line.startswith("warning: "):
            warn(line[len("warning: ") :])
        else:
            log(line)


def _columns(n_frames: int, settings, split: bool) -> list[str]:
    return (
        (["frame"] if n_frames > 1 else [])
        + ["x_um", "y_um", "z_um", "brightness", "score"]
        + (
            ["x_sig_um", "y_sig_um", "z_sig_um", "brightness_sig", "explained", "model_radius_um"]
            if settings.refine
            else []
        )
        + (["radius_sig_um"] if settings.refine and settings.fits_radius else [])
        + (["split_x_um", "split_y_um", "split_z_um"] if split else [])
    )


def localize_to_files(
    raw: str | Path,
    out: str | Path,
    *,
    optics: Microscope,
    settings,
    white: str | Path | None = None,
    grid: str | Path | None = None,
    camera=None,
    fixed_optics: bool = False,
    dictionary: str | Path | None = None,
    dictionary_depths: bool = True,
    report: str | Path | None = None,
    split_aperture: bool = False,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    inputs: Iterable[str | Path | None] = (),
    log: Callable[[str], None] = print,
    warn: Callable[[str], None] | None = None,
    on_ready: Callable[[object], None] | None = None,
) -> LocalizeRunResult:
    """Localize the cells of a raw frame (or of every frame of a stack) into ``out``
    (``cells.csv``) and its sidecar (``cells.json`` beside it).

    Everything is checked before the work starts: the outputs (refused when they exist,
    unless ``overwrite`` or ``resume``, and always when one is an input), the data against
    the grid, depths and camera, a single frame before the models, and a resumed run
    against the sidecar it continues.

    Parameters
    ----------
    raw : path
        A raw light-field frame or stack (what :class:`lfmloc.io.FrameSource` reads).
    out : path
        The ``*.csv`` table of cells to write; the sidecar is the same name with ``.json``.
    optics : Microscope
        The instrument as given (a white image refines it unless ``fixed_optics``).
    settings : lfmloc.localize.Settings
    white, grid : path, optional
        A white image to calibrate the lenslet grid from, or a grid.json: one of the two.
    camera : CameraChoice or dict, optional
        The camera, or :func:`lfmloc.data.camera_from`'s keyword arguments (default: the
        simulator's camera, assumed and said so).
    fixed_optics : bool
        With ``white``: keep ``optics`` as given.
    dictionary : path, optional
        A dictionary file (from ``lfmloc dictionary``): its atoms, kind and radius are used.
    dictionary_depths : bool
        With ``dictionary``: its depth grid replaces the settings' (default True).
    report : path, optional
        A directory for the first frame's figures, ``model.tif`` and ``residual.tif``
        (photons per pixel); implies ``split_aperture``.
    split_aperture : bool
        Also fit every cell from each half of the aperture (``split_*_um`` columns, um).
    resume : bool
        Continue the interrupted run of a stack recorded in ``out``'s sidecar.
    overwrite : bool
        Replace existing outputs.
    progress : bool
        Progress bars.
    inputs : iterable of paths
        The files the run reads (optics file, dark frame, ...) beyond ``raw``, ``white``,
        ``grid`` and ``dictionary``: none of the outputs may be one.
    log, warn : callable
        Receive the run's report lines, and its warnings (without ``warning:``).
    on_ready : callable, optional
        Called with the opened data (:class:`lfmloc.data.OpenedData`) once it is checked,
        before any line is logged.

    Returns
    -------
    LocalizeRunResult
    """
    from ..data import open_data
    from ..figures import REPORT_FIGURES, report_figures
    from . import localize_stack, prepare  # the package's names, as a caller may replace them

    warn = warn or (lambda line: None)
    report_files = REPORT_FIGURES + ("model.tif", "residual.tif")
    dic = None
    if dictionary:
        from .dictionary import Dictionary

        dic = Dictionary.load(dictionary)
        if dictionary_depths:  # the dictionary's own grid
            d = dic.depths_um
            settings = replace(
                settings,
                depth_min_um=float(d[0]),
                depth_max_um=float(d[-1]),
                depth_step_um=dic.depth_step_um or 1.0,
            )
        settings = replace(settings, kind=dic.kind, radius_um=dic.radius_um or settings.radius_um)
    # everything is checked before the work starts
    out = Path(out)
    side = out.with_suffix(".json")
    outputs = [out, side]
    if report:
        outputs += _report_names(Path(report), report_files)
    if resume and overwrite:
        raise LfmlocError(
            "--resume continues the run in --out and --force starts it again: give one"
        )
    if resume and report:
        raise LfmlocError(
            "--resume with --report: the report draws the first frame, localized by the earlier "
            "run; resume without --report"
        )
    read = [str(q) for q in (raw, white, grid, *inputs, dictionary) if q not in (None, "")]
    lio.check_outputs(outputs, overwrite or resume, inputs=read)
    if out.suffix.lower() != ".csv":
        raise LfmlocError(f"--out {out}: cells are written as CSV; name the file *.csv")
    previous = _previous_run(side, out) if resume else None
    data = open_data(
        raw, optics, settings, grid=grid, white=white, camera=camera, fixed_optics=fixed_optics
    )
    frames, sized, lgrid, cam = data.frames, data.optics, data.grid, data.camera
    camera_source = data.camera_source
    shape = tuple(frames.info.shape)
    mismatch: list[str] = []
    if len(frames) == 1:  # a frame that cannot be localized is refused before the models
        from .pipeline import check_before_models

        assumed = "offset_adu" in camera_source["assumed"]
        found = check_before_models(frames[0], sized, lgrid, cam, offset_hints=assumed)
        mismatch = found.warnings
        if assumed:
            camera_source["frame_darkest_0.1%_adu"] = found.darkest_adu
            if found.gaps_median_adu is not None:
                camera_source["gaps_median_adu"] = found.gaps_median_adu
    if on_ready is not None:
        on_ready(data)
    if data.effective is not None:
        log(data.effective.summary)
    for line in mismatch:
        warn(line)
    _camera_lines(cam, camera_source, log, warn)
    if "frame_darkest_0.1%_adu" in camera_source:
        gaps = camera_source.get("gaps_median_adu")
        warn(
            f"the frame's darkest 0.1 % of pixels read {camera_source['frame_darkest_0.1%_adu']:g}"
            " ADU"
            + (
                f" and the gaps between its micro-images {gaps:g} ADU (stray light makes "
                "that an upper bound on the offset)"
                if gaps is not None
                else ""
            )
            + f", against the assumed offset of {cam.offset_adu:g} ADU"
        )
    n_frames = len(frames)
    split = bool(split_aperture or report) and settings.refine
    cols = _columns(n_frames, settings, split)
    dictionary_file = None if dictionary is None else str(dictionary)
    sidecar = {
        "lfmloc_version": __version__,
        "command": "localize",
        "raw": str(raw),
        "frames": n_frames,
        "complete": False,
        "frames_done": 0,
        "next_frame": 0,
        "rows": 0,
        "failed_frames": [],
        **data.record(),
        "settings": settings.to_dict(),
        "columns": cols,
        "dictionary_file": dictionary_file,
    }
    start = 0
    if previous is not None:  # the same run, continued: checked before the models
        if n_frames == 1:
            raise LfmlocError(f"--resume: {raw} holds one frame; run it without --resume")
        differ = identity_differences(previous, sidecar)
        if differ:
            raise LfmlocError(
                f"--resume: {side} was written for other data or settings: "
                + "; ".join(differ[:4])
                + ("; ..." if len(differ) > 4 else "")
                + "; give the same command, or start again with --force"
            )
        if previous.get("complete"):
            log(f"nothing to resume: {side} records all {n_frames} frames as done")
            return LocalizeRunResult(
                frames=n_frames,
                cells=int(previous["rows"]),
                failed_frames=list(previous["failed_frames"]),
                correlation=None,
                files=(),
                elapsed_s=0.0,
                models_s=0.0,
                sidecar=previous,
            )
        start = int(previous["next_frame"])
        lio.TableWriter.resume(out, cols, int(previous["rows"]), sink=lambda rows: None)[0].close()
        sidecar.update(
            frames_done=int(previous["frames_done"]),
            next_frame=start,
            rows=int(previous["rows"]),
            failed_frames=[f for f in previous["failed_frames"] if f["frame"] < start],
            resumed_at_frame=start,
        )
    t0 = time.perf_counter()
    models = prepare(sized, settings, progress=progress, dictionary=dic, log=log)
    t_models = time.perf_counter() - t0
    sidecar.update(
        dictionary={**models.summary(), "file": dictionary_file}, dictionary_s=round(t_models, 3)
    )
    lio.write_json(side, sidecar, overwrite=True)
    first, first_index = None, -1
    timings = []
    correlations: list[dict] = []
    n_cells = sidecar["rows"]
    results = localize_stack(
        _FramesFrom(frames, start) if start else frames,
        models,
        lgrid,
        cam,
        progress=progress,
        keep_first=bool(report),
        split=split,
        skip_failed=n_frames > 1,
    )
    if start:
        table = lio.TableWriter.resume(out, cols, sidecar["rows"], sink=lambda rows: None)[0]
    else:
        table = lio.TableWriter(out, cols, overwrite=True)
    last_write = time.perf_counter()
    with table:
        try:
            for r in results:
                f, res = r.index + start, r.localization
                sidecar["next_frame"] = f + 1
                if res is None:
                    sidecar["failed_frames"].append({"frame": f, "error": r.error})
                    warn(f"frame {f} skipped: {r.error}")
                    continue
                if first is None:
                    first, first_index = res, f
                timings.append({k: round(v, 3) for k, v in res.timings_s.items()})
                if res.correlation:
                    correlations.append({"frame": f, **res.correlation})
                rows = res.table()
                if n_frames > 1:
                    rows = {"frame": [f] * len(res), **rows}
                table.append(rows)
                n_cells += len(res)
                sidecar["frames_done"] += 1
                sidecar["rows"] = table.rows
                if time.perf_counter() - last_write >= SIDECAR_INTERVAL_S:
                    lio.write_json(side, sidecar, overwrite=True)  # the rows are on disk
                    last_write = time.perf_counter()
        except KeyboardInterrupt:  # what is done is recorded for a resumed run
            sidecar["rows"] = table.rows
            lio.write_json(side, sidecar, overwrite=True)
            raise
        except InputError:  # a refused frame (of one) leaves nothing behind
            table.close()
            out.unlink(missing_ok=True)
            side.unlink(missing_ok=True)
            raise
    elapsed = time.perf_counter() - t0
    sidecar.update(
        complete=True,
        solver=first.csc_info if first is not None else {},
        elapsed_s=round(elapsed, 3),
        timings_s=timings,
        model_correlation=correlations,
    )
    if first is not None and first.split_x_um is not None and len(first):
        e = np.column_stack([first.split_x_um, first.split_y_um, first.split_z_um])
        # the fit's own sigmas: the halves share the instrument's depth error
        sig = np.column_stack([first.x_sig_um, first.y_sig_um, first.z_sig_fit_um])
        sidecar["split_aperture"] = {
            "frame": first_index,
            "rms_um": np.sqrt(np.mean(e**2, axis=0)).round(4).tolist(),
            "median_sigma_um": np.median(sig, axis=0).round(4).tolist(),
            "normalised_rms": np.sqrt(np.mean(first.split_normalised**2, axis=0)).round(3).tolist(),
        }
    lio.write_json(side, sidecar, overwrite=True)
    failed = len(sidecar["failed_frames"])
    log(
        f"{n_cells} cells in {n_frames - failed} frame{'s' if n_frames - failed != 1 else ''}"
        + (f" ({failed} skipped, listed in {side})" if failed else "")
        + f" ({elapsed:.1f} s, of which {t_models:.1f} s models); wrote {out} and {side}"
    )
    if correlations:
        cc = correlations[0]
        where = " (first frame)" if n_frames > 1 else ""
        if np.isfinite(cc["cells"]):
            log(
                f"the reported cells' model correlates {cc['cells']:.3f} with the frame "
                f"({cc['cells_and_background']:.3f} with a smooth background){where}"
            )
        else:
            log(
                f"no cells to model{where}: a smooth background alone correlates "
                f"{cc['cells_and_background']:.3f} with the frame"
            )
    edge = first.csc_info.get("at_depth_edge", 0) if first is not None else 0
    if edge >= max(EDGE_WARN_MIN, EDGE_WARN_REL * len(first)):
        from ..forward import max_depth_um

        warn(
            f"{edge} significant fits{' of the first frame' if n_frames > 1 else ''} ended on "
            f"the edge of the depth range ({settings.depth_min_um:g} or "
            f"{settings.depth_max_um:g} um) and are not reported: sources lie beyond it; give "
            f"a wider --depths-um (the model of these optics covers |z| <= "
            f"{max_depth_um(sized):.0f} um)"
        )
    if "split_aperture" in sidecar:
        sa = sidecar["split_aperture"]
        log(
            "split-aperture error estimate (rms of half the disagreement between the two halves "
            f"of the aperture): x {sa['rms_um'][0]:.3f}, y {sa['rms_um'][1]:.3f}, "
            f"z {sa['rms_um'][2]:.3f} um; the fit's median sigma x {sa['median_sigma_um'][0]:.3f}"
            f", y {sa['median_sigma_um'][1]:.3f}, z {sa['median_sigma_um'][2]:.3f} um; the "
            "halves disagree by {:.2f} / {:.2f} / {:.2f} of their expected spread (1 when the "
            "model fits)".format(*sa["normalised_rms"])
        )
    written = [out, side]
    if report and first is not None:
        for p in report_figures(first, Path(report), overwrite=True):
            log(f"wrote {p}")
            written.append(Path(p))
        if first.frame_model is not None:
            from ..decode.lightfield import to_sensor

            fm = first.frame_model
            lf = first.lightfield
            for name, img in (("model.tif", fm.model), ("residual.tif", fm.residual)):
                p = Path(report) / name
                lio.write_tiff(p, to_sensor(img, lf, shape), optics.pixel_size_um, overwrite=True)
                log(f"wrote {p} (photons per pixel)")
                written.append(p)
    return LocalizeRunResult(
        frames=n_frames,
        cells=n_cells,
        failed_frames=list(sidecar["failed_frames"]),
        correlation=correlations[0] if correlations else None,
        files=tuple(written),
        elapsed_s=elapsed,
        models_s=t_models,
        sidecar=sidecar,
    )
