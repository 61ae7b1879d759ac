/* Fused inference kernels behind kittishape.ops.fused (built by setup.py; optional: without
 * them the network runs its plain torch layers).
 *
 * The network's per-point MLPs are Linear -> LayerNorm -> ReLU, and many end in a max-pool. The
 * matrix products stay with torch (BLAS); these kernels do everything after them in one pass
 * over each row, in place or straight into the pooled output:
 *
 *   ln_relu(y, r, c, bias, nb, gamma, beta, eps, group, out, threads)
 *       v = y[row] + bias[row / (r / nb)]   (nb bias rows: 1 for a Linear's bias, B for a
 *                                            per-cloud term such as the global feature)
 *       z = relu((v - mean(v)) / sqrt(var(v) + eps) * gamma + beta)
 *       group == 0: y[row] = z;  group > 0: out[row / group] = max over the group's rows of z
 *   ball_linear_ln_relu(points, centres, idx, b, n, m, k, radius, w, bias, c, gamma, beta,
 *                       eps, out, threads)
 *       the refiner's local feature, first layer: for centre i of cloud b and slot s,
 *       v = W ((points[b, idx[b, i, s]] - centres[b, i]) / radius) + bias (a Linear(3, c) of
 *       the grouped relative coordinates, never materialised), z as above, out[row] = z.
 *
 * float32 throughout; mean and variance by two passes over the row (the row is in L1), the sums
 * vectorised with `omp simd` reductions, so a row's result depends on that row alone (never on
 * the batch or on the thread that ran it). The GIL is released; threads > 1 splits the rows.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "threads.h"

#define MAX_C 4096

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define CLONES
#endif

typedef struct {
    float *y;
    const float *bias, *gamma, *beta, *p, *q, *w;
    const int64_t *idx;
    float *out;
    int64_t r, c, nb, group, k, m, n, r0, r1;
    float eps, radius;
    int pair;
} Job;

#define INLINE static inline __attribute__((always_inline))

/* z = relu(LN(v)) of one row v (c values), written to z (may alias v) */
INLINE void ln_relu_row(const float *v, float *z, int64_t c, const float *gamma,
                        const float *beta, float eps)
{
    float s = 0;
#pragma omp simd reduction(+ : s)
    for (int64_t j = 0; j < c; j++) s += v[j];
    const float mean = s / (float)c;
    float s2 = 0;
#pragma omp simd reduction(+ : s2)
    for (int64_t j = 0; j < c; j++) {
        const float d = v[j] - mean;
        s2 += d * d;
    }
    const float rstd = 1.0f / sqrtf(s2 / (float)c + eps);
#pragma omp simd
    for (int64_t j = 0; j < c; j++) {
        const float t = (v[j] - mean) * rstd * gamma[j] + beta[j];
        z[j] = t > 0 ? t : 0;
    }
}

/* Four rows at once (v holds them back to back): the same arithmetic as ln_relu_row for each,
 * interleaved so that the four dependency chains (sum, mean, variance, 1/sqrt) overlap. */
INLINE void ln_relu_4(const float *v, float *const z[4], int64_t c, const float *gamma,
                      const float *beta, float eps)
{
    const float *v0 = v, *v1 = v + c, *v2 = v + 2 * c, *v3 = v + 3 * c;
    float s0 = 0, s1 = 0, s2 = 0, s3 = 0;
#pragma omp simd reduction(+ : s0, s1, s2, s3)
    for (int64_t j = 0; j < c; j++) {
        s0 += v0[j];
        s1 += v1[j];
        s2 += v2[j];
        s3 += v3[j];
    }
    const float m0 = s0 / (float)c, m1 = s1 / (float)c, m2 = s2 / (float)c, m3 = s3 / (float)c;
    float q0 = 0, q1 = 0, q2 = 0, q3 = 0;
#pragma omp simd reduction(+ : q0, q1, q2, q3)
    for (int64_t j = 0; j < c; j++) {
        const float d0 = v0[j] - m0, d1 = v1[j] - m1, d2 = v2[j] - m2, d3 = v3[j] - m3;
        q0 += d0 * d0;
        q1 += d1 * d1;
        q2 += d2 * d2;
        q3 += d3 * d3;
    }
    const float mean[4] = {m0, m1, m2, m3};
    const float rstd[4] = {1.0f / sqrtf(q0 / (float)c + eps), 1.0f / sqrtf(q1 / (float)c + eps),
                           1.0f / sqrtf(q2 / (float)c + eps), 1.0f / sqrtf(q3 / (float)c + eps)};
    for (int t = 0; t < 4; t++) {
        const float *vt = v + t * c;
        float *zt = z[t];
        const float mt = mean[t], rt = rstd[t];
#pragma omp simd
        for (int64_t j = 0; j < c; j++) {
            const float u = (vt[j] - mt) * rt * gamma[j] + beta[j];
            zt[j] = u > 0 ? u : 0;
        }
    }
}

