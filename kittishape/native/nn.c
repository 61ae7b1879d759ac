/* kittishape.native._nn: the neighbour kernels (loaded by kittishape.native as nn_kernel; built by
 * setup.py, optional: without them kittishape.neighbours uses scipy's cKDTree and NumPy). One
 * file, in sections, because its kernels share code: the grid serves knn and icp, the tree of
 * boxes nn_sq, chamfer and cloud; near_xy is the last section. Threads: threads.h.
 *
 * Exact k-nearest-neighbour search on a uniform grid, the kernel behind kittishape.ops.knn.
 *
 * The tie rule of kittishape.ops.knn, exactly: neighbours are ordered by the key (d2, j) with
 * d2 = ((rx - qx)^2 + (ry - qy)^2) + (rz - qz)^2 in double precision (in that order; built with
 * -ffp-contract=off, so no FMA changes the rounding) and j the reference index; equal keys go to
 * the smaller index. The grid only decides which points are looked at: queries are taken in cell
 * order; each visits the cells overlapping a cube around it, doubling the cube until no point
 * outside it can precede (or tie) the k-th key; a query far from the cloud (the next cube would
 * hold more cells than the cloud occupies) visits the occupied cells nearest first instead,
 * until the nearest unvisited cell is farther than the k-th key. Every bound carries a safety
 * margin far above the rounding of the cell assignment, so the result is the brute-force one
 * whatever the cell size.
 *
 * knn(q, r, b, n, m, k, bound2, ball, threads, out_idx, out_key):
 *   q (b, n, 3) and r (b, m, 3) C-contiguous float64 buffers; out_idx (b, n, k) int64 and
 *   out_key (b, n, k) float64 writable buffers.
 *   bound2 < 0: the k nearest (k <= m; the caller checks).
 *   bound2 >= 0: only points with d2 <= bound2 count; unfilled slots hold index m, key inf.
 *     ball != 0 as well (PointNet++'s ball query): unfilled slots repeat slot 0, and a query with
 *     no point inside gets the nearest point overall in every slot.
 *   threads > 1 splits the clouds of the batch over that many threads. The GIL is released.
 *
 * nn_sq(...) and chamfer(...): the nearest key alone (k = 1, no index), on a tree of boxes
 *   instead of the grid; see their section below. A NaN or infinite coordinate in either
 *   cloud: ValueError (checked here, so the callers need no pass of their own).
 *
 * cloud(p, n) -> capsule and cloud_nn_sq(q, r, out): nn_sq on trees built once; see below.
 *
 * near_xy(scan, n, stride, centres, reach2, b, counts) -> bytes: the crop's pre-filter for all
 *   of a scan's boxes in one pass (kittishape.tracking.frames.crop_boxes); see its section below.
 *
 * icp(src, n_valid, tgt, b, n, m, rot, trans, upright, iterations, tol, threads):
 *   refine_pose's ICP loop for a batch (kittishape.methods.registration.refine_poses; see the section
 *   below). src (b, n, 3) and tgt (b, m, 3) float64, of src only the first n_valid[c] rows
 *   (b,) int64 count; rot (b, 3, 3) and trans (b, 3) float64, the start, overwritten with the
 *   result; upright (b,) int64, nonzero: rotations about z only. Objects with n_valid < 3 (or
 *   m < 3) are left as they are; a non-finite moved point leaves NaN in rot (the caller
 *   refuses it; the caller passes finite targets).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "threads.h"

#define MAX_DIM 256 /* cells per axis */
/* tuning (measured on car crops and completions): cell edge sqrt(HF * bbox area / m), and
 * the largest first guess of the k-th distance, in cells */
#ifndef HF
#define HF 8.0
#endif
#ifndef GUESS_MAX
#define GUESS_MAX 1.0
#endif

typedef struct {
    double lo[3], h, inv_h, scale;
    int64_t dim[3];
    int64_t *start; /* (cells + 1) first sorted point of each cell */
    double *pts;    /* (3, m) x, y, z rows of the points sorted by cell (in a cell by index) */
    int64_t m;
    int64_t *ids;   /* (m,) their indices */
    const double *src; /* (m, 3) the points as given */
    int64_t n_occ;  /* occupied cells, and of each: its id, (i, j, l) and the lower corner */
    int64_t *occ_id, *occ_ijl;
    double *occ_lo; /* (3, n_occ) */
} Grid;

/* floor((v - lo) / h) clamped to the grid; t >= 0 here, so truncation is the floor (no libm
 * floor(), a library call on the x86-64 baseline) */
static inline int64_t cell_of(const Grid *g, int a, double v)
{
    const double t = (v - g->lo[a]) * g->inv_h;
    if (!(t >= 0)) return 0; /* also NaN */
    if (t >= (double)g->dim[a]) return g->dim[a] - 1;
    return (int64_t)t;
}

/* Cell size: a few points per occupied cell if the cloud is a surface (car crops are), at least
 * `min_h` (the ball radius), the cell counts capped; then the points sorted by cell and the list
 * of occupied cells (for far queries). */
static int grid_build(Grid *g, const double *r, int64_t m, double min_h)
{
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int64_t i = 0; i < m; i++)
        for (int a = 0; a < 3; a++) {
            const double v = r[3 * i + a];
            if (v < lo[a]) lo[a] = v;
            if (v > hi[a]) hi[a] = v;
        }
    double ext[3], emax = 0;
    for (int a = 0; a < 3; a++) {
        ext[a] = hi[a] - lo[a];
        if (ext[a] > emax) emax = ext[a];
    }
    const double area = 2 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[2] * ext[0]);
    double h = area > 0 ? sqrt(HF * area / (double)m) : emax / (double)(m > 1 ? m : 1);
    if (h < min_h) h = min_h;
    if (!(h > 0)) h = 1.0; /* a single point (or all equal) */
    for (;;) {
        double cells = 1;
        for (int a = 0; a < 3; a++) {
            double d = floor(ext[a] / h) + 1;
            if (d > MAX_DIM) d = MAX_DIM + 1;
            cells *= d;
        }
        int over = 0;
        for (int a = 0; a < 3; a++) over |= floor(ext[a] / h) + 1 > MAX_DIM;
        if (!over && cells <= 4.0 * (double)m + 64) break;
        h *= 1.25;
    }
    g->m = m;
    g->src = r;
    g->h = h;
    g->inv_h = 1.0 / h;
    g->scale = 0;
    for (int a = 0; a < 3; a++) {
        if (fabs(lo[a]) > g->scale) g->scale = fabs(lo[a]);
        if (fabs(hi[a]) > g->scale) g->scale = fabs(hi[a]);
    }
    int64_t cells = 1;
    for (int a = 0; a < 3; a++) {
        g->lo[a] = lo[a];
        g->dim[a] = (int64_t)floor(ext[a] / h) + 1;
        cells *= g->dim[a];
    }
    g->start = (int64_t *)calloc((size_t)cells + 1, sizeof(int64_t));
    g->pts = (double *)malloc((size_t)(m > 0 ? m : 1) * 3 * sizeof(double));
    g->ids = (int64_t *)malloc((size_t)(m > 0 ? m : 1) * sizeof(int64_t));
    int64_t *cell = (int64_t *)malloc((size_t)(m > 0 ? m : 1) * sizeof(int64_t));
    if (!g->start || !g->pts || !g->ids || !cell) {
        free(g->start); free(g->pts); free(g->ids); free(cell);
        g->start = NULL; g->pts = NULL; g->ids = NULL;
        return -1;
    }
    for (int64_t i = 0; i < m; i++) {
        const double *p = r + 3 * i;
        const int64_t c = (cell_of(g, 0, p[0]) * g->dim[1] + cell_of(g, 1, p[1])) * g->dim[2]
                          + cell_of(g, 2, p[2]);
        cell[i] = c;
        g->start[c + 1]++;
    }
    for (int64_t c = 0; c < cells; c++) g->start[c + 1] += g->start[c];
    int64_t *fill = (int64_t *)malloc((size_t)cells * sizeof(int64_t));
    if (!fill) {
        free(g->start); free(g->pts); free(g->ids); free(cell);
        g->start = NULL; g->pts = NULL; g->ids = NULL;
        return -1;
    }
    memcpy(fill, g->start, (size_t)cells * sizeof(int64_t));
    for (int64_t i = 0; i < m; i++) { /* counting sort: stable, so indices ascend in a cell */
        const int64_t s = fill[cell[i]]++;
        g->pts[s] = r[3 * i];
        g->pts[m + s] = r[3 * i + 1];
        g->pts[2 * m + s] = r[3 * i + 2];
        g->ids[s] = i;
    }
    free(fill);
    free(cell);
    g->n_occ = 0;
    for (int64_t c = 0; c < cells; c++) g->n_occ += g->start[c + 1] > g->start[c];
    g->occ_id = (int64_t *)malloc((size_t)(g->n_occ + 1) * sizeof(int64_t));
    g->occ_ijl = (int64_t *)malloc((size_t)(g->n_occ + 1) * 3 * sizeof(int64_t));
    g->occ_lo = (double *)malloc((size_t)(g->n_occ + 1) * 3 * sizeof(double));
    if (!g->occ_id || !g->occ_ijl || !g->occ_lo) {
        free(g->start); free(g->pts); free(g->ids);
        free(g->occ_id); free(g->occ_ijl); free(g->occ_lo);
        g->start = NULL; g->pts = NULL; g->ids = NULL;
        g->occ_id = NULL; g->occ_ijl = NULL; g->occ_lo = NULL;
        return -1;
    }
    int64_t o = 0;
    for (int64_t c = 0; c < cells; c++) {
        if (g->start[c + 1] == g->start[c]) continue;
        const int64_t ijl[3] = {c / (g->dim[1] * g->dim[2]), (c / g->dim[2]) % g->dim[1],
                                c % g->dim[2]};
        g->occ_id[o] = c;
        for (int a = 0; a < 3; a++) {
            g->occ_ijl[3 * o + a] = ijl[a];
            g->occ_lo[a * g->n_occ + o] = g->lo[a] + (double)ijl[a] * g->h;
        }
        o++;
    }
    return 0;
}

static void grid_free(Grid *g)
{
    free(g->start); free(g->pts); free(g->ids);
    free(g->occ_id); free(g->occ_ijl); free(g->occ_lo);
}

/* Insert (key, id) into the sorted top list of capacity k holding *cnt entries. */
static inline void top_insert(double *tk, int64_t *ti, int64_t *cnt, int64_t k, double key,
                              int64_t id)
{
    int64_t c = *cnt;
    if (c == k) {
        if (key > tk[k - 1] || (key == tk[k - 1] && id > ti[k - 1])) return;
        c = k - 1;
    }
    int64_t j = c;
    while (j > 0 && (tk[j - 1] > key || (tk[j - 1] == key && ti[j - 1] > id))) {
        tk[j] = tk[j - 1];
        ti[j] = ti[j - 1];
        j--;
    }
    tk[j] = key;
    ti[j] = id;
    *cnt = c + 1;
}

