"""CLI commands for campaigns, analysis and reports (``rig campaign``, ``rig analyze``, ``rig report``)."""

from __future__ import annotations

import argparse


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register this module's subcommands on the ``rig`` parser."""
