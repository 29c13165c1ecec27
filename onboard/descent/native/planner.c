/* Per-pixel loops of the descent planner (onboard/descent/planner.py, plan_descent / plan_ascent), loaded
 * with ctypes (see sewerdrone/native.py). No Python API is used.
 *
 * The Python wrappers in planner.py check every array's dtype, shape and contiguity before calling;
 * these functions never read or write outside the sizes passed (labels are checked against n).
 *
 * What is computed is what the NumPy path of planner.py computes, with the same IEEE operations:
 * float32 comparisons against float32 bounds (NaN fails them all), minima (no NaN reaches them),
 * sums of float64 in raster order (np.bincount's order), float64 -> float32 by rounding to nearest
 * (astype). The distance transforms stay with OpenCV (planner.py calls cv2.distanceTransform
 * between these kernels), so every result is bit for bit the NumPy path's.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

int sd_abi_version(void) { return 1; }

/* Each entry point is built for x86-64 with AVX2 (chosen at load time where the CPU has it) and for the
 * baseline: wider vectors for the same comparisons, selects and minima, so the same results. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define SD_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define SD_CLONES
#endif

/* A row's valid depths (valid_lo <= d <= valid_hi) appended to out in order; their number. Where the CPU
 * has AVX2, eight at a time: the same comparisons (ordered: NaN fails), the valid lanes moved to the front
 * by a permutation and stored (out has room for 8 beyond the row's valid depths: the caller's buffer
 * holds h x w), then the rest one by one as in the plain loop (store always, advance if valid). */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#include <immintrin.h>
static int32_t compress_perm[256][8]; /* for each 8-bit mask, the lanes of its set bits first */
__attribute__((constructor)) static void init_compress_perm(void)
{
    for (int m = 0; m < 256; m++) {
        int k = 0;
        for (int j = 0; j < 8; j++)
            if (m >> j & 1)
                compress_perm[m][k++] = j;
        for (; k < 8; k++)
            compress_perm[m][k] = 0;
    }
}
static int have_avx2(void)
{
    static int have = -1; /* an idempotent race at worst */
    if (have < 0) {
        __builtin_cpu_init();
        have = __builtin_cpu_supports("avx2");
    }
    return have;
}
__attribute__((target("avx2"))) static long compact_row_avx2(const float *restrict row, int w, float valid_lo,
                                                             float valid_hi, float *restrict out)
{
    const __m256 lo = _mm256_set1_ps(valid_lo), hi = _mm256_set1_ps(valid_hi);
    long n = 0;
    int x = 0;
    for (; x + 8 <= w; x += 8) {
        const __m256 d = _mm256_loadu_ps(row + x);
        const __m256 v = _mm256_and_ps(_mm256_cmp_ps(d, lo, _CMP_GE_OQ), _mm256_cmp_ps(d, hi, _CMP_LE_OQ));
        const int m = _mm256_movemask_ps(v);
        const __m256i perm = _mm256_loadu_si256((const __m256i *)compress_perm[m]);
        _mm256_storeu_ps(out + n, _mm256_permutevar8x32_ps(d, perm));
        n += __builtin_popcount((unsigned)m);
    }
    for (; x < w; x++) {
        const float d = row[x];
        out[n] = d;
        n += (d >= valid_lo) & (d <= valid_hi);
    }
    return n;
}
#else
static int have_avx2(void) { return 0; }
#endif

/* The frame's validity, its valid depths in raster order, and the known depths min-pooled by ds.
 *
 * valid: valid_lo <= d <= valid_hi; too near (when have_near): near_lo <= d <= near_hi, known there
 * as d_near; any other pixel is +inf. known_out (hp x wp) holds each ds x ds block's minimum over
 * rows < hp*ds and columns < wp*ds. vals_out receives the valid depths (room for h*w), minmax_out
 * their minimum and maximum. Returns the number of valid pixels, or -2 when memory runs out. */
