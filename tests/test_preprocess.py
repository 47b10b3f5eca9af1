"""The device preprocessing (kernels/preprocess.cl) against the NumPy definitions it replaces:
classification, normal codes and run-length encodings agree voxel for voxel and bit for bit."""

import numpy as np
import pytest

from shearwarp_cl import Camera, InputError, Renderer, Shading, TransferFunction, Volume
from shearwarp_cl.classify import classify_volume, pack_voxels, stored_voxel_values
from shearwarp_cl.preprocess import UNKNOWN_CODE, _integer_normal_scale
from shearwarp_cl.rle import encode_axis
from shearwarp_cl.shading import no_normal_code

SPACING = (1.5, 0.8, 1.1)
#: The arrays of a RunLengthVolume that the device's encoding must give bit for bit.
ENCODING_FIELDS = ("run_lengths", "scan_offsets", "occupied_rows", "row_extents", "voxels",
                   "normals")


def random_volume(rng, dtype, shape=(9, 11, 13), spacing=SPACING):
    """Smooth-ish random data with flat stretches (zero gradients, empty scanlines)."""
    walk = rng.normal(size=shape).cumsum(axis=2) * 20.0 + rng.normal(size=shape)
    walk[:, :, :3] = walk.min()  # constant, transparent stretch
    walk[2] = walk.min()  # an empty slice
    if np.dtype(dtype).kind in "ui":
        info = np.iinfo(dtype)
        walk = np.clip(np.rint(walk - walk.min() + info.min + 1), info.min, info.max)
    return Volume(walk.astype(dtype), spacing=spacing)


def transfer_functions(volume):
    lo, hi = np.percentile(volume.data, [40, 90]).tolist()
    if hi <= lo:
        hi = lo + 1
    gray = TransferFunction([(lo, 0.0), (hi, 0.8)], color=[(lo, 0.4), (hi, 1.0)])
    rgb = TransferFunction([(lo, 0.0), (0.5 * (lo + hi), 0.3), (hi, 0.9)],
                           color=[(lo, (1.0, 0.2, 0.0)), (hi, (0.1, 0.6, 1.0))],
                           gradient_opacity=[(0.0, 0.1), (15.0, 1.0)])
    return {"gray": gray, "rgb+gradient": rgb}


DTYPES = [np.uint8, np.uint16, np.int16, np.float32]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("tf_name", ["gray", "rgb+gradient"])
@pytest.mark.parametrize("shading", [None, Shading(normal_bits=10), Shading()])
def test_dense_classification_matches_numpy(runtime, rng, dtype, tf_name, shading):
    volume = random_volume(rng, dtype)
    tf = transfer_functions(volume)[tf_name]
    expected = classify_volume(volume, tf, shading)
    got = classify_volume(volume, tf, shading, runtime=runtime)
    assert got.device is not None and got.shape == volume.shape
    assert got.channels == expected.channels
    np.testing.assert_array_equal(got.voxels, expected.voxels)
    if shading is None:
        assert got.normals is None
    else:
        assert np.any(expected.normals == no_normal_code(shading.normal_bits))  # flat parts
        np.testing.assert_array_equal(got.normals, expected.normals)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("tf_name", ["gray", "rgb+gradient"])
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("precision", ["float32", "float16", "unorm8", "palette8"])
def test_encoding_matches_numpy(runtime, rng, dtype, tf_name, axis, precision):
    volume = random_volume(rng, dtype)
    tf = transfer_functions(volume)[tf_name]
    reference = classify_volume(volume, tf, Shading())
    device = classify_volume(volume, tf, Shading(), runtime=runtime)
    for threshold in (0.0, 0.05, 0.5):
        expected = encode_axis(reference, axis, threshold, precision)
        got = encode_axis(device, axis, threshold, precision)
        assert got.counts == expected.counts and got.precision == precision
        assert got.channels == expected.channels == tf.channels
        names = list(ENCODING_FIELDS)
        if precision == "palette8":
            assert got.voxels.shape[1] == 2  # (index, opacity), gray or colour
            names.append("palette")
        else:
            assert got.palette is None and expected.palette is None
        for name in names:
            a, b = getattr(got, name), getattr(expected, name)
            assert a.dtype == b.dtype, name
            np.testing.assert_array_equal(a, b, err_msg=name)
    # the renderer's path built no dense classified volume
    assert device._voxels is None and device._normals is None


@pytest.mark.parametrize("dtype, tf_name", [(np.uint8, "rgb+gradient"), (np.float32, "gray"),
                                            (np.float32, "rgb+gradient")])
