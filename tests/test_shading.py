"""Tests of shearwarp_cl.shading: gradients, octahedral normals, the shade table."""

import numpy as np
import pytest

from shearwarp_cl.errors import InputError
from shearwarp_cl.shading import (
    VIEW_DIRECTION,
    Light,
    Shading,
    gradient_magnitude,
    gradients,
    no_normal_code,
    normal_table,
    quantize_normals,
    shade_table,
)

BITS = (8, 10, 12, 14)


def _cells(bits):
    return 1 << (bits // 2)


def _angles(codes, normals, bits):
    """Angle (rad) between unit normals (N, 3) and the decoded codes."""
    decoded = normal_table(bits)[codes]
    return np.arccos(np.clip(np.einsum("ij,ij->i", decoded, normals), -1.0, 1.0))


def _test_normals(rng, count=200_000):
    """Unit normals (N, 3): random, the axes, both octahedron halves (z < 0 is the folded one),
    face centres (where the map stretches most), the equator and the folded square's edges."""
    parts = [rng.normal(size=(count, 3))]
    parts.append(np.vstack([np.eye(3), -np.eye(3)]))
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    parts.append(np.repeat(signs, 2500, 0) + rng.normal(scale=0.03, size=(20_000, 3)))
    t = rng.uniform(-1, 1, 20_000)
    e = rng.normal(scale=0.01, size=20_000)
    below = -rng.uniform(0.01, 1, 20_000)
    parts.append(np.stack([e, t, below], 1))            # folded half, near the square's edges
    parts.append(np.stack([t, e, below], 1))
    parts.append(np.stack([t, rng.uniform(-1, 1, 20_000), e], 1))  # the equator (the fold)
    n = np.vstack(parts)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# -- Light and Shading ---------------------------------------------------------------------------

def test_light_is_normalised():
    light = Light()
    d = np.array(light.direction)
    np.testing.assert_allclose(np.linalg.norm(d), 1.0)
    default = np.array([-0.4, -0.5, -0.77])
    np.testing.assert_allclose(d, default / np.linalg.norm(default))
    assert Light((0, 0, -5)).direction == (0.0, 0.0, -1.0)
    assert Light((0, 0, -5)) == Light((0, 0, -1))
    hash(Shading())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(direction=(0, 0, 0)), "zero vector"),
        (dict(direction=(1, 0)), "three finite"),
        (dict(direction=(1, np.nan, 0)), "three finite"),
        (dict(direction="up"), "three finite"),
        (dict(intensity=-1.0), "intensity"),
        (dict(intensity=np.inf), "intensity"),
    ],
)
def test_light_validation(kwargs, match):
    with pytest.raises(InputError, match=match):
        Light(**kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(ambient=-0.1), "ambient"),
        (dict(diffuse=np.nan), "diffuse"),
        (dict(specular=-1), "specular"),
        (dict(ambient="0.1"), "ambient"),
        (dict(shininess=0.5), "shininess"),
        (dict(lights=()), "at least one"),
        (dict(lights=((0, 0, -1),)), "not a Light"),
        (dict(lights=5), "sequence of Light"),
        (dict(two_sided="yes"), "two_sided"),
        (dict(normal_bits=9), "normal_bits"),
        (dict(normal_bits=16), "normal_bits"),
        (dict(normal_bits=14.0), "normal_bits"),
        (dict(normal_bits=True), "normal_bits"),
    ],
)
def test_shading_validation(kwargs, match):
    with pytest.raises(InputError, match=match):
        Shading(**kwargs)


def test_shading_accepts_list_and_single_light():
    s = Shading(lights=[Light(), Light((1, 0, 0))])
    assert isinstance(s.lights, tuple) and len(s.lights) == 2
    assert Shading(lights=Light()).lights == (Light(),)


# -- gradients -----------------------------------------------------------------------------------

def test_gradient_linear_ramp_anisotropic():
    dz, dy, dx = 2.0, 0.5, 0.75
    z, y, x = np.meshgrid(np.arange(5) * dz, np.arange(6) * dy, np.arange(7) * dx, indexing="ij")
    g = gradients((3.0 * x).astype(np.float32), (dz, dy, dx))
    assert g.shape == (3, 5, 6, 7) and g.dtype == np.float32
    np.testing.assert_allclose(g[0], 3.0, rtol=1e-5)       # component 0 is d/dx
    np.testing.assert_allclose(g[1:], 0.0, atol=1e-5)
    # A general linear field: exact everywhere (one-sided differences are exact for it too).
    g = gradients(3.0 * x - 2.0 * y + 5.0 * z, (dz, dy, dx))
    for comp, slope in enumerate((3.0, -2.0, 5.0)):
        np.testing.assert_allclose(g[comp], slope, rtol=1e-5)


