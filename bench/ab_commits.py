"""Frame time of the working tree against another commit, interleaved in one process.

This VM's speed moves by tens of percent between runs minutes apart, so two versions compare
only when their frames alternate in one process. This script renders the same sweep with the
package and kernels of ``BASE`` (any git revision, checked out into a temporary worktree and
imported under another name, its kernels read from that worktree) and with the working tree's,
frame by frame, the order flipping every frame.

    .venv/bin/python bench/ab_commits.py HEAD~1 --case ct_head --size 512 --frames 200

Per side it reports the medians and p10-p90 of ``frame_ms``, ``overhead_ms``,
``composite_ms`` and ``warp_ms`` (``Renderer.timings``), and B - A and B / A, with the largest
difference of the first frames' images (0 where a change only moves speed). Both sides render
8-bit frames in VolPack's layout with the frame-time benchmark's thresholds and shading
(``bench/frame_time.py``). ``--json`` writes the figures with the run record (commit, date).
A base older than the working tree's public API (``Renderer``, ``Camera.orbit``, ``render``
with ``out``, ``dtype`` and ``mode``) cannot be compared this way.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchlib import REPO, environment, run_record, stats, write_json
from frame_time import (CASES, MAX_RAY_OPACITY, MIN_VOXEL_OPACITY, case_available,
                        load_case_volume, make_renderer, output_array, render_into)

CASE_NAMES = {case.name: case for case in CASES}

KEYS = ("frame_ms", "overhead_ms", "composite_ms", "warp_ms")
#: The name the base commit's package is imported under.
BASE_PACKAGE = "shearwarp_base"


def checkout(revision: str, into: Path) -> str:
    """A detached worktree of ``revision`` at ``into``; returns its full commit."""
    commit = subprocess.run(["git", "rev-parse", "--verify", f"{revision}^{{commit}}"],
                            cwd=REPO, capture_output=True, text=True)
    if commit.returncode != 0:
        raise SystemExit(f"ab_commits: {revision!r} is not a commit of {REPO}: "
                         f"{commit.stderr.strip()}; name one as git does (HEAD~1, a hash, a tag)")
    done = subprocess.run(["git", "worktree", "add", "--detach", "--force", str(into),
                           commit.stdout.strip()], cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"ab_commits: could not check out {revision}: {done.stderr.strip()}")
    return commit.stdout.strip()


def import_base(worktree: Path, packages: Path):
    """The worktree's package, copied to ``packages`` as BASE_PACKAGE and imported, its kernels
    read from the worktree (the installed package maps its own kernels folder)."""
    shutil.copytree(worktree / "shearwarp_cl", packages / BASE_PACKAGE)
    sys.path.insert(0, str(packages))
    base = importlib.import_module(BASE_PACKAGE)
    device = importlib.import_module(f"{BASE_PACKAGE}.device")
    kernels = worktree / "kernels"
    device.kernel_directory = lambda: str(kernels)
    device.kernel_source = lambda name: (kernels / name).read_text()
    return base


def make(package, volume, preset_name: str, size, dtype: str):
    """A renderer of ``package`` as the frame-time benchmark makes one, and its output array."""
    renderer = make_renderer(volume, package.preset(preset_name), package=package)
    return renderer, output_array(size, dtype, renderer)


def interleave(sides: dict, view, size, frames: int, dtype: str) -> tuple[dict, float]:
    """``frames`` frames a side, 1 degree apart in azimuth (20 distinct views, repeated), the
    two sides alternating and the order flipping every frame; returns the timings per side
    and the largest difference of the first frames' images."""
    azimuth, elevation = view
    names = list(sides)
    for name, (package, renderer, out) in sides.items():  # a warm-up frame each
        render_into(renderer, package.Camera.orbit(azimuth=azimuth, elevation=elevation),
                    size, out, dtype)
    timings = {name: {key: [] for key in KEYS} for name in names}
    first_difference = 0.0
    for f in range(frames):
        for name in (names if f % 2 == 0 else names[::-1]):
            package, renderer, out = sides[name]
            camera = package.Camera.orbit(azimuth=azimuth + f % 20, elevation=elevation)
            render_into(renderer, camera, size, out, dtype)
            for key in KEYS:
                timings[name][key].append(renderer.timings[key])
        if f < 3:
            a, b = (sides[name][2].astype(np.float64) for name in names)
            first_difference = max(first_difference, float(np.abs(a - b).max()))
    return timings, first_difference


