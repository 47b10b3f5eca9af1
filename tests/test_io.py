"""Volume readers, image writers and atomic file writes."""

import json
import os
from pathlib import Path

import nibabel as nib
import nrrd
import numpy as np
import pytest

import shearwarp_cl.io as swio
from shearwarp_cl.errors import InputError
from shearwarp_cl.io import (atomic_write_bytes, atomic_write_text, load_volume, read_image,
                             save_image)

from conftest import DATA
SPACING = (1.5, 0.9, 0.8)  # (dz, dy, dx), anisotropic on purpose


def _ramp(dtype, shape=(5, 6, 7)):
    n = int(np.prod(shape))
    if np.dtype(dtype).kind == "f":
        values = np.linspace(-3.5, 1000.25, n)
    else:
        info = np.iinfo(dtype)
        values = np.linspace(info.min, info.max, n).round()
    return values.astype(dtype).reshape(shape)


def _assert_volume(v, data, spacing, dtype=None):
    assert v.shape == data.shape
    assert v.dtype == (np.dtype(dtype) if dtype is not None else data.dtype)
    np.testing.assert_array_equal(v.data, data)
    np.testing.assert_allclose(v.spacing, spacing, rtol=1e-6)


def _listing(folder):
    return sorted(p.name for p in Path(folder).iterdir())


# ----------------------------------------------------------------------------- volume: errors


def test_missing_file_names_path(tmp_path):
    p = tmp_path / "nope.nrrd"
    with pytest.raises(InputError, match="no such file") as err:
        load_volume(p)
    assert str(p) in str(err.value)


def test_directory_is_rejected(tmp_path):
    d = tmp_path / "vol.nrrd"
    d.mkdir()
    with pytest.raises(InputError, match="directory") as err:
        load_volume(d)
    assert str(d) in str(err.value)


def test_unknown_extension_lists_formats_and_raw_options(tmp_path):
    p = tmp_path / "head.vtk"
    p.write_bytes(b"x")
    with pytest.raises(InputError) as err:
        load_volume(p)
    msg = str(err.value)
    assert str(p) in msg and ".nrrd" in msg and ".nii.gz" in msg and "raw_shape" in msg


