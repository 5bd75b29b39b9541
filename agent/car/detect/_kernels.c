/*
 * The detection's compiled kernels, loaded through ctypes by agent/car/detect/kernels.py (the
 * Python module around them is empty). Each has a numpy twin in the module that calls it,
 * with the same arithmetic, operation for operation, so that the two give the same answer;
 * the tests compare them. Built with -ffp-contract=off: a fused multiply-add would round a
 * squared distance differently from numpy and move a point lying on an edge across it.
 *
 * parkagent_disc_sums: the disc sums of agent/car/detect/meanshift.py (_DiscIndex._sums), one
 * query at a time. The numpy version spends ~80 % of its time gathering the samples of the
 * boundary band (the cells the circle's edge may cross) into temporaries and summing them
 * with reduceat: ~30 ns a sample in memory traffic for ~2 ns of arithmetic. Here each band
 * sample is read once from the sorted arrays and tested; the indices of those inside are
 * then summed in a second loop (see parkagent_disc_sums for the order of the sums, which
 * fixes the floats). The same neighbour sets: the cells' classification and the exact test
 * are the same float expressions. (The sums can differ in their last bits: numpy's reduceat adds pairwise,
 * this adds in turn; the identity weights and counts, integers, are exact either way.)
 *
 * parkagent_nearest_sample: agent/car/detect/pathframe.py's nearest path sample of each point,
 * what scipy's cKDTree.query gives there. A point metres from a path sampled every 0.1 m is
 * about as far from dozens of samples, and the tree visits several leaves and pays ~1 us a
 * query; here the samples are bucketed in square cells and each point looks at the rings of
 * cells around its own until no nearer sample can lie further out.
 *
 * parkagent_seen_mask: agent/car/detect/observed.py's seen_mask, the OR over (point, pose,
 * sensor) of "inside the sensor's range and field of view". numpy tests each triple within
 * reach in ~90 ns of temporaries; a line close to the path, in the gaps between the
 * wedges, meets ~10^6 of them. Here a triple costs a few ns and a point stops at its first
 * hit.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

#define NV 5 /* x, y, w1, w2, 1 */

static inline int64_t clip64(int64_t v, int64_t a, int64_t b)
{
    /* np.minimum(np.maximum(v, a), b) */
    if (v < a)
        v = a;
    if (v > b)
        v = b;
    return v;
}

/* fmax, floor and ceil without the libm calls (without SSE4.1 the compiler calls them; ~60
 * calls a query). The same values: the operands are finite (no NaN), and a zero's sign
 * cannot matter where max2 is used (it is squared, or 0.0 is added or multiplied to it);
 * the casts are exact for |v| < 2**63, which the callers' int64 casts assume anyway. */
static inline double max2(double a, double b) { return a > b ? a : b; }

static inline int64_t floor64(double v)
{
    int64_t t = (int64_t)v; /* truncation toward zero */
    return t - ((double)t > v);
}

static inline int64_t ceil64(double v)
{
    int64_t t = (int64_t)v;
    return t + ((double)t < v);
}

/* The samples idx[from, to) added on to one band's sums, in turn: the longer band's rest
 * after the two bands' common part (the same additions, in the same order, as there). */
static inline void add_rest(const double *xy, const int64_t *w, const int64_t *idx,
                            int64_t from, int64_t to, double *x, double *y, int64_t *w1,
                            int64_t *w2)
{
    for (int64_t b = from; b < to; b++) {
        int64_t k = idx[b];
        *x += xy[2 * k];
        *y += xy[2 * k + 1];
        *w1 += w[2 * k];
        *w2 += w[2 * k + 1];
    }
}

/* The samples k0 .. k1 - 1 of a band run tested one by one with the exact test; the indices
 * of those inside are appended to buf (branch-free: the index is always written, and the
 * count moves on only for a sample inside; about half the band is inside, a branch would
 * mispredict half the time). Returns the new count. */
