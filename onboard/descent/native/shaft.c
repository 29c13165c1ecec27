/* Hot loops of the descent node's shaft fit (onboard/descent/shaft.py, estimate_shaft), loaded with
 * ctypes (see sewerdrone/native.py). No Python API is used.
 *
 * The Python wrappers in onboard/descent/shaft.py check every array's dtype, shape and contiguity
 * before calling; these functions check the indices they are given again (RANSAC's draws, the slab
 * of each point) and never read or write outside the sizes passed.
 *
 * What is computed is what the NumPy path of shaft.py computes, operation for operation, in double
 * precision, built with -ffp-contract=off (no fused multiply-add except where written as fma()):
 *
 * - wall points (sd_shaft_wall_points): the same products, differences, np.cross's expressions and
 *   np.linalg.norm's sum order; the rotation into map as OpenBLAS's dgemm kernel computes NumPy's
 *   matmul on x86-64 with FMA (one fma chain over the optical x, y, z, then + t): bit-identical
 *   points there, within an ulp elsewhere.
 * - RANSAC (sd_shaft_fit_slabs): the three-point circles with the same expressions and libm's hypot
 *   (NumPy's np.hypot is libm's), the same hypotheses kept, the same inlier counts and so the same best
 *   hypothesis, bit for bit.
 * - The Huber-IRLS refinement sums its normal equations in its own (sequential) order where NumPy
 *   calls BLAS, solves the 3x3 system by Gaussian elimination with partial pivoting (LAPACK's dgesv
 *   does the same) and uses sqrt(dx² + dy²) for a point's distance to the centre: the refined circle
 *   agrees with the NumPy one to rounding (1e-16 m), not bit for bit.
 *
 * Every threshold decision (an inlier band, "near", the Huber switch, the ladder's inset band) is the
 * NumPy decision on libm's hypot: the fast squared distance decides where it is farther than a
 * relative 1e-9 from the boundary, and hypot() itself is evaluated where it is not (see band_*).
 * The coverage's bearing sectors likewise come from a polynomial arctangent (Abramowitz & Stegun
 * 4.4.47, |error| <= 1e-5 rad) away from a sector boundary and from libm's atan2 near one.
 *
 * Where the refined circle's last-bit difference from NumPy's could tip a decision, the kernel does
 * not decide: a point within 1e-12 m of a band's edge (or 1e-9 of a sector's), a step within 1e-12 of
 * the 1e-6 stop, a normal-equation matrix with a 1-norm condition number above 1e6 (there rounding
 * grows: 36 at most over the benchmark's frames) or with a zero pivot. The slab is then reported
 * ST_UNDECIDED (the ladder: SD_UNDECIDED) and shaft.py fits the frame with NumPy.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

int sd_abi_version(void) { return 1; }

/* Each entry point is compiled twice from one body: for x86-64 with AVX2 and FMA (chosen at run time
 * where the CPU has both) and for the baseline. The same IEEE operations in the same order in both (no
 * contraction into FMA, no reassociation: vectorised loops compute lane by lane what the scalar ones
 * do), so the same results (checked bit for bit on 300 frames; -DSD_NO_DISPATCH builds the baseline
 * alone). */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && !defined(SD_NO_DISPATCH)
#define SD_DISPATCH 1
#define BODY static inline __attribute__((always_inline))
#define AVX2_FN __attribute__((target("avx2,fma"), noinline))
static int sd_avx2(void)
{
    static int have = -1; /* an idempotent race at worst */
    if (have < 0) {
        __builtin_cpu_init();
        have = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
    }
    return have;
}
#else
#define BODY static inline
#endif

#define SD_PI 3.14159265358979323846 /* math.pi */
#define SD_BAD_ARG (-1)
#define SD_NO_MEMORY (-2)
#define SD_UNDECIDED (-3)
#define SD_EDGE_M 1e-12 /* closer to a threshold than this (m), the NumPy path decides */

/* ------------------------------------------------------------------------------------------------ */
/* Wall points                                                                                        */
/* ------------------------------------------------------------------------------------------------ */

/* One row of the strided grid: the depth where valid (NaN where not) and the point in map, as NumPy's
 * matmul computes P_opt @ R.T + t with OpenBLAS's kernel on x86-64: one fma chain over the optical
 * x, y, z in order, then + t. */
BODY void grid_row(const float *drow, long w, long s, const double *xs, double y, const double *T, double dmin,
                   double dmax, double *d, double *Px, double *Py, double *Pz)
{
    for (long j = 0; j < w; j++) {
        const double dj = (double)drow[j * s];
        const double dv = (dj >= dmin && dj <= dmax && fabs(dj) < INFINITY) ? dj : NAN;
        d[j] = dv;
        const double X = xs[j] * dv, Y = y * dv, Z = dv;
        Px[j] = fma(Z, T[2], fma(Y, T[1], X * T[0])) + T[3];
        Py[j] = fma(Z, T[6], fma(Y, T[5], X * T[4])) + T[7];
        Pz[j] = fma(Z, T[10], fma(Y, T[9], X * T[8])) + T[11];
    }
}