@pytest.mark.parametrize("name, content", [
    ("bad.npy", b"\x93NUMPY garbage"),
    ("bad.nrrd", b"NRRD0004\ntype: int16\ndimension: 3\nsizes: 4 4 4\nencoding: gzip\n\nxx"),
    ("bad.nrrd", b"not a nrrd at all"),
    ("bad.nii", b"\x00" * 400),
    ("bad.nii.gz", b"\x1f\x8b\x08\x00garbage"),
])
def test_corrupt_files_name_path_and_chain_cause(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(InputError) as err:
        load_volume(p)
    assert str(p) in str(err.value)
    assert err.value.__cause__ is not None


def test_truncated_nifti(tmp_path):
    p = tmp_path / "t.nii"
    nib.save(nib.Nifti1Image(_ramp(np.int16).transpose(2, 1, 0), np.eye(4)), p)
    p.write_bytes(p.read_bytes()[:-20])
    with pytest.raises(InputError) as err:
        load_volume(p)
    assert str(p) in str(err.value)


def test_pickled_npy_is_refused(tmp_path):
    p = tmp_path / "obj.npy"
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickle") as err:
        load_volume(p)
    assert str(p) in str(err.value)


def test_unsupported_dtype_names_file_and_dtype(tmp_path):
    p = tmp_path / "i32.npy"
    np.save(p, np.zeros((2, 2, 2), np.int32))
    with pytest.raises(InputError, match="int32") as err:
        load_volume(p)
    assert str(p) in str(err.value) and "astype" in str(err.value)


def test_wrong_ndim_names_file(tmp_path):
    p = tmp_path / "slice.npy"
    np.save(p, np.zeros((4, 4), np.uint8))
    with pytest.raises(InputError, match=r"\(4, 4\)") as err:
        load_volume(p)
    assert str(p) in str(err.value)


def test_raw_options_on_self_describing_format_are_refused(tmp_path):
    p = tmp_path / "v.nrrd"
    nrrd.write(str(p), np.zeros((2, 2, 2), np.uint8), index_order="C")
    with pytest.raises(InputError, match="raw_dtype") as err:
        load_volume(p, raw_dtype="uint8")
    assert str(p) in str(err.value)
    with pytest.raises(InputError, match="raw_spacing"):
        load_volume(p, raw_spacing=(1, 1, 1))


# ----------------------------------------------------------------------------- raw files


def test_raw_missing_parameters(tmp_path):
    p = tmp_path / "v.raw"
    p.write_bytes(b"\x00" * 8)
    with pytest.raises(InputError, match="raw_shape and raw_dtype") as err:
        load_volume(p)
    assert str(p) in str(err.value)
    with pytest.raises(InputError, match="raw_dtype"):
        load_volume(p, raw_shape=(2, 2, 2))


def test_raw_size_mismatch_says_bytes_and_what_fits(tmp_path):
    p = tmp_path / "v.raw"
    np.zeros((4, 3, 2), np.uint16).tofile(p)  # 48 bytes
    with pytest.raises(InputError) as err:
        load_volume(p, raw_shape=(3, 3, 2), raw_dtype="uint16")
    msg = str(err.value)
    assert str(p) in msg and "48 bytes" in msg and "36 bytes" in msg
    assert "raw_shape=(4, 3, 2)" in msg and "raw_offset=12" in msg


@pytest.mark.parametrize("kwargs, match", [
    (dict(raw_shape=(2, 2), raw_dtype="uint8"), "raw_shape"),
    (dict(raw_shape=(2, 2, 0), raw_dtype="uint8"), "raw_shape"),
    (dict(raw_shape=(2, 2, 2.0), raw_dtype="uint8"), "raw_shape"),
    (dict(raw_shape=(2, 2, 2), raw_dtype="int32"), "int32"),
    (dict(raw_shape=(2, 2, 2), raw_dtype="not-a-type"), "not-a-type"),
    (dict(raw_shape=(2, 2, 2), raw_dtype=">u2"), "raw_byte_order"),
    (dict(raw_shape=(2, 2, 2), raw_dtype="uint8", raw_byte_order="middle"), "middle"),
    (dict(raw_shape=(2, 2, 2), raw_dtype="uint8", raw_offset=-1), "raw_offset"),
    (dict(raw_shape=(2, 2, 2), raw_dtype="uint8", raw_spacing=(1, 0, 1)), "spacing"),
])
def test_raw_bad_parameters(tmp_path, kwargs, match):
    p = tmp_path / "v.bin"
    p.write_bytes(b"\x00" * 8)
    with pytest.raises(InputError, match=match) as err:
        load_volume(p, **kwargs)
    assert str(p) in str(err.value)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
@pytest.mark.parametrize("order", ["little", "big"])
def test_raw_round_trip(tmp_path, dtype, order):
    data = _ramp(dtype)
    p = tmp_path / "v.raw"
    data.astype(np.dtype(dtype).newbyteorder("<" if order == "little" else ">")).tofile(p)
    v = load_volume(p, raw_shape=data.shape, raw_dtype=np.dtype(dtype).name,
                    raw_byte_order=order, raw_spacing=SPACING)
    _assert_volume(v, data, SPACING)
    assert v.dtype.isnative
    assert v.name == "v.raw"


def test_raw_offset_and_any_extension(tmp_path):
    data = _ramp(np.int16)
    p = tmp_path / "scan.img"
    p.write_bytes(b"H" * 100 + data.tobytes())
    v = load_volume(p, raw_shape=data.shape, raw_dtype="int16", raw_offset=100)
    _assert_volume(v, data, (1, 1, 1))


# ----------------------------------------------------------------------------- npy, NRRD, NIfTI


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
def test_npy_round_trip(tmp_path, dtype):
    data = _ramp(dtype)
    p = tmp_path / "v.npy"
    np.save(p, data)
    _assert_volume(load_volume(p, raw_spacing=SPACING), data, SPACING)
    _assert_volume(load_volume(p), data, (1, 1, 1))


@pytest.mark.parametrize("src, dst", [(np.float64, np.float32), (np.int8, np.int16)])
def test_npy_documented_conversions(tmp_path, src, dst):
    data = _ramp(src)
    p = tmp_path / "v.npy"
    np.save(p, data)
    v = load_volume(p)
    assert v.dtype == dst
    np.testing.assert_array_equal(v.data, data.astype(dst))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
@pytest.mark.parametrize("name", ["v.nrrd", "v.nhdr"])
def test_nrrd_round_trip_space_directions(tmp_path, dtype, name):
    data = _ramp(dtype)
    dz, dy, dx = SPACING
    p = tmp_path / name
    # NRRD lists axes fastest first, so the directions are for x, y, z.
    nrrd.write(str(p), data, {"space dimension": 3,
                              "space directions": np.diag([dx, dy, dz])}, index_order="C")
    _assert_volume(load_volume(p), data, SPACING)


def test_nrrd_spacings_field_and_big_endian(tmp_path):
    data = _ramp(np.uint16).astype(">u2")
    dz, dy, dx = SPACING
    p = tmp_path / "v.nrrd"
    nrrd.write(str(p), data, {"spacings": [dx, dy, dz], "encoding": "raw"}, index_order="C")
    assert b"endian: big" in p.read_bytes()[:400]
    v = load_volume(p)
    _assert_volume(v, data.astype(np.uint16), SPACING, dtype=np.uint16)


def test_nrrd_oblique_directions_use_vector_length(tmp_path):
    data = _ramp(np.int16)
    c, s = np.cos(0.3), np.sin(0.3)
    dirs = np.array([[0.8 * c, 0.8 * s, 0], [-0.9 * s, 0.9 * c, 0], [0, 0, 1.5]])
    p = tmp_path / "v.nrrd"
    nrrd.write(str(p), data, {"space directions": dirs}, index_order="C")
    np.testing.assert_allclose(load_volume(p).spacing, SPACING)


def test_nrrd_without_spacing_defaults_to_1(tmp_path):
    p = tmp_path / "v.nrrd"
    nrrd.write(str(p), _ramp(np.uint8), index_order="C")
    assert load_volume(p).spacing == (1.0, 1.0, 1.0)


def test_nhdr_with_missing_data_file(tmp_path):
    p = tmp_path / "v.nhdr"
    nrrd.write(str(p), _ramp(np.uint8), index_order="C")
    for q in tmp_path.iterdir():
        if q != p:
            q.unlink()
    with pytest.raises(InputError) as err:
        load_volume(p)
    assert str(p) in str(err.value)


def _nifti(data_zyx, spacing=SPACING):
    dz, dy, dx = spacing
    return nib.Nifti1Image(data_zyx.transpose(2, 1, 0), np.diag([dx, dy, dz, 1.0]))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
@pytest.mark.parametrize("name", ["v.nii", "v.nii.gz"])
def test_nifti_round_trip_keeps_dtype(tmp_path, dtype, name):
    data = _ramp(dtype)
    p = tmp_path / name
    nib.save(_nifti(data), p)
    v = load_volume(p)
    _assert_volume(v, data, SPACING)
    assert v.data.flags.c_contiguous


def test_nifti_scaled_data_becomes_float32(tmp_path):
    data = _ramp(np.int16)
    img = _nifti(data)
    img.header.set_slope_inter(2.0, -1.0)
    p = tmp_path / "scaled.nii"
    nib.save(img, p)
    v = load_volume(p)
    assert v.dtype == np.float32
    np.testing.assert_allclose(v.data, data.astype(np.float64) * 2.0 - 1.0, rtol=1e-6)


def test_nifti_trailing_singleton_is_squeezed(tmp_path):
    data = _ramp(np.uint8)
    dz, dy, dx = SPACING
    p = tmp_path / "v4.nii.gz"
    nib.save(nib.Nifti1Image(data.transpose(2, 1, 0)[..., np.newaxis],
                             np.diag([dx, dy, dz, 1.0])), p)
    _assert_volume(load_volume(p), data, SPACING)


def test_nifti_time_series_is_refused(tmp_path):
    p = tmp_path / "ts.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 3, 2, 5), np.uint8), np.eye(4)), p)
    with pytest.raises(InputError, match="four_to_three") as err:
        load_volume(p)
    assert str(p) in str(err.value) and "(4, 3, 2, 5)" in str(err.value)


def test_nifti_units_convert_to_mm(tmp_path):
    data = _ramp(np.uint8)
    img = _nifti(data, spacing=(1500.0, 900.0, 800.0))
    img.header.set_xyzt_units("micron")
    p = tmp_path / "um.nii"
    nib.save(img, p)
    np.testing.assert_allclose(load_volume(p).spacing, SPACING, rtol=1e-6)


# ----------------------------------------------------------------------------- shared data

_INDEX = json.loads((DATA / "INDEX.json").read_text()) if (DATA / "INDEX.json").is_file() else {}


@pytest.mark.parametrize("name", sorted(_INDEX) or ["(none)"])
def test_shared_data_matches_index(name):
    if not _INDEX:
        pytest.skip(f"shared data folder {DATA} (INDEX.json) is absent")
    entry = _INDEX[name]
    v = load_volume(DATA / name)
    # INDEX lists dims and spacing x, y, z; the array is [z, y, x].
    assert v.shape == tuple(reversed(entry["dims"]))
    assert v.dtype == np.dtype(entry["dtype"])
    np.testing.assert_allclose(v.spacing, tuple(reversed(entry["spacing"])), rtol=1e-5)
    if "value_range" in entry:
        assert v.value_range == tuple(float(x) for x in entry["value_range"])
    assert v.name == name


# ----------------------------------------------------------------------------- images


def _image(h=5, w=7):
    rng = np.random.default_rng(7)
    alpha = rng.uniform(0.05, 1.0, (h, w, 1)).astype(np.float32)
    alpha[0, 0] = 0.0
    straight = rng.uniform(0.0, 1.0, (h, w, 3)).astype(np.float32)
    img = np.concatenate([straight * alpha, alpha], axis=2)
    return img


@pytest.mark.parametrize("name, bits, tol", [
    ("a.png", None, 1 / 255), ("a.png", 8, 1 / 255), ("a.png", 16, 1 / 65535),
    ("a.tif", None, 0.5 / 65535), ("a.tiff", 8, 0.5 / 255), ("a.tif", 32, 0),
    ("a.exr", None, 1e-3), ("a.exr", 32, 0),
])
def test_image_round_trip(tmp_path, name, bits, tol):
    img = _image()
    p = tmp_path / name
    save_image(p, img, bit_depth=bits)
    back = read_image(p)
    assert back.dtype == np.float32 and back.shape == img.shape
    np.testing.assert_allclose(back, img, atol=tol + 1e-7)
    assert _listing(tmp_path) == [name]


@pytest.mark.parametrize("shape", [(4, 6), (4, 6, 1), (4, 6, 3)])
@pytest.mark.parametrize("name", ["g.png", "g.tif", "g.exr"])
def test_gray_and_rgb(tmp_path, shape, name):
    img = np.linspace(0, 1, int(np.prod(shape)), dtype=np.float32).reshape(shape)
    p = tmp_path / name
    save_image(p, img)
    back = read_image(p)
    channels = 1 if len(shape) == 2 else shape[2]
    assert back.shape == (4, 6, channels)
    np.testing.assert_allclose(back, img.reshape(4, 6, channels), atol=1 / 255)


def test_png_stores_straight_alpha(tmp_path):
    premult = np.array([[[0.2, 0.1, 0.05, 0.5], [0.01, 0.02, 0.003, 0.02],
                         [0.0, 0.0, 0.0, 0.0]]], np.float32)
    p = tmp_path / "semi.png"
    save_image(p, premult)
    straight = read_image(p, premultiplied=False)
    alpha = premult[..., 3:]
    expected = np.where(alpha > 0, premult[..., :3] / np.where(alpha > 0, alpha, 1), 0)
    np.testing.assert_allclose(straight[..., :3], expected, atol=1 / 255 + 1e-6)
    np.testing.assert_allclose(straight[..., 3:], alpha, atol=0.5 / 255 + 1e-6)
    # And premultiplied back in memory.
    np.testing.assert_allclose(read_image(p), premult, atol=1 / 255)
    # An independent decoder sees the same straight values on disk.
    PIL = pytest.importorskip("PIL.Image")
    with PIL.open(p) as im:
        assert im.mode == "RGBA"
        disk = np.asarray(im, dtype=np.float32) / 255
    np.testing.assert_allclose(disk[..., :3], expected, atol=1 / 255 + 1e-6)


def test_exr_keeps_float_values_and_premultiplied_alpha(tmp_path):
    img = np.array([[[2.5, -0.25, 100.0, 0.5], [0.1, 0.2, 0.3, 0.0]]], np.float32)
    for bits, tol in ((32, 0.0), (16, 2e-3)):
        p = tmp_path / f"hdr{bits}.exr"
        save_image(p, img, bit_depth=bits)
        np.testing.assert_allclose(read_image(p), img, rtol=tol)
    # The file holds associated alpha, so the straight view divides by it.
    straight = read_image(tmp_path / "hdr32.exr", premultiplied=False)
    np.testing.assert_allclose(straight[0, 0, :3], img[0, 0, :3] / 0.5)


def test_exr_half_overflow_suggests_32_bits(tmp_path):
    with pytest.raises(InputError, match="bit_depth=32"):
        save_image(tmp_path / "big.exr", np.full((2, 2, 3), 1e6, np.float32))


def test_integer_formats_clip(tmp_path):
    img = np.array([[[-0.5, 0.5, 1.5]]], np.float32)
    save_image(tmp_path / "c.png", img)
    np.testing.assert_allclose(read_image(tmp_path / "c.png")[0, 0], [0, 128 / 255, 1])


def test_new_file_gets_umask_mode(tmp_path):
    save_image(tmp_path / "m.png", np.zeros((2, 2), np.float32))
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "m.png").stat().st_mode & 0o777 == 0o666 & ~mask


