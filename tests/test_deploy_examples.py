"""deploy/rig.toml.example and deploy/foxglove/: the shipped examples load through the real code
and say everything (a config key added without its line in the example fails here)."""

from __future__ import annotations

import dataclasses
import json
import tomllib
import typing
from pathlib import Path

from rig.core.config import TrialConfig, as_dict, load_config
from rig.core.topics import ALL, PLOT

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "rig.toml.example"
LAYOUT = ROOT / "deploy" / "foxglove" / "pts-rig.json"


def config_keys(cls: type = TrialConfig, prefix: str = "") -> set[str]:
    """Every dotted key of the config, a table-valued key (waveform.params) as itself."""
    keys = set()
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            keys |= config_keys(hints[f.name], f"{prefix}{f.name}.")
        else:
            keys.add(prefix + f.name)
    return keys


def file_keys(d: dict, prefix: str = "") -> set[str]:
    keys = set()
    for k, v in d.items():
        if isinstance(v, dict) and f"{prefix}{k}" != "waveform.params":
            keys |= file_keys(v, f"{prefix}{k}.")
        else:
            keys.add(prefix + k)
    return keys


def test_the_example_rig_toml_names_every_config_key():
    data = tomllib.loads(EXAMPLE.read_text())
    assert file_keys(data) == config_keys()


def test_the_example_rig_toml_loads_through_the_config_loader_as_the_defaults():
    assert as_dict(load_config(EXAMPLE, environ={})) == as_dict(load_config(environ={}))


def test_every_line_of_the_example_that_sets_a_key_explains_it():
    for n, line in enumerate(EXAMPLE.read_text().splitlines(), 1):
        if "=" in line and not line.lstrip().startswith("#") and not line.startswith("["):
            assert "#" in line, f"line {n} has no comment: {line}"


def test_the_foxglove_layout_shows_the_live_and_logged_channels():
    layout = json.loads(LAYOUT.read_text())
    text = json.dumps(layout)
    channels = {t.channel for t in ALL + PLOT}
    named = set()
    for topic in channels:
        if f'"{topic}' in text:
            named.add(topic)
    # Frames, boresight, true error, angles, prediction, drive, faults: each in some panel.
    for topic in ("/camera/frame", "/camera/boresight", "/plot/true_error", "/plot/target", "/plot/mirror",
                  "/plot/prediction", "/plot/drive", "/rig/faults"):
        assert topic in named, topic
    paths = [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]
    for path in paths:                        # every plotted path names a channel and a field it has
        topic, _, fieldname = path.partition(".")
        assert topic in channels, path
        cls = next(t.cls for t in ALL + PLOT if t.channel == topic)
        assert fieldname.split(".")[0] in cls.DESCRIPTOR.fields_by_name, path
