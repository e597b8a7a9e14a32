// The fixed-Jacobian estimator (docs/theory.md#estimator) as XLA FFI handlers for the CPU:
//
//   x_{k+1} = x_k + alpha * Jinv * (q_m - q(x_k)),   k = 0 .. iters-1,
//
// for the three mechanisms of hapjax, float32 and float64. Each handler takes
//   params   the mechanism's constants (below), flat, the run's dtype;
//   jinv     (m, m) J0^-1, row-major;
//   alpha    () the step size;
//   lm, x0   (n, m) measured actuator coordinates and initial estimates (AoS);
// and writes
//   x        (n, m) x_N;
//   res0     (n,) max_i |q_m - q(x_0)|_i;
//   resn     (n,) max_i |q_m - q(x_N)|_i (NaN wherever a residual is NaN);
//   flags    (n,) uint8: bit 0 every input of the sample finite, bit 1 x_N finite.
// The status table is applied in JAX (hapjax.estimator._solvers).
//
// The inverse kinematics is the arithmetic of the mechanism's `lengths_soa`:
//   stylus         q = (|p - q|, |p - c_2|, |p - c_3|, |q - c_4|, |q - c_5|, |q - c_6|),
//                  params c_2..c_6 (5 x 3 mm);
//   gough_stewart  q_i = |t + R(w) a_i - b_i|, R(w) a = a + A (w x a) + B (w (w . a) - s a),
//                  s = |w|^2, A, B eight-term series below s = 0.25, closed forms above;
//                  params b_1..b_6 then a_1..a_6 (2 x 6 x 3 mm);
//   delta          the closed-form elbow-out motor angles (hapjax/mechanisms/_delta.py),
//                  params R_b, R_e, l_a, l_f (mm).
//
// Layout: the batch runs in blocks of BLOCK samples over the threads (OpenMP, dynamic
// schedule); a block is transposed to per-coordinate arrays and every iterate is one
// vectorised pass over it, which stays in L1. The last block is padded by repeating the
// batch's last sample, so every sample runs through the same vector code whatever the
// batch size: a sample's result does not depend on the batch it is solved in. (The measured
// contraction below first sorts its samples by inverse Jacobian and pads each block with the
// block's last sample.)
#include <cmath>
#include <cstdint>
#include <cstring>
#include <algorithm>
#include <limits>
#include <vector>

#include "xla/ffi/api/ffi.h"

#ifdef _OPENMP
#include <omp.h>
#endif
#ifdef __linux__
#include <sys/mman.h>
#endif

namespace ffi = xla::ffi;

// libmvec's vector variants of atan2 (_ZGV?N?vv_atan2[f], glibc 2.35 on x86-64), declared as
// <bits/math-vector.h> declares them under -ffast-math only, so that the delta's pass
// vectorises; elsewhere the delta's pass calls libm's scalar atan2 (HAPJAX_SCALAR_ATAN2 forces it).
#if defined(__x86_64__) && defined(__GLIBC__) && defined(__GLIBC_PREREQ)
#if __GLIBC_PREREQ(2, 35) && !defined(HAPJAX_SCALAR_ATAN2)
extern "C" {
__attribute__((__simd__("notinbranch"))) float atan2f(float, float) noexcept;
__attribute__((__simd__("notinbranch"))) double atan2(double, double) noexcept;
}
#define HAPJAX_VECTOR_ATAN2 1
#endif
#endif
#ifndef HAPJAX_VECTOR_ATAN2
#define HAPJAX_VECTOR_ATAN2 0
#endif

namespace {

inline float vatan2(float y, float x) { return ::atan2f(y, x); }
inline double vatan2(double y, double x) { return ::atan2(y, x); }

constexpr int BLOCK = 256;

#ifndef HAPJAX_NATIVE_FLAGS
#define HAPJAX_NATIVE_FLAGS "unknown"
#endif

template <typename T>
inline T nan_max(T a, T b) {  // max propagating NaN, as jnp.max
    return (b > a || b != b) ? b : a;
}

// --- mechanisms: `constants` reads params; `residual` writes r = q_m - q(v) -------------------

struct Stylus {
    static constexpr int M = 6;
    static constexpr int P = 15;
    template <typename T>
    struct Consts {
        T c[15];
    };
    template <typename T>
    static void constants(const T* p, Consts<T>& k) {
        for (int i = 0; i < 15; i++) k.c[i] = p[i];
    }
    template <typename T>
    static inline void residual(const Consts<T>& k, const T* L, const T* v, T* r) {
        const T* c = k.c;
#define SQ(a) ((a) * (a))
        r[0] = L[0] - std::sqrt(SQ(v[0] - v[3]) + SQ(v[1] - v[4]) + SQ(v[2] - v[5]));
        r[1] = L[1] - std::sqrt(SQ(v[0] - c[0]) + SQ(v[1] - c[1]) + SQ(v[2] - c[2]));
        r[2] = L[2] - std::sqrt(SQ(v[0] - c[3]) + SQ(v[1] - c[4]) + SQ(v[2] - c[5]));
        r[3] = L[3] - std::sqrt(SQ(v[3] - c[6]) + SQ(v[4] - c[7]) + SQ(v[5] - c[8]));
        r[4] = L[4] - std::sqrt(SQ(v[3] - c[9]) + SQ(v[4] - c[10]) + SQ(v[5] - c[11]));
        r[5] = L[5] - std::sqrt(SQ(v[3] - c[12]) + SQ(v[4] - c[13]) + SQ(v[5] - c[14]));
#undef SQ
    }
    // Every sample takes the vector path.
    template <typename T>
    static inline bool exceptional(const T*) { return false; }
    template <typename T>
    static inline void residual_exact(const Consts<T>& k, const T* L, const T* v, T* r) { residual(k, L, v, r); }
};

struct GoughStewart {
    static constexpr int M = 6;
    static constexpr int P = 36;
    static constexpr int NTERMS = 8;
    template <typename T>
    struct Consts {
        T b[18], a[18], ca[NTERMS], cb[NTERMS];
    };
    template <typename T>
    static void constants(const T* p, Consts<T>& k) {
        for (int i = 0; i < 18; i++) k.b[i] = p[i], k.a[i] = p[18 + i];
        // sum_k (-s)^k / (2k + m)!, coefficients in double rounded to T (as hapjax's _series).
        for (int m = 1; m <= 2; m++)
            for (int j = 0; j < NTERMS; j++) {
                double f = 1.0;
                for (int i = 2; i <= 2 * j + m; i++) f *= i;
                (m == 1 ? k.ca : k.cb)[j] = static_cast<T>((j % 2 ? -1.0 : 1.0) / f);
            }
    }
    template <typename T>
    static inline T horner(const T* c, T s) {
        T acc = c[NTERMS - 1];
        #pragma GCC unroll 8
        for (int j = NTERMS - 2; j >= 0; j--) acc = acc * s + c[j];
        return acc;
    }
    template <typename T>
    static inline void legs(const Consts<T>& k, const T* L, const T* v, T A, T B, T s, T* r) {
        #pragma GCC unroll 8
        for (int i = 0; i < 6; i++) {
            const T a0 = k.a[3 * i], a1 = k.a[3 * i + 1], a2 = k.a[3 * i + 2];
            const T c0 = v[4] * a2 - v[5] * a1, c1 = v[5] * a0 - v[3] * a2, c2 = v[3] * a1 - v[4] * a0;
            const T wa = v[3] * a0 + v[4] * a1 + v[5] * a2;
            const T p0 = a0 + A * c0 + B * (v[3] * wa - s * a0);
            const T p1 = a1 + A * c1 + B * (v[4] * wa - s * a1);
            const T p2 = a2 + A * c2 + B * (v[5] * wa - s * a2);
            const T d0 = (v[0] + p0) - k.b[3 * i];
            const T d1 = (v[1] + p1) - k.b[3 * i + 1];
            const T d2 = (v[2] + p2) - k.b[3 * i + 2];
            const T ss = d0 * d0 + d1 * d1 + d2 * d2;
            // hapjax's safe square root (ss > 0 ? sqrt(ss) : 0 * ss) has the same value for every
            // ss >= 0 or NaN (a sum of squares is never negative); written as the select, the
            // square root sinks into a branch and the loop does not vectorise.
            r[i] = L[i] - std::sqrt(ss);
        }
    }
    template <typename T>
    static inline T angle2(const T* v) { return v[3] * v[3] + v[4] * v[4] + v[5] * v[5]; }
    // The vector path evaluates the series only; samples whose |w|^2 reaches the series'
    // range (or is not finite) at any iterate are solved again by residual_exact.
    template <typename T>
    static inline void residual(const Consts<T>& k, const T* L, const T* v, T* r) {
        const T s = angle2(v);
        legs(k, L, v, horner(k.ca, s), horner(k.cb, s), s, r);
    }
    template <typename T>
    static inline bool exceptional(const T* v) { return !(angle2(v) < T(0.25)); }
    template <typename T>
    static inline void residual_exact(const Consts<T>& k, const T* L, const T* v, T* r) {
        const T s = angle2(v);
        if (s < T(0.25)) return legs(k, L, v, horner(k.ca, s), horner(k.cb, s), s, r);
        const T th = std::sqrt(s);
        const T half = std::sin(T(0.5) * th) / th;
        legs(k, L, v, std::sin(th) / th, T(2) * half * half, s, r);
    }
};

struct Delta {
    static constexpr int M = 3;
    static constexpr int P = 4;
    // cos and sin of the arms' azimuths phi_i = 0, 120, 240 degrees
    static constexpr double COS[3] = {1.0, -0.5, -0.5};
    static constexpr double SIN[3] = {0.0, 0.86602540378443864676, -0.86602540378443864676};
    template <typename T>
    struct Consts {
        T k0, la2, cc0, lf2;
    };
    template <typename T>
    static void constants(const T* p, Consts<T>& k) {
        k.k0 = p[0] - p[1], k.la2 = T(2) * p[2], k.cc0 = p[2] * p[2], k.lf2 = p[3] * p[3];
    }
    template <typename T>
    static inline T arm(const Consts<T>& k, T px, T py, T pz) {
        const T u = px - k.k0, w = -pz;
        const T A = k.la2 * u, B = k.la2 * w;
        const T C = k.cc0 + u * u + py * py + w * w - k.lf2;
        const T rho2 = A * A + B * B;
        const T S = std::sqrt(rho2 - C * C);  // NaN out of reach
        const T sg = B >= 0 ? T(1) : T(-1);
        return vatan2(B * C - sg * A * S, A * C + sg * B * S);
    }
    template <typename T>
    static inline void residual(const Consts<T>& k, const T* L, const T* v, T* r) {
        const T c1 = T(COS[1]), s1 = T(SIN[1]), c2 = T(COS[2]), s2 = T(SIN[2]);
        r[0] = L[0] - arm(k, v[0], v[1], v[2]);
        r[1] = L[1] - arm(k, c1 * v[0] + s1 * v[1], c1 * v[1] - s1 * v[0], v[2]);
        r[2] = L[2] - arm(k, c2 * v[0] + s2 * v[1], c2 * v[1] - s2 * v[0], v[2]);
    }
    template <typename T>
    static inline bool exceptional(const T*) { return false; }
    template <typename T>
    static inline void residual_exact(const Consts<T>& k, const T* L, const T* v, T* r) { residual(k, L, v, r); }
};

// --- the estimator ---------------------------------------------------------------------------

template <typename Mech, typename T>
struct Run {
    static constexpr int M = Mech::M;
    typename Mech::template Consts<T> k;
    T J[M * M];
    T alpha;
    int64_t iters;

