"""Numerics at the extremes: near-opaque and near-transparent classification, the steepest
shear, extreme value ranges, degenerate volumes, views on principal-axis boundaries, extreme
image sizes and zooms -- for the float32 kernels against the float64 goldens and, where a
closed form exists, against it. No NaN or Inf may reach an output, shear-warp or ray caster.

Error bounds (u = 2**-24, float32 unit roundoff)
------------------------------------------------
Shear-warp, compositing. Per slice the kernel computes ``acc += (1 - acc_a) * r * v`` in
float32. Against the float64 golden, which composites the same float32 classified voxels:

(i)   the add rounds ``acc``: at most ``u * V`` per slice (V = the largest channel value of the
      pixel's result; errors already in ``acc`` are damped by ``1 - alpha' <= 1``, never grown);
(ii)  the slice's bilinear weights are float32 (the golden's float64): the sample moves by at
      most ``u/2`` voxel per axis, changing ``v`` by at most ``u * max|v|``, times ``r <= p``:
      at most ``p * u * V`` per slice;
(iii) the relative rounding of each slice's term (``1 - acc_a``, ``* r``, ``* v``, the 4-tap
      blend, ``r`` stored as float32 and interpolated, shading's multiply-add) is at most
      ``16 u`` of the term, and the terms sum to the result: ``16 u * V`` in all;
(iv)  the opacity-correction table (``alpha'/alpha`` at 1025 nodes, linear in between) is off
      ``1 - (1 - a)**p`` by at most ``E_I(p)`` (absolute, per slice; :func:`table_error`
      computes it from the table: 0 for ``p = 1`` (the ratio is exactly 1), about 9.7e-7 for
      ``p = sqrt(3)``, worst just below ``a = 1`` where ``(1 - a)**p`` is not smooth, and
      about 1e-14 for ``a <= 1e-6``; the table is least accurate at moderate shears, up to
      1.7e-5 near ``p = 1.1``), times the colour/opacity ratio ``S <= max(D + S_spec)`` of the
      shading table (1 unshaded).

Warp: the 4-tap blend and the golden's cast to float32 add ``8 u * V``; the float32 inverse
warp puts the sample at most ``dpos = 4 u * sum(|inverse row| . (W - 1, H - 1, 1))`` pixels
off (both coordinates), which moves the blend by at most ``dpos * V`` (V bounds the step
between neighbouring intermediate pixels). Altogether, for ``n`` slices::

    |kernel - golden| <= (n (1 + p) u + 24 u + dpos) V + n E_I(p, alpha_max) S      (B_sw)

For n = 1000 slices of alpha = 1e-6 along an axis (p = 1, A = 1 - (1 - 1e-6)**1000 ~ 1e-3)
that is (2024 u + dpos) A ~ 1.2e-4 A = 1.2e-7; for a 10^3 cube of alpha = 1 on the body
diagonal at 24 x 24 px, (10 * 2.73 + 24) u + dpos + 10 * 9.7e-7 = 3.3e-5. The worst measured
errors are 1 to 3 orders of magnitude inside (each check prints its error and bound with
``pytest -s``).

Against the closed form: a ray that meets ``n`` slices, each sampled exactly at a voxel centre
of opacity ``alpha`` (or at equal voxels, whose blend is ``alpha``), accumulates
``A = 1 - (1 - alpha')**n`` with ``alpha' = 1 - (1 - alpha)**p``; the same B_sw without the
warp terms bounds the intermediate image's distance from it.

Ray caster. The same argument per sample (n_s samples of step h, correction
``1 - (1 - a)**h`` in float32 relative to a few u when computed without cancellation) gives::

    |kernel - golden| <= (n_s (1 + h) u + 32 u) V + 8 u L alpha (1 / h + 1)               (B_rc)

(L: the largest coordinate along the ray, whose float32 rounding moves the samples in the
fading shell one voxel thick at the ends). Elsewhere the ray caster is held to the project's
1e-3 (tests/test_raycast.py) and to finiteness.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from shearwarp_cl import classify

from shearwarp_cl import Camera, InputError, Renderer, Shading, TransferFunction, Volume, demo_volume, golden
from shearwarp_cl.composite import Compositor
from shearwarp_cl.tables import correction_table
from shearwarp_cl.golden import raycast_golden
from shearwarp_cl.shading import shade_table
from shearwarp_cl.warp import inverse_affine

U = 2.0 ** -24
SQRT3 = math.sqrt(3.0)
#: The body diagonal: the ray equally far from all three axes, path length sqrt(3) per slice.
DIAGONAL = (45.0, math.degrees(math.atan(1.0 / math.sqrt(2.0))))
#: The project's ray-caster-vs-golden tolerance (tests/test_raycast.py).
RAYCAST_TOLERANCE = 1e-3
#: The shear-warp tests' tolerance (tests/test_kernels.py): for the 4096^2 crop, where the
#: derived warp term (dpos = 7.7e-4 px) comes close to it anyway.
IMAGE_TOLERANCE = 1e-3


def note(group, case, error, bound):
    """One line per check for ``pytest -s``: the measured worst error against its bound."""
    print(f"[extremes] {group:<22} {case:<40} error {error:.3e}  bound {bound:.3e}")


# -- bounds ---------------------------------------------------------------------------------


_TABLE_ERRORS: dict = {}


def table_error(p: float, alpha_max: float = 1.0) -> float:
    """E_I(p, alpha_max): the largest |a * interp(ratio table)(a) - (1 - (1 - a)**p)| over
    ``a`` in ``[0, alpha_max]``, the table as stored (float32), evaluated in float64."""
    key = (p, alpha_max)
    if key not in _TABLE_ERRORS:
        ratio = correction_table(p).astype(np.float64)
        nodes = np.linspace(0.0, 1.0, ratio.size)
        a = np.linspace(0.0, alpha_max, 400001)
        if alpha_max == 1.0:  # the worst is in the last interval: sample it finely too
            a = np.concatenate([a, 1.0 - np.geomspace(1e-12, 2.0 / (ratio.size - 1), 20001)])
        with np.errstate(divide="ignore"):  # a = 1: log1p(-1) = -inf, and the formula gives 1
            exact = -np.expm1(p * np.log1p(-a))
        _TABLE_ERRORS[key] = float(np.abs(a * np.interp(a, nodes, ratio) - exact).max())
    return _TABLE_ERRORS[key]


def warp_position_error(view, size) -> float:
    """dpos: how far (pixels of the intermediate image, both coordinates) the float32 inverse
    warp may put a sample."""
    inv = inverse_affine(view.warp)
    width, height = size
    return sum(4 * U * (abs(inv[r, 0]) * (width - 1) + abs(inv[r, 1]) * (height - 1) + abs(inv[r, 2]))
               for r in (0, 1))


def shade_gain(view, shading) -> float:
    if shading is None:
        return 1.0
    diffuse, specular = shade_table(shading, view.normal_to_eye)
    return max(1.0, float((diffuse.astype(np.float64) + specular).max()))


def shear_warp_bound(view, size, reference, shading=None, alpha_max=1.0) -> float:
    """B_sw (module notes) for a frame of ``view`` at ``size`` whose golden is ``reference``."""
    n, p = view.counts[2], view.path_length
    scale = float(np.abs(reference[..., :4]).max())
    dpos = warp_position_error(view, size)
    return ((n * (1 + p) * U + 24 * U + dpos) * scale
            + n * table_error(p, alpha_max) * shade_gain(view, shading))


def raycast_bound(volume, step, scale, alpha) -> float:
    """B_rc (module notes): ``n_s`` from the diagonal of the padded box."""
    extent = float(np.linalg.norm(np.array(volume.shape, dtype=np.float64) + 2.0))
    n_samples = math.ceil(extent / step) + 1
    return (n_samples * (1 + step) * U + 32 * U) * scale + 8 * U * extent * alpha * (1 / step + 1)


# -- rendering helpers ----------------------------------------------------------------------


def along_z(scale, centre):
    """Index space -> image: (x, y) scaled about ``centre``, depth z: rays exactly along +z."""
    return Camera.from_matrix([[scale, 0, 0, centre[0]], [0, scale, 0, centre[1]],
                               [0, 0, 1, 0], [0, 0, 0, 1]])


def along_direction(d, scale, centre):
    """Rays along index-space direction ``(dx, dy, 1)``: u = s (x - dx z), v = s (y - dy z)."""
    dx, dy = d
    return Camera.from_matrix([[scale, 0, -scale * dx, centre[0]], [0, scale, -scale * dy, centre[1]],
                               [0, 0, 1, 0], [0, 0, 0, 1]])


def exact_diagonal(centre):
    """Rays exactly along (1, 1, 1): u = x - y, v = y - z, depth z. M^-1 e_w = (1, 1, 1)
    exactly, so the shears are exactly -1 and every slice is sampled at voxel centres; the
    three-way tie of the principal axis goes to x."""
    return Camera.from_matrix([[1, -1, 0, centre[0]], [0, 1, -1, centre[1]], [0, 0, 1, 0],
                               [0, 0, 0, 1]])


def shear_warp(volume, tf, camera, size, shading=None, vmin=0.0, rmax=1.0, background=(0, 0, 0, 0),
               **options):
    """Kernel image, golden image, ambiguity mask and the view, with the invariants checked."""
    renderer = Renderer(volume, tf, shading=shading, min_voxel_opacity=vmin, max_ray_opacity=rmax,
                        background=background, **options)
    image = renderer.render(camera, size)
    reference, ambiguous = golden.render(volume, tf, camera, size, shading=shading,
                                         min_voxel_opacity=vmin, max_ray_opacity=rmax,
                                         background=background, return_ambiguous=True)
    assert image.shape == reference.shape == (size[1], size[0], 4) and image.dtype == np.float32
    assert np.isfinite(image).all(), "NaN or Inf in a shear-warp image"
    assert np.isfinite(reference).all()
    assert ambiguous.mean() < 0.01
    return image, reference, ambiguous, renderer.last_view


def check_against_golden(group, case, image, reference, ambiguous, view, size, shading=None,
                         alpha_max=1.0):
    """Assert B_sw outside the termination-ambiguous pixels; returns (error, bound)."""
    bound = shear_warp_bound(view, size, reference, shading, alpha_max)
    difference = np.abs(image.astype(np.float64) - reference)
    difference[ambiguous] = 0.0
    error = float(difference.max())
    note(group, case, error, bound)
    assert error <= bound, (
        f"{case}: max difference {error:.3e} > bound {bound:.3e} at "
        f"{np.unravel_index(np.argmax(difference), difference.shape)}")
    assert image[..., 3].min() >= 0.0 and image[..., 3].max() <= 1.0
    return error, bound


def assert_shear_warp_matches(group, case, volume, tf, camera, size, shading=None, vmin=0.0,
                              rmax=1.0, background=(0, 0, 0, 0), alpha_max=1.0):
    image, reference, ambiguous, view = shear_warp(volume, tf, camera, size, shading, vmin, rmax,
                                                   background)
    check_against_golden(group, case, image, reference, ambiguous, view, size, shading, alpha_max)
    return image, reference, view


def raycast(volume, tf, camera, size, classification, shading=None, vmin=0.0, rmax=1.0, step=0.5,
            background=(0, 0, 0, 0)):
    renderer = Renderer(volume, tf, shading=shading, min_voxel_opacity=vmin, max_ray_opacity=rmax,
                        method="raycast", raycast_step=step, raycast_classification=classification,
                        background=background)
    image = renderer.render(camera, size)
    reference, ambiguous = raycast_golden(volume, tf, camera, size, shading=shading,
                                          min_voxel_opacity=vmin, max_ray_opacity=rmax, step=step,
                                          classification=classification, background=background,
                                          return_ambiguous=True)
    assert image.shape == (size[1], size[0], 4) and image.dtype == np.float32
    assert np.isfinite(reference).all()
    bad = ~np.isfinite(image)
    assert not bad.any(), (
        f"ray caster ({classification}) wrote {bad.sum()} non-finite values, first at "
        f"{tuple(int(i) for i in np.argwhere(bad)[0])}; the golden there is "
        f"{reference[tuple(np.argwhere(bad)[0][:2])]}")
    return image, reference, ambiguous


def assert_raycast_matches(group, case, volume, tf, camera, size, classification, shading=None,
                           vmin=0.0, rmax=1.0, step=0.5, tolerance=RAYCAST_TOLERANCE,
                           background=(0, 0, 0, 0)):
    image, reference, ambiguous = raycast(volume, tf, camera, size, classification, shading, vmin,
                                          rmax, step, background)
    if rmax >= 1.0:
        # The golden flags every ray that ends within 1e-5 of 1 (float32 may stop a sample
        # earlier), but what such a ray has left to add is below 1e-5: nothing to leave out.
        ambiguous = np.zeros_like(ambiguous)
    assert ambiguous.mean() < 0.01
    difference = np.abs(image.astype(np.float64) - reference)
    error = float(difference[~ambiguous].max()) if (~ambiguous).any() else 0.0
    note(group, f"{case} raycast-{classification}", error, tolerance)
    assert error <= tolerance, (
        f"{case} raycast-{classification}: max difference {error:.3e} > {tolerance:.3e} at "
        f"{np.unravel_index(difference.argmax(), difference.shape)}: kernel "
        f"{image[np.unravel_index(difference.argmax(), difference.shape)[:2]]}, golden "
        f"{reference[np.unravel_index(difference.argmax(), difference.shape)[:2]]}")
    assert image[..., 3].min() >= 0.0 and image[..., 3].max() <= 1.0 + 1e-6
    return image, reference


def intermediate(runtime, volume, tf, camera, size, rmax=1.0):
    """The compositing kernel's intermediate image (before the warp) and the view."""
    renderer = Renderer(volume, tf, shading=None, min_voxel_opacity=0.0, max_ray_opacity=rmax)
    view, _ = renderer.factorize(camera, size)
    compositor = Compositor(runtime, renderer.encoding(view.axis))
    image = compositor.read_intermediate(compositor.composite(view, max_ray_opacity=rmax))
    assert np.isfinite(image).all()
    return image.astype(np.float64), view


