/* The per-frame shade table of the compositing stage, built on the device so a frame needs
 * no table upload: work-item n fills entry n. (The opacity-correction table, 4097 entries of
 * expm1/log1p, is cheaper on the host into the frame record than through PoCL's calls.)
 *
 * Shade table (Phong over octahedrally quantised normals, as shearwarp_cl.shading.shade_table
 * defines it in float64): for code n with unit object normal N_n, the eye-space normal is
 * n_e = normalise(normal_to_eye * N_n) and
 *     D = ambient + diffuse * sum_l I_l * max(0, n_e . L_l)        (|.| when two-sided)
 *     S = specular * sum_l I_l * max(0, n_e . H_l) ^ shininess
 * The last code (no normal) is (ambient, 0).
 *
 *   TWO_SIDED         0/1
 *   SHININESS         integer Phong exponent (repeated squaring), or 0: use `shininess`
 *   LIGHTS            number of lights (at least 1)
 */

#include "frame.h"

/* x^SHININESS by repeated squaring for an integer exponent: a few multiplications. */
static float phong_power(float x, float shininess)
{
#if SHININESS > 0
    float result = 1.0f;
    int e = SHININESS;
    while (e) {
        if (e & 1)
            result *= x;
        x *= x;
        e >>= 1;
    }
    return result;
#else
    return x > 0.0f ? exp2(shininess * log2(x)) : 0.0f;
#endif
}

static float facing(float d)
{
#if TWO_SIDED
    return fabs(d);
#else
    return d > 0.0f ? d : 0.0f;
#endif
}

/* 1/sqrt(x) in plain arithmetic (a bit-level first guess, three Newton steps: full float
 * precision), because PoCL compiles sqrt to a call that keeps the work-items from
 * vectorising. For x in the normal float range. */
static float inverse_sqrt(float x)
{
    float y = as_float(0x5f3759df - (as_int(x) >> 1));
    y = y * (1.5f - 0.5f * x * y * y);
    y = y * (1.5f - 0.5f * x * y * y);
    y = y * (1.5f - 0.5f * x * y * y);
    return y;
}

__kernel void shade_table(
    __global const float4 *normals,    /* codes unit normals (x, y, z, 0) in object space */
    const int codes,                   /* codes with a normal; entry `codes` is "no normal" */
    __global const float8 *lights,     /* LIGHTS of them: (L.xyz, I, H.xyz, has H) in eye space */
    const float4 coefficients,         /* ambient, diffuse, specular, shininess */
    __global const frame_t *frame,     /* normal_to_eye */
    __global float2 *shade)            /* codes + 1 entries: (D, S) */
{
    const int n = get_global_id(0);
    if (n > codes)
        return;
    /* The "no normal" code gets D = ambient, S = 0 from a zero normal and weight. */
    const float4 o = n < codes ? normals[n] : (float4)(0.0f, 0.0f, 1.0f, 0.0f);
    const float has_normal = n < codes ? 1.0f : 0.0f;
    __global const float *m = frame->normal_to_eye;
    float ex = m[0] * o.x + m[1] * o.y + m[2] * o.z;
    float ey = m[3] * o.x + m[4] * o.y + m[5] * o.z;
    float ez = m[6] * o.x + m[7] * o.y + m[8] * o.z;
    const float scale = inverse_sqrt(ex * ex + ey * ey + ez * ez);
    ex *= scale;
    ey *= scale;
    ez *= scale;
    float d = 0.0f, s = 0.0f;
    /* A fixed light count and no branch: the loop unrolls and the work-items vectorise. */
    for (int l = 0; l < LIGHTS; ++l) {
        const float8 light = lights[l];
        d += light.s3 * facing(ex * light.s0 + ey * light.s1 + ez * light.s2);
        s += light.s3 * light.s7
             * phong_power(facing(ex * light.s4 + ey * light.s5 + ez * light.s6), coefficients.w);
    }
    shade[n] = (float2)(coefficients.x + has_normal * coefficients.y * d,
                        has_normal * coefficients.z * s);
}
