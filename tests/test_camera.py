import numpy as np
import pytest

from shearwarp_cl import Camera, InputError
from shearwarp_cl.camera import FOV_RANGE, _rotation, eye_position, is_perspective, validate_size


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


def test_from_matrix_rejects_singular_and_malformed_accepts_perspective():
    singular = np.eye(4)
    singular[2, :3] = singular[0, :3]
    with pytest.raises(InputError, match="singular"):
        Camera.from_matrix(singular)
    perspective = np.eye(4)
    perspective[3, 2] = 0.01
    assert Camera.from_matrix(perspective).is_perspective
    np.testing.assert_allclose(eye_position(perspective), [0, 0, -100])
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


# ---- perspective -------------------------------------------------------------------------

SHAPE, SPACING = (40, 50, 60), (2.0, 1.0, 0.8)       # (nz, ny, nx), (dz, dy, dx) mm
CENTRE = (np.array(SHAPE[::-1]) - 1) / 2.0            # voxel-index (x, y, z)


def project(m, points_xyz):
    """(u, v, w, q) -> (u/q, v/q, w/q) and q for points (N, 3) in voxel indices."""
    h = np.c_[points_xyz, np.ones(len(points_xyz))] @ m.T
    return h[:, :3] / h[:, 3:], h[:, 3]


def world_to_index(points_mm):
    return np.asarray(points_mm) / np.array(SPACING[::-1]) + CENTRE


def bbox_corners():
    hi = np.array(SHAPE[::-1]) - 0.5
    return np.array([[x, y, z] for x in (-0.5, hi[0]) for y in (-0.5, hi[1]) for z in (-0.5, hi[2])])


@pytest.mark.parametrize("size", [(120, 90), (90, 120), (64, 64)])
@pytest.mark.parametrize("fov", [5, 40, 90, 150])
@pytest.mark.parametrize("angles", [(0, 0, 0), (30, 20, 10), (-140, 75, -30)])
def test_perspective_orbit_keeps_the_box_inside_the_image_at_zoom_1(size, fov, angles):
    m = Camera.orbit(*angles, fov=fov).matrix(SHAPE, SPACING, size)
    assert is_perspective(m) and Camera.orbit(*angles, fov=fov).is_perspective
    uvw, q = project(m, bbox_corners())
    assert np.all(q > 0)
    assert np.all(uvw[:, 0] >= -0.5) and np.all(uvw[:, 0] <= size[0] - 0.5)
    assert np.all(uvw[:, 1] >= -0.5) and np.all(uvw[:, 1] <= size[1] - 0.5)
    # the volume centre lands at the image centre, at depth 0 and q = 1
    uvw, q = project(m, CENTRE[None])
    np.testing.assert_allclose(uvw[0], [(size[0] - 1) / 2, (size[1] - 1) / 2, 0], atol=1e-9)
    assert q[0] == pytest.approx(1.0)


@pytest.mark.parametrize("size, fov", [((120, 90), 40), ((90, 120), 40), ((64, 64), 120)])
def test_bounding_sphere_just_fits_the_shorter_side(size, fov):
    """Sampled points of the bounding sphere reach the shorter side's edge and never pass it."""
    m = Camera.orbit(25, -15, fov=fov).matrix(SHAPE, SPACING, size)
    radius = 0.5 * np.linalg.norm(np.array(SHAPE) * np.array(SPACING))
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(200000, 3))
    sphere = radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    uvw, q = project(m, world_to_index(sphere))
    assert np.all(q > 0)
    half = min(size) / 2.0
    reach = np.hypot(uvw[:, 0] - (size[0] - 1) / 2, uvw[:, 1] - (size[1] - 1) / 2).max()
    assert half * 0.999 < reach <= half * (1 + 1e-9)


