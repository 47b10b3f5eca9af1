"""Frame-time benchmark: shear-warp-cl against VolPack 1.0 on the two head volumes.

    .venv/bin/python bench/frame_time.py [--frames 20] [--repeats 3] [--json OUT.json] [--quick]

Cases: ``ct_head.nrrd`` (int16 HU) with preset "ct-bone" and ``mri_head_colin27.nii.gz`` (uint8)
with preset "mri-skin", each at the views azimuth 30 / elevation 20 and azimuth 45 / elevation 0,
rendered 512x512, shaded gray (default ``Shading()``), min_voxel_opacity 0.05, max_ray_opacity
0.95.  The data is looked up in ``<repo>/../shared/data``; a case whose file is missing is
skipped with the reason.

What is measured
----------------
* Preprocessing, per volume, in a *fresh process* (``--repeats`` times, median): a first fresh
  Renderer pays the kernel builds (from PoCL's on-disk cache when warm), a second fresh Renderer
  in the same process gives the stage times without them: gradients, classification, normals,
  run-length encoding of each principal axis, upload of the encoding to the device.  The kernel
  build is the difference of the two uploads (plus the warp kernel's build, seen in the first
  frame's host time).  "First image" is the wall time from ``Renderer(...)`` to the first image
  on the cold renderer.
* Peak memory, in the same fresh process: the resident-set high-water mark (``VmHWM``, reset
  through ``/proc/self/clear_refs`` after the volume is loaded) minus the RSS before the
  Renderer was made, over making the Renderer and rendering the first frame of every principal
  axis the sweeps use.  On a CPU OpenCL device this includes the device buffers (PoCL keeps
  them in host memory), which ``tracemalloc`` would not see.  Encoding bytes are
  ``Renderer.encoding_bytes`` (runs, offsets, voxels, normals).
* Frame time: per (case, variant), one Renderer made once; before the first sweep one untimed
  frame per principal axis the sweep will use (so no timed frame builds an encoding); each
  sweep is one untimed warm-up frame at the case view and then ``--frames`` frames at azimuth
  ``az + f * 1 deg``.  Per sweep the median of the wall-clock ``frame_ms`` (factorization,
  tables, both kernels, the 512x512 RGBA float image written into one reused array, as VolPack reuses its image) and of ``composite_ms`` /
  ``warp_ms`` (OpenCL profiling events) and ``host_ms``; reported: the median over the
  ``--repeats`` sweeps of those medians, and min / p10 / p90 / max over all timed frames pooled.
* Variants: both skips on (the default), neither ("dense"), and each skip alone, so the gain
  of each skip is measured.
* VolPack 1.0 (``bench/volpack/volpack.py``, one thread, rle mode, all three principal-axis
  encodings, vpShadeTable each frame) on the same data, spacing, view sweep, image size,
  thresholds and shading coefficients, classified through the *same* transfer function's
  ``opacity_table`` / ``color_table`` re-indexed onto the harness's codes.  Every VolPack call
  is a fresh process: its preprocessing is measured each time too.  Per repeat ours and
  VolPack run alternately (the order flips every repeat) so machine noise hits both alike.
  Ratio = our median frame / VolPack's median frame (target <= 0.5).

``--quick``: the CT case at one view, 5 frames, 1 repeat (a smoke run).  ``--json`` writes
everything (atomically).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
sys.path.insert(0, str(HERE / "volpack"))
import volpack as vp  # noqa: E402

from shearwarp_cl.io import atomic_write_text  # noqa: E402

CASES = [
    # name, file, preset
    ("ct_head", "ct_head.nrrd", "ct-bone"),
    ("mri_colin27", "mri_head_colin27.nii.gz", "mri-skin"),
]
VIEWS = [(30.0, 20.0), (45.0, 0.0)]
SIZE = (512, 512)
MIN_VOXEL_OPACITY = 0.05
MAX_RAY_OPACITY = 0.95
STEP_DEG = 1.0
# name, skip_runs, skip_opaque
VARIANTS = [
    ("both skips", True, True),
    ("runs only", True, False),
    ("opaque only", False, True),
    ("dense", False, False),
]


# --------------------------------------------------------------------------------------------
# small utilities


def _proc_status_kb(key: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _stats(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    return {
        "median": float(np.median(a)),
        "min": float(a.min()),
        "p10": float(np.percentile(a, 10)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
        "n": int(a.size),
    }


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


def _write_json_atomic(path: Path, obj) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def environment(renderer=None) -> dict:
    import pyopencl as cl

    env = {
        "cpu": vp.cpu_model(),
        "logical_cpus": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pyopencl": cl.VERSION_TEXT,
        "pocl_binary_distribution": _version("pocl-binary-distribution"),
        "env": {k: os.environ[k] for k in ("PYOPENCL_CTX", "POCL_CACHE_DIR", "POCL_MAX_PTHREAD_COUNT",
                                            "POCL_CPU_MAX_CU_COUNT", "OMP_NUM_THREADS")
                if k in os.environ},
        "loadavg_start": os.getloadavg(),
    }
    if renderer is not None:
        dev = renderer.runtime.device
        env["device"] = renderer.device_name
        env["device_version"] = dev.version.strip()
        env["driver_version"] = dev.driver_version.strip()
        env["platform_version"] = dev.platform.version.strip()
        env["compute_units"] = int(dev.max_compute_units)
    return env


# --------------------------------------------------------------------------------------------
# preprocessing worker (runs in a fresh process)


def _worker(path: str, preset_name: str, views, frames: int) -> dict:
    t_import = time.perf_counter()
    from shearwarp_cl import Camera, Renderer, Shading, load_volume, preset

    out = {"import_s": time.perf_counter() - t_import}
    t = time.perf_counter()
    volume = load_volume(path)
    out["load_s"] = time.perf_counter() - t
    tf = preset(preset_name)
    gc.collect()

    def make():
        return Renderer(volume, tf, shading=Shading(), min_voxel_opacity=MIN_VOXEL_OPACITY,
                        max_ray_opacity=MAX_RAY_OPACITY)

    # -- cold renderer: pays the kernel builds; memory measured around it
    reset = _reset_peak_rss()
    rss0 = _proc_status_kb("VmRSS")
    hwm0 = _proc_status_kb("VmHWM")
    t0 = time.perf_counter()
    r = make()
    cam0 = Camera.orbit(azimuth=views[0][0], elevation=views[0][1])
    axis0 = r.factorize(cam0, SIZE)[0].axis
    ts = time.perf_counter()
    r.classified
    classify_wall = time.perf_counter() - ts
    ts = time.perf_counter()
    r.encoding(axis0)
    encode_wall = time.perf_counter() - ts
    ts = time.perf_counter()
    r.render(cam0, SIZE)
    first_render_wall = time.perf_counter() - ts
    cold = {
        "first_image_s": time.perf_counter() - t0,
        "classify_wall_s": classify_wall,
        "encode_wall_s": encode_wall,
        "first_render_ms": first_render_wall * 1e3,
        "first_render_timings": dict(r.timings),
        "preprocessing": dict(r.preprocessing),
    }
    r.render(cam0, SIZE)
    cold["second_frame_ms"] = r.timings["frame_ms"]
    # every principal axis the sweeps use, as the main benchmark does
    for az, el in views:
        for cam in _sweep_cameras(az, el, frames):
            axis = r.factorize(cam, SIZE)[0].axis
            if f"upload_{'xyz'[axis]}" not in r.preprocessing:
                r.render(cam, SIZE)
    cold["axes_used"] = sorted(r.encoding_bytes)
    cold["encoding_bytes"] = dict(r.encoding_bytes)
    cold["preprocessing_all_axes_used"] = dict(r.preprocessing)
    hwm1 = _proc_status_kb("VmHWM")
    rss1 = _proc_status_kb("VmRSS")
    memory = {
        "method": ("VmHWM after minus VmRSS before (VmHWM reset via /proc/self/clear_refs)"
                   if reset else "VmHWM after minus VmHWM before (reset not allowed: a lower bound)"),
        "baseline_rss_bytes": None if rss0 is None else rss0 * 1024,
        "peak_delta_bytes": None if hwm1 is None or rss0 is None
        else (hwm1 - (rss0 if reset else hwm0)) * 1024,
        "retained_delta_bytes": None if rss1 is None or rss0 is None else (rss1 - rss0) * 1024,
        "process_peak_rss_bytes": None if hwm1 is None else hwm1 * 1024,
    }
    del r
    gc.collect()

    # -- warm renderer: programs already built in this process; stage by stage
    r = make()
    ts = time.perf_counter()
    r.classified
    classify_wall = time.perf_counter() - ts
    enc_wall = {}
    for a in (0, 1, 2):
        ts = time.perf_counter()
        r.encoding(a)
        enc_wall["xyz"[a]] = time.perf_counter() - ts
    ts = time.perf_counter()
    r.render(cam0, SIZE)
    warm = {
        "classify_wall_s": classify_wall,
        "encode_wall_s": enc_wall,
        "first_render_ms": (time.perf_counter() - ts) * 1e3,
        "first_render_timings": dict(r.timings),
        "preprocessing": dict(r.preprocessing),
        "encoding_bytes_all_axes": dict(r.encoding_bytes),
    }
    ax = "xyz"[axis0]
    up_cold = cold["preprocessing"].get(f"upload_{ax}")
    up_warm = warm["preprocessing"].get(f"upload_{ax}")
    out.update({
        "first_axis": ax,
        "cold": cold,
        "warm": warm,
        "memory": memory,
        "kernel_build_s": None if up_cold is None or up_warm is None else up_cold - up_warm,
        "warp_build_ms": cold["first_render_timings"]["host_ms"] - warm["first_render_timings"]["host_ms"],
        "device": r.device_name,
        "volume": {"shape": list(volume.shape), "dtype": str(volume.data.dtype),
                   "spacing": list(volume.spacing)},
    })
    return out


def run_worker(path: Path, preset_name: str, views, frames: int) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", str(path), preset_name,
           "--frames", str(frames), "--_views", json.dumps(views)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=str(REPO))
    if r.returncode != 0:
        raise RuntimeError(f"preprocessing worker failed (exit {r.returncode}):\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# frame sweeps


def prepare_axes(renderer, cameras) -> list[str]:
    """Render one untimed frame of each principal axis the sweep uses; return the axis names
    per frame."""
    axes, seen = [], set()
    for cam in cameras:
        axis = renderer.factorize(cam, SIZE)[0].axis
        axes.append("xyz"[axis])
        if axis not in seen:
            renderer.render(cam, SIZE)
            seen.add(axis)
    return axes


def sweep_ours(renderer, cameras) -> dict:
    gc.collect()
    # One image buffer for the sweep, as VolPack renders into the one buffer vpSetImage gave it.
    out = np.empty((SIZE[1], SIZE[0], 4), dtype=np.float32)
    renderer.render(cameras[0], SIZE, out=out)  # warm-up at the case view
    warmup = dict(renderer.timings)
    rows = []
    for cam in cameras:
        renderer.render(cam, SIZE, out=out)
        t = renderer.timings
        rows.append({k: t[k] for k in ("frame_ms", "composite_ms", "warp_ms", "host_ms", "axis")})
    return {
        "warmup_ms": warmup["frame_ms"],
        "frames": rows,
        "median_ms": statistics.median(r["frame_ms"] for r in rows),
        "composite_median_ms": statistics.median(r["composite_ms"] for r in rows),
        "warp_median_ms": statistics.median(r["warp_ms"] for r in rows),
        "host_median_ms": statistics.median(r["host_ms"] for r in rows),
        "axes": "".join(r["axis"] for r in rows),
    }


def _by_axis(pairs) -> dict:
    """Median frame time per principal axis from (axis, ms) pairs."""
    groups = {}
    for axis, ms in pairs:
        groups.setdefault(axis, []).append(ms)
    return {a: {"median_ms": statistics.median(v), "frames": len(v)} for a, v in sorted(groups.items())}


def summarize_ours(sweeps) -> dict:
    pooled = [r["frame_ms"] for s in sweeps for r in s["frames"]]
    return {
        "median_by_axis": _by_axis((r["axis"], r["frame_ms"]) for s in sweeps for r in s["frames"]),
        "median_ms": statistics.median(s["median_ms"] for s in sweeps),
        "sweep_medians_ms": [s["median_ms"] for s in sweeps],
        "spread_ms": _stats(pooled),
        "composite_ms": statistics.median(s["composite_median_ms"] for s in sweeps),
        "warp_ms": statistics.median(s["warp_median_ms"] for s in sweeps),
        "host_ms": statistics.median(s["host_median_ms"] for s in sweeps),
        "warmup_ms": [s["warmup_ms"] for s in sweeps],
        "axes": _axes_runs(sweeps[0]["axes"]),
    }


def summarize_volpack(runs) -> dict:
    pooled = [f for r in runs for f in r["frame_ms"]]
    pre = {}
    for key in ("pack", "normals", "classify_rle"):
        vals = [r["preprocess_s"][key] for r in runs if r["preprocess_s"].get(key) is not None]
        pre[key] = statistics.median(vals) if vals else None
    pre["total"] = sum(v for v in pre.values() if v is not None)
    return {
        "median_by_axis": _by_axis((a, f) for r in runs for a, f in zip(r["view_axes"], r["frame_ms"])),
        "median_ms": statistics.median(r["median_ms"] for r in runs),
        "sweep_medians_ms": [r["median_ms"] for r in runs],
        "spread_ms": _stats(pooled),
        "shade_table_ms": statistics.median(r["shade_table_median_ms"] for r in runs),
        "preprocess_s": pre,
        "rle_bytes": runs[0].get("rle_bytes"),
        "rle_bytes_axis": runs[0].get("rle_bytes_axis"),
        "axes": _axes_runs(runs[0]["view_axes"]),
        "materials": runs[0].get("materials"),
        "bytes_per_voxel": runs[0].get("bytes_per_voxel"),
        "normals_method": runs[0].get("normals_method"),
        "intermediate_size": runs[0].get("intermediate_size"),
    }


def volpack_tables(volume, tf):
    """The opacity and gray tables of ``tf`` re-indexed onto the harness's integer codes."""
    dtype = volume.data.dtype
    _, quant = vp.quantize(volume.data)
    first = -32768 if dtype == np.int16 else 0
    opacity = vp.table_for_codes(tf.opacity_table(dtype), first, quant)
    color = np.asarray(tf.color_table(dtype))
    if color.ndim != 1:
        raise ValueError("VolPack comparison needs a gray transfer function")
    gray = vp.table_for_codes(color, first, quant)
    return opacity, gray, quant


