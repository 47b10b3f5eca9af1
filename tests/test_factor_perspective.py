"""The perspective factorization against the view matrix itself: voxel centres projected through
the per-slice scale and translation and then the homography land where M puts them; every
point of one ray lands on one intermediate pixel; the slice scales, path lengths, slice order
and the refusal of an eye that is too close follow from the eye's position."""

import math

import numpy as np
import pytest

from perspective_util import perspective_matrix
from shearwarp_cl import Camera
from shearwarp_cl.errors import InputError
from shearwarp_cl.factor import (MAX_SHEAR, MIN_SLICE_SCALE, PERSPECTIVE_FILTERS,
                                 UNIT_SLICE_DEPTH, eye_position, factorize_view, principal_axis,
                                 worst_shear)

SHAPE = (17, 23, 29)  # (nz, ny, nx): all different, so a wrong permutation shows
SPACING = (1.3, 0.9, 1.1)
SIZE = (96, 80)


def factors(m):
    try:
        factorize_view(m, SHAPE, SPACING)
        return True
    except InputError:
        return False


def random_matrices(n, seed=11):
    """Random pinholes (those whose eye is far enough to factor: most of them) and random
    projective maps."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        az, el, roll = rng.uniform([-180, -90, -180], [180, 90, 180])
        fov = rng.uniform(5, 90)
        m = perspective_matrix(SHAPE, SPACING, SIZE, az, el, fov, roll=roll,
                               zoom=rng.uniform(0.5, 2))
        if factors(m):
            out.append(m)
    # a projective matrix that is not a pinhole of ours: an extra affine map in front
    for _ in range(n // 4):
        extra = np.eye(4)
        extra[:2, :2] += rng.normal(size=(2, 2)) * 0.2
        extra[:2, 3] = rng.normal(size=2) * 10
        out.append(extra @ perspective_matrix(SHAPE, SPACING, SIZE, *rng.uniform(-60, 60, 2), 30))
    return out


MATRICES = random_matrices(60) + [
    perspective_matrix(SHAPE, SPACING, SIZE, az, el, fov)
    for az, el, fov in [(0, 0, 40), (180, 0, 40), (90, 0, 60), (0, 90, 20), (0, -90, 20),
                        (45, 0, 40), (0, 0, 120), (0, 0, 1e-3), (30, 20, 1e-3)]]


def project(m, points):
    h = np.c_[points, np.ones(len(points))] @ m.T
    return h[:, :2] / h[:, 3:], h[:, 2] / h[:, 3]


def voxel_centres(rng, n=200):
    hi = np.array(SHAPE[::-1]) - 1
    corners = np.array([[x, y, z] for x in (0, hi[0]) for y in (0, hi[1]) for z in (0, hi[2])])
    return np.concatenate([corners, rng.integers(0, hi + 1, size=(n, 3))]).astype(np.float64)


@pytest.mark.parametrize("unit_depth", [0.0, UNIT_SLICE_DEPTH, 1.0])
@pytest.mark.parametrize("m", MATRICES, ids=lambda m: f"{m[0, 0]:.3f}")
def test_scale_translate_homography_equals_view_matrix(m, unit_depth, rng):
    view = factorize_view(m, SHAPE, SPACING, unit_depth=unit_depth)
    assert view.perspective
    points = voxel_centres(rng)
    expected, _ = project(m, points)
    inter = view.object_to_intermediate(points)
    got = view.intermediate_to_image(inter[:, :2])
    scale = np.abs(expected).max() + 1.0
    np.testing.assert_allclose(got, expected, atol=1e-9 * scale)

    # every voxel's resampling footprint (one voxel, s pixels, beyond its centre: the field
    # of slice k is zero from voxel -1 and n on) fits the image
    width, height = view.intermediate_size
    s = view.slice_scale(inter[:, 2])
    assert (inter[:, 0] - s).min() >= -1 - 1e-3 and (inter[:, 1] - s).min() >= -1 - 1e-3
    assert (inter[:, 0] + s).max() < width and (inter[:, 1] + s).max() < height

    # slice scales: 1 at the plane k_unit, unit_depth of the way from the nearest slice to the
    # farthest; positive and falling in compositing order, the nearest at least 1
    scales = view.slice_scale(view.slice_order)
    k_far = view.slice_order[-1]
    assert view.k_unit == pytest.approx(view.k_near + unit_depth * (k_far - view.k_near))
    assert view.slice_scale(view.k_unit) == pytest.approx(1.0, abs=1e-12)
    assert np.all(scales > 0) and np.all(np.diff(scales) <= 0)
    assert scales[0] >= 1.0 and scales[-1] <= 1.0
    if unit_depth == 0.0:
        assert scales[0] == 1.0  # the nearest slice 1:1, none enlarged
    assert view.min_slice_scale == pytest.approx(scales[-1])
    assert view.min_slice_scale / scales[0] >= MIN_SLICE_SCALE - 1e-12


@pytest.mark.parametrize("unit_depth", [0.0, UNIT_SLICE_DEPTH])
@pytest.mark.parametrize("m", MATRICES[::3], ids=lambda m: f"{m[0, 0]:.3f}")
def test_a_ray_is_one_pixel_with_its_path_length_and_depth_order(m, unit_depth, rng):
    view = factorize_view(m, SHAPE, SPACING, unit_depth=unit_depth)
    eye = eye_position(m)
    np.testing.assert_allclose(view.eye, eye[list(view.permutation)])
    for target in voxel_centres(rng, 5)[-5:]:
        direction = target - eye
        # the ray's points at the slices' k, in slice order
        k_axis = view.axis
        ks = view.slice_order.astype(np.float64)
        t = (ks - eye[k_axis]) / direction[k_axis]
        points = eye + t[:, None] * direction
        inter = view.object_to_intermediate(points)
        np.testing.assert_allclose(inter[:, :2], inter[:1, :2].repeat(len(ks), 0), atol=1e-9)
        # path length between slices: the ray's length per unit k, in index units
        expected = np.linalg.norm(direction) / abs(direction[k_axis])
        assert view.path_lengths(*inter[0, :2]) == pytest.approx(expected, rel=1e-12)
        # front to back: depth grows along the slice order
        _, depth = project(view.matrix, points)
        assert np.all(np.diff(depth) > 0)


@pytest.mark.parametrize("unit_depth", [0.0, UNIT_SLICE_DEPTH, 1.0])
def test_eye_foot_and_unit_distance(unit_depth):
    m = perspective_matrix(SHAPE, SPACING, SIZE, 0, 0, 40)
    view = factorize_view(m, SHAPE, SPACING, unit_depth=unit_depth)
    assert view.axis == 2 and view.k_step == 1  # looking along +z from in front of z = 0
    eye = eye_position(m)
    assert view.k_unit == pytest.approx(unit_depth * (SHAPE[0] - 1))
    assert view.unit_distance == pytest.approx(view.k_unit - eye[2])
    # the eye's foot: where the ray along k meets the slices
    for k in (0.0, view.k_unit, SHAPE[0] - 1.0):
        foot = view.object_to_intermediate(np.array([[eye[0], eye[1], k]]))[0, :2]
        np.testing.assert_allclose(view.eye_foot, foot, atol=1e-12)
    assert view.path_lengths(*view.eye_foot) == 1.0


def test_unit_depth_sets_the_intermediate_resolution():
    """The intermediate image holds the plane k_unit at one pixel a voxel: the deeper the unit
    slice, the larger the image (as the nearest slice's scale squared, give or take the
    margins), the same view."""
    m = perspective_matrix(SHAPE, SPACING, SIZE, 45, 0, 60)
    views = [factorize_view(m, SHAPE, SPACING, unit_depth=d) for d in (0.0, 0.5, 1.0)]
    near_scales = [float(v.slice_scale(v.k_near)) for v in views]
    assert near_scales[0] == 1.0 and 1.0 < near_scales[1] < near_scales[2]
    assert views[2].min_slice_scale == pytest.approx(1.0)
    pixels = [v.intermediate_size[0] * v.intermediate_size[1] for v in views]
    for v, s, p in zip(views[1:], near_scales[1:], pixels[1:]):
        assert p == pytest.approx(pixels[0] * s * s, rel=0.15)


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), "0.5", None, True])
def test_unit_depth_is_validated(bad):
    m = perspective_matrix(SHAPE, SPACING, SIZE, 0, 0, 40)
    with pytest.raises(InputError, match=r"unit_depth=.* must be a number in \[0, 1\]"):
        factorize_view(m, SHAPE, SPACING, unit_depth=bad)


def test_perspective_filter_sets_the_minification_threshold():
    m = perspective_matrix(SHAPE, SPACING, SIZE, 45, 0, 60)
    for name, threshold in PERSPECTIVE_FILTERS.items():
        view = factorize_view(m, SHAPE, SPACING, perspective_filter=name)
        assert view.minify_below == threshold
        scales = view.slice_scale(view.slice_order)
        reach = view.slice_reach(view.slice_order)
        np.testing.assert_array_equal(reach, np.where(scales < threshold, 1.0 / scales, 1.0))
    tent = factorize_view(m, SHAPE, SPACING, perspective_filter="tent")
    assert tent.max_reach > 1.0  # the far slices shrink: every one of them takes the tent
    bilinear = factorize_view(m, SHAPE, SPACING, perspective_filter="bilinear")
    assert bilinear.max_reach == 1.0
    with pytest.raises(InputError, match="perspective_filter='box' must be one of 'auto', "
                                         "'bilinear', 'tent'"):
        factorize_view(m, SHAPE, SPACING, perspective_filter="box")


def test_tiny_fov_converges_to_the_parallel_factorization():
    size = SIZE
    m = perspective_matrix(SHAPE, SPACING, size, 30, 20, 1e-3)
    view = factorize_view(m, SHAPE, SPACING)
    parallel = factorize_view(Camera.orbit(30, 20).matrix(SHAPE, SPACING, size), SHAPE, SPACING)
    assert view.axis == parallel.axis and view.k_step == parallel.k_step
    assert view.min_slice_scale > 1 - 1e-4
    assert view.slice_scale(view.k_near) < 1 + 1e-4
    np.testing.assert_allclose(view.shear, parallel.shear, atol=1e-5)
    assert abs(np.subtract(view.intermediate_size, parallel.intermediate_size)).max() <= 1
    np.testing.assert_allclose(view.normal_to_eye / np.abs(view.normal_to_eye).max(),
                               parallel.normal_to_eye / np.abs(parallel.normal_to_eye).max(),
                               atol=1e-5)


def test_parallel_homography_is_the_affine_warp():
    view = factorize_view(Camera.orbit(30, 20).matrix(SHAPE, SPACING, SIZE), SHAPE, SPACING)
    assert not view.perspective
    np.testing.assert_array_equal(view.homography[:2], view.warp)
    np.testing.assert_array_equal(view.homography[2], [0, 0, 1])
    np.testing.assert_array_equal(view.slice_scale(view.slice_order), 1.0)


@pytest.mark.parametrize("az, el", [(0, 0), (45, 0), (30, 35), (120, -60)])
def test_too_close_an_eye_is_refused_with_the_distance_that_works(az, el):
    spacing_xyz = np.array(SPACING[::-1])
    centre = (np.array(SHAPE[::-1]) - 1) / 2
    inside = perspective_matrix(SHAPE, SPACING, SIZE, az, el, 60, distance=2.0)
    with pytest.raises(InputError, match=r"inside the volume .* at least ([0-9.]+) mm") as info:
        factorize_view(inside, SHAPE, SPACING)
    need = float(info.value.args[0].split("at least ")[1].split(" mm")[0])
    # at the stated distance it factors, a little closer it does not
    ok = perspective_matrix(SHAPE, SPACING, SIZE, az, el, 60, distance=need * 1.001)
    view = factorize_view(ok, SHAPE, SPACING)
    eye = eye_position(ok)
    assert np.linalg.norm((eye - centre) * spacing_xyz) == pytest.approx(need * 1.001)
    assert worst_shear(eye, SHAPE[::-1], view.axis) <= MAX_SHEAR
    with pytest.raises(InputError, match="too close"):
        factorize_view(perspective_matrix(SHAPE, SPACING, SIZE, az, el, 60, distance=need * 0.99),
                       SHAPE, SPACING)


def test_most_random_pinholes_factor():
    rng = np.random.default_rng(5)
    ok = [factors(perspective_matrix(SHAPE, SPACING, SIZE, *rng.uniform([-180, -90], [180, 90]),
                                     rng.uniform(5, 60))) for _ in range(200)]
    assert np.mean(ok) > 0.9


def test_volume_behind_the_eye_is_refused():
    behind = perspective_matrix(SHAPE, SPACING, SIZE, 0, 0, 40, distance=-80.0)
    with pytest.raises(InputError, match="behind the eye"):
        factorize_view(behind, SHAPE, SPACING)


def test_central_ray_errs_less_than_the_corner_vote():
    """The measurement behind factor.principal_axis's default: over random perspective views of
    several box shapes, how often and by how much each rule's axis exceeds the smallest worst
    shear any axis has."""
    rng = np.random.default_rng(3)
    excess = {"central": [], "vote": []}
    for shape, spacing in [(SHAPE, SPACING), ((64, 64, 64), (1, 1, 1)), ((113, 256, 256), (2, 1, 1))]:
        counts = shape[::-1]
        for _ in range(500):
            az, el = rng.uniform(-180, 180), rng.uniform(-90, 90)
            m = perspective_matrix(shape, spacing, (100, 100), az, el, rng.uniform(10, 90))
            eye = eye_position(m)
            shears = [worst_shear(eye, counts, a) for a in range(3)]
            for rule in excess:
                excess[rule].append(shears[principal_axis(eye, counts, rule)] - min(shears))
    central, vote = (np.array(excess[r]) for r in ("central", "vote"))
    assert (central > 1e-12).mean() < (vote > 1e-12).mean()
    assert np.isfinite(central).all()
    assert central.mean() < np.where(np.isfinite(vote), vote, 10.0).mean()


def test_huge_distance_is_finite_and_parallel_like():
    m = perspective_matrix(SHAPE, SPACING, SIZE, 30, 20, 40, distance=1e9, zoom=1e7)
    view = factorize_view(m, SHAPE, SPACING)
    assert view.perspective and view.min_slice_scale > 1 - 1e-6
    assert np.all(np.isfinite(view.homography)) and math.isfinite(view.unit_distance)
