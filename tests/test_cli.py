"""shearwarp-cl from the command line: the demo job, --json, and a clear one-line error with a
non-zero exit (never a traceback, never a half-written file) for every bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import data_file
from shearwarp_cl import read_image
from shearwarp_cl.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_demo_render_writes_a_png(tmp_path, capsys):
    out = tmp_path / "demo.png"
    code, stdout, stderr = run(capsys, "render", "-o", str(out), "--size", "96", "64")
    assert code == 0, stderr
    image = read_image(out)
    assert image.shape == (64, 96, 4)
    assert image[..., 3].max() > 0.5 and image[..., 3].min() == 0.0
    assert "wrote" in stdout
    assert [p.name for p in tmp_path.iterdir()] == ["demo.png"]  # no temporary left behind


def test_json_reports_device_timings_and_encoding(tmp_path, capsys):
    out = tmp_path / "demo.exr"
    code, stdout, _ = run(capsys, "render", "-o", str(out), "--size", "64", "64", "--json",
                          "--azimuth", "45", "--elevation", "0", "--preset", "ct-skin")
    assert code == 0
    report = json.loads(stdout)
    assert report["device"]
    timings = report["timings"]
    for key in ("composite_ms", "warp_ms", "frame_ms", "first_frame_ms"):
        assert timings[key] > 0
    assert {"build_preprocess", "upload_volume"} <= set(timings["preprocessing_s"])
    assert any(k.startswith("encoding_") for k in timings["preprocessing_s"])
    assert sum(report["encoding_bytes"].values()) > 0
    assert report["view"]["principal_axis"] in "xyz"


def test_custom_opacity_no_shading_and_matrix(tmp_path, capsys):
    out = tmp_path / "m.tif"
    matrix = ",".join(str(v) for v in [0.5, 0, 0, 0, 0, 0.5, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1])
    code, _, stderr = run(capsys, "render", "-o", str(out), "--matrix", matrix, "--size", "64", "64",
                          "--opacity", "300:0,1000:0.9", "--color", "300:1/0.5/0.2,1000:1/1/1",
                          "--no-shading", "--min-voxel-opacity", "0.1", "--max-ray-opacity", "0.9")
    assert code == 0, stderr
    assert read_image(out).shape == (64, 64, 4)


def test_real_volume_renders(tmp_path, capsys):
    path = data_file("hydrogen.nrrd")
    out = tmp_path / "h.png"
    code, _, stderr = run(capsys, "render", str(path), "-o", str(out), "--size", "64", "64")
    assert code == 0, stderr
    assert read_image(out)[..., 3].max() > 0


def test_devices_and_presets(capsys):
    code, stdout, _ = run(capsys, "devices")
    assert code == 0 and stdout.strip()
    code, stdout, _ = run(capsys, "devices", "--json")
    assert json.loads(stdout)[0]["name"]
    code, stdout, _ = run(capsys, "presets")
    assert "ct-bone" in stdout.split()


def bad_inputs(tmp_path):
    """(name, argv, words the message must contain) for every bad input the CLI must explain."""
    def npy(name, array):
        path = tmp_path / name
        np.save(path, array)
        return str(path)

    corrupt = tmp_path / "corrupt.nrrd"
    corrupt.write_bytes(b"NRRD0004\ngarbage that is not a header\n\x00\x01")
    unknown = tmp_path / "volume.xyz"
    unknown.write_bytes(b"1234")
    raw = tmp_path / "volume.raw"
    np.zeros(10 * 10 * 10, np.uint8).tofile(raw)
    nan = np.zeros((4, 4, 4), np.float32)
    nan[1, 2, 3] = np.nan
    out = str(tmp_path / "out.png")
    singular = ",".join(["1", "0", "0", "0"] * 2 + ["0"] * 4 + ["0", "0", "0", "1"])
    return [
        ("missing file", ["render", str(tmp_path / "nope.nrrd"), "-o", out], ["nope.nrrd"]),
        ("unreadable file", ["render", str(corrupt), "-o", out], ["corrupt.nrrd"]),
        ("unknown format", ["render", str(unknown), "-o", out], ["volume.xyz"]),
        ("raw size mismatch", ["render", str(raw), "-o", out, "--raw-shape", "10", "10", "11",
                               "--raw-dtype", "uint8"], ["volume.raw", "1000"]),
        ("raw without shape", ["render", str(raw), "-o", out], ["volume.raw"]),
        ("not 3-D", ["render", npy("flat.npy", np.zeros((4, 4), np.uint8)), "-o", out], ["3"]),
        ("empty dimension", ["render", npy("empty.npy", np.zeros((0, 4, 4), np.uint8)), "-o", out], ["0"]),
        ("NaN in data", ["render", npy("nan.npy", nan), "-o", out], ["NaN"]),
        ("unsupported dtype", ["render", npy("c.npy", np.zeros((4, 4, 4), np.complex64)), "-o", out],
         ["complex64"]),
        ("unwritable output", ["render", "-o", str(tmp_path / "no" / "such" / "dir.png")], ["does not exist"]),
        ("unknown image format", ["render", "-o", str(tmp_path / "out.gif")], [".gif"]),
        ("zero image size", ["render", "-o", out, "--size", "0", "64"], ["size"]),
        ("absurd image size", ["render", "-o", out, "--size", "100000", "64"], ["size"]),
        ("singular matrix", ["render", "-o", out, "--matrix", singular], ["singular"]),
        ("short matrix", ["render", "-o", out, "--matrix", "1,2,3"], ["16"]),
        ("unknown preset", ["render", "-o", out, "--preset", "ct-unicorn"], ["ct-unicorn", "ct-bone"]),
        ("bad opacity points", ["render", "-o", out, "--opacity", "300-0"], ["--opacity"]),
        ("bad threshold", ["render", "-o", out, "--max-ray-opacity", "2"], ["max_ray_opacity"]),
        ("unknown device", ["render", "-o", out, "--device", "no-such-gpu"], ["no-such-gpu"]),
    ]


@pytest.mark.parametrize("index", range(19))
def test_bad_input_gives_one_clear_line(tmp_path, capsys, index):
    cases = bad_inputs(tmp_path)
    assert len(cases) == 19
    name, argv, words = cases[index]
    existing = tmp_path / "out.png"
    existing.write_bytes(b"previous result")
    code, stdout, stderr = run(capsys, *argv)
    assert code == 2, (name, stderr)
    assert stderr.startswith("shearwarp-cl: error: "), (name, stderr)
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1, (name, stderr)
    for word in words:
        assert word in stderr, (name, word, stderr)
    assert existing.read_bytes() == b"previous result"  # nothing already written is lost
    leftovers = [p.name for p in tmp_path.rglob("*") if ".tmp-" in p.name]
    assert not leftovers


def test_no_opencl_platform_says_how_to_install(tmp_path):
    env = dict(os.environ, OCL_ICD_VENDORS=str(tmp_path / "no-icds"), OCL_ICD_FILENAMES="")
    proc = subprocess.run([sys.executable, "-m", "shearwarp_cl.cli", "render", "-o", str(tmp_path / "x.png")],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3
    assert "no OpenCL platform" in proc.stderr and "pocl" in proc.stderr.lower()
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "x.png").exists()
