"""Host side of the compositing stage: one run-length encoding on the device, one launch a frame.

The kernel (``kernels/composite_parallel.cl``) gives each intermediate-image scanline to its
own work-item; this module owns the device copy of an encoding and the per-frame tables
(slice shifts and weights, the shading table, the opacity-correction table).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .classify import VOXEL_PRECISIONS, pack_voxels, validate_precision
from .factor import ViewFactorization
from .rle import RunLengthVolume

__all__ = ["Compositor", "CompositeResult", "correction_table", "CORRECTION_SIZE"]

#: Intervals of the opacity-correction table; linear interpolation in it is exact to ~1e-7.
CORRECTION_SIZE = 1024


def correction_table(path_length: float, size: int = CORRECTION_SIZE) -> np.ndarray:
    """``alpha' / alpha`` at ``alpha = 0, 1/size, ..., 1`` for a ray crossing ``path_length``
    voxel-index units per slice, where ``alpha' = 1 - (1 - alpha) ** path_length``.

    Tabulating the ratio instead of ``alpha'`` keeps colour and opacity scaled alike and is
    smooth at 0, where the ratio tends to ``path_length``.
    """
    alpha = np.linspace(0.0, 1.0, size + 1)
    ratio = np.empty_like(alpha)
    ratio[0] = path_length
    # -expm1(p * log1p(-a)) is 1 - (1 - a) ** p without cancellation for small a.
    with np.errstate(divide="ignore"):
        ratio[1:] = -np.expm1(path_length * np.log1p(-alpha[1:])) / alpha[1:]
    return ratio.astype(np.float32)


@dataclass
class CompositeResult:
    """The device intermediate image of one frame and the event that produced it."""

    image: object          # cl.Buffer of width * height pixels (float2 or float4)
    size: tuple            # (width, height)
    channels: int
    event: object


class Compositor:
    """Composites frames from one :class:`~shearwarp_cl.rle.RunLengthVolume` on one device.

    Parameters
    ----------
    runtime : shearwarp_cl.device.Runtime
    encoding : RunLengthVolume
    skip_runs, skip_opaque : bool
        Step over transparent voxel runs / opaque intermediate pixels. Turning them off gives
        the same image more slowly; benchmarks measure what each buys.
    voxel_precision : {"float32", "float16", "unorm8"}
        How the classified voxels are stored on the device (see
        :data:`shearwarp_cl.classify.VOXEL_PRECISIONS`).
    """

    def __init__(self, runtime, encoding: RunLengthVolume, *, skip_runs=True, skip_opaque=True,
                 voxel_precision="float32"):
        self.runtime = runtime
        self.encoding = encoding
        self.channels = encoding.channels
        self.shaded = encoding.normals is not None
        self.rows = runtime.rows_per_item()
        upload = runtime.upload
        self._runs = upload(encoding.run_lengths, "the run lengths")
        self._run_offsets = upload(encoding.run_offsets, "the run offsets")
        self._voxel_offsets = upload(encoding.voxel_offsets, "the voxel offsets")
        self.voxel_precision = validate_precision(voxel_precision)
        self._voxels = upload(pack_voxels(encoding.voxels, voxel_precision), "the classified voxels")
        normals = encoding.normals if self.shaded else np.zeros(1, np.uint16)
        self._normals = upload(normals, "the normal codes")
        #: Bytes of the encoding as stored on the device (voxels at their storage precision).
        self.device_bytes = int(sum(b.size for b in (self._runs, self._run_offsets,
                                                     self._voxel_offsets, self._voxels, self._normals)))
        self._kernel = runtime.kernel(
            "composite_parallel.cl", "composite", CHANNELS=self.channels, SHADED=self.shaded,
            SKIP_RUNS=skip_runs, SKIP_OPAQUE=skip_opaque, CORRECTION_SIZE=CORRECTION_SIZE,
            ROWS=self.rows, VOXEL_FORMAT=VOXEL_PRECISIONS[self.voxel_precision])
        self._image = None
        self._image_size = None

    def _image_buffers(self, width, height):
        import pyopencl as cl

        if self._image_size != (width, height):
            pixel_bytes = 4 * (self.channels + 1)
            self.runtime.check_allocation(width * height * pixel_bytes, "the intermediate image")
            self._image = cl.Buffer(self.runtime.context, cl.mem_flags.READ_WRITE,
                                    width * height * pixel_bytes)
            self._skip = cl.Buffer(self.runtime.context, cl.mem_flags.READ_WRITE,
                                   (width + 1) * height * 4)
            self._image_size = (width, height)
        return self._image, self._skip

    def composite(self, view: ViewFactorization, shade_table=None, *,
                  max_ray_opacity: float) -> CompositeResult:
        """Enqueue one frame's compositing; returns without waiting for it."""
        if view.axis != self.encoding.axis:
            raise ValueError("the view's principal axis does not match this encoding")
        width, height = view.intermediate_size
        image, skip = self._image_buffers(width, height)
        shift, frac = view.slice_tables()
        if self.shaded:
            shade = np.ascontiguousarray(np.stack(shade_table, axis=1), dtype=np.float32)
        else:
            shade = np.zeros((1, 2), np.float32)
        per_frame = [self.runtime.upload(a, "the frame's tables") for a in (
            shade, shift, frac, correction_table(view.path_length))]
        ni, nj, nk = view.counts
        local = self.runtime.local_size("composite")
        event = self._kernel(
            self.runtime.queue, self.runtime.launch_size((-(-height // self.rows),), local), local,
            self._runs, self._run_offsets, self._voxel_offsets, self._voxels, self._normals,
            *per_frame,
            np.int32(ni), np.int32(nj), np.int32(nk),
            np.int32(view.k_first), np.int32(view.k_step),
            np.int32(width), np.int32(height), np.float32(max_ray_opacity),
            image, skip)
        return CompositeResult(image=image, size=(width, height), channels=self.channels, event=event)

    def read_intermediate(self, result: CompositeResult) -> np.ndarray:
        """The intermediate image as a ``[height, width, C + 1]`` float32 array (for tests)."""
        import pyopencl as cl

        width, height = result.size
        out = np.empty((height, width, result.channels + 1), dtype=np.float32)
        cl.enqueue_copy(self.runtime.queue, out, result.image, wait_for=[result.event])
        return out