static inline int64_t band_inside(const double *xy, int64_t k0, int64_t k1, double cx,
                                  double cy, double h2, int64_t *buf, int64_t nb)
{
    for (int64_t k = k0; k < k1; k++) {
        double dx = xy[2 * k] - cx;
        double dy = xy[2 * k + 1] - cy;
        buf[nb] = k;
        nb += dx * dx + dy * dy <= h2;
    }
    return nb;
}

/* For each of the m queries C (m, 2): sums (m, 5) of (x, y, w1, w2, 1) over the samples
 * within h. The tables are _DiscIndex's: xy (n, 2) and the identity weights w (n, 2, as
 * int64) in cell order, pre (n + 1, 5) the prefix sums of (x, y, w1, w2, 1), cs the cells' first sample,
 * and per strip (ntab of them, padded) lo, hi, off and empty; scratch: 2 n + 4 ncol indices.
 *
 * The floats are those of the numpy twin's classification and of this order of sums, which
 * must not change (the clusterings, and so the messages, follow the last bit of a mean):
 * per query, the inner runs' prefix differences added strip by strip; the lower band's
 * samples inside the disc added in turn, strips in order and samples in cell order, and
 * likewise the upper band's; the total (inner + lower) + upper. The two bands' x and y are
 * two separate chains of additions, summed here in one loop so that they overlap; a sample
 * outside adds nothing (adding v * 0.0 = +0.0 to a sum >= 0 changes no bit, so skipping it
 * is the same float). The weights and the count are integers below 2**53, exact in any
 * order and in int64 as in float64. */
void parkagent_disc_sums(int64_t m, const double *C, const double *xy, const int64_t *w,
                         const double *pre, const int64_t *cs, const int64_t *lo,
                         const int64_t *hi, const int64_t *off, const uint8_t *empty,
                         int64_t ntab, double h, double h2, double s, double inv_t, double eps,
                         double K, int64_t pad, int64_t ncol, int64_t n, int64_t *scratch,
                         double *tot)
{
    int64_t *blo = scratch, *bhi = scratch + n;
    int64_t *run = scratch + 2 * n; /* per strip: the lower and upper bands' runs */
    for (int64_t q = 0; q < m; q++) {
        double cx = C[2 * q], cy = C[2 * q + 1];
        double in[NV] = {0};
        int64_t nlo = 0, nhi = 0, nrun = 0;
        int64_t j0 = floor64((cx - h - eps) / s) + pad;
        double cyt = cy * inv_t + K;
        for (int64_t c = 0; c < ncol; c++) {
            int64_t j = j0 + c;
            if (j < 0 || j >= ntab || empty[j])
                continue; /* no samples there (beyond the table: a query off the cloud) */
            double u = cx - (double)(j - pad) * s;
            double dxn = max2(max2(u - (s + eps), -u - eps), 0.0);
            double dxf = max2(u, s - u) + eps;
            double a_max = sqrt(max2(h2 - dxn * dxn, 0.0)) * inv_t + eps * inv_t;
            if (dxn > h)
                a_max = -1.0;
            double a_min = sqrt(max2(h2 - dxf * dxf, 0.0)) * inv_t - eps * inv_t;
            int64_t l = lo[j], hh = hi[j], o = off[j];
            int64_t r_in0 = clip64(ceil64(cyt - a_min), l, hh);
            int64_t r_in1 = clip64((int64_t)(cyt + a_min), r_in0, hh);
            int64_t r_out0 = clip64((int64_t)(cyt - a_max), l, r_in0);
            int64_t r_out1 = clip64((int64_t)(cyt + a_max) + 1, r_in1, hh);
            int64_t ia = cs[r_out0 + o], ib = cs[r_in0 + o];
            int64_t ic = cs[r_in1 + o], id = cs[r_out1 + o];
            const double *pc = pre + NV * ic, *pb = pre + NV * ib;
            for (int k = 0; k < NV; k++)
                in[k] += pc[k] - pb[k];
            run[4 * nrun] = ia, run[4 * nrun + 1] = ib;
            run[4 * nrun + 2] = ic, run[4 * nrun + 3] = id;
            nrun++;
        }
        /* the bands after all the strips' arithmetic: that overlaps, not broken by the
         * bands' loops (whose exits mispredict) */
        for (int64_t r = 0; r < nrun; r++) {
            nlo = band_inside(xy, run[4 * r], run[4 * r + 1], cx, cy, h2, blo, nlo);
            nhi = band_inside(xy, run[4 * r + 2], run[4 * r + 3], cx, cy, h2, bhi, nhi);
        }
        double lx = 0.0, ly = 0.0, hx = 0.0, hy = 0.0;
        int64_t l1 = 0, l2 = 0, h1 = 0, h2w = 0; /* integer adds: off the FP units */
        int64_t both = nlo < nhi ? nlo : nhi, a = 0;
        for (; a < both; a++) {
            int64_t k = blo[a], g = bhi[a];
            lx += xy[2 * k];
            ly += xy[2 * k + 1];
            l1 += w[2 * k];
            l2 += w[2 * k + 1];
            hx += xy[2 * g];
            hy += xy[2 * g + 1];
            h1 += w[2 * g];
            h2w += w[2 * g + 1];
        }
        add_rest(xy, w, blo, a, nlo, &lx, &ly, &l1, &l2);
        add_rest(xy, w, bhi, a, nhi, &hx, &hy, &h1, &h2w);
        double *out = tot + NV * q;
        out[0] = (in[0] + lx) + hx;
        out[1] = (in[1] + ly) + hy;
        out[2] = (in[2] + (double)l1) + (double)h1;
        out[3] = (in[3] + (double)l2) + (double)h2w;
        out[4] = (in[4] + (double)nlo) + (double)nhi;
    }
}

