// Vector math shared by mdd's CPU kernels: AVX-512 and AVX2 exp, bfloat16 loads and stores, ISA
// dispatch, and a guard that flushes denormals while a kernel runs.

#pragma once

#include <c10/util/BFloat16.h>

#include <cstdint>

#if defined(__x86_64__) || defined(_M_X64)
#include <immintrin.h>
#define MDD_X86 1
#endif

namespace mdd_simd {

// A build for a CPU without AVX-512 leaves its paths out (MDD_WITH_AVX512=0): they are most of
// the compile time, and such a CPU could never run them.
#ifndef MDD_WITH_AVX512
#define MDD_WITH_AVX512 1
#endif
constexpr bool kWithAvx512 = MDD_WITH_AVX512;

#ifdef MDD_X86
#define MDD_AVX512 __attribute__((target("avx512f,avx512bw,avx512dq")))
#define MDD_AVX512_BF16 __attribute__((target("avx512f,avx512bw,avx512dq,avx512bf16")))

// exp(-u) = 2^n exp(r), n = round(-u / ln 2), r = -u - n ln 2 (ln 2 in two parts), |r| <= ln(2) / 2,
// exp(r) by Taylor to r^6, within 2e-7 relative on |r| <= 0.35, evaluated in Estrin's scheme (a
// short dependency chain). The constants are shared by the AVX-512 and AVX2 versions.
namespace exp_consts {
constexpr float kLog2e = 1.44269504088896341f, kLn2Hi = 0.693359375f, kLn2Lo = -2.12194440e-4f;
constexpr float kC2 = 0.5f, kC3 = 1.0f / 6, kC4 = 1.0f / 24, kC5 = 1.0f / 120, kC6 = 1.0f / 720;
}  // namespace exp_consts

// -u is clamped at 88 so that 1 + exp(-u) stays finite; below -88 the result is 0 (scalef).
MDD_AVX512 inline __m512 exp_neg_avx512(__m512 u) {
  using namespace exp_consts;
  __m512 v = _mm512_min_ps(_mm512_sub_ps(_mm512_setzero_ps(), u), _mm512_set1_ps(88.0f));
  __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(v, _mm512_set1_ps(kLog2e)), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(kLn2Hi), v);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(kLn2Lo), r);
  __m512 r2 = _mm512_mul_ps(r, r);
  __m512 p01 = _mm512_add_ps(_mm512_set1_ps(1.0f), r);
  __m512 p23 = _mm512_fmadd_ps(_mm512_set1_ps(kC3), r, _mm512_set1_ps(kC2));
  __m512 p45 = _mm512_fmadd_ps(_mm512_set1_ps(kC5), r, _mm512_set1_ps(kC4));
  __m512 p46 = _mm512_fmadd_ps(_mm512_set1_ps(kC6), r2, p45);
  __m512 p = _mm512_fmadd_ps(_mm512_fmadd_ps(p46, r2, p23), r2, p01);
  return _mm512_scalef_ps(p, n);
}

MDD_AVX512 inline __m512 load_bf16(const c10::BFloat16* p) {
  __m256i h = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(p));
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
}

// Round to nearest even, NaN to a quiet NaN (c10::BFloat16's rounding); with AVX512-BF16 one instruction.
template <bool kBF16Unit>
MDD_AVX512 inline void store_bf16(c10::BFloat16* p, __m512 v);

template <>
MDD_AVX512 inline void store_bf16<false>(c10::BFloat16* p, __m512 v) {
  __m512i bits = _mm512_castps_si512(v);
  __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(bits, 16), _mm512_set1_epi32(1));
  __m512i rounded = _mm512_srli_epi32(_mm512_add_epi32(bits, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF))), 16);
  __mmask16 nan = _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q);
  rounded = _mm512_mask_mov_epi32(rounded, nan, _mm512_set1_epi32(0x7FC0));
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), _mm512_cvtepi32_epi16(rounded));
}

template <>
MDD_AVX512_BF16 inline void store_bf16<true>(c10::BFloat16* p, __m512 v) {
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), (__m256i)_mm512_cvtneps_pbh(v));
}

MDD_AVX512 inline __m512 load(const float* p) { return _mm512_loadu_ps(p); }
MDD_AVX512 inline __m512 load(const c10::BFloat16* p) { return load_bf16(p); }

template <bool kBF16Unit>
MDD_AVX512 inline void store(float* p, __m512 v) { _mm512_storeu_ps(p, v); }
template <bool kBF16Unit>
MDD_AVX512_BF16 inline void store(c10::BFloat16* p, __m512 v) { store_bf16<kBF16Unit>(p, v); }

