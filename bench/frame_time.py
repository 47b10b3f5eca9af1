"""Frame-time benchmark: shear-warp-cl against VolPack 1.0 (issue 6).

    .venv/bin/python bench/frame_time.py [--frames 20] [--repeats 3] [--json OUT.json] [--quick]
                                         [--variants] [--cases NAME ...] [--sizes 512 1024]
                                         [--colors gray rgb] [--dtype uint8|float32]
                                         [--layout volpack|RGBA]

Cases: ``ct_head.nrrd`` (int16 HU, presets "ct-bone" / "ct-bone-color"),
``mri_head_colin27.nii.gz`` (uint8, "mri-skin" / "mri-skin-color") and ``demo_head_256``, the
package's demo head phantom generated at 256^3 (int16 HU, ``shearwarp_cl.volume.demo_volume``,
"ct-bone" / "ct-bone-color"; VolPack reads the same array, as uint16 codes).  Each at 512^2 and
1024^2, gray and RGB (the presets' colour twins), at the views azimuth 30 / elevation 20 and
azimuth 45 / elevation 0; shaded (default ``Shading()``), min_voxel_opacity 0.05,
max_ray_opacity 0.95; 8-bit output on both sides, in the same layout: VolPack's
VP_LUMINANCE / VP_RGB byte images against ours ``render(..., dtype="uint8", mode="L")`` for
a gray frame and ``mode="RGB"`` for colour (``--layout RGBA``: ours as premultiplied RGBA,
four bytes a pixel, as results before the output modes were measured).  The real data is
looked up in ``<repo>/../shared/data``; a case whose file is missing is skipped with the reason.

What is measured
----------------
* Preprocessing, per volume and colour, in a *fresh process* (``--repeats`` times, median): a
  first fresh Renderer pays the kernel builds (from PoCL's on-disk cache when warm), a second
  fresh Renderer in the same process gives the stage times without them.  "First image" is the
  wall time from ``Renderer(...)`` to the first image on the cold renderer.  Peak memory: the
  VmHWM delta (reset through ``/proc/self/clear_refs``) over making the Renderer and its first
  frame per principal axis used (PoCL's buffers included).
* Frame time: per (case, colour, variant) one Renderer; one untimed frame per principal axis
  each sweep uses (no timed frame builds an encoding); each sweep is one untimed warm-up frame
  and ``--frames`` frames at azimuth ``az + f * 1 deg``, rendered into one reused output array
  (as VolPack renders into its one image).  Per sweep the median of ``frame_ms`` (wall clock)
  and of ``composite_ms`` / ``warp_ms`` (OpenCL profiling events) and ``host_ms``; reported:
  the median over the ``--repeats`` sweeps of those medians, and p10 / p90 over all frames.
  After each sweep the same cameras once more through ``Renderer.render_frames`` (each frame
  enqueued before the one ahead of it is waited for) into two reused arrays in turn: its wall
  time per frame, an animation's throughput ("pipelined"; the ratio stays the per-frame one).
* ``--variants`` adds the skip variants: dense (no skips), runs only, opaque only.
* VolPack 1.0 (``bench/volpack/volpack.py``, one thread, rle mode, all three principal-axis
  encodings, vpShadeTable each frame) on the same data, spacing, view sweep, image size,
  thresholds and shading, classified by the same transfer function's tables re-indexed onto the
  harness's codes; colours through materials (``volpack.color_model``).  Each VolPack call is
  a fresh process.  Per repeat ours and VolPack alternate (the order flips every repeat).
  Ratio = our median frame / VolPack's median frame (target <= 0.5).  Two checks of it
  against this VM's slow spells, in which one vCPU runs at about half speed for seconds (a
  single-threaded VolPack sweep then takes up to twice its time; ours, on both vCPUs, less):
  "paired", the median over the repeats of our sweep / VolPack's sweep of the same repeat (the
  two run back to back), and "best", our fastest sweep / VolPack's fastest.

``--quick``: the CT case, 512^2, gray, one view, 5 frames, 1 repeat (a smoke run, < 1 minute).
``--json`` writes everything (atomically), with the git commit and date.
"""

from __future__ import annotations

import argparse
import gc
import inspect
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from benchlib import (DATA, REPO, environment, proc_status_kb, reset_peak_rss,  # noqa: E402,F401
                      run_record, stats, synthetic_volume, version, volpack_inputs, vp, write_json)

# trade_study.py imports these two names from here
_version = version

SYNTHETIC_SIZE = 256


@dataclass(frozen=True)
class Case:
    name: str
    source: str          # a file name in DATA, or "demo:N" for the demo phantom at N^3
    presets: dict        # colour ("gray" / "rgb") -> preset name


CASES = [
    Case("ct_head", "ct_head.nrrd", {"gray": "ct-bone", "rgb": "ct-bone-color"}),
    Case("mri_colin27", "mri_head_colin27.nii.gz", {"gray": "mri-skin", "rgb": "mri-skin-color"}),
    Case(f"demo_head_{SYNTHETIC_SIZE}", f"demo:{SYNTHETIC_SIZE}",
         {"gray": "ct-bone", "rgb": "ct-bone-color"}),
]
VIEWS = [(30.0, 20.0), (45.0, 0.0)]
SIZES = [(512, 512), (1024, 1024)]
COLORS = ["gray", "rgb"]
MIN_VOXEL_OPACITY = 0.05
MAX_RAY_OPACITY = 0.95
STEP_DEG = 1.0
# name, skip_runs, skip_opaque
MAIN_VARIANT = ("both skips", True, True)
SKIP_VARIANTS = [("runs only", True, False), ("opaque only", False, True), ("dense", False, False)]


@dataclass
class Plan:
    cases: list
    sizes: list
    colors: list
    views: list
    variants: list
    frames: int
    repeats: int
    dtype: str
    volpack: bool


