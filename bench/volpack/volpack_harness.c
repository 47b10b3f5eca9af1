/*
 * volpack_harness.c -- time VolPack (Lacroute's shear-warp library) on one volume.
 *
 * Input directory DIR holds
 *   volume.raw   uint8 or uint16 (native byte order) scalars, [z][y][x], x fastest
 *   opacity.f32  float32 opacity per scalar value (256 entries for 8 bits, 65536 for 16)
 *   color.f32    optional float32 colour in [0, 1] per scalar value, C channels each (default
 *                1.0); used with shading off (the colour table indexed by the scalar)
 *   materials.f32  optional float32 colour of each of the K shading materials, C channels each
 *                (default 1.0); material m is lit with ambient MAT_AMBIENT * colour_m, diffuse
 *                MAT_DIFFUSE * colour_m and a white specular MAT_SPECULAR
 *   weight_index.u8  with shading on and K > 1: the material-weight index (0..255) of every
 *                scalar value, stored in each voxel's 1-byte weight field
 *   weights.f32  with shading on and K > 1: 256 x K material weights per weight index
 *                (VolPack's vpSetLookupShader weight table); rows summing to 1 keep the
 *                specular white: shade = (a + d n.l) * sum_m w_m colour_m + s (n.h)^e
 *
 * Usage: volpack_harness DIR --dims NX NY NZ [--bits 8|16] [--spacing DX DY DZ]
 *            [--size W H] [--azimuth A] [--elevation E] [--frames N] [--step DEG]
 *            [--min-voxel-opacity X] [--max-ray-opacity X] [--shading on|off]
 *            [--mode rle|octree] [--out image.pgm] [--warmup N] [--axes xyz]
 *            [--axis-timing] [--octree-range R] [--octree-base B]
 *            [--shade-table volpack|corrected]
 *            [--channels 1|3] [--materials K]
 *
 * --channels 3 renders VP_RGB byte images through 3-channel shade tables (VP_LUMINANCE for 1).
 *
 * Prints one JSON object on stdout.  Every VolPack call is checked; on failure the
 * VolPack error string goes to stderr and the exit status is 1.
 *
 * Camera (the convention of shearwarp_cl/camera.py): at azimuth = elevation = 0 the view
 * looks along +z, +x to the right and +y down the image (row 0 at the top of the PGM).
 * The eye frame is Rx(elevation) * Ry(azimuth) * diag(spacing) applied to the volume centred
 * at the origin; the orthographic window fits the bounding box diagonal (in mm) to the
 * smaller image side.  VolPack's world/eye frame is x right, y up (image row 0 is the bottom
 * of the window, y = -1) and z *away* from the viewer (left-handed; verified with a depth
 * test).  The project's eye frame is x right, y down, z away: the same frame read with the
 * image rows in the other order.  So VP_MODEL = Rx * Ry * S exactly and the PGM is written in
 * VolPack's memory row order (its row 0 = eye y minimum = the top of the project's image).
 *
 * Anisotropic spacing goes into the model matrix as a scale S = diag(d)/d_ref with d_ref the
 * geometric mean of the smallest and largest spacing (see the notes printed in the JSON).
 */

#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <volpack.h>

#define DEG2RAD (3.14159265358979323846 / 180.0)

static vpContext *vpc;

/* the materials' Phong coefficients and the light */
#define MAT_AMBIENT 0.15
#define MAT_DIFFUSE 0.75
#define MAT_SPECULAR 0.3
#define MAT_SHININESS 20.0
static const double LIGHT_DIR[3] = {1.0, 1.0, 1.0}; /* eye frame, direction of travel */

static void die(const char *msg)
{
    fprintf(stderr, "volpack_harness: %s\n", msg);
    exit(1);
}

