// The per-(plan, head) kernels of attention.cpp (see there), without any ATen header.

#pragma once

#include <c10/util/BFloat16.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

#if defined(__x86_64__) && defined(__linux__)
#include <cpuid.h>
#include <sys/syscall.h>
#include <unistd.h>
#define MDD_LINUX_X86 1
#endif

#include "simd.h"

namespace mdd_attention {

struct Shape {
  int64_t n, d, dh;  // tokens, model width, head width
  float scale;
};

using HeadFn = void (*)(const void*, void*, const Shape&, int64_t, float*, float*, float*);  // scratch: kt, vf, p

// The vector path for a shape, or null; each dtype's paths are instantiated in their own translation
// unit (attention_f32.cpp, attention_bf16.cpp), so that the build compiles them in parallel.
HeadFn pick_float(const Shape& sh);
HeadFn pick_bf16(const Shape& sh);

}  // namespace mdd_attention

// Internal to each translation unit that includes it: only what a unit uses is instantiated there.
namespace {

using namespace mdd_simd;
using mdd_attention::HeadFn;
using mdd_attention::Shape;

// Any token count and head width, any CPU.
template <typename T>
void head_scalar(const T* qkv, T* out, const Shape& sh, int64_t h, float* s) {
  const int64_t row = 3 * sh.d;
  for (int64_t i = 0; i < sh.n; ++i) {
    const T* q = qkv + i * row + h * sh.dh;
    float m = -std::numeric_limits<float>::infinity();
    for (int64_t j = 0; j < sh.n; ++j) {
      const T* k = qkv + j * row + sh.d + h * sh.dh;
      float acc = 0.0f;
      for (int64_t c = 0; c < sh.dh; ++c) acc += static_cast<float>(q[c]) * static_cast<float>(k[c]);
      s[j] = acc * sh.scale;
      m = std::max(m, s[j]);
    }
    float sum = 0.0f;
    for (int64_t j = 0; j < sh.n; ++j) sum += (s[j] = std::exp(s[j] - m));
    for (int64_t c = 0; c < sh.dh; ++c) {
      float acc = 0.0f;
      for (int64_t j = 0; j < sh.n; ++j) acc += s[j] * static_cast<float>(qkv[j * row + 2 * sh.d + h * sh.dh + c]);
      out[i * sh.d + h * sh.dh + c] = static_cast<T>(acc / sum);
    }
  }
}

#ifdef MDD_X86
// One row's softmax numerators in place: s (16 NV scores, valid where the last vector's `tail`
// mask is set) becomes exp(s - max), zero past the last key; returns 1 / their sum, broadcast.
template <int NV>
MDD_AVX512 inline __m512 softmax_numerators(__m512 (&s)[NV], __mmask16 tail) {
  __m512 top = _mm512_mask_mov_ps(_mm512_set1_ps(-std::numeric_limits<float>::infinity()), tail, s[NV - 1]);
  for (int w = 0; w + 1 < NV; ++w) top = _mm512_max_ps(top, s[w]);
  const __m512 m = _mm512_set1_ps(_mm512_reduce_max_ps(top));
  __m512 sum = _mm512_setzero_ps();
  for (int w = 0; w < NV; ++w) {
    const bool last = w + 1 == NV;
    s[w] = exp_neg_avx512(_mm512_sub_ps(m, last ? _mm512_mask_mov_ps(m, tail, s[w]) : s[w]));
    if (last) s[w] = _mm512_maskz_mov_ps(tail, s[w]);
    sum = _mm512_add_ps(sum, s[w]);
  }
  return _mm512_set1_ps(1.0f / _mm512_reduce_add_ps(sum));
}

// acc[r] += sum over c < count of a[r * a_stride + c] * b[c * b_stride ..+ 16 W]: R rows of
// broadcast-times-row FMAs, the shape of both of a head's products (q k^T, then p v).
template <int R, int W>
MDD_AVX512 inline void rank1_updates(__m512 (&acc)[R][W], const float* a, int64_t a_stride, const float* b,
                                     int64_t b_stride, int64_t count) {
  for (int r = 0; r < R; ++r)
    for (int w = 0; w < W; ++w) acc[r][w] = _mm512_setzero_ps();
  for (int64_t c = 0; c < count; ++c) {
    __m512 row[W];
    for (int w = 0; w < W; ++w) row[w] = _mm512_loadu_ps(b + c * b_stride + 16 * w);
    for (int r = 0; r < R; ++r) {
      const __m512 ac = _mm512_set1_ps(a[r * a_stride + c]);
      for (int w = 0; w < W; ++w) acc[r][w] = _mm512_fmadd_ps(ac, row[w], acc[r][w]);
    }
  }
}

// One (plan, head) with NV vectors of 16 keys (n <= 16 NV) and DV vectors of 16 channels (dh = 16 DV),
// R query rows at a time, so that R x NV score and R x DV output accumulators hide the FMA latency.
// Scratch: kt (dh x 16 NV: the keys transposed, zero-padded), vf (n x dh: the values in fp32), and
// p (R rows of kW: the scaled queries, then the rows' softmax numerators).
#define MDD_HEAD(TARGET, UNIT, SUFFIX)                                                                          \
  template <int NV, int DV, int R, typename T>                                                                  \
  TARGET void rows_##SUFFIX(const T* qkv, T* out, const Shape& sh, int64_t h, int64_t i0, const float* kt,       \
                            const float* vf, float* p) {                                                        \
    constexpr int64_t kNP = 16 * NV, kDh = 16 * DV, kW = kNP > kDh ? kNP : kDh;                                 \
    const int64_t row = 3 * sh.d;                                                                               \
    const __mmask16 tail = sh.n % 16 == 0 ? __mmask16(0xFFFF) : __mmask16((1u << (sh.n % 16)) - 1);             \
    for (int r = 0; r < R; ++r)                                                                                 \
      for (int u = 0; u < DV; ++u)                                                                              \
        _mm512_storeu_ps(p + r * kW + 16 * u,                                                                   \
                         _mm512_mul_ps(load(qkv + (i0 + r) * row + h * kDh + 16 * u), _mm512_set1_ps(sh.scale))); \
    __m512 s[R][NV];                                                                                            \
    rank1_updates<R, NV>(s, p, kW, kt, kNP, kDh);                                                               \
    __m512 inv[R];                                                                                              \
    for (int r = 0; r < R; ++r) {                                                                               \
      inv[r] = softmax_numerators<NV>(s[r], tail);                                                              \
      for (int w = 0; w < NV; ++w) _mm512_storeu_ps(p + r * kW + 16 * w, s[r][w]);                              \
    }                                                                                                           \
    __m512 acc[R][DV];                                                                                          \
    rank1_updates<R, DV>(acc, p, kW, vf, kDh, sh.n);                                                            \
    for (int r = 0; r < R; ++r)                                                                                 \
      for (int u = 0; u < DV; ++u)                                                                              \
        store<UNIT>(out + (i0 + r) * sh.d + h * kDh + 16 * u, _mm512_mul_ps(acc[r][u], inv[r]));                \
  }                                                                                                             \
  template <int NV, int DV, typename T>                                                                         \
  TARGET void head_##SUFFIX(const T* qkv, T* out, const Shape& sh, int64_t h, float* kt, float* vf, float* p) {   \
    constexpr int64_t kNP = 16 * NV, kDh = 16 * DV;                                                             \
    constexpr int kRows = DV >= 8 ? 2 : 4;                                                                      \
    const int64_t n = sh.n, row = 3 * sh.d;                                                                     \
    alignas(64) float lane[16];                                                                                 \
    for (int64_t c = 0; c < kDh; ++c)                                                                           \
      for (int64_t j = n; j < kNP; ++j) kt[c * kNP + j] = 0.0f;                                                 \
    for (int64_t j = 0; j < n; ++j) {                                                                           \
      const T* k = qkv + j * row + sh.d + h * kDh;                                                              \
      const T* v = qkv + j * row + 2 * sh.d + h * kDh;                                                          \
      for (int u = 0; u < DV; ++u) {                                                                            \
        _mm512_store_ps(lane, load(k + 16 * u));                                                                \
        for (int l = 0; l < 16; ++l) kt[(16 * u + l) * kNP + j] = lane[l];                                     \
        _mm512_storeu_ps(vf + j * kDh + 16 * u, load(v + 16 * u));                                             \
      }                                                                                                         \
    }                                                                                                           \
    int64_t i = 0;                                                                                              \
    for (; i + kRows <= n; i += kRows) rows_##SUFFIX<NV, DV, kRows>(qkv, out, sh, h, i, kt, vf, p);             \
    for (; i < n; ++i) rows_##SUFFIX<NV, DV, 1>(qkv, out, sh, h, i, kt, vf, p);                                 \
  }
