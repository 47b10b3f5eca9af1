/* Shear-warp compositing for parallel projection (Lacroute & Levoy '94).
 *
 * A work-item owns ROWS consecutive intermediate-image scanlines (a band) and composites every
 * slice into them, front to back, so no two work-items ever touch the same pixel. For slice k,
 * intermediate row y is the bilinear blend of voxel rows j1 = y - shift_j (weight 1 - frac_j)
 * and j0 = j1 - 1 (weight frac_j); pixel x blends voxels i = x - shift_i (weight 1 - frac_i)
 * and i - 1 (weight frac_i). All pixels of a slice share those weights.
 *
 * Per slice the band needs ROWS + 1 voxel rows. Each is decoded and shaded once into a dense,
 * zero-padded row of the work-item's scratch (instead of once per intermediate row it feeds,
 * as a per-pixel run walk does), and only the stretches of its stored runs that still feed a
 * non-opaque pixel are decoded (in perspective, the runs). In parallel views two scratch rows
 * take the voxel rows in turn: row t is decoded just before band row t - 1, the last that
 * needs row t - 1, composites, so both stay in the L1 cache. The pixel loop then reads four
 * dense neighbours with no run cursors, over the union of the two rows' decoded runs, and the
 * decoded runs are zeroed again afterwards, so the work per slice follows the stored voxels
 * rather than the scanline length.
 *
 * Specialised at build time with -D rather than copied:
 *   CHANNELS           1 (gray: pixel and voxel are (c, a)) or 3 ((r, g, b, a))
 *   SHADED             0/1: voxel colour = stored colour * D[n] + opacity * S[n]
 *   SKIP_RUNS          0/1: composite only where either voxel row has decoded voxels
 *                      (0: every pixel of the rows' span, the dense reference)
 *   SKIP_OPAQUE        0/1: step over opaque intermediate pixels (by their bits, or skip
 *                      links for long stretches where the walk follows runs: not WALK_BITS),
 *                      and decode no voxel (in perspective, no run) whose pixels are all opaque
 *   CORRECTION_SIZE    intervals of the opacity-correction ratio table
 *   ROWS               intermediate scanlines per work-item
 *   PIXEL_GROUP        4: composite four neighbouring pixels as one vector where none is
 *                      opaque (CPUs); 1: one pixel at a time (GPUs, where work-items are
 *                      the parallelism)
 *   VOXEL_FORMAT       storage of the classified voxels: 0 float32, 1 float16, 2 8-bit unorm,
 *                      3 palette8 (a palette index and an 8-bit unorm opacity; the colour
 *                      from the `palette` argument)
 *   SOURCE             0: decode a run-length encoding of the classified voxels (default;
 *                      SCANLINES_PER_OFFSET says how often it keeps a scanline's offsets);
 *                      1: classify the raw volume on the fly in the stretches a min-max octree
 *                      left (kernels/source_volume.h, which says its own -D options)
 *   PERSPECTIVE        0 (default): parallel; 1: each slice also scaled, resampled with a
 *                      tent that follows its scale and composited with each ray's own
 *                      opacity correction (kernels/resample_perspective.h), pixel by pixel
 *   BAND_QUEUE         0: work-item g composites band g; 1 (CPUs): each work-item takes the
 *                      next band from a counter in band_queue, so a thread that drew cheap
 *                      bands takes more of them (launch exactly one work-item a band)
 *   EXTENT_ROWS        intermediate rows per entry of `extents`, which gets
 *                      for each EXTENT_ROWS rows the pixels [lo, hi) outside of which they
 *                      stayed zero (ROWS a multiple of it), so the warp samples only there
 *   PREFETCH_RECORDS   0 (default): no prefetching; N (CPUs; a compiler of clang's only): as
 *                      the decoding walks a scanline's runs, it asks the cache for the voxel
 *                      records and normal codes N records past each run's first
 *   WALK_BITS          1 (the default where it applies: four-pixel groups, both skips,
 *                      parallel, SOURCE 0): walk a band row 32 pixels a mask, by bits of
 *                      its voxel rows' decoded voxels and of its opaque pixels
 *                      (composite_row_bits), with no skip links; 0: over the union of the
 *                      rows' decoded runs, following the links (the other configurations'
 *                      walk). The same image.
 *   SLICES_IN_FLOAT    0 (default): a slice's place from the frame's translation in double
 *                      where the device has doubles; 1: in float, as on devices without
 *                      (slice_position)
 *   BUILD_TABLES       0 (default): the frame's shade and correction tables come built
 *                      (kernels/frame_tables.cl, a kernel of their own); 1 (BAND_QUEUE): the
 *                      launch's work-items build the ones the frame record asks for
 *                      (frame->tables) before taking a band (build_tables; SHADE_ITEMS,
 *                      CORRECTION_ITEMS, CODES, PLANE and the shading options of
 *                      kernels/frame_tables.h say their size and kind)
 *   SKIP_HIDDEN_SLICES 1 (the default where it applies: both skips, parallel, SOURCE 0): a band
 *                      passes over a slice whose stored voxels (row_extents) feed only
 *                      opaque pixels of its rows, before any seek or decode; 0: it decodes
 *                      the slice's rows and finds nothing to decode. The same image.
 *   ZERO_FRAC_I/_J     0 (default); 1 (parallel): every slice's fraction along i (j) is
 *                      exactly zero -- views along a volume axis, turntables at elevation 0
 *                      -- so a pixel takes one voxel (row) along it, weight 1: the other
 *                      tap, of weight zero, is neither decoded nor composited
 * With both skips off the kernel visits every pixel of every slice's rows and gives the same
 * image.
 *
 * Inner loops use plain arithmetic and ?: (no fma/mix/clamp): PoCL may turn builtins into
 * calls that block vectorisation.
 */

/* Exactly the operations written: the vector and scalar pixel paths must round alike. */
#pragma OPENCL FP_CONTRACT OFF

#ifndef SOURCE
#define SOURCE 0
#endif
#ifndef BAND_QUEUE
#define BAND_QUEUE 0
#endif
#ifndef ZERO_FRAC_I
#define ZERO_FRAC_I 0
#endif
#ifndef ZERO_FRAC_J
#define ZERO_FRAC_J 0
#endif
#ifndef BUILD_TABLES
#define BUILD_TABLES 0
#endif
#if BUILD_TABLES && !BAND_QUEUE
#error "BUILD_TABLES shares out the tables' work through the band queue's counters"
#endif
#ifndef PREFETCH_RECORDS
#define PREFETCH_RECORDS 0
#endif
#ifndef PERSPECTIVE
#define PERSPECTIVE 0
#endif
#ifndef SLICES_IN_FLOAT
#define SLICES_IN_FLOAT 0
#endif
/* slice_position in double: where the device has doubles, unless asked for float */
#if defined(cl_khr_fp64) && !SLICES_IN_FLOAT
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define SLICES_IN_DOUBLE 1
#else
#define SLICES_IN_DOUBLE 0
#endif
/* WALK_BITS (see the list above): on by default wherever it applies */
#ifndef WALK_BITS
#define WALK_BITS (PIXEL_GROUP == 4 && SKIP_RUNS && SKIP_OPAQUE && !PERSPECTIVE && SOURCE == 0)
#endif
#if WALK_BITS && (PIXEL_GROUP != 4 || !SKIP_RUNS || !SKIP_OPAQUE || PERSPECTIVE || SOURCE != 0)
#error "WALK_BITS walks four-pixel groups of a run-length encoding in parallel views, both skips on"
#endif
#ifndef SKIP_HIDDEN_SLICES
#define SKIP_HIDDEN_SLICES (SKIP_RUNS && SKIP_OPAQUE && !PERSPECTIVE && SOURCE == 0)
#endif
#if SKIP_HIDDEN_SLICES && (!SKIP_RUNS || !SKIP_OPAQUE || PERSPECTIVE || SOURCE != 0)
#error "SKIP_HIDDEN_SLICES passes over hidden slices of a run-length encoding, parallel views"
#endif
/* Voxel i feeds pixels i .. i + REACH_I (voxel-index terms); voxel row j_low + t feeds band
 * row t - 1, and band row t too where FEEDS_J0. */
