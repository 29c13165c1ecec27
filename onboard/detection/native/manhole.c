/* Per-frame kernels of the manhole detection (onboard/detection), loaded with ctypes (see
 * sewerdrone/native.py). No Python API is used.
 *
 * sd_remap_packed (sd_remap_fixed for the border): the undistortion (onboard/detection/undistort.py,
 * Undistorter.apply), what OpenCV's cv2.remap computes for a uint8 image with fixed-point maps (CV_16SC2
 * integer positions and CV_16UC1 1/32-pixel fractions from cv2.convertMaps), INTER_LINEAR,
 * BORDER_CONSTANT 0, bit for bit: the
 * bilinear weights at fractions (i/32, j/32) scaled by 2^15 are exact integers (multiples of 32), the
 * sum is rounded by + 2^14 >> 15, a neighbour outside the image counts as 0, and a pixel whose
 * neighbourhood lies wholly outside is 0. One thread (the caller runs it on its own).
 *
 * sd_interior_ratios: the manhole filter's darkness test (onboard/detection/manhole.py,
 * interior_ratios). The Python wrapper checks the image (2-D uint8, unit column stride), the
 * ellipses' array ((N, 6) float64: cx, cy, a, b, cos(angle), sin(angle)) and the sample pattern's
 * tables before calling; this function reads the image only at indices it has checked against its size.
 * What is computed is what the NumPy path computes, operation for operation, in double precision, built
 * with -ffp-contract=off (no fused multiply-add): each sample at x = (rho·a)·cos t, y = (rho·b)·sin t,
 * u = rint((cx + c·x) − s·y), v = rint((cy + s·x) + c·y) (rint: round half to even, as np.rint), with
 * rho, cos t and sin t from NumPy's own tables (passed in), so the same pixels are read, bit for bit.
 * Each region's median is that of its samples on the image (the mean of the middle two for an even
 * count), from a histogram of greys; NaN when fewer than half of its samples are on the image.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

int sd_abi_version(void) { return 1; }

#define N_T 64
#define N_GREY 256

/* The k-th smallest (0-based) of the count values in hist. */
static int kth_grey(const long *hist, long k) {
    long seen = 0;
    for (int g = 0; g < N_GREY; g++) {
        seen += hist[g];
        if (seen > k) return g;
    }
    return N_GREY - 1;
}

/* The median of one region: radii rho[r0 .. r1) at the N_T directions. */
static double region_median(const uint8_t *image, long h, long w, long stride, const double *e, const double *rho,
                            long r0, long r1, const double *cos_t, const double *sin_t) {
    long hist[N_GREY];
    memset(hist, 0, sizeof hist);
    const double cx = e[0], cy = e[1], a = e[2], b = e[3], c = e[4], s = e[5];
    long count = 0;
    for (long r = r0; r < r1; r++) {
        const double ra = rho[r] * a, rb = rho[r] * b;
        for (int t = 0; t < N_T; t++) {
            const double x = ra * cos_t[t], y = rb * sin_t[t];
            const double u = rint((cx + c * x) - s * y);
            const double v = rint((cy + s * x) + c * y);
            if (u >= 0.0 && u < (double)w && v >= 0.0 && v < (double)h) {  /* false for NaN too */
                hist[image[(long)v * stride + (long)u]]++;
                count++;
            }
        }
    }
    if ((double)count < 0.5 * (double)((r1 - r0) * N_T)) return NAN;
    return (kth_grey(hist, (count - 1) / 2) + kth_grey(hist, count / 2)) / 2.0;
}

/* ratios[i] = median inside / max(max(median band_in, median band_out), 1) of ellipse i, with Python's
 * max(): a NaN first argument wins. The regions are rho[0 .. n_in), [n_in .. n_in + n_band),
 * [n_in + n_band .. n_in + 2 n_band). Returns 0, or -1 for bad sizes. */
int sd_interior_ratios(const uint8_t *image, long h, long w, long stride, const double *ellipses, long n,
                       const double *rho, long n_in, long n_band, const double *cos_t, const double *sin_t,
                       double *ratios) {
    if (!image || !ellipses || !rho || !cos_t || !sin_t || !ratios) return -1;
    if (h <= 0 || w <= 0 || stride < w || n < 0 || n_in <= 0 || n_band <= 0) return -1;
    for (long i = 0; i < n; i++) {
        const double *e = ellipses + 6 * i;
        const double inside = region_median(image, h, w, stride, e, rho, 0, n_in, cos_t, sin_t);
        const double band_in = region_median(image, h, w, stride, e, rho, n_in, n_in + n_band, cos_t, sin_t);
        const double band_out = region_median(image, h, w, stride, e, rho, n_in + n_band, n_in + 2 * n_band, cos_t, sin_t);
        double band = band_out > band_in ? band_out : band_in;
        band = 1.0 > band ? 1.0 : band;
        ratios[i] = inside / band;
    }
    return 0;
}

