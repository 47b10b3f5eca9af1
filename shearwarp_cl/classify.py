"""Classification: a volume and a transfer function become per-voxel opacity, colour and normals.

This is the view-independent preprocessing every method shares (the kernels and the golden
oracle alike): it defines what a voxel *is*, not how it is resampled. Only what the scene needs
is computed: no gradients when nothing is shaded and opacity does not depend on them, no normal
codes without shading, one colour channel when the transfer function is gray.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .preprocess import DevicePreprocessor
from .shading import Shading, gradient_magnitude, gradients, quantize_normals
from .transfer import TransferFunction, unorm8
from .errors import InputError
from .volume import Volume

__all__ = ["ClassifiedVolume", "check_scene", "classify_volume", "validate_thresholds",
           "VOXEL_PRECISIONS", "PACKED_DTYPES", "AUTO_PALETTE_MAX_ERROR",
           "validate_precision", "pack_voxels", "unpack_voxels", "stored_voxel_values",
           "pack_palette_records", "palette_voxel_values", "require_palette"]

#: Storage of classified voxels on the device, and the kernels' VOXEL_FORMAT code for each.
#: float16 halves and unorm8 quarters the bytes the compositing kernel streams, at a
#: quantisation error of about 2**-11 relative and 1/510 absolute. palette8 stores an RGB
#: voxel in two bytes as unorm8 does a gray one: its opacity as an 8-bit unorm and its colour
#: as the index of the nearest of 256 colours along the transfer function's colour curve
#: (:class:`~shearwarp_cl.transfer.ColorPalette`), made from the data values, so only where
#: the voxels come straight from them (not resampled ones).
VOXEL_PRECISIONS = {"float32": 0, "float16": 1, "unorm8": 2, "palette8": 3}


#: Below this ``min_voxel_opacity`` "auto" storage keeps float32: voxels that faint would lose
#: more than a fifth of their opacity to 8-bit rounding (1/510 of error on 0.01).
AUTO_UNORM8_MIN_OPACITY = 0.01

#: "auto" stores RGB voxels through the palette where its colour error
#: (:attr:`~shearwarp_cl.transfer.ColorPalette.max_error`) is within the 1/510 that unorm8's
#: rounding gives a premultiplied channel (and the bound's float32 allowance, 2**-22): any
#: colour curve whose channels change by at most 1 in all (every preset's does).
AUTO_PALETTE_MAX_ERROR = 1.0 / 510.0 + 2.0**-22


def validate_precision(precision, min_voxel_opacity=None, palette=None) -> str:
    """A storage precision; ``"auto"`` (needs ``min_voxel_opacity``) picks 8-bit records --
    4 bytes a shaded voxel as VolPack's: "unorm8" for gray, "palette8" for colour where
    ``palette`` (the :class:`~shearwarp_cl.transfer.ColorPalette` the voxels can be stored
    through; None where they cannot) errs by at most :data:`AUTO_PALETTE_MAX_ERROR` -- unless
    voxels fainter than :data:`AUTO_UNORM8_MIN_OPACITY` are stored, where it keeps
    "float32"."""
    if precision == "auto" and min_voxel_opacity is not None:
        if min_voxel_opacity < AUTO_UNORM8_MIN_OPACITY:
            return "float32"
        if (palette is not None and palette.channels == 3
                and palette.max_error <= AUTO_PALETTE_MAX_ERROR):
            return "palette8"
        return "unorm8"
    if precision not in VOXEL_PRECISIONS:
        raise InputError(f"voxel_precision={precision!r} is not a storage precision; use one of "
                         f"auto, {', '.join(VOXEL_PRECISIONS)}")
    return precision


#: NumPy dtype of one stored component at each precision.
PACKED_DTYPES = {"float32": np.dtype(np.float32), "float16": np.dtype(np.float16),
                 "unorm8": np.dtype(np.uint8), "palette8": np.dtype(np.uint8)}


def unpack_voxels(voxels: np.ndarray) -> np.ndarray:
    """Voxels as float32 values: unorm8 (uint8) read as ``q / 255``, float16 widened, float32
    and float64 as they are (rounded to float32)."""
    if voxels.dtype == np.uint8:
        return voxels.astype(np.float32) * np.float32(1.0 / 255.0)
    return np.asarray(voxels, dtype=np.float32)


def pack_voxels(voxels: np.ndarray, precision: str) -> np.ndarray:
    """Classified voxels ``(..., C + 1)`` as stored at ``precision``.

    ``voxels`` may be float (float32 or float64) or already packed at some precision (uint8
    unorm8 or float16, as :func:`shearwarp_cl.rle.encode_axis` hands them out): voxels already
    at ``precision`` come back as they are (no copy when contiguous), others are read as
    their values (:func:`unpack_voxels`) and stored again.
    """
    if validate_precision(precision) == "palette8":
        raise InputError("palette8 records are made from the data values, not from classified "
                         "voxels: encode a ClassifiedVolume that has a palette "
                         "(classify_volume's), or store these at unorm8")
    target = PACKED_DTYPES[precision]
    if voxels.dtype == target:
        return np.ascontiguousarray(voxels)
    if voxels.dtype == np.uint8 or voxels.dtype == np.float16:
        voxels = unpack_voxels(voxels)
    if precision == "float32":
        return np.ascontiguousarray(voxels, dtype=np.float32)
    if precision == "float16":
        return np.ascontiguousarray(voxels, dtype=np.float16)
    return np.ascontiguousarray(unorm8(voxels))


def stored_voxel_values(voxels: np.ndarray, precision: str) -> np.ndarray:
    """What a kernel reads back from ``pack_voxels(voxels, precision)``, as float32."""
    return unpack_voxels(pack_voxels(voxels, precision))


def require_palette(palette) -> None:
    """Refuse palette8 storage where the voxels have no ``palette`` (None: resampled ones)."""
    if palette is None:
        raise InputError("voxel_precision='palette8' stores the data values' palette indices, "
                         "and slice_interpolation or intermediate_scale above 1 resample the "
                         "voxels: use 'unorm8' (or 'auto') with them")


def pack_palette_records(index: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """palette8 records ``(..., 2)`` uint8: the palette index, then the opacity as an 8-bit
    unorm (``rint(alpha * 255)``, as unorm8 stores it)."""
    records = np.empty(index.shape + (2,), np.uint8)
    records[..., 0] = index
    records[..., 1] = unorm8(alpha)
    return records


def palette_voxel_values(records: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """What a kernel reads from palette8 ``records`` ``(..., 2)`` with the palette's
    ``colors`` ``(256, C)``: float32 ``(..., C + 1)``, the entry's colour times the opacity
    ``q / 255``, then the opacity -- operation for operation the kernels' decode."""
    alpha = records[..., 1].astype(np.float32) * np.float32(1.0 / 255.0)
    colors = np.asarray(colors, np.float32)
    values = np.empty(records.shape[:-1] + (colors.shape[1] + 1,), np.float32)
    np.multiply(colors[records[..., 0]], alpha[..., None], out=values[..., :-1])
    values[..., -1] = alpha
    return values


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


