"""classification="octree": the raw volume classified on the fly by the compositing kernel.

Held to the float64 golden (with float32 voxels, the octree path's own precision) and to the
run-length renderer for the same transfer function; transfer functions changed between the
frames of one Renderer in both modes; the skips; what it builds; what it refuses.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shearwarp_cl import Camera, InputError, Renderer, Shading, TransferFunction, Volume, golden, preset
from shearwarp_cl.cli import main

GRAY = preset("ct-bone")
RGB = preset("ct-bone-color")
SKIN = preset("ct-skin-gray")
SIZE = (64, 64)
TOLERANCE = 1e-3


def blob(shape=(24, 28, 20), dtype=np.uint8, seed=7):
    """A smooth uint8-range volume: a few Gaussian blobs over a gentle ramp, so every view
    crosses transparent, translucent and opaque voxels for most transfer functions."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n) for n in shape), indexing="ij")
    field = 40.0 * (x + 1.0)
    for _ in range(4):
        c = rng.uniform(-0.6, 0.6, 3)
        r = rng.uniform(0.2, 0.5)
        field += 180.0 * np.exp(-((z - c[0])**2 + (y - c[1])**2 + (x - c[2])**2) / r**2)
    field = np.clip(field, 0, 255)
    if np.dtype(dtype) == np.float32:
        return Volume(field.astype(np.float32), spacing=(1.0, 1.1, 0.9))
    if np.dtype(dtype) == np.int16:
        return Volume((field * 8 - 1000).astype(np.int16), spacing=(1.0, 1.1, 0.9))
    if np.dtype(dtype) == np.uint16:
        return Volume((field * 200).astype(np.uint16), spacing=(1.0, 1.1, 0.9))
    return Volume(field.astype(np.uint8), spacing=(1.0, 1.1, 0.9))


def compare(volume, tf, camera, *, shading=None, size=SIZE, renderer=None, **knobs):
    """The octree image, the golden's (float32 voxels) and the worst difference outside the
    pixels where early termination is ambiguous."""
    if renderer is None:
        renderer = Renderer(volume, tf, shading=shading, classification="octree", **knobs)
    image = renderer.render(camera, size)
    reference, ambiguous = golden.render(volume, tf, camera, size, shading=shading,
                                         voxel_precision="float32", return_ambiguous=True,
                                         **knobs)
    difference = np.abs(image - reference).max(axis=-1)
    difference[ambiguous] = 0.0
    return image, reference, float(difference.max())


VIEWS = [(20, 10), (80, 30), (10, 80), (45, 0), (45, 35.26), (225, -35.26)]


@pytest.mark.parametrize("view", VIEWS)
@pytest.mark.parametrize("tf,shaded", [(GRAY, True), (RGB, False), (RGB, True)])
def test_octree_equals_rle_and_golden(demo, tf, shaded, view):
    shading = Shading() if shaded else None
    camera = Camera.orbit(*view)
    image, reference, error = compare(demo, tf, camera, shading=shading)
    assert error < TOLERANCE
    assert reference[..., 3].max() > 0.5  # the scene shows something
    rle = Renderer(demo, tf, shading=shading, voxel_precision="float32").render(camera, SIZE)
    assert np.abs(rle - reference).max() < TOLERANCE
    assert np.abs(image - rle).max() < TOLERANCE


@pytest.mark.parametrize("skip_runs,skip_opaque", [(False, False), (True, False), (False, True)])
def test_skips_change_nothing(demo, skip_runs, skip_opaque):
    camera = Camera.orbit(30, 20)
    both = Renderer(demo, GRAY, classification="octree").render(camera, SIZE)
    other = Renderer(demo, GRAY, classification="octree", skip_runs=skip_runs,
                     skip_opaque=skip_opaque).render(camera, SIZE)
    np.testing.assert_allclose(other, both, atol=1e-6)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
def test_every_raw_dtype_matches_golden(dtype):
    volume = blob(dtype=dtype)
    lo, hi = float(volume.data.min()), float(volume.data.max())
    tf = TransferFunction([(lo + 0.3 * (hi - lo), 0.0), (lo + 0.8 * (hi - lo), 0.7)],
                          color=[(lo, (1.0, 0.5, 0.2)), (hi, (0.3, 0.6, 1.0))])
    for view in ((30, 20), (100, -40)):
        _, reference, error = compare(volume, tf, Camera.orbit(*view), shading=Shading())
        assert error < TOLERANCE
        assert reference[..., 3].max() > 0.3


@pytest.mark.parametrize("shaded,dtype,color", [(False, np.uint8, 0.8), (True, np.uint8, 0.8),
                                                (True, np.uint8, (1.0, 0.4, 0.2)),
                                                (True, np.float32, 0.8),
                                                (False, np.float32, (0.2, 0.5, 1.0))])
