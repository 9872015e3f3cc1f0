"""Bad input is rejected and counted, never passed on: controller and servo nodes."""

from __future__ import annotations

import math

import pytest

from rig.core import messages as m
from rig.core.config import BenchConfig, ControllerConfig, LogConfig, ServoConfig
from rig.core.topics import BORESIGHT, FAULTS, LINK_DRIVE, LINK_GYRO, VELOCITY_CMD
from rig.nodes.controller import Controller
from rig.nodes.servo import Servo


def boresight(seq, ex, ey, status=m.SpotStatus.OK):
    return m.BoresightError(header=m.header(seq, seq, "cam"), ex=ex, ey=ey, status=int(status), frame_seq=seq)


def outs_of(outs, topic):
    return [o.msg for o in outs if o.topic == topic]


def bare(**kw) -> ServoConfig:
    """A servo config for tests that feed made-up gyro samples without a plant: the rate observer
    (which would rightly find them implausible) is off. (The servos here hear the motor driver,
    as in-process: no zero-drive cycle at their start.)"""
    return ServoConfig(rate_residual_limit=0.0, **kw)


def test_controller_rejects_nan_and_lost_target_and_counts_them():
    c = Controller(ControllerConfig(kind="dccc"), BenchConfig(), LogConfig())
    outs = c.step(0, {BORESIGHT.name: [boresight(1, math.nan, 0.0)]})
    outs += c.step(1_000_000, {BORESIGHT.name: [boresight(2, 0.0, 0.0, m.SpotStatus.SATURATED)]})
    cmds = outs_of(outs, VELOCITY_CMD.name)
    assert all(math.isfinite(x.vx) and math.isfinite(x.vy) for x in cmds)
    assert c.faults.counts == {"boresight_not_finite": 1, "target_lost": 1}
    assert {f.code for f in outs_of(outs, FAULTS.name)} == {"boresight_not_finite", "target_lost"}


def test_controller_clamps_the_velocity_command_with_a_fault():
    c = Controller(ControllerConfig(kind="sp", velocity_limit=0.01), BenchConfig(), LogConfig())
    outs = c.step(0, {BORESIGHT.name: [boresight(1, 1.0, -1.0)]})
    cmd = outs_of(outs, VELOCITY_CMD.name)[0]
    assert (cmd.vx, cmd.vy) == (0.01, -0.01)
    assert c.faults.counts["velocity_limited"] == 1


def run_servo(servo, t_end_ns, cmd_until_ns, vx):
    period = servo.period_ns
    drives, t = [], 0
    while t < t_end_ns:
        inbox = {LINK_GYRO.name: [(0.0, 0.0)], VELOCITY_CMD.name: []}
        if t < cmd_until_ns and t % 1_000_000 == 0:
            inbox[VELOCITY_CMD.name].append(m.VelocityCommand(header=m.header(t, t, "ctl"), vx=vx, vy=0.0))
        outs = servo.step(t, inbox)
        drives.append((t, outs_of(outs, LINK_DRIVE.name)[-1], servo.vcmd[0] * servo.ramp))
        t += period
    return drives


def test_servo_ramps_to_zero_when_commands_stop_within_the_timeout():
    cfg = bare()
    servo = Servo(cfg, 50.0, LogConfig(), motor_status=True)
    drives = run_servo(servo, 400_000_000, 100_000_000, 0.01)
    timeout_ns = cfg.cmd_timeout_frames / 50.0 * 1e9
    ramp_ns = cfg.ramp_s * 1e9
    used_late = [v for t, _, v in drives if t > 100_000_000 + timeout_ns + ramp_ns]
    used_live = [v for t, _, v in drives if t < 100_000_000]
    assert used_live[-1] == 0.01 and used_late and all(v == 0.0 for v in used_late)
    assert servo.faults.counts["velocity_cmd_timeout"] == 1


@pytest.mark.parametrize("rate_hz", [1000.0, 5000.0])
def test_the_timeout_ramp_ends_at_zero_exactly_ramp_s_after_it_began(rate_hz):
    # Stepped down by subtraction it left ~1e-16 of the command after ramp_s (1 - 15 x 1/15 > 0
    # in floats): the motor still moved a period late, and the hold began a period late.
    cfg = bare(rate_hz=rate_hz)
    servo = Servo(cfg, 50.0, LogConfig(), motor_status=True)
    used = [v for _, _, v in run_servo(servo, 300_000_000, 100_000_000, 0.01)]
    ramp = used[max(i for i, v in enumerate(used) if v == 0.01) + 1:]
    n = round(cfg.ramp_s * rate_hz)
    assert all(v > 0.0 for v in ramp[:n - 1]) and ramp[n - 1] == 0.0 and set(ramp[n - 1:]) == {0.0}


def test_servo_never_passes_a_nan_command_to_the_motor():
    servo = Servo(ServoConfig(), 50.0, LogConfig(), motor_status=True)
    bad = m.VelocityCommand(header=m.header(0, 0, "ctl"), vx=math.nan, vy=math.inf)
    outs = servo.step(0, {LINK_GYRO.name: [(0.0, 0.0)], VELOCITY_CMD.name: [bad]})
    drive = outs_of(outs, LINK_DRIVE.name)[-1]
    assert all(math.isfinite(d) for d in drive) and drive == (0.0, 0.0)
    assert servo.faults.counts["velocity_cmd_not_finite"] == 1


