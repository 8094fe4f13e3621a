"""Reading recordings lazily: stacks page by page, OME-TIFF, folders of frames, OME-Zarr, bad
frames."""

import shutil
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import tifffile

from lfmloc import io as lio
from lfmloc.errors import InputError


def test_a_page_of_another_size_fails_alone(tmp_path, rng):
    p = tmp_path / "s.tif"
    frames = [rng.integers(0, 999, (24, 32)).astype(np.uint16) for _ in range(4)]
    with tifffile.TiffWriter(p) as tw:
        for i, f in enumerate(frames):
            tw.write(f[:20] if i == 2 else f, photometric="minisblack")
    with lio.FrameSource(p) as src:
        assert len(src) == 4 and src.info.shape == (24, 32)
        assert np.array_equal(src[3], frames[3]) and np.array_equal(src[0], frames[0])
        with pytest.raises(InputError, match="frame 2 is 20 x 32 px"):
            src[2]
        blocks = list(src.chunks(3))
    assert [list(r) for r, _ in blocks] == [[0, 1, 2], [3]]
    assert isinstance(blocks[0][1][2], InputError) and blocks[1][1][0].shape == (24, 32)


def test_ome_tiff_planes_along_one_axis_are_frames(tmp_path, rng):
    p = tmp_path / "r.ome.tif"
    data = rng.integers(0, 999, (3, 1, 16, 20)).astype(np.uint16)  # T, Z (one plane), Y, X
    tifffile.imwrite(p, data, ome=True, metadata={"axes": "TZYX", "PhysicalSizeX": 6.5})
    src = lio.FrameSource(p)
    assert len(src) == 3 and src.info.shape == (16, 20)
    assert src.info.pixel_size_um == pytest.approx(6.5)
    assert np.array_equal(src[2], data[2, 0]) and np.array_equal(src[0], data[0, 0])


def test_a_tiff_with_two_axes_of_planes_or_channels_is_refused_naming_them(tmp_path, rng):
    tzyx = rng.integers(0, 999, (3, 2, 16, 20)).astype(np.uint16)
    ome = tmp_path / "tz.ome.tif"
    tifffile.imwrite(ome, tzyx, ome=True, metadata={"axes": "TZYX"})
    hyper = tmp_path / "tz_imagej.tif"  # an ImageJ hyperstack: one page per plane
    tifffile.imwrite(hyper, tzyx, imagej=True, metadata={"axes": "TZYX"})
    bare = tmp_path / "tz_bare.tif"  # no axis labels
    tifffile.imwrite(bare, tzyx)
    for p in (ome, hyper, bare):
        with pytest.raises(InputError, match=r"3 .* x 2 .* planes.*one camera image per frame"):
            lio.FrameSource(p)
        with pytest.raises(InputError, match="T, Y, X stack"):
            lio.image_info(p)
    with pytest.raises(InputError, match=r"axes TZYX"):
        lio.FrameSource(ome)
    channels = tmp_path / "tc.ome.tif"
    tifffile.imwrite(channels, tzyx, ome=True, metadata={"axes": "TCYX"})
    with pytest.raises(InputError, match=r"3 time \(T\) x 2 channel \(C\) planes.*channel alone"):
        lio.FrameSource(channels)


def test_a_folder_of_frames_in_natural_order(tmp_path, rng):
    d = tmp_path / "frames"
    d.mkdir()
    frames = [rng.integers(0, 999, (12, 14)).astype(np.uint16) for _ in range(11)]
    for i, f in enumerate(frames):
        tifffile.imwrite(d / f"frame{i}.tif", f[:10] if i == 4 else f)
    (d / "notes.txt").write_text("not a frame")
    (d / "frame7.tif").write_bytes(b"broken")
    src = lio.FrameSource(d)
    assert len(src) == 11 and src.info.shape == (12, 14)
    assert np.array_equal(src[10], frames[10]) and np.array_equal(src[2], frames[2])  # 2 < 10
    with pytest.raises(InputError, match=r"frame 4 \(frame4.tif\) is 10 x 14"):
        src[4]
    with pytest.raises(InputError, match=r"frame7.tif\) cannot be decoded"):
        src[7]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="without TIFF files"):
        lio.FrameSource(empty)


