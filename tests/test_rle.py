import numpy as np
import pytest

from shearwarp_cl import Shading, TransferFunction, Volume
from shearwarp_cl.classify import classify_volume
from shearwarp_cl.errors import InputError
from shearwarp_cl.factor import permuted_order
from shearwarp_cl.rle import encode_axis


def classified_random(rng, shape=(7, 9, 11), rgb=False, shading=None):
    data = rng.integers(0, 256, size=shape).astype(np.uint8)
    # long transparent and opaque stretches, plus isolated voxels, plus empty scanlines
    data[:, :, :3] = 0
    data[:, 2, :] = 0
    data[3, :, 5:9] = 255
    color = [(0, (1.0, 0.0, 0.0)), (255, (0.0, 0.5, 1.0))] if rgb else None
    tf = TransferFunction([(0, 0.0), (255, 1.0)], color=color)
    return classify_volume(Volume(data), tf, shading)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("threshold", [0.0, 0.3, 0.99])
@pytest.mark.parametrize("rgb", [False, True])
def test_decode_gives_back_the_thresholded_classified_volume(axis, threshold, rgb, rng):
    classified = classified_random(rng, rgb=rgb, shading=Shading())
    encoding = encode_axis(classified, axis, threshold)
    voxels, normals = encoding.decode()
    order = permuted_order(axis)
    expected = classified.voxels.transpose(order + (3,)).copy()
    keep = expected[..., -1] > np.float32(threshold)
    expected[~keep] = 0
    np.testing.assert_array_equal(voxels, expected)
    expected_normals = np.where(keep, classified.normals.transpose(order), 0)
    np.testing.assert_array_equal(normals, expected_normals)
    assert encoding.voxel_count == keep.sum()


def test_runs_alternate_and_cover_every_scanline(rng):
    classified = classified_random(rng)
    encoding = encode_axis(classified, 2, 0.2)
    ni, nj, nk = encoding.counts
    per_line = np.add.reduceat(encoding.run_lengths.astype(np.int64), encoding.run_offsets[:-1])
    assert np.all(per_line == ni)
    runs = np.diff(encoding.run_offsets)
    assert np.all(runs % 2 == 1)  # transparent first and last
    # stored runs add up to the stored voxels of each scanline
    rank = np.arange(encoding.run_lengths.size) - np.repeat(encoding.run_offsets[:-1], runs)
    stored = np.where(rank % 2 == 1, encoding.run_lengths, 0)
    np.testing.assert_array_equal(np.add.reduceat(stored, encoding.run_offsets[:-1]),
                                  np.diff(encoding.voxel_offsets))
    # only the first and last run of a scanline may be empty
    inner = (rank > 0) & (rank < np.repeat(runs, runs) - 1)
    assert np.all(encoding.run_lengths[inner] > 0)


def test_unshaded_encoding_stores_no_normals_and_reports_bytes(rng):
    encoding = encode_axis(classified_random(rng), 0, 0.05)
    assert encoding.normals is None
    assert encoding.nbytes == (encoding.run_lengths.nbytes + encoding.run_offsets.nbytes
                               + encoding.voxel_offsets.nbytes + encoding.voxels.nbytes)


def test_fully_transparent_volume_encodes_to_no_voxels(rng):
    classified = classify_volume(Volume(np.zeros((3, 4, 5), np.uint8)), TransferFunction([(0, 0.0), (1, 1.0)]))
    encoding = encode_axis(classified, 1, 0.0)
    assert encoding.voxel_count == 0
    assert encoding.run_lengths.size == np.prod(encoding.counts[1:])


def test_bad_axis():
    with pytest.raises(InputError, match="axis"):
        encode_axis(None, 3, 0.1)