BODY long wall_points_body(const float *depth, long H, long W, long row_stride, long s, double fx, double fy,
                           double cx, double cy, const double *T, double dmin, double dmax, double max_nz,
                           double *out, long *n_surface)
{
    if (!depth || !T || !out || !n_surface || H < 1 || W < 1 || s < 1 || row_stride < W)
        return SD_BAD_ARG;
    *n_surface = 0;
    const long h = (H + s - 1) / s, w = (W + s - 1) / s;
    if (h < 3 || w < 3)
        return 0;
    /* xs, three rows of (d, Px, Py, Pz) in a ring, the interior's flags */
    double *buf = malloc(sizeof(double) * (size_t)w * 13);
    unsigned char *flag = malloc((size_t)w);
    if (!buf || !flag) {
        free(buf);
        free(flag);
        return SD_NO_MEMORY;
    }
    double *xs = buf, *d[3], *Px[3], *Py[3], *Pz[3];
    for (int q = 0; q < 3; q++) {
        d[q] = buf + (size_t)(1 + 4 * q) * w;
        Px[q] = d[q] + w;
        Py[q] = d[q] + 2 * w;
        Pz[q] = d[q] + 3 * w;
    }
    for (long j = 0; j < w; j++)
        xs[j] = ((double)(j * s) - cx) / fx;
    for (int i = 0; i < 2; i++)
        grid_row(depth + i * s * row_stride, w, s, xs, ((double)(i * s) - cy) / fy, T, dmin, dmax, d[i], Px[i], Py[i], Pz[i]);
    long n = 0, ns = 0;
    for (long i = 1; i + 1 < h; i++) {
        const int a = (int)((i - 1) % 3), b = (int)(i % 3), c = (int)((i + 1) % 3);
        grid_row(depth + (i + 1) * s * row_stride, w, s, xs, ((double)((i + 1) * s) - cy) / fy, T, dmin, dmax,
                 d[c], Px[c], Py[c], Pz[c]);
        const double *du = d[a], *dc = d[b], *dd = d[c];
        const double *Xu = Px[a], *Yu = Py[a], *Zu = Pz[a], *Xc = Px[b], *Yc = Py[b], *Zc = Pz[b];
        const double *Xd = Px[c], *Yd = Py[c], *Zd = Pz[c];
        long row_ns = 0;
        for (long j = 1; j + 1 < w; j++) {
            /* all five valid (NaN fails every comparison) and no depth edge across either pair */
            const double lim = 0.15 * dc[j];
            const int ok = (fabs(dc[j + 1] - dc[j - 1]) < lim) & (fabs(dd[j] - du[j]) < lim);
            /* np.cross(du, dv) and np.linalg.norm of it, in NumPy's order */
            const double a0 = Xc[j + 1] - Xc[j - 1], a1 = Yc[j + 1] - Yc[j - 1], a2 = Zc[j + 1] - Zc[j - 1];
            const double b0 = Xd[j] - Xu[j], b1 = Yd[j] - Yu[j], b2 = Zd[j] - Zu[j];
            const double n0 = a1 * b2 - a2 * b1, n1 = a2 * b0 - a0 * b2, n2 = a0 * b1 - a1 * b0;
            const double nn = sqrt((n0 * n0 + n1 * n1) + n2 * n2);
            const int surf = ok & (nn > 1e-12);
            row_ns += surf;
            flag[j] = (unsigned char)(surf & (fabs(n2) < max_nz * nn));
        }
        ns += row_ns;
        for (long j = 1; j + 1 < w; j++)
            if (flag[j]) {
                out[3 * n] = Xc[j];
                out[3 * n + 1] = Yc[j];
                out[3 * n + 2] = Zc[j];
                n++;
            }
    }
    free(buf);
    free(flag);
    *n_surface = ns;
    return n;
}

#ifdef SD_DISPATCH
AVX2_FN static long wall_points_avx2(const float *depth, long H, long W, long row_stride, long s, double fx, double fy,
                                     double cx, double cy, const double *T, double dmin, double dmax, double max_nz,
                                     double *out, long *n_surface)
{
    return wall_points_body(depth, H, W, row_stride, s, fx, fy, cx, cy, T, dmin, dmax, max_nz, out, n_surface);
}
#endif

