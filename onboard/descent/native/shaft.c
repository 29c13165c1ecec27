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
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

int sd_abi_version(void) { return 1; }

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
/* an FMA clone (fma() becomes one instruction) chosen at load time where the CPU has it */
#define FMA_FN __attribute__((target_clones("fma", "default")))
#else
#define FMA_FN
#endif

#define SD_PI 3.14159265358979323846 /* math.pi */
#define SD_BAD_ARG (-1)
#define SD_NO_MEMORY (-2)

/* ------------------------------------------------------------------------------------------------ */
/* Wall points                                                                                        */
/* ------------------------------------------------------------------------------------------------ */

/* One row of the strided grid: depth as double, validity, and the point in map. */
static inline void grid_row(const float *drow, long w, long s, const double *xs, double y, const double *T,
                            double dmin, double dmax, double *d, unsigned char *valid, double *P)
{
    for (long j = 0; j < w; j++) {
        const double dj = (double)drow[j * s];
        d[j] = dj;
        valid[j] = isfinite(dj) && dj >= dmin && dj <= dmax;
        const double X = xs[j] * dj, Y = y * dj, Z = dj;
        for (int k = 0; k < 3; k++)
            P[3 * j + k] = fma(Z, T[4 * k + 2], fma(Y, T[4 * k + 1], X * T[4 * k])) + T[4 * k + 3];
    }
}

/* The grid points (every s-th pixel) of a depth image that lie on vertical surfaces, in map.
 *
 * depth: H x W float32 rows of row_stride elements. K: fx, fy, cx, cy. T: T_map_optical, 4x4 row-major.
 * out: room for (h - 2) * (w - 2) points (x, y, z), h = ceil(H / s), w = ceil(W / s), in the grid's
 * row-major order. *n_surface: the interior points with a valid normal (any direction).
 * Returns the number of points written, or SD_BAD_ARG / SD_NO_MEMORY. */
FMA_FN long sd_shaft_wall_points(const float *depth, long H, long W, long row_stride, long s, double fx, double fy,
                                 double cx, double cy, const double *T, double dmin, double dmax, double max_nz,
                                 double *out, long *n_surface)
{
    if (!depth || !T || !out || !n_surface || H < 1 || W < 1 || s < 1 || row_stride < W)
        return SD_BAD_ARG;
    *n_surface = 0;
    const long h = (H + s - 1) / s, w = (W + s - 1) / s;
    if (h < 3 || w < 3)
        return 0;
    double *buf = malloc(sizeof(double) * (size_t)w * 13);
    unsigned char *vbuf = malloc((size_t)w * 3);
    if (!buf || !vbuf) {
        free(buf);
        free(vbuf);
        return SD_NO_MEMORY;
    }
    double *xs = buf, *P[3], *d[3];
    unsigned char *v[3];
    for (int q = 0; q < 3; q++) {
        P[q] = buf + w + (size_t)q * 3 * w;
        d[q] = buf + 10 * w + (size_t)q * w;
        v[q] = vbuf + (size_t)q * w;
    }
    for (long j = 0; j < w; j++)
        xs[j] = ((double)(j * s) - cx) / fx;
    for (long i = 0; i < 2; i++)
        grid_row(depth + i * s * row_stride, w, s, xs, ((double)(i * s) - cy) / fy, T, dmin, dmax, d[i], v[i], P[i]);
    long n = 0, ns = 0;
    for (long i = 1; i + 1 < h; i++) {
        const int a = (int)((i - 1) % 3), b = (int)(i % 3), c = (int)((i + 1) % 3);
        grid_row(depth + (i + 1) * s * row_stride, w, s, xs, ((double)((i + 1) * s) - cy) / fy, T, dmin, dmax,
                 d[c], v[c], P[c]);
        const double *Pu = P[a], *Pc = P[b], *Pd = P[c], *du_ = d[a], *dc_ = d[b], *dd_ = d[c];
        const unsigned char *vu = v[a], *vc = v[b], *vd = v[c];
        for (long j = 1; j + 1 < w; j++) {
            if (!(vc[j] && vc[j + 1] && vc[j - 1] && vd[j] && vu[j]))
                continue;
            const double dc = dc_[j], lim = 0.15 * dc;
            if (!(fabs(dc_[j + 1] - dc_[j - 1]) < lim) || !(fabs(dd_[j] - du_[j]) < lim))
                continue;
            /* np.cross(du, dv) and np.linalg.norm of it, in NumPy's order */
            const double a0 = Pc[3 * j + 3] - Pc[3 * j - 3], a1 = Pc[3 * j + 4] - Pc[3 * j - 2],
                         a2 = Pc[3 * j + 5] - Pc[3 * j - 1];
            const double b0 = Pd[3 * j] - Pu[3 * j], b1 = Pd[3 * j + 1] - Pu[3 * j + 1], b2 = Pd[3 * j + 2] - Pu[3 * j + 2];
            const double n0 = a1 * b2 - a2 * b1, n1 = a2 * b0 - a0 * b2, n2 = a0 * b1 - a1 * b0;
            const double nn = sqrt((n0 * n0 + n1 * n1) + n2 * n2);
            if (!(nn > 1e-12))
                continue;
            ns++;
            if (fabs(n2) < max_nz * nn) {
                out[3 * n] = Pc[3 * j];
                out[3 * n + 1] = Pc[3 * j + 1];
                out[3 * n + 2] = Pc[3 * j + 2];
                n++;
            }
        }
    }
    free(buf);
    free(vbuf);
    *n_surface = ns;
    return n;
}

