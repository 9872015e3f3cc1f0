"""The safety chain in the pure nodes: the bench's motor driver, the servo's cuts, the controller's
frame rules. Loops are closed through the real nodes on the deterministic scheduler where a
plant matters (a made-up gyro would rightly look implausible to the servo's rate observer)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.core import messages as m
from rig.core.config import MIRROR_STOP_RAD, BenchConfig, CameraConfig, ControllerConfig, LogConfig, ServoConfig
from rig.core.faults import FaultCounter
from rig.core.node import Out
from rig.core.topics import (
    BORESIGHT,
    FAULTS,
    LINK_DRIVE,
    LINK_GYRO,
    LINK_MOTOR,
    LINK_TARGET,
    MOTOR,
    SERVO_STATE,
    TRUTH,
    VELOCITY_CMD,
)
from rig.nodes.bench import Bench
from rig.nodes.controller import Controller
from rig.nodes.motor import MotorDriver, MotorState
from rig.nodes.servo import Servo
from rig.runners.scheduler import Scheduler
from rig.signals.metrics import concat_blocks

MS = 1_000_000
IDEAL = BenchConfig(camera=CameraConfig(backend="ideal"))


def msgs(outs, topic):
    return [o.msg for o in outs if o.topic == topic]


def codes(outs):
    return [f.code for f in msgs(outs, FAULTS.name)]


# ----------------------------------------------------------------------------- motor driver

def test_motor_driver_watchdog_starts_with_the_first_frame_cuts_after_the_timeout_and_rearms_on_a_zero_frame():
    md = MotorDriver(BenchConfig(), FaultCounter("bench"))
    outs: list[Out] = []
    assert md.applied(0, [], outs) == (0.0, 0.0) and md.state is MotorState.FOLLOWING      # not armed: no trip
    assert md.applied(50 * MS, [], outs) == (0.0, 0.0) and md.state is MotorState.FOLLOWING
    assert md.applied(51 * MS, [(0.2, -0.1)], outs) == (0.2, -0.1)
    assert md.applied(61 * MS, [], outs) == (0.2, -0.1)                                    # 10 ms: still held
    outs.clear()
    assert md.applied(61 * MS + 200_000, [], outs) == (0.0, 0.0)                           # > 10 ms: coils off
    assert md.state is MotorState.WATCHDOG and "drive_watchdog" in codes(outs)
    assert msgs(outs, LINK_MOTOR.name) == [int(MotorState.WATCHDOG)]
    assert md.applied(70 * MS, [(0.2, -0.1)], outs) == (0.0, 0.0)                          # a drive does not re-arm
    assert md.applied(71 * MS, [(0.0, 0.0), (0.3, 0.0)], outs) == (0.3, 0.0)                # a zero frame does
    assert md.state is MotorState.FOLLOWING


def test_motor_driver_rejects_invalid_frames_and_clamps_what_no_sender_may_exceed():
    md = MotorDriver(BenchConfig(drive_limit=0.5), FaultCounter("bench"))
    outs: list[Out] = []
    assert md.applied(0, [(math.nan, 0.0), ("x", 1), (1.0,)], outs) == (0.0, 0.0)
    assert codes(outs).count("drive_frame_invalid") == 1 and md.faults.counts["drive_frame_invalid"] == 3
    assert md.last_valid_ns is None                                                          # still not armed
    assert md.applied(MS, [(9.0, -9.0)], outs) == (0.5, -0.5) and "drive_limited" in codes(outs)


def test_limit_switch_latches_the_coils_off_with_a_fatal_fault():
    md = MotorDriver(BenchConfig(), FaultCounter("bench"))
    outs: list[Out] = []
    md.applied(0, [(0.01, 0.0)], outs)
    md.check_angle(MS, 0.0401, 0.0, outs)
    fatal = [f for f in msgs(outs, FAULTS.name) if f.code == "limit_switch"]
    assert fatal and fatal[0].severity == m.Severity.FATAL and md.state is MotorState.LIMIT_SWITCH
    assert md.applied(2 * MS, [(0.0, 0.0)], outs) == (0.0, 0.0)                             # latched: no re-arm
    assert md.applied(3 * MS, [(0.01, 0.0)], outs) == (0.0, 0.0)


# ----------------------------------------------------------------------------- bench

def bench_with_drive(drive_of_t, t_end_ns, cfg: BenchConfig | None = None) -> tuple[Bench, list[Out]]:
    b = Bench(cfg or IDEAL, LogConfig(),
              np.random.default_rng(0))
    outs: list[Out] = []
    t = 0
    while t < t_end_ns:
        d = drive_of_t(t)
        outs += b.step(t, {LINK_DRIVE.name: [] if d is None else [d], LINK_TARGET.name: []})
        t += b.period_ns
    outs += b.finish(t)
    return b, outs


def test_a_forged_full_drive_never_takes_the_mirror_past_its_mechanical_stop():
    """The issue's forged MotorCommand frames (drive 9 for 200 ms sent the mirror to 21 rad)."""
    b, outs = bench_with_drive(lambda t: (9.0, -9.0) if t < 200 * MS else (0.0, 0.0), 300 * MS)
    truth = concat_blocks(msgs(outs, TRUTH.name))
    assert np.abs(truth["mirror_x"]).max() <= MIRROR_STOP_RAD and np.abs(truth["mirror_y"]).max() <= MIRROR_STOP_RAD
    assert {"limit_switch", "mechanical_stop"} <= set(b.faults.counts)
    # the log alone shows what the motor did: full drive until the switch, then nothing
    cut = np.flatnonzero(truth["drive_x"] == 0.0)
    assert truth["drive_x"][1] == 9.0 and cut[cut > 1][0] * 0.2 < 5.0      # coils off within 5 ms


