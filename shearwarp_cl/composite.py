"""Host side of the compositing stage: one run-length encoding on the device, one launch a frame.

The kernel (``kernels/composite_parallel.cl``) gives each band of intermediate-image scanlines
to its own work-item; this module owns the device copy of an encoding, the work-items' scratch
rows and the image buffers. A frame's numbers come in its record
(:class:`~shearwarp_cl.frame.FrameRecords`); a frame enqueues the tables' kernel
(:class:`~shearwarp_cl.tables.DeviceTables`) and the compositing launch, and waits for neither;
on CPUs the compositing launch builds the tables itself (:func:`builds_tables`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .classify import VOXEL_PRECISIONS, pack_voxels, validate_precision
from .errors import InputError
from .factor import MIN_SLICE_SCALE, ViewFactorization
from .rle import EXTENT_SCANLINES, SCANLINES_PER_OFFSET, RunLengthVolume
from .frame import FrameRecords, dense_rows
from .tables import (CORRECTION_SIZE, PATH_ALPHA_SIZE, PATH_Q_STEP, DeviceTables,
                     paired_path_table, path_correction_table)

__all__ = ["Compositor", "CompositeResult", "builds_tables"]

# Argument positions of the compositing kernel (kernels/composite_parallel.cl).
_ARG_SHADE, _ARG_FRAME = 5, 6
_ARG_IMAGE = 7  # image, skip, scratch, scratch_spans
_ARG_BAND_QUEUE = 11
_ARG_EXTENTS = 12
_ARG_PALETTE = 13  # palette8 records' colours (bound on every kernel, read by VOXEL_FORMAT 3)
_ARG_CORRECTION = 14  # the frame's opacity-correction table (DeviceTables.correction)
_ARG_TABLE_INPUTS = 15  # the tables' four inputs (DeviceTables.inputs; read by BUILD_TABLES)
_ARG_ROW_EXTENTS = 19  # the encoding's row extents (RunLengthVolume.row_extents)
_ARG_PATH_TABLE = 20  # perspective only: the (alpha, path length) correction table


def _pad(records: np.ndarray, count: int) -> np.ndarray:
    """``records`` followed by ``count`` zero records."""
    padding = np.zeros((count,) + records.shape[1:], records.dtype)
    return np.concatenate([records, padding])


@dataclass
class CompositeResult:
    """The device intermediate image of one frame and the events that produced it."""

    image: object          # cl.Buffer of (width + 2) * (height + 2) pixels (float2 or float4),
                           # the outermost ones zero
    size: tuple            # (width, height)
    channels: int
    event: object          # the compositing kernel
    tables_event: object = None   # the tables' kernel (None when the frame kept them)
    extents: object = None # cl.Buffer: per extent_rows intermediate rows, the pixels [lo, hi)
                           # (int2) outside of which the image is zero
    extent_rows: int = 0   # 0: no extents (images from elsewhere)


#: On CPUs, each compositing work-item takes the next band of scanlines from a counter on the
#: device (``BAND_QUEUE`` of kernels/composite_parallel.cl) instead of the band of its index:
#: PoCL hands a frame's few dozen work-groups to its threads in static chunks, so one thread
#: could draw the costly middle of the image while the other idled. Interleaved A/B against
#: the static split (even bands to one half of the work-items, odd to the other), 2-vCPU AMD
#: EPYC VM, 512^2 shaded gray, 200 frames: compositing CT head -11 %, MRI head -15 %, 256^3
#: phantom -13 %; 1024^2 colour CT head -21 %, MRI head -2 %.
BAND_QUEUE_CPU = True

#: On CPUs (with the band queue), the compositing launch builds the frame's shade and
#: correction tables itself, its work-items sharing the work out before they take bands
#: (``BUILD_TABLES`` of kernels/composite_parallel.cl), instead of a tables' kernel launched
#: ahead of it. Interleaved A/B, 2-vCPU AMD EPYC VM, 512^2 shaded gray: see the README's
#: frame-time section.
BUILD_TABLES_CPU = True


def builds_tables(runtime) -> bool:
    """Whether the compositing kernels on ``runtime``'s device build the frames' tables
    (:class:`~shearwarp_cl.tables.DeviceTables` ``built_by_compositing``)."""
    return runtime.is_cpu and BAND_QUEUE_CPU and BUILD_TABLES_CPU

#: On CPUs, the records ahead of each stored run that the compositing kernel's decoding asks
#: the cache for (``PREFETCH_RECORDS``; 0: none). It reads an encoding's records sparsely --
#: only the stretches that still feed open pixels -- and on the MRI head (a 13 MB encoding)
#: the loads of those records were two thirds of the decoding's time, sampled. Interleaved
#: A/B, 2-vCPU AMD EPYC VM, 512^2: compositing MRI head -16 to -18 % gray, -18 to -19 %
#: colour, -8.6 % in perspective (fov 40); CT head and 256^3 phantom (2 and 5 MB) within
#: +-3 %; the same at 32, 128 and 256 records ahead. GPUs get none (the builtin is clang's).
PREFETCH_RECORDS_CPU = 64

#: On CPUs, the compositing kernel walks each band row's pixels by bit masks (``WALK_BITS`` of
#: kernels/composite_parallel.cl: the rows' decoded voxels and the opaque pixels as bits, a
#: four-pixel group from each lowest bit of 32) instead of the union of its two voxel rows'
#: runs and the skip links, whose data-dependent loop exits mispredicted; False builds the
#: run walk (the same image, bit for bit). Callgrind, 512^2 gray, compositing: mispredicted
#: branches -17 % on the CT and MRI heads, -8.5 % on the 256^3 phantom, instructions +2.4 /
#: -2.5 / +2.2 %; interleaved A/B, 2-vCPU AMD EPYC VM: MRI head -3 %, phantom -3 to -6 %, CT
#: head within +-1 %.
WALK_BITS_CPU = True


#: Intermediate rows per entry of the compositing kernel's row extents (its EXTENT_ROWS; a
#: divisor of the rows a work-item composites), by which the warp samples only where the
#: kernel wrote: 8 rows keep the extents tight around a head's outline for a few blocks'
#: tests per output row.
EXTENT_ROWS = 8


def opaque_words(width: int) -> int:
    """32-bit words of opaque bits per intermediate row (``OPAQUE_WORDS`` of
    ``kernels/composite_parallel.cl``: a bit per pixel and the sentinel, and a spare word)."""
    return (width + 1) // 32 + 2


def occupied_words(ni: int) -> int:
    """32-bit words of decoded-voxel bits per scratch row of ``ni`` voxels (``OCCUPIED_WORDS``
    of ``kernels/composite_parallel.cl``: a bit per dense sample, a spare word, rounded up to
    a multiple of eight, which the kernel clears eight at a time)."""
    return (ni // 32 + 4 + 7) & ~7


class Compositor:
    """Composites frames from one :class:`~shearwarp_cl.rle.RunLengthVolume` on one device.

    Parameters
    ----------
    runtime : shearwarp_cl.device.Runtime
    encoding : RunLengthVolume
    skip_runs, skip_opaque : bool
        Step over transparent voxel runs / opaque intermediate pixels. Turning them off gives
        the same image more slowly; benchmarks measure what each buys.
    voxel_precision : {"float32", "float16", "unorm8", "palette8"}, optional
        How the classified voxels are stored on the device (see
        :data:`shearwarp_cl.classify.VOXEL_PRECISIONS`); by default as the encoding holds them
        (palette8 only from a palette8 encoding, whose records the others can be made from).
    tables : DeviceTables, optional
        The shade table to composite with (a renderer shares one between its axes); required
        for a shaded encoding, an unshaded one needs none.
    """

    def __init__(self, runtime, encoding: RunLengthVolume, *, skip_runs=True, skip_opaque=True,
                 voxel_precision=None, tables: DeviceTables | None = None):
        self.encoding = encoding
        upload = runtime.upload
        self._runs = upload(encoding.run_lengths, "the run lengths")
        self._scan_offsets = upload(encoding.scan_offsets, "the scanline offsets")
        self.voxel_precision = validate_precision(
            encoding.precision if voxel_precision is None else voxel_precision)
        palette = None
        if self.voxel_precision == encoding.precision:
            records = encoding.voxels
            if encoding.palette is not None:
                # each entry its colour then 1: times the opacity, the premultiplied voxel
                palette = np.concatenate(
                    [encoding.palette, np.ones((len(encoding.palette), 1), np.float32)], axis=1)
        elif self.voxel_precision == "palette8":
            raise InputError("voxel_precision='palette8' needs a palette8 encoding (its records "
                             "come from the data values); encode the axis at palette8")
        else:
            records = pack_voxels(encoding.voxel_values(), self.voxel_precision)
        # Padded by a group of records: the kernel's last group of a run may read past it.
        group = 4 if runtime.is_cpu else 1
        self._voxels = upload(_pad(records, group), "the classified voxels")
        shaded = encoding.normals is not None
        normals = encoding.normals if shaded else np.zeros(1, np.uint16)
        self._normals = upload(_pad(normals, group), "the normal codes")
        self._occupied_rows = upload(encoding.occupied_rows, "the slices' occupied rows")
        row_extents = upload(encoding.row_extents, "the slices' row extents")
        buffers = (self._runs, self._scan_offsets, self._voxels, self._normals,
                   self._occupied_rows)
        #: Bytes of the encoding as stored on the device (voxels at their storage precision).
        self.device_bytes = int(sum(b.size for b in buffers)) + row_extents.size
        if palette is not None:
            self.device_bytes += palette.nbytes
        self._setup(runtime, encoding.axis, encoding.counts[0], encoding.channels, shaded,
                    buffers, tables, palette=palette, row_extents=row_extents,
                    skip_runs=skip_runs, skip_opaque=skip_opaque,
                    VOXEL_FORMAT=VOXEL_PRECISIONS[self.voxel_precision],
                    SCANLINES_PER_OFFSET=SCANLINES_PER_OFFSET, EXTENT_SCANLINES=EXTENT_SCANLINES)

    def _setup(self, runtime, axis, ni, channels, shaded, source_buffers, tables, *, skip_runs,
               skip_opaque, rows=None, palette=None, row_extents=None, **defines):
        """Build the kernel for a voxel source (its -D ``defines`` and its five leading
        ``source_buffers``, bound once) and the state every source shares; ``rows``
        intermediate scanlines a work-item (default :meth:`~shearwarp_cl.device.Runtime.
        rows_per_item`); ``palette``, float32 ``(256, C + 1)``, the entries palette8 records
        index (None for other sources); ``row_extents``, the encoding's on the device (None
        for other sources, whose kernels never read them)."""
        self.runtime = runtime
        self.axis, self.ni = axis, ni
        self.channels = channels
        self.shaded = shaded
        self.rows = runtime.rows_per_item() if rows is None else int(rows)
        self.pixel_group = 4 if runtime.is_cpu else 1
        if tables is None:
            if self.shaded:
                raise ValueError("a shaded encoding needs the renderer's DeviceTables")
            tables = DeviceTables(runtime, None, built_by_compositing=builds_tables(runtime))
        self.tables = tables
        #: Intermediate rows per entry of the frames' row extents (a divisor of ``rows``, so
        #: a work-item owns its entries).
        self.extent_rows = math.gcd(self.rows, EXTENT_ROWS)
        self._defines = dict(
            CHANNELS=self.channels, SHADED=self.shaded, SKIP_RUNS=skip_runs,
            SKIP_OPAQUE=skip_opaque, CORRECTION_SIZE=CORRECTION_SIZE, ROWS=self.rows,
            PIXEL_GROUP=self.pixel_group, EXTENT_ROWS=self.extent_rows, **defines)
        if runtime.is_cpu and BAND_QUEUE_CPU:
            self._defines["BAND_QUEUE"] = 1
        if tables.built_by_compositing:
            if self.shaded != (tables.shading is not None):
                raise ValueError("tables built by the compositing kernel must be shaded "
                                 "exactly when the encoding is")
            if "BAND_QUEUE" not in self._defines:
                raise ValueError("the compositing kernel builds tables only with its band "
                                 "queue (CPU devices)")
            self._defines.update(tables.compositing_defines)
        if runtime.is_cpu and PREFETCH_RECORDS_CPU:
            self._defines["PREFETCH_RECORDS"] = PREFETCH_RECORDS_CPU
        if not WALK_BITS_CPU:  # else the kernel walks by bits wherever it can
            self._defines["WALK_BITS"] = 0
        import pyopencl as cl

        # (bands taken, work-items finished, table shares taken, table shares done): zero,
        # and left zero by every launch; bound on every device, read only by BAND_QUEUE kernels
        self._band_queue = cl.Buffer(runtime.context,
                                     cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR,
                                     hostbuf=np.zeros(4, np.uint32))
        self._source_buffers = tuple(source_buffers)
        self._row_extents = (runtime.upload(np.zeros(2, np.uint16), "a placeholder")
                             if row_extents is None else row_extents)
        self._palette = runtime.upload(
            np.zeros(channels + 1, np.float32) if palette is None else palette, "the palette")
        # (perspective, zero fractions along i and j) -> its kernel, built on first use
        self._kernels: dict = {}
        self._kernel = self._kernel_for(False)
        self._buffers: dict = {}
        self._sizes: dict = {}  # name -> bytes of self._buffers[name]
        self._bound: dict = {}  # id(kernel) -> the frame buffers bound to it
        # (band_rows, row_samples, width, height, buffers): the frame buffers last sized, which
        # fit any frame of those scratch rows no wider or taller
        self._fit = None
        self._records = None  # frame records of its own, when the caller passes none

    def _bind_source(self, source_buffers):
        """Bind the source's five leading buffers (the last: its slices' occupied rows) to
        every kernel built so far (and to those built later)."""
        self._source_buffers = tuple(source_buffers)
        for kernel in self._kernels.values():
            for index, buffer in enumerate(self._source_buffers):
                kernel.set_arg(index, buffer)

    def _kernel_for(self, perspective: bool, zero_fractions=(False, False)):
        """The compositing kernel of one projection (its own object: the source's arguments
        are set once and stay set); ``zero_fractions`` (parallel views) picks the variant of
        one tap along i and/or j (:attr:`ViewFactorization.zero_fractions
        <shearwarp_cl.factor.ViewFactorization.zero_fractions>`)."""
        import pyopencl as cl

        key = (perspective, *zero_fractions)
        kernel = self._kernels.get(key)
        if kernel is not None:
            return kernel
        defines = dict(self._defines)
        # Views along a volume axis and turntables at elevation 0 leave every slice a
        # fraction of exactly zero along i or j: the tap of weight zero costs nothing there
        # (interleaved A/B, 512^2, el 0: compositing -9 to -13.5 % on the x axis, -13 to -19 %
        # on the z axis; images identical).
        defines.update({name: 1 for name, zero in zip(("ZERO_FRAC_I", "ZERO_FRAC_J"),
                                                      zero_fractions) if zero})
        if perspective:
            if defines.get("SOURCE", 0) != 0:
                raise InputError("classification='octree' renders parallel views only; use "
                                 "classification='rle' for a perspective camera (fov > 0)")
            # The most tent taps along one axis and the most scratch rows a frame may ask for,
            # both at the smallest slice scale the factorization allows.
            footprint = math.ceil(1.0 / MIN_SLICE_SCALE)
            table = path_correction_table()
            defines.update(PERSPECTIVE=1, MAX_TAPS=2 * footprint + 3,
                           DENSE_ROWS_MAX=(self.rows + 1) * footprint + 4,
                           PATH_ALPHA_SIZE=PATH_ALPHA_SIZE, PATH_Q_STEP=f"{PATH_Q_STEP!r}f",
                           PATH_Q_ROWS=table.shape[0])
        program = self.runtime.program("composite_parallel.cl", **defines)
        kernel = cl.Kernel(program, "composite")
        for index, buffer in enumerate(self._source_buffers):
            kernel.set_arg(index, buffer)
        kernel.set_arg(_ARG_SHADE, self.tables.shade)
        kernel.set_arg(_ARG_BAND_QUEUE, self._band_queue)
        kernel.set_arg(_ARG_PALETTE, self._palette)
        kernel.set_arg(_ARG_CORRECTION, self.tables.correction)
        for offset, value in enumerate(self.tables.inputs):
            kernel.set_arg(_ARG_TABLE_INPUTS + offset, value)
        kernel.set_arg(_ARG_ROW_EXTENTS, self._row_extents)
        if perspective:
            # plus a pad: the last entry's four-float load reads two floats past it
            self._path_table = self.runtime.upload(
                np.concatenate([paired_path_table(table).ravel(), np.zeros(4, np.float32)]),
                "the perspective correction table")
            kernel.set_arg(_ARG_PATH_TABLE, self._path_table)
        self._kernels[key] = kernel
        return kernel

    def _buffer(self, name, nbytes, what):
        """Device buffer ``name``, grown (never shrunk) to ``nbytes``: a sweep's intermediate
        size changes every frame, and allocating per frame costs more than the frame's tables."""
        import pyopencl as cl

        buffer = self._buffers.get(name)
        # its size as allocated, kept beside it (buffer.size is a PyOpenCL query)
        if buffer is None or self._sizes[name] < nbytes:
            self.runtime.check_allocation(nbytes, what)
            # Room for growth, so a slowly widening sweep does not reallocate every frame.
            size = int(nbytes * 1.25) + 64
            buffer = cl.Buffer(self.runtime.context, cl.mem_flags.READ_WRITE, size)
            self._buffers[name], self._sizes[name] = buffer, size
        return buffer

    def _frame_buffers(self, width, height, kernel, band_rows, row_samples, items):
        """The intermediate image, skip links, scratch and row extents for a frame, bound to
        ``kernel``; ``band_rows`` voxel rows of ``row_samples`` scratch samples for each of the
        launch's ``items`` work-items (with the band queue, any work-item may take a band).
        Returns the image and the extents."""
        fit = self._fit
        if (fit is not None and band_rows == fit[0] and row_samples == fit[1]
                and width <= fit[2] and height <= fit[3]):
            # every size below grows with the width and the height (items with the height)
            buffers = fit[4]
        else:
            buffers = self._sized_buffers(width, height, band_rows, row_samples, items)
            self._fit = (band_rows, row_samples, width, height, buffers)
        if self._bound.get(id(kernel)) != buffers:
            for offset, buffer in enumerate(buffers[:4]):
                kernel.set_arg(_ARG_IMAGE + offset, buffer)
            kernel.set_arg(_ARG_EXTENTS, buffers[4])
            self._bound[id(kernel)] = buffers
        return buffers[0], buffers[4]

    def _sized_buffers(self, width, height, band_rows, row_samples, items) -> tuple:
        """The frame buffers of :meth:`_frame_buffers`, each grown to the frame's size."""
        pixel_bytes = 4 * (self.channels + 1)
        ni = self.ni
        return (
            self._buffer("image", (width + 2) * (height + 2) * pixel_bytes, "the intermediate image"),
            # the links, then each row's opaque pixels as bits (kernels' OPAQUE_WORDS)
            self._buffer("skip", ((width + 1) + opaque_words(width)) * height * 4,
                         "the skip links"),
            self._buffer("scratch", items * (band_rows * row_samples + self.pixel_group)
                         * pixel_bytes, "the compositing scratch rows"),
            # each scratch row's runs, then the work-item's rows' decoded voxels as bits
            self._buffer("spans",
                         items * band_rows * (ni // 2 + 1 + occupied_words(ni) // 2) * 8,
                         "the compositing scratch runs"),
            self._buffer("extents", -(-height // self.extent_rows) * 8, "the row extents"),
        )

    def composite(self, view: ViewFactorization, *, max_ray_opacity: float,
                  frame=None, tables=None) -> CompositeResult:
        """Enqueue one frame's tables and compositing; returns without waiting for either.

        ``frame`` is the frame's record (:meth:`FrameRecords.write` for ``view``), which the
        caller shares with the warp, and ``tables`` the tables it asks to build
        (:meth:`DeviceTables.prepare <shearwarp_cl.tables.DeviceTables.prepare>` for
        ``view``, the bits written into the record); without them the compositor prepares
        the tables and writes a record of its own.
        """
        import pyopencl as cl

        if view.axis != self.axis:
            raise ValueError("the view's principal axis does not match this encoding")
        width, height = view.intermediate_size
        kernel = self._kernel_for(view.perspective, view.zero_fractions)
        # a parallel band decodes its voxel rows into two scratch rows in turn, each padded
        # by a pixel group (kernels/composite_parallel.cl)
        band_rows, row_samples = ((dense_rows(view, self.rows), self.ni + 2) if view.perspective
                                  else (2, self.ni + 2 + self.pixel_group))
        # a work-item a band of self.rows scanlines, rounded up to whole work-groups
        local = self.runtime.local_size("composite")
        launch = self.runtime.launch_size((-(-height // self.rows),), local)
        image, extents = self._frame_buffers(width, height, kernel, band_rows, row_samples,
                                             launch[0])
        own = frame is None
        if own:
            if self._records is None:
                self._records = FrameRecords(self.runtime)
            tables = self.tables.prepare(view.normal_to_eye,
                                         None if view.perspective else view.path_length)
            frame = self._records.write(view, max_ray_opacity=max_ray_opacity, tables=tables)
        elif tables is None:
            raise ValueError("a frame's record comes with the tables it asks for "
                             "(DeviceTables.prepare)")
        tables_event = (None if self.tables.built_by_compositing
                        else self.tables.enqueue(frame, tables))
        kernel.set_arg(_ARG_FRAME, frame)
        event = cl.enqueue_nd_range_kernel(self.runtime.queue, kernel, launch, local)
        if own:
            self._records.used(event)
        return CompositeResult(image=image, size=(width, height), channels=self.channels,
                               event=event, tables_event=tables_event, extents=extents,
                               extent_rows=self.extent_rows)

    def read_intermediate(self, result: CompositeResult) -> np.ndarray:
        """The intermediate image as a ``[height, width, C + 1]`` float32 array (for tests)."""
        import pyopencl as cl

        width, height = result.size
        padded = np.empty((height + 2, width + 2, result.channels + 1), dtype=np.float32)
        cl.enqueue_copy(self.runtime.queue, padded, result.image, wait_for=[result.event])
        return padded[1:-1, 1:-1].copy()