    // One sample from its initial estimate with the exact residual per iterate.
    void solve_one(const T* L, T* v, T* res0, T* resn) const {
        T r[M];
        for (int64_t it = 0;; it++) {
            Mech::residual_exact(k, L, v, r);
            T a = std::fabs(r[0]);
            #pragma GCC unroll 8
            for (int i = 1; i < M; i++) a = nan_max(a, std::fabs(r[i]));
            if (it == 0) *res0 = a;
            if (it == iters) {
                *resn = a;
                return;
            }
            T d[M];
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) {
                T acc = J[M * i] * r[0];
                #pragma GCC unroll 8
                for (int j = 1; j < M; j++) acc += J[M * i + j] * r[j];
                d[i] = acc;
            }
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) v[i] += alpha * d[i];
        }
    }

    static inline bool finite(T a) { return std::fabs(a) <= std::numeric_limits<T>::max(); }  // vectorises

    // One iterate over a block: the residual at tv (its max into t0 on the first pass, into
    // tn on the last), then the step, except on the last pass. tb marks exceptional samples:
    // an int32_t, and the byte-wide finiteness flags are found in loops of their own (block),
    // since the narrowest type in a loop sets GCC's lanes per vector iteration (a uint8_t
    // made it 32, eight 256-bit vectors per double, 64 with AVX-512, and the passes
    // spilled). Not inlined: inlined into block without the flags, GCC 12 left the middle
    // pass scalar ("control flow in loop").
    template <bool FIRST, bool LAST>
    __attribute__((noinline)) void pass(T (&tl)[M][BLOCK], T (&tv)[M][BLOCK], T* __restrict t0,
                                        T* __restrict tn, int32_t* __restrict tb) const {
#pragma GCC ivdep
        for (int s = 0; s < BLOCK; s++) {
            T L[M], v[M], r[M];
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) L[i] = tl[i][s], v[i] = tv[i][s];
            tb[s] |= Mech::exceptional(v);
            Mech::residual(k, L, v, r);
            T a = std::fabs(r[0]);
            #pragma GCC unroll 8
            for (int i = 1; i < M; i++) a = nan_max(a, std::fabs(r[i]));
            if (FIRST) t0[s] = a;
            if (LAST) {
                tn[s] = a;
            } else {
                #pragma GCC unroll 8
                for (int i = 0; i < M; i++) {
                    T acc = J[M * i] * r[0];
                    #pragma GCC unroll 8
                    for (int j = 1; j < M; j++) acc += J[M * i + j] * r[j];
                    tv[i][s] = v[i] + alpha * acc;
                }
            }
        }
    }

    void block(int64_t n, int64_t start, const T* lm, const T* x0, T* x, T* res0, T* resn, uint8_t* flags) const {
        alignas(64) T tl[M][BLOCK];
        alignas(64) T tv[M][BLOCK];
        alignas(64) int32_t tb[BLOCK];
        const int count = n - start < BLOCK ? static_cast<int>(n - start) : BLOCK;
        const T* lb = lm + M * start;
        const T* xb = x0 + M * start;
        for (int s = 0; s < count; s++) {
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) tl[i][s] = lb[M * s + i], tv[i][s] = xb[M * s + i];
        }
        for (int s = count; s < BLOCK; s++) {  // pad with the batch's last sample
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) tl[i][s] = tl[i][count - 1], tv[i][s] = tv[i][count - 1];
        }
        std::memset(tb, 0, sizeof(tb));
        uint8_t* tf = flags + start;
        for (int s = 0; s < count; s++) {  // bit 0: every input finite
            bool f = true;
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) f = f & finite(tl[i][s]) & finite(tv[i][s]);
            tf[s] = f;
        }
        T* t0 = res0 + start;  // the residuals go straight to the outputs (padding: below)
        T* tn = resn + start;
        alignas(64) T p0[BLOCK], pn[BLOCK];
        if (count < BLOCK) t0 = p0, tn = pn;
        if (iters == 0) {
            pass<true, true>(tl, tv, t0, tn, tb);
        } else {
            pass<true, false>(tl, tv, t0, tn, tb);
            for (int64_t it = 1; it < iters; it++) pass<false, false>(tl, tv, t0, tn, tb);
            pass<false, true>(tl, tv, t0, tn, tb);
        }
        for (int s = 0; s < count; s++) {  // bit 1: x_N finite
            bool f = true;
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) f = f & finite(tv[i][s]);
            tf[s] |= static_cast<uint8_t>(f << 1);
        }
        T* xo = x + M * start;
        for (int s = 0; s < count; s++) {
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) xo[M * s + i] = tv[i][s];
        }
        if (count < BLOCK) {
            std::memcpy(res0 + start, p0, count * sizeof(T));
            std::memcpy(resn + start, pn, count * sizeof(T));
        }
        for (int s = 0; s < count; s++) {
            if (!tb[s]) continue;  // rare: re-solve with the exact residual
            T v[M];
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) v[i] = xb[M * s + i];
            solve_one(&lb[M * s], v, &res0[start + s], &resn[start + s]);
            bool fin = true;
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) fin = fin && finite(v[i]), xo[M * s + i] = v[i];
            flags[start + s] = static_cast<uint8_t>((flags[start + s] & 1) | (fin << 1));
        }
    }

    void all(int64_t n, const T* lm, const T* x0, T* x, T* res0, T* resn, uint8_t* flags) const {
        const int64_t nblocks = (n + BLOCK - 1) / BLOCK;
#pragma omp parallel for schedule(dynamic, 16) if (nblocks > 16)
        for (int64_t b = 0; b < nblocks; b++) block(n, b * BLOCK, lm, x0, x, res0, resn, flags);
    }
};

