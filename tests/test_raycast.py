"""The ray-casting kernel against its float64 golden, and against the shear-warp renderer."""

import math

import numpy as np
import pytest

from conftest import data_file
from shearwarp_cl import (Camera, InputError, Light, Renderer, Shading, TransferFunction, Volume,
                          demo_volume, load_volume, preset)
from shearwarp_cl.factor import factorize_view
from shearwarp_cl.metrics import image_error, worst_case_views
from shearwarp_cl.golden import raycast_golden
from shearwarp_cl.raycast import RayCaster
from shearwarp_cl.transfer import auto_transfer_function

TOLERANCE = 1e-3  # max abs difference per premultiplied channel

GRAY = preset("ct-bone")
RGB = TransferFunction([(-200, 0.0), (300, 0.3), (1000, 0.95)],
                       color=[(-200, (0.9, 0.6, 0.5)), (400, (1.0, 1.0, 0.9)), (1300, (0.5, 0.7, 1.0))])
SIZE = (48, 40)


@pytest.fixture(scope="module")
def small():
    return demo_volume(40)


def assert_matches_golden(runtime, volume, tf, camera, size=SIZE, shading=Shading(), step=0.5,
                          classification="pre", early_termination=True, vmin=0.05, rmax=0.95,
                          background=(0.0, 0.0, 0.0, 0.0), **options):
    caster = RayCaster(runtime, volume, tf, shading, vmin, rmax, step=step,
                       classification=classification, early_termination=early_termination,
                       **options)
    matrix = camera.matrix(volume.shape, volume.spacing, size) if isinstance(camera, Camera) else camera
    image = caster.render(matrix, size, background)
    reference, ambiguous = raycast_golden(
        volume, tf, camera, size, shading=shading, min_voxel_opacity=vmin, max_ray_opacity=rmax,
        step=step, classification=classification, early_termination=early_termination,
        background=background, return_ambiguous=True)
    assert image.shape == reference.shape == (size[1], size[0], 4)
    assert image.dtype == np.float32 and np.isfinite(image).all()
    assert caster.timings["raycast_ms"] > 0
    # Where a ray ends within 1e-5 of max_ray_opacity, float32 may stop one sample apart from
    # float64; those pixels are left out, and counted so that they cannot hide much.
    assert ambiguous.mean() < 0.005
    difference = np.abs(image - reference)
    worst = difference[~ambiguous].max()
    assert worst <= TOLERANCE, (
        f"max difference {worst:.2e} at {np.unravel_index(difference.argmax(), difference.shape)}")
    assert reference[..., 3].max() > 0.2, "the scene should not be empty"
    return image, reference


@pytest.mark.parametrize("step, view", [(0.5, (30, 20)), (0.3, (130, -60))], ids=["step0.5", "step0.3"])
@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
@pytest.mark.parametrize("classification", ["pre", "post"])
def test_demo_volume_matches_golden(runtime, small, classification, tf, shading, step, view):
    assert_matches_golden(runtime, small, tf, Camera.orbit(*view), shading=shading, step=step,
                          classification=classification)


@pytest.mark.parametrize("classification", ["pre", "post"])
@pytest.mark.parametrize("view", worst_case_views(), ids=lambda v: f"{v[0]:g}-{v[1]:.4g}")
def test_principal_and_oblique_views_match_golden(runtime, small, classification, view):
    """Axis-aligned rays (direction components exactly or nearly zero) and the 45° views."""
    assert_matches_golden(runtime, small, RGB, Camera.orbit(*view), shading=Shading(),
                          classification=classification)


@pytest.mark.parametrize("classification", ["pre", "post"])
@pytest.mark.parametrize("early, vmin, rmax", [(False, 0.05, 0.95), (True, 0.0, 0.5),
                                               (True, 0.2, 0.99), (False, 0.0, 1.0)])
def test_thresholds_and_termination_match_golden(runtime, small, classification, early, vmin, rmax):
    assert_matches_golden(runtime, small, RGB, Camera.orbit(37, 28), classification=classification,
                          early_termination=early, vmin=vmin, rmax=rmax)


