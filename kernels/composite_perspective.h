/* The slice loop of composite_parallel.cl's -D PERSPECTIVE=1 specialisation: one work-item's
 * band of intermediate rows [y_first, y_first + rows), every slice front to back. Included by
 * composite_parallel.cl after decode_row and clear_span; the resampling is in
 * resample_perspective.h. */

static void composite_band_perspective(
    __global const uchar *run_lengths, __global const int2 *scan_offsets,
    __global const int2 *occupied_rows, __global const voxel_t *voxels,
    __global const sample_t *palette, __global const ushort *normals,
    __global const float2 *shade,
    __global const frame_t *frame, __global sample_t *image, __global int *skip,
    __global uint *opaque_bits, int bit_words,  /* the rows' opaque bits, bit_words a row */
    __global sample_t *dense, __global int2 *spans, int *span_count,
    __global const float *path_table, int y_first, int rows, int2 *extent)
{
    const int ni = frame->ni, nj = frame->nj, nk = frame->nk;
    const int k_first = frame->k_first, k_step = frame->k_step;
    const int width = frame->width;
    const float max_ray_opacity = frame->max_ray_opacity;
    const float eye_x = frame->eye_x, eye_y = frame->eye_y, inverse_d2 = frame->inverse_d2;
    const int dense_rows = frame->dense_rows;
    __global const float4 *slices = FRAME_SLICES(frame);
    const int row_stride = ni + 2, span_stride = ni / 2 + 1;
    const int pitch = width + 2, link_stride = width + 1;

    for (int s = 0; s < nk; ++s) {
        const int k = k_first + s * k_step;
        const float4 sa = slices[2 * s], sb = slices[2 * s + 1];
        const float scale = sa.x, inverse_scale = sa.y, t_i = sa.z, t_j = sa.w;
        const float reach = sb.x, inverse_reach = sb.y;

        /* The voxel rows any row of the band takes taps from. */
        int j_min = ifloor(((float)y_first - t_j) * inverse_scale - reach) + 1;
        int j_max = iceil(((float)(y_first + rows - 1) - t_j) * inverse_scale + reach) - 1;
        /* rows outside slice_rows are transparent: zeros, as outside the volume */
        const int2 occupied = slice_rows(occupied_rows, k, nj);
        j_min = j_min > occupied.x ? j_min : occupied.x;
        j_max = j_max < occupied.y - 1 ? j_max : occupied.y - 1;
        j_max = j_max < j_min + dense_rows - 1 ? j_max : j_min + dense_rows - 1;
        if (j_max < j_min)
            continue;
        const int count = j_max - j_min + 1;
        /* consecutive scanlines: one seek, then each decode leaves the cursor at the next */
        int2 cursor = seek_scanline(run_lengths, scan_offsets, k * nj + j_min, ni);
        for (int t = 0; t < count; ++t) {
            const int j = j_min + t;
            /* Band rows y with |(y - t_j) / s - j| < reach, a row wider each way (rounding). */
            int row_lo = ifloor(scale * ((float)j - reach) + t_j) - y_first;
            int row_hi = iceil(scale * ((float)j + reach) + t_j) - y_first;
            row_lo = row_lo > 0 ? row_lo : 0;
            row_hi = row_hi < rows - 1 ? row_hi : rows - 1;
            span_count[t] = decode_row(run_lengths, &cursor, ni, voxels, palette, normals, shade,
                                       dense + t * row_stride, spans + t * span_stride, 0,
                                       opaque_bits, y_first, bit_words, row_lo, row_hi,
                                       scale, t_i, reach, width);
        }

        /* Two resamplers: bilinear (reach 1) and the general tent (minification). */
        const int bilinear = reach == 1.0f;
        for (int b = 0; b < rows; ++b) {
            const int y = y_first + b;
            const float yc = ((float)y - t_j) * inverse_scale;
            float wy[MAX_TAPS];
            int j_first, n;
            if (bilinear) {
                j_first = ifloor(yc);
                const float g = yc - (float)j_first;
                wy[0] = 1.0f - g, wy[1] = g;
                n = 2;
            } else {
                n = tent_taps(yc, reach, inverse_reach, wy, &j_first);
            }
            /* Only decoded rows: the others are outside the volume (zeros). */
            const int a = j_min > j_first ? j_min - j_first : 0;
            const int e = j_max + 1 - j_first < n ? j_max + 1 - j_first : n;
            if (e <= a)
                continue;
            const int t0 = j_first + a - j_min, taps = e - a;
#if SKIP_RUNS
            int any = 0;
            for (int r = 0; r < taps; ++r)
                any |= span_count[t0 + r];
            if (!any)
                continue;
#endif
            __global sample_t *row = image + (size_t)(y + 1) * pitch + 1;
            __global int *links = skip + (size_t)y * link_stride;
            __global uint *bits = opaque_bits + (size_t)y * bit_words;
            __global const sample_t *dense_first = dense + t0 * row_stride;
            const float dy = (float)y - eye_y;
            const float dy2 = dy * dy;
            /* Bilinear: the two tap rows (a missing one -- outside the volume -- at weight 0,
             * read from a row that is there). */
            __global const sample_t *d0 = dense_first;
            __global const sample_t *d1 = taps > 1 ? dense_first + row_stride : dense_first;
            const float w0 = wy[a], w1 = taps > 1 ? wy[a + 1] : 0.0f;
#define COMPOSITE_SPAN(x0, x1) \
            (bilinear ? composite_span_bilinear((x0), (x1), ni, width, d0, d1, w0, w1, \
                                                inverse_scale, t_i, eye_x, dy2, inverse_d2, \
                                                row, links, bits, path_table, \
                                                max_ray_opacity) \
                      : composite_span_perspective((x0), (x1), ni, dense_first, row_stride, \
                                                   taps, wy + a, inverse_scale, \
                                                   t_i, reach, inverse_reach, eye_x, dy2, \
                                                   inverse_d2, row, links, bits, \
                                                   path_table, max_ray_opacity))
/* The pixels a union of runs [u.x, u.y) feeds -- those within reach of its voxels -- from
 * the first not yet reached on (the row's first such pixel kept for its extent). */
#define COMPOSITE_UNION(u)                                                                    \
            do {                                                                              \
                int x0 = ifloor(scale * ((float)(u).x - reach) + t_i);                        \
                int x1 = iceil(scale * ((float)((u).y - 1) + reach) + t_i);                   \
                x0 = x0 > reached ? x0 : reached;                                             \
                x0 = x0 > 0 ? x0 : 0;                                                         \
                x1 = x1 < width - 1 ? x1 : width - 1;                                         \
                if (x1 >= x0) {                                                               \
                    first = x0 < first ? x0 : first;                                          \
                    reached = COMPOSITE_SPAN(x0, x1);                                         \
                }                                                                             \
            } while (0)
/* The band row's pixels composited this slice, [first, reached), into its rows' extent. */
#define NOTE_EXTENT()                                                                         \
            do {                                                                              \
                int2 e = extent[b / EXTENT_ROWS];                                             \
                e.x = first < e.x ? first : e.x;                                              \
                e.y = reached > e.y ? reached : e.y;                                          \
                extent[b / EXTENT_ROWS] = e;                                                  \
            } while (0)
            int first = width, reached = 0;
#if SKIP_RUNS
            if (taps <= 2) {
                /* One or two tap rows: the parallel kernel's two-way merge. */
                __global const int2 *s0 = spans + t0 * span_stride, *s1 = s0 + span_stride;
                const int n0 = span_count[t0], n1 = taps > 1 ? span_count[t0 + 1] : 0;
                int p0 = 0, p1 = 0;
                while (p0 < n0 || p1 < n1) {
                    const int2 u = next_union(s0, n0, &p0, s1, n1, &p1);
                    COMPOSITE_UNION(u);
                }
                NOTE_EXTENT();
                continue;
            }
            /* More tap rows: walk the union of their decoded runs in order of their starts. */
            int cursor[MAX_TAPS];
            for (int r = 0; r < taps; ++r)
                cursor[r] = 0;
            for (;;) {
                int best = -1, start = 0;
                for (int r = 0; r < taps; ++r) {
                    if (cursor[r] < span_count[t0 + r]) {
                        const int x = spans[(t0 + r) * span_stride + cursor[r]].x;
                        if (best < 0 || x < start)
                            best = r, start = x;
                    }
                }
                if (best < 0)
                    break;
                int2 u = spans[(t0 + best) * span_stride + cursor[best]++];
                for (int grew = 1; grew;) {
                    grew = 0;
                    for (int r = 0; r < taps; ++r) {
                        while (cursor[r] < span_count[t0 + r]) {
                            const int2 v = spans[(t0 + r) * span_stride + cursor[r]];
                            if (v.x > u.y)
                                break;
                            u.y = v.y > u.y ? v.y : u.y;
                            ++cursor[r];
                            grew = 1;
                        }
                    }
                }
                COMPOSITE_UNION(u);
            }
            NOTE_EXTENT();
#else
            /* Every pixel the slice reaches: the dense reference. */
            int x0 = ifloor(scale * (-reach) + t_i);
            int x1 = iceil(scale * ((float)(ni - 1) + reach) + t_i);
            x0 = x0 > 0 ? x0 : 0;
            x1 = x1 < width - 1 ? x1 : width - 1;
            if (x1 >= x0) {
                first = x0;
                reached = COMPOSITE_SPAN(x0, x1);
                NOTE_EXTENT();
            }
#endif
#undef COMPOSITE_SPAN
#undef COMPOSITE_UNION
#undef NOTE_EXTENT
        }

        /* Back to zeros where this slice decoded, for the next slice. */
        for (int t = 0; t < count; ++t) {
            __global sample_t *d = dense + t * row_stride;
            __global const int2 *sp = spans + t * span_stride;
            for (int r = 0; r < span_count[t]; ++r)
                clear_span(d, sp[r].x, sp[r].y);
        }
    }
}
