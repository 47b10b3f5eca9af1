"""shearwarp-cl from the command line: the demo job, --json, and a clear one-line error with a
non-zero exit (never a traceback, never a half-written file) for every bad input."""

import json
import os
import signal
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


def test_perspective_knobs_reach_the_renderer(tmp_path, capsys):
    """--perspective-filter and --perspective-unit-depth change a perspective frame (the demo
    at fov 120: its far slices shrink, where the tent and bilinear weights differ)."""
    images = {}
    for knobs in ([], ["--perspective-filter", "tent"], ["--perspective-unit-depth", "0"]):
        out = tmp_path / f"p{len(images)}.tif"
        code, _, stderr = run(capsys, "render", "-o", str(out), "--size", "64", "64", "--fov",
                              "120", "--azimuth", "0", "--elevation", "10", "--bit-depth", "32",
                              *knobs)
        assert code == 0, stderr
        images[tuple(knobs)] = read_image(out)
    default = images[()]
    assert default[..., 3].max() > 0.5
    for knobs, image in images.items():
        if knobs:
            assert np.abs(image - default).max() > 1e-3, knobs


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


def test_colour_is_stored_through_the_palette(tmp_path, capsys):
    """A colour preset's encodings are palette8 records by default (2 bytes a voxel beside the
    normal code, as gray's), and --voxel-precision unorm8 keeps 4 colour bytes: same image
    within 8-bit rounding, larger encoding."""
    reports, images = {}, {}
    for precision in ("auto", "unorm8"):
        out = tmp_path / f"{precision}.png"
        code, stdout, stderr = run(capsys, "render", "-o", str(out), "--size", "64", "64",
                                   "--preset", "ct-bone-color", "--voxel-precision", precision,
                                   "--json")
        assert code == 0, stderr
        reports[precision], images[precision] = json.loads(stdout), read_image(out)
    assert [reports[p]["voxel_precision"] for p in ("auto", "unorm8")] == ["palette8", "unorm8"]
    palette, unorm = (sum(reports[p]["encoding_bytes"].values()) for p in ("auto", "unorm8"))
    assert palette < 0.75 * unorm
    assert np.abs(images["auto"] - images["unorm8"]).max() <= 3 / 255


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
    ] + hostile_inputs(tmp_path, npy, out)


def hostile_inputs(tmp_path, npy, out):
    """The cases a hostile new user found ending in a traceback or ignored without a word."""
    import nibabel as nib
    import nrrd

    renamed = tmp_path / "renamed.npy"
    nrrd.write(str(renamed), np.zeros((4, 4, 4), np.uint8), index_order="C")
    header = tmp_path / "v.nrrd"
    nrrd.write(str(header), np.arange(64, dtype=np.uint8).reshape(4, 4, 4), index_order="C")
    huge = np.ones((4, 4, 4))
    huge[0, 0, 0] = 1e300
    slope = tmp_path / "slope.nii"
    img = nib.Nifti1Image(np.arange(64, dtype=np.int16).reshape(4, 4, 4), np.eye(4))
    img.header["scl_slope"] = np.inf
    nib.save(img, slope)
    identity = ",".join(str(v) for v in np.eye(4).ravel())
    return [
        ("volume name too long", ["render", str(tmp_path / ("a" * 300 + ".nrrd")), "-o", out],
         ["too long", "shorter"]),
        ("output directory too long", ["render", "-o", str(tmp_path / ("b" * 300) / "x.png")],
         ["too long"]),
        ("spacing underflow", ["render", "-o", out, "--spacing", "1e-200", "1e-200", "1e-200"],
         ["dz=1e-200", "mm"]),
        ("spacing 1e-300", ["render", "-o", out, "--spacing", "1e-300", "1", "1"], ["dz=1e-300"]),
        ("zoom 1e200", ["render", "-o", out, "--zoom", "1e200"], ["zoom=1e+200"]),
        ("empty opacity", ["render", "-o", out, "--opacity", ""], ["--opacity", "empty"]),
        ("empty colour", ["render", "-o", out, "--opacity", "0:0,1:1", "--color", ""],
         ["--color", "empty"]),
        ("raw dtype without shape", ["render", str(header), "-o", out, "--raw-dtype", "uint8"],
         ["--raw-dtype needs --raw-shape"]),
        ("raw option on NRRD", ["render", str(header), "-o", out, "--raw-offset", "3"],
         ["raw_offset", "only apply to raw files"]),
        ("raw option on the demo", ["render", "-o", out, "--raw-byte-order", "big"],
         ["--raw-byte-order"]),
        ("matrix with azimuth", ["render", "-o", out, "--matrix", identity, "--azimuth", "10"],
         ["--matrix", "--azimuth"]),
        ("matrix with fov", ["render", "-o", out, "--matrix", identity, "--fov", "30"],
         ["--matrix", "--fov"]),
        ("fov 180", ["render", "-o", out, "--fov", "180"], ["fov=180", "180 degrees"]),
        ("distance without fov", ["render", "-o", out, "--distance", "500"],
         ["distance=500", "fov"]),
        ("perspective filter box", ["render", "-o", out, "--fov", "40", "--perspective-filter", "box"],
         ["perspective_filter='box'", "'auto', 'bilinear', 'tent'"]),
        ("perspective unit depth 2", ["render", "-o", out, "--fov", "40",
                                      "--perspective-unit-depth", "2"],
         ["perspective_unit_depth=2", "[0, 1]"]),
        ("empty device", ["render", "-o", out, "--device", ""], ["device ''", "names no device"]),
        ("colon device", ["render", "-o", out, "--device", ":"], ["device ':'"]),
        ("zero matrix", ["render", "-o", out, "--matrix", ",".join(["0"] * 16)], ["all zeros"]),
        ("NRRD named .npy", ["render", str(renamed), "-o", out], ["an NRRD file", ".nrrd"]),
        ("constant volume, automatic TF", ["render", npy("constant.npy", np.full((4, 4, 4), 7, np.uint8)),
                                          "-o", out], ["every voxel has the value 7", "--opacity"]),
        ("float64 beyond float32", ["render", npy("huge.npy", huge), "-o", out],
         ["float32 range"]),
        ("NIfTI infinite slope", ["render", str(slope), "-o", out], ["scl_slope"]),
        ("palette8 with resampled voxels", ["render", "-o", out, "--preset", "ct-bone-color",
                                            "--voxel-precision", "palette8",
                                            "--slice-interpolation", "2"],
         ["voxel_precision='palette8'", "'unorm8'"]),
    ]


