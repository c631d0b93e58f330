// attention.cpp's float head kernels, instantiated here (the build compiles each dtype's in parallel).

#include "attention_heads.h"

namespace mdd_attention {

HeadFn pick_float(const Shape& sh) {
#ifdef MDD_X86
  return pick<float>(sh);
#else
  (void)sh;
  return nullptr;
#endif
}

}  // namespace mdd_attention
