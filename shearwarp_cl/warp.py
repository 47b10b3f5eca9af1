"""Host side of the warp stage: intermediate image -> final premultiplied RGBA image.

``kernels/warp.cl`` inverts the factorization's 2-D affine warp per output pixel and samples
the intermediate image bilinearly, zero outside it, then composites over the background.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["Warper", "check_out_array", "inverse_affine", "validate_background"]


def inverse_affine(warp) -> np.ndarray:
    """The 2x3 inverse of a 2x3 affine map ``(x, y, 1) -> (u, v)``."""
    warp = np.asarray(warp, dtype=np.float64)
    linear = np.linalg.inv(warp[:, :2])
    return np.concatenate([linear, (-linear @ warp[:, 2])[:, None]], axis=1)


def validate_background(background) -> np.ndarray:
    """A background as premultiplied RGBA float32: 1 (gray), 3 (opaque RGB) or 4 values."""
    try:
        values = np.array(background, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise InputError(f"background {background!r} must be 1, 3 or 4 numbers in [0, 1]") from None
    if values.size == 1:
        values = np.array([values[0]] * 3 + [1.0])
    elif values.size == 3:
        values = np.append(values, 1.0)
    if values.size != 4 or not np.all(np.isfinite(values)) or values.min() < 0 or values.max() > 1:
        raise InputError(f"background {background!r} must be 1, 3 or 4 numbers in [0, 1]")
    # Given as straight colour and alpha; the warp needs premultiplied.
    values[:3] *= values[3]
    return values.astype(np.float32)


def check_out_array(out, size) -> None:
    """Check an array a frame of ``size`` ``(W, H)`` is to be written into."""
    width, height = size
    if not (isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == (height, width, 4)
            and out.flags.c_contiguous and out.flags.writeable):
        shape = getattr(out, "shape", None)
        raise InputError(f"out must be a writable C-contiguous float32 array of shape "
                         f"({height}, {width}, 4), not {type(out).__name__} {shape}; "
                         "np.empty((H, W, 4), np.float32) makes one")


class Warper:
    """Launches the warp kernel on one device for intermediate images of ``channels``."""

    def __init__(self, runtime, channels: int):
        self.runtime = runtime
        self.channels = channels
        self.row_loop = runtime.is_cpu
        self._kernel = runtime.kernel("warp.cl", "warp", CHANNELS=channels, ROW_LOOP=self.row_loop)

    def warp(self, intermediate, warp_matrix, size, background, wait_for=None, out=None):
        """Warp ``intermediate`` (a CompositeResult) to a float32 ``[H, W, 4]`` image of
        ``size`` ``(W, H)``, waiting for ``wait_for`` events first; returns ``(image, event)``.
        ``out``, when given, is the array to fill (validated by the caller).

        The kernel writes straight into the returned array's memory (a USE_HOST_PTR buffer):
        zero-copy on CPU devices, and one transfer back on the final map elsewhere.
        """
        import pyopencl as cl
        from pyopencl import cltypes

        width, height = size
        self.runtime.check_allocation(width * height * 16, "the output image")
        image = np.empty((height, width, 4), dtype=np.float32) if out is None else out
        out = cl.Buffer(self.runtime.context, cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR,
                        hostbuf=image)
        inv = inverse_affine(warp_matrix).ravel()
        inverse = cltypes.make_float8(*inv, 0.0, 0.0)
        bg = cltypes.make_float4(*[float(b) for b in background])
        iw, ih = intermediate.size
        global_size = (height,) if self.row_loop else (width, height)
        event = self._kernel(
            self.runtime.queue, global_size, None,
            intermediate.image, np.int32(iw), np.int32(ih), inverse, bg,
            np.int32(width), np.int32(height), out,
            wait_for=wait_for)
        # Mapping synchronises the host copy with what the kernel wrote.
        mapped, _ = cl.enqueue_map_buffer(self.runtime.queue, out, cl.map_flags.READ, 0,
                                          image.shape, image.dtype, wait_for=[event], is_blocking=True)
        mapped.base.release()
        return image, event
