"""Running jobs: interruption by real signals, local workers, Dask, movie and contact sheet,
the CLI summary."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shearwarp_cl.batch import make_plan, load_job, run
from shearwarp_cl.batch import worker as worker_module
from shearwarp_cl.batch.manifest import file_sha256
from shearwarp_cl.cli import main
from shearwarp_cl.io import read_image

import batch_util
from batch_util import frame_files, orbit_render, temporaries, tiny_volume, write_job

REPO = Path(__file__).resolve().parents[1]


def _records(manifest: Path):
    if not manifest.exists():
        return []
    out = []
    for line in manifest.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


def _checksums(folder: Path):
    return {p.name: file_sha256(p) for p in sorted(Path(folder).glob("*.png"))}


def _signal_batch(job: Path, signum: int, ready, what: str, *options):
    """Run ``shearwarp-cl batch JOB`` in a subprocess, send it ``signum`` once ``ready()`` holds
    (within 120 s), and return ``(returncode, stderr)``; the process never outlives the test."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "shearwarp_cl.cli", "batch", str(job),
                             "--quiet", *options], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not ready():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"{what} in 120 s"
            time.sleep(0.01)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def test_an_interrupt_before_a_write_can_clean_up_leaves_no_temporary(tmp_path, monkeypatch):
    """The signal's exception can come just after a frame's temporary file is made and before
    the writer's own handler is in place (another thread took the signal); the run still
    leaves no temporary behind, and the frames before it stay recorded."""
    from shearwarp_cl.batch import BatchInterrupted

    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render(frames=6, size=[24, 24])])
    real_save = worker_module.save_image
    written = []

    def save_image(path, image, **kw):
        if len(written) == 3:
            Path(path).with_name(f".{Path(path).name}.tmp-abc123.png").write_bytes(b"")
            raise BatchInterrupted(signal.SIGTERM)
        real_save(path, image, **kw)
        written.append(path)

    monkeypatch.setattr(worker_module, "save_image", save_image)
    with pytest.raises(BatchInterrupted):
        run(job, progress=False, chunk_size=1)
    assert temporaries(tmp_path) == []
    assert len(_records(tmp_path / "out" / "spin.manifest.jsonl")) == 3


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGKILL],
                         ids=["SIGINT", "SIGTERM", "SIGHUP", "SIGKILL"])
def test_a_killed_run_loses_no_finished_frame_and_leaves_no_temporary(tmp_path, signum):
    tiny_volume(tmp_path)
    frames = 150
    job = write_job(tmp_path / "job.toml", [orbit_render(frames=frames, size=[48, 48],
                                                         shading=True)])
    manifest = tmp_path / "out" / "spin.manifest.jsonl"
    returncode, err = _signal_batch(job, signum, lambda: len(_records(manifest)) >= 5,
                                    "no frames recorded")
    if signum == signal.SIGKILL:
        assert returncode == -signal.SIGKILL
    else:
        assert returncode == 128 + signum, err
        assert "interrupted" in err and "resume" in err and "Traceback" not in err
        assert temporaries(tmp_path) == []
    records = _records(manifest)
    assert 5 <= len(records) < frames
    for r in records:       # every recorded frame is whole
        assert file_sha256(tmp_path / "out" / r["path"]) == r["sha256"]
    plan = make_plan(load_job(job))
    assert temporaries(tmp_path) == []      # the next run removes what kill -9 left
    assert plan.todo == frames - len({r["path"] for r in records})
    if signum == signal.SIGTERM:
        summary = run(job, progress=False)
        assert summary["skipped"] == len(records)
        assert len(frame_files(tmp_path / "out")) == frames


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_stopping_a_run_with_local_workers_ends_them(tmp_path, signum):
    tiny_volume(tmp_path)
    frames = 150
    job = write_job(tmp_path / "job.toml", [orbit_render(frames=frames, size=[48, 48])])
    manifest = tmp_path / "out" / "spin.manifest.jsonl"
    returncode, err = _signal_batch(job, signum,
                                    lambda: len({r["worker"] for r in _records(manifest)}) >= 2,
                                    "two workers did not record frames",
                                    "--workers", "2", "--chunk", "1")
    if signum == signal.SIGTERM:
        assert returncode == 128 + signum, err
        assert temporaries(tmp_path) == [] and "Traceback" not in err
    records = _records(manifest)
    pids = {int(r["worker"].rsplit(":", 1)[1]) for r in records}
    deadline = time.monotonic() + 10      # an orphaned worker notices within a second
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids)
    for r in records:
        assert file_sha256(tmp_path / "out" / r["path"]) == r["sha256"]
    make_plan(load_job(job))
    assert temporaries(tmp_path) == []


