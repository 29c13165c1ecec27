/* Hot loops of the simulator's renderers (sim/cameras.py), loaded with ctypes (see
 * sewerdrone/native.py). No Python API is used.
 *
 * The Python wrappers in sim/cameras.py check every array's dtype, shape and contiguity and every
 * index before calling; these functions trust the sizes they are given and never read or write
 * outside them (texture taps are bounds-checked, indices into ray arrays are checked again here).
 *
 * Geometry mirrors sim/world.py (World.cast_rays_xyz, _cast_shaft_xyz, _solve_wall, _cast_ladder)
 * ray by ray, in double precision; the shading mirrors sim/cameras.py (_shade_shaft) and the
 * ground sampling mirrors cv2.remap's INTER_LINEAR fixed-point arithmetic (1/32 pixel positions,
 * 15-bit weights), so the native and the NumPy/OpenCV images agree.
 *
 * A shaft is described by SD_SH doubles (see the SH_* offsets) and its wall segments by rows of
 * four doubles (depth_top, depth_bottom, A, B: radius A + B z) in a shared segment array.
 */
#include <math.h>
#include <stdlib.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

int sd_abi_version(void) { return 1; }

/* Row loops that vectorise: comparisons may not trap (so that selects become blends) and, with
 * GCC on x86-64, an AVX2 clone is chosen at load time where the CPU has it (SSE2 otherwise). */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define VEC_FN __attribute__((optimize("no-trapping-math", "no-math-errno"), target_clones("avx2", "default")))
#elif defined(__GNUC__) && !defined(__clang__)
#define VEC_FN __attribute__((optimize("no-trapping-math", "no-math-errno")))
#else
#define VEC_FN
#endif

/* The ray casters' entry points: an AVX2 clone too (VEX code, roundsd for floor, sqrt inline), with
 * the geometry inlined into each clone. The same double-precision operations (no FMA contraction in
 * ISO C mode), so the same results. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define RAY_FN __attribute__((optimize("no-trapping-math", "no-math-errno"), target_clones("avx2", "default"), flatten))
#else
#define RAY_FN
#endif

enum {
    SH_CX, SH_CY, SH_DEPTH, SH_WATER, SH_ROPEN, SH_RMIN, SH_RMAX, SH_RFLOOR,
    SH_HAS_LADDER, SH_LAD_L, SH_LAD_HW, SH_LAD_UX, SH_LAD_UY, SH_SEG_OFF, SH_SEG_N, SH_SPARE,
    SD_SH
};

int sd_shaft_stride(void) { return SD_SH; }

enum { S_NONE = 0, S_GROUND = 1, S_WALL = 2, S_LADDER = 3, S_FLOOR = 4 };

#define EPS_T 1e-6
#define EPS_DOWN 1e-9

typedef struct {
    const double *h;    /* SD_SH values */
    const double *seg;  /* n rows of 4 */
    int nseg;
} shaft_t;

static int make_shaft(shaft_t *s, const double *sh, int i, const double *segs, int nseg_total) {
    s->h = sh + (size_t)i * SD_SH;
    int off = (int)s->h[SH_SEG_OFF], n = (int)s->h[SH_SEG_N];
    if (off < 0 || n < 1 || off + n > nseg_total) return -1;
    s->seg = segs + (size_t)off * 4;
    s->nseg = n;
    return 0;
}

static double wall_radius_at_z(const shaft_t *s, double z) {
    const double *g = s->seg;
    double r;
    if (g[3] != 0.0) {
        double zc = z < -g[1] ? -g[1] : (z > -g[0] ? -g[0] : z);
        r = g[2] + g[3] * zc;
    } else {
        r = g[2];
    }
    for (int k = 1; k < s->nseg; k++) {
        g = s->seg + 4 * k;
        if (z < -g[0]) {
            if (g[3] == 0.0) {
                r = g[2];
            } else {
                double zc = z < -g[1] ? -g[1] : (z > -g[0] ? -g[0] : z);
                r = g[2] + g[3] * zc;
            }
        }
    }
    return r;
}

/* Whether no ray from height oz going down (down != 0) or up (up != 0) can hit the wall or the ladder
 * of the segment between depths d_top and d_bot: a hit needs t > EPS_T and
 * -d_bot - 1e-6 <= oz + t dz <= -d_top + 1e-6, and oz + t dz (rounded) is <= oz going down, >= oz
 * going up. Skipping such a segment leaves every result as it was, bit for bit. */
static inline int seg_out_of_reach(int down, int up, double oz, double d_top, double d_bot) {
    return (down && -d_bot - 1e-6 > oz) || (up && -d_top + 1e-6 < oz);
}

/* The segments [*k0, *k1) of s that rays from height oz going down or up may hit (the segments run
 * from the street down: those out of reach are a prefix going down, a suffix going up). */
static inline void seg_reach(const shaft_t *s, int down, int up, double oz, int *k0, int *k1) {
    int a = 0, b = s->nseg;
    while (a < b && seg_out_of_reach(down, up, oz, s->seg[4 * a], s->seg[4 * a + 1])) a++;
    while (b > a && seg_out_of_reach(down, up, oz, s->seg[4 * (b - 1)], s->seg[4 * (b - 1) + 1])) b--;
    *k0 = a;
    *k1 = b;
}

/* First hit of the unit ray (dx, dy, dz) from (ox, oy, oz) (relative to the axis) with the inside
 * of the shaft: wall, water surface, ladder. *t = INFINITY and code S_NONE when nothing. */
static void cast_shaft(const shaft_t *s, double ox, double oy, double oz, double dx, double dy, double dz,
                       double *t_out, int *code_out) {
    const double *h = s->h;
    double t_best = INFINITY;
    int code = S_NONE;
    double dxy2 = dx * dx + dy * dy, odotd = ox * dx + oy * dy, oo = ox * ox + oy * oy;
    /* wall: |p_xy| = A + B z per segment */
    double t_wall = INFINITY;
    for (int k = 0; k < s->nseg; k++) {
        const double *g = s->seg + 4 * k;
        double d_top = g[0], d_bot = g[1], A = g[2], B = g[3];
        if (seg_out_of_reach(dz < 0, dz > 0, oz, d_top, d_bot)) continue;
        double e = A + B * oz, qc = oo - e * e, qa, qb;
        if (B == 0.0) {
            qa = dxy2;
            qb = 2.0 * odotd;
        } else {
            qa = dxy2 - (B * B) * (dz * dz);
            qb = 2.0 * odotd - (2.0 * B * e) * dz;
        }
        double disc = qb * qb - (4.0 * qc) * qa;
        if (disc < 0 || qa == 0.0) continue;
        double sq = sqrt(disc), inv = 0.5 / qa;
        for (int r = 0; r < 2; r++) {
            if (r == 0 && B == 0.0 && qc < 0) continue; /* inside a cylinder: only the '+' root */
            double t = r == 0 ? (-sq - qb) * inv : (sq - qb) * inv;
            double z = oz + t * dz;
            if (t > EPS_T && z <= -d_top + 1e-6 && z >= -d_bot - 1e-6 && t < t_wall && (B == 0.0 || A + B * z >= 0))
                t_wall = t;
        }
    }
    if (t_wall < t_best) {
        t_best = t_wall;
        code = S_WALL;
    }
    /* water surface on the floor */
    if (dz != 0.0) {
        double zf = -h[SH_DEPTH] + h[SH_WATER];
        double tf = (zf - oz) / dz;
        double fx = ox + tf * dx, fy = oy + tf * dy, rf = h[SH_RFLOOR];
        if (tf > EPS_T && fx * fx + fy * fy <= rf * rf && tf < t_best) {
            t_best = tf;
            code = S_FLOOR;
        }
    }
    if (h[SH_HAS_LADDER] != 0.0) {
        double L = h[SH_LAD_L], hw = h[SH_LAD_HW], ux = h[SH_LAD_UX], uy = h[SH_LAD_UY];
        double o_rho = ox * ux + oy * uy, o_tau = -ox * uy + oy * ux;
        double d_rho = dx * ux + dy * uy, d_tau = dy * ux - dx * uy;
        double t_end = t_best < 50.0 ? t_best : 50.0;
        double rho_end = o_rho + t_end * d_rho, tau_end = o_tau + t_end * d_tau;
        double r_in = h[SH_RMIN] - L;
        int cand = (o_rho >= r_in - 1e-6) || (rho_end >= r_in - 1e-6);
        if (o_tau > hw) cand = cand && tau_end <= hw;
        else if (o_tau < -hw) cand = cand && tau_end >= -hw;
        if (cand) {
            double t_lad = INFINITY;
            for (int k = 0; k < s->nseg; k++) {
                const double *g = s->seg + 4 * k;
                double d_top = g[0], d_bot = g[1], A = g[2], B = g[3];
                if (seg_out_of_reach(dz < 0, dz > 0, oz, d_top, d_bot)) continue;
                double den = d_rho - B * dz;
                if (den == 0.0) continue;
                double t_in = (A + B * oz - L - o_rho) / den;
                double z = oz + t_in * dz, tau = o_tau + t_in * d_tau;
                if (t_in > EPS_T && z <= -d_top + 1e-6 && z >= -d_bot - 1e-6 && fabs(tau) <= hw && t_in < t_lad)
                    t_lad = t_in;
            }
            if (d_tau != 0.0) {
                for (int k = 0; k < 2; k++) {
                    double side = k == 0 ? -hw : hw;
                    double ts = (side - o_tau) / d_tau;
                    double z = oz + ts * dz, rho = o_rho + ts * d_rho;
                    if (!(ts > EPS_T && z <= 0 && z >= -h[SH_DEPTH] && ts < t_lad)) continue;
                    double rw = wall_radius_at_z(s, z);
                    if (rho >= rw - L && rho * rho + side * side <= rw * rw) t_lad = ts;
                }
            }
            if (oz > 0 && dz != 0.0) {
                double tt = -oz / dz;
                double rho = o_rho + tt * d_rho, tau = o_tau + tt * d_tau;
                if (tt > EPS_T && rho >= h[SH_ROPEN] - L && fabs(tau) <= hw && tt < t_lad) t_lad = tt;
            }
            if (t_lad < t_best) {
                t_best = t_lad;
                code = S_LADDER;
            }
        }
    }
    *t_out = t_best;
    *code_out = code;
}

