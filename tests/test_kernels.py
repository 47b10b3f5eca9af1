"""The OpenCL kernels against the float64 golden implementation (shearwarp_cl.golden)."""

import numpy as np
import pytest

from conftest import data_file, intermediate_and_oracle
from shearwarp_cl import Camera, Renderer, Shading, TransferFunction, Volume, golden, load_volume, preset
from shearwarp_cl.factor import ViewFactorization
from shearwarp_cl.tables import correction_table
from shearwarp_cl.transfer import auto_transfer_function

TOLERANCE = 1e-3  # max abs difference per premultiplied channel, as the issue asks

RGB = TransferFunction([(-200, 0.0), (300, 0.3), (1000, 0.95)],
                       color=[(-200, (0.9, 0.6, 0.5)), (400, (1.0, 1.0, 0.9)), (1300, (0.5, 0.7, 1.0))])
GRAY = preset("ct-bone")
VIEWS = [(30, 20), (45, 0), (130, -60), (0, 90), (-100, 35)]


def assert_matches_golden(volume, tf, camera, size, shading, vmin, rmax, device=None, **renderer_args):
    renderer = Renderer(volume, tf, shading=shading, min_voxel_opacity=vmin, max_ray_opacity=rmax,
                        device=device, **renderer_args)
    image = renderer.render(camera, size)
    reference, ambiguous = golden.render(volume, tf, camera, size, shading=shading,
                                         min_voxel_opacity=vmin, max_ray_opacity=rmax,
                                         background=renderer_args.get("background", (0, 0, 0, 0)),
                                         return_ambiguous=True)
    assert image.shape == reference.shape == (size[1], size[0], 4)
    assert image.dtype == np.float32
    assert np.isfinite(image).all()
    difference = np.abs(image - reference)
    # At a pixel whose opacity lands within 1e-5 of max_ray_opacity float32 may stop one slice
    # apart from float64; those few pixels are left out (and counted, so it cannot hide much).
    assert ambiguous.mean() < 0.002
    assert difference[~ambiguous].max() <= TOLERANCE, (
        f"max difference {difference.max():.2e} at {np.unravel_index(difference.argmax(), difference.shape)}")
    assert reference[..., 3].max() > 0.2, "the scene should not be empty"
    return image, renderer


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
def test_demo_volume_matches_golden(demo, view, tf, shading):
    assert_matches_golden(demo, tf, Camera.orbit(*view), (96, 80), shading, 0.05, 0.95)


@pytest.mark.parametrize("vmin, rmax", [(0.0, 1.0), (0.0, 0.95), (0.2, 0.8), (0.5, 0.99), (0.01, 0.5)])
def test_thresholds_match_golden(demo, vmin, rmax):
    assert_matches_golden(demo, RGB, Camera.orbit(37, 28), (90, 90), Shading(), vmin, rmax)


@pytest.mark.parametrize("spacing", [(1.5, 0.8, 1.0), (0.5, 2.0, 1.0)])
@pytest.mark.parametrize("view", [(30, 20), (60, -40)])
def test_anisotropic_spacing_matches_golden(demo, spacing, view):
    volume = Volume(demo.data, spacing=spacing)
    assert_matches_golden(volume, GRAY, Camera.orbit(*view), (80, 96), Shading(), 0.05, 0.95)


def test_background_and_general_matrix_match_golden(demo):
    m = np.array([[1.1, 0.3, -0.2, 10.0], [0.1, -0.9, 0.4, 60.0], [0.5, 0.2, 1.3, 0.0], [0, 0, 0, 1.0]])
    assert_matches_golden(demo, RGB, Camera.from_matrix(m), (100, 90), Shading(two_sided=True),
                          0.05, 0.95, background=(0.2, 0.3, 0.4, 1.0))


@pytest.mark.parametrize("precision", ["float32", "float16", "unorm8", "palette8"])
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
def test_skips_change_speed_not_the_image(demo, tf, precision):
    """Bit for bit: the skips (lazy decoding, run unions, skip links) and the vector paths they
    route pixels through round exactly as the dense scalar walk does."""
    camera = Camera.orbit(30, 20)
    images = [Renderer(demo, tf, skip_runs=runs, skip_opaque=opaque, voxel_precision=precision)
              .render(camera, (96, 96)) for runs in (True, False) for opaque in (True, False)]
    for image in images[1:]:
        np.testing.assert_array_equal(image, images[0])


