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


def intermediate_and_oracle(runtime, renderer, view, oracle, max_ray_opacity=0.95):
    """The compositing kernel's intermediate image for ``view`` (before the warp) and the
    float64 ``oracle``'s compositing of the same stored voxels: ``(got, acc, ambiguous)``."""
    from shearwarp_cl.composite import Compositor

    compositor = Compositor(runtime, renderer.encoding(view.axis))
    got = compositor.read_intermediate(compositor.composite(view, max_ray_opacity=max_ray_opacity))
    voxels = renderer.classified.voxels.astype(np.float64)
    voxels[~renderer.classified.stored(renderer.min_voxel_opacity)] = 0
    acc, ambiguous = oracle(voxels, view, max_ray_opacity)
    return got, acc, ambiguous
