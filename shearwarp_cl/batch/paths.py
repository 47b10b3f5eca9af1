"""Camera paths and transfer-function keyframes: what each frame of a render sees.

A path is validated once (:func:`validate_path`, collecting errors) and then expanded to one
:class:`~shearwarp_cl.camera.Camera` per frame (:func:`cameras`):

- ``view = {azimuth, elevation, roll, zoom}``: one frame.
- ``orbit = {frames, azimuth = [from, to], elevation, roll, zoom, endpoint}``: any angle or the
  zoom may be a number or ``[from, to]``, stepped linearly over the frames. ``endpoint``
  (default: false when ``to - from`` is a whole number of turns, so a 360° loop does not repeat
  its first frame, else true) says whether the last frame sits on ``to``.
- ``keyframes = [{frame, azimuth, elevation, roll, zoom}, ...]``: linear between keyframes; a
  keyframe that omits a key keeps the previous keyframe's value; frames before the first
  keyframe hold it. The path has ``last frame + 1`` frames.
- ``matrices = "views.npy"``: an ``[N, 4, 4]`` array of voxel-index-to-pixel matrices
  (:meth:`Camera.from_matrix`), one frame each.

``fov`` (vertical field of view in degrees, 0 <= fov < 180; default 0, parallel) takes a
perspective camera (:meth:`Camera.orbit`); like the angles it may be ``[from, to]`` in an orbit
and is interpolated between keyframes.

Transfer-function keyframes blend the two neighbouring functions exactly: both are piecewise
linear, so on the union of their control values the blend ``(1 - t) f0 + t f1`` is piecewise
linear too, and it is what :func:`blend_transfer` returns.
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..transfer import TransferFunction

__all__ = ["validate_path", "cameras", "transfer_at", "blend_transfer"]

#: A frame's camera parameters, in :meth:`Camera.orbit`'s argument order.
_ANGLES = ("azimuth", "elevation", "roll", "zoom", "fov")
_DEFAULT = {"azimuth": 0.0, "elevation": 0.0, "roll": 0.0, "zoom": 1.0, "fov": 0.0}


def _real(v):
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def _check_fov(value, err):
    values = value if isinstance(value, list) else [value]
    if any(_real(v) and not 0.0 <= v < 180.0 for v in values):
        err(f"fov: {value!r} must be a field of view in degrees, 0 <= fov < 180 (0: parallel)")


def _check_zoom(value, err, key="zoom"):
    values = value if isinstance(value, list) else [value]
    if any(_real(v) and v <= 0 for v in values):
        err(f"{key}: {value!r} must be positive (1 fits the volume to the image)")


def validate_path(kind: str, value, base: Path, err) -> dict | None:
    """Check a camera path's table; return ``{"frames": n, ...}`` or None after ``err(msg)``."""
    before = [0]

    def e(msg):
        before[0] += 1
        err(msg)

    if kind == "matrices":
        if not isinstance(value, str) or not value.lower().endswith(".npy"):
            e(f"{value!r} must be a .npy file of [N, 4, 4] matrices")
            return None
        p = Path(os.path.expanduser(value))
        p = p if p.is_absolute() else base / p
        try:
            m = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            e(f"cannot read {p} ({getattr(exc, 'strerror', None) or exc})")
            return None
        if m.ndim == 2:
            m = m[np.newaxis]
        if m.ndim != 3 or m.shape[1:] != (4, 4) or m.shape[0] == 0:
            e(f"{p} has shape {m.shape}; it must be [N, 4, 4] (one 4x4 matrix a frame)")
            return None
        for i, matrix in enumerate(m):
            try:
                Camera.from_matrix(matrix)
            except InputError as exc:
                e(f"matrix {i} of {p}: {exc}")
                return None
        return {"frames": int(m.shape[0]), "matrices": np.array(m, dtype=np.float64),
                "file": str(p)}

    if kind == "keyframes":
        if not isinstance(value, list) or not value or not all(isinstance(k, dict) for k in value):
            e("must be a non-empty array of tables [{frame = 0, azimuth = 0}, ...]")
            return None
        rows, frames = [], []
        current = dict(_DEFAULT)
        for j, k in enumerate(value):
            unknown = [x for x in k if x not in ("frame",) + _ANGLES]
            if unknown:
                e(f"[{j}].{unknown[0]}: unknown key; a keyframe has frame, azimuth, elevation, "
                  "roll, zoom, fov")
            frame = k.get("frame")
            if not (isinstance(frame, int) and not isinstance(frame, bool) and frame >= 0):
                e(f"[{j}].frame: must be a whole number >= 0, got {frame!r}")
                continue
            for key in _ANGLES:
                if key in k:
                    if not _real(k[key]):
                        e(f"[{j}].{key}: must be a finite number, got {k[key]!r}")
                    else:
                        current[key] = float(k[key])
            _check_zoom(current["zoom"], lambda m, j=j: e(f"[{j}].{m}"))
            _check_fov(current["fov"], lambda m, j=j: e(f"[{j}].{m}"))
            frames.append(frame)
            rows.append([current[key] for key in _ANGLES])
        if any(b <= a for a, b in zip(frames, frames[1:])):
            e("frame numbers must be strictly increasing")
        if before[0]:
            return None
        return {"frames": frames[-1] + 1, "key_frames": frames, "values": rows}

    if not isinstance(value, dict):
        e("must be a table, e.g. {azimuth = 30, elevation = 20}")
        return None
    allowed = _ANGLES + (("frames", "endpoint") if kind == "orbit" else ())
    for key in value:
        if key not in allowed:
            e(f"{key}: unknown key; {kind} has {', '.join(allowed)}")
    params = {}
    for key in _ANGLES:
        v = value.get(key, _DEFAULT[key])
        if kind == "orbit" and isinstance(v, list):
            if len(v) != 2 or not all(_real(x) for x in v):
                e(f"{key}: must be a number or [from, to], got {v!r}")
                continue
            params[key] = (float(v[0]), float(v[1]))
        elif not _real(v):
            e(f"{key}: must be a finite number" + (" or [from, to]" if kind == "orbit" else "")
              + f", got {v!r}")
            continue
        else:
            params[key] = (float(v), float(v))
        if key == "zoom":
            _check_zoom(v, e)
        if key == "fov":
            _check_fov(v, e)
    frames = 1
    if kind == "orbit":
        frames = value.get("frames")
        if not (isinstance(frames, int) and not isinstance(frames, bool) and frames >= 1):
            e(f"frames: must be a whole number >= 1, got {frames!r}")
        endpoint = value.get("endpoint")
        if endpoint is not None and not isinstance(endpoint, bool):
            e(f"endpoint: must be true or false, got {endpoint!r}")
        if before[0]:
            return None
        if endpoint is None:
            turns = [(b - a) / 360.0 for key, (a, b) in params.items()
                     if key not in ("zoom", "fov")]
            endpoint = not any(t != 0 and t == int(t) for t in turns)
        params["endpoint"] = endpoint
    if before[0]:
        return None
    return {"frames": frames, **params}