/* ------------------------------------------------------------------------------------------------ */
/* Exact threshold decisions on hypot from squared distances                                          */
/* ------------------------------------------------------------------------------------------------ */

/* NumPy decides fabs(hypot(dx, dy) - r) < thr (or <=). hypot is within an ulp of H = sqrt(dx² + dy²)
 * and q = dx*dx + dy*dy within three ulps of H²: where q is farther than a relative 1e-9 from the band's
 * squared edges the decision is the same for every value in those error bounds; in between, hypot() is
 * evaluated. */
#define SD_MARGIN 1e-9

typedef struct {
    double lo_out, lo_in, hi_in, hi_out; /* q < lo_out or q > hi_out: out; lo_in < q < hi_in: in */
    double r, thr;
    int le; /* "<=" rather than "<" */
} band_t;

static band_t band_make(double r, double thr, int le)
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

static inline int band_exact(const band_t *b, double dx, double dy)
{
    const double ae = fabs(hypot(dx, dy) - b->r);
    return b->le ? ae <= b->thr : ae < b->thr;
}

/* 1 when the point (dx, dy) from the centre is in the band, 0 when not, as NumPy decides it. */
static inline int band_test(const band_t *b, double dx, double dy, double q)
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
enum { ST_FEW = 0, ST_NO_CIRCLE = 1, ST_FITTED = 2 };

/* atan(t) for 0 <= t <= 1, Abramowitz & Stegun 4.4.47 (|error| <= 1e-5) */
static inline double atan_unit(double t)
{
    const double t2 = t * t;
    return t * (0.9998660 + t2 * (-0.3302995 + t2 * (0.1801410 + t2 * (-0.0851330 + t2 * 0.0208351))));
}

/* NumPy's bearing sector: floor((arctan2(dy, dx) + pi) / (2 pi) * 16) % 16 */
static inline long sector_exact(double dx, double dy)
{
    return (long)floor((atan2(dy, dx) + SD_PI) / (2 * SD_PI) * 16) % 16;
}

static inline long sector_of(double dx, double dy)
{
    const double ax = fabs(dx), ay = fabs(dy);
    if (ax > 0 && ay > 0 && isfinite(ax) && isfinite(ay)) {
        double a = ax >= ay ? atan_unit(ay / ax) : SD_PI / 2 - atan_unit(ax / ay);
        if (dx < 0)
            a = SD_PI - a;
        if (dy < 0)
            a = -a;
        const double v = (a + SD_PI) / (2 * SD_PI) * 16;
        const double k = floor(v), f = v - k;
        /* 1e-5 rad is 2.6e-5 of a sector's width of 16/(2 pi) per rad; the margin is ten times that */
        if (f > 2.5e-4 && f < 1 - 2.5e-4)
            return (long)k % 16;
    }
    return sector_exact(dx, dy);
}

/* 3x3 A x = b by Gaussian elimination with partial pivoting; 0 when a pivot is exactly zero */
static int solve3(double A[3][3], double b[3], double x[3])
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

/* _fit_circle and _coverage of shaft.py on one slab's points X, Y (n); idx: H x 3 draws in [0, n);
 * work: room for 3 H doubles. Writes o[O_*]; SD_BAD_ARG on a draw out of range. */
