"""Speed/accuracy trade study: every shear-warp knob against an exact ray-cast reference.

    .venv/bin/python bench/trade_study.py [--quick] [--size 256] [--frames 5] [--min-time 0.1]
                                          [--volumes NAME ...] [--out DIR]

Cases (data in ``<repo>/../shared/data``; a case whose file is missing is skipped, with the
reason printed): ``ct_head.nrrd`` with preset "ct-bone", ``mri_head_colin27.nii.gz`` with
preset "mri-skin", ``hydrogen.nrrd`` (float32 orbital density, values 0..1) with the hand-made
*translucent* gray transfer function :data:`HYDROGEN_TF` (``auto_transfer_function`` would make
the brightest 3 % an opaque surface, a third opaque-surface case; a translucent one is what
exercises ``min_voxel_opacity`` and ``max_ray_opacity``), and the CT head again with preset
"ct-bone-color" (colour: what ``voxel_precision`` "palette8" stores through its palette).
Shaded with the default ``Shading()`` (Phong 0.15 / 0.75 / 0.3, shininess 20, one directional
light); square images, ``--size`` pixels a side (default 256).

Views: from :func:`shearwarp_cl.metrics.worst_case_views` the principal-axis view (0, 0), 45°
about one axis (45, 0) and (0, 45), 45° about two (45, 45) and the body diagonal
(45, 35.26), plus the everyday view (30, 20).

Reference, per view: the ray caster (:class:`shearwarp_cl.raycast.RayCaster`), pre-classified
(the shear-warp path's own classified, shaded voxels, 14-bit normals, interpolated
trilinearly), step 1/8 voxel, early termination off, ``min_voxel_opacity`` 0: the exact
integral (to step 1/8) of the same pre-classified field shear-warp approximates. Its own
convergence is checked once per volume at the (45, 45) view against step 1/16. (The
``normal_bits`` rows are therefore measured against 14-bit normals, the finest the package has.)

Configurations: the shear-warp baseline (``min_voxel_opacity`` 0.05, ``max_ray_opacity`` 0.95,
``normal_bits`` 14, ``voxel_precision`` float32, ``slice_interpolation`` 1,
``intermediate_scale`` 1), then one knob at a time varied from it (see :data:`KNOBS`), and the
ray caster itself (pre-classified, baseline thresholds, early termination on) at steps 1, 1/2,
1/4, 1/8, and also 2 and 4 (where shear-warp's error is above even step 1's, only a coarser
step can match it). A knob value equal to the baseline is the baseline's own measurement.

Per configuration: one Renderer, timed *interleaved with the baseline's* (this 2-core machine
is shared, and background load comes and goes): per view one untimed frame of each (it builds
that principal axis's encoding), then 3 rounds of a block of the configuration's frames and a
block of the baseline's, the order flipping every round; a block is one untimed frame and then
at least ``ceil(--frames / 3)`` timed frames, more until ``--min-time / 3`` seconds have passed
(so >= ``--frames`` timed frames per view in all), all into one reused ``out`` array. Frame
time is the wall-clock ``frame_ms`` (factorization, tables, kernels, read-back); reported: the
median and p10-p90 over all timed frames of all views pooled (the spread therefore includes the
view dependence; per-view figures are in the JSON), and *delta time*: that median over the
median of the baseline frames interleaved with it. The baseline's own row pools its frames from
every pairing. Error: :func:`shearwarp_cl.metrics.image_error` (RGBA premultiplied, data range
1) of the configuration's last frame against the reference, mean over the views of rmse,
max_abs, psnr, ssim, and the worst view (lowest PSNR).

Speed-up over ray casting at matched quality, per volume: the fastest ray-cast step whose mean
PSNR is >= the shear-warp baseline's, and the ratio of its frame time to the baseline's (from
the interleaved timings); also the step where the ray caster's PSNR crosses the baseline's,
interpolated linearly in log step (time ratio interpolated in log), when the crossing lies
between two measured steps. Because the thresholds (shared by both methods) can dominate the
error, the same comparison is made with both thresholds off (``min_voxel_opacity`` 0,
``max_ray_opacity`` 1) in shear-warp and in the ray caster (rows "thresholds off").

Output: ``trade_study.json`` (everything: device, CPU, versions, conditions, every number),
``trade_study.md`` (the tables printed at the end), ``trade_study.png`` (frame time, log, vs
mean PSNR, one column per volume -- top: every configuration, bottom: zoomed on the shear-warp
knobs --, one marker per knob, each volume's Pareto front as a line).
``--quick``: one volume (the smallest present), views (45, 45) and (30, 20), 3 frames, written
to a temporary folder unless ``--out`` is given (a smoke test, under a minute).

Perspective rows (issue 7; ``bench/perspective_study.py`` says what they measure): per case,
shear-warp at fov 20, 40 and 60 against the perspective ray cast of the same camera, beside
parallel against the parallel ray cast, over the same views; at fov 40 also thresholds off and
the ray caster's steps (speed-up at matched PSNR); at fov 40 and 60 each perspective knob's
choices (resampling filter, depth of the unit-scale slice). ``--perspective-only`` runs just these rows
(no parallel knob rows), ``--no-perspective`` leaves them out; the plot gains a row of panels.
"""

from __future__ import annotations

import argparse
import gc
import io
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RESULTS = HERE / "results"

import frame_time  # noqa: E402  (bench/ is on the path when run as a script)
import perspective_study  # noqa: E402
from frame_time import _version  # noqa: E402
from benchlib import run_line, run_record  # noqa: E402
from shearwarp_cl import Camera, Renderer, Shading, TransferFunction, load_volume, preset  # noqa: E402
from shearwarp_cl.io import atomic_write_bytes, atomic_write_text  # noqa: E402
from shearwarp_cl.metrics import image_error, worst_case_views  # noqa: E402
from shearwarp_cl.raycast import RayCaster  # noqa: E402

