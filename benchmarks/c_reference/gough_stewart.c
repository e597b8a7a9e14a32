/* C reference of the fixed-Jacobian estimator for the Gough-Stewart 6-6 platform, for
 * benchmarking hapjax (the same contract as fixed_jacobian.c, the stylus's).
 *
 *   x_{k+1} = x_k + alpha * Jinv * (q_m - q(x_k)),   k = 0 .. ITERS-1,   x = (t, w),
 *   q_i(x) = |t + R(w) a_i - b_i|,   R(w) a = a + A (w x a) + B (w (w . a) - th^2 a),
 *
 * with A = sin th / th, B = (1 - cos th) / th^2, th = |w|: the arithmetic of
 * hapjax/mechanisms/_gough_stewart.py (lengths_soa, so3_coefficients). Below
 * th^2 = SERIES_THETA2 A and B are eight-term Taylor series by Horner's rule (the
 * coefficients (-1)^k / (2k + m)!, computed in double and rounded to REAL, as hapjax does);
 * above, the closed forms A = sin th / th, B = 2 (sin(th/2) / th)^2. A leg's length is
 * sqrt(d . d): hapjax's safe square root (d . d > 0 ? sqrt(d . d) : 0 * (d . d)) has its value for
 * every sum of squares (0 gives 0, NaN stays NaN), and written as that select the square root
 * sinks into a branch and the loop does not vectorise.
 *
 * hapjax evaluates both branches for every sample and selects; here the vectorised loop
 * evaluates the series only and flags the samples whose th^2 reached SERIES_THETA2 (or
 * was not finite) at any iterate, and those samples are then recomputed from their
 * initial estimate one at a time with the branch taken per iterate. Each sample's result
 * is that of the branchy formula; over the default workspace (|w| <= 10 sqrt 3 deg,
 * th^2 <= 0.092) no sample takes the closed form.
 *
 * Build (REAL float or double, ITERS a compile-time constant):
 *   cc -O3 -march=native -fno-math-errno -fopenmp -DREAL=float -DITERS=8 gough_stewart.c -o gs -lm
 * Run:
 *   gs INPUT OUTPUT REPEATS
 * INPUT (native-endian REAL values): n as one int64, then the base joints b_1..b_6 (6x3,
 * world frame, mm), the platform joints a_1..a_6 (6x3, platform frame, mm), Jinv (6x6,
 * row-major), alpha, leg lengths (n x 6, AoS, mm), initial estimates (n x 6, AoS, (t mm, w rad)).
 * OUTPUT: x_N (n x 6) then the final residual max_i |q_m - q(x_N)|_i (n).
 * Prints one JSON line: {"n": ..., "iters": ..., "threads": ..., "seconds": [per repeat],
 * "closed_form_samples": ...}.
 * The batch runs in blocks, an OpenMP "parallel for" over all cores and "simd" across the
 * samples of a block; each iterate is one pass over the block, which stays in L1 (written
 * this way rather than with every iterate of a sample in registers, as the stylus's is, the
 * loop vectorises without unrolling the iterations, which would make its build take
 * seconds). */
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
#ifndef BLOCK
#define BLOCK 256
#endif
#define SERIES_THETA2 0.25
#define NTERMS 8
#define SQRT(a) _Generic((a), float: sqrtf, default: sqrt)(a)
#define SIN(a) _Generic((a), float: sinf, default: sin)(a)
#define FABS(a) _Generic((a), float: fabsf, default: fabs)(a)
#define FMAX(a, b) ((a) > (b) ? (a) : (b))

/* Constants of one run: joints and the Horner coefficients of A (m = 1) and B (m = 2). */
typedef struct {
    REAL b[18], a[18], J[36], alpha;
    REAL ca[NTERMS], cb[NTERMS];
} consts_t;

static void series_coefficients(REAL *out, int m) {
    for (int k = 0; k < NTERMS; k++) {
        double f = 1.0;
        for (int j = 2; j <= 2 * k + m; j++) f *= j; /* exact: (2k + m)! < 2^53 */
        out[k] = (REAL)((k % 2 ? -1.0 : 1.0) / f);
    }
}

/* sum_k (-s)^k / (2k + m)! by Horner's rule, as hapjax's _series. */
static inline REAL horner(const REAL *c, REAL s) {
    REAL acc = c[NTERMS - 1];
    for (int k = NTERMS - 2; k >= 0; k--) acc = acc * s + c[k];
    return acc;
}

