"""Perspective shear-warp: the -D PERSPECTIVE kernels against the float64 oracle, the skips off
against on, early termination that fires, and the numerical extremes of issue 7 (a tiny and a
huge field of view, an eye just outside the box, the principal-axis switch, a huge distance,
never a NaN or an Inf)."""

import math

import numpy as np
import pytest

from conftest import data_file, intermediate_and_oracle
from shearwarp_cl import Camera, Renderer, Shading, TransferFunction, Volume, golden, load_volume, preset
from shearwarp_cl.composite import Compositor
from shearwarp_cl.errors import InputError
from shearwarp_cl.factor import MINIFY_BELOW, factorize_view
from shearwarp_cl.golden.shearwarp import warp_image
from shearwarp_cl.tables import PATH_ALPHA_SIZE, PATH_Q_MAX, PATH_Q_STEP, path_correction_table
from shearwarp_cl.warp import Warper, inverse_warp

TOLERANCE = 1e-3  # max abs difference per premultiplied channel, as the issue asks

RGB = TransferFunction([(-200, 0.0), (300, 0.3), (1000, 0.95)],
                       color=[(-200, (0.9, 0.6, 0.5)), (400, (1.0, 1.0, 0.9)), (1300, (0.5, 0.7, 1.0))])
GRAY = preset("ct-bone")
BRIGHTEST = Shading().ambient + Shading().diffuse + Shading().specular  # one light, intensity 1


@pytest.fixture(scope="module")
def small():
    from shearwarp_cl import demo_volume

    return demo_volume(32)


def assert_matches_golden(volume, tf, camera, size, shading=Shading(), vmin=0.05, rmax=0.95,
                          **renderer_args):
    renderer = Renderer(volume, tf, shading=shading, min_voxel_opacity=vmin, max_ray_opacity=rmax,
                        **renderer_args)
    image = renderer.render(camera, size)
    factorization = {k: renderer_args[k] for k in ("perspective_filter", "perspective_unit_depth")
                     if k in renderer_args}
    reference, ambiguous = golden.render(volume, tf, camera, size, shading=shading,
                                         min_voxel_opacity=vmin, max_ray_opacity=rmax,
                                         background=renderer_args.get("background", (0, 0, 0, 0)),
                                         return_ambiguous=True, **factorization)
    assert renderer.last_view.perspective
    assert image.shape == reference.shape == (size[1], size[0], 4)
    assert np.isfinite(image).all()
    assert ambiguous.mean() < 0.002
    difference = np.abs(image - reference)
    assert difference[~ambiguous].max() <= TOLERANCE, (
        f"max difference {difference.max():.2e} at {np.unravel_index(difference.argmax(), difference.shape)}")
    assert reference[..., 3].max() > 0.2, "the scene should not be empty"
    return image, renderer


@pytest.mark.parametrize("view, fov", [((30, 20), 40), ((45, 0), 60), ((130, -60), 20),
                                       ((0, 90), 40), ((-100, 35), 90)])
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
def test_kernels_match_golden(demo, view, fov, tf):
    assert_matches_golden(demo, tf, Camera.orbit(*view, fov=fov), (96, 80))


@pytest.mark.parametrize("shading", [None, Shading(two_sided=True)], ids=["unshaded", "two-sided"])
def test_shading_and_background_match_golden(small, shading):
    assert_matches_golden(small, RGB, Camera.orbit(37, 28, fov=50), (72, 64), shading=shading,
                          background=(0.2, 0.3, 0.4, 1.0))


@pytest.mark.parametrize("vmin, rmax", [(0.0, 1.0), (0.2, 0.8), (0.01, 0.5)])
def test_thresholds_match_golden(small, vmin, rmax):
    assert_matches_golden(small, RGB, Camera.orbit(37, 28, fov=40), (64, 64), vmin=vmin, rmax=rmax)


@pytest.mark.parametrize("spacing", [(1.5, 0.8, 1.0), (0.5, 2.0, 1.0)])
def test_anisotropic_spacing_matches_golden(small, spacing):
    volume = Volume(small.data, spacing=spacing)
    assert_matches_golden(volume, GRAY, Camera.orbit(60, -40, fov=45), (64, 72))


def test_look_at_and_roll_match_golden(small):
    camera = Camera.look_at((40.0, -25.0, -60.0), (2.0, 1.0, 0.0), (0.3, -1.0, 0.0), fov=35)
    assert_matches_golden(small, RGB, camera, (70, 60))
    assert_matches_golden(small, GRAY, Camera.orbit(20, 10, roll=33, fov=40, zoom=1.6), (64, 64))


