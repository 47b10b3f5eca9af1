"""Reference ray caster: trilinear sampling at fine steps, the accuracy ground truth.

Shear-warp is an approximation (2-D resampling within slices, one sample per slice); this
module integrates the same classified field along every viewing ray with trilinear
interpolation and a step of the caller's choosing, so the price of each approximation can be
put in numbers. ``kernels/raycast.cl`` is the OpenCL implementation (one work-item per pixel),
:func:`raycast_golden` the float64 NumPy oracle written from the same math.

Ray and sampling rule
---------------------
The camera matrix ``M`` maps voxel-index points ``p = (x, y, z)`` to ``(u, v, w)`` (see
:mod:`shearwarp_cl.camera`). The ray of pixel ``(u, v)`` is ``p(s) = p0 + s * d``: ``p0`` is its
point at depth ``w = 0``, ``d = M⁻¹ e_w / |M⁻¹ e_w|`` the unit direction in voxel-index space,
and ``s`` path length in voxel-index units, growing away from the viewer. The field is supported
on the padded box ``(-1, n)`` per axis; the ray enters it at ``s_enter`` and leaves at ``s_exit``.

Samples lie on the lattice ``s_m = (m + 0.5) * step``, ``m`` integer, anchored at the depth-0
plane (through the volume centre for orbit cameras): every ``m`` with
``s_enter < s_m < s_exit`` is taken, front to back. Every ray therefore samples the same planes
of constant depth, with no per-pixel phase. A sample stands for a segment of length ``step``:
its opacity is corrected to ``alpha' = 1 - (1 - alpha) ** step`` and its premultiplied colour
scaled by ``alpha' / alpha``, then composited with "over". With early termination a ray stops
once its opacity reaches ``max_ray_opacity``; without, it integrates the whole segment.

Classification
--------------
``"pre"`` (the shear-warp path's semantics): the premultiplied classified voxels of
:func:`~shearwarp_cl.classify.classify_volume`, zero where not stored
(``opacity <= min_voxel_opacity``), shaded per voxel with the frame's shading table
(``colour * D[code] + opacity * S[code]``), are interpolated trilinearly, zero-padded: the field
fades to zero between the outermost voxel centres and one voxel beyond.

``"post"``: the raw scalar (as float32) is interpolated trilinearly, coordinates clamped to the
volume (edge values beyond it), then classified through a dense table of the transfer function
over the data range ``[vmin, vmax]`` (:data:`TABLE_SIZE` entries, linear interpolation). The
classified sample is multiplied by the zero-padded trilinear weight of the volume's indicator
(1 inside the outermost voxel centres, fading to 0 one voxel beyond), so the support is the same
as for ``"pre"``. Shading is Phong, per sample, from the gradient of the interpolated field by
central differences one voxel apart (per mm: divided by twice the spacing), ``n = -∇f`` mapped to
eye space by the view's ``normal_to_eye`` (scaled to unit norm) and normalised; where ``|n|`` is
below ``max(NORMAL_EPS * (vmax - vmin), 2**-20 * max(|vmin|, |vmax|)) / min(spacing)`` it is
divided by that floor instead, so flat regions fade to ambient rather than speckle (the second
term, some 16 float32 ulps of the data, keeps rounding noise from becoming a normal where the
range is tiny next to the values, or zero). The gradient is computed in units of the data range
``R = vmax - vmin`` per mm (of the data's magnitude for a constant volume, see
:func:`gradient_unit`), and the floor with it, so that the normals do not depend on the data's
scale: in data units per mm, float32 squares of the gradient overflow beyond about 1.8e19 and
underflow below about 1e-19. Gradient opacity looks up ``R * |∇f / R|``.
``min_voxel_opacity`` does not apply: samples are what the transfer function says. Up to
:data:`MAX_POST_LIGHTS` lights.

Speed
-----
The kernel skips empty space exactly: a flag per block of 8³ cells (built once per volume and
transfer function) says whether any sample inside can be non-transparent -- any voxel the block
reads has opacity > 0 (``"pre"``), or the table has opacity > 0 within the block's value range
(``"post"``) -- and a ray jumps to the last sample before an empty block's exit. The composited
samples are the same as without the skip.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .camera import Camera, validate_size
from .classify import ClassifiedVolume, check_scene, classify_volume, validate_thresholds
from .errors import InputError
from .factor import factorize_view
from .golden import shaded_voxels
from .shading import Shading, no_normal_code, shade_table
from .transfer import TransferFunction
from .volume import Volume
from .warp import check_out_array, validate_background

__all__ = ["RayCaster", "raycast_golden", "ray_geometry", "classification_tables",
           "validate_raycast_options", "CLASSIFICATIONS", "MIN_STEP", "TABLE_SIZE",
           "GRADIENT_TABLE_SIZE", "MAX_POST_LIGHTS", "NORMAL_EPS"]

CLASSIFICATIONS = ("pre", "post")
#: Smallest step accepted, in voxel-index units: finer steps only multiply the cost.
MIN_STEP = 1.0 / 64.0
#: Entries of the post-classification table over [vmin, vmax].
TABLE_SIZE = 4096
#: Entries of the gradient-opacity factor table over [0, last control point].
GRADIENT_TABLE_SIZE = 1024
#: Lights the post-classified shading evaluates per sample.
MAX_POST_LIGHTS = 4
#: Relative gradient floor of the post-classified normals (see the module notes).
NORMAL_EPS = 1e-3
#: A ray direction component below this is treated as parallel to that axis's slabs.
PARALLEL_EPS = 1e-9
#: Without early termination the kernel gets this as max_ray_opacity: never reached.
NO_TERMINATION = 2.0


def validate_raycast_options(step, classification) -> tuple[float, str]:
    """Check a ray-casting step (voxel-index units, >= 1/64) and classification name."""
    if isinstance(step, (bool, np.bool_)):
        raise InputError(f"step={step!r} must be a number of voxel-index units, e.g. 0.5")
    try:
        value = float(step)
    except (TypeError, ValueError):
        raise InputError(f"step={step!r} must be a number of voxel-index units, e.g. 0.5") from None
    if not math.isfinite(value) or value <= 0.0:
        raise InputError(f"step={step!r} must be finite and > 0 (voxel-index units, e.g. 0.5)")
    if value < MIN_STEP:
        raise InputError(f"step={value:g} is below the finest step 1/64 = {MIN_STEP:g} voxel; "
                         "finer steps only multiply the cost (use e.g. 1/8 for reference images)")
    if not isinstance(classification, str) or classification not in CLASSIFICATIONS:
        raise InputError(f"classification={classification!r} must be 'pre' (interpolate the "
                         "classified voxels, as shear-warp does) or 'post' (interpolate the data, "
                         "then classify each sample)")
    return value, classification


def _check_post(volume, shading):
    if shading is not None and len(shading.lights) > MAX_POST_LIGHTS:
        raise InputError(f"post-classified ray casting shades with at most {MAX_POST_LIGHTS} "
                         f"lights, the Shading has {len(shading.lights)}; drop some or use "
                         "classification='pre'")
    if shading is not None and min(volume.shape) < 2:
        raise InputError(f"volume shape {volume.shape} has an axis shorter than 2 voxels; "
                         "shading needs a gradient")


def _view_matrix(matrix) -> np.ndarray:
    if isinstance(matrix, Camera):
        raise InputError("render() takes the 4x4 matrix; use camera.matrix(volume.shape, "
                         "volume.spacing, size) or Renderer(..., method='raycast')")
    # Camera.from_matrix validates (4x4, finite, parallel, invertible) and normalises.
    return Camera.from_matrix(matrix).matrix((1, 1, 1), (1.0, 1.0, 1.0), (1, 1))


def ray_geometry(matrix) -> dict:
    """Per-pixel ray parameters of a parallel view matrix, float64.

    Returns ``origin`` (the voxel-index point of pixel (0, 0) at depth 0), ``du`` and ``dv`` (its
    change per pixel column and row) and ``dir`` (unit ray direction in voxel-index space): the
    ray of pixel ``(u, v)`` is ``origin + u * du + v * dv + s * dir``.
    """
    m = _view_matrix(matrix)
    inverse = np.linalg.inv(m[:3, :3])
    direction = inverse[:, 2]
    return {
        "origin": -inverse @ m[:3, 3],
        "du": inverse[:, 0].copy(),
        "dv": inverse[:, 1].copy(),
        "dir": direction / np.linalg.norm(direction),
    }


def classification_tables(transfer_function: TransferFunction, value_range,
                          size: int = TABLE_SIZE, gradient_size: int = GRADIENT_TABLE_SIZE) -> dict:
    """The post-classification tables, float64: they define what a post-classified sample is.

    ``table`` (size, 4): unpremultiplied colour (gray in column 0 for a gray function) and
    opacity at ``size`` values evenly spaced over ``value_range = (vmin, vmax)``; ``scale`` turns
    ``value - vmin`` into a table coordinate. When the function has gradient opacity,
    ``gradient_table`` (gradient_size,) holds its factor over ``[0, last control point]`` and
    ``gradient_scale`` the magnitude-to-coordinate factor; beyond the last point it is constant.
    """
    vmin, vmax = (float(v) for v in value_range)
    values = np.linspace(vmin, vmax, size)
    op_x, op_y = (np.array(c) for c in zip(*transfer_function.opacity_points))
    col_x = np.array([p[0] for p in transfer_function.color_points])
    col_y = np.array([p[1] for p in transfer_function.color_points])
    table = np.zeros((size, 4))
    table[:, 3] = np.interp(values, op_x, op_y)
    for c in range(1 if transfer_function.is_gray else 3):
        table[:, c] = np.interp(values, col_x, col_y[:, c])
    out = {"table": table, "value_min": vmin,
           "scale": (size - 1) / (vmax - vmin) if vmax > vmin else 0.0,
           "gradient_table": None, "gradient_scale": 0.0}
    if transfer_function.needs_gradient:
        g_x, g_y = (np.array(c) for c in zip(*transfer_function.gradient_opacity_points))
        top = float(g_x[-1]) if g_x[-1] > 0 else 1.0
        out["gradient_table"] = np.interp(np.linspace(0.0, top, gradient_size), g_x, g_y)
        out["gradient_scale"] = (gradient_size - 1) / top
    return out


#: Relative floor of the post-classified normals against the data's magnitude: some 16 float32
#: ulps, above the rounding noise of the interpolated field (see the module notes).
MAGNITUDE_EPS = 2.0 ** -20


def gradient_unit(value_range) -> float:
    """The value unit R of the post-classified gradients: ``vmax - vmin``; for a constant volume
    ``max(|vmin|, |vmax|)`` (1 for zeros), where any gradient is zero anyway."""
    vmin, vmax = (float(v) for v in value_range)
    if vmax > vmin:
        return vmax - vmin
    magnitude = max(abs(vmin), abs(vmax))
    return magnitude if magnitude > 0.0 else 1.0


def _normal_floor(volume) -> float:
    """The normals' floor in range units per mm (see the module notes)."""
    vmin, vmax = volume.value_range
    unit = gradient_unit(volume.value_range)
    relative = max(NORMAL_EPS * (vmax - vmin), MAGNITUDE_EPS * max(abs(vmin), abs(vmax))) / unit
    # >= NORMAL_EPS unless the volume is constant (2**-20 then; NORMAL_EPS for all zeros)
    return (relative if relative > 0.0 else NORMAL_EPS) / min(volume.spacing)


