"""The per-frame tables -- the shade table and the correction table, both built on the device --
against their float64 definitions."""

import math

import numpy as np
import pytest

from shearwarp_cl import Shading
from shearwarp_cl.frame import FrameRecords
from shearwarp_cl.shading import Light, shade_table
from shearwarp_cl.tables import (CORRECTION_SIZE, DeviceTables, correction_stencil,
                                 correction_table, interpolated_correction_table)

def build(runtime, tables, normal_to_eye, path_length, records=None):
    """Build the tables for a frame record holding only what they read; returns the event
    (None when the tables were kept)."""
    records = FrameRecords(runtime) if records is None else records
    frame = records.write(normal_to_eye=normal_to_eye, path_length=path_length)
    event = tables.build(frame, normal_to_eye=normal_to_eye, path_length=path_length)
    if event is not None:
        records.used(event)
        event.wait()
    return event


def device_correction(runtime, tables):
    """The device's correction table once the queue has finished (a host-written one is
    copied without a kernel)."""
    runtime.queue.finish()
    return tables.read_correction()


ROTATION = np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]])
#: An anisotropic, non-orthogonal normal_to_eye, as a CT's spacing and a tilted view give.
SKEWED = ROTATION @ np.diag([0.957, 0.957, 1.5]) + 0.1 * np.eye(3)
#: A zoomed orbit's shading frame (its rotation over the zoom), and one a little off a
#: rotation: within 1e-4 of one, whose entries the kernel normalises by one Newton step from
#: the frame's own scale (frame_tables.h's rotation_scale), and just outside.
ZOOMED = ROTATION / 2.7
NEARLY_ROTATION = ROTATION @ np.diag([1.0, 1.0, 1.0 + 4e-5])
OFF_ROTATION = ROTATION @ np.diag([1.0, 1.0, 1.0 + 3e-4])

SHADINGS = {
    "default": Shading(),
    "two-sided": Shading(two_sided=True, normal_bits=10),
    "two lights, fractional shininess": Shading(
        shininess=7.5, lights=(Light((-0.4, -0.5, -0.77)), Light((0.6, 0.1, -0.3), 0.5))),
    "no specular": Shading(specular=0.0, normal_bits=8),
    "light behind": Shading(lights=(Light((0.0, 0.0, 1.0)),), normal_bits=12),
}


@pytest.mark.parametrize("name", SHADINGS)
@pytest.mark.parametrize("matrix", [np.eye(3), ZOOMED, NEARLY_ROTATION, OFF_ROTATION, SKEWED],
                         ids=["identity", "zoomed", "nearly a rotation", "off a rotation",
                              "skewed"])
def test_device_shade_table_matches_the_definition(runtime, name, matrix):
    shading = SHADINGS[name]
    tables = DeviceTables(runtime, shading)
    build(runtime, tables, matrix, 1.0)
    diffuse, specular = tables.read()
    want_d, want_s = shade_table(shading, matrix)
    assert diffuse.shape == want_d.shape
    # float32 arithmetic against float64: a few ulp of the largest term
    np.testing.assert_allclose(diffuse, want_d, rtol=0, atol=2e-6)
    np.testing.assert_allclose(specular, want_s, rtol=0, atol=2e-6 * max(1.0, float(want_s.max())))
    assert diffuse[-1] == np.float32(shading.ambient) and specular[-1] == 0.0


