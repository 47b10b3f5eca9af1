"""The min-max octree, the summed-area tables and the stretch lists (shearwarp_cl.octree),
held to brute force: per-node extrema by padding, transparency by classifying every voxel,
stretches by walking every node row."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shearwarp_cl import TransferFunction
from shearwarp_cl.errors import InputError
from shearwarp_cl.octree import (
    MAX_MEMORY_FRACTION, MAX_SAT_VALUE_CELLS, IndexSpace, MinMaxOctree, gradient_opacity_sat,
    node_transparency, occupied_node_rows, opacity_sat, stretch_lists,
)
from shearwarp_cl.shading import gradient_magnitude, gradients
from shearwarp_cl.volume import permuted_order

SETTINGS = settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


# -- brute force --------------------------------------------------------------------------


def padded_blocks(a, base):
    """``a`` padded with its edge values to whole blocks and split: (nz_b, ny_b, nx_b, B**3)."""
    counts = [-(-n // base) for n in a.shape]
    p = np.pad(a, [(0, c * base - n) for c, n in zip(counts, a.shape)], mode="edge")
    b = p.reshape(counts[0], base, counts[1], base, counts[2], base)
    return b.transpose(0, 2, 4, 1, 3, 5).reshape(*counts, -1)


def node_voxel_opacity_max(alpha, base):
    """Largest classified opacity per base node (the node's own voxels only)."""
    return padded_blocks(alpha, base).max(axis=-1)


def classified_opacity(tf, data, gm=None):
    return tf.classify(data, gm)[0]


def random_volume(rng, shape, dtype):
    if dtype == np.float32:
        data = rng.normal(0.0, 50.0, size=shape).astype(np.float32)
    else:
        info = np.iinfo(dtype)
        lo, hi = max(int(info.min), -3000), min(int(info.max), 3000)
        data = rng.integers(lo, hi + 1, size=shape).astype(dtype)
    # Constant regions (single-value nodes) and a smooth ramp, as in real volumes.
    data[: shape[0] // 2, : shape[1] // 2] = data.flat[0]
    return data


# -- the octree ---------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
@pytest.mark.parametrize("base", [2, 4, 8])
def test_base_nodes_hold_the_index_extrema_of_their_voxels(dtype, base, rng):
    shape = (9, 14, 11)  # partial nodes on every far edge
    data = random_volume(rng, shape, dtype)
    octree = MinMaxOctree.build(data, base=base)
    index = octree.value_index.indices(data)
    blocks = padded_blocks(index, base)
    level = octree.levels[0]
    np.testing.assert_array_equal(level.value_min, blocks.min(axis=-1))
    np.testing.assert_array_equal(level.value_max, blocks.max(axis=-1))
    assert level.value_min.dtype == octree.value_index.storage
    assert octree.node_counts == tuple(-(-n // base) for n in shape)


def test_table_indices_are_the_transfer_functions(rng):
    data = np.array([-32768, -1, 0, 1, 32767], np.int16).reshape(1, 1, 5)
    index = MinMaxOctree.build(data).value_index.indices(data)
    np.testing.assert_array_equal(index.ravel(), [0, 32767, 32768, 32769, 65535])
    tf = TransferFunction([(-1, 0.0), (1, 1.0)])
    np.testing.assert_array_equal(tf.opacity_table(np.int16)[index.ravel()],
                                  classified_opacity(tf, data).ravel())


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_upper_levels_are_the_extrema_of_their_children_up_to_a_root(dtype, rng):
    data = random_volume(rng, (21, 10, 17), dtype)
    gm = rng.uniform(0, 10, size=data.shape).astype(np.float32)
    octree = MinMaxOctree.build(data, gm, base=2)
    for below, above in zip(octree.levels, octree.levels[1:]):
        for name, reduce in (("value_min", np.min), ("value_max", np.max)):
            expected = reduce(padded_blocks(getattr(below, name), 2), axis=-1)
            np.testing.assert_array_equal(getattr(above, name), expected)
    # Gradient extrema from gradient_level up, each level's those of its voxels' indices.
    g_index = octree.gradient_index.indices(gm)
    for n, level in enumerate(octree.levels):
        if n < octree.gradient_level:
            assert level.gradient_min is None and level.gradient_max is None
            continue
        blocks = padded_blocks(g_index, octree.base << n)
        np.testing.assert_array_equal(level.gradient_min, blocks.min(axis=-1))
        np.testing.assert_array_equal(level.gradient_max, blocks.max(axis=-1))
    root = octree.levels[-1]
    assert root.shape == (1, 1, 1)
    index = octree.value_index.indices(data)
    assert root.value_min.item() == index.min() and root.value_max.item() == index.max()


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
@pytest.mark.parametrize("with_gradient", [False, True])
def test_default_octree_takes_at_most_five_percent_of_the_volume(dtype, with_gradient, rng):
    shape = (100, 128, 90)
    data = np.zeros(shape, dtype)
    gm = np.zeros(shape, np.float32) if with_gradient else None
    octree = MinMaxOctree.build(data, gm)
    assert octree.nbytes == sum(level.nbytes for level in octree.levels)
    assert octree.nbytes <= MAX_MEMORY_FRACTION * data.nbytes
    assert octree.memory_fraction == octree.nbytes / data.nbytes
    # Base nodes of 4^3 for every type: where base-level gradient extrema would not fit, they
    # start one level up.
    assert octree.base == 4
    if with_gradient:
        assert octree.gradient_level == (1 if data.itemsize < 4 else 0)
        if octree.gradient_level:
            assert octree.levels[0].gradient_min is None


def test_build_does_not_widen_the_volume(rng):
    import tracemalloc

    data = random_volume(rng, (64, 64, 64), np.int16)
    tracemalloc.start()
    MinMaxOctree.build(data, base=4)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 0.6 * data.nbytes  # a widened copy would be 1x (float32 2x, float64 4x)


# -- summed-area tables: the edge cases -----------------------------------------------------


SPIKE = 100


def spike_tf(value=SPIKE, alpha=0.5):
    """Opacity 0 everywhere except ``alpha`` at exactly one uint8 value."""
    return TransferFunction([(value - 1, 0.0), (value, alpha), (value + 1, 0.0)])


def test_a_node_whose_only_visible_value_is_its_minimum_is_visible():
    sat = opacity_sat(spike_tf(), 0.05, np.uint8)
    assert sat.count(SPIKE, SPIKE + 7) == 1  # VTK's sum[max] - sum[min] gives 0 here


def test_a_node_whose_only_visible_value_is_its_maximum_is_visible():
    sat = opacity_sat(spike_tf(), 0.05, np.uint8)
    assert sat.count(SPIKE - 7, SPIKE) == 1


def test_a_one_value_spike_is_seen_only_by_the_nodes_that_hold_it():
    data = np.zeros((4, 4, 16), np.uint8)
    data[..., 0:4] = SPIKE                 # a node of the spike value alone
    data[..., 4:8] = SPIKE + 1             # its neighbour value: transparent
    data[..., 8:12] = np.arange(SPIKE - 3, SPIKE + 1)   # spike at the node's maximum
    data[..., 12:16] = np.arange(SPIKE, SPIKE + 4)      # spike at the node's minimum
    octree = MinMaxOctree.build(data, base=4)
    transparent = node_transparency(octree, spike_tf(), 0.05)
    np.testing.assert_array_equal(transparent.ravel(), [False, True, False, False])


def test_all_transparent_and_all_opaque_functions():
    data = np.arange(256, dtype=np.uint8).reshape(4, 8, 8)
    octree = MinMaxOctree.build(data, base=2)
    clear = TransferFunction([(0, 0.0)])
    opaque = TransferFunction([(0, 1.0)])
    assert node_transparency(octree, clear, 0.0).all()
    assert not node_transparency(octree, opaque, 0.99).any()
    assert opacity_sat(clear, 0.0, np.uint8).sums[-1] == 0
    assert opacity_sat(opaque, 0.0, np.uint8).sums[-1] == 256


def test_opacity_equal_to_the_threshold_is_transparent():
    # classify stores opacity > min_voxel_opacity in float32: an entry equal to it is not.
    tf = TransferFunction([(0, 0.25)])
    assert opacity_sat(tf, 0.25, np.uint8).sums[-1] == 0
    assert opacity_sat(tf, np.nextafter(np.float32(0.25), np.float32(0)), np.uint8).sums[-1] \
        == 256


def test_sat_counts_are_inclusive_at_both_ends_against_brute_force(rng):
    alpha = rng.uniform(0, 1, 256)
    alpha[rng.uniform(size=256) < 0.6] = 0.0
    tf = TransferFunction(list(zip(range(256), alpha.tolist())))
    sat = opacity_sat(tf, 0.3, IndexSpace.table(np.uint8))
    lo = rng.integers(0, 256, 500)
    hi = np.maximum(lo, rng.integers(0, 256, 500))
    visible = tf.opacity_table(np.uint8) > np.float32(0.3)
    expected = [visible[a:b + 1].sum() for a, b in zip(lo, hi)]
    np.testing.assert_array_equal(sat.count(lo, hi), expected)


# -- node answers against classifying every voxel -------------------------------------------


def control_points(draw, lo, hi, count):
    xs = sorted(set(draw(st.lists(st.integers(lo, hi), min_size=1, max_size=count))))
    levels = st.sampled_from([0.0, 0.0, 0.02, 0.05, 0.3, 1.0]) | st.floats(0, 1)
    return [(x, draw(levels)) for x in xs]


@st.composite
def transfer_functions(draw, lo=0, hi=255, gradient=False):
    kind = draw(st.sampled_from(["points", "spike", "clear", "opaque"]))
    if kind == "spike":
        v = draw(st.integers(lo + 1, hi - 1))
        opacity = [(v - 1, 0.0), (v, draw(st.floats(0.06, 1))), (v + 1, 0.0)]
    elif kind == "clear":
        opacity = [(lo, 0.0)]
    elif kind == "opaque":
        opacity = [(lo, 1.0)]
    else:
        opacity = control_points(draw, lo, hi, 6)
    gradient_opacity = None
    if gradient:
        gradient_opacity = control_points(draw, 0, 60, 4)
    return TransferFunction(opacity, gradient_opacity=gradient_opacity)


def volume_strategy(dtype, lo, hi):
    @st.composite
    def build(draw):
        seed = draw(st.integers(0, 2**32 - 1))
        rng = np.random.default_rng(seed)
        shape = tuple(draw(st.integers(3, 13)) for _ in range(3))
        # Few distinct values in clusters, so that many nodes have narrow or single-value ranges.
        centres = rng.integers(lo, hi + 1, size=4)
        data = centres[rng.integers(0, 4, size=shape)] + rng.integers(-2, 3, size=shape)
        data = np.clip(data, lo, hi).astype(dtype)
        return data
    return build()


THRESHOLDS = st.sampled_from([0.0, 0.05, 0.3, 0.999])


@SETTINGS
@given(data=volume_strategy(np.uint8, 0, 255), tf=transfer_functions(),
       threshold=THRESHOLDS, base=st.sampled_from([2, 4]))
def test_integer_node_answers_are_exact(data, tf, threshold, base):
    octree = MinMaxOctree.build(data, base=base)
    transparent = node_transparency(octree, tf, threshold)
    alpha = classified_opacity(tf, data)
    # Conservative: a transparent node has no voxel above the threshold.
    voxel_max = node_voxel_opacity_max(alpha, base)
    assert not (transparent & (voxel_max > np.float32(threshold))).any()
    # Exact: transparent iff no table entry in the node's [min, max] is above the threshold.
    visible = tf.opacity_table(np.uint8) > np.float32(threshold)
    level = octree.levels[0]
    expected = np.array([not visible[a:b + 1].any() for a, b in
                         zip(level.value_min.ravel().tolist(), level.value_max.ravel().tolist())])
    np.testing.assert_array_equal(transparent.ravel(), expected)
    # On single-value nodes that is the voxels' own answer.
    single = level.value_min == level.value_max
    np.testing.assert_array_equal(transparent[single],
                                  voxel_max[single] <= np.float32(threshold))


@SETTINGS
@given(data=volume_strategy(np.int16, -1200, 3000), tf=transfer_functions(-1200, 3000),
       threshold=THRESHOLDS)
def test_int16_node_answers_are_exact(data, tf, threshold):
    octree = MinMaxOctree.build(data, base=2)
    transparent = node_transparency(octree, tf, threshold)
    voxel_max = node_voxel_opacity_max(classified_opacity(tf, data), 2)
    assert not (transparent & (voxel_max > np.float32(threshold))).any()
    level = octree.levels[0]
    single = level.value_min == level.value_max
    np.testing.assert_array_equal(transparent[single],
                                  voxel_max[single] <= np.float32(threshold))


@SETTINGS
@given(data=volume_strategy(np.float32, -50, 200), tf=transfer_functions(-50, 200),
       threshold=THRESHOLDS, scale=st.sampled_from([1.0, 0.01, 1000.0]))
def test_float_node_answers_are_conservative(data, tf, threshold, scale):
    data = data * np.float32(scale) + np.float32(0.25)
    tf = TransferFunction([(x * scale + 0.25, a) for x, a in tf.opacity_points])
    octree = MinMaxOctree.build(data, base=2)
    transparent = node_transparency(octree, tf, threshold)
    voxel_max = node_voxel_opacity_max(classified_opacity(tf, data), 2)
    assert not (transparent & (voxel_max > np.float32(threshold))).any()
    # ... and not empty: a node whose whole bin range is below the threshold is culled.
    if not tf.opacity_points[0][1] and len(tf.opacity_points) == 1:
        assert transparent.all()


def test_a_float_bin_sees_a_spike_between_its_edges():
    # Values 0 .. 4096: bins one unit wide. The spike at 10.5 is 0 at both edges of bin 10.
    data = np.zeros((2, 2, 8), np.float32)
    data[..., 4:] = 4096.0
    data[0, 0, 1] = 10.5
    octree = MinMaxOctree.build(data, base=2)
    tf = TransferFunction([(10.4, 0.0), (10.5, 1.0), (10.6, 0.0)])
    transparent = node_transparency(octree, tf, 0.05)
    np.testing.assert_array_equal(transparent.ravel(), [False, True, True, True])


def test_a_gradient_bin_sees_the_factor_inside_it():
    # A ramp of slope 3 along x: the gradient magnitude is 3 inside, the largest, so it lies in
    # the last bin, whose lower edge the factor ramp has not reached yet.
    data = np.broadcast_to(np.arange(0, 48, 3, dtype=np.uint8), (4, 4, 16)).copy()
    gm = gradient_magnitude(gradients(data, (1.0, 1.0, 1.0)))
    octree = MinMaxOctree.build(data, gm, base=4)
    tf = TransferFunction([(0, 1.0)], gradient_opacity=[(2.995, 0.0), (3.0, 1.0)])
    transparent = node_transparency(octree, tf, 0.5)
    voxel_max = node_voxel_opacity_max(classified_opacity(tf, data, gm), 4)
    assert (voxel_max > 0.5).all()
    assert not transparent.any()


@SETTINGS
@given(data=volume_strategy(np.uint8, 0, 255), tf=transfer_functions(gradient=True),
       threshold=THRESHOLDS)
def test_gradient_opacity_node_answers_are_conservative(data, tf, threshold):
    gm = gradient_magnitude(gradients(data, (1.0, 1.0, 1.0)))
    octree = MinMaxOctree.build(data, gm, base=2)
    transparent = node_transparency(octree, tf, threshold)
    voxel_max = node_voxel_opacity_max(classified_opacity(tf, data, gm), 2)
    assert not (transparent & (voxel_max > np.float32(threshold))).any()
    # The 2-D table never calls a node visible that the value table alone calls transparent.
    assert (transparent >= node_transparency(octree, TransferFunction(tf.opacity_points),
                                             threshold)).all()


@pytest.mark.parametrize("dtype", [np.float32, np.uint8])
def test_gradient_opacity_culls_homogeneous_regions(dtype):
    # Bright everywhere, so the value table culls nothing; only an edge has a gradient, seen
    # by central differences from x = 15 and x = 16.
    data = np.full((16, 16, 32), 200, dtype)
    data[:, :, 16:] = 220
    gm = gradient_magnitude(gradients(data, (1.0, 1.0, 1.0)))
    octree = MinMaxOctree.build(data, gm, base=4)
    tf = TransferFunction([(0, 0.8)], gradient_opacity=[(1.0, 0.0), (5.0, 1.0)])
    transparent = node_transparency(octree, tf, 0.05)
    voxel_max = node_voxel_opacity_max(classified_opacity(tf, data, gm), 4)
    assert not (transparent & (voxel_max > np.float32(0.05))).any()
    if octree.gradient_level == 0:  # float32: base nodes answer for their own voxels
        np.testing.assert_array_equal(transparent, voxel_max <= np.float32(0.05))
    else:  # uint8 (1 byte a voxel): through their parents' gradient range, 8 voxels wide
        assert octree.gradient_level == 1
        np.testing.assert_array_equal(transparent[0, 0], [1, 1, 0, 0, 0, 0, 1, 1])
    assert transparent.all(axis=(0, 1)).sum() == (6 if octree.gradient_level == 0 else 4)


def test_wide_value_ranges_group_the_two_dimensional_table(rng):
    data = rng.integers(-20000, 20000, size=(12, 12, 12)).astype(np.int16)
    data[:6] = 50
    gm = gradient_magnitude(gradients(data, (1.0, 1.0, 1.0)))
    octree = MinMaxOctree.build(data, gm, base=2)
    tf = TransferFunction([(40, 0.0), (50, 0.9), (60, 0.0)], gradient_opacity=[(0, 1.0)])
    root = octree.levels[-1]
    sat = gradient_opacity_sat(tf, 0.05, octree.value_index, octree.gradient_index,
                               (int(root.value_min.item()), int(root.value_max.item())))
    assert sat.value_shift > 0 and sat.sums.shape[0] - 1 <= MAX_SAT_VALUE_CELLS
    transparent = node_transparency(octree, tf, 0.05)
    voxel_max = node_voxel_opacity_max(classified_opacity(tf, data, gm), 2)
    assert not (transparent & (voxel_max > np.float32(0.05))).any()
    assert transparent.any()


@pytest.mark.parametrize("gradient", [False, True])
def test_top_down_pass_gives_the_flat_answer(gradient, rng):
    data = random_volume(rng, (30, 27, 33), np.int16)
    data[:, :, :20] = -1000
    gm = gradient_magnitude(gradients(data, (1.0, 1.0, 1.0))) if gradient else None
    octree = MinMaxOctree.build(data, gm, base=2)
    tf = TransferFunction([(300, 0.0), (1000, 0.9)],
                          gradient_opacity=[(0, 0.0), (500, 1.0)] if gradient else None)
    flat = node_transparency(octree, tf, 0.05)
    assert flat.any() and not flat.all()
    np.testing.assert_array_equal(node_transparency(octree, tf, 0.05, top_down=True), flat)


# -- stretch lists --------------------------------------------------------------------------


def brute_stretches(transparent, axis, shape, base):
    """Walk every node row of the permuted node grid; return per row the list of stretches."""
    order = permuted_order(axis)
    t = transparent.transpose(order)
    ni = shape[order[2]]
    rows = []
    for kb in range(t.shape[0]):
        for jb in range(t.shape[1]):
            runs, start = [], None
            for ib in range(t.shape[2] + 1):
                visible = ib < t.shape[2] and not t[kb, jb, ib]
                if visible and start is None:
                    start = ib
                elif not visible and start is not None:
                    runs.append((start * base, min(ib * base, ni)))
                    start = None
            rows.append(runs)
    return rows


NODE_TEST_SHAPE = (13, 9, 11)


def random_transparency(rng, base, fraction):
    """Base-node answers of a NODE_TEST_SHAPE volume, each node transparent with ``fraction``."""
    counts = tuple(-(-n // base) for n in NODE_TEST_SHAPE)
    return rng.uniform(size=counts) < fraction


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("base", [2, 4])
def test_stretch_lists_walk_every_node_row(axis, base, rng):
    shape = NODE_TEST_SHAPE
    transparent = random_transparency(rng, base, 0.5)
    offsets, stretches = stretch_lists(transparent, axis, shape, base)
    assert offsets.dtype == np.int32 and stretches.dtype == np.int32
    expected = brute_stretches(transparent, axis, shape, base)
    assert offsets.shape == (len(expected) + 1,)
    got = [[tuple(s) for s in stretches[offsets[r]:offsets[r + 1]].tolist()]
           for r in range(len(expected))]
    assert got == expected


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("base", [2, 4])
def test_occupied_node_rows_span_the_rows_with_stretches(axis, base, rng):
    shape = NODE_TEST_SHAPE
    transparent = random_transparency(rng, base, 0.8)
    transparent[:, 0] = True  # node slices (or rows) with nothing, along some axis
    offsets, _ = stretch_lists(transparent, axis, shape, base)
    nk, nj, _ = (shape[a] for a in permuted_order(axis))
    nj_b = -(-nj // base)
    occupied = occupied_node_rows(offsets, nj, nk, base)
    assert occupied.dtype == np.int32 and occupied.shape == (nk, 2)
    for k in range(nk):
        slice_rows = (k // base) * nj_b  # the node rows of k's node slice start here
        rows = [j for j in range(nj)
                if offsets[slice_rows + j // base + 1] > offsets[slice_rows + j // base]]
        assert tuple(occupied[k]) == ((rows[0], rows[-1] + 1) if rows else (0, 0)), k
    if axis == 1:  # y slices: node slice 0 holds nothing
        assert (occupied[:base] == 0).all()


@SETTINGS
@given(data=volume_strategy(np.uint8, 0, 255), tf=transfer_functions(),
       threshold=THRESHOLDS, base=st.sampled_from([2, 4, 8]), axis=st.sampled_from([0, 1, 2]))
def test_every_visible_voxel_lies_in_a_stretch_of_its_scanline(data, tf, threshold, base, axis):
    octree = MinMaxOctree.build(data, base=base)
    transparent = node_transparency(octree, tf, threshold)
    offsets, stretches = stretch_lists(transparent, axis, data.shape, base)
    order = permuted_order(axis)
    nk, nj, ni = data.transpose(order).shape
    # Mark, for every voxel scanline (k, j), the voxels its node row's stretches cover.
    covered = np.zeros((nk, nj, ni), bool)
    for k in range(nk):
        for j in range(nj):
            row = (k // base) * (-(-nj // base)) + j // base
            for i0, i1 in stretches[offsets[row]:offsets[row + 1]]:
                assert 0 <= i0 < i1 <= ni
                covered[k, j, i0:i1] = True
    visible = classified_opacity(tf, data).transpose(order) > np.float32(threshold)
    assert not (visible & ~covered).any()
    # ... and no stretch covers a transparent node.
    node_of = transparent.transpose(order)
    kk, jj, ii = np.nonzero(covered)
    assert not node_of[kk // base, jj // base, ii // base].any()


@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 5, 1), (3, 1, 9)])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_tiny_and_constant_volumes(shape, dtype):
    data = np.full(shape, 7, dtype)
    gm = np.zeros(shape, np.float32)
    octree = MinMaxOctree.build(data, gm)
    assert octree.levels[-1].shape == (1, 1, 1) and octree.gradient_level < octree.depth
    shown = TransferFunction([(6, 0.0), (7, 0.5), (8, 0.0)], gradient_opacity=[(0, 1.0)])
    hidden = TransferFunction([(6, 0.5), (7, 0.0), (8, 0.5)], gradient_opacity=[(0, 1.0)])
    assert not node_transparency(octree, shown, 0.05).any()
    assert node_transparency(octree, hidden, 0.05).all()
    for axis in (0, 1, 2):
        offsets, stretches = stretch_lists(node_transparency(octree, shown, 0.05), axis, shape,
                                           octree.base)
        ni = shape[permuted_order(axis)[2]]
        assert stretches.tolist() == [[0, ni]] * (offsets.size - 1)


# -- bad input ------------------------------------------------------------------------------


def test_bad_input_is_refused_with_the_fix():
    data = np.zeros((4, 4, 4), np.uint8)
    with pytest.raises(InputError, match="dtype"):
        MinMaxOctree.build(data.astype(np.int32))
    with pytest.raises(InputError, match="3-D"):
        MinMaxOctree.build(data[0])
    with pytest.raises(InputError, match="power of two"):
        MinMaxOctree.build(data, base=3)
    with pytest.raises(InputError, match="shape"):
        MinMaxOctree.build(data, np.zeros((4, 4, 5), np.float32))
    with pytest.raises(InputError, match="negative"):
        MinMaxOctree.build(data, np.full((4, 4, 4), -1.0, np.float32))
    with pytest.raises(InputError, match="NaN"):
        MinMaxOctree.build(np.full((4, 4, 4), np.nan, np.float32))
    octree = MinMaxOctree.build(data, base=2)
    with pytest.raises(InputError, match="gradient_magnitude"):
        node_transparency(octree, TransferFunction([(0, 1.0)], gradient_opacity=[(0, 1.0)]), 0.1)
    with pytest.raises(InputError, match="min_voxel_opacity"):
        node_transparency(octree, TransferFunction([(0, 1.0)]), 1.0)
    with pytest.raises(InputError, match="transparent"):
        stretch_lists(np.zeros((2, 2, 3), bool), 2, data.shape, 2)
    with pytest.raises(InputError, match="axis"):
        stretch_lists(np.zeros((2, 2, 2), bool), 3, data.shape, 2)