def views_of_every_reach(volume):
    """Cameras whose slices take each resampler: bilinear only (every slice scale at or above
    MINIFY_BELOW) and both (the farthest slices minified by the footprint tent, reach >= 2;
    with the nearest slices enlarged, UNIT_SLICE_DEPTH, that takes a wide field of view)."""
    cameras = {"bilinear": Camera.orbit(30, 20, fov=40), "tent": Camera.orbit(10, 5, fov=150)}
    for name, camera in cameras.items():
        view = factorize_view(camera.matrix(volume.shape, volume.spacing, (64, 64)),
                              volume.shape, volume.spacing)
        assert view.slice_scale(view.k_near) >= 1.0  # the nearest slices enlarged (UNIT_SLICE_DEPTH)
        assert (view.min_slice_scale >= MINIFY_BELOW) == (name == "bilinear"), (name, view.min_slice_scale)
        assert view.max_reach == 1.0 or view.max_reach >= 2.0
    return cameras


@pytest.mark.parametrize("which", ["bilinear", "tent"])
def test_every_resampler_matches_golden(small, which):
    camera = views_of_every_reach(small)[which]
    assert_matches_golden(small, RGB, camera, (64, 64))


@pytest.mark.parametrize("which", ["bilinear", "tent"])
def test_a_volume_opaque_up_to_its_faces_matches_golden(which):
    """Stored voxels on every face of the box: the pixels within reach of a slice's edge
    (beyond its outermost voxels) must weigh only the zeros past them."""
    rng = np.random.default_rng(12)
    data = rng.uniform(200, 1200, (18, 22, 26)).astype(np.float32)
    volume = Volume(data, spacing=(1.2, 1.0, 0.9))
    camera = views_of_every_reach(volume)[which]
    assert_matches_golden(volume, RGB, camera, (64, 64), shading=None, rmax=1.0)


@pytest.mark.parametrize("precision", ["float32", "unorm8", "palette8"])
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
@pytest.mark.parametrize("which", ["bilinear", "tent"])
def test_skips_change_speed_not_the_image(small, tf, precision, which):
    """Bit for bit: skip runs (the union of the tap rows' runs), skip links and lazy decoding,
    and the four-pixel path they route pixels through, round exactly as the dense walk does."""
    camera = views_of_every_reach(small)[which]
    images = [Renderer(small, tf, skip_runs=runs, skip_opaque=opaque, voxel_precision=precision)
              .render(camera, (72, 64)) for runs in (True, False) for opaque in (True, False)]
    assert images[0][..., 3].max() > 0.9  # opaque enough for the skip links to matter
    for image in images[1:]:
        np.testing.assert_array_equal(image, images[0])


def test_early_termination_fires(small, runtime):
    """The pitfall of Virvo's perspective path: a threshold on the wrong scale never fires.
    After a frame, exactly the intermediate pixels at or above max_ray_opacity carry a skip
    link, and there are many."""
    renderer = Renderer(small, GRAY, max_ray_opacity=0.9)
    view, _ = renderer.factorize(Camera.orbit(30, 20, fov=40), (64, 64))
    compositor = Compositor(runtime, renderer.encoding(view.axis), tables=renderer._compositor(view.axis).tables)
    result = compositor.composite(view, max_ray_opacity=0.9)
    image = compositor.read_intermediate(result)
    width, height = view.intermediate_size
    links = np.empty((height, width + 1), np.int32)
    import pyopencl as cl

    cl.enqueue_copy(runtime.queue, links, compositor._buffers["skip"], wait_for=[result.event])
    opaque = image[..., -1] >= 0.9
    assert opaque.sum() > 50
    np.testing.assert_array_equal(links[:, :width] != 0, opaque)
    assert np.all(links[:, width] == 0)


def test_intermediate_image_matches_golden_compositing(small, runtime):
    renderer = Renderer(small, RGB, shading=None, voxel_precision="float32")
    view, _ = renderer.factorize(Camera.orbit(20, -35, fov=55), (64, 64))
    got, acc, ambiguous = intermediate_and_oracle(runtime, renderer, view,
                                                  golden.composite_slices_perspective)
    assert not ambiguous.any()
    assert np.abs(got - acc).max() <= 1e-4