def test_gradient_opacity_matches_golden(shaded, dtype, color):
    volume = blob(dtype=dtype)
    tf = TransferFunction([(60, 0.0), (200, 0.9)], color=[(0, color)],
                          gradient_opacity=[(0.0, 0.0), (6.0, 1.0)])
    renderer = Renderer(volume, tf, shading=Shading() if shaded else None,
                        classification="octree")
    for view in ((30, 20), (80, 5)):
        _, reference, error = compare(volume, tf, Camera.orbit(*view), renderer=renderer,
                                      shading=renderer.shading)
        assert error < TOLERANCE
        assert reference[..., 3].max() > 0.3
    # the gradient magnitudes were computed because the transfer function uses them
    assert "gradient_magnitude" in renderer.preprocessing


def opacity_points(draw_values, draw_alphas):
    values = sorted(set(draw_values))
    return list(zip(values, draw_alphas[:len(values)]))


@st.composite
def transfer_functions(draw):
    """Random piecewise-linear opacity over the blob's values, spikes at one value, all
    transparent, all opaque; gray or RGB."""
    kind = draw(st.sampled_from(["random", "spike", "transparent", "opaque"]))
    if kind == "random":
        values = draw(st.lists(st.integers(0, 255), min_size=1, max_size=5, unique=True))
        alphas = draw(st.lists(st.floats(0.0, 1.0), min_size=len(values), max_size=len(values)))
        opacity = list(zip(sorted(values), alphas))
    elif kind == "spike":
        v = draw(st.integers(1, 254))
        opacity = [(v - 1, 0.0), (v, draw(st.floats(0.06, 1.0))), (v + 1, 0.0)]
    elif kind == "transparent":
        opacity = [(0, 0.0)]
    else:
        opacity = [(0, 1.0)]
    if draw(st.booleans()):
        color = [(0, (1.0, 0.2, 0.1)), (255, (0.1, 0.9, 0.4))]
    else:
        color = [(0, draw(st.floats(0.0, 1.0)))]
    return TransferFunction(opacity, color=color)


SPIKE_VOLUME = blob()
SPIKE_RENDERER = {}


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tf=transfer_functions(), view=st.sampled_from([(30, 20), (80, 10), (15, 75)]))
def test_hypothesis_transfer_functions_match_golden(tf, view):
    # One Renderer for every example: each is also a transfer-function change between frames.
    renderer = SPIKE_RENDERER.get("r")
    if renderer is None:
        renderer = SPIKE_RENDERER["r"] = Renderer(SPIKE_VOLUME, tf, shading=Shading(),
                                                  classification="octree")
    renderer.set_transfer_function(tf)
    _, _, error = compare(SPIKE_VOLUME, tf, Camera.orbit(*view), shading=Shading(),
                          renderer=renderer)
    assert error < TOLERANCE


def test_spike_at_one_value_is_seen():
    """A transfer function visible at a single data value: the voxels of exactly that value
    show, classified on the fly (no node may be skipped for holding it only at its min or
    max)."""
    volume = blob()
    value = int(np.median(volume.data))
    tf = TransferFunction([(value - 1, 0.0), (value, 1.0), (value + 1, 0.0)])
    image, reference, error = compare(volume, tf, Camera.orbit(30, 20), shading=Shading())
    assert error < TOLERANCE
    assert reference[..., 3].max() > 0.5


@pytest.mark.parametrize("mode", ["rle", "octree"])
def test_transfer_function_changes_between_frames(demo, mode):
    """Each frame after set_transfer_function equals a fresh renderer's with that transfer
    function: gray -> other gray -> RGB -> gradient opacity -> back."""
    camera = Camera.orbit(30, 20)
    gradient = TransferFunction([(-500, 0.0), (-200, 0.6)], color=[(-500, 0.9)],
                                gradient_opacity=[(0.0, 0.2), (200.0, 1.0)])
    renderer = Renderer(demo, GRAY, classification=mode, voxel_precision="float32")
    first = renderer.render(camera, SIZE)
    for tf in (SKIN, RGB, gradient, GRAY):
        renderer.set_transfer_function(tf)
        assert renderer.transfer_function is tf
        image = renderer.render(camera, SIZE)
        fresh = Renderer(demo, tf, classification=mode, voxel_precision="float32").render(camera, SIZE)
        np.testing.assert_allclose(image, fresh, atol=1e-6)
        assert np.abs(image - first).max() > 0.05 or tf is GRAY
    np.testing.assert_allclose(image, first, atol=1e-6)