SD_CLONES long sd_plan_prep(const float *restrict depth, int h, int w, float valid_lo, float valid_hi, int have_near,
                  float near_lo, float near_hi, float d_near, int ds, int hp, int wp,
                  uint8_t *restrict valid_out, float *restrict known_out, float *restrict vals_out,
                  float *restrict minmax_out)
{
    long n = 0;
    const float inf = INFINITY;
    /* kv: a row's known depths; cmin, cmax: per column minimum and maximum of the valid depths
     * (elementwise, so vectorised; minima are exact in any order, and no NaN reaches them) */
    float *kv = malloc((size_t)w * 4 * sizeof(float));
    if (!kv)
        return -2;
    float *restrict cmin = kv + w, *restrict cmax = kv + 2 * w, *restrict rmin = kv + 3 * w;
    const int avx2 = have_avx2();
    for (int x = 0; x < w; x++)
        cmin[x] = inf, cmax[x] = -inf;
    for (long i = 0; i < (long)hp * wp; i++)
        known_out[i] = inf;
    for (int y = 0; y < h; y++) {
        const float *restrict row = depth + (long)y * w;
        uint8_t *restrict vrow = valid_out + (long)y * w;
        for (int x = 0; x < w; x++) { /* branch-free (vectorised) */
            float d = row[x];
            int v = (d >= valid_lo) & (d <= valid_hi);
            int near = have_near & (d >= near_lo) & (d <= near_hi);
            float k = near ? d_near : inf;
            float dmn = v ? d : inf, dmx = v ? d : -inf;
            vrow[x] = (uint8_t)v;
            kv[x] = v ? d : k;
            cmin[x] = dmn < cmin[x] ? dmn : cmin[x];
            cmax[x] = dmx > cmax[x] ? dmx : cmax[x];
        }
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
        if (avx2)
            n += compact_row_avx2(row, w, valid_lo, valid_hi, vals_out + n);
        else
#endif
            for (int x = 0; x < w; x++) { /* the valid depths in raster order: store always, advance if valid */
                vals_out[n] = row[x];
                n += vrow[x];
            }
        if (y >= hp * ds)
            continue;
        float *restrict krow = known_out + (long)(y / ds) * wp;
        if (ds == 2) {
            /* a block's minimum as the minimum of its two rows' (no NaN: the same value in any order),
             * the pairs of columns once per pooled row */
            if (!(y & 1)) {
                for (int x = 0; x < 2 * wp; x++) /* vectorised */
                    rmin[x] = kv[x];
                continue;
            }
            for (int x = 0; x < 2 * wp; x++) /* vectorised */
                rmin[x] = kv[x] < rmin[x] ? kv[x] : rmin[x];
            for (int px = 0; px < wp; px++) {
                float a = rmin[2 * px], b = rmin[2 * px + 1];
                krow[px] = a < b ? a : b;
            }
        } else {
            for (int px = 0, x = 0; px < wp; px++) {
                float k = krow[px];
                for (int j = 0; j < ds; j++, x++)
                    k = kv[x] < k ? kv[x] : k;
                krow[px] = k;
            }
        }
    }
    float vmin = inf, vmax = -inf;
    for (int x = 0; x < w; x++) {
        vmin = cmin[x] < vmin ? cmin[x] : vmin;
        vmax = cmax[x] > vmax ? cmax[x] : vmax;
    }
    free(kv);
    minmax_out[0] = vmin;
    minmax_out[1] = vmax;
    return n;
}

/* Whether any of labels[i..e) is not 0 (a run of valid pixels has none). */
static inline uint32_t any_label(const int32_t *restrict labels, long i, long e)
{
    uint32_t any = 0;
    for (long j = i; j < e; j++)
        any |= (uint32_t)labels[j];
    return any;
}

/* The largest of a pixel's three row maxima (the middle row's first, as the 3x3 maximum took them). */
static inline int32_t max3(int32_t above, int32_t mid, int32_t below)
{
    int32_t m = above > mid ? above : mid;
    return below > m ? below : m;
}

/* _fill_invalid after the labelling (labels: cv2.connectedComponents of the invalid pixels, 8-way;
 * label 0 = valid): each valid pixel next to an invalid region (3x3, the highest label around it) is
 * on that region's border; per region the border's sum (float64, raster order), count and minimum,
 * and the region's area; then each region's fill: dmin when its border reaches near_limit (too near),
 * its border's minimum when it is a hole (area <= max_hole or a border nearer than near_invalid on
 * average), +inf otherwise (beyond range). out = min(fill of the pixel's region, known): known where
 * valid (fill[0] = +inf), the fill where invalid (known = +inf there).
 * Returns 0, -1 when a label is out of [0, n), -2 when memory runs out (out is then not written). */
