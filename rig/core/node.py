"""The node protocol: pure, clock-injected steps (the ground floor every runner and host builds on).

A node is like a copper-rs task or a ros2_control controller: ``step(t_ns, inbox)`` gets the
time and the messages that arrived since its last step, and returns what it publishes. It never
reads a clock and never touches Zenoh, CAN or a camera, so the same node runs on simulated time
under the deterministic scheduler (:mod:`rig.runners.scheduler`) and, in a service host
(:mod:`rig.hosts.host`), on the rig's clock. A :class:`Link` is the driver side of a link topic
(CAN bus, camera) in a service host.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol


@dataclass(frozen=True, slots=True)
class Out:
    """A message a node publishes on ``topic``; ``deliver_ns`` delays its delivery."""

    topic: str
    msg: Any
    deliver_ns: int | None = None


class Node(Protocol):
    name: str
    period_ns: int
    subscriptions: tuple[str, ...]

    def step(self, t_ns: int, inbox: dict[str, list[Any]]) -> list[Out]: ...

    def finish(self, t_ns: int) -> list[Out]:
        """Flush partial blocks and command a safe state at the end of a run."""
        ...


class Link(Protocol):
    """A driver-side connection for one link topic (CAN bus, camera, ...) in a service host."""

    def poll(self, now_ns: int) -> list[Any]: ...
    def send(self, now_ns: int, msg: Any) -> None: ...
    def close(self) -> None: ...
