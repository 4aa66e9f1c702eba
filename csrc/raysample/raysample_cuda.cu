// CUDA kernels of ray generation and depth-guided sampling; the arithmetic is in raysample.h (one thread
// per ray: a ray's samples come out of a sequential merge, and S ~ 43 is too short to split profitably).
#include <cuda_runtime.h>

#include <stdexcept>
#include <string>

#include "raysample/raysample.h"

namespace slc2 {
namespace raysample {

namespace {

constexpr int kBlock = 256;

inline void check_launch(const char* what) {
  const cudaError_t err = cudaGetLastError();
  if (err != cudaSuccess) {
    throw std::runtime_error(std::string("raysample: CUDA launch of ") + what + " failed: " + cudaGetErrorString(err));
  }
}

inline unsigned grid_for(int64_t n) {
  // Grid-stride loops below cover any n; cap the grid so huge batches do not overflow gridDim.x.
  const int64_t blocks = (n + kBlock - 1) / kBlock;
  return static_cast<unsigned>(blocks < 65535 ? (blocks > 0 ? blocks : 1) : 65535);
}

template <typename T>
__global__ void pixel_rays_kernel(int64_t n, const T* __restrict__ pixels, Intrinsics<T> k,
                                  const T* __restrict__ c2w, bool per_ray, T* __restrict__ origins,
                                  T* __restrict__ dirs) {
  for (int64_t r = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; r < n;
       r += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    pixel_ray(pixels[2 * r], pixels[2 * r + 1], k, c2w + (per_ray ? 12 * r : 0), origins + 3 * r, dirs + 3 * r);
  }
}

template <typename T>
__global__ void depth_samples_kernel(int64_t n, const T* __restrict__ depth, SampleParams<T> p,
                                     T* __restrict__ t) {
  const int64_t S = p.n_uniform + p.n_surface;
  for (int64_t r = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; r < n;
       r += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    T* tr = t + S * r;
    const auto emit = [tr](int s, T z) { tr[s] = z; };
    if (p.perturb) {
      ray_samples(depth[r], p, HashJitter<T>{ray_key(r, p.key0, p.key1)}, emit);
    } else {
      ray_samples(depth[r], p, CentreJitter<T>{}, emit);
    }
  }
}

template <typename T>
__global__ void rays_and_samples_kernel(int64_t n, const T* __restrict__ pixels, Intrinsics<T> k,
                                        const T* __restrict__ c2w, bool per_ray, const T* __restrict__ depth,
                                        SampleParams<T> p, T* __restrict__ origins,
                                        T* __restrict__ dirs, T* __restrict__ t, T* __restrict__ points) {
  const int64_t S = p.n_uniform + p.n_surface;
  for (int64_t r = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; r < n;
       r += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    T o[3], d[3];
    pixel_ray(pixels[2 * r], pixels[2 * r + 1], k, c2w + (per_ray ? 12 * r : 0), o, d);
    for (int i = 0; i < 3; ++i) {
      origins[3 * r + i] = o[i];
      dirs[3 * r + i] = d[i];
    }
    T* tr = t + S * r;
    T* pr = points + 3 * S * r;
    const auto emit = [&](int s, T z) {
      tr[s] = z;
      for (int i = 0; i < 3; ++i) pr[3 * s + i] = add(o[i], mul(d[i], z));
    };
    // Hashing inline: a buffer of S jitters per thread would cost registers/local memory, the hash a few ops.
    if (p.perturb) {
      ray_samples(depth[r], p, HashJitter<T>{ray_key(r, p.key0, p.key1)}, emit);
    } else {
      ray_samples(depth[r], p, CentreJitter<T>{}, emit);
    }
  }
}

}  // namespace

template <typename T>
void pixel_rays_cuda(int64_t n, const T* pixels, Intrinsics<T> k, const T* c2w, int64_t n_poses, T* origins,
                     T* dirs, void* stream) {
  if (n <= 0) return;
  pixel_rays_kernel<T><<<grid_for(n), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(
      n, pixels, k, c2w, n_poses > 1, origins, dirs);
  check_launch("pixel_rays");
}

template <typename T>
void depth_samples_cuda(int64_t n, const T* depth, SampleParams<T> p, T* t, void* stream) {
  if (n <= 0 || p.n_uniform + p.n_surface <= 0) return;
  depth_samples_kernel<T><<<grid_for(n), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(n, depth, p, t);
  check_launch("depth_samples");
}

template <typename T>
void rays_and_samples_cuda(int64_t n, const T* pixels, Intrinsics<T> k, const T* c2w, int64_t n_poses,
                           const T* depth, SampleParams<T> p, T* origins, T* dirs, T* t,
                           T* points, void* stream) {
  if (n <= 0) return;
  rays_and_samples_kernel<T><<<grid_for(n), kBlock, 0, static_cast<cudaStream_t>(stream)>>>(
      n, pixels, k, c2w, n_poses > 1, depth, p, origins, dirs, t, points);
  check_launch("rays_and_samples");
}

#define SLC2_RAYSAMPLE_INSTANTIATE(T)                                                                        \
  template void pixel_rays_cuda<T>(int64_t, const T*, Intrinsics<T>, const T*, int64_t, T*, T*, void*);      \
  template void depth_samples_cuda<T>(int64_t, const T*, SampleParams<T>, T*, void*);                       \
  template void rays_and_samples_cuda<T>(int64_t, const T*, Intrinsics<T>, const T*, int64_t, const T*,     \
                                         SampleParams<T>, T*, T*, T*, T*, void*);
SLC2_RAYSAMPLE_INSTANTIATE(float)
SLC2_RAYSAMPLE_INSTANTIATE(double)
#undef SLC2_RAYSAMPLE_INSTANTIATE

}  // namespace raysample
}  // namespace slc2
