"""The benchmark scripts' own logic: VolPack's colour model and RGB harness, callgrind output
parsing and grouping, growth exponents, bytes a frame moves, the run record."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

import benchlib  # noqa: E402
import frame_time  # noqa: E402
import instructions  # noqa: E402
import scaling  # noqa: E402

vp = benchlib.vp


# --------------------------------------------------------------------------------------------
# VolPack's colour model


def test_constant_colour_is_one_material_without_weights():
    _, quant = vp.quantize(np.zeros((2, 2, 2), np.uint8))
    model = vp.color_model([(40.0, (0.93, 0.76, 0.65))], quant)
    assert model.channels == 3 and model.count == 1
    assert model.weights is None and model.weight_index is None
    np.testing.assert_allclose(model.materials, [[0.93, 0.76, 0.65]], rtol=1e-6)


def test_gray_points_give_one_channel():
    _, quant = vp.quantize(np.zeros((2, 2, 2), np.uint8))
    model = vp.color_model([(300.0, 0.85), (1000.0, (0.95, 0.95, 0.95))], quant)
    assert model.channels == 1 and model.count == 2
    assert model.per_code.shape == (256, 1)


def test_material_weights_reproduce_the_colour_ramp_and_sum_to_one():
    data = np.array([[[-1000, 0], [650, 2000]]], dtype=np.int16)
    _, quant = vp.quantize(data)
    points = [(300.0, (0.9, 0.75, 0.6)), (650.0, (0.2, 0.3, 0.4)), (1000.0, (1.0, 0.94, 0.84))]
    model = vp.color_model(points, quant)
    assert model.count == 3 and model.weights.shape == (256, 3)
    np.testing.assert_allclose(model.weights.sum(axis=1), 1.0, atol=1e-6)  # white specular
    mixed = model.weights[model.weight_index] @ model.materials          # per code
    values = quant.values()
    exact = np.stack([np.interp(values, [p[0] for p in points], [p[1][c] for p in points])
                      for c in range(3)], axis=-1)
    # 8-bit weight index over 2 segments: at most half a step of 2/255 of the largest change
    assert np.abs(mixed - exact).max() <= 0.5 * 2 / 255 * 0.8 + 1e-6
    np.testing.assert_allclose(model.per_code, exact, atol=1e-6)


def test_more_than_six_colours_is_refused():
    _, quant = vp.quantize(np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(ValueError, match="at most 6"):
        vp.color_model([(float(v), (v / 10, 0.0, 0.0)) for v in range(7)], quant)


def _read_pnm(path):
    raw = Path(path).read_bytes()
    magic, w, h, _, pixels = raw.split(maxsplit=4)
    channels = 3 if magic == b"P6" else 1
    return np.frombuffer(pixels, np.uint8).reshape(int(h), int(w), channels)


@pytest.fixture(scope="module")
def volpack():
    try:
        vp.ensure_volpack()
    except vp.VolPackUnavailable as e:
        pytest.skip(f"VolPack harness unavailable: {e}")
    return vp


def test_harness_renders_rgb_through_materials(volpack, tmp_path):
    """Left half of a cube is value 40 (mostly red), right half 215 (mostly blue): VP_RGB
    pixels on the left are redder than blue and on the right bluer than red."""
    n = 24
    data = np.zeros((n, n, n), np.uint8)
    data[4:-4, 4:-4, 4:n // 2] = 40
    data[4:-4, 4:-4, n // 2:-4] = 215
    colours = [(0.0, (1.0, 0.0, 0.0)), (255.0, (0.0, 0.0, 1.0))]
    out = tmp_path / "rgb.ppm"
    r = volpack.measure_volpack(data, (1.0, 1.0, 1.0), lambda v: (v > 0) * 1.0, colours,
                                azimuth=0.0, elevation=0.0, size=(64, 64), frames=1, out=out)
    assert r["image_format"] == "VP_RGB" and r["channels"] == 3 and r["materials"] == 2
    assert r["stored_voxels"] == int(np.count_nonzero(data))
    image = _read_pnm(out).astype(int)
    assert image.shape == (64, 64, 3)
    rows = slice(26, 38)
    left, right = image[rows, 20:28], image[rows, 36:44]
    assert left.sum() > 0 and right.sum() > 0
    assert np.all(left[..., 0] > left[..., 2]) and np.all(right[..., 2] > right[..., 0])


def test_harness_gray_stays_luminance(volpack, tmp_path):
    data = np.zeros((16, 16, 16), np.uint8)
    data[4:-4, 4:-4, 4:-4] = 200
    out = tmp_path / "gray.pgm"
    r = volpack.measure_volpack(data, (1.0, 1.0, 1.0), lambda v: (v > 0) * 1.0, [(0.0, 0.5)],
                                azimuth=10.0, elevation=5.0, size=(32, 32), frames=1, out=out)
    assert r["image_format"] == "VP_LUMINANCE" and r["materials"] == 1
    assert _read_pnm(out).shape == (32, 32, 1)


# --------------------------------------------------------------------------------------------
# callgrind


ANNOTATE = """\
--------------------------------------------------------------------------------
Ir
--------------------------------------------------------------------------------
200,000 (100.0%)  PROGRAM TOTALS

