// CUDA hash-grid encoding: one launch over points x levels (blockIdx.y is the level, so a block reads one
// level's table), backward with fp32 atomics into the table gradient and into dL/dx.
#include <cuda_runtime.h>

#include "hashgrid/hashgrid.h"

namespace slc2 {
namespace hashgrid {
namespace {

constexpr int kThreads = 256;

struct DevCell {
  uint32_t g[3];
  float t[3];
  bool inside[3];
};

// __fmul_rn/__fadd_rn are never contracted into an fma (even under --use_fast_math), so the cell matches
// the torch twin, whose multiply and add are separate kernels; dL/dx jumps across cell faces.
__device__ __forceinline__ DevCell locate(const float* p, float scale) {
  DevCell c;
#pragma unroll
  for (int d = 0; d < 3; ++d) {
    const float v = p[d];
    c.inside[d] = v >= 0.0f && v <= 1.0f;
    const float pos = __fadd_rn(__fmul_rn(clamp01(v), scale), 0.5f);
    const float fl = floorf(pos);
    c.g[d] = static_cast<uint32_t>(fl);
    c.t[d] = __fsub_rn(pos, fl);
  }
  return c;
}

__device__ __forceinline__ float corner_weight(const float t[3], int c) {
  const float wx = (c & 1) ? t[0] : 1.0f - t[0];
  const float wy = (c & 2) ? t[1] : 1.0f - t[1];
  const float wz = (c & 4) ? t[2] : 1.0f - t[2];
  return (wx * wy) * wz;
}

template <int F>
__global__ void forward_kernel(const Layout lay, const float* __restrict__ x, int64_t n,
                               const float* __restrict__ params, float* __restrict__ out) {
  const int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  const int l = blockIdx.y;
  if (i >= n) return;
  const float* table = params + int64_t(lay.offset[l]) * F;
  const DevCell cell = locate(x + 3 * i, lay.scale[l]);
  uint32_t rows[8];
  corner_rows(cell.g[0], cell.g[1], cell.g[2], lay.res[l], lay.size[l], lay.hashed[l] != 0, rows);
  float acc[F];
#pragma unroll
  for (int f = 0; f < F; ++f) acc[f] = 0.0f;
#pragma unroll
  for (int c = 0; c < 8; ++c) {
    const float w = corner_weight(cell.t, c);
    const float* v = table + int64_t(rows[c]) * F;
#pragma unroll
    for (int f = 0; f < F; ++f) acc[f] += w * __ldg(v + f);
  }
  float* o = out + i * (int64_t(lay.n_levels) * F) + int64_t(l) * F;
#pragma unroll
  for (int f = 0; f < F; ++f) o[f] = acc[f];
}

template <int F>
__global__ void backward_kernel(const Layout lay, const float* __restrict__ x, int64_t n,
                                const float* __restrict__ params, const float* __restrict__ grad_out,
                                float* __restrict__ grad_params, float* __restrict__ grad_x,
                                uint8_t* __restrict__ touched) {
  const int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  const int l = blockIdx.y;
  if (i >= n) return;
  const int64_t off = int64_t(lay.offset[l]) * F;
  const DevCell cell = locate(x + 3 * i, lay.scale[l]);
  uint32_t rows[8];
  corner_rows(cell.g[0], cell.g[1], cell.g[2], lay.res[l], lay.size[l], lay.hashed[l] != 0, rows);
  float g[F];
  const float* go = grad_out + i * (int64_t(lay.n_levels) * F) + int64_t(l) * F;
#pragma unroll
  for (int f = 0; f < F; ++f) g[f] = go[f];
  float s[8];
#pragma unroll
  for (int c = 0; c < 8; ++c) {
    const float w = corner_weight(cell.t, c);
    if (grad_params != nullptr) {
      float* gv = grad_params + off + int64_t(rows[c]) * F;
#pragma unroll
      for (int f = 0; f < F; ++f) atomicAdd(gv + f, w * g[f]);
      if (touched != nullptr) touched[lay.offset[l] + rows[c]] = 1;
    }
    if (grad_x != nullptr) {
      const float* v = params + off + int64_t(rows[c]) * F;
      float a = 0.0f;
#pragma unroll
      for (int f = 0; f < F; ++f) a += g[f] * __ldg(v + f);
      s[c] = a;
    }
  }
  if (grad_x == nullptr) return;
  float dt[3];
  trilinear_dt(s, cell.t, dt);
  const float scale = lay.scale[l];
  float* d = grad_x + 3 * i;
  if (cell.inside[0]) atomicAdd(d + 0, scale * dt[0]);
  if (cell.inside[1]) atomicAdd(d + 1, scale * dt[1]);
  if (cell.inside[2]) atomicAdd(d + 2, scale * dt[2]);
}

dim3 grid_for(int64_t n, int n_levels) {
  return dim3(static_cast<unsigned>((n + kThreads - 1) / kThreads), static_cast<unsigned>(n_levels));
}

std::string last_error(const char* what) {
  const cudaError_t err = cudaGetLastError();
  if (err == cudaSuccess) return "";
  return std::string(what) + ": " + cudaGetErrorString(err);
}

}  // namespace

std::string forward_cuda(const Layout& lay, const float* x, int64_t n, const float* params, float* out,
                         void* stream) {
  if (n == 0) return "";
  if ((n + kThreads - 1) / kThreads > 0x7fffffff) return "hashgrid forward: too many points for one launch";
  cudaStream_t s = static_cast<cudaStream_t>(stream);
  const dim3 grid = grid_for(n, lay.n_levels);
  switch (lay.n_features) {
    case 1: forward_kernel<1><<<grid, kThreads, 0, s>>>(lay, x, n, params, out); break;
    case 2: forward_kernel<2><<<grid, kThreads, 0, s>>>(lay, x, n, params, out); break;
    case 4: forward_kernel<4><<<grid, kThreads, 0, s>>>(lay, x, n, params, out); break;
    case 8: forward_kernel<8><<<grid, kThreads, 0, s>>>(lay, x, n, params, out); break;
    default: return "hashgrid forward: unsupported features_per_level";
  }
  return last_error("hashgrid forward kernel launch");
}

std::string backward_cuda(const Layout& lay, const float* x, int64_t n, const float* params,
                          const float* grad_out, float* grad_params, float* grad_x, uint8_t* touched,
                          void* stream) {
  if (n == 0 || (grad_params == nullptr && grad_x == nullptr)) return "";
  if ((n + kThreads - 1) / kThreads > 0x7fffffff) return "hashgrid backward: too many points for one launch";
  cudaStream_t s = static_cast<cudaStream_t>(stream);
  const dim3 grid = grid_for(n, lay.n_levels);
  switch (lay.n_features) {
    case 1: backward_kernel<1><<<grid, kThreads, 0, s>>>(lay, x, n, params, grad_out, grad_params, grad_x, touched); break;
    case 2: backward_kernel<2><<<grid, kThreads, 0, s>>>(lay, x, n, params, grad_out, grad_params, grad_x, touched); break;
    case 4: backward_kernel<4><<<grid, kThreads, 0, s>>>(lay, x, n, params, grad_out, grad_params, grad_x, touched); break;
    case 8: backward_kernel<8><<<grid, kThreads, 0, s>>>(lay, x, n, params, grad_out, grad_params, grad_x, touched); break;
    default: return "hashgrid backward: unsupported features_per_level";
  }
  return last_error("hashgrid backward kernel launch");
}

}  // namespace hashgrid
}  // namespace slc2