def _centre_pixel(matrix, shape, size, geometry) -> tuple[int, int, np.ndarray]:
    """``(uc, vc, origin)``: the image pixel nearest the projection of the volume centre and its
    depth-0 point, float64. The kernel's rays start from it, ``origin + (u - uc) du + (v - vc) dv``,
    so that their float32 positions do not cancel where pixel (0, 0) lies far from the volume."""
    nz, ny, nx = shape
    width, height = size
    centre = np.array([(nx - 1) / 2.0, (ny - 1) / 2.0, (nz - 1) / 2.0, 1.0])
    u, v = (np.asarray(matrix, dtype=np.float64) @ centre)[:2]
    uc = int(np.clip(np.rint(u), 0, width - 1))
    vc = int(np.clip(np.rint(v), 0, height - 1))
    return uc, vc, geometry["origin"] + uc * geometry["du"] + vc * geometry["dv"]


def _unit_normal_matrix(normal_to_eye) -> np.ndarray:
    n = np.asarray(normal_to_eye, dtype=np.float64)
    return n / np.linalg.norm(n, 2)


def _light_rows(shading) -> np.ndarray:
    """(L, intensity), (H, has_half) per light, as the kernel wants them."""
    rows = np.zeros((2 * max(1, len(shading.lights)), 4))
    view = np.array([0.0, 0.0, -1.0])
    for i, light in enumerate(shading.lights):
        rows[2 * i, :3] = light.direction
        rows[2 * i, 3] = light.intensity
        half = np.asarray(light.direction) + view
        norm = float(np.linalg.norm(half))
        if norm > 1e-12 and shading.specular > 0:
            rows[2 * i + 1, :3] = half / norm
            rows[2 * i + 1, 3] = 1.0
    return rows


