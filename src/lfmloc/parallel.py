"""Threads for the one-time model builds (point patterns, ball light fields).

A new instrument's first run computes wave-optics patterns at every depth;
the depths are independent, so they are spread over threads. The work is
numpy and scipy on arrays of a megabyte or more (FFTs, the radial field's
spline, pattern sums), which release the GIL: on 2 cores two threads build
the paper's models 1.6-1.8 times faster than one (``benchmarks/bench_build.py``).
Threads rather than processes: nothing is copied or pickled, the caller's
script needs no ``if __name__ == "__main__"`` guard, and the patterns stay
in one process's memory. While threads run, each FFT uses one thread
(:data:`lfmloc.forward.psf.FFT_WORKERS`), not all cores.

The number of threads is :func:`n_workers`: the ``LFMLOC_WORKERS``
environment variable if set (``1`` turns this off), else the cores this
process may run on, at most :data:`MAX_WORKERS`.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from .errors import InputError

__all__ = ["MAX_WORKERS", "n_workers", "run", "split"]

#: At most this many threads by default.
MAX_WORKERS = 4

_LOCK = threading.Lock()
_ACTIVE = 0


def n_workers() -> int:
    """Threads for model builds: ``$LFMLOC_WORKERS``, else the usable cores (at most
    :data:`MAX_WORKERS`)."""
    env = os.environ.get("LFMLOC_WORKERS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise InputError(f"LFMLOC_WORKERS = {env!r} must be a whole number >= 1 (1: none)")
        return n
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_WORKERS))


_SAVED = -1


@contextlib.contextmanager
def _single_threaded_ffts() -> Iterator[None]:
    """While any build's threads run, each FFT uses one thread."""
    global _ACTIVE, _SAVED
    from .forward import psf

    with _LOCK:
        if _ACTIVE == 0:
            _SAVED = psf.FFT_WORKERS
            psf.FFT_WORKERS = 1
        _ACTIVE += 1
    try:
        yield
    finally:
        with _LOCK:
            _ACTIVE -= 1
            if _ACTIVE == 0:
                psf.FFT_WORKERS = _SAVED


def split(costs: Sequence[float], n_parts: int, contiguous: bool) -> list[list[int]]:
    """Indices ``0..len(costs)-1`` in at most ``n_parts`` groups of about equal total cost.

    ``contiguous``: runs of neighbouring indices (cut where the running cost
    crosses each share); else dealt out by decreasing cost, so that every
    group holds costly and cheap items alike.
    """
    n = len(costs)
    k = max(1, min(n_parts, n))
    if not contiguous:
        order = sorted(range(n), key=lambda i: -costs[i])
        return [order[j::k] for j in range(k)]
    total = float(sum(costs))
    groups: list[list[int]] = [[] for _ in range(k)]
    run = 0.0
    for i, c in enumerate(costs):
        j = min(int(k * (run + 0.5 * c) / total), k - 1) if total > 0 else i * k // n
        groups[j].append(i)
        run += c
    return [g for g in groups if g]


def run(fn: Callable[..., Any], tasks: Sequence[tuple], workers: int) -> list[Any]:
    """``[fn(*t) for t in tasks]`` on ``workers`` threads; results in the order of ``tasks``.

    The first exception a task raises is raised here, after the tasks not yet
    started are cancelled. Progress is the tasks' to report (a shared
    ``tqdm`` bar's ``update`` is thread-safe).
    """
    from concurrent.futures import ThreadPoolExecutor

    with _single_threaded_ffts(), ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = [pool.submit(fn, *t) for t in tasks]
        try:
            return [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            raise
