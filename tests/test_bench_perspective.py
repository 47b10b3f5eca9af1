"""The trade study's perspective rows (bench/perspective_study.py): what each row compares, the
bar, the markdown and the --perspective-only run."""

from __future__ import annotations

import copy
import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

import perspective_study  # noqa: E402
import trade_study  # noqa: E402
from shearwarp_cl import Camera, Shading, demo_volume, preset  # noqa: E402
from shearwarp_cl.metrics import image_error  # noqa: E402
from shearwarp_cl.raycast import RayCaster  # noqa: E402

VIEWS = [(30.0, 20.0)]
SIZE = 24


@pytest.fixture(scope="module")
def case():
    volume, tf = demo_volume(24), preset("ct-bone")
    rows = perspective_study.run(volume, tf, VIEWS, SIZE, frames=1, min_time=0.0,
                                 study=trade_study, detail=False, choices=False)
    return volume, tf, rows


def test_rows_compare_each_fov_with_its_own_perspective_ray_cast(case):
    volume, tf, result = case
    rows = result["rows"]
    assert [r["fov"] for r in rows] == perspective_study.FOVS
    parallel = rows[0]
    assert parallel["fov"] == 0.0 and parallel["delta_psnr_db"] == 0.0
    for r in rows:
        assert r["delta_psnr_db"] == pytest.approx(r["error"]["psnr"] - parallel["error"]["psnr"])
        assert r["passes"] == (r["delta_psnr_db"] >= -perspective_study.BAR_DB)
        if r["fov"] > 0:
            assert r["frame_ms"]["n"] >= 1 and r["delta_time_ratio"] > 0
    # fov 60 recomputed here: the baseline shear-warp against the ray cast of the same
    # perspective camera (not the parallel one)
    renderer = trade_study._make_renderer(volume, tf, trade_study.BASELINE)
    camera = Camera.orbit(*VIEWS[0], fov=60.0)
    image = renderer.render(camera, (SIZE, SIZE))
    caster = RayCaster(renderer.runtime, volume, tf, Shading(), 0.0, 1.0,
                       step=trade_study.REFERENCE_STEP, early_termination=False)
    reference = caster.render(camera, (SIZE, SIZE))
    assert rows[-1]["error"]["psnr"] == pytest.approx(image_error(image, reference)["psnr"], abs=1e-6)
    parallel_reference = caster.render(Camera.orbit(*VIEWS[0]), (SIZE, SIZE))
    assert image_error(image, parallel_reference)["psnr"] < rows[-1]["error"]["psnr"] - 3


def test_markdown_marks_rows_below_the_bar(case):
    _, _, result = case
    results = {"cases": [{"name": "demo", "perspective": copy.deepcopy(result)}]}
    rows = results["cases"][0]["perspective"]["rows"]
    for row in rows:
        row["delta_psnr_db"], row["passes"] = -0.5, True
    rows[2]["delta_psnr_db"], rows[2]["passes"] = -1.5, False
    text = "\n".join(perspective_study.markdown(results["cases"], trade_study))
    lines = [line for line in text.splitlines() if line.startswith("| demo |")]
    assert len(lines) == len(perspective_study.FOVS)
    assert lines[2].endswith("| FAILS |") and "| -1.50 |" in lines[2]
    assert all(line.endswith("| ok |") for i, line in enumerate(lines) if i != 2)


def test_perspective_only_run_writes_its_own_files(tmp_path, capsys, monkeypatch):
    data = trade_study.DATA
    if not any((data / c[1]).exists() for c in trade_study.CASES):
        pytest.skip(f"no trade-study volume in {data}")
    plotted = []
    if importlib.util.find_spec("matplotlib") is None:  # the plot needs the bench extra
        monkeypatch.setattr(trade_study, "plot", lambda results, path: plotted.append(path.name))
    code = trade_study.main(["--quick", "--perspective-only", "--size", "16", "--frames", "1",
                             "--min-time", "0", "--out", str(tmp_path)])
    assert code == 0
    names = sorted([p.name for p in tmp_path.iterdir()] + plotted)
    assert names == ["trade_study_perspective.json", "trade_study_perspective.md",
                     "trade_study_perspective.png"]
    results = json.loads((tmp_path / "trade_study_perspective.json").read_text())
    (case,) = results["cases"]
    assert case["configs"] == [] and case["perspective"]["detail_rows"]
    assert "## Perspective (issue 7)" in (tmp_path / "trade_study_perspective.md").read_text()
    assert results["run"]["git_commit"] and results["run"]["date_utc"]


def test_choice_rows_vary_one_perspective_knob_against_the_baseline():
    """Each knob of CHOICES at each of CHOICE_FOVS: its default row is the baseline's, the others
    are the renderer with that knob alone changed (recomputed here for one), each with its Δ
    against the baseline and against parallel, and the markdown table lists them all."""
    volume, tf = demo_volume(24), preset("ct-bone")
    result = perspective_study.run(volume, tf, VIEWS, SIZE, frames=1, min_time=0.0,
                                   study=trade_study, detail=False, choices=True)
    rows = result["choice_rows"]
    expected = [(fov, knob, value) for fov in perspective_study.CHOICE_FOVS
                for knob, values in perspective_study.CHOICES for value in values]
    assert [(r["fov"], r["knob"], r["value"]) for r in rows] == expected
    parallel = result["rows"][0]["error"]["psnr"]
    by_fov = {fov: next(r for r in result["rows"] if r["fov"] == fov) for fov in perspective_study.CHOICE_FOVS}
    for r in rows:
        base = by_fov[r["fov"]]["error"]["psnr"]
        if r["default"]:
            assert r["error"]["psnr"] == pytest.approx(base, abs=1e-9) and r["delta_time_ratio"] == 1.0
        assert r["delta_psnr_db"] == pytest.approx(r["error"]["psnr"] - base, abs=1e-9)
        assert r["delta_vs_parallel_db"] == pytest.approx(r["error"]["psnr"] - parallel)
        assert r["passes"] == (r["delta_vs_parallel_db"] >= -perspective_study.BAR_DB)
        assert r["frame_ms"]["n"] >= 1
    # one non-default row recomputed: the nearest slice at scale 1, fov 60
    (row,) = [r for r in rows if r["fov"] == 60.0 and r["knob"] == "perspective_unit_depth"
              and r["value"] == 0.0]
    renderer = trade_study._make_renderer(volume, tf, dict(trade_study.BASELINE,
                                                           perspective_unit_depth=0.0))
    camera = Camera.orbit(*VIEWS[0], fov=60.0)
    caster = RayCaster(renderer.runtime, volume, tf, Shading(), 0.0, 1.0,
                       step=trade_study.REFERENCE_STEP, early_termination=False)
    psnr = image_error(renderer.render(camera, (SIZE, SIZE)), caster.render(camera, (SIZE, SIZE)))["psnr"]
    assert row["error"]["psnr"] == pytest.approx(psnr, abs=1e-6)
    assert abs(row["delta_psnr_db"]) > 1e-3  # the knob changed the frame
    text = "\n".join(perspective_study.markdown([{"name": "demo", "perspective": result}], trade_study))
    lines = [line for line in text.splitlines() if line.startswith("| demo | ") and "| perspective_" in line]
    assert len(lines) == len(expected)
    assert sum("(default)" in line for line in lines) == 2 * len(perspective_study.CHOICE_FOVS)
