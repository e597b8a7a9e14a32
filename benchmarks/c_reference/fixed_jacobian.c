/* C reference of the fixed-Jacobian estimator (docs/theory.md#estimator), for benchmarking hapjax.
 *
 *   x_{k+1} = x_k + alpha * Jinv * (l_m - l(x_k)),   k = 0 .. ITERS-1,
 *   l(x) = (|p - q|, |p - c_2|, |p - c_3|, |q - c_4|, |q - c_5|, |q - c_6|),   x = (p, q).
 *
 * Build (REAL float or double, ITERS a compile-time constant):
 *   cc -O3 -march=native -fno-math-errno -fopenmp -DREAL=float -DITERS=8 fixed_jacobian.c -o fj
 * Run:
 *   fj INPUT OUTPUT REPEATS
 * INPUT (native-endian REAL values): n as one int64, then base points c_2..c_6 (5x3),
 * Jinv (6x6, row-major), alpha, lengths (n x 6, AoS, mm), initial estimates (n x 6, mm).
 * OUTPUT: x_N (n x 6) then the final residual max_i |l_m - l(x_N)|_i (n).
 * Prints one JSON line: {"n": ..., "iters": ..., "threads": ..., "seconds": [per repeat]}.
 * The batch runs in blocks, an OpenMP "parallel for" over all cores and "simd" across the
 * samples of a block; each sample's iterations run in registers. */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#ifndef REAL
#define REAL float
#endif
#ifndef ITERS
#define ITERS 8
#endif
#include "harness.h"
#define SQRT(a) _Generic((a), float: sqrtf, default: sqrt)(a)
#define FABS(a) _Generic((a), float: fabsf, default: fabs)(a)
#define FMAX(a, b) ((a) > (b) ? (a) : (b))

/* The residuals r0..r5 = l_m - l(x) of one sample, from its pose v0..v5 (p, q). */
#define RESIDUAL()                                                                       \
    do {                                                                                 \
        r0 = L0 - SQRT(SQ(v0 - v3) + SQ(v1 - v4) + SQ(v2 - v5));                         \
        r1 = L1 - SQRT(SQ(v0 - c[0]) + SQ(v1 - c[1]) + SQ(v2 - c[2]));                   \
        r2 = L2 - SQRT(SQ(v0 - c[3]) + SQ(v1 - c[4]) + SQ(v2 - c[5]));                   \
        r3 = L3 - SQRT(SQ(v3 - c[6]) + SQ(v4 - c[7]) + SQ(v5 - c[8]));                   \
        r4 = L4 - SQRT(SQ(v3 - c[9]) + SQ(v4 - c[10]) + SQ(v5 - c[11]));                 \
        r5 = L5 - SQRT(SQ(v3 - c[12]) + SQ(v4 - c[13]) + SQ(v5 - c[14]));                \
    } while (0)
#define ROW(i) (J[6 * i] * r0 + J[6 * i + 1] * r1 + J[6 * i + 2] * r2 + J[6 * i + 3] * r3 + \
                J[6 * i + 4] * r4 + J[6 * i + 5] * r5)
#define SQ(a) ((a) * (a))

#ifndef BLOCK
#define BLOCK 512
#endif

/* Blocks of BLOCK samples over the threads; in each, the (n, 6) rows are transposed into
 * per-coordinate arrays so that the iterations vectorise across samples. */
static void solve(int64_t n, const REAL *restrict c, const REAL *restrict J, REAL alpha,
                  const REAL *restrict lm, const REAL *restrict x0, REAL *restrict x,
                  REAL *restrict res) {
    int64_t nblocks = (n + BLOCK - 1) / BLOCK;
#pragma omp parallel for schedule(static)
    for (int64_t blk = 0; blk < nblocks; blk++) {
        REAL tl[6][BLOCK] __attribute__((aligned(64)));
        REAL tv[6][BLOCK] __attribute__((aligned(64)));
        REAL tr[BLOCK] __attribute__((aligned(64)));
        int64_t start = blk * BLOCK;
        int m = n - start < BLOCK ? (int)(n - start) : BLOCK;
        for (int s = 0; s < m; s++)
            for (int i = 0; i < 6; i++) {
                tl[i][s] = lm[6 * (start + s) + i];
                tv[i][s] = x0[6 * (start + s) + i];
            }
#pragma omp simd
        for (int s = 0; s < m; s++) {
            const REAL L0 = tl[0][s], L1 = tl[1][s], L2 = tl[2][s], L3 = tl[3][s], L4 = tl[4][s],
                       L5 = tl[5][s];
            REAL v0 = tv[0][s], v1 = tv[1][s], v2 = tv[2][s], v3 = tv[3][s], v4 = tv[4][s],
                 v5 = tv[5][s];
            REAL r0, r1, r2, r3, r4, r5;
#pragma GCC unroll 64
            for (int k = 0; k < ITERS; k++) {
                RESIDUAL();
                REAL d0 = ROW(0), d1 = ROW(1), d2 = ROW(2), d3 = ROW(3), d4 = ROW(4), d5 = ROW(5);
                v0 += alpha * d0; v1 += alpha * d1; v2 += alpha * d2;
                v3 += alpha * d3; v4 += alpha * d4; v5 += alpha * d5;
            }
            RESIDUAL();
            tv[0][s] = v0; tv[1][s] = v1; tv[2][s] = v2;
            tv[3][s] = v3; tv[4][s] = v4; tv[5][s] = v5;
            REAL a = FABS(r0);
            a = FMAX(a, FABS(r1)); a = FMAX(a, FABS(r2)); a = FMAX(a, FABS(r3));
            a = FMAX(a, FABS(r4)); a = FMAX(a, FABS(r5));
            tr[s] = a;
        }
        for (int s = 0; s < m; s++) {
            for (int i = 0; i < 6; i++) x[6 * (start + s) + i] = tv[i][s];
            res[start + s] = tr[s];
        }
    }
}

typedef struct {
    int64_t n;
    const REAL *c, *J, *lm, *x0;
    REAL alpha, *x, *res;
} run_t;

static void run(void *ctx) {
    run_t *a = ctx;
    solve(a->n, a->c, a->J, a->alpha, a->lm, a->x0, a->x, a->res);
}

int main(int argc, char **argv) {
    int64_t n;
    FILE *f = open_input(argc, argv, &n);
    REAL *c = read_exact(f, 15, sizeof(REAL));
    REAL *J = read_exact(f, 36, sizeof(REAL));
    REAL *alpha = read_exact(f, 1, sizeof(REAL));
    REAL *lm = read_exact(f, 6 * (size_t)n, sizeof(REAL));
    REAL *x0 = read_exact(f, 6 * (size_t)n, sizeof(REAL));
    fclose(f);
    run_t a = {n, c, J, lm, x0, *alpha, malloc(6 * (size_t)n * sizeof(REAL)), malloc((size_t)n * sizeof(REAL))};
    printf("{\"n\": %lld, \"iters\": %d, \"threads\": %d, ", (long long)n, ITERS, omp_get_max_threads());
    time_solves(argv[3], run, &a);
    printf("}\n");
    return write_output(argv[2], a.x, 6 * (size_t)n, a.res, (size_t)n);
}
