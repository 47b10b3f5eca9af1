"""The Renderer as a user meets it: what it builds, what it refuses, how views join up."""

import numpy as np
import pytest

from shearwarp_cl import Camera, InputError, Renderer, Shading, TransferFunction, Volume, golden, preset
from shearwarp_cl.composite import builds_tables
from shearwarp_cl.factor import factorize_view

GRAY = preset("ct-bone")
RGB = preset("ct-bone-color")


def test_builds_only_what_the_scene_needs(demo):
    renderer = Renderer(demo, GRAY, shading=None)
    renderer.render(Camera.orbit(10, 5), (64, 64))
    assert list(renderer.encoding_bytes) == ["z"]  # one encoding, for the axis in use
    assert renderer.classified.normals is None  # no normals when nothing is shaded
    assert "gradients" not in renderer.preprocessing
    assert renderer.classified.channels == 1  # gray transfer function, gray voxels
    renderer.render(Camera.orbit(80, 5), (64, 64))
    assert sorted(renderer.encoding_bytes) == ["x", "z"]
    shaded = Renderer(demo, RGB, shading=Shading())
    shaded.render(Camera.orbit(10, 5), (64, 64))
    assert shaded.classified.normals is not None and shaded.classified.channels == 3


def test_timings_are_reported(demo):
    """Each frame's timings are this frame's, in milliseconds: the kernels' profiling events
    and the host's share fit inside the frame's wall clock, which fits inside the caller's,
    however long after the frame the caller looks (the timings are made when looked at)."""
    import time

    renderer = Renderer(demo, GRAY)
    assert dict(renderer.timings) == {}
    for view in ((30, 20), (35, 20)):  # the first frame builds, the second only renders
        start = time.perf_counter()
        renderer.render(Camera.orbit(*view), (64, 48))
        wall_ms = (time.perf_counter() - start) * 1e3
        time.sleep(0.05)
        t = renderer.timings
        assert renderer.timings is t
        assert all(t[key] > 0 for key in ("composite_ms", "warp_ms", "host_ms"))
        # the warp waits for the compositing: their events do not overlap
        assert t["composite_ms"] + t["warp_ms"] <= t["frame_ms"] <= wall_ms
        assert t["host_ms"] <= t["frame_ms"]
    # classification and normals happen inside the encoding, on the device
    assert {"upload_volume", "encoding_z", "upload_z"} <= set(renderer.preprocessing)


def test_out_receives_the_frame(demo):
    renderer = Renderer(demo, GRAY)
    out = np.full((48, 64, 4), -1, np.float32)
    image = renderer.render(Camera.orbit(30, 20), (64, 48), out=out)
    assert image is out
    np.testing.assert_array_equal(out, renderer.render(Camera.orbit(30, 20), (64, 48)))
    with pytest.raises(InputError, match="out must be"):
        renderer.render(Camera.orbit(30, 20), (64, 48), out=np.zeros((48, 64, 4)))


def test_empty_scene_renders_background(demo):
    renderer = Renderer(demo, TransferFunction([(5000, 0.0), (6000, 1.0)]), background=(0.2, 0.4, 0.6))
    image = renderer.render(Camera.orbit(30, 20), (32, 32))
    np.testing.assert_allclose(image, np.broadcast_to([0.2, 0.4, 0.6, 1.0], image.shape), atol=1e-7)


def switch_views(volume, el=0.0):
    """Azimuths just either side of where the principal axis flips from z to x."""
    dz, _, dx = volume.spacing
    a = np.degrees(np.arctan2(dx, dz))
    return Camera.orbit(a - 1e-6, el), Camera.orbit(a + 1e-6, el)


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (1.4, 1.0, 0.8)])
def test_image_is_continuous_across_the_principal_axis_switch(demo, spacing):
    volume = Volume(demo.data, spacing=spacing)
    before, after = switch_views(volume)
    size = (96, 96)
    axes = {factorize_view(c.matrix(volume.shape, volume.spacing, size), volume.shape, volume.spacing).axis
            for c in (before, after)}
    assert axes == {0, 2}
    renderer = Renderer(volume, GRAY)
    a, b = renderer.render(before, size), renderer.render(after, size)
    # Two different slicings of the same field: they agree closely, as two neighbouring views
    # on one side of the switch do (the reference step below), not exactly.
    step = np.abs(renderer.render(Camera.orbit(np.degrees(np.arctan2(spacing[2], spacing[0])) - 1.0, 0), size) - a)
    jump = np.abs(a - b)
    assert jump[..., 3].mean() < 0.01
    assert jump.mean() <= 2 * step.mean() + 1e-3


