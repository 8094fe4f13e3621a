"""Cells tables in the formats of single-molecule localization tools.

``cells.csv`` (from ``lfmloc localize``; ``truth.csv`` from ``lfmloc simulate``
has the same position columns) is turned into

* a **ThunderSTORM** results table (:func:`thunderstorm_csv`), the CSV that
  ThunderSTORM's *Import results* reads, and
* a **DECODE** emitter set in HDF5 (:func:`decode_h5_bytes`), laid out as
  DECODE's ``EmitterSet.save("....h5")`` writes it, so that
  ``decode.generic.emitter.EmitterSet.load`` reads it back.

The functions here build the file's content from the table's columns and touch
no file (:func:`write_export` hands the bytes to :func:`lfmloc.io.write_bytes`,
which writes them atomically and never over an existing file without
``overwrite``).

Units and numbering
-------------------
Both tools work in nanometres: every length is converted from um by an exact
decimal shift (:func:`um_to_nm`), so the text ``12.3456`` in ``cells.csv``
becomes ``12345.6`` nm, not the ``12345.599999999999`` of a float product.
Positions stay in lfmloc's specimen frame (origin on the optical axis,
``z > 0`` deeper; see the README's conventions): they are not shifted to a
corner, so ``x`` and ``y`` can be negative. Brightness (detected photons) is
the intensity in photons. Rows keep the order of ``cells.csv``.

ThunderSTORM numbers frames and molecules from 1 (its frame is ImageJ's slice
number, and its importer adds ``starting frame - 1`` = 0 to the frame column
by default), so the ThunderSTORM ``frame`` is lfmloc's 0-based ``frame`` + 1
(1 for a single-frame table) and ``id`` is the row number from 1. DECODE is
0-based: its ``frame_ix`` is lfmloc's ``frame`` (0 for a single frame) and
``id`` the row number from 0.

A table without the standard errors (``localize --no-refine`` or ``--paper``,
or a ``truth.csv``) is exported with NaN uncertainties and a warning.
"""

from __future__ import annotations

import csv
import io as _io
import math
import warnings
from decimal import Decimal
from pathlib import Path

import numpy as np

from . import __version__
from . import io as lio
from .errors import InputError, LfmlocError

__all__ = [
    "FORMATS",
    "CELL_COLUMNS",
    "SIGMA_COLUMNS",
    "THUNDERSTORM_COLUMNS",
    "check_cells",
    "um_to_nm",
    "thunderstorm_columns",
    "thunderstorm_csv",
    "require_h5py",
    "decode_h5_bytes",
    "write_export",
]

#: The formats :func:`write_export` writes, and the file names each accepts.
FORMATS = {"thunderstorm": (".csv",), "decode": (".h5", ".hdf5")}
#: The columns a cells table must have.
CELL_COLUMNS = ("x_um", "y_um", "z_um", "brightness")
#: The standard errors, NaN (with a warning) where a table lacks them.
SIGMA_COLUMNS = ("x_sig_um", "y_sig_um", "z_sig_um", "brightness_sig")
#: ThunderSTORM's column labels, in the order written.
THUNDERSTORM_COLUMNS = (
    "id",
    "frame",
    "x [nm]",
    "y [nm]",
    "z [nm]",
    "intensity [photon]",
    "uncertainty_xy [nm]",
    "uncertainty_z [nm]",
)
_FORMATS_HINT = "pip install 'lfmloc[formats]'"


