import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def test_data() -> Path:
    """The real LiDAR data folder named by LOOPCLOSURE_TEST_DATA; tests using it skip without it."""
    root = os.environ.get("LOOPCLOSURE_TEST_DATA")
    if not root:
        pytest.skip("LOOPCLOSURE_TEST_DATA is not set: no real LiDAR data on this machine")
    path = Path(root)
    if not path.is_dir():
        pytest.skip(f"LOOPCLOSURE_TEST_DATA={root} is not a folder")
    return path


@pytest.fixture
def engine_workers_uncapped(monkeypatch):
    """The sparse engine takes as many workers as torch has threads, however busy the machine is, so a test of
    bit identity across thread counts runs its parallel path even beside other work."""
    from loopclosure.sparse import parallel

    monkeypatch.setattr(parallel._cpu_share, "free_cpus", lambda: 1024)
