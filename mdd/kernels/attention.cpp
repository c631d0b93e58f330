// Self-attention of short plans, for inference: softmax(q k^T / sqrt(dh)) v for every plan and head,
// read straight from the fused QKV projection's output (B, n, 3d) and written as (B, n, d), the
// layout the output projection reads.
//
// A plan has at most a few dozen tokens, so one head of one plan is a 32 x 32 problem. Inductor
// runs it as a transpose kernel, two batched matmuls of 32 x 32 x 64 per head and a softmax kernel
// between them, each a pass over memory. Here each (plan, head) is one task held in L1, in one of
// three ways (fastest first, by what the CPU and the shape allow):
// - head_amx: both products on AMX tiles, the softmax between them on the vector unit;
// - head_dp: the same with AVX512-BF16 pairwise dot products;
// - head_<isa>: fp32 FMAs over the keys transposed and the values widened once, on AVX-512's 16
//   lanes or AVX2's 8;
// and head_scalar for anything else. Scores, softmax and sums stay in fp32 (inductor's path rounds
// the scores to bf16); the bf16 paths round the softmax numerators for the second product, as
// inductor's rounds its probabilities, and the output once. Measured here, a (plan, head) takes
// 1.6-1.8 us on AMX and 3.5-3.8 us on either vector path, which is no faster than inductor's. On an
// AMD Zen 3 (AVX2, fp32, 1 thread), a cpu-profile decision's call (640 tasks) took 7.1 ms against
// about 12 ms for inductor's transposes, batched matmuls and softmax.

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "attention_heads.h"

namespace {

template <typename T>
void attend(const at::Tensor& qkv, at::Tensor& out, int64_t heads) {
  const int64_t b = qkv.size(0);
  const Shape sh{qkv.size(1), out.size(2), out.size(2) / heads, 1.0f / std::sqrt(static_cast<float>(out.size(2) / heads))};
  const T* src = qkv.const_data_ptr<T>();
  T* dst = out.mutable_data_ptr<T>();
  const int64_t np = 16 * ((sh.n + 15) / 16);
#ifdef MDD_X86
  const HeadFn vec = std::is_same_v<T, float> ? mdd_attention::pick_float(sh) : mdd_attention::pick_bf16(sh);
#endif
  at::parallel_for(0, b * heads, 1, [&](int64_t begin, int64_t end) {
    FlushDenormals ftz;
    // p: 4 rows of scores or numerators; for the AMX path n x n bf16 numerators and then n x max(n, dh) fp32
    std::vector<float> kt(sh.dh * np), vf(sh.n * sh.dh), p(4 * std::max(np, sh.dh) + np * np + np * std::max(np, sh.dh));
    for (int64_t task = begin; task < end; ++task) {
      const int64_t plan = task / heads, h = task % heads;
      const T* a = src + plan * sh.n * 3 * sh.d;
      T* o = dst + plan * sh.n * sh.d;
#ifdef MDD_X86
      if (vec) {
        vec(a, o, sh, h, kt.data(), vf.data(), p.data());
        continue;
      }
#endif
      head_scalar(a, o, sh, h, p.data());
    }
  });
}

at::Tensor attention(const at::Tensor& qkv_in, int64_t heads) {
  TORCH_CHECK(qkv_in.device().is_cpu(), "mdd::attention: qkv must be a CPU tensor");
  TORCH_CHECK(qkv_in.dim() == 3 && qkv_in.size(2) % (3 * heads) == 0,
              "mdd::attention: qkv must be (B, n, 3 d) with d a multiple of heads, got ", qkv_in.sizes());
  TORCH_CHECK(qkv_in.scalar_type() == at::kFloat || qkv_in.scalar_type() == at::kBFloat16,
              "mdd::attention: qkv must be float32 or bfloat16, got ", qkv_in.scalar_type());
  at::Tensor qkv = qkv_in.contiguous();
  at::Tensor out = at::empty({qkv.size(0), qkv.size(1), qkv.size(2) / 3}, qkv.options());
  if (qkv.scalar_type() == at::kFloat) {
    attend<float>(qkv, out, heads);
  } else {
    attend<c10::BFloat16>(qkv, out, heads);
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(mdd, m) {
  m.def("attention(Tensor qkv, int heads) -> Tensor");
}

TORCH_LIBRARY_IMPL(mdd, CPU, m) {
  m.impl("attention", &attention);
}