def test_eye_distance_and_zoom_as_a_zoom_lens():
    size = (100, 80)
    fitted = Camera.orbit(30, 20, fov=40).matrix(SHAPE, SPACING, size)
    radius = 0.5 * np.linalg.norm(np.array(SHAPE) * np.array(SPACING))
    eye_mm = (eye_position(fitted) - CENTRE) * np.array(SPACING[::-1])
    # the shorter side (80 px) is the vertical one, whose half-angle is fov / 2
    assert np.linalg.norm(eye_mm) == pytest.approx(radius / np.sin(np.radians(20)))
    # zoom keeps the eye and doubles every offset from the image centre
    zoomed = Camera.orbit(30, 20, zoom=2, fov=40).matrix(SHAPE, SPACING, size)
    np.testing.assert_allclose(eye_position(zoomed), eye_position(fitted), atol=1e-9)
    centre_px = np.array([(size[0] - 1) / 2, (size[1] - 1) / 2])
    a, _ = project(fitted, bbox_corners())
    b, _ = project(zoomed, bbox_corners())
    np.testing.assert_allclose(b[:, :2] - centre_px, 2 * (a[:, :2] - centre_px), atol=1e-9)
    # an explicit distance puts the eye there, inside the volume too
    for distance in (1000.0, 10.0):
        m = Camera.orbit(30, 20, fov=40, distance=distance).matrix(SHAPE, SPACING, size)
        eye_mm = (eye_position(m) - CENTRE) * np.array(SPACING[::-1])
        assert np.linalg.norm(eye_mm) == pytest.approx(distance)


def test_depth_grows_away_from_the_eye_and_q_is_positive_in_front():
    m = Camera.orbit(30, 20, fov=60).matrix(SHAPE, SPACING, (64, 64))
    eye = eye_position(m)
    ray = (CENTRE + [3.0, -2.0, 5.0]) - eye
    points = eye + np.linspace(0.01, 3.0, 50)[:, None] * ray
    uvw, q = project(m, points)
    assert np.all(q > 0) and np.all(np.diff(uvw[:, 2]) > 0)
    np.testing.assert_allclose(uvw[:, :2], uvw[:1, :2].repeat(50, 0), atol=1e-9)  # one pixel
    _, behind = project(m, (eye - ray)[None])
    assert behind[0] < 0


def test_tiny_fov_converges_to_the_parallel_matrix():
    size = (96, 72)
    parallel = Camera.orbit(30, 20, 10, zoom=1.5).matrix(SHAPE, SPACING, size)
    errors = []
    for fov in (1.0, 1e-2, 1e-4):
        m = Camera.orbit(30, 20, 10, zoom=1.5, fov=fov).matrix(SHAPE, SPACING, size)
        errors.append(np.abs(m - parallel).max())
    assert errors[0] > 1e-2 and errors[2] < 1e-4      # linear in the fov
    assert errors[0] > 50 * errors[1] > 2500 * errors[2]
    # and fov 0 is the parallel matrix itself
    assert np.array_equal(Camera.orbit(30, 20, 10, zoom=1.5, fov=0).matrix(SHAPE, SPACING, size),
                          parallel)
    assert not Camera.orbit(30, 20).is_perspective


def test_look_at_is_the_orbit_and_its_eye_is_where_it_was_put():
    size = (80, 60)
    rotation = _rotation(30, 20, 10)
    orbit = Camera.orbit(30, 20, 10, fov=40, distance=300).matrix(SHAPE, SPACING, size)
    look = Camera.look_at(-300 * rotation[2], (0, 0, 0), -rotation[1], fov=40)
    assert look.is_perspective
    np.testing.assert_allclose(look.matrix(SHAPE, SPACING, size), orbit, atol=1e-9)
    parallel = Camera.look_at(-300 * rotation[2], (0, 0, 0), -rotation[1], fov=0)
    assert not parallel.is_perspective
    np.testing.assert_allclose(parallel.matrix(SHAPE, SPACING, size),
                               Camera.orbit(30, 20, 10).matrix(SHAPE, SPACING, size), atol=1e-9)
    # an arbitrary eye and target: the eye comes back, the target is the image centre, up is up
    eye, target, up = np.array([120.0, -40.0, 250.0]), np.array([5.0, 8.0, -3.0]), np.array([0.3, 1.0, 0.2])
    m = Camera.look_at(eye, target, up, fov=50).matrix(SHAPE, SPACING, size)
    np.testing.assert_allclose((eye_position(m) - CENTRE) * np.array(SPACING[::-1]), eye, atol=1e-9)
    uvw, q = project(m, world_to_index([target, target + 10 * up / np.linalg.norm(up)]))
    np.testing.assert_allclose(uvw[0, :2], [(size[0] - 1) / 2, (size[1] - 1) / 2], atol=1e-9)
    assert uvw[1, 1] < uvw[0, 1] and np.all(q > 0)