@pytest.mark.parametrize("view, zero", [((10, 0), (False, True)), ((60, 0), (True, False)),
                                        ((90, 0), (True, True)), ((0, 180), (True, True))])
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
def test_zero_fractions_change_speed_not_the_image(demo, monkeypatch, view, zero, tf):
    """Views along a volume axis and at elevation 0 take the kernel variant that drops the
    taps of weight zero (ZERO_FRAC_I / ZERO_FRAC_J): the same image, bit for bit, as the
    general kernel, and within the golden's tolerance."""
    camera = Camera.orbit(*view)
    image, renderer = assert_matches_golden(demo, tf, camera, (96, 80), Shading(), 0.05, 0.95)
    assert renderer.last_view.zero_fractions == zero
    for runs, opaque in ((True, True), (False, True), (True, False)):
        fast = Renderer(demo, tf, skip_runs=runs, skip_opaque=opaque).render(camera, (96, 80))
        with monkeypatch.context() as patched:
            patched.setattr(ViewFactorization, "zero_fractions",
                            property(lambda self: (False, False)))
            general = Renderer(demo, tf, skip_runs=runs, skip_opaque=opaque).render(camera,
                                                                                  (96, 80))
        np.testing.assert_array_equal(fast, general)
        if (runs, opaque) == (True, True):
            np.testing.assert_array_equal(fast, image)


@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
def test_prefetching_changes_speed_not_the_image(demo, monkeypatch, tf):
    """The CPU kernels prefetch the voxel records their decoding will read
    (PREFETCH_RECORDS): bit for bit the image of the kernel without, parallel and perspective."""
    import shearwarp_cl.composite as composite

    cameras = [Camera.orbit(30, 20), Camera.orbit(60, 0), Camera.orbit(20, 30, fov=30)]
    renderer = Renderer(demo, tf, shading=Shading())
    images = [renderer.render(camera, (96, 80)) for camera in cameras]
    defines = renderer._compositors[renderer.last_view.axis]._defines
    assert defines["PREFETCH_RECORDS"] == composite.PREFETCH_RECORDS_CPU > 0
    monkeypatch.setattr(composite, "PREFETCH_RECORDS_CPU", 0)
    plain = Renderer(demo, tf, shading=Shading())
    for camera, image in zip(cameras, images):
        np.testing.assert_array_equal(plain.render(camera, (96, 80)), image)
    assert "PREFETCH_RECORDS" not in plain._compositors[plain.last_view.axis]._defines


@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
def test_bit_walk_changes_speed_not_the_image(demo, monkeypatch, tf):
    """The CPU kernel walks a band row's pixels by bit masks of decoded voxels and opaque
    pixels (WALK_BITS): bit for bit the image of the walk over the runs' union and the skip
    links, in general views, views with a zero fraction, and translucent ones whose rays
    stay open (every pixel of a row composited)."""
    import shearwarp_cl.composite as composite

    cameras = [Camera.orbit(30, 20), Camera.orbit(60, 0), Camera.orbit(10, 0),
               Camera.orbit(-140, 35)]
    colors = [(-200, (0.9, 0.6, 0.5)), (400, (1.0, 1.0, 0.9)), (1300, (0.5, 0.7, 1.0))]
    translucent = TransferFunction([(-200, 0.0), (300, 0.01), (1000, 0.04)],
                                   color=colors if tf is RGB else None)
    renderers = [Renderer(demo, tf, shading=Shading()), Renderer(demo, translucent)]
    images = [[r.render(camera, (96, 80)) for camera in cameras] for r in renderers]
    assert "WALK_BITS" not in renderers[0]._compositors[renderers[0].last_view.axis]._defines
    monkeypatch.setattr(composite, "WALK_BITS_CPU", False)
    plains = [Renderer(demo, tf, shading=Shading()), Renderer(demo, translucent)]
    for plain, expected in zip(plains, images):
        for camera, image in zip(cameras, expected):
            np.testing.assert_array_equal(plain.render(camera, (96, 80)), image)
    assert plains[0]._compositors[plains[0].last_view.axis]._defines["WALK_BITS"] == 0