/* Where a row's inputs and outputs are; advanced row by row without integer divisions */
typedef struct {
    int64_t row, bias_left, bias_row, group_pos, group_row, slot, centre, centre_pos, cloud;
} Cursor;

INLINE void cursor_init(Cursor *u, const Job *jb, int64_t per_bias)
{
    u->row = jb->r0;
    u->bias_row = jb->r0 / per_bias;
    u->bias_left = per_bias - jb->r0 % per_bias;
    u->group_row = jb->group ? jb->r0 / jb->group : 0;
    u->group_pos = jb->group ? jb->r0 % jb->group : 0;
    u->centre = jb->k ? jb->r0 / jb->k : 0;
    u->slot = jb->k ? jb->r0 % jb->k : 0;
    u->cloud = jb->m ? u->centre / jb->m : 0;
    u->centre_pos = jb->m ? u->centre % jb->m : 0;
}

INLINE void cursor_next(Cursor *u, const Job *jb, int64_t per_bias)
{
    u->row++;
    if (--u->bias_left == 0) {
        u->bias_row++;
        u->bias_left = per_bias;
    }
    if (jb->group && ++u->group_pos == jb->group) {
        u->group_row++;
        u->group_pos = 0;
    }
    if (jb->pair && ++u->slot == jb->k) {
        u->centre++;
        u->slot = 0;
        if (++u->centre_pos == jb->m) {
            u->cloud++;
            u->centre_pos = 0;
        }
    }
}

/* v = the row's input (before the LayerNorm) */
INLINE void load_row(const Job *jb, const Cursor *u, int64_t c, const float *cloud_pts,
                     float *v)
{
    if (jb->pair) {
        /* idx[row] indexes the points of the centre's cloud; v = W rel + b for
         * rel = (p - q) / radius, W (c, 3) row-major (a Linear(3, c)) */
        const float *w = jb->w, *b = jb->bias;
        const float *p = cloud_pts + jb->idx[u->row] * 3;
        const float *q = jb->q + u->centre * 3;
        const float r0 = (p[0] - q[0]) / jb->radius, r1 = (p[1] - q[1]) / jb->radius,
                    r2 = (p[2] - q[2]) / jb->radius;
#pragma omp simd
        for (int64_t j = 0; j < c; j++)
            v[j] = ((w[3 * j] * r0 + w[3 * j + 1] * r1) + w[3 * j + 2] * r2) + b[j];
        return;
    }
    const float *y = jb->y + u->row * c, *b = jb->bias + u->bias_row * c;
#pragma omp simd
    for (int64_t j = 0; j < c; j++) v[j] = y[j] + b[j];
}

/* One thread's rows, for a row width c that the callers below make a compile-time constant
 * for the network's widths (the loops then unroll without remainders). */
