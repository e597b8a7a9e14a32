/* C reference of the fixed-Jacobian estimator for the rotary delta, for benchmarking hapjax
 * (the same contract as fixed_jacobian.c, the stylus's).
 *
 *   x_{k+1} = x_k + alpha * Jinv * (theta_m - theta(x_k)),   k = 0 .. ITERS-1,   x = (x, y, z) mm,
 *
 * with the closed-form elbow-out inverse kinematics of hapjax/mechanisms/_delta.py
 * (Delta._arm_rows, per arm i at azimuth phi_i = 0, 120, 240 deg): in the arm's frame
 * (px, py, pz) = (c X + s Y, c Y - s X, Z), u = px - (R_b - R_e), w = -pz,
 *   A = 2 l_a u,  B = 2 l_a w,  C = l_a^2 + u^2 + py^2 + w^2 - l_f^2,
 *   sigma = (B >= 0 ? 1 : -1),  S = sqrt(A^2 + B^2 - C^2)  (NaN out of reach),
 *   theta = atan2(B C - sigma A S, A C + sigma B S).
 *
 * atan2 is the one hapjax cannot share: XLA evaluates its own vectorised polynomial. Here
 * it is glibc's: by default its vector variants in libmvec (declared below, as glibc's
 * math.h declares them under -ffast-math only, so that "omp simd" vectorises the loop;
 * libmvec's atan2 is within 4 ulp), or, with -DSCALAR_ATAN2, the scalar libm atan2 called
 * once per lane (the loop then does not vectorise).
 *
 * Build (REAL float or double, ITERS a compile-time constant):
 *   cc -O3 -march=native -fno-math-errno -fopenmp -DREAL=float -DITERS=8 delta.c -o delta -lm
 * Run:
 *   delta INPUT OUTPUT REPEATS
 * INPUT (native-endian REAL values): n as one int64, then R_b, R_e, l_a, l_f (mm), Jinv
 * (3x3, row-major, mm/rad), alpha, motor angles (n x 3, AoS, rad), initial estimates
 * (n x 3, AoS, mm).
 * OUTPUT: x_N (n x 3) then the final residual max_i |theta_m - theta(x_N)|_i (n).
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
#ifndef BLOCK
#define BLOCK 512
#endif

#if !defined(SCALAR_ATAN2) && defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
/* libmvec's vector variants (_ZGV?N?vv_atan2[f]), as <bits/math-vector.h> declares them. */
__attribute__((__simd__("notinbranch"))) extern float atan2f(float, float);
__attribute__((__simd__("notinbranch"))) extern double atan2(double, double);
#define ATAN2_KIND "libmvec"
#else
#define ATAN2_KIND "libm"
#endif

#define SQRT(a) _Generic((a), float: sqrtf, default: sqrt)(a)
#define ATAN2(a, b) _Generic((a), float: atan2f, default: atan2)(a, b)
#define FABS(a) _Generic((a), float: fabsf, default: fabs)(a)
#define FMAX(a, b) ((a) > (b) ? (a) : (b))

/* Motor azimuths' cos and sin, rounded from double as hapjax rounds its Python floats. */
#define COS1 ((REAL)-0.5)
#define SIN1 ((REAL)0.86602540378443864676)
#define COS2 ((REAL)-0.5)
#define SIN2 ((REAL)-0.86602540378443864676)

/* theta of one arm from its frame's (px, py, pz); k0 = R_b - R_e, la2 = 2 l_a,
 * cc0 = l_a^2 (the terms of C in hapjax's order), lf2 = l_f^2. */
#define ARM(px, py, pz, theta)                                                             \
    do {                                                                                   \
        const REAL u = (px) - k0, w = -(pz), pyv = (py);                                   \
        const REAL A = la2 * u, B = la2 * w;                                               \
        const REAL C = cc0 + u * u + pyv * pyv + w * w - lf2;                              \
        const REAL rho2 = A * A + B * B;                                                   \
        const REAL S = SQRT(rho2 - C * C);                                                 \
        const REAL sg = B >= 0 ? (REAL)1 : (REAL)-1;                                       \
        const REAL cn = A * C + sg * B * S;                                                \
        const REAL sn = B * C - sg * A * S;                                                \
        theta = ATAN2(sn, cn);                                                             \
    } while (0)

