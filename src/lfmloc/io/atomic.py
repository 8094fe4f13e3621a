"""Writing files atomically, and refusing outputs that cannot be written before work starts.

A reader, or an interrupted run, sees the old file or the whole new one, never a part: every
writer of :mod:`lfmloc.io` (and the pattern cache, :mod:`lfmloc.cache`) writes a temporary
file beside its target and moves it into place.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

from ..errors import InputError

__all__ = [
    "TEMP_PREFIX",
    "check_not_an_input",
    "check_writable",
    "check_outputs",
    "default_file_mode",
    "write_atomically",
    "write_bytes",
]

#: The name of every temporary file :func:`write_atomically` writes begins with this (a
#: hidden file): readers of a folder, and the cache's eviction, pass over it.
TEMP_PREFIX = ".lfmloc-tmp-"


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_not_an_input(path: str | Path, inputs: Iterable[str | Path | None]) -> None:
    """Refuse an output that is one of a command's inputs, or lies inside an input folder
    (a folder of frames, an OME-Zarr store), whatever ``--force`` says: writing it would
    destroy what the user gave.

    Parameters
    ----------
    path : str or Path
        The output.
    inputs : iterable of str, Path or None
        The command's input files and folders (None entries are skipped).

    Raises
    ------
    InputError
        Naming the output and the input it would overwrite.

    Examples
    --------
    >>> check_not_an_input("cells.csv", ["raw.tif", None])
    >>> check_not_an_input("raw.tif", ["raw.tif"])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    lfmloc.errors.InputError: raw.tif is also an input of this command; ...
    """
    out = Path(path)
    for given in inputs:
        if given is None or str(given) == "":
            continue
        src = Path(given)
        if _same_file(out, src):
            raise InputError(
                f"{out} is also an input of this command; give the output another name "
                "(--force never overwrites an input)"
            )
        if src.is_dir() and out.resolve().is_relative_to(src.resolve()):
            raise InputError(
                f"{out} lies inside the input folder {src}; write the outputs elsewhere"
            )


def check_writable(
    path: str | Path, overwrite: bool, *, inputs: Iterable[str | Path | None] = ()
) -> Path:
    """Refuse an output that cannot be written, before any work is done.

    An existing file is refused unless ``overwrite``; a directory, a path
    under a file, a folder without write permission, or one of the command's
    ``inputs`` (:func:`check_not_an_input`) always are. Nothing is created.
    """
    path = Path(path)
    check_not_an_input(path, inputs)
    if path.is_dir():
        raise InputError(f"{path} is a directory; give a file name for this output")
    if path.exists() and not overwrite:
        raise InputError(f"{path} exists; choose another output or pass --force to overwrite it")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"cannot write {path}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise InputError(f"cannot write {path}: no write permission in {parent}")
    return path


def check_outputs(
    paths: Iterable[str | Path], overwrite: bool, *, inputs: Iterable[str | Path | None] = ()
) -> list[Path]:
    """:func:`check_writable` for every output of a command (none of them one of its
    ``inputs``), and no name given twice."""
    inputs = list(inputs)
    out = [check_writable(p, overwrite, inputs=inputs) for p in paths]
    seen: set[Path] = set()
    for p in out:
        r = p.resolve()
        if r in seen:
            raise InputError(f"{p} is named for two outputs; give each output its own name")
        seen.add(r)
    return out


def default_file_mode() -> int:
    """The permission bits a new file gets under the process' umask (``0o666 & ~umask``):
    what a file moved into place from a private temporary file is given."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def write_atomically(path: str | Path, write: Callable[[str], None], suffix: str = ".tmp") -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then move it into place with
    the usual permissions (:func:`default_file_mode`).

    Parameters
    ----------
    path : str or Path
        The file to write; its folder is created if needed.
    write : callable
        Writes the whole file to the path (str) it is given.
    suffix : str
        The temporary file's suffix (``".npz"`` for :func:`numpy.savez`, which adds it
        otherwise; ``".tif.tmp"`` for a TIFF).

    Raises
    ------
    OSError
        When the folder cannot be created or the file written; the temporary file is
        removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=TEMP_PREFIX, suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes(path: str | Path, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically: a reader (or an interrupted run) sees the old
    file or the whole new one, never a part. Refused (:func:`check_writable`) before
    anything is written."""
    path = check_writable(path, overwrite)
    payload = bytes(data)
    write_atomically(path, lambda tmp: Path(tmp).write_bytes(payload))
    return path