SD_CLONES int sd_plan_fill_invalid(const int32_t *restrict labels, const float *restrict known, int hp, int wp, int n, double dmin,
                         double near_limit, long max_hole, double near_invalid, float *restrict out)
{
    double *sums = calloc((size_t)n, sizeof(double));
    double *mins = malloc((size_t)n * sizeof(double));
    long *counts = calloc((size_t)n, sizeof(long));
    long *area = calloc((size_t)n, sizeof(long));
    float *fill32 = malloc((size_t)n * sizeof(float));
    int32_t *hmax = malloc((size_t)hp * wp * sizeof(int32_t));
    int rc = 0;
    if (!sums || !mins || !counts || !area || !fill32 || !hmax) {
        rc = -2;
        goto done;
    }
    for (int k = 0; k < n; k++)
        mins[k] = INFINITY;
    const long np_ = (long)hp * wp;
    uint32_t lmax = 0; /* every label in [0, n): their (unsigned) maximum, in lanes */
    for (long i = 0; i < np_; i++) /* vectorised */
        lmax = (uint32_t)labels[i] > lmax ? (uint32_t)labels[i] : lmax;
    if (lmax >= (uint32_t)n) {
        rc = -1;
        goto done;
    }
    for (long i = 0; i < np_; i += 8) { /* the regions' areas; runs of 8 valid pixels (label 0) skipped */
        const long e = i + 8 < np_ ? i + 8 : np_;
        if (!any_label(labels, i, e))
            continue;
        for (long j = i; j < e; j++)
            if (labels[j])
                area[labels[j]]++;
    }
    /* the highest label in each pixel's 3x3 neighbourhood: the maximum over 3 columns (hmax), then
     * over 3 rows of it */
    for (int y = 0; y < hp; y++) {
        const int32_t *restrict lr = labels + (long)y * wp;
        int32_t *restrict hr = hmax + (long)y * wp;
        hr[0] = lr[0];
        for (int x = 1; x < wp; x++) /* vectorised */
            hr[x] = lr[x - 1] > lr[x] ? lr[x - 1] : lr[x];
        for (int x = 0; x + 1 < wp; x++)
            hr[x] = lr[x + 1] > hr[x] ? lr[x + 1] : hr[x];
    }
    for (int y = 0; y < hp; y++) {
        const int32_t *lr = labels + (long)y * wp;
        const int32_t *h0 = hmax + (long)(y > 0 ? y - 1 : y) * wp, *h1 = hmax + (long)y * wp;
        const int32_t *h2 = hmax + (long)(y + 1 < hp ? y + 1 : y) * wp;
        const float *kr = known + (long)y * wp;
        for (int x0 = 0; x0 < wp; x0 += 8) { /* in raster order; runs of 8 with no border pixel skipped */
            const int e = x0 + 8 < wp ? x0 + 8 : wp;
            int32_t any = 0;
            for (int x = x0; x < e; x++) {
                int32_t m = max3(h0[x], h1[x], h2[x]);
                any |= m & -(int32_t)(lr[x] == 0);
            }
            if (!any)
                continue;
            for (int x = x0; x < e; x++) {
                int32_t m = max3(h0[x], h1[x], h2[x]);
                if (m == 0 || lr[x] != 0)
                    continue; /* not a border pixel: no invalid pixel around, or invalid itself */
                double d = (double)kr[x];
                sums[m] += d;
                counts[m]++;
                if (d < mins[m])
                    mins[m] = d;
            }
        }
    }
    for (int k = 0; k < n; k++) {
        double mean = counts[k] > 0 ? sums[k] / (double)counts[k] : INFINITY;
        int too_near = mins[k] <= near_limit;
        int hole = !too_near && (area[k] <= max_hole || mean < near_invalid) && isfinite(mins[k]);
        double f = too_near ? dmin : hole ? mins[k] : INFINITY;
        fill32[k] = k == 0 ? INFINITY : (float)f;
    }
    /* out = min(fill32[label], known): known itself where the label is 0 (fill32[0] = +inf), so a copy and
     * then the invalid pixels (runs of 8 valid ones skipped) */
    memcpy(out, known, (size_t)np_ * sizeof(float));
    for (long i = 0; i < np_; i += 8) {
        const long e = i + 8 < np_ ? i + 8 : np_;
        if (!any_label(labels, i, e))
            continue;
        for (long j = i; j < e; j++) {
            float f = fill32[labels[j]], k = known[j];
            out[j] = f < k ? f : k;
        }
    }
done:
    free(sums);
    free(mins);
    free(counts);
    free(area);
    free(fill32);
    free(hmax);
    return rc;
}

/* One depth bin (lo, hi] of the filled depths (float32 comparisons): not_own = 1 outside it, 0 in it;
 * box_out = the bin's bounding box grown by margin and clipped to the image (y0, y1, x0, x1, ends
 * exclusive), or the whole image when margin < 0. Returns the bin's pixel count. */
