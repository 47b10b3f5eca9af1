"""The unclassified volume on the device, for fast classification (``classification="octree"``).

Lacroute & Levoy's third renderer: instead of a classified, run-length encoded volume per
transfer function, keep the raw volume and classify on the fly. :class:`OctreeSource` holds:

* per volume: the raw voxels in their own dtype (the device copy
  :class:`~shearwarp_cl.preprocess.DevicePreprocessor` made), read by the compositing kernel
  with each principal axis's strides, with no per-axis copy: a copy would not pay, the
  octree / RLE ratio on the CT head being 1.75 along z (contiguous), 1.78 and 1.77 along x
  and y; when shaded, the normal codes quantised once, each stored beside its voxel's value
  (one cache line serves both; on this loaded 2-core machine the gain on the CT head was
  within the noise, 0-20 %); the gradient magnitudes (only once a transfer function uses
  them) and the min-max octree over the classification inputs (:mod:`shearwarp_cl.octree`);
* per transfer function: its lookup tables on the device and, through the octree's
  summed-area table, which base nodes are transparent everywhere;
* per principal axis used (built on first use after each transfer function): the stretches
  ``[i0, i1)`` of every node row that may hold a visible voxel.

:meth:`OctreeSource.set_transfer_function` replaces only the per-transfer-function parts:
the volume, its normals and its octree stay on the device.
"""

from __future__ import annotations

import time

import numpy as np

from .errors import InputError
from .octree import MinMaxOctree, node_transparency, occupied_node_rows, stretch_lists
from .preprocess import DevicePreprocessor, _points
from .transfer import TransferFunction
from .volume import PERMUTATIONS

__all__ = ["OctreeSource", "stretch_buffer_layout", "transfer_tables"]

#: Node answers kept per transfer function (an editor going back and forth between a few).
NODE_ANSWERS_KEPT = 8

#: Ints before the node rows' offsets in a stretch buffer (kernels/source_volume.h).
SOURCE_HEADER = 8
#: Floats before the tables in the transfer-function buffer (kernels/source_volume.h).
CLASS_HEADER = 4

# Raw volume dtype -> (OpenCL type, LUT bias, or None for float data: interpolated).
_VALUE_TYPES = {np.dtype(np.uint8): ("uchar", 0), np.dtype(np.uint16): ("ushort", 0),
                np.dtype(np.int16): ("short", 32768), np.dtype(np.float32): ("float", None)}


