"""Checks every command runs on its options before any work starts, each failing as one CLIError line that
names the option and what it accepts (``--frames must be >= 1, got 0``; ``--out: folder ro/ is not writable``).

Why writability is probed by creating a file rather than with ``os.access``: root passes ``os.access`` on any
folder, and read-only mounts or ACLs are only seen by trying.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from . import CLIError


def check_range(option: str, value, low=None, high=None, *, low_open: bool = False) -> None:
    """CLIError unless ``low <= value <= high`` (``low < value`` with ``low_open``); None means unbounded."""
    if value is None:
        return
    ok = (low is None or (value > low if low_open else value >= low)) and (high is None or value <= high)
    if not ok:
        if low is not None and high is not None:
            want = f"in {'(' if low_open else '['}{low:g}, {high:g}]"
        elif low is not None:
            want = f"{'>' if low_open else '>='} {low:g}"
        else:
            want = f"<= {high:g}"
        raise CLIError(f"{option} must be {want}, got {value:g}")


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe_writable(folder: Path, option: str) -> None:
    try:
        fd, probe = tempfile.mkstemp(prefix=".slc2-write-probe-", dir=folder)
    except OSError as exc:
        raise CLIError(f"{option}: folder {folder} is not writable ({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(probe)


def _check_parent(path: Path, option: str, create_parents: bool) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if parent.is_dir():
        _probe_writable(parent, option)
        return
    base = _nearest_existing(parent)
    if base.exists() and not base.is_dir():
        raise CLIError(f"{option}: {base} is a file, not a folder")
    if not create_parents:
        raise CLIError(f"{option}: folder {parent} does not exist")
    _probe_writable(base, option)


def check_out_file(value: str | None, option: str = "--out") -> None:
    """A file the command will write: a non-empty path, not a folder, in an existing writable folder."""
    if value is None:
        return
    if not str(value).strip():
        raise CLIError(f"{option}: empty path, expected a file name")
    path = Path(value)
    if path.is_dir():
        raise CLIError(f"{option}: {path} is a folder, expected a file path")
    _check_parent(path, option, create_parents=False)
    if path.exists() and not os.access(path, os.W_OK):
        raise CLIError(f"{option}: {path} exists and is not writable")


def check_out_dir(value: str, option: str = "--out", *, replace: bool = False, reuse: bool = False) -> None:
    """A folder the command will create (missing parents are created, so the nearest existing one must be
    writable). An existing folder is an error unless ``replace`` (it will be replaced) or ``reuse`` (it will
    be written into); an existing file is always an error."""
    if not str(value).strip():
        raise CLIError(f"{option}: empty path, expected a folder name")
    path = Path(value)
    if path.exists():
        if not path.is_dir():
            raise CLIError(f"{option}: {path} is a file, expected a folder")
        if not (replace or reuse):
            raise CLIError(f"{option}: {path} already exists (use --force to replace it)")
        if reuse:
            _probe_writable(path, option)
            return
    _check_parent(path, option, create_parents=True)


def available_memory_bytes() -> float | None:
    """``MemAvailable`` of /proc/meminfo in bytes, or None where there is no such file."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    return None


def check_memory(request: str, need_bytes: float, advice: str) -> None:
    """CLIError ``"<request> needs about X GB of memory, Y GB is available: <advice>"`` when it will not fit,
    checked before anything is allocated (the kernel would kill the process later, with no message)."""
    free = available_memory_bytes()
    if free is not None and need_bytes > free:
        raise CLIError(f"{request} needs about {need_bytes / 1e9:.1f} GB of memory, {free / 1e9:.1f} GB is "
                       f"available: {advice}")
