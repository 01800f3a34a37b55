/* Host cost of one cam2world / world2cam call (run by bench/bench_firmware.py).
 *   bench_camera [N_CALLS_PER_REP] [N_REPS]
 * Prints, per function: median ns per call and median TSC ticks per call over the repetitions.
 * The model is the paper's Table 2 truth (N = 4); the rays cover field angles 0..95 deg. */
#define _POSIX_C_SOURCE 199309L
#include "irhs_fw.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#ifdef IRHS_REAL_FLOAT
#define BUILD "float"
#else
#define BUILD "double"
#endif

#define NPTS 1024

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

static unsigned long long ticks(void)
{
#if defined(__x86_64__) || defined(__i386__)
    return __builtin_ia32_rdtsc();
#else
    return 0;
#endif
}

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv)
{
    static irhs_real uv[NPTS][2], xyz[NPTS][3];
    static double ns_c2w[101], ns_w2c[101], tk_c2w[101], tk_w2c[101];
    irhs_block_t b;
    irhs_model_t m;
    long calls = argc > 1 ? atol(argv[1]) : 200000, reps = argc > 2 ? atol(argv[2]) : 15, r, i;
    volatile irhs_real sink = 0;
    unsigned s = 12345;
    if (reps > 101)
        reps = 101;
    memset(&b, 0, sizeof b);
    memcpy(b.serial, "IRHS-0001", 9);
    b.model_type = 1;
    b.order = 4;
    b.width_px = 384;
    b.height_px = 288;
    b.u0_px = 195.0;
    b.v0_px = 150.0;
    b.k = 1.005;
    b.s = 0.005;
    b.a[0] = 136.9;
    b.a[1] = -0.0027;
    b.a[2] = 2.43e-6;
    b.a[3] = -1.98e-8;
    irhs_model_init(&m, &b);
    for (i = 0; i < NPTS; i++) {
        double th, ph;
        s = s * 1103515245u + 12345u;
        uv[i][0] = (irhs_real)(383.0 * (s >> 8) / 16777216.0);
        s = s * 1103515245u + 12345u;
        uv[i][1] = (irhs_real)(287.0 * (s >> 8) / 16777216.0);
        s = s * 1103515245u + 12345u;
        th = 95.0 * (s >> 8) / 16777216.0 * 3.14159265358979 / 180.0;
        s = s * 1103515245u + 12345u;
        ph = 6.28318530717959 * (s >> 8) / 16777216.0;
        xyz[i][0] = (irhs_real)(sin(th) * cos(ph));
        xyz[i][1] = (irhs_real)(sin(th) * sin(ph));
        xyz[i][2] = (irhs_real)cos(th);
    }
    for (r = 0; r < reps; r++) {
        double t0;
        unsigned long long k0;
        irhs_real out[3];
        t0 = now_ns();
        k0 = ticks();
        for (i = 0; i < calls; i++) {
            irhs_cam2world(&m, uv[i & (NPTS - 1)][0], uv[i & (NPTS - 1)][1], out);
            sink += out[2];
        }
        tk_c2w[r] = (double)(ticks() - k0) / (double)calls;
        ns_c2w[r] = (now_ns() - t0) / (double)calls;
        t0 = now_ns();
        k0 = ticks();
        for (i = 0; i < calls; i++) {
            irhs_world2cam(&m, xyz[i & (NPTS - 1)], out);
            sink += out[0];
        }
        tk_w2c[r] = (double)(ticks() - k0) / (double)calls;
        ns_w2c[r] = (now_ns() - t0) / (double)calls;
    }
    qsort(ns_c2w, (size_t)reps, sizeof(double), cmp);
    qsort(ns_w2c, (size_t)reps, sizeof(double), cmp);
    qsort(tk_c2w, (size_t)reps, sizeof(double), cmp);
    qsort(tk_w2c, (size_t)reps, sizeof(double), cmp);
    printf("%s cam2world ns_per_call %.2f tsc_per_call %.1f\n", BUILD, ns_c2w[reps / 2], tk_c2w[reps / 2]);
    printf("%s world2cam ns_per_call %.2f tsc_per_call %.1f\n", BUILD, ns_w2c[reps / 2], tk_w2c[reps / 2]);
    return sink == 12345.0f ? 1 : 0;
}
