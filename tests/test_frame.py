"""The frame record: every field where kernels/frame.h reads it."""

import numpy as np
import pytest

from shearwarp_cl import Camera
from shearwarp_cl.factor import factor_matrix, factorize_view
from shearwarp_cl.frame import FRAME_DTYPE, FrameRecords, dense_rows
from shearwarp_cl.tables import correction_stencil
from shearwarp_cl.warp import affine_inverse_values, inverse_warp

SHAPE = (40, 52, 64)
SPACING = (1.5, 1.0, 0.8)


@pytest.mark.parametrize("camera", [Camera.orbit(31, 22), Camera.orbit(-120, -50),
                                    Camera.orbit(20, 10, fov=40)], ids=["parallel", "below",
                                                                        "perspective"])
def test_record_fields(runtime, camera):
    view = factorize_view(camera.matrix(SHAPE, SPACING, (300, 200)), SHAPE, SPACING)
    warp = view.homography if view.perspective else view.warp
    records = FrameRecords(runtime)
    records.write(view, max_ray_opacity=0.9, inverse_warp=inverse_warp(warp), out_size=(300, 200),
                  extent_rows=8)
    record = records._current
    h = record.header[0]  # the record read through kernels/frame.h's layout
    assert h["extent_rows"] == 8
    assert (h["ni"], h["nj"], h["nk"]) == view.counts
    assert (h["k_first"], h["k_step"]) == (view.k_first, view.k_step)
    assert (h["width"], h["height"]) == view.intermediate_size
    assert (h["out_width"], h["out_height"]) == (300, 200)
    assert h["max_ray_opacity"] == np.float32(0.9)
    assert h["path_length"] == np.float32(view.path_length)
    np.testing.assert_array_equal(h["normal_to_eye"],
                                  np.asarray(view.normal_to_eye, np.float32).ravel())
    inverse = np.asarray(inverse_warp(warp), np.float32)
    np.testing.assert_array_equal(h["inverse"], inverse[:2].ravel())
    np.testing.assert_array_equal(h["inverse_q"], inverse[2] if inverse.shape[0] == 3
                                  else np.float32([0, 0, 1]))
    if view.perspective:
        np.testing.assert_array_equal((h["eye_x"], h["eye_y"]), np.float32(view.eye_foot))
        assert h["inverse_d2"] == np.float32(1.0 / view.unit_distance ** 2)
        assert h["dense_rows"] == dense_rows(view, runtime.rows_per_item())
        np.testing.assert_array_equal(record.table, view.perspective_slice_table())
    else:
        # the kernel places slice k at k * shear + offset (slice_position): the doubles exactly
        translation = (*view.shear, *view.offset)
        np.testing.assert_array_equal(h["translation64"], translation)
        np.testing.assert_array_equal(h["translation"], np.float32(translation))
        assert record.table.shape == (0, 8)  # no slice table
    first, weights = correction_stencil(view.path_length)
    assert h["correction_row"] == first
    np.testing.assert_array_equal(h["correction_weights"], np.float32(weights))


def test_record_extent_rows_default_to_none(runtime):
    """A record written without extent_rows (a warp on its own) tells the warp to read no row
    extents, also when the record last held some."""
    records = FrameRecords(runtime)
    for _ in range(2):  # both records of the pair
        records.write(out_size=(8, 8), extent_rows=8)
    for _ in range(2):
        records.write(out_size=(8, 8))
        assert records._current.header[0]["extent_rows"] == 0


@pytest.mark.parametrize("path", [0.5, 2.0])
def test_record_leaves_other_path_lengths_to_the_host(runtime, path):
    """A path length outside the precomputed correction tables (resampled volumes) gets no
    stencil: correction_row -1, and DeviceTables writes that table from the host."""
    records = FrameRecords(runtime)
    records.write(normal_to_eye=np.eye(3), path_length=1.5)
    records.write(normal_to_eye=np.eye(3), path_length=1.5)
    records.write(normal_to_eye=np.eye(3), path_length=path)  # the first record again
    assert records._current.header[0]["correction_row"] == -1


@pytest.mark.parametrize("camera", [Camera.orbit(31, 22), Camera.orbit(-120, -50),
                                    Camera.orbit(90, 0)], ids=["parallel", "below", "axis"])
def test_parallel_record_in_one_pack_is_the_record_field_by_field(runtime, camera):
    """write_parallel (a frame's hot path: one struct pack of plain numbers) fills every field
    a parallel frame's kernels read as write does from the full factorization."""
    rows = camera.matrix_rows(SHAPE, SPACING, (300, 200))
    lean = factor_matrix(rows, SHAPE, SPACING)
    view = factorize_view(camera.matrix(SHAPE, SPACING, (300, 200)), SHAPE, SPACING)
    by_field, packed = FrameRecords(runtime), FrameRecords(runtime)
    by_field.write(view, max_ray_opacity=0.9, inverse_warp=inverse_warp(view.warp),
                   out_size=(300, 200), extent_rows=8, tables=3)
    packed.write_parallel(lean, max_ray_opacity=0.9, inverse_warp=affine_inverse_values(lean.warp),
                          out_size=(300, 200), extent_rows=8, tables=3)
    a, b = by_field._current.header[0], packed._current.header[0]
    for name in FRAME_DTYPE.names:
        if name not in ("eye_x", "eye_y", "inverse_d2", "dense_rows"):  # perspective's
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    # a full factorization goes the same way
    packed.write_parallel(view, max_ray_opacity=0.9, inverse_warp=affine_inverse_values(view.warp),
                          out_size=(300, 200), extent_rows=8, tables=3)
    assert packed._current.header.tobytes() == b.tobytes()
