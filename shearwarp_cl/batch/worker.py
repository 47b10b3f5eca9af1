"""What runs where the frames are rendered: the same code in the client process, in local
worker processes and on Dask workers, so every executor writes the same bytes.

A process keeps its loaded volumes and its :class:`~shearwarp_cl.render.Renderer` objects
between chunks (a few of each, least recently used dropped first), so a worker that receives
many chunks of one group classifies and encodes once.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..io import load_volume, save_image
from ..render import Renderer
from ..transfer import TransferFunction
from ..volume import Volume
from .manifest import file_sha256

__all__ = ["GroupSpec", "FrameTask", "Chunk", "render_chunk", "volume_for", "reserve_volumes",
           "make_renderer", "STATS"]

#: How many volumes and renderers a process keeps.
KEEP_VOLUMES = 2
KEEP_RENDERERS = 2

_LOCK = threading.RLock()        # kernels and queues are per process: one render at a time
_VOLUMES: OrderedDict = OrderedDict()
_RENDERERS: OrderedDict = OrderedDict()
#: Set while this process renders or writes a chunk.
BUSY = threading.Event()
#: Set when a SIGTERM arrived during a chunk: the process exits once the chunk has unwound.
STOP = threading.Event()
#: The frame file this process is writing, if any: an interrupted run removes the temporary
#: file it may leave (a signal's exception can land between the temporary's creation and the
#: code that would remove it: other threads, PoCL's among them, may take the signal).
WRITING: list = []
#: Counters of this process (for tests and the summary): volume loads, renderers built.
STATS = {"volume_loads": 0, "renderers": 0}


@dataclass(frozen=True)
class GroupSpec:
    """Frames that share a volume, a transfer function and every knob: one Renderer."""

    key: str
    volume_key: str
    volume: dict            # {"path", "reader", "spacing"}
    transfer: tuple         # TransferFunction.key
    shading: object         # Shading or None
    knobs: dict = field(hash=False)
    axes: tuple = ()        # principal axes the group's frames visit, encoded up front


@dataclass(frozen=True)
class FrameTask:
    render: str
    frame: int
    camera: object          # Camera
    size: tuple
    path: str
    bit_depth: int
    settings: str


@dataclass(frozen=True)
class Chunk:
    group: GroupSpec
    frames: tuple


def reserve_volumes(n: int) -> None:
    """Keep at least ``n`` volumes in this process (the planner, which loads every volume of
    a job, calls it so that rendering in this process loads none again)."""
    global KEEP_VOLUMES
    KEEP_VOLUMES = max(KEEP_VOLUMES, int(n))


def volume_for(key: str, spec: dict) -> Volume:
    """The volume of ``spec``, loaded once per process."""
    with _LOCK:
        if key in _VOLUMES:
            _VOLUMES.move_to_end(key)
            return _VOLUMES[key]
        volume = load_volume(spec["path"], **spec["reader"])
        if spec.get("spacing") is not None:
            volume = Volume(volume.data, spacing=tuple(spec["spacing"]), name=volume.name)
        STATS["volume_loads"] += 1
        _VOLUMES[key] = volume
        while len(_VOLUMES) > KEEP_VOLUMES:
            _VOLUMES.popitem(last=False)
        return volume


def make_renderer(volume, transfer_function, shading, knobs, device=None):
    """The renderer of one group.

    This is the seam for the octree renderer (issue 8): today a transfer function that changes
    along a path gives one group, hence one Renderer (one classification), per distinct
    function; a renderer that re-classifies cheaply per frame would take over here, with the
    planner (:func:`shearwarp_cl.batch.plan.transfer_groups`) putting those frames in one group.
    """
    return Renderer(volume, transfer_function, shading=shading, device=device, **knobs)


def _renderer(group: GroupSpec, device):
    key = (group.key, device)
    if key in _RENDERERS:
        _RENDERERS.move_to_end(key)
        return _RENDERERS[key]
    volume = volume_for(group.volume_key, group.volume)
    opacity, color, gradient = group.transfer
    tf = TransferFunction(list(opacity), color=list(color),
                          gradient_opacity=None if gradient is None else list(gradient))
    renderer = make_renderer(volume, tf, group.shading, group.knobs, device)
    if renderer.method == "shear-warp":
        for axis in group.axes:
            renderer.encoding(axis)
    STATS["renderers"] += 1
    _RENDERERS[key] = renderer
    while len(_RENDERERS) > KEEP_RENDERERS:
        _RENDERERS.popitem(last=False)
    return renderer


def built_structures(renderer) -> dict:
    """What ``renderer`` has built so far: encodings by axis and whether normals exist."""
    classified = renderer._classified
    return {"encodings": sorted(renderer.encoding_bytes),
            "classified": classified is not None,
            "normals": classified is not None and classified.normals is not None}


def render_chunk(chunk: Chunk, write: bool = True, device=None) -> list[dict]:
    """Render ``chunk``'s frames; write each (atomically) unless ``write`` is False, when the
    image itself comes back under ``"image"`` for the caller to write.

    Returns one dict per frame: ``render``, ``frame``, ``path``, ``settings``, ``device``,
    ``timings`` (ms), ``built`` and, when written, ``sha256`` and ``bytes``.
    """
    results = []
    with _LOCK:
        BUSY.set()
        try:
            return _render_frames(chunk, write, device, results)
        finally:
            BUSY.clear()
            if STOP.is_set():
                os._exit(128 + signal.SIGTERM)


class _Stopped(BaseException):
    """Raised by SIGTERM inside a chunk, so an atomic write in progress removes its
    temporary file before the process exits."""


def exit_on_sigterm() -> None:
    """Make SIGTERM end this (worker) process: at once when idle, else after the current
    frame has unwound (a write in progress is abandoned and its temporary file removed)."""
    def handler(signum, frame):
        if not BUSY.is_set():
            os._exit(128 + signum)
        STOP.set()
        raise _Stopped()
    signal.signal(signal.SIGTERM, handler)


def _render_frames(chunk: Chunk, write: bool, device, results: list) -> list:
    start = time.perf_counter()
    renderer = _renderer(chunk.group, device)
    setup_ms = (time.perf_counter() - start) * 1e3
    tasks = chunk.frames
    sizes = {tuple(task.size) for task in tasks}
    # One size (as a render's frames have): each frame is enqueued before the one ahead of it
    # is waited for, so the device works while this process writes the last image.
    images = (renderer.render_frames((task.camera for task in tasks), size=sizes.pop())
              if len(sizes) == 1 else (renderer.render(task.camera, size=task.size)
                                       for task in tasks))
    for task in tasks:
        start = time.perf_counter()
        image = next(images)
        render_ms = (time.perf_counter() - start) * 1e3
        timings = {k: v for k, v in renderer.timings.items() if k.endswith("_ms")}
        timings["render_ms"] = render_ms
        if setup_ms:
            timings["setup_ms"], setup_ms = setup_ms, 0.0
        result = {"render": task.render, "frame": task.frame, "path": task.path,
                  "settings": task.settings, "device": renderer.device_name,
                  "bit_depth": task.bit_depth, "built": built_structures(renderer),
                  "worker": f"{os.uname().nodename}:{os.getpid()}"}
        if write:
            start = time.perf_counter()
            WRITING[:] = [task.path]
            save_image(task.path, image, bit_depth=task.bit_depth)
            WRITING.clear()
            timings["write_ms"] = (time.perf_counter() - start) * 1e3
            result.update(_checksum(task.path))
        else:
            result["image"] = np.ascontiguousarray(image)
        result["timings"] = timings
        results.append(result)
    return results


def write_gathered(result: dict) -> dict:
    """Write a frame a worker sent back (``--gather``); fill in its checksum and size."""
    start = time.perf_counter()
    save_image(result["path"], result.pop("image"), bit_depth=result["bit_depth"])
    result["timings"]["write_ms"] = (time.perf_counter() - start) * 1e3
    result.update(_checksum(result["path"]))
    return result


def _checksum(path) -> dict:
    try:
        return {"sha256": file_sha256(path), "bytes": os.path.getsize(path)}
    except OSError as exc:
        raise InputError(f"{path}: cannot read back the frame just written "
                         f"({exc.strerror or exc}); was its folder removed?") from None
