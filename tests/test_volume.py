"""Volume validation and the analytic demo phantom."""

import time

import numpy as np
import pytest

from shearwarp_cl.errors import InputError
from shearwarp_cl.volume import Volume, demo_volume


def test_volume_basic_properties():
    data = np.arange(2 * 3 * 4, dtype=np.int16).reshape(2, 3, 4)
    v = Volume(data, spacing=(1.5, 0.9, 0.8), name="ramp")
    assert v.shape == (2, 3, 4)
    assert v.dtype == np.int16
    assert v.spacing == (1.5, 0.9, 0.8)
    assert all(type(s) is float for s in v.spacing)
    assert v.name == "ramp"
    assert v.nbytes == data.nbytes
    assert v.value_range == (0.0, 23.0)
    assert all(type(x) is float for x in v.value_range)
    assert "(2, 3, 4)" in repr(v) and "int16" in repr(v) and "ramp" in repr(v)


def test_contiguous_input_is_shared_and_callers_array_untouched():
    data = np.zeros((3, 4, 5), np.float32)
    v = Volume(data)
    assert np.shares_memory(v.data, data)
    assert data.flags.writeable, "the caller's array must keep its flags"
    assert not v.data.flags.writeable
    with pytest.raises(ValueError):
        v.data[0, 0, 0] = 1.0


def test_non_contiguous_input_is_copied_to_c_order():
    data = np.arange(60, dtype=np.uint16).reshape(5, 4, 3).transpose(2, 1, 0)
    v = Volume(data)
    assert v.data.flags.c_contiguous
    assert not np.shares_memory(v.data, data)
    np.testing.assert_array_equal(v.data, data)


def test_big_endian_input_becomes_native_with_same_values():
    data = np.arange(24, dtype=">u2").reshape(2, 3, 4)
    v = Volume(data)
    assert v.dtype == np.uint16 and v.dtype.isnative
    np.testing.assert_array_equal(v.data, data)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
def test_supported_dtypes(dtype):
    assert Volume(np.ones((2, 2, 2), dtype)).dtype == dtype


@pytest.mark.parametrize("dtype", [np.int32, np.float64, np.bool_, np.int8, np.complex64])
def test_unsupported_dtype_names_it_and_suggests_astype(dtype):
    with pytest.raises(InputError, match="astype") as err:
        Volume(np.zeros((2, 2, 2), dtype))
    msg = str(err.value)
    assert np.dtype(dtype).name in msg
    assert "uint8" in msg and "float32" in msg


def test_wrong_ndim_says_shape():
    with pytest.raises(InputError, match=r"\(4, 5\)"):
        Volume(np.zeros((4, 5), np.uint8))


@pytest.mark.parametrize("shape", [(1, 4, 5, 6), (4, 5, 6, 1)])
def test_4d_with_size_one_axis_hints_squeeze(shape):
    with pytest.raises(InputError, match="squeeze") as err:
        Volume(np.zeros(shape, np.uint8))
    assert str(shape) in str(err.value)


def test_not_array_like():
    with pytest.raises(InputError):
        Volume([[[1, 2], [3]], [[4, 5], [6, 7]]])
    with pytest.raises(InputError, match="ndim=0"):
        Volume(object())


def test_empty_axis():
    with pytest.raises(InputError, match=r"\(3, 0, 2\)"):
        Volume(np.zeros((3, 0, 2), np.uint8))


def test_axis_too_long():
    # A broadcast view has the shape without the memory.
    data = np.broadcast_to(np.zeros((1, 1, 1), np.uint8), (1, 2, 65536))
    with pytest.raises(InputError, match="65535"):
        Volume(data)
    assert Volume(np.broadcast_to(np.zeros((1, 1, 1), np.uint8), (1, 1, 65535))).shape[2] == 65535


def test_nan_and_inf_are_counted():
    data = np.zeros((3, 3, 3), np.float32)
    data[0, 0, 0] = np.nan
    data[1, 1, 1] = np.nan
    data[2, 2, 2] = np.inf
    with pytest.raises(InputError, match="2 NaN and 1 Inf"):
        Volume(data)


@pytest.mark.parametrize("spacing", [(1.0, 1.0), (1.0, 1.0, 1.0, 1.0), (0.0, 1.0, 1.0),
                                     (1.0, -2.0, 1.0), (1.0, 1.0, float("nan")),
                                     (float("inf"), 1.0, 1.0), ("a", 1.0, 1.0),
                                     (True, 1.0, 1.0), 1.0, None])
def test_bad_spacing(spacing):
    with pytest.raises(InputError, match="spacing"):
        Volume(np.zeros((2, 2, 2), np.uint8), spacing=spacing)


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("spacing, words", [
    ((1e-200, 1e-200, 1e-200), "dz=1e-200 mm is outside"),
    ((1e-300, 1.0, 1.0), "dz=1e-300 mm is outside"),
    ((1.0, 1.0, 1e200), "dx=1e\\+200 mm is outside"),
    ((1.0, 1.0, 1e-7), "1e\\+07 times longer"),
])
def test_spacing_beyond_float_range_is_refused(spacing, words):
    """1e-200 raised ZeroDivisionError and 1e-300 an error about gradients, with
    RuntimeWarnings on the way."""
    with pytest.raises(InputError, match=words):
        Volume(np.zeros((2, 2, 2), np.uint8), spacing=spacing)


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("spacing, view", [((1e-12, 1e-12, 1e-12), (30, 20)),
                                           ((1e12, 1e12, 1e12), (30, 20)),
                                           ((1.0, 1.0, 1e6), (90, 0, 0, 1e6)),  # along the long x
                                           ((1e-6, 1.0, 1.0), (0, 0))])  # across the thin z
