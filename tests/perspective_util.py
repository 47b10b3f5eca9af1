"""Perspective view matrices built here from first principles, so the perspective tests do not
depend on how the camera module builds its own: an eye on an orbit around the volume's centre,
a pinhole with vertical field of view ``fov`` (degrees), and the module contract (column u/q,
row v/q, depth w/q growing away from the eye)."""

import math

import numpy as np


def rotation(azimuth, elevation, roll=0.0):
    """World-to-eye rotation, as shearwarp_cl.camera's orbit defines it."""
    a, e, r = np.radians([azimuth, elevation, roll])
    ry = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(e), -np.sin(e)], [0.0, np.sin(e), np.cos(e)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0.0], [np.sin(r), np.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return rz @ rx @ ry


def perspective_matrix(shape, spacing, size, azimuth=0.0, elevation=0.0, fov=40.0,
                       distance=None, zoom=1.0, roll=0.0):
    """4x4 voxel-index-to-image matrix of a pinhole at ``distance`` mm from the volume's centre
    (default: where the bounding sphere just fills the vertical field of view ``fov``)."""
    width, height = size
    spacing_xyz = np.asarray(spacing, np.float64)[::-1]
    counts_xyz = np.asarray(shape[::-1], np.float64)
    radius = 0.5 * float(np.linalg.norm(counts_xyz * spacing_xyz))  # as Camera.orbit fits
    half = math.radians(fov) / 2.0
    if distance is None:
        distance = radius / math.sin(half)
    focal = zoom * (min(width, height) / 2.0) / math.tan(half)  # pixels
    rot = rotation(azimuth, elevation, roll)
    # index -> world (mm, centred) -> eye (mm, eye at origin looking along +z)
    to_world = np.eye(4)
    to_world[:3, :3] = np.diag(spacing_xyz)
    to_world[:3, 3] = -spacing_xyz * (counts_xyz - 1.0) / 2.0
    to_eye = np.eye(4)
    to_eye[:3, :3] = rot
    to_eye[:3, 3] = [0.0, 0.0, distance]
    near = 1e-3 * distance
    project = np.array([
        [focal, 0.0, (width - 1) / 2.0, 0.0],
        [0.0, focal, (height - 1) / 2.0, 0.0],
        [0.0, 0.0, 1.0, -near],          # w / q = 1 - near / z: grows away from the eye
        [0.0, 0.0, 1.0, 0.0],
    ])
    return project @ to_eye @ to_world
