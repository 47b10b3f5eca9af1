"""Run the VolPack baseline cases (phantom, CT head, MRI head) and print one line per case.

    python bench/volpack/run_validation.py [--repeats 3] [--json results.json] [--images DIR]

Cases: the 256^3 opaque-shell phantom at 256x256 (az 0 el 0 and az 30 el 20), ct_head.nrrd
with a bone ramp (300 HU -> 0, 1000 HU -> 1) at 512x512 (az 30 el 20, az 45 el 0), and
mri_head_colin27.nii.gz with a skin ramp (40 -> 0, 90 -> 0.8) at 512x512 (same two views),
all shaded, rle mode, 20 frames of 1 degree after one warm-up frame.  Each case is run
``--repeats`` times (a fresh process each, preprocessing included); the line shows the median
over runs of the per-run median frame time, the smallest min and largest max.  Cases whose
data file is missing are skipped with the reason.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import volpack as vp  # noqa: E402

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def cases():
    yield "phantom az0 el0 256", "phantom", [(50, 0.0), (150, 1.0)], (0, 0), (256, 256)
    yield "phantom az30 el20 256", "phantom", [(50, 0.0), (150, 1.0)], (30, 20), (256, 256)
    for view in ((30, 20), (45, 0)):
        yield (f"ct_head bone az{view[0]} el{view[1]} 512", DATA / "ct_head.nrrd",
               [(300, 0.0), (1000, 1.0)], view, (512, 512))
    for view in ((30, 20), (45, 0)):
        yield (f"mri_colin27 skin az{view[0]} el{view[1]} 512", DATA / "mri_head_colin27.nii.gz",
               [(40, 0.0), (90, 0.8)], view, (512, 512))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mode", choices=("rle", "octree"), default="rle")
    ap.add_argument("--shading", choices=("on", "off"), default="on")
    ap.add_argument("--shade-table", choices=("volpack", "corrected"), default="volpack")
    ap.add_argument("--json", default=None, help="write all runs' JSON here")
    ap.add_argument("--images", default=None, help="write each case's last frame (PGM) here")
    args = ap.parse_args(argv)

    print(vp.device_string())
    print(f"{'case':34s} {'median':>8s} {'min':>7s} {'max':>7s}  {'normals':>8s} "
          f"{'classify':>8s} {'octree':>7s}  axes")
    loaded = {}
    out = []
    for name, src, pts, (az, el), size in cases():
        if src == "phantom":
            data, spacing = loaded.setdefault("phantom", (vp.make_shell_phantom(), (1.0, 1.0, 1.0)))
        else:
            if not Path(src).exists():
                print(f"{name:34s} skipped: {src} not found")
                continue
            data, spacing = loaded.setdefault(str(src), vp.load_volume(str(src)))
        runs = []
        for k in range(args.repeats):
            img = None
            if args.images and k == 0:
                Path(args.images).mkdir(parents=True, exist_ok=True)
                img = Path(args.images) / (name.replace(" ", "_") + ".pgm")
            runs.append(vp.measure_volpack(
                data, spacing, vp.ramp(pts), azimuth=az, elevation=el, size=size,
                shading=args.shading == "on", mode=args.mode, out=img,
                shade_table=args.shade_table))
        med = statistics.median(r["median_ms"] for r in runs)
        mn = min(r["min_ms"] for r in runs)
        mx = max(r["max_ms"] for r in runs)

        def pre(key):
            vals = [r["preprocess_s"][key] for r in runs if r["preprocess_s"][key] is not None]
            return f"{statistics.median(vals):7.3f}s" if vals else "       -"

        axes = "".join(sorted(set(runs[0]["view_axes"])))
        print(f"{name:34s} {med:7.2f}ms {mn:6.2f} {mx:7.2f}  {pre('normals')} {pre('classify_rle')} "
              f"{pre('octree')}  {axes}")
        out.append({"case": name, "runs": runs})
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
