"""Shared pieces of the experiments: frames, methods, scoring, figures, sections.

Every frame is simulated with the paper's instrument (``Microscope.preset
("song2020")``, sized to the frame) on a lenslet grid rotated by -1.32 deg with
a sub-pixel offset (as a real camera sees it), with camera noise
(:class:`lfmloc.camera.Camera`: 100 ADU offset, 1.6 e read noise). Frames
are cached on disk under ``$LFMLOC_CACHE_DIR/experiments`` by a hash of the
scene, the simulation parameters and the forward model's source
(:func:`forward_model_digest`), so a rerun only redoes the localization.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lfmloc import localize as lz  # noqa: E402
from lfmloc.cache import cache_dir, source_digest  # noqa: E402
from lfmloc.camera import Camera  # noqa: E402
from lfmloc.decode.grid import LensletGrid  # noqa: E402
from lfmloc.forward.balls import BALL_MODULES  # noqa: E402
from lfmloc.forward.build import PATTERN_MODULES  # noqa: E402
from lfmloc.forward.simulate import Scattering, Scene, simulate  # noqa: E402
from lfmloc.localize.evaluate import Evaluation, evaluate  # noqa: E402
from lfmloc.optics import Microscope  # noqa: E402

ROTATION_DEG = -1.32
OFFSET_PX = (0.31, -0.17)
GATE_UM = 10.0  # matching gate (um) for recall / precision / RMSE

# method.md section 7: the paper's RMSE x, y, z (um)
PAPER = {
    "clear": (2.06, 2.12, 2.39),  # random lateral positions, non-scattering (Fig. 19 a-d)
    "scattering": (1.73, 2.00, 1.71),  # random lateral positions, scattering (Fig. 19 e-h)
    "multi_scattering": (2.23, 2.11, 1.69),  # multiple cells, scattering (Fig. 18 g)
    "multi_scattering_phase_space": (4.63, 4.89, 4.15),  # Phase-Space (Fig. 18 f)
}


def ranges(quick: bool) -> tuple[tuple[float, float], tuple[float, float]]:
    """(dictionary depths, cell depths) in um: the paper's -60..60 / -40..40, or a narrow
    -20..20 / -12..12 for the quick run (few wave-optics patterns to compute on a cold cache)."""
    return ((-20.0, 20.0), (-12.0, 12.0)) if quick else ((-60.0, 60.0), (-40.0, 40.0))


def optics_for(side: int) -> tuple[Microscope, LensletGrid]:
    """The paper's optics on a ``side`` x ``side`` sensor and its rotated lenslet grid."""
    o = Microscope.preset("song2020").replace(sensor_shape_px=(side, side))
    return o, LensletGrid.from_optics(o, rotation_deg=ROTATION_DEG, offset_px=OFFSET_PX)


@dataclass
class Frame:
    """A simulated frame: raw counts, truth (n, 5: x, y, z, radius, brightness), optics, grid."""

    raw: np.ndarray
    truth: np.ndarray
    optics: Microscope
    grid: LensletGrid
    scattering: bool
    seed: int

    @property
    def xyz(self) -> np.ndarray:
        return self.truth[:, :3]


#: The simulator's camera (the frames are made with it, and localized knowing it).
CAMERA = Camera()


def forward_model_digest() -> str:
    """A hash of the code of everything that makes a simulated frame (the forward model,
    the camera, the optics, the grid): editing any of them invalidates the cached frames."""
    return source_digest(
        *PATTERN_MODULES,
        *BALL_MODULES,
        "forward/simulate.py",
        "forward/scene.py",
        "camera.py",
        "optics.py",
        "decode/grid.py",
    )


def _key(side, scene: Scene, seed, scattering, extra) -> str:
    """Cache key: the scene, the seed and everything else that makes the frame."""
    h = hashlib.sha1()
    what = [
        side,
        seed,
        bool(scattering),
        extra,
        ROTATION_DEG,
        OFFSET_PX,
        forward_model_digest(),
        repr(CAMERA),
        repr(Scattering()),
        repr(Microscope.preset("song2020")),
    ]
    h.update(json.dumps(what).encode())
    for c in Scene.columns():
        h.update(np.ascontiguousarray(getattr(scene, c), dtype=np.float64).tobytes())
    return h.hexdigest()[:20]


def make_frame(
    side: int,
    scene: Scene,
    seed: int,
    *,
    scattering: bool = False,
    cache: bool = True,
    cell_level: str = "fine",
) -> Frame:
    """Simulate (or load) a frame of ``scene`` with camera noise drawn from ``seed``."""
    optics, grid = optics_for(side)
    extra = 1 if cell_level == "fine" else cell_level
    path = cache_dir() / "experiments" / f"{_key(side, scene, seed, scattering, extra)}.npz"
    truth = np.column_stack([getattr(scene, c) for c in Scene.columns()])
    if cache and path.exists():
        with np.load(path) as f:
            return Frame(f["raw"], truth, optics, grid, scattering, seed)
    sim = simulate(
        optics,
        scene,
        np.random.default_rng(seed),
        grid=grid,
        camera=CAMERA,
        scattering=Scattering() if scattering else None,
        cell_level=cell_level,
    )
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, raw=sim.raw)
    return Frame(sim.raw, truth, optics, grid, scattering, seed)