/* The grid points (every s-th pixel) of a depth image that lie on vertical surfaces, in map.
 *
 * depth: H x W float32 rows of row_stride elements. fx, fy, cx, cy: the pinhole. T: T_map_optical, 4x4
 * row-major. out: room for (h - 2) * (w - 2) points (x, y, z), h = ceil(H / s), w = ceil(W / s), in the
 * grid's row-major order. *n_surface: the interior points with a valid normal (any direction).
 * Returns the number of points written, or SD_BAD_ARG / SD_NO_MEMORY. */
long sd_shaft_wall_points(const float *depth, long H, long W, long row_stride, long s, double fx, double fy, double cx,
                          double cy, const double *T, double dmin, double dmax, double max_nz, double *out,
                          long *n_surface)
{
#ifdef SD_DISPATCH
    if (sd_avx2())
        return wall_points_avx2(depth, H, W, row_stride, s, fx, fy, cx, cy, T, dmin, dmax, max_nz, out, n_surface);
#endif
    return wall_points_body(depth, H, W, row_stride, s, fx, fy, cx, cy, T, dmin, dmax, max_nz, out, n_surface);
}

/* ------------------------------------------------------------------------------------------------ */
/* Exact threshold decisions on hypot from squared distances                                          */
/* ------------------------------------------------------------------------------------------------ */

/* NumPy decides fabs(hypot(dx, dy) - r) < thr (or <=). hypot is within an ulp of H = sqrt(dx² + dy²)
 * and q = dx*dx + dy*dy within three ulps of H²: where q is farther than a relative 1e-9 from the band's
 * squared edges the decision is the same for every value in those error bounds; in between ("unsure"),
 * hypot() itself is evaluated. */
#define SD_MARGIN 1e-9

typedef struct {
    double lo_out, lo_in, hi_in, hi_out; /* q < lo_out or q > hi_out: out; lo_in < q < hi_in: in */
    double r, thr;
    int le; /* "<=" rather than "<" */
} band_t;

BODY band_t band_make(double r, double thr, int le)
{
    band_t b;
    const double U = r + thr, L = r - thr;
    b.r = r;
    b.thr = thr;
    b.le = le;
    if (U > 0) {
        b.hi_in = U * U * (1 - SD_MARGIN);
        b.hi_out = U * U * (1 + SD_MARGIN);
    } else { /* never in practice: decide every point with hypot */
        b.hi_in = -1;
        b.hi_out = INFINITY;
    }
    if (L > 0) {
        b.lo_out = L * L * (1 - SD_MARGIN);
        b.lo_in = L * L * (1 + SD_MARGIN);
    } else if (L < 0) { /* hypot >= 0 > r - thr: the lower edge always passes */
        b.lo_out = -1;
        b.lo_in = -1;
    } else {
        b.lo_out = -1;
        b.lo_in = INFINITY;
    }
    return b;
}

BODY int band_exact(const band_t *b, double dx, double dy)
{
    const double ae = fabs(hypot(dx, dy) - b->r);
    return b->le ? ae <= b->thr : ae < b->thr;
}

/* 1 when the point (dx, dy) from the centre is in the band, 0 when not, as NumPy decides it. */
BODY int band_test(const band_t *b, double dx, double dy, double q)
{
    if (q < b->lo_out || q > b->hi_out)
        return 0;
    if (q > b->lo_in && q < b->hi_in)
        return 1;
    return band_exact(b, dx, dy);
}

/* ------------------------------------------------------------------------------------------------ */
/* Circle fit                                                                                         */
/* ------------------------------------------------------------------------------------------------ */

enum { P_GX, P_GY, P_LO, P_HI, P_MAX_CENTRE, P_INLIER, P_HUBER, P_NEAR, P_COUNT };
enum { O_STATUS, O_N, O_C0, O_C1, O_R, O_N_INLIERS, O_COVERAGE, O_COUNT };
enum { ST_FEW = 0, ST_NO_CIRCLE = 1, ST_FITTED = 2, ST_UNDECIDED = 3 };

/* NumPy's bearing sector: floor((arctan2(dy, dx) + pi) / (2 pi) * 16) % 16 */
BODY long sector_exact(double dx, double dy)
{
    return (long)floor((atan2(dy, dx) + SD_PI) / (2 * SD_PI) * 16) % 16;
}

/* The same sector's coordinate (arctan2(dy, dx) + pi) / (2 pi) * 16 from a polynomial arctangent
 * (Abramowitz & Stegun 4.4.47, |error| <= 1e-5 rad, i.e. 2.6e-5 of a sector); NaN where dx = dy = 0. */
BODY double sector_approx(double dx, double dy)
{
    const double ax = fabs(dx), ay = fabs(dy), mn = ax < ay ? ax : ay, mx = ax < ay ? ay : ax;
    const double t = mn / mx, t2 = t * t;
    double a = t * (0.9998660 + t2 * (-0.3302995 + t2 * (0.1801410 + t2 * (-0.0851330 + t2 * 0.0208351))));
    a = ay > ax ? SD_PI / 2 - a : a;
    a = dx < 0 ? SD_PI - a : a;
    a = dy < 0 ? -a : a;
    return (a + SD_PI) / (2 * SD_PI) * 16;
}