#define REACH_I (!ZERO_FRAC_I)
#define FEEDS_J0 (!ZERO_FRAC_J)

/* Pixel i's bilinear blend of its four taps, each read by LOAD_AT(pointer): d[i] is voxel
 * i - 1 (weight w.x in row j0's d0, w.z in row j1's d1), d[i + 1] voxel i (w.y, w.w). A tap
 * whose weight is exactly zero is left out, which is the same sum (0 * s is +0 and +0 + s is
 * s): ZERO_FRAC_I drops the left taps, ZERO_FRAC_J row j0's, which it does not decode for
 * this band row (before, its two taps were loaded and multiplied by zero). */
#if ZERO_FRAC_I && ZERO_FRAC_J
#define BLEND(LOAD_AT, d0, d1, i, w) ((w).w * LOAD_AT((d1) + (i) + 1))
#elif ZERO_FRAC_J
#define BLEND(LOAD_AT, d0, d1, i, w) \
    ((w).z * LOAD_AT((d1) + (i)) + (w).w * LOAD_AT((d1) + (i) + 1))
#elif ZERO_FRAC_I
#define BLEND(LOAD_AT, d0, d1, i, w) \
    ((w).y * LOAD_AT((d0) + (i) + 1) + (w).w * LOAD_AT((d1) + (i) + 1))
#else
#define BLEND(LOAD_AT, d0, d1, i, w) \
    ((w).x * LOAD_AT((d0) + (i)) + (w).y * LOAD_AT((d0) + (i) + 1) \
     + (w).z * LOAD_AT((d1) + (i)) + (w).w * LOAD_AT((d1) + (i) + 1))
#endif
#define DEREF(p) (*(p))

#include "sample.h"
#include "plain_builtins.h"

#if CHANNELS == 1
#define VLOAD_HALF vload_half2
typedef uchar2 unorm8_t;
#define CONVERT_UNORM8 convert_float2
#else
#define VLOAD_HALF vload_half4
typedef uchar4 unorm8_t;
#define CONVERT_UNORM8 convert_float4
#endif

#include "shade_voxel.h"
#include "frame.h"

/* The stored voxel record, as the host packed it. */
#if VOXEL_FORMAT == 0
typedef sample_t voxel_t;
#define DECODE_VOXEL(voxels, index) ((voxels)[index])
#elif VOXEL_FORMAT == 1
typedef half voxel_t;
#define DECODE_VOXEL(voxels, index) VLOAD_HALF((index), (voxels))
#elif VOXEL_FORMAT == 2
typedef unorm8_t voxel_t;
#define DECODE_VOXEL(voxels, index) (CONVERT_UNORM8((voxels)[index]) * (1.0f / 255.0f))
#else
/* palette8: (index, opacity q / 255). A palette entry is its colour then 1, so the entry
 * times the opacity is the premultiplied voxel, its opacity exactly (shearwarp_cl/classify.py's
 * palette_voxel_values, operation for operation). */
typedef uchar2 voxel_t;
#define DECODE_VOXEL(voxels, index) \
    (palette[(voxels)[index].x] * ((float)(voxels)[index].y * (1.0f / 255.0f)))
#endif

/* Four neighbouring pixels (or voxels) at once, as one vector of their samples: SIMD across
 * pixels on CPUs. The arithmetic is the scalar path's, operation for operation (FP_CONTRACT is
 * off), so an image does not depend on which pixels went through which path. */
#if PIXEL_GROUP == 4
#if CHANNELS == 1
typedef float8 group_t;
#define VLOAD_GROUP(p) LOAD(float8, (p))
#define VSTORE_GROUP(v, p) STORE(float8, (v), (p))
#define GROUP_ALPHA(v) ((v).s1357)
#define SPREAD(g) ((float8)((g).xx, (g).yy, (g).zz, (g).ww))
#else
typedef float16 group_t;
#define VLOAD_GROUP(p) LOAD(float16, (p))
#define VSTORE_GROUP(v, p) STORE(float16, (v), (p))
#define GROUP_ALPHA(v) ((v).s37bf)
#define SPREAD(g) ((float16)((g).xxxx, (g).yyyy, (g).zzzz, (g).wwww))
#endif


/* Four voxel records as one group_t: gray (c, a, c, a, ...), colour (r, g, b, a, r, ...). */
#if CHANNELS == 1
#if VOXEL_FORMAT == 0
#define DECODE_GROUP(voxels, index) LOAD(float8, (voxels) + (index))
#elif VOXEL_FORMAT == 1
#define DECODE_GROUP(voxels, index) vload_half8(0, (voxels) + 2 * (index))
#elif VOXEL_FORMAT == 2
#define DECODE_GROUP(voxels, index) \
    (convert_float8(LOAD(uchar8, (voxels) + (index))) * (1.0f / 255.0f))
#endif
#else
#if VOXEL_FORMAT == 0
#define DECODE_GROUP(voxels, index) LOAD(float16, (voxels) + (index))
#elif VOXEL_FORMAT == 1
#define DECODE_GROUP(voxels, index) vload_half16(0, (voxels) + 4 * (index))
#elif VOXEL_FORMAT == 2
#define DECODE_GROUP(voxels, index) \
    (convert_float16(LOAD(uchar16, (voxels) + (index))) * (1.0f / 255.0f))
#endif
#endif
#if VOXEL_FORMAT == 3
/* Four palette8 records: four entries times their opacities, as DECODE_VOXEL lane by lane. */
static group_t palette_group(__global const sample_t *palette, uchar8 records)
{
    const float4 alpha = convert_float4(records.odd) * (1.0f / 255.0f);
    return (group_t)(palette[records.s0], palette[records.s2], palette[records.s4],
                     palette[records.s6]) * SPREAD(alpha);
}
#define DECODE_GROUP(voxels, index) palette_group(palette, LOAD(uchar8, (voxels) + (index)))
#endif
#endif

/* The first pixel at or after x of one intermediate row that is not opaque, pointing every
 * link on the way at it (path compression): a run of opaque pixels costs one step next time. */
static int next_open(__global int *links, int x)
{
    int next = x;
    while (links[next] != 0)
        next = links[next];
    for (int p = x; p != next;) {
        const int q = links[p];
        links[p] = next;
        p = q;
    }
    return next;
}

/* The opaque pixels of a row as bits too: the rows' bit rows follow all
 * their links in the skip buffer, OPAQUE_WORDS(width) words a row (shearwarp_cl/composite.py's
 * opaque_words), bit x of a row for pixel x. Whether a run's pixels are all opaque is then a
 * mask test on two words, and the next open pixel within 32 a count of bits. Following the
 * links took a loop whose trip count varied run by run: on the MRI head those loops' exits
 * were 38 % of the kernel's mispredicted branches (callgrind). With the bits: MRI head
 * mispredictions -36 %, instructions the same, compositing -8 %; 256^3 phantom -3 to -4 %;
 * CT head mispredictions -22 %, instructions +4 %, compositing +2 to +3 % (interleaved A/B,
 * 512^2, this 2-vCPU machine, one and two PoCL threads). */
#define OPAQUE_WORDS(width) (((width) + 1) / 32 + 2)

/* The bits from bit x on, 33 of them at least (a spare word ends every row). */
static ulong bits_window(__global const uint *bits, int x)
{
    const int word = x >> 5;
    const ulong two = (ulong)bits[word] | ((ulong)bits[word + 1] << 32);
    return two >> (x & 31);
}

/* The 32 bits from bit x on. */
static uint bits_from(__global const uint *bits, int x)
{
    return (uint)bits_window(bits, x);
}

/* Bit l: whether pixels x + l .. x + l + REACH_I are all opaque. */
static uint pairs_opaque_from(__global const uint *bits, int x)
{
    const ulong window = bits_window(bits, x);
    return (uint)window & (uint)(window >> REACH_I);
}

