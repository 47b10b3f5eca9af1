/* SOURCE=1 of kernels/composite_parallel.cl: voxels classified on the fly from the raw volume
 * (fast classification, Lacroute & Levoy '94 section 5) instead of decoded from a run-length
 * encoding. Included by the template after rows_opaque_around.
 *
 * The raw volume stays on the device in its own type, [z][y][x] as the user gave it, and is
 * read with the principal axis's strides (no per-axis copy); shaded, each value sits beside
 * its voxel's normal code (source_voxel_t), so one cache line serves both. Per voxel scanline (k, j) the
 * host gives the stretches [i0, i1) of its node row (k >> NODE_SHIFT, j >> NODE_SHIFT) that the
 * min-max octree could not prove transparent; only their voxels are classified:
 *
 *   integer data (LUT 1): one lookup of the classified voxel (colour * opacity, opacity) at
 *            row value + LUT_BIAS of a table over the volume's value range, which the host
 *            computed per transfer function as TransferFunction's tables (float32) and
 *            zeroed where opacity <= min_voxel_opacity (the RLE path never stores those);
 *            with GRADIENT_OPACITY the table is not zeroed: the voxel is scaled by the
 *            gradient-opacity curve at |g| and the threshold applied after;
 *   float data (LUT 0): linear interpolation of the control points (numpy.interp, in float),
 *            times the gradient-opacity curve, then the threshold;
 *   then     shaded through the frame's shade table by the normal code the host quantised
 *            once per volume.
 *
 * -D options besides the template's: VALUE_TYPE (uchar, ushort, short, float), LUT, LUT_BIAS
 * (minus the volume's smallest value: a value's table row is value + LUT_BIAS), GRADIENT_OPACITY
 * (0/1), NODE_SHIFT (log2 of the octree's base node size).
 *
 * The stretch buffer (`stretches`, int) starts with a header, per principal axis:
 *   [0..2] element strides of i, j and k in the raw volume, [3] node rows along j,
 *   [4] where the node rows' stretch offsets start, [5] where the stretches (int2) start,
 *   [6..7] unused;
 * offsets[row] .. offsets[row + 1] index the stretches of node row row (nk_b * nj_b + 1 of them).
 * The transfer-function buffer (`classes`, float):
 *   [0] min_voxel_opacity, [1] opacity points, [2] colour points, [3] gradient points,
 *   then LUT: N classified voxels, CHANNELS + 1 floats each;
 *   or interpolation: opacity x, y, slope, then per channel colour x, y, slope;
 *   then (GRADIENT_OPACITY) gradient-opacity x, y, slope.
 * (Counts in float: exact up to 2^24.)
 */

#define SOURCE_HEADER 8
/* Voxels of a stretch tested at once for feeding only opaque pixels. */
#define SOURCE_CHUNK 16
#define CLASS_HEADER 4

/* A voxel of the raw volume as the kernel reads it. */
#if SHADED
typedef struct {
    VALUE_TYPE value;
    ushort normal;    /* the normal code, quantised once per volume */
} source_voxel_t;
#define VOXEL_VALUE(voxels, index) ((voxels)[index].value)
#define VOXEL_NORMAL(voxels, index) ((voxels)[index].normal)
#else
typedef VALUE_TYPE source_voxel_t;
#define VOXEL_VALUE(voxels, index) ((voxels)[index])
#endif

#include "interp_points.h"  /* in float */

/* What classify_voxel reads of the transfer-function buffer, read once a row (the compiler
 * cannot keep them in registers itself: the dense rows written in between might alias them). */
typedef struct {
    float min_opacity;
    int opacity_count, color_count, gradient_count;
    __global const float *opacity, *color, *gradient;
} classes_t;

static classes_t read_classes(__global const float *classes)
{
    classes_t c;
    c.min_opacity = classes[0];
    c.opacity_count = (int)classes[1];
    c.color_count = (int)classes[2];
    c.gradient_count = (int)classes[3];
    c.opacity = classes + CLASS_HEADER;
#if LUT
    /* LUT: opacity_count is the table size, of premultiplied voxels. */
    c.color = c.opacity;
    c.gradient = c.opacity + (CHANNELS + 1) * c.opacity_count;
#else
    c.color = c.opacity + 3 * c.opacity_count;
    c.gradient = c.color + 3 * CHANNELS * c.color_count;
#endif
    return c;
}

