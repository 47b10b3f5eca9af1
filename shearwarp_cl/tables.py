"""The compositing stage's per-frame lookup tables, built on the device.

A frame needs two tables: the shade table (Phong per quantised normal, for the frame's view of
the lights) and the opacity-correction table (``alpha'/alpha`` for the frame's path length per
slice). Both are computed by one small kernel (``kernels/frame_tables.cl``) into buffers that
stay on the device, so a frame uploads no table and waits for nothing. The float64 definitions
they reproduce are :func:`shearwarp_cl.shading.shade_table` and :func:`correction_table`.
"""

from __future__ import annotations

import numpy as np

from .shading import VIEW_DIRECTION, Shading, normal_table

__all__ = ["CORRECTION_SIZE", "DeviceTables", "correction_table"]

#: Intervals of the opacity-correction table, which the kernel interpolates linearly: ``alpha'``
#: errs by about 3e-6 at most for the steepest shear (path sqrt(3)).
CORRECTION_SIZE = 4096


def correction_table(path_length: float, size: int = CORRECTION_SIZE) -> np.ndarray:
    """``alpha' / alpha`` at ``alpha = 0, 1/size, ..., 1`` for a ray crossing ``path_length``
    voxel-index units per slice, where ``alpha' = 1 - (1 - alpha) ** path_length``.

    Tabulating the ratio instead of ``alpha'`` keeps colour and opacity scaled alike and is
    smooth at 0, where the ratio tends to ``path_length``. float32, ``size + 1`` entries.
    """
    alpha = np.linspace(0.0, 1.0, size + 1)
    ratio = np.empty_like(alpha)
    ratio[0] = path_length
    # -expm1(p * log1p(-a)) is 1 - (1 - a) ** p without cancellation for small a.
    with np.errstate(divide="ignore"):
        ratio[1:] = -np.expm1(path_length * np.log1p(-alpha[1:])) / alpha[1:]
    return ratio.astype(np.float32)


def _light_records(shading: Shading) -> np.ndarray:
    """Per light ``(L, I, H, has_H)``: direction toward the light, intensity, half vector."""
    view = np.asarray(VIEW_DIRECTION)
    records = np.zeros((len(shading.lights), 8), np.float32)
    for row, light in zip(records, shading.lights):
        row[:3] = light.direction
        row[3] = light.intensity
        half = np.asarray(light.direction) + view
        norm = float(np.sqrt(half @ half))
        if shading.specular > 0 and norm > 1e-12:  # a light behind the volume has no highlight
            row[4:7] = half / norm
            row[7] = 1.0
    return records


class DeviceTables:
    """The shade and correction tables of one renderer's frames, on one device.

    Parameters
    ----------
    runtime : shearwarp_cl.device.Runtime
    shading : Shading or None
        None builds only the correction table (an unshaded frame has no shade table).
    """

    def __init__(self, runtime, shading: Shading | None):
        import pyopencl as cl

        self.runtime = runtime
        self.shading = shading
        integer = shading is not None and float(shading.shininess).is_integer() and shading.shininess <= 1024
        program = runtime.program("frame_tables.cl", CORRECTION_SIZE=CORRECTION_SIZE,
                                  TWO_SIDED=bool(shading and shading.two_sided),
                                  SHININESS=int(shading.shininess) if integer else 0)
        # Own kernel object: its arguments are set once here and stay set.
        self._kernel = cl.Kernel(program, "frame_tables")
        if shading is None:
            normals = np.zeros((1, 4), np.float32)
            lights = np.zeros((1, 8), np.float32)
            self.codes = 0
            coefficients = np.zeros(4, np.float32)
        else:
            table = normal_table(shading.normal_bits)[:-1]
            normals = np.zeros((table.shape[0], 4), np.float32)
            normals[:, :3] = table
            lights = _light_records(shading)
            self.codes = table.shape[0]
            coefficients = np.array([shading.ambient, shading.diffuse, shading.specular,
                                     shading.shininess], np.float32)
        self._normals = runtime.upload(normals, "the normal table")
        self._lights = runtime.upload(lights, "the lights")
        mf = cl.mem_flags
        #: (D, S) per normal code, the frame's shade table (one entry when unshaded).
        self.shade = cl.Buffer(runtime.context, mf.READ_WRITE, (self.codes + 1) * 8)
        #: alpha'/alpha, the frame's opacity-correction table.
        self.correction = cl.Buffer(runtime.context, mf.READ_WRITE, (CORRECTION_SIZE + 1) * 4)
        k = self._kernel
        k.set_arg(0, self._normals)
        k.set_arg(1, np.int32(self.codes))
        k.set_arg(2, self._lights)
        k.set_arg(3, np.int32(lights.shape[0] if shading is not None else 0))
        k.set_arg(4, coefficients)
        k.set_arg(6, self.shade)
        k.set_arg(8, self.correction)
        self._global = (max(self.codes + 1, CORRECTION_SIZE + 1),)
        self._identity = np.zeros(16, np.float32)

    def build(self, normal_to_eye, path_length: float, wait_for=None):
        """Enqueue the tables for a frame; returns the event (nothing waits on the host)."""
        import pyopencl as cl

        m = self._identity
        m[:9] = np.asarray(normal_to_eye, dtype=np.float32).ravel()
        self._kernel.set_arg(5, m)
        self._kernel.set_arg(7, np.float32(path_length))
        local = self.runtime.local_size("tables")
        return cl.enqueue_nd_range_kernel(self.runtime.queue, self._kernel,
                                          self.runtime.launch_size(self._global, local), local,
                                          wait_for=wait_for)

    def read(self):
        """The tables as host arrays ``(diffuse, specular, correction)`` (for tests)."""
        import pyopencl as cl

        shade = np.empty((self.codes + 1, 2), np.float32)
        correction = np.empty(CORRECTION_SIZE + 1, np.float32)
        cl.enqueue_copy(self.runtime.queue, shade, self.shade)
        cl.enqueue_copy(self.runtime.queue, correction, self.correction)
        return shade[:, 0], shade[:, 1], correction
