"""Instructions per frame and per composited voxel: VolPack 1.0 against this renderer (issue 6).

    .venv/bin/python bench/instructions.py                  # CT head, ct-bone gray, 512^2: ~4 min
    .venv/bin/python bench/instructions.py --colors gray rgb --cases ct_head mri_colin27
    .venv/bin/python bench/instructions.py --quick          # 64^3 demo phantom, 128^2 (< 1 min)

Both sides run under ``valgrind --tool=callgrind`` (instruction counts, ``Ir``, do not depend on
the machine's load), on the same scene as ``frame_time.py``: the same volume, transfer function
(VolPack through its re-indexed tables and materials), view sweep (azimuth +1 deg a frame),
image size, thresholds and shading.

* **VolPack**: the harness (``bench/volpack/volpack_harness.c``) with
  ``--collect-atstart=no --toggle-collect=vpRenderClassifiedVolume --toggle-collect=vpShadeTable``:
  only the frames are counted (its one warm-up frame included: counts are divided by warm-up +
  frames).  Grouped by the inclusive cost of VolPack's functions: *compositing* ``VPComp*``
  (its specialised compositing loops), *warp* ``VPWarp*``, *shade table* ``vpShadeTable``,
  *other* the rest of ``vpRenderClassifiedVolume`` (factoring the view, clearing the
  intermediate image, the opacity-correction table).
* **Ours**: a Python process renders one untimed frame per principal axis the sweep uses (every
  encoding and kernel built), then zeroes callgrind's counters (``CALLGRIND_ZERO_STATS`` through
  ``bench/callgrind_markers.c``, loaded with ctypes), renders the frames and dumps the counters
  (``CALLGRIND_DUMP_STATS_AT``): the dump holds exactly the frames, on every thread.  Grouped by
  PoCL's JIT-compiled work-group functions, ``_pocl_kernel_<kernel>_workgroup`` in PoCL's kernel
  cache: *compositing* (kernel names containing "composite"), *warp* ("warp"), *shade table*
  ("table": the per-frame shading and opacity-correction tables' own kernel, VolPack's
  vpShadeTable; on CPUs the compositing kernel builds the tables itself since commit da12f4b,
  so there they count as compositing and this column is 0), *other kernels*;
  *host (main thread)*: the inclusive cost of the interpreter's ``Py_BytesMain`` -- Python,
  NumPy (factorization, shade table), PyOpenCL, launches and waits.  The total is the sum of
  those.  The rest of the dump, PoCL's worker threads outside the kernels (scheduling and
  spin-waiting for work), is reported apart (``pocl_threads_outside_kernels_per_frame``) and
  left out: under valgrind only one thread runs at a time, so a spinning worker's count grows
  with however long the other threads run (on the CT frame it was 5x the kernels' count).
  PoCL runs one worker thread under valgrind (``POCL_MAX_PTHREAD_COUNT=1``, ``--pocl-threads``):
  the kernels' counts are the same with two (checked on the smoke case: 1.55 / 0.89 / 3.33 M
  either way) and the run is 4x faster.

Composited voxels: the stored (non-transparent: opacity > min_voxel_opacity) voxels of the
slices, counted the same way on both sides -- ours ``Renderer.encoding(axis).voxel_count`` of
the principal axis each frame uses, VolPack's harness counts voxels whose classified opacity
exceeds the threshold (``stored_voxels``; its RLE keeps exactly those, for every axis).  It is
an upper bound on the voxels a frame really resamples (early ray termination skips some), the
same bound on both sides.

Writes ``bench/results/instructions.json`` and ``instructions.md`` (``--out DIR`` elsewhere),
with the git commit and date.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from benchlib import (REPO, RESULTS, md_table, run_record, volpack_inputs,  # noqa: E402
                      write_json, write_text)
import frame_time as ft  # noqa: E402

MARKERS_C = HERE / "callgrind_markers.c"
QUICK_CASE = ft.Case("demo_head_64", "demo:64", {"gray": "ct-bone", "rgb": "ct-bone-color"})

# (group, regular expression on the function name), first match wins
VOLPACK_GROUPS = [("compositing", r"^VPComp"), ("warp", r"^VPWarp"), ("shade table", r"^vpShadeTable$")]
VOLPACK_ROOTS = [r"^vpRenderClassifiedVolume$", r"^vpShadeTable$"]
OURS_GROUPS = [("compositing", r"^_pocl_kernel_.*composite"), ("warp", r"^_pocl_kernel_.*warp"),
               ("shade table", r"^_pocl_kernel_.*table"), ("other kernels", r"^_pocl_kernel_")]


# --------------------------------------------------------------------------------------------
# callgrind


def callgrind_available() -> str | None:
    """None when valgrind and callgrind_annotate are on the PATH, else what is missing."""
    for tool in ("valgrind", "callgrind_annotate"):
        if shutil.which(tool) is None:
            return f"{tool} not found: apt-get install valgrind"
    return None


_LINE = re.compile(r"^\s*([\d,]+)\s+\(\s*[\d.]+%\)\s+(.*?)\s*(\[[^\]]*\])?\s*$")


def parse_annotate(text: str) -> tuple[int, dict[str, int]]:
    """``callgrind_annotate --inclusive=yes`` output -> (program total, {function: inclusive Ir}).

    Function names are stripped of their ``file:`` prefix; recursion levels (``name'2``) are
    dropped; the same function in several objects (PoCL builds one .so per kernel
    specialisation) is summed."""
    total, funcs = None, {}
    for line in text.splitlines():
        m = _LINE.match(line)
        if not m:
            continue
        count = int(m.group(1).replace(",", ""))
        name = m.group(2)
        if name == "PROGRAM TOTALS":
            total = count
            continue
        name = name.split(":", 1)[1] if ":" in name else name
        if re.search(r"'\d+$", name):
            continue
        funcs[name] = funcs.get(name, 0) + count
    if total is None:
        raise ValueError("no PROGRAM TOTALS line: not callgrind_annotate output")
    return total, funcs


def annotate(path: Path, inclusive: bool = True) -> tuple[int, dict[str, int]]:
    """Program total and per-function counts (inclusive, or self) of a callgrind file."""
    r = subprocess.run(["callgrind_annotate", f"--inclusive={'yes' if inclusive else 'no'}",
                        "--threshold=100", str(path)],
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"callgrind_annotate {path} failed: {r.stderr[-2000:]}")
    return parse_annotate(r.stdout)


def group_counts(funcs: dict[str, int], groups) -> dict[str, int]:
    """Sum each function's inclusive count into the first group whose pattern matches it.

    A function whose caller is already in a group is not double-counted as long as the groups'
    patterns name the outermost functions (the work-group functions, VolPack's loops)."""
    out = {name: 0 for name, _ in groups}
    for func, count in funcs.items():
        for name, pattern in groups:
            if re.search(pattern, func):
                out[name] += count
                break
    return out


def callgrind_command(out_file: Path, *extra) -> list[str]:
    return ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out_file}", *extra]


# --------------------------------------------------------------------------------------------
# VolPack


def count_volpack(volume, tf, view, size, frames, workdir: Path) -> dict:
    """VolPack's instructions for ``frames`` frames (+1 warm-up) of the sweep from ``view``."""
    out_file = workdir / "volpack.callgrind"
    launcher = callgrind_command(out_file, "--collect-atstart=no",
                                 *[f"--toggle-collect={r.strip('^$')}" for r in VOLPACK_ROOTS])
    result = ft.sweep_volpack(volume, volpack_inputs(volume, tf), view, size, frames,
                                   launcher=launcher, timeout=3600)
    total, funcs = annotate(out_file)
    counted = frames + 1
    groups = group_counts(funcs, VOLPACK_GROUPS)
    groups["other"] = total - sum(groups.values())
    _, self_cost = annotate(out_file, inclusive=False)
    return {
        "frames_counted": counted,
        "total_per_frame": total / counted,
        "per_frame": {k: v / counted for k, v in groups.items()},
        "stored_voxels": result.get("stored_voxels"),
        "axes": "".join(result["view_axes"]),
        "image_format": result.get("image_format"),
        "materials": result.get("materials"),
        "top_functions_self": _top(self_cost, 12, counted),
    }


def _top(funcs, n, frames):
    return [{"function": f, "per_frame": c / frames}
            for f, c in sorted(funcs.items(), key=lambda kv: -kv[1])[:n]]


# --------------------------------------------------------------------------------------------
# ours


def marker_library() -> Path:
    """Compile ``callgrind_markers.c`` (once) into ``bench/build/``; return the .so."""
    build = HERE / "build"
    build.mkdir(exist_ok=True)
    lib = build / "libcallgrind_markers.so"
    if not lib.exists() or lib.stat().st_mtime < MARKERS_C.stat().st_mtime:
        tmp = lib.with_name(f"{lib.name}.{os.getpid()}.tmp")
        r = subprocess.run(["gcc", "-O1", "-shared", "-fPIC", "-o", str(tmp), str(MARKERS_C)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"compiling {MARKERS_C} failed (valgrind's headers are in the "
                               f"valgrind package):\n{r.stderr}")
        os.replace(tmp, lib)
    return lib


def target(source: str, preset_name: str, view, size, frames: int, dtype: str) -> dict:
    """Runs inside valgrind: prepare every axis untimed, then zero, render, dump."""
    from shearwarp_cl import preset

    markers = ctypes.CDLL(str(marker_library()))
    volume = ft.load_case_volume(source)
    renderer = ft.make_renderer(volume, preset(preset_name))
    cameras = ft._sweep_cameras(view[0], view[1], frames)
    axes = ft.prepare_axes(renderer, cameras, size, dtype)
    out = ft.output_array(size, dtype, renderer)
    ft.render_into(renderer, cameras[0], size, out, dtype)       # warm-up, as the sweeps do
    markers.cg_zero()
    for cam in cameras:
        ft.render_into(renderer, cam, size, out, dtype)
    markers.cg_dump(b"frames")
    stored = ft.stored_voxels(renderer)
    return {"axes": axes, "stored_voxels_by_axis": stored,
            "composited_voxels": sum(stored[a] for a in axes), "dtype": dtype,
            "device": renderer.device_name}


def _frames_dump(workdir: Path) -> Path:
    """The dump callgrind wrote at ``CALLGRIND_DUMP_STATS_AT("frames")``."""
    for path in sorted(workdir.glob("ours.callgrind*")):
        with open(path, errors="replace") as f:
            head = f.read(4096)
        if re.search(r"Trigger:.*frames", head):
            return path
    raise RuntimeError(f"no 'frames' dump in {workdir}: {sorted(p.name for p in workdir.iterdir())}")


def count_ours(case, preset_name, view, size, frames, dtype, workdir: Path, pocl_threads=1) -> dict:
    """Our instructions for ``frames`` frames, PoCL limited to ``pocl_threads`` worker threads
    (None: PoCL's default) -- the kernels' counts do not depend on it, the run time does."""
    marker_library()
    env = dict(os.environ)
    if pocl_threads is not None:
        env["POCL_MAX_PTHREAD_COUNT"] = str(pocl_threads)
    cmd = callgrind_command(workdir / "ours.callgrind") + [
        sys.executable, str(Path(__file__).resolve()), "--_target", case.source, preset_name,
        json.dumps(list(view)), str(size[0]), str(size[1]), str(frames), dtype, ft.layout]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=3600, cwd=str(REPO), env=env)
    if r.returncode != 0:
        raise RuntimeError(f"our renderer under callgrind failed (exit {r.returncode}):\n{r.stderr[-3000:]}")
    info = json.loads(r.stdout.strip().splitlines()[-1])
    dump = _frames_dump(workdir)
    total, funcs = annotate(dump)
    groups = group_counts(funcs, OURS_GROUPS)
    # the main thread runs Python (factorization, tables, launches, waits); PoCL's worker threads
    # run the kernels and PoCL's scheduling between them
    main_thread = funcs.get("Py_BytesMain", funcs.get("main", 0))
    groups["host (main thread)"] = main_thread
    # PoCL's worker threads outside the kernels: scheduling and spin-waiting, which under
    # valgrind (one thread runs at a time) grows with however long the other threads run --
    # not a property of the frame's work, so reported apart and left out of the total
    outside = max(0, total - sum(groups.values()))
    kernels = sorted(f for f in funcs if f.startswith("_pocl_kernel_"))
    return {
        "frames_counted": frames,
        "total_per_frame": sum(groups.values()) / frames,
        "per_frame": {k: v / frames for k, v in groups.items()},
        "pocl_threads_outside_kernels_per_frame": outside / frames,
        "all_threads_per_frame": total / frames,
        "stored_voxels": info["composited_voxels"] / frames,
        "stored_voxels_by_axis": info["stored_voxels_by_axis"],
        "axes": info["axes"],
        "dtype": info["dtype"],
        "device": info["device"],
        "kernel_functions": {f: funcs[f] / frames for f in kernels},
        "pocl_max_pthread_count": env.get("POCL_MAX_PTHREAD_COUNT"),
    }


# --------------------------------------------------------------------------------------------
# the table


def per_voxel(side: dict) -> dict:
    n = side.get("stored_voxels")
    if not n:
        return {}
    out = {"total": side["total_per_frame"] / n}
    out.update({k: v / n for k, v in side["per_frame"].items()})
    return out


def markdown(results) -> str:
    rec = results["run"]
    lines = [f"Instructions per frame (callgrind `Ir`; `bench/instructions.py`, commit "
             f"{rec['git_commit']}, {rec['date_utc']}; output "
             f"{results['conditions'].get('output_dtype', 'uint8')}, "
             f"{ft._layout_words(results['conditions'].get('output_layout', 'RGBA'))}). "
             "Composited voxels = stored voxels of the slices (opacity > min_voxel_opacity), "
             "counted alike on both sides.\n"]
    rows = []
    for s in results["scenes"]:
        label = f"{s['case']} {s['preset']} {s['size'][0]}² az {s['view'][0]:g} el {s['view'][1]:g}"
        for who in ("volpack", "ours"):
            side = s.get(who)
            if side is None:
                continue
            pf, pv = side["per_frame"], per_voxel(side)
            parts = ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in pf.items())
            spin = side.get("pocl_threads_outside_kernels_per_frame")
            if spin is not None:
                parts += f" (+ PoCL threads outside kernels {spin / 1e6:.1f} M, not counted)"
            rows.append([label, "VolPack 1.0" if who == "volpack" else "ours",
                         f"{side['total_per_frame'] / 1e6:.2f} M", parts,
                         "-" if side.get("stored_voxels") is None else f"{side['stored_voxels'] / 1e6:.3f} M",
                         f"{pv.get('total', float('nan')):.1f}",
                         f"{pv.get('compositing', float('nan')):.1f}"])
            label = ""
        if s.get("ours") and s.get("volpack"):
            ratio = s["ours"]["total_per_frame"] / s["volpack"]["total_per_frame"]
            comp = s["ours"]["per_frame"]["compositing"] / max(s["volpack"]["per_frame"]["compositing"], 1)
            rows.append(["", "ours / VolPack", f"{ratio:.2f}", f"compositing {comp:.2f}", "", "", ""])
    lines.append(md_table(["scene", "renderer", "per frame", "by stage, per frame", "composited voxels",
                           "per voxel", "compositing per voxel"], rows))
    return "\n".join(lines)