class ClassifiedVolume:
    """Classified voxels, indexed ``[z, y, x]`` like the volume.

    Either held as arrays (the NumPy definition, :func:`classify_volume` without a runtime,
    and resampled volumes), or backed by a :class:`~shearwarp_cl.preprocess.
    DevicePreprocessor` that keeps only the raw volume on the device: its encodings are then
    built there straight from the raw voxels (:func:`shearwarp_cl.rle.encode_axis`), and the
    dense arrays below are computed only if something asks for them.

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
        Seconds spent: ``gradients``, ``classification`` and ``normals`` on the NumPy path;
        on the device, ``build_preprocess``, ``upload_volume`` and ``gradients`` (see
        :class:`~shearwarp_cl.preprocess.DevicePreprocessor`), and ``dense`` if the dense
        arrays were asked for. There classification and normals are part of each encoding's
        time (:attr:`shearwarp_cl.rle.RunLengthVolume.build_seconds`).
    device : DevicePreprocessor or None
    palette : ColorPalette or None
        The transfer function's palette, where the voxels come straight from the data values
        (``data``, the raw volume, kept for their palette indices): None for resampled ones,
        which cannot be stored as palette8.
    """

    def __init__(self, voxels=None, normals=None, normal_bits=None, spacing=(1.0, 1.0, 1.0),
                 timings=None, *, device=None, palette=None, data=None):
        if voxels is None and device is None:
            raise InputError("ClassifiedVolume needs its voxels or a device preprocessor")
        self._voxels = voxels
        self._normals = normals
        self.normal_bits = normal_bits
        self.spacing = tuple(spacing)
        self.timings = {} if timings is None else timings
        self.device = device
        if (palette is None) != (data is None):
            raise InputError("ClassifiedVolume needs both a palette and the data it indexes, "
                             "or neither")
        self.palette = palette
        self._data = data
        self._palette_index = None
        if device is not None:
            self._shape, self._channels = tuple(device.shape), device.channels
        else:
            self._shape, self._channels = tuple(voxels.shape[:3]), voxels.shape[-1] - 1

    def _materialize(self) -> None:
        start = time.perf_counter()
        self._voxels, self._normals = self.device.dense()
        self.timings["dense"] = time.perf_counter() - start

    @property
    def voxels(self) -> np.ndarray:
        if self._voxels is None:
            self._materialize()
        return self._voxels

    @property
    def normals(self) -> np.ndarray | None:
        if self.normal_bits is None:
            return None
        if self._normals is None and self.device is not None:
            self._materialize()
        return self._normals

    @property
    def channels(self) -> int:
        return self._channels

    @property
    def shape(self) -> tuple:
        return self._shape

    @property
    def opacity(self) -> np.ndarray:
        return self.voxels[..., -1]

    @property
    def palette_index(self) -> np.ndarray:
        """uint8 ``[z, y, x]``: every voxel's palette index (computed on first use)."""
        require_palette(self.palette)
        if self._palette_index is None:
            self._palette_index = self.palette.index(self._data)
        return self._palette_index

    def stored_values(self, precision: str) -> np.ndarray:
        """float32 ``(nz, ny, nx, C + 1)``: the voxels as the kernels read them back when
        stored at ``precision``."""
        if validate_precision(precision) == "palette8":
            records = pack_palette_records(self.palette_index, self.opacity)
            return palette_voxel_values(records, self.palette.colors)
        return stored_voxel_values(self.voxels, precision)

    def stored(self, min_voxel_opacity: float) -> np.ndarray:
        """Boolean ``[z, y, x]`` mask of the voxels above ``min_voxel_opacity``.

        Compared in float32, the opacities' own precision, so that every consumer (the
        encoding, the golden oracle) draws the line through the same voxels.
        """
        return self.opacity > np.float32(min_voxel_opacity)