@pytest.mark.parametrize("kwargs, words", [
    (dict(fov=180), r"fov=180 must be 0 \(parallel\) or .* 1e-06 up to \(not including\) 180"),
    (dict(fov=-5), "fov=-5"),
    (dict(fov=1e-9), "fov=1e-09"),
    (dict(fov=float("inf")), "fov"),
    (dict(distance=100), "distance=100 needs a perspective view"),
    (dict(fov=30, distance=0), "distance=0 must be positive"),
    (dict(fov=30, distance=float("nan")), "distance"),
])
def test_perspective_orbit_rejects_bad_lens(kwargs, words):
    with pytest.raises(InputError, match=words):
        Camera.orbit(30, 20, **kwargs)
    assert FOV_RANGE == (1e-6, 180.0)


@pytest.mark.parametrize("args, words", [
    (((1, 2, 3), (1, 2, 3)), "same point"),
    (((0, 0, -5), (0, 0, 0), (0, 0, 2)), "parallel to the view direction"),
    (((0, 0, -5), (0, 0, 0), (0, 0, 0)), r"up=\(0, 0, 0\) has no direction"),
    (((0, 0, -5), (0, 0, 0), (0, -1, 0), 200), "fov=200"),
    (((0, 0, float("nan")), (0, 0, 0)), "eye=.* must be finite"),
    (((0, 0, -5), (0, 0, float("inf"))), "target=.* must be finite"),
    (((0, 0), (0, 0, 0)), "eye=.* three numbers"),
    ((("a", 0, 0), (0, 0, 0)), "eye=.* three numbers"),
])
def test_look_at_rejects_bad_input(args, words):
    with pytest.raises(InputError, match=words):
        Camera.look_at(*args)


def test_from_matrix_accepts_a_perspective_matrix_at_any_scale():
    m = Camera.orbit(30, 20, fov=40).matrix(SHAPE, SPACING, (64, 48))
    points = bbox_corners()
    for scale in (1.0, 1e-200, 3e200):
        camera = Camera.from_matrix(m * scale)
        assert camera.is_perspective
        got = camera.matrix(SHAPE, SPACING, (64, 48))
        assert np.abs(got).max() == pytest.approx(1.0)
        np.testing.assert_allclose(project(got, points)[0], project(m, points)[0], atol=1e-9)
        assert np.all(project(got, points)[1] > 0)


def test_from_matrix_explains_bad_perspective_matrices():
    m = Camera.orbit(30, 20, fov=40).matrix(SHAPE, SPACING, (64, 48))
    dependent = m.copy()
    dependent[1, :3] = 2 * m[0, :3]
    with pytest.raises(InputError, match="singular: the voxel-index parts of rows u, v and q"):
        Camera.from_matrix(dependent)
    flat_depth = m.copy()
    flat_depth[2] = m[3]               # w = q: depth w/q is 1 everywhere
    with pytest.raises(InputError, match="depth row .* vanishes at the eye"):
        Camera.from_matrix(flat_depth)
    with pytest.raises(InputError, match="shrinks away from the eye"):
        Camera.from_matrix(-m)
    reversed_depth = m.copy()
    reversed_depth[2] *= -1
    with pytest.raises(InputError, match="negate its depth row"):
        Camera.from_matrix(reversed_depth)
    nan = m.copy()
    nan[3, 1] = np.nan
    with pytest.raises(InputError, match="NaN or Inf"):
        Camera.from_matrix(nan)


def test_eye_position_of_a_parallel_matrix_is_refused():
    with pytest.raises(InputError, match="parallel view matrix .* has no eye point"):
        eye_position(Camera.orbit(30, 20).matrix(SHAPE, SPACING, (32, 32)))


def test_cli_builds_the_perspective_orbit():
    from shearwarp_cl.cli import _build_parser, _camera

    args = _build_parser().parse_args(["render", "-o", "x.png", "--fov", "40", "--distance", "700"])
    camera = _camera(args)
    expected = Camera.orbit(30, 20, fov=40, distance=700)
    assert repr(camera) == repr(expected)
    np.testing.assert_array_equal(camera.matrix(SHAPE, SPACING, (64, 64)),
                                  expected.matrix(SHAPE, SPACING, (64, 64)))
    parallel = _camera(_build_parser().parse_args(["render", "-o", "x.png"]))
    assert repr(parallel) == "Camera.orbit(azimuth=30.0, elevation=20.0, roll=0.0, zoom=1.0)"
