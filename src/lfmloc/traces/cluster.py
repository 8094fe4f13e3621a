"""The dask side of :func:`lfmloc.traces.extract_traces` (``--dask``): the address parsed,
the client connected (every step bounded by :data:`CONNECT_TIMEOUT_S`), the workers warmed
up, and the chunks demixed as tasks on the cluster, a few per worker in flight.

dask.distributed is imported only inside these functions: the rest of lfmloc runs without it.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
from collections.abc import Callable

from .. import io as lio
from ..errors import LfmlocError

__all__ = [
    "CONNECT_TIMEOUT_S",
    "IN_FLIGHT_PER_WORKER",
    "parse_dask",
    "require_distributed",
    "connect",
    "warm_up_workers",
    "n_workers",
    "dask_results",
]

#: Chunks a dask run keeps submitted per worker (more are submitted as these finish).
IN_FLIGHT_PER_WORKER = 3
#: Seconds a dask run waits for the scheduler to answer.
CONNECT_TIMEOUT_S = 10.0


def parse_dask(address: str) -> tuple[str, int | str]:
    """``("local", N)`` for ``local:N`` or ``("scheduler", address)`` for ``tcp://HOST:PORT``
    (or ``tls://``); a one-line :class:`LfmlocError` for anything else.

    >>> parse_dask("local:4"), parse_dask("tcp://10.0.0.5:8786")[0]
    (('local', 4), 'scheduler')
    """
    m = re.fullmatch(r"local:(.*)", address)
    if m:
        try:
            n = int(m.group(1))
        except ValueError:
            n = 0
        if n < 1:
            raise LfmlocError(
                f"--dask {address}: N of local:N must be a whole number of worker "
                "processes >= 1, e.g. local:4"
            )
        spec: tuple[str, int | str] = ("local", n)
    elif re.fullmatch(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):\d{1,5}", address):
        spec = ("scheduler", address)
    else:
        raise LfmlocError(
            f"--dask {address!r}: give local:N (N worker processes on this "
            "machine) or tcp://HOST:PORT (a running dask scheduler)"
        )
    return spec


def require_distributed() -> None:
    """A one-line :class:`LfmlocError` when dask.distributed cannot be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise LfmlocError(
            "--dask needs dask.distributed, which is not installed; pip install 'lfmloc[dask]'"
        ) from None


def _connection_detail(exc: BaseException) -> str:
    """`` (why)`` when ``exc`` says something about the connection (a refused or unreachable
    address, a name that does not resolve), else nothing: a timeout repeats the message,
    and what a server that is not a dask scheduler sends back can fail in any way (a
    length read from its bytes, an allocation of exabytes)."""
    if not isinstance(exc, OSError) or isinstance(exc, TimeoutError):
        return ""
    text = lio.short_error(exc)
    if text.lower().startswith("timed out"):
        return ""
    return f" ({text})"


def _within(seconds: float, work: Callable[[], object], abandon: Callable[[object], None]):
    """``work()`` run in a daemon thread for at most ``seconds``: ``(True, value)``, or
    ``(False, None)`` when it has not finished by then (what it returns later is given to
    ``abandon``). Its exception is raised here."""
    box: dict = {}
    lock = threading.Lock()

    def run() -> None:
        try:
            value = work()
        except BaseException as exc:  # handed to the caller's thread
            box["error"] = exc
            return
        with lock:
            if box.get("gave_up"):
                abandon(value)
            else:
                box["value"] = value

    thread = threading.Thread(target=run, name="lfmloc-dask-connect", daemon=True)
    thread.start()
    thread.join(seconds)
    with lock:
        if "error" in box:
            raise box["error"]
        if "value" in box:
            return True, box["value"]
        box["gave_up"] = True
    return False, None


def connect(spec: tuple[str, int | str], stack: contextlib.ExitStack):
    """A dask client (and, for ``local:N``, its cluster), closed by ``stack``, each worker
    warmed up (:func:`warm_up_workers`).

    For a scheduler's address the connection, the first answer about the workers and the
    warm-up's submission run in a thread given :data:`CONNECT_TIMEOUT_S` in all: a server
    that accepts the connection and never answers is refused like one that is not there.

    Raises
    ------
    LfmlocError
        One line naming the address and what to do.
    """
    from distributed import Client, LocalCluster

    kind, value = spec
    if kind == "local":
        try:
            cluster = LocalCluster(
                n_workers=int(value),
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
        except Exception as exc:
            raise LfmlocError(
                f"--dask local:{value}: could not start the local dask workers "
                f"({lio.short_error(exc)})"
            ) from None
        stack.callback(cluster.close)
        client = Client(cluster)
        stack.callback(client.close)
        warm_up_workers(client)
        return client
    timeout_s = CONNECT_TIMEOUT_S

    def work():
        c = Client(value, timeout=timeout_s)
        try:
            warm_up_workers(c)
        except BaseException:
            c.close()
            raise
        return c

    def abandon(c) -> None:
        with contextlib.suppress(Exception):
            c.close(timeout=timeout_s)

    try:
        answered, client = _within(timeout_s + 0.5, work, abandon)
        detail = ""
    except Exception as exc:  # distributed raises OSError, TimeoutError, ValueError ...
        answered, detail = False, _connection_detail(exc)
    if not answered:
        raise LfmlocError(
            f"--dask {value}: no dask scheduler answered within {timeout_s:g} s{detail}; "
            "start one (dask scheduler, or a dask-jobqueue cluster) and give its address"
        ) from None
    stack.callback(client.close)
    return client


def warm_up_workers(client) -> None:
    """Each worker there now imports what the tasks need while this process localizes."""
    from distributed import fire_and_forget

    from .chunks import warm_up

    for w in client.scheduler_info().get("workers", {}):
        fire_and_forget(client.submit(warm_up, workers=[w], pure=False))


def n_workers(client) -> int:
    return len(client.scheduler_info().get("workers", {}))


def dask_results(client, path: str, spans, demixer, camera, solver: str, log):
    """Every chunk demixed by a task on the cluster, yielded as the tasks finish (any
    order), :data:`IN_FLIGHT_PER_WORKER` chunks per worker submitted at a time. The
    demixer goes to every worker once; each task reads its own frames."""
    from distributed import as_completed

    from . import chunks as tc

    if n_workers(client) == 0:
        log("waiting for the first dask worker to join the scheduler")
        client.wait_for_workers(1)
    dm = client.scatter(demixer, broadcast=True, hash=False)
    todo = iter(spans)
    span: dict = {}  # key -> (start, stop) of the chunks in flight
    done = as_completed()

    def top_up() -> None:
        # a few chunks per worker in flight, not all of them: the chunks that finish ahead
        # of their turn wait in memory (lfmloc.traces.chunks.in_order), so this bounds them
        # too; counted again each time, so workers that join later get work
        while len(span) < max(4, IN_FLIGHT_PER_WORKER * n_workers(client)):
            se = next(todo, None)
            if se is None:
                return
            f = client.submit(tc.demix_chunk_from_path, path, *se, dm, camera, solver, pure=False)
            span[f.key] = se
            done.add(f)

    top_up()
    for fut in done:  # as_completed holds each future until it is yielded
        s, e = span.pop(fut.key)
        try:
            res = fut.result()
        except LfmlocError:
            raise
        except Exception as exc:
            if type(exc).__name__ != "KilledWorker":
                raise
            raise LfmlocError(
                f"a dask worker died demixing frames {s}..{e - 1} ({lio.short_error(exc)}); "
                "the rows written are kept: give the workers more memory (or fewer "
                "--chunk-frames) and run the same command with --resume"
            ) from None
        fut.release()
        top_up()
        yield res