def compositing_with(monkeypatch, **overrides):
    """Build the compositing kernels of renderers made from now on with these -D options
    (another variant of one template, to compare with the default's images)."""
    import shearwarp_cl.device as device

    program = device.Runtime.program

    def overridden(self, name, options=(), **defines):
        if name == "composite_parallel.cl":
            defines.update(overrides)
        return program(self, name, options, **defines)

    monkeypatch.setattr(device.Runtime, "program", overridden)


@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
def test_hidden_slices_passed_over_change_speed_not_the_image(demo, monkeypatch, tf):
    """A band passes over a slice whose stored voxels feed only opaque pixels of its rows
    (SKIP_HIDDEN_SLICES, from the encoding's row extents): bit for bit the image of the
    kernel that decodes those slices' rows and finds nothing, in general views, views of one
    tap along i or j, and views whose bands see the volume's edges."""
    cameras = [Camera.orbit(30, 20), Camera.orbit(45, 0), Camera.orbit(0, 0),
               Camera.orbit(-140, 35), Camera.orbit(90, 60, zoom=1.6)]
    images = [Renderer(demo, tf, shading=Shading()).render(camera, (96, 80))
              for camera in cameras]
    compositing_with(monkeypatch, SKIP_HIDDEN_SLICES=0)
    for camera, image in zip(cameras, images):
        np.testing.assert_array_equal(
            Renderer(demo, tf, shading=Shading()).render(camera, (96, 80)), image)


def test_slices_placed_in_float_where_a_device_has_no_doubles(demo, monkeypatch):
    """A device without doubles places each slice in float (SLICES_IN_FLOAT, as the kernel
    does there): within float rounding of the double placement, which is the host's bit for
    bit. Views of large slice counts and shears in both directions, and zero fractions."""
    cameras = [Camera.orbit(30, 20), Camera.orbit(-140, 35), Camera.orbit(60, 0),
               Camera.orbit(0, 0)]
    images = [Renderer(demo, GRAY).render(camera, (96, 80)) for camera in cameras]
    compositing_with(monkeypatch, SLICES_IN_FLOAT=1)
    floats = [Renderer(demo, GRAY).render(camera, (96, 80)) for camera in cameras]
    for image, placed in zip(images, floats):
        np.testing.assert_allclose(placed, image, rtol=0, atol=2e-5)
    # along an axis every place is whole in float too
    np.testing.assert_array_equal(floats[-1], images[-1])


@pytest.mark.parametrize("view", [(0, 0), (25, 15), (-30, -20)])
@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
def test_runs_longer_than_a_byte_match_golden(view, shading):
    """Scanlines of 600 voxels along x, seen along z: translucent stored runs of 560 voxels
    and transparent runs up to 600, each split into byte runs by empty ones, and scanlines
    reached through the offsets kept every 16th scanline."""
    data = np.zeros((6, 40, 600), np.uint8)
    data[:, 3:37, 20:580] = 60
    data[:, 12:28, 100:400] = 250
    data[2:4, :, 290:310] = 0
    tf = TransferFunction([(0, 0.0), (60, 0.05), (250, 0.6)])
    _, renderer = assert_matches_golden(Volume(data), tf, Camera.orbit(*view), (200, 60),
                                        shading, 0.02, 0.95)
    assert renderer.factorize(Camera.orbit(*view), (200, 60))[0].axis == 2
    assert np.count_nonzero(renderer.encoding(2).run_lengths == 255) > 100


@pytest.mark.parametrize("fov", [0, 30], ids=["parallel", "perspective"])
@pytest.mark.parametrize("width", [30, 31, 32, 33, 63, 64, 95])
def test_opaque_bits_at_word_boundaries(width, fov):
    """The kernel keeps the opaque pixels of a row as 32-bit words: intermediate rows about one
    to three words wide, mostly opaque, skipping against not skipping, bit for bit."""
    rng = np.random.default_rng(width)
    data = rng.integers(0, 256, size=(12, 9, width)).astype(np.uint8)
    tf = TransferFunction([(0, 0.0), (100, 0.15), (255, 0.9)])
    camera = Camera.orbit(12, 6, fov=fov)
    renderers = [Renderer(Volume(data), tf, skip_opaque=opaque, max_ray_opacity=0.9)
                 for opaque in (True, False)]
    images = [r.render(camera, (width + 8, 24)) for r in renderers]
    np.testing.assert_array_equal(images[0], images[1])
    view, _ = renderers[0].factorize(camera, (width + 8, 24))
    assert view.axis == 2 and abs(view.intermediate_size[0] - width) <= (4 if fov == 0 else 12)
    alpha = images[0][..., 3]
    assert (alpha >= 0.89).sum() > 0.5 * (alpha > 0).sum()  # most rays end early