/* the sector from its approximate coordinate where that is 10x its error away from a boundary;
 * *undecided when the exact coordinate is within 1e-9 of one */
BODY long sector_of(double v, double dx, double dy, int *undecided)
{
    const double k = floor(v), f = v - k;
    if (f > 2.5e-4 && f < 1 - 2.5e-4) /* false for NaN */
        return (long)k % 16;
    const double ve = (atan2(dy, dx) + SD_PI) / (2 * SD_PI) * 16;
    if (fabs(ve - nearbyint(ve)) < 1e-9)
        *undecided = 1;
    return sector_exact(dx, dy);
}

/* 3x3 A x = b by Gaussian elimination with partial pivoting; 0 when a pivot is exactly zero */
BODY int solve3(double A[3][3], double b[3], double x[3])
{
    for (int k = 0; k < 3; k++) {
        int p = k;
        for (int i = k + 1; i < 3; i++)
            if (fabs(A[i][k]) > fabs(A[p][k]))
                p = i;
        if (A[p][k] == 0.0)
            return 0;
        if (p != k) {
            for (int j = 0; j < 3; j++) {
                const double t = A[k][j];
                A[k][j] = A[p][j];
                A[p][j] = t;
            }
            const double t = b[k];
            b[k] = b[p];
            b[p] = t;
        }
        for (int i = k + 1; i < 3; i++) {
            const double f = A[i][k] / A[k][k];
            for (int j = k; j < 3; j++)
                A[i][j] -= f * A[k][j];
            b[i] -= f * b[k];
        }
    }
    for (int k = 2; k >= 0; k--) {
        double v = b[k];
        for (int j = k + 1; j < 3; j++)
            v -= A[k][j] * x[j];
        x[k] = v / A[k][k];
    }
    return 1;
}

/* The 1-norm condition number of A (inf when singular) */
BODY double cond1(double A[3][3])
{
    double norm = 0, inv_norm = 0, col[3][3];
    for (int j = 0; j < 3; j++) {
        double M[3][3], e[3] = {0, 0, 0}, x[3];
        memcpy(M, A, sizeof M);
        e[j] = 1;
        if (!solve3(M, e, x))
            return INFINITY;
        for (int i = 0; i < 3; i++)
            col[j][i] = x[i];
    }
    for (int j = 0; j < 3; j++) {
        const double a = fabs(A[0][j]) + fabs(A[1][j]) + fabs(A[2][j]);
        const double b = fabs(col[j][0]) + fabs(col[j][1]) + fabs(col[j][2]);
        norm = a > norm ? a : norm;
        inv_norm = b > inv_norm ? b : inv_norm;
    }
    return norm * inv_norm;
}

/* Points (X, Y)[0:n] in band b around (c0, c1): 1/0 into F, where the squared distance decides; the
 * count of those in and, in *unsure, of those it does not decide (F = 2). (F holds doubles so that the
 * loops reading it vectorise.) */
BODY long band_pass(const double *restrict X, const double *restrict Y, long n, double c0, double c1,
                    const band_t *b, double *restrict F, long *unsure)
{
    const double lo_out = b->lo_out, lo_in = b->lo_in, hi_in = b->hi_in, hi_out = b->hi_out;
    long in = 0, un = 0;
    for (long i = 0; i < n; i++) {
        const double dx = X[i] - c0, dy = Y[i] - c1, q = dx * dx + dy * dy;
        const int yes = (q > lo_in) & (q < hi_in), no = (q < lo_out) | (q > hi_out), u = !(yes | no);
        in += yes;
        un += u;
        F[i] = yes ? 1.0 : (u ? 2.0 : 0.0);
    }
    *unsure = un;
    return in;
}

/* One unsure point decided with hypot; *undecided (when not NULL) if it is within SD_EDGE_M of the
 * band's edge. */
BODY int band_decide(const band_t *b, double dx, double dy, int *undecided)
{
    if (undecided && fabs(fabs(hypot(dx, dy) - b->r) - b->thr) <= SD_EDGE_M)
        *undecided = 1;
    return band_exact(b, dx, dy);
}

/* Decide the unsure points of band_pass (F = 2) with hypot; returns how many of them are in. */
BODY long band_settle(const double *X, const double *Y, long n, double c0, double c1, const band_t *b, double *F,
                      int *undecided)
{
    long in = 0;
    for (long i = 0; i < n; i++)
        if (F[i] == 2.0) {
            const int yes = band_decide(b, X[i] - c0, Y[i] - c1, undecided);
            F[i] = yes ? 1.0 : 0.0;
            in += yes;
        }
    return in;
}