def _two_jobs(tmp_path, **extra):
    """The same render in two folders, sharing the volume file."""
    tiny_volume(tmp_path)
    jobs = []
    for folder in ("serial", "parallel"):
        render = orbit_render(frames=6, size=[32, 28], shading=True,
                              pattern=f"{folder}/{{name}}_{{frame:03d}}.png", **extra)
        jobs.append(write_job(tmp_path / f"{folder}.toml", [render]))
    return jobs


def test_local_workers_write_the_same_images(tmp_path):
    serial, parallel = _two_jobs(tmp_path)
    run(serial, progress=False)
    summary = run(parallel, workers=2, chunk_size=2, progress=False)
    assert summary["rendered"] == 6 and summary["executor"] == "local"
    assert len(summary["renders"]["spin"]["built"]) == 2      # two worker processes
    assert _checksums(tmp_path / "serial") == _checksums(tmp_path / "parallel")


def test_dask_cluster_of_two_workers_writes_the_same_images(tmp_path):
    distributed = pytest.importorskip("distributed")
    serial, parallel = _two_jobs(tmp_path)
    run(serial, progress=False)
    worker_module._RENDERERS.clear()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        summary = run(parallel, client=client, chunk_size=2, progress=False)
        assert summary["executor"] == "dask" and summary["rendered"] == 6
        assert _checksums(tmp_path / "serial") == _checksums(tmp_path / "parallel")
        # --gather: the images come back and this process writes them
        for p in (tmp_path / "parallel").glob("*.png"):
            p.unlink()
        summary = run(parallel, scheduler=cluster.scheduler_address, gather=True,
                      progress=False)
        assert summary["rendered"] == 6
    assert _checksums(tmp_path / "serial") == _checksums(tmp_path / "parallel")


def test_unreachable_scheduler_is_a_clear_error(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    from shearwarp_cl.batch import runner
    monkeypatch.setattr(runner, "CONNECT_TIMEOUT", "1s")
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render(frames=1)])
    from shearwarp_cl.errors import InputError
    with pytest.raises(InputError, match="cannot reach the Dask scheduler"):
        run(job, scheduler="tcp://127.0.0.1:9", progress=False)


def test_movie_and_contact_sheet(tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    tiny_volume(tmp_path)
    render = orbit_render(frames=5, size=[33, 20], movie="out/{name}.mp4", fps=10,
                          contact_sheet="out/{name}_sheet.png")
    summary = run(write_job(tmp_path / "job.toml", [render]), progress=False)
    outputs = summary["renders"]["spin"]["outputs"]
    assert not outputs["movie"]["skipped"] and not outputs["contact_sheet"]["skipped"]
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "out" / "spin.mp4"))
    meta = reader.__next__()
    assert tuple(meta["size"]) == (34, 20)   # padded to even sides
    assert sum(1 for _ in reader) == 5
    sheet = read_image(tmp_path / "out" / "spin_sheet.png")
    assert sheet.shape == (2 * 20, 3 * 33, 4)
    first = read_image(tmp_path / "out" / "spin_000.png")
    np.testing.assert_allclose(sheet[:20, :33], first, atol=1 / 255)
    again = run(write_job(tmp_path / "job.toml", [render]), progress=False)
    assert again["renders"]["spin"]["outputs"]["movie"]["skipped"]
    render["fps"] = 5                # the movie depends on it, the frames and sheet do not
    again = run(write_job(tmp_path / "job.toml", [render]), progress=False)["renders"]["spin"]
    assert again["rendered"] == 0 and again["outputs"]["contact_sheet"]["skipped"]
    assert not again["outputs"]["movie"]["skipped"]
    render["min_voxel_opacity"] = 0.2    # new frames: a new movie and sheet
    again = run(write_job(tmp_path / "job.toml", [render]), progress=False)["renders"]["spin"]
    assert again["rendered"] == 5
    assert not any(o["skipped"] for o in again["outputs"].values())