def check_cells(table: dict[str, np.ndarray], source: str = "the table") -> dict[str, np.ndarray]:
    """A cells table checked and completed for export.

    Parameters
    ----------
    table : dict of str to ndarray
        Columns as :func:`lfmloc.io.read_table` returns them: ``x_um, y_um, z_um``
        (um), ``brightness`` (detected photons), optionally ``frame`` (0-based)
        and the standard errors ``x_sig_um, y_sig_um, z_sig_um`` (um) and
        ``brightness_sig`` (photons).
    source : str
        What to call the table in messages (its file name).

    Returns
    -------
    dict of str to ndarray
        The same columns, with ``frame`` as int64 (0 where the table has none) and
        every standard error present (NaN where the table has none, with a
        :class:`UserWarning` naming them).

    Raises
    ------
    InputError
        A column of :data:`CELL_COLUMNS` is missing, a position or a brightness is
        not finite, or a frame is not a whole number >= 0.

    Examples
    --------
    >>> import numpy as np, warnings
    >>> t = {"x_um": np.array([1.5]), "y_um": np.array([-2.0]), "z_um": np.array([3.0]),
    ...      "brightness": np.array([4e4])}
    >>> with warnings.catch_warnings():
    ...     warnings.simplefilter("ignore")
    ...     cells = check_cells(t)
    >>> cells["frame"], bool(np.isnan(cells["x_sig_um"][0]))
    (array([0]), True)
    """
    header = list(table)
    missing = [c for c in CELL_COLUMNS if c not in table]
    if missing:
        raise InputError(
            f"{source} is not a cells table (lfmloc localize's cells.csv): it lacks "
            f"{', '.join(missing)}; it has {', '.join(header) or 'no columns'}"
        )
    n = len(table["x_um"])
    out = {k: np.asarray(v, dtype=float) for k, v in table.items()}
    for name in CELL_COLUMNS:
        bad = np.flatnonzero(~np.isfinite(out[name]))
        if bad.size:
            raise InputError(
                f"{source} row {bad[0] + 1}: {name} = {out[name][bad[0]]!r} is not finite"
            )
    if "frame" in out:
        f = out["frame"]
        bad = np.flatnonzero(~(np.isfinite(f) & (f >= 0) & (f == np.round(f))))
        if bad.size:
            raise InputError(
                f"{source} row {bad[0] + 1}: frame = {f[bad[0]]!r} is not a whole number >= 0"
            )
        out["frame"] = f.astype(np.int64)
    else:
        out["frame"] = np.zeros(n, dtype=np.int64)
    absent = [c for c in SIGMA_COLUMNS if c not in out]
    if absent:
        warnings.warn(
            f"{source} has no {', '.join(absent)}: their uncertainties are written as NaN "
            "(lfmloc localize writes them unless run with --no-refine or --paper)",
            UserWarning,
            stacklevel=2,
        )
        for c in absent:
            out[c] = np.full(n, np.nan)
    return out


def um_to_nm(values_um) -> np.ndarray:
    """Lengths in um as nm, by shifting the decimal point of each value's shortest text.

    ``float(Decimal(repr(v)).scaleb(3))``: the nm value is the double nearest to
    exactly 1000 times the number the um value prints as, so a value read from
    ``cells.csv`` converts without the last-digit noise of ``v * 1000``. NaN and
    infinities stay as they are.

    Parameters
    ----------
    values_um : array_like
        Lengths (um).

    Returns
    -------
    ndarray of float64
        The same lengths (nm), same shape.

    Examples
    --------
    >>> 12.3456 * 1000
    12345.599999999999
    >>> um_to_nm([12.3456, -0.1, float("nan")])
    array([12345.6,  -100. ,     nan])
    """
    a = np.asarray(values_um, dtype=float)
    out = np.array(
        [
            float(Decimal(repr(float(v))).scaleb(3)) if math.isfinite(v) else float(v) * 1000
            for v in a.ravel()
        ],
        dtype=float,
    ).reshape(a.shape)
    return out


