/* Reference ray caster for parallel and (-D PERSPECTIVE=1) perspective projection: one
 * work-item per output pixel.
 *
 * Geometry. The camera matrix M maps voxel-index points p = (x, y, z) to (u, v, w). The ray of
 * pixel (u, v) is p(s) = p0 + s * dir, where p0 = origin + (u - uc) * du + (v - vc) * dv is the
 * point of depth w = 0 on the ray and dir the unit ray direction in voxel-index space; s is path
 * length in voxel-index units, growing away from the viewer. (uc, vc) is the image pixel nearest
 * the projected volume centre and origin its depth-0 point (computed in float64 on the host), so
 * the float32 p0 is accurate near the volume however far pixel (0, 0) lies from it (zoomed far
 * out a pixel spans thousands of voxels, and origin(0, 0) + u * du would cancel). The classified
 * field is supported on the padded box (-1, n) per axis (zero-padded trilinear), so the ray is
 * clipped to that box.
 *
 * Perspective (PERSPECTIVE=1): p0 is the ray's point on the plane through the volume centre
 * parallel to the image plane (depth 0 for orbit and look-at cameras), still origin +
 * (u - uc) du + (v - vc) dv, and each ray has its own direction, that from the eye E through p0:
 * dir = normalise(p0 - E), formed as eye_ray + ray_scale ((u - uc) du + (v - vc) dv), where
 * eye_ray = ray_scale (origin - E) comes from the host in float64 (scaled to at most 1e15 voxels:
 * only the direction matters beyond). Samples keep the lattice s_m = (m + 0.5) step from p0 and
 * are taken only in front of the eye, s > -|p0 - E| (reach = |eye_ray| * reach_scale).
 *
 * Sampling rule (reproduced exactly by shearwarp_cl.golden.raycast_golden). Samples lie on the
 * fixed lattice s_m = (m + 0.5) * step, m integer, anchored at the depth-0 plane (the volume
 * centre for orbit cameras), so every ray samples the same planes of constant depth: no
 * per-pixel phase. A ray takes every m with s_enter < s_m < s_exit, front to back; a sample
 * stands for a segment of length step, so its opacity is corrected with
 * alpha' = 1 - (1 - alpha)^step and its colour scaled by alpha' / alpha. Whether a sample within
 * rounding of the box face is taken does not matter: the field is zero on the face.
 *
 * Sample positions are computed incrementally (three additions a sample) in blocks of BLOCK
 * samples, each block re-anchored exactly by a multiplication, so float32 rounding cannot drift
 * along a long ray.
 *
 * Specialised at build time with -D:
 *   CHANNELS           1 (gray: (c, a)) or 3 ((r, g, b, a))
 *   POST_CLASSIFIED    0: PRE_CLASSIFIED, trilinear interpolation of the premultiplied classified
 *                         (and, when SHADED, per-voxel shaded) voxels, as the shear-warp path;
 *                      1: trilinear interpolation of the raw scalar, then classification through
 *                         a dense table over [vmin, vmax] and, when SHADED, Phong shading from the
 *                         gradient of the interpolated field, per sample.
 *   SHADED             0/1
 *   GRADIENT_OPACITY   0/1 (POST only): opacity times a table over gradient magnitude
 *   NUM_LIGHTS         1..4 (POST and SHADED only)
 *   PERSPECTIVE        0/1: rays from the eye through each pixel centre (see above)
 *   SKIP_EMPTY         0/1: jump over blocks of 8^3 cells flagged empty (whose samples are all
 *                      exactly transparent); the same samples are composited either way
 * POST gradients are in units of the data range R = vmax - vmin (the magnitude for a constant
 * volume) per mm (inv_2h, normal_eps and gradient_scale come scaled so), so they and the normals
 * do not depend on the data's scale: in data units per mm their float32 squares overflow beyond
 * |grad| ~ 1.8e19 and underflow below ~1e-19.
 * Early ray termination is a runtime threshold: pass max_ray_opacity > 1 for the pure integral.
 *
 * Layout: the numerics (log2 and 2^y in pieces that the opacity correction and the highlight
 * share, 1/sqrt), the post-classified helpers (scalar field, tables, gradient, Phong), the
 * pre-classified sample, then the kernel: it takes the buffers and one struct of scalars,
 * ray_params (mirrored on the host by shearwarp_cl.raycast.caster.PARAMS), copies the struct
 * into registers once, walks the ray and composites. Measured with callgrind (64^3 demo head,
 * 128^2, step 1/8, one PoCL thread) against the 36-argument kernel before it: +0.5 % instructions
 * pre-classified (177.4 M against 176.4 M) and post-classified (121.2 M against 120.6 M); passing
 * the struct or sub-structs down to the helpers instead cost 8-11 %.
 *
 * Inner loops use plain arithmetic and ?: only (no fma/mix/clamp/floor/pow/sqrt builtins, which
 * this PoCL may compile to calls that block vectorisation); log2, exp2 and 1/sqrt are written out
 * below, accurate to a few float32 ulps.
 */

