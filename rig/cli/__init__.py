"""The ``rig`` command line (the top layer: it may import every other one)."""

from rig.cli.main import main

__all__ = ["main"]
