// pybind11 bindings of the hashgrid kernels (filled in by the hashgrid issue).
#include "bindings/common.h"

namespace slc2 {
void bind_hashgrid(py::module_& m) { (void)m; }
}  // namespace slc2