#ifndef POST_CLASSIFIED
#define POST_CLASSIFIED 0
#endif
#ifndef SHADED
#define SHADED 0
#endif
#ifndef GRADIENT_OPACITY
#define GRADIENT_OPACITY 0
#endif
#ifndef NUM_LIGHTS
#define NUM_LIGHTS 1
#endif
#ifndef SKIP_EMPTY
#define SKIP_EMPTY 1
#endif
#ifndef PERSPECTIVE
#define PERSPECTIVE 0
#endif
#define PARALLEL_EPS 1e-9f  /* a direction component below this runs along that axis's slabs */
#define BLOCK 16          /* samples between exact re-anchorings of the position */
#define BLOCK_SHIFT 3     /* empty-space blocks are 8 cells a side */
#if POST_CLASSIFIED
#define PAD 2
#else
#define PAD 1
#endif

#include "sample.h"
#include "shade_voxel.h"

/* Everything but the buffers, in one struct (all 4-byte members, no vectors, so the host's
 * packed record has the same layout on every device). */
typedef struct {
    float origin[4];        /* voxel-index point of pixel (uc, vc) at depth 0 */
    float du[4], dv[4];     /* change of the point per pixel column / row */
    float dir[4];           /* unit ray direction, voxel-index space */
    float inv_dir[4];       /* 1 / dir per axis (unused where parallel) */
    float inv_2h[4];        /* POST: 1 / (2 dx R), ...: gradient in range units per mm */
    float n0[4], n1[4], n2[4];  /* POST+SHADED: rows of the normal-to-eye matrix */
    float phong[4];         /* POST+SHADED: ambient, diffuse, specular, shininess */
    float background[4];    /* premultiplied RGBA */
    int parallel[4];        /* 1 where dir's component is (numerically) zero */
    int blocks[4];          /* SKIP_EMPTY: blocks per axis (x, y, z) */
    int cell_max[4];        /* largest cell base index per axis, padded volume */
    int uc, vc;             /* the pixel nearest the projected volume centre */
    int nx, ny, nz;
    int width, height;
    int table_last;         /* POST: last entry of tf_table */
    int gradient_last;      /* POST+GRADIENT_OPACITY: last entry of gradient_table */
    int two_sided;          /* POST+SHADED */
    float step;
    float max_ray_opacity;  /* > 1: no early termination */
    float value_min, value_scale;  /* POST: table coordinate = (value - min) * scale */
    float gradient_scale;   /* POST+GRADIENT_OPACITY: per (range unit / mm) */
    float normal_eps;       /* POST+SHADED: range units per mm, like inv_2h */
    float eye_ray[4];       /* PERSPECTIVE: ray_scale (origin - eye) */
    float ray_scale;        /* PERSPECTIVE: <= 1, keeps |eye_ray| <= 1e15 */
    float reach_scale;      /* PERSPECTIVE: |p0 - eye| = |eye_ray + ...| * reach_scale */
} ray_params;