def test_memory_is_one_frame_not_the_recording(tmp_path, rng):
    p = tmp_path / "long.tif"
    n, shape = 400, (64, 64)
    lio.write_stack(
        p, (np.full(shape, i % 60000, np.uint16) for i in range(n)), n, shape, np.uint16
    )
    tracemalloc.start()
    total = 0.0
    with lio.FrameSource(p) as src:
        for f in src:
            total += float(f[0, 0])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert total == sum(range(n))
    recording = n * shape[0] * shape[1] * 8  # the whole recording as float64: 13 MB
    assert peak < recording / 10


# ----------------------------------------------------------------------------- OME-Zarr
DATA = Path(__file__).parent / "data"


def _fixture_pixels(n_frames: int) -> np.ndarray:
    """The frames of tests/data/*.ome.zarr (benchmarks/ome_zarr_fixtures.py): pixel (t, y, x)
    is 1000 t + 16 y + x + 1."""
    t, y, x = np.meshgrid(np.arange(n_frames), np.arange(12), np.arange(16), indexing="ij")
    return (1000 * t + 16 * y + x + 1).astype(np.uint16)


def _write_ngff(path, data, axes, chunks):
    """A minimal OME-NGFF 0.5 image (Zarr v3): one resolution level, array "0"."""
    zarr = pytest.importorskip("zarr")
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    arr = group.create_array("0", shape=data.shape, chunks=chunks, dtype=data.dtype)
    arr[...] = data
    group.attrs["ome"] = {
        "version": "0.5",
        "multiscales": [
            {
                "axes": [
                    {"name": a, "type": {"t": "time", "c": "channel"}.get(a, "space")} for a in axes
                ],
                "datasets": [
                    {
                        "path": "0",
                        "coordinateTransformations": [
                            {"type": "scale", "scale": [1.0] * len(axes)}
                        ],
                    }
                ],
            }
        ],
    }
    return path


@pytest.mark.parametrize(
    "name, n, pixel_um",
    [("tyx-v04.ome.zarr", 6, 0.26), ("tczyx-v05.ome.zarr", 5, 0.325)],
)
def test_ome_zarr_of_the_reference_writer_reads_as_its_frames(name, n, pixel_um):
    pytest.importorskip("zarr")
    want = _fixture_pixels(n)
    with lio.FrameSource(DATA / name) as src:
        # the full-resolution level (12 x 16), not the half-size one; axes from the metadata
        assert len(src) == n and src.info.shape == (12, 16) and src.info.dtype == np.uint16
        assert src.info.pixel_size_um == pytest.approx(pixel_um)  # 325 nanometer is 0.325 um
        for i in [n - 1, 0, 3, 4, 2, 1]:  # out of order, across the v0.4 file's 4-frame chunks
            assert i >= n or np.array_equal(src[i], want[i]), i
        blocks = list(src.chunks(4))
    assert [list(r) for r, _ in blocks] == [list(range(4)), list(range(4, n))]
    assert all(np.array_equal(f, want[i]) for r, b in blocks for i, f in zip(r, b, strict=True))
    assert lio.image_info(DATA / name).n_frames == n


def test_ome_zarr_refuses_channels_and_planes_saying_which_axis(tmp_path, monkeypatch):
    pytest.importorskip("zarr")
    data = np.ones((3, 2, 8, 10), np.uint16)
    with pytest.raises(InputError, match=r"has 2 channels \(axis c\).*light-field channel alone"):
        lio.FrameSource(_write_ngff(tmp_path / "c2.zarr", data, "tcyx", (1, 1, 8, 10)))
    with pytest.raises(InputError, match="has 2 planes along z.*not a volume"):
        lio.FrameSource(_write_ngff(tmp_path / "z2.ome.zarr", data, "tzyx", (1, 1, 8, 10)))
    with pytest.raises(InputError, match=r"axes \(t, x, y\).*last two axes are y, x"):
        lio.FrameSource(_write_ngff(tmp_path / "xy.zarr", data[:, 0], "txy", (1, 8, 10)))
    one = lio.FrameSource(_write_ngff(tmp_path / "yx.zarr", data[0, 0] * 7, "yx", (8, 10)))
    assert len(one) == 1 and float(one[0][3, 4]) == 7.0 and one.info.pixel_size_um is None
    import zarr

    zarr.save_array(str(tmp_path / "bare.zarr"), data)  # a Zarr array, no NGFF metadata
    with pytest.raises(InputError, match="no OME-NGFF multiscales metadata"):
        lio.FrameSource(tmp_path / "bare.zarr")
    monkeypatch.setitem(sys.modules, "zarr", None)  # as without the zarr extra
    with pytest.raises(InputError, match=r"pip install 'lfmloc\[zarr\]'") as err:
        lio.FrameSource(DATA / "tyx-v04.ome.zarr")
    assert "\n" not in str(err.value)


