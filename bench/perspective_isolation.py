"""Where perspective shear-warp lost PSNR against the perspective ray cast (issue 7): one
suspect at a time, in float64, against the OpenCL ray caster's reference.

Each variant is the float64 perspective shear-warp of ``shearwarp_cl.golden.shearwarp``
(written again here with matrix products, and with the knobs a suspect needs), rendered from
the renderer's own classified and shaded voxels with the baseline thresholds (0.05 / 0.95);
the reference is the ray caster of ``bench/perspective_study.py`` (pre-classified, step 1/8,
no thresholds, no early termination). Every suspect varies the factorization as it was before
``factor.UNIT_SLICE_DEPTH`` (the nearest slice 1:1, unit depth 0). Rows:

- ``kernel depth 0``: the OpenCL renderer with ``perspective_unit_depth=0`` (the numbers the
  issue measured); ``golden``: this file's oracle of it (it must agree with the kernel to a few
  hundredths of a dB, or the rest means nothing); ``kernel default``: the renderer as it is;
- (a) the resampling filter: ``bilinear`` at every scale, ``tent`` (the footprint tent 1/s at
  every shrunk slice), ``narrow tent`` (reach max(1, 0.5/s + 0.5) below scale 0.5);
- (b) the intermediate image's resolution: the slice of scale 1 at depth 0.25, 0.5 (the middle
  slice) or 1 (the farthest) of the way from the nearest (``unit depth``: a finer intermediate
  image), and an intermediate image twice finer everywhere (``intermediate x2``); ``pixels_x``:
  its pixels against depth 0's;
- (c) the warp's interpolation: cubic spline instead of bilinear from the intermediate image
  (alone, and with the intermediate image twice finer);
- (d) the opacity correction: every ray corrected for the central ray's path, not its own;
- (e) the principal axis: each axis that serves the view, forced;
- (f) the reference (first view only): step 1/16 against 1/8, in perspective and parallel; the
  perspective ray cast at fov 1e-3 against the parallel one.

The parallel rows (fov 0, the kernel) give the like-for-like comparison.

Run: ``.venv/bin/python bench/perspective_isolation.py --quick`` (CT head, 256², fov 40, views
45/0 and 30/20, suspects golden and b; under a minute on two cores); without ``--quick`` the
CT head at fovs 40 and 60, views 45/0, 45/45, 0/0, 30/20, every suspect (about 3 minutes);
``--volumes``, ``--fovs``, ``--suspects``, ``--trade-views`` (the trade study's six views) and
``--json FILE`` choose and keep more.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from shearwarp_cl import Camera, Renderer, Shading, load_volume, preset
from shearwarp_cl.classify import stored_voxel_values, validate_precision
from shearwarp_cl.errors import InputError
from shearwarp_cl.factor import MINIFY_BELOW, factorize_view, permuted_order
from shearwarp_cl.golden.shade import shaded_voxels
from shearwarp_cl.golden.shearwarp import warp_image
from shearwarp_cl.metrics import image_error
from shearwarp_cl.raycast import RayCaster

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchlib  # noqa: E402

DATA = benchlib.DATA
CASES = {"ct_head": ("ct_head.nrrd", "ct-bone"), "mri_colin27": ("mri_head_colin27.nii.gz", "mri-skin")}
MIN_OP, MAX_RAY = 0.05, 0.95
SUSPECTS = ["golden", "a", "b", "c", "d", "e", "f"]
TRADE_VIEWS = [(0.0, 0.0), (45.0, 0.0), (0.0, 45.0), (45.0, 45.0), (45.0, 35.264389682754654),
               (30.0, 20.0)]


def reach_rule(name):
    """Tent half-width (voxels) at slice scale s for a filter name."""
    if name == "auto":
        return lambda s: 1.0 if s >= MINIFY_BELOW else 1.0 / s
    if name == "bilinear":
        return lambda s: 1.0
    if name == "tent":
        return lambda s: max(1.0, 1.0 / s)
    if name == "narrow":
        return lambda s: 1.0 if s >= MINIFY_BELOW else max(1.0, 0.5 / s + 0.5)
    raise ValueError(name)


def tent_matrix(positions, count, reach):
    """[len(positions), count] tent weights of half-width ``reach`` normalised over all integers
    (the golden's ``tent_weights``, reach given)."""
    p = positions[:, None]
    span = int(math.ceil(reach)) + 1
    every = np.floor(p) + np.arange(-span, span + 1)
    total = np.maximum(0.0, 1.0 - np.abs(every - p) / reach).sum(axis=1, keepdims=True)
    w = np.maximum(0.0, 1.0 - np.abs(np.arange(count)[None, :] - p) / reach)
    return w / total


def shear_warp(voxels, view, size, *, scale=1.0, filt="auto", path="own", warp="bilinear",
               max_ray=MAX_RAY):
    """Float64 perspective shear-warp of shaded ``voxels`` [z, y, x, 2] for ``view``; the
    intermediate image ``scale`` times finer than the factorization's (its slice scales,
    translations, pixel grid and warp all scaled by it)."""
    slices = np.asarray(voxels, np.float64).transpose(permuted_order(view.axis) + (3,))
    nk, nj, ni, nc = slices.shape
    w0, h0 = view.intermediate_size
    width, height = int(math.ceil(scale * (w0 - 1))) + 2, int(math.ceil(scale * (h0 - 1))) + 2
    xs, ys = np.arange(width) / scale, np.arange(height) / scale  # factorization pixels
    if path == "own":
        p = view.path_lengths(xs[None, :], ys[:, None])
    else:
        p = np.full((height, width), view.path_length)
    reach_of = reach_rule(filt)
    image = np.zeros((height, width, nc))
    for k in view.slice_order:
        s = float(view.slice_scale(k))
        ti, tj = view.slice_translation(k)
        r = reach_of(s * scale)
        # sample positions in voxels; the tent's reach is in intermediate pixels of the scaled
        # grid, i.e. reach / (s * scale) voxels where it minifies -- reach_of returns voxels
        wx = tent_matrix((xs - ti) / s, ni, r)
        wy = tent_matrix((ys - tj) / s, nj, r)
        sl = slices[k]
        live_rows = np.flatnonzero(sl[..., -1].any(axis=1))
        if live_rows.size == 0:
            continue
        tmp = wy[:, live_rows] @ sl[live_rows].reshape(len(live_rows), ni * nc)   # [h, ni*nc]
        sample = np.einsum("yic,xi->yxc", tmp.reshape(height, ni, nc), wx, optimize=True)
        alpha = sample[..., -1]
        corrected = 1.0 - (1.0 - np.clip(alpha, 0.0, 1.0)) ** p
        ratio = np.divide(corrected, alpha, out=np.zeros_like(alpha), where=alpha > 0)
        acc = image[..., -1]
        live = ((alpha > 0) & (acc < max_ray))[..., None]
        image += np.where(live, (1.0 - acc)[..., None] * ratio[..., None] * sample, 0.0)
    h = view.homography @ np.diag([1.0 / scale, 1.0 / scale, 1.0])
    if warp == "bilinear":
        final = warp_image(image, h, size)
    else:
        final = cubic_warp(image, h, size)
    final = np.concatenate([np.repeat(final[..., :1], 3, axis=-1), final[..., 1:]], axis=-1)
    return final.astype(np.float32)


def cubic_warp(image, h, size):
    """Warp with cubic-spline (order 3) interpolation of the zero-padded intermediate image."""
    width, height = size
    inv = np.linalg.inv(h)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    lam = inv[2, 0] * u + inv[2, 1] * v + inv[2, 2]
    x = (inv[0, 0] * u + inv[0, 1] * v + inv[0, 2]) / lam
    y = (inv[1, 0] * u + inv[1, 1] * v + inv[1, 2]) / lam
    padded = np.pad(image, ((4, 4), (4, 4), (0, 0)))
    out = np.stack([ndimage.map_coordinates(padded[..., c], [y + 4, x + 4], order=3,
                                            mode="constant", prefilter=True)
                    for c in range(image.shape[-1])], axis=-1)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CT head, fov 40, two views, golden and b")
    ap.add_argument("--volumes", nargs="+", default=["ct_head"], choices=sorted(CASES))
    ap.add_argument("--fovs", nargs="+", type=float, default=None, help="default 40 60")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--suspects", nargs="+", default=None, choices=SUSPECTS,
                    help="default all (quick: golden b)")
    ap.add_argument("--unit-depths", nargs="+", type=float, default=[0.25, 0.5, 1.0],
                    help="(b): depths of the unit-scale slice, 0 nearest to 1 farthest")
    ap.add_argument("--trade-views", action="store_true", help="the trade study's six views")
    ap.add_argument("--json", type=Path, help="write the rows here (with the run record)")
    ap.add_argument("--md", type=Path, help="write the summary here (with the run record)")
    args = ap.parse_args(argv)
    views = [(45.0, 0.0), (45.0, 45.0), (0.0, 0.0), (30.0, 20.0)]
    fovs = args.fovs or ([40.0] if args.quick else [40.0, 60.0])
    suspects = args.suspects or (["golden", "b"] if args.quick else SUSPECTS)
    if args.quick:
        views = [(45.0, 0.0), (30.0, 20.0)]
    if args.trade_views:
        views = TRADE_VIEWS
    size = (args.size, args.size)
    results = []
    for name in args.volumes:
        fname, tfname = CASES[name]
        volume = load_volume(DATA / fname)
        tf = preset(tfname)
        shading = Shading(normal_bits=14)
        knobs = dict(shading=shading, min_voxel_opacity=MIN_OP, max_ray_opacity=MAX_RAY,
                     voxel_precision="float32")
        renderer = Renderer(volume, tf, perspective_unit_depth=0.0, **knobs)
        default = Renderer(volume, tf, **knobs)
        classified = renderer.classified
        caster = RayCaster(renderer.runtime, volume, tf, shading, min_voxel_opacity=0.0,
                           max_ray_opacity=1.0, step=0.125, classification="pre",
                           early_termination=False, classified=classified)
        fine = None
        stored = stored_voxel_values(classified.voxels, validate_precision("float32", MIN_OP))
        mask = ~classified.stored(MIN_OP)

        def voxels_for(view):
            v = shaded_voxels(stored, classified.normals, shading, view.normal_to_eye)
            v[mask] = 0.0
            return v

        def row(label, fov, view_ae, image, ref, extra=None):
            e = image_error(image, ref)
            r = {"volume": name, "fov": fov, "view": list(view_ae), "variant": label,
                 "psnr": e["psnr"], "rmse": e["rmse"]}
            r.update(extra or {})
            results.append(r)
            print(f"{name:12s} fov {fov:5g} view {view_ae[0]:g}/{view_ae[1]:g}  {label:34s} "
                  f"PSNR {e['psnr']:6.2f}" + (f"  {extra}" if extra else ""), flush=True)

        for view_ae in views:
            cam0 = Camera.orbit(*view_ae)
            row("kernel", 0.0, view_ae, renderer.render(cam0, size=size).copy(),
                caster.render(cam0, size).copy())
        for fov in fovs:
            for view_ae in views:
                t0 = time.perf_counter()
                cam = Camera.orbit(*view_ae, fov=fov)
                matrix = cam.matrix(volume.shape, volume.spacing, size)

                def factor(**kw):
                    return factorize_view(matrix, volume.shape, volume.spacing,
                                          **dict(dict(unit_depth=0.0), **kw))

                view = factor()
                ref = caster.render(cam, size).copy()
                vox = voxels_for(view)
                px = view.intermediate_size[0] * view.intermediate_size[1]
                row("kernel depth 0", fov, view_ae, renderer.render(cam, size=size).copy(), ref,
                    {"axis": view.axis, "s_far": round(view.min_slice_scale, 3)})
                row("kernel default", fov, view_ae, default.render(cam, size=size).copy(), ref)
                if "golden" in suspects:
                    row("golden", fov, view_ae, shear_warp(vox, view, size), ref)
                if "a" in suspects:
                    for filt in ("bilinear", "tent", "narrow"):
                        row(f"(a) filter {filt}", fov, view_ae,
                            shear_warp(vox, view, size, filt=filt), ref)
                if "b" in suspects:
                    for depth in args.unit_depths:
                        v2 = factor(unit_depth=depth)
                        row(f"(b) unit depth {depth:g}", fov, view_ae,
                            shear_warp(vox, v2, size), ref,
                            {"pixels_x": round(v2.intermediate_size[0] * v2.intermediate_size[1] / px, 2)})
                    row("(b) intermediate x2", fov, view_ae, shear_warp(vox, view, size, scale=2.0),
                        ref, {"pixels_x": 4.0})
                if "c" in suspects:
                    row("(c) cubic warp", fov, view_ae, shear_warp(vox, view, size, warp="cubic"), ref)
                    row("(c) cubic warp, intermediate x2", fov, view_ae,
                        shear_warp(vox, view, size, scale=2.0, warp="cubic"), ref)
                if "d" in suspects:
                    row("(d) central path for every ray", fov, view_ae,
                        shear_warp(vox, view, size, path="central"), ref)
                if "e" in suspects:
                    for axis in range(3):
                        try:
                            v2 = factor(axis=axis)
                        except InputError:   # an axis that does not serve this view
                            continue
                        row(f"(e) axis {'xyz'[axis]}", fov, view_ae,
                            shear_warp(voxels_for(v2), v2, size), ref,
                            {"s_far": round(v2.min_slice_scale, 3)})
                if "f" in suspects and view_ae == views[0]:
                    if fine is None:
                        fine = RayCaster(renderer.runtime, volume, tf, shading,
                                         min_voxel_opacity=0.0, max_ray_opacity=1.0,
                                         step=1.0 / 16.0, classification="pre",
                                         early_termination=False, classified=classified)
                    parallel = caster.render(Camera.orbit(*view_ae), size).copy()
                    row("(f) ray cast step 1/16 vs 1/8", fov, view_ae, fine.render(cam, size).copy(), ref)
                    row("(f) ray cast step 1/16 vs 1/8", 0.0, view_ae,
                        fine.render(Camera.orbit(*view_ae), size).copy(), parallel)
                    row("(f) ray cast fov 1e-3 vs parallel", 1e-3, view_ae,
                        caster.render(Camera.orbit(*view_ae, fov=1e-3), size).copy(), parallel)
                print(f"   ({time.perf_counter() - t0:.0f} s; intermediate {px} px at depth 0)",
                      flush=True)
    lines = summary(results)
    print("\n".join(lines))
    record = benchlib.run_record()
    if args.json:
        benchlib.write_json(args.json, {"run": record, "size": list(size), "rows": results})
    if args.md:
        benchlib.write_text(args.md, benchlib.run_line(record, "bench/perspective_isolation.py")
                            + "```\n" + "\n".join(lines).strip("\n") + "\n```\n")
    return 0


