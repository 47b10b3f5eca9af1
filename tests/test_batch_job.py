"""Job files: parsing, defaults, relative paths, and every error reported before rendering."""

import shutil
from pathlib import Path

import pytest

from shearwarp_cl.batch import JobError, load_job, parse_job
from shearwarp_cl.cli import main

from batch_util import orbit_render, tiny_volume, write_job

REPO = Path(__file__).resolve().parents[1]


def test_defaults_merge_and_paths_are_relative_to_the_job_file(tmp_path):
    tiny_volume(tmp_path)
    b = orbit_render(name="b")
    del b["size"]
    job = load_job(write_job(tmp_path / "job.toml", [orbit_render(size=[30, 10]), b],
                             defaults={"size": [16, 16], "max_ray_opacity": 0.9}))
    a, b = job.renders
    assert a.size == (30, 10) and b.size == (16, 16)
    assert a.knobs["max_ray_opacity"] == b.knobs["max_ray_opacity"] == 0.9
    assert a.volume == tmp_path / "tiny.npy"
    assert a.frame_path(3) == tmp_path / "out" / "spin_003.png"
    assert a.shading is None and a.bit_depth == 8


def test_every_error_is_listed_with_its_render_and_key(tmp_path):
    tiny_volume(tmp_path)
    renders = [
        orbit_render(name="one", size=[0, 10], colour=1, preset="no-such-preset"),
        orbit_render(name="two", view={"azimuth": 3, "fov": 30}, volume="gone.nrrd",
                     dtype="float32"),
        orbit_render(name="one", pattern="out/same.png",
                     orbit={"frames": 3, "zoom": -1, "elevation": "high"}),
    ]
    with pytest.raises(JobError) as info:
        load_job(write_job(tmp_path / "job.toml", renders))
    errors = info.value.errors
    expected = [
        ("render 'one': size:", ""), ("render 'one': colour: unknown key", ""),
        ("render 'one': preset:", "no-such-preset"),
        ("render 'two': volume:", "does not exist"),
        ("render 'two': view: needs exactly one camera path", "view, orbit"),
        ("render 'two': dtype: float32 cannot be stored in .png", ""),
        ("render 'one': name: used by another render", ""),
        ("render 'one': orbit: zoom:", "positive"),
        ("render 'one': orbit: elevation:", "finite number"),
    ]
    for prefix, detail in expected:
        assert any(e.startswith(prefix) and detail in e for e in errors), (prefix, errors)
    # no {frame} in a multi-frame pattern is its own error, found once the path is valid
    with pytest.raises(JobError, match=r"has no \{frame\}"):
        parse_job({"render": [orbit_render(pattern="out/x.png")]}, base=tmp_path)


def test_fov_takes_a_perspective_camera(tmp_path):
    tiny_volume(tmp_path)
    parse_job({"render": [orbit_render(orbit={"frames": 2, "fov": 30})]}, base=tmp_path)
    with pytest.raises(JobError, match=r"fov: 180 must be a field of view in degrees"):
        parse_job({"render": [orbit_render(orbit={"frames": 2, "fov": 180})]}, base=tmp_path)


def test_perspective_knobs_reach_the_renderer(tmp_path):
    from shearwarp_cl.batch.worker import make_renderer
    from shearwarp_cl.volume import demo_volume

    tiny_volume(tmp_path)
    job = parse_job({"render": [orbit_render(orbit={"frames": 2, "fov": 30},
                                             perspective_filter="tent",
                                             perspective_unit_depth=0.5)]}, base=tmp_path)
    knobs = job.renders[0].knobs
    assert knobs["perspective_filter"] == "tent" and knobs["perspective_unit_depth"] == 0.5
    renderer = make_renderer(demo_volume(16), job.renders[0].transfer, None, knobs)
    assert (renderer.perspective_filter, renderer.perspective_unit_depth) == ("tent", 0.5)


@pytest.mark.parametrize("extra, message", [
    ({"perspective_filter": "box"}, "render 'spin': perspective_filter: perspective_filter='box'"),
    ({"perspective_unit_depth": 1.5}, "render 'spin': perspective_unit_depth: "
                                      "perspective_unit_depth=1.5 must be a number in [0, 1]"),
    ({"perspective_unit_depth": True}, "render 'spin': perspective_unit_depth:"),
    ({"perspective_filter": "auto", "method": "raycast"},
     "render 'spin': perspective_filter: shear-warp knobs"),
])
def test_bad_perspective_knobs_are_job_errors(tmp_path, extra, message):
    tiny_volume(tmp_path)
    with pytest.raises(JobError) as info:
        parse_job({"render": [orbit_render(**extra)]}, base=tmp_path)
    assert any(e.startswith(message) for e in info.value.errors), info.value.errors


def test_frames_of_two_renders_may_not_collide(tmp_path):
    tiny_volume(tmp_path)
    renders = [orbit_render(name="a", pattern="out/f_{frame}.png"),
               orbit_render(name="b", pattern="out/f_{frame}.png")]
    with pytest.raises(JobError, match="render 'a' writes too"):
        parse_job({"render": renders}, base=tmp_path)


def test_check_validates_without_rendering(tmp_path, capsys):
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render()])
    assert main(["batch", "--check", str(job)]) == 0
    out = capsys.readouterr().out
    assert "4 frame(s): 4 to render" in out and "ok" in out
    assert not (tmp_path / "out").exists()
    bad = write_job(tmp_path / "bad.toml", [orbit_render(size=[1, 2, 3], method="magic")])
    assert main(["batch", "--check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "2 error(s)" in err and "size:" in err and "method:" in err
    assert "Traceback" not in err


def test_not_toml_and_missing_job(tmp_path, capsys):
    (tmp_path / "broken.toml").write_text("[[render]\nname = ")
    assert main(["batch", str(tmp_path / "broken.toml")]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "none.toml")]) == 2
    assert "job file not found" in capsys.readouterr().err


def test_example_job_checks_against_the_real_data():
    from conftest import data_file

    data_file("ct_head.nrrd")
    job = load_job(REPO / "examples" / "ct_head_orbit.toml")
    (render,) = job.renders
    assert render.path["frames"] == 36 and render.movie is not None
    assert render.volume.name == "ct_head.nrrd"


def test_example_job_without_the_data_folder_says_so(tmp_path):
    copy = tmp_path / "examples" / "ct_head_orbit.toml"
    copy.parent.mkdir()
    shutil.copy(REPO / "examples" / "ct_head_orbit.toml", copy)
    with pytest.raises(JobError, match=r"volume: .*ct_head.nrrd does not exist"):
        load_job(copy)


def test_an_unreadable_volume_is_a_job_error_before_anything_renders(tmp_path):
    tiny_volume(tmp_path)
    (tmp_path / "broken.npy").write_bytes(b"not a volume")
    renders = [orbit_render(name="good"), orbit_render(name="bad", volume="broken.npy")]
    from shearwarp_cl.batch import run
    with pytest.raises(JobError, match=r"render 'bad': volume: .*broken.npy"):
        run(write_job(tmp_path / "job.toml", renders), progress=False)
    assert not (tmp_path / "out").exists()