def test_pure_integral_is_what_termination_cuts_short(runtime, small):
    """Without early termination rays run on, so they end at least as opaque."""
    camera = Camera.orbit(30, 20)
    cut, _ = assert_matches_golden(runtime, small, GRAY, camera, early_termination=True, rmax=0.5)
    full, _ = assert_matches_golden(runtime, small, GRAY, camera, early_termination=False, rmax=0.5)
    assert np.all(full[..., 3] >= cut[..., 3] - 1e-6)
    assert full[..., 3].max() > 0.9 and cut[..., 3].max() < 0.9


@pytest.mark.parametrize("classification", ["pre", "post"])
@pytest.mark.parametrize("spacing, view", [((1.5, 0.8, 1.0), (30, 20)), ((0.5, 2.0, 1.0), (60, -40))])
def test_anisotropic_spacing_matches_golden(runtime, small, classification, spacing, view):
    volume = Volume(small.data, spacing=spacing)
    assert_matches_golden(runtime, volume, GRAY, Camera.orbit(*view), size=(40, 48),
                          classification=classification)


@pytest.mark.parametrize("classification", ["pre", "post"])
def test_general_matrix_background_and_lights_match_golden(runtime, small, classification):
    m = np.array([[0.9, 0.25, -0.15, 8.0], [0.1, -0.75, 0.35, 50.0], [0.4, 0.2, 1.1, 0.0],
                  [0, 0, 0, 1.0]])
    shading = Shading(two_sided=True, shininess=7.5,
                      lights=(Light(), Light((0.6, 0.2, -0.5), 0.5), Light((0.0, 0.0, 1.0), 0.3)))
    assert_matches_golden(runtime, small, RGB, Camera.from_matrix(m), size=(60, 50),
                          shading=shading, classification=classification,
                          background=(0.2, 0.3, 0.4, 0.6))


@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
@pytest.mark.parametrize("classification", ["pre", "post"])
def test_gradient_opacity_matches_golden(runtime, small, classification, shading):
    tf = TransferFunction([(-200, 0.0), (300, 0.4), (1000, 0.9)], color=[(-200, 0.7), (1000, 1.0)],
                          gradient_opacity=[(0.0, 0.0), (150.0, 1.0)])
    assert_matches_golden(runtime, small, tf, Camera.orbit(-100, 35), shading=shading,
                          classification=classification)


@pytest.mark.parametrize("classification", ["pre", "post"])
def test_empty_space_skipping_changes_speed_not_the_image(runtime, small, classification):
    matrix = Camera.orbit(30, 20).matrix(small.shape, small.spacing, (64, 64))
    images = [RayCaster(runtime, small, RGB, Shading(), step=0.25, classification=classification,
                        skip_empty=skip).render(matrix, (64, 64)) for skip in (True, False)]
    # The same samples either way; only the re-anchored positions round differently.
    assert np.abs(images[0] - images[1]).max() < 1e-5


REAL = [
    ("hydrogen.nrrd", "auto", (45, 45), Shading(), "pre"),
    ("hydrogen.nrrd", "auto", (45, 45), Shading(), "post"),
    ("neghip.nrrd", "auto", (-30, 60), Shading(), "post"),
    ("ct_head.nrrd", "ct-skin", (30, 20), None, "post"),
    ("ct_head.nrrd", "ct-bone", (30, 20), Shading(), "pre"),
]


@pytest.mark.parametrize("name, tf_name, view, shading, classification", REAL,
                         ids=[f"{r[0]}-{r[1]}-{r[4]}" for r in REAL])
def test_real_volumes_match_golden(runtime, name, tf_name, view, shading, classification):
    volume = load_volume(data_file(name))
    tf = auto_transfer_function(volume.data) if tf_name == "auto" else preset(tf_name)
    for step in (0.5, 0.25):
        assert_matches_golden(runtime, volume, tf, Camera.orbit(*view), size=(56, 48),
                              shading=shading, step=step, classification=classification)


