"""Shared fixtures: small trial configs on the virtual bench."""

from __future__ import annotations

import pytest

from rig.core.config import load_config


def trial_cfg(**over):
    """A TrialConfig from nested overrides (``controller={"kind": "sp"}`` ...), env ignored."""
    return load_config(cli=over, environ={})


@pytest.fixture
def make_cfg():
    return trial_cfg
