"""The planner: from a validated job to groups of frames, each group one Renderer.

For every render it loads the volume (once per job), expands the camera path and the
transfer-function keyframes, hashes each frame's settings, asks the manifest which frames are
already done, and groups the rest by (volume, transfer function, knobs). A group lists the
principal axes its frames visit -- the only encodings that will be built -- and whether normals
are needed (only when shaded). :func:`describe` prints what will be built, the estimated memory
and the frame counts before anything renders.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..factor import factorize_view
from ..transfer import TransferFunction
from ..errors import InputError
from .job import Job, JobError, RenderSpec
from .manifest import Manifest, remove_stale_temporaries, settings_hash
from .paths import cameras, transfer_at
from .worker import Chunk, FrameTask, GroupSpec, reserve_volumes, volume_for

__all__ = ["Plan", "RenderPlan", "make_plan", "describe", "transfer_groups", "chunks"]


@dataclass
class Group:
    spec: GroupSpec
    transfer: TransferFunction
    frames: list            # FrameTask, to render
    estimate_bytes: int = 0


@dataclass
class RenderPlan:
    spec: RenderSpec
    manifest: Manifest
    volume: object
    tasks: list             # every FrameTask of the path, in order
    todo: list              # FrameTask still to render
    groups: list            # Group
    distinct_transfers: int = 1


@dataclass
class Plan:
    job: Job
    renders: list = field(default_factory=list)

    @property
    def frames(self) -> int:
        return sum(len(r.tasks) for r in self.renders)

    @property
    def todo(self) -> int:
        return sum(len(r.todo) for r in self.renders)

    @property
    def volume_loads(self) -> int:
        return len({id(r.volume) for r in self.renders})


def _volume_identity(spec: RenderSpec) -> dict:
    path = spec.volume.resolve()
    st = path.stat()
    return {"path": str(path), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns,
            "reader": {k: list(v) if isinstance(v, tuple) else v for k, v in spec.reader.items()},
            "spacing": None if spec.spacing is None else list(spec.spacing)}


def manifest_path(spec: RenderSpec) -> Path:
    """``NAME.manifest.jsonl`` in the folder of the render's first frame."""
    return spec.frame_path(0).parent / f"{spec.name}.manifest.jsonl"


def transfer_groups(spec: RenderSpec, n_frames: int) -> list[tuple[TransferFunction, list]]:
    """Frames by transfer function: ``[(tf, [frame, ...]), ...]``.

    Without keyframes one group; with them one group per distinct interpolated function (a
    Renderer, that is a classification, each). This is the seam where the octree renderer
    (issue 8), which re-classifies per frame without rebuilding, will put all frames of a
    render in one group.
    """
    groups: dict = {}
    for frame in range(n_frames):
        tf = transfer_at(spec.transfer, spec.transfer_keyframes, frame)
        groups.setdefault(tf.key, (tf, []))[1].append(frame)
    return list(groups.values())


def _estimate(volume, tf: TransferFunction, shading, knobs, axes, size) -> int:
    """Peak bytes of one group's Renderer: volume, gradients (transient), classified voxels,
    normals, the encodings (stored fraction from a strided sample), two images."""
    data = volume.data
    n = data.size
    stride = max(1, int(np.ceil((n / 2**18) ** (1 / 3))))
    sample = data[::stride, ::stride, ::stride]
    alpha, _ = tf.classify(sample)
    stored = float(np.mean(alpha > knobs.get("min_voxel_opacity", 0.05)))
    channels = tf.channels + 1
    total = volume.nbytes + n * channels * 4
    if shading is not None or tf.needs_gradient:
        total += n * 3 * 4
    if shading is not None:
        total += n * 2
    precision = knobs.get("voxel_precision", "float32")
    # a stored voxel's record: its channels at the precision, or palette8's index and opacity
    record = 2 if precision == "palette8" else channels * {"float32": 4, "float16": 2,
                                                             "unorm8": 1}[precision]
    factor = knobs.get("slice_interpolation", 1) * knobs.get("intermediate_scale", 1) ** 2
    per_axis = stored * n * factor * (record + (2 if shading else 0) + 4)
    total += int(per_axis * max(len(axes), 1 if knobs.get("method") == "raycast" else 0))
    total += 2 * size[0] * size[1] * 16
    return int(total)