INLINE void rows_c(const Job *jb, const int64_t c)
{
    float v[4 * MAX_C], z[4 * MAX_C];
    const int64_t per_bias = jb->pair ? jb->r : jb->r / jb->nb;
    Cursor u;
    cursor_init(&u, jb, per_bias);
    while (u.row < jb->r1) {
        const int nr = jb->r1 - u.row >= 4 ? 4 : 1;
        float *dst[4];
        int64_t grow[4], gpos[4];
        for (int t = 0; t < nr; t++) {
            const float *pts = jb->pair ? jb->p + u.cloud * jb->n * 3 : NULL;
            load_row(jb, &u, c, pts, v + t * c);
            float *target = (jb->pair ? jb->out : jb->y) + u.row * c;
            dst[t] = jb->group ? z + t * c : target;
            grow[t] = u.group_row;
            gpos[t] = u.group_pos;
            cursor_next(&u, jb, per_bias);
        }
        if (nr == 4)
            ln_relu_4(v, dst, c, jb->gamma, jb->beta, jb->eps);
        else
            ln_relu_row(v, dst[0], c, jb->gamma, jb->beta, jb->eps);
        if (jb->group) { /* max into the group's output row; the first row of a group sets it */
            for (int t = 0; t < nr; t++) {
                float *acc = jb->out + grow[t] * c;
                const float *zt = z + t * c;
                if (gpos[t] == 0) {
                    memcpy(acc, zt, (size_t)c * sizeof(float));
                } else {
#pragma omp simd
                    for (int64_t j = 0; j < c; j++) acc[j] = zt[j] > acc[j] ? zt[j] : acc[j];
                }
            }
        }
    }
}

/* Compiled once per instruction set (everything inlines into it), so the dispatch happens
 * once per call, not per row. */
CLONES static void rows(const Job *jb)
{
    switch (jb->c) {
    case 16: rows_c(jb, 16); break;
    case 32: rows_c(jb, 32); break;
    case 48: rows_c(jb, 48); break;
    case 64: rows_c(jb, 64); break;
    case 128: rows_c(jb, 128); break;
    case 256: rows_c(jb, 256); break;
    case 512: rows_c(jb, 512); break;
    default: rows_c(jb, jb->c);
    }
}

static void *run_job(void *arg)
{
    rows((const Job *)arg);
    return NULL;
}

/* Split rows [0, r) in `threads` chunks (multiples of `align`) and run them. */
static void run_split(Job *base, int64_t align, int threads)
{
    const int64_t units = base->r / align;
    threads = ks_clamp_threads(threads, units, 16);
    Job jobs[16];
    for (int t = 0; t < threads; t++) {
        jobs[t] = *base;
        jobs[t].r0 = units * t / threads * align;
        jobs[t].r1 = units * (t + 1) / threads * align;
    }
    ks_run_jobs(run_job, jobs, sizeof(Job), threads, 1);
}

static int check(int ok, const char *msg)
{
    if (!ok) PyErr_SetString(PyExc_ValueError, msg);
    return ok;
}

static PyObject *ln_relu(PyObject *self, PyObject *args)
{
    Py_buffer yb, bb, gb, eb, ob;
    Py_ssize_t r, c, nb, group;
    float eps;
    int threads;
    if (!PyArg_ParseTuple(args, "w*nny*ny*y*fnw*i", &yb, &r, &c, &bb, &nb, &gb, &eb, &eps,
                          &group, &ob, &threads))
        return NULL;
    PyObject *ret = NULL;
    const Py_ssize_t f = sizeof(float);
    if (check(r >= 0 && c >= 1 && c <= MAX_C && nb >= 1 && r % nb == 0 && group >= 0 &&
                  (group == 0 || r % group == 0),
              "ln_relu: bad sizes") &&
        check(yb.len == r * c * f && bb.len == nb * c * f && gb.len == c * f &&
                  eb.len == c * f && ob.len == (group ? r / group : 0) * c * f,
              "ln_relu: buffer sizes do not match")) {
        Job jb = {0};
        jb.y = (float *)yb.buf;
        jb.bias = (const float *)bb.buf;
        jb.gamma = (const float *)gb.buf;
        jb.beta = (const float *)eb.buf;
        jb.out = (float *)ob.buf;
        jb.r = r; jb.c = c; jb.nb = nb; jb.group = group; jb.eps = eps;
        jb.r0 = 0; jb.r1 = r;
        if (r > 0) {
            Py_BEGIN_ALLOW_THREADS
            run_split(&jb, group ? group : 1, threads);
            Py_END_ALLOW_THREADS
        }
        Py_INCREF(Py_None);
        ret = Py_None;
    }
    PyBuffer_Release(&yb);
    PyBuffer_Release(&bb);
    PyBuffer_Release(&gb);
    PyBuffer_Release(&eb);
    PyBuffer_Release(&ob);
    return ret;
}

