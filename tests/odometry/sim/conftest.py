import pytest

from odometry.datasets import open_sequence

#: A short drive: a tiny world (a few blocks) that builds and renders fast.
SHORT = "sim:town?seed=3&length_m=60&sensor=vlp16"


@pytest.fixture(scope="module")
def short_vlp16():
    return open_sequence(SHORT)


@pytest.fixture(scope="session")
def short_uri() -> str:
    return SHORT