MDD_HEAD(MDD_AVX512, false, avx512)
MDD_HEAD(MDD_AVX512_BF16, true, avx512bf16)
#undef MDD_HEAD

// AVX2 + FMA (no AVX-512): the fp32 path on 8 lanes and 16 registers. NV vectors of 8 keys, DV of
// 8 channels; R query rows at a time with R x NV score accumulators, and the second product in
// chunks of CW output vectors, so that no more than 8 accumulators are live (with their operands
// that fills the 16 registers, and 8 independent FMAs cover the FMA latency).
template <int R, int W>
MDD_AVX2 __attribute__((always_inline)) inline void rank1_updates_avx2(__m256 (&acc)[R][W], const float* a, int64_t a_stride, const float* b,
                                        int64_t b_stride, int64_t count) {
  for (int r = 0; r < R; ++r)
    for (int w = 0; w < W; ++w) acc[r][w] = _mm256_setzero_ps();
  for (int64_t c = 0; c < count; ++c) {
    __m256 ac[R];
#pragma GCC unroll 8
    for (int r = 0; r < R; ++r) ac[r] = _mm256_broadcast_ss(a + r * a_stride + c);
#pragma GCC unroll 16
    for (int w = 0; w < W; ++w) {
      const __m256 row = _mm256_loadu_ps(b + c * b_stride + 8 * w);
#pragma GCC unroll 8
      for (int r = 0; r < R; ++r) acc[r][w] = _mm256_fmadd_ps(ac[r], row, acc[r][w]);
    }
  }
}

