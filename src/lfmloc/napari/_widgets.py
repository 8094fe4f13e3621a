"""The dock widgets: Calibrate, Localize and Traces (magicgui forms; the work is the
library's).

Both take the viewer (napari passes it as ``napari_viewer``) and list its
layers in their drop-downs. Calibrate adds the lattice it finds as
``lattice (px)``, whose metadata carries the grid; Localize reads the grid
from such a layer and runs in a thread (progress bar, Stop) so the viewer
stays responsive, then adds ``cells (um)``, ``central view (um)`` and the
``views mosaic``. Traces plots the traces of the cells selected in a cells
layer opened with its ``traces.csv``.
"""

from __future__ import annotations

import numpy as np
from magicgui.widgets import (
    CheckBox,
    ComboBox,
    Container,
    FileEdit,
    FloatSpinBox,
    Label,
    ProgressBar,
    PushButton,
)

from ..optics import PRESETS
from . import _run
from ._layers import META, LayerData, cells_layer, central_view_layer, lattice_layer, mosaic_layer

__all__ = ["CalibrateWidget", "LocalizeWidget", "TracesWidget"]


def _layers_of(
    viewer, layer_type: str, kind: str | None = None, traces: bool = False
) -> list[tuple[str, object]]:
    """``(name, layer)`` choices: the viewer's layers of a type (and lfmloc ``kind``, or
    carrying traces)."""
    out = []
    for layer in viewer.layers:
        if type(layer).__name__.lower() != layer_type:
            continue
        meta = layer.metadata.get(META, {})
        if kind is not None and meta.get("kind") != kind:
            continue
        if traces and "traces" not in meta:
            continue
        out.append((layer.name, layer))
    return out


def _put(viewer, layer: LayerData):
    """Add a layer, replacing the one of the same name (a rerun updates what it drew)."""
    from napari.layers import Layer

    data, kwargs, layer_type = layer
    name = kwargs.get("name")
    if name in viewer.layers:
        viewer.layers.remove(name)
    return viewer.add_layer(Layer.create(data, kwargs, layer_type))


def _optics_widgets() -> tuple[ComboBox, FileEdit]:
    preset = ComboBox(label="optics preset", choices=list(PRESETS), value=PRESETS[0])
    toml = FileEdit(label="or optics TOML", mode="r", filter="*.toml", value="")
    return preset, toml