/* Offer the sorted points s0..e-1 to the top list: keys in blocks (a loop the compiler
 * vectorises), then the few that beat the current k-th key or the bound. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
__attribute__((target_clones("avx2", "default")))
#endif
static void scan(const Grid *g, const double *q, int64_t s0, int64_t e, int64_t k,
                 double bound2, double *tk, int64_t *ti, int64_t *cnt)
{
    const double *xs = g->pts, *ys = g->pts + g->m, *zs = g->pts + 2 * g->m;
    const double qx = q[0], qy = q[1], qz = q[2];
    double d[64];
    for (int64_t b0 = s0; b0 < e; b0 += 64) {
        const int64_t nb = e - b0 < 64 ? e - b0 : 64;
        for (int64_t t = 0; t < nb; t++) {
            const double dx = xs[b0 + t] - qx, dy = ys[b0 + t] - qy, dz = zs[b0 + t] - qz;
            double v = dx * dx + dy * dy;
            d[t] = v + dz * dz;
        }
        double thr = *cnt == k && tk[k - 1] < bound2 ? tk[k - 1] : bound2;
        for (int64_t t = 0; t < nb; t++) {
            if (d[t] <= thr) {
                top_insert(tk, ti, cnt, k, d[t], g->ids[b0 + t]);
                thr = *cnt == k && tk[k - 1] < bound2 ? tk[k - 1] : bound2;
            }
        }
    }
}

/* The occupied cells outside the visited box [o0, o1], nearest first: each step takes the
 * nearest unvisited cell (its box enlarged by the margin) and stops once that one cannot hold a
 * point at or below the k-th key (or the bound). dist: scratch for n_occ values. */
static void far_scan(const Grid *g, const double *q, int64_t k, double bound2, double margin,
                     const int64_t *o0, const int64_t *o1, double *dist, double *tk,
                     int64_t *ti, int64_t *cnt)
{
    const int64_t n = g->n_occ;
    const double *lx = g->occ_lo, *ly = g->occ_lo + n, *lz = g->occ_lo + 2 * n;
    const double h = g->h;
    for (int64_t o = 0; o < n; o++) {
        const int64_t *ijl = g->occ_ijl + 3 * o;
        if (ijl[0] >= o0[0] && ijl[0] <= o1[0] && ijl[1] >= o0[1] && ijl[1] <= o1[1] &&
            ijl[2] >= o0[2] && ijl[2] <= o1[2]) {
            dist[o] = INFINITY; /* visited */
            continue;
        }
        double dx = lx[o] - margin - q[0], dy = ly[o] - margin - q[1], dz = lz[o] - margin - q[2];
        const double ex = q[0] - (lx[o] + h + margin), ey = q[1] - (ly[o] + h + margin),
                     ez = q[2] - (lz[o] + h + margin);
        dx = dx > ex ? dx : ex;
        dy = dy > ey ? dy : ey;
        dz = dz > ez ? dz : ez;
        dx = dx > 0 ? dx : 0;
        dy = dy > 0 ? dy : 0;
        dz = dz > 0 ? dz : 0;
        dist[o] = (dx * dx + dy * dy) + dz * dz;
    }
    /* the nearest cells first (one argmin each) until k points are in hand, then one pass
     * over the rest with the k-th key as the bar */
    for (;;) {
        int64_t best = -1;
        double bd = INFINITY;
        for (int64_t o = 0; o < n; o++)
            if (dist[o] < bd) {
                bd = dist[o];
                best = o;
            }
        if (best < 0) return;
        const double thr = *cnt == k && tk[k - 1] < bound2 ? tk[k - 1] : bound2;
        /* the box distance is a lower bound (the margin covers rounding); slack on top */
        if (bd * (1 - 1e-9) > thr) return;
        const int64_t c = g->occ_id[best];
        scan(g, q, g->start[c], g->start[c + 1], k, bound2, tk, ti, cnt);
        dist[best] = INFINITY;
        if (*cnt == k) break;
    }
    for (int64_t o = 0; o < n; o++) {
        const double thr = tk[k - 1] < bound2 ? tk[k - 1] : bound2;
        if (dist[o] * (1 - 1e-9) <= thr) {
            const int64_t c = g->occ_id[o];
            scan(g, q, g->start[c], g->start[c + 1], k, bound2, tk, ti, cnt);
        }
    }
}

/* The queries of one cell, taken one after the other: their bounding box, and (once one of them
 * is far) each occupied cell's distance from that box, a lower bound for all of them */
typedef struct {
    double lo[3], hi[3], margin;
    double *gd; /* (n_occ) scratch; valid once `ready` */
    int ready;
    int64_t prev_id; /* the previous far query's nearest point (-1: none) */
    double prev[3];
} Group;

static inline double box_gap2(const double *lo, const double *hi, double blo0, double blo1,
                              double blo2, double h, double margin)
{
    const double b0[3] = {blo0 - margin, blo1 - margin, blo2 - margin};
    double s = 0;
    for (int a = 0; a < 3; a++) {
        const double top = b0[a] + h + 2 * margin;
        double d = b0[a] - hi[a];
        const double e = lo[a] - top;
        d = d > e ? d : e;
        d = d > 0 ? d : 0;
        s += d * d;
    }
    return s;
}

/* k = 1, far: one pass over the occupied cells, skipping those whose distance from the group's
 * box (and then from q) exceeds the best key so far; the previous far query's nearest point
 * goes in first, so that bar is low from the start. */
static void far_scan_group(const Grid *g, Group *grp, const double *q, double bound2,
                           double margin, const int64_t *o0, const int64_t *o1, double *tk,
                           int64_t *ti, int64_t *cnt)
{
    const int64_t n = g->n_occ;
    const double *lx = g->occ_lo, *ly = g->occ_lo + n, *lz = g->occ_lo + 2 * n;
    if (!grp->ready) {
        for (int64_t o = 0; o < n; o++)
            grp->gd[o] = box_gap2(grp->lo, grp->hi, lx[o], ly[o], lz[o], g->h, grp->margin);
        grp->ready = 1;
    }
    if (grp->prev_id >= 0) {
        const double dx = grp->prev[0] - q[0], dy = grp->prev[1] - q[1], dz = grp->prev[2] - q[2];
        double d = dx * dx + dy * dy;
        d = d + dz * dz;
        if (d <= bound2) top_insert(tk, ti, cnt, 1, d, grp->prev_id);
    }
    for (int64_t o = 0; o < n; o++) {
        const double thr = *cnt == 1 && tk[0] < bound2 ? tk[0] : bound2;
        if (grp->gd[o] * (1 - 1e-9) > thr) continue;
        const int64_t *ijl = g->occ_ijl + 3 * o;
        if (ijl[0] >= o0[0] && ijl[0] <= o1[0] && ijl[1] >= o0[1] && ijl[1] <= o1[1] &&
            ijl[2] >= o0[2] && ijl[2] <= o1[2])
            continue; /* visited by the cube */
        if (box_gap2(q, q, lx[o], ly[o], lz[o], g->h, margin) * (1 - 1e-9) > thr) continue;
        const int64_t c = g->occ_id[o];
        scan(g, q, g->start[c], g->start[c + 1], 1, bound2, tk, ti, cnt);
    }
}

/* The k nearest of q (by the tie rule) with key <= bound2 (bound2 = inf: no bound); returns how
 * many were found (k unless the bound or m cut it short). dist: scratch for far_scan.
 *
 * Visits the cells that overlap the cube [q - R, q + R], R = *radius at first (the caller's
 * guess of the k-th distance); every point within R of q lies in those cells, so once the k-th
 * key is at most R^2 (with a margin for rounding) no unvisited point can precede or tie it.
 * Otherwise R doubles and only the new cells are visited. *radius returns the k-th distance
 * found (the next query's guess). */
static int64_t search(const Grid *g, const double *q, int64_t k, double bound2, double *radius,
                      double *dist, Group *grp, double *tk, int64_t *ti)
{
    int64_t cnt = 0;
    /* margin: cell assignment and these bounds round (relative 1e-16 of the coordinates), so
     * a point may sit a hair outside its cell: stop only with room to spare */
    double qs = fabs(q[0]);
    if (fabs(q[1]) > qs) qs = fabs(q[1]);
    if (fabs(q[2]) > qs) qs = fabs(q[2]);
    const double margin = 1e-7 * g->h + 1e-12 * (g->scale + qs);
    const double rb = sqrt(bound2); /* inf without a bound */
    /* the previous query's k-th distance, but small: a far query (whose guess is large) is
     * followed by near ones, and too large a cube scans far more points than the doublings */
    double R = *radius;
    if (!(R > 0) || R > GUESS_MAX * g->h) R = GUESS_MAX * g->h;
    if (R > rb + 2 * margin) R = rb + 2 * margin;
    /* the query's own cell first (its points are the likely neighbours, so the k-th key, and
     * with it the pruning below, is tight early); it starts the visited box */
    int64_t o0[3], o1[3];
    for (int a = 0; a < 3; a++) o0[a] = o1[a] = cell_of(g, a, q[a]);
    {
        const int64_t own = (o0[0] * g->dim[1] + o0[1]) * g->dim[2] + o0[2];
        scan(g, q, g->start[own], g->start[own + 1], k, bound2, tk, ti, &cnt);
    }
    for (;;) {
        int64_t a0[3], a1[3];
        int whole = 1;
        for (int a = 0; a < 3; a++) {
            a0[a] = cell_of(g, a, q[a] - R);
            a1[a] = cell_of(g, a, q[a] + R);
            whole &= a0[a] == 0 && a1[a] == g->dim[a] - 1;
        }
        for (int64_t i = a0[0]; i <= a1[0]; i++) {
            const int in_i = i >= o0[0] && i <= o1[0];
            const double xlo = g->lo[0] + (double)i * g->h - margin;
            double gx = xlo - q[0];
            if (q[0] - (xlo + g->h + 2 * margin) > gx) gx = q[0] - (xlo + g->h + 2 * margin);
            gx = gx > 0 ? gx * gx : 0;
            for (int64_t j = a0[1]; j <= a1[1]; j++) {
                /* skip the row, or trim it, by its cells' distance from q: once k points are
                 * in hand, cells that cannot beat the k-th key are left out (for good: the key
                 * only falls) */
                const double thr = cnt == k && tk[k - 1] < bound2 ? tk[k - 1] : bound2;
                const double ylo = g->lo[1] + (double)j * g->h - margin;
                double gy = ylo - q[1];
                if (q[1] - (ylo + g->h + 2 * margin) > gy) gy = q[1] - (ylo + g->h + 2 * margin);
                const double gij = gx + (gy > 0 ? gy * gy : 0);
                if (gij * (1 - 1e-9) > thr) continue;
                int64_t l0 = a0[2], l1 = a1[2];
                if (thr < INFINITY) {
                    const double rz = sqrt(thr - gij > 0 ? thr - gij : 0) * (1 + 1e-9) + margin;
                    const int64_t z0 = cell_of(g, 2, q[2] - rz), z1 = cell_of(g, 2, q[2] + rz);
                    if (z0 > l0) l0 = z0;
                    if (z1 < l1) l1 = z1;
                    if (l0 > l1) continue;
                }
                const int64_t row = (i * g->dim[1] + j) * g->dim[2];
                /* the cells of a row are contiguous in the sorted points: one or two spans
                 * (around the part visited already) */
                if (in_i && j >= o0[1] && j <= o1[1]) {
                    const int64_t v1 = o0[2] - 1 < l1 ? o0[2] - 1 : l1;
                    const int64_t v0 = o1[2] + 1 > l0 ? o1[2] + 1 : l0;
                    if (l0 <= v1)
                        scan(g, q, g->start[row + l0], g->start[row + v1 + 1], k, bound2, tk,
                             ti, &cnt);
                    if (v0 <= l1)
                        scan(g, q, g->start[row + v0], g->start[row + l1 + 1], k, bound2, tk,
                             ti, &cnt);
                } else {
                    scan(g, q, g->start[row + l0], g->start[row + l1 + 1], k, bound2, tk, ti,
                         &cnt);
                }
            }
        }
        for (int a = 0; a < 3; a++) {
            o0[a] = a0[a];
            o1[a] = a1[a];
        }
        if (whole) break; /* every cell visited */
        const double lb = R - margin; /* every point within lb of q has been seen */
        if (lb > 0) {
            if (lb >= rb) break; /* the whole ball is covered */
            if (cnt == k && tk[k - 1] <= lb * lb) break;
        }
        /* far from the cloud: the next cube would hold more cells than the cloud occupies,
         * so visit the occupied cells by their distance instead (nearest first, until the
         * nearest unvisited one is farther than the k-th key) */
        double next = 1;
        for (int a = 0; a < 3; a++) {
            const double f = 4 * R * g->inv_h;
            const double w = (f < 1e9 ? (double)(int64_t)f : 1e9) + 2;
            next *= w < (double)g->dim[a] ? w : (double)g->dim[a];
        }
        if (next > 2.0 * (double)g->n_occ + 8) {
            if (k == 1 && grp != NULL) {
                far_scan_group(g, grp, q, bound2, margin, o0, o1, tk, ti, &cnt);
                if (cnt == 1) { /* the next far query of the group starts from this point */
                    grp->prev_id = ti[0];
                    memcpy(grp->prev, g->src + 3 * ti[0], 3 * sizeof(double));
                }
            } else {
                far_scan(g, q, k, bound2, margin, o0, o1, dist, tk, ti, &cnt);
            }
            break;
        }
        R *= 2;
        if (R > rb + 2 * margin) R = rb + 2 * margin;
    }
    if (cnt > 0) *radius = sqrt(tk[cnt - 1]);
    return cnt;
}