# --------------------------------------------------------------------------------------------
# small utilities


def _axes_runs(axes) -> str:
    """'zzzxx' -> 'z3 x2' (principal axis per frame, run-length)."""
    out, prev, n = [], None, 0
    for a in axes:
        if a == prev:
            n += 1
        else:
            if prev is not None:
                out.append(f"{prev}{n}")
            prev, n = a, 1
    if prev is not None:
        out.append(f"{prev}{n}")
    return " ".join(out)


def _sweep_cameras(azimuth, elevation, frames):
    from shearwarp_cl import Camera

    return [Camera.orbit(azimuth=azimuth + f * STEP_DEG, elevation=elevation) for f in range(frames)]


def _fmt_mb(b):
    return "-" if b is None else f"{b / 1e6:.1f}"


def load_case_volume(source: str):
    """The Volume of a case: ``demo:N`` (the demo phantom at N^3) or a file in DATA."""
    from shearwarp_cl import load_volume

    if source.startswith("demo:"):
        return synthetic_volume(int(source[5:]))
    return load_volume(DATA / source)


def case_available(case: Case) -> str | None:
    """None when the case can run, else the reason it cannot."""
    if case.source.startswith("demo:"):
        return None
    path = DATA / case.source
    return None if path.exists() else f"{path} not found"


def make_renderer(volume, tf, skip_runs=True, skip_opaque=True, device=None, package=None):
    """The benchmark's renderer: shaded, its thresholds; of ``package`` (a shearwarp-cl
    package, another commit's for bench/ab_commits.py; default this one)."""
    if package is None:
        import shearwarp_cl as package

    return package.Renderer(volume, tf, shading=package.Shading(),
                            min_voxel_opacity=MIN_VOXEL_OPACITY, max_ray_opacity=MAX_RAY_OPACITY,
                            skip_runs=skip_runs, skip_opaque=skip_opaque, device=device)


def supports_dtype(renderer) -> bool:
    """Whether ``renderer.render`` takes ``dtype`` (the 8-bit output path)."""
    return "dtype" in inspect.signature(renderer.render).parameters


#: Our output layouts: "volpack", VolPack's own (mode L for a gray frame, RGB for colour:
#: the bytes a pixel of its VP_LUMINANCE / VP_RGB images); "RGBA", premultiplied RGBA.
LAYOUTS = ("volpack", "RGBA")
#: The layout of this run (``--layout``; the workers are given it too).
layout = "volpack"


def output_mode(renderer) -> str:
    """The ``mode`` this run renders ``renderer``'s frames in (RGBA where the checkout's
    Renderer has no output modes)."""
    if layout == "RGBA" or "mode" not in inspect.signature(renderer.render).parameters:
        return "RGBA"
    return "L" if renderer.transfer_function.channels == 1 else "RGB"


def output_array(size, dtype: str, renderer=None) -> np.ndarray:
    """The array a sweep of ``renderer`` renders into, in this run's layout (RGBA without a
    renderer)."""
    width, height = size
    mode = "RGBA" if renderer is None else output_mode(renderer)
    shape = (height, width, 4)
    if mode != "RGBA":  # a checkout with output modes
        from shearwarp_cl.warp import OUTPUT_MODES, output_shape

        shape = output_shape(size, OUTPUT_MODES[mode])
    return np.empty(shape, dtype=np.uint8 if dtype == "uint8" else np.float32)


def render_into(renderer, camera, size, out, dtype: str):
    """Render into ``out`` in the mode its shape says (:func:`output_array` made it)."""
    modes = {}
    if out.shape[2:] != (4,):
        from shearwarp_cl.warp import OUTPUT_MODES

        values = out.shape[2] if out.ndim == 3 else 1
        modes["mode"] = next(m for m, v in OUTPUT_MODES.items() if v == values)
    if dtype == "float32":
        return renderer.render(camera, size, out=out, **modes)
    return renderer.render(camera, size, out=out, dtype=dtype, **modes)


# --------------------------------------------------------------------------------------------
# preprocessing worker (runs in a fresh process)


def _cold_renderer(make, cam0, size, views, frames, dtype):
    """A first Renderer in the process: stage times, first image, and the memory around it."""
    reset = reset_peak_rss()
    rss0, hwm0 = proc_status_kb("VmRSS"), proc_status_kb("VmHWM")
    t0 = time.perf_counter()
    r = make()
    axis0 = r.factorize(cam0, size)[0].axis
    ts = time.perf_counter()
    r.classified
    classify_wall = time.perf_counter() - ts
    ts = time.perf_counter()
    r.encoding(axis0)
    encode_wall = time.perf_counter() - ts
    out = output_array(size, dtype, r)
    ts = time.perf_counter()
    render_into(r, cam0, size, out, dtype)
    first_render_wall = time.perf_counter() - ts
    cold = {
        "first_image_s": time.perf_counter() - t0,
        "classify_wall_s": classify_wall,
        "encode_wall_s": encode_wall,
        "first_render_ms": first_render_wall * 1e3,
        "first_render_timings": dict(r.timings),
        "preprocessing": dict(r.preprocessing),
    }
    render_into(r, cam0, size, out, dtype)
    cold["second_frame_ms"] = r.timings["frame_ms"]
    for az, el in views:                       # every principal axis the sweeps use
        for cam in _sweep_cameras(az, el, frames):
            if f"upload_{'xyz'[r.factorize(cam, size)[0].axis]}" not in r.preprocessing:
                render_into(r, cam, size, out, dtype)
    cold["axes_used"] = sorted(r.encoding_bytes)
    cold["encoding_bytes"] = dict(r.encoding_bytes)
    cold["preprocessing_all_axes_used"] = dict(r.preprocessing)
    hwm1, rss1 = proc_status_kb("VmHWM"), proc_status_kb("VmRSS")
    memory = {
        "method": ("VmHWM after minus VmRSS before (VmHWM reset via /proc/self/clear_refs)"
                   if reset else "VmHWM after minus VmHWM before (reset not allowed: a lower bound)"),
        "baseline_rss_bytes": None if rss0 is None else rss0 * 1024,
        "peak_delta_bytes": None if hwm1 is None or rss0 is None
        else (hwm1 - (rss0 if reset else hwm0)) * 1024,
        "retained_delta_bytes": None if rss1 is None or rss0 is None else (rss1 - rss0) * 1024,
        "process_peak_rss_bytes": None if hwm1 is None else hwm1 * 1024,
    }
    return cold, memory, axis0