def summary(timings: dict) -> dict:
    """Per side and key: median, p10, p90 (benchlib.stats); B - A and B / A of the medians."""
    out = {name: {key: stats(values) for key, values in side.items()}
           for name, side in timings.items()}
    out["B-A"] = {key: out["B"][key]["median"] - out["A"][key]["median"] for key in KEYS}
    out["B/A"] = {key: out["B"][key]["median"] / out["A"][key]["median"]
                  if out["A"][key]["median"] else float("nan") for key in KEYS}
    return out


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("base", help="the commit to compare against (A; B is the working tree)")
    p.add_argument("--case", default="ct_head", choices=sorted(CASE_NAMES),
                   help="volume and presets of bench/frame_time.py (default ct_head)")
    p.add_argument("--color", default="gray", choices=("gray", "rgb"))
    p.add_argument("--size", type=int, default=512, help="square image side (default 512)")
    p.add_argument("--view", type=float, nargs=2, default=(30.0, 20.0), metavar=("AZ", "EL"))
    p.add_argument("--frames", type=int, default=200, help="frames a side (default 200)")
    p.add_argument("--dtype", default="uint8", choices=("uint8", "float32"))
    p.add_argument("--json", help="write the figures here (with the run record)")
    args = p.parse_args(argv)
    if args.frames < 1 or args.size < 1:
        p.error("--frames and --size must be positive")
    return args


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    case = CASE_NAMES[args.case]
    missing = case_available(case)
    if missing:
        print(f"ab_commits: skipped: {missing}")
        return 0
    import shearwarp_cl

    record = run_record(["ab_commits.py", *argv])
    size = (args.size, args.size)
    work = Path(tempfile.mkdtemp(prefix="ab_commits_"))
    worktree = work / "base"
    try:
        base_commit = checkout(args.base, worktree)
        base = import_base(worktree, work / "packages")
        volume = load_case_volume(case.source)
        preset_name = case.presets[args.color]
        sides = {}
        for name, package in (("A", base), ("B", shearwarp_cl)):
            # each side its own Volume: the base's checks its own type
            own = volume if package is shearwarp_cl else package.Volume(volume.data,
                                                                        spacing=volume.spacing)
            sides[name] = (package, *make(package, own, preset_name, size, args.dtype))
        timings, difference = interleave(sides, args.view, size, args.frames, args.dtype)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=REPO,
                       capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    result = summary(timings)
    env = environment(sides["B"][1])
    print(f"bench/ab_commits.py, {record['date_utc']}: {record['command']}")
    print(f"device      {env.get('device')} ({env.get('cpu')}, {env.get('affinity_cpus')} CPUs)")
    print(f"A           {base_commit} ({args.base}); B the working tree, {record['git_commit']}")
    print(f"conditions  {args.case} {preset_name} {args.size}^2 az {args.view[0]:g} "
          f"el {args.view[1]:g} (+1 deg a frame, 20 views), {args.frames} frames a side, "
          f"interleaved; {args.dtype}, VolPack's layout; shaded, {MIN_VOXEL_OPACITY} / "
          f"{MAX_RAY_OPACITY}")
    print(f"first frames: images differ by at most {difference:g}")
    for key in KEYS:
        a, b = result["A"][key], result["B"][key]
        print(f"{key:13s} A {a['median']:7.3f} ({a['p10']:.3f}-{a['p90']:.3f})  "
              f"B {b['median']:7.3f} ({b['p10']:.3f}-{b['p90']:.3f})  "
              f"B-A {result['B-A'][key]:+.3f} ms  B/A {result['B/A'][key]:.3f}")
    if args.json:
        write_json(args.json, {"run": record, "base": base_commit, "conditions": vars(args),
                               "environment": env, "first_frames_max_difference": difference,
                               "timings": result})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