def test_truth_records_the_drive_applied_at_the_motor_and_it_is_zero_within_20_ms_of_silence():
    b, outs = bench_with_drive(lambda t: (0.001, 0.002) if t < 100 * MS else None, 200 * MS)
    truth = concat_blocks(msgs(outs, TRUTH.name))
    on = truth.t < 0.1
    assert np.all(truth["drive_x"][on][1:] == 0.001) and np.all(truth["drive_y"][on][1:] == 0.002)
    zero = truth.t[(truth.t > 0.1) & (truth["drive_x"] == 0.0) & (truth["drive_y"] == 0.0)]
    assert zero[0] - 0.1 <= 0.020 and np.all(truth["drive_x"][truth.t >= zero[0]] == 0.0)
    assert b.faults.counts["drive_watchdog"] == 1


def test_a_mirror_pushed_into_its_stop_is_held_there_without_bouncing_out():
    b = Bench(IDEAL, LogConfig(), np.random.default_rng(0))
    b.step(0, {LINK_DRIVE.name: [], LINK_TARGET.name: []})
    b.plant[0].x = [0.0, MIRROR_STOP_RAD + 0.01, 2.0]          # beyond the stop, moving outwards
    outs = b.step(b.period_ns, {LINK_DRIVE.name: [], LINK_TARGET.name: []})
    assert b.plant[0].x[1] == MIRROR_STOP_RAD and b.plant[0].x[2] == 0.0 and "mechanical_stop" in codes(outs)


# ----------------------------------------------------------------------------- servo in a loop

class Commander:
    """A scripted controller: ``cmd(t)`` -> (vx, vy, state) or None (silent)."""

    name = "controller"
    subscriptions: tuple[str, ...] = ()

    def __init__(self, cmd, period_ns=MS) -> None:
        self.cmd, self.period_ns, self.seq = cmd, period_ns, 0

    def step(self, t_ns, inbox):
        c = self.cmd(t_ns)
        if c is None:
            return []
        vx, vy, state = c
        self.seq += 1
        return [Out(VELOCITY_CMD.name, m.VelocityCommand(header=m.header(t_ns, self.seq, "ctl"), vx=vx, vy=vy,
                                                         state=int(state)))]

    def finish(self, t_ns):
        return []


