/* Furthest point sampling, the kernel behind kittishape.ops.fps (built by setup.py).
 *
 * Bit-for-bit the NumPy reference _fps_numpy: float32 arithmetic in the same order
 * (d = (dx*dx + dy*dy) + dz*dz, dist = min(dist, d)) and argmax taking the first maximum.
 * SSE2 only (the x86-64 baseline, so no FMA can fuse and change the rounding); built with
 * -ffp-contract=off for the scalar tail and for other architectures.
 *
 * fps(points, b, n, k, start, out): points is a C-contiguous float32 buffer (b, 3, n) (x, y and
 * z rows per cloud), out a writable int64 buffer (b, k). The GIL is released while it runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#if defined(__SSE2__)
#include <emmintrin.h>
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
            /* across lanes: the largest value, and of equal values the smallest index */
            for (int l = 0; l < 4; l++) {
                if (lv[l] > best || (lv[l] == best && li[l] < best_i)) {
                    best = lv[l];
                    best_i = li[l];
                }
            }
        }
#endif
        for (; i < n; i++) { /* the tail has larger indices: strictly greater keeps the first */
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
        cur = best_i;
    }
}

static PyObject *fps(PyObject *self, PyObject *args)
{
    Py_buffer pts, out;
    Py_ssize_t b, n, k, start;
    if (!PyArg_ParseTuple(args, "y*nnnnw*", &pts, &b, &n, &k, &start, &out)) return NULL;
    PyObject *ret = NULL;
    if (b < 0 || n < 1 || n > INT32_MAX || k < 0 || start < 0 || start >= n) {
        PyErr_SetString(PyExc_ValueError, "fps: bad sizes or start index");
    } else if (pts.len != (Py_ssize_t)(b * 3 * n * sizeof(float)) ||
               out.len != (Py_ssize_t)(b * k * sizeof(int64_t))) {
        PyErr_SetString(PyExc_ValueError, "fps: buffer sizes do not match (b, 3, n), (b, k)");
    } else {
        float *dist = (float *)malloc((size_t)n * sizeof(float));
        if (dist == NULL) {
            PyErr_NoMemory();
        } else {
            const float *p = (const float *)pts.buf;
            int64_t *o = (int64_t *)out.buf;
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t c = 0; c < b; c++) {
                const float *pc = p + c * 3 * n;
                fps_cloud(pc, pc + n, pc + 2 * n, n, k, start, dist, o + c * k);
            }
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
     "fps(points (b, 3, n) float32, b, n, k, start, out (b, k) int64): furthest point sampling"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fps_native", NULL, -1, methods};

PyMODINIT_FUNC PyInit__fps_native(void) { return PyModule_Create(&module); }
