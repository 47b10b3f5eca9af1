/* The parameters of one frame, for every kernel of it, in one record the host writes once a
 * frame (no by-value kernel arguments: on PoCL each costs more than a small kernel). Field
 * order and types match shearwarp_cl.frame.FRAME_DTYPE; a perspective view's slice table
 * follows the record. */

#ifndef SHEARWARP_FRAME_H
#define SHEARWARP_FRAME_H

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
    int correction_row;           /* the opacity-correction table for path_length: the
                                     precomputed tables correction_row .. + 3 (path lengths
                                     1/64 apart) weighted by correction_weights
                                     (kernels/frame_tables.cl); -1 where the host computed
                                     it (a path length outside 1 to sqrt(3)) */
    int tables;                   /* BUILD_TABLES (kernels/composite_parallel.cl): the
                                     tables the compositing kernel builds before it
                                     composites, FRAME_SHADE_TABLE | FRAME_CORRECTION_TABLE
                                     (0: the last frame's stand) */
    float correction_weights[4];
    ulong translation_bits[4];    /* parallel: slice k lies at t = k * shear + offset in the
                                     intermediate image; (shear_i, shear_j, offset_i,
                                     offset_j) as the bits of doubles (slice_position) */
    float translation[4];         /* the same in float, for devices without doubles */
} frame_t;                        /* 208 bytes, so the float4 slice table after it is aligned */

/* The bits of frame_t.tables (shearwarp_cl.tables.SHADE_TABLE, CORRECTION_TABLE). */
#define FRAME_SHADE_TABLE 1
#define FRAME_CORRECTION_TABLE 2

/* Perspective, per slice in compositing order, two float4s: (s, 1/s, t_i, t_j) and
 * (reach, 1/reach, 0, 0). (A parallel view's slices need no table: slice_position.) */
#define FRAME_SLICES(frame) ((__global const float4 *)((frame) + 1))

#endif
