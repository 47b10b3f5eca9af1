"""The warp kernel against scikit-image's warp with the same affine map."""

import os
import subprocess
import sys

import numpy as np
import pyopencl as cl
import pytest
from skimage.transform import AffineTransform, warp

from shearwarp_cl.composite import CompositeResult
from shearwarp_cl.errors import InputError
from shearwarp_cl.golden import warp_image
from shearwarp_cl.warp import OUTPUT_MODES, WARP_LANE_CHOICES, WARP_LANES_CPU, Warper, inverse_affine, validate_background, validate_mode


def composite_result(runtime, intermediate):
    """``intermediate`` ``[H, W, C + 1]`` on the device as the compositing stage leaves it:
    inside a zero border."""
    height, width, channels = intermediate.shape
    padded = np.zeros((height + 2, width + 2, channels), np.float32)
    padded[1:-1, 1:-1] = intermediate
    buffer = cl.Buffer(runtime.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                       hostbuf=padded)
    return CompositeResult(image=buffer, size=(width, height), channels=channels - 1, event=None)


def device_warp(runtime, intermediate, matrix, size, background=(0, 0, 0, 0), lanes=None,
                dtype="float32", mode="RGBA"):
    result = composite_result(runtime, intermediate)
    warper = Warper(runtime, result.channels, dtype, lanes=lanes, mode=mode)
    image, event = warper.warp(result, matrix, size, validate_background(background))
    return image


class AsGpu:
    """A runtime that says it is no CPU: the warper then builds its one-pixel-a-work-item
    kernel (ROW_LOOP 0, the GPU path), which runs on the CPU all the same."""

    is_cpu = False

    def __init__(self, runtime):
        self._runtime = runtime

    def __getattr__(self, name):
        return getattr(self._runtime, name)


def skimage_reference(intermediate, matrix, size):
    """skimage.transform.warp per channel: bilinear, zero outside, no clipping."""
    width, height = size
    inverse = np.vstack([inverse_affine(matrix), [0, 0, 1]])  # output (u, v) -> input (x, y)
    transform = AffineTransform(matrix=inverse)
    channels = [warp(intermediate[..., c].astype(np.float64), transform, output_shape=(height, width),
                     order=1, mode="constant", cval=0.0, clip=False, preserve_range=True)
                for c in range(intermediate.shape[-1])]
    return np.stack(channels, axis=-1)


MATRICES = [
    np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    np.array([[1.7, 0.3, 20.0], [-0.4, 1.5, 35.5]]),
    np.array([[0.6, -0.9, 70.0], [0.8, 0.45, 3.25]]),
    np.array([[-1.2, 0.1, 90.0], [0.2, -1.1, 80.0]]),  # a mirrored view
]


@pytest.mark.parametrize("matrix", MATRICES)
@pytest.mark.parametrize("channels", [2, 4])
def test_warp_kernel_matches_skimage(runtime, rng, matrix, channels):
    intermediate = rng.random((37, 53, channels)).astype(np.float32)
    intermediate[..., :-1] *= intermediate[..., -1:]
    size = (101, 87)
    got = device_warp(runtime, intermediate, matrix, size)
    reference = skimage_reference(intermediate, matrix, size)
    if channels == 2:  # gray comes out as (c, c, c, a)
        reference = np.concatenate([np.repeat(reference[..., :1], 3, -1), reference[..., 1:]], -1)
    np.testing.assert_allclose(got, reference, atol=2e-5)
    # and the oracle's own warp agrees with both
    oracle = warp_image(intermediate.astype(np.float64), matrix, size)
    if channels == 2:
        oracle = np.concatenate([np.repeat(oracle[..., :1], 3, -1), oracle[..., 1:]], -1)
    np.testing.assert_allclose(oracle, reference, atol=1e-9)


def test_warp_composites_over_background(runtime, rng):
    intermediate = np.zeros((8, 8, 4), np.float32)
    intermediate[2:6, 2:6] = (0.25, 0.1, 0.0, 0.5)
    got = device_warp(runtime, intermediate, MATRICES[0], (8, 8), background=(0.0, 0.0, 1.0, 1.0))
    np.testing.assert_allclose(got[4, 4], (0.25, 0.1, 0.5, 1.0), atol=1e-6)
    np.testing.assert_allclose(got[0, 0], (0.0, 0.0, 1.0, 1.0), atol=1e-6)


@pytest.mark.parametrize("background", [(2.0,), (0, 0), "blue", (0, 0, 0, float("nan"))])
def test_bad_background(background):
    with pytest.raises(InputError, match="background"):
        validate_background(background)


@pytest.mark.parametrize("channels", [2, 4])
@pytest.mark.parametrize("dtype, lanes", [("uint8", 1), ("uint8", 16), ("float32", 1)])
def test_warp_lanes_change_nothing(runtime, rng, channels, dtype, lanes):
    """The vector row step (default 8 pixels on CPUs) against the scalar one and another
    width: the same image bit for bit, on rows whose covered stretch is no multiple of 8."""
    intermediate = rng.random((37, 53, channels)).astype(np.float32)
    intermediate[..., :-1] *= intermediate[..., -1:]
    for matrix in MATRICES[1:]:
        default = device_warp(runtime, intermediate, matrix, (101, 87), (0.1, 0.2, 0.3, 1.0),
                              dtype=dtype)
        other = device_warp(runtime, intermediate, matrix, (101, 87), (0.1, 0.2, 0.3, 1.0),
                            lanes=lanes, dtype=dtype)
        np.testing.assert_array_equal(other, default)