def thunderstorm_columns(cells: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The columns of a ThunderSTORM results table, keyed by their labels.

    Parameters
    ----------
    cells : dict of str to ndarray
        A table from :func:`check_cells`.

    Returns
    -------
    dict of str to ndarray
        :data:`THUNDERSTORM_COLUMNS`: ``id`` (the row, from 1), ``frame`` (lfmloc's
        ``frame`` + 1: ThunderSTORM counts frames from 1), ``x [nm]``, ``y [nm]``,
        ``z [nm]``, ``intensity [photon]`` (the brightness), ``uncertainty_xy [nm]``
        (the root mean square of the x and y standard errors,
        ``sqrt((x_sig**2 + y_sig**2) / 2)``: ThunderSTORM has one lateral
        uncertainty) and ``uncertainty_z [nm]`` (the z standard error).

    Examples
    --------
    >>> import numpy as np
    >>> one = lambda v: np.array([v])
    >>> cells = {"x_um": one(1.5), "y_um": one(-2.0), "z_um": one(3.0), "brightness": one(4e4),
    ...          "frame": np.array([0]), "x_sig_um": one(0.03), "y_sig_um": one(0.04),
    ...          "z_sig_um": one(0.1), "brightness_sig": one(200.0)}
    >>> ts = thunderstorm_columns(cells)
    >>> int(ts["frame"][0]), float(ts["x [nm]"][0]), round(float(ts["uncertainty_xy [nm]"][0]), 3)
    (1, 1500.0, 35.355)
    """
    n = len(cells["x_um"])
    sx, sy = um_to_nm(cells["x_sig_um"]), um_to_nm(cells["y_sig_um"])
    cols = (
        np.arange(1, n + 1, dtype=np.int64),
        np.asarray(cells["frame"], dtype=np.int64) + 1,
        um_to_nm(cells["x_um"]),
        um_to_nm(cells["y_um"]),
        um_to_nm(cells["z_um"]),
        np.asarray(cells["brightness"], dtype=float),
        np.sqrt((sx**2 + sy**2) / 2),
        um_to_nm(cells["z_sig_um"]),
    )
    return dict(zip(THUNDERSTORM_COLUMNS, cols, strict=True))


def _java_number(v) -> str:
    """A number as text that Java's ``Double.parseDouble`` (ThunderSTORM's reader) and
    Python's ``float`` both read back to the same double."""
    if isinstance(v, int | np.integer):
        return str(int(v))
    v = float(v)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "Infinity" if v > 0 else "-Infinity"
    return repr(v)


def thunderstorm_csv(cells: dict[str, np.ndarray]) -> str:
    """The text of a ThunderSTORM results table (CSV) of ``cells``.

    The header is quoted as ThunderSTORM writes it (``"x [nm]"``: name and unit);
    values are unquoted, lossless (shortest round-trip text), NaN as ``NaN``.
    Columns: :func:`thunderstorm_columns`.

    Examples
    --------
    >>> import numpy as np
    >>> one = lambda v: np.array([v])
    >>> cells = {"x_um": one(1.5), "y_um": one(-2.0), "z_um": one(3.0), "brightness": one(4e4),
    ...          "frame": np.array([0]), "x_sig_um": one(np.nan), "y_sig_um": one(np.nan),
    ...          "z_sig_um": one(np.nan), "brightness_sig": one(np.nan)}
    >>> header, row = thunderstorm_csv(cells).splitlines()
    >>> header[:39]
    '"id","frame","x [nm]","y [nm]","z [nm]"'
    >>> row
    '1,1,1500.0,-2000.0,3000.0,40000.0,NaN,NaN'
    """
    cols = thunderstorm_columns(cells)
    buf = _io.StringIO()
    csv.writer(buf, quoting=csv.QUOTE_ALL, lineterminator="\n").writerow(cols)
    for row in zip(*cols.values(), strict=True):
        buf.write(",".join(_java_number(v) for v in row) + "\n")
    return buf.getvalue()


def require_h5py():
    """The :mod:`h5py` module, or a one-line :class:`LfmlocError` saying how to get it."""
    try:
        import h5py
    except ImportError:
        raise LfmlocError(
            f"writing DECODE's HDF5 needs h5py, which is not installed; {_FORMATS_HINT}"
        ) from None
    return h5py