def test_path_correction_table_errs_below_1e4():
    table = path_correction_table().astype(np.float64)
    assert table.shape[1] == PATH_ALPHA_SIZE + 1
    assert 1.0 + PATH_Q_STEP * (table.shape[0] - 1) >= PATH_Q_MAX
    rng = np.random.default_rng(2)
    alpha = np.concatenate([rng.uniform(0, 1, 200000), 1 - rng.uniform(0, 1e-3, 20000), [0.0, 1.0]])
    q = rng.uniform(1, PATH_Q_MAX, alpha.size)
    # the kernel's lookup (resample_perspective.h), in float64
    t = alpha * PATH_ALPHA_SIZE
    entry = np.minimum(t.astype(int), PATH_ALPHA_SIZE - 1)
    fa = t - entry
    r = (q - 1) / PATH_Q_STEP
    row = np.minimum(r.astype(int), table.shape[0] - 2)
    fq = r - row

    def at(rr):
        return table[rr, entry] + fa * (table[rr, entry + 1] - table[rr, entry])

    ratio = at(row) + fq * (at(row + 1) - at(row))
    exact = 1 - (1 - alpha) ** np.sqrt(q)
    assert np.abs(alpha * ratio - exact).max() < 1e-4


def test_projective_warp_matches_golden(runtime):
    """The warp kernel alone, -D PERSPECTIVE, against the oracle's warp of the same image."""
    from shearwarp_cl.composite import CompositeResult

    rng = np.random.default_rng(4)
    h, w = 40, 52
    intermediate = rng.uniform(0, 1, (h, w, 2)).astype(np.float32)
    intermediate[..., 0] *= intermediate[..., 1]
    homography = np.array([[3.1, 0.4, 5.0], [-0.3, 2.7, 8.0], [0.004, -0.003, 1.0]])
    size = (150, 120)
    padded = np.zeros((h + 2, w + 2, 2), np.float32)
    padded[1:-1, 1:-1] = intermediate
    import pyopencl as cl

    buffer = cl.Buffer(runtime.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                       hostbuf=padded)
    warper = Warper(runtime, 1, perspective=True)
    result = CompositeResult(image=buffer, size=(w, h), channels=1, event=None)
    image, _ = warper.warp(result, homography, size, np.zeros(4, np.float32))
    expected = warp_image(intermediate.astype(np.float64), homography, size)
    np.testing.assert_allclose(image[..., 0], expected[..., 0], atol=2e-4)
    np.testing.assert_allclose(image[..., 3], expected[..., 1], atol=2e-4)
    assert image[..., 3].max() > 0.5 and (image[..., 3] == 0).mean() > 0.1
    np.testing.assert_allclose(inverse_warp(homography) / inverse_warp(homography)[2, 2],
                               np.linalg.inv(homography) / np.linalg.inv(homography)[2, 2])


# ---- the extremes ------------------------------------------------------------------------


def test_tiny_fov_renders_the_parallel_image(demo):
    """Without early termination (which may stop a ray one slice apart wherever its opacity
    lands within the views' tiny difference of the threshold)."""
    size = (96, 80)
    for fov in (1e-3, 1e-6):  # the second: the eye some 1e8 bounding radii away
        renderer = Renderer(demo, RGB, max_ray_opacity=1.0)
        perspective = renderer.render(Camera.orbit(30, 20, fov=fov), size)
        assert renderer.last_view.perspective
        parallel = Renderer(demo, RGB, max_ray_opacity=1.0).render(Camera.orbit(30, 20), size)
        assert np.isfinite(perspective).all()
        assert np.abs(perspective - parallel).max() <= 1e-3


def test_huge_distance_with_a_long_lens_is_the_parallel_image(demo):
    """An eye 1e6 bounding radii away with a lens that keeps the volume's size."""
    size = (80, 80)
    radius = 0.5 * float(np.linalg.norm(np.array(demo.shape) * np.array(demo.spacing)))
    camera = Camera.orbit(-40, 30, fov=1e-4, distance=1e6 * radius / math.sin(math.radians(5e-5)) / 1e6)
    perspective = Renderer(demo, GRAY, max_ray_opacity=1.0).render(camera, size)
    parallel = Renderer(demo, GRAY, max_ray_opacity=1.0).render(Camera.orbit(-40, 30), size)
    assert np.isfinite(perspective).all()
    assert np.abs(perspective - parallel).max() <= 1e-3


def test_fov_120_matches_golden(small):
    image, renderer = assert_matches_golden(small, RGB, Camera.orbit(0, 10, fov=120), (64, 64))
    view = renderer.last_view
    assert view.min_slice_scale / view.slice_scale(view.k_near) < 0.5  # the far slices shrink
    # at half the near slices' scale; with the nearest 1:1 the farthest take the tent
    image, renderer = assert_matches_golden(small, RGB, Camera.orbit(0, 10, fov=120), (64, 64),
                                            perspective_unit_depth=0.0)
    assert renderer.last_view.min_slice_scale < 0.5 and renderer.last_view.max_reach >= 2.0


