/* AAMED's hot loops in C (our own implementation; see onboard/detection/aamed.py for the method and
 * the Python/OpenCV fallback this mirrors stage by stage). Loaded with ctypes (sewerdrone/native.py);
 * no Python API is used. The Python wrapper checks dtypes, shapes and contiguity before every call;
 * this file still checks every size it is given and every index it computes.
 *
 * Entry points:
 *   sd_aamed_trace   edge map -> non-branching edge chains and their Douglas–Peucker vertices
 *   sd_aamed_find    blurred image + edge map -> ellipses (chains, DP, arcs, adjacency, candidates,
 *                    cumulative-matrix fitting, validation, duplicate suppression, sub-pixel
 *                    refinement)
 *
 * Return codes: >= 0 success (see each function), negative = error (SD_E*).
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

int sd_abi_version(void) { return 1; }

static void init_tables(void);
static void init_next_dir(void);
/* The lookup tables are filled when the library is loaded (before any thread can call in). */
__attribute__((constructor)) static void init_at_load(void) {
    init_tables();
    init_next_dir();
}

#define SD_EARG (-1)    /* bad argument */
#define SD_ENOMEM (-2)  /* out of memory */
#define SD_ESPACE (-3)  /* an output buffer is too small (the needed size is reported) */

#define PI 3.14159265358979323846
#define MAX_ARCS_NATIVE 8

/* Parameter vector (the order of _NATIVE_PARAMS in aamed_native.py). */
enum {
    P_THETA_FSA, P_LENGTH_RATIO, P_T_VAL, P_DP_EPS, P_MIN_CHAIN, P_GAP, P_TANGENT_TOL, P_MAX_JOIN_TURN,
    P_MAX_ARCS, P_MAX_SUCC, P_MIN_ROOT_SEG, P_MIN_SINGLE_TURN, P_MAX_CAND, P_FIT_TOL, P_MIN_SEMI_MINOR,
    P_MAX_SEMI_MAJOR, P_MIN_AXIS_RATIO, P_MAX_SAMPLES, P_CL_CENTER, P_CL_AXIS, P_CL_ANGLE, P_REFINE,
    P_SHAPE_INDEX, P_CL_MIN_CENTER, P_CL_MIN_AXIS, P_GAP_CHORD, P_T_VAL_SIZE, P_LOC_RADIUS, P_SUPERSET, P_COUNT
};

/* Statistics reported by sd_aamed_find (int64 vector). */
enum {
    ST_STATUS, ST_CHAINS, ST_POINTS, ST_ARCS, ST_ADJACENT, ST_GROUPS, ST_FITTED, ST_VALIDATED, ST_FOUND,
    ST_COUNT
};
/* Status: why nothing was found (0 = ellipses found). */
enum { S_OK = 0, S_NO_CHAINS = 1, S_NO_ARCS = 2, S_NO_GROUPS = 3, S_NO_FITS = 4, S_NO_VALID = 5 };
/* Timings (double vector, ms). */
enum { T_CHAINS, T_ARCS, T_GROUPING, T_FITTING, T_VALIDATION, T_CLUSTERING, T_COUNT };

static double now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
}

/* Working memory: per-thread buffers that grow and are kept between calls (a fresh allocation per
 * frame page-faults every megabyte again, which showed in the timings). sd_aamed_release() frees the
 * calling thread's buffers. */
enum {
    W_BUF, W_WA, W_WB, W_PTS, W_CLO, W_CHI, W_KEEP, W_STACK, W_VIDX, W_VCHAIN,
    W_SX, W_SY, W_EX, W_EY, W_DSX, W_DSY, W_DEX, W_DEY, W_TURN, W_LO, W_HI, W_VLO, W_VHI, W_PHI,
    W_KDIDX, W_HITS, W_SUCCST, W_SUCC, W_GSTART, W_GLEN, W_GFLAT, W_SEENK, W_SEENU, W_SEENK2, W_SEENU2,
    W_DFS, W_PROF, W_GEO, W_ATSLOT, W_CUM, W_ELL, W_SEL, W_ERR, W_DK, W_SCORE, W_SV, W_KEPT, W_MAG, W_MAP,
    W_CSTACK, W_CMAP, W_CDIL, W_CRAW, W_USED, W_KEPTG, W_COUNT
};
typedef struct { void *p; size_t cap; } WsSlot;
static __thread WsSlot ws[W_COUNT];

/* Buffer `slot` with room for n items of `size` bytes; contents undefined (kept when keep != 0). */
static void *ws_get(int slot, size_t n, size_t size, int keep) {
    if (n == 0) n = 1;
    if (n > SIZE_MAX / size / 2) return NULL;
    size_t b = n * size;
    WsSlot *w = &ws[slot];
    if (w->cap < b) {
        size_t nb = b + b / 2;
        void *q = keep ? realloc(w->p, nb) : (free(w->p), malloc(nb));
        if (!q) {
            if (!keep) w->p = NULL, w->cap = 0;
            return NULL;
        }
        w->p = q;
        w->cap = nb;
    }
    return w->p;
}
#define WS(slot, n, type) ((type *)ws_get((slot), (size_t)(n), sizeof(type), 0))
#define WS_KEEP(slot, n, type) ((type *)ws_get((slot), (size_t)(n), sizeof(type), 1))

void sd_aamed_release(void) {
    for (int k = 0; k < W_COUNT; k++) {
        free(ws[k].p);
        ws[k].p = NULL;
        ws[k].cap = 0;
    }
}

/* ---------------------------------------------------------------------------------------------
 * 0. Canny's non-maximum suppression and hysteresis, as cv2.Canny (aperture 3, L1 magnitude) decides
 *    them, on the Sobel derivatives the caller computed (cv2.Sobel, CV_16S, BORDER_REPLICATE):
 *    magnitude |dx| + |dy|; a pixel above floor(low) survives when it is a maximum along its
 *    gradient direction (quantised with tan 22.5° in 15-bit fixed point, the same comparisons);
 *    those above floor(high) seed the edges, which grow through 8-connected survivors. The result
 *    equals cv2.Canny's (a test checks it); its hysteresis here is a flat stack, several times faster.
 * ------------------------------------------------------------------------------------------- */

/* The suppression's loops run about 1.4x as fast with AVX2 (16 lanes of int16): an AVX2 clone where the
 * processor has it, chosen when the library loads (GCC's and clang's target_clones on x86-64). */
#if defined(__x86_64__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define SD_CLONES __attribute__((target_clones("avx2", "default")))
#endif
#endif
#ifndef SD_CLONES
#define SD_CLONES
#endif

static int canny_impl(const int16_t *dx, const int16_t *dy, int h, int w, double low_thresh, double high_thresh, uint8_t *edges);

int sd_canny(const int16_t *dx, const int16_t *dy, int h, int w, double low_thresh, double high_thresh, uint8_t *edges) {
    return canny_impl(dx, dy, h, w, low_thresh, high_thresh, edges);
}

SD_CLONES static int canny_impl(const int16_t *dx, const int16_t *dy, int h, int w, double low_thresh, double high_thresh, uint8_t *edges) {
    if (!dx || !dy || !edges || h < 1 || w < 1 || !(low_thresh == low_thresh) || !(high_thresh == high_thresh)) return SD_EARG;
    if (low_thresh > high_thresh) { double t = low_thresh; low_thresh = high_thresh; high_thresh = t; }
    if (low_thresh < -1e9) low_thresh = -1e9;
    if (high_thresh > 1e9) high_thresh = 1e9;
    int low = (int)floor(low_thresh), high = (int)floor(high_thresh);
    int64_t W2 = (int64_t)w + 2, H2 = (int64_t)h + 2;
    int16_t *mag = WS(W_MAG, W2 * H2, int16_t); /* |dx| + |dy| ≤ 2040 */
    uint8_t *map = WS(W_MAP, W2 * H2, uint8_t);
    if (W2 * H2 >= INT32_MAX) return SD_EARG;
    int32_t *stack = WS(W_CSTACK, (int64_t)h * w + 1, int32_t); /* positions < 2^31 */
    if (!mag || !map || !stack) return SD_ENOMEM;
    memset(mag, 0, (size_t)W2 * sizeof(int16_t));
    memset(mag + (H2 - 1) * W2, 0, (size_t)W2 * sizeof(int16_t));
    memset(map, 1, (size_t)W2);
    memset(map + (H2 - 1) * W2, 1, (size_t)W2);
    for (int64_t y = 0; y < h; y++) {
        int16_t *mr = mag + (y + 1) * W2 + 1;
        const int16_t *xr = dx + y * w, *yr = dy + y * w;
        mr[-1] = mr[w] = 0;
        for (int64_t x = 0; x < w; x++) mr[x] = (int16_t)(abs((int)xr[x]) + abs((int)yr[x]));
        map[(y + 1) * W2] = map[(y + 1) * W2 + w + 1] = 1;
    }
    const int TG22 = (int)(0.4142135623730950488016887242097 * (1 << 15) + 0.5);
    int64_t sp = 0;
    for (int64_t y = 0; y < h; y++) {
        const int16_t *restrict ma = mag + (y + 1) * W2 + 1, *restrict mp = ma - W2, *restrict mn = ma + W2;
        const int16_t *restrict xr = dx + y * w, *restrict yr = dy + y * w;
        uint8_t *restrict pm = map + (y + 1) * W2 + 1;
        /* Branch-free, so that the compiler vectorises it (texture makes every branch a coin toss);
         * int32 suffices: |d| ≤ 1020, so |d| << 16 + |d| · TG22 < 2^31. */
        for (int x = 0; x < w; x++) {
            int m = ma[x], xs = xr[x], ys = yr[x];
            int sx = xs >> 31, sy = ys >> 31;
            int ax = (xs ^ sx) - sx, ay = ((ys ^ sy) - sy) << 15;
            int tg22x = ax * TG22, tg67x = tg22x + (ax << 16);
            int kh = (m > ma[x - 1]) & (m >= ma[x + 1]);
            int kv = (m > mp[x]) & (m >= mn[x]);
            int same = (xs ^ ys) >= 0;
            int kd = (same & (m > mp[x - 1]) & (m > mn[x + 1])) | ((same ^ 1) & (m > mp[x + 1]) & (m > mn[x - 1]));
            int hz = ay < tg22x, vt = ay > tg67x;
            int keep = (m > low) & ((hz & kh) | ((hz ^ 1) & vt & kv) | ((hz ^ 1) & (vt ^ 1) & kd));
            int strong = keep & (m > high);
            pm[x] = (uint8_t)(1 - keep + 2 * strong);
        }
        int64_t base = (y + 1) * W2 + 1, x = 0;
        /* The strong pixels onto the stack, branch-free, 8 at a time where a word holds one (SWAR
         * zero-byte test of pm ^ 2): most words hold none. stack[sp] is written before it counts. */
        for (; x + 8 <= w; x += 8) {
            uint64_t v;
            memcpy(&v, pm + x, 8);
            v ^= 0x0202020202020202ULL;
            if (!((v - 0x0101010101010101ULL) & ~v & 0x8080808080808080ULL)) continue;
            for (int k = 0; k < 8; k++) { stack[sp] = (int32_t)(base + x + k); sp += pm[x + k] == 2; }
        }
        for (; x < w; x++) { stack[sp] = (int32_t)(base + x); sp += pm[x] == 2; }
    }
    const int64_t off[8] = {-W2 - 1, -W2, -W2 + 1, -1, 1, W2 - 1, W2, W2 + 1};
    while (sp > 0) { /* every pixel is pushed at most once (it is 2 from then on): sp ≤ h·w */
        int64_t q = stack[--sp];
        for (int k = 0; k < 8; k++) {
            int64_t r = q + off[k];
            if (!map[r]) { map[r] = 2; stack[sp++] = (int32_t)r; }
        }
    }
    for (int64_t y = 0; y < h; y++) {
        const uint8_t *pm = map + (y + 1) * W2 + 1;
        uint8_t *er = edges + y * w;
        for (int64_t x = 0; x < w; x++) er[x] = pm[x] == 2 ? 255 : 0;
    }
    return 0;
}