/* ---- numerics ------------------------------------------------------------------------------ */

/* x > 0 normal as 2^e * m with m in [sqrt(1/2), sqrt(2)): returns e, and z = (m - 1) / (m + 1),
 * |z| <= 0.1716. */
static int log2_split(float x, float *z)
{
    const int bits = as_int(x);
    int e = ((bits >> 23) & 0xff) - 127;
    float m = as_float((bits & 0x007fffff) | 0x3f800000);
    const int big = m > 1.41421356f;
    m = big ? m * 0.5f : m;
    *z = (m - 1.0f) / (m + 1.0f);
    return big ? e + 1 : e;
}

/* log2(m) = 2 atanh(z) / ln 2 for z = (m - 1) / (m + 1), |z| <= 0.1716: series error < 1e-9. */
static float log2_series(float z)
{
    const float z2 = z * z;
    return z * (2.88539008f + z2 * (0.961796694f + z2 * (0.577078016f
           + z2 * (0.412198583f + z2 * 0.320598898f))));
}

/* y <= 0 as n + t / ln 2 with n = round(y) (half down), returning n and t = (y - n) ln 2,
 * |t| <= 0.347; y is first clamped to -125 (*below says so). */
static int exp2_split(float y, float *t, int *below)
{
    *below = y < -125.0f;
    y = *below ? -125.0f : y;
    const int n = (int)(y - 0.5f);
    *t = (y - (float)n) * 0.693147181f;
    return n;
}

/* e^t - 1 by Taylor to degree 7: relative error < 2e-8 for |t| <= 0.347. */
static float expm1_series(float t)
{
    return t * (1.0f + t * (0.5f + t * (0.166666667f + t * (0.0416666667f
           + t * (0.00833333333f + t * (0.00138888889f + t * 0.000198412698f))))));
}

/* 2^n for -126 < n <= 0. */
static float exp2_int(int n)
{
    return as_float((n + 127) << 23);
}

/* Opacity of a segment of length `step` whose opacity per unit length is a in (0, 1]:
 * 1 - (1 - a)^step = 1 - 2^y, y = step log2(1 - a), without cancellation for small a.
 * For a < 0.29 (1 - a in (0.71, 1]: exponent 0) z = ((1 - a) - 1) / ((1 - a) + 1) = -a / (2 - a)
 * is formed from a itself, since the float32 1 - a keeps only a few bits of a small a (6 % of
 * a = 1e-6). 2^y = 2^n (1 + q), q = expm1(t); for n = 0 (y > -1/2) the result is -q, not
 * 1 - (1 + q), which would cancel again. Both pieces meet continuously (to rounding) at
 * a = 0.29 and y = -1/2, so the result is monotone in a up to rounding and lies in [0, 1]. */
static float corrected_opacity(float a, float step)
{
    const float clear = 1.0f - a;
    const int opaque = !(clear > 1e-30f);
    float z;
    int e = log2_split(opaque ? 1.0f : clear, &z);
    const int small = a < 0.29f;
    e = small ? 0 : e;
    z = small ? -a / (2.0f - a) : z;
    float t;
    int below;
    const int n = exp2_split(step * ((float)e + log2_series(z)), &t, &below);
    const float q = expm1_series(t);
    const float c = n == 0 ? -q : 1.0f - exp2_int(n) * (1.0f + q);
    return (opaque || below) ? 1.0f : c;
}

#if POST_CLASSIFIED
/* 1/sqrt(x) for x > 0: bit-trick seed and three Newton steps (float32 accurate). */
static float rsqrt_newton(float x)
{
    float y = as_float(0x5f3759df - (as_int(x) >> 1));
    const float h = 0.5f * x;
    y = y * (1.5f - h * y * y);
    y = y * (1.5f - h * y * y);
    y = y * (1.5f - h * y * y);
    return y;
}