/* cast_shaft for many rays from one origin: four at a time in AVX2 registers where the CPU has it
 * (the same double operations in the same order, the branches as masks: the same t and codes),
 * else (or SD_RENDER_PORTABLE) ray by ray. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define HAVE_AVX2_CAST 1
#include <immintrin.h>

__attribute__((target("avx2"))) static __m256d wall_radius_at_z4(const shaft_t *s, __m256d z) {
    const double *g = s->seg;
    __m256d r;
    if (g[3] != 0.0) {
        const __m256d lo = _mm256_set1_pd(-g[1]), hi = _mm256_set1_pd(-g[0]);
        /* z < -g1 ? -g1 : (z > -g0 ? -g0 : z) */
        __m256d zc = _mm256_blendv_pd(z, hi, _mm256_cmp_pd(z, hi, _CMP_GT_OQ));
        zc = _mm256_blendv_pd(zc, lo, _mm256_cmp_pd(z, lo, _CMP_LT_OQ));
        r = _mm256_add_pd(_mm256_set1_pd(g[2]), _mm256_mul_pd(_mm256_set1_pd(g[3]), zc));
    } else {
        r = _mm256_set1_pd(g[2]);
    }
    for (int k = 1; k < s->nseg; k++) {
        g = s->seg + 4 * k;
        const __m256d hi = _mm256_set1_pd(-g[0]), below = _mm256_cmp_pd(z, hi, _CMP_LT_OQ);
        __m256d rk;
        if (g[3] == 0.0) {
            rk = _mm256_set1_pd(g[2]);
        } else {
            const __m256d lo = _mm256_set1_pd(-g[1]);
            __m256d zc = _mm256_blendv_pd(z, hi, _mm256_cmp_pd(z, hi, _CMP_GT_OQ));
            zc = _mm256_blendv_pd(zc, lo, _mm256_cmp_pd(z, lo, _CMP_LT_OQ));
            rk = _mm256_add_pd(_mm256_set1_pd(g[2]), _mm256_mul_pd(_mm256_set1_pd(g[3]), zc));
        }
        r = _mm256_blendv_pd(r, rk, below);
    }
    return r;
}

#define V1(x) _mm256_set1_pd(x)
#define VAND _mm256_and_pd
#define VCMP _mm256_cmp_pd

/* reach: the segment ranges [k0, k1) of rays going down (reach[0], reach[1]) and up (reach[2], reach[3]),
 * from seg_reach (computed once per block of rays). */
__attribute__((target("avx2"))) static void cast_shaft4(const shaft_t *s, double ox, double oy, double oz, __m256d dx, __m256d dy, __m256d dz,
                                                         const int *reach, __m256d *t_out, __m256d *code_out) {
    const double *h = s->h;
    const __m256d inf = V1(INFINITY), eps_t = V1(EPS_T), sign = V1(-0.0);
    __m256d t_best = inf, code = V1((double)S_NONE);
    const __m256d dxy2 = _mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy));
    const __m256d odotd = _mm256_add_pd(_mm256_mul_pd(V1(ox), dx), _mm256_mul_pd(V1(oy), dy));
    const double oo = ox * ox + oy * oy;
    const __m256d voz = V1(oz);
    /* all four rays going down (or up): segments beyond their reach are skipped (seg_out_of_reach) */
    int k0 = 0, k1 = s->nseg;
    if (_mm256_movemask_pd(VCMP(dz, _mm256_setzero_pd(), _CMP_LT_OQ)) == 15) {
        k0 = reach[0];
        k1 = reach[1];
    } else if (_mm256_movemask_pd(VCMP(dz, _mm256_setzero_pd(), _CMP_GT_OQ)) == 15) {
        k0 = reach[2];
        k1 = reach[3];
    }
    __m256d t_wall = inf;
    for (int k = k0; k < k1; k++) {
        const double *g = s->seg + 4 * k;
        const double d_top = g[0], d_bot = g[1], A = g[2], B = g[3];
        const double e = A + B * oz, qc = oo - e * e;
        __m256d qa, qb;
        if (B == 0.0) {
            qa = dxy2;
            qb = _mm256_mul_pd(V1(2.0), odotd);
        } else {
            qa = _mm256_sub_pd(dxy2, _mm256_mul_pd(V1(B * B), _mm256_mul_pd(dz, dz)));
            qb = _mm256_sub_pd(_mm256_mul_pd(V1(2.0), odotd), _mm256_mul_pd(V1(2.0 * B * e), dz));
        }
        const __m256d disc = _mm256_sub_pd(_mm256_mul_pd(qb, qb), _mm256_mul_pd(V1(4.0 * qc), qa));
        /* !(disc < 0 || qa == 0) */
        const __m256d ok = _mm256_andnot_pd(_mm256_or_pd(VCMP(disc, _mm256_setzero_pd(), _CMP_LT_OQ), VCMP(qa, _mm256_setzero_pd(), _CMP_EQ_OQ)),
                                            _mm256_castsi256_pd(_mm256_set1_epi64x(-1)));
        const __m256d sq = _mm256_sqrt_pd(disc), inv = _mm256_div_pd(V1(0.5), qa);
        const __m256d ztop = V1(-d_top + 1e-6), zbot = V1(-d_bot - 1e-6);
        for (int r = 0; r < 2; r++) {
            if (r == 0 && B == 0.0 && qc < 0) continue; /* inside a cylinder: only the '+' root */
            const __m256d t = r == 0 ? _mm256_mul_pd(_mm256_sub_pd(_mm256_xor_pd(sq, sign), qb), inv) : _mm256_mul_pd(_mm256_sub_pd(sq, qb), inv);
            const __m256d z = _mm256_add_pd(voz, _mm256_mul_pd(t, dz));
            __m256d c = VAND(ok, VAND(VCMP(t, eps_t, _CMP_GT_OQ), VAND(VCMP(z, ztop, _CMP_LE_OQ), VAND(VCMP(z, zbot, _CMP_GE_OQ), VCMP(t, t_wall, _CMP_LT_OQ)))));
            if (B != 0.0) c = VAND(c, VCMP(_mm256_add_pd(V1(A), _mm256_mul_pd(V1(B), z)), _mm256_setzero_pd(), _CMP_GE_OQ));
            t_wall = _mm256_blendv_pd(t_wall, t, c);
        }
    }
    {
        const __m256d c = VCMP(t_wall, t_best, _CMP_LT_OQ);
        t_best = _mm256_blendv_pd(t_best, t_wall, c);
        code = _mm256_blendv_pd(code, V1((double)S_WALL), c);
    }
    /* water surface on the floor */
    {
        const double zf = -h[SH_DEPTH] + h[SH_WATER], rf = h[SH_RFLOOR];
        const __m256d tf = _mm256_div_pd(_mm256_sub_pd(V1(zf), voz), dz);
        const __m256d fx = _mm256_add_pd(V1(ox), _mm256_mul_pd(tf, dx)), fy = _mm256_add_pd(V1(oy), _mm256_mul_pd(tf, dy));
        const __m256d r2 = _mm256_add_pd(_mm256_mul_pd(fx, fx), _mm256_mul_pd(fy, fy));
        const __m256d c = VAND(VCMP(dz, _mm256_setzero_pd(), _CMP_NEQ_UQ),
                               VAND(VCMP(tf, eps_t, _CMP_GT_OQ), VAND(VCMP(r2, V1(rf * rf), _CMP_LE_OQ), VCMP(tf, t_best, _CMP_LT_OQ))));
        t_best = _mm256_blendv_pd(t_best, tf, c);
        code = _mm256_blendv_pd(code, V1((double)S_FLOOR), c);
    }
    if (h[SH_HAS_LADDER] != 0.0) {
        const double L = h[SH_LAD_L], hw = h[SH_LAD_HW], ux = h[SH_LAD_UX], uy = h[SH_LAD_UY];
        const double o_rho = ox * ux + oy * uy, o_tau = -ox * uy + oy * ux;
        const __m256d d_rho = _mm256_add_pd(_mm256_mul_pd(dx, V1(ux)), _mm256_mul_pd(dy, V1(uy)));
        const __m256d d_tau = _mm256_sub_pd(_mm256_mul_pd(dy, V1(ux)), _mm256_mul_pd(dx, V1(uy)));
        const __m256d t_end = _mm256_blendv_pd(V1(50.0), t_best, VCMP(t_best, V1(50.0), _CMP_LT_OQ));
        const __m256d rho_end = _mm256_add_pd(V1(o_rho), _mm256_mul_pd(t_end, d_rho));
        const __m256d tau_end = _mm256_add_pd(V1(o_tau), _mm256_mul_pd(t_end, d_tau));
        const double r_in = h[SH_RMIN] - L;
        __m256d cand = (o_rho >= r_in - 1e-6) ? _mm256_castsi256_pd(_mm256_set1_epi64x(-1)) : VCMP(rho_end, V1(r_in - 1e-6), _CMP_GE_OQ);
        if (o_tau > hw) cand = VAND(cand, VCMP(tau_end, V1(hw), _CMP_LE_OQ));
        else if (o_tau < -hw) cand = VAND(cand, VCMP(tau_end, V1(-hw), _CMP_GE_OQ));
        if (_mm256_movemask_pd(cand)) {
            __m256d t_lad = inf;
            for (int k = k0; k < k1; k++) {
                const double *g = s->seg + 4 * k;
                const double d_top = g[0], d_bot = g[1], A = g[2], B = g[3];
                const __m256d den = _mm256_sub_pd(d_rho, _mm256_mul_pd(V1(B), dz));
                const __m256d t_in = _mm256_div_pd(V1(A + B * oz - L - o_rho), den);
                const __m256d z = _mm256_add_pd(voz, _mm256_mul_pd(t_in, dz)), tau = _mm256_add_pd(V1(o_tau), _mm256_mul_pd(t_in, d_tau));
                const __m256d c = VAND(VCMP(den, _mm256_setzero_pd(), _CMP_NEQ_UQ),
                                       VAND(VCMP(t_in, eps_t, _CMP_GT_OQ),
                                            VAND(VCMP(z, V1(-d_top + 1e-6), _CMP_LE_OQ),
                                                 VAND(VCMP(z, V1(-d_bot - 1e-6), _CMP_GE_OQ),
                                                      VAND(VCMP(_mm256_andnot_pd(sign, tau), V1(hw), _CMP_LE_OQ), VCMP(t_in, t_lad, _CMP_LT_OQ))))));
                t_lad = _mm256_blendv_pd(t_lad, t_in, c);
            }
            const __m256d dtau_ok = VCMP(d_tau, _mm256_setzero_pd(), _CMP_NEQ_UQ);
            if (_mm256_movemask_pd(dtau_ok)) {
                for (int k = 0; k < 2; k++) {
                    const double side = k == 0 ? -hw : hw;
                    const __m256d ts = _mm256_div_pd(V1(side - o_tau), d_tau);
                    const __m256d z = _mm256_add_pd(voz, _mm256_mul_pd(ts, dz)), rho = _mm256_add_pd(V1(o_rho), _mm256_mul_pd(ts, d_rho));
                    const __m256d c1 = VAND(dtau_ok, VAND(VCMP(ts, eps_t, _CMP_GT_OQ),
                                                          VAND(VCMP(z, _mm256_setzero_pd(), _CMP_LE_OQ),
                                                               VAND(VCMP(z, V1(-h[SH_DEPTH]), _CMP_GE_OQ), VCMP(ts, t_lad, _CMP_LT_OQ)))));
                    if (!_mm256_movemask_pd(c1)) continue;
                    const __m256d rw = wall_radius_at_z4(s, z);
                    const __m256d c2 = VAND(VCMP(rho, _mm256_sub_pd(rw, V1(L)), _CMP_GE_OQ),
                                            VCMP(_mm256_add_pd(_mm256_mul_pd(rho, rho), V1(side * side)), _mm256_mul_pd(rw, rw), _CMP_LE_OQ));
                    t_lad = _mm256_blendv_pd(t_lad, ts, VAND(c1, c2));
                }
            }
            if (oz > 0) {
                const __m256d tt = _mm256_div_pd(V1(-oz), dz);
                const __m256d rho = _mm256_add_pd(V1(o_rho), _mm256_mul_pd(tt, d_rho)), tau = _mm256_add_pd(V1(o_tau), _mm256_mul_pd(tt, d_tau));
                const __m256d c = VAND(VCMP(dz, _mm256_setzero_pd(), _CMP_NEQ_UQ),
                                       VAND(VCMP(tt, eps_t, _CMP_GT_OQ),
                                            VAND(VCMP(rho, V1(h[SH_ROPEN] - L), _CMP_GE_OQ),
                                                 VAND(VCMP(_mm256_andnot_pd(sign, tau), V1(hw), _CMP_LE_OQ), VCMP(tt, t_lad, _CMP_LT_OQ)))));
                t_lad = _mm256_blendv_pd(t_lad, tt, c);
            }
            const __m256d c = VAND(cand, VCMP(t_lad, t_best, _CMP_LT_OQ));
            t_best = _mm256_blendv_pd(t_best, t_lad, c);
            code = _mm256_blendv_pd(code, V1((double)S_LADDER), c);
        }
    }
    *t_out = t_best;
    *code_out = code;
}
#undef V1
#undef VAND
#undef VCMP