@pytest.mark.parametrize("name, img, kwargs, match", [
    ("x.jpg", np.zeros((2, 2, 4), np.float32), {}, r"\.png \.tif \.tiff \.exr"),
    ("x.png", np.zeros((2, 2, 2), np.float32), {}, r"\(2, 2, 2\)"),
    ("x.png", np.zeros((2, 2, 2, 4), np.float32), {}, "shape"),
    ("x.png", np.zeros((0, 2, 4), np.float32), {}, "empty"),
    ("x.png", np.zeros((2, 2, 4), np.uint16), {}, "uint16"),
    ("x.png", np.full((2, 2, 4), np.nan, np.float32), {}, "16 NaN"),
    ("x.tif", np.full((2, 2, 3), np.inf, np.float32), {}, "Inf"),
    ("x.png", np.zeros((2, 2, 4), np.float32), {"bit_depth": 32}, "bit_depth=32"),
    ("x.exr", np.zeros((2, 2, 4), np.float32), {"bit_depth": 8}, "bit_depth=8"),
    ("x.tif", np.zeros((2, 2, 4), np.float32), {"bit_depth": 12}, "8, 16, 32"),
    ("x.tif", np.zeros((2, 2, 4), np.float32), {"bit_depth": "16"}, "bit_depth"),
])
def test_save_image_bad_input(tmp_path, name, img, kwargs, match):
    p = tmp_path / name
    with pytest.raises(InputError, match=match) as err:
        save_image(p, img, **kwargs)
    assert str(p) in str(err.value)
    assert _listing(tmp_path) == []


