"""The cells and their traces as a Neurodata Without Borders (NWB) file.

:func:`write_nwb` writes what ``lfmloc traces`` finds into one NWB 2 file (HDF5, through
``pynwb``; ``pip install 'lfmloc[nwb]'``), laid out as NWB readers expect optical
physiology:

* ``general/devices/light-field microscope``: a ``Device`` whose description is the
  optics (objective magnification and NA, microlens pitch and focal length, camera pixel);
* ``general/optophysiology/light_field_volume``: the ``ImagingPlane``, here the volume the
  cells were localized in (x along the sensor's columns, y along its rows, z from the
  native object plane, > 0 deeper: lfmloc's specimen frame, um), with an
  ``OpticalChannel`` at the emission wavelength (nm) and the voxel grid of the cells'
  masks (``origin_coords``, ``grid_spacing``, micrometers);
* ``processing/ophys/ImageSegmentation/cells``: the ``PlaneSegmentation``, one row per
  cell whose id is the id of ``cells.csv``; the positions and everything else of
  ``cells.csv`` as columns (``x_um``, ``y_um``, ``z_um``, their standard errors
  ``x_sig_um``..., ``brightness`` in photons per frame, ...), and, because NWB requires
  a mask for each ROI, a ``voxel_mask``: the voxels of the grid whose centres lie within
  the cell's radius of its fitted centre (weight 1; the positions themselves are the
  columns, the mask only as fine as the grid);
* ``processing/ophys/Fluorescence/traces``: a ``RoiResponseSeries`` of shape
  (frames, cells), detected photons per frame (unit ``photons``), ``rate`` the frame
  rate, starting at 0 s; a frame that could not be used is a row of NaN;
* ``processing/ophys/DfOverF/dff``: the same for ΔF/F (unit ``n.a.``);
* ``processing/ophys/Deconvolved/spikes`` (when spikes are given, ``lfmloc traces
  --spikes``): a ``RoiResponseSeries`` in a ``Fluorescence`` container named
  ``Deconvolved``, the same shape, each frame's inferred spike in photons (0 where
  none, NaN in a frame that failed; :mod:`lfmloc.traces.spikes`; the settings and
  each cell's decay, noise and least spike size are in ``notes``).

The file is written beside its destination and moved into place when complete (an
interrupted run leaves no partial file), and an existing file is refused unless
``overwrite``.
"""

from __future__ import annotations

import json
import os
import tempfile
import uuid
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, fields
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import InputError
from ..io import check_writable, default_file_mode, json_safe

__all__ = [
    "write_nwb",
    "check_nwb_output",
    "VOXEL_UM",
    "SessionMetadata",
    "SubjectMetadata",
    "session_metadata",
    "read_session_metadata",
]

#: Spacing of the voxel grid of the cells' masks (um): fine enough to show a cell of radius
#: 5 um as a ball of some 65 voxels, coarse enough to keep the masks small.
VOXEL_UM = 2.0

#: The columns of ``cells`` every cell must have (um).
POSITION_COLUMNS = ("x_um", "y_um", "z_um")

#: Descriptions of the columns ``lfmloc traces`` writes (others get a generic one).
COLUMN_DOCS = {
    "x_um": "fitted x of the cell's centre (um; along the sensor's columns, 0 on the axis)",
    "y_um": "fitted y of the cell's centre (um; along the sensor's rows, 0 on the axis)",
    "z_um": "fitted depth of the cell's centre (um; from the native object plane, > 0 deeper)",
    "x_sig_um": "standard error of x_um (um)",
    "y_sig_um": "standard error of y_um (um)",
    "z_sig_um": "standard error of z_um (um), with the instrument's shared depth error",
    "brightness": "detected photons per frame of the cell in the summary image",
    "brightness_sig": "standard error of brightness (photons per frame)",
    "score": "the detection's response relative to the strongest",
    "explained": "fraction of the summary image's signal the cell's model explains",
    "model_radius_um": "radius of the cell's model (um); the voxel mask is the ball of it",
    "on_sensor": "fraction of the cell's light that falls on the sensor",
    "edge": "1: a cell at the sensor's edge, its trace not reliably demixed (lfmloc.traces.edge)",
}


#: The session description NWB requires, when none is given.
PLACEHOLDER_DESCRIPTION = "lfmloc traces (placeholder: no session description was given)"


