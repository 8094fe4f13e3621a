"""The on-disk cache of wave-optics patterns, source stacks and dictionaries.

Everything lfmloc computes once per instrument (light-field patterns per
depth, ball source stacks, EPI dictionaries) is kept in :func:`cache_dir`,
one ``.npz`` file per entry, named by a hash of everything it depends on
(the optics fields of :data:`lfmloc.forward.build.PSF_FIELDS`, the sampling,
the depth, and a digest of the source code that computes it,
:func:`source_digest`). An unreadable or mismatched entry is
recomputed; a full disk only costs speed. A cache folder that is a file or
cannot be written is refused before any work (:func:`cache_dir`).

The cache is held to a size (:func:`max_bytes`, ``$LFMLOC_CACHE_MAX_GB``): after
each write, the least recently used entries are deleted until it fits
(:func:`apply_cap`), never one this process has read or written (its build
may need it again). Use is the later of a file's access and modification
times, and reading an entry through :func:`load_array` (or :func:`mark_used`)
sets both, since file systems often do not record reads. ``lfmloc cache info``
and ``lfmloc cache clear`` show and reclaim the space.

>>> import os, tempfile
>>> from lfmloc import cache
>>> os.environ["LFMLOC_CACHE_DIR"] = tempfile.mkdtemp()
>>> cache.info().n_files
0
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import math
import os
import shutil
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .errors import InputError
from .io.atomic import TEMP_PREFIX
from .io.atomic import write_atomically as _write_file_atomically

__all__ = [
    "cache_dir",
    "source_digest",
    "entry_key",
    "load_array",
    "save_array",
    "write_atomically",
    "mark_used",
    "max_bytes",
    "apply_cap",
    "CacheEntry",
    "entries",
    "CacheInfo",
    "info",
    "clear",
    "DEFAULT_MAX_GB",
    "MAX_GB_ENV",
]

#: Sub-folders of the cache, one kind of entry each.
KINDS = (
    "psf",
    "sources",
    "dictionary",
    "bench",
    "experiments",
    "pyolaf_images",
    "pyolaf_patterns",
    "rl_pyolaf",
)

#: The environment variable giving the cache's size cap in gigabytes (10^9 bytes); 0 or
#: ``none``: no cap.
MAX_GB_ENV = "LFMLOC_CACHE_MAX_GB"

#: The default size cap (GB): one instrument's models (patterns, ball stacks, dictionaries)
#: take about 2 GB, so 4 GB keeps two instruments' builds without growing without bound.
DEFAULT_MAX_GB = 4.0

#: After a write, the cache is measured again (every entry's size) when this many seconds
#: have passed since it last was, or when the sizes written since would pass the cap;
#: in between, the sizes this process writes are added to the last measure.
RESCAN_S = 30.0

#: The entries this process has read or written: :func:`apply_cap` never deletes them.
_IN_USE: set[str] = set()

#: Per cache folder: its size (bytes) as last measured, and when (:func:`time.monotonic`).
_USAGE: dict[str, tuple[int, float]] = {}


def max_bytes() -> int | None:
    """The cache's size cap in bytes: ``$LFMLOC_CACHE_MAX_GB`` gigabytes (10^9 bytes), or
    :data:`DEFAULT_MAX_GB` when it is unset; None (no cap) for 0 or ``none``.

    Raises
    ------
    InputError
        When the variable is not a number of gigabytes >= 0.
    """
    raw = os.environ.get(MAX_GB_ENV, "").strip()
    if not raw:
        return int(DEFAULT_MAX_GB * 1e9)
    if raw.lower() == "none":
        return None
    try:
        gb = float(raw)
    except ValueError:
        gb = math.nan
    if not (math.isfinite(gb) and gb >= 0):
        raise InputError(
            f"{MAX_GB_ENV}={raw!r} is not a size; give the cache's cap in gigabytes (e.g. 4), "
            "or 0 or none for no cap"
        )
    return None if gb == 0 else int(gb * 1e9)


def cache_dir(*, writable: bool = True) -> Path:
    """Directory of the on-disk cache.

    ``$LFMLOC_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/lfmloc`` or
    ``~/.cache/lfmloc``. It need not exist (it is created by the first write).

    Parameters
    ----------
    writable : bool
        Also refuse a folder that cannot be written (the check every computation that
        caches makes before it starts); False for only looking at the cache.

    Raises
    ------
    InputError
        When the path is a file (or lies under one), when ``writable`` and the folder (or
        the nearest existing folder above it) cannot be written, or when
        ``$LFMLOC_CACHE_MAX_GB`` is not a size (:func:`max_bytes`).
    """
    env = os.environ.get("LFMLOC_CACHE_DIR")
    if env:
        path = Path(env)
        fix = "point LFMLOC_CACHE_DIR at a writable folder (it is created if missing)"
    else:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        path = Path(base) / "lfmloc"
        fix = "set LFMLOC_CACHE_DIR to a writable folder (it is created if missing)"
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        where = "is a file" if existing == path else f"lies under the file {existing}"
        raise InputError(f"the model cache {path} {where}, not a folder; {fix}")
    if writable and not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(
            f"the model cache {path} cannot be written (no write permission in {existing}); {fix}"
        )
    max_bytes()
    return path


@functools.lru_cache(maxsize=8)
def source_digest(*modules: str) -> str:
    """A hash of the code of lfmloc ``modules`` (paths relative to the package, e.g.
    ``"forward/build.py"``): part of every cache key, so that any change to the code that
    computes an entry invalidates it, without a version number to remember. Docstrings and
    comments do not count (the hash is of the syntax tree without them)."""
    root = Path(__file__).parent
    h = hashlib.sha256()
    for m in modules:
        tree = ast.parse((root / m).read_text())
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (
                isinstance(body, list)
                and body
                and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)
            ):
                node.body = body[1:] or [ast.Pass()]
        h.update(ast.dump(tree).encode())
    return h.hexdigest()[:16]


def entry_key(payload: dict[str, Any]) -> str:
    """Stable 32-hex-digit name of a cache entry from a JSON-serialisable ``payload``."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:32]


