"""``lfmloc simulate``: a raw light-field image, its white image and the ground truth.

With ``--frames N`` (N > 1) it simulates a recording instead: ``raw.tif`` is an
N-frame stack in which every cell fires Poisson spikes seen through a
calcium indicator (:mod:`lfmloc.forward.activity`), each cell's light field
is rendered once and scaled per frame, the scattering background (with
``--scattering``) drifts slowly, and every frame has its own camera noise.
``truth_traces.csv`` holds each cell's detected photons per frame (``frame``,
then ``cell_<i>``, ``i`` the row of ``truth.csv``; frame ``n`` is at
``n / frame_rate_hz`` s) and
``truth_spikes.csv`` the spikes (``cell``, ``time_s``, ``frame``: the first
frame at or after the spike).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..forward.dataset import OUTPUTS, RECORDING_OUTPUTS, DatasetSpec, simulate_dataset
from ..optics import Microscope
from . import _common as c


def add_arguments(p: argparse.ArgumentParser, demo: bool = False) -> None:
    c.add_optics(p)
    p.add_argument(
        "--out", required=not demo, default="demo_output" if demo else None, help="output directory"
    )
    p.add_argument("--n-cells", type=c.nonnegative_int, default=20, help="cells (balls)")
    p.add_argument("--n-beads", type=c.nonnegative_int, default=0, help="point-like beads")
    p.add_argument(
        "--depth-range-um",
        "--depth-range",
        dest="depth_range",
        type=c.finite_float,
        nargs=2,
        default=[-40.0, 40.0],
        metavar=("LOW", "HIGH"),
        help="depths of the sources (um, > 0 deeper)",
    )
    p.add_argument("--radius-um", type=c.positive_float, default=5.0, help="cell radius (um)")
    p.add_argument(
        "--brightness-photons",
        "--brightness",
        dest="brightness",
        type=c.positive_float,
        nargs=2,
        default=[2e4, 1e5],
        metavar=("LOW", "HIGH"),
        help="detected photons per cell, uniform in [LOW, HIGH]",
    )
    p.add_argument(
        "--min-separation-um",
        type=c.nonnegative_float,
        default=15.0,
        help="smallest distance between sources (um, 3D)",
    )
    p.add_argument("--seed", type=c.nonnegative_int, default=1, help="random seed")
    p.add_argument(
        "--sensor-px",
        type=c.positive_int,
        default=1024 if demo else None,
        help="square sensor of this many pixels"
        + ("" if demo else " (default: the optics' sensor)"),
    )
    p.add_argument(
        "--rotation-deg",
        type=c.finite_float,
        default=-1.32 if demo else 0.0,
        help="rotation of the lenslet grid on the sensor (deg)",
    )
    p.add_argument(
        "--offset-px",
        type=c.finite_float,
        nargs=2,
        default=[0.31, -0.17] if demo else [0.0, 0.0],
        metavar=("ROW", "COL"),
        help="sub-pixel offset of the central lenslet (px)",
    )
    p.add_argument(
        "--no-noise", action="store_true", help="write the noise-free expected photons (float32)"
    )
    p.add_argument(
        "--scattering",
        action=argparse.BooleanOptionalAction,
        default=demo,
        help="tissue scattering: ballistic loss, halos and a random background "
        "(--no-scattering: a clear specimen)",
    )
    p.add_argument(
        "--background-photons-per-px",
        "--background",
        dest="background",
        type=c.nonnegative_float,
        default=None,
        help="scattering background, photons per pixel (with --scattering; default 5)",
    )
    p.add_argument(
        "--cell-level",
        choices=("fine", "pixel"),
        default="fine",
        help="render cells on the wave-optics grid (fine) or, 9x faster and "
        "blurrier, on the lenslet-aligned pixel grid",
    )
    if not demo:
        add_recording_arguments(p)
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_recording_arguments(p: argparse.ArgumentParser) -> None:
    from ..forward.activity import Activity

    d = Activity()
    g = p.add_argument_group(
        "recording",
        "with --frames N > 1: a stack of N frames of spiking cells (GCaMP6f-like "
        "defaults; see lfmloc.forward.activity)",
    )
    g.add_argument("--frames", type=c.positive_int, default=1, help="frames to record")
    g.add_argument(
        "--frame-rate-hz", type=c.positive_float, default=d.frame_rate_hz, help="frames per second"
    )
    g.add_argument(
        "--spike-rate-hz",
        type=c.nonnegative_float,
        default=d.spike_rate_hz,
        help="mean Poisson firing rate of every cell (spikes/s)",
    )
    g.add_argument(
        "--dff-per-spike",
        type=c.nonnegative_float,
        default=d.dff_per_spike,
        help="dF/F of one spike at its peak",
    )
    g.add_argument(
        "--tau-rise-s",
        type=c.positive_float,
        default=d.tau_rise_s,
        help="the indicator's rise time constant (s)",
    )
    g.add_argument(
        "--tau-decay-s",
        type=c.positive_float,
        default=d.tau_decay_s,
        help="the indicator's decay time constant (s)",
    )
    g.add_argument(
        "--background-drift",
        type=c.nonnegative_float,
        default=0.1,
        help="relative standard deviation of the background's slow drift (10 s "
        "time scale; with --scattering)",
    )


def add(sub) -> None:
    p = c.subcommand(sub, "simulate", "simulate a raw light-field image, white image and truth")
    add_arguments(p)
    p.set_defaults(func=run)


def simulate_to_dir(args: argparse.Namespace, scope: Microscope) -> dict[str, Path]:
    """:func:`lfmloc.forward.dataset.simulate_dataset` with the parsed flags."""
    return simulate_dataset(
        DatasetSpec.from_namespace(args), scope, overwrite=args.force, inputs=c.inputs_of(args)
    )


def run(args: argparse.Namespace) -> int:
    scope = c.load_optics(args)
    print(c.optics_line(args, scope))
    names = simulate_to_dir(args, scope)
    for k in OUTPUTS + RECORDING_OUTPUTS:
        if k in names:
            print(f"{k:>8}: {names[k]}")
    return 0
