"""The compositing stage's per-frame lookup tables.

A frame needs two tables: the shade table (Phong per quantised normal, for the frame's view of
the lights) and the opacity-correction table (``alpha'/alpha`` for the frame's path length per
slice). Both are built on the device, by one small kernel (``kernels/frame_tables.cl``) or,
on CPUs, by the frame's compositing kernel before it composites (the same code,
``kernels/frame_tables.h``), into buffers that stay there: the shade table's 16385 entries
(at 14 bits) from the frame's shading frame, the correction table's 4097 by cubic
interpolation between tables precomputed per path length
(:func:`interpolated_correction_table` defines it in float64; PoCL's expm1/log1p cost ten
times the host's, and on the host the table cost a frame 40-60 us). The
float64 definitions are :func:`shearwarp_cl.shading.shade_table` and :func:`correction_table`.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .shading import VIEW_DIRECTION, Shading, normal_table

__all__ = ["CORRECTION_SIZE", "CORRECTION_TABLE", "DeviceTables", "SHADE_TABLE",
           "correction_stencil", "correction_table", "interpolated_correction_table",
           "path_correction_table", "paired_path_table", "PATH_ALPHA_SIZE", "PATH_Q_STEP",
           "PATH_Q_MAX"]

#: Intervals of the opacity-correction table, which the kernel interpolates linearly: ``alpha'``
#: errs by about 3e-6 at most for the steepest shear (path sqrt(3)).
CORRECTION_SIZE = 4096

#: Shade-table entries one work-item of kernels/frame_tables.cl fills (its TABLE_LANES).
TABLE_LANES = 8

#: The bits of a frame's tables to build (:meth:`DeviceTables.prepare`; the frame record's
#: ``tables``, kernels/frame.h's FRAME_SHADE_TABLE and FRAME_CORRECTION_TABLE).
SHADE_TABLE, CORRECTION_TABLE = 1, 2


@functools.lru_cache(maxsize=4)
def _log1p_table(size: int) -> tuple[np.ndarray, np.ndarray]:
    alpha = np.linspace(0.0, 1.0, size + 1)
    with np.errstate(divide="ignore"):
        return alpha[1:], np.log1p(-alpha[1:])


def correction_table(path_length: float, size: int = CORRECTION_SIZE, out=None) -> np.ndarray:
    """``alpha' / alpha`` at ``alpha = 0, 1/size, ..., 1`` for a ray crossing ``path_length``
    voxel-index units per slice, where ``alpha' = 1 - (1 - alpha) ** path_length``.

    Tabulating the ratio instead of ``alpha'`` keeps colour and opacity scaled alike and is
    smooth at 0, where the ratio tends to ``path_length``. float32, ``size + 1`` entries,
    written into ``out`` when given. Evaluated in float64 as ``-expm1(p * log1p(-alpha))``
    (no cancellation for small alpha), the logarithms cached per size.
    """
    alpha, log1p = _log1p_table(size)
    ratio = np.empty(size + 1, np.float32) if out is None else out
    ratio[0] = path_length
    # p * log1p(-1) = -inf, and -expm1(-inf) = 1: the last entry is exact.
    ratio[1:] = -np.expm1(path_length * log1p) / alpha
    return ratio


#: A frame's correction table is interpolated between tables precomputed every
#: ``1 / PATH_ROWS_PER_UNIT`` of path length over the parallel views' range, 1 to sqrt(3)
#: (cubic, across four neighbouring rows): the 4097 expm1 of :func:`correction_table` cost a
#: frame 70-90 us of host time here, the interpolation a tenth of that, and on the device
#: (:class:`DeviceTables`) none. The ratio is smooth in the path length, so the interpolation
#: errs by under 1e-8 (its float32 rounding, 1e-7, is the table's; the device's float32 blend
#: adds 2 ulp); frames of other path lengths (resampled volumes) get the host's own.
PATH_ROWS_PER_UNIT = 64
_PATH_FIRST = 1.0 - 1.0 / PATH_ROWS_PER_UNIT   # one row below the range, for the stencil
_PATH_ROWS = math.ceil((math.sqrt(3.0) - 1.0) * PATH_ROWS_PER_UNIT) + 3


@functools.lru_cache(maxsize=2)
def _path_rows(size: int) -> np.ndarray:
    """:func:`correction_table` at path lengths ``_PATH_FIRST + r / PATH_ROWS_PER_UNIT``, in
    float64, ``[_PATH_ROWS, size + 1]``."""
    rows = np.empty((_PATH_ROWS, size + 1))
    alpha, log1p = _log1p_table(size)
    for r, row in enumerate(rows):
        p = _PATH_FIRST + r / PATH_ROWS_PER_UNIT
        row[0] = p
        row[1:] = -np.expm1(p * log1p) / alpha
    rows.flags.writeable = False
    return rows


def correction_stencil(path_length: float) -> tuple[int, tuple] | None:
    """The precomputed tables :func:`interpolated_correction_table` blends for ``path_length``:
    ``(first, weights)``, tables ``first .. first + 3`` (float64 ``[rows, size + 1]`` of
    :func:`_path_rows`) with cubic Lagrange ``weights``; None where ``path_length`` lies outside
    1 to sqrt(3) (+ 1e-9), whose table is computed in closed form instead."""
    t = (path_length - _PATH_FIRST) * PATH_ROWS_PER_UNIT
    r = int(t)  # the stencil's second row: rows r - 1 .. r + 2
    if not 1.0 - 1e-9 <= path_length <= math.sqrt(3.0) + 1e-9 or r + 2 >= _PATH_ROWS:
        return None
    f = t - r
    # Lagrange weights of rows r - 1, r, r + 1, r + 2 at fraction f past row r
    return r - 1, (-f * (f - 1.0) * (f - 2.0) / 6.0, (f + 1.0) * (f - 1.0) * (f - 2.0) / 2.0,
                   -(f + 1.0) * f * (f - 2.0) / 2.0, (f + 1.0) * f * (f - 1.0) / 6.0)


def interpolated_correction_table(path_length: float, out: np.ndarray,
                                  size: int = CORRECTION_SIZE) -> np.ndarray:
    """:func:`correction_table` written into ``out`` (float32, ``size + 1``), by cubic
    interpolation between precomputed path lengths (:data:`PATH_ROWS_PER_UNIT`) where
    ``path_length`` lies within 1 to sqrt(3) (+ 1e-9), else computed as there. In float64:
    the definition of what the device builds in float32 every frame
    (:class:`DeviceTables`)."""
    stencil = correction_stencil(path_length)
    if stencil is None:
        return correction_table(path_length, size, out=out)
    first, weights = stencil
    out[:] = np.array(weights) @ _path_rows(size)[first:first + 4]
    out[0] = path_length  # exact, as correction_table's
    out[-1] = 1.0
    return out


#: Floats per precomputed table as the device holds them (kernels/frame_tables.cl's
#: PATH_ROW_STRIDE): the table's entries and the pad, rounded up to whole work-items.
PATH_ROW_STRIDE = -(-(CORRECTION_SIZE + 2) // TABLE_LANES) * TABLE_LANES


#: Perspective: every ray has its own path length p per slice, so its correction comes from a
#: 2-D table over (alpha, p^2), interpolated bilinearly (p^2 needs no square root per pixel):
#: ``PATH_ALPHA_SIZE`` intervals of alpha, rows every ``PATH_Q_STEP`` of p^2 from 1 to
#: ``PATH_Q_MAX``. Measured (tests/test_tables.py): alpha' errs by under 4e-5 anywhere, 2.1 MB
#: once per device (a frame touches only the rows of its own rays).
PATH_ALPHA_SIZE = 512
PATH_Q_STEP = 1.0 / 32.0
#: The largest p^2: a ray within factor.MAX_SHEAR sideways per slice in both directions, 1 + 2 * 4^2.
PATH_Q_MAX = 33.0


@functools.lru_cache(maxsize=2)
def path_correction_table(alpha_size: int = PATH_ALPHA_SIZE, q_step: float = PATH_Q_STEP,
                          q_max: float = PATH_Q_MAX) -> np.ndarray:
    """``alpha' / alpha`` at ``alpha = a / alpha_size`` (columns) for rays of squared path length
    ``q = 1 + r * q_step`` per slice (rows, up to one past ``q_max``), where
    ``alpha' = 1 - (1 - alpha) ** sqrt(q)``; float32 ``[rows, alpha_size + 1]``, read-only."""
    q = 1.0 + q_step * np.arange(int(math.ceil((q_max - 1.0) / q_step)) + 2)
    table = np.stack([correction_table(float(np.sqrt(v)), alpha_size) for v in q])
    table.flags.writeable = False
    return table