def test_renderer_rejects_bad_arguments(demo):
    with pytest.raises(InputError, match="Volume"):
        Renderer(np.zeros((4, 4, 4)), GRAY)
    with pytest.raises(InputError, match="TransferFunction"):
        Renderer(demo, "ct-bone")
    with pytest.raises(InputError, match="min_voxel_opacity"):
        Renderer(demo, GRAY, min_voxel_opacity=1.5)
    with pytest.raises(InputError, match="max_ray_opacity"):
        Renderer(demo, GRAY, max_ray_opacity=0)
    with pytest.raises(InputError, match="shading"):
        Renderer(demo, GRAY, shading="phong")
    renderer = Renderer(demo, GRAY)
    with pytest.raises(InputError, match="Camera"):
        renderer.render(np.eye(4), (10, 10))
    with pytest.raises(InputError, match="size"):
        renderer.render(Camera.orbit(), (0, 10))
    with pytest.raises(InputError, match="size"):
        renderer.render(Camera.orbit(), (10, 10**6))


def test_tiny_volume_and_image(rng):
    volume = Volume(np.full((1, 1, 1), 1000, np.int16))
    image = Renderer(volume, GRAY, shading=None).render(Camera.orbit(20, 10), (1, 1))
    reference = golden.render(volume, GRAY, Camera.orbit(20, 10), (1, 1), shading=None)
    np.testing.assert_allclose(image, reference, atol=1e-6)
    assert image[0, 0, 3] > 0


@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
@pytest.mark.parametrize("background", [(0, 0, 0, 0), (0.2, 0.4, 0.6, 0.5)], ids=["clear", "translucent"])
def test_uint8_output_is_the_float_frame_rounded(demo, tf, background):
    """dtype="uint8": the warp kernel rounds each premultiplied value itself, within 0.5 LSB."""
    renderer = Renderer(demo, tf, background=background)
    camera, size = Camera.orbit(30, 20), (72, 64)
    exact = renderer.render(camera, size).astype(np.float64)
    eight = renderer.render(camera, size, dtype="uint8")
    assert eight.dtype == np.uint8 and eight.shape == (64, 72, 4)
    error = np.abs(eight.astype(np.float64) - np.clip(exact, 0, 1) * 255.0)
    assert error.max() <= 0.5 + 1e-3
    assert eight.max() > 0  # not an empty frame
    out = np.zeros((64, 72, 4), np.uint8)
    assert renderer.render(camera, size, out=out, dtype="uint8") is out
    np.testing.assert_array_equal(out, eight)


def test_bad_dtype_and_out_are_refused(demo):
    renderer = Renderer(demo, GRAY)
    with pytest.raises(InputError, match="dtype='float64'.*'uint8'"):
        renderer.render(Camera.orbit(0, 0), (32, 32), dtype="float64")
    with pytest.raises(InputError, match="uint8 array of shape"):
        renderer.render(Camera.orbit(0, 0), (32, 32), out=np.zeros((32, 32, 4), np.float32),
                        dtype="uint8")


@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
@pytest.mark.parametrize("fov", [0, 40], ids=["parallel", "perspective"])
def test_output_modes_are_the_rgba_frame_s_values(demo, tf, fov):
    """mode="RGB" / "LA" / "L": the values of the RGBA frame, bit for bit, in [H, W, 3],
    [H, W, 2] and [H, W] arrays (L and LA for gray frames only), into ``out`` as well."""
    renderer = Renderer(demo, tf, background=(0.2, 0.4, 0.6, 0.5))
    camera, size = Camera.orbit(30, 20, fov=fov), (71, 64)
    modes = {"RGB": [0, 1, 2]} if tf is RGB else {"RGB": [0, 1, 2], "LA": [0, 3], "L": 0}
    for dtype in ("uint8", "float32"):
        rgba = renderer.render(camera, size, dtype=dtype)
        for mode, values in modes.items():
            image = renderer.render(camera, size, dtype=dtype, mode=mode)
            expected = rgba[..., values]
            assert image.shape == expected.shape and image.dtype == rgba.dtype
            np.testing.assert_array_equal(image, expected)
            out = np.zeros(expected.shape, expected.dtype)
            assert renderer.render(camera, size, out=out, dtype=dtype, mode=mode) is out
            np.testing.assert_array_equal(out, expected)
    if tf is RGB:
        with pytest.raises(InputError, match="gray frames"):
            renderer.render(camera, size, mode="L")
    with pytest.raises(InputError, match=r"shape \(64, 71, 3\)"):
        renderer.render(camera, size, out=np.zeros((64, 71, 4), np.float32), mode="RGB")
    with pytest.raises(InputError, match="not an output mode"):
        renderer.render(camera, size, mode="rgb")
    with pytest.raises(InputError, match="must be C-contiguous"):
        renderer.render(camera, size, out=np.zeros((71, 64, 3), np.float32).transpose(1, 0, 2),
                        mode="RGB")