#define RESIDUAL()                                                                         \
    do {                                                                                   \
        REAL t0, t1, t2;                                                                   \
        ARM(v0, v1, v2, t0);                                                               \
        ARM(COS1 * v0 + SIN1 * v1, COS1 * v1 - SIN1 * v0, v2, t1);                         \
        ARM(COS2 * v0 + SIN2 * v1, COS2 * v1 - SIN2 * v0, v2, t2);                         \
        r0 = L0 - t0; r1 = L1 - t1; r2 = L2 - t2;                                          \
    } while (0)
#define ROW(i) (J[3 * i] * r0 + J[3 * i + 1] * r1 + J[3 * i + 2] * r2)

static void solve(int64_t n, const REAL *restrict dims, const REAL *restrict J, REAL alpha,
                  const REAL *restrict lm, const REAL *restrict x0, REAL *restrict x,
                  REAL *restrict res) {
    const REAL R_b = dims[0], R_e = dims[1], l_a = dims[2], l_f = dims[3];
    const REAL k0 = R_b - R_e, la2 = (REAL)2 * l_a, cc0 = l_a * l_a, lf2 = l_f * l_f;
    int64_t nblocks = (n + BLOCK - 1) / BLOCK;
#pragma omp parallel for schedule(static)
    for (int64_t blk = 0; blk < nblocks; blk++) {
        REAL tl[3][BLOCK] __attribute__((aligned(64)));
        REAL tv[3][BLOCK] __attribute__((aligned(64)));
        REAL tr[BLOCK] __attribute__((aligned(64)));
        int64_t start = blk * BLOCK;
        int m = n - start < BLOCK ? (int)(n - start) : BLOCK;
        for (int s = 0; s < m; s++)
            for (int i = 0; i < 3; i++) {
                tl[i][s] = lm[3 * (start + s) + i];
                tv[i][s] = x0[3 * (start + s) + i];
            }
#pragma omp simd
        for (int s = 0; s < m; s++) {
            const REAL L0 = tl[0][s], L1 = tl[1][s], L2 = tl[2][s];
            REAL v0 = tv[0][s], v1 = tv[1][s], v2 = tv[2][s];
            REAL r0, r1, r2;
#pragma GCC unroll 64
            for (int k = 0; k < ITERS; k++) {
                RESIDUAL();
                const REAL d0 = ROW(0), d1 = ROW(1), d2 = ROW(2);
                v0 += alpha * d0; v1 += alpha * d1; v2 += alpha * d2;
            }
            RESIDUAL();
            tv[0][s] = v0; tv[1][s] = v1; tv[2][s] = v2;
            tr[s] = FMAX(FMAX(FABS(r0), FABS(r1)), FABS(r2));
        }
        for (int s = 0; s < m; s++) {
            for (int i = 0; i < 3; i++) x[3 * (start + s) + i] = tv[i][s];
            res[start + s] = tr[s];
        }
    }
}

typedef struct {
    int64_t n;
    const REAL *dims, *J, *lm, *x0;
    REAL alpha, *x, *res;
} run_t;

static void run(void *ctx) {
    run_t *a = ctx;
    solve(a->n, a->dims, a->J, a->alpha, a->lm, a->x0, a->x, a->res);
}

int main(int argc, char **argv) {
    int64_t n;
    FILE *f = open_input(argc, argv, &n);
    REAL *dims = read_exact(f, 4, sizeof(REAL));
    REAL *J = read_exact(f, 9, sizeof(REAL));
    REAL *alpha = read_exact(f, 1, sizeof(REAL));
    REAL *lm = read_exact(f, 3 * (size_t)n, sizeof(REAL));
    REAL *x0 = read_exact(f, 3 * (size_t)n, sizeof(REAL));
    fclose(f);
    run_t a = {n, dims, J, lm, x0, *alpha, malloc(3 * (size_t)n * sizeof(REAL)), malloc((size_t)n * sizeof(REAL))};
    printf("{\"n\": %lld, \"iters\": %d, \"threads\": %d, \"atan2\": \"%s\", ", (long long)n, ITERS,
           omp_get_max_threads(), ATAN2_KIND);
    time_solves(argv[3], run, &a);
    printf("}\n");
    return write_output(argv[2], a.x, 3 * (size_t)n, a.res, (size_t)n);
}