def _warm_renderer(make, cam0, size, dtype):
    """A second Renderer in the same process (kernels built): each stage on its own."""
    r = make()
    ts = time.perf_counter()
    r.classified
    classify_wall = time.perf_counter() - ts
    enc_wall = {}
    # The first view's axis first: the encodings after it read the normal codes it computed
    # (preprocess.NormalCodeCache), so "1 axis" is the first axis's, "3 axes" all three's.
    first = r.factorize(cam0, size)[0].axis
    for a in [first] + [a for a in (0, 1, 2) if a != first]:
        ts = time.perf_counter()
        r.encoding(a)
        enc_wall["xyz"[a]] = time.perf_counter() - ts
    ts = time.perf_counter()
    render_into(r, cam0, size, output_array(size, dtype, r), dtype)
    warm = {
        "classify_wall_s": classify_wall,
        "encode_wall_s": enc_wall,
        "first_render_ms": (time.perf_counter() - ts) * 1e3,
        "first_render_timings": dict(r.timings),
        "preprocessing": dict(r.preprocessing),
        "encoding_bytes_all_axes": dict(r.encoding_bytes),
    }
    return warm, r.device_name


def _worker(source: str, preset_name: str, views, frames: int, size, dtype: str) -> dict:
    t_import = time.perf_counter()
    from shearwarp_cl import Camera, preset

    out = {"import_s": time.perf_counter() - t_import}
    t = time.perf_counter()
    volume = load_case_volume(source)
    out["load_s"] = time.perf_counter() - t
    tf = preset(preset_name)
    gc.collect()
    cam0 = Camera.orbit(azimuth=views[0][0], elevation=views[0][1])
    cold, memory, axis0 = _cold_renderer(lambda: make_renderer(volume, tf), cam0, size, views,
                                         frames, dtype)
    gc.collect()
    warm, device = _warm_renderer(lambda: make_renderer(volume, tf), cam0, size, dtype)
    ax = "xyz"[axis0]
    up_cold = cold["preprocessing"].get(f"upload_{ax}")
    up_warm = warm["preprocessing"].get(f"upload_{ax}")
    out.update({
        "first_axis": ax, "cold": cold, "warm": warm, "memory": memory,
        "kernel_build_s": None if up_cold is None or up_warm is None else up_cold - up_warm,
        "warp_build_ms": (cold["first_render_timings"].get("host_ms", 0.0)
                          - warm["first_render_timings"].get("host_ms", 0.0)),
        "device": device,
        "volume": {"shape": list(volume.shape), "dtype": str(volume.data.dtype),
                   "spacing": list(volume.spacing)},
    })
    return out