def test_gradient_quadratic_interior_and_border():
    dz, dy, dx = 1.5, 1.0, 0.8
    z, y, x = np.meshgrid(np.arange(6) * dz, np.arange(5) * dy, np.arange(9) * dx, indexing="ij")
    f = x ** 2 + 0.5 * z ** 2
    g = gradients(f, (dz, dy, dx))
    # Central differences are exact for quadratics in the interior.
    np.testing.assert_allclose(g[0][:, :, 1:-1], 2 * x[:, :, 1:-1], rtol=1e-5)
    np.testing.assert_allclose(g[2][1:-1], z[1:-1], rtol=1e-5)
    # One-sided at the border, like np.gradient.
    np.testing.assert_allclose(g[0][:, :, 0], (f[:, :, 1] - f[:, :, 0]) / dx, rtol=1e-5)
    np.testing.assert_allclose(g[2][-1], (f[-1] - f[-2]) / dz, rtol=1e-5)


def test_gradient_matches_numpy_on_integer_data():
    data = np.random.default_rng(0).integers(-1000, 2000, (4, 5, 6)).astype(np.int16)
    spacing = (1.5, 0.9, 0.9)
    gz, gy, gx = np.gradient(data.astype(np.float64), *spacing)
    g = gradients(data, spacing)
    np.testing.assert_allclose(g, np.stack([gx, gy, gz]), rtol=1e-6, atol=1e-3)
    np.testing.assert_allclose(
        gradient_magnitude(g), np.sqrt(gx ** 2 + gy ** 2 + gz ** 2), rtol=1e-5
    )
    assert gradient_magnitude(g).dtype == np.float32


def test_gradient_along_a_single_voxel_axis_is_zero():
    data = np.arange(16, dtype=np.float32).reshape(4, 1, 4)
    g = gradients(data, (1.0, 1.0, 2.0))
    np.testing.assert_array_equal(g[1], 0.0)
    np.testing.assert_allclose(g[0], 0.5)   # 1 per voxel along x, 2 mm apart
    np.testing.assert_allclose(g[2], 4.0)


@pytest.mark.parametrize(
    "data, spacing, match",
    [
        (np.zeros((4, 4)), (1, 1, 1), "3-D"),
        (np.zeros((3, 3, 3)), (1, 1), "spacing"),
        (np.zeros((3, 3, 3)), (1, 0, 1), "spacing"),
        (np.zeros((3, 3, 3)), (1, np.nan, 1), "spacing"),
        (np.full((3, 3, 3), np.nan), (1, 1, 1), "NaN"),
        (np.zeros((3, 3, 3), bool), (1, 1, 1), "real-valued"),
        ([[[1.0]]], (1, 1, 1), "NumPy array"),
    ],
)
def test_gradient_validation(data, spacing, match):
    with pytest.raises(InputError, match=match):
        gradients(data, spacing)


def test_gradient_magnitude_validation():
    with pytest.raises(InputError, match=r"\(3, \.\.\.\)"):
        gradient_magnitude(np.zeros((2, 4, 4), np.float32))
    with pytest.raises(InputError, match="floating"):
        gradient_magnitude(np.zeros((3, 4), np.int32))


# -- octahedral normals --------------------------------------------------------------------------

@pytest.mark.parametrize("bits", BITS)
def test_normal_table(bits):
    p = _cells(bits)
    t = normal_table(bits)
    assert t.shape == (p * p + 1, 3) and t.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(t[:-1], axis=1), 1.0, rtol=1e-12)
    np.testing.assert_array_equal(t[-1], 0.0)
    assert no_normal_code(bits) == p * p
    # Every cell centre is its own code, in both encoders (n = -g, so pass g = -centre).
    for precise in (False, True):
        codes = quantize_normals(-t[:-1].T.astype(np.float32), bits, precise=precise)
        np.testing.assert_array_equal(codes, np.arange(p * p))


