// CPU (OpenMP) kernels of ray generation and depth-guided sampling; the arithmetic is in raysample.h.
// (A variant that fills both sorted sets first and merges branch-free was measured no faster: the merge's
// dependency chain, not the arithmetic, bounds a ray, so the CPU shares ray_samples() with the GPU.)
#include "raysample/raysample.h"

#include <cstddef>
#include <cstdint>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace slc2 {
namespace raysample {

namespace {
// Rays are independent and cost the same, so a static schedule splits them evenly without bookkeeping.
// Small batches (tracking uses ~1k rays) are not worth waking the thread team for.
constexpr int64_t kParallelMin = 2048;

// The team size for n rays under the caller's budget: one thread below kParallelMin, and at least
// kParallelMin / 2 rays per thread above it.
int team(int64_t n, int budget) {
  if (n < kParallelMin || budget <= 1) return 1;
  const int64_t useful = n / (kParallelMin / 2);
  return static_cast<int>(useful < budget ? useful : budget);
}

// Runs ray_samples() for ray r. With perturb, the ray's jitter is hashed into buf [S] first: a loop without
// dependencies that the compiler vectorises, where hashing inside the merge sat on its dependency chain.
template <typename T, typename Emit>
inline void ray_samples_at(int64_t r, T depth, const SampleParams<T>& p, T* buf, Emit emit) {
  if (!p.perturb) {
    ray_samples(depth, p, CentreJitter<T>{}, emit);
    return;
  }
  const uint32_t key = ray_key(r, p.key0, p.key1);
  const int S = p.n_uniform + p.n_surface;
  for (int s = 0; s < S; ++s) buf[s] = slot_jitter<T>(key, s);
  ray_samples(depth, p, [buf](int s) { return buf[s]; }, emit);
}
}  // namespace

template <typename T>
void pixel_rays_cpu(int64_t n, const T* pixels, Intrinsics<T> k, const T* c2w, int64_t n_poses, T* origins,
                    T* dirs, int n_threads) {
  const bool per_ray = n_poses > 1;
  const int nt = team(n, n_threads);
#pragma omp parallel for schedule(static) num_threads(nt) if (nt > 1)
  for (int64_t r = 0; r < n; ++r) {
    const T* P = c2w + (per_ray ? 12 * r : 0);
    pixel_ray(pixels[2 * r], pixels[2 * r + 1], k, P, origins + 3 * r, dirs + 3 * r);
  }
}

template <typename T>
void depth_samples_cpu(int64_t n, const T* depth, SampleParams<T> p, T* t, int n_threads) {
  const int64_t S = p.n_uniform + p.n_surface;
  const int nt = team(n, n_threads);
#pragma omp parallel num_threads(nt) if (nt > 1)
  {
    std::vector<T> buf(S);
#pragma omp for schedule(static)
    for (int64_t r = 0; r < n; ++r) {
      T* tr = t + S * r;
      ray_samples_at(r, depth[r], p, buf.data(), [tr](int s, T z) { tr[s] = z; });
    }
  }
}

template <typename T>
void rays_and_samples_cpu(int64_t n, const T* pixels, Intrinsics<T> k, const T* c2w, int64_t n_poses,
                          const T* depth, SampleParams<T> p, T* origins, T* dirs, T* t,
                          T* points, int n_threads) {
  const bool per_ray = n_poses > 1;
  const int64_t S = p.n_uniform + p.n_surface;
  const int nt = team(n, n_threads);
#pragma omp parallel num_threads(nt) if (nt > 1)
  {
    std::vector<T> buf(S);
#pragma omp for schedule(static)
    for (int64_t r = 0; r < n; ++r) {
      const T* P = c2w + (per_ray ? 12 * r : 0);
      T o[3], d[3];
      pixel_ray(pixels[2 * r], pixels[2 * r + 1], k, P, o, d);
      for (int i = 0; i < 3; ++i) {
        origins[3 * r + i] = o[i];
        dirs[3 * r + i] = d[i];
      }
      T* tr = t + S * r;
      T* pr = points + 3 * S * r;
      ray_samples_at(r, depth[r], p, buf.data(), [&](int s, T z) {
        tr[s] = z;
        for (int i = 0; i < 3; ++i) pr[3 * s + i] = add(o[i], mul(d[i], z));
      });
    }
  }
}

namespace {
// The folded gradients of one ray: go = grad_o + sum_s grad_p[s], gd = grad_d + sum_s grad_p[s] * t[s].
template <typename T>
inline void ray_grads(int64_t r, int64_t S, const T* t, const T* grad_o, const T* grad_d, const T* grad_points,
                      T* go, T* gd) {
  for (int i = 0; i < 3; ++i) {
    go[i] = grad_o ? grad_o[3 * r + i] : T(0);
    gd[i] = grad_d ? grad_d[3 * r + i] : T(0);
  }
  if (!grad_points) return;
  const T* gp = grad_points + 3 * S * r;
  const T* tr = t + S * r;
  for (int64_t s = 0; s < S; ++s) {
    for (int i = 0; i < 3; ++i) {
      go[i] += gp[3 * s + i];
      gd[i] += gp[3 * s + i] * tr[s];
    }
  }
}
}  // namespace

template <typename T>
void pose_grad_cpu(int64_t n, const T* pixels, Intrinsics<T> k, int64_t n_poses, int64_t S, const T* t,
                   const T* grad_o, const T* grad_d, const T* grad_points, T* grad_c2w, int budget) {
  const int n_threads = team(n, budget);
  if (n_poses > 1) {
#pragma omp parallel for schedule(static) num_threads(n_threads) if (n_threads > 1)
    for (int64_t r = 0; r < n; ++r) {
      T go[3], gd[3];
      ray_grads(r, S, t, grad_o, grad_d, grad_points, go, gd);
      const T dc[3] = {div(sub(pixels[2 * r], k.cx), k.fx), div(sub(pixels[2 * r + 1], k.cy), k.fy), T(1)};
      T* g = grad_c2w + 12 * r;
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) g[4 * i + j] = gd[i] * dc[j];
        g[4 * i + 3] = go[i];
      }
    }
    return;
  }
  std::vector<double> partial(12 * static_cast<std::size_t>(n_threads), 0.0);