/* ---------------------------------------------------------------------------------------------
 * 1. Edge chains: walk the edge map pixel by pixel (8-connected), each pixel used once.
 * ------------------------------------------------------------------------------------------- */

/* Directions 0..7, x right / y down: E, SE, S, SW, W, NW, N, NE (offsets in walk()). */
/* Candidate order relative to the previous step: straight on first, then ever sharper turns. */
static const int TURN_ORDER[7] = {0, 1, -1, 2, -2, 3, -3};

static const int DX8[8] = {1, 1, 0, -1, -1, -1, 0, 1};
static const int DY8[8] = {0, 1, 1, 1, 0, -1, -1, -1};

/* Walk from padded position `pos` = (x, y) (already taken), first trying direction `dir` (-1: none,
 * then E, SE, S, ... in order). Appends the image coordinates (x − 1, y − 1) of the pixels it takes to
 * out[] (pairs; at most cap pixels) and returns their count; *first_dir is the direction of the first
 * step (-1 when none). buf is 1 at unvisited edge pixels and its one-pixel border is 0, so every
 * neighbour of an interior position is inside the buffer. */
static int8_t NEXT_DIR[9][256]; /* [previous direction + 1][mask of free neighbours] -> next (-1: none) */
static int next_dir_ready = 0;
static void init_next_dir(void) {
    if (next_dir_ready) return;
    for (int m = 0; m < 256; m++) {
        NEXT_DIR[0][m] = -1;
        for (int d = 0; d < 8; d++)
            if (m >> d & 1) { NEXT_DIR[0][m] = (int8_t)d; break; }
        for (int dir = 0; dir < 8; dir++) {
            int best = -1;
            for (int k = 0; k < 7; k++) {
                int d = (dir + TURN_ORDER[k] + 8) & 7;
                if (m >> d & 1) { best = d; break; }
            }
            /* A 4-neighbour with a free diagonal beside it, which turns at most 90° from the way
             * in: take the diagonal. The 4-neighbour is a corner of a staircase (Canny's edges are
             * often two pixels thick there), and stepping on it would put a jog into the chain. */
            if (best >= 0 && !(best & 1)) {
                int alt = -1;
                for (int k = 0; k < 5; k++) { /* turns of 0, ±45°, ±90° */
                    int d = (dir + TURN_ORDER[k] + 8) & 7;
                    if ((d & 1) && (m >> d & 1) && (d == ((best + 1) & 7) || d == ((best + 7) & 7))) { alt = d; break; }
                }
                if (alt >= 0) best = alt;
            }
            NEXT_DIR[dir + 1][m] = (int8_t)best;
        }
    }
    next_dir_ready = 1;
}

static int64_t walk(uint8_t *buf, int64_t W2, int64_t pos, int x, int y, int dir, int32_t *out, int64_t cap, int *first_dir) {
    const int64_t off[8] = {1, W2 + 1, W2, W2 - 1, -1, -W2 - 1, -W2, -W2 + 1};
    int64_t n = 0;
    *first_dir = -1;
    while (n < cap) {
        const uint8_t *q = buf + pos; /* buf holds 0/1 */
        unsigned m = (unsigned)q[off[0]] | (unsigned)q[off[1]] << 1 | (unsigned)q[off[2]] << 2 | (unsigned)q[off[3]] << 3 |
                     (unsigned)q[off[4]] << 4 | (unsigned)q[off[5]] << 5 | (unsigned)q[off[6]] << 6 | (unsigned)q[off[7]] << 7;
        int next = NEXT_DIR[dir + 1][m];
        if (next < 0) break;
        pos += off[next];
        x += DX8[next];
        y += DY8[next];
        buf[pos] = 0;
        out[2 * n] = x - 1;
        out[2 * n + 1] = y - 1;
        n++;
        if (*first_dir < 0) *first_dir = next;
        dir = next;
    }
    return n;
}

typedef struct {
    int32_t *pts;    /* (npts, 2) x, y */
    int64_t npts;
    int64_t *clo;    /* chain k: points [clo[k], chi[k]) */
    int64_t *chi;
    int64_t nch;
    int64_t *vidx;   /* DP vertices: indices into pts, chain by chain */
    int64_t *vchain; /* chain of each vertex */
    int64_t nv;
} Chains;

static void chains_free(Chains *c) { memset(c, 0, sizeof(*c)); } /* the buffers stay in ws */

/* Douglas–Peucker of pts[lo..hi) (open polyline; the distance of a point from a segment, so that a
 * closed loop, whose ends are neighbours, is split too): marks kept points in keep[]. Exact integer
 * arithmetic: a point's squared distance times the chord's squared length. stack: 2*(hi-lo). */
static void douglas_peucker(const int32_t *pts, int64_t lo, int64_t hi, double eps, uint8_t *keep, int64_t *stack) {
    int64_t sp = 0;
    keep[lo] = keep[hi - 1] = 1;
    stack[sp++] = lo;
    stack[sp++] = hi - 1;
    while (sp > 0) {
        int64_t e = stack[--sp], s = stack[--sp];
        if (e <= s + 1) continue;
        int64_t ax = pts[2 * s], ay = pts[2 * s + 1];
        int64_t dx = pts[2 * e] - ax, dy = pts[2 * e + 1] - ay, l2 = dx * dx + dy * dy;
        int64_t best = -1, bi = -1;
        for (int64_t k = s + 1; k < e; k++) {
            int64_t px = pts[2 * k] - ax, py = pts[2 * k + 1] - ay, t = px * dx + py * dy, d;
            if (l2 == 0 || t <= 0) {
                d = (px * px + py * py) * (l2 ? l2 : 1);
            } else if (t >= l2) {
                int64_t qx = px - dx, qy = py - dy;
                d = (qx * qx + qy * qy) * l2;
            } else {
                int64_t c = px * dy - py * dx;
                d = c * c;
            }
            if (d > best) { best = d; bi = k; }
        }
        if ((double)best > eps * eps * (double)(l2 ? l2 : 1) && bi > s && bi < e) {
            keep[bi] = 1;
            /* Each push pair splits [s, e] strictly, so the stack never holds more than 2·(hi−lo). */
            stack[sp++] = s; stack[sp++] = bi;
            stack[sp++] = bi; stack[sp++] = e;
        }
    }
}

/* Trace chains of at least min_len pixels in edges (h×w, nonzero = edge), and their DP vertices. */
static int trace_chains(const uint8_t *edges, int h, int w, double min_len, double eps, Chains *out) {
    memset(out, 0, sizeof(*out));
    init_next_dir();
    int64_t W2 = (int64_t)w + 2, H2 = (int64_t)h + 2;
    uint8_t *buf = WS(W_BUF, W2 * H2, uint8_t);
    if (!buf) return SD_ENOMEM;
    int64_t nedge = 0;
    for (int64_t y = 0; y < h; y++) { /* copy into the padded buffer (0/1), counting */
        const uint8_t *row = edges + y * w;
        uint8_t *dst = buf + (y + 1) * W2 + 1;
        dst[-1] = dst[w] = 0; /* left and right borders */
        int64_t cnt = 0;
        for (int64_t x = 0; x < w; x++) {
            uint8_t v = row[x] != 0;
            dst[x] = v;
            cnt += v;
        }
        nedge += cnt;
    }
    memset(buf, 0, (size_t)W2);                 /* top border */
    memset(buf + (H2 - 1) * W2, 0, (size_t)W2); /* bottom border */
    int32_t *wa = WS(W_WA, 2 * (nedge + 1), int32_t);
    int32_t *wb = WS(W_WB, 2 * (nedge + 1), int32_t);
    out->pts = WS(W_PTS, 2 * (nedge + 1), int32_t);
    int64_t chain_cap = nedge + 1;
    out->clo = WS(W_CLO, chain_cap, int64_t);
    out->chi = WS(W_CHI, chain_cap, int64_t);
    if (!buf || !wa || !wb || !out->pts || !out->clo || !out->chi) {
        chains_free(out);
        return SD_ENOMEM;
    }
    int64_t npts = 0, nch = 0, left = nedge;
    for (int64_t y = 1; y <= h && left > 0; y++) {
        uint8_t *row = buf + y * W2;
        for (int64_t x = 1; x <= w; x++) {
            if (!row[x]) {
                uint64_t word; /* skip 8 empty pixels at once (the row's padding keeps the read inside) */
                if (x + 8 <= w + 1) {
                    memcpy(&word, row + x, 8);
                    if (!word) x += 7;
                }
                continue;
            }
            int64_t p = y * W2 + x;
            buf[p] = 0;
            int fa, fb;
            int64_t na = walk(buf, W2, p, (int)x, (int)y, -1, wa, left, &fa);
            /* The other way: start opposite to the first step, so it goes on along the same curve. */
            int64_t nb = walk(buf, W2, p, (int)x, (int)y, fa < 0 ? -1 : (fa + 4) & 7, wb, left - na, &fb);
            int64_t n = na + nb + 1;
            left -= n;
            if ((double)n < min_len || nch >= chain_cap) continue;
            int32_t *o = out->pts + 2 * npts;
            for (int64_t k = nb - 1; k >= 0; k--) { *o++ = wb[2 * k]; *o++ = wb[2 * k + 1]; }
            *o++ = (int32_t)(x - 1);
            *o++ = (int32_t)(y - 1);
            memcpy(o, wa, (size_t)na * 2 * sizeof(int32_t));
            out->clo[nch] = npts;
            npts += n;
            out->chi[nch] = npts;
            nch++;
        }
    }
    out->npts = npts;
    out->nch = nch;
    /* Douglas–Peucker per chain. */
    uint8_t *keep = WS(W_KEEP, npts + 1, uint8_t);
    int64_t *stack = WS(W_STACK, 2 * (npts + 1), int64_t);
    if (!keep || !stack) { chains_free(out); return SD_ENOMEM; }
    memset(keep, 0, (size_t)npts + 1);
    int64_t nv = 0;
    for (int64_t c = 0; c < nch; c++) {
        douglas_peucker(out->pts, out->clo[c], out->chi[c], eps, keep, stack);
        for (int64_t k = out->clo[c]; k < out->chi[c]; k++) nv += keep[k];
    }
    out->vidx = WS(W_VIDX, nv, int64_t);
    out->vchain = WS(W_VCHAIN, nv, int64_t);
    if (!out->vidx || !out->vchain) { chains_free(out); return SD_ENOMEM; }
    nv = 0;
    for (int64_t c = 0; c < nch; c++)
        for (int64_t k = out->clo[c]; k < out->chi[c]; k++)
            if (keep[k]) { out->vidx[nv] = k; out->vchain[nv] = c; nv++; }
    out->nv = nv;
    return 0;
}