def test_fov_120_diagonal_is_refused_with_the_distance_that_works(small):
    with pytest.raises(InputError, match=r"at least ([0-9.]+) mm") as info:
        Renderer(small, RGB).render(Camera.orbit(45, 35, fov=120), (64, 64))
    need = float(info.value.args[0].split("at least ")[1].split(" mm")[0])
    image = Renderer(small, RGB).render(Camera.orbit(45, 35, fov=120, distance=need * 1.0001), (64, 64))
    assert np.isfinite(image).all() and image[..., 3].max() > 0.2


def test_eye_just_outside_the_box(small):
    """An eye a hair outside the box face is too close for any slice axis: refused with the
    distance that works; there, just past it, the frame matches the oracle."""
    half_depth = (small.shape[0] - 1) / 2 * small.spacing[0]
    with pytest.raises(InputError, match="too close"):
        Renderer(small, GRAY).render(Camera.orbit(0, 0, fov=60, distance=half_depth + 1e-3), (64, 64))
    try:
        Renderer(small, GRAY).render(Camera.orbit(0, 0, fov=60, distance=half_depth + 1e-3), (64, 64))
    except InputError as exc:
        need = float(str(exc).split("at least ")[1].split(" mm")[0])
    camera = Camera.orbit(0, 0, fov=60, distance=need * 1.0001)
    view = factorize_view(camera.matrix(small.shape, small.spacing, (64, 64)), small.shape, small.spacing)
    assert abs(view.k_near - view.eye[2]) < small.shape[2]  # close: the nearest slice is within a box width
    assert_matches_golden(small, GRAY, camera, (64, 64))


def switch_camera(volume, offset_deg, fov=40.0):
    """An orbit camera whose central ray is as parallel to x as to z (elevation 0), turned by
    ``offset_deg``: the principal axis switches there."""
    dz, _, dx = volume.spacing
    base = math.degrees(math.atan2(dx, dz))  # the index-space ray (sin a / dx, 0, cos a / dz)
    return Camera.orbit(base + offset_deg, 0.0, fov=fov)


def test_on_and_just_off_the_axis_switch(small):
    volume = Volume(small.data, spacing=(1.3, 1.0, 1.1))
    size = (72, 64)
    images, axes = [], []
    for offset in (-1e-7, 0.0, 1e-7):
        camera = switch_camera(volume, offset)
        image, renderer = assert_matches_golden(volume, RGB, camera, size)
        images.append(image)
        axes.append(renderer.last_view.axis)
    assert set(axes) == {0, 2}
    # the two factorizations on either side give the same picture, up to shear-warp's own
    # resampling difference between two slice axes
    assert np.abs(images[0] - images[2]).mean() < 0.02


def test_no_nan_or_inf_over_random_perspective_views(small):
    rng = np.random.default_rng(9)
    renderer = Renderer(small, RGB, min_voxel_opacity=0.0, max_ray_opacity=1.0)
    rendered = 0
    for _ in range(25):
        az, el, roll = rng.uniform([-180, -90, -180], [180, 90, 180])
        fov = float(rng.choice([1e-6, 1.0, 30.0, 90.0, 150.0, 179.0]))
        camera = Camera.orbit(az, el, roll, zoom=float(rng.uniform(0.3, 3)), fov=fov)
        try:
            image = renderer.render(camera, (40, 36))
        except InputError:
            continue
        rendered += 1
        assert np.isfinite(image).all() and image.min() >= 0 and image[..., 3].max() <= 1.0 + 1e-6
        # premultiplied colour: at most the opacity times the brightest shading (ambient +
        # diffuse + specular, unclamped: a highlight may pass 1) of the brightest colour
        assert (image[..., :3] <= BRIGHTEST * image[..., 3:] + 1e-5).all()
    assert rendered >= 15


def test_perspective_refuses_the_parallel_only_knobs(small):
    with pytest.raises(InputError, match="parallel views"):
        Renderer(small, RGB, intermediate_scale=2).render(Camera.orbit(30, 20, fov=40), (32, 32))