# --------------------------------------------------------------------------------------------
# main


def _fmt_mb(b):
    return "-" if b is None else f"{b / 1e6:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Frame-time benchmark of shearwarp-cl against VolPack 1.0.")
    ap.add_argument("--frames", type=int, default=20, help="timed frames per sweep (default 20)")
    ap.add_argument("--repeats", type=int, default=3, help="sweeps per case and variant (default 3)")
    ap.add_argument("--json", default=None, help="write all results here (atomically)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 1 case, 5 frames, 1 repeat")
    ap.add_argument("--no-volpack", action="store_true", help="skip the VolPack comparison")
    ap.add_argument("--_worker", nargs=2, metavar=("PATH", "PRESET"), help=argparse.SUPPRESS)
    ap.add_argument("--_views", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._worker:
        views = [tuple(v) for v in json.loads(args._views)] if args._views else VIEWS
        print(json.dumps(_worker(args._worker[0], args._worker[1], views, args.frames)))
        return 0

    frames, repeats = args.frames, args.repeats
    cases, views = CASES, VIEWS
    if args.quick:
        frames, repeats, cases, views = 5, 1, CASES[:1], VIEWS[:1]
    if frames < 1 or repeats < 1:
        ap.error("--frames and --repeats must be at least 1")

    from shearwarp_cl import Renderer, Shading, load_volume, preset

    t_start = time.perf_counter()
    volpack_ok, volpack_note = not args.no_volpack, None
    if volpack_ok:
        try:
            vp.ensure_volpack()
        except vp.VolPackUnavailable as e:
            volpack_ok, volpack_note = False, str(e)
    else:
        volpack_note = "--no-volpack"

    results = {"cases": [], "skipped": [], "conditions": {
        "size": list(SIZE), "shading": "Shading() defaults (gray: ambient 0.15, diffuse 0.75, "
        "specular 0.3, shininess 20, one directional light)", "min_voxel_opacity": MIN_VOXEL_OPACITY,
        "max_ray_opacity": MAX_RAY_OPACITY, "frames": frames, "warmup_frames": 1,
        "step_deg": STEP_DEG, "repeats": repeats, "views": views,
        "variants": [{"name": n, "skip_runs": a, "skip_opaque": b} for n, a, b in VARIANTS],
    }}
    env = None
    header_printed = False

    for name, filename, preset_name in cases:
        path = DATA / filename
        if not path.exists():
            msg = f"{name}: skipped: {path} not found"
            print(msg)
            results["skipped"].append(msg)
            continue
        volume = load_volume(path)
        tf = preset(preset_name)
        renderers = {
            vname: Renderer(volume, tf, shading=Shading(), min_voxel_opacity=MIN_VOXEL_OPACITY,
                            max_ray_opacity=MAX_RAY_OPACITY, skip_runs=sr, skip_opaque=so)
            for vname, sr, so in VARIANTS
        }
        if env is None:
            env = environment(renderers[VARIANTS[0][0]])
            results["environment"] = env
        if not header_printed:
            _print_header(env, volpack_ok, volpack_note, frames, repeats)
            header_printed = True
        print(f"[{time.perf_counter() - t_start:5.1f} s] {name}: {volume.shape} {volume.data.dtype}, "
              f"spacing {tuple(round(s, 4) for s in volume.spacing)} mm, preset {preset_name}",
              flush=True)

        if volpack_ok:
            vp_opacity, vp_gray, quant = volpack_tables(volume, tf)
        sweeps = {v: {vname: [] for vname, _, _ in VARIANTS} for v in views}
        vp_runs = {v: [] for v in views}
        workers = []
        cameras = {v: _sweep_cameras(v[0], v[1], frames) for v in views}
        axes_of = {}
        for v in views:
            for vname in renderers:
                axes_of[(v, vname)] = prepare_axes(renderers[vname], cameras[v])

        for k in range(repeats):
            try:
                workers.append(run_worker(path, preset_name, views, frames))
            except Exception as e:  # noqa: BLE001 - report and go on
                print(f"  preprocessing worker failed: {e}")
            for v in views:
                order = ["ours", "volpack"] if k % 2 == 0 else ["volpack", "ours"]
                for who in order:
                    if who == "ours":
                        names = [n for n, _, _ in VARIANTS]
                        names = names[k % len(names):] + names[:k % len(names)]
                        for vname in names:
                            sweeps[v][vname].append(sweep_ours(renderers[vname], cameras[v]))
                    elif volpack_ok:
                        vp_runs[v].append(vp.measure_volpack(
                            volume.data, volume.spacing, vp_opacity, vp_gray,
                            azimuth=v[0], elevation=v[1], size=SIZE,
                            min_voxel_opacity=MIN_VOXEL_OPACITY, max_ray_opacity=MAX_RAY_OPACITY,
                            shading=True, frames=frames, step=STEP_DEG, warmup=1, timeout=600))
            print(f"[{time.perf_counter() - t_start:5.1f} s]   repeat {k + 1}/{repeats} done", flush=True)

        case = {
            "name": name, "file": str(path), "preset": preset_name,
            "volume": {"shape": list(volume.shape), "dtype": str(volume.data.dtype),
                       "spacing": list(volume.spacing)},
            "preprocessing_runs": workers,
            "preprocessing": _summarize_workers(workers),
            "main_process_preprocessing": {n: dict(r.preprocessing) for n, r in renderers.items()},
            "encoding_bytes": {n: dict(r.encoding_bytes) for n, r in renderers.items()},
            "views": [],
        }
        if volpack_ok:
            case["volpack_quantization"] = {"bits": quant.bits, "offset": quant.offset, "step": quant.step}
        for v in views:
            enc = renderers[VARIANTS[0][0]].encoding_bytes
            used = sorted(set(axes_of[(v, VARIANTS[0][0])]))
            row = {"azimuth": v[0], "elevation": v[1], "axes_used": used,
                   "encoding_bytes_used_axes": int(sum(enc[a] for a in used)), "variants": {}}
            for vname, _, _ in VARIANTS:
                s = summarize_ours(sweeps[v][vname])
                s["sweeps"] = sweeps[v][vname]
                row["variants"][vname] = s
            if vp_runs[v]:
                row["volpack"] = summarize_volpack(vp_runs[v])
                row["volpack_runs"] = vp_runs[v]
                for vname in row["variants"]:
                    row["variants"][vname]["ratio_to_volpack"] = (
                        row["variants"][vname]["median_ms"] / row["volpack"]["median_ms"])
            dense = row["variants"]["dense"]["median_ms"]
            row["skip_gains"] = {vn: dense / row["variants"][vn]["median_ms"]
                                 for vn in ("runs only", "opaque only", "both skips")}
            case["views"].append(row)
        results["cases"].append(case)
        del renderers
        gc.collect()

    if env is None:
        print("no case could run (data files missing)")
        return 1
    env["loadavg_end"] = os.getloadavg()
    results["volpack_available"] = volpack_ok
    results["volpack_note"] = volpack_note
    results["wall_s"] = time.perf_counter() - t_start
    _print_results(results, volpack_ok)
    if args.json:
        _write_json_atomic(Path(args.json), results)
        print(f"\nwrote {args.json}")
    return 0


def _summarize_workers(workers) -> dict:
    if not workers:
        return {}

    def med(get):
        vals = [x for x in (get(w) for w in workers) if x is not None]
        return statistics.median(vals) if vals else None

    warm = lambda w: w["warm"]["preprocessing"]  # noqa: E731
    out = {
        "gradients_s": med(lambda w: warm(w).get("gradients")),
        "classification_s": med(lambda w: warm(w).get("classification")),
        "normals_s": med(lambda w: warm(w).get("normals")),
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


def _print_header(env, volpack_ok, volpack_note, frames, repeats):
    print("shearwarp-cl frame-time benchmark (bench/frame_time.py)")
    print(f"device      {env.get('device')}  [{env.get('platform_version')}; "
          f"{env.get('compute_units')} compute units]")
    print(f"CPU         {env['cpu']}; affinity {env['affinity_cpus']} CPUs")
    print(f"software    pyopencl {env['pyopencl']}, pocl-binary-distribution "
          f"{env['pocl_binary_distribution'] or '(not from PyPI)'}, numpy {env['numpy']}, "
          f"Python {env['python']}" + (f", env {env['env']}" if env["env"] else ""))
    if volpack_ok:
        print(f"baseline    {vp.device_string()}")
    else:
        print(f"baseline    VolPack not measured: {volpack_note}")
    print(f"conditions  {SIZE[0]}x{SIZE[1]}, shaded gray (Phong 0.15/0.75/0.3, shininess 20, one "
          f"directional light), min_voxel_opacity {MIN_VOXEL_OPACITY}, max_ray_opacity "
          f"{MAX_RAY_OPACITY}")
    print(f"            sweep: 1 warm-up + {frames} frames, azimuth +{STEP_DEG:g} deg/frame from the "
          f"case view; {repeats} repeat(s), ours and VolPack interleaved; load average at start "
          f"{' '.join(f'{x:.2f}' for x in env['loadavg_start'])}")
    print(flush=True)


def _print_results(results, volpack_ok):
    print()
    print("Preprocessing (fresh process, fresh Renderer; median of the repeats; seconds)")
    hdr = (f"{'volume':12s} {'gradients':>9s} {'classify':>8s} {'normals':>8s} {'encode':>14s} "
           f"{'upload':>7s} {'build':>6s} {'1st image':>9s} {'peak RSS':>9s} {'encoding':>9s}")
    print(hdr)
    for c in results["cases"]:
        p = c["preprocessing"]
        if not p:
            print(f"{c['name']:12s} (worker failed)")
            continue
        f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        ax = p["first_axis"]
        enc = f"{f(p['encoding_s'][ax])} ({ax}; 3: {p['encoding_all_axes_s']:.2f})"
        used = p["axes_used"]
        enc_b = sum(p["encoding_bytes_all_axes"][a] for a in used)
        print(f"{c['name']:12s} {f(p['gradients_s']):>9s} {f(p['classification_s']):>8s} "
              f"{f(p['normals_s']):>8s} {enc:>14s} {f(p['upload_s']):>7s} {f(p['kernel_build_s']):>6s} "
              f"{f(p['first_image_s']):>9s} {_fmt_mb(p['peak_rss_delta_bytes']):>6s} MB "
              f"{_fmt_mb(enc_b):>5s} MB")
    print("  upload = encoding to device buffers; build = kernel build (from PoCL's cache when warm), the "
          "cold upload minus the warm one;\n  1st image = Renderer() to first image on the cold renderer "
          "(all of the above); peak RSS = VmHWM delta over making the Renderer\n  and its first frame "
          "per principal axis used; encoding = bytes of the axes the sweeps use "
          f"({', '.join(c['name'] + ': ' + ''.join(c['preprocessing'].get('axes_used', [])) for c in results['cases'])}).")
    for c in results["cases"]:
        p = c["preprocessing"]
        if p:
            print(f"  first frames, {c['name']}: cold renderer {p['first_frame_cold_ms']:.0f} ms (upload, "
                  f"kernel build {1e3 * (p['kernel_build_s'] or 0):.0f} ms, warp-kernel build "
                  f"{p['warp_build_ms']:.0f} ms, first launches), next frame {p['second_frame_ms']:.1f} ms; "
                  f"a fresh renderer once the kernels are built: {p['first_frame_after_preprocessing_ms']:.1f} ms")
    if volpack_ok:
        print("VolPack preprocessing (median over its runs): ", end="")
        parts = []
        for c in results["cases"]:
            runs = [r for v in c["views"] for r in v.get("volpack_runs", [])]
            if runs:
                s = summarize_volpack(runs)
                pre = s["preprocess_s"]
                parts.append(f"{c['name']}: pack {pre['pack']:.3f} + normals {pre['normals']:.3f} + "
                             f"classify/RLE (3 axes) {pre['classify_rle']:.3f} = {pre['total']:.2f} s, "
                             f"RLE {_fmt_mb(s['rle_bytes'])} MB (3 axes), {s['materials']} material(s)")
        print("\n  " + "\n  ".join(parts))

    print()
    print("Frame time (ms; median of the per-sweep medians; p10-p90 over all frames; composite/warp "
          "are OpenCL events)")
    hdr = (f"{'case':24s} {'variant':12s} {'median':>7s} {'p10-p90':>13s} {'min':>6s} {'max':>7s} "
           f"{'comp':>6s} {'warp':>5s} {'host':>5s} {'enc MB':>6s}  {'axes':9s} {'/VolPack':>8s}")
    print(hdr)
    print("-" * len(hdr))
    for c in results["cases"]:
        for v in c["views"]:
            label = f"{c['name']} az{v['azimuth']:g} el{v['elevation']:g}"
            for vname, s in v["variants"].items():
                sp = s["spread_ms"]
                ratio = s.get("ratio_to_volpack")
                print(f"{label:24s} {vname:12s} {s['median_ms']:7.2f} "
                      f"{sp['p10']:6.2f}-{sp['p90']:<6.2f} {sp['min']:6.2f} {sp['max']:7.2f} "
                      f"{s['composite_ms']:6.2f} {s['warp_ms']:5.2f} {s['host_ms']:5.2f} "
                      f"{_fmt_mb(v['encoding_bytes_used_axes']):>6s}  {s['axes']:9s} "
                      f"{'-' if ratio is None else f'{ratio:.2f}':>8s}")
                label = ""
            if "volpack" in v:
                s = v["volpack"]
                sp = s["spread_ms"]
                rle = s["rle_bytes"]
                print(f"{'':24s} {'VolPack 1.0':12s} {s['median_ms']:7.2f} "
                      f"{sp['p10']:6.2f}-{sp['p90']:<6.2f} {sp['min']:6.2f} {sp['max']:7.2f} "
                      f"{'-':>6s} {'-':>5s} {s['shade_table_ms']:5.2f} {_fmt_mb(rle):>6s}  "
                      f"{s['axes']:9s} {1.0:8.2f}")
            mine = v["variants"][VARIANTS[0][0]]["median_by_axis"]
            line = "per-axis median: ours " + ", ".join(f"{a} {m['median_ms']:.2f}" for a, m in mine.items())
            if "volpack" in v:
                line += "; VolPack " + ", ".join(
                    f"{a} {m['median_ms']:.2f}" for a, m in v["volpack"]["median_by_axis"].items())
                if v["volpack"]["axes"] != v["variants"][VARIANTS[0][0]]["axes"]:
                    line += "  (principal-axis sequences differ)"
            print(f"{'':24s} {line}")
            g = v["skip_gains"]
            print(f"{'':24s} speed-up over dense: skip_runs alone x{g['runs only']:.2f}, skip_opaque "
                  f"alone x{g['opaque only']:.2f}, both x{g['both skips']:.2f}")
        print()
    print("comp/warp: OpenCL profiling events; host: factorization + per-frame tables (VolPack row: "
          "vpShadeTable per frame);\nenc MB: our encodings of the axes the sweep uses (VolPack row: its "
          "RLE of all 3 axes); axes: principal axis per frame, run-length.")
    if not volpack_ok:
        print(f"VolPack not measured: {results['volpack_note']}")
    env = results["environment"]
    print(f"load average at end {' '.join(f'{x:.2f}' for x in env['loadavg_end'])}; "
          f"wall {results['wall_s']:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
