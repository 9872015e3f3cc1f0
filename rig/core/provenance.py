"""What software and machine produced a result: package version, git revision, Python, host.

Trial logs carry it as MCAP metadata, campaign indexes and JUnit files as properties, so a
figure can always be traced to the code and the machine that made it.
"""

from __future__ import annotations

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


def identification() -> dict[str, str]:
    """Software and hardware identification of this run, as strings."""
    import numpy as np

    return {
        "package": "pts-rig",
        "version": package_version(),
        "git_revision": git_revision(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpus": str(_cpus()),
    }


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
