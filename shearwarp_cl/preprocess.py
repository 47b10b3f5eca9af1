"""Per-volume preprocessing on the OpenCL device: classification, normal codes, encodings.

:class:`DevicePreprocessor` runs ``kernels/preprocess.cl`` over the raw volume, kept on the
device in its own dtype: nothing the size of the volume is ever widened to float on the host.

* :meth:`~DevicePreprocessor.encode` builds one principal axis's run-length encoding straight
  from the raw voxels in two passes of one work-item per voxel scanline: ``count_runs``
  classifies each voxel and counts the stored voxels and runs of its scanline; the host turns
  the counts into offsets (a prefix sum over scanlines); ``encode_runs`` classifies again and
  writes the runs, the stored voxels (already at their storage precision) and, for stored
  voxels only, their normal codes. A code is computed (gradient, octahedral cell) once per
  voxel and kept in the volume's :class:`NormalCodeCache`, so the encodings after the first
  (other axes, thresholds, transfer functions) compute only the codes of voxels no earlier
  one stored. No dense classified volume or gradient field exists at any point.
* :meth:`~DevicePreprocessor.dense` gives the whole classified volume (float32) and normal
  codes, for the consumers that want them dense (the reference ray caster, resampling).

The arithmetic is that of the NumPy definitions (:func:`shearwarp_cl.shading.gradients`,
:meth:`~shearwarp_cl.transfer.TransferFunction.classify`,
:func:`shearwarp_cl.shading.quantize_normals`, :func:`shearwarp_cl.rle.encode_axis`), in the
same order and precision, and the tests hold the kernels to them voxel for voxel.
"""

from __future__ import annotations

import copy
import time

import numpy as np

from .factor import PERMUTATIONS
from .errors import DeviceError, InputError
from .shading import _NO_NORMAL_REL, _normal_components
from .transfer import TransferFunction

__all__ = ["DevicePreprocessor", "NormalCodeCache", "PACKED_FORMATS", "UNKNOWN_CODE",
           "voxel_record_dtype"]

#: A voxel's entry of the :class:`NormalCodeCache` before its code is computed (passed to
#: kernels/preprocess.cl as -D UNKNOWN_CODE; codes, "no normal" included, are at most 2**14).
UNKNOWN_CODE = 0xFFFF

#: The stored voxels, as a fraction of the volume's, from which an encoding fills the
#: :class:`NormalCodeCache` for every voxel at once (kernels/preprocess.cl's
#: normal_codes_dense, eight voxels a work-item as vectors) before it encodes, instead of
#: computing its stored voxels' codes one by one as it writes them. Measured on this 2-vCPU
#: machine (PoCL 3.0): every voxel at once costs 5.3-6.6 ns a voxel (MRI head 38 ms, CT head
#: 45-48 ms, 256^3 phantom 97-131 ms), one by one 21-34 ns a stored voxel, so the two break
#: even at 16-28 % of the voxels stored (the MRI head stores 47 %, the CT head 7 %, the phantom
#: 8 %, under their presets).
DENSE_CODES_FRACTION = 0.25

#: Storage precision -> (format code of encode_runs, NumPy dtype of one component).
#: palette8 is encoded by the preprocessor of the palette's index function (gray), whose
#: unpremultiplied colour, as an 8-bit unorm, is the index.
PACKED_FORMATS = {"float32": (0, np.float32), "float16": (1, np.float16), "unorm8": (2, np.uint8),
                  "palette8": (3, np.uint8)}

#: Work-group size (along x) of count_runs_lockstep on a CPU, and the step along a scanline,
#: in bytes, from which it is used.
LOCKSTEP_GROUP = 64
LOCKSTEP_STEP_BYTES = 4096

_CL_TYPES = {np.dtype(np.uint8): ("uchar", 0), np.dtype(np.uint16): ("ushort", 0),
             np.dtype(np.int16): ("short", 32768), np.dtype(np.float32): ("float", None)}

