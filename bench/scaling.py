"""Scaling study (issue 6, part 5): frame and preprocessing time against volume size and image
size, one core against two, and the memory-bandwidth bound.

    .venv/bin/python bench/scaling.py              # 64^3 .. 512^3 and 256^2 .. 2048^2: ~6 minutes
    .venv/bin/python bench/scaling.py --quick      # 64^3, 128^3; 256^2, 512^2; 3 frames (< 1 min)
    .venv/bin/python bench/scaling.py --volumes 64 128 256 --images 512 1024 --frames 10

The volume is the package's demo head phantom (``shearwarp_cl.volume.demo_volume``) *generated*
at each size N^3 (int16 HU, 1 mm voxels), preset "ct-bone", shaded gray, min_voxel_opacity
0.05, max_ray_opacity 0.95, the sweep of ``frame_time.py`` (azimuth 30 + 1 deg a frame,
elevation 20), 8-bit output where the Renderer has it (``--dtype``).

* Volume size: N in ``--volumes`` at ``--base-image`` (512^2).
* Image size: S^2 in ``--images`` on the ``--base-volume`` (256^3).
* One core against two: every point is measured in a fresh process, once under
  ``taskset -c 0`` (PoCL's threads are then left unpinned, ``device._pin_pocl_threads``, which
  also takes back the POCL_AFFINITY this parent process hands down) and once on both cores.
* Preprocessing: the sum of ``Renderer.preprocessing`` but the program builds (the volume's
  upload, gradients, classification, normals, the encoding of the first view's axis and its
  upload, whichever the checkout's path reports) and the wall time from ``Renderer(...)`` to
  the first image.
* Frame time: median of ``frame_ms`` over ``--frames`` frames after one untimed frame per
  principal axis and a warm-up frame; composite / warp / host from ``renderer.timings``.
* Bandwidth bound: the bytes a frame must move -- the encoding of its principal axis read
  once, the intermediate image written once and read once by the warp (pixels x (channels +
  1) x 4 bytes) and the output image written once -- divided by the bandwidth measured in the
  same process: a NumPy copy of a 256 MB array (one copy per core in threads on two cores;
  bytes read + written over the time).
* Growth: the exponent p of cost = c N^p fitted (least squares in log-log) over the measured
  sizes, per series.

Writes ``bench/results/scaling.json``, ``scaling.md`` and ``scaling.png`` (``--out DIR``;
``--quick`` writes to a temporary folder unless given one), with the git commit and date.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from benchlib import (REPO, RESULTS, environment, md_table, proc_status_kb, run_record,  # noqa: E402
                      synthetic_volume, write_json, write_text)
import frame_time as ft  # noqa: E402

# Premultiplied RGBA frames, as this study has always measured: its bandwidth bound
# (frame_bytes) counts four values an output pixel.
ft.layout = "RGBA"

PRESET = "ct-bone"
VOLUMES = [64, 128, 256, 384, 512]
IMAGES = [256, 512, 1024, 2048]
BASE_VOLUME = 256
BASE_IMAGE = 512
BANDWIDTH_BYTES = 256 * 2**20


# --------------------------------------------------------------------------------------------
# measured in a fresh process


def copy_bandwidth(nbytes: int = BANDWIDTH_BYTES, repeats: int = 5) -> dict:
    """Main-memory bandwidth from NumPy copies, in bytes/s (read + written over the time): one
    copy on one thread, and one copy per CPU of this process's affinity in threads (NumPy
    releases the GIL while copying)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1

    def run(threads: int) -> float:
        part = nbytes // threads // 8
        src = [np.ones(part) for _ in range(threads)]
        dst = [np.empty(part) for _ in range(threads)]
        best = 0.0
        for _ in range(repeats):
            workers = [threading.Thread(target=np.copyto, args=(d, s)) for d, s in zip(dst, src)]
            t = time.perf_counter()
            for w in workers:
                w.start()
            for w in workers:
                w.join()
            best = max(best, 2 * part * 8 * threads / (time.perf_counter() - t))
        return best

    one = run(1)
    return {"one_thread": one, "all_cpus": run(cpus) if cpus > 1 else one, "cpus": cpus}


def frame_bytes(renderer, timings, size, dtype) -> dict:
    """Bytes one frame must move: encoding read, intermediate image written and read, output
    written."""
    axis = timings.get("axis", "z")
    width, height = timings.get("intermediate_size", (0, 0))
    channels = 1 if renderer.transfer_function.is_gray else 3
    intermediate = int(width) * int(height) * (channels + 1) * 4
    output = size[0] * size[1] * 4 * (1 if dtype == "uint8" else 4)
    encoding = int(renderer.encoding_bytes.get(axis, 0))
    return {"encoding": encoding, "intermediate": 2 * intermediate, "output": output,
            "total": encoding + 2 * intermediate + output}