def test_one_renderers_frames_of_changing_bands_each_match_golden(demo):
    """Frames of one renderer one after another, their intermediate images of different heights
    (so different band counts), parallel and perspective: each frame must find the compositing
    kernel's band queue (kernels/composite_parallel.cl's BAND_QUEUE) empty, whatever the last
    frame launched."""
    renderer = Renderer(demo, GRAY, shading=Shading(), min_voxel_opacity=0.05,
                        max_ray_opacity=0.95)
    for (azimuth, elevation, fov), size in [((30, 20, 0), (64, 96)), ((35, 25, 0), (48, 40)),
                                            ((40, 10, 30), (64, 64)), ((33, 22, 0), (80, 120)),
                                            ((38, 18, 0), (40, 32))]:
        camera = Camera.orbit(azimuth, elevation, fov=fov)
        image = renderer.render(camera, size)
        reference, ambiguous = golden.render(demo, GRAY, camera, size, shading=Shading(),
                                             min_voxel_opacity=0.05, max_ray_opacity=0.95,
                                             return_ambiguous=True)
        assert reference[..., 3].max() > 0.2
        assert ambiguous.mean() < 0.002
        difference = np.abs(image - reference)[~ambiguous].max()
        assert difference <= TOLERANCE, f"frame at {azimuth, elevation, fov}, {size}: {difference:.2e}"


def test_intermediate_image_matches_golden_compositing(demo, runtime):
    """The compositing kernel alone, before the warp, against dense float64 compositing."""
    renderer = Renderer(demo, RGB, shading=None, min_voxel_opacity=0.05, max_ray_opacity=0.95,
                        voxel_precision="float32")
    view, _ = renderer.factorize(Camera.orbit(20, -35), (64, 64))
    # the oracle's compositing of the same voxels; no termination ambiguity at this threshold
    got, acc, ambiguous = intermediate_and_oracle(runtime, renderer, view, golden.composite_slices)
    assert not ambiguous.any()
    assert np.abs(got - acc).max() <= 1e-4


