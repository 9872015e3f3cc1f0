"""Fault injection at the nodes' edges, on the time the nodes are given (rig.core.faultplan).

:class:`FaultInjector` wraps any node and applies the faults of a :class:`FaultSchedule` to what
crosses its edges, leaving the node itself untouched:

* its outputs: camera frames of the bench (drop, delay step, jitter), the gyro samples of the
  bench (stuck, bias step, noise burst), the CAN-level link frames (``link/drive``,
  ``link/gyro``, ``link/target``, ``link/motor_status``: loss, and bus-off of their sender or
  receiver);
* its steps: a stalled node takes none (what arrives meanwhile is lost), then carries on;
* the bench's ``occluded`` input (spot loss).

Every node is wrapped the same way, so a service host can wrap the node it runs exactly as the
in-process trial does. :class:`FaultAnnouncer` publishes each fault's start and end as a
FAULT_START / FAULT_END event at its scheduled time, so the log holds the faults.
"""

from __future__ import annotations

from typing import Any

from rig.core import messages as m
from rig.core.faultplan import CAN_LINKS, FaultSchedule, FaultSpec, event_json
from rig.core.node import Node, Out
from rig.core.topics import BORESIGHT, EVENTS, LINK_FRAME, LINK_GYRO

_CAN_BY_TOPIC = {topic: (link, sender, receiver) for link, (topic, sender, receiver) in CAN_LINKS.items()}
_FRAMES = (LINK_FRAME.name, BORESIGHT.name)
_STALL_OF = {"target_stall": "target"}


class FaultInjector:
    """``node`` with the faults of ``schedule`` applied at its edges (attributes pass through)."""

    def __init__(self, node: Node, schedule: FaultSchedule) -> None:
        self.node = node
        self.schedule = schedule
        self.name = node.name
        self.period_ns = node.period_ns
        self.subscriptions = node.subscriptions
        self._is_bench = node.name == "bench"
        self._stuck: dict[int, tuple[float, float]] = {}   # gyro_stuck: the rate held, per fault

    def __getattr__(self, name: str) -> Any:
        return getattr(self.node, name)

    # -- steps ------------------------------------------------------------------------
    def _stalled(self, t_ns: int) -> bool:
        s = self.schedule
        if self.name == "target" and s.active("target_stall", t_ns):
            return True
        return s.active("stall", t_ns, lambda f: f["node"] == self.name) is not None

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        if self._stalled(t_ns):
            return []                       # frozen: the inbox is dropped by the host after the step
        if self._is_bench:
            self.node.occluded = self.schedule.active("spot_loss", t_ns) is not None
        return self._outputs(t_ns, self.node.step(t_ns, inbox))

    def finish(self, t_ns: int) -> list[Out]:
        return self.node.finish(t_ns)       # the final, safe commands always go out

    # -- outputs ----------------------------------------------------------------------
    def _outputs(self, t_ns: int, outs: list[Out]) -> list[Out]:
        kept = []
        for out in outs:
            topic = out.topic
            if topic in _CAN_BY_TOPIC:
                if self._can_lost(topic, t_ns):
                    continue
                if topic == LINK_GYRO.name and self._is_bench:
                    out = Out(topic, self._gyro(t_ns, out.msg), out.deliver_ns)
            elif topic in _FRAMES and self._is_bench:
                out = self._frame(t_ns, out)
                if out is None:
                    continue
            kept.append(out)
        return kept

    def _can_lost(self, topic: str, t_ns: int) -> bool:
        link, sender, receiver = _CAN_BY_TOPIC[topic]
        s = self.schedule
        if s.active("can_busoff", t_ns, lambda f: f["node"] in (sender, receiver)):
            return True
        for i, f in s.of("can_loss"):
            if f.active(t_ns) and f["link"] in (link, "all") and self._draw(i, f["p"]):
                return True
        return False

    def _draw(self, index: int, p: float) -> bool:
        return p >= 1.0 or float(self.schedule.rng(index).random()) < p

    def _gyro(self, t_ns: int, rate: tuple[float, float]) -> tuple[float, float]:
        s = self.schedule
        stuck = s.active("gyro_stuck", t_ns)
        if stuck is not None:
            return self._stuck.setdefault(stuck[0], rate)
        rx, ry = rate
        for i, f in s.of("gyro_bias", "gyro_noise"):
            if not f.active(t_ns):
                continue
            if f.kind == "gyro_bias":
                rx += f["by"]
                ry += f["by"]
            else:
                g = s.rng(i)
                rx += f["std"] * float(g.standard_normal())
                ry += f["std"] * float(g.standard_normal())
        return rx, ry

    def _frame(self, t_ns: int, out: Out) -> Out | None:
        """A camera frame published now (its exposure ends now), with the active frame faults."""
        s = self.schedule
        deliver = out.deliver_ns if out.deliver_ns is not None else t_ns
        changed = False
        for i, f in s.of("frame_drop", "frame_delay", "frame_jitter"):
            if not f.active(t_ns):
                continue
            if f.kind == "frame_drop":
                if self._draw(i, f["p"]):
                    return None
            elif f.kind == "frame_delay":
                deliver += round(f["by"] * 1e9)
                changed = True
            else:
                deliver = max(t_ns, deliver + round(f["std"] * 1e9 * float(s.rng(i).standard_normal())))
                changed = True
        if not changed:
            return out
        msg = out.msg
        if out.topic == BORESIGHT.name:     # the ideal camera's message says when it arrives
            msg = m.BoresightError()
            msg.CopyFrom(out.msg)
            msg.available_ns = deliver
        return Out(out.topic, msg, deliver)


class FaultAnnouncer:
    """Publishes FAULT_START / FAULT_END events at the faults' scheduled times (stamped then)."""

    name = "faults"
    subscriptions: tuple[str, ...] = ()

    def __init__(self, schedule: FaultSchedule, period_ns: int, source: str = "faults") -> None:
        self.period_ns = period_ns
        self.source = source
        self._due = schedule.boundaries()
        self._next = 0
        self._seq = 0

    def _event(self, t_ns: int, start: bool, index: int, fault: FaultSpec) -> Out:
        kind = m.EventKind.FAULT_START if start else m.EventKind.FAULT_END
        msg = m.TrialEvent(header=m.header(t_ns, self._seq, self.source), kind=int(kind),
                           text=f"fault {fault.label} {'starts' if start else 'ends'}", json=event_json(index, fault))
        self._seq += 1
        return Out(EVENTS.name, msg)

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs = []
        due = self._due
        while self._next < len(due) and due[self._next][0] <= t_ns:
            at, start, index, fault = due[self._next]
            outs.append(self._event(at, start, index, fault))
            self._next += 1
        return outs

    def finish(self, t_ns: int) -> list[Out]:
        return []


def inject(nodes: list[Node], schedule: FaultSchedule) -> list[Node]:
    """The nodes of a trial with ``schedule`` applied (unchanged when it has no faults)."""
    return [FaultInjector(n, schedule) for n in nodes] if schedule else list(nodes)
