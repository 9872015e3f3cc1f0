"""What software and machine produced a result: package version, git revision, Python, host.

Trial logs carry it as MCAP metadata, campaign indexes and JUnit files as properties, so a
figure can always be traced to the code and the machine that made it.
"""

from __future__ import annotations

import ctypes
import glob
import platform
import socket
import subprocess
import sys
from functools import lru_cache
from importlib import metadata as importlib_metadata
from pathlib import Path


def package_version() -> str:
    try:
        return importlib_metadata.version("pts-rig")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


@lru_cache(maxsize=1)
def git_revision() -> str:
    """HEAD of the checkout this package runs from (``-dirty`` with uncommitted changes), or 'unknown'."""
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def blas_kernels() -> str:
    """The kernel family each OpenBLAS loaded here runs, e.g. ``numpy:Haswell scipy:Haswell``
    (numpy's and scipy's wheels each bundle one; empty when they are built on another BLAS).

    Why a log says it: OpenBLAS picks its kernels by CPU (or by ``OPENBLAS_CORETYPE``), and the
    AVX-512 and AVX2 kernels round the design's small matrix products differently in the last
    bit, so the same trial on two machines can differ in the last bits of its payloads."""
    out = []
    for name in ("numpy", "scipy"):
        pkg = sys.modules.get(name)
        if pkg is None or not getattr(pkg, "__file__", None):
            continue
        for lib in sorted(glob.glob(str(Path(pkg.__file__).parent.parent / f"{name}.libs" / "libscipy_openblas*.so"))):
            try:
                dll = ctypes.CDLL(lib)
                get = getattr(dll, "scipy_openblas_get_corename64_", None) or getattr(dll, "scipy_openblas_get_corename")
            except (OSError, AttributeError):
                continue
            get.restype = ctypes.c_char_p
            out.append(f"{name}:{get().decode()}")
    return " ".join(out)


def software() -> dict[str, str]:
    """What software made a result, as strings: what a trial's log records (its bytes do not name
    the machine, so two machines' logs of one trial can be compared)."""
    import numpy as np

    return {
        "package": "pts-rig",
        "version": package_version(),
        "git_revision": git_revision(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "blas": blas_kernels(),
    }


def identification() -> dict[str, str]:
    """Software and hardware identification of this run, as strings (campaign indexes, JUnit)."""
    return {
        **software(),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpus": str(_cpus()),
    }


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
