import numpy as np
import pytest

from shearwarp_cl import Shading, TransferFunction, Volume
from shearwarp_cl.classify import classify_volume
from shearwarp_cl.errors import InputError
from shearwarp_cl.factor import permuted_order
from shearwarp_cl.rle import (EXTENT_SCANLINES, MAX_RUN, SCANLINES_PER_OFFSET, encode_axis,
                              occupied_rows, split_runs)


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


def walk_scanlines(encoding):
    """Each scanline's runs, read the way the compositing kernel reads them: from the offsets
    kept for every SCANLINES_PER_OFFSET-th scanline, then run after run until the scanline's
    length is covered. Returns [(first run, first voxel, runs)] per scanline."""
    ni, nj, nk = encoding.counts
    runs = encoding.run_lengths.tolist()
    lines = []
    for line in range(nj * nk):
        if line % SCANLINES_PER_OFFSET == 0:
            run, voxel = encoding.scan_offsets[line // SCANLINES_PER_OFFSET].tolist()
        first = (run, voxel)
        covered, own = runs[run], [runs[run]]
        run += 1
        while covered < ni:
            stored, transparent = runs[run], runs[run + 1]
            own += [stored, transparent]
            voxel += stored
            covered += stored + transparent
            run += 2
        assert covered == ni
        lines.append((*first, own))
    assert (run, voxel) == tuple(encoding.scan_offsets[-1])
    assert run == len(runs) and voxel == encoding.voxel_count
    return lines


def test_runs_alternate_and_cover_every_scanline(rng):
    classified = classified_random(rng, shape=(7, 9, 23))  # 63 scanlines along z: 4 offsets
    encoding = encode_axis(classified, 2, 0.2)
    assert encoding.run_lengths.dtype == np.uint8
    assert encoding.scan_offsets.shape == (-(-63 // SCANLINES_PER_OFFSET) + 1, 2)
    stored = classified.stored(0.2).transpose(permuted_order(2)).reshape(63, -1)
    for line, (_, voxel, runs) in enumerate(walk_scanlines(encoding)):
        assert len(runs) % 2 == 1  # transparent first and last
        # stored runs add up to the stored voxels of the scanline, and are where they are
        mask = np.repeat(np.arange(len(runs)) % 2 == 1, runs)
        np.testing.assert_array_equal(mask, stored[line])
        # only the first and last run of a scanline may be empty (no run here is long)
        assert all(length > 0 for length in runs[1:-1])


def test_runs_longer_than_a_byte_are_split_by_empty_runs():
    """Transparent 300 = 255, 0, 45; stored 511 = 255, 0, 255, 0, 1; 255 is one byte."""
    data = np.zeros((1, 3, 1100), np.uint8)
    data[0, 0, 300:811] = 255           # 300 transparent, 511 stored, 289 transparent
    data[0, 1, :255] = 255              # 255 stored, 845 transparent
    tf = TransferFunction([(0, 0.0), (255, 1.0)])
    classified = classify_volume(Volume(data), tf)
    encoding = encode_axis(classified, 2, 0.5)  # scanlines along x
    lines = walk_scanlines(encoding)
    assert lines[0][2] == [255, 0, 45, 255, 0, 255, 0, 1, 255, 0, 34]
    assert lines[1][2] == [0, 255, 255, 0, 255, 0, 255, 0, 80]
    assert lines[2][2] == [255, 0, 255, 0, 255, 0, 255, 0, 80]
    assert lines[1][:2] == (11, 511) and lines[2][:2] == (20, 766)
    voxels, _ = encoding.decode()
    np.testing.assert_array_equal(voxels[..., -1] > 0.5, data > 0)


def test_split_runs_keeps_the_alternation():
    lengths = np.array([0, 1, 254, 255, 256, 510, 511, 765, 766, 0])
    values, entries = split_runs(lengths)
    np.testing.assert_array_equal(entries, [1, 1, 1, 1, 3, 3, 5, 5, 7, 1])
    assert values.dtype == np.uint8 and values.size == entries.sum()
    # each run's entries add up to it, its even entries are MAX_RUN but the last
    first = np.cumsum(entries) - entries
    for length, start, count in zip(lengths, first, entries):
        own = values[start:start + count].astype(int)
        assert own.sum() == length and np.all(own[1:-1:2] == 0)
        assert np.all(own[:-1:2] == MAX_RUN)


def test_unshaded_encoding_stores_no_normals_and_reports_bytes(rng):
    encoding = encode_axis(classified_random(rng), 0, 0.05)
    assert encoding.normals is None
    assert encoding.nbytes == (encoding.run_lengths.nbytes + encoding.scan_offsets.nbytes
                               + encoding.occupied_rows.nbytes + encoding.row_extents.nbytes
                               + encoding.voxels.nbytes)


def test_fully_transparent_volume_encodes_to_no_voxels(rng):
    classified = classify_volume(Volume(np.zeros((3, 4, 5), np.uint8)), TransferFunction([(0, 0.0), (1, 1.0)]))
    encoding = encode_axis(classified, 1, 0.0)
    assert encoding.voxel_count == 0
    assert encoding.run_lengths.size == np.prod(encoding.counts[1:])


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_occupied_rows_span_each_slices_first_to_last_stored_scanline(axis, rng):
    classified = classified_random(rng, shape=(9, 12, 10))
    # slices with nothing, with one scanline, and rows stored only at a slice's edges
    classified.voxels[..., -1][classified.voxels[..., -1] < 0.5] = 0.0
    encoding = encode_axis(classified, axis, 0.05)
    voxels, _ = encoding.decode()
    stored = (voxels[..., -1] > 0).any(axis=2)  # [k, j]: the scanline stores a voxel
    nj = encoding.counts[1]
    expected = [(np.flatnonzero(row)[0], np.flatnonzero(row)[-1] + 1) if row.any() else (0, 0)
                for row in stored]
    assert encoding.occupied_rows.dtype == np.int32
    np.testing.assert_array_equal(encoding.occupied_rows, expected)
    assert all(0 <= a <= b <= nj for a, b in encoding.occupied_rows)


def test_occupied_rows_of_empty_full_and_edge_slices():
    # 3 slices of 4 scanlines: nothing; every scanline; only the first and the last
    counts = np.array([[0, 0, 0, 0], [1, 2, 3, 1], [5, 0, 0, 2]])
    offsets = np.concatenate(([0], np.cumsum(counts.ravel())))
    np.testing.assert_array_equal(occupied_rows(offsets, 4, 3), [[0, 0], [0, 4], [0, 4]])
    counts = np.array([[0, 1, 0, 0], [0, 0, 0, 7]])
    offsets = np.concatenate(([0], np.cumsum(counts.ravel())))
    np.testing.assert_array_equal(occupied_rows(offsets, 4, 2), [[1, 2], [3, 4]])


def decoded_row_extents(encoding):
    """The row extents from the decoded voxels, one scanline at a time."""
    voxels, _ = encoding.decode()
    stored = voxels[..., -1] > 0  # [k, j, i]
    ni, nj, nk = encoding.counts
    expected = np.zeros((nk, -(-nj // EXTENT_SCANLINES), 2), np.int64)
    expected[..., 0] = ni
    for k, j in zip(*np.nonzero(stored.any(axis=2))):
        i, g = np.flatnonzero(stored[k, j]), j // EXTENT_SCANLINES
        expected[k, g] = min(expected[k, g, 0], i[0]), max(expected[k, g, 1], i[-1] + 1)
    return expected


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_row_extents_bound_each_slices_stored_voxels(axis, rng):
    """Per slice and per EXTENT_SCANLINES scanlines, the voxels from the first to the last
    stored one along i ((ni, 0) where none is), as the decoded voxels give them."""
    classified = classified_random(rng, shape=(9, 37, 40))
    classified.voxels[..., -1][classified.voxels[..., -1] < 0.7] = 0.0
    encoding = encode_axis(classified, axis, 0.05)
    assert encoding.row_extents.dtype == np.uint16
    np.testing.assert_array_equal(encoding.row_extents, decoded_row_extents(encoding))


def test_row_extents_reach_past_runs_longer_than_a_byte():
    """A leading or trailing transparent run over MAX_RUN continues past the empty stored run
    that splits it; a voxel at a scanline's end leaves an empty trailing run."""
    data = np.zeros((2, 20, 1100), np.uint8)
    data[0, 0, 300:811] = 255   # split leading (255, 0, 45) and trailing runs
    data[0, 1, :255] = 255
    data[0, 17, 600] = 255      # the second group of scanlines
    data[1, 5, 1099] = 255      # the last voxel
    classified = classify_volume(Volume(data), TransferFunction([(0, 0.0), (255, 1.0)]))
    encoding = encode_axis(classified, 2, 0.5)
    np.testing.assert_array_equal(encoding.row_extents,
                                  [[[0, 811], [600, 601]], [[1099, 1100], [1100, 0]]])
    np.testing.assert_array_equal(encoding.row_extents, decoded_row_extents(encoding))


def test_bad_axis():
    with pytest.raises(InputError, match="axis"):
        encode_axis(None, 3, 0.1)
