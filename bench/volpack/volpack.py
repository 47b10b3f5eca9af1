"""VolPack 1.0 (Lacroute's shear-warp C library) as a timing baseline.

VolPack is driven by a small C program, ``volpack_harness.c`` next to this file, which this
module compiles (``gcc -O2 ... -lvolpack -lm``) into ``bench/volpack/build/`` (git-ignored; the
system temp dir if that is not writable) and recompiles when the ``.c`` is newer.  The library
is Debian's ``libvolpack1-dev`` (VolPack 1.0b3): ``ensure_volpack(install=True)`` runs apt-get.

Python use::

    from volpack import measure_volpack, ramp
    r = measure_volpack(data, spacing_zyx, ramp([(300, 0.0), (1000, 1.0)]),
                        [(300, (0.9, 0.75, 0.6)), (1000, (1.0, 0.94, 0.84))],   # RGB
                        azimuth=30, elevation=20, size=(512, 512))
    r["median_ms"], r["preprocess_s"]

Colour (``color_model``): VolPack shades through lookup tables indexed by the normal and mixes
up to 6 *materials* per voxel with weights looked up from a 1-byte voxel field.  A piecewise-
linear colour transfer function with control colours ``C_0 .. C_{K-1}`` is rendered exactly (up
to the 8-bit weight index) with K materials, material m lit with ambient ``a*C_m``, diffuse
``d*C_m`` and a white specular ``s``, and weights that are the hat functions of the value's
position along the control points (they sum to 1, so the specular stays white):
``shade = (a + d n.l) * colour(value) + s (n.h)^e`` -- this project's shading model.  A constant
colour needs one material and no weight field.  Gray renders VP_LUMINANCE byte images, RGB
(any control colour with unequal channels) VP_RGB byte images.

Data conversion (VolPack classifies through a lookup table indexed by the integer voxel value):

- ``uint8`` stays 8-bit; tables have 256 entries indexed by the value.
- other integer types (``int16`` CT in HU, ``uint16`` ...) become ``uint16`` codes by subtracting
  the minimum: ``code = value - data.min()``.  A table given as an *array* must then be indexed
  by the code, i.e. built over the shifted values -- ``table_for_shift(f, shift)`` does that
  from a function of the original value.
- floats are quantised to ``uint16`` over the data range: ``code = round((v - min) / step)``
  with ``step = (max - min) / 65535``; again an array table is indexed by the code
  (``table_for_shift(f, min, step=step)``).

Passing a *callable* (value in data units -> opacity) instead of an array avoids the
bookkeeping: ``measure_volpack`` evaluates it at every code's data value.  ``quantize(data)``
returns the codes and the :class:`Quantization` (``bits``, ``offset``, ``step``) it used.

Camera: the convention of ``shearwarp_cl/camera.py`` -- at azimuth = elevation = 0 the view
looks along +z with +x to the right and +y down the image; azimuth turns the volume about the
vertical axis, elevation about the horizontal one; the bounding-box diagonal in mm fits the
smaller image side.  Spacing is ``(dz, dy, dx)`` like the project (arrays are ``[z, y, x]``).

CLI::

    python bench/volpack/volpack.py VOLUME.nrrd|.nii.gz|.npy|phantom --ramp V0:A0,V1:A1,...
        [--azimuth A] [--elevation E] [--size W H] [--frames N] [--step DEG]
        [--shading on|off] [--mode rle|octree] [--out image.pgm] [--json] [--install]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

__all__ = [
    "VolPackUnavailable",
    "Quantization",
    "ColorModel",
    "color_model",
    "ensure_volpack",
    "volpack_status",
    "quantize",
    "table_for_shift",
    "table_for_codes",
    "ramp",
    "measure_volpack",
    "make_shell_phantom",
    "load_volume",
    "cpu_model",
    "device_string",
]

HERE = Path(__file__).resolve().parent
HARNESS_C = HERE / "volpack_harness.c"
HEADER = Path("/usr/include/volpack.h")
INSTALL_HINT = (
    "VolPack is not installed: run (as root) `apt-get update && apt-get install -y "
    "libvolpack1-dev` (Debian/Ubuntu package: header volpack.h, library -lvolpack), or call "
    "ensure_volpack(install=True) / pass --install"
)


class VolPackUnavailable(RuntimeError):
    """The VolPack library or header is missing, or the harness does not compile."""


# --------------------------------------------------------------------------------------------
# installation and build


def _library_present() -> bool:
    for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib", "/usr/local/lib"):
        if any(Path(d).glob("libvolpack.so*")) or (Path(d) / "libvolpack.a").exists():
            return True
    return False


def _debian_version() -> str | None:
    try:
        r = subprocess.run(
            ["dpkg-query", "-W", "-f=${Version}", "libvolpack1-dev"],
            capture_output=True, text=True, timeout=20,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


def volpack_status() -> dict:
    """What is installed: header, library, Debian package version, compiler."""
    return {
        "header": str(HEADER) if HEADER.exists() else None,
        "library": _library_present(),
        "debian_package": _debian_version(),
        "gcc": shutil.which("gcc"),
    }


def _install() -> None:
    if os.geteuid() != 0:
        raise VolPackUnavailable(INSTALL_HINT + " (installing needs root)")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", "libvolpack1-dev"]):
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if r.returncode != 0:
            raise VolPackUnavailable(f"`{' '.join(cmd)}` failed:\n{r.stderr[-2000:]}")


def _build_dir() -> Path:
    d = HERE / "build"
    try:
        d.mkdir(exist_ok=True)
        probe = d / ".write-test"
        probe.touch()
        probe.unlink()
        return d
    except OSError:
        d = Path(tempfile.gettempdir()) / "volpack_harness_build"
        d.mkdir(exist_ok=True)
        return d


def ensure_volpack(install: bool = False) -> Path:
    """Check VolPack is present (installing it with apt-get if ``install``) and return the
    path of a compiled harness, compiling it when missing or older than the ``.c``."""
    st = volpack_status()
    if st["header"] is None or not st["library"]:
        if not install:
            raise VolPackUnavailable(INSTALL_HINT)
        _install()
        st = volpack_status()
        if st["header"] is None or not st["library"]:
            raise VolPackUnavailable("apt-get reported success but volpack.h / libvolpack are missing")
    if st["gcc"] is None:
        raise VolPackUnavailable("gcc not found: install build-essential to compile the harness")
    exe = _build_dir() / "volpack_harness"
    if not exe.exists() or exe.stat().st_mtime < HARNESS_C.stat().st_mtime:
        tmp = exe.with_name(f"{exe.name}.{os.getpid()}.tmp")
        cmd = ["gcc", "-O2", "-Wall", "-o", str(tmp), str(HARNESS_C), "-lvolpack", "-lm"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            tmp.unlink(missing_ok=True)
            raise VolPackUnavailable(f"compiling the harness failed ({' '.join(cmd)}):\n{r.stderr}")
        os.replace(tmp, exe)
    return exe


# --------------------------------------------------------------------------------------------
# data conversion and tables


@dataclass(frozen=True)
class Quantization:
    """How the harness's integer codes map back to data values: ``value = offset + step*code``."""

    bits: int
    offset: float
    step: float

    @property
    def size(self) -> int:
        return 1 << self.bits

    def values(self) -> np.ndarray:
        """The data value of every code 0 .. 2**bits - 1 (float64)."""
        return self.offset + self.step * np.arange(self.size, dtype=np.float64)


