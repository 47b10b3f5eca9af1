"""The ray caster's float64 oracle: :func:`raycast` integrates the field of
:mod:`shearwarp_cl.raycast` along every ray in NumPy, from the module's math, for tests to hold
the OpenCL kernel to. It shares only what defines a sample (:mod:`shearwarp_cl.raycast.tables`,
the classification and the shading table), not the kernel's loops or empty-space skipping."""

from __future__ import annotations

import numpy as np

from ..camera import Camera, validate_size
from ..classify import OPAQUE, check_scene, classify_volume, validate_thresholds
from ..raycast.tables import (PARALLEL_EPS, check_post_classification, classification_tables,
                              gradient_unit, light_rows, normal_floor, pixel_rays,
                              ray_geometry, shading_frame, unit_normal_matrix,
                              validate_raycast_options, view_matrix)
from ..shading import Shading
from .background import premultiplied_background
from .shade import shaded_voxels

__all__ = ["raycast_golden"]


def _trilinear(padded, x, y, z):
    """Trilinear interpolation of an array ``[z, y, x, ...]`` at array coordinates, as nested
    lerps ``a + w (b - a)`` along x, then y, then z, like the kernel: equal corners give their
    value exactly (a weighted sum of the eight would leave rounding noise, which the
    post-classified gradient of a constant region would turn into a random normal)."""
    shape = np.array(padded.shape[:3])[::-1] - 2  # largest base index per axis (x, y, z)
    bases, weights = [], []
    for c, top in zip((x, y, z), shape):
        b = np.clip(np.floor(c), 0, top).astype(np.int64)
        bases.append(b)
        weights.append(c - b)
    (bx, by, bz), (wx, wy, wz) = bases, weights
    extra = (slice(None),) + (None,) * (padded.ndim - 3)
    wx, wy, wz = wx[extra], wy[extra], wz[extra]

    def lerp(a, b, w):
        return a + w * (b - a)

    def along_x(dz, dy):
        return lerp(padded[bz + dz, by + dy, bx], padded[bz + dz, by + dy, bx + 1], wx)

    c0 = lerp(along_x(0, 0), along_x(0, 1), wy)
    c1 = lerp(along_x(1, 0), along_x(1, 1), wy)
    return lerp(c0, c1, wz)


def _clamped_field(data):
    """f(x, y, z): trilinear interpolation of ``data`` with coordinates clamped to the volume."""
    data = np.asarray(data, dtype=np.float64)
    nz, ny, nx = data.shape
    # One row of edge values keeps the upper corner inside the array at the clamp.
    padded = np.pad(data, ((0, 1), (0, 1), (0, 1)), mode="edge")

    def f(x, y, z):
        return _trilinear(padded, np.clip(x, 0, nx - 1), np.clip(y, 0, ny - 1),
                          np.clip(z, 0, nz - 1))
    return f


