"""Classification: a volume and a transfer function become per-voxel opacity, colour and normals.

This is the view-independent preprocessing every method shares (the kernels and the golden
oracle alike): it defines what a voxel *is*, not how it is resampled. Only what the scene needs
is computed: no gradients when nothing is shaded and opacity does not depend on them, no normal
codes without shading, one colour channel when the transfer function is gray.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .shading import Shading, gradient_magnitude, gradients, quantize_normals
from .transfer import TransferFunction
from .errors import InputError
from .volume import Volume

__all__ = ["ClassifiedVolume", "check_scene", "classify_volume", "validate_thresholds",
           "VOXEL_PRECISIONS",
           "validate_precision", "pack_voxels", "stored_voxel_values"]

#: Storage of classified voxels on the device, and the kernels' VOXEL_FORMAT code for each.
#: float16 halves and unorm8 quarters the bytes the compositing kernel streams, at a
#: quantisation error of about 2**-11 relative and 1/510 absolute.
VOXEL_PRECISIONS = {"float32": 0, "float16": 1, "unorm8": 2}


def validate_precision(precision) -> str:
    if precision not in VOXEL_PRECISIONS:
        raise InputError(f"voxel_precision={precision!r} is not a storage precision; use one of "
                         f"{', '.join(VOXEL_PRECISIONS)}")
    return precision


def pack_voxels(voxels: np.ndarray, precision: str) -> np.ndarray:
    """Classified voxels ``(..., C + 1)`` in float32 as stored at ``precision``."""
    if precision == "float32":
        return np.ascontiguousarray(voxels, dtype=np.float32)
    if precision == "float16":
        return np.ascontiguousarray(voxels, dtype=np.float16)
    return np.ascontiguousarray(np.rint(np.clip(voxels, 0.0, 1.0) * 255.0), dtype=np.uint8)


def stored_voxel_values(voxels: np.ndarray, precision: str) -> np.ndarray:
    """What a kernel reads back from ``pack_voxels(voxels, precision)``, as float32."""
    packed = pack_voxels(voxels, precision)
    if precision == "unorm8":
        return packed.astype(np.float32) * np.float32(1.0 / 255.0)
    return packed.astype(np.float32)


#: The largest early-termination threshold actually applied: float32 opacity approaching 1
#: may never round to exactly 1, so a threshold of 1 would let every opaque ray run to the
#: end of the volume (measured: a 5x slower ray cast). What a ray can still gain past it is
#: below 2**-23, invisible in any output format.
OPAQUE = 1.0 - 2.0**-23


def validate_thresholds(min_voxel_opacity, max_ray_opacity) -> tuple[float, float]:
    """Check the two classification thresholds and return them as floats (``max_ray_opacity``
    capped at :data:`OPAQUE`)."""
    values = []
    for name, value in (("min_voxel_opacity", min_voxel_opacity), ("max_ray_opacity", max_ray_opacity)):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{name}={value!r} must be a number in [0, 1]") from None
        if not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise InputError(f"{name}={value!r} must be in [0, 1]")
        values.append(value)
    if values[0] >= 1.0:
        raise InputError(f"min_voxel_opacity={values[0]} would make every voxel transparent; use < 1")
    if values[1] <= 0.0:
        raise InputError("max_ray_opacity=0 would stop every ray before it starts; use > 0")
    return values[0], min(values[1], OPAQUE)


def check_scene(volume, transfer_function, shading) -> None:
    """Check the types of the three things every renderer classifies."""
    if not isinstance(volume, Volume):
        raise InputError(f"volume must be a shearwarp_cl.Volume, not {type(volume).__name__}; "
                         "wrap an array as Volume(data, spacing=(dz, dy, dx))")
    if not isinstance(transfer_function, TransferFunction):
        raise InputError(f"transfer_function must be a TransferFunction, not "
                         f"{type(transfer_function).__name__}")
    if shading is not None and not isinstance(shading, Shading):
        raise InputError(f"shading must be a Shading or None, not {type(shading).__name__}")


@dataclass
class ClassifiedVolume:
    """Classified voxels, indexed ``[z, y, x]`` like the volume.

    Attributes
    ----------
    voxels : ndarray, float32, shape (nz, ny, nx, C + 1)
        Premultiplied colour then opacity per voxel: ``(alpha * gray, alpha)`` for a gray
        transfer function (C = 1) or ``(alpha * r, alpha * g, alpha * b, alpha)`` (C = 3).
        Opacity is per unit length in voxel-index space, before any threshold.
    normals : ndarray of uint16, shape (nz, ny, nx), or None
        Quantised normal codes (see :mod:`shearwarp_cl.shading`); None when unshaded.
    normal_bits : int or None
    spacing : tuple of float
    timings : dict of str to float
        Seconds spent on ``gradients``, ``normals`` and ``classification``.
    """

    voxels: np.ndarray
    normals: np.ndarray | None
    normal_bits: int | None
    spacing: tuple
    timings: dict = field(default_factory=dict)

    @property
    def channels(self) -> int:
        return self.voxels.shape[-1] - 1

    @property
    def shape(self) -> tuple:
        return self.voxels.shape[:3]

    @property
    def opacity(self) -> np.ndarray:
        return self.voxels[..., -1]

    def stored(self, min_voxel_opacity: float) -> np.ndarray:
        """Boolean ``[z, y, x]`` mask of the voxels above ``min_voxel_opacity``.

        Compared in float32, the opacities' own precision, so that every consumer (the
        encoding, the golden oracle) draws the line through the same voxels.
        """
        return self.opacity > np.float32(min_voxel_opacity)


def classify_volume(volume: Volume, transfer_function: TransferFunction,
                    shading: Shading | None = None) -> ClassifiedVolume:
    """Classify ``volume`` with ``transfer_function`` and, when ``shading`` is given, quantise
    its normals. See :class:`ClassifiedVolume` for the result's layout."""
    check_scene(volume, transfer_function, shading)
    timings = {}
    grads = None
    if shading is not None or transfer_function.needs_gradient:
        start = time.perf_counter()
        grads = gradients(volume.data, volume.spacing)
        timings["gradients"] = time.perf_counter() - start

    start = time.perf_counter()
    magnitude = gradient_magnitude(grads) if transfer_function.needs_gradient else None
    alpha, color = transfer_function.classify(volume.data, magnitude)
    del magnitude
    channels = 1 if color.ndim == 3 else 3
    voxels = np.empty(volume.shape + (channels + 1,), dtype=np.float32)
    if channels == 1:
        np.multiply(color, alpha, out=voxels[..., 0])
    else:
        np.multiply(color, alpha[..., None], out=voxels[..., :3])
    voxels[..., -1] = alpha
    del alpha, color
    timings["classification"] = time.perf_counter() - start

    normals = None
    if shading is not None:
        start = time.perf_counter()
        normals = quantize_normals(grads, shading.normal_bits)
        timings["normals"] = time.perf_counter() - start
    del grads
    return ClassifiedVolume(
        voxels=voxels,
        normals=normals,
        normal_bits=None if shading is None else shading.normal_bits,
        spacing=tuple(volume.spacing),
        timings=timings,
    )
