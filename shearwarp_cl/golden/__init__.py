"""The float64 oracles, one module per renderer, for tests to hold the kernels to.

- :mod:`~shearwarp_cl.golden.shearwarp`: shear-warp written from the math (dense slices, no
  run-length encoding, no skip links, no lookup table for the opacity correction);
  :func:`render` is its entry point.
- :mod:`~shearwarp_cl.golden.raycast`: the reference ray caster's integral in NumPy,
  :func:`raycast_golden`.

This package is a room of its own: nothing in the renderer imports it (``import shearwarp_cl``
does not load it), and it imports no kernel-side stage (compositing, warp, ray-caster host).
It shares with the renderer only the stages that *define* the result: the camera and
factorization, the classification and the shading tables.
"""

from .raycast import raycast_golden
from .shade import shaded_voxels
from .shearwarp import (composite_slices, composite_slices_perspective, render, resample_linear,
                        warp_image)

__all__ = ["render", "composite_slices", "composite_slices_perspective", "raycast_golden",
           "resample_linear", "shaded_voxels", "warp_image"]
