"""Transfer functions: data value (and gradient magnitude) to opacity and colour.

A :class:`TransferFunction` is a set of piecewise-linear curves defined by control points in the
data's own units (Hounsfield units for CT, raw intensities for MRI). Between the points the curves
are linear, beyond the end points they are constant: exactly :func:`numpy.interp`.

Opacity convention
------------------
Opacity is **per unit length in voxel-index space**, VolPack's convention: an alpha of 0.5 is the
opacity of a slab one voxel thick, seen head on. The renderer corrects it for the length Δ of a
ray's path through one slice (which grows with the shear and with anisotropic spacing) with
``α' = 1 − (1 − α)^Δ``; the transfer function itself knows nothing of the view.

Colours are *unpremultiplied* here; the renderer multiplies by the corrected opacity.

Integer data is classified through lookup tables with one entry per representable value (uint8:
256, uint16 and int16: 65536), computed once in float64 and cached per dtype on the instance, so
classifying is a gather. Floating-point data is evaluated exactly with :func:`numpy.interp`.
"""

from __future__ import annotations

import numbers

import numpy as np

from .errors import InputError

__all__ = [
    "ColorPalette",
    "PALETTE_SIZE",
    "TransferFunction",
    "PRESETS",
    "unorm8",
    "preset",
    "auto_transfer_function",
]

# Integer dtypes that get a full lookup table: (number of entries, value of entry 0).
_TABLE_DTYPES = {
    np.dtype(np.uint8): (256, 0),
    np.dtype(np.uint16): (65536, 0),
    np.dtype(np.int16): (65536, -32768),
}
_FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))

# Voxels per chunk when evaluating np.interp on large arrays: np.interp works in float64, so
# chunking bounds the temporary to ~8 MB instead of 8 bytes per voxel of the whole volume.
_CHUNK = 1 << 20


def _is_real_number(x):
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _parse_points(points, name, *, rgb_allowed, fix):
    """Validate control points; return (values float64 (n,), outputs float64 (n,) or (n, 3)).

    ``rgb_allowed`` lets an output be a gray number or an (r, g, b) triple; gray outputs are then
    expanded to triples so that mixed lists work. Outputs must lie in [0, 1].
    """
    if isinstance(points, (str, bytes)) or not hasattr(points, "__len__"):
        raise InputError(
            f"{name}: expected a sequence of (value, {fix}) points, got {type(points).__name__}; "
            f"pass e.g. [(0, 0.0), (100, 1.0)]"
        )
    points = list(points)
    if len(points) == 0:
        raise InputError(f"{name}: needs at least one (value, {fix}) point; got an empty sequence")
    values = np.empty(len(points))
    outputs = np.empty((len(points), 3)) if rgb_allowed else np.empty(len(points))
    # A Python loop over the *control points* (a handful), never over voxels or table entries.
    for i, p in enumerate(points):
        try:
            v, y = p
        except (TypeError, ValueError):
            raise InputError(
                f"{name}: point {i} is {p!r}; each point must be a pair (value, {fix})"
            ) from None
        if not _is_real_number(v) and not (isinstance(v, np.ndarray) and v.ndim == 0):
            raise InputError(f"{name}: point {i} has value {v!r}; the value must be a real number")
        values[i] = float(v)
        if _is_real_number(y) or (isinstance(y, np.ndarray) and y.ndim == 0):
            if isinstance(y, np.ndarray) and not np.issubdtype(y.dtype, np.number):
                raise InputError(f"{name}: point {i} has output {y!r}; expected a number")
            outputs[i] = float(y)
        elif rgb_allowed:
            try:
                c = np.asarray(y, dtype=np.float64)
            except (TypeError, ValueError):
                c = None
            if c is None or c.shape != (3,):
                raise InputError(
                    f"{name}: point {i} has colour {y!r}; give a gray number or an (r, g, b) "
                    f"triple with components in [0, 1]"
                )
            outputs[i] = c
        else:
            raise InputError(f"{name}: point {i} has output {y!r}; expected a single number")
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise InputError(
            f"{name}: point {bad} has a non-finite value {values[bad]}; use finite values"
        )
    rows = outputs.reshape(len(points), -1)
    if not np.all(np.isfinite(rows)):
        bad = int(np.flatnonzero((~np.isfinite(rows)).any(axis=1))[0])
        raise InputError(f"{name}: point {bad} has a non-finite output; use numbers in [0, 1]")
    out_of_range = ((rows < 0.0) | (rows > 1.0)).any(axis=1)
    if out_of_range.any():
        bad = int(np.flatnonzero(out_of_range)[0])
        raise InputError(
            f"{name}: point {bad} has output {points[bad][1]!r} outside [0, 1]; "
            f"{fix} must lie in [0, 1]"
        )
    steps = np.diff(values)
    if np.any(steps <= 0):
        bad = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise InputError(
            f"{name}: values must be strictly increasing, but point {bad} has value "
            f"{values[bad]:g} after {values[bad - 1]:g}; sort the points and remove duplicates"
        )
    return values, outputs