@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
@pytest.mark.parametrize("path", [1.0, 1.07, 1.4, math.sqrt(3.0), 0.5, 2.0])
def test_device_correction_table_is_the_closed_form(runtime, shading, path):
    """The device's table (cubic interpolation in float32 between tables 1/64 apart, or the
    host's closed form outside 1 to sqrt(3)) within a few ulp of the float64 ratio."""
    tables = DeviceTables(runtime, shading)
    build(runtime, tables, np.eye(3), path)
    padded = device_correction(runtime, tables)
    assert padded.shape == (CORRECTION_SIZE + 2,)
    # the kernel's interpolation reads one entry past alpha = 1: the last entry repeated
    assert padded[-1] == padded[-2] == 1.0
    correction = padded[:-1]
    alpha = np.linspace(0.0, 1.0, CORRECTION_SIZE + 1)[1:]
    exact = (1.0 - (1.0 - alpha) ** path) / alpha  # the plain formula: fine away from alpha = 0
    np.testing.assert_allclose(correction[1:], exact, rtol=2e-7 if path == 1.0 else 1e-6)
    assert correction[0] == np.float32(path)
    # the float32 blend against its float64 definition: within 3 ulp (of ratios up to 1.8)
    want = interpolated_correction_table(path, np.empty(CORRECTION_SIZE + 1, np.float32))
    np.testing.assert_allclose(correction, want, rtol=0, atol=3.6e-7)
    np.testing.assert_allclose(correction, correction_table(path), rtol=0, atol=4e-7)


def test_interpolated_correction_table_matches_the_closed_form_across_paths():
    """Cubic interpolation between path lengths 1/64 apart (and the closed form outside 1 to
    sqrt(3)): every entry within 1 ulp of correction_table, and within float32 rounding of
    the float64 ratio, at path lengths on and between the precomputed ones."""
    alpha = np.linspace(0.0, 1.0, CORRECTION_SIZE + 1)[1:]
    out = np.empty(CORRECTION_SIZE + 1, np.float32)
    paths = np.concatenate([np.linspace(1.0, math.sqrt(3.0), 397), [1.0 + 1 / 128, 0.5, 2.0]])
    for path in paths:
        interpolated_correction_table(float(path), out)
        np.testing.assert_allclose(out, correction_table(float(path)), rtol=0, atol=1.2e-7)
        with np.errstate(divide="ignore"):  # alpha 1: log1p(-1) is -inf, the ratio 1
            exact = -np.expm1(path * np.log1p(-alpha)) / alpha
        np.testing.assert_allclose(out[1:], exact, rtol=0, atol=7e-8 * path)
        assert out[0] == np.float32(path) and out[-1] == 1.0


def test_tables_follow_each_frame(runtime):
    """A second build with another view overwrites the first (nothing cached by mistake)."""
    shading = Shading()
    tables = DeviceTables(runtime, shading)
    build(runtime, tables, np.eye(3), 1.0)
    build(runtime, tables, SKEWED, 1.5)
    diffuse, _ = tables.read()
    np.testing.assert_allclose(diffuse, shade_table(shading, SKEWED)[0], atol=2e-6)
    np.testing.assert_allclose(device_correction(runtime, tables)[:-1], correction_table(1.5),
                               atol=4e-7)


@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
def test_correction_table_kept_while_the_path_length_stays(runtime, shading):
    """Frames of one path length (a view that keeps its shear) keep the correction table;
    any other rebuilds it, from the device's stencil or from the host, through both records."""
    tables = DeviceTables(runtime, shading)
    records = FrameRecords(runtime)
    for path in (1.0, 1.5, 1.5, 2.0, 2.0, 1.3, 0.7, 1.0, math.sqrt(3.0)):
        kept = path == tables._path_length
        event = build(runtime, tables, np.eye(3), path, records)
        if shading is None:  # nothing else to build; a host-written table needs no kernel
            assert (event is None) == (kept or correction_stencil(path) is None)
        np.testing.assert_allclose(device_correction(runtime, tables)[:-1],
                                   correction_table(path), rtol=0, atol=4e-7)


def test_unshaded_builds_no_shade_table(runtime):
    """Unshaded, the kernel builds the correction table alone, and nothing without a path
    length (a perspective frame's own table corrects each ray)."""
    tables = DeviceTables(runtime, None)
    records = FrameRecords(runtime)
    frame = records.write(normal_to_eye=np.eye(3), path_length=1.2)
    assert tables.build(frame, normal_to_eye=np.eye(3)) is None
    assert tables.codes == 0
    event = tables.build(frame, normal_to_eye=np.eye(3), path_length=1.2)
    records.used(event)
    event.wait()
    np.testing.assert_allclose(tables.read_correction()[:-1], correction_table(1.2), atol=4e-7)


