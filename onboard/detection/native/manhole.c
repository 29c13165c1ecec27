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
int sd_remap_packed(const uint8_t *src, long h, long w, const uint32_t *packed, long n, const int32_t *border,
                    long n_border, const int16_t *xy, const uint16_t *frac, long out_w, uint8_t *dst) {
    if (!src || !packed || !dst || (n_border > 0 && (!border || !xy || !frac))) return -1;
    if (h < 2 || w < 2 || n <= 0 || out_w <= 0 || h * w > (1L << 22)) return -1;
    if (!remap_weights_ready) init_remap_weights();
    const long last = (h - 1) * w - 2;  /* the largest offset whose 2x2 neighbourhood is in the image */
    for (long i = 0; i < n; i++) {
        const uint32_t v = packed[i];
        const long off = (long)(v >> 10);
        if (off > last) continue;  /* a border pixel (in the border list): guards the reads as well */
        const int32_t *wt = remap_weights[v & 1023];
        const uint8_t *p = src + off;
        dst[i] = (uint8_t)((p[0] * wt[0] + p[1] * wt[1] + p[w] * wt[2] + p[w + 1] * wt[3] + (1 << 14)) >> 15);
    }
    for (long k = 0; k < n_border; k++) {
        const long i = border[k];
        if (i < 0 || i >= n) return -1;
        sd_remap_fixed(src, h, w, w, xy + 2 * i, frac + i, 1, 1, dst + i, 1);
    }
    return 0;
}
