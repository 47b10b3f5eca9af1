"""The renderer: one frame = factorize -> composite -> warp.

Per volume and transfer function, the classification and (per principal axis, on first use)
the run-length encoding are built once and kept on the device; per frame the host does only
the factorization and the small tables, then launches one compositing and one warp kernel.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import numpy as np

from .camera import Camera, is_perspective, validate_size
from .classify import (ClassifiedVolume, check_scene, classify_volume, require_palette,
                       validate_precision, validate_thresholds)
from .composite import Compositor, builds_tables
from .device import get_runtime
from .errors import InputError
from .factor import (UNIT_SLICE_DEPTH, as_factorization, factor_matrix, factorize_view,
                     minify_threshold, validate_unit_depth)
from .memory import check_render
from .raycast import RayCaster, validate_raycast_options
from .resample import resampled_view, upsample_classified, upsampling_factors
from .rle import RunLengthVolume, encode_axis
from .shading import Shading
from .source import OctreeSource
from .source_composite import SourceCompositor
from .tables import CORRECTION_TABLE, SHADE_TABLE, DeviceTables
from .transfer import TransferFunction
from .volume import Volume
from .frame import FrameRecords
from .warp import (Warper, affine_inverse_values, check_out_array, inverse_warp,
                   validate_background, validate_dtype, validate_mode)

__all__ = ["Renderer", "METHODS", "CLASSIFICATIONS"]

#: Rendering methods: the shear-warp factorization, or the reference ray caster.
METHODS = ("shear-warp", "raycast")

#: Where the shear-warp path's voxels come from: "rle", a classified volume run-length encoded
#: per transfer function; "octree", the raw volume classified on the fly (fast classification).
CLASSIFICATIONS = ("rle", "octree")

#: Knobs of the shear-warp path and their defaults; the ray caster has none of them.
SHEAR_WARP_KNOBS = {"voxel_precision": "auto", "slice_interpolation": 1,
                    "intermediate_scale": 1, "skip_runs": True, "skip_opaque": True,
                    "perspective_filter": "auto", "perspective_unit_depth": UNIT_SLICE_DEPTH}


def refuse_ignored_knobs(method: str, **knobs) -> None:
    """Refuse shear-warp knobs set away from their defaults with ``method="raycast"``, which
    would ignore them without a word."""
    if method != "raycast":
        return
    given = [f"{name}={value!r}" for name, value in knobs.items()
             if value != SHEAR_WARP_KNOBS[name]]
    if given:
        raise InputError(f"{', '.join(given)} only apply to method='shear-warp'; the ray caster "
                         "samples the volume itself (set its sampling with raycast_step and "
                         "raycast_classification) -- drop them or use method='shear-warp'")


class Renderer:
    """Shear-warp renderer of one volume with one transfer function.

    Parameters
    ----------
    volume : Volume
    transfer_function : TransferFunction
    shading : Shading or None
        Phong shading through a per-frame lookup table over quantised normals; None renders
        emission-absorption only and computes no normals.
    min_voxel_opacity : float
        Voxels with opacity at or below this are transparent: not stored, never touched.
    max_ray_opacity : float
        A ray stops once its accumulated opacity reaches this (early ray termination).
    device : str, pyopencl.Device or None
        See :mod:`shearwarp_cl.device`.
    background : sequence of float
        Straight RGBA (or gray, or RGB) composited behind the volume; default transparent.
    skip_runs, skip_opaque : bool
        The two skips of the compositing kernel; switch off only to measure what they buy.
    method : {"shear-warp", "raycast"}
        "raycast" renders with the reference ray caster (:mod:`shearwarp_cl.raycast`) instead.
    raycast_step, raycast_classification
        The ray caster's step (voxel-index units, >= 1/64) and classification ("pre": the
        shear-warp path's classified voxels, "post": classify each sample).
    voxel_precision : {"auto", "float32", "float16", "unorm8", "palette8"}
        Storage of the classified voxels on the device: less memory traffic for a
        quantisation error. "palette8" stores a voxel's colour as the index of the nearest
        of 256 colours along the transfer function's colour curve (its error:
        ``transfer_function.palette.max_error``), so an RGB voxel takes two bytes as a gray
        one; not with resampled voxels (``slice_interpolation``, ``intermediate_scale``).
        "auto" (the default) stores 8-bit records -- palette8 for colour where the palette
        errs by at most 1/510, else unorm8 -- unless ``min_voxel_opacity`` is below 0.01,
        where faint voxels keep float32.
    slice_interpolation : {1, 2, 4}
        Samples per slice along each ray: 2 and 4 insert slices interpolated between
        neighbours (first order between slices instead of zeroth), at that factor in encoding
        size and compositing time.
    intermediate_scale : {1, 2}
        Intermediate-image pixels per voxel along each slice axis (for zoomed views).
    classification : {"rle", "octree"}
        "rle" (the default) classifies and run-length encodes the volume per transfer function;
        "octree" keeps the raw volume on the device and classifies on the fly the stretches a
        min-max octree cannot prove transparent (:mod:`shearwarp_cl.source`), so
        :meth:`set_transfer_function` costs no re-classification. Float32 voxels; no
        ``slice_interpolation`` or ``intermediate_scale`` (their resampling needs classified
        voxels).
    perspective_filter : {"auto", "bilinear", "tent"}
        Perspective views: how a slice is resampled (:data:`shearwarp_cl.factor.PERSPECTIVE_FILTERS`).
        "auto" (the default): bilinear down to scale 0.5, the voxel-footprint tent below;
        "bilinear": bilinear at every scale; "tent": the footprint tent at every shrunk slice.
    perspective_unit_depth : float
        Perspective views: where the slice that keeps scale 1 lies, from 0 (the one nearest the
        eye: the smallest intermediate image, the sparsest rays) to 1 (the farthest: the
        largest image); the default, 0.25 (:data:`shearwarp_cl.factor.UNIT_SLICE_DEPTH`), is
        the cheapest measured depth that keeps perspective within 1 dB of parallel's PSNR.
    """

    def __init__(self, volume: Volume, transfer_function: TransferFunction, shading=Shading(),
                 min_voxel_opacity=0.05, max_ray_opacity=0.95, device=None,
                 background=(0.0, 0.0, 0.0, 0.0), skip_runs=True, skip_opaque=True,
                 method="shear-warp", raycast_step=0.5, raycast_classification="pre",
                 voxel_precision="auto", slice_interpolation=1, intermediate_scale=1,
                 classification="rle", perspective_filter="auto",
                 perspective_unit_depth=UNIT_SLICE_DEPTH):
        check_scene(volume, transfer_function, shading)
        self.classification = validate_classification(
            classification, method, voxel_precision, slice_interpolation, intermediate_scale)
        if not isinstance(method, str) or method not in METHODS:
            raise InputError(f"method={method!r} is not a rendering method; use 'shear-warp' "
                             "(the default) or 'raycast' (the reference ray caster)")
        self.method = method
        refuse_ignored_knobs(method, voxel_precision=voxel_precision,
                             slice_interpolation=slice_interpolation,
                             intermediate_scale=intermediate_scale, skip_runs=skip_runs,
                             skip_opaque=skip_opaque, perspective_filter=perspective_filter,
                             perspective_unit_depth=perspective_unit_depth)
        minify_threshold(perspective_filter)  # validates it
        self.perspective_filter = perspective_filter
        self.perspective_unit_depth = validate_unit_depth(perspective_unit_depth,
                                                          "perspective_unit_depth")
        self.raycast_step, self.raycast_classification = validate_raycast_options(
            raycast_step, raycast_classification)
        self._raycaster = None
        self.volume = volume
        self.transfer_function = transfer_function
        self.shading = shading
        self.min_voxel_opacity, self.max_ray_opacity = validate_thresholds(
            min_voxel_opacity, max_ray_opacity)
        self.background = validate_background(background)
        self.skip_runs = bool(skip_runs)
        self.skip_opaque = bool(skip_opaque)
        validate_precision(voxel_precision, self.min_voxel_opacity)  # validates it
        upsampling_factors(2, slice_interpolation, intermediate_scale)  # validates both
        self.slice_interpolation = int(slice_interpolation)
        self.intermediate_scale = int(intermediate_scale)
        self._voxel_precision = voxel_precision
        if voxel_precision == "palette8":
            require_palette(self._palette())
        check_render(volume.shape, transfer_function.channels,
                     shading is not None or transfer_function.needs_gradient,
                     self.slice_interpolation, self.intermediate_scale)
        self._fine_grid: dict[int, tuple] = {}
        self.runtime = get_runtime(device)
        self._classified: ClassifiedVolume | None = None
        self._encodings: dict[int, RunLengthVolume] = {}
        self._compositors: dict[int, Compositor] = {}
        self._warpers: dict = {}
        self._tables = None
        self._source = None  # classification="octree": the raw volume and its answers
        self._device_volume = None  # the raw volume a transfer-function change left on the device
        self._records = FrameRecords(self.runtime)
        self._last_view = None
        self.preprocessing: dict[str, float] = {}
        self._timings: Mapping[str, float] = {}
        self._timings_of = None  # the last frame's (timings maker, end time), until looked at

    @property
    def voxel_precision(self) -> str:
        """How the encodings store their voxels: as asked, or "auto" resolved for the
        current transfer function (:func:`~shearwarp_cl.classify.validate_precision`; resampled
        voxels have no palette)."""
        return validate_precision(self._voxel_precision, self.min_voxel_opacity, self._palette())

    def _palette(self):
        """The palette the encodings' voxels could be stored through (None when resampled)."""
        if (self.slice_interpolation, self.intermediate_scale) != (1, 1):
            return None
        return self.transfer_function.palette

    @property
    def device_name(self) -> str:
        return self.runtime.description

    @property
    def classified(self) -> ClassifiedVolume:
        """The classified volume, on this renderer's device (see :func:`classify_volume`):
        created on first use, its dense arrays computed only if asked for."""
        if self._classified is None:
            self._classified = classify_volume(self.volume, self.transfer_function, self.shading,
                                               runtime=self.runtime, reuse=self._device_volume)
            self._device_volume = None
            self.preprocessing.update(self._classified.timings)
        return self._classified

    def _factors(self, axis: int) -> tuple:
        return upsampling_factors(axis, self.slice_interpolation, self.intermediate_scale)

    def encoding(self, axis: int) -> RunLengthVolume:
        """The run-length encoding for principal ``axis``, built on first use (of the
        resampled volume when ``slice_interpolation`` or ``intermediate_scale`` ask for it)."""
        if axis not in self._encodings:
            classified = self.classified
            factors = self._factors(axis)
            if factors != (1, 1, 1):
                start = time.perf_counter()
                classified = upsample_classified(classified, factors)
                self.preprocessing[f"resample_{'xyz'[axis]}"] = time.perf_counter() - start
            self._fine_grid[axis] = (classified.shape, classified.spacing)
            encoding = encode_axis(classified, axis, self.min_voxel_opacity,
                                   precision=self.voxel_precision)
            self._encodings[axis] = encoding
            self.preprocessing[f"encoding_{'xyz'[axis]}"] = encoding.build_seconds
        return self._encodings[axis]

    @property
    def encoding_bytes(self) -> dict[str, int]:
        """Bytes of each encoding built so far, by axis name."""
        return {"xyz"[a]: e.nbytes for a, e in self._encodings.items()}

    def set_transfer_function(self, transfer_function: TransferFunction) -> None:
        """Render with ``transfer_function`` from the next frame on.

        "rle": the classification and every encoding are dropped and rebuilt on the next frame
        that needs them (a re-classification and re-encoding). "octree": only the transfer
        function's device tables, the octree's node answers and the stretch lists are rebuilt;
        the volume, its normals and its octree stay on the device. A change between gray and
        RGB gives the next frames the other channel count (another kernel build, from the
        cache after the first time); gradient magnitudes are computed the first time a transfer
        function uses them.
        """
        check_scene(self.volume, transfer_function, self.shading)
        check_render(self.volume.shape, transfer_function.channels,
                     self.shading is not None or transfer_function.needs_gradient,
                     self.slice_interpolation, self.intermediate_scale)
        self.transfer_function = transfer_function
        self._raycaster = None
        if self._source is not None:
            self._source.set_transfer_function(transfer_function)
            self.preprocessing.update(self._source.timings)
            self._compositors = {a: c for a, c in self._compositors.items() if c.current}
            return
        # The raw volume stays on the device for the next classification.
        if self._classified is not None and self._classified.device is not None:
            self._device_volume = self._classified.device
        self._classified = None
        self._encodings = {}
        self._compositors = {}

    @property
    def source(self):
        """classification="octree": the raw volume on the device with the transfer function's
        tables and octree answers (:class:`~shearwarp_cl.source.OctreeSource`), made on first
        use."""
        if self._source is None:
            bits = None if self.shading is None else self.shading.normal_bits
            self._source = OctreeSource(self.runtime, self.volume, self.transfer_function, bits,
                                        self.min_voxel_opacity)
            self.preprocessing.update(self._source.timings)
        return self._source

    def _compositor(self, axis: int) -> Compositor:
        if self.classification == "octree":
            return self._source_compositor(axis)
        if axis not in self._compositors:
            encoding = self.encoding(axis)
            start = time.perf_counter()
            self._compositors[axis] = Compositor(
                self.runtime, encoding, skip_runs=self.skip_runs,
                skip_opaque=self.skip_opaque, tables=self._device_tables())  # stored as encoded
            self.preprocessing[f"upload_{'xyz'[axis]}"] = time.perf_counter() - start
        return self._compositors[axis]

    def _device_tables(self) -> DeviceTables:
        """The shade table every axis's compositor shares, made on first use."""
        if self._tables is None:
            self._tables = DeviceTables(self.runtime, self.shading,
                                        built_by_compositing=builds_tables(self.runtime))
        return self._tables

    def _source_compositor(self, axis: int) -> SourceCompositor:
        if axis not in self._compositors:
            source = self.source
            start = time.perf_counter()
            self._compositors[axis] = SourceCompositor(
                self.runtime, source, axis, skip_runs=self.skip_runs,
                skip_opaque=self.skip_opaque, tables=self._device_tables())
            self.preprocessing[f"kernel_{'xyz'[axis]}"] = time.perf_counter() - start
        compositor = self._compositors[axis]
        compositor.refresh()  # a new transfer function's stretches: preprocessing, not frame
        self.preprocessing.update(self._source.timings)
        return compositor

    @staticmethod
    def _checked_size(camera, size) -> tuple:
        """``size`` as ``(W, H)``, once ``camera`` is known to be a Camera."""
        if not isinstance(camera, Camera):
            raise InputError(f"camera must be a shearwarp_cl.Camera, not {type(camera).__name__}; "
                             "use Camera.orbit(...) or Camera.from_matrix(M)")
        return validate_size(size)

    def _view_matrix(self, camera: Camera, size):
        """``(matrix, size)``: the voxel-index-to-image matrix of ``camera`` at ``size``."""
        size = self._checked_size(camera, size)
        return camera.matrix(self.volume.shape, self.volume.spacing, size), size

    def factorize(self, camera: Camera, size):
        """``(view, size)``: the view factorization this renderer would use for ``camera`` at
        ``size`` (a :class:`~shearwarp_cl.factor.ViewFactorization`) and the size checked."""
        view, size = self._frame_view(camera, size)
        return as_factorization(view), size

    def _frame_view(self, camera: Camera, size):
        """:meth:`factorize` as a frame needs it: a parallel view's factorization as plain
        numbers (:class:`~shearwarp_cl.factor.ParallelView`)."""
        size = self._checked_size(camera, size)
        shape, spacing = self.volume.shape, self.volume.spacing
        view = factor_matrix(camera.matrix_rows(shape, spacing, size), shape, spacing,
                             perspective_filter=self.perspective_filter,
                             unit_depth=self.perspective_unit_depth)
        if view.perspective and (self.slice_interpolation, self.intermediate_scale) != (1, 1) \
                and self.method == "shear-warp":
            raise InputError("slice_interpolation and intermediate_scale are for parallel views; "
                             "leave them at 1 for a perspective camera")
        if view.perspective and self.classification == "octree" and self.method == "shear-warp":
            raise InputError("classification='octree' renders parallel views only; use "
                             "classification='rle' (the default) for a perspective camera, or fov=0")
        return view, size

    def render(self, camera: Camera, size=(512, 512), out=None, dtype="float32",
               mode="RGBA") -> np.ndarray:
        """Render one frame: ``[H, W, 4]`` premultiplied RGBA (by default).

        ``dtype`` "float32" (the default) gives values in [0, 1]; "uint8" gives each value
        rounded to the nearest of 0..255 by the warp kernel itself (within 0.5 LSB of the
        float32 frame, a quarter of the bytes). ``mode`` is the pixel layout, as PIL names
        image modes (:data:`shearwarp_cl.warp.OUTPUT_MODES`): "RGBA" (the default), "RGB"
        (the premultiplied colour over the background, no alpha: ``[H, W, 3]``), and for a gray
        transfer function "LA" (``[H, W, 2]``) or "L" (``[H, W]``); each value is the one the
        RGBA frame holds, bit for bit, and fewer values a pixel mean less for the warp to
        write. ``out``, a C-contiguous array of that dtype and shape, receives the frame
        instead of a new array (saves allocating and faulting in fresh pages every frame of
        a sweep).

        ``self.timings`` then holds (a read-only mapping, read off the profiling events when
        first looked at) this frame's ``composite_ms``, ``tables_ms`` (the shade and
        opacity-correction tables' kernel; 0 when the frame kept the last frame's tables --
        the same path length per slice and, when shaded, the same shading frame -- and on
        CPUs, where the compositing kernel builds them and ``composite_ms`` includes them) and
        ``warp_ms`` (OpenCL profiling events), ``tables_built`` (the tables the frame built,
        of "shade" and "correction"), ``frame_ms`` (wall clock, including any
        preprocessing the frame triggered), ``host_ms`` (the part of the frame the device spent
        on none of its kernels: factorization, enqueueing, launch latency, the final wait) and
        ``overhead_ms`` (everything but the compositing and warp kernels: ``host_ms`` plus the
        table kernel and the gaps between kernels). With
        ``method="raycast"`` it holds ``raycast_ms`` (profiling event) and ``frame_ms``.
        """
        return self._finish(self._submit(camera, size, out, dtype, mode))

    def render_frames(self, cameras, size=(512, 512), dtype="float32", mode="RGBA", out=None):
        """Render a frame for each of ``cameras`` (any iterable), yielding the images in order
        (``self.timings`` then that frame's): each a new array, or with ``out``, a sequence of
        at least two distinct arrays as :meth:`render` takes one, frame ``n`` written into
        ``out[n % len(out)]`` (so a caller keeps an image only until that array's next
        frame is enqueued: ``len(out) - 1`` frames after it is yielded).

        Each frame's factorization, tables and kernels are enqueued before the frame ahead of
        it is waited for, so the device composites while the host prepares the next frame
        and while the caller uses the last image: in a sweep the host's part of a frame
        leaves the device idle no more (an animation's throughput, where :meth:`render`
        gives each frame's own cost). An error in a frame's camera comes after every frame
        before it has been yielded. ``method="raycast"`` renders one frame at a time.
        """
        arrays = None if out is None else list(out)
        distinct = 0 if arrays is None else len({id(a) for a in arrays})
        if arrays is not None and (len(arrays) < 2 or distinct < len(arrays)):
            raise InputError(f"out holds {len(arrays)} array(s) ({distinct} distinct); "
                             "render_frames writes a frame while the caller still holds the "
                             "one before it, so it needs two distinct arrays at least: "
                             "[np.empty(shape, dtype) for _ in range(2)]")
        pending = None
        try:  # an error of a camera, or of the iterable giving them, after the frame ahead
            for n, camera in enumerate(cameras):
                submitted = self._submit(camera, size,
                                         None if arrays is None else arrays[n % len(arrays)],
                                         dtype, mode)
                if pending is not None:
                    finished, pending = pending, None
                    yield self._finish(finished)
                pending = submitted
        except Exception:
            if pending is not None:
                yield self._finish(pending)
            raise
        if pending is not None:
            yield self._finish(pending)

    def _submit(self, camera, size, out, dtype, mode) -> "_PendingFrame":
        """Enqueue one frame (:meth:`render`), waiting for none of it (the ray caster's
        frames are finished at once)."""
        start = time.perf_counter()
        dtype = validate_dtype(dtype)
        if self.method == "raycast":
            # The ray caster takes the matrix itself: it needs no principal axis, so it renders
            # any perspective view. last_view keeps a parallel view's factorization (None in
            # perspective).
            matrix, size = self._view_matrix(camera, size)
            view = (None if is_perspective(matrix)
                    else factorize_view(matrix, self.volume.shape, self.volume.spacing))
        else:
            view, size = self._frame_view(camera, size)
        values = validate_mode(mode, self.transfer_function.channels)
        if out is not None:
            check_out_array(out, size, dtype, values)
        if self.method == "raycast":
            if dtype != np.float32 or mode != "RGBA":
                raise InputError("method='raycast' renders float32 RGBA only; convert with "
                                 "shearwarp_cl.io.to_uint8 or use method='shear-warp'")
            if self._raycaster is None:
                self._raycaster = RayCaster(
                    self.runtime, self.volume, self.transfer_function, self.shading,
                    self.min_voxel_opacity, self.max_ray_opacity, step=self.raycast_step,
                    classification=self.raycast_classification,
                    classified=self.classified if self.raycast_classification == "pre" else None)
            image = self._raycaster.render(matrix, size, self.background,
                                           background_premultiplied=True, out=out)
            timings = {"raycast_ms": self._raycaster.timings["raycast_ms"],
                       "frame_ms": (time.perf_counter() - start) * 1e3}
            return _PendingFrame(image, None, view, lambda end: timings)
        prepare_start = time.perf_counter()
        compositor = self._compositor(view.axis)  # builds the encoding on first use
        host_start = time.perf_counter()
        factors = self._factors(view.axis)
        if factors != (1, 1, 1):
            view = as_factorization(view)
            view = resampled_view(view.matrix, view, *self._fine_grid[view.axis], factors)
        tables = compositor.tables.prepare(view.normal_to_eye,
                                           None if view.perspective else view.path_length)
        # One record holds every number the frame's kernels need: no per-kernel arguments.
        if view.perspective:
            warp = view.homography
            frame = self._records.write(view, max_ray_opacity=self.max_ray_opacity,
                                        inverse_warp=inverse_warp(warp), out_size=size,
                                        extent_rows=compositor.extent_rows, tables=tables)
        else:
            warp = view.warp
            frame = self._records.write_parallel(
                view, max_ray_opacity=self.max_ray_opacity,
                inverse_warp=affine_inverse_values(warp), out_size=size,
                extent_rows=compositor.extent_rows, tables=tables)
        result = compositor.composite(view, max_ray_opacity=self.max_ray_opacity, frame=frame,
                                      tables=tables)
        # the dtype itself, not its name: numpy computes dtype.name in Python (6 us)
        key = (dtype, compositor.channels, view.perspective, mode)
        warper = self._warpers.get(key)
        if warper is None:
            warper = self._warpers[key] = Warper(self.runtime, compositor.channels, dtype,
                                                 perspective=view.perspective, mode=mode)
        image, warp_event, finish = warper.enqueue(result, warp, size, self.background,
                                                   out=out, frame=frame)
        self._records.used(warp_event)
        preprocessing_ms = (host_start - prepare_start) * 1e3

        def timings(end):
            frame_ms = (end - start) * 1e3
            # The frame's own cost, without any preprocessing it triggered.
            return FrameTimings(result.event, result.tables_event, warp_event, frame_ms,
                                frame_ms - preprocessing_ms, axis="xyz"[view.axis],
                                tables_built=_TABLE_NAMES[tables],
                                intermediate_size=view.intermediate_size)
        return _PendingFrame(image, finish, view, timings)

    def _finish(self, pending: "_PendingFrame") -> np.ndarray:
        """Wait for a frame :meth:`_submit` enqueued; its image, its timings set."""
        if pending.finish is not None:
            pending.finish()
        # The frame ends here. Its timings are made when first looked at: made here, on the
        # caches the kernels emptied, they kept render 9.5 us past the frame's end (now 3.3).
        self._timings_of, self._timings = (pending.timings, time.perf_counter()), None
        self._last_view = pending.view
        return pending.image

    @property
    def timings(self) -> Mapping[str, float]:
        """The last frame's timings (:meth:`render`); empty before the first frame."""
        if self._timings is None:
            make, end = self._timings_of
            self._timings = make(end)
        return self._timings

    @property
    def last_view(self):
        """The last frame's view factorization (:meth:`factorize`); None before the first
        frame and after a ray-cast perspective one."""
        view = self._last_view = as_factorization(self._last_view)
        return view