def test_servo_clamps_the_drive_to_its_limit():
    servo = Servo(bare(drive_limit=0.5), 50.0, LogConfig(), motor_status=True)
    drives = run_servo(servo, 20_000_000, 20_000_000, 0.5)
    assert max(abs(d[1][0]) for d in drives) <= 0.5
    assert servo.faults.counts["drive_limited"] >= 1


def test_estop_latches_the_drive_at_zero_until_reset():
    servo = Servo(bare(), 50.0, LogConfig(), motor_status=True)
    cmd = m.VelocityCommand(header=m.header(0, 0, "ctl"), vx=0.01, vy=0.0)
    stop = m.TrialEvent(header=m.header(0, 0, "operator"), text="stop")
    reset = m.TrialEvent(header=m.header(0, 0, "operator"), text="reset")

    def step(t, cmds=(), estop=()):
        outs = servo.step(t, {LINK_GYRO.name: [(0.0, 0.0)], VELOCITY_CMD.name: list(cmds), "servo/estop": list(estop)})
        return outs_of(outs, LINK_DRIVE.name)[-1]

    assert step(0, [cmd]) != (0.0, 0.0)
    assert step(200_000, [cmd], [stop]) == (0.0, 0.0)
    assert step(400_000, [cmd]) == (0.0, 0.0)          # commands are ignored while latched
    assert step(600_000, [], [reset]) == (0.0, 0.0)    # reset alone does not move the motor
    assert step(800_000, [cmd]) != (0.0, 0.0)
    assert servo.faults.counts["estop"] == 1


# What the controller does when frames stop (the command to zero within three frames, LOST, and
# a fresh start at the next frame): tests/test_safety_chain.py.


def test_servo_limits_rate_and_stops_at_the_angle_limit():
    from rig.core.topics import MOTOR
    from rig.signals.metrics import concat_blocks

    servo = Servo(bare(rate_limit=0.1, angle_limit=0.001), 50.0, LogConfig(), motor_status=True)
    outs, t = [], 0
    for k in range(400):                       # 80 ms at 5 kHz, the mirror turning at 0.05 rad/s
        cmd = [m.VelocityCommand(header=m.header(t, k, "ctl"), vx=1.0, vy=-0.05)]
        outs += servo.step(t, {LINK_GYRO.name: [(0.05, -0.05)], VELOCITY_CMD.name: cmd})
        t += servo.period_ns
    outs += servo.finish(t)
    motor = concat_blocks(outs_of(outs, MOTOR.name))
    assert (motor["vcmd_x"][0], motor["vcmd_y"][0]) == (0.1, -0.05)   # 1 rad/s asked, 0.1 allowed
    assert servo.angle[0] > 0.001 and (motor["vcmd_x"][-1], motor["vcmd_y"][-1]) == (0.0, 0.0)
    assert servo.faults.counts["motion_limited"] >= 1


def test_servo_holds_through_a_short_gyro_gap_and_drops_the_drive_when_the_gyro_is_lost():
    servo = Servo(bare(rate_hz=1000.0), 50.0, LogConfig(), motor_status=True)
    cmd = m.VelocityCommand(header=m.header(0, 0, "ctl"), vx=0.01, vy=0.0)
    drive = outs_of(servo.step(0, {LINK_GYRO.name: [(0.0, 0.0)], VELOCITY_CMD.name: [cmd]}), LINK_DRIVE.name)[-1]
    assert drive != (0.0, 0.0)
    short = servo.step(8_000_000, {LINK_GYRO.name: [], VELOCITY_CMD.name: [cmd]})    # 8 ms without gyro
    assert outs_of(short, LINK_DRIVE.name)[-1] != (0.0, 0.0) and "gyro_timeout" not in servo.faults.counts
    lost = servo.step(30_000_000, {LINK_GYRO.name: [], VELOCITY_CMD.name: [cmd]})    # 30 ms without gyro
    assert outs_of(lost, LINK_DRIVE.name) == [(0.0, 0.0)] and servo.faults.counts["gyro_timeout"] == 1


def test_servo_samples_a_faster_gyro_at_its_own_rate_and_replays_a_burst_one_cycle_per_missed_period():
    """In-process, a 1 kHz servo gets the five 5 kHz physics samples of each tick: it closes C_v
    once, on the newest. Across processes, after a stall the bus delivers the samples of several
    missed periods at once: one C_v cycle each, at their own times."""
    servo = Servo(bare(rate_hz=1000.0), 50.0, LogConfig(block_s=0.001), motor_status=True)
    cmd = m.VelocityCommand(header=m.header(0, 0, "ctl"), vx=0.01, vy=0.0)
    motor = []
    for k in range(3):
        fast = [(1e-4 * i, 0.0) for i in range(5)]          # 5 samples in one 1 ms tick
        motor += outs_of(servo.step(k * 1_000_000, {LINK_GYRO.name: fast, VELOCITY_CMD.name: [cmd]}), "servo/motor")
    assert [b.t0_ns for b in motor] == [0, 1_000_000, 2_000_000]      # one cycle per tick, never in the past
    burst = outs_of(servo.step(6_000_000, {LINK_GYRO.name: [(0.0, 0.0)] * 4, VELOCITY_CMD.name: [cmd]}),
                    "servo/motor")
    assert [b.t0_ns for b in burst] == [3_000_000, 4_000_000, 5_000_000, 6_000_000]
