"""Job files: a TOML file of ``[defaults]`` and ``[[render]]`` tables, validated whole.

Every error in a job is found before anything renders and reported together, each prefixed
with its render's name and key (``render 'orbit': size: ...``), as one :class:`JobError`.

Relative paths in a job (``volume``, ``matrices``, ``pattern``, ``movie``, ``contact_sheet``)
are relative to the job file's folder (to the current folder for a job given as a dict without
``base``).
"""

from __future__ import annotations

import math
import numbers
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from ..classify import validate_precision, validate_thresholds
from ..errors import InputError
from ..factor import minify_threshold, validate_unit_depth
from ..io import IMAGE_EXTENSIONS, VOLUME_EXTENSIONS
from ..raycast import validate_raycast_options
from ..render import METHODS
from ..resample import upsampling_factors
from ..shading import Light, Shading
from ..transfer import TransferFunction, preset

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["JobError", "Job", "RenderSpec", "load_job", "parse_job", "RENDER_KEYS"]

#: Keys a ``[[render]]`` (or ``[defaults]``) table may hold, with what each is.
RENDER_KEYS = {
    "name": "the render's name (unique in the job; {name} in output patterns)",
    "volume": "volume file, relative to the job file",
    "raw_shape": "[nz, ny, nx] for a headerless raw volume",
    "raw_dtype": "uint8, uint16, int16 or float32 for a raw volume",
    "raw_byte_order": "little or big",
    "raw_offset": "header bytes to skip in a raw volume",
    "spacing": "[dz, dy, dx] in mm, overriding the file's",
    "preset": "transfer-function preset name",
    "opacity": "opacity points [[value, alpha], ...]",
    "color": "colour points [[value, gray or [r, g, b]], ...]",
    "gradient_opacity": "gradient-opacity points [[magnitude, factor], ...]",
    "transfer_keyframes": "[{frame, preset or opacity/color}, ...] interpolated between frames",
    "shading": "true, false or a table {ambient, diffuse, specular, shininess, two_sided, "
               "normal_bits, lights = [{direction, intensity}]}",
    "min_voxel_opacity": "0 ... 1", "max_ray_opacity": "0 ... 1",
    "method": "shear-warp or raycast", "raycast_step": "ray-cast step in voxels",
    "classification": "pre or post (ray caster)",
    "voxel_precision": "float32, float16, unorm8 or palette8",
    "slice_interpolation": "1, 2 or 4", "intermediate_scale": "1 or 2",
    "perspective_filter": "auto, bilinear or tent (perspective slices' resampling)",
    "perspective_unit_depth": "0 ... 1: where the perspective slice of scale 1 lies",
    "size": "[W, H] in pixels", "dtype": "uint8, uint16, float16 or float32 (file precision)",
    "background": "gray, [r, g, b] or [r, g, b, a] in [0, 1]",
    "view": "{azimuth, elevation, roll, zoom, fov}",
    "orbit": "{frames, azimuth = [from, to], elevation, roll, zoom, fov, endpoint}",
    "keyframes": "[{frame, azimuth, elevation, roll, zoom, fov}, ...]",
    "matrices": ".npy file of N 4x4 voxel-to-pixel matrices",
    "pattern": "frame files, e.g. \"out/{name}_{frame:04d}.png\"",
    "movie": "movie file (.mp4, .mkv, .webm, .mov, .avi; needs the 'movie' extra)",
    "fps": "movie frames per second", "contact_sheet": "contact-sheet image file",
}

_PATH_KEYS = ("view", "orbit", "keyframes", "matrices")
MOVIE_EXTENSIONS = (".mp4", ".mkv", ".webm", ".mov", ".avi")
#: File precision -> save_image bit depth, and the formats that store it.
DTYPES = {"uint8": (8, (".png", ".tif", ".tiff")), "uint16": (16, (".png", ".tif", ".tiff")),
          "float16": (16, (".exr",)), "float32": (32, (".exr", ".tif", ".tiff"))}
_SHADING_KEYS = ("ambient", "diffuse", "specular", "shininess", "two_sided", "normal_bits",
                 "lights")


class JobError(InputError):
    """A job file with one or more errors; ``errors`` lists them, one line each."""

    def __init__(self, source, errors):
        self.errors = list(errors)
        lines = "\n".join(f"  {e}" for e in self.errors)
        super().__init__(f"{source}: {len(self.errors)} error(s) in the job, nothing rendered:\n"
                         f"{lines}")