// b[l][c] <- b[c][l]: the 8 x 8 transpose in registers (unpack pairs, then quads, then 128-bit halves).
MDD_AVX2 __attribute__((always_inline)) inline void transpose8x8(__m256 (&b)[8]) {
  __m256 t[8], q[8];
  for (int i = 0; i < 4; ++i) {
    t[2 * i] = _mm256_unpacklo_ps(b[2 * i], b[2 * i + 1]);
    t[2 * i + 1] = _mm256_unpackhi_ps(b[2 * i], b[2 * i + 1]);
  }
  for (int i = 0; i < 2; ++i) {
    q[4 * i] = _mm256_shuffle_ps(t[4 * i], t[4 * i + 2], 0x44);
    q[4 * i + 1] = _mm256_shuffle_ps(t[4 * i], t[4 * i + 2], 0xEE);
    q[4 * i + 2] = _mm256_shuffle_ps(t[4 * i + 1], t[4 * i + 3], 0x44);
    q[4 * i + 3] = _mm256_shuffle_ps(t[4 * i + 1], t[4 * i + 3], 0xEE);
  }
  for (int i = 0; i < 4; ++i) {
    b[i] = _mm256_permute2f128_ps(q[i], q[i + 4], 0x20);
    b[i + 4] = _mm256_permute2f128_ps(q[i], q[i + 4], 0x31);
  }
}

// As softmax_numerators: `valid` marks the last vector's real keys (all lanes of the others are).
template <int NV>
MDD_AVX2 __attribute__((always_inline)) inline float softmax_numerators_avx2(__m256 (&s)[NV], __m256 valid) {
  const __m256 ninf = _mm256_set1_ps(-std::numeric_limits<float>::infinity());
  s[NV - 1] = _mm256_blendv_ps(ninf, s[NV - 1], valid);
  __m256 top = s[NV - 1];
  for (int w = 0; w + 1 < NV; ++w) top = _mm256_max_ps(top, s[w]);
  const __m256 m = _mm256_set1_ps(reduce_max8(top));
  __m256 sum = _mm256_setzero_ps();
  for (int w = 0; w < NV; ++w) {
    s[w] = exp_neg_avx2(_mm256_sub_ps(m, s[w]));
    if (w + 1 == NV) s[w] = _mm256_and_ps(s[w], valid);
    sum = _mm256_add_ps(sum, s[w]);
  }
  return 1.0f / reduce_add8(sum);
}