--------------------------------------------------------------------------------
Ir                       file:function
--------------------------------------------------------------------------------
150,000 (75.00%)  ???:vpRenderClassifiedVolume [/usr/lib/libvolpack.so.1]
 90,000 (45.00%)  ???:VPCompAR11B [/usr/lib/libvolpack.so.1]
 40,000 (20.00%)  ???:VPCompAR11B'2 [/usr/lib/libvolpack.so.1]
 30,000 (15.00%)  ???:_pocl_kernel_composite_workgroup [/k/a/composite.so]
 12,000 ( 6.00%)  ???:_pocl_kernel_composite_workgroup [/k/b/composite.so]
  9,000 ( 4.50%)  /src/vp_warp.c:VPWarpA110N [/usr/lib/libvolpack.so.1]
  3,000 ( 1.50%)  ???:_pocl_kernel_shade_table_workgroup [/k/c/shade.so]
"""


def test_parse_annotate_totals_prefixes_recursion_and_objects():
    total, funcs = instructions.parse_annotate(ANNOTATE)
    assert total == 200_000
    assert funcs["VPCompAR11B"] == 90_000                        # 'VPCompAR11B'2 not added
    assert funcs["VPWarpA110N"] == 9_000                         # file: prefix stripped
    assert funcs["_pocl_kernel_composite_workgroup"] == 42_000   # one .so per specialisation


def test_parse_annotate_refuses_other_text():
    with pytest.raises(ValueError, match="PROGRAM TOTALS"):
        instructions.parse_annotate("nothing here\n")


def test_groups_first_match_wins():
    _, funcs = instructions.parse_annotate(ANNOTATE)
    ours = instructions.group_counts(funcs, instructions.OURS_GROUPS)
    assert ours == {"compositing": 42_000, "warp": 0, "shade table": 3_000, "other kernels": 0}
    theirs = instructions.group_counts(funcs, instructions.VOLPACK_GROUPS)
    assert theirs == {"compositing": 90_000, "warp": 9_000, "shade table": 0}


def test_per_voxel_divides_by_the_composited_voxels():
    side = {"total_per_frame": 1000.0, "per_frame": {"compositing": 600.0}, "stored_voxels": 10}
    assert instructions.per_voxel(side) == {"total": 100.0, "compositing": 60.0}
    assert instructions.per_voxel({**side, "stored_voxels": None}) == {}


# --------------------------------------------------------------------------------------------
# scaling and frame_time helpers


def test_growth_exponent_recovers_a_power_law():
    n = np.array([64, 128, 256, 512])
    assert scaling.growth_exponent(n, 3e-4 * n ** 2.5) == pytest.approx(2.5)
    assert scaling.growth_exponent(n, 7.0 / n) == pytest.approx(-1.0)
    assert scaling.growth_exponent([64], [1.0]) is None


class _FakeTF:
    is_gray = False


class _FakeRenderer:
    transfer_function = _FakeTF()
    encoding_bytes = {"z": 1000, "x": 5}


def test_frame_bytes_counts_encoding_intermediate_twice_and_output():
    timings = {"axis": "z", "intermediate_size": (10, 20)}
    moved = scaling.frame_bytes(_FakeRenderer(), timings, (8, 4), "uint8")
    assert moved == {"encoding": 1000, "intermediate": 2 * 10 * 20 * 4 * 4, "output": 8 * 4 * 4,
                     "total": 1000 + 2 * 10 * 20 * 4 * 4 + 8 * 4 * 4}
    assert scaling.frame_bytes(_FakeRenderer(), timings, (8, 4), "float32")["output"] == 8 * 4 * 16


def test_bound_uses_the_bandwidth_of_the_cores():
    frame = {"bytes": {"total": 2e6}}
    bw = {"one_thread": 1e9, "all_cpus": 2e9}
    assert scaling.bound_ms(frame, bw, 1) == pytest.approx(2.0)
    assert scaling.bound_ms(frame, bw, 2) == pytest.approx(1.0)


@pytest.mark.parametrize("layout, gray, rgb", [("volpack", (24, 32), (24, 32, 3)),
                                               ("RGBA", (24, 32, 4), (24, 32, 4))])
def test_frame_time_renders_in_the_layout_asked_for(demo, monkeypatch, layout, gray, rgb):
    """--layout volpack: VolPack's bytes a pixel (L for gray, RGB for colour); RGBA: four."""
    from shearwarp_cl import Camera, preset

    monkeypatch.setattr(frame_time, "layout", layout)
    for name, shape in (("ct-bone", gray), ("ct-bone-color", rgb)):
        renderer = frame_time.make_renderer(demo, preset(name))
        out = frame_time.output_array((32, 24), "uint8", renderer)
        assert out.shape == shape and out.dtype == np.uint8
        assert frame_time.render_into(renderer, Camera.orbit(30, 20), (32, 24), out, "uint8") is out
        assert out.max() > 0


