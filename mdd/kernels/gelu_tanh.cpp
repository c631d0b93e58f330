// GELU, tanh approximation, forward (also in place) and backward, for float32 and bfloat16 CPU tensors.
//
// gelu(x) = x * sigmoid(u), u = 2 c (x + a x^3), c = sqrt(2/pi), a = 0.044715: the same function
// as 0.5 x (1 + tanh(c (x + a x^3))). Compared with what inductor generates for it (a 1-ULP
// library exp and an IEEE divide per element), the AVX-512 path below uses a degree-6 exp after
// Cody-Waite reduction and a Newton-refined reciprocal: within 4 fp32 ULP of the exact value,
// far below bfloat16's rounding, at roughly 0.55-0.7 of the time. Any other CPU gets the scalar loop.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>

#if defined(__x86_64__) || defined(_M_X64)
#include <immintrin.h>
#define MDD_X86 1
#endif

namespace {

constexpr float kTwoC = 1.5957691216057308f;  // 2 sqrt(2 / pi)
constexpr float kA = 0.044715f;
constexpr int64_t kGrain = 1 << 15;

inline float sigmoid_scalar(float u) { return 1.0f / (1.0f + std::exp(-u)); }

inline float forward_scalar(float x) { return x * sigmoid_scalar(kTwoC * (x + kA * x * x * x)); }

inline float backward_scalar(float g, float x) {
  float s = sigmoid_scalar(kTwoC * (x + kA * x * x * x));
  float du = kTwoC * (1.0f + 3.0f * kA * x * x);
  return g * (s + x * s * (1.0f - s) * du);
}

#ifdef MDD_X86
#define MDD_AVX512 __attribute__((target("avx512f,avx512bw,avx512dq")))
#define MDD_AVX512_BF16 __attribute__((target("avx512f,avx512bw,avx512dq,avx512bf16")))

// exp(-u) = 2^n exp(r), n = round(-u / ln 2), r = -u - n ln 2 (ln 2 in two parts), |r| <= ln(2) / 2.
// -u is clamped at 88 so that 1 + exp(-u) stays finite; below -88 the result is 0 (scalef).
MDD_AVX512 inline __m512 exp_neg_avx512(__m512 u) {
  __m512 v = _mm512_min_ps(_mm512_sub_ps(_mm512_setzero_ps(), u), _mm512_set1_ps(88.0f));
  __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(v, _mm512_set1_ps(1.44269504088896341f)),
                                  _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), v);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  // Taylor to r^6, within 2e-7 relative on |r| <= 0.35, evaluated in Estrin's scheme (a short dependency chain)
  __m512 r2 = _mm512_mul_ps(r, r);
  __m512 p01 = _mm512_add_ps(_mm512_set1_ps(1.0f), r);
  __m512 p23 = _mm512_fmadd_ps(_mm512_set1_ps(1.0f / 6), r, _mm512_set1_ps(0.5f));
  __m512 p45 = _mm512_fmadd_ps(_mm512_set1_ps(1.0f / 120), r, _mm512_set1_ps(1.0f / 24));
  __m512 p46 = _mm512_fmadd_ps(_mm512_set1_ps(1.0f / 720), r2, p45);
  __m512 p = _mm512_fmadd_ps(_mm512_fmadd_ps(p46, r2, p23), r2, p01);
  return _mm512_scalef_ps(p, n);
}

MDD_AVX512 inline __m512 sigmoid_avx512(__m512 u) {
  __m512 d = _mm512_add_ps(_mm512_set1_ps(1.0f), exp_neg_avx512(u));
  __m512 y = _mm512_rcp14_ps(d);  // 14 bits, one Newton step to ~28
  return _mm512_mul_ps(y, _mm512_fnmadd_ps(d, y, _mm512_set1_ps(2.0f)));
}

MDD_AVX512 inline __m512 inner_avx512(__m512 x, __m512 x2) {
  return _mm512_mul_ps(_mm512_set1_ps(kTwoC), _mm512_fmadd_ps(_mm512_mul_ps(_mm512_set1_ps(kA), x2), x, x));
}

