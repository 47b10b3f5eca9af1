"""The shear-warp factorization of a view: ``M_view = M_warp2d . S . P``.

``P`` permutes the object axes so that the principal axis -- the one most parallel to the
viewing direction -- becomes the slice axis ``k``; ``S`` translates slice ``k`` by
``(k * shear_i + offset_i, k * shear_j + offset_j)`` so that every viewing ray runs along ``k``;
``M_warp2d`` maps the resulting intermediate image to the final image. Everything here is a few
dozen floating-point operations per frame on the host; the kernels place each slice from the
shear and offset themselves (a perspective view's slices from a table).

Perspective views (last row of ``M`` not ``(0, 0, 0, 1)``) factor the same way with the eye
``e`` moved into permuted coordinates: slice ``k`` is scaled by ``s_k = (k_unit - e_k) / (k - e_k)``
toward the eye's foot and translated, ``x = s_k * i + t_i(k)`` with
``t_i(k) = (1 - s_k) * e_i + offset_i``, so the plane ``k_unit`` maps 1:1 (by default the
volume's middle slice, :data:`UNIT_SLICE_DEPTH`), the slices in front of it enlarged and those
behind it shrunk; ``M_warp2d`` is then a 3x3 homography, intermediate ``(x, y, 1)`` to
``(u q, v q, q)``, and each ray crosses its own path length between slices,
``sqrt(1 + ((x - x_e)^2 + (y - y_e)^2) / d^2)`` (``(x_e, y_e)``: the eye's foot in the
intermediate image; ``d``: its distance to the plane ``k_unit``). See
:func:`factorize_perspective`.

Permuted coordinates follow VolPack's cyclic choice: for principal axis z the slice scanlines
run along x and the rows along y; for x, along y and z; for y, along z and x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .camera import eye_position, is_perspective
from .errors import InputError
# The axis permutations belong to the volume's axes (the encoding needs them too, and must not
# depend on this per-frame stage); they are re-exported here, where the factorization uses them.
from .volume import AXIS_NAMES, PERMUTATIONS, permuted_order

__all__ = ["ViewFactorization", "ParallelView", "factorize_view", "factor_matrix",
           "as_factorization", "permuted_order", "PERMUTATIONS", "AXIS_NAMES",
           "is_perspective", "eye_position", "MAX_SHEAR", "MIN_SLICE_SCALE", "MINIFY_BELOW",
           "PRINCIPAL_AXIS_RULES", "UNIT_SLICE_DEPTH", "PERSPECTIVE_FILTERS", "minify_threshold",
           "validate_unit_depth"]

#: Largest intermediate image accepted, in pixels; only absurd zooms get there.
MAX_INTERMEDIATE_PIXELS = 1 << 26

#: A parallel view's shear below this is zero (rounding of the rotation leaves 1e-16).
SHEAR_SNAP = 1e-12

#: Perspective: the largest sideways step per slice (in either slice direction) any ray through
#: the volume may take along the principal axis. A parallel view's principal axis keeps every
#: ray within 1; a perspective one cannot near a 45-degree view (the rays fan out), so the bound
#: is looser, but beyond it a ray skips several voxels sideways between two samples (the
#: zeroth-order interpolation between slices aliases) and the path length per slice grows past
#: sqrt(1 + 2 * 4^2) = 5.7: an eye closer than that is refused with the distance that works.
MAX_SHEAR = 4.0

#: Perspective: the smallest ratio of the farthest slice's scale to the nearest's. The nearest
#: slice's scale is at least 1 (:data:`UNIT_SLICE_DEPTH`), so no slice is scaled below this: the
#: minifying filter's footprint, and so a band's scratch rows, grow as its inverse.
MIN_SLICE_SCALE = 1.0 / 8.0

#: Perspective: slices scaled below this average their voxel footprint (a tent of half-width
#: 1/scale voxels, normalised); slices at or above it keep bilinear weights (a tent of
#: half-width 1 voxel). At 0.5 and above every voxel still feeds some pixel (pixels at most two
#: voxels apart, bilinear support two voxels); below, bilinear weights would drop voxels
#: outright. Measured (PSNR against the perspective ray cast, step 1/8, thresholds off; CT and
#: MRI heads, 256^2, fov 20/40/60 at views (30, 20), (45, 0), (0, 45), (45, 45); README
#: "Perspective"): down to 0.5 bilinear is never worse than the footprint tent (by up to 1 dB
#: better: the tent blurs what the ray cast resolves) and costs half as much; below 0.5 the
#: tent trades up to 0.5 dB of that PSNR for not dropping voxels (measured with the nearest
#: slice 1:1, before UNIT_SLICE_DEPTH; PERSPECTIVE_FILTERS has the other choices).
MINIFY_BELOW = 0.5

#: Perspective resampling filters (the Renderer's ``perspective_filter``) and the scale below
#: which each averages a slice's voxel footprint instead of taking bilinear weights: "auto"
#: (:data:`MINIFY_BELOW`), "bilinear" (never: bilinear at every scale) and "tent" (every
#: shrunk slice, scale < 1, takes the footprint tent of half-width 1/s voxels).
PERSPECTIVE_FILTERS = {"auto": MINIFY_BELOW, "bilinear": 0.0, "tent": 1.0}

#: Perspective: where the slice that keeps scale 1 lies, as a fraction of the way from the
#: slice nearest the eye (0) to the farthest (1); slices in front of it are enlarged, those
#: behind it shrunk. The intermediate image's pixels are that slice's voxels, so this sets its
#: resolution. With the nearest slice 1:1 (0), the rays through the middle of the volume lie
#: 1/s_mid voxels apart (1.45 at fov 40, 1.8 at fov 60 on the CT head at view 45/0) where a
#: parallel view's lie one voxel apart, and the bilinear warp between those sparser rays cost
#: 1.2-3.2 dB of mean PSNR against the perspective ray cast at fov 40-60 (the resampling
#: filter, the per-ray opacity correction, the warp's interpolation order, the principal axis
#: and the reference measured as no cause: bench/perspective_isolation.py, README
#: "Perspective"). Measured (CT and MRI heads, the trade study's six views, 256^2, thresholds
#: 0.05 / 0.95), mean PSNR minus parallel's at fov 20 / 40 / 60: depth 0: CT -0.23 / -1.66 /
#: -3.24, MRI +0.41 / -1.19 / -2.31; depth 0.25: CT +0.42 / -0.14 / -0.70, MRI +0.26 / -0.33 /
#: -0.64, for 1.1-1.25x / 1.2-1.7x / 1.3-2.7x the intermediate pixels; depth 0.5: CT +0.99 /
#: +0.99 / +0.69, MRI +0.69 / +0.57 / +0.28, for 1.2-1.5x / 1.4-2.6x / 1.6-5.1x. 0.25 is the
#: cheapest of those within the issue's 1 dB of parallel at every field of view.
UNIT_SLICE_DEPTH = 0.25

#: How a perspective view's principal axis is chosen (see :func:`principal_axis`).
PRINCIPAL_AXIS_RULES = ("central", "vote")


@dataclass(frozen=True)
class ViewFactorization:
    """Everything a frame needs from the view, in the permuted (i, j, k) frame.

    Attributes
    ----------
    axis : int
        Principal axis in object coordinates (0 = x, 1 = y, 2 = z).
    permutation : tuple of int
        Object axes (x = 0, y = 1, z = 2) that become i (scanline), j (row) and k (slice).
    counts : tuple of int
        ``(ni, nj, nk)``: voxels along i, j and k.
    shear : tuple of float
        ``(shear_i, shear_j)``: intermediate-image translation per unit of k.
    offset : tuple of float
        ``(offset_i, offset_j)``: translation of slice ``k = 0``, chosen so no slice lands at
        negative intermediate coordinates.
    k_step : int
        +1 when slice 0 is nearest the viewer, -1 when slice ``nk - 1`` is; compositing
        visits ``k_first, k_first + k_step, ...``.
    intermediate_size : tuple of int
        ``(width, height)`` of the intermediate image.
    warp : ndarray, shape (2, 3)
        Affine map from intermediate pixel ``(x, y, 1)`` to final image ``(u, v)``.
    path_length : float
        Length of a viewing ray between two adjacent slices, in voxel-index units (the
        exponent of the opacity correction, since opacities are per unit index length).
    view_direction : ndarray, shape (3,)
        Unit direction of increasing depth in object index coordinates (x, y, z).
    normal_to_eye : ndarray, shape (3, 3)
        Maps a world-space (per-mm) normal to an eye-space direction (normalise after).
    matrix : ndarray, shape (4, 4)
        The view matrix this was factored from.
    perspective : bool
        Whether the view is a perspective one; the fields below are its own (parallel views
        leave them at their defaults). For a perspective view ``shear`` and ``path_length`` are
        those of the central ray (informative only: every ray has its own), ``offset`` places the
        slices (see :meth:`slice_translation`) and ``warp`` is None: use :attr:`homography`.
    eye : ndarray, shape (3,)
        The eye in permuted voxel-index coordinates ``(e_i, e_j, e_k)``.
    eye_foot : tuple of float
        ``(x_e, y_e)``: the eye's foot on the slice planes, in intermediate pixels.
    unit_distance : float
        ``d``: the eye's distance to the plane ``k_unit``, voxel-index units.
    projective_warp : ndarray, shape (3, 3)
        Intermediate ``(x, y, 1)`` to ``(u q, v q, q)``.
    minify_below : float
        Slices scaled below this average their voxel footprint; at or above it they keep
        bilinear weights (:data:`MINIFY_BELOW`, or the value of a :data:`PERSPECTIVE_FILTERS`
        choice).
    k_unit : float
        The slice plane (k, possibly between two slices) that maps 1:1 into the intermediate
        image (:data:`UNIT_SLICE_DEPTH`).
    """

    axis: int
    permutation: tuple
    counts: tuple
    shear: tuple
    offset: tuple
    k_step: int
    intermediate_size: tuple
    warp: np.ndarray
    path_length: float
    view_direction: np.ndarray
    normal_to_eye: np.ndarray
    matrix: np.ndarray
    perspective: bool = False
    eye: np.ndarray | None = None
    eye_foot: tuple = (0.0, 0.0)
    unit_distance: float = 0.0
    projective_warp: np.ndarray | None = None
    minify_below: float = MINIFY_BELOW
    k_unit: float = 0.0

    @property
    def homography(self) -> np.ndarray:
        """The warp as a 3x3 map from intermediate ``(x, y, 1)`` to ``(u q, v q, q)`` (for a
        parallel view the affine warp with the row ``(0, 0, 1)``)."""
        if self.perspective:
            return self.projective_warp
        return np.vstack([self.warp, [0.0, 0.0, 1.0]])

    @property
    def k_near(self) -> int:
        """The slice nearest the eye (the first composited)."""
        return self.k_first

    @property
    def k_first(self) -> int:
        return 0 if self.k_step > 0 else self.counts[2] - 1

    @property
    def slice_order(self) -> np.ndarray:
        """Slice indices k, front to back."""
        nk = self.counts[2]
        return np.arange(nk) if self.k_step > 0 else np.arange(nk - 1, -1, -1)

    @property
    def zero_fractions(self) -> tuple[bool, bool]:
        """Whether every slice's fraction of :meth:`slice_translation` along i (and along j)
        is exactly zero -- the shear zero and the offset whole, as in views along a volume
        axis and turntables at elevation 0 -- so a pixel takes one voxel along it, of weight
        1. Always false in perspective, whose slices are scaled."""
        if self.perspective:
            return (False, False)
        (shear_i, shear_j), (offset_i, offset_j) = self.shear, self.offset
        return (shear_i == 0.0 and offset_i == math.floor(offset_i),
                shear_j == 0.0 and offset_j == math.floor(offset_j))

    @classmethod
    def from_parallel(cls, view: "ParallelView") -> "ViewFactorization":
        """The full factorization of a parallel view given as plain numbers, its arrays made
        from them."""
        dx, dy, dz = view.direction
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        return cls(axis=view.axis, permutation=view.permutation, counts=view.counts,
                   shear=view.shear, offset=view.offset, k_step=view.k_step,
                   intermediate_size=view.intermediate_size,
                   warp=np.array(view.warp, np.float64).reshape(2, 3),
                   path_length=view.path_length,
                   view_direction=np.array([dx / length, dy / length, dz / length]),
                   normal_to_eye=np.array(view.normal_to_eye, np.float64).reshape(3, 3),
                   matrix=np.array(view.rows, np.float64))

    def slice_translation(self, k) -> tuple[np.ndarray, np.ndarray]:
        """Intermediate-image position ``(t_i, t_j)`` of voxel (0, 0) of slice(s) ``k``."""
        k = np.asarray(k, dtype=np.float64)
        if self.perspective:
            s = self.slice_scale(k)
            return ((1.0 - s) * self.eye[0] + self.offset[0],
                    (1.0 - s) * self.eye[1] + self.offset[1])
        return k * self.shear[0] + self.offset[0], k * self.shear[1] + self.offset[1]

    def slice_scale(self, k) -> np.ndarray:
        """Scale ``s_k`` of slice(s) ``k`` in the intermediate image: 1 for a parallel view;
        ``(k_unit - e_k) / (k - e_k)`` for a perspective one (above 1 in front of ``k_unit``)."""
        k = np.asarray(k, dtype=np.float64)
        if not self.perspective:
            return np.ones_like(k)
        e_k = self.eye[2]
        return (self.k_unit - e_k) / (k - e_k)

    @property
    def min_slice_scale(self) -> float:
        """The smallest slice scale of the view (its farthest slice's)."""
        far = self.counts[2] - 1 - self.k_near
        return float(self.slice_scale(far))

    def slice_reach(self, k) -> np.ndarray:
        """Half-width in voxels of slice(s) ``k``'s resampling tent: 1 (bilinear) at scales of
        :attr:`minify_below` and above, ``1/s`` (the voxel footprint of one intermediate pixel)
        below."""
        s = self.slice_scale(k)
        return np.where(s < self.minify_below, 1.0 / s, 1.0)

    @property
    def max_reach(self) -> float:
        """The largest tent half-width of the view's slices (its farthest slice's)."""
        return float(self.slice_reach(self.counts[2] - 1 - self.k_near))

    def perspective_slice_table(self) -> np.ndarray:
        """Per slice, in compositing order, two float32 quadruples: ``(s, 1/s, t_i, t_j)`` and
        ``(reach, 1/reach, 0, 0)`` (:meth:`slice_reach`). Shape (nk, 8)."""
        order = self.slice_order
        s = self.slice_scale(order)
        ti, tj = self.slice_translation(order)
        reach = self.slice_reach(order)
        table = np.zeros((len(order), 8), np.float32)
        table[:, 0], table[:, 1], table[:, 2], table[:, 3] = s, 1.0 / s, ti, tj
        table[:, 4], table[:, 5] = reach, 1.0 / reach
        return table

    def path_lengths(self, x, y) -> np.ndarray:
        """Each ray's path length between two slices at intermediate pixels ``(x, y)``, in
        voxel-index units (the exponent of its opacity correction)."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if not self.perspective:
            return np.full(np.broadcast(x, y).shape, self.path_length)
        xe, ye = self.eye_foot
        return np.sqrt(1.0 + ((x - xe) ** 2 + (y - ye) ** 2) / self.unit_distance ** 2)

    def slice_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-slice integer shifts and bilinear weights, in compositing (front-to-back) order:
        what the compositing kernel computes per slice (``slice_position`` in
        kernels/composite_parallel.cl, in double: bit for bit these).

        Returns ``shift`` (int32, (nk, 2)): ``floor(t_i), floor(t_j)``, and ``frac`` (float32,
        (nk, 2)): ``t - floor(t)``. Intermediate pixel ``x`` of slice ``k`` blends voxel
        ``i = x - shift_i`` with weight ``1 - frac_i`` and voxel ``i - 1`` with weight
        ``frac_i``; all pixels of a slice share the weights.
        """
        ti, tj = self.slice_translation(self.slice_order)
        t = np.stack([ti, tj], axis=1)
        shift = np.floor(t)
        return shift.astype(np.int32), (t - shift).astype(np.float32)

    def object_to_intermediate(self, points_xyz) -> np.ndarray:
        """Intermediate-image ``(x, y)`` and slice ``k`` of object points ``(..., 3)`` (x, y, z)."""
        p = np.asarray(points_xyz, dtype=np.float64)
        i, j, k = (p[..., a] for a in self.permutation)
        ti, tj = self.slice_translation(k)
        if self.perspective:
            s = self.slice_scale(k)
            return np.stack([s * i + ti, s * j + tj, k], axis=-1)
        return np.stack([i + ti, j + tj, k], axis=-1)

    def intermediate_to_image(self, xy) -> np.ndarray:
        """Final image ``(u, v)`` of intermediate points ``(..., 2)``."""
        xy = np.asarray(xy, dtype=np.float64)
        if self.perspective:
            h = self.projective_warp
            uvq = xy @ h[:, :2].T + h[:, 2]
            return uvq[..., :2] / uvq[..., 2:]
        return xy @ self.warp[:, :2].T + self.warp[:, 2]


class ParallelView(NamedTuple):
    """A parallel view's factorization as plain Python numbers: the fields of
    :class:`ViewFactorization` a frame's kernels need, named as there, with the arrays as
    row-major tuples (``warp`` six floats, ``normal_to_eye`` nine), the ray ``direction``
    unnormalised and the matrix as its ``rows``. A render loop factors every frame this way
    (:func:`factor_matrix`): the NumPy calls that make the arrays cost a frame more than its
    arithmetic, several times so on the cold caches its host work starts with, before its
    kernels can start. :meth:`ViewFactorization.from_parallel` makes the full object."""

    axis: int
    permutation: tuple
    counts: tuple
    shear: tuple
    offset: tuple
    k_step: int
    intermediate_size: tuple
    warp: tuple
    path_length: float
    direction: tuple
    normal_to_eye: tuple
    rows: list
    perspective = False
    # ViewFactorization's own, which read only fields of the same names
    k_first = ViewFactorization.k_first
    zero_fractions = ViewFactorization.zero_fractions


def as_factorization(view) -> ViewFactorization:
    """``view`` as a :class:`ViewFactorization` (a :class:`ParallelView` made into one)."""
    return ViewFactorization.from_parallel(view) if isinstance(view, ParallelView) else view


def factorize_view(matrix, shape, spacing=(1.0, 1.0, 1.0), axis=None,
                   principal_rule="central", perspective_filter="auto",
                   unit_depth=UNIT_SLICE_DEPTH) -> ViewFactorization:
    """Factor a view matrix for a volume of ``shape`` ``(nz, ny, nx)``.

    Parameters
    ----------
    matrix : array_like, shape (4, 4)
        Voxel-index-to-image matrix (see :mod:`shearwarp_cl.camera`): last row
        ``(0, 0, 0, 1)`` for a parallel view, anything else is a perspective one
        (:func:`factorize_perspective`).
    shape : tuple of int
        Volume shape ``(nz, ny, nx)``.
    spacing : tuple of float
        Voxel spacing ``(dz, dy, dx)`` in mm; only the shading frame depends on it, since the
        matrix already carries the voxels' proportions.
    axis : int, optional
        Slice along this object axis instead of the principal one (for a volume resampled
        per axis, whose own principal axis must not change under the resampling).
    principal_rule : {"central", "vote"}
        Perspective only: how the principal axis is chosen (:func:`principal_axis`).
    perspective_filter : {"auto", "bilinear", "tent"}
        Perspective only: the slices' resampling filter (:data:`PERSPECTIVE_FILTERS`).
    unit_depth : float
        Perspective only: where the slice of scale 1 lies, 0 (nearest the eye) to 1 (farthest)
        (:data:`UNIT_SLICE_DEPTH`).
    """
    return as_factorization(factor_matrix(matrix, shape, spacing, axis, principal_rule,
                                          perspective_filter, unit_depth))


def factor_matrix(matrix, shape, spacing=(1.0, 1.0, 1.0), axis=None, principal_rule="central",
                  perspective_filter="auto", unit_depth=UNIT_SLICE_DEPTH):
    """:func:`factorize_view` as a render loop calls it: a parallel view as a
    :class:`ParallelView` (plain numbers), a perspective one as its
    :class:`ViewFactorization`. ``matrix``: a 4x4 array, or its rows as four lists of four
    floats (:meth:`Camera.matrix_rows <shearwarp_cl.camera.Camera.matrix_rows>`)."""
    rows = matrix
    try:  # four lists of four, as Camera.matrix_rows makes them; anything else through NumPy
        four_rows = (type(rows) is list and len(rows) == 4
                     and len(rows[0]) == len(rows[1]) == len(rows[2]) == len(rows[3]) == 4)
    except TypeError:
        four_rows = False
    if not four_rows:
        m = np.asarray(matrix, dtype=np.float64)
        rows = m.tolist() if m.shape == (4, 4) else None
    # finiteness over the floats themselves: np.isfinite(m).all() costs 5 us a frame
    try:
        finite = rows is not None and all(map(math.isfinite,
                                              rows[0] + rows[1] + rows[2] + rows[3]))
    except TypeError:
        finite = False
    if not finite:
        raise InputError("view matrix must be a finite 4x4 array")
    last = rows[3]
    if last[0] == last[1] == last[2] == 0.0 and last[3] not in (0.0, 1.0):
        # an affine matrix in other homogeneous units: still parallel
        rows = [[value / last[3] for value in row] for row in rows]
    if last[0] != 0.0 or last[1] != 0.0 or last[2] != 0.0:
        return factorize_perspective(np.array(rows), shape, spacing, axis=axis,
                                     principal_rule=principal_rule,
                                     perspective_filter=perspective_filter, unit_depth=unit_depth)
    return _factor_parallel(rows, shape, spacing, axis)


def _factor_parallel(rows, shape, spacing, axis) -> ParallelView:
    """The factorization of a parallel view matrix given as four row lists."""
    # Every frame runs this: plain floats on the 3x3 block (a dozen NumPy calls on tiny arrays
    # cost more than the arithmetic), written out without comprehensions or generators, which
    # cost most of what remained (the same operations in the same order as with arrays).
    r0, r1, r2 = rows[:3]
    linear = [r0[:3], r1[:3], r2[:3]]
    inverse = _inverse3(linear)
    if inverse is None:
        raise InputError("view matrix is singular; its 3x3 block must be invertible")

    nz, ny, nx = shape
    counts_xyz = (int(nx), int(ny), int(nz))
    # Direction, in voxel-index space, along which depth grows and u, v stay fixed: the ray.
    direction = [inverse[0][2], inverse[1][2], inverse[2][2]]
    if axis is None:
        m0, m1, m2 = abs(direction[0]), abs(direction[1]), abs(direction[2])
        axis = 0 if m0 >= m1 and m0 >= m2 else (1 if m1 >= m2 else 2)  # the first of equals
    elif axis not in PERMUTATIONS:
        raise InputError(f"axis={axis!r} must be 0 (x), 1 (y) or 2 (z)")
    if direction[axis] == 0.0:
        raise InputError(f"the view runs parallel to the slices of axis {AXIS_NAMES[axis]}")
    perm = PERMUTATIONS[axis]
    column_i, column_j, column_k = perm
    d = (direction[column_i], direction[column_j], direction[column_k])
    ni, nj, nk = counts_xyz[column_i], counts_xyz[column_j], counts_xyz[column_k]

    # cos 90 deg is 6e-17 in floating point: a view along a volume axis would shear by that
    # much and leave its slices fractions of 1e-15, where exactly zero lets the compositing
    # kernel drop a tap of weight zero (ViewFactorization.zero_fractions). A shear under
    # SHEAR_SNAP moves the farthest slice by less than 1e-8 voxel.
    shear_i, shear_j = -d[0] / d[2], -d[1] / d[2]
    shear_i = 0.0 if abs(shear_i) < SHEAR_SNAP else shear_i
    shear_j = 0.0 if abs(shear_j) < SHEAR_SNAP else shear_j
    offset_i = max(0.0, -shear_i * (nk - 1))
    offset_j = max(0.0, -shear_j * (nk - 1))
    # The zero-padded bilinear footprint of a slice reaches one voxel past its last centre.
    width = ni + math.ceil(abs(shear_i) * (nk - 1)) + 1
    height = nj + math.ceil(abs(shear_j) * (nk - 1)) + 1
    if width * height > MAX_INTERMEDIATE_PIXELS:
        raise InputError(f"intermediate image {width}x{height} is too large for this view")

    # Intermediate (x, y) is the ray through voxel (x - offset_i, y - offset_j) of slice k = 0.
    warp = (r0[column_i], r0[column_j],
            r0[3] - r0[column_i] * offset_i - r0[column_j] * offset_j,
            r1[column_i], r1[column_j],
            r1[3] - r1[column_i] * offset_i - r1[column_j] * offset_j)

    # Index-space gradients are world gradients times the spacing; they map to eye space
    # through the inverse transpose of the linear part.
    dz, dy, dx = spacing
    hx, hy, hz = float(dx), float(dy), float(dz)
    (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = inverse
    normal_to_eye = (i00 * hx, i10 * hy, i20 * hz,
                     i01 * hx, i11 * hy, i21 * hz,
                     i02 * hx, i12 * hy, i22 * hz)
    return ParallelView(
        axis, perm, (ni, nj, nk), (float(shear_i), float(shear_j)),
        (float(offset_i), float(offset_j)), 1 if d[2] > 0 else -1, (int(width), int(height)),
        warp, float(math.sqrt(1.0 + shear_i**2 + shear_j**2)), tuple(direction), normal_to_eye,
        rows)


def _inverse3(a) -> list | None:
    """The inverse of a 3x3 matrix given as row lists (adjugate over determinant), or None
    when it is singular or its inverse is not finite."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    c00, c01, c02 = a11 * a22 - a12 * a21, a12 * a20 - a10 * a22, a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0 or not math.isfinite(det):
        return None
    inverse = [[c00 / det, (a02 * a21 - a01 * a22) / det, (a01 * a12 - a02 * a11) / det],
               [c01 / det, (a00 * a22 - a02 * a20) / det, (a02 * a10 - a00 * a12) / det],
               [c02 / det, (a01 * a20 - a00 * a21) / det, (a00 * a11 - a01 * a10) / det]]
    if not all(map(math.isfinite, inverse[0] + inverse[1] + inverse[2])):
        return None
    return inverse


def _box_corners(counts_xyz) -> np.ndarray:
    """The 8 corners (x, y, z) of the box of voxel centres."""
    hi = np.asarray(counts_xyz, np.float64) - 1.0
    return np.array([[x, y, z] for x in (0.0, hi[0]) for y in (0.0, hi[1]) for z in (0.0, hi[2])])


def worst_shear(eye_xyz, counts_xyz, axis) -> float:
    """The largest sideways step per slice, ``max(|p_i - e_i|, |p_j - e_j|) / |p_k - e_k|``, of a
    ray from the eye through the box of voxel centres, slicing along ``axis``; inf when the eye
    lies within the box's extent along that axis (no set of slices is all in front of it).
    The ratio is quasi-convex over the box, so its corners give the maximum."""
    eye = np.asarray(eye_xyz, np.float64)
    n = np.asarray(counts_xyz, np.float64)
    if 0.0 <= eye[axis] <= n[axis] - 1.0:
        return math.inf
    delta = _box_corners(counts_xyz) - eye
    perm = PERMUTATIONS[axis]
    side = np.maximum(np.abs(delta[:, perm[0]]), np.abs(delta[:, perm[1]]))
    return float(np.max(side / np.abs(delta[:, axis])))


def principal_axis(eye_xyz, counts_xyz, rule="central") -> int:
    """The slice axis of a perspective view from ``eye_xyz`` (voxel-index coordinates) onto the
    box of ``counts_xyz`` voxel centres.

    ``"central"``: the axis most parallel to the ray from the eye through the box centre.
    ``"vote"``: the axis most parallel to the most of the eight rays through the corners (VTK's
    and Virvo's rule; ties go to the central ray's axis). Measured over random perspective views
    (tests/test_factor_perspective.py, ``test_central_ray_errs_less_than_the_corner_vote``), the
    central ray picks the axis of the smallest worst shear more often than the vote, and where
    either misses, the vote's worst shear exceeds the best by more; ``"central"`` is the
    default. Either way :func:`factorize_perspective` falls back to the axis of the smallest
    worst shear where the rule's axis exceeds :data:`MAX_SHEAR`.
    """
    eye = np.asarray(eye_xyz, np.float64)
    centre = (np.asarray(counts_xyz, np.float64) - 1.0) / 2.0
    central = int(np.argmax(np.abs(centre - eye)))
    if rule == "central":
        return central
    if rule != "vote":
        raise InputError(f"principal_rule={rule!r} must be one of {PRINCIPAL_AXIS_RULES}")
    votes = np.bincount(np.argmax(np.abs(_box_corners(counts_xyz) - eye), axis=1), minlength=3)
    best = np.flatnonzero(votes == votes.max())
    return central if central in best else int(best[0])


def _serves(eye, counts_xyz, axis) -> bool:
    """Whether slicing along ``axis`` serves a perspective view from ``eye``."""
    if worst_shear(eye, counts_xyz, axis) > MAX_SHEAR:
        return False
    n = counts_xyz[axis]
    near = 0.0 if eye[axis] < 0 else n - 1.0
    far = n - 1.0 - near
    return (near - eye[axis]) / (far - eye[axis]) >= MIN_SLICE_SCALE


def smallest_distance(eye_xyz, counts_xyz, spacing_xyz, forward=None) -> float:
    """The smallest distance (mm, from the volume's centre, along the eye's own direction) at
    which some axis serves a perspective view (:data:`MAX_SHEAR`, :data:`MIN_SLICE_SCALE`) and,
    given the view's ``forward`` direction (the q row's ``(x, y, z)`` part), the whole box lies
    in front of the eye."""
    eye = np.asarray(eye_xyz, np.float64)
    centre = (np.asarray(counts_xyz, np.float64) - 1.0) / 2.0
    spacing = np.asarray(spacing_xyz, np.float64)
    direction = eye - centre
    length = float(np.linalg.norm(direction * spacing))
    if length == 0.0:
        direction, length = np.array([0.0, 0.0, -1.0]) / spacing[2], 1.0
    unit = direction / length  # one mm along the eye's direction, in index units

    corners = _box_corners(counts_xyz)

    def ok(t):
        eye_t = centre + t * unit
        if forward is not None and not np.all((corners - eye_t) @ forward > 0):
            return False
        return any(_serves(eye_t, counts_xyz, a) for a in range(3))

    hi = max(length, float(np.linalg.norm((np.asarray(counts_xyz) - 1.0) * spacing)))
    while not ok(hi):
        hi *= 2.0
    # Not monotone near the volume (another axis may serve for a while): the answer is the
    # distance beyond which every distance works, so scan down from one that works to the
    # first that fails, then bisect between them.
    grid = hi * np.geomspace(1.0, 1e-3, 400)
    lo = 0.0
    for t in grid[1:]:
        if not ok(t):
            lo = float(t)
            break
        hi = float(t)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def minify_threshold(perspective_filter) -> float:
    """The :attr:`ViewFactorization.minify_below` of a :data:`PERSPECTIVE_FILTERS` choice."""
    if not isinstance(perspective_filter, str) or perspective_filter not in PERSPECTIVE_FILTERS:
        raise InputError(f"perspective_filter={perspective_filter!r} must be one of "
                         f"{', '.join(repr(f) for f in PERSPECTIVE_FILTERS)}")
    return PERSPECTIVE_FILTERS[perspective_filter]


def validate_unit_depth(unit_depth, name="unit_depth") -> float:
    """``unit_depth`` (:data:`UNIT_SLICE_DEPTH`) as a float in [0, 1], or InputError naming
    the input ``name``."""
    if isinstance(unit_depth, bool) or not isinstance(unit_depth, (int, float, np.integer,
                                                                   np.floating)) \
            or not 0.0 <= unit_depth <= 1.0:
        raise InputError(f"{name}={unit_depth!r} must be a number in [0, 1] (0: the slice "
                         f"nearest the eye keeps scale 1, 1: the farthest; default "
                         f"{UNIT_SLICE_DEPTH:g})")
    return float(unit_depth)


def factorize_perspective(matrix, shape, spacing=(1.0, 1.0, 1.0), axis=None,
                          principal_rule="central", perspective_filter="auto",
                          unit_depth=UNIT_SLICE_DEPTH) -> ViewFactorization:
    """Factor a perspective view matrix (last row not ``(0, 0, 0, 1)``); see the module notes.

    The eye ``E`` (rows u, v, q of ``M (E, 1)`` vanish) moves into permuted coordinates
    ``e = (e_i, e_j, e_k)``. The plane ``k_unit``, ``unit_depth`` of the way from the slice
    nearest the eye (``k_near``) to the farthest, maps 1:1 into the intermediate image; slice
    ``k`` is scaled toward the eye's foot by ``s_k = (k_unit - e_k) / (k - e_k)``: the point
    ``(i, j, k)`` lands where the ray from the eye through it crosses the plane ``k = k_unit``,
    shifted by ``offset`` so that nothing is negative. The warp is ``M``'s rows u, v, q on that
    plane: a homography. ``perspective_filter`` picks the slices' resampling filter
    (:data:`PERSPECTIVE_FILTERS`).

    Raises InputError when the eye is inside the volume or so close that no slice axis keeps
    every ray within :data:`MAX_SHEAR` and the farthest slice's scale at or above
    :data:`MIN_SLICE_SCALE` times the nearest's; the message gives the smallest distance that
    works.
    """
    minify_below = minify_threshold(perspective_filter)
    unit_depth = validate_unit_depth(unit_depth)
    m = np.asarray(matrix, dtype=np.float64)
    counts_xyz = tuple(int(n) for n in shape[::-1])
    spacing_xyz = np.asarray(spacing, dtype=np.float64)[::-1]
    eye = eye_position(m)
    if not np.all(np.isfinite(eye)):
        raise InputError("perspective view matrix puts the eye at infinity; use a parallel "
                         "view (last row 0, 0, 0, 1) instead")
    corners = _box_corners(counts_xyz)
    q = np.c_[corners, np.ones(8)] @ m[3]
    centre = (np.asarray(counts_xyz, np.float64) - 1.0) / 2.0
    if np.all(q < 0):
        raise InputError("the volume is behind the eye (q < 0 at every corner of its box): a "
                         "perspective matrix has q > 0 in front of the eye; turn the camera "
                         "around (look_at the volume) or negate the matrix if q is meant the "
                         "other way")
    distance_mm = float(np.linalg.norm((eye - centre) * spacing_xyz))
    candidates = [a for a in range(3) if _serves(eye, counts_xyz, a)]
    if not np.all(q > 0) or not candidates:
        need = smallest_distance(eye, counts_xyz, spacing_xyz, forward=m[3, :3])
        where = "inside" if np.all((eye >= 0) & (eye <= np.asarray(counts_xyz) - 1.0)) else \
            "too close to"
        raise InputError(
            f"the eye is {where} the volume ({distance_mm:.4g} mm from its centre): no slice axis "
            f"keeps every ray within a shear of {MAX_SHEAR:g} and the farthest slice at or above "
            f"{MIN_SLICE_SCALE:g} of the nearest's scale; move the eye to at least {need:.4g} mm from the centre "
            "(Camera.orbit(..., fov=) with a smaller zoom or a narrower fov, or a larger "
            "distance) or use a parallel view")
    if axis is None:
        axis = principal_axis(eye, counts_xyz, principal_rule)
        if axis not in candidates:
            axis = min(candidates, key=lambda a: worst_shear(eye, counts_xyz, a))
    elif axis not in PERMUTATIONS:
        raise InputError(f"axis={axis!r} must be 0 (x), 1 (y) or 2 (z)")
    elif axis not in candidates:
        raise InputError(f"axis {AXIS_NAMES[axis]} does not serve this perspective view")
    perm = PERMUTATIONS[axis]
    e = eye[list(perm)]
    ni, nj, nk = (counts_xyz[a] for a in perm)
    k_near = 0 if e[2] < 0 else nk - 1
    k_far = nk - 1 - k_near
    k_unit = k_near + float(unit_depth) * (k_far - k_near)
    s_near = (k_unit - e[2]) / (k_near - e[2])
    s_far = (k_unit - e[2]) / (k_far - e[2])
    # x = e_i + s (i - e_i) is bilinear in (s, i): its extremes lie at the corners.
    lo, hi = [], []
    for c, n in ((0, ni), (1, nj)):
        xs = [e[c] + s * (i - e[c]) for s in (s_near, s_far) for i in (0.0, n - 1.0)]
        lo.append(min(xs))
        hi.append(max(xs))
    # The zero-padded field of a slice reaches one voxel, s pixels, past its outermost centres:
    # a pixel beyond them, and `margin` more on each side where a slice is enlarged (by more
    # than 1e-3: below, the one pixel left out would weigh the outermost voxels < 1e-3, and a
    # near-parallel view keeps the parallel view's image size).
    margin = max(0, math.ceil(s_near - 1.001))
    offset_i, offset_j = margin - lo[0], margin - lo[1]
    width = math.ceil(hi[0] - lo[0]) + 2 + 2 * margin
    height = math.ceil(hi[1] - lo[1]) + 2 + 2 * margin
    if width * height > MAX_INTERMEDIATE_PIXELS:
        raise InputError(f"intermediate image {width}x{height} is too large for this view")

    # Intermediate (x, y) is the point (x - offset_i, y - offset_j) of the plane k = k_unit.
    rows = m[[0, 1, 3]]
    columns = rows[:, list(perm)]
    h = np.empty((3, 3))
    h[:, 0] = columns[:, 0]
    h[:, 1] = columns[:, 1]
    h[:, 2] = rows[:, 3] + columns[:, 2] * k_unit - columns[:, 0] * offset_i - columns[:, 1] * offset_j
    h /= np.abs(h).max()  # only ratios matter; keep the numbers near 1 for float32

    # The central ray: its shear and path length (informative), and the shading frame, which
    # a per-frame shade table can only take from one direction: the image's at the volume's
    # centre (the derivative of (u/q, v/q) there, with depth along the central ray).
    ray = centre - eye
    d = ray[list(perm)]
    shear_i, shear_j = -d[0] / d[2], -d[1] / d[2]
    p = np.append(centre, 1.0)
    uvq = m[[0, 1, 3]] @ p
    jac_uv = (m[:2, :3] * uvq[2] - np.outer(uvq[:2], m[3, :3])) / uvq[2] ** 2
    jac_world = jac_uv / spacing_xyz
    ray_world = ray * spacing_xyz
    ray_world /= np.linalg.norm(ray_world)
    scale = float(np.mean(np.linalg.norm(jac_world, axis=1)))
    linear_world = np.vstack([jac_world, scale * ray_world])
    try:
        normal_to_eye = np.linalg.inv(linear_world).T
    except np.linalg.LinAlgError:
        raise InputError("perspective view matrix is singular at the volume's centre") from None
    return ViewFactorization(
        axis=axis,
        permutation=perm,
        counts=(ni, nj, nk),
        shear=(float(shear_i), float(shear_j)),
        offset=(float(offset_i), float(offset_j)),
        k_step=1 if k_near == 0 else -1,
        intermediate_size=(int(width), int(height)),
        warp=None,
        path_length=float(math.sqrt(1.0 + shear_i**2 + shear_j**2)),
        view_direction=ray / np.linalg.norm(ray),
        normal_to_eye=normal_to_eye,
        matrix=m,
        perspective=True,
        eye=e,
        eye_foot=(float(e[0] + offset_i), float(e[1] + offset_j)),
        unit_distance=float(abs(k_unit - e[2])),
        projective_warp=h,
        minify_below=minify_below,
        k_unit=float(k_unit),
    )