class TransferFunction:
    """Piecewise-linear opacity and colour as functions of the data value.

    Parameters
    ----------
    opacity : sequence of (value, alpha)
        Control points of the opacity curve. ``value`` is in the data's own units (e.g. HU) and
        strictly increasing; ``alpha`` is in [0, 1] and is an opacity **per unit length in
        voxel-index space** (VolPack's convention: the opacity of a one-voxel-thick slab seen head
        on). The renderer corrects it for the actual path length per slice. Linear between the
        points, constant beyond the end points (:func:`numpy.interp`).
    color : sequence of (value, gray) or (value, (r, g, b)), optional
        Control points of the (unpremultiplied) colour curve, components in [0, 1]. Gray and RGB
        points may be mixed. ``None`` means gray 1.0 everywhere.
    gradient_opacity : sequence of (gradient magnitude, factor), optional
        Control points of a factor in [0, 1] that multiplies the opacity (VolPack's model);
        gradient magnitude is in data units per mm. ``None`` disables it.

    Notes
    -----
    Instances are immutable. Lookup tables for integer dtypes are built on first use and cached
    on the instance. :attr:`key` identifies the function for caches of classified volumes.

    Examples
    --------
    >>> tf = TransferFunction([(300, 0.0), (1000, 0.9)], color=[(300, 0.9), (1000, 1.0)])
    >>> tf.is_gray, tf.channels
    (True, 1)
    """

    def __init__(self, opacity, color=None, gradient_opacity=None):
        self._opacity_x, self._opacity_y = _parse_points(
            opacity, "opacity", rgb_allowed=False, fix="alpha"
        )
        if color is None:
            self._color_x = np.zeros(1)
            self._color_y = np.ones((1, 3))
        else:
            self._color_x, self._color_y = _parse_points(
                color, "color", rgb_allowed=True, fix="gray or (r, g, b)"
            )
        if gradient_opacity is None:
            self._gradient_x = self._gradient_y = None
        else:
            self._gradient_x, self._gradient_y = _parse_points(
                gradient_opacity, "gradient_opacity", rgb_allowed=False, fix="factor"
            )
        for a in (self._opacity_x, self._opacity_y, self._color_x, self._color_y,
                  self._gradient_x, self._gradient_y):
            if a is not None:
                a.flags.writeable = False
        self._is_gray = bool(np.all(self._color_y == self._color_y[:, :1]))
        self._key = (
            tuple(zip(self._opacity_x.tolist(), self._opacity_y.tolist())),
            tuple(zip(self._color_x.tolist(), map(tuple, self._color_y.tolist()))),
            None
            if self._gradient_x is None
            else tuple(zip(self._gradient_x.tolist(), self._gradient_y.tolist())),
        )
        self._tables = {}

    # -- description -----------------------------------------------------------------------

    @property
    def opacity_points(self):
        """Opacity control points as a tuple of (value, alpha)."""
        return self._key[0]

    @property
    def color_points(self):
        """Colour control points as a tuple of (value, (r, g, b)); gray points are expanded."""
        return self._key[1]

    @property
    def gradient_opacity_points(self):
        """Gradient-opacity control points as a tuple of (magnitude, factor), or None."""
        return self._key[2]

    @property
    def is_gray(self):
        """True when every colour point is gray (r == g == b): the renderer's one-channel path."""
        return self._is_gray

    @property
    def channels(self):
        """Colour channels of :meth:`classify`'s output: 1 when :attr:`is_gray`, else 3."""
        return 1 if self._is_gray else 3

    @property
    def needs_gradient(self):
        """True when the opacity depends on the gradient magnitude (``gradient_opacity`` set)."""
        return self._gradient_x is not None

    @property
    def key(self):
        """Hashable tuple of the defining points; equal keys classify identically."""
        return self._key

    def __eq__(self, other):
        if not isinstance(other, TransferFunction):
            return NotImplemented
        return self._key == other._key

    def __hash__(self):
        return hash(self._key)

    def __repr__(self):
        parts = [f"opacity={list(self._key[0])!r}"]
        if self._is_gray:
            parts.append(f"color={[(v, c[0]) for v, c in self._key[1]]!r}")
        else:
            parts.append(f"color={list(self._key[1])!r}")
        if self._key[2] is not None:
            parts.append(f"gradient_opacity={list(self._key[2])!r}")
        return f"TransferFunction({', '.join(parts)})"

    # -- tables ----------------------------------------------------------------------------

    @staticmethod
    def _table_layout(dtype, what):
        try:
            dt = np.dtype(dtype)
        except TypeError:
            raise InputError(f"dtype: {dtype!r} is not a NumPy dtype; pass e.g. np.uint8") from None
        if dt not in _TABLE_DTYPES:
            raise InputError(
                f"dtype: {what} tables exist for uint8, uint16 and int16 only, got {dt}; "
                f"float data is classified exactly without a table, other integer types must be "
                f"converted (e.g. data.astype(np.int16)) first"
            )
        return dt, _TABLE_DTYPES[dt]

    def _table(self, dtype, what):
        dt, (n, first) = self._table_layout(dtype, what)
        cache_key = (dt.str, what)
        table = self._tables.get(cache_key)
        if table is None:
            values = np.arange(first, first + n, dtype=np.float64)
            if what == "opacity":
                table = np.interp(values, self._opacity_x, self._opacity_y)
            else:
                table = self._eval_color(values)
            table = table.astype(np.float32)
            # Tables are shared by every caller (and by benchmarks feeding VolPack): freeze them.
            table.flags.writeable = False
            self._tables[cache_key] = table
        return table

    def _eval_color(self, values):
        """Colour at ``values`` in float64: shape values.shape (gray) or values.shape + (3,)."""
        if self._is_gray:
            return np.interp(values, self._color_x, self._color_y[:, 0])
        return np.stack(
            [np.interp(values, self._color_x, self._color_y[:, c]) for c in range(3)], axis=-1
        )

    def opacity_table(self, dtype):
        """Opacity lookup table for integer data of ``dtype``.

        Parameters
        ----------
        dtype : uint8, uint16 or int16
            The data type of the volume.

        Returns
        -------
        table : (256,) or (65536,) float32 ndarray, read-only
            Entry ``i`` is the opacity (per voxel-index length) of value ``i`` for unsigned types
            and of value ``i - 32768`` for int16. Computed in float64, cached per dtype.
        """
        return self._table(dtype, "opacity")

    def color_table(self, dtype):
        """Colour lookup table for integer data of ``dtype``.

        Returns
        -------
        table : (N,) float32 ndarray (gray) or (N, 3) float32 ndarray (RGB), read-only
            Indexed like :meth:`opacity_table`; unpremultiplied colour in [0, 1].
        """
        return self._table(dtype, "color")

    @property
    def palette(self):
        """The colour curve as a :class:`ColorPalette` of :data:`PALETTE_SIZE` colours (built
        on first use, cached): the colour records of ``voxel_precision="palette8"``."""
        palette = self._tables.get("palette")
        if palette is None:
            palette = self._tables["palette"] = ColorPalette(self)
        return palette

    # -- classification --------------------------------------------------------------------

    def classify(self, data, gradient_magnitude=None):
        """Opacity and colour of every voxel.

        Parameters
        ----------
        data : ndarray of uint8, uint16, int16, float32 or float64
            Values in the data's own units, any shape (volumes are [z, y, x]). Integer data goes
            through the cached lookup tables, float data through :func:`numpy.interp` (exact).
        gradient_magnitude : ndarray, optional
            Gradient magnitude in data units per mm, same shape as ``data`` (see
            :func:`shearwarp_cl.shading.gradient_magnitude`). Required when
            :attr:`needs_gradient`, ignored otherwise.

        Returns
        -------
        alpha : float32 ndarray, shape ``data.shape``
            Opacity per unit length in voxel-index space, in [0, 1].
        color : float32 ndarray, shape ``data.shape`` (gray) or ``data.shape + (3,)`` (RGB)
            Unpremultiplied colour in [0, 1].
        """
        data = self._check_data(data)
        if self.needs_gradient:
            gradient_magnitude = self._check_gradient(gradient_magnitude, data.shape)

        if data.dtype in _TABLE_DTYPES:
            index = self._table_index(data)
            alpha = np.take(self.opacity_table(data.dtype), index)
            color = np.take(self.color_table(data.dtype), index, axis=0)
        else:
            alpha = np.empty(data.shape, np.float32)
            color = np.empty(data.shape + (() if self._is_gray else (3,)), np.float32)
            for sl in _chunks(data.shape):
                alpha[sl] = np.interp(data[sl], self._opacity_x, self._opacity_y)
                color[sl] = self._eval_color(data[sl])

        if self.needs_gradient:
            for sl in _chunks(data.shape):
                alpha[sl] *= np.interp(gradient_magnitude[sl], self._gradient_x, self._gradient_y)
        return alpha, color

    @staticmethod
    def _table_index(data):
        if data.dtype == np.int16:
            # value + 32768 without a widening copy: flipping the sign bit of the two's-complement
            # bit pattern maps -32768..32767 onto 0..65535 in order.
            return data.view(np.uint16) ^ np.uint16(0x8000)
        return data

    @staticmethod
    def _check_data(data):
        if not isinstance(data, np.ndarray):
            raise InputError(
                f"data: expected a NumPy array, got {type(data).__name__}; pass np.asarray(data)"
            )
        if data.dtype not in _TABLE_DTYPES and data.dtype not in _FLOAT_DTYPES:
            raise InputError(
                f"data: dtype {data.dtype} is not supported; use uint8, uint16, int16, float32 "
                f"or float64 (e.g. data.astype(np.float32))"
            )
        if data.dtype in _FLOAT_DTYPES and not np.all(np.isfinite(data)):
            raise InputError("data: contains NaN or Inf; replace them (e.g. np.nan_to_num) first")
        return data

    @staticmethod
    def _check_gradient(gm, shape):
        if gm is None:
            raise InputError(
                "gradient_magnitude: this transfer function has gradient_opacity, so classify "
                "needs the gradient magnitude; pass shading.gradient_magnitude(shading.gradients"
                "(data, spacing))"
            )
        if not isinstance(gm, np.ndarray) or not np.issubdtype(gm.dtype, np.floating):
            raise InputError(
                "gradient_magnitude: expected a floating-point NumPy array (data units per mm)"
            )
        if gm.shape != shape:
            raise InputError(
                f"gradient_magnitude: shape {gm.shape} does not match data shape {shape}; "
                f"compute it from the same volume"
            )
        if not np.all(np.isfinite(gm)):
            raise InputError(
                "gradient_magnitude: contains NaN or Inf; recompute it from finite data"
            )
        if gm.size and gm.min() < 0:
            raise InputError(
                "gradient_magnitude: has negative entries; a magnitude is never negative"
            )
        return gm


