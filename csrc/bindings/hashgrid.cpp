// pybind11 bindings of the hashgrid kernels. The Python wrapper (slc2.ops.hashgrid) allocates every output
// and passes the level layout from slc2.ops.hashgrid.level_layout; the checks here guard the memory
// safety of the kernels against a wrong call, not user input (the wrapper has already validated that).
#include <cstdint>

#include "bindings/common.h"
#include "hashgrid/hashgrid.h"

namespace slc2 {
namespace {

using hashgrid::Layout;

Layout layout_from(const carray<float>& scale, const carray<uint32_t>& res, const carray<uint32_t>& offset,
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

py::ssize_t check_points(const carray<float>& x) {
  check_shape(x, "x", {-1, 3});
  return x.shape(0);
}

void check_params(const carray<float>& params, const char* name) {
  check_shape(params, name, {-1, -1});
}

// An output array, or None: borrowed without conversion, since a converted copy would silently drop the
// result.
float* borrow_output(const py::object& obj, const char* name, std::vector<py::ssize_t> shape, carray<float>* keep) {
  if (obj.is_none()) return nullptr;
  if (!carray<float>::check_(obj))
    throw std::invalid_argument(std::string(name) + ": expected a C-contiguous float32 array or None");
  *keep = obj.cast<carray<float>>();
  check_shape(*keep, name, shape);
  return keep->mutable_data();
}

#ifdef SLC2_WITH_CUDA
const float* cptr(std::uintptr_t p) { return reinterpret_cast<const float*>(p); }
float* mptr(std::uintptr_t p) { return reinterpret_cast<float*>(p); }
#endif

}  // namespace

void bind_hashgrid(py::module_& m) {
  m.def(
      "hashgrid_forward",
      [](const carray<float>& x, const carray<float>& params, const carray<float>& scale,
         const carray<uint32_t>& res, const carray<uint32_t>& offset, const carray<uint32_t>& size,
         carray<float> out) {
        const py::ssize_t n = check_points(x);
        check_params(params, "params");
        const Layout lay = layout_from(scale, res, offset, size, params.shape(0), static_cast<int>(params.shape(1)));
        check_shape(out, "out", {n, py::ssize_t(lay.n_levels) * lay.n_features});
        float* o = out.mutable_data();
        py::gil_scoped_release nogil;
        hashgrid::forward_cpu(lay, x.data(), n, params.data(), o);
      },
      py::arg("x"), py::arg("params"), py::arg("scale"), py::arg("resolution"), py::arg("offset"),
      py::arg("size"), py::arg("out").noconvert(),
      "Hash-grid forward on the CPU. x [N, 3] f32, params [E, F] f32, level layout arrays [L]; writes out "
      "[N, L*F] (float32, C-contiguous, not converted).");

  m.def(
      "hashgrid_backward",
      [](const carray<float>& x, const carray<float>& params, const carray<float>& grad_out,
         const carray<float>& scale, const carray<uint32_t>& res, const carray<uint32_t>& offset,
         const carray<uint32_t>& size, py::object grad_params, py::object grad_x) {
        const py::ssize_t n = check_points(x);
        check_params(params, "params");
        const Layout lay = layout_from(scale, res, offset, size, params.shape(0), static_cast<int>(params.shape(1)));
        check_shape(grad_out, "grad_out", {n, py::ssize_t(lay.n_levels) * lay.n_features});
        carray<float> gp_arr, gx_arr;
        float* gp = borrow_output(grad_params, "grad_params", {params.shape(0), params.shape(1)}, &gp_arr);
        float* gx = borrow_output(grad_x, "grad_x", {n, 3}, &gx_arr);
        py::gil_scoped_release nogil;
        hashgrid::backward_cpu(lay, x.data(), n, params.data(), grad_out.data(), gp, gx);
      },
      py::arg("x"), py::arg("params"), py::arg("grad_out"), py::arg("scale"), py::arg("resolution"),
      py::arg("offset"), py::arg("size"), py::arg("grad_params"), py::arg("grad_x") = py::none(),
      "Hash-grid backward on the CPU: unless None, adds dL/dparams into grad_params [E, F] (caller zeroes it) "
      "and overwrites grad_x [N, 3] with dL/dx (zero where x was clamped).");

#ifdef SLC2_WITH_CUDA
  m.def(
      "hashgrid_forward_cuda",
      [](std::uintptr_t x, int64_t n, std::uintptr_t params, int64_t n_entries, int n_features,
         const carray<float>& scale, const carray<uint32_t>& res, const carray<uint32_t>& offset,
         const carray<uint32_t>& size, std::uintptr_t out, std::uintptr_t stream) {
        if (n < 0) throw std::invalid_argument("n must be >= 0");
        const Layout lay = layout_from(scale, res, offset, size, n_entries, n_features);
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
         std::uintptr_t grad_x, std::uintptr_t stream) {
        if (n < 0) throw std::invalid_argument("n must be >= 0");
        const Layout lay = layout_from(scale, res, offset, size, n_entries, n_features);
        std::string err;
        {
          py::gil_scoped_release nogil;
          err = hashgrid::backward_cuda(lay, cptr(x), n, cptr(params), cptr(grad_out),
                                        grad_params == 0 ? nullptr : mptr(grad_params),
                                        grad_x == 0 ? nullptr : mptr(grad_x), reinterpret_cast<void*>(stream));
        }
        if (!err.empty()) throw std::runtime_error(err);
      },
      py::arg("x"), py::arg("n"), py::arg("params"), py::arg("n_entries"), py::arg("n_features"),
      py::arg("grad_out"), py::arg("scale"), py::arg("resolution"), py::arg("offset"), py::arg("size"),
      py::arg("grad_params"), py::arg("grad_x"), py::arg("stream"),
      "Hash-grid backward on the GPU: atomically adds dL/dparams into grad_params [E, F] and dL/dx into "
      "grad_x [N, 3] (a pointer of 0 skips either); the caller zeroes both. Asynchronous on `stream`.");
#endif
}

}  // namespace slc2