def quantize(data: np.ndarray) -> tuple[np.ndarray, Quantization]:
    """Convert a volume to the harness's ``uint8`` / ``uint16`` codes (see the module notes)."""
    data = np.asarray(data)
    if data.ndim != 3:
        raise ValueError(f"volume must be 3-D [z, y, x]; got shape {data.shape}")
    if data.dtype == np.uint8:
        return np.ascontiguousarray(data), Quantization(8, 0.0, 1.0)
    if data.dtype == np.bool_:
        return np.ascontiguousarray(data.astype(np.uint8)), Quantization(8, 0.0, 1.0)
    if np.issubdtype(data.dtype, np.integer):
        lo, hi = int(data.min()), int(data.max())
        if hi - lo <= 65535:
            codes = (data.astype(np.int64) - lo).astype(np.uint16)
            return np.ascontiguousarray(codes), Quantization(16, float(lo), 1.0)
        data = data.astype(np.float64)  # too wide: quantise like a float
    if not np.issubdtype(data.dtype, np.floating):
        raise ValueError(f"unsupported volume dtype {data.dtype}")
    if not np.all(np.isfinite(data)):
        raise ValueError("volume contains NaN or Inf")
    lo, hi = float(data.min()), float(data.max())
    step = (hi - lo) / 65535.0 if hi > lo else 1.0
    codes = np.rint((data.astype(np.float64) - lo) / step).clip(0, 65535).astype(np.uint16)
    return np.ascontiguousarray(codes), Quantization(16, lo, step)


