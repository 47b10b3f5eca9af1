"""Marschner-Lobb aliasing test: what in-between slices and a finer intermediate image buy.

    .venv/bin/python bench/marschner_lobb.py [--quick] [--size 256] [--frames 9] [--min-time 0.3] [--out DIR]

Signal (S. R. Marschner, R. J. Lobb, "An evaluation of reconstruction filters for volume
rendering", IEEE Visualization 1994), on [-1, 1]^3::

    rho(x, y, z) = (1 - sin(pi z / 2) + alpha (1 + rho_r(sqrt(x^2 + y^2)))) / (2 (1 + alpha))
    rho_r(r)     = cos(2 pi f_M cos(pi r / 2)),   f_M = 6, alpha = 0.25

sampled analytically on a 41^3 float32 grid (voxel centres at -1 + 2 i / 40, spacing 1), laid
out so that the signal's z runs up the image (see :func:`marschner_lobb`). Its values lie in
[0, 1]; the ripples along r are close to the grid's Nyquist limit, so any reconstruction error
shows as aliasing. The 41^3 samples sit in a 2-voxel zero border (45^3): the signal's solid
lower half (rho > 0.5) reaches the box faces, and without a border the box's own edges -- where
compositing-then-interpolating (shear-warp) and interpolating-then-compositing (ray caster)
differ most, and where the resampled volumes of ``slice_interpolation`` / ``intermediate_scale``
fade out over 1/factor of a voxel instead of one -- would dominate the error. The last block
repeats the shaded case without the border to show that effect.

Transfer function :data:`ML_TF`: an iso-surface-like step, opacity 0 at rho <= 0.45 rising
linearly to 1 (per voxel) at rho = 0.5 and above, gray 1.0, shaded with the default
``Shading()`` (Phong 0.15 / 0.75 / 0.3, shininess 20, one light). A ray is stopped within a
voxel of the 0.45..0.5 shell, which is the sharp case where shear-warp's zeroth-order
resampling between slices aliases at oblique views.

Views: 45 deg about the vertical axis (45, 0), 45/45, 30/20 and, for contrast, the principal-axis
view 0/0 (no shear). Images ``--size`` square (default 256; the 41-voxel volume is magnified
about 3.6 pixels per voxel).

References, per view (both ray casters at step 1/8 voxel, no early termination, no thresholds):
  * "pre" (primary): pre-classified -- the same classified, shaded voxels shear-warp composites,
    interpolated trilinearly -- so the error measures shear-warp's resampling of the *same*
    field and nothing else;
  * "post" (secondary): post-classified -- the signal interpolated trilinearly, then classified
    and shaded per sample (gradient normals). It is what an ideal renderer of the 41^3 samples
    would show; the pre-classified field itself is far from it for a step transfer function.

Shear-warp configurations (thresholds at the defaults, min_voxel_opacity 0.05, max_ray_opacity
0.95): slice_interpolation 1, 2, 4, each with intermediate_scale 1 and 2. Per configuration the
frames are timed interleaved with the x1 configuration's (``trade_study.measure``: 3 rounds a
view, order flipping; median and p10-p90 of all timed frames, delta = ratio of the medians).
Error: ``image_error`` (rmse, max_abs, psnr, ssim on premultiplied RGBA) per view and the
mean. The same is repeated unshaded (``shading=None``, emission-absorption) to separate the
resampling of opacity and colour from that of the normals (the resampler interpolates normal
vectors and quantises them again, while the pre-classified reference interpolates shaded
colours).

Output: ``marschner_lobb.json``, ``marschner_lobb.md`` (the tables and the conclusion printed at
the end) and three PNGs, one per block -- ``marschner_lobb.png`` (shaded),
``marschner_lobb_unshaded.png``, ``marschner_lobb_no_border.png`` -- each with, per view, the
pre-classified reference, the post-classified one, x1, x2, x4 and the is2 combinations, and
below them their absolute differences from the pre-classified reference. The conclusion says,
per block and setting, where it wins (rmse down >= 10 %), where it is neutral and where it
loses, against the time it adds. ``--quick``: views 45/0 and 0/0, 3 frames, temporary folder.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import trade_study as ts  # noqa: E402

from shearwarp_cl import Camera, Renderer, Shading, TransferFunction, Volume  # noqa: E402
from shearwarp_cl.metrics import image_error  # noqa: E402
from shearwarp_cl.raycast import RayCaster  # noqa: E402

F_M = 6.0
ALPHA = 0.25
N = 41
#: Zero voxels around the 41^3 samples (see the module notes).
BORDER = 2
ML_TF = TransferFunction(opacity=[(0.45, 0.0), (0.5, 1.0)], color=[(0.0, 1.0)])
ML_TF_DESC = "opacity 0 at rho <= 0.45, linear to 1 (per voxel) at rho >= 0.5; gray 1.0"
VIEWS = [(45.0, 0.0), (45.0, 45.0), (30.0, 20.0), (0.0, 0.0)]
QUICK_VIEWS = [(45.0, 0.0), (0.0, 0.0)]
CONFIGS = [
    # label, slice_interpolation, intermediate_scale
    ("x1", 1, 1),
    ("x2", 2, 1),
    ("x4", 4, 1),
    ("x1 + is2", 1, 2),
    ("x2 + is2", 2, 2),
    ("x4 + is2", 4, 2),
]
MIN_VOXEL_OPACITY = 0.05
MAX_RAY_OPACITY = 0.95
REFERENCE_STEP = 0.125
#: A setting "wins" at a view when it lowers the rmse against the reference by at least this
#: fraction (10 % ~ +0.9 dB PSNR), and "loses" when it raises it by as much.
WIN_FRACTION = 0.10


def marschner_lobb(n: int = N, f_m: float = F_M, alpha: float = ALPHA, border: int = 0) -> np.ndarray:
    """The Marschner-Lobb signal sampled on an ``n``^3 grid over [-1, 1]^3, float32 ``[k, j, i]``.

    Axes are laid out for :meth:`Camera.orbit`: the signal's z (the axis of the rings, rho
    falling as z rises) runs up the image (array axis 1, rows, reversed: row 0 is z = +1), its x
    along array axis 2 (columns) and its y along array axis 0 (depth at azimuth 0, elevation 0).
    ``border`` zero voxels are added on every side.
    """
    c = np.linspace(-1.0, 1.0, n)
    y, z_rows, x = np.meshgrid(c, c, c, indexing="ij")
    z = -z_rows
    r = np.sqrt(x * x + y * y)
    rho_r = np.cos(2.0 * np.pi * f_m * np.cos(np.pi * r / 2.0))
    rho = (1.0 - np.sin(np.pi * z / 2.0) + alpha * (1.0 + rho_r)) / (2.0 * (1.0 + alpha))
    if border:
        rho = np.pad(rho, border, mode="constant", constant_values=0.0)
    return rho.astype(np.float32)


def _references(volume, shading, cameras, size):
    base = Renderer(volume, ML_TF, shading=shading, min_voxel_opacity=0.0, max_ray_opacity=1.0)
    pre = RayCaster(base.runtime, volume, ML_TF, shading, min_voxel_opacity=0.0, max_ray_opacity=1.0,
                    step=REFERENCE_STEP, classification="pre", early_termination=False,
                    classified=base.classified)
    post = RayCaster(base.runtime, volume, ML_TF, shading, min_voxel_opacity=0.0, max_ray_opacity=1.0,
                     step=REFERENCE_STEP, classification="post", early_termination=False)
    refs_pre, refs_post, geometry = [], [], []
    for cam in cameras:
        view, _ = base.factorize(cam, size)
        refs_pre.append(pre.render(view.matrix, size).copy())
        refs_post.append(post.render(view.matrix, size).copy())
        geometry.append({"principal_axis": "xyz"[view.axis], "shear": [float(s) for s in view.shear],
                         "path_length_per_slice": float(view.path_length),
                         "pixels_per_voxel": float(np.linalg.norm(view.matrix[:3, 0]))})
    return refs_pre, refs_post, geometry


def run_block(label, volume, shading, views, frames, min_time, size):
    cameras = [Camera.orbit(azimuth=a, elevation=e) for a, e in views]
    size_wh = (size, size)
    out = np.empty((size, size, 4), np.float32)
    refs_pre, refs_post, geometry = _references(volume, shading, cameras, size_wh)
    pre_vs_post = [image_error(a, b) for a, b in zip(refs_pre, refs_post)]
    print(f"\n{label}: pre- vs post-classified reference: "
          + ", ".join(f"{ts._fmt_view(v)} {e['psnr']:.1f} dB" for v, e in zip(views, pre_vs_post)),
          flush=True)
    rows, images, base_renderer = [], {}, None
    for name, si, iscale in CONFIGS:
        gc.collect()
        t = time.perf_counter()
        r = Renderer(volume, ML_TF, shading=shading, min_voxel_opacity=MIN_VOXEL_OPACITY,
                     max_ray_opacity=MAX_RAY_OPACITY, slice_interpolation=si, intermediate_scale=iscale)
        m = ts.measure(r, base_renderer, cameras, views, refs_pre, frames, out, min_time)
        imgs = [r.render(cam, size=size_wh).copy() for cam in cameras]
        m["error_vs_post"] = ts.mean_error([dict(image_error(im, ref), view=list(v))
                                            for im, ref, v in zip(imgs, refs_post, views)])
        for pv, im, ref in zip(m["per_view"], imgs, refs_post):
            pv["error_vs_post"] = image_error(im, ref)
        m.update(label=name, slice_interpolation=si, intermediate_scale=iscale,
                 preprocessing_s={k: float(v) for k, v in r.preprocessing.items()},
                 encoding_bytes=dict(r.encoding_bytes), seconds=time.perf_counter() - t)
        m.pop("baseline_times", None)
        images[name] = imgs
        rows.append(m)
        ratio = f"x{m['delta_time_ratio']:.2f}" if "delta_time_ratio" in m else "x1"
        print(f"  {name:9s} {m['frame_ms']['median']:6.2f} ms ({m['frame_ms']['p10']:.2f}-"
              f"{m['frame_ms']['p90']:.2f}) {ratio:>6s}  vs pre: " + "  ".join(
                  f"{ts._fmt_view(pv['view'])} {pv['error']['psnr']:.2f} dB" for pv in m["per_view"])
              + f"  | vs post mean {m['error_vs_post']['psnr']:.2f} dB", flush=True)
        if name == "x1":
            base_renderer = r
        else:
            del r
    del base_renderer
    rows[0]["delta_time_ratio"] = 1.0
    verdicts = _verdicts(rows, views, geometry)
    return {"label": label, "shaded": shading is not None, "views": [list(v) for v in views],
            "geometry": geometry, "pre_vs_post_reference": pre_vs_post, "configs": rows,
            "verdicts": verdicts}, images, (refs_pre, refs_post)


def _verdicts(rows, views, geometry):
    """Per setting and view: rmse ratio and PSNR change against x1, and win / loss / neutral."""
    base = rows[0]
    out = []
    for row in rows[1:]:
        per_view = []
        for k, view in enumerate(views):
            e0, e1 = base["per_view"][k]["error"], row["per_view"][k]["error"]
            ratio = e1["rmse"] / e0["rmse"] if e0["rmse"] > 0 else math.inf
            verdict = ("wins" if ratio <= 1 - WIN_FRACTION else
                       "loses" if ratio >= 1 + WIN_FRACTION else "neutral")
            per_view.append({"view": list(view), "rmse_ratio": ratio,
                             "delta_psnr_db": e1["psnr"] - e0["psnr"],
                             "delta_max_abs": e1["max_abs"] - e0["max_abs"],
                             "path_length_per_slice": geometry[k]["path_length_per_slice"],
                             "verdict": verdict})
        out.append({"label": row["label"], "time_ratio": row["delta_time_ratio"],
                    "mean_delta_psnr_db": row["error"]["psnr"] - base["error"]["psnr"],
                    "per_view": per_view})
    return out


def _verdict_line(v) -> str:
    parts = [f"{ts._fmt_view(p['view'])} {p['verdict']} ({p['delta_psnr_db']:+.2f} dB, rmse "
             f"{p['rmse_ratio'] - 1:+.0%})" for p in v["per_view"]]
    return f"  {v['label']:9s} time x{v['time_ratio']:.2f}: " + "; ".join(parts)


def _summary(v, what) -> str:
    wins = [p for p in v["per_view"] if p["verdict"] == "wins"]
    loses = [p for p in v["per_view"] if p["verdict"] == "loses"]
    neutral = [p for p in v["per_view"] if p["verdict"] == "neutral"]
    f = lambda ps: ", ".join(f"{ts._fmt_view(p['view'])} ({what(p)})" for p in ps)  # noqa: E731
    text = f"{v['label']} (time x{v['time_ratio']:.2f})"
    text += f": wins at {f(wins)}" if wins else ": wins nowhere"
    if neutral:
        text += f"; neutral at {f(neutral)}"
    if loses:
        text += f"; LOSES at {f(loses)}"
    return text


def conclusion(blocks) -> list[str]:
    """Per block: each setting's verdict per view, then which knob wins where, and at what cost."""
    lines = []
    for block in blocks:
        geo = {tuple(v): g for v, g in zip(block["views"], block["geometry"])}
        by = {v["label"]: v for v in block["verdicts"]}
        path = lambda p: f"path/slice {geo[tuple(p['view'])]['path_length_per_slice']:.2f}"  # noqa: E731
        mag = lambda p: f"{geo[tuple(p['view'])]['pixels_per_voxel']:.1f} px/voxel"  # noqa: E731
        lines.append(f"{block['label']} -- against the pre-classified reference; 'wins' = rmse down "
                     f">= {WIN_FRACTION:.0%}, 'loses' = up >= {WIN_FRACTION:.0%}:")
        lines += [_verdict_line(v) for v in block["verdicts"]]
        lines.append("  slice_interpolation: " + _summary(by["x2"], path) + ".")
        g2, g4 = by["x2"]["mean_delta_psnr_db"], by["x4"]["mean_delta_psnr_db"]
        lines.append(f"    x4 over x2: {g4 - g2:+.2f} dB mean for x{by['x4']['time_ratio'] / by['x2']['time_ratio']:.2f}"
                     " the time" + (" -- x2 takes (nearly) all of the gain." if g4 - g2 < 0.3 else "."))
        lines.append("  intermediate_scale 2: " + _summary(by["x1 + is2"], mag) + ".")
        lines.append("  both: " + _summary(by["x2 + is2"], path) + ".")
    return lines