def test_cli_json_summary_and_quiet(tmp_path, capsys):
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render(frames=3)])
    assert main(["batch", str(job), "--json", "--quiet"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["rendered"] == 3 and summary["frames"] == 3
    assert summary["renders"]["spin"]["manifest"].endswith("spin.manifest.jsonl")
    assert captured.err == ""
    assert main(["batch", str(job)]) == 0
    captured = capsys.readouterr()
    assert "0 frame(s) rendered, 3 up to date" in captured.out
    assert "plan:" in captured.err


def test_example_job_renders_the_ct_head_and_its_movie(tmp_path):
    """The example job as shipped, shortened to 4 small frames written into tmp_path."""
    from shearwarp_cl.batch.job import tomllib  # tomli on Python 3.10

    from conftest import data_file
    from shearwarp_cl.batch import parse_job

    data_file("ct_head.nrrd")
    pytest.importorskip("imageio_ffmpeg")
    example = REPO / "examples" / "ct_head_orbit.toml"
    data = tomllib.loads(example.read_text())
    data["defaults"]["size"] = [96, 96]
    (render,) = data["render"]
    render["orbit"]["frames"] = 4
    for key in ("pattern", "movie", "contact_sheet"):
        render[key] = str(tmp_path / Path(render[key]).name)
    summary = run(parse_job(data, base=example.parent, source=str(example)), progress=False)
    assert summary["rendered"] == 4
    outputs = summary["renders"]["ct_head_orbit"]["outputs"]
    assert set(outputs) == {"movie", "contact_sheet"}
    assert (tmp_path / "ct_head_orbit.mp4").stat().st_size > 0
    frame = read_image(tmp_path / "ct_head_orbit_0000.png")
    assert frame.shape == (96, 96, 4) and frame[..., 3].max() > 0.5


def test_bad_run_options_and_an_output_folder_that_cannot_exist(tmp_path, capsys):
    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render(frames=1)])
    assert main(["batch", str(job), "--workers", "0"]) == 2
    assert "workers=0" in capsys.readouterr().err
    assert main(["batch", str(job), "--chunk", "0"]) == 2
    assert "chunk_size=0" in capsys.readouterr().err
    (tmp_path / "out").write_text("a file where the folder should be")
    assert main(["batch", str(job), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "cannot create the output folder" in err and "Traceback" not in err


def test_local_workers_ended_mid_write_leave_no_temporary(tmp_path, monkeypatch):
    """A worker ended while writing (a signal between its temporary's creation and the
    writer's own cleanup, or SIGKILL) leaves the temporary; the stopped run removes it."""
    import shearwarp_cl.batch.runner as runner
    from shearwarp_cl.batch.plan import chunks, make_plan

    tiny_volume(tmp_path)
    job = write_job(tmp_path / "job.toml", [orbit_render(frames=4, size=[24, 24])])
    work = chunks(make_plan(load_job(job)), chunk_size=1, workers=2)
    monkeypatch.setattr(runner, "render_chunk", batch_util.write_a_temporary_then_hang)
    results = runner._local(work, None, False, 2)
    assert next(results) == {"frame": 0}  # the first chunk came back
    deadline = time.monotonic() + 60
    while not temporaries(tmp_path) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert temporaries(tmp_path), "no worker wrote its temporary"
    results.close()  # the run stops: its workers end, then their temporaries go
    assert temporaries(tmp_path) == []