template <int NV, int DV, int R, typename T>
MDD_AVX2 void rows_avx2(const T* qkv, T* out, const Shape& sh, int64_t h, int64_t i0, const float* kt,
                        const float* vf, float* p) {
  constexpr int64_t kNP = 8 * NV, kDh = 8 * DV, kW = kNP > kDh ? kNP : kDh;
  constexpr int CW = DV * R <= 8 ? DV : 8 / R;
  static_assert(DV % CW == 0, "channel chunks tile the head");
  const int64_t row = 3 * sh.d;
  const int tail = sh.n % 8 == 0 ? 8 : static_cast<int>(sh.n % 8);
  const __m256 valid = _mm256_cmp_ps(_mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_ps(static_cast<float>(tail)), _CMP_LT_OQ);
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < DV; ++u)
      _mm256_storeu_ps(p + r * kW + 8 * u, _mm256_mul_ps(load8(qkv + (i0 + r) * row + h * kDh + 8 * u), _mm256_set1_ps(sh.scale)));
  float inv[R];
  {
    __m256 s[R][NV];
    rank1_updates_avx2<R, NV>(s, p, kW, kt, kNP, kDh);
    for (int r = 0; r < R; ++r) {
      inv[r] = softmax_numerators_avx2<NV>(s[r], valid);
      for (int w = 0; w < NV; ++w) _mm256_storeu_ps(p + r * kW + 8 * w, s[r][w]);
    }
  }
  for (int u0 = 0; u0 < DV; u0 += CW) {
    __m256 acc[R][CW];
    rank1_updates_avx2<R, CW>(acc, p, kW, vf + 8 * u0, kDh, sh.n);
    for (int r = 0; r < R; ++r)
      for (int u = 0; u < CW; ++u)
        store8(out + (i0 + r) * sh.d + h * kDh + 8 * (u0 + u), _mm256_mul_ps(acc[r][u], _mm256_set1_ps(inv[r])));
  }
}

// Scratch as head_avx512's, at 8-key granularity: kt (dh x 8 NV), vf (n x dh), p (R rows of kW).
template <int NV, int DV, typename T>
MDD_AVX2 void head_avx2(const T* qkv, T* out, const Shape& sh, int64_t h, float* kt, float* vf, float* p) {
  constexpr int64_t kNP = 8 * NV, kDh = 8 * DV;
  constexpr int kRows = NV >= 4 ? (NV >= 8 ? 1 : 2) : 4;
  const int64_t n = sh.n, row = 3 * sh.d;
  for (int64_t j0 = 0; j0 < kNP; j0 += 8)  // 8 keys x 8 channels at a time, zero rows past the last key
    for (int u = 0; u < DV; ++u) {
      __m256 block[8];
      for (int l = 0; l < 8; ++l)
        block[l] = j0 + l < n ? load8(qkv + (j0 + l) * row + sh.d + h * kDh + 8 * u) : _mm256_setzero_ps();
      transpose8x8(block);
      for (int l = 0; l < 8; ++l) _mm256_storeu_ps(kt + (8 * u + l) * kNP + j0, block[l]);
    }
  for (int64_t j = 0; j < n; ++j)
    for (int u = 0; u < DV; ++u) _mm256_storeu_ps(vf + j * kDh + 8 * u, load8(qkv + j * row + 2 * sh.d + h * kDh + 8 * u));
  int64_t i = 0;
  for (; i + kRows <= n; i += kRows) rows_avx2<NV, DV, kRows>(qkv, out, sh, h, i, kt, vf, p);
  for (; i < n; ++i) rows_avx2<NV, DV, 1>(qkv, out, sh, h, i, kt, vf, p);
}