typedef struct {
    const double *q, *r;
    int64_t n, m, k, c0, c1;
    double bound2;
    int ball;
    int64_t *idx;
    double *key;
    int failed;
} Job;

static void *run_job(void *arg)
{
    Job *jb = (Job *)arg;
    const int64_t n = jb->n, m = jb->m, k = jb->k;
    const double bound2 = jb->bound2 < 0 ? INFINITY : jb->bound2;
    double *tk = (double *)malloc((size_t)k * sizeof(double));
    int64_t *ti = (int64_t *)malloc((size_t)k * sizeof(int64_t));
    double *dist = (double *)malloc((size_t)(4 * m + 72) * sizeof(double)); /* >= n_occ */
    if (!tk || !ti || !dist) {
        free(tk); free(ti); free(dist);
        jb->failed = 1;
        return NULL;
    }
    /* ball: cells of the radius, so a query looks at about 27 of them */
    const double min_h = jb->bound2 >= 0 && jb->ball ? sqrt(jb->bound2) : 0;
    for (int64_t c = jb->c0; c < jb->c1; c++) {
        Grid g;
        if (grid_build(&g, jb->r + c * m * 3, m, min_h)) {
            jb->failed = 1;
            break;
        }
        /* queries in cell order: neighbours in space follow each other, so the previous
         * k-th distance is a good first guess and the cells stay in cache */
        const int64_t cells = g.dim[0] * g.dim[1] * g.dim[2];
        int64_t *qcell = (int64_t *)malloc((size_t)(n > 0 ? n : 1) * sizeof(int64_t));
        int64_t *order = (int64_t *)malloc((size_t)(n > 0 ? n : 1) * sizeof(int64_t));
        int64_t *fill = (int64_t *)calloc((size_t)cells + 1, sizeof(int64_t));
        if (!qcell || !order || !fill) {
            free(qcell); free(order); free(fill);
            grid_free(&g);
            jb->failed = 1;
            break;
        }
        for (int64_t i = 0; i < n; i++) {
            const double *q = jb->q + (c * n + i) * 3;
            qcell[i] = (cell_of(&g, 0, q[0]) * g.dim[1] + cell_of(&g, 1, q[1])) * g.dim[2]
                       + cell_of(&g, 2, q[2]);
            fill[qcell[i] + 1]++;
        }
        for (int64_t e = 0; e < cells; e++) fill[e + 1] += fill[e];
        for (int64_t i = 0; i < n; i++) order[fill[qcell[i]]++] = i;
        free(fill);
        double guess = jb->bound2 >= 0 ? sqrt(jb->bound2) : g.h;
        Group grp;
        grp.gd = dist;
        for (int64_t oq = 0; oq < n; oq++) {
            const int64_t i = order[oq];
            const double *q = jb->q + (c * n + i) * 3;
            int64_t *oi = jb->idx + (c * n + i) * k;
            double *ok = jb->key + (c * n + i) * k;
            if (oq == 0 || qcell[i] != qcell[order[oq - 1]]) { /* a new cell's queries */
                double qs = 0;
                for (int a = 0; a < 3; a++) grp.lo[a] = grp.hi[a] = q[a];
                for (int64_t e = oq + 1; e < n && qcell[order[e]] == qcell[i]; e++) {
                    const double *p = jb->q + (c * n + order[e]) * 3;
                    for (int a = 0; a < 3; a++) {
                        if (p[a] < grp.lo[a]) grp.lo[a] = p[a];
                        if (p[a] > grp.hi[a]) grp.hi[a] = p[a];
                    }
                }
                for (int a = 0; a < 3; a++) {
                    if (fabs(grp.lo[a]) > qs) qs = fabs(grp.lo[a]);
                    if (fabs(grp.hi[a]) > qs) qs = fabs(grp.hi[a]);
                }
                grp.margin = 1e-7 * g.h + 1e-12 * (g.scale + qs);
                grp.ready = 0;
                grp.prev_id = -1;
            }
            int64_t cnt = search(&g, q, k, bound2, &guess, dist, &grp, tk, ti);
            if (jb->bound2 >= 0) guess = sqrt(jb->bound2);
            if (jb->ball && cnt == 0) { /* empty ball: the nearest point, wherever it is */
                double r1 = g.h;
                search(&g, q, 1, INFINITY, &r1, dist, NULL, tk, ti);
                cnt = 1;
            }
            for (int64_t s = 0; s < k; s++) {
                if (s < cnt) {
                    oi[s] = ti[s];
                    ok[s] = tk[s];
                } else if (jb->ball) {
                    oi[s] = ti[0];
                    ok[s] = tk[0];
                } else {
                    oi[s] = m;
                    ok[s] = INFINITY;
                }
            }
        }
        free(order);
        free(qcell);
        grid_free(&g);
    }
    free(tk);
    free(ti);
    free(dist);
    return NULL;
}

/* An entry point's result once its buffers are filled: None, or MemoryError if a worker could
 * not allocate (called with the GIL held). */
static PyObject *none_or_nomem(int failed)
{
    if (failed) return PyErr_NoMemory();
    Py_RETURN_NONE;
}

static PyObject *knn(PyObject *self, PyObject *args)
{
    Py_buffer qb, rb, ib, kb;
    Py_ssize_t b, n, m, k;
    double bound2;
    int ball, threads;
    if (!PyArg_ParseTuple(args, "y*y*nnnndiiw*w*", &qb, &rb, &b, &n, &m, &k, &bound2, &ball,
                          &threads, &ib, &kb))
        return NULL;
    PyObject *ret = NULL;
    if (b < 0 || n < 0 || m < 1 || k < 1 || (bound2 < 0 && k > m)) {
        PyErr_SetString(PyExc_ValueError, "knn: bad sizes (need m >= 1, 1 <= k, k <= m "
                                          "without a bound)");
    } else if (qb.len != (Py_ssize_t)(b * n * 3 * sizeof(double)) ||
               rb.len != (Py_ssize_t)(b * m * 3 * sizeof(double)) ||
               ib.len != (Py_ssize_t)(b * n * k * sizeof(int64_t)) ||
               kb.len != (Py_ssize_t)(b * n * k * sizeof(double))) {
        PyErr_SetString(PyExc_ValueError, "knn: buffer sizes do not match (b, n, 3), (b, m, 3), "
                                          "(b, n, k)");
    } else {
        threads = ks_clamp_threads(threads, b, KS_MAX_THREADS);
        Job jobs[64];
        int failed = 0;
        Py_BEGIN_ALLOW_THREADS
        for (int t = 0; t < threads; t++) {
            Job *jb = &jobs[t];
            jb->q = (const double *)qb.buf;
            jb->r = (const double *)rb.buf;
            jb->n = n; jb->m = m; jb->k = k;
            jb->c0 = b * t / threads;
            jb->c1 = b * (t + 1) / threads;
            jb->bound2 = bound2;
            jb->ball = ball;
            jb->idx = (int64_t *)ib.buf;
            jb->key = (double *)kb.buf;
            jb->failed = 0;
        }
        ks_run_jobs(run_job, jobs, sizeof(Job), threads, 1);
        for (int t = 0; t < threads; t++) failed |= jobs[t].failed;
        Py_END_ALLOW_THREADS
        ret = none_or_nomem(failed);
    }
    PyBuffer_Release(&qb);
    PyBuffer_Release(&rb);
    PyBuffer_Release(&ib);
    PyBuffer_Release(&kb);
    return ret;
}

/* ---- k = 1, keys only: nn_sq and chamfer, behind kittishape.neighbours.search.nn_sq_np and chamfer_np.
 * Each query's key to its nearest reference point: the minimum over the reference of
 * d2 = ((rx - qx)^2 + (ry - qy)^2) + (rz - qz)^2 in double precision, the brute-force value bit
 * for bit (a minimum does not depend on the order it is taken in; which point gives it, the tie
 * rule's other half, is not asked for here).
 *
 * A tree of boxes instead of the grid: a query far from the cloud (a truth point against a
 * partial crop) costs the grid a pass over its occupied cells, the tree only the nodes near
 * it. The distinct points are sorted along a Morton curve (a radix sort of their codes on the
 * cloud's bounding cube) and cut into leaves of BV_LEAF consecutive points, each in blocks of
 * BV_SUB; node i of the complete binary tree above the leaves (heap order: children 2i, 2i + 1)
 * and every block hold the min and max of their points' coordinates. The pruning is exact
 * without a margin: a box's gap to a point (or to another box) is summed as a key is (per axis
 * the larger of lo - q and q - hi, 0 inside; the same subtractions, squares and order of the
 * sums), so by the monotonicity of rounding it is at most the key of any point inside. A node
 * or block is left out only when its gap is not below the key it would have to beat.
 *
 * The queries go GROUP at a time, neighbours on their own Morton curve; a group visits the
 * nodes nearest its box first and takes the keys of every point of a block for all its queries
 * at once (branch-free loops the compiler vectorises over the queries), so its best keys are
 * soon tight and the rest of the tree is cut off by the worst of them.
 *
 * Copies (a resampled crop repeats its points) are taken once on either side: in Morton order
 * they are neighbours (the same code), and equal coordinates give equal keys (-0.0 against 0.0
 * too: the differences differ at most in the sign of a zero, which squaring drops).
 *
 * nn_sq(q, r, n, m, out):
 *   q (n, 3) and r (m, 3) C-contiguous float64 buffers (finite: the caller checks), m >= 1;
 *   out (n,) float64, each query's smallest key. The GIL is released.
 * chamfer(a, b, n, m, threads, out_ab, out_ba):
 *   out_ab (n,) = nn_sq(a, b), out_ba (m,) = nn_sq(b, a), n, m >= 1, from one tree per cloud
 *   (each cloud's sorted points are the other's queries); threads > 1: the two halves side by
 *   side on two threads. The GIL is released.
 */