def test_parallel_and_perspective_frames_alternate_in_one_renderer(small):
    """One renderer, one frame-record pair and one compositor per axis for both projections."""
    renderer = Renderer(small, RGB)
    cameras = [Camera.orbit(30, 20), Camera.orbit(30, 20, fov=40)]
    first = [renderer.render(c, (48, 48)).copy() for c in cameras]
    again = [renderer.render(c, (48, 48)).copy() for c in cameras[::-1]][::-1]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)


def test_ct_head_at_fov_40_matches_golden():
    volume = load_volume(data_file("ct_head.nrrd"))
    sub = Volume(volume.data[::2, ::2, ::2], spacing=tuple(2 * s for s in volume.spacing))
    assert_matches_golden(sub, GRAY, Camera.orbit(30, 20, fov=40), (96, 96))


# --- the perspective knobs: resampling filter and the depth of the unit-scale slice ---------

@pytest.mark.parametrize("perspective_filter, unit_depth",
                         [("bilinear", 0.0), ("tent", 0.0), ("tent", 0.25), ("auto", 1.0)])
def test_perspective_knobs_match_golden(small, perspective_filter, unit_depth):
    """Each filter and unit-slice depth, in the kernel as in the oracle; and each changes the
    frame (fov 120 with the nearest slice 1:1: the far slices shrink below 0.5, where auto
    switches to the tent; with the far slice 1:1 every slice is enlarged)."""
    camera = Camera.orbit(0, 10, fov=120)
    image, renderer = assert_matches_golden(small, RGB, camera, (64, 64),
                                            perspective_filter=perspective_filter,
                                            perspective_unit_depth=unit_depth)
    view = renderer.last_view
    assert view.minify_below == {"auto": MINIFY_BELOW, "bilinear": 0.0, "tent": 1.0}[perspective_filter]
    assert view.k_unit == pytest.approx(view.k_near + unit_depth * (view.slice_order[-1] - view.k_near))
    default = Renderer(small, RGB).render(camera, (64, 64))
    assert np.abs(image - default).max() > 1e-3


def test_auto_filter_is_bilinear_where_no_slice_shrinks_below_half(small):
    """Bit for bit: a view whose slices all keep scale >= MINIFY_BELOW renders the same with
    "auto" and "bilinear"; "tent" averages the shrunk slices' footprints and differs. With the
    nearest slice 1:1 at fov 120 the far slices shrink below 0.5: there "auto" is "bilinear" on
    the near slices and "tent" on the far ones, neither of the two."""
    camera = Camera.orbit(30, 20, fov=40)
    images = {f: Renderer(small, RGB, perspective_filter=f).render(camera, (64, 64))
              for f in ("auto", "bilinear", "tent")}
    view = Renderer(small, RGB).factorize(camera, (64, 64))[0]
    assert MINIFY_BELOW <= view.min_slice_scale < 1.0
    np.testing.assert_array_equal(images["auto"], images["bilinear"])
    assert np.abs(images["tent"] - images["auto"]).max() > 1e-3
    wide = Camera.orbit(0, 10, fov=120)
    images = {f: Renderer(small, RGB, perspective_filter=f, perspective_unit_depth=0.0)
              .render(wide, (64, 64)) for f in ("auto", "bilinear", "tent")}
    assert np.abs(images["auto"] - images["bilinear"]).max() > 1e-3
    assert np.abs(images["auto"] - images["tent"]).max() > 1e-3


def test_perspective_knobs_leave_parallel_frames_alone(small):
    """A parallel view has no slice scales: the knobs change nothing, bit for bit."""
    camera = Camera.orbit(30, 20)
    default = Renderer(small, RGB).render(camera, (64, 64))
    for knobs in ({"perspective_filter": "tent"}, {"perspective_unit_depth": 1.0}):
        np.testing.assert_array_equal(Renderer(small, RGB, **knobs).render(camera, (64, 64)), default)


def test_perspective_knobs_are_validated(small):
    with pytest.raises(InputError, match="perspective_filter='box' must be one of 'auto', "
                                         "'bilinear', 'tent'"):
        Renderer(small, RGB, perspective_filter="box")
    for bad in (-0.5, 1.01, float("nan"), "half"):
        with pytest.raises(InputError, match=r"perspective_unit_depth=.* must be a number in \[0, 1\]"):
            Renderer(small, RGB, perspective_unit_depth=bad)
    with pytest.raises(InputError, match="perspective_filter='tent' only apply to method='shear-warp'"):
        Renderer(small, RGB, method="raycast", perspective_filter="tent")
    with pytest.raises(InputError, match="perspective_unit_depth=0.5 only apply to method='shear-warp'"):
        Renderer(small, RGB, method="raycast", perspective_unit_depth=0.5)