SD_CLONES long sd_plan_bin(const float *restrict depth_v, int hp, int wp, float lo, float hi, int margin,
                 uint8_t *restrict not_own, int32_t *restrict box_out)
{
    long n = 0;
    int y0 = hp, y1 = -1, x0 = wp, x1 = -1;
    for (int y = 0; y < hp; y++) {
        const float *row = depth_v + (long)y * wp;
        uint8_t *o = not_own + (long)y * wp;
        int nr = 0;
        for (int x = 0; x < wp; x++) { /* vectorised */
            int own = (row[x] > lo) & (row[x] <= hi);
            o[x] = (uint8_t)(own ^ 1);
            nr += own;
        }
        if (nr) {
            int a = 0, b = wp - 1;
            while (o[a])
                a++;
            while (o[b])
                b--;
            x0 = a < x0 ? a : x0;
            x1 = b > x1 ? b : x1;
            y0 = y < y0 ? y : y0;
            y1 = y;
            n += nr;
        }
    }
    if (margin < 0 || n == 0) {
        box_out[0] = 0, box_out[1] = hp, box_out[2] = 0, box_out[3] = wp;
    } else {
        box_out[0] = y0 - margin > 0 ? y0 - margin : 0;
        box_out[1] = y1 + 1 + margin < hp ? y1 + 1 + margin : hp;
        box_out[2] = x0 - margin > 0 ? x0 - margin : 0;
        box_out[3] = x1 + 1 + margin < wp ? x1 + 1 + margin : wp;
    }
    return n;
}

/* The 5x5 chamfer distance (weights 1, 1.4f, 2.1969f: cv2.DIST_L2 with mask 5) of every pixel of a
 * (h x w) image to its nearest zero pixel of src, by the two raster passes (each pixel the minimum of
 * its already visited neighbours' values plus the step's weight), into out (h x w). Those minima over
 * float32 sums are OpenCV's values below 32.75 px (tests/onboard/descent/test_planner_native.py
 * compares them on random masks; above, OpenCV's can differ in the last bit), so the planner uses
 * this only where nothing beyond 32 px is compared. pad: room for (h + 4) x (w + 4) floats.
 * An image without a zero pixel gets 1e30 everywhere. */
#define SD_FAR 1e30f

/* t[x] = min(t[x], t[x - 1] + 1) for x = 0 .. w - 1 in order (t[-1] is far), as four chains at once:
 * each quarter but the first starts as if its left neighbour were far, then is corrected from the
 * quarter before until a corrected value equals the first guess (from there on the two agree: the
 * same recurrence from the same value). The same additions and minima as the plain loop, so the same
 * values; four chains hide the latency of the addition. scan_right_to_left: the mirror image. */
#define SD_LANES 4
static inline __attribute__((always_inline)) void scan_left_to_right(float *restrict t, int w)
{
    int q = w / SD_LANES;
    float p0 = SD_FAR, p1 = SD_FAR, p2 = SD_FAR, p3 = SD_FAR;
    float *t0 = t, *t1 = t + q, *t2 = t + 2 * q, *t3 = t + 3 * q;
    for (int x = 0; x < q; x++) {
        float c0 = p0 + 1.0f, c1 = p1 + 1.0f, c2 = p2 + 1.0f, c3 = p3 + 1.0f;
        float v0 = t0[x], v1 = t1[x], v2 = t2[x], v3 = t3[x];
        v0 = c0 < v0 ? c0 : v0, v1 = c1 < v1 ? c1 : v1, v2 = c2 < v2 ? c2 : v2, v3 = c3 < v3 ? c3 : v3;
        t0[x] = v0, t1[x] = v1, t2[x] = v2, t3[x] = v3;
        p0 = v0, p1 = v1, p2 = v2, p3 = v3;
    }
    for (int x = SD_LANES * q; x < w; x++) { /* the last quarter's tail */
        float c = p3 + 1.0f, v = t[x];
        v = c < v ? c : v;
        t[x] = v, p3 = v;
    }
    for (int k = 1; k < SD_LANES && q > 0; k++) { /* correct each quarter from the one before */
        float p = t[k * q - 1];
        for (int x = k * q; x < w; x++) {
            float c = p + 1.0f;
            if (!(c < t[x]))
                break;
            t[x] = c, p = c;
        }
    }
}