#ifndef BV_LEAF
#define BV_LEAF 64 /* points per leaf (measured on the pipeline's clouds: 64 beats 16 and 32) */
#endif
#ifndef GROUP
#define GROUP 16 /* queries taken together (16 beats 8; 24 and 32 are no faster) */
#endif
#ifndef NN1_BRUTE
#define NN1_BRUTE 64 /* at most this many queries: every point, no tree (it costs more) */
#endif
#ifndef BV_SUB
#define BV_SUB 16 /* points per block of a leaf, each with its own box (16 beats 8 and 64) */
#endif
#define RUN_LOOK 8 /* a copy is looked for among the last RUN_LOOK distinct points of its code */

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__) && \
    !defined(NN1_NO_CLONES)
#define NN1_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define NN1_CLONES
#endif
#if defined(__GNUC__)
#define NN1_INLINE static inline __attribute__((always_inline))
#else
#define NN1_INLINE static inline
#endif
#if defined(_MSC_VER)
#define NN1_RESTRICT __restrict
#else
#define NN1_RESTRICT restrict
#endif
#if defined(__GNUC__) && !defined(__clang__)
/* The loops below select (`a > b ? a : b`) between values they compute; GCC 12 leaves such
 * loops scalar under trapping math ("control flow in loop") and vectorises them without it.
 * No value changes: trapping math only concerns FP exceptions, which nothing here enables;
 * contraction is named again so that it stays off (checked: no FMA with -mfma either). */
#pragma GCC push_options
#pragma GCC optimize("no-trapping-math", "fp-contract=off")
#endif

typedef struct {
    double *xs, *ys, *zs; /* the distinct points in Morton order, then inf up to whole leaves */
    int64_t m;            /* how many distinct */
    int32_t *rep;         /* (n) which of them each input point is (NULL: not asked for) */
} Sorted;

typedef struct {
    double lo[3], hi[3];
} Box;

typedef struct {
    Sorted p;
    int64_t leaves; /* P, a power of two; leaf j holds the points [j L, (j + 1) L) */
    Box *box;       /* (2P) node 1 the root, node i's children 2i, 2i + 1, leaf j node P + j;
                     * a leaf past the points: lo = inf, hi = -inf (every gap inf) */
    Box *sub;       /* (P * BV_LEAF / BV_SUB) the leaves' blocks of BV_SUB points (in box) */
} Bvh;

static inline uint32_t spread10(uint32_t v) /* bit k of v to bit 3k */
{
    v &= 0x3ff;
    v = (v | (v << 16)) & 0x030000FFu;
    v = (v | (v << 8)) & 0x0300F00Fu;
    v = (v | (v << 4)) & 0x030C30C3u;
    v = (v | (v << 2)) & 0x09249249u;
    return v;
}

static inline uint32_t quant(double v, double lo, double inv, double top)
{
    double t = (v - lo) * inv;
    t = t > 0 ? t : 0;
    t = t < top ? t : top;
    return (uint32_t)(int32_t)t;
}

/* code[i] = the Morton code of point i (B bits per axis from lo, inv per unit, top = 2^B - 1) */
NN1_CLONES
static void morton_codes(const double *p, int64_t n, const double *lo, double inv, double top,
                         uint32_t *code)
{
    for (int64_t i = 0; i < n; i++)
        code[i] = spread10(quant(p[3 * i], lo[0], inv, top)) << 2 |
                  spread10(quant(p[3 * i + 1], lo[1], inv, top)) << 1 |
                  spread10(quant(p[3 * i + 2], lo[2], inv, top));
}

/* The distinct points of p (n, 3), n >= 1, in Morton order (B bits per axis on p's bounding
 * cube, B growing with n; a stable radix sort in two passes) and, with want_rep, which of them
 * each point is; -1 if out of memory. The codes decide the order, nothing else. */
static int sort_points(Sorted *s, const double *p, int64_t n, int want_rep)
{
    double lo[3], hi[3];
    for (int a = 0; a < 3; a++) lo[a] = hi[a] = p[a];
    for (int64_t i = 1; i < n; i++)
        for (int a = 0; a < 3; a++) {
            const double v = p[3 * i + a];
            lo[a] = v < lo[a] ? v : lo[a];
            hi[a] = v > hi[a] ? v : hi[a];
        }
    double ext = 0;
    for (int a = 0; a < 3; a++)
        if (hi[a] - lo[a] > ext) ext = hi[a] - lo[a];
    const int B = n <= 4096 ? 6 : n <= (1 << 18) ? 8 : 10, D = 3 * B / 2;
    const uint32_t dmask = (1u << D) - 1;
    const double top = (double)((1u << B) - 1);
    const double inv = ext > 0 && ext < INFINITY ? (double)(1u << B) / ext : 0;
    const int64_t cap = (n + BV_LEAF - 1) / BV_LEAF * BV_LEAF;
    uint32_t *code = (uint32_t *)malloc((size_t)n * 2 * sizeof(uint32_t));
    int32_t *ord = (int32_t *)malloc((size_t)n * sizeof(int32_t));
    int32_t *cnt = (int32_t *)calloc((size_t)2 << D, sizeof(int32_t));
    s->xs = (double *)malloc((size_t)cap * 3 * sizeof(double));
    s->rep = want_rep ? (int32_t *)malloc((size_t)n * sizeof(int32_t)) : NULL;
    if (!code || !ord || !cnt || !s->xs || (want_rep && !s->rep)) {
        free(code); free(ord); free(cnt); free(s->xs); free(s->rep);
        s->xs = NULL;
        s->rep = NULL;
        return -1;
    }
    int32_t *c_lo = cnt, *c_hi = cnt + ((size_t)1 << D); /* both digits' counts, one pass */
    morton_codes(p, n, lo, inv, top, code);
    for (int64_t i = 0; i < n; i++) {
        c_lo[code[i] & dmask]++;
        c_hi[code[i] >> D]++;
    }
    int32_t acc_lo = 0, acc_hi = 0;
    for (int64_t b = 0; b < ((int64_t)1 << D); b++) {
        const int32_t x = c_lo[b], y = c_hi[b];
        c_lo[b] = acc_lo;
        c_hi[b] = acc_hi;
        acc_lo += x;
        acc_hi += y;
    }
    uint32_t *by_lo = code + n; /* by the low digit, then (stably) by the high one */
    for (int64_t i = 0; i < n; i++) by_lo[c_lo[code[i] & dmask]++] = (uint32_t)i;
    for (int64_t k = 0; k < n; k++) {
        const uint32_t i = by_lo[k];
        ord[c_hi[code[i] >> D]++] = (int32_t)i;
    }
    free(cnt);
    double *xs = s->xs, *ys = xs + cap, *zs = xs + 2 * cap;
    int64_t m = 0, run = 0; /* run: the first distinct point of the current code */
    for (int64_t k = 0; k < n; k++) {
        const int64_t i = ord[k];
        const double *v = p + 3 * i;
        if (k == 0 || code[i] != code[ord[k - 1]]) run = m;
        int64_t j = m - 1;
        const int64_t stop = m - RUN_LOOK > run ? m - RUN_LOOK : run;
        for (; j >= stop; j--)
            if (xs[j] == v[0] && ys[j] == v[1] && zs[j] == v[2]) break;
        if (j < stop) { /* new (or a copy too far back in a crowded code: kept twice) */
            xs[m] = v[0];
            ys[m] = v[1];
            zs[m] = v[2];
            j = m++;
        }
        if (s->rep) s->rep[i] = (int32_t)j;
    }
    free(code);
    free(ord);
    for (int64_t j = m; j < (m + BV_LEAF - 1) / BV_LEAF * BV_LEAF; j++)
        xs[j] = ys[j] = zs[j] = INFINITY; /* keys inf: never a nearest point */
    s->ys = ys;
    s->zs = zs;
    s->m = m;
    return 0;
}

static void sorted_free(Sorted *s)
{
    free(s->xs);
    free(s->rep);
}

/* The boxes of the blocks of BV_SUB points (t->sub), then of the leaves (their union): per
 * axis the min and max of the points; past the points lo = inf, hi = -inf. */
static void leaf_boxes(Bvh *t)
{
    const double *v[3] = {t->p.xs, t->p.ys, t->p.zs};
    const int64_t nsub = t->leaves * (BV_LEAF / BV_SUB);
    for (int64_t k = 0; k < nsub; k++) {
        Box *b = &t->sub[k];
        const int64_t s = k * BV_SUB, e = s + BV_SUB < t->p.m ? s + BV_SUB : t->p.m;
        for (int a = 0; a < 3; a++) {
            double lo = INFINITY, hi = -INFINITY;
            for (int64_t i = s; i < e; i++) {
                lo = v[a][i] < lo ? v[a][i] : lo;
                hi = v[a][i] > hi ? v[a][i] : hi;
            }
            b->lo[a] = lo;
            b->hi[a] = hi;
        }
    }
    for (int64_t j = 0; j < t->leaves; j++) {
        Box *b = &t->box[t->leaves + j];
        const Box *u = &t->sub[j * (BV_LEAF / BV_SUB)];
        for (int a = 0; a < 3; a++) {
            double lo = u[0].lo[a], hi = u[0].hi[a];
            for (int k = 1; k < BV_LEAF / BV_SUB; k++) {
                lo = u[k].lo[a] < lo ? u[k].lo[a] : lo;
                hi = u[k].hi[a] > hi ? u[k].hi[a] : hi;
            }
            b->lo[a] = lo;
            b->hi[a] = hi;
        }
    }
}

/* The tree of the distinct points of r (m, 3), m >= 1; -1 if out of memory. */
static int bvh_build(Bvh *t, const double *r, int64_t m, int want_rep)
{
    t->box = NULL;
    if (sort_points(&t->p, r, m, want_rep)) return -1;
    const int64_t nl = (t->p.m + BV_LEAF - 1) / BV_LEAF;
    int64_t P = 1;
    while (P < nl) P *= 2;
    t->leaves = P;
    t->box = (Box *)malloc((size_t)(2 * P + P * (BV_LEAF / BV_SUB)) * sizeof(Box));
    if (!t->box) {
        sorted_free(&t->p);
        return -1;
    }
    t->sub = t->box + 2 * P;
    leaf_boxes(t);
    for (int64_t i = P - 1; i >= 1; i--) {
        const Box *l = &t->box[2 * i], *r2 = &t->box[2 * i + 1];
        for (int a = 0; a < 3; a++) {
            t->box[i].lo[a] = l->lo[a] < r2->lo[a] ? l->lo[a] : r2->lo[a];
            t->box[i].hi[a] = l->hi[a] > r2->hi[a] ? l->hi[a] : r2->hi[a];
        }
    }
    return 0;
}

static void bvh_free(Bvh *t)
{
    sorted_free(&t->p);
    free(t->box);
}

/* a gap summed as a key, from the two one-sided differences per axis (d: below the interval,
 * e: above it; the larger, if positive, is the axis' gap), in the keys' order of operations */
NN1_INLINE double gap_key(double dx, double dy, double dz, double ex, double ey, double ez)
{
    dx = dx > ex ? dx : ex;
    dy = dy > ey ? dy : ey;
    dz = dz > ez ? dz : ez;
    dx = dx > 0 ? dx : 0;
    dy = dy > 0 ? dy : 0;
    dz = dz > 0 ? dz : 0;
    const double v = dx * dx + dy * dy;
    return v + dz * dz;
}

/* the gap between two boxes, summed as a key: at most the key of any point of one to any
 * point of the other (per axis a.lo - b.hi <= r - q for r >= a.lo, q <= b.hi) */
