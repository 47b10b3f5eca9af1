"""What defines a ray-cast sample: the options, the ray geometry, the post-classification
tables, the gradient units and the lights (see :mod:`shearwarp_cl.raycast` for the rules).

Shared by the OpenCL host class and the float64 oracle (:mod:`shearwarp_cl.golden.raycast`),
as the classification and shading tables are shared by shear-warp and its oracle: they say what
is computed, not how.
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..transfer import TransferFunction

__all__ = ["validate_raycast_options", "check_post_classification", "view_matrix",
           "ray_geometry", "classification_tables", "gradient_unit", "normal_floor",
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
    # Camera.from_matrix validates (4x4, finite, parallel, invertible) and normalises.
    return Camera.from_matrix(matrix).matrix((1, 1, 1), (1.0, 1.0, 1.0), (1, 1))

def ray_geometry(matrix) -> dict:
    """Per-pixel ray parameters of a parallel view matrix, float64.

    Returns ``origin`` (the voxel-index point of pixel (0, 0) at depth 0), ``du`` and ``dv`` (its
    change per pixel column and row) and ``dir`` (unit ray direction in voxel-index space): the
    ray of pixel ``(u, v)`` is ``origin + u * du + v * dv + s * dir``.
    """
    m = view_matrix(matrix)
    inverse = np.linalg.inv(m[:3, :3])
    direction = inverse[:, 2]
    return {
        "origin": -inverse @ m[:3, 3],
        "du": inverse[:, 0].copy(),
        "dv": inverse[:, 1].copy(),
        "dir": direction / np.linalg.norm(direction),
    }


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
    u, v = (np.asarray(matrix, dtype=np.float64) @ centre)[:2]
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
