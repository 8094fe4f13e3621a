"""The README's napari screenshot (``docs/img/napari.png``), made headlessly.

The sample (File > Open Sample > lfmloc), the Localize widget run on it, and
the cells found in 3D over the central view, with the truth as rings::

    xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/python experiments/napari_screenshot.py

Headless, on a virtual X server: Qt's ``offscreen`` platform (the tests') makes
an OpenGL context there but napari's canvas draws nothing on it, so this uses
``xcb`` (Debian: xvfb, libxcb-icccm4, libxcb-keysyms1, libxcb-image0,
libxcb-render-util0, libxcb-xkb1, libxkbcommon-x11-0, libxcb-cursor0,
libxcb-shape0).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("QT_QPA_PLATFORM", "xcb")


def main() -> int:
    import napari
    from qtpy.QtWidgets import QApplication

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(Path(__file__).parents[1] / "docs" / "img" / "napari.png"))
    p.add_argument(
        "--angles-deg",
        type=float,
        nargs=3,
        default=(0.0, 35.0, 15.0),
        help="napari's 3D camera angles",
    )
    p.add_argument("--field-um", type=float, default=90.0, help="field of view shown (um)")
    args = p.parse_args()
    viewer = napari.Viewer(show=True, title="lfmloc in napari")
    viewer.window.resize(1500, 900)
    viewer.open_sample("lfmloc", "three_cells")
    _, widget = viewer.window.add_plugin_dock_widget("lfmloc", "Localize")
    widget.image.value = viewer.layers["raw (px)"]
    widget.lattice.value = viewer.layers["true lattice (px)"]
    widget.depth_min_um.value, widget.depth_max_um.value = -12.0, 12.0
    widget.run_button.clicked.emit()
    deadline = time.monotonic() + 600
    while (widget.worker is None or not widget.run_button.enabled) and time.monotonic() < deadline:
        QApplication.processEvents()
        time.sleep(0.05)
    print(widget.status.value)
    for name in ("raw (px)", "true lattice (px)", "white (px)"):
        viewer.layers[name].visible = False
    viewer.layers.selection.active = viewer.layers["cells (um)"]
    viewer.dims.ndisplay = 3
    camera = viewer.scene.camera
    camera.center = (0.0, 0.0, 0.0)  # the optical axis (um); the layers in px lie elsewhere
    camera.angles = tuple(args.angles_deg)
    camera.zoom = viewer.window._qt_viewer.canvas.native.width() / args.field_um
    for _ in range(20):
        QApplication.processEvents()
        time.sleep(0.05)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _save_window(viewer, out)
    print(f"wrote {out}")
    viewer.close()
    return 0


def _grab(widget) -> np.ndarray:
    """A Qt widget as it is drawn, RGBA."""
    from qtpy.QtGui import QImage

    img = widget.grab().toImage().convertToFormat(QImage.Format.Format_RGBA8888)
    arr = np.frombuffer(img.constBits(), np.uint8, img.sizeInBytes())
    return arr.reshape(img.height(), img.bytesPerLine() // 4, 4)[:, : img.width()].copy()


def _save_window(viewer, out: Path) -> None:
    """The whole window: Qt draws its widgets offscreen but not the OpenGL canvas, which
    napari's own screenshot renders; it is pasted where the canvas sits."""
    import matplotlib.pyplot as plt
    from qtpy.QtCore import QPoint

    window = viewer.window._qt_window
    full = _grab(window)
    canvas_widget = viewer.window._qt_viewer.canvas.native
    at = canvas_widget.mapTo(window, QPoint(0, 0))
    h, w = canvas_widget.height(), canvas_widget.width()
    canvas = viewer.screenshot(canvas_only=True, size=(h, w), flash=False)
    full[at.y() : at.y() + h, at.x() : at.x() + w] = canvas[:h, :w]
    plt.imsave(out, full)


if __name__ == "__main__":
    raise SystemExit(main())
