"""Reference ray caster: trilinear sampling at fine steps, the accuracy ground truth.

Shear-warp is an approximation (2-D resampling within slices, one sample per slice); this
module integrates the same classified field along every viewing ray with trilinear
interpolation and a step of the caller's choosing, so the price of each approximation can be
put in numbers. ``kernels/raycast.cl`` is the OpenCL implementation (one work-item per pixel),
:func:`raycast_golden` the float64 NumPy oracle written from the same math.

Ray and sampling rule
---------------------
The camera matrix ``M`` maps voxel-index points ``p = (x, y, z)`` to ``(u, v, w)`` (see
:mod:`shearwarp_cl.camera`). The ray of pixel ``(u, v)`` is ``p(s) = p0 + s * d``: ``p0`` is its
point at depth ``w = 0``, ``d = M⁻¹ e_w / |M⁻¹ e_w|`` the unit direction in voxel-index space,
and ``s`` path length in voxel-index units, growing away from the viewer. The field is supported
on the padded box ``(-1, n)`` per axis; the ray enters it at ``s_enter`` and leaves at ``s_exit``.

Samples lie on the lattice ``s_m = (m + 0.5) * step``, ``m`` integer, anchored at the depth-0
plane (through the volume centre for orbit cameras): every ``m`` with
``s_enter < s_m < s_exit`` is taken, front to back. Every ray therefore samples the same planes
of constant depth, with no per-pixel phase. A sample stands for a segment of length ``step``:
its opacity is corrected to ``alpha' = 1 - (1 - alpha) ** step`` and its premultiplied colour
scaled by ``alpha' / alpha``, then composited with "over". With early termination a ray stops
once its opacity reaches ``max_ray_opacity``; without, it integrates the whole segment.

Perspective views (:meth:`~shearwarp_cl.Camera.orbit` with ``fov``, ``look_at``, a projective
matrix) keep the rule with a ray per pixel from the eye ``E``: ``p0`` is the ray's point on the
plane through the volume centre parallel to the image plane (depth ``w = 0`` for orbit and
look-at cameras; where the centre is not in front of the eye, a plane through the box corner
nearest the front), ``d = (p0 - E) / |p0 - E|``, and the lattice ``s_m = (m + 0.5) * step`` runs
from ``p0`` as before, only in front of the eye: ``s_m > -|p0 - E|`` (an eye inside the volume
sees what lies ahead of it). The step stays in voxel-index units along each ray, so the opacity
correction is the same for every sample. Shading uses one frame for the whole image, the
image's at the volume centre (:func:`~shearwarp_cl.raycast.tables.shading_frame`): lights and
viewer at infinity, as the shear-warp's per-frame shade table. ``kernels/raycast.cl`` is built
with ``-D PERSPECTIVE=1`` for them.

Classification
--------------
``"pre"`` (the shear-warp path's semantics): the premultiplied classified voxels of
:func:`~shearwarp_cl.classify.classify_volume`, zero where not stored
(``opacity <= min_voxel_opacity``), shaded per voxel with the frame's shading table
(``colour * D[code] + opacity * S[code]``), are interpolated trilinearly, zero-padded: the field
fades to zero between the outermost voxel centres and one voxel beyond.

``"post"``: the raw scalar (as float32) is interpolated trilinearly, coordinates clamped to the
volume (edge values beyond it), then classified through a dense table of the transfer function
over the data range ``[vmin, vmax]`` (:data:`TABLE_SIZE` entries, linear interpolation). The
classified sample is multiplied by the zero-padded trilinear weight of the volume's indicator
(1 inside the outermost voxel centres, fading to 0 one voxel beyond), so the support is the same
as for ``"pre"``. Shading is Phong, per sample, from the gradient of the interpolated field by
central differences one voxel apart (per mm: divided by twice the spacing), ``n = -∇f`` mapped to
eye space by the view's ``normal_to_eye`` (scaled to unit norm) and normalised; where ``|n|`` is
below ``max(NORMAL_EPS * (vmax - vmin), 2**-20 * max(|vmin|, |vmax|)) / min(spacing)`` it is
divided by that floor instead, so flat regions fade to ambient rather than speckle (the second
term, some 16 float32 ulps of the data, keeps rounding noise from becoming a normal where the
range is tiny next to the values, or zero). The gradient is computed in units of the data range
``R = vmax - vmin`` per mm (of the data's magnitude for a constant volume, see
:func:`gradient_unit`), and the floor with it, so that the normals do not depend on the data's
scale: in data units per mm, float32 squares of the gradient overflow beyond about 1.8e19 and
underflow below about 1e-19. Gradient opacity looks up ``R * |∇f / R|``.
``min_voxel_opacity`` does not apply: samples are what the transfer function says. Up to
:data:`MAX_POST_LIGHTS` lights.

Speed
-----
The kernel skips empty space exactly: a flag per block of 8³ cells (built once per volume and
transfer function) says whether any sample inside can be non-transparent -- any voxel the block
reads has opacity > 0 (``"pre"``), or the table has opacity > 0 within the block's value range
(``"post"``) -- and a ray jumps to the last sample before an empty block's exit. The composited
samples are the same as without the skip.
"""

from __future__ import annotations

from .caster import RayCaster
from .occupancy import BLOCK_SHIFT, occupancy_post, occupancy_pre
from .tables import (CLASSIFICATIONS, GRADIENT_TABLE_SIZE, MAX_POST_LIGHTS, MIN_STEP, NORMAL_EPS,
                     TABLE_SIZE, classification_tables, gradient_unit, pixel_rays, ray_geometry,
                     shading_frame, validate_raycast_options)

__all__ = ["RayCaster", "ray_geometry", "pixel_rays", "shading_frame", "classification_tables", "gradient_unit",
           "validate_raycast_options", "occupancy_pre", "occupancy_post", "BLOCK_SHIFT",
           "CLASSIFICATIONS", "MIN_STEP", "TABLE_SIZE", "GRADIENT_TABLE_SIZE", "MAX_POST_LIGHTS",
           "NORMAL_EPS"]