def test_lockstep_encoding_matches_numpy(runtime, rng, monkeypatch, dtype, tf_name):
    """count_runs_lockstep (used for scanlines with long steps in memory where count_runs8 is
    not: float data, gradient opacity), forced on a small volume whose work-groups are mostly
    padding."""
    import shearwarp_cl.preprocess as preprocess

    monkeypatch.setattr(preprocess, "LOCKSTEP_STEP_BYTES", 0)
    launched = []
    original = preprocess.DevicePreprocessor._launch_scanlines

    def spy(self, name, lockstep, *args):
        launched.append((name, lockstep))
        return original(self, name, lockstep, *args)

    monkeypatch.setattr(preprocess.DevicePreprocessor, "_launch_scanlines", spy)
    volume = random_volume(rng, dtype, shape=(9, 11, 70))  # x spans two work-groups
    tf = transfer_functions(volume)[tf_name]
    reference = classify_volume(volume, tf, Shading())
    device = classify_volume(volume, tf, Shading(), runtime=runtime)
    for axis in (0, 1):
        expected = encode_axis(reference, axis, 0.05, "unorm8")
        got = encode_axis(device, axis, 0.05, "unorm8")
        for name in ENCODING_FIELDS:
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))
    assert launched == [("count_runs", True), ("encode_runs", False)] * 2


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16])
@pytest.mark.parametrize("shape", [(9, 11, 13), (7, 5, 3), (300, 3, 9)])
def test_eight_scanline_counts_match_numpy(runtime, rng, monkeypatch, dtype, shape):
    """count_runs8, eight scanlines side by side along x a work-item, counts the scanlines of
    axes x and y of integer data without gradient opacity (rows of lanes that are and are not
    whole eights, fewer than eight, runs over 255 split) exactly as NumPy encodes them; z's
    scanlines, which lie along x themselves, keep count_runs."""
    import shearwarp_cl.preprocess as preprocess

    counted = []
    original = preprocess.DevicePreprocessor._launch_scanlines
    monkeypatch.setattr(preprocess.DevicePreprocessor, "_launch_scanlines",
                        lambda self, name, *a: counted.append(name) or original(self, name, *a))
    if shape[0] == 300:  # long scanlines along z, where axis y's runs exceed a byte
        data = np.zeros(shape, np.int32)
        data[20:290, 1, ::2] = 200
        volume = Volume((data + np.iinfo(dtype).min * (dtype == np.int16)).astype(dtype),
                        spacing=SPACING)
    else:
        volume = random_volume(rng, dtype, shape=shape)
    tf = transfer_functions(volume)["gray"]
    reference = classify_volume(volume, tf, Shading())
    device = classify_volume(volume, tf, Shading(), runtime=runtime)
    for axis in (0, 1, 2):
        counted.clear()
        for threshold in (0.0, 0.05, 0.5):
            got = encode_axis(device, axis, threshold, "unorm8")
            expected = encode_axis(reference, axis, threshold, "unorm8")
            for name in ENCODING_FIELDS:
                np.testing.assert_array_equal(getattr(got, name), getattr(expected, name),
                                              err_msg=f"axis {axis} {name}")
        assert ("count_runs" in counted) == (axis == 2)
    if shape[0] == 300:
        assert np.count_nonzero(encode_axis(device, 1, 0.05).run_lengths == 255) > 10


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_normal_code_cache_holds_each_stored_voxels_code_once_computed(runtime, rng, dtype,
                                                                       monkeypatch):
    """The first encoding computes the codes of the voxels it stores and keeps them; an
    encoding along another axis, at a lower threshold or for another transfer function (whose
    preprocessor shares the cache) reads them back and adds those of the voxels it newly
    stores, every encoding still the NumPy one bit for bit. (Encodings that store few voxels:
    the cache is never filled at once.)"""
    import shearwarp_cl.preprocess as preprocess

    monkeypatch.setattr(preprocess, "DENSE_CODES_FRACTION", 2.0)
    volume = random_volume(rng, dtype)
    tfs = transfer_functions(volume)
    reference = classify_volume(volume, tfs["gray"], Shading())
    device = classify_volume(volume, tfs["gray"], Shading(), runtime=runtime)
    cache = device.device.code_cache
    assert cache.read() is None  # nothing allocated before the first encoding

    def check(classified, expected_classified, axis, threshold, stored_so_far):
        got = encode_axis(classified, axis, threshold, "unorm8")
        expected = encode_axis(expected_classified, axis, threshold, "unorm8")
        for name in ENCODING_FIELDS:
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))
        stored_so_far |= expected_classified.stored(threshold)
        codes = cache.read()
        np.testing.assert_array_equal(codes[stored_so_far], reference.normals[stored_so_far])
        assert np.all(codes[~stored_so_far] == UNKNOWN_CODE)
        return stored_so_far

    stored = np.zeros(volume.shape, bool)
    stored = check(device, reference, 0, 0.5, stored)
    assert 0 < stored.sum() < stored.size
    stored = check(device, reference, 2, 0.5, stored)   # all read from the cache
    stored = check(device, reference, 1, 0.05, stored)  # and some more
    other = classify_volume(volume, tfs["rgb+gradient"], Shading(), runtime=runtime,
                            reuse=device.device)
    assert other.device.code_cache is cache
    check(other, classify_volume(volume, tfs["rgb+gradient"], Shading()), 2, 0.0, stored)
    # codes in the cache are read, not computed again: a poisoned cache shows through
    import pyopencl as cl

    poisoned = np.where(cache.read() == UNKNOWN_CODE, UNKNOWN_CODE, 7).astype(np.uint16)
    cl.enqueue_copy(runtime.queue, cache.buffer, poisoned)
    assert np.all(encode_axis(device, 1, 0.5, "unorm8").normals == 7)