def mark_used(path: Path) -> None:
    """Record that this process uses the entry at ``path``: its use time is now (both file
    times set), and :func:`apply_cap` keeps it while this process runs. A reader that loads
    an entry itself (not through :func:`load_array`) calls this after a hit."""
    _IN_USE.add(os.path.abspath(path))
    try:
        os.utime(path)
    except OSError:  # a read-only cache: the use time is not recorded, the entry still read
        pass


def load_array(path: Path, key: str) -> np.ndarray | None:
    """The ``patterns`` array stored at ``path`` under ``key``; None if absent or unreadable.
    A hit is recorded as a use (:func:`mark_used`)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["key"]) != key:
                return None
            arr = f["patterns"]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    mark_used(path)
    return arr


def write_atomically(path: Path, write: Callable[[Path], None], suffix: str = ".npz") -> None:
    """``write(tmp)`` a cache entry to a temporary file beside ``path``, then rename it
    (:func:`lfmloc.io.write_atomically`); then hold the cache to its cap (:func:`apply_cap`),
    the new entry kept.

    A full disk or a folder that became unwritable is not an error: the entry is simply
    not cached (it only costs speed).
    """
    try:
        _write_file_atomically(path, lambda tmp: write(Path(tmp)), suffix)
    except OSError:
        return
    _IN_USE.add(os.path.abspath(path))
    try:
        _after_write(path.stat().st_size)
    except OSError:  # measuring or evicting failed: the cache is only larger than its cap
        pass


def save_array(path: Path, key: str, arr: np.ndarray) -> None:
    """Store ``arr`` at ``path`` under ``key`` (:func:`write_atomically`)."""
    write_atomically(path, lambda tmp: np.savez(tmp, key=np.array(key), patterns=arr))


class CacheEntry(NamedTuple):
    """One file of the cache: where it is, its size (bytes), and when it was last used
    (seconds since the epoch: the later of its access and modification times)."""

    path: Path
    n_bytes: int
    used_s: float


def entries() -> list[CacheEntry]:
    """The files in the cache's own sub-folders (:data:`KINDS`), oldest used first;
    temporary files of writes under way are left out."""
    root = cache_dir(writable=False)
    out = []
    for kind in KINDS:
        d = root / kind
        if not d.is_dir():
            continue
        for f in d.rglob("*"):
            if f.name.startswith((TEMP_PREFIX, ".")):
                continue
            try:
                st = f.stat()
            except OSError:  # deleted meanwhile (another process' eviction)
                continue
            if os.path.isfile(f):
                out.append(CacheEntry(f, st.st_size, max(st.st_atime, st.st_mtime)))
    out.sort(key=lambda e: e.used_s)
    return out


def apply_cap(cap_bytes: int | None = None) -> int:
    """Delete the least recently used entries until the cache holds at most ``cap_bytes``
    (default :func:`max_bytes`; None: nothing deleted); returns the bytes freed.

    Entries this process has read or written are kept even if the cache stays above the
    cap (the build under way may need them again); so are files outside :data:`KINDS`.
    """
    cap = max_bytes() if cap_bytes is None else cap_bytes
    found = entries()
    total = sum(e.n_bytes for e in found)
    freed = 0
    if cap is not None:
        for e in found:
            if total - freed <= cap:
                break
            if os.path.abspath(e.path) in _IN_USE:
                continue
            try:
                e.path.unlink()
            except FileNotFoundError:  # evicted meanwhile by another process
                pass
            freed += e.n_bytes
    _USAGE[str(cache_dir(writable=False))] = (total - freed, time.monotonic())
    return freed


def _after_write(n_bytes: int) -> None:
    """Hold the cache to its cap after an entry of ``n_bytes`` was written, measuring it
    again only when needed (:data:`RESCAN_S`)."""
    cap = max_bytes()
    if cap is None:
        return
    root = str(cache_dir(writable=False))
    last, at = _USAGE.get(root, (None, 0.0))
    if last is not None and time.monotonic() - at < RESCAN_S and last + n_bytes <= cap:
        _USAGE[root] = (last + n_bytes, at)
        return
    apply_cap(cap)


@dataclass(frozen=True)
class CacheInfo:
    """What the cache holds: its directory, files and bytes per sub-folder, and its cap.

    ``max_bytes``: the size cap (:func:`max_bytes`, bytes), None for no cap; it holds
    lfmloc's own sub-folders (:data:`KINDS`), whose bytes :attr:`capped_bytes` sums.
    """

    path: Path
    files: dict[str, int]
    bytes: dict[str, int]
    max_bytes: int | None = None

    @property
    def n_files(self) -> int:
        return sum(self.files.values())

    @property
    def n_bytes(self) -> int:
        return sum(self.bytes.values())

    @property
    def capped_bytes(self) -> int:
        """Bytes of the entries the cap holds (lfmloc's own sub-folders)."""
        return sum(b for kind, b in self.bytes.items() if kind in KINDS)

    def table(self) -> str:
        """One line per kind of entry, a total (sizes in MB), and the cap and its use."""
        lines = [f"cache: {self.path}"]
        for kind in sorted(self.files):
            mb = self.bytes[kind] / 1e6
            lines.append(f"  {kind:<12} {self.files[kind]:>6} files {mb:>10.1f} MB")
        lines.append(f"  {'total':<12} {self.n_files:>6} files {self.n_bytes / 1e6:>10.1f} MB")
        used = self.capped_bytes / 1e9
        if self.max_bytes is None:
            lines.append(f"cap: none ({MAX_GB_ENV}); {used:.2f} GB used")
        else:
            cap = self.max_bytes / 1e9
            lines.append(
                f"cap: {cap:.2f} GB ({MAX_GB_ENV}; 0 or none: no cap); {used:.2f} GB used "
                f"({100 * used / cap:.0f}%), least recently used entries evicted beyond it"
            )
        return "\n".join(lines)


def info() -> CacheInfo:
    """Files and bytes in the cache, per sub-folder, and its cap (:func:`max_bytes`)."""
    root = cache_dir(writable=False)
    files: dict[str, int] = {}
    sizes: dict[str, int] = {}
    if root.is_dir():
        for sub in sorted(p for p in root.iterdir() if p.is_dir()):
            n = b = 0
            for f in sub.rglob("*"):
                try:
                    if f.is_file():
                        b += f.stat().st_size
                        n += 1
                except OSError:  # deleted meanwhile (another process' eviction)
                    continue
            files[sub.name] = n
            sizes[sub.name] = b
    return CacheInfo(root, files, sizes, max_bytes())


def clear(kinds: tuple[str, ...] | None = None) -> int:
    """Delete the cache's entries (all, or only the given sub-folders); returns bytes freed.

    Only lfmloc's own sub-folders (:data:`KINDS`) are removed, never other
    files a user may have put in the directory.
    """
    root = cache_dir()
    before = info()
    for kind in KINDS if kinds is None else kinds:
        d = root / kind
        if d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
    _USAGE.pop(str(root), None)
    after = info()
    return before.n_bytes - after.n_bytes
