"""Perspective shear-warp against parallel (issue 7): frame time and accuracy.

    .venv/bin/python bench/perspective.py [--quick] [--frames 10] [--repeats 3] [--size 512]
                                          [--cases ct_head mri_colin27] [--fovs 20 40 60]
                                          [--no-accuracy] [--json OUT.json]

What is measured
----------------
* Frame time. Per case one Renderer (shaded, min_voxel_opacity 0.05, max_ray_opacity 0.95,
  the defaults), the same volume, image size and view centre (the orbit's: the volume centre)
  for every projection. A sweep is one untimed warm-up frame and ``--frames`` frames at
  azimuth ``az + f * 1 deg``, elevation ``el``; the parallel sweep (fov 0) and the perspective
  sweeps (each ``--fovs``) alternate within each of ``--repeats`` repeats, the order rotating
  every repeat, so a load change on the shared machine hits them alike. Reported per
  projection: the median and p10 / p90 over all frames of ``frame_ms`` (wall clock) and
  ``composite_ms`` / ``warp_ms`` (OpenCL profiling events), and the ratio of the perspective
  median frame to the parallel one (the issue's target: at most 1.5; the 1994 paper's 2.75).
* Accuracy. Per case, fov and view: PSNR of the shear-warp frame against the perspective ray
  cast of the same camera (the trade study's reference: pre-classified, step 1/8, thresholds
  off, no early termination), next to parallel shear-warp against the parallel ray cast (the
  issue: perspective no worse than parallel minus 1 dB). For the perspective rows the
  minification threshold (``factor.MINIFY_BELOW``: slices scaled below it average their voxel
  footprint, above it keep bilinear weights) is swept too, with the frame time each costs.

``--quick``: the CT head, 256^2, fov 40, one view, 3 frames, 1 repeat, thresholds 1 and MINIFY_BELOW
(a smoke run, about a minute on two shared cores). Results go to bench/results/perspective.json
and .md (with the commit, date and command); ``--json`` picks another JSON path.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import benchlib  # noqa: E402

from shearwarp_cl import Camera, Renderer, Shading, load_volume, preset  # noqa: E402
from shearwarp_cl.errors import InputError  # noqa: E402
from shearwarp_cl.factor import MINIFY_BELOW  # noqa: E402
from shearwarp_cl.metrics import image_error  # noqa: E402
from shearwarp_cl.raycast import RayCaster  # noqa: E402

CASES = {"ct_head": ("ct_head.nrrd", "ct-bone"), "mri_colin27": ("mri_head_colin27.nii.gz", "mri-skin")}
VIEWS = [(30.0, 20.0), (45.0, 0.0), (0.0, 45.0), (45.0, 45.0)]
THRESHOLDS = [1.0, 0.8, 0.6, 0.5, 0.0]
REFERENCE_STEP = 0.125


class ThresholdRenderer(Renderer):
    """A Renderer whose perspective views use another minification threshold (any number;
    the renderer's own perspective_filter knob offers MINIFY_BELOW, 0 and 1)."""

    minify_below = MINIFY_BELOW

    def factorize(self, camera, size):
        view, size = super().factorize(camera, size)
        if view.perspective and self.minify_below != view.minify_below:
            view = replace(view, minify_below=self.minify_below)
        return view, size


def camera(azimuth, elevation, fov) -> Camera:
    return Camera.orbit(azimuth, elevation, fov=fov)


def sweep(renderer, az, el, fov, frames, size, out) -> list[dict]:
    """One warm-up frame and ``frames`` timed frames at azimuth az + f deg."""
    renderer.render(camera(az, el, fov), size, out=out)
    timings = []
    for f in range(frames):
        renderer.render(camera(az + f, el, fov), size, out=out)
        timings.append(dict(renderer.timings))
    return timings


def summary(timings) -> dict:
    return {key: benchlib.stats([t[key] for t in timings])
            for key in ("frame_ms", "composite_ms", "warp_ms")}


def time_case(volume, tf, fovs, view, frames, repeats, size) -> dict:
    renderer = Renderer(volume, tf, shading=Shading())
    out = np.empty((size[1], size[0], 4), np.float32)
    projections = [0.0] + list(fovs)
    collected = {fov: [] for fov in projections}
    for r in range(repeats):
        order = projections[r % len(projections):] + projections[:r % len(projections)]
        for fov in order:
            collected[fov] += sweep(renderer, *view, fov, frames, size, out)
    rows = {}
    for fov in projections:
        rows[f"{fov:g}"] = summary(collected[fov])
        renderer.render(camera(*view, fov), size, out=out)
        v = renderer.last_view
        rows[f"{fov:g}"].update(intermediate_size=list(v.intermediate_size),
                                principal_axis="xyz"[v.axis],
                                min_slice_scale=v.min_slice_scale)
    base = rows["0"]["frame_ms"]["median"]
    for fov in fovs:
        rows[f"{fov:g}"]["ratio_to_parallel"] = rows[f"{fov:g}"]["frame_ms"]["median"] / base
    return {"device": renderer.device_name, "view": list(view), "projections": rows}


def accuracy_case(volume, tf, fovs, views, thresholds, size, frames) -> dict:
    renderers = {}
    for t in thresholds:
        r = ThresholdRenderer(volume, tf, shading=Shading(normal_bits=14),
                              voxel_precision="float32")
        r.minify_below = t
        renderers[t] = r
    any_renderer = renderers[thresholds[0]]
    caster = RayCaster(any_renderer.runtime, volume, tf, any_renderer.shading,
                       min_voxel_opacity=0.0, max_ray_opacity=1.0, step=REFERENCE_STEP,
                       classification="pre", early_termination=False,
                       classified=any_renderer.classified)
    rows = []
    for fov in [0.0] + list(fovs):
        for view in views:
            cam = camera(*view, fov)
            matrix = cam.matrix(volume.shape, volume.spacing, size)
            try:
                reference = caster.render(matrix, size, background_premultiplied=True).copy()
            except InputError as exc:
                rows.append({"fov": fov, "view": list(view), "refused": str(exc)})
                continue
            for t in (thresholds if fov > 0 else thresholds[:1]):
                r = renderers[t]
                try:
                    image = r.render(cam, size)
                except InputError as exc:
                    rows.append({"fov": fov, "view": list(view), "refused": str(exc)})
                    break
                times = []
                for _ in range(frames):
                    r.render(cam, size)
                    times.append(r.timings["frame_ms"])
                error = image_error(image, reference)
                rows.append({"fov": fov, "view": list(view),
                             "minify_below": t if fov > 0 else None,
                             "psnr": error["psnr"], "rmse": error["rmse"],
                             "max_abs": error["max_abs"],
                             "frame_ms": float(np.median(times)),
                             "min_slice_scale": r.last_view.min_slice_scale})
    return {"reference": f"perspective ray cast, pre-classified, step {REFERENCE_STEP}, "
                         "thresholds off, no early termination", "rows": rows}


def mean_psnr(rows, fov, threshold):
    values = [r["psnr"] for r in rows if r.get("fov") == fov and "psnr" in r
              and (fov == 0 or r["minify_below"] == threshold)]
    return float(np.mean(values)) if values else None


def markdown(results) -> str:
    text = benchlib.run_line(results["run"], "bench/perspective.py")
    text += f"Device: {results['device']}. Image {results['size'][0]}x{results['size'][1]}.\n\n"
    for name, case in results["cases"].items():
        t = case["timing"]
        text += f"### {name}: frame time, view {tuple(t['view'])}\n\n"
        rows = []
        for fov, p in t["projections"].items():
            f = p["frame_ms"]
            rows.append([fov, f"{f['median']:.2f}", f"{f['p10']:.2f}-{f['p90']:.2f}",
                         f"{p['composite_ms']['median']:.2f}", f"{p['warp_ms']['median']:.2f}",
                         f"{p.get('ratio_to_parallel', 1.0):.2f}", "x".join(map(str, p["intermediate_size"])),
                         f"{p['min_slice_scale']:.3f}"])
        text += benchlib.md_table(["fov", "frame ms (median)", "p10-p90", "composite ms",
                                   "warp ms", "/ parallel", "intermediate", "min slice scale"], rows)
        if "accuracy" in case:
            a = case["accuracy"]
            text += f"\n### {name}: PSNR against the ray cast ({a['reference']})\n\n"
            thresholds = sorted({r["minify_below"] for r in a["rows"]
                                 if r.get("minify_below") is not None}, reverse=True)
            header = ["fov", "view"] + [f"below {t:g}: dB / ms" for t in thresholds]
            table = {}
            for r in a["rows"]:
                key = (r["fov"], tuple(r["view"]))
                cell = "refused" if "refused" in r else f"{r['psnr']:.2f} / {r['frame_ms']:.1f}"
                table.setdefault(key, {})[r.get("minify_below")] = cell
            lines = []
            for (fov, view), cells in table.items():
                if fov == 0:
                    lines.append(["0 (parallel)", view, cells.get(None, "refused")]
                                 + [""] * (len(thresholds) - 1))
                else:
                    lines.append([f"{fov:g}", view] + [cells.get(t, "") for t in thresholds])
            text += benchlib.md_table(header, lines)
            means = [[f"{fov:g}"] + [_fmt(mean_psnr(a["rows"], fov, t)) for t in thresholds]
                     for fov in sorted({r["fov"] for r in a["rows"]}) if fov > 0]
            text += (f"\nMean PSNR over the views (parallel: {_fmt(mean_psnr(a['rows'], 0.0, None))} dB)\n\n")
            text += benchlib.md_table(["fov"] + [f"below {t:g}" for t in thresholds], means)
        text += "\n"
    return text


def _fmt(x):
    return "-" if x is None else f"{x:.2f}"


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a smoke run (see the module notes)")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--fovs", nargs="+", type=float, default=[20.0, 40.0, 60.0])
    p.add_argument("--no-accuracy", action="store_true", help="frame time only")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.repeats, args.size = 3, 1, 256
        args.cases, args.fovs = ["ct_head"], [40.0]
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    size = (args.size, args.size)
    views = VIEWS[:1] if args.quick else VIEWS
    thresholds = [1.0, MINIFY_BELOW] if args.quick else THRESHOLDS
    results = {"run": benchlib.run_record(), "size": list(size), "cases": {},
               "conditions": {"frames": args.frames, "repeats": args.repeats, "fovs": args.fovs,
                              "views": views, "thresholds": thresholds,
                              "renderer_minify_below": MINIFY_BELOW}}
    for name in args.cases:
        path = benchlib.DATA / CASES[name][0]
        if not path.exists():
            print(f"{name}: skipped, {path} is missing")
            continue
        volume = load_volume(path)
        tf = preset(CASES[name][1])
        start = time.perf_counter()
        timing = time_case(volume, tf, args.fovs, views[0], args.frames, args.repeats, size)
        results["device"] = timing["device"]
        case = {"timing": timing}
        for fov, p in timing["projections"].items():
            print(f"{name} fov {fov:>3s}: frame {p['frame_ms']['median']:.2f} ms "
                  f"(p10 {p['frame_ms']['p10']:.2f}, p90 {p['frame_ms']['p90']:.2f}), composite "
                  f"{p['composite_ms']['median']:.2f}, warp {p['warp_ms']['median']:.2f}, "
                  f"x{p.get('ratio_to_parallel', 1.0):.2f} parallel")
        if not args.no_accuracy:
            case["accuracy"] = accuracy_case(volume, tf, args.fovs, views, thresholds, size,
                                             max(1, args.frames // 2))
            for r in case["accuracy"]["rows"]:
                if "psnr" in r:
                    print(f"{name} fov {r['fov']:g} view {tuple(r['view'])} below "
                          f"{r['minify_below']}: {r['psnr']:.2f} dB, {r['frame_ms']:.1f} ms")
                else:
                    print(f"{name} fov {r['fov']:g} view {tuple(r['view'])}: {r['refused']}")
        results["cases"][name] = case
        print(f"{name}: {time.perf_counter() - start:.0f} s")
    print(f"device: {results.get('device')}")
    results["environment"] = benchlib.environment()
    json_path = args.json or benchlib.RESULTS / "perspective.json"
    benchlib.write_json(json_path, results)
    benchlib.write_text(json_path.with_suffix(".md"), markdown(results))
    print(f"wrote {json_path} and {json_path.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