// Fresh output buffers are first touched here: one page fault per 4 kB page was a large share of a
// large call's time. Where the kernel offers transparent huge pages on request (Linux,
// "madvise" mode), ask for them on the 2 MB-aligned interior of each large output.
inline void advise_huge(void* data, size_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    constexpr uintptr_t HUGE = uintptr_t(1) << 21;
    if (bytes < 2 * HUGE) return;
    const uintptr_t lo = (reinterpret_cast<uintptr_t>(data) + HUGE - 1) & ~(HUGE - 1);
    const uintptr_t hi = (reinterpret_cast<uintptr_t>(data) + bytes) & ~(HUGE - 1);
    if (hi > lo) madvise(reinterpret_cast<void*>(lo), hi - lo, MADV_HUGEPAGE);  // advice only
#else
    (void)data, (void)bytes;
#endif
}

template <typename Mech, ffi::DataType DT>
ffi::Error solve(ffi::Buffer<DT> params, ffi::Buffer<DT> jinv, ffi::Buffer<DT> alpha, ffi::Buffer<DT> lm,
                 ffi::Buffer<DT> x0, ffi::ResultBuffer<DT> x, ffi::ResultBuffer<DT> res0,
                 ffi::ResultBuffer<DT> resn, ffi::ResultBuffer<ffi::U8> flags, int64_t iters) {
    using T = ffi::NativeType<DT>;
    constexpr int M = Mech::M;
    if (params.element_count() != Mech::P) return ffi::Error::InvalidArgument("wrong number of mechanism constants");
    if (jinv.element_count() != M * M) return ffi::Error::InvalidArgument("jinv must be (m, m)");
    const auto dims = lm.dimensions();
    if (dims.size() != 2 || dims[1] != M || x0.element_count() != lm.element_count())
        return ffi::Error::InvalidArgument("lm and x0 must be (n, m)");
    if (iters < 0) return ffi::Error::InvalidArgument("iters must be >= 0");
    const int64_t n = dims[0];
    Run<Mech, T> run;
    Mech::constants(params.typed_data(), run.k);
    std::memcpy(run.J, jinv.typed_data(), sizeof(run.J));
    run.alpha = alpha.typed_data()[0];
    run.iters = iters;
    advise_huge(x->untyped_data(), x->size_bytes());
    advise_huge(res0->untyped_data(), res0->size_bytes());
    advise_huge(resn->untyped_data(), resn->size_bytes());
    advise_huge(flags->untyped_data(), flags->size_bytes());
    if (n > 0)
        run.all(n, lm.typed_data(), x0.typed_data(), x->typed_data(), res0->typed_data(), resn->typed_data(),
                flags->typed_data());
    return ffi::Error::Success();
}

// --- the measured contraction (docs/theory.md#measured-contraction) -------------------------
//
// The loop of hapjax.estimator._contraction.contract, in the same operations and order: from
// x_0 = xi, iterate x_{k+1} = x_k + alpha * Jinv (q(xt) - q(x_k)) and track e_k = |w (x_k - xt)|.
// Each handler takes
//   params, alpha, tol   as the estimator's; tol the error of `first`;
//   table    (T, m, m) inverse nominal Jacobians, row-major; idx (n,) int32 the row of each
//            sample (read only when T > 1);
//   weights  (m,) the error norm's weights (ones for the Euclidean norm: multiplying by 1 is exact);
//   lm, xt, xi (m, n) structure of arrays: q(xt), true poses, initial estimates;
//   floor    (n,) the round-off floor;
// and writes, each (n,): e0 = |e_0|, en = |e_N|, rmax (largest counted ratio), prod (their
// product, rescaled by `big` when below 1/big), rescales, count (counted steps), first (first
// k with e_k <= tol, N + 1 if never), resn (max_i |q(xt) - q(x_N)|_i, NaN propagating). The
// logarithm of the geometric mean and the statuses are computed in JAX.

template <typename T>
inline T big_scale() {  // the product's rescaling, 2^500 (float32: 2^60)
    if constexpr (sizeof(T) == 8) return T(0x1p500);
    else return T(0x1p60);
}

// One counted-or-not step of the running metrics of B samples: the error te (updated to tq),
// the largest ratio tr, the rescaled product tp, its rescalings ts, the count tc and the first
// k with e <= tol t1, in unconditional arithmetic and selects (as the JAX loop's `where`s) and
// in passes that vectorise (B = 1 for one sample). Under trapping math GCC
// does not if-convert a select that it can fold into the arithmetic after it (e / (u ? e0 : 1)
// becomes u ? e / e0 : e, a conditional division), nor one whose other arm is computed only for
// it (the computation sinks into a branch). So each select is stored, and the arithmetic that
// uses it runs in the next pass, on values the compiler cannot see.
template <int B, typename T>
inline void metric_steps(T* __restrict te, T* __restrict tr, T* __restrict tp, T* __restrict ts, T* __restrict tc,
                         T* __restrict t1, const T* __restrict tq, const T* __restrict tf, T tol, T k, T never) {
    alignas(64) T use[B], den[B], q[B], fac[B], scaled[B], inc[B];
#pragma GCC ivdep
    for (int s = 0; s < B; s++) {
        const bool u = (te[s] > tf[s]) & (std::fabs(tq[s]) <= std::numeric_limits<T>::max());
        use[s] = u ? T(1) : T(0);
        den[s] = u ? te[s] : T(1);
    }
#pragma GCC ivdep
    for (int s = 0; s < B; s++) q[s] = tq[s] / den[s];
#pragma GCC ivdep
    for (int s = 0; s < B; s++) {
        const T ratio = use[s] != T(0) ? q[s] : T(0);
        tr[s] = ratio > tr[s] ? ratio : tr[s];  // ratios are never NaN
        fac[s] = ratio > T(0) ? ratio : T(1);  // ratio is 0 where unused
    }
#pragma GCC ivdep
    for (int s = 0; s < B; s++) {
        const T p = tp[s] * fac[s];
        tp[s] = p;
        scaled[s] = p * big_scale<T>();
    }
    const T tiny = T(1) / big_scale<T>(), next = k + T(1);
#pragma GCC ivdep
    for (int s = 0; s < B; s++) {
        const bool small = tp[s] < tiny;
        tp[s] = small ? scaled[s] : tp[s];
        inc[s] = small ? T(1) : T(0);
        t1[s] = ((t1[s] == never) & (tq[s] <= tol)) ? next : t1[s];
    }
#pragma GCC ivdep
    for (int s = 0; s < B; s++) {
        ts[s] = ts[s] + inc[s];
        tc[s] = tc[s] + use[s];
        te[s] = tq[s];
    }
}

