"""Cameras: where the viewer is, as one 4x4 matrix from voxel indices to image pixels.

The contract every other stage relies on: ``M`` maps homogeneous voxel-index coordinates
``(x, y, z, 1)`` -- x being the fastest array axis, ``data[z, y, x]`` -- to image coordinates
``(u, v, w, q)``: pixel column ``u/q``, row ``v/q`` (row 0 at the top, pixel centres at integers)
and depth ``w/q``, growing away from the viewer, with ``q > 0`` for every point in front of the
eye. The projection is parallel when the last row is ``(0, 0, 0, 1)`` and perspective otherwise;
a perspective view's eye (centre of projection) is the point where rows u, v and q all vanish
(:func:`eye_position`).

World space, in which :meth:`Camera.look_at` takes its points, is the volume in millimetres with
its centre at the origin and the array axes kept: world ``(x, y, z) = spacing * (index - centre)``.
:meth:`Camera.orbit` turns the camera about that origin.

Eye space, used for lights, is the same frame without the pixel offset: x to the right, y down,
z away from the viewer.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError

__all__ = ["Camera", "MAX_IMAGE_SIDE", "ZOOM_RANGE", "MATRIX_SCALE_RANGE", "FOV_RANGE",
           "MAX_EYE_DISTANCE", "validate_size", "is_perspective", "eye_position"]

#: Largest image side accepted; larger sizes are almost always a unit mistake and would
#: allocate gigabytes before anything fails.
MAX_IMAGE_SIDE = 16384

#: Zooms accepted by :meth:`Camera.orbit`: from a millionth of the fitting size (the whole
#: volume far inside one pixel) to a million times it (a voxel millions of pixels wide).
ZOOM_RANGE = (1e-6, 1e6)
#: Pixels per voxel-index unit a matrix may scale by (its largest entry of the 3x3 block):
#: beyond, the float32 kernels' coordinates overflow or lose every digit.
MATRIX_SCALE_RANGE = (1e-12, 1e12)
#: Vertical fields of view accepted, in degrees, besides 0 (parallel): from 1e-6 (closer to
#: parallel than float32 can tell) up to, not including, 180 (a focal length of zero).
FOV_RANGE = (1e-6, 180.0)
#: Farthest eye accepted, in bounding radii of the volume from its centre: farther, the volume
#: is far inside one pixel even at the largest zoom and the finest field of view, and the
#: projective matrix's entries underflow float64.
MAX_EYE_DISTANCE = 1e30
#: A perspective matrix whose rows u, v and q have a 3x3 block this close to singular
#: (|det| over the product of its row lengths) has no single eye point.
_SINGULAR_RATIO = 1e-12


def validate_size(size) -> tuple[int, int]:
    """Check an image size ``(W, H)`` in pixels and return it as two ints."""
    try:  # two names, not a generator: this runs twice a frame
        w, h = size
        width, height = int(w), int(h)
        exact = float(w) == width and float(h) == height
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


def _fov(fov) -> float:
    fov = _finite("fov", fov)
    if fov != 0.0 and not FOV_RANGE[0] <= fov < FOV_RANGE[1]:
        raise InputError(f"fov={fov:g} must be 0 (parallel) or a vertical field of view from "
                         f"{FOV_RANGE[0]:g} up to (not including) {FOV_RANGE[1]:g} degrees")
    return fov


def _point(name, value) -> np.ndarray:
    try:
        point = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}={value!r} must be three numbers (x, y, z) in mm") from None
    if point.shape != (3,):
        raise InputError(f"{name}={value!r} must be three numbers (x, y, z) in mm")
    if not np.all(np.isfinite(point)):
        raise InputError(f"{name}={value!r} must be finite")
    return point


def _rotation_rows(azimuth: float, elevation: float, roll: float) -> list:
    """World-to-eye rotation as three row lists: azimuth about the vertical (y), then
    elevation about x, then roll (``Rz @ Rx @ Ry``, multiplied out). Plain floats: this runs
    every frame, and a handful of NumPy calls on 3x3 arrays cost more than the arithmetic."""
    a, e, r = math.radians(azimuth), math.radians(elevation), math.radians(roll)
    ca, sa, ce, se, cr, sr = math.cos(a), math.sin(a), math.cos(e), math.sin(e), math.cos(r), math.sin(r)
    # Rx @ Ry, then Rz: written out (the same products and differences as the 3x3 product)
    m1x, m1y, m1z = se * sa, ce, -se * ca
    return [[cr * ca - sr * m1x, cr * 0.0 - sr * m1y, cr * sa - sr * m1z],
            [sr * ca + cr * m1x, sr * 0.0 + cr * m1y, sr * sa + cr * m1z],
            [-ce * sa, se, ce * ca]]


def _rotation(azimuth: float, elevation: float, roll: float) -> np.ndarray:
    """World-to-eye rotation: azimuth about the vertical (y), then elevation about x, then roll."""
    return np.array(_rotation_rows(azimuth, elevation, roll))


def is_perspective(matrix) -> bool:
    """Whether a 4x4 view matrix projects in perspective (its last row is not ``(0, 0, 0, c)``)."""
    m = np.asarray(matrix, dtype=np.float64)
    return bool(np.any(m[3, :3] != 0.0))


def eye_position(matrix) -> np.ndarray:
    """The eye (centre of projection) of a perspective view matrix, in voxel-index ``(x, y, z)``.

    It is the point ``E`` at which rows u, v and q of ``matrix`` all vanish: every pixel's ray
    starts there. A parallel matrix has no eye (it is at infinity): :class:`InputError`.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise InputError("view matrix must be a finite 4x4 array")
    if not is_perspective(m):
        raise InputError("a parallel view matrix (last row 0, 0, 0, c) has no eye point: its "
                         "rays are parallel; use the depth direction instead")
    rows = m[[0, 1, 3]]
    try:
        return np.linalg.solve(rows[:, :3], -rows[:, 3])
    except np.linalg.LinAlgError:
        raise InputError("view matrix rows u, v and q have no common zero: no single eye point") from None