def test_volpack_ratios_pair_each_repeat_and_compare_the_fastest():
    # the third repeat ran in one of the VM's slow spells, on both sides
    r = frame_time.volpack_ratios([2.2, 2.0, 4.4], [4.0, 5.0, 8.0])
    assert r["ratio_to_volpack"] == pytest.approx(2.2 / 5.0)
    assert r["paired_ratio_to_volpack"] == pytest.approx(0.55)  # of 0.55, 0.4, 0.55
    assert r["best_ratio_to_volpack"] == pytest.approx(2.0 / 4.0)
    with pytest.raises(ValueError, match="each repeat runs one of each"):
        frame_time.volpack_ratios([2.0], [4.0, 4.0])


def test_axes_runs():
    assert frame_time._axes_runs("zzzxxz") == "z3 x2 z1"
    assert frame_time._axes_runs("") == ""


def test_run_record_names_commit_and_date():
    rec = benchlib.run_record(["bench/x.py", "--quick"])
    assert rec["command"] == "x.py --quick"
    assert rec["date_utc"][:2] == "20" and "T" in rec["date_utc"]
    assert "git_commit" in rec


def test_md_table():
    assert benchlib.md_table(["a", "b"], [[1, 2]]) == "| a | b |\n|---|---|\n| 1 | 2 |\n"


def test_gpu_check_picks_the_first_gpu_or_the_named_device():
    import gpu_check

    devices = [("Portable Computing Language", "pthread-AMD EPYC", False),
               ("NVIDIA CUDA", "NVIDIA H100 80GB HBM3", True)]
    assert gpu_check.pick_device(None, devices) == "NVIDIA H100 80GB HBM3"
    assert gpu_check.pick_device("pthread", devices) == "pthread"
    assert gpu_check.pick_device(None, devices[:1]) is None