def table_for_shift(
    func: Callable[[np.ndarray], np.ndarray], shift: float, *, step: float = 1.0, size: int = 65536
) -> np.ndarray:
    """A float32 table over codes ``0 .. size-1`` whose entry ``c`` is ``func(shift + step*c)``,
    clipped to [0, 1]: the opacity (or gray) table for data that was shifted by ``shift``
    (``data.min()`` for integer data) and, for floats, scaled by ``step``."""
    values = float(shift) + float(step) * np.arange(int(size), dtype=np.float64)
    return np.clip(np.asarray(func(values), dtype=np.float64), 0.0, 1.0).astype(np.float32)


def table_for_codes(table, first_value: float, quant: Quantization) -> np.ndarray:
    """Re-index a lookup table over *data values* onto the harness's codes.

    ``table[i]`` holds the entry for data value ``first_value + i`` -- the layout of
    ``shearwarp_cl``'s ``TransferFunction.opacity_table(dtype)`` / ``color_table(dtype)``
    (``first_value`` 0 for uint8 and uint16, -32768 for int16).  Returns the float32 table of
    ``quant.size`` entries whose entry ``c`` is the one for value ``quant.offset + quant.step*c``
    (nearest table entry, clamped to the table's ends: codes beyond the data range never
    occur).  A 1-channel table only (gray or opacity).
    """
    t = np.asarray(table, dtype=np.float32)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"table must be 1-D and non-empty (one gray/opacity per value); got shape {t.shape}")
    values = quant.values()
    index = np.clip(np.rint(values - float(first_value)), 0, t.size - 1).astype(np.int64)
    return np.ascontiguousarray(t[index])


@dataclass(frozen=True)
class ColorModel:
    """VolPack's colour set-up for one volume (see the module notes).

    ``per_code`` (codes x C float32): the colour of every code, used with shading off;
    ``materials`` (K x C): the materials' colours; ``weight_index`` (codes, uint8) and
    ``weights`` (256 x K float32): the material weights, None when K is 1."""

    channels: int
    per_code: np.ndarray
    materials: np.ndarray
    weight_index: np.ndarray | None
    weights: np.ndarray | None

    @property
    def count(self) -> int:
        return int(self.materials.shape[0])


def color_model(points, quant: Quantization) -> ColorModel:
    """The :class:`ColorModel` of a piecewise-linear colour over data values.

    ``points``: ``[(value, gray), ...]`` or ``[(value, (r, g, b)), ...]`` in data units (the
    layout of ``TransferFunction.color_points``), constant beyond the ends; ``None`` is gray 1.
    Gray when every colour has equal channels.  At most 6 distinct control colours (VolPack's
    VP_MAX_MATERIAL)."""
    if points is None:
        points = [(0.0, 1.0)]
    pts = sorted((float(v), np.broadcast_to(np.asarray(c, dtype=np.float64), (3,)).copy())
                 for v, c in points)
    if not pts:
        raise ValueError("a colour needs at least one control point")
    xs = np.array([p[0] for p in pts])
    cols = np.stack([p[1] for p in pts])
    if not np.all(np.isfinite(cols)) or cols.min() < 0 or cols.max() > 1:
        raise ValueError("colours must be finite and within [0, 1]")
    gray = bool(np.all(cols == cols[:, :1]))
    cols = cols[:, :1] if gray else cols
    values = quant.values()
    per_code = np.stack([np.interp(values, xs, cols[:, c]) for c in range(cols.shape[1])], axis=-1)
    if np.all(cols == cols[0]):
        return ColorModel(cols.shape[1], per_code.astype(np.float32),
                          cols[:1].astype(np.float32), None, None)
    k = len(pts)
    if k > 6:
        raise ValueError(f"{k} colour control points; VolPack mixes at most 6 materials")
    position = np.interp(values, xs, np.arange(k, dtype=np.float64))   # 0 .. k-1
    weight_index = np.rint(position * (255.0 / (k - 1))).astype(np.uint8)
    t = np.arange(256, dtype=np.float64)[:, None] * ((k - 1) / 255.0)
    weights = np.maximum(0.0, 1.0 - np.abs(t - np.arange(k)[None, :]))
    return ColorModel(cols.shape[1], per_code.astype(np.float32), cols.astype(np.float32),
                      weight_index, weights.astype(np.float32))