/* A point's Gauss-Newton terms: the weight (0 off the near band; 1 inside the Huber band, else
 * huber / |e|), the Jacobian's first two columns (the third is -1) and the residual e. nf, hf: the
 * point's near and Huber decisions, 0 or 1: the weight is 1, wh or 0 exactly, without a branch. */
#define IRLS_TERMS(dx, dy, q, r, huber, nf, hf, w, j0, j1, e)                                                    \
    do {                                                                                                       \
        const double dist_ = sqrt(q), ae_ = fabs(dist_ - (r));                                                 \
        const double wh_ = (huber) / (ae_ > 1e-12 ? ae_ : 1e-12), safe_ = dist_ > 1e-9 ? dist_ : 1e-9;        \
        (w) = (nf) * ((hf) + (1.0 - (hf)) * wh_);                                                              \
        (j0) = -(dx) / safe_;                                                                                  \
        (j1) = -(dy) / safe_;                                                                                  \
        (e) = dist_ - (r);                                                                                     \
    } while (0)

/* One Gauss-Newton step's per-point terms in one pass: the near (bn) and Huber (bh) bands' decisions
 * into NF, HF as band_pass makes them (2 = unsure: then the terms are redone by irls_settle), the
 * count of points surely near, and in *unsure the count of points unsure in either band. */
BODY long irls_pass(const double *restrict X, const double *restrict Y, long n, double c0, double c1, double r,
                    double huber, const band_t *bn, const band_t *bh, double *restrict NF, double *restrict HF,
                    double *restrict Wt, double *restrict J0, double *restrict J1, double *restrict E, long *unsure)
{
    const double nlo_out = bn->lo_out, nlo_in = bn->lo_in, nhi_in = bn->hi_in, nhi_out = bn->hi_out;
    const double hlo_out = bh->lo_out, hlo_in = bh->lo_in, hhi_in = bh->hi_in, hhi_out = bh->hi_out;
    long in = 0, un = 0;
    for (long i = 0; i < n; i++) {
        const double dx = X[i] - c0, dy = Y[i] - c1, q = dx * dx + dy * dy;
        const int ny = (q > nlo_in) & (q < nhi_in), nu = !(ny | (q < nlo_out) | (q > nhi_out));
        const int hy = (q > hlo_in) & (q < hhi_in), hu = !(hy | (q < hlo_out) | (q > hhi_out));
        const double nf = ny ? 1.0 : (nu ? 2.0 : 0.0), hf = hy ? 1.0 : (hu ? 2.0 : 0.0);
        in += ny;
        un += nu | hu;
        NF[i] = nf;
        HF[i] = hf;
        IRLS_TERMS(dx, dy, q, r, huber, nf, hf, Wt[i], J0[i], J1[i], E[i]);
    }
    *unsure = un;
    return in;
}

/* The unsure points of irls_pass decided with hypot (the Huber band's only with 'huber' set) and
 * their terms redone; returns how many of them are near. */
BODY long irls_settle(const double *X, const double *Y, long n, double c0, double c1, double r, double huber,
                      const band_t *bn, const band_t *bh, int settle_huber, double *NF, double *HF, double *Wt,
                      double *J0, double *J1, double *E, int *undecided)
{
    long in = 0;
    for (long i = 0; i < n; i++) {
        if (NF[i] != 2.0 && !(settle_huber && HF[i] == 2.0))
            continue;
        const double dx = X[i] - c0, dy = Y[i] - c1, q = dx * dx + dy * dy;
        if (NF[i] == 2.0) {
            NF[i] = band_decide(bn, dx, dy, undecided) ? 1.0 : 0.0;
            in += NF[i] == 1.0;
        }
        if (settle_huber && HF[i] == 2.0)
            HF[i] = band_decide(bh, dx, dy, undecided) ? 1.0 : 0.0;
        IRLS_TERMS(dx, dy, q, r, huber, NF[i], HF[i], Wt[i], J0[i], J1[i], E[i]);
    }
    return in;
}

typedef double v4d __attribute__((vector_size(32)));

#define LOAD4(v, p) memcpy(&(v), (p), sizeof(v4d))
#define SUM4(v, tail) ((((v)[0] + (v)[1]) + ((v)[2] + (v)[3])) + (tail))