def time_frames(renderer, size, frames, dtype) -> dict:
    """Median frame time over a sweep (every axis prepared, one warm-up frame)."""
    cameras = ft._sweep_cameras(ft.VIEWS[0][0], ft.VIEWS[0][1], frames)
    ft.prepare_axes(renderer, cameras, size, dtype)
    sweep = ft.sweep_ours(renderer, cameras, size, dtype)
    moved = frame_bytes(renderer, renderer.timings, size, dtype)
    return {"size": list(size), "frame_ms": sweep["frame_median_ms"],
            "frame_spread_ms": [min(r["frame_ms"] for r in sweep["frames"]),
                                max(r["frame_ms"] for r in sweep["frames"])],
            "composite_ms": sweep["composite_median_ms"], "warp_ms": sweep["warp_median_ms"],
            "host_ms": sweep["host_median_ms"], "axes": sweep["axes"], "bytes": moved}


def worker(n: int, sizes, frames: int, dtype: str) -> dict:
    """One volume size in this (fresh) process: preprocessing, then frames at each size."""
    from shearwarp_cl import Camera, preset

    t = time.perf_counter()
    volume = synthetic_volume(n)
    generate_s = time.perf_counter() - t
    gc.collect()
    renderer = ft.make_renderer(volume, preset(PRESET))
    cam0 = Camera.orbit(azimuth=ft.VIEWS[0][0], elevation=ft.VIEWS[0][1])
    t = time.perf_counter()
    ft.render_into(renderer, cam0, tuple(sizes[0]), ft.output_array(sizes[0], dtype), dtype)
    first_image_s = time.perf_counter() - t
    pre = dict(renderer.preprocessing)
    return {
        "n": n, "generate_s": generate_s, "first_image_s": first_image_s, "preprocessing": pre,
        # every stage (NumPy or device path) but the program builds
        "preprocessing_s": sum(v for k, v in pre.items() if not k.startswith("build")),
        "stored_voxels": ft.stored_voxels(renderer),
        "frames": [time_frames(renderer, tuple(s), frames, dtype) for s in sizes],
        "bandwidth": copy_bandwidth(),
        "compute_units": int(renderer.runtime.device.max_compute_units),
        "affinity_cpus": len(os.sched_getaffinity(0)),
        "peak_rss_bytes": (proc_status_kb("VmHWM") or 0) * 1024,
    }


def run_worker(n, sizes, frames, dtype, cores: int) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", str(n), json.dumps(sizes),
           str(frames), dtype]
    if cores == 1:
        cmd = ["taskset", "-c", "0"] + cmd
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, cwd=str(REPO))
    if r.returncode != 0:
        raise RuntimeError(f"worker {n}^3 on {cores} core(s) failed (exit {r.returncode}):\n"
                           f"{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# analysis


def growth_exponent(xs, ys) -> float | None:
    """p of y = c x^p, least squares in log-log; None with fewer than two points."""
    pts = [(x, y) for x, y in zip(xs, ys) if x and y and y > 0]
    if len(pts) < 2:
        return None
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(lx, ly, 1)[0])


def bound_ms(frame: dict, bandwidth: dict, cores: int) -> float:
    bw = bandwidth["all_cpus"] if cores > 1 else bandwidth["one_thread"]
    return 1e3 * frame["bytes"]["total"] / bw


def series(results, cores):
    """Per core count: the volume series (at the base image) and the image series (base volume)."""
    runs = results["runs"][str(cores)]
    vol = []
    for w in sorted(runs.values(), key=lambda w: w["n"]):
        f = next((f for f in w["frames"] if f["size"][0] == results["base_image"]), None)
        if f is not None:
            vol.append((w, f))
    base = runs.get(str(results["base_volume"]))
    img = [(base, f) for f in base["frames"]] if base else []
    return vol, img


def summarize(results) -> dict:
    out = {}
    for cores in results["cores"]:
        vol, img = series(results, cores)
        ns = [w["n"] for w, _ in vol]
        ss = [f["size"][0] for _, f in img]
        out[str(cores)] = {
            "frame_vs_n": growth_exponent(ns, [f["frame_ms"] for _, f in vol]),
            "composite_vs_n": growth_exponent(ns, [f["composite_ms"] for _, f in vol]),
            "preprocessing_vs_n": growth_exponent(ns, [w["preprocessing_s"] for w, _ in vol]),
            "stored_voxels_vs_n": growth_exponent(ns, [sum(w["stored_voxels"].values())
                                                       / len(w["stored_voxels"]) for w, _ in vol]),
            "frame_vs_image_side": growth_exponent(ss, [f["frame_ms"] for _, f in img]),
            "warp_vs_image_side": growth_exponent(ss, [f["warp_ms"] for _, f in img]),
        }
    return out


