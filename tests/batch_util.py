"""Helpers of the batch tests: a tiny volume on disk and job files written as TOML text."""

from pathlib import Path

import numpy as np

from shearwarp_cl import demo_volume


def tiny_volume(folder: Path, size: int = 20, name: str = "tiny.npy") -> Path:
    """The demo head phantom at ``size``^3 as a .npy file (CT-like values, for ct-bone)."""
    path = Path(folder) / name
    np.save(path, demo_volume(size).data)
    return path


def toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def write_job(path: Path, renders, defaults=None) -> Path:
    """Write a job file: ``defaults`` a dict, ``renders`` a list of dicts."""
    lines = []
    if defaults:
        lines.append("[defaults]")
        lines += [f"{k} = {toml_value(v)}" for k, v in defaults.items()]
    for render in renders:
        lines.append("[[render]]")
        lines += [f"{k} = {toml_value(v)}" for k, v in render.items()]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def orbit_render(name="spin", frames=4, **extra):
    """A small unshaded-by-default orbit render of tiny.npy into out/."""
    render = {"name": name, "volume": "tiny.npy", "preset": "ct-bone", "size": [24, 20],
              "orbit": {"frames": frames, "azimuth": [0, 360], "elevation": 10},
              "pattern": "out/{name}_{frame:03d}.png", "shading": False}
    render.update(extra)
    return render


def frame_files(folder: Path):
    return sorted(p.name for p in Path(folder).glob("*.png"))


def temporaries(folder: Path):
    return sorted(p.name for p in Path(folder).rglob(".*.tmp-*"))


def write_a_temporary_then_hang(chunk, write=True, device=None):
    """A stand-in for ``render_chunk`` in a worker process: frame 0's chunk comes back at once
    (one stand-in result); any other leaves the temporary file an interrupted atomic write
    would leave for its first frame, then hangs until the worker is ended."""
    import time

    first = Path(chunk.frames[0].path)
    if chunk.frames[0].frame == 0:
        return [{"frame": 0}]
    first.parent.mkdir(parents=True, exist_ok=True)
    (first.parent / f".{first.name}.tmp-test1234{first.suffix}").write_bytes(b"")
    while True:
        time.sleep(1)
