/* Per-volume preprocessing: gradients, classification, normal codes and run-length encoding.
 *
 * The same arithmetic, in the same order and precision, as the NumPy definitions the host
 * keeps as the reference (shading.gradients, TransferFunction.classify, shading.
 * quantize_normals, rle.encode_axis), so the codes and voxels agree bit for bit on a device
 * with correctly rounded float division (CPUs; GPUs are built with
 * -cl-fp32-correctly-rounded-divide-sqrt):
 *
 *   gradient   central differences / (2 h) inside, one-sided / h at the borders, 0 along an
 *              axis of one voxel (numpy.gradient, edge_order 1, in float32);
 *   opacity    integer data: the transfer function's float32 tables indexed by the value;
 *              float data: numpy.interp of the control points in double; times numpy.interp
 *              of |g| over the gradient-opacity points when there are some (double);
 *   voxel      premultiplied colour then opacity, float32 (or stored packed: float16 / unorm8);
 *   normal     n = -g, scaled by `unit` (a power of two of the largest |g|), projected on the
 *              octahedron, folded, and given the code of the nearest of the four cell centres
 *              around it ("no normal" where |g|^2 <= thr2 or g = 0).
 *
 * Specialised with -D:
 *   DTYPE      uchar, ushort, short or float: the volume's own type (never widened on the host)
 *   LUT        1: classify through tables of 2^bits entries (integer data), 0: interpolate
 *   LUT_BIAS   added to a value to index the tables (32768 for short, else 0)
 *   CHANNELS   1 (gray) or 3 (RGB)
 *   UNKNOWN_CODE  a normal-code cache entry not yet computed (shearwarp_cl.preprocess's)
 * Everything else (shading, gradient opacity, storage format) is a uniform argument.
 *
 * Volume layout: [z][y][x], x fastest. A scanline of principal axis `a` runs along object
 * axis i = PERMUTATIONS[a][0]; scanline s = k * nj + j (see shearwarp_cl/factor.py).
 */

#pragma OPENCL FP_CONTRACT OFF

#include "plain_builtins.h"

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real_t;
#else
typedef float real_t;
#endif

#define VALUE(d, index) ((float)(d)[index])

/* The volume's geometry, passed by value to every kernel. */
typedef struct {
    int n[3];        /* nx, ny, nz */
    int pad0;
    long stride[3];  /* 1, nx, nx * ny */
    float h[3];      /* spacing along x, y, z (mm) */
    float h2[3];     /* twice the spacing */
} geometry_t;

/* One gradient component: difference along `axis` at position p (numpy.gradient): central
 * inside, one-sided at either end, 0 along an axis of one voxel (both neighbours are the
 * voxel itself). */
static float difference(__global const DTYPE *data, long index, int p, int axis,
                        const geometry_t *g)
{
    const int last = g->n[axis] - 1;
    const long s = g->stride[axis];
    const long lo = p > 0 ? index - s : index;
    const long hi = p < last ? index + s : index;
    const float h = (p > 0 && p < last) ? g->h2[axis] : g->h[axis];
    return (VALUE(data, hi) - VALUE(data, lo)) / h;
}

static float3 gradient(__global const DTYPE *data, long index, int x, int y, int z,
                       const geometry_t *g)
{
    return (float3)(difference(data, index, x, 0, g), difference(data, index, y, 1, g),
                    difference(data, index, z, 2, g));
}

#define INTERP_REAL real_t
#include "interp_points.h"

/* The transfer function: tables (LUT) or control points, optional gradient opacity. */
typedef struct {
    __global const float *alpha_table;   /* LUT: float32 entries */
    __global const float *color_table;   /* LUT: CHANNELS floats an entry */
    __global const real_t *points;       /* interpolation: x, y, slope arrays, see host */
    int opacity_count, color_count, gradient_count;  /* point counts; gradient 0 = none */
} transfer_t;

