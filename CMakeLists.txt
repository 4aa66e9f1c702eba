cmake_minimum_required(VERSION 3.18)
project(slc2 LANGUAGES CXX)

# ---- options -------------------------------------------------------------------------------------
# AUTO/ON/OFF switches; the environment variable of the same name is the default so that
# `SLC2_CUDA=OFF pip install .` works without scikit-build config settings.
macro(slc2_switch name doc)
  if(DEFINED ENV{${name}} AND NOT DEFINED ${name})
    set(${name} "$ENV{${name}}" CACHE STRING "${doc}")
  else()
    set(${name} "AUTO" CACHE STRING "${doc}")
  endif()
  string(TOUPPER "${${name}}" ${name})
  if(NOT ${name} MATCHES "^(AUTO|ON|OFF)$")
    message(FATAL_ERROR "${name} must be AUTO, ON or OFF (got '${${name}}')")
  endif()
endmacro()
slc2_switch(SLC2_CUDA "Build the CUDA kernels: AUTO (where nvcc exists), ON (required), OFF")
slc2_switch(SLC2_CERES "Build the Ceres pose-graph core: AUTO (where Ceres exists), ON (required), OFF")
# CI sets SLC2_REQUIRE_CERES=1 (.ci/run): a missing Ceres must fail the build, not quietly drop the backend.
if("$ENV{SLC2_REQUIRE_CERES}" STREQUAL "1" AND SLC2_CERES STREQUAL "AUTO")
  set(SLC2_CERES "ON")
endif()
# Kernel families compiled into the module; developers build a subset to iterate on one part.
# Empty (the default) builds every part, so a build folder configured before a part existed gets it too; the
# old default list is read as empty for the same reason.
set(SLC2_ALL_PARTS "hashgrid;field;raysample;posegraph")
set(SLC2_PARTS "" CACHE STRING "Kernel families to build (empty: all of ${SLC2_ALL_PARTS})")
if(SLC2_PARTS STREQUAL "" OR SLC2_PARTS STREQUAL "hashgrid;raysample;posegraph")
  set(SLC2_PARTS "${SLC2_ALL_PARTS}")
endif()

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release)
endif()
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CUDA_STANDARD 17)  # common/devmath.h uses if constexpr
set(CMAKE_CUDA_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

# ---- dependencies --------------------------------------------------------------------------------
find_package(Python 3.10 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)
find_package(OpenMP COMPONENTS CXX)

set(SLC2_WITH_CUDA OFF)
if(NOT SLC2_CUDA STREQUAL "OFF")
  include(CheckLanguage)
  check_language(CUDA)
  if(CMAKE_CUDA_COMPILER)
    if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES OR CMAKE_CUDA_ARCHITECTURES STREQUAL "")
      # Explicit list: `native` fails on machines without a GPU, and nvcc 13 starts at sm_75.
      set(CMAKE_CUDA_ARCHITECTURES "75;80;86;89;90")
    endif()
    enable_language(CUDA)
    find_package(CUDAToolkit REQUIRED)
    set(SLC2_WITH_CUDA ON)
  elseif(SLC2_CUDA STREQUAL "ON")
    message(FATAL_ERROR
      "SLC2_CUDA=ON but no CUDA compiler was found. Install the CUDA toolkit (nvcc on PATH or CUDACXX set), "
      "or build with SLC2_CUDA=AUTO / OFF.")
  endif()
endif()

set(SLC2_WITH_CERES OFF)
if("posegraph" IN_LIST SLC2_PARTS AND NOT SLC2_CERES STREQUAL "OFF")
  find_package(Eigen3 3.3 QUIET NO_MODULE)
  find_package(Ceres 2.0 QUIET)
  if(Ceres_FOUND AND Eigen3_FOUND)
    set(SLC2_WITH_CERES ON)
  elseif(SLC2_CERES STREQUAL "ON")
    message(FATAL_ERROR
      "SLC2_CERES=ON but Ceres/Eigen were not found (Ceres_FOUND=${Ceres_FOUND}, Eigen3_FOUND=${Eigen3_FOUND}). "
      "On Debian: apt-get install libceres-dev libeigen3-dev; or build with SLC2_CERES=AUTO / OFF.")
  endif()