def test_save_image_missing_directory(tmp_path):
    p = tmp_path / "no" / "such" / "dir" / "x.png"
    with pytest.raises(InputError, match="does not exist") as err:
        save_image(p, np.zeros((2, 2), np.float32))
    assert str(p) in str(err.value)


def test_save_image_parent_is_a_file(tmp_path):
    (tmp_path / "f").write_bytes(b"")
    with pytest.raises(InputError, match="not a directory"):
        save_image(tmp_path / "f" / "x.png", np.zeros((2, 2), np.float32))


def test_save_image_onto_a_directory(tmp_path):
    (tmp_path / "d.png").mkdir()
    with pytest.raises(InputError, match="is a directory"):
        save_image(tmp_path / "d.png", np.zeros((2, 2), np.float32))


@pytest.fixture
def existing_png(tmp_path):
    p = tmp_path / "keep.png"
    save_image(p, _image())
    return p, p.read_bytes()


def test_failed_save_nan_keeps_old_file(existing_png):
    p, before = existing_png
    bad = _image()
    bad[1, 1, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        save_image(p, bad)
    assert p.read_bytes() == before
    assert _listing(p.parent) == [p.name]


def test_failed_write_midway_keeps_old_file_and_removes_temp(existing_png, monkeypatch):
    p, before = existing_png
    seen = []

    def broken_writer(target, tmp, img, band_pixels, fmt, unassociated):
        seen.append(Path(tmp))
        Path(tmp).write_bytes(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(swio, "_write_oiio", broken_writer)
    with pytest.raises(InputError, match="No space left") as err:
        save_image(p, _image())
    assert str(p) in str(err.value)
    assert seen and seen[0].parent == p.parent and seen[0].suffix == ".png"
    assert seen[0].name.startswith(".keep.png.tmp-")
    assert p.read_bytes() == before
    assert _listing(p.parent) == [p.name]


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="root ignores directory permissions")
def test_unwritable_directory_keeps_old_file(existing_png):
    p, before = existing_png
    os.chmod(p.parent, 0o500)
    try:
        with pytest.raises(InputError, match="not writable") as err:
            save_image(p, _image())
        assert str(p) in str(err.value)
    finally:
        os.chmod(p.parent, 0o700)
    assert p.read_bytes() == before
    assert _listing(p.parent) == [p.name]


def test_read_image_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_image(tmp_path / "none.png")
    with pytest.raises(InputError, match="directory"):
        read_image(tmp_path)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"garbage" * 10)
    with pytest.raises(InputError) as err:
        read_image(bad)
    assert str(bad) in str(err.value)


