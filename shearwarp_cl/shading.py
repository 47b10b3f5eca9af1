"""Gradients, quantised normals and the per-frame shading lookup table.

Shear-warp shades through a table (Lacroute & Levoy 1994, after VolPack): each voxel stores a
quantised normal *code* once per volume; each frame computes, for every code, a diffuse factor
``D`` and a specular term ``S`` from the lights and the view, and a voxel's shaded colour is
``base_color * D[code] + S[code]``. Building the 14-bit table takes about 0.2 ms; the volume is
never reshaded.

Conventions
-----------
* Volumes are [z, y, x] with spacing (dz, dy, dx) in mm. Gradients are in data units per mm and
  are returned with components in the order (gx, gy, gz).
* A voxel's normal is ``n = -∇f / |∇f|``: it points from dense toward less dense material, i.e.
  out of a surface.
* Eye space: x to the right (image column), y **down** (image row, row 0 at the top), z away from
  the viewer. The viewer direction is ``V = (0, 0, -1)``. A light direction is the unit vector
  from the surface toward the light, in eye space.

Normal codes
------------
Normals are quantised with the octahedral map (Meyer et al. 2010; Cigolle et al. 2014): the unit
sphere is projected onto the octahedron ``|x| + |y| + |z| = 1``, the lower half is folded over the
upper, and the resulting square [-1, 1]² is divided into ``P × P`` cells with
``P = 2**(normal_bits // 2)``. ``code = iu * P + iv``; codes ``0 .. P*P - 1`` are directions (the
cell centres, see :func:`normal_table`) and ``P*P`` means "no normal" (zero gradient).

Quantisation error: the map from the square to the sphere stretches lengths by at most 3 (at the
octahedron's face centres, along the face diagonal: ``|da/dp| ≤ √3`` and ``|a| ≥ 1/√3``), and the
fold is an isometry of the square, so a point at most a half cell diagonal ``√2 / P`` from its
cell centre is at most ``3√2 / P`` radians from it (1.90° for 14 bits). The default nearest-centre
encoding (``precise=True``) picks the best of the four surrounding centres; near the face centres
the centres form a hexagonal lattice of spacing ``2√6 / P`` on the sphere, so its error is about
``2√2 / P`` (1.27° for 14 bits). No 14-bit code can do better than about 0.9°: covering the
sphere with 16384 caps needs a cap radius of ``arccos(1 - 2/16384)``.
"""

from __future__ import annotations

import functools
import numbers
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .volume import validate_spacing

__all__ = [
    "Light",
    "Shading",
    "gradients",
    "gradient_magnitude",
    "quantize_normals",
    "normal_table",
    "no_normal_code",
    "shade_table",
    "VIEW_DIRECTION",
]

#: Direction toward the viewer in eye space (z points away from the viewer).
VIEW_DIRECTION = (0.0, 0.0, -1.0)

_NORMAL_BITS = (8, 10, 12, 14)

# Gradients with |g| <= _NO_NORMAL_REL * max|g| get the "no normal" code: their direction is
# noise (or undefined), and shading them as if they had one makes flat regions speckle.
_NO_NORMAL_REL = 1e-6

# Voxels per chunk in normal quantisation. Small on purpose: each float32 temporary is then
# 64 KiB, below glibc's mmap threshold (128 KiB), so it is recycled from the heap and stays in
# cache instead of being page-faulted in afresh for every operation (measured 3x faster than
# 1-M-voxel chunks); the per-chunk Python overhead is a few ns a voxel.
_CHUNK = 1 << 14


def _real(x):
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _check_coefficient(name, value, minimum=0.0):
    if not _real(value) or not np.isfinite(value) or value < minimum:
        raise InputError(
            f"{name}: must be a finite real number >= {minimum:g}, got {value!r}"
        )
    return float(value)