def test_ome_zarr_memory_is_one_chunk_not_the_recording(tmp_path):
    pytest.importorskip("zarr")
    n, shape = 400, (64, 64)
    data = np.arange(n, dtype=np.uint16)[:, None, None] * np.ones(shape, np.uint16)
    path = _write_ngff(tmp_path / "long.ome.zarr", data, "tyx", (4, *shape))
    tracemalloc.start()
    total = 0.0
    with lio.FrameSource(path) as src:
        for f in src:
            total += float(f[0, 0]) + float(f[-1, -1])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert total == 2 * sum(range(n))
    recording = n * shape[0] * shape[1] * 8  # the whole recording as float64: 13 MB
    assert peak < recording / 10


def test_a_corrupt_zarr_chunk_fails_its_frame_alone_and_a_missing_one_is_blank(tmp_path):
    pytest.importorskip("zarr")
    from lfmloc.camera import Camera
    from lfmloc.localize.pipeline import check_frame

    path = tmp_path / "r.ome.zarr"
    shutil.copytree(DATA / "tczyx-v05.ome.zarr", path)  # a frame per chunk
    (path / "s0/c/2/0/0/0/0").write_bytes(b"not zstd")
    (path / "s0/c/3/0/0/0/0").unlink()
    want = _fixture_pixels(5)
    with lio.FrameSource(path) as src:
        with pytest.raises(InputError, match="frame 2 cannot be decoded"):
            src[2]
        assert np.array_equal(src[1], want[1]) and np.array_equal(src[4], want[4])
        _, block = next(src.chunks(5))
        assert isinstance(block[2], InputError) and np.array_equal(block[0], want[0])
        assert not np.any(block[3])  # a missing chunk is the fill value (0), as Zarr defines
    with pytest.raises(InputError, match="all zero"):
        check_frame(block[3], Camera())


@pytest.mark.parametrize("sharded", [False, True])
def test_a_zarr_frame_missing_part_of_its_chunks_fails_alone(tmp_path, sharded):
    """A frame spanning 2 x 2 chunks (y, x), frames 2 and 3 in one chunk row along t: one
    missing chunk makes both frames it covers fail (they would read as part fill value);
    the frames around them read whole, and a frame missing every chunk stays blank."""
    zarr = pytest.importorskip("zarr")
    data = (np.arange(6, dtype=np.uint16)[:, None, None] + 1) * np.ones((8, 10), np.uint16)
    path = tmp_path / "r.ome.zarr"
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    arr = group.create_array(
        "0",
        shape=data.shape,
        chunks=(2, 4, 5),
        dtype=data.dtype,
        shards=(2, 8, 10) if sharded else None,
    )
    arr[...] = data
    group.attrs["ome"] = {
        "version": "0.5",
        "multiscales": [
            {
                "axes": [{"name": a, "type": "time" if a == "t" else "space"} for a in "tyx"],
                "datasets": [{"path": "0"}],
            }
        ],
    }
    if sharded:  # the same part left out inside the shard: write it as all fill value
        arr[2:4, 4:8, 0:5] = 0
        assert (path / "0/c/1/0/0").is_file()
        arr[4:6] = 0  # frames 4, 5 with no chunk at all: the shard is not written
    else:
        (path / "0/c/1/1/0").unlink()
        for key in ("0/0", "0/1", "1/0", "1/1"):
            (path / "0/c/2" / key).unlink()
    with lio.FrameSource(path) as src:
        assert np.array_equal(src[1], data[1]) and np.array_equal(src[0], data[0])
        for i in (2, 3):
            with pytest.raises(InputError, match=rf"frame {i} lacks 1 of the 4 Zarr chunks"):
                src[i]
        _, block = next(src.chunks(6))
    assert [isinstance(b, InputError) for b in block] == [False, False, True, True, False, False]
    assert not np.any(block[4]) and not np.any(block[5])  # no chunk at all: uniform, blank
    assert lio.incomplete_frames(path, *lio.open_ome_zarr(path), 0, 6) == {2: (1, 4), 3: (1, 4)}