def accumulated(alpha, p, n):
    """1 - (1 - alpha')**n with alpha' = 1 - (1 - alpha)**p, float64 without cancellation."""
    alpha = np.float64(alpha)
    if alpha >= 1.0:
        return np.where(np.asarray(n) > 0, 1.0, 0.0)
    corrected = -np.expm1(p * np.log1p(-alpha))
    if corrected >= 1.0:
        return np.where(np.asarray(n) > 0, 1.0, 0.0)
    return -np.expm1(np.asarray(n, dtype=np.float64) * np.log1p(-corrected))


def constant(shape, alpha, gray=0.6):
    """A volume of ones and a transfer function giving every voxel ``alpha`` (stored as
    float32: ``alpha`` is rounded to float32 first) and colour ``gray``."""
    a = float(np.float32(alpha))
    return Volume(np.ones(shape, np.float32)), TransferFunction([(0.0, 0.0), (1.0, a)],
                                                               color=[(0.0, gray), (1.0, gray)])


# -- near-transparent: alpha 1e-6 per voxel over >= 1000 slices ------------------------------


ALPHA_SMALL = float(np.float32(1e-6))
GRAY = 0.6


@pytest.fixture(scope="module")
def rod():
    """1000 x 4 x 4 voxels (z, y, x) of opacity 1e-6, colour 0.6."""
    return constant((1000, 4, 4), ALPHA_SMALL, GRAY)


