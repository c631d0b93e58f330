// GELU, tanh approximation, forward (also in place) and backward, for float32 and bfloat16 CPU tensors.
//
// gelu(x) = x * sigmoid(u), u = 2 c (x + a x^3), c = sqrt(2/pi), a = 0.044715: the same function
// as 0.5 x (1 + tanh(c (x + a x^3))). Compared with what inductor generates for it (a 1-ULP
// library exp and an IEEE divide per element), the AVX-512 paths below use a polynomial exp and
// the hardware's reciprocal estimate, with as much accuracy as the tensor's dtype keeps:
// - float32: a degree-6 exp after Cody-Waite reduction, a Newton-refined reciprocal, within 4
//   fp32 ULP of the exact value;
// - bfloat16: 2^f to degree 3 and the bare 14-bit reciprocal, about 1.4e-4 relative before the
//   result is rounded to bf16's 8 bits (whose rounding step is 2^-8 relative): half the
//   instructions. The derivative's s (1 - s) is e s^2 there, which does not cancel where s -> 1.
// CPUs with AVX2 and FMA but no AVX-512 get the fp32-grade math on 8 lanes for either dtype; any
// other CPU gets the scalar loop.

#include <ATen/Dispatch.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty_like.h>
#include <ATen/Parallel.h>
#include <c10/util/BFloat16.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <type_traits>

#include "simd.h"

namespace {

using namespace mdd_simd;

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

// bf16 grade (see the top): e = exp(-u) as 2^w, w = -u log2(e) = x (K + K a x^2), clamped at 126
// so that 1 + e stays finite; 2^f on |f| <= 1/2 by a relative-error fit (7.5e-5).
constexpr float kK = -kTwoC * 1.4426950408889634f;

struct Bf16Sigmoid {
  __m512 e, s;  // exp(-u) and sigmoid(u)
};

MDD_AVX512 inline Bf16Sigmoid sigmoid_bf16_grade(__m512 x, __m512 x2) {
  __m512 w = _mm512_min_ps(_mm512_mul_ps(_mm512_fmadd_ps(_mm512_set1_ps(kK * kA), x2, _mm512_set1_ps(kK)), x),
                           _mm512_set1_ps(126.0f));
  __m512 n = _mm512_roundscale_ps(w, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 f = _mm512_sub_ps(w, n);
  __m512 p = _mm512_fmadd_ps(_mm512_set1_ps(0.0551716089f), f, _mm512_set1_ps(0.242611110f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.693260968f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.999928057f));
  __m512 e = _mm512_scalef_ps(p, n);
  return {e, _mm512_rcp14_ps(_mm512_add_ps(_mm512_set1_ps(1.0f), e))};
}

MDD_AVX512 inline __m512 forward_bf16_grade(__m512 x) {
  return _mm512_mul_ps(x, sigmoid_bf16_grade(x, _mm512_mul_ps(x, x)).s);
}

MDD_AVX512 inline __m512 backward_bf16_grade(__m512 g, __m512 x) {
  __m512 x2 = _mm512_mul_ps(x, x);
  Bf16Sigmoid sg = sigmoid_bf16_grade(x, x2);
  __m512 du = _mm512_fmadd_ps(_mm512_set1_ps(3.0f * kA * kTwoC), x2, _mm512_set1_ps(kTwoC));
  __m512 ds = _mm512_mul_ps(sg.e, _mm512_mul_ps(sg.s, sg.s));  // s (1 - s) = e s^2
  return _mm512_mul_ps(g, _mm512_fmadd_ps(_mm512_mul_ps(x, ds), du, sg.s));
}

template <typename T>
MDD_AVX512 inline __m512 forward_vec(__m512 x) {
  if constexpr (std::is_same_v<T, float>) return forward_avx512(x);
  else return forward_bf16_grade(x);
}

template <typename T>
MDD_AVX512 inline __m512 backward_vec(__m512 g, __m512 x) {
  if constexpr (std::is_same_v<T, float>) return backward_avx512(g, x);
  else return backward_bf16_grade(g, x);
}

// Whole vectors of 16 (the caller finishes the tail with the scalar loop), in two builds: with
// and without the AVX512-BF16 conversion.
#define MDD_RANGES(TARGET, UNIT, SUFFIX)                                                                \
  template <typename T>                                                                                 \
  TARGET int64_t forward_range_##SUFFIX(const T* x, T* y, int64_t n) {                                  \
    int64_t i = 0;                                                                                      \
    for (; i + 16 <= n; i += 16) store<UNIT>(y + i, forward_vec<T>(load(x + i)));                       \
    return i;                                                                                           \
  }                                                                                                     \
  template <typename T>                                                                                 \
  TARGET int64_t backward_range_##SUFFIX(const T* g, const T* x, T* out, int64_t n) {                   \
    int64_t i = 0;                                                                                      \
    for (; i + 16 <= n; i += 16) store<UNIT>(out + i, backward_vec<T>(load(g + i), load(x + i)));       \
    return i;                                                                                           \
  }