static inline __attribute__((always_inline)) void scan_right_to_left(float *restrict t, int w)
{
    int q = w / SD_LANES;
    float p0 = SD_FAR, p1 = SD_FAR, p2 = SD_FAR, p3 = SD_FAR;
    float *t0 = t + w - 1, *t1 = t0 - q, *t2 = t0 - 2 * q, *t3 = t0 - 3 * q; /* each quarter's right end */
    for (int k = 0; k < q; k++) {
        float c0 = p0 + 1.0f, c1 = p1 + 1.0f, c2 = p2 + 1.0f, c3 = p3 + 1.0f;
        float v0 = t0[-k], v1 = t1[-k], v2 = t2[-k], v3 = t3[-k];
        v0 = c0 < v0 ? c0 : v0, v1 = c1 < v1 ? c1 : v1, v2 = c2 < v2 ? c2 : v2, v3 = c3 < v3 ? c3 : v3;
        t0[-k] = v0, t1[-k] = v1, t2[-k] = v2, t3[-k] = v3;
        p0 = v0, p1 = v1, p2 = v2, p3 = v3;
    }
    for (int x = w - 1 - SD_LANES * q; x >= 0; x--) { /* the last (leftmost) quarter's tail */
        float c = p3 + 1.0f, v = t[x];
        v = c < v ? c : v;
        t[x] = v, p3 = v;
    }
    for (int k = 1; k < SD_LANES && q > 0; k++) {
        float p = t[w - k * q];
        for (int x = w - k * q - 1; x >= 0; x--) {
            float c = p + 1.0f;
            if (!(c < t[x]))
                break;
            t[x] = c, p = c;
        }
    }
}
static inline __attribute__((always_inline)) void chamfer(const uint8_t *restrict src, long src_stride, int h, int w, float *restrict pad)
{
    const float A = 1.0f, B = 1.4f, C = 2.1969f;
    const int pw = w + 4;
    for (int x = 0; x < pw; x++) /* two rows of far above and below */
        pad[x] = pad[pw + x] = pad[(long)(h + 2) * pw + x] = pad[(long)(h + 3) * pw + x] = SD_FAR;
    for (int y = 0; y < h; y++) {
        float *t = pad + (long)(y + 2) * pw + 2;
        const float *p1 = t - pw, *p2 = t - 2 * pw;
        const uint8_t *s = src + y * src_stride;
        t[-2] = t[-1] = t[w] = t[w + 1] = SD_FAR;
#pragma GCC ivdep /* other rows only: no dependence between iterations */
        for (int x = 0; x < w; x++) { /* the rows above (vectorised) */
            float m = p2[x - 1] + C, c;
            c = p2[x + 1] + C, m = c < m ? c : m;
            c = p1[x - 2] + C, m = c < m ? c : m;
            c = p1[x - 1] + B, m = c < m ? c : m;
            c = p1[x] + A, m = c < m ? c : m;
            c = p1[x + 1] + B, m = c < m ? c : m;
            c = p1[x + 2] + C, m = c < m ? c : m;
            t[x] = s[x] ? m : 0.0f;
        }
        scan_left_to_right(t, w);
    }
    for (int y = h - 1; y >= 0; y--) {
        float *t = pad + (long)(y + 2) * pw + 2;
        const float *n1 = t + pw, *n2 = t + 2 * pw;
#pragma GCC ivdep
        for (int x = 0; x < w; x++) { /* the rows below (vectorised) */
            float m = t[x], c;
            c = n2[x + 1] + C, m = c < m ? c : m;
            c = n2[x - 1] + C, m = c < m ? c : m;
            c = n1[x + 2] + C, m = c < m ? c : m;
            c = n1[x + 1] + B, m = c < m ? c : m;
            c = n1[x] + A, m = c < m ? c : m;
            c = n1[x - 1] + B, m = c < m ? c : m;
            c = n1[x - 2] + C, m = c < m ? c : m;
            t[x] = m;
        }
        scan_right_to_left(t, w);
    }
}

/* chamfer() on its own (for the tests): src (h x w, rows contiguous), out (h x w), pad as above. */
SD_CLONES void sd_plan_chamfer(const uint8_t *restrict src, int h, int w, float *restrict pad, float *restrict out)
{
    chamfer(src, w, h, w, pad);
    for (int y = 0; y < h; y++)
        for (int x = 0; x < w; x++)
            out[(long)y * w + x] = pad[(long)(y + 2) * (w + 4) + x + 2];
}

/* One depth bin (lo, hi] of the filled depths dilated into the occupancy, all in one: the bin's
 * pixels, their bounding box grown by margin (>= 0, with both radii below 32 px: see chamfer()), the
 * chamfer distance to them over that box, then acc |= d < r_own and acc_path |= d < r_path there
 * (hp x wp, rows contiguous). not_own: room for hp x wp bytes; pad: for (hp + 4) x (wp + 4) floats.
 * Returns the bin's pixel count (nothing is accumulated when it is 0). */
long sd_plan_bin(const float *restrict depth_v, int hp, int wp, float lo, float hi, int margin,
                 uint8_t *restrict not_own, int32_t *restrict box_out);