/* Whether pixels [x, end) (end > x) are all opaque. */
static int bits_all_set(__global const uint *bits, int x, int end)
{
    for (; end - x > 32; x += 32)
        if (bits_from(bits, x) != 0xffffffffu)
            return 0;
    const uint need = 0xffffffffu >> (32 - (end - x));
    return (bits_from(bits, x) & need) == need;
}

/* Set bits x + l of a row for each bit l of `lanes`. */
static void set_bits(__global uint *bits, int x, uint lanes)
{
    const int word = x >> 5, shift = x & 31;
    const ulong two = (ulong)lanes << shift;
    bits[word] |= (uint)two;
    bits[word + 1] |= (uint)(two >> 32);
}

/* The link and the bit of pixel x, which was open, after compositing: set where it has turned
 * opaque. */
static void mark_opaque(__global int *links, __global uint *bits, int x, int opaque)
{
#if !WALK_BITS  /* the bit walk reads no links */
    links[x] = opaque ? x + 1 : 0;
#endif
    set_bits(bits, x, (uint)opaque);
}

/* The same for the four open pixels x .. x + 3 (lanes of `opaque` all ones where opaque).
 * Storing the links unconditionally costs less than four branches that mispredict wherever a
 * surface turns opaque. */
static void mark_opaque4(__global int *links, __global uint *bits, int x, int4 opaque)
{
#if !WALK_BITS
    STORE(int4, opaque & (int4)(x + 1, x + 2, x + 3, x + 4), links + x);
#endif
    set_bits(bits, x, SIGN_BITS4(opaque));
}

/* Whether pixels [x, end) are all opaque in both band rows of the opaque bits `above` and
 * `below` (a row outside the band counts as opaque). */
static int rows_opaque_around(__global const uint *above, int has_above,
                              __global const uint *below, int has_below, int x, int end)
{
    return (!has_above || bits_all_set(above, x, end))
           && (!has_below || bits_all_set(below, x, end));
}

/* The next open pixel after x of a row whose pixel x is opaque: within 32 by the lowest bit
 * not set (no loop to mispredict), else by the links. (An open pixel is told by its link,
 * one load: testing its bit first cost the CT head's perspective compositing 12 %.) Bit x
 * is left out, so the answer is past x even were the bit and the link ever to disagree. */
static int next_open_from(__global int *links, __global const uint *bits, int x)
{
    const uint open = ~bits_from(bits, x) & ~1u;
    return open != 0 ? x + LOWEST_BIT(open) : next_open(links, x);
}

/* The voxels a row decoded, as bits for the bit walk: bit i + 1 for voxel i, as its dense
 * sample (bit 0, voxel -1, stays clear), OCCUPIED_WORDS(ni) words a scratch row (the windows
 * read one word past bit ni + 1; a multiple of eight, so that a row's words clear eight at a
 * time, and even, so that the int2 spans after them stay aligned). */
#define OCCUPIED_WORDS(ni) (((ni) / 32 + 4 + 7) & ~7)

/* Set the bits of decoded voxels [a, b) (a < b). */
static void set_occupied(__global uint *occupied, int a, int b)
{
    int bit = a + 1;
    for (; b + 1 - bit > 32; bit += 32)  /* long stretches; most are a few voxels */
        set_bits(occupied, bit, 0xffffffffu);
    set_bits(occupied, bit, 0xffffffffu >> (32 - (b + 1 - bit)));
}

#if PERSPECTIVE
#include "resample_perspective.h"
/* The band rows [row_lo, row_hi] a voxel row feeds, through the slice's scale and tent, and
 * the opaque bits of all rows (bit_words a row). */
#define FEED_PARAMS __global const uint *opaque_bits, int y_first, int bit_words, int row_lo, \
                    int row_hi, float scale, float t_i, float reach, int width
#define RUN_HIDDEN(i, end) rows_opaque(opaque_bits, y_first, bit_words, row_lo, row_hi, (i), \
                                       (end), scale, t_i, reach, width)
#else
/* The opaque bits of the band rows above and below a voxel row, one pixel right of its
 * voxels (a row outside the band, or one the row does not feed, counts as opaque);
 * decode_row tests them voxel by voxel (hidden_voxels). */
#define FEED_PARAMS __global const uint *above, int has_above, __global const uint *below, \
                    int has_below, int shift_i
#define FEED_ARGS above, has_above, below, has_below, shift_i
#endif

#if SOURCE == 1
#if PERSPECTIVE
#error "the on-the-fly source composites parallel views only (the host refuses the pair)"
#endif
#include "source_volume.h"
#endif

#if SOURCE == 0
/* The encoding (shearwarp_cl/rle.py): byte run lengths, transparent first, alternating, each
 * scanline's adding up to ni and ending with a transparent one (a run over 255 is split by an
 * empty run of the other kind); the offsets of a scanline's first run and first stored voxel
 * are kept for every SCANLINES_PER_OFFSET-th scanline. A cursor is (next run, next voxel). */

/* The cursor of scanline `line`: from the offsets kept for the last scanline at or before it,
 * walked forward over the runs of the scanlines between (at most SCANLINES_PER_OFFSET - 1). */
static int2 seek_scanline(__global const uchar *run_lengths, __global const int2 *scan_offsets,
                          int line, int ni)
{
    int2 cursor = scan_offsets[line / SCANLINES_PER_OFFSET];
    for (int n = line % SCANLINES_PER_OFFSET; n > 0; --n) {
        int run = cursor.x, voxel = cursor.y;
        int i = run_lengths[run++];
        while (i < ni) {
            const int stored = run_lengths[run++];
            voxel += stored;
            i += stored + run_lengths[run++];
        }
        cursor = (int2)(run, voxel);
    }
    return cursor;
}

/* Decode and shade stored voxels [first, end) of a scanline (voxel v's record at
 * record + (v - first)) into its dense row (voxel v at dense[v + 1]). */
static void decode_stretch(__global const voxel_t *voxels, __global const sample_t *palette,
                           __global const ushort *normals,
                           __global const float2 *shade, __global sample_t *dense, int record,
                           int first, int end)
{
    int v = first;
#if PIXEL_GROUP == 4
    /* Whole groups of four, the last one masked: no scalar tail loop, whose trip count
     * mispredicts once a stretch. Its lanes past the stretch read the next records (the host
     * pads the arrays) and write zeros, where only voxels no open pixel needs, a later
     * stretch of this row (decoded after) or the scratch row's padding can be. */
    for (; v < end; v += 4) {
        const int index = record + (v - first);
        group_t s = DECODE_GROUP(voxels, index);
#if SHADED
        /* lanes past the stretch look up the next records' codes (or the zero padding):
         * entries of the table, whose products the keep mask drops */
        const int4 n = convert_int4(LOAD(ushort4, normals + index));
        const float8 ds = (float8)(shade[n.x], shade[n.y], shade[n.z], shade[n.w]);
#if CHANNELS == 1
        /* colour * D + opacity * S: the products, each one's odd lane added to its even one
         * in place, then the opacities back in the odd lanes (a pair of shuffles within
         * halves; s.even = ... had clang take the halves apart and put them together) */
        const float8 p = s * ds;
        const float8 c = p + p.s11335577;
        s = (float8)(c.s0, s.s1, c.s2, s.s3, c.s4, s.s5, c.s6, s.s7);
#else
        /* shade_voxel's colour * D + opacity * S per voxel; opacity * 1 + opacity * 0
         * is the opacity again, exactly */
        const float16 d = (float16)(ds.s000, 1.0f, ds.s222, 1.0f, ds.s444, 1.0f,
                                    ds.s666, 1.0f);
        const float16 sp = (float16)(ds.s111, 0.0f, ds.s333, 0.0f, ds.s555, 0.0f,
                                     ds.s777, 0.0f);
        s = s * d + s.s33337777bbbbffff * sp;
#endif
#endif
#if CHANNELS == 1
        const int8 keep = (int8)(0, 0, 1, 1, 2, 2, 3, 3) < (int8)(end - v);
#else
        const int4 inside = (int4)(0, 1, 2, 3) < (int4)(end - v);
        const int16 keep = (int16)(inside.xxxx, inside.yyyy, inside.zzzz, inside.wwww);
#endif
        VSTORE_GROUP(keep ? s : (group_t)(0.0f), dense + v + 1);
    }
#endif
    for (; v < end; ++v) {
        sample_t s = DECODE_VOXEL(voxels, record + (v - first));
#if SHADED
        s = shade_voxel(s, shade[normals[record + (v - first)]]);
#endif
        dense[v + 1] = s;
    }
}