/* The classified (premultiplied, unshaded) voxel at `index` of the raw volume. */
static sample_t classify_voxel(__global const source_voxel_t *values,
                               __global const float *magnitude,
                               const classes_t *c, long index)
{
#if LUT
    const int entry = (int)VOXEL_VALUE(values, index) + LUT_BIAS;
    const sample_t voxel = ((__global const sample_t *)c->opacity)[entry];
#if GRADIENT_OPACITY
    const float g = interp_points(magnitude[index], c->gradient, c->gradient_count);
    return ALPHA(voxel) * g > c->min_opacity ? voxel * g : ZERO_SAMPLE;
#else
    return voxel;
#endif
#else
    const float x = (float)VOXEL_VALUE(values, index);
    float alpha = interp_points(x, c->opacity, c->opacity_count);
    const int n = c->color_count;
    const float c0 = interp_points(x, c->color, n);
#if CHANNELS == 3
    const float c1 = interp_points(x, c->color + 3 * n, n);
    const float c2 = interp_points(x, c->color + 6 * n, n);
#endif
#if GRADIENT_OPACITY
    alpha = alpha * interp_points(magnitude[index], c->gradient, c->gradient_count);
#endif
    const float a = alpha > c->min_opacity ? alpha : 0.0f;
#if CHANNELS == 1
    return (float2)(c0 * a, a);
#else
    return (float4)(c0 * a, c1 * a, c2 * a, a);
#endif
#endif
}

/* Classify and shade the octree's stretches of voxel scanline (k, j) into its dense row (voxel
 * i at dense[i + 1]); record them in `spans` and return their count. As the RLE decode_row, a
 * stretch is skipped when every pixel it feeds in the band rows `above` and `below` is opaque
 * (by their opaque bits).
 * The spans recorded are the runs of visible voxels inside the stretches. */
static int decode_source_row(__global const int *stretches,
                             __global const source_voxel_t *values,
                             __global const float *magnitude,
                             __global const float *classes, __global const float2 *shade,
                             int k, int j, __global sample_t *dense, __global int2 *spans,
                             __global const uint *above, int has_above,
                             __global const uint *below, int has_below, int shift_i)
{
    const classes_t c = read_classes(classes);
    const long stride_i = stretches[0];
    const long base = (long)j * stretches[1] + (long)k * stretches[2];
    const int row = (k >> NODE_SHIFT) * stretches[3] + (j >> NODE_SHIFT);
    __global const int *offsets = stretches + stretches[4];
    __global const int2 *list = (__global const int2 *)(stretches + stretches[5]);
    int count = 0;
    for (int s = offsets[row]; s < offsets[row + 1]; ++s) {
        const int2 stretch = list[s];
        /* The pixel loop then walks only the visible runs inside the stretch, as it walks
         * the stored runs of an encoding, and only the runs need clearing afterwards. */
        int open = -1;
        for (int first = stretch.x; first < stretch.y; first += SOURCE_CHUNK) {
            const int end = first + SOURCE_CHUNK < stretch.y ? first + SOURCE_CHUNK : stretch.y;
#if SKIP_OPAQUE
            /* A stretch merges the nodes of B x B scanlines, so it is longer than one
             * scanline's visible runs: tested a chunk at a time, voxels [first, end) feed pixels
             * [first, end - 1 + REACH_I] of both rows (voxel-index terms). Their dense samples
             * stay zero. */
            const int x0 = first + shift_i, x1 = end + shift_i + REACH_I;
            if (rows_opaque_around(above, has_above, below, has_below, x0, x1)) {
                if (open >= 0)
                    spans[count++] = (int2)(open, first);
                open = -1;
                continue;
            }
#endif
            long index = base + first * stride_i;
            for (int v = first; v < end; ++v, index += stride_i) {
                sample_t sample = classify_voxel(values, magnitude, &c, index);
                if (ALPHA(sample) > 0.0f) {
#if SHADED
                    sample = shade_voxel(sample, shade[VOXEL_NORMAL(values, index)]);
#endif
                    /* Only visible voxels are written: outside the runs recorded in `spans`
                     * the dense row is zero already (and zeroed again after the slice). */
                    dense[v + 1] = sample;
                    open = open < 0 ? v : open;
                } else if (open >= 0) {
                    spans[count++] = (int2)(open, v);
                    open = -1;
                }
            }
        }
        if (open >= 0)
            spans[count++] = (int2)(open, stretch.y);
    }
    return count;
}