def test_rle_transfer_function_change_keeps_the_raw_volume_on_the_device(demo):
    """classification="rle": the next classification reuses the raw volume's device buffer
    (only the tables are uploaded), and the classification before it is left as it was."""
    renderer = Renderer(demo, GRAY)
    renderer.render(Camera.orbit(30, 20), SIZE)
    before = renderer.classified
    encoded = before.device.encode(2, 0.05, "float32")["voxels"]
    renderer.set_transfer_function(RGB)
    renderer.render(Camera.orbit(30, 20), SIZE)
    assert renderer.classified is not before
    assert renderer.classified.device._data is before.device._data
    assert renderer.classified.channels == 3 and before.channels == 1
    np.testing.assert_array_equal(before.device.encode(2, 0.05, "float32")["voxels"], encoded)


def test_transfer_function_change_keeps_the_volume_on_the_device(demo):
    renderer = Renderer(demo, GRAY, classification="octree")
    renderer.render(Camera.orbit(30, 20), SIZE)
    source = renderer.source
    voxels = source.buffers(2)[1]  # the values beside their normal codes
    renderer.set_transfer_function(SKIN)
    assert renderer.source is source
    assert source.buffers(2)[1] is voxels
    renderer.render(Camera.orbit(30, 20), SIZE)


def test_builds_only_what_the_scene_needs(demo):
    unshaded = Renderer(demo, GRAY, shading=None, classification="octree")
    unshaded.render(Camera.orbit(30, 20), SIZE)
    assert "normals" not in unshaded.preprocessing
    assert "gradient_magnitude" not in unshaded.preprocessing
    assert unshaded.encoding_bytes == {}  # nothing classified, nothing encoded
    shaded = Renderer(demo, GRAY, classification="octree")
    shaded.render(Camera.orbit(30, 20), SIZE)
    assert "normals" in shaded.preprocessing and "gradient_magnitude" not in shaded.preprocessing


def test_axis_switches_in_one_renderer(demo):
    renderer = Renderer(demo, RGB, shading=Shading(), classification="octree")
    axes = []
    for view in ((10, 5), (80, 5), (10, 85), (10, 5)):
        _, _, error = compare(demo, RGB, Camera.orbit(*view), shading=Shading(), renderer=renderer)
        assert error < TOLERANCE
        axes.append(renderer.last_view.axis)
    assert sorted(set(axes)) == [0, 1, 2]


@pytest.mark.parametrize("case", ["near-opaque", "near-transparent", "faint-threshold"])
def test_opacity_extremes(demo, case):
    if case == "near-opaque":
        tf, knobs = TransferFunction([(-1000, 0.0), (-999, 1.0)]), dict(max_ray_opacity=1.0)
    elif case == "near-transparent":
        tf, knobs = TransferFunction([(-500, 0.0), (-400, 0.052)]), dict(min_voxel_opacity=0.05)
    else:
        tf, knobs = TransferFunction([(-1000, 0.001), (1300, 0.01)]), dict(min_voxel_opacity=0.0)
    for view in ((30, 20), (45, 35.26)):
        _, reference, error = compare(demo, tf, Camera.orbit(*view), shading=Shading(), **knobs)
        assert error < TOLERANCE
        assert reference[..., 3].max() > 0.001


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 3, 4), (1, 7, 5), (9, 1, 1)])
def test_tiny_volumes(shape):
    data = (np.arange(np.prod(shape)) * 37 % 256).reshape(shape).astype(np.uint8)
    volume = Volume(data)
    tf = TransferFunction([(0, 0.2), (255, 0.9)], color=[(0, 0.3), (255, 1.0)])
    for view in ((30, 20), (100, 60)):
        _, reference, error = compare(volume, tf, Camera.orbit(*view), shading=Shading(),
                                      size=(17, 13))
        assert error < TOLERANCE
        assert reference[..., 3].max() > 0.1


@pytest.mark.parametrize("knobs,words", [
    (dict(classification="bogus"), ["classification='bogus'", "'rle'", "'octree'"]),
    (dict(classification="octree", slice_interpolation=2), ["slice_interpolation=2", "'rle'"]),
    (dict(classification="octree", intermediate_scale=2), ["intermediate_scale=2"]),
    (dict(classification="octree", voxel_precision="unorm8"), ["voxel_precision='unorm8'"]),
    (dict(classification="octree", method="raycast"), ["method='shear-warp'"]),
])
def test_bad_knobs_are_refused(demo, knobs, words):
    with pytest.raises(InputError) as info:
        Renderer(demo, GRAY, **knobs)
    for word in words:
        assert word in str(info.value)


def test_perspective_camera_is_refused_and_parallel_still_renders(demo):
    renderer = Renderer(demo, GRAY, classification="octree")
    with pytest.raises(InputError) as info:
        renderer.render(Camera.orbit(30, 20, fov=40), size=SIZE)
    assert "classification='rle'" in str(info.value) and "fov" in str(info.value)
    assert renderer.render(Camera.orbit(30, 20), size=SIZE)[..., 3].max() > 0