/* x^e for x in [0, 1], e >= 1: 2^(e log2 x), 0 below 2^-125. */
static float pow_unit(float x, float e)
{
    if (!(x > 1e-30f))
        return 0.0f;
    float z, t;
    int below;
    const int ex = log2_split(x, &z);
    const int n = exp2_split(e * ((float)ex + log2_series(z)), &t, &below);
    return below ? 0.0f : exp2_int(n) * (1.0f + expm1_series(t));
}

/* Trilinear interpolation of the edge-padded scalar field at padded coordinates (x, y, z). */
static float scalar_at(__global const float *f, float x, float y, float z,
                       int pnx, int pny, int max_x, int max_y, int max_z)
{
    int ix = (int)x, iy = (int)y, iz = (int)z;
    ix = ix < 0 ? 0 : (ix > max_x ? max_x : ix);
    iy = iy < 0 ? 0 : (iy > max_y ? max_y : iy);
    iz = iz < 0 ? 0 : (iz > max_z ? max_z : iz);
    const float wx = x - (float)ix, wy = y - (float)iy, wz = z - (float)iz;
    const int slab = pnx * pny;
    const int b = (iz * pny + iy) * pnx + ix;
    const float c00 = f[b] + wx * (f[b + 1] - f[b]);
    const float c10 = f[b + pnx] + wx * (f[b + pnx + 1] - f[b + pnx]);
    const float c01 = f[b + slab] + wx * (f[b + slab + 1] - f[b + slab]);
    const float c11 = f[b + slab + pnx] + wx * (f[b + slab + pnx + 1] - f[b + slab + pnx]);
    const float c0 = c00 + wy * (c10 - c00);
    const float c1 = c01 + wy * (c11 - c01);
    return c0 + wz * (c1 - c0);
}

/* Weight of the zero-padded indicator of [0, n - 1] at coordinate c: 1 inside, linear to 0 one
 * voxel beyond the outermost centres. */
static float inside_weight(float c, int n)
{
    float w = c + 1.0f;
    const float hi = (float)n - c;
    w = hi < w ? hi : w;
    w = w < 1.0f ? w : 1.0f;
    return w > 0.0f ? w : 0.0f;
}
/* Linear interpolation in a table of last + 1 entries at coordinate t, clamped to the table. */
static float4 table4_at(__global const float4 *table, float t, int last)
{
    t = t > 0.0f ? t : 0.0f;
    t = t < (float)last ? t : (float)last;
    int i0 = (int)t;
    i0 = i0 < last - 1 ? i0 : last - 1;
    const float f = t - (float)i0;
    return table[i0] + f * (table[i0 + 1] - table[i0]);
}

/* The same for a table of floats and t >= 0. */
static float table_at(__global const float *table, float t, int last)
{
    t = t < (float)last ? t : (float)last;
    int i0 = (int)t;
    i0 = i0 < last - 1 ? i0 : last - 1;
    const float f = t - (float)i0;
    return table[i0] + f * (table[i0 + 1] - table[i0]);
}

/* Central-difference gradient of the scalar field at padded (x, y, z), one voxel apart, times
 * inv_2h per axis: in range units per mm. */
static float4 gradient_at(__global const float *f, float x, float y, float z,
                          int pnx, int pny, int max_x, int max_y, int max_z, float4 inv_2h)
{
    return (float4)(
        (scalar_at(f, x + 1.0f, y, z, pnx, pny, max_x, max_y, max_z)
         - scalar_at(f, x - 1.0f, y, z, pnx, pny, max_x, max_y, max_z)) * inv_2h.x,
        (scalar_at(f, x, y + 1.0f, z, pnx, pny, max_x, max_y, max_z)
         - scalar_at(f, x, y - 1.0f, z, pnx, pny, max_x, max_y, max_z)) * inv_2h.y,
        (scalar_at(f, x, y, z + 1.0f, pnx, pny, max_x, max_y, max_z)
         - scalar_at(f, x, y, z - 1.0f, pnx, pny, max_x, max_y, max_z)) * inv_2h.z,
        0.0f);
}