#: Colours of a :class:`ColorPalette`: its index is one byte.
PALETTE_SIZE = 256


class ColorPalette:
    """A transfer function's colour curve as :data:`PALETTE_SIZE` colours and, per data value,
    the index of the nearest: VolPack's way of keeping colour out of the voxel records (its
    material weights are an 8-bit index too), so that an RGB voxel stores one index byte
    beside its opacity byte, two bytes as a gray one (``voxel_precision="palette8"``).

    The entries are spaced evenly along the curve's *colour change* (the largest channel
    difference, summed over the segments between control points) rather than along the
    data values: the colour moves by the same step from entry to entry, so a value's colour
    and its entry's differ by at most :attr:`max_error` per channel -- half a step, the total
    change over ``2 * (PALETTE_SIZE - 1)``. A constant colour has an error of exactly zero;
    the presets' colour curves, at most 8.2e-4 (about a fifth of an 8-bit level).

    Parameters
    ----------
    transfer_function : TransferFunction

    Attributes
    ----------
    colors : (PALETTE_SIZE, C) float32 ndarray, read-only
        Unpremultiplied colours, C = ``transfer_function.channels``.
    index_function : TransferFunction
        Gray, with the same opacity and gradient opacity: its colour at a value, rounded as
        an 8-bit unorm (``rint(colour * 255)``), is the value's palette index. (The device
        preprocessor classifies with it to write the records.)
    max_error : float
        The bound on a channel's error of a voxel's colour through the palette (half a
        step, and 2**-22 for float32 rounding).
    """

    def __init__(self, transfer_function):
        tf = transfer_function
        xs, cols = tf._color_x, tf._color_y
        cols = cols[:, :1] if tf.is_gray else cols
        change = np.abs(np.diff(cols, axis=0)).max(axis=1) if len(xs) > 1 else np.zeros(0)
        total = float(change.sum())
        # where along the colour change each control point lies, 0 .. 1
        position = np.zeros(len(xs)) if total == 0.0 else np.concatenate(
            ([0.0], np.cumsum(change) / total))
        position[-1] = 1.0 if total > 0.0 else 0.0
        entry = np.arange(PALETTE_SIZE, dtype=np.float64) / (PALETTE_SIZE - 1)
        # Equal positions only follow a segment of no change, whose ends have one colour, so
        # np.interp may take either.
        colors = np.stack([np.interp(entry, position, cols[:, c])
                           for c in range(cols.shape[1])], axis=-1).astype(np.float32)
        colors.flags.writeable = False
        self.colors = colors
        # half a step of the change, and the float32 rounding of the colours and positions
        self.max_error = total / (2 * (PALETTE_SIZE - 1)) + (2.0**-22 if total > 0.0 else 0.0)
        self.index_function = TransferFunction(
            opacity=tf.opacity_points, color=list(zip(xs.tolist(), position.tolist())),
            gradient_opacity=tf.gradient_opacity_points)
        self._tables = {}

    @property
    def channels(self):
        return self.colors.shape[1]

    def index(self, data):
        """The palette index (uint8) of every value of ``data`` (the dtypes of
        :meth:`TransferFunction.classify`), as the records store it."""
        data = TransferFunction._check_data(data)
        index = np.empty(data.shape, np.uint8)
        if data.dtype in _TABLE_DTYPES:
            table = self._tables.get(data.dtype.str)
            if table is None:
                table = self._tables[data.dtype.str] = unorm8(
                    self.index_function.color_table(data.dtype))
            # in chunks: the gather widens its indices to 8 bytes a voxel
            for sl in _chunks(data.shape):
                np.take(table, TransferFunction._table_index(data[sl]), out=index[sl])
            return index
        for sl in _chunks(data.shape):
            index[sl] = unorm8(self.index_function._eval_color(data[sl]).astype(np.float32))
        return index


