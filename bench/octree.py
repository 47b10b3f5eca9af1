"""Fast classification benchmark (issue 8): transfer-function changes, octree frames, VolPack.

    .venv/bin/python bench/octree.py [--frames 20] [--repeats 3] [--edits 10] [--rle-edits 2]
                                     [--cases NAME ...] [--json OUT.json] [--md OUT.md] [--quick]

Cases (``frame_time.py``'s): ``ct_head`` (int16, "ct-bone"), ``mri_colin27`` (uint8,
"mri-skin") and ``demo_head_256`` (the 256^3 demo phantom, int16, "ct-bone"). Gray, shaded
(``Shading()``), 512^2, 8-bit output, min_voxel_opacity 0.05, max_ray_opacity 0.95, view
azimuth 30 / elevation 20 (a sweep of ``--frames`` frames 1 degree apart).

The transfer-function edit is what an editor does while a control point is dragged: the
preset's opacity ramp shifted by up to +-``EDIT_SHIFT`` data units, a different shift each
edit (so no edit finds its node answers cached), alternately up and down so every image looks
alike.

What it measures, per repeat (ours and VolPack alternate, the order flipping every repeat):

* ``rle_frame``: ``Renderer(classification="rle")``, wall ``frame_ms`` of a sweep (median);
* ``octree_frame``: ``Renderer(classification="octree")``, the same sweep;
* ``octree_edit``: ``--edits`` times, the wall time from ``set_transfer_function`` to the
  finished image (``render`` returned) on the octree renderer;
* ``rle_edit``: ``--rle-edits`` times, the same on the RLE renderer (re-classification and
  re-encoding, on the device, from a fresh device copy of the volume);
* ``volpack_octree``: VolPack 1.0's min-max-octree mode (``vpRenderRawVolume``, one thread)
  on the same scene, a fresh harness process a sweep.

Reported: medians with p10/p90 over all frames or edits, and the targets of issue 8: an edit's
image within one RLE frame + 10 ms; an octree frame within 1.5x the RLE frame; both faster than
VolPack's octree mode.

``--quick``: every case, 5 frames, 1 repeat, 4 edits, 1 RLE edit (about a minute).
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from benchlib import RESULTS, environment, md_table, run_line, run_record, stats, volpack_inputs, vp, write_json, write_text  # noqa: E402,E501
from frame_time import (CASES, MAX_RAY_OPACITY, MIN_VOXEL_OPACITY, STEP_DEG, _sweep_cameras,  # noqa: E402
                        case_available, load_case_volume, output_array, prepare_axes, sweep_ours)

VIEW = (30.0, 20.0)
SIZE = (512, 512)
DTYPE = "uint8"
#: The drag of one opacity control point, in data units, per case.
EDIT_SHIFT = {"ct_head": 50.0, "mri_colin27": 5.0, "demo_head_256": 50.0}


def edited(tf, shift):
    """``tf`` with its opacity points moved by ``shift`` data units (colour kept)."""
    from shearwarp_cl import TransferFunction

    return TransferFunction([(v + shift, a) for v, a in tf.opacity_points],
                            color=list(tf.color_points),
                            gradient_opacity=tf.gradient_opacity_points)


def make(volume, tf, classification):
    from shearwarp_cl import Renderer, Shading

    return Renderer(volume, tf, shading=Shading(), min_voxel_opacity=MIN_VOXEL_OPACITY,
                    max_ray_opacity=MAX_RAY_OPACITY, classification=classification)


def edit_latencies(renderer, tfs, camera, count) -> list:
    """Wall ms from set_transfer_function to the finished image, ``count`` times, each with
    the next of ``tfs`` (a list it consumes)."""
    out = output_array(SIZE, DTYPE)
    times = []
    for _ in range(count):
        gc.collect()
        tf = tfs.pop(0)
        start = time.perf_counter()
        renderer.set_transfer_function(tf)
        renderer.render(camera, SIZE, out=out, dtype=DTYPE)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def volpack_octree(volume, tf, frames) -> dict:
    opacity, color, _ = volpack_inputs(volume, tf)
    return vp.measure_volpack(volume.data, volume.spacing, opacity, color, azimuth=VIEW[0],
                              elevation=VIEW[1], size=SIZE, min_voxel_opacity=MIN_VOXEL_OPACITY,
                              max_ray_opacity=MAX_RAY_OPACITY, shading=True, frames=frames,
                              step=STEP_DEG, warmup=1, mode="octree", timeout=1200)


def run_case(case, args, volpack_ok, log) -> dict:
    from shearwarp_cl import preset

    volume = load_case_volume(case.source)
    base = preset(case.presets["gray"])
    shift = EDIT_SHIFT[case.name]
    count = args.repeats * max(args.edits, args.rle_edits) + 1
    tfs = [edited(base, (1 if e % 2 else -1) * shift * (e + 1) / count) for e in range(count)]
    cameras = _sweep_cameras(*VIEW, args.frames)
    log(f"{case.name}: {'x'.join(map(str, volume.shape))} {volume.data.dtype}, "
        f"preset {case.presets['gray']}, edits +-{shift:g}")
    renderers = {}
    for mode in ("rle", "octree"):
        start = time.perf_counter()
        renderers[mode] = make(volume, base, mode)
        prepare_axes(renderers[mode], cameras, SIZE, DTYPE)
        log(f"  {mode}: first image after {time.perf_counter() - start:.2f} s")
    samples = {k: [] for k in ("rle_frame", "octree_frame", "octree_edit", "rle_edit",
                               "volpack_octree")}
    composite = {"rle": [], "octree": []}
    volpack_runs = []
    for k in range(args.repeats):
        order = ["ours", "volpack"] if k % 2 == 0 else ["volpack", "ours"]
        for who in order:
            if who == "volpack":
                if volpack_ok:
                    run = volpack_octree(volume, base, args.frames)
                    volpack_runs.append({key: run.get(key) for key in
                                         ("median_ms", "frame_ms", "preprocess_s", "octree_bytes",
                                          "octree_range", "octree_base", "device", "command")})
                    samples["volpack_octree"] += list(run["frame_ms"])
                continue
            for mode in ("rle", "octree"):
                r = renderers[mode]
                r.set_transfer_function(base)
                sweep = sweep_ours(r, cameras, SIZE, DTYPE)
                samples[f"{mode}_frame"] += [f["frame_ms"] for f in sweep["frames"]]
                composite[mode] += [f["composite_ms"] for f in sweep["frames"]]
            samples["octree_edit"] += edit_latencies(renderers["octree"], list(tfs[k::args.repeats]),
                                                     cameras[0], args.edits)
            samples["rle_edit"] += edit_latencies(renderers["rle"], list(tfs[k::args.repeats]),
                                                  cameras[0], args.rle_edits)
        log(f"  repeat {k + 1}: " + ", ".join(
            f"{name} {statistics.median(v):.1f} ms" for name, v in samples.items() if v))
    result = {"case": case.name, "shape": list(volume.shape), "dtype": str(volume.data.dtype),
              "preset": case.presets["gray"], "edit_shift": shift,
              "edit_tfs": [repr(tf) for tf in tfs[:4]] + ["..."],
              "samples_ms": samples, "composite_ms": composite, "volpack_runs": volpack_runs,
              "octree_preprocessing_s": dict(renderers["octree"].preprocessing),
              "rle_preprocessing_s": dict(renderers["rle"].preprocessing)}
    result["stats"] = {k: stats(v) for k, v in samples.items() if v}
    result["composite_stats"] = {k: stats(v) for k, v in composite.items() if v}
    result["targets"] = targets(result["stats"])
    return result


def targets(s) -> dict:
    """Issue 8's three targets from the medians."""
    med = {k: v["median"] for k, v in s.items()}
    out = {"edit_ms": med["octree_edit"], "edit_limit_ms": med["rle_frame"] + 10.0,
           "edit_within_limit": med["octree_edit"] <= med["rle_frame"] + 10.0,
           "octree_over_rle": med["octree_frame"] / med["rle_frame"],
           "octree_within_1_5x": med["octree_frame"] <= 1.5 * med["rle_frame"]}
    if "volpack_octree" in med:
        out["octree_over_volpack_octree"] = med["octree_frame"] / med["volpack_octree"]
        out["rle_over_volpack_octree"] = med["rle_frame"] / med["volpack_octree"]
        out["both_faster_than_volpack_octree"] = max(med["octree_frame"], med["rle_frame"]) < \
            med["volpack_octree"]
    return out


