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
    float inverse[6];             /* intermediate (x, y) = inverse * (u, v, 1), row-major 2x3;
                                     perspective: divided by inverse_q * (u, v, 1) */
    float inverse_q[3];           /* perspective: the inverse homography's last row */
    float eye_x, eye_y;           /* perspective: the eye's foot, intermediate pixels */
    float inverse_d2;             /* perspective: 1 / d^2, d the eye's distance to the slice
                                     plane of scale 1 (voxel-index units) */
    int dense_rows;               /* perspective: scratch voxel rows per compositing work-item */
    int extent_rows;              /* intermediate rows per entry of the compositing kernel's
                                     row extents (EXTENT_ROWS), 0 where the warp must not
                                     read them (a warp on its own) */
    int unused[2];
} frame_t;                        /* 144 bytes, so the float4 slice table after it is aligned */

#ifndef PERSPECTIVE
#define PERSPECTIVE 0
#endif
/* Per slice, in compositing order: parallel (floor t_i, floor t_j, frac t_i, frac t_j);
 * perspective two float4s, (s, 1/s, t_i, t_j) and (reach, 1/reach, 0, 0). */
#define FRAME_SLICE_QUADS (PERSPECTIVE ? 2 : 1)
#define FRAME_SLICES(frame) ((__global const float4 *)((frame) + 1))
/* Then the opacity-correction table: CORRECTION_SIZE + 1 ratios alpha'/alpha, and the last
 * once more (a pad: the kernel's interpolation reads one entry past alpha = 1). */
#define FRAME_CORRECTION(frame) \
    ((__global const float *)(FRAME_SLICES(frame) + FRAME_SLICE_QUADS * (frame)->nk))
