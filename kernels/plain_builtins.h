/* The OpenCL builtins that PoCL 3.0 (the PyPI build) leaves out of line, written as the plain
 * code they stand for.
 *
 * Each of vloadN / vstoreN, popcount, fmin / fmax and floor / ceil compiles to a call into a
 * tiny function that pushes a frame pointer and, for 256-bit values, ends in vzeroupper; the
 * caller keeps no vector register across the call. objdump of the cached composite.so found
 * 51 such calls, 11 in every four-pixel group; without them the compositing kernel took
 * 13-22 % less time (interleaved A/B, 512^2, this 2-vCPU machine), bit for bit the same image.
 *
 * A vector access through a pointer to a typedef whose alignment is lowered to its element's
 * compiles to one unaligned move (vmovups), as immintrin.h's __m256_u does; clang's type-based
 * alias analysis lets a vector access alias any scalar, so reading float storage as float8 is
 * well defined.
 *
 *   LOAD(type, p)              a `type` (float8, int4, ...) read from global address p
 *   STORE(type, v, p)          v written to global address p
 *   STORE_PRIVATE(type, v, p)  v written into a private array
 *   LOWEST_BIT(x)              the index of the lowest set bit of x (x != 0)
 *   SIGN_BITS4(m)              bit l set where lane l of the int4 m is negative (a mask's
 *                              true lanes)
 *   SQRT(x), RINT_SMALL(x)     sqrt of a float; rint of floats in [0, 2^23)
 *   ifloor(v), iceil(v)        floor and ceil as int, for |v| < 2^31
 */

#ifndef SHEARWARP_PLAIN_BUILTINS_H
#define SHEARWARP_PLAIN_BUILTINS_H

/* type##_u: `type` at the alignment of its element (any multiple of it is fine) */
#define UNALIGNED(type, element_bytes) typedef type type##_u __attribute__((aligned(element_bytes)))
UNALIGNED(float2, 4); UNALIGNED(float4, 4); UNALIGNED(float8, 4); UNALIGNED(float16, 4);
UNALIGNED(int4, 4); UNALIGNED(int8, 4); UNALIGNED(int16, 4);
UNALIGNED(uint, 1); UNALIGNED(uint4, 4);  /* uint: a word of four bytes at any address */
UNALIGNED(ushort4, 2);
UNALIGNED(uchar2, 1); UNALIGNED(uchar4, 1); UNALIGNED(uchar8, 1); UNALIGNED(uchar16, 1);
#undef UNALIGNED

#define LOAD(type, p) LOAD_(type, p)
#define STORE(type, v, p) STORE_(type, v, p)
#define STORE_PRIVATE(type, v, p) STORE_PRIVATE_(type, v, p)
/* (one level more, so that a type given as a macro, VEC(float, 8) say, expands first) */
#define LOAD_(type, p) (*(__global const type##_u *)(p))
#define STORE_(type, v, p) (*(__global type##_u *)(p) = (v))
#define STORE_PRIVATE_(type, v, p) (*(__private type##_u *)(p) = (v))

#define LOWEST_BIT(x) __builtin_ctz(x)

/* On x86 one movmskps; clang otherwise extracts the four lanes one by one (a dozen
 * instructions in every four-pixel group of the compositing kernel). PLAIN_SIGN_BITS builds
 * the portable form everywhere (for its test). */
#if defined(__SSE__) && !defined(PLAIN_SIGN_BITS)
#define SIGN_BITS4(m) ((uint)__builtin_ia32_movmskps(as_float4(m)))
#else
#define SIGN_BITS4(m) ((uint)((m).x < 0) | ((uint)((m).y < 0) << 1) | ((uint)((m).z < 0) << 2) \
                       | ((uint)((m).w < 0) << 3))
#endif

/* The square root as the instruction (correctly rounded, as NumPy's float32 sqrt is). */
#define SQRT(x) __builtin_sqrtf(x)

/* x rounded to the nearest integer, ties to even (rint), for 0 <= x < 2^23 of any float
 * vector type: adding 2^23 leaves no fraction bits, so the sum is rounded in the current
 * (nearest-even) mode and the subtraction is exact. Needs FP_CONTRACT OFF. */
#define RINT_SMALL(x) (((x) + 8388608.0f) - 8388608.0f)

static int ifloor(float v)
{
    const int i = (int)v;
    return (float)i > v ? i - 1 : i;
}

static int iceil(float v)
{
    return -ifloor(-v);
}

#endif