__attribute__((target("avx2"))) static void cast_shaft_block_avx2(const shaft_t *s, double ox, double oy, double oz, const double *dx,
                                                                    const double *dy, const double *dz, int n, double *t, int *code) {
    int j = 0, reach[4];
    seg_reach(s, 1, 0, oz, &reach[0], &reach[1]);
    seg_reach(s, 0, 1, oz, &reach[2], &reach[3]);
    for (; j + 4 <= n; j += 4) {
        __m256d tv, cv;
        cast_shaft4(s, ox, oy, oz, _mm256_loadu_pd(dx + j), _mm256_loadu_pd(dy + j), _mm256_loadu_pd(dz + j), reach, &tv, &cv);
        _mm256_storeu_pd(t + j, tv);
        _mm_storeu_si128((__m128i *)(code + j), _mm256_cvttpd_epi32(cv));
    }
    for (; j < n; j++) cast_shaft(s, ox, oy, oz, dx[j], dy[j], dz[j], t + j, code + j);
}
#endif

static int cast_avx2(void) {
#ifdef HAVE_AVX2_CAST
    return __builtin_cpu_supports("avx2") && getenv("SD_RENDER_PORTABLE") == NULL;
#else
    return 0;
#endif
}

/* cast_shaft of n rays (map directions dx, dy, dz) from (ox, oy, oz) relative to the shaft's axis. */
static void cast_shaft_block(const shaft_t *s, double ox, double oy, double oz, const double *dx, const double *dy, const double *dz,
                             int n, int avx2, double *t, int *code) {
#ifdef HAVE_AVX2_CAST
    if (avx2) {
        cast_shaft_block_avx2(s, ox, oy, oz, dx, dy, dz, n, t, code);
        return;
    }
#endif
    (void)avx2;
    for (int j = 0; j < n; j++) cast_shaft(s, ox, oy, oz, dx[j], dy[j], dz[j], t + j, code + j);
}

#define CAST_BLOCK 256

/* The world's "mode" for a ray origin: -2 above the street, i >= 0 inside shaft i, -1 buried. */
static int origin_mode(const shaft_t *shafts, int ns, const double *o, double max_range, unsigned char *near) {
    for (int i = 0; i < ns; i++) {
        const double *h = shafts[i].h;
        near[i] = hypot(o[0] - h[SH_CX], o[1] - h[SH_CY]) - h[SH_RMAX] <= max_range;
    }
    if (o[2] > 0) return -2;
    for (int i = 0; i < ns; i++) {
        const double *h = shafts[i].h;
        if (near[i] && hypot(o[0] - h[SH_CX], o[1] - h[SH_CY]) < wall_radius_at_z(&shafts[i], o[2]) && o[2] > -h[SH_DEPTH])
            return i;
    }
    return -1;
}

/* World.cast_rays_xyz for one ray. */
static void cast_world(const shaft_t *shafts, int ns, const unsigned char *near, int mode, const double *o,
                       double dx, double dy, double dz, double *t, int *code, int *sidx) {
    *sidx = -1;
    if (mode == -1) {
        *t = 0.0;
        *code = S_GROUND;
        return;
    }
    if (mode >= 0) {
        const double *h = shafts[mode].h;
        cast_shaft(&shafts[mode], o[0] - h[SH_CX], o[1] - h[SH_CY], o[2], dx, dy, dz, t, code);
        if (*code > 0) *sidx = mode;
        return;
    }
    if (!(dz < -EPS_DOWN)) {
        *t = INFINITY;
        *code = S_NONE;
        return;
    }
    double tg = -o[2] / dz;
    double tgf = tg < 1e6 ? tg : 1e6;
    for (int i = 0; i < ns; i++) {
        if (!near[i]) continue;
        const double *h = shafts[i].h;
        double gx = (o[0] - h[SH_CX]) + tgf * dx, gy = (o[1] - h[SH_CY]) + tgf * dy;
        if (gx * gx + gy * gy < h[SH_ROPEN] * h[SH_ROPEN]) {
            cast_shaft(&shafts[i], o[0] - h[SH_CX], o[1] - h[SH_CY], o[2], dx, dy, dz, t, code);
            if (*code > 0) *sidx = i;
            return;
        }
    }
    *t = tg;
    *code = S_GROUND;
}