/* Opacity of the voxel at `index` (and its gradient magnitude factor). */
static float voxel_alpha(__global const DTYPE *data, long index, const transfer_t *tf,
                         float3 grad)
{
    float alpha;
#if LUT
    alpha = tf->alpha_table[(int)data[index] + LUT_BIAS];
#else
    const int n = tf->opacity_count;
    alpha = (float)interp_points((real_t)data[index], tf->points, n);
#endif
    if (tf->gradient_count > 0) {
        const int base = 3 * (tf->opacity_count + CHANNELS * tf->color_count);
        const int n = tf->gradient_count;
        const float m = SQRT((grad.x * grad.x + grad.y * grad.y) + grad.z * grad.z);
        alpha = (float)((real_t)alpha * interp_points((real_t)m, tf->points + base, n));
    }
    return alpha;
}

#if CHANNELS == 1
typedef float2 voxel_t;
#else
typedef float4 voxel_t;
#endif

/* Premultiplied colour then opacity. */
static voxel_t voxel_value(__global const DTYPE *data, long index, const transfer_t *tf,
                           float alpha)
{
#if LUT
    const int v = (int)data[index] + LUT_BIAS;
#if CHANNELS == 1
    return (float2)(tf->color_table[v] * alpha, alpha);
#else
    return (float4)(tf->color_table[3 * v] * alpha, tf->color_table[3 * v + 1] * alpha,
                    tf->color_table[3 * v + 2] * alpha, alpha);
#endif
#else
    const real_t x = (real_t)data[index];
    const int no = tf->opacity_count, nc = tf->color_count;
    __global const real_t *c = tf->points + 3 * no;  /* per channel: x, y, slope of nc */
    float col[CHANNELS];
    for (int ch = 0; ch < CHANNELS; ch++) {
        __global const real_t *p = c + 3 * nc * ch;
        col[ch] = (float)interp_points(x, p, nc);
    }
#if CHANNELS == 1
    return (float2)(col[0] * alpha, alpha);
#else
    return (float4)(col[0] * alpha, col[1] * alpha, col[2] * alpha, alpha);
#endif
#endif
}

/* |x| and copysign(a, x) as bit operations (the builtins may become calls in PoCL). */
static float abs_bits(float x)
{
    return as_float(as_uint(x) & 0x7fffffffu);
}

static float copysign_bits(float a, float x)
{
    return as_float((as_uint(a) & 0x7fffffffu) | (as_uint(x) & 0x80000000u));
}

/* Octahedral code of n = -grad (shading.quantize_normals, precise). `centres` holds the unit
 * vector of each of the p * p cells; p * p is "no normal". */
static ushort normal_code(float3 grad, real_t unit, real_t thr2, int p,
                          __global const float4 *centres)
{
    const real_t cx = (real_t)grad.x * unit, cy = (real_t)grad.y * unit,
                 cz = (real_t)grad.z * unit;
    const float c0 = (float)cx, c1 = (float)cy, c2 = (float)cz;
    const float l1 = (abs_bits(c0) + abs_bits(c1)) + abs_bits(c2);
    if ((cx * cx + cy * cy) + cz * cz <= thr2 || l1 == 0.0f)
        return (ushort)(p * p);
    const float s = -1.0f / l1;
    const float nx = c0 * s, ny = c1 * s, nz = c2 * s;
    const int lower = nz < 0.0f;
    const float px = lower ? copysign_bits(1.0f - abs_bits(ny), nx) : nx;
    const float py = lower ? copysign_bits(1.0f - abs_bits(nx), ny) : ny;
    const float half_p = 0.5f * (float)p;
    const float u = (px + 1.0f) * half_p - 0.5f;
    const float v = (py + 1.0f) * half_p - 0.5f;
    const float top = (float)(p - 2);
    const int iu = (int)(u < 0.0f ? 0.0f : (u > top ? top : u));
    const int iv = (int)(v < 0.0f ? 0.0f : (v > top ? top : v));
    const int base = iu * p + iv;
    const float4 t0 = centres[base], t1 = centres[base + 1], t2 = centres[base + p],
                 t3 = centres[base + p + 1];
    const float d0 = (t0.x * nx + t0.y * ny) + t0.z * nz;
    const float d1 = (t1.x * nx + t1.y * ny) + t1.z * nz;
    const float d2 = (t2.x * nx + t2.y * ny) + t2.z * nz;
    const float d3 = (t3.x * nx + t3.y * ny) + t3.z * nz;
    /* the first strictly better candidate wins, in the order base, +1, +p, +p+1 */
    int code = base;
    float best = d0;
    code = d1 > best ? base + 1 : code;
    best = d1 > best ? d1 : best;
    code = d2 > best ? base + p : code;
    best = d2 > best ? d2 : best;
    code = d3 > best ? base + p + 1 : code;
    return (ushort)code;
}