def smooth_volume(n=48):
    """Three overlapping Gaussian blobs: band-limited, so both methods integrate it well."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    c = (n - 1) / 2

    def blob(cz, cy, cx, s):
        return np.exp(-((z - cz) ** 2 + (y - cy) ** 2 + (x - cx) ** 2) / (2 * s * s))

    data = blob(c, c, c, 9) + 0.7 * blob(c - 8, c + 6, c + 7, 5) + 0.5 * blob(c + 9, c - 7, c - 5, 4)
    return Volume(data.astype(np.float32))


@pytest.mark.parametrize("view", [(30, 20), (45, 45)])
def test_shear_warp_and_ray_caster_integrate_the_same_field(view):
    """Consistency, not accuracy: the ray caster at step 1/8 and shear-warp (one sample per
    slice, 2-D resampling) render the same classified field. Measured on this volume: PSNR
    56.8 dB at (30, 20) and 59.3 dB at (45, 45), max abs difference 0.012-0.02, SSIM > 0.999."""
    volume = smooth_volume()
    tf = TransferFunction([(0.1, 0.0), (0.6, 0.25), (1.0, 0.5)],
                          color=[(0.1, (1.0, 0.6, 0.3)), (1.0, (0.4, 0.7, 1.0))])
    camera, size = Camera.orbit(*view), (96, 96)
    common = dict(shading=None, min_voxel_opacity=0.0, max_ray_opacity=1.0)
    shear_warp = Renderer(volume, tf, **common).render(camera, size)
    ray_cast = Renderer(volume, tf, method="raycast", raycast_step=0.125, **common).render(camera, size)
    assert ray_cast[..., 3].max() > 0.9
    error = image_error(shear_warp, ray_cast)
    assert error["psnr"] > 50.0, error
    assert error["max_abs"] < 0.05, error
    assert error["ssim"] > 0.99, error


def test_renderer_raycast_method(small):
    camera, size = Camera.orbit(30, 20), (48, 40)
    renderer = Renderer(small, RGB, method="raycast", raycast_step=0.25, raycast_classification="post",
                        background=(0.1, 0.2, 0.3, 0.5))
    image = renderer.render(camera, size)
    assert set(renderer.timings) == {"raycast_ms", "frame_ms"}
    assert 0 < renderer.timings["raycast_ms"] <= renderer.timings["frame_ms"]
    reference = raycast_golden(small, RGB, camera, size, step=0.25, classification="post",
                               background=(0.1, 0.2, 0.3, 0.5), min_voxel_opacity=0.05,
                               max_ray_opacity=0.95)
    assert np.abs(image - reference).max() <= TOLERANCE
    out = np.full((40, 48, 4), np.nan, np.float32)
    assert renderer.render(camera, size, out=out) is out
    np.testing.assert_array_equal(out, image)
    # The default method is still shear-warp, and both see the same scene.
    shear_warp = Renderer(small, RGB, background=(0.1, 0.2, 0.3, 0.5))
    assert "composite_ms" in (shear_warp.render(camera, size), shear_warp.timings)[1]
    pre = Renderer(small, RGB, method="raycast", background=(0.1, 0.2, 0.3, 0.5))
    assert image_error(pre.render(camera, size), shear_warp.render(camera, size))["psnr"] > 25


def test_renderer_rejects_bad_method(small):
    for method in ("raycasting", "shearwarp", None, 3):
        with pytest.raises(InputError, match="method"):
            Renderer(small, RGB, method=method)
    with pytest.raises(InputError, match="step"):
        Renderer(small, RGB, method="raycast", raycast_step=0.0)
    with pytest.raises(InputError, match="classification"):
        Renderer(small, RGB, method="raycast", raycast_classification="late")


@pytest.mark.parametrize("step", [0, -0.5, 1 / 100, math.nan, math.inf, "fine", None, True])
def test_bad_step(runtime, small, step):
    with pytest.raises(InputError, match="step"):
        RayCaster(runtime, small, RGB, step=step)
    with pytest.raises(InputError, match="step"):
        raycast_golden(small, RGB, Camera.orbit(), (8, 8), step=step)


@pytest.mark.parametrize("classification", ["Pre", "mip", "", None, 1])
def test_bad_classification(runtime, small, classification):
    with pytest.raises(InputError, match="classification"):
        RayCaster(runtime, small, RGB, classification=classification)


def test_bad_scene_and_frame_inputs(runtime, small):
    with pytest.raises(InputError, match="lights"):
        RayCaster(runtime, small, RGB, Shading(lights=(Light(),) * 5), classification="post")
    with pytest.raises(InputError, match="volume"):
        RayCaster(runtime, small.data, RGB)
    with pytest.raises(InputError, match="min_voxel_opacity"):
        RayCaster(runtime, small, RGB, min_voxel_opacity=1.5)
    caster = RayCaster(runtime, small, RGB, None, step=1 / 64)
    matrix = Camera.orbit().matrix(small.shape, small.spacing, (16, 16))
    perspective = matrix.copy()
    perspective[3, 2] = 0.01
    perspective[2] *= -1  # depth toward the eye
    with pytest.raises(InputError, match="shrinks away from the eye"):
        caster.render(perspective, (16, 16))
    with pytest.raises(InputError, match="singular"):
        caster.render(np.diag([1.0, 1.0, 0.0, 1.0]), (16, 16))
    with pytest.raises(InputError, match="size"):
        caster.render(matrix, (0, 16))
    with pytest.raises(InputError, match="background"):
        caster.render(matrix, (16, 16), background=(2.0, 0, 0))
    with pytest.raises(InputError, match="out"):
        caster.render(matrix, (16, 16), out=np.zeros((16, 16, 3), np.float32))


def test_worst_case_views_are_what_they_say():
    views = worst_case_views()
    assert (45.0, 45.0) in views and (0.0, 0.0) in views
    directions = []
    for azimuth, elevation in views:
        m = Camera.orbit(azimuth, elevation).matrix((32, 32, 32), (1.0, 1.0, 1.0), (64, 64))
        directions.append(np.abs(factorize_view(m, (32, 32, 32)).view_direction))
    principal = [d for d in directions if np.isclose(d.max(), 1.0)]
    assert len(principal) == 3 and len({int(d.argmax()) for d in principal}) == 3
    assert any(np.allclose(d, 1 / math.sqrt(3)) for d in directions)


@pytest.mark.parametrize("knob, value", [("voxel_precision", "float16"),
                                         ("slice_interpolation", 2), ("intermediate_scale", 2),
                                         ("skip_runs", False), ("skip_opaque", False)])
def test_renderer_raycast_refuses_shear_warp_knobs(small, knob, value):
    """They were ignored without a word."""
    with pytest.raises(InputError, match=f"{knob}=.* only apply to method='shear-warp'"):
        Renderer(small, RGB, method="raycast", **{knob: value})
    Renderer(small, RGB, method="shear-warp", **{knob: value})


def test_ray_caster_takes_a_camera_and_defaults_to_a_reference(runtime, small):
    """Like every other renderer it takes a Camera; its defaults are a reference's: no
    thresholds and no early termination (they were 0.05 and 0.95)."""
    camera, size = Camera.orbit(30, 20), (24, 20)
    caster = RayCaster(runtime, small, RGB, Shading(), step=0.25)
    assert (caster.min_voxel_opacity, caster.early_termination) == (0.0, False)
    image = caster.render(camera, size)
    matrix = camera.matrix(small.shape, small.spacing, size)
    np.testing.assert_array_equal(caster.render(matrix, size), image)
    reference = raycast_golden(small, RGB, camera, size, step=0.25)
    assert np.abs(image - reference).max() <= TOLERANCE
    thresholded = raycast_golden(small, RGB, camera, size, step=0.25, min_voxel_opacity=0.05,
                                 max_ray_opacity=0.95)
    assert np.abs(reference - thresholded).max() > 0.01


def test_kernel_params_struct_matches_the_host_record():
    """kernels/raycast.cl's ray_params and PARAMS name the same fields in the same order, with
    the same sizes: a field added on one side only would shift every later one."""
    import re

    from shearwarp_cl.device import kernel_source
    from shearwarp_cl.raycast.caster import PARAMS

    source = kernel_source("raycast.cl")
    body = re.search(r"typedef struct \{(.*?)\} ray_params;", source, re.S).group(1)
    body = re.sub(r"/\*.*?\*/", "", body, flags=re.S)
    fields = []
    for declaration in body.split(";"):
        words = declaration.split(None, 1)
        if not words:
            continue
        kind, names = words
        for name in names.split(","):
            match = re.fullmatch(r"\s*(\w+)(?:\[(\d+)\])?\s*", name)
            fields.append((match.group(1), kind, int(match.group(2) or 1)))
    host = [(name, PARAMS[name]) for name in PARAMS.names]
    assert [f[0] for f in fields] == [h[0] for h in host]
    for (name, kind, count), (_, dtype) in zip(fields, host):
        assert kind in ("float", "int") and dtype.base.kind == ("f" if kind == "float" else "i")
        assert dtype.itemsize == 4 * count, name
    assert PARAMS.itemsize == sum(4 * f[2] for f in fields)
