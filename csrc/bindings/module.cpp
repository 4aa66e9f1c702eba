// The one pybind11 module, slc2._native. Each kernel family binds itself in csrc/bindings/<family>.cpp;
// this file only assembles them and reports what was compiled in (read by slc2._backend).
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <string>

#ifdef _OPENMP
#include <omp.h>
#endif

#include "bindings/common.h"

namespace py = pybind11;

#ifdef SLC2_WITH_CUDA
int slc2_cuda_device_count();  // csrc/bindings/cuda_probe.cu
std::string slc2_cuda_probe();
#endif

PYBIND11_MODULE(_native, m) {
  m.doc() = "slc2 native kernels (hash grid, fused field, ray sampling, pose graph); see slc2._backend";

  py::list parts;
#ifdef SLC2_WITH_HASHGRID
  slc2::bind_hashgrid(m);
  parts.append("hashgrid");
#endif
#ifdef SLC2_WITH_RAYSAMPLE
  slc2::bind_raysample(m);
  parts.append("raysample");
#endif
#ifdef SLC2_WITH_FIELD
  slc2::bind_field(m);
  parts.append("field");
#endif
#ifdef SLC2_WITH_POSEGRAPH
  slc2::bind_posegraph(m);
  parts.append("posegraph");
#endif

  py::dict features;
  features["parts"] = parts;
#ifdef _OPENMP
  features["openmp"] = true;
  features["omp_max_threads"] = omp_get_max_threads();
#else
  features["openmp"] = false;
  features["omp_max_threads"] = 1;
#endif
#ifdef SLC2_WITH_CUDA
  features["cuda"] = true;
#else
  features["cuda"] = false;
#endif
#ifdef SLC2_WITH_CERES
  features["ceres"] = true;
#else
  features["ceres"] = false;
#endif
  m.attr("features") = features;

  m.def(
      "cuda_device_count",
      []() {
#ifdef SLC2_WITH_CUDA
        return slc2_cuda_device_count();
#else
        return 0;
#endif
      },
      "Number of CUDA devices visible to the native module (0 when it was built without CUDA).");

  m.def(
      "cuda_probe",
      []() -> std::string {
#ifdef SLC2_WITH_CUDA
        py::gil_scoped_release nogil;
        return slc2_cuda_probe();
#else
        return "the native module was built without CUDA";
#endif
      },
      "Run a one-element kernel on the current device: '' when it worked, else why not.");
}
