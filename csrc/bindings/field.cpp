// pybind11 bindings of the fused field (csrc/field/field.h). The Python wrapper (slc2.ops.field) allocates every
// output and packs the weights; the checks here guard the kernels' memory against a wrong call.
#include <cstdint>
#include <vector>

#include <pybind11/stl.h>

#include "bindings/common.h"
#include "field/field.h"

namespace slc2 {
namespace {

// arch: [L*F, bins, feature, hidden, geo_layers, color_layers, sem_layers, n_classes] (FieldConfig's sizes).
field::Arch arch_from(const std::vector<int>& a, const carray<float>& weights) {
  if (a.size() != 8) throw std::invalid_argument("arch: expected 8 sizes");
  field::Arch arch;
  const std::string err = field::make_arch(a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], &arch);
  if (!err.empty()) throw std::invalid_argument("field arch: " + err);
  check_shape(weights, "weights", {py::ssize_t(arch.n_weights)});
  return arch;
}

template <typename T>
const T* borrow_const(const py::object& obj, const char* name, std::vector<py::ssize_t> shape, carray<T>* keep) {
  if (obj.is_none()) return nullptr;
  *keep = obj.cast<carray<T>>();
  check_shape(*keep, name, shape);
  return keep->data();
}

// What both calls check: threads, shapes, the level layout against the table, the architecture against the
// weights and the codes.
struct Checked {
  py::ssize_t n;
  hashgrid::Layout lay;
  field::Arch arch;
};

Checked check_inputs(const carray<float>& u, const carray<float>& table, const carray<float>& scale,
                     const carray<uint32_t>& res, const carray<uint32_t>& offset, const carray<uint32_t>& size,
                     const carray<float>& weights, const std::vector<int>& arch_sizes, const carray<float>& code,
                     int n_threads) {
  if (n_threads < 1) throw std::invalid_argument("n_threads: expected >= 1");
  check_shape(u, "u", {-1, 3});
  check_shape(table, "table", {-1, -1});
  Checked in{u.shape(0), hashgrid_layout(scale, res, offset, size, table.shape(0), static_cast<int>(table.shape(1))),
             arch_from(arch_sizes, weights)};
  if (in.arch.lf != in.lay.n_levels * in.lay.n_features)
    throw std::invalid_argument("arch: L*F differs from the table's");
  check_shape(code, "code", {in.n, in.arch.lf});
  return in;
}

}  // namespace

