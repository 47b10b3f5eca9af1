/* Perspective shear-warp: the per-slice resampling and compositing of composite_parallel.cl's
 * -D PERSPECTIVE=1 specialisation (included there after its helpers).
 *
 * Slice k lands in the intermediate image scaled by s = (k_near - e_k) / (k - e_k) <= 1 and
 * translated, x = s i + t_i: intermediate pixel (x, y) is centred on the slice's voxel
 * coordinates xc = (x - t_i) / s, yc = (y - t_j) / s. It takes a separable tent of half-width
 * `reach` voxels around them, divided by the tent's sum over all integers (voxels beyond the
 * slice are zeros that keep their weight): reach 1 -- bilinear -- for slices at scales of
 * factor.MINIFY_BELOW and above, 1 / s -- the footprint of one intermediate pixel -- below.
 * The weights vary from pixel to pixel (the phase of xc does), so each pixel computes its own;
 * the taps of one intermediate row are the same for every pixel of it.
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

/* floor and ceil for the coordinates of one frame (|v| < 2^31), in plain arithmetic. */
static int ifloor(float v)
{
    const int i = (int)v;
    return (float)i > v ? i - 1 : i;
}

static int iceil(float v)
{
    return -ifloor(-v);
}

/* alpha'/alpha for opacity a on a ray with squared path length q: bilinear in the table. */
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
    __global const float *r0 = table + row * (PATH_ALPHA_SIZE + 1) + entry;
    __global const float *r1 = r0 + (PATH_ALPHA_SIZE + 1);
    const float c0 = r0[0] + fa * (r0[1] - r0[0]);
    const float c1 = r1[0] + fa * (r1[1] - r1[0]);
    return c0 + fq * (c1 - c0);
}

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
 * [row_lo, row_hi] (band-relative, inclusive; none: opaque). */
static int rows_opaque(__global int *skip, int y_first, int link_stride, int row_lo, int row_hi,
                       int i, int end, float scale, float t_i, float reach, int width)
{
    int x0 = ifloor(scale * ((float)i - reach) + t_i);
    int x1 = iceil(scale * ((float)(end - 1) + reach) + t_i) + 1;
    x0 = x0 < 0 ? 0 : x0;
    x1 = x1 > width ? width : x1;
    for (int r = row_lo; r <= row_hi; ++r) {
        __global int *links = skip + (size_t)(y_first + r) * link_stride;
        if (!(links[x0] != 0 && next_open(links, x0) >= x1))
            return 0;
    }
    return 1;
}

/* Composite pixels [x_first, x_last] of band row y with the tent taps of the voxel rows
 * [j_first, j_first + rows) (scratch rows dense_first + 0 ...); returns x_last + 1. */
static int composite_span_perspective(int x_first, int x_last, int y, int ni,
                                      __global const sample_t *dense_first, int row_stride,
                                      int j_first, int rows, const float *wy,
                                      float inverse_scale, float t_i, float reach,
                                      float inverse_reach, float eye_x, float dy2,
                                      float inverse_d2, __global sample_t *row,
                                      __global int *links, __global const float *path_table,
                                      float max_ray_opacity)
{
    float wx[MAX_TAPS];
    int x = x_first;
    while (x <= x_last) {
#if SKIP_OPAQUE
        if (links[x] != 0) {
            x = next_open(links, x);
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
        const float alpha = ALPHA(v);
        sample_t acc = row[x];
        const float acc_a = ALPHA(acc);
        const float dx = (float)x - eye_x;
        const float q = 1.0f + (dx * dx + dy2) * inverse_d2;
        const float gain = alpha > 0.0f && acc_a < max_ray_opacity
                         ? (1.0f - acc_a) * path_correction_ratio(path_table, alpha, q) : 0.0f;
        acc += gain * v;
        row[x] = acc;
#if SKIP_OPAQUE
        links[x] = ALPHA(acc) >= max_ray_opacity ? x + 1 : 0;  /* it was 0 */
#endif
        ++x;
    }
    return x;
}
