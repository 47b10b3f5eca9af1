"""The manifest and resume: skip what is current, re-render what changed, survive bad lines
and failed writes."""

import json
import shutil

import pytest

from shearwarp_cl.batch import run
from shearwarp_cl.batch import worker as worker_module
from shearwarp_cl.batch.manifest import Manifest, file_sha256
from shearwarp_cl.errors import InputError

from batch_util import frame_files, orbit_render, temporaries, tiny_volume, write_job


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_manifest_records_every_frame(tmp_path):
    tiny_volume(tmp_path)
    run(write_job(tmp_path / "job.toml", [orbit_render()]), progress=False)
    records = _lines(tmp_path / "out" / "spin.manifest.jsonl")
    assert [r["frame"] for r in records] == [0, 1, 2, 3]
    for r in records:
        f = tmp_path / "out" / r["path"]
        assert r["sha256"] == file_sha256(f) and r["bytes"] == f.stat().st_size
        assert r["kind"] == "frame" and r["device"] and len(r["settings"]) == 64
        assert {"render_ms", "write_ms", "composite_ms"} <= set(r["timings"])


def test_rerun_skips_current_frames_and_redoes_damaged_ones(tmp_path):
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render()])
    assert run(job, progress=False)["rendered"] == 4
    again = run(job, progress=False)
    assert again["rendered"] == 0 and again["skipped"] == 4
    damaged = tmp_path / "out" / "spin_001.png"
    data = bytearray(damaged.read_bytes())
    data[-20] ^= 0xFF                   # same size, other bytes
    damaged.write_bytes(bytes(data))
    (tmp_path / "out" / "spin_002.png").unlink()
    third = run(job, progress=False)
    assert third["rendered"] == 2 and third["skipped"] == 2
    assert run(job, progress=False, force=True)["rendered"] == 4
    # one line per frame after compaction, however often it ran
    run(job, progress=False)
    assert len(_lines(tmp_path / "out" / "spin.manifest.jsonl")) == 4


def test_a_changed_setting_rerenders_only_the_frames_it_affects(tmp_path):
    tiny_volume(tmp_path)
    keys = [{"frame": 0, "azimuth": 0}, {"frame": 4, "azimuth": 40}, {"frame": 8, "azimuth": 40}]
    render = orbit_render(keyframes=keys)
    del render["orbit"]
    job = tmp_path / "job.toml"
    assert run(write_job(job, [render]), progress=False)["rendered"] == 9
    keys[2]["azimuth"] = 80          # moves frames 5..8 only
    assert run(write_job(job, [render]), progress=False)["rendered"] == 4
    render["movie"] = "out/spin.mp4"  # an output made from frames: no frame re-renders
    summary = run(write_job(job, [render]), progress=False)
    assert summary["rendered"] == 0 and (tmp_path / "out" / "spin.mp4").is_file()
    render["max_ray_opacity"] = 0.9  # a knob of every frame
    assert run(write_job(job, [render]), progress=False)["rendered"] == 9


def test_torn_and_foreign_lines_are_dropped(tmp_path):
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render()])
    run(job, progress=False)
    manifest = tmp_path / "out" / "spin.manifest.jsonl"
    text = manifest.read_text()
    manifest.write_text("garbage\n" + text + text.splitlines()[0][:40])
    assert Manifest(manifest).dropped == 2
    assert run(job, progress=False)["rendered"] == 0
    assert len(_lines(manifest)) == 4


def test_a_failed_write_stops_the_job_with_a_consistent_manifest(tmp_path, monkeypatch):
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render(frames=6)])
    save = worker_module.save_image
    count = [0]

    def failing_save(path, image, **kwargs):
        count[0] += 1
        if count[0] == 3:
            # what io.save_image raises for ENOSPC, after removing its temporary
            raise InputError(f"{path}: write failed (No space left on device); the previous "
                             "file, if any, is unchanged")
        return save(path, image, **kwargs)

    monkeypatch.setattr(worker_module, "save_image", failing_save)
    with pytest.raises(InputError, match=r"No space left on device(.|\n)*2 frame\(s\) finished"):
        run(job, progress=False)
    manifest = tmp_path / "out" / "spin.manifest.jsonl"
    records = _lines(manifest)
    assert [r["frame"] for r in records] == [0, 1]
    assert frame_files(tmp_path / "out") == ["spin_000.png", "spin_001.png"]
    assert temporaries(tmp_path) == []
    monkeypatch.setattr(worker_module, "save_image", save)
    resumed = run(job, progress=False)
    assert resumed["rendered"] == 4 and resumed["skipped"] == 2


def test_a_vanished_output_folder_is_a_clear_error(tmp_path, monkeypatch):
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render(pattern="out/f/{name}_{frame}.png")])
    save = worker_module.save_image
    calls = []

    def remove_before_second(path, image, **kwargs):
        calls.append(path)
        if len(calls) == 2:
            shutil.rmtree(tmp_path / "out" / "f")
        return save(path, image, **kwargs)

    monkeypatch.setattr(worker_module, "save_image", remove_before_second)
    with pytest.raises(InputError, match=r"directory .*f does not exist(.|\n)*the batch stopped"):
        run(job, progress=False)
    assert temporaries(tmp_path) == []


def test_the_next_run_removes_what_a_killed_writer_left(tmp_path):
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render()])
    run(job, progress=False)
    left = [tmp_path / "out" / ".spin_002.png.tmp-k9x1.png",
            tmp_path / "out" / ".spin.manifest.jsonl.tmp-k9x2.jsonl"]
    for p in left:
        p.write_bytes(b"half a file")
    keep = tmp_path / "out" / ".other.png.tmp-1.png"      # not this job's: left alone
    keep.write_bytes(b"x")
    from shearwarp_cl.cli import main
    assert main(["batch", "--check", str(job)]) == 0          # --check changes no file
    assert len(temporaries(tmp_path)) == 3
    assert run(job, progress=False)["rendered"] == 0
    assert temporaries(tmp_path) == [keep.name]
