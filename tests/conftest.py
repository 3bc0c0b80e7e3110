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
