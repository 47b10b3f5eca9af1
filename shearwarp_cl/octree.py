"""Fast classification's host structures: a min-max octree, summed-area tables of the opacity
transfer function, and per-axis lists of the scanline stretches that may be non-transparent.

Lacroute & Levoy's fast classification (SIGGRAPH '94, section 5; VolPack's ``vp_octree.c``)
keeps the unclassified volume and skips, per voxel scanline, the regions a transfer function
makes transparent, without classifying them:

1. :meth:`MinMaxOctree.build`, once per volume: per base node of ``base``\\ ³ voxels the
   smallest and largest *index* of each classification input (the data value; the gradient
   magnitude when given), and upper levels up to the root, each node the extrema of its 8
   children.
2. :func:`opacity_sat` (:func:`gradient_opacity_sat` when the transfer function has gradient
   opacity), once per transfer function: a summed-area table counting the indices whose opacity
   exceeds ``min_voxel_opacity``. A node is transparent iff the count over its index range
   ``[min, max]``, **inclusive at both ends**, is 0 (VTK's ``sum[max] - sum[min]`` leaves out
   the entry at ``min``).
3. :func:`node_transparency`, once per transfer function: that answer for every base node.
4. :func:`stretch_lists`, per principal axis used: for every node row of the permuted
   ``(i, j, k)`` frame, the voxel ranges along ``i`` of its non-transparent nodes, adjacent
   nodes merged. Voxel scanline ``(k, j)`` uses the list of node row ``(k >> log2 B, j >>
   log2 B)``, as VolPack reuses a run list for every scanline of the node it crossed.

Everything is whole-array NumPy: no Python loop per node, scanline or table entry.

Index spaces
------------
The octree and the tables speak one integer *index* per input (:class:`IndexSpace`):

* integer data (uint8, uint16, int16): the transfer function's lookup-table index, exactly as
  :meth:`~shearwarp_cl.transfer.TransferFunction.classify` computes it (the value, or for int16
  the value + 32768), so a node's answer is exact: transparent iff no value in ``[min, max]``
  has table opacity > ``min_voxel_opacity``;
* float32 data: :data:`FLOAT_VALUE_BINS` uniform bins over the volume's value range, and the
  gradient magnitude: :data:`GRADIENT_BINS` uniform bins over ``[0, max]``. A bin's opacity is
  the largest the piecewise-linear curve reaches over the bin's closed value interval, widened
  by a few float32 ulps in value and in opacity (:data:`SLACK`) so that the answer also holds
  for the same curve evaluated in float32 (the compositing kernel's ``interp_points``) and for
  ``numpy.interp``'s float64 rounding. Binned answers are conservative, never exact: a node
  called transparent holds no voxel above the threshold; a node called non-transparent may.

The contract with the octree renderer
-------------------------------------
``MinMaxOctree.build(data, gradient_magnitude=None, base=None)``; ``octree.base`` (the base
node edge B, a power of two), ``octree.node_shift`` (log2 B), ``octree.node_counts``
(``(nodes_z, nodes_y, nodes_x)`` = ceil(shape / B)); ``node_transparency(octree, tf,
min_voxel_opacity) -> bool (nodes_z, nodes_y, nodes_x)`` (the caller caches it per
``tf.key``); ``stretch_lists(transparent, axis, shape, base) -> (offsets, stretches)``:
``offsets`` int32 ``[nk_b * nj_b + 1]``, node row ``kb * nj_b + jb`` owns ``stretches[offsets[
row]:offsets[row + 1]]``, ``stretches`` int32 ``[M, 2]`` half-open voxel ranges ``[i0, i1)``
along ``i`` with ``i1 <= ni``. The summed-area tables take the index space the octree uses as a
third argument (``opacity_sat(tf, min_voxel_opacity, octree.value_index)``; a dtype also works
for integer data): which entries exist depends on it. The gradient magnitude given to
``build`` must be the one the kernel classifies with (the slack covers float32 differences).

Choices, as measured (``bench/results/octree_build.md``: 2-core Xeon, NumPy; CT head
256x256x108 int16 "ct-bone", MRI Colin27 181x217x181 uint8 "mri-skin", 256^3 phantom int16
"ct-bone", min_voxel_opacity 0.05)
----------------------------------------------------------------------------------------------
* Base nodes of 4^3 voxels (VolPack's), for every type. Per frame the kernel classifies the
  voxels inside stretches: with B = 4 13.0 / 57.1 / 10.0 % of the voxels of the three cases
  (6.0 / 46.0 / 7.4 % are visible), with B = 8 21.5 / 63.4 / 13.4 %; a transfer-function
  change costs the host 0.9-2.7 ms at B = 4 and 0.2-1.1 ms at B = 8, both well within the
  10 ms budget, so the smaller classified fraction wins. B = 2 would classify 8.3 % of the
  phantom but takes 29 % of the volume's bytes (the limit is 5 %) and 10-37 ms a change. The
  octree takes 3.6-3.8 % of the volume at B = 4; it builds in 3-14 ms.
* Gradient extrema would take another 1/64 byte a voxel at B = 4, past 5 % for uint8 and int16
  volumes: they start one level up there (8^3 voxels), at the base level for float32 data
  (:attr:`MinMaxOctree.gradient_level`); 3.8-4.2 % in all.
* At B = 4 the flat pass over the base nodes beats the top-down one (0.5-1.8 against
  1.3-2.2 ms): with one lookup of two gathers per node, finding the children to visit costs
  more than it saves. Top-down wins only with many more nodes (B = 2, 256^3: 25 against 40
  ms). ``node_transparency(..., top_down=True)`` stays, as the measured alternative.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .transfer import TransferFunction
from .volume import PERMUTATIONS, permuted_order

__all__ = [
    "DEFAULT_BASE", "FLOAT_VALUE_BINS", "GRADIENT_BINS", "MAX_MEMORY_FRACTION",
    "MAX_SAT_VALUE_CELLS", "SLACK",
    "IndexSpace", "MinMaxOctree", "OctreeLevel", "SummedAreaTable",
    "opacity_sat", "gradient_opacity_sat", "node_transparency", "occupied_node_rows",
    "stretch_lists",
]

#: Base node edge in voxels when ``base`` is not given (see the module's measurements in
#: ``bench/octree_build.py``): the smallest power of two from it whose octree fits in
#: :data:`MAX_MEMORY_FRACTION` of the volume's bytes.
DEFAULT_BASE = 4
#: The octree's memory may not exceed this fraction of the volume's bytes (issue 8).
MAX_MEMORY_FRACTION = 0.05
#: Uniform bins over the value range of float32 data.
FLOAT_VALUE_BINS = 4096
#: Uniform bins over [0, largest gradient magnitude] (at most 256: an index is a byte). With
#: MAX_SAT_VALUE_CELLS they bound the 2-D table to 2048 x 64 cells, about a millisecond to
#: cumulate (4096 x 256 took 4-8 ms, bench/octree_build.py).
GRADIENT_BINS = 64
#: Relative widening of a bin's value interval, and absolute and relative widening of its
#: (non-zero) opacity bound: 2**-20 is 8 float32 ulps, room for the kernel's float32 evaluation
#: of a curve whose control points are rounded to float32 and for numpy.interp's float64
#: rounding.
SLACK = 2.0 ** -20

_TABLE_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.int16))
_FLOAT_DTYPE = np.dtype(np.float32)


# -- index spaces -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class IndexSpace:
    """How one classification input maps to the integer index of the octree and the tables.

    Attributes
    ----------
    kind : {"table", "bins"}
        "table": the transfer function's lookup-table index of integer data; "bins": uniform
        bins over ``edges``.
    size : int
        Number of indices (65536 or 256 for tables, the bin count for bins).
    dtype : numpy.dtype or None
        The data type ("table" only).
    edges : float64 ndarray (size + 1,) or None
        Bin ``b`` holds the values in ``[edges[b], edges[b + 1])``, the last bin also its upper
        edge; values beyond the edges go to the end bins ("bins" only).
    """

    kind: str
    size: int
    dtype: np.dtype | None = None
    edges: np.ndarray | None = None

    @classmethod
    def table(cls, dtype) -> "IndexSpace":
        """The lookup-table index space of integer data of ``dtype`` (uint8, uint16, int16)."""
        dt = np.dtype(dtype)
        if dt not in _TABLE_DTYPES:
            raise InputError(f"dtype: lookup-table indices exist for uint8, uint16 and int16, "
                             f"got {dt}; float data uses IndexSpace.bins")
        return cls("table", 256 if dt.itemsize == 1 else 65536, dt)

    @classmethod
    def bins(cls, lo: float, hi: float, count: int) -> "IndexSpace":
        """``count`` uniform bins over ``[lo, hi]`` (one bin when ``lo == hi``)."""
        lo, hi = float(lo), float(hi)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise InputError(f"bins: need finite lo <= hi, got [{lo}, {hi}]")
        count = 1 if hi == lo else int(count)
        edges = np.linspace(lo, hi, count + 1)
        edges.flags.writeable = False
        return cls("bins", count, None, edges)

    @property
    def storage(self) -> np.dtype:
        """The unsigned integer type that holds an index (uint8 up to 256 indices)."""
        return np.dtype(np.uint8) if self.size <= 256 else np.dtype(np.uint16)

    def indices(self, values: np.ndarray) -> np.ndarray:
        """The index of every value (any shape), as :attr:`storage`.

        Monotone in the value, so the index of a node's extreme value is the extreme of its
        voxels' indices.
        """
        if self.kind == "table":
            return TransferFunction._table_index(values).astype(self.storage, copy=False)
        index = np.searchsorted(self.edges, values, side="right") - 1
        return np.clip(index, 0, self.size - 1).astype(self.storage)

    def curve_bound(self, points) -> np.ndarray:
        """Per bin, an upper bound of the piecewise-linear curve ``points`` (numpy.interp's:
        constant beyond the ends) over the bin's values, float64 (size,) ("bins" only)."""
        xp = np.array([p[0] for p in points], np.float64)
        fp = np.array([p[1] for p in points], np.float64)
        lo = self.edges[:-1] - np.abs(self.edges[:-1]) * SLACK
        hi = self.edges[1:] + np.abs(self.edges[1:]) * SLACK
        # A piecewise-linear curve's maximum over [lo, hi] is at an end or at a control point
        # inside; the control points are a handful, so a (bins, points) mask is cheap.
        bound = np.maximum(np.interp(lo, xp, fp), np.interp(hi, xp, fp))
        inside = (xp[None, :] >= lo[:, None]) & (xp[None, :] <= hi[:, None])
        bound = np.maximum(bound, np.where(inside, fp[None, :], 0.0).max(axis=1))
        # Where the curve is 0 over the whole widened interval the kernel computes 0 too (a
        # flat zero segment, or an end of it it cannot pass): no slack, so such bins stay
        # transparent even at min_voxel_opacity 0.
        return np.where(bound > 0.0, bound * (1.0 + SLACK) + SLACK, 0.0)

    def __repr__(self):
        if self.kind == "table":
            return f"IndexSpace.table({self.dtype.name})"
        return f"IndexSpace.bins({self.edges[0]:g}, {self.edges[-1]:g}, {self.size})"


