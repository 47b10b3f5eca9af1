"""End-to-end checks written from the math alone, sharing no host stage with the renderer.

The golden oracles share the camera, factorization, classification, shading table and
background handling with the kernels, so a mistake there (say the voxel spacing dropped from
the normals' map to eye space, or the background not premultiplied) moves both alike and no
golden comparison sees it. These tests state what the image must be from geometry and Phong's
formula, with only the public camera contract (a voxel index maps to pixel ``(u, v)`` and
depth ``w`` in an isotropic eye frame: x right, y down, z away from the viewer).
"""

import numpy as np
import pytest

from shearwarp_cl import Camera, Light, Renderer, Shading, TransferFunction, Volume

# -- a shaded sphere in anisotropic voxels ---------------------------------------------------------

RADIUS_MM = 20.0
SPACING = (2.0, 1.0, 0.5)          # (dz, dy, dx) mm: 4:2:1 voxels
SHAPE = (28, 56, 112)              # 56 mm along every axis
RAMP_MM = 6.0                      # the density falls linearly over 2 x 6 mm
LIGHT = (-0.4, -0.5, -0.77)        # eye space, toward the light
PHONG = dict(ambient=0.1, diffuse=0.7, specular=0.3, shininess=6.0)
GRAY = 0.9
SIZE = (96, 96)
INSIDE = 0.7                       # of the outline's radius, where the check applies


def sphere_volume() -> Volume:
    """Density 0.5 on a sphere of 20 mm, falling linearly with the distance from its centre
    (1 at 6 mm inside, 0 at 6 mm outside), sampled at voxel centres in mm: the voxels, not the
    sphere, are anisotropic. Linear in the radius, the field's central differences are radial
    to second order on every axis, however coarse."""
    axes = [(np.arange(n) - (n - 1) / 2.0) * s for n, s in zip(SHAPE, SPACING)]
    z, y, x = np.meshgrid(*axes, indexing="ij")
    distance = np.sqrt(x * x + y * y + z * z) - RADIUS_MM
    density = np.clip(0.5 - distance / (2.0 * RAMP_MM), 0.0, 1.0)
    return Volume(density.astype(np.float32), spacing=SPACING)


def analytic_sphere(camera: Camera):
    """Per pixel: whether the ray meets the sphere well inside its outline, and the Phong
    colour of the sphere's surface there (unit normal = the radius direction)."""
    matrix = camera.matrix(SHAPE, SPACING, SIZE)
    linear = matrix[:3, :3] @ np.diag(1.0 / np.asarray(SPACING[::-1]))  # mm -> (u, v, w)
    scale = np.cbrt(np.linalg.det(linear))
    # the contract this check relies on: eye space is a scaled rotation of world space
    np.testing.assert_allclose(linear @ linear.T, scale**2 * np.eye(3), atol=1e-9 * scale**2)
    centre = matrix @ np.append((np.asarray(SHAPE[::-1]) - 1) / 2.0, 1.0)
    radius = RADIUS_MM * scale  # in pixels
    v, u = np.mgrid[0:SIZE[1], 0:SIZE[0]].astype(np.float64)
    du, dv = u - centre[0], v - centre[1]
    r2 = du * du + dv * dv
    inside = r2 < (INSIDE * radius) ** 2
    # the visible surface point faces the viewer: negative z (depth grows away)
    normal = np.stack([du, dv, -np.sqrt(np.maximum(radius**2 - r2, 0.0))], axis=-1) / radius
    light = np.asarray(LIGHT) / np.linalg.norm(LIGHT)
    half = light + np.array([0.0, 0.0, -1.0])
    half /= np.linalg.norm(half)
    diffuse = np.maximum(normal @ light, 0.0)
    specular = np.maximum(normal @ half, 0.0) ** PHONG["shininess"]
    colour = (GRAY * (PHONG["ambient"] + PHONG["diffuse"] * diffuse)
              + PHONG["specular"] * specular)
    return inside, colour


@pytest.mark.parametrize("view", [(25.0, 15.0), (-60.0, 35.0), (100.0, -20.0)])
@pytest.mark.parametrize("method, classification", [("shear-warp", "pre"), ("raycast", "pre"),
                                                    ("raycast", "post")])