def test_interpolated_correction_error_is_below_its_bound():
    """What the kernel does with the table -- linear interpolation -- errs by < 1e-5 in alpha'."""
    for path in (1.0, 1.2, math.sqrt(3.0)):
        ratio = correction_table(path).astype(np.float64)
        nodes = np.linspace(0.0, 1.0, ratio.size)
        a = np.linspace(0.0, 1.0, 200001)
        with np.errstate(divide="ignore"):
            exact = -np.expm1(path * np.log1p(-a))
        assert np.abs(a * np.interp(a, nodes, ratio) - exact).max() < 1e-5


def test_frame_records_without_shared_memory_upload_once_a_frame(runtime, demo):
    """Devices without fine-grained SVM (most GPUs) get the record by one write a frame: the
    same image."""
    from shearwarp_cl import Camera, Renderer, preset

    renderer = Renderer(demo, preset("ct-bone"))
    camera = Camera.orbit(30, 20)
    shared = renderer.render(camera, (64, 64))
    renderer._records.shared = False
    renderer._records._records = [None, None]
    copied = renderer.render(camera, (64, 64))
    np.testing.assert_array_equal(shared, copied)


def test_shade_table_kept_while_the_view_stays(runtime, demo):
    """A frame with the last frame's shading frame keeps the table (no kernel); any other view
    rebuilds it: A, A, B, A renders as A and B render alone."""
    from shearwarp_cl import Camera, Renderer, preset

    a, b = Camera.orbit(30, 20), Camera.orbit(75, -10)
    alone = {}
    for name, camera in (("a", a), ("b", b)):
        alone[name] = Renderer(demo, preset("ct-bone")).render(camera, (64, 64))
    renderer = Renderer(demo, preset("ct-bone"))
    built = []
    for name, camera in (("a", a), ("a", a), ("b", b), ("a", a)):
        image = renderer.render(camera, (64, 64))
        np.testing.assert_array_equal(image, alone[name])
        built.append("shade" in renderer.timings["tables_built"])
    assert built == [True, False, True, True]


@pytest.mark.parametrize("shading", [Shading(), SHADINGS["two lights, fractional shininess"],
                                     None], ids=["default", "two lights", "unshaded"])
@pytest.mark.parametrize("view", ["orbit", "skewed"])
def test_compositing_kernel_builds_what_the_tables_kernel_builds(runtime, demo, shading, view):
    """On CPUs the compositing kernel builds a frame's tables itself, its work-items sharing
    the work out before they composite (BUILD_TABLES): bit for bit the tables' own kernel's
    for the frame's shading frame and path length (an orbit's, a rotation over its zoom, and
    a skewed matrix's), and the shares' counters left at zero for the next frame."""
    import pyopencl as cl

    from shearwarp_cl import Camera, Renderer, preset
    from shearwarp_cl.composite import builds_tables

    if not builds_tables(runtime):
        pytest.skip("the compositing kernel builds the tables on CPU devices")
    orbit = Camera.orbit(30, 20, zoom=1.3)
    camera = orbit if view == "orbit" else Camera.from_matrix(
        orbit.matrix(demo.shape, demo.spacing, (64, 64)) @ np.diag([1.0, 1.25, 0.9, 1.0]))
    renderer = Renderer(demo, preset("ct-bone"), shading=shading)
    renderer.render(camera, (64, 64))
    runtime.queue.finish()
    assert renderer.timings["tables_built"] == (("correction",) if shading is None
                                                 else ("shade", "correction"))
    assert renderer.timings["tables_ms"] == 0.0  # no kernel of their own
    frame = renderer.last_view
    alone = DeviceTables(runtime, shading)
    build(runtime, alone, frame.normal_to_eye, frame.path_length)
    np.testing.assert_array_equal(renderer._tables.read_correction(), alone.read_correction())
    if shading is not None:
        for built, want in zip(renderer._tables.read(), alone.read()):
            np.testing.assert_array_equal(built, want)
    counters = np.ones(4, np.uint32)
    cl.enqueue_copy(runtime.queue, counters, renderer._compositor(frame.axis)._band_queue)
    np.testing.assert_array_equal(counters, 0)
