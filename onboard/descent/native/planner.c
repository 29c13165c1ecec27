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

int sd_abi_version(void) { return 1; }

/* Each entry point is built for x86-64 with AVX2 (chosen at load time where the CPU has it) and for the
 * baseline: wider vectors for the same comparisons, selects and minima, so the same results. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define SD_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define SD_CLONES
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
    float *kv = malloc((size_t)w * 3 * sizeof(float));
    if (!kv)
        return -2;
    float *restrict cmin = kv + w, *restrict cmax = kv + 2 * w;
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
        for (int x = 0; x < w; x++) { /* the valid depths in raster order: store always, advance if valid */
            vals_out[n] = row[x];
            n += vrow[x];
        }
        if (y >= hp * ds)
            continue;
        float *restrict krow = known_out + (long)(y / ds) * wp;
        if (ds == 2) {
            for (int px = 0; px < wp; px++) {
                float a = kv[2 * px], b = kv[2 * px + 1], k = krow[px];
                float m = a < b ? a : b;
                krow[px] = m < k ? m : k;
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
    for (long i = 0; i < (long)hp * wp; i++) {
        int32_t l = labels[i];
        if ((uint32_t)l >= (uint32_t)n) {
            rc = -1;
            goto done;
        }
        if (l)
            area[l]++;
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
        for (int x = 0; x < wp; x++) {
            int32_t m = h1[x];
            m = h0[x] > m ? h0[x] : m;
            m = h2[x] > m ? h2[x] : m;
            if (m == 0 || lr[x] != 0)
                continue; /* not a border pixel: no invalid pixel around, or invalid itself */
            double d = (double)kr[x];
            sums[m] += d;
            counts[m]++;
            if (d < mins[m])
                mins[m] = d;
        }
    }
    for (int k = 0; k < n; k++) {
        double mean = counts[k] > 0 ? sums[k] / (double)counts[k] : INFINITY;
        int too_near = mins[k] <= near_limit;
        int hole = !too_near && (area[k] <= max_hole || mean < near_invalid) && isfinite(mins[k]);
        double f = too_near ? dmin : hole ? mins[k] : INFINITY;
        fill32[k] = k == 0 ? INFINITY : (float)f;
    }
    for (long i = 0; i < (long)hp * wp; i++) {
        float f = fill32[labels[i]], k = known[i];
        out[i] = f < k ? f : k;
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