def _perspective_matrix(rotation, eye_world, focal, size, shape, spacing, depth) -> np.ndarray:
    """The perspective voxel-index-to-image matrix of an eye at ``eye_world`` (mm).

    ``rotation`` maps world directions to eye space (rows: right, down, forward), ``focal`` is
    the focal length in pixels, ``depth`` the distance (mm) along the view axis at which the
    matrix is scaled to ``q = 1``: there ``w/q = 0`` and one mm of depth is as many pixels as one
    mm across, so that, as the field of view shrinks, the matrix tends to the parallel one.
    """
    width, height = size
    spacing_xyz = np.array(spacing[::-1], dtype=np.float64)
    centre = (np.array(shape[::-1], dtype=np.float64) - 1.0) / 2.0
    # Eye coordinates of a voxel index x: rotation @ (spacing * (x - centre) - eye_world).
    linear = rotation @ np.diag(spacing_xyz)
    eye = np.eye(4)
    eye[:3, :3] = linear
    eye[:3, 3] = -linear @ centre - rotation @ eye_world
    # u = f x_e + cx z_e, v = f y_e + cy z_e, q = z_e: pixel (u/q, v/q); w/q = f (1 - depth/z_e)
    # grows with z_e and is 0 at z_e = depth.
    project = np.array([[focal, 0.0, (width - 1) / 2.0, 0.0],
                        [0.0, focal, (height - 1) / 2.0, 0.0],
                        [0.0, 0.0, focal, -focal * depth],
                        [0.0, 0.0, 1.0, 0.0]])
    return (project @ eye) / depth


def _parallel_matrix(rotation, target_world, scale, size, shape, spacing) -> np.ndarray:
    width, height = size
    spacing_xyz = np.array(spacing[::-1], dtype=np.float64)
    centre = (np.array(shape[::-1], dtype=np.float64) - 1.0) / 2.0
    linear = scale * rotation @ np.diag(spacing_xyz)
    m = np.eye(4)
    m[:3, :3] = linear
    m[:3, 3] = (np.array([(width - 1) / 2.0, (height - 1) / 2.0, 0.0]) - linear @ centre
                - scale * rotation @ target_world)
    return m


def _bounding_radius(shape, spacing) -> float:
    """Half the volume's bounding-box diagonal in mm (the box spans ``shape * spacing``)."""
    return 0.5 * float(np.linalg.norm(np.array(shape[::-1], dtype=np.float64)
                                      * np.array(spacing[::-1], dtype=np.float64)))