class Tap:
    def __init__(self) -> None:
        self.by_topic: dict[str, list] = {}

    def __call__(self, t_ns, topic, msg) -> None:
        self.by_topic.setdefault(topic, []).append((t_ns, msg))

    def msgs(self, topic):
        return [msg for _, msg in self.by_topic.get(topic, [])]


def servo_loop(cmd, t_end_ns, servo_cfg: ServoConfig | None = None, gate=None) -> tuple[Servo, Tap]:
    """bench + servo + a scripted command source; ``gate(t, topic)`` may drop link frames."""
    bench = Bench(IDEAL, LogConfig(),
                  np.random.default_rng(0))
    servo = Servo(servo_cfg or ServoConfig(), 50.0, LogConfig(), motor_status=True)
    sched = Scheduler(bench.period_ns)
    nodes = [bench, Commander(cmd), servo]
    if gate is not None:
        nodes = [_Gated(n, gate) for n in nodes]
    for n in nodes:
        sched.add(n)
    tap = Tap()
    sched.tap(tap)
    sched.run_until(t_end_ns)
    sched.finish()
    return servo, tap


class _Gated:
    def __init__(self, node, gate) -> None:
        self.node, self.gate = node, gate
        self.name, self.period_ns, self.subscriptions = node.name, node.period_ns, node.subscriptions

    def step(self, t, inbox):
        return [o for o in self.node.step(t, inbox) if not self.gate(t, o.topic)]

    def finish(self, t):
        return self.node.finish(t)


def tracking(t):
    return (0.005 * math.sin(2 * math.pi * t * 1e-9), 0.0, m.CommandState.TRACKING)


def test_when_commands_stop_the_velocity_command_is_zero_within_three_frames_then_held_then_the_drive_is_cut():
    cfg = ServoConfig()
    servo, tap = servo_loop(lambda t: tracking(t) if t < 300 * MS else None, 1200 * MS, cfg)
    motor = concat_blocks(tap.msgs(MOTOR.name))
    truth = concat_blocks(tap.msgs(TRUTH.name))
    last_cmd = 0.299
    vzero = motor.t[(motor.t > last_cmd) & (motor["vcmd_x"] == 0.0)][0]
    assert vzero - last_cmd <= 3 * 0.020                                    # within three frames
    held = (truth.t > vzero) & (truth.t < vzero + cfg.hold_s - 0.01)
    assert np.all(truth["drive_x"][held] != 0.0)                           # held still by the loop meanwhile
    cut = truth.t[(truth.t > vzero) & (truth["drive_x"] == 0.0) & (truth["drive_y"] == 0.0)][0]
    assert cut - vzero == pytest.approx(cfg.hold_s, abs=0.002)              # the documented hold
    assert np.all(truth["drive_x"][truth.t >= cut] == 0.0)
    states = tap.msgs(SERVO_STATE.name)
    assert [s.state for s in states] == [m.DriveState.STANDBY]


def test_a_fresh_tracking_command_rearms_the_servo_on_standby():
    servo, tap = servo_loop(lambda t: tracking(t) if t < 300 * MS or t >= 1000 * MS else None, 1100 * MS)
    drives = [(t, d) for t, d in tap.by_topic[LINK_DRIVE.name] if t >= 1000 * MS]
    assert drives[0][0] == 1000 * MS and drives[0][1] != (0.0, 0.0)        # at once: its zero frames re-armed
    assert [s.state for s in tap.msgs(SERVO_STATE.name)] == [m.DriveState.STANDBY, m.DriveState.DRIVING]
    assert servo.cut is None and "drive_watchdog" not in [f.code for f in tap.msgs(FAULTS.name)]


