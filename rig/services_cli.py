"""CLI commands for the distributed rig (``rig serve``, ``rig up``, ``rig status``)."""

from __future__ import annotations

import argparse


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register this module's subcommands on the ``rig`` parser."""