/* _shade_shaft for one hit: lit from above, darker with depth; concrete joints every 0.5 m. */
static uint8_t shade(double t, int code, double dz, double oz, double sky) {
    if (code == S_NONE) return (uint8_t)sky;
    if (code == S_GROUND) return 90;
    double depth = t * dz;
    if (depth > 1e3) depth = 1e3;
    depth = -(oz + depth);
    if (depth < 0) depth = 0;
    double fall = exp(depth * (-1.0 / 0.8)), v;
    if (code == S_WALL) {
        double twice = depth * 2.0;
        v = 6.0 + 95.0 * fall;
        if (twice - floor(twice) < 0.04) v *= 0.7;
    } else if (code == S_LADDER) {
        v = 8.0 + 150.0 * fall;
    } else if (code == S_FLOOR) {
        v = 4.0 + 25.0 * fall;
    } else {
        v = 6.0;
    }
    if (!(v > 0)) v = 0;
    if (v > 255) v = 255;
    return (uint8_t)v;
}

static int make_shafts(shaft_t *out, const double *sh, int ns, const double *segs, int nseg_total) {
    for (int i = 0; i < ns; i++)
        if (make_shaft(&out[i], sh, i, segs, nseg_total)) return -1;
    return 0;
}

#define MAX_SHAFTS 64

/* Grey values of the optical unit rays rays3n[:, idx[j]] (rays3n is (3, nrays) float32), rotated
 * to map by R (row-major 3x3) from origin o: cast into shaft `only` (>= 0, as _cast_shaft_xyz) or
 * into the whole world (only = -1, as World.cast_rays_xyz), then shaded. idx NULL: all rays.
 * Returns 0, or -1 on bad arguments (nothing written). */
RAY_FN int sd_cast_shade(const double *sh, int ns, const double *segs, int nseg_total, const double *o, const double *R,
                  const float *rays3n, int nrays, const int32_t *idx, int n, int only, double sky, uint8_t *out) {
    shaft_t shafts[MAX_SHAFTS];
    unsigned char near[MAX_SHAFTS];
    if (ns < 0 || ns > MAX_SHAFTS || n < 0 || nrays < 0 || only >= ns || only < -1) return -1;
    if (idx == NULL && n != nrays) return -1;
    if (make_shafts(shafts, sh, ns, segs, nseg_total)) return -1;
    if (idx != NULL)
        for (int j = 0; j < n; j++)
            if (idx[j] < 0 || idx[j] >= nrays) return -1;
    int mode = origin_mode(shafts, ns, o, INFINITY, near);
    const float *rx = rays3n, *ry = rays3n + nrays, *rz = rays3n + 2 * (size_t)nrays;
    const int in_one = only >= 0 ? only : mode; /* every ray is cast into this one shaft */
    if (in_one >= 0) {
        const int avx2 = cast_avx2();
        const double *h = shafts[in_one].h;
        double bdx[CAST_BLOCK], bdy[CAST_BLOCK], bdz[CAST_BLOCK], bt[CAST_BLOCK];
        int bc[CAST_BLOCK];
        for (int j0 = 0; j0 < n; j0 += CAST_BLOCK) {
            const int m = n - j0 < CAST_BLOCK ? n - j0 : CAST_BLOCK;
            for (int q = 0; q < m; q++) {
                const int k = idx ? idx[j0 + q] : j0 + q;
                double x = rx[k], y = ry[k], z = rz[k];
                bdx[q] = R[0] * x + R[1] * y + R[2] * z;
                bdy[q] = R[3] * x + R[4] * y + R[5] * z;
                bdz[q] = R[6] * x + R[7] * y + R[8] * z;
            }
            cast_shaft_block(&shafts[in_one], o[0] - h[SH_CX], o[1] - h[SH_CY], o[2], bdx, bdy, bdz, m, avx2, bt, bc);
            for (int q = 0; q < m; q++) out[j0 + q] = shade(bt[q], bc[q], bdz[q], o[2], sky);
        }
        return 0;
    }
    for (int j = 0; j < n; j++) {
        int k = idx ? idx[j] : j;
        double x = rx[k], y = ry[k], z = rz[k];
        double dx = R[0] * x + R[1] * y + R[2] * z, dy = R[3] * x + R[4] * y + R[5] * z, dz = R[6] * x + R[7] * y + R[8] * z;
        double t;
        int code, si;
        if (only >= 0) {
            const double *h = shafts[only].h;
            cast_shaft(&shafts[only], o[0] - h[SH_CX], o[1] - h[SH_CY], o[2], dx, dy, dz, &t, &code);
        } else {
            cast_world(shafts, ns, near, mode, o, dx, dy, dz, &t, &code, &si);
        }
        out[j] = shade(t, code, dz, o[2], sky);
    }
    return 0;
}

/* The pixels of box rows b0..b1, cols c0..c1 of the (h, w) image labelled shaft + 1 in `label`,
 * shaded as sd_cast_shade(only = shaft) shades the optical rays rays3n[:, r * w + c] (nrays = h * w),
 * with the sensor noise added as sd_track_ground adds it when `noise` is given (rows of
 * noise_stride bytes), written into `img`. Returns the number of pixels shaded, or -1 on bad
 * arguments (nothing written). */
static void shade_label_flush(const shaft_t *sf, const double *o, int m, const double *bdx, const double *bdy, const double *bdz,
                              const int *pix, int avx2, double sky, int w, const uint8_t *noise, int noise_stride, uint8_t *img) {
    double bt[CAST_BLOCK];
    int bc[CAST_BLOCK];
    const double *hh = sf->h;
    cast_shaft_block(sf, o[0] - hh[SH_CX], o[1] - hh[SH_CY], o[2], bdx, bdy, bdz, m, avx2, bt, bc);
    for (int q = 0; q < m; q++) {
        int v = shade(bt[q], bc[q], bdz[q], o[2], sky);
        if (noise) {
            v += noise[(size_t)(pix[q] / w) * noise_stride + pix[q] % w] - 128;
            v = v < 0 ? 0 : (v > 255 ? 255 : v);
        }
        img[pix[q]] = (uint8_t)v;
    }
}

RAY_FN int sd_shade_label(const double *sh, int ns, const double *segs, int nseg_total, const double *o, const double *R,
                          const float *rays3n, int nrays, int w, int h, const uint8_t *label, int b0, int b1, int c0, int c1, int shaft,
                          double sky, const uint8_t *noise, int noise_stride, uint8_t *img) {
    shaft_t shafts[MAX_SHAFTS];
    if (ns < 1 || ns > MAX_SHAFTS || shaft < 0 || shaft >= ns || shaft > 254 || w < 1 || h < 1 || (int64_t)w * h != nrays) return -1;
    if (b0 < 0 || b1 > h || b0 > b1 || c0 < 0 || c1 > w || c0 > c1 || (noise && noise_stride < w)) return -1;
    if (make_shafts(shafts, sh, ns, segs, nseg_total)) return -1;
    const int avx2 = cast_avx2();
    const float *rx = rays3n, *ry = rays3n + nrays, *rz = rays3n + 2 * (size_t)nrays;
    const uint8_t lab = (uint8_t)(shaft + 1);
    double bdx[CAST_BLOCK], bdy[CAST_BLOCK], bdz[CAST_BLOCK];
    int pix[CAST_BLOCK];
    int m = 0, total = 0;
    for (int r = b0; r < b1; r++)
        for (int c = c0; c < c1; c++) {
            const int k = r * w + c;
            if (label[k] != lab) continue;
            double x = rx[k], y = ry[k], z = rz[k];
            bdx[m] = R[0] * x + R[1] * y + R[2] * z;
            bdy[m] = R[3] * x + R[4] * y + R[5] * z;
            bdz[m] = R[6] * x + R[7] * y + R[8] * z;
            pix[m++] = k;
            if (m == CAST_BLOCK) {
                shade_label_flush(&shafts[shaft], o, m, bdx, bdy, bdz, pix, avx2, sky, w, noise, noise_stride, img);
                total += m;
                m = 0;
            }
        }
    if (m) shade_label_flush(&shafts[shaft], o, m, bdx, bdy, bdz, pix, avx2, sky, w, noise, noise_stride, img);
    return total + m;
}

/* Above the street most rays end on the street: a vectorised pass finds, per block of rays, their
 * map directions, the street's range (-oz / dz; inf for rays that do not come down) and whether
 * the ground point lies inside an opening (those rays are cast exactly by cast_world). */
#define TOF_BLOCK 512

VEC_FN static void tof_street_pass(const float *restrict rx, const float *restrict ry, const float *restrict rz, int n,
                                   const float *restrict R9, float oz, float *restrict dx, float *restrict dy,
                                   float *restrict dz, float *restrict tg) {
    const float Rf[9] = {R9[0], R9[1], R9[2], R9[3], R9[4], R9[5], R9[6], R9[7], R9[8]};
    for (int j = 0; j < n; j++) {
        float x = rx[j], y = ry[j], z = rz[j];
        float a = Rf[0] * x + Rf[1] * y + Rf[2] * z, b = Rf[3] * x + Rf[4] * y + Rf[5] * z, c = Rf[6] * x + Rf[7] * y + Rf[8] * z;
        dx[j] = a;
        dy[j] = b;
        dz[j] = c;
        float t = -oz / c;
        tg[j] = c < -1e-9f ? t : INFINITY;
    }
}

VEC_FN static void tof_opening_pass(const float *dx, const float *dy, const float *tg, int n, float ox, float oy, float r2m, uint8_t *hole) {
    for (int j = 0; j < n; j++) {
        float t = tg[j] < 1.5e6f ? tg[j] : 1.5e6f; /* the margin covers cast_world's 1e6 clamp */
        float gx = ox + t * dx[j], gy = oy + t * dy[j];
        hole[j] |= (uint8_t)(gx * gx + gy * gy < r2m);
    }
}

