"""Resuming an interrupted :func:`lfmloc.traces.extract_traces` run (``--resume``): the
earlier run's traces.json read and compared with this one's recording and settings, its
cells and mean read back, and its tables cut to the rows it recorded and reopened for
appending (the rows kept replayed into the dF/F baseline's window and the figure's bins).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import io as lio
from ..errors import InputError, LfmlocError
from ..optics import Microscope
from .outputs import Binned, write_ready_dff

__all__ = [
    "DERIVED_SETTINGS",
    "plain",
    "differences",
    "previous_run",
    "check_same_run",
    "resumed_cells",
    "resume_tables",
]

#: Settings in traces.json that follow from the data, not from the run's settings (not
#: compared on resuming).
DERIVED_SETTINGS = ("summary_frames", "background_components")


def plain(obj):
    """``obj`` as traces.json holds it (JSON types; NaN as None)."""
    return json.loads(lio.dumps(obj))


def differences(was, now, where: str = "") -> list[str]:
    if isinstance(was, dict) and isinstance(now, dict):
        out = []
        for k in list(was) + [k for k in now if k not in was]:
            out += differences(was.get(k), now.get(k), f"{where}.{k}" if where else k)
        return out
    return [] if was == now else [f"{where} {json.dumps(was)} then, {json.dumps(now)} now"]


def previous_run(out: Path, names: dict[str, Path]) -> dict:
    """The sidecar of the interrupted run in ``out``, or a one-line refusal."""
    side = names["traces.json"]
    if not side.exists():
        raise LfmlocError(
            f"--resume: nothing to resume in {out} (no traces.json); run without --resume"
        )
    try:
        prev = lio.read_json(side)
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    if not isinstance(prev, dict) or prev.get("command") != "traces" or "settings" not in prev:
        raise LfmlocError(
            f"--resume: {side} is not the sidecar of an lfmloc traces run; run without --resume"
        )
    if prev.get("complete"):
        raise LfmlocError(
            f"--resume: the run in {out} is complete ({prev.get('frames')} "
            "frames); nothing to resume (--force runs it again)"
        )
    if "frames_done" not in prev:
        raise LfmlocError(
            f"--resume: {side} does not record the frames done; run again with --force"
        )
    return prev


def check_same_run(
    prev: dict, stack: str, n_frames: int, now_settings: dict, now_data: dict, side: Path
) -> None:
    was_path = prev.get("stack_path") or str(Path(prev.get("stack", "")).resolve())
    if was_path != str(Path(stack).resolve()):
        raise LfmlocError(
            f"--resume: the run in {side.parent} was of {prev.get('stack')}, not "
            f"{stack}; give the same recording or another --out"
        )
    if prev.get("frames") != n_frames:
        raise LfmlocError(
            f"--resume: {stack} holds {n_frames} frames now, "
            f"{prev.get('frames')} when the run in {side.parent} started; the "
            "recording changed: run again with --force"
        )
    was = {
        "settings": {k: v for k, v in prev["settings"].items() if k not in DERIVED_SETTINGS},
        **{k: prev.get(k) for k in ("grid", "optics", "camera")},
    }
    try:  # optics recorded before a field existed take its default, as their TOML would
        was["optics"] = Microscope.from_dict(was["optics"]).to_dict()
    except (LfmlocError, TypeError, KeyError):
        pass  # compared as recorded
    diff = differences(
        was,
        plain({"settings": now_settings, **{k: now_data[k] for k in ("grid", "optics", "camera")}}),
    )
    if diff:
        more = f" (and {len(diff) - 2} more)" if len(diff) > 2 else ""
        raise LfmlocError(
            f"--resume: the run in {side.parent} had other settings: "
            f"{'; '.join(diff[:2])}{more}; resume with the same command, or run "
            "again with --force"
        )


def resumed_cells(names: dict[str, Path], n_cells: int, shape) -> tuple[dict, np.ndarray]:
    need = ("id", "x_um", "y_um", "z_um", "model_radius_um")
    try:
        cells = lio.read_table(names["cells.csv"], required=need)
        mean, _ = lio.read_image(names["mean.tif"])
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    if len(cells["id"]) != n_cells or not np.array_equal(cells["id"], np.arange(n_cells)):
        raise LfmlocError(
            f"--resume: {names['cells.csv']} does not hold the {n_cells} cells "
            "traces.json records; run again with --force"
        )
    if mean.shape != tuple(shape):
        raise LfmlocError(
            f"--resume: {names['mean.tif']} is {mean.shape[0]} x {mean.shape[1]} "
            f"px, not the recording's {shape[0]} x {shape[1]}; run again with "
            "--force"
        )
    return cells, mean


def resume_tables(
    names: dict[str, Path], cols: list[str], first: int, dff_first: int, running, binned: Binned
):
    """Resuming: traces.csv and dff.csv cut to the rows the run recorded, opened for
    appending; the kept dF/F rows and trace rows read back a block at a time (for the
    figure's bins, and to refill the baseline's window: the trace rows are pushed into
    ``running``, which computes nothing before ``dff_first`` and writes the dF/F of the
    frames from there on that the interrupted run had not written)."""
    dff_path = names["dff.csv"]
    try:
        if dff_first > 0 or dff_path.exists():
            dtable, _ = lio.TableWriter.resume(
                dff_path, cols, dff_first, sink=lambda b: binned.add_dff(b[:, 1:])
            )
        else:
            dtable = lio.TableWriter(dff_path, cols, overwrite=True)
    except InputError as exc:
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    done = [0]

    def replay(block: np.ndarray) -> None:
        if not np.array_equal(block[:, 0], np.arange(done[0], done[0] + len(block))):
            raise InputError(f"{names['traces.csv']} does not hold frames 0..{first - 1} in order")
        done[0] += len(block)
        binned.add_traces(block[:, 1:])
        running.push(block[:, 1:])
        write_ready_dff(running, dtable, binned)

    try:
        table, _ = lio.TableWriter.resume(names["traces.csv"], cols, first, sink=replay)
    except InputError as exc:
        dtable.close()
        raise LfmlocError(f"--resume: {exc}; run again with --force") from None
    return table, dtable