static PyObject *ball_linear_ln_relu(PyObject *self, PyObject *args)
{
    Py_buffer pb, qb, ib, wb, bb, gb, eb, ob;
    Py_ssize_t b, n, m, k, c;
    float radius, eps;
    int threads;
    if (!PyArg_ParseTuple(args, "y*y*y*nnnnfy*y*ny*y*fw*i", &pb, &qb, &ib, &b, &n, &m, &k,
                          &radius, &wb, &bb, &c, &gb, &eb, &eps, &ob, &threads))
        return NULL;
    PyObject *ret = NULL;
    const Py_ssize_t f = sizeof(float);
    const Py_ssize_t r = b * m * k;
    if (check(b >= 0 && n >= 1 && m >= 0 && k >= 1 && c >= 1 && c <= MAX_C && radius > 0,
              "ball_linear_ln_relu: bad sizes") &&
        check(pb.len == b * n * 3 * f && qb.len == b * m * 3 * f &&
                  ib.len == r * (Py_ssize_t)sizeof(int64_t) && wb.len == c * 3 * f &&
                  bb.len == c * f && gb.len == c * f && eb.len == c * f && ob.len == r * c * f,
              "ball_linear_ln_relu: buffer sizes do not match")) {
        const int64_t *idx = (const int64_t *)ib.buf;
        int ok = 1;
        for (Py_ssize_t i = 0; i < r; i++) ok &= idx[i] >= 0 && idx[i] < n;
        if (check(ok, "ball_linear_ln_relu: index out of range")) {
            Job jb = {0};
            jb.p = (const float *)pb.buf;
            jb.q = (const float *)qb.buf;
            jb.idx = idx;
            jb.w = (const float *)wb.buf;
            jb.bias = (const float *)bb.buf;
            jb.gamma = (const float *)gb.buf;
            jb.beta = (const float *)eb.buf;
            jb.out = (float *)ob.buf;
            jb.r = r; jb.c = c; jb.k = k; jb.m = m; jb.n = n; jb.eps = eps;
            jb.radius = radius; jb.pair = 1; jb.nb = 1;
            jb.r0 = 0; jb.r1 = r;
            if (r > 0) {
                Py_BEGIN_ALLOW_THREADS
                run_split(&jb, 1, threads);
                Py_END_ALLOW_THREADS
            }
            Py_INCREF(Py_None);
            ret = Py_None;
        }
    }
    PyBuffer_Release(&pb);
    PyBuffer_Release(&qb);
    PyBuffer_Release(&ib);
    PyBuffer_Release(&wb);
    PyBuffer_Release(&bb);
    PyBuffer_Release(&gb);
    PyBuffer_Release(&eb);
    PyBuffer_Release(&ob);
    return ret;
}

static PyMethodDef methods[] = {
    {"ln_relu", ln_relu, METH_VARARGS,
     "ln_relu(y (r, c) f32, r, c, bias (nb, c), nb, gamma (c,), beta (c,), eps, group, "
     "out (r / group, c) or empty, threads): relu(LayerNorm(y + bias)), in place or max-pooled"},
    {"ball_linear_ln_relu", ball_linear_ln_relu, METH_VARARGS,
     "ball_linear_ln_relu(points (b, n, 3) f32, centres (b, m, 3), idx (b, m, k) i64, b, n, m, "
     "k, radius, w (c, 3), bias (c,), c, gamma, beta, eps, out (b*m*k, c), threads): "
     "relu(LayerNorm(W (points[idx] - centre) / radius + bias))"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fused", NULL, -1, methods};

PyMODINIT_FUNC PyInit__fused(void) { return PyModule_Create(&module); }