def test_a_servo_that_cannot_hear_the_motor_driver_starts_and_resumes_with_a_zero_frame_cycle():
    """As a service (no motor status) it may be a restart after the driver tripped: its first cycle,
    and the first after a gap in its own cycles, send only the zero frame that re-arms the driver."""
    servo = Servo(ServoConfig(rate_residual_limit=0.0), 50.0, LogConfig())
    cmd = m.VelocityCommand(header=m.header(0, 1, "ctl"), vx=0.01, vy=0.0)

    def drive(t):
        return msgs(servo.step(t, {LINK_GYRO.name: [(0.0, 0.0)], VELOCITY_CMD.name: [cmd]}), LINK_DRIVE.name)

    assert drive(0) == [(0.0, 0.0)]
    assert drive(200_000)[-1] != (0.0, 0.0)
    assert drive(50 * MS) == [(0.0, 0.0)] and servo.faults.counts["servo_resumed"] == 1   # after a 50 ms gap
    assert drive(50 * MS + 200_000)[-1] != (0.0, 0.0)


def test_lost_commands_are_held_then_cut():
    def cmd(t):
        return tracking(t) if t < 200 * MS else (0.0, 0.0, m.CommandState.LOST)
    servo, tap = servo_loop(cmd, 900 * MS)
    truth = concat_blocks(tap.msgs(TRUTH.name))
    cut = truth.t[(truth.t > 0.2) & (truth["drive_x"] == 0.0) & (truth["drive_y"] == 0.0)][0]
    assert cut == pytest.approx(0.2 + ServoConfig().hold_s, abs=0.002)


def test_servo_does_not_act_on_a_command_issued_before_it_started():
    servo = Servo(ServoConfig(rate_residual_limit=0.0), 50.0, LogConfig())
    old = m.VelocityCommand(header=m.header(5 * MS, 1, "ctl"), vx=0.3, vy=0.0)
    outs = servo.step(10 * MS, {LINK_GYRO.name: [(0.0, 0.0)], VELOCITY_CMD.name: [old]})
    assert servo.vcmd == [0.0, 0.0] and "velocity_cmd_before_start" in codes(outs)
    assert msgs(outs, LINK_DRIVE.name)[-1] == (0.0, 0.0)


def test_a_silent_gyro_cuts_the_drive_and_the_servo_restarts_from_rest_when_it_returns():
    def gate(t, topic):
        return topic == LINK_GYRO.name and 200 * MS <= t < 300 * MS
    servo, tap = servo_loop(tracking, 500 * MS, gate=gate)
    truth = concat_blocks(tap.msgs(TRUTH.name))
    zero = truth.t[(truth.t >= 0.2) & (truth["drive_x"] == 0.0) & (truth["drive_y"] == 0.0)][0]
    assert zero - 0.2 <= 0.020
    assert servo.faults.counts["gyro_timeout"] == 1 and servo.faults.counts["servo_resumed"] == 1
    back = [d for t, d in tap.by_topic[LINK_DRIVE.name] if t >= 300 * MS]
    assert back[0] == (0.0, 0.0) and back[1] != (0.0, 0.0)                  # a zero-frame cycle, then driving
    reasons = [s.reason for s in tap.msgs(SERVO_STATE.name)]
    assert reasons[0] == "gyro lost" and tap.msgs(SERVO_STATE.name)[-1].state == m.DriveState.DRIVING


def test_lost_drive_frames_trip_the_motor_driver_and_the_servo_rearms_it_when_they_return():
    def gate(t, topic):
        return topic == LINK_DRIVE.name and 200 * MS <= t < 260 * MS
    servo, tap = servo_loop(tracking, 600 * MS, gate=gate)
    truth = concat_blocks(tap.msgs(TRUTH.name))
    zero = truth.t[(truth.t >= 0.2) & (truth["drive_x"] == 0.0)][0]
    assert zero - 0.2 <= 0.020
    assert np.any(truth["drive_x"][truth.t > 0.3] != 0.0)                  # driving again
    assert np.abs(truth["mirror_x"]).max() < 0.01
    bench_codes = [f.code for f in tap.msgs(FAULTS.name) if f.header.source == "bench"]
    assert "drive_watchdog" in bench_codes and "drive_rearmed" in bench_codes