def test_sphere_in_anisotropic_voxels_shades_like_a_sphere(view, method, classification):
    """Inside 0.7 of the outline the surface's colour (premultiplied colour over opacity) is
    the analytic Phong colour: to 0.01 post-classified (measured at most 0.005: float32 and
    the surface's depth within a voxel), to 0.05 pre-classified (measured at most 0.04: normal
    quantisation of about 1.3 degrees, then interpolation between classified voxels).
    Dropping the spacing from the normals' map to eye space tilts them by tens of degrees on
    these 4:2:1 voxels and moves the colour by far more."""
    volume = sphere_volume()
    # opaque from density 0.5 on: the surface is the sphere of 20 mm (within a voxel)
    tf = TransferFunction([(0.45, 0.0), (0.5, 1.0)], color=[(0.0, GRAY), (1.0, GRAY)])
    shading = Shading(lights=(Light(direction=LIGHT),), **PHONG)
    renderer = Renderer(volume, tf, shading=shading, min_voxel_opacity=0.0,
                        max_ray_opacity=0.995, method=method, raycast_step=0.25,
                        raycast_classification=classification)
    camera = Camera.orbit(*view, zoom=2.0)
    image = renderer.render(camera, SIZE)
    inside, expected = analytic_sphere(camera)
    alpha = image[..., 3]
    assert inside.sum() > 2000
    assert alpha[inside].min() > 0.99
    colour = image[..., 0] / np.maximum(alpha, 1e-6)
    error = np.abs(colour - expected)[inside]
    assert error.max() < (0.01 if classification == "post" else 0.05), (error.max(), error.mean())
    np.testing.assert_allclose(image[..., 0], image[..., 1], atol=1e-6)  # gray stays gray


# -- semi-transparent backgrounds ------------------------------------------------------------------

BACKGROUND = (0.2, 0.4, 0.6, 0.5)          # straight colour and alpha, as the API takes it
PREMULTIPLIED = np.array([0.1, 0.2, 0.3, 0.5])


@pytest.mark.parametrize("method", ["shear-warp", "raycast"])
def test_translucent_background_is_premultiplied_where_nothing_is_in_front(method):
    volume = Volume(np.zeros((6, 7, 8), np.float32))
    tf = TransferFunction([(0.0, 0.0), (1.0, 1.0)])
    image = Renderer(volume, tf, shading=None, background=BACKGROUND,
                     method=method).render(Camera.orbit(30, 20), (20, 16))
    np.testing.assert_allclose(image.reshape(-1, 4), np.tile(PREMULTIPLIED, (20 * 16, 1)),
                               atol=1e-7)


@pytest.mark.parametrize("background, expected", [
    (BACKGROUND, PREMULTIPLIED), ((0.5,), np.array([0.5, 0.5, 0.5, 1.0])),
    ((0.3, 0.6, 0.9), np.array([0.3, 0.6, 0.9, 1.0])), ((1.0, 1.0, 1.0, 0.0), np.zeros(4))])
def test_translucent_slab_over_a_background(background, expected):
    """Four slices of opacity 0.3 and colour (1, 0.5, 0.25), seen along z: A = 1 - 0.7**4 of
    colour in front, and the premultiplied background times 1 - A behind it."""
    alpha, n = 0.3, 4
    volume = Volume(np.ones((n, 12, 12), np.float32))
    tf = TransferFunction([(0.0, alpha), (1.0, alpha)],
                          color=[(0.0, (1.0, 0.5, 0.25)), (1.0, (1.0, 0.5, 0.25))])
    image = Renderer(volume, tf, shading=None, min_voxel_opacity=0.0, max_ray_opacity=1.0,
                     background=background).render(Camera.orbit(0, 0), (33, 33))
    total = 1.0 - (1.0 - alpha) ** n
    front = np.array([1.0, 0.5, 0.25, 1.0]) * total
    np.testing.assert_allclose(image[16, 16], front + (1.0 - total) * expected, atol=2e-6)
    np.testing.assert_allclose(image[0, 0], expected, atol=1e-7)  # beyond the volume