#: Empty-space blocks are 2**BLOCK_SHIFT cells a side (must match kernels/raycast.cl).
BLOCK_SHIFT = 3


def _block_reduce(array, ufunc, fill):
    """Per block of 8 cells a side, ``ufunc`` over the voxels the block's cells read: voxels
    ``8b .. 8b + 8`` per axis (a cell's trilinear footprint reaches one voxel further). Returns
    the block array and, per axis (z, y, x), the largest cell base index."""
    size = 1 << BLOCK_SHIFT
    cell_max = tuple(n - 2 for n in array.shape)
    for axis, top in enumerate(cell_max):
        nb = (top >> BLOCK_SHIFT) + 1
        need = size * nb + 1
        a = np.moveaxis(array, axis, 0)
        if a.shape[0] < need:
            a = np.concatenate([a, np.full((need - a.shape[0],) + a.shape[1:], fill, a.dtype)])
        a = a[:need]
        core = ufunc.reduce(a[:size * nb].reshape((nb, size) + a.shape[1:]), axis=1)
        array = np.moveaxis(ufunc(core, a[size::size]), 0, axis)
    return array, cell_max


def occupancy_pre(padded_voxels):
    """Block flags for padded classified voxels ``[z, y, x, C+1]``: 1 where any voxel a block
    reads has opacity > 0 (elsewhere every sample is exactly zero)."""
    flags, cell_max = _block_reduce(padded_voxels[..., -1] > 0, np.logical_or, False)
    return flags.astype(np.uint8), cell_max


