/* Perspective shear-warp: the per-slice resampling and compositing of composite_parallel.cl's
 * -D PERSPECTIVE=1 specialisation (included there after its helpers).
 *
 * Slice k lands in the intermediate image scaled by s = (k_unit - e_k) / (k - e_k) (above 1
 * in front of the plane k_unit, the renderer's unit-slice depth) and translated, x = s i + t_i:
 * intermediate pixel (x, y) is centred on the slice's voxel coordinates xc = (x - t_i) / s,
 * yc = (y - t_j) / s. It takes a separable tent of half-width
 * `reach` voxels around them, divided by the tent's sum over all integers (voxels beyond the
 * slice are zeros that keep their weight): reach 1 -- bilinear, two taps, four pixels at a
 * time -- for slices at scales of factor.MINIFY_BELOW and above, 1 / s -- the footprint of one
 * intermediate pixel -- below. The weights vary from pixel to pixel (the phase of xc does), so
 * each pixel computes its own; the taps of one intermediate row are the same for every pixel
 * of it.
 *
 * A band of ROWS intermediate rows needs about (ROWS - 1) / s + 2 reach + 1 voxel rows per
 * slice: they are decoded once each into the work-item's dense scratch rows (the host sizes
 * the scratch by the frame's smallest scale: frame->dense_rows). Each pixel's ray has its own
 * path length through a slice, p^2 = 1 + ((x - x_e)^2 + (y - y_e)^2) / d^2, so its opacity
 * correction comes from a 2-D table over (alpha, p^2) (tables.path_correction_table).
 *
 * Needs: MAX_TAPS (the most taps a tent can have along one axis), DENSE_ROWS_MAX (the most
 * scratch rows a frame may ask for), PATH_ALPHA_SIZE, PATH_Q_STEP and PATH_Q_ROWS.
 */

/* alpha'/alpha for opacity a on a ray with squared path length q: bilinear in the table.
 * Its entry (row, e) pairs rows row and row + 1 at alpha e, so one float4 load brings the
 * four corners: (T[row][e], T[row + 1][e], T[row][e + 1], T[row + 1][e + 1]). */
static float path_correction_ratio(__global const float *table, float a, float q)
{
    const float t = a * (float)PATH_ALPHA_SIZE;
    int entry = (int)t;
    entry = entry < PATH_ALPHA_SIZE - 1 ? entry : PATH_ALPHA_SIZE - 1;
    const float fa = t - (float)entry;
    float r = (q - 1.0f) * (1.0f / PATH_Q_STEP);
    r = r > 0.0f ? r : 0.0f;
    int row = (int)r;
    row = row < PATH_Q_ROWS - 2 ? row : PATH_Q_ROWS - 2;
    const float fq = r - (float)row;
    const float4 c = LOAD(float4, table + 2 * (row * (PATH_ALPHA_SIZE + 1) + entry));
    const float c0 = c.x + fa * (c.z - c.x);
    const float c1 = c.y + fa * (c.w - c.y);
    return c0 + fq * (c1 - c0);
}

/* The same for four samples at once, operation for operation. */
static float4 path_correction_ratio4(__global const float *table, float4 a, float4 q)
{
    const float4 t = a * (float)PATH_ALPHA_SIZE;
    int4 entry = convert_int4(t);
    entry = entry < PATH_ALPHA_SIZE - 1 ? entry : (int4)(PATH_ALPHA_SIZE - 1);
    const float4 fa = t - convert_float4(entry);
    float4 r = (q - 1.0f) * (1.0f / PATH_Q_STEP);
    r = r > 0.0f ? r : (float4)(0.0f);
    int4 row = convert_int4(r);
    row = row < PATH_Q_ROWS - 2 ? row : (int4)(PATH_Q_ROWS - 2);
    const float4 fq = r - convert_float4(row);
    const int4 at = 2 * (row * (PATH_ALPHA_SIZE + 1) + entry);
    const float4 c0 = LOAD(float4, table + at.x), c1 = LOAD(float4, table + at.y);
    const float4 c2 = LOAD(float4, table + at.z), c3 = LOAD(float4, table + at.w);
    const float4 lo = (float4)(c0.x, c1.x, c2.x, c3.x), hi = (float4)(c0.y, c1.y, c2.y, c3.y);
    const float4 lo1 = (float4)(c0.z, c1.z, c2.z, c3.z), hi1 = (float4)(c0.w, c1.w, c2.w, c3.w);
    const float4 r0 = lo + fa * (lo1 - lo);
    const float4 r1 = hi + fa * (hi1 - hi);
    return r0 + fq * (r1 - r0);
}

/* One pixel's gain and compositing, the same in every resampler: "over" with the opacity
 * correction of its own ray (squared path length q), and its skip link. */
