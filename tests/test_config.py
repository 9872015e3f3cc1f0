"""Config layers and validation: defaults < file < environment < command line."""

from __future__ import annotations

import pytest

from rig.core.config import ConfigError, load_config, parse_set


def test_layers_override_in_order(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text('duration_s = 7.0\n[controller]\nkind = "sp"\nrate_hz = 2000.0\n')
    env = {"RIG_CONTROLLER_RATE_HZ": "5000", "RIG_SEED": "9"}
    cfg = load_config(f, cli=parse_set(["seed=11"]), environ=env)
    assert cfg.duration_s == 7.0 and cfg.controller.kind == "sp"
    assert cfg.controller.rate_hz == 5000.0 and cfg.seed == 11


def test_config_objects_are_frozen():
    cfg = load_config(environ={})
    with pytest.raises(Exception):
        cfg.duration_s = 3.0  # type: ignore[misc]


@pytest.mark.parametrize("over,needle", [
    ({"controller": {"kind": "pid"}}, "unknown controller"),
    ({"controller": {"rate_hz": -1.0}}, "controller.rate_hz must be > 0"),
    ({"controller": {"rate_hz": 1234.0}}, "integer multiple"),
    ({"bench": {"frame_rate_hz": "fast"}}, "must be a number"),
    ({"bench": {"camera": {"backend": "usb"}}}, "unknown camera backend"),
    ({"nonsense": 1}, "unknown key"),
    ({"duration_s": 1.0, "settle_s": 2.0}, "settle_s"),
    ({"controller": {"cp": float("nan")}}, "finite"),
    ({"services": {"base_port": 65511}}, "base_port must be at most 65510"),
    ({"waveform": {"params": 3}}, "waveform.params must be a table"),
    ({"waveform": {"params": "x"}}, "waveform.params must be a table"),
    ({"duration_s": 1e9}, "duration_s must be <= 86400 s"),
])
def test_bad_values_raise_one_clear_config_error(over, needle):
    with pytest.raises(ConfigError, match=needle):
        load_config(cli=over, environ={})


def test_missing_or_broken_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml", environ={})
    bad = tmp_path / "bad.toml"
    bad.write_text("controller = [")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_config(bad, environ={})


def test_controller_aliases_are_accepted():
    assert load_config(cli={"controller": {"kind": "sp+tp"}}, environ={}).controller.kind == "sp_tp"


def test_the_port_plan_stays_inside_the_span_the_config_checks():
    from rig.core.config import PORT_PLAN_SPAN
    from rig.hosts.session import port_plan

    base = 65536 - PORT_PLAN_SPAN                # the highest base_port the config accepts
    assert base <= min(port_plan(base)) and max(port_plan(base)) <= 65535


def test_setting_one_waveform_parameter_keeps_the_others(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[waveform.params]\nfreq = "2"\n')
    assert dict(load_config(f, environ={}).waveform.params) == {"amplitude": "1mrad", "freq": "2"}
    cli = parse_set(["waveform.params.amplitude=0.5mrad"])
    assert dict(load_config(f, cli, environ={}).waveform.params) == {"amplitude": "0.5mrad", "freq": "2"}


def test_naming_another_waveform_starts_from_its_own_parameters():
    wf = load_config(cli={"waveform": {"name": "chirp", "params": {"f0": "1"}}}, environ={}).waveform
    assert wf.name == "chirp" and dict(wf.params) == {"f0": "1"}
    # Named alone (a file's [waveform] name = "manoeuvre", RIG_WAVEFORM_NAME): none of the sine's.
    assert dict(load_config(cli={"waveform": {"name": "manoeuvre"}}, environ={}).waveform.params) == {}
    from rig.nodes.design import design

    with pytest.raises(ConfigError, match="manoeuvre: missing required parameter"):   # (not "unknown freq")
        design(load_config(environ={"RIG_WAVEFORM_NAME": "manoeuvre"}))
    # The same waveform named again (any case): its parameters still merge.
    wf = load_config(cli={"waveform": {"name": "Sine", "params": {"freq": "3"}}}, environ={}).waveform
    assert dict(wf.params) == {"amplitude": "1mrad", "freq": "3"}