/* The samples of one cell tried against the best so far (squared distance; the lowest
 * index among equal distances). xy is in cell order, order[a] the index of its a-th sample. */
static inline void nearest_in_cell(const double *xy, const int64_t *order, int64_t a0,
                                   int64_t a1, double px, double py, double *best, int64_t *arg)
{
    for (int64_t a = a0; a < a1; a++) {
        double dx = px - xy[2 * a], dy = py - xy[2 * a + 1];
        double d = dx * dx + dy * dy;
        if (d <= *best) {
            int64_t j = order[a];
            if (d < *best || j < *arg) {
                *best = d;
                *arg = j;
            }
        }
    }
}

/* For each of the m points q (m, 2, finite): the index of its nearest sample. The k >= 1
 * samples are bucketed into the nx * ny cells of side g from (x0, y0), xy (k, 2) in cell
 * order: cell c = iy * nx + ix holds xy[start[c] .. start[c + 1]), sample order[a] being
 * the a-th. The point's own cell is ring 0; a sample beyond ring r is at least r g away, so
 * the search stops after the first ring r with the best distance below r g, or once the
 * rings hold the whole grid. (The cells' bounds are floats, as the bucketing was: they are
 * exact to ~1e-12 m, which can only matter between two samples equally near to that.) */
void parkagent_nearest_sample(int64_t m, const double *q, const double *xy, const int64_t *order,
                              const int64_t *start, int64_t nx, int64_t ny, double x0, double y0,
                              double g, int64_t *out)
{
    for (int64_t i = 0; i < m; i++) {
        double px = q[2 * i], py = q[2 * i + 1];
        int64_t cx = floor64((px - x0) / g), cy = floor64((py - y0) / g);
        double best = INFINITY;
        int64_t arg = -1;
        for (int64_t r = 0;; r++) {
            int64_t xlo = cx - r, xhi = cx + r, ylo = cy - r, yhi = cy + r;
            int64_t ix0 = xlo > 0 ? xlo : 0, ix1 = xhi < nx - 1 ? xhi : nx - 1;
            int64_t iy0 = ylo > 0 ? ylo : 0, iy1 = yhi < ny - 1 ? yhi : ny - 1;
            for (int64_t iy = iy0; iy <= iy1; iy++) {
                const int64_t *row = start + iy * nx;
                /* the row's distance from the point, then each cell's: a lower bound for
                 * its samples' (a cell that cannot hold a nearer one is not read) */
                double by = (double)iy * g + y0, dyc = max2(max2(by - py, py - (by + g)), 0.0);
                if (dyc * dyc > best)
                    continue;
                if (iy == ylo || iy == yhi) { /* the ring's top or bottom row: all of it */
                    for (int64_t ix = ix0; ix <= ix1; ix++) {
                        double bx = (double)ix * g + x0;
                        double dxc = max2(max2(bx - px, px - (bx + g)), 0.0);
                        if (dxc * dxc + dyc * dyc <= best)
                            nearest_in_cell(xy, order, row[ix], row[ix + 1], px, py, &best,
                                            &arg);
                    }
                } else { /* its sides: the two end cells */
                    if (xlo >= 0 && xlo < nx)
                        nearest_in_cell(xy, order, row[xlo], row[xlo + 1], px, py, &best, &arg);
                    if (xhi != xlo && xhi >= 0 && xhi < nx)
                        nearest_in_cell(xy, order, row[xhi], row[xhi + 1], px, py, &best, &arg);
                }
            }
            double reach = (double)r * g;
            if (arg >= 0 && best < reach * reach)
                break;
            if (xlo <= 0 && ylo <= 0 && xhi >= nx - 1 && yhi >= ny - 1)
                break; /* the rings so far hold the whole grid: every sample was tried */
        }
        out[i] = arg;
    }
}