def print_scene(s) -> None:
    print(f"{s['case']} {s['preset']} {s['size'][0]}x{s['size'][1]} az {s['view'][0]:g} "
          f"el {s['view'][1]:g}:")
    for who in ("volpack", "ours"):
        side = s.get(who)
        if side is None:
            print(f"  {who}: {s.get(who + '_error', 'not measured')}")
            continue
        parts = ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in side["per_frame"].items())
        if "pocl_threads_outside_kernels_per_frame" in side:
            parts += (f"; PoCL threads outside kernels "
                      f"{side['pocl_threads_outside_kernels_per_frame'] / 1e6:.2f} M, not counted")
        pv = per_voxel(side)
        print(f"  {who:8s} {side['total_per_frame'] / 1e6:8.2f} M instructions/frame ({parts}); "
              f"{pv.get('total', float('nan')):.1f} per composited voxel, compositing "
              f"{pv.get('compositing', float('nan')):.1f}; axes {side['axes']}", flush=True)


# --------------------------------------------------------------------------------------------
# main


def parse_args(argv):
    ap = argparse.ArgumentParser(description="Instructions per frame and per voxel (callgrind): "
                                             "VolPack 1.0 against shearwarp-cl.")
    ap.add_argument("--cases", nargs="+", default=["ct_head"], choices=[c.name for c in ft.CASES])
    ap.add_argument("--colors", nargs="+", default=["gray"], choices=ft.COLORS)
    ap.add_argument("--size", type=int, default=512, help="square image size (default 512)")
    ap.add_argument("--view", type=float, nargs=2, default=list(ft.VIEWS[0]),
                    metavar=("AZ", "EL"), help="first view of the sweep (default 30 20)")
    ap.add_argument("--frames", type=int, default=5, help="counted frames (default 5)")
    ap.add_argument("--dtype", choices=("uint8", "float32"), default="uint8")
    ap.add_argument("--layout", choices=ft.LAYOUTS, default="volpack",
                    help="our pixel layout (bench/frame_time.py's --layout; default VolPack's)")
    ap.add_argument("--quick", action="store_true", help="64^3 demo phantom, 128^2, 2 frames")
    ap.add_argument("--out", default=None, help=f"results folder (default {RESULTS}; --quick: a temp dir)")
    ap.add_argument("--no-volpack", action="store_true")
    ap.add_argument("--pocl-threads", type=int, default=1,
                    help="PoCL worker threads under valgrind (default 1; 0: PoCL's default). The "
                         "kernels' counts do not depend on it; spinning workers make valgrind slow")
    ap.add_argument("--_target", nargs=8, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.frames < 1:
        ap.error("--frames must be at least 1")
    return args


def measure_scene(case, color, size, view, frames, dtype, use_volpack, log, pocl_threads=1) -> dict:
    from shearwarp_cl import preset

    preset_name = case.presets[color]
    scene = {"case": case.name, "color": color, "preset": preset_name, "size": list(size),
             "view": list(view), "frames": frames}
    with tempfile.TemporaryDirectory(prefix="callgrind_") as tmp:
        tmp = Path(tmp)
        if use_volpack:
            log(f"{case.name} {color}: VolPack under callgrind")
            try:
                scene["volpack"] = count_volpack(ft.load_case_volume(case.source), preset(preset_name),
                                                 view, size, frames, tmp)
            except Exception as e:  # noqa: BLE001 - report and go on
                scene["volpack_error"] = str(e)
        log(f"{case.name} {color}: ours under callgrind (PoCL's program build alone takes a minute)")
        try:
            scene["ours"] = count_ours(case, preset_name, view, size, frames, dtype, tmp, pocl_threads)
        except Exception as e:  # noqa: BLE001
            scene["ours_error"] = str(e)
    return scene


def main(argv=None) -> int:
    args = parse_args(argv)
    ft.layout = args.layout
    if args._target:
        source, preset_name, view, w, h, frames, dtype, ft.layout = args._target
        print(json.dumps(target(source, preset_name, json.loads(view), (int(w), int(h)),
                                int(frames), dtype)))
        return 0
    missing = callgrind_available()
    if missing:
        print(f"error: {missing}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    cases = [c for c in ft.CASES if c.name in args.cases]
    size, frames, view = (args.size, args.size), args.frames, tuple(args.view)
    if args.quick:
        cases, size, frames = [QUICK_CASE], (128, 128), 2
    out_dir = Path(args.out) if args.out else (Path(tempfile.mkdtemp(prefix="instructions_"))
                                               if args.quick else RESULTS)
    plan = ft.Plan(cases, [size], args.colors, [view], [ft.MAIN_VARIANT], frames, 1, args.dtype,
                   not args.no_volpack)
    volpack_note = ft.check_volpack(plan)
    ft.check_dtype(plan, log)
    if volpack_note and not args.no_volpack:
        log(f"VolPack not measured: {volpack_note}")
    results = {"run": run_record(), "conditions": {
        "min_voxel_opacity": ft.MIN_VOXEL_OPACITY, "max_ray_opacity": ft.MAX_RAY_OPACITY,
        "shading": "Shading() defaults", "step_deg": ft.STEP_DEG, "output_dtype": plan.dtype,
        "output_layout": ft.layout,
        "valgrind": subprocess.run(["valgrind", "--version"], capture_output=True, text=True).stdout.strip()},
        "scenes": []}
    for case in cases:
        reason = ft.case_available(case)
        if reason:
            log(f"{case.name}: skipped: {reason}")
            continue
        for color in args.colors:
            scene = measure_scene(case, color, size, view, frames, plan.dtype, plan.volpack, log,
                                  args.pocl_threads or None)
            results["scenes"].append(scene)
            print_scene(scene)
    results["wall_s"] = time.perf_counter() - t0
    write_json(out_dir / "instructions.json", results)
    write_text(out_dir / "instructions.md", markdown(results))
    log(f"wrote {out_dir / 'instructions.json'} and instructions.md")
    return 0 if all("ours" in s for s in results["scenes"]) else 1


if __name__ == "__main__":
    sys.exit(main())
