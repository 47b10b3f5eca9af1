/* The 2-D warp that finishes a shear-warp frame: every final pixel (u, v) looks up its
 * intermediate-image position (x, y) = inverse_warp * (u, v, 1), blends the four nearest
 * intermediate pixels bilinearly (zero outside the intermediate image) and composites the
 * result over the background. Output is premultiplied RGBA.
 *
 *   CHANNELS   1 (intermediate pixels are (c, a)) or 3 ((r, g, b, a))
 *   UINT8      0: float32 out; 1: 8-bit out, each premultiplied value rounded to the nearest
 *              of 0..255 here, so the frame is never stored as float
 *   OUT_CHANNELS  the output pixel's values, as PIL's image modes: 4 RGBA (default), 3 RGB,
 *              2 LA (luminance, alpha), 1 L; without alpha a pixel is the premultiplied colour
 *              over the background, as VolPack's VP_RGB / VP_LUMINANCE images are. L and LA
 *              take the red value: the host asks for them only where the frame is gray.
 *   ROW_LOOP   1: a work-item warps a whole output row, spending the sampling work only on
 *              the stretch of the row that the intermediate image covers -- with the
 *              compositing kernel's row extents, only where it can take a tap from a pixel
 *              that was composited (composited_span) -- (CPUs, where per-work-item overhead
 *              dominates a per-pixel launch); 0: one pixel each (GPUs)
 *   PERSPECTIVE 0: the inverse warp is affine; 1: projective, (x, y) = (inverse * (u, v, 1)) /
 *              (inverse_q * (u, v, 1)), one divide per pixel, and nothing where the
 *              denominator is not positive (the ray would meet the slices behind the eye)
 *   WARP_LANES pixels of a row a step (1, 4, 8 or 16; ROW_LOOP only): their coordinates,
 *              floors and weights in float vectors, then each pixel's taps fetched as two
 *              neighbour pairs and blended. The scalar step (1) spent half its instructions
 *              on that per-pixel coordinate arithmetic; 8 lanes measured 34 % faster on gray
 *              512^2 frames and 44 % on RGB 1024^2 (CT head, this 2-vCPU AVX-512 machine),
 *              bit for bit the same image. At 8, a full step's pairs are then transposed
 *              into lane vectors and blended lane-parallel (LANE_TAPS, below); fetching
 *              them a scalar load per lane and channel instead had lost on RGB.
 */

#ifndef PERSPECTIVE
#define PERSPECTIVE 0
#endif

#include "frame.h"

#include "sample.h"
#include "plain_builtins.h"

#ifndef OUT_CHANNELS
#define OUT_CHANNELS 4
#endif

#if UINT8
typedef uchar value_t;
typedef uchar2 value2_t;
typedef uchar4 value4_t;
/* Round to nearest, saturating (plain arithmetic: convert_*_sat may become a call). */
static uchar4 to_values(float4 c)
{
    float4 x = c * 255.0f + 0.5f;
    x = x < 0.0f ? 0.0f : x;
    x = x > 255.0f ? 255.0f : x;
    return convert_uchar4(x);
}
#else
typedef float value_t;
typedef float2 value2_t;
typedef float4 value4_t;
#define to_values(c) (c)
#endif

/* put_pixel(row, u, count, c): pixel u of an output row of `count` pixels, from premultiplied
 * RGBA c over the background, as OUT_CHANNELS values. */
#if OUT_CHANNELS == 3
typedef struct { value_t r, g, b; } pixel_t;  /* 3 or 12 bytes: a vector3 would take 4 or 16 */
#if UINT8
#define STORED_AS uint  /* the four values as one word */
#define AS_STORED as_uint
#else
#define STORED_AS float4
#define AS_STORED
#endif
/* All four values in one store (three by values measured 22 % slower, 8-bit 1024^2), the
 * fourth landing on the next pixel's first, which that pixel's own store then overwrites:
 * with ROW_LOOP a row's pixels are written left to right by one work-item. The row's last
 * pixel, whose fourth value would land on the next row, goes by values; so does every pixel
 * without ROW_LOOP, where neighbours are other work-items. */