def expected_unit(side: int, scene: Scene) -> tuple[np.ndarray, Microscope, LensletGrid]:
    """Noise-free expected photons of ``scene`` (cached): linear in the brightness column."""
    optics, grid = optics_for(side)
    path = cache_dir() / "experiments" / f"mu_{_key(side, scene, 0, False, 2)}.npy"
    if path.exists():
        return np.load(path), optics, grid
    mu = simulate(optics, scene, None, grid=grid, camera=None).expected
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, mu)
    return mu, optics, grid


# ----------------------------------------------------------------------------- methods
def method_settings(
    depths: tuple[float, float] = (-60.0, 60.0), step_um: float = 1.0
) -> dict[str, lz.Settings]:
    """The configurations compared (all on the same frames).

    ``lfmloc``: the default pipeline. ``paper``: Song et al. 2020 as published
    (ball atoms, rank-1 SVD purification, horizontal EPIs, positions on the
    lenslet grid and the dictionary's depths). ``phase-space``: the same
    pipeline with straight-line (ray / phase-space) atoms, the baseline of
    the paper's Fig. 18 f. ``point``: the same pipeline with point-PSF atoms.
    """
    lo, hi = depths
    d = dict(depth_min_um=lo, depth_max_um=hi, depth_step_um=step_um)
    return {
        "lfmloc": lz.Settings(**d),
        "paper": lz.paper_settings(**d),
        "phase-space": lz.paper_settings(kind="ray", **d),
        "point": lz.paper_settings(kind="point", **d),
    }


@dataclass
class Runner:
    """Localizes frames with named settings, keeping the prepared models per sensor size."""

    models: dict = field(default_factory=dict)

    def __call__(self, frame: Frame, settings: lz.Settings, keep: bool = False):
        key = tuple(settings.model_fields().items())
        if key not in self.models:
            self.models[key] = lz.prepare(frame.optics, settings)
        t = time.perf_counter()
        res = lz.localize(
            frame.raw,
            self.models[key],
            frame.grid,
            CAMERA,
            settings=settings,
            keep_intermediate=keep,
        )
        return res, time.perf_counter() - t


def score(positions: np.ndarray, frame_or_truth, gate_um: float = GATE_UM) -> Evaluation:
    truth = frame_or_truth.xyz if isinstance(frame_or_truth, Frame) else frame_or_truth
    return evaluate(np.asarray(positions).reshape(-1, 3), np.asarray(truth)[:, :3], gate_um)


def pooled(evals: list[Evaluation]) -> dict:
    """Recall, precision and RMSE per axis pooled over frames (RMSE over all matched pairs)."""
    tp = sum(e.tp for e in evals)
    fp = sum(e.fp for e in evals)
    fn = sum(e.fn for e in evals)
    sq = np.zeros(3)
    for e in evals:
        if e.tp:
            sq += np.array([e.rmse_x_um, e.rmse_y_um, e.rmse_z_um]) ** 2 * e.tp
    rmse = np.sqrt(sq / tp) if tp else np.full(3, np.nan)
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "recall": tp / (tp + fn) if tp + fn else np.nan,
        "precision": tp / (tp + fp) if tp + fp else np.nan,
        "rmse_um": rmse.tolist(),
    }


# ----------------------------------------------------------------------------- report pieces
@dataclass
class Section:
    """One experiment's part of the report."""

    title: str
    text: str
    figures: list[str] = field(default_factory=list)
    data: dict = field(default_factory=dict)
    seconds: float = 0.0


def script_main(run, doc: str, seed: int, rl_flag: bool = False) -> None:
    """The command line of one experiment script: ``[--quick] [--seed N] [--out DIR]``."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced sizes")
    ap.add_argument("--seed", type=int, default=seed)
    ap.add_argument("--out", type=Path, default=Path("experiments/out"))
    if rl_flag:
        ap.add_argument("--no-rl", action="store_true", help="skip the pyolaf RL peer")
    a = ap.parse_args()
    kw = {"use_rl": not a.no_rl} if rl_flag else {}
    for s in run(a.out, a.quick, a.seed, **kw):
        print(f"## {s.title}\n\n{s.text}\n\n({s.seconds:.0f} s)")


def md_table(header: list[str], rows: list[list]) -> str:
    def fmt(v):
        if isinstance(v, float):
            if np.isnan(v):
                return "-"
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def save_figure(fig, out: Path, name: str) -> str:
    """Save ``fig`` as ``out/img/name.png``; returns the path relative to ``out``."""
    img = out / "img"
    img.mkdir(parents=True, exist_ok=True)
    fig.savefig(img / f"{name}.png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return f"img/{name}.png"


def grid_scene(
    rng: np.random.Generator,
    centres_um: list[tuple[float, float]],
    z_range: tuple[float, float],
    brightness: float,
    radius_um: float = 5.0,
    jitter_um: float = 2.5,
) -> Scene:
    """Cells near given lateral centres (uniform jitter), uniform depths."""
    c = np.asarray(centres_um, float)
    n = len(c)
    x = c[:, 0] + rng.uniform(-jitter_um, jitter_um, n)
    y = c[:, 1] + rng.uniform(-jitter_um, jitter_um, n)
    z = rng.uniform(z_range[0], z_range[1], n)
    return Scene(x, y, z, np.full(n, radius_um), np.full(n, float(brightness)))