def test_frame_overhead_is_reported(demo):
    renderer = Renderer(demo, GRAY)
    renderer.render(Camera.orbit(30, 20), (64, 48))
    renderer.render(Camera.orbit(31, 20), (64, 48))
    t = renderer.timings
    assert t["tables_built"] == ("shade", "correction")
    # the tables' own kernel where they have one; on CPUs the compositing kernel builds them
    assert (t["tables_ms"] == 0) == builds_tables(renderer.runtime)
    # overhead is what the frame cost beyond the two kernels; host the part no kernel overlaps
    own = t["frame_ms"] - t["composite_ms"] - t["warp_ms"]  # no preprocessing in a second frame
    assert own - 0.05 <= t["overhead_ms"] <= own
    assert 0 < t["host_ms"] <= t["overhead_ms"] + 1e-9


SWEEP = [Camera.orbit(azimuth, 20) for azimuth in (30, 40, 50, 60)] + [
    Camera.orbit(35, 20, fov=40), Camera.orbit(95, -30)]  # an axis switch, perspective


@pytest.mark.parametrize("tf, mode", [(GRAY, "L"), (RGB, "RGBA")], ids=["gray", "rgb"])
def test_render_frames_gives_each_frame_render_gives(demo, tf, mode):
    """Frames enqueued one ahead of the wait: every image bit for bit what render gives it
    (across a principal-axis switch and into perspective), each a new array, the timings the
    frame's own as each is yielded."""
    renderer = Renderer(demo, tf)
    expected = [renderer.render(camera, (64, 48), dtype="uint8", mode=mode).copy()
                for camera in SWEEP]
    images = []
    for image in renderer.render_frames(iter(SWEEP), (64, 48), dtype="uint8", mode=mode):
        t = renderer.timings
        assert t["composite_ms"] > 0 and t["composite_ms"] + t["warp_ms"] <= t["frame_ms"]
        assert renderer.last_view.perspective == (len(images) == 4)
        images.append(image)
    assert len({id(image) for image in images}) == len(SWEEP)
    for got, want in zip(images, expected):
        np.testing.assert_array_equal(got, want)


def test_render_frames_yields_every_frame_before_a_bad_camera(demo):
    """A bad camera's error comes after the frames before it are out: a batch keeps them."""
    renderer = Renderer(demo, GRAY)
    frames = renderer.render_frames([SWEEP[0], SWEEP[1], "not a camera", SWEEP[2]], (32, 32))
    first, second = next(frames), next(frames)
    np.testing.assert_array_equal(second, renderer.render(SWEEP[1], (32, 32)))
    np.testing.assert_array_equal(first, renderer.render(SWEEP[0], (32, 32)))
    with pytest.raises(InputError, match="camera must be"):
        next(frames)

    def failing():
        yield SWEEP[0]
        raise OSError("the camera file went away")

    frames = renderer.render_frames(failing(), (32, 32))
    np.testing.assert_array_equal(next(frames), first)
    with pytest.raises(OSError, match="went away"):
        next(frames)


def test_render_frames_with_the_ray_caster(demo):
    renderer = Renderer(demo, GRAY, method="raycast")
    images = list(renderer.render_frames(SWEEP[:2], (32, 24)))
    np.testing.assert_array_equal(images[1], renderer.render(SWEEP[1], (32, 24)))
    assert set(renderer.timings) == {"raycast_ms", "frame_ms"}


def test_render_frames_into_out_arrays_in_turn(demo):
    """With ``out``, frame n lands in out[n % len(out)]; fewer than two distinct arrays, or one
    of another shape, is refused before anything renders."""
    renderer = Renderer(demo, RGB)
    expected = [renderer.render(camera, (40, 30), dtype="uint8", mode="RGB").copy()
                for camera in SWEEP]
    out = [np.empty((30, 40, 3), np.uint8) for _ in range(2)]
    for n, image in enumerate(renderer.render_frames(SWEEP, (40, 30), dtype="uint8", mode="RGB",
                                                     out=out)):
        assert image is out[n % 2]
        np.testing.assert_array_equal(image, expected[n])
    for bad, words in (([out[0]], "two distinct"), ([out[0], out[0]], "two distinct"),
                       ([out[0], np.empty((30, 40, 4), np.uint8)], "out must be")):
        with pytest.raises(InputError, match=words):
            list(renderer.render_frames(SWEEP, (40, 30), dtype="uint8", mode="RGB", out=bad))


