"""A network partition between the rig's two hosts, on purpose: `rig trial --distributed --fault
partition@2s:3s`. The trial runner puts bench, servo and target in a network namespace of their
own ("host A"), joined by a veth pair to this one, where camera, controller and recorder run ("host
B"), the way a lab splits the rig over two machines (deploy/systemd/pts-rig-host-*.target); the
link goes down for 3 s of wall time mid-trial.

Zenoh's lease (10 s) outlives it, so no service is lost: in exact lockstep the bench waits for the
servo, the servo for the controller's commands, and the virtual world holds still through the
partition and carries on after it: the trial completes, no command or frame timeout fires, and
the tracking error is that of a trial without a partition.

Runs where network namespaces can be made (root, iproute2); skips with the reason elsewhere.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rig.core import messages as m
from rig.core.config import to_toml
from rig.hosts.netns import why_not
from rig.logs.mcap import read_messages
from rig.signals.metrics import concat_blocks
from tests.conftest import trial_cfg

cannot = why_not()
pytestmark = [pytest.mark.zenoh, pytest.mark.skipif(cannot is not None, reason=cannot or "")]


def test_a_three_second_partition_between_the_hosts_holds_the_virtual_world_and_the_trial_completes(tmp_path):
    cfg = trial_cfg(duration_s=6.0, settle_s=1.0, bench={"camera": {"backend": "synthetic"}},
                    servo={"rate_hz": 1000.0}, controller={"delay_source": "stamp"}, log={"frame_crop": 32},
                    waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}})
    config = tmp_path / "rig.toml"
    config.write_text(to_toml(cfg))
    out = tmp_path / "split.mcap"
    run = subprocess.run([sys.executable, "-m", "rig.cli", "trial", "--distributed", "--config", str(config),
                          "--fault", "partition@2s:3s", "--out", str(out), "--quiet", "--log-dir",
                          str(tmp_path / "logs")], capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "injected: partition@2s:3s at t = " in run.stdout
    assert subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.count("rigp-") == 0
    log = read_messages(out)
    end_ns = round(cfg.duration_s * 1e9)   # (at the end the services stop: their peers see them go)
    faults = {f.code for f in log.messages.get("rig/faults", []) if f.header.stamp_ns < end_ns}
    assert not faults & {"velocity_cmd_timeout", "gyro_timeout", "frames_stale"} and not any(
        c.startswith("peer_lost") for c in faults), faults
    bench = [json.loads(st.json) for st in log.messages["rig/status"] if st.service == "bench"][-1]
    assert bench["servo_hold_ms"] >= 2500, bench                # the world held through the partition
    truth = concat_blocks(log.messages["bench/truth"])
    assert (truth.t[1:] - truth.t[:-1]).max() < 1e-3            # and has no gap
    err = truth["target_x"] - truth["mirror_x"]
    during = (truth.t > 1.0) & (truth.t < 6.0)
    assert abs(err[during]).max() < 60e-6, abs(err[during]).max()
    kinds = [e.kind for e in log.messages["trial/events"]]
    assert m.EventKind.FAULT_START in kinds and m.EventKind.FAULT_END in kinds
    stop = json.loads([e for e in log.messages["trial/events"] if e.kind == m.EventKind.TRIAL_STOP][-1].json)
    assert stop["verdict"] == "completed" and stop["injected"][0].startswith("partition@2s:3s")
