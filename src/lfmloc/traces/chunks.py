"""A chunk of frames demixed into the cells' traces: the one unit of work of ``lfmloc traces``.

:func:`demix_chunk` is the whole per-chunk computation (check every frame as the
single-frame pipeline does, demix the good ones, NaN rows for the others): the
serial run calls it on the frames it reads, and a dask task
(:func:`demix_chunk_from_path`) calls it on the frames it reads itself from the
recording's path, so that the two give the same numbers by construction.
:func:`in_order` turns results that arrive in any order back into frame order.

>>> import numpy as np
>>> from lfmloc.camera import Camera
>>> from lfmloc.traces.demix import Demixer, crop_footprint
>>> fp = np.zeros((8, 8), np.float32); fp[2:5, 3:6] = 1 / 9
>>> dm = Demixer([crop_footprint(fp)], np.ones((8, 8)), np.ones((8, 8)), 0.0)
>>> cam = Camera(offset_adu=0.0, gain_e_per_adu=1.0, read_noise_e=0.0)
>>> good = 900 * fp + 2.0
>>> r = demix_chunk([good, np.zeros((8, 8)), good], 10, dm, cam)
>>> np.round(r.traces[:, 0], 3).tolist(), [f["frame"] for f in r.failed]
([900.0, nan, 900.0], [11])
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .demix import Demixer

__all__ = [
    "ChunkTraces",
    "demix_chunk",
    "read_chunk",
    "demix_chunk_from_path",
    "in_order",
    "chunk_starts",
]


@dataclass(eq=False)
class ChunkTraces:
    """The traces of frames ``start .. start + len(traces) - 1``.

    Attributes
    ----------
    start : int
        The chunk's first frame.
    traces : ndarray, shape (m, n_cells), float64
        Each cell's detected photons per frame; a NaN row for a frame that could
        not be used.
    failed : list of dict
        ``{"frame": i, "error": text}`` for each such frame, in frame order.
    solve_s : float
        Seconds spent in the solver (not reading or checking frames).
    bounded_frames : int
        Frames whose unconstrained solution broke a bound (the exact bounded
        solver ran on them; ``solver="nnls"`` only).
    """

    start: int
    traces: np.ndarray
    failed: list[dict] = field(default_factory=list)
    solve_s: float = 0.0
    bounded_frames: int = 0

    @property
    def stop(self) -> int:
        """One past the chunk's last frame."""
        return self.start + len(self.traces)


def demix_chunk(
    frames: Sequence[np.ndarray | InputError],
    start: int,
    demixer: Demixer,
    camera: Camera,
    solver: str = "nnls",
) -> ChunkTraces:
    """Check each frame, demix the good ones, and return the chunk's traces and failures.

    Parameters
    ----------
    frames : sequence of ndarray (rows, cols) or InputError
        The raw frames (ADU) of frames ``start, start + 1, ...``; a frame that
        could not be read is given as its :class:`~lfmloc.errors.InputError`
        (:meth:`lfmloc.io.FrameSource.chunks`).
    start : int
        Index of the first frame (for the failures' record).
    demixer : Demixer
        The cells' footprints and background (read, not changed).
    camera : Camera
        How ADU become photons, and what a usable frame is
        (:func:`lfmloc.localize.pipeline.check_frame`).
    solver : {"nnls", "fista"}
        See :meth:`Demixer.solve`.

    Returns
    -------
    ChunkTraces
        A frame that cannot be read or used (another size, blank, saturated,
        mostly below the offset) is a NaN row and an entry in ``failed``; it
        never raises for one frame.

    Notes
    -----
    Runs with one BLAS thread (:func:`lfmloc.parallel.one_blas_thread`), as a
    dask worker does anyway: the products are small (a frame times the
    background's few bumps, Cholesky solves of ~100 unknowns), and on this
    2-core machine under load the default two threads made the demixing of a
    512 x 512 px, 400-frame recording take 0.57 to 3.45 s against 0.52 to 0.54 s
    with one.
    """
    from ..parallel import one_blas_thread

    with one_blas_thread():
        return _demix_chunk(frames, start, demixer, camera, solver)


