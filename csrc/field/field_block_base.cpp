// The block kernels for baseline x86-64 (and any other target): see field_block.inc.
#include <algorithm>
#include <cstring>
#include <utility>

#include "field/field.h"

namespace slc2 {
namespace field {
namespace base {
#define SLC2_FIELD_ISA_NAME "baseline"
#include "field/field_block.inc"
#undef SLC2_FIELD_ISA_NAME
}  // namespace base

const BlockKernels& kernels_baseline() { return base::block_kernels(); }

}  // namespace field
}  // namespace slc2
