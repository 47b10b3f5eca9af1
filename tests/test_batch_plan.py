"""The planner: groups, what is built (and what never is), volumes loaded once, the plan text."""

import pytest

import shearwarp_cl.render as render_module
from shearwarp_cl.batch import describe, load_job, make_plan, run
from shearwarp_cl.batch import worker as worker_module

from batch_util import orbit_render, tiny_volume, write_job


@pytest.fixture
def spies(monkeypatch):
    """Count encodings built (by axis), classifications that model normals (the normal codes
    are computed with the encodings from there on) and volume loads."""
    calls = {"encode": [], "normals": 0, "loads": 0}
    encode, classify, load = (render_module.encode_axis, render_module.classify_volume,
                              worker_module.load_volume)

    def spy_encode(classified, axis, *args, **kwargs):
        calls["encode"].append(axis)
        return encode(classified, axis, *args, **kwargs)

    def spy_classify(volume, transfer_function, shading, *args, **kwargs):
        calls["normals"] += shading is not None
        return classify(volume, transfer_function, shading, *args, **kwargs)

    def spy_load(*args, **kwargs):
        calls["loads"] += 1
        return load(*args, **kwargs)

    monkeypatch.setattr(render_module, "encode_axis", spy_encode)
    monkeypatch.setattr(render_module, "classify_volume", spy_classify)
    monkeypatch.setattr(worker_module, "load_volume", spy_load)
    return calls


def test_unneeded_structures_are_never_built(tmp_path, spies):
    tiny_volume(tmp_path)
    # Views near azimuth 0, elevation 0 all look along z: one encoding, and unshaded: no normals.
    render = orbit_render(orbit={"frames": 3, "azimuth": [-10, 10]}, shading=False)
    job = load_job(write_job(tmp_path / "job.toml", [render]))
    plan = make_plan(job)
    assert [g.spec.axes for g in plan.renders[0].groups] == [(2,)]
    assert "encode axis z" in describe(plan) and "no normals" in describe(plan)
    summary = run(job, progress=False)
    assert summary["rendered"] == 3
    assert spies["encode"] == [2] and spies["normals"] == 0
    (built,) = summary["renders"]["spin"]["built"].values()
    assert built == {"encodings": ["z"], "classified": True, "normals": False}


def test_a_shaded_orbit_builds_normals_once_and_only_the_axes_it_visits(tmp_path, spies):
    tiny_volume(tmp_path)
    render = orbit_render(orbit={"frames": 8, "azimuth": [0, 360]}, shading=True)
    job = load_job(write_job(tmp_path / "job.toml", [render]))
    plan = make_plan(job)
    assert plan.renders[0].groups[0].spec.axes == (0, 2)
    run(job, progress=False)
    assert sorted(spies["encode"]) == [0, 2] and spies["normals"] == 1


def test_each_volume_is_loaded_once_and_frames_group_by_transfer_function(tmp_path, spies):
    tiny_volume(tmp_path)
    for i in range(3):
        tiny_volume(tmp_path, size=16 + i, name=f"v{i}.npy")
    renders = [orbit_render(name="bone", frames=2),
               orbit_render(name="skin", frames=2, preset="ct-skin")]
    renders += [orbit_render(name=f"v{i}", frames=1, volume=f"v{i}.npy") for i in range(3)]
    summary = run(write_job(tmp_path / "job.toml", renders), progress=False)
    assert summary["rendered"] == 7
    assert spies["loads"] == 4


def test_transfer_keyframes_classify_per_distinct_function_and_say_so(tmp_path):
    tiny_volume(tmp_path)
    render = orbit_render(frames=6, transfer_keyframes=[
        {"frame": 0, "preset": "ct-skin"}, {"frame": 2, "preset": "ct-skin"},
        {"frame": 4, "preset": "ct-bone"}])
    del render["preset"]
    plan = make_plan(load_job(write_job(tmp_path / "job.toml", [render])))
    groups = plan.renders[0].groups
    # frames 0-2 hold ct-skin, 3 is a blend, 4-5 hold ct-bone
    assert [[t.frame for t in g.frames] for g in groups] == [[0, 1, 2], [3], [4, 5]]
    text = describe(plan)
    assert "3 distinct functions" in text and "octree renderer" in text


def test_plan_text_has_counts_and_memory(tmp_path):
    tiny_volume(tmp_path)
    plan = make_plan(load_job(write_job(tmp_path / "job.toml", [orbit_render(frames=5)])))
    text = describe(plan, workers=2)
    assert "5 frame(s): 5 to render, 0 up to date" in text
    assert "est." in text and "per process x 2 process(es)" in text
    assert plan.renders[0].groups[0].estimate_bytes > plan.renders[0].volume.nbytes
