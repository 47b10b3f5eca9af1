"""Empty-space flags of the ray caster: one per block of 8³ cells, built once per volume and
transfer function, saying whether any sample inside can be non-transparent."""

from __future__ import annotations

import numpy as np

__all__ = ["BLOCK_SHIFT", "occupancy_pre", "occupancy_post"]

#: Empty-space blocks are 2**BLOCK_SHIFT cells a side (must match kernels/raycast.cl).
BLOCK_SHIFT = 3


def _block_reduce(array, ufunc, fill):
    """Per block of 8 cells a side, ``ufunc`` over the voxels the block's cells read: voxels
    ``8b .. 8b + 8`` per axis (a cell's trilinear footprint reaches one voxel further). Returns
    the block array and, per axis (z, y, x), the largest cell base index."""
    size = 1 << BLOCK_SHIFT
    cell_max = tuple(n - 2 for n in array.shape)
    for axis, top in enumerate(cell_max):
        nb = (top >> BLOCK_SHIFT) + 1
        need = size * nb + 1
        a = np.moveaxis(array, axis, 0)
        if a.shape[0] < need:
            a = np.concatenate([a, np.full((need - a.shape[0],) + a.shape[1:], fill, a.dtype)])
        a = a[:need]
        core = ufunc.reduce(a[:size * nb].reshape((nb, size) + a.shape[1:]), axis=1)
        array = np.moveaxis(ufunc(core, a[size::size]), 0, axis)
    return array, cell_max


def occupancy_pre(padded_voxels):
    """Block flags for padded classified voxels ``[z, y, x, C+1]``: 1 where any voxel a block
    reads has opacity > 0 (elsewhere every sample is exactly zero)."""
    flags, cell_max = _block_reduce(padded_voxels[..., -1] > 0, np.logical_or, False)
    return flags.astype(np.uint8), cell_max


def occupancy_post(padded_scalar, alpha_table, value_min, scale):
    """Block flags for the edge-padded scalar: 1 where the transfer function's table has
    nonzero opacity anywhere within (one entry beyond) the block's value range."""
    lo, cell_max = _block_reduce(padded_scalar, np.minimum, np.inf)
    hi, _ = _block_reduce(padded_scalar, np.maximum, -np.inf)
    last = alpha_table.shape[0] - 1
    i_lo = np.clip(np.floor((lo.astype(np.float64) - value_min) * scale) - 1, 0, last).astype(np.int64)
    i_hi = np.clip(np.floor((hi.astype(np.float64) - value_min) * scale) + 2, 0, last).astype(np.int64)
    count = np.concatenate([[0], np.cumsum(alpha_table > 0)])
    return (count[i_hi + 1] - count[i_lo] > 0).astype(np.uint8), cell_max