def test_a_stuck_gyro_is_found_implausible_and_the_drive_cut_before_the_mirror_runs_away():
    stuck = {}

    class StuckGyro(_Gated):
        def step(self, t, inbox):
            outs = self.node.step(t, inbox)
            if t >= 200 * MS:
                outs = [Out(o.topic, stuck.setdefault("v", o.msg)) if o.topic == LINK_GYRO.name else o for o in outs]
            return outs

    bench = Bench(IDEAL, LogConfig(),
                  np.random.default_rng(0))
    servo = Servo(ServoConfig(), 50.0, LogConfig(), motor_status=True)
    sched = Scheduler(bench.period_ns)
    for n in (StuckGyro(bench, None), Commander(tracking), servo):
        sched.add(n)
    tap = Tap()
    sched.tap(tap)
    sched.run_until(400 * MS)
    truth = concat_blocks(tap.msgs(TRUTH.name))
    assert servo.faults.counts["gyro_implausible"] >= 1
    assert np.abs(truth["mirror_x"]).max() < 0.01 and "limit_switch" not in codes(
        [Out(FAULTS.name, f) for f in tap.msgs(FAULTS.name)])


# ----------------------------------------------------------------------------- controller

def frame(seq, stamp_ns, ex=1e-4, ey=0.0, status=m.SpotStatus.OK):
    return m.BoresightError(header=m.header(stamp_ns, seq, "cam"), ex=ex, ey=ey, status=int(status), frame_seq=seq,
                            available_ns=stamp_ns + 20 * MS)


def run_controller(c, frames_at, t_end_ns, extra=None):
    """Step ``c`` every ms; ``frames_at(t)`` -> frames arriving then; ``extra(t)`` -> servo states."""
    outs, t = [], 0
    while t < t_end_ns:
        inbox = {BORESIGHT.name: frames_at(t), SERVO_STATE.name: extra(t) if extra else []}
        outs += [(t, o) for o in c.step(t, inbox)]
        t += c.period_ns
    return outs


def cmds_of(outs):
    return [(t, o.msg) for t, o in outs if o.topic == VELOCITY_CMD.name]


def every_frame(until_ns, delay_ns=20 * MS):
    def at(t):
        if t % (20 * MS) == 0 and 20 * MS <= t < until_ns:
            k = t // (20 * MS)
            return [frame(k, t - delay_ns, ex=1e-4 * math.sin(k / 5))]
        return []
    return at


def test_controller_rejects_frames_older_than_the_bound_and_never_acts_on_them():
    c = Controller(ControllerConfig(kind="dccc", max_frame_age_s=0.04), BenchConfig(), LogConfig())
    outs = run_controller(c, every_frame(400 * MS, delay_ns=60 * MS), 400 * MS)
    assert c.faults.counts["frame_too_old"] >= 15 and not c.have_frame
    assert all(cmd.frame_seq == 0 and cmd.vx == 0.0 for _, cmd in cmds_of(outs))


def test_a_frame_stamped_in_the_future_is_rejected_and_does_not_block_the_real_ones():
    """The issue's forged boresight stamped 5 s ahead made the controller drop every real frame."""
    c = Controller(ControllerConfig(kind="dccc"), BenchConfig(), LogConfig())
    real = every_frame(1000 * MS)

    def at(t):
        return ([frame(999, t + 5_000 * MS)] if t == 100 * MS else []) + real(t)
    run_controller(c, at, 1000 * MS)
    assert c.faults.counts["frame_from_future"] == 1
    assert "frame_out_of_order" not in c.faults.counts and c.frame_seq == 49


def test_when_frames_stop_the_command_ramps_to_zero_within_three_frames_and_says_lost():
    c = Controller(ControllerConfig(kind="dccc"), BenchConfig(), LogConfig())
    outs = run_controller(c, every_frame(500 * MS), 800 * MS)
    cmds = cmds_of(outs)
    last_frame = 480 * MS
    zero = [t for t, cmd in cmds if t > last_frame and cmd.vx == 0.0 and cmd.vy == 0.0][0]
    assert zero - last_frame <= 3 * 20 * MS
    assert all(cmd.state == m.CommandState.LOST for t, cmd in cmds if t >= zero)
    assert all(cmd.state == m.CommandState.TRACKING for t, cmd in cmds if t <= last_frame + 20 * MS)
    at_loss = [abs(cmd.vx) for t, cmd in cmds if t < zero and cmd.state == m.CommandState.LOST][0]
    assert all(abs(cmd.vx) <= at_loss for t, cmd in cmds if t >= zero - 20 * MS and cmd.state == m.CommandState.LOST)