static void put_pixel(__global pixel_t *row, int u, int count, float4 c)
{
    const value4_t v = to_values(c);
    if (ROW_LOOP && u + 1 < count) {
        STORE(STORED_AS, AS_STORED(v), row + u);
    } else {
        row[u].r = v.x;
        row[u].g = v.y;
        row[u].b = v.z;
    }
}
#else
#if OUT_CHANNELS == 4
typedef value4_t pixel_t;
#define to_pixel(c) to_values(c)
#elif OUT_CHANNELS == 2
typedef value2_t pixel_t;
#define to_pixel(c) (to_values(c).xw)
#elif OUT_CHANNELS == 1
typedef value_t pixel_t;
#define to_pixel(c) (to_values(c).x)
#else
#error "OUT_CHANNELS must be 1, 2, 3 or 4"
#endif
#define put_pixel(row, u, count, c) ((row)[u] = to_pixel(c))
#endif

#ifndef WARP_LANES
#define WARP_LANES 1
#endif
#define VEC_(t, n) t##n
#define VEC(t, n) VEC_(t, n)
#if WARP_LANES == 1
typedef float lanes_f;
typedef int lanes_i;
#define TO_INT convert_int
#define TO_FLOAT convert_float
#define LANE_INDEX 0.0f
#define STORE_LANES(type, value, array) ((array)[0] = (value))
#else
typedef VEC(float, WARP_LANES) lanes_f;
typedef VEC(int, WARP_LANES) lanes_i;
/* The compiler's own conversions: PoCL's convert_int16 / convert_float16 are calls, and a
 * 16-lane program that made them lost its kernel when PoCL loaded it back from its cache. */
#define TO_INT(v) __builtin_convertvector((v), lanes_i)
#define TO_FLOAT(v) __builtin_convertvector((v), lanes_f)
#define STORE_LANES(type, value, array) STORE_PRIVATE(VEC(type, WARP_LANES), (value), (array))
#if WARP_LANES == 4
#define LANE_INDEX ((lanes_f)(0.0f, 1.0f, 2.0f, 3.0f))
#elif WARP_LANES == 8
#define LANE_INDEX ((lanes_f)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f))
#elif WARP_LANES == 16
#define LANE_INDEX ((lanes_f)(0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f, 8.0f, 9.0f, \
                              10.0f, 11.0f, 12.0f, 13.0f, 14.0f, 15.0f))
#else
#error "WARP_LANES must be 1, 4, 8 or 16"
#endif
#endif

/* Two horizontally neighbouring intermediate pixels in one load. */
#if CHANNELS == 1
typedef float4 pair_t;
#define LOAD_PAIR(p) LOAD(float4, (p))
#define LEFT(q) ((q).s01)
#define RIGHT(q) ((q).s23)
#else
typedef float8 pair_t;
#define LOAD_PAIR(p) LOAD(float8, (p))
#define LEFT(q) ((q).s0123)
#define RIGHT(q) ((q).s4567)
#endif

/* LANE_TAPS (WARP_LANES 8): a full step's taps are gathered into lane vectors and blended,
 * composited and rounded lane-parallel, the values stored as whole vectors. Per pixel, the
 * per-tap path spends float4 arithmetic (of which a gray (c, a) uses half), its weights, its
 * rounding and a store. Each pixel's two neighbour pairs are loaded as before and transposed
 * by shuffles (as _MM_TRANSPOSE4_PS and its 8x8 form do); built lane by lane instead, the
 * gather took a shuffle per value and saved only 17 % of the gray warp's instructions (CT
 * head, 1024^2 L) where the transposition saved 51 %. The operations are the per-tap path's,
 * each channel's in one expression as there, so either gives the same bits. */
#if WARP_LANES == 8 && !defined(LANE_TAPS)
#define LANE_TAPS 1
#endif
#ifndef LANE_TAPS
#define LANE_TAPS 0
#endif
#if LANE_TAPS && WARP_LANES != 8
#error "LANE_TAPS needs WARP_LANES 8"
#endif
#if LANE_TAPS
#define SHUFFLE __builtin_shufflevector
#if UINT8
#define VALUES8 uchar8  /* eight values of the output */
#define TO_VALUES_LANES(c) convert_uchar8(lanes_clamped((c) * 255.0f + 0.5f))
static float8 lanes_clamped(float8 x)
{
    x = x < 0.0f ? 0.0f : x;
    return x > 255.0f ? 255.0f : x;
}
#else
#define VALUES8 float8
#define TO_VALUES_LANES(c) (c)
#endif

