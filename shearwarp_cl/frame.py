"""One frame's parameters for all its kernels, as one record on the device.

Setting a by-value kernel argument costs about 12 us on PoCL 3.0 here (a blocking write, 60 us;
a map, 100 us), more than the frame's table kernel. So every per-frame number -- sizes, slice
order and placement, thresholds, the shading frame, the inverse warp, the stencil of the
opacity-correction table and a perspective view's slice table -- goes into one record
(``kernels/frame.h``) that the kernels read: in fine-grained shared virtual memory where the
device has it (CPUs through PoCL: the host writes it in place, nothing is enqueued), else in a
buffer written once a frame without waiting. (The tables a parallel frame needs are the
device's to build: the record holds the few numbers they come from.)
"""

from __future__ import annotations

import math
import struct

import numpy as np

from .factor import ViewFactorization
from .tables import correction_stencil

__all__ = ["FRAME_DTYPE", "FrameRecords", "dense_rows"]

#: The record's layout: kernels/frame.h's frame_t.
FRAME_DTYPE = np.dtype([
    ("ni", "<i4"), ("nj", "<i4"), ("nk", "<i4"), ("k_first", "<i4"), ("k_step", "<i4"),
    ("width", "<i4"), ("height", "<i4"), ("out_width", "<i4"), ("out_height", "<i4"),
    ("max_ray_opacity", "<f4"), ("path_length", "<f4"),
    ("normal_to_eye", "<f4", (9,)), ("inverse", "<f4", (6,)),
    ("inverse_q", "<f4", (3,)), ("eye_x", "<f4"), ("eye_y", "<f4"), ("inverse_d2", "<f4"),
    ("dense_rows", "<i4"), ("extent_rows", "<i4"), ("correction_row", "<i4"), ("tables", "<i4"),
    ("correction_weights", "<f4", (4,)),
    ("translation64", "<f8", (4,)), ("translation", "<f4", (4,)),
])
assert FRAME_DTYPE.itemsize == 208
assert FRAME_DTYPE.fields["inverse_q"][1] == FRAME_DTYPE.fields["inverse"][1] + 24
assert FRAME_DTYPE.fields["translation64"][1] % 8 == 0
#: Each field's first 4-byte word in the record (every field but translation64 is made of
#: 4-byte words; that one's first 8-byte word is _DOUBLE).
_WORD = {name: FRAME_DTYPE.fields[name][1] // 4 for name in FRAME_DTYPE.names}
_DOUBLE = FRAME_DTYPE.fields["translation64"][1] // 8
#: The record as one struct (a parallel frame's whole record in one pack, where a NumPy
#: assignment a field cost several microseconds each on a frame's cold caches).
_PACKED = struct.Struct("<" + "".join(
    "%d%s" % (np.prod(FRAME_DTYPE.fields[name][0].shape),
              {"i4": "i", "f4": "f", "f8": "d"}[FRAME_DTYPE.fields[name][0].base.str[1:]])
    for name in FRAME_DTYPE.names))
assert _PACKED.size == FRAME_DTYPE.itemsize


def dense_rows(view: ViewFactorization, rows: int) -> int:
    """Scratch voxel rows a compositing work-item of ``rows`` intermediate rows needs per slice
    of a perspective ``view``: the voxel rows within its tent's reach of any of them, at the
    frame's smallest slice scale (where the band covers the most voxel rows), plus one each
    side against rounding."""
    return int(math.ceil((rows - 1) / view.min_slice_scale + 2.0 * view.max_reach)) + 3


class _Record:
    """One record's host view, its device handle and the last work that read it."""

    def __init__(self, runtime, slices: int, shared: bool):
        import pyopencl as cl

        # a perspective view's slice table after the header: two float4s a slice
        nbytes = FRAME_DTYPE.itemsize + 32 * slices
        self.slices = slices
        if shared:
            flags = cl.svm_mem_flags.READ_ONLY | cl.svm_mem_flags.SVM_FINE_GRAIN_BUFFER
            self.host = cl.svm_empty(runtime.context, flags, nbytes, np.uint8)
            self.handle = cl.SVM(self.host)
        else:
            self.host = np.zeros(nbytes, np.uint8)
            self.handle = cl.Buffer(runtime.context, cl.mem_flags.READ_ONLY, nbytes)
        self.header = self.host[:FRAME_DTYPE.itemsize].view(FRAME_DTYPE)
        # The header's words as ints and as floats: a frame writes them a slice at a time
        # (a structured field at a time cost 3x as much).
        self.ints = self.host[:FRAME_DTYPE.itemsize].view(np.int32)
        self.floats = self.host[:FRAME_DTYPE.itemsize].view(np.float32)
        self.doubles = self.host[:FRAME_DTYPE.itemsize].view(np.float64)
        self.table = self.host[FRAME_DTYPE.itemsize:].view(np.float32).reshape(slices, 8)
        self.last_use = None


class FrameRecords:
    """Two frame records used in turn, so a frame can be written while the one before it may
    still be read. ``write(view, ...)`` fills one and returns its device handle, to be passed
    to the frame's kernels; ``used(event)`` records the last kernel that reads it."""

    def __init__(self, runtime):
        self.runtime = runtime
        import pyopencl as cl

        try:  # OpenCL 1.2 devices have no SVM and may refuse the query
            caps = runtime.device.svm_capabilities
            self.shared = bool(caps & cl.device_svm_capabilities.FINE_GRAIN_BUFFER)
        except (cl.Error, AttributeError):
            self.shared = False
        self._records = [None, None]
        self._turn = 0
        self._current = None

    def write(self, view: ViewFactorization | None = None, *, max_ray_opacity: float = 1.0,
              inverse_warp=None, out_size=(0, 0), intermediate_size=None,
              normal_to_eye=None, path_length=None, extent_rows=0, tables=0):
        """Fill the next record and return its device handle: the compositing fields from
        ``view`` (when given), the warp's from ``inverse_warp`` (2x3 affine, or the 3x3
        inverse homography of a perspective view), ``out_size`` ``(W, H)`` and
        the intermediate size (``view``'s unless given); ``normal_to_eye`` and
        ``path_length`` override the view's (the tables alone need only those);
        ``extent_rows`` > 0 lets the warp read the compositing kernel's row extents, an entry
        per that many intermediate rows (:attr:`CompositeResult.extent_rows
        <shearwarp_cl.composite.CompositeResult>`); ``tables``, the bits of the tables the
        frame's compositing kernel builds before it composites, where it builds them
        (:meth:`DeviceTables.prepare <shearwarp_cl.tables.DeviceTables.prepare>`)."""
        record = self._next(view.counts[2] if view is not None and view.perspective else 0)
        ints, floats = record.ints, record.floats
        if view is not None:
            ints[_WORD["ni"]:_WORD["k_step"] + 1] = (*view.counts, view.k_first, view.k_step)
            floats[_WORD["max_ray_opacity"]] = max_ray_opacity
            if normal_to_eye is None:
                normal_to_eye = view.normal_to_eye
            if view.perspective:
                record.table[:] = view.perspective_slice_table()
                floats[_WORD["eye_x"]:_WORD["eye_y"] + 1] = view.eye_foot
                floats[_WORD["inverse_d2"]] = 1.0 / view.unit_distance ** 2
                ints[_WORD["dense_rows"]] = dense_rows(view, self.runtime.rows_per_item())
            else:  # the kernel places each slice itself (slice_position)
                translation = (*view.shear, *view.offset)
                record.doubles[_DOUBLE:_DOUBLE + 4] = translation
                floats[_WORD["translation"]:_WORD["translation"] + 4] = translation
            intermediate_size = intermediate_size or view.intermediate_size
        if intermediate_size is not None:
            ints[_WORD["width"]:_WORD["height"] + 1] = intermediate_size
        ints[_WORD["out_width"]:_WORD["out_height"] + 1] = out_size
        ints[_WORD["extent_rows"]] = extent_rows
        ints[_WORD["tables"]] = tables
        if inverse_warp is not None:
            inverse_warp = np.asarray(inverse_warp)
            at = _WORD["inverse"]
            floats[at:at + 6] = inverse_warp[:2].ravel()
            floats[at + 6:at + 9] = (inverse_warp[2] if inverse_warp.shape[0] == 3
                                     else (0.0, 0.0, 1.0))  # inverse_q follows inverse
        if normal_to_eye is not None:
            at = _WORD["normal_to_eye"]
            floats[at:at + 9] = np.asarray(normal_to_eye).ravel()
        if path_length is None and view is not None:
            path_length = view.path_length
        if path_length is not None:
            floats[_WORD["path_length"]] = path_length
            # the correction table's stencil, for the device to build the table from
            stencil = correction_stencil(path_length)
            if stencil is None:  # the host's to compute (tables.DeviceTables)
                ints[_WORD["correction_row"]] = -1
            else:
                ints[_WORD["correction_row"]] = stencil[0]
                at = _WORD["correction_weights"]
                floats[at:at + 4] = stencil[1]
        return self._written(record)

    def write_parallel(self, view, *, max_ray_opacity: float, inverse_warp, out_size,
                       extent_rows=0, tables=0):
        """:meth:`write` for a parallel frame, every field at once: ``view`` a
        :class:`~shearwarp_cl.factor.ParallelView` (or a parallel
        :class:`~shearwarp_cl.factor.ViewFactorization`), ``inverse_warp`` the warp's inverse
        as six floats, row-major (:func:`~shearwarp_cl.warp.affine_inverse_values`). The fields
        of perspective views are zero."""
        record = self._next(0)
        normal_to_eye = view.normal_to_eye
        if type(normal_to_eye) is not tuple:
            normal_to_eye = np.asarray(normal_to_eye, np.float64).ravel().tolist()
        stencil = correction_stencil(view.path_length)
        row, weights = (-1, (0.0, 0.0, 0.0, 0.0)) if stencil is None else stencil
        translation = (*view.shear, *view.offset)
        _PACKED.pack_into(record.host, 0, *view.counts, view.k_first, view.k_step,
                          *view.intermediate_size, *out_size, max_ray_opacity, view.path_length,
                          *normal_to_eye, *inverse_warp, 0.0, 0.0, 1.0,  # inverse_q
                          0.0, 0.0, 0.0, 0,  # eye_x, eye_y, inverse_d2, dense_rows
                          extent_rows, row, tables, *weights, *translation, *translation)
        return self._written(record)

    def _next(self, slices: int) -> _Record:
        """The record to write next, of room for ``slices`` perspective slices, once the
        frame before last is done reading it."""
        side = self._turn
        self._turn ^= 1
        record = self._records[side]
        if record is None or record.slices != slices:
            record = self._records[side] = _Record(self.runtime, slices, self.shared)
        elif record.last_use is not None:
            record.last_use.wait()  # the frame before last: long finished in a render loop
        return record

    def _written(self, record: _Record):
        """Make ``record`` the current one, copied to the device where it is not shared;
        its device handle."""
        if not self.shared:
            import pyopencl as cl

            cl.enqueue_copy(self.runtime.queue, record.handle, record.host, is_blocking=False)
        self._current = record
        return record.handle

    def used(self, event) -> None:
        """The last kernel that reads the record just written."""
        self._current.last_use = event