@dataclass
class RenderSpec:
    """One ``[[render]]`` after validation: everything resolved, nothing loaded."""

    name: str
    volume: Path
    reader: dict                    # load_volume keyword arguments (raw options)
    spacing: tuple | None
    transfer: TransferFunction      # the transfer function of frames without keyframes
    transfer_name: str
    transfer_keyframes: list        # [(frame, TransferFunction)], sorted; empty when constant
    shading: Shading | None
    knobs: dict                     # Renderer keyword arguments besides the above
    size: tuple
    bit_depth: int
    background: tuple
    path_kind: str                  # view, orbit, keyframes or matrices
    path: dict                      # the validated path parameters (see paths.py)
    pattern: str                    # absolute pattern with {name} already substituted
    movie: Path | None
    fps: float
    contact_sheet: Path | None

    def frame_path(self, frame: int) -> Path:
        return Path(self.pattern.format(frame=frame, name=self.name))


@dataclass
class Job:
    source: str
    base: Path
    renders: list = field(default_factory=list)


def load_job(path) -> Job:
    """Read and validate a TOML job file; raise :class:`JobError` listing every error."""
    p = Path(os.fsdecode(path))
    if not p.is_file():
        raise InputError(f"{p}: job file not found" + (" (it is a directory)" if p.is_dir() else
                                                        "; give the path of a .toml job file"))
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{p}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read the job file ({exc.strerror or exc})") from None
    return parse_job(data, base=p.resolve().parent, source=str(p))


def parse_job(data: dict, base=None, source="job") -> Job:
    """Validate a job given as the dict TOML would give; see :func:`load_job`."""
    base = Path.cwd() if base is None else Path(base)
    errors: list[str] = []
    if not isinstance(data, dict):
        raise JobError(source, [f"the job must be a table, not {type(data).__name__}"])
    for key in data:
        if key not in ("defaults", "render"):
            errors.append(f"{key}: unknown top-level key; a job has a [defaults] table and "
                          "[[render]] tables")
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        errors.append("defaults: must be a table ([defaults])")
        defaults = {}
    renders = data.get("render", [])
    if not isinstance(renders, list) or not all(isinstance(r, dict) for r in renders):
        errors.append("render: must be an array of tables ([[render]])")
        renders = []
    if not renders and not errors:
        errors.append("the job has no [[render]] table; add one with a name, volume, "
                      "camera path and pattern")
    for key in defaults:
        if key not in RENDER_KEYS or key == "name":
            errors.append(f"defaults: {key}: unknown key; known keys: "
                          f"{', '.join(k for k in RENDER_KEYS if k != 'name')}")
    job = Job(source=source, base=base)
    names = set()
    for i, table in enumerate(renders):
        merged = {**defaults, **table}
        name = merged.get("name")
        if not isinstance(name, str) or not name or any(c in name for c in "/\\\0{}"):
            label = f"render #{i + 1}"
            errors.append(f"{label}: name: needs a name, a non-empty string without slashes or braces")
            name = f"#{i + 1}"
        else:
            label = f"render '{name}'"
            if name in names:
                errors.append(f"{label}: name: used by another render; names must be unique")
            names.add(name)
        spec = _parse_render(merged, name, base, lambda msg, label=label: errors.append(
            f"{label}: {msg}"))
        if spec is not None:
            job.renders.append(spec)
    if not errors:
        _check_outputs_distinct(job, errors)
    if errors:
        raise JobError(source, errors)
    return job


def _number(value, key, err, *, minimum=None, positive=False, integer=False):
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        err(f"{key}: must be a finite number, got {value!r}")
        return None
    if integer and value != int(value):
        err(f"{key}: must be a whole number, got {value!r}")
        return None
    if positive and value <= 0:
        err(f"{key}: must be positive, got {value!r}")
        return None
    if minimum is not None and value < minimum:
        err(f"{key}: must be at least {minimum}, got {value!r}")
        return None
    return int(value) if integer else float(value)


def _resolve(base: Path, value) -> Path:
    p = Path(os.path.expanduser(value))
    return Path(os.path.normpath(p if p.is_absolute() else base / p))


