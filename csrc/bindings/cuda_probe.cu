// Runtime probe of the CUDA devices the native module can see. cudaGetDeviceCount alone succeeds on a
// driver older than the module's CUDA runtime only to fail at the first launch, so the probe also runs a
// one-element kernel and reads its result back: slc2._backend.cuda_usable() then falls back to the torch
// twin with one warning instead of every call raising.
#include <cuda_runtime.h>

#include <string>

namespace {
__global__ void probe_kernel(int* out) { *out = 42; }

std::string error_text(const char* what, cudaError_t err) {
  cudaGetLastError();  // clear the sticky error so later calls are not poisoned
  return std::string(what) + ": " + cudaGetErrorString(err);
}
}  // namespace

int slc2_cuda_device_count() {
  int n = 0;
  if (cudaGetDeviceCount(&n) != cudaSuccess) {
    cudaGetLastError();
    return 0;
  }
  return n;
}

// Empty when a kernel ran on the current device, else why not.
std::string slc2_cuda_probe() {
  int n = 0;
  cudaError_t err = cudaGetDeviceCount(&n);
  if (err != cudaSuccess) return error_text("cudaGetDeviceCount", err);
  if (n == 0) return "no CUDA device";
  int* dev = nullptr;
  if ((err = cudaMalloc(&dev, sizeof(int))) != cudaSuccess) return error_text("cudaMalloc", err);
  probe_kernel<<<1, 1>>>(dev);
  int host = 0;
  err = cudaGetLastError();
  if (err == cudaSuccess) err = cudaMemcpy(&host, dev, sizeof(int), cudaMemcpyDeviceToHost);
  cudaFree(dev);
  if (err != cudaSuccess) return error_text("probe kernel", err);
  if (host != 42) return "probe kernel: wrong result " + std::to_string(host);
  return "";
}