def cameras(kind: str, path: dict) -> list[Camera]:
    """One camera per frame of a validated path."""
    n = path["frames"]
    if kind == "matrices":
        return [Camera.from_matrix(m) for m in path["matrices"]]
    if kind == "keyframes":
        frames = np.arange(n, dtype=np.float64)
        keys = np.asarray(path["key_frames"], dtype=np.float64)
        values = np.asarray(path["values"], dtype=np.float64)
        columns = [np.interp(frames, keys, values[:, c]) for c in range(len(_ANGLES))]
        return [Camera.orbit(*(float(col[f]) for col in columns)) for f in range(n)]
    steps = max(n - 1, 1) if path.get("endpoint", True) else n
    t = np.arange(n, dtype=np.float64) / steps
    columns = [a + (b - a) * t for a, b in (path[key] for key in _ANGLES)]
    return [Camera.orbit(*(float(col[f]) for col in columns)) for f in range(n)]


def blend_transfer(f0: TransferFunction, f1: TransferFunction, t: float) -> TransferFunction:
    """The transfer function ``(1 - t) f0 + t f1``, exact (see the module notes)."""
    if t <= 0.0:
        return f0
    if t >= 1.0:
        return f1

    def curve(points0, points1, rgb):
        x0 = np.array([p[0] for p in points0])
        x1 = np.array([p[0] for p in points1])
        y0 = np.array([p[1] for p in points0], dtype=np.float64).reshape(len(x0), -1)
        y1 = np.array([p[1] for p in points1], dtype=np.float64).reshape(len(x1), -1)
        xs = np.union1d(x0, x1)
        ys = np.stack([(1 - t) * np.interp(xs, x0, y0[:, c]) + t * np.interp(xs, x1, y1[:, c])
                       for c in range(y0.shape[1])], axis=1)
        ys = np.clip(ys, 0.0, 1.0)
        return [(float(x), tuple(map(float, y)) if rgb else float(y[0])) for x, y in zip(xs, ys)]

    no_gradient = ((0.0, 1.0),)
    g0, g1 = f0.gradient_opacity_points, f1.gradient_opacity_points
    gradient = None
    if g0 is not None or g1 is not None:
        gradient = curve(g0 or no_gradient, g1 or no_gradient, rgb=False)
    return TransferFunction(curve(f0.opacity_points, f1.opacity_points, rgb=False),
                            color=curve(f0.color_points, f1.color_points, rgb=True),
                            gradient_opacity=gradient)


def transfer_at(base: TransferFunction, keyframes: list, frame: int) -> TransferFunction:
    """The transfer function of ``frame``: ``base`` without keyframes, else the blend of the
    keyframes around it (held before the first and after the last)."""
    if not keyframes:
        return base
    if frame <= keyframes[0][0]:
        return keyframes[0][1]
    for (a, fa), (b, fb) in zip(keyframes, keyframes[1:]):
        if frame <= b:
            return blend_transfer(fa, fb, (frame - a) / (b - a))
    return keyframes[-1][1]