def markdown(results) -> str:
    def cell(case, key):
        s = case["stats"].get(key)
        return "-" if s is None else f"{s['median']:.1f} ({s['p10']:.1f}-{s['p90']:.1f})"

    rows = []
    for c in results["cases"]:
        t = c["targets"]
        rows.append([c["case"], cell(c, "rle_frame"), cell(c, "octree_frame"),
                     f"{t['octree_over_rle']:.2f}", cell(c, "octree_edit"),
                     f"{t['edit_limit_ms']:.1f}", cell(c, "rle_edit"), cell(c, "volpack_octree"),
                     "-" if "octree_over_volpack_octree" not in t
                     else f"{t['octree_over_volpack_octree']:.2f}"])
    header = ["case", "RLE frame ms", "octree frame ms", "octree/RLE", "TF edit -> image ms",
              "target ms (RLE + 10)", "RLE re-classify + encode -> image ms",
              "VolPack octree frame ms", "octree/VolPack octree"]
    env = results["environment"]
    return (run_line(results["run"], "octree.py")
            + f"{env.get('device', '?')}; VolPack: {results.get('volpack_device') or 'not measured'}."
            + " 512^2, gray, shaded, 8-bit, azimuth 30 / elevation 20; medians (p10-p90);"
            + f" {results['conditions']['repeats']} repeat(s) of {results['conditions']['frames']}"
            + f" frames, {results['conditions']['edits']} octree and"
            + f" {results['conditions']['rle_edits']} RLE edits a repeat; load average"
            + f" {env['loadavg_start'][0]:.2f} at the start, {env['loadavg_end'][0]:.2f} at the end.\n\n"
            + md_table(header, rows))