MDD_AVX512 inline __m512 forward_avx512(__m512 x) {
  return _mm512_mul_ps(x, sigmoid_avx512(inner_avx512(x, _mm512_mul_ps(x, x))));
}

MDD_AVX512 inline __m512 backward_avx512(__m512 g, __m512 x) {
  __m512 x2 = _mm512_mul_ps(x, x);
  __m512 s = sigmoid_avx512(inner_avx512(x, x2));
  __m512 du = _mm512_mul_ps(_mm512_set1_ps(kTwoC), _mm512_fmadd_ps(_mm512_set1_ps(3.0f * kA), x2, _mm512_set1_ps(1.0f)));
  __m512 ds = _mm512_mul_ps(s, _mm512_sub_ps(_mm512_set1_ps(1.0f), s));
  return _mm512_mul_ps(g, _mm512_fmadd_ps(_mm512_mul_ps(x, ds), du, s));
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

// Whole vectors of 16 (the caller finishes the tail with the scalar loop), in two builds: with
// and without the AVX512-BF16 conversion.
#define MDD_RANGES(TARGET, UNIT, SUFFIX)                                                                \
  template <typename T>                                                                                 \
  TARGET int64_t forward_range_##SUFFIX(const T* x, T* y, int64_t n) {                                  \
    int64_t i = 0;                                                                                      \
    for (; i + 16 <= n; i += 16) store<UNIT>(y + i, forward_avx512(load(x + i)));                       \
    return i;                                                                                           \
  }                                                                                                     \
  template <typename T>                                                                                 \
  TARGET int64_t backward_range_##SUFFIX(const T* g, const T* x, T* out, int64_t n) {                   \
    int64_t i = 0;                                                                                      \
    for (; i + 16 <= n; i += 16) store<UNIT>(out + i, backward_avx512(load(g + i), load(x + i)));       \
    return i;                                                                                           \
  }
MDD_RANGES(MDD_AVX512, false, avx512)
MDD_RANGES(MDD_AVX512_BF16, true, avx512bf16)
#undef MDD_RANGES

enum class Isa { kScalar, kAvx512, kAvx512Bf16 };

Isa isa() {
  static const Isa best = [] {
    if (!(__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
          __builtin_cpu_supports("avx512dq")))
      return Isa::kScalar;
    return __builtin_cpu_supports("avx512bf16") ? Isa::kAvx512Bf16 : Isa::kAvx512;
  }();
  return best;
}
#endif

#ifdef MDD_X86
// Flush-to-zero and denormals-are-zero on this thread while a range runs. GELU's tails make
// denormals (exp underflows for large x; 1 / (1 + e^88) and the products after it for very
// negative x), and each vector holding one takes a microcode assist: inputs of standard
// deviation 6-16 ran 10-20x slower. Flushed, those values are 0 instead of below 1.2e-38
// (bf16 keeps fp32's exponent range, so they would have been stored as they were).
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

template <typename T>
void forward_range(const T* x, T* y, int64_t n) {
  FlushDenormals ftz;
  int64_t i = 0;
#ifdef MDD_X86
  switch (isa()) {
    case Isa::kAvx512Bf16: i = forward_range_avx512bf16(x, y, n); break;
    case Isa::kAvx512: i = forward_range_avx512(x, y, n); break;
    case Isa::kScalar: break;
  }
#endif
  for (; i < n; ++i) y[i] = static_cast<T>(forward_scalar(static_cast<float>(x[i])));
}

template <typename T>
void backward_range(const T* g, const T* x, T* out, int64_t n) {
  FlushDenormals ftz;
  int64_t i = 0;
#ifdef MDD_X86
  switch (isa()) {
    case Isa::kAvx512Bf16: i = backward_range_avx512bf16(g, x, out, n); break;
    case Isa::kAvx512: i = backward_range_avx512(g, x, out, n); break;
    case Isa::kScalar: break;
  }
#endif
  for (; i < n; ++i) out[i] = static_cast<T>(backward_scalar(static_cast<float>(g[i]), static_cast<float>(x[i])));
}

