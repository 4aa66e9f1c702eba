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

void bind_hashgrid(py::module_& m);
void bind_raysample(py::module_& m);
void bind_posegraph(py::module_& m);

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

}  // namespace slc2
