// Maths for SIMD lane loops: exp_fast (an inline exp), glibc's libmvec SIMD variants of libm
// functions declared for gcc's vectoriser, and the lane-loop spellings of sin and cos
// (dpges::vmath).
//
// <math.h> declares the SIMD variants only under -ffast-math, which we avoid (it drops NaN/inf
// semantics).  Declaring them here lets gcc vectorise `omp simd` loops that call exp, log,
// log1p, sin and cos (libmvec is linked through libm's AS_NEEDED).  The vector variants round
// differently from the scalar libm (<= 4 ulp), so a loop must run every element through the
// same code (fixed-length lane loops, no scalar tail) for results not to depend on N or on the
// thread count.
//
// sin and cos go through aliases (dpges_vsin = the symbol sin, ...): gcc merges std::sin(x) and
// std::cos(x) of one argument into a single sincos call, which it cannot vectorise, and the whole
// loop then stays scalar.  The aliases are declared `const` (as libm's builtins are under
// -fno-math-errno): a call that may write memory cannot be if-converted, which also keeps the
// loop scalar.  libmvec came with glibc 2.22 and its log1p with 2.35: before 2.35 vmath::log1p
// is computed from log (Kahan's log(u) x / (u - 1), u = 1 + x, a few ulp), because one scalar
// call would keep the whole loop scalar.  Define DPGES_NO_LIBMVEC to build without libmvec
// (every loop calling these functions is then scalar; results change in the last bits).
#pragma once
#include <cmath>
#include <cstdint>
#include <cstring>

#include "dpges_common.h"

// (__GLIBC_PREREQ is only defined with glibc: tested in a nested #if)
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__GLIBC__) && \
    !defined(__CUDACC__) && !defined(DPGES_NO_LIBMVEC)
#if __GLIBC_PREREQ(2, 22)
#define DPGES_LIBMVEC 1
#endif
#endif
#if defined(DPGES_LIBMVEC)
extern "C" {
__attribute__((simd("notinbranch"))) float expf(float) noexcept;
__attribute__((simd("notinbranch"))) double exp(double) noexcept;
__attribute__((simd("notinbranch"))) float logf(float) noexcept;
__attribute__((simd("notinbranch"))) double log(double) noexcept;
#if __GLIBC_PREREQ(2, 35)
#define DPGES_LIBMVEC_LOG1P 1
__attribute__((simd("notinbranch"))) float log1pf(float) noexcept;
__attribute__((simd("notinbranch"))) double log1p(double) noexcept;
#endif
__attribute__((simd("notinbranch"), const)) float dpges_vsinf(float) noexcept __asm__("sinf");
__attribute__((simd("notinbranch"), const)) double dpges_vsin(double) noexcept __asm__("sin");
__attribute__((simd("notinbranch"), const)) float dpges_vcosf(float) noexcept __asm__("cosf");
__attribute__((simd("notinbranch"), const)) double dpges_vcos(double) noexcept __asm__("cos");
}
#endif

namespace dpges {

/// t rounded to the nearest integer, ties to even (|t| < 2^22 float, 2^51 double).  x86-64
/// without SSE4.1 (DPGES_NO_NATIVE builds) has no vector round instruction, and gcc leaves every
/// loop that calls nearbyint scalar; adding and subtracting 1.5 * 2^23 (2^52) rounds the same
/// way in the default rounding mode.  Those targets have no FMA either, so the add cannot be
/// contracted with a product before it: both spellings give the same result.
template <typename T>
DPGES_HD T round_even(T t) {
#if defined(__x86_64__) && !defined(__SSE4_1__) && !defined(__CUDACC__)
    constexpr T magic = sizeof(T) == 4 ? T(12582912.0f) : T(6755399441055744.0);  // 1.5 * 2^23, 1.5 * 2^52
    return (t + magic) - magic;
#else
    return std::nearbyint(t);
#endif
}

/// exp(x), inline, so that SIMD lane loops need no library call (a vector-libm call spills
/// every live register; this halved the splat backward here).  x = n ln2 + r with
/// n = round(x / ln2), |r| <= ln2/2, ln2 split Cody-Waite style (n ln2_hi is exact); exp(r) by
/// its Taylor series (degree 7 for float: remainder r^8/8! < 6e-9; degree 13 for double:
/// r^14/14! < 5e-18, both below half an ulp); times 2^n built in the exponent bits.  x is
/// clamped to [-87, 88] (float) / [-708, 709] (double): no overflow; below the clamp the exact
/// result is denormal or 0, and every caller compares it with 1/255 anyway.  Max error measured
/// against std::exp: see tests/test_kernels_cpp.py::test_exp_fast_accuracy.
DPGES_HD float exp_fast(float x) {
    x = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
    const float n = round_even(x * 1.44269504088896341f);
    const float r = (x - n * 0.693359375f) + n * 2.12194440054690583e-4f;  // ln2 = hi - lo
    float p = 1.0f / 5040.0f;
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const int32_t bits = (int32_t(n) + 127) << 23;
    float s;
    std::memcpy(&s, &bits, sizeof s);
    return p * s;
}

DPGES_HD double exp_fast(double x) {
    x = x < -708.0 ? -708.0 : (x > 709.0 ? 709.0 : x);
    const double n = round_even(x * 1.4426950408889634074);
    const double r = (x - n * 6.93147180369123816490e-01) - n * 1.90821492927058770002e-10;
    double p = 1.0 / 6227020800.0;  // 1/13!
    p = p * r + 1.0 / 479001600.0;
    p = p * r + 1.0 / 39916800.0;
    p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0;
    p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    const int64_t bits = (int64_t(n) + 1023) << 52;
    double s;
    std::memcpy(&s, &bits, sizeof s);
    return p * s;
}

/// Sum of the N lanes v[0..N) (N a power of two) in type A, as a fixed pairwise tree
/// (v0 + v_{N/2}, ...): the same order on every call, and vectorisable.  A sequential sum of
/// floats cannot be reordered by the compiler (no -ffast-math), so it costs N dependent adds;
/// the per-(tile, primitive) gradient reductions of the rasterizers spent more there than in
/// their lane maths.
template <typename A, int N, typename T>
DPGES_HD A lane_sum(const T* v) {
    static_assert(N >= 1 && (N & (N - 1)) == 0, "lane_sum: N must be a power of two");
    A s[N];
    for (int i = 0; i < N; ++i) s[i] = A(v[i]);
    for (int w = N / 2; w >= 1; w /= 2)
        for (int i = 0; i < w; ++i) s[i] += s[i + w];
    return s[0];
}

namespace vmath {
#if defined(DPGES_LIBMVEC)
inline float sin(float x) { return dpges_vsinf(x); }
inline double sin(double x) { return dpges_vsin(x); }
inline float cos(float x) { return dpges_vcosf(x); }
inline double cos(double x) { return dpges_vcos(x); }
#else
template <typename T>
inline T sin(T x) { return std::sin(x); }
template <typename T>
inline T cos(T x) { return std::cos(x); }
#endif
#if defined(DPGES_LIBMVEC) && !defined(DPGES_LIBMVEC_LOG1P)
template <typename T>
inline T log1p(T x) {
    const T u = T(1) + x;
    return u == T(1) ? x : std::log(u) * x / (u - T(1));
}
#else
template <typename T>
inline T log1p(T x) { return std::log1p(x); }
#endif
}  // namespace vmath
}  // namespace dpges
