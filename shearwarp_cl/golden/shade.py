"""Shading of classified voxels for the oracles, through the frame's shading table."""

from __future__ import annotations

import numpy as np

from ..shading import shade_table

__all__ = ["shaded_voxels"]


def shaded_voxels(voxels, codes, shading, normal_to_eye) -> np.ndarray:
    """Classified voxels ``(..., C + 1)`` in float64, their premultiplied colour shaded for
    the frame: ``colour * D[code] + opacity * S[code]`` (unchanged when ``shading`` is None)."""
    voxels = np.array(voxels, dtype=np.float64)
    if shading is not None:
        diffuse, specular = (t.astype(np.float64) for t in shade_table(shading, normal_to_eye))
        voxels[..., :-1] = (voxels[..., :-1] * diffuse[codes][..., None]
                            + voxels[..., -1:] * specular[codes][..., None])
    return voxels