_GEOMETRY = np.dtype({"names": ["n", "pad0", "stride", "h", "h2"],
                      "formats": [(np.int32, 3), np.int32, (np.int64, 3), (np.float32, 3),
                                  (np.float32, 3)],
                      "offsets": [0, 12, 16, 40, 52], "itemsize": 64})
_SCAN = np.dtype([("ai", np.int32), ("aj", np.int32), ("ak", np.int32),
                  ("ni", np.int32), ("nj", np.int32), ("nk", np.int32), ("swap", np.int32)])


def _points(xp, fp):
    """np.interp's control points and their segment slopes, as one float64 block."""
    xp = np.asarray(xp, np.float64)
    fp = np.asarray(fp, np.float64)
    slopes = np.zeros(len(xp))
    if len(xp) > 1:
        slopes[:-1] = (fp[1:] - fp[:-1]) / (xp[1:] - xp[:-1])
    return np.concatenate([xp, fp, slopes])


def _integer_normal_scale(data: np.ndarray, spacing) -> tuple[float, float] | None:
    """``(unit, thr2)`` for :func:`normal_code` without a pass over the gradients, where the
    data's type and spacing make the largest gradient irrelevant; else None.

    The largest gradient enters the normal codes twice (:func:`~shearwarp_cl.shading.
    quantize_normals`): as the power of two ``unit`` that scales every gradient, which leaves
    the codes as they are unless a scaled gradient overflows or becomes subnormal, and as the
    "no normal" threshold ``1e-6 * max|g|``. For integer data a gradient component that is not
    0 is at least ``1 / (2 h)`` (a difference of one over twice the spacing), while
    ``max|g| <= R * sqrt(sum 1 / h**2)`` for a value range ``R`` (one-sided differences of
    the whole range). When that bound puts the threshold below half the smallest nonzero
    gradient, the threshold holds back only ``g = 0``, which the codes mark anyway; then
    ``unit = 1`` and a threshold of 0 give the same codes.
    """
    if data.dtype.kind not in "ui":
        return None
    h = np.array([s for s, n in zip(spacing, data.shape) if n > 1], np.float64)
    if h.size == 0:
        return 1.0, 0.0
    smallest = 1.0 / (2.0 * h.max())
    per_unit_range = float(np.sqrt(np.sum(1.0 / h**2)))

    def holds(value_range):
        return _NO_NORMAL_REL * value_range * per_unit_range < 0.5 * smallest

    info = np.iinfo(data.dtype)
    # The type's range first (no pass over the data), then the data's own.
    if holds(float(info.max) - float(info.min)) or holds(float(data.max()) - float(data.min())):
        return 1.0, 0.0
    return None


class NormalCodeCache:
    """Every voxel's normal code once an encoding has computed it, on the device: one uint16
    a voxel ``[z][y][x]``, :data:`UNKNOWN_CODE` until then. A code depends on the volume alone
    (its gradient), so the preprocessors of one volume share one cache across axes, thresholds
    and transfer functions; it is allocated, and filled with :data:`UNKNOWN_CODE`, at the
    first shaded encoding (2 bytes a voxel: 268 MB at 512^3), and left out where the device
    cannot hold it in one buffer (each encoding then computes its codes)."""

    def __init__(self, runtime, shape):
        self.runtime = runtime
        self.shape = tuple(int(n) for n in shape)
        self.nbytes = 2 * int(np.prod(self.shape))
        self.buffer = None
        #: Whether every voxel's code is in (filled at once), so no encoding computes any.
        self.complete = False

    @property
    def enabled(self) -> bool:
        return self.nbytes <= self.runtime.max_allocation

    def device_buffer(self, unknown=True):
        """The cache's buffer, allocated on first use and filled with :data:`UNKNOWN_CODE`
        (unless ``unknown`` is false: its caller fills every entry)."""
        import pyopencl as cl

        if self.buffer is None:
            self.buffer = cl.Buffer(self.runtime.context, cl.mem_flags.READ_WRITE, self.nbytes)
            if unknown:
                cl.enqueue_fill_buffer(self.runtime.queue, self.buffer, np.uint16(UNKNOWN_CODE),
                                       0, self.nbytes)
        return self.buffer

    def read(self) -> np.ndarray | None:
        """The cache as a host array ``(nz, ny, nx)`` (for tests), None before it exists."""
        import pyopencl as cl

        if self.buffer is None:
            return None
        host = np.empty(self.shape, np.uint16)
        cl.enqueue_copy(self.runtime.queue, host, self.buffer)
        return host