def test_gpu_check_runs_on_the_cpu_device(tmp_path, monkeypatch):
    """The prepared GPU check, on PoCL's CPU device at its smallest: every golden case passes
    and the speed rows and both results files are written."""
    import json

    import gpu_check

    monkeypatch.setattr(gpu_check, "CHECK_VIEWS", gpu_check.CHECK_VIEWS[:1])
    monkeypatch.setattr(gpu_check, "CHECK_SIDE", 32)
    assert gpu_check.main(["--device", "pthread", "--quick", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "gpu_check.json").read_text())
    assert len(results["golden"]) == 4 and all(r["passed"] for r in results["golden"])
    assert {r["precision"] for r in results["golden"]} == {"unorm8", "palette8"}
    assert len(results["speed"]) == 2 and all(r["frame_ms"] > 0 for r in results["speed"])
    assert "| rgb | palette8 |" in (tmp_path / "gpu_check.md").read_text()
    # a frame beyond the golden's tolerance fails the run
    monkeypatch.setattr(gpu_check, "TOLERANCE", 0.0)
    assert gpu_check.main(["--device", "pthread", "--quick", "--out", str(tmp_path)]) == 1


# --------------------------------------------------------------------------------------------
# ab_commits: the working tree against another commit, in one process

import ab_commits  # noqa: E402


def _is_git_checkout() -> bool:
    import subprocess

    done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=benchlib.REPO, capture_output=True)
    return done.returncode == 0


@pytest.mark.skipif(not _is_git_checkout(), reason="needs the project's git checkout")
def test_ab_commits_imports_a_commit_beside_the_working_tree(tmp_path):
    """The base commit's package imports under its own name and reads its own kernels."""
    import subprocess

    import shearwarp_cl

    worktree = tmp_path / "base"
    commit = ab_commits.checkout("HEAD", worktree)
    try:
        assert len(commit) == 40 and (worktree / "kernels" / "composite_parallel.cl").exists()
        base = ab_commits.import_base(worktree, tmp_path / "packages")
        device = sys.modules[f"{ab_commits.BASE_PACKAGE}.device"]
        assert base.Renderer is not shearwarp_cl.Renderer
        assert base.__file__.startswith(str(tmp_path / "packages"))
        assert device.kernel_directory() == str(worktree / "kernels")
        marked = (worktree / "kernels" / "warp.cl")  # the base's own text, not the tree's
        marked.write_text(marked.read_text() + "/* the base's */\n")
        assert device.kernel_source("warp.cl").endswith("/* the base's */\n")
    finally:
        for name in [m for m in sys.modules if m.split(".")[0] == ab_commits.BASE_PACKAGE]:
            del sys.modules[name]
        sys.path.remove(str(tmp_path / "packages"))
        subprocess.run(["git", "worktree", "remove", "--force", str(worktree)],
                       cwd=benchlib.REPO, capture_output=True)


def test_ab_commits_refuses_what_is_not_a_commit(tmp_path):
    with pytest.raises(SystemExit, match="is not a commit"):
        ab_commits.checkout("no-such-revision-anywhere", tmp_path / "base")


def test_ab_commits_interleaves_both_sides_and_summarises(demo):
    """Every frame renders once a side (the order flipping), the first frames compared; the
    summary's B - A and B / A are of the medians."""
    import shearwarp_cl

    sides = {name: (shearwarp_cl, *ab_commits.make(shearwarp_cl, demo, "ct-bone", (32, 24),
                                                   "uint8")) for name in ("A", "B")}
    timings, difference = ab_commits.interleave(sides, (30.0, 20.0), (32, 24), 3, "uint8")
    assert difference == 0.0  # one package on both sides: the same images
    assert all(len(timings[n][k]) == 3 for n in "AB" for k in ab_commits.KEYS)
    timings["A"]["frame_ms"] = [1.0, 2.0, 3.0]
    timings["B"]["frame_ms"] = [3.0, 3.0, 3.0]
    result = ab_commits.summary(timings)
    assert result["B-A"]["frame_ms"] == pytest.approx(1.0)
    assert result["B/A"]["frame_ms"] == pytest.approx(1.5)
    assert result["A"]["frame_ms"]["median"] == 2.0