NN1_INLINE double box_box_gap(const Box *a, const Box *b)
{
    return gap_key(a->lo[0] - b->hi[0], a->lo[1] - b->hi[1], a->lo[2] - b->hi[2],
                   b->lo[0] - a->hi[0], b->lo[1] - a->hi[1], b->lo[2] - a->hi[2]);
}

/* best[i] = min(best[i], the keys of query i (qx, qy, qz)[i] to the points j0 <= j < j1 of xs,
 * ys, zs, x of point j at xs[j * step]), for the GROUP queries: every pair, branch-free */
NN1_INLINE void group_min(const double *xs, const double *ys, const double *zs, int64_t step,
                          int64_t j0, int64_t j1, const double *NN1_RESTRICT qx,
                          const double *NN1_RESTRICT qy, const double *NN1_RESTRICT qz,
                          double *NN1_RESTRICT best)
{
    for (int64_t j = j0; j < j1; j++) {
        const double rx = xs[j * step], ry = ys[j * step], rz = zs[j * step];
        for (int i = 0; i < GROUP; i++) {
            const double dx = rx - qx[i], dy = ry - qy[i], dz = rz - qz[i];
            double v = dx * dx + dy * dy;
            v = v + dz * dz;
            best[i] = v < best[i] ? v : best[i];
        }
    }
}

/* whether the box can hold a point with a key below best[i] for some query i of the group (its
 * gap to the query, at most the key of any point inside, is below best[i]) */
NN1_INLINE int group_near(const Box *bx, const double *NN1_RESTRICT qx,
                          const double *NN1_RESTRICT qy, const double *NN1_RESTRICT qz,
                          const double *NN1_RESTRICT best)
{
    const double l0 = bx->lo[0], l1 = bx->lo[1], l2 = bx->lo[2];
    const double h0 = bx->hi[0], h1 = bx->hi[1], h2 = bx->hi[2];
    double g[GROUP];
    for (int i = 0; i < GROUP; i++)
        g[i] = gap_key(l0 - qx[i], l1 - qy[i], l2 - qz[i], qx[i] - h0, qy[i] - h1, qz[i] - h2);
    int any = 0;
    for (int i = 0; i < GROUP; i++) any |= g[i] < best[i];
    return any;
}

/* the largest of the GROUP values (pairwise, element by element: no lane by lane reads) */
NN1_INLINE double group_max(const double *v)
{
    double m[GROUP / 2];
    for (int i = 0; i < GROUP / 2; i++) m[i] = v[i + GROUP / 2] > v[i] ? v[i + GROUP / 2] : v[i];
    for (int w = GROUP / 4; w > 0; w /= 2)
        for (int i = 0; i < w; i++) m[i] = m[i + w] > m[i] ? m[i + w] : m[i];
    return m[0];
}

typedef struct {
    double gap;
    int64_t node;
} Pending;

/* a binary heap of nodes, the smallest gap on top */
NN1_INLINE void heap_push(Pending *h, int64_t *n, double gap, int64_t node)
{
    int64_t i = (*n)++;
    while (i > 0) {
        const int64_t up = (i - 1) / 2;
        if (h[up].gap <= gap) break;
        h[i] = h[up];
        i = up;
    }
    h[i].gap = gap;
    h[i].node = node;
}

NN1_INLINE Pending heap_pop(Pending *h, int64_t *n)
{
    const Pending top = h[0], last = h[--*n];
    int64_t i = 0;
    for (;;) {
        int64_t c = 2 * i + 1;
        if (c >= *n) break;
        if (c + 1 < *n && h[c + 1].gap < h[c].gap) c++;
        if (!(h[c].gap < last.gap)) break;
        h[i] = h[c];
        i = c;
    }
    h[i] = last;
    return top;
}

/* out[u] = the smallest key of query u (of the sorted queries qs) over the tree t. A group's
 * nodes come off a heap by their gap to the group's box; u, the worst best key of the group,
 * bounds every one of its answers, so once the nearest node left is not nearer than u no
 * point left can beat any of them. Of a leaf, only the blocks near enough to some query (their
 * gap below its best key) are scanned. heap: room for 2 * leaves entries (a node is pushed
 * once). */
NN1_CLONES
static void bvh_query(const Bvh *t, const Sorted *qs, double *out, Pending *heap)
{
    const int64_t P = t->leaves;
    double qx[GROUP], qy[GROUP], qz[GROUP], best[GROUP];
    for (int64_t g0 = 0; g0 < qs->m; g0 += GROUP) {
        const int64_t ng = qs->m - g0 < GROUP ? qs->m - g0 : GROUP;
        Box gb;
        for (int i = 0; i < GROUP; i++) { /* a short group repeats its first query */
            const int64_t u = g0 + (i < ng ? i : 0);
            qx[i] = qs->xs[u];
            qy[i] = qs->ys[u];
            qz[i] = qs->zs[u];
            best[i] = INFINITY;
        }
        for (int a = 0; a < 3; a++) {
            const double *v = a == 0 ? qx : a == 1 ? qy : qz;
            double lo = v[0], hi = v[0];
            for (int i = 1; i < GROUP; i++) {
                lo = v[i] < lo ? v[i] : lo;
                hi = v[i] > hi ? v[i] : hi;
            }
            gb.lo[a] = lo;
            gb.hi[a] = hi;
        }
        double u = INFINITY;
        int64_t nh = 0;
        heap_push(heap, &nh, box_box_gap(&t->box[1], &gb), 1);
        while (nh > 0) {
            const Pending e = heap_pop(heap, &nh);
            if (!(e.gap < u)) break;
            if (e.node < P) {
                for (int64_t c = 2 * e.node; c <= 2 * e.node + 1; c++) {
                    const double g = box_box_gap(&t->box[c], &gb);
                    if (g < u) heap_push(heap, &nh, g, c);
                }
            } else {
                if (!group_near(&t->box[e.node], qx, qy, qz, best)) continue;
                /* its blocks, each if near enough to some query */
                const int64_t k0 = (e.node - P) * (BV_LEAF / BV_SUB);
                for (int64_t k = k0; k < k0 + BV_LEAF / BV_SUB; k++)
                    if (group_near(&t->sub[k], qx, qy, qz, best))
                        group_min(t->p.xs, t->p.ys, t->p.zs, 1, k * BV_SUB, (k + 1) * BV_SUB, qx,
                                  qy, qz, best);
                u = group_max(best);
            }
        }
        memcpy(out + g0, best, (size_t)ng * sizeof(double));
    }
}

/* A few queries: the keys of every point, GROUP queries at a time. */
NN1_CLONES
static void nn1_brute(const double *q, int64_t n, const double *r, int64_t m, double *out)
{
    double qx[GROUP], qy[GROUP], qz[GROUP], best[GROUP];
    for (int64_t g0 = 0; g0 < n; g0 += GROUP) {
        const int64_t ng = n - g0 < GROUP ? n - g0 : GROUP;
        for (int i = 0; i < GROUP; i++) {
            const double *v = q + 3 * (g0 + (i < ng ? i : 0));
            qx[i] = v[0];
            qy[i] = v[1];
            qz[i] = v[2];
            best[i] = INFINITY;
        }
        group_min(r, r + 1, r + 2, 3, 0, m, qx, qy, qz, best);
        memcpy(out + g0, best, (size_t)ng * sizeof(double));
    }
}

/* out[i] = the smallest key of q[i] (n, 3) over r (m, 3), m >= 1; -1 if out of memory. */
/* out[i] = the smallest key over the tree t of input point i of the sorted queries qs (n of
 * them, qs->rep mapping each to its distinct point); -1 if out of memory. */
static int query_sorted(const Bvh *t, const Sorted *qs, int64_t n, double *out)
{
    double *res = (double *)malloc((size_t)qs->m * sizeof(double));
    Pending *heap = (Pending *)malloc((size_t)(2 * t->leaves) * sizeof(Pending));
    const int ok = res && heap;
    if (ok) {
        bvh_query(t, qs, res, heap);
        for (int64_t i = 0; i < n; i++) out[i] = res[qs->rep[i]];
    }
    free(res);
    free(heap);
    return ok ? 0 : -1;
}

static int nn1_run(const double *q, int64_t n, const double *r, int64_t m, double *out)
{
    if (n <= NN1_BRUTE) {
        nn1_brute(q, n, r, m, out);
        return 0;
    }
    Bvh t;
    Sorted qs;
    if (bvh_build(&t, r, m, 0)) return -1;
    if (sort_points(&qs, q, n, 1)) {
        bvh_free(&t);
        return -1;
    }
    const int failed = query_sorted(&t, &qs, n, out);
    sorted_free(&qs);
    bvh_free(&t);
    return failed;
}

/* chamfer: a tree on each cloud, each one's sorted points the other's queries */
typedef struct {
    const double *p;
    int64_t n;
    Bvh t;
    int built, failed;
} Side;

static void *side_build(void *arg)
{
    Side *s = (Side *)arg;
    s->built = bvh_build(&s->t, s->p, s->n, 1) == 0;
    return NULL;
}

typedef struct {
    Side *mine;
    const Side *other;
    double *out;
} Half;

static void *half_query(void *arg)
{
    Half *h = (Half *)arg;
    if (query_sorted(&h->other->t, &h->mine->t.p, h->mine->n, h->out)) h->mine->failed = 1;
    return NULL;
}

