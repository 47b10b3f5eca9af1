/* The run-counting kernel of kernels/preprocess.cl, included there twice: with LOCKSTEP 0
 * and 1, SCAN_KERNEL(name) naming each build's kernel (see there). */

/* Per scanline: (stored voxels, run-length bytes, first stored i, last stored i) of the
 * encoding with threshold min_opacity, runs over MAX_RUN counted as split (RUN_BYTES);
 * (0, RUN_BYTES(ni), ni, -1) for a scanline with nothing stored. */
__kernel void SCAN_KERNEL(count_runs)(
    __global const DTYPE *data, const geometry_t g, const scan_t sc,
    __global const float *alpha_table, __global const float *color_table,
    __global const real_t *points, int opacity_count, int color_count, int gradient_count,
    float min_opacity, __global int4 *counts)
{
    int pos[3];
    long index;
    const int s = scanline(&sc, &g, &index, pos);
#if LOCKSTEP
    if (s < 0) {  /* padding: walks voxel 0's row with the group, writes nothing */
        index = 0;
        pos[0] = pos[1] = pos[2] = 0;
    }
#else
    if (s < 0)
        return;
#endif
    const transfer_t tf = {alpha_table, color_table, points, opacity_count, color_count,
                           gradient_count};
    const long step = g.stride[sc.ai];
    const int ni = sc.ni;
    int stored = 0, runs = 0, length = 0, previous = 0, first = ni, last = -1;
    for (int i = 0; i < ni; i++, index += step) {
        float3 d = (float3)(0.0f);
        if (gradient_count > 0) {
            pos[sc.ai] = i;
            d = gradient(data, index, pos[0], pos[1], pos[2], &g);
        }
        const int keep = voxel_alpha(data, index, &tf, d) > min_opacity;
        if (keep != previous) {
            runs += RUN_BYTES(length);
            length = 0;
            previous = keep;
        }
        length++;
        stored += keep;
        first = (keep && first == ni) ? i : first;
        last = keep ? i : last;
#if LOCKSTEP
        barrier(CLK_LOCAL_MEM_FENCE);
#endif
    }
    runs += RUN_BYTES(length) + previous;  /* the last run, and an empty transparent one after
                                              a stored one */
    if (s >= 0)
        counts[s] = (int4)(stored, runs, first, last);
}