#: Translucent gray transfer function for the hydrogen orbital density (values 0..1; median
#: 0.0007, 90th percentile 0.04, 99th 0.30): a faint haze over the outer lobes, rising to
#: 0.4 per voxel in the core; a ray through the core ends near opacity 0.97.
HYDROGEN_TF = TransferFunction(
    opacity=[(0.005, 0.0), (0.03, 0.02), (0.15, 0.08), (0.5, 0.2), (1.0, 0.4)],
    color=[(0.005, 0.5), (0.3, 1.0)],
)
HYDROGEN_TF_DESC = ("hand-made translucent gray: opacity (0.005, 0), (0.03, 0.02), (0.15, 0.08), "
                    "(0.5, 0.2), (1.0, 0.4); gray (0.005, 0.5), (0.3, 1.0)")

CASES = [
    # name, file, transfer function, description
    ("ct_head", "ct_head.nrrd", "ct-bone", 'preset "ct-bone"'),
    ("mri_colin27", "mri_head_colin27.nii.gz", "mri-skin", 'preset "mri-skin"'),
    ("hydrogen", "hydrogen.nrrd", HYDROGEN_TF, HYDROGEN_TF_DESC),
    # colour, for the palette8 storage (the default's for colour): the CT head again
    ("ct_head_color", "ct_head.nrrd", "ct-bone-color", 'preset "ct-bone-color"'),
]

_WCV = worst_case_views()
_DIAG = next(v for v in _WCV if v[0] == 45.0 and 30.0 < v[1] < 40.0)
VIEWS = [v for v in _WCV if v in {(0.0, 0.0), (45.0, 0.0), (0.0, 45.0), (45.0, 45.0), _DIAG}]
VIEWS.append((30.0, 20.0))
QUICK_VIEWS = [(45.0, 45.0), (30.0, 20.0)]

BASELINE = {"min_voxel_opacity": 0.05, "max_ray_opacity": 0.95, "normal_bits": 14,
            "voxel_precision": "float32", "slice_interpolation": 1, "intermediate_scale": 1}
KNOBS = [
    ("min_voxel_opacity", [0.0, 0.01, 0.02, 0.05, 0.1]),
    ("max_ray_opacity", [0.9, 0.95, 0.98, 0.99, 1.0]),
    ("normal_bits", [8, 10, 12, 14]),
    ("intermediate_scale", [1, 2]),
    ("slice_interpolation", [1, 2, 4]),
    ("voxel_precision", ["float32", "float16", "unorm8", "palette8"]),
]
#: The ray caster's steps: the study's 1, 1/2, 1/4, 1/8, and the coarser 4 and 2, so that the
#: matched-quality comparison can find a crossing where shear-warp is below even step 1.
RAYCAST_STEPS = [4.0, 2.0, 1.0, 0.5, 0.25, 0.125]
NO_THR = "thresholds off"            # shear-warp, min_voxel_opacity 0, max_ray_opacity 1
RC_NO_THR = "raycast, thresholds off"  # ray caster, same; at step 1/8 it is the reference
REFERENCE_STEP = 0.125
CONVERGENCE_STEP = 1.0 / 16.0


# --------------------------------------------------------------------------------------------
# utilities shared with marschner_lobb.py


def stats(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "p10": float(np.percentile(a, 10)),
            "p90": float(np.percentile(a, 90)), "min": float(a.min()), "max": float(a.max()),
            "n": int(a.size)}