template <int M, typename T>
inline T weighted_norm(const T* w, const T* a, const T* b) {  // |w (a - b)| as _norm_soa sums it
    T d = w[0] * (a[0] - b[0]);
    T acc = d * d;
    #pragma GCC unroll 8
    for (int i = 1; i < M; i++) {
        d = w[i] * (a[i] - b[i]);
        acc = acc + d * d;
    }
    return std::sqrt(acc);
}

template <typename Mech, typename T>
struct Contract {
    static constexpr int M = Mech::M;
    typename Mech::template Consts<T> k;
    const T* table;
    int64_t tables;
    const int32_t* idx;
    T w[M];
    T alpha, tol;
    int64_t iters;

    inline const T* jinv_of(int64_t s) const { return table + (tables > 1 ? int64_t(idx[s]) * M * M : 0); }

    // One sample with the exact residual (the rare samples the vector path cannot take).
    void one(const T* L, const T* xt, T* v, const T* J, T floor, T& e, T& rmax, T& prod, T& rescales, T& count,
             T& first, T* resn) const {
        T r[M];
        for (int64_t it = 0; it < iters; it++) {
            Mech::residual_exact(k, L, v, r);
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) {
                T acc = J[M * i] * r[0];
                #pragma GCC unroll 8
                for (int j = 1; j < M; j++) acc += J[M * i + j] * r[j];
                v[i] = v[i] + alpha * acc;
            }
            const T e_next = weighted_norm<M>(w, v, xt);
            metric_steps<1>(&e, &rmax, &prod, &rescales, &count, &first, &e_next, &floor, tol, static_cast<T>(it),
                            static_cast<T>(iters + 1));
        }
        Mech::residual_exact(k, L, v, r);
        T a = std::fabs(r[0]);
        #pragma GCC unroll 8
        for (int i = 1; i < M; i++) a = nan_max(a, std::fabs(r[i]));
        *resn = a;
    }

    // A block of count_ samples (at most BLOCK): samples rows[0 .. count_) of the batch, or
    // start .. start + count_ where rows is null. SHARED: they share the inverse Jacobian J0,
    // which the vector loop reads as constants; otherwise each lane loads its sample's row
    // (the same arithmetic, so the same bits). Padded by repeating the block's last sample; a
    // sample's arithmetic depends on nothing else.
    template <bool SHARED>
    void block(int64_t n, const int64_t* rows, int64_t start, int count_, const T* J0, const T* lm, const T* xt,
               const T* xi, const T* floor, T* e0, T* en, T* rmax, T* prod, int32_t* rescales, int32_t* count,
               int32_t* first, T* resn) const {
        constexpr int B = BLOCK;
        alignas(64) T tl[M][B], tv[M][B], tx[M][B];
        alignas(64) T te[B], tr[B], tp[B], tf[B], tn[B], tq[B];
        alignas(64) T tc[B], ts[B], t1[B];  // integer counters, exact in T: one vector width
        alignas(64) int32_t tb[B];  // int32_t, not uint8_t: see Run::pass
        alignas(64) int64_t at[B];  // the batch index of each lane
        alignas(64) T tj[SHARED ? 1 : M * M][SHARED ? 1 : B];
        for (int s = 0; s < B; s++) {
            const int u = s < count_ ? s : count_ - 1;
            at[s] = rows ? rows[u] : start + u;
        }
        if (!SHARED)
            for (int s = 0; s < B; s++) {
                const T* J = jinv_of(at[s]);
                for (int i = 0; i < M * M; i++) tj[i][s] = J[i];
            }
        const T never = static_cast<T>(iters + 1);
        for (int i = 0; i < M; i++)
            for (int s = 0; s < B; s++)
                tl[i][s] = lm[i * n + at[s]], tv[i][s] = xi[i * n + at[s]], tx[i][s] = xt[i * n + at[s]];
        for (int s = 0; s < B; s++) tf[s] = floor[at[s]];
#pragma GCC ivdep
        for (int s = 0; s < B; s++) {
            T v[M], x[M];
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) v[i] = tv[i][s], x[i] = tx[i][s];
            const T e = weighted_norm<M>(w, v, x);
            te[s] = e, tr[s] = T(0), tp[s] = T(1), tc[s] = T(0), ts[s] = T(0);
            t1[s] = e <= tol ? T(0) : never;
            tb[s] = Mech::exceptional(v);
        }
        for (int s = 0; s < count_; s++) e0[at[s]] = te[s];
        for (int64_t it = 0; it < iters; it++) {
#pragma GCC ivdep
            for (int s = 0; s < B; s++) {
                T L[M], v[M], r[M], x[M];
                #pragma GCC unroll 8
                for (int i = 0; i < M; i++) L[i] = tl[i][s], v[i] = tv[i][s], x[i] = tx[i][s];
                Mech::residual(k, L, v, r);
                #pragma GCC unroll 8
                for (int i = 0; i < M; i++) {
                    T acc = (SHARED ? J0[M * i] : tj[M * i][s]) * r[0];
                    #pragma GCC unroll 8
                    for (int j = 1; j < M; j++) acc += (SHARED ? J0[M * i + j] : tj[M * i + j][s]) * r[j];
                    v[i] = v[i] + alpha * acc;
                    tv[i][s] = v[i];
                }
                tb[s] |= Mech::exceptional(v);
                tq[s] = weighted_norm<M>(w, v, x);
            }
            metric_steps<B>(te, tr, tp, ts, tc, t1, tq, tf, tol, static_cast<T>(it), never);
        }
#pragma GCC ivdep
        for (int s = 0; s < B; s++) {
            T L[M], v[M], r[M];
            #pragma GCC unroll 8
            for (int i = 0; i < M; i++) L[i] = tl[i][s], v[i] = tv[i][s];
            Mech::residual(k, L, v, r);
            T a = std::fabs(r[0]);
            #pragma GCC unroll 8
            for (int i = 1; i < M; i++) a = nan_max(a, std::fabs(r[i]));
            tn[s] = a;
        }
        for (int s = 0; s < count_; s++) {
            if (tb[s]) {  // rare: again with the exact residual
                T L[M], v[M], x[M];
                for (int i = 0; i < M; i++) L[i] = tl[i][s], x[i] = tx[i][s], v[i] = xi[i * n + at[s]];
                te[s] = weighted_norm<M>(w, v, x), tr[s] = T(0), tp[s] = T(1), ts[s] = T(0), tc[s] = T(0);
                t1[s] = te[s] <= tol ? T(0) : never;
                one(L, x, v, SHARED ? J0 : jinv_of(at[s]), tf[s], te[s], tr[s], tp[s], ts[s], tc[s], t1[s], &tn[s]);
            }
            const int64_t o = at[s];
            en[o] = te[s], rmax[o] = tr[s], prod[o] = tp[s];
            rescales[o] = static_cast<int32_t>(ts[s]), count[o] = static_cast<int32_t>(tc[s]);
            first[o] = static_cast<int32_t>(t1[s]), resn[o] = tn[s];
        }
    }
};