def ramp(points: Sequence[tuple[float, float]]) -> Callable[[np.ndarray], np.ndarray]:
    """A piecewise-linear function of the data value from ``[(v0, a0), (v1, a1), ...]``
    (``np.interp``: constant beyond the ends)."""
    pts = sorted((float(v), float(a)) for v, a in points)
    if not pts:
        raise ValueError("a ramp needs at least one point")
    xs = np.array([p[0] for p in pts])
    ys = np.array([p[1] for p in pts])
    return lambda v: np.interp(v, xs, ys)


def _table(spec, quant: Quantization, name: str) -> np.ndarray:
    if callable(spec):
        return table_for_shift(spec, quant.offset, step=quant.step, size=quant.size)
    t = np.asarray(spec, dtype=np.float32).ravel()
    if t.size != quant.size:
        raise ValueError(
            f"{name} table has {t.size} entries; this volume needs {quant.size} "
            f"(one per {'value' if quant.bits == 8 else 'shifted/quantised code'}; "
            "pass a callable or use table_for_shift)"
        )
    if not np.all(np.isfinite(t)) or t.min() < 0 or t.max() > 1:
        raise ValueError(f"{name} table entries must be finite and within [0, 1]")
    return t


# --------------------------------------------------------------------------------------------
# measuring


def cpu_model() -> str:
    name, family, model = None, None, None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            key, val = key.strip(), val.strip()
            if key == "model name" and name is None:
                name = val
            elif key == "cpu family" and family is None:
                family = val
            elif key == "model" and model is None:
                model = val
    except OSError:
        pass
    name = name or platform.processor() or "unknown CPU"
    extra = f" (family {family}, model {model})" if family and model else ""
    return f"{name}{extra}, {os.cpu_count()} logical CPUs"


def device_string(debian_version: str | None = None) -> str:
    v = debian_version or _debian_version()
    pkg = f" (Debian libvolpack1-dev {v})" if v else ""
    return f"VolPack 1.0{pkg}, 1 thread, {cpu_model()}"