@pytest.mark.parametrize("bits", BITS)
def test_quantisation_error_bound(bits):
    """The floor encoder is within 3√2/P rad (max stretch 3 × half cell diagonal √2/P); the
    nearest-centre encoder within about 2√2/P (deep hole of the hexagonal lattice the centres
    form at the face centres) and never worse than the floor encoder."""
    p = _cells(bits)
    n = _test_normals(np.random.default_rng(bits))
    g = (-n.T * 7.5).astype(np.float32)              # any positive scale: n = -g / |g|
    coarse = _angles(quantize_normals(g, bits, precise=False), n, bits)
    fine = _angles(quantize_normals(g, bits), n, bits)
    assert coarse.max() <= 3 * np.sqrt(2) / p * (1 + 1e-5)
    assert fine.max() <= 2 * np.sqrt(2) / p * 1.01
    # Near-ties between candidate centres are decided in float32: a few µrad either way.
    assert np.all(fine <= coarse + 2e-5)
    # The bounds are tight: the test set reaches close to them.
    assert coarse.max() > 0.95 * 3 * np.sqrt(2) / p
    assert fine.max() > 0.95 * 2 * np.sqrt(2) / p
    if bits == 14:
        assert np.degrees(fine.max()) < 1.3


def test_axes_and_sign_convention():
    # Density increasing along +x has its normal toward -x (out of the dense side).
    axes = np.vstack([np.eye(3), -np.eye(3)])
    codes = quantize_normals(axes.T.astype(np.float32), 14)
    decoded = normal_table(14)[codes]
    np.testing.assert_allclose(decoded, -axes, atol=np.sin(np.radians(1.3)))
    # A ball, dense in the middle: normals point outward.
    z, y, x = np.mgrid[-8:9, -8:9, -8:9].astype(np.float32)
    ball = np.exp(-(x ** 2 + y ** 2 + z ** 2) / 20.0)
    codes = quantize_normals(gradients(ball, (1, 1, 1)), 14)
    n = normal_table(14)[codes[8, 8, 13]]            # on the +x side of the centre
    assert n[0] > 0.999


def test_no_normal_code():
    g = np.zeros((3, 2, 3, 4), np.float32)
    g[:, 0, 0, 0] = (1.0, 2.0, 3.0)
    g[:, 1, 2, 3] = (1e-8, 0.0, 0.0)                  # below 1e-6 of the volume's max |g|
    g[:, 1, 1, 1] = (1e-5, 0.0, 0.0)                  # above it: a real (if weak) direction
    for precise in (False, True):
        codes = quantize_normals(g, 12, precise=precise)
        assert codes.dtype == np.uint16 and codes.shape == (2, 3, 4)
        none = no_normal_code(12)
        assert codes[1, 2, 3] == none and codes[0, 1, 1] == none
        assert codes[0, 0, 0] != none and codes[1, 1, 1] != none
        assert np.count_nonzero(codes == none) == codes.size - 2
        np.testing.assert_array_equal(
            quantize_normals(g, 12, precise=precise, magnitude=gradient_magnitude(g)), codes
        )
    assert np.all(quantize_normals(np.zeros((3, 4, 4, 4), np.float32), 8) == no_normal_code(8))


def test_quantize_normals_chunking_and_dtypes():
    from shearwarp_cl import shading

    g = np.random.default_rng(4).normal(size=(3, 3, 50, 40))
    whole = quantize_normals(g, 14)
    old = shading._CHUNK
    try:
        shading._CHUNK = 1000                        # many uneven chunks
        np.testing.assert_array_equal(quantize_normals(g, 14), whole)
    finally:
        shading._CHUNK = old
    np.testing.assert_array_equal(quantize_normals(g.astype(np.float32), 14), whole)
    assert quantize_normals(np.zeros((3, 0, 2, 2), np.float32), 14).shape == (0, 2, 2)


def test_quantize_normals_validation():
    g = np.zeros((3, 2, 2, 2), np.float32)
    with pytest.raises(InputError, match="normal_bits"):
        quantize_normals(g, 13)
    with pytest.raises(InputError, match=r"\(3, \.\.\.\)"):
        quantize_normals(np.zeros((2, 2, 2)), 14)
    with pytest.raises(InputError, match="magnitude"):
        quantize_normals(g, 14, magnitude=np.zeros((2, 2)))
    bad = g.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        quantize_normals(bad, 14)


# -- shade table ---------------------------------------------------------------------------------