class _PendingFrame:
    """A frame enqueued: its image (complete once ``finish()`` has returned), its view, and
    ``timings(end)``, which gives its timings for a frame finished at ``end``
    (``time.perf_counter()``)."""

    __slots__ = ("image", "finish", "view", "timings")

    def __init__(self, image, finish, view, timings):
        self.image, self.finish, self.view, self.timings = image, finish, view, timings


def validate_classification(classification, method, voxel_precision, slice_interpolation,
                            intermediate_scale) -> str:
    """Check ``classification`` and the knobs it cannot honour; returns it."""
    if not isinstance(classification, str) or classification not in CLASSIFICATIONS:
        raise InputError(f"classification={classification!r} is not a classification; use 'rle' "
                         "(classified and run-length encoded, the default) or 'octree' "
                         "(classified on the fly, for changing transfer functions)")
    if classification == "octree":
        if method != "shear-warp":
            raise InputError("classification='octree' is a shear-warp path; the ray caster "
                             "classifies itself -- drop classification or use "
                             "method='shear-warp'")
        given = [f"{name}={value!r}" for name, value in (
            ("slice_interpolation", slice_interpolation),
            ("intermediate_scale", intermediate_scale)) if value != 1]
        if voxel_precision not in ("auto", "float32"):
            given.append(f"voxel_precision={voxel_precision!r}")
        if given:
            raise InputError(f"{', '.join(given)} do not apply to classification='octree', "
                             "which classifies the raw voxels on the fly in float32 at the "
                             "volume's own grid; drop them or use classification='rle'")
    return classification