def measure_volpack(
    data: np.ndarray,
    spacing: Sequence[float],
    opacity_table,
    color=None,
    *,
    azimuth: float,
    elevation: float,
    size: tuple[int, int],
    min_voxel_opacity: float = 0.05,
    max_ray_opacity: float = 0.95,
    shading: bool = True,
    frames: int = 20,
    step: float = 1.0,
    mode: str = "rle",
    out: str | os.PathLike | None = None,
    warmup: int = 1,
    axes: str = "xyz",
    axis_timing: bool = False,
    octree_range: int | None = None,
    shade_table: str = "volpack",
    install: bool = False,
    timeout: float | None = 1800,
    launcher: Sequence[str] = (),
) -> dict:
    """Render ``frames`` frames of ``data`` ([z, y, x]) with VolPack and return the harness's
    JSON as a dict (``median_ms``, ``min_ms``, ``max_ms``, ``frame_ms``, ``preprocess_s`` ...).

    ``spacing`` is ``(dz, dy, dx)`` in mm.  ``opacity_table`` is a callable of the data value or
    an array indexed by the harness code (see the module notes).  ``color`` is colour control
    points ``[(value, gray or (r, g, b)), ...]`` in data units, a :class:`ColorModel`, or None
    (gray 1.0); RGB renders VP_RGB images.  Frame ``f`` uses azimuth ``azimuth + f*step``.  ``mode`` is ``"rle"``
    (vpClassifyVolume once, vpRenderClassifiedVolume per frame) or ``"octree"`` (min-max octree,
    vpRenderRawVolume per frame).  ``warmup`` untimed frames precede the timed ones.
    ``out`` writes the last frame as a PGM.  ``axis_timing`` also times the run-length encoding
    of each principal axis alone and tries to render a view whose encoding is missing.
    ``shade_table="corrected"`` replaces vpShadeTable by the harness's own Phong table, which
    gets the lighting of anisotropic volumes right (vpShadeTable scales the diffuse and
    specular dot products by |S^-1 n| there; identical for isotropic spacing).
    ``launcher`` is put in front of the harness's command line (e.g. ``["valgrind",
    "--tool=callgrind", ...]``).
    """
    if shade_table not in ("volpack", "corrected"):
        raise ValueError(f"shade_table={shade_table!r}: use 'volpack' or 'corrected'")
    if mode not in ("rle", "octree"):
        raise ValueError(f"mode={mode!r}: use 'rle' or 'octree'")
    width, height = (int(s) for s in size)
    if width < 1 or height < 1:
        raise ValueError(f"size {size!r} must be positive (W, H)")
    sp = [float(s) for s in spacing]
    if len(sp) != 3 or not all(math.isfinite(s) and s > 0 for s in sp):
        raise ValueError(f"spacing {spacing!r} must be three positive numbers (dz, dy, dx)")
    if not (0 <= min_voxel_opacity <= 1 and 0 <= max_ray_opacity <= 1):
        raise ValueError("min_voxel_opacity and max_ray_opacity must lie in [0, 1]")
    if int(frames) < 1:
        raise ValueError("frames must be at least 1")
    codes, quant = quantize(data)
    nz, ny, nx = codes.shape
    if max(nx, ny, nz) > 1024:
        raise ValueError(f"VolPack accepts at most 1024 voxels a side; got {codes.shape}")
    opacity = _table(opacity_table, quant, "opacity")
    model = color if isinstance(color, ColorModel) else color_model(color, quant)
    if model.per_code.shape[0] != quant.size:
        raise ValueError(f"colour model has {model.per_code.shape[0]} codes; this volume needs {quant.size}")
    exe = ensure_volpack(install=install)

    with tempfile.TemporaryDirectory(prefix="volpack_in_") as tmp:
        tmp = Path(tmp)
        codes.tofile(tmp / "volume.raw")
        opacity.tofile(tmp / "opacity.f32")
        np.ascontiguousarray(model.per_code, dtype=np.float32).tofile(tmp / "color.f32")
        np.ascontiguousarray(model.materials, dtype=np.float32).tofile(tmp / "materials.f32")
        if model.weights is not None:
            model.weight_index.tofile(tmp / "weight_index.u8")
            np.ascontiguousarray(model.weights, dtype=np.float32).tofile(tmp / "weights.f32")
        cmd = [
            str(exe), str(tmp),
            "--dims", str(nx), str(ny), str(nz),
            "--bits", str(quant.bits),
            "--spacing", repr(sp[2]), repr(sp[1]), repr(sp[0]),
            "--size", str(width), str(height),
            "--azimuth", repr(float(azimuth)), "--elevation", repr(float(elevation)),
            "--frames", str(int(frames)), "--step", repr(float(step)),
            "--min-voxel-opacity", repr(float(min_voxel_opacity)),
            "--max-ray-opacity", repr(float(max_ray_opacity)),
            "--shading", "on" if shading else "off",
            "--mode", mode,
            "--warmup", str(int(warmup)),
            "--axes", axes,
            "--shade-table", shade_table,
            "--channels", str(model.channels), "--materials", str(model.count),
        ]
        if out is not None:
            cmd += ["--out", str(Path(out).resolve())]
        if axis_timing:
            cmd.append("--axis-timing")
        if octree_range is not None:
            cmd += ["--octree-range", str(int(octree_range))]
        r = subprocess.run(list(launcher) + cmd, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"volpack_harness failed (exit {r.returncode}):\n{r.stderr.strip()}")
    result = json.loads(r.stdout)
    deb = _debian_version()
    result["debian_package"] = deb
    result["device"] = device_string(deb)
    result["cpu"] = cpu_model()
    result["quantization"] = {"bits": quant.bits, "offset": quant.offset, "step": quant.step}
    result["command"] = cmd[:1] + ["<input dir>"] + cmd[2:]
    return result


# --------------------------------------------------------------------------------------------
# volumes