def decode_h5_bytes(cells: dict[str, np.ndarray], *, source: str | None = None) -> bytes:
    """The bytes of an HDF5 file holding ``cells`` as a DECODE emitter set.

    The layout is that of DECODE's ``EmitterSet.save`` to ``.h5``, so DECODE's
    ``EmitterSet.load`` reads it:

    * group ``meta``, attribute ``xy_unit = "nm"`` (DECODE knows ``"px"`` and
      ``"nm"`` only; its ``z`` is always nm). DECODE also stores ``px_size`` there;
      positions here are in the specimen, not on a camera, so none is written
      (DECODE's ``xyz_px`` is then unavailable, ``xyz_nm`` works);
    * group ``decode``, attribute ``written_by`` (DECODE keeps its version there);
    * group ``data``: ``xyz`` (n, 3) and ``xyz_sig`` (n, 3) in nm, ``phot`` and
      ``phot_sig`` (n,) in photons, ``frame_ix`` (n,) int64 from 0 and ``id``
      (n,) int64, the row from 0; each dataset has a ``unit`` attribute. Unknown
      errors are NaN arrays of full shape (DECODE writes an empty dataset when all
      are unknown; its loader reads both). DECODE's optional ``prob``, ``bg`` and
      Cramer-Rao datasets are not written (its loader fills them in);
    * group ``lfmloc`` (ignored by DECODE): attributes ``lfmloc_version``,
      ``source``, ``z_unit``, ``phot_unit``, ``frame_ix_base``, ``coordinates``,
      ``sig``, and a dataset per remaining column of the table (``score``,
      ``explained``, ``model_radius_um``, ``split_*_um``, ...; units in their
      names), so nothing of ``cells.csv`` is lost.

    Values are float64 (DECODE computes in float32; it reads either).

    Parameters
    ----------
    cells : dict of str to ndarray
        A table from :func:`check_cells`.
    source : str, optional
        The table's file name, recorded in ``lfmloc/source``.

    Raises
    ------
    LfmlocError
        :mod:`h5py` is not installed (``pip install 'lfmloc[formats]'``).
    """
    h5py = require_h5py()
    n = len(cells["x_um"])
    xyz = np.column_stack([um_to_nm(cells[c]) for c in ("x_um", "y_um", "z_um")]).reshape(n, 3)
    sig = np.column_stack([um_to_nm(cells[c]) for c in ("x_sig_um", "y_sig_um", "z_sig_um")])
    data = {
        "xyz": (xyz, "nm"),
        "xyz_sig": (sig.reshape(n, 3), "nm"),
        "phot": (np.asarray(cells["brightness"], dtype=float), "photon"),
        "phot_sig": (np.asarray(cells["brightness_sig"], dtype=float), "photon"),
        "frame_ix": (np.asarray(cells["frame"], dtype=np.int64), "frame, from 0"),
        "id": (np.arange(n, dtype=np.int64), "row of the table, from 0"),
    }
    done = set(CELL_COLUMNS) | set(SIGMA_COLUMNS) | {"frame"}
    buf = _io.BytesIO()
    with h5py.File(buf, "w") as f:
        f.create_group("meta").attrs["xy_unit"] = "nm"
        f.create_group("decode").attrs["written_by"] = f"lfmloc {__version__}"
        g = f.create_group("data")
        for name, (values, unit) in data.items():
            g.create_dataset(name, data=values).attrs["unit"] = unit
        extra = f.create_group("lfmloc")
        extra.attrs.update(
            {
                "lfmloc_version": __version__,
                "source": "" if source is None else str(source),
                "z_unit": "nm",
                "phot_unit": "photon",
                "frame_ix_base": 0,
                "coordinates": "lfmloc specimen frame: x along sensor columns, y along rows, "
                "origin on the optical axis, z = 0 at the native object plane, z > 0 deeper",
                "sig": "standard errors from the fit's covariance; NaN where the table had none",
            }
        )
        for name, values in cells.items():
            if name not in done:
                extra.create_dataset(name, data=np.asarray(values, dtype=float))
    return buf.getvalue()


def write_export(
    path: str | Path,
    cells: dict[str, np.ndarray],
    to: str,
    *,
    overwrite: bool = False,
    source: str | None = None,
) -> Path:
    """Write ``cells`` (from :func:`check_cells`) to ``path`` in format ``to``.

    Parameters
    ----------
    path : str or Path
        The file: ``.csv`` for ``"thunderstorm"``, ``.h5`` or ``.hdf5`` for ``"decode"``.
    cells : dict of str to ndarray
    to : {"thunderstorm", "decode"}
    overwrite : bool
        Replace an existing file (otherwise refused, untouched).
    source : str, optional
        The table's file name, recorded in the HDF5 file.

    Returns
    -------
    Path
        The file written, atomically (:func:`lfmloc.io.write_bytes`).
    """
    if to not in FORMATS:
        raise InputError(f"unknown export format {to!r}; choose one of {', '.join(FORMATS)}")
    path = Path(path)
    if path.suffix.lower() not in FORMATS[to]:
        raise InputError(
            f"{path}: the {to} format is written as {' or '.join(FORMATS[to])}; name the file so"
        )
    lio.check_writable(path, overwrite)
    if to == "thunderstorm":
        data = thunderstorm_csv(cells).encode()
    else:
        data = decode_h5_bytes(cells, source=source)
    return lio.write_bytes(path, data, overwrite=overwrite)