@dataclass(frozen=True)
class SubjectMetadata:
    """The animal of an NWB session (``pynwb.file.Subject``; DANDI requires one).

    ``age`` is ISO 8601 duration text (``"P90D"``: 90 days), ``sex`` one of
    ``"M"``, ``"F"``, ``"U"``, ``"O"``, ``species`` a Latin binomial
    (``"Danio rerio"``) or an NCBI taxonomy link.
    """

    subject_id: str
    species: str | None = None
    sex: str | None = None
    age: str | None = None
    description: str | None = None
    genotype: str | None = None
    strain: str | None = None
    weight: str | None = None


@dataclass(frozen=True)
class SessionMetadata:
    """What an archive wants to know of a session, beside the data (NWB's file fields)."""

    session_description: str | None = None
    experimenter: tuple[str, ...] = ()
    institution: str | None = None
    lab: str | None = None
    keywords: tuple[str, ...] = ()
    experiment_description: str | None = None
    session_id: str | None = None
    subject: SubjectMetadata | None = None


def _text_fields(d: dict, cls: type, what: str) -> dict:
    """``d``'s keys checked against ``cls``'s fields (one-line errors)."""
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise InputError(
            f"{what}: unknown key(s) {', '.join(unknown)}; the keys are {', '.join(names)}"
        )
    out = {}
    for k, v in d.items():
        if k in ("experimenter", "keywords"):
            v = [v] if isinstance(v, str) else v
            if not isinstance(v, list | tuple) or not all(isinstance(x, str) for x in v):
                raise InputError(f"{what}: {k} must be text or a list of text (got {v!r})")
            out[k] = tuple(v)
        elif k == "subject":
            continue
        elif v is not None and not isinstance(v, str):
            raise InputError(f"{what}: {k} must be text (got {type(v).__name__} {v!r})")
        else:
            out[k] = v
    return out


def session_metadata(
    value: SessionMetadata | dict[str, Any] | None, what: str = "session metadata"
) -> SessionMetadata | None:
    """A :class:`SessionMetadata` from itself, a dict in NWB conversion tools' layout
    (``session_description``, ``experimenter``, ..., ``subject: {subject_id, species,
    sex, age, ...}``) or None; unknown keys and wrong types are refused in one line."""
    if value is None or isinstance(value, SessionMetadata):
        return value
    if not isinstance(value, dict):
        raise InputError(
            f"{what} must be a dict or a SessionMetadata (got {type(value).__name__}); "
            "read a file with read_session_metadata(path)"
        )
    d = dict(value.get("NWBFile", value)) if isinstance(value.get("NWBFile"), dict) else dict(value)
    subject = value.get("Subject", d.get("subject"))
    d.pop("Subject", None)
    kw = _text_fields(d, SessionMetadata, what)
    if subject is not None:
        if not isinstance(subject, dict):
            raise InputError(f"{what}: subject must be a mapping (got {subject!r})")
        sub = _text_fields(dict(subject), SubjectMetadata, f"{what}, subject")
        if not sub.get("subject_id"):
            raise InputError(f"{what}: the subject needs a subject_id")
        kw["subject"] = SubjectMetadata(**sub)
    return SessionMetadata(**kw)