#if SKIP_OPAQUE && !PERSPECTIVE
/* Voxel i feeds pixels i .. i + REACH_I (voxel-index terms) of the band rows above and
 * below it. Bit l of the answer: whether voxel i + l feeds only opaque pixels. */
static uint hidden_voxels(FEED_PARAMS, int i)
{
    const int x = i + shift_i;
    return (has_above ? pairs_opaque_from(above, x) : 0xffffffffu)
           & (has_below ? pairs_opaque_from(below, x) : 0xffffffffu);
}

/* The first voxel in [i, end) that feeds an open pixel (end, or past it, when none does). */
static int first_needed(FEED_PARAMS, int i, int end)
{
    for (; i < end; i += 32) {
        const uint needed = ~hidden_voxels(FEED_ARGS, i);
        if (needed != 0)
            return i + LOWEST_BIT(needed);
    }
    return end;
}

/* The end of the stretch of voxels from i (which feeds an open pixel) that all do, within
 * [i, end). */
static int needed_end(FEED_PARAMS, int i, int end)
{
    for (;; i += 32) {
        const uint hidden = hidden_voxels(FEED_ARGS, i);
        if (hidden != 0) {
            const int stop = i + LOWEST_BIT(hidden);
            return stop < end ? stop : end;
        }
        if (i + 32 >= end)
            return end;
    }
}
#endif

/* Decode stored voxels [a, b) of a scanline (voxel a's record at `record`) into its dense
 * row and record them: span `count` of the row, and for the bit walk its decoded-voxel bits.
 * Returns the row's span count. Inlined by force: called from three places, clang kept it out
 * of line, and the call cost the CT head's compositing 5 % more instructions. */
static __attribute__((always_inline)) int decode_span(
    __global const voxel_t *voxels, __global const sample_t *palette,
    __global const ushort *normals, __global const float2 *shade, __global sample_t *dense,
    __global int2 *spans, int count, __global uint *occupied, int record, int a, int b)
{
    decode_stretch(voxels, palette, normals, shade, dense, record, a, b);
    spans[count] = (int2)(a, b);
#if WALK_BITS
    set_occupied(occupied, a, b);
#endif
    return count + 1;
}

/* Decode and shade the stored runs of the scanline at `cursor` into its dense row (voxel i at
 * dense[i + 1]), leaving the cursor at the next scanline; record the stretches decoded in
 * `spans` and return their count. Parallel views decode only the stretches of a run that
 * feed an open pixel in the band rows the run feeds (FEED_PARAMS); perspective views skip a
 * run when all the pixels it feeds are opaque. (Deciding run by run, the MRI head's decode
 * handled three voxels for each pixel composited: most runs at a surface's silhouette feed
 * both opaque and open pixels.) */
static __attribute__((always_inline)) int decode_row(
                      __global const uchar *run_lengths, int2 *cursor, int ni,
                      __global const voxel_t *voxels, __global const sample_t *palette,
                      __global const ushort *normals, __global const float2 *shade,
                      __global sample_t *dense, __global int2 *spans,
                      __global uint *occupied, FEED_PARAMS)
{
    int count = 0;
    int run = cursor->x, voxel = cursor->y;
    int i = run_lengths[run++];  /* the leading transparent run */
    while (i < ni) {
        const int end = i + run_lengths[run++];
#if PREFETCH_RECORDS > 0 && defined(__clang__)
        /* Ahead of the records this walk will read: it reads them sparsely (only the
         * stretches that feed open pixels), too sparsely for the hardware's prefetchers to
         * follow, and their loads missed the caches -- on the MRI head, whose encoding is
         * 13 MB, two thirds of the decoding's time. (A prefetch never faults, past the
         * arrays' ends included.) */
        __builtin_prefetch(voxels + voxel + PREFETCH_RECORDS);
        __builtin_prefetch(normals + voxel + PREFETCH_RECORDS);
#endif
#if SKIP_OPAQUE && !PERSPECTIVE
        if (end - i <= 32) {
            /* A run within one window (most are: 53 % of the CT head's stored runs are 1-4
             * voxels): all its needed stretches from one mask, where first_needed and
             * needed_end took a window each. (Only within one: a stretch cut at a window's
             * end would be two touching spans, and a row's room for spans, ni / 2 + 1,
             * counts on a gap between any two. An empty run needs no mask, which OpenCL's
             * shift count of 32, taken as 0, would fill.) */
            uint needed = end > i ? ~hidden_voxels(FEED_ARGS, i) & (0xffffffffu >> (32 - (end - i)))
                                  : 0u;
            while (needed != 0) {
                const int first = LOWEST_BIT(needed);
                const uint gaps = ~(needed >> first);  /* zero only when all 32 are needed */
                const int length = gaps != 0 ? LOWEST_BIT(gaps) : 32;
                count = decode_span(voxels, palette, normals, shade, dense, spans, count,
                                    occupied, voxel + first, i + first, i + first + length);
                needed = first + length < 32 ? needed & (0xffffffffu << (first + length)) : 0u;
            }
        } else {
            for (int a = first_needed(FEED_ARGS, i, end); a < end;) {
                const int b = needed_end(FEED_ARGS, a, end);
                count = decode_span(voxels, palette, normals, shade, dense, spans, count,
                                    occupied, voxel + (a - i), a, b);
                a = first_needed(FEED_ARGS, b, end);
            }
        }
#else
#if SKIP_OPAQUE
        if (end > i && !RUN_HIDDEN(i, end))
#else
        if (end > i)
#endif
            count = decode_span(voxels, palette, normals, shade, dense, spans, count, occupied,
                                voxel, i, end);
#endif
        voxel += end - i;
        i = end + run_lengths[run++];
    }
    *cursor = (int2)(run, voxel);
    return count;
}
#endif

/* alpha'/alpha for opacity a, through the table. Interpolated: the nearest entry of even
 * 4096 errs in one direction slice after slice where the data is uniform (5e-3 on the CT
 * head), linear interpolation by 3e-6. The table repeats its last entry once, so a = 1 (entry
 * CORRECTION_SIZE) needs no clamp. */
static float correction_ratio(__global const float *correction, float a)
{
    const float t = a * (float)CORRECTION_SIZE;
    const int entry = (int)t;
    return correction[entry] + (t - (float)entry) * (correction[entry + 1] - correction[entry]);
}

#if PIXEL_GROUP == 4
/* The same for four opacities, operation for operation: entries and fractions as vectors
 * (measured: four scalar calls cost twice the instructions, shuffling lanes in and out). */
static float4 correction_ratio4(__global const float *correction, float4 a)
{
    const float4 t = a * (float)CORRECTION_SIZE;
    const int4 entry = convert_int4(t);
    /* each lane's two neighbouring entries in one load, two lanes' pairs a vector (lanes
     * gathered across four pairs took three more shuffles, two of them across halves) */
    const uint4 e = as_uint4(entry);  /* unsigned: an index without a sign extension */
    const float4 p01 = (float4)(LOAD(float2, correction + e.x), LOAD(float2, correction + e.y));
    const float4 p23 = (float4)(LOAD(float2, correction + e.z), LOAD(float2, correction + e.w));
    const float4 lo = (float4)(p01.s02, p23.s02), hi = (float4)(p01.s13, p23.s13);
    return lo + (t - convert_float4(entry)) * (hi - lo);
}
#endif