/* The 4x4 transposes in both 128-bit halves of q0..q3: t[v] holds value v of q0..q3 in its
 * low half and value v + 4 in its high half (pairs interleaved, then fours). */
static void transposed_halves(float8 q0, float8 q1, float8 q2, float8 q3, float8 t[4])
{
    const float8 lo01 = SHUFFLE(q0, q1, 0, 8, 1, 9, 4, 12, 5, 13);
    const float8 lo23 = SHUFFLE(q2, q3, 0, 8, 1, 9, 4, 12, 5, 13);
    const float8 hi01 = SHUFFLE(q0, q1, 2, 10, 3, 11, 6, 14, 7, 15);
    const float8 hi23 = SHUFFLE(q2, q3, 2, 10, 3, 11, 6, 14, 7, 15);
    t[0] = SHUFFLE(lo01, lo23, 0, 1, 8, 9, 4, 5, 12, 13);
    t[1] = SHUFFLE(lo01, lo23, 2, 3, 10, 11, 6, 7, 14, 15);
    t[2] = SHUFFLE(hi01, hi23, 0, 1, 8, 9, 4, 5, 12, 13);
    t[3] = SHUFFLE(hi01, hi23, 2, 3, 10, 11, 6, 7, 14, 15);
}

#if CHANNELS == 1
/* The gray pairs (c, a, c', a') at image + first.sN, N the lane, as four lane vectors t[0..3]:
 * lanes n and n + 4 share a register, so one round of half transposes gives them all. */
static void transposed_pairs(__global const sample_t *image, int8 first, float8 t[4])
{
    transposed_halves(
        (float8)(LOAD(float4, image + first.s0), LOAD(float4, image + first.s4)),
        (float8)(LOAD(float4, image + first.s1), LOAD(float4, image + first.s5)),
        (float8)(LOAD(float4, image + first.s2), LOAD(float4, image + first.s6)),
        (float8)(LOAD(float4, image + first.s3), LOAD(float4, image + first.s7)), t);
}
#else
/* The colour pairs (r, g, b, a, r', g', b', a') at image + first.sN as eight lane vectors
 * t[0..7], the 8x8 transpose: half transposes of lanes 0-3 and of lanes 4-7, whose halves
 * then pair up. */
static void transposed_pairs(__global const sample_t *image, int8 first, float8 t[8])
{
    float8 lo[4], hi[4];
    transposed_halves(LOAD(float8, image + first.s0), LOAD(float8, image + first.s1),
                      LOAD(float8, image + first.s2), LOAD(float8, image + first.s3), lo);
    transposed_halves(LOAD(float8, image + first.s4), LOAD(float8, image + first.s5),
                      LOAD(float8, image + first.s6), LOAD(float8, image + first.s7), hi);
    for (int v = 0; v < 4; ++v) {
        t[v] = SHUFFLE(lo[v], hi[v], 0, 1, 2, 3, 8, 9, 10, 11);
        t[v + 4] = SHUFFLE(lo[v], hi[v], 4, 5, 6, 7, 12, 13, 14, 15);
    }
}
#endif

/* Bilinear in lane vectors: `top` and `bottom` hold each sample value's left neighbour at
 * [v] and right at [v + SAMPLE_VALUES]. */
#define SAMPLE_VALUES (CHANNELS + 1)
#define BLEND(v) ((1.0f - fy) * ((1.0f - fx) * top[v] + fx * top[(v) + SAMPLE_VALUES]) \
                  + fy * ((1.0f - fx) * bottom[v] + fx * bottom[(v) + SAMPLE_VALUES]))

