"""Threads for the one-time model builds (point patterns, ball light fields).

A new instrument's first run computes wave-optics patterns at every depth;
the depths are independent, so they are spread over threads. The work is
numpy and scipy on arrays of a megabyte or more (FFTs, the radial field's
spline, pattern sums), which release the GIL: on 2 cores two threads compute
the paper's point patterns 1.5 times faster than one (``benchmarks/bench_build.py``).
The ball sweeps run on one thread: each of their pattern additions is a BLAS
``saxpy`` that spreads over the cores itself, and they are bound by memory
(two threads of them were slower than one).
Threads rather than processes: nothing is copied or pickled, the caller's
script needs no ``if __name__ == "__main__"`` guard, and the patterns stay
in one process's memory. While threads run, each FFT uses its share of the
cores (:func:`fft_workers`, which the forward model reads), not all of them; fewer threads
run where their grids would not fit in half the free memory (:func:`memory_cap`).
A failing task or Ctrl-C cancels the tasks not started, and running tasks stop
at their next step (:func:`run`).

The number of threads is :func:`n_workers`: the ``LFMLOC_WORKERS``
environment variable if set (``1`` turns this off), else the cores this
process may run on, at most :data:`MAX_WORKERS`.

The sparse coding and the fit run their many small matrix products with one
BLAS thread (:func:`one_blas_thread`).

A leaf module: it imports nothing else of lfmloc but :mod:`lfmloc.errors`.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from .errors import InputError

__all__ = [
    "MAX_WORKERS",
    "fft_workers",
    "memory_cap",
    "n_workers",
    "one_blas_thread",
    "run",
    "split",
]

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
    return max(1, min(_cores(), MAX_WORKERS))


#: Threads of each FFT of the forward model (-1: all cores); while a build's threads run,
#: their share of the cores (:func:`_shared_ffts`).
_FFT_WORKERS = -1
_SAVED = -1


def fft_workers() -> int:
    """Threads for each FFT of the wave-optics model (``scipy.fft``'s ``workers``): -1 (all
    cores) outside :func:`run`, each thread's share of the cores while its tasks run."""
    return _FFT_WORKERS


@contextlib.contextmanager
def _shared_ffts(workers: int) -> Iterator[None]:
    """While a build's threads run, each FFT gets its share of the cores (not all of them)."""
    global _ACTIVE, _SAVED, _FFT_WORKERS

    with _LOCK:
        if _ACTIVE == 0:
            _SAVED = _FFT_WORKERS
            _FFT_WORKERS = max(1, _cores() // max(1, workers))
        _ACTIVE += 1
    try:
        yield
    finally:
        with _LOCK:
            _ACTIVE -= 1
            if _ACTIVE == 0:
                _FFT_WORKERS = _SAVED


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def memory_cap(workers: int, bytes_per_task: float) -> int:
    """``workers``, fewer when that many tasks of ``bytes_per_task`` each would take more
    than half the memory available now (Linux; elsewhere ``workers``)."""
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return workers
    return max(1, min(workers, int(0.5 * free // max(bytes_per_task, 1.0))))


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


def run(
    fn: Callable[..., Any], tasks: Sequence[tuple], workers: int, *, with_stop: bool = False
) -> list[Any]:
    """``[fn(*t) for t in tasks]`` on ``workers`` threads; results in the order of ``tasks``.

    Tasks start in the order given (put the costly ones first). When a task
    raises, or the caller is interrupted (Ctrl-C), the tasks not started are
    cancelled and the exception is raised here once the running ones end;
    with ``with_stop`` each task gets a :class:`threading.Event` as its last
    argument, set then, to check between steps and return early. Progress is
    the tasks' to report (a shared ``tqdm`` bar).
    """
    from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

    stop = threading.Event()
    extra = (stop,) if with_stop else ()
    with _shared_ffts(workers), ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = [pool.submit(fn, *t, *extra) for t in tasks]
        try:
            done, _ = wait(futures, return_when=FIRST_EXCEPTION)
            for f in futures:
                if f in done and f.exception() is not None:
                    raise f.exception()  # type: ignore[misc]
            return [f.result() for f in futures]
        except BaseException:
            stop.set()
            for f in futures:
                f.cancel()
            raise


def one_blas_thread() -> contextlib.AbstractContextManager:
    """Limit BLAS to one thread inside the block (``threadpoolctl``).

    The CSC's per-frequency products and the fit's per-cell products are
    thousands of small matrix products: BLAS threads only add
    synchronisation, and on a loaded 2-core machine they made those products
    20-100x slower than one thread (measured: the benchmarks pages of the docs).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a declared dependency
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")