// bfloat16 inputs on CPUs with AVX512-BF16: the same task with pairwise bf16 dot products
// (vdpbf16ps, fp32 accumulation), half the multiply-adds of the fp32 path. Both products pair up
// along their reduction: q k^T over channel pairs, against the keys' channel pairs transposed
// (kp: dh/2 x 16 NV dwords, gathered); p v over key pairs, against the values' rows interleaved
// two by two (vp: ceil(n/2) x dh dwords). The softmax numerators are rounded to bf16 for the
// second product (pb), as inductor's path rounds the probabilities; the scale and the 1/sum stay fp32.
inline int32_t dword(const c10::BFloat16* p) {
  int32_t v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

template <int NV, int DV, int R>
MDD_AVX512_BF16 void rows_dp(const c10::BFloat16* qkv, c10::BFloat16* out, const Shape& sh, int64_t h, int64_t i0,
                             const int32_t* kp, const int32_t* vp, c10::BFloat16* pb) {
  constexpr int64_t kNP = 16 * NV, kDh = 16 * DV;
  const int64_t row = 3 * sh.d;
  const __mmask16 tail = sh.n % 16 == 0 ? __mmask16(0xFFFF) : __mmask16((1u << (sh.n % 16)) - 1);
  __m512 s[R][NV];
  for (int r = 0; r < R; ++r)
    for (int w = 0; w < NV; ++w) s[r][w] = _mm512_setzero_ps();
  for (int64_t c2 = 0; c2 < kDh / 2; ++c2) {
    __m512bh k[NV];
    for (int w = 0; w < NV; ++w) k[w] = (__m512bh)_mm512_loadu_si512(kp + c2 * kNP + 16 * w);
    for (int r = 0; r < R; ++r) {
      const __m512bh q = (__m512bh)_mm512_set1_epi32(dword(qkv + (i0 + r) * row + h * kDh + 2 * c2));
      for (int w = 0; w < NV; ++w) s[r][w] = _mm512_dpbf16_ps(s[r][w], q, k[w]);
    }
  }
  const __m512 scale = _mm512_set1_ps(sh.scale);
  __m512 inv[R];
  for (int r = 0; r < R; ++r) {
    for (int w = 0; w < NV; ++w) s[r][w] = _mm512_mul_ps(s[r][w], scale);
    inv[r] = softmax_numerators<NV>(s[r], tail);
    for (int w = 0; w < NV; ++w) store<true>(pb + r * kNP + 16 * w, s[r][w]);
  }
  __m512 acc[R][DV];
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < DV; ++u) acc[r][u] = _mm512_setzero_ps();
  for (int64_t j2 = 0; j2 < (sh.n + 1) / 2; ++j2) {
    __m512bh v[DV];
    for (int u = 0; u < DV; ++u) v[u] = (__m512bh)_mm512_loadu_si512(vp + j2 * kDh + 16 * u);
    for (int r = 0; r < R; ++r) {
      const __m512bh p = (__m512bh)_mm512_set1_epi32(dword(pb + r * kNP + 2 * j2));
      for (int u = 0; u < DV; ++u) acc[r][u] = _mm512_dpbf16_ps(acc[r][u], p, v[u]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < DV; ++u) store<true>(out + (i0 + r) * sh.d + h * kDh + 16 * u, _mm512_mul_ps(acc[r][u], inv[r]));
}

// kp[c2][j] = key j's channels (2 c2, 2 c2 + 1), zero past the last key; vp[j2][c] = channel c of
// value rows 2 j2 (low half) and 2 j2 + 1 (high half, zero past the last key).
template <int NV, int DV>
MDD_AVX512_BF16 void pack_dp(const c10::BFloat16* qkv, const Shape& sh, int64_t h, int32_t* kp, int32_t* vp) {
  constexpr int64_t kNP = 16 * NV, kDh = 16 * DV;
  const int64_t n = sh.n, row = 3 * sh.d;
  const int32_t* keys = reinterpret_cast<const int32_t*>(qkv + sh.d + h * kDh);  // read only by gathers
  for (int w = 0; w < NV; ++w) {
    const __m512i j = _mm512_add_epi32(_mm512_set1_epi32(16 * w),
                                       _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15));
    const __mmask16 valid = _mm512_cmplt_epi32_mask(j, _mm512_set1_epi32(static_cast<int32_t>(n)));
    const __m512i at = _mm512_mullo_epi32(j, _mm512_set1_epi32(static_cast<int32_t>(row / 2)));
    for (int64_t c2 = 0; c2 < kDh / 2; ++c2)
      _mm512_storeu_si512(kp + c2 * kNP + 16 * w,
                          _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), valid, at, keys + c2, 4));
  }
  for (int64_t j2 = 0; j2 < (n + 1) / 2; ++j2) {
    const c10::BFloat16* v0 = qkv + 2 * j2 * row + 2 * sh.d + h * kDh;
    for (int u = 0; u < DV; ++u) {
      __m512i lo = _mm512_cvtepu16_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(v0 + 16 * u)));
      __m512i hi = 2 * j2 + 1 < n
                       ? _mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256(
                                               reinterpret_cast<const __m256i*>(v0 + row + 16 * u))), 16)
                       : _mm512_setzero_si512();
      _mm512_storeu_si512(vp + j2 * kDh + 16 * u, _mm512_or_si512(lo, hi));
    }
  }
}