#if PIXEL_GROUP == 4
static void composite_group(int i, __global const sample_t *d0, __global const sample_t *d1,
                            float4 w, __global sample_t *pixels, __global int *links,
                            __global uint *bits, int x,
                            __global const float *correction, float max_ray_opacity)
{
    const group_t v = BLEND(VLOAD_GROUP, d0, d1, i, w);
    const float4 a = GROUP_ALPHA(v);
    group_t acc = VLOAD_GROUP(pixels);
    const float4 acc_a = GROUP_ALPHA(acc);
    const float4 ratio = correction_ratio4(correction, a);
    const float4 gain = a > 0.0f && acc_a < max_ray_opacity ? (1.0f - acc_a) * ratio : 0.0f;
    acc += SPREAD(gain) * v;
    VSTORE_GROUP(acc, pixels);
#if SKIP_OPAQUE
    mark_opaque4(links, bits, x, GROUP_ALPHA(acc) >= max_ray_opacity);
#endif
}
#endif

/* The next union of overlapping decoded runs of two voxel rows (s0[0..n0), s1[0..n1), each
 * sorted), advancing the cursors p0 and p1 past it; call while either has runs left. */
static int2 next_union(__global const int2 *s0, int n0, int *p0,
                       __global const int2 *s1, int n1, int *p1)
{
    int2 u;
    if (*p1 >= n1 || (*p0 < n0 && s0[*p0].x <= s1[*p1].x))
        u = s0[(*p0)++];
    else
        u = s1[(*p1)++];
    for (;;) {
        if (*p0 < n0 && s0[*p0].x <= u.y)
            u.y = s0[*p0].y > u.y ? s0[*p0].y : u.y, ++*p0;
        else if (*p1 < n1 && s1[*p1].x <= u.y)
            u.y = s1[*p1].y > u.y ? s1[*p1].y : u.y, ++*p1;
        else
            return u;
    }
}

/* Zero the dense samples of voxels [first, end), four at a time where it can. */
static void clear_span(__global sample_t *dense, int first, int end)
{
    int v = first;
#if PIXEL_GROUP == 4
    /* Rounded up to whole groups (the scratch row has the room): extra zeros are harmless. */
    for (; v < end; v += 4)
        VSTORE_GROUP((group_t)(0.0f), dense + v + 1);
#endif
    for (; v < end; ++v)
        dense[v + 1] = ZERO_SAMPLE;
}

/* Composite pixel i (voxel-index terms) of one intermediate row, at `pixel` (its x). d[i] is
 * voxel i - 1 (left), d[i + 1] voxel i (right). As in the group path, no branch on the data: a
 * pixel that gains nothing gets a gain of exactly zero. */
static void composite_pixel(int i, __global const sample_t *d0, __global const sample_t *d1,
                            float4 w, __global sample_t *pixel, __global int *links,
                            __global uint *bits, int x, __global const float *correction,
                            float max_ray_opacity)
{
    const sample_t v = BLEND(DEREF, d0, d1, i, w);
    const float a = ALPHA(v);
    sample_t acc = *pixel;
    const float acc_a = ALPHA(acc);
    const float gain = a > 0.0f && acc_a < max_ray_opacity
                     ? (1.0f - acc_a) * correction_ratio(correction, a) : 0.0f;
    acc += gain * v;
    *pixel = acc;
#if SKIP_OPAQUE
    mark_opaque(links, bits, x, ALPHA(acc) >= max_ray_opacity);
#endif
}

/* Composite pixels whose right voxel i lies in [first, last] into one intermediate row;
 * returns one past the last pixel index (voxel-index terms) it reached. */
static int composite_span(int first, int last, int ni, __global const sample_t *d0,
                          __global const sample_t *d1, float4 w,
                          __global sample_t *row, __global int *links, __global uint *bits,
                          int shift_i,
                          __global const float *correction, float max_ray_opacity)
{
    int i = first;
    while (i <= last) {
        const int x = i + shift_i;
#if SKIP_OPAQUE
        if (links[x] != 0) {
            i = next_open_from(links, bits, x) - shift_i;
            continue;
        }
#endif
#if PIXEL_GROUP == 4
        /* A group may run past `last` (up to the row's end, ni): every dense sample is exact
         * -- zero where nothing is stored, decoded wherever a non-opaque pixel needs it -- so
         * compositing a few more open pixels changes nothing but saves the scalar tail. Its
         * pixels after the first may be opaque: they gain exactly nothing (a gain of zero at
         * or past max_ray_opacity, whatever their samples), and testing their links first
         * mispredicted wherever a surface turned opaque (one thread, 512^2, compositing:
         * CT head the same, MRI head -4 %, 256^3 phantom -3 %; images identical). */
        if (i + 3 <= ni) {
            composite_group(i, d0, d1, w, row + x, links, bits, x, correction,
                            max_ray_opacity);
            i += 4;
            continue;
        }
#endif
        composite_pixel(i, d0, d1, w, row + x, links, bits, x, correction, max_ray_opacity);
        ++i;
    }
    return i;
}

#if WALK_BITS
/* Bit l: whether pixel base + l (voxel-index terms) of a band row needs compositing -- one of
 * its taps decoded (in the rows' `occupied` bits: row j0's only where FEEDS_J0) and the pixel
 * open -- for pixels below `end`. A row that decoded nothing has no bits set (each row's are
 * cleared after its use), so its bits need no test of its span count. */
static uint pixels_to_composite(__global const uint *occupied0, __global const uint *occupied1,
                                __global const uint *bits, int base, int shift_i, int end)
{
    const ulong taps = (FEEDS_J0 ? bits_window(occupied0, base) : 0ul)
                     | bits_window(occupied1, base);
    /* pixel i reads the samples of bits i (its left voxel) and i + 1 (its right) */
    const uint needed = REACH_I ? (uint)(taps | (taps >> 1)) : (uint)(taps >> 1);
    const uint todo = needed & ~bits_from(bits, base + shift_i);
    return end - base < 32 ? todo & (0xffffffffu >> (32 - (end - base))) : todo;
}

/* Composite the pixels [first, end) of one band row that need it: a group of four from each
 * lowest bit of pixels_to_composite, 32 pixels a mask, so that a stretch of opaque or empty
 * pixels costs one test a word and no branch waits on a run's or a link's length (the union
 * of the two rows' runs and the span loop's link tests and exits were a third of the CT head's
 * mispredicted branches). A group's other pixels gain nothing where they need nothing (zero
 * samples) or are opaque (a gain of zero). Returns one past the last pixel composited (first
 * when none was). */
static int composite_row_bits(int first, int end, int ni, __global const sample_t *d0,
                              __global const sample_t *d1, float4 w,
                              __global const uint *occupied0, __global const uint *occupied1,
                              __global sample_t *row, __global int *links, __global uint *bits,
                              int shift_i, __global const float *correction,
                              float max_ray_opacity)
{
    int base = first, reached = first;
    uint todo = pixels_to_composite(occupied0, occupied1, bits, base, shift_i, end);
    for (;;) {
        if (todo == 0) {
            base += 32;
            if (base >= end)
                return reached;
            todo = pixels_to_composite(occupied0, occupied1, bits, base, shift_i, end);
            continue;
        }
        const int l = LOWEST_BIT(todo);
        const int i = base + l, x = i + shift_i;
        if (i + 3 <= ni) {
            composite_group(i, d0, d1, w, row + x, links, bits, x, correction, max_ray_opacity);
            reached = i + 4;
            if (l <= 28) {
                todo &= ~(0xfu << l);
            } else {  /* the group ran into the next mask's pixels */
                base = i + 4;
                if (base >= end)
                    return reached;
                todo = pixels_to_composite(occupied0, occupied1, bits, base, shift_i, end);
            }
        } else {  /* the row's last three pixels, one at a time */
            composite_pixel(i, d0, d1, w, row + x, links, bits, x, correction,
                            max_ray_opacity);
            reached = i + 1;
            todo &= todo - 1;
        }
    }
}
#endif

/* The voxel rows [first, end) of slice k that can hold anything: its occupied rows, or every
 * row for the dense reference (SKIP_RUNS 0), which visits every pixel. */
static int2 slice_rows(__global const int2 *occupied_rows, int k, int nj)
{
#if SKIP_RUNS
    return occupied_rows[k];
#else
    return (int2)(0, nj);
#endif
}

#if PERSPECTIVE
#include "composite_perspective.h"
#endif

/* A work-item done with its band: the last of the launch to finish empties the queue (and
 * the tables' counters) for the next frame (every other work-item has taken its band by then,
 * and the next launch starts after this one ends). */
