"""The trade study's perspective rows (issue 7): perspective shear-warp against the perspective
ray cast, beside parallel shear-warp against the parallel ray cast.

Used by ``bench/trade_study.py`` (``--perspective-only`` runs just these rows); the functions
here take one volume and transfer function and return JSON-able dicts.

Per case, for each field of view in :data:`FOVS` (0 = the parallel view, the comparison) and
each of the study's views: the reference is the perspective ray caster (pre-classified, the
shear-warp path's own classified and shaded voxels, step 1/8 voxel, early termination off,
thresholds 0 / 1: the exact integral of the field shear-warp approximates) of the same camera,
``Camera.orbit(azimuth, elevation, fov=fov)`` (the eye where the bounding sphere fits the image
at zoom 1). Its convergence is checked once, at the widest field of view and the first view,
against step 1/16.

Rows:

- ``fov`` rows: shear-warp with the study's baseline knobs (``min_voxel_opacity`` 0.05,
  ``max_ray_opacity`` 0.95, 14-bit normals, float32 voxels), one Renderer for every field of
  view (the same encodings); frames timed in blocks alternating with the parallel view's of
  the same renderer (``delta_time_ratio``: perspective / parallel). ``delta_psnr_db``:
  perspective PSNR minus parallel's; the issue's bar is >= -1 dB (``passes``).
- at :data:`DETAIL_FOV` only: thresholds off (0 / 1) in shear-warp, and the ray caster at the
  study's steps (baseline thresholds, early termination on; and thresholds off) for the
  speed-up at matched PSNR, timed interleaved with the perspective shear-warp baseline.
- ``choice`` rows, at each of :data:`CHOICE_FOVS`: the perspective knobs of :data:`CHOICES`,
  one at a time, the rest at the baseline -- the resampling filter (``perspective_filter``:
  "auto", bilinear down to scale 0.5 and the voxel-footprint tent below; "bilinear" at every
  scale; "tent" at every shrunk slice) and the depth of the slice kept at scale 1
  (``perspective_unit_depth``: 0 the nearest slice, the intermediate image at its smallest;
  0.25 the default; 0.5 the middle slice) -- each timed interleaved with the baseline at that
  field of view (``delta_time_ratio``) and compared with parallel (``delta_vs_parallel_db``,
  ``passes``: the issue's bar).
"""

from __future__ import annotations

import gc
import math
import time

import numpy as np

from shearwarp_cl import Camera, Shading
from shearwarp_cl.metrics import image_error
from shearwarp_cl.raycast import RayCaster

#: Fields of view (degrees) of the perspective rows; 0 is the parallel comparison.
FOVS = [0.0, 20.0, 40.0, 60.0]
#: The field of view of the thresholds and ray-caster rows.
DETAIL_FOV = 40.0
#: The issue's accuracy bar: perspective PSNR no worse than parallel's minus this.
BAR_DB = 1.0
#: Fields of view of the choice rows.
CHOICE_FOVS = [40.0, 60.0]
#: The perspective knobs of the choice rows and their values (the first is the default).
CHOICES = [("perspective_filter", ["auto", "bilinear", "tent"]),
           ("perspective_unit_depth", [0.25, 0.0, 0.5])]


def cameras(views, fov):
    return [Camera.orbit(azimuth=a, elevation=e, fov=fov) for a, e in views]


def references(volume, tf, classified, runtime, cams, size, step, convergence_step=None):
    """The ray-cast reference image of each camera (pre-classified, no early termination, no
    thresholds), its frame times, and (with ``convergence_step``) the first camera's image
    error against that finer step."""
    shading = Shading(normal_bits=14)
    caster = RayCaster(runtime, volume, tf, shading, min_voxel_opacity=0.0, max_ray_opacity=1.0,
                       step=step, classification="pre", early_termination=False,
                       classified=classified)
    refs, ms = [], []
    for cam in cams:
        refs.append(caster.render(cam, size).copy())
        ms.append(caster.timings["frame_ms"])
    info = {"frame_ms_median": float(np.median(ms))}
    if convergence_step is not None:
        fine = RayCaster(runtime, volume, tf, shading, min_voxel_opacity=0.0, max_ray_opacity=1.0,
                         step=convergence_step, classification="pre", early_termination=False,
                         classified=classified)
        info["convergence"] = image_error(refs[0], fine.render(cams[0], size))
    return refs, info


