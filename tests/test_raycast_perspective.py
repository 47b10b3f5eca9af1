"""The perspective ray caster (-D PERSPECTIVE): kernel against its float64 golden, where its
rays go (against the camera matrix itself, not the shared ray geometry), its limit at a tiny
field of view (the parallel image), eyes close to and inside the volume, and no NaN or Inf."""

import numpy as np
import pytest

from conftest import data_file
from test_raycast import GRAY, RGB, SIZE, TOLERANCE, assert_matches_golden
from shearwarp_cl import Camera, InputError, Renderer, Shading, TransferFunction, Volume, load_volume, preset
from shearwarp_cl.camera import eye_position
from shearwarp_cl.golden import raycast_golden
from shearwarp_cl.metrics import worst_case_views
from shearwarp_cl.raycast import RayCaster, pixel_rays, ray_geometry


@pytest.fixture(scope="module")
def small():
    from shearwarp_cl import demo_volume

    return demo_volume(40)


def radius_mm(volume):
    return 0.5 * np.linalg.norm(np.array(volume.shape) * np.array(volume.spacing))


@pytest.mark.parametrize("step, view", [(0.5, (30, 20)), (0.3, (130, -60))], ids=["step0.5", "step0.3"])
@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
@pytest.mark.parametrize("tf", [GRAY, RGB], ids=["gray", "rgb"])
@pytest.mark.parametrize("classification", ["pre", "post"])
def test_perspective_matches_golden(runtime, small, classification, tf, shading, step, view):
    assert_matches_golden(runtime, small, tf, Camera.orbit(*view, fov=40), shading=shading,
                          step=step, classification=classification)


@pytest.mark.parametrize("classification", ["pre", "post"])
@pytest.mark.parametrize("view", worst_case_views() + [(45.0, 1e-7), (90.0 + 1e-7, 0.0)],
                         ids=lambda v: f"{v[0]:g}-{v[1]:.4g}")
def test_axis_and_oblique_perspective_views_match_golden(runtime, small, classification, view):
    """On an axis, 1e-7 degrees off it, and at 45 degrees: the central ray's components are
    zero or tiny there, the other rays' are not."""
    assert_matches_golden(runtime, small, RGB, Camera.orbit(*view, fov=60), shading=Shading(),
                          classification=classification)


@pytest.mark.parametrize("classification", ["pre", "post"])
@pytest.mark.parametrize("case", ["fov120", "just-outside", "inside", "look-at", "scaled-matrix"])
def test_extreme_perspective_views_match_golden(runtime, small, classification, case):
    radius = radius_mm(small)
    half_box = 0.5 * np.array(small.shape[::-1]) * np.array(small.spacing[::-1])
    cameras = {
        "fov120": Camera.orbit(30, 20, fov=120),
        # the eye 0.5 mm outside the box's face, looking at the centre
        "just-outside": Camera.look_at((0.0, 0.0, -(half_box[2] + 0.5)), (0, 0, 0), fov=100),
        "inside": Camera.orbit(30, 20, fov=90, distance=0.3 * radius),
        "look-at": Camera.look_at((55.0, -30.0, 70.0), (4.0, -2.0, 3.0), (0.2, -1.0, 0.1), fov=50),
        "scaled-matrix": Camera.from_matrix(
            1e-5 * Camera.orbit(-70, 25, fov=30).matrix(small.shape, small.spacing, SIZE)),
    }
    # Inside, most rays start in material and end opaque within a few samples: without early
    # termination no pixel is ambiguous about where it stops.
    image, _ = assert_matches_golden(runtime, small, RGB, cameras[case], shading=Shading(),
                                     classification=classification,
                                     early_termination=case != "inside")
    assert np.isfinite(image).all()


def test_eye_inside_the_volume_sees_only_what_is_in_front(runtime, small):
    """With the eye at the centre of a uniformly opaque cube, every ray starts inside it: the
    image is the integral from the eye to the box along each ray, which only a ray clipped at
    the eye gives (a ray through the whole box would be more opaque)."""
    data = np.ones((20, 20, 20), np.float32)
    cube = Volume(data)
    tf = TransferFunction([(0.0, 0.05), (1.0, 0.05)], color=[(0.0, 1.0), (1.0, 1.0)])
    camera = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), fov=60)
    size = (31, 31)
    image = RayCaster(runtime, cube, tf, None, step=0.25).render(camera, size)
    # The central ray runs 9.5 voxels to the last centre and fades over one more: about 10.
    expected = 1 - (1 - 0.05) ** 10.0
    assert abs(image[15, 15, 3] - expected) < 0.02
    whole = 1 - (1 - 0.05) ** 20.0
    assert image[15, 15, 3] < whole - 0.1


