// pybind11 bindings of the raysample kernels (filled in by the raysample issue).
#include "bindings/common.h"

namespace slc2 {
void bind_raysample(py::module_& m) { (void)m; }
}  // namespace slc2
