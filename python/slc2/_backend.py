"""Loading the native module and choosing an implementation per kernel family.

Families and their implementations:

* ``hashgrid``, ``raysample``: ``torch`` (pure-torch twin, always there), ``cpu`` (native OpenMP kernel),
  ``cuda`` (native CUDA kernel; needs a CUDA build of the module *and* a CUDA device in torch).
* ``field``: ``torch`` (SceneField's torch path: the hash-grid op plus torch MLPs), ``cpu`` (the fused native
  field, csrc/field; CPU tensors only). ``SLC2_FIELD=torch|native`` picks one for the whole process (unset,
  empty or ``auto``: the default); ``native`` without the kernel warns once and runs the twin.
* ``posegraph``: ``torch`` (sparse Gauss-Newton/LM in torch), ``ceres`` (native Ceres core),
  ``pypose`` (PyPose's LM, the paper's optimiser; a reference for small graphs).

``SLC2_BACKEND=torch`` hides the native module everywhere (every family falls back to ``torch``); unset,
empty or ``auto`` is the default choice, any other value is an error naming the variable.
Tensors on devices other than cpu and cuda (mps, xpu, ...) always use the ``torch`` twin.
``SLC2_NUM_THREADS=N`` (N >= 1) caps the OpenMP threads of every CPU kernel; unset, the kernels follow
``torch.get_num_threads()`` (:func:`num_threads`, the one place they take it from).
``SLC2_NATIVE_DIR=DIR`` loads ``_native*.so`` from a CMake build folder instead of the installed package
(for developing the kernels without reinstalling).
"""

from __future__ import annotations

import functools
import glob
import importlib
import importlib.util
import os
import sys
import warnings
from dataclasses import dataclass, field
from types import ModuleType

FAMILIES = ("hashgrid", "field", "raysample", "posegraph")


@dataclass(frozen=True)
class NativeStatus:
    """What loading ``slc2._native`` gave: the module (or None), where from, and why not."""

    module: ModuleType | None
    path: str | None
    error: str | None
    features: dict = field(default_factory=dict)

    @property
    def loaded(self) -> bool:
        return self.module is not None


_BACKEND_VALUES = ("", "auto", "torch")


def _forced_torch() -> bool:
    value = os.environ.get("SLC2_BACKEND", "").strip().lower()
    if value not in _BACKEND_VALUES:
        raise ValueError(f"SLC2_BACKEND: unknown value {value!r} (allowed: torch, auto, or unset)")
    return value == "torch"