/* The normal equations J^T W J x = -J^T W e: four interleaved partial sums per term, then the rest. */
BODY void irls_normal(const double *Wt, const double *J0, const double *J1, const double *E, long n, double A[3][3],
                      double g[3])
{
    v4d s00 = {0}, s01 = {0}, s02 = {0}, s11 = {0}, s12 = {0}, s22 = {0}, t0 = {0}, t1 = {0}, t2 = {0};
    long i = 0;
    for (; i + 4 <= n; i += 4) {
        v4d w, a, b, e;
        LOAD4(w, Wt + i);
        LOAD4(a, J0 + i);
        LOAD4(b, J1 + i);
        LOAD4(e, E + i);
        const v4d wa = a * w, wb = b * w, we = w * e;
        s00 += a * wa;
        s01 += a * wb;
        s02 -= wa;
        s11 += b * wb;
        s12 -= wb;
        s22 += w;
        t0 += a * we;
        t1 += b * we;
        t2 -= we;
    }
    double r00 = 0, r01 = 0, r02 = 0, r11 = 0, r12 = 0, r22 = 0, u0 = 0, u1 = 0, u2 = 0;
    for (; i < n; i++) {
        const double w = Wt[i], a = J0[i], b = J1[i], wa = a * w, wb = b * w, we = w * E[i];
        r00 += a * wa;
        r01 += a * wb;
        r02 -= wa;
        r11 += b * wb;
        r12 -= wb;
        r22 += w;
        u0 += a * we;
        u1 += b * we;
        u2 -= we;
    }
    A[0][0] = SUM4(s00, r00);
    A[0][1] = A[1][0] = SUM4(s01, r01);
    A[0][2] = A[2][0] = SUM4(s02, r02);
    A[1][1] = SUM4(s11, r11);
    A[1][2] = A[2][1] = SUM4(s12, r12);
    A[2][2] = SUM4(s22, r22);
    g[0] = SUM4(t0, u0);
    g[1] = SUM4(t1, u1);
    g[2] = SUM4(t2, u2);
}

/* _fit_circle and _coverage of shaft.py on one slab's points X, Y (n); idx: H x 3 draws in [0, n);
 * work: room for 3 H + 8 n doubles. Writes o[O_*]; SD_BAD_ARG on a draw out of range. */