/* out_ab = nn_sq(a, b), out_ba = nn_sq(b, a); threads > 1: b's half on a second thread */
static int chamfer_run(const double *a, int64_t n, const double *b, int64_t m, int threads,
                       double *out_ab, double *out_ba)
{
    Side sides[2];
    memset(sides, 0, sizeof sides);
    Side *sa = &sides[0], *sb = &sides[1];
    sa->p = a;
    sa->n = n;
    sb->p = b;
    sb->n = m;
    ks_run_jobs(side_build, sides, sizeof(Side), 2, threads > 1);
    int failed = !sa->built || !sb->built;
    if (!failed) {
        Half halves[2] = {{sa, sb, out_ab}, {sb, sa, out_ba}};
        ks_run_jobs(half_query, halves, sizeof(Half), 2, threads > 1);
        failed = sa->failed || sb->failed;
    }
    if (sa->built) bvh_free(&sa->t);
    if (sb->built) bvh_free(&sb->t);
    return failed ? -1 : 0;
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif

/* nonzero if any of the n doubles is NaN or infinite (the entry points refuse those clouds:
 * ValueError, as the Python side raised before calling) */
static int any_nonfinite(const double *v, int64_t n)
{
    int bad = 0;
    for (int64_t i = 0; i < n; i++) bad |= !isfinite(v[i]);
    return bad;
}

static PyObject *nonfinite_error(void)
{
    PyErr_SetString(PyExc_ValueError, "neighbour search: points must be finite (got NaN or inf)");
    return NULL;
}

/* nn_sq and chamfer: see the section's comment */
static PyObject *nn_sq(PyObject *self, PyObject *args)
{
    Py_buffer qb, rb, ob;
    Py_ssize_t n, m;
    if (!PyArg_ParseTuple(args, "y*y*nnw*", &qb, &rb, &n, &m, &ob)) return NULL;
    PyObject *ret = NULL;
    if (n < 0 || m < 1 || n > INT32_MAX / 2 || m > INT32_MAX / 2) {
        PyErr_SetString(PyExc_ValueError, "nn_sq: bad sizes (need m >= 1)");
    } else if (qb.len != (Py_ssize_t)(n * 3 * sizeof(double)) ||
               rb.len != (Py_ssize_t)(m * 3 * sizeof(double)) ||
               ob.len != (Py_ssize_t)(n * sizeof(double))) {
        PyErr_SetString(PyExc_ValueError, "nn_sq: buffer sizes do not match (n, 3), (m, 3), (n,)");
    } else {
        int failed, bad;
        Py_BEGIN_ALLOW_THREADS
        bad = any_nonfinite((const double *)qb.buf, 3 * n) ||
              any_nonfinite((const double *)rb.buf, 3 * m);
        failed = bad ? 0 : nn1_run((const double *)qb.buf, n, (const double *)rb.buf, m,
                                   (double *)ob.buf);
        Py_END_ALLOW_THREADS
        ret = bad ? nonfinite_error() : none_or_nomem(failed);
    }
    PyBuffer_Release(&qb);
    PyBuffer_Release(&rb);
    PyBuffer_Release(&ob);
    return ret;
}

static PyObject *chamfer(PyObject *self, PyObject *args)
{
    Py_buffer ab, bb, xb, yb;
    Py_ssize_t n, m;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*nniw*w*", &ab, &bb, &n, &m, &threads, &xb, &yb))
        return NULL;
    PyObject *ret = NULL;
    if (n < 1 || m < 1 || n > INT32_MAX / 2 || m > INT32_MAX / 2) {
        PyErr_SetString(PyExc_ValueError, "chamfer: bad sizes (need n, m >= 1)");
    } else if (ab.len != (Py_ssize_t)(n * 3 * sizeof(double)) ||
               bb.len != (Py_ssize_t)(m * 3 * sizeof(double)) ||
               xb.len != (Py_ssize_t)(n * sizeof(double)) ||
               yb.len != (Py_ssize_t)(m * sizeof(double))) {
        PyErr_SetString(PyExc_ValueError, "chamfer: buffer sizes do not match (n, 3), (m, 3), "
                                          "(n,), (m,)");
    } else {
        int failed, bad;
        Py_BEGIN_ALLOW_THREADS
        bad = any_nonfinite((const double *)ab.buf, 3 * n) ||
              any_nonfinite((const double *)bb.buf, 3 * m);
        failed = bad ? 0 : chamfer_run((const double *)ab.buf, n, (const double *)bb.buf, m,
                                       threads, (double *)xb.buf, (double *)yb.buf);
        Py_END_ALLOW_THREADS
        ret = bad ? nonfinite_error() : none_or_nomem(failed);
    }
    PyBuffer_Release(&ab);
    PyBuffer_Release(&bb);
    PyBuffer_Release(&xb);
    PyBuffer_Release(&yb);
    return ret;
}

/* ---- clouds: one tree per cloud, built once for many queries (kittishape.neighbours.search.Cloud: the
 * result tables ask for each output several times). cloud(p (n, 3) f64, n) -> capsule: the tree
 * of nn_sq / chamfer (their want_rep build) and a copy of the points (for a few queries, the
 * brute-force pass of nn_sq). cloud_nn_sq(q, r, out (nq,) f64): nn_sq(q's points, r's points),
 * the same keys; one side of chamfer is cloud_nn_sq(a, b) with a's tree as the sorted queries,
 * exactly as chamfer_run pairs them. */
typedef struct {
    Bvh t;
    double *pts; /* (n, 3) */
    int64_t n;
} Cloud;

#define CLOUD_NAME "kittishape.native._nn.cloud"

static void cloud_release(Cloud *c)
{
    bvh_free(&c->t);
    free(c->pts);
    free(c);
}

static void cloud_free(PyObject *cap)
{
    Cloud *c = (Cloud *)PyCapsule_GetPointer(cap, CLOUD_NAME);
    if (c) cloud_release(c);
}

static PyObject *cloud(PyObject *self, PyObject *args)
{
    Py_buffer pb;
    Py_ssize_t n;
    if (!PyArg_ParseTuple(args, "y*n", &pb, &n)) return NULL;
    PyObject *ret = NULL;
    if (n < 1 || n > INT32_MAX / 2) {
        PyErr_SetString(PyExc_ValueError, "cloud: bad size (need n >= 1)");
    } else if (pb.len != (Py_ssize_t)(n * 3 * sizeof(double))) {
        PyErr_SetString(PyExc_ValueError, "cloud: buffer size does not match (n, 3)");
    } else {
        Cloud *c = (Cloud *)calloc(1, sizeof *c);
        int bad = 0, failed = 0;
        if (c) {
            Py_BEGIN_ALLOW_THREADS
            bad = any_nonfinite((const double *)pb.buf, 3 * n);
            if (!bad) {
                c->pts = (double *)malloc((size_t)n * 3 * sizeof(double));
                failed = !c->pts || bvh_build(&c->t, (const double *)pb.buf, n, 1);
                if (!failed) memcpy(c->pts, pb.buf, (size_t)n * 3 * sizeof(double));
            }
            Py_END_ALLOW_THREADS
            c->n = n;
        }
        if (bad) {
            nonfinite_error();
            free(c);
        } else if (!c || failed) {
            if (c) free(c->pts);
            free(c);
            PyErr_NoMemory();
        } else {
            ret = PyCapsule_New(c, CLOUD_NAME, cloud_free);
            if (!ret) cloud_release(c);
        }
    }
    PyBuffer_Release(&pb);
    return ret;
}

static PyObject *cloud_nn_sq(PyObject *self, PyObject *args)
{
    PyObject *qc, *rc;
    Py_buffer ob;
    if (!PyArg_ParseTuple(args, "OOw*", &qc, &rc, &ob)) return NULL;
    Cloud *q = (Cloud *)PyCapsule_GetPointer(qc, CLOUD_NAME);
    Cloud *r = q ? (Cloud *)PyCapsule_GetPointer(rc, CLOUD_NAME) : NULL;
    PyObject *ret = NULL;
    if (!q || !r) {
        /* PyCapsule_GetPointer set the error */
    } else if (ob.len != (Py_ssize_t)(q->n * sizeof(double))) {
        PyErr_SetString(PyExc_ValueError, "cloud_nn_sq: out must be (nq,) float64");
    } else {
        int failed = 0;
        double *out = (double *)ob.buf;
        Py_BEGIN_ALLOW_THREADS
        if (q->n <= NN1_BRUTE) nn1_brute(q->pts, q->n, r->pts, r->n, out);
        else failed = query_sorted(&r->t, &q->t.p, q->n, out) != 0;
        Py_END_ALLOW_THREADS
        ret = none_or_nomem(failed);
    }
    PyBuffer_Release(&ob);
    return ret;
}

/* ---- ICP: point-to-point registration of a source onto a target, the kernel behind
 * kittishape.methods.registration.refine_poses (keep = 1). The loop of refine_pose, exactly: per
 * iteration the source is moved by (r, t), each point paired with its nearest target point (by
 * the tie rule), and the rigid step (dr, dt) between the pairs composed onto the pose,
 * r = dr r, t = dr t + dt; it stops once the step moves the points less than tol (rms over the
 * coordinates, as NumPy's mean). The step is _kabsch's: about z by atan2 where upright, else
 * the proper rotation by Horn's quaternion method (the rotation of the SVD with the det
 * correction, without an SVD: the top eigenvector of a 4x4 symmetric matrix, cyclic Jacobi).
 *
 * One grid per target, built once. A search returns each point's ICP_K nearest; while the
 * point has moved less since then than the gap from its nearest candidate to the farthest
 * (with a margin far above rounding), no other target point can be nearer, so the nearest is
 * the nearest of the candidates and the next search waits (most points in most iterations:
 * ICP moves them little). The pairs are the brute-force ones either way. */

/* The unit eigenvector of the largest eigenvalue of the symmetric 4x4 a (overwritten).
 * Cyclic Jacobi: each rotation zeroes one off-diagonal pair; a handful of sweeps reach the
 * rounding floor. Of equal eigenvalues the first wins, so a zero matrix gives (1, 0, 0, 0). */
static void top_eigvec4(double a[4][4], double out[4])
{
    double v[4][4] = {{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}, {0, 0, 0, 1}};
    for (int sweep = 0; sweep < 50; sweep++) {
        double off = 0;
        for (int p = 0; p < 3; p++)
            for (int q = p + 1; q < 4; q++) off += fabs(a[p][q]);
        if (off == 0) break;
        for (int p = 0; p < 3; p++)
            for (int q = p + 1; q < 4; q++) {
                const double apq = a[p][q];
                if (apq == 0) continue;
                const double g = 100 * fabs(apq), h = a[q][q] - a[p][p];
                /* below the diagonal's rounding (after a few sweeps): zero already */
                if (sweep > 3 && fabs(a[p][p]) + g == fabs(a[p][p]) &&
                    fabs(a[q][q]) + g == fabs(a[q][q])) {
                    a[p][q] = a[q][p] = 0;
                    continue;
                }
                double t; /* tan of the angle that zeroes a[p][q], the smaller root */
                if (fabs(h) + g == fabs(h)) {
                    t = apq / h;
                } else {
                    const double th = 0.5 * h / apq;
                    t = 1 / (fabs(th) + sqrt(th * th + 1));
                    if (th < 0) t = -t;
                }
                const double c = 1 / sqrt(t * t + 1), s = t * c;
                for (int k = 0; k < 4; k++) { /* a J, then J^T (a J); v J */
                    const double kp = a[k][p], kq = a[k][q];
                    a[k][p] = c * kp - s * kq;
                    a[k][q] = s * kp + c * kq;
                }
                for (int k = 0; k < 4; k++) {
                    const double pk = a[p][k], qk = a[q][k];
                    a[p][k] = c * pk - s * qk;
                    a[q][k] = s * pk + c * qk;
                }
                a[p][q] = a[q][p] = 0;
                for (int k = 0; k < 4; k++) {
                    const double kp = v[k][p], kq = v[k][q];
                    v[k][p] = c * kp - s * kq;
                    v[k][q] = s * kp + c * kq;
                }
            }
    }
    int best = 0;
    for (int i = 1; i < 4; i++)
        if (a[i][i] > a[best][best]) best = i;
    double nrm = 0;
    for (int k = 0; k < 4; k++) nrm += v[k][best] * v[k][best];
    nrm = sqrt(nrm);
    for (int k = 0; k < 4; k++) out[k] = v[k][best] / nrm;
}

/* The rigid step (dr row-major 3x3, dt) minimising sum |dr a_i + dt - b_i|^2 over the K pairs
 * of (K, 3) a, b; upright: dr about z. _kabsch's arithmetic: centroids, then sums over the
 * centred pairs. */
static void rigid_step(const double *a, const double *b, int64_t K, int upright, double *dr,
                       double *dt)
{
    double ca[3] = {0, 0, 0}, cb[3] = {0, 0, 0};
    for (int64_t i = 0; i < K; i++)
        for (int x = 0; x < 3; x++) {
            ca[x] += a[3 * i + x];
            cb[x] += b[3 * i + x];
        }
    for (int x = 0; x < 3; x++) {
        ca[x] /= (double)K;
        cb[x] /= (double)K;
    }
    if (upright) {
        double sn = 0, cs = 0;
        for (int64_t i = 0; i < K; i++) {
            const double ax = a[3 * i] - ca[0], ay = a[3 * i + 1] - ca[1];
            const double bx = b[3 * i] - cb[0], by = b[3 * i + 1] - cb[1];
            sn += ax * by - ay * bx;
            cs += ax * bx + ay * by;
        }
        const double th = atan2(sn, cs), c = cos(th), s = sin(th);
        const double r[9] = {c, -s, 0, s, c, 0, 0, 0, 1};
        memcpy(dr, r, sizeof r);
    } else {
        double S[3][3] = {{0}}; /* S[x][y] = sum a0_x b0_y, the cross-covariance */
        for (int64_t i = 0; i < K; i++) {
            double a0[3], b0[3];
            for (int x = 0; x < 3; x++) {
                a0[x] = a[3 * i + x] - ca[x];
                b0[x] = b[3 * i + x] - cb[x];
            }
            for (int x = 0; x < 3; x++)
                for (int y = 0; y < 3; y++) S[x][y] += a0[x] * b0[y];
        }
        /* Horn (1987): the unit quaternion of the best proper rotation a -> b maximises
         * q^T N q, N built from S */
        double N[4][4] = {
            {S[0][0] + S[1][1] + S[2][2], S[1][2] - S[2][1], S[2][0] - S[0][2],
             S[0][1] - S[1][0]},
            {S[1][2] - S[2][1], S[0][0] - S[1][1] - S[2][2], S[0][1] + S[1][0],
             S[2][0] + S[0][2]},
            {S[2][0] - S[0][2], S[0][1] + S[1][0], -S[0][0] + S[1][1] - S[2][2],
             S[1][2] + S[2][1]},
            {S[0][1] - S[1][0], S[2][0] + S[0][2], S[1][2] + S[2][1],
             -S[0][0] - S[1][1] + S[2][2]},
        };
        double q[4];
        top_eigvec4(N, q);
        const double w = q[0], x = q[1], y = q[2], z = q[3];
        const double r[9] = {w * w + x * x - y * y - z * z, 2 * (x * y - w * z),
                             2 * (x * z + w * y),
                             2 * (x * y + w * z), w * w - x * x + y * y - z * z,
                             2 * (y * z - w * x),
                             2 * (x * z - w * y), 2 * (y * z + w * x),
                             w * w - x * x - y * y + z * z};
        memcpy(dr, r, sizeof r);
    }
    for (int x = 0; x < 3; x++)
        dt[x] = cb[x] - (dr[3 * x] * ca[0] + dr[3 * x + 1] * ca[1] + dr[3 * x + 2] * ca[2]);
}

typedef struct {
    const double *src, *tgt;
    const int64_t *n_valid, *upright;
    double *rot, *trans;
    int64_t n, m, iterations, c0, c1;
    double tol;
    int failed;
} IcpJob;

/* candidates kept per source point between searches (measured: 4 beats 2, 3, 5, 6 and 8 on
 * car crops, each search dearer as it grows) */
#ifndef ICP_K
#define ICP_K 4
#endif

static void *run_icp(void *arg)
{
    IcpJob *jb = (IcpJob *)arg;
    const int64_t n = jb->n, m = jb->m;
    const int64_t K = m < ICP_K ? m : ICP_K;
    const size_t nb = (size_t)(n > 0 ? n : 1);
    double *y = (double *)malloc(nb * 3 * sizeof(double));   /* the moved source */
    double *z = (double *)malloc(nb * 3 * sizeof(double));   /* its nearest target points */
    double *far = (double *)malloc(nb * 4 * sizeof(double)); /* K-th distance, where from */
    int64_t *cand = (int64_t *)malloc(nb * (size_t)K * sizeof(int64_t));
    double *dist = (double *)malloc((size_t)(4 * m + 72) * sizeof(double)); /* >= n_occ */
    if (!y || !z || !far || !cand || !dist) {
        free(y); free(z); free(far); free(cand); free(dist);
        jb->failed = 1;
        return NULL;
    }
    for (int64_t c = jb->c0; c < jb->c1; c++) {
        const int64_t nv = jb->n_valid[c];
        if (nv < 3 || nv > n || m < 3) continue; /* the caller refuses these */
        Grid g;
        if (grid_build(&g, jb->tgt + c * m * 3, m, 0)) {
            jb->failed = 1;
            break;
        }
        const double *src = jb->src + c * n * 3;
        double *r = jb->rot + 9 * c, *t = jb->trans + 3 * c;
        const int upright = jb->upright[c] != 0;
        double guess = g.h; /* the first search's cube: the previous point's K-th distance */
        for (int64_t it = 0; it < jb->iterations; it++) {
            int lost = 0;
            for (int64_t i = 0; i < nv; i++) {
                const double *p = src + 3 * i;
                double *q = y + 3 * i, v[3];
                for (int x = 0; x < 3; x++)
                    v[x] = (r[3 * x] * p[0] + r[3 * x + 1] * p[1] + r[3 * x + 2] * p[2]) + t[x];
                if (!(fabs(v[0]) + fabs(v[1]) + fabs(v[2]) < INFINITY)) {
                    lost = 1; /* search needs a finite query (NaN would never settle) */
                    break;
                }
                int64_t *ci = cand + (size_t)K * (size_t)i;
                double rad = guess;
                if (it > 0) {
                    double qs = fabs(v[0]);
                    if (fabs(v[1]) > qs) qs = fabs(v[1]);
                    if (fabs(v[2]) > qs) qs = fabs(v[2]);
                    /* far above the rounding of these distances (as search's margin) */
                    const double slack = 1e-7 * g.h + 1e-12 * (g.scale + qs);
                    /* how far the point has come since the search */
                    const double *f = far + 4 * i;
                    const double ex = v[0] - f[1], ey = v[1] - f[2], ez = v[2] - f[3];
                    const double drift = sqrt((ex * ex + ey * ey) + ez * ez) + slack;
                    memcpy(q, v, sizeof v);
                    /* the nearest candidate by the tie rule (key, then index) */
                    double bk = INFINITY;
                    int64_t bi = -1;
                    for (int64_t s = 0; s < K; s++) {
                        const double *o = g.src + 3 * ci[s];
                        const double dx = o[0] - v[0], dy = o[1] - v[1], dz = o[2] - v[2];
                        double d = dx * dx + dy * dy;
                        d = d + dz * dz;
                        if (d < bk || (d == bk && ci[s] < bi)) {
                            bk = d;
                            bi = ci[s];
                        }
                    }
                    /* every other point is at least the K-th distance less the drift away */
                    const double lb = f[0] - drift - slack;
                    if (bi >= 0 && lb > 0 && bk < lb * lb * (1 - 1e-9)) {
                        memcpy(z + 3 * i, g.src + 3 * bi, 3 * sizeof(double));
                        continue;
                    }
                    /* else search, the first cube past where the K-th candidate can be now
                     * (one round of cells settles the query) */
                    rad = f[0] + drift + slack;
                }
                memcpy(q, v, sizeof v);
                double tk[ICP_K];
                int64_t ti[ICP_K];
                if (search(&g, q, K, INFINITY, &rad, dist, NULL, tk, ti) < K) {
                    lost = 1; /* fewer than K finite target points */
                    break;
                }
                memcpy(ci, ti, (size_t)K * sizeof(int64_t));
                far[4 * i] = K == m ? INFINITY : sqrt(tk[K - 1]); /* all candidates: final */
                memcpy(far + 4 * i + 1, v, sizeof v);
                guess = rad;
                memcpy(z + 3 * i, g.src + 3 * ti[0], 3 * sizeof(double));
            }
            if (lost) {
                for (int x = 0; x < 9; x++) r[x] = NAN; /* refused by the caller */
                break;
            }
            double dr[9], dt[3];
            rigid_step(y, z, nv, upright, dr, dt);
            double moved = 0;
            for (int64_t i = 0; i < nv; i++) {
                const double *q = y + 3 * i;
                for (int x = 0; x < 3; x++) {
                    const double d = ((dr[3 * x] * q[0] + dr[3 * x + 1] * q[1] +
                                       dr[3 * x + 2] * q[2]) + dt[x]) - q[x];
                    moved += d * d;
                }
            }
            moved = sqrt(moved / (double)(3 * nv));
            double r1[9], t1[3]; /* r = dr r, t = dr t + dt */
            for (int x = 0; x < 3; x++) {
                for (int w = 0; w < 3; w++)
                    r1[3 * x + w] = dr[3 * x] * r[w] + dr[3 * x + 1] * r[3 + w] +
                                    dr[3 * x + 2] * r[6 + w];
                t1[x] = (dr[3 * x] * t[0] + dr[3 * x + 1] * t[1] + dr[3 * x + 2] * t[2]) + dt[x];
            }
            memcpy(r, r1, sizeof r1);
            memcpy(t, t1, sizeof t1);
            if (moved < jb->tol) break;
        }
        grid_free(&g);
    }
    free(y); free(z); free(far); free(cand); free(dist);
    return NULL;
}

static PyObject *icp(PyObject *self, PyObject *args)
{
    Py_buffer sb, vb, tb, rb, xb, ub;
    Py_ssize_t b, n, m, iterations;
    double tol;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*y*nnnw*w*y*ndi", &sb, &vb, &tb, &b, &n, &m, &rb, &xb,
                          &ub, &iterations, &tol, &threads))
        return NULL;
    PyObject *ret = NULL;
    if (b < 0 || n < 0 || m < 1 || iterations < 0) {
        PyErr_SetString(PyExc_ValueError, "icp: bad sizes (need m >= 1)");
    } else if (sb.len != (Py_ssize_t)(b * n * 3 * sizeof(double)) ||
               vb.len != (Py_ssize_t)(b * sizeof(int64_t)) ||
               tb.len != (Py_ssize_t)(b * m * 3 * sizeof(double)) ||
               rb.len != (Py_ssize_t)(b * 9 * sizeof(double)) ||
               xb.len != (Py_ssize_t)(b * 3 * sizeof(double)) ||
               ub.len != (Py_ssize_t)(b * sizeof(int64_t))) {
        PyErr_SetString(PyExc_ValueError, "icp: buffer sizes do not match (b, n, 3), (b,), "
                                          "(b, m, 3), (b, 3, 3), (b, 3), (b,)");
    } else {
        threads = ks_clamp_threads(threads, b, KS_MAX_THREADS);
        IcpJob jobs[64];
        int failed = 0;
        Py_BEGIN_ALLOW_THREADS
        for (int t = 0; t < threads; t++) {
            IcpJob *jb = &jobs[t];
            jb->src = (const double *)sb.buf;
            jb->n_valid = (const int64_t *)vb.buf;
            jb->tgt = (const double *)tb.buf;
            jb->rot = (double *)rb.buf;
            jb->trans = (double *)xb.buf;
            jb->upright = (const int64_t *)ub.buf;
            jb->n = n; jb->m = m; jb->iterations = iterations; jb->tol = tol;
            jb->c0 = b * t / threads;
            jb->c1 = b * (t + 1) / threads;
            jb->failed = 0;
        }
        ks_run_jobs(run_icp, jobs, sizeof(IcpJob), threads, 1);
        for (int t = 0; t < threads; t++) failed |= jobs[t].failed;
        Py_END_ALLOW_THREADS
        ret = none_or_nomem(failed);
    }
    PyBuffer_Release(&sb);
    PyBuffer_Release(&vb);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&rb);
    PyBuffer_Release(&xb);
    PyBuffer_Release(&ub);
    return ret;
}

