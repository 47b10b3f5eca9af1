/* The parameters of one frame, for every kernel of it, in one record the host writes once a
 * frame (no by-value kernel arguments: on PoCL each costs more than a small kernel). Field
 * order and types match shearwarp_cl.frame.FRAME_DTYPE; the slice table and the
 * opacity-correction table follow the record. */

typedef struct {
    int ni, nj, nk;               /* voxels along i, j and k of the principal axis */
    int k_first, k_step;          /* slices in compositing (front-to-back) order */
    int width, height;            /* intermediate image */
    int out_width, out_height;    /* final image */
    float max_ray_opacity;
    float path_length;            /* ray length per slice, voxel-index units */
    float normal_to_eye[9];       /* row-major: world normal -> eye direction */
    float inverse[6];             /* intermediate (x, y) = inverse * (u, v, 1), row-major 2x3 */
    int unused[2];
} frame_t;                        /* 112 bytes, so the float4 slice table after it is aligned */

/* Per slice, in compositing order: (floor t_i, floor t_j, frac t_i, frac t_j). */
#define FRAME_SLICES(frame) ((__global const float4 *)((frame) + 1))
/* Then the opacity-correction table: CORRECTION_SIZE + 1 ratios alpha'/alpha. */
#define FRAME_CORRECTION(frame) ((__global const float *)(FRAME_SLICES(frame) + (frame)->nk))
