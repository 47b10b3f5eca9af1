"""The shear-warp factorization of a parallel view: ``M_view = M_warp2d . S . P``.

``P`` permutes the object axes so that the principal axis -- the one most parallel to the
viewing direction -- becomes the slice axis ``k``; ``S`` translates slice ``k`` by
``(k * shear_i + offset_i, k * shear_j + offset_j)`` so that every viewing ray runs along ``k``;
``M_warp2d`` maps the resulting intermediate image to the final image. Everything here is a few
dozen floating-point operations per frame on the host; the kernels consume the per-slice tables.

Permuted coordinates follow VolPack's cyclic choice: for principal axis z the slice scanlines
run along x and the rows along y; for x, along y and z; for y, along z and x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError
# The axis permutations belong to the volume's axes (the encoding needs them too, and must not
# depend on this per-frame stage); they are re-exported here, where the factorization uses them.
from .volume import AXIS_NAMES, PERMUTATIONS, permuted_order

__all__ = ["ViewFactorization", "factorize_view", "permuted_order", "PERMUTATIONS", "AXIS_NAMES"]

#: Largest intermediate image accepted, in pixels; only absurd zooms get there.
MAX_INTERMEDIATE_PIXELS = 1 << 26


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

    @property
    def k_first(self) -> int:
        return 0 if self.k_step > 0 else self.counts[2] - 1

    @property
    def slice_order(self) -> np.ndarray:
        """Slice indices k, front to back."""
        nk = self.counts[2]
        return np.arange(nk) if self.k_step > 0 else np.arange(nk - 1, -1, -1)

    def slice_translation(self, k) -> tuple[np.ndarray, np.ndarray]:
        """Intermediate-image position ``(t_i, t_j)`` of voxel (0, 0) of slice(s) ``k``."""
        k = np.asarray(k, dtype=np.float64)
        return k * self.shear[0] + self.offset[0], k * self.shear[1] + self.offset[1]

    def slice_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-slice integer shifts and bilinear weights, in compositing (front-to-back) order.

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
        return np.stack([i + ti, j + tj, k], axis=-1)

    def intermediate_to_image(self, xy) -> np.ndarray:
        """Final image ``(u, v)`` of intermediate points ``(..., 2)``."""
        xy = np.asarray(xy, dtype=np.float64)
        return xy @ self.warp[:, :2].T + self.warp[:, 2]


def factorize_view(matrix, shape, spacing=(1.0, 1.0, 1.0), axis=None) -> ViewFactorization:
    """Factor a parallel view matrix for a volume of ``shape`` ``(nz, ny, nx)``.

    Parameters
    ----------
    matrix : array_like, shape (4, 4)
        Voxel-index-to-image matrix (see :mod:`shearwarp_cl.camera`), last row ``(0, 0, 0, 1)``.
    shape : tuple of int
        Volume shape ``(nz, ny, nx)``.
    spacing : tuple of float
        Voxel spacing ``(dz, dy, dx)`` in mm; only the shading frame depends on it, since the
        matrix already carries the voxels' proportions.
    axis : int, optional
        Slice along this object axis instead of the principal one (for a volume resampled
        per axis, whose own principal axis must not change under the resampling).
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise InputError("view matrix must be a finite 4x4 array")
    if not (np.all(m[3, :3] == 0.0) and m[3, 3] == 1.0):
        raise InputError(f"view matrix last row {m[3].tolist()} is not (0, 0, 0, 1): not a parallel view")
    linear, translation = m[:3, :3], m[:3, 3]
    try:
        inverse = np.linalg.inv(linear)
    except np.linalg.LinAlgError:
        raise InputError("view matrix is singular; its 3x3 block must be invertible") from None

    counts_xyz = tuple(int(n) for n in shape[::-1])
    # Direction, in voxel-index space, along which depth grows and u, v stay fixed: the ray.
    direction = inverse[:, 2]
    if axis is None:
        axis = int(np.argmax(np.abs(direction)))
    elif axis not in PERMUTATIONS:
        raise InputError(f"axis={axis!r} must be 0 (x), 1 (y) or 2 (z)")
    if direction[axis] == 0.0:
        raise InputError(f"the view runs parallel to the slices of axis {AXIS_NAMES[axis]}")
    perm = PERMUTATIONS[axis]
    d = direction[list(perm)]
    ni, nj, nk = (counts_xyz[a] for a in perm)

    shear_i, shear_j = -d[0] / d[2], -d[1] / d[2]
    offset_i = max(0.0, -shear_i * (nk - 1))
    offset_j = max(0.0, -shear_j * (nk - 1))
    # The zero-padded bilinear footprint of a slice reaches one voxel past its last centre.
    width = ni + math.ceil(abs(shear_i) * (nk - 1)) + 1
    height = nj + math.ceil(abs(shear_j) * (nk - 1)) + 1
    if width * height > MAX_INTERMEDIATE_PIXELS:
        raise InputError(f"intermediate image {width}x{height} is too large for this view")

    # Intermediate (x, y) is the ray through voxel (x - offset_i, y - offset_j) of slice k = 0.
    columns = linear[:, list(perm)]
    warp = np.empty((2, 3))
    warp[:, 0] = columns[:2, 0]
    warp[:, 1] = columns[:2, 1]
    warp[:, 2] = translation[:2] - columns[:2, 0] * offset_i - columns[:2, 1] * offset_j

    # Index-space gradients are world gradients times the spacing; they map to eye space
    # through the inverse transpose of the linear part.
    normal_to_eye = inverse.T @ np.diag(np.asarray(spacing, dtype=np.float64)[::-1])
    return ViewFactorization(
        axis=axis,
        permutation=perm,
        counts=(ni, nj, nk),
        shear=(float(shear_i), float(shear_j)),
        offset=(float(offset_i), float(offset_j)),
        k_step=1 if d[2] > 0 else -1,
        intermediate_size=(int(width), int(height)),
        warp=warp,
        path_length=float(math.sqrt(1.0 + shear_i**2 + shear_j**2)),
        view_direction=direction / np.linalg.norm(direction),
        normal_to_eye=normal_to_eye,
        matrix=m,
    )
