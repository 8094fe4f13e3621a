"""Reading and writing files: TIFF images, OME-Zarr recordings, CSV tables, JSON sidecars.

The only package that reads recordings and writes tables and sidecars (besides the pattern
cache, :mod:`lfmloc.cache`, and :mod:`lfmloc.traces.nwb`'s NWB files). Writers never
overwrite an existing file unless ``overwrite=True``, and write atomically. One job per
module:

* :mod:`~lfmloc.io.atomic`: atomic writes, refusing outputs that cannot be written
* :mod:`~lfmloc.io.checks`: the frame size limit and checks, :class:`ImageInfo`
* :mod:`~lfmloc.io.tiff`: TIFF layout, pixel size, writing frames and stacks
* :mod:`~lfmloc.io.omezarr`: OME-Zarr metadata and chunks (needs the optional ``zarr``,
  ``pip install 'lfmloc[zarr]'``, imported only when a ``.zarr`` is opened)
* :mod:`~lfmloc.io.frames`: :class:`FrameSource`, the frames of any recording
* :mod:`~lfmloc.io.tables`: CSV tables, whole or block by block
* :mod:`~lfmloc.io.jsonio`: JSON sidecars

Everything public is importable from here: ``from lfmloc import io as lio; lio.read_image(p)``.
"""

from __future__ import annotations

from .atomic import (
    TEMP_PREFIX,
    check_not_an_input,
    check_outputs,
    check_writable,
    default_file_mode,
    write_atomically,
    write_bytes,
)
from .checks import (
    MAX_FRAME_PX,
    ImageInfo,
    check_frame_array,
    check_frame_size,
    checked_frame,
    short_error,
)
from .frames import FrameSource, folder_frames, image_info, iter_frames, read_image
from .jsonio import dumps, json_safe, read_json, write_json
from .omezarr import (
    ZARR_BLOCK_BYTES,
    ZARR_SUFFIX,
    ZarrLayout,
    incomplete_frames,
    is_zarr,
    open_ome_zarr,
    read_zarr_frames,
    zarr_info,
)
from .tables import (
    RESUME_BLOCK_ROWS,
    TableWriter,
    as_written,
    format_row,
    read_table,
    read_table_blocks,
    write_table,
)
from .tiff import (
    TIFF_SUFFIXES,
    TiffLayout,
    open_tiff,
    tiff_info,
    tiff_layout,
    write_stack,
    write_tiff,
)

__all__ = [
    # atomic
    "TEMP_PREFIX",
    "check_not_an_input",
    "check_writable",
    "check_outputs",
    "default_file_mode",
    "write_atomically",
    "write_bytes",
    # checks
    "MAX_FRAME_PX",
    "ImageInfo",
    "short_error",
    "check_frame_size",
    "check_frame_array",
    "checked_frame",
    # tiff
    "TIFF_SUFFIXES",
    "TiffLayout",
    "open_tiff",
    "tiff_layout",
    "tiff_info",
    "write_tiff",
    "write_stack",
    # omezarr
    "ZARR_SUFFIX",
    "ZARR_BLOCK_BYTES",
    "ZarrLayout",
    "is_zarr",
    "open_ome_zarr",
    "zarr_info",
    "read_zarr_frames",
    "incomplete_frames",
    # frames
    "FrameSource",
    "iter_frames",
    "read_image",
    "image_info",
    "folder_frames",
    # tables
    "RESUME_BLOCK_ROWS",
    "write_table",
    "format_row",
    "as_written",
    "read_table",
    "read_table_blocks",
    "TableWriter",
    # jsonio
    "json_safe",
    "dumps",
    "write_json",
    "read_json",
]