static void leave_band_queue(volatile __global uint *band_queue)
{
#if BAND_QUEUE
    if (atomic_inc(band_queue + 1) == (uint)get_global_size(0) - 1u) {
        atomic_xchg(band_queue, 0u);
        atomic_xchg(band_queue + 1, 0u);
#if BUILD_TABLES
        atomic_xchg(band_queue + 2, 0u);
        atomic_xchg(band_queue + 3, 0u);
#endif
    }
#endif
}

#if BUILD_TABLES
#include "frame_tables.h"
/* Table work-items (TABLE_LANES entries each) a share: small enough that the wait for the
 * last share is short, large enough that the counters are touched rarely. */
#define TABLE_SHARE 128
#define SHADE_SHARES ((SHADE_ITEMS + TABLE_SHARE - 1) / TABLE_SHARE)
#define CORRECTION_SHARES ((CORRECTION_ITEMS + TABLE_SHARE - 1) / TABLE_SHARE)

/* The tables the record asks for, built by the launch's work-items together before any
 * composites: each takes shares of the tables' work from a counter (band_queue[2]) until none
 * is left, then clears its band, then waits until every share is done (band_queue[3];
 * wait_for_tables). Returns the count of shares. A separate tables kernel, its launch, its
 * wake-up of the threads and the hand-over to this kernel, cost a frame 80-110 us; building
 * them here, 10-80 us of this kernel's time. Waiting is safe where OpenCL promises nothing
 * about work-groups running together, because a work-item waits only for shares already
 * taken, and a share is taken only by a work-item that is running and builds it before
 * anything else; on one thread the first work-item takes every share. */
static uint build_tables(volatile __global uint *band_queue, __global const frame_t *frame,
                         __global const float *normals, __global const float8 *lights,
                         float4 coefficients, __global float2 *shade,
                         __global const float *path_rows, __global float *correction)
{
    const int asked = frame->tables;
    if (asked == 0)
        return 0u;
    const uint shade_shares = (asked & FRAME_SHADE_TABLE) && SHADED ? SHADE_SHARES : 0u;
    const uint shares = shade_shares + ((asked & FRAME_CORRECTION_TABLE) ? CORRECTION_SHARES
                                                                         : 0u);
#if SHADED
    const float unit = shade_shares ? rotation_scale(frame) : 0.0f;
#endif
    for (uint share = atomic_inc(band_queue + 2); share < shares;
         share = atomic_inc(band_queue + 2)) {
        if (share < shade_shares) {
#if SHADED
            const int first = (int)share * TABLE_SHARE;
            const int end = first + TABLE_SHARE < SHADE_ITEMS ? first + TABLE_SHARE : SHADE_ITEMS;
            /* Two work-items' entries at a time, both computed before either is stored: the
             * entries' work is a long dependent chain, and two of them side by side took a
             * quarter less time than one after the other (SHADE_ITEMS is even). */
            for (int item = first; item < end; item += 2) {
                const int n = item * TABLE_LANES;
                const shade8_t a = shade_values(normals, CODES, lights, coefficients, frame,
                                               PLANE, n, unit);
                const shade8_t b = shade_values(normals, CODES, lights, coefficients, frame,
                                               PLANE, n + TABLE_LANES, unit);
                store_shade(shade, CODES, n, a);
                if (n + TABLE_LANES <= CODES)
                    store_shade(shade, CODES, n + TABLE_LANES, b);
            }
#endif
        } else {
            const int first = (int)(share - shade_shares) * TABLE_SHARE;
            const int end = first + TABLE_SHARE < CORRECTION_ITEMS ? first + TABLE_SHARE
                                                                   : CORRECTION_ITEMS;
            for (int item = first; item < end; ++item)
                correction_entries(frame, path_rows, correction, item * TABLE_LANES);
        }
        /* the entries before the count that says they are there */
        mem_fence(CLK_GLOBAL_MEM_FENCE);
        atomic_inc(band_queue + 3);
    }
    return shares;
}

/* Until all `shares` of the tables are built. */
static void wait_for_tables(volatile __global uint *band_queue, uint shares)
{
    while (atomic_or(band_queue + 3, 0u) < shares)
        ;
    mem_fence(CLK_GLOBAL_MEM_FENCE);
}
#endif

#if SKIP_HIDDEN_SLICES
/* Whether every pixel that the stored voxels of slice k's voxel rows [j_first, j_end) can
 * feed is opaque in band rows [b_lo, b_hi): the rows' extents (row_extents, EXTENT_SCANLINES
 * scanlines an entry) give the voxels [lo, hi) along i, which feed pixels [lo + shift_i,
 * hi + shift_i + REACH_I). Then the slice has nothing for the band: on the 256^3 phantom at
 * az 45 el 0 that was 40 % of the (band, slice) pairs, each a seek and a walk over some thirty
 * scanlines' runs that decoded nothing. */
static int slice_hidden(__global const ushort2 *row_extents, int k, int nj, int j_first,
                        int j_end, __global const uint *opaque_bits, int bit_words, int y_first,
                        int b_lo, int b_hi, int shift_i)
{
    const int groups = (nj + EXTENT_SCANLINES - 1) / EXTENT_SCANLINES;
    __global const ushort2 *extents = row_extents + (size_t)k * groups;
    int lo = 0x10000, hi = 0;
    for (int g = j_first / EXTENT_SCANLINES; g <= (j_end - 1) / EXTENT_SCANLINES; ++g) {
        const ushort2 e = extents[g];
        lo = e.x < lo ? e.x : lo;
        hi = e.y > hi ? e.y : hi;
    }
    if (hi <= lo)
        return 1;
    for (int t = b_lo; t < b_hi; ++t)
        if (!bits_all_set(opaque_bits + (size_t)(y_first + t) * bit_words, lo + shift_i,
                          hi + shift_i + REACH_I))
            return 0;
    return 1;
}
#endif

/* Slice k's (floor t_i, floor t_j, frac t_i, frac t_j), t = k * shear + offset its place in the
 * intermediate image: in double where the device has it, bit for bit the host's factorisation
 * (shearwarp_cl.factor.ViewFactorization.slice_translation, float64, rounded to float32 here
 * as there); else in float (t within a few ulp, about 1e-4 of a voxel where t nears 1000;
 * the floor can differ only where t lies that close to a whole number). Per slice, not a table
 * the host writes every frame: a hundred slices' table cost a frame 50-60 us of host Python. */
static float4 slice_position(__global const frame_t *frame, int k)
{
#if SLICES_IN_DOUBLE
    const double ti = (double)k * as_double(frame->translation_bits[0])
                    + as_double(frame->translation_bits[2]);
    const double tj = (double)k * as_double(frame->translation_bits[1])
                    + as_double(frame->translation_bits[3]);
    /* floor without the builtin's call (plain_builtins.h): the image stays within 2^31 */
    const int si = (int)ti, sj = (int)tj;
    const double wi = (double)si > ti ? si - 1 : si, wj = (double)sj > tj ? sj - 1 : sj;
    return (float4)((float)wi, (float)wj, (float)(ti - wi), (float)(tj - wj));
#else
    const float ti = (float)k * frame->translation[0] + frame->translation[2];
    const float tj = (float)k * frame->translation[1] + frame->translation[3];
    const float wi = (float)ifloor(ti), wj = (float)ifloor(tj);
    return (float4)(wi, wj, ti - wi, tj - wj);
#endif
}