@pytest.fixture(scope="module")
def slanted_rod():
    """1200 x 3 x 5 voxels (z, y, x) of opacity 1e-6."""
    return constant((1200, 3, 5), ALPHA_SMALL, GRAY)


def test_transparent_along_long_axis_is_the_closed_form(runtime, rod):
    """Rays exactly along the 1000-voxel axis: every intermediate pixel over the 4 x 4 voxels
    meets n = 1000 slices at voxel centres (p = 1, the ratio table is exactly 1), so
    A = 1 - (1 - 1e-6)**1000 = 9.995e-4 and colour 0.6 A. Bound (module notes, no warp terms,
    E_I(1) = 0): (n (1 + p) + 24) u A = 2024 u A = 1.2e-4 A = 1.2e-7. The final image, where a
    pixel's four taps all lie on those pixels (u, v in [4, 16] at 4 px per voxel), is the
    same value: bound B_sw."""
    volume, tf = rod
    camera, size = along_z(4.0, (4.0, 4.0)), (24, 24)
    got, view = intermediate(runtime, volume, tf, camera, size)
    assert view.axis == 2 and view.shear == (0.0, 0.0) and view.path_length == 1.0
    n = 1000
    expected = float(accumulated(ALPHA_SMALL, 1.0, n))
    assert expected == pytest.approx(9.995e-4, rel=1e-4)
    bound = (n * 2 + 24) * U * expected
    error = max(np.abs(got[:4, :4, 1] - expected).max(), np.abs(got[:4, :4, 0] - GRAY * expected).max())
    note("transparent", "intermediate along z, n=1000", error, bound)
    assert error <= bound
    assert np.all(got[4:, :, :] == 0) and np.all(got[:, 4:, :] == 0)

    image, reference, view = assert_shear_warp_matches(
        "transparent", "render along z, n=1000", volume, tf, camera, size, alpha_max=ALPHA_SMALL)
    inside = image[4:17, 4:17]
    b = shear_warp_bound(view, size, reference, alpha_max=ALPHA_SMALL)
    error = float(np.abs(inside[..., 3] - expected).max())
    note("transparent", "render along z vs closed form", error, b)
    assert error <= b
    assert np.abs(inside[..., :3] - GRAY * expected).max() <= b


def test_transparent_slanted_over_1200_slices_is_the_closed_form(runtime, slanted_rod):
    """Rays along (0.001, 0.0005, 1) through 1200 x 3 x 5 voxels: path length
    p = sqrt(1 + 1.25e-6) per slice, and each slice is sampled between voxel centres (weights
    frac = 0.001 k mod 1). The intermediate pixels whose 1200 samples all fall inside the
    voxel-centre box blend equal voxels, so they are 1 - (1 - alpha')**1200 exactly in exact
    arithmetic; bound (n (1 + p) + 24) u A + n E_I(p, 1e-6) = 1.4e-4 A (E_I ~ 1e-14 here)."""
    volume, tf = slanted_rod
    camera, size = along_direction((1e-3, 5e-4), 4.0, (4.0, 4.0)), (28, 20)
    got, view = intermediate(runtime, volume, tf, camera, size)
    assert view.axis == 2 and view.counts == (5, 3, 1200)
    p, n = view.path_length, 1200
    ti, tj = view.slice_translation(np.arange(n))
    width, height = view.intermediate_size
    xs, ys = np.arange(width), np.arange(height)
    ok_x = np.all((xs[:, None] - ti[None] >= 0) & (xs[:, None] - ti[None] <= 4), axis=1)
    ok_y = np.all((ys[:, None] - tj[None] >= 0) & (ys[:, None] - tj[None] <= 2), axis=1)
    inside = ok_y[:, None] & ok_x[None, :]
    assert inside.sum() == 6  # x in {2, 3, 4}, y in {1, 2}
    expected = float(accumulated(ALPHA_SMALL, p, n))
    bound = (n * (1 + p) + 24) * U * expected + n * table_error(p, ALPHA_SMALL)
    error = max(np.abs(got[inside, 1] - expected).max(), np.abs(got[inside, 0] - GRAY * expected).max())
    note("transparent", "intermediate slanted, n=1200", error, bound)
    assert error <= bound
    assert_shear_warp_matches("transparent", "render slanted, n=1200", volume, tf, camera, size,
                              alpha_max=ALPHA_SMALL)


@pytest.mark.parametrize("view", [(3.0, 2.0), DIAGONAL, (90.0, 0.0)], ids=["3-2", "diagonal", "90-0"])
def test_transparent_rod_oblique_views_match_golden(rod, view):
    """The 1000-voxel rod seen obliquely (zoomed so its 4 x 4 cross-section is ~12 px): at
    (3, 2) deg the slices are still the 1000 along z (shears ~0.05: rays cross ~80 of them), on
    the diagonal and at (90, 0) they are the 4 along x. Bound B_sw with n = the view's slice
    count."""
    volume, tf = rod
    camera = Camera.orbit(*view, zoom=3.0 * 1000 / 32)
    assert_shear_warp_matches("transparent", f"rod orbit {view[0]:g},{view[1]:.4g}", volume, tf,
                              camera, (32, 32), alpha_max=ALPHA_SMALL)


def test_transparent_body_diagonal_is_the_closed_form(runtime):
    """40^3 voxels of opacity 1e-6 seen exactly along (1, 1, 1): shears exactly -1, path length
    sqrt(3), so intermediate pixel (X, Y) meets n(X, Y) slices (up to 40) at voxel centres and
    is 1 - (1 - alpha')**n(X, Y) with alpha' = 1 - (1 - 1e-6)**sqrt(3). Bound
    (n (1 + p) + 24) u A + n E_I(sqrt 3, 1e-6): 7.9e-6 A (+ 4e-13); the render: B_sw."""
    N = 40
    volume, tf = constant((N, N, N), ALPHA_SMALL, GRAY)
    camera, size = exact_diagonal((64.0, 64.0)), (128, 128)
    got, view = intermediate(runtime, volume, tf, camera, size)
    assert view.axis == 0 and view.shear == (-1.0, -1.0) and view.path_length == pytest.approx(SQRT3)
    p = view.path_length
    ti, tj = view.slice_translation(np.arange(N))
    width, height = view.intermediate_size
    X = np.arange(width)[:, None] - ti[None]   # [X, k]: voxel i sampled by column X in slice k
    Y = np.arange(height)[:, None] - tj[None]
    count = ((Y[:, None, :] >= 0) & (Y[:, None, :] <= N - 1)
             & (X[None, :, :] >= 0) & (X[None, :, :] <= N - 1)).sum(axis=2)
    assert count.max() == N
    expected = accumulated(ALPHA_SMALL, p, count)
    bound = (N * (1 + p) + 24) * U * expected + N * table_error(p, ALPHA_SMALL)
    error = np.abs(got[..., 1] - expected)
    note("transparent", "intermediate diagonal, n<=40", float(error.max()), float(bound.max()))
    assert np.all(error <= bound + 1e-300)
    assert np.all(np.abs(got[..., 0] - GRAY * expected) <= bound + 1e-300)
    assert_shear_warp_matches("transparent", "render diagonal 40^3", volume, tf, camera, size,
                              alpha_max=ALPHA_SMALL)