def _transfer(table, key, err, *, allow_none=False):
    """A TransferFunction from ``preset`` or ``opacity``/``color``/``gradient_opacity``."""
    has_points = any(k in table for k in ("opacity", "color", "gradient_opacity"))
    if "preset" in table:
        if has_points:
            err(f"{key}preset: give a preset or opacity/color points, not both")
            return None, None
        try:
            return preset(table["preset"]), str(table["preset"])
        except InputError as exc:
            err(f"{key}preset: {exc}")
            return None, None
    if "opacity" in table:
        try:
            return TransferFunction(_pairs(table["opacity"]),
                                    color=_pairs(table.get("color")),
                                    gradient_opacity=_pairs(table.get("gradient_opacity"))), "custom"
        except InputError as exc:
            err(f"{key}{exc}")
            return None, None
    if has_points:
        err(f"{key}color: needs opacity points too (a preset brings its own colours)")
    elif not allow_none:
        err(f"{key}preset: no transfer function; give preset = \"ct-bone\" (see "
            "`shearwarp-cl presets`) or opacity = [[value, alpha], ...]")
    return None, None


def _pairs(points):
    """TOML arrays ``[[v, a], [v, [r, g, b]]]`` -> lists of tuples (TransferFunction checks)."""
    if points is None:
        return None
    if not isinstance(points, list):
        return points
    return [tuple(p) if isinstance(p, list) and len(p) == 2 else p for p in points]


def _shading(value, err):
    if value is True or value is None:
        return Shading()
    if value is False:
        return None
    if not isinstance(value, dict):
        err(f"shading: must be true, false or a table, got {value!r}")
        return None
    unknown = [k for k in value if k not in _SHADING_KEYS]
    if unknown:
        err(f"shading: unknown key(s) {', '.join(unknown)}; known: {', '.join(_SHADING_KEYS)}")
        return None
    params = dict(value)
    try:
        if "lights" in params:
            lights = params["lights"]
            if not isinstance(lights, list) or not all(isinstance(x, dict) for x in lights):
                err("shading: lights: must be an array of tables [{direction = [x, y, z], "
                    "intensity = 1}]")
                return None
            params["lights"] = tuple(Light(**{k: tuple(v) if k == "direction" and
                                              isinstance(v, list) else v
                                              for k, v in light.items()}) for light in lights)
        return Shading(**params)
    except (InputError, TypeError) as exc:
        err(f"shading: {exc}")
        return None


def _knobs(t: dict, e) -> dict:
    """The Renderer knobs of a render table, each checked by the renderer's own validator."""
    knobs = {key: t[key] for key in ("min_voxel_opacity", "max_ray_opacity", "method",
                                     "raycast_step", "voxel_precision", "slice_interpolation",
                                     "intermediate_scale", "perspective_filter",
                                     "perspective_unit_depth") if key in t}
    if "classification" in t:
        knobs["raycast_classification"] = t["classification"]
    checks = [
        (("min_voxel_opacity", "max_ray_opacity"),
         lambda: validate_thresholds(knobs.get("min_voxel_opacity", 0.05),
                                     knobs.get("max_ray_opacity", 0.95))),
        (("raycast_step", "classification"),
         lambda: validate_raycast_options(knobs.get("raycast_step", 0.5),
                                          knobs.get("raycast_classification", "pre"))),
        (("voxel_precision",), lambda: validate_precision(knobs.get("voxel_precision",
                                                                    "float32"))),
        (("slice_interpolation", "intermediate_scale"),
         lambda: upsampling_factors(2, knobs.get("slice_interpolation", 1),
                                    knobs.get("intermediate_scale", 1))),
        (("perspective_filter",), lambda: minify_threshold(knobs["perspective_filter"])),
        (("perspective_unit_depth",),
         lambda: validate_unit_depth(knobs["perspective_unit_depth"], "perspective_unit_depth")),
    ]
    for keys, check in checks:
        if any(k in t for k in keys):
            try:
                check()
            except InputError as exc:
                e(f"{'/'.join(k for k in keys if k in t)}: {exc}")
    if "method" in knobs and knobs["method"] not in METHODS:
        e(f"method: {knobs['method']!r} is not one of {', '.join(METHODS)}")
    perspective = [key for key in ("perspective_filter", "perspective_unit_depth") if key in t]
    if perspective and knobs.get("method") == "raycast":
        e(f"{'/'.join(perspective)}: shear-warp knobs, which the ray caster does not take; "
          "drop them or use method = \"shear-warp\"")
    for key in ("slice_interpolation", "intermediate_scale"):
        if isinstance(knobs.get(key), bool):
            e(f"{key}: must be a whole number, not {knobs[key]!r}")
    return knobs


