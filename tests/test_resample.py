import numpy as np
import pytest

from shearwarp_cl import Camera, InputError, Shading, TransferFunction, Volume
from shearwarp_cl.classify import classify_volume
from shearwarp_cl.factor import factorize_view
from shearwarp_cl.resample import (resampled_view, upsample_classified, upsampled_matrix,
                                   upsampling_factors)


def classified_ramp(shading=None):
    z, y, x = np.mgrid[0:5, 0:6, 0:7]
    data = (10 * x + 3 * y + 20 * z).astype(np.float32)
    tf = TransferFunction([(0.0, 0.0), (200.0, 1.0)], color=[(0.0, (1.0, 0.0, 0.0)), (200.0, (0.0, 0.0, 1.0))])
    return classify_volume(Volume(data, spacing=(2.0, 1.0, 0.5)), tf, shading)


@pytest.mark.parametrize("factors", [(1, 1, 4), (2, 2, 1), (2, 1, 2), (4, 2, 2)])
def test_upsampling_interpolates_linearly_and_keeps_the_original_voxels(factors):
    classified = classified_ramp()
    fine = upsample_classified(classified, factors)
    fx, fy, fz = factors
    pad = [1 if f > 1 else 0 for f in factors]  # a zero voxel at each end of upsampled axes
    nz, ny, nx = classified.shape
    assert fine.shape == tuple((n + 2 * p - 1) * f + 1 for n, p, f in
                               zip((nz, ny, nx), pad[::-1], (fz, fy, fx)))
    inner = tuple(slice(p * f, p * f + (n - 1) * f + 1, f) for n, p, f in
                  zip((nz, ny, nx), pad[::-1], (fz, fy, fx)))
    np.testing.assert_allclose(fine.voxels[inner], classified.voxels, atol=1e-6)
    assert fine.spacing == pytest.approx((2.0 / fz, 1.0 / fy, 0.5 / fx))
    # opacity is linear in the data inside the volume, so it stays linear in the index there,
    # and falls linearly to zero over one original voxel beyond it
    alpha = fine.voxels[..., -1]
    z, y, x = np.mgrid[0:fine.shape[0], 0:fine.shape[1], 0:fine.shape[2]]
    ox, oy, oz = x / fx - pad[0], y / fy - pad[1], z / fz - pad[2]  # original coordinates
    expected = (10 * ox + 3 * oy + 20 * oz) / 200.0
    interior = (ox >= 0) & (ox <= nx - 1) & (oy >= 0) & (oy <= ny - 1) & (oz >= 0) & (oz <= nz - 1)
    np.testing.assert_allclose(alpha[interior], expected[interior], atol=1e-6)
    # beyond the volume the zero-padded field fades linearly to zero over one original voxel:
    # the value at the nearest point inside times (1 - distance) per axis it lies beyond
    fade = np.ones_like(expected)
    clamped = []
    for o, n in ((ox, nx), (oy, ny), (oz, nz)):
        fade *= 1.0 - np.clip(np.maximum(-o, o - (n - 1)), 0.0, 1.0)
        clamped.append(np.clip(o, 0, n - 1))
    edge = (10 * clamped[0] + 3 * clamped[1] + 20 * clamped[2]) / 200.0
    np.testing.assert_allclose(alpha[~interior], (edge * fade)[~interior], atol=1e-6)
    if pad[0]:
        edge = fine.voxels[inner[0], inner[1], -1, -1]  # the last zero layer along x
        np.testing.assert_array_equal(edge, 0.0)


def test_normals_are_requantised_from_interpolated_vectors():
    classified = classified_ramp(Shading())
    fine = upsample_classified(classified, (1, 1, 2))
    np.testing.assert_array_equal(fine.normals[2:-2:2], classified.normals)
    # a linear field has one gradient direction everywhere, in between too
    assert len(np.unique(fine.normals[1:-1, 1:-1, 1:-1])) <= 2


def test_resampled_view_projects_like_the_original():
    classified = classified_ramp()
    shape, spacing = classified.shape, classified.spacing
    matrix = Camera.orbit(37, 21).matrix(shape, spacing, (64, 64))
    view = factorize_view(matrix, shape, spacing)
    factors = upsampling_factors(view.axis, 4, 2)
    fine = upsample_classified(classified, factors)
    fine_view = resampled_view(matrix, view, fine.shape, fine.spacing, factors)
    assert fine_view.axis == view.axis
    assert fine_view.path_length == pytest.approx(view.path_length / 4)
    point = np.array([3.0, 2.0, 1.0])
    fine_point = (point + 1) * np.array(factors)  # every axis is upsampled here, so padded
    expected = (matrix @ np.append(point, 1))[:2]
    got = fine_view.intermediate_to_image(fine_view.object_to_intermediate(fine_point)[:2])
    np.testing.assert_allclose(got, expected, atol=1e-9)
    np.testing.assert_allclose(upsampled_matrix(matrix, factors) @ np.append(fine_point, 1),
                               matrix @ np.append(point, 1))


@pytest.mark.parametrize("args", [(2, 3, 1), (2, 1, 3), (5, 1, 1)])
def test_bad_factors(args):
    with pytest.raises(InputError):
        upsampling_factors(*args)