BODY int fit_circle(const double *X, const double *Y, long n, const int64_t *idx, long H, const double *prm,
                    double *work, double *o)
{
    const double gx = prm[P_GX], gy = prm[P_GY], lo = prm[P_LO], hi = prm[P_HI], maxc = prm[P_MAX_CENTRE];
    const double inlier = prm[P_INLIER], huber = prm[P_HUBER], near_thr = prm[P_NEAR];
    double *hc0 = work, *hc1 = work + H, *hr = work + 2 * H;
    double *Wt = work + 3 * H, *J0 = Wt + n, *J1 = J0 + n, *E = J1 + n, *SX = E + n, *SY = SX + n;
    double *NF = SY + n, *HF = NF + n;
    long m = 0;
    for (long h = 0; h < H; h++) {
        const int64_t ia = idx[3 * h], ib = idx[3 * h + 1], ic = idx[3 * h + 2];
        if (ia < 0 || ia >= n || ib < 0 || ib >= n || ic < 0 || ic >= n)
            return SD_BAD_ARG;
        const double ax = X[ia], ay = Y[ia], bx = X[ib], by = Y[ib], cx = X[ic], cy = Y[ic];
        const double dd = 2 * ((ax * (by - cy) + bx * (cy - ay)) + cx * (ay - by));
        if (fabs(dd) < 1e-12 || isnan(dd))
            continue;
        const double a2 = ax * ax + ay * ay, b2 = bx * bx + by * by, c2 = cx * cx + cy * cy;
        const double ux = ((a2 * (by - cy) + b2 * (cy - ay)) + c2 * (ay - by)) / dd;
        const double uy = ((a2 * (cx - bx) + b2 * (ax - cx)) + c2 * (bx - ax)) / dd;
        const double r = hypot(ax - ux, ay - uy);
        if (r >= lo && r <= hi && hypot(ux - gx, uy - gy) <= maxc) {
            hc0[m] = ux;
            hc1[m] = uy;
            hr[m] = r;
            m++;
        }
    }
    if (m == 0) {
        o[O_STATUS] = ST_NO_CIRCLE;
        return 0;
    }
    /* score every plausible hypothesis on every step-th point; the first with the most inliers */
    const long step = n / 250 > 1 ? n / 250 : 1;
    long ns = 0;
    for (long i = 0; i < n; i += step, ns++) {
        SX[ns] = X[i];
        SY[ns] = Y[i];
    }
    long best = 0, best_count = -1;
    for (long k = 0; k < m; k++) {
        const band_t b = band_make(hr[k], inlier, 0);
        long unsure, count = band_pass(SX, SY, ns, hc0[k], hc1[k], &b, NF, &unsure);
        if (unsure)
            count += band_settle(SX, SY, ns, hc0[k], hc1[k], &b, NF, NULL); /* NumPy's own circles */
        if (count > best_count) {
            best_count = count;
            best = k;
        }
    }
    double c0 = hc0[best], c1 = hc1[best], r = hr[best];
    int undecided = 0;
    /* Gauss-Newton on the geometric residual with Huber weights (IRLS) over the points near the circle */
    for (int it = 0; it < 6; it++) {
        const band_t bn = band_make(r, near_thr, 0), bh = band_make(r, huber, 1);
        long unsure, n_near = irls_pass(X, Y, n, c0, c1, r, huber, &bn, &bh, NF, HF, Wt, J0, J1, E, &unsure);
        if (unsure) { /* the near band first: the Huber band matters only when there are enough points */
            n_near += irls_settle(X, Y, n, c0, c1, r, huber, &bn, &bh, 0, NF, HF, Wt, J0, J1, E, &undecided);
            if (n_near >= 3)
                irls_settle(X, Y, n, c0, c1, r, huber, &bn, &bh, 1, NF, HF, Wt, J0, J1, E, &undecided);
        }
        if (n_near < 3)
            break;
        double A[3][3], g[3], st[3];
        irls_normal(Wt, J0, J1, E, n, A, g);
        g[0] = -g[0];
        g[1] = -g[1];
        g[2] = -g[2];
        if (!(cond1(A) <= 1e6)) { /* also a singular or non-finite matrix */
            undecided = 1;
            break;
        }
        if (!solve3(A, g, st))
            break;
        c0 += st[0];
        c1 += st[1];
        r += st[2];
        const double step = sqrt(st[0] * st[0] + st[1] * st[1] + st[2] * st[2]);
        if (fabs(step - 1e-6) <= SD_EDGE_M)
            undecided = 1;
        if (step < 1e-6)
            break;
    }
    if (undecided) {
        o[O_STATUS] = ST_UNDECIDED;
        return 0;
    }
    /* the inliers of the refined circle and their coverage in 16 bearing sectors */
    const band_t bi = band_make(r, inlier, 0);
    long unsure, n_in = band_pass(X, Y, n, c0, c1, &bi, NF, &unsure);
    if (unsure)
        n_in += band_settle(X, Y, n, c0, c1, &bi, NF, &undecided);
    for (long i = 0; i < n; i++)
        Wt[i] = sector_approx(X[i] - c0, Y[i] - c1);
    long sectors[16] = {0};
    for (long i = 0; i < n; i++)
        if (NF[i] != 0.0)
            sectors[sector_of(Wt[i], X[i] - c0, Y[i] - c1, &undecided)]++;
    if (undecided) {
        o[O_STATUS] = ST_UNDECIDED;
        return 0;
    }
    long covered = 0;
    const long need = n_in / 200 > 2 ? n_in / 200 : 2;
    for (int k = 0; k < 16; k++)
        covered += sectors[k] >= need;
    o[O_STATUS] = ST_FITTED;
    o[O_C0] = c0;
    o[O_C1] = c1;
    o[O_R] = r;
    o[O_N_INLIERS] = (double)n_in;
    o[O_COVERAGE] = n_in ? (double)covered / 16 : 0.0;
    return 0;
}

BODY int fit_slabs_body(const double *pts, long N, const int64_t *slab_of, long n_slabs, long min_points,
                        const int64_t *idx, long n_draw_slabs, long H, const double *prm, double *out)
{
    if (!pts || !slab_of || !prm || !out || N < 0 || n_slabs < 1 || H < 0 || n_draw_slabs < 0 || (n_draw_slabs && !idx))
        return SD_BAD_ARG;
    const size_t nn = (size_t)(N > 0 ? N : 1);
    long *start = calloc((size_t)n_slabs + 1, sizeof(long)), *fill = calloc((size_t)n_slabs, sizeof(long));
    double *X = malloc(sizeof(double) * nn * 2), *work = malloc(sizeof(double) * ((size_t)H * 3 + nn * 8));
    int rc = 0;
    if (!start || !fill || !X || !work) {
        rc = SD_NO_MEMORY;
        goto done;
    }
    double *Y = X + N;
    for (long i = 0; i < N; i++) {
        if (slab_of[i] < 0 || slab_of[i] >= n_slabs) {
            rc = SD_BAD_ARG;
            goto done;
        }
        start[slab_of[i] + 1]++;
    }
    for (long k = 0; k < n_slabs; k++)
        start[k + 1] += start[k];
    for (long i = 0; i < N; i++) { /* each slab's points, in their order in pts */
        const long k = (long)slab_of[i], at = start[k] + fill[k]++;
        X[at] = pts[3 * i];
        Y[at] = pts[3 * i + 1];
    }
    long drawn = 0;
    for (long k = 0; k < n_slabs; k++) {
        double *o = out + k * O_COUNT;
        const long n = start[k + 1] - start[k];
        for (int f = 0; f < O_COUNT; f++)
            o[f] = NAN;
        o[O_STATUS] = ST_FEW;
        o[O_N] = (double)n;
        if (n < min_points || n < 1)
            continue;
        if (drawn >= n_draw_slabs) {
            rc = SD_BAD_ARG;
            goto done;
        }
        rc = fit_circle(X + start[k], Y + start[k], n, idx + drawn * H * 3, H, prm, work, o);
        drawn++;
        if (rc)
            goto done;
    }
    if (drawn != n_draw_slabs)
        rc = SD_BAD_ARG;
done:
    free(start);
    free(fill);
    free(X);
    free(work);
    return rc;
}