/* The street rays of a block (no opening in the way): their surface code and optical z (range times
 * rz; NaN where nothing was hit or beyond z_keep, compared as the double z_keep), with the noise of
 * `bank` as sd_tof adds it (the street is never water). */
VEC_FN static void tof_street_finish(const float *tg, const float *rz, const float *bank, int m, float zk, float *z_out, int8_t *code_out) {
    for (int k = 0; k < m; k++) {
        const float t = tg[k];
        code_out[k] = (int8_t)(t < INFINITY ? S_GROUND : S_NONE);
        float zz = t * rz[k];
        const int keep = zz <= zk;
        if (bank) {
            const float sigma = (zz < 10.0f ? zz : 10.0f) * 0.005f + 0.01f;
            zz += sigma * bank[k];
        }
        z_out[k] = keep ? zz : NAN;
    }
}

/* One ToF pixel from its ray's range t and surface code: optical z = t * rz, NaN beyond z_keep (or
 * nothing hit), else with the noise sigma = (1 cm + 0.5 % of min(z, 10)) (doubled on water) * bank[j]. */
static inline void tof_store(int j, double t, int code, const float *rz, double z_keep, const float *bank,
                             float *z_out, int8_t *code_out) {
    code_out[j] = (int8_t)code;
    float zz = (float)t * rz[j];
    if (!(zz <= z_keep)) {
        z_out[j] = NAN;
        return;
    }
    if (bank) {
        float sigma = (zz < 10.0f ? zz : 10.0f) * 0.005f + 0.01f;
        if (code == S_FLOOR) sigma *= 2.0f;
        zz += sigma * bank[j];
    }
    z_out[j] = zz;
}

/* The ToF camera's depth before flying pixels: every ray cast into the world (shafts farther than
 * max_range skipped), z = range * rz (optical z), NaN where nothing was hit or z > z_keep; with
 * `bank` (n standard normal samples) the noise sigma = (1 cm + 0.5 % of min(z, 10)) (doubled on
 * water) times bank[i] is added. code_out gets the surface codes. Returns 0 or -1. */
RAY_FN int sd_tof(const double *sh, int ns, const double *segs, int nseg_total, const double *o, const double *R,
           const float *rays3n, int n, double max_range, double z_keep, const float *bank, float *z_out, int8_t *code_out) {
    shaft_t shafts[MAX_SHAFTS];
    unsigned char near[MAX_SHAFTS];
    if (ns < 0 || ns > MAX_SHAFTS || n < 0) return -1;
    if (make_shafts(shafts, sh, ns, segs, nseg_total)) return -1;
    int mode = origin_mode(shafts, ns, o, max_range, near);
    const float *rx = rays3n, *ry = rays3n + n, *rz = rays3n + 2 * (size_t)n;
    const float Rf[9] = {(float)R[0], (float)R[1], (float)R[2], (float)R[3], (float)R[4], (float)R[5], (float)R[6], (float)R[7], (float)R[8]};
    float bx[TOF_BLOCK], by[TOF_BLOCK], bz[TOF_BLOCK], btg[TOF_BLOCK];
    uint8_t hole[TOF_BLOCK];
    /* the largest float <= z_keep: (float)zz <= zk exactly when (double)zz <= z_keep */
    float zk = (float)z_keep;
    if ((double)zk > z_keep) zk = nextafterf(zk, -INFINITY);
    const int avx2 = cast_avx2();
    for (int j0 = 0; j0 < n; j0 += TOF_BLOCK) {
        int m = n - j0 < TOF_BLOCK ? n - j0 : TOF_BLOCK;
        if (mode >= 0) { /* inside shaft `mode`: every ray is cast into it, a block at a time */
            const double *h = shafts[mode].h;
            double dx[TOF_BLOCK], dy[TOF_BLOCK], dz[TOF_BLOCK], tt[TOF_BLOCK];
            int cc[TOF_BLOCK];
            for (int k = 0; k < m; k++) {
                double x = rx[j0 + k], y = ry[j0 + k], z = rz[j0 + k];
                dx[k] = R[0] * x + R[1] * y + R[2] * z;
                dy[k] = R[3] * x + R[4] * y + R[5] * z;
                dz[k] = R[6] * x + R[7] * y + R[8] * z;
            }
            cast_shaft_block(&shafts[mode], o[0] - h[SH_CX], o[1] - h[SH_CY], o[2], dx, dy, dz, m, avx2, tt, cc);
            for (int k = 0; k < m; k++) tof_store(j0 + k, tt[k], cc[k], rz, z_keep, bank, z_out, code_out);
            continue;
        }
        if (mode == -2) {
            tof_street_pass(rx + j0, ry + j0, rz + j0, m, Rf, (float)o[2], bx, by, bz, btg);
            memset(hole, 0, (size_t)m);
            for (int i = 0; i < ns; i++) {
                if (!near[i]) continue;
                const double *h = shafts[i].h;
                /* a slightly larger disc: the exact test (double) is cast_world's */
                double rm = h[SH_ROPEN] * 1.001 + 1e-4;
                tof_opening_pass(bx, by, btg, m, (float)(o[0] - h[SH_CX]), (float)(o[1] - h[SH_CY]), (float)(rm * rm), hole);
            }
            /* every ray as a street ray (vectorised), then the few near an opening cast exactly */
            tof_street_finish(btg, rz + j0, bank ? bank + j0 : NULL, m, zk, z_out + j0, code_out + j0);
        }
        for (int k = 0; k < m; k++) {
            if (mode == -2 && !hole[k]) continue; /* done by tof_street_finish */
            const int j = j0 + k;
            double x = rx[j], y = ry[j], z = rz[j], t;
            double dx = R[0] * x + R[1] * y + R[2] * z, dy = R[3] * x + R[4] * y + R[5] * z, dz = R[6] * x + R[7] * y + R[8] * z;
            int code, si;
            cast_world(shafts, ns, near, mode, o, dx, dy, dz, &t, &code, &si);
            tof_store(j, t, code, rz, z_keep, bank, z_out, code_out);
        }
    }
    return 0;
}

/* Depth edges of an (h, w) float32 image for the flying pixels (TofRenderer._flying_pixels): the
 * pairs (a, b) of neighbours along `axis` (0: a = [i][j], b = [i + 1][j]; 1: b = [i][j + 1]) with
 * |a - b| > min(a, b) * e1 + e0 (NaN compares false), in row-major order of a, as
 * cv2.findNonZero lists them. Per edge: the flat index of the farther pixel, the nearer and the
 * farther depth. Returns the number of edges (at most cap; -1 on bad arguments). */
VEC_FN static void edge_row(const float *a, const float *b, int n, float e0, float e1, uint8_t *mask) {
    for (int j = 0; j < n; j++) {
        const float d = a[j] > b[j] ? a[j] - b[j] : b[j] - a[j], mn = a[j] < b[j] ? a[j] : b[j];
        mask[j] = d > mn * e1 + e0;
    }
}

int sd_tof_edges(const float *img, int h, int w, int axis, float e0, float e1, int32_t *far_idx, float *near_out, float *far_out, int cap) {
    if (h < 1 || w < 1 || w > 4096 || (axis != 0 && axis != 1) || cap < 0) return -1;
    uint8_t mask[4096];
    const int rows = axis == 0 ? h - 1 : h, n = axis == 0 ? w : w - 1, step = axis == 0 ? w : 1;
    int m = 0;
    for (int i = 0; i < rows; i++) {
        const float *a = img + (size_t)i * w, *b = a + step;
        edge_row(a, b, n, e0, e1, mask);
        for (int j = 0; j < n; j++) {
            if (j + 8 <= n) {
                uint64_t word;
                memcpy(&word, mask + j, 8);
                if (word == 0) {
                    j += 7;
                    continue;
                }
            }
            if (!mask[j]) continue;
            if (m >= cap) return -1;
            const int ia = i * w + j, ib = ia + step;
            const float za = img[ia], zb = img[ib];
            const int far_is_a = za > zb;
            far_idx[m] = far_is_a ? ia : ib;
            near_out[m] = far_is_a ? zb : za;
            far_out[m] = far_is_a ? za : zb;
            m++;
        }
    }
    return m;
}

/* NaN where the depth lies outside [lo, hi] (or is NaN), in place. */
VEC_FN void sd_depth_range(float *z, int n, float lo, float hi) {
    for (int j = 0; j < n; j++) z[j] = (z[j] >= lo && z[j] <= hi) ? z[j] : NAN;
}

/* Texture positions (col, row) of one row of pixels (vectorised: comparisons do not trap). Sky
 * pixels (ray's map z >= -eps, or NaN) get (-1e6, -1e6) (far outside: the border value) and 1 in
 * `sky`; the positions are clamped to +-1e6. */