class CalibrateWidget(Container):
    """The lenslet grid of a white image (or of data), drawn over it.

    Parameters
    ----------
    napari_viewer : napari.viewer.Viewer
        The viewer whose Image layers are offered and where ``lattice (px)`` is added.
    """

    def __init__(self, napari_viewer) -> None:
        self._viewer = napari_viewer
        self.image = ComboBox(
            label="white image", choices=lambda _w: _layers_of(self._viewer, "image")
        )
        self.preset, self.optics_toml = _optics_widgets()
        self.from_data = CheckBox(text="the image is data, not a white image", value=False)
        self.button = PushButton(text="Calibrate")
        self.result = Label(value="")
        self.grid_json = FileEdit(label="grid.json", mode="w", filter="*.json", value="")
        self.save_button = PushButton(text="Save the grid", enabled=False)
        super().__init__(
            widgets=[
                self.image,
                self.preset,
                self.optics_toml,
                self.from_data,
                self.button,
                self.result,
                self.grid_json,
                self.save_button,
            ]
        )
        self.grid = None
        self.report = None
        self.button.changed.connect(self.calibrate)
        self.save_button.changed.connect(self.save)
        napari_viewer.layers.events.inserted.connect(self.reset_choices)
        napari_viewer.layers.events.removed.connect(self.reset_choices)

    def calibrate(self) -> None:
        """Calibrate the chosen image; draw the lattice, show the fit's residual."""
        from napari.utils.notifications import show_error, show_info, show_warning

        from ..errors import LfmlocError

        layer = self.image.value
        if layer is None:
            show_error("Calibrate: open a white image first")
            return
        try:
            optics = _run.load_optics(self.preset.value, self.optics_toml.value)
            grid, report, warned = _run.calibrate_image(
                np.asarray(layer.data), optics, from_data=self.from_data.value
            )
        except LfmlocError as exc:
            self.result.value = f"failed: {exc}"
            show_error(f"Calibrate: {exc}")
            return
        self.grid, self.report = grid, report
        self.save_button.enabled = True
        shape = np.shape(layer.data)[-2:]
        _put(self._viewer, lattice_layer(grid, shape, source=layer.name))
        self.result.value = (
            f"pitch {grid.pitch_px[0]:.3f} x {grid.pitch_px[1]:.3f} px, rotation "
            f"{grid.rotation_deg:+.3f} deg\nresidual {report.residual_rms_px:.3f} px rms over "
            f"{report.n_lenslets_fitted} lenslets"
        )
        show_info(f"Calibrate: {self.result.value.replace(chr(10), '; ')}")
        for w in warned:
            show_warning(f"Calibrate: {w}")

    def save(self) -> None:
        """Write the grid as ``lfmloc calibrate`` does (``grid.json``, for ``--grid``)."""
        from napari.utils.notifications import show_error, show_info

        from .. import io as lio
        from ..errors import LfmlocError

        path = str(self.grid_json.value)
        if self.grid is None or path in ("", "."):
            show_error("Calibrate: calibrate first, and choose where to write grid.json")
            return
        d = self.grid.to_dict()
        d["source"] = self.image.value.name if self.image.value is not None else ""
        d["from_data"] = bool(self.from_data.value)
        d["fit"] = {
            "lenslets_fitted": self.report.n_lenslets_fitted,
            "rejected": self.report.n_rejected,
            "residual_rms_px": round(self.report.residual_rms_px, 4),
        }
        try:
            lio.write_json(path, d, overwrite=True)
        except (LfmlocError, OSError) as exc:
            show_error(f"Calibrate: {exc}")
            return
        show_info(f"Calibrate: wrote {path}")


