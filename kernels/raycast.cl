/* Reference ray caster for parallel projection: one work-item per output pixel.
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
 * Sampling rule (reproduced exactly by shearwarp_cl.raycast.raycast_golden). Samples lie on the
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
 *   SKIP_EMPTY         0/1: jump over blocks of 8^3 cells flagged empty (whose samples are all
 *                      exactly transparent); the same samples are composited either way
 * POST gradients are in units of the data range R = vmax - vmin (the magnitude for a constant
 * volume) per mm (inv_2h, normal_eps and gradient_scale come scaled so), so they and the normals
 * do not depend on the data's scale: in data units per mm their float32 squares overflow beyond
 * |grad| ~ 1.8e19 and underflow below ~1e-19.
 * Early ray termination is a runtime threshold: pass max_ray_opacity > 1 for the pure integral.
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
#define BLOCK 16          /* samples between exact re-anchorings of the position */
#define BLOCK_SHIFT 3     /* empty-space blocks are 8 cells a side */
#if POST_CLASSIFIED
#define PAD 2
#else
#define PAD 1
#endif

#if CHANNELS == 1
typedef float2 sample_t;
#define ALPHA(v) ((v).y)
#define ZERO_SAMPLE ((float2)(0.0f, 0.0f))
#else
typedef float4 sample_t;
#define ALPHA(v) ((v).w)
#define ZERO_SAMPLE ((float4)(0.0f, 0.0f, 0.0f, 0.0f))
#endif

#include "shade_voxel.h"

/* log2(x) for normal x > 0: exponent bits plus 2 atanh(z) / ln 2, z = (m - 1) / (m + 1) with the
 * mantissa m in [sqrt(1/2), sqrt(2)), |z| <= 0.1716; series error < 1e-9. */
static float log2_poly(float x)
{
    const int bits = as_int(x);
    int e = ((bits >> 23) & 0xff) - 127;
    float m = as_float((bits & 0x007fffff) | 0x3f800000);
    const int big = m > 1.41421356f;
    m = big ? m * 0.5f : m;
    e = big ? e + 1 : e;
    const float z = (m - 1.0f) / (m + 1.0f);
    const float z2 = z * z;
    const float series = z * (2.88539008f + z2 * (0.961796694f + z2 * (0.577078016f
                        + z2 * (0.412198583f + z2 * 0.320598898f))));
    return (float)e + series;
}

/* 2^y for y <= 0: y = n + f with n = round(y), |f| <= 1/2; e^(f ln 2) by Taylor to degree 7
 * (error < 6e-9); 0 below 2^-125. */
static float exp2_poly(float y)
{
    const int below = y < -125.0f;
    y = below ? -125.0f : y;
    const int n = (int)(y - 0.5f);          /* round half down, for y <= 0 */
    const float t = (y - (float)n) * 0.693147181f;
    const float p = 1.0f + t * (1.0f + t * (0.5f + t * (0.166666667f + t * (0.0416666667f
                  + t * (0.00833333333f + t * (0.00138888889f + t * 0.000198412698f))))));
    const float scale = as_float((n + 127) << 23);
    return below ? 0.0f : p * scale;
}

/* Opacity of a segment of length `step` whose opacity per unit length is a in (0, 1]:
 * 1 - (1 - a)^step = 1 - 2^y, y = step log2(1 - a), without cancellation for small a.
 * log2(1 - a) is log2_poly's exponent plus 2 atanh(z) / ln 2; for a < 0.29 (1 - a in
 * (0.71, 1]: exponent 0) z = ((1 - a) - 1) / ((1 - a) + 1) = -a / (2 - a) is formed from a
 * itself, since the float32 1 - a keeps only a few bits of a small a (6 % of a = 1e-6).
 * 2^y = 2^n e^t, n = round(y), t = (y - n) ln 2, with e^t = 1 + q, q = expm1(t) by Taylor to
 * degree 7 (relative error < 2e-8 for |t| <= 0.347); for n = 0 (y > -1/2) the result is -q,
 * not 1 - (1 + q), which would cancel again. Both pieces meet continuously (to rounding) at
 * a = 0.29 and y = -1/2, so the result is monotone in a up to rounding and lies in [0, 1]. */
