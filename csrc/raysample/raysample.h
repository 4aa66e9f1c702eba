// Ray generation and depth-guided sampling (Co-SLAM, Wang et al., CVPR 2023), shared by the CPU and CUDA
// kernels. The per-ray arithmetic lives here once, as host/device inline functions, so both kernels and the
// pure-torch twin (python/slc2/ops/_torch_ref.py, "raysample" section) evaluate the same IEEE operations in
// the same order: that is what makes unperturbed native/twin parity exact, not merely close.
//
// Conventions (python/slc2/geometry): OpenCV camera axes, c2w poses given as row-major [3, 4] blocks, pixel
// centres at integer coordinates (no +0.5), camera-frame direction ((u - cx) / fx, (v - cy) / fy, 1) so the
// ray parameter t is z-depth.
#pragma once
#include <cstdint>

#include "common/devmath.h"

namespace slc2 {
namespace raysample {

// add / sub / mul / div: correctly rounded on both sides (common/devmath.h), so the CPU and CUDA kernels
// and the twin evaluate the same IEEE operations.

// Pinhole intrinsics; skew is rejected by the Python wrapper.
template <typename T>
struct Intrinsics {
  T fx, fy, cx, cy;
};

// Depth-guided sampling parameters. inv_u / inv_s are 1 / n_uniform and 1 / n_surface rounded in T
// (computed by the caller exactly as the twin computes them), so a sample costs a multiply, not a divide.
// With perturb, key0 / key1 are the jitter keys derived from the call's seed (jitter_keys below).
template <typename T>
struct SampleParams {
  int n_uniform, n_surface;
  T near, far, range;
  T inv_u, inv_s;
  bool perturb;
  uint32_t key0, key1;
};

// ---- jitter: a counter-based hash RNG --------------------------------------------------------------------
// The jitter of slot j (uniform slots first) of ray r is a pure function of (seed, r, j), so the kernels make
// it on the fly instead of reading an [N, S] array drawn in torch (that draw cost more than the sampling).
// The twin (_torch_ref.raysample_jitter) evaluates the same 32-bit integer arithmetic on int64 tensors; the
// multipliers are below 2^31 so that every product of a 32-bit value stays below 2^63 there (no overflow).
//   hash32: x ^= x >> 16; x *= 0x21f0aaad; x ^= x >> 15; x *= 0x735a2d97; x ^= x >> 15   (mod 2^32; a
//           two-round multiply-xorshift permutation of Wellons' hash-prospector family)
//   keys:   key0 = hash32(lo32(seed) ^ 0x6a09e667), key1 = hash32(hi32(seed) ^ 0xbb67ae85 ^ key0)
//           (the second constant keeps k_0 from cancelling to hash32(0) for every seed below 2^32, which
//           the plain hash32(hi32(seed) ^ key0) did: small counter seeds gave ray 0 the same jitter)
//   ray:    k_r = hash32(hash32(lo32(r) ^ key0) ^ hi32(r) ^ key1)
//   slot:   u = (hash32(k_r ^ (j * 0x9e3779b9 mod 2^32)) >> 8) * 2^-24, exact in float32, in [0, 1).
SLC2_HD uint32_t hash32(uint32_t x) {
  x ^= x >> 16;
  x *= 0x21f0aaadu;
  x ^= x >> 15;
  x *= 0x735a2d97u;
  x ^= x >> 15;
  return x;
}

inline void jitter_keys(uint64_t seed, uint32_t& key0, uint32_t& key1) {
  key0 = hash32(static_cast<uint32_t>(seed) ^ 0x6a09e667u);
  key1 = hash32(static_cast<uint32_t>(seed >> 32) ^ 0xbb67ae85u ^ key0);
}

SLC2_HD uint32_t ray_key(int64_t r, uint32_t key0, uint32_t key1) {
  const uint64_t ur = static_cast<uint64_t>(r);
  return hash32(hash32(static_cast<uint32_t>(ur) ^ key0) ^ static_cast<uint32_t>(ur >> 32) ^ key1);
}

template <typename T>
SLC2_HD T slot_jitter(uint32_t ray, int slot) {
  const uint32_t h = hash32(ray ^ (static_cast<uint32_t>(slot) * 0x9e3779b9u));
  // 24 bits: exact in float32; through int32 so that the CPU's jitter loop vectorises the conversion.
  return mul(static_cast<T>(static_cast<int32_t>(h >> 8)), static_cast<T>(1.0 / 16777216.0));
}

// The jitter sources ray_samples() takes: the stratum centre without perturbation, or ray r's hashed jitter.
template <typename T>
struct CentreJitter {
  SLC2_HD T operator()(int) const { return T(0.5); }
};
template <typename T>
struct HashJitter {
  uint32_t key;
  SLC2_HD T operator()(int slot) const { return slot_jitter<T>(key, slot); }
};

// seed: the call's 63-bit seed, used only with perturb.
template <typename T>
SampleParams<T> make_params(int n_uniform, int n_surface, double near, double far, double range, bool perturb,
                            uint64_t seed) {
  SampleParams<T> p;
  p.n_uniform = n_uniform;
  p.n_surface = n_surface;
  p.near = static_cast<T>(near);
  p.far = static_cast<T>(far);
  p.range = static_cast<T>(range);
  p.inv_u = n_uniform > 0 ? T(1) / static_cast<T>(n_uniform) : T(0);
  p.inv_s = n_surface > 0 ? T(1) / static_cast<T>(n_surface) : T(0);
  p.perturb = perturb;
  p.key0 = p.key1 = 0;
  if (perturb) jitter_keys(seed, p.key0, p.key1);
  return p;
}

// World-frame ray of pixel (u, v) under the row-major [3, 4] c2w block P: origin = P[:, 3],
// direction = P[:, :3] @ ((u - cx) / fx, (v - cy) / fy, 1), summed left to right like the twin.
template <typename T>
SLC2_HD void pixel_ray(T u, T v, const Intrinsics<T>& k, const T* P, T* o, T* d) {
  const T x = div(sub(u, k.cx), k.fx);
  const T y = div(sub(v, k.cy), k.fy);
  for (int i = 0; i < 3; ++i) {
    const T* r = P + 4 * i;
    d[i] = add(add(mul(r[0], x), mul(r[1], y)), r[2]);
    o[i] = r[3];
  }
}

// Valid measured depth: finite, positive and not beyond the far plane (Co-SLAM drops d <= 0; NaN holes and
// readings past `far` carry no surface either).
template <typename T>
SLC2_HD bool valid_depth(T d, T far) {
  return d == d && d > T(0) && d <= far;  // d == d is false for NaN; +inf fails d <= far
}

template <typename T>
SLC2_HD T clamp_to(T z, T lo, T hi) {
  return z < lo ? lo : (z > hi ? hi : z);
}

// k-th of n stratified samples on [lo, hi]: lo + (hi - lo) * ((k + u) * (1 / n)), u the jitter in [0, 1)
// (0.5, the bin centre, without perturbation), clamped to [near, far]. Monotone in k for fixed lo, hi,
// since every step is a monotone rounded operation.
template <typename T>
SLC2_HD T stratified(int k, T u, T lo, T span, T inv_n, T near, T far) {
  return clamp_to(add(lo, mul(span, mul(add(static_cast<T>(k), u), inv_n))), near, far);
}

// The surface band [lo, lo + span] of a ray: [d - range, d + range], or [near, far] without valid depth.
template <typename T>
SLC2_HD void surface_band(T depth, const SampleParams<T>& p, T& lo, T& span) {
  if (valid_depth(depth, p.far)) {
    lo = sub(depth, p.range);
    span = sub(add(depth, p.range), lo);
  } else {
    lo = p.near;
    span = sub(p.far, p.near);
  }
}

// The sorted t values of one ray, handed to emit(slot, t) in increasing order. n_uniform stratified samples
// on [near, far] plus n_surface stratified samples on [d - range, d + range]; a ray without valid depth gets
// n_surface further stratified samples on [near, far] instead. jitter(slot) gives the offset in [0, 1) of a
// slot (0..n_uniform-1 uniform, then surface): CentreJitter, or HashJitter{ray_key(r, ...)} with perturb
// (the CPU kernel reads the same values from a buffer it fills first). Both sets are sorted, so a
// two-pointer merge replaces the sort the twin does; ties emit equal values either way.
template <typename T, typename Jitter, typename Emit>
SLC2_HD void ray_samples(T depth, const SampleParams<T>& p, Jitter jitter, Emit emit) {
  const T span_u = sub(p.far, p.near);
  T lo_s, span_s;
  surface_band(depth, p, lo_s, span_s);
  const int nu = p.n_uniform, ns = p.n_surface;
  int i = 0, j = 0;
  T a = T(0), b = T(0);
  if (nu > 0) a = stratified(0, jitter(0), p.near, span_u, p.inv_u, p.near, p.far);
  if (ns > 0) b = stratified(0, jitter(nu), lo_s, span_s, p.inv_s, p.near, p.far);
  for (int k = 0; k < nu + ns; ++k) {
    if (j >= ns || (i < nu && a <= b)) {
      emit(k, a);
      if (++i < nu) a = stratified(i, jitter(i), p.near, span_u, p.inv_u, p.near, p.far);
    } else {
      emit(k, b);
      if (++j < ns) b = stratified(j, jitter(nu + j), lo_s, span_s, p.inv_s, p.near, p.far);
    }
  }
}

// ---- CPU (OpenMP) entry points: raw host pointers, C-contiguous ----------------------------------------
// n_threads: the most OpenMP threads to use (slc2._backend.num_threads()); small batches run on one.
// pixels [n, 2] (u, v); c2w [n_poses, 3, 4] with n_poses 1 (shared) or n (per ray); origins, dirs [n, 3].
template <typename T>
void pixel_rays_cpu(int64_t n, const T* pixels, Intrinsics<T> k, const T* c2w, int64_t n_poses, T* origins,
                    T* dirs, int n_threads);

// depth [n]; t [n, S] with S = n_uniform + n_surface.
template <typename T>
void depth_samples_cpu(int64_t n, const T* depth, SampleParams<T> p, T* t, int n_threads);

// The fused step: rays, sorted samples and points [n, S, 3] = origin + dir * t in one pass.
template <typename T>
void rays_and_samples_cpu(int64_t n, const T* pixels, Intrinsics<T> k, const T* c2w, int64_t n_poses,
                          const T* depth, SampleParams<T> p, T* origins, T* dirs, T* t,
                          T* points, int n_threads);

// Gradient of a loss w.r.t. the c2w blocks [n_poses, 3, 4] given its gradients w.r.t. origins, dirs [n, 3]
// and points [n, S, 3] (each may be nullptr: no gradient): points = o + d * t fold into o and d, then
// d = R @ dir_cam, o = translation. A shared pose sums over rays in double, per thread in a fixed order, so
// the result does not depend on scheduling.
template <typename T>
void pose_grad_cpu(int64_t n, const T* pixels, Intrinsics<T> k, int64_t n_poses, int64_t S, const T* t,
                   const T* grad_o, const T* grad_d, const T* grad_points, T* grad_c2w, int n_threads);

// ---- CUDA entry points: device pointers, enqueued on `stream` (a cudaStream_t), asynchronous ------------
// Throw std::runtime_error when the launch fails. Defined in raysample_cuda.cu.
template <typename T>
void pixel_rays_cuda(int64_t n, const T* pixels, Intrinsics<T> k, const T* c2w, int64_t n_poses, T* origins,
                     T* dirs, void* stream);
template <typename T>
void depth_samples_cuda(int64_t n, const T* depth, SampleParams<T> p, T* t, void* stream);
template <typename T>
void rays_and_samples_cuda(int64_t n, const T* pixels, Intrinsics<T> k, const T* c2w, int64_t n_poses,
                           const T* depth, SampleParams<T> p, T* origins, T* dirs, T* t,
                           T* points, void* stream);

}  // namespace raysample
}  // namespace slc2
