/* Furthest point sampling, the kernel behind kittishape.ops.fps (built by setup.py).
 *
 * Bit-for-bit the NumPy reference _fps_numpy: float32 arithmetic in the same order
 * (d = (dx*dx + dy*dy) + dz*dz, dist = min(dist, d)) and argmax taking the first maximum.
 * SSE2 only (the x86-64 baseline, so no FMA can fuse and change the rounding); built with
 * -ffp-contract=off for the scalar tail and for other architectures.
 *
 * fps(points, b, n, k, start, out[, threads]): points is a C-contiguous float32 buffer (b, 3, n)
 * (x, y and z rows per cloud), out a writable int64 buffer (b, k); threads > 1 splits the clouds
 * of the batch over that many threads (each cloud's result is the same either way). The GIL is
 * released while it runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#include "threads.h"

#if defined(__SSE2__)
#include <emmintrin.h>
#endif
#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#define HAVE_AVX2_PATH 1
#endif

/* Across SIMD lanes: the largest value, and of equal values the smallest index. */
static inline void reduce_lanes(const float *lv, const int32_t *li, int lanes, float *best,
                                Py_ssize_t *best_i)
{
    for (int l = 0; l < lanes; l++) {
        if (lv[l] > *best || (lv[l] == *best && li[l] < *best_i)) {
            *best = lv[l];
            *best_i = li[l];
        }
    }
}

/* The scalar loop from point i on (the tail after the SIMD lanes, or all points): the tail has
 * larger indices, so strictly greater keeps the first maximum. Returns the next index. */
static inline Py_ssize_t fps_tail(const float *x, const float *y, const float *z, Py_ssize_t n,
                                  Py_ssize_t i, float cx, float cy, float cz, float *dist,
                                  float best, Py_ssize_t best_i)
{
    for (; i < n; i++) {
        const float dx = x[i] - cx, dy = y[i] - cy, dz = z[i] - cz;
        float d = dx * dx + dy * dy;
        d = d + dz * dz;
        const float m = dist[i] < d ? dist[i] : d;
        dist[i] = m;
        if (m > best) {
            best = m;
            best_i = i;
        }
    }
    return best_i;
}

#ifdef HAVE_AVX2_PATH
/* The same loop on 8 lanes (AVX2, chosen at run time): the same float32 operations in the same
 * order per point (no FMA: the avx2 target does not include it), the same first-maximum rule
 * per lane and across lanes, so the same indices as the SSE2 and NumPy loops. */
__attribute__((target("avx2"))) static void fps_cloud_avx2(
    const float *x, const float *y, const float *z, Py_ssize_t n, Py_ssize_t k, Py_ssize_t start,
    float *dist, int64_t *out)
{
    for (Py_ssize_t i = 0; i < n; i++) dist[i] = INFINITY;
    Py_ssize_t cur = start;
    for (Py_ssize_t s = 0; s < k; s++) {
        out[s] = (int64_t)cur;
        const float cx = x[cur], cy = y[cur], cz = z[cur];
        float best = -1.0f;
        Py_ssize_t best_i = 0;
        Py_ssize_t i = 0;
        if (n >= 8) {
            const __m256 vx = _mm256_set1_ps(cx), vy = _mm256_set1_ps(cy), vz = _mm256_set1_ps(cz);
            __m256 bv = _mm256_set1_ps(-1.0f);
            __m256i bi = _mm256_setzero_si256();
            __m256i iv = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            const __m256i eight = _mm256_set1_epi32(8);
            for (; i + 8 <= n; i += 8) {
                __m256 dx = _mm256_sub_ps(_mm256_loadu_ps(x + i), vx);
                __m256 dy = _mm256_sub_ps(_mm256_loadu_ps(y + i), vy);
                __m256 dz = _mm256_sub_ps(_mm256_loadu_ps(z + i), vz);
                __m256 d = _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy));
                d = _mm256_add_ps(d, _mm256_mul_ps(dz, dz));
                /* min(dist, d) as NumPy's np.minimum on non-NaN values */
                __m256 m = _mm256_min_ps(_mm256_loadu_ps(dist + i), d);
                _mm256_storeu_ps(dist + i, m);
                __m256 gt = _mm256_cmp_ps(m, bv, _CMP_GT_OQ);
                bv = _mm256_blendv_ps(bv, m, gt);
                bi = _mm256_blendv_epi8(bi, iv, _mm256_castps_si256(gt));
                iv = _mm256_add_epi32(iv, eight);
            }
            float lv[8];
            int32_t li[8];
            _mm256_storeu_ps(lv, bv);
            _mm256_storeu_si256((__m256i *)li, bi);
            reduce_lanes(lv, li, 8, &best, &best_i);
        }
        cur = fps_tail(x, y, z, n, i, cx, cy, cz, dist, best, best_i);
    }
}
#endif