template <typename Mech, ffi::DataType DT>
ffi::Error contract(ffi::Buffer<DT> params, ffi::Buffer<DT> table, ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> alpha,
                    ffi::Buffer<DT> tol, ffi::Buffer<DT> weights, ffi::Buffer<DT> lm, ffi::Buffer<DT> xt,
                    ffi::Buffer<DT> xi, ffi::Buffer<DT> floor, ffi::ResultBuffer<DT> e0, ffi::ResultBuffer<DT> en,
                    ffi::ResultBuffer<DT> rmax, ffi::ResultBuffer<DT> prod, ffi::ResultBuffer<ffi::S32> rescales,
                    ffi::ResultBuffer<ffi::S32> count, ffi::ResultBuffer<ffi::S32> first, ffi::ResultBuffer<DT> resn,
                    int64_t iters, int64_t parallel) {
    using T = ffi::NativeType<DT>;
    constexpr int M = Mech::M;
    if (params.element_count() != Mech::P) return ffi::Error::InvalidArgument("wrong number of mechanism constants");
    const auto tdims = table.dimensions();
    if (tdims.size() != 3 || tdims[1] != M || tdims[2] != M || tdims[0] < 1)
        return ffi::Error::InvalidArgument("table must be (T, m, m) with T >= 1");
    const auto dims = lm.dimensions();
    if (dims.size() != 2 || dims[0] != M || xt.element_count() != lm.element_count() ||
        xi.element_count() != lm.element_count())
        return ffi::Error::InvalidArgument("lm, xt and xi must be (m, n)");
    const int64_t n = dims[1];
    if (idx.element_count() != n || floor.element_count() != n || weights.element_count() != M)
        return ffi::Error::InvalidArgument("idx and floor must be (n,), weights (m,)");
    if (iters < 0 || iters > (int64_t(1) << 24)) return ffi::Error::InvalidArgument("iters must be 0 .. 2^24");
    if (n == 0) return ffi::Error::Success();
    Contract<Mech, T> c;
    Mech::constants(params.typed_data(), c.k);
    c.table = table.typed_data(), c.tables = tdims[0], c.idx = idx.typed_data();
    for (int i = 0; i < M; i++) c.w[i] = weights.typed_data()[i];
    c.alpha = alpha.typed_data()[0], c.tol = tol.typed_data()[0], c.iters = iters;
    const int32_t* ix = idx.typed_data();
    for (int64_t s = 0; c.tables > 1 && s < n; s++)
        if (ix[s] < 0 || ix[s] >= c.tables) return ffi::Error::InvalidArgument("idx out of the table's range");
    // With several inverse Jacobians the samples are sorted by their row (a stable counting
    // sort) and cut into blocks in that order: a block whose samples share one row reads it as
    // constants, a block that spans rows (few samples per row, as with one row per sample)
    // loads each lane's. Both give the same bits.
    std::vector<int64_t> order;
    if (c.tables > 1) {
        std::vector<int64_t> next(c.tables + 1, 0);
        for (int64_t s = 0; s < n; s++) next[ix[s] + 1]++;
        for (int64_t t = 0; t < c.tables; t++) next[t + 1] += next[t];
        order.resize(n);
        for (int64_t s = 0; s < n; s++) order[next[ix[s]]++] = s;
    }
    const int64_t* rows = c.tables > 1 ? order.data() : nullptr;
    const int64_t nblocks = (n + BLOCK - 1) / BLOCK;
#pragma omp parallel for schedule(dynamic, 8) if (parallel && nblocks > 16)
    for (int64_t b = 0; b < nblocks; b++) {
        const int64_t begin = b * BLOCK;
        const int cnt = static_cast<int>(std::min<int64_t>(BLOCK, n - begin));
        const int64_t row0 = rows ? ix[rows[begin]] : 0;
        const bool shared = !rows || ix[rows[begin + cnt - 1]] == row0;  // sorted: first == last
        auto f = shared ? &Contract<Mech, T>::template block<true> : &Contract<Mech, T>::template block<false>;
        (c.*f)(n, rows ? rows + begin : nullptr, begin, cnt, c.table + row0 * M * M, lm.typed_data(),
               xt.typed_data(), xi.typed_data(), floor.typed_data(), e0->typed_data(), en->typed_data(),
               rmax->typed_data(), prod->typed_data(), rescales->typed_data(), count->typed_data(),
               first->typed_data(), resn->typed_data());
    }
    return ffi::Error::Success();
}

// --- the delta's feasibility test ---------------------------------------------------------
//
// Delta.closed_form's test (hapjax/mechanisms/_delta.py), one sample at a time in the same
// operations: the three spheres of radius l_f about the shifted elbows
// c_i = R(phi_i) (R_b - R_e + l_a cos q_i, 0, -l_a sin q_i) meet (discriminant to round-off),
// every arm reaches the root nearest the reference elbow-out, and the root is finite; or the
// centres are (nearly) collinear. Only undecided samples are tested (the status table reads
// no other), so the scalar libm calls cost little.

template <typename T>
bool delta_feasible(const T* p, const T* ref, const T* q) {
    const T k0 = p[0] - p[1], la = p[2], lf = p[3];
    const T eps = std::numeric_limits<T>::epsilon();
    const T C[3] = {T(Delta::COS[0]), T(Delta::COS[1]), T(Delta::COS[2])};
    const T S[3] = {T(Delta::SIN[0]), T(Delta::SIN[1]), T(Delta::SIN[2])};
    T ct[3], st[3], c[3][3];
    for (int i = 0; i < 3; i++) {
        ct[i] = std::cos(q[i]), st[i] = std::sin(q[i]);
        const T u = k0 + la * ct[i], w = -la * st[i];
        c[i][0] = i ? C[i] * u : u, c[i][1] = i ? S[i] * u : T(0), c[i][2] = w;
    }
    T a[3], b[3];
    for (int k = 0; k < 3; k++) a[k] = c[0][k] - c[2][k], b[k] = c[1][k] - c[2][k];
    auto dot = [](const T* x, const T* y) { return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]; };
    auto cross = [](const T* x, const T* y, T* z) {
        z[0] = x[1] * y[2] - x[2] * y[1], z[1] = x[2] * y[0] - x[0] * y[2], z[2] = x[0] * y[1] - x[1] * y[0];
    };
    T n[3];
    cross(a, b, n);
    const T aa = dot(a, a), bb = dot(b, b), nn = dot(n, n);
    const T e3 = T(1e3) * eps;
    const bool degenerate = nn <= e3 * e3 * aa * bb;
    const T nn_safe = degenerate ? T(1) : nn;
    T v[3], m[3], oc[3], o[3];
    for (int k = 0; k < 3; k++) v[k] = aa * b[k] - bb * a[k];
    cross(v, n, m);
    for (int k = 0; k < 3; k++) oc[k] = m[k] / (T(2) * nn_safe), o[k] = c[2][k] + oc[k];
    const T r2 = lf * lf, circ2 = dot(oc, oc), z2 = r2 - circ2;
    bool ok = z2 >= -T(256) * eps * (r2 + circ2);
    const T Z = z2 > 0 ? std::sqrt(z2) : T(0);
    const T scale = Z / std::sqrt(nn_safe);
    const T d[3] = {ref[0] - o[0], ref[1] - o[1], ref[2] - o[2]};
    const T side_dot = dot(d, n);
    const T side = side_dot < 0 ? T(-1) : side_dot >= 0 ? T(1) : std::numeric_limits<T>::quiet_NaN();
    T x[3];
    for (int k = 0; k < 3; k++) x[k] = o[k] + side * scale * n[k];
    for (int i = 0; i < 3; i++) {
        const T px = i ? C[i] * x[0] + S[i] * x[1] : x[0], pz = x[2];
        const T dx = k0 + la * ct[i] - px, dz = -la * st[i] - pz;
        const T dg = -la * (st[i] * dx + ct[i] * dz);
        const T sigma = pz <= 0 ? T(1) : T(-1);
        ok = ok && sigma * dg <= T(1e3) * eps * la * lf;
    }
    for (int k = 0; k < 3; k++) ok = ok && std::isfinite(x[k]);
    return ok || degenerate;
}