@pytest.mark.parametrize("mode", ["rle", "octree"])
def test_bad_transfer_function_is_refused(demo, mode):
    renderer = Renderer(demo, GRAY, classification=mode)
    with pytest.raises(InputError, match="TransferFunction"):
        renderer.set_transfer_function("ct-bone")
    assert renderer.transfer_function is GRAY


def test_cli_classification_octree(tmp_path, capsys):
    from shearwarp_cl import read_image

    images = {}
    for mode in ("rle", "octree"):
        out = tmp_path / f"{mode}.png"
        code = main(["render", "-o", str(out), "--size", "64", "48", "--classification", mode])
        assert code == 0, capsys.readouterr().err
        images[mode] = read_image(out)
    assert images["octree"].shape == (48, 64, 4) and images["octree"][..., 3].max() > 0.5
    # 8-bit files: the RLE path stores unorm8 voxels, the octree path classifies in float32
    scale = 255.0 if images["rle"].dtype == np.uint8 else 1.0
    difference = np.abs(images["octree"].astype(float) - images["rle"].astype(float)) / scale
    assert difference.mean() < 2e-3 and difference.max() < 0.05
    code = main(["render", "-o", str(tmp_path / "x.png"), "--classification", "nope"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("shearwarp-cl: error: ") and "classification='nope'" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("end", ["minimum", "maximum"])
def test_value_visible_only_at_a_node_extreme_is_drawn(end):
    """Every base node holds values 10..20; a transfer function visible at exactly 10 (every
    node's minimum) or 20 (its maximum) must keep those voxels: an exclusive summed-area table
    bound (VTK's) would call the nodes transparent and draw nothing."""
    rng = np.random.default_rng(3)
    data = rng.integers(10, 21, size=(16, 16, 16)).astype(np.uint8)
    value = 10 if end == "minimum" else 20
    tf = TransferFunction([(value - 1, 0.0), (value, 0.9), (value + 1, 0.0)])
    _, reference, error = compare(Volume(data), tf, Camera.orbit(30, 20), size=(48, 48))
    assert error < TOLERANCE
    assert reference[..., 3].max() > 0.5


def test_source_imports_no_later_stage():
    """The on-the-fly source sits where classification and encoding do: it knows nothing of
    compositing, warping or the renderer (tests/test_house.py's rule, for the new rooms)."""
    from test_house import imports_of

    later = {"shearwarp_cl.composite", "shearwarp_cl.source_composite", "shearwarp_cl.warp",
             "shearwarp_cl.render", "shearwarp_cl.golden"}
    assert not imports_of("shearwarp_cl.source") & later
    assert not imports_of("shearwarp_cl.source_composite") & {"shearwarp_cl.render",
                                                               "shearwarp_cl.warp",
                                                               "shearwarp_cl.golden"}


def test_bench_edits_and_targets():
    """bench/octree.py's transfer-function edit and the issue's three targets."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import octree as bench

    moved = bench.edited(GRAY, 50.0)
    assert moved.opacity_points == tuple((v + 50.0, a) for v, a in GRAY.opacity_points)
    assert moved.color_points == GRAY.color_points
    stats = {"rle_frame": {"median": 6.0}, "octree_frame": {"median": 8.0},
             "octree_edit": {"median": 17.0}, "volpack_octree": {"median": 10.0}}
    t = bench.targets(stats)
    assert t["edit_limit_ms"] == 16.0 and not t["edit_within_limit"]
    assert t["octree_over_rle"] == pytest.approx(8 / 6) and t["octree_within_1_5x"]
    assert t["both_faster_than_volpack_octree"]
    stats["octree_frame"]["median"] = 10.5
    assert not bench.targets(stats)["both_faster_than_volpack_octree"]


@pytest.mark.parametrize("rows", [1, 3, 16])
def test_rows_per_work_item_change_nothing(demo, rows):
    """Bands of any height give the image of the default (8 on a CPU): the voxel rows shared
    by two bands are classified in each."""
    from shearwarp_cl.source_composite import SourceCompositor

    camera = Camera.orbit(30, 20)
    renderer = Renderer(demo, RGB, classification="octree")
    default = renderer.render(camera, SIZE)
    axis = renderer.last_view.axis
    renderer._compositors[axis] = SourceCompositor(renderer.runtime, renderer.source, axis,
                                                   tables=renderer._tables, rows_per_item=rows)
    assert renderer._compositors[axis].rows == rows
    np.testing.assert_allclose(renderer.render(camera, SIZE), default, atol=1e-6)