/* The bilinear weights of each 1/32-pixel fraction (fx + 32 fy), scaled by 2^15: exact integers. */
static int32_t remap_weights[1024][4];
static int remap_weights_ready = 0;

#if defined(__GNUC__)
__attribute__((constructor))  /* filled when the library loads, before any thread can call the remap */
#endif
static void init_remap_weights(void) {
    for (int f = 0; f < 1024; f++) {
        const int fx = f & 31, fy = f >> 5;
        remap_weights[f][0] = (32 - fx) * (32 - fy) * 32;
        remap_weights[f][1] = fx * (32 - fy) * 32;
        remap_weights[f][2] = (32 - fx) * fy * 32;
        remap_weights[f][3] = fx * fy * 32;
    }
    remap_weights_ready = 1;
}

/* dst (out_h × out_w, row stride dst_stride) = remap of src (h × w, row stride src_stride) through the
 * fixed-point maps xy (out_h × out_w pairs of int16: integer x, y) and frac (out_h × out_w uint16:
 * fraction x + 32 · fraction y, in 1/32 pixel). Returns 0, or -1 for bad sizes. */
int sd_remap_fixed(const uint8_t *src, long h, long w, long src_stride, const int16_t *xy, const uint16_t *frac,
                   long out_h, long out_w, uint8_t *dst, long dst_stride) {
    if (!src || !xy || !frac || !dst) return -1;
    if (h < 2 || w < 2 || src_stride < w || out_h <= 0 || out_w <= 0 || dst_stride < out_w) return -1;
    if (!remap_weights_ready) init_remap_weights();
    for (long r = 0; r < out_h; r++) {
        const int16_t *m = xy + 2 * r * out_w;
        const uint16_t *f = frac + r * out_w;
        uint8_t *d = dst + r * dst_stride;
        for (long c = 0; c < out_w; c++) {
            const long x = m[2 * c], y = m[2 * c + 1];
            const int32_t *wt = remap_weights[f[c] & 1023];
            int32_t sum;
            if ((unsigned long)x < (unsigned long)(w - 1) && (unsigned long)y < (unsigned long)(h - 1)) {
                const uint8_t *p = src + y * src_stride + x;
                sum = p[0] * wt[0] + p[1] * wt[1] + p[src_stride] * wt[2] + p[src_stride + 1] * wt[3];
            } else if (x >= w || x + 1 < 0 || y >= h || y + 1 < 0) {
                d[c] = 0;  /* the whole neighbourhood outside: the border value */
                continue;
            } else {  /* part of it outside: those neighbours are the border value 0 */
                const int x_in = x >= 0 && x < w, x1_in = x + 1 >= 0 && x + 1 < w;
                const int y_in = y >= 0 && y < h, y1_in = y + 1 >= 0 && y + 1 < h;
                sum = 0;
                if (y_in && x_in) sum += src[y * src_stride + x] * wt[0];
                if (y_in && x1_in) sum += src[y * src_stride + x + 1] * wt[1];
                if (y1_in && x_in) sum += src[(y + 1) * src_stride + x] * wt[2];
                if (y1_in && x1_in) sum += src[(y + 1) * src_stride + x + 1] * wt[3];
            }
            d[c] = (uint8_t)((sum + (1 << 14)) >> 15);
        }
    }
    return 0;
}

/* The same remap through a packed map: packed[i] = (y · w + x) << 10 | fraction for the output pixels
 * whose 2x2 neighbourhood lies inside the (contiguous, h × w) src; the others (border[0 .. n_border))
 * are remapped from xy and frac as sd_remap_fixed does. dst is contiguous, n = out_h · out_w. */
/* The inner pixels of sd_remap_packed: dst[i] for each packed[i] whose offset is at most last (the others
 * are skipped, the border list has them). The weights (32 - fx)(32 - fy) · 32 ... of remap_weights are
 * 32 times whole numbers, so (sum + 2^14) >> 15 is (sum / 32 + 2^9) >> 10, the same integer: the bilinear
 * sum is taken with the weights / 32, as (p00 (32 - fx) + p01 fx)(32 - fy) + (p10 (32 - fx) + p11 fx) fy
 * (integers: any grouping is exact). Neighbours are read two bytes at a time. */