/* numpy's float remainder (npy_divmod): the result has the divisor's sign */
static inline double py_mod(double a, double b)
{
    double mod = fmod(a, b);
    if (mod != 0.0) {
        if ((b < 0) != (mod < 0))
            mod += b;
    } else {
        mod = copysign(0.0, b);
    }
    return mod;
}

/* For each of the m points xy (m, 2): whether some pose (px, py, with cp = cos(-heading),
 * sp = sin(-heading)), tried in the given order of n pose indices, had some sensor (k rows
 * of x, y, yaw, range, half fov) seeing it. reach2: a squared distance from the pose beyond
 * which no sensor reaches (conservative; the exact test decides). */
void parkagent_seen_mask(int64_t m, const double *xy, int64_t n, const double *px,
                         const double *py, const double *cp, const double *sp,
                         const int64_t *order, int64_t k, const double *sensors, double reach2,
                         uint8_t *seen)
{
    const double pi = 3.141592653589793, two_pi = 2 * 3.141592653589793;
    for (int64_t i = 0; i < m; i++) {
        double qx = xy[2 * i], qy = xy[2 * i + 1];
        uint8_t hit = 0;
        for (int64_t a = 0; a < n && !hit; a++) {
            int64_t j = order[a];
            double x = qx - px[j];
            double y = qy - py[j];
            if (x * x + y * y > reach2)
                continue;
            double c = cp[j], s = sp[j];
            double fwd = c * x - s * y;
            double left = s * x + c * y;
            for (int64_t q = 0; q < k; q++) {
                const double *sn = sensors + 5 * q;
                double dx = fwd - sn[0];
                double dy = left - sn[1];
                if (dx * dx + dy * dy <= sn[3] * sn[3]) {
                    double az = atan2(dy, dx) - sn[2];
                    az = py_mod(az + pi, two_pi) - pi;
                    if (fabs(az) <= sn[4]) {
                        hit = 1;
                        break;
                    }
                }
            }
        }
        seen[i] = hit;
    }
}

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernels",
    "The compiled kernels of agent.car.detect (called through ctypes: agent.car.detect.kernels).", -1,
    NULL,
};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
