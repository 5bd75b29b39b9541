/*
 * The free-space evidence's compiled kernels, loaded through ctypes by
 * agent/car/detect/freespace.py (the Python module around them is empty). Each has a numpy
 * twin there, with the same arithmetic, operation for operation, so that the two give the
 * same answer; tests/test_freespace.py compares them. Built with -ffp-contract=off: a fused
 * multiply-add would round a ray's end in a stall's frame differently from numpy and move
 * it across a band's edge.
 *
 * parkagent_ray_pairs: per (ray, stall) pair, both ends of the ray in the stall's frame,
 * whether it ended in the face zone (a hit), passed through the pass band and ended behind
 * it (a pass), ended inside the stall (kept for the spread). numpy builds some thirty
 * temporaries the size of the pairs (millions on a dense lot); here a pair is a few dozen
 * operations in registers. The hits and passes add each pair's weight in the pairs' order,
 * as numpy's add.at does.
 *
 * parkagent_pairs_near: freespace._pairs_near's (ray, stall) pairs, the ray's midpoint within
 * half its length plus the stall's half diagonal of the stall's centre. scipy's cKDTree
 * builds a tree of every ray (10^5 a segment) to meet a few hundred stalls; here the stalls
 * go in a grid and each ray visits the cells within its reach. The distance is the tree's
 * own expression (the square root of a sum of squares started at zero), so the same pairs.
 *
 * parkagent_group_sort: values ordered by group, then by value (numpy's
 * val[lexsort((val, k))]), by a counting sort on the group and a sort of each group.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static inline double dot2(double a0, double a1, double b0, double b1)
{
    /* np.einsum("ij,ij->i") over two columns: a sum started at zero */
    double acc = 0.0;
    acc += a0 * b0;
    acc += a1 * b1;
    return acc;
}

static inline double fmin_np(double a, double b) { return a < b ? a : b; }
static inline double fmax_np(double a, double b) { return a > b ? a : b; }

int64_t parkagent_ray_pairs(int64_t np_, const int64_t *ri, const int64_t *rk,
                            const double *origins, const double *points, const double *w,
                            const double *mid, const double *inward, const double *bu,
                            const double *bv0, const double *bv1, const double *fu,
                            const double *fv0, const double *fv1, const double *in_u,
                            const double *in_v1, double *hits, double *passes, int64_t *out_k,
                            double *out_u, double *out_v)
{
    int64_t n_in = 0;
    for (int64_t p = 0; p < np_; p++) {
        const int64_t i = ri[p], k = rk[p];
        const double mx = mid[2 * k], my = mid[2 * k + 1];
        const double ix = inward[2 * k], iy = inward[2 * k + 1];
        const double ax = -iy, ay = ix; /* StallFrames.across */
        const double dpx = points[2 * i] - mx, dpy = points[2 * i + 1] - my;
        const double dox = origins[2 * i] - mx, doy = origins[2 * i + 1] - my;
        const double u_p = dot2(dpx, dpy, ax, ay);
        const double v_p = dot2(dpx, dpy, ix, iy);
        const double u_o = dot2(dox, doy, ax, ay);
        const double v_o = dot2(dox, doy, ix, iy);
        const int hit = (fabs(u_p) <= fu[k]) && (v_p >= fv0[k]) && (v_p <= fv1[k]);
        /* Liang-Barsky, as freespace.ray_counts */
        const double du = u_p - u_o, dv = v_p - v_o;
        double t0 = 0.0, t1 = 1.0;
        const double d_[2] = {du, dv}, lo_[2] = {-bu[k], bv0[k]}, hi_[2] = {bu[k], bv1[k]};
        const double o_[2] = {u_o, v_o};
        for (int a = 0; a < 2; a++) {
            const double d = d_[a], lo = lo_[a], hi = hi_[a], o = o_[a];
            const int flat = d == 0.0;
            const int outside = flat && ((o < lo) || (o > hi));
            double lo_t, hi_t;
            if (flat) {
                lo_t = -INFINITY;
                hi_t = outside ? -INFINITY : INFINITY;
            } else {
                const double ta = (lo - o) / d, tb = (hi - o) / d;
                lo_t = fmin_np(ta, tb);
                hi_t = fmax_np(ta, tb);
            }
            t0 = fmax_np(t0, lo_t);
            t1 = fmin_np(t1, hi_t);
        }
        const int crossed = (t0 < t1) && (t1 < 1.0) && !hit && (v_p > bv1[k]);
        if (hit)
            hits[k] += w[i];
        if (crossed)
            passes[k] += w[i];
        if ((fabs(u_p) <= in_u[k]) && (v_p >= fv0[k]) && (v_p <= in_v1[k])) {
            out_k[n_in] = k;
            out_u[n_in] = u_p;
            out_v[n_in] = v_p;
            n_in++;
        }
    }
    return n_in;
}

