"""Reading recordings lazily: stacks page by page, OME-TIFF, folders of frames, bad frames."""

import tracemalloc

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


def test_ome_tiff_planes_are_frames(tmp_path, rng):
    p = tmp_path / "r.ome.tif"
    data = rng.integers(0, 999, (3, 2, 16, 20)).astype(np.uint16)  # T, Z, Y, X
    tifffile.imwrite(p, data, ome=True, metadata={"axes": "TZYX", "PhysicalSizeX": 6.5})
    src = lio.FrameSource(p)
    assert len(src) == 6 and src.info.shape == (16, 20)
    assert src.info.pixel_size_um == pytest.approx(6.5)
    assert np.array_equal(src[3], data[1, 1]) and np.array_equal(src[5], data[2, 1])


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
    lio.write_stack(p, (np.full(shape, i % 60000, np.uint16) for i in range(n)), n, shape,
                    np.uint16)  # fmt: skip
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