def _check_eye_distance(distance, radius):
    if distance > MAX_EYE_DISTANCE * radius:
        raise InputError(
            f"the eye is {distance:g} mm from the volume centre, over {MAX_EYE_DISTANCE:g} times "
            f"the volume's bounding radius ({radius:g} mm): the volume is far inside one pixel "
            "and the projection loses every digit; bring the eye (distance) closer")


class Camera:
    """A parallel or perspective camera.

    Build one with :meth:`orbit` (angles around the volume, resolved against the volume's shape,
    spacing and the image size at render time), :meth:`look_at` (an eye and a target in world
    millimetres) or :meth:`from_matrix` (an explicit 4x4 matrix in the module's contract).
    """

    def __init__(self, *, orbit=None, lens=(0.0, None), look=None, matrix=None):
        self._orbit = orbit          # (azimuth, elevation, roll, zoom) for an orbit camera
        self._lens = lens            # (fov, distance) for an orbit camera; fov 0 = parallel
        self._look = look            # (eye, target, up, fov) for a look-at camera
        self._matrix = matrix

    @classmethod
    def orbit(cls, azimuth=0.0, elevation=0.0, roll=0.0, zoom=1.0, fov=0.0, distance=None) -> "Camera":
        """A camera circling the volume's centre.

        Parameters
        ----------
        azimuth, elevation, roll : float
            Degrees. At ``(0, 0, 0)`` the view looks along +z with +x to the right and +y down,
            like ``imshow(data.max(axis=0))``. Azimuth turns the volume about the image's
            vertical axis, elevation about its horizontal axis, roll about the viewing axis.
        zoom : float
            1 fits the volume's bounding-box diagonal (in mm) to the image's shorter side;
            2 doubles the magnification. In perspective, zoom is a zoom lens: the eye stays
            where it is and the focal length grows, so the vertical field of view narrows to
            ``2 atan(tan(fov / 2) / zoom)`` and the perspective itself does not change.
        fov : float
            0 (default) projects in parallel. Otherwise the vertical field of view in degrees
            at zoom 1, in :data:`FOV_RANGE` (``1e-6 <= fov < 180``). The eye is then on the
            orbit at the distance where the volume's bounding sphere (radius half the
            bounding-box diagonal in mm) just fits the image's shorter side at zoom 1.
        distance : float, optional
            With ``fov > 0``: the eye's distance from the volume centre in mm instead of the
            fitting one (the lens stays as ``fov`` and ``zoom`` set it). A distance inside the
            volume is passed on as given; the renderer refuses what it cannot render.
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
        fov = _fov(fov)
        if distance is not None:
            distance = _finite("distance", distance)
            if fov == 0.0:
                raise InputError(f"distance={distance:g} needs a perspective view (fov > 0): a "
                                 "parallel view has no eye distance; give fov or drop distance")
            if distance <= 0.0:
                raise InputError(f"distance={distance:g} must be positive: the eye's distance "
                                 "from the volume centre in mm")
        return cls(orbit=(azimuth, elevation, roll, zoom), lens=(fov, distance))

    @classmethod
    def look_at(cls, eye, target=(0.0, 0.0, 0.0), up=(0.0, -1.0, 0.0), fov=30.0) -> "Camera":
        """A camera at ``eye`` looking at ``target``, both in world millimetres.

        World space is the volume in mm with its centre at the origin and the array axes kept
        (x fastest; see the module docstring), so ``look_at((0, 0, -d), (0, 0, 0), (0, -1, 0),
        fov)`` is ``orbit(0, 0, fov=fov, distance=d)``'s eye and the image's up is ``-y``.

        Parameters
        ----------
        eye, target : three floats
            Centre of projection and the point that lands at the image centre, in mm.
        up : three floats
            World direction that points up in the image; it must not be parallel to
            ``target - eye``.
        fov : float
            Vertical field of view in degrees, ``1e-6 <= fov < 180``; or 0: a parallel view
            along ``target - eye``, centred on ``target``, at orbit zoom 1's scale (the
            bounding-box diagonal fits the image's shorter side).
        """
        eye, target, up = _point("eye", eye), _point("target", target), _point("up", up)
        fov = _fov(fov)
        forward = target - eye
        length = math.hypot(*forward)
        if length == 0.0 or length <= 1e-12 * max(np.abs(eye).max(), np.abs(target).max()):
            raise InputError(f"eye={eye.tolist()} and target={target.tolist()} are the same point; "
                             "the view direction is target - eye")
        forward = forward / length
        up_length = math.hypot(*up)
        if up_length == 0.0:
            raise InputError("up=(0, 0, 0) has no direction; give the world direction that "
                             "points up in the image, e.g. (0, -1, 0)")
        down = -(up - (up @ forward) * forward)
        if math.hypot(*down) <= 1e-9 * up_length:
            raise InputError(f"up={up.tolist()} is parallel to the view direction target - eye "
                             f"{(target - eye).tolist()}; give an up that is not")
        return cls(look=(eye, target, up, fov))

    @classmethod
    def from_matrix(cls, matrix) -> "Camera":
        """A camera from an explicit 4x4 voxel-index-to-image matrix (see the module contract).

        A parallel matrix (last row ``0, 0, 0, c``) is divided by ``c``. A perspective one is
        divided by its largest entry's magnitude (the image ``u/q``, ``v/q``, ``w/q`` does not
        change), so that the float32 kernels see entries of at most 1 whatever its scale; it
        must have one eye point, and depth ``w/q`` must grow away from it.
        """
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
        if np.any(last[:3] != 0.0):
            return cls(matrix=_checked_perspective(m))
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

    @property
    def is_perspective(self) -> bool:
        """Whether this camera projects in perspective (its matrices' last row is not 0, 0, 0, 1)."""
        if self._matrix is not None:
            return is_perspective(self._matrix)
        if self._look is not None:
            return self._look[3] > 0.0
        return self._lens[0] > 0.0

    def matrix(self, shape, spacing, size) -> np.ndarray:
        """The 4x4 voxel-index-to-image matrix for a volume ``shape`` ``(nz, ny, nx)``,
        ``spacing`` ``(dz, dy, dx)`` in mm and an image ``size`` ``(W, H)``.

        A perspective orbit or look-at matrix is scaled so that ``q = 1`` at the depth of the
        volume centre (orbit) or of the target (look-at).
        """
        if self._matrix is not None:
            return self._matrix.copy()
        width, height = validate_size(size)
        if self._look is not None:
            return self._look_at_matrix(shape, spacing, (width, height))
        if self._lens[0] > 0.0:
            return self._orbit_perspective(shape, spacing, (width, height))
        return np.array(self._orbit_rows(shape, spacing, width, height))

    def matrix_rows(self, shape, spacing, size) -> list:
        """:meth:`matrix` as its four rows, lists of floats: what a render loop factors every
        frame (:func:`~shearwarp_cl.factor.factor_matrix`), made without NumPy for a parallel
        orbit, the same numbers."""
        if self._orbit is not None and self._lens[0] == 0.0:
            width, height = validate_size(size)
            return self._orbit_rows(shape, spacing, width, height)
        return self.matrix(shape, spacing, size).tolist()

    def _orbit_rows(self, shape, spacing, width, height) -> list:
        """The rows of a parallel orbit's matrix."""
        azimuth, elevation, roll, zoom = self._orbit
        # Plain floats, written out (every frame; see _rotation_rows): the comprehensions and
        # generators this took were most of its cost. The operations and their order are
        # those of the sums they replace, so the matrix is the same to the bit.
        dz, dy, dx = spacing
        hx, hy, hz = float(dx), float(dy), float(dz)
        nz, ny, nx = shape
        nx, ny, nz = float(nx), float(ny), float(nz)
        diagonal = math.sqrt((nx * hx) ** 2 + (ny * hy) ** 2 + (nz * hz) ** 2)
        # Depth is scaled like u and v so that eye space is isotropic: lights and normals then
        # keep their angles through the matrix.
        scale = zoom * min(width, height) / diagonal
        cx, cy, cz = (nx - 1.0) / 2.0, (ny - 1.0) / 2.0, (nz - 1.0) / 2.0
        rows = []
        for row, target in zip(_rotation_rows(azimuth, elevation, roll),
                               ((width - 1) / 2.0, (height - 1) / 2.0, 0.0)):
            lx, ly, lz = scale * row[0] * hx, scale * row[1] * hy, scale * row[2] * hz
            rows.append([lx, ly, lz, target - (lx * cx + ly * cy + lz * cz)])
        rows.append([0.0, 0.0, 0.0, 1.0])
        return rows

    def _orbit_perspective(self, shape, spacing, size) -> np.ndarray:
        width, height = size
        azimuth, elevation, roll, zoom = self._orbit
        fov, distance = self._lens
        rotation = _rotation(azimuth, elevation, roll)
        focal = (height / 2.0) / math.tan(math.radians(fov) / 2.0)
        if distance is None:
            # The bounding sphere's tangent cone (half-angle asin(r / d)) just fills the
            # shorter side's half-angle at zoom 1.
            half_angle = math.atan((min(width, height) / 2.0) / focal)
            distance = _bounding_radius(shape, spacing) / math.sin(half_angle)
        _check_eye_distance(distance, _bounding_radius(shape, spacing))
        eye_world = -distance * rotation[2]
        return _perspective_matrix(rotation, eye_world, zoom * focal, size, shape, spacing, distance)

    def _look_at_matrix(self, shape, spacing, size) -> np.ndarray:
        eye, target, up, fov = self._look
        if fov > 0.0:
            _check_eye_distance(math.hypot(*eye), _bounding_radius(shape, spacing))
        forward = (target - eye) / math.hypot(*(target - eye))
        down = -(up - (up @ forward) * forward)
        down = down / np.linalg.norm(down)
        rotation = np.stack([np.cross(down, forward), down, forward])
        if fov == 0.0:
            width, height = size
            scale = min(width, height) / (2.0 * _bounding_radius(shape, spacing))
            return _parallel_matrix(rotation, target, scale, size, shape, spacing)
        focal = (size[1] / 2.0) / math.tan(math.radians(fov) / 2.0)
        return _perspective_matrix(rotation, eye, focal, size, shape, spacing,
                                   float(np.linalg.norm(target - eye)))

    def __repr__(self) -> str:
        if self._orbit is not None:
            a, e, r, z = self._orbit
            fov, distance = self._lens
            lens = "" if fov == 0.0 else f", fov={fov}" + (
                "" if distance is None else f", distance={distance}")
            return f"Camera.orbit(azimuth={a}, elevation={e}, roll={r}, zoom={z}{lens})"
        if self._look is not None:
            eye, target, up, fov = self._look
            return (f"Camera.look_at(eye={eye.tolist()}, target={target.tolist()}, "
                    f"up={up.tolist()}, fov={fov})")
        return f"Camera.from_matrix({self._matrix.tolist()})"


def _checked_perspective(m) -> np.ndarray:
    """A perspective matrix scaled to entries of at most 1, after the checks that say what is wrong."""
    m = m / np.abs(m).max()
    rows = m[[0, 1, 3], :3]
    lengths = np.linalg.norm(rows, axis=1)
    if np.any(lengths == 0.0) or abs(np.linalg.det(rows)) < _SINGULAR_RATIO * np.prod(lengths):
        raise InputError(
            "camera matrix is singular: the voxel-index parts of rows u, v and q (rows 1, 2 and 4) "
            "must be independent, so that they vanish together at one eye point")
    eye = eye_position(m)
    depth_at_eye = float(m[2, :3] @ eye + m[2, 3])
    # Along a ray from the eye, w/q = depth_at_eye / q + const: it grows with q (away from the
    # eye) only when depth_at_eye < 0.
    tolerance = 1e-12 * (np.linalg.norm(m[2, :3]) * np.linalg.norm(eye) + abs(m[2, 3]))
    if not depth_at_eye < -tolerance:
        if abs(depth_at_eye) <= tolerance:
            raise InputError("camera matrix is singular: its depth row (row 3) vanishes at the "
                             "eye, so depth w/q is the same everywhere")
        raise InputError("camera matrix depth w/q shrinks away from the eye; the contract wants "
                         "it to grow: negate the whole matrix if q is negative in front of the "
                         "eye, else negate its depth row (row 3)")
    return m