def _value_space(data: np.ndarray, value_range=None) -> IndexSpace:
    if data.dtype in _TABLE_DTYPES:
        return IndexSpace.table(data.dtype)
    lo, hi = value_range
    return IndexSpace.bins(lo, hi, FLOAT_VALUE_BINS)


def _as_space(index) -> IndexSpace:
    if isinstance(index, IndexSpace):
        return index
    try:
        return IndexSpace.table(index)
    except TypeError:
        raise InputError(f"index: expected an IndexSpace (octree.value_index) or an integer "
                         f"dtype, got {index!r}") from None


# -- the octree -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class OctreeLevel:
    """One level of a :class:`MinMaxOctree`: per node, the extreme indices of its inputs.

    Arrays are ``[nodes_z, nodes_y, nodes_x]`` in the index spaces' storage types; the
    gradient arrays are None when the octree was built without gradient magnitude.
    """

    value_min: np.ndarray
    value_max: np.ndarray
    gradient_min: np.ndarray | None = None
    gradient_max: np.ndarray | None = None

    @property
    def shape(self) -> tuple:
        return self.value_min.shape

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.value_min, self.value_max, self.gradient_min,
                                          self.gradient_max) if a is not None))


def _block_extrema(a: np.ndarray, factor: int, reduce) -> np.ndarray:
    """``reduce`` (np.minimum or np.maximum) over blocks of factor³ voxels of a 3-D array; the
    blocks at the far edges are partial (as if padded with the edge voxel).

    One axis at a time, axis 0 first (each later axis then works on an array ``factor`` times
    smaller), as ``factor - 1`` elementwise operations on strided views (every ``factor``-th
    slice, row or voxel): three times faster than ``reduce.reduce`` over a split axis, whose
    inner loop along a short last axis does not vectorise (256^3 int16, min and max: 7 against
    22 ms).
    """
    for axis in range(3):
        n = a.shape[axis]
        full = n // factor

        def part(start, stop=None, step=None):
            return a[(slice(None),) * axis + (slice(start, stop, step),)]

        parts = []
        if full:
            out = reduce(part(0, full * factor, factor), part(1, full * factor, factor))
            for k in range(2, factor):
                reduce(out, part(k, full * factor, factor), out=out)
            parts.append(out)
        if n % factor:
            parts.append(reduce.reduce(part(full * factor), axis=axis, keepdims=True))
        a = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=axis)
    return a