def num_threads() -> int:
    """Threads for the CPU kernels: ``SLC2_NUM_THREADS`` if set (an int >= 1), else ``torch.get_num_threads()``.

    Read at every call (cheap), so a test or the SLAM can change either between calls.
    """
    raw = os.environ.get("SLC2_NUM_THREADS", "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"SLC2_NUM_THREADS: expected an integer >= 1, got {raw!r}")
        return n
    import torch

    return torch.get_num_threads()


def _load_from_dir(path: str) -> ModuleType:
    hits = sorted(glob.glob(os.path.join(path, "_native*.so")) + glob.glob(os.path.join(path, "_native*.pyd")))
    if not hits:
        raise ImportError(f"SLC2_NATIVE_DIR={path!r} holds no _native*.so")
    spec = importlib.util.spec_from_file_location("slc2._native", hits[0])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    sys.modules["slc2._native"] = mod
    return mod


@functools.lru_cache(maxsize=None)
def native() -> NativeStatus:
    """Load the native module once per process; never raises."""
    if _forced_torch():
        return NativeStatus(None, None, "disabled by SLC2_BACKEND=torch")
    try:
        dev_dir = os.environ.get("SLC2_NATIVE_DIR")
        mod = _load_from_dir(dev_dir) if dev_dir else importlib.import_module("slc2._native")
    except ImportError as exc:
        warnings.warn(
            f"slc2: native module unavailable ({exc}); using the pure-torch fallbacks for every kernel",
            RuntimeWarning,
            stacklevel=2,
        )
        return NativeStatus(None, None, str(exc))
    return NativeStatus(mod, getattr(mod, "__file__", None), None, dict(mod.features))


def native_module() -> ModuleType | None:
    """The loaded native module, or None."""
    return native().module


def has_native(family: str) -> bool:
    """Whether the native module carries the kernels of ``family``."""
    _check_family(family)
    st = native()
    return st.loaded and family in st.features.get("parts", [])


@functools.lru_cache(maxsize=None)
def _torch_cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@functools.lru_cache(maxsize=None)
def cuda_usable() -> bool:
    """A CUDA build of the native module, a CUDA device torch can use, and a kernel of the module that ran.

    Probed once per process (device count and a one-element launch, ``_native.cuda_probe``): a driver older
    than the module's CUDA runtime then falls back to the torch twin with one warning.
    """
    st = native()
    if not (st.loaded and bool(st.features.get("cuda")) and _torch_cuda()):
        return False
    why = st.module.cuda_probe()
    if why:
        warnings.warn(
            f"slc2: the native CUDA kernels cannot run here ({why}); using the torch twins on CUDA tensors",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    return True


def _pypose_available() -> bool:
    return importlib.util.find_spec("pypose") is not None


def available(family: str) -> list[str]:
    """Implementations of ``family`` usable in this process, fallback first."""
    _check_family(family)
    if family == "posegraph":
        impls = ["torch"]
        if has_native("posegraph") and native().features.get("ceres"):
            impls.append("ceres")
        if _pypose_available():
            impls.append("pypose")
        return impls
    impls = ["torch"]
    if has_native(family):
        impls.append("cpu")
        if family != "field" and cuda_usable():
            impls.append("cuda")
    return impls


def default(family: str, device: str = "cpu") -> str:
    """The implementation used for ``family`` on tensors of ``device`` ("cpu", "cuda"; any other: torch)."""
    if family == "field":
        return field_backend(device)
    impls = available(family)
    if family == "posegraph":
        return "ceres" if "ceres" in impls else "torch"
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        return "torch"
    if device.startswith("cuda"):
        return "cuda" if "cuda" in impls else "torch"
    return "cpu" if "cpu" in impls else "torch"


_FIELD_VALUES = ("", "auto", "torch", "native")


@functools.lru_cache(maxsize=None)
def _field_native_missing_warning() -> None:
    warnings.warn(
        "slc2: SLC2_FIELD=native but the native module has no fused field "
        f"({native().error or 'built without the field part'}); running the torch twin",
        RuntimeWarning,
        stacklevel=3,
    )


def field_choice() -> str:
    """``SLC2_FIELD`` checked (``""``, ``"auto"``, ``"torch"`` or ``"native"``) without loading the native module."""
    value = os.environ.get("SLC2_FIELD", "").strip().lower()
    if value not in _FIELD_VALUES:
        raise ValueError(f"SLC2_FIELD: unknown value {value!r} (allowed: torch, native, auto, or unset)")
    return value


def field_backend(device: str = "cpu") -> str:
    """The scene field's implementation on tensors of ``device``: ``cpu`` (fused kernel) or ``torch``.

    ``SLC2_FIELD`` (read at every call): ``torch`` forces the twin, ``native`` asks for the kernel (one warning
    and the twin where it is missing), unset / ``auto`` the default (the kernel on CPU tensors where built).
    """
    value = field_choice()
    if value == "torch" or device != "cpu":
        return "torch"
    if "cpu" in available("field"):
        return "cpu"
    if value == "native":
        _field_native_missing_warning()
    return "torch"


def resolve(family: str, requested: str | None, device: str = "cpu") -> str:
    """Check a user's ``backend=`` choice (None or "auto" picks the default); clear error if unusable."""
    if requested is None or requested == "auto":
        return default(family, device)
    impls = available(family)
    if requested not in impls:
        why = native().error or "the native module was built without it"
        raise ValueError(
            f"backend {requested!r} is not available for {family} (available: {', '.join(impls)}; {why})"
        )
    return requested


def _check_family(family: str) -> None:
    if family not in FAMILIES:
        raise ValueError(f"unknown kernel family {family!r} (known: {', '.join(FAMILIES)})")


def _field_isa() -> str | None:
    st = native()
    return st.module.field_isa() if has_native("field") and hasattr(st.module, "field_isa") else None


def report() -> dict:
    """Everything ``slc2 info --json`` prints."""
    import torch

    from ._version import __version__

    st = native()
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    return {
        "version": __version__,
        "python": sys.version.split()[0],
        "torch": {
            "version": torch.__version__,
            "device": dev,
            "cuda_available": torch.cuda.is_available(),
            "num_threads": torch.get_num_threads(),
        },
        "native": {
            "loaded": st.loaded,
            "path": st.path,
            "error": st.error,
            "features": st.features,
        },
        "threads": num_threads(),
        "threads_source": "SLC2_NUM_THREADS" if os.environ.get("SLC2_NUM_THREADS", "").strip() else "torch",
        "backends": {f: {"available": available(f), "default": default(f, dev)} for f in FAMILIES},
        "field": {"backend": field_backend("cpu"), "isa": _field_isa(),
                  "source": "SLC2_FIELD" if os.environ.get("SLC2_FIELD", "").strip() else "default"},
    }