SD_CLONES long sd_plan_dilate_bin(const float *restrict depth_v, int hp, int wp, float lo, float hi, int margin,
                                  float r_own, float r_path, uint8_t *restrict acc, uint8_t *restrict acc_path,
                                  uint8_t *restrict not_own, float *restrict pad)
{
    int32_t box[4];
    long n = sd_plan_bin(depth_v, hp, wp, lo, hi, margin, not_own, box);
    if (n == 0)
        return 0;
    int y0 = box[0], bh = box[1] - box[0], x0 = box[2], bw = box[3] - box[2];
    chamfer(not_own + (long)y0 * wp + x0, wp, bh, bw, pad);
    for (int y = 0; y < bh; y++) {
        const float *restrict d = pad + (long)(y + 2) * (bw + 4) + 2;
        uint8_t *restrict a = acc + (long)(y0 + y) * wp + x0, *restrict p = acc_path + (long)(y0 + y) * wp + x0;
        for (int x = 0; x < bw; x++) { /* vectorised */
            a[x] |= (uint8_t)(d[x] < r_own);
            p[x] |= (uint8_t)(d[x] < r_path);
        }
    }
    return n;
}

/* The peak found at idx (value best) of dt_pad (ph x pw) into out = {peak, u0, v0, u, v}: in the unpadded
 * image's pixels, with a parabola's sub-pixel offset on each axis when the peak is at least 2 px. */
static void peak_subpixel(const float *restrict dt_pad, int ph, int pw, float best, long idx, double *restrict out)
{
    int v0 = (int)(idx / pw) - 1, u0 = (int)(idx % pw) - 1, h = ph - 2, w = pw - 2;
    double off[2] = {0.0, 0.0}, f0 = (double)best;
    if (f0 >= 2.0 && isfinite(f0)) {
        for (int k = 0; k < 2; k++) {
            int am = k ? v0 - 1 : v0, an = k ? u0 : u0 - 1, cm = k ? v0 + 1 : v0, cn = k ? u0 : u0 + 1;
            if (!(0 <= am && am < h && 0 <= an && an < w && 0 <= cm && cm < h && 0 <= cn && cn < w))
                continue;
            double fm = (double)dt_pad[(long)(am + 1) * pw + an + 1], fp = (double)dt_pad[(long)(cm + 1) * pw + cn + 1];
            double den = fm - 2 * f0 + fp;
            if (den < -1e-9) {
                double x = 0.5 * (fm - fp) / den;
                x = -0.5 > x ? -0.5 : x;
                off[k] = 0.5 < x ? 0.5 : x;
            }
        }
    }
    out[0] = f0;
    out[1] = u0;
    out[2] = v0;
    out[3] = (double)u0 + off[0];
    out[4] = (double)v0 + off[1];
}

/* The free area's transform's first maximum in raster order (np.argmax of dt_pad, ph x pw: the
 * transform of the free mask inside a one-pixel border) and, when it is at least 2 px, its sub-pixel
 * position by a parabola through each axis (planner.py's _subpixel_peak, in the same double
 * operations): out = {peak, u0, v0, u, v} in the unpadded image's pixels (u, v = u0, v0 below 2 px). */
void sd_plan_peak(const float *restrict dt_pad, int ph, int pw, double *restrict out)
{
    long n = (long)ph * pw, idx = 0;
    float best = dt_pad[0];
    for (long i = 1; i < n; i++)
        if (dt_pad[i] > best)
            best = dt_pad[i], idx = i;
    peak_subpixel(dt_pad, ph, pw, best, idx, out);
}

/* acc |= dt < r_own and acc_path |= dt < r_path over a box (bh x bw; dt contiguous, the masks with
 * their row strides in bytes, pointing at the box's first pixel). */
SD_CLONES void sd_plan_accumulate(const float *restrict dt, int bh, int bw, float r_own, float r_path, uint8_t *restrict acc,
                        long acc_stride, uint8_t *restrict acc_path, long path_stride)
{
    for (int y = 0; y < bh; y++) {
        const float *d = dt + (long)y * bw;
        uint8_t *a = acc + y * acc_stride, *p = acc_path + y * path_stride;
        for (int x = 0; x < bw; x++) { /* vectorised */
            a[x] |= (uint8_t)(d[x] < r_own);
            p[x] |= (uint8_t)(d[x] < r_path);
        }
    }
}

/* An interval's masks from the accumulated occupancy (hp x wp each, 0/1): free_mask = !acc,
 * path_mask = !acc_path, free_pad ((hp + 2) x (wp + 2)) = free_mask inside a border of 0 (obstacle).
 * Returns the number of free pixels. */
