/* Shear-warp compositing for parallel projection (Lacroute & Levoy '94).
 *
 * A work-item owns whole intermediate-image scanlines and composites every slice into them,
 * front to back, so no two work-items ever touch the same pixel. For slice k, intermediate
 * row y is the bilinear blend of voxel rows j1 = y - shift_j (weight 1 - frac_j) and
 * j0 = j1 - 1 (weight frac_j); pixel x blends voxels i = x - shift_i (weight 1 - frac_i) and
 * i - 1 (weight frac_i). All pixels of a slice share those weights.
 *
 * Specialised at build time with -D rather than copied:
 *   CHANNELS           1 (gray: pixel and voxel are (c, a)) or 3 ((r, g, b, a))
 *   SHADED             0/1: voxel colour = stored colour * D[n] + opacity * S[n]
 *   SKIP_RUNS          0/1: step over transparent voxel runs of both rows at once
 *   SKIP_OPAQUE        0/1: follow skip links over opaque intermediate pixels
 *   CORRECTION_SIZE    entries - 1 of the opacity-correction ratio table
 *   ROWS               intermediate scanlines per work-item
 *   VOXEL_FORMAT       storage of the classified voxels: 0 float32, 1 float16, 2 8-bit unorm
 * With both skips off the kernel visits every pixel of every slice and gives the same image.
 *
 * Inner loops use plain arithmetic and ?: (no fma/mix/clamp): PoCL may turn builtins into
 * calls that block vectorisation.
 */

#if CHANNELS == 1
typedef float2 sample_t;
#define ALPHA(v) ((v).y)
#define ZERO_SAMPLE ((float2)(0.0f, 0.0f))
#define VLOAD_HALF vload_half2
typedef uchar2 unorm8_t;
#define CONVERT_UNORM8 convert_float2
#else
typedef float4 sample_t;
#define ALPHA(v) ((v).w)
#define ZERO_SAMPLE ((float4)(0.0f, 0.0f, 0.0f, 0.0f))
#define VLOAD_HALF vload_half4
typedef uchar4 unorm8_t;
#define CONVERT_UNORM8 convert_float4
#endif

#include "shade_voxel.h"

/* The stored voxel record, as the host packed it. */
#if VOXEL_FORMAT == 0
typedef sample_t voxel_t;
#define DECODE_VOXEL(voxels, index) ((voxels)[index])
#elif VOXEL_FORMAT == 1
typedef half voxel_t;
#define DECODE_VOXEL(voxels, index) VLOAD_HALF((index), (voxels))
#else
typedef unorm8_t voxel_t;
#define DECODE_VOXEL(voxels, index) (CONVERT_UNORM8((voxels)[index]) * (1.0f / 255.0f))
#endif

/* Where one voxel scanline's run walk stands. Runs alternate transparent / stored, starting
 * with a (possibly empty) transparent run; `stored` tells which kind [start, end) is. */
typedef struct {
    int run;     /* index of the current run in run_lengths */
    int start;   /* first voxel of the current run */
    int end;     /* one past its last voxel */
    int voxel;   /* index in voxels of the voxel at `start` (of the next stored run when transparent) */
    int stored;
    int present; /* 0 when the row lies outside the volume: every voxel is transparent */
} cursor_t;

static cursor_t cursor_open(__global const ushort *run_lengths, __global const int *run_offsets,
                            __global const int *voxel_offsets, int scanline, int present, int ni)
{
    cursor_t c;
    c.present = present;
    c.start = 0;
    c.stored = 0;
    if (present) {
        c.run = run_offsets[scanline];
        c.end = run_lengths[c.run];
        c.voxel = voxel_offsets[scanline];
    } else {
        c.run = 0;
        c.end = ni + 1;
        c.voxel = 0;
    }
    return c;
}

/* Move forward until voxel i lies in the current run (or the scanline has ended). */
static void cursor_seek(cursor_t *c, __global const ushort *run_lengths, int i, int ni)
{
    while (c->present && i >= c->end && c->end < ni) {
        if (c->stored)
            c->voxel += c->end - c->start;
        c->start = c->end;
        c->run += 1;
        c->end += run_lengths[c->run];
        c->stored = !c->stored;
    }
}

static sample_t cursor_sample(const cursor_t *c, int i, __global const voxel_t *voxels
#if SHADED
                              , __global const ushort *normals, __global const float2 *shade
#endif
                              )
{
    if (!(c->stored && i < c->end && i >= c->start))
        return ZERO_SAMPLE;
    int index = c->voxel + (i - c->start);
    sample_t v = DECODE_VOXEL(voxels, index);
#if SHADED
    v = shade_voxel(v, shade[normals[index]]);
#endif
    return v;
}

/* First voxel index at which this row may hold a stored voxel at or after the cursor. */
static int cursor_next_stored(const cursor_t *c, int i, int ni)
{
    if (!c->present)
        return ni + 1;
    if (c->stored && i < c->end)
        return i;
    return c->end >= ni ? ni + 1 : c->end;
}

#if SHADED
#define SAMPLE(c, i) cursor_sample(&(c), (i), voxels, normals, shade)
#else
#define SAMPLE(c, i) cursor_sample(&(c), (i), voxels)
#endif