/* Public tracer (tests, and the Python stages on native chains). Outputs: pts (cap_pts, 2) int32,
 * chain bounds (cap_chains, 2) int64 [lo, hi), DP vertex indices (cap_v) int64; counts[3] = numbers
 * of points, chains, vertices. Returns 0, or SD_ESPACE with the needed counts when a buffer is short. */
int sd_aamed_trace(const uint8_t *edges, int h, int w, double min_len, double eps,
                   int32_t *pts, int64_t cap_pts, int64_t *bounds, int64_t cap_chains,
                   int64_t *vidx, int64_t cap_v, int64_t *counts) {
    if (!edges || !pts || !bounds || !vidx || !counts || h < 1 || w < 1 || !(eps > 0) || !(min_len >= 0))
        return SD_EARG;
    Chains c;
    int rc = trace_chains(edges, h, w, min_len, eps, &c);
    if (rc < 0) return rc;
    counts[0] = c.npts; counts[1] = c.nch; counts[2] = c.nv;
    if (c.npts > cap_pts || c.nch > cap_chains || c.nv > cap_v) { chains_free(&c); return SD_ESPACE; }
    memcpy(pts, c.pts, (size_t)c.npts * 2 * sizeof(int32_t));
    for (int64_t k = 0; k < c.nch; k++) { bounds[2 * k] = c.clo[k]; bounds[2 * k + 1] = c.chi[k]; }
    memcpy(vidx, c.vidx, (size_t)c.nv * sizeof(int64_t));
    chains_free(&c);
    return 0;
}

/* ---------------------------------------------------------------------------------------------
 * 2. Arcs: DP segments joined while they turn the same way, by at most θ_fsa, with lengths within λ.
 * ------------------------------------------------------------------------------------------- */

typedef struct {
    int64_t n;
    double *Sx, *Sy, *Ex, *Ey, *dsx, *dsy, *dex, *dey, *turn;
    int64_t *lo, *hi, *vlo, *vhi; /* point range [lo, hi] in pts, vertex range [vlo, vhi] */
} Arcs;

static void arcs_free(Arcs *a) { memset(a, 0, sizeof(*a)); } /* the buffers stay in ws */

static int arcs_alloc(Arcs *a, int64_t cap) {
    memset(a, 0, sizeof(*a));
    double **d[] = {&a->Sx, &a->Sy, &a->Ex, &a->Ey, &a->dsx, &a->dsy, &a->dex, &a->dey, &a->turn};
    int64_t **i[] = {&a->lo, &a->hi, &a->vlo, &a->vhi};
    int ok = 1;
    for (int k = 0; k < 9; k++) ok &= (*d[k] = WS(W_SX + k, cap, double)) != NULL;
    for (int k = 0; k < 4; k++) ok &= (*i[k] = WS(W_LO + k, cap, int64_t)) != NULL;
    if (!ok) { arcs_free(a); return SD_ENOMEM; }
    return 0;
}

static inline double hyp(double x, double y) { return sqrt(x * x + y * y); }

static double sgn(double v) { return v > 0 ? 1.0 : (v < 0 ? -1.0 : 0.0); }

static void emit_arc(const Chains *c, const double *phi, int64_t f, int64_t l, Arcs *A) {
    /* Segments f..l (segment k joins vertex k and k + 1), junction k between segments k and k + 1. */
    if (l - f + 1 < 2) return;
    double turn = 0;
    for (int64_t j = f; j < l; j++) turn += phi[j];
    if (!(fabs(turn) > 0.05)) return;
    int64_t n = A->n;
    int64_t vlo = f, vhi = l + 1;
    int64_t lo = c->vidx[vlo], hi = c->vidx[vhi];
    const int32_t *P = c->pts;
    double sx = P[2 * lo], sy = P[2 * lo + 1], ex = P[2 * hi], ey = P[2 * hi + 1];
    double fx = P[2 * c->vidx[f + 1]] - P[2 * c->vidx[f]], fy = P[2 * c->vidx[f + 1] + 1] - P[2 * c->vidx[f] + 1];
    double gx = P[2 * c->vidx[l + 1]] - P[2 * c->vidx[l]], gy = P[2 * c->vidx[l + 1] + 1] - P[2 * c->vidx[l] + 1];
    double fl = fmax(hyp(fx, fy), 1e-9), gl = fmax(hyp(gx, gy), 1e-9);
    double dsx = fx / fl, dsy = fy / fl, dex = gx / gl, dey = gy / gl;
    if (turn < 0) { /* orient every arc to turn with a positive cross product */
        double t;
        t = sx; sx = ex; ex = t;
        t = sy; sy = ey; ey = t;
        double a0 = -dex, a1 = -dey, b0 = -dsx, b1 = -dsy;
        dsx = a0; dsy = a1; dex = b0; dey = b1;
    }
    A->Sx[n] = sx; A->Sy[n] = sy; A->Ex[n] = ex; A->Ey[n] = ey;
    A->dsx[n] = dsx; A->dsy[n] = dsy; A->dex[n] = dex; A->dey[n] = dey;
    A->turn[n] = fabs(turn);
    A->lo[n] = lo; A->hi[n] = hi; A->vlo[n] = vlo; A->vhi[n] = vhi;
    A->n = n + 1;
}

/* Segments are indexed by their first vertex (vertex k to k + 1 when both are in one chain). */
static int make_arcs(const Chains *c, const double *p, Arcs *A) {
    int64_t nv = c->nv;
    int rc = arcs_alloc(A, nv / 2 + 1);
    double *phi = WS(W_PHI, nv + 1, double);
    if (rc < 0 || !phi) { arcs_free(A); return SD_ENOMEM; }
    const int32_t *P = c->pts;
    double theta = p[P_THETA_FSA], lam = p[P_LENGTH_RATIO];
    int64_t v = 0;
    while (v < nv) {
        int64_t ch = c->vchain[v], v_end = v;
        while (v_end + 1 < nv && c->vchain[v_end + 1] == ch) v_end++;
        /* Vertices v..v_end: segments v..v_end-1, junctions v..v_end-2. */
        int64_t f = v;
        double running = 0;
        for (int64_t j = v; j + 1 < v_end; j++) {
            int64_t a = c->vidx[j], b = c->vidx[j + 1], d = c->vidx[j + 2];
            double v0x = P[2 * b] - P[2 * a], v0y = P[2 * b + 1] - P[2 * a + 1];
            double v1x = P[2 * d] - P[2 * b], v1y = P[2 * d + 1] - P[2 * b + 1];
            double cr = v0x * v1y - v0y * v1x, dt = v0x * v1x + v0y * v1y;
            double ph = atan2(cr, dt);
            phi[j] = ph;
            double l0 = hyp(v0x, v0y), l1 = hyp(v1x, v1y);
            double ratio = fmax(l0, l1) / fmax(fmin(l0, l1), 1e-9);
            int hard = fabs(ph) > theta || ratio > lam;
            int brk = hard;
            if (hard) {
                running = 0;
            } else if (fabs(ph) >= 0.02) {
                double s = sgn(ph);
                if (running != 0 && s != running) brk = 1; /* convexity: a turn against the arc */
                running = s;
            }
            if (brk) {
                emit_arc(c, phi, f, j, A);
                f = j + 1;
            }
        }
        if (v_end > v) emit_arc(c, phi, f, v_end - 1, A);
        v = v_end + 1;
    }
    return 0;
}

/* ---------------------------------------------------------------------------------------------
 * 3. Arc adjacency: a KD-tree over arc starts, queried at every arc end.
 * ------------------------------------------------------------------------------------------- */

typedef struct { int32_t *idx; const double *c[2]; int64_t n; } KDTree;

/* Wirth's selection: idx[lo..hi] reordered so that idx[k] holds the k-th coordinate, smaller left. */
static void kd_select(int32_t *idx, const double *c, int64_t lo, int64_t hi, int64_t k) {
    while (lo < hi) {
        double x = c[idx[k]];
        int64_t i = lo, j = hi;
        do {
            while (c[idx[i]] < x) i++;
            while (x < c[idx[j]]) j--;
            if (i <= j) { int32_t t = idx[i]; idx[i] = idx[j]; idx[j] = t; i++; j--; }
        } while (i <= j);
        if (j < k) lo = i;
        if (k < i) hi = j;
    }
}

#define KD_LEAF 8
static void kd_build(KDTree *t, int64_t lo, int64_t hi, int depth) { /* [lo, hi) */
    while (hi - lo > KD_LEAF) {
        int64_t m = lo + (hi - lo) / 2;
        kd_select(t->idx, t->c[depth & 1], lo, hi - 1, m);
        kd_build(t, lo, m, depth + 1);
        lo = m + 1;
        depth++;
    }
}