static void remap_inner(const uint8_t *restrict src, long w, long last, const uint32_t *restrict packed, long i0,
                        long n, uint8_t *restrict dst) {
    for (long i = i0; i < n; i++) {
        const uint32_t v = packed[i];
        const long off = (long)(v >> 10);
        if (off > last) continue;  /* a border pixel (in the border list): guards the reads as well */
        const int32_t fx = (int32_t)(v & 31), fy = (int32_t)((v >> 5) & 31), gx = 32 - fx, gy = 32 - fy;
        const uint8_t *p = src + off;
        const int32_t s = (p[0] * gx + p[1] * fx) * gy + (p[w] * gx + p[w + 1] * fx) * fy;
        dst[i] = (uint8_t)((s + (1 << 9)) >> 10);
    }
}

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#include <immintrin.h>
/* remap_inner eight pixels at a time with AVX2's gathers (where the CPU has AVX2 and SEWERDRONE_REMAP_SCALAR is not
 * set: the tests compare both with OpenCV) (the top pair of neighbours from the 4 bytes at the
 * offset, the bottom pair from the 4 bytes ending at offset + w + 1, so no read passes the image's last
 * byte); a border pixel's lane reads at the clamped offset last and its value is overwritten by the border
 * list afterwards. The same integers as remap_inner. */
__attribute__((target("avx2"))) static void remap_inner_avx2(const uint8_t *restrict src, long w, long last,
                                                             const uint32_t *restrict packed, long n,
                                                             uint8_t *restrict dst) {
    const __m256i vlast = _mm256_set1_epi32((int)last), wm2 = _mm256_set1_epi32((int)(w - 2));
    const __m256i m31 = _mm256_set1_epi32(31), v32 = _mm256_set1_epi32(32), mff = _mm256_set1_epi32(0xFF);
    const __m256i half = _mm256_set1_epi32(1 << 9);
    long i = 0;
    for (; i + 8 <= n; i += 8) {
        const __m256i v = _mm256_loadu_si256((const __m256i *)(packed + i));
        const __m256i off = _mm256_min_epu32(_mm256_srli_epi32(v, 10), vlast);
        const __m256i fx = _mm256_and_si256(v, m31), fy = _mm256_and_si256(_mm256_srli_epi32(v, 5), m31);
        const __m256i gx = _mm256_sub_epi32(v32, fx), gy = _mm256_sub_epi32(v32, fy);
        const __m256i top = _mm256_i32gather_epi32((const int *)src, off, 1);
        const __m256i bot = _mm256_i32gather_epi32((const int *)src, _mm256_add_epi32(off, wm2), 1);
        const __m256i p00 = _mm256_and_si256(top, mff), p01 = _mm256_and_si256(_mm256_srli_epi32(top, 8), mff);
        const __m256i p10 = _mm256_and_si256(_mm256_srli_epi32(bot, 16), mff), p11 = _mm256_srli_epi32(bot, 24);
        const __m256i a = _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(p00, gx), _mm256_mullo_epi32(p01, fx)), gy);
        const __m256i b = _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(p10, gx), _mm256_mullo_epi32(p11, fx)), fy);
        const __m256i r = _mm256_srli_epi32(_mm256_add_epi32(_mm256_add_epi32(a, b), half), 10);
        const __m256i r16 = _mm256_packus_epi32(r, r);         /* per 128-bit lane: r0..r3 r0..r3 | r4..r7 ... */
        const __m256i r8 = _mm256_packus_epi16(r16, r16);      /* bytes r0..r3 (x4) | r4..r7 (x4) */
        const uint32_t lo = (uint32_t)_mm_cvtsi128_si32(_mm256_castsi256_si128(r8));
        const uint32_t hi = (uint32_t)_mm_cvtsi128_si32(_mm256_extracti128_si256(r8, 1));
        memcpy(dst + i, &lo, 4);
        memcpy(dst + i + 4, &hi, 4);
    }
    remap_inner(src, w, last, packed, i, n, dst);
}
static int remap_avx2(void) {
    static int have = -1;  /* an idempotent race at worst */
    if (have < 0) {
        __builtin_cpu_init();
        have = __builtin_cpu_supports("avx2");
    }
    return have;
}
#endif

int sd_remap_packed(const uint8_t *src, long h, long w, const uint32_t *packed, long n, const int32_t *border,
                    long n_border, const int16_t *xy, const uint16_t *frac, long out_w, uint8_t *dst) {
    if (!src || !packed || !dst || (n_border > 0 && (!border || !xy || !frac))) return -1;
    if (h < 2 || w < 2 || n <= 0 || out_w <= 0 || h * w > (1L << 22)) return -1;
    if (!remap_weights_ready) init_remap_weights();
    const long last = (h - 1) * w - 2;  /* the largest offset whose 2x2 neighbourhood is in the image */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
    if (remap_avx2() && !getenv("SEWERDRONE_REMAP_SCALAR"))
        remap_inner_avx2(src, w, last, packed, n, dst);
    else
#endif
        remap_inner(src, w, last, packed, 0, n, dst);
    for (long k = 0; k < n_border; k++) {
        const long i = border[k];
        if (i < 0 || i >= n) return -1;
        sd_remap_fixed(src, h, w, w, xy + 2 * i, frac + i, 1, 1, dst + i, 1);
    }
    return 0;
}
