// pybind11 bindings of the hashgrid kernels. The Python wrapper (slc2.ops.hashgrid) allocates every output
// and passes the level layout from slc2.ops.hashgrid.level_layout; the checks here guard the memory
// safety of the kernels against a wrong call, not user input (the wrapper has already validated that).
#include <cstdint>

#include "bindings/common.h"
#include "hashgrid/hashgrid.h"

namespace slc2 {
namespace {

using hashgrid::Layout;

py::ssize_t check_points(const carray<float>& x) {
  check_shape(x, "x", {-1, 3});
  return x.shape(0);
}

void check_params(const carray<float>& params, const char* name) {
  check_shape(params, name, {-1, -1});
}

void check_threads(int n_threads) {
  if (n_threads < 1) throw std::invalid_argument("n_threads: expected >= 1, got " + std::to_string(n_threads));
}

#ifdef SLC2_WITH_CUDA
const float* cptr(std::uintptr_t p) { return reinterpret_cast<const float*>(p); }
float* mptr(std::uintptr_t p) { return reinterpret_cast<float*>(p); }
#endif

}  // namespace

Layout hashgrid_layout(const carray<float>& scale, const carray<uint32_t>& res, const carray<uint32_t>& offset,
                       const carray<uint32_t>& size, int64_t n_entries, int n_features) {
  const py::ssize_t L = scale.size();
  check_shape(scale, "scale", {-1});
  check_shape(res, "resolution", {L});
  check_shape(offset, "offset", {L});
  check_shape(size, "size", {L});
  Layout lay;
  const std::string err = hashgrid::make_layout(static_cast<int>(L), n_features, n_entries, scale.data(),
                                                res.data(), offset.data(), size.data(), &lay);
  if (!err.empty()) throw std::invalid_argument("hashgrid layout: " + err);
  return lay;
}

void bind_hashgrid(py::module_& m) {
  m.def(
      "hashgrid_forward",
      [](const carray<float>& x, const carray<float>& params, const carray<float>& scale,
         const carray<uint32_t>& res, const carray<uint32_t>& offset, const carray<uint32_t>& size,
         carray<float> out, int n_threads) {
        check_threads(n_threads);
        const py::ssize_t n = check_points(x);
        check_params(params, "params");
        const Layout lay = hashgrid_layout(scale, res, offset, size, params.shape(0), static_cast<int>(params.shape(1)));
        check_shape(out, "out", {n, py::ssize_t(lay.n_levels) * lay.n_features});
        float* o = out.mutable_data();
        py::gil_scoped_release nogil;
        hashgrid::forward_cpu(lay, x.data(), n, params.data(), o, n_threads);
      },
      py::arg("x"), py::arg("params"), py::arg("scale"), py::arg("resolution"), py::arg("offset"),
      py::arg("size"), py::arg("out").noconvert(), py::arg("n_threads"),
      "Hash-grid forward on the CPU. x [N, 3] f32, params [E, F] f32, level layout arrays [L]; writes out "
      "[N, L*F] (float32, C-contiguous, not converted) with at most n_threads OpenMP threads.");

  m.def(
      "hashgrid_backward",
      [](const carray<float>& x, const carray<float>& params, const carray<float>& grad_out,
         const carray<float>& scale, const carray<uint32_t>& res, const carray<uint32_t>& offset,
         const carray<uint32_t>& size, py::object grad_params, py::object grad_x, py::object touched,
         int n_threads) {
        check_threads(n_threads);
        const py::ssize_t n = check_points(x);
        check_params(params, "params");
        const Layout lay = hashgrid_layout(scale, res, offset, size, params.shape(0), static_cast<int>(params.shape(1)));
        check_shape(grad_out, "grad_out", {n, py::ssize_t(lay.n_levels) * lay.n_features});
        carray<float> gp_arr, gx_arr;
        carray<uint8_t> mask_arr;
        float* gp = borrow_mutable(grad_params, "grad_params", {params.shape(0), params.shape(1)}, &gp_arr);
        float* gx = borrow_mutable(grad_x, "grad_x", {n, 3}, &gx_arr);
        uint8_t* mask = borrow_mutable(touched, "touched", {params.shape(0)}, &mask_arr);
        py::gil_scoped_release nogil;
        hashgrid::backward_cpu(lay, x.data(), n, params.data(), grad_out.data(), gp, gx, mask, n_threads);
      },
      py::arg("x"), py::arg("params"), py::arg("grad_out"), py::arg("scale"), py::arg("resolution"),
      py::arg("offset"), py::arg("size"), py::arg("grad_params"), py::arg("grad_x"), py::arg("touched"),
      py::arg("n_threads"),
      "Hash-grid backward on the CPU: unless None, adds dL/dparams into grad_params [E, F] (caller zeroes it), "
      "overwrites grad_x [N, 3] with dL/dx (zero where x was clamped) and sets touched[r] = 1 (uint8 [E]) on "
      "every row it added to.");

  m.def(
      "hashgrid_adam_rows",
      [](py::object params, py::object grad, py::object exp_avg, py::object exp_avg_sq, py::object touched,
         int64_t step, double lr, double beta1, double beta2, double eps, int n_threads) {
        check_threads(n_threads);
        if (step < 1) throw std::invalid_argument("step: expected >= 1, got " + std::to_string(step));
        carray<float> p_arr, g_arr, m_arr, v_arr;
        carray<uint8_t> t_arr;
        float* p = borrow_mutable(params, "params", {-1, -1}, &p_arr);
        if (p == nullptr) throw std::invalid_argument("params: expected an array, got None");
        const py::ssize_t E = p_arr.shape(0), F = p_arr.shape(1);
        if (F != 1 && F != 2 && F != 4 && F != 8)
          throw std::invalid_argument("params: expected 1, 2, 4 or 8 columns, got " + std::to_string(F));
        float* g = borrow_mutable(grad, "grad", {E, F}, &g_arr);
        float* m = borrow_mutable(exp_avg, "exp_avg", {E, F}, &m_arr);
        float* v = borrow_mutable(exp_avg_sq, "exp_avg_sq", {E, F}, &v_arr);
        uint8_t* t = borrow_mutable(touched, "touched", {E}, &t_arr);
        if (g == nullptr || m == nullptr || v == nullptr || t == nullptr)
          throw std::invalid_argument("grad, exp_avg, exp_avg_sq, touched: expected arrays, got None");
        py::gil_scoped_release nogil;
        return hashgrid::adam_rows_cpu(p, g, m, v, t, E, static_cast<int>(F), step, float(lr), float(beta1),
                                       float(beta2), float(eps), n_threads);
      },
      py::arg("params"), py::arg("grad"), py::arg("exp_avg"), py::arg("exp_avg_sq"), py::arg("touched"),
      py::arg("step"), py::arg("lr"), py::arg("beta1"), py::arg("beta2"), py::arg("eps"), py::arg("n_threads"),
      "Adam step on the rows with touched[r] != 0 of params [E, F] (float32, in place, with grad, exp_avg, "
      "exp_avg_sq [E, F]); zeroes those rows of grad and touched. Returns the number of rows updated.");

#ifdef SLC2_WITH_CUDA
  m.def(
      "hashgrid_forward_cuda",
      [](std::uintptr_t x, int64_t n, std::uintptr_t params, int64_t n_entries, int n_features,
         const carray<float>& scale, const carray<uint32_t>& res, const carray<uint32_t>& offset,
         const carray<uint32_t>& size, std::uintptr_t out, std::uintptr_t stream) {
        if (n < 0) throw std::invalid_argument("n must be >= 0");
        const Layout lay = hashgrid_layout(scale, res, offset, size, n_entries, n_features);
        std::string err;
        {
          py::gil_scoped_release nogil;
          err = hashgrid::forward_cuda(lay, cptr(x), n, cptr(params), mptr(out), reinterpret_cast<void*>(stream));
        }
        if (!err.empty()) throw std::runtime_error(err);
      },
      py::arg("x"), py::arg("n"), py::arg("params"), py::arg("n_entries"), py::arg("n_features"),
      py::arg("scale"), py::arg("resolution"), py::arg("offset"), py::arg("size"), py::arg("out"),
      py::arg("stream"),
      "Hash-grid forward on the GPU: raw device pointers (x [N, 3], params [E, F], out [N, L*F], float32, "
      "contiguous) and a cudaStream_t, all as integers; asynchronous on that stream.");

  m.def(
      "hashgrid_backward_cuda",
      [](std::uintptr_t x, int64_t n, std::uintptr_t params, int64_t n_entries, int n_features,
         std::uintptr_t grad_out, const carray<float>& scale, const carray<uint32_t>& res,
         const carray<uint32_t>& offset, const carray<uint32_t>& size, std::uintptr_t grad_params,
         std::uintptr_t grad_x, std::uintptr_t touched, std::uintptr_t stream) {
        if (n < 0) throw std::invalid_argument("n must be >= 0");
        const Layout lay = hashgrid_layout(scale, res, offset, size, n_entries, n_features);
        std::string err;
        {
          py::gil_scoped_release nogil;
          err = hashgrid::backward_cuda(lay, cptr(x), n, cptr(params), cptr(grad_out),
                                        grad_params == 0 ? nullptr : mptr(grad_params),
                                        grad_x == 0 ? nullptr : mptr(grad_x),
                                        touched == 0 ? nullptr : reinterpret_cast<uint8_t*>(touched),
                                        reinterpret_cast<void*>(stream));
        }
        if (!err.empty()) throw std::runtime_error(err);
      },
      py::arg("x"), py::arg("n"), py::arg("params"), py::arg("n_entries"), py::arg("n_features"),
      py::arg("grad_out"), py::arg("scale"), py::arg("resolution"), py::arg("offset"), py::arg("size"),
      py::arg("grad_params"), py::arg("grad_x"), py::arg("touched"), py::arg("stream"),
      "Hash-grid backward on the GPU: atomically adds dL/dparams into grad_params [E, F] and dL/dx into "
      "grad_x [N, 3] (a pointer of 0 skips either; the caller zeroes both) and sets touched[r] = 1 (uint8 [E], "
      "0 skips) on the rows written. Asynchronous on `stream`.");
#endif
}

}  // namespace slc2