def occupancy_post(padded_scalar, alpha_table, value_min, scale):
    """Block flags for the edge-padded scalar: 1 where the transfer function's table has
    nonzero opacity anywhere within (one entry beyond) the block's value range."""
    lo, cell_max = _block_reduce(padded_scalar, np.minimum, np.inf)
    hi, _ = _block_reduce(padded_scalar, np.maximum, -np.inf)
    last = alpha_table.shape[0] - 1
    i_lo = np.clip(np.floor((lo.astype(np.float64) - value_min) * scale) - 1, 0, last).astype(np.int64)
    i_hi = np.clip(np.floor((hi.astype(np.float64) - value_min) * scale) + 2, 0, last).astype(np.int64)
    count = np.concatenate([[0], np.cumsum(alpha_table > 0)])
    return (count[i_hi + 1] - count[i_lo] > 0).astype(np.uint8), cell_max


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
        ``max_ray_opacity`` only with ``early_termination``.
    step : float
        Sample spacing along the ray in voxel-index units of path length, >= 1/64.
    classification : {"pre", "post"}
    early_termination : bool
        Stop a ray once its opacity reaches ``max_ray_opacity``; False integrates it all.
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
                 shading=Shading(), min_voxel_opacity=0.05, max_ray_opacity=0.95, step=0.5,
                 classification="pre", early_termination=True, *,
                 classified: ClassifiedVolume | None = None, skip_empty=True):
        check_scene(volume, transfer_function, shading)
        self.step, self.classification = validate_raycast_options(step, classification)
        self.min_voxel_opacity, self.max_ray_opacity = validate_thresholds(
            min_voxel_opacity, max_ray_opacity)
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
            _check_post(volume, shading)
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
        self._lights = upload(_light_rows(shading).astype(np.float32)
                              if (self.shaded and classification == "post") else dummy, "lights")
        self.skip_empty = bool(skip_empty)
        self.occupied_fraction = float(occupancy.mean())
        self._occupancy = upload(occupancy, "the empty-space flags")
        self._blocks = cltypes_int4(occupancy.shape[::-1])
        self._cell_max = cltypes_int4(cell_max[::-1])
        defines = dict(CHANNELS=self.channels, POST_CLASSIFIED=classification == "post",
                       SHADED=self.shaded, SKIP_EMPTY=self.skip_empty)
        if classification == "post":
            defines["GRADIENT_OPACITY"] = transfer_function.needs_gradient
            defines["NUM_LIGHTS"] = len(shading.lights) if self.shaded else 1
        self._kernel = runtime.kernel("raycast.cl", "raycast", **defines)
        self._out = None
        self._out_size = None

    def render(self, matrix, size=(512, 512), background=(0.0, 0.0, 0.0, 0.0), *,
               background_premultiplied=False, out=None) -> np.ndarray:
        """One frame for the 4x4 voxel-index-to-image ``matrix``: float32 ``[H, W, 4]``
        premultiplied RGBA over ``background`` (straight RGBA, gray or RGB, like
        :class:`~shearwarp_cl.Renderer`; already premultiplied RGBA with
        ``background_premultiplied``), written into ``out`` when given (a C-contiguous float32
        ``[H, W, 4]`` array)."""
        import pyopencl as cl
        from pyopencl import cltypes

        start = time.perf_counter()
        width, height = validate_size(size)
        m = _view_matrix(matrix)
        if background_premultiplied:
            bg = np.asarray(background, dtype=np.float32).ravel()
            if bg.shape != (4,):
                raise InputError("a premultiplied background must be 4 numbers (r, g, b, a)")
        else:
            bg = validate_background(background)
        geometry = ray_geometry(m)
        nz, ny, nx = self.volume.shape
        d = geometry["dir"]
        parallel = np.abs(d) < PARALLEL_EPS
        inv_dir = np.where(parallel, 0.0, 1.0 / np.where(parallel, 1.0, d))
        f4 = lambda a, w=0.0: cltypes.make_float4(*[float(x) for x in a], w)  # noqa: E731
        queue = self.runtime.queue
        ctx = self.runtime.context

        shade_buf = None
        rows = [np.zeros(3)] * 3
        phong = (0.0, 0.0, 0.0, 1.0)
        two_sided = 0
        if self.shaded:
            view = factorize_view(m, self.volume.shape, self.volume.spacing)
            two_sided = int(self.shading.two_sided)
            phong = (self.shading.ambient, self.shading.diffuse, self.shading.specular,
                     self.shading.shininess)
            if self.classification == "pre":
                table = np.stack(shade_table(self.shading, view.normal_to_eye), axis=1)
                shade_buf = self.runtime.upload(table.astype(np.float32), "the shading table")
            else:
                rows = list(_unit_normal_matrix(view.normal_to_eye))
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
        uc, vc, origin = _centre_pixel(m, self.volume.shape, (width, height), geometry)
        max_ray = self.max_ray_opacity if self.early_termination else NO_TERMINATION
        local = self.runtime.local_size("raycast")
        global_size = self.runtime.launch_size((width, height), local)
        host_ms = (time.perf_counter() - start) * 1e3
        event = self._kernel(
            queue, global_size, local,
            self._voxels, self._normals, shade_buf, self._scalar, self._tf_table,
            self._gradient_table, self._lights, self._occupancy, self._blocks, self._cell_max,
            f4(origin), np.int32(uc), np.int32(vc),
            f4(geometry["du"]), f4(geometry["dv"]), f4(d), f4(inv_dir),
            cltypes.make_int4(*[int(p) for p in parallel], 0),
            np.int32(nx), np.int32(ny), np.int32(nz),
            np.float32(self.step), np.float32(max_ray),
            np.float32(tables["value_min"]), np.float32(tables["scale"]),
            np.int32(tables["table"].shape[0] - 1),
            np.float32(tables["gradient_scale"] * unit), np.int32(gradient_last),
            f4((0.5 / (sx * unit), 0.5 / (sy * unit), 0.5 / (sz * unit))),
            f4(rows[0]), f4(rows[1]), f4(rows[2]),
            cltypes.make_float4(*[float(p) for p in phong]),
            np.float32(_normal_floor(self.volume)), np.int32(two_sided),
            np.int32(width), np.int32(height),
            cltypes.make_float4(*[float(b) for b in bg]),
            self._out)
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