#define COMPOSITE_PIXEL(v, x, q)                                                              \
    do {                                                                                      \
        const float alpha_ = ALPHA(v);                                                        \
        sample_t acc_ = row[x];                                                               \
        const float acc_a_ = ALPHA(acc_);                                                     \
        const float gain_ = alpha_ > 0.0f && acc_a_ < max_ray_opacity                         \
                          ? (1.0f - acc_a_) * path_correction_ratio(path_table, alpha_, (q))  \
                          : 0.0f;                                                             \
        acc_ += gain_ * (v);                                                                  \
        row[x] = acc_;                                                                        \
        LINK_PIXEL(x, ALPHA(acc_));                                                           \
    } while (0)
#if SKIP_OPAQUE
#define LINK_PIXEL(x, a) mark_opaque(links, bits, (x), (a) >= max_ray_opacity)
#else
#define LINK_PIXEL(x, a) ((void)0)
#endif

/* The tent taps of a sample centred at voxel coordinate c: the first voxel index and the
 * normalised weights of voxels first, first + 1, ..., first + count - 1 (all integers strictly
 * within reach, in the slice or not). Returns count. */
static int tent_taps(float c, float reach, float inverse_reach, float *weights, int *first)
{
    const int lo = ifloor(c - reach) + 1;
    int hi = iceil(c + reach) - 1;
    hi = hi < lo + MAX_TAPS - 1 ? hi : lo + MAX_TAPS - 1;
    float sum = 0.0f;
    int n = 0;
    for (int i = lo; i <= hi; ++i, ++n) {
        const float d = (float)i - c;
        const float w = 1.0f - (d < 0.0f ? -d : d) * inverse_reach;
        weights[n] = w > 0.0f ? w : 0.0f;
        sum += weights[n];
    }
    const float scale = sum > 0.0f ? 1.0f / sum : 0.0f;
    for (int t = 0; t < n; ++t)
        weights[t] *= scale;
    *first = lo;
    return n;
}

/* Whether every pixel that voxels [i, end) of voxel row j feed is opaque in the band rows
 * [row_lo, row_hi] (band-relative, inclusive; none, or no pixel fed: opaque), by the rows'
 * opaque bits (composite_parallel.cl's bits_all_set; following the skip links instead was a
 * third of the MRI head's perspective compositing instructions and most of its mispredicted
 * branches, callgrind). */
static int rows_opaque(__global const uint *opaque_bits, int y_first, int bit_words, int row_lo,
                       int row_hi, int i, int end, float scale, float t_i, float reach, int width)
{
    int x0 = ifloor(scale * ((float)i - reach) + t_i);
    int x1 = iceil(scale * ((float)(end - 1) + reach) + t_i) + 1;
    x0 = x0 < 0 ? 0 : x0;
    x1 = x1 > width ? width : x1;
    if (x1 <= x0)
        return 1;
    for (int r = row_lo; r <= row_hi; ++r)
        if (!bits_all_set(opaque_bits + (size_t)(y_first + r) * bit_words, x0, x1))
            return 0;
    return 1;
}

/* Composite pixels [x_first, x_last] of one band row with the tent taps (weights wy) of `rows`
 * consecutive voxel rows, dense_first the first one's scratch row; returns one past the last
 * pixel reached. */
static int composite_span_perspective(int x_first, int x_last, int ni,
                                      __global const sample_t *dense_first, int row_stride,
                                      int rows, const float *wy,
                                      float inverse_scale, float t_i, float reach,
                                      float inverse_reach, float eye_x, float dy2,
                                      float inverse_d2, __global sample_t *row,
                                      __global int *links, __global uint *bits,
                                      __global const float *path_table, float max_ray_opacity)
{
    float wx[MAX_TAPS];
    int x = x_first;
    while (x <= x_last) {
#if SKIP_OPAQUE
        if (links[x] != 0) {
            x = next_open_from(links, bits, x);
            continue;
        }
#endif
        int i_first;
        const int n = tent_taps(((float)x - t_i) * inverse_scale, reach, inverse_reach, wx, &i_first);
        /* Voxels outside [0, ni) are zeros: leave their taps out (after normalising). */
        const int a = i_first < 0 ? -i_first : 0;
        const int b = i_first + n > ni ? ni - i_first : n;
        sample_t v = ZERO_SAMPLE;
        for (int r = 0; r < rows; ++r) {
            __global const sample_t *d = dense_first + r * row_stride + i_first + 1;
            sample_t h = ZERO_SAMPLE;
            for (int t = a; t < b; ++t)
                h += wx[t] * d[t];
            v += wy[r] * h;
        }
        const float dx = (float)x - eye_x;
        const float q = 1.0f + (dx * dx + dy2) * inverse_d2;
        COMPOSITE_PIXEL(v, x, q);
        ++x;
    }
    return x;
}

#if PIXEL_GROUP == 4
/* Four pixels' samples as one group vector (gathered: each pixel has its own taps). */
#if CHANNELS == 1
#define GATHER_GROUP(d, at) ((float8)((d)[(at).x], (d)[(at).y], (d)[(at).z], (d)[(at).w]))
#else
#define GATHER_GROUP(d, at) ((float16)((d)[(at).x], (d)[(at).y], (d)[(at).z], (d)[(at).w]))
#endif