def test_auto_precision_stores_colour_through_the_palette(demo):
    """"auto": 8-bit records, colour as a palette index where the palette errs by at most
    1/510, so an RGB encoding takes the gray one's bytes (and its palette's)."""
    camera, size = Camera.orbit(30, 20), (64, 64)
    gray, rgb = Renderer(demo, GRAY), Renderer(demo, RGB)
    assert (gray.voxel_precision, rgb.voxel_precision) == ("unorm8", "palette8")
    gray.render(camera, size)
    rgb.render(camera, size)
    axis = rgb.last_view.axis
    coloured, plain = rgb.encoding(axis), gray.encoding(axis)
    assert coloured.channels == 3 and coloured.voxels.shape == plain.voxels.shape
    assert coloured.nbytes == plain.nbytes + 256 * 3 * 4  # the same records, a palette more
    # faint voxels keep float32; a colour curve that changes by more than 1 in all keeps its
    # colour in every record; a change of transfer function resolves "auto" again
    assert Renderer(demo, RGB, min_voxel_opacity=0.005).voxel_precision == "float32"
    wild = TransferFunction(RGB.opacity_points, color=[(300, (1, 0, 0)), (600, (0, 1, 0)),
                                                       (900, (1, 0, 1))])
    assert wild.palette.max_error > 1 / 510
    assert Renderer(demo, wild).voxel_precision == "unorm8"
    # a change of exactly 1 in all still qualifies
    ramp = TransferFunction(RGB.opacity_points, color=[(300, (1, 0, 0)), (900, (0, 1, 0))])
    assert Renderer(demo, ramp).voxel_precision == "palette8"
    rgb.set_transfer_function(GRAY)
    assert rgb.voxel_precision == "unorm8"
    # resampled voxels have no palette indices
    assert Renderer(demo, RGB, slice_interpolation=2).voxel_precision == "unorm8"


def test_palette_precision_is_refused_where_voxels_are_resampled(demo):
    with pytest.raises(InputError, match="palette8.*unorm8"):
        Renderer(demo, RGB, voxel_precision="palette8", intermediate_scale=2)
    with pytest.raises(InputError, match="palette8.*unorm8"):
        golden.render(demo, RGB, Camera.orbit(30, 20), (32, 32), voxel_precision="palette8",
                      slice_interpolation=2)
    with pytest.raises(InputError, match="voxel_precision='palette16'.*palette8"):
        Renderer(demo, RGB, voxel_precision="palette16")


def test_palette_encoding_composites_at_any_precision(demo, runtime):
    """A palette8 encoding's records read as float32 values composite to the same image,
    bit for bit; an encoding without a palette cannot be composited as palette8."""
    from shearwarp_cl.composite import Compositor

    camera, size = Camera.orbit(30, 20), (64, 64)
    renderer = Renderer(demo, RGB, shading=None)
    image = renderer.render(camera, size)
    view = renderer.last_view
    palette = renderer.encoding(view.axis)
    assert palette.precision == "palette8"
    results = []
    for precision in ("palette8", "float32"):
        compositor = Compositor(runtime, palette, voxel_precision=precision)
        results.append(compositor.read_intermediate(compositor.composite(view,
                                                                         max_ray_opacity=0.95)))
    np.testing.assert_array_equal(results[0], results[1])
    assert image[..., 3].max() > 0.5
    unorm = Renderer(demo, RGB, shading=None, voxel_precision="unorm8").encoding(view.axis)
    with pytest.raises(InputError, match="palette8 encoding"):
        Compositor(runtime, unorm, voxel_precision="palette8")


def test_last_view_is_the_frames_full_factorization(demo):
    """A frame factors its parallel view as plain numbers; last_view is still the full
    factorization, the one factorize gives, and None before any frame."""
    from shearwarp_cl.factor import ViewFactorization

    renderer = Renderer(demo, preset("ct-bone"))
    assert renderer.last_view is None
    camera = Camera.orbit(30, 20)
    renderer.render(camera, (48, 40))
    view, size = renderer.factorize(camera, (48, 40))
    assert isinstance(renderer.last_view, ViewFactorization) and size == (48, 40)
    assert renderer.last_view is renderer.last_view  # made once
    for name in ("warp", "normal_to_eye", "view_direction", "matrix"):
        np.testing.assert_array_equal(getattr(renderer.last_view, name), getattr(view, name))
    assert renderer.last_view.intermediate_size == view.intermediate_size


def test_frames_of_other_sizes_in_turn_render_as_alone(demo):
    """One renderer's frames of intermediate images wider, then narrower and taller, then
    smaller still, and of another image size (its frame buffers kept, grown, bound anew)
    give each the image a fresh renderer gives it."""
    tf = preset("ct-bone")
    renderer = Renderer(demo, tf)
    frames = [(Camera.orbit(2, 2), (24, 20)), (Camera.orbit(30, 20), (48, 40)),
              (Camera.orbit(5, 40), (48, 40)), (Camera.orbit(2, 2), (48, 40)),
              (Camera.orbit(44, 10), (96, 64)), (Camera.orbit(30, 20), (48, 40))]
    for camera, size in frames:
        image = renderer.render(camera, size, dtype="uint8")
        np.testing.assert_array_equal(image, Renderer(demo, tf).render(camera, size, dtype="uint8"))