@pytest.mark.parametrize("index", range(43))
def test_bad_input_gives_one_clear_line(tmp_path, capsys, index):
    cases = bad_inputs(tmp_path)
    assert len(cases) == 43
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


def test_out_of_memory_options_are_refused_up_front(tmp_path, capsys, monkeypatch):
    """With 1 GB free, in-between slices and a finer intermediate image on the 128³ demo (some
    2 GB of resampled voxels), or a 16384² frame (4.3 GB), are refused before anything is
    built, naming the knob and the estimate."""
    import shearwarp_cl.memory as memory

    monkeypatch.setattr(memory, "available_bytes", lambda: 10**9)
    out = str(tmp_path / "x.png")
    code, _, stderr = run(capsys, "render", "-o", out, "--slice-interpolation", "4",
                          "--intermediate-scale", "2")
    assert code == 2 and len(stderr.strip().splitlines()) == 1, stderr
    assert "slice_interpolation=4 and intermediate_scale=2" in stderr
    assert "needs about 2." in stderr and "GB" in stderr and "1.0 GB available" in stderr
    code, _, stderr = run(capsys, "render", "-o", out, "--size", "16384", "16384")
    assert code == 2 and "16384x16384" in stderr and "smaller image size" in stderr, stderr
    assert not os.listdir(tmp_path)


_SIGNAL_DURING_WRITE = """
import os, signal, sys
import shearwarp_cl.io as io
from shearwarp_cl.cli import main

def write_then_signal(p, tmp, *args):
    open(tmp, "wb").write(b"partial")
    os.kill(os.getpid(), getattr(signal, sys.argv[2]))

io._write_oiio = write_then_signal
sys.exit(main(["render", "-o", sys.argv[1], "--size", "32", "32"]))
"""


@pytest.mark.parametrize("name", ["SIGTERM", "SIGHUP"])
def test_termination_signal_during_a_write_leaves_no_temporary(tmp_path, name):
    import signal

    out = tmp_path / "out.png"
    out.write_bytes(b"previous result")
    proc = subprocess.run([sys.executable, "-c", _SIGNAL_DURING_WRITE, str(out), name],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 128 + getattr(signal, name), proc.stderr
    assert f"{name} received" in proc.stderr and "Traceback" not in proc.stderr
    assert os.listdir(tmp_path) == ["out.png"]
    assert out.read_bytes() == b"previous result"


def test_unwritable_pocl_cache_is_a_device_error(tmp_path):
    from shearwarp_cl.device import list_devices

    if not all("portable computing language" in r["platform"].lower() for r in list_devices()):
        pytest.skip("an OpenCL platform other than PoCL is installed")
    blocker = tmp_path / "file"
    blocker.write_bytes(b"")
    env = dict(os.environ, POCL_CACHE_DIR=str(blocker / "cache"))
    for argv in (["devices"], ["render", "-o", str(tmp_path / "x.png")]):
        proc = subprocess.run([sys.executable, "-m", "shearwarp_cl.cli", *argv], env=env,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 3, proc.stderr
        assert "POCL_CACHE_DIR" in proc.stderr and "not writable" in proc.stderr
        assert proc.stdout == "" and "Traceback" not in proc.stderr


def test_loader_warnings_are_one_line(tmp_path, capsys):
    tiny = np.ones((6, 6, 6))
    tiny[0, 0, 0] = 1e-300
    np.save(tmp_path / "tiny.npy", tiny)
    code, _, stderr = run(capsys, "render", str(tmp_path / "tiny.npy"), "-o",
                          str(tmp_path / "x.png"), "--opacity", "0:0,1:1", "--size", "16", "16")
    assert code == 0, stderr
    assert stderr.startswith("shearwarp-cl: warning: ") and "1 float64 value" in stderr
    assert len(stderr.strip().splitlines()) == 1


def test_closed_stdout_is_not_an_error():
    """`shearwarp-cl presets | head -0`: the reader is gone before anything is written."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        done = subprocess.run([sys.executable, "-m", "shearwarp_cl.cli", "presets"],
                              stdout=write_end, stderr=subprocess.PIPE, timeout=120)
    finally:
        os.close(write_end)
    assert done.stderr.decode() == ""
    assert done.returncode == 128 + signal.SIGPIPE