typedef struct { double d; int32_t j; } Hit;

/* Every point within r of (qx, qy) (inclusive), appended to hits (capacity n of the tree). */
static void kd_query(const KDTree *t, int64_t lo, int64_t hi, int depth, double qx, double qy, double r,
                     Hit *hits, int64_t *nh) {
    while (hi - lo > KD_LEAF) {
        int64_t m = lo + (hi - lo) / 2;
        int32_t j = t->idx[m];
        double dx = t->c[0][j] - qx, dy = t->c[1][j] - qy, d = sqrt(dx * dx + dy * dy);
        if (d <= r) { hits[*nh].d = d; hits[*nh].j = j; (*nh)++; }
        double diff = (depth & 1 ? qy : qx) - t->c[depth & 1][j];
        if (diff <= r) kd_query(t, lo, m, depth + 1, qx, qy, r, hits, nh);
        if (diff < -r) return;
        lo = m + 1;
        depth++;
    }
    for (int64_t k = lo; k < hi; k++) {
        int32_t j = t->idx[k];
        double dx = t->c[0][j] - qx, dy = t->c[1][j] - qy, d = sqrt(dx * dx + dy * dy);
        if (d <= r) { hits[*nh].d = d; hits[*nh].j = j; (*nh)++; }
    }
}

#define CHORD_TOL_PX 2.0

/* Arc j's ends lie on the inner side of arc i's chord and of its two end tangents. */
static int region_ok(const Arcs *A, int64_t i, int64_t j, double sin_tol) {
    double cx = A->Ex[i] - A->Sx[i], cy = A->Ey[i] - A->Sy[i];
    double cn = fmax(hyp(cx, cy), 1e-9);
    for (int e = 0; e < 2; e++) {
        double X = e ? A->Ex[j] : A->Sx[j], Y = e ? A->Ey[j] : A->Sy[j];
        if ((cx * (Y - A->Sy[i]) - cy * (X - A->Sx[i])) / cn < -CHORD_TOL_PX) return 0;
    }
    for (int e = 0; e < 2; e++) {
        double X = e ? A->Ex[j] : A->Sx[j], Y = e ? A->Ey[j] : A->Sy[j];
        double rx = X - A->Ex[i], ry = Y - A->Ey[i], rn = hyp(rx, ry);
        if (!(rn < 3.0) && A->dex[i] * ry - A->dey[i] * rx < -sin_tol * rn) return 0;
        rx = X - A->Sx[i]; ry = Y - A->Sy[i]; rn = hyp(rx, ry);
        if (!(rn < 3.0) && A->dsx[i] * ry - A->dsy[i] * rx < -sin_tol * rn) return 0;
    }
    return 1;
}

/* Region and curvature constraints for j following i at distance gap. */
static int pair_ok(const Arcs *A, int64_t i, int64_t j, double gap, const double *p) {
    /* Every test must pass; the cheap ones run first (the junction angle needs an atan2). */
    double tol = p[P_TANGENT_TOL], sin_tol = sin(tol);
    if (!(A->turn[i] + A->turn[j] <= 2 * PI + tol)) return 0;
    double gx = A->Sx[j] - A->Ex[i], gy = A->Sy[j] - A->Ey[i], gn = fmax(hyp(gx, gy), 1e-9);
    if (!(gap < 3.0 || (A->dex[i] * gy - A->dey[i] * gx) / gn >= -sin_tol)) return 0;
    if (!region_ok(A, i, j, sin_tol) || !region_ok(A, j, i, sin_tol)) return 0;
    double psi = atan2(A->dex[i] * A->dsy[j] - A->dey[i] * A->dsx[j], A->dex[i] * A->dsx[j] + A->dey[i] * A->dsy[j]);
    if (!(psi >= -tol && psi <= p[P_MAX_JOIN_TURN])) return 0;
    return A->turn[i] + A->turn[j] + fmax(psi, 0.0) <= 2 * PI + tol;
}

static int hit_cmp(const void *a, const void *b) {
    const Hit *x = a, *y = b;
    if (x->d != y->d) return x->d < y->d ? -1 : 1;
    return (x->j > y->j) - (x->j < y->j);
}

/* Successor lists (CSR), nearest first, at most max_succ per arc. */
static int adjacency(const Arcs *A, const double *p, int64_t **succ_start, int32_t **succ, int64_t *n_adjacent) {
    int64_t n = A->n;
    int64_t ms = (int64_t)p[P_MAX_SUCC];
    if (ms < 0) ms = 0;
    KDTree t = {WS(W_KDIDX, n, int32_t), {A->Sx, A->Sy}, n};
    Hit *hits = WS(W_HITS, n, Hit);
    int64_t *st = WS(W_SUCCST, n + 1, int64_t);
    int64_t cap = n * (ms < 64 ? ms : 64) + 1;
    int32_t *sc = WS(W_SUCC, cap, int32_t);
    if (!t.idx || !hits || !st || !sc) return SD_ENOMEM;
    for (int64_t k = 0; k < n; k++) t.idx[k] = (int32_t)k;
    kd_build(&t, 0, n, 0);
    int64_t m = 0, nadj = 0;
    for (int64_t i = 0; i < n; i++) {
        st[i] = m;
        int64_t nh = 0;
        /* A gap is bridged within the L1 chords of both arcs (the paper's code: the first arc's), or P_GAP. */
        double chord_i = p[P_GAP_CHORD] * (fabs(A->Ex[i] - A->Sx[i]) + fabs(A->Ey[i] - A->Sy[i]));
        kd_query(&t, 0, n, 0, A->Ex[i], A->Ey[i], fmax(p[P_GAP], chord_i), hits, &nh);
        int64_t k2 = 0;
        for (int64_t k = 0; k < nh; k++) {
            int32_t j = hits[k].j;
            double chord_j = p[P_GAP_CHORD] * (fabs(A->Ex[j] - A->Sx[j]) + fabs(A->Ey[j] - A->Sy[j]));
            if (j != i && hits[k].d <= fmax(p[P_GAP], fmin(chord_i, chord_j)) && pair_ok(A, i, j, hits[k].d, p)) hits[k2++] = hits[k];
        }
        nadj += k2;
        qsort(hits, (size_t)k2, sizeof(Hit), hit_cmp);
        for (int64_t k = 0; k < k2 && k < ms; k++) {
            if (m >= cap) { /* grow (only when max_succ > 64) */
                int32_t *g = WS_KEEP(W_SUCC, 2 * cap, int32_t);
                if (!g) return SD_ENOMEM;
                sc = g; cap *= 2;
            }
            sc[m++] = hits[k].j;
        }
    }
    st[n] = m;
    *succ_start = st; *succ = sc; *n_adjacent = nadj;
    return 0;
}

/* ---------------------------------------------------------------------------------------------
 * 4. Candidates: posterior arc search with bidirectional verification (depth first).
 * ------------------------------------------------------------------------------------------- */

typedef struct { int32_t *flat; int64_t *start; int32_t *len; int64_t n, cap, flat_cap; } Groups;

static int groups_push(Groups *g, const int32_t *arcs, int len) {
    if (g->n >= g->cap) {
        int64_t nc = 2 * g->cap + 16;
        int64_t *s = WS_KEEP(W_GSTART, nc, int64_t);
        if (!s) return SD_ENOMEM;
        g->start = s;
        int32_t *l = WS_KEEP(W_GLEN, nc, int32_t);
        if (!l) return SD_ENOMEM;
        g->len = l;
        g->cap = nc;
    }
    int64_t at = g->n ? g->start[g->n - 1] + g->len[g->n - 1] : 0;
    if (at + len > g->flat_cap) {
        int64_t nc = 2 * g->flat_cap + 64 + len;
        int32_t *f = WS_KEEP(W_GFLAT, nc, int32_t);
        if (!f) return SD_ENOMEM;
        g->flat = f;
        g->flat_cap = nc;
    }
    memcpy(g->flat + at, arcs, (size_t)len * sizeof(int32_t));
    g->start[g->n] = at;
    g->len[g->n] = len;
    g->n++;
    return 0;
}

/* Hash set of arc sets (sorted, padded with -1 to MAX_ARCS_NATIVE). */
typedef struct { int32_t *keys; uint8_t *used; int64_t cap, n; } Seen;

static uint64_t key_hash(const int32_t *k) {
    uint64_t h = 1469598103934665603ULL;
    for (int i = 0; i < MAX_ARCS_NATIVE && k[i] >= 0; i++) {
        h ^= (uint64_t)(uint32_t)k[i];
        h *= 1099511628211ULL;
        h ^= h >> 29;
    }
    return h;
}

static int seen_grow(Seen *s) {
    int64_t nc = s->cap ? 2 * s->cap : 1024;
    int32_t *keys = WS(W_SEENK2, nc * MAX_ARCS_NATIVE, int32_t);
    uint8_t *used = WS(W_SEENU2, nc, uint8_t);
    if (!keys || !used) return SD_ENOMEM;
    memset(used, 0, (size_t)nc);
    for (int64_t i = 0; i < s->cap; i++) {
        if (!s->used[i]) continue;
        const int32_t *k = s->keys + i * MAX_ARCS_NATIVE;
        uint64_t h = key_hash(k) & (uint64_t)(nc - 1);
        while (used[h]) h = (h + 1) & (uint64_t)(nc - 1);
        used[h] = 1;
        memcpy(keys + h * MAX_ARCS_NATIVE, k, MAX_ARCS_NATIVE * sizeof(int32_t));
    }
    WsSlot t = ws[W_SEENK]; ws[W_SEENK] = ws[W_SEENK2]; ws[W_SEENK2] = t; /* the new table becomes current */
    t = ws[W_SEENU]; ws[W_SEENU] = ws[W_SEENU2]; ws[W_SEENU2] = t;
    s->keys = keys; s->used = used; s->cap = nc;
    return 0;
}