@pytest.mark.parametrize("classification", ["pre", "post"])
def test_rays_go_where_the_matrix_projects(runtime, classification):
    """A small opaque blob off the volume centre lands, in the image, where the camera matrix
    projects its centre (u/q, v/q): checked against the matrix, not the ray geometry that the
    golden shares."""
    n = 32
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    blob_xyz = np.array([22.0, 9.0, 6.0])
    data = np.exp(-((x - blob_xyz[0]) ** 2 + (y - blob_xyz[1]) ** 2 + (z - blob_xyz[2]) ** 2) / 4.0)
    volume = Volume(data.astype(np.float32))
    tf = TransferFunction([(0.2, 0.0), (1.0, 1.0)])
    size = (96, 80)
    for camera in (Camera.orbit(35, -25, fov=70), Camera.orbit(-120, 40, fov=50, distance=40)):
        m = camera.matrix(volume.shape, volume.spacing, size)
        image = RayCaster(runtime, volume, tf, None, step=0.25,
                          classification=classification).render(camera, size)
        alpha = image[..., 3]
        assert alpha.max() > 0.5
        rows, cols = np.mgrid[0:size[1], 0:size[0]]
        centroid = np.array([(alpha * cols).sum(), (alpha * rows).sum()]) / alpha.sum()
        h = m @ np.append(blob_xyz, 1.0)
        np.testing.assert_allclose(centroid, h[:2] / h[3], atol=0.5)


@pytest.mark.parametrize("classification", ["pre", "post"])
def test_tiny_fov_gives_the_parallel_image(runtime, small, classification):
    size = (64, 56)
    caster = RayCaster(runtime, small, RGB, Shading(), 0.05, 0.95, step=0.5,
                       classification=classification)
    parallel = caster.render(Camera.orbit(30, 20), size)
    for fov in (1e-3, 1e-6):
        perspective = caster.render(Camera.orbit(30, 20, fov=fov), size)
        assert np.abs(perspective - parallel).max() <= 1e-3, fov
    golden = raycast_golden(small, RGB, Camera.orbit(30, 20, fov=1e-3), size, shading=Shading(),
                            min_voxel_opacity=0.05, max_ray_opacity=0.95, step=0.5,
                            classification=classification)
    golden_parallel = raycast_golden(small, RGB, Camera.orbit(30, 20), size, shading=Shading(),
                                     min_voxel_opacity=0.05, max_ray_opacity=0.95, step=0.5,
                                     classification=classification)
    assert np.abs(golden - golden_parallel).max() <= 1e-3
    # and a wide lens really is another image
    wide = caster.render(Camera.orbit(30, 20, fov=60), size)
    assert np.abs(wide - parallel).max() > 0.1


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("distance", [1e9, 1e30])
def test_huge_distances_render_finite(runtime, small, distance):
    """The eye far beyond float32's range of the pixel offsets: the volume is a speck (or less)
    and the image finite; at fov 1e-6 from 1e9 mm, zoomed to fill, it is the parallel one."""
    caster = RayCaster(runtime, small, GRAY, Shading(), 0.05, 0.95)
    image = caster.render(Camera.orbit(30, 20, fov=40, distance=distance), (32, 32))
    assert np.isfinite(image).all()
    assert image[..., 3].max() < 0.05
    if distance == 1e9:
        fitting = radius_mm(small) / np.sin(np.radians(0.5e-6))
        zoom = distance / fitting
        far = caster.render(Camera.orbit(30, 20, zoom=zoom, fov=1e-6, distance=distance), (32, 32))
        near = caster.render(Camera.orbit(30, 20), (32, 32))
        assert np.isfinite(far).all() and np.abs(far - near).max() <= 1e-3


