"""The fused velocity loop (rig.runners.scheduler.fuse): in-process, the bench and the servo step
as one loop between the ticks where anything else is due. It is only a faster way of stepping
them: every message is the one the nodes stepped one by one give, also when a fault, a limit or a
frame falls inside a fused span (each case below makes sure its event really happens). The lifted
spans, which fuse further with arithmetic of their own, are tests/test_loop_span.py's: here they
are off."""

from __future__ import annotations

import copy
from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from rig.runners.scheduler import Scheduler
from rig.runners.trial import prepare, run_trial
from tests.conftest import recorded_schedulers, trial_cfg

NOISY = {"gyro_noise": 1e-4, "frame_jitter_s": 0.001, "gyro_lsb": 1e-6}

# case: (config overrides, a fault the trial must raise, or None). The limits a valid config keeps
# the mirror from (the servo's angle limit, the limit switch, the stops) are the node tests' below.
CASES = {
    "noisy quantised gyro, jittered frames, crops logged": ({"bench": NOISY, "log": {"frame_crop": 32}}, None),
    "ideal camera": ({"bench": {"camera": {"backend": "ideal"}}}, None),
    "averaged exposure": ({"bench": {"exposure_s": 0.005}}, None),
    "drive clamped by the servo": ({"servo": {"drive_limit": 0.0005}}, "servo.drive_limited"),
    "biased gyro: the servo cuts its drive": ({"bench": {"gyro_bias": 0.2}}, "servo.gyro_implausible"),
    "target leaves the field of view": ({"waveform": {"name": "sine", "params": {"amplitude": "9mrad", "freq": 1}}},
                                        "controller.target_lost"),
    "sp controller": ({"controller": {"kind": "sp"}}, None),
    "dual loop": ({"controller": {"kind": "dual"}}, None),
    "blend controller": ({"controller": {"kind": "blend"}}, None),
}


def _run(over: dict, fuse: bool, monkeypatch) -> tuple[list, dict, int]:
    """(payloads, faults, fused ticks) of a 1.2 s trial with or without the fused loop."""
    made = recorded_schedulers(monkeypatch)
    res = run_trial(prepare(trial_cfg(duration_s=1.2, settle_s=0.2, seed=3, **over)), keep_payloads=True, fuse=fuse,
                    spans=False)
    return res.payloads, res.faults, made[0].fused_ticks


@pytest.mark.parametrize("case", list(CASES))
def test_the_fused_loop_gives_every_message_the_nodes_stepped_one_by_one_give(case, monkeypatch):
    over, fault = CASES[case]
    fused, faults, ticks = _run(over, True, monkeypatch)
    plain, plain_faults, plain_ticks = _run(over, False, monkeypatch)
    assert plain_ticks == 0 and ticks > 0          # it ran fused, and the reference did not
    if fault is not None:
        assert faults.get(fault), f"{case}: no {fault} among {faults}"
    assert faults == plain_faults
    assert len(fused) == len(plain)
    for i, (a, b) in enumerate(zip(fused, plain)):
        assert a == b, f"{case}: message {i} differs: {a[0]} at {a[1]} ns vs {b[0]} at {b[1]} ns"


def test_most_ticks_of_an_ordinary_trial_run_fused(monkeypatch):
    _, _, ticks = _run({}, True, monkeypatch)
    assert ticks >= 0.75 * 1.2 * 5000         # all but the controller's ticks (1 in 5) and a few more


def test_a_fault_plan_runs_unfused_its_injector_wraps_the_nodes(monkeypatch):
    over = {"faults": [{"kind": "gyro_stuck", "at": 0.3, "duration": 0.1}]}
    _, faults, ticks = _run(over, True, monkeypatch)
    assert ticks == 0


def test_a_servo_slower_than_the_physics_is_not_fused(monkeypatch):
    _, _, ticks = _run({"servo": {"rate_hz": 1000.0}}, True, monkeypatch)
    assert ticks == 0


# -- the nodes' quiet steps against their steps, in states a valid trial keeps away from -----------