/* Residual r_i = q_m,i - q_i(x) of leg i (a macro so that every quantity stays a scalar
 * in the vectorised loop): the pose is v0..v5 = (t, w), s = |w|^2, A and B its rotation
 * coefficients, K the constants. */
#define LEG(i, r)                                                                          \
    do {                                                                                   \
        const REAL a0 = K->a[3 * i], a1 = K->a[3 * i + 1], a2 = K->a[3 * i + 2];           \
        const REAL c0 = v4 * a2 - v5 * a1, c1 = v5 * a0 - v3 * a2, c2 = v3 * a1 - v4 * a0; \
        const REAL wa = v3 * a0 + v4 * a1 + v5 * a2;                                       \
        const REAL p0 = a0 + A * c0 + B * (v3 * wa - s * a0);                              \
        const REAL p1 = a1 + A * c1 + B * (v4 * wa - s * a1);                              \
        const REAL p2 = a2 + A * c2 + B * (v5 * wa - s * a2);                              \
        const REAL d0 = (v0 + p0) - K->b[3 * i];                                           \
        const REAL d1 = (v1 + p1) - K->b[3 * i + 1];                                       \
        const REAL d2 = (v2 + p2) - K->b[3 * i + 2];                                       \
        const REAL ss = d0 * d0 + d1 * d1 + d2 * d2;                                       \
        r = L##i - SQRT(ss);                                                               \
    } while (0)
#define RESIDUAL()                                                                         \
    do {                                                                                   \
        LEG(0, r0); LEG(1, r1); LEG(2, r2); LEG(3, r3); LEG(4, r4); LEG(5, r5);            \
    } while (0)
#define ROW(i) (K->J[6 * i] * r0 + K->J[6 * i + 1] * r1 + K->J[6 * i + 2] * r2 +             \
                K->J[6 * i + 3] * r3 + K->J[6 * i + 4] * r4 + K->J[6 * i + 5] * r5)
#define STEP()                                                                             \
    do {                                                                                   \
        const REAL e0 = ROW(0), e1 = ROW(1), e2 = ROW(2), e3 = ROW(3), e4 = ROW(4),        \
                   e5 = ROW(5);                                                            \
        v0 += K->alpha * e0; v1 += K->alpha * e1; v2 += K->alpha * e2;                     \
        v3 += K->alpha * e3; v4 += K->alpha * e4; v5 += K->alpha * e5;                     \
    } while (0)
#define MAX_ABS()                                                                          \
    FMAX(FMAX(FMAX(FABS(r0), FABS(r1)), FMAX(FABS(r2), FABS(r3))), FMAX(FABS(r4), FABS(r5)))

/* One sample with the branch taken per iterate (series or closed form), as hapjax selects:
 * L the lengths, v the initial estimate in, x_N out, *res the final residual. */
static void __attribute__((noinline)) solve_one(const consts_t *K, const REAL *Lin, REAL *v, REAL *res) {
    const REAL L0 = Lin[0], L1 = Lin[1], L2 = Lin[2], L3 = Lin[3], L4 = Lin[4], L5 = Lin[5];
    REAL v0 = v[0], v1 = v[1], v2 = v[2], v3 = v[3], v4 = v[4], v5 = v[5];
    REAL r0, r1, r2, r3, r4, r5;
    for (int k = 0; k <= ITERS; k++) {
        const REAL s = v3 * v3 + v4 * v4 + v5 * v5;
        REAL A, B;
        if (s < (REAL)SERIES_THETA2) {
            A = horner(K->ca, s);
            B = horner(K->cb, s);
        } else {
            const REAL th = SQRT(s);
            const REAL half = SIN((REAL)0.5 * th) / th;
            A = SIN(th) / th;
            B = (REAL)2 * half * half;
        }
        RESIDUAL();
        if (k == ITERS) break;
        STEP();
    }
    v[0] = v0; v[1] = v1; v[2] = v2; v[3] = v3; v[4] = v4; v[5] = v5;
    *res = MAX_ABS();
}