SD_CLONES long sd_plan_snapshot(const uint8_t *restrict acc, const uint8_t *restrict acc_path, int hp, int wp,
                      uint8_t *restrict free_mask, uint8_t *restrict path_mask, uint8_t *restrict free_pad)
{
    long n = 0;
    int pw = wp + 2;
    for (int x = 0; x < pw; x++)
        free_pad[x] = 0, free_pad[(long)(hp + 1) * pw + x] = 0;
    for (int y = 0; y < hp; y++) {
        const uint8_t *a = acc + (long)y * wp, *ap = acc_path + (long)y * wp;
        uint8_t *f = free_mask + (long)y * wp, *p = path_mask + (long)y * wp, *fp = free_pad + (long)(y + 1) * pw;
        fp[0] = 0;
        fp[pw - 1] = 0;
        for (int x = 0; x < wp; x++) {
            uint8_t v = !a[x];
            f[x] = v;
            fp[x + 1] = v;
            p[x] = !ap[x];
            n += v;
        }
    }
    return n;
}

/* The first row (unpadded) of a free pixel and the last, from a snapshot's free mask: rows_out = {first,
 * last}, {-1, -1} when nothing is free. */
static void free_rows(const uint8_t *restrict free_mask, int hp, int wp, int32_t *restrict rows_out)
{
    int first = -1, last = -1;
    for (int y = 0; y < hp; y++) {
        const uint8_t *f = free_mask + (long)y * wp;
        int any = 0;
        for (int x = 0; x < wp; x++) /* vectorised */
            any |= f[x];
        if (any) {
            if (first < 0)
                first = y;
            last = y;
        }
    }
    rows_out[0] = first;
    rows_out[1] = last;
}

/* One interval (lo, hi] of the planner's step 2 (planner.py's loop over the interval's sub-bins, then its
 * snapshot), in the same double operations as the Python loop, each bin's bounds and radii rounded to
 * float32 as ctypes rounds them for sd_plan_dilate_bin:
 *
 *   state = {b_lo, c, done}: the lower bound of the next bin, the next cut (the interval's first cut is
 *   max(lo, d_floor) · ratio; a cut that is not below hi is hi, the last), done != 0 when every bin has
 *   been dilated already. For each bin (b_lo, cut]: d_near = max(b_lo when finite else lo, d_floor),
 *   r_own = fxp · r_m / d_near, r_path = fxp · r_pc / d_near + 0.5, margin = ceil(max(r_own, r_path)) + 1
 *   below 32 px; the bin is dilated by sd_plan_dilate_bin, then b_lo = cut and c = c · ratio.
 *
 * A bin whose radii reach 32 px needs OpenCV's transform of the whole image (see chamfer()): the function
 * then returns -3 with state = {b_lo, cut, r_own, r_path, last} for the caller to dilate it and call again
 * (with {cut, c · ratio, last}). Otherwise the interval's snapshot (sd_plan_snapshot into free_mask,
 * path_mask, free_pad; rows_out as free_rows()) is taken and the number of free pixels returned. */
SD_CLONES long sd_plan_interval(const float *restrict depth_v, int hp, int wp, double *restrict state, double lo,
                                double hi, double d_floor, double ratio, double fxp, double r_m, double r_pc,
                                uint8_t *restrict acc, uint8_t *restrict acc_path, uint8_t *restrict not_own,
                                float *restrict pad, uint8_t *restrict free_mask, uint8_t *restrict path_mask,
                                uint8_t *restrict free_pad, int32_t *restrict rows_out)
{
    double b_lo = state[0], c = state[1];
    int done = state[2] != 0.0;
    while (!done) {
        int last = !(c < hi);
        double cut = last ? hi : c;
        double d_near = isfinite(b_lo) ? b_lo : lo;
        d_near = d_floor > d_near ? d_floor : d_near; /* Python's max(x, d_floor) */
        double r_own = fxp * r_m / d_near;
        double r_path = fxp * r_pc / d_near + 0.5;
        double r_max = r_path > r_own ? r_path : r_own; /* max(r_own, r_path) */
        if (!(r_max < 32.0)) {
            state[0] = b_lo, state[1] = cut, state[2] = r_own, state[3] = r_path, state[4] = last;
            return -3;
        }
        int margin = (int)ceil(r_max) + 1;
        sd_plan_dilate_bin(depth_v, hp, wp, (float)b_lo, (float)cut, margin, (float)r_own, (float)r_path, acc,
                           acc_path, not_own, pad);
        b_lo = cut;
        if (last)
            done = 1;
        else
            c *= ratio;
    }
    long n = sd_plan_snapshot(acc, acc_path, hp, wp, free_mask, path_mask, free_pad);
    free_rows(free_mask, hp, wp, rows_out);
    return n;
}

