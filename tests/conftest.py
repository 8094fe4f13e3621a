import numpy as np
import pytest

from lfmloc.optics import Microscope


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test session gets its own pattern cache (never the user's)."""
    d = tmp_path_factory.getbasetemp() / "lfmloc-cache"
    monkeypatch.setenv("LFMLOC_CACHE_DIR", str(d))


@pytest.fixture(scope="session")
def scope():
    return Microscope.preset("song2020")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