/* Eight premultiplied RGBA pixels over the background, in lane vectors, stored from row[u]. */
static void store_lanes(float8 r, float8 g, float8 b, float8 w, int u, __global pixel_t *row,
                        int out_width)
{
#if UINT8 && (OUT_CHANNELS == 3 || OUT_CHANNELS == 4)
    /* the values interleaved by shuffles: 24 or 32 bytes in two stores, ending where the
     * step's last pixel ends */
    const uchar16 rg = (uchar16)(TO_VALUES_LANES(r), TO_VALUES_LANES(g));
    __global uchar *at = (__global uchar *)(row + u);
#if OUT_CHANNELS == 3
    const uchar16 bb = (uchar16)(TO_VALUES_LANES(b), TO_VALUES_LANES(b));
    STORE(uchar16, SHUFFLE(rg, bb, 0, 8, 16, 1, 9, 17, 2, 10, 18, 3, 11, 19, 4, 12, 20, 5), at);
    STORE(uchar8, SHUFFLE(rg, bb, 13, 21, 6, 14, 22, 7, 15, 23), at + 16);
#else
    const uchar16 ba = (uchar16)(TO_VALUES_LANES(b), TO_VALUES_LANES(w));
    STORE(uchar16, SHUFFLE(rg, ba, 0, 8, 16, 24, 1, 9, 17, 25, 2, 10, 18, 26, 3, 11, 19, 27), at);
    STORE(uchar16, SHUFFLE(rg, ba, 4, 12, 20, 28, 5, 13, 21, 29, 6, 14, 22, 30, 7, 15, 23, 31),
          at + 16);
#endif
#else
#pragma unroll
    for (int l = 0; l < 8; ++l)
        put_pixel(row, u + l, out_width, (float4)(r[l], g[l], b[l], w[l]));
#endif
}

static void warp_lanes(__global const sample_t *image, int pitch, int8 first, float8 fx,
                       float8 fy, float4 background, int u, __global pixel_t *row,
                       int out_width)
{
    float8 top[2 * SAMPLE_VALUES], bottom[2 * SAMPLE_VALUES];
    transposed_pairs(image, first, top);
    transposed_pairs(image + pitch, first, bottom);
#if CHANNELS == 1
    const float8 c = BLEND(0), a = BLEND(1);
    const float8 clear = 1.0f - a;
#if OUT_CHANNELS == 1
    STORE(VALUES8, TO_VALUES_LANES(c + clear * background.x), row + u);
#else
    store_lanes(c + clear * background.x, c + clear * background.y, c + clear * background.z,
                a + clear * background.w, u, row, out_width);
#endif
#else
    const float8 a = BLEND(3);
    const float8 clear = 1.0f - a;
    store_lanes(BLEND(0) + clear * background.x, BLEND(1) + clear * background.y,
                BLEND(2) + clear * background.z, a + clear * background.w, u, row, out_width);
#endif
}
#undef BLEND
#endif

/* Output pixels u .. u + count - 1 of row v (count <= WARP_LANES), written to row[u ..].
 * The intermediate image carries a border of zero pixels (pitch = width + 2, pixel (x, y)
 * at (y + 1) * pitch + x + 1), so a sample's four neighbours are always inside the buffer:
 * no per-tap bounds tests, and the body is branch-free for the vectoriser. */
static void warp_pixels(__global const sample_t *image, int width, int height, float8 inverse,
                        float inverse_q2, float4 background, int u, int v, int count,
                        __global pixel_t *row, int out_width)
{
    const lanes_f uf = (float)u + LANE_INDEX;
    lanes_f x = inverse.s0 * uf + inverse.s1 * (float)v + inverse.s2;
    lanes_f y = inverse.s3 * uf + inverse.s4 * (float)v + inverse.s5;
#if PERSPECTIVE
    const lanes_f q = inverse.s6 * uf + inverse.s7 * (float)v + inverse_q2;
    const lanes_f r = q > 0.0f ? 1.0f / q : 0.0f;
    x = q > 0.0f ? x * r : -1.0f;
    y = q > 0.0f ? y * r : -1.0f;
#endif
    /* Outside the footprint, sample at -1 (all taps on the zero border); testing before
     * converting also keeps far-away x from overflowing the int conversion. */
    x = x > -1.0f && x < (float)width ? x : -1.0f;
    y = y > -1.0f && y < (float)height ? y : -1.0f;
    /* Taps (x0, y0) .. (x0 + 1, y0 + 1) in padded coordinates, all within the buffer;
     * truncating x + 1 >= 0 is its floor. */
    const lanes_i x0 = TO_INT(x + 1.0f), y0 = TO_INT(y + 1.0f);
    const int pitch = width + 2;
    const lanes_i first = y0 * pitch + x0;
    const lanes_f fx_lanes = x - (TO_FLOAT(x0) - 1.0f), fy_lanes = y - (TO_FLOAT(y0) - 1.0f);
#if LANE_TAPS
    if (count == WARP_LANES) {
        warp_lanes(image, pitch, first, fx_lanes, fy_lanes, background, u, row, out_width);
        return;
    }
#endif
    int first_tap[WARP_LANES];
    float wx[WARP_LANES], wy[WARP_LANES];
    STORE_LANES(int, first, first_tap);
    STORE_LANES(float, fx_lanes, wx);
    STORE_LANES(float, fy_lanes, wy);
    for (int l = 0; l < count; ++l) {
        __global const sample_t *row0 = image + first_tap[l];
        const pair_t p0 = LOAD_PAIR(row0), p1 = LOAD_PAIR(row0 + pitch);
        const float fx = wx[l], fy = wy[l];
        const float4 colour = sample_rgba((1.0f - fy) * ((1.0f - fx) * LEFT(p0) + fx * RIGHT(p0))
                                          + fy * ((1.0f - fx) * LEFT(p1) + fx * RIGHT(p1)));
        put_pixel(row, u + l, out_width, colour + (1.0f - colour.w) * background);
    }
}