def raycast_golden(volume, transfer_function, camera, size=(512, 512), shading=Shading(),
                   min_voxel_opacity=0.0, max_ray_opacity=1.0, step=0.5, classification="pre",
                   early_termination=None, background=(0.0, 0.0, 0.0, 0.0),
                   return_ambiguous=False):
    """Ray cast like :class:`~shearwarp_cl.raycast.RayCaster`, in float64 NumPy, from the math
    of :mod:`shearwarp_cl.raycast`.

    Vectorised over the pixels, one iteration per sample plane. ``camera`` is a
    :class:`~shearwarp_cl.Camera` or a 4x4 matrix. The defaults are those of a reference: no
    thresholds, no early termination (``early_termination=None`` stops rays only when
    ``max_ray_opacity < 1``). Returns float32 ``[H, W, 4]`` premultiplied
    RGBA; with ``return_ambiguous`` also a boolean ``[H, W]`` mask of pixels where early
    termination is ambiguous (opacity within 1e-5 of ``max_ray_opacity`` while the next sample
    would add over 1e-4): there a float32 implementation may legitimately stop one sample apart.
    """
    check_scene(volume, transfer_function, shading)
    step, classification = validate_raycast_options(step, classification)
    min_voxel_opacity, max_ray_opacity = validate_thresholds(min_voxel_opacity, max_ray_opacity)
    width, height = validate_size(size)
    bg = premultiplied_background(background)
    if early_termination is None:
        early_termination = max_ray_opacity < OPAQUE
    if isinstance(camera, Camera):
        matrix = camera.matrix(volume.shape, volume.spacing, (width, height))
    else:
        matrix = view_matrix(camera)
    geometry = ray_geometry(matrix, volume.shape)
    nz, ny, nx = volume.shape
    counts = np.array([nx, ny, nz], dtype=np.float64)
    channels = transfer_function.channels

    # Rays: p(s) = p0 + s d, clipped to the padded box (-1, n) and, in perspective, to the part
    # in front of the eye (s > -reach); d is per ray in perspective.
    v_idx, u_idx = np.mgrid[0:height, 0:width].astype(np.float64)
    p0, d, reach = (a.reshape(-1, *a.shape[2:]) for a in pixel_rays(geometry, u_idx, v_idx))
    lo = -reach
    hi = np.full(p0.shape[0], np.inf)
    for a in range(3):
        along = np.abs(d[:, a]) >= PARALLEL_EPS
        outside = ~along & ((p0[:, a] <= -1.0) | (p0[:, a] >= counts[a]))
        hi[outside] = -np.inf
        da = np.where(along, d[:, a], 1.0)
        t1 = np.where(along, (-1.0 - p0[:, a]) / da, -np.inf)
        t2 = np.where(along, (counts[a] - p0[:, a]) / da, np.inf)
        lo = np.maximum(lo, np.minimum(t1, t2))
        hi = np.minimum(hi, np.maximum(t1, t2))
    hit = hi > lo
    m_first = np.where(hit, np.floor(np.where(hit, lo, 0) / step - 0.5) + 1, 0).astype(np.int64)
    m_last = np.where(hit, np.ceil(np.where(hit, hi, 0) / step - 0.5) - 1, -1).astype(np.int64)

    # The sampled field.
    if classification == "pre":
        classified = classify_volume(volume, transfer_function, shading)
        normal_to_eye = shading_frame(matrix, volume.shape, volume.spacing)
        voxels = shaded_voxels(classified.voxels, classified.normals, shading, normal_to_eye)
        voxels[~classified.stored(min_voxel_opacity)] = 0.0
        padded = np.zeros((nz + 2, ny + 2, nx + 2, channels + 1))
        padded[1:-1, 1:-1, 1:-1] = voxels
        del voxels

        def sample(x, y, z):
            return _trilinear(padded, x + 1.0, y + 1.0, z + 1.0)
    else:
        check_post_classification(volume, shading)
        f = _clamped_field(volume.data.astype(np.float32))
        tables = classification_tables(transfer_function, volume.value_range)
        table, scale, vmin = tables["table"], tables["scale"], tables["value_min"]
        gtable = tables["gradient_table"]
        spacing_xyz = np.array(volume.spacing[::-1], dtype=np.float64)
        unit = gradient_unit(volume.value_range)   # gradients in range units per mm
        half_inv = 0.5 / (spacing_xyz * unit)
        if shading is not None:
            to_eye = unit_normal_matrix(shading_frame(matrix, volume.shape, volume.spacing))
            floor = normal_floor(volume)
            lights = light_rows(shading)

        def lookup(tab, coordinate):
            last = tab.shape[0] - 1
            t = np.clip(coordinate, 0.0, last)
            i0 = np.minimum(t.astype(np.int64), last - 1)
            frac = t - i0
            if tab.ndim == 2:
                frac = frac[:, None]
            return tab[i0] + frac * (tab[i0 + 1] - tab[i0])

        def weight(c, n):
            return np.clip(np.minimum(c + 1.0, n - c), 0.0, 1.0)

        def sample(x, y, z):
            mask = weight(x, nx) * weight(y, ny) * weight(z, nz)
            entry = lookup(table, (f(x, y, z) - vmin) * scale)
            alpha = entry[:, 3] * mask
            colour = entry[:, :channels].copy()
            if shading is not None or gtable is not None:
                g = np.stack([(f(x + 1, y, z) - f(x - 1, y, z)),
                              (f(x, y + 1, z) - f(x, y - 1, z)),
                              (f(x, y, z + 1) - f(x, y, z - 1))], axis=-1) * half_inv
            if gtable is not None:
                alpha = alpha * lookup(gtable, np.linalg.norm(g, axis=-1)
                                       * (tables["gradient_scale"] * unit))
            if shading is not None:
                n = -g @ to_eye.T
                n = n / np.maximum(np.linalg.norm(n, axis=-1), floor)[:, None]
                dsum = np.zeros(n.shape[0])
                ssum = np.zeros(n.shape[0])
                for light, half in zip(lights[0::2], lights[1::2]):
                    dd = n @ light[:3]
                    hh = n @ half[:3]
                    dd, hh = (np.abs(dd), np.abs(hh)) if shading.two_sided else \
                        (np.maximum(dd, 0.0), np.maximum(hh, 0.0))
                    dsum += light[3] * dd
                    if half[3] > 0:
                        ssum += light[3] * hh ** shading.shininess
                D = shading.ambient + shading.diffuse * dsum
                S = shading.specular * ssum
                colour = colour * D[:, None] + S[:, None]
            return np.concatenate([colour * alpha[:, None], alpha[:, None]], axis=-1)

    # Front-to-back compositing, one sample plane at a time, only over the rays it crosses.
    acc = np.zeros((p0.shape[0], channels + 1))
    ambiguous = np.zeros(p0.shape[0], dtype=bool)
    limit = max_ray_opacity if early_termination else np.inf
    if hit.any():
        for m in range(int(m_first[hit].min()), int(m_last[hit].max()) + 1):
            rays = np.flatnonzero((m_first <= m) & (m <= m_last) & (acc[:, -1] < limit))
            if rays.size == 0:
                continue
            s = (m + 0.5) * step
            p = p0[rays] + s * d[rays]
            value = sample(p[:, 0], p[:, 1], p[:, 2])
            alpha = value[:, -1]
            with np.errstate(divide="ignore"):  # alpha = 1: log1p(-1) = -inf, corrected 1
                corrected = -np.expm1(step * np.log1p(-np.clip(alpha, 0.0, 1.0)))
            ratio = np.divide(corrected, alpha, out=np.zeros_like(alpha), where=alpha > 0)
            before = acc[rays, -1]
            acc[rays] += ((1.0 - before) * ratio)[:, None] * value
            if early_termination:
                # The ray was just below the limit and this sample counted, or just above it
                # (float64) while float32 may still have taken the next one.
                after = acc[rays, -1]
                ambiguous[rays] |= ((np.abs(before - max_ray_opacity) < 1e-5)
                                    & ((1.0 - before) * corrected > 1e-4))
                ambiguous[rays] |= np.abs(after - max_ray_opacity) < 1e-5

    image = acc.reshape(height, width, channels + 1)
    if channels == 1:
        image = np.concatenate([np.repeat(image[..., :1], 3, axis=-1), image[..., 1:]], axis=-1)
    final = (image + (1.0 - image[..., 3:]) * bg).astype(np.float32)
    if not return_ambiguous:
        return final
    return final, ambiguous.reshape(height, width)