def volume_of_any_shape(rng, dtype, shape):
    """A random volume of ``shape`` (axes of one or two voxels included) and a transfer
    function that stores most of it."""
    volume = random_volume(rng, dtype, shape=shape) if min(shape) > 2 else Volume(
        rng.integers(0, 200, size=shape).astype(dtype), spacing=SPACING)
    tf = TransferFunction([(float(volume.data.min()), 0.2), (float(volume.data.max()), 0.9)])
    return volume, tf


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(9, 11, 13), (5, 6, 16), (4, 3, 5), (1, 7, 9), (6, 1, 3),
                                   (5, 4, 1)])
def test_code_cache_filled_at_once_holds_every_voxels_numpy_code(runtime, rng, monkeypatch,
                                                                 dtype, shape):
    """An encoding that stores a large part of the volume fills the cache for every voxel at
    once (normal_codes_dense, eight voxels a work-item): every code is NumPy's, at rows whose
    length is and is not a multiple of eight, shorter than eight, and along axes of one voxel;
    the encodings are NumPy's bit for bit and read the codes from the cache."""
    import shearwarp_cl.preprocess as preprocess

    monkeypatch.setattr(preprocess, "DENSE_CODES_FRACTION", 0.0)
    volume, tf = volume_of_any_shape(rng, dtype, shape)
    reference = classify_volume(volume, tf, Shading())
    device = classify_volume(volume, tf, Shading(), runtime=runtime)
    cache = device.device.code_cache
    assert not cache.complete
    for axis in (2, 0, 1):
        got = encode_axis(device, axis, 0.05, "unorm8")
        expected = encode_axis(reference, axis, 0.05, "unorm8")
        for name in ("run_lengths", "voxels", "normals"):
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))
        assert cache.complete
        np.testing.assert_array_equal(cache.read(), reference.normals)
    import pyopencl as cl

    cl.enqueue_copy(runtime.queue, cache.buffer, np.full(volume.shape, 7, np.uint16))
    assert np.all(encode_axis(device, 1, 0.05, "unorm8").normals == 7)  # read, not computed


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(9, 11, 13), (4, 3, 5), (1, 7, 9)])
def test_voxel_records_hold_every_voxels_value_and_numpy_code(runtime, rng, dtype, shape):
    """The on-the-fly source's records (voxel_records_dense, eight voxels a work-item): each
    voxel's raw value beside NumPy's normal code."""
    import pyopencl as cl

    from shearwarp_cl.preprocess import voxel_record_dtype

    volume, tf = volume_of_any_shape(rng, dtype, shape)
    device = classify_volume(volume, tf, Shading(), runtime=runtime).device
    records = np.empty(volume.shape, voxel_record_dtype(volume.data.dtype))
    cl.enqueue_copy(runtime.queue, records, device.voxel_records())
    np.testing.assert_array_equal(records["value"], volume.data)
    np.testing.assert_array_equal(records["normal"],
                                  classify_volume(volume, tf, Shading()).normals)


