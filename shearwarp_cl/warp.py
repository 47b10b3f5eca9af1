"""Host side of the warp stage: intermediate image -> final premultiplied RGBA image.

``kernels/warp.cl`` inverts the factorization's 2-D affine warp per output pixel and samples
the intermediate image bilinearly, zero outside it, then composites over the background.
"""

from __future__ import annotations

import numpy as np

from .composite import padded_global_size
from .errors import InputError

__all__ = ["Warper", "inverse_affine", "validate_background"]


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


class Warper:
    """Launches the warp kernel on one device for intermediate images of ``channels``."""

    def __init__(self, runtime, channels: int):
        self.runtime = runtime
        self.channels = channels
        self._kernel = runtime.kernel("warp.cl", "warp", CHANNELS=channels)
        self._out = None
        self._out_size = None

    def warp(self, intermediate, warp_matrix, size, background, wait_for=None):
        """Enqueue the warp of ``intermediate`` (a CompositeResult) to an image of ``size``
        ``(W, H)``; returns ``(device buffer, event)``."""
        import pyopencl as cl
        from pyopencl import cltypes

        width, height = size
        if self._out_size != (width, height):
            self.runtime.check_allocation(width * height * 16, "the output image")
            self._out = cl.Buffer(self.runtime.context, cl.mem_flags.WRITE_ONLY, width * height * 16)
            self._out_size = (width, height)
        inv = inverse_affine(warp_matrix).ravel()
        inverse = cltypes.make_float8(*inv, 0.0, 0.0)
        bg = cltypes.make_float4(*[float(b) for b in background])
        iw, ih = intermediate.size
        local = self.runtime.local_size("warp")
        event = self._kernel(
            self.runtime.queue, padded_global_size((width, height), local), local,
            intermediate.image, np.int32(iw), np.int32(ih), inverse, bg,
            np.int32(width), np.int32(height), self._out,
            wait_for=wait_for)
        return self._out, event

    def read(self, buffer, size, event) -> np.ndarray:
        import pyopencl as cl

        width, height = size
        out = np.empty((height, width, 4), dtype=np.float32)
        cl.enqueue_copy(self.runtime.queue, out, buffer, wait_for=[event])
        return out