/* sd_plan_peak over the padded rows [y0, y1) of dt_pad (ph x pw) only, every other row being 0 (and some
 * value in them positive): the same first maximum in raster order and the same parabola (the neighbours'
 * bounds are the whole image's). The maximum is searched in 8 lanes (each lane's first maximum, then the
 * lowest index among the lanes holding the largest value): np.argmax's index. */
void sd_plan_peak_rows(const float *restrict dt_pad, int ph, int pw, int y0, int y1, double *restrict out)
{
    const long start = (long)y0 * pw, end = (long)y1 * pw;
    float lm[8];
    long li[8];
    for (int j = 0; j < 8; j++)
        lm[j] = -INFINITY, li[j] = -1;
    long i = start;
    for (; i + 8 <= end; i += 8)
        for (int j = 0; j < 8; j++) { /* vectorised: a compare and two blends */
            float v = dt_pad[i + j];
            int gt = v > lm[j];
            lm[j] = gt ? v : lm[j];
            li[j] = gt ? i + j : li[j];
        }
    float best = -INFINITY;
    long idx = -1;
    for (int j = 0; j < 8; j++)
        if (li[j] >= 0 && (lm[j] > best || (lm[j] == best && li[j] < idx)))
            best = lm[j], idx = li[j];
    for (; i < end; i++)
        if (dt_pad[i] > best)
            best = dt_pad[i], idx = i;
    if (idx < 0) { /* no row given: the whole image's first pixel, as sd_plan_peak */
        sd_plan_peak(dt_pad, ph, pw, out);
        return;
    }
    peak_subpixel(dt_pad, ph, pw, best, idx, out);
}

/* planner.py's _check_segment after its matrix product: p (m x 3, the path's points in the optical frame,
 * rows contiguous), each point nearer than 1 mm or above the camera skipped; the others projected at
 * qz = max(z, d_first) (u = rint(fx · x / qz + cx), v likewise: Python's round, half to even) and looked up
 * in path_masks[k] (n_masks x h x w bytes), k = bisect_left(edges, z) - 1 clamped to [0, n_masks - 1]
 * (edges: n_edges non-decreasing). Returns -1 when every point is clear, else the first failing point's
 * index, with fail_out = {1 for leaving the field of view, 2 for a surface, qz}. */
long sd_plan_check_path(const double *restrict p, long m, double fx, double cx, double fy, double cy,
                        const double *restrict edges, int n_edges, const uint8_t *restrict path_masks, int n_masks,
                        int h, int w, double *restrict fail_out)
{
    double d_first = edges[0];
    for (long i = 0; i < m; i++) {
        double x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
        if (z <= 1e-3)
            continue;
        double qz = d_first > z ? d_first : z; /* max(z, d_first) */
        double u = rint(fx * x / qz + cx), v = rint(fy * y / qz + cy);
        if (!(0.0 <= u && u < (double)w && 0.0 <= v && v < (double)h)) {
            fail_out[0] = 1.0, fail_out[1] = qz;
            return i;
        }
        int lo = 0, hi = n_edges; /* bisect_left */
        while (lo < hi) {
            int mid = (lo + hi) / 2;
            if (edges[mid] < z)
                lo = mid + 1;
            else
                hi = mid;
        }
        int k = lo - 1;
        k = k < 0 ? 0 : k;
        k = k > n_masks - 1 ? n_masks - 1 : k;
        if (!path_masks[((long)k * h + (long)v) * w + (long)u]) {
            fail_out[0] = 2.0, fail_out[1] = qz;
            return i;
        }
    }
    return -1;
}

/* A 16UC1 depth frame (n little-endian uint16 millimetres, any alignment) in float32 metres, 0 -> NaN:
 * sewerdrone.messages.image_to_array's (float32(mm) / 1000 in float32, correctly rounded as NumPy's
 * float32 division is; its NaN, float64 NaN cast to float32, is NAN's bits). */
SD_CLONES void sd_depth_mm_to_m(const uint8_t *restrict data, long n, float *restrict out)
{
    const float nan = NAN;
    uint32_t nan_bits;
    memcpy(&nan_bits, &nan, sizeof nan_bits);
    for (long i = 0; i < n; i++) { /* vectorised (x86-64: little-endian loads; the select on the bits) */
        uint16_t mm;
        memcpy(&mm, data + 2 * i, sizeof mm);
        float m = (float)(int32_t)mm / 1000.0f;
        uint32_t b, zero = -(uint32_t)(mm == 0);
        memcpy(&b, &m, sizeof b);
        b = (b & ~zero) | (nan_bits & zero);
        memcpy(out + i, &b, sizeof b);
    }
}
