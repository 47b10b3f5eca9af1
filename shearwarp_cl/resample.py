"""Resampling the classified volume before encoding: in-between slices and finer slices.

Shear-warp resamples each slice bilinearly but takes the volume slice by slice, so along the
viewing ray it is zeroth order: sharp transfer functions alias near 45 degrees. Inserting
``M - 1`` slices linearly interpolated between each pair of neighbours along the principal
axis, and compositing them with the opacity correction of a ``1/M`` step, makes the ray's
samples those of trilinear interpolation at ``M`` samples per slice. Upsampling the two
in-slice axes by ``s`` likewise doubles the intermediate image's resolution, for zoomed views.

Both are the same operation -- linear interpolation of premultiplied colour and opacity along
object axes by integer factors -- applied to the classified voxels; normals are interpolated as
vectors and quantised again. The result is an ordinary :class:`ClassifiedVolume` with finer
spacing, so encoding, compositing and warping need nothing new.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .classify import ClassifiedVolume
from .errors import InputError
from .factor import ViewFactorization, factorize_view
from .shading import normal_table, quantize_normals

__all__ = ["upsample_classified", "upsampling_factors", "upsampled_matrix", "resampled_view",
           "SLICE_INTERPOLATIONS", "INTERMEDIATE_SCALES"]

SLICE_INTERPOLATIONS = (1, 2, 4)
INTERMEDIATE_SCALES = (1, 2)


def upsampling_factors(axis: int, slice_interpolation: int, intermediate_scale: int) -> tuple:
    """Per object axis ``(fx, fy, fz)``: ``slice_interpolation`` along the principal ``axis``,
    ``intermediate_scale`` along the other two."""
    if axis not in (0, 1, 2):
        raise InputError(f"axis={axis!r} must be 0 (x), 1 (y) or 2 (z)")
    if slice_interpolation not in SLICE_INTERPOLATIONS:
        raise InputError(f"slice_interpolation={slice_interpolation!r} must be one of "
                         f"{SLICE_INTERPOLATIONS} (samples per slice along the ray)")
    if intermediate_scale not in INTERMEDIATE_SCALES:
        raise InputError(f"intermediate_scale={intermediate_scale!r} must be one of "
                         f"{INTERMEDIATE_SCALES} (intermediate pixels per voxel)")
    factors = [intermediate_scale] * 3
    factors[axis] = slice_interpolation
    return tuple(factors)


def upsampled_matrix(matrix, factors_xyz) -> np.ndarray:
    """The view matrix of the upsampled volume: its index ``f * (p + 1)`` is the original
    ``p`` along each upsampled axis (see :func:`upsample_classified` for the ``+ 1``)."""
    scale = np.eye(4)
    for axis, f in enumerate(factors_xyz):
        scale[axis, axis] = 1.0 / f
        scale[axis, 3] = -_pad(f)
    return np.asarray(matrix, dtype=np.float64) @ scale


def _pad(factor: int) -> int:
    """Zero voxels added at each end of an axis upsampled by ``factor``."""
    return 1 if factor > 1 else 0


def resampled_view(matrix, view: ViewFactorization, shape, spacing, factors_xyz) -> ViewFactorization:
    """The factorization of ``view`` for the volume upsampled by ``factors_xyz`` (now of
    ``shape`` and ``spacing``): same slice axis, and the opacity correction of the original
    ray's path between two (sub-)slices, since opacity stays per original voxel length."""
    fine = factorize_view(upsampled_matrix(matrix, factors_xyz), shape, spacing, axis=view.axis)
    return replace(fine, path_length=view.path_length / factors_xyz[view.axis])


def _lerp_axis(array: np.ndarray, axis: int, factor: int) -> np.ndarray:
    """Linear interpolation of ``array`` along ``axis`` at ``n * factor - factor + 1`` points
    ``0, 1/factor, ..., n - 1``."""
    if factor == 1 or array.shape[axis] == 1:
        return array
    n = array.shape[axis]
    positions = np.arange((n - 1) * factor + 1) / factor
    lower = np.minimum(np.floor(positions).astype(np.intp), n - 2)
    weight = (positions - lower).astype(np.float32)
    shape = [1] * array.ndim
    shape[axis] = -1
    weight = weight.reshape(shape)
    a = np.take(array, lower, axis=axis)
    b = np.take(array, lower + 1, axis=axis)
    return a * (1.0 - weight) + b * weight


def upsample_classified(classified: ClassifiedVolume, factors_xyz) -> ClassifiedVolume:
    """``classified`` linearly interpolated by integer ``factors_xyz`` ``(fx, fy, fz)``.

    Along each upsampled axis the volume first gets one zero voxel at either end, so that the
    field still fades to zero over one *original* voxel beyond the outermost voxel centres, as
    in every other method; voxel ``q`` of the result is then the original at ``q / f - 1``
    (:func:`upsampled_matrix` maps it). The spacing shrinks by the factors. Normal codes are
    decoded, interpolated as vectors and quantised again (a zero vector keeps the "no normal"
    code).
    """
    if tuple(factors_xyz) == (1, 1, 1):
        return classified
    axes_zyx = [(2 - axis, f) for axis, f in enumerate(factors_xyz)]
    pads = [(0, 0)] * 3
    for array_axis, factor in axes_zyx:
        pads[array_axis] = (_pad(factor), _pad(factor))
    voxels = np.pad(classified.voxels, pads + [(0, 0)])
    for array_axis, factor in axes_zyx:
        voxels = _lerp_axis(voxels, array_axis, factor)
    normals = None
    if classified.normals is not None:
        vectors = normal_table(classified.normal_bits).astype(np.float32)[classified.normals]
        vectors = np.pad(np.moveaxis(vectors, -1, 0), [(0, 0)] + pads)  # (3, z, y, x): x, y, z
        for array_axis, factor in axes_zyx:
            vectors = _lerp_axis(vectors, array_axis + 1, factor)
        # quantize_normals takes gradients and encodes n = -g / |g|
        normals = quantize_normals(np.ascontiguousarray(-vectors), classified.normal_bits)
    spacing = tuple(s / f for s, f in zip(classified.spacing, factors_xyz[::-1]))
    return ClassifiedVolume(voxels=np.ascontiguousarray(voxels, dtype=np.float32), normals=normals,
                            normal_bits=classified.normal_bits, spacing=spacing,
                            timings=dict(classified.timings))