__kernel void composite(
    __global const ushort *run_lengths,   /* all scanlines' runs */
    __global const int *run_offsets,      /* per voxel scanline k * nj + j */
    __global const int *voxel_offsets,    /* per voxel scanline */
    __global const voxel_t *voxels,      /* stored voxels, premultiplied colour then opacity */
    __global const ushort *normals,       /* per stored voxel (unused when unshaded) */
    __global const float2 *shade,         /* per normal code: (diffuse factor, specular) */
    __global const int2 *slice_shift,     /* per slice, in compositing order: floor(t_i), floor(t_j) */
    __global const float2 *slice_frac,    /* per slice: t - floor(t) */
    __global const float *correction,     /* ratio alpha'/alpha over alpha in [0, 1] */
    const int ni, const int nj, const int nk,
    const int k_first, const int k_step,
    const int width, const int height,
    const float max_ray_opacity,
    __global sample_t *image,             /* width * height intermediate pixels */
    __global int *skip)                   /* (width + 1) * height skip links, 0 = not opaque */
{
    /* A work-item owns ROWS consecutive scanlines and, slice by slice, composites them one
     * after the other: the voxel row shared by two neighbouring scanlines is then read once
     * from memory and once more from cache, instead of twice from memory. */
    const int y_first = get_global_id(0) * ROWS;
    if (y_first >= height)
        return;
    const int y_end = y_first + ROWS < height ? y_first + ROWS : height;
    for (int y = y_first; y < y_end; ++y) {
        __global sample_t *row = image + (size_t)y * width;
        __global int *links = skip + (size_t)y * (width + 1);
        for (int x = 0; x < width; ++x)
            row[x] = ZERO_SAMPLE;
        for (int x = 0; x <= width; ++x)
            links[x] = 0;
    }

    for (int s = 0; s < nk; ++s) {
        const int k = k_first + s * k_step;
        const int2 shift = slice_shift[s];
        const float2 frac = slice_frac[s];
      for (int y = y_first; y < y_end; ++y) {
        __global sample_t *row = image + (size_t)y * width;
        __global int *links = skip + (size_t)y * (width + 1);
        const int j1 = y - shift.y;
        const int j0 = j1 - 1;
        const int has0 = j0 >= 0 && j0 < nj;
        const int has1 = j1 >= 0 && j1 < nj;
        if (!has0 && !has1)
            continue;
        const float w0 = frac.y, w1 = 1.0f - frac.y;      /* row weights */
        const float wl = frac.x, wr = 1.0f - frac.x;      /* left (i - 1), right (i) */
        cursor_t c0 = cursor_open(run_lengths, run_offsets, voxel_offsets, k * nj + j0, has0, ni);
        cursor_t c1 = cursor_open(run_lengths, run_offsets, voxel_offsets, k * nj + j1, has1, ni);
        sample_t left0 = ZERO_SAMPLE, left1 = ZERO_SAMPLE;
        int i = 0;
        while (i <= ni) {
            int x = shift.x + i;
#if SKIP_OPAQUE
            if (links[x] != 0) {
                /* Find the first non-opaque pixel, then point every link on the way at it
                 * (path compression), so a run of opaque pixels costs one step next slice. */
                int next = links[x];
                while (links[next] != 0)
                    next = links[next];
                for (int p = x; p != next;) {
                    const int q = links[p];
                    links[p] = next;
                    p = q;
                }
                i = next - shift.x;
                if (i > ni)
                    break;
                x = next;
                cursor_seek(&c0, run_lengths, i - 1, ni);
                cursor_seek(&c1, run_lengths, i - 1, ni);
                left0 = SAMPLE(c0, i - 1);
                left1 = SAMPLE(c1, i - 1);
            }
#endif
            cursor_seek(&c0, run_lengths, i, ni);
            cursor_seek(&c1, run_lengths, i, ni);
            const sample_t right0 = SAMPLE(c0, i);
            const sample_t right1 = SAMPLE(c1, i);
#if SKIP_RUNS
            if (ALPHA(left0) == 0.0f && ALPHA(left1) == 0.0f &&
                ALPHA(right0) == 0.0f && ALPHA(right1) == 0.0f) {
                /* Both rows are inside transparent runs: the next pixel with any weight is
                 * where the first of them ends. Voxel next - 1 is still transparent. */
                int n0 = cursor_next_stored(&c0, i, ni), n1 = cursor_next_stored(&c1, i, ni);
                int next = n0 < n1 ? n0 : n1;
                i = next > i + 1 ? next : i + 1;
                continue;
            }
#endif
            const sample_t v = w0 * (wl * left0 + wr * right0) + w1 * (wl * left1 + wr * right1);
            left0 = right0;
            left1 = right1;
            ++i;
            const float a = ALPHA(v);
            if (a <= 0.0f)
                continue;
            sample_t acc = row[x];
            const float acc_a = ALPHA(acc);
            if (acc_a >= max_ray_opacity)
                continue;
            /* Opacity correction for the ray's path through one slice, through a table of
             * alpha'/alpha so colour and opacity scale together. */
            float t = a * (float)CORRECTION_SIZE;
            int t0 = (int)t;
            t0 = t0 < CORRECTION_SIZE - 1 ? t0 : CORRECTION_SIZE - 1;
            const float f = t - (float)t0;
            const float ratio = correction[t0] + f * (correction[t0 + 1] - correction[t0]);
            acc += (1.0f - acc_a) * ratio * v;
            row[x] = acc;
#if SKIP_OPAQUE
            if (ALPHA(acc) >= max_ray_opacity)
                links[x] = x + 1;
#endif
        }
      }
    }
}