static int64_t solve(int64_t n, const consts_t *restrict K, const REAL *restrict lm, const REAL *restrict x0,
                     REAL *restrict x, REAL *restrict res) {
    int64_t nblocks = (n + BLOCK - 1) / BLOCK, fixed = 0;
#pragma omp parallel for schedule(static) reduction(+ : fixed)
    for (int64_t blk = 0; blk < nblocks; blk++) {
        REAL tl[6][BLOCK] __attribute__((aligned(64)));
        REAL tv[6][BLOCK] __attribute__((aligned(64)));
        REAL tr[BLOCK] __attribute__((aligned(64)));
        int tb[BLOCK] __attribute__((aligned(64)));
        int64_t start = blk * BLOCK;
        int m = n - start < BLOCK ? (int)(n - start) : BLOCK;
        for (int s = 0; s < m; s++) {
            for (int i = 0; i < 6; i++) {
                tl[i][s] = lm[6 * (start + s) + i];
                tv[i][s] = x0[6 * (start + s) + i];
            }
            tb[s] = 0;
        }
        /* One pass over the block per iterate (the block stays in L1), then one for the
         * final residual. */
#define LOAD()                                                                             \
    const REAL L0 = tl[0][j], L1 = tl[1][j], L2 = tl[2][j], L3 = tl[3][j], L4 = tl[4][j],  \
               L5 = tl[5][j];                                                              \
    REAL v0 = tv[0][j], v1 = tv[1][j], v2 = tv[2][j], v3 = tv[3][j], v4 = tv[4][j],        \
         v5 = tv[5][j];                                                                    \
    REAL r0, r1, r2, r3, r4, r5;                                                           \
    const REAL s = v3 * v3 + v4 * v4 + v5 * v5;                                            \
    const REAL A = horner(K->ca, s), B = horner(K->cb, s);                                 \
    tb[j] |= !(s < (REAL)SERIES_THETA2)
        for (int k = 0; k < ITERS; k++) {
#pragma omp simd
            for (int j = 0; j < m; j++) {
                LOAD();
                RESIDUAL();
                STEP();
                tv[0][j] = v0; tv[1][j] = v1; tv[2][j] = v2;
                tv[3][j] = v3; tv[4][j] = v4; tv[5][j] = v5;
            }
        }
#pragma omp simd
        for (int j = 0; j < m; j++) {
            LOAD();
            RESIDUAL();
            tr[j] = MAX_ABS();
        }
        for (int j = 0; j < m; j++) {
            if (tb[j]) { /* recompute with the closed form where it applies */
                REAL v[6];
                for (int i = 0; i < 6; i++) v[i] = x0[6 * (start + j) + i];
                const REAL L[6] = {tl[0][j], tl[1][j], tl[2][j], tl[3][j], tl[4][j], tl[5][j]};
                solve_one(K, L, v, &tr[j]);
                for (int i = 0; i < 6; i++) tv[i][j] = v[i];
                fixed++;
            }
            for (int i = 0; i < 6; i++) x[6 * (start + j) + i] = tv[i][j];
            res[start + j] = tr[j];
        }
    }
    return fixed;
}

static void read_into(FILE *f, REAL *dst, size_t count) {
    if (fread(dst, sizeof(REAL), count, f) != count) {
        fprintf(stderr, "short read\n");
        exit(1);
    }
}

typedef struct {
    int64_t n, closed_form;
    const consts_t *K;
    const REAL *lm, *x0;
    REAL *x, *res;
} run_t;

static void run(void *ctx) {
    run_t *a = ctx;
    a->closed_form = solve(a->n, a->K, a->lm, a->x0, a->x, a->res);
}

int main(int argc, char **argv) {
    int64_t n;
    FILE *f = open_input(argc, argv, &n);
    static consts_t K;
    read_into(f, K.b, 18);
    read_into(f, K.a, 18);
    read_into(f, K.J, 36);
    read_into(f, &K.alpha, 1);
    series_coefficients(K.ca, 1);
    series_coefficients(K.cb, 2);
    REAL *lm = read_exact(f, 6 * (size_t)n, sizeof(REAL));
    REAL *x0 = read_exact(f, 6 * (size_t)n, sizeof(REAL));
    fclose(f);
    run_t a = {n, 0, &K, lm, x0, malloc(6 * (size_t)n * sizeof(REAL)), malloc((size_t)n * sizeof(REAL))};
    printf("{\"n\": %lld, \"iters\": %d, \"threads\": %d, ", (long long)n, ITERS, omp_get_max_threads());
    time_solves(argv[3], run, &a);
    printf(", \"closed_form_samples\": %lld}\n", (long long)a.closed_form);
    return write_output(argv[2], a.x, 6 * (size_t)n, a.res, (size_t)n);
}