def _parse_render(t: dict, name: str, base: Path, err) -> RenderSpec | None:
    n_errors = [0]

    def e(msg):
        n_errors[0] += 1
        err(msg)

    for key in t:
        if key not in RENDER_KEYS:
            e(f"{key}: unknown key; known keys: {', '.join(RENDER_KEYS)}")

    # -- volume ---------------------------------------------------------------------------
    volume = None
    if not isinstance(t.get("volume"), str):
        e("volume: needs the volume file, a path relative to the job file")
    else:
        volume = _resolve(base, t["volume"])
        name_lower = volume.name.lower()
        if not any(name_lower.endswith(x) for x in VOLUME_EXTENSIONS):
            e(f"volume: {t['volume']!r} has no volume extension ({' '.join(VOLUME_EXTENSIONS)})")
        elif not volume.is_file():
            e(f"volume: {volume} does not exist (paths are relative to the job file's folder, "
              f"{base})")
    reader = {}
    if "raw_shape" in t:
        shape = t["raw_shape"]
        if not (isinstance(shape, list) and len(shape) == 3 and
                all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shape)):
            e(f"raw_shape: must be three positive integers [nz, ny, nx], got {shape!r}")
        else:
            reader["raw_shape"] = tuple(shape)
        if "raw_dtype" not in t:
            e("raw_dtype: a raw volume (raw_shape) needs raw_dtype: uint8, uint16, int16 or "
              "float32")
    for key in ("raw_dtype", "raw_byte_order", "raw_offset"):
        if key in t:
            if "raw_shape" not in t:
                e(f"{key}: only for raw volumes; give raw_shape too")
            else:
                reader[key] = t[key]
    spacing = None
    if "spacing" in t:
        s = t["spacing"]
        if not (isinstance(s, list) and len(s) == 3):
            e(f"spacing: must be [dz, dy, dx] in mm, got {s!r}")
        else:
            values = [_number(v, "spacing", e, positive=True) for v in s]
            spacing = tuple(values) if None not in values else None

    # -- classification and knobs ---------------------------------------------------------
    transfer, transfer_name = _transfer(t, "", e, allow_none="transfer_keyframes" in t)
    keyframes = []
    if "transfer_keyframes" in t:
        kf = t["transfer_keyframes"]
        if not isinstance(kf, list) or not kf or not all(isinstance(k, dict) for k in kf):
            e("transfer_keyframes: must be a non-empty array of tables "
              "[{frame = 0, preset = ...}, {frame = 35, opacity = [...]}]")
        else:
            for j, k in enumerate(kf):
                key = f"transfer_keyframes[{j}]."
                unknown = [x for x in k if x not in ("frame", "preset", "opacity", "color",
                                                     "gradient_opacity")]
                if unknown:
                    e(f"{key}{unknown[0]}: unknown key; a transfer keyframe has frame and "
                      "preset or opacity/color/gradient_opacity")
                frame = _number(k.get("frame"), key + "frame", e, minimum=0, integer=True)
                tf, _ = _transfer(k, key, e)
                if frame is not None and tf is not None:
                    keyframes.append((frame, tf))
            frames = [f for f, _ in keyframes]
            if len(keyframes) == len(kf) and any(b <= a for a, b in zip(frames, frames[1:])):
                e("transfer_keyframes: frames must be strictly increasing")
            if transfer is None and keyframes:
                transfer, transfer_name = keyframes[0][1], "keyframes"
    shading = _shading(t.get("shading", True), e)
    knobs = _knobs(t, e)
    size = (512, 512)
    if "size" in t:
        s = t["size"]
        if not (isinstance(s, list) and len(s) == 2 and all(
                isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 16384 for v in s)):
            e(f"size: must be [W, H], two whole numbers of pixels from 1 to 16384, got {s!r}")
        else:
            size = tuple(s)
    background = (0.0, 0.0, 0.0, 0.0)
    if "background" in t:
        b = t["background"]
        b = [b] if isinstance(b, (int, float)) and not isinstance(b, bool) else b
        if not (isinstance(b, list) and len(b) in (1, 3, 4) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1
                for v in b)):
            e(f"background: must be gray, [r, g, b] or [r, g, b, a] in [0, 1], got {t['background']!r}")
        else:
            b = [float(v) for v in b]
            background = (tuple(b * 3) + (1.0,) if len(b) == 1 else
                          tuple(b) + (1.0,) if len(b) == 3 else tuple(b))

    # -- camera path ----------------------------------------------------------------------
    from .paths import validate_path

    present = [k for k in _PATH_KEYS if k in t]
    path_kind, path = None, None
    if len(present) != 1:
        e("view: needs exactly one camera path: view, orbit, keyframes or matrices"
          + (f" (got {', '.join(present)})" if present else ""))
    else:
        path_kind = present[0]
        path = validate_path(path_kind, t[path_kind], base, lambda m: e(f"{path_kind}: {m}"))
    if keyframes and path is not None and keyframes[-1][0] >= path["frames"]:
        e(f"transfer_keyframes: frame {keyframes[-1][0]} is beyond the path's last frame "
          f"({path['frames'] - 1})")

    # -- outputs --------------------------------------------------------------------------
    bit_depth, pattern = None, None
    if not isinstance(t.get("pattern"), str):
        e("pattern: needs the frame file pattern, e.g. \"out/{name}_{frame:04d}.png\"")
    else:
        raw = t["pattern"]
        try:
            first = raw.format(name=name, frame=0)
            second = raw.format(name=name, frame=1)
        except (KeyError, IndexError, ValueError) as exc:
            e(f"pattern: {raw!r} is not a valid pattern ({exc!r}); use {{name}} and "
              "{frame} or {frame:04d}")
        else:
            ext = "".join(Path(first).suffixes[-1:]).lower()
            if ext not in IMAGE_EXTENSIONS:
                e(f"pattern: {raw!r}: frames must be {' '.join(IMAGE_EXTENSIONS)}")
            elif first == second and path is not None and path["frames"] > 1:
                e(f"pattern: {raw!r} has no {{frame}}; every frame would overwrite the last")
            else:
                pattern = str(_resolve(base, raw.replace("{name}", name)))
                dtype = t.get("dtype")
                if dtype is None:
                    bit_depth = {".png": 8, ".exr": 16}.get(ext, 16)
                elif dtype not in DTYPES:
                    e(f"dtype: {dtype!r} is not one of {', '.join(DTYPES)}")
                elif ext not in DTYPES[dtype][1]:
                    e(f"dtype: {dtype} cannot be stored in {ext} files; use "
                      f"{' or '.join(DTYPES[dtype][1])} frames, or another dtype")
                else:
                    bit_depth = DTYPES[dtype][0]
    movie = None
    if "movie" in t:
        if not isinstance(t["movie"], str) or not t["movie"].lower().endswith(MOVIE_EXTENSIONS):
            e(f"movie: {t['movie']!r} must be a file name ending {' '.join(MOVIE_EXTENSIONS)}")
        else:
            movie = _resolve(base, t["movie"].replace("{name}", name))
            from .outputs import movie_available
            if not movie_available():
                e("movie: needs imageio-ffmpeg; install the extra: pip install "
                  "'shearwarp-cl[movie]' (or drop movie from the job)")
    fps = 24.0
    if "fps" in t:
        fps = _number(t["fps"], "fps", e, positive=True) or fps
    sheet = None
    if "contact_sheet" in t:
        value = t["contact_sheet"]
        if not isinstance(value, str) or not value.lower().endswith(IMAGE_EXTENSIONS):
            e(f"contact_sheet: {value!r} must be an image file ({' '.join(IMAGE_EXTENSIONS)})")
        else:
            sheet = _resolve(base, value.replace("{name}", name))
    if n_errors[0]:
        return None
    return RenderSpec(name=name, volume=volume, reader=reader, spacing=spacing,
                      transfer=transfer, transfer_name=transfer_name,
                      transfer_keyframes=keyframes, shading=shading, knobs=knobs, size=size,
                      bit_depth=bit_depth, background=background, path_kind=path_kind,
                      path=path, pattern=pattern, movie=movie, fps=fps, contact_sheet=sheet)


def _check_outputs_distinct(job: Job, errors: list) -> None:
    seen = {}
    for spec in job.renders:
        outputs = [spec.frame_path(f) for f in range(spec.path["frames"])]
        outputs += [p for p in (spec.movie, spec.contact_sheet) if p is not None]
        for p in outputs:
            key = os.path.normpath(p)
            if key in seen and seen[key] != spec.name:
                errors.append(f"render '{spec.name}': pattern: writes {p}, which render "
                              f"'{seen[key]}' writes too; give each render its own files")
                break
            seen[key] = spec.name
        if spec.contact_sheet is not None and os.path.normpath(spec.contact_sheet) in {
                os.path.normpath(spec.frame_path(f)) for f in range(spec.path["frames"])}:
            errors.append(f"render '{spec.name}': contact_sheet: is one of the frame files")