#: The names of the tables a frame built, by the bits of DeviceTables.prepare.
_TABLE_NAMES = {0: (), SHADE_TABLE: ("shade",), CORRECTION_TABLE: ("correction",),
                SHADE_TABLE | CORRECTION_TABLE: ("shade", "correction")}


class FrameTimings(Mapping):
    """One shear-warp frame's timings (see :meth:`Renderer.render`), read off its OpenCL
    profiling events when first looked at: a render loop that never looks pays nothing for
    them (five event queries through PyOpenCL cost a frame tens of microseconds)."""

    def __init__(self, composite_event, tables_event, warp_event, frame_ms, own_ms, **fields):
        self._events = (composite_event, tables_event, warp_event)
        self._frame_ms, self._own_ms, self._fields = frame_ms, own_ms, fields
        self._values = None

    def _computed(self) -> dict:
        if self._values is None:
            composite, tables, warp = self._events
            composite_ms, warp_ms = _event_ms(composite), _event_ms(warp)
            self._values = {
                "composite_ms": composite_ms,
                "tables_ms": _event_ms(tables) if tables else 0.0,
                "warp_ms": warp_ms,
                "host_ms": self._own_ms - _event_span_ms(tables or composite, warp),
                "overhead_ms": self._own_ms - composite_ms - warp_ms,
                "frame_ms": self._frame_ms,
                **self._fields,
            }
            self._events = None
        return self._values

    def __getitem__(self, key):
        return self._computed()[key]

    def __iter__(self):
        return iter(self._computed())

    def __len__(self) -> int:
        return len(self._computed())

    def __repr__(self) -> str:
        return repr(self._computed())


def _event_ms(event) -> float:
    return _event_span_ms(event, event)


def _event_span_ms(first, last) -> float:
    """Device time from the start of ``first`` to the end of ``last`` (get_profiling_info:
    the events' .profile attribute goes through a slow wrapper)."""
    import pyopencl as cl

    return (last.get_profiling_info(cl.profiling_info.END)
            - first.get_profiling_info(cl.profiling_info.START)) * 1e-6