def test_extreme_accepted_spacings_render_finite(spacing, view):
    from shearwarp_cl import Camera, Renderer, Shading, TransferFunction

    data = np.random.default_rng(2).random((10, 11, 12)).astype(np.float32)
    volume = Volume(data, spacing=spacing)
    for method, classification in (("shear-warp", "pre"), ("raycast", "pre"), ("raycast", "post")):
        renderer = Renderer(volume, TransferFunction([(0, 0), (1, 1)]), shading=Shading(),
                            method=method, raycast_classification=classification)
        image = renderer.render(Camera.orbit(*view), (24, 24))
        assert np.isfinite(image).all() and image[..., 3].max() > 0.1


def test_spacing_accepts_numpy_numbers():
    v = Volume(np.zeros((2, 2, 2), np.uint8), spacing=np.array([2, 1.5, 0.5], np.float32))
    assert v.spacing == (2.0, 1.5, 0.5)


def test_bad_name():
    with pytest.raises(InputError, match="name"):
        Volume(np.zeros((2, 2, 2), np.uint8), name=3)


# -------------------------------------------------------------------------------- demo phantom


@pytest.fixture(scope="module")
def demo():
    return demo_volume(128)


def test_demo_metadata(demo):
    assert demo.shape == (128, 128, 128)
    assert demo.dtype == np.int16
    assert demo.spacing == (1.0, 1.0, 1.0)
    assert demo.name == "demo-head"


def test_demo_is_deterministic(demo):
    np.testing.assert_array_equal(demo_volume(128).data, demo.data)


def test_demo_is_fast():
    demo_volume(128)
    best = min(_timed(demo_volume, 128) for _ in range(2))
    assert best < 0.5


def _timed(fn, *args):
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def test_demo_hounsfield_ranges(demo):
    d = demo.data
    c = 64
    lo, hi = demo.value_range
    assert lo == -1000.0
    assert 1250.0 <= hi <= 1350.0
    assert d[0, 0, 0] == -1000 and d[-1, -1, -1] == -1000
    assert d[c, c, c] == 40  # brain between the ventricles
    bone = np.count_nonzero(d >= 1000)
    assert bone > 0.02 * d.size  # a real shell, not a speck

    # Along +x from the left edge, above the ears: air, skin, skull, brain.
    ray = d[c + 20, c, :c].astype(int)
    skull = np.nonzero(ray >= 1000)[0]
    outside = ray[:skull.min()]
    skin = np.nonzero((outside > -500) & (outside < 500))[0]  # between the edges' midpoints
    assert 3 <= len(skin) <= 6
    assert np.all((outside[skin[1:-1]] >= 0) & (outside[skin[1:-1]] <= 200))
    assert np.all(outside[:skin.min()] < -500)
    assert 4 <= len(skull) <= 9
    assert np.all(ray[skull.max() + 3:] >= 0)

    # Both ventricles are below brain density, and the calcification is dense but not bone.
    assert d[c - 6, c, c - 8] <= 10 and d[c - 6, c, c + 8] <= 10
    calc = d[50:75, 75:95, 55:75]
    assert 560 <= calc.max() <= 650


def test_demo_presets_see_something(demo):
    d = demo.data
    assert np.count_nonzero(d > 300) > 0.02 * d.size  # "bone" ramp 300 -> 1000 HU
    assert np.count_nonzero((d > -500) & (d < 300)) > 0.1 * d.size  # "skin" ramp -500 -> 0


def test_demo_nose_and_ears_stick_out(demo):
    d = demo.data
    c = 64
    front = np.nonzero(d[:, :c, c].max(axis=0) > -500)[0].min()  # nearest y reached by tissue
    front_off_axis = np.nonzero(d[:, :c, c + 20].max(axis=0) > -500)[0].min()
    assert front < front_off_axis - 3
    left = np.nonzero(d[c, c, :] > -500)[0].min()
    assert left < 64 - 0.42 * 128


def test_demo_edges_are_smooth(demo):
    d = demo.data.astype(np.int32)
    # The largest material step is skin -> inner-table bone, about 1280 HU; a hard edge would
    # take it in one voxel, the logistic edge spreads it over about two.
    for axis in range(3):
        assert np.abs(np.diff(d, axis=axis)).max() < 0.7 * 1280
    ray = d[84, 64, :40]
    assert np.count_nonzero((ray > -990) & (ray < 10)) >= 2  # air -> skin passes through values


@pytest.mark.parametrize("size", [7, 513, 12.0, "64", True, None])
def test_demo_bad_size(size):
    with pytest.raises(InputError, match="size"):
        demo_volume(size)


def test_demo_small_and_numpy_int_sizes():
    assert demo_volume(8).shape == (8, 8, 8)
    assert demo_volume(np.int64(16)).shape == (16, 16, 16)