static float corrected_opacity(float a, float step)
{
    const float clear = 1.0f - a;
    const int opaque = !(clear > 1e-30f);
    const float safe = opaque ? 1.0f : clear;
    const int bits = as_int(safe);
    int e = ((bits >> 23) & 0xff) - 127;
    float m = as_float((bits & 0x007fffff) | 0x3f800000);
    const int big = m > 1.41421356f;
    m = big ? m * 0.5f : m;
    e = big ? e + 1 : e;
    const int small = a < 0.29f;
    e = small ? 0 : e;
    const float z = small ? -a / (2.0f - a) : (m - 1.0f) / (m + 1.0f);
    const float z2 = z * z;
    const float series = z * (2.88539008f + z2 * (0.961796694f + z2 * (0.577078016f
                        + z2 * (0.412198583f + z2 * 0.320598898f))));
    float y = step * ((float)e + series);           /* log2 of the transmittance, <= 0 */
    const int below = y < -125.0f;
    y = below ? -125.0f : y;
    const int n = (int)(y - 0.5f);                  /* round half down, for y <= 0 */
    const float t = (y - (float)n) * 0.693147181f;
    const float q = t * (1.0f + t * (0.5f + t * (0.166666667f + t * (0.0416666667f
                  + t * (0.00833333333f + t * (0.00138888889f + t * 0.000198412698f))))));
    const float scale = as_float((n + 127) << 23);
    const float c = n == 0 ? -q : 1.0f - scale * (1.0f + q);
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

/* x^e for x in [0, 1], e >= 1. */
static float pow_unit(float x, float e)
{
    return x > 1e-30f ? exp2_poly(e * log2_poly(x)) : 0.0f;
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
    const int4 blocks,                    /* SKIP_EMPTY: blocks per axis (x, y, z) */
    const int4 cell_max,                  /* largest cell base index per axis, padded volume */
    const float4 origin,                  /* voxel-index point of pixel (uc, vc) at depth 0 */
    const int uc, const int vc,           /* the pixel nearest the projected volume centre */
    const float4 du, const float4 dv,     /* change of the point per pixel column / row */
    const float4 dir,                     /* unit ray direction, voxel-index space */
    const float4 inv_dir,                 /* 1 / dir per axis (unused where parallel) */
    const int4 parallel,                  /* 1 where dir's component is (numerically) zero */
    const int nx, const int ny, const int nz,
    const float step,
    const float max_ray_opacity,          /* > 1: no early termination */
    const float value_min, const float value_scale, const int table_last,
    const float gradient_scale, const int gradient_last, /* scale: per (range unit / mm) */
    const float4 inv_2h,                  /* 1 / (2 dx R), ...: gradient in range units per mm */
    const float4 n0, const float4 n1, const float4 n2,  /* rows of the normal-to-eye matrix */
    const float4 phong,                   /* ambient, diffuse, specular, shininess */
    const float normal_eps, const int two_sided,  /* eps: range units per mm, like inv_2h */
    const int width, const int height,
    const float4 background,              /* premultiplied RGBA */
    __global float4 *out)
{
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
            float t = (value - value_min) * value_scale;
            t = t > 0.0f ? t : 0.0f;
            t = t < (float)table_last ? t : (float)table_last;
            int i0 = (int)t;
            i0 = i0 < table_last - 1 ? i0 : table_last - 1;
            const float ft = t - (float)i0;
            const float4 e0 = tf_table[i0], e1 = tf_table[i0 + 1];
            const float4 entry = e0 + ft * (e1 - e0);
            float a = entry.w * mask;
#if SHADED || GRADIENT_OPACITY
            const float grx = (scalar_at(scalar, gx + 1.0f, gy, gz, pnx, pny, max_x, max_y, max_z)
                             - scalar_at(scalar, gx - 1.0f, gy, gz, pnx, pny, max_x, max_y, max_z)) * inv_2h.x;
            const float gry = (scalar_at(scalar, gx, gy + 1.0f, gz, pnx, pny, max_x, max_y, max_z)
                             - scalar_at(scalar, gx, gy - 1.0f, gz, pnx, pny, max_x, max_y, max_z)) * inv_2h.y;
            const float grz = (scalar_at(scalar, gx, gy, gz + 1.0f, pnx, pny, max_x, max_y, max_z)
                             - scalar_at(scalar, gx, gy, gz - 1.0f, pnx, pny, max_x, max_y, max_z)) * inv_2h.z;
#endif
#if GRADIENT_OPACITY
            {
                const float g2 = grx * grx + gry * gry + grz * grz;
                const float gm = g2 > 0.0f ? g2 * rsqrt_newton(g2) : 0.0f;
                float tg = gm * gradient_scale;
                tg = tg < (float)gradient_last ? tg : (float)gradient_last;
                int j0 = (int)tg;
                j0 = j0 < gradient_last - 1 ? j0 : gradient_last - 1;
                const float fg = tg - (float)j0;
                a *= gradient_table[j0] + fg * (gradient_table[j0 + 1] - gradient_table[j0]);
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
            {
                /* n = -grad, to eye space, normalised; shorter than unit where |grad| is
                 * below normal_eps, so flat regions fade to ambient instead of speckling.
                 * grad is in range units per mm: e2 neither overflows nor underflows. */
                const float ex = -(n0.x * grx + n0.y * gry + n0.z * grz);
                const float ey = -(n1.x * grx + n1.y * gry + n1.z * grz);
                const float ez = -(n2.x * grx + n2.y * gry + n2.z * grz);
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
                const float D = phong.x + phong.y * dsum;
                const float S = phong.z * ssum;
                colour = colour * D + (float4)(S, S, S, 0.0f);
            }
#endif
            const float4 vs = (float4)(colour.x * a, colour.y * a, colour.z * a, a);
#else /* PRE_CLASSIFIED */
            float fx = x + 1.0f, fy = y + 1.0f, fz = z + 1.0f;   /* padded coordinates */
            int ix = (int)fx, iy = (int)fy, iz = (int)fz;
            ix = ix < 0 ? 0 : (ix > nx ? nx : ix);
            iy = iy < 0 ? 0 : (iy > ny ? ny : iy);
            iz = iz < 0 ? 0 : (iz > nz ? nz : iz);
            const float wx = fx - (float)ix, wy = fy - (float)iy, wz = fz - (float)iz;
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
            const sample_t s = c0 + wz * (c1 - c0);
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
