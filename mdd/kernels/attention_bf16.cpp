// attention.cpp's c10::BFloat16 head kernels, instantiated here (the build compiles each dtype's in parallel).

#include "attention_heads.h"

namespace mdd_attention {

HeadFn pick_bf16(const Shape& sh) {
#ifdef MDD_X86
  return pick<c10::BFloat16>(sh);
#else
  (void)sh;
  return nullptr;
#endif
}

}  // namespace mdd_attention
