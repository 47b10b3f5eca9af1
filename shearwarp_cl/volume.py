"""Scalar volumes on a regular grid, and an analytic demo phantom.

A :class:`Volume` is a validated, read-only 3-D NumPy array indexed ``[z, y, x]`` (x fastest,
C order, as in scikit-image) together with its voxel spacing ``(dz, dy, dx)`` in millimetres.
Every later stage (classification, encoding, rendering) may assume what the constructor checks,
so the checks live here and nowhere else.
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np

from .errors import InputError

__all__ = ["Volume", "demo_volume", "SUPPORTED_DTYPES", "MAX_DIMENSION", "SPACING_RANGE",
           "MAX_ANISOTROPY", "AXIS_NAMES", "PERMUTATIONS", "permuted_order"]

#: Voxel types the renderer classifies directly; anything else must be converted by the caller,
#: because a silent conversion would either lose values or double the memory footprint.
SUPPORTED_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.int16),
                    np.dtype(np.float32))

#: Largest size of one axis. Kernels index scanlines and runs with 16-bit counts per axis.
MAX_DIMENSION = 65535

_DTYPE_NAMES = ", ".join(d.name for d in SUPPORTED_DTYPES)

#: Voxel spacings accepted, in mm (a femtometre to a million kilometres): beyond them the
#: float64 products of the camera and the float32 gradients per mm over- or underflow.
SPACING_RANGE = (1e-12, 1e12)
#: Largest ratio of the longest to the shortest voxel side: beyond it the view matrix cannot
#: keep the short axis apart from zero, and the gradients along it overflow.
MAX_ANISOTROPY = 1e6


#: Object axes by index: 0 = x (the fastest array axis), 1 = y, 2 = z.
AXIS_NAMES = ("x", "y", "z")

#: For each principal (slice) axis: the object axes that become (i, j, k), scanline, row and
#: slice. VolPack's cyclic choice: for z the scanlines run along x and the rows along y; for x,
#: along y and z; for y, along z and x.
PERMUTATIONS = {0: (1, 2, 0), 1: (2, 0, 1), 2: (0, 1, 2)}


def permuted_order(axis: int) -> tuple[int, int, int]:
    """The ``transpose`` that turns a ``[z, y, x]`` array into ``[k, j, i]`` for ``axis``."""
    i, j, k = PERMUTATIONS[axis]
    return 2 - k, 2 - j, 2 - i


def _native(dtype: np.dtype) -> np.dtype:
    return dtype.newbyteorder("=") if dtype.byteorder not in ("=", "|") else dtype


def validate_spacing(spacing) -> tuple[float, float, float]:
    """Check a voxel spacing ``(dz, dy, dx)`` in mm and return it as three floats."""
    try:
        values = tuple(spacing)
    except TypeError:
        raise InputError(
            f"spacing must be a sequence of three numbers (dz, dy, dx) in mm, got {spacing!r}; "
            "pass e.g. spacing=(1.0, 1.0, 1.0)") from None
    if len(values) != 3:
        raise InputError(
            f"spacing must have three entries (dz, dy, dx) in mm, got {len(values)}: {spacing!r}; "
            "note the order is z, y, x, the reverse of the usual x, y, z listing")
    out = []
    for axis, v in zip("zyx", values):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (Real, np.floating, np.integer)):
            raise InputError(f"spacing d{axis} must be a number in mm, got {v!r}")
        f = float(v)
        if not math.isfinite(f) or f <= 0.0:
            raise InputError(
                f"spacing d{axis} must be finite and > 0 mm, got {f!r} in spacing={spacing!r}")
        if not SPACING_RANGE[0] <= f <= SPACING_RANGE[1]:
            raise InputError(
                f"spacing d{axis}={f:g} mm is outside {SPACING_RANGE[0]:g} to "
                f"{SPACING_RANGE[1]:g} mm; give the spacing in mm (rescale the units: only the "
                "proportions of the voxels change the image)")
        out.append(f)
    if max(out) / min(out) > MAX_ANISOTROPY:
        raise InputError(
            f"spacing {tuple(out)} has voxels {max(out) / min(out):.3g} times longer along one "
            f"axis than another, beyond {MAX_ANISOTROPY:g}; check the spacing (the order is "
            "dz, dy, dx in mm)")
    return tuple(out)


class Volume:
    """A scalar volume: a read-only 3-D array indexed ``[z, y, x]`` and its voxel spacing.

    Parameters
    ----------
    data : array_like, shape (nz, ny, nx)
        Voxel values, x varying fastest. Supported dtypes are uint8, uint16, int16 and float32;
        non-native byte order is converted to native. The array is stored C-contiguous: a
        contiguous input is shared, not copied (keep it unchanged afterwards, the value range is
        cached), and any other input is copied. The caller's array itself is never modified, its
        flags included; the stored view is read-only.
    spacing : sequence of 3 float, optional
        Voxel spacing ``(dz, dy, dx)`` in millimetres, each finite and > 0. Default 1 mm.
    name : str, optional
        A label for logs and reports (e.g. the file name).

    Raises
    ------
    InputError
        If `data` is not 3-D, has an empty axis or one longer than 65535 voxels, has an
        unsupported dtype, holds NaN or Inf, or `spacing` or `name` is invalid.

    Examples
    --------
    >>> import numpy as np
    >>> v = Volume(np.zeros((4, 5, 6), np.uint8), spacing=(2.0, 1.0, 1.0))
    >>> v.shape
    (4, 5, 6)
    """

    # __weakref__ lets renderers key per-volume caches (device buffers, encodings) weakly.
    __slots__ = ("_data", "_spacing", "_name", "_value_range", "__weakref__")

    def __init__(self, data, spacing=(1.0, 1.0, 1.0), name=None):
        if name is not None and not isinstance(name, str):
            raise InputError(f"name must be a str or None, got {type(name).__name__}: {name!r}")
        try:
            arr = np.asarray(data)
        except (ValueError, TypeError) as exc:
            raise InputError(
                f"data must be a 3-D NumPy array indexed [z, y, x], and "
                f"{type(data).__name__} could not be converted to one: {exc}") from exc

        if arr.ndim != 3:
            hint = ""
            if arr.ndim == 4 and (arr.shape[0] == 1 or arr.shape[-1] == 1):
                axis = 0 if arr.shape[0] == 1 else -1
                hint = (f"; the size-1 axis can be removed with np.squeeze(data, axis={axis})")
            elif arr.ndim == 2:
                hint = "; a single slice can be passed as data[np.newaxis]"
            raise InputError(
                f"data must be a 3-D array indexed [z, y, x], got ndim={arr.ndim} with shape "
                f"{arr.shape}{hint}")
        if 0 in arr.shape:
            raise InputError(f"data has an empty axis: shape {arr.shape}; every axis needs "
                             "at least one voxel")
        if max(arr.shape) > MAX_DIMENSION:
            raise InputError(
                f"data shape {arr.shape} has an axis longer than {MAX_DIMENSION} voxels; "
                "crop or downsample it (e.g. data[:, ::2, ::2]) first")

        native = _native(arr.dtype)
        if native not in SUPPORTED_DTYPES:
            raise InputError(
                f"data dtype {arr.dtype} is not supported; supported dtypes are {_DTYPE_NAMES}. "
                f"Convert first, e.g. data.astype(np.float32)")

        self._spacing = validate_spacing(spacing)
        self._name = name
        self._value_range = None

        if arr.dtype != native:
            arr = arr.astype(native, order="C")
        # A view, so that making it read-only leaves the caller's array (and its flags) alone.
        stored = np.ascontiguousarray(arr).view()
        stored.setflags(write=False)
        self._data = stored

        if stored.dtype.kind == "f":
            # min/max propagate NaN and expose ±Inf without allocating a voxel-sized mask;
            # the mask is only built to count the bad voxels once we know there are some.
            lo, hi = float(np.min(stored)), float(np.max(stored))
            if not (math.isfinite(lo) and math.isfinite(hi)):
                finite = np.isfinite(stored)
                n_nan = int(np.count_nonzero(np.isnan(stored)))
                n_inf = int(stored.size - np.count_nonzero(finite) - n_nan)
                raise InputError(
                    f"data contains non-finite values: {n_nan} NaN and {n_inf} Inf voxel(s) of "
                    f"{stored.size}; replace them first, e.g. np.nan_to_num(data, nan=0.0)")
            self._value_range = (lo, hi)

    @property
    def data(self) -> np.ndarray:
        """The voxel array, shape (nz, ny, nx), C-contiguous and read-only."""
        return self._data

    @property
    def spacing(self) -> tuple[float, float, float]:
        """Voxel spacing ``(dz, dy, dx)`` in mm."""
        return self._spacing

    @property
    def name(self) -> str | None:
        """The volume's label, or None."""
        return self._name

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape ``(nz, ny, nx)`` in voxels."""
        return self._data.shape

    @property
    def dtype(self) -> np.dtype:
        """Voxel dtype (one of :data:`SUPPORTED_DTYPES`)."""
        return self._data.dtype

    @property
    def nbytes(self) -> int:
        """Size of the voxel array in bytes."""
        return int(self._data.nbytes)

    @property
    def value_range(self) -> tuple[float, float]:
        """``(min, max)`` of the voxel values as Python floats, computed once.

        Float volumes get it at construction, as a by-product of the NaN/Inf check; integer
        volumes on first use.
        """
        if self._value_range is None:
            self._value_range = (float(self._data.min()), float(self._data.max()))
        return self._value_range

    def __repr__(self) -> str:
        name = f", name={self._name!r}" if self._name is not None else ""
        sp = ", ".join(f"{s:g}" for s in self._spacing)
        return f"Volume(shape={self.shape}, dtype={self.dtype.name}, spacing=({sp}){name})"


def _smoothstep(x: np.ndarray, width: float = 0.5) -> np.ndarray:
    # Logistic step of signed distance: 10–90 % over ~2.2·width voxels, i.e. about one voxel,
    # so the field is band-limited enough for central-difference gradients.
    return 0.5 * (1.0 + np.tanh(x * (1.0 / width)))


def _ellipsoid_distance(z, y, x, centre, semi_axes):
    """First-order signed distance (voxels, < 0 inside) to an axis-aligned ellipsoid."""
    cz, cy, cx = centre
    az, ay, ax = semi_axes
    qz, qy, qx = (z - cz) / az, (y - cy) / ay, (x - cx) / ax
    r = np.sqrt(qz * qz + qy * qy + qx * qx)
    # |∇r| = |q / a| / r; dividing (r − 1) by it is exact on the surface and good for a few
    # voxels either side, which is all the smooth edges and the shell thicknesses need.
    g = np.sqrt((qz / az) ** 2 + (qy / ay) ** 2 + (qx / ax) ** 2)
    return (r - 1.0) * r / np.maximum(g, np.float32(1e-12))


def _box(centre, semi_axes, size, margin=4.0):
    """Index box holding an ellipsoid plus the width of its smooth edge."""
    return tuple(slice(max(0, int(np.floor(c - a - margin))),
                       min(size, int(np.ceil(c + a + margin)) + 1))
                 for c, a in zip(centre, semi_axes))


def demo_volume(size: int = 128) -> Volume:
    """An analytic CT-like head phantom, in Hounsfield-like units.

    The phantom is built from smooth (about one voxel wide) edges of signed distance fields, with
    no noise, so it is deterministic and its gradients are well defined:

    - air, -1000 HU, outside the head;
    - an ellipsoidal head (semi-axes 0.42, 0.36, 0.40 of `size` along x, y, z) with a nose on
      the front (low y) and two ears, covered by skin / soft tissue of about +20 HU and 0.03·size
      (at least 1 voxel) thick;
    - a skull shell about 0.05·size thick: +1300 HU in the inner and outer tables, +1000 HU in
      the diploë between them;
    - brain at +40 HU, two lateral-ventricle ellipsoids at +5 HU and a small calcification-like
      sphere at +600 HU.

    A CT "bone" preset (opacity ramp about 300 → 1000 HU) shows the skull and the calcification;
    a "skin" preset (ramp about -500 → 0 HU) shows the face with nose and ears.

    Parameters
    ----------
    size : int, optional
        Edge length in voxels, 8 to 512. Default 128.

    Returns
    -------
    Volume
        int16 volume of shape (size, size, size), spacing (1, 1, 1) mm, name "demo-head".

    Raises
    ------
    InputError
        If `size` is not an integer in [8, 512].
    """
    if isinstance(size, (bool, np.bool_)) or not isinstance(size, Integral):
        raise InputError(f"size must be an int in [8, 512], got {type(size).__name__}: {size!r}")
    size = int(size)
    if not 8 <= size <= 512:
        raise InputError(f"size must be in [8, 512] voxels, got {size}")

    s = float(size)
    c = (s - 1.0) / 2.0
    # Broadcast 1-D coordinate axes; only the distance fields themselves are full-size.
    ax = np.arange(size, dtype=np.float32)
    grid = (ax.reshape(-1, 1, 1), ax.reshape(1, -1, 1), ax.reshape(1, 1, -1))

    def sub(box):
        return tuple(g[(slice(None),) * i + (b,)] for i, (g, b) in enumerate(zip(grid, box)))

    air, skin, brain = -1000.0, 20.0, 40.0
    t_skin = max(1.0, 0.03 * s)
    t_bone = max(1.0, 0.05 * s)

    depth = -_ellipsoid_distance(*grid, (c, c, c), (0.40 * s, 0.36 * s, 0.42 * s))
    in_skin = _smoothstep(depth)
    # Nose and ears join the skin surface: a step of the union of the distance fields is the
    # maximum of the steps, so each feature only touches its own box.
    for centre, axes in (((c - 0.04 * s, c - 0.35 * s, c), (0.10 * s, 0.07 * s, 0.05 * s)),
                         ((c, c + 0.02 * s, c - 0.42 * s), (0.08 * s, 0.05 * s, 0.03 * s)),
                         ((c, c + 0.02 * s, c + 0.42 * s), (0.08 * s, 0.05 * s, 0.03 * s))):
        box = _box(centre, axes, size)
        np.maximum(in_skin[box], _smoothstep(-_ellipsoid_distance(*sub(box), centre, axes)),
                   out=in_skin[box])

    # Dense inner and outer tables with lighter diploë between them. The tables peak a quarter
    # of the shell inside its faces, where the one-voxel edge blur no longer dilutes them.
    u = np.clip((depth - t_skin) * np.float32(1.0 / t_bone), 0.0, 1.0)
    bone = 1000.0 + 300.0 * np.sin(np.float32(2.0 * np.pi) * u) ** 2
    in_skull = _smoothstep(depth - t_skin)
    in_brain = _smoothstep(depth - t_skin - t_bone)
    hu = (air + (skin - air) * in_skin + (bone - skin) * in_skull * (1.0 - in_brain)
          + (brain - skin) * in_brain)

    vent_axes = (0.06 * s, 0.14 * s, 0.045 * s)
    for dx in (-0.065 * s, 0.065 * s):
        centre = (c - 0.05 * s, c + 0.01 * s, c + dx)
        box = _box(centre, vent_axes, size)
        hu[box] += (5.0 - brain) * _smoothstep(-_ellipsoid_distance(*sub(box), centre, vent_axes))

    r_calc = max(1.5, 0.03 * s)
    centre = (c - 0.02 * s, c + 0.16 * s, c)
    box = _box(centre, (r_calc,) * 3, size)
    zz, yy, xx = sub(box)
    d_calc = np.sqrt((zz - centre[0]) ** 2 + (yy - centre[1]) ** 2 + (xx - centre[2]) ** 2) - r_calc
    hu[box] += (600.0 - brain) * _smoothstep(-d_calc)

    data = np.clip(np.rint(hu), -32768, 32767).astype(np.int16)
    return Volume(data, spacing=(1.0, 1.0, 1.0), name="demo-head")
