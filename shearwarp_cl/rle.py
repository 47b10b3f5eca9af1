"""Run-length encoding of a classified volume along one principal axis.

The voxels are reordered to ``[k][j][i]`` (slices, rows, scanlines) for the axis, and each
voxel scanline becomes alternating run lengths -- transparent, non-transparent, transparent,
... always starting and ending with a (possibly empty) transparent run -- plus the
non-transparent voxels packed one after the other. Transparent voxels (opacity at or below
``min_voxel_opacity``) are not stored at all: the compositing kernel steps over a whole
transparent run at once.

The layout is VolPack's: run lengths are one byte each (a run longer
than 255 is split by a zero-length run of the other kind: 300 transparent voxels are 255, 0,
45), and only every :data:`SCANLINES_PER_OFFSET`-th scanline keeps the offsets of its first
run and first stored voxel; a reader walks forward from there (each scanline's runs add up to
its length).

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

from .classify import (ClassifiedVolume, pack_palette_records, pack_voxels, palette_voxel_values,
                       require_palette, unpack_voxels, validate_precision)
from .errors import InputError
from .volume import PERMUTATIONS, permuted_order

__all__ = ["EXTENT_SCANLINES", "MAX_RUN", "RunLengthVolume", "SCANLINES_PER_OFFSET", "encode_axis",
           "occupied_rows", "row_extents",
           "sample_offsets", "split_runs"]

#: The longest run one length byte holds; longer runs are split by zero-length runs.
MAX_RUN = 255

#: Scanlines per stored offset pair: every 16th scanline's first run and first stored voxel
#: are kept. VolPack keeps them every 8 (its offsets per slice); 16 makes every gray encoding
#: of the CT and MRI heads 0.1-1.8 % smaller than VolPack's of the same axis, for a walk over
#: at most 15 scanlines' run lengths where a work-item starts its band in a slice.
SCANLINES_PER_OFFSET = 16

#: Scanlines of a slice per entry of its row extents (:func:`row_extents`).
EXTENT_SCANLINES = 16


@dataclass
class RunLengthVolume:
    """A classified volume run-length encoded along one principal axis.

    Attributes
    ----------
    axis : int
        Principal axis (0 = x, 1 = y, 2 = z) the slices are perpendicular to.
    counts : tuple of int
        ``(ni, nj, nk)``.
    run_lengths : ndarray of uint8
        All scanlines' run lengths, scanline after scanline (scanline ``s = k * nj + j``),
        runs over :data:`MAX_RUN` split (:func:`split_runs`). Each scanline has an odd number
        of them, which add up to ``ni``.
    scan_offsets : ndarray of int32, shape (ceil(nk * nj / SCANLINES_PER_OFFSET) + 1, 2)
        For scanlines ``0, SCANLINES_PER_OFFSET, 2 * SCANLINES_PER_OFFSET, ...``: the index of
        its first run in ``run_lengths`` and of its first stored voxel in ``voxels``; the last
        row holds the totals.
    occupied_rows : ndarray of int32, shape (nk, 2)
        Per slice ``k``, the scanlines ``[first, end)`` from its first to its last that store
        a voxel (``(0, 0)`` when none does): the compositing kernel decodes no voxel row of a
        slice outside them (:func:`occupied_rows`).
    row_extents : ndarray of uint16, shape (nk, ceil(nj / EXTENT_SCANLINES), 2)
        Per slice and per :data:`EXTENT_SCANLINES` of its scanlines, the voxels ``[lo, hi)``
        along i from the first to the last stored one (``(ni, 0)`` where none is):
        a band of the compositing kernel skips a slice where all the pixels they feed are
        already opaque (:func:`row_extents`).
    voxels : ndarray, shape (n, C + 1), or (n, 2) for palette8
        The non-transparent voxels, premultiplied colour then opacity, stored at
        ``precision``: float32, float16, or uint8 (unorm8, value ``q / 255``); palette8: uint8
        (palette index, opacity as unorm8), see
        :func:`shearwarp_cl.classify.palette_voxel_values`.
    normals : ndarray of uint16, shape (n,), or None
    min_voxel_opacity : float
    build_seconds : float
    precision : {"float32", "float16", "unorm8", "palette8"}
    palette : ndarray, float32, shape (256, C), or None
        palette8: the colours the records index (:class:`shearwarp_cl.transfer.ColorPalette`).
    """

    axis: int
    counts: tuple
    run_lengths: np.ndarray
    scan_offsets: np.ndarray
    occupied_rows: np.ndarray
    row_extents: np.ndarray
    voxels: np.ndarray
    normals: np.ndarray | None
    min_voxel_opacity: float
    build_seconds: float = 0.0
    precision: str = "float32"
    palette: np.ndarray | None = None

    @property
    def channels(self) -> int:
        if self.palette is not None:
            return self.palette.shape[1]
        return self.voxels.shape[1] - 1

    @property
    def voxel_count(self) -> int:
        return self.voxels.shape[0]

    @property
    def nbytes(self) -> int:
        """Bytes of the encoding (runs, offsets, occupied rows, row extents, voxels, normals
        and the palette)."""
        parts = [self.run_lengths, self.scan_offsets, self.occupied_rows, self.row_extents,
                 self.voxels]
        for optional in (self.normals, self.palette):
            if optional is not None:
                parts.append(optional)
        return int(sum(p.nbytes for p in parts))

    def stored_runs(self) -> np.ndarray:
        """Per entry of ``run_lengths``, whether it is a run of stored voxels.

        Within a scanline the runs alternate, transparent first; and since every scanline
        has an odd number of runs, the scanlines before scanline ``s`` hold ``s`` mod 2 runs
        mod 2. So run ``e`` of scanline ``s`` is stored where ``e - s`` is odd; ``s`` is known
        from the voxels before the run (a run never crosses scanlines), except for empty
        runs, which store nothing either way.
        """
        lengths = self.run_lengths.astype(np.int64)
        before = np.cumsum(lengths) - lengths
        line = before // max(self.counts[0], 1)
        return (lengths > 0) & ((np.arange(lengths.size) - line) % 2 == 1)

    def voxel_values(self) -> np.ndarray:
        """The stored voxels as the kernels read them: float32 ``(n, C + 1)``."""
        if self.palette is not None:
            return palette_voxel_values(self.voxels, self.palette)
        return unpack_voxels(self.voxels)

    def decode(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Dense ``[k, j, i]`` voxels as float32 values (and normal codes) with transparent
        voxels zeroed."""
        ni, nj, nk = self.counts
        scanlines = nk * nj
        stored = np.repeat(self.stored_runs(), self.run_lengths).reshape(scanlines, ni)
        voxels = np.zeros((scanlines, ni, self.channels + 1), dtype=np.float32)
        voxels[stored] = self.voxel_values()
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
    ones are packed at ``precision`` (:func:`shearwarp_cl.classify.pack_voxels`; palette8
    through ``classified.palette``). A classified volume backed by a device is encoded on
    that device.
    """
    if axis not in PERMUTATIONS:
        raise InputError(f"axis={axis!r} must be 0 (x), 1 (y) or 2 (z)")
    if validate_precision(precision) == "palette8":
        require_palette(classified.palette)
    start = time.perf_counter()
    if classified.device is not None:
        fields = classified.device.encode(axis, min_voxel_opacity, precision)
        voxel_offsets, run_offsets = fields.pop("voxel_offsets"), fields.pop("run_offsets")
        fields["scan_offsets"] = sample_offsets(run_offsets, voxel_offsets)
        fields["occupied_rows"] = occupied_rows(voxel_offsets, *fields["counts"][1:])
        fields["row_extents"] = row_extents(fields["run_lengths"], run_offsets, voxel_offsets,
                                            *fields["counts"])
        return RunLengthVolume(axis=axis, **fields, min_voxel_opacity=float(min_voxel_opacity),
                               build_seconds=time.perf_counter() - start, precision=precision,
                               palette=_palette_colors(classified, precision))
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
    run_lengths, entries = split_runs(lengths)

    # Entries per scanline: its runs (changes + 1) and the extra ones its long runs split into.
    runs_per_line = changes + 1
    line_entries = np.add.reduceat(entries, np.cumsum(runs_per_line) - runs_per_line)
    run_offsets = np.concatenate(([0], np.cumsum(line_entries)))
    voxel_offsets = np.concatenate(([0], np.cumsum(stored.sum(axis=1))))

    flat_stored = stored.reshape(nk, nj, ni)
    if precision == "palette8":
        index = classified.palette_index.transpose(order)[flat_stored]
        packed = pack_palette_records(index, voxels[..., -1][flat_stored])
    else:
        packed = pack_voxels(voxels[flat_stored], precision)
    normals = None
    if classified.normals is not None:
        normals = np.ascontiguousarray(classified.normals.transpose(order)[flat_stored])
    return RunLengthVolume(
        axis=axis,
        counts=(ni, nj, nk),
        run_lengths=run_lengths,
        scan_offsets=sample_offsets(run_offsets, voxel_offsets),
        occupied_rows=occupied_rows(voxel_offsets, nj, nk),
        row_extents=row_extents(run_lengths, run_offsets, voxel_offsets, ni, nj, nk),
        voxels=packed,
        normals=normals,
        min_voxel_opacity=float(min_voxel_opacity),
        build_seconds=time.perf_counter() - start,
        precision=precision,
        palette=_palette_colors(classified, precision),
    )


def _palette_colors(classified, precision):
    """The colours palette8 records index (None at the other precisions)."""
    return classified.palette.colors if precision == "palette8" else None


def sample_offsets(run_offsets, voxel_offsets) -> np.ndarray:
    """The stored ``scan_offsets`` from every scanline's first run and first stored voxel
    (``scanlines + 1`` each, the totals last): those of every :data:`SCANLINES_PER_OFFSET`-th
    scanline, then the totals."""
    run_offsets, voxel_offsets = np.asarray(run_offsets), np.asarray(voxel_offsets)
    kept = np.append(np.arange(0, run_offsets.size - 1, SCANLINES_PER_OFFSET), run_offsets.size - 1)
    return np.stack([run_offsets[kept], voxel_offsets[kept]], axis=1).astype(np.int32)


def occupied_rows(voxel_offsets, nj: int, nk: int) -> np.ndarray:
    """Per slice, the scanlines ``[first, end)`` from its first to its last that store a
    voxel, ``(0, 0)`` for a slice that stores none; from every scanline's first stored voxel
    (``voxel_offsets``, ``nk * nj + 1`` of them, the total last). int32, shape ``(nk, 2)``.

    Most of a head's or a phantom's slices hold nothing in their first and last rows (the
    256^3 phantom's slices store voxels in 39 % of their scanlines): the compositing kernel
    takes no work-item's band through a slice's empty rows, where it would seek and walk
    their runs only to find them transparent.
    """
    stored = np.diff(np.asarray(voxel_offsets, np.int64)).reshape(nk, nj) > 0
    any_stored = stored.any(axis=1)
    first = np.argmax(stored, axis=1)
    end = nj - np.argmax(stored[:, ::-1], axis=1)
    return np.where(any_stored[:, None], np.stack([first, end], axis=1), 0).astype(np.int32)


def row_extents(run_lengths, run_offsets, voxel_offsets, ni: int, nj: int,
                nk: int) -> np.ndarray:
    """Per slice and per :data:`EXTENT_SCANLINES` of its scanlines, the voxels ``[lo, hi)``
    along i from the first to the last stored one, ``(ni, 0)`` where none is; from every
    scanline's first run and first stored voxel (``run_offsets``, ``voxel_offsets``:
    ``nk * nj + 1`` each, the totals last). uint16, shape ``(nk, ceil(nj / EXTENT_SCANLINES),
    2)``.

    A scanline's first stored voxel lies past its leading transparent run, its last before
    its trailing one; a transparent run over :data:`MAX_RUN` continues past the empty stored
    run that splits it. So the extents take a few steps over the scanlines, not a pass over
    the runs.
    """
    runs = np.asarray(run_lengths)
    run_offsets = np.asarray(run_offsets, np.int64)
    stored = np.diff(np.asarray(voxel_offsets, np.int64)) > 0
    lines = np.flatnonzero(stored)

    def edge_run(first_entry, step):
        """Each stored scanline's transparent run at one edge, from its entry there inward."""
        length = np.zeros(lines.size, np.int64)
        pending, at = np.arange(lines.size), first_entry[lines]
        while pending.size:  # a stored run lies beside each edge of such a scanline
            length[pending] += runs[at]
            split = runs[at + step] == 0
            pending, at = pending[split], at[split] + 2 * step
        return length

    lo = np.full(stored.size, ni, np.int64)
    hi = np.zeros(stored.size, np.int64)
    lo[lines] = edge_run(run_offsets[:-1], 1)
    hi[lines] = ni - edge_run(run_offsets[1:] - 1, -1)
    groups = -(-nj // EXTENT_SCANLINES)
    pad = groups * EXTENT_SCANLINES - nj
    lo = np.pad(lo.reshape(nk, nj), ((0, 0), (0, pad)), constant_values=ni)
    hi = np.pad(hi.reshape(nk, nj), ((0, 0), (0, pad)), constant_values=0)
    return np.stack([lo.reshape(nk, groups, EXTENT_SCANLINES).min(axis=2),
                     hi.reshape(nk, groups, EXTENT_SCANLINES).max(axis=2)],
                    axis=2).astype(np.uint16)


def split_runs(lengths) -> tuple[np.ndarray, np.ndarray]:
    """Run lengths as bytes: each run over :data:`MAX_RUN` becomes ``MAX_RUN, 0, MAX_RUN, 0,
    ..., rest`` (the zero-length runs are of the other kind, so the alternation holds).
    Returns the uint8 entries and, per run, how many entries it became."""
    lengths = np.asarray(lengths, dtype=np.int64)
    splits = np.maximum(lengths - 1, 0) // MAX_RUN
    entries = 1 + 2 * splits
    first = np.cumsum(entries) - entries
    run = np.repeat(np.arange(lengths.size), entries)
    rank = np.arange(run.size) - first[run]
    last = rank == entries[run] - 1
    values = np.where(last, lengths[run] - MAX_RUN * splits[run], np.where(rank % 2 == 0, MAX_RUN, 0))
    return values.astype(np.uint8), entries
