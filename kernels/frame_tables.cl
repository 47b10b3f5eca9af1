/* The per-frame tables of the compositing stage, built on the device so a frame needs no
 * table upload and no table work on the host. One launch fills either or both:
 *  - work-items 0 .. shade_items - 1: the shade table, entries 8w .. 8w + 7 for work-item w,
 *    as float8 lanes;
 *  - the correction_items after them: the opacity-correction table, eight entries each, from
 *    the frame record's stencil (correction_row, correction_weights).
 *
 * Eight entries a work-item in explicit vectors, not one: PoCL did not vectorise the scalar
 * work-items across a group, and the shade table cost 0.13 ms a frame; as float8 it costs
 * 0.04 ms (16385 entries, CT head's renderer, 6 interleaved rounds of 30 builds), bit for bit
 * the same table.
 *
 * Shade table (Phong over octahedrally quantised normals, as shearwarp_cl.shading.shade_table
 * defines it in float64): for code n with unit object normal N_n, the eye-space normal is
 * n_e = normalise(normal_to_eye * N_n) and
 *     D = ambient + diffuse * sum_l I_l * max(0, n_e . L_l)        (|.| when two-sided)
 *     S = specular * sum_l I_l * max(0, n_e . H_l) ^ shininess
 * The last code (no normal) is (ambient, 0).
 *
 * Correction table (alpha'/alpha at alpha = e / CORRECTION_SIZE for the frame's path length
 * p, shearwarp_cl.tables.interpolated_correction_table in float64): the cubic Lagrange blend of
 * four tables precomputed at path lengths 1/64 apart around p (`path_rows`, float32, one row
 * of PATH_ROW_STRIDE floats each), weighted by the record's four weights. Entry 0 is p itself
 * and entries CORRECTION_SIZE (alpha = 1) and CORRECTION_SIZE + 1 (the pad the compositing
 * kernel's interpolation reads) are 1, exactly. (expm1/log1p per entry cost ten times the
 * host's through PoCL's calls; the blend is four multiply-adds.) A path length outside the
 * precomputed ones is the host's to write (record correction_row -1, no work-items here).
 *
 *   SHADED            0: no shade table (shade_items 0); 1: the options below apply
 *   TWO_SIDED         0/1
 *   SHININESS         integer Phong exponent (repeated squaring), or 0: use `shininess`
 *   LIGHTS            number of lights (at least 1)
 *   CORRECTION_SIZE   intervals of the correction table (CORRECTION_SIZE + 2 entries with
 *                     the pad)
 *   PATH_ROW_STRIDE   floats per precomputed row (a multiple of 8)
 */

#include "frame.h"
#include "plain_builtins.h"

/* Entries a work-item fills: the lanes of the vectors below. */
#define TABLE_LANES 8

#if SHADED

/* x^SHININESS by repeated squaring for an integer exponent: a few multiplications. */
static float8 phong_power(float8 x, float shininess)
{
#if SHININESS > 0
    float8 result = (float8)(1.0f);
    int e = SHININESS;
    while (e) {
        if (e & 1)
            result *= x;
        x *= x;
        e >>= 1;
    }
    return result;
#else
    return x > 0.0f ? exp2(shininess * log2(x)) : (float8)(0.0f);
#endif
}

static float8 facing(float8 d)
{
#if TWO_SIDED
    return fabs(d);
#else
    return d > 0.0f ? d : (float8)(0.0f);
#endif
}

/* 1/sqrt(x) in plain arithmetic (a bit-level first guess, three Newton steps: full float
 * precision), because PoCL compiles sqrt to a call. For x in the normal float range. */
static float8 inverse_sqrt(float8 x)
{
    float8 y = as_float8((int8)(0x5f3759df) - (as_int8(x) >> 1));
    y = y * (1.5f - 0.5f * x * y * y);
    y = y * (1.5f - 0.5f * x * y * y);
    y = y * (1.5f - 0.5f * x * y * y);
    return y;
}

