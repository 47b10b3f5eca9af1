"""Run-length encoding of a classified volume along one principal axis.

The voxels are reordered to ``[k][j][i]`` (slices, rows, scanlines) for the axis, and each
voxel scanline becomes alternating run lengths -- transparent, non-transparent, transparent,
... always starting with a (possibly empty) transparent run -- plus the non-transparent voxels
packed one after the other. Transparent voxels (opacity at or below ``min_voxel_opacity``) are
not stored at all: the compositing kernel steps over a whole transparent run at once.

Two implementations of one definition: a classified volume backed by a device (the
renderer's) is encoded there, straight from the raw voxels, by
:meth:`shearwarp_cl.preprocess.DevicePreprocessor.encode`; one held as arrays (the NumPy
definition, resampled volumes) with whole-array NumPy operations, no Python loop per
scanline or voxel. The tests hold the first to the second.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .classify import ClassifiedVolume, pack_voxels, unpack_voxels, validate_precision
from .errors import InputError
from .volume import PERMUTATIONS, permuted_order

__all__ = ["RunLengthVolume", "encode_axis"]


@dataclass
class RunLengthVolume:
    """A classified volume run-length encoded along one principal axis.

    Attributes
    ----------
    axis : int
        Principal axis (0 = x, 1 = y, 2 = z) the slices are perpendicular to.
    counts : tuple of int
        ``(ni, nj, nk)``.
    run_lengths : ndarray of uint16
        All scanlines' run lengths, scanline after scanline (scanline ``s = k * nj + j``).
    run_offsets : ndarray of int32, shape (nk * nj + 1,)
        Index of each scanline's first run in ``run_lengths``.
    voxel_offsets : ndarray of int32, shape (nk * nj + 1,)
        Index of each scanline's first stored voxel in ``voxels``.
    voxels : ndarray, shape (n, C + 1)
        The non-transparent voxels, premultiplied colour then opacity, stored at
        ``precision``: float32, float16, or uint8 (unorm8, value ``q / 255``).
    normals : ndarray of uint16, shape (n,), or None
    min_voxel_opacity : float
    build_seconds : float
    precision : {"float32", "float16", "unorm8"}
    """

    axis: int
    counts: tuple
    run_lengths: np.ndarray
    run_offsets: np.ndarray
    voxel_offsets: np.ndarray
    voxels: np.ndarray
    normals: np.ndarray | None
    min_voxel_opacity: float
    build_seconds: float = 0.0
    precision: str = "float32"

    @property
    def channels(self) -> int:
        return self.voxels.shape[1] - 1

    @property
    def voxel_count(self) -> int:
        return self.voxels.shape[0]

    @property
    def nbytes(self) -> int:
        """Bytes of the encoding (runs, offsets, voxels and normals)."""
        parts = [self.run_lengths, self.run_offsets, self.voxel_offsets, self.voxels]
        if self.normals is not None:
            parts.append(self.normals)
        return int(sum(p.nbytes for p in parts))

    def decode(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Dense ``[k, j, i]`` voxels as float32 values (and normal codes) with transparent
        voxels zeroed."""
        ni, nj, nk = self.counts
        scanlines = nk * nj
        runs_per_line = np.diff(self.run_offsets)
        rank = np.arange(self.run_lengths.size) - np.repeat(self.run_offsets[:-1], runs_per_line)
        stored = np.repeat(rank % 2 == 1, self.run_lengths).reshape(scanlines, ni)
        voxels = np.zeros((scanlines, ni, self.channels + 1), dtype=np.float32)
        voxels[stored] = unpack_voxels(self.voxels)
        normals = None
        if self.normals is not None:
            normals = np.zeros((scanlines, ni), dtype=np.uint16)
            normals[stored] = self.normals
            normals = normals.reshape(nk, nj, ni)
        return voxels.reshape(nk, nj, ni, -1), normals


def encode_axis(classified: ClassifiedVolume, axis: int, min_voxel_opacity: float,
                precision: str = "float32") -> RunLengthVolume:
    """Run-length encode ``classified`` for slices perpendicular to ``axis`` (0 = x, 1 = y, 2 = z).

    Voxels whose opacity is at or below ``min_voxel_opacity`` are not stored; the stored
    ones are packed at ``precision`` (:func:`shearwarp_cl.classify.pack_voxels`). A classified
    volume backed by a device is encoded on that device.
    """
    if axis not in PERMUTATIONS:
        raise InputError(f"axis={axis!r} must be 0 (x), 1 (y) or 2 (z)")
    validate_precision(precision)
    start = time.perf_counter()
    if classified.device is not None:
        fields = classified.device.encode(axis, min_voxel_opacity, precision)
        return RunLengthVolume(axis=axis, **fields, min_voxel_opacity=float(min_voxel_opacity),
                               build_seconds=time.perf_counter() - start, precision=precision)
    return _encode_arrays(classified, axis, min_voxel_opacity, precision, start)


def _encode_arrays(classified, axis, min_voxel_opacity, precision, start) -> RunLengthVolume:
    """The NumPy definition of the encoding, from the dense classified arrays."""
    order = permuted_order(axis)
    voxels = classified.voxels.transpose(order + (3,))
    nk, nj, ni = voxels.shape[:3]
    scanlines = nk * nj
    stored = classified.stored(min_voxel_opacity).transpose(order).reshape(scanlines, ni)

    # A run boundary is wherever storedness changes along a scanline padded with transparent
    # voxels at both ends, so every scanline has an even number of changes and starts and ends
    # with a transparent run (possibly empty).
    padded = np.zeros((scanlines, ni + 2), dtype=bool)
    padded[:, 1:-1] = stored
    line, position = np.nonzero(padded[:, 1:] != padded[:, :-1])
    changes = np.bincount(line, minlength=scanlines)
    boundary_start = np.zeros(scanlines + 1, dtype=np.int64)
    np.cumsum(changes + 2, out=boundary_start[1:])
    boundaries = np.empty(boundary_start[-1], dtype=np.int64)
    boundaries[boundary_start[:-1]] = 0
    boundaries[boundary_start[1:] - 1] = ni
    # The e-th change overall sits after its scanline's leading 0 and the 2 bounds of each
    # earlier scanline.
    boundaries[np.arange(line.size) + 2 * line + 1] = position
    lengths = np.diff(boundaries)
    lengths = np.delete(lengths, boundary_start[1:-1] - 1)  # the jumps between scanlines

    run_offsets = np.zeros(scanlines + 1, dtype=np.int32)
    np.cumsum(changes + 1, out=run_offsets[1:])
    voxel_offsets = np.zeros(scanlines + 1, dtype=np.int32)
    np.cumsum(stored.sum(axis=1), out=voxel_offsets[1:])

    flat_stored = stored.reshape(nk, nj, ni)
    packed = pack_voxels(voxels[flat_stored], precision)
    normals = None
    if classified.normals is not None:
        normals = np.ascontiguousarray(classified.normals.transpose(order)[flat_stored])
    return RunLengthVolume(
        axis=axis,
        counts=(ni, nj, nk),
        run_lengths=lengths.astype(np.uint16),
        run_offsets=run_offsets,
        voxel_offsets=voxel_offsets,
        voxels=packed,
        normals=normals,
        min_voxel_opacity=float(min_voxel_opacity),
        build_seconds=time.perf_counter() - start,
        precision=precision,
    )
