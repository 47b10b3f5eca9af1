"""The factorization against the view matrix itself: projecting voxel centres through P, S and
the warp must land where M puts them, for every kind of view."""

import numpy as np
import pytest

from shearwarp_cl import Camera
from shearwarp_cl.errors import InputError
from shearwarp_cl.factor import (PERMUTATIONS, ParallelView, ViewFactorization, factor_matrix,
                                 factorize_view, permuted_order)

SHAPE = (17, 23, 29)  # (nz, ny, nx): all different, so a wrong permutation shows
SPACING = (1.3, 0.9, 1.1)
SIZE = (96, 80)


def random_views(n, seed=7):
    rng = np.random.default_rng(seed)
    views = []
    for _ in range(n):
        views.append(Camera.orbit(*rng.uniform([-180, -90, -180], [180, 90, 180]), zoom=rng.uniform(0.5, 2)))
    # general affine matrices too: shear and anisotropic scale in the view
    for _ in range(n // 2):
        m = np.eye(4)
        m[:3, :3] = rng.normal(size=(3, 3)) * 3
        m[:3, 3] = rng.normal(size=3) * 20
        views.append(Camera.from_matrix(m))
    return views


def principal_views():
    views = []
    for az, el in [(0, 0), (180, 0), (90, 0), (-90, 0), (0, 90), (0, -90)]:
        views.append(Camera.orbit(az, el))
    for angle in (0.0, 45.0, 90.0):
        views += [Camera.orbit(angle, 0), Camera.orbit(0, angle), Camera.orbit(angle, angle)]
    return views


def switch_azimuth():
    """Azimuth at which x and z are equally parallel to the view for SHAPE/SPACING (el = 0)."""
    dz, _, dx = SPACING
    # the ray's index-space direction is (sin a / dx, 0, cos a / dz): equal when tan a = dx / dz
    return np.degrees(np.arctan2(dx, dz))


def near_switch_views():
    a = switch_azimuth()
    return [Camera.orbit(a + e, 0) for e in (-1e-6, 0.0, 1e-6)] + \
        [Camera.orbit(a + e, 17) for e in (-1e-6, 1e-6)]


def voxel_centres(shape, rng, n=200):
    corners = np.array([[x, y, z] for x in (0, shape[2] - 1) for y in (0, shape[1] - 1) for z in (0, shape[0] - 1)])
    inner = rng.integers(0, np.array(shape[::-1]), size=(n, 3))
    return np.concatenate([corners, inner]).astype(np.float64)


ALL_VIEWS = random_views(120) + principal_views() + near_switch_views()


@pytest.mark.parametrize("camera", ALL_VIEWS, ids=lambda c: repr(c)[:60])
def test_warp_shear_permute_equals_view_matrix(camera, rng):
    m = camera.matrix(SHAPE, SPACING, SIZE)
    view = factorize_view(m, SHAPE, SPACING)
    points = voxel_centres(SHAPE, rng)
    expected = (np.c_[points, np.ones(len(points))] @ m.T)[:, :2]
    sheared = view.object_to_intermediate(points)
    got = view.intermediate_to_image(sheared[:, :2])
    scale = np.abs(m[:2, :3]).sum() * max(SHAPE)
    np.testing.assert_allclose(got, expected, atol=1e-9 * scale)

    # every voxel's bilinear footprint (it reaches one pixel right and down) fits the image
    width, height = view.intermediate_size
    assert sheared[:, 0].min() >= 0 and sheared[:, 1].min() >= 0
    assert sheared[:, 0].max() + 1 < width and sheared[:, 1].max() + 1 < height

    # slices go front to back: depth grows along the slice order at a fixed intermediate pixel
    order = view.slice_order
    ti, tj = view.slice_translation(order)
    x, y = 3.25, 4.5
    object_points = np.zeros((len(order), 3))
    for axis, values in zip(view.permutation, (x - ti, y - tj, order)):
        object_points[:, axis] = values
    depth = np.c_[object_points, np.ones(len(order))] @ m[2]
    assert np.all(np.diff(depth) > 0)
    uv = np.c_[object_points, np.ones(len(order))] @ m[:2].T
    np.testing.assert_allclose(uv, uv[:1].repeat(len(order), 0), atol=1e-9 * scale)


@pytest.mark.parametrize("camera", ALL_VIEWS[:40], ids=lambda c: repr(c)[:60])
def test_principal_axis_is_most_parallel_and_path_length_matches(camera):
    m = camera.matrix(SHAPE, SPACING, SIZE)
    view = factorize_view(m, SHAPE, SPACING)
    ray = np.linalg.solve(m[:3, :3], [0, 0, 1])
    assert abs(ray[view.axis]) == pytest.approx(np.abs(ray).max())
    assert view.path_length == pytest.approx(np.linalg.norm(ray) / abs(ray[view.axis]))
    assert view.path_length <= np.sqrt(3) + 1e-12


def test_axis_changes_exactly_across_the_switch():
    a = switch_azimuth()
    before = factorize_view(Camera.orbit(a - 1e-6, 0).matrix(SHAPE, SPACING, SIZE), SHAPE, SPACING)
    after = factorize_view(Camera.orbit(a + 1e-6, 0).matrix(SHAPE, SPACING, SIZE), SHAPE, SPACING)
    assert {before.axis, after.axis} == {0, 2}
    # at the switch the shear is 1 along the other axis on both sides
    assert abs(before.shear[0] if before.axis == 2 else before.shear[1]) == pytest.approx(1, abs=1e-6)
    assert before.path_length == pytest.approx(after.path_length, abs=1e-6)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_permuted_order_matches_permutation(axis):
    data = np.arange(np.prod(SHAPE)).reshape(SHAPE)
    perm = PERMUTATIONS[axis]
    permuted = data.transpose(permuted_order(axis))
    counts_xyz = SHAPE[::-1]
    assert permuted.shape == tuple(counts_xyz[a] for a in perm)[::-1]
    xyz = np.array([3, 5, 7])
    ijk = xyz[list(perm)]
    assert permuted[ijk[2], ijk[1], ijk[0]] == data[xyz[2], xyz[1], xyz[0]]


def test_slice_tables_are_floor_and_fraction():
    view = factorize_view(Camera.orbit(31, 22).matrix(SHAPE, SPACING, SIZE), SHAPE, SPACING)
    shift, frac = view.slice_tables()
    ti, tj = view.slice_translation(view.slice_order)
    np.testing.assert_allclose(shift[:, 0] + frac[:, 0], ti, atol=1e-6)
    np.testing.assert_allclose(shift[:, 1] + frac[:, 1], tj, atol=1e-6)
    assert frac.min() >= 0 and frac.max() < 1


@pytest.mark.parametrize("angles", [(0, 0), (10, 0), (60, 0), (90, 0), (0, 30), (31, 22),
                                    (45, 0), (-140, 60)])
def test_zero_fractions_say_which_slice_fractions_are_all_zero(angles):
    """The compositing kernel drops the tap of weight zero along an axis where the view says
    every slice's fraction is zero: the claim must hold for the fractions the kernel computes
    (slice_tables' float32 ones, bit for bit), and views along a volume axis or at elevation
    0 must make it."""
    view = factorize_view(Camera.orbit(*angles).matrix(SHAPE, SPACING, SIZE), SHAPE, SPACING)
    _, frac = view.slice_tables()
    assert view.zero_fractions == tuple(bool((frac[:, c] == 0).all()) for c in (0, 1))
    if angles[1] == 0 and angles[0] % 90 == 0:
        assert view.zero_fractions == (True, True)
    elif angles[1] == 0:  # rotation about the vertical axis only: the y scanlines stay put
        assert any(view.zero_fractions)
    elif angles == (31, 22):
        assert view.zero_fractions == (False, False)


@pytest.mark.parametrize("camera", random_views(12, seed=3) + principal_views()
                         + [Camera.orbit(30, 20, fov=40),
                            Camera.look_at((300.0, 40.0, 90.0), (0.0, 0.0, 0.0)),
                            Camera.look_at((300.0, 40.0, 90.0), (0.0, 0.0, 0.0), fov=30)],
                         ids=lambda c: repr(c)[:60])
def test_a_frame_factors_the_same_numbers_without_numpy(camera):
    """A render loop factors matrix rows into plain numbers (Camera.matrix_rows, factor_matrix):
    the same numbers, to the bit, as the matrix's full factorization."""
    rows = camera.matrix_rows(SHAPE, SPACING, SIZE)
    matrix = camera.matrix(SHAPE, SPACING, SIZE)
    assert rows == matrix.tolist()
    view = factorize_view(matrix, SHAPE, SPACING)
    lean = factor_matrix(rows, SHAPE, SPACING)
    if view.perspective:
        assert lean.perspective and lean.counts == view.counts
        return
    assert isinstance(lean, ParallelView) and not lean.perspective
    for name in ("axis", "permutation", "counts", "shear", "offset", "k_step", "k_first",
                 "intermediate_size", "path_length", "zero_fractions"):
        assert getattr(lean, name) == getattr(view, name), name
    np.testing.assert_array_equal(np.reshape(lean.warp, (2, 3)), view.warp)
    np.testing.assert_array_equal(np.reshape(lean.normal_to_eye, (3, 3)), view.normal_to_eye)
    full = ViewFactorization.from_parallel(lean)
    for name in ("warp", "view_direction", "normal_to_eye", "matrix"):
        np.testing.assert_array_equal(getattr(full, name), getattr(view, name), err_msg=name)
        assert getattr(full, name).dtype == np.float64


def test_matrix_rows_of_other_numbers_factor_as_the_array():
    """Rows of ints, or a homogeneous scale other than 1, factor as the float64 array does."""
    m = [[2, 0, 0, 5], [0, 3, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1]]
    full = ViewFactorization.from_parallel(factor_matrix(m, SHAPE, SPACING))
    view = factorize_view(np.array(m, np.float64), SHAPE, SPACING)
    assert full.matrix.dtype == full.warp.dtype == np.float64
    np.testing.assert_array_equal(full.warp, view.warp)
    scaled = (np.array(m, np.float64) * 4.0).tolist()
    assert factor_matrix(scaled, SHAPE, SPACING) == factor_matrix(m, SHAPE, SPACING)._replace(
        rows=factor_matrix(scaled, SHAPE, SPACING).rows)
    for bad in ([[1.0, 0.0, 0.0, float("nan")]] + m[1:], [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                m[:3] + [[0, 0, 0, "1"]], [1.0, 0.0, 0.0, 1.0]):
        with pytest.raises(InputError, match="finite 4x4"):
            factor_matrix(bad, SHAPE, SPACING)