/* check a VolPack return code */
static void check(vpResult code, const char *what)
{
    if (code != VP_OK) {
        const char *s = vpGetErrorString(code);
        fprintf(stderr, "volpack_harness: %s failed: VolPack error %u: %s\n", what,
                (unsigned)code, s ? s : "(unknown code)");
        exit(1);
    }
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void *read_file(const char *dir, const char *name, size_t expect, int optional)
{
    char path[4096];
    FILE *fp;
    void *buf;
    long len;

    snprintf(path, sizeof(path), "%s/%s", dir, name);
    fp = fopen(path, "rb");
    if (fp == NULL) {
        if (optional && errno == ENOENT)
            return NULL;
        fprintf(stderr, "volpack_harness: cannot open %s: %s\n", path, strerror(errno));
        exit(1);
    }
    fseek(fp, 0, SEEK_END);
    len = ftell(fp);
    fseek(fp, 0, SEEK_SET);
    if (len < 0 || (size_t)len != expect) {
        fprintf(stderr, "volpack_harness: %s has %ld bytes, expected %zu\n", path, len, expect);
        exit(1);
    }
    buf = malloc(expect ? expect : 1);
    if (buf == NULL)
        die("out of memory");
    if (fread(buf, 1, expect, fp) != expect) {
        fprintf(stderr, "volpack_harness: short read on %s\n", path);
        exit(1);
    }
    fclose(fp);
    return buf;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double median(const double *v, int n)
{
    double *t, m;
    if (n <= 0)
        return NAN;
    t = malloc(n * sizeof(double));
    memcpy(t, v, n * sizeof(double));
    qsort(t, n, sizeof(double), cmp_double);
    m = (n % 2) ? t[n / 2] : 0.5 * (t[n / 2 - 1] + t[n / 2]);
    free(t);
    return m;
}

static void mat_mult(vpMatrix4 out, vpMatrix4 a, vpMatrix4 b)
{
    vpMatrix4 t;
    int i, j, k;
    for (i = 0; i < 4; i++)
        for (j = 0; j < 4; j++) {
            t[i][j] = 0.0;
            for (k = 0; k < 4; k++)
                t[i][j] += a[i][k] * b[k][j];
        }
    memcpy(out, t, sizeof(vpMatrix4));
}

/* VP_MODEL = Rx(elev) * Ry(az) * diag(sx, sy, sz) */
static void model_matrix(vpMatrix4 m, double az_deg, double el_deg, const double s[3])
{
    double a = az_deg * DEG2RAD, e = el_deg * DEG2RAD;
    vpMatrix4 ry, rx, sc;
    vpIdentity4(ry);
    vpIdentity4(rx);
    vpIdentity4(sc);
    ry[0][0] = cos(a);  ry[0][2] = sin(a);
    ry[2][0] = -sin(a); ry[2][2] = cos(a);
    rx[1][1] = cos(e);  rx[1][2] = -sin(e);
    rx[2][1] = sin(e);  rx[2][2] = cos(e);
    sc[0][0] = s[0]; sc[1][1] = s[1]; sc[2][2] = s[2];
    mat_mult(m, rx, ry);
    mat_mult(m, m, sc);
}

static void set_view(double az, double el, const double s[3])
{
    vpMatrix4 m;
    model_matrix(m, az, el, s);
    check(vpCurrentMatrix(vpc, VP_MODEL), "vpCurrentMatrix(VP_MODEL)");
    check(vpSetMatrix(vpc, m), "vpSetMatrix(VP_MODEL)");
}

/*
 * Optional replacement for vpShadeTable (--shade-table corrected).  vpShadeTable takes the
 * light and viewer vectors into object space with the inverse model matrix and dots them with
 * the unit voxel-space normal.  With an anisotropic scale S in VP_MODEL that gets the direction
 * of the physical normal right but not its length: the diffuse and specular dot products are
 * multiplied by |S^-1 n| (between d_ref/d_max and d_ref/d_min), which the shininess exponent
 * turns into large highlight errors.  This routine evaluates the same Phong model as VolPack
 * (VolPack's vector and surface-side conventions, one directional white light, clamp at 255)
 * with the normal n_eye = normalize(R S^-1 n_voxel) for every normal index, decoded once with
 * vpNormal.  For isotropic spacing it reproduces vpShadeTable (reported as a check).
 */
static double (*decoded_normals)[3];

static void decode_normals(void)
{
    int n;
    decoded_normals = calloc(VP_NORM_MAX + 1, sizeof(*decoded_normals));
    for (n = 2; n <= VP_NORM_MAX; n++) /* 0 and 1 encode the zero vector */
        check(vpNormal(n, &decoded_normals[n][0], &decoded_normals[n][1], &decoded_normals[n][2]),
              "vpNormal");
}

static void corrected_shade_table(float *table, int materials, int channels,
                                  const float *matcol, double az, double el, const double s[3])
{
    vpMatrix4 m;
    double l[3], h[3], len;
    const double v[3] = {0.0, 0.0, 1.0};
    int n, i, j;
    double a[3][3];
    model_matrix(m, az, el, s);
    /* R S^-1 = (R S) S^-2 column-wise */
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++)
            a[i][j] = m[i][j] / (s[j] * s[j]);
    len = sqrt(LIGHT_DIR[0] * LIGHT_DIR[0] + LIGHT_DIR[1] * LIGHT_DIR[1] + LIGHT_DIR[2] * LIGHT_DIR[2]);
    for (i = 0; i < 3; i++)
        l[i] = LIGHT_DIR[i] / len;
    for (i = 0; i < 3; i++)
        h[i] = l[i] + v[i];
    len = sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2]);
    for (i = 0; i < 3; i++)
        h[i] /= len;
    for (n = 0; n <= VP_NORM_MAX; n++) {
        double dif = MAT_AMBIENT, spec = 0.0; /* shade = colour * dif + spec */
        if (n >= 2) {
            double w[3], ndv, ndl, ndh;
            for (i = 0; i < 3; i++)
                w[i] = a[i][0] * decoded_normals[n][0] + a[i][1] * decoded_normals[n][1] +
                       a[i][2] * decoded_normals[n][2];
            len = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
            if (len > 0) {
                for (i = 0; i < 3; i++)
                    w[i] /= len;
                ndv = w[0] * v[0] + w[1] * v[1] + w[2] * v[2];
                ndl = w[0] * l[0] + w[1] * l[1] + w[2] * l[2];
                ndh = w[0] * h[0] + w[1] * h[1] + w[2] * h[2];
                if (ndv < 0) { /* interior side: VolPack flips the dot products */
                    ndl = -ndl;
                    ndh = -ndh;
                }
                if (ndl < 0) ndl = 0;
                if (ndh < 0) ndh = 0;
                dif += MAT_DIFFUSE * ndl;
                spec = MAT_SPECULAR * pow(ndh, MAT_SHININESS);
            }
        }
        for (i = 0; i < materials * channels; i++) { /* [normal][material][channel] */
            double val = 255.0 * (matcol[i] * dif + spec);
            table[(size_t)n * materials * channels + i] = (float)(val > 255.0 ? 255.0 : val);
        }
    }
}