/* 1 when newly added, 0 when already present, < 0 on error. */
static int seen_add(Seen *s, const int32_t *group, int len) {
    int32_t k[MAX_ARCS_NATIVE];
    for (int i = 0; i < MAX_ARCS_NATIVE; i++) k[i] = i < len ? group[i] : -1;
    for (int i = 1; i < len; i++) { /* insertion sort */
        int32_t v = k[i];
        int j = i - 1;
        while (j >= 0 && k[j] > v) { k[j + 1] = k[j]; j--; }
        k[j + 1] = v;
    }
    if (2 * (s->n + 1) > s->cap) {
        int rc = seen_grow(s);
        if (rc < 0) return rc;
    }
    uint64_t mask = (uint64_t)(s->cap - 1), h = key_hash(k) & mask;
    while (s->used[h]) {
        if (memcmp(s->keys + h * MAX_ARCS_NATIVE, k, sizeof(k)) == 0) return 0;
        h = (h + 1) & mask;
    }
    s->used[h] = 1;
    memcpy(s->keys + h * MAX_ARCS_NATIVE, k, sizeof(k));
    s->n++;
    return 1;
}

typedef struct { int32_t g[MAX_ARCS_NATIVE]; int len; double total; } Entry;

static int candidates(const Arcs *A, const int64_t *ss, const int32_t *sc, const double *p, Groups *out) {
    int64_t n = A->n;
    int64_t limit = (int64_t)p[P_MAX_CAND];
    int max_arcs = (int)p[P_MAX_ARCS];
    double max_turn = 2 * PI + p[P_TANGENT_TOL], min_turn = p[P_MIN_SINGLE_TURN], sin_tol = sin(p[P_TANGENT_TOL]);
    int64_t min_root = (int64_t)p[P_MIN_ROOT_SEG];
    for (int64_t a = 0; a < n; a++) {
        if (A->turn[a] >= min_turn && A->vhi[a] - A->vlo[a] >= min_root) {
            int32_t g = (int32_t)a;
            if (groups_push(out, &g, 1) < 0) return SD_ENOMEM;
        }
    }
    Seen seen = {0};
    int64_t scap = 64, sp = 0;
    Entry *stack = WS(W_DFS, scap, Entry);
    if (!stack) return SD_ENOMEM;
    int rc = 0;
    for (int64_t a = 0; a < n && rc == 0; a++) {
        if (ss[a + 1] == ss[a] || A->vhi[a] - A->vlo[a] < min_root) continue;
        sp = 0;
        stack[sp].g[0] = (int32_t)a; stack[sp].len = 1; stack[sp].total = A->turn[a]; sp++;
        while (sp > 0) {
            Entry e = stack[--sp];
            if (e.len >= 2) {
                int added = seen_add(&seen, e.g, e.len);
                if (added < 0) { rc = SD_ENOMEM; break; }
                if (!added) continue;
                if (e.total >= min_turn) {
                    if (groups_push(out, e.g, e.len) < 0) { rc = SD_ENOMEM; break; }
                    if (out->n >= limit) { rc = 1; break; }
                }
            }
            if (e.len >= max_arcs) continue;
            int32_t last = e.g[e.len - 1];
            for (int64_t s = ss[last]; s < ss[last + 1]; s++) {
                int32_t c = sc[s];
                int in = 0;
                for (int k = 0; k < e.len; k++) in |= e.g[k] == c;
                if (in) continue;
                double t = e.total + A->turn[c];
                if (t > max_turn) continue;
                int ok = 1; /* bidirectional verification against every arc but the last */
                for (int k = 0; k + 1 < e.len && ok; k++)
                    ok = region_ok(A, c, e.g[k], sin_tol) && region_ok(A, e.g[k], c, sin_tol);
                if (!ok) continue;
                if (sp >= scap) {
                    Entry *g2 = WS_KEEP(W_DFS, 2 * scap, Entry);
                    if (!g2) { rc = SD_ENOMEM; break; }
                    stack = g2; scap *= 2;
                }
                Entry ne = e;
                ne.g[ne.len++] = c;
                ne.total = t;
                stack[sp++] = ne;
            }
            if (rc) break;
        }
    }

    return rc < 0 ? rc : 0;
}

/* ---------------------------------------------------------------------------------------------
 * 5. Fitting: cumulative moments at the arc ends, direct least-squares ellipse fits.
 * ------------------------------------------------------------------------------------------- */

/* Monomials x^p y^q, p + q ≤ 4, in the order (p, q) for p in 0..4 for q in 0..4 - p. */
static int MONO_INDEX[5][5];
static int S_INDEX[6][6];
static const int D_POW[6][2] = {{2, 0}, {1, 1}, {0, 2}, {1, 0}, {0, 1}, {0, 0}};
static int tables_ready = 0;
static void init_tables(void) {
    if (tables_ready) return;
    int k = 0;
    for (int pp = 0; pp < 5; pp++)
        for (int q = 0; q < 5 - pp; q++) MONO_INDEX[pp][q] = k++;
    for (int a = 0; a < 6; a++)
        for (int b = 0; b < 6; b++) S_INDEX[a][b] = MONO_INDEX[D_POW[a][0] + D_POW[b][0]][D_POW[a][1] + D_POW[b][1]];
    tables_ready = 1;
}

static void monomials(double x, double y, double m[15]) {
    double xp[5] = {1, x, x * x, x * x * x, 0}, yp[5] = {1, y, y * y, y * y * y, 0};
    xp[4] = xp[2] * xp[2];
    yp[4] = yp[2] * yp[2];
    for (int pp = 0; pp < 5; pp++)
        for (int q = 0; q < 5 - pp; q++) m[MONO_INDEX[pp][q]] = xp[pp] * yp[q];
}

/* Solve A X = B for 3×3 A and 3 right-hand sides (columns of B), partial pivoting. */
static int solve3(double A[3][3], double B[3][3]) {
    for (int c = 0; c < 3; c++) {
        int piv = c;
        for (int r = c + 1; r < 3; r++)
            if (fabs(A[r][c]) > fabs(A[piv][c])) piv = r;
        if (A[piv][c] == 0 || !isfinite(A[piv][c])) return 0;
        if (piv != c)
            for (int k = 0; k < 3; k++) {
                double t = A[c][k]; A[c][k] = A[piv][k]; A[piv][k] = t;
                t = B[c][k]; B[c][k] = B[piv][k]; B[piv][k] = t;
            }
        for (int r = c + 1; r < 3; r++) {
            double f = A[r][c] / A[c][c];
            for (int k = c; k < 3; k++) A[r][k] -= f * A[c][k];
            for (int k = 0; k < 3; k++) B[r][k] -= f * B[c][k];
        }
    }
    for (int c = 2; c >= 0; c--)
        for (int k = 0; k < 3; k++) {
            double s = B[c][k];
            for (int r = c + 1; r < 3; r++) s -= A[c][r] * B[r][k];
            B[c][k] = s / A[c][c];
        }
    return 1;
}

/* Direct least-squares ellipse fit of a scatter matrix S (6×6) of [x², xy, y², x, y, 1]
 * (Halíř–Flusser; the one positive eigenvalue of C1⁻¹ S_r as the largest root of its cubic). */
static int direct_fit(const double S[6][6], double conic[6]) {
    double S3[3][3], T[3][3];
    double tr3 = S[3][3] + S[4][4] + S[5][5], reg = 1e-12 * tr3;
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++) {
            S3[r][c] = S[3 + r][3 + c] + (r == c ? reg : 0.0);
            T[r][c] = S[c][3 + r]; /* S2ᵀ */
        }
    if (!solve3(S3, T)) return 0;
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++) T[r][c] = -T[r][c];
    double R[3][3];
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++) {
            double s = S[r][c];
            for (int k = 0; k < 3; k++) s += S[r][3 + k] * T[k][c];
            R[r][c] = s;
        }
    double m00 = 0.5 * R[2][0], m01 = 0.5 * R[2][1], m02 = 0.5 * R[2][2];
    double m10 = -R[1][0], m11 = -R[1][1], m12 = -R[1][2];
    double m20 = 0.5 * R[0][0], m21 = 0.5 * R[0][1], m22 = 0.5 * R[0][2];
    double tr = m00 + m11 + m22;
    double c2 = m00 * m11 - m01 * m10 + m00 * m22 - m02 * m20 + m11 * m22 - m12 * m21;
    double det = m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20);
    double pp = c2 - tr * tr / 3.0;
    double q = -2.0 * tr * tr * tr / 27.0 + tr * c2 / 3.0 - det;
    double r = sqrt(fmax(-pp / 3.0, 0.0));
    double arg = r > 0 ? -q / (2.0 * r * r * r) : 0.0;
    if (arg < -1) arg = -1; else if (arg > 1) arg = 1;
    double lam = 2.0 * r * cos(acos(arg) / 3.0) + tr / 3.0;
    double f = ((lam - tr) * lam + c2) * lam - det, fp = (3.0 * lam - 2.0 * tr) * lam + c2;
    if (fabs(fp) > 0) lam -= f / fp;
    double a00 = m00 - lam, a11 = m11 - lam, a22 = m22 - lam;
    double cand[3][3] = {
        {m01 * m12 - m02 * a11, m02 * m10 - a00 * m12, a00 * a11 - m01 * m10},
        {m01 * a22 - m02 * m21, m02 * m20 - a00 * a22, a00 * m21 - m01 * m20},
        {a11 * a22 - m12 * m21, m12 * m20 - m10 * a22, m10 * m21 - a11 * m20},
    };
    int best = 0;
    double bn = -1;
    for (int k = 0; k < 3; k++) {
        double nn = cand[k][0] * cand[k][0] + cand[k][1] * cand[k][1] + cand[k][2] * cand[k][2];
        if (nn > bn) { bn = nn; best = k; }
    }
    double sc = sqrt(fmax(bn, 1e-300));
    double a1[3];
    for (int k = 0; k < 3; k++) {
        a1[k] = cand[best][k] / sc;
        if (!isfinite(a1[k])) a1[k] = 0;
    }
    double cond = 4 * a1[0] * a1[2] - a1[1] * a1[1];
    for (int k = 0; k < 3; k++) conic[k] = a1[k];
    for (int k = 0; k < 3; k++) conic[3 + k] = T[k][0] * a1[0] + T[k][1] * a1[1] + T[k][2] * a1[2];
    return isfinite(cond) && cond > 0 && lam > 0;
}

typedef struct { double cx, cy, a, b, ang; int ok; } Ell;

static double pymod(double x, double m) {
    double r = fmod(x, m);
    if (r != 0 && ((r < 0) != (m < 0))) r += m;
    return r;
}

