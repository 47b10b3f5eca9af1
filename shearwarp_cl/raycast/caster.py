"""The OpenCL ray caster's host side: uploads, per-frame geometry, one kernel launch
(``kernels/raycast.cl``, one work-item per pixel). See :mod:`shearwarp_cl.raycast`."""

from __future__ import annotations

import time

import numpy as np

from ..camera import Camera, validate_size
from ..classify import (OPAQUE, ClassifiedVolume, check_scene, classify_volume,
                        validate_thresholds)
from ..errors import InputError
from ..shading import Shading, no_normal_code, shade_table
from ..transfer import TransferFunction
from ..volume import Volume
from ..warp import check_out_array, validate_background
from .occupancy import occupancy_post, occupancy_pre
from .tables import (GRADIENT_TABLE_SIZE, MAX_EYE_OFFSET, NO_TERMINATION, PARALLEL_EPS,
                     centre_pixel, check_post_classification, classification_tables,
                     gradient_unit, light_rows, normal_floor, ray_geometry, shading_frame,
                     unit_normal_matrix, validate_raycast_options, view_matrix)

__all__ = ["RayCaster", "PARAMS"]

#: The kernel's ``ray_params`` struct (kernels/raycast.cl), field for field: 4-byte members
#: only, so the packed record has the C layout on every device.
_F4, _I4 = ("<f4", (4,)), ("<i4", (4,))
PARAMS = np.dtype([
    ("origin", *_F4), ("du", *_F4), ("dv", *_F4), ("dir", *_F4), ("inv_dir", *_F4),
    ("inv_2h", *_F4), ("n0", *_F4), ("n1", *_F4), ("n2", *_F4), ("phong", *_F4),
    ("background", *_F4), ("parallel", *_I4), ("blocks", *_I4), ("cell_max", *_I4),
    ("uc", "<i4"), ("vc", "<i4"), ("nx", "<i4"), ("ny", "<i4"), ("nz", "<i4"),
    ("width", "<i4"), ("height", "<i4"), ("table_last", "<i4"), ("gradient_last", "<i4"),
    ("two_sided", "<i4"), ("step", "<f4"), ("max_ray_opacity", "<f4"), ("value_min", "<f4"),
    ("value_scale", "<f4"), ("gradient_scale", "<f4"), ("normal_eps", "<f4"),
    ("eye_ray", *_F4), ("ray_scale", "<f4"), ("reach_scale", "<f4")])


