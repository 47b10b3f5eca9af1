"""Tests of shearwarp_cl.transfer: tables, classification, presets, validation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shearwarp_cl.errors import InputError
from shearwarp_cl.transfer import (PALETTE_SIZE, PRESETS, TransferFunction,
                                   auto_transfer_function, preset)

from conftest import data_file

OPACITY = [(-100.0, 0.0), (20.0, 0.3), (300.0, 0.9), (1000.0, 0.5)]
GRAY = [(-50.0, 0.2), (500.0, 1.0)]
RGB = [(0.0, (1.0, 0.0, 0.2)), (100.0, 0.5), (200.0, (0.0, 1.0, 0.8))]


def _interp(values, points):
    x = np.array([p[0] for p in points], float)
    y = np.array([p[1] for p in points], float)
    return np.interp(np.asarray(values, float), x, y)


def _interp_rgb(values, points):
    x = np.array([p[0] for p in points], float)
    c = np.array([np.broadcast_to(np.asarray(p[1], float), (3,)) for p in points])
    return np.stack([np.interp(np.asarray(values, float), x, c[:, k]) for k in range(3)], -1)


# -- tables match np.interp -------------------------------------------------------------------

def test_uint8_table_every_value():
    tf = TransferFunction([(10, 0.0), (90, 0.8), (200, 1.0)], color=[(0, 0.1), (255, 0.9)])
    values = np.arange(256)
    op = tf.opacity_table(np.uint8)
    assert op.dtype == np.float32 and op.shape == (256,)
    expected = _interp(values, [(10, 0.0), (90, 0.8), (200, 1.0)]).astype(np.float32)
    np.testing.assert_array_equal(op, expected)
    np.testing.assert_array_equal(
        tf.color_table(np.uint8), _interp(values, [(0, 0.1), (255, 0.9)]).astype(np.float32)
    )
    alpha, color = tf.classify(values.astype(np.uint8).reshape(4, 8, 8))
    np.testing.assert_array_equal(alpha.ravel(), op)
    assert alpha.shape == color.shape == (4, 8, 8)


@pytest.mark.parametrize("dtype, lo", [(np.uint16, 0), (np.int16, -32768)])
def test_16bit_tables_sampled_values(dtype, lo):
    tf = TransferFunction(OPACITY, color=RGB)
    rng = np.random.default_rng(0)
    info = np.iinfo(dtype)
    values = np.concatenate(
        [[info.min, info.max, 0, 1, -1 if lo else 2, 20, 300, 1000],
         rng.integers(info.min, info.max, 2000, endpoint=True)]
    ).astype(dtype)
    op = tf.opacity_table(dtype)
    ct = tf.color_table(dtype)
    assert op.shape == (65536,) and ct.shape == (65536, 3)
    index = values.astype(np.int64) - lo
    np.testing.assert_array_equal(op[index], _interp(values, OPACITY).astype(np.float32))
    np.testing.assert_array_equal(ct[index], _interp_rgb(values, RGB).astype(np.float32))
    alpha, color = tf.classify(values.reshape(1, 1, -1))
    np.testing.assert_array_equal(alpha[0, 0], _interp(values, OPACITY).astype(np.float32))
    np.testing.assert_array_equal(color[0, 0], _interp_rgb(values, RGB).astype(np.float32))
    assert alpha.dtype == color.dtype == np.float32


def test_int16_extremes_and_noncontiguous():
    tf = TransferFunction([(-32768, 0.25), (32767, 0.75)])
    data = np.array([[-32768, 5, 32767, 0], [-1, 1, -32767, 32766]], np.int16)
    alpha, _ = tf.classify(data[:, ::2])
    expected = _interp(data[:, ::2], tf.opacity_points).astype(np.float32)
    np.testing.assert_array_equal(alpha, expected)
    assert alpha[0, 0] == np.float32(0.25) and alpha[0, 1] == np.float32(0.75)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_float_data_is_exact(dtype):
    tf = TransferFunction(OPACITY, color=GRAY)
    data = np.random.default_rng(1).uniform(-300, 1500, (5, 6, 7)).astype(dtype)
    alpha, color = tf.classify(data)
    np.testing.assert_array_equal(alpha, _interp(data, OPACITY).astype(np.float32))
    np.testing.assert_array_equal(color, _interp(data, GRAY).astype(np.float32))
    assert alpha.dtype == color.dtype == np.float32 and color.shape == data.shape


def test_float_rgb_classify():
    tf = TransferFunction(OPACITY, color=RGB)
    data = np.linspace(-50, 250, 60, dtype=np.float32).reshape(3, 4, 5)
    _, color = tf.classify(data)
    assert color.shape == (3, 4, 5, 3)
    np.testing.assert_allclose(color, _interp_rgb(data, RGB), atol=1e-7)


def test_constant_beyond_end_points():
    tf = TransferFunction([(10, 0.2), (20, 0.6)])
    alpha, _ = tf.classify(np.array([0, 10, 15, 20, 255], np.uint8))
    np.testing.assert_allclose(alpha, [0.2, 0.2, 0.4, 0.6, 0.6], rtol=1e-6)


def test_single_point_is_constant():
    tf = TransferFunction([(5, 0.3)], color=[(5, (0.1, 0.2, 0.3))])
    alpha, color = tf.classify(np.array([0, 200], np.uint8))
    np.testing.assert_allclose(alpha, 0.3)
    np.testing.assert_allclose(color, [[0.1, 0.2, 0.3]] * 2, rtol=1e-6)


def test_tables_cached_and_read_only():
    tf = TransferFunction(OPACITY)
    assert tf.opacity_table(np.int16) is tf.opacity_table("int16")
    assert tf.color_table(np.uint8) is tf.color_table(np.uint8)
    with pytest.raises(ValueError):
        tf.opacity_table(np.uint8)[0] = 1.0


def test_default_color_is_gray_one():
    tf = TransferFunction(OPACITY)
    assert tf.is_gray and tf.channels == 1
    _, color = tf.classify(np.zeros((2, 3), np.uint8))
    np.testing.assert_array_equal(color, np.ones((2, 3), np.float32))


# -- gradient opacity ---------------------------------------------------------------------------

def test_gradient_opacity_multiplies():
    gpts = [(0.0, 0.0), (50.0, 1.0)]
    tf = TransferFunction(OPACITY, gradient_opacity=gpts)
    plain = TransferFunction(OPACITY)
    assert tf.needs_gradient and not plain.needs_gradient
    rng = np.random.default_rng(2)
    data = rng.integers(-200, 1200, (4, 5, 6)).astype(np.int16)
    gm = rng.uniform(0, 80, data.shape).astype(np.float32)
    alpha, color = tf.classify(data, gm)
    base, base_color = plain.classify(data)
    np.testing.assert_allclose(alpha, base * _interp(gm, gpts), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(color, base_color)
    # The gradient magnitude is ignored when gradient_opacity is not set.
    np.testing.assert_array_equal(plain.classify(data, gm)[0], base)


def test_gradient_opacity_requires_magnitude():
    tf = TransferFunction(OPACITY, gradient_opacity=[(0.0, 0.0), (10.0, 1.0)])
    data = np.zeros((2, 2, 2), np.uint8)
    with pytest.raises(InputError, match="gradient_magnitude"):
        tf.classify(data)
    with pytest.raises(InputError, match="shape"):
        tf.classify(data, np.zeros((2, 2), np.float32))
    with pytest.raises(InputError, match="NaN"):
        tf.classify(data, np.full((2, 2, 2), np.nan, np.float32))
    with pytest.raises(InputError, match="negative"):
        tf.classify(data, np.full((2, 2, 2), -1.0, np.float32))
    with pytest.raises(InputError, match="floating"):
        tf.classify(data, np.zeros((2, 2, 2), np.int32))


# -- gray / rgb and keys -------------------------------------------------------------------------

def test_is_gray():
    assert TransferFunction(OPACITY, color=GRAY).is_gray
    assert TransferFunction(OPACITY, color=[(0, (0.3, 0.3, 0.3)), (9, 0.7)]).is_gray
    rgb = TransferFunction(OPACITY, color=RGB)
    assert not rgb.is_gray and rgb.channels == 3
    assert rgb.color_table(np.uint8).shape == (256, 3)


def test_key_hashable_and_identifies():
    a = TransferFunction(OPACITY, color=[(0, 0.5)])
    b = TransferFunction(list(OPACITY), color=[(0.0, (0.5, 0.5, 0.5))])
    c = TransferFunction(OPACITY, color=[(0, 0.6)])
    d = TransferFunction(OPACITY, color=[(0, 0.5)], gradient_opacity=[(0, 1.0)])
    assert a.key == b.key and a == b and hash(a) == hash(b)
    assert len({a.key, b.key, c.key, d.key}) == 3
    hash(d.key)
    assert "TransferFunction(" in repr(d)


# -- validation ----------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(opacity=[]), "at least one"),
        (dict(opacity=5), "sequence"),
        (dict(opacity="abc"), "sequence"),
        (dict(opacity=[(0, 0.1, 3)]), "pair"),
        (dict(opacity=[0.5]), "pair"),
        (dict(opacity=[("a", 0.1)]), "real number"),
        (dict(opacity=[(np.nan, 0.1)]), "non-finite value"),
        (dict(opacity=[(0, np.inf)]), "non-finite output"),
        (dict(opacity=[(0, 1.5)]), r"\[0, 1\]"),
        (dict(opacity=[(0, -0.1)]), r"\[0, 1\]"),
        (dict(opacity=[(0, (0.1, 0.2, 0.3))]), "single number"),
        (dict(opacity=[(10, 0.1), (5, 0.2)]), "strictly increasing"),
        (dict(opacity=[(10, 0.1), (10, 0.2)]), "strictly increasing"),
        (dict(opacity=OPACITY, color=[]), "at least one"),
        (dict(opacity=OPACITY, color=[(0, (0.1, 0.2))]), r"\(r, g, b\)"),
        (dict(opacity=OPACITY, color=[(0, "red")]), r"\(r, g, b\)"),
        (dict(opacity=OPACITY, color=[(0, (0.1, 1.2, 0.3))]), r"\[0, 1\]"),
        (dict(opacity=OPACITY, color=[(0, (0.1, np.nan, 0.3))]), "non-finite"),
        (dict(opacity=OPACITY, color=[(5, 0.1), (1, 0.2)]), "strictly increasing"),
        (dict(opacity=OPACITY, gradient_opacity=[(0, 2.0)]), r"\[0, 1\]"),
        (dict(opacity=OPACITY, gradient_opacity=[(5, 0.1), (5, 0.2)]), "strictly increasing"),
        (dict(opacity=OPACITY, gradient_opacity=[]), "at least one"),
    ],
)
def test_validation_errors(kwargs, match):
    with pytest.raises(InputError, match=match):
        TransferFunction(**kwargs)


def test_error_messages_name_the_input():
    with pytest.raises(InputError, match="^color:"):
        TransferFunction(OPACITY, color=[(0, 2.0)])
    with pytest.raises(InputError, match="^gradient_opacity:"):
        TransferFunction(OPACITY, gradient_opacity=[(0, -1.0)])


def test_classify_rejects_bad_data():
    tf = TransferFunction(OPACITY)
    with pytest.raises(InputError, match="NumPy array"):
        tf.classify([1, 2, 3])
    with pytest.raises(InputError, match="int32"):
        tf.classify(np.zeros(3, np.int32))
    with pytest.raises(InputError, match="NaN"):
        tf.classify(np.array([0.0, np.nan], np.float32))


def test_table_dtype_errors():
    tf = TransferFunction(OPACITY)
    with pytest.raises(InputError, match="float data"):
        tf.opacity_table(np.float32)
    with pytest.raises(InputError, match="float data"):
        tf.color_table(np.int32)
    with pytest.raises(InputError, match="not a NumPy dtype"):
        tf.opacity_table("not-a-dtype")


# -- presets -------------------------------------------------------------------------------------

def test_presets_exist_and_are_valid():
    required = {"ct-bone", "ct-bone-color", "ct-skin", "mri-skin", "mri-skin-color", "mri-brain"}
    assert required <= set(PRESETS)
    for name in PRESETS:
        tf = preset(name)
        assert isinstance(tf, TransferFunction)
        for dt in (np.uint8, np.int16, np.uint16):
            op = tf.opacity_table(dt)
            assert np.all((op >= 0) & (op <= 1))
    assert preset("ct-bone").is_gray and preset("mri-skin").is_gray
    assert not preset("ct-bone-color").is_gray and not preset("mri-skin-color").is_gray
    assert not preset("ct-skin").is_gray and not preset("mri-brain").is_gray
    # Same opacity in the gray and colour variant: switching only changes the colour.
    assert preset("ct-bone").opacity_points == preset("ct-bone-color").opacity_points
    assert preset("mri-skin").opacity_points == preset("mri-skin-color").opacity_points


def test_preset_shapes():
    bone = preset("ct-bone")
    np.testing.assert_allclose(bone.classify(np.array([0, 300, 1000, 2000], np.int16))[0],
                               [0, 0, 0.9, 0.9], atol=1e-7)
    skin = preset("ct-skin")
    np.testing.assert_allclose(skin.classify(np.array([-1000, -500, -200, 50], np.int16))[0],
                               [0, 0, 0.6, 0.6], atol=1e-7)


def test_unknown_preset_lists_names():
    with pytest.raises(InputError, match="ct-bone.*mri-skin"):
        preset("ct-lung")


# -- auto transfer function ----------------------------------------------------------------------

def test_auto_transfer_function_percentiles():
    data = np.arange(100 * 10 * 10, dtype=np.float32).reshape(100, 10, 10)
    tf = auto_transfer_function(data)
    (lo, a0), (hi, a1) = tf.opacity_points
    assert (a0, a1) == (0.0, 0.8) and tf.is_gray and not tf.needs_gradient
    np.testing.assert_allclose([lo, hi], np.percentile(data, [70, 97]), rtol=1e-3)


def test_auto_transfer_function_subsamples_large_volume():
    data = np.random.default_rng(3).integers(0, 256, (128, 128, 128)).astype(np.uint8)
    (lo, _), (hi, _) = auto_transfer_function(data).opacity_points
    assert abs(lo - 0.7 * 255) < 3 and abs(hi - 0.97 * 255) < 3


def test_auto_transfer_function_degenerate_and_errors():
    mostly = np.zeros((4, 4, 4), np.uint8)
    mostly[0, 0, 0] = 9
    tf = auto_transfer_function(mostly)
    (lo, _), (hi, _) = tf.opacity_points
    assert hi > lo and tf.classify(np.array([9], np.uint8))[0][0] > 0
    mostly = np.full((4, 4, 4), 2.5, np.float32)
    mostly[1, 2, 3] = 3.0
    tf = auto_transfer_function(mostly)
    assert tf.opacity_points[1][0] > tf.opacity_points[0][0]
    # a constant volume has nothing to show: said, not an empty image
    for constant in (np.zeros((4, 4, 4), np.uint8), np.full((4, 4, 4), 2.5, np.float32)):
        with pytest.raises(InputError, match="every voxel has the value .*--opacity"):
            auto_transfer_function(constant)
    with pytest.raises(InputError, match="empty"):
        auto_transfer_function(np.zeros((0, 3, 3)))
    with pytest.raises(InputError, match="NaN"):
        auto_transfer_function(np.full((3, 3, 3), np.nan))
    with pytest.raises(InputError, match="NumPy array"):
        auto_transfer_function([[1, 2]])
    with pytest.raises(InputError, match="real-valued"):
        auto_transfer_function(np.zeros((2, 2), complex))


# -- real data (the facts the presets were tuned on) -----------------------------------------------

def test_ct_presets_on_real_data():
    path = data_file("ct_head.nrrd")
    nrrd = pytest.importorskip("nrrd")
    data, _ = nrrd.read(str(path), index_order="C")
    sub = data[::2, ::2, ::2]
    bone = preset("ct-bone").classify(sub)[0]
    skin = preset("ct-skin").classify(sub)[0]
    assert 0.03 < (bone > 0).mean() < 0.10      # bone: a few percent of the volume
    assert 0.25 < (skin > 0).mean() < 0.45      # skin: the head, about a third of the box


def test_mri_presets_on_real_data():
    path = data_file("mri_head_colin27.nii.gz")
    nib = pytest.importorskip("nibabel")
    data = np.asarray(nib.load(str(path)).dataobj).transpose(2, 1, 0)
    assert data.dtype == np.uint8
    sub = np.ascontiguousarray(data[::2, ::2, ::2])
    skin = preset("mri-skin").classify(sub)[0]
    assert 0.35 < (skin > 0).mean() < 0.6       # the head fills about half of the MNI box
    assert (preset("mri-skin").classify(np.zeros(1, np.uint8))[0] == 0).all()  # background clear


# -- the colour palette (voxel_precision="palette8") ------------------------------------------

def _palette_errors(tf):
    """Per channel, the largest error of a colour through the palette over every value of the
    integer dtypes and a dense sweep of float values."""
    palette = tf.palette
    worst = 0.0
    for dtype in (np.uint8, np.uint16, np.int16):
        info = np.iinfo(dtype)
        values = np.arange(info.min, info.max + 1).astype(dtype)
        _, color = tf.classify(values)
        got = palette.colors[palette.index(values)].reshape(color.shape)
        worst = max(worst, float(np.abs(got - color).max()))
    values = np.linspace(-1200.0, 1400.0, 200001)
    _, color = tf.classify(values)
    got = palette.colors[palette.index(values)].reshape(color.shape)
    return max(worst, float(np.abs(got - color).max()))


@pytest.mark.parametrize("color", [GRAY, RGB], ids=["gray", "rgb"])
def test_palette_colors_within_their_bound(color):
    tf = TransferFunction(OPACITY, color=color)
    palette = tf.palette
    assert palette.colors.shape == (PALETTE_SIZE, tf.channels)
    assert palette.colors.dtype == np.float32 and not palette.colors.flags.writeable
    # spaced along the colour's change, each segment's largest channel step: GRAY changes by
    # 0.8, RGB by 0.5 to its gray middle point and 0.5 from it
    change = 0.8 if color is GRAY else 0.5 + 0.5
    assert palette.max_error == pytest.approx(change / (2 * (PALETTE_SIZE - 1)), abs=3e-7)
    error = _palette_errors(tf)
    assert 0.5 * palette.max_error < error <= palette.max_error
    # the curve's ends are entries of their own, exactly
    np.testing.assert_array_equal(palette.colors[palette.index(np.array([-1000.0, 5000.0]))]
                                  .reshape(2, -1), _interp_rgb([-1000.0, 5000.0], color)
                                  [:, :tf.channels].astype(np.float32))
    assert tf.palette is palette  # cached


def test_palette_of_a_constant_colour_is_exact():
    tf = preset("mri-skin-color")
    assert tf.palette.max_error == 0.0
    assert _palette_errors(tf) == 0.0
    assert np.all(tf.palette.index(np.arange(256, dtype=np.uint8)) == 0)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-1000, 1000), st.tuples(*[st.floats(0, 1)] * 3)),
                min_size=1, max_size=7, unique_by=lambda p: p[0]))
def test_any_palette_within_its_bound(points):
    """Curves that turn back, flat stretches, close control points: the bound holds."""
    points = sorted(points)
    if np.any(np.diff([p[0] for p in points]) < 1e-3):
        points = points[:1]
    tf = TransferFunction(OPACITY, color=points)
    assert _palette_errors(tf) <= tf.palette.max_error


def test_palette_index_function_keeps_the_opacity():
    tf = TransferFunction(OPACITY, color=RGB, gradient_opacity=[(0.0, 0.2), (50.0, 1.0)])
    index_function = tf.palette.index_function
    assert index_function.is_gray
    assert index_function.opacity_points == tf.opacity_points
    assert index_function.gradient_opacity_points == tf.gradient_opacity_points
    values = np.arange(-32768, 32768).astype(np.int16)
    np.testing.assert_array_equal(index_function.opacity_table(np.int16), tf.opacity_table(np.int16))
    # its colour, as an 8-bit unorm, is the index
    _, position = index_function.classify(values, np.ones(values.shape))
    np.testing.assert_array_equal(np.rint(position * 255.0).astype(np.uint8),
                                  tf.palette.index(values))