/* Shade-table entries n .. n + TABLE_LANES - 1 (those up to `codes`). */
static void shade_entries(__global const float *normals, int codes, __global const float8 *lights,
                          float4 coefficients, __global const frame_t *frame,
                          __global float2 *shade, int plane, int n)
{
    if (n > codes)
        return;
    const float8 ox = LOAD(float8, normals + n);
    const float8 oy = LOAD(float8, normals + plane + n);
    const float8 oz = LOAD(float8, normals + 2 * plane + n);
    __global const float *m = frame->normal_to_eye;
    float8 ex = m[0] * ox + m[1] * oy + m[2] * oz;
    float8 ey = m[3] * ox + m[4] * oy + m[5] * oz;
    float8 ez = m[6] * ox + m[7] * oy + m[8] * oz;
    const float8 scale = inverse_sqrt(ex * ex + ey * ey + ez * ez);
    ex *= scale;
    ey *= scale;
    ez *= scale;
    float8 d = (float8)(0.0f), s = (float8)(0.0f);
    /* A fixed light count and no branch: the loop unrolls. */
    for (int l = 0; l < LIGHTS; ++l) {
        const float8 light = lights[l];
        d += light.s3 * facing(ex * light.s0 + ey * light.s1 + ez * light.s2);
        s += light.s3 * light.s7
             * phong_power(facing(ex * light.s4 + ey * light.s5 + ez * light.s6), coefficients.w);
    }
    /* The "no normal" code gets D = ambient, S = 0 from a zero weight. */
    const float8 has_normal = (int8)(0, 1, 2, 3, 4, 5, 6, 7) + n < codes ? (float8)(1.0f)
                                                                         : (float8)(0.0f);
    const float8 D = coefficients.x + has_normal * coefficients.y * d;
    const float8 S = has_normal * coefficients.z * s;
    const float16 entries = (float16)(D.s0, S.s0, D.s1, S.s1, D.s2, S.s2, D.s3, S.s3,
                                      D.s4, S.s4, D.s5, S.s5, D.s6, S.s6, D.s7, S.s7);
    if (n + TABLE_LANES <= codes + 1) {
        STORE(float16, entries, shade + n);
    } else {  /* the last work-item: only the entries that exist */
        const float D_[8] = {D.s0, D.s1, D.s2, D.s3, D.s4, D.s5, D.s6, D.s7};
        const float S_[8] = {S.s0, S.s1, S.s2, S.s3, S.s4, S.s5, S.s6, S.s7};
        for (int q = 0; n + q <= codes; ++q)
            shade[n + q] = (float2)(D_[q], S_[q]);
    }
}
#endif

/* Correction-table entries e .. e + TABLE_LANES - 1 (the buffer holds whole work-items'
 * worth, PATH_ROW_STRIDE, as each precomputed row does). */
static void correction_entries(__global const frame_t *frame, __global const float *path_rows,
                               __global float *correction, int e)
{
#pragma OPENCL FP_CONTRACT OFF
    __global const float *row = path_rows + (size_t)frame->correction_row * PATH_ROW_STRIDE + e;
    __global const float *weight = frame->correction_weights;
    float8 ratio = weight[0] * LOAD(float8, row)
                 + weight[1] * LOAD(float8, row + PATH_ROW_STRIDE)
                 + weight[2] * LOAD(float8, row + 2 * PATH_ROW_STRIDE)
                 + weight[3] * LOAD(float8, row + 3 * PATH_ROW_STRIDE);
    const int8 entry = (int8)(0, 1, 2, 3, 4, 5, 6, 7) + e;
    ratio = entry == 0 ? (float8)(frame->path_length) : ratio;
    ratio = entry >= CORRECTION_SIZE ? (float8)(1.0f) : ratio;
    STORE(float8, ratio, correction + e);
}

__kernel void frame_tables(
    __global const float *normals,     /* the codes' unit normals in object space as three
                                          planes (x, y, z) of `plane` floats each; entry
                                          `codes` (no normal) and the padding hold (0, 0, 1) */
    const int codes,                   /* codes with a normal; entry `codes` is "no normal" */
    __global const float8 *lights,     /* LIGHTS of them: (L.xyz, I, H.xyz, has H) in eye space */
    const float4 coefficients,         /* ambient, diffuse, specular, shininess */
    __global const frame_t *frame,     /* normal_to_eye, path_length and the correction's
                                          stencil */
    __global float2 *shade,            /* codes + 1 entries: (D, S) */
    const int plane,                   /* floats per plane: codes + 1 rounded up to lanes */
    __global const float *path_rows,   /* the precomputed correction tables */
    __global float *correction,        /* CORRECTION_SIZE + 2 entries, PATH_ROW_STRIDE
                                          written (the rest 1, unread) */
    const int shade_items,             /* this launch's work-items of each table (0: none) */
    const int correction_items)
{
    const int item = get_global_id(0);
    if (item >= shade_items) {
        if (item < shade_items + correction_items)
            correction_entries(frame, path_rows, correction, (item - shade_items) * TABLE_LANES);
        return;
    }
#if SHADED
    shade_entries(normals, codes, lights, coefficients, frame, shade, plane, item * TABLE_LANES);
#endif
}
