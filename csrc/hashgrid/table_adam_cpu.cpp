// Touched-row Adam for the hash table (in the spirit of gsplat's selective Adam): only the rows the last
// backward passes wrote to (a byte mask the CPU backward fills for free) are updated, and their gradient
// is zeroed afterwards, so a mapping step costs O(touched rows) instead of three passes over the whole
// [E, F] table (Adam, then zero_grad). The arithmetic follows torch's fused Adam step for step, so a row
// gets what torch.optim.Adam would give it (to rounding; the twin in slc2.ops.table_adam is tested against
// torch.optim.Adam).
#include <algorithm>
#include <cmath>
#include <cstring>

#include "hashgrid/hashgrid.h"

namespace slc2 {
namespace hashgrid {

namespace {

// Rows per work item. Within a block the update is computed for every row and kept through a select on
// the mask (branch-free, so it vectorises); a block without a touched row is skipped. The touched rows of a
// mapping batch are spread over the table by the hash, so nearly every cache line holds one and a per-row
// branch would save no memory traffic, only vectorisation.
constexpr int64_t kRowBlock = 64;

// a where every bit of mask is set, else b: a bitwise blend, which vectorises where a ?: did not.
inline float select(uint32_t mask, float a, float b) {
  uint32_t ua, ub;
  std::memcpy(&ua, &a, 4);
  std::memcpy(&ub, &b, 4);
  const uint32_t r = (ua & mask) | (ub & ~mask);
  float out;
  std::memcpy(&out, &r, 4);
  return out;
}

// The update of n elements where on[i] is all ones (others are left as they are). Compiled twice, for
// AVX2 and the baseline, and picked at load time (GCC function multiversioning): the baseline build has
// only SSE2, half the width torch's fused Adam gets from its own AVX2 dispatch. "avx2" brings no FMA, and
// -ffp-contract=off holds anyway, so both clones round alike.
__attribute__((target_clones("avx2", "default"))) void adam_block(
    float* __restrict__ pb, float* __restrict__ gb, float* __restrict__ mb, float* __restrict__ vb,
    const uint32_t* __restrict__ on, int n, float step_size, float bc2_sqrt, float beta1, float beta2, float eps) {
  const float one_minus_b1 = 1.0f - beta1, one_minus_b2 = 1.0f - beta2;
  for (int i = 0; i < n; ++i) {
    const float gr = gb[i], m0 = mb[i], v0 = vb[i], p0 = pb[i];
    const float mr = m0 + one_minus_b1 * (gr - m0);  // lerp(m, g, 1 - beta1)
    const float vr = beta2 * v0 + one_minus_b2 * (gr * gr);
    const float denom = std::sqrt(vr) / bc2_sqrt + eps;
    const float pr = p0 - step_size * (mr / denom);  // addcdiv(p, m, denom, -step_size)
    mb[i] = select(on[i], mr, m0);
    vb[i] = select(on[i], vr, v0);
    pb[i] = select(on[i], pr, p0);
    gb[i] = select(on[i], 0.0f, gr);
  }
}

template <int F>
int64_t adam_rows(float* __restrict__ p, float* __restrict__ g, float* __restrict__ m, float* __restrict__ v,
                  uint8_t* __restrict__ touched, int64_t n_rows, float step_size, float bc2_sqrt, float beta1,
                  float beta2, float eps, int n_threads) {
  const int64_t n_blocks = (n_rows + kRowBlock - 1) / kRowBlock;
  int64_t updated = 0;
  // static: the blocks cost about the same (the touched rows are spread over the table by the hash).
#pragma omp parallel for schedule(static) num_threads(n_threads) reduction(+ : updated) if (n_threads > 1)
  for (int64_t b = 0; b < n_blocks; ++b) {
    const int64_t r0 = b * kRowBlock, r1 = std::min(n_rows, r0 + kRowBlock);
    int count = 0;
    for (int64_t r = r0; r < r1; ++r) count += touched[r] != 0;
    if (count == 0) continue;
    updated += count;
    // The mask widened to one flag per element, so that the update below is a plain vectorisable loop.
    alignas(64) uint32_t on[kRowBlock * F];
    const int n_el = static_cast<int>(r1 - r0) * F;
    for (int i = 0; i < n_el; ++i) on[i] = touched[r0 + i / F] != 0 ? 0xffffffffu : 0u;
    adam_block(p + r0 * F, g + r0 * F, m + r0 * F, v + r0 * F, on, n_el, step_size, bc2_sqrt, beta1, beta2, eps);
    std::memset(touched + r0, 0, size_t(r1 - r0));
  }
  return updated;
}

}  // namespace

int64_t adam_rows_cpu(float* params, float* grad, float* exp_avg, float* exp_avg_sq, uint8_t* touched, int64_t n_rows,
                      int n_features, int64_t step, float lr, float beta1, float beta2, float eps, int n_threads) {
  if (n_rows == 0) return 0;
  // Bias corrections in double, then rounded, as torch computes them from the step count on the host.
  const double bc1 = 1.0 - std::pow(double(beta1), double(step));
  const double bc2 = 1.0 - std::pow(double(beta2), double(step));
  const float step_size = static_cast<float>(double(lr) / bc1);  // torch rounds the double scalar likewise
  const float bc2_sqrt = static_cast<float>(std::sqrt(bc2));
  const int nt = n_threads < 1 ? 1 : n_threads;
  switch (n_features) {
    case 1: return adam_rows<1>(params, grad, exp_avg, exp_avg_sq, touched, n_rows, step_size, bc2_sqrt, beta1, beta2, eps, nt);
    case 2: return adam_rows<2>(params, grad, exp_avg, exp_avg_sq, touched, n_rows, step_size, bc2_sqrt, beta1, beta2, eps, nt);
    case 4: return adam_rows<4>(params, grad, exp_avg, exp_avg_sq, touched, n_rows, step_size, bc2_sqrt, beta1, beta2, eps, nt);
    case 8: return adam_rows<8>(params, grad, exp_avg, exp_avg_sq, touched, n_rows, step_size, bc2_sqrt, beta1, beta2, eps, nt);
  }
  return -1;
}

}  // namespace hashgrid
}  // namespace slc2