#pragma omp parallel num_threads(n_threads) if (n_threads > 1)
  {
    int tid = 0;
#ifdef _OPENMP
    tid = omp_get_thread_num();
#endif
    double* acc = partial.data() + 12 * tid;
#pragma omp for schedule(static)
    for (int64_t r = 0; r < n; ++r) {
      T go[3], gd[3];
      ray_grads(r, S, t, grad_o, grad_d, grad_points, go, gd);
      const double dc[3] = {double(div(sub(pixels[2 * r], k.cx), k.fx)), double(div(sub(pixels[2 * r + 1], k.cy), k.fy)),
                            1.0};
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) acc[4 * i + j] += double(gd[i]) * dc[j];
        acc[4 * i + 3] += double(go[i]);
      }
    }
  }
  for (int e = 0; e < 12; ++e) {
    double sum = 0.0;
    for (int th = 0; th < n_threads; ++th) sum += partial[12 * th + e];
    grad_c2w[e] = static_cast<T>(sum);
  }
}

#define SLC2_RAYSAMPLE_INSTANTIATE(T)                                                                     \
  template void pixel_rays_cpu<T>(int64_t, const T*, Intrinsics<T>, const T*, int64_t, T*, T*, int);      \
  template void depth_samples_cpu<T>(int64_t, const T*, SampleParams<T>, T*, int);                       \
  template void rays_and_samples_cpu<T>(int64_t, const T*, Intrinsics<T>, const T*, int64_t, const T*,   \
                                        SampleParams<T>, T*, T*, T*, T*, int);                          \
  template void pose_grad_cpu<T>(int64_t, const T*, Intrinsics<T>, int64_t, int64_t, const T*, const T*, \
                                 const T*, const T*, T*, int);
SLC2_RAYSAMPLE_INSTANTIATE(float)
SLC2_RAYSAMPLE_INSTANTIATE(double)
#undef SLC2_RAYSAMPLE_INSTANTIATE

}  // namespace raysample
}  // namespace slc2