@pytest.mark.parametrize("classification", ["pre", "post"])
def test_transparent_rod_ray_caster(rod, classification):
    """The ray caster along the rod (step 1: about 1000 samples of alpha 1e-6, A ~ 1e-3):
    bound B_rc = (n_s (1 + h) + 32) u A + 8 u L alpha (1/h + 1) = 1.2e-4 A + 1e-9. A correction
    computed as 1 - 2**(h log2(1 - a)) in float32 loses 1 - a to cancellation (its float32
    spacing, 6e-8, is 6 % of a = 1e-6), which this bound does not allow."""
    volume, tf = rod
    camera, size = along_z(4.0, (4.0, 4.0)), (24, 24)
    image, reference, ambiguous = raycast(volume, tf, camera, size, classification, step=1.0)
    scale = float(np.abs(reference).max())
    bound = raycast_bound(volume, 1.0, scale, ALPHA_SMALL)
    error = float(np.abs(image.astype(np.float64) - reference).max())
    centre = (image[10, 10, 3], reference[10, 10, 3])
    note("transparent", f"rod along z raycast-{classification}", error, bound)
    assert error <= bound, (
        f"ray caster ({classification}), 1000 samples of alpha 1e-6: max difference {error:.3e} "
        f"> {bound:.3e}; centre pixel opacity {centre[0]:.7g}, golden {centre[1]:.7g} "
        f"(relative {centre[0] / centre[1] - 1:+.2%})")


@pytest.mark.parametrize("classification", ["pre", "post"])
def test_transparent_oblique_ray_caster_is_finite(rod, classification):
    volume, tf = rod
    camera = Camera.orbit(*DIAGONAL, zoom=3.0 * 1000 / 32)
    assert_raycast_matches("transparent", "rod diagonal", volume, tf, camera, (32, 32),
                           classification, step=1.0)


# -- near-opaque: alpha 1 - 1e-7 and exactly 1 ------------------------------------------------


OPAQUE = [float(np.float32(1 - 1e-7)), 1.0]
OPAQUE_THRESHOLD = classify.OPAQUE


@pytest.mark.parametrize("alpha", OPAQUE, ids=["1-1e-7", "1"])
@pytest.mark.parametrize("where", ["along-z", "diagonal"])
def test_opaque_intermediate_is_the_closed_form(runtime, alpha, where):
    """A 12^3 cube of opacity alpha -> 1: along z (p = 1, n = 12) and exactly along the body
    diagonal (p = sqrt 3, n(X, Y) <= 12), samples at voxel centres. A = 1 - (1 - alpha')**n is
    1 to double precision for n >= 1; bound (n (1 + p) + 24) u + n E_I(p): 2.9e-6 for p = 1,
    1.5e-5 for sqrt 3 (E_I(sqrt 3) = 9.7e-7, at a just below 1). Opacity stays in [0, 1], colour
    = 0.6 A."""
    N = 12
    volume, tf = constant((N, N, N), alpha, GRAY)
    if where == "along-z":
        camera = along_z(2.0, (4.0, 4.0))
    else:
        camera = exact_diagonal((20.0, 20.0))
    got, view = intermediate(runtime, volume, tf, camera, (40, 40))
    p = view.path_length
    ti, tj = view.slice_translation(np.arange(N))
    width, height = view.intermediate_size
    X = np.arange(width)[:, None] - ti[None]
    Y = np.arange(height)[:, None] - tj[None]
    count = ((Y[:, None, :] >= 0) & (Y[:, None, :] <= N - 1)
             & (X[None, :, :] >= 0) & (X[None, :, :] <= N - 1)).sum(axis=2)
    expected = accumulated(alpha, p, count)
    bound = (N * (1 + p) + 24) * U + N * table_error(p)
    error = float(np.abs(got[..., 1] - expected).max())
    note("opaque", f"intermediate {where} alpha={alpha:.9g}", error, bound)
    assert error <= bound
    assert np.abs(got[..., 0] - GRAY * expected).max() <= bound
    assert got[..., 1].min() >= 0.0 and got[..., 1].max() <= 1.0


@pytest.mark.parametrize("alpha", OPAQUE, ids=["1-1e-7", "1"])
@pytest.mark.parametrize("rmax", [1.0, 0.95])
@pytest.mark.parametrize("view", [(0.0, 0.0), (30.0, 20.0), DIAGONAL], ids=["0-0", "30-20", "diagonal"])
def test_opaque_renders_match_golden(alpha, rmax, view):
    """Shear-warp against the golden (bound B_sw), and both ray casters (1e-3); all finite,
    opacity within [0, 1]."""
    volume, tf = constant((10, 10, 10), alpha, GRAY)
    camera, size = Camera.orbit(*view), (24, 24)
    image, reference, _ = assert_shear_warp_matches(
        "opaque", f"{view[0]:g},{view[1]:.4g} alpha={alpha:.9g} rmax={rmax}", volume, tf, camera,
        size, rmax=rmax)
    assert reference[..., 3].max() >= rmax - 1e-6
    for classification in ("pre", "post"):
        assert_raycast_matches("opaque", f"{view[0]:g},{view[1]:.4g} alpha={alpha:.9g}", volume, tf,
                               camera, size, classification, rmax=rmax)


# -- the correction at the steepest shear: in [0, 1] and monotone ------------------------------


def test_correction_table_at_sqrt3_is_bounded_and_monotone():
    """alpha' = alpha * interp(ratio)(alpha) at path length sqrt(3) (the body diagonal): the
    product at the nodes lies in [0, 1] and strictly increases, and so does its exact-arithmetic
    interpolant (d/da of a * r_lin(a) = r_lin + a r_lin' > 0 on every interval); it is within
    E_I(sqrt 3) of 1 - (1 - a)**sqrt(3), E_I being below 1e-6 (a few e-8 on [0, 0.5])."""
    ratio = correction_table(SQRT3).astype(np.float64)
    nodes = np.linspace(0.0, 1.0, ratio.size)
    corrected = nodes * ratio
    assert corrected[0] == 0.0 and corrected[-1] == 1.0
    assert np.all(np.diff(corrected) > 0)
    fine = np.unique(np.concatenate([np.linspace(0, 1, 1_000_001), 1 - np.geomspace(1e-12, 1e-3, 10001)]))
    interpolated = fine * np.interp(fine, nodes, ratio)
    assert interpolated.min() >= 0.0 and interpolated.max() <= 1.0
    # monotone up to the float64 rounding of the product near 1 (2 ulp of 1 = 4.4e-16)
    assert np.all(np.diff(interpolated) >= -4.5e-16)
    e_i = table_error(SQRT3)
    note("correction", "E_I(sqrt3) over [0, 1]", e_i, 1e-6)
    note("correction", "E_I(sqrt3) over [0, 0.5]", table_error(SQRT3, 0.5), 1e-7)
    assert e_i < 1e-6 and table_error(SQRT3, 0.5) < 1e-7
    # p = 1: the stored ratio is exactly 1, the error only the float64 rounding of the formula
    assert np.all(correction_table(1.0) == 1.0) and table_error(1.0) < 1e-15


