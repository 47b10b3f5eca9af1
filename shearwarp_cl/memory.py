"""Host memory: what this process can still take, and what a render will need, checked up front.

A render that outgrows memory should be refused in a second with the knob to turn, not after
minutes of swapping or an out-of-memory kill. The estimates are measured models of the host
stages' peak allocations (``tracemalloc`` over the classification, resampling and encoding of
a 64³ volume), in bytes per voxel; they err on the large side.

Nothing here imports another stage of the renderer: the estimates take shapes and flags.
"""

from __future__ import annotations

import math
import os
import resource

from .errors import InputError

__all__ = ["available_bytes", "check_fits", "preprocessing_bytes", "frame_bytes",
           "volume_bytes", "describe_bytes"]

#: Peak bytes per voxel of classification beyond the volume itself: per byte of a classified
#: voxel record (float32 colour and opacity), and the gradients and normals of a shaded
#: (or gradient-opacity) scene. Measured 34 B (gray, shaded) and 18 B (gray, unshaded).
_CLASSIFY_PER_RECORD_BYTE = 1.25
_CLASSIFY_GRADIENTS = 24
_CLASSIFY_PLAIN = 8
#: Bytes per voxel the classification keeps: the records and 16-bit normal codes (measured
#: 14 and 8 for gray shaded and unshaded, before the normal-code cache), plus, shaded, the
#: device's cache of every voxel's code (preprocess.NormalCodeCache: 2 bytes, by its size).
_KEPT_NORMALS = 6 + 2
#: Peak bytes per *resampled* voxel of upsampling and encoding (in-between slices, finer
#: slices): per record byte, and the interpolated normal vectors of a shaded scene. Measured
#: 62 B (gray, shaded) and 36 B (gray, unshaded) per fine voxel.
_UPSAMPLE_PER_RECORD_BYTE = 4.5
_UPSAMPLE_NORMALS = 26
#: Peak bytes per voxel of one run-length encoding without resampling (measured 6 B).
_ENCODE = 6
#: Fixed bytes of the tables: normal and shade tables of 2**14 entries (shaded), lookup
#: tables (always).
_TABLES_SHADED = 4 << 20
_TABLES = 1 << 20
#: Headroom over the measured models.
_MARGIN = 1.15
#: Bytes per pixel of a float32 RGBA frame.
_FRAME_PIXEL = 16


def describe_bytes(nbytes: float) -> str:
    """``nbytes`` as a short human figure: ``"6.9 GB"``, ``"310 MB"``."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= scale:
            value = nbytes / scale
            return f"{value:.1f} {unit}" if value < 100 else f"{value:.0f} {unit}"
    return f"{int(nbytes)} B"


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _address_space_left() -> int | None:
    """What RLIMIT_AS still allows this process to map, or None without a limit."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    used = 0
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    used = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    return max(0, soft - used)


def available_bytes() -> int | None:
    """Bytes of host memory this process can still allocate: the system's available memory
    (``MemAvailable``), or less where an address-space limit (``ulimit -v``) is lower. None
    when neither can be read (the checks then pass)."""
    limits = [v for v in (_meminfo_available(), _address_space_left()) if v is not None]
    return min(limits) if limits else None


def check_fits(nbytes: float, what: str, fix: str) -> None:
    """Raise :class:`InputError` when ``nbytes`` will not fit in :func:`available_bytes`.

    Parameters
    ----------
    nbytes : float
        Estimated peak bytes.
    what : str
        What needs them, e.g. ``"slice_interpolation=4 on a 256x256x113 volume"``.
    fix : str
        The knob to turn, e.g. ``"use slice_interpolation=2 or 1"``.
    """
    free = available_bytes()
    if free is not None and nbytes > free:
        raise InputError(f"{what} needs about {describe_bytes(nbytes)} of memory, more than the "
                         f"{describe_bytes(free)} available; {fix}")