def read_session_metadata(path: str | Path) -> SessionMetadata:
    """:func:`session_metadata` of a JSON or YAML file (``.yaml``/``.yml``: needs PyYAML)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise InputError(f"cannot read the session metadata {p}: {exc.strerror}") from None
    if p.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise InputError(
                f"{p} is YAML but PyYAML is not installed; pip install pyyaml, or give JSON"
            ) from None
        try:
            d = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise InputError(f"{p} is not valid YAML: {str(exc).splitlines()[0]}") from None
    else:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{p} is not valid JSON: {exc}") from None
    out = session_metadata(d if d is not None else {}, str(p))
    assert out is not None
    return out


def _pynwb():
    try:
        import pynwb
    except ImportError:
        raise InputError("writing NWB needs pynwb: pip install 'lfmloc[nwb]'") from None
    return pynwb


def check_nwb_output(
    path: str | Path | None, overwrite: bool, *, inputs: Iterable[str | Path | None] = ()
) -> Path | None:
    """Before any work: that pynwb is installed and ``path`` can be written, and is none of
    the run's ``inputs`` (None: no NWB output, nothing checked). One-line
    :class:`InputError` otherwise."""
    if path is None:
        return None
    _pynwb()
    return check_writable(path, overwrite, inputs=inputs)


def _voxel_masks(
    pos: np.ndarray, radius: np.ndarray, voxel_um: float
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The grid's origin (um, x y z) and each cell's voxels ``(x, y, z, weight)``: the
    voxel centres within the cell's radius of its centre, at least the nearest voxel."""
    origin = np.floor((pos - radius[:, None]).min(axis=0) / voxel_um) * voxel_um - voxel_um
    masks = []
    for p, r in zip(pos, radius, strict=True):
        centre = (p - origin) / voxel_um
        reach = int(np.ceil(r / voxel_um)) + 1
        lo = np.maximum(np.floor(centre).astype(int) - reach, 0)
        axes = [np.arange(lo[k], int(np.ceil(centre[k])) + reach + 1) for k in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        inside = grid[np.linalg.norm(grid - centre, axis=1) * voxel_um <= r]
        if len(inside) == 0:
            inside = np.rint(centre)[None].astype(int)
        masks.append(np.column_stack([inside, np.ones(len(inside))]))
    return origin, masks


def _optics_text(optics: dict) -> str:
    def g(key, fmt="{:g}"):
        v = optics.get(key)
        return fmt.format(v) if isinstance(v, int | float) else "?"

    return (
        f"light-field microscope: {g('magnification')}x / NA {g('numerical_aperture')} "
        f"objective (medium n {g('medium_index')}), microlens array of pitch "
        f"{g('lenslet_pitch_um')} um and focal length {g('lenslet_focal_length_um')} um, "
        f"camera pixel {g('pixel_size_um')} um (relay {g('relay_magnification')}x)"
    )


#: Bytes of a series that :func:`write_nwb` hands to HDF5 at a time.
WRITE_BLOCK_BYTES = 1 << 20


def _rows_io(values: np.ndarray):
    """``values`` (frames, cells) for a series, gzip-compressed and handed to HDF5 a block
    of rows at a time (a memory-mapped table is then never read whole into memory)."""
    from hdmf.backends.hdf5.h5_utils import H5DataIO
    from hdmf.data_utils import DataChunkIterator

    rows = max(1, WRITE_BLOCK_BYTES // max(1, 8 * values.shape[1]))
    return H5DataIO(DataChunkIterator(data=values, buffer_size=rows), compression="gzip")


def write_nwb(
    path: str | Path,
    cells: dict[str, np.ndarray],
    traces: np.ndarray,
    dff: np.ndarray,
    frame_rate_hz: float,
    metadata: dict[str, Any] | None = None,
    *,
    session: SessionMetadata | dict[str, Any] | None = None,
    spikes: np.ndarray | None = None,
    overwrite: bool = False,
    voxel_um: float = VOXEL_UM,
) -> Path:
    """Write the cells, their traces and ΔF/F as an NWB file (layout: the module's doc).

    Parameters
    ----------
    path : str or Path
        The ``.nwb`` file; refused if it exists, unless ``overwrite``.
    cells : dict of str to ndarray, each shape (n_cells,)
        ``cells.csv``'s columns: ``x_um``, ``y_um``, ``z_um`` (um) required; ``id``
        (integers, the ROIs' ids; default 0..n_cells-1), ``model_radius_um`` (um, the
        masks' radius; default 5) and any other numeric column (written as a column).
    traces : ndarray, shape (n_frames, n_cells)
        Detected photons per frame (NaN for a frame that could not be used). This and
        ``dff`` and ``spikes`` may be memory-mapped (``np.load(..., mmap_mode="r")``):
        they are written a block of rows at a time.
    dff : ndarray, shape (n_frames, n_cells)
        ΔF/F of the traces.
    frame_rate_hz : float
        Frames per second (the series' ``rate``; time 0 is the first frame).
    metadata : dict, optional
        ``session_description`` (default: "lfmloc traces"), ``identifier`` (default: a
        new UUID), ``session_start_time`` (datetime or ISO 8601 text; default: now, in
        the local time zone), ``optics`` (:meth:`lfmloc.optics.Microscope.to_dict`),
        ``indicator``, ``location``, ``excitation_lambda_nm`` (default "unknown",
        "unknown", NaN: lfmloc does not know them); every other key is kept, as JSON,
        in the file's ``notes`` (``lfmloc traces`` puts its ``traces.json`` there).
    session : SessionMetadata or dict, optional
        The session's description, experimenters, institution, lab, keywords and
        subject (:func:`session_metadata`; a file: :func:`read_session_metadata`).
        Its ``session_description`` wins over ``metadata``'s. Without a subject the
        file is valid NWB but DANDI refuses it: a warning says so; without a
        description NWB's required one is a labelled placeholder.
    spikes : ndarray, shape (n_frames, n_cells), optional
        Each frame's inferred spike (photons; :func:`lfmloc.traces.spikes.infer_spikes`),
        written as ``processing/ophys/Deconvolved/spikes``.
    overwrite : bool
        Replace an existing file.
    voxel_um : float
        Spacing of the masks' voxel grid (um).

    Returns
    -------
    Path
    """
    pynwb = _pynwb()
    from pynwb.ophys import DfOverF, Fluorescence, ImageSegmentation, OpticalChannel

    sess = session_metadata(session) or SessionMetadata()
    path = check_writable(path, overwrite)
    md = dict(metadata or {})
    traces = np.asarray(traces, dtype=np.float64)
    dff = np.asarray(dff, dtype=np.float64)
    missing = [c for c in POSITION_COLUMNS if c not in cells]
    if missing:
        raise InputError(f"the cells lack column(s) {', '.join(missing)}; give x_um, y_um, z_um")
    pos = np.column_stack([np.asarray(cells[c], dtype=float) for c in POSITION_COLUMNS])
    n_cells = len(pos)
    if n_cells == 0:
        raise InputError("no cells to write; an NWB segmentation needs at least one")
    if traces.ndim != 2 or traces.shape[1] != n_cells or dff.shape != traces.shape:
        raise InputError(
            f"traces {traces.shape} and dF/F {dff.shape} must both be (n_frames, {n_cells})"
        )
    if spikes is not None:
        spikes = np.asarray(spikes, dtype=np.float64)
        if spikes.shape != traces.shape:
            raise InputError(
                f"spikes {spikes.shape} must be (n_frames, {n_cells}) like the "
                f"traces {traces.shape}"
            )
    if not np.all(np.isfinite(pos)):
        raise InputError("a cell's position is not finite; the NWB masks need finite positions")
    if not (np.isfinite(frame_rate_hz) and frame_rate_hz > 0):
        raise InputError(f"frame rate {frame_rate_hz} Hz must be > 0")
    ids = np.asarray(cells.get("id", np.arange(n_cells)))
    if not np.all(ids == np.round(ids)) or len(set(ids.tolist())) != n_cells:
        raise InputError("cell ids must be distinct integers")
    radius = np.asarray(cells.get("model_radius_um", np.full(n_cells, 5.0)), dtype=float)

    start = md.pop("session_start_time", None)
    if isinstance(start, str):
        start = datetime.fromisoformat(start)
    if start is None:
        start = datetime.now().astimezone()
    optics = md.pop("optics", None) or {}
    description = str(
        sess.session_description or md.pop("session_description", None) or PLACEHOLDER_DESCRIPTION
    )
    md.pop("session_description", None)
    identifier = str(md.pop("identifier", None) or uuid.uuid4())
    excitation_nm = float(md.pop("excitation_lambda_nm", float("nan")))
    indicator = str(md.pop("indicator", "unknown"))
    location = str(md.pop("location", "unknown"))
    nwb = pynwb.NWBFile(
        session_description=description,
        identifier=identifier,
        session_start_time=start,
        source_script=f"lfmloc {__version__} (lfmloc traces)",
        source_script_file_name="lfmloc",
        notes=json.dumps(json_safe(md), allow_nan=False) if md else None,
        experimenter=list(sess.experimenter) or None,
        institution=sess.institution,
        lab=sess.lab,
        keywords=list(sess.keywords) or None,
        experiment_description=sess.experiment_description,
        session_id=sess.session_id,
    )
    if sess.subject is not None:
        from pynwb.file import Subject

        sub = {f.name: getattr(sess.subject, f.name) for f in fields(SubjectMetadata)}
        nwb.subject = Subject(**{k: v for k, v in sub.items() if v is not None})
    else:
        warnings.warn(
            f"{path.name} has no subject: valid NWB, but the DANDI archive needs one; give the "
            "session's metadata with a subject (subject_id, species, sex, age)",
            UserWarning,
            stacklevel=2,
        )
    device = nwb.create_device(name="light-field microscope", description=_optics_text(optics))
    wavelength = optics.get("wavelength_um")
    channel = OpticalChannel(
        name="emission",
        description="fluorescence through the objective and the microlens array",
        emission_lambda=float(wavelength) * 1000.0 if wavelength else float("nan"),
    )
    origin, masks = _voxel_masks(pos, radius, voxel_um)
    plane = nwb.create_imaging_plane(
        name="light_field_volume",
        optical_channel=channel,
        description="the volume the light-field microscope images in one camera frame; the "
        "cells are localized in 3D in it",
        device=device,
        excitation_lambda=excitation_nm,
        indicator=indicator,
        location=location,
        origin_coords=origin.astype(float),
        origin_coords_unit="micrometers",
        grid_spacing=np.full(3, float(voxel_um)),
        grid_spacing_unit="micrometers",
        reference_frame="lfmloc's specimen frame: x along the camera's columns and y along "
        "its rows, 0 on the optical axis; z from the native object plane, > 0 "
        "deeper (away from the objective); voxel (i, j, k) is centred at "
        "origin_coords + grid_spacing * (i, j, k)",
    )
    ophys = nwb.create_processing_module(
        name="ophys", description="cells localized in 3D and their activity (lfmloc traces)"
    )
    segmentation = ImageSegmentation(name="ImageSegmentation")
    ophys.add(segmentation)
    table = segmentation.create_plane_segmentation(
        name="cells",
        description="one row per cell of lfmloc's cells.csv (same ids); the positions are the "
        "columns x_um, y_um, z_um, the voxel mask a ball of the cell's radius",
        imaging_plane=plane,
    )
    extra = [k for k in cells if k != "id"]
    for k in extra:
        table.add_column(name=k, description=COLUMN_DOCS.get(k, f"{k} from lfmloc's cells.csv"))
    for i in range(n_cells):
        row = {k: float(np.asarray(cells[k], dtype=float)[i]) for k in extra}
        table.add_roi(voxel_mask=[tuple(v) for v in masks[i]], id=int(ids[i]), **row)
    rois = table.create_roi_table_region(region=list(range(n_cells)), description="all cells")
    fluorescence = Fluorescence(name="Fluorescence")
    ratio = DfOverF(name="DfOverF")
    ophys.add(fluorescence)
    ophys.add(ratio)
    fluorescence.create_roi_response_series(
        name="traces",
        data=_rows_io(traces),
        rois=rois,
        unit="photons",
        rate=float(frame_rate_hz),
        starting_time=0.0,
        description="detected photons of each cell per frame: the non-negative least-squares "
        "weight of its forward-model footprint; NaN for a frame that could not "
        "be used",
    )
    rois = table.create_roi_table_region(region=list(range(n_cells)), description="all cells")
    ratio.create_roi_response_series(
        name="dff",
        data=_rows_io(dff),
        rois=rois,
        unit="n.a.",
        rate=float(frame_rate_hz),
        starting_time=0.0,
        description="(F - F0) / F0 of the traces, F0 a running low percentile",
    )
    if spikes is not None:
        deconvolved = Fluorescence(name="Deconvolved")
        ophys.add(deconvolved)
        rois = table.create_roi_table_region(region=list(range(n_cells)), description="all cells")
        deconvolved.create_roi_response_series(
            name="spikes",
            data=_rows_io(spikes),
            rois=rois,
            unit="photons",
            rate=float(frame_rate_hz),
            starting_time=0.0,
            description="each frame's inferred spike: the jump of an AR(1) model of the "
            "indicator fitted to the trace (lfmloc.traces.spikes, OASIS's pooling), "
            "in photons, not a spike count; 0 where none, NaN for a frame that "
            "could not be used",
        )

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.nwb")
    os.close(fd)
    try:
        with pynwb.NWBHDF5IO(tmp, mode="w") as io:
            io.write(nwb)
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