def test_kernel_correction_at_sqrt3_is_bounded_and_monotone(runtime):
    """The compositing kernel's alpha' for ~16,800 float32 alphas in [0, 1] (dense near 0 and
    1, every float32 just below 1 down to 1 - 2000 u): one slice along x seen exactly along
    (1, 1, 1), so intermediate pixel = alpha' of one voxel. In [0, 1]; 0 -> 0 and 1 -> 1;
    within E_I(sqrt 3) + 4 u of 1 - (1 - a)**sqrt 3; and monotone up to the rounding of two
    float32 evaluations of a * (r0 + f (r1 - r0)) (3 u each, 6 u alpha' in all): the exact
    interpolant is monotone, float32 rounding may step back by an ulp where alpha' is flat
    (near 1)."""
    alphas = np.unique(np.concatenate([
        np.linspace(0, 1, 4097), np.linspace(0.99, 1, 10001), 1 - np.arange(1, 2001) * U,
        np.arange(1, 200) * U, np.geomspace(1e-12, 1e-3, 300), 1 - np.geomspace(1e-7, 1e-2, 1000),
    ]).astype(np.float32))
    ny = 128
    nz = -(-alphas.size // ny)
    data = np.ones(nz * ny, np.float32)
    data[:alphas.size] = alphas
    volume = Volume(data.reshape(nz, ny, 1))
    tf = TransferFunction([(0.0, 0.0), (1.0, 1.0)])
    got, view = intermediate(runtime, volume, tf, exact_diagonal((4.0, 4.0)), (8, 8))
    assert view.axis == 0 and view.counts[2] == 1 and view.path_length == pytest.approx(SQRT3)
    corrected = got[:nz, :ny, 1].ravel()[:alphas.size]     # intermediate [j = z, i = y]
    assert np.array_equal(got[:nz, :ny, 0].ravel()[:alphas.size], corrected)
    a = alphas.astype(np.float64)
    exact = np.where(a < 1, -np.expm1(SQRT3 * np.log1p(-np.where(a < 1, a, 0.0))), 1.0)
    assert corrected.min() >= 0.0 and corrected.max() <= 1.0
    assert corrected[a == 0][0] == 0.0 and corrected[a == 1][0] == 1.0
    bound = table_error(SQRT3) + 4 * U
    error = float(np.abs(corrected - exact).max())
    note("correction", "kernel alpha' vs exact, sqrt3", error, bound)
    assert error <= bound
    step_back = float(np.max(corrected[:-1] - corrected[1:]))
    note("correction", "kernel alpha' largest step back", max(step_back, 0.0), 6 * U)
    assert np.all(corrected[1:] >= corrected[:-1] * (1 - 6 * U))


ALPHA_SWEEP = [0.0, 1e-7, 1e-6, 1e-4, 1e-3, 0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95,
               0.99, 0.999, 0.9999, 1 - 1e-5, 1 - 1e-6, float(np.float32(1 - 1e-7)), 1.0]


def test_rendered_sweep_at_the_body_diagonal_is_bounded_and_monotone():
    """A 6^3 cube of each alpha in a sweep over [0, 1] seen along the body diagonal (45,
    35.26...): each frame matches the golden (B_sw), lies in [0, 1], and the opacity of every
    pixel is monotone in alpha up to B_sw (two frames, each within B_sw of a monotone golden:
    the golden's own per-pixel opacity is monotone, checked exactly). The ray casters: finite,
    in [0, 1], monotone up to 1e-6."""
    size = (17, 17)
    camera = Camera.orbit(*DIAGONAL)
    frames, references, bounds, casts = [], [], [], {"pre": [], "post": []}
    for alpha in ALPHA_SWEEP:
        volume, tf = constant((6, 6, 6), alpha, GRAY)
        image, reference, ambiguous, view = shear_warp(volume, tf, camera, size)
        assert view.path_length == pytest.approx(SQRT3, abs=1e-6)
        bound = shear_warp_bound(view, size, reference)
        assert np.abs(image - reference.astype(np.float64)).max() <= bound
        assert image.min() >= 0.0 and image[..., 3].max() <= 1.0
        frames.append(image[..., 3].astype(np.float64))
        references.append(reference[..., 3].astype(np.float64))
        bounds.append(bound)
        for classification in casts:
            cast = Renderer(volume, tf, shading=None, min_voxel_opacity=0.0, max_ray_opacity=1.0,
                            method="raycast", raycast_classification=classification).render(camera, size)
            assert np.isfinite(cast).all() and cast.min() >= 0.0 and cast[..., 3].max() <= 1.0 + 1e-6
            casts[classification].append(cast[..., 3].astype(np.float64))
    frames, references = np.array(frames), np.array(references)
    # Monotone exactly but for early termination at OPAQUE = 1 - 2**-23 (max_ray_opacity=1 is
    # applied as that): a ray stopped there can lack at most 2**-23 of opacity.
    assert np.all(np.diff(references, axis=0) >= -(1.0 - OPAQUE_THRESHOLD))
    slack = np.array(bounds)[:-1, None, None] + np.array(bounds)[1:, None, None]
    worst = float(np.max(frames[:-1] - frames[1:]))
    note("correction", "rendered sweep largest step back", max(worst, 0.0), float(slack.min()))
    assert np.all(frames[1:] >= frames[:-1] - slack)
    assert frames[-1].max() == pytest.approx(1.0) and frames[0].max() == 0.0
    for classification, stack in casts.items():
        stack = np.array(stack)
        assert np.all(stack[1:] >= stack[:-1] - 1e-6), classification


# -- extreme value ranges ----------------------------------------------------------------------


def uint16_volume():
    rng = np.random.default_rng(65535)
    smooth = demo_volume(14).data.astype(np.float64)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    data = np.clip(smooth * 65535 + rng.normal(0, 2000, smooth.shape), 0, 65535).astype(np.uint16)
    data[0, 0, 0], data[-1, -1, -1], data[3, 4, 5] = 0, 65535, 65534
    return Volume(data)


UINT16_TF = TransferFunction([(0, 0.0), (1, 0.02), (30000, 0.1), (60000, 0.6), (65534, 0.9), (65535, 1.0)],
                             color=[(0, (1.0, 0.2, 0.1)), (32768, (0.9, 0.9, 0.5)), (65535, (0.1, 0.4, 1.0))])


def float_volume(kind):
    """A smooth field in [-1, 1] (the demo phantom) taken to extreme float32 ranges."""
    base = demo_volume(14).data.astype(np.float64)
    base = 2 * (base - base.min()) / (base.max() - base.min()) - 1
    if kind == "huge":       # +-1e30
        return Volume((base * 1e30).astype(np.float32)), TransferFunction(
            [(-1e30, 0.0), (-2e29, 0.05), (3e29, 0.6), (1e30, 0.95)],
            color=[(-1e30, (0.2, 0.3, 1.0)), (0.0, (1.0, 1.0, 1.0)), (1e30, (1.0, 0.3, 0.1))])
    if kind == "tiny":       # +-1e-30
        return Volume((base * 1e-30).astype(np.float32)), TransferFunction(
            [(-1e-30, 0.0), (-2e-31, 0.05), (3e-31, 0.6), (1e-30, 0.95)],
            color=[(-1e-30, (0.2, 0.3, 1.0)), (0.0, (1.0, 1.0, 1.0)), (1e-30, (1.0, 0.3, 0.1))])
    # mixed: +-1e30 where |base| > 0.5, +-1e-30-scale values elsewhere; both ends classify
    data = np.where(np.abs(base) > 0.5, base * 1e30, base * 2e-30).astype(np.float32)
    return Volume(data), TransferFunction(
        [(-1e30, 0.9), (-1e-28, 0.2), (-1e-30, 0.0), (1e-31, 0.0), (1e-30, 0.4), (1e-28, 0.1), (1e30, 0.7)],
        color=[(-1e30, (0.1, 0.2, 1.0)), (-1e-30, (0.4, 1.0, 0.4)), (1e-30, (1.0, 1.0, 0.2)),
               (1e30, (1.0, 0.2, 0.1))])


EXTREME_VOLUMES = ["uint16", "huge", "tiny", "mixed"]


def extreme(kind):
    return (uint16_volume(), UINT16_TF) if kind == "uint16" else float_volume(kind)


@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
@pytest.mark.parametrize("kind", EXTREME_VOLUMES)
def test_extreme_ranges_match_golden(kind, shading):
    """uint16 over 0..65535 with a transfer function over the whole range; float32 at +-1e30,
    +-1e-30 and both at once (negative values included): finite and within B_sw of the golden,
    at an oblique view and the body diagonal; the scene is not empty."""
    volume, tf = extreme(kind)
    for view in [(30.0, 20.0), DIAGONAL]:
        image, reference, _ = assert_shear_warp_matches(
            "ranges", f"{kind} {'shaded' if shading else 'unshaded'} {view[0]:g},{view[1]:.4g}",
            volume, tf, Camera.orbit(*view), (32, 32), shading=shading, rmax=0.95)
        assert reference[..., 3].max() > 0.2


@pytest.mark.parametrize("classification", ["pre", "post"])
@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
@pytest.mark.parametrize("kind", EXTREME_VOLUMES)
def test_extreme_ranges_ray_caster(kind, shading, classification):
    volume, tf = extreme(kind)
    assert_raycast_matches("ranges", f"{kind} {'shaded' if shading else 'unshaded'}", volume, tf,
                           Camera.orbit(30, 20), (32, 32), classification, shading=shading, rmax=0.95)


SCALES = {"2^100": 2.0 ** 100, "2^-100": 2.0 ** -100}


@pytest.mark.parametrize("method", ["shear-warp", "raycast-pre", "raycast-post"])
@pytest.mark.parametrize("scale", list(SCALES), ids=list(SCALES))
def test_shaded_image_is_invariant_to_the_data_scale(method, scale):
    """Multiplying the data and the transfer function's values by a power of two (2^100 ~
    1.3e30, 2^-100 ~ 7.9e-31: exact in float32 for this data, no overflow or underflow) changes
    neither the opacities (the interpolation sees the same ratios) nor any gradient's
    direction, so the shaded image must be the same; allowed: 1e-6. The golden oracle shares
    the normals, so only this comparison sees what happens to them."""
    s = SCALES[scale]
    data = demo_volume(14).data.astype(np.float32)
    points = [(-1000.0, 0.0), (0.0, 0.1), (300.0, 0.0), (900.0, 0.9)]
    colours = [(-1000.0, (0.9, 0.6, 0.5)), (400.0, (1.0, 1.0, 0.9)), (900.0, (0.5, 0.7, 1.0))]
    images = []
    for factor in (1.0, s):
        volume = Volume(data * np.float32(factor))
        assert np.array_equal(volume.data / np.float32(factor), data)
        tf = TransferFunction([(v * factor, a) for v, a in points], color=[(v * factor, c) for v, c in colours])
        options = {} if method == "shear-warp" else {"method": "raycast",
                                                     "raycast_classification": method.split("-")[1]}
        image = Renderer(volume, tf, shading=Shading(), min_voxel_opacity=0.0, max_ray_opacity=0.95,
                         **options).render(Camera.orbit(30, 20), (32, 32))
        images.append(image)
    reference, scaled = images
    assert np.isfinite(reference).all() and reference[..., 3].max() > 0.5
    bad = int((~np.isfinite(scaled)).sum())
    difference = float(np.nan_to_num(np.abs(scaled - reference), nan=np.inf).max())
    note("ranges", f"scale {scale} {method}", difference, 1e-6)
    assert bad == 0, f"{method}: data x {scale} gives {bad} non-finite values"
    assert difference <= 1e-6, f"{method}: data x {scale} changes the shaded image by {difference:.3g}"


# -- degenerate volumes ---------------------------------------------------------------------------


DEGENERATE_VIEWS = [(30.0, 20.0), (0.0, 0.0), (90.0, 0.0), (0.0, 90.0), DIAGONAL, (200.0, -50.0)]


CONSTANT_TF = TransferFunction([(0, 0.0), (1000, 0.6)],
                              color=[(0, (1.0, 0.5, 0.2)), (1000, (0.2, 0.5, 1.0))])


@pytest.mark.parametrize("method", ["shear-warp", "raycast-pre", "raycast-post"])
@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
def test_constant_volume_matches_golden(method, shading):
    """A constant 8^3 volume: every gradient is zero ("no normal" everywhere, so shading is
    ambient only), shaded and unshaded; shear-warp within B_sw, ray casters within 1e-3."""
    volume = Volume(np.full((8, 8, 8), 500, np.int16))
    for view in [(30.0, 20.0), DIAGONAL, (0.0, 0.0)]:
        case = f"constant {'shaded' if shading else 'unshaded'} {view[0]:g},{view[1]:.4g}"
        if method == "shear-warp":
            assert_shear_warp_matches("degenerate", case, volume, CONSTANT_TF, Camera.orbit(*view),
                                      (24, 24), shading=shading, rmax=0.95)
        else:
            assert_raycast_matches("degenerate", case, volume, CONSTANT_TF, Camera.orbit(*view),
                                   (24, 24), method.split("-")[1], shading=shading, rmax=0.95)


SPOT = (5, 3, 6)  # x, y, z of the single non-zero voxel


@pytest.mark.parametrize("shading", [None, Shading()], ids=["unshaded", "shaded"])
def test_single_voxel_is_where_the_matrix_puts_it(shading):
    """One voxel of opacity 0.8 in a 9 x 10 x 11 volume: the frame matches the golden, and its
    most opaque pixel lies within 1 px of M (x, y, z, 1) -- for shear-warp and both ray
    casters -- at oblique views, along the axes, on the body diagonal and for a general
    matrix."""
    data = np.zeros((9, 10, 11), np.float32)
    x, y, z = SPOT
    data[z, y, x] = 1.0
    volume = Volume(data)
    tf = TransferFunction([(0.0, 0.0), (1.0, 0.8)])
    size = (24, 24)
    general = np.array([[1.1, 0.3, -0.2, 3.0], [0.1, -0.9, 0.4, 14.0], [0.5, 0.2, 1.3, 0.0], [0, 0, 0, 1.0]])
    cameras = [Camera.orbit(*v) for v in DEGENERATE_VIEWS] + [Camera.from_matrix(general)]
    for camera in cameras:
        matrix = camera.matrix(volume.shape, volume.spacing, size)
        u, v = (matrix @ np.array([x, y, z, 1.0]))[:2]
        image, reference, _ = assert_shear_warp_matches("degenerate", f"single voxel {camera!r}"[:40], volume,
                                                        tf, camera, size, shading=shading)
        images = {"shear-warp": image}
        for classification in ("pre", "post"):
            images[f"raycast-{classification}"] = assert_raycast_matches(
                "degenerate", "single voxel", volume, tf, camera, size, classification, shading=shading)[0]
        for method, picture in images.items():
            row, column = np.unravel_index(np.argmax(picture[..., 3]), picture.shape[:2])
            distance = math.hypot(column - u, row - v)
            assert picture[..., 3].max() > 0.05, (method, camera)
            assert distance <= 1.0, (
                f"{method}, {camera!r}: brightest pixel ({column}, {row}), the voxel projects to "
                f"({u:.2f}, {v:.2f})")


FLAT_SHAPES = [(1, 1, 1), (1, 7, 7), (7, 1, 1), (7, 7, 1), (1, 6, 1), (6, 1, 6)]


@pytest.mark.parametrize("shape", FLAT_SHAPES, ids=["x".join(map(str, s)) for s in FLAT_SHAPES])
def test_flat_volumes_render(shape):
    """Volumes with one-voxel axes (z, y, x shapes 1x1x1, 1xNxN, Nx1x1, NxNx1, ...), unshaded,
    at oblique, axis and diagonal views: finite, shear-warp within B_sw of the golden, ray
    casters within 1e-3, and something visible. Shading needs a gradient, hence two voxels per
    axis: with Shading() these shapes must be refused with an InputError naming the shape
    (or, should the renderer one day support them, render finite)."""
    rng = np.random.default_rng(sum(shape))
    volume = Volume(rng.uniform(0.3, 1.0, shape).astype(np.float32))
    tf = TransferFunction([(0.0, 0.0), (1.0, 0.7)], color=[(0.0, (1.0, 0.4, 0.1)), (1.0, (0.2, 0.6, 1.0))])
    size = (20, 20)
    for view in DEGENERATE_VIEWS:
        camera = Camera.orbit(*view)
        case = f"{'x'.join(map(str, shape))} {view[0]:g},{view[1]:.4g}"
        _, reference, _ = assert_shear_warp_matches("degenerate", case, volume, tf, camera, size)
        assert reference[..., 3].max() > 0.05
        for classification in ("pre", "post"):
            assert_raycast_matches("degenerate", case, volume, tf, camera, size, classification)
    try:
        image = Renderer(volume, tf, shading=Shading()).render(Camera.orbit(30, 20), size)
    except InputError as error:
        assert str(shape) in str(error) or "shorter than 2" in str(error)
    else:
        assert np.isfinite(image).all()


# -- views on and next to principal-axis boundaries ------------------------------------------------


@pytest.fixture(scope="module")
def cube():
    return demo_volume(20)


CUBE_TF = TransferFunction([(-200, 0.0), (300, 0.3), (1000, 0.95)],
                           color=[(-200, (0.9, 0.6, 0.5)), (400, (1.0, 1.0, 0.9)), (1300, (0.5, 0.7, 1.0))])
AXIS_VIEWS = [(0.0, 0.0), (180.0, 0.0), (90.0, 0.0), (-90.0, 0.0), (0.0, 90.0), (0.0, -90.0)]


@pytest.mark.parametrize("view", AXIS_VIEWS, ids=[f"{a:g}-{e:g}" for a, e in AXIS_VIEWS])
def test_views_exactly_along_each_axis(cube, view):
    """Along +-x, +-y, +-z exactly (no shear; ray directions with exact zeros for the ray
    caster): shear-warp within B_sw, ray casters within 1e-3, all finite."""
    camera, size = Camera.orbit(*view), (40, 40)
    assert_shear_warp_matches("boundary", f"axis {view}", cube, CUBE_TF, camera, size,
                              shading=Shading(), vmin=0.05, rmax=0.95)
    for classification in ("pre", "post"):
        assert_raycast_matches("boundary", f"axis {view}", cube, CUBE_TF, camera, size, classification,
                               shading=Shading(), vmin=0.05, rmax=0.95)


BOUNDARIES = {
    "az45": [(45.0, 0.0), (45.0 - 1e-7, 0.0), (45.0 + 1e-7, 0.0)],
    "el45": [(0.0, 45.0), (0.0, 45.0 - 1e-7), (0.0, 45.0 + 1e-7)],
    "diagonal": [DIAGONAL, (45.0 - 1e-7, DIAGONAL[1] - 1e-7), (45.0 + 1e-7, DIAGONAL[1] - 1e-7),
                 (45.0 - 1e-7, DIAGONAL[1] + 1e-7), (45.0 + 1e-7, DIAGONAL[1] + 1e-7)],
    "az135": [(135.0, 0.0), (135.0 - 1e-7, 0.0), (135.0 + 1e-7, 0.0)],
}


@pytest.mark.parametrize("name", list(BOUNDARIES))
def test_views_on_and_next_to_axis_boundaries(cube, name):
    """On a boundary (a tie between two or three axes) and 1e-7 deg either side: each frame is
    finite and within B_sw of the golden (the ray casters: finite); the views either side use
    different principal axes; the frame exactly on the boundary equals the frame of a
    neighbour slicing the same way within the two frames' B_sw plus what the golden itself
    moves for a 1e-7 deg turn (no sample moves by more than 1e-7 deg x 40 px = 7e-8 px: 1e-6
    allowed); and the frames either side of the switch differ by about what a 1 deg turn
    changes, not more (as tests/test_render.py asks of the z/x switch)."""
    size = (40, 40)
    views = BOUNDARIES[name]
    frames = []
    for view in views:
        camera = Camera.orbit(*view)
        image, reference, ambiguous, shear_view = shear_warp(cube, CUBE_TF, camera, size, Shading(),
                                                             0.05, 0.95)
        _, bound = check_against_golden("boundary", f"{name} {view[0]:.9g},{view[1]:.9g}", image,
                                        reference, ambiguous, shear_view, size, Shading())
        frames.append((image.astype(np.float64), shear_view.axis, bound, ambiguous))
        for classification in ("pre", "post"):
            raycast(cube, CUBE_TF, camera, size, classification, Shading(), 0.05, 0.95)
    (exact, axis, exact_bound, exact_ambiguous), neighbours = frames[0], frames[1:]
    axes = [f[1] for f in neighbours]
    assert len(set(axes)) >= 2, f"{name}: the neighbours {views[1:]} all use axis {axes[0]}"
    same = [f for f in neighbours if f[1] == axis]
    assert same, f"{name}: no neighbour slices along the on-boundary frame's axis {axis}"
    for other, _, other_bound, other_ambiguous in same:
        gap = np.abs(exact - other)
        gap[exact_ambiguous | other_ambiguous] = 0.0
        allowed = exact_bound + other_bound + 1e-6
        note("boundary", f"{name} on vs same-axis neighbour", float(gap.max()), allowed)
        assert gap.max() <= allowed
    step = np.abs(exact - Renderer(cube, CUBE_TF, min_voxel_opacity=0.05, max_ray_opacity=0.95).render(
        Camera.orbit(views[0][0] - 1.0, views[0][1]), size)).mean()
    for i in range(len(neighbours)):
        for j in range(i + 1, len(neighbours)):
            if neighbours[i][1] != neighbours[j][1]:
                jump = np.abs(neighbours[i][0] - neighbours[j][0])
                note("boundary", f"{name} switch jump (mean)", float(jump.mean()), 2 * step + 1e-3)
                assert jump[..., 3].mean() < 0.01
                assert jump.mean() <= 2 * step + 1e-3


# -- image sizes and zoom ---------------------------------------------------------------------------


@pytest.mark.parametrize("view", [(30.0, 20.0), DIAGONAL, (0.0, 0.0)], ids=["30-20", "diagonal", "0-0"])
def test_one_pixel_image(cube, view):
    camera, size = Camera.orbit(*view), (1, 1)
    image, reference, _ = assert_shear_warp_matches("sizes", f"1x1 {view[0]:g},{view[1]:.4g}", cube,
                                                    CUBE_TF, camera, size, shading=Shading(),
                                                    vmin=0.05, rmax=0.95)
    assert reference[0, 0, 3] > 0.1
    for classification in ("pre", "post"):
        assert_raycast_matches("sizes", f"1x1 {view[0]:g},{view[1]:.4g}", cube, CUBE_TF, camera, size,
                               classification, shading=Shading(), vmin=0.05, rmax=0.95)


ZOOMS = [(1e-3, (33, 33)), (1e-3, (32, 32)), (1e3, (32, 32)), (1e3, (33, 21))]
ZOOM_IDS = [f"zoom{z:g}-{w}x{h}" for z, (w, h) in ZOOMS]


@pytest.mark.parametrize("zoom, size", ZOOMS, ids=ZOOM_IDS)
def test_extreme_zoom(cube, zoom, size):
    """Zoom 1e-3 (the whole volume inside one pixel: point sampling shows the one ray through
    the centre pixel when the image has one there, nothing otherwise) and 1e3 (a voxel is ~1500
    px): finite and within B_sw of the golden (dpos grows with the intermediate coordinates a
    pixel maps to: about 0.01 px at zoom 1e-3, where a pixel is ~1000 voxels)."""
    for view in [(30.0, 20.0), DIAGONAL]:
        camera = Camera.orbit(*view, zoom=zoom)
        image, reference, _ = assert_shear_warp_matches(
            "zoom", f"zoom {zoom:g} {size} {view[0]:g},{view[1]:.4g}", cube, CUBE_TF, camera, size,
            shading=Shading(), vmin=0.05, rmax=0.95)
        if zoom < 1:
            lit = np.argwhere(reference[..., 3] > 0)
            if size[0] % 2:
                assert [tuple(p) for p in lit] == [(size[1] // 2, size[0] // 2)]
                assert image[size[1] // 2, size[0] // 2, 3] > 0.5
            else:
                assert lit.size == 0
        else:
            assert reference[..., 3].max() > 0.0


@pytest.mark.parametrize("classification", ["pre", "post"])
@pytest.mark.parametrize("zoom, size", ZOOMS, ids=ZOOM_IDS)
def test_extreme_zoom_ray_caster(cube, zoom, size, classification):
    """The ray casters at zoom 1e-3 and 1e3: finite, within 1e-3 of the golden. At zoom 1e-3
    the centre ray of a 33 x 33 frame is the same ray as that of a 1 x 1 frame; both must agree
    with the golden."""
    for view in [(30.0, 20.0), DIAGONAL]:
        camera = Camera.orbit(*view, zoom=zoom)
        assert_raycast_matches("zoom", f"zoom {zoom:g} {size} {view[0]:g},{view[1]:.4g}", cube, CUBE_TF,
                               camera, size, classification, shading=Shading(), vmin=0.05, rmax=0.95)


LARGE = r"""
import json, resource, sys
import numpy as np
from shearwarp_cl import Camera, Renderer, TransferFunction, Volume

def peak():
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss if sys.platform == "darwin" else rss * 1024

volume = Volume(np.array([[[0.2, 1.0], [0.6, 0.9]], [[1.0, 0.4], [0.8, 0.1]]], np.float32))
tf = TransferFunction([(0.0, 0.0), (1.0, 0.9)], color=[(0.0, (1.0, 0.3, 0.1)), (1.0, (0.1, 0.5, 1.0))])
background = (0.2, 0.3, 0.4, 1.0)
side, u0, v0, crop = 4096, 1000, 3000, 48
# about 4 px per voxel, tilted: the footprint lies within [u0 + 13, u0 + 34) x [v0 + 10, v0 + 31)
linear = np.array([[4.0, 1.5, 1.0], [-1.0, 4.0, 1.5], [0.8, -0.6, 4.0]])
def matrix(du, dv):
    m = np.eye(4)
    m[:3, :3] = linear
    m[:3, 3] = (du + 20.0, dv + 18.0, 0.0)
    return m
big, small = Camera.from_matrix(matrix(u0, v0)), Camera.from_matrix(matrix(0, 0))
bg = np.array(background, np.float32)

def outside_deviation(image):
    # row bands, so that the checks themselves stay small next to the frame
    worst = 0.0
    for r0 in range(0, side, 256):
        band = image[r0:r0 + 256]
        d = np.abs(band - bg).max(axis=2)
        if r0 <= v0 < r0 + 256 or r0 < v0 + crop <= r0 + 256:
            rows = np.arange(r0, r0 + 256)
            inside = ((rows >= v0) & (rows < v0 + crop))[:, None] & \
                     ((np.arange(side) >= u0) & (np.arange(side) < u0 + crop))[None, :]
            d[inside] = 0.0
        worst = max(worst, float(d.max()))
    return worst

out = {"bytes": side * side * 16}
renderers = {"shear-warp": Renderer(volume, tf, shading=None, min_voxel_opacity=0.0, background=background)}
for c in ("pre", "post"):
    renderers["raycast-" + c] = Renderer(volume, tf, shading=None, min_voxel_opacity=0.0,
                                         background=background, method="raycast",
                                         raycast_classification=c)
for r in renderers.values():
    r.render(small, (8, 8))
base = peak()
for name, r in renderers.items():
    image = r.render(big, (side, side))
    grown = peak() - base
    window = image[v0:v0 + crop, u0:u0 + crop].copy()
    out[name] = {
        "finite": bool(all(np.isfinite(image[r0:r0 + 256]).all() for r0 in range(0, side, 256))),
        "outside_max_deviation": outside_deviation(image),
        "window_alpha_max": float(window[..., 3].max()),
        "crop_difference": float(np.abs(window - r.render(small, (crop, crop))).max()),
        "peak_delta": grown,
    }
    del image, window
full = renderers["shear-warp"].render(Camera.orbit(30, 20), (side, side))
out["orbit"] = {"finite": bool(all(np.isfinite(full[r0:r0 + 256]).all() for r0 in range(0, side, 256))),
                "alpha_max": float(full[..., 3].max()), "corner": full[0, 0].tolist(),
                "peak_delta": peak() - base}
del full
print(json.dumps(out))
"""


def test_4096_image_of_a_tiny_volume():
    """A 2^3 volume in a 4096 x 4096 frame (in a fresh process, to measure its memory): every
    method writes finite values, exactly the background wherever the volume is not, the same
    pixels as a 48 x 48 frame of the same view shifted to the origin (within the B_sw warp
    term for coordinates up to 4096, dpos = 7.7e-4 px, so 1e-3 allowed), and the peak
    resident memory grows by at most 2.5 output frames (one is the output itself; the ray
    caster's device buffer on a CPU device is a second)."""
    env = dict(os.environ)
    result = subprocess.run([sys.executable, "-c", LARGE], capture_output=True, text=True, timeout=300,
                            env=env, cwd=os.path.dirname(os.path.abspath(__file__)))
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    frame = out["bytes"]
    for name in ("shear-warp", "raycast-pre", "raycast-post"):
        r = out[name]
        note("sizes", f"4096^2 {name} crop vs 48^2", r["crop_difference"], IMAGE_TOLERANCE)
        note("sizes", f"4096^2 {name} peak RSS growth/frame", r["peak_delta"] / frame, 2.5)
        assert r["finite"], name
        assert r["outside_max_deviation"] == 0.0, (name, r)
        assert r["window_alpha_max"] > 0.5, (name, r)
        assert r["crop_difference"] <= IMAGE_TOLERANCE, (name, r)
        assert r["peak_delta"] <= 2.5 * frame, (
            f"{name}: peak memory grew by {r['peak_delta'] / 2**20:.0f} MiB for a "
            f"{frame / 2**20:.0f} MiB frame")
    orbit = out["orbit"]
    assert orbit["finite"] and orbit["alpha_max"] > 0.5
    assert orbit["peak_delta"] <= 2.5 * frame