VEC_FN static void texture_positions(const float *x, const float *y, int w, const float *hh, float feps, float *mu, float *mv, uint8_t *sky) {
    const float h00 = hh[0], h01 = hh[1], h02 = hh[2], h10 = hh[3], h11 = hh[4], h12 = hh[5], a = hh[6], bb = hh[7], c = hh[8];
    const float lim = 1.0e6f;
    for (int j = 0; j < w; j++) {
        float den = a * x[j] + bb * y[j] + c;
        float inv = 1.0f / den;
        float u = (h00 * x[j] + h01 * y[j] + h02) * inv;
        float v = (h10 * x[j] + h11 * y[j] + h12) * inv;
        u = u > lim ? lim : u;
        u = u < -lim ? -lim : u;
        v = v > lim ? lim : v;
        v = v < -lim ? -lim : v;
        int ground = den < feps;
        mu[j] = ground ? u : -lim;
        mv[j] = ground ? v : -lim;
        sky[j] = (uint8_t)!ground;
    }
}

/* Bilinear sampling of one row as cv2.remap(INTER_LINEAR, BORDER_CONSTANT) computes it, in three
 * passes so that two of them vectorise: (A) 1/32-texel fixed-point positions -> tap offsets and
 * fractions, (B) the taps (one 32-bit load per pixel), (C) the 15-bit weighted sum, rounded:
 * (T (32 - ay) + B ay + 512) >> 10 with T = p00 (32 - ax) + p01 ax, B likewise, which equals cv2's
 * sum of (32 - ax)(32 - ay) 32 p00 + ... + 2^14, >> 15. The texture is stored as vertical pairs
 * (`ptex2`, uint16: entry [r][c] = P[r][c] | P[r + 1][c] << 8, P the texture padded by 2 texels of
 * the border value on every side, (th + 4) x (tw + 4)), so that the 4 bytes at entry [Y][X] are
 * p00, p10, p01, p11: every pixel's four taps are one load from (mostly) one cache line. Positions
 * are clamped to [-2, tw] x [-2, th], so every tap lies inside the (th + 3) x (tw + 4) entries. */
VEC_FN static void tap_offsets(const float *mu, const float *mv, int w, int tw, int th, int pw, int32_t *off, int32_t *ax, int32_t *ay) {
    for (int j = 0; j < w; j++) {
        float fu = mu[j] * 32.0f + 0.5f, fv = mv[j] * 32.0f + 0.5f;
        int32_t iu = (int32_t)fu, iv = (int32_t)fv;
        iu -= fu < (float)iu; /* floor */
        iv -= fv < (float)iv;
        int32_t X = iu >> 5, Y = iv >> 5;
        X = X < -2 ? -2 : X;
        X = X > tw ? tw : X;
        Y = Y < -2 ? -2 : Y;
        Y = Y > th ? th : Y;
        off[j] = (Y + 2) * pw + (X + 2);
        ax[j] = iu & 31;
        ay[j] = iv & 31;
    }
}

/* (C) for n pixels: the taps q (p00, p10, p01, p11 bytes), the fractions, the sky flags; with
 * `noise` (a row of the noise bank) the sensor noise is added as cv2.addWeighted(img, 1, noise, 1,
 * -128) does: saturate(v + noise - 128). */
VEC_FN static void blend_row(const uint32_t *q, const int32_t *ax, const int32_t *ay, const uint8_t *sky, int w, uint8_t skyv,
                             const uint8_t *noise, uint8_t *row) {
    for (int j = 0; j < w; j++) {
        int32_t p00 = q[j] & 255, p10 = (q[j] >> 8) & 255, p01 = (q[j] >> 16) & 255, p11 = q[j] >> 24;
        int32_t top = p00 * (32 - ax[j]) + p01 * ax[j], bot = p10 * (32 - ax[j]) + p11 * ax[j];
        int32_t val = (top * (32 - ay[j]) + bot * ay[j] + 512) >> 10;
        val = sky[j] ? skyv : val;
        if (noise) {
            val += noise[j] - 128;
            val = val < 0 ? 0 : (val > 255 ? 255 : val);
        }
        row[j] = (uint8_t)val;
    }
}

/* A row that sees only the sky, with the sensor noise: saturate(skyv + noise - 128). */
VEC_FN static void sky_row_noise(const uint8_t *noise, int w, int skyv, uint8_t *row) {
    for (int j = 0; j < w; j++) {
        int32_t val = skyv + noise[j] - 128;
        row[j] = (uint8_t)(val < 0 ? 0 : (val > 255 ? 255 : val));
    }
}

/* (B) The taps of n pixels (tap offsets from tap_offsets): one unaligned 32-bit load per pixel.
 * (Software prefetching measured slower: the loads of a row follow the texture with a steady
 * stride that the hardware prefetchers track.) */
static void gather_taps(const int32_t *off, int n, const uint16_t *ptex2, uint32_t *q) {
    for (int j = 0; j < n; j++) {
        uint32_t g;
        memcpy(&g, ptex2 + off[j], 4);
        q[j] = g;
    }
}

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define HAVE_AVX2_SPAN 1
#include <immintrin.h>

/* texture_positions and tap_offsets fused for AVX2, 8 pixels at a time in registers: the same
 * single-precision operations in the same order (no FMA contraction: ISO C mode) and the same
 * integer arithmetic, so the same offsets, fractions and sky flags; the positions themselves are
 * stored only when mu is not NULL (rows crossing an opening's box). The tail (n % 8) takes the
 * portable functions. (A fused AVX2 gather of the taps was slower on Zen 2 than the scalar loads
 * with prefetch: its gathers are microcoded.) */
__attribute__((target("avx2"))) static void positions_offsets_avx2(const float *x, const float *y, int n, const float *hh, float feps,
                                                                    int tw, int th, int pw, float *mu, float *mv, uint8_t *sky,
                                                                    int32_t *off, int32_t *axo, int32_t *ayo) {
    const __m256 h00 = _mm256_set1_ps(hh[0]), h01 = _mm256_set1_ps(hh[1]), h02 = _mm256_set1_ps(hh[2]);
    const __m256 h10 = _mm256_set1_ps(hh[3]), h11 = _mm256_set1_ps(hh[4]), h12 = _mm256_set1_ps(hh[5]);
    const __m256 ha = _mm256_set1_ps(hh[6]), hb = _mm256_set1_ps(hh[7]), hc = _mm256_set1_ps(hh[8]);
    const __m256 one = _mm256_set1_ps(1.0f), lim = _mm256_set1_ps(1.0e6f), nlim = _mm256_set1_ps(-1.0e6f);
    const __m256 veps = _mm256_set1_ps(feps), k32 = _mm256_set1_ps(32.0f), khalf = _mm256_set1_ps(0.5f);
    const __m256i m2 = _mm256_set1_epi32(-2), vtw = _mm256_set1_epi32(tw), vth = _mm256_set1_epi32(th);
    const __m256i two = _mm256_set1_epi32(2), vpw = _mm256_set1_epi32(pw), m31 = _mm256_set1_epi32(31);
    int j = 0;
    for (; j + 8 <= n; j += 8) {
        const __m256 X = _mm256_loadu_ps(x + j), Y = _mm256_loadu_ps(y + j);
        const __m256 den = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(ha, X), _mm256_mul_ps(hb, Y)), hc);
        const __m256 inv = _mm256_div_ps(one, den);
        __m256 u = _mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(h00, X), _mm256_mul_ps(h01, Y)), h02), inv);
        __m256 v = _mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(h10, X), _mm256_mul_ps(h11, Y)), h12), inv);
        u = _mm256_max_ps(nlim, _mm256_min_ps(lim, u)); /* u > lim ? lim : u, then u < -lim ? -lim : u */
        v = _mm256_max_ps(nlim, _mm256_min_ps(lim, v));
        const __m256 ground = _mm256_cmp_ps(den, veps, _CMP_LT_OQ);
        u = _mm256_blendv_ps(nlim, u, ground);
        v = _mm256_blendv_ps(nlim, v, ground);
        if (mu) {
            _mm256_storeu_ps(mu + j, u);
            _mm256_storeu_ps(mv + j, v);
        }
        /* sky flags: 1 where not ground (the mask's bits packed to bytes) */
        const __m256i gi = _mm256_castps_si256(ground);
        const __m128i g16 = _mm_packs_epi32(_mm256_castsi256_si128(gi), _mm256_extracti128_si256(gi, 1));
        _mm_storel_epi64((__m128i *)(sky + j), _mm_add_epi8(_mm_packs_epi16(g16, g16), _mm_set1_epi8(1)));
        const __m256 fu = _mm256_add_ps(_mm256_mul_ps(u, k32), khalf), fv = _mm256_add_ps(_mm256_mul_ps(v, k32), khalf);
        /* floor (|fu|, |fv| <= 3.2e7 + 0.5: exact, as the portable truncate-and-correct) */
        const __m256i iu = _mm256_cvttps_epi32(_mm256_floor_ps(fu)), iv = _mm256_cvttps_epi32(_mm256_floor_ps(fv));
        const __m256i TX = _mm256_min_epi32(_mm256_max_epi32(_mm256_srai_epi32(iu, 5), m2), vtw);
        const __m256i TY = _mm256_min_epi32(_mm256_max_epi32(_mm256_srai_epi32(iv, 5), m2), vth);
        _mm256_storeu_si256((__m256i *)(off + j), _mm256_add_epi32(_mm256_mullo_epi32(_mm256_add_epi32(TY, two), vpw), _mm256_add_epi32(TX, two)));
        _mm256_storeu_si256((__m256i *)(axo + j), _mm256_and_si256(iu, m31));
        _mm256_storeu_si256((__m256i *)(ayo + j), _mm256_and_si256(iv, m31));
    }
    if (j < n) {
        float tmu[8], tmv[8];
        float *pu = mu ? mu + j : tmu, *pv = mu ? mv + j : tmv;
        texture_positions(x + j, y + j, n - j, hh, feps, pu, pv, sky + j);
        tap_offsets(pu, pv, n - j, tw, th, pw, off + j, axo + j, ayo + j);
    }
}