def paired_path_table(table: np.ndarray) -> np.ndarray:
    """:func:`path_correction_table` as the kernel reads it: entry ``(r, e)`` holds rows ``r``
    and ``r + 1`` at alpha ``e`` side by side, so one four-float load brings a sample's four
    corners; float32 ``[rows - 1, alpha_size + 1, 2]``."""
    return np.ascontiguousarray(np.stack([table[:-1], table[1:]], axis=-1))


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
    """The per-frame tables of one renderer's frames, on one device: the shade table (when
    shaded) and the opacity-correction table, built by one small kernel a frame, or by the
    compositing kernel itself before it composites.

    A frame asks :meth:`prepare` which tables it needs built (the bits go into its record),
    then either :meth:`enqueue` launches the tables' kernel for them, or, where
    ``built_by_compositing``, the frame's compositing launch builds them
    (``BUILD_TABLES`` of kernels/composite_parallel.cl, from :attr:`compositing_defines` and
    :attr:`inputs`), which spares the frame a launch and its hand-overs.

    Parameters
    ----------
    runtime : shearwarp_cl.device.Runtime
    shading : Shading or None
        None builds no shade table: an unshaded frame has none (``shade`` is then a one-entry
        placeholder the unshaded kernels never read).
    built_by_compositing : bool
        Leave the tables to the compositing kernels of the frames (which must then be built
        with :attr:`compositing_defines`); a CPU device's, whose compositing shares out its
        work through a counter (the compositor's band queue).
    """

    def __init__(self, runtime, shading: Shading | None, built_by_compositing: bool = False):
        import pyopencl as cl

        self.runtime = runtime
        self.shading = shading
        self.built_by_compositing = bool(built_by_compositing)
        self.codes = 0
        shade_items = 0
        defines = dict(SHADED=shading is not None, CORRECTION_SIZE=CORRECTION_SIZE,
                       PATH_ROW_STRIDE=PATH_ROW_STRIDE)
        if shading is not None:
            integer = float(shading.shininess).is_integer() and shading.shininess <= 1024
            defines.update(TWO_SIDED=shading.two_sided,
                           SHININESS=int(shading.shininess) if integer else 0,
                           LIGHTS=len(shading.lights))
            table = normal_table(shading.normal_bits)[:-1]
            self.codes = table.shape[0]
            # Three planes (x, y, z) for the kernel's vector loads, each codes + 1 entries
            # rounded up to an even count of work-items (the compositing kernel's prologue
            # builds two at a time); "no normal" and the padding hold (0, 0, 1).
            shade_items = -(-(self.codes + 1) // (2 * TABLE_LANES)) * 2
            planes = np.zeros((3, shade_items * TABLE_LANES), np.float32)
            planes[:, :self.codes] = table.T
            planes[2, self.codes:] = 1.0
            normals = runtime.upload(planes, "the normal table")
            lights = runtime.upload(_light_records(shading), "the lights")
            coefficients = np.array([shading.ambient, shading.diffuse, shading.specular,
                                     shading.shininess], np.float32)
        else:  # the kernel reads none of these
            normals = lights = runtime.upload(np.zeros(8, np.float32), "a placeholder")
            coefficients = np.zeros(4, np.float32)
        #: (D, S) per normal code, the frame's shade table.
        self.shade = cl.Buffer(runtime.context, cl.mem_flags.READ_WRITE, (self.codes + 1) * 8)
        #: alpha'/alpha at alpha = 0, 1/CORRECTION_SIZE, ..., 1 for the frame's path length,
        #: then the last once more (the compositing kernel's pad), in a buffer of whole
        #: work-items (PATH_ROW_STRIDE floats).
        self.correction = cl.Buffer(runtime.context, cl.mem_flags.READ_WRITE,
                                    4 * PATH_ROW_STRIDE)
        rows = np.zeros((_PATH_ROWS, PATH_ROW_STRIDE), np.float32)
        rows[:, :CORRECTION_SIZE + 1] = _path_rows(CORRECTION_SIZE)
        path_rows = runtime.upload(rows, "the precomputed correction tables")
        correction_items = PATH_ROW_STRIDE // TABLE_LANES
        #: The tables' inputs as the compositing kernel takes them (``table_normals``,
        #: ``table_lights``, ``table_coefficients``, ``path_rows``; also kept so that the
        #: buffers live as long as the kernels given them).
        self.inputs = (normals, lights, coefficients, path_rows)
        #: The -D options a compositing kernel that builds these tables needs (BUILD_TABLES).
        self.compositing_defines = dict(
            {name: value for name, value in defines.items() if name != "SHADED"},
            BUILD_TABLES=1, CODES=self.codes, PLANE=shade_items * TABLE_LANES,
            SHADE_ITEMS=shade_items, CORRECTION_ITEMS=correction_items)
        self._program_defines = defines
        # the tables' kernel's arguments but the frame record (4), and its work-items
        self._arguments = (normals, np.int32(self.codes), lights, coefficients, None,
                           self.shade, np.int32(shade_items * TABLE_LANES), path_rows,
                           self.correction)
        self._items = (shade_items, correction_items)
        self._kernels = {}  # (shade, correct) -> (kernel, work-items), made on first use
        self._bound = {}    # (shade, correct) -> the frame record set on that kernel
        self._built_for = None  # the shading frame the table in `shade` was built for
        self._path_length = None  # that the table in `correction` holds
        self._upload = None  # a table the host computed: kept until its copy is done

    def prepare(self, normal_to_eye=None, path_length=None, wait_for=None) -> int:
        """The tables a frame of this shading frame and path length needs built, as bits
        (:data:`SHADE_TABLE`, :data:`CORRECTION_TABLE`: the frame record's ``tables``), each
        table then counted as built for it. Nothing waits.

        ``normal_to_eye`` lets a frame keep the shade table: when it is the one the table was
        last built for, the table is not rebuilt (frames of one view with other transfer
        functions, thresholds or image sizes); None always rebuilds it. ``path_length`` builds
        the correction table unless it holds that path length already (a view that keeps its
        shear); None builds none (perspective frames correct each ray with their own table).
        A path length outside 1 to sqrt(3) (resampled views) gets its table from the host,
        copied here, after ``wait_for``, without waiting: its bit stays clear."""
        import pyopencl as cl

        shade = self.shading is not None
        if shade and normal_to_eye is not None:
            # a parallel frame's nine floats as they are (ParallelView), an array's as theirs
            key = (normal_to_eye if type(normal_to_eye) is tuple
                   else tuple(np.asarray(normal_to_eye, np.float64).ravel().tolist()))
            shade = key != self._built_for
            self._built_for = key
        elif shade:
            self._built_for = None
        correct = path_length is not None and path_length != self._path_length
        if correct:
            self._path_length = path_length
            if correction_stencil(path_length) is None:
                table = np.empty(CORRECTION_SIZE + 2, np.float32)
                correction_table(path_length, out=table[:-1])
                table[-1] = table[-2]
                self._upload = table, cl.enqueue_copy(self.runtime.queue, self.correction,
                                                      table, is_blocking=False,
                                                      wait_for=wait_for)
                correct = False
        return (SHADE_TABLE if shade else 0) | (CORRECTION_TABLE if correct else 0)

    def enqueue(self, frame, tables: int, wait_for=None):
        """Launch the tables' kernel for the bits ``tables`` (:meth:`prepare`) of the frame
        whose record (:class:`~shearwarp_cl.frame.FrameRecords`) is ``frame``; returns its
        event, or None when ``tables`` is 0. Nothing waits."""
        import pyopencl as cl

        shade, correct = bool(tables & SHADE_TABLE), bool(tables & CORRECTION_TABLE)
        if not (shade or correct):
            return None
        kernel, items = self._kernel(shade, correct)
        if self._bound.get((shade, correct)) is not frame:  # cheap to set, but not free
            kernel.set_arg(4, frame)
            self._bound[shade, correct] = frame
        local = self.runtime.local_size("tables")
        return cl.enqueue_nd_range_kernel(self.runtime.queue, kernel,
                                          self.runtime.launch_size((items,), local),
                                          local, wait_for=wait_for)

    def _kernel(self, shade: bool, correct: bool):
        """``(kernel, work-items)`` of the tables' kernel for one combination of tables, made
        on first use (where the compositing kernel builds the tables, never: no program build
        at start-up), its arguments set once and kept: by-value arguments cost PoCL more than
        the tables' work."""
        import pyopencl as cl

        made = self._kernels.get((shade, correct))
        if made is None:
            program = self.runtime.program("frame_tables.cl", **self._program_defines)
            kernel = cl.Kernel(program, "frame_tables")
            shade_items = self._items[0] if shade else 0
            correction_items = self._items[1] if correct else 0
            for index, value in enumerate(self._arguments + (np.int32(shade_items),
                                                             np.int32(correction_items))):
                if value is not None:  # 4: the frame, set per frame
                    kernel.set_arg(index, value)
            made = self._kernels[shade, correct] = (kernel, shade_items + correction_items)
        return made

    def build(self, frame, wait_for=None, normal_to_eye=None, path_length=None):
        """:meth:`prepare` and :meth:`enqueue` in one: the tables' kernel for the frame whose
        record is ``frame`` (its event, or None when nothing needed building), whatever
        ``built_by_compositing`` says."""
        return self.enqueue(frame, self.prepare(normal_to_eye, path_length, wait_for),
                            wait_for)

    def read(self):
        """The shade table as host arrays ``(diffuse, specular)`` (for tests)."""
        import pyopencl as cl

        shade = np.empty((self.codes + 1, 2), np.float32)
        cl.enqueue_copy(self.runtime.queue, shade, self.shade)
        return shade[:, 0], shade[:, 1]

    def read_correction(self) -> np.ndarray:
        """The correction table as the compositing kernel reads it, pad entry included
        (float32, ``CORRECTION_SIZE + 2``; for tests)."""
        import pyopencl as cl

        table = np.empty(CORRECTION_SIZE + 2, np.float32)
        cl.enqueue_copy(self.runtime.queue, table, self.correction)
        return table