/* ---- near_xy: for each of a scan's b boxes, the rows whose xy lie within the box's reach of
 * its centre, by crop_box's test exactly: dx = (double)x - cx, dy likewise, and
 * dx * dx + dy * dy <= reach2 (NumPy's float32 - float64 and its two-term sum; no FMA), rows
 * ascending. The scan is passed over once: boxes are bucketed on a coarse xy grid over their
 * bounding squares, so a row is tested against the boxes of its cell only (a square is widened
 * far beyond the rounding of the test and the cells by one, so the grid only prunes). A box
 * whose square is not finite (reach2 inf, say) is tested against every row.
 *
 * scan (n, stride) float32 C-contiguous, x and y its first two columns; centres (b, 2) and
 * reach2 (b,) float64; counts (b,) int64 written. Returns the rows, int64, box after box. The
 * GIL is released while it runs. */
#define NEAR_CELLS 4096 /* the grid's cells at most */

typedef struct {
    int64_t *v;
    int64_t n, cap;
} Vec;

static int vec_push(Vec *a, int64_t x)
{
    if (a->n == a->cap) {
        int64_t cap = a->cap ? 2 * a->cap : 1024;
        int64_t *v = realloc(a->v, (size_t)cap * sizeof *v);
        if (!v) return -1;
        a->v = v;
        a->cap = cap;
    }
    a->v[a->n++] = x;
    return 0;
}