/* Phong factor and highlight (D, S) at the normal n = -grad mapped to eye space by the rows
 * n0, n1, n2 and normalised; shorter than unit where |grad| is below normal_eps, so flat
 * regions fade to ambient instead of speckling. grad is in range units per mm: its square
 * neither overflows nor underflows. phong = (ambient, diffuse, specular, shininess). */
static float2 phong_post(float4 grad, float4 n0, float4 n1, float4 n2, float4 phong,
                         float normal_eps, int two_sided, __global const float4 *lights)
{
    const float ex = -(n0.x * grad.x + n0.y * grad.y + n0.z * grad.z);
    const float ey = -(n1.x * grad.x + n1.y * grad.y + n1.z * grad.z);
    const float ez = -(n2.x * grad.x + n2.y * grad.y + n2.z * grad.z);
    const float e2 = ex * ex + ey * ey + ez * ez;
    const float len = e2 > 0.0f ? e2 * rsqrt_newton(e2) : 0.0f;
    const float inv = 1.0f / (len > normal_eps ? len : normal_eps);
    const float nxe = ex * inv, nye = ey * inv, nze = ez * inv;
    float dsum = 0.0f, ssum = 0.0f;
    for (int l = 0; l < NUM_LIGHTS; ++l) {
        const float4 L = lights[2 * l], H = lights[2 * l + 1];
        float d = nxe * L.x + nye * L.y + nze * L.z;
        d = two_sided ? (d < 0.0f ? -d : d) : (d > 0.0f ? d : 0.0f);
        dsum += L.w * d;
        float h = nxe * H.x + nye * H.y + nze * H.z;
        h = two_sided ? (h < 0.0f ? -h : h) : (h > 0.0f ? h : 0.0f);
        ssum += H.w > 0.0f ? L.w * pow_unit(h, phong.w) : 0.0f;
    }
    return (float2)(phong.x + phong.y * dsum, phong.z * ssum);
}
#else
/* Voxel `i` of the padded classified volume, shaded per voxel when SHADED. */
static sample_t voxel_at(int i, __global const sample_t *voxels
#if SHADED
                         , __global const ushort *normals, __global const float2 *shade
#endif
                         )
{
    sample_t v = voxels[i];
#if SHADED
    v = shade_voxel(v, shade[normals[i]]);
#endif
    return v;
}
#if SHADED
#define VOXEL(i) voxel_at((i), voxels, normals, shade)
#else
#define VOXEL(i) voxel_at((i), voxels)
#endif

/* Trilinear interpolation of the zero-padded (shaded) classified voxels at voxel-index point
 * (x, y, z); pnx, pny are the padded row and slice lengths. */
static sample_t sample_pre(__global const sample_t *voxels, __global const ushort *normals,
                           __global const float2 *shade, float x, float y, float z,
                           int nx, int ny, int nz, int pnx, int pny)
{
    const float fx = x + 1.0f, fy = y + 1.0f, fz = z + 1.0f;   /* padded coordinates */
    int ix = (int)fx, iy = (int)fy, iz = (int)fz;
    ix = ix < 0 ? 0 : (ix > nx ? nx : ix);
    iy = iy < 0 ? 0 : (iy > ny ? ny : iy);
    iz = iz < 0 ? 0 : (iz > nz ? nz : iz);
    const float wx = fx - (float)ix, wy = fy - (float)iy, wz = fz - (float)iz;
    const int slab = pnx * pny;
    const int b = (iz * pny + iy) * pnx + ix;
    const sample_t v000 = VOXEL(b), v100 = VOXEL(b + 1);
    const sample_t v010 = VOXEL(b + pnx), v110 = VOXEL(b + pnx + 1);
    const sample_t v001 = VOXEL(b + slab), v101 = VOXEL(b + slab + 1);
    const sample_t v011 = VOXEL(b + slab + pnx), v111 = VOXEL(b + slab + pnx + 1);
    const sample_t c00 = v000 + wx * (v100 - v000);
    const sample_t c10 = v010 + wx * (v110 - v010);
    const sample_t c01 = v001 + wx * (v101 - v001);
    const sample_t c11 = v011 + wx * (v111 - v011);
    const sample_t c0 = c00 + wy * (c10 - c00);
    const sample_t c1 = c01 + wy * (c11 - c01);
    return c0 + wz * (c1 - c0);
}
#endif