static void write_pgm(const char *path, const unsigned char *img, int w, int h, int channels)
{
    FILE *fp = fopen(path, "wb");
    int y;
    if (fp == NULL) {
        fprintf(stderr, "volpack_harness: cannot write %s: %s\n", path, strerror(errno));
        exit(1);
    }
    fprintf(fp, "%s\n%d %d\n255\n", channels == 3 ? "P6" : "P5", w, h); /* PPM for RGB */
    for (y = 0; y < h; y++) /* memory order: row 0 = eye y minimum = top (see header) */
        fwrite(img + (size_t)y * w * channels, 1, (size_t)w * channels, fp);
    fclose(fp);
}

static void usage(void)
{
    fprintf(stderr,
            "usage: volpack_harness DIR --dims NX NY NZ [--bits 8|16] [--spacing DX DY DZ]\n"
            "       [--size W H] [--azimuth A] [--elevation E] [--frames N] [--step DEG]\n"
            "       [--min-voxel-opacity X] [--max-ray-opacity X] [--shading on|off]\n"
            "       [--mode rle|octree] [--out image.pgm] [--warmup N] [--axes xyz]\n"
            "       [--axis-timing] [--octree-range R] [--octree-base B]\n"
            "       [--shade-table volpack|corrected] [--channels 1|3] [--materials K]\n");
    exit(2);
}

/* voxel field numbers (assigned in main according to the layout) */
enum { MAXF = 4 };