def test_after_a_gap_the_controller_acts_on_the_new_frame_as_a_fresh_controller_would():
    cfg = ControllerConfig(kind="dccc")
    c = Controller(cfg, BenchConfig(), LogConfig())
    run_controller(c, every_frame(500 * MS), 1000 * MS)             # tracking, then 0.5 s without frames
    assert c.stale
    fresh = Controller(cfg, BenchConfig(), LogConfig())
    f = frame(60, 980 * MS, ex=2e-4, ey=-1e-4)
    got = [o.msg for o in c.step(1000 * MS, {BORESIGHT.name: [f], SERVO_STATE.name: []}) if o.topic == VELOCITY_CMD.name]
    ref = [o.msg for o in fresh.step(1000 * MS, {BORESIGHT.name: [f], SERVO_STATE.name: []})
           if o.topic == VELOCITY_CMD.name]
    assert c.faults.counts["frames_resumed"] == 1
    assert got[0].vx == pytest.approx(ref[0].vx, rel=1e-9, abs=1e-15)
    assert got[0].vy == pytest.approx(ref[0].vy, rel=1e-9, abs=1e-15)


def test_a_servo_cut_opens_the_controllers_loop_until_the_servo_drives_again():
    c = Controller(ControllerConfig(kind="dccc"), BenchConfig(), LogConfig())

    def servo(t):
        if t == 300 * MS:
            return [m.ServoState(header=m.header(t, 0, "servo"), state=int(m.DriveState.CUT), reason="gyro lost")]
        if t == 500 * MS:
            return [m.ServoState(header=m.header(t, 1, "servo"), state=int(m.DriveState.DRIVING))]
        return []
    outs = run_controller(c, every_frame(1000 * MS), 700 * MS, servo)
    cmds = cmds_of(outs)
    during = [cmd for t, cmd in cmds if 300 * MS <= t < 500 * MS]
    assert all(cmd.vx == 0.0 and cmd.state == m.CommandState.LOST for cmd in during)
    after = [cmd for t, cmd in cmds if t >= 520 * MS]
    assert all(cmd.state == m.CommandState.TRACKING for cmd in after) and after[0].frame_seq == 26
    assert c.faults.counts["servo_cut"] == 1 and c.faults.counts["frames_resumed"] == 1


def test_a_servo_on_standby_lets_the_controller_reacquire_so_its_tracking_command_can_rearm_it():
    """A long cut makes the servo's hold expire (STANDBY): only a tracking command re-arms it now,
    and only a controller that re-acquires sends one."""
    c = Controller(ControllerConfig(kind="dccc"), BenchConfig(), LogConfig())

    def servo(t):
        if t == 300 * MS:
            return [m.ServoState(header=m.header(t, 0, "servo"), state=int(m.DriveState.CUT), reason="gyro lost")]
        if t == 500 * MS:
            return [m.ServoState(header=m.header(t, 1, "servo"), state=int(m.DriveState.STANDBY),
                                 reason="no tracking command")]
        return []
    cmds = cmds_of(run_controller(c, every_frame(1000 * MS), 700 * MS, servo))
    assert all(cmd.state == m.CommandState.TRACKING for t, cmd in cmds if t >= 520 * MS)


def test_every_fatal_fault_is_published_not_only_the_first_of_its_code():
    """A stream of rejections is thinned (the first, then each power of ten); a FATAL fault ends a
    trial, so a rig's second e-stop is published as its first was."""
    from rig.core import messages as m

    fc = FaultCounter("servo")
    published = [fc.record(k, "estop", "latched", m.Severity.FATAL) is not None for k in range(3)]
    thinned = [fc.record(k, "velocity_cmd_not_finite", "rejected", m.Severity.ERROR) is not None for k in range(3)]
    assert published == [True, True, True] and thinned == [True, False, False]