# --------------------------------------------------------------------------------------------
# output


def _p(x):
    return "-" if x is None else f"{x:.2f}"


def markdown(results) -> str:
    rec, fits = results["run"], results["fits"]
    parts = [f"Scaling (`bench/scaling.py`, commit {rec['git_commit']}, {rec['date_utc']}; "
             f"{results['environment'].get('device')}; demo phantom N³, {PRESET}, shaded gray, "
             f"output {results['dtype']}). Bound = bytes a frame moves ÷ measured copy bandwidth.\n"]
    rows = []
    for cores in results["cores"]:
        vol, _ = series(results, cores)
        for w, f in vol:
            rows.append([f"{w['n']}³", cores, f"{w['preprocessing_s']:.2f}", f"{w['first_image_s']:.2f}",
                         f"{f['frame_ms']:.2f}", f"{f['composite_ms']:.2f} / {f['warp_ms']:.2f} / "
                         f"{f['host_ms']:.2f}", f"{f['bytes']['total'] / 1e6:.1f}",
                         f"{bound_ms(f, w['bandwidth'], cores):.2f}"])
    parts.append(f"Volume size, {results['base_image']}² image\n")
    parts.append(md_table(["volume", "cores", "preprocessing, s", "1st image, s", "frame, ms",
                           "composite / warp / host", "MB moved", "bound, ms"], rows))
    rows = []
    for cores in results["cores"]:
        _, img = series(results, cores)
        for w, f in img:
            rows.append([f"{f['size'][0]}²", cores, f"{f['frame_ms']:.2f}",
                         f"{f['composite_ms']:.2f} / {f['warp_ms']:.2f} / {f['host_ms']:.2f}",
                         f"{f['bytes']['total'] / 1e6:.1f}", f"{bound_ms(f, w['bandwidth'], cores):.2f}"])
    parts.append(f"\nImage size, {results['base_volume']}³ volume\n")
    parts.append(md_table(["image", "cores", "frame, ms", "composite / warp / host", "MB moved",
                           "bound, ms"], rows))
    rows = [[c, _p(f["frame_vs_n"]), _p(f["composite_vs_n"]), _p(f["preprocessing_vs_n"]),
             _p(f["stored_voxels_vs_n"]), _p(f["frame_vs_image_side"]), _p(f["warp_vs_image_side"])]
            for c, f in fits.items()]
    parts.append("\nGrowth exponents p (cost ∝ N^p, N the volume side or the image side; "
                 "least squares in log-log)\n")
    parts.append(md_table(["cores", "frame vs N", "composite vs N", "preprocessing vs N",
                           "stored voxels vs N", "frame vs image side", "warp vs image side"], rows))
    bw = {c: next(iter(results["runs"][str(c)].values()))["bandwidth"] for c in results["cores"]}
    parts.append("\nMeasured copy bandwidth: " + "; ".join(
        f"{c} core(s) {(b['all_cpus'] if c > 1 else b['one_thread']) / 1e9:.1f} GB/s" for c, b in bw.items()))
    return "\n".join(parts) + "\n"


