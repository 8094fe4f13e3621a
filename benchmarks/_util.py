"""Shared helpers of the benchmark scripts: timing with peak memory, table printing, scoring
a traces run against its simulated truth."""

from __future__ import annotations

import statistics
import time
import tracemalloc
from collections.abc import Callable
from typing import Any


def measure(fn: Callable[[], Any], repeats: int = 1) -> tuple[float, float, Any]:
    """Median wall time (s) over ``repeats`` runs, peak traced memory (MB) and the last result."""
    times = []
    peak = 0.0
    result = None
    for _ in range(repeats):
        tracemalloc.start()
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
        peak = max(peak, tracemalloc.get_traced_memory()[1] / 1e6)
        tracemalloc.stop()
    return statistics.median(times), peak, result


def print_table(rows: list[list[Any]], header: list[str]) -> None:
    text = [[str(c) for c in r] for r in [header, *rows]]
    widths = [max(len(r[i]) for r in text) for i in range(len(header))]
    for n, r in enumerate(text):
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))
        if n == 0:
            print("  ".join("-" * w for w in widths))


def match_recording(truth_dir, out_dir, max_dist_um: float) -> dict:
    """A ``lfmloc traces`` run in ``out_dir`` against the truth ``lfmloc simulate`` wrote in
    ``truth_dir``: the tables (``truth``, ``cells``, ``truth_traces``, ``traces``), the true
    and found positions ``q`` and ``p`` (n, 3), the evaluation and the one-to-one match
    (found indices ``ei``, true indices ``ti``) within ``max_dist_um``."""
    from pathlib import Path

    import numpy as np

    from lfmloc import io as lio
    from lfmloc.localize.evaluate import evaluate, match

    truth_dir, out_dir = Path(truth_dir), Path(out_dir)
    out = {
        "truth": lio.read_table(truth_dir / "truth.csv"),
        "cells": lio.read_table(out_dir / "cells.csv"),
        "truth_traces": lio.read_table(truth_dir / "truth_traces.csv"),
        "traces": lio.read_table(out_dir / "traces.csv"),
    }
    cols = ("x_um", "y_um", "z_um")
    out["q"] = np.column_stack([out["truth"][k] for k in cols])
    out["p"] = np.column_stack([out["cells"][k] for k in cols])
    out["ev"] = evaluate(out["p"], out["q"], max_dist_um)
    out["ei"], out["ti"] = match(out["p"], out["q"], max_dist_um)
    return out
