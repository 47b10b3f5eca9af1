"""Fast classification's host structures (issue 8): octree build, per-transfer-function answers,
stretch lists, memory, and how tight the stretches are, per base node size.

    .venv/bin/python bench/octree_build.py [--quick] [--repeats 7] [--bases 2 4 8 16]
                                           [--cases ct_head mri_colin27 demo_head_256]
                                           [--json OUT.json] [--md OUT.md]

Cases: ``ct_head.nrrd`` (int16 HU, "ct-bone"), ``mri_head_colin27.nii.gz`` (uint8, "mri-skin")
and ``demo_head_256`` (the package's demo phantom at 256^3, int16, "ct-bone"); the real data is
looked up in ``<repo>/../shared/data`` and a missing file skips its case with the reason.
min_voxel_opacity 0.05 throughout, as in ``frame_time.py``.

What is measured, per case and base node edge B (host NumPy, one process, wall clock,
``time.perf_counter``; median and p10 / p90 of ``--repeats`` runs):

* ``build``: ``MinMaxOctree.build`` over the raw volume; ``build_gradient``: the same with the
  gradient magnitude (its computation, ``shading.gradient_magnitude(shading.gradients(...))``,
  not included: the renderer has it from its preprocessing).
* ``memory``: the octree's bytes over the volume's (value only / value and gradient).
* Per transfer-function change (each repeat a *new* ``TransferFunction`` instance, so its
  lookup table is built as it would be after an edit): ``nodes_flat`` / ``nodes_top_down``:
  ``node_transparency`` without / with the top-down pass; ``stretches``: ``stretch_lists`` for
  one principal axis (the median over the three axes); ``tf_change`` = nodes (the faster) +
  stretches, what a new transfer function costs the host before its first frame;
  ``nodes_gradient``: ``node_transparency`` for a gradient-opacity twin of the function (2-D
  table).
* ``classified``: the voxels inside stretches (what the kernel classifies per frame, the median
  over the three axes) over all voxels; ``visible``: the voxels with opacity >
  min_voxel_opacity over all voxels (the least any culling can leave); the same two for the
  gradient-opacity twin (``grad:``).

``--quick``: the MRI head (or the 64^3 phantom without the data), B = 4 and 8, 3 repeats, no
files written unless ``--json`` / ``--md`` is given (seconds).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import benchlib  # noqa: E402

from shearwarp_cl import TransferFunction, load_volume, preset  # noqa: E402
from shearwarp_cl.octree import MinMaxOctree, node_transparency, stretch_lists  # noqa: E402
from shearwarp_cl.shading import gradient_magnitude, gradients  # noqa: E402

MIN_VOXEL_OPACITY = 0.05

CASES = {
    "ct_head": ("ct_head.nrrd", "ct-bone"),
    "mri_colin27": ("mri_head_colin27.nii.gz", "mri-skin"),
    "demo_head_256": (256, "ct-bone"),
}


def load_case(name):
    """(volume, transfer function) of a case, or (None, reason) when its file is missing."""
    source, tf_name = CASES[name]
    if isinstance(source, int):
        return benchlib.synthetic_volume(source), preset(tf_name)
    path = benchlib.DATA / source
    if not path.exists():
        return None, f"{path} not found"
    return load_volume(path), preset(tf_name)


def fresh(tf: TransferFunction, shift: float) -> TransferFunction:
    """A new instance of ``tf`` with its opacity points moved by ``shift`` data units (no cached
    tables: the cost of a real edit)."""
    return TransferFunction([(x + shift, a) for x, a in tf.opacity_points],
                            color=[(x, c) for x, c in tf.color_points])


def with_gradient(tf: TransferFunction, g_max: float) -> TransferFunction:
    """``tf`` times a gradient-opacity ramp over the lower fifth of the gradient range."""
    return TransferFunction(tf.opacity_points, color=[(x, c) for x, c in tf.color_points],
                            gradient_opacity=[(0.02 * g_max, 0.0), (0.2 * g_max, 1.0)])


def timed(fn, repeats):
    """(last result, list of seconds) of ``repeats`` calls."""
    seconds, out = [], None
    for r in range(repeats):
        start = time.perf_counter()
        out = fn(r)
        seconds.append(time.perf_counter() - start)
    return out, seconds


def ms(seconds) -> dict:
    return benchlib.stats([s * 1e3 for s in seconds])


def classified_voxels(offsets, stretches, axis, shape, base) -> int:
    """Voxels the kernel classifies per frame: each stretch of a node row, once per voxel
    scanline of that row."""
    from shearwarp_cl.volume import permuted_order

    nk, nj, _ = (shape[a] for a in permuted_order(axis))
    nk_b, nj_b = -(-nk // base), -(-nj // base)
    per_row = np.add.reduceat(np.append(stretches[:, 1] - stretches[:, 0], 0),
                              offsets[:-1]) if stretches.size else np.zeros(nk_b * nj_b)
    per_row = np.where(np.diff(offsets) > 0, per_row, 0)
    scan_k = np.minimum(base, nk - base * np.arange(nk_b))
    scan_j = np.minimum(base, nj - base * np.arange(nj_b))
    return int((per_row.reshape(nk_b, nj_b) * scan_k[:, None] * scan_j[None, :]).sum())


def run_case(name, bases, repeats):
    volume, tf = load_case(name)
    if volume is None:
        print(f"{name}: skipped ({tf})")
        return {"case": name, "skipped": tf}
    data = volume.data
    gm = gradient_magnitude(gradients(data, volume.spacing))
    g_max = float(gm.max())
    visible = int((tf.classify(data)[0] > np.float32(MIN_VOXEL_OPACITY)).sum())
    tf_g = with_gradient(tf, g_max)
    visible_g = int((tf_g.classify(data, gm)[0] > np.float32(MIN_VOXEL_OPACITY)).sum())
    rows = []
    for base in bases:
        octree, build = timed(lambda r: MinMaxOctree.build(data, base=base), repeats)
        octree_g, build_g = timed(lambda r: MinMaxOctree.build(data, gm, base=base), repeats)
        transparent, flat = timed(
            lambda r: node_transparency(octree, fresh(tf, r * 1e-3), MIN_VOXEL_OPACITY),
            repeats)
        top, top_down = timed(
            lambda r: node_transparency(octree, fresh(tf, r * 1e-3), MIN_VOXEL_OPACITY,
                                        top_down=True), repeats)
        assert np.array_equal(top, transparent)
        transparent_g, nodes_g = timed(
            lambda r: node_transparency(octree_g, fresh_gradient(tf_g, r), MIN_VOXEL_OPACITY),
            repeats)
        per_axis, classified, classified_g = [], [], []
        for axis in (0, 1, 2):
            (offsets, stretches), s = timed(
                lambda r: stretch_lists(transparent, axis, data.shape, base), repeats)
            per_axis.append(statistics.median(s))
            classified.append(classified_voxels(offsets, stretches, axis, data.shape, base))
            offsets, stretches = stretch_lists(transparent_g, axis, data.shape, base)
            classified_g.append(classified_voxels(offsets, stretches, axis, data.shape, base))
        nodes = min(statistics.median(flat), statistics.median(top_down))
        row = {
            "base": base, "depth": octree.depth, "nodes": int(np.prod(octree.node_counts)),
            "build_ms": ms(build), "build_gradient_ms": ms(build_g),
            "memory_fraction": octree.memory_fraction,
            "memory_fraction_gradient": octree_g.memory_fraction,
            "nodes_flat_ms": ms(flat), "nodes_top_down_ms": ms(top_down),
            "nodes_gradient_ms": ms(nodes_g),
            "stretches_ms_per_axis": [s * 1e3 for s in per_axis],
            "tf_change_ms": (nodes + statistics.median(per_axis)) * 1e3,
            "transparent_nodes": float(transparent.mean()),
            "classified_fraction": float(np.median(classified)) / data.size,
            "visible_fraction": visible / data.size,
            "classified_fraction_gradient": float(np.median(classified_g)) / data.size,
            "visible_fraction_gradient": visible_g / data.size,
        }
        rows.append(row)
        print(f"{name} B={base}: build {row['build_ms']['median']:.1f} ms "
              f"(+gradient {row['build_gradient_ms']['median']:.1f}), memory "
              f"{100 * row['memory_fraction']:.2f} % ({100 * row['memory_fraction_gradient']:.2f}"
              f" % with gradient), nodes flat {row['nodes_flat_ms']['median']:.2f} / top-down "
              f"{row['nodes_top_down_ms']['median']:.2f} / gradient "
              f"{row['nodes_gradient_ms']['median']:.2f} ms, stretches "
              f"{statistics.median(per_axis) * 1e3:.2f} ms, TF change {row['tf_change_ms']:.2f} ms,"
              f" classified {100 * row['classified_fraction']:.1f} % of voxels (visible "
              f"{100 * row['visible_fraction']:.1f} %); gradient twin: classified "
              f"{100 * row['classified_fraction_gradient']:.1f} % (visible "
              f"{100 * row['visible_fraction_gradient']:.1f} %)", flush=True)
    return {"case": name, "shape": list(data.shape), "dtype": str(data.dtype),
            "transfer_function": CASES[name][1], "gradient_max": g_max, "rows": rows}


def fresh_gradient(tf: TransferFunction, r: int) -> TransferFunction:
    return TransferFunction([(x + r * 1e-3, a) for x, a in tf.opacity_points],
                            color=[(x, c) for x, c in tf.color_points],
                            gradient_opacity=tf.gradient_opacity_points)


def markdown(record, results) -> str:
    header = ["case", "B", "depth", "build ms", "build+grad ms", "memory %", "memory+grad %",
              "nodes flat ms", "nodes top-down ms", "nodes grad ms", "stretches ms",
              "TF change ms", "classified %", "visible %", "grad: classified %",
              "grad: visible %"]

    def cell(s):
        return f"{s['median']:.2f} ({s['p10']:.2f}-{s['p90']:.2f})"

    rows = []
    for case in results:
        for r in case.get("rows", []):
            rows.append([case["case"], r["base"], r["depth"], cell(r["build_ms"]),
                         cell(r["build_gradient_ms"]), f"{100 * r['memory_fraction']:.2f}",
                         f"{100 * r['memory_fraction_gradient']:.2f}", cell(r["nodes_flat_ms"]),
                         cell(r["nodes_top_down_ms"]), cell(r["nodes_gradient_ms"]),
                         f"{statistics.median(r['stretches_ms_per_axis']):.2f}",
                         f"{r['tf_change_ms']:.2f}", f"{100 * r['classified_fraction']:.1f}",
                         f"{100 * r['visible_fraction']:.1f}",
                         f"{100 * r['classified_fraction_gradient']:.1f}",
                         f"{100 * r['visible_fraction_gradient']:.1f}"])
    return (benchlib.run_line(record, "octree_build.py")
            + f"CPU: {record['environment']['cpu']} (host NumPy {record['environment']['numpy']})"
            f"; median (p10-p90) of {record['repeats']} runs; min_voxel_opacity "
            f"{MIN_VOXEL_OPACITY}\n\n" + benchlib.md_table(header, rows))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run (seconds)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--bases", type=int, nargs="+", default=[2, 4, 8, 16])
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    parser.add_argument("--json", type=Path)
    parser.add_argument("--md", type=Path)
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.bases = 3, [4, 8]
        if (benchlib.DATA / CASES["mri_colin27"][0]).exists():
            args.cases = ["mri_colin27"]
        else:
            CASES["demo_head_64"] = (64, "ct-bone")
            args.cases = ["demo_head_64"]
    record = benchlib.run_record()
    record["environment"] = benchlib.environment()
    record["device"] = f"host CPU: {record['environment']['cpu']} (NumPy, one thread)"
    record["repeats"] = args.repeats
    print(f"{record['device']}; commit {record['git_commit']}; {record['date_utc']}", flush=True)
    results = [run_case(name, args.bases, args.repeats) for name in args.cases]
    if args.json:
        benchlib.write_json(args.json, {"run": record, "results": results})
    text = markdown(record, results)
    if args.md:
        benchlib.write_text(args.md, text)
    print(text)


if __name__ == "__main__":
    main()
