"""Compositing straight from the raw volume: the ``SOURCE=1`` build of the compositing kernel.

The same kernel template, launch, buffers and frame record as :class:`~shearwarp_cl.composite.
Compositor`; only the voxel source differs: an :class:`~shearwarp_cl.source.OctreeSource`
(raw volume, normal codes, transfer-function tables, octree stretches) instead of a
run-length encoding.
"""

from __future__ import annotations

from .composite import Compositor
from .source import OctreeSource
from .tables import DeviceTables
from .volume import PERMUTATIONS

__all__ = ["SourceCompositor"]


class SourceCompositor(Compositor):
    """Composites frames of one principal ``axis`` from an :class:`OctreeSource`.

    Parameters
    ----------
    runtime : shearwarp_cl.device.Runtime
    source : OctreeSource
    axis : int
        Principal axis (0 = x, 1 = y, 2 = z).
    skip_runs, skip_opaque : bool
        As for :class:`~shearwarp_cl.composite.Compositor` (skip_runs: composite only over the
        stretches the octree left).
    tables : DeviceTables, optional
        The renderer's shade table; required when the source is shaded.
    rows_per_item : int, optional
        Intermediate scanlines a work-item (default: the runtime's,
        :meth:`~shearwarp_cl.device.Runtime.rows_per_item`).
    """

    def __init__(self, runtime, source: OctreeSource, axis: int, *, skip_runs=True,
                 skip_opaque=True, tables: DeviceTables | None = None, rows_per_item=None):
        self.source = source
        self.defines = source.defines
        self._version = source.version
        nz, ny, nx = source.shape
        ni = (nx, ny, nz)[PERMUTATIONS[axis][0]]
        self._setup(runtime, axis, ni, source.channels, source.shaded, source.buffers(axis),
                    tables, skip_runs=skip_runs, skip_opaque=skip_opaque, rows=rows_per_item,
                    **self.defines)

    @property
    def current(self) -> bool:
        """Whether this kernel variant still fits the source's transfer function (a change of
        channels or of gradient opacity needs another build)."""
        return self.defines == self.source.defines and self.channels == self.source.channels

    def refresh(self) -> None:
        """Bind the source's buffers for the current transfer function (building this axis's
        stretch list), if it changed since the last frame."""
        if self._version != self.source.version:
            self._bind_source(self.source.buffers(self.axis))
            self._version = self.source.version

    def composite(self, view, *, max_ray_opacity: float, frame=None, tables=None):
        self.refresh()
        return super().composite(view, max_ray_opacity=max_ray_opacity, frame=frame,
                                 tables=tables)
