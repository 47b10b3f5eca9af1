/* The per-frame lookup tables of the compositing stage, built on the device so a frame needs
 * no table upload: work-item n fills shade-table entry n (when n < codes) and
 * opacity-correction entry n (when n <= CORRECTION_SIZE).
 *
 * Shade table (Phong over octahedrally quantised normals, as shearwarp_cl.shading.shade_table
 * defines it in float64): for code n with unit object normal N_n, the eye-space normal is
 * n_e = normalise(normal_to_eye * N_n) and
 *     D = ambient + diffuse * sum_l I_l * max(0, n_e . L_l)        (|.| when two-sided)
 *     S = specular * sum_l I_l * max(0, n_e . H_l) ^ shininess
 * The last code (no normal) is (ambient, 0).
 *
 * Correction table: entry n holds alpha'/alpha at alpha = n / CORRECTION_SIZE for a path of
 * `path_length` slices, alpha' = 1 - (1 - alpha)^p = -expm1(p * log1p(-alpha)) (no
 * cancellation for small alpha); entry 0 is the limit p.
 *
 *   CORRECTION_SIZE   intervals of the correction table
 *   TWO_SIDED         0/1
 *   SHININESS         integer Phong exponent (repeated squaring), or 0: use `shininess`
 */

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

__kernel void frame_tables(
    __global const float4 *normals,    /* codes unit normals (x, y, z, 0) in object space */
    const int codes,                   /* codes with a normal; entry `codes` is "no normal" */
    __global const float8 *lights,     /* per light: (L.xyz, I, H.xyz, has H) in eye space */
    const int light_count,
    const float4 coefficients,         /* ambient, diffuse, specular, shininess */
    const float16 normal_to_eye,       /* row-major 3x3 in s0..s8 */
    __global float2 *shade,            /* codes + 1 entries: (D, S) */
    const float path_length,
    __global float *correction)        /* CORRECTION_SIZE + 1 entries */
{
    const int n = get_global_id(0);
    if (n < codes) {
        const float4 o = normals[n];
        const float16 m = normal_to_eye;
        float ex = m.s0 * o.x + m.s1 * o.y + m.s2 * o.z;
        float ey = m.s3 * o.x + m.s4 * o.y + m.s5 * o.z;
        float ez = m.s6 * o.x + m.s7 * o.y + m.s8 * o.z;
        const float norm = sqrt(ex * ex + ey * ey + ez * ez);
        ex /= norm;
        ey /= norm;
        ez /= norm;
        float d = 0.0f, s = 0.0f;
        for (int l = 0; l < light_count; ++l) {
            const float8 light = lights[l];
            d += light.s3 * facing(ex * light.s0 + ey * light.s1 + ez * light.s2);
            if (light.s7 != 0.0f)
                s += light.s3 * phong_power(facing(ex * light.s4 + ey * light.s5 + ez * light.s6),
                                            coefficients.w);
        }
        shade[n] = (float2)(coefficients.x + coefficients.y * d, coefficients.z * s);
    } else if (n == codes) {
        shade[n] = (float2)(coefficients.x, 0.0f);
    }
    if (n <= CORRECTION_SIZE) {
        const float alpha = (float)n / (float)CORRECTION_SIZE;
        correction[n] = n == 0 ? path_length
                      : n == CORRECTION_SIZE ? 1.0f
                      : -expm1(path_length * log1p(-alpha)) / alpha;
    }
}