def summary(results) -> list[str]:
    """Per volume, fov and variant: PSNR per view, the mean, and the mean minus parallel's."""
    lines = []
    for name in dict.fromkeys(r["volume"] for r in results):
        mine = [r for r in results if r["volume"] == name]
        parallel = {tuple(r["view"]): r["psnr"] for r in mine
                    if r["fov"] == 0.0 and r["variant"] == "kernel"}
        views = list(parallel)
        mean_parallel = float(np.mean(list(parallel.values())))
        lines += ["", f"{name}: parallel mean {mean_parallel:.2f} dB over "
                  f"{', '.join(f'{a:g}/{e:.4g}' for a, e in views)}; PSNR per view, mean, "
                  "mean minus parallel's"]
        table: dict = {}
        for r in mine:
            if r["fov"] > 0.01 and not r["variant"].startswith("(f)"):
                table.setdefault((r["fov"], r["variant"]), {})[tuple(r["view"])] = r["psnr"]
        for (fov, variant), by_view in table.items():
            values = [by_view[v] for v in views if v in by_view]
            cells = " ".join(f"{by_view[v]:6.2f}" if v in by_view else "     -" for v in views)
            lines.append(f"  fov {fov:3g} {variant:34s} {cells}  mean {np.mean(values):6.2f}"
                         f"  vs parallel {np.mean(values) - mean_parallel:+.2f}"
                         + ("" if len(values) == len(views) else "  (not every view)"))
        others = [r for r in mine if r["variant"].startswith("(f)")]
        for r in others:
            lines.append(f"  fov {r['fov']:g} view {r['view'][0]:g}/{r['view'][1]:.4g} "
                         f"{r['variant']}: PSNR {r['psnr']:.2f}")
    return lines


if __name__ == "__main__":
    sys.exit(main())