def cltypes_int4(values):
    from pyopencl import cltypes

    return cltypes.make_int4(*[int(v) for v in values], 0)


# -- the float64 oracle ------------------------------------------------------------------------


def _trilinear(padded, x, y, z):
    """Trilinear interpolation of an array ``[z, y, x, ...]`` at array coordinates, as nested
    lerps ``a + w (b - a)`` along x, then y, then z, like the kernel: equal corners give their
    value exactly (a weighted sum of the eight would leave rounding noise, which the
    post-classified gradient of a constant region would turn into a random normal)."""
    shape = np.array(padded.shape[:3])[::-1] - 2  # largest base index per axis (x, y, z)
    bases, weights = [], []
    for c, top in zip((x, y, z), shape):
        b = np.clip(np.floor(c), 0, top).astype(np.int64)
        bases.append(b)
        weights.append(c - b)
    (bx, by, bz), (wx, wy, wz) = bases, weights
    extra = (slice(None),) + (None,) * (padded.ndim - 3)
    wx, wy, wz = wx[extra], wy[extra], wz[extra]

    def lerp(a, b, w):
        return a + w * (b - a)

    def along_x(dz, dy):
        return lerp(padded[bz + dz, by + dy, bx], padded[bz + dz, by + dy, bx + 1], wx)

    c0 = lerp(along_x(0, 0), along_x(0, 1), wy)
    c1 = lerp(along_x(1, 0), along_x(1, 1), wy)
    return lerp(c0, c1, wz)