int main(int argc, char **argv)
{
    const char *dir = NULL, *out = NULL, *axes = "xyz";
    int nx = 0, ny = 0, nz = 0, bits = 8, W = 256, H = 256, frames = 20, warmup = 1;
    int shading = 1, mode_octree = 0, axis_timing = 0, octree_range = -1, octree_base = 4;
    int corrected = 0, channels = 1, materials = 1;
    double spacing[3] = {1.0, 1.0, 1.0}, az0 = 0.0, el = 0.0, step = 1.0;
    double min_opacity = 0.05, max_ray_opacity = 0.95;
    int i;

    for (i = 1; i < argc; i++) {
        const char *a = argv[i];
#define NEED(k) do { if (i + (k) >= argc) usage(); } while (0)
        if (!strcmp(a, "--dims")) { NEED(3); nx = atoi(argv[++i]); ny = atoi(argv[++i]); nz = atoi(argv[++i]); }
        else if (!strcmp(a, "--bits")) { NEED(1); bits = atoi(argv[++i]); }
        else if (!strcmp(a, "--spacing")) { NEED(3); spacing[0] = atof(argv[++i]); spacing[1] = atof(argv[++i]); spacing[2] = atof(argv[++i]); }
        else if (!strcmp(a, "--size")) { NEED(2); W = atoi(argv[++i]); H = atoi(argv[++i]); }
        else if (!strcmp(a, "--azimuth")) { NEED(1); az0 = atof(argv[++i]); }
        else if (!strcmp(a, "--elevation")) { NEED(1); el = atof(argv[++i]); }
        else if (!strcmp(a, "--frames")) { NEED(1); frames = atoi(argv[++i]); }
        else if (!strcmp(a, "--step")) { NEED(1); step = atof(argv[++i]); }
        else if (!strcmp(a, "--min-voxel-opacity")) { NEED(1); min_opacity = atof(argv[++i]); }
        else if (!strcmp(a, "--max-ray-opacity")) { NEED(1); max_ray_opacity = atof(argv[++i]); }
        else if (!strcmp(a, "--shading")) { NEED(1); i++; if (!strcmp(argv[i], "on")) shading = 1; else if (!strcmp(argv[i], "off")) shading = 0; else usage(); }
        else if (!strcmp(a, "--mode")) { NEED(1); i++; if (!strcmp(argv[i], "rle")) mode_octree = 0; else if (!strcmp(argv[i], "octree")) mode_octree = 1; else usage(); }
        else if (!strcmp(a, "--out")) { NEED(1); out = argv[++i]; }
        else if (!strcmp(a, "--warmup")) { NEED(1); warmup = atoi(argv[++i]); }
        else if (!strcmp(a, "--axes")) { NEED(1); axes = argv[++i]; }
        else if (!strcmp(a, "--axis-timing")) { axis_timing = 1; }
        else if (!strcmp(a, "--shade-table")) { NEED(1); i++; if (!strcmp(argv[i], "volpack")) corrected = 0; else if (!strcmp(argv[i], "corrected")) corrected = 1; else usage(); }
        else if (!strcmp(a, "--octree-range")) { NEED(1); octree_range = atoi(argv[++i]); }
        else if (!strcmp(a, "--octree-base")) { NEED(1); octree_base = atoi(argv[++i]); }
        else if (!strcmp(a, "--channels")) { NEED(1); channels = atoi(argv[++i]); }
        else if (!strcmp(a, "--materials")) { NEED(1); materials = atoi(argv[++i]); }
        else if (a[0] == '-' && a[1] == '-') { fprintf(stderr, "volpack_harness: unknown option %s\n", a); usage(); }
        else if (dir == NULL) dir = a;
        else usage();
#undef NEED
    }
    if (dir == NULL || nx <= 0 || ny <= 0 || nz <= 0)
        usage();
    if (bits != 8 && bits != 16)
        die("--bits must be 8 or 16");
    if (nx > VP_MAX_VOLUME_DIM || ny > VP_MAX_VOLUME_DIM || nz > VP_MAX_VOLUME_DIM)
        die("a volume side exceeds VP_MAX_VOLUME_DIM (1024)");
    if (W <= 0 || H <= 0 || frames <= 0 || warmup < 0)
        die("--size, --frames must be positive and --warmup non-negative");
    if (!(spacing[0] > 0 && spacing[1] > 0 && spacing[2] > 0))
        die("--spacing must be positive");
    if (octree_base <= 0 || (octree_base & (octree_base - 1)))
        die("--octree-base must be a power of two");
    if (channels != 1 && channels != 3)
        die("--channels must be 1 (VP_LUMINANCE) or 3 (VP_RGB)");
    if (materials < 1 || materials > VP_MAX_MATERIAL)
        die("--materials must be between 1 and VP_MAX_MATERIAL (6)");

    size_t nvox = (size_t)nx * ny * nz;
    int bytes_per_scalar = bits / 8;
    int nvals = 1 << bits;
    if ((double)nvox * 6.0 > 2147483647.0)
        die("volume too large for VolPack's int sizes");

    void *scalars = read_file(dir, "volume.raw", nvox * bytes_per_scalar, 0);
    float *opacity = read_file(dir, "opacity.f32", (size_t)nvals * sizeof(float), 0);
    size_t ncolor = (size_t)nvals * channels, nmatcol = (size_t)materials * channels;
    float *color = read_file(dir, "color.f32", ncolor * sizeof(float), 1);
    float *matcol = read_file(dir, "materials.f32", nmatcol * sizeof(float), 1);
    int color_given = color != NULL;
    if (color == NULL) {
        color = malloc(ncolor * sizeof(float));
        for (size_t c = 0; c < ncolor; c++)
            color[c] = 1.0f;
    }
    if (matcol == NULL) {
        matcol = malloc(nmatcol * sizeof(float));
        for (size_t c = 0; c < nmatcol; c++)
            matcol[c] = 1.0f;
    }
    for (i = 0; i < nvals; i++)
        if (!(opacity[i] >= 0.0f && opacity[i] <= 1.0f))
            die("opacity.f32 entries must lie in [0, 1]");
    for (size_t c = 0; c < ncolor; c++)
        if (!(color[c] >= 0.0f && color[c] <= 1.0f))
            die("color.f32 entries must lie in [0, 1]");
    for (size_t c = 0; c < nmatcol; c++)
        if (!(matcol[c] >= 0.0f && matcol[c] <= 1.0f))
            die("materials.f32 entries must lie in [0, 1]");
    int multi_material = shading && materials > 1;
    unsigned char *weight_index = NULL;
    float *weight_table = NULL;
    if (multi_material) {
        weight_index = read_file(dir, "weight_index.u8", (size_t)nvals, 0);
        weight_table = read_file(dir, "weights.f32", (size_t)256 * materials * sizeof(float), 0);
    }
    int data_max = 0;
    size_t stored_voxels = 0; /* voxels whose opacity exceeds the minimum: what the RLE keeps */
    for (size_t v = 0; v < nvox; v++) {
        int s = bits == 8 ? ((uint8_t *)scalars)[v] : ((uint16_t *)scalars)[v];
        if (s > data_max)
            data_max = s;
        stored_voxels += opacity[s] > min_opacity;
    }

    /*
     * Voxel layouts.  VolPack requires the shading colour index to be a 2-byte field and a
     * material weight index to be a 1-byte field; shading fields must come first.
     *   shading on, 1 material : [u16 normal][scalar u8 + pad | u16 scalar]
     *   shading on, K > 1      : [u16 normal][u8 weight index][(u8 scalar) | (pad, u16 scalar)]
     *                            K materials mixed by the weight table row of the index
     *   shading off            : [u16 scalar]  (colour table indexed by the scalar = 255*color)
     */
    int two_materials = multi_material; /* the layout with a weight-index field */
    int f_normal = -1, f_gray = -1, f_scalar = -1;
    int nfields, nshade, bpv, off_scalar, off_gray = -1, scalar_size;
    if (shading) {
        f_normal = 0;
        if (two_materials) {
            f_gray = 1; f_scalar = 2; nfields = 3; nshade = 2; off_gray = 2;
            if (bits == 8) { off_scalar = 3; bpv = 4; }
            else { off_scalar = 4; bpv = 6; }
        } else {
            f_scalar = 1; nfields = 2; nshade = 1;
            off_scalar = 2; bpv = 4;
        }
        scalar_size = bytes_per_scalar;
    } else {
        f_scalar = 0; nfields = 1; nshade = 1; off_scalar = 0; bpv = 2; scalar_size = 2;
    }

    vpc = vpCreateContext();
    if (vpc == NULL)
        die("vpCreateContext returned NULL");
    check(vpSetVolumeSize(vpc, nx, ny, nz), "vpSetVolumeSize");
    check(vpSetVoxelSize(vpc, bpv, nfields, nshade, 1), "vpSetVoxelSize");
    if (f_normal >= 0)
        check(vpSetVoxelField(vpc, f_normal, 2, 0, VP_NORM_MAX), "vpSetVoxelField(normal)");
    if (f_gray >= 0)
        check(vpSetVoxelField(vpc, f_gray, 1, off_gray, 255), "vpSetVoxelField(gray index)");
    check(vpSetVoxelField(vpc, f_scalar, scalar_size, off_scalar, nvals - 1),
          "vpSetVoxelField(scalar)");

    unsigned char *voxels = calloc(nvox, bpv);
    if (voxels == NULL)
        die("out of memory for the voxel array");
    check(vpSetRawVoxels(vpc, voxels, (int)(nvox * bpv), bpv, nx * bpv, nx * ny * bpv),
          "vpSetRawVoxels");

    /* ---- preprocessing: pack scalars, normals ---- */
    double t0, t_pack = 0.0, t_normals = -1.0, t_classify = -1.0, t_octree = -1.0;
    const char *normals_method = "none (shading off)";
    t0 = now_s();
    if (!shading || bits == 16 || two_materials) {
        for (size_t v = 0; v < nvox; v++) {
            unsigned char *vx = voxels + v * bpv;
            int s = bits == 8 ? ((uint8_t *)scalars)[v] : ((uint16_t *)scalars)[v];
            if (scalar_size == 1)
                vx[off_scalar] = (unsigned char)s;
            else
                *(uint16_t *)(vx + off_scalar) = (uint16_t)s;
            if (f_gray >= 0)
                vx[off_gray] = weight_index[s];
        }
    }
    t_pack = now_s() - t0;
    if (shading) {
        t0 = now_s();
        if (bits == 8) {
            /* VolPack's own central-difference normals (8-bit scalars only); it also stores
               the scalar into its 1-byte field */
            normals_method = "vpVolumeNormals";
            check(vpVolumeNormals(vpc, (unsigned char *)scalars, (int)nvox, f_scalar,
                                  VP_SKIP_FIELD, f_normal), "vpVolumeNormals");
        } else {
            /* vpVolumeNormals accepts 8-bit scalars only: the same central differences in
               voxel units, boundary voxels get the zero normal (index 0), encoded with
               vpNormalIndex -- what vpScanlineNormals does for 8-bit data */
            normals_method = "harness central differences + vpNormalIndex (vpVolumeNormals is 8-bit only)";
            const uint16_t *s16 = scalars;
            size_t sy = nx, sz = (size_t)nx * ny;
            for (int z = 0; z < nz; z++)
                for (int y = 0; y < ny; y++) {
                    size_t row = z * sz + y * sy;
                    int edge = (y == 0 || y == ny - 1 || z == 0 || z == nz - 1);
                    for (int x = 0; x < nx; x++) {
                        size_t v = row + x;
                        int n = 0;
                        if (!edge && x != 0 && x != nx - 1) {
                            double gx = (double)s16[v + 1] - (double)s16[v - 1];
                            double gy = (double)s16[v + sy] - (double)s16[v - sy];
                            double gz = (double)s16[v + sz] - (double)s16[v - sz];
                            double mag = sqrt(gx * gx + gy * gy + gz * gz);
                            if (mag >= VP_EPS)
                                n = vpNormalIndex(gx / mag, gy / mag, gz / mag);
                        }
                        *(uint16_t *)(voxels + v * bpv) = (uint16_t)n;
                    }
                }
        }
        t_normals = now_s() - t0;
    }

    /* ---- classification ---- */
    check(vpSetClassifierTable(vpc, 0, f_scalar, opacity, nvals * (int)sizeof(float)),
          "vpSetClassifierTable");
    check(vpSetd(vpc, VP_MIN_VOXEL_OPACITY, min_opacity), "vpSetd(VP_MIN_VOXEL_OPACITY)");
    check(vpSetd(vpc, VP_MAX_RAY_OPACITY, max_ray_opacity), "vpSetd(VP_MAX_RAY_OPACITY)");

    /* ---- shading ---- */
    float *shade_table = NULL;
    int nmat = shading ? materials : 1;
    if (shading) {
        size_t n = (size_t)(VP_NORM_MAX + 1) * nmat * channels;
        shade_table = calloc(n, sizeof(float));
        check(vpSetLookupShader(vpc, channels, nmat, f_normal, shade_table, (int)(n * sizeof(float)),
                                multi_material ? f_gray : 0, multi_material ? weight_table : NULL,
                                multi_material ? 256 * nmat * (int)sizeof(float) : 0),
              "vpSetLookupShader");
        for (int m = 0; m < nmat; m++) {
            const float *c = matcol + (size_t)m * channels;
            double r = c[0], g = c[channels == 3 ? 1 : 0], b = c[channels == 3 ? 2 : 0];
            int mat = VP_MATERIAL0 + m;
            check(vpSetMaterial(vpc, mat, VP_AMBIENT, VP_BOTH_SIDES, MAT_AMBIENT * r, MAT_AMBIENT * g, MAT_AMBIENT * b), "vpSetMaterial");
            check(vpSetMaterial(vpc, mat, VP_DIFFUSE, VP_BOTH_SIDES, MAT_DIFFUSE * r, MAT_DIFFUSE * g, MAT_DIFFUSE * b), "vpSetMaterial");
            check(vpSetMaterial(vpc, mat, VP_SPECULAR, VP_BOTH_SIDES, MAT_SPECULAR, MAT_SPECULAR, MAT_SPECULAR), "vpSetMaterial");
            check(vpSetMaterial(vpc, mat, VP_SHINYNESS, VP_BOTH_SIDES, MAT_SHININESS, 0, 0), "vpSetMaterial");
        }
        /* The light vector is transformed by the model matrix current at this call, so set it
           with VP_MODEL = identity: it is then in the eye frame (x right, y down the image,
           z away from the viewer).  VolPack's vectors point the way light travels / the way
           the viewer looks (its viewer vector is (0,0,+1), its normals are density gradients,
           pointing into the material), so a light at the viewer's upper-left front, shining
           down-right into the scene, is (+1, +1, +1) -- which is also VolPack's default. */
        check(vpCurrentMatrix(vpc, VP_MODEL), "vpCurrentMatrix");
        check(vpIdentityMatrix(vpc), "vpIdentityMatrix");
        check(vpSetLight(vpc, VP_LIGHT0, VP_DIRECTION, LIGHT_DIR[0], LIGHT_DIR[1], LIGHT_DIR[2]),
              "vpSetLight(direction)");
        check(vpSetLight(vpc, VP_LIGHT0, VP_COLOR, 1.0, 1.0, 1.0), "vpSetLight(color)");
        check(vpEnable(vpc, VP_LIGHT0, 1), "vpEnable(VP_LIGHT0)");
    } else {
        /* shading off: constant-per-value colour, no normals; vpShadeTable is never called */
        shade_table = malloc(ncolor * sizeof(float));
        for (size_t c = 0; c < ncolor; c++)
            shade_table[c] = 255.0f * color[c];
        check(vpSetLookupShader(vpc, channels, 1, f_scalar, shade_table, (int)(ncolor * sizeof(float)),
                                0, NULL, 0), "vpSetLookupShader");
    }
    check(vpEnable(vpc, VP_DEPTH_CUE, 0), "vpEnable(VP_DEPTH_CUE)");

    /* ---- projection: orthographic window fitting the bounding sphere ---- */
    double dmin = spacing[0], dmax = spacing[0];
    for (i = 1; i < 3; i++) {
        if (spacing[i] < dmin) dmin = spacing[i];
        if (spacing[i] > dmax) dmax = spacing[i];
    }
    double d_ref = sqrt(dmin * dmax);
    double scale[3] = {spacing[0] / d_ref, spacing[1] / d_ref, spacing[2] / d_ref};
    int maxdim = nx > ny ? nx : ny;
    if (nz > maxdim) maxdim = nz;
    /* VolPack pre-scales voxel indices by 1/maxdim and centres the volume (its prematrix);
       world unit = maxdim * d_ref mm */
    double ex = nx * spacing[0], ey = ny * spacing[1], ez = nz * spacing[2];
    double radius = 0.5 * sqrt(ex * ex + ey * ey + ez * ez) / (maxdim * d_ref);
    double hw = radius, hh = radius;
    if (W >= H) hw = radius * (double)W / H; else hh = radius * (double)H / W;
    check(vpCurrentMatrix(vpc, VP_PROJECT), "vpCurrentMatrix(VP_PROJECT)");
    check(vpIdentityMatrix(vpc), "vpIdentityMatrix");
    check(vpWindow(vpc, VP_PARALLEL, -hw, hw, -hh, hh, -1.01 * radius, 1.01 * radius), "vpWindow");
    check(vpCurrentMatrix(vpc, VP_VIEW), "vpCurrentMatrix(VP_VIEW)");
    check(vpIdentityMatrix(vpc), "vpIdentityMatrix");

    unsigned char *image = calloc((size_t)W * H * channels, 1);
    check(vpSetImage(vpc, image, W, H, W * channels, channels == 3 ? VP_RGB : VP_LUMINANCE),
          "vpSetImage");
    /* the intermediate image never exceeds twice the largest volume side for a view
       without scaling; give the hint so it is allocated once */
    check(vpSeti(vpc, VP_INT_WIDTH_HINT, 2 * maxdim + 2), "vpSeti(VP_INT_WIDTH_HINT)");
    check(vpSeti(vpc, VP_INT_HEIGHT_HINT, 2 * maxdim + 2), "vpSeti(VP_INT_HEIGHT_HINT)");

    /* ---- per-mode preprocessing ---- */
    int rle_size[3] = {0, 0, 0}, octree_bytes = 0;
    if (!mode_octree) {
        /* which principal-axis encodings to build: vpEnable (not vpSeti) VP_VIEW_?_AXIS */
        check(vpEnable(vpc, VP_VIEW_X_AXIS, strchr(axes, 'x') != NULL), "vpEnable(VP_VIEW_X_AXIS)");
        check(vpEnable(vpc, VP_VIEW_Y_AXIS, strchr(axes, 'y') != NULL), "vpEnable(VP_VIEW_Y_AXIS)");
        check(vpEnable(vpc, VP_VIEW_Z_AXIS, strchr(axes, 'z') != NULL), "vpEnable(VP_VIEW_Z_AXIS)");
        t0 = now_s();
        check(vpClassifyVolume(vpc), "vpClassifyVolume");
        t_classify = now_s() - t0;
        check(vpGeti(vpc, VP_VIEW_X_SIZE, &rle_size[0]), "vpGeti(VP_VIEW_X_SIZE)");
        check(vpGeti(vpc, VP_VIEW_Y_SIZE, &rle_size[1]), "vpGeti(VP_VIEW_Y_SIZE)");
        check(vpGeti(vpc, VP_VIEW_Z_SIZE, &rle_size[2]), "vpGeti(VP_VIEW_Z_SIZE)");
    } else {
        if (octree_range < 0) {
            /* VolPack's example uses 4 for 8-bit densities; scale with the data range */
            octree_range = (data_max + 1) / 64;
            if (octree_range < 1) octree_range = 1;
        }
        check(vpMinMaxOctreeThreshold(vpc, 0, octree_range), "vpMinMaxOctreeThreshold");
        t0 = now_s();
        check(vpCreateMinMaxOctree(vpc, 0, octree_base), "vpCreateMinMaxOctree");
        t_octree = now_s() - t0;
        check(vpGeti(vpc, VP_MMOCTREE_SIZE, &octree_bytes), "vpGeti(VP_MMOCTREE_SIZE)");
    }

    /* ---- frames ---- */
    double *frame_ms = malloc(frames * sizeof(double));
    double *shade_ms = malloc(frames * sizeof(double));
    int *view_axis = malloc(frames * sizeof(int));
    int int_w = 0, int_h = 0;
    double shade_diff = -1.0; /* max |corrected - vpShadeTable| over the frame-0 table */
    if (shading && corrected) {
        size_t nt = (size_t)(VP_NORM_MAX + 1) * nmat * channels;
        float *ref = malloc(nt * sizeof(float));
        decode_normals();
        set_view(az0, el, scale);
        check(vpShadeTable(vpc), "vpShadeTable");
        memcpy(ref, shade_table, nt * sizeof(float));
        corrected_shade_table(shade_table, nmat, channels, matcol, az0, el, scale);
        shade_diff = 0.0;
        for (size_t k = 0; k < nt; k++)
            if (fabs(shade_table[k] - ref[k]) > shade_diff)
                shade_diff = fabs(shade_table[k] - ref[k]);
        free(ref);
    }
    for (int f = -warmup; f < frames; f++) {
        int ff = f < 0 ? 0 : f;
        double az = az0 + ff * step;
        double ta = now_s(), tb;
        set_view(az, el, scale);
        if (shading && corrected)
            corrected_shade_table(shade_table, nmat, channels, matcol, az, el, scale);
        else if (shading)
            check(vpShadeTable(vpc), "vpShadeTable");
        tb = now_s();
        if (mode_octree)
            check(vpRenderRawVolume(vpc), "vpRenderRawVolume");
        else
            check(vpRenderClassifiedVolume(vpc), "vpRenderClassifiedVolume");
        double tc = now_s();
        if (f >= 0) {
            frame_ms[f] = 1e3 * (tc - ta);
            shade_ms[f] = 1e3 * (tb - ta);
            check(vpGeti(vpc, VP_VIEW_AXIS, &view_axis[f]), "vpGeti(VP_VIEW_AXIS)");
        }
    }
    check(vpGeti(vpc, VP_INTERMEDIATE_WIDTH, &int_w), "vpGeti(VP_INTERMEDIATE_WIDTH)");
    check(vpGeti(vpc, VP_INTERMEDIATE_HEIGHT, &int_h), "vpGeti(VP_INTERMEDIATE_HEIGHT)");
    double img_sum = 0.0;
    int img_nonzero = 0;
    for (size_t p = 0; p < (size_t)W * H * channels; p++) {
        img_sum += image[p];
        img_nonzero += image[p] != 0;
    }
    if (out != NULL)
        write_pgm(out, image, W, H, channels);

    /* ---- optional: one principal-axis encoding at a time ---- */
    double axis_s[3] = {-1, -1, -1};
    int axis_bytes[3] = {0, 0, 0};
    char missing_err[256] = "";
    if (axis_timing && !mode_octree) {
        int codes[3] = {VP_VIEW_X_AXIS, VP_VIEW_Y_AXIS, VP_VIEW_Z_AXIS};
        int sizes[3] = {VP_VIEW_X_SIZE, VP_VIEW_Y_SIZE, VP_VIEW_Z_SIZE};
        for (int a = 0; a < 3; a++) {
            for (int b = 0; b < 3; b++)
                check(vpEnable(vpc, codes[b], a == b), "vpEnable(VP_VIEW_?_AXIS)");
            t0 = now_s();
            check(vpClassifyVolume(vpc), "vpClassifyVolume (one axis)");
            axis_s[a] = now_s() - t0;
            check(vpGeti(vpc, sizes[a], &axis_bytes[a]), "vpGeti(VP_VIEW_?_SIZE)");
        }
        /* now only the z encoding exists: render a view whose principal axis is x */
        set_view(90.0, 0.0, scale);
        if (shading && !corrected)
            check(vpShadeTable(vpc), "vpShadeTable");
        vpResult r = vpRenderClassifiedVolume(vpc);
        const char *s = vpGetErrorString(r);
        snprintf(missing_err, sizeof(missing_err), "%s", r == VP_OK ? "none (rendered)" : (s ? s : "?"));
        vpGetError(vpc); /* clear the sticky error */
    }

    /* ---- JSON ---- */
    double mn = frame_ms[0], mx = frame_ms[0];
    for (i = 1; i < frames; i++) {
        if (frame_ms[i] < mn) mn = frame_ms[i];
        if (frame_ms[i] > mx) mx = frame_ms[i];
    }
    /* vpCompilerOptions is declared in volpack.h but not exported by Debian's library */
    printf("{\"volpack_version\": \"%s\", ", VP_VERSION);
    printf("\"dims\": [%d, %d, %d], \"bits\": %d, \"spacing\": [%g, %g, %g], ", nx, ny, nz, bits,
           spacing[0], spacing[1], spacing[2]);
    printf("\"model_scale\": [%.6g, %.6g, %.6g], ", scale[0], scale[1], scale[2]);
    printf("\"size\": [%d, %d], \"mode\": \"%s\", \"shading\": %s, \"color_table\": %s, ", W, H,
           mode_octree ? "octree" : "rle", shading ? "true" : "false", color_given ? "true" : "false");
    printf("\"channels\": %d, \"image_format\": \"%s\", ", channels, channels == 3 ? "VP_RGB" : "VP_LUMINANCE");
    printf("\"materials\": %d, \"bytes_per_voxel\": %d, ", nmat, bpv);
    printf("\"stored_voxels\": %zu, ", stored_voxels);
    printf("\"azimuth\": %g, \"elevation\": %g, \"step\": %g, \"frames\": %d, \"warmup\": %d, ",
           az0, el, step, frames, warmup);
    printf("\"min_voxel_opacity\": %g, \"max_ray_opacity\": %g, ", min_opacity, max_ray_opacity);
    printf("\"normals_method\": \"%s\", ", normals_method);
    printf("\"shade_table\": \"%s\", ", !shading ? "constant (shading off)" : corrected ? "corrected" : "vpShadeTable");
    if (shade_diff >= 0)
        printf("\"shade_table_vs_volpack_maxdiff\": %.4f, ", shade_diff);
    printf("\"preprocess_s\": {\"pack\": %.6f, \"normals\": ", t_pack);
    if (t_normals >= 0) printf("%.6f", t_normals); else printf("null");
    printf(", \"classify_rle\": ");
    if (t_classify >= 0) printf("%.6f", t_classify); else printf("null");
    printf(", \"octree\": ");
    if (t_octree >= 0) printf("%.6f", t_octree); else printf("null");
    printf("}, ");
    printf("\"frame_ms\": [");
    for (i = 0; i < frames; i++)
        printf("%s%.4f", i ? ", " : "", frame_ms[i]);
    printf("], \"median_ms\": %.4f, \"min_ms\": %.4f, \"max_ms\": %.4f, ", median(frame_ms, frames),
           mn, mx);
    printf("\"shade_table_median_ms\": %.4f, ", median(shade_ms, frames));
    printf("\"view_axes\": [");
    for (i = 0; i < frames; i++)
        printf("%s\"%c\"", i ? ", " : "", "xyz"[view_axis[i] < 0 || view_axis[i] > 2 ? 0 : view_axis[i]]);
    printf("], \"intermediate_size\": [%d, %d], ", int_w, int_h);
    if (!mode_octree)
        printf("\"rle_bytes\": %d, \"rle_bytes_axis\": {\"x\": %d, \"y\": %d, \"z\": %d}, ",
               rle_size[0] + rle_size[1] + rle_size[2], rle_size[0], rle_size[1], rle_size[2]);
    else
        printf("\"rle_bytes\": null, \"octree_bytes\": %d, \"octree_range\": %d, \"octree_base\": %d, ",
               octree_bytes, octree_range, octree_base);
    if (axis_timing && !mode_octree)
        printf("\"classify_rle_axis_s\": {\"x\": %.6f, \"y\": %.6f, \"z\": %.6f}, "
               "\"rle_bytes_one_axis\": {\"x\": %d, \"y\": %d, \"z\": %d}, "
               "\"render_without_axis_error\": \"%s\", ",
               axis_s[0], axis_s[1], axis_s[2], axis_bytes[0], axis_bytes[1], axis_bytes[2],
               missing_err);
    printf("\"image_mean\": %.4f, \"image_nonzero\": %d, \"data_max\": %d, \"threads\": 1}\n",
           img_sum / ((double)W * H * channels), img_nonzero, data_max);

    vpDestroyContext(vpc);
    free(voxels); free(scalars); free(opacity); free(color); free(matcol); free(image);
    free(weight_index);
    free(shade_table); free(weight_table); free(decoded_normals); free(frame_ms); free(shade_ms); free(view_axis);
    return 0;
}