def test_an_eye_beyond_float32_range_from_a_matrix(runtime, small):
    """A projective matrix may put the eye anywhere: at 1e40 voxels (beyond float32) the rays
    are parallel to every digit, and the image is the parallel one."""
    m = np.eye(4)
    m[3, 2] = 1e-40            # q = 1 + 1e-40 z: the eye at z = -1e40
    caster = RayCaster(runtime, small, GRAY, Shading(), 0.05, 0.95)
    far = caster.render(Camera.from_matrix(m), (40, 40))
    parallel = caster.render(Camera.from_matrix(np.eye(4)), (40, 40))
    assert np.isfinite(far).all() and parallel[..., 3].max() > 0.5
    assert np.abs(far - parallel).max() <= 1e-3


def test_absurd_distances_are_refused(small):
    for camera in (Camera.orbit(30, 20, fov=40, distance=1e300),
                   Camera.look_at((0.0, 0.0, -1e300), (0, 0, 0), fov=40)):
        with pytest.raises(InputError, match="over 1e\\+30 times the volume's bounding radius"):
            camera.matrix(small.shape, small.spacing, (32, 32))


def test_volume_behind_the_eye_is_empty(runtime, small):
    camera = Camera.look_at((0.0, 0.0, 200.0), (0.0, 0.0, 400.0), fov=60)
    image = RayCaster(runtime, small, RGB, Shading()).render(camera, (24, 24))
    assert np.all(image == 0.0)
    golden = raycast_golden(small, RGB, camera, (24, 24))
    assert np.all(golden == 0.0)


@pytest.mark.parametrize("classification", ["pre", "post"])
def test_empty_space_skipping_in_perspective(runtime, small, classification):
    camera = Camera.orbit(30, 20, fov=60)
    images = [RayCaster(runtime, small, RGB, Shading(), step=0.25, classification=classification,
                        skip_empty=skip).render(camera, (64, 64)) for skip in (True, False)]
    # The same samples; positions re-anchored after a skip round differently, and the
    # post-classified gradients of this steep function carry that up to a few 1e-5.
    assert np.abs(images[0] - images[1]).max() < 1e-4
    assert images[0][..., 3].max() > 0.5


def test_perspective_rays_start_at_the_eye():
    camera = Camera.orbit(30, 20, fov=50)
    shape, spacing, size = (40, 40, 40), (1.0, 1.0, 1.0), (20, 16)
    m = camera.matrix(shape, spacing, size)
    geometry = ray_geometry(m, shape)
    u, v = np.meshgrid(np.arange(size[0]), np.arange(size[1]))
    p0, d, reach = pixel_rays(geometry, u, v)
    np.testing.assert_allclose(p0 - reach[..., None] * d, np.broadcast_to(eye_position(m), p0.shape),
                               atol=1e-9)
    h = np.concatenate([p0, np.ones(p0.shape[:-1] + (1,))], axis=-1) @ m.T
    np.testing.assert_allclose(h[..., 0] / h[..., 3], u, atol=1e-9)
    np.testing.assert_allclose(h[..., 1] / h[..., 3], v, atol=1e-9)
    np.testing.assert_allclose(h[..., 2] / h[..., 3], 0.0, atol=1e-9)  # on the depth-0 plane


def test_renderer_raycast_renders_a_perspective_camera(small):
    camera, size = Camera.orbit(30, 20, fov=40), (48, 40)
    renderer = Renderer(small, RGB, method="raycast", raycast_step=0.25)
    image = renderer.render(camera, size)
    assert renderer.last_view is None
    reference = raycast_golden(small, RGB, camera, size, step=0.25, min_voxel_opacity=0.05,
                               max_ray_opacity=0.95)
    assert np.abs(image - reference).max() <= TOLERANCE
    assert image[..., 3].max() > 0.5
    renderer.render(Camera.orbit(30, 20), size)
    assert renderer.last_view is not None and renderer.last_view.axis in (0, 1, 2)


def test_cli_ray_casts_a_perspective_view(tmp_path, capsys):
    import json

    from shearwarp_cl.cli import main

    out = tmp_path / "persp.png"
    code = main(["render", "-o", str(out), "--size", "48", "40", "--fov", "40", "--method",
                 "raycast", "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    report = json.loads(captured.out)
    assert report["view"]["principal_axis"] is None and "fov=40.0" in report["view"]["camera"]
    assert out.stat().st_size > 0


def test_real_volume_perspective_matches_golden(runtime):
    volume = load_volume(data_file("ct_head.nrrd"))
    assert_matches_golden(runtime, volume, preset("ct-bone"), Camera.orbit(30, 20, fov=40),
                          size=(56, 48), shading=Shading(), step=0.5)
