// Host/device helpers shared by every kernel family: the SLC2_HD / SLC2_UNROLL macros and correctly rounded
// arithmetic that means the same IEEE operation on the CPU, on the GPU and in the torch twins.
//
// Device code is built with --use_fast_math, which would contract a*b+c into an FMA and approximate
// divisions; the round-to-nearest intrinsics keep every operation a separately rounded IEEE op. The host
// build is compiled with -ffp-contract=off (CMakeLists.txt), so plain operators are separate ops there too,
// whatever the target (-march=native, aarch64).
#pragma once
#include <type_traits>

#if defined(__CUDACC__)
#define SLC2_HD __host__ __device__ __forceinline__
#define SLC2_UNROLL _Pragma("unroll")
#else
#define SLC2_HD inline
#define SLC2_UNROLL _Pragma("GCC unroll 8")
#endif

namespace slc2 {

enum class RoundedOp { kAdd, kSub, kMul, kDiv };

// a (op) b rounded to nearest, for float and double: one template instead of an overload per type and op.
template <RoundedOp op, typename T>
SLC2_HD T rounded(T a, T b) {
  static_assert(std::is_same<T, float>::value || std::is_same<T, double>::value, "float or double only");
#if defined(__CUDA_ARCH__)
  if constexpr (std::is_same<T, float>::value) {
    if constexpr (op == RoundedOp::kAdd) return __fadd_rn(a, b);
    if constexpr (op == RoundedOp::kSub) return __fsub_rn(a, b);
    if constexpr (op == RoundedOp::kMul) return __fmul_rn(a, b);
    if constexpr (op == RoundedOp::kDiv) return __fdiv_rn(a, b);
  } else {
    if constexpr (op == RoundedOp::kAdd) return __dadd_rn(a, b);
    if constexpr (op == RoundedOp::kSub) return __dsub_rn(a, b);
    if constexpr (op == RoundedOp::kMul) return __dmul_rn(a, b);
    if constexpr (op == RoundedOp::kDiv) return __ddiv_rn(a, b);
  }
#else
  if constexpr (op == RoundedOp::kAdd) return a + b;
  if constexpr (op == RoundedOp::kSub) return a - b;
  if constexpr (op == RoundedOp::kMul) return a * b;
  if constexpr (op == RoundedOp::kDiv) return a / b;
#endif
}

template <typename T>
SLC2_HD T add(T a, T b) { return rounded<RoundedOp::kAdd>(a, b); }
template <typename T>
SLC2_HD T sub(T a, T b) { return rounded<RoundedOp::kSub>(a, b); }
template <typename T>
SLC2_HD T mul(T a, T b) { return rounded<RoundedOp::kMul>(a, b); }
template <typename T>
SLC2_HD T div(T a, T b) { return rounded<RoundedOp::kDiv>(a, b); }

}  // namespace slc2
