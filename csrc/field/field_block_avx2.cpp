// The block kernels compiled for AVX2 + FMA (CMakeLists.txt sets -mavx2 -mfma -ffp-contract=fast on this file
// only, and SLC2_FIELD_AVX2 where the compiler targets x86-64); picked at run time by kernels().
#include <algorithm>
#include <cstring>
#include <utility>

#include "field/field.h"

namespace slc2 {
namespace field {
#ifdef SLC2_FIELD_AVX2
namespace avx2 {
#define SLC2_FIELD_ISA_NAME "avx2+fma"
#include "field/field_block.inc"
#undef SLC2_FIELD_ISA_NAME
}  // namespace avx2

const BlockKernels* kernels_avx2() { return &avx2::block_kernels(); }
#else
const BlockKernels* kernels_avx2() { return nullptr; }
#endif
}  // namespace field
}  // namespace slc2
