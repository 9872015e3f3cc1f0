"""The voice-coil motor driver of the virtual bench: its own safety, whatever the servo sends.

Modelled on a real drive behind a fieldbus (a CANopen drive's heartbeat consumer and fault state,
ros2_control's limits at the hardware edge), and what ``drivers/can/pts.dbc`` asks of a real one:

* **command watchdog**: monitoring starts with the first valid MotorCommand frame (as a CANopen
  heartbeat consumer does); no valid frame for ``bench.drive_timeout_s`` -> coils off (state
  WATCHDOG), latched until a frame commanding zero on both axes re-arms it (the master's fault
  reset: a servo that restarts, or that learns of the trip from the status frame, sends one first);
* **drive limit**: no sender gets more than ``bench.drive_limit`` to the coils;
* **limit switch**: the mirror past ``bench.safe_angle`` -> coils off, latched for the trial
  (state LIMIT_SWITCH, a FATAL fault: the trial aborts), well inside the mechanical stops;
* **status**: its state on ``link/motor_status`` (Status_MotorDriver 0x702), on change and at
  10 Hz (a servo that missed the change, e.g. while the bus was down, learns it within 0.1 s).

A frame is valid when it is two finite numbers; anything else is rejected and counted.
"""

from __future__ import annotations

import enum
import math

from rig.core import messages as m
from rig.core.config import BenchConfig
from rig.core.faults import FaultCounter
from rig.core.node import Out
from rig.core.topics import LINK_MOTOR


class MotorState(enum.IntEnum):
    FOLLOWING = 0      # the coils get the commanded drive (clamped)
    WATCHDOG = 1       # no valid command in time: coils off until a zero-drive frame re-arms
    LIMIT_SWITCH = 2   # the mirror passed the safe angle: coils off for the rest of the trial


STATUS_PERIOD_NS = 100_000_000


class MotorDriver:
    def __init__(self, cfg: BenchConfig, faults: FaultCounter) -> None:
        self.limit = cfg.drive_limit
        self.timeout_ns = round(cfg.drive_timeout_s * 1e9)
        self.safe_angle = cfg.safe_angle
        self.faults = faults
        self.state = MotorState.FOLLOWING
        self.command = (0.0, 0.0)
        self.last_valid_ns: int | None = None    # None: not armed yet (no frame ever)
        self.limited = False
        self._status_ns: int | None = None     # when the state was last sent

    def _set(self, state: MotorState, outs: list[Out], t_ns: int) -> None:
        self.state = state
        self._status_ns = t_ns
        outs.append(Out(LINK_MOTOR.name, int(state)))

    def status_due_ns(self) -> int:
        """When the next status frame is due (now, before the first)."""
        return -1 if self._status_ns is None else self._status_ns + STATUS_PERIOD_NS

    def usual(self, t_ns: int, frame) -> bool:
        """The usual case, every tick: following, no state to send, ``frame`` the one drive frame
        and within the limit (nothing to report: :meth:`follow` is all :meth:`applied` does)."""
        if self.state is not MotorState.FOLLOWING or t_ns >= self.status_due_ns():
            return False
        if type(frame) is not tuple or len(frame) != 2:
            return False
        lim = self.limit
        dx, dy = frame
        return -lim <= dx <= lim and -lim <= dy <= lim     # (False for NaN)

    def follow(self, t_ns: int, frame: tuple[float, float]) -> tuple[float, float]:
        """The drive on the coils for the usual frame (:meth:`usual`)."""
        self.last_valid_ns = t_ns
        self.command = frame
        self.limited = False
        return frame

    def applied(self, t_ns: int, frames: list, outs: list[Out]) -> tuple[float, float]:
        """The drive on the coils over the tick that starts now, given the frames received."""
        if len(frames) == 1 and self.usual(t_ns, frames[0]):
            return self.follow(t_ns, frames[0])
        lim = self.limit
        for fr in frames:
            try:
                dx, dy = fr
                ok = math.isfinite(dx) and math.isfinite(dy)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                self.faults.report(outs, t_ns, "drive_frame_invalid", f"rejected drive frame {fr!r}", m.Severity.ERROR)
                continue
            self.last_valid_ns = t_ns
            self.command = (dx, dy)
            if self.state is MotorState.WATCHDOG and dx == 0.0 and dy == 0.0:
                self._set(MotorState.FOLLOWING, outs, t_ns)
                self.faults.report(outs, t_ns, "drive_rearmed", "zero-drive frame after a watchdog trip: "
                                   "following again", m.Severity.INFO)
        if (self.state is MotorState.FOLLOWING and self.last_valid_ns is not None
                and t_ns - self.last_valid_ns > self.timeout_ns):
            self._set(MotorState.WATCHDOG, outs, t_ns)
            self.faults.report(outs, t_ns, "drive_watchdog", f"no valid drive frame for {self.timeout_ns / 1e6:g} ms: "
                               "coils off until a zero-drive frame", m.Severity.ERROR)
        if t_ns >= self.status_due_ns():
            self._set(self.state, outs, t_ns)
        if self.state is not MotorState.FOLLOWING:
            return 0.0, 0.0
        dx, dy = self.command
        if dx > lim or dx < -lim or dy > lim or dy < -lim:
            if not self.limited:
                self.faults.report(outs, t_ns, "drive_limited", f"drive ({dx:g}, {dy:g}) clamped to +-{lim:g} "
                                   "at the motor", m.Severity.WARNING)
            self.limited = True
            return max(-lim, min(lim, dx)), max(-lim, min(lim, dy))
        self.limited = False
        return dx, dy

    def check_angle(self, t_ns: int, angle_x: float, angle_y: float, outs: list[Out]) -> None:
        """The limit switch: past the safe angle, the coils go off for good."""
        if self.state is MotorState.LIMIT_SWITCH:
            return
        s = self.safe_angle
        if angle_x >= s or angle_x <= -s or angle_y >= s or angle_y <= -s:
            self._set(MotorState.LIMIT_SWITCH, outs, t_ns)
            self.faults.report(outs, t_ns, "limit_switch", f"mirror at ({angle_x * 1e3:.2f}, {angle_y * 1e3:.2f}) mrad, "
                               f"past the safe angle {s * 1e3:g} mrad: coils off", m.Severity.FATAL)