/* Centre, semi-axes (a ≥ b) and angle of a conic fitted in coordinates (x − x0)/s, (y − y0)/s. */
static Ell conic_params(const double c[6], double x0, double y0, double s) {
    Ell e;
    double A = c[0], B = c[1], C = c[2], D = c[3], E = c[4], F = c[5];
    double det = 4 * A * C - B * B;
    double xc = (B * E - 2 * C * D) / det, yc = (B * D - 2 * A * E) / det;
    double F0 = F + 0.5 * (D * xc + E * yc);
    double root = sqrt(((A - C) / 2) * ((A - C) / 2) + (B / 2) * (B / 2));
    double lb = (A + C) / 2 + root, ls = (A + C) / 2 - root;
    double theta = 0.5 * atan2(B, A - C);
    double at = sqrt(-F0 / lb), ap = sqrt(-F0 / ls);
    e.ok = det > 0 && isfinite(at) && isfinite(ap) && at > 0 && ap > 0;
    int swap = at < ap;
    double a = swap ? ap : at, b = swap ? at : ap, ang = swap ? theta + PI / 2 : theta;
    ang = pymod(ang + PI / 2, PI) - PI / 2;
    e.cx = xc * s + x0;
    e.cy = yc * s + y0;
    e.a = isnan(a) ? 0.0 : a * s;
    e.b = isnan(b) ? 0.0 : b * s;
    e.ang = isnan(ang) ? 0.0 : ang;
    if (isinf(e.a)) e.a = e.a > 0 ? 1.79769313486231571e308 : -1.79769313486231571e308;
    if (isinf(e.b)) e.b = e.b > 0 ? 1.79769313486231571e308 : -1.79769313486231571e308;
    return e;
}

static void scatter_from_moments(const double m[15], double S[6][6]) {
    for (int a = 0; a < 6; a++)
        for (int b = 0; b < 6; b++) S[a][b] = m[S_INDEX[a][b]];
}

/* Approximate distance of (x, y) from an ellipse (radial approximation). */
static double ellipse_distance(double x, double y, const Ell *e, double c, double s) {
    double dx = x - e->cx, dy = y - e->cy, u = c * dx + s * dy, v = -s * dx + c * dy;
    double rho = sqrt((u / e->a) * (u / e->a) + (v / e->b) * (v / e->b));
    double r = hyp(u, v);
    return fabs(rho - 1) * r / fmax(rho, 1e-9);
}

/* ---------------------------------------------------------------------------------------------
 * 6. Validation: location, gradient and weight indexes on samples of each ellipse.
 * ------------------------------------------------------------------------------------------- */

/* dil: the chain pixels dilated by 3×3; raw: the chain pixels; loc_r: the location index's radius (0: dil). */
typedef struct { const uint8_t *blur, *edges, *dil, *mask, *raw; int h, w; double loc_r; } Image;

/* An edge pixel in the 3×3 neighbourhood (the dilated edge map; x, y inside the image). */
static inline int near_edge(const Image *im, int64_t x, int64_t y) { return im->dil[y * im->w + x] != 0; }

static double ramanujan(double a, double b) { return PI * (3 * (a + b) - sqrt((3 * a + b) * (a + 3 * b))); }

/* The acceptance threshold of an ellipse: T_val + k / sqrt(n), n its full validation's sample count
 * (the perimeter in px, 16 to max_samples): the mean of fewer samples is noisier, so a small ellipse
 * needs a higher score to be as unlikely by chance as a large one. */
static double threshold_of(const Ell *e, const double *p) {
    if (!(p[P_T_VAL_SIZE] > 0)) return p[P_T_VAL];
    double per = rint(ramanujan(e->a, e->b)), mx = p[P_MAX_SAMPLES];
    double n = !(per == per) ? mx : (per < 16 ? 16 : (per > mx ? mx : per));
    return p[P_T_VAL] + p[P_T_VAL_SIZE] / sqrt(n);
}

static double validate_one(const Image *im, const Ell *e, int max_samples) {
    double per = rint(ramanujan(e->a, e->b));
    int64_t ns = !(per == per) ? max_samples : (per < 16 ? 16 : (per > max_samples ? max_samples : (int64_t)per));
    double c = cos(e->ang), s = sin(e->ang), A = e->a, B = e->b;
    double m = fmax(B / A, 0.4);
    double num = 0, den = 0, nin = 0;
    int w = im->w, h = im->h;
    /* cos, sin of t = 2πk/ns by rotation (exact restarts every 64 samples keep the error ~1e-15). */
    double dc = cos(2 * PI / (double)ns), ds = sin(2 * PI / (double)ns), ct = 1, st = 0;
    for (int64_t k = 0; k < ns; k++) {
        if (k & 63) {
            double c2 = ct * dc - st * ds;
            st = st * dc + ct * ds;
            ct = c2;
        } else {
            double t = 2 * PI * (double)k / (double)ns;
            ct = cos(t); st = sin(t);
        }
        double ex = A * ct, ey = B * st;
        double x = e->cx + c * ex - s * ey, y = e->cy + s * ex + c * ey;
        double xr = rint(x), yr = rint(y);
        if (!(xr >= 1 && xr < w - 1 && yr >= 1 && yr < h - 1)) continue;
        int64_t xi = (int64_t)xr, yi = (int64_t)yr;
        if (im->mask && !im->mask[yi * w + xi]) continue;
        nin += 1;
        double wgt = m / (m * m * ct * ct + st * st);
        double sc = 0.5;
        if (near_edge(im, xi, yi)) {
            /* Location credit: 1 (the paper's binary index: an edge pixel in the 3×3), or with loc_r > 0
             * falling linearly from 1 on an edge pixel's centre to 0 at loc_r px (≤ 1.5: the 3×3 holds
             * every pixel centre that near). */
            double loc = 1.0;
            if (im->loc_r > 0) {
                double d2 = 1e9;
                for (int oy = -1; oy <= 1; oy++)
                    for (int ox = -1; ox <= 1; ox++)
                        if (im->raw[(yi + oy) * w + xi + ox]) {
                            double ex2 = (double)(xi + ox) - x, ey2 = (double)(yi + oy) - y, q = ex2 * ex2 + ey2 * ey2;
                            if (q < d2) d2 = q;
                        }
                loc = 1.0 - sqrt(d2) / im->loc_r;
                if (loc < 0) loc = 0;
            }
            double nx0 = ct / A, ny0 = st / B, nx = c * nx0 - s * ny0, ny = s * nx0 + c * ny0;
            int64_t l = yi * w + xi;
            double gx = (double)im->blur[l + 1] - im->blur[l - 1];
            double gy = (double)im->blur[l + w] - im->blur[l - w];
            double gn = sqrt((gx * gx + gy * gy) * (nx * nx + ny * ny));
            double ca = fabs(gx * nx + gy * ny) / fmax(gn, 1e-9);
            double gi = (2 / PI) * (double)asinf((float)fmin(ca, 1.0)); /* float: ~1e-7, and twice as fast */
            sc = im->loc_r > 0 ? 0.5 + (gi - 0.5) * loc : gi;
        }
        num += wgt * sc;
        den += wgt;
    }
    double score = num / fmax(den, 1e-9);
    return nin / (double)ns >= 0.25 ? score : 0.0;
}

/* ---------------------------------------------------------------------------------------------
 * 7. Sub-pixel refinement: gradient maxima along the normals, then a direct fit per ellipse.
 * ------------------------------------------------------------------------------------------- */

/* Bilinear sample of the blurred image with replicated borders (as cv2.remap with INTER_LINEAR and
 * BORDER_REPLICATE, which interpolates in float). */
static float sample_bilinear(const Image *im, float x, float y) {
    if (!(fabsf(x) < 1e8f && fabsf(y) < 1e8f)) return 0.0f;
    float flx = floorf(x), fly = floorf(y);
    long ix = (long)flx, iy = (long)fly;
    float fx = x - flx, fy = y - fly;
    long x0 = ix < 0 ? 0 : (ix >= im->w ? im->w - 1 : ix), x1 = ix + 1 < 0 ? 0 : (ix + 1 >= im->w ? im->w - 1 : ix + 1);
    long y0 = iy < 0 ? 0 : (iy >= im->h ? im->h - 1 : iy), y1 = iy + 1 < 0 ? 0 : (iy + 1 >= im->h ? im->h - 1 : iy + 1);
    const uint8_t *b = im->blur;
    float v00 = b[y0 * im->w + x0], v01 = b[y0 * im->w + x1], v10 = b[y1 * im->w + x0], v11 = b[y1 * im->w + x1];
    return (v00 * (1 - fx) + v01 * fx) * (1 - fy) + (v10 * (1 - fx) + v11 * fx) * fy;
}