template <int NV, int DV>
MDD_AVX512_BF16 void head_dp(const c10::BFloat16* qkv, c10::BFloat16* out, const Shape& sh, int64_t h,
                             int32_t* kp, int32_t* vp, c10::BFloat16* pb) {
  constexpr int kRows = DV >= 8 ? 2 : 4;
  pack_dp<NV, DV>(qkv, sh, h, kp, vp);
  int64_t i = 0;
  for (; i + kRows <= sh.n; i += kRows) rows_dp<NV, DV, kRows>(qkv, out, sh, h, i, kp, vp, pb);
  for (; i < sh.n; ++i) rows_dp<NV, DV, 1>(qkv, out, sh, h, i, kp, vp, pb);
}

// With AMX (n a multiple of 32, dh of 32): both products on the tile unit, one 16 x 16 fp32 tile
// (tmm0) at a time from a 16 x 32 bf16 tile (tmm1) and a 16-pair x 16 tile (tmm2) in the layouts
// above; the softmax between them on the vector unit, as in rows_dp.
#define MDD_AMX __attribute__((target("avx512f,avx512bw,avx512dq,avx512bf16,amx-tile,amx-bf16")))

bool amx_usable() {
#ifndef MDD_LINUX_X86
  return false;
#else
  static const bool ok = [] {
    unsigned a = 0, b = 0, c = 0, d = 0;
    if (!__get_cpuid_count(7, 0, &a, &b, &c, &d) || !((d >> 22) & 1) || !((d >> 24) & 1)) return false;
    return syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XFEATURE_XTILEDATA */) == 0;
  }();
  return ok;
#endif
}

struct alignas(64) TileConfig {
  uint8_t palette = 1, start_row = 0, reserved[14] = {};
  uint16_t colsb[16] = {64, 64, 64};
  uint8_t rows[16] = {16, 16, 16};
};

// c (16 x 16 fp32, row stride ldc) = a (16 rows of bf16, stride lda) times b (pairs of rows as
// dwords, stride ldb), over `steps` steps of 32 along the reduction.
MDD_AMX inline void tile_product(const c10::BFloat16* a, int64_t lda, const int32_t* b, int64_t ldb, int steps,
                                 float* c, int64_t ldc) {
  _tile_zero(0);
  for (int k = 0; k < steps; ++k) {
    _tile_loadd(1, a + 32 * k, lda * 2);
    _tile_loadd(2, b + 16 * k * ldb, ldb * 4);
    _tile_dpbf16ps(0, 1, 2);
  }
  _tile_stored(0, c, ldc * 4);
}

template <int NV, int DV>
MDD_AMX void head_amx(const c10::BFloat16* qkv, c10::BFloat16* out, const Shape& sh, int64_t h,
                      int32_t* kp, int32_t* vp, c10::BFloat16* pb, float* sf) {
  static_assert(NV % 2 == 0 && DV % 2 == 0, "AMX steps are 32 keys and 32 channels");
  constexpr int64_t kN = 16 * NV, kDh = 16 * DV;
  const int64_t row = 3 * sh.d;
  pack_dp<NV, DV>(qkv, sh, h, kp, vp);
  const TileConfig cfg;
  _tile_loadconfig(&cfg);
  const c10::BFloat16* q = qkv + h * kDh;
  for (int qb = 0; qb < NV; ++qb)
    for (int kb = 0; kb < NV; ++kb)
      tile_product(q + qb * 16 * row, row, kp + kb * 16, kN, DV / 2, sf + qb * 16 * kN + kb * 16, kN);
  const __m512 scale = _mm512_set1_ps(sh.scale);
  alignas(64) float inv[kN];
  for (int64_t i = 0; i < kN; ++i) {
    __m512 s[NV];
    for (int w = 0; w < NV; ++w) s[w] = _mm512_mul_ps(_mm512_loadu_ps(sf + i * kN + 16 * w), scale);
    inv[i] = _mm512_cvtss_f32(softmax_numerators<NV>(s, __mmask16(0xFFFF)));
    for (int w = 0; w < NV; ++w) store<true>(pb + i * kN + 16 * w, s[w]);
  }
  for (int qb = 0; qb < NV; ++qb)
    for (int cb = 0; cb < DV; ++cb)
      tile_product(pb + qb * 16 * kN, kN, vp + cb * 16, kDh, NV / 2, sf + qb * 16 * kDh + cb * 16, kDh);
  _tile_release();
  for (int64_t i = 0; i < kN; ++i)
    for (int u = 0; u < DV; ++u)
      store<true>(out + i * sh.d + h * kDh + 16 * u, _mm512_mul_ps(_mm512_loadu_ps(sf + i * kDh + 16 * u), _mm512_set1_ps(inv[i])));
}