MDD_RANGES(MDD_AVX512, false, avx512)
MDD_RANGES(MDD_AVX512_BF16, true, avx512bf16)
#undef MDD_RANGES

// AVX2 + FMA, 8 lanes, fp32 grade for either dtype: the same exp, and an IEEE divide (on these
// CPUs far faster than the memory the kernel streams), so within 4 fp32 ULP as the AVX-512 path.
MDD_AVX2 inline __m256 sigmoid_avx2(__m256 u) {
  return _mm256_div_ps(_mm256_set1_ps(1.0f), _mm256_add_ps(_mm256_set1_ps(1.0f), exp_neg_avx2(u)));
}

MDD_AVX2 inline __m256 inner_avx2(__m256 x, __m256 x2) {
  return _mm256_mul_ps(_mm256_set1_ps(kTwoC), _mm256_fmadd_ps(_mm256_mul_ps(_mm256_set1_ps(kA), x2), x, x));
}

template <typename T>
MDD_AVX2 int64_t forward_range_avx2(const T* x, T* y, int64_t n) {
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    __m256 v = load8(x + i);
    store8(y + i, _mm256_mul_ps(v, sigmoid_avx2(inner_avx2(v, _mm256_mul_ps(v, v)))));
  }
  return i;
}

template <typename T>
MDD_AVX2 int64_t backward_range_avx2(const T* g, const T* x, T* out, int64_t n) {
  int64_t i = 0;
  for (; i + 8 <= n; i += 8) {
    __m256 v = load8(x + i), x2 = _mm256_mul_ps(v, v);
    __m256 s = sigmoid_avx2(inner_avx2(v, x2));
    __m256 du = _mm256_mul_ps(_mm256_set1_ps(kTwoC), _mm256_fmadd_ps(_mm256_set1_ps(3.0f * kA), x2, _mm256_set1_ps(1.0f)));
    __m256 ds = _mm256_mul_ps(s, _mm256_sub_ps(_mm256_set1_ps(1.0f), s));
    store8(out + i, _mm256_mul_ps(load8(g + i), _mm256_fmadd_ps(_mm256_mul_ps(v, ds), du, s)));
  }
  return i;
}
#endif

template <typename T>
void forward_range(const T* x, T* y, int64_t n) {
  FlushDenormals ftz;
  int64_t i = 0;
#ifdef MDD_X86
  switch (isa()) {
    case Isa::kAvx512Bf16:
      if constexpr (kWithAvx512) i = forward_range_avx512bf16(x, y, n);
      break;
    case Isa::kAvx512:
      if constexpr (kWithAvx512) i = forward_range_avx512(x, y, n);
      break;
    case Isa::kAvx2: i = forward_range_avx2(x, y, n); break;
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
    case Isa::kAvx512Bf16:
      if constexpr (kWithAvx512) i = backward_range_avx512bf16(g, x, out, n);
      break;
    case Isa::kAvx512:
      if constexpr (kWithAvx512) i = backward_range_avx512(g, x, out, n);
      break;
    case Isa::kAvx2: i = backward_range_avx2(g, x, out, n); break;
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