def _octree_nbytes(shape, base, value_itemsize, gradient_level=None) -> int:
    """Bytes of an octree over ``shape`` with base nodes of ``base`` voxels and (byte-sized)
    gradient extrema from level ``gradient_level`` up (None: no gradient)."""
    counts = [-(-n // base) for n in shape]
    total, level = 0, 0
    while True:
        with_gradient = gradient_level is not None and level >= gradient_level
        total += 2 * (value_itemsize + with_gradient) * int(np.prod(counts))
        if counts == [1, 1, 1]:
            return total
        counts = [-(-c // 2) for c in counts]
        level += 1


def _layout(shape, base, value_itemsize, with_gradient, volume_nbytes):
    """(base, gradient_level): ``base`` or, when None, the smallest power of two from
    DEFAULT_BASE that fits MAX_MEMORY_FRACTION, with the gradient extrema at the base level
    when that fits too, else from level 1 up."""
    limit = MAX_MEMORY_FRACTION * volume_nbytes
    bases = [base] if base is not None else [DEFAULT_BASE << n for n in range(5)]
    for b in bases:
        levels = (None,) if not with_gradient else (0, 1)
        for gradient_level in levels:
            if _octree_nbytes(shape, b, value_itemsize, gradient_level) <= limit:
                return b, gradient_level
    return bases[-1], (1 if with_gradient else None)


@dataclass(frozen=True, eq=False)
class MinMaxOctree:
    """A min-max octree of a volume's classification inputs (see the module docstring).

    Attributes
    ----------
    shape : tuple of int
        The volume's ``(nz, ny, nx)``.
    base : int
        Edge of a base node in voxels, a power of two; base node ``(bz, by, bx)`` holds voxels
        ``[bz*B, (bz+1)*B) x [by*B, ...) x [bx*B, ...)`` clipped to the volume.
    levels : tuple of OctreeLevel
        ``levels[0]`` the base nodes, each next level the extrema of 2x2x2 nodes of the one
        below (partial at the far edges), the last the root ``(1, 1, 1)``.
    value_index : IndexSpace
        Index space of the data value.
    gradient_index : IndexSpace or None
        Index space of the gradient magnitude; None when built without it.
    gradient_level : int or None
        The lowest level holding gradient extrema (their arrays are None below it): 0, or 1
        where base-level gradient extrema would take the octree past
        :data:`MAX_MEMORY_FRACTION` (a base node then answers with its parent's gradient
        range, which contains its own: conservative). None without gradient.
    volume_nbytes : int
        Bytes of the volume it was built from.
    build_seconds : float
    """

    shape: tuple
    base: int
    levels: tuple
    value_index: IndexSpace
    gradient_index: IndexSpace | None
    gradient_level: int | None
    volume_nbytes: int
    build_seconds: float = 0.0

    @classmethod
    def build(cls, data: np.ndarray, gradient_magnitude: np.ndarray | None = None,
              base: int | None = None) -> "MinMaxOctree":
        """Build the octree of ``data`` (and of ``gradient_magnitude`` when given).

        Parameters
        ----------
        data : ndarray (nz, ny, nx) of uint8, uint16, int16 or float32
            The raw volume in its own type (``Volume.data``); never copied or widened.
        gradient_magnitude : float32 ndarray (nz, ny, nx), optional
            Gradient magnitude in data units per mm (:func:`shearwarp_cl.shading.
            gradient_magnitude`), the same the renderer classifies with; needed for transfer
            functions with gradient opacity.
        base : int, optional
            Base node edge in voxels, a power of two from 2 to 64. Default: the smallest power
            of two from :data:`DEFAULT_BASE` whose octree takes at most
            :data:`MAX_MEMORY_FRACTION` of the volume's bytes. The gradient extrema start at
            the base level when that fits the limit too, else at level 1
            (:attr:`gradient_level`).

        Raises
        ------
        InputError
            Bad shapes or types, non-finite values, a negative gradient magnitude, a bad base.
        """
        start = time.perf_counter()
        data = _check_data(data)
        if gradient_magnitude is not None:
            gradient_magnitude = _check_gradient(gradient_magnitude, data.shape)
        value_bytes = 1 if data.dtype.itemsize == 1 else 2
        base, gradient_level = _layout(data.shape, None if base is None else _check_base(base),
                                       value_bytes, gradient_magnitude is not None, data.nbytes)

        # Extrema of the raw values per base node, mapped to indices afterwards: the index map
        # is monotone, so this equals the extrema of the indices, without an index volume.
        raw_min = _block_extrema(data, base, np.minimum)
        raw_max = _block_extrema(data, base, np.maximum)
        if data.dtype == _FLOAT_DTYPE:
            lo, hi = float(raw_min.min()), float(raw_max.max())
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise InputError("data: contains NaN or Inf; replace them (e.g. np.nan_to_num) "
                                 "first")
            value_index = _value_space(data, (lo, hi))
        else:
            value_index = _value_space(data)
        arrays = [value_index.indices(raw_min), value_index.indices(raw_max)]

        levels = _pyramid(arrays)
        gradient_index = None
        if gradient_magnitude is not None:
            g_min = _block_extrema(gradient_magnitude, base, np.minimum)
            g_max = _block_extrema(gradient_magnitude, base, np.maximum)
            lo, hi = float(g_min.min()), float(g_max.max())
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise InputError("gradient_magnitude: contains NaN or Inf; recompute it from "
                                 "finite data")
            if lo < 0:
                raise InputError("gradient_magnitude: has negative entries; a magnitude is "
                                 "never negative")
            gradient_index = IndexSpace.bins(0.0, hi, GRADIENT_BINS)
            gradients = _pyramid([gradient_index.indices(g_min), gradient_index.indices(g_max)])
            gradient_level = min(gradient_level, len(levels) - 1)
            levels = [OctreeLevel(level.value_min, level.value_max, *(
                (g_level.value_min, g_level.value_max) if n >= gradient_level else (None, None)))
                for n, (level, g_level) in enumerate(zip(levels, gradients))]
        for level in levels:
            for a in (level.value_min, level.value_max, level.gradient_min, level.gradient_max):
                if a is not None:
                    a.flags.writeable = False
        return cls(shape=tuple(int(n) for n in data.shape), base=base, levels=tuple(levels),
                   value_index=value_index, gradient_index=gradient_index,
                   gradient_level=gradient_level, volume_nbytes=int(data.nbytes),
                   build_seconds=time.perf_counter() - start)

    @property
    def node_shift(self) -> int:
        """log2 of :attr:`base`: voxel index ``>> node_shift`` is the base node index."""
        return self.base.bit_length() - 1

    @property
    def node_counts(self) -> tuple:
        """Base nodes per axis, ``(nodes_z, nodes_y, nodes_x)``."""
        return self.levels[0].shape

    @property
    def depth(self) -> int:
        """Number of levels, base to root."""
        return len(self.levels)

    @property
    def has_gradient(self) -> bool:
        return self.gradient_index is not None

    @property
    def nbytes(self) -> int:
        """Bytes of all levels' arrays."""
        return sum(level.nbytes for level in self.levels)

    @property
    def memory_fraction(self) -> float:
        """:attr:`nbytes` over the volume's bytes."""
        return self.nbytes / self.volume_nbytes


def _pyramid(extrema):
    """Levels of (min, max) arrays from the base ones up to the root, each the extrema of
    2x2x2 nodes of the one below: a list of OctreeLevel (only its value fields used)."""
    levels = [OctreeLevel(*extrema)]
    while levels[-1].shape != (1, 1, 1):
        below = levels[-1]
        levels.append(OctreeLevel(_block_extrema(below.value_min, 2, np.minimum),
                                  _block_extrema(below.value_max, 2, np.maximum)))
    return levels


def _check_data(data):
    if not isinstance(data, np.ndarray):
        raise InputError(f"data: expected a NumPy array, got {type(data).__name__}; pass "
                         f"Volume.data")
    if data.ndim != 3 or 0 in data.shape:
        raise InputError(f"data: expected a non-empty 3-D volume [z, y, x], got shape "
                         f"{data.shape}")
    if data.dtype not in _TABLE_DTYPES and data.dtype != _FLOAT_DTYPE:
        raise InputError(f"data: dtype {data.dtype} is not supported; use uint8, uint16, int16 "
                         f"or float32 (Volume's types)")
    return data


def _check_gradient(gm, shape):
    if not isinstance(gm, np.ndarray) or gm.dtype != _FLOAT_DTYPE:
        raise InputError("gradient_magnitude: expected a float32 NumPy array (data units per "
                         "mm); use shading.gradient_magnitude(shading.gradients(data, spacing))")
    if gm.shape != shape:
        raise InputError(f"gradient_magnitude: shape {gm.shape} does not match data shape "
                         f"{shape}; compute it from the same volume")
    return gm


def _check_base(base):
    if isinstance(base, (bool, np.bool_)) or not isinstance(base, (int, np.integer)):
        raise InputError(f"base: expected an int power of two from 2 to 64, got {base!r}")
    base = int(base)
    if base < 2 or base > 64 or base & (base - 1):
        raise InputError(f"base: {base} is not a power of two from 2 to 64; use e.g. base=4")
    return base


# -- summed-area tables -----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SummedAreaTable:
    """Counts of visible (opacity > min_voxel_opacity) index cells, cumulated.

    ``sums`` has a leading zero row (and column): ``sums[a + 1]`` counts the visible indices
    ``0..a``, so the count over ``[lo, hi]`` *inclusive at both ends* is ``sums[hi + 1] -
    sums[lo]``. In two dimensions the value axis may start at ``value_first`` and group
    ``2**value_shift`` indices per cell (a cell is visible if any of its indices is with any
    gradient bin of the column).
    """

    sums: np.ndarray
    value_first: int = 0
    value_shift: int = 0

    @property
    def ndim(self) -> int:
        return self.sums.ndim

    def count(self, value_min, value_max, gradient_min=None, gradient_max=None) -> np.ndarray:
        """Visible cells over ``[value_min, value_max]`` (x ``[gradient_min, gradient_max]``),
        both ends included; integer arrays of indices of any one shape. int32 ndarray."""
        if self.ndim == 1 and not (self.value_first or self.value_shift):
            # The common case, without index arithmetic: gathers straight from the index
            # arrays (np.take is about twice as fast as fancy indexing here).
            return np.take(self.sums[1:], value_max) - np.take(self.sums[:-1], value_min)
        # int32 index arithmetic (the tables hold < 2**31 entries): half the memory traffic.
        lo = (np.asarray(value_min, np.int32) - self.value_first) >> self.value_shift
        hi = ((np.asarray(value_max, np.int32) - self.value_first) >> self.value_shift) + 1
        if self.ndim == 1:
            return np.take(self.sums, hi) - np.take(self.sums, lo)
        if gradient_min is None or gradient_max is None:
            raise InputError("count: this table is two-dimensional; give the gradient index "
                             "range too")
        width = self.sums.shape[1]
        flat = self.sums.reshape(-1)
        glo = np.asarray(gradient_min, np.int32)
        ghi = np.asarray(gradient_max, np.int32) + 1
        lo *= width
        hi *= width
        return (np.take(flat, hi + ghi) - np.take(flat, lo + ghi) - np.take(flat, hi + glo)
                + np.take(flat, lo + glo))


def _check_threshold(min_voxel_opacity) -> np.float32:
    try:
        value = float(min_voxel_opacity)
    except (TypeError, ValueError):
        raise InputError(f"min_voxel_opacity={min_voxel_opacity!r} must be a number in [0, 1)"
                         ) from None
    if not (math.isfinite(value) and 0.0 <= value < 1.0):
        raise InputError(f"min_voxel_opacity={min_voxel_opacity!r} must be in [0, 1)")
    # float32, as the classified opacities are compared (ClassifiedVolume.stored).
    return np.float32(value)


def _check_tf(tf):
    if not isinstance(tf, TransferFunction):
        raise InputError(f"transfer_function: expected a TransferFunction, got "
                         f"{type(tf).__name__}")
    return tf


def _value_opacity(tf: TransferFunction, space: IndexSpace) -> np.ndarray:
    """Per value index, the (bound of the) opacity ``classify`` gives before gradient opacity:
    float32 table entries, or float64 bin bounds."""
    if space.kind == "table":
        return tf.opacity_table(space.dtype)
    return space.curve_bound(tf.opacity_points)


def _cumulate(visible: np.ndarray) -> np.ndarray:
    """The inclusive prefix sums of a 1-D or 2-D bool table behind a zero row (and column)."""
    # Last axis first, then accumulating whole rows in place on a contiguous array: twice as
    # fast as cumulating into the strided interior of the result.
    counts = np.cumsum(visible, axis=-1, dtype=np.int32)
    if visible.ndim == 2:
        np.add.accumulate(counts, axis=0, out=counts)
    sums = np.zeros(tuple(n + 1 for n in visible.shape), np.int32)
    sums[(slice(1, None),) * visible.ndim] = counts
    return sums


def opacity_sat(transfer_function, min_voxel_opacity, index) -> SummedAreaTable:
    """The 1-D summed-area table of the value opacity above ``min_voxel_opacity``.

    Parameters
    ----------
    transfer_function : TransferFunction
        Its opacity curve (gradient opacity, if any, is ignored: the factor is at most 1, so
        this table is a valid, looser, answer for gradient-opacity functions too).
    min_voxel_opacity : float in [0, 1)
        Voxels at or below it are transparent; compared in float32 as the classification does.
    index : IndexSpace or integer dtype
        The value index space (``octree.value_index``).

    Returns
    -------
    SummedAreaTable
        ``sums`` int32 (size + 1,): entry ``a + 1`` counts the indices ``<= a`` whose opacity
        exceeds the threshold (exactly, for lookup tables).
    """
    tf = _check_tf(transfer_function)
    threshold = _check_threshold(min_voxel_opacity)
    space = _as_space(index)
    return SummedAreaTable(_cumulate(_value_opacity(tf, space) > threshold))


#: Largest value axis of a 2-D table; a wider value range is grouped in powers of two.
MAX_SAT_VALUE_CELLS = 2048


def gradient_opacity_sat(transfer_function, min_voxel_opacity, index, gradient_index,
                         value_range=None) -> SummedAreaTable:
    """The 2-D summed-area table over (value index, gradient index) of value opacity x
    gradient opacity (``classify``'s product) above ``min_voxel_opacity``.

    Parameters
    ----------
    transfer_function : TransferFunction
        With ``gradient_opacity``.
    min_voxel_opacity : float in [0, 1)
    index : IndexSpace or integer dtype
        The value index space (``octree.value_index``).
    gradient_index : IndexSpace
        The gradient magnitude's bins (``octree.gradient_index``).
    value_range : (int, int), optional
        The value indices the table must cover (the octree root's extrema): the table then
        spans only them. Default: the whole index space.

    Returns
    -------
    SummedAreaTable
        ``sums`` int32 (cells + 1, gradient bins + 1). The value axis holds at most
        :data:`MAX_SAT_VALUE_CELLS` cells; a wider range groups ``2**value_shift`` indices per
        cell (its opacity the largest of them), which keeps the answer conservative.
    """
    tf = _check_tf(transfer_function)
    threshold = _check_threshold(min_voxel_opacity)
    space = _as_space(index)
    if not tf.needs_gradient:
        raise InputError("transfer_function: has no gradient_opacity; use opacity_sat")
    if not isinstance(gradient_index, IndexSpace) or gradient_index.kind != "bins":
        raise InputError("gradient_index: expected the octree's gradient IndexSpace "
                         "(octree.gradient_index); build the octree with gradient_magnitude")
    first, last = (0, space.size - 1) if value_range is None else map(int, value_range)
    if not 0 <= first <= last < space.size:
        raise InputError(f"value_range: ({first}, {last}) must lie within 0..{space.size - 1}")
    cells = last - first + 1
    shift = 0
    while (cells + (1 << shift) - 1) >> shift > MAX_SAT_VALUE_CELLS:
        shift += 1
    alpha = np.asarray(_value_opacity(tf, space)[first:last + 1], np.float64)
    if shift:
        grouped = -(-cells // (1 << shift)) << shift
        alpha = np.pad(alpha, (0, grouped - cells)).reshape(-1, 1 << shift).max(axis=1)
    factor = gradient_index.curve_bound(tf.gradient_opacity_points)
    # classify multiplies the float32 value opacity by the float64 factor and rounds to
    # float32; float32(p) > t implies p > t, and the slack covers the kernel's float32 product.
    visible = np.multiply.outer(alpha * (1.0 + SLACK), factor) > threshold
    return SummedAreaTable(_cumulate(visible), value_first=first, value_shift=shift)


# -- per-node answers -------------------------------------------------------------------------


def _level_transparency(sats, octree, n, nodes=None):
    """Which nodes of level ``n`` (all, or the flat indices ``nodes``) ``sats`` (the value
    table, then the 2-D table or None) call transparent: bool, of the level's shape (all) or
    flat."""
    value_sat, joint_sat = sats
    level = octree.levels[n]
    value_min, value_max = level.value_min, level.value_max
    if nodes is not None:
        value_min, value_max = value_min.reshape(-1)[nodes], value_max.reshape(-1)[nodes]
    transparent = value_sat.count(value_min, value_max) == 0
    if joint_sat is None:
        return transparent
    # The gradient factor is at most 1, so what the value table calls transparent is; the 2-D
    # table (4 gathers a node instead of 2) looks only at the rest (256^3 phantom, B = 4: 1.6
    # against 4-6 ms for every node through the 2-D table).
    rest = np.flatnonzero(~transparent)
    ids = rest if nodes is None else nodes[rest]
    g_level = max(n, octree.gradient_level)
    if g_level != n:  # the parent's gradient range, which contains the node's
        coords = np.unravel_index(ids, level.shape)
        ids = np.ravel_multi_index(tuple(c >> (g_level - n) for c in coords),
                                   octree.levels[g_level].shape)
    gradients = octree.levels[g_level]
    transparent.reshape(-1)[rest] = joint_sat.count(
        value_min.reshape(-1)[rest], value_max.reshape(-1)[rest],
        gradients.gradient_min.reshape(-1)[ids], gradients.gradient_max.reshape(-1)[ids]) == 0
    return transparent


def node_transparency(octree: MinMaxOctree, transfer_function, min_voxel_opacity, *,
                      top_down: bool = False) -> np.ndarray:
    """Which base nodes the transfer function makes transparent everywhere.

    Parameters
    ----------
    octree : MinMaxOctree
    transfer_function : TransferFunction
        With gradient opacity the octree must have been built with gradient magnitude.
    min_voxel_opacity : float in [0, 1)
    top_down : bool
        Decide the coarse levels first and look up only the children of non-transparent nodes
        (same answer; slower as measured, see the module docstring).

    Returns
    -------
    transparent : bool ndarray (nodes_z, nodes_y, nodes_x)
        True where no voxel of the node can have opacity > ``min_voxel_opacity`` (exact for
        integer data without gradient opacity, conservative otherwise). Cache it per
        ``transfer_function.key``.
    """
    if not isinstance(octree, MinMaxOctree):
        raise InputError(f"octree: expected a MinMaxOctree, got {type(octree).__name__}")
    tf = _check_tf(transfer_function)
    joint_sat = None
    if tf.needs_gradient:
        if not octree.has_gradient:
            raise InputError("octree: the transfer function has gradient_opacity but the octree "
                             "was built without gradient magnitude; build it with "
                             "MinMaxOctree.build(data, gradient_magnitude=...)")
        root = octree.levels[-1]
        joint_sat = gradient_opacity_sat(tf, min_voxel_opacity, octree.value_index,
                                         octree.gradient_index, (int(root.value_min.item()),
                                                                 int(root.value_max.item())))
    sats = (opacity_sat(tf, min_voxel_opacity, octree.value_index), joint_sat)
    if not top_down:
        return _level_transparency(sats, octree, 0)

    # Coarse to fine: a node inside a transparent parent is transparent (its index ranges lie
    # within the parent's), so only the children of non-transparent nodes are looked up.
    transparent = _level_transparency(sats, octree, octree.depth - 1)
    for n in range(octree.depth - 2, -1, -1):
        nz, ny, nx = octree.levels[n].shape
        inherited = transparent[np.arange(nz)[:, None, None] >> 1, np.arange(ny)[None, :, None]
                                >> 1, np.arange(nx)[None, None, :] >> 1]
        open_nodes = np.flatnonzero(~inherited)
        transparent = inherited.copy()
        if open_nodes.size:
            transparent.reshape(-1)[open_nodes] = _level_transparency(sats, octree, n,
                                                                      open_nodes)
    return transparent


# -- stretch lists ----------------------------------------------------------------------------


def stretch_lists(transparent: np.ndarray, axis: int, shape, base: int):
    """Per node row of principal axis ``axis``, the voxel ranges that may be non-transparent.

    Parameters
    ----------
    transparent : bool ndarray (nodes_z, nodes_y, nodes_x)
        :func:`node_transparency`'s answer.
    axis : {0, 1, 2}
        Principal axis (0 = x, 1 = y, 2 = z); the permuted frame is
        :data:`shearwarp_cl.volume.PERMUTATIONS`\\ ``[axis]`` (scanlines along ``i``, rows
        along ``j``, slices along ``k``).
    shape : (nz, ny, nx)
        The volume's shape.
    base : int
        The octree's base node edge.

    Returns
    -------
    offsets : int32 ndarray (nk_b * nj_b + 1,)
        Node row ``kb * nj_b + jb`` (the node row of voxel scanline ``(k, j)`` is ``(k >>
        log2 base, j >> log2 base)``) owns ``stretches[offsets[row]:offsets[row + 1]]``.
    stretches : int32 ndarray (M, 2)
        Half-open voxel ranges ``[i0, i1)`` along ``i``, ascending and disjoint within a row,
        each a maximal run of non-transparent nodes, ``i1`` clipped to ``ni``.
    """
    if axis not in PERMUTATIONS:
        raise InputError(f"axis={axis!r} must be 0 (x), 1 (y) or 2 (z)")
    base = _check_base(base)
    try:
        shape = tuple(int(n) for n in shape)
    except TypeError:
        raise InputError(f"shape: expected (nz, ny, nx), got {shape!r}") from None
    expected = tuple(-(-n // base) for n in shape)
    if (not isinstance(transparent, np.ndarray) or transparent.dtype != np.bool_
            or len(shape) != 3 or transparent.shape != expected):
        raise InputError(f"transparent: expected a bool array of shape {expected} (the base "
                         f"nodes of a {shape} volume with base {base}); pass node_transparency"
                         f"'s answer for the same octree")
    order = permuted_order(axis)
    ni = shape[order[2]]
    nk_b, nj_b, ni_b = (expected[a] for a in order)
    rows = nk_b * nj_b
    padded = np.zeros((rows, ni_b + 2), np.bool_)
    padded[:, 1:-1] = ~transparent.transpose(order).reshape(rows, ni_b)
    # Each row starts and ends transparent in the padding, so its changes alternate start, end.
    line, position = np.nonzero(padded[:, 1:] != padded[:, :-1])
    stretches = np.empty((position.size // 2, 2), np.int32)
    stretches[:, 0] = position[0::2] * base
    stretches[:, 1] = np.minimum(position[1::2] * base, ni)
    offsets = np.zeros(rows + 1, np.int32)
    np.cumsum(np.bincount(line[0::2], minlength=rows), out=offsets[1:])
    return offsets, stretches


def occupied_node_rows(offsets, nj: int, nk: int, base: int) -> np.ndarray:
    """Per voxel slice ``k``, the voxel rows ``[first, end)`` from its first to its last node
    row with stretches (clipped to ``nj``; ``(0, 0)`` when none has any), from
    :func:`stretch_lists`'s ``offsets``: the rows the compositing kernel decodes at most
    (``RunLengthVolume.occupied_rows``, at node granularity). int32, shape ``(nk, 2)``."""
    base = _check_base(base)
    nj_b, nk_b = -(-nj // base), -(-nk // base)
    filled = (np.diff(np.asarray(offsets, np.int64)) > 0).reshape(nk_b, nj_b)
    any_filled = filled.any(axis=1)
    first = np.argmax(filled, axis=1) * base
    end = np.minimum((nj_b - np.argmax(filled[:, ::-1], axis=1)) * base, nj)
    rows = np.where(any_filled[:, None], np.stack([first, end], axis=1), 0)
    return np.repeat(rows, base, axis=0)[:nk].astype(np.int32)