def test_code_cache_is_filled_at_once_only_for_encodings_storing_much(runtime, rng):
    """DENSE_CODES_FRACTION decides: an encoding storing few voxels computes their codes
    alone; one storing most of the volume fills every voxel's."""
    from shearwarp_cl.preprocess import DENSE_CODES_FRACTION

    volume = Volume(rng.integers(0, 256, size=(9, 11, 40)).astype(np.uint8), spacing=SPACING)
    tf = TransferFunction([(0.0, 1.0), (255.0, 1.0)])  # every voxel opaque
    data = volume.data
    top = float(data.max())
    sparse = TransferFunction([(top - 1.0, 0.0), (top, 1.0)])  # the brightest voxels alone
    device = classify_volume(volume, sparse, Shading(), runtime=runtime)
    fraction = encode_axis(device, 2, 0.05).voxel_count / data.size
    assert fraction < DENSE_CODES_FRACTION and not device.device.code_cache.complete
    dense = classify_volume(volume, tf, Shading(), runtime=runtime, reuse=device.device)
    assert encode_axis(dense, 2, 0.05).voxel_count == data.size
    assert dense.device.code_cache.complete
    np.testing.assert_array_equal(dense.device.code_cache.read(),
                                  classify_volume(volume, tf, Shading()).normals)


def test_encodings_without_the_code_cache_match_numpy(runtime, rng, monkeypatch):
    """A volume whose cache the device cannot hold in one buffer encodes without it."""
    import shearwarp_cl.preprocess as preprocess

    monkeypatch.setattr(preprocess.NormalCodeCache, "enabled", property(lambda self: False))
    volume = random_volume(rng, np.int16)
    tf = transfer_functions(volume)["gray"]
    reference = classify_volume(volume, tf, Shading())
    device = classify_volume(volume, tf, Shading(), runtime=runtime)
    for axis in (0, 2):
        got, expected = (encode_axis(c, axis, 0.05, "unorm8") for c in (device, reference))
        np.testing.assert_array_equal(got.normals, expected.normals)
    assert device.device.code_cache.read() is None


def test_encoding_of_a_transparent_volume_and_of_single_voxel_axes(runtime):
    tf = TransferFunction([(10, 0.0), (20, 1.0)])
    empty = classify_volume(Volume(np.zeros((3, 4, 5), np.uint8)), tf, Shading(), runtime=runtime)
    encoding = encode_axis(empty, 0, 0.05)
    assert encoding.voxel_count == 0 and encoding.normals.size == 0
    np.testing.assert_array_equal(encoding.run_lengths, np.full(3 * 5, 4))
    np.testing.assert_array_equal(encoding.scan_offsets, [[0, 0], [15, 0]])
    thin = Volume(np.array([[[0, 30, 30, 0, 25]]], np.uint8), spacing=(2.0, 1.0, 0.5))
    for axis in (0, 1, 2):
        expected = encode_axis(classify_volume(thin, tf, Shading()), axis, 0.05)
        got = encode_axis(classify_volume(thin, tf, Shading(), runtime=runtime), axis, 0.05)
        for name in ENCODING_FIELDS:
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))


@pytest.mark.parametrize("lockstep", [False, True])
def test_encoding_of_runs_longer_than_a_byte_matches_numpy(runtime, monkeypatch, lockstep):
    """Scanlines of 600 voxels: transparent and stored runs of 255, 256, 300, 510 and 511+
    voxels, each split by zero-length runs the same way on both sides."""
    import shearwarp_cl.preprocess as preprocess

    monkeypatch.setattr(preprocess, "LOCKSTEP_STEP_BYTES", 0 if lockstep else 2**62)
    data = np.zeros((3, 40, 600), np.uint8)
    data[0, :, 45:300] = 200            # stored 255, then transparent 300
    data[1, :, 0:511] = 200             # stored 511 (255, 0, 255, 0, 1)
    data[1, :, 555:] = 200
    data[2, 1::2, 300:556] = 200        # stored 256, every other row: some scanlines empty
    tf = TransferFunction([(10, 0.0), (20, 1.0)])
    volume = Volume(data)
    reference = classify_volume(volume, tf, Shading())
    device = classify_volume(volume, tf, Shading(), runtime=runtime)
    for axis in (0, 1, 2):
        expected = encode_axis(reference, axis, 0.05, "unorm8")
        got = encode_axis(device, axis, 0.05, "unorm8")
        for name in ENCODING_FIELDS:
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), name)
    assert np.count_nonzero(encode_axis(device, 2, 0.05).run_lengths == 255) > 100  # along x