def make_shell_phantom(n: int = 256, radius: float = 100.0, thickness: float = 6.0,
                       value: int = 200, edge: float = 2.0) -> np.ndarray:
    """A uint8 ``n``-cube: a spherical shell of ``value`` (radius ``radius`` voxels, plateau
    ``thickness`` voxels) whose value ramps linearly to 0 over ``edge`` voxels on each side."""
    c = (n - 1) / 2.0
    z, y, x = np.ogrid[:n, :n, :n]
    r = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2, dtype=np.float32)
    d = np.abs(r - np.float32(radius)) - np.float32(thickness / 2.0)
    prof = np.clip(1.0 - d / np.float32(edge), 0.0, 1.0)
    return np.rint(prof * value).astype(np.uint8)


def load_volume(path: str) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Read ``.nrrd`` (pynrrd, C order), ``.nii``/``.nii.gz`` (nibabel, transposed to z, y, x)
    or ``.npy`` (spacing 1); return ``(data[z, y, x], (dz, dy, dx))``."""
    p = str(path)
    low = p.lower()
    if low.endswith(".nrrd") or low.endswith(".nhdr"):
        import nrrd

        data, header = nrrd.read(p, index_order="C")
        if "space directions" in header and header["space directions"] is not None:
            dirs = np.asarray(header["space directions"], dtype=np.float64)
            sp_xyz = [float(np.linalg.norm(row)) for row in dirs]
        elif "spacings" in header:
            sp_xyz = [float(s) for s in header["spacings"]]
        else:
            sp_xyz = [1.0, 1.0, 1.0]
        return data, tuple(sp_xyz[::-1])
    if low.endswith(".nii") or low.endswith(".nii.gz"):
        import nibabel as nib

        img = nib.load(p)
        data = np.asanyarray(img.dataobj)
        if data.ndim == 4 and data.shape[3] == 1:
            data = data[..., 0]
        zooms = [float(z) for z in img.header.get_zooms()[:3]]
        return np.ascontiguousarray(data.transpose(2, 1, 0)), tuple(zooms[::-1])
    if low.endswith(".npy"):
        return np.load(p), (1.0, 1.0, 1.0)
    raise ValueError(f"{p}: unknown volume format (use .nrrd, .nii, .nii.gz or .npy)")


# --------------------------------------------------------------------------------------------
# CLI


def _parse_ramp(text: str) -> list[tuple[float, float]]:
    pts = []
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        try:
            v, a = item.split(":")
            pts.append((float(v), float(a)))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"bad ramp point {item!r}: use VALUE:OPACITY, e.g. 300:0,1000:1"
            ) from None
    if not pts:
        raise argparse.ArgumentTypeError("empty ramp")
    return pts


def _parse_rgb(text: str) -> list[tuple[float, tuple[float, float, float]]]:
    pts = []
    for item in filter(None, (i.strip() for i in text.split(","))):
        try:
            v, c = item.split(":")
            r, g, b = (float(x) for x in c.split("/"))
        except ValueError:
            raise SystemExit(f"error: bad --rgb point {item!r}: use VALUE:R/G/B, e.g. 300:0.9/0.7/0.6")
        pts.append((float(v), (r, g, b)))
    return pts


def _summary(r: dict) -> str:
    pre = r["preprocess_s"]
    fmt = lambda v: "-" if v is None else f"{v:.3f} s"
    lines = [
        f"device      {r['device']}",
        f"volume      {r['dims'][0]}x{r['dims'][1]}x{r['dims'][2]} (x y z), {r['bits']}-bit, "
        f"spacing {r['spacing'][0]:g} {r['spacing'][1]:g} {r['spacing'][2]:g} mm",
        f"render      {r['size'][0]}x{r['size'][1]} {r['image_format']}, {r['materials']} "
        f"material(s), mode {r['mode']}, shading "
        f"{'on (' + r['shade_table'] + ')' if r['shading'] else 'off'}, az {r['azimuth']:g} (+{r['step']:g}/frame) "
        f"el {r['elevation']:g}, {r['frames']} frames (+{r['warmup']} warm-up)",
        f"frame       median {r['median_ms']:.2f} ms   min {r['min_ms']:.2f}   max {r['max_ms']:.2f}"
        f"   (shade table {r['shade_table_median_ms']:.2f} ms of it; axes "
        f"{''.join(sorted(set(r['view_axes'])))})",
        f"preprocess  normals {fmt(pre['normals'])}   classify+RLE {fmt(pre['classify_rle'])}"
        f"   octree {fmt(pre['octree'])}   pack {fmt(pre['pack'])}",
    ]
    if r.get("rle_bytes") is not None:
        a = r["rle_bytes_axis"]
        lines.append(f"RLE volume  {r['rle_bytes'] / 2**20:.1f} MiB (x {a['x'] / 2**20:.1f}, "
                     f"y {a['y'] / 2**20:.1f}, z {a['z'] / 2**20:.1f})")
    if r.get("octree_bytes") is not None:
        lines.append(f"octree      {r['octree_bytes'] / 2**20:.2f} MiB (range {r['octree_range']}, "
                     f"base node {r['octree_base']})")
    if "classify_rle_axis_s" in r:
        t = r["classify_rle_axis_s"]
        lines.append(f"one axis    classify x {t['x']:.3f} s, y {t['y']:.3f} s, z {t['z']:.3f} s;"
                     f" render without the needed axis: {r['render_without_axis_error']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="Time VolPack 1.0 (shear-warp, 1 thread) on a volume.",
        epilog="Ramp values are in data units (HU for CT); 'phantom' is a 256^3 opaque shell.",
    )
    ap.add_argument("volume", help=".nrrd, .nii, .nii.gz, .npy, or 'phantom'")
    ap.add_argument("--ramp", type=_parse_ramp, default=None,
                    help="opacity ramp V0:A0,V1:A1,... (np.interp in data units)")
    ap.add_argument("--gray-ramp", type=_parse_ramp, default=None,
                    help="optional gray-colour ramp V0:G0,... (default gray 1.0)")
    ap.add_argument("--rgb", default=None,
                    help="RGB colour points V:R/G/B,... (renders VP_RGB; overrides --gray-ramp)")
    ap.add_argument("--spacing", type=float, nargs=3, metavar=("DZ", "DY", "DX"), default=None,
                    help="override the file's spacing (mm)")
    ap.add_argument("--azimuth", type=float, default=0.0)
    ap.add_argument("--elevation", type=float, default=0.0)
    ap.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), default=(256, 256))
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--step", type=float, default=1.0)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--shading", choices=("on", "off"), default="on")
    ap.add_argument("--mode", choices=("rle", "octree"), default="rle")
    ap.add_argument("--min-voxel-opacity", type=float, default=0.05)
    ap.add_argument("--max-ray-opacity", type=float, default=0.95)
    ap.add_argument("--axes", default="xyz", help="principal-axis encodings to build (rle mode)")
    ap.add_argument("--axis-timing", action="store_true",
                    help="also time the RLE of each principal axis alone")
    ap.add_argument("--octree-range", type=int, default=None)
    ap.add_argument("--shade-table", choices=("volpack", "corrected"), default="volpack",
                    help="vpShadeTable (default) or the harness's spacing-correct Phong table")
    ap.add_argument("--out", default=None, help="write the last frame as a PGM")
    ap.add_argument("--json", action="store_true", help="also print the harness JSON")
    ap.add_argument("--install", action="store_true", help="apt-get install libvolpack1-dev if missing")
    args = ap.parse_args(argv)

    if args.volume == "phantom":
        data, spacing = make_shell_phantom(), (1.0, 1.0, 1.0)
        pts = args.ramp or [(50.0, 0.0), (150.0, 1.0)]
    else:
        data, spacing = load_volume(args.volume)
        if args.ramp is None:
            ap.error("--ramp is required for a volume file")
        pts = args.ramp
    if args.spacing is not None:
        spacing = tuple(args.spacing)
    try:
        r = measure_volpack(
            data, spacing, ramp(pts), _parse_rgb(args.rgb) if args.rgb else args.gray_ramp,
            azimuth=args.azimuth, elevation=args.elevation, size=tuple(args.size),
            min_voxel_opacity=args.min_voxel_opacity, max_ray_opacity=args.max_ray_opacity,
            shading=args.shading == "on", frames=args.frames, step=args.step, mode=args.mode,
            out=args.out, warmup=args.warmup, axes=args.axes, axis_timing=args.axis_timing,
            octree_range=args.octree_range, shade_table=args.shade_table, install=args.install,
        )
    except (VolPackUnavailable, RuntimeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(_summary(r))
    if args.json:
        print(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