template <int NV, int DV, typename T>
HeadFn pick_vector(int64_t n) {
  if constexpr (std::is_same_v<T, c10::BFloat16> && NV % 2 == 0 && DV % 2 == 0) {
    if (n == 16 * NV && isa() == Isa::kAvx512Bf16 && amx_usable())  // scratch as kp, vp, then pb and the fp32 tiles after it
      return [](const void* a, void* o, const Shape& sh, int64_t h, float* kt, float* vf, float* p) {
        head_amx<NV, DV>(static_cast<const c10::BFloat16*>(a), static_cast<c10::BFloat16*>(o), sh, h,
                         reinterpret_cast<int32_t*>(kt), reinterpret_cast<int32_t*>(vf),
                         reinterpret_cast<c10::BFloat16*>(p), p + 16 * NV * 16 * NV);
      };
  }
  if constexpr (std::is_same_v<T, c10::BFloat16>) {
    if (isa() == Isa::kAvx512Bf16)  // scratch as kp, vp, pb: the buffers are large enough for either layout
      return [](const void* a, void* o, const Shape& sh, int64_t h, float* kt, float* vf, float* p) {
        head_dp<NV, DV>(static_cast<const c10::BFloat16*>(a), static_cast<c10::BFloat16*>(o), sh, h,
                        reinterpret_cast<int32_t*>(kt), reinterpret_cast<int32_t*>(vf),
                        reinterpret_cast<c10::BFloat16*>(p));
      };
  }
  if (isa() == Isa::kAvx512Bf16)
    return [](const void* a, void* o, const Shape& sh, int64_t h, float* kt, float* vf, float* p) {
      head_avx512bf16<NV, DV>(static_cast<const T*>(a), static_cast<T*>(o), sh, h, kt, vf, p);
    };
  return [](const void* a, void* o, const Shape& sh, int64_t h, float* kt, float* vf, float* p) {
    head_avx512<NV, DV>(static_cast<const T*>(a), static_cast<T*>(o), sh, h, kt, vf, p);
  };
}

template <int DV, typename T>
HeadFn pick_keys_avx2(int64_t n);

// DV vectors of 16 channels; AVX2 takes the same shapes in vectors of 8.
template <int DV, typename T>
HeadFn pick_keys(int64_t n) {
  if (isa() == Isa::kAvx2) return pick_keys_avx2<2 * DV, T>(n);
  if constexpr (kWithAvx512) {
    switch ((n + 15) / 16) {
      case 1: return pick_vector<1, DV, T>(n);
      case 2: return pick_vector<2, DV, T>(n);
      case 3: return pick_vector<3, DV, T>(n);
      case 4: return pick_vector<4, DV, T>(n);
    }
  }
  return nullptr;
}

// Up to 64 tokens in NV vectors of 8 keys.
template <int DV, typename T>
HeadFn pick_keys_avx2(int64_t n) {
  switch ((n + 7) / 8) {
#define MDD_CASE(NV)                                                                          \
  case NV:                                                                                    \
    return [](const void* a, void* o, const Shape& sh, int64_t h, float* kt, float* vf, float* p) { \
      head_avx2<NV, DV>(static_cast<const T*>(a), static_cast<T*>(o), sh, h, kt, vf, p);      \
    };
    MDD_CASE(1) MDD_CASE(2) MDD_CASE(3) MDD_CASE(4) MDD_CASE(5) MDD_CASE(6) MDD_CASE(7) MDD_CASE(8)
#undef MDD_CASE
    default: return nullptr;
  }
}

// The vector path for this shape, or null: up to 64 tokens, head widths 16, 32, 64 or 128; on AVX2 or
// AVX-512, AMX for bf16 at 32 or 64 tokens and head widths of 32, 64 or 128.
template <typename T>
HeadFn pick(const Shape& sh) {
  if (isa() == Isa::kScalar) return nullptr;
  switch (sh.dh) {
    case 16: return pick_keys<1, T>(sh.n);
    case 32: return pick_keys<2, T>(sh.n);
    case 64: return pick_keys<4, T>(sh.n);
    case 128: return pick_keys<8, T>(sh.n);
    default: return nullptr;
  }
}
#endif

}  // namespace
