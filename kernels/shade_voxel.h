/* The shaded colour of a classified voxel, shared by every kernel that shades voxels:
 * stored (premultiplied) colour * D[n] + opacity * S[n], with (D, S) = ds the frame's shading
 * table entry for the voxel's normal code n. Include after sample.h (sample_t, ALPHA, for
 * CHANNELS). */

static sample_t shade_voxel(sample_t v, float2 ds)
{
    const float a = ALPHA(v);
#if CHANNELS == 1
    v.x = v.x * ds.x + a * ds.y;
#else
    v.xyz = v.xyz * ds.x + a * ds.y;
#endif
    return v;
}