@dataclass(frozen=True)
class Light:
    """A directional light.

    Parameters
    ----------
    direction : (3,) sequence of float
        Eye-space vector from the surface toward the light (x right, y down, z away from the
        viewer); normalised on construction. The default lights from the upper left, in front.
    intensity : float
        Non-negative scale of the light's diffuse and specular contributions.
    """

    direction: tuple = (-0.4, -0.5, -0.77)
    intensity: float = 1.0

    def __post_init__(self):
        try:
            d = np.asarray(self.direction, dtype=np.float64)
        except (TypeError, ValueError):
            d = None
        if d is None or d.shape != (3,) or not np.all(np.isfinite(d)):
            raise InputError(
                f"Light.direction: expected three finite numbers (x, y, z) in eye space, "
                f"got {self.direction!r}"
            )
        norm = float(np.sqrt(d @ d))
        if norm < 1e-12:
            raise InputError(
                "Light.direction: is the zero vector; give the direction toward the light, "
                "e.g. (0, 0, -1) for a headlight"
            )
        object.__setattr__(self, "direction", tuple((d / norm).tolist()))
        object.__setattr__(self, "intensity", _check_coefficient("Light.intensity", self.intensity))


@dataclass(frozen=True)
class Shading:
    """Phong shading parameters (evaluated per normal code by :func:`shade_table`).

    Parameters
    ----------
    ambient, diffuse, specular : float
        Non-negative coefficients. A voxel's colour is
        ``base * (ambient + diffuse * Σ I·max(0, n·L)) + specular * Σ I·max(0, n·H)^shininess``.
    shininess : float
        Phong exponent, >= 1.
    lights : tuple of Light
        At least one light.
    two_sided : bool
        Use ``|n·L|`` and ``|n·H|``: surfaces lit from both sides, for data whose normal sign is
        arbitrary (e.g. thin shells seen from inside).
    normal_bits : {8, 10, 12, 14}
        Bits of the normal code; ``normal_bits // 2`` per octahedral coordinate.
    """

    ambient: float = 0.15
    diffuse: float = 0.75
    specular: float = 0.3
    shininess: float = 20.0
    lights: tuple = field(default_factory=lambda: (Light(),))
    two_sided: bool = False
    normal_bits: int = 14

    def __post_init__(self):
        for name in ("ambient", "diffuse", "specular"):
            object.__setattr__(
                self, name, _check_coefficient(f"Shading.{name}", getattr(self, name))
            )
        object.__setattr__(
            self, "shininess", _check_coefficient("Shading.shininess", self.shininess, 1.0)
        )
        lights = self.lights
        if isinstance(lights, Light):
            lights = (lights,)
        try:
            lights = tuple(lights)
        except TypeError:
            raise InputError(
                f"Shading.lights: expected a sequence of Light, got {type(self.lights).__name__}"
            ) from None
        if len(lights) == 0:
            raise InputError("Shading.lights: needs at least one Light; e.g. lights=(Light(),)")
        for i, light in enumerate(lights):
            if not isinstance(light, Light):
                raise InputError(
                    f"Shading.lights: item {i} is {type(light).__name__}, not a Light; "
                    f"wrap directions as Light(direction=...)"
                )
        object.__setattr__(self, "lights", lights)
        if not isinstance(self.two_sided, (bool, np.bool_)):
            raise InputError(f"Shading.two_sided: must be True or False, got {self.two_sided!r}")
        object.__setattr__(self, "two_sided", bool(self.two_sided))
        _check_bits(self.normal_bits, "Shading.normal_bits")


def _check_bits(normal_bits, name="normal_bits"):
    if (
        not isinstance(normal_bits, numbers.Integral)
        or isinstance(normal_bits, bool)
        or int(normal_bits) not in _NORMAL_BITS
    ):
        raise InputError(f"{name}: must be one of {_NORMAL_BITS}, got {normal_bits!r}")
    return int(normal_bits)


# -- gradients --------------------------------------------------------------------------------


