// pybind11 bindings of the posegraph kernels (filled in by the posegraph issue).
#include "bindings/common.h"

namespace slc2 {
void bind_posegraph(py::module_& m) { (void)m; }
}  // namespace slc2