/* blend_row for AVX2, 8 pixels at a time: the taps' byte pairs times the fractions' pairs with
 * madd (exact integers, as blend_row), the sky, the noise and the saturation by the packs. */
__attribute__((target("avx2"))) static void blend_row_avx2(const uint32_t *q, const int32_t *ax, const int32_t *ay, const uint8_t *sky,
                                                            int n, uint8_t skyv, const uint8_t *noise, uint8_t *row) {
    const __m256i m00ff = _mm256_set1_epi32(0x00ff00ff), k32 = _mm256_set1_epi32(32), r512 = _mm256_set1_epi32(512);
    const __m256i vsky = _mm256_set1_epi32(skyv), k128 = _mm256_set1_epi32(128), zero = _mm256_setzero_si256();
    int j = 0;
    for (; j + 8 <= n; j += 8) {
        const __m256i g = _mm256_loadu_si256((const __m256i *)(q + j));
        const __m256i q0 = _mm256_and_si256(g, m00ff), q1 = _mm256_and_si256(_mm256_srli_epi32(g, 8), m00ff); /* p00|p01<<16, p10|p11<<16 */
        const __m256i vax = _mm256_loadu_si256((const __m256i *)(ax + j)), vay = _mm256_loadu_si256((const __m256i *)(ay + j));
        const __m256i wx = _mm256_or_si256(_mm256_sub_epi32(k32, vax), _mm256_slli_epi32(vax, 16));
        const __m256i wy = _mm256_or_si256(_mm256_sub_epi32(k32, vay), _mm256_slli_epi32(vay, 16));
        const __m256i top = _mm256_madd_epi16(q0, wx), bot = _mm256_madd_epi16(q1, wx); /* <= 8160: one int16 each */
        __m256i val = _mm256_srai_epi32(_mm256_add_epi32(_mm256_madd_epi16(_mm256_or_si256(top, _mm256_slli_epi32(bot, 16)), wy), r512), 10);
        const __m256i s = _mm256_cvtepu8_epi32(_mm_loadl_epi64((const __m128i *)(sky + j)));
        val = _mm256_blendv_epi8(val, vsky, _mm256_cmpgt_epi32(s, zero));
        if (noise) val = _mm256_sub_epi32(_mm256_add_epi32(val, _mm256_cvtepu8_epi32(_mm_loadl_epi64((const __m128i *)(noise + j)))), k128);
        const __m128i v16 = _mm_packus_epi32(_mm256_castsi256_si128(val), _mm256_extracti128_si256(val, 1)); /* < 0 -> 0 */
        _mm_storel_epi64((__m128i *)(row + j), _mm_packus_epi16(v16, v16)); /* > 255 -> 255 */
    }
    if (j < n) blend_row(q + j, ax + j, ay + j, sky + j, n - j, skyv, noise ? noise + j : NULL, row + j);
}
#endif

/* The tracking camera's street: for rows r0..r1-1 of the (h, w) image `img`, the pinhole-
 * normalised ray (x, y) of each pixel maps through the homography Hm (row-major 3x3; its third
 * row is the ray's map z) to texture (col, row); pixels whose ray's map z >= -eps see the sky
 * (`skyv`), the others sample the (th, tw) texture bilinearly as cv2.remap(INTER_LINEAR,
 * BORDER_CONSTANT) does. `ptex2` is the texture padded by 2 texels of the border value on every
 * side, stored as vertical pairs (see tap_offsets): (th + 3, tw + 4) uint16. Rows outside r0..r1
 * are not written, unless `noise` is given: then every row of the image is written with the
 * sensor noise added (saturate(v + noise - 128), noise[r * noise_stride + c] for pixel (r, c);
 * rows outside r0..r1 are the sky's), as cv2.addWeighted(img, 1, noise, 1, -128) would.
 *
 * For each of the nb boxes (rows b0..b1 within r0..r1, cols c0..c1, shaft k: 5 ints each) the
 * pixels whose ground point lies inside the opening (map centre cx, cy, radius r: 3 doubles per
 * box; texgeo = (x_min, y_max, res) of the texture) and below the horizon get label k + 1 in
 * `label` ((h, w) uint8, zeroed in all boxes first) and are counted in counts[box].
 * Returns 0, or -1 on bad arguments (nothing written). */
int sd_render_abi(void) { return 2; }

int sd_track_ground(const float *xs, const float *ys, int w, int h, int r0, int r1, const double *Hm, double eps,
                    const uint16_t *ptex2, int tw, int th, int skyv, const double *texgeo,
                    const int32_t *boxes, const double *circles, int nb, uint8_t *img, uint8_t *label, int32_t *counts,
                    const uint8_t *noise, int noise_stride) {
    if (w <= 0 || h <= 0 || w > 4096 || nb < 0 || r0 < 0 || r1 > h || r1 < r0 || skyv < 0 || skyv > 255) return -1;
    if (tw <= 0 || th <= 0 || (int64_t)(tw + 4) * (th + 4) > 1000000000) return -1;
    if (noise && noise_stride < w) return -1;
    for (int b = 0; b < nb; b++) {
        const int32_t *bx = boxes + 5 * b;
        if (bx[0] < r0 || bx[1] > r1 || bx[2] < 0 || bx[3] > w || bx[4] < 0 || bx[4] > 254) return -1;
    }
    const float hh[9] = {(float)Hm[0], (float)Hm[1], (float)Hm[2], (float)Hm[3], (float)Hm[4],
                         (float)Hm[5], (float)Hm[6], (float)Hm[7], (float)Hm[8]};
    const float feps = (float)-eps;
    const double x_min = texgeo[0], y_max = texgeo[1], res = texgeo[2];
    for (int b = 0; b < nb; b++) { /* boxes may overlap: clear them all before labelling */
        const int32_t *bx = boxes + 5 * b;
        counts[b] = 0;
        for (int r = bx[0]; r < bx[1]; r++)
            if (bx[3] > bx[2]) memset(label + (size_t)r * w + bx[2], 0, (size_t)(bx[3] - bx[2]));
    }
    /* Row by row (the texture lines of a row's taps follow each other with a steady stride, which
     * the hardware prefetchers follow; 2-D tiles of the image measured slower). Per-row buffers
     * on the stack: nothing is allocated. */
    float mu[4096], mv[4096];
    uint8_t sky[4096];
    int32_t off[4096], ax[4096], ay[4096];
    uint32_t q[4096];
    const int pw = tw + 4;
#ifdef HAVE_AVX2_SPAN
    /* SD_RENDER_PORTABLE set: the portable passes (tests compare them with the AVX2 ones) */
    const int avx2 = __builtin_cpu_supports("avx2") && getenv("SD_RENDER_PORTABLE") == NULL;
#endif
    if (noise)
        for (int r = 0; r < h; r++)
            if (r < r0 || r >= r1) sky_row_noise(noise + (size_t)r * noise_stride, w, skyv, img + (size_t)r * w);
    for (int r = r0; r < r1; r++) {
        const size_t o = (size_t)r * w;
        const uint8_t *nrow = noise ? noise + (size_t)r * noise_stride : NULL;
        int in_box = 0;
        for (int b = 0; b < nb; b++) in_box |= r >= boxes[5 * b] && r < boxes[5 * b + 1];
#ifdef HAVE_AVX2_SPAN
        if (avx2) {
            positions_offsets_avx2(xs + o, ys + o, w, hh, feps, tw, th, pw, in_box ? mu : NULL, mv, sky, off, ax, ay);
        } else
#endif
        {
            texture_positions(xs + o, ys + o, w, hh, feps, mu, mv, sky);
            tap_offsets(mu, mv, w, tw, th, pw, off, ax, ay);
        }
        for (int b = 0; b < nb && in_box; b++) {
            const int32_t *bx = boxes + 5 * b;
            if (r < bx[0] || r >= bx[1]) continue;
            const double cx = circles[3 * b], cy = circles[3 * b + 1], rr = circles[3 * b + 2] * circles[3 * b + 2];
            uint8_t lab = (uint8_t)(bx[4] + 1), *lrow = label + o;
            int32_t cnt = 0;
            for (int j = bx[2]; j < bx[3]; j++) {
                if (sky[j]) continue;
                double ex = mu[j] * res + (x_min - cx), ey = mv[j] * (-res) + (y_max - cy);
                if (ex * ex + ey * ey < rr) {
                    lrow[j] = lab;
                    cnt++;
                }
            }
            counts[b] += cnt;
        }
        gather_taps(off, w, ptex2, q);
#ifdef HAVE_AVX2_SPAN
        if (avx2) {
            blend_row_avx2(q, ax, ay, sky, w, (uint8_t)skyv, nrow, img + o);
        } else
#endif
        {
            blend_row(q, ax, ay, sky, w, (uint8_t)skyv, nrow, img + o);
        }
    }
    return 0;
}

/* ---------------------------------------------------------------------------------------------
 * The field profile's ToF effects (sim/sensor_effects.py: multipath, wet_floor's percentiles),
 * for evaluation.profiles.FieldCameras. The same float32 operations as the NumPy code, so the
 * same depths bit for bit (tests/sim/test_sensor_effects_native.py).
 * ------------------------------------------------------------------------------------------- */