// The feasibility handlers: params, reference (m,), lm (n, m), undecided (n,) in; ok (n,) out,
// the test where a sample is undecided and 1 elsewhere.
template <typename Mech, ffi::DataType DT, bool (*TEST)(const ffi::NativeType<DT>*, const ffi::NativeType<DT>*,
                                                       const ffi::NativeType<DT>*)>
ffi::Error feasibility(ffi::Buffer<DT> params, ffi::Buffer<DT> reference, ffi::Buffer<DT> lm,
                       ffi::Buffer<ffi::U8> undecided, ffi::ResultBuffer<ffi::U8> ok) {
    using T = ffi::NativeType<DT>;
    constexpr int M = Mech::M;
    if (params.element_count() != Mech::P) return ffi::Error::InvalidArgument("wrong number of mechanism constants");
    if (reference.element_count() != M) return ffi::Error::InvalidArgument("reference must be (m,)");
    const auto dims = lm.dimensions();
    if (dims.size() != 2 || dims[1] != M || undecided.element_count() != dims[0])
        return ffi::Error::InvalidArgument("lm must be (n, m) and undecided (n,)");
    const int64_t n = dims[0];
    const T* p = params.typed_data();
    const T* r = reference.typed_data();
    const T* q = lm.typed_data();
    const uint8_t* u = undecided.typed_data();
    uint8_t* out = ok->typed_data();
#pragma omp parallel for schedule(dynamic, 4096) if (n > 65536)
    for (int64_t s = 0; s < n; s++) out[s] = u[s] ? static_cast<uint8_t>(TEST(p, r, q + M * s)) : uint8_t(1);
    return ffi::Error::Success();
}

// --- the stylus's feasibility test --------------------------------------------------------
//
// Geometry.feasible's test (hapjax/mechanisms/_stylus.py, trilaterate_rows), one sample at a
// time in the same operations and order: q from the spheres about c_4, c_5, c_6 (radii
// L_3 .. L_5), then p from those about c_2, c_3 and q (radii L_1, L_2, L_0), each root nearest
// the reference; feasible when both discriminants reach zero to round-off and every length is
// positive, or when either trilateration is degenerate (collinear centres).
// The compiler may fuse a multiply-add that JAX rounds twice, so a sample within round-off
// of a threshold could be answered otherwise; the tests' samples are answered alike.

template <typename T>
struct Trilateration {
    T point[3];
    bool ok, degenerate;
};

template <typename T>
Trilateration<T> trilaterate(const T* c1, const T* c2, const T* c3, T r1, T r2, T r3, const T* ref) {
    const T eps = std::numeric_limits<T>::epsilon();
    auto dot = [](const T* a, const T* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; };
    auto unit = [&](const T* v, T* u) {  // u = v / |v| (0 where |v| = 0); returns |v|
        const T s = dot(v, v);
        const T n = s > 0 ? std::sqrt(s) : T(0);
        const T safe = n > 0 ? n : T(1);
        for (int k = 0; k < 3; k++) u[k] = v[k] / safe;
        return n;
    };
    T v[3], ex[3], ey[3], ez[3], w[3];
    for (int k = 0; k < 3; k++) v[k] = c2[k] - c1[k];
    const T d = unit(v, ex);
    T v3[3];
    for (int k = 0; k < 3; k++) v3[k] = c3[k] - c1[k];
    const T i = dot(ex, v3);
    for (int k = 0; k < 3; k++) w[k] = v3[k] - i * ex[k];
    const T j = unit(w, ey);
    ez[0] = ex[1] * ey[2] - ex[2] * ey[1], ez[1] = ex[2] * ey[0] - ex[0] * ey[2], ez[2] = ex[0] * ey[1] - ex[1] * ey[0];
    const T e3 = T(1e3) * eps;
    Trilateration<T> out;
    out.degenerate = (d <= eps * (r1 + r2)) | (std::fabs(j) <= e3 * nan_max(d, std::fabs(i)));
    const T ds = out.degenerate ? T(1) : d, js = out.degenerate ? T(1) : j;
    const T X = (r1 * r1 - r2 * r2 + ds * ds) / (T(2) * ds);
    const T Y = (r1 * r1 - r3 * r3 + i * i + js * js) / (T(2) * js) - i * X / js;
    const T z2 = r1 * r1 - X * X - Y * Y;
    out.ok = z2 >= -T(256) * eps * (r1 * r1 + ds * ds + i * i + js * js);
    const T Z = z2 > 0 ? std::sqrt(z2) : T(0);
    T base[3], dr[3];
    for (int k = 0; k < 3; k++) base[k] = c1[k] + X * ex[k] + Y * ey[k], dr[k] = ref[k] - base[k];
    const T sd = dot(dr, ez);  // jnp.sign, with 0 -> 1 (NaN stays NaN)
    const T side = sd > 0 ? T(1) : sd < 0 ? T(-1) : sd == 0 ? T(1) : sd;
    for (int k = 0; k < 3; k++) out.point[k] = base[k] + side * Z * ez[k];
    return out;
}

template <typename T>
bool stylus_feasible(const T* c, const T* ref, const T* L) {
    const Trilateration<T> q = trilaterate(c + 6, c + 9, c + 12, L[3], L[4], L[5], ref + 3);
    const Trilateration<T> p = trilaterate(c, c + 3, q.point, L[1], L[2], L[0], ref);
    bool positive = true;
    for (int i = 0; i < 6; i++) positive = positive & (L[i] > 0);
    return (q.ok & p.ok & positive) | q.degenerate | p.degenerate;
}

// --- the top right singular vector of small matrices --------------------------------------
//
// v with |E v| = sigma_max(E), for a batch of (k, k) matrices E (k <= 8): the eigenvector of
// the largest eigenvalue of S = E^T E by the cyclic Jacobi method, vectorised across the
// samples of a block. Each rotation in the plane (p, q) zeroes s_pq with
//   theta = (s_qq - s_pp) / (2 s_pq), t = sign(theta) / (|theta| + sqrt(theta^2 + 1)),
//   c = 1 / sqrt(t^2 + 1), s = t c,
// and SWEEPS sweeps over the k (k - 1) / 2 planes reach round-off for k <= 8 (the method
// converges quadratically). NaN entries give NaN vectors.

constexpr int EIG_BLOCK = 64;
constexpr int SWEEPS = 6;