__kernel void composite(
#if SOURCE == 0
    __global const uchar *run_lengths,    /* all scanlines' runs (scanline k * nj + j) */
    __global const int2 *scan_offsets,    /* (first run, first voxel) of every
                                             SCANLINES_PER_OFFSET-th scanline */
    __global const voxel_t *voxels,       /* stored voxels, premultiplied colour then opacity */
    __global const ushort *normals,       /* per stored voxel (unused when unshaded) */
#else
    __global const int *stretches,        /* the axis's octree stretches (source_volume.h) */
    __global const source_voxel_t *values,  /* the raw volume [z][y][x], shaded with the
                                               normal codes */
    __global const float *magnitude,      /* |g| per voxel (unused without gradient opacity) */
    __global const float *classes,        /* the transfer function's tables (source_volume.h) */
#endif
    __global const int2 *occupied_rows,   /* per slice k: the voxel rows [first, end) from its
                                             first to its last that hold anything ((0, 0):
                                             none); no band decodes a slice's rows outside */
    __global float2 *shade,               /* per normal code: (diffuse factor, specular);
                                             written only by build_tables */
    __global const frame_t *frame,        /* sizes, slice order, threshold, slice and
                                             opacity-correction tables */
    __global sample_t *image,             /* (width + 2) * (height + 2) intermediate pixels:
                                             a zero border (the warp's padding) around the
                                             width * height composited */
    __global int *skip,                   /* (width + 1) * height skip links, 0 = not opaque
                                             (unused by WALK_BITS), then OPAQUE_WORDS(width)
                                             * height opaque bits */
    __global sample_t *scratch,           /* per work-item: 2 dense rows of ni + 2 +
                                             PIXEL_GROUP (in perspective, frame->dense_rows
                                             of ni + 2), then PIXEL_GROUP samples of padding */
    __global int2 *scratch_spans,         /* per work-item: band_rows * (ni / 2 + 1) runs,
                                             then band_rows * OCCUPIED_WORDS(ni) words */
    volatile __global uint *band_queue    /* BAND_QUEUE: (bands taken, work-items finished),
                                             zero between frames */
    , __global int2 *extents              /* per EXTENT_ROWS rows, the pixels [lo, hi)
                                             composited (lo >= hi: none) */
    , __global const sample_t *palette    /* VOXEL_FORMAT 3: 256 entries, the colour then 1
                                             (unread otherwise) */
    , __global float *correction          /* CORRECTION_SIZE + 1 ratios alpha'/alpha, alpha in
                                             [0, 1], then the last once more (a pad: the
                                             interpolation reads one past alpha = 1); built
                                             per frame by kernels/frame_tables.cl or
                                             build_tables (unread in perspective) */
    , __global const float *table_normals /* BUILD_TABLES (unread otherwise): the inputs of */
    , __global const float8 *table_lights /* kernels/frame_tables.cl's kernel of the same */
    , const float4 table_coefficients     /* names */
    , __global const float *path_rows
    , __global const ushort2 *row_extents /* per slice, per EXTENT_SCANLINES of its scanlines: the
                                             voxels [lo, hi) along i holding a stored one
                                             (read by SKIP_HIDDEN_SLICES) */
#if PERSPECTIVE
    , __global const float *path_table    /* alpha'/alpha over (alpha, squared path length) */
#endif
    )
{
    const int ni = frame->ni, nj = frame->nj, nk = frame->nk;
    const int k_first = frame->k_first, k_step = frame->k_step;
    const int width = frame->width, height = frame->height;
    const float max_ray_opacity = frame->max_ray_opacity;
    const int item = get_global_id(0);  /* the scratch rows' owner */
#if BUILD_TABLES
    const uint table_shares = build_tables(band_queue, frame, table_normals, table_lights,
                                           table_coefficients, shade, path_rows, correction);
#endif
#if BAND_QUEUE
    /* PoCL's CPU scheduler hands the work-groups (one work-item each) to its threads in
     * static chunks, while the bands' work differs several-fold between the image's top,
     * middle and bottom: a counter gives the next band to whichever thread is free. */
    const int band = (int)atomic_inc(band_queue);
#else
    const int band = item;
#endif
    const int y_first = band * ROWS;
    if (y_first >= height) {
        leave_band_queue(band_queue);
        return;
    }
    const int rows = y_first + ROWS < height ? ROWS : height - y_first;
    const int span_stride = ni / 2 + 1;
#if PERSPECTIVE
    /* Scratch rows per work-item: as many voxel rows as a band needs at the frame's smallest
     * slice scale (the host's count). */
    const int band_rows = frame->dense_rows, row_stride = ni + 2;
    int span_count[DENSE_ROWS_MAX];
#else
    /* Two voxel rows in turn, each padded by a group: a masked group's zeros past a row's
     * end (decode_stretch, clear_span) must not reach the other row, which is live. */
    const int band_rows = 2, row_stride = ni + 2 + PIXEL_GROUP;
#endif
    /* A group may run three samples past a row's end: padding keeps that off the next
     * work-item's rows. */
    __global sample_t *dense = scratch + (size_t)item * (band_rows * row_stride + PIXEL_GROUP);
    const int occupied_words = OCCUPIED_WORDS(ni);
    __global int2 *spans = scratch_spans
                         + (size_t)item * band_rows * (span_stride + occupied_words / 2);
    /* the rows' decoded voxels as bits, after their runs (WALK_BITS) */
    __global uint *decoded_bits = (__global uint *)(spans + band_rows * span_stride);

    /* The image's layout follows the frame's size, so each frame clears its own border too:
     * the first work-item the row above the image, the last the row below, every work-item
     * the first and last pixel of its rows. */
    const int pitch = width + 2;
    {
        /* The rows are consecutive: one stretch, four samples a store where it can (a sample
         * a store was 2 % of the CT head's compositing instructions). */
        const int t_first = -(y_first == 0), t_end = rows + (y_first + rows == height);
        __global sample_t *first = image + (size_t)(y_first + t_first + 1) * pitch;
        const int count = (t_end - t_first) * pitch;
        int x = 0;
#if PIXEL_GROUP == 4
        for (; x + 4 <= count; x += 4)
            VSTORE_GROUP((group_t)(0.0f), first + x);
#endif
        for (; x < count; ++x)
            first[x] = ZERO_SAMPLE;
    }
    /* the rows' opaque bits, after every row's links */
    __global uint *opaque_bits = (__global uint *)(skip + (size_t)height * (width + 1));
    const int bit_words = OPAQUE_WORDS(width);
    for (int t = 0; t < rows; ++t) {
#if !WALK_BITS
        __global int *links = skip + (size_t)(y_first + t) * (width + 1);
        for (int x = 0; x <= width; ++x)
            links[x] = 0;
#endif
        __global uint *bits = opaque_bits + (size_t)(y_first + t) * bit_words;
        for (int b = 0; b < bit_words; ++b)
            bits[b] = 0;
    }
    {
        int p = 0;
#if PIXEL_GROUP == 4
        /* a group at a time, into the padding after the rows (the scalar loop was 2 % of
         * the kernel's instructions on the CT head) */
        for (; p < band_rows * row_stride; p += 4)
            VSTORE_GROUP((group_t)(0.0f), dense + p);
#endif
        for (; p < band_rows * row_stride; ++p)
            dense[p] = ZERO_SAMPLE;
    }
#if WALK_BITS
    for (int b = 0; b < band_rows * occupied_words; ++b)
        decoded_bits[b] = 0;
#endif

    /* Per EXTENT_ROWS rows of the band, the pixels composited so far: the warp samples only
     * within them (everything else stayed zero). */
    int2 extent[ROWS / EXTENT_ROWS];
    for (int b = 0; b < ROWS / EXTENT_ROWS; ++b)
        extent[b] = (int2)(width, 0);
#if BUILD_TABLES
    wait_for_tables(band_queue, table_shares);  /* the band is cleared meanwhile */
#endif

#if PERSPECTIVE
    composite_band_perspective(run_lengths, scan_offsets, occupied_rows, voxels, palette,
                               normals, shade,
                               frame, image, skip, opaque_bits, bit_words, dense, spans,
                               span_count, path_table, y_first, rows, extent);
#else
    for (int s = 0; s < nk; ++s) {
        const int k = k_first + s * k_step;
        const float4 slice = slice_position(frame, k);
        const int shift_i = (int)slice.x, shift_j = (int)slice.y;
        const float wl = slice.z, wr = 1.0f - slice.z;   /* left (i - 1), right (i) */
        const float w0 = slice.w, w1 = 1.0f - slice.w;   /* row j0, row j1 */
        const float4 w = (float4)(w0 * wl, w0 * wr, w1 * wl, w1 * wr);

        /* Voxel row j_low + t feeds band rows t - 1 (as j1) and t (as j0, where FEEDS_J0).
         * Only the rows t_lo <= t < t_hi can hold anything: those within slice_rows, and
         * without FEEDS_J0 not row 0, which feeds only band row -1 (another band's). */
        const int j_low = y_first - shift_j - 1;
        const int2 occupied = slice_rows(occupied_rows, k, nj);
        const int t_first = FEEDS_J0 ? 0 : 1;
        const int t_lo = occupied.x - j_low > t_first ? occupied.x - j_low : t_first;
        const int t_hi = occupied.y - j_low < rows + 1 ? occupied.y - j_low : rows + 1;
        if (t_lo >= t_hi)
            continue;
#if SKIP_HIDDEN_SLICES
        /* voxel rows t feed band rows t - 1 and t: those in [t_lo - 1, t_hi) of the band */
        if (slice_hidden(row_extents, k, nj, j_low + t_lo, j_low + t_hi, opaque_bits, bit_words,
                         y_first, t_lo > 0 ? t_lo - 1 : 0, t_hi < rows ? t_hi : rows, shift_i))
            continue;
#endif
#if SOURCE == 0
        /* The rows are consecutive scanlines: one seek, then each decode ends where the next
         * scanline begins. */
        int2 cursor = seek_scanline(run_lengths, scan_offsets, k * nj + j_low + t_lo, ni);
#endif
        /* Voxel row t is decoded, then band row t - 1 composited from rows t - 1 and t, then
         * row t - 1 cleared: two scratch rows in turn, which stay in the L1 cache between
         * their decoding and their use, where a band's 33 rows (68 KB of the CT head's) did
         * not. Decoding row t reads band row t - 1's opaque bits before that row composites
         * this slice, as when every row was decoded first: the same image. */
        const int b_lo = t_lo > 0 ? t_lo - 1 : 0, b_hi = t_hi < rows ? t_hi : rows;
        /* the two rows, swapped after each (both are zeros at a slice's start) */
        __global sample_t *d_row = dense, *d_last = dense + row_stride;
        __global int2 *s_row = spans, *s_last = spans + span_stride;
        __global uint *o_row = decoded_bits, *o_last = decoded_bits + occupied_words;
        int n_last = 0;
        for (int t = t_lo; t <= t_hi; ++t) {
            int n_row = 0;  /* the row past the decoded ones reads as empty */
            if (t < t_hi) {
                const int j = j_low + t;
                /* with ZERO_FRAC_J, row t is not decoded for band row t, which it does not
                 * feed */
                const int has_above = t >= 1, has_below = t < rows && FEEDS_J0;
                const int above_row = y_first + (has_above ? t - 1 : 0);
                const int below_row = y_first + (has_below ? t : 0);
#if SOURCE == 0
                /* The rows on either side as constants, in three copies of the decoding: its
                 * runs tested the sides' presence, branches and stack loads, run by run
                 * (callgrind, CT head: -5.0 % of the compositing's instructions; one generic
                 * copy for the band's first and last rows, -2.2 %) */
#define DECODE_ROW(has_a, has_b) \
                decode_row(run_lengths, &cursor, ni, voxels, palette, normals, shade, \
                           d_row, s_row, o_row, \
                           opaque_bits + (size_t)above_row * bit_words, (has_a), \
                           opaque_bits + (size_t)below_row * bit_words, (has_b), shift_i)
                if (!FEEDS_J0)
                    n_row = DECODE_ROW(1, 0);  /* t >= 1 */
                else if (has_above && has_below)
                    n_row = DECODE_ROW(1, 1);
                else if (has_above)
                    n_row = DECODE_ROW(1, 0);
                else
                    n_row = DECODE_ROW(0, 1);
#undef DECODE_ROW
#else
                n_row = decode_source_row(stretches, values, magnitude, classes, shade, k, j,
                                          d_row, s_row,
                                          opaque_bits + (size_t)above_row * bit_words,
                                          has_above,
                                          opaque_bits + (size_t)below_row * bit_words,
                                          has_below, shift_i);
#endif
            }

            /* band row u takes voxel rows u (where FEEDS_J0; empty before t_lo) and t */
            const int u = t - 1;
            const int n0 = FEEDS_J0 ? n_last : 0, n1 = n_row;  /* n_last is 0 before t_lo */
#if SKIP_RUNS
            const int composite_u = u >= b_lo && u < b_hi && (n0 > 0 || n1 > 0);
#else
            const int composite_u = u >= b_lo && u < b_hi;
#endif
            if (composite_u) {
                __global sample_t *row = image + (size_t)(y_first + u + 1) * pitch + 1;
                __global int *links = skip + (size_t)(y_first + u) * (width + 1);
                __global uint *bits = opaque_bits + (size_t)(y_first + u) * bit_words;
                __global const sample_t *d0 = d_last, *d1 = d_row;
#if WALK_BITS
                /* the pixels from the rows' first decoded voxel to one past the last one's
                 * reach */
                __global const int2 *s0 = s_last, *s1 = s_row;
                int lo = n0 > 0 ? s0[0].x : ni, end = n0 > 0 ? s0[n0 - 1].y : 0;
                lo = n1 > 0 && s1[0].x < lo ? s1[0].x : lo;
                end = n1 > 0 && s1[n1 - 1].y > end ? s1[n1 - 1].y : end;
                const int reached = composite_row_bits(
                    lo, end + REACH_I, ni, d0, d1, w, o_last, o_row, row,
                    links, bits, shift_i, correction, max_ray_opacity);
#elif SKIP_RUNS
                /* Walk the union of both rows' decoded runs; a run [a, b) reaches pixels
                 * a .. b - 1 + REACH_I. */
                __global const int2 *s0 = s_last, *s1 = s_row;
                int p0 = 0, p1 = 0, reached = 0;
                while (p0 < n0 || p1 < n1) {
                    const int2 v = next_union(s0, n0, &p0, s1, n1, &p1);
                    const int first = v.x > reached ? v.x : reached;
                    const int last = REACH_I ? (v.y < ni ? v.y : ni) : v.y - 1;
                    reached = composite_span(first, last, ni, d0, d1, w, row, links, bits,
                                             shift_i, correction, max_ray_opacity);
                }
                /* the first union starts at the rows' first run; the last ended at reached */
                int lo = n0 > 0 ? s0[0].x : ni;
                lo = n1 > 0 && s1[0].x < lo ? s1[0].x : lo;
#else
                const int lo = 0;
                const int reached = composite_span(0, ni, ni, d0, d1, w, row, links, bits,
                                                   shift_i, correction, max_ray_opacity);
#endif
                int2 e = extent[u / EXTENT_ROWS];
                e.x = lo + shift_i < e.x ? lo + shift_i : e.x;
                e.y = reached + shift_i > e.y ? reached + shift_i : e.y;
                extent[u / EXTENT_ROWS] = e;
            }

            /* Row u back to zeros where this slice decoded, for row t + 1. */
            for (int n = 0; n < n_last; ++n)
                clear_span(d_last, s_last[n].x, s_last[n].y);
#if WALK_BITS
            if (n_last > 0) {
                /* the words of bits s_last[0].x + 1 .. s_last[last].y, eight a store (a word
                 * a store reread its bound after each, which the store might have changed) */
                const int last_word = s_last[n_last - 1].y >> 5;
                for (int b = ((s_last[0].x + 1) >> 5) & ~7; b <= last_word; b += 8)
                    STORE(int8, (int8)(0), o_last + b);
            }
#endif
            {
                __global sample_t *d = d_last;
                __global int2 *sp = s_last;
                __global uint *o = o_last;
                d_last = d_row, s_last = s_row, o_last = o_row, n_last = n_row;
                d_row = d, s_row = sp, o_row = o;
            }
        }
    }
#endif
    for (int b = 0; b * EXTENT_ROWS < rows; ++b) {
        const int2 e = extent[b];
        extents[y_first / EXTENT_ROWS + b] = (int2)(e.x > 0 ? e.x : 0, e.y < width ? e.y : width);
    }
    leave_band_queue(band_queue);
}