endif()

# ---- the module ----------------------------------------------------------------------------------
pybind11_add_module(_native MODULE csrc/bindings/module.cpp)
target_include_directories(_native PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/csrc)
if(OpenMP_CXX_FOUND)
  target_link_libraries(_native PRIVATE OpenMP::OpenMP_CXX)
endif()
# -ffp-contract=off: GCC contracts a*b+c into an FMA on aarch64 or with -march=native, which would break the
# bit-exact parity of the CPU kernels with the torch twins and the CUDA kernels (common/devmath.h).
# -fno-math-errno lets sqrt vectorise (it changes no result, only whether errno is set).
target_compile_options(_native PRIVATE $<$<COMPILE_LANGUAGE:CXX>:-O3 -Wall -ffp-contract=off -fno-math-errno>)

# The CUDA kernels live in their own object library so that a compile-only check can build just them.
if(SLC2_WITH_CUDA)
  add_library(slc2_cuda OBJECT)
  target_include_directories(slc2_cuda PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/csrc)
  target_compile_options(slc2_cuda PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:--use_fast_math -O3>)
  target_link_libraries(_native PRIVATE slc2_cuda CUDA::cudart_static)
  target_compile_definitions(_native PRIVATE SLC2_WITH_CUDA=1)
endif()

foreach(part IN LISTS SLC2_PARTS)
  if(NOT part MATCHES "^(hashgrid|field|raysample|posegraph)$")
    message(FATAL_ERROR "SLC2_PARTS: unknown part '${part}' (known: hashgrid, field, raysample, posegraph)")
  endif()
  if(part STREQUAL "field" AND NOT "hashgrid" IN_LIST SLC2_PARTS)
    message(FATAL_ERROR "SLC2_PARTS: the field part needs the hashgrid part (it calls its kernels)")
  endif()
  string(TOUPPER "${part}" PART)
  if(part STREQUAL "posegraph")
    if(NOT SLC2_WITH_CERES)
      continue()
    endif()
    target_link_libraries(_native PRIVATE Ceres::ceres Eigen3::Eigen)
    target_compile_definitions(_native PRIVATE SLC2_WITH_CERES=1)
  endif()
  file(GLOB part_cpu CONFIGURE_DEPENDS csrc/${part}/*.cpp)
  target_sources(_native PRIVATE ${part_cpu} csrc/bindings/${part}.cpp)
  target_compile_definitions(_native PRIVATE SLC2_WITH_${PART}=1)
  if(SLC2_WITH_CUDA)
    file(GLOB part_cu CONFIGURE_DEPENDS csrc/${part}/*.cu)
    if(part_cu)
      target_sources(slc2_cuda PRIVATE ${part_cu})
    endif()
  endif()
endforeach()
# The fused field's block kernels are compiled twice (csrc/field/field_block_*.cpp): for baseline x86-64 and for
# AVX2 + FMA, chosen at run time; contraction into FMAs is allowed in the AVX2 build only (its twin is torch's
# matmul, whose summation order differs anyway: the tests compare to float tolerance).
if("field" IN_LIST SLC2_PARTS AND CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$")
  set_source_files_properties(csrc/field/field_block_avx2.cpp PROPERTIES
    COMPILE_OPTIONS "-mavx2;-mfma;-ffp-contract=fast" COMPILE_DEFINITIONS SLC2_FIELD_AVX2=1)
  # 32-byte vectors in the baseline build are internal (never passed across the ABI): GCC's note is moot.
  set_source_files_properties(csrc/field/field_block_base.cpp PROPERTIES COMPILE_OPTIONS "-Wno-psabi")
endif()
if(SLC2_WITH_CUDA)
  # An object library needs at least one source even when no part has CUDA code.
  target_sources(slc2_cuda PRIVATE csrc/bindings/cuda_probe.cu)
endif()

message(STATUS "slc2: parts=${SLC2_PARTS} cuda=${SLC2_WITH_CUDA} ceres=${SLC2_WITH_CERES} openmp=${OpenMP_CXX_FOUND}")
install(TARGETS _native LIBRARY DESTINATION slc2)