def plot(results, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.ticker
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    for cores, style in zip(results["cores"], ("o-", "s--")):
        vol, img = series(results, cores)
        ns = [w["n"] for w, _ in vol]
        axes[0].plot(ns, [f["frame_ms"] for _, f in vol], style, label=f"frame, {cores} core(s)")
        axes[0].plot(ns, [bound_ms(f, w["bandwidth"], cores) for w, f in vol], style, alpha=0.5,
                     color="gray", label=f"bandwidth bound, {cores} core(s)")
        axes[1].plot(ns, [w["preprocessing_s"] for w, _ in vol], style, label=f"{cores} core(s)")
        ss = [f["size"][0] for _, f in img]
        axes[2].plot(ss, [f["frame_ms"] for _, f in img], style, label=f"frame, {cores} core(s)")
        axes[2].plot(ss, [bound_ms(f, w["bandwidth"], cores) for w, f in img], style, alpha=0.5,
                     color="gray", label=f"bandwidth bound, {cores} core(s)")
    titles = (f"frame time, {results['base_image']}² image", "preprocessing (one axis)",
              f"frame time, {results['base_volume']}³ volume")
    xlabels = ("volume side N (voxels)", "volume side N (voxels)", "image side (pixels)")
    ylabels = ("ms", "s", "ms")
    ticks = (results["volumes"], results["volumes"], results["images"])
    for ax, title, xl, yl, xt in zip(axes, titles, xlabels, ylabels, ticks):
        ax.set_xscale("log", base=2)
        ax.set_xticks(xt, [str(t) for t in xt])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    rec = results["run"]
    fig.suptitle(f"shearwarp-cl scaling, demo phantom, {PRESET} (commit {str(rec['git_commit'])[:12]}, "
                 f"{rec['date_utc'][:10]})", fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# main


def parse_args(argv):
    ap = argparse.ArgumentParser(description="Frame and preprocessing time against volume and "
                                             "image size, 1 core against 2, bandwidth bound.")
    ap.add_argument("--volumes", nargs="+", type=int, default=VOLUMES, help="volume sides N")
    ap.add_argument("--images", nargs="+", type=int, default=IMAGES, help="square image sides")
    ap.add_argument("--base-volume", type=int, default=BASE_VOLUME)
    ap.add_argument("--base-image", type=int, default=BASE_IMAGE)
    ap.add_argument("--frames", type=int, default=10, help="timed frames per point (default 10)")
    ap.add_argument("--cores", nargs="+", type=int, default=[1, 2], choices=[1, 2])
    ap.add_argument("--dtype", choices=("uint8", "float32"), default="uint8")
    ap.add_argument("--quick", action="store_true", help="64^3, 128^3; 256^2, 512^2; 3 frames")
    ap.add_argument("--out", default=None, help=f"results folder (default {RESULTS})")
    ap.add_argument("--_worker", nargs=4, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.quick:
        args.volumes, args.images, args.frames = [64, 128], [256, 512], 3
        args.base_volume, args.base_image = 128, 512
    if args.base_image not in args.images:
        args.images = sorted(set(args.images) | {args.base_image})
    if args.base_volume not in args.volumes:
        args.volumes = sorted(set(args.volumes) | {args.base_volume})
    if args.frames < 1:
        ap.error("--frames must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args._worker:
        n, sizes, frames, dtype = args._worker
        print(json.dumps(worker(int(n), [tuple(s) for s in json.loads(sizes)], int(frames), dtype)))
        return 0
    if 1 in args.cores and shutil.which("taskset") is None:
        print("error: taskset not found (util-linux) for the one-core runs", file=sys.stderr)
        return 1
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    plan = ft.Plan([], [], [], [], [], args.frames, 1, args.dtype, False)
    ft.check_dtype(plan, log)
    from shearwarp_cl import preset

    results = {"run": run_record(), "dtype": plan.dtype, "preset": PRESET, "frames": args.frames,
               "base_volume": args.base_volume, "base_image": args.base_image,
               "cores": args.cores, "volumes": args.volumes, "images": args.images,
               "runs": {str(c): {} for c in args.cores},
               "environment": environment(ft.make_renderer(synthetic_volume(16), preset(PRESET)))}
    for n in args.volumes:
        sizes = ([(s, s) for s in args.images] if n == args.base_volume
                 else [(args.base_image, args.base_image)])
        for cores in args.cores:
            w = run_worker(n, sizes, args.frames, plan.dtype, cores)
            results["runs"][str(cores)][str(n)] = w
            f = next(f for f in w["frames"] if f["size"][0] == args.base_image)
            log(f"{n}^3, {cores} core(s): preprocessing {w['preprocessing_s']:.2f} s, first image "
                f"{w['first_image_s']:.2f} s, frame at {args.base_image}^2 {f['frame_ms']:.2f} ms "
                f"(bound {bound_ms(f, w['bandwidth'], cores):.2f} ms)"
                + ("; " + ", ".join(f"{g['size'][0]}^2 {g['frame_ms']:.2f} ms" for g in w["frames"])
                   if len(w["frames"]) > 1 else ""))
    results["fits"] = summarize(results)
    results["wall_s"] = time.perf_counter() - t0
    out = Path(args.out) if args.out else (Path(tempfile.mkdtemp(prefix="scaling_"))
                                           if args.quick else RESULTS)
    write_json(out / "scaling.json", results)
    md = markdown(results)
    write_text(out / "scaling.md", md)
    plot(results, out / "scaling.png")
    print("\n" + md)
    log(f"wrote {out}/scaling.json, scaling.md, scaling.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
