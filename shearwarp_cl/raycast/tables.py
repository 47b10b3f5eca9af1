"""What defines a ray-cast sample: the options, the ray geometry, the post-classification
tables, the gradient units and the lights (see :mod:`shearwarp_cl.raycast` for the rules).

Shared by the OpenCL host class and the float64 oracle (:mod:`shearwarp_cl.golden.raycast`),
as the classification and shading tables are shared by shear-warp and its oracle: they say what
is computed, not how.
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera, eye_position, is_perspective
from ..errors import InputError
from ..factor import factorize_view
from ..transfer import TransferFunction

__all__ = ["validate_raycast_options", "check_post_classification", "view_matrix",
           "ray_geometry", "pixel_rays", "shading_frame", "MAX_EYE_OFFSET", "classification_tables", "gradient_unit", "normal_floor",
           "centre_pixel", "unit_normal_matrix", "light_rows", "CLASSIFICATIONS", "MIN_STEP",
           "TABLE_SIZE", "GRADIENT_TABLE_SIZE", "MAX_POST_LIGHTS", "NORMAL_EPS",
           "MAGNITUDE_EPS", "PARALLEL_EPS", "NO_TERMINATION"]

CLASSIFICATIONS = ("pre", "post")
#: Smallest step accepted, in voxel-index units: finer steps only multiply the cost.
MIN_STEP = 1.0 / 64.0
#: Entries of the post-classification table over [vmin, vmax].
TABLE_SIZE = 4096
#: Entries of the gradient-opacity factor table over [0, last control point].
GRADIENT_TABLE_SIZE = 1024
#: Lights the post-classified shading evaluates per sample.
MAX_POST_LIGHTS = 4
#: Relative gradient floor of the post-classified normals (see the module notes).
NORMAL_EPS = 1e-3
#: A ray direction component below this is treated as parallel to that axis's slabs.
PARALLEL_EPS = 1e-9
#: Without early termination the kernel gets this as max_ray_opacity: never reached.
NO_TERMINATION = 2.0

def validate_raycast_options(step, classification) -> tuple[float, str]:
    """Check a ray-casting step (voxel-index units, >= 1/64) and classification name."""
    if isinstance(step, (bool, np.bool_)):
        raise InputError(f"step={step!r} must be a number of voxel-index units, e.g. 0.5")
    try:
        value = float(step)
    except (TypeError, ValueError):
        raise InputError(f"step={step!r} must be a number of voxel-index units, e.g. 0.5") from None
    if not math.isfinite(value) or value <= 0.0:
        raise InputError(f"step={step!r} must be finite and > 0 (voxel-index units, e.g. 0.5)")
    if value < MIN_STEP:
        raise InputError(f"step={value:g} is below the finest step 1/64 = {MIN_STEP:g} voxel; "
                         "finer steps only multiply the cost (use e.g. 1/8 for reference images)")
    if not isinstance(classification, str) or classification not in CLASSIFICATIONS:
        raise InputError(f"classification={classification!r} must be 'pre' (interpolate the "
                         "classified voxels, as shear-warp does) or 'post' (interpolate the data, "
                         "then classify each sample)")
    return value, classification

def check_post_classification(volume, shading):
    if shading is not None and len(shading.lights) > MAX_POST_LIGHTS:
        raise InputError(f"post-classified ray casting shades with at most {MAX_POST_LIGHTS} "
                         f"lights, the Shading has {len(shading.lights)}; drop some or use "
                         "classification='pre'")
    if shading is not None and min(volume.shape) < 2:
        raise InputError(f"volume shape {volume.shape} has an axis shorter than 2 voxels; "
                         "shading needs a gradient")

def view_matrix(matrix) -> np.ndarray:
    """A 4x4 view matrix, validated and normalised like :meth:`Camera.from_matrix`."""
    # Camera.from_matrix validates (4x4, finite, invertible; a perspective one has one eye and
    # depth growing away from it) and normalises.
    return Camera.from_matrix(matrix).matrix((1, 1, 1), (1.0, 1.0, 1.0), (1, 1))


#: A perspective ray's offset from the eye is handed to float32 scaled to at most this length
#: (voxel-index units): only its direction matters beyond, and float32 squares it safely.
MAX_EYE_OFFSET = 1e15


def _reference_depth(m, shape) -> float:
    """q of the plane the perspective rays are anchored on: the volume centre's, or where the
    centre is not in front of the eye, the nearest-to-front corner's (any q > 0 will do when
    the whole box is behind the eye: no ray then meets it)."""
    counts = np.array(shape[::-1], dtype=np.float64)
    centre = np.append((counts - 1.0) / 2.0, 1.0)
    q = float(m[3] @ centre)
    if q > 0.0:
        return q
    corners = np.array([[x, y, z, 1.0] for x in (-1.0, counts[0]) for y in (-1.0, counts[1])
                        for z in (-1.0, counts[2])])
    q = float((corners @ m[3]).max())
    return q if q > 0.0 else float(np.abs(m[3]).max())


def ray_geometry(matrix, shape=None) -> dict:
    """Per-pixel ray parameters of a view matrix, float64.

    Returns ``origin`` (the voxel-index point of pixel (0, 0) at depth 0, see below), ``du`` and
    ``dv`` (its change per pixel column and row) and ``perspective``. Parallel: ``dir`` is the
    unit ray direction in voxel-index space, shared by every ray: the ray of pixel ``(u, v)`` is
    ``origin + u * du + v * dv + s * dir``, depth 0 being ``w = 0``. Perspective (``shape``, the
    volume's ``(nz, ny, nx)``, needed): depth 0 is the plane through the volume centre parallel
    to the image plane (``q = q_centre``; it is ``w = 0`` for orbit and look-at cameras), ``eye``
    the centre of projection, and the ray of pixel ``(u, v)`` starts at ``eye`` and runs along
    ``normalise(origin + u * du + v * dv - eye)``.
    """
    m = view_matrix(matrix)
    if is_perspective(m):
        if shape is None:
            raise InputError("a perspective view's rays need the volume shape (their depth-0 "
                             "plane runs through its centre)")
        rows = m[[0, 1, 3]]
        inverse = np.linalg.inv(rows[:, :3])
        q_ref = _reference_depth(m, shape)
        # On the plane q = q_ref, (u q, v q, q) = rows (x, 1) is affine in (u, v).
        return {
            "perspective": True,
            "origin": inverse @ (np.array([0.0, 0.0, q_ref]) - rows[:, 3]),
            "du": q_ref * inverse[:, 0],
            "dv": q_ref * inverse[:, 1],
            "eye": eye_position(m),
        }
    inverse = np.linalg.inv(m[:3, :3])
    direction = inverse[:, 2]
    return {
        "perspective": False,
        "origin": -inverse @ m[:3, 3],
        "du": inverse[:, 0].copy(),
        "dv": inverse[:, 1].copy(),
        "dir": direction / np.linalg.norm(direction),
    }


def pixel_rays(geometry, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(p0, d, reach)`` of the rays of pixels ``(u, v)`` (arrays), float64: depth-0 points
    ``(..., 3)``, unit directions ``(..., 3)`` and the path length ``reach`` from the eye to
    ``p0`` (inf in parallel): samples are taken only at ``s > -reach``."""
    u = np.asarray(u, dtype=np.float64)[..., None]
    v = np.asarray(v, dtype=np.float64)[..., None]
    p0 = geometry["origin"] + u * geometry["du"] + v * geometry["dv"]
    if not geometry["perspective"]:
        d = np.broadcast_to(geometry["dir"], p0.shape)
        return p0, d, np.full(p0.shape[:-1], np.inf)
    offset = p0 - geometry["eye"]
    reach = np.linalg.norm(offset, axis=-1)
    return p0, offset / reach[..., None], reach


def shading_frame(matrix, shape, spacing) -> np.ndarray:
    """``normal_to_eye``: the 3x3 map from a world-space (per-mm) normal to an eye-space
    direction. Parallel: that of :func:`~shearwarp_cl.factor.factorize_view`. Perspective: a
    per-frame shade table takes one frame for the whole image, the image's at the volume centre:
    the derivative of ``(u/q, v/q)`` there, per mm, with depth along the central ray (from the
    eye through the centre), scaled like u and v. Shading then sees an infinite viewer and
    infinitely distant lights, as in parallel views (the highlight's half vector is the same
    for every ray)."""
    m = view_matrix(matrix)
    if not is_perspective(m):
        return factorize_view(m, shape, spacing).normal_to_eye
    spacing_xyz = np.array(spacing[::-1], dtype=np.float64)
    centre = (np.array(shape[::-1], dtype=np.float64) - 1.0) / 2.0
    eye = eye_position(m)
    uvq = m[[0, 1, 3]] @ np.append(centre, 1.0)
    jacobian = (m[:2, :3] * uvq[2] - np.outer(uvq[:2], m[3, :3])) / uvq[2] ** 2  # per voxel
    jacobian_world = jacobian / spacing_xyz
    ray_world = (centre - eye) * spacing_xyz
    ray_world /= np.linalg.norm(ray_world)
    scale = float(np.mean(np.linalg.norm(jacobian_world, axis=1)))
    linear_world = np.vstack([jacobian_world, scale * ray_world])
    try:
        return np.linalg.inv(linear_world).T
    except np.linalg.LinAlgError:
        raise InputError("perspective view matrix is singular at the volume's centre "
                         "(the centre lies in the eye's focal plane)") from None


def classification_tables(transfer_function: TransferFunction, value_range,
                          size: int = TABLE_SIZE, gradient_size: int = GRADIENT_TABLE_SIZE) -> dict:
    """The post-classification tables, float64: they define what a post-classified sample is.

    ``table`` (size, 4): unpremultiplied colour (gray in column 0 for a gray function) and
    opacity at ``size`` values evenly spaced over ``value_range = (vmin, vmax)``; ``scale`` turns
    ``value - vmin`` into a table coordinate. When the function has gradient opacity,
    ``gradient_table`` (gradient_size,) holds its factor over ``[0, last control point]`` and
    ``gradient_scale`` the magnitude-to-coordinate factor; beyond the last point it is constant.
    """
    vmin, vmax = (float(v) for v in value_range)
    values = np.linspace(vmin, vmax, size)
    op_x, op_y = (np.array(c) for c in zip(*transfer_function.opacity_points))
    col_x = np.array([p[0] for p in transfer_function.color_points])
    col_y = np.array([p[1] for p in transfer_function.color_points])
    table = np.zeros((size, 4))
    table[:, 3] = np.interp(values, op_x, op_y)
    for c in range(1 if transfer_function.is_gray else 3):
        table[:, c] = np.interp(values, col_x, col_y[:, c])
    out = {"table": table, "value_min": vmin,
           "scale": (size - 1) / (vmax - vmin) if vmax > vmin else 0.0,
           "gradient_table": None, "gradient_scale": 0.0}
    if transfer_function.needs_gradient:
        g_x, g_y = (np.array(c) for c in zip(*transfer_function.gradient_opacity_points))
        top = float(g_x[-1]) if g_x[-1] > 0 else 1.0
        out["gradient_table"] = np.interp(np.linspace(0.0, top, gradient_size), g_x, g_y)
        out["gradient_scale"] = (gradient_size - 1) / top
    return out


#: Relative floor of the post-classified normals against the data's magnitude: some 16 float32
#: ulps, above the rounding noise of the interpolated field (see the module notes).
MAGNITUDE_EPS = 2.0 ** -20


def gradient_unit(value_range) -> float:
    """The value unit R of the post-classified gradients: ``vmax - vmin``; for a constant volume
    ``max(|vmin|, |vmax|)`` (1 for zeros), where any gradient is zero anyway."""
    vmin, vmax = (float(v) for v in value_range)
    if vmax > vmin:
        return vmax - vmin
    magnitude = max(abs(vmin), abs(vmax))
    return magnitude if magnitude > 0.0 else 1.0


def normal_floor(volume) -> float:
    """The normals' floor in range units per mm (see the module notes)."""
    vmin, vmax = volume.value_range
    unit = gradient_unit(volume.value_range)
    relative = max(NORMAL_EPS * (vmax - vmin), MAGNITUDE_EPS * max(abs(vmin), abs(vmax))) / unit
    # >= NORMAL_EPS unless the volume is constant (2**-20 then; NORMAL_EPS for all zeros)
    return (relative if relative > 0.0 else NORMAL_EPS) / min(volume.spacing)


def centre_pixel(matrix, shape, size, geometry) -> tuple[int, int, np.ndarray]:
    """``(uc, vc, origin)``: the image pixel nearest the projection of the volume centre and its
    depth-0 point, float64. The kernel's rays start from it, ``origin + (u - uc) du + (v - vc) dv``,
    so that their float32 positions do not cancel where pixel (0, 0) lies far from the volume."""
    nz, ny, nx = shape
    width, height = size
    centre = np.array([(nx - 1) / 2.0, (ny - 1) / 2.0, (nz - 1) / 2.0, 1.0])
    u, v, _, q = np.asarray(matrix, dtype=np.float64) @ centre
    if geometry["perspective"]:
        # The centre's pixel, or the image's where the centre is not in front of the eye.
        u, v = (u / q, v / q) if q > 0.0 else ((width - 1) / 2.0, (height - 1) / 2.0)
    uc = int(np.clip(np.rint(u), 0, width - 1))
    vc = int(np.clip(np.rint(v), 0, height - 1))
    return uc, vc, geometry["origin"] + uc * geometry["du"] + vc * geometry["dv"]


def unit_normal_matrix(normal_to_eye) -> np.ndarray:
    n = np.asarray(normal_to_eye, dtype=np.float64)
    return n / np.linalg.norm(n, 2)


def light_rows(shading) -> np.ndarray:
    """(L, intensity), (H, has_half) per light, as the kernel wants them."""
    rows = np.zeros((2 * max(1, len(shading.lights)), 4))
    view = np.array([0.0, 0.0, -1.0])
    for i, light in enumerate(shading.lights):
        rows[2 * i, :3] = light.direction
        rows[2 * i, 3] = light.intensity
        half = np.asarray(light.direction) + view
        norm = float(np.linalg.norm(half))
        if norm > 1e-12 and shading.specular > 0:
            rows[2 * i + 1, :3] = half / norm
            rows[2 * i + 1, 3] = 1.0
    return rows