def rounded(obj, digits: int = 6):
    """``obj`` with every float rounded to ``digits`` significant digits (smaller JSON)."""
    if isinstance(obj, float):
        return obj if not math.isfinite(obj) or obj == 0.0 else float(f"{obj:.{digits}g}")
    if isinstance(obj, dict):
        return {k: rounded(v, digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [rounded(v, digits) for v in obj]
    return obj


def write_atomic(path: Path, data, mode: str = "text") -> None:
    """Write ``data`` (str, bytes, or a JSON-able object with mode 'json', floats to 6
    significant digits) atomically, with the package's own temp-file-and-rename writer."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if mode == "json":
        atomic_write_text(path, json.dumps(rounded(data), indent=1, allow_nan=True) + "\n")
    elif mode == "bytes":
        atomic_write_bytes(path, data)
    else:
        atomic_write_text(path, data)


def save_figure_atomic(fig, path: Path, palette: bool = True, **kwargs) -> None:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", **kwargs)
    if palette:
        # 256-colour palette PNG: a plot has few colours, and this keeps the file small
        from PIL import Image

        buffer.seek(0)
        with Image.open(buffer) as im:
            small = im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT,
                                               dither=Image.Dither.NONE)
        buffer = io.BytesIO()
        small.save(buffer, format="PNG", optimize=True)
    write_atomic(path, buffer.getvalue(), mode="bytes")


def environment(renderer) -> dict:
    """frame_time.py's description of the machine and software, plus what this study adds."""
    env = frame_time.environment(renderer)
    env.update({
        "scikit_image": _version("scikit-image"),
        "shearwarp_cl": _version("shearwarp-cl"),
        "git_commit": _git_commit(),
        "shearwarp_cl_path": str(Path(sys.modules["shearwarp_cl"].__file__).resolve().parent),
    })
    env["loadavg_start"] = list(env["loadavg_start"])
    return env


def _git_commit():
    """Commit of the shearwarp_cl actually imported: its checkout's HEAD (flagged when the package
    or kernels differ from it), or the COMMIT file of an exported snapshot."""
    import subprocess

    import shearwarp_cl

    root = Path(shearwarp_cl.__file__).resolve().parents[1]
    if (root / "COMMIT").is_file():
        return (root / "COMMIT").read_text().strip() + f" (snapshot at {root})"
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=str(root), capture_output=True,
                             text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "shearwarp_cl", "kernels"],
                               cwd=str(root), capture_output=True, text=True, timeout=10)
        if out.returncode != 0:
            return None
        return out.stdout.strip() + (" (package or kernels modified)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def print_environment(env) -> None:
    print(f"device      {env['device']}  [{env['platform_version']}; {env['compute_units']} compute units]")
    print(f"CPU         {env['cpu']}; affinity {env['affinity_cpus']} CPUs")
    print(f"software    shearwarp-cl {env['shearwarp_cl']} ({env['git_commit']}), pyopencl "
          f"{env['pyopencl']}, pocl-binary-distribution {env['pocl_binary_distribution']}, numpy "
          f"{env['numpy']}, scikit-image {env['scikit_image']}, Python {env['python']}"
          + (f", env {env['env']}" if env["env"] else ""))


def mean_error(per_view: list[dict]) -> dict:
    """Mean over views of each metric, and the worst view (lowest PSNR)."""
    out = {}
    for key in ("rmse", "max_abs", "psnr", "ssim"):
        vals = [e[key] for e in per_view]
        out[key] = float(np.mean(vals)) if all(math.isfinite(v) for v in vals) else math.inf
    worst = min(per_view, key=lambda e: e["psnr"])
    out["worst_view"] = {k: worst[k] for k in ("view", "rmse", "max_abs", "psnr", "ssim")}
    out["max_abs_max"] = float(max(e["max_abs"] for e in per_view))
    return out


def _fmt_view(v) -> str:
    return f"{v[0]:g}/{v[1]:.4g}"


# --------------------------------------------------------------------------------------------
# the study


def _configs():
    """(knob, value, renderer kwargs, same-as-baseline) for every configuration."""
    out = [("baseline", "-", dict(BASELINE), True)]
    for knob, values in KNOBS:
        for value in values:
            kw = dict(BASELINE)
            kw[knob] = value
            out.append((knob, value, kw, value == BASELINE[knob]))
    for step in RAYCAST_STEPS:
        out.append(("raycast step", step, {"method": "raycast", "raycast_step": step,
                                           "min_voxel_opacity": BASELINE["min_voxel_opacity"],
                                           "max_ray_opacity": BASELINE["max_ray_opacity"]}, False))
    # secondary: both methods without thresholds (min_voxel_opacity 0, max_ray_opacity 1), where
    # the thresholds, shared by shear-warp and the ray caster above, dominate the error
    out.append((NO_THR, "shear-warp", dict(BASELINE, min_voxel_opacity=0.0, max_ray_opacity=1.0), False))
    for step in RAYCAST_STEPS:
        out.append((RC_NO_THR, step, {"method": "raycast", "raycast_step": step,
                                      "min_voxel_opacity": 0.0, "max_ray_opacity": 1.0}, False))
    return out


def _make_renderer(volume, tf, kw):
    kw = dict(kw)
    shading = Shading(normal_bits=kw.pop("normal_bits", 14))
    if kw.get("method") == "raycast":
        kw["raycast_classification"] = "pre"
    return Renderer(volume, tf, shading=shading, **kw)


MAX_FRAMES = 200
#: Matched quality: ray-cast PSNRs all within this of shear-warp's count as a tie.
TIE_DB = 0.1
#: Interleaved rounds per view: a block of a configuration's frames, a block of the baseline's,
#: the order flipping every round, so background load hits both alike.
ROUNDS = 3


def _block(renderer, cam, out, n, min_time) -> list[float]:
    """One untimed frame, then >= n timed frames (more until min_time s, <= MAX_FRAMES)."""
    size = out.shape[1::-1]
    renderer.render(cam, size=size, out=out)
    times = []
    t0 = time.perf_counter()
    while len(times) < n or (time.perf_counter() - t0 < min_time and len(times) < MAX_FRAMES):
        renderer.render(cam, size=size, out=out)
        times.append(renderer.timings["frame_ms"])
    return times


def measure(renderer, baseline, cameras, views, references, frames, out, min_time) -> dict:
    """Frame times of ``renderer`` interleaved with ``baseline`` (None: alone) and the error of
    its image against the reference, per view.

    Per view: one untimed frame of each (it builds that principal axis's encoding), then
    :data:`ROUNDS` rounds of a block of each (one untimed frame, then at least
    ``ceil(frames / ROUNDS)`` timed frames, more until ``min_time / ROUNDS`` seconds), the order
    flipping every round; the error is that of the last frame.
    """
    n = max(1, -(-frames // ROUNDS))
    own, paired, per_view, errors = [], [], [], []
    deterministic = True
    size = out.shape[1::-1]
    for view, cam, ref in zip(views, cameras, references):
        renderer.render(cam, size=size, out=out)
        first = out.copy()
        if baseline is not None:
            baseline.render(cam, size=size, out=out)
        t_own, t_base = [], []
        for rd in range(ROUNDS):
            order = [renderer, baseline] if rd % 2 == 0 else [baseline, renderer]
            for who in order:
                if who is None:
                    continue
                times = _block(who, cam, out, n, min_time / ROUNDS)
                (t_own if who is renderer else t_base).extend(times)
        renderer.render(cam, size=size, out=out)
        if not np.array_equal(first, out):
            deterministic = False
        own += t_own
        paired += t_base
        e = image_error(out, ref)
        e["view"] = list(view)
        errors.append(e)
        st = stats(t_own)
        pv = {"view": list(view), "frame_ms": {k: st[k] for k in ("median", "p10", "p90", "n")},
              "axis": renderer.timings.get("axis"), "error": e}
        if t_base:
            pv["baseline_frame_ms_median"] = float(np.median(t_base))
        per_view.append(pv)
    result = {"frame_ms": stats(own), "per_view": per_view, "error": mean_error(errors),
              "deterministic": deterministic}
    if paired:
        result["baseline_frame_ms"] = stats(paired)
        result["delta_time_ratio"] = result["frame_ms"]["median"] / result["baseline_frame_ms"]["median"]
        result["baseline_times"] = paired
    return result


def reference_images(volume, tf, cameras, views, size):
    """Exact pre-classified reference per view, and a convergence check at step 1/16."""
    base = Renderer(volume, tf, shading=Shading(normal_bits=14), min_voxel_opacity=0.0,
                    max_ray_opacity=1.0)
    classified = base.classified
    caster = RayCaster(base.runtime, volume, tf, base.shading, min_voxel_opacity=0.0,
                       max_ray_opacity=1.0, step=REFERENCE_STEP, classification="pre",
                       early_termination=False, classified=classified)
    refs, ms = [], []
    for cam in cameras:
        view, _ = base.factorize(cam, size)
        refs.append(caster.render(view.matrix, size, background_premultiplied=True,
                                  background=(0.0, 0.0, 0.0, 0.0)).copy())
        ms.append(caster.timings["frame_ms"])
    # convergence of the reference itself: step 1/8 vs 1/16 at (45, 45) (else the first view)
    k = next((i for i, v in enumerate(views) if tuple(v) == (45.0, 45.0)), 0)
    fine = RayCaster(base.runtime, volume, tf, base.shading, min_voxel_opacity=0.0,
                     max_ray_opacity=1.0, step=CONVERGENCE_STEP, classification="pre",
                     early_termination=False, classified=classified)
    view, _ = base.factorize(cameras[k], size)
    finer = fine.render(view.matrix, size, background_premultiplied=True,
                        background=(0.0, 0.0, 0.0, 0.0))
    conv = image_error(refs[k], finer)
    conv["view"] = list(views[k])
    del caster, fine, base
    return refs, {"frame_ms": stats(ms), "convergence_vs_step_1_16": conv}


def matched_quality(shear_warp, raycasts) -> dict:
    """Speed-up of a shear-warp configuration over the ray caster at matched mean PSNR.

    Time ratios come from the frames interleaved with the baseline (``delta_time_ratio``), so
    ray caster / shear-warp = their two ratios divided; frame times are the rows' own medians.
    """
    target = shear_warp["error"]["psnr"]
    t_sw = shear_warp["frame_ms"]["median"]
    q_sw = shear_warp["delta_time_ratio"]
    rows = sorted(((r["value"], r["error"]["psnr"], r["frame_ms"]["median"], r["delta_time_ratio"] / q_sw)
                   for r in raycasts), reverse=True)  # coarse -> fine
    out = {"shear_warp_psnr": target, "shear_warp_frame_ms": t_sw,
           "raycast": [{"step": s, "psnr": p, "frame_ms": t, "time_ratio_to_shear_warp": q}
                       for s, p, t, q in rows]}
    if all(math.isfinite(r[1]) and abs(r[1] - target) < TIE_DB for r in rows):
        s, p, t, q = min(rows, key=lambda r: r[3])
        out.update(verdict=f"tied (all steps within {TIE_DB:g} dB)", step=s, step_psnr=p,
                   step_frame_ms=t, speedup=q,
                   text=(f"tied: every step within {TIE_DB:g} dB of shear-warp's {target:.2f} dB (an "
                         f"error both share, e.g. the thresholds); fastest step {s:g} ({p:.2f} dB, "
                         f"{t:.1f} ms) = x{q:.2f} shear-warp's time"))
        return out
    ok = [row for row in rows if row[1] >= target]
    if not ok:
        best = max(rows, key=lambda r: r[1])
        s, p, t, q = min(rows, key=lambda r: r[3])
        out.update(verdict="ray caster never reaches it", step=None, speedup=None,
                   speedup_lower_bound=q,
                   text=(f"ray caster never reaches shear-warp's {target:.2f} dB (best: step "
                         f"{best[0]:g}, {best[1]:.2f} dB); even its fastest step ({s:g}, {t:.1f} ms) "
                         f"takes x{q:.2f} shear-warp's time: speed-up > x{q:.2f}"))
        return out
    s_fast, p_fast, t_fast, q_fast = min(ok, key=lambda r: r[3])
    out.update(step=s_fast, step_psnr=p_fast, step_frame_ms=t_fast, speedup=q_fast)
    head = (f"fastest step reaching {target:.2f} dB: {s_fast:g} ({_db(p_fast)} dB, {t_fast:.1f} ms) "
            f"= x{q_fast:.2f} shear-warp's time ({t_sw:.2f} ms)")
    if rows[0][1] >= target:
        out.update(verdict="ray caster always better",
                   text=f"ray caster always better, already at step {rows[0][0]:g}; {head}")
        return out
    # the crossing: the coarsest qualifying step and the next coarser (non-qualifying) one
    i = next(k for k, r in enumerate(rows) if r[1] >= target)
    (s1, p1, _, q1), (s0, p0, _, q0) = rows[i], rows[i - 1]
    out["verdict"] = "matched"
    if not math.isfinite(p1):
        out["text"] = f"{head}; no interpolation (step {s1:g} is the reference itself)"
        return out
    f = (target - p0) / (p1 - p0)
    s_x = math.exp(math.log(s0) + f * (math.log(s1) - math.log(s0)))
    q_x = math.exp(math.log(q0) + f * (math.log(q1) - math.log(q0)))
    out.update(interpolated_step=s_x, interpolated_speedup=q_x,
               text=f"{head}; crossing interpolated at step {s_x:.3g}: x{q_x:.2f}")
    return out


def run_case(name, path, volume, tf, views, frames, size, min_time, perspective=True,
             parallel=True) -> dict:
    if not parallel:
        return {"name": name, "file": str(path.name), "volume": _volume_record(volume),
                "transfer_function": _tf_record(name, tf), "configs": [],
                "perspective": perspective_study.run(volume, tf, views, size, frames, min_time,
                                                     sys.modules[__name__])}
    cameras = [Camera.orbit(azimuth=a, elevation=e) for a, e in views]
    size_wh = (size, size)
    out = np.empty((size, size, 4), np.float32)
    t0 = time.perf_counter()
    refs, ref_info = reference_images(volume, tf, cameras, views, size_wh)
    ref_info["seconds"] = time.perf_counter() - t0
    conv = ref_info["convergence_vs_step_1_16"]
    print(f"  reference: ray caster pre-classified, step 1/8, no early termination, thresholds 0/1; "
          f"{ref_info['frame_ms']['median']:.0f} ms a view; vs step 1/16 at "
          f"{_fmt_view(conv['view'])}: PSNR {conv['psnr']:.1f} dB, max abs {conv['max_abs']:.4f}",
          flush=True)
    results, baseline_renderer, baseline = [], None, None
    for knob, value, kw, is_base in _configs():
        if is_base and knob != "baseline":
            results.append({"knob": knob, "value": value, "same_as_baseline": True})
            continue
        gc.collect()
        t = time.perf_counter()
        r = _make_renderer(volume, tf, kw)
        m = measure(r, baseline_renderer, cameras, views, refs, frames, out, min_time)
        m.update(knob=knob, value=value, config={k: v for k, v in kw.items()},
                 same_as_baseline=knob == "baseline", setup_and_measure_s=time.perf_counter() - t,
                 preprocessing_s={k: float(v) for k, v in r.preprocessing.items()},
                 encoding_bytes=dict(r.encoding_bytes))
        results.append(m)
        e = m["error"]
        ratio = f"x{m['delta_time_ratio']:.2f}" if "delta_time_ratio" in m else "x1"
        print(f"  {knob:23s} {_val(value):10s} {m['frame_ms']['median']:7.2f} ms "
              f"({m['frame_ms']['p10']:.2f}-{m['frame_ms']['p90']:.2f}) {ratio:>6s}  PSNR "
              f"{_db(e['psnr']):>6s} dB  SSIM {e['ssim']:.4f}  max {e['max_abs']:.3f}  worst "
              f"{_fmt_view(e['worst_view']['view'])} {_db(e['worst_view']['psnr'])} dB  "
              f"[{m['setup_and_measure_s']:.1f} s]", flush=True)
        if not m["deterministic"]:
            print(f"  WARNING: {knob}={value}: the last frame of a view differs from its first",
                  flush=True)
        if knob == "baseline":
            baseline, baseline_renderer = m, r
        else:
            del r
    del baseline_renderer
    # The baseline's own frame time: all its frames, interleaved with every other configuration.
    pooled = [t for row in results if "baseline_times" in row for t in row.pop("baseline_times")]
    per_pair = [row["baseline_frame_ms"]["median"] for row in results if "baseline_frame_ms" in row]
    baseline["frame_ms_alone"] = baseline["frame_ms"]
    baseline["frame_ms"] = stats(pooled)
    baseline["delta_time_ratio"] = 1.0
    stability = {"pooled": baseline["frame_ms"], "per_pairing_median_min": min(per_pair),
                 "per_pairing_median_max": max(per_pair)}
    print(f"  baseline over the run: {baseline['frame_ms']['median']:.2f} ms pooled "
          f"({baseline['frame_ms']['n']} frames), its median per pairing "
          f"{min(per_pair):.2f}-{max(per_pair):.2f} ms", flush=True)
    for i, row in enumerate(results):
        if row.get("same_as_baseline") and row["knob"] != "baseline":
            copy = {k: v for k, v in baseline.items() if k not in ("knob", "value")}
            copy.update(knob=row["knob"], value=row["value"], same_as_baseline=True)
            results[i] = copy
    base_psnr = baseline["error"]["psnr"]
    for row in results:
        row["delta_psnr_db"] = row["error"]["psnr"] - base_psnr
    raycasts = [r for r in results if r["knob"] == "raycast step"]
    mq = matched_quality(baseline, raycasts)
    print(f"  matched quality: {mq['text']}", flush=True)
    mq0 = matched_quality(next(r for r in results if r["knob"] == NO_THR),
                          [r for r in results if r["knob"] == RC_NO_THR])
    print(f"  matched quality, thresholds off in both: {mq0['text']}", flush=True)
    extra = {}
    if perspective:
        extra["perspective"] = perspective_study.run(volume, tf, views, size, frames, min_time,
                                                     sys.modules[__name__])
    return {
        "name": name, "file": str(path.name),
        "volume": _volume_record(volume),
        "transfer_function": _tf_record(name, tf),
        **extra,
        "reference": ref_info,
        "configs": results,
        "baseline_stability": stability,
        "matched_quality": mq,
        "matched_quality_thresholds_off": mq0,
        "seconds": time.perf_counter() - t0,
    }


def _volume_record(volume) -> dict:
    return {"shape": list(volume.shape), "dtype": str(volume.data.dtype),
            "spacing": list(volume.spacing), "value_range": list(map(float, volume.value_range))}


def _tf_record(name, tf) -> dict:
    return {"opacity": [list(map(float, p)) for p in tf.opacity_points],
            "description": next(c[3] for c in CASES if c[0] == name)}


# --------------------------------------------------------------------------------------------
# reporting


def _step(x) -> str:
    return f"1/{round(1 / x):d}" if x < 1 else f"{x:g}"


def _db(x) -> str:
    return f"{x:.2f}" if math.isfinite(x) else "∞"


def _val(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _frame_cell(f) -> str:
    """A frame-time cell: median (p10–p90), ms."""
    return f"{f['median']:.2f} ({f['p10']:.2f}–{f['p90']:.2f})"


def _worst_cell(e) -> str:
    """A worst-view cell: its PSNR (its view)."""
    return f"{_db(e['worst_view']['psnr'])} ({_fmt_view(e['worst_view']['view'])})"


def markdown(results) -> str:
    c = results["conditions"]
    env = results["environment"]
    lines = [
        "# Shear-warp trade study (`bench/trade_study.py`)",
        "",
        f"Device: {env['device']} ({env['compute_units']} compute units; {env['cpu']}). "
        f"{c['size']}×{c['size']} images, shaded (`Shading()` defaults; gray but for the colour case), views "
        f"{', '.join(_fmt_view(v) for v in c['views'])} (azimuth/elevation). "
        f"Frame time: median (p10–p90) of ≥ {c['frames']} frames per view (more until "
        f"{c['min_time_per_view_s']:g} s), all views pooled, wall clock incl. read-back; Δ time: "
        "ratio to the baseline frames timed interleaved with it (3 rounds per view, order "
        "flipping), the baseline's row pools all of those. Error vs the reference (pre-classified ray caster, "
        "step 1/8, no early termination, no thresholds): mean over the views; *worst* = the view "
        "with the lowest PSNR. Δ vs the shear-warp baseline (min_voxel_opacity 0.05, "
        "max_ray_opacity 0.95, normal_bits 14, float32, slice_interpolation 1, intermediate_scale 1).",
        "",
    ]
    parallel_cases = [case for case in results["cases"] if case["configs"]]
    for case in parallel_cases:
        ref = case["reference"]["convergence_vs_step_1_16"]
        lines += [f"## {case['name']} ({case['file']}, {'×'.join(map(str, case['volume']['shape'][::-1]))}, "
                  f"{case['transfer_function']['description']})", "",
                  f"Reference converged to {ref['psnr']:.1f} dB PSNR (step 1/8 vs 1/16 at "
                  f"{_fmt_view(ref['view'])}). Baseline's median frame time per pairing: "
                  f"{case['baseline_stability']['per_pairing_median_min']:.2f}–"
                  f"{case['baseline_stability']['per_pairing_median_max']:.2f} ms.", "",
                  "| knob | value | frame ms (p10–p90) | Δ time | PSNR dB | Δ PSNR | worst view PSNR | "
                  "SSIM | max abs |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in case["configs"]:
            e = r["error"]
            f = r["frame_ms"]
            val = _val(r["value"]) + (" (baseline)" if r["same_as_baseline"] and r["knob"] != "baseline" else "")
            lines.append(
                f"| {r['knob']} | {val} | {_frame_cell(f)} | "
                f"×{r['delta_time_ratio']:.2f} | {_db(e['psnr'])} | "
                f"{r['delta_psnr_db']:+.2f} | {_worst_cell(e)} | "
                f"{e['ssim']:.4f} | {e['max_abs']:.3f} |")
        lines.append("")
    if not parallel_cases:
        return "\n".join(lines + perspective_study.markdown(results["cases"], sys.modules[__name__]))
    lines += ["## Speed-up over ray casting at matched quality", "",
              "Fastest pre-classified ray-cast step (baseline thresholds, early termination) whose "
              "mean PSNR is ≥ the shear-warp baseline's; speed-up = its frame time / the baseline's "
              "(interleaved timings). *Interpolated*: the crossing step, linear in log step "
              "(time ratio in log).", "",
              "*Thresholds off*: the same with min_voxel_opacity 0 and max_ray_opacity 1 in both "
              "(the ray caster at step 1/8 is then the reference itself, ∞ dB). With "
              "max_ray_opacity 1 a ray stops only where its float32 opacity rounds to exactly 1, "
              "which on opaque data happens at coarse steps but not at fine ones (the last "
              "increment is below half an ulp), so those rows' times jump between steps.", "",
              "| volume | thresholds | shear-warp PSNR | shear-warp ms | ray caster PSNR at steps "
              f"{', '.join(_step(x) for x in RAYCAST_STEPS)} | verdict | fastest qualifying step | speed-up | interpolated step | "
              "interpolated speed-up |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for case in parallel_cases:
        for label, mq in (("0.05 / 0.95", case["matched_quality"]),
                          ("off", case["matched_quality_thresholds_off"])):
            rc = ", ".join(_db(r["psnr"]) for r in mq["raycast"])
            step = "-" if mq.get("step") is None else f"{mq['step']:g}"
            sp = (f"×{mq['speedup']:.2f}" if mq.get("speedup") is not None
                  else f"> ×{mq['speedup_lower_bound']:.1f}")
            ist = f"{mq['interpolated_step']:.3g}" if "interpolated_step" in mq else "-"
            isp = f"×{mq['interpolated_speedup']:.2f}" if "interpolated_speedup" in mq else "-"
            lines.append(f"| {case['name']} | {label} | {mq['shear_warp_psnr']:.2f} | "
                         f"{mq['shear_warp_frame_ms']:.2f} | {rc} | {mq['verdict']} | {step} | {sp} | "
                         f"{ist} | {isp} |")
    lines.append("")
    lines += perspective_study.markdown(results["cases"], sys.modules[__name__])
    return "\n".join(lines)


MARKERS = {
    # knob: marker, face colour, size, label colour
    "baseline": ("*", "black", 220, "black"),
    "min_voxel_opacity": ("o", "tab:blue", 55, "tab:blue"),
    "max_ray_opacity": ("s", "tab:orange", 50, "tab:orange"),
    "normal_bits": ("^", "tab:green", 60, "tab:green"),
    "intermediate_scale": ("D", "tab:purple", 50, "tab:purple"),
    "slice_interpolation": ("v", "tab:red", 60, "tab:red"),
    "voxel_precision": ("P", "tab:brown", 70, "tab:brown"),
    "raycast step": ("X", "tab:gray", 75, "dimgray"),
    NO_THR: ("*", "gold", 220, "darkgoldenrod"),
    RC_NO_THR: ("X", "white", 75, "dimgray"),
}
#: Label offsets (points) per knob, so labels of nearby points from different knobs spread out.
OFFSETS = {"min_voxel_opacity": (6, 4), "max_ray_opacity": (6, -10), "normal_bits": (-14, 6),
           "intermediate_scale": (6, 4), "slice_interpolation": (6, -10), "voxel_precision": (-22, -12),
           "raycast step": (6, 4), NO_THR: (8, -3), RC_NO_THR: (6, 4)}


def pareto_front(points):
    """Points (time, psnr) not dominated (no other is at least as fast and at least as good)."""
    front, best = [], -math.inf
    for t, p in sorted(points, key=lambda q: (q[0], -q[1])):
        if p > best:
            front.append((t, p))
            best = p
    return front


def _panel(ax, rows, front, ylim=None, labels=True):
    ax.plot(*zip(*front), "-", color="0.55", lw=1.6, zorder=1, label="Pareto front")
    for knob, (marker, colour, size, text_colour) in MARKERS.items():
        sel = [r for r in rows if r["knob"] == knob]
        if not sel:
            continue
        ax.scatter([r["frame_ms"]["median"] for r in sel], [r["error"]["psnr"] for r in sel],
                   marker=marker, color=colour, s=size, zorder=3, edgecolors="k", linewidths=0.5,
                   label=knob if knob != NO_THR else "thresholds off (shear-warp)")
        if not labels or knob == "baseline":
            continue
        for r in sel:
            y = r["error"]["psnr"]
            if ylim is not None and not (ylim[0] <= y <= ylim[1]):
                continue
            text = "thr. off" if knob == NO_THR else _val(r["value"])
            ax.annotate(text, (r["frame_ms"]["median"], y), textcoords="offset points",
                        xytext=OFFSETS.get(knob, (5, 3)), fontsize=7.5, color=text_colour)
    ax.set_xscale("log")
    ax.grid(True, which="both", alpha=0.3)
    if ylim is not None:
        ax.set_ylim(*ylim)


def plot(results, path: Path) -> None:
    """Top row: every configuration; bottom row: zoomed on the shear-warp knobs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = results["cases"]
    ncol = len(cases)
    parallel_rows = 2 if any(case["configs"] for case in cases) else 0
    perspective_rows = 1 if any(case.get("perspective") for case in cases) else 0
    nrow = parallel_rows + perspective_rows
    fig, axes = plt.subplots(nrow, ncol, figsize=(max(6.0 * ncol, 9.0), 5.0 * nrow), squeeze=False)
    if perspective_rows:
        perspective_study.plot_row(axes[parallel_rows], cases, sys.modules[__name__])
    for col, case in enumerate(cases if parallel_rows else []):
        rows = [r for r in case["configs"] if not (r["same_as_baseline"] and r["knob"] != "baseline")]
        rows = [r for r in rows if math.isfinite(r["error"]["psnr"])]  # the reference itself: not drawn
        front = pareto_front([(r["frame_ms"]["median"], r["error"]["psnr"]) for r in rows])
        top, bottom = axes[0][col], axes[1][col]
        _panel(top, rows, front)
        top.set_title(f"{case['name']} ({'×'.join(map(str, case['volume']['shape'][::-1]))}): all",
                      fontsize=11)
        sw = [r["error"]["psnr"] for r in rows
              if r["knob"] not in ("raycast step", RC_NO_THR, NO_THR)]
        lo, hi = min(sw), max(sw)
        pad = max(0.6, 0.08 * (hi - lo))
        _panel(bottom, rows, front, ylim=(lo - pad, hi + pad))
        bottom.set_title(f"{case['name']}: zoom on the shear-warp knobs", fontsize=11)
        bottom.set_xlabel("frame time, ms (median, log scale)")
        for ax in (top, bottom):
            ax.set_ylabel("PSNR vs reference, dB (mean over views)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    if parallel_rows:
        fig.legend(handles, labels, loc="lower center", ncol=min(6 if ncol > 1 else 3, len(labels)),
                   fontsize=9, frameon=False)
    env = results["environment"]
    title = ("Shear-warp knobs one at a time from the baseline (black star) and the ray caster"
             if parallel_rows else "Perspective shear-warp against the perspective ray cast")
    fig.suptitle(f"{title}; "
                 f"{results['conditions']['size']}² images\n{env['device']}, {env['compute_units']} "
                 f"compute units", fontsize=11)
    fig.tight_layout(rect=(0, 0.07 * parallel_rows / nrow, 1, 0.95))
    save_figure_atomic(fig, path, dpi=80)
    plt.close(fig)


# --------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: one volume, views 45/45 and 30/20, 3 frames, temp output")
    ap.add_argument("--size", type=int, default=256, help="image side in pixels (default 256)")
    ap.add_argument("--frames", type=int, default=None, help="timed frames per view (default 5; quick 3)")
    ap.add_argument("--min-time", type=float, default=None,
                    help="keep timing a view until this many seconds have passed (default 0.1; quick "
                         f"0.02), at most {MAX_FRAMES} frames")
    ap.add_argument("--volumes", nargs="+", choices=[c[0] for c in CASES], help="subset of the cases")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--perspective-only", action="store_true",
                       help="only the perspective rows (fov 20/40/60 against the perspective ray cast)")
    which.add_argument("--no-perspective", action="store_true", help="leave the perspective rows out")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default bench/results; --quick: a temporary folder)")
    args = ap.parse_args(argv)
    if args.size < 16:
        ap.error("--size must be at least 16")
    frames = args.frames or (3 if args.quick else 5)
    min_time = args.min_time if args.min_time is not None else (0.02 if args.quick else 0.1)
    if frames < 1:
        ap.error("--frames must be >= 1")
    views = QUICK_VIEWS if args.quick else VIEWS
    out_dir = args.out or (Path(tempfile.gettempdir()) / "shearwarp_trade_study_quick" if args.quick
                           else RESULTS)
    cases = [c for c in CASES if args.volumes is None or c[0] in args.volumes]
    if args.quick and args.volumes is None:
        cases = sorted(cases, key=lambda c: (DATA / c[1]).stat().st_size if (DATA / c[1]).exists()
                       else math.inf)[:1]
    t_start = time.perf_counter()
    print("shearwarp-cl speed/accuracy trade study (bench/trade_study.py)", flush=True)
    env_holder: dict = {"env": None}
    done, skipped = [], []
    for name, fname, tf, desc in cases:
        path = DATA / fname
        if not path.exists():
            reason = f"{path} not found"
            print(f"skip {name}: {reason}", flush=True)
            skipped.append({"name": name, "reason": reason})
            continue
        volume = load_volume(path)
        tf = preset(tf) if isinstance(tf, str) else tf
        if env_holder["env"] is None:
            # the device line before the first case's numbers (a Renderer classifies lazily: cheap)
            env_holder["env"] = environment(Renderer(volume, tf))
            print_environment(env_holder["env"])
            print(f"conditions  {args.size}x{args.size}, shaded (Shading() defaults; gray but for the colour case), views "
                  f"{', '.join(_fmt_view(v) for v in views)}; 1 warm-up + {frames} timed frames per "
                  f"view (more until {min_time:g} s, at most {MAX_FRAMES}); load average {' '.join(f'{x:.2f}' for x in env_holder['env']['loadavg_start'])}",
                  flush=True)
        print(f"\n{name}: {fname}, {desc}", flush=True)
        done.append(run_case(name, path, volume, tf, views, frames, args.size, min_time,
                             perspective=not args.no_perspective,
                             parallel=not args.perspective_only))
        del volume
        gc.collect()
    if not done:
        print("no case could run (data files missing)")
        return 1
    env = env_holder["env"]
    env["loadavg_end"] = list(os.getloadavg())
    results = {
        "script": "bench/trade_study.py",
        "argv": sys.argv[1:],
        "environment": env,
        "conditions": {
            "size": args.size, "frames_per_view": frames, "frames": frames,
            "min_time_per_view_s": min_time, "max_frames_per_view": MAX_FRAMES, "views": [list(v) for v in views],
            "shading": "Shading() defaults: Phong ambient 0.15, diffuse 0.75, specular 0.3, shininess 20, "
                       "one directional light; gray",
            "reference": {"method": "raycast", "classification": "pre", "step": REFERENCE_STEP,
                          "early_termination": False, "min_voxel_opacity": 0.0, "max_ray_opacity": 1.0,
                          "normal_bits": 14, "convergence_check_step": CONVERGENCE_STEP},
            "baseline": BASELINE, "knobs": KNOBS, "raycast_steps": RAYCAST_STEPS,
            "timing": "wall-clock frame_ms; per view 3 rounds of a block of the config's and a block "
                      "of the baseline's frames (order flipping; one untimed frame per block); median "
                      "and p10-p90 over all timed frames of all views pooled; delta_time_ratio = "
                      "median / median of the interleaved baseline frames; one reused out array",
            "error": "image_error (premultiplied RGBA, data range 1) of the last frame; mean over "
                     "views; worst view = lowest PSNR",
            "perspective": (None if args.no_perspective else
                            {"fovs": perspective_study.FOVS, "detail_fov": perspective_study.DETAIL_FOV,
                             "bar_db": perspective_study.BAR_DB,
                             "camera": "Camera.orbit(azimuth, elevation, fov=fov): the eye where "
                                       "the bounding sphere fits the image at zoom 1",
                             "reference": "perspective ray caster of the same camera, as the "
                                          "parallel reference"}),
            "parallel_rows": not args.perspective_only,
        },
        "skipped": skipped,
        "cases": done,
        "wall_s": time.perf_counter() - t_start,
        "run": run_record(),
    }
    md = run_line(results["run"], "bench/trade_study.py") + markdown(results)
    print("\n" + md)
    out_dir.mkdir(parents=True, exist_ok=True)
    # --perspective-only writes beside the full study's files, not over them
    stem = "trade_study_perspective" if args.perspective_only else "trade_study"
    write_atomic(out_dir / f"{stem}.json", results, mode="json")
    write_atomic(out_dir / f"{stem}.md", md)
    plot(results, out_dir / f"{stem}.png")
    print(f"wrote {out_dir / f'{stem}.json'}, {out_dir / f'{stem}.md'}, {out_dir / f'{stem}.png'}")
    print(f"load average at end {' '.join(f'{x:.2f}' for x in env['loadavg_end'])}; wall "
          f"{results['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