def markdown(results) -> str:
    c = results["conditions"]
    env = results["environment"]
    lines = ["# Marschner–Lobb aliasing test (`bench/marschner_lobb.py`)", "",
             f"Device: {env['device']} ({env['compute_units']} compute units; {env['cpu']}). "
             f"Signal: Marschner–Lobb, f_M = {F_M:g}, α = {ALPHA:g}, {N}³ float32 on [−1, 1]³ (signal z "
             f"up the image), in a {BORDER}-voxel zero border (last block: without). "
             f"Transfer function: {ML_TF_DESC}. {c['size']}×{c['size']} images; shear-warp "
             f"thresholds {MIN_VOXEL_OPACITY} / {MAX_RAY_OPACITY}. Reference: ray caster, step 1/8, "
             "no early termination, no thresholds — *pre*: pre-classified (the same field shear-warp "
             "resamples), *post*: post-classified (per-sample classification and shading). Frame "
             "time: median (p10–p90) of all timed frames, interleaved with ×1's; Δ time = ratio of "
             "the medians.", ""]
    for block in results["blocks"]:
        views = block["views"]
        lines += [f"## {block['label']}", "",
                  "Pre- vs post-classified reference: " + ", ".join(
                      f"{ts._fmt_view(v)} {e['psnr']:.1f} dB" for v, e in
                      zip(views, block["pre_vs_post_reference"])) + ". Path length per slice: "
                  + ", ".join(f"{ts._fmt_view(v)} {g['path_length_per_slice']:.2f}"
                              for v, g in zip(views, block["geometry"])) + ".", "",
                  "| setting | frame ms (p10–p90) | Δ time | " + " | ".join(
                      f"{ts._fmt_view(v)} PSNR / SSIM / max" for v in views)
                  + " | mean PSNR vs pre | mean PSNR vs post |",
                  "|---|---|---|" + "---|" * len(views) + "---|---|"]
        for row in block["configs"]:
            f = row["frame_ms"]
            cells = [f"{pv['error']['psnr']:.2f} / {pv['error']['ssim']:.4f} / "
                     f"{pv['error']['max_abs']:.3f}" for pv in row["per_view"]]
            lines.append(f"| {row['label']} | {f['median']:.2f} ({f['p10']:.2f}–{f['p90']:.2f}) | "
                         f"×{row['delta_time_ratio']:.2f} | " + " | ".join(cells)
                         + f" | {row['error']['psnr']:.2f} | {row['error_vs_post']['psnr']:.2f} |")
        lines.append("")
    lines += ["## Conclusion", "", "```"] + results["conclusion"] + ["```", ""]
    return "\n".join(lines)