def classify_volume(volume: Volume, transfer_function: TransferFunction,
                    shading: Shading | None = None, *, runtime=None,
                    reuse: DevicePreprocessor | None = None) -> ClassifiedVolume:
    """Classify ``volume`` with ``transfer_function`` and, when ``shading`` is given, quantise
    its normals. See :class:`ClassifiedVolume` for the result's layout.

    Without ``runtime`` this is the NumPy definition, computed at once (the golden oracle and
    the tests use it). With a :class:`~shearwarp_cl.device.Runtime` the raw volume goes to
    that device and the result is computed there, lazily, by the same arithmetic
    (:mod:`shearwarp_cl.preprocess`). ``reuse``, the device preprocessor of an earlier
    classification of the same ``volume`` and ``shading`` on that device (another transfer
    function's ``ClassifiedVolume.device``), lends its raw volume there: only the new transfer
    function's tables are uploaded.
    """
    check_scene(volume, transfer_function, shading)
    bits = None if shading is None else shading.normal_bits
    if runtime is not None:
        if (reuse is not None and reuse.runtime is runtime and reuse.normal_bits == bits
                and reuse.shape == volume.shape):
            device = reuse.with_transfer_function(transfer_function)
        else:
            device = DevicePreprocessor(runtime, volume.data, volume.spacing, transfer_function,
                                        bits)
        return ClassifiedVolume(normal_bits=bits, spacing=volume.spacing,
                                timings=dict(device.timings), device=device,
                                palette=transfer_function.palette, data=volume.data)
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
    return ClassifiedVolume(voxels=voxels, normals=normals, normal_bits=bits,
                            spacing=tuple(volume.spacing), timings=timings,
                            palette=transfer_function.palette, data=volume.data)