class RayCaster:
    """OpenCL ray caster of one volume and transfer function (see the module notes).

    Parameters
    ----------
    runtime : shearwarp_cl.device.Runtime
    volume : Volume
    transfer_function : TransferFunction
    shading : Shading or None
    min_voxel_opacity, max_ray_opacity : float
        As for :class:`~shearwarp_cl.Renderer`; ``min_voxel_opacity`` applies to ``"pre"`` only,
        ``max_ray_opacity`` only with ``early_termination``. The defaults, 0 and 1, are those of
        a reference: nothing dropped, every ray integrated to its end.
    step : float
        Sample spacing along the ray in voxel-index units of path length, >= 1/64.
    classification : {"pre", "post"}
    early_termination : bool or None
        Stop a ray once its opacity reaches ``max_ray_opacity``; False integrates it all. None
        (default): stop only when ``max_ray_opacity < 1``.
    classified : ClassifiedVolume, optional
        For ``"pre"``: reuse a classification of the same volume, transfer function and shading
        (a Renderer passes its own) instead of classifying again.
    skip_empty : bool
        Jump over blocks of 8³ cells whose samples are all exactly transparent (a flag per
        block, built once). The same samples are composited either way; off only to measure.

    After :meth:`render`, ``timings`` holds ``raycast_ms`` (OpenCL profiling event),
    ``host_ms`` (geometry and tables), ``read_ms`` and ``frame_ms`` (wall clock);
    ``preprocessing`` the one-off costs in seconds.
    """

    def __init__(self, runtime, volume: Volume, transfer_function: TransferFunction,
                 shading=Shading(), min_voxel_opacity=0.0, max_ray_opacity=1.0, step=0.5,
                 classification="pre", early_termination=None, *,
                 classified: ClassifiedVolume | None = None, skip_empty=True):
        check_scene(volume, transfer_function, shading)
        self.step, self.classification = validate_raycast_options(step, classification)
        self.min_voxel_opacity, self.max_ray_opacity = validate_thresholds(
            min_voxel_opacity, max_ray_opacity)
        if early_termination is None:
            early_termination = self.max_ray_opacity < OPAQUE
        self.early_termination = bool(early_termination)
        self.runtime = runtime
        self.volume = volume
        self.transfer_function = transfer_function
        self.shading = shading
        self.shaded = shading is not None
        self.timings: dict = {}
        self.preprocessing: dict = {}
        nz, ny, nx = volume.shape
        pad = 2 if classification == "post" else 1
        if (nx + 2 * pad) * (ny + 2 * pad) * (nz + 2 * pad) >= 2**31:
            raise InputError(f"volume shape {volume.shape} is too large for the ray caster's "
                             "32-bit voxel indices; crop or downsample it")

        upload = runtime.upload
        dummy = np.zeros(4, np.float32)
        start = time.perf_counter()
        if classification == "pre":
            if classified is None:
                classified = classify_volume(volume, transfer_function, shading)
                self.preprocessing.update(classified.timings)
            elif not isinstance(classified, ClassifiedVolume) or classified.shape != volume.shape:
                raise InputError("classified must be the ClassifiedVolume of this volume")
            if self.shaded and classified.normals is None:
                raise InputError("classified has no normals but shading is on; classify with "
                                 "the same Shading")
            self.channels = classified.channels
            prep = time.perf_counter()
            voxels = np.zeros((nz + 2, ny + 2, nx + 2, self.channels + 1), np.float32)
            stored = classified.stored(self.min_voxel_opacity)
            np.copyto(voxels[1:-1, 1:-1, 1:-1], classified.voxels, where=stored[..., None])
            self._voxels = upload(voxels, "the padded classified voxels")
            occupancy, cell_max = occupancy_pre(voxels)
            del voxels
            if self.shaded:
                codes = np.full((nz + 2, ny + 2, nx + 2), no_normal_code(shading.normal_bits),
                                np.uint16)
                codes[1:-1, 1:-1, 1:-1] = classified.normals
                self._normals = upload(codes, "the padded normal codes")
                del codes
            else:
                self._normals = upload(np.zeros(2, np.uint16), "normals")
            self._scalar = self._tf_table = self._gradient_table = upload(dummy, "dummy")
            self._tables = None
            self.preprocessing["raycast_upload"] = time.perf_counter() - prep
        else:
            check_post_classification(volume, shading)
            self.channels = transfer_function.channels
            scalar = np.pad(volume.data.astype(np.float32), 2, mode="edge")
            self._scalar = upload(scalar, "the padded scalar volume")
            self._tables = classification_tables(transfer_function, volume.value_range)
            table32 = self._tables["table"].astype(np.float32)
            self._tf_table = upload(table32, "the TF table")
            occupancy, cell_max = occupancy_post(scalar, table32[:, 3], self._tables["value_min"],
                                                 self._tables["scale"])
            del scalar
            gt = self._tables["gradient_table"]
            self._gradient_table = upload(dummy if gt is None else gt.astype(np.float32),
                                          "the gradient-opacity table")
            self._voxels = upload(dummy, "dummy")
            self._normals = upload(np.zeros(2, np.uint16), "normals")
            self.preprocessing["raycast_upload"] = time.perf_counter() - start
        self._lights = upload(light_rows(shading).astype(np.float32)
                              if (self.shaded and classification == "post") else dummy, "lights")
        self.skip_empty = bool(skip_empty)
        self.occupied_fraction = float(occupancy.mean())
        self._occupancy = upload(occupancy, "the empty-space flags")
        self._blocks = tuple(int(n) for n in occupancy.shape[::-1])
        self._cell_max = tuple(int(n) for n in cell_max[::-1])
        defines = dict(CHANNELS=self.channels, POST_CLASSIFIED=classification == "post",
                       SHADED=self.shaded, SKIP_EMPTY=self.skip_empty)
        if classification == "post":
            defines["GRADIENT_OPACITY"] = transfer_function.needs_gradient
            defines["NUM_LIGHTS"] = len(shading.lights) if self.shaded else 1
        self._defines = defines
        # Parallel and perspective views each get their specialisation, built on first use.
        self._kernels = {}
        self._out = None
        self._out_size = None

    def render(self, camera, size=(512, 512), background=(0.0, 0.0, 0.0, 0.0), *,
               background_premultiplied=False, out=None) -> np.ndarray:
        """One frame: float32 ``[H, W, 4]`` premultiplied RGBA over ``background``.

        Parameters
        ----------
        camera : Camera or array_like (4, 4)
            The view, like :meth:`shearwarp_cl.Renderer.render`; a 4x4 voxel-index-to-image
            matrix is taken as :meth:`Camera.from_matrix` would.
        size : (W, H)
        background : sequence of float
            Straight RGBA, gray or RGB, like :class:`~shearwarp_cl.Renderer`; already
            premultiplied RGBA with ``background_premultiplied``.
        out : ndarray, optional
            A C-contiguous float32 ``[H, W, 4]`` array to write the frame into.
        """
        import pyopencl as cl

        start = time.perf_counter()
        width, height = validate_size(size)
        if isinstance(camera, Camera):
            camera = camera.matrix(self.volume.shape, self.volume.spacing, (width, height))
        m = view_matrix(camera)
        if background_premultiplied:
            bg = np.asarray(background, dtype=np.float32).ravel()
            if bg.shape != (4,):
                raise InputError("a premultiplied background must be 4 numbers (r, g, b, a)")
        else:
            bg = validate_background(background)
        geometry = ray_geometry(m, self.volume.shape)
        perspective = geometry["perspective"]
        nz, ny, nx = self.volume.shape
        if perspective:
            d = np.zeros(3)
            parallel = np.zeros(3, dtype=bool)
            inv_dir = np.zeros(3)
        else:
            d = geometry["dir"]
            parallel = np.abs(d) < PARALLEL_EPS
            inv_dir = np.where(parallel, 0.0, 1.0 / np.where(parallel, 1.0, d))
        queue = self.runtime.queue
        ctx = self.runtime.context

        shade_buf = None
        rows = [np.zeros(3)] * 3
        phong = (0.0, 0.0, 0.0, 1.0)
        two_sided = 0
        if self.shaded:
            normal_to_eye = shading_frame(m, self.volume.shape, self.volume.spacing)
            two_sided = int(self.shading.two_sided)
            phong = (self.shading.ambient, self.shading.diffuse, self.shading.specular,
                     self.shading.shininess)
            if self.classification == "pre":
                table = np.stack(shade_table(self.shading, normal_to_eye), axis=1)
                shade_buf = self.runtime.upload(table.astype(np.float32), "the shading table")
            else:
                rows = list(unit_normal_matrix(normal_to_eye))
        if shade_buf is None:
            shade_buf = self.runtime.upload(np.zeros((1, 2), np.float32), "the shading table")
        if self._out_size != (width, height):
            self.runtime.check_allocation(width * height * 16, "the output image")
            self._out = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, width * height * 16)
            self._out_size = (width, height)
        tables = self._tables or {"value_min": 0.0, "scale": 0.0, "table": np.zeros((2, 4)),
                                  "gradient_table": None, "gradient_scale": 0.0}
        gradient_last = GRADIENT_TABLE_SIZE - 1 if tables["gradient_table"] is not None else 1
        # Post-classified gradients in range units per mm (module notes), float64 to float32.
        unit = gradient_unit(self.volume.value_range)
        sz, sy, sx = self.volume.spacing
        uc, vc, origin = centre_pixel(m, self.volume.shape, (width, height), geometry)
        max_ray = self.max_ray_opacity if self.early_termination else NO_TERMINATION
        local = self.runtime.local_size("raycast")
        global_size = self.runtime.launch_size((width, height), local)
        host_ms = (time.perf_counter() - start) * 1e3
        params = np.zeros((), PARAMS)
        params["origin"][:3] = origin
        params["du"][:3], params["dv"][:3] = geometry["du"], geometry["dv"]
        params["dir"][:3], params["inv_dir"][:3] = d, inv_dir
        params["inv_2h"][:3] = (0.5 / (sx * unit), 0.5 / (sy * unit), 0.5 / (sz * unit))
        params["n0"][:3], params["n1"][:3], params["n2"][:3] = rows
        params["phong"] = phong
        params["background"] = bg
        params["parallel"][:3] = parallel
        params["blocks"][:3] = self._blocks
        params["cell_max"][:3] = self._cell_max
        params["uc"], params["vc"] = uc, vc
        params["nx"], params["ny"], params["nz"] = nx, ny, nz
        params["width"], params["height"] = width, height
        params["table_last"] = tables["table"].shape[0] - 1
        params["gradient_last"] = gradient_last
        params["two_sided"] = two_sided
        params["step"] = self.step
        params["max_ray_opacity"] = max_ray
        params["value_min"], params["value_scale"] = tables["value_min"], tables["scale"]
        params["gradient_scale"] = tables["gradient_scale"] * unit
        params["normal_eps"] = normal_floor(self.volume)
        if perspective:
            # float64 here: the eye may lie far from the volume, where float32 p0 - E would
            # keep no digit of the pixel's offset.
            eye_ray = origin - geometry["eye"]
            length = float(np.linalg.norm(eye_ray))
            scale = min(1.0, MAX_EYE_OFFSET / length) if length > 0.0 else 1.0
            params["eye_ray"][:3] = scale * eye_ray
            params["ray_scale"] = scale
            params["reach_scale"] = min(1.0 / scale, 1e20)
        kernel = self._kernels.get(perspective)
        if kernel is None:
            kernel = self._kernels[perspective] = self.runtime.kernel(
                "raycast.cl", "raycast", PERSPECTIVE=perspective, **self._defines)
        event = kernel(
            queue, global_size, local,
            self._voxels, self._normals, shade_buf, self._scalar, self._tf_table,
            self._gradient_table, self._lights, self._occupancy, params, self._out)
        if out is None:
            image = np.empty((height, width, 4), dtype=np.float32)
        else:
            check_out_array(out, (width, height))
            image = out
        read_start = time.perf_counter()
        cl.enqueue_copy(queue, image, self._out, wait_for=[event])
        read_ms = (time.perf_counter() - read_start) * 1e3
        self.timings = {
            "raycast_ms": (event.profile.end - event.profile.start) * 1e-6,
            "host_ms": host_ms,
            "read_ms": read_ms,
            "frame_ms": (time.perf_counter() - start) * 1e3,
        }
        return image