class LocalizeWidget(Container):
    """The cells of a raw frame (or every frame of a stack), as ``lfmloc localize`` finds them.

    Parameters
    ----------
    napari_viewer : napari.viewer.Viewer
        The viewer whose raw Image and lattice layers are offered, and where
        ``cells (um)``, ``central view (um)`` and ``views mosaic`` are added.
    """

    def __init__(self, napari_viewer) -> None:
        from ..camera import Camera

        self._viewer = napari_viewer
        cam = Camera()
        self.image = ComboBox(
            label="raw image", choices=lambda _w: _layers_of(self._viewer, "image")
        )
        self.lattice = ComboBox(
            label="lattice", choices=lambda _w: _layers_of(self._viewer, "points", "lattice")
        )
        self.preset, self.optics_toml = _optics_widgets()
        self.kind = ComboBox(label="atoms", choices=["ball", "point", "ray"], value="ball")
        self.radius_um = FloatSpinBox(label="radius (um)", value=5.0, min=0.0, max=100.0, step=0.5)
        self.depth_min_um = FloatSpinBox(
            label="depth from (um)", value=-60.0, min=-1000.0, max=1000.0, step=1.0
        )
        self.depth_max_um = FloatSpinBox(
            label="depth to (um)", value=60.0, min=-1000.0, max=1000.0, step=1.0
        )
        self.depth_step_um = FloatSpinBox(
            label="depth step (um)", value=1.0, min=0.1, max=50.0, step=0.5
        )
        self.offset_adu = FloatSpinBox(
            label="camera offset (ADU)", value=cam.offset_adu, min=0.0, max=65535.0
        )
        self.gain_e_per_adu = FloatSpinBox(
            label="gain (e/ADU)", value=cam.gain_e_per_adu, min=0.001, max=1000.0, step=0.01
        )
        self.read_noise_e = FloatSpinBox(
            label="read noise (e rms)", value=cam.read_noise_e, min=0.0, max=1000.0, step=0.1
        )
        self.run_button = PushButton(text="Localize")
        self.stop_button = PushButton(text="Stop", enabled=False)
        self.progress = ProgressBar(label="progress", value=0, min=0, max=1)
        self.status = Label(value="")
        super().__init__(
            widgets=[
                self.image,
                self.lattice,
                self.preset,
                self.optics_toml,
                self.kind,
                self.radius_um,
                self.depth_min_um,
                self.depth_max_um,
                self.depth_step_um,
                self.offset_adu,
                self.gain_e_per_adu,
                self.read_noise_e,
                self.run_button,
                self.stop_button,
                self.progress,
                self.status,
            ]
        )
        self.worker = None
        self.output = None
        self.run_button.changed.connect(self.start)
        self.stop_button.changed.connect(self.stop)
        self.kind.changed.connect(self._kind_changed)
        napari_viewer.layers.events.inserted.connect(self.reset_choices)
        napari_viewer.layers.events.removed.connect(self.reset_choices)

    def _kind_changed(self, kind: str) -> None:
        """Points are fitted with radius 0 and cells with 5 um, as the command line's default."""
        if kind == "point":
            self.radius_um.value = 0.0
        elif self.radius_um.value == 0.0:
            self.radius_um.value = 5.0

    def _inputs(self):
        """Frames, grid, optics, settings and camera of the form (raises LfmlocError)."""
        from ..decode.grid import LensletGrid
        from ..errors import LfmlocError

        image, lattice = self.image.value, self.lattice.value
        if image is None:
            raise LfmlocError("open a raw image first")
        if lattice is None:
            raise LfmlocError(
                "no lattice: calibrate a white image (Calibrate), or open the "
                "raw TIFF with its grid.json beside it"
            )
        frames = np.asarray(image.data)
        grid = LensletGrid.from_dict(lattice.metadata[META]["grid"])
        optics = _run.load_optics(self.preset.value, self.optics_toml.value)
        settings = _run.localize_settings(
            kind=self.kind.value,
            radius_um=float(self.radius_um.value),
            depths_um=(self.depth_min_um.value, self.depth_max_um.value, self.depth_step_um.value),
        )
        camera, _ = _run.camera_from(
            frames.dtype, self.offset_adu.value, self.gain_e_per_adu.value, self.read_noise_e.value
        )
        return frames, grid, optics, settings, camera

    def start(self) -> None:
        """Start the localization in a thread worker (its result lands in :meth:`_done`)."""
        from napari.qt.threading import thread_worker
        from napari.utils.notifications import show_error

        from ..errors import LfmlocError

        try:
            frames, grid, optics, settings, camera = self._inputs()
        except LfmlocError as exc:
            self.status.value = f"not started: {exc}"
            show_error(f"Localize: {exc}")
            return
        n = 1 if frames.ndim == 2 else len(frames)
        self.progress.max = n + 1
        self.progress.value = 0
        self.status.value = "preparing the models (the first time for these depths: minutes)"
        self.output = None
        worker = thread_worker(_run.localize_frames, start_thread=False)(
            frames, grid, optics, settings, camera
        )
        worker.yielded.connect(self._progressed)
        worker.returned.connect(self._done)
        worker.errored.connect(self._failed)
        worker.finished.connect(self._finished)
        self.worker = worker
        self.run_button.enabled, self.stop_button.enabled = False, True
        worker.start()

    def stop(self) -> None:
        """Stop the run after the step under way (the models, or the current frame)."""
        if self.worker is not None:
            self.worker.quit()
            self.status.value = "stopping after the current step"

    def _progressed(self, step: tuple[str, int, int]) -> None:
        stage, done, total = step
        if stage == "models":
            return
        self.progress.value = 1 + done
        self.status.value = f"frame {done} of {total}" if total > 1 else "localizing"

    def _done(self, out: _run.LocalizeOutput) -> None:
        self.output = out
        viewer = self._viewer
        if out.lightfield is not None:
            _put(viewer, mosaic_layer(out.lightfield))
            _put(viewer, central_view_layer(out.lightfield))
        _put(viewer, cells_layer(out.table, "cells (um)"))
        n = len(out.table["x_um"])
        skipped = f"; {len(out.failed_frames)} frame(s) skipped" if out.failed_frames else ""
        self.status.value = f"{n} cells in {out.n_frames} frame(s){skipped}"
        from napari.utils.notifications import show_info, show_warning

        show_info(f"Localize: {self.status.value}")
        for f, why in out.failed_frames:
            show_warning(f"Localize: frame {f} skipped: {why}")

    def _failed(self, exc: Exception) -> None:
        from napari.utils.notifications import show_error

        self.status.value = f"failed: {exc}"
        show_error(f"Localize: {exc}")

    def _finished(self) -> None:
        if self.output is None and not self.status.value.startswith("failed"):
            self.status.value = "stopped"
        self.run_button.enabled, self.stop_button.enabled = True, False


