"""Shared helpers of the benchmark scripts: timing with peak memory, table printing."""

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