#define NOFF 11
static void refine_one(const Image *im, double max_samples, double e_in[6], double out[6]) {
    memcpy(out, e_in, 6 * sizeof(double));
    double cx = e_in[0], cy = e_in[1], a = e_in[2], b = e_in[3], th = e_in[4];
    double per = rint(ramanujan(a, b));
    if (!(per == per)) return;
    int64_t ns = per < 32 ? 32 : (per > max_samples ? (int64_t)max_samples : (int64_t)per);
    double c = cos(th), s = sin(th);
    /* First pass: edge polarity (sign of the summed central derivative). */
    float *prof = WS(W_PROF, ns * NOFF, float);
    double *geo = WS(W_GEO, ns * 4, double);
    if (!prof || !geo) return;
    double pol_sum = 0;
    for (int64_t k = 0; k < ns; k++) {
        double t = 2 * PI * (double)k / (double)ns, ct = cos(t), st = sin(t);
        double px = cx + c * a * ct - s * b * st, py = cy + s * a * ct + c * b * st;
        double nx0 = ct / a, ny0 = st / b, nx = c * nx0 - s * ny0, ny = s * nx0 + c * ny0, nn = hyp(nx, ny);
        nx /= nn; ny /= nn;
        geo[4 * k] = px; geo[4 * k + 1] = py; geo[4 * k + 2] = nx; geo[4 * k + 3] = ny;
        for (int o = 0; o < NOFF; o++) {
            double off = -2.5 + 0.5 * o;
            prof[k * NOFF + o] = sample_bilinear(im, (float)(px + off * nx), (float)(py + off * ny));
        }
        float *pr = prof + k * NOFF;
        pol_sum += (double)(pr[5] - pr[4]) + (double)(pr[6] - pr[5]);
    }
    double pol = sgn(pol_sum);
    double S[6][6] = {{0}};
    int64_t n_ok = 0;
    for (int64_t k = 0; k < ns; k++) {
        float g[NOFF - 1];
        float *pr = prof + k * NOFF;
        int kmax = 0;
        for (int o = 0; o < NOFF - 1; o++) {
            g[o] = (pr[o + 1] - pr[o]) * (float)pol;
            if (g[o] > g[kmax]) kmax = o;
        }
        int kc = kmax < 1 ? 1 : (kmax > NOFF - 3 ? NOFF - 3 : kmax);
        float g0 = g[kc - 1], g1 = g[kc], g2 = g[kc + 1], den = g0 - 2 * g1 + g2;
        double frac = den < 0 ? (double)(0.5f * (g0 - g2) / den) : 0.0;
        if (frac < -0.5) frac = -0.5; else if (frac > 0.5) frac = 0.5;
        double s_star = -2.5 + 0.5 * kc + 0.25 + 0.5 * frac;
        double px = geo[4 * k], py = geo[4 * k + 1], nx = geo[4 * k + 2], ny = geo[4 * k + 3];
        double xr = rint(px), yr = rint(py);
        int64_t xi = xr < 0 ? 0 : (xr > im->w - 1 ? im->w - 1 : (int64_t)xr);
        int64_t yi = yr < 0 ? 0 : (yr > im->h - 1 ? im->h - 1 : (int64_t)yr);
        if (!(kmax > 0 && kmax < NOFF - 2 && g1 > 2.0f && near_edge(im, xi, yi))) continue;
        n_ok++;
        double qx = (px + s_star * nx - cx) / a, qy = (py + s_star * ny - cy) / a;
        double D[6] = {qx * qx, qx * qy, qy * qy, qx, qy, 1.0};
        for (int i = 0; i < 6; i++)
            for (int j = 0; j < 6; j++) S[i][j] += D[i] * D[j];
    }

    if (!((double)n_ok >= fmax(12.0, 0.3 * (double)ns))) return;
    double conic[6];
    if (!direct_fit((const double(*)[6])S, conic)) return;
    Ell f = conic_params(conic, cx, cy, a);
    if (!f.ok) return;
    if (hyp(f.cx - cx, f.cy - cy) > 2.0 || fabs(f.a - a) > 0.1 * a + 1 || fabs(f.b - b) > 0.1 * b + 1) return;
    out[0] = f.cx; out[1] = f.cy; out[2] = f.a; out[3] = f.b; out[4] = f.ang;
}

/* The location index's map: the chain pixels (chains of at least min_chain_px), dilated by a 3×3
 * square, into out (h×w). Edge fragments too short to be a chain give no location credit. */
static int chain_map(const Chains *c, int h, int w, uint8_t **out, uint8_t **raw) {
    uint8_t *m = WS(W_CMAP, (int64_t)h * w, uint8_t), *d = WS(W_CDIL, (int64_t)h * w, uint8_t);
    uint8_t *r0 = WS(W_CRAW, (int64_t)h * w, uint8_t);
    if (!m || !d || !r0) return SD_ENOMEM;
    memset(m, 0, (size_t)h * (size_t)w);
    for (int64_t k = 0; k < c->npts; k++) m[(int64_t)c->pts[2 * k + 1] * w + c->pts[2 * k]] = 1;
    memcpy(r0, m, (size_t)h * (size_t)w);
    *raw = r0;
    /* Separable dilation: rows (into d), then columns (back into m is not possible in place: d → m). */
    for (int64_t y = 0; y < h; y++) {
        const uint8_t *r = m + y * w;
        uint8_t *o = d + y * w;
        for (int64_t x = 0; x < w; x++) o[x] = r[x] | (x > 0 ? r[x - 1] : 0) | (x + 1 < w ? r[x + 1] : 0);
    }
    for (int64_t y = 0; y < h; y++) {
        const uint8_t *a = d + (y > 0 ? y - 1 : y) * w, *b = d + y * w, *e = d + (y + 1 < h ? y + 1 : y) * w;
        uint8_t *o = m + y * w;
        for (int64_t x = 0; x < w; x++) o[x] = a[x] | b[x] | e[x];
    }
    *out = m;
    return 0;
}

/* Clustering: whether ellipses e and k (cx, cy, a, b, angle) are one (see AamedParams). */
#define CL_ROUND 0.8
static int same_ellipse(const double *e, const double *k, const double *p) {
    if (hyp(e[0] - k[0], e[1] - k[1]) > fmax(p[P_CL_MIN_CENTER], p[P_CL_CENTER] * fmin(e[3], k[3]))) return 0;
    if (fabs(e[2] - k[2]) > fmax(p[P_CL_MIN_AXIS], p[P_CL_AXIS] * fmax(e[2], k[2]))) return 0;
    if (fabs(e[3] - k[3]) > fmax(p[P_CL_MIN_AXIS], p[P_CL_AXIS] * fmin(e[3], k[3]))) return 0;
    double dang = fabs(pymod(e[4] - k[4] + PI / 2, PI) - PI / 2);
    return dang <= p[P_CL_ANGLE] || fmax(e[3] / e[2], k[3] / k[2]) >= CL_ROUND;
}

/* ---------------------------------------------------------------------------------------------
 * The pipeline
 * ------------------------------------------------------------------------------------------- */

typedef struct { int64_t cell[5]; int32_t glen; double err; int64_t idx; } DedupeKey;

static int dedupe_cmp(const void *pa, const void *pb) {
    const DedupeKey *a = pa, *b = pb;
    for (int k = 0; k < 5; k++)
        if (a->cell[k] != b->cell[k]) return a->cell[k] < b->cell[k] ? -1 : 1;
    if (a->glen != b->glen) return a->glen > b->glen ? -1 : 1;
    if (a->err != b->err) return a->err < b->err ? -1 : 1;
    return (a->idx > b->idx) - (a->idx < b->idx);
}

static int64_t cell_of(double v, double q) {
    double f = floor(v / q);
    if (!(f > -9e18)) return INT64_MIN;
    if (!(f < 9e18)) return INT64_MAX;
    return (int64_t)f;
}

typedef struct { double score; int64_t idx; } Scored;

static int scored_cmp(const void *pa, const void *pb) { /* score descending, stable by index */
    const Scored *a = pa, *b = pb;
    if (a->score != b->score) return a->score > b->score ? -1 : 1;
    return (a->idx > b->idx) - (a->idx < b->idx);
}

static int i64_cmp(const void *pa, const void *pb) {
    int64_t a = *(const int64_t *)pa, b = *(const int64_t *)pb;
    return (a > b) - (a < b);
}

/* Detect ellipses. blur, edges: h×w uint8 (C order); mask: h×w uint8 or NULL; params[P_COUNT].
 * out: (cap_out, 6) doubles cx, cy, a, b, angle, score, best score first; stats[ST_COUNT] int64;
 * timings[T_COUNT] ms; best_score[1]: the best final validation score (−1 when none was scored).
 * Returns the number of ellipses (≤ cap_out; stats[ST_FOUND] holds how many there were). */