class TracesWidget(Container):
    """The traces of the selected cells, in a plot docked beside the viewer.

    Lists the Points layers that carry traces (a ``cells.csv`` with an ``id`` column
    opened with its ``traces.csv``); selecting cells in the layer plots their traces
    (none selected: the first :attr:`MAX_LINES`), with the current frame marked.

    Parameters
    ----------
    napari_viewer : napari.viewer.Viewer
    """

    MAX_LINES = 12

    def __init__(self, napari_viewer) -> None:
        from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
        from matplotlib.figure import Figure

        self._viewer = napari_viewer
        self.cells = ComboBox(
            label="cells", choices=lambda _w: _layers_of(self._viewer, "points", traces=True)
        )
        self.status = Label(value="")
        super().__init__(widgets=[self.cells, self.status])
        self.figure = Figure(figsize=(4.0, 3.0), layout="constrained")
        self.axes = self.figure.add_subplot()
        self.canvas = FigureCanvasQTAgg(self.figure)
        self.canvas.setMinimumHeight(220)
        self.native.layout().addWidget(self.canvas)
        self.plotted_ids: list[int] = []
        self._watched = None
        self.cells.changed.connect(self._watch)
        napari_viewer.layers.events.inserted.connect(self.reset_choices)
        napari_viewer.layers.events.removed.connect(self.reset_choices)
        napari_viewer.dims.events.current_step.connect(self._mark_frame)
        self._watch(self.cells.value)

    def _watch(self, layer) -> None:
        if self._watched is not None:
            self._watched.selected_data.events.items_changed.disconnect(self.plot)
        self._watched = layer
        if layer is not None:
            layer.selected_data.events.items_changed.connect(self.plot)
        self.plot()

    def plot(self, *_args) -> None:
        """Plot the traces of the selected cells of the chosen layer."""
        layer = self.cells.value
        ax = self.axes
        ax.clear()
        self.plotted_ids = []
        if layer is None:
            self.status.value = "open a cells.csv with an id column and its traces.csv"
            self.canvas.draw_idle()
            return
        traces = layer.metadata[META]["traces"]
        ids = np.asarray(layer.features["id"], dtype=int)
        chosen = sorted(layer.selected_data)
        rows = chosen if chosen else list(range(min(len(ids), self.MAX_LINES)))
        seen: list[int] = []
        for r in rows:
            cell_id = int(ids[r])
            if cell_id in seen or cell_id not in traces.ids:
                continue
            seen.append(cell_id)
            ax.plot(traces.frames, traces.of(cell_id), lw=1.0, label=f"cell {cell_id}")
        self.plotted_ids = seen
        ax.set_xlabel("frame")
        ax.set_ylabel("signal")
        if seen:
            ax.legend(fontsize="small", loc="upper right")
        self._frame_line = ax.axvline(self._current_frame(), color="0.5", lw=0.8, ls="--")
        self.status.value = (
            f"{len(seen)} selected cell(s)"
            if chosen
            else f"{len(seen)} cell(s); select cells to choose"
        )
        self.canvas.draw_idle()

    def _current_frame(self) -> float:
        dims = self._viewer.dims
        if dims.ndim and dims.axis_labels[0] == "frame":
            return float(dims.point[0])
        return 0.0

    def _mark_frame(self, *_args) -> None:
        line = getattr(self, "_frame_line", None)
        if line is not None:
            x = self._current_frame()
            line.set_xdata([x, x])
            self.canvas.draw_idle()