def _rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _direct_phong(normals, shading, m):
    """Per-voxel Phong in float64, straight from the definition."""
    v = np.array(VIEW_DIRECTION)
    d = np.full(len(normals), shading.ambient)
    s = np.zeros(len(normals))
    for i, n in enumerate(normals):
        ne = m @ n
        ne = ne / np.linalg.norm(ne)
        for light in shading.lights:
            l = np.array(light.direction)
            h = l + v
            h = h / np.linalg.norm(h) if np.linalg.norm(h) > 1e-12 else np.zeros(3)
            nl, nh = ne @ l, ne @ h
            if shading.two_sided:
                nl, nh = abs(nl), abs(nh)
            d[i] += shading.diffuse * light.intensity * max(0.0, nl)
            s[i] += shading.specular * light.intensity * max(0.0, nh) ** shading.shininess
    return d, s


@pytest.mark.parametrize(
    "shading",
    [
        Shading(),
        Shading(normal_bits=8, shininess=7.5),
        Shading(two_sided=True, normal_bits=12),
        Shading(
            ambient=0.1, diffuse=0.6, specular=0.5, shininess=33,
            lights=(Light(), Light((1, 0, -0.2), 0.5), Light((0, 1, 0.3), 0.25)),
        ),
        Shading(lights=(Light((0, 0, 1)), Light((0.3, -0.2, -1))), two_sided=True),
        Shading(specular=0.0),
    ],
    ids=["default", "8bit-fractional", "two-sided", "three-lights", "light-behind", "no-spec"],
)
def test_shade_table_matches_direct_phong(shading):
    rng = np.random.default_rng(11)
    p = _cells(shading.normal_bits)
    codes = np.concatenate([rng.integers(0, p * p, 400), [0, p * p - 1]])
    normals = normal_table(shading.normal_bits)[codes]
    for m in (_rotation(rng), _rotation(rng) @ np.diag([1.0, 0.4, 2.5])):   # not orthonormal
        diffuse, specular = shade_table(shading, m)
        assert diffuse.shape == specular.shape == (p * p + 1,)
        assert diffuse.dtype == specular.dtype == np.float32
        d, s = _direct_phong(normals, shading, m)
        np.testing.assert_allclose(diffuse[codes], d, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(specular[codes], s, rtol=1e-6, atol=1e-7)
        assert diffuse[-1] == np.float32(shading.ambient) and specular[-1] == 0.0


def test_shade_table_facing_and_two_sided():
    # Identity view, headlight: a normal toward the viewer is fully lit, away from it unlit.
    s = Shading(ambient=0.1, diffuse=0.7, specular=0.2, lights=(Light((0, 0, -1)),))
    bits = s.normal_bits
    toward, away = quantize_normals(np.array([[0, 0], [0, 0], [1.0, -1.0]], np.float32), bits)
    d, sp = shade_table(s, np.eye(3))
    # (Not exact: the code's cell centre is a fraction of a degree off the axis.)
    np.testing.assert_allclose([d[toward], sp[toward]], [0.8, 0.2], rtol=3e-3)
    np.testing.assert_allclose([d[away], sp[away]], [0.1, 0.0], atol=1e-7)
    d2, sp2 = shade_table(Shading(ambient=0.1, diffuse=0.7, specular=0.2, two_sided=True,
                                  lights=(Light((0, 0, -1)),)), np.eye(3))
    np.testing.assert_allclose([d2[away], sp2[away]], [d2[toward], sp2[toward]], rtol=1e-6)


def test_shade_table_lights_add():
    a, b = Light((-1, -1, -1), 0.6), Light((1, 0.2, -1), 0.3)
    base = dict(ambient=0.2, diffuse=0.5, specular=0.4)
    m = _rotation(np.random.default_rng(2))
    da, sa = shade_table(Shading(lights=(a,), **base), m)
    db, sb = shade_table(Shading(lights=(b,), **base), m)
    dab, sab = shade_table(Shading(lights=(a, b), **base), m)
    np.testing.assert_allclose(dab, da + db - 0.2, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(sab, sa + sb, rtol=1e-6, atol=1e-6)


def test_shade_table_validation():
    with pytest.raises(InputError, match="Shading"):
        shade_table({"ambient": 0.1}, np.eye(3))
    with pytest.raises(InputError, match="3x3"):
        shade_table(Shading(), np.eye(4))
    with pytest.raises(InputError, match="3x3"):
        shade_table(Shading(), np.full((3, 3), np.nan))
    with pytest.raises(InputError, match="singular"):
        shade_table(Shading(), np.diag([1.0, 1.0, 0.0]))