/* The pixels [first, last) of a row between the real bounds lo and hi, widened by a pixel on
 * each side against rounding (warp_pixels still tests every pixel exactly), within the row.
 * The bounds are held to the row's reach first, so that converting them cannot overflow. */
static int2 pixel_span(float lo, float hi, int out_width)
{
    const float edge = (float)out_width + 2.0f;
    lo = lo > -2.0f ? (lo < edge ? lo : edge) : -2.0f;
    hi = hi > -2.0f ? (hi < edge ? hi : edge) : -2.0f;
    int first = ifloor(lo) - 1, last = iceil(hi) + 1;
    first = first < 0 ? 0 : (first > out_width ? out_width : first);
    last = last < first ? first : (last > out_width ? out_width : last);
    return (int2)(first, last);
}

/* The real interval (lo, hi) of u (empty when hi <= lo) over which output row v samples
 * within the box x in (x_lo, x_hi), y in (y_lo, y_hi) of the intermediate image (plain
 * comparisons: fmin and fmax are calls here, plain_builtins.h). */
#if PERSPECTIVE
/* Projective: each bound, x > x_lo with q > 0 say, is linear in u once multiplied by q
 * (x > x_lo q), so the row's stretch is the intersection of five half-lines. */
static float2 box_span(float8 inverse, float inverse_q2, float x_lo, float x_hi, float y_lo,
                       float y_hi, int v, int out_width)
{
    float lo = -1.0f, hi = (float)out_width + 1.0f;
    const float qa = inverse.s6, qb = inverse.s7 * (float)v + inverse_q2;
    const float xa = inverse.s0, xb = inverse.s1 * (float)v + inverse.s2;
    const float ya = inverse.s3, yb = inverse.s4 * (float)v + inverse.s5;
    /* a u + b > 0 for each (a, b): q > 0, x > x_lo, x < x_hi, y > y_lo, y < y_hi. */
    const float a[5] = {qa, xa - x_lo * qa, x_hi * qa - xa, ya - y_lo * qa, y_hi * qa - ya};
    const float b[5] = {qb, xb - x_lo * qb, x_hi * qb - xb, yb - y_lo * qb, y_hi * qb - yb};
    for (int c = 0; c < 5; ++c) {
        const float t = -b[c] / a[c];
        if (a[c] > 0.0f)
            lo = t > lo ? t : lo;
        else if (a[c] < 0.0f)
            hi = t < hi ? t : hi;
        else if (!(b[c] > 0.0f))
            hi = lo;
    }
    return (float2)(lo, hi);
}
#else
static float2 box_span(float8 inverse, float inverse_q2, float x_lo, float x_hi, float y_lo,
                       float y_hi, int v, int out_width)
{
    float lo = -1.0f, hi = (float)out_width + 1.0f;
    const float bx = inverse.s1 * (float)v + inverse.s2;
    const float by = inverse.s4 * (float)v + inverse.s5;
    const float a[2] = {inverse.s0, inverse.s3};
    const float b[2] = {bx, by};
    const float low[2] = {x_lo, y_lo}, high[2] = {x_hi, y_hi};
    for (int c = 0; c < 2; ++c) {
        if (a[c] != 0.0f) {
            const float t0 = (low[c] - b[c]) / a[c], t1 = (high[c] - b[c]) / a[c];
            const float near = t0 < t1 ? t0 : t1, far = t0 < t1 ? t1 : t0;
            lo = near > lo ? near : lo;
            hi = far < hi ? far : hi;
        } else if (!(b[c] > low[c] && b[c] < high[c])) {
            hi = lo;
        }
    }
    return (float2)(lo, hi);
}
#endif