/* ---- kernels ------------------------------------------------------------------------- */

/* Eight neighbouring voxels of an x row at once (normal_codes8). */
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
/* DTYPE8_u: eight values of the volume's type at its own alignment (plain_builtins.h) */
typedef CAT(DTYPE, 8) DTYPE8_t;
typedef DTYPE8_t DTYPE8_u __attribute__((aligned(sizeof(DTYPE))));
typedef ushort8 ushort8_u __attribute__((aligned(2)));

static float8 abs_bits8(float8 x)
{
    return as_float8(as_uint8(x) & 0x7fffffffu);
}

/* The values at x .. x + 7 of the x row at `row`, each position clamped into [0, nx). */
static float8 row_values8(__global const DTYPE *row, int x, int nx)
{
    if (x >= 0 && x + 8 <= nx)
        return convert_float8(*(__global const DTYPE8_u *)(row + x));
    const int8 c = (int8)(x) + (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    const int8 k = c < 0 ? (int8)(0) : (c >= nx ? (int8)(nx - 1) : c);
    return (float8)((float)row[k.s0], (float)row[k.s1], (float)row[k.s2], (float)row[k.s3],
                    (float)row[k.s4], (float)row[k.s5], (float)row[k.s6], (float)row[k.s7]);
}

/* The x, y, z of the cell centres at the eight codes of `code`, as three vectors. */
static void centres8(__global const float4 *centres, int8 code, float8 *cx, float8 *cy,
                     float8 *cz)
{
    const float4 c0 = centres[code.s0], c1 = centres[code.s1], c2 = centres[code.s2],
                 c3 = centres[code.s3], c4 = centres[code.s4], c5 = centres[code.s5],
                 c6 = centres[code.s6], c7 = centres[code.s7];
    *cx = (float8)(c0.x, c1.x, c2.x, c3.x, c4.x, c5.x, c6.x, c7.x);
    *cy = (float8)(c0.y, c1.y, c2.y, c3.y, c4.y, c5.y, c6.y, c7.y);
    *cz = (float8)(c0.z, c1.z, c2.z, c3.z, c4.z, c5.z, c6.z, c7.z);
}

/* The normal codes of voxels x0 .. x0 + 7 of x row `row` = z * ny + y (lanes past the row's
 * end hold nothing to keep): gradient() and normal_code() lane by lane in the same
 * operations, so bit for bit their codes. PoCL vectorised neither scalar function across
 * work-items (one voxel a work-item: 172 ms for every code of the MRI head, 181 x 217 x 181;
 * eight as these vectors: 38-50 ms). */
static ushort8 normal_codes8(__global const DTYPE *data, const geometry_t *gp, int row, int x0,
                             real_t unit, real_t thr2, int p, __global const float4 *centres)
{
    const geometry_t g = *gp;
    const int nx = g.n[0], ny = g.n[1], nz = g.n[2];
    const int y = row % ny, z = row / ny;
    __global const DTYPE *here = data + (long)row * nx;
    const float8 mid = row_values8(here, x0, nx);
    /* difference(): central inside, one-sided at either end (lanes past nx are not stored) */
    const int8 x = (int8)(x0) + (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    const int8 has_left = x > 0, has_right = x < nx - 1;
    const float8 lo_x = has_left ? row_values8(here, x0 - 1, nx) : mid;
    const float8 hi_x = has_right ? row_values8(here, x0 + 1, nx) : mid;
    const float8 gx = (hi_x - lo_x) / ((has_left & has_right) ? (float8)(g.h2[0])
                                                              : (float8)(g.h[0]));
    const long sy = g.stride[1], sz = g.stride[2];
    const float8 lo_y = y > 0 ? row_values8(here - sy, x0, nx) : mid;
    const float8 hi_y = y < ny - 1 ? row_values8(here + sy, x0, nx) : mid;
    const float8 gy = (hi_y - lo_y) / ((y > 0 && y < ny - 1) ? g.h2[1] : g.h[1]);
    const float8 lo_z = z > 0 ? row_values8(here - sz, x0, nx) : mid;
    const float8 hi_z = z < nz - 1 ? row_values8(here + sz, x0, nx) : mid;
    const float8 gz = (hi_z - lo_z) / ((z > 0 && z < nz - 1) ? g.h2[2] : g.h[2]);

    /* normal_code, lane by lane. `unit` is a power of two, so (float)(g * unit) is g * unit
     * in float, and the threshold's sum, in real_t as there, is taken lane by lane (PoCL's
     * conversions of double8 are calls). "No normal" lanes divide by 1 and are replaced. */
    const float unit_f = (float)unit;
    const float8 c0 = gx * unit_f, c1 = gy * unit_f, c2 = gz * unit_f;
#define FAINT(l) -(int)(((real_t)c0.s##l * (real_t)c0.s##l + (real_t)c1.s##l * (real_t)c1.s##l) \
                        + (real_t)c2.s##l * (real_t)c2.s##l <= thr2)
    const int8 faint = (int8)(FAINT(0), FAINT(1), FAINT(2), FAINT(3), FAINT(4), FAINT(5),
                              FAINT(6), FAINT(7));
#undef FAINT
    const float8 l1 = (abs_bits8(c0) + abs_bits8(c1)) + abs_bits8(c2);
    const int8 none = faint | (l1 == 0.0f);
    const float8 s = -1.0f / (none ? (float8)(1.0f) : l1);
    const float8 nx_ = c0 * s, ny_ = c1 * s, nz_ = c2 * s;
    const int8 lower = nz_ < 0.0f;
    /* copysign_bits(1 - |a|, b): 1 - |a| is never negative */
    const float8 px = lower ? as_float8(as_uint8(1.0f - abs_bits8(ny_))
                                        | (as_uint8(nx_) & 0x80000000u)) : nx_;
    const float8 py = lower ? as_float8(as_uint8(1.0f - abs_bits8(nx_))
                                        | (as_uint8(ny_) & 0x80000000u)) : ny_;
    const float half_p = 0.5f * (float)p;
    const float8 u = (px + 1.0f) * half_p - 0.5f;
    const float8 v = (py + 1.0f) * half_p - 0.5f;
    const float top = (float)(p - 2);
    const int8 iu = convert_int8(u < 0.0f ? (float8)(0.0f) : (u > top ? (float8)(top) : u));
    const int8 iv = convert_int8(v < 0.0f ? (float8)(0.0f) : (v > top ? (float8)(top) : v));
    const int8 base = iu * p + iv;
    const int8 candidate[4] = {base, base + 1, base + p, base + p + 1};
    int8 code = base;
    float8 best;
    for (int c = 0; c < 4; ++c) {
        float8 tx, ty, tz;
        centres8(centres, candidate[c], &tx, &ty, &tz);
        const float8 d = (tx * nx_ + ty * ny_) + tz * nz_;
        /* the first strictly better candidate wins, in the order base, +1, +p, +p+1 */
        if (c == 0) {
            best = d;
        } else {
            code = d > best ? candidate[c] : code;
            best = d > best ? d : best;
        }
    }
    return convert_ushort8(none ? (int8)(p * p) : code);
}

/* The eight-voxel kernels' work-item (g, row): voxels x0 = 8g .. 8g + 7 of x row `row` =
 * z * ny + y. Returns how many of them lie in the row (0: a padding work-item). */
static int row_lanes8(const geometry_t *g, int *row, int *x0)
{
    *x0 = 8 * get_global_id(0);
    *row = get_global_id(1);
    if (*x0 >= g->n[0] || *row >= g->n[1] * g->n[2])
        return 0;
    return g->n[0] - *x0 < 8 ? g->n[0] - *x0 : 8;
}

/* Every voxel's normal code into `codes` ([z][y][x]): the shading cache filled at once, for
 * volumes whose encodings store a large part of their voxels (shearwarp_cl.preprocess's
 * DENSE_CODES_FRACTION). */
__kernel void normal_codes_dense(__global const DTYPE *data, const geometry_t g, real_t unit,
                                 real_t thr2, int p, __global const float4 *centres,
                                 __global ushort *codes)
{
    int row, x0;
    const int lanes = row_lanes8(&g, &row, &x0);
    if (lanes == 0)
        return;
    const ushort8 out = normal_codes8(data, &g, row, x0, unit, thr2, p, centres);
    __global ushort *to = codes + (long)row * g.n[0] + x0;
    if (lanes == 8) {
        *(__global ushort8_u *)to = out;
    } else {
        const ushort code[8] = {out.s0, out.s1, out.s2, out.s3, out.s4, out.s5, out.s6, out.s7};
        for (int l = 0; l < lanes; ++l)
            to[l] = code[l];
    }
}

/* Largest |g|^2 (in double where the device has it) of each x row: out[z * ny + y]. */
__kernel void gradient_max(__global const DTYPE *data, const geometry_t g,
                           __global real_t *out)
{
    const int row = get_global_id(0);
    if (row >= g.n[1] * g.n[2])
        return;
    const int y = row % g.n[1], z = row / g.n[1];
    const long base = (long)row * g.n[0];
    real_t best = 0;
    for (int x = 0; x < g.n[0]; x++) {
        const float3 d = gradient(data, base + x, x, y, z, &g);
        const real_t q = ((real_t)d.x * d.x + (real_t)d.y * d.y) + (real_t)d.z * d.z;
        best = q > best ? q : best;
    }
    out[row] = best;
}

/* Every voxel's classified value (float32) and, when `shaded`, normal code: one x row a
 * work-item. */
__kernel void classify_dense(__global const DTYPE *data, const geometry_t g,
                             __global const float *alpha_table, __global const float *color_table,
                             __global const real_t *points, int opacity_count, int color_count,
                             int gradient_count, int shaded, real_t unit, real_t thr2, int p,
                             __global const float4 *centres,
                             __global voxel_t *voxels, __global ushort *normals)
{
    const int row = get_global_id(0);
    if (row >= g.n[1] * g.n[2])
        return;
    const transfer_t tf = {alpha_table, color_table, points, opacity_count, color_count,
                           gradient_count};
    const int y = row % g.n[1], z = row / g.n[1];
    const long base = (long)row * g.n[0];
    const int need_gradient = shaded || gradient_count > 0;
    for (int x = 0; x < g.n[0]; x++) {
        const long index = base + x;
        const float3 d = need_gradient ? gradient(data, index, x, y, z, &g) : (float3)(0.0f);
        const float alpha = voxel_alpha(data, index, &tf, d);
        voxels[index] = voxel_value(data, index, &tf, alpha);
        if (shaded)
            normals[index] = normal_code(d, unit, thr2, p, centres);
    }
}

/* The scanlines of a principal axis: object axes (ai, aj, ak) = PERMUTATIONS[axis] become
 * (i, j, k); scanline s = k * nj + j runs along i. Work-item (gid0, gid1) is (j, k), or (k, j)
 * when `swap`, so that neighbouring work-items read neighbouring voxels in memory. */
typedef struct {
    int ai, aj, ak;
    int ni, nj, nk;
    int swap;
} scan_t;

/* Scanline index s of this work-item, its first voxel, and its first voxel's (x, y, z);
 * -1 when the work-item is padding. */
static int scanline(const scan_t *sc, const geometry_t *g, long *index, int *pos)
{
    const int a = get_global_id(0), b = get_global_id(1);
    const int j = sc->swap ? b : a, k = sc->swap ? a : b;
    if (j >= sc->nj || k >= sc->nk)
        return -1;
    pos[0] = pos[1] = pos[2] = 0;
    pos[sc->aj] = j;
    pos[sc->ak] = k;
    *index = j * g->stride[sc->aj] + k * g->stride[sc->ak];
    return k * sc->nj + j;
}

/* Run lengths are bytes (shearwarp_cl/rle.py's MAX_RUN): a longer run is written as MAX_RUN, 0,
 * MAX_RUN, 0, ..., rest, the zero-length runs being of the other kind. */
#define MAX_RUN 255
#define RUN_BYTES(length) (1 + 2 * (((length) > 0 ? (length) - 1 : 0) / MAX_RUN))
#define RUN_BYTES8(length) (1 + 2 * (((length) > 0 ? (length) - 1 : (int8)(0)) / MAX_RUN))

/* Write a run of `length` at run_lengths[run], split as needed; returns the next index. */
static int put_run(__global uchar *run_lengths, int run, int length)
{
    for (; length > MAX_RUN; length -= MAX_RUN) {
        run_lengths[run++] = MAX_RUN;
        run_lengths[run++] = 0;
    }
    run_lengths[run++] = (uchar)length;
    return run;
}

/* The run-counting kernel, in two builds of one text (kernels/preprocess_scan.h):
 * count_runs walks each work-item's scanline on its own; count_runs_lockstep makes a
 * work-group's work-items take each step along i together (a barrier per step), so one
 * cache line of neighbouring scanlines serves them all. That pays where the step along i is
 * a large power of two in memory: walking alone, every step then lands in the same few cache
 * sets and each line is fetched again from far away for every scanline. (The encoding pass
 * ran slower so, 1.1 -> 1.5 s at 512^3: its work on the stored voxels dominates there.) */
#define LOCKSTEP 0
#define SCAN_KERNEL(name) name
#include "preprocess_scan.h"
#undef LOCKSTEP
#undef SCAN_KERNEL
#define LOCKSTEP 1
#define SCAN_KERNEL(name) name##_lockstep
#include "preprocess_scan.h"

/* count_runs for eight scanlines a work-item whose voxels lie side by side along x (the
 * scanlines of principal axes x and y, neighbours along x: `swap` says which of j, k that
 * is), as int8 lanes: each step along i loads the eight voxels in one vector and classifies
 * them through the table (LUT builds, no gradient opacity: the host launches it for those
 * alone). The same counts as count_runs, lane by lane. PoCL ran neither scalar version
 * vectorised: on the 256^3 phantom count_runs took 52 ms along y (lockstep) and 24 along x. */
#if LUT
#ifdef __clang__
#define TO_INT8(v) __builtin_convertvector((v), int8)  /* PoCL's convert_int8 is a call */
#else
#define TO_INT8(v) convert_int8(v)
#endif
__kernel void count_runs8(__global const DTYPE *data, const geometry_t g, const scan_t sc,
                          __global const float *alpha_table, float min_opacity,
                          __global int4 *counts)
{
    const int lanes0 = 8 * get_global_id(0), other = get_global_id(1);
    /* the lanes' dimension (of j, k) runs along x: stride 1 */
    const int n_lanes = sc.swap ? sc.nk : sc.nj, n_other = sc.swap ? sc.nj : sc.nk;
    if (lanes0 >= n_lanes || other >= n_other)
        return;
    const int a_other = sc.swap ? sc.aj : sc.ak;
    const long base = (long)lanes0 + (long)other * g.stride[a_other];
    const long step = g.stride[sc.ai];
    const int ni = sc.ni;
    const int whole = lanes0 + 8 <= n_lanes;
    /* lanes past the last scanline read the last one's voxels and are not stored */
    const int8 lane = (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    const int8 clamped = lanes0 + lane < n_lanes ? lane : (int8)(n_lanes - 1 - lanes0);
    int8 stored = 0, runs = 0, length = 0, previous = 0, first = ni, last = -1;
    for (int i = 0; i < ni; i++) {
        __global const DTYPE *at = data + base + (long)i * step;
        int8 v;
        if (whole) {
            v = TO_INT8(*(__global const DTYPE8_u *)at);
        } else {
            v = (int8)(at[clamped.s0], at[clamped.s1], at[clamped.s2], at[clamped.s3],
                       at[clamped.s4], at[clamped.s5], at[clamped.s6], at[clamped.s7]);
        }
        v += LUT_BIAS;
        const float8 alpha = (float8)(alpha_table[v.s0], alpha_table[v.s1], alpha_table[v.s2],
                                      alpha_table[v.s3], alpha_table[v.s4], alpha_table[v.s5],
                                      alpha_table[v.s6], alpha_table[v.s7]);
        const int8 keep = (alpha > min_opacity) & 1;
        const int8 changed = keep != previous;
        runs += changed ? RUN_BYTES8(length) : 0;
        length = changed ? 0 : length;
        previous = keep;
        length += 1;
        stored += keep;
        first = (keep != 0 && first == ni) ? (int8)(i) : first;
        last = keep != 0 ? (int8)(i) : last;
    }
    /* the last run, and an empty transparent one after a stored one */
    runs += RUN_BYTES8(length) + previous;
    const int s0 = sc.swap ? lanes0 * sc.nj + other : other * sc.nj + lanes0;
    const int lane_step = sc.swap ? sc.nj : 1;  /* scanline s = k * nj + j */
    const int4 c[8] = {(int4)(stored.s0, runs.s0, first.s0, last.s0),
                       (int4)(stored.s1, runs.s1, first.s1, last.s1),
                       (int4)(stored.s2, runs.s2, first.s2, last.s2),
                       (int4)(stored.s3, runs.s3, first.s3, last.s3),
                       (int4)(stored.s4, runs.s4, first.s4, last.s4),
                       (int4)(stored.s5, runs.s5, first.s5, last.s5),
                       (int4)(stored.s6, runs.s6, first.s6, last.s6),
                       (int4)(stored.s7, runs.s7, first.s7, last.s7)};
    for (int l = 0; l < 8 && lanes0 + l < n_lanes; ++l)
        counts[s0 + l * lane_step] = c[l];
}
#endif

/* Per scanline: its run lengths, stored voxels (packed as `format`: 0 float32, 1 float16,
 * 2 unorm8, 3 palette8 with a gray palette index function) and, when `shaded`, their normal
 * codes, at the offsets the counts implied. Only the stretch between the first and the last
 * stored voxel is classified again.
 *
 * A normal code depends on the volume alone, while computing it (the gradient, then the
 * nearest of four octahedral cells) was most of this kernel's time: on the MRI head 85 % of
 * an axis's encoding. So when `cache_codes`, `codes` holds every voxel's code once computed
 * (UNKNOWN_CODE before), and each axis, threshold or transfer function after the first
 * computes only the codes of voxels no earlier encoding stored. */
__kernel void encode_runs(__global const DTYPE *data, const geometry_t g, const scan_t sc,
                          __global const float *alpha_table, __global const float *color_table,
                          __global const real_t *points, int opacity_count, int color_count,
                          int gradient_count, float min_opacity,
                          int shaded, real_t unit, real_t thr2, int p,
                          __global const float4 *centres, int cache_codes,
                          __global ushort *codes, __global const int4 *counts,
                          __global const int *run_offsets, __global const int *voxel_offsets,
                          int format, __global uchar *run_lengths,
                          __global uchar *voxels, __global ushort *normals)
{
    int pos[3];
    long index;
    const int s = scanline(&sc, &g, &index, pos);
    if (s < 0)
        return;
    const transfer_t tf = {alpha_table, color_table, points, opacity_count, color_count,
                           gradient_count};
    const int4 count = counts[s];
    int run = run_offsets[s], out = voxel_offsets[s];
    if (count.x == 0) {
        put_run(run_lengths, run, sc.ni);
        return;
    }
    run = put_run(run_lengths, run, count.z);  /* leading transparent run, maybe empty */
    const long step = g.stride[sc.ai];
    index += count.z * step;
    int previous = 1, length = 0;
    for (int i = count.z; i <= count.w; i++, index += step) {
        pos[sc.ai] = i;
        float3 d = (float3)(0.0f);
        if (gradient_count > 0)
            d = gradient(data, index, pos[0], pos[1], pos[2], &g);
        const float alpha = voxel_alpha(data, index, &tf, d);
        const int keep = alpha > min_opacity;
        if (keep != previous) {
            run = put_run(run_lengths, run, length);
            length = 0;
            previous = keep;
        }
        length++;
        if (!keep)
            continue;
#if CHANNELS == 1
        /* palette8 records (format 3, a palette's index function): its colour unpremultiplied
         * (times 1, exactly), the index, stored as unorm8 beside the opacity */
        const voxel_t v = format == 3 ? (voxel_t)(voxel_value(data, index, &tf, 1.0f).x, alpha)
                                      : voxel_value(data, index, &tf, alpha);
#else
        const voxel_t v = voxel_value(data, index, &tf, alpha);
#endif
        if (format == 0) {
            ((__global voxel_t *)voxels)[out] = v;
        } else if (format == 1) {
#if CHANNELS == 1
            vstore_half2_rte(v, out, (__global half *)voxels);
#else
            vstore_half4_rte(v, out, (__global half *)voxels);
#endif
        } else {
            /* numpy: rint(clip(v, 0, 1) * 255) */
            voxel_t c = v < (voxel_t)(0.0f) ? (voxel_t)(0.0f) : v;
            c = c > (voxel_t)(1.0f) ? (voxel_t)(1.0f) : c;
#if CHANNELS == 1
            STORE(uchar2, convert_uchar2(RINT_SMALL(c * 255.0f)), voxels + 2 * out);
#else
            STORE(uchar4, convert_uchar4(RINT_SMALL(c * 255.0f)), voxels + 4 * out);
#endif
        }
        if (shaded) {
            ushort code = cache_codes ? codes[index] : (ushort)UNKNOWN_CODE;
            if (code == UNKNOWN_CODE) {
                if (gradient_count == 0)
                    d = gradient(data, index, pos[0], pos[1], pos[2], &g);
                code = normal_code(d, unit, thr2, p, centres);
                if (cache_codes)
                    codes[index] = code;
            }
            normals[out] = code;
        }
        out++;
    }
    run = put_run(run_lengths, run, length);             /* the last stored run */
    put_run(run_lengths, run, sc.ni - 1 - count.w);  /* trailing transparent, maybe empty */
}

/* ---- fields for on-the-fly classification (the compositing kernel's SOURCE=1) ---------- */

/* Every voxel's value beside its normal code (as encode_runs gives the stored ones' codes),
 * the record the shaded on-the-fly compositing kernel reads (kernels/source_volume.h's
 * source_voxel_t). The codes are quantised once per volume; the transfer function does not
 * enter. (One x row a work-item, a voxel at a time, this took 167 ms on the MRI head.) */
typedef struct {
    DTYPE value;
    ushort normal;
} voxel_record_t;

__kernel void voxel_records_dense(__global const DTYPE *data, const geometry_t g, real_t unit,
                                  real_t thr2, int p, __global const float4 *centres,
                                  __global voxel_record_t *records)
{
    int row, x0;
    const int lanes = row_lanes8(&g, &row, &x0);
    if (lanes == 0)
        return;
    const ushort8 out = normal_codes8(data, &g, row, x0, unit, thr2, p, centres);
    const ushort code[8] = {out.s0, out.s1, out.s2, out.s3, out.s4, out.s5, out.s6, out.s7};
    const long base = (long)row * g.n[0] + x0;
    for (int l = 0; l < lanes; ++l) {
        voxel_record_t r;
        r.value = data[base + l];
        r.normal = code[l];
        records[base + l] = r;
    }
}

/* Every voxel's gradient magnitude |g| (float32, as voxel_alpha computes it for gradient
 * opacity): one x row a work-item. */
__kernel void gradient_magnitude_dense(__global const DTYPE *data, const geometry_t g,
                                       __global float *magnitude)
{
    const int row = get_global_id(0);
    if (row >= g.n[1] * g.n[2])
        return;
    const int y = row % g.n[1], z = row / g.n[1];
    const long base = (long)row * g.n[0];
    for (int x = 0; x < g.n[0]; x++) {
        const float3 d = gradient(data, base + x, x, y, z, &g);
        magnitude[base + x] = SQRT((d.x * d.x + d.y * d.y) + d.z * d.z);
    }
}