/* Running minimum over +-r of one row (the window clipped to [0, n)): the edges pixel by pixel, the
 * interior as 2r passes of element-wise minima (vectorised). */
VEC_FN static void min_row(const float *a, int n, int r, float *out) {
    const int i0 = r < n ? r : n, i1 = n - r > i0 ? n - r : i0;
    for (int j = 0; j < n; j++) {
        if (j == i0) j = i1;
        if (j >= n) break;
        const int k0 = j - r < 0 ? 0 : j - r, k1 = j + r >= n ? n - 1 : j + r;
        float m = a[k0];
        for (int k = k0 + 1; k <= k1; k++) m = a[k] < m ? a[k] : m;
        out[j] = m;
    }
    if (i1 <= i0) return;
    memcpy(out + i0, a, (size_t)(i1 - i0) * sizeof(float));
    for (int k = 1; k <= 2 * r; k++) {
        const float *b = a + k - i0;
        for (int j = i0; j < i1; j++) out[j] = b[j] < out[j] ? b[j] : out[j];
    }
}

/* out[j] = min(out[j], a[j]) */
VEC_FN static void min_into(float *out, const float *a, int n) {
    for (int j = 0; j < n; j++) out[j] = a[j] < out[j] ? a[j] : out[j];
}

/* The filled depth of one row: non-finite pixels read as `fill` (multipath's _local_min). */
VEC_FN static void fill_row(const float *d, int n, float fill, float *out) {
    for (int j = 0; j < n; j++) out[j] = isfinite(d[j]) ? d[j] : fill;
}

/* d += clamp(gain * (d - near), 0, maxb): np.clip's bounds (NaN stays NaN: b is NaN only where d is,
 * near being finite, and then d + b is NaN whatever b became); with `range`, NaN outside [lo, hi]
 * afterwards (FieldCameras._in_range, as sd_depth_range). */
VEC_FN static void bias_row(float *d, const float *near, int n, float gain, float maxb) {
    for (int j = 0; j < n; j++) {
        float b = gain * (d[j] - near[j]);
        b = b > 0.0f ? b : 0.0f;
        b = b < maxb ? b : maxb;
        d[j] = d[j] + b;
    }
}

/* Multipath in place on an (h, w) float32 depth: near = the minimum over the (2r + 1)^2 window
 * (clipped at the image's edges, which is cv2.erode's result: its border never wins a minimum)
 * of the depth with non-finite pixels read as `fill`, then d += clamp(gain * (d - near), 0, maxb).
 * range != 0: then NaN outside [lo, hi]. `scratch`: 2 * h * w floats. With `vals` (h * w floats),
 * the finite results are copied there in row-major order and their count is returned; else 0.
 * -1 on bad arguments (nothing written). */
int sd_multipath(float *d, int h, int w, int r, float fill, float gain, float maxb, int range, float lo, float hi,
                 float *scratch, float *vals) {
    if (h < 1 || w < 1 || w > 4096 || r < 1 || r >= 256) return -1;
    const size_t n = (size_t)h * w;
    float *rowmin = scratch, *near = scratch + n;
    float filled[4096];
    for (int i = 0; i < h; i++) {
        fill_row(d + (size_t)i * w, w, fill, filled);
        min_row(filled, w, r, rowmin + (size_t)i * w);
    }
    for (int i = 0; i < h; i++) {
        const int k0 = i - r < 0 ? 0 : i - r, k1 = i + r >= h ? h - 1 : i + r;
        float *out = near + (size_t)i * w;
        memcpy(out, rowmin + (size_t)k0 * w, (size_t)w * sizeof(float));
        for (int k = k0 + 1; k <= k1; k++) min_into(out, rowmin + (size_t)k * w, w);
    }
    int m = 0;
    for (int i = 0; i < h; i++) {
        float *row = d + (size_t)i * w;
        bias_row(row, near + (size_t)i * w, w, gain, maxb);
        if (range) sd_depth_range(row, w, lo, hi);
        if (vals)
            for (int j = 0; j < w; j++) { /* branch-free: every value stored, kept when finite */
                vals[m] = row[j];
                m += isfinite(row[j]) ? 1 : 0;
            }
    }
    return m;
}

/* A float's bits as an unsigned key in the float's order (NaN excluded by the caller). */
static inline uint32_t f32_key(float f) {
    uint32_t u;
    memcpy(&u, &f, 4);
    return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

static inline float f32_unkey(uint32_t k) {
    uint32_t u = (k & 0x80000000u) ? (k & 0x7fffffffu) : ~k;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

/* The k-th smallest of a[0, n) (0 <= k < n; reorders a): quickselect, median-of-three pivots,
 * Hoare partitions (runs of equal keys split evenly). */
static uint32_t select_u32(uint32_t *a, int n, int k) {
    int lo = 0, hi = n - 1;
    while (hi > lo) {
        const uint32_t x = a[lo], y = a[lo + (hi - lo) / 2], z = a[hi];
        const uint32_t piv = x < y ? (y < z ? y : (x < z ? z : x)) : (x < z ? x : (y < z ? z : y));
        int i = lo, j = hi;
        while (i <= j) {
            while (a[i] < piv) i++;
            while (a[j] > piv) j--;
            if (i <= j) {
                const uint32_t t = a[i];
                a[i++] = a[j];
                a[j--] = t;
            }
        }
        if (k <= j) hi = j;
        else if (k >= i) lo = i;
        else return piv; /* between the parts: equal to the pivot */
    }
    return a[k];
}

VEC_FN static void keys_minmax(const float *vals, int n, uint32_t *keys, uint32_t *kmin, uint32_t *kmax) {
    uint32_t lo = 0xffffffffu, hi = 0;
    for (int j = 0; j < n; j++) {
        uint32_t u;
        memcpy(&u, vals + j, 4);
        const uint32_t k = (u & 0x80000000u) ? ~u : (u | 0x80000000u);
        keys[j] = k;
        lo = k < lo ? k : lo;
        hi = k > hi ? k : hi;
    }
    *kmin = lo;
    *kmax = hi;
}

#define SEL_BINS 4096

/* The order statistics vals[ks[i]] of the sorted vals (n finite floats; 0 <= ks[i] < n, at most 8
 * of them): the values np.partition puts at those places. One histogram of the floats' order keys
 * (at most SEL_BINS bins over their range), then a quickselect among the few keys of the bins that
 * hold the ranks. `scratch`: 2 n uint32. Returns 0, -1 on bad arguments. */
int sd_select_f32(const float *vals, int n, const int64_t *ks, int nk, uint32_t *scratch, float *out) {
    if (n < 1 || nk < 1 || nk > 8) return -1;
    for (int i = 0; i < nk; i++)
        if (ks[i] < 0 || ks[i] >= n) return -1;
    uint32_t *keys = scratch, *cand = scratch + n;
    uint32_t kmin, kmax;
    keys_minmax(vals, n, keys, &kmin, &kmax);
    int s = 0;
    while (((kmax - kmin) >> s) >= SEL_BINS) s++;
    const int nbins = (int)((kmax - kmin) >> s) + 1;
    uint32_t hist[SEL_BINS];
    memset(hist, 0, (size_t)nbins * sizeof(uint32_t));
    for (int j = 0; j < n; j++) hist[(keys[j] - kmin) >> s]++;
    /* each rank's bin and its rank among that bin's keys; the distinct bins' candidates */
    int bin[8], rank[8], gbin[8], goff[8], gcnt[8], group[8], ng = 0, total = 0;
    for (int i = 0; i < nk; i++) {
        int64_t r = ks[i];
        int b = 0;
        while (r >= (int64_t)hist[b]) r -= hist[b++];
        bin[i] = b;
        rank[i] = (int)r;
        int g = 0;
        while (g < ng && gbin[g] != b) g++;
        if (g == ng) {
            gbin[ng] = b;
            goff[ng] = total;
            gcnt[ng] = 0;
            total += (int)hist[b];
            ng++;
        }
        group[i] = g;
    }
    for (int j = 0; j < n; j++) {
        const int b = (int)((keys[j] - kmin) >> s);
        for (int g = 0; g < ng; g++)
            if (b == gbin[g]) {
                cand[goff[g] + gcnt[g]++] = keys[j];
                break;
            }
    }
    for (int i = 0; i < nk; i++) {
        const int g = group[i];
        out[i] = f32_unkey(select_u32(cand + goff[g], gcnt[g], rank[i]));
    }
    (void)bin;
    return 0;
}

/* The flat indices of the pixels with d >= thr (NaN never), in order; returns their count. */
int sd_ge_index(const float *d, int n, float thr, int32_t *idx) {
    int m = 0;
    for (int j = 0; j < n; j++) { /* branch-free: every index stored, kept when it passes */
        idx[m] = j;
        m += d[j] >= thr ? 1 : 0;
    }
    return m;
}

/* The ToF frame's wire encoding (sim/frames.py depth_mm_into): round(depth * 1000) in float32 (half to
 * even, as np.rint), 0 where that is not in (0, 65535] (NaN, inf, <= 0, too far), as uint16. */
VEC_FN void sd_depth_mm(const float *depth, int n, uint16_t *out) {
    for (int j = 0; j < n; j++) {
        const float v = rintf(depth[j] * 1000.0f);
        out[j] = (v > 0.0f && v <= 65535.0f) ? (uint16_t)v : 0;
    }
}
