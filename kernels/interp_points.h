/* numpy.interp(x, xp, fp) for n >= 1 control points stored as three arrays of n one after the
 * other -- xp, fp, then slopes[j] of segment j, precomputed on the host -- in the including
 * file's INTERP_REAL: double in the device preprocessing where the device has it, float in
 * the compositing kernel's on-the-fly classification. Same operations as numpy's, so the host
 * definitions are matched. */

#ifndef INTERP_REAL
#define INTERP_REAL float
#endif

static INTERP_REAL interp_points(INTERP_REAL x, __global const INTERP_REAL *xp, int n)
{
    __global const INTERP_REAL *fp = xp + n, *slopes = xp + 2 * n;
    if (n == 1 || x < xp[0])
        return fp[0];
    if (x >= xp[n - 1])
        return fp[n - 1];
    int j = 0;
    while (xp[j + 1] <= x)
        j++;
    return xp[j] == x ? fp[j] : slopes[j] * (x - xp[j]) + fp[j];
}
