"""Cameras: where the viewer is, as one 4x4 matrix from voxel indices to image pixels.

The contract every other stage relies on: ``M`` maps homogeneous voxel-index coordinates
``(x, y, z, 1)`` -- x being the fastest array axis, ``data[z, y, x]`` -- to image coordinates
``(u, v, w, q)``: pixel column ``u/q``, row ``v/q`` (row 0 at the top, pixel centres at integers)
and depth ``w/q``, growing away from the viewer. The projection is parallel when the last row is
``(0, 0, 0, 1)``.

Eye space, used for lights, is the same frame without the pixel offset: x to the right, y down,
z away from the viewer.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError

__all__ = ["Camera", "MAX_IMAGE_SIDE", "ZOOM_RANGE", "MATRIX_SCALE_RANGE", "validate_size"]

#: Largest image side accepted; larger sizes are almost always a unit mistake and would
#: allocate gigabytes before anything fails.
MAX_IMAGE_SIDE = 16384

#: Zooms accepted by :meth:`Camera.orbit`: from a millionth of the fitting size (the whole
#: volume far inside one pixel) to a million times it (a voxel millions of pixels wide).
ZOOM_RANGE = (1e-6, 1e6)
#: Pixels per voxel-index unit a matrix may scale by (its largest entry of the 3x3 block):
#: beyond, the float32 kernels' coordinates overflow or lose every digit.
MATRIX_SCALE_RANGE = (1e-12, 1e12)


def validate_size(size) -> tuple[int, int]:
    """Check an image size ``(W, H)`` in pixels and return it as two ints."""
    try:
        width, height = (int(s) for s in size)
        exact = all(float(s) == int(s) for s in size)
    except (TypeError, ValueError):
        raise InputError(f"image size {size!r} must be two integers (W, H)") from None
    if not exact:
        raise InputError(f"image size {tuple(size)!r} must be whole pixels")
    if width < 1 or height < 1:
        raise InputError(f"image size {width}x{height} is empty; give W and H of at least 1 pixel")
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
        raise InputError(
            f"image size {width}x{height} is larger than {MAX_IMAGE_SIDE} pixels a side; "
            "render tiles or a smaller size"
        )
    return width, height


def _finite(name, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}={value!r} must be a number") from None
    if not math.isfinite(value):
        raise InputError(f"{name}={value!r} must be finite")
    return value


def _rotation(azimuth: float, elevation: float, roll: float) -> np.ndarray:
    """World-to-eye rotation: azimuth about the vertical (y), then elevation about x, then roll."""
    a, e, r = np.radians([azimuth, elevation, roll])
    ry = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(e), -np.sin(e)], [0.0, np.sin(e), np.cos(e)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0.0], [np.sin(r), np.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return rz @ rx @ ry


class Camera:
    """A parallel-projection camera.

    Build one with :meth:`orbit` (angles around the volume, resolved against the volume's shape,
    spacing and the image size at render time) or :meth:`from_matrix` (an explicit 4x4 matrix
    in the module's contract).
    """

    def __init__(self, *, orbit=None, matrix=None):
        self._orbit = orbit
        self._matrix = matrix

    @classmethod
    def orbit(cls, azimuth=0.0, elevation=0.0, roll=0.0, zoom=1.0) -> "Camera":
        """A camera circling the volume's centre.

        Parameters
        ----------
        azimuth, elevation, roll : float
            Degrees. At ``(0, 0, 0)`` the view looks along +z with +x to the right and +y down,
            like ``imshow(data.max(axis=0))``. Azimuth turns the volume about the image's
            vertical axis, elevation about its horizontal axis, roll about the viewing axis.
        zoom : float
            1 fits the volume's bounding-box diagonal (in mm) to the image's shorter side;
            2 doubles the magnification.
        """
        azimuth = _finite("azimuth", azimuth)
        elevation = _finite("elevation", elevation)
        roll = _finite("roll", roll)
        zoom = _finite("zoom", zoom)
        if zoom <= 0:
            raise InputError(f"zoom={zoom} must be positive (1 fits the volume to the image)")
        if not ZOOM_RANGE[0] <= zoom <= ZOOM_RANGE[1]:
            raise InputError(f"zoom={zoom:g} is outside {ZOOM_RANGE[0]:g} to {ZOOM_RANGE[1]:g} "
                             "(1 fits the volume to the image); beyond, the image holds only "
                             "one voxel's inside or the whole volume inside one pixel")
        return cls(orbit=(azimuth, elevation, roll, zoom))

    @classmethod
    def from_matrix(cls, matrix) -> "Camera":
        """A camera from an explicit 4x4 voxel-index-to-image matrix (see the module contract)."""
        try:
            given = np.asarray(matrix)
        except (TypeError, ValueError):
            raise InputError("camera matrix must be a 4x4 array of numbers") from None
        if given.dtype.kind == "c":
            raise InputError("camera matrix has complex entries; it must be a real 4x4 array "
                             "(take .real if the imaginary parts are zero)")
        if given.dtype.kind not in "biuf":
            raise InputError(f"camera matrix must be a 4x4 array of numbers, not {given.dtype}")
        m = given.astype(np.float64)
        if m.shape != (4, 4):
            raise InputError(f"camera matrix has shape {m.shape}; it must be 4x4")
        if not np.all(np.isfinite(m)):
            raise InputError("camera matrix contains NaN or Inf")
        last = m[3]
        if not np.any(last):
            raise InputError("camera matrix last row is all zeros, so it maps every point to "
                             "infinity; a parallel view has last row 0, 0, 0, 1")
        if not (np.all(last[:3] == 0.0) and last[3] != 0.0):
            raise InputError(
                f"camera matrix last row {last.tolist()} describes a perspective projection; "
                "only parallel projection (last row 0, 0, 0, 1) is supported"
            )
        m = m / last[3]
        linear = m[:3, :3]
        scale = np.abs(linear).max()
        if scale != 0.0 and not MATRIX_SCALE_RANGE[0] <= scale <= MATRIX_SCALE_RANGE[1]:
            raise InputError(
                f"camera matrix scales by up to {scale:g} pixels per voxel, outside "
                f"{MATRIX_SCALE_RANGE[0]:g} to {MATRIX_SCALE_RANGE[1]:g}: beyond, the float32 "
                "kernels' coordinates overflow or lose every digit; scale it into that range")
        if scale == 0.0 or abs(np.linalg.det(linear / scale)) < 1e-12:
            raise InputError(
                "camera matrix is singular: its upper-left 3x3 block must map the three voxel "
                "axes to independent image directions (u, v and depth)"
            )
        return cls(matrix=m)

    def matrix(self, shape, spacing, size) -> np.ndarray:
        """The 4x4 voxel-index-to-image matrix for a volume ``shape`` ``(nz, ny, nx)``,
        ``spacing`` ``(dz, dy, dx)`` in mm and an image ``size`` ``(W, H)``."""
        if self._matrix is not None:
            return self._matrix.copy()
        width, height = validate_size(size)
        azimuth, elevation, roll = self._orbit[:3]
        zoom = self._orbit[3]
        spacing_xyz = np.array(spacing[::-1], dtype=np.float64)
        counts_xyz = np.array(shape[::-1], dtype=np.float64)
        diagonal = float(np.linalg.norm(counts_xyz * spacing_xyz))
        # Depth is scaled like u and v so that eye space is isotropic: lights and normals then
        # keep their angles through the matrix.
        scale = zoom * min(width, height) / diagonal
        centre = (counts_xyz - 1.0) / 2.0
        linear = scale * _rotation(azimuth, elevation, roll) @ np.diag(spacing_xyz)
        m = np.eye(4)
        m[:3, :3] = linear
        m[:3, 3] = np.array([(width - 1) / 2.0, (height - 1) / 2.0, 0.0]) - linear @ centre
        return m

    def __repr__(self) -> str:
        if self._orbit is not None:
            a, e, r, z = self._orbit
            return f"Camera.orbit(azimuth={a}, elevation={e}, roll={r}, zoom={z})"
        return f"Camera.from_matrix({self._matrix.tolist()})"
