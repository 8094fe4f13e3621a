"""The pattern cache: its size cap (least recently used entries evicted, entries in use kept),
and refusing a cache folder that is a file or cannot be written."""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lfmloc import cache
from lfmloc import io as lio
from lfmloc.cli import main
from lfmloc.errors import InputError

SRC = Path(cache.__file__).parents[1]


@pytest.fixture
def root(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("LFMLOC_CACHE_DIR", str(d))
    monkeypatch.delenv(cache.MAX_GB_ENV, raising=False)
    return d


def _old_entries(root: Path, n: int) -> tuple[list[Path], int]:
    """``n`` entries another run wrote, entry 0 used longest ago (an hour apart); their
    size each (bytes)."""
    paths = []
    t0 = time.time() - 10 * 3600
    for i in range(n):
        p = root / "psf" / f"old{i}.npz"
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez(p, key=np.array(f"k{i}"), patterns=np.full(5000, float(i)))
        os.utime(p, (t0 + 3600 * i, t0 + 3600 * i))
        paths.append(p)
    return paths, paths[0].stat().st_size


def _cap(monkeypatch, n_bytes: float) -> None:
    monkeypatch.setenv(cache.MAX_GB_ENV, repr(n_bytes / 1e9))


def test_writes_beyond_the_cap_evict_the_least_recently_used_not_the_entries_in_use(
    root, monkeypatch
):
    old, size = _old_entries(root, 5)
    assert cache.load_array(old[0], "k0")[0] == 0.0  # the oldest, read now: recently used
    _cap(monkeypatch, 5.5 * size)
    for i in range(2):
        cache.save_array(root / "sources" / f"new{i}.npz", f"n{i}", np.zeros(5000))
    kept = {p.name for p in root.rglob("*.npz")}
    # 7 entries for a cap of 5.5: the two least recently used (old1, old2) go; old0 was
    # read, and the new entries were written, by this process
    assert kept == {"old0.npz", "old3.npz", "old4.npz", "new0.npz", "new1.npz"}
    assert cache.info().capped_bytes <= 5 * size + 100
    # the cap holds the cache's own folders only: a file of the user's beside them stays
    (root / "notes").mkdir()
    (root / "notes" / "big.bin").write_bytes(b"x" * 10 * size)
    cache.save_array(root / "sources" / "new2.npz", "n2", np.zeros(5000))
    assert (root / "notes" / "big.bin").is_file() and not old[3].exists()


def test_another_process_keeps_the_recently_read_entries(root, monkeypatch):
    old, size = _old_entries(root, 4)
    cache.load_array(old[1], "k1")  # read now: its use time is now
    order = [e.path.name for e in cache.entries()]
    assert order == ["old0.npz", "old2.npz", "old3.npz", "old1.npz"]
    # a later process (nothing in use there) holds the cache to two entries
    code = f"from lfmloc import cache; print(cache.apply_cap({int(2.5 * size)}))"
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    run = [sys.executable, "-c", code]
    out = subprocess.run(run, env=env, capture_output=True, text=True, check=True)
    assert int(out.stdout) == 2 * size
    assert sorted(p.name for p in root.rglob("*.npz")) == ["old1.npz", "old3.npz"]


@pytest.mark.parametrize("no_cap", ["none", "0", "None"])
def test_a_cap_of_none_keeps_everything(root, monkeypatch, no_cap):
    old, size = _old_entries(root, 3)
    monkeypatch.setenv(cache.MAX_GB_ENV, no_cap)
    assert cache.max_bytes() is None
    for i in range(3):
        cache.save_array(root / "psf" / f"new{i}.npz", f"n{i}", np.zeros(5000))
    assert cache.apply_cap() == 0
    assert len(list(root.rglob("*.npz"))) == 6
    assert "cap: none" in cache.info().table()


def test_the_default_cap_and_a_bad_one(root, monkeypatch):
    assert cache.max_bytes() == int(cache.DEFAULT_MAX_GB * 1e9)
    monkeypatch.setenv(cache.MAX_GB_ENV, "2.5")
    assert cache.max_bytes() == int(2.5e9)
    for bad in ("lots", "-1", "nan"):
        monkeypatch.setenv(cache.MAX_GB_ENV, bad)
        with pytest.raises(InputError, match=f"{cache.MAX_GB_ENV}='{bad}' is not a size"):
            cache.cache_dir()


def test_cache_info_shows_the_cap_and_its_use(root, monkeypatch, capsys):
    _, size = _old_entries(root, 2)
    _cap(monkeypatch, 8 * size)
    assert main(["cache", "info"]) == 0
    out = capsys.readouterr().out
    cap_line = out.strip().splitlines()[-1]
    assert f"{8 * size / 1e9:.2f} GB" in cap_line and "25%" in cap_line
    assert f"{2 * size / 1e9:.2f} GB used" in cap_line


def test_a_cache_folder_that_is_a_file_or_lies_under_one_is_refused(
    tmp_path, monkeypatch, capsys, scope
):
    from lfmloc import forward

    f = tmp_path / "not-a-folder"
    f.write_text("")
    for where in (f, f / "sub"):
        monkeypatch.setenv("LFMLOC_CACHE_DIR", str(where))
        with pytest.raises(InputError, match="not a folder; point LFMLOC_CACHE_DIR at a"):
            cache.cache_dir()
        with pytest.raises(InputError, match="not a folder"):
            cache.info()
        # a computation that caches refuses it before it starts
        with pytest.raises(InputError, match="not a folder"):
            forward.missing_depths(scope, np.array([0.0]), 5.0)
    assert main(["cache", "info"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lfmloc: error:") and "not a folder" in err[0]
    assert f.read_text() == ""


def test_a_cache_folder_that_cannot_be_written_is_refused(tmp_path, monkeypatch):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    if os.geteuid() == 0:  # root may write any folder: answer as the kernel does for a user
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, m: real(p, m) and Path(p) != d)
    try:
        for where in (d, d / "lfmloc"):
            monkeypatch.setenv("LFMLOC_CACHE_DIR", str(where))
            with pytest.raises(InputError, match="cannot be written"):
                cache.cache_dir()
            assert cache.cache_dir(writable=False) == where  # looking is allowed
    finally:
        d.chmod(0o755)


def test_an_interrupted_write_leaves_no_entry_and_temporary_files_are_not_entries(root):
    path = root / "psf" / "e.npz"

    def fail(tmp):
        Path(tmp).write_bytes(b"part")
        raise OSError("disk full")

    cache.write_atomically(path, fail)  # a full disk only costs speed
    assert not path.exists() and list((root / "psf").iterdir()) == []
    cache.save_array(path, "k", np.arange(3.0))
    (root / "psf" / f"{lio.TEMP_PREFIX}x.npz").write_bytes(b"a write under way")
    assert [e.path for e in cache.entries()] == [path]
    assert np.array_equal(cache.load_array(path, "k"), np.arange(3.0))