# ----------------------------------------------------------------------------- atomic writes


def test_atomic_write_text_and_bytes(tmp_path):
    p = tmp_path / "r.json"
    atomic_write_text(p, '{"a": 1}\n')
    assert p.read_text() == '{"a": 1}\n'
    atomic_write_bytes(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    atomic_write_text(p, "é", encoding="latin-1")
    assert p.read_bytes() == b"\xe9"
    assert _listing(tmp_path) == ["r.json"]


def test_atomic_write_keeps_existing_mode(tmp_path):
    p = tmp_path / "r.txt"
    p.write_text("old")
    os.chmod(p, 0o640)
    atomic_write_text(p, "new")
    assert p.stat().st_mode & 0o777 == 0o640


def test_atomic_write_bad_input(tmp_path):
    with pytest.raises(InputError, match="atomic_write_text"):
        atomic_write_bytes(tmp_path / "a", "text")
    with pytest.raises(InputError, match="atomic_write_bytes"):
        atomic_write_text(tmp_path / "a", b"bytes")
    with pytest.raises(InputError, match="cannot encode"):
        atomic_write_text(tmp_path / "a", "é", encoding="ascii")
    with pytest.raises(InputError, match="does not exist"):
        atomic_write_text(tmp_path / "missing" / "a", "x")
    assert _listing(tmp_path) == []


def test_atomic_write_failure_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "r.json"
    p.write_text("old")

    def fail(src, dst):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(swio.os, "replace", fail)
    with pytest.raises(InputError, match="Input/output error") as err:
        atomic_write_text(p, "new")
    assert str(p) in str(err.value)
    assert p.read_text() == "old"
    assert _listing(tmp_path) == ["r.json"]


# ----------------------------------------------------------------------------- hostile files
# Each reader case runs in a child process under a 2 GB address-space limit: before the fixes
# each of them read gigabytes (and died of MemoryError there) instead of refusing at once.

_LIMITED_LOAD = """
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))
from shearwarp_cl.errors import InputError
from shearwarp_cl.io import load_volume
try:
    load_volume(sys.argv[1])
except InputError as exc:
    print(exc)
    sys.exit(2)
except MemoryError:
    print("MemoryError")
    sys.exit(3)
"""


def _load_limited(path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _LIMITED_LOAD, str(path)], capture_output=True,
                          text=True, timeout=120)
    return done.returncode, done.stdout + done.stderr