@pytest.mark.parametrize("skips", [(True, True), (False, False)], ids=["skips", "dense"])
@pytest.mark.parametrize("classification", ["rle", "octree"])
def test_row_extents_hold_every_composited_pixel(demo, runtime, skips, classification):
    """The compositing kernel's row extents (EXTENT_ROWS rows an entry), parallel and
    perspective: every nonzero pixel of the intermediate image lies within its rows' [lo, hi);
    and they are tight enough to matter (some block's stretch narrower than the image)."""
    import pyopencl as cl

    renderer = Renderer(demo, GRAY, shading=Shading(), skip_runs=skips[0], skip_opaque=skips[1],
                        classification=classification)
    narrower = 0
    views = [(30, 20, 0), (45, 0, 0), (130, -60, 0), (0, 90, 0)]
    if classification == "rle":  # the octree source renders parallel views only
        views += [(30, 20, 35), (200, -40, 60)]
    for azimuth, elevation, fov in views:
        view, _ = renderer.factorize(Camera.orbit(azimuth, elevation, fov=fov), (96, 96))
        compositor = renderer._compositor(view.axis)
        result = compositor.composite(view, max_ray_opacity=0.95)
        image = compositor.read_intermediate(result)
        rows = result.extent_rows
        assert rows == compositor.extent_rows and compositor.rows % rows == 0
        height, width = image.shape[:2]
        extents = np.empty((-(-height // rows), 2), np.int32)
        cl.enqueue_copy(runtime.queue, extents, result.extents)
        ys, xs = np.nonzero(np.any(image != 0, axis=-1))
        assert ys.size > 0
        lo, hi = extents[ys // rows, 0], extents[ys // rows, 1]
        assert np.all((lo <= xs) & (xs < hi)), \
            f"a composited pixel outside its extent at {azimuth, elevation, fov}"
        assert np.all((extents >= 0) & (extents <= width))
        narrower += int(np.any((extents[:, 1] - extents[:, 0]) < width - 2))
    assert narrower > 0


def test_correction_table_is_exact_and_monotone():
    for p in (1.0, 1.2, np.sqrt(3)):
        ratio = correction_table(p).astype(np.float64)
        alpha = np.linspace(0, 1, ratio.size)
        corrected = alpha * ratio
        assert corrected[0] == 0 and corrected[-1] == pytest.approx(1.0)
        assert np.all(np.diff(corrected) > 0)
        fine = np.linspace(0, 1, 100001)
        interpolated = fine * np.interp(fine, alpha, ratio)
        # float32 storage and linear interpolation over 1024 intervals: a few 1e-5 at most,
        # far inside the 1e-3 image tolerance
        assert np.abs(interpolated - (1 - (1 - fine) ** p)).max() < 5e-5


REAL = [
    ("ct_head.nrrd", "ct-bone", (30, 20), Shading()),
    ("ct_head.nrrd", "ct-skin", (45, 0), None),
    ("mri_head_colin27.nii.gz", "mri-skin-color", (30, 20), Shading()),
    ("mri_head_colin27.nii.gz", "mri-brain-gray", (45, 0), None),
    ("ct_stent.nrrd", "auto", (60, 10), Shading()),
    ("hydrogen.nrrd", "auto", (45, 45), Shading()),
    ("neghip.nrrd", "auto", (-30, 60), None),
]


@pytest.mark.parametrize("name, tf_name, view, shading", REAL, ids=[f"{r[0]}-{r[1]}" for r in REAL])
def test_real_volumes_match_golden(name, tf_name, view, shading):
    volume = load_volume(data_file(name))
    tf = auto_transfer_function(volume.data) if tf_name == "auto" else preset(tf_name)
    assert_matches_golden(volume, tf, Camera.orbit(*view), (160, 128), shading, 0.05, 0.95)


@pytest.mark.parametrize("precision", ["float16", "unorm8", "palette8"])
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
def test_voxel_precisions_match_golden(demo, precision, tf):
    camera, size = Camera.orbit(30, 20), (80, 80)
    renderer = Renderer(demo, tf, voxel_precision=precision)
    image = renderer.render(camera, size)
    reference, ambiguous = golden.render(demo, tf, camera, size, voxel_precision=precision,
                                         return_ambiguous=True)
    assert np.abs(image - reference)[~ambiguous].max() <= TOLERANCE


@pytest.mark.parametrize("slices, scale", [(2, 1), (4, 1), (1, 2), (2, 2)])
@pytest.mark.parametrize("view", [(45, 0), (30, 40)])
def test_resampled_encodings_match_golden(demo, slices, scale, view):
    camera, size = Camera.orbit(*view), (80, 72)
    renderer = Renderer(demo, RGB, slice_interpolation=slices, intermediate_scale=scale)
    image = renderer.render(camera, size)
    reference, ambiguous = golden.render(demo, RGB, camera, size, slice_interpolation=slices,
                                         intermediate_scale=scale, return_ambiguous=True)
    assert np.abs(image - reference)[~ambiguous].max() <= TOLERANCE
    assert f"resample_{renderer.timings['axis']}" in renderer.preprocessing


@pytest.mark.parametrize("precision", ["auto", "palette8"])
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
def test_gpu_shaped_kernels_give_the_cpu_image(demo, monkeypatch, tf, precision):
    """The kernels as a GPU gets them (one pixel at a time, one scanline a work-item, the
    driver's work-groups, no band queue), run here on PoCL: the CPU image bit for bit, in every
    variant of the compositing kernel (zero fractions along none, one or both axes)."""
    import shearwarp_cl.device as device

    views = [(30, 20), (60, 0), (10, 0), (0, 0)]
    expected = [Renderer(demo, tf, voxel_precision=precision).render(Camera.orbit(*v), (96, 80))
                for v in views]
    monkeypatch.setattr(device, "_RUNTIMES", {})  # a runtime of its own, restored afterwards
    monkeypatch.setattr(device.Runtime, "is_cpu", property(lambda self: False))
    renderer = Renderer(demo, tf, voxel_precision=precision)
    for view, cpu_image in zip(views, expected):
        image = renderer.render(Camera.orbit(*view), (96, 80))
        compositor = renderer._compositors[renderer.last_view.axis]
        assert (compositor.pixel_group, compositor.rows) == (1, 1)
        np.testing.assert_array_equal(image, cpu_image)