int sd_aamed_find(const uint8_t *blur, const uint8_t *edges, const uint8_t *mask, int h, int w,
                  const double *params, int nparams, double *out, int64_t cap_out,
                  int64_t *stats, double *timings, double *best_score) {
    if (!blur || !edges || !params || !out || !stats || !timings || !best_score || h < 3 || w < 3 ||
        nparams != P_COUNT || cap_out < 0)
        return SD_EARG;
    const double *p = params;
    if (!(p[P_MAX_ARCS] >= 1 && p[P_MAX_ARCS] <= MAX_ARCS_NATIVE) || !(p[P_DP_EPS] > 0) || !(p[P_MAX_SAMPLES] >= 8) ||
        !(p[P_MAX_SAMPLES] <= 1e6) || !(p[P_MAX_CAND] >= 1) || !(p[P_MAX_SUCC] >= 0) || !(p[P_GAP] >= 0) ||
        !(p[P_SHAPE_INDEX] >= 0) || !(p[P_GAP_CHORD] >= 0) || !(p[P_T_VAL_SIZE] >= 0) || !(p[P_LOC_RADIUS] >= 0) ||
        !(p[P_LOC_RADIUS] <= 1.5))
        return SD_EARG;
    init_tables();
    memset(stats, 0, ST_COUNT * sizeof(int64_t));
    for (int k = 0; k < T_COUNT; k++) timings[k] = 0;
    *best_score = -1;
    Image im = {blur, edges, NULL, mask, NULL, h, w, p[P_LOC_RADIUS]};
    Chains ch = {0};
    Arcs A = {0};
    Groups G = {0};
    int64_t *ss = NULL, *at_slot = NULL, *sel = NULL;
    int32_t *sc = NULL;
    double *cum = NULL, *err = NULL, *score = NULL;
    Ell *ell = NULL;
    DedupeKey *dk = NULL;
    Scored *sv = NULL;
    double *kept = NULL;
    int rc = 0;
    int64_t nfound = 0;

    double t0 = now_ms();
    rc = trace_chains(edges, h, w, p[P_MIN_CHAIN], p[P_DP_EPS], &ch);
    if (rc < 0) goto done;
    stats[ST_CHAINS] = ch.nch;
    stats[ST_POINTS] = ch.npts;
    double t1 = now_ms();
    timings[T_CHAINS] = t1 - t0;
    if (ch.nch == 0) { stats[ST_STATUS] = S_NO_CHAINS; goto done; }
    {
        uint8_t *cm = NULL, *raw = NULL;
        rc = chain_map(&ch, h, w, &cm, &raw);
        if (rc < 0) goto done;
        im.dil = cm;
        im.raw = raw;
    }
    rc = make_arcs(&ch, p, &A);
    if (rc < 0) goto done;
    stats[ST_ARCS] = A.n;
    double t2 = now_ms();
    timings[T_ARCS] = t2 - t1;
    if (A.n == 0) { stats[ST_STATUS] = S_NO_ARCS; goto done; }
    int64_t nadj = 0;
    rc = adjacency(&A, p, &ss, &sc, &nadj);
    if (rc < 0) goto done;
    stats[ST_ADJACENT] = nadj;
    rc = candidates(&A, ss, sc, p, &G);
    if (rc < 0) goto done;
    stats[ST_GROUPS] = G.n;
    double t3 = now_ms();
    timings[T_GROUPING] = t3 - t2;
    if (G.n == 0) { stats[ST_STATUS] = S_NO_GROUPS; goto done; }

    /* Cumulative moments at arc starts and ends + 1 (positions into pts). */
    int64_t np = ch.npts;
    at_slot = WS(W_ATSLOT, np + 1, int64_t);
    if (!at_slot) { rc = SD_ENOMEM; goto done; }
    for (int64_t k = 0; k <= np; k++) at_slot[k] = -1;
    at_slot[0] = 0;
    for (int64_t k = 0; k < A.n; k++) { at_slot[A.lo[k]] = 0; at_slot[A.hi[k] + 1] = 0; }
    int64_t nslot = 0;
    for (int64_t k = 0; k <= np; k++)
        if (at_slot[k] == 0) at_slot[k] = nslot++;
    cum = WS(W_CUM, nslot * 15, double);
    if (!cum) { rc = SD_ENOMEM; goto done; }
    {
        double s = (w > h ? w : h) / 2.0, x0 = w / 2.0, y0 = h / 2.0, run[15] = {0}, m[15];
        for (int64_t k = 0; k <= np; k++) {
            if (at_slot[k] >= 0) memcpy(cum + 15 * at_slot[k], run, sizeof(run));
            if (k == np) break;
            monomials((ch.pts[2 * k] - x0) / s, (ch.pts[2 * k + 1] - y0) / s, m);
            for (int q = 0; q < 15; q++) run[q] += m[q];
        }
        ell = WS(W_ELL, G.n, Ell);
        if (!ell) { rc = SD_ENOMEM; goto done; }
        for (int64_t g = 0; g < G.n; g++) {
            double mom[15] = {0};
            for (int k = 0; k < G.len[g]; k++) {
                int32_t a = G.flat[G.start[g] + k];
                const double *hi = cum + 15 * at_slot[A.hi[a] + 1], *lo = cum + 15 * at_slot[A.lo[a]];
                for (int q = 0; q < 15; q++) mom[q] += hi[q] - lo[q];
            }
            double S[6][6], conic[6];
            scatter_from_moments(mom, S);
            int ok = direct_fit((const double(*)[6])S, conic);
            ell[g] = conic_params(conic, x0, y0, s);
            ell[g].ok &= ok;
        }
    }
    /* Shape index and plausibility, then the fit error on the DP vertices, then one fit per cell. */
    sel = WS(W_SEL, G.n, int64_t);
    err = WS(W_ERR, G.n, double);
    dk = WS(W_DK, G.n, DedupeKey);
    if (!sel || !err || !dk) { rc = SD_ENOMEM; goto done; }
    int64_t nsel = 0;
    for (int64_t g = 0; g < G.n; g++) {
        Ell *e = &ell[g];
        int ok = e->ok && e->b >= p[P_MIN_SEMI_MINOR] && e->a <= p[P_MAX_SEMI_MAJOR] && e->b >= p[P_MIN_AXIS_RATIO] * e->a;
        ok = ok && e->a * e->b >= p[P_SHAPE_INDEX] * hyp(e->a, e->b); /* the paper code's shape index */
        ok = ok && e->cx > -e->a && e->cx < w + e->a && e->cy > -e->a && e->cy < h + e->a;
        if (!ok) continue;
        double tot = 0, ce = cos(e->ang), se = sin(e->ang);
        int64_t cnt = 0;
        for (int k = 0; k < G.len[g]; k++) {
            int32_t a = G.flat[G.start[g] + k];
            for (int64_t v = A.vlo[a]; v <= A.vhi[a]; v++) {
                int64_t pi = ch.vidx[v];
                tot += ellipse_distance(ch.pts[2 * pi], ch.pts[2 * pi + 1], e, ce, se);
                cnt++;
            }
        }
        double er = tot / (double)(cnt > 1 ? cnt : 1);
        if (!(er <= p[P_FIT_TOL])) continue;
        DedupeKey *d = &dk[nsel];
        d->cell[0] = cell_of(e->cx, 3.0);
        d->cell[1] = cell_of(e->cy, 3.0);
        d->cell[2] = cell_of(e->a, 3.0);
        d->cell[3] = cell_of(e->b, 3.0);
        d->cell[4] = e->b < 0.9 * e->a ? cell_of(e->ang, 0.15) : 0;
        d->glen = G.len[g];
        d->err = er;
        d->idx = g;
        nsel++;
    }
    qsort(dk, (size_t)nsel, sizeof(DedupeKey), dedupe_cmp);
    int64_t nd = 0;
    for (int64_t k = 0; k < nsel; k++) {
        if (k > 0 && memcmp(dk[k].cell, dk[k - 1].cell, sizeof(dk[k].cell)) == 0) continue;
        sel[nd++] = dk[k].idx;
    }
    qsort(sel, (size_t)nd, sizeof(int64_t), i64_cmp);
    stats[ST_FITTED] = nd;
    double t4 = now_ms();
    timings[T_FITTING] = t4 - t3;
    if (nd == 0) { stats[ST_STATUS] = S_NO_FITS; goto done; }

    /* Validation: coarse passes first (48, then 120 samples), then every sample. */
    score = WS(W_SCORE, nd, double);
    if (!score) { rc = SD_ENOMEM; goto done; }
    int max_samples = (int)p[P_MAX_SAMPLES];
    if (nd > 8) {
        int64_t k2 = 0;
        for (int64_t k = 0; k < nd; k++)
            if (validate_one(&im, &ell[sel[k]], 48) > threshold_of(&ell[sel[k]], p) - 0.1) sel[k2++] = sel[k];
        nd = k2;
    }
    if (nd > 8 && max_samples > 120) {
        int64_t k2 = 0;
        for (int64_t k = 0; k < nd; k++)
            if (validate_one(&im, &ell[sel[k]], 120) > threshold_of(&ell[sel[k]], p) - 0.05) sel[k2++] = sel[k];
        nd = k2;
    }
    int64_t ngood = 0;
    for (int64_t k = 0; k < nd; k++) {
        double v = validate_one(&im, &ell[sel[k]], max_samples);
        if (v > *best_score) *best_score = v;
        if (v > threshold_of(&ell[sel[k]], p)) { score[ngood] = v; sel[ngood] = sel[k]; ngood++; }
    }
    stats[ST_VALIDATED] = ngood;
    double t5 = now_ms();
    timings[T_VALIDATION] = t5 - t4;
    if (ngood == 0) { stats[ST_STATUS] = S_NO_VALID; goto done; }

    /* Duplicate suppression, best score first: an ellipse sharing an arc with one kept before it, or
     * the same ellipse by the clustering tolerances, is dropped; except that one in conflict with a
     * single kept ellipse, holding all of its arcs and more, within P_SUPERSET of its score, replaces
     * it (negative: off). Then the kept ones by decreasing score, stable. */
    sv = WS(W_SV, ngood, Scored);
    kept = WS(W_KEPT, ngood * 6, double);
    int32_t *owner = WS(W_USED, A.n, int32_t); /* arc -> 1 + the kept ellipse holding it, 0: free */
    int64_t *kept_g = WS(W_KEPTG, ngood, int64_t);
    if (!sv || !kept || !owner || !kept_g) { rc = SD_ENOMEM; goto done; }
    memset(owner, 0, (size_t)A.n * sizeof(int32_t));
    for (int64_t k = 0; k < ngood; k++) { sv[k].score = score[k]; sv[k].idx = k; }
    qsort(sv, (size_t)ngood, sizeof(Scored), scored_cmp);
    for (int64_t o = 0; o < ngood; o++) {
        int64_t g = sel[sv[o].idx];
        const Ell *e = &ell[g];
        const int32_t *arcs = G.flat + G.start[g];
        double ev[6] = {e->cx, e->cy, e->a, e->b, e->ang, sv[o].score};
        int64_t blocker = -1;
        int multi = 0, held = 0;
        for (int k = 0; k < G.len[g]; k++) {
            int32_t q1 = owner[arcs[k]];
            if (!q1) continue;
            held++;
            if (blocker < 0) blocker = q1 - 1;
            else if (blocker != q1 - 1) multi = 1;
        }
        for (int64_t q = 0; q < nfound && !multi; q++) {
            if (q == blocker || !same_ellipse(ev, kept + 6 * q, p)) continue;
            if (blocker < 0) blocker = q;
            else multi = 1;
        }
        if (blocker < 0) {
            for (int k = 0; k < G.len[g]; k++) owner[arcs[k]] = (int32_t)(nfound + 1);
            memcpy(kept + 6 * nfound, ev, sizeof(ev));
            kept_g[nfound] = g;
            nfound++;
            continue;
        }
        if (multi || p[P_SUPERSET] < 0) continue;
        /* a kept ellipse's arcs are exactly those it holds: holding all of them is held == its count */
        int32_t len_q = G.len[kept_g[blocker]];
        if (G.len[g] > len_q && held == len_q && ev[5] >= kept[6 * blocker + 5] - p[P_SUPERSET]) {
            for (int k = 0; k < G.len[g]; k++) owner[arcs[k]] = (int32_t)(blocker + 1);
            memcpy(kept + 6 * blocker, ev, sizeof(ev));
            kept_g[blocker] = g;
        }
    }
    for (int64_t q = 1; q < nfound; q++) { /* insertion sort by score, stable (replacements score lower) */
        double row[6];
        memcpy(row, kept + 6 * q, sizeof(row));
        int64_t r = q;
        while (r > 0 && kept[6 * (r - 1) + 5] < row[5]) { memcpy(kept + 6 * r, kept + 6 * (r - 1), sizeof(row)); r--; }
        memcpy(kept + 6 * r, row, sizeof(row));
    }
    for (int64_t q = 0; q < nfound; q++) {
        double *k = kept + 6 * q;
        if (k[3] > k[2]) { double t = k[2]; k[2] = k[3]; k[3] = t; k[4] += PI / 2; } /* normalize */
        k[4] = pymod(k[4] + PI / 2, PI) - PI / 2;
        if (p[P_REFINE] != 0) {
            double r[6];
            refine_one(&im, p[P_MAX_SAMPLES], k, r);
            memcpy(k, r, sizeof(r));
        }
        if (q < cap_out) memcpy(out + 6 * q, k, 6 * sizeof(double));
    }
    stats[ST_FOUND] = nfound;
    timings[T_CLUSTERING] = now_ms() - t5;

done:
    chains_free(&ch); /* every buffer stays in this thread's ws for the next call */
    arcs_free(&A);
    (void)ss; (void)sc; (void)at_slot; (void)cum; (void)err; (void)score; (void)ell; (void)sel; (void)dk;
    (void)sv; (void)kept;
    if (rc < 0) return rc;
    return (int)(nfound < cap_out ? nfound : cap_out);
}
