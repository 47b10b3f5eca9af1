"""Batch throughput: frames/s of one job run serially, on 2 local worker processes and on a
Dask distributed cluster, and the per-frame overhead Dask adds.

    .venv/bin/python bench/batch_throughput.py [--frames 72] [--size 512] [--repeats 3]
                                               [--json bench/results/batch_throughput.json]
    .venv/bin/python bench/batch_throughput.py --quick      # smoke run, a few seconds

The job: the CT head (``../shared/data/ct_head.nrrd``), preset ct-bone, shaded, a
``--frames``-frame orbit (azimuth 0 to 360, elevation 20) at ``--size`` squared, PNG frames in
a temporary folder, rendered with ``force`` (every frame, every time). ``--quick``: the
built-in 64^3 phantom, 12 frames at 128x128, one repeat.

Executors, each timed over ``--repeats`` runs (median, and min/max):

- ``serial``: this process. *cold* is its first run (classification, normals, encodings,
  kernel builds from PoCL's cache); *warm* a rerun, whose Renderer is kept.
- ``local-2``: ``workers=2`` spawned processes; every run starts them afresh, so each run pays
  process start-up and each worker's classification and encodings (cold is warm here).
- ``dask-1`` and ``dask-2``: a ``LocalCluster`` of 1 or 2 worker processes (one thread each),
  started before the clock; *cold* is the first run (each worker builds its Renderer), *warm*
  the reruns (workers keep their Renderers).

Figures: ``frames_per_second`` = frames / wall time of ``batch.run`` (planning, rendering,
writing PNGs, manifest); ``render_fps`` = frames / the rendering loop's time only. The Dask
overhead per frame is (warm dask-1 seconds - warm serial seconds) / frames: one worker doing
the same work as this process, so the difference is scheduling, transfer and the client round
trips. On a 2-core machine PoCL already spreads one frame over both cores, so two workers
compete for the same cores.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DATA = REPO.parent / "shared" / "data"

from shearwarp_cl.batch import run  # noqa: E402
from shearwarp_cl.io import atomic_write_text  # noqa: E402

sys.path.insert(0, str(HERE))
from benchlib import run_record  # noqa: E402


def _job(volume: Path, frames: int, size: int, out: Path, name: str) -> dict:
    return {"render": [{
        "name": name, "volume": str(volume), "preset": "ct-bone", "shading": True,
        "size": [size, size], "orbit": {"frames": frames, "azimuth": [0, 360], "elevation": 20},
        "pattern": str(out / name / "{name}_{frame:04d}.png")}]}


def _time_runs(job, repeats, **kwargs) -> list[dict]:
    runs = []
    for _ in range(repeats + 1):         # the first is the cold run
        start = time.perf_counter()
        summary = run(job, force=True, progress=False, **kwargs)
        wall = time.perf_counter() - start
        runs.append({"seconds": wall, "frames": summary["rendered"],
                     "render_seconds": summary["frame_seconds"]})
    return runs


def _summarize(runs, frames) -> dict:
    cold, warm = runs[0], runs[1:]
    seconds = [r["seconds"] for r in warm]
    med = statistics.median(seconds)
    return {"cold_seconds": cold["seconds"], "cold_fps": frames / cold["seconds"],
            "warm_seconds_median": med, "warm_seconds_min": min(seconds),
            "warm_seconds_max": max(seconds), "frames_per_second": frames / med,
            "render_fps": frames / statistics.median(r["render_seconds"] for r in warm)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=72)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="write the results here (atomically)")
    parser.add_argument("--quick", action="store_true", help="phantom, 12 frames, 128x128, 1 repeat")
    parser.add_argument("--no-dask", action="store_true", help="skip the Dask executors")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="batch_throughput_") as tmp:
        tmp = Path(tmp)
        if args.quick:
            import numpy as np

            from shearwarp_cl import demo_volume
            volume = tmp / "phantom.npy"
            np.save(volume, demo_volume(64).data)
            frames, size, repeats = 12, 128, 1
        else:
            volume = DATA / "ct_head.nrrd"
            if not volume.exists():
                print(f"skipped: {volume} is absent (the benchmark uses ../shared/data beside "
                      "the checkout)")
                return 0
            frames, size, repeats = args.frames, args.size, args.repeats
        results = {"run": run_record(), "volume": volume.name, "frames": frames, "size": [size, size],
                   "repeats": repeats, "cpus": os.cpu_count(), "executors": {}}

        def measure(label, **kwargs):
            job = _job(volume, frames, size, tmp, label)
            runs = _time_runs(job, repeats, **kwargs)
            results["executors"][label] = {**_summarize(runs, frames), "runs": runs}
            r = results["executors"][label]
            print(f"{label:8s} cold {r['cold_seconds']:6.2f} s ({r['cold_fps']:5.1f} frames/s)  "
                  f"warm {r['warm_seconds_median']:6.2f} s ({r['frames_per_second']:5.1f} "
                  f"frames/s, rendering loop {r['render_fps']:5.1f} frames/s)", flush=True)

        print(f"{volume.name}, {frames} frames at {size}x{size}, shaded ct-bone, "
              f"{repeats} warm repeat(s)")
        measure("serial")
        measure("local-2", workers=2)
        if not args.no_dask:
            try:
                import distributed
            except ImportError:
                print("dask: skipped, install the extra: pip install 'shearwarp-cl[dask]'")
            else:
                for n in (1, 2):
                    with distributed.LocalCluster(n_workers=n, threads_per_worker=1,
                                                  processes=True, dashboard_address=None) as c, \
                            distributed.Client(c) as client:
                        measure(f"dask-{n}", client=client)
                ex = results["executors"]
                overhead = (ex["dask-1"]["warm_seconds_median"]
                            - ex["serial"]["warm_seconds_median"]) / frames
                results["dask_overhead_ms_per_frame"] = overhead * 1e3
                print(f"Dask overhead: {overhead * 1e3:.1f} ms per frame (warm dask-1 against "
                      "warm serial)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