// The same exp(-u) on 8 lanes for CPUs with AVX2 and FMA but no AVX-512 (AMD Zen 1-3, Intel
// before Skylake-SP). Without scalef, 2^n is built in the exponent field, so -u is clamped to
// [-87, 88] (n within [-126, 127]): below -87 the result is about 1.6e-38 instead of 0, which
// callers that need an exact 0 (masked keys) mask away.
#define MDD_AVX2 __attribute__((target("avx2,fma")))

MDD_AVX2 inline __m256 exp_neg_avx2(__m256 u) {
  using namespace exp_consts;
  __m256 v = _mm256_max_ps(_mm256_min_ps(_mm256_sub_ps(_mm256_setzero_ps(), u), _mm256_set1_ps(88.0f)),
                           _mm256_set1_ps(-87.0f));
  __m256 n = _mm256_round_ps(_mm256_mul_ps(v, _mm256_set1_ps(kLog2e)), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(kLn2Hi), v);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(kLn2Lo), r);
  __m256 r2 = _mm256_mul_ps(r, r);
  __m256 p01 = _mm256_add_ps(_mm256_set1_ps(1.0f), r);
  __m256 p23 = _mm256_fmadd_ps(_mm256_set1_ps(kC3), r, _mm256_set1_ps(kC2));
  __m256 p45 = _mm256_fmadd_ps(_mm256_set1_ps(kC5), r, _mm256_set1_ps(kC4));
  __m256 p46 = _mm256_fmadd_ps(_mm256_set1_ps(kC6), r2, p45);
  __m256 p = _mm256_fmadd_ps(_mm256_fmadd_ps(p46, r2, p23), r2, p01);
  __m256i two_n = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(p, _mm256_castsi256_ps(two_n));
}

MDD_AVX2 inline __m256 load8(const float* p) { return _mm256_loadu_ps(p); }

MDD_AVX2 inline __m256 load8(const c10::BFloat16* p) {
  __m128i h = _mm_loadu_si128(reinterpret_cast<const __m128i*>(p));
  return _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(h), 16));
}

MDD_AVX2 inline void store8(float* p, __m256 v) { _mm256_storeu_ps(p, v); }

// Round to nearest even, NaN to a quiet NaN, as store_bf16<false>.
MDD_AVX2 inline void store8(c10::BFloat16* p, __m256 v) {
  __m256i bits = _mm256_castps_si256(v);
  __m256i lsb = _mm256_and_si256(_mm256_srli_epi32(bits, 16), _mm256_set1_epi32(1));
  __m256i rounded = _mm256_srli_epi32(_mm256_add_epi32(bits, _mm256_add_epi32(lsb, _mm256_set1_epi32(0x7FFF))), 16);
  __m256i nan = _mm256_castps_si256(_mm256_cmp_ps(v, v, _CMP_UNORD_Q));
  rounded = _mm256_blendv_epi8(rounded, _mm256_set1_epi32(0x7FC0), nan);
  __m256i packed = _mm256_permute4x64_epi64(_mm256_packus_epi32(rounded, rounded), 0x08);  // lanes 0, 2
  _mm_storeu_si128(reinterpret_cast<__m128i*>(p), _mm256_castsi256_si128(packed));
}

MDD_AVX2 inline float reduce_max8(__m256 v) {
  __m128 m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  m = _mm_max_ps(m, _mm_movehl_ps(m, m));
  return _mm_cvtss_f32(_mm_max_ss(m, _mm_movehdup_ps(m)));
}

MDD_AVX2 inline float reduce_add8(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}

enum class Isa { kScalar, kAvx2, kAvx512, kAvx512Bf16 };

inline Isa isa() {
  static const Isa best = [] {
    if (kWithAvx512 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
        __builtin_cpu_supports("avx512dq"))
      return __builtin_cpu_supports("avx512bf16") ? Isa::kAvx512Bf16 : Isa::kAvx512;
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return Isa::kAvx2;
    return Isa::kScalar;
  }();
  return best;
}
#endif

#ifdef MDD_X86
// Flush-to-zero and denormals-are-zero on this thread while a kernel's range runs. exp's tails
// (and GELU's 1 / (1 + e^88) and the products after it) are denormal, and each vector holding one
// takes a microcode assist: GELU inputs of standard deviation 6-16 ran 10-20x slower. Flushed,
// those values are 0 instead of below 1.2e-38 (bf16 keeps fp32's exponent range, so they would
// have been stored as they were).
class FlushDenormals {
 public:
  FlushDenormals() : saved_(_mm_getcsr()) { _mm_setcsr(saved_ | 0x8040u); }
  ~FlushDenormals() { _mm_setcsr(saved_); }
  FlushDenormals(const FlushDenormals&) = delete;
  FlushDenormals& operator=(const FlushDenormals&) = delete;

 private:
  unsigned saved_;
};
#else
struct FlushDenormals {};
#endif

}  // namespace mdd_simd