def gradients(data, spacing):
    """Gradient of a volume in data units per mm.

    Central differences divided by the spacing in the interior, one-sided differences at the
    borders (:func:`numpy.gradient`, ``edge_order=1``), evaluated in float32.

    Parameters
    ----------
    data : (nz, ny, nx) ndarray, real
        The volume, indexed [z, y, x]. Along an axis of a single voxel the gradient is 0.
    spacing : (3,) sequence of float
        Voxel spacing (dz, dy, dx) in mm.

    Returns
    -------
    g : (3, nz, ny, nx) float32 ndarray
        ``g[0] = ∂f/∂x``, ``g[1] = ∂f/∂y``, ``g[2] = ∂f/∂z`` (component order x, y, z).

    Notes
    -----
    Memory: one float32 copy of the data (none if it is float32 already) plus one axis at a time;
    no float64 copy of the volume is made.
    """
    if not isinstance(data, np.ndarray):
        raise InputError(f"data: expected a NumPy array, got {type(data).__name__}")
    if data.ndim != 3:
        raise InputError(f"data: expected a 3-D volume [z, y, x], got shape {data.shape}")
    if not (np.issubdtype(data.dtype, np.integer) or np.issubdtype(data.dtype, np.floating)):
        raise InputError(
            f"data: dtype {data.dtype} is not real-valued; convert it, e.g. data.astype(np.float32)"
        )
    s = validate_spacing(spacing)
    f = data.astype(np.float32, copy=False)
    if np.issubdtype(data.dtype, np.floating) and not np.all(np.isfinite(f)):
        raise InputError("data: contains NaN or Inf (or values beyond float32); replace them first")
    g = np.empty((3,) + data.shape, dtype=np.float32)
    # One axis at a time: (component, array axis, spacing). np.gradient keeps float32 for float32
    # input, so the peak temporary is a single float32 volume.
    for comp, axis, h in ((0, 2, s[2]), (1, 1, s[1]), (2, 0, s[0])):
        if data.shape[axis] < 2:
            g[comp] = 0.0  # a single voxel along this axis: no change along it to measure
        else:
            g[comp] = np.gradient(f, float(h), axis=axis)
    return g


def gradient_magnitude(g):
    """Euclidean norm of a gradient field.

    Parameters
    ----------
    g : (3, ...) float ndarray
        Gradient components, as returned by :func:`gradients`.

    Returns
    -------
    m : float32 ndarray, shape ``g.shape[1:]``
        ``sqrt(gx² + gy² + gz²)`` in the gradient's units (data units per mm).
    """
    g = _check_g(g)
    m = np.square(g[0], dtype=np.float32)
    tmp = np.empty_like(m)
    for c in (1, 2):
        np.square(g[c], out=tmp, dtype=np.float32)
        m += tmp
    np.sqrt(m, out=m)
    return m


def _check_g(g):
    if not isinstance(g, np.ndarray) or not np.issubdtype(g.dtype, np.floating):
        raise InputError("g: expected a floating-point NumPy array of gradient components")
    if g.ndim < 1 or g.shape[0] != 3:
        raise InputError(
            f"g: expected shape (3, ...) with components (gx, gy, gz) first, got {g.shape}; "
            f"use shading.gradients(data, spacing)"
        )
    return g


# -- normal quantisation ----------------------------------------------------------------------