#ifdef SD_DISPATCH
AVX2_FN static int fit_slabs_avx2(const double *pts, long N, const int64_t *slab_of, long n_slabs, long min_points,
                                  const int64_t *idx, long n_draw_slabs, long H, const double *prm, double *out)
{
    return fit_slabs_body(pts, N, slab_of, n_slabs, min_points, idx, n_draw_slabs, H, prm, out);
}
#endif

/* Every slab of estimate_shaft: pts (N x 3, map), slab_of (N, in [0, n_slabs)); a slab with at least
 * min_points points is fitted with the next H x 3 draws of idx (in slab order). prm: P_COUNT doubles.
 * out: n_slabs x O_COUNT doubles (status ST_*, points, centre, radius, inliers, coverage).
 * Returns 0, SD_BAD_ARG or SD_NO_MEMORY. */
int sd_shaft_fit_slabs(const double *pts, long N, const int64_t *slab_of, long n_slabs, long min_points,
                       const int64_t *idx, long n_draw_slabs, long H, const double *prm, double *out)
{
#ifdef SD_DISPATCH
    if (sd_avx2())
        return fit_slabs_avx2(pts, N, slab_of, n_slabs, min_points, idx, n_draw_slabs, H, prm, out);
#endif
    return fit_slabs_body(pts, N, slab_of, n_slabs, min_points, idx, n_draw_slabs, H, prm, out);
}

/* ------------------------------------------------------------------------------------------------ */
/* Ladder                                                                                             */
/* ------------------------------------------------------------------------------------------------ */

/* hypot(dx, dy) < t (lt) or > t (!lt), as NumPy decides it, from q = dx² + dy² where certain;
 * *undecided when hypot is within SD_EDGE_M of t */
BODY int cmp_hypot(double dx, double dy, double q, double t, int lt, int *undecided)
{
    if (t > 0) {
        const double t2 = t * t;
        if (q < t2 * (1 - SD_MARGIN))
            return lt;
        if (q > t2 * (1 + SD_MARGIN))
            return !lt;
    } else if (t < 0) {
        return !lt;
    }
    const double h = hypot(dx, dy);
    if (fabs(h - t) <= SD_EDGE_M)
        *undecided = 1;
    return lt ? h < t : h > t;
}

/* The ladder's candidate points of estimate_shaft: a point of a slab whose radius r_slab[k] is finite,
 * at (rx, ry) from the axis line at its height (axis + (z - z_ref) slope), inside when
 * 0.3 r < hypot(rx, ry) < r - inset. Writes rx, ry and r - hypot of the inside points, in order, to
 * out_rx, out_ry, out_inset (room for N each). Returns their number, SD_BAD_ARG, or SD_UNDECIDED when a
 * point is within SD_EDGE_M of either edge (the axis' last bits could tip it). */
long sd_shaft_ladder(const double *pts, long N, const int64_t *slab_of, const double *r_slab, long n_slabs,
                     const double *axis, const double *slope, double z_ref, double inset, double *out_rx,
                     double *out_ry, double *out_inset)
{
    if (!pts || !slab_of || !r_slab || !axis || !slope || !out_rx || !out_ry || !out_inset || N < 0 || n_slabs < 1)
        return SD_BAD_ARG;
    long m = 0;
    int undecided = 0;
    for (long i = 0; i < N; i++) {
        const int64_t k = slab_of[i];
        if (k < 0 || k >= n_slabs)
            return SD_BAD_ARG;
        const double r = r_slab[k];
        if (!isfinite(r))
            continue;
        const double dz = pts[3 * i + 2] - z_ref;
        const double rx = pts[3 * i] - (axis[0] + dz * slope[0]), ry = pts[3 * i + 1] - (axis[1] + dz * slope[1]);
        const double q = rx * rx + ry * ry;
        if (cmp_hypot(rx, ry, q, r - inset, 1, &undecided) && cmp_hypot(rx, ry, q, 0.3 * r, 0, &undecided)) {
            out_rx[m] = rx;
            out_ry[m] = ry;
            out_inset[m] = r - hypot(rx, ry);
            m++;
        }
    }
    return undecided ? SD_UNDECIDED : m;
}
