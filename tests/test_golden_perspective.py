"""The float64 oracle's perspective path: its resampling tent and its agreement with the
parallel oracle where a perspective view all but is one."""

import numpy as np
import pytest

from perspective_util import perspective_matrix
from shearwarp_cl import Camera, demo_volume, golden, preset
from shearwarp_cl.factor import MINIFY_BELOW
from shearwarp_cl.golden.shearwarp import resample_linear, tent_weights


@pytest.fixture(scope="module")
def small():
    return demo_volume(32)


def test_tent_at_reach_one_is_zero_padded_bilinear(rng):
    values = rng.uniform(size=9)
    positions = rng.uniform(-1.5, 9.5, size=50)
    got = tent_weights(positions, 9, 1.0) @ values
    np.testing.assert_allclose(got, resample_linear(values, positions, 0), atol=1e-12)
    # scales at or above the threshold keep the bilinear weights, below they do not
    np.testing.assert_array_equal(tent_weights(positions, 9, MINIFY_BELOW),
                                  tent_weights(positions, 9, 1.0))
    assert not np.array_equal(tent_weights(positions, 9, 0.99 * MINIFY_BELOW),
                              tent_weights(positions, 9, 1.0))


@pytest.mark.parametrize("scale", [0.7, 0.5, 0.31, 0.125])
def test_minifying_tent_averages_the_footprint(scale, rng):
    positions = rng.uniform(12, 20, size=40)  # far from the ends: every weight is in the slice
    w = tent_weights(positions, 40, scale, minify_below=1.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    # half-width 1 / scale: voxels farther than that get nothing, nearer ones something
    distance = np.abs(np.arange(40)[None, :] - positions[:, None])
    assert np.all(w[distance >= 1 / scale] == 0)
    assert np.all(w[distance < 1 / scale - 1e-9] > 0)
    # nearer voxels weigh more
    order = np.argsort(distance, axis=1)
    ranked = np.take_along_axis(w, order, axis=1)
    assert np.all(np.diff(ranked, axis=1) <= 1e-15)


def test_a_tiny_fov_renders_the_parallel_image(small):
    tf = preset("ct-bone")
    size = (64, 56)
    # no early termination: it may stop a ray a slice apart where the views' tiny difference
    # straddles the threshold
    parallel = golden.render(small, tf, Camera.orbit(30, 20), size, max_ray_opacity=1.0)
    m = perspective_matrix(small.shape, small.spacing, size, 30, 20, 1e-3)
    perspective = golden.render(small, tf, Camera(matrix=m), size, max_ray_opacity=1.0)
    assert parallel[..., 3].max() > 0.5
    assert np.abs(perspective - parallel).max() <= 1e-3


def test_wide_fov_is_finite_and_smaller_far_away(small):
    tf = preset("ct-bone")
    size = (64, 64)
    images = [golden.render(small, tf, Camera(matrix=perspective_matrix(
        small.shape, small.spacing, size, 0, 0, 40, distance=d)), size) for d in (60.0, 240.0)]
    for image in images:
        assert np.isfinite(image).all()
    # four times as far with the same focal length: about a sixteenth of the covered area
    near, far = ((image[..., 3] > 0.05).sum() for image in images)
    assert far < near / 6