_HEADER_444 = b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 4 4 4\nencoding: %s\n"


def test_nrrd_raw_part_far_larger_than_header_is_refused_unread(tmp_path):
    p = tmp_path / "big.nrrd"
    with open(p, "wb") as f:
        f.write(_HEADER_444 % b"raw" + b"\n")
        f.truncate(6 << 30)  # sparse: 6 GB of data part for a 64-byte volume
    rc, out = _load_limited(p)
    assert rc == 2, out
    assert "64" in out and "raw data part" in out


def _gzip_bomb(inflated_gib: int) -> bytes:
    """A gzip stream of zeros inflating to ``inflated_gib`` GiB, built from one repeated
    full-flush block (its trailer does not match, which only the very end would notice)."""
    import zlib

    c = zlib.compressobj(9, zlib.DEFLATED, 31)
    chunk = bytes(16 << 20)
    first = c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH)
    return first + block * (inflated_gib * 64 - 1) + c.flush()


def test_nrrd_gzip_bomb_is_refused_with_bounded_memory(tmp_path):
    p = tmp_path / "bomb.nrrd"
    p.write_bytes(_HEADER_444 % b"gzip" + b"\n" + _gzip_bomb(3))
    rc, out = _load_limited(p)
    assert rc == 2, out
    assert "inflates to more than the 64 bytes" in out