def _state(obj, depth=0):
    """Everything a node holds that a step may change (numbers, containers, nested objects)."""
    if depth > 4 or callable(obj):
        return "<fn>"
    if isinstance(obj, (int, float, str, bytes, type(None))):
        return obj
    if isinstance(obj, (list, tuple, deque)):
        return [_state(v, depth + 1) for v in obj]
    if isinstance(obj, dict):
        return {k: _state(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, np.random.Generator):
        return obj.bit_generator.state
    fields = getattr(obj, "__dict__", None) or {k: getattr(obj, k) for k in getattr(obj, "__slots__", ())}
    return {k: _state(v, depth + 1) for k, v in fields.items() if k not in ("cfg", "design", "optics", "camera")}


def _nodes():
    from rig.nodes.graph import in_process_nodes

    nodes = {n.name: n for n in in_process_nodes(prepare(trial_cfg(duration_s=1.0, bench={"gyro_noise": 1e-4})).design)}
    return nodes["bench"], nodes["servo"]


def _warm(bench, servo, ticks=50):
    """A few ordinary ticks of the two alone (the motor driver armed, C_v running)."""
    drive = (0.0, 0.0)
    for k in range(ticks):
        t = k * bench.period_ns
        outs = bench.step(t, {"link/drive": [drive], "link/target": []})
        gyro = [o.msg for o in outs if o.topic == "link/gyro"]
        outs = servo.step(t, {"link/gyro": gyro, "controller/velocity_cmd": [], "servo/estop": [],
                              "link/motor_status": []})
        drive = next(o.msg for o in outs if o.topic == "link/drive")
    return ticks * bench.period_ns, drive


BENCH_STATES = {
    "mirror crosses the limit switch": lambda b: setattr(b.plant[0], "x", [0.0, b.motor.safe_angle - 1e-7, 2.0]),
    "mirror hits its mechanical stop": lambda b: (setattr(b.plant[1], "x", [0.0, 0.0495, 5.0]),
                                                  setattr(b.motor, "safe_angle", 1.0)),
}


@pytest.mark.parametrize("case", list(BENCH_STATES))
def test_the_bench_quiet_step_is_its_step(case):
    bench, servo = _nodes()
    t, drive = _warm(bench, servo)
    BENCH_STATES[case](bench)
    twin = copy.deepcopy(bench)
    assert bench.quiet(t, drive)
    outs: list = []
    gyro = bench.quiet_step(t, drive, outs)
    ref = twin.step(t, {"link/drive": [drive], "link/target": []})
    assert [o for o in ref if o.topic != "link/gyro"] == outs and outs   # (the fault it raised, ...)
    assert [o.msg for o in ref if o.topic == "link/gyro"] == [gyro]
    assert _state(bench) == _state(twin)


SERVO_STATES = {
    "past the angle limit": lambda s: ([x.__setitem__(1, s.cfg.angle_limit * 1.01) for x in s.obs_x],
                                       setattr(s, "vcmd", [0.01, 0.01])),
    "gyro disagrees with the drive": lambda s: setattr(s, "residual", [0.069, 0.0]),
    "drive clamped": lambda s: setattr(s, "vcmd", [0.4, -0.4]),
}


@pytest.mark.parametrize("case", list(SERVO_STATES))
def test_the_servo_quiet_step_is_its_step(case):
    bench, servo = _nodes()
    t, drive = _warm(bench, servo)
    if case == "drive clamped":
        servo.cfg = replace(servo.cfg, drive_limit=1e-6)
    SERVO_STATES[case](servo)
    rate = (0.3, 0.0) if case == "gyro disagrees with the drive" else (1e-4, -2e-4)
    twin = copy.deepcopy(servo)
    assert servo.quiet(t)
    outs: list = []
    drive = servo.quiet_step(t, rate, outs)
    ref = twin.step(t, {"link/gyro": [rate], "controller/velocity_cmd": [], "servo/estop": [], "link/motor_status": []})
    assert [o for o in ref if o.topic != "link/drive"] == outs and outs
    assert [o.msg for o in ref if o.topic == "link/drive"] == [drive]
    assert _state(servo) == _state(twin)


def test_an_unusual_tick_is_not_quiet():
    bench, servo = _nodes()
    t, drive = _warm(bench, servo)
    assert bench.quiet(t, drive) and servo.quiet(t)
    assert not bench.quiet(t, (float("nan"), 0.0)) and not bench.quiet(t, (1e9, 0.0)) and not bench.quiet(t, [0.0])
    assert not bench.quiet(t + bench.period_ns * 1000, drive)      # the driver's status is due
    servo.estopped = True
    assert not servo.quiet(t)
    servo.estopped = False
    assert not servo.quiet(t + servo.gyro_timeout_ns + servo.period_ns)   # a gap in its cycles


def test_a_node_that_raises_in_a_fused_span_is_named_with_the_instant():
    from rig.nodes.graph import FUSED_LOOP, in_process_nodes
    from rig.runners.scheduler import NodeError

    cfg = trial_cfg(duration_s=1.0)
    nodes = in_process_nodes(prepare(cfg).design)
    sched = Scheduler(round(1e9 / cfg.bench.physics_rate_hz))
    for n in nodes:
        sched.add(n)
    sched.fuse(*FUSED_LOOP)
    servo = next(n for n in nodes if n.name == "servo")
    real = servo.quiet_step

    def failing(t_ns, rate, outs):
        if t_ns >= 300_000_000:
            raise ZeroDivisionError("a bug")
        return real(t_ns, rate, outs)

    servo.quiet_step = failing
    with pytest.raises(NodeError) as err:
        sched.run_until(1_000_000_000)
    assert err.value.node == "servo" and err.value.t_ns == 300_200_000 and sched.fused_ticks > 0
