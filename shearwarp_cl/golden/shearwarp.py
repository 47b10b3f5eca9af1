"""The shear-warp oracle: shear-warp written from the math in float64, for tests to hold the
kernels to.

Dense slices, no run-length encoding, no skip links, no lookup table for the opacity
correction. It shares with the renderer only the stages that *define* the result: the camera
and factorization, the classification (transfer-function tables, quantised normals) and the
shading table. Resampling, correction and compositing are written again, plainly:

* slice ``k`` is a continuous field: the zero-padded bilinear interpolant of its voxels;
* intermediate pixel ``(x, y)`` samples it at ``(x - t_i(k), y - t_j(k))``;
* the sample's opacity is corrected for the ray's path ``p`` through one slice,
  ``alpha' = 1 - (1 - alpha) ** p``, colour scaled by ``alpha' / alpha``;
* samples are composited front to back with "over", skipping a pixel once its opacity has
  reached ``max_ray_opacity``;
* the final pixel ``(u, v)`` samples the intermediate image (zero-padded bilinear) at the
  inverse warp of ``(u, v)`` and is composited over the background (premultiplied here, from
  its definition).

Perspective views (:func:`composite_slices_perspective`): slice ``k`` is also scaled by
``s_k``, so intermediate pixel ``(x, y)`` samples it at ``((x - t_i) / s_k, (y - t_j) / s_k)``
with a separable tent of half-width ``r`` voxels normalised to unit sum -- ``r = 1``
(bilinear) for ``s_k >= minify_below`` (``MINIFY_BELOW`` or the ``perspective_filter``'s),
``r = 1 / s_k`` (the pixel's voxel footprint) below --
each ray's opacity is corrected for its own path length through a slice, and the warp is the
factorization's homography.
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera, validate_size
from ..classify import classify_volume, validate_precision, validate_thresholds
from ..errors import InputError
from ..factor import MINIFY_BELOW, UNIT_SLICE_DEPTH, factorize_view, permuted_order
from ..resample import resampled_view, upsample_classified, upsampling_factors
from ..shading import Shading
from .background import premultiplied_background
from .shade import shaded_voxels

__all__ = ["render", "composite_slices", "composite_slices_perspective", "resample_linear",
           "tent_weights", "warp_image"]


def resample_linear(values: np.ndarray, positions: np.ndarray, axis: int) -> np.ndarray:
    """Sample ``values`` along ``axis`` at fractional ``positions`` with linear interpolation
    of the zero-padded sequence (zero from one sample beyond either end)."""
    values = np.moveaxis(values, axis, 0)
    n = values.shape[0]
    padded = np.concatenate([np.zeros_like(values[:1]), values, np.zeros_like(values[:1])])
    base = np.floor(positions)
    weight = positions - base
    # Indices into the padded array; anything beyond the pads reads a pad (zero).
    lower = np.clip(base.astype(np.int64) + 1, 0, n + 1)
    upper = np.clip(base.astype(np.int64) + 2, 0, n + 1)
    shape = (-1,) + (1,) * (values.ndim - 1)
    out = padded[lower] * (1.0 - weight).reshape(shape) + padded[upper] * weight.reshape(shape)
    return np.moveaxis(out, 0, axis)


def tent_weights(positions: np.ndarray, count: int, scale: float,
                 minify_below: float = MINIFY_BELOW) -> np.ndarray:
    """``[len(positions), count]`` weights of voxels ``0 .. count - 1`` for samples at voxel
    coordinates ``positions`` of a slice scaled by ``scale``: a tent of half-width ``reach``
    (1 at ``scale >= minify_below``, else ``1 / scale``), divided by its sum over *all*
    integers -- voxels beyond the slice are zeros that keep their weight."""
    reach = 1.0 if scale >= minify_below else 1.0 / scale
    positions = np.asarray(positions, np.float64)[:, None]
    span = int(np.ceil(reach)) + 1
    base = np.floor(positions)
    every = base + np.arange(-span, span + 1)  # all integers within reach, in or out
    total = np.maximum(0.0, 1.0 - np.abs(every - positions) / reach).sum(axis=1, keepdims=True)
    voxels = np.arange(count, dtype=np.float64)[None, :]
    weights = np.maximum(0.0, 1.0 - np.abs(voxels - positions) / reach)
    return weights / total


def composite_slices_perspective(voxels, view, max_ray_opacity) -> tuple[np.ndarray, np.ndarray]:
    """:func:`composite_slices` for a perspective ``view``: per slice the scaled tent
    resampling of :func:`tent_weights` and, per pixel, the opacity correction of its own ray's
    path length through a slice."""
    slices = np.asarray(voxels, dtype=np.float64).transpose(permuted_order(view.axis) + (3,))
    width, height = view.intermediate_size
    nk, nj, ni = slices.shape[:3]
    image = np.zeros((height, width, slices.shape[-1]))
    ambiguous = np.zeros((height, width), dtype=bool)
    xs, ys = np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
    path = view.path_lengths(xs[None, :], ys[:, None])
    for k in view.slice_order:
        s = float(view.slice_scale(k))
        t_i, t_j = view.slice_translation(k)
        wx = tent_weights((xs - t_i) / s, ni, s, view.minify_below)   # [width, ni]
        wy = tent_weights((ys - t_j) / s, nj, s, view.minify_below)   # [height, nj]
        # One contraction at a time (optimize): the plain three-operand einsum loops over
        # y, x, j, i and c at once, and took the CT head's test 331 s of a 660 s suite.
        sample = np.einsum("yj,jic,xi->yxc", wy, slices[k], wx, optimize=True)
        alpha = sample[..., -1]
        corrected = 1.0 - (1.0 - np.clip(alpha, 0.0, 1.0)) ** path
        ratio = np.divide(corrected, alpha, out=np.zeros_like(alpha), where=alpha > 0)
        acc = image[..., -1]
        weight = (1.0 - acc) * corrected
        ambiguous |= (np.abs(acc - max_ray_opacity) < 1e-5) & (weight > 1e-4)
        live = ((alpha > 0) & (acc < max_ray_opacity))[..., None]
        image += np.where(live, (1.0 - acc)[..., None] * ratio[..., None] * sample, 0.0)
    return image, ambiguous


def warp_image(intermediate: np.ndarray, warp, size) -> np.ndarray:
    """Sample ``intermediate`` ``[h, w, C]`` at the inverse ``warp`` of every pixel of an image
    of ``size`` ``(W, H)``: zero-padded bilinear, float64. ``warp`` is the 2x3 affine map of a
    parallel view or the 3x3 homography ``(x, y, 1) -> (u q, v q, q)`` of a perspective one."""
    width, height = size
    warp = np.asarray(warp, dtype=np.float64)
    forward = warp if warp.shape == (3, 3) else np.vstack([warp, [0.0, 0.0, 1.0]])
    inv = np.linalg.inv(forward)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    x = inv[0, 0] * u + inv[0, 1] * v + inv[0, 2]
    y = inv[1, 0] * u + inv[1, 1] * v + inv[1, 2]
    if warp.shape == (3, 3):
        lam = inv[2, 0] * u + inv[2, 1] * v + inv[2, 2]
        # lam = 1 / q (times the homography's positive scale): a pixel whose ray would meet
        # the intermediate plane behind the eye (lam <= 0) sees nothing.
        front = lam > 0
        x = np.where(front, x / np.where(front, lam, 1.0), -2.0)
        y = np.where(front, y / np.where(front, lam, 1.0), -2.0)
    h, w = intermediate.shape[:2]
    padded = np.zeros((h + 2, w + 2) + intermediate.shape[2:])
    padded[1:-1, 1:-1] = intermediate
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]

    def at(yy, xx):
        inside = (yy >= -1) & (yy <= h) & (xx >= -1) & (xx <= w)
        vals = padded[np.clip(yy + 1, 0, h + 1).astype(np.int64), np.clip(xx + 1, 0, w + 1).astype(np.int64)]
        return vals * inside[..., None]

    return ((1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1))
            + fy * ((1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1)))


def composite_slices(voxels, view, max_ray_opacity) -> tuple[np.ndarray, np.ndarray]:
    """The intermediate image of shaded classified ``voxels`` ``[z, y, x, C + 1]`` (float64,
    zero where not stored) for the factored ``view``, composited front to back slice by slice.

    Returns the intermediate image ``[h, w, C + 1]`` (premultiplied colour, opacity) and a
    boolean ``[h, w]`` mask of pixels whose early-termination test came within 1e-5 of
    ``max_ray_opacity`` while the slice still added over 1e-4 (see :func:`render`).
    """
    slices = np.asarray(voxels, dtype=np.float64).transpose(permuted_order(view.axis) + (3,))
    width, height = view.intermediate_size
    image = np.zeros((height, width, slices.shape[-1]))
    ambiguous = np.zeros((height, width), dtype=bool)
    xs, ys = np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
    p = view.path_length
    for k in view.slice_order:
        t_i, t_j = view.slice_translation(k)
        sample = resample_linear(resample_linear(slices[k], xs - t_i, axis=1), ys - t_j, axis=0)
        alpha = sample[..., -1]
        corrected = 1.0 - (1.0 - np.clip(alpha, 0.0, 1.0)) ** p
        ratio = np.divide(corrected, alpha, out=np.zeros_like(alpha), where=alpha > 0)
        acc = image[..., -1]
        weight = (1.0 - acc) * corrected  # what this slice adds to the pixel's opacity
        ambiguous |= (np.abs(acc - max_ray_opacity) < 1e-5) & (weight > 1e-4)
        live = ((alpha > 0) & (acc < max_ray_opacity))[..., None]
        image += np.where(live, (1.0 - acc)[..., None] * ratio[..., None] * sample, 0.0)
    return image, ambiguous


def render(volume, transfer_function, camera: Camera, size=(512, 512), shading=Shading(),
           min_voxel_opacity=0.05, max_ray_opacity=0.95, background=(0.0, 0.0, 0.0, 0.0),
           voxel_precision="auto", slice_interpolation=1, intermediate_scale=1,
           return_ambiguous=False, perspective_filter="auto",
           perspective_unit_depth=UNIT_SLICE_DEPTH):
    """Render like :meth:`shearwarp_cl.Renderer.render`, in float64 NumPy.

    ``voxel_precision`` rounds the classified voxels as the renderer stores them;
    ``slice_interpolation`` and ``intermediate_scale`` resample them first
    (:mod:`shearwarp_cl.resample`); ``perspective_filter`` and ``perspective_unit_depth`` are
    the factorization's (:func:`shearwarp_cl.factor.factorize_view`).
    Returns float32 ``[H, W, 4]`` premultiplied RGBA. With ``return_ambiguous``, also a boolean
    ``[H, W]`` mask of final pixels fed by an intermediate pixel whose early-termination test
    came within 1e-5 of ``max_ray_opacity`` while the slice still added over 1e-4 to it: there a float32
    implementation may legitimately stop one slice earlier or later.
    """
    size = validate_size(size)
    min_voxel_opacity, max_ray_opacity = validate_thresholds(min_voxel_opacity, max_ray_opacity)
    bg = premultiplied_background(background)
    matrix = camera.matrix(volume.shape, volume.spacing, size)
    view = factorize_view(matrix, volume.shape, volume.spacing,
                          perspective_filter=perspective_filter, unit_depth=perspective_unit_depth)
    classified = classify_volume(volume, transfer_function, shading)
    factors = upsampling_factors(view.axis, slice_interpolation, intermediate_scale)
    if factors != (1, 1, 1) and view.perspective:
        raise InputError("slice_interpolation and intermediate_scale are for parallel views; "
                         "leave them at 1 for a perspective camera")
    if factors != (1, 1, 1):
        classified = upsample_classified(classified, factors)
        view = resampled_view(matrix, view, classified.shape, classified.spacing, factors)

    voxels = classified.stored_values(
        validate_precision(voxel_precision, min_voxel_opacity, classified.palette))
    voxels = shaded_voxels(voxels, classified.normals, shading, view.normal_to_eye)
    voxels[~classified.stored(min_voxel_opacity)] = 0.0
    if view.perspective:
        image, ambiguous = composite_slices_perspective(voxels, view, max_ray_opacity)
    else:
        image, ambiguous = composite_slices(voxels, view, max_ray_opacity)
    warp = view.homography if view.perspective else view.warp
    final = warp_image(image, warp, size)
    if final.shape[-1] == 2:
        final = np.concatenate([np.repeat(final[..., :1], 3, axis=-1), final[..., 1:]], axis=-1)
    final = final + (1.0 - final[..., 3:]) * bg
    final = final.astype(np.float32)
    if not return_ambiguous:
        return final
    return final, warp_image(ambiguous.astype(np.float64)[..., None], warp, size)[..., 0] > 0