def _errors(renderer, cams, refs, views, out):
    per_view = []
    size = out.shape[1::-1]
    for view, cam, ref in zip(views, cams, refs):
        renderer.render(cam, size=size, out=out)
        e = image_error(out, ref)
        e["view"] = list(view)
        e["axis"] = renderer.timings.get("axis")
        per_view.append(e)
    return per_view


def _alternating(renderer, cams, other_cams, out, frames, min_time, block, rounds):
    """Frame times of ``renderer`` on ``cams`` and on ``other_cams`` (each camera's blocks
    alternating with its partner's, the order flipping every round): two lists."""
    mine, theirs = [], []
    n = max(1, -(-frames // rounds))
    for cam, other in zip(cams, other_cams):
        for rd in range(rounds):
            order = [(cam, mine), (other, theirs)] if rd % 2 == 0 else [(other, theirs), (cam, mine)]
            for c, into in order:
                into.extend(block(renderer, c, out, n, min_time / rounds))
    return mine, theirs


def run(volume, tf, views, size, frames, min_time, study, detail=True, choices=True) -> dict:
    """The perspective rows of one case (see the module notes). ``study`` is the trade_study
    module (its baseline, steps, timing, statistics and matched-quality helpers)."""
    t0 = time.perf_counter()
    size_wh = (size, size)
    out = np.empty((size, size, 4), np.float32)
    baseline_kw = dict(study.BASELINE)
    renderer = study._make_renderer(volume, tf, baseline_kw)
    classified = renderer.classified
    widest = max(FOVS)
    all_cams = {fov: cameras(views, fov) for fov in FOVS}
    refs, ref_info = {}, {}
    for fov in FOVS:
        refs[fov], ref_info[fov] = references(
            volume, tf, classified, renderer.runtime, all_cams[fov], size_wh, study.REFERENCE_STEP,
            study.CONVERGENCE_STEP if fov == widest else None)
    conv = ref_info[widest]["convergence"]
    print(f"  perspective reference: ray caster, step 1/8, fovs {', '.join(f'{f:g}' for f in FOVS)}; "
          f"vs step 1/16 at fov {widest:g}, {study._fmt_view(views[0])}: PSNR {conv['psnr']:.1f} dB",
          flush=True)

    rows = []
    parallel_cams = all_cams[0.0]
    for view, cam in zip(views, parallel_cams):   # builds every principal axis's encoding
        renderer.render(cam, size=size_wh, out=out)
    parallel_errors = _errors(renderer, parallel_cams, refs[0.0], views, out)
    parallel_psnr = study.mean_error(parallel_errors)["psnr"]
    for fov in FOVS:
        per_view = _errors(renderer, all_cams[fov], refs[fov], views, out)
        error = study.mean_error(per_view)
        row = {"kind": "fov", "fov": fov, "config": "shear-warp baseline", "error": error,
               "per_view": per_view, "delta_psnr_db": error["psnr"] - parallel_psnr,
               "delta_psnr_per_view_db": [p["psnr"] - q["psnr"]
                                          for p, q in zip(per_view, parallel_errors)]}
        row["passes"] = bool(row["delta_psnr_db"] >= -BAR_DB)
        if fov > 0.0:
            mine, theirs = _alternating(renderer, all_cams[fov], parallel_cams, out, frames,
                                        min_time, study._block, study.ROUNDS)
            row["frame_ms"] = study.stats(mine)
            row["parallel_frame_ms"] = study.stats(theirs)
            row["delta_time_ratio"] = row["frame_ms"]["median"] / row["parallel_frame_ms"]["median"]
        rows.append(row)
        _print_row(row, study)
    parallel_row = rows[0]
    timed = [r["parallel_frame_ms"]["median"] for r in rows if "parallel_frame_ms" in r]
    parallel_row["frame_ms"] = {"median": float(np.median(timed))} if timed else None
    parallel_row["delta_time_ratio"] = 1.0

    result = {"fovs": FOVS, "detail_fov": DETAIL_FOV, "bar_db": BAR_DB, "rows": rows,
              "reference": {f"{fov:g}": info for fov, info in ref_info.items()},
              "passes": all(r["passes"] for r in rows)}
    if detail:
        result.update(_detail(volume, tf, views, size_wh, frames, min_time, study, renderer,
                              all_cams[DETAIL_FOV], refs[DETAIL_FOV], out))
    if choices:
        result["choice_rows"] = choice_rows(
            volume, tf, views, frames, min_time, study, renderer,
            {fov: all_cams[fov] for fov in CHOICE_FOVS}, {fov: refs[fov] for fov in CHOICE_FOVS},
            parallel_psnr, out)
    result["seconds"] = time.perf_counter() - t0
    del renderer
    gc.collect()
    return result


def _detail(volume, tf, views, size_wh, frames, min_time, study, baseline, cams, refs, out):
    """Thresholds and ray-caster rows at DETAIL_FOV, timed against ``baseline``."""
    def timed(renderer, knob, value, kw):
        m = study.measure(renderer, baseline, cams, views, refs, frames, out, min_time)
        m.pop("baseline_times", None)
        m.update(knob=knob, value=value, fov=DETAIL_FOV, config=dict(kw))
        _print_row(m, study)
        return m

    rows = []
    base = study.measure(baseline, None, cams, views, refs, frames, out, min_time)
    base.update(knob="baseline", value="-", fov=DETAIL_FOV, config=dict(study.BASELINE),
                delta_time_ratio=1.0)
    rows.append(base)
    no_thr_kw = dict(study.BASELINE, min_voxel_opacity=0.0, max_ray_opacity=1.0)
    no_thr = timed(study._make_renderer(volume, tf, no_thr_kw), study.NO_THR, "shear-warp", no_thr_kw)
    rows.append(no_thr)
    raycasts, raycasts_no_thr = [], []
    for step in study.RAYCAST_STEPS:
        kw = {"method": "raycast", "raycast_step": step,
              "min_voxel_opacity": study.BASELINE["min_voxel_opacity"],
              "max_ray_opacity": study.BASELINE["max_ray_opacity"]}
        gc.collect()
        raycasts.append(timed(study._make_renderer(volume, tf, kw), "raycast step", step, kw))
    for step in study.RAYCAST_STEPS:
        kw = {"method": "raycast", "raycast_step": step, "min_voxel_opacity": 0.0,
              "max_ray_opacity": 1.0}
        gc.collect()
        raycasts_no_thr.append(timed(study._make_renderer(volume, tf, kw), study.RC_NO_THR, step, kw))
    rows += raycasts + raycasts_no_thr
    base_psnr = base["error"]["psnr"]
    for row in rows:
        row["delta_psnr_db"] = row["error"]["psnr"] - base_psnr
    mq = study.matched_quality(base, raycasts)
    # thresholds off: the ray caster's ratios are to the thresholded baseline, like shear-warp's
    mq0 = study.matched_quality(no_thr, raycasts_no_thr)
    print(f"  perspective fov {DETAIL_FOV:g}, matched quality: {mq['text']}", flush=True)
    print(f"  perspective fov {DETAIL_FOV:g}, thresholds off: {mq0['text']}", flush=True)
    return {"detail_rows": rows, "matched_quality": mq, "matched_quality_thresholds_off": mq0}


def choice_rows(volume, tf, views, frames, min_time, study, baseline, cams, refs, parallel_psnr,
                out) -> list[dict]:
    """The ``choice`` rows: at each field of view of ``cams`` (fov -> cameras, one per view;
    ``refs``: fov -> their ray-cast references), the baseline and each non-default value of
    each knob of :data:`CHOICES`, timed interleaved with ``baseline`` (the baseline renderer:
    default perspective knobs)."""
    rows = []
    for fov, fov_cams in cams.items():
        fov_refs = refs[fov]
        base = study.measure(baseline, None, fov_cams, views, fov_refs, frames, out, min_time)
        base_psnr = base["error"]["psnr"]
        for knob, values in CHOICES:
            for value in values:
                if value == values[0]:
                    m = dict(base, delta_time_ratio=1.0)
                else:
                    kw = dict(study.BASELINE, **{knob: value})
                    gc.collect()
                    m = study.measure(study._make_renderer(volume, tf, kw), baseline, fov_cams,
                                      views, fov_refs, frames, out, min_time)
                    m.pop("baseline_times", None)
                m.update(kind="choice", knob=knob, value=value, fov=fov,
                         default=value == values[0],
                         delta_psnr_db=m["error"]["psnr"] - base_psnr,
                         delta_vs_parallel_db=m["error"]["psnr"] - parallel_psnr)
                m["passes"] = bool(m["delta_vs_parallel_db"] >= -BAR_DB)
                rows.append(m)
                _print_row(m, study)
    return rows


def _print_row(row, study) -> None:
    e = row["error"]
    label = (f"fov {row['fov']:g}" if row.get("kind") == "fov"
             else f"fov {row['fov']:g} {row['knob']} {study._val(row['value'])}")
    ratio = f"x{row['delta_time_ratio']:.2f}" if "delta_time_ratio" in row else ""
    ms = f"{row['frame_ms']['median']:7.2f} ms" if row.get("frame_ms") else " " * 10
    delta = f"  {row['delta_psnr_db']:+.2f} dB vs parallel" if "delta_psnr_db" in row else ""
    if row.get("kind") == "choice":
        delta = (f"  {row['delta_psnr_db']:+.2f} dB vs baseline, "
                 f"{row['delta_vs_parallel_db']:+.2f} vs parallel")
    print(f"  {label:60s} {ms} {ratio:>6s}  PSNR {study._db(e['psnr']):>6s} dB{delta}  worst "
          f"{study._fmt_view(e['worst_view']['view'])} {study._db(e['worst_view']['psnr'])} dB",
          flush=True)


def markdown(cases, study) -> list[str]:
    """The perspective section of the study's markdown."""
    cases = [c for c in cases if c.get("perspective")]
    if not cases:
        return []
    lines = ["## Perspective (issue 7)", "",
             "Shear-warp (baseline knobs) against the perspective ray cast (pre-classified, step "
             "1/8, no early termination, thresholds 0/1) of the same `Camera.orbit(azimuth, "
             "elevation, fov=...)`, mean PSNR over the views; fov 0 is the parallel view against "
             "the parallel ray cast. Δ PSNR: perspective minus parallel, per volume (the bar: "
             f"≥ −{BAR_DB:g} dB); worst Δ: the view where perspective loses most. Δ time: "
             "perspective frame time over the parallel view's, same renderer, blocks "
             "alternating.", "",
             "| volume | fov | PSNR dB | Δ PSNR | worst Δ (view) | worst view PSNR | SSIM | "
             "frame ms | Δ time | bar |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for case in cases:
        for r in case["perspective"]["rows"]:
            e = r["error"]
            deltas = r["delta_psnr_per_view_db"]
            k = int(np.argmin(deltas))
            ms = f"{r['frame_ms']['median']:.2f}" if r.get("frame_ms") else "-"
            lines.append(
                f"| {case['name']} | {r['fov']:g} | {study._db(e['psnr'])} | "
                f"{r['delta_psnr_db']:+.2f} | {deltas[k]:+.2f} "
                f"({study._fmt_view(r['per_view'][k]['view'])}) | "
                f"{study._worst_cell(e)} | "
                f"{e['ssim']:.4f} | {ms} | ×{r['delta_time_ratio']:.2f} | "
                f"{'ok' if r['passes'] else 'FAILS'} |")
    lines.append("")
    detailed = [c for c in cases if "detail_rows" in c["perspective"]]
    if detailed:
        lines += [f"At fov {DETAIL_FOV:g}: thresholds and the ray caster; Δ against the "
                  "perspective shear-warp baseline, timed interleaved with it.", "",
                  "| volume | knob | value | frame ms (p10–p90) | Δ time | PSNR dB | Δ PSNR | "
                  "worst view PSNR | SSIM |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for case in detailed:
            for r in case["perspective"]["detail_rows"]:
                e, f = r["error"], r["frame_ms"]
                lines.append(
                    f"| {case['name']} | {r['knob']} | {study._val(r['value'])} | "
                    f"{study._frame_cell(f)} | "
                    f"×{r['delta_time_ratio']:.2f} | {study._db(e['psnr'])} | "
                    f"{r['delta_psnr_db']:+.2f} | "
                    f"{study._worst_cell(e)} | "
                    f"{e['ssim']:.4f} |")
        lines += ["", f"Speed-up over ray casting at matched quality, perspective fov {DETAIL_FOV:g}:", ""]
        for case in detailed:
            p = case["perspective"]
            lines.append(f"- {case['name']}, thresholds 0.05 / 0.95: {p['matched_quality']['text']}")
            lines.append(f"- {case['name']}, thresholds off: "
                         f"{p['matched_quality_thresholds_off']['text']}")
        lines.append("")
    chosen = [c for c in cases if c["perspective"].get("choice_rows")]
    if chosen:
        lines += ["Perspective knobs, one at a time (the rest at the baseline): the resampling "
                  "filter (`perspective_filter`: auto = bilinear down to slice scale 0.5, the "
                  "voxel-footprint tent below; bilinear at every scale; tent at every shrunk "
                  "slice) and the depth of the slice kept at scale 1 (`perspective_unit_depth`: "
                  "0 = the nearest slice, the smallest intermediate image; 0.5 = the middle "
                  "slice). Δ time and Δ PSNR against the baseline at the same fov (timed "
                  "interleaved with it); Δ parallel: PSNR minus the parallel view's (the bar: "
                  f"≥ −{BAR_DB:g} dB).", "",
                  "| volume | fov | knob | value | frame ms (p10–p90) | Δ time | PSNR dB | Δ PSNR | "
                  "Δ parallel | worst view PSNR | bar |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for case in chosen:
            for r in case["perspective"]["choice_rows"]:
                e, f = r["error"], r["frame_ms"]
                value = f"{study._val(r['value'])}{' (default)' if r['default'] else ''}"
                lines.append(
                    f"| {case['name']} | {r['fov']:g} | {r['knob']} | {value} | "
                    f"{study._frame_cell(f)} | "
                    f"×{r['delta_time_ratio']:.2f} | {study._db(e['psnr'])} | "
                    f"{r['delta_psnr_db']:+.2f} | {r['delta_vs_parallel_db']:+.2f} | "
                    f"{study._worst_cell(e)} | "
                    f"{'ok' if r['passes'] else 'FAILS'} |")
        lines.append("")
    return lines


def plot_row(axes, cases, study) -> None:
    """One panel per case: PSNR against the field of view (shear-warp, each view and the mean),
    and at DETAIL_FOV the ray caster's steps."""
    for ax, case in zip(axes, cases):
        p = case.get("perspective")
        if not p:
            ax.set_visible(False)
            continue
        fovs = [r["fov"] for r in p["rows"]]
        ax.plot(fovs, [r["error"]["psnr"] for r in p["rows"]], "-o", color="black", lw=2,
                label="shear-warp, mean over views", zorder=3)
        n_views = len(p["rows"][0]["per_view"])
        for k in range(n_views):
            ax.plot(fovs, [r["per_view"][k]["psnr"] for r in p["rows"]], "-", color="0.7", lw=0.8,
                    zorder=1, label="shear-warp, one view" if k == 0 else None)
        parallel = p["rows"][0]["error"]["psnr"]
        ax.axhline(parallel - BAR_DB, color="tab:red", ls="--", lw=1,
                   label=f"parallel − {BAR_DB:g} dB (the bar)")
        steps = [r for r in p.get("detail_rows", [])
                 if r["knob"] == "raycast step" and math.isfinite(r["error"]["psnr"])]
        for i, r in enumerate(steps):   # spread along x beside DETAIL_FOV, so labels stay apart
            x = DETAIL_FOV + 2.0 + 1.5 * i
            ax.scatter([x], [r["error"]["psnr"]], marker="X", color="tab:gray", edgecolors="k",
                       linewidths=0.5, s=50, zorder=4,
                       label=f"ray caster at fov {DETAIL_FOV:g}, steps" if i == 0 else None)
            ax.annotate(study._step(r["value"]), (x, r["error"]["psnr"]), textcoords="offset points",
                        xytext=(-4, 6), fontsize=7, color="dimgray")
        ax.set_xlabel("vertical field of view, degrees (0 = parallel)")
        ax.set_ylabel("PSNR vs the ray cast of the same camera, dB")
        ax.set_title(f"{case['name']}: perspective", fontsize=11)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7.5, loc="lower left")