template <int K, typename T>
void top_vector_block(int64_t n, int64_t start, const T* e, T* out) {
    constexpr int B = EIG_BLOCK;
    alignas(64) T S[K][K][B];
    alignas(64) T V[K][K][B];
    alignas(64) T cs[B], sn[B], tt[B];
    const int count = n - start < B ? static_cast<int>(n - start) : B;
    for (int s = 0; s < B; s++) {
        const T* E = e + (start + (s < count ? s : count - 1)) * K * K;  // pad with the last sample
        for (int i = 0; i < K; i++)
            for (int j = 0; j < K; j++) {
                T acc = E[i] * E[j];
                for (int r = 1; r < K; r++) acc += E[K * r + i] * E[K * r + j];
                S[i][j][s] = acc;
                V[i][j][s] = i == j ? T(1) : T(0);
            }
    }
    for (int sweep = 0; sweep < SWEEPS; sweep++)
        for (int p = 0; p < K - 1; p++)
            for (int q = p + 1; q < K; q++) {
                // In passes, so that they vectorise (see metric_steps): the selects are stored.
#pragma GCC ivdep
                for (int s = 0; s < B; s++) cs[s] = S[p][q][s] != 0 ? S[p][q][s] : T(1);
#pragma GCC ivdep
                for (int s = 0; s < B; s++) {
                    const T theta = (S[q][q][s] - S[p][p][s]) / (T(2) * cs[s]);
                    tt[s] = (theta >= 0 ? T(1) : T(-1)) / (std::fabs(theta) + std::sqrt(theta * theta + T(1)));
                }
#pragma GCC ivdep
                for (int s = 0; s < B; s++) tt[s] = S[p][q][s] != 0 ? tt[s] : T(0);
#pragma GCC ivdep
                for (int s = 0; s < B; s++) {
                    const T c = T(1) / std::sqrt(tt[s] * tt[s] + T(1));
                    cs[s] = c, sn[s] = tt[s] * c;
                }
                for (int r = 0; r < K; r++) {
                    if (r == p || r == q) continue;
#pragma GCC ivdep
                    for (int s = 0; s < B; s++) {
                        const T arp = S[r][p][s], arq = S[r][q][s];
                        S[r][p][s] = S[p][r][s] = cs[s] * arp - sn[s] * arq;
                        S[r][q][s] = S[q][r][s] = sn[s] * arp + cs[s] * arq;
                    }
                }
#pragma GCC ivdep
                for (int s = 0; s < B; s++) {
                    const T apq = S[p][q][s];
                    S[p][p][s] -= tt[s] * apq;
                    S[q][q][s] += tt[s] * apq;
                    S[p][q][s] = S[q][p][s] = T(0);
                }
                for (int r = 0; r < K; r++) {
#pragma GCC ivdep
                    for (int s = 0; s < B; s++) {
                        const T vrp = V[r][p][s], vrq = V[r][q][s];
                        V[r][p][s] = cs[s] * vrp - sn[s] * vrq;
                        V[r][q][s] = sn[s] * vrp + cs[s] * vrq;
                    }
                }
            }
    for (int s = 0; s < count; s++) {
        int best = 0;
        for (int j = 1; j < K; j++)
            if (S[j][j][s] > S[best][best][s]) best = j;
        bool nan = false;
        for (int j = 0; j < K; j++) nan = nan || S[j][j][s] != S[j][j][s];
        for (int r = 0; r < K; r++) out[(start + s) * K + r] = nan ? std::numeric_limits<T>::quiet_NaN() : V[r][best][s];
    }
}

template <int K, typename T>
void top_vectors(int64_t n, const T* e, T* out) {
    const int64_t nblocks = (n + EIG_BLOCK - 1) / EIG_BLOCK;
#pragma omp parallel for schedule(dynamic, 16) if (nblocks > 64)
    for (int64_t b = 0; b < nblocks; b++) top_vector_block<K, T>(n, b * EIG_BLOCK, e, out);
}

template <ffi::DataType DT>
ffi::Error top_vector(ffi::Buffer<DT> e, ffi::ResultBuffer<DT> v) {
    using T = ffi::NativeType<DT>;
    const auto dims = e.dimensions();
    if (dims.size() < 2 || dims[dims.size() - 1] != dims[dims.size() - 2])
        return ffi::Error::InvalidArgument("e must be (..., k, k)");
    const int64_t k = dims[dims.size() - 1];
    const int64_t n = k ? static_cast<int64_t>(e.element_count()) / (k * k) : 0;
    if (n == 0) return ffi::Error::Success();
    const T* in = e.typed_data();
    T* out = v->typed_data();
    advise_huge(out, v->size_bytes());
    switch (k) {
        case 2: top_vectors<2>(n, in, out); break;
        case 3: top_vectors<3>(n, in, out); break;
        case 4: top_vectors<4>(n, in, out); break;
        case 5: top_vectors<5>(n, in, out); break;
        case 6: top_vectors<6>(n, in, out); break;
        case 7: top_vectors<7>(n, in, out); break;
        case 8: top_vectors<8>(n, in, out); break;
        default: return ffi::Error::InvalidArgument("k must be 2 .. 8");
    }
    return ffi::Error::Success();
}

// --- the error matrix E = I - J0^-1 J(x) ---------------------------------------------------
//
// For Jacobians jx (n, k, k) and a table of inverse nominal Jacobians (T, k, k) with each
// sample's row idx (n,) (read only when T > 1): E = I - table[idx] jx. Each entry's sum runs
// over j = 0 .. k-1 in order and without fused multiply-adds, as XLA's batched dot on the CPU
// sums it, so that E equals jnp.eye(k) - table[idx] @ jx bit for bit (tests/test_native.py).

#if defined(__clang__)
#define HAPJAX_NO_CONTRACT
#else
#define HAPJAX_NO_CONTRACT __attribute__((optimize("fp-contract=off")))
#endif

template <int K, typename T>
HAPJAX_NO_CONTRACT void error_block(int64_t start, int64_t stop, const T* table, int64_t tables, const int32_t* idx,
                                    const T* jx, T* out) {
#if defined(__clang__)
#pragma clang fp contract(off)
#endif
    for (int64_t s = start; s < stop; s++) {
        const T* A = table + (tables > 1 ? int64_t(idx[s]) * K * K : 0);
        const T* J = jx + s * K * K;
        T* E = out + s * K * K;
        for (int i = 0; i < K; i++)
            for (int j = 0; j < K; j++) {
                T acc = A[i * K] * J[j];
                for (int r = 1; r < K; r++) acc = acc + A[i * K + r] * J[r * K + j];
                E[i * K + j] = (i == j ? T(1) : T(0)) - acc;
            }
    }
}

template <int K, typename T>
void error_matrices(int64_t n, const T* table, int64_t tables, const int32_t* idx, const T* jx, T* out) {
    constexpr int64_t B = 256;
    const int64_t nblocks = (n + B - 1) / B;
#pragma omp parallel for schedule(static) if (nblocks > 64)
    for (int64_t b = 0; b < nblocks; b++)
        error_block<K, T>(b * B, b * B + B < n ? b * B + B : n, table, tables, idx, jx, out);
}

template <ffi::DataType DT>
ffi::Error error_matrix(ffi::Buffer<DT> table, ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> jx,
                        ffi::ResultBuffer<DT> e) {
    using T = ffi::NativeType<DT>;
    const auto tdims = table.dimensions(), dims = jx.dimensions();
    if (tdims.size() != 3 || tdims[1] != tdims[2] || tdims[0] < 1)
        return ffi::Error::InvalidArgument("table must be (T, k, k) with T >= 1");
    const int64_t k = tdims[1];
    if (dims.size() < 2 || dims[dims.size() - 1] != k || dims[dims.size() - 2] != k)
        return ffi::Error::InvalidArgument("jx must be (..., k, k) with the table's k");
    const int64_t n = static_cast<int64_t>(jx.element_count()) / (k * k);
    if (static_cast<int64_t>(idx.element_count()) != n) return ffi::Error::InvalidArgument("idx must hold one row per matrix");
    const int32_t* ix = idx.typed_data();
    for (int64_t s = 0; tdims[0] > 1 && s < n; s++)
        if (ix[s] < 0 || ix[s] >= tdims[0]) return ffi::Error::InvalidArgument("idx out of the table's range");
    if (n == 0) return ffi::Error::Success();
    const T *tb = table.typed_data(), *in = jx.typed_data();
    T* out = e->typed_data();
    switch (k) {
        case 2: error_matrices<2>(n, tb, tdims[0], ix, in, out); break;
        case 3: error_matrices<3>(n, tb, tdims[0], ix, in, out); break;
        case 4: error_matrices<4>(n, tb, tdims[0], ix, in, out); break;
        case 5: error_matrices<5>(n, tb, tdims[0], ix, in, out); break;
        case 6: error_matrices<6>(n, tb, tdims[0], ix, in, out); break;
        case 7: error_matrices<7>(n, tb, tdims[0], ix, in, out); break;
        case 8: error_matrices<8>(n, tb, tdims[0], ix, in, out); break;
        default: return ffi::Error::InvalidArgument("k must be 2 .. 8");
    }
    return ffi::Error::Success();
}

}  // namespace

