/* The sample type every kernel shares: a classified voxel, an intermediate-image pixel or a ray
 * sample, as premultiplied colour then opacity. Specialised with CHANNELS: 1 gives (c, a) in a
 * float2, 3 gives (r, g, b, a) in a float4. Include once, before shade_voxel.h. */

#ifndef SHEARWARP_SAMPLE_H
#define SHEARWARP_SAMPLE_H

#if CHANNELS == 1
typedef float2 sample_t;
#define ALPHA(v) ((v).y)
#define ZERO_SAMPLE ((float2)(0.0f, 0.0f))
#else
typedef float4 sample_t;
#define ALPHA(v) ((v).w)
#define ZERO_SAMPLE ((float4)(0.0f, 0.0f, 0.0f, 0.0f))
#endif

/* A sample as premultiplied RGBA (gray repeated in r, g and b). */
static float4 sample_rgba(sample_t s)
{
#if CHANNELS == 1
    return (float4)(s.x, s.x, s.x, s.y);
#else
    return s;
#endif
}

#endif