def run_worker(source: str, preset_name: str, views, frames: int, size, dtype: str) -> dict:
    """Preprocessing of one (volume, preset) measured in a fresh Python process."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", source, preset_name,
           "--frames", str(frames), "--_views", json.dumps(views), "--_size", str(size[0]),
           str(size[1]), "--dtype", dtype, "--layout", layout]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=str(REPO))
    if r.returncode != 0:
        raise RuntimeError(f"preprocessing worker failed (exit {r.returncode}):\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# frame sweeps


def prepare_axes(renderer, cameras, size, dtype) -> str:
    """Render one untimed frame of each principal axis the sweep uses; return the axis name of
    every frame."""
    axes, seen = [], set()
    out = output_array(size, dtype, renderer)
    for cam in cameras:
        axis = renderer.factorize(cam, size)[0].axis
        axes.append("xyz"[axis])
        if axis not in seen:
            render_into(renderer, cam, size, out, dtype)
            seen.add(axis)
    return "".join(axes)


#: ``renderer.timings`` kept per frame (a key the checkout's Renderer lacks is NaN)
TIMING_KEYS = ("frame_ms", "composite_ms", "warp_ms", "host_ms", "tables_ms", "overhead_ms")


def sweep_ours(renderer, cameras, size, dtype) -> dict:
    """One sweep: an untimed warm-up frame, then every camera, into one reused array."""
    gc.collect()
    out = output_array(size, dtype, renderer)
    render_into(renderer, cameras[0], size, out, dtype)
    warmup_ms = renderer.timings["frame_ms"]
    rows = []
    for cam in cameras:
        render_into(renderer, cam, size, out, dtype)
        t = renderer.timings
        rows.append({k: t.get(k, float("nan")) for k in TIMING_KEYS} | {"axis": t.get("axis", "?")})
    sweep = {"warmup_ms": warmup_ms, "frames": rows, "axes": "".join(r["axis"] for r in rows)}
    for k in TIMING_KEYS:
        sweep[k.replace("_ms", "_median_ms")] = statistics.median(r[k] for r in rows)
    sweep["pipelined_ms"] = sweep_pipelined(renderer, cameras, size, dtype, out)
    return sweep


def sweep_pipelined(renderer, cameras, size, dtype, out) -> float:
    """The same cameras through ``renderer.render_frames`` (each frame enqueued before the one
    ahead of it is waited for), into ``out`` and one more array in turn: wall time per frame,
    an animation's throughput. NaN where the checkout's Renderer has no render_frames(out=)."""
    if "out" not in inspect.signature(getattr(renderer, "render_frames", len)).parameters:
        return float("nan")
    mode = output_mode(renderer)
    arrays = [out, np.empty_like(out)]
    kwargs = {} if dtype == "float32" else {"dtype": dtype}
    start = time.perf_counter()
    for _ in renderer.render_frames(cameras, size, mode=mode, out=arrays, **kwargs):
        pass
    return (time.perf_counter() - start) * 1e3 / len(cameras)


def sweep_volpack(volume, inputs, view, size, frames, *, launcher=(), timeout=600) -> dict:
    """VolPack's sweep (one warm-up frame, then ``frames``) in a fresh harness process;
    ``inputs`` from ``benchlib.volpack_inputs``; ``launcher`` prefixes the command."""
    opacity, color, _ = inputs
    return vp.measure_volpack(
        volume.data, volume.spacing, opacity, color, azimuth=view[0], elevation=view[1],
        size=size, min_voxel_opacity=MIN_VOXEL_OPACITY, max_ray_opacity=MAX_RAY_OPACITY,
        shading=True, frames=frames, step=STEP_DEG, warmup=1, timeout=timeout, launcher=launcher)


def _by_axis(pairs) -> dict:
    """Median frame time per principal axis from (axis, ms) pairs."""
    groups = {}
    for axis, ms in pairs:
        groups.setdefault(axis, []).append(ms)
    return {a: {"median_ms": statistics.median(v), "frames": len(v)} for a, v in sorted(groups.items())}


def summarize_ours(sweeps) -> dict:
    frames = [r for s in sweeps for r in s["frames"]]
    return {
        "median_ms": statistics.median(s["frame_median_ms"] for s in sweeps),
        "sweep_medians_ms": [s["frame_median_ms"] for s in sweeps],
        "spread_ms": stats([r["frame_ms"] for r in frames]),
        "composite_ms": statistics.median(s["composite_median_ms"] for s in sweeps),
        "warp_ms": statistics.median(s["warp_median_ms"] for s in sweeps),
        "host_ms": statistics.median(s["host_median_ms"] for s in sweeps),
        "tables_ms": statistics.median(s["tables_median_ms"] for s in sweeps),
        "overhead_ms": statistics.median(s["overhead_median_ms"] for s in sweeps),
        "pipelined_ms": statistics.median(s.get("pipelined_ms", float("nan")) for s in sweeps),
        "median_by_axis": _by_axis((r["axis"], r["frame_ms"]) for r in frames),
        "warmup_ms": [s["warmup_ms"] for s in sweeps],
        "axes": _axes_runs(sweeps[0]["axes"]),
    }


def summarize_volpack(runs) -> dict:
    pre = {}
    for key in ("pack", "normals", "classify_rle"):
        vals = [r["preprocess_s"][key] for r in runs if r["preprocess_s"].get(key) is not None]
        pre[key] = statistics.median(vals) if vals else None
    pre["total"] = sum(v for v in pre.values() if v is not None)
    first = runs[0]
    return {
        "median_ms": statistics.median(r["median_ms"] for r in runs),
        "sweep_medians_ms": [r["median_ms"] for r in runs],
        "spread_ms": stats([f for r in runs for f in r["frame_ms"]]),
        "shade_table_ms": statistics.median(r["shade_table_median_ms"] for r in runs),
        "median_by_axis": _by_axis((a, f) for r in runs for a, f in zip(r["view_axes"], r["frame_ms"])),
        "preprocess_s": pre,
        "axes": _axes_runs(first["view_axes"]),
        **{k: first.get(k) for k in ("rle_bytes", "rle_bytes_axis", "materials", "channels",
                                     "image_format", "bytes_per_voxel", "normals_method",
                                     "intermediate_size", "stored_voxels")},
    }


def summarize_workers(workers) -> dict:
    """Median over the fresh-process runs of each preprocessing figure."""
    if not workers:
        return {}

    def med(get):
        vals = [x for x in (get(w) for w in workers) if x is not None]
        return statistics.median(vals) if vals else None

    def warm(w):
        return w["warm"]["preprocessing"]

    keys = sorted({k for w in workers for k in warm(w)})
    per_axis = {f"{stage}_{a}" for stage in ("encoding", "upload", "resample") for a in "xyz"}
    out = {
        # every stage but the per-axis ones: NumPy path gradients / classification / normals,
        # device path build_preprocess / upload_volume (/ gradients); encoding_<axis> holds the
        # device path's classification and normals
        "stages_s": {k: med(lambda w, k=k: warm(w).get(k)) for k in keys if k not in per_axis},
        "encoding_s": {a: med(lambda w, a=a: warm(w).get(f"encoding_{a}")) for a in "xyz"},
        "upload_s": med(lambda w: warm(w).get(f"upload_{w['first_axis']}")),
        "kernel_build_s": med(lambda w: w["kernel_build_s"]),
        "warp_build_ms": med(lambda w: w["warp_build_ms"]),
        "first_image_s": med(lambda w: w["cold"]["first_image_s"]),
        "first_frame_after_preprocessing_ms": med(lambda w: w["warm"]["first_render_ms"]),
        "first_frame_cold_ms": med(lambda w: w["cold"]["first_render_ms"]),
        "second_frame_ms": med(lambda w: w["cold"]["second_frame_ms"]),
        "peak_rss_delta_bytes": med(lambda w: w["memory"]["peak_delta_bytes"]),
        "retained_rss_delta_bytes": med(lambda w: w["memory"]["retained_delta_bytes"]),
        "memory_method": workers[0]["memory"]["method"],
        "axes_used": workers[0]["cold"]["axes_used"],
        "encoding_bytes_all_axes": workers[0]["warm"]["encoding_bytes_all_axes"],
        "first_axis": workers[0]["first_axis"],
    }
    out["encoding_all_axes_s"] = sum(v for v in out["encoding_s"].values() if v is not None)
    return out


# --------------------------------------------------------------------------------------------
# one case


def _rotated(names, k):
    k %= len(names)
    return names[k:] + names[:k]


def _measure_repeat(k, renderers, cameras, plan, volume, vp_inputs, sweeps, vp_runs):
    """Repeat ``k`` of every (size, view): ours (every variant) and VolPack, order alternating."""
    for size in plan.sizes:
        for view in plan.views:
            key = (tuple(size), tuple(view))
            for who in (["ours", "volpack"] if k % 2 == 0 else ["volpack", "ours"]):
                if who == "ours":
                    for vname in _rotated(list(renderers), k):
                        sweeps[key][vname].append(
                            sweep_ours(renderers[vname], cameras[view], size, plan.dtype))
                elif vp_inputs is not None:
                    vp_runs[key].append(sweep_volpack(volume, vp_inputs, view, size, plan.frames))


def volpack_ratios(ours_ms, volpack_ms) -> dict:
    """Our sweep medians against VolPack's, sweep k of each from repeat k (run back to back):
    the ratio of the medians (the table's), the median of the repeats' own ratios (paired) and
    fastest against fastest (best)."""
    if len(ours_ms) != len(volpack_ms) or not ours_ms:
        raise ValueError(f"{len(ours_ms)} sweeps of ours against {len(volpack_ms)} of VolPack's: "
                         "each repeat runs one of each")
    return {
        "ratio_to_volpack": statistics.median(ours_ms) / statistics.median(volpack_ms),
        "paired_ratio_to_volpack": statistics.median(a / b for a, b in zip(ours_ms, volpack_ms)),
        "best_ratio_to_volpack": min(ours_ms) / min(volpack_ms),
    }


def _row(size, view, renderers, axes_of, sweeps, vp_runs) -> dict:
    main = MAIN_VARIANT[0]
    enc = renderers[main].encoding_bytes
    used = sorted(set(axes_of[(tuple(size), tuple(view), main)]))
    row = {"size": list(size), "azimuth": view[0], "elevation": view[1], "axes_used": used,
           "encoding_bytes_used_axes": int(sum(enc[a] for a in used)), "variants": {}}
    for vname in renderers:
        s = summarize_ours(sweeps[vname])
        s["sweeps"] = sweeps[vname]
        row["variants"][vname] = s
    if vp_runs:
        row["volpack"] = summarize_volpack(vp_runs)
        row["volpack_runs"] = vp_runs
        for s in row["variants"].values():
            s.update(volpack_ratios(s["sweep_medians_ms"], row["volpack"]["sweep_medians_ms"]))
            s["pipelined_ratio_to_volpack"] = (s.get("pipelined_ms", float("nan"))
                                               / row["volpack"]["median_ms"])
    if "dense" in row["variants"]:
        dense = row["variants"]["dense"]["median_ms"]
        row["skip_gains"] = {vn: dense / s["median_ms"] for vn, s in row["variants"].items()
                             if vn != "dense"}
    return row


def stored_voxels(renderer) -> dict:
    """Stored (non-transparent) voxels of each encoding ``renderer`` has built, by axis."""
    return {a: int(renderer.encoding("xyz".index(a)).voxel_count) for a in renderer.encoding_bytes}


def run_color(case, color, volume, plan, log) -> dict:
    """Every (size, view) of one case in one colour: workers, interleaved sweeps, summaries."""
    from shearwarp_cl import preset

    preset_name = case.presets[color]
    tf = preset(preset_name)
    renderers = {n: make_renderer(volume, tf, sr, so) for n, sr, so in plan.variants}
    vp_inputs = volpack_inputs(volume, tf) if plan.volpack else None
    cameras = {v: _sweep_cameras(v[0], v[1], plan.frames) for v in plan.views}
    axes_of = {(tuple(s), v, n): prepare_axes(r, cameras[v], s, plan.dtype)
               for s in plan.sizes for v in plan.views for n, r in renderers.items()}
    keys = [(tuple(s), tuple(v)) for s in plan.sizes for v in plan.views]
    sweeps = {key: {n: [] for n in renderers} for key in keys}
    vp_runs = {key: [] for key in keys}
    workers = []
    for k in range(plan.repeats):
        try:
            workers.append(run_worker(case.source, preset_name, plan.views, plan.frames,
                                      plan.sizes[0], plan.dtype))
        except Exception as e:  # noqa: BLE001 - report and go on
            log(f"  preprocessing worker failed: {e}")
        _measure_repeat(k, renderers, cameras, plan, volume, vp_inputs, sweeps, vp_runs)
        log(f"  {color}: repeat {k + 1}/{plan.repeats} done")
    result = {
        "color": color, "preset": preset_name,
        "preprocessing_runs": workers,
        "preprocessing": summarize_workers(workers),
        "encoding_bytes": {n: dict(r.encoding_bytes) for n, r in renderers.items()},
        "stored_voxels": stored_voxels(renderers[MAIN_VARIANT[0]]),
        "rows": [_row(s, v, renderers, axes_of, sweeps[(s, v)], vp_runs[(s, v)]) for s, v in keys],
        "output_dtype": plan.dtype,
    }
    if vp_inputs is not None:
        q = vp_inputs[2]
        result["volpack_quantization"] = {"bits": q.bits, "offset": q.offset, "step": q.step}
        result["volpack_materials"] = vp_inputs[1].count
    return result


def run_case(case, plan, log) -> dict:
    volume = load_case_volume(case.source)
    log(f"{case.name}: {volume.shape} {volume.data.dtype}, spacing "
        f"{tuple(round(s, 4) for s in volume.spacing)} mm, presets {case.presets}")
    out = {"name": case.name, "source": case.source,
           "volume": {"shape": list(volume.shape), "dtype": str(volume.data.dtype),
                      "spacing": list(volume.spacing)},
           "colors": []}
    for color in plan.colors:
        out["colors"].append(run_color(case, color, volume, plan, log))
        gc.collect()
    return out


# --------------------------------------------------------------------------------------------
# printing


def print_header(env, plan, volpack_note):
    print("shearwarp-cl frame-time benchmark (bench/frame_time.py)")
    print(f"device      {env.get('device')}  [{env.get('platform_version')}; "
          f"{env.get('compute_units')} compute units]")
    print(f"CPU         {env['cpu']}; affinity {env['affinity_cpus']} CPUs")
    print(f"software    pyopencl {env['pyopencl']}, pocl-binary-distribution "
          f"{env['pocl_binary_distribution'] or '(not from PyPI)'}, numpy {env['numpy']}, "
          f"Python {env['python']}" + (f", env {env['env']}" if env["env"] else ""))
    print(f"baseline    {vp.device_string() if plan.volpack else 'VolPack not measured: ' + volpack_note}")
    print(f"conditions  sizes {', '.join(f'{w}x{h}' for w, h in plan.sizes)}; {'/'.join(plan.colors)}; "
          f"shaded (Phong 0.15/0.75/0.3, shininess 20, one directional light); min_voxel_opacity "
          f"{MIN_VOXEL_OPACITY}, max_ray_opacity {MAX_RAY_OPACITY}; output {plan.dtype}")
    print(f"            sweep: 1 warm-up + {plan.frames} frames, azimuth +{STEP_DEG:g} deg/frame; "
          f"{plan.repeats} repeat(s), ours and VolPack interleaved; variants "
          f"{', '.join(n for n, _, _ in plan.variants)}; load average "
          f"{' '.join(f'{x:.2f}' for x in env['loadavg_start'])}")
    print(flush=True)


def _f(x, fmt=".3f"):
    return "-" if x is None else format(x, fmt)


def _stages(p) -> str:
    """'gradients 0.11, classification 0.11, ...' from a preprocessing summary."""
    return ", ".join(f"{k} {v:.3f}" for k, v in p.get("stages_s", {}).items() if v is not None)


def print_preprocessing(results):
    print("\nPreprocessing (fresh process, fresh Renderer; median of the repeats; seconds)")
    print(f"{'volume':16s} {'colour':6s} {'stages':>34s} "
          f"{'encode':>16s} {'upload':>7s} {'build':>6s} {'1st image':>9s} {'peak RSS':>9s} "
          f"{'encoding':>9s} {'VolPack':>8s}")
    for c in results["cases"]:
        for col in c["colors"]:
            p = col["preprocessing"]
            if not p:
                print(f"{c['name']:16s} {col['color']:6s} (worker failed)")
                continue
            ax = p["first_axis"]
            enc = f"{_f(p['encoding_s'][ax])} ({ax}; 3: {p['encoding_all_axes_s']:.2f})"
            enc_b = sum(p["encoding_bytes_all_axes"][a] for a in p["axes_used"])
            vpre = [r["volpack"]["preprocess_s"]["total"] for r in col["rows"] if "volpack" in r]
            print(f"{c['name']:16s} {col['color']:6s} {_stages(p):>34s} {enc:>16s} "
                  f"{_f(p['upload_s']):>7s} {_f(p['kernel_build_s']):>6s} {_f(p['first_image_s']):>9s} "
                  f"{_fmt_mb(p['peak_rss_delta_bytes']):>6s} MB {_fmt_mb(enc_b):>6s} MB "
                  f"{_f(statistics.median(vpre) if vpre else None):>8s}")
    print("  stages = the volume-wide stages (seconds); encode = the first view's axis (device path: "
          "classification and normals included);\n  upload = encoding to the compositor; build = kernel "
          "build (warm PoCL cache) = cold upload - warm upload; 1st image = Renderer() to first image;\n  peak RSS = VmHWM delta over the Renderer "
          "and its first frame per principal axis used; encoding = bytes of the axes used;\n  VolPack = "
          "pack + normals + classify/RLE of all 3 axes (median over its runs).")


def _row_lines(label, row):
    lines = []
    for vname, s in row["variants"].items():
        sp, ratio = s["spread_ms"], s.get("ratio_to_volpack")
        lines.append(f"{label:34s} {vname:11s} {s['median_ms']:7.2f} {sp['p10']:6.2f}-{sp['p90']:<6.2f} "
                     f"{s['composite_ms']:6.2f} {s['warp_ms']:5.2f} {s['host_ms']:5.2f} "
                     f"{s.get('overhead_ms', float('nan')):5.2f} "
                     f"{_fmt_mb(row['encoding_bytes_used_axes']):>6s}  {s['axes']:9s} "
                     f"{'-' if ratio is None else f'{ratio:.2f}':>6s} "
                     f"{_f(s.get('paired_ratio_to_volpack'), '.2f'):>6s} "
                     f"{_f(s.get('best_ratio_to_volpack'), '.2f'):>6s} "
                     f"{_f(s.get('pipelined_ms'), '.2f'):>6s} "
                     f"{_f(s.get('pipelined_ratio_to_volpack'), '.2f'):>6s}")
        label = ""
    if "volpack" in row:
        s = row["volpack"]
        sp = s["spread_ms"]
        lines.append(f"{'':34s} {'VolPack 1.0':11s} {s['median_ms']:7.2f} {sp['p10']:6.2f}-{sp['p90']:<6.2f} "
                     f"{'-':>6s} {'-':>5s} {s['shade_table_ms']:5.2f} {'-':>5s} {_fmt_mb(s['rle_bytes']):>6s}  "
                     f"{s['axes']:9s} {'1.00':>6s}")
    if "skip_gains" in row:
        g = row["skip_gains"]
        lines.append(f"{'':34s} speed-up over dense: " + ", ".join(f"{k} x{v:.2f}" for k, v in g.items()))
    return lines


def print_frames(results):
    print("\nFrame time (ms; median of the per-sweep medians; p10-p90 over all frames; composite/warp: "
          "OpenCL events)")
    hdr = (f"{'case':34s} {'variant':11s} {'median':>7s} {'p10-p90':>13s} {'comp':>6s} {'warp':>5s} "
           f"{'host':>5s} {'ovhd':>5s} {'enc MB':>6s}  {'axes':9s} {'ratio':>6s} {'paired':>6s} "
           f"{'best':>6s} {'pipe':>6s} "
           f"{'ratio':>6s}")
    print(hdr)
    print("-" * len(hdr))
    for c in results["cases"]:
        for col in c["colors"]:
            for row in col["rows"]:
                label = (f"{c['name']} {col['color']} {row['size'][0]} "
                         f"az{row['azimuth']:g} el{row['elevation']:g}")
                print("\n".join(_row_lines(label, row)))
    print("host, ovhd: renderer.timings host_ms (the device ran none of our kernels) and overhead_ms "
          "(all but the compositing and warp kernels;\ntarget <= 0.1 ms); VolPack row: vpShadeTable per "
          "frame in the host column; enc MB: our encodings of the axes the sweep uses (VolPack row:\n"
          "its RLE of all 3 axes); axes: principal axis per frame, run-length; ratio: ours / VolPack "
          "(target <= 0.5); paired: the median of\nthe repeats' own ratios (our sweep / VolPack's sweep "
          "of the same repeat); best: our fastest sweep / VolPack's fastest;\npipe, ratio: the sweep "
          "through render_frames (each frame enqueued before the one ahead is waited for), ms a "
          "frame,\nand that / VolPack.")


def _layout_words(name: str) -> str:
    if name == "volpack":
        return "VolPack's layout on both sides: L for gray, RGB for colour"
    return "ours premultiplied RGBA, VolPack's L for gray and RGB for colour"


def markdown_summary(results) -> str:
    """The README's table: one row per (case, colour, size, view)."""
    from benchlib import md_table

    rows = []
    for c in results["cases"]:
        for col in c["colors"]:
            for row in col["rows"]:
                s = row["variants"][MAIN_VARIANT[0]]
                vpk = row.get("volpack")
                sp = s["spread_ms"]
                rows.append([c["name"], col["preset"], f"{row['size'][0]}²",
                             f"az {row['azimuth']:g} el {row['elevation']:g}",
                             f"{s['median_ms']:.2f} ({sp['p10']:.2f}–{sp['p90']:.2f})",
                             f"{s['composite_ms']:.2f} / {s['warp_ms']:.2f} / {s['host_ms']:.2f}",
                             _f(s.get("overhead_ms"), ".2f"),
                             "-" if vpk is None else f"{vpk['median_ms']:.2f}",
                             "-" if vpk is None else f"{s['ratio_to_volpack']:.2f}",
                             "-" if vpk is None else (f"{s['paired_ratio_to_volpack']:.2f} / "
                                                      f"{s['best_ratio_to_volpack']:.2f}"),
                             _f(s.get("pipelined_ms"), ".2f") + (
                                 "" if vpk is None
                                 else f" ({_f(s.get('pipelined_ratio_to_volpack'), '.2f')})")])
    rec = results["run"]
    head = (f"Frame time, ours against VolPack 1.0 (`bench/frame_time.py`, commit {rec['git_commit']}, "
            f"{rec['date_utc']}; {results['environment'].get('device')}; output "
            f"{results['conditions']['output_dtype']}, "
            f"{_layout_words(results['conditions'].get('output_layout', 'RGBA'))}; paired: the median "
            f"of each repeat's own ratio, our sweep / VolPack's sweep run beside it; best: our "
            f"fastest sweep / VolPack's fastest)\n\n")
    return (head + md_table(["case", "preset", "size", "view", "ours, ms (p10–p90)",
                             "composite / warp / host", "overhead", "VolPack, ms", "ours / VolPack",
                             "paired / best",
                             "pipelined sweep, ms (/ VolPack)"],
                            rows)
            + "\nPreprocessing (fresh process; median of the repeats; seconds)\n\n"
            + markdown_preprocessing(results))


def markdown_preprocessing(results) -> str:
    """Our preprocessing stages, first image, peak memory and encoding size, and VolPack's."""
    from benchlib import md_table

    rows = []
    for c in results["cases"]:
        for col in c["colors"]:
            p = col["preprocessing"]
            if not p:
                continue
            runs = [r["volpack"] for r in col["rows"] if "volpack" in r]
            ax = p["first_axis"]
            vpre = statistics.median(r["preprocess_s"]["total"] for r in runs) if runs else None
            ours_bytes = p["encoding_bytes_all_axes"].get(ax)
            # VolPack's encoding of the same axis (vpGeti VP_VIEW_?_SIZE), where the harness gave it
            vp_axis = (runs[0].get("rle_bytes_axis") or {}).get(ax) if runs else None
            size_ratio = ("-" if not (ours_bytes and vp_axis)
                          else f"{_fmt_mb(vp_axis)} ({ours_bytes / vp_axis:.3f})")
            rows.append([c["name"], col["preset"], _stages(p), f"{_f(p['encoding_s'][ax])} ({ax})",
                         _f(p["encoding_all_axes_s"]), _f(p["upload_s"]), _f(p["first_image_s"]),
                         _fmt_mb(p["peak_rss_delta_bytes"]), _fmt_mb(ours_bytes), size_ratio,
                         _f(vpre), "-" if not runs else _fmt_mb(runs[0]["rle_bytes"])])
    return md_table(["case", "preset", "stages", "encode 1 axis",
                     "encode 3 axes", "upload", "1st image", "peak RSS, MB", "encoding 1 axis, MB",
                     "VolPack, same axis, MB (ours / VolPack)", "VolPack (3 axes), s",
                     "VolPack RLE 3 axes, MB"], rows)


# --------------------------------------------------------------------------------------------
# main


def parse_args(argv):
    ap = argparse.ArgumentParser(description="Frame-time benchmark of shearwarp-cl against VolPack 1.0.")
    ap.add_argument("--frames", type=int, default=20, help="timed frames per sweep (default 20)")
    ap.add_argument("--repeats", type=int, default=3, help="sweeps per row and variant (default 3)")
    ap.add_argument("--json", default=None, help="write all results here (atomically)")
    ap.add_argument("--md", default=None, help="write the summary table (markdown) here")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: CT, 512^2, gray, one view, 5 frames, 1 repeat")
    ap.add_argument("--variants", action="store_true",
                    help="also time the skip variants (dense, runs only, opaque only)")
    ap.add_argument("--cases", nargs="+", default=None, choices=[c.name for c in CASES])
    ap.add_argument("--sizes", nargs="+", type=int, default=None, help="square image sizes")
    ap.add_argument("--colors", nargs="+", default=None, choices=COLORS)
    ap.add_argument("--dtype", choices=("uint8", "float32"), default="uint8",
                    help="our output (default uint8, as VolPack's byte images)")
    ap.add_argument("--layout", choices=LAYOUTS, default="volpack",
                    help="our pixel layout: 'volpack' (default), VolPack's own -- L for gray, "
                         "RGB for colour; 'RGBA', premultiplied RGBA")
    ap.add_argument("--no-volpack", action="store_true", help="skip the VolPack comparison")
    ap.add_argument("--_worker", nargs=2, metavar=("SOURCE", "PRESET"), help=argparse.SUPPRESS)
    ap.add_argument("--_views", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_size", nargs=2, type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.frames < 1 or args.repeats < 1:
        ap.error("--frames and --repeats must be at least 1")
    return args


def make_plan(args) -> Plan:
    plan = Plan(cases=CASES, sizes=SIZES, colors=COLORS, views=VIEWS,
                variants=[MAIN_VARIANT] + (SKIP_VARIANTS if args.variants else []),
                frames=args.frames, repeats=args.repeats, dtype=args.dtype, volpack=not args.no_volpack)
    if args.quick:
        plan.cases, plan.sizes, plan.colors, plan.views = CASES[:1], SIZES[:1], COLORS[:1], VIEWS[:1]
        plan.frames, plan.repeats = 5, 1
    if args.cases:
        plan.cases = [c for c in CASES if c.name in args.cases]
    if args.sizes:
        plan.sizes = [(s, s) for s in args.sizes]
    if args.colors:
        plan.colors = args.colors
    return plan


def check_volpack(plan) -> str | None:
    """Compile the harness; on failure switch VolPack off and return why."""
    if not plan.volpack:
        return "--no-volpack"
    try:
        vp.ensure_volpack()
    except vp.VolPackUnavailable as e:
        plan.volpack = False
        return str(e)
    return None


def check_dtype(plan, log) -> None:
    """Fall back to float32 output where the Renderer has no 8-bit path yet."""
    if plan.dtype == "uint8":
        from shearwarp_cl import Renderer

        if "dtype" not in inspect.signature(Renderer.render).parameters:
            log("warning: Renderer.render has no dtype argument in this checkout: timing float32 output")
            plan.dtype = "float32"


def conditions(plan) -> dict:
    """What every row shares, for the JSON."""
    return {
        "sizes": [list(s) for s in plan.sizes], "colors": plan.colors, "output_dtype": plan.dtype,
        "output_layout": layout,
        "shading": "Shading() defaults (ambient 0.15, diffuse 0.75, specular 0.3, shininess 20, one "
        "directional light)", "min_voxel_opacity": MIN_VOXEL_OPACITY, "max_ray_opacity": MAX_RAY_OPACITY,
        "frames": plan.frames, "warmup_frames": 1, "step_deg": STEP_DEG, "repeats": plan.repeats,
        "views": plan.views, "variants": [{"name": n, "skip_runs": a, "skip_opaque": b}
                                          for n, a, b in plan.variants],
    }


def main(argv=None) -> int:
    global layout
    args = parse_args(argv)
    layout = args.layout
    if args._worker:
        views = [tuple(v) for v in json.loads(args._views)] if args._views else VIEWS
        size = tuple(args._size) if args._size else SIZES[0]
        print(json.dumps(_worker(args._worker[0], args._worker[1], views, args.frames, size, args.dtype)))
        return 0
    t_start = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)

    plan = make_plan(args)
    volpack_note = check_volpack(plan)
    check_dtype(plan, log)
    results = {"run": run_record(), "cases": [], "skipped": [], "conditions": conditions(plan)}
    runnable = [c for c in plan.cases if not case_available(c)]
    for case in plan.cases:
        if case not in runnable:
            log(f"{case.name}: skipped: {case_available(case)}")
            results["skipped"].append(f"{case.name}: {case_available(case)}")
    if not runnable:
        print("no case could run (data files missing)")
        return 1
    from shearwarp_cl import preset

    env = environment(make_renderer(synthetic_volume(16), preset("ct-bone")))
    results["environment"] = env
    print_header(env, plan, volpack_note)
    for case in runnable:
        results["cases"].append(run_case(case, plan, log))
        gc.collect()
    env["loadavg_end"] = list(os.getloadavg())
    results.update({"volpack_available": plan.volpack, "volpack_note": volpack_note,
                    "wall_s": time.perf_counter() - t_start})
    print_preprocessing(results)
    print_frames(results)
    print(f"load average at end {' '.join(f'{x:.2f}' for x in env['loadavg_end'])}; "
          f"wall {results['wall_s']:.0f} s")
    if args.json:
        write_json(args.json, results)
        print(f"wrote {args.json}")
    if args.md:
        from benchlib import write_text

        write_text(args.md, markdown_summary(results))
        print(f"wrote {args.md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