def _clamped_field(data):
    """f(x, y, z): trilinear interpolation of ``data`` with coordinates clamped to the volume."""
    data = np.asarray(data, dtype=np.float64)
    nz, ny, nx = data.shape
    # One row of edge values keeps the upper corner inside the array at the clamp.
    padded = np.pad(data, ((0, 1), (0, 1), (0, 1)), mode="edge")

    def f(x, y, z):
        return _trilinear(padded, np.clip(x, 0, nx - 1), np.clip(y, 0, ny - 1),
                          np.clip(z, 0, nz - 1))
    return f


def raycast_golden(volume, transfer_function, camera, size=(512, 512), shading=Shading(),
                   min_voxel_opacity=0.05, max_ray_opacity=0.95, step=0.5, classification="pre",
                   early_termination=True, background=(0.0, 0.0, 0.0, 0.0),
                   return_ambiguous=False):
    """Ray cast like :class:`RayCaster`, in float64 NumPy, from the math of the module notes.

    Vectorised over the pixels, one iteration per sample plane. ``camera`` is a
    :class:`~shearwarp_cl.Camera` or a 4x4 matrix. Returns float32 ``[H, W, 4]`` premultiplied
    RGBA; with ``return_ambiguous`` also a boolean ``[H, W]`` mask of pixels where early
    termination is ambiguous (opacity within 1e-5 of ``max_ray_opacity`` while the next sample
    would add over 1e-4): there a float32 implementation may legitimately stop one sample apart.
    """
    check_scene(volume, transfer_function, shading)
    step, classification = validate_raycast_options(step, classification)
    min_voxel_opacity, max_ray_opacity = validate_thresholds(min_voxel_opacity, max_ray_opacity)
    width, height = validate_size(size)
    bg = validate_background(background).astype(np.float64)
    if isinstance(camera, Camera):
        matrix = camera.matrix(volume.shape, volume.spacing, (width, height))
    else:
        matrix = _view_matrix(camera)
    geometry = ray_geometry(matrix)
    nz, ny, nx = volume.shape
    counts = np.array([nx, ny, nz], dtype=np.float64)
    channels = transfer_function.channels

    # Rays: p(s) = p0 + s d, clipped to the padded box (-1, n).
    v_idx, u_idx = np.mgrid[0:height, 0:width].astype(np.float64)
    p0 = (geometry["origin"] + u_idx[..., None] * geometry["du"]
          + v_idx[..., None] * geometry["dv"]).reshape(-1, 3)
    d = geometry["dir"]
    lo = np.full(p0.shape[0], -np.inf)
    hi = np.full(p0.shape[0], np.inf)
    for a in range(3):
        if abs(d[a]) < PARALLEL_EPS:
            outside = (p0[:, a] <= -1.0) | (p0[:, a] >= counts[a])
            hi[outside] = -np.inf
            continue
        t1 = (-1.0 - p0[:, a]) / d[a]
        t2 = (counts[a] - p0[:, a]) / d[a]
        lo = np.maximum(lo, np.minimum(t1, t2))
        hi = np.minimum(hi, np.maximum(t1, t2))
    hit = hi > lo
    m_first = np.where(hit, np.floor(np.where(hit, lo, 0) / step - 0.5) + 1, 0).astype(np.int64)
    m_last = np.where(hit, np.ceil(np.where(hit, hi, 0) / step - 0.5) - 1, -1).astype(np.int64)

    # The sampled field.
    if classification == "pre":
        classified = classify_volume(volume, transfer_function, shading)
        normal_to_eye = factorize_view(matrix, volume.shape, volume.spacing).normal_to_eye
        voxels = shaded_voxels(classified.voxels, classified.normals, shading, normal_to_eye)
        voxels[~classified.stored(min_voxel_opacity)] = 0.0
        padded = np.zeros((nz + 2, ny + 2, nx + 2, channels + 1))
        padded[1:-1, 1:-1, 1:-1] = voxels
        del voxels

        def sample(x, y, z):
            return _trilinear(padded, x + 1.0, y + 1.0, z + 1.0)
    else:
        _check_post(volume, shading)
        f = _clamped_field(volume.data.astype(np.float32))
        tables = classification_tables(transfer_function, volume.value_range)
        table, scale, vmin = tables["table"], tables["scale"], tables["value_min"]
        gtable = tables["gradient_table"]
        spacing_xyz = np.array(volume.spacing[::-1], dtype=np.float64)
        unit = gradient_unit(volume.value_range)   # gradients in range units per mm
        half_inv = 0.5 / (spacing_xyz * unit)
        if shading is not None:
            view = factorize_view(matrix, volume.shape, volume.spacing)
            to_eye = _unit_normal_matrix(view.normal_to_eye)
            floor = _normal_floor(volume)
            lights = _light_rows(shading)

        def lookup(tab, coordinate):
            last = tab.shape[0] - 1
            t = np.clip(coordinate, 0.0, last)
            i0 = np.minimum(t.astype(np.int64), last - 1)
            frac = t - i0
            if tab.ndim == 2:
                frac = frac[:, None]
            return tab[i0] + frac * (tab[i0 + 1] - tab[i0])

        def weight(c, n):
            return np.clip(np.minimum(c + 1.0, n - c), 0.0, 1.0)

        def sample(x, y, z):
            mask = weight(x, nx) * weight(y, ny) * weight(z, nz)
            entry = lookup(table, (f(x, y, z) - vmin) * scale)
            alpha = entry[:, 3] * mask
            colour = entry[:, :channels].copy()
            if shading is not None or gtable is not None:
                g = np.stack([(f(x + 1, y, z) - f(x - 1, y, z)),
                              (f(x, y + 1, z) - f(x, y - 1, z)),
                              (f(x, y, z + 1) - f(x, y, z - 1))], axis=-1) * half_inv
            if gtable is not None:
                alpha = alpha * lookup(gtable, np.linalg.norm(g, axis=-1)
                                       * (tables["gradient_scale"] * unit))
            if shading is not None:
                n = -g @ to_eye.T
                n = n / np.maximum(np.linalg.norm(n, axis=-1), floor)[:, None]
                dsum = np.zeros(n.shape[0])
                ssum = np.zeros(n.shape[0])
                for light, half in zip(lights[0::2], lights[1::2]):
                    dd = n @ light[:3]
                    hh = n @ half[:3]
                    dd, hh = (np.abs(dd), np.abs(hh)) if shading.two_sided else \
                        (np.maximum(dd, 0.0), np.maximum(hh, 0.0))
                    dsum += light[3] * dd
                    if half[3] > 0:
                        ssum += light[3] * hh ** shading.shininess
                D = shading.ambient + shading.diffuse * dsum
                S = shading.specular * ssum
                colour = colour * D[:, None] + S[:, None]
            return np.concatenate([colour * alpha[:, None], alpha[:, None]], axis=-1)

    # Front-to-back compositing, one sample plane at a time, only over the rays it crosses.
    acc = np.zeros((p0.shape[0], channels + 1))
    ambiguous = np.zeros(p0.shape[0], dtype=bool)
    limit = max_ray_opacity if early_termination else np.inf
    if hit.any():
        for m in range(int(m_first[hit].min()), int(m_last[hit].max()) + 1):
            rays = np.flatnonzero((m_first <= m) & (m <= m_last) & (acc[:, -1] < limit))
            if rays.size == 0:
                continue
            s = (m + 0.5) * step
            p = p0[rays] + s * d
            value = sample(p[:, 0], p[:, 1], p[:, 2])
            alpha = value[:, -1]
            with np.errstate(divide="ignore"):  # alpha = 1: log1p(-1) = -inf, corrected 1
                corrected = -np.expm1(step * np.log1p(-np.clip(alpha, 0.0, 1.0)))
            ratio = np.divide(corrected, alpha, out=np.zeros_like(alpha), where=alpha > 0)
            before = acc[rays, -1]
            acc[rays] += ((1.0 - before) * ratio)[:, None] * value
            if early_termination:
                # The ray was just below the limit and this sample counted, or just above it
                # (float64) while float32 may still have taken the next one.
                after = acc[rays, -1]
                ambiguous[rays] |= ((np.abs(before - max_ray_opacity) < 1e-5)
                                    & ((1.0 - before) * corrected > 1e-4))
                ambiguous[rays] |= np.abs(after - max_ray_opacity) < 1e-5

    image = acc.reshape(height, width, channels + 1)
    if channels == 1:
        image = np.concatenate([np.repeat(image[..., :1], 3, axis=-1), image[..., 1:]], axis=-1)
    final = (image + (1.0 - image[..., 3:]) * bg).astype(np.float32)
    if not return_ambiguous:
        return final
    return final, ambiguous.reshape(height, width)