/* The u interval [first, last) of output row v whose samples may fall inside the zero-padded
 * intermediate image. */
static int2 covered_span(float8 inverse, float inverse_q2, int width, int height, int v,
                         int out_width)
{
    const float2 span = box_span(inverse, inverse_q2, -1.0f, (float)width, -1.0f,
                                 (float)height, v, out_width);
    return pixel_span(span.x, span.y, out_width);
}

#if ROW_LOOP
/* Within `span` (covered_span's), the stretch of output row v whose samples may take a tap
 * from a pixel the compositing kernel wrote: the hull of its row extents' boxes, for the
 * blocks of extent_rows intermediate rows that the row's samples cross. Each block's pixels
 * [lo, hi) give the box x in (lo - 1, hi), y in (first row - 1, last row + 1) of samples
 * with a tap there; outside every box a sample is zero and its pixel the background, so the
 * frame is the same, bit for bit, for less sampling (the CT head's skull covers half of the
 * intermediate image's footprint). */
static int2 composited_span(float8 inverse, float inverse_q2, __global const int2 *extents,
                            int extent_rows, int width, int height, int v, int out_width,
                            int2 span)
{
    if (span.y <= span.x)
        return span;
    /* The rows the samples of the span reach: y is monotone along the row (also in
     * perspective, where q keeps its sign over the span), so its ends bound it. */
    float y_ends[2];
    for (int e = 0; e < 2; ++e) {
        const float u = (float)(e == 0 ? span.x : span.y);
        float y = inverse.s3 * u + inverse.s4 * (float)v + inverse.s5;
#if PERSPECTIVE
        const float q = inverse.s6 * u + inverse.s7 * (float)v + inverse_q2;
        y = q > 0.0f ? y / q : (e == 0 ? -1.0f : (float)height);
#endif
        y_ends[e] = y > -1.0f ? (y < (float)height ? y : (float)height) : -1.0f;
    }
    const float y_min = y_ends[0] < y_ends[1] ? y_ends[0] : y_ends[1];
    const float y_max = y_ends[0] < y_ends[1] ? y_ends[1] : y_ends[0];
    /* tap rows floor(y) and floor(y) + 1, a row more each way against rounding */
    const int blocks = (height + extent_rows - 1) / extent_rows;
    int b_first = (ifloor(y_min) - 1) / extent_rows, b_last = (ifloor(y_max) + 2) / extent_rows;
    b_first = b_first > 0 ? b_first : 0;
    b_last = b_last < blocks - 1 ? b_last : blocks - 1;
    float lo = (float)out_width + 2.0f, hi = -2.0f;
    for (int b = b_first; b <= b_last; ++b) {
        const int2 e = extents[b];
        if (e.y <= e.x)
            continue;
        const float2 s = box_span(inverse, inverse_q2, (float)e.x - 1.0f, (float)e.y,
                                  (float)(b * extent_rows) - 1.0f,
                                  (float)((b + 1) * extent_rows), v, out_width);
        if (s.y > s.x) {
            lo = s.x < lo ? s.x : lo;
            hi = s.y > hi ? s.y : hi;
        }
    }
    if (hi < lo)
        return (int2)(span.x, span.x);
    const int2 tight = pixel_span(lo, hi, out_width);
    const int first = tight.x > span.x ? tight.x : span.x;
    const int last = tight.y < span.y ? tight.y : span.y;
    return (int2)(first, last > first ? last : first);
}
#endif

#if ROW_LOOP
/* row[first .. end) = the background, 16 bytes a store where the pixel size allows (three
 * 4-byte stores for four 8-bit RGB pixels): the compiler kept the plain loop at a store a
 * pixel. */
