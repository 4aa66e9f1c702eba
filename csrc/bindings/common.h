// Declarations shared by the binding translation units, and small helpers for checking buffers.
#pragma once
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace slc2 {
namespace py = pybind11;
namespace hashgrid {
struct Layout;
}

void bind_hashgrid(py::module_& m);
void bind_raysample(py::module_& m);
void bind_posegraph(py::module_& m);
void bind_field(py::module_& m);


// Numpy arrays reaching the kernels must be C-contiguous and of the kernel's dtype: the Python
// wrappers convert, so a mismatch here is a bug in the wrapper and is reported with the argument name.
template <typename T>
using carray = py::array_t<T, py::array::c_style>;

template <typename T>
inline void check_shape(const carray<T>& a, const char* name, std::vector<py::ssize_t> shape) {
  bool ok = a.ndim() == static_cast<py::ssize_t>(shape.size());
  for (size_t i = 0; ok && i < shape.size(); ++i) ok = shape[i] < 0 || a.shape(i) == shape[i];
  if (!ok) {
    std::ostringstream msg;
    msg << name << ": expected shape [";
    for (size_t i = 0; i < shape.size(); ++i) msg << (i ? ", " : "") << (shape[i] < 0 ? std::string("*") : std::to_string(shape[i]));
    msg << "], got [";
    for (py::ssize_t i = 0; i < a.ndim(); ++i) msg << (i ? ", " : "") << a.shape(i);
    msg << "]";
    throw std::invalid_argument(msg.str());
  }
}

// An output array, or None: borrowed without conversion, since a converted copy would silently drop the
// result.
template <typename T>
T* borrow_mutable(const py::object& obj, const char* name, std::vector<py::ssize_t> shape, carray<T>* keep) {
  if (obj.is_none()) return nullptr;
  if (!carray<T>::check_(obj))
    throw std::invalid_argument(std::string(name) + ": expected a C-contiguous " +
                                (sizeof(T) == 1 ? "uint8" : "float32") + " array or None");
  *keep = obj.cast<carray<T>>();
  check_shape(*keep, name, shape);
  return keep->mutable_data();
}

// The hash grid's level layout from the Python side's arrays, validated against the table (bindings/hashgrid.cpp).
hashgrid::Layout hashgrid_layout(const carray<float>& scale, const carray<uint32_t>& res,
                                 const carray<uint32_t>& offset, const carray<uint32_t>& size, int64_t n_entries,
                                 int n_features);

}  // namespace slc2