__kernel void raycast(
    __global const sample_t *voxels,      /* PRE: classified voxels, padded by 1, zero unstored */
    __global const ushort *normals,       /* PRE+SHADED: normal codes, padded like voxels */
    __global const float2 *shade,         /* PRE+SHADED: per code (diffuse factor, specular) */
    __global const float *scalar,         /* POST: raw values as float32, edge-padded by 2 */
    __global const float4 *tf_table,      /* POST: (colour or (gray, 0, 0), alpha) per entry */
    __global const float *gradient_table, /* POST+GRADIENT_OPACITY: factor per entry */
    __global const float4 *lights,        /* POST+SHADED: (L, intensity), (H, has_half) per light */
    __global const uchar *occupancy,      /* SKIP_EMPTY: per block of 8^3 padded cells, 0 = empty */
    const ray_params params,
    __global float4 *out)
{
    /* The parameters as scalars and vectors, once: the loops below read only registers. */
#define F4(A) ((float4)((A)[0], (A)[1], (A)[2], (A)[3]))
#define I4(A) ((int4)((A)[0], (A)[1], (A)[2], (A)[3]))
    const float4 origin = F4(params.origin), du = F4(params.du), dv = F4(params.dv);
    const float4 inv_2h = F4(params.inv_2h);
#if !PERSPECTIVE
    const float4 dir = F4(params.dir), inv_dir = F4(params.inv_dir);
    const int4 parallel = I4(params.parallel);
#endif
    const float4 n0 = F4(params.n0), n1 = F4(params.n1), n2 = F4(params.n2);
    const float4 phong = F4(params.phong), background = F4(params.background);
    const int4 blocks = I4(params.blocks);
    const int4 cell_max = I4(params.cell_max);
    const int uc = params.uc, vc = params.vc, nx = params.nx, ny = params.ny, nz = params.nz;
    const int width = params.width, height = params.height;
    const int table_last = params.table_last, gradient_last = params.gradient_last;
    const int two_sided = params.two_sided;
    const float step = params.step, max_ray_opacity = params.max_ray_opacity;
    const float value_min = params.value_min, value_scale = params.value_scale;
    const float gradient_scale = params.gradient_scale, normal_eps = params.normal_eps;
    const int u = get_global_id(0);
    const int v = get_global_id(1);
    if (u >= width || v >= height)
        return;
    const float ou = (float)(u - uc), ov = (float)(v - vc);
    const float px = origin.x + ou * du.x + ov * dv.x;
    const float py = origin.y + ou * du.y + ov * dv.y;
    const float pz = origin.z + ou * du.z + ov * dv.z;

    /* Slab intersection with the padded box (-1, n). */
    float lo = -1e30f, hi = 1e30f;
    int empty = 0;
#if PERSPECTIVE
    float4 dir, inv_dir;
    int4 parallel;
    {
        /* This pixel's ray from the eye: p0 - E, scaled by ray_scale. Its length is formed from
         * components divided by the largest, so that the squares neither overflow nor
         * underflow; the samples lie in front of the eye, s > -reach. */
        const float4 eye_ray = F4(params.eye_ray);
        const float scale = params.ray_scale;
        const float rx = eye_ray.x + scale * (ou * du.x + ov * dv.x);
        const float ry = eye_ray.y + scale * (ou * du.y + ov * dv.y);
        const float rz = eye_ray.z + scale * (ou * du.z + ov * dv.z);
        const float ax = rx < 0.0f ? -rx : rx, ay = ry < 0.0f ? -ry : ry, az = rz < 0.0f ? -rz : rz;
        float big = ax > ay ? ax : ay;
        big = big > az ? big : az;
        if (big > 0.0f) {
            const float inv_big = 1.0f / big;
            const float qx = rx * inv_big, qy = ry * inv_big, qz = rz * inv_big;
            const float norm = sqrt(qx * qx + qy * qy + qz * qz);
            const float inv_norm = 1.0f / norm;
            dir = (float4)(qx * inv_norm, qy * inv_norm, qz * inv_norm, 0.0f);
            lo = -(big * norm) * params.reach_scale;
        } else {
            dir = (float4)(0.0f, 0.0f, 1.0f, 0.0f);  /* p0 at the eye: a ray of no direction */
            empty = 1;
        }
        parallel = (int4)(!(dir.x > PARALLEL_EPS || dir.x < -PARALLEL_EPS),
                          !(dir.y > PARALLEL_EPS || dir.y < -PARALLEL_EPS),
                          !(dir.z > PARALLEL_EPS || dir.z < -PARALLEL_EPS), 0);
        inv_dir = (float4)(parallel.x ? 0.0f : 1.0f / dir.x, parallel.y ? 0.0f : 1.0f / dir.y,
                           parallel.z ? 0.0f : 1.0f / dir.z, 0.0f);
    }
#endif
#define SLAB(P, D, INV, PAR, N) \
    if (PAR) { \
        empty |= !(P > -1.0f && P < (float)(N)); \
    } else { \
        const float t1 = (-1.0f - P) * INV, t2 = ((float)(N) - P) * INV; \
        const float tmin = t1 < t2 ? t1 : t2, tmax = t1 < t2 ? t2 : t1; \
        lo = tmin > lo ? tmin : lo; \
        hi = tmax < hi ? tmax : hi; \
    }
    SLAB(px, dir.x, inv_dir.x, parallel.x, nx)
    SLAB(py, dir.y, inv_dir.y, parallel.y, ny)
    SLAB(pz, dir.z, inv_dir.z, parallel.z, nz)
#undef SLAB

    float4 acc = (float4)(0.0f, 0.0f, 0.0f, 0.0f);   /* (colour..., alpha) premultiplied */
    if (!empty && hi > lo) {
        /* Every m with lo < (m + 0.5) step < hi. */
        const int m_first = (int)floor(lo / step - 0.5f) + 1;
        const int m_last = (int)ceil(hi / step - 0.5f) - 1;
        const float sx = dir.x * step, sy = dir.y * step, sz = dir.z * step;
#if POST_CLASSIFIED
        const int pnx = nx + 4, pny = ny + 4;
        const int max_x = nx + 2, max_y = ny + 2, max_z = nz + 2;
#else
        const int pnx = nx + 2, pny = ny + 2;
        const int slab = pnx * pny;
#endif
        const float inv_step = 1.0f / step;
        int left = 0;            /* samples until the next exact re-anchoring */
        float x = 0.0f, y = 0.0f, z = 0.0f;
        for (int m = m_first; m <= m_last; ++m, x += sx, y += sy, z += sz, --left) {
            if (left == 0) {
                const float sm = ((float)m + 0.5f) * step;
                x = px + sm * dir.x;
                y = py + sm * dir.y;
                z = pz + sm * dir.z;
                left = BLOCK;
            }
#if SKIP_EMPTY
            {
                /* Cell of the sample in the padded volume, and its block. A block flagged
                 * empty contributes exactly zero: jump to the last sample before its exit. */
                const float cx = x + (float)PAD, cy = y + (float)PAD, cz = z + (float)PAD;
                int bx = (int)cx, by = (int)cy, bz = (int)cz;
                bx = bx < 0 ? 0 : (bx > cell_max.x ? cell_max.x : bx) >> BLOCK_SHIFT;
                by = by < 0 ? 0 : (by > cell_max.y ? cell_max.y : by) >> BLOCK_SHIFT;
                bz = bz < 0 ? 0 : (bz > cell_max.z ? cell_max.z : bz) >> BLOCK_SHIFT;
                if (!occupancy[(bz * blocks.y + by) * blocks.x + bx]) {
                    float dist = 1e30f;
#define EXIT(C, B, D, INV, PAR) \
                    if (!(PAR)) { \
                        const float face = (float)((D > 0.0f ? B + 1 : B) << BLOCK_SHIFT); \
                        const float t = (face - C) * INV; \
                        dist = t < dist ? t : dist; \
                    }
                    EXIT(cx, bx, dir.x, inv_dir.x, parallel.x)
                    EXIT(cy, by, dir.y, inv_dir.y, parallel.y)
                    EXIT(cz, bz, dir.z, inv_dir.z, parallel.z)
#undef EXIT
                    /* Samples m + 1 .. m + k lie at least one step before the exit. */
                    const int k = (int)(dist * inv_step) - 1;
                    if (k > 0) {
                        m += k;
                        left = 1;   /* re-anchor at the next sample */
                    }
                    continue;
                }
            }
#endif
#if POST_CLASSIFIED
            const float mask = inside_weight(x, nx) * inside_weight(y, ny) * inside_weight(z, nz);
            if (mask <= 0.0f)
                continue;
            const float gx = x + 2.0f, gy = y + 2.0f, gz = z + 2.0f;
            const float value = scalar_at(scalar, gx, gy, gz, pnx, pny, max_x, max_y, max_z);
            const float4 entry = table4_at(tf_table, (value - value_min) * value_scale, table_last);
            float a = entry.w * mask;
#if SHADED || GRADIENT_OPACITY
            const float4 grad = gradient_at(scalar, gx, gy, gz, pnx, pny, max_x, max_y, max_z,
                                            inv_2h);
#endif
#if GRADIENT_OPACITY
            {
                const float g2 = grad.x * grad.x + grad.y * grad.y + grad.z * grad.z;
                const float gm = g2 > 0.0f ? g2 * rsqrt_newton(g2) : 0.0f;
                a *= table_at(gradient_table, gm * gradient_scale, gradient_last);
            }
#endif
            if (a <= 0.0f)
                continue;
#if CHANNELS == 1
            float4 colour = (float4)(entry.x, 0.0f, 0.0f, 0.0f);
#else
            float4 colour = (float4)(entry.x, entry.y, entry.z, 0.0f);
#endif
#if SHADED
            const float2 ds = phong_post(grad, n0, n1, n2, phong, normal_eps, two_sided, lights);
            colour = colour * ds.x + (float4)(ds.y, ds.y, ds.y, 0.0f);
#endif
            const float4 vs = (float4)(colour.x * a, colour.y * a, colour.z * a, a);
#else /* PRE_CLASSIFIED */
            const sample_t s = sample_pre(voxels, normals, shade, x, y, z, nx, ny, nz, pnx, pny);
            const float a = ALPHA(s);
            if (a <= 0.0f)
                continue;
#if CHANNELS == 1
            const float4 vs = (float4)(s.x, 0.0f, 0.0f, s.y);
#else
            const float4 vs = s;
#endif
#endif
            /* Opacity correction for a segment of length step, then front-to-back "over". */
            const float ac = corrected_opacity(a < 1.0f ? a : 1.0f, step);
            acc += ((1.0f - acc.w) * (ac / a)) * vs;
            if (acc.w >= max_ray_opacity)
                break;
        }
    }
#if CHANNELS == 1
    const float4 rgba = (float4)(acc.x, acc.x, acc.x, acc.w);
#else
    const float4 rgba = acc;
#endif
    out[(size_t)v * width + u] = rgba + (1.0f - rgba.w) * background;
}