def stretch_buffer_layout(axis: int, shape, base: int, offsets: np.ndarray,
                          stretches: np.ndarray) -> np.ndarray:
    """The int32 stretch buffer the kernel reads (kernels/source_volume.h): header, node-row
    offsets, then the stretches as pairs.

    Parameters
    ----------
    axis : int
        Principal axis (0 = x, 1 = y, 2 = z).
    shape : (nz, ny, nx)
    base : int
        Base node edge in voxels, a power of two.
    offsets : int32 ``(nk_b * nj_b + 1,)``
        Node row ``(k // base) * nj_b + (j // base)`` owns stretches ``offsets[r]:offsets[r+1]``.
    stretches : int32 ``(M, 2)``
        Half-open voxel ranges ``[i0, i1)`` along the scanline axis.
    """
    nz, ny, nx = shape
    ai, aj, ak = PERMUTATIONS[axis]
    strides = (1, nx, nx * ny)
    nj_b = -(-(nx, ny, nz)[aj] // base)
    start = SOURCE_HEADER + offsets.size
    start += start % 2  # int2 records are 8-byte aligned
    out = np.zeros(start + 2 * max(stretches.shape[0], 1), np.int32)
    out[:SOURCE_HEADER] = (strides[ai], strides[aj], strides[ak], nj_b, SOURCE_HEADER, start, 0, 0)
    out[SOURCE_HEADER:SOURCE_HEADER + offsets.size] = offsets
    out[start:start + stretches.size] = stretches.reshape(-1)
    return out


def value_range(data: np.ndarray) -> tuple[int, int]:
    """The smallest and largest value of integer ``data`` (the rows of the lookup table the
    kernel can reach)."""
    return int(data.min()), int(data.max())


def transfer_tables(transfer_function: TransferFunction, dtype, min_voxel_opacity: float,
                    values=None):
    """The float32 transfer-function buffer of kernels/source_volume.h for raw data of
    ``dtype``: a header (threshold and point counts), then the classified voxel per value
    (integer data) or the control points (float data), then the gradient-opacity points.

    ``values`` ``(lo, hi)``, integer data: tabulate only those values (entry ``v - lo``), so a
    transfer-function change costs the volume's value range, not the type's 65536 entries.
    The entries are :meth:`~shearwarp_cl.transfer.TransferFunction.opacity_table`'s and
    ``color_table``'s (the same float64 interpolation, rounded to float32).
    """
    tf = transfer_function
    dtype = np.dtype(dtype)
    channels = tf.channels
    colors = np.array([c for _, c in tf.color_points], np.float64)
    gradient = tf.gradient_opacity_points
    header = np.zeros(CLASS_HEADER, np.float64)
    header[0] = np.float32(min_voxel_opacity)
    if _VALUE_TYPES[dtype][1] is not None:
        if values is None:
            info = np.iinfo(dtype)
            values = (int(info.min), int(info.max))
        points = np.arange(values[0], values[1] + 1, dtype=np.float64)
        opacity_x, opacity_y = zip(*tf.opacity_points)
        color_x = [v for v, _ in tf.color_points]
        opacity = np.interp(points, opacity_x, opacity_y).astype(np.float32)
        color = np.stack([np.interp(points, color_x, colors[:, ch]) for ch in range(channels)],
                         axis=-1).astype(np.float32)
        # Each entry the classified voxel, premultiplied in float32 as classify_volume does;
        # zero at or below the threshold unless gradient opacity scales it first.
        voxels = np.empty((opacity.size, channels + 1), np.float32)
        np.multiply(color, opacity[:, None], out=voxels[:, :channels])
        voxels[:, -1] = opacity
        if gradient is None:
            voxels[opacity <= np.float32(min_voxel_opacity)] = 0.0
        header[1] = opacity.size
        blocks = [voxels]
    else:
        opacity_x, opacity_y = zip(*tf.opacity_points)
        color_x = [v for v, _ in tf.color_points]
        header[1], header[2] = len(opacity_x), len(color_x)
        blocks = [_points(opacity_x, opacity_y)]
        blocks += [_points(color_x, colors[:, ch]) for ch in range(channels)]
    if gradient is not None:
        gx, gy = zip(*gradient)
        header[3] = len(gx)
        blocks.append(_points(gx, gy))
    return np.concatenate([header] + [np.asarray(b, np.float64).reshape(-1) for b in blocks]
                          ).astype(np.float32)


class OctreeSource:
    """The raw volume, its per-volume fields and one transfer function's answers on a device.

    Parameters
    ----------
    runtime : shearwarp_cl.device.Runtime
    volume : Volume
    transfer_function : TransferFunction
    normal_bits : int or None
        Bits of the normal codes (a shaded renderer); None: no normals are computed.
    min_voxel_opacity : float
        Voxels at or below it are transparent (zero), as the run-length path never stores them.
    base : int, optional
        Base node edge of the octree, a power of two (default: the octree's own choice, see
        :meth:`~shearwarp_cl.octree.MinMaxOctree.build`).

    Attributes
    ----------
    version : int
        Grows with each transfer function: a compositor rebinds its buffers when it changes.
    timings : dict of str to float
        Seconds of the last steps taken: ``upload_volume``, ``normals``, ``gradient_magnitude``,
        ``octree`` (per volume, when they ran) and ``tables``, ``nodes`` (per transfer
        function) and ``stretches_<axis>`` (per axis and transfer function).
    """

    def __init__(self, runtime, volume, transfer_function: TransferFunction, normal_bits,
                 min_voxel_opacity: float, base: int | None = None):
        self.runtime = runtime
        self.volume = volume
        self.shape = tuple(volume.shape)
        self._base = base
        self.min_voxel_opacity = float(min_voxel_opacity)
        self.normal_bits = normal_bits
        self.timings: dict[str, float] = {}
        dtype = np.dtype(volume.data.dtype)
        if dtype not in _VALUE_TYPES:
            raise InputError(f"volume dtype {dtype} cannot be classified on the fly; use uint8, "
                             "uint16, int16 or float32")
        self._value_type, bias = _VALUE_TYPES[dtype]
        # Integer data: a table row per value the volume holds, row 0 its smallest.
        self._value_range = value_range(volume.data) if bias is not None else None
        self._bias = -self._value_range[0] if bias is not None else None
        start = time.perf_counter()
        self._preprocessor = DevicePreprocessor(runtime, volume.data, volume.spacing,
                                                transfer_function, normal_bits)
        self.timings["upload_volume"] = time.perf_counter() - start
        self._placeholder = runtime.upload(np.zeros(4, np.float32), "a placeholder")
        self._voxels = self._preprocessor.data_buffer
        if normal_bits is not None:
            start = time.perf_counter()
            self._voxels = self._preprocessor.voxel_records()  # values beside normal codes
            runtime.queue.finish()
            self.timings["normals"] = time.perf_counter() - start
        self._magnitude = None      # (device buffer, host array until the octree has it)
        self.octree = None
        self._answers: dict = {}    # tf.key -> node transparency, the latest last
        self._axis_buffers: dict = {}  # axis -> (stretches, occupied rows) on the device
        self.version = 0
        self.set_transfer_function(transfer_function)

    # -- per transfer function ----------------------------------------------------------------

    def set_transfer_function(self, transfer_function: TransferFunction) -> None:
        """Use ``transfer_function`` from the next frame on: new device tables and node answers;
        the volume, its normals and its octree stay (gradient magnitudes are computed the first
        time a transfer function needs them). A change between gray and RGB changes
        :attr:`channels`, so compositors build their other kernel variant."""
        if not isinstance(transfer_function, TransferFunction):
            raise InputError(f"transfer_function must be a TransferFunction, not "
                             f"{type(transfer_function).__name__}")
        tf = transfer_function
        if tf.needs_gradient and self._magnitude is None:
            start = time.perf_counter()
            self._magnitude = self._preprocessor.gradient_magnitude()
            self.timings["gradient_magnitude"] = time.perf_counter() - start
            self.octree = None  # it must cover the gradient magnitude too
            self._answers = {}
        start = time.perf_counter()
        self._classes = self.runtime.upload(
            transfer_tables(tf, self.volume.data.dtype, self.min_voxel_opacity,
                            self._value_range),
            "the transfer function's tables")
        self.timings["tables"] = time.perf_counter() - start
        self.transfer_function = tf
        if self.octree is None:
            start = time.perf_counter()
            magnitude = self._magnitude[1] if self._magnitude is not None else None
            self.octree = MinMaxOctree.build(self.volume.data, gradient_magnitude=magnitude,
                                             base=self._base)
            self.timings["octree"] = time.perf_counter() - start
            if self._magnitude is not None:  # the host copy served the octree only
                self._magnitude = (self._magnitude[0], None)
        start = time.perf_counter()
        transparent = self._answers.pop(tf.key, None)
        if transparent is None:
            transparent = node_transparency(self.octree, tf, self.min_voxel_opacity)
        self._answers[tf.key] = transparent
        while len(self._answers) > NODE_ANSWERS_KEPT:
            del self._answers[next(iter(self._answers))]
        self._transparent = transparent
        self.timings["nodes"] = time.perf_counter() - start
        self._axis_buffers = {}
        self.version += 1

    @property
    def base(self) -> int:
        """The octree's base node edge in voxels."""
        return self.octree.base

    @property
    def transparent_fraction(self) -> float:
        """The share of base nodes the current transfer function makes transparent."""
        return float(self._transparent.mean())

    # -- what the compositing kernel reads ------------------------------------------------------

    @property
    def channels(self) -> int:
        return self.transfer_function.channels

    @property
    def shaded(self) -> bool:
        return self.normal_bits is not None

    @property
    def defines(self) -> dict:
        """The kernel's -D options for this source and transfer function."""
        return dict(SOURCE=1, VALUE_TYPE=self._value_type, LUT=int(self._bias is not None),
                    LUT_BIAS=self._bias if self._bias is not None else 0,
                    GRADIENT_OPACITY=int(self.transfer_function.needs_gradient),
                    NODE_SHIFT=self.octree.node_shift, VOXEL_FORMAT=0)

    def buffers(self, axis: int) -> tuple:
        """The kernel's five source arguments for principal ``axis``: stretches, the raw values
        (shaded: beside their normal codes), gradient magnitudes, the transfer function's
        tables and the slices' occupied rows (those of node rows with stretches)."""
        axis_buffers = self._axis_buffers.get(axis)
        if axis_buffers is None:
            start = time.perf_counter()
            offsets, lists = stretch_lists(self._transparent, axis, self.shape, self.base)
            stretches = self.runtime.upload(
                stretch_buffer_layout(axis, self.shape, self.base, offsets, lists),
                "the octree stretches")
            _, aj, ak = PERMUTATIONS[axis]
            size_xyz = self.shape[::-1]
            occupied = self.runtime.upload(
                occupied_node_rows(offsets, size_xyz[aj], size_xyz[ak], self.base),
                                           "the slices' occupied rows")
            axis_buffers = self._axis_buffers[axis] = (stretches, occupied)
            self.timings[f"stretches_{'xyz'[axis]}"] = time.perf_counter() - start
        magnitude = self._magnitude[0] if self._magnitude is not None else self._placeholder
        stretches, occupied = axis_buffers
        return (stretches, self._voxels, magnitude, self._classes, occupied)