static int fit_circle(const double *X, const double *Y, long n, const int64_t *idx, long H, const double *prm,
                      double *work, double *o)
{
    const double gx = prm[P_GX], gy = prm[P_GY], lo = prm[P_LO], hi = prm[P_HI], maxc = prm[P_MAX_CENTRE];
    const double inlier = prm[P_INLIER], huber = prm[P_HUBER], near_thr = prm[P_NEAR];
    double *hc0 = work, *hc1 = work + H, *hr = work + 2 * H;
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
    long best = 0, best_count = -1;
    for (long k = 0; k < m; k++) {
        const band_t b = band_make(hr[k], inlier, 0);
        const double c0 = hc0[k], c1 = hc1[k];
        long count = 0;
        for (long i = 0; i < n; i += step) {
            const double dx = X[i] - c0, dy = Y[i] - c1;
            count += band_test(&b, dx, dy, dx * dx + dy * dy);
        }
        if (count > best_count) {
            best_count = count;
            best = k;
        }
    }
    double c0 = hc0[best], c1 = hc1[best], r = hr[best];
    /* Gauss-Newton on the geometric residual with Huber weights (IRLS) over the points near the circle */
    for (int it = 0; it < 6; it++) {
        const band_t bn = band_make(r, near_thr, 0), bh = band_make(r, huber, 1);
        double A00 = 0, A01 = 0, A02 = 0, A11 = 0, A12 = 0, A22 = 0, g0 = 0, g1 = 0, g2 = 0;
        long n_near = 0;
        for (long i = 0; i < n; i++) {
            const double dx = X[i] - c0, dy = Y[i] - c1, q = dx * dx + dy * dy;
            if (!band_test(&bn, dx, dy, q))
                continue;
            n_near++;
            const double dist = sqrt(q), e = dist - r, ae = fabs(e);
            const double wgt = band_test(&bh, dx, dy, q) ? 1.0 : huber / (ae > 1e-12 ? ae : 1e-12);
            const double safe = dist > 1e-9 ? dist : 1e-9;
            const double j0 = -dx / safe, j1 = -dy / safe;
            const double w0 = j0 * wgt, w1 = j1 * wgt, we = wgt * e;
            A00 += j0 * w0;
            A01 += j0 * w1;
            A02 -= w0;
            A11 += j1 * w1;
            A12 -= w1;
            A22 += wgt;
            g0 += j0 * we;
            g1 += j1 * we;
            g2 -= we;
        }
        if (n_near < 3)
            break;
        double A[3][3] = {{A00, A01, A02}, {A01, A11, A12}, {A02, A12, A22}}, rhs[3] = {-g0, -g1, -g2}, st[3];
        if (!solve3(A, rhs, st))
            break;
        c0 += st[0];
        c1 += st[1];
        r += st[2];
        if (sqrt(st[0] * st[0] + st[1] * st[1] + st[2] * st[2]) < 1e-6)
            break;
    }
    /* the inliers of the refined circle and their coverage in 16 bearing sectors */
    const band_t bi = band_make(r, inlier, 0);
    long n_in = 0, sectors[16] = {0};
    for (long i = 0; i < n; i++) {
        const double dx = X[i] - c0, dy = Y[i] - c1;
        if (band_test(&bi, dx, dy, dx * dx + dy * dy)) {
            n_in++;
            sectors[sector_of(dx, dy)]++;
        }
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

/* Every slab of estimate_shaft: pts (N x 3, map), slab_of (N, in [0, n_slabs)); a slab with at least
 * min_points points is fitted with the next H x 3 draws of idx (in slab order). prm: P_COUNT doubles.
 * out: n_slabs x O_COUNT doubles (status ST_*, points, centre, radius, inliers, coverage).
 * Returns 0, SD_BAD_ARG or SD_NO_MEMORY. */
int sd_shaft_fit_slabs(const double *pts, long N, const int64_t *slab_of, long n_slabs, long min_points,
                       const int64_t *idx, long n_draw_slabs, long H, const double *prm, double *out)
{
    if (!pts || !slab_of || !prm || !out || N < 0 || n_slabs < 1 || H < 0 || n_draw_slabs < 0 || (n_draw_slabs && !idx))
        return SD_BAD_ARG;
    long *start = calloc((size_t)n_slabs + 1, sizeof(long)), *fill = calloc((size_t)n_slabs, sizeof(long));
    double *X = malloc(sizeof(double) * (size_t)(N > 0 ? N : 1) * 2), *work = malloc(sizeof(double) * (size_t)(H > 0 ? H : 1) * 3);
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

/* ------------------------------------------------------------------------------------------------ */
/* Ladder                                                                                             */
/* ------------------------------------------------------------------------------------------------ */

/* hypot(dx, dy) < t (lt) or > t (!lt), as NumPy decides it, from q = dx² + dy² where certain */
static inline int cmp_hypot(double dx, double dy, double q, double t, int lt)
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
    return lt ? h < t : h > t;
}

/* The ladder's candidate points of estimate_shaft: a point of a slab whose radius r_slab[k] is finite,
 * at (rx, ry) from the axis line at its height (axis + (z - z_ref) slope), inside when
 * 0.3 r < hypot(rx, ry) < r - inset. Writes rx, ry and r - hypot of the inside points, in order, to
 * out_rx, out_ry, out_inset (room for N each). Returns their number or SD_BAD_ARG. */
long sd_shaft_ladder(const double *pts, long N, const int64_t *slab_of, const double *r_slab, long n_slabs,
                     const double *axis, const double *slope, double z_ref, double inset, double *out_rx,
                     double *out_ry, double *out_inset)
{
    if (!pts || !slab_of || !r_slab || !axis || !slope || !out_rx || !out_ry || !out_inset || N < 0 || n_slabs < 1)
        return SD_BAD_ARG;
    long m = 0;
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
        if (cmp_hypot(rx, ry, q, r - inset, 1) && cmp_hypot(rx, ry, q, 0.3 * r, 0)) {
            out_rx[m] = rx;
            out_ry[m] = ry;
            out_inset[m] = r - hypot(rx, ry);
            m++;
        }
    }
    return m;
}