#define HAPJAX_HANDLER(name, Mech, DT)                                                     \
    XLA_FFI_DEFINE_HANDLER_SYMBOL(name, (solve<Mech, DT>),                                 \
                                  ffi::Ffi::Bind()                                         \
                                      .Arg<ffi::Buffer<DT>>()   /* params */               \
                                      .Arg<ffi::Buffer<DT>>()   /* jinv */                 \
                                      .Arg<ffi::Buffer<DT>>()   /* alpha */                \
                                      .Arg<ffi::Buffer<DT>>()   /* lm */                   \
                                      .Arg<ffi::Buffer<DT>>()   /* x0 */                   \
                                      .Ret<ffi::Buffer<DT>>()   /* x */                    \
                                      .Ret<ffi::Buffer<DT>>()   /* res0 */                 \
                                      .Ret<ffi::Buffer<DT>>()   /* resn */                 \
                                      .Ret<ffi::Buffer<ffi::U8>>() /* flags */             \
                                      .Attr<int64_t>("iters"));

HAPJAX_HANDLER(hapjax_fk_stylus_f32, Stylus, ffi::F32)
HAPJAX_HANDLER(hapjax_fk_stylus_f64, Stylus, ffi::F64)
HAPJAX_HANDLER(hapjax_fk_gough_stewart_f32, GoughStewart, ffi::F32)
HAPJAX_HANDLER(hapjax_fk_gough_stewart_f64, GoughStewart, ffi::F64)
HAPJAX_HANDLER(hapjax_fk_delta_f32, Delta, ffi::F32)
HAPJAX_HANDLER(hapjax_fk_delta_f64, Delta, ffi::F64)

#define HAPJAX_CONTRACT(name, Mech, DT)                                                    \
    XLA_FFI_DEFINE_HANDLER_SYMBOL(name, (contract<Mech, DT>),                              \
                                  ffi::Ffi::Bind()                                         \
                                      .Arg<ffi::Buffer<DT>>()   /* params */               \
                                      .Arg<ffi::Buffer<DT>>()   /* table */                \
                                      .Arg<ffi::Buffer<ffi::S32>>() /* idx */              \
                                      .Arg<ffi::Buffer<DT>>()   /* alpha */                \
                                      .Arg<ffi::Buffer<DT>>()   /* tol */                  \
                                      .Arg<ffi::Buffer<DT>>()   /* weights */              \
                                      .Arg<ffi::Buffer<DT>>()   /* lm */                   \
                                      .Arg<ffi::Buffer<DT>>()   /* xt */                   \
                                      .Arg<ffi::Buffer<DT>>()   /* xi */                   \
                                      .Arg<ffi::Buffer<DT>>()   /* floor */                \
                                      .Ret<ffi::Buffer<DT>>()   /* e0 */                   \
                                      .Ret<ffi::Buffer<DT>>()   /* en */                   \
                                      .Ret<ffi::Buffer<DT>>()   /* rmax */                 \
                                      .Ret<ffi::Buffer<DT>>()   /* prod */                 \
                                      .Ret<ffi::Buffer<ffi::S32>>() /* rescales */         \
                                      .Ret<ffi::Buffer<ffi::S32>>() /* count */            \
                                      .Ret<ffi::Buffer<ffi::S32>>() /* first */            \
                                      .Ret<ffi::Buffer<DT>>()   /* resn */                 \
                                      .Attr<int64_t>("iters")                              \
                                      .Attr<int64_t>("parallel"));

HAPJAX_CONTRACT(hapjax_contract_stylus_f32, Stylus, ffi::F32)
HAPJAX_CONTRACT(hapjax_contract_stylus_f64, Stylus, ffi::F64)
HAPJAX_CONTRACT(hapjax_contract_gough_stewart_f32, GoughStewart, ffi::F32)
HAPJAX_CONTRACT(hapjax_contract_gough_stewart_f64, GoughStewart, ffi::F64)
HAPJAX_CONTRACT(hapjax_contract_delta_f32, Delta, ffi::F32)
HAPJAX_CONTRACT(hapjax_contract_delta_f64, Delta, ffi::F64)

#define HAPJAX_FEASIBLE(name, Mech, DT, TEST)                                              \
    XLA_FFI_DEFINE_HANDLER_SYMBOL(name, (feasibility<Mech, DT, TEST>),                      \
                                  ffi::Ffi::Bind()                                         \
                                      .Arg<ffi::Buffer<DT>>()   /* params */               \
                                      .Arg<ffi::Buffer<DT>>()   /* reference */            \
                                      .Arg<ffi::Buffer<DT>>()   /* lm */                   \
                                      .Arg<ffi::Buffer<ffi::U8>>() /* undecided */         \
                                      .Ret<ffi::Buffer<ffi::U8>>() /* ok */);

HAPJAX_FEASIBLE(hapjax_feasible_delta_f32, Delta, ffi::F32, delta_feasible<float>)
HAPJAX_FEASIBLE(hapjax_feasible_delta_f64, Delta, ffi::F64, delta_feasible<double>)
HAPJAX_FEASIBLE(hapjax_feasible_stylus_f32, Stylus, ffi::F32, stylus_feasible<float>)
HAPJAX_FEASIBLE(hapjax_feasible_stylus_f64, Stylus, ffi::F64, stylus_feasible<double>)

XLA_FFI_DEFINE_HANDLER_SYMBOL(hapjax_top_vector_f32, top_vector<ffi::F32>,
                              ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::F32>>().Ret<ffi::Buffer<ffi::F32>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(hapjax_top_vector_f64, top_vector<ffi::F64>,
                              ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F64>>());

#define HAPJAX_ERROR(name, DT)                                                             \
    XLA_FFI_DEFINE_HANDLER_SYMBOL(name, error_matrix<DT>,                                  \
                                  ffi::Ffi::Bind()                                         \
                                      .Arg<ffi::Buffer<DT>>()   /* table */                \
                                      .Arg<ffi::Buffer<ffi::S32>>() /* idx */              \
                                      .Arg<ffi::Buffer<DT>>()   /* jx */                   \
                                      .Ret<ffi::Buffer<DT>>()   /* e */);

HAPJAX_ERROR(hapjax_error_matrix_f32, ffi::F32)
HAPJAX_ERROR(hapjax_error_matrix_f64, ffi::F64)

// The compiler, its flags and the thread count, for the benchmarks' records.
extern "C" const char* hapjax_native_info() {
    return HAPJAX_VECTOR_ATAN2 ? "compiler: " __VERSION__ "; flags: " HAPJAX_NATIVE_FLAGS "; atan2: libmvec"
                               : "compiler: " __VERSION__ "; flags: " HAPJAX_NATIVE_FLAGS "; atan2: libm";
}

extern "C" int hapjax_native_threads() {
#ifdef _OPENMP
    return omp_get_max_threads();
#else
    return 1;
#endif
}
