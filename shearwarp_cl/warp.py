"""Host side of the warp stage: intermediate image -> final premultiplied RGBA image.

``kernels/warp.cl`` inverts the factorization's 2-D affine warp per output pixel and samples
the intermediate image bilinearly, zero outside it, then composites over the background.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .frame import FrameRecords

__all__ = ["Warper", "OUTPUT_DTYPES", "OUTPUT_MODES", "check_out_array", "inverse_affine",
           "inverse_warp", "output_shape", "validate_background", "validate_dtype",
           "validate_mode"]

#: Output pixel types: float32 premultiplied RGBA in [0, 1], or 8-bit premultiplied RGBA
#: (each value rounded to the nearest of 0..255 by the warp kernel itself).
OUTPUT_DTYPES = ("float32", "uint8")


_OUTPUT_DTYPES = {name: np.dtype(name) for name in OUTPUT_DTYPES}

#: Output pixel layouts, named as PIL's image modes, and their values a pixel: premultiplied
#: RGBA; RGB, the premultiplied colour over the background (VolPack's VP_RGB); LA, luminance
#: and alpha, and L, luminance alone (VP_LUMINANCE), for frames whose transfer function is
#: gray. Fewer bytes a pixel for the warp to write: 8-bit 1024^2, CT head, L costs the warp
#: kernel 17 % less than RGBA; RGB and LA about the same as RGBA.
OUTPUT_MODES = {"RGBA": 4, "RGB": 3, "LA": 2, "L": 1}


def validate_dtype(dtype) -> np.dtype:
    """The output dtype asked for, as a NumPy dtype: float32 or uint8."""
    if isinstance(dtype, str) and dtype in _OUTPUT_DTYPES:  # every frame: the quick way
        return _OUTPUT_DTYPES[dtype]
    try:
        chosen = np.dtype(dtype)
    except TypeError:
        chosen = None
    if chosen is None or chosen.name not in OUTPUT_DTYPES:
        raise InputError(f"dtype={dtype!r} is not an output type; use 'float32' (the default) "
                         "or 'uint8' (8-bit premultiplied RGBA)")
    return chosen


def validate_mode(mode, channels: int) -> int:
    """The values a pixel of output ``mode`` holds (:data:`OUTPUT_MODES`), for a frame of
    ``channels`` colour channels (1 gray, 3 RGB): L and LA need a gray frame."""
    values = OUTPUT_MODES.get(mode) if isinstance(mode, str) else None
    if values is None:
        raise InputError(f"mode={mode!r} is not an output mode; use one of "
                         f"{', '.join(repr(m) for m in OUTPUT_MODES)} ('RGBA', the default: "
                         "premultiplied colour and alpha)")
    if values <= 2 and channels != 1:
        raise InputError(f"mode={mode!r} is for gray frames, and this transfer function has "
                         "colour; use 'RGBA' or 'RGB', or a gray transfer function")
    return values


def inverse_affine(warp) -> np.ndarray:
    """The 2x3 inverse of a 2x3 affine map ``(x, y, 1) -> (u, v)``."""
    return np.array(affine_inverse_values(warp)).reshape(2, 3)


def affine_inverse_values(warp) -> tuple:
    """:func:`inverse_affine` as six floats, row-major, of a 2x3 array or of its six values
    in a tuple (a parallel frame's, :class:`~shearwarp_cl.factor.ParallelView`: no NumPy)."""
    a, b, c, d, e, f = (warp if type(warp) is tuple
                        else np.asarray(warp, dtype=np.float64).ravel().tolist())
    det = a * e - b * d  # closed form: np.linalg.inv costs more than the rest of a frame's host work
    if det == 0.0:
        raise InputError("the warp is singular: the view collapses the intermediate image")
    ia, ib, id_, ie = e / det, -b / det, -d / det, a / det
    return (ia, ib, -(ia * c + ib * f), id_, ie, -(id_ * c + ie * f))


def inverse_warp(warp) -> np.ndarray:
    """The inverse of a warp: 2x3 for a 2x3 affine map (:func:`inverse_affine`); for a 3x3
    homography ``(x, y, 1) -> (u q, v q, q)`` the 3x3 map ``(u, v, 1) -> (x, y, 1) / q``, scaled
    so that its largest entry is 1 (only ratios matter; float32 keeps them best near 1) and
    its last row is positive where ``q`` is."""
    warp = np.asarray(warp, dtype=np.float64)
    if warp.shape != (3, 3):
        return inverse_affine(warp.reshape(2, 3))
    det = np.linalg.det(warp)
    if det == 0.0 or not np.isfinite(det):
        raise InputError("the warp is singular: the view collapses the intermediate image")
    inverse = np.linalg.inv(warp)
    return inverse / np.abs(inverse).max()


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


def output_shape(size, values: int = 4) -> tuple:
    """The array shape of a frame of ``size`` ``(W, H)``: ``(H, W)`` for one value a pixel
    (mode L, as PIL and OpenImageIO read a one-channel image), else ``(H, W, values)``."""
    width, height = size
    return (height, width) if values == 1 else (height, width, values)


def check_out_array(out, size, dtype=np.float32, values: int = 4) -> None:
    """Check an array a frame of ``size`` ``(W, H)``, ``dtype`` and ``values`` a pixel is to be
    written into."""
    dtype = np.dtype(dtype)
    shape = output_shape(size, values)
    if isinstance(out, np.ndarray) and out.dtype == dtype and out.shape == shape:
        if out.flags.c_contiguous and out.flags.writeable:
            return
        raise InputError(f"out, a {dtype.name} array of shape {shape}, must be C-contiguous and "
                         "writable (the warp writes it in place); np.empty(out.shape, out.dtype) "
                         "makes one")
    given = getattr(out, "shape", None)
    kind = getattr(out, "dtype", type(out).__name__)
    raise InputError(f"out must be a writable C-contiguous {dtype.name} array of shape "
                     f"{shape}, not {kind} {given}; np.empty({shape}, np.{dtype.name}) makes one")


#: Output pixels a row-loop step of the warp kernel on CPUs (``WARP_LANES`` of
#: ``kernels/warp.cl``): 8 against the scalar loop, warp kernel alone, CT head, interleaved,
#: 2-vCPU AVX-512 machine: gray 512^2 0.76 -> 0.51 ms, RGB 1024^2 4.6 -> 2.6 ms, same image
#: bit for bit; 16 lanes measured slower than 8 (0.56 / 3.3 ms), 4 in between. At 8 the
#: kernel also transposes a step's taps into lane vectors (its ``LANE_TAPS``), which halved
#: the gray warp's instructions (CT head 1024^2 L: 20.99 -> 10.31 M a frame).
WARP_LANES_CPU = 8
WARP_LANE_CHOICES = (1, 4, 8, 16)


class Warper:
    """Launches the warp kernel on one device for intermediate images of ``channels``.

    ``lanes`` is the pixels a row-loop step on a CPU (one of :data:`WARP_LANE_CHOICES`;
    default :data:`WARP_LANES_CPU`, 1 the scalar loop); GPUs warp one pixel a work-item.
    ``mode`` is the output pixel layout (:data:`OUTPUT_MODES`).
    """

    def __init__(self, runtime, channels: int, dtype="float32", perspective=False, lanes=None,
                 mode="RGBA"):
        import pyopencl as cl

        self.runtime = runtime
        self.channels = channels
        self.dtype = validate_dtype(dtype)
        self.mode = mode
        self.values = validate_mode(mode, channels)
        self.row_loop = runtime.is_cpu
        self.perspective = bool(perspective)
        if lanes is None:
            lanes = WARP_LANES_CPU if self.row_loop else 1
        if lanes not in WARP_LANE_CHOICES:
            raise InputError(f"lanes={lanes!r} is not a warp step; use one of {WARP_LANE_CHOICES}")
        self.lanes = lanes if self.row_loop else 1
        defines = dict(CHANNELS=channels, ROW_LOOP=self.row_loop, UINT8=self.dtype == np.uint8)
        if self.lanes != 1:  # the scalar build keeps its exact options
            defines["WARP_LANES"] = self.lanes
        if self.perspective:  # the parallel program keeps its exact build options
            defines["PERSPECTIVE"] = 1
        if self.values != 4:  # and so does RGBA
            defines["OUT_CHANNELS"] = self.values
        program = runtime.program("warp.cl", **defines)
        # Own kernel object, so arguments that do not change between frames stay set.
        self._kernel = cl.Kernel(program, "warp")
        self._targets = {}        # id(array) -> (array, buffer, in place) of recent outputs
        self._in_place = {}       # an output array's alignment -> written in place
        self._bound = {}          # argument index -> what is set there
        self._records = None      # frame records of its own, when the caller passes none
        self._empty_extents = None

    def _output_buffer(self, image):
        """``(buffer, in_place)``: a USE_HOST_PTR buffer over ``image``, through which the
        kernel writes straight into its memory on CPU devices (one transfer back on the final
        map elsewhere), reused while the caller renders into the same arrays; ``in_place`` when
        the device was seen to write into such an array itself (:meth:`_writes_in_place`),
        asked once for each alignment an array starts at (the largest power of two, up to a
        page, that divides its address): an alignment rule, the likely reason for a device to
        copy instead, treats arrays of one alignment alike (PoCL's CPU device writes in place
        at any, odd addresses included)."""
        import pyopencl as cl

        target = self._targets.get(id(image))
        if target is None or target[0] is not image:
            buffer = cl.Buffer(self.runtime.context,
                               cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=image)
            in_place = False
            if self.runtime.is_cpu:
                address = image.ctypes.data
                alignment = min(address & -address, 4096)
                if alignment not in self._in_place:
                    self._in_place[alignment] = self._writes_in_place(buffer, image)
                in_place = self._in_place[alignment]
            target = (image, buffer, in_place)
            if len(self._targets) >= 4:  # the arrays of a few frames in flight
                self._targets.pop(next(iter(self._targets)))
            self._targets[id(image)] = target
        return target[1], target[2]

    def _writes_in_place(self, buffer, image) -> bool:
        """Whether writes to ``buffer`` land in ``image``'s own memory: one byte filled on the
        device, then read on the host without a map. Where they do, a frame waits on its warp's
        event alone. The blocking map cost PoCL about 100 us even when it copied nothing (two
        hand-overs between the host thread and a worker thread); an event already complete is
        1 us. OpenCL lets a USE_HOST_PTR buffer live in device memory instead; then every frame
        keeps the map."""
        import pyopencl as cl

        first = image.reshape(-1).view(np.uint8)[:1]  # the frame overwrites it anyway
        mark = np.array([~int(first[0]) & 0xFF], np.uint8)
        cl.enqueue_fill_buffer(self.runtime.queue, buffer, mark, 0, 1).wait()
        return bool(first[0] == mark[0])

    def _no_extents(self):
        """A one-entry buffer bound where an intermediate image comes without row extents
        (its record's extent_rows is 0, so the kernel never reads it)."""
        import pyopencl as cl

        if self._empty_extents is None:
            self._empty_extents = cl.Buffer(self.runtime.context, cl.mem_flags.READ_ONLY, 8)
        return self._empty_extents

    def _set(self, index, value, key=None):
        """Set argument ``index`` unless it already holds ``key`` (default: ``value``)."""
        key = value if key is None else key
        bound = self._bound.get(index)
        if bound is None or bound[0] != key:
            self._kernel.set_arg(index, value)
            self._bound[index] = (key, value)  # holding the value keeps its handle unique

    def warp(self, intermediate, warp_matrix, size, background, wait_for=None, out=None,
             frame=None):
        """Warp ``intermediate`` (a CompositeResult) with ``warp_matrix`` (2x3 affine, or the
        3x3 homography of a perspective view for a perspective warper) to an image of ``size``
        ``(W, H)`` in this warper's dtype and mode (``[H, W, 4]`` for RGBA; :func:`output_shape`),
        after ``wait_for`` events (the queue is in order,
        so none are needed for work enqueued before); returns ``(image, event)``. ``out``, when
        given, is the array to fill (validated by the caller). ``frame`` is the frame's record
        (:class:`~shearwarp_cl.frame.FrameRecords`) holding ``size``, the intermediate size and
        the inverse of ``warp_matrix`` (and whether to read ``intermediate``'s row extents:
        then only the stretch of each output row that can take a tap from a composited pixel
        is sampled, the rest gets the background, as sampling would give it); without it the
        warper writes one of its own, from ``intermediate``. The only
        wait of a frame is the final one: on the warp's event where the device writes the
        array in place, else a map, which makes the host copy current.
        """
        image, event, finish = self.enqueue(intermediate, warp_matrix, size, background,
                                            wait_for=wait_for, out=out, frame=frame)
        finish()
        return image, event

    def enqueue(self, intermediate, warp_matrix, size, background, wait_for=None, out=None,
                frame=None):
        """:meth:`warp` without its wait: returns ``(image, event, finish)``, where
        ``finish()`` waits until ``image`` holds the frame (the warp's event where the device
        writes ``image`` in place, else a map enqueued now, behind the warp, so work
        enqueued later need not finish first)."""
        import pyopencl as cl

        width, height = size
        self.runtime.check_allocation(width * height * self.values * self.dtype.itemsize,
                                      "the output image")
        image = (np.empty(output_shape(size, self.values), dtype=self.dtype) if out is None
                 else out)
        buffer, in_place = self._output_buffer(image)
        own = frame is None
        if own:
            if self._records is None:
                self._records = FrameRecords(self.runtime)
            frame = self._records.write(inverse_warp=inverse_warp(warp_matrix), out_size=size,
                                        intermediate_size=intermediate.size,
                                        extent_rows=intermediate.extent_rows)
        self._set(0, intermediate.image)
        self._set(1, frame)
        background = np.asarray(background, dtype=np.float32)
        self._set(2, background, key=background.tobytes())
        self._set(3, buffer)
        # the compositing kernel's row extents, read where the record's extent_rows says so
        self._set(4, intermediate.extents if intermediate.extents is not None
                  else self._no_extents())
        global_size = (height,) if self.row_loop else (width, height)
        local = self.runtime.local_size("warp") if self.row_loop else None
        event = cl.enqueue_nd_range_kernel(self.runtime.queue, self._kernel,
                                           self.runtime.launch_size(global_size, local), local,
                                           wait_for=wait_for)
        if own:
            self._records.used(event)
        if out is None:
            self._targets.pop(id(image))  # a fresh array each frame: do not keep it alive
        if in_place:
            return image, event, event.wait
        mapped, mapped_event = cl.enqueue_map_buffer(
            self.runtime.queue, buffer, cl.map_flags.READ, 0, image.shape, image.dtype,
            wait_for=[event], is_blocking=False)

        def finish():
            mapped_event.wait()
            mapped.base.release()
        return image, event, finish