def test_normal_threshold_when_the_largest_gradient_matters(runtime):
    """Float data whose gradients span more than 1e-6 of the largest, and 16-bit data too
    anisotropic for the integer shortcut: both need the pass over the gradients."""
    z, y, x = np.mgrid[0:6, 0:7, 0:8].astype(np.float32)
    tf_float = TransferFunction([(-1.0, 0.0), (1.0, 1.0)])
    data = (1e-9 * x + 1e-3 * np.sin(y) * z).astype(np.float32)
    data[3, 3, 3] = 1e4  # the largest gradient, 1e7 times the ramp's
    volume = Volume(data, spacing=(1.0, 1.0, 1.0))
    expected = classify_volume(volume, tf_float, Shading())
    codes = expected.normals
    none = no_normal_code(14)
    assert np.any(codes == none) and np.any(codes != none)
    got = classify_volume(volume, tf_float, Shading(), runtime=runtime)
    assert "gradients" in got.timings
    np.testing.assert_array_equal(got.normals, codes)

    wide = np.zeros((6, 7, 8), np.uint16)
    wide[..., 4:] = 1
    wide[3, 3, 3] = 65535
    volume = Volume(wide, spacing=(40.0, 1.0, 1.0))
    assert _integer_normal_scale(volume.data, volume.spacing) is None
    tf = TransferFunction([(0, 0.0), (1, 1.0)])
    got = classify_volume(volume, tf, Shading(), runtime=runtime)
    assert "gradients" in got.timings
    np.testing.assert_array_equal(got.normals, classify_volume(volume, tf, Shading()).normals)


def test_integer_shortcut_applies_to_ordinary_volumes():
    assert _integer_normal_scale(np.zeros((4, 4, 4), np.uint8), (1.0, 1.0, 1.0)) == (1.0, 0.0)
    ct = np.array([-1024, 3000], np.int16).reshape(1, 1, 2).repeat(4, axis=0)
    assert _integer_normal_scale(ct, (1.5, 0.96, 0.96)) == (1.0, 0.0)
    assert _integer_normal_scale(np.zeros((4, 4, 4), np.float32), (1.0, 1.0, 1.0)) is None


def test_renderer_builds_only_the_encoding(demo):
    renderer = Renderer(demo, TransferFunction([(300, 0.0), (1000, 0.9)]), shading=Shading(),
                        voxel_precision="unorm8")
    renderer.render(Camera.orbit(30, 20), (48, 48))
    classified = renderer.classified
    assert classified._voxels is None and classified._normals is None
    encoding = renderer.encoding(2)
    assert encoding.voxels.dtype == np.uint8 and encoding.precision == "unorm8"


def test_pack_voxels_takes_packed_voxels_as_they_are(rng):
    values = rng.random((50, 2)).astype(np.float32)
    for precision in ("float32", "float16", "unorm8"):
        packed = pack_voxels(values, precision)
        assert pack_voxels(packed, precision) is packed  # a no-op, no copy
        # packed at one precision, asked for another: read as values and stored again
        np.testing.assert_array_equal(pack_voxels(packed, "float32"),
                                      stored_voxel_values(values, precision))
    np.testing.assert_array_equal(pack_voxels(pack_voxels(values, "unorm8"), "float16"),
                                  stored_voxel_values(values, "unorm8").astype(np.float16))


def test_overflowing_gradients_are_refused_like_the_numpy_path(runtime):
    data = np.zeros((3, 3, 4), np.float32)
    data[1, 1, 1], data[1, 1, 3] = -3e38, 3e38  # central difference overflows float32
    volume = Volume(data)
    tf = TransferFunction([(0.0, 0.0), (1.0, 1.0)])
    with pytest.raises(InputError, match="Inf"), np.errstate(over="ignore"):
        classify_volume(volume, tf, Shading())
    with pytest.raises(InputError, match="overflow"):
        classify_volume(volume, tf, Shading(), runtime=runtime)


def test_palette_records_come_from_data_values(rng):
    from shearwarp_cl.classify import pack_palette_records, palette_voxel_values
    from shearwarp_cl.resample import upsample_classified

    values = rng.random((50, 4)).astype(np.float32)
    with pytest.raises(InputError, match="palette8 records are made from the data values"):
        pack_voxels(values, "palette8")
    volume = random_volume(rng, np.uint8)
    tf = transfer_functions(volume)["gray"]
    classified = classify_volume(volume, tf, None)
    stored = classified.stored_values("palette8")
    records = pack_palette_records(tf.palette.index(volume.data), classified.opacity)
    np.testing.assert_array_equal(stored, palette_voxel_values(records, tf.palette.colors))
    # the palette's colour times the opacity as stored (q / 255)
    alpha = np.rint(classified.opacity * 255) / 255
    np.testing.assert_allclose(stored[..., 1], alpha, atol=1e-7)
    np.testing.assert_allclose(stored[..., 0], classified.voxels[..., 0],
                               atol=tf.palette.max_error + 1 / 510 + 1e-6)
    resampled = upsample_classified(classified, (1, 1, 2))
    assert resampled.palette is None
    with pytest.raises(InputError, match="resample.*unorm8"):
        encode_axis(resampled, 2, 0.05, "palette8")
