// Multi-resolution hash-grid encoding (Mueller et al., "Instant Neural Graphics Primitives with a
// Multiresolution Hash Encoding", SIGGRAPH 2022), with tiny-cuda-nn's level layout, hash and corner order.
// One deliberate difference: tcnn's pos_fract computes scale * x + 0.5 with fmaf; here it is a multiply then
// an add (two roundings), identical in the CPU kernel, the CUDA kernel and the torch twin, so the three agree
// bit for bit (python/slc2/ops/hashgrid.py states the convention).
//
// The level layout (scale, vertices per axis, table offset and size) is computed once on the Python side
// (slc2.ops.hashgrid.level_layout) and handed to the kernels, so the twin and every kernel agree by
// construction. The kernels only trust it after `make_layout` has validated it against the table size.
//
// Shapes: x [N, 3] float32 (normalised scene coordinates, clamped to [0, 1]); params [E, F] float32,
// level-major (level l owns rows offset[l] .. offset[l] + size[l]); out [N, L*F] with column l*F + f.
#pragma once
#include <cstdint>
#include <string>

#include "common/devmath.h"

namespace slc2 {
namespace hashgrid {

// Kernel launch parameters travel by value; 32 levels keep the struct well under CUDA's 4 KiB limit.
constexpr int kMaxLevels = 32;

// tiny-cuda-nn's coherent prime hash: primes for x, y, z.
constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;

struct Layout {
  int n_levels = 0;
  int n_features = 0;       // F, one of 1, 2, 4, 8
  int64_t n_entries = 0;    // E, rows of the parameter table
  float scale[kMaxLevels];  // exp2(l * log2(per_level_scale)) * base_resolution - 1
  uint32_t res[kMaxLevels];     // vertices per axis of the dense indexing, ceil(scale) + 1
  uint32_t offset[kMaxLevels];  // first row of the level
  uint32_t size[kMaxLevels];    // rows of the level (a power of two when hashed)
  uint8_t hashed[kMaxLevels];   // res^3 > size: XOR hash instead of dense indexing
};

// Fills `layout` from the per-level arrays; returns an empty string or the reason the layout is unusable
// (which would let a kernel read or write outside the table).
std::string make_layout(int n_levels, int n_features, int64_t n_entries, const float* scale, const uint32_t* res,
                        const uint32_t* offset, const uint32_t* size, Layout* layout);

// Clamp to [0, 1]; NaN maps to 0 (every comparison with it is false), so no input indexes out of range.
// Written with comparisons: fminf/fmaxf are libm calls on x86-64 without -ffast-math.
SLC2_HD float clamp01(float v) { return v > 0.0f ? (v < 1.0f ? v : 1.0f) : 0.0f; }

// The eight corner rows of the cell holding `pos_grid` inside one level, in tcnn's order: corner c takes
// the +1 vertex along axis d when bit d of c is set. `% size` keeps every row inside the level; for dense
// levels it only changes the indices of vertices past the last one (tcnn's behaviour at x == 1).
SLC2_HD void corner_rows(uint32_t gx, uint32_t gy, uint32_t gz, uint32_t res, uint32_t size, bool hashed,
                         uint32_t rows[8]) {
  if (hashed) {
    const uint32_t mask = size - 1;  // hashed levels have 2^k rows
    const uint32_t hx[2] = {gx, gx + 1};
    const uint32_t hy[2] = {gy * kPrime1, (gy + 1) * kPrime1};
    const uint32_t hz[2] = {gz * kPrime2, (gz + 1) * kPrime2};
SLC2_UNROLL
    for (int c = 0; c < 8; ++c) rows[c] = (hx[c & 1] ^ hy[(c >> 1) & 1] ^ hz[(c >> 2) & 1]) & mask;
  } else {
    const uint32_t sy = res, sz = res * res;
    const uint32_t base = gx + gy * sy + gz * sz;
SLC2_UNROLL
    for (int c = 0; c < 8; ++c) {
      const uint32_t r = base + (c & 1) + ((c >> 1) & 1) * sy + ((c >> 2) & 1) * sz;
      rows[c] = r < size ? r : r % size;
    }
  }
}

// dL/dt of the trilinear interpolation inside one cell: s[c] = <dL/dy, value of corner c>, t the cell
// weights. Each component is the differences of s along one axis, weighted by the bilinear weights of the
// other two (shared by the CPU and CUDA backward so both differentiate the same formula).
SLC2_HD void trilinear_dt(const float s[8], const float t[3], float dt[3]) {
  const float ux = 1.0f - t[0], uy = 1.0f - t[1], uz = 1.0f - t[2];
  dt[0] = uy * uz * (s[1] - s[0]) + t[1] * uz * (s[3] - s[2]) + uy * t[2] * (s[5] - s[4]) +
          t[1] * t[2] * (s[7] - s[6]);
  dt[1] = ux * uz * (s[2] - s[0]) + t[0] * uz * (s[3] - s[1]) + ux * t[2] * (s[6] - s[4]) +
          t[0] * t[2] * (s[7] - s[5]);
  dt[2] = ux * uy * (s[4] - s[0]) + t[0] * uy * (s[5] - s[1]) + ux * t[1] * (s[6] - s[2]) +
          t[0] * t[1] * (s[7] - s[3]);
}

// ---- CPU (OpenMP) -------------------------------------------------------------------------------------
// n_threads: the most OpenMP threads to use (the Python wrapper passes slc2._backend.num_threads(); >= 1).
// out: [N, L*F], fully written.
void forward_cpu(const Layout& lay, const float* x, int64_t n, const float* params, float* out, int n_threads);
// forward_cpu plus jac [N, L*F, 3] = d out / d x (zero along an axis where x is outside [0, 1]): with it, dL/dx of
// a frozen table is a per-point product (the fused field's tracking path) instead of a second sweep of the table.
void forward_jacobian_cpu(const Layout& lay, const float* x, int64_t n, const float* params, float* out, float* jac,
                          int n_threads);
// grad_params: [E, F] or nullptr, accumulated into (the caller zeroes it once; repeated calls add up, like
// torch's .grad). grad_x: [N, 3] or nullptr, overwritten. touched: [E] bytes or nullptr; every row the
// backward adds to is set to 1 (one writer per level, so no synchronisation), for the touched-row Adam.
// Tracking with a frozen map needs only grad_x, mapping only grad_params.
void backward_cpu(const Layout& lay, const float* x, int64_t n, const float* params, const float* grad_out,
                  float* grad_params, float* grad_x, uint8_t* touched, int n_threads);

// Adam on the rows r with touched[r] != 0 (all others are left as they are), then zeroes those rows of
// grad and of touched, ready for the next accumulation. Per element, in torch's fused-Adam order:
//   m = m + (1 - beta1) * (g - m);  v = beta2 * v + (1 - beta2) * g * g
//   p = p - (lr / (1 - beta1^step)) * m / (sqrt(v) / sqrt(1 - beta2^step) + eps)
// params, grad, exp_avg, exp_avg_sq: [E, F] float32; step >= 1 counts calls (shared by all rows, as in
// gsplat's selective Adam). Returns the number of rows updated.
int64_t adam_rows_cpu(float* params, float* grad, float* exp_avg, float* exp_avg_sq, uint8_t* touched, int64_t n_rows,
                      int n_features, int64_t step, float lr, float beta1, float beta2, float eps, int n_threads);

// ---- CUDA ----------------------------------------------------------------------------------------------
// Output layout: point-major [N, L*F] like the CPU kernel and the twin, kept on purpose: the MLP reads the
// encoding as a row-major [N, L*F] matrix, so a feature-major (tcnn) output would need a transpose copy per
// call. The cost is that a warp's F-float stores land L*F*4 bytes apart; the remedy that keeps the layout is
// to map a warp's lanes onto (point, level) pairs of a few points (not measured yet: no GPU in CI).
// Raw device pointers; `stream` is a cudaStream_t. Return an empty string or the CUDA error text.
std::string forward_cuda(const Layout& lay, const float* x, int64_t n, const float* params, float* out,
                         void* stream);
// grad_params and grad_x (either may be nullptr) are accumulated into with fp32 atomics: the caller zeroes
// them. touched [E] bytes (or nullptr) gets 1 on every row written (plain byte stores: all write the same
// value, so the races are benign).
std::string backward_cuda(const Layout& lay, const float* x, int64_t n, const float* params,
                          const float* grad_out, float* grad_params, float* grad_x, uint8_t* touched,
                          void* stream);

}  // namespace hashgrid
}  // namespace slc2