int64_t parkagent_pairs_near(int64_t m, const double *mid_r, const double *half_len, int64_t n,
                             const double *centre, const double *half_diag, double reach,
                             int64_t cap, int64_t *out_i, int64_t *out_k)
{
    /* reach: the largest half length plus the largest half diagonal. Fills at most cap
     * pairs, returns how many there are (the caller retries with more room), -1 out of
     * memory. */
    if (m == 0 || n == 0)
        return 0;
    double x0 = centre[0], x1 = centre[0], y0 = centre[1], y1 = centre[1];
    for (int64_t k = 1; k < n; k++) {
        x0 = fmin_np(x0, centre[2 * k]);
        x1 = fmax_np(x1, centre[2 * k]);
        y0 = fmin_np(y0, centre[2 * k + 1]);
        y1 = fmax_np(y1, centre[2 * k + 1]);
    }
    /* cells of the reach, at most 1024 a side (the cell grows for a wide spread) */
    double cell = reach > 1e-3 ? reach : 1e-3;
    const double span = fmax_np(x1 - x0, y1 - y0);
    if (span / cell > 1023.0)
        cell = span / 1023.0;
    const int64_t nx = (int64_t)((x1 - x0) / cell) + 1, ny = (int64_t)((y1 - y0) / cell) + 1;
    int64_t *head = calloc((size_t)(nx * ny + 1), sizeof(int64_t));
    int64_t *order = malloc((size_t)n * sizeof(int64_t));
    int64_t *cell_of = malloc((size_t)n * sizeof(int64_t));
    if (head == NULL || order == NULL || cell_of == NULL) {
        free(head);
        free(order);
        free(cell_of);
        return -1;
    }
    for (int64_t k = 0; k < n; k++) {
        const int64_t cx = (int64_t)((centre[2 * k] - x0) / cell);
        const int64_t cy = (int64_t)((centre[2 * k + 1] - y0) / cell);
        cell_of[k] = (cx < nx ? cx : nx - 1) * ny + (cy < ny ? cy : ny - 1);
        head[cell_of[k] + 1]++;
    }
    for (int64_t c = 0; c < nx * ny; c++)
        head[c + 1] += head[c];
    {
        int64_t *fill = malloc((size_t)(nx * ny) * sizeof(int64_t));
        if (fill == NULL) {
            free(head);
            free(order);
            free(cell_of);
            return -1;
        }
        memcpy(fill, head, (size_t)(nx * ny) * sizeof(int64_t));
        for (int64_t k = 0; k < n; k++) /* ascending k within a cell */
            order[fill[cell_of[k]]++] = k;
        free(fill);
    }
    double hd_max = 0.0;
    for (int64_t k = 0; k < n; k++)
        hd_max = fmax_np(hd_max, half_diag[k]);
    int64_t got = 0;
    for (int64_t i = 0; i < m; i++) {
        const double px = mid_r[2 * i], py = mid_r[2 * i + 1];
        const double r = half_len[i] + hd_max;
        /* the cells any stall within r lies in (a margin of a cell for the rounding) */
        int64_t cx0 = (int64_t)floor((px - r - x0) / cell) - 1, cx1 = (int64_t)floor((px + r - x0) / cell) + 1;
        int64_t cy0 = (int64_t)floor((py - r - y0) / cell) - 1, cy1 = (int64_t)floor((py + r - y0) / cell) + 1;
        if (cx1 < 0 || cy1 < 0 || cx0 >= nx || cy0 >= ny)
            continue;
        cx0 = cx0 < 0 ? 0 : cx0;
        cy0 = cy0 < 0 ? 0 : cy0;
        cx1 = cx1 >= nx ? nx - 1 : cx1;
        cy1 = cy1 >= ny ? ny - 1 : cy1;
        for (int64_t cx = cx0; cx <= cx1; cx++)
            for (int64_t cy = cy0; cy <= cy1; cy++) {
                const int64_t c = cx * ny + cy;
                for (int64_t q = head[c]; q < head[c + 1]; q++) {
                    const int64_t k = order[q];
                    const double d0 = px - centre[2 * k], d1 = py - centre[2 * k + 1];
                    double s = 0.0;
                    s += d0 * d0;
                    s += d1 * d1;
                    if (sqrt(s) <= half_len[i] + half_diag[k]) {
                        if (got < cap) {
                            out_i[got] = i;
                            out_k[got] = k;
                        }
                        got++;
                    }
                }
            }
    }
    free(head);
    free(order);
    free(cell_of);
    return got;
}

static int cmp_double(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int64_t parkagent_group_sort(int64_t m, const int64_t *k, const double *val, int64_t n,
                             const int64_t *start, double *out)
{
    /* start: (n + 1) offsets of each group in out (the cumulative counts); 0 done, -1 out
     * of memory */
    int64_t *fill = malloc((size_t)(n > 0 ? n : 1) * sizeof(int64_t));
    if (fill == NULL)
        return -1;
    memcpy(fill, start, (size_t)n * sizeof(int64_t));
    for (int64_t j = 0; j < m; j++)
        out[fill[k[j]]++] = val[j];
    for (int64_t g = 0; g < n; g++)
        if (start[g + 1] - start[g] > 1)
            qsort(out + start[g], (size_t)(start[g + 1] - start[g]), sizeof(double), cmp_double);
    free(fill);
    return 0;
}

/* An extension module with no Python functions: ctypes loads the symbols above. */
static struct PyModuleDef rays_module = {
    PyModuleDef_HEAD_INIT, "_rays",
    "The free-space kernels of agent.car.detect (called through ctypes: agent.car.detect.freespace).",
    -1, NULL,
};

PyMODINIT_FUNC PyInit__rays(void) { return PyModule_Create(&rays_module); }