def _demix_chunk(frames, start, demixer, camera, solver) -> ChunkTraces:
    from ..localize.pipeline import check_frame

    m = len(frames)
    out = np.full((m, demixer.n_cells), np.nan)
    good: list[int] = []
    photons: list[np.ndarray] = []
    failed: list[dict] = []
    for k, raw in enumerate(frames):
        try:
            if isinstance(raw, InputError):
                raise raw
            p = check_frame(raw, camera)
            if p.shape != demixer.shape:
                raise InputError(
                    f"the frame is {p.shape[0]} x {p.shape[1]} px, not "
                    f"{demixer.shape[0]} x {demixer.shape[1]} like the recording"
                )
            photons.append(p)
            good.append(k)
        except InputError as exc:
            failed.append({"frame": start + k, "error": str(exc)})
    solve_s, bounded = 0.0, 0
    if good:
        t = time.perf_counter()
        x, bounded = demixer.solve_counted(np.stack(photons), solver)
        solve_s = time.perf_counter() - t
        out[good] = x[:, : demixer.n_cells]
    return ChunkTraces(start, out, failed, solve_s, bounded)


_LOCAL = threading.local()


def _source(path: str):
    """This thread's open :class:`~lfmloc.io.FrameSource` of ``path`` (reopened when the file
    changes), so that a worker's successive chunks do not index a stack's pages again."""
    from .. import io as lio

    p = Path(path)
    try:
        st = os.stat(p)
        stamp = (str(p), st.st_mtime_ns, st.st_size)
    except OSError:
        stamp = (str(p), None, None)
    cached = getattr(_LOCAL, "source", None)
    if cached is not None and cached[0] == stamp:
        return cached[1]
    if cached is not None:
        cached[1].close()
        _LOCAL.source = None
    try:
        src = lio.FrameSource(p)
    except InputError as exc:
        raise InputError(
            f"cannot read the recording on {_host()}: {exc}; every dask worker must see the "
            "recording at this path (a shared file system)"
        ) from None
    _LOCAL.source = (stamp, src)
    return src


def warm_up() -> None:
    """Import what a task needs (run on each worker while the client localizes, so that the
    first chunks do not wait for the imports)."""
    from ..localize import pipeline  # noqa: F401


def _host() -> str:
    import socket

    return socket.gethostname()


def read_chunk(path: str | Path, start: int, stop: int) -> list[np.ndarray | InputError]:
    """Frames ``start .. stop - 1`` of the recording at ``path``, a frame that cannot be read
    as its :class:`~lfmloc.errors.InputError` (raises only when the recording cannot be
    opened at all, or ``stop`` is past its end)."""
    src = _source(str(path))
    if not 0 <= start <= stop <= len(src):
        raise InputError(
            f"frames {start}..{stop - 1} are not in {path} ({len(src)} frames); was the "
            "recording changed during the run?"
        )
    return next(src.chunks(stop - start, start=start, stop=stop))[1] if stop > start else []


def demix_chunk_from_path(
    path: str, start: int, stop: int, demixer: Demixer, camera: Camera, solver: str
) -> ChunkTraces:
    """The dask task: :func:`read_chunk` then :func:`demix_chunk` (the frames are read where
    the task runs; only the traces travel back)."""
    return demix_chunk(read_chunk(path, start, stop), start, demixer, camera, solver)


def chunk_starts(first: int, n_frames: int, size: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of consecutive chunks of ``size`` frames from ``first`` to the end.

    >>> chunk_starts(3, 10, 4)
    [(3, 7), (7, 10)]
    """
    if size < 1:
        raise InputError(f"chunk size {size} must be >= 1")
    return [(s, min(s + size, n_frames)) for s in range(first, n_frames, size)]


def in_order(results: Iterable[ChunkTraces], first: int) -> Iterator[ChunkTraces]:
    """The chunks of ``results`` (any order, each once) in frame order from frame ``first``:
    a chunk that arrives early is held until every chunk before it has been yielded.

    >>> import numpy as np
    >>> rs = [ChunkTraces(s, np.zeros((2, 1))) for s in (4, 0, 2)]
    >>> [r.start for r in in_order(rs, 0)]
    [0, 2, 4]
    """
    held: dict[int, ChunkTraces] = {}
    expect = first
    for r in results:
        held[r.start] = r
        while expect in held:
            r = held.pop(expect)
            expect = r.stop
            yield r
    if held:
        raise RuntimeError(f"chunks from frame {expect} never arrived (held: {sorted(held)})")