def parse_args(argv):
    ap = argparse.ArgumentParser(description="Fast classification: TF edits, octree frames, VolPack.")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--edits", type=int, default=10, help="octree TF edits per repeat")
    ap.add_argument("--rle-edits", type=int, default=2, help="RLE TF edits per repeat")
    ap.add_argument("--cases", nargs="+", default=None, choices=[c.name for c in CASES])
    ap.add_argument("--no-volpack", action="store_true")
    ap.add_argument("--json", default=str(RESULTS / "octree.json"))
    ap.add_argument("--md", default=str(RESULTS / "octree.md"))
    ap.add_argument("--quick", action="store_true",
                    help="every case, 5 frames, 1 repeat, 4 edits, 1 RLE edit")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.repeats, args.edits, args.rle_edits = 5, 1, 4, 1
    if min(args.frames, args.repeats, args.edits, args.rle_edits) < 1:
        ap.error("--frames, --repeats, --edits and --rle-edits must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    volpack_ok, note = not args.no_volpack, None
    if volpack_ok:
        try:
            vp.ensure_volpack()
        except vp.VolPackUnavailable as exc:
            volpack_ok, note = False, str(exc)
            log(f"VolPack not measured: {note}")
    from shearwarp_cl import Volume, preset

    env = environment(make(Volume(np.zeros((4, 4, 4), np.int16)), preset("ct-bone"), "octree"))
    results = {"run": run_record(), "environment": env, "cases": [], "skipped": [],
               "volpack_device": vp.device_string() if volpack_ok else None,
               "volpack_note": note,
               "conditions": {"size": SIZE, "view": VIEW, "dtype": DTYPE, "frames": args.frames,
                              "repeats": args.repeats, "edits": args.edits,
                              "rle_edits": args.rle_edits, "step_deg": STEP_DEG,
                              "min_voxel_opacity": MIN_VOXEL_OPACITY,
                              "max_ray_opacity": MAX_RAY_OPACITY, "shading": "Shading()"}}
    log(f"device {env.get('device')}")
    for case in CASES:
        if args.cases and case.name not in args.cases:
            continue
        reason = case_available(case)
        if reason:
            log(f"{case.name}: skipped: {reason}")
            results["skipped"].append(f"{case.name}: {reason}")
            continue
        results["cases"].append(run_case(case, args, volpack_ok, log))
        gc.collect()
    env["loadavg_end"] = list(os.getloadavg())
    results["wall_s"] = time.perf_counter() - t0
    text = markdown(results)
    print(text)
    write_json(args.json, results)
    write_text(args.md, text)
    log(f"wrote {args.json} and {args.md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
