"""JSON sidecars: valid JSON of results holding NaN, numpy values and paths, written
atomically; read with one-line errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .atomic import check_writable, write_atomically

__all__ = ["json_safe", "dumps", "write_json", "read_json"]


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN and infinities as None and numpy scalars and arrays as plain
    Python, so that :func:`json.dumps` writes valid JSON."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps(obj: Any) -> str:
    """Valid JSON text of ``obj`` (:func:`json_safe`), indented."""
    return json.dumps(json_safe(obj), indent=2, allow_nan=False)


def write_json(path: str | Path, obj: Any, *, overwrite: bool = False) -> Path:
    """Write ``obj`` as valid JSON (NaN as null), atomically."""
    path = check_writable(path, overwrite)
    text = (dumps(obj) + "\n").encode()
    write_atomically(path, lambda tmp: Path(tmp).write_bytes(text))
    return path


def read_json(path: str | Path) -> Any:
    """Read a JSON file; one-line errors naming the file."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist")
    if path.is_dir():
        raise InputError(f"{path} is a directory, not a JSON file")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"{path} is not valid JSON ({exc})") from None
