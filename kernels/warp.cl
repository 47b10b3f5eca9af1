/* The 2-D warp that finishes a shear-warp frame: every final pixel (u, v) looks up its
 * intermediate-image position (x, y) = inverse_warp * (u, v, 1), blends the four nearest
 * intermediate pixels bilinearly (zero outside the intermediate image) and composites the
 * result over the background. Output is premultiplied RGBA.
 *
 *   CHANNELS   1 (intermediate pixels are (c, a)) or 3 ((r, g, b, a))
 */

#if CHANNELS == 1
typedef float2 sample_t;
#else
typedef float4 sample_t;
#endif

static float4 as_rgba(sample_t p)
{
#if CHANNELS == 1
    return (float4)(p.x, p.x, p.x, p.y);
#else
    return p;
#endif
}

static float4 fetch(__global const sample_t *image, int x, int y, int width, int height)
{
    if (x < 0 || y < 0 || x >= width || y >= height)
        return (float4)(0.0f, 0.0f, 0.0f, 0.0f);
    return as_rgba(image[(size_t)y * width + x]);
}

__kernel void warp(
    __global const sample_t *image,   /* intermediate image, width * height */
    const int width, const int height,
    const float8 inverse,             /* (x, y) = (s0 u + s1 v + s2, s3 u + s4 v + s5) */
    const float4 background,          /* premultiplied RGBA */
    const int out_width, const int out_height,
    __global float4 *out)
{
    const int u = get_global_id(0);
    const int v = get_global_id(1);
    if (u >= out_width || v >= out_height)
        return;
    const float x = inverse.s0 * (float)u + inverse.s1 * (float)v + inverse.s2;
    const float y = inverse.s3 * (float)u + inverse.s4 * (float)v + inverse.s5;
    /* floor() of a float that may be far outside the image: compare before converting. */
    float4 colour = (float4)(0.0f, 0.0f, 0.0f, 0.0f);
    if (x > -1.0f && y > -1.0f && x < (float)width && y < (float)height) {
        const float fx0 = (float)(int)(x + 1.0f) - 1.0f;  /* floor for x > -1 */
        const float fy0 = (float)(int)(y + 1.0f) - 1.0f;
        const int x0 = (int)fx0, y0 = (int)fy0;
        const float fx = x - fx0, fy = y - fy0;
        colour = (1.0f - fy) * ((1.0f - fx) * fetch(image, x0, y0, width, height)
                                + fx * fetch(image, x0 + 1, y0, width, height))
               + fy * ((1.0f - fx) * fetch(image, x0, y0 + 1, width, height)
                       + fx * fetch(image, x0 + 1, y0 + 1, width, height));
    }
    out[(size_t)v * out_width + u] = colour + (1.0f - colour.w) * background;
}