def voxel_record_dtype(dtype) -> np.dtype:
    """The C layout of preprocess.cl's voxel_record_t for volume ``dtype``: the value, then
    its uint16 normal code (4 bytes for 8- and 16-bit data, 8 for float32)."""
    return np.dtype([("value", np.dtype(dtype)), ("normal", np.uint16)], align=True)


class DevicePreprocessor:
    """The raw volume on one device with what classifying it needs.

    Parameters
    ----------
    runtime : shearwarp_cl.device.Runtime
    data : ndarray, (nz, ny, nx), uint8, uint16, int16 or float32
        The raw volume in its own dtype (a :class:`~shearwarp_cl.volume.Volume`'s data).
    spacing : (dz, dy, dx) in mm
    transfer_function : TransferFunction
    normal_bits : int or None
        Bits of the normal codes; None: unshaded, no normals.

    Attributes
    ----------
    timings : dict of str to float
        Seconds of the one-off steps: ``build_preprocess`` (building the program, from the
        caches when warm; PoCL finishes it at the first launch, inside the first encoding),
        ``upload_volume`` (the raw volume and the tables) and ``gradients`` (the pass finding
        the largest gradient, which scales the normals: shaded float volumes, and integer
        ones whose range and spacing need it, see :func:`_integer_normal_scale`).
    """

    def __init__(self, runtime, data: np.ndarray, spacing, transfer_function: TransferFunction,
                 normal_bits: int | None):
        import pyopencl as cl

        self._cl = cl
        self.runtime = runtime
        self.shape = data.shape
        self._itemsize = data.dtype.itemsize
        self._dtype = np.dtype(data.dtype)
        self.normal_bits = normal_bits
        self.timings: dict[str, float] = {}
        self._fp64 = bool(runtime.device.double_fp_config)
        self._real = np.float64 if self._fp64 else np.float32

        start = time.perf_counter()
        self._data = runtime.upload(data, "the volume")
        nz, ny, nx = data.shape
        dz, dy, dx = (float(s) for s in spacing)
        self._geometry = np.zeros((), _GEOMETRY)
        self._geometry["n"] = (nx, ny, nz)
        self._geometry["stride"] = (1, nx, nx * ny)
        self._geometry["h"] = np.array((dx, dy, dz), np.float32)
        # numpy.gradient divides by 2. * h computed in double, then rounded to float32.
        self._geometry["h2"] = np.array((2.0 * dx, 2.0 * dy, 2.0 * dz), np.float32)
        upload = time.perf_counter() - start
        self._use_transfer_function(transfer_function)
        self.timings["upload_volume"] += upload

        self._shading_args = [np.int32(0), self._real(1.0), self._real(-1.0), np.int32(2),
                              runtime.upload(np.zeros(4, np.float32), "the normal table")]
        self.code_cache = None
        if normal_bits is not None:
            start = time.perf_counter()
            scale = _integer_normal_scale(data, (dz, dy, dx))
            unit, thr2 = scale if scale is not None else self._normal_scale()
            p = 1 << (normal_bits // 2)
            centres = np.zeros((p * p, 4), np.float32)
            centres[:, :3] = np.stack(_normal_components(normal_bits), axis=1)[:-1]
            self._shading_args = [np.int32(1), self._real(unit), self._real(thr2), np.int32(p),
                                  runtime.upload(centres, "the normal table")]
            # shared by the copies with_transfer_function makes
            self.code_cache = NormalCodeCache(runtime, data.shape)
            if scale is None:
                self.timings["gradients"] = time.perf_counter() - start

    def with_transfer_function(self, transfer_function: TransferFunction, *,
                               palette_records: bool = False) -> DevicePreprocessor:
        """A preprocessor of the same volume for ``transfer_function``: the raw volume, its
        geometry and the normals' scale stay on the device, shared; only the transfer
        function's tables are uploaded (and, for another channel count, other kernels looked
        up). This one is unchanged. Its ``timings`` hold ``build_preprocess`` and
        ``upload_volume`` (the tables alone). ``palette_records``: the transfer function is
        a palette's index function, and the new preprocessor writes palette8 records."""
        other = copy.copy(self)
        other.timings = {}
        other._use_transfer_function(transfer_function, palette_records)
        return other

    def _use_transfer_function(self, transfer_function: TransferFunction,
                               palette_records: bool = False) -> None:
        """The kernels for the transfer function's channel count and its tables on the device
        (``palette_records``: the transfer function is a palette's index function, and this
        preprocessor writes palette8 records with it)."""
        runtime = self.runtime
        self._transfer_function = transfer_function
        self._writes_palette = palette_records
        self._palette_encoder = None
        self.channels = transfer_function.channels
        cl_type, bias = _CL_TYPES[self._dtype]
        options = ()
        if not runtime.is_cpu:
            options = ("-cl-fp32-correctly-rounded-divide-sqrt",)
        defines = dict(DTYPE=cl_type, LUT=int(bias is not None), LUT_BIAS=bias or 0,
                       CHANNELS=self.channels, UNKNOWN_CODE=UNKNOWN_CODE)
        start = time.perf_counter()
        self._kernels = {name: runtime.kernel("preprocess.cl", name, options, **defines)
                         for name in ("gradient_max", "classify_dense", "count_runs",
                                      "encode_runs", "count_runs_lockstep",
                                      "voxel_records_dense", "gradient_magnitude_dense",
                                      "normal_codes_dense")}
        if bias is not None:  # count_runs8 classifies through the tables alone
            self._kernels["count_runs8"] = runtime.kernel("preprocess.cl", "count_runs8", options,
                                                          **defines)
        self.timings["build_preprocess"] = time.perf_counter() - start

        start = time.perf_counter()
        tf = transfer_function
        if bias is not None:
            alpha_table = tf.opacity_table(self._dtype)
            color_table = tf.color_table(self._dtype)
        else:
            alpha_table = color_table = np.zeros(1, np.float32)
        opacity_x, opacity_y = zip(*tf.opacity_points)
        color_x = [v for v, _ in tf.color_points]
        colors = np.array([c for _, c in tf.color_points], np.float64)
        blocks = [_points(opacity_x, opacity_y)]
        for ch in range(self.channels):
            blocks.append(_points(color_x, colors[:, ch]))
        self._counts = [np.int32(len(opacity_x)), np.int32(len(color_x)), np.int32(0)]
        if tf.needs_gradient:
            gx, gy = zip(*tf.gradient_opacity_points)
            blocks.append(_points(gx, gy))
            self._counts[2] = np.int32(len(gx))
        self._tables = [runtime.upload(alpha_table, "the opacity table"),
                        runtime.upload(color_table, "the colour table"),
                        runtime.upload(np.concatenate(blocks).astype(self._real),
                                       "the transfer function's points")]
        self.timings["upload_volume"] = time.perf_counter() - start

    def _palette_preprocessor(self) -> DevicePreprocessor:
        """The preprocessor of this transfer function's palette index function, which writes
        the palette8 records (made on first use; the volume and normals shared)."""
        if self._palette_encoder is None:
            self._palette_encoder = self.with_transfer_function(
                self._transfer_function.palette.index_function, palette_records=True)
        return self._palette_encoder

    def _rows(self):
        nz, ny, _ = self.shape
        return nz * ny

    def _launch(self, kernel, count, *args):
        local = self.runtime.local_size("preprocess")
        return kernel(self.runtime.queue, self.runtime.launch_size((count,), local), local, *args)

    def _launch_grid(self, kernel, grid, *args, local=None):
        """``kernel(*args)`` over the two-dimensional ``grid``, in groups of ``local`` (default:
        the preprocessing stage's, along the first dimension)."""
        if local is None:
            local = self.runtime.local_size("preprocess")
            local = None if local is None else local + (1,)
        return kernel(self.runtime.queue, self.runtime.launch_size(grid, local), local, *args)

    def _launch_scanlines(self, name, lockstep, grid, *args):
        if lockstep:
            return self._launch_grid(self._kernels[name + "_lockstep"], grid, *args,
                                     local=(LOCKSTEP_GROUP, 1))
        return self._launch_grid(self._kernels[name], grid, *args)

    def _launch_rows8(self, kernel, *args):
        """``kernel(data, geometry, *args)`` over eight voxels of an x row a work-item."""
        nz, ny, nx = self.shape
        return self._launch_grid(kernel, (-(-nx // 8), ny * nz), self._data, self._geometry,
                                 *args)

    def _fill_code_cache(self) -> None:
        """Every voxel's normal code into the cache (normal_codes_dense)."""
        cache = self.code_cache
        self._launch_rows8(self._kernels["normal_codes_dense"], *self._shading_args[1:],
                           cache.device_buffer(unknown=False))
        cache.complete = True

    def _cache_arguments(self) -> list:
        """encode_runs's ``cache_codes`` and ``codes``; without a cache (unshaded, or a volume
        whose cache the device cannot hold) any buffer stands in, unread."""
        cache = self.code_cache
        if cache is None or not cache.enabled:
            return [np.int32(0), self._shading_args[4]]
        return [np.int32(1), cache.device_buffer()]

    def _normal_scale(self):
        """``unit`` and ``(1e-6 * max|g| * unit)**2`` of :func:`~shearwarp_cl.shading.
        quantize_normals`, from the largest gradient of the volume."""
        cl = self._cl
        rows = self._rows()
        out = cl.Buffer(self.runtime.context, cl.mem_flags.WRITE_ONLY,
                        rows * np.dtype(self._real).itemsize)
        kernel = self._kernels["gradient_max"]
        self._launch(kernel, rows, self._data, self._geometry, out)
        row_max = np.empty(rows, self._real)
        cl.enqueue_copy(self.runtime.queue, row_max, out)
        out.release()
        gmax = float(np.sqrt(np.float64(row_max.max())))
        if not np.isfinite(gmax):  # as quantize_normals says of overflowing gradients
            raise InputError("the volume's gradients overflow float32 (values near the float32 "
                             "limit); rescale the data, e.g. data / data.max()")
        unit = 2.0 ** -np.floor(np.log2(gmax)) if gmax > 0 else 1.0
        thresh = _NO_NORMAL_REL * gmax
        return unit, (thresh * unit) ** 2

    def _table_args(self):
        return [*self._tables, *self._counts]

    def dense(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The classified volume: float32 ``(nz, ny, nx, C + 1)`` voxels and uint16 normal
        codes ``(nz, ny, nx)`` (None when unshaded), as :func:`~shearwarp_cl.classify.
        classify_volume` defines them."""
        cl = self._cl
        voxels = np.empty(self.shape + (self.channels + 1,), np.float32)
        shaded = self.normal_bits is not None
        normals = np.empty(self.shape, np.uint16) if shaded else None
        self.runtime.check_allocation(voxels.nbytes, "the classified volume")
        voxel_buf = cl.Buffer(self.runtime.context, cl.mem_flags.WRITE_ONLY, voxels.nbytes)
        normal_buf = cl.Buffer(self.runtime.context, cl.mem_flags.WRITE_ONLY,
                               normals.nbytes if shaded else 2)
        self._launch(self._kernels["classify_dense"], self._rows(), self._data, self._geometry,
                     *self._table_args(), *self._shading_args, voxel_buf, normal_buf)
        cl.enqueue_copy(self.runtime.queue, voxels, voxel_buf)
        if shaded:
            cl.enqueue_copy(self.runtime.queue, normals, normal_buf)
        voxel_buf.release()
        normal_buf.release()
        return voxels, normals

    def encode(self, axis: int, min_voxel_opacity: float, precision: str = "float32") -> dict:
        """The run-length encoding of principal ``axis`` (0 = x, 1 = y, 2 = z).

        Returns a dict with the fields of :class:`~shearwarp_cl.rle.RunLengthVolume`:
        ``counts`` ``(ni, nj, nk)``, ``run_lengths`` (uint8, runs over 255 split),
        ``voxels`` ``(n, C + 1)`` at ``precision`` (see :data:`PACKED_FORMATS`) and
        ``normals`` (uint16 ``(n,)`` or None); and, in place of the encoding's sampled
        ``scan_offsets``, every scanline's ``run_offsets`` and ``voxel_offsets`` (int32, one
        per scanline and one past), which :func:`shearwarp_cl.rle.encode_axis` samples.
        palette8 voxels are ``(n, 2)`` records: palette index, opacity.
        """
        if precision == "palette8" and not self._writes_palette:
            return self._palette_preprocessor().encode(axis, min_voxel_opacity, precision)
        if self._writes_palette != (precision == "palette8"):
            raise ValueError("a palette's preprocessor writes palette8 records only")
        cl = self._cl
        queue = self.runtime.queue
        nz, ny, nx = self.shape
        size_xyz = (nx, ny, nz)
        ai, aj, ak = PERMUTATIONS[axis]
        ni, nj, nk = size_xyz[ai], size_xyz[aj], size_xyz[ak]
        scanlines = nj * nk
        # Neighbouring work-items take neighbouring scanlines along whichever of j, k has
        # the smaller stride in memory (x if it is one of them).
        swap = int(ak < aj)
        scan = np.array((ai, aj, ak, ni, nj, nk, swap), _SCAN)
        grid = (nk, nj) if swap else (nj, nk)
        # On a CPU, scanlines whose steps are a page or more apart in memory are counted a
        # work-group at a time (count_runs_lockstep), when neighbouring work-items are
        # neighbours in memory (measured, 512^3 uint8, y axis: 1.16 -> 0.70 s, load 3.4 on
        # the 2 cores; the encoding pass was slower so: 1.1 -> 1.5 s; no gain along x, whose
        # steps are one row apart).
        step_bytes = (1, nx, nx * ny)[ai] * self._itemsize
        neighbours_along_x = (ak if swap else aj) == 0
        lockstep = (self.runtime.is_cpu and step_bytes >= LOCKSTEP_STEP_BYTES
                    and neighbours_along_x)
        threshold = np.float32(min_voxel_opacity)

        counts_buf = cl.Buffer(self.runtime.context, cl.mem_flags.READ_WRITE, scanlines * 16)
        if "count_runs8" in self._kernels and not self._counts[2] and neighbours_along_x:
            # eight scanlines side by side along x a work-item, classified as vectors
            self._launch_grid(self._kernels["count_runs8"], (-(-grid[0] // 8), grid[1]),
                              self._data, self._geometry, scan, self._tables[0], threshold,
                              counts_buf)
        else:
            self._launch_scanlines("count_runs", lockstep, grid, self._data, self._geometry,
                                   scan, *self._table_args(), threshold, counts_buf)
        counts = np.empty((scanlines, 4), np.int32)
        cl.enqueue_copy(queue, counts, counts_buf)
        voxel_offsets = np.zeros(scanlines + 1, np.int64)
        np.cumsum(counts[:, 0], out=voxel_offsets[1:])
        run_offsets = np.zeros(scanlines + 1, np.int64)
        np.cumsum(counts[:, 1], out=run_offsets[1:])
        del counts
        total_voxels, total_runs = int(voxel_offsets[-1]), int(run_offsets[-1])
        if max(total_voxels, total_runs) >= 2**31:
            raise DeviceError(f"the encoding of axis {'xyz'[axis]} would hold {total_voxels} "
                              "voxels, more than 32-bit offsets address; raise "
                              "min_voxel_opacity or crop the volume")
        run_offsets = run_offsets.astype(np.int32)
        voxel_offsets = voxel_offsets.astype(np.int32)
        cache = self.code_cache  # None when unshaded
        if (cache is not None and cache.enabled and not cache.complete
                and total_voxels >= DENSE_CODES_FRACTION * ni * nj * nk):
            self._fill_code_cache()

        fmt, component = PACKED_FORMATS[precision]
        shaded = self.normal_bits is not None
        voxels = np.empty((total_voxels, self.channels + 1), component)
        normals = np.empty(total_voxels, np.uint16) if shaded else None
        run_lengths = np.empty(total_runs, np.uint8)
        self.runtime.check_allocation(voxels.nbytes, "the classified voxels")
        flags = cl.mem_flags
        ctx = self.runtime.context
        offsets = [self.runtime.upload(run_offsets, "the run offsets"),
                   self.runtime.upload(voxel_offsets, "the voxel offsets")]
        outputs = [cl.Buffer(ctx, flags.WRITE_ONLY, max(1, run_lengths.nbytes)),
                   cl.Buffer(ctx, flags.WRITE_ONLY, max(1, voxels.nbytes)),
                   cl.Buffer(ctx, flags.WRITE_ONLY, max(2, normals.nbytes if shaded else 2))]
        self._launch_scanlines("encode_runs", False, grid, self._data, self._geometry,
                               scan, *self._table_args(), threshold, *self._shading_args,
                               *self._cache_arguments(), counts_buf, *offsets, np.int32(fmt),
                               *outputs)
        for host, buf in ((run_lengths, outputs[0]), (voxels, outputs[1]), (normals, outputs[2])):
            if host is not None and host.size:
                cl.enqueue_copy(queue, host, buf)
        for buf in [counts_buf, *offsets, *outputs]:
            buf.release()
        return {"counts": (ni, nj, nk), "run_lengths": run_lengths, "run_offsets": run_offsets,
                "voxel_offsets": voxel_offsets, "voxels": voxels, "normals": normals}

    # -- fields for on-the-fly classification (shearwarp_cl.source) ------------------------

    @property
    def data_buffer(self):
        """The raw volume on the device, ``[z][y][x]`` in its own dtype."""
        return self._data

    def voxel_records(self):
        """A device buffer of every voxel's value (in the volume's dtype) beside its normal
        code (uint16), ``[z][y][x]``: the records the shaded on-the-fly compositing kernel reads
        (NumPy layout :func:`voxel_record_dtype`), the codes as the encodings store them.
        Needs ``normal_bits``."""
        if self.normal_bits is None:
            raise ValueError("normal codes need normal_bits (a shaded renderer)")
        cl = self._cl
        nbytes = int(np.prod(self.shape)) * voxel_record_dtype(self._dtype).itemsize
        self.runtime.check_allocation(nbytes, "the voxel records (values and normal codes)")
        out = cl.Buffer(self.runtime.context, cl.mem_flags.READ_WRITE, nbytes)
        self._launch_rows8(self._kernels["voxel_records_dense"], *self._shading_args[1:], out)
        return out

    def gradient_magnitude(self):
        """Every voxel's gradient magnitude ``|g|`` in data units per mm, float32
        ``[z][y][x]``: ``(device buffer, host array)``, the arithmetic of
        :func:`shearwarp_cl.shading.gradient_magnitude` of :func:`~shearwarp_cl.shading.
        gradients`."""
        cl = self._cl
        host = np.empty(self.shape, np.float32)
        self.runtime.check_allocation(host.nbytes, "the gradient magnitudes")
        out = cl.Buffer(self.runtime.context, cl.mem_flags.READ_WRITE, host.nbytes)
        self._launch(self._kernels["gradient_magnitude_dense"], self._rows(), self._data,
                     self._geometry, out)
        cl.enqueue_copy(self.runtime.queue, host, out)
        return out, host
