/* The manhole filter's darkness test (onboard/detection/manhole.py, interior_ratios), loaded with
 * ctypes (see sewerdrone/native.py). No Python API is used.
 *
 * The Python wrapper checks the image (2-D uint8, C-contiguous), the ellipses' array ((N, 6) float64:
 * cx, cy, a, b, cos(angle), sin(angle)) and the sample pattern's tables before calling; this function
 * reads the image only at indices it has checked against its size.
 *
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