def unorm8(values):
    """Values in [0, 1] as 8-bit unorms, ``rint(clip(v, 0, 1) * 255)``: the kernels' rounding
    of every 8-bit record (voxels, opacities, palette indices)."""
    return np.rint(np.clip(values, 0.0, 1.0) * 255.0).astype(np.uint8)


def _chunks(shape):
    """Slices along axis 0 covering ``shape`` in pieces of about _CHUNK elements."""
    if len(shape) == 0:
        yield ()
        return
    per_row = int(np.prod(shape[1:], dtype=np.int64)) or 1
    step = max(1, _CHUNK // per_row)
    for start in range(0, shape[0], step):
        yield (slice(start, start + step),)


# -- presets ---------------------------------------------------------------------------------
#
# Tuned on the project's real volumes (../shared/data):
#
# ct_head.nrrd, int16 HU, 256x256x108: air at -1024..-990 (67 % of voxels below -1000 or at the
# scanner's -1024 fill); a foam head rest at -800..-500 HU (5 % of voxels); soft tissue 0..80 HU;
# skull 600..1500 HU and 5-8 voxels thick. Fraction of voxels above 300 HU: 6.2 % (17.7 % of the
# head), above 1000 HU: 2.0 %, above -500 HU: 34 % (= the filled head, 33 %).
#
# mri_head_colin27.nii.gz, uint8, 181x217x181: background exactly 0 (42 % of voxels); the scalp
# edge rises 0 -> 23, 43, 66, 81, 106 over 5 voxels; CSF ~30, gray matter ~75-95, white matter
# ~100-117; 91 % of the voxels above 130 (scalp fat, marrow) lie in the outermost 12 voxels of the
# head. Above 40: 47 % of voxels (filled head: 54 %), above 90: 20 %.

_BONE_GRAY = 0.95
_BONE_RGB = (1.0, 0.94, 0.84)   # warm bone white
_SKIN_RGB = (0.93, 0.76, 0.65)

PRESETS = {
    # Skull as a solid surface: 300 HU clears soft tissue (0-80 HU, noise +-20) and the skull's
    # 5-8 voxel thickness at 600-1500 HU saturates a ray within a voxel or two.
    "ct-bone": TransferFunction(
        opacity=[(300.0, 0.0), (1000.0, 0.9)],
        color=[(300.0, 0.85), (1000.0, _BONE_GRAY)],
    ),
    "ct-bone-color": TransferFunction(
        opacity=[(300.0, 0.0), (1000.0, 0.9)],
        color=[(300.0, (0.9, 0.75, 0.6)), (1000.0, _BONE_RGB)],
    ),
    # Skin: -500 HU starts above the foam head rest (-800..-500), so only the air/skin boundary
    # (-1000 -> 0 HU) is seen.
    "ct-skin": TransferFunction(
        opacity=[(-500.0, 0.0), (-200.0, 0.6)],
        color=[(-500.0, _SKIN_RGB), (-200.0, _SKIN_RGB)],
    ),
    "ct-skin-gray": TransferFunction(
        opacity=[(-500.0, 0.0), (-200.0, 0.6)],
        color=[(-500.0, 0.9)],
    ),
    # Scalp surface of the uint8 MRI: background is 0, the scalp edge rises through 40-100.
    "mri-skin": TransferFunction(
        opacity=[(40.0, 0.0), (90.0, 0.8)],
        color=[(40.0, 0.9)],
    ),
    "mri-skin-color": TransferFunction(
        opacity=[(40.0, 0.0), (90.0, 0.8)],
        color=[(40.0, _SKIN_RGB)],
    ),
    # Translucent brain: peaks at white matter (~100-117) with some gray matter (~75-95), and falls
    # off above 125 to keep the bright scalp fat (mostly > 130) from veiling it.
    "mri-brain": TransferFunction(
        opacity=[(70.0, 0.0), (95.0, 0.03), (112.0, 0.1), (128.0, 0.02), (140.0, 0.0)],
        color=[(70.0, (0.8, 0.5, 0.45)), (95.0, (0.9, 0.62, 0.55)), (115.0, (1.0, 0.92, 0.8))],
    ),
    "mri-brain-gray": TransferFunction(
        opacity=[(70.0, 0.0), (95.0, 0.03), (112.0, 0.1), (128.0, 0.02), (140.0, 0.0)],
        color=[(70.0, 0.6), (115.0, 1.0)],
    ),
}


def preset(name):
    """A named transfer function from :data:`PRESETS`.

    Parameters
    ----------
    name : str
        One of ``sorted(PRESETS)``: "ct-bone", "ct-bone-color", "ct-skin", "ct-skin-gray" (CT in
        Hounsfield units), "mri-skin", "mri-skin-color", "mri-brain", "mri-brain-gray" (uint8 T1
        MRI such as Colin27).

    Returns
    -------
    TransferFunction
        Shared, immutable instance (its lookup tables are cached across callers).
    """
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise InputError(
            f"preset: unknown name {name!r}; choose one of {', '.join(sorted(PRESETS))}"
        ) from None


def auto_transfer_function(data):
    """A reasonable gray transfer function for data of unknown meaning.

    The opacity ramps linearly from 0 at the 70th percentile of the values to 0.8 at the 97th
    percentile, and stays at 0.8 above: the brightest few percent of the volume become a
    surface, the dim majority (usually background) stays clear. Colour is gray 1.0. Percentiles are
    taken over a strided subsample of about a million voxels, so the call costs milliseconds.

    Parameters
    ----------
    data : ndarray
        Real-valued volume (any shape), finite.

    Returns
    -------
    TransferFunction
        When the two percentiles coincide (e.g. mostly constant data) the ramp is widened to one
        unit for integer data, or a tiny relative step for float data, so it stays valid.

    Raises
    ------
    InputError
        If the data is empty, not real-valued, not finite, or constant (nothing to show).
    """
    if not isinstance(data, np.ndarray):
        raise InputError(f"data: expected a NumPy array, got {type(data).__name__}")
    if data.size == 0:
        raise InputError("data: is empty; a transfer function needs at least one value")
    if not (np.issubdtype(data.dtype, np.integer) or np.issubdtype(data.dtype, np.floating)):
        raise InputError(
            f"data: dtype {data.dtype} is not real-valued; use an integer or float array"
        )
    stride = max(1, int(np.ceil((data.size / 1e6) ** (1.0 / max(data.ndim, 1)))))
    sample = data[(slice(None, None, stride),) * data.ndim]
    if not np.all(np.isfinite(sample)):
        raise InputError("data: contains NaN or Inf; replace them (e.g. np.nan_to_num) first")
    if sample.min() == sample.max() and data.min() == data.max():
        raise InputError(f"data: every voxel has the value {data.flat[0].item()!r}, so an automatic "
                         "transfer function has nothing to tell apart and the image would be "
                         "empty; give opacity points (CLI: --opacity VALUE:ALPHA,...)")
    lo, hi = np.percentile(sample, [70.0, 97.0]).tolist()
    if hi <= lo:
        if np.issubdtype(data.dtype, np.integer):
            hi = lo + 1.0
        else:
            hi = lo + max(abs(lo), 1.0) * 1e-3
    return TransferFunction([(lo, 0.0), (hi, 0.8)])
