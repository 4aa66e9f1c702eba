// pybind11 bindings of the raysample kernels. CPU entry points take numpy arrays and return new ones;
// CUDA entry points take raw device pointers (uintptr_t) of buffers the Python wrapper allocated, plus the
// torch stream, so the module never links torch. Each function exists for float32 and float64 (pybind11
// picks the overload whose dtype matches without conversion first).
#include <pybind11/stl.h>

#include <cstdint>
#include <optional>

#include "bindings/common.h"
#include "raysample/raysample.h"

namespace slc2 {
namespace {

using raysample::Intrinsics;
using raysample::SampleParams;

void check_counts(int n_uniform, int n_surface, double near, double far, double range) {
  if (n_uniform < 0 || n_surface < 0 || n_uniform + n_surface < 1) {
    throw std::invalid_argument("n_uniform, n_surface: need n_uniform >= 0, n_surface >= 0 and a positive sum (got " +
                                std::to_string(n_uniform) + ", " + std::to_string(n_surface) + ")");
  }
  if (!(near >= 0.0 && far > near)) {
    throw std::invalid_argument("near, far: need 0 <= near < far (got " + std::to_string(near) + ", " +
                                std::to_string(far) + ")");
  }
  if (!(range >= 0.0)) throw std::invalid_argument("surface_range: need >= 0 (got " + std::to_string(range) + ")");
}

template <typename T>
int64_t check_rays(const carray<T>& pixels, const carray<T>& c2w) {
  check_shape(pixels, "pixels", {-1, 2});
  check_shape(c2w, "c2w", {-1, 3, 4});
  const int64_t n = pixels.shape(0), np = c2w.shape(0);
  if (np != 1 && np != n) {
    throw std::invalid_argument("c2w: expected 1 pose or one per ray (" + std::to_string(n) + "), got " +
                                std::to_string(np));
  }
  return n;
}

// The jitter seed of a perturbed call (None: no perturbation), as the wrapper draws it from the generator.
uint64_t check_seed(const std::optional<int64_t>& seed) {
  if (seed && *seed < 0) {
    throw std::invalid_argument("seed: expected None or 0 <= seed < 2**63, got " + std::to_string(*seed));
  }
  return seed ? static_cast<uint64_t>(*seed) : 0;
}

template <typename T>
SampleParams<T> params_of(int n_uniform, int n_surface, double near, double far, double range,
                          const std::optional<int64_t>& seed) {
  check_counts(n_uniform, n_surface, near, far, range);
  const uint64_t s = check_seed(seed);
  return raysample::make_params<T>(n_uniform, n_surface, near, far, range, seed.has_value(), s);
}

template <typename T>
void bind_cpu(py::module_& m) {
  m.def(
      "raysample_pixel_rays_cpu",
      [](const carray<T>& pixels, double fx, double fy, double cx, double cy, const carray<T>& c2w, int n_threads) {
        const int64_t n = check_rays(pixels, c2w);
        carray<T> origins({n, int64_t(3)}), dirs({n, int64_t(3)});
        const Intrinsics<T> k{T(fx), T(fy), T(cx), T(cy)};
        const T *pp = pixels.data(), *pc = c2w.data();
        T *po = origins.mutable_data(), *pd = dirs.mutable_data();
        const int64_t np = c2w.shape(0);
        {
          py::gil_scoped_release nogil;
          raysample::pixel_rays_cpu<T>(n, pp, k, pc, np, po, pd, n_threads);
        }
        return py::make_tuple(origins, dirs);
      },
      py::arg("pixels"), py::arg("fx"), py::arg("fy"), py::arg("cx"), py::arg("cy"), py::arg("c2w"), py::arg("n_threads"),
      "World rays of pixels [N, 2] under c2w [1 or N, 3, 4]: (origins [N, 3], dirs [N, 3]).");

  m.def(
      "raysample_depth_samples_cpu",
      [](const carray<T>& depth, const std::optional<int64_t>& seed, int n_uniform, int n_surface, double near,
         double far, double surface_range, int n_threads) {
        check_shape(depth, "depth", {-1});
        const auto p = params_of<T>(n_uniform, n_surface, near, far, surface_range, seed);
        const int64_t n = depth.shape(0), S = n_uniform + n_surface;
        carray<T> t({n, S});
        const T* pdep = depth.data();
        T* pt = t.mutable_data();
        {
          py::gil_scoped_release nogil;
          raysample::depth_samples_cpu<T>(n, pdep, p, pt, n_threads);
        }
        return t;
      },
      py::arg("depth"), py::arg("seed"), py::arg("n_uniform"), py::arg("n_surface"), py::arg("near"),
      py::arg("far"), py::arg("surface_range"), py::arg("n_threads"),
      "Sorted depth-guided samples t [N, n_uniform + n_surface] of depth [N]; jitter seed, or None for none.");

  m.def(
      "raysample_rays_and_samples_cpu",
      [](const carray<T>& pixels, double fx, double fy, double cx, double cy, const carray<T>& c2w,
         const carray<T>& depth, const std::optional<int64_t>& seed, int n_uniform, int n_surface, double near,
         double far, double surface_range, int n_threads) {
        const int64_t n = check_rays(pixels, c2w);
        check_shape(depth, "depth", {n});
        const auto p = params_of<T>(n_uniform, n_surface, near, far, surface_range, seed);
        const int64_t S = n_uniform + n_surface;
        carray<T> origins({n, int64_t(3)}), dirs({n, int64_t(3)}), t({n, S}), points({n, S, int64_t(3)});
        const Intrinsics<T> k{T(fx), T(fy), T(cx), T(cy)};
        const T *pp = pixels.data(), *pc = c2w.data(), *pdep = depth.data();
        T *po = origins.mutable_data(), *pd = dirs.mutable_data(), *pt = t.mutable_data(), *ppt = points.mutable_data();
        const int64_t np = c2w.shape(0);
        {
          py::gil_scoped_release nogil;
          raysample::rays_and_samples_cpu<T>(n, pp, k, pc, np, pdep, p, po, pd, pt, ppt, n_threads);
        }
        return py::make_tuple(origins, dirs, t, points);
      },
      py::arg("pixels"), py::arg("fx"), py::arg("fy"), py::arg("cx"), py::arg("cy"), py::arg("c2w"), py::arg("depth"),
      py::arg("seed"), py::arg("n_uniform"), py::arg("n_surface"), py::arg("near"), py::arg("far"),
      py::arg("surface_range"), py::arg("n_threads"),
      "Fused rays + samples: (origins [N, 3], dirs [N, 3], t [N, S], points [N, S, 3]).");

  m.def(
      "raysample_pose_grad_cpu",
      [](const carray<T>& pixels, double fx, double fy, double cx, double cy, int64_t n_poses,
         const std::optional<carray<T>>& t, const std::optional<carray<T>>& grad_origins,
         const std::optional<carray<T>>& grad_dirs, const std::optional<carray<T>>& grad_points, int n_threads) {
        check_shape(pixels, "pixels", {-1, 2});
        const int64_t n = pixels.shape(0);
        if (n_poses != 1 && n_poses != n) {
          throw std::invalid_argument("n_poses: expected 1 or one per ray (" + std::to_string(n) + "), got " +
                                      std::to_string(n_poses));
        }
        int64_t S = 0;
        const T *pt = nullptr, *pgp = nullptr;
        if (grad_points) {
          if (!t) throw std::invalid_argument("t: needed with grad_points");
          check_shape(*t, "t", {n, -1});
          S = t->shape(1);
          check_shape(*grad_points, "grad_points", {n, S, 3});
          pt = t->data();
          pgp = grad_points->data();
        }
        const T* pgo = nullptr;
        const T* pgd = nullptr;
        if (grad_origins) {
          check_shape(*grad_origins, "grad_origins", {n, 3});
          pgo = grad_origins->data();
        }
        if (grad_dirs) {
          check_shape(*grad_dirs, "grad_dirs", {n, 3});
          pgd = grad_dirs->data();
        }
        carray<T> grad({n_poses, int64_t(3), int64_t(4)});
        const Intrinsics<T> k{T(fx), T(fy), T(cx), T(cy)};
        const T* pp = pixels.data();
        T* pg = grad.mutable_data();
        {
          py::gil_scoped_release nogil;
          raysample::pose_grad_cpu<T>(n, pp, k, n_poses, S, pt, pgo, pgd, pgp, pg, n_threads);
        }
        return grad;
      },
      py::arg("pixels"), py::arg("fx"), py::arg("fy"), py::arg("cx"), py::arg("cy"), py::arg("n_poses"), py::arg("t"),
      py::arg("grad_origins"), py::arg("grad_dirs"), py::arg("grad_points"), py::arg("n_threads"),
      "Gradient w.r.t. c2w [n_poses, 3, 4] from those of origins/dirs [N, 3] and points [N, S, 3] (each or None).");
}

#ifdef SLC2_WITH_CUDA
template <typename T>
T* dptr(uintptr_t p) {
  return reinterpret_cast<T*>(p);
}

void check_elem(int element_size) {
  if (element_size != 4 && element_size != 8) {
    throw std::invalid_argument("element_size: expected 4 (float32) or 8 (float64), got " + std::to_string(element_size));
  }
}

void bind_cuda(py::module_& m) {
  m.def(
      "raysample_pixel_rays_cuda",
      [](int element_size, int64_t n, uintptr_t pixels, double fx, double fy, double cx, double cy, uintptr_t c2w,
         int64_t n_poses, uintptr_t origins, uintptr_t dirs, uintptr_t stream) {
        check_elem(element_size);
        void* s = reinterpret_cast<void*>(stream);
        py::gil_scoped_release nogil;
        if (element_size == 4) {
          raysample::pixel_rays_cuda<float>(n, dptr<float>(pixels), Intrinsics<float>{float(fx), float(fy), float(cx), float(cy)},
                                            dptr<float>(c2w), n_poses, dptr<float>(origins), dptr<float>(dirs), s);
        } else {
          raysample::pixel_rays_cuda<double>(n, dptr<double>(pixels), Intrinsics<double>{fx, fy, cx, cy}, dptr<double>(c2w),
                                             n_poses, dptr<double>(origins), dptr<double>(dirs), s);
        }
      },
      py::arg("element_size"), py::arg("n"), py::arg("pixels"), py::arg("fx"), py::arg("fy"), py::arg("cx"),
      py::arg("cy"), py::arg("c2w"), py::arg("n_poses"), py::arg("origins"), py::arg("dirs"), py::arg("stream"),
      "CUDA pixel_rays on device buffers (pointers as integers), enqueued on `stream`.");

  m.def(
      "raysample_depth_samples_cuda",
      [](int element_size, int64_t n, uintptr_t depth, const std::optional<int64_t>& seed, int n_uniform, int n_surface,
         double near, double far, double surface_range, uintptr_t t, uintptr_t stream) {
        check_elem(element_size);
        const auto pf = params_of<float>(n_uniform, n_surface, near, far, surface_range, seed);
        const auto pd = params_of<double>(n_uniform, n_surface, near, far, surface_range, seed);
        void* s = reinterpret_cast<void*>(stream);
        py::gil_scoped_release nogil;
        if (element_size == 4) {
          raysample::depth_samples_cuda<float>(n, dptr<float>(depth), pf, dptr<float>(t), s);
        } else {
          raysample::depth_samples_cuda<double>(n, dptr<double>(depth), pd, dptr<double>(t), s);
        }
      },
      py::arg("element_size"), py::arg("n"), py::arg("depth"), py::arg("seed"), py::arg("n_uniform"),
      py::arg("n_surface"), py::arg("near"), py::arg("far"), py::arg("surface_range"), py::arg("t"), py::arg("stream"),
      "CUDA depth_guided_samples on device buffers; jitter seed, or None for none.");

  m.def(
      "raysample_rays_and_samples_cuda",
      [](int element_size, int64_t n, uintptr_t pixels, double fx, double fy, double cx, double cy, uintptr_t c2w,
         int64_t n_poses, uintptr_t depth, const std::optional<int64_t>& seed, int n_uniform, int n_surface, double near,
         double far, double surface_range, uintptr_t origins, uintptr_t dirs, uintptr_t t, uintptr_t points,
         uintptr_t stream) {
        check_elem(element_size);
        const auto pf = params_of<float>(n_uniform, n_surface, near, far, surface_range, seed);
        const auto pd = params_of<double>(n_uniform, n_surface, near, far, surface_range, seed);
        void* s = reinterpret_cast<void*>(stream);
        py::gil_scoped_release nogil;
        if (element_size == 4) {
          raysample::rays_and_samples_cuda<float>(
              n, dptr<float>(pixels), Intrinsics<float>{float(fx), float(fy), float(cx), float(cy)}, dptr<float>(c2w),
              n_poses, dptr<float>(depth), pf, dptr<float>(origins),
              dptr<float>(dirs), dptr<float>(t), dptr<float>(points), s);
        } else {
          raysample::rays_and_samples_cuda<double>(
              n, dptr<double>(pixels), Intrinsics<double>{fx, fy, cx, cy}, dptr<double>(c2w), n_poses,
              dptr<double>(depth), pd, dptr<double>(origins),
              dptr<double>(dirs), dptr<double>(t), dptr<double>(points), s);
        }
      },
      py::arg("element_size"), py::arg("n"), py::arg("pixels"), py::arg("fx"), py::arg("fy"), py::arg("cx"),
      py::arg("cy"), py::arg("c2w"), py::arg("n_poses"), py::arg("depth"), py::arg("seed"), py::arg("n_uniform"),
      py::arg("n_surface"), py::arg("near"), py::arg("far"), py::arg("surface_range"), py::arg("origins"),
      py::arg("dirs"), py::arg("t"), py::arg("points"), py::arg("stream"),
      "CUDA fused rays + samples on device buffers; jitter seed, or None for none.");
}
#endif

}  // namespace

void bind_raysample(py::module_& m) {
  bind_cpu<float>(m);
  bind_cpu<double>(m);
#ifdef SLC2_WITH_CUDA
  bind_cuda(m);
#endif
}

}  // namespace slc2
