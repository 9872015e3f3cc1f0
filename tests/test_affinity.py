"""Where the lockstep's pair runs (services.loop_cpus, rig/hosts/affinity.py): the pure decision,
the config's check, and `rig serve`'s one-line refusal. That a distributed trial's bench and
servo ran on one CPU, and that its payloads do not depend on it, is asserted in
tests/test_distributed.py (the exact-lockstep runs: the first pinned, the second not)."""

from __future__ import annotations

import os

import pytest

from rig.core.config import ConfigError, load_config, parse_cpu_list
from rig.hosts.affinity import LOOP_PAIR, loop_cpus
from tests.conftest import one_error_line
from tests.test_cli_ux import rig

TWO = frozenset({0, 1})


def services(**over):
    return load_config(cli={"services": over}, environ={}).services


@pytest.mark.parametrize(("text", "cpus"), [("3", {3}), ("0,2", {0, 2}), ("0-3,6", {0, 1, 2, 3, 6}),
                                            (" 1 , 2 ", {1, 2}), ("5-5", {5})])
def test_cpu_lists_are_read_as_taskset_writes_them(text, cpus):
    assert parse_cpu_list(text) == cpus


@pytest.mark.parametrize("text", ["", "x", "3-1", "-1", "1,", "1-", "0x1", "1_0", "+1", "\u0663", "0-99999999999"])
def test_a_bad_cpu_list_is_refused_by_the_config_naming_the_key(text):
    with pytest.raises(ConfigError, match=r"services\.loop_cpus must be 'auto', 'off' or CPUs"):
        services(loop_cpus=text)


def test_a_number_is_taken_as_a_cpu_list():      # `--set services.loop_cpus=1` parses as an integer
    assert services(loop_cpus=1).loop_cpus == "1"


def test_auto_puts_the_bench_and_the_servo_on_the_last_cpu_and_leaves_the_others():
    s = services()
    assert LOOP_PAIR == ("bench", "servo")
    assert loop_cpus(s, "bench", TWO) == loop_cpus(s, "servo", TWO) == {1}
    assert loop_cpus(s, "servo", frozenset({2, 5, 7})) == {7}
    for other in ("target", "camera", "controller", "recorder"):
        assert loop_cpus(s, other, TWO) is None


@pytest.mark.parametrize("over", [{"clock": "wall"}, {"lockstep": "off"}, {"loop_cpus": "off"}])
def test_auto_pins_nothing_without_a_lockstep_round_trip_or_when_told_not_to(over):
    assert loop_cpus(services(**over), "bench", TWO) is None


def test_auto_pins_nothing_on_one_cpu():
    assert loop_cpus(services(), "bench", frozenset({0})) is None


def test_a_cpu_list_is_taken_as_given_and_one_outside_the_allowed_cpus_is_refused():
    assert loop_cpus(services(loop_cpus="0"), "servo", TWO) == {0}
    assert loop_cpus(services(loop_cpus="0-1", clock="wall"), "bench", TWO) == TWO
    with pytest.raises(ConfigError, match=r"services\.loop_cpus = '1-2': bench may run on CPUs 0,1 only"):
        loop_cpus(services(loop_cpus="1-2"), "bench", TWO)


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="CPU affinity is Linux's")
def test_rig_serve_refuses_cpus_it_may_not_use_in_one_line_before_opening_anything():
    beyond = max(os.sched_getaffinity(0)) + 1
    r = rig("serve", "servo", "--rig", "affinity-test", "--set", f"services.loop_cpus={beyond}")
    assert r.returncode == 2
    line = one_error_line(r.stderr)
    assert f"services.loop_cpus = '{beyond}': servo may run on CPUs" in line