void check(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), "mdd::gelu_tanh: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat || t.scalar_type() == at::kBFloat16,
              "mdd::gelu_tanh: ", name, " must be float32 or bfloat16, got ", t.scalar_type());
}

// y = gelu(x) for contiguous x and y of one dtype; y may be x.
void forward_into(const at::Tensor& x, at::Tensor& y) {
  int64_t n = x.numel();
  AT_DISPATCH_SWITCH(x.scalar_type(), "mdd::gelu_tanh",
      AT_DISPATCH_CASE(at::kFloat, [&] {
        const float* px = x.const_data_ptr<float>();
        float* py = y.mutable_data_ptr<float>();
        at::parallel_for(0, n, kGrain, [&](int64_t b, int64_t e) { forward_range(px + b, py + b, e - b); });
      })
      AT_DISPATCH_CASE(at::kBFloat16, [&] {
        const c10::BFloat16* px = x.const_data_ptr<c10::BFloat16>();
        c10::BFloat16* py = y.mutable_data_ptr<c10::BFloat16>();
        at::parallel_for(0, n, kGrain, [&](int64_t b, int64_t e) { forward_range(px + b, py + b, e - b); });
      }));
}

at::Tensor gelu_tanh(const at::Tensor& input) {
  check(input, "input");
  at::Tensor x = input.contiguous();
  at::Tensor y = at::empty_like(x);
  forward_into(x, y);
  return y;
}

void gelu_tanh_(at::Tensor& self) {
  check(self, "input");
  if (self.is_contiguous()) {
    forward_into(self, self);
  } else {
    self.copy_(gelu_tanh(self));
  }
}

at::Tensor gelu_tanh_backward(const at::Tensor& grad, const at::Tensor& input) {
  check(grad, "grad");
  check(input, "input");
  TORCH_CHECK(grad.sizes() == input.sizes(), "mdd::gelu_tanh_backward: grad and input differ in shape");
  at::Tensor x = input.contiguous();
  at::Tensor g = grad.to(x.scalar_type()).contiguous();
  at::Tensor out = at::empty_like(x);
  int64_t n = x.numel();
  AT_DISPATCH_SWITCH(x.scalar_type(), "mdd::gelu_tanh_backward",
      AT_DISPATCH_CASE(at::kFloat, [&] {
        const float* px = x.const_data_ptr<float>();
        const float* pg = g.const_data_ptr<float>();
        float* po = out.mutable_data_ptr<float>();
        at::parallel_for(0, n, kGrain, [&](int64_t b, int64_t e) { backward_range(pg + b, px + b, po + b, e - b); });
      })
      AT_DISPATCH_CASE(at::kBFloat16, [&] {
        const c10::BFloat16* px = x.const_data_ptr<c10::BFloat16>();
        const c10::BFloat16* pg = g.const_data_ptr<c10::BFloat16>();
        c10::BFloat16* po = out.mutable_data_ptr<c10::BFloat16>();
        at::parallel_for(0, n, kGrain, [&](int64_t b, int64_t e) { backward_range(pg + b, px + b, po + b, e - b); });
      }));
  return out;
}

}  // namespace

TORCH_LIBRARY(mdd, m) {
  m.def("gelu_tanh(Tensor x) -> Tensor");
  m.def("gelu_tanh_(Tensor(a!) x) -> ()");
  m.def("gelu_tanh_backward(Tensor grad, Tensor x) -> Tensor");
}

TORCH_LIBRARY_IMPL(mdd, CPU, m) {
  m.impl("gelu_tanh", &gelu_tanh);
  m.impl("gelu_tanh_", &gelu_tanh_);
  m.impl("gelu_tanh_backward", &gelu_tanh_backward);
}
