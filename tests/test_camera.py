import numpy as np
import pytest

from shearwarp_cl import Camera, InputError
from shearwarp_cl.camera import validate_size


def test_orbit_front_view_is_imshow_of_axis_0():
    shape, spacing, size = (10, 20, 30), (1.0, 1.0, 1.0), (64, 48)
    m = Camera.orbit().matrix(shape, spacing, size)
    centre = np.array([14.5, 9.5, 4.5, 1.0])
    np.testing.assert_allclose(m @ centre, [31.5, 23.5, 0.0, 1.0], atol=1e-12)
    # +x goes right, +y goes down, +z goes away from the viewer
    d = m[:3, :3]
    assert d[0, 0] > 0 and d[1, 1] > 0 and d[2, 2] > 0
    assert np.allclose(d - np.diag(np.diag(d)), 0)


def test_orbit_honours_spacing_and_zoom():
    m1 = Camera.orbit(zoom=1).matrix((10, 10, 10), (2.0, 1.0, 1.0), (100, 100))
    m2 = Camera.orbit(zoom=2).matrix((10, 10, 10), (2.0, 1.0, 1.0), (100, 100))
    # a z step is twice an x step in mm, so twice as deep
    assert m1[2, 2] == pytest.approx(2 * m1[0, 0])
    assert m2[0, 0] == pytest.approx(2 * m1[0, 0])
    # the bounding-box diagonal fits the shorter side at zoom 1
    diagonal = np.linalg.norm([10 * 1.0, 10 * 1.0, 10 * 2.0])
    assert m1[0, 0] * diagonal == pytest.approx(100)


def test_orbit_matrix_is_a_scaled_rotation_of_world_space():
    m = Camera.orbit(33, -21, 12).matrix((8, 9, 10), (1.5, 0.5, 0.7), (50, 70))
    world = m[:3, :3] @ np.diag(1 / np.array([0.7, 0.5, 1.5]))
    gram = world @ world.T
    np.testing.assert_allclose(gram, gram[0, 0] * np.eye(3), atol=1e-9)
    assert np.linalg.det(world) > 0


@pytest.mark.parametrize("kwargs, words", [
    (dict(azimuth=float("nan")), "azimuth"),
    (dict(elevation="up"), "elevation"),
    (dict(zoom=0), "zoom"),
    (dict(zoom=-1), "zoom"),
])
def test_orbit_rejects_bad_parameters(kwargs, words):
    with pytest.raises(InputError, match=words):
        Camera.orbit(**kwargs)


def test_from_matrix_rejects_singular_perspective_and_malformed():
    singular = np.eye(4)
    singular[2, :3] = singular[0, :3]
    with pytest.raises(InputError, match="singular"):
        Camera.from_matrix(singular)
    perspective = np.eye(4)
    perspective[3, 2] = 0.01
    with pytest.raises(InputError, match="perspective"):
        Camera.from_matrix(perspective)
    with pytest.raises(InputError, match="4x4"):
        Camera.from_matrix(np.eye(3))
    with pytest.raises(InputError, match="NaN"):
        Camera.from_matrix(np.full((4, 4), np.nan))


def test_from_matrix_normalises_homogeneous_scale():
    m = np.eye(4) * 2.0
    np.testing.assert_allclose(Camera.from_matrix(m).matrix((2, 2, 2), (1, 1, 1), (4, 4)), np.eye(4))


@pytest.mark.parametrize("size", [(0, 10), (10, 0), (-1, 5), (100000, 10), (10.5, 3), ("a", 3), (3,)])
def test_image_size_validation(size):
    with pytest.raises(InputError, match="size"):
        validate_size(size)


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("zoom", [1e200, 1e7, 1e-7, 1e-200])
def test_zoom_beyond_float_range_is_refused(zoom):
    """zoom 1e200 made a NaN image (with RuntimeWarnings) instead of an error."""
    with pytest.raises(InputError, match="zoom=.* is outside 1e-06 to 1e\\+06"):
        Camera.orbit(30, 20, zoom=zoom)


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("zoom", [1e-6, 1e6])
def test_extreme_accepted_zooms_render_finite(zoom):
    from shearwarp_cl import Renderer, TransferFunction, Volume

    data = np.random.default_rng(1).random((12, 12, 12)).astype(np.float32)
    for method in ("shear-warp", "raycast"):
        renderer = Renderer(Volume(data), TransferFunction([(0, 0), (1, 1)]), method=method)
        assert np.isfinite(renderer.render(Camera.orbit(30, 20, zoom=zoom), (33, 33))).all()


def test_from_matrix_names_zero_complex_and_out_of_range_matrices():
    with pytest.raises(InputError, match="last row is all zeros"):
        Camera.from_matrix(np.zeros((4, 4)))
    with pytest.raises(InputError, match="complex"):
        Camera.from_matrix(np.eye(4) * (1 + 0j))
    with pytest.raises(InputError, match="numbers"):
        Camera.from_matrix(np.array([["a"] * 4] * 4))
    for scale in (1e200, 1e-200):
        with pytest.raises(InputError, match="pixels per voxel"):
            Camera.from_matrix(np.diag([scale, scale, scale, 1.0]))


def test_orbit_cameras_have_no_dead_helpers():
    assert not hasattr(Camera, "is_orbit")