@pytest.mark.parametrize("lanes", [WARP_LANES_CPU, max(WARP_LANE_CHOICES)])
def test_every_warp_step_builds_again_from_pocls_cache(tmp_path, lanes):
    """Each lane count builds in a fresh process and again from PoCL's on-disk cache (a
    16-lane program that called PoCL's convert_int16 had lost its kernel there: found on an
    AMD EPYC through PoCL 3.0). Two processes sharing a fresh cache directory."""
    script = ("from shearwarp_cl.device import get_runtime\n"
              "from shearwarp_cl.warp import Warper\n"
              f"Warper(get_runtime(), 1, 'uint8', lanes={lanes})\n")
    env = {**os.environ, "POCL_CACHE_DIR": str(tmp_path)}
    for attempt in ("compiled", "from the cache"):
        done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, f"{attempt}: {done.stderr[-2000:]}"


@pytest.mark.parametrize("lanes", [0, 3, 32, "8"])
def test_bad_lanes(runtime, lanes):
    with pytest.raises(InputError, match="lanes"):
        Warper(runtime, 1, lanes=lanes)


#: The RGBA values each output mode keeps.
MODE_VALUES = {"RGBA": [0, 1, 2, 3], "RGB": [0, 1, 2], "LA": [0, 3], "L": 0}


@pytest.mark.parametrize("channels", [2, 4])
@pytest.mark.parametrize("dtype", ["uint8", "float32"])
@pytest.mark.parametrize("path", ["row loop", "scalar row loop", "one pixel a work-item"])
def test_output_modes_hold_the_rgba_values(runtime, rng, channels, dtype, path):
    """Every mode holds exactly the values of the RGBA frame it leaves out from, background
    stretches and row ends included (an odd width, so no row is a whole number of steps)."""
    intermediate = rng.random((37, 53, channels)).astype(np.float32)
    intermediate[..., :-1] *= intermediate[..., -1:]
    target = AsGpu(runtime) if path == "one pixel a work-item" else runtime
    lanes = 1 if path == "scalar row loop" else None
    modes = [m for m in OUTPUT_MODES if channels == 2 or OUTPUT_MODES[m] > 2]
    for matrix in MATRICES[1:]:
        rgba = device_warp(target, intermediate, matrix, (101, 87), (0.1, 0.2, 0.3, 0.9),
                           lanes=lanes, dtype=dtype)
        for mode in modes:
            got = device_warp(target, intermediate, matrix, (101, 87), (0.1, 0.2, 0.3, 0.9),
                              lanes=lanes, dtype=dtype, mode=mode)
            assert got.dtype == np.dtype(dtype)
            np.testing.assert_array_equal(got, rgba[..., MODE_VALUES[mode]], err_msg=mode)


@pytest.mark.parametrize("mode", ["rgba", "RGBX", 4, None])
def test_bad_mode(mode):
    with pytest.raises(InputError, match="not an output mode"):
        validate_mode(mode, 1)


@pytest.mark.parametrize("mode", ["L", "LA"])
def test_luminance_modes_need_a_gray_frame(mode):
    assert validate_mode(mode, 1) == OUTPUT_MODES[mode]
    with pytest.raises(InputError, match="gray frames"):
        validate_mode(mode, 3)


def _counting_maps(monkeypatch):
    """Count the warp's blocking maps (pyopencl.enqueue_map_buffer calls)."""
    calls = []
    real = cl.enqueue_map_buffer

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(cl, "enqueue_map_buffer", counted)
    return calls


def _frames_into(runtime, intermediate, out, dtype):
    """Warp with two matrices into ``out`` in turn, and into fresh arrays; returns both lists."""
    result = composite_result(runtime, intermediate)
    warper = Warper(runtime, result.channels, dtype)
    background = validate_background((0.1, 0.2, 0.3, 1.0))
    into, fresh = [], []
    for matrix in MATRICES[1:3] * 2:
        into.append(warper.warp(result, matrix, (101, 87), background, out=out)[0].copy())
        fresh.append(warper.warp(result, matrix, (101, 87), background)[0])
    return into, fresh