def test_nrrd_bzip2_part_inflating_beyond_header_is_refused(tmp_path):
    import bz2

    p = tmp_path / "b.nrrd"
    p.write_bytes(_HEADER_444 % b"bzip2" + b"\n" + bz2.compress(bytes(10 << 20)))
    with pytest.raises(InputError, match="inflates to more than the 64 bytes"):
        load_volume(p)


@pytest.mark.parametrize("encoding", [b"gzip", b"bzip2", b"raw"])
def test_nrrd_detached_data_file_that_is_a_device_is_refused(tmp_path, encoding):
    p = tmp_path / "v.nhdr"
    p.write_bytes(_HEADER_444 % encoding + b"data file: /dev/urandom\n")
    rc, out = _load_limited(p)
    assert rc == 2, out
    assert "not a regular file" in out


def test_nrrd_compressed_round_trips_through_the_bounded_reader(tmp_path):
    data = _ramp(np.int16)
    for encoding in ("gzip", "bzip2", "raw", "ascii"):
        p = tmp_path / f"v_{encoding}.nrrd"
        nrrd.write(str(p), data, {"encoding": encoding}, index_order="C")
        np.testing.assert_array_equal(load_volume(p).data, data)


def test_nrrd_short_data_part_is_refused(tmp_path):
    p = tmp_path / "short.nrrd"
    p.write_bytes(_HEADER_444 % b"raw" + b"\n" + bytes(60))
    with pytest.raises(InputError, match="60 bytes but the header's sizes and type need 64"):
        load_volume(p)


def test_volume_larger_than_memory_is_refused_before_reading(tmp_path, monkeypatch):
    p = tmp_path / "huge.nrrd"
    p.write_bytes(b"NRRD0004\ntype: uint16\ndimension: 3\nsizes: 60000 60000 60000\n"
                  b"endian: little\nencoding: gzip\n\n")
    with pytest.raises(InputError, match="60000x60000x60000 uint16 voxels needs about 432000 GB"):
        load_volume(p)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_float64_beyond_float32_range_is_named(tmp_path):
    p = tmp_path / "big.npy"
    data = np.ones((3, 4, 5))
    data[1, 2, 3] = 1e300
    np.save(p, data)
    with pytest.raises(InputError, match="exceed the float32 range") as err:
        load_volume(p)
    assert "Inf" not in str(err.value)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_float64_values_that_underflow_float32_are_reported(tmp_path):
    p = tmp_path / "tiny.npy"
    data = np.ones((3, 4, 5))
    data[0, 0, :2] = 1e-300
    np.save(p, data)
    with pytest.warns(swio.ShearWarpWarning, match="2 float64 value.*subnormal or zero"):
        v = load_volume(p)
    assert v.data[0, 0, 0] == 0.0
    np.save(p, np.full((3, 4, 5), 1e-300))
    with pytest.raises(InputError, match="every nonzero float64 value is below"):
        load_volume(p)


@pytest.mark.parametrize("slope, inter", [(np.inf, 0.0), (-np.inf, 0.0), (2.0, np.inf)])
def test_nifti_non_finite_scaling_is_refused(tmp_path, slope, inter):
    p = tmp_path / "s.nii"
    img = _nifti(_ramp(np.int16))
    img.header["scl_slope"] = slope
    img.header["scl_inter"] = inter
    nib.save(img, p)
    # nibabel refuses an infinite intercept itself; an infinite slope it turned into "no
    # scaling" without a word
    with pytest.raises(InputError, match="not finite|invalid intercept inf"):
        load_volume(p)


@pytest.mark.parametrize("writer, kind", [
    (lambda p: nrrd.write(str(p), _ramp(np.uint8), index_order="C"), "an NRRD file"),
    (lambda p: p.write_bytes(b"\x1f\x8b" + bytes(100)), "a gzip file"),
    (lambda p: p.write_bytes(b"hello, this is text"), "is not a NumPy .npy file"),
])
def test_npy_name_on_another_format_says_what_it_is(tmp_path, writer, kind):
    p = tmp_path / "renamed.npy"
    writer(p)
    with pytest.raises(InputError, match=kind) as err:
        load_volume(p)
    assert "pickle" not in str(err.value)