static void fps_cloud(const float *x, const float *y, const float *z, Py_ssize_t n,
                      Py_ssize_t k, Py_ssize_t start, float *dist, int64_t *out)
{
    for (Py_ssize_t i = 0; i < n; i++) dist[i] = INFINITY;
    Py_ssize_t cur = start;
    for (Py_ssize_t s = 0; s < k; s++) {
        out[s] = (int64_t)cur;
        const float cx = x[cur], cy = y[cur], cz = z[cur];
        float best = -1.0f; /* every distance is >= 0: index 0 always enters */
        Py_ssize_t best_i = 0;
        Py_ssize_t i = 0;
#if defined(__SSE2__)
        if (n >= 4) {
            const __m128 vx = _mm_set1_ps(cx), vy = _mm_set1_ps(cy), vz = _mm_set1_ps(cz);
            __m128 bv = _mm_set1_ps(-1.0f);
            __m128i bi = _mm_setzero_si128();
            __m128i iv = _mm_setr_epi32(0, 1, 2, 3);
            const __m128i four = _mm_set1_epi32(4);
            for (; i + 4 <= n; i += 4) {
                __m128 dx = _mm_sub_ps(_mm_loadu_ps(x + i), vx);
                __m128 dy = _mm_sub_ps(_mm_loadu_ps(y + i), vy);
                __m128 dz = _mm_sub_ps(_mm_loadu_ps(z + i), vz);
                __m128 d = _mm_add_ps(_mm_mul_ps(dx, dx), _mm_mul_ps(dy, dy));
                d = _mm_add_ps(d, _mm_mul_ps(dz, dz));
                __m128 m = _mm_min_ps(_mm_loadu_ps(dist + i), d);
                _mm_storeu_ps(dist + i, m);
                /* strictly greater: each lane keeps its first maximum */
                __m128 gt = _mm_cmpgt_ps(m, bv);
                bv = _mm_or_ps(_mm_and_ps(gt, m), _mm_andnot_ps(gt, bv));
                __m128i gti = _mm_castps_si128(gt);
                bi = _mm_or_si128(_mm_and_si128(gti, iv), _mm_andnot_si128(gti, bi));
                iv = _mm_add_epi32(iv, four);
            }
            float lv[4];
            int32_t li[4];
            _mm_storeu_ps(lv, bv);
            _mm_storeu_si128((__m128i *)li, bi);
            reduce_lanes(lv, li, 4, &best, &best_i);
        }
#endif
        cur = fps_tail(x, y, z, n, i, cx, cy, cz, dist, best, best_i);
    }
}

typedef struct {
    const float *p;
    Py_ssize_t n, k, start, c0, c1;
    int64_t *out;
    float *dist;
} Job;

static void *run_job(void *arg)
{
    Job *jb = (Job *)arg;
#ifdef HAVE_AVX2_PATH
    const int avx2 = __builtin_cpu_supports("avx2");
#endif
    for (Py_ssize_t c = jb->c0; c < jb->c1; c++) {
        const float *pc = jb->p + c * 3 * jb->n;
#ifdef HAVE_AVX2_PATH
        if (avx2) {
            fps_cloud_avx2(pc, pc + jb->n, pc + 2 * jb->n, jb->n, jb->k, jb->start, jb->dist,
                           jb->out + c * jb->k);
            continue;
        }
#endif
        fps_cloud(pc, pc + jb->n, pc + 2 * jb->n, jb->n, jb->k, jb->start, jb->dist,
                  jb->out + c * jb->k);
    }
    return NULL;
}

static PyObject *fps(PyObject *self, PyObject *args)
{
    Py_buffer pts, out;
    Py_ssize_t b, n, k, start;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "y*nnnnw*|i", &pts, &b, &n, &k, &start, &out, &threads))
        return NULL;
    PyObject *ret = NULL;
    threads = ks_clamp_threads(threads, b, 16);
    if (b < 0 || n < 1 || n > INT32_MAX || k < 0 || start < 0 || start >= n) {
        PyErr_SetString(PyExc_ValueError, "fps: bad sizes or start index");
    } else if (pts.len != (Py_ssize_t)(b * 3 * n * sizeof(float)) ||
               out.len != (Py_ssize_t)(b * k * sizeof(int64_t))) {
        PyErr_SetString(PyExc_ValueError, "fps: buffer sizes do not match (b, 3, n), (b, k)");
    } else {
        float *dist = (float *)malloc((size_t)n * threads * sizeof(float));
        if (dist == NULL) {
            PyErr_NoMemory();
        } else {
            Job jobs[16];
            for (int t = 0; t < threads; t++) {
                jobs[t].p = (const float *)pts.buf;
                jobs[t].n = n;
                jobs[t].k = k;
                jobs[t].start = start;
                jobs[t].c0 = b * t / threads;
                jobs[t].c1 = b * (t + 1) / threads;
                jobs[t].out = (int64_t *)out.buf;
                jobs[t].dist = dist + (size_t)n * t;
            }
            Py_BEGIN_ALLOW_THREADS
            ks_run_jobs(run_job, jobs, sizeof(Job), threads, 1);
            Py_END_ALLOW_THREADS
            free(dist);
            Py_INCREF(Py_None);
            ret = Py_None;
        }
    }
    PyBuffer_Release(&pts);
    PyBuffer_Release(&out);
    return ret;
}

static PyMethodDef methods[] = {
    {"fps", fps, METH_VARARGS,
     "fps(points (b, 3, n) float32, b, n, k, start, out (b, k) int64[, threads]): furthest "
     "point sampling"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fps", NULL, -1, methods};

PyMODINIT_FUNC PyInit__fps(void) { return PyModule_Create(&module); }