@pytest.mark.parametrize("dtype", ["uint8", "float32"])
def test_output_arrays_are_written_in_place_without_a_map(runtime, rng, monkeypatch, dtype):
    """On a CPU device that writes a USE_HOST_PTR buffer into the array itself, frames into
    the caller's reused ``out`` and into fresh arrays wait on the warp's event alone (no map),
    the device probed once for each alignment an array starts at, and every frame
    holds what the map gives (the frames on a device that keeps a copy, below)."""
    intermediate = rng.random((37, 53, 2)).astype(np.float32)
    intermediate[..., :-1] *= intermediate[..., -1:]
    maps = _counting_maps(monkeypatch)
    probes = []
    fill = cl.enqueue_fill_buffer
    monkeypatch.setattr(cl, "enqueue_fill_buffer",
                        lambda *a, **k: probes.append(1) or fill(*a, **k))
    out = np.empty((87, 101, 4), np.dtype(dtype))
    into, fresh = _frames_into(runtime, intermediate, out, dtype)
    alignments = {min(a.ctypes.data & -a.ctypes.data, 4096) for a in [out, *fresh]}
    assert maps == [] and len(probes) == len(alignments)
    monkeypatch.setattr(cl, "enqueue_fill_buffer", lambda *a, **k: _NothingWritten())
    mapped = _frames_into(runtime, intermediate, out, dtype)[1]
    for a, b, c in zip(into, fresh, mapped):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


class _NothingWritten:
    """A fill's event for a fill that wrote nothing the host can see."""

    def wait(self):
        pass


@pytest.mark.parametrize("device", ["keeps its own copy", "no CPU"])
def test_other_devices_keep_the_map(runtime, rng, monkeypatch, device):
    """Where the probe byte does not reach the array (a device holding a copy of its own,
    faked by a fill that writes nothing), and on devices that are no CPU, every frame is
    mapped, and holds the same values."""
    intermediate = rng.random((37, 53, 2)).astype(np.float32)
    intermediate[..., :-1] *= intermediate[..., -1:]
    target = runtime
    if device == "keeps its own copy":
        monkeypatch.setattr(cl, "enqueue_fill_buffer", lambda *a, **k: _NothingWritten())
    else:
        target = AsGpu(runtime)
    maps = _counting_maps(monkeypatch)
    into, fresh = _frames_into(target, intermediate, np.empty((87, 101, 4), np.uint8), "uint8")
    assert len(maps) == len(into) + len(fresh)
    for a, b in zip(into, fresh):
        np.testing.assert_array_equal(a, b)


def block_extents(intermediate, rows=8):
    """Per ``rows`` rows of ``intermediate``, the columns ``[lo, hi)`` of its nonzero pixels
    (``(width, 0)`` for none): the compositing kernel's row extents, tight."""
    height, width = intermediate.shape[:2]
    extents = np.tile(np.int32([width, 0]), (-(-height // rows), 1))
    ys, xs = np.nonzero(np.any(intermediate != 0, axis=-1))
    np.minimum.at(extents[:, 0], ys // rows, xs)
    np.maximum.at(extents[:, 1], ys // rows, xs + 1)
    return extents


@pytest.mark.parametrize("perspective", [False, True], ids=["affine", "projective"])
@pytest.mark.parametrize("gray", [True, False], ids=["gray", "rgb"])
def test_row_extents_sample_only_where_the_image_is_not_zero(runtime, rng, perspective, gray):
    """With the row extents, every output pixel is the same, bit for bit, as without them,
    over rotations, zooms from minifying to magnifying and shifts, for an image that is zero
    outside a few blobs (the warp then samples fewer pixels: checked on its own below)."""
    height, width = 71, 90
    channels = 2 if gray else 4
    intermediate = np.zeros((height, width, channels), np.float32)
    yy, xx = np.mgrid[:height, :width]
    for cx, cy, r in ((30, 20, 12), (70, 50, 9), (10, 60, 5)):
        inside = (xx - cx) ** 2 + (yy - cy) ** 2 < r * r
        intermediate[inside] = rng.uniform(0.1, 1.0, (inside.sum(), channels))
    intermediate[3, 85] = 0.5  # a lone pixel near an edge
    extents = block_extents(intermediate)
    extent_buffer = cl.Buffer(runtime.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                              hostbuf=extents)
    plain = composite_result(runtime, intermediate)
    bounded = CompositeResult(image=plain.image, size=plain.size, channels=plain.channels,
                              event=None, extents=extent_buffer, extent_rows=8)
    with_extents = Warper(runtime, plain.channels, "uint8", perspective=perspective)
    without = Warper(runtime, plain.channels, "uint8", perspective=perspective)
    size = (123, 97)
    for trial in range(40):
        angle, zoom = rng.uniform(0, 2 * np.pi), np.exp(rng.uniform(np.log(0.4), np.log(4.0)))
        if trial % 8 == 0:
            angle = (trial // 8) * np.pi / 2  # axis-aligned: a row along one intermediate row
        c, s = np.cos(angle) * zoom, np.sin(angle) * zoom
        matrix = np.array([[c, -s, rng.uniform(-40, 80)], [s, c, rng.uniform(-40, 80)]])
        if perspective:
            matrix = np.vstack([matrix, [rng.uniform(-2e-3, 2e-3), rng.uniform(-2e-3, 2e-3), 1.0]])
        background = validate_background(rng.uniform(0, 1, 4))
        got, _ = with_extents.warp(bounded, matrix, size, background)
        want, _ = without.warp(plain, matrix, size, background)
        np.testing.assert_array_equal(got, want, err_msg=f"trial {trial}")