/* Four open pixels x .. x + 3 of a bilinear slice at once: the scalar path's arithmetic,
 * operation for operation, on vectors (FP_CONTRACT is off), so the image does not depend on
 * which pixels went through which path. */
static void composite_group_bilinear(int x, int ni, __global const sample_t *d0,
                                     __global const sample_t *d1, float w0, float w1,
                                     float inverse_scale, float t_i, float eye_x, float dy2,
                                     float inverse_d2, __global sample_t *row,
                                     __global int *links, __global uint *bits,
                                     __global const float *path_table, float max_ray_opacity)
{
    const float4 xs = (float4)((float)x, (float)(x + 1), (float)(x + 2), (float)(x + 3));
    float4 xc = (xs - t_i) * inverse_scale;
    xc = xc < -1.0f ? (float4)(-1.0f) : (xc > (float)ni ? (float4)((float)ni) : xc);
    int4 i0 = convert_int4(xc);
    i0 = convert_float4(i0) > xc ? i0 - 1 : i0;                /* floor */
    i0 = i0 > ni - 1 ? (int4)(ni - 1) : i0;
    const float4 f = xc - convert_float4(i0);
    const int4 left = i0 + 1, right = i0 + 2;
    const group_t f8 = SPREAD(f), g8 = SPREAD(1.0f - f);
    const group_t v = w0 * (g8 * GATHER_GROUP(d0, left) + f8 * GATHER_GROUP(d0, right))
                    + w1 * (g8 * GATHER_GROUP(d1, left) + f8 * GATHER_GROUP(d1, right));
    const float4 a = GROUP_ALPHA(v);
    group_t acc = VLOAD_GROUP(row + x);
    const float4 acc_a = GROUP_ALPHA(acc);
    const float4 dx = xs - eye_x;
    const float4 q = 1.0f + (dx * dx + dy2) * inverse_d2;
    const float4 ratio = path_correction_ratio4(path_table, a, q);
    const float4 gain = a > 0.0f && acc_a < max_ray_opacity ? (1.0f - acc_a) * ratio : 0.0f;
    acc += SPREAD(gain) * v;
    VSTORE_GROUP(acc, row + x);
#if SKIP_OPAQUE
    mark_opaque4(links, bits, x, GROUP_ALPHA(acc) >= max_ray_opacity);
#endif
}
#endif

/* composite_span_perspective for a slice of reach 1 (bilinear): two taps a row, no weight
 * arrays, four open pixels at a time where it can. Rows d0 (voxel row j0) and d1 (j0 + 1)
 * with weights w0, w1 (a row outside the volume comes with weight 0). */
static int composite_span_bilinear(int x_first, int x_last, int ni, int width,
                                   __global const sample_t *d0, __global const sample_t *d1,
                                   float w0, float w1, float inverse_scale, float t_i,
                                   float eye_x, float dy2, float inverse_d2,
                                   __global sample_t *row, __global int *links,
                                   __global uint *bits, __global const float *path_table,
                                   float max_ray_opacity)
{
    int x = x_first;
    while (x <= x_last) {
#if SKIP_OPAQUE
        if (links[x] != 0) {
            x = next_open_from(links, bits, x);
            continue;
        }
#endif
#if PIXEL_GROUP == 4
        /* A group may run up to three pixels past x_last (never past the image's width): each
         * is computed exactly from the dense rows -- zero where nothing is stored, decoded
         * wherever an open pixel needs it -- so that changes nothing but saves the tail. */
        if (x + 3 < width) {
#if SKIP_OPAQUE
            const int4 open = LOAD(int4, links + x);
            if ((open.y | open.z | open.w) == 0)
#endif
            {
                composite_group_bilinear(x, ni, d0, d1, w0, w1, inverse_scale, t_i, eye_x, dy2,
                                         inverse_d2, row, links, bits, path_table,
                                         max_ray_opacity);
                x += 4;
                continue;
            }
        }
#endif
        /* Beyond voxels -1 and ni -- the dense rows' zero ends -- the sample is zero: clamp
         * the position there (a pixel within reach of the slice may lie up to a pixel past
         * them), so that the taps stay in the row and weigh only zeros. */
        float xc = ((float)x - t_i) * inverse_scale;
        xc = xc < -1.0f ? -1.0f : (xc > (float)ni ? (float)ni : xc);
        int i0 = ifloor(xc);
        i0 = i0 > ni - 1 ? ni - 1 : i0;
        const float f = xc - (float)i0;
        /* d[i + 1] is voxel i. */
        const sample_t v = w0 * ((1.0f - f) * d0[i0 + 1] + f * d0[i0 + 2])
                         + w1 * ((1.0f - f) * d1[i0 + 1] + f * d1[i0 + 2]);
        const float dx = (float)x - eye_x;
        const float q = 1.0f + (dx * dx + dy2) * inverse_d2;
        COMPOSITE_PIXEL(v, x, q);
        ++x;
    }
    return x;
}
