"""The bench service: the virtual hardware (bench physics) behind the rig's CAN bus, and the
synthetic camera's frame stream; it makes the rig's clock (``services.clock = "bench"``)."""

from __future__ import annotations

from drivers.camera.virtual import FramePublisher
from drivers.can.links import CanInput, LatestCanOutput, TimedSetpoints
from rig.core import messages as m
from rig.core.config import ConfigError
from rig.core.topics import (
    BORESIGHT,
    EVENTS,
    LINK_DRIVE,
    LINK_FRAME,
    LINK_GYRO,
    LINK_TARGET,
    RAW_FRAMES,
)
from rig.hosts.clock import (
    AnswerGate,
    BenchClock,
    CoverageGate,
    RunGate,
    WallClock,
)
from rig.hosts.host import Probes, ServiceHost
from rig.nodes.graph import service_node
from services.common import (
    ServiceContext,
    attachable,
    can_port,
    core,
    host,
    trial_world,
)
from services.common import peers as service_peers

MAX_GAP_NS = 5_000_000     # away longer than this (descheduled): the plant pauses with the process
TICK_EVERY_NS = 10_000_000  # exact lockstep: a clock tick every 10 ms of virtual time (and at each frame)


def build(ctx: ServiceContext) -> ServiceHost:
    cfg = ctx.cfg
    s = cfg.services
    if cfg.servo.rate_hz != s.host_tick_hz:
        raise ConfigError(f"bench: the virtual bench sends one gyro frame per wake-up (services.host_tick_hz = "
                          f"{s.host_tick_hz:g} Hz) but the servo's velocity loop is designed for "
                          f"servo.rate_hz = {cfg.servo.rate_hz:g} Hz: set them equal")
    node = service_node(ctx.design, "bench")
    port = can_port(ctx)
    lockstep = s.lockstep if s.clock == "bench" else "off"
    exact = s.exact
    period_ns = round(1e9 / s.host_tick_hz)
    peers = service_peers(ctx)
    # The plant takes no step while the last gyro sample is unanswered by a motor command (no
    # grace: one step per answer): in-process, the drive computed from gyro(t) acts over [t, t + T].
    servo_gate = AnswerGate("servo", grace_ns=0, peers=peers) if lockstep in ("servo", "loop") else None
    target = TimedSetpoints(port, s.target_can_rate_hz, node.period_ns, horizon_ns=2 * period_ns,
                            max_lead_ns=s.target_lead_ns)
    gates: list = [servo_gate] if servo_gate else []
    run = None
    if exact:
        # Exact lockstep: the target's setpoints must cover the period the plant steps over, and
        # a trial's services hold at t = 0 until TRIAL_START and stop at its end.
        coverage = CoverageGate("target", target.covered_until, peers)
        gates.append(coverage)
        if s.mode == "trial":
            run = RunGate(round(cfg.duration_s * 1e9))
            gates.insert(0, run)
    # Frames (and the ideal camera's boresight errors) travel at once in exact lockstep, carrying
    # the instant they become available; the receivers release them then.
    early = frozenset({LINK_FRAME.name, BORESIGHT.name}) if exact else frozenset()
    c = core(node, max_catchup_s=MAX_GAP_NS / 1e9, early=early, from_zero=trial_world(ctx))
    if s.clock == "bench":
        # In lockstep, one wake-up period of virtual time per wake-up (= the servo's period: one
        # gyro sample each); with "loop", ticks announce each frame and the horizon before which
        # no other can come (the controller's barrier).
        # Exact lockstep: time moves by the gates alone, a wake-up late by any amount is no stall.
        clock = BenchClock(max_gap_ns=None if exact else MAX_GAP_NS, gates=gates,
                           step_ns=period_ns if lockstep != "off" else None,
                           announce=(lambda: node.last_frame) if exact else None,
                           horizon=node.delivery_horizon if exact else None,
                           tick_every_ns=TICK_EVERY_NS if exact else None,
                           start=run.started.is_set if run is not None else None,
                           covered=target.covered_until if exact else None)
    else:
        clock = WallClock()
    drive = CanInput(port, "MotorCommand", ("drive_x", "drive_y"), wake=servo_gate is not None,
                     on_receive=servo_gate.answered if servo_gate else None,
                     accept=servo_gate.expects if exact else None, repeats=exact,
                     paces=exact)   # exact lockstep: the loop waits on the bus for the servo's answer
    # In exact lockstep a gyro frame unanswered for a while is sent again (AnswerGate.resend_due).
    gyro = LatestCanOutput(port, "GyroRate", ("rate_x", "rate_y"), limit=8.0, extra={"status": 0},
                           on_sent=servo_gate.sent if servo_gate else None,
                           period_ns=period_ns if exact else None,
                           resend_due=servo_gate.resend_due if exact and servo_gate else None)
    links = {
        # In lockstep the servo's answer wakes the bench at once: it advances as fast as the round trip.
        # In exact lockstep only the answer to the awaited sample is applied: a motor frame with
        # another counter (a duplicate, a forged frame) is refused and counted.
        LINK_DRIVE.name: drive,
        # Timed setpoints, interpolated to the physics rate: the in-process trial's sample-by-sample play.
        LINK_TARGET.name: target,
        # The newest gyro sample once per bench wake-up (servo.rate_hz = services.host_tick_hz = 1 kHz).
        LINK_GYRO.name: gyro,
        LINK_FRAME.name: FramePublisher(lambda data: h.bulk(RAW_FRAMES.name, data), timed=exact),
    }
    def refused() -> int:      # answers neither awaited nor a duplicate of the last one (forged, stale)
        return drive.refused - (servo_gate.duplicates if servo_gate else 0)

    probes = Probes(status=lambda: {"rejected": port.rejected + refused(), "drive_frames_refused": refused(),
                                    "drive_frames_repeated": drive.repeated,
                                    "can_sent": port.sent,
                                    "can_rejected": dict(port.codec.rejected), "lockstep": lockstep,
                                    "target_setpoints": target.received, "target_setpoints_late": target.late})
    h = attachable(ctx, host(ctx, c, links, clock=clock, probes=probes, peers=peers), rebuild=False)
    if run is not None:
        h.transport.subscribe(EVENTS.name, _on_start(run))
    return h


def _on_start(run: RunGate):
    """TRIAL_START on trial/events opens the trial's window of virtual time."""
    def on_event(key: str, payload: bytes) -> None:
        try:
            ev = m.decode(m.TrialEvent, payload)
        except m.DecodeError:
            return
        if ev.kind == m.EventKind.TRIAL_START:
            run.start()
    return on_event
