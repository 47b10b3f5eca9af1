/* The per-frame tables of the compositing stage, built on the device so a frame needs no
 * table upload and no table work on the host. One launch fills either or both:
 *  - work-items 0 .. shade_items - 1: the shade table, entries 8w .. 8w + 7 for work-item w,
 *    as float8 lanes;
 *  - the correction_items after them: the opacity-correction table, eight entries each, from
 *    the frame record's stencil (correction_row, correction_weights).
 *
 * Eight entries a work-item in explicit vectors, not one: PoCL did not vectorise the scalar
 * work-items across a group, and the shade table cost 0.13 ms a frame; as float8 it costs
 * 0.04 ms (16385 entries, CT head's renderer, 6 interleaved rounds of 30 builds), bit for bit
 * the same table.
 *
 * Shade table (Phong over octahedrally quantised normals, as shearwarp_cl.shading.shade_table
 * defines it in float64): for code n with unit object normal N_n, the eye-space normal is
 * n_e = normalise(normal_to_eye * N_n) and
 *     D = ambient + diffuse * sum_l I_l * max(0, n_e . L_l)        (|.| when two-sided)
 *     S = specular * sum_l I_l * max(0, n_e . H_l) ^ shininess
 * The last code (no normal) is (ambient, 0).
 *
 * Correction table (alpha'/alpha at alpha = e / CORRECTION_SIZE for the frame's path length
 * p, shearwarp_cl.tables.interpolated_correction_table in float64): the cubic Lagrange blend of
 * four tables precomputed at path lengths 1/64 apart around p (`path_rows`, float32, one row
 * of PATH_ROW_STRIDE floats each), weighted by the record's four weights. Entry 0 is p itself
 * and entries CORRECTION_SIZE (alpha = 1) and CORRECTION_SIZE + 1 (the pad the compositing
 * kernel's interpolation reads) are 1, exactly. (expm1/log1p per entry cost ten times the
 * host's through PoCL's calls; the blend is four multiply-adds.) A path length outside the
 * precomputed ones is the host's to write (record correction_row -1, no work-items here).
 *
 *   SHADED            0: no shade table (shade_items 0); 1: the options below apply
 *   TWO_SIDED         0/1
 *   SHININESS         integer Phong exponent (repeated squaring), or 0: use `shininess`
 *   LIGHTS            number of lights (at least 1)
 *   CORRECTION_SIZE   intervals of the correction table (CORRECTION_SIZE + 2 entries with
 *                     the pad)
 *   PATH_ROW_STRIDE   floats per precomputed row (a multiple of 8)
 */

#include "frame_tables.h"

__kernel void frame_tables(
    __global const float *normals,     /* the codes' unit normals in object space as three
                                          planes (x, y, z) of `plane` floats each; entry
                                          `codes` (no normal) and the padding hold (0, 0, 1) */
    const int codes,                   /* codes with a normal; entry `codes` is "no normal" */
    __global const float8 *lights,     /* LIGHTS of them: (L.xyz, I, H.xyz, has H) in eye space */
    const float4 coefficients,         /* ambient, diffuse, specular, shininess */
    __global const frame_t *frame,     /* normal_to_eye, path_length and the correction's
                                          stencil */
    __global float2 *shade,            /* codes + 1 entries: (D, S) */
    const int plane,                   /* floats per plane: codes + 1 rounded up to lanes */
    __global const float *path_rows,   /* the precomputed correction tables */
    __global float *correction,        /* CORRECTION_SIZE + 2 entries, PATH_ROW_STRIDE
                                          written (the rest 1, unread) */
    const int shade_items,             /* this launch's work-items of each table (0: none) */
    const int correction_items)
{
    const int item = get_global_id(0);
    if (item >= shade_items) {
        if (item < shade_items + correction_items)
            correction_entries(frame, path_rows, correction, (item - shade_items) * TABLE_LANES);
        return;
    }
#if SHADED
    shade_entries(normals, codes, lights, coefficients, frame, shade, plane, item * TABLE_LANES,
                  rotation_scale(frame));
#endif
}