def no_normal_code(normal_bits):
    """The code reserved for "no normal" (zero gradient): ``P*P`` with ``P = 2**(bits // 2)``."""
    p = 1 << (_check_bits(normal_bits) // 2)
    return p * p


def _fold(x, y, lower):
    """Octahedral fold of the lower hemisphere: (x, y) -> ((1-|y|)·sgn x, (1-|x|)·sgn y) there.

    The map is the reflection across |x| + |y| = 1 within each quadrant, hence its own inverse
    (used by encode and decode) and an isometry of the square. The sign of a zero coordinate does
    not matter: the square's edges are identified mirror-wise, so (a, ±1) and (-a, ±1) are the
    same direction, and their cells are equally far from it.
    """
    fx = np.copysign(1.0 - np.abs(y), x)
    fy = np.copysign(1.0 - np.abs(x), y)
    return np.where(lower, fx, x), np.where(lower, fy, y)


@functools.lru_cache(maxsize=None)
def _normal_table(bits):
    p = 1 << (bits // 2)
    centres = (2.0 * (np.arange(p) + 0.5) / p) - 1.0
    pu, pv = np.meshgrid(centres, centres, indexing="ij")  # code = iu * P + iv
    pu, pv = pu.ravel(), pv.ravel()
    z = 1.0 - np.abs(pu) - np.abs(pv)
    x, y = _fold(pu, pv, z < 0)
    table = np.zeros((p * p + 1, 3))
    table[:-1, 0], table[:-1, 1], table[:-1, 2] = x, y, z
    table[:-1] /= np.sqrt(np.einsum("ij,ij->i", table[:-1], table[:-1]))[:, None]
    table.flags.writeable = False
    return table


def normal_table(normal_bits):
    """Unit normal of each code.

    Parameters
    ----------
    normal_bits : {8, 10, 12, 14}

    Returns
    -------
    table : (P*P + 1, 3) float64 ndarray, read-only
        Row ``code`` is the world-space (x, y, z) unit vector at the centre of the code's
        octahedral cell; row ``P*P`` ("no normal") is zero. Cached per ``normal_bits``.
    """
    return _normal_table(_check_bits(normal_bits))


@functools.lru_cache(maxsize=None)
def _normal_components(bits):
    comps = tuple(np.ascontiguousarray(c, dtype=np.float32) for c in _normal_table(bits).T)
    for c in comps:
        c.flags.writeable = False
    return comps


def quantize_normals(g, normal_bits=14, *, magnitude=None, precise=True):
    """Octahedral codes of the normals ``n = -g / |g|``.

    Parameters
    ----------
    g : (3, nz, ny, nx) float ndarray
        Gradient components (gx, gy, gz), as returned by :func:`gradients` (any trailing shape
        is accepted).
    normal_bits : {8, 10, 12, 14}
        ``normal_bits // 2`` bits per octahedral coordinate: ``P = 2**(normal_bits // 2)``.
    magnitude : ndarray, optional
        ``gradient_magnitude(g)`` if already computed; saves one pass over ``g``.
    precise : bool
        If True (default), choose among the four cell centres around the point the one at the
        smallest angle to ``n``, which lowers the worst-case error from ``3√2/P`` to about
        ``2√2/P`` radians (1.90° -> 1.27° at 14 bits) for about 3x the time (on 2 cores:
        about 65 ns against 22 ns a voxel). If False, use the cell that contains the point.
        For large volumes, pass only the voxels that need a normal (``g[:, mask]``).

    Returns
    -------
    codes : uint16 ndarray, shape ``g.shape[1:]``
        ``iu * P + iv`` for a direction; ``P*P`` where ``|g| <= 1e-6 · max|g|`` or ``g == 0``
        ("no normal": flat regions have no meaningful direction).

    Notes
    -----
    Works in chunks of 16384 voxels scaled by the largest gradient, so memory beyond the output
    is a few MB and the codes do not depend on the data's units.
    """
    g = _check_g(g)
    bits = _check_bits(normal_bits)
    p = 1 << (bits // 2)
    shape = g.shape[1:]
    if magnitude is not None:
        if not isinstance(magnitude, np.ndarray) or magnitude.shape != shape:
            raise InputError(
                f"magnitude: expected an array of shape {shape} (gradient_magnitude(g)), got "
                f"{getattr(magnitude, 'shape', type(magnitude).__name__)}"
            )
    flat_g = g.reshape(3, -1)
    n = flat_g.shape[1]
    flat_m = None if magnitude is None else magnitude.reshape(-1)
    chunks = [(s, min(s + _CHUNK, n)) for s in range(0, n, _CHUNK)]

    # The threshold is relative to the volume's own gradient scale, so it needs max|g| first.
    if n == 0:
        return np.empty(shape, np.uint16)
    if flat_m is not None:
        gmax = float(flat_m.max())
    else:
        # float64 here so that the scale itself cannot overflow or underflow.
        gmax2 = 0.0
        for a, b in chunks:
            c = flat_g[:, a:b].astype(np.float64)
            # np.max propagates NaN (Python's max would drop it), so the check below sees it.
            gmax2 = np.maximum(gmax2, np.einsum("ij,ij->j", c, c).max())
        gmax = float(np.sqrt(gmax2))
    if not np.isfinite(gmax):
        raise InputError("g: contains NaN or Inf; compute gradients from finite data")
    thresh = _NO_NORMAL_REL * gmax

    codes = np.empty(n, np.uint16)
    tx, ty, tz = _normal_components(bits)
    # Gradients are divided by the volume's largest one (in float64) before anything is
    # squared or summed, so neither overflow nor underflow can depend on the data's units.
    # A power of two, so the scaling is exact and leaves every code as it would be unscaled.
    unit = 2.0 ** -np.floor(np.log2(gmax)) if gmax > 0 else 1.0
    for a, b in chunks:
        c64 = flat_g[:, a:b].astype(np.float32, copy=False).astype(np.float64) * unit
        if flat_m is not None:
            none = flat_m[a:b] <= thresh
        else:
            none = np.einsum("ij,ij->j", c64, c64) <= (thresh * unit) ** 2
        c = c64.astype(np.float32)
        l1 = np.abs(c[0]) + np.abs(c[1]) + np.abs(c[2])
        none |= l1 == 0
        l1[none] = 1.0
        # n = -g; projecting onto the octahedron needs only the L1 norm (scale invariant).
        s = np.float32(-1.0) / l1
        nx, ny, nz = c[0] * s, c[1] * s, c[2] * s
        px, py = _fold(nx, ny, nz < 0)
        u = (px + 1.0) * (0.5 * p)
        v = (py + 1.0) * (0.5 * p)
        if precise:
            # The nearest centre in angle is one of the four centres around (u, v); the cell that
            # contains the point is always among them, so this never does worse. u, v >= 0, so
            # truncation is floor.
            base = (np.clip(u - 0.5, 0, p - 2).astype(np.intp) * p
                    + np.clip(v - 0.5, 0, p - 2).astype(np.intp))
            code = base
            best = tx.take(base) * nx + ty.take(base) * ny + tz.take(base) * nz
            for step in (1, p, p + 1):
                cand = base + step
                dot = tx.take(cand) * nx + ty.take(cand) * ny + tz.take(cand) * nz
                better = dot > best
                code = np.where(better, cand, code)
                best = np.where(better, dot, best)
        else:
            code = (np.clip(u, 0, p - 1).astype(np.intp) * p
                    + np.clip(v, 0, p - 1).astype(np.intp))
        code[none] = p * p
        codes[a:b] = code
    return codes.reshape(shape)


# -- shading table ----------------------------------------------------------------------------


def _check_matrix(m):
    try:
        a = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise InputError(
            f"normal_to_eye: expected a finite 3x3 matrix (world normal -> eye direction), "
            f"got {np.shape(m) if a is None else a.shape}"
        )
    if np.linalg.cond(a) > 1e12:
        raise InputError(
            "normal_to_eye: is singular (or nearly), so it maps some normals to zero; pass the "
            "rotation part of the view (or the inverse transpose of the object-to-eye map)"
        )
    return a


@functools.lru_cache(maxsize=None)
def _normal_columns(bits):
    cols = np.ascontiguousarray(_normal_table(bits)[:-1].T)
    cols.flags.writeable = False
    return cols


def _power_inplace(x, exponent, out):
    """``x ** exponent`` for x >= 0, overwriting ``x``; the result is ``out`` or ``x``.

    Integer exponents go by repeated squaring: a few multiplications instead of a ``pow`` per
    entry (about 8x faster for shininess 20).
    """
    if exponent != int(exponent) or exponent > 1024:
        return np.power(x, exponent, out=x)
    e = int(exponent)
    have = False
    while True:
        if e & 1:
            if have:
                out *= x
            else:
                out[:] = x
                have = True
        e >>= 1
        if not e:
            return out
        np.multiply(x, x, out=x)


def shade_table(shading, normal_to_eye):
    """Per-code diffuse factor and specular term for one frame.

    Parameters
    ----------
    shading : Shading
        Coefficients, lights and ``normal_bits``.
    normal_to_eye : (3, 3) array_like
        Maps a world-space (x, y, z) normal to an eye-space direction; it need not be
        orthonormal: the result is normalised.

    Returns
    -------
    diffuse_factor : (P*P + 1,) float32 ndarray
        ``D = ambient + diffuse · Σ_l I_l · max(0, n_e·L_l)`` (``|n_e·L_l|`` if two-sided).
    specular : (P*P + 1,) float32 ndarray
        ``S = specular · Σ_l I_l · max(0, n_e·H_l)^shininess`` with ``H_l = normalise(L_l + V)``,
        ``V = (0, 0, -1)`` (``|n_e·H_l|`` if two-sided). A light exactly behind the volume
        (``L = -V``) has no half vector and contributes no highlight.

    Notes
    -----
    The last entry (code ``P*P``, "no normal") is ``D = ambient``, ``S = 0``. A voxel's shaded
    colour is ``base_color · D[code] + S[code]``. Evaluated in float64.
    """
    if not isinstance(shading, Shading):
        raise InputError(
            f"shading: expected a Shading, got {type(shading).__name__}; pass Shading()"
        )
    m = _check_matrix(normal_to_eye)
    # Component-major (3, P*P) layout and a handful of reused buffers with in-place operations:
    # every temporary of the 14-bit table is 128 KiB, just above glibc's mmap threshold, so a
    # fresh array per operation costs page faults that tripled the run time.
    ne = m @ _normal_columns(shading.normal_bits)
    nx, ny, nz = ne
    w0, w1, d_sum, s_sum = np.empty((4, nx.shape[0]))
    np.multiply(nx, nx, out=w0)
    w0 += np.multiply(ny, ny, out=w1)
    w0 += np.multiply(nz, nz, out=w1)
    np.sqrt(w0, out=w0)
    ne /= w0

    d_sum[:] = 0.0
    s_sum[:] = 0.0
    view = np.asarray(VIEW_DIRECTION)

    def clamped_dot(vx, vy, vz, out):
        np.multiply(nx, vx, out=out)
        out += np.multiply(ny, vy, out=w1)
        out += np.multiply(nz, vz, out=w1)
        return np.abs(out, out=out) if shading.two_sided else np.maximum(out, 0.0, out=out)

    # One pass per light (a handful), each a few vectorised operations over all codes.
    for light in shading.lights:
        d_sum += np.multiply(clamped_dot(*light.direction, w0), light.intensity, out=w0)
        if shading.specular > 0:
            half = np.asarray(light.direction) + view
            hnorm = float(np.sqrt(half @ half))
            if hnorm <= 1e-12:
                continue  # light exactly behind the volume: no half vector, no highlight
            h = clamped_dot(*(half / hnorm), w0)
            powered = _power_inplace(h, shading.shininess, w1)
            s_sum += np.multiply(powered, light.intensity, out=powered)

    count = nx.shape[0] + 1
    diffuse = np.empty(count, np.float32)
    specular = np.empty(count, np.float32)
    d_sum *= shading.diffuse
    d_sum += shading.ambient
    s_sum *= shading.specular
    diffuse[:-1] = d_sum
    specular[:-1] = s_sum
    diffuse[-1] = shading.ambient
    specular[-1] = 0.0
    return diffuse, specular