static inline int near_test(const float *p, const double *c, double r2)
{
    double dx = (double)p[0] - c[0], dy = (double)p[1] - c[1];
    return dx * dx + dy * dy <= r2;
}

/* hits as (box, row) pairs in row order, then counted out box by box (stable: rows stay
 * ascending); returns the rows in *out (malloc'd), or -1 without memory */
static int near_run(const float *scan, int64_t n, int64_t stride, const double *cen,
                    const double *r2, int64_t b, int64_t *counts, int64_t **out, int64_t *total)
{
    int failed = 0;
    double lo[2] = {INFINITY, INFINITY}, hi[2] = {-INFINITY, -INFINITY};
    unsigned char *brute = calloc((size_t)(b > 0 ? b : 1), 1);
    double *sq = malloc((size_t)(b > 0 ? b : 1) * 4 * sizeof *sq); /* x0, x1, y0, y1 */
    Vec hit_box = {0}, hit_row = {0};
    int64_t *start = NULL, *list = NULL;
    if (!brute || !sq) goto fail;
    int64_t n_grid = 0;
    for (int64_t c = 0; c < b; c++) {
        double r = sqrt(r2[c]);
        double slack = 1e-9 * (fabs(cen[2 * c]) + fabs(cen[2 * c + 1]) + r) + 1e-9;
        r += slack;
        sq[4 * c] = cen[2 * c] - r;
        sq[4 * c + 1] = cen[2 * c] + r;
        sq[4 * c + 2] = cen[2 * c + 1] - r;
        sq[4 * c + 3] = cen[2 * c + 1] + r;
        if (r2[c] < 0) continue; /* nothing passes (and NaN fails below too) */
        int finite = 1;
        for (int a = 0; a < 4; a++) finite &= isfinite(sq[4 * c + a]) != 0;
        if (!finite) {
            brute[c] = !isnan(r2[c]) && !isnan(cen[2 * c]) && !isnan(cen[2 * c + 1]);
            continue;
        }
        n_grid++;
        lo[0] = fmin(lo[0], sq[4 * c]);
        hi[0] = fmax(hi[0], sq[4 * c + 1]);
        lo[1] = fmin(lo[1], sq[4 * c + 2]);
        hi[1] = fmax(hi[1], sq[4 * c + 3]);
    }
    int64_t dim[2] = {1, 1};
    double cell = 1.0;
    if (n_grid) {
        double ex = hi[0] - lo[0], ey = hi[1] - lo[1];
        cell = fmax(2.0, sqrt(ex * ey / NEAR_CELLS));
        for (;;) {
            dim[0] = (int64_t)(ex / cell) + 1;
            dim[1] = (int64_t)(ey / cell) + 1;
            if (dim[0] * dim[1] <= NEAR_CELLS) break;
            cell *= 2;
        }
        /* boxes by cell (CSR): each box in the cells its square touches, one more either side */
        start = calloc((size_t)(dim[0] * dim[1] + 1), sizeof *start);
        if (!start) goto fail;
        for (int pass = 0; pass < 2; pass++) {
            for (int64_t c = 0; c < b; c++) {
                if (brute[c] || r2[c] < 0 || !isfinite(sq[4 * c]) || !isfinite(sq[4 * c + 1]) ||
                    !isfinite(sq[4 * c + 2]) || !isfinite(sq[4 * c + 3]))
                    continue;
                int64_t i0 = (int64_t)((sq[4 * c] - lo[0]) / cell) - 1;
                int64_t i1 = (int64_t)((sq[4 * c + 1] - lo[0]) / cell) + 1;
                int64_t j0 = (int64_t)((sq[4 * c + 2] - lo[1]) / cell) - 1;
                int64_t j1 = (int64_t)((sq[4 * c + 3] - lo[1]) / cell) + 1;
                if (i0 < 0) i0 = 0;
                if (j0 < 0) j0 = 0;
                if (i1 > dim[0] - 1) i1 = dim[0] - 1;
                if (j1 > dim[1] - 1) j1 = dim[1] - 1;
                for (int64_t i = i0; i <= i1; i++)
                    for (int64_t j = j0; j <= j1; j++) {
                        int64_t k = i * dim[1] + j;
                        if (pass == 0) start[k + 1]++;
                        else list[start[k]++] = c;
                    }
            }
            if (pass == 0) {
                for (int64_t k = 0; k < dim[0] * dim[1]; k++) start[k + 1] += start[k];
                list = malloc((size_t)(start[dim[0] * dim[1]] + 1) * sizeof *list);
                if (!list) goto fail;
            } else { /* the fill moved each start to the next cell's: back by one cell */
                for (int64_t k = dim[0] * dim[1]; k > 0; k--) start[k] = start[k - 1];
                start[0] = 0;
            }
        }
    }
    int any_brute = 0;
    for (int64_t c = 0; c < b; c++) any_brute |= brute[c];
    double inv = 1.0 / cell;
    for (int64_t i = 0; i < n; i++) {
        const float *p = scan + i * stride;
        if (any_brute)
            for (int64_t c = 0; c < b; c++)
                if (brute[c] && near_test(p, cen + 2 * c, r2[c]))
                    if (vec_push(&hit_box, c) || vec_push(&hit_row, i)) goto fail;
        if (!n_grid) continue;
        double x = p[0], y = p[1];
        if (!(x >= lo[0] && x <= hi[0] && y >= lo[1] && y <= hi[1])) continue;
        int64_t gi = (int64_t)((x - lo[0]) * inv), gj = (int64_t)((y - lo[1]) * inv);
        if (gi > dim[0] - 1) gi = dim[0] - 1;
        if (gj > dim[1] - 1) gj = dim[1] - 1;
        int64_t k = gi * dim[1] + gj;
        for (int64_t s = start[k]; s < start[k + 1]; s++) {
            int64_t c = list[s];
            if (near_test(p, cen + 2 * c, r2[c]))
                if (vec_push(&hit_box, c) || vec_push(&hit_row, i)) goto fail;
        }
    }
    /* counting sort by box; a row tested twice (brute and grid) cannot happen: a box is one */
    for (int64_t c = 0; c < b; c++) counts[c] = 0;
    for (int64_t h = 0; h < hit_box.n; h++) counts[hit_box.v[h]]++;
    *total = hit_box.n;
    *out = malloc((size_t)(hit_box.n > 0 ? hit_box.n : 1) * sizeof **out);
    if (!*out) goto fail;
    {
        int64_t *pos = malloc((size_t)(b > 0 ? b : 1) * sizeof *pos);
        if (!pos) {
            free(*out);
            *out = NULL;
            goto fail;
        }
        int64_t acc = 0;
        for (int64_t c = 0; c < b; c++) {
            pos[c] = acc;
            acc += counts[c];
        }
        for (int64_t h = 0; h < hit_box.n; h++) (*out)[pos[hit_box.v[h]]++] = hit_row.v[h];
        free(pos);
    }
    goto done;
fail:
    failed = 1;
done:
    free(brute);
    free(sq);
    free(start);
    free(list);
    free(hit_box.v);
    free(hit_row.v);
    return failed ? -1 : 0;
}

static PyObject *near_xy(PyObject *self, PyObject *args)
{
    Py_buffer sb, cb, rb, kb;
    Py_ssize_t n, stride, b;
    if (!PyArg_ParseTuple(args, "y*nny*y*nw*", &sb, &n, &stride, &cb, &rb, &b, &kb))
        return NULL;
    PyObject *ret = NULL;
    if (n < 0 || b < 0 || stride < 2) {
        PyErr_SetString(PyExc_ValueError, "near_xy: bad sizes (need n, b >= 0, stride >= 2)");
    } else if (sb.len != (Py_ssize_t)(n * stride * sizeof(float)) ||
               cb.len != (Py_ssize_t)(b * 2 * sizeof(double)) ||
               rb.len != (Py_ssize_t)(b * sizeof(double)) ||
               kb.len != (Py_ssize_t)(b * sizeof(int64_t))) {
        PyErr_SetString(PyExc_ValueError, "near_xy: buffer sizes do not match (n, stride) f32, "
                                          "(b, 2), (b,)");
    } else {
        int failed;
        int64_t *rows = NULL, total = 0;
        Py_BEGIN_ALLOW_THREADS
        failed = near_run((const float *)sb.buf, n, stride, (const double *)cb.buf,
                          (const double *)rb.buf, b, (int64_t *)kb.buf, &rows, &total);
        Py_END_ALLOW_THREADS
        if (failed) PyErr_NoMemory();
        else ret = PyBytes_FromStringAndSize((const char *)rows, (Py_ssize_t)(total * 8));
        free(rows);
    }
    PyBuffer_Release(&sb);
    PyBuffer_Release(&cb);
    PyBuffer_Release(&rb);
    PyBuffer_Release(&kb);
    return ret;
}

static PyMethodDef methods[] = {
    {"knn", knn, METH_VARARGS,
     "knn(q (b, n, 3) f64, r (b, m, 3) f64, b, n, m, k, bound2, ball, threads, "
     "out_idx (b, n, k) i64, out_key (b, n, k) f64): exact k nearest by the tie rule"},
    {"nn_sq", nn_sq, METH_VARARGS,
     "nn_sq(q (n, 3) f64, r (m, 3) f64, n, m, out (n,) f64): each query's smallest key (the "
     "squared distance to its nearest point of r), exact"},
    {"chamfer", chamfer, METH_VARARGS,
     "chamfer(a (n, 3) f64, b (m, 3) f64, n, m, threads, out_ab (n,) f64, out_ba (m,) f64): "
     "nn_sq both ways (threads > 1: side by side)"},
    {"icp", icp, METH_VARARGS,
     "icp(src (b, n, 3) f64, n_valid (b,) i64, tgt (b, m, 3) f64, b, n, m, rot (b, 3, 3) f64 "
     "in/out, trans (b, 3) f64 in/out, upright (b,) i64, iterations, tol, threads): "
     "point-to-point ICP, refine_pose's loop (keep = 1)"},
    {"cloud", cloud, METH_VARARGS,
     "cloud(p (n, 3) f64, n) -> capsule: the cloud's search tree, for cloud_nn_sq"},
    {"cloud_nn_sq", cloud_nn_sq, METH_VARARGS,
     "cloud_nn_sq(q cloud, r cloud, out (nq,) f64): nn_sq of q's points over r's, exact"},
    {"near_xy", near_xy, METH_VARARGS,
     "near_xy(scan (n, stride) f32, n, stride, centres (b, 2) f64, reach2 (b,) f64, b, "
     "counts (b,) i64 out) -> bytes: int64 rows within each box's reach in xy, box by box"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_nn", NULL, -1, methods};

PyMODINIT_FUNC PyInit__nn(void) { return PyModule_Create(&module); }
