#!/usr/bin/env bash
# scripts/run.sh: install whatever is missing, then run one job. Safe to re-run: each step is skipped
# when its result is already there (Debian packages, .venv, Python packages, an up-to-date slc2 build).
#
#   bash scripts/run.sh setup          install only
#   bash scripts/run.sh demo [ARGS]    install, then `slc2 demo` on the built-in synthetic scene
#   bash scripts/run.sh test [ARGS]    install (with the sweep extra, Ray), then the test suite (ARGS go to pytest;
#                                      -m "not slow" is the unit tier; SLC2_TEST_WORKERS, default 2, the processes)
#
# Environment: PYTHON (interpreter for the venv, default python3), SLC2_CUDA (AUTO/ON/OFF; OFF by default
# where no NVIDIA driver is present, since CUDA kernels without a GPU only cost build time; the test suite
# still compiles them once where nvcc exists).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"
job="${1:-setup}"
shift || true

log() { printf '[slc2 setup] %s\n' "$*" >&2; }

have_gpu() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; }

# ---- Debian packages --------------------------------------------------------------------------------
# libusb, libgl1 and libegl1 are what open3d needs to import on a minimal system.
apt_pkgs=(libceres-dev libeigen3-dev libusb-1.0-0 libgl1 libegl1 libgomp1 g++ cmake)
if ! "$PY" -c 'import ensurepip' >/dev/null 2>&1; then apt_pkgs+=(python3-venv); fi
if ! "$PY" -c 'import sysconfig, os, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))'; then
  apt_pkgs+=(python3-dev)
fi
missing=()
for p in "${apt_pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  log "installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# ---- virtual environment and Python dependencies ----------------------------------------------------
if [ ! -x "$VENV/bin/python" ]; then
  log "creating $VENV"
  "$PY" -m venv "$VENV"
fi
VPY="$VENV/bin/python"
pipi() { "$VPY" -m pip install -q --disable-pip-version-check "$@"; }

if have_gpu; then torch_req="torch"; o3d_req="open3d"; else torch_req="torch==2.13.0"; o3d_req="open3d-cpu"; fi
if ! "$VPY" -c 'import torch' >/dev/null 2>&1; then
  log "installing $torch_req"
  pipi "$torch_req"
fi
if ! "$VPY" -c 'import open3d' >/dev/null 2>&1; then
  log "installing $o3d_req"
  pipi "$o3d_req"
fi
# Build tools live in the venv so that the build needs no isolated environment (keeps rebuilds incremental).
if ! "$VPY" -c 'import scikit_build_core, pybind11, ninja' >/dev/null 2>&1; then
  log "installing build tools"
  pipi "scikit-build-core>=0.10" "pybind11>=2.12" ninja
fi

# ---- slc2 itself ----------------------------------------------------------------------------------
if ! have_gpu; then export SLC2_CUDA="${SLC2_CUDA:-OFF}"; fi
# Every file the wheel takes (presets and other package data too), not only the sources.
stamp_now=$( (cat pyproject.toml CMakeLists.txt; find csrc python -type f -not -path '*/__pycache__/*' -not -name '*.pyc' -print0 | sort -z | xargs -0 cat; echo "cuda=${SLC2_CUDA:-AUTO}") | sha256sum | cut -d' ' -f1)
stamp_file="$VENV/.slc2-build-stamp"
if [ ! -f "$stamp_file" ] || [ "$(cat "$stamp_file")" != "$stamp_now" ] || ! "$VPY" -c 'import slc2, pytest, evo' >/dev/null 2>&1; then
  log "building and installing slc2 (SLC2_CUDA=${SLC2_CUDA:-AUTO})"
  pipi --no-build-isolation ".[test]"
  echo "$stamp_now" > "$stamp_file"
fi

# The test job also installs the optional viewer extra (rerun-sdk), so the .rrd test runs instead of skipping.
if [ "$job" = test ] && ! "$VPY" -c 'import rerun' >/dev/null 2>&1; then
  log "installing the viewer extra (rerun-sdk)"
  pipi "rerun-sdk>=0.46,<0.47"
fi

case "$job" in
  setup) log "ready: $VENV/bin/slc2" ;;
  demo) exec "$VENV/bin/slc2" demo "$@" ;;
  test)
    # The sweep extra (`slc2[sweep]`: Ray, same requirement as pyproject.toml) is what tests/test_sweep.py runs on.
    if ! "$VPY" -c 'import ray' >/dev/null 2>&1; then
      log "installing the sweep extra (ray>=2.9) for the tests"
      pipi "ray>=2.9"
    fi
    # Two test files at a time (pytest-xdist, one per core; a file's tests share one process and its module
    # fixtures): the SLAM runs are single-threaded, so this halves the suite's time on 2 cores.
    exec "$VPY" -m pytest -q -ra -n "${SLC2_TEST_WORKERS:-2}" --dist loadfile tests "$@" ;;
  *) log "unknown job '$job' (setup, demo, test)"; exit 2 ;;
esac