static void fill_pixels(__global pixel_t *row, int first, int end, float4 background,
                        int out_width)
{
    int u = first;
#if UINT8 && OUT_CHANNELS == 4
    const uint4 four = (uint4)(as_uint(to_pixel(background)));
    for (; u + 4 <= end; u += 4)
        STORE(uint4, four, row + u);
#elif UINT8 && OUT_CHANNELS == 2
    const uchar2 c = to_pixel(background);
    const uchar16 eight = (uchar16)(c, c, c, c, c, c, c, c);
    for (; u + 8 <= end; u += 8)
        STORE(uchar16, eight, row + u);
#elif UINT8 && OUT_CHANNELS == 1
    const uchar16 sixteen = (uchar16)(to_pixel(background));
    for (; u + 16 <= end; u += 16)
        STORE(uchar16, sixteen, row + u);
#elif !UINT8 && OUT_CHANNELS == 1
    const float4 four = (float4)(to_pixel(background));
    for (; u + 4 <= end; u += 4)
        STORE(float4, four, row + u);
#elif UINT8 && OUT_CHANNELS == 3
    /* four pixels as the words rgbr, gbrg, brgb */
    const uchar4 c = to_values(background);
    const uint3 words = (uint3)(as_uint((uchar4)(c.x, c.y, c.z, c.x)),
                                as_uint((uchar4)(c.y, c.z, c.x, c.y)),
                                as_uint((uchar4)(c.z, c.x, c.y, c.z)));
    for (; u + 4 <= end; u += 4) {
        __global uchar *at = (__global uchar *)(row + u);
        STORE(uint, words.x, at);
        STORE(uint, words.y, at + 4);
        STORE(uint, words.z, at + 8);
    }
#endif
    for (; u < end; ++u)
        put_pixel(row, u, out_width, background);
}
#endif

__kernel void warp(
    __global const sample_t *image,   /* intermediate image, (width + 2) * (height + 2) */
    __global const frame_t *frame,    /* width, height, inverse, out_width, out_height */
    const float4 background,          /* premultiplied RGBA */
    __global pixel_t *out,
    __global const int2 *extents)     /* ROW_LOOP, frame->extent_rows > 0: per that many
                                         intermediate rows, the pixels [lo, hi) outside of
                                         which the compositing kernel wrote nothing */
{
    const int width = frame->width, height = frame->height;
    const int out_width = frame->out_width, out_height = frame->out_height;
    __global const float *m = frame->inverse;
    /* (x, y) = (s0 u + s1 v + s2, s3 u + s4 v + s5), perspective divided by
     * q = s6 u + s7 v + inverse_q2 */
#if PERSPECTIVE
    const float8 inverse = (float8)(m[0], m[1], m[2], m[3], m[4], m[5],
                                    frame->inverse_q[0], frame->inverse_q[1]);
    const float inverse_q2 = frame->inverse_q[2];
#else
    const float8 inverse = (float8)(m[0], m[1], m[2], m[3], m[4], m[5], 0.0f, 0.0f);
    const float inverse_q2 = 1.0f;
#endif
#if ROW_LOOP
    const int v = get_global_id(0);
    if (v >= out_height)
        return;
    __global pixel_t *row = out + (size_t)v * out_width;
    int2 span = covered_span(inverse, inverse_q2, width, height, v, out_width);
    if (frame->extent_rows > 0)
        span = composited_span(inverse, inverse_q2, extents, frame->extent_rows, width, height,
                               v, out_width, span);
    fill_pixels(row, 0, span.x, background, out_width);
    for (int u = span.x; u < span.y; u += WARP_LANES)
        warp_pixels(image, width, height, inverse, inverse_q2, background, u, v,
                    span.y - u < WARP_LANES ? span.y - u : WARP_LANES, row, out_width);
    fill_pixels(row, span.y, out_width, background, out_width);
#else
    const int u = get_global_id(0);
    const int v = get_global_id(1);
    if (u >= out_width || v >= out_height)
        return;
    warp_pixels(image, width, height, inverse, inverse_q2, background, u, v, 1,
                out + (size_t)v * out_width, out_width);
#endif
}
