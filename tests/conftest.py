"""Shared fixtures: one OpenCL runtime per session, the real volumes when they are there."""

from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def data_file(name: str) -> Path:
    """Path of a real volume in ../shared/data, or skip the test saying why."""
    path = DATA / name
    if not path.exists():
        pytest.skip(f"real volume {name} not available: {DATA} is absent (the tests use "
                    "../shared/data beside the checkout when it exists)")
    return path


@pytest.fixture(scope="session")
def runtime():
    from shearwarp_cl.device import get_runtime

    return get_runtime()


@pytest.fixture(scope="session")
def demo():
    from shearwarp_cl import demo_volume

    return demo_volume(48)


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)
