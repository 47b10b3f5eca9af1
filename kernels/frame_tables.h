/* The per-frame tables' entries (kernels/frame_tables.cl says what they hold), for the tables'
 * own kernel and for the compositing kernel's prologue where it builds them itself
 * (BUILD_TABLES of kernels/composite_parallel.cl). Each function sets its own contraction
 * state, so the entries come out bit for bit the same whichever file includes them (the
 * compositing kernel turns FP_CONTRACT off for the whole file).
 *
 *   SHADED, TWO_SIDED, SHININESS, LIGHTS, CORRECTION_SIZE, PATH_ROW_STRIDE: as
 *   kernels/frame_tables.cl lists them
 */

#ifndef SHEARWARP_FRAME_TABLES_H
#define SHEARWARP_FRAME_TABLES_H

#include "frame.h"
#include "plain_builtins.h"

/* Entries a work-item fills: the lanes of the vectors below. */
#define TABLE_LANES 8

#if SHADED

/* x^SHININESS by repeated squaring for an integer exponent: a few multiplications. */
static float8 phong_power(float8 x, float shininess)
{
#pragma OPENCL FP_CONTRACT ON
#if SHININESS > 0
    /* A fixed count of bits (the exponent is at most 1024), unrolled: the test of each is a
     * constant. (A loop shifting the exponent stayed a loop, whose branches held up the
     * entries' chain.) */
    float8 result = (float8)(1.0f);
#pragma unroll
    for (int bit = 0; bit <= 10; ++bit) {
        if ((SHININESS >> bit) & 1)
            result *= x;
        if ((SHININESS >> bit) > 1)
            x *= x;
    }
    return result;
#else
    return x > 0.0f ? exp2(shininess * log2(x)) : (float8)(0.0f);
#endif
}

static float8 facing(float8 d)
{
#pragma OPENCL FP_CONTRACT ON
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
#pragma OPENCL FP_CONTRACT ON
    float8 y = as_float8((int8)(0x5f3759df) - (as_int8(x) >> 1));
    y = y * (1.5f - 0.5f * x * y * y);
    y = y * (1.5f - 0.5f * x * y * y);
    y = y * (1.5f - 0.5f * x * y * y);
    return y;
}

/* 1/sqrt(c) where the frame's shading frame M is a rotation times a scale, M^T M = c I to
 * 1e-4 (every orbit and look-at camera: normal_to_eye is the view's rotation over its zoom),
 * else 0. There every eye-space normal M N_n has the same length, so the entries need no
 * inverse square root of their own: its dependent chain of three Newton steps was a third
 * of the table's time (the entries' work is latency-bound). */
static float rotation_scale(__global const frame_t *frame)
{
#pragma OPENCL FP_CONTRACT ON
    __global const float *m = frame->normal_to_eye;
    const float c00 = m[0] * m[0] + m[3] * m[3] + m[6] * m[6];
    const float c11 = m[1] * m[1] + m[4] * m[4] + m[7] * m[7];
    const float c22 = m[2] * m[2] + m[5] * m[5] + m[8] * m[8];
    const float c01 = m[0] * m[1] + m[3] * m[4] + m[6] * m[7];
    const float c02 = m[0] * m[2] + m[3] * m[5] + m[6] * m[8];
    const float c12 = m[1] * m[2] + m[4] * m[5] + m[7] * m[8];
    const float c = (c00 + c11 + c22) * (1.0f / 3.0f);
    const float t = 1e-4f * c;
    /* |x| <= t as two comparisons: fabs may be a call here (plain_builtins.h) */
#define WITHIN(x) ((x) <= t && -(x) <= t)
    const int rotation = c > 0.0f && WITHIN(c00 - c) && WITHIN(c11 - c) && WITHIN(c22 - c)
                         && WITHIN(c01) && WITHIN(c02) && WITHIN(c12);
#undef WITHIN
    return rotation ? inverse_sqrt((float8)(c)).s0 : 0.0f;
}

/* Shade-table entries: D and S for TABLE_LANES codes (two vectors, not a float16, which
 * would cross a function boundary as no AVX2 register can hold it). */
typedef struct {
    float8 D, S;
} shade8_t;

/* Shade-table entries n .. n + TABLE_LANES - 1, for codes up to `codes` (the planes' padding
 * gives the rest); `unit` is the frame's rotation_scale. */
static shade8_t shade_values(__global const float *normals, int codes,
                            __global const float8 *lights, float4 coefficients,
                            __global const frame_t *frame, int plane, int n, float unit)
{
#pragma OPENCL FP_CONTRACT ON
    const float8 ox = LOAD(float8, normals + n);
    const float8 oy = LOAD(float8, normals + plane + n);
    const float8 oz = LOAD(float8, normals + 2 * plane + n);
    __global const float *m = frame->normal_to_eye;
    float8 ex = m[0] * ox + m[1] * oy + m[2] * oz;
    float8 ey = m[3] * ox + m[4] * oy + m[5] * oz;
    float8 ez = m[6] * ox + m[7] * oy + m[8] * oz;
    const float8 length2 = ex * ex + ey * ey + ez * ez;
    /* from 1/sqrt(c), within 1e-4, one Newton step: to 2e-8, where three took the bit-level
     * guess to full precision */
    float8 scale;
    if (unit > 0.0f)  /* the same for the whole frame: no misprediction */
        scale = unit * (1.5f - 0.5f * length2 * (unit * unit));
    else
        scale = inverse_sqrt(length2);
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
    return (shade8_t){D, S};
}

/* shade_values of entry n on written into the table as (D, S) pairs, those up to `codes`. */
static void store_shade(__global float2 *shade, int codes, int n, shade8_t values8)
{
    const float8 D = values8.D, S = values8.S;
    const float16 entries = (float16)(D.s0, S.s0, D.s1, S.s1, D.s2, S.s2, D.s3, S.s3,
                                      D.s4, S.s4, D.s5, S.s5, D.s6, S.s6, D.s7, S.s7);
    if (n + TABLE_LANES <= codes + 1) {
        STORE(float16, entries, shade + n);
    } else {  /* the table's last entries */
        float values[16];
        STORE_PRIVATE(float16, entries, values);
        for (int q = 0; n + q <= codes; ++q)
            shade[n + q] = (float2)(values[2 * q], values[2 * q + 1]);
    }
}

/* Shade-table entries n .. n + TABLE_LANES - 1 (those up to `codes`). */
static void shade_entries(__global const float *normals, int codes, __global const float8 *lights,
                          float4 coefficients, __global const frame_t *frame,
                          __global float2 *shade, int plane, int n, float unit)
{
    if (n <= codes)
        store_shade(shade, codes, n, shade_values(normals, codes, lights, coefficients, frame,
                                                  plane, n, unit));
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

#endif