def make_plan(job: Job, *, force: bool = False, tidy: bool = True) -> Plan:
    """Plan ``job``: load volumes, hash settings, consult manifests (skipped with ``force``).

    With ``tidy`` (a run) it also compacts the manifests and removes the temporary files a
    killed run left; without (``--check``) it changes no file."""
    plan = Plan(job=job)
    volumes, errors = {}, []
    reserve_volumes(len({(str(s.volume), str(s.reader), s.spacing) for s in job.renders}))
    for spec in job.renders:       # every volume first: a bad one fails before any render
        volume_spec = {"path": str(spec.volume), "reader": spec.reader, "spacing": spec.spacing}
        try:
            identity = _volume_identity(spec)
            volume_key = settings_hash({"volume": identity})
            volumes[spec.name] = (volume_spec, identity, volume_key,
                                  volume_for(volume_key, volume_spec))
        except (InputError, OSError) as exc:
            errors.append(f"render '{spec.name}': volume: {exc}")
    if errors:
        raise JobError(job.source, errors)
    for spec in job.renders:
        volume_spec, identity, volume_key, volume = volumes[spec.name]
        manifest = Manifest(manifest_path(spec))
        if tidy:
            manifest.compact()
        views = cameras(spec.path_kind, spec.path)
        shading = None if spec.shading is None else dataclasses.asdict(spec.shading)
        ext = "".join(spec.frame_path(0).suffixes[-1:]).lower()
        tasks, todo, axes_of = [], [], {}
        frame_tf = {}
        tf_groups = transfer_groups(spec, len(views))
        for tf, frames in tf_groups:
            for f in frames:
                frame_tf[f] = tf
        for frame, camera in enumerate(views):
            tf = frame_tf[frame]
            matrix = camera.matrix(volume.shape, volume.spacing, spec.size)
            axes_of[frame] = factorize_view(matrix, volume.shape, volume.spacing).axis
            settings = settings_hash({
                "version": __version__, "volume": identity, "transfer": tf.key,
                "shading": shading, "knobs": spec.knobs, "camera": matrix.tolist(),
                "size": list(spec.size), "bit_depth": spec.bit_depth, "format": ext,
                "background": list(spec.background)})
            path = spec.frame_path(frame)
            task = FrameTask(render=spec.name, frame=frame, camera=camera, size=spec.size,
                             path=str(path), bit_depth=spec.bit_depth, settings=settings)
            tasks.append(task)
            if tidy:
                remove_stale_temporaries(path)
            if force or not manifest.is_current(path, settings):
                todo.append(task)
        groups = []
        todo_frames = {t.frame for t in todo}
        knobs = dict(spec.knobs, background=spec.background)
        for tf, frames in tf_groups:
            frames = [tasks[f] for f in frames if f in todo_frames]
            if not frames:
                continue
            axes = () if spec.knobs.get("method") == "raycast" else tuple(
                sorted({axes_of[t.frame] for t in frames}))
            key = settings_hash({"volume": volume_key, "transfer": tf.key, "shading": shading,
                                 "knobs": knobs})
            group = GroupSpec(key=key, volume_key=volume_key, volume=volume_spec,
                              transfer=tf.key, shading=spec.shading, knobs=knobs, axes=axes)
            groups.append(Group(spec=group, transfer=tf, frames=frames,
                                estimate_bytes=_estimate(volume, tf, spec.shading, spec.knobs,
                                                         axes, spec.size)))
        plan.renders.append(RenderPlan(spec=spec, manifest=manifest, volume=volume, tasks=tasks,
                                       todo=todo, groups=groups,
                                       distinct_transfers=len(tf_groups)))
    return plan


def chunks(plan: Plan, chunk_size: int | None = None, workers: int = 1) -> list[Chunk]:
    """The plan's frames to render as chunks of one group each, in path order. Without
    ``chunk_size``, about four chunks per worker per group, at most 16 frames each."""
    out = []
    for render in plan.renders:
        for group in render.groups:
            n = len(group.frames)
            size = chunk_size or max(1, min(16, -(-n // (4 * max(workers, 1)))))
            for i in range(0, n, size):
                out.append(Chunk(group=group.spec, frames=tuple(group.frames[i:i + size])))
    return out


def _mb(n: int) -> str:
    return f"{n / 2**20:.0f} MB" if n >= 2**20 else f"{n / 2**10:.0f} kB"


def describe(plan: Plan, workers: int = 1) -> str:
    """The plan as text: per render, what will be built, estimated memory, frame counts."""
    lines = [f"plan: {len(plan.renders)} render(s), {plan.frames} frame(s): {plan.todo} to "
             f"render, {plan.frames - plan.todo} up to date; {plan.volume_loads} volume(s)"]
    peak = 0
    for r in plan.renders:
        s, v = r.spec, r.volume
        shape = "x".join(str(n) for n in v.shape[::-1])
        lines.append(f"  {s.name}: {s.volume.name} {shape} {v.dtype} ({_mb(v.nbytes)}), "
                     f"{s.transfer_name}, {'shaded' if s.shading else 'unshaded'}, "
                     f"{s.size[0]}x{s.size[1]}, {s.path_kind} of {len(r.tasks)} frame(s) -> "
                     f"{os.path.relpath(s.pattern)}; {len(r.todo)} to render")
        if r.distinct_transfers > 1:
            lines.append(f"    transfer function changes along the path: {r.distinct_transfers} "
                         "distinct functions, each classified by its own Renderer (the octree "
                         "renderer of issue 8 will take over)")
        for g in r.groups:
            post = s.knobs.get("raycast_classification") == "post"
            if s.knobs.get("method") == "raycast":
                built = (f"ray caster, {'post' if post else 'pre'}-classified, no encodings")
            else:
                built = "encode axis " + ", ".join("xyz"[a] for a in g.spec.axes)
            normals = "normals" if s.shading is not None else "no normals"
            if not (post and s.knobs.get("method") == "raycast"):
                normals = "classify, " + normals
            if len(r.groups) > 1:
                first, last = g.frames[0].frame, g.frames[-1].frame
                head = f"frames {first}-{last}" if first != last else f"frame {first}"
            else:
                head = f"{len(g.frames)} frame(s)"
            lines.append(f"    {head}: {normals}, {built}; est. {_mb(g.estimate_bytes)}")
            peak = max(peak, g.estimate_bytes)
        outputs = [str(p) for p in (s.movie, s.contact_sheet) if p is not None]
        if outputs:
            lines.append(f"    then: {', '.join(os.path.relpath(p) for p in outputs)}")
    if plan.todo:
        lines.append(f"  estimated peak memory: {_mb(peak)} per process x {workers} "
                     f"process(es)")
    return "\n".join(lines)
