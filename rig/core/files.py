"""Writing a file whole or not at all: the report's pages and figures, the schema's .proto files."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable


def write_whole(path: Path, write: Callable[[Path], object]) -> None:
    """``write(temporary path)`` beside ``path``, then renamed into place: a failed write (a full
    disk) leaves neither a partial file nor a stray one, and a file that was there stays as it was.
    An OSError names ``path``."""
    part = path.with_name(f".{path.name}.{os.getpid()}.part")
    try:
        write(part)
        os.replace(part, path)
    except BaseException as exc:
        try:
            part.unlink(missing_ok=True)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
        raise