def test_volume_name_too_long_is_one_line(tmp_path):
    with pytest.raises(InputError, match="too long.*shorter file name"):
        load_volume(tmp_path / ("a" * 300 + ".nrrd"))


def test_output_directory_name_too_long_is_one_line(tmp_path):
    with pytest.raises(InputError, match="too long"):
        save_image(tmp_path / ("b" * 300) / "x.png", _image())


def test_permission_denied_on_a_volume_path_is_one_line(tmp_path, monkeypatch):
    p = tmp_path / "v.npy"
    np.save(p, _ramp(np.uint8))

    def denied(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "is_dir", denied)
    with pytest.raises(InputError, match="Permission denied; fix its permissions"):
        load_volume(p)


def test_longest_legal_output_name_is_writable(tmp_path):
    p = tmp_path / ("c" * 251 + ".png")  # 255 bytes, the longest name
    save_image(p, _image())
    assert _listing(tmp_path) == [p.name]
    np.testing.assert_allclose(read_image(p), _image(), atol=1 / 255)


def test_symlinked_output_writes_through_to_its_target(tmp_path):
    target_dir = tmp_path / "real"
    target_dir.mkdir()
    target = target_dir / "frame.png"
    target.write_bytes(b"old")
    link = tmp_path / "latest.png"
    link.symlink_to(target)
    save_image(link, _image())
    assert link.is_symlink() and os.readlink(link) == str(target)
    np.testing.assert_allclose(read_image(target), _image(), atol=1 / 255)
    assert _listing(target_dir) == ["frame.png"]


@pytest.mark.parametrize("name, bits", [("big.png", 8), ("big.exr", 16), ("big.tif", 16)])
def test_big_images_are_written_by_bands(tmp_path, name, bits):
    import tracemalloc

    image = np.zeros((2048, 2048, 4), np.float32)
    image[::7, ::5] = (0.25, 0.5, 0.75, 1.0)
    image[1::3, ::2] = (0.1, 0.2, 0.3, 0.5)
    tracemalloc.start()
    try:
        save_image(tmp_path / name, image, bit_depth=bits)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # converting the whole 64 MB image at once took five times its size
    assert peak < image.nbytes / 2
    back = read_image(tmp_path / name)
    np.testing.assert_allclose(back, image, atol=1 / 255 if bits == 8 else 1e-3)


def test_uint8_frames_are_written_as_they_are(tmp_path, rng):
    """An 8-bit premultiplied frame (render(dtype="uint8")) goes to 8-bit files unchanged:
    TIFF keeps the premultiplied bytes, PNG un-premultiplies them in integers (opaque pixels
    exactly), and a 16-bit or float file gets value / 255."""
    alpha = rng.integers(0, 256, size=(9, 11, 1)).astype(np.uint8)
    alpha[0] = 255
    colour = (rng.random((9, 11, 3)) * alpha).astype(np.uint8)  # premultiplied: c <= a
    frame = np.concatenate([colour, alpha], axis=2)
    swio.save_image(tmp_path / "f.tif", frame, bit_depth=8)
    import OpenImageIO as oiio
    tif = oiio.ImageInput.open(str(tmp_path / "f.tif"))
    stored = tif.read_image("uint8")
    tif.close()
    np.testing.assert_array_equal(stored, frame)
    swio.save_image(tmp_path / "f.png", frame)
    straight = np.rint(read_image(tmp_path / "f.png", premultiplied=False) * 255.0)
    np.testing.assert_array_equal(straight[0], frame[0])  # opaque row: identical
    a = alpha[..., 0].astype(np.float64)
    want = np.where(a[..., None] > 0, np.floor(colour * 255.0 / np.maximum(a, 1)[..., None] + 0.5), 0)
    np.testing.assert_array_equal(straight[..., :3], np.minimum(want, 255))  # rounded half up
    swio.save_image(tmp_path / "f16.png", frame, bit_depth=16)
    np.testing.assert_allclose(read_image(tmp_path / "f16.png")[0], frame[0] / 255.0, atol=1e-4)
    with pytest.raises(InputError, match="premultiplied RGBA"):
        swio.save_image(tmp_path / "g.png", frame[..., 0])