void bind_field(py::module_& m) {
  m.def(
      "field_forward",
      [](const carray<float>& u, const carray<float>& table, const carray<float>& scale, const carray<uint32_t>& res,
         const carray<uint32_t>& offset, const carray<uint32_t>& size, const carray<float>& weights,
         const std::vector<int>& arch_sizes, carray<float> code, carray<float> sdf, carray<float> rgb,
         py::object logits, py::object jac, py::object acts, int n_threads) {
        const Checked in = check_inputs(u, table, scale, res, offset, size, weights, arch_sizes, code, n_threads);
        const py::ssize_t n = in.n;
        const hashgrid::Layout& lay = in.lay;
        const field::Arch& arch = in.arch;
        check_shape(sdf, "sdf", {n});
        check_shape(rgb, "rgb", {n, 3});
        carray<float> lg_arr;
        float* lg = borrow_mutable(logits, "logits", {n, arch.has_sem ? arch.sem.width_out() : 0}, &lg_arr);
        if (lg != nullptr && !arch.has_sem) throw std::invalid_argument("logits: the field has no SemNet");
        carray<float> j_arr;
        float* jc = borrow_mutable(jac, "jac", {n, arch.lf, 3}, &j_arr);
        carray<float> a_arr;
        const py::ssize_t n_blocks = (n + field::kBlock - 1) / field::kBlock;
        float* ac = borrow_mutable(acts, "acts", {n_blocks, py::ssize_t(field::act_floats(arch))}, &a_arr);
        float *c = code.mutable_data(), *s = sdf.mutable_data(), *r = rgb.mutable_data();
        py::gil_scoped_release nogil;
        field::forward_cpu(lay, arch, u.data(), n, table.data(), weights.data(), c, s, r, lg, jc, ac, n_threads);
      },
      py::arg("u"), py::arg("table"), py::arg("scale"), py::arg("resolution"), py::arg("offset"), py::arg("size"),
      py::arg("weights"), py::arg("arch"), py::arg("code").noconvert(), py::arg("sdf").noconvert(),
      py::arg("rgb").noconvert(), py::arg("logits"), py::arg("jac"), py::arg("acts"), py::arg("n_threads"),
      "Fused field forward on the CPU (csrc/field/field.h): writes code [N, L*F], sdf [N], rgb [N, 3] and, "
      "unless None, logits [N, C], jac [N, L*F, 3] (d code / d u) and acts [blocks, act floats] (the "
      "activations, for the backward).");

  m.def(
      "field_backward",
      [](const carray<float>& u, const carray<float>& table, const carray<float>& scale, const carray<uint32_t>& res,
         const carray<uint32_t>& offset, const carray<uint32_t>& size, const carray<float>& weights,
         const std::vector<int>& arch_sizes, const carray<float>& code, py::object jac, py::object acts,
         py::object grad_sdf, py::object grad_rgb, py::object grad_logits, py::object grad_weights,
         py::object grad_table, py::object touched,
         py::object grad_u, int n_threads) {
        const Checked in = check_inputs(u, table, scale, res, offset, size, weights, arch_sizes, code, n_threads);
        const py::ssize_t n = in.n;
        const hashgrid::Layout& lay = in.lay;
        const field::Arch& arch = in.arch;
        const py::ssize_t C = arch.has_sem ? arch.sem.width_out() : 0;
        carray<float> j_arr, gs_arr, gr_arr, gl_arr, gw_arr, gt_arr, gu_arr;
        carray<uint8_t> t_arr;
        const float* jc = borrow_const(jac, "jac", {n, arch.lf, 3}, &j_arr);
        carray<float> a_arr;
        const py::ssize_t n_blocks = (n + field::kBlock - 1) / field::kBlock;
        const float* ac = borrow_const(acts, "acts", {n_blocks, py::ssize_t(field::act_floats(arch))}, &a_arr);
        const float* gs = borrow_const(grad_sdf, "grad_sdf", {n}, &gs_arr);
        const float* gr = borrow_const(grad_rgb, "grad_rgb", {n, 3}, &gr_arr);
        const float* gl = borrow_const(grad_logits, "grad_logits", {n, C}, &gl_arr);
        float* gw = borrow_mutable(grad_weights, "grad_weights", {py::ssize_t(arch.n_weights)}, &gw_arr);
        float* gt = borrow_mutable(grad_table, "grad_table", {table.shape(0), table.shape(1)}, &gt_arr);
        uint8_t* tc = borrow_mutable(touched, "touched", {table.shape(0)}, &t_arr);
        float* gu = borrow_mutable(grad_u, "grad_u", {n, 3}, &gu_arr);
        py::gil_scoped_release nogil;
        field::backward_cpu(lay, arch, u.data(), n, table.data(), weights.data(), code.data(), jc, ac, gs, gr, gl, gw,
                            gt, tc, gu, n_threads);
      },
      py::arg("u"), py::arg("table"), py::arg("scale"), py::arg("resolution"), py::arg("offset"), py::arg("size"),
      py::arg("weights"), py::arg("arch"), py::arg("code"), py::arg("jac"), py::arg("acts"), py::arg("grad_sdf"),
      py::arg("grad_rgb"),
      py::arg("grad_logits"), py::arg("grad_weights"), py::arg("grad_table"), py::arg("touched"), py::arg("grad_u"),
      py::arg("n_threads"),
      "Fused field backward on the CPU: grad_weights [W] and grad_u [N, 3] overwritten, grad_table [E, F] added "
      "into (rows marked in touched [E] uint8); any output may be None; jac: the forward's (or None).");

  m.def(
      "field_sizes",
      [](const std::vector<int>& a) {
        if (a.size() != 8) throw std::invalid_argument("arch: expected 8 sizes");
        field::Arch arch;
        const std::string err = field::make_arch(a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], &arch);
        if (!err.empty()) throw std::invalid_argument("field arch: " + err);
        return py::make_tuple(arch.n_weights, field::act_floats(arch), field::kBlock);
      },
      py::arg("arch"), "(weights, activation floats per block, points per block) of an architecture.");
  m.def("field_isa", []() { return std::string(field::isa_in_use()); },
        "The instruction set of the fused field's block kernels in use (avx2+fma or baseline).");
}

}  // namespace slc2