def plot(block, images, refs, path: Path) -> None:
    """Per view two rows: the images (reference, post-classified, every setting) and their
    absolute difference from the pre-classified reference (PSNR in the corner)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    refs_pre, refs_post = refs
    labels = [c[0] for c in CONFIGS]
    views = block["views"]
    cols = 2 + len(labels)
    vmax = 0.5
    # crop every tile to the box the references cover (plus a margin), so the volume fills it
    covered = np.zeros(refs_pre[0].shape[:2], bool)
    for ref_a, ref_b in zip(refs_pre, refs_post):
        covered |= (ref_a[..., 3] > 1e-3) | (ref_b[..., 3] > 1e-3)
    rows_any, cols_any = np.flatnonzero(covered.any(axis=1)), np.flatnonzero(covered.any(axis=0))
    m = 4
    if rows_any.size:
        crop = (slice(max(rows_any[0] - m, 0), rows_any[-1] + m + 1),
                slice(max(cols_any[0] - m, 0), cols_any[-1] + m + 1))
    else:
        crop = (slice(None), slice(None))
    h = covered[crop].shape[0] / covered[crop].shape[1]
    tile = 1.3
    nrows = 2 * len(views)
    fig, axes = plt.subplots(nrows, cols, figsize=(tile * cols + 1.1, tile * h * nrows * 1.08 + 0.7),
                             squeeze=False)
    fig.subplots_adjust(left=0.05, right=0.9, bottom=0.01, top=1 - 0.6 / (tile * h * nrows * 1.08 + 0.7),
                        wspace=0.04, hspace=0.08)
    for k, view in enumerate(views):
        tiles = [("reference (pre)", refs_pre[k]), ("post-classified", refs_post[k])] + [
            (lab, images[lab][k]) for lab in labels]
        for col, (name, img) in enumerate(tiles):
            ax = axes[2 * k][col]
            ax.imshow(np.clip(img[crop][..., 0], 0, 1), cmap="gray", vmin=0, vmax=1,
                      interpolation="nearest")
            if k == 0:
                ax.set_title(name, fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{ts._fmt_view(view)}", fontsize=8)
            dax = axes[2 * k + 1][col]
            diff = np.abs(img - refs_pre[k]).max(axis=-1)[crop]
            im = dax.imshow(diff, cmap="magma", vmin=0, vmax=vmax, interpolation="nearest")
            e = image_error(img, refs_pre[k])
            txt = "" if col == 0 else f"{e['psnr']:.1f} dB"
            dax.text(0.03, 0.96, txt, color="white", fontsize=7, va="top", transform=dax.transAxes)
            if col == 0:
                dax.set_ylabel("|diff| vs pre", fontsize=8)
        for ax in list(axes[2 * k]) + list(axes[2 * k + 1]):
            ax.set_xticks([])
            ax.set_yticks([])
    cax = fig.add_axes([0.915, 0.3, 0.012, 0.4])
    fig.colorbar(im, cax=cax, label=f"|image − pre-classified reference|, max over RGBA (0–{vmax})")
    fig.suptitle(f"Marschner–Lobb {N}³, {block['label']}: slice_interpolation ×1/×2/×4, "
                 "+ intermediate_scale 2 (is2); rows: azimuth/elevation", fontsize=9)
    ts.save_figure_atomic(fig, path, dpi=72)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256, help="image side in pixels (default 256)")
    ap.add_argument("--frames", type=int, default=None, help="timed frames per view (default 9; quick 3)")
    ap.add_argument("--min-time", type=float, default=None,
                    help="keep timing a view until this many seconds (default 0.3; quick 0.03)")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default bench/results; --quick: a temporary folder)")
    ap.add_argument("--quick", action="store_true", help="smoke test: views 45/0 and 0/0, 3 frames")
    args = ap.parse_args(argv)
    if args.size < 16:
        ap.error("--size must be at least 16")
    frames = args.frames or (3 if args.quick else 9)
    min_time = args.min_time if args.min_time is not None else (0.03 if args.quick else 0.3)
    views = QUICK_VIEWS if args.quick else VIEWS
    out_dir = args.out or (Path(tempfile.gettempdir()) / "shearwarp_marschner_lobb_quick" if args.quick
                           else ts.RESULTS)
    t_start = time.perf_counter()
    volume = Volume(marschner_lobb(border=BORDER), spacing=(1.0, 1.0, 1.0))
    bare = Volume(marschner_lobb(border=0), spacing=(1.0, 1.0, 1.0))
    print("shearwarp-cl Marschner-Lobb aliasing test (bench/marschner_lobb.py)", flush=True)
    env = ts.environment(Renderer(volume, ML_TF))
    ts.print_environment(env)
    print(f"conditions  ML {N}^3 float32 in a {BORDER}-voxel zero border (f_M {F_M:g}, alpha {ALPHA:g}, values "
          f"{float(volume.data.min()):.3f}..{float(volume.data.max()):.3f}); TF {ML_TF_DESC}; "
          f"{args.size}x{args.size}; thresholds {MIN_VOXEL_OPACITY}/{MAX_RAY_OPACITY}; >= {frames} "
          f"frames a view (more until {min_time:g} s), interleaved with x1", flush=True)
    blocks, figures = [], []
    for label, vol, shading in ((f"shaded gray (Shading() defaults), {BORDER}-voxel zero border", volume, Shading()),
                                (f"unshaded (emission-absorption), {BORDER}-voxel zero border", volume, None),
                                ("shaded gray, no border (the box faces cut the solid lower half)", bare, Shading())):
        block, images, refs = run_block(label, vol, shading, views, frames, min_time, args.size)
        block["border"] = BORDER if vol is volume else 0
        blocks.append(block)
        figures.append((block, images, refs))
    env["loadavg_end"] = list(os.getloadavg())
    results = {
        "script": "bench/marschner_lobb.py", "argv": sys.argv[1:], "environment": env,
        "conditions": {"size": args.size, "frames": frames, "min_time_per_view_s": min_time,
                       "signal": {"f_M": F_M, "alpha": ALPHA, "n": N, "domain": [-1, 1],
                                  "dtype": "float32", "border_voxels": BORDER,
                                  "layout": "array [k, j, i] = rho(x=c_i, y=c_k, z=-c_j), c = linspace(-1, 1, 41)"},
                       "transfer_function": {"opacity": [list(map(float, p)) for p in ML_TF.opacity_points],
                                             "description": ML_TF_DESC},
                       "thresholds": [MIN_VOXEL_OPACITY, MAX_RAY_OPACITY],
                       "reference_step": REFERENCE_STEP, "views": [list(v) for v in views],
                       "win_fraction": WIN_FRACTION},
        "blocks": blocks,
        "run": ts.run_record(),
    }
    results["conclusion"] = conclusion(blocks)
    results["wall_s"] = time.perf_counter() - t_start
    md = ts.run_line(results["run"], "bench/marschner_lobb.py") + markdown(results)
    print("\n" + md)
    out_dir.mkdir(parents=True, exist_ok=True)
    ts.write_atomic(out_dir / "marschner_lobb.json", results, mode="json")
    ts.write_atomic(out_dir / "marschner_lobb.md", md)
    pngs = ["marschner_lobb.png", "marschner_lobb_unshaded.png", "marschner_lobb_no_border.png"]
    for fig_args, name in zip(figures, pngs):
        plot(*fig_args, out_dir / name)
    print(f"wrote {out_dir / 'marschner_lobb.json'}, {out_dir / 'marschner_lobb.md'}, "
          + ", ".join(str(out_dir / n) for n in pngs))
    print(f"load average at end {' '.join(f'{x:.2f}' for x in env['loadavg_end'])}; wall "
          f"{results['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
