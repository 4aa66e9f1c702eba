// Runtime probe of the CUDA devices the native module can see (0 without a driver or GPU).
#include <cuda_runtime.h>

int slc2_cuda_device_count() {
  int n = 0;
  if (cudaGetDeviceCount(&n) != cudaSuccess) {
    cudaGetLastError();  // clear the sticky error so later calls are not poisoned
    return 0;
  }
  return n;
}