def volume_bytes(shape, itemsize: int) -> int:
    """Bytes of a voxel array of ``shape`` and ``itemsize``."""
    return math.prod(int(n) for n in shape) * int(itemsize)


def preprocessing_bytes(shape, channels: int, shaded: bool, factors=(1, 1, 1)) -> int:
    """Peak host bytes of classifying a volume of ``shape`` and encoding one axis.

    Parameters
    ----------
    shape : tuple of 3 int
        ``(nz, ny, nx)``.
    channels : int
        Colour channels of the transfer function (1 gray, 3 RGB).
    shaded : bool
        Whether gradients and normals are computed (shading or gradient opacity).
    factors : tuple of 3 int
        Upsampling ``(fx, fy, fz)`` of :func:`shearwarp_cl.resample.upsampling_factors`
        (``slice_interpolation`` along the principal axis, ``intermediate_scale`` across).
    """
    n = math.prod(int(s) for s in shape)
    record = 4 * (int(channels) + 1)
    classify = n * (_CLASSIFY_PER_RECORD_BYTE * record
                    + (_CLASSIFY_GRADIENTS if shaded else _CLASSIFY_PLAIN))
    kept = n * (record + (_KEPT_NORMALS if shaded else 0))
    tables = _TABLES_SHADED if shaded else _TABLES
    if tuple(factors) == (1, 1, 1):
        return int(_MARGIN * max(classify, kept + n * _ENCODE) + tables)
    # One zero voxel at each end of every upsampled axis, then (n - 1) * f + 1 samples.
    fine = 1
    for count, f in zip(shape[::-1], factors):
        padded = int(count) + (2 if f > 1 else 0)
        fine *= (padded - 1) * int(f) + 1 if padded > 1 else 1
    upsample = fine * (_UPSAMPLE_PER_RECORD_BYTE * record
                       + (_UPSAMPLE_NORMALS if shaded else 0))
    return int(_MARGIN * max(classify, kept + upsample) + tables)


def frame_bytes(size) -> int:
    """Host bytes of one float32 RGBA frame of ``size`` ``(W, H)``."""
    width, height = (int(s) for s in size)
    return width * height * _FRAME_PIXEL


def check_render(shape, channels: int, shaded: bool, slice_interpolation: int = 1,
                 intermediate_scale: int = 1, size=None) -> None:
    """Refuse, before anything is built, a render whose host memory will not fit.

    Parameters
    ----------
    shape : tuple of 3 int
        Volume ``(nz, ny, nx)``.
    channels : int
        1 (gray) or 3 (RGB) transfer function.
    shaded : bool
        Whether gradients and normals are computed.
    slice_interpolation, intermediate_scale : int
        The renderer's knobs; the estimate takes the principal axis that costs most.
    size : tuple of 2 int, optional
        ``(W, H)`` of the frame, when known.

    Raises
    ------
    InputError
        Naming the knobs in play, the estimate and what is available.
    """
    worst = 0
    for axis in range(3):
        factors = [int(intermediate_scale)] * 3
        factors[axis] = int(slice_interpolation)
        worst = max(worst, preprocessing_bytes(shape, channels, shaded, factors))
    need = worst + (frame_bytes(size) if size is not None else 0)
    shape_text = "x".join(str(int(n)) for n in shape)
    knobs = [f"{name}={value}" for name, value in (("slice_interpolation", slice_interpolation),
                                                     ("intermediate_scale", intermediate_scale))
             if value != 1]
    what = f"rendering the {shape_text} volume"
    if knobs:
        what += " with " + " and ".join(knobs)
        fix = f"lower {' or '.join(k.split('=')[0] for k in knobs)}, or crop the volume"
    else:
        fix = "crop or downsample the volume"
    if size is not None:
        width, height = (int(s) for s in size)
        what += f" at {width}x{height}"
        if frame_bytes(size) > worst:
            fix = "render a smaller image size (or tiles of it)"
    check_fits(need, what, fix)
