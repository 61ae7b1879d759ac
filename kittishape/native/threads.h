/* The one thread fan-out of kittishape's kernels (nn.c, fps.c, fused.c): work cut into jobs of
 * one struct each, the jobs run side by side on POSIX threads. Each job's result depends on its
 * own input alone, so the thread count never changes an output. Called with the GIL released. */
#ifndef KITTISHAPE_THREADS_H
#define KITTISHAPE_THREADS_H

#include <pthread.h>
#include <stddef.h>
#include <stdint.h>

#define KS_MAX_THREADS 64

/* A fan-out's thread count: at least 1, at most one per item (of n) and `most`
 * (<= KS_MAX_THREADS). */
static inline int ks_clamp_threads(int threads, int64_t n, int most)
{
    if (threads < 1) threads = 1;
    if (threads > n) threads = (int)(n > 0 ? n : 1);
    if (most > KS_MAX_THREADS) most = KS_MAX_THREADS;
    return threads > most ? most : threads;
}

/* Run fn over jobs[0 .. n) (each `size` bytes, n <= KS_MAX_THREADS) and return once all are
 * done: with `parallel`, jobs 1.. on threads of their own (inline where a thread cannot start)
 * and job 0 on the caller's; else all on the caller's, in order. */
static inline void ks_run_jobs(void *(*fn)(void *), void *jobs, size_t size, int n,
                               int parallel)
{
    pthread_t tid[KS_MAX_THREADS];
    int started[KS_MAX_THREADS] = {0};
    char *base = (char *)jobs;
    if (n > KS_MAX_THREADS) n = KS_MAX_THREADS;
    if (!parallel) {
        for (int t = 0; t < n; t++) fn(base + (size_t)t * size);
        return;
    }
    for (int t = 1; t < n; t++)
        started[t] = pthread_create(&tid[t], NULL, fn, base + (size_t)t * size) == 0;
    for (int t = 1; t < n; t++)
        if (!started[t]) fn(base + (size_t)t * size); /* no thread: do its share here */
    fn(base);
    for (int t = 1; t < n; t++)
        if (started[t]) pthread_join(tid[t], NULL);
}

#endif
