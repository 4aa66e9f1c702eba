#!/usr/bin/env bash
# One run on a GPU machine: build the module with CUDA, run the CUDA tests of the hashgrid and raysample
# kernels, and benchmark them; everything within 5 minutes, build included (GPU time is short).
#
#   bash benchmarks/gpu.sh            # results in build/gpu/results, or in $OUT when it is set
#
# Assumes Python 3 with torch, CMake, ninja, pybind11 (and pytest for the tests) and the CUDA toolkit; no
# Debian packages, so no Ceres (SLC2_CERES=OFF). Environment: PYTHON (interpreter, default python3),
# SLC2_GPU_BUILD (build folder, default build/gpu), CUDA_ARCH (default 90: H100/H200).
# GPU_SH_BUDGET_S (default 290) bounds the whole run; each step gets what is left.
# The device tool returns at most 8 files from $OUT, so only the results go there (8 files); configure,
# build and junit logs stay in $BUILD/logs and their tails go to stderr when a step fails.
# Exit status: 0 when the build, every test run and every benchmark succeeded.
set -uo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
BUILD=${SLC2_GPU_BUILD:-build/gpu}
case "$BUILD" in /*) ;; *) BUILD="$PWD/$BUILD" ;; esac
RESULTS=${OUT:-$BUILD/results}
LOGS="$BUILD/logs"
ARCH=${CUDA_ARCH:-90}
mkdir -p "$RESULTS" "$LOGS"
t0=$(date +%s)
status=0
DEADLINE=$(( t0 + ${GPU_SH_BUDGET_S:-290} ))
step() { echo "== [$(( $(date +%s) - t0 ))s] $*" >&2; }
# Seconds a step may take: its own cap, or what is left before the deadline (at least 5).
left() { local l=$(( DEADLINE - $(date +%s) )); [ "$l" -lt "$1" ] || l=$1; [ "$l" -gt 5 ] || l=5; echo "$l"; }
fail() { echo "gpu.sh: $*" >&2; status=1; }

if [ -z "${CUDACXX:-}" ]; then
  if command -v nvcc >/dev/null; then CUDACXX=$(command -v nvcc)
  elif [ -x /usr/local/cuda/bin/nvcc ]; then CUDACXX=/usr/local/cuda/bin/nvcc
  else echo "gpu.sh: nvcc not found (set CUDACXX)" >&2; exit 1; fi
fi
export CUDACXX
{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
  "$CUDACXX" --version | tail -1; "$PY" -c "import torch, sys; print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.version.cuda)"
} 2>&1 | tee "$RESULTS/machine.txt" >&2

step "configure ($BUILD, sm_$ARCH)"
if ! cmake -S . -B "$BUILD" -G Ninja -DCMAKE_BUILD_TYPE=Release -DSLC2_CUDA=ON -DSLC2_CERES=OFF \
    -DCMAKE_CUDA_ARCHITECTURES="$ARCH" -DPython_EXECUTABLE="$(command -v "$PY")" \
    -Dpybind11_DIR="$("$PY" -m pybind11 --cmakedir)" >"$LOGS/configure.log" 2>&1; then
  tail -30 "$LOGS/configure.log" >&2; echo "gpu.sh: configure failed" >&2; exit 1
fi
step build
if ! timeout "$(left 180)" cmake --build "$BUILD" -j"$(nproc)" >"$LOGS/build.log" 2>&1; then
  tail -40 "$LOGS/build.log" >&2; echo "gpu.sh: build failed" >&2; exit 1
fi

export SLC2_NATIVE_DIR="$BUILD" PYTHONPATH="$PWD/python${PYTHONPATH:+:$PYTHONPATH}"
"$PY" -c "import json, slc2._backend as b; r = b.report(); print(json.dumps({'native': r['native'], 'backends': r['backends']}))" \
  | tee "$RESULTS/backends.json" >&2
"$PY" -c "import slc2._backend as b, sys; sys.exit(0 if b.cuda_usable() else 1)" \
  || fail "the CUDA backend is not usable (see backends.json)"

step "CUDA tests"
tests=()
for t in tests/test_hashgrid.py tests/test_raysample.py; do [ -f "$t" ] && tests+=("$t"); done
if "$PY" -c "import pytest" 2>/dev/null; then
  timeout "$(left 90)" "$PY" -m pytest -q -rs -m cuda "${tests[@]}" --junitxml="$LOGS/cuda_tests.xml" 2>&1 \
    | tee "$RESULTS/cuda_tests.log" >&2
  [ "${PIPESTATUS[0]}" -eq 0 ] || fail "CUDA tests failed (cuda_tests.log)"
else
  fail "pytest is not installed for $PY: CUDA tests not run (the benchmarks still compare kernels)"
fi

step benchmarks
for bench in benchmarks/bench_hashgrid.py benchmarks/bench_raysample.py; do
  [ -f "$bench" ] || continue
  name=$(basename "$bench" .py)
  # bench_hashgrid's CPU cases (slow torch twin on the CPU) are not what this run is for: GPU case only.
  extra=(); [ "$name" = bench_hashgrid ] && extra=(--device cuda)
  # Full run first; where it would not fit the time left, the quick one.
  if ! timeout "$(left 75)" "$PY" "$bench" "${extra[@]}" --json "$RESULTS/$name.json" >"$RESULTS/$name.log" 2>&1; then
    echo "gpu.sh: $name full run failed or ran long; trying --quick" >&2
    timeout "$(left 45)" "$PY" "$bench" "${extra[@]}" --quick --json "$RESULTS/$name.json" >"$RESULTS/$name.log" 2>&1 \
      || fail "$name failed ($name.log)"
  fi
  cat "$RESULTS/$name.log" >&2
done

step "SLAM: slc2 run --preset paper --device cuda on the first 300 7-Scenes frames"
SEVEN="$PWD/../shared/data/7scenes-redkitchen"
if [ -d "$SEVEN" ]; then
  # One file back: run.json (fps, ms per tracking / mapping iteration, peak GPU memory, ATE) or the error.
  if timeout "$(left 150)" "$PY" -m slc2 run "$SEVEN" --preset paper --device cuda --frames 0:300 --no-loop \
      --no-mesh --quiet --overwrite --out "$BUILD/slam_paper" >"$LOGS/slam_paper.log" 2>&1; then
    cp "$BUILD/slam_paper/run.json" "$RESULTS/slam_paper.json"
    "$PY" -c "import json,sys; r=json.load(open(sys.argv[1])); print('SLAM paper preset:', round(r['fps'],2), 'fps,', round(r['ms_per_track_iter'],2), 'ms/track iter,', round(r['ms_per_map_iter'],2), 'ms/map iter, peak GPU', r['peak_gpu_mb'], 'MB, ATE', r.get('metrics', {}).get('ate_rmse_cm'), 'cm')" "$RESULTS/slam_paper.json" >&2
  else
    cp "$LOGS/slam_paper.log" "$RESULTS/slam_paper.json"; fail "slc2 run --device cuda failed (slam_paper.json holds the log)"
  fi
else
  echo "gpu.sh: $SEVEN not found, SLAM step skipped" >&2
fi

step "done, status $status; results in $RESULTS"
exit $status
