"""The node protocol: pure, clock-injected steps (the ground floor every runner and host builds on).

A node is like a copper-rs task or a ros2_control controller: ``step(t_ns, inbox)`` gets the
time and the messages that arrived since its last step, and returns what it publishes. It never
reads a clock and never touches Zenoh, CAN or a camera, so the same node runs on simulated time
under the deterministic scheduler (:mod:`rig.runners.scheduler`) and, in a service host
(:mod:`rig.hosts.host`), on the rig's clock. A :class:`Link` is the driver side of a link topic
(CAN bus, camera) in a service host.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol


class Out(NamedTuple):
    """A message a node publishes on ``topic``; ``deliver_ns`` delays its delivery.

    A named tuple, not a dataclass: nodes make one per message, 10^5 a simulated second in a
    trial, and a tuple is made several times faster than a frozen dataclass."""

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


class Link:
    """A driver-side connection for one link topic (CAN bus, camera, ...) in a service host.

    The host polls every link at each wake-up (``poll``: what arrived; output links are polled too,
    they pace what they send), hands it the node's outputs on its topic (``send``), lets it wake
    the host when input arrives (``wake_on``, for a sensor-triggered service) and tells it when the
    wake-up's steps are done (``after_steps``: a link that sends only the newest sample of a
    wake-up sends it then). A backend overrides what it does; the rest are no-ops."""

    def poll(self, now_ns: int) -> list[Any]:
        return []

    def send(self, now_ns: int, msg: Any) -> None:
        raise TypeError(f"{type(self).__name__} is an input link")

    def wake_on(self, event: Any) -> None:
        """``event.set()`` when input arrives (a threading.Event of the host)."""

    def waker(self) -> Any | None:
        """What the host's loop should wait on instead of its own ``threading.Event``, if this
        link's input paces it and its backend can hand that input to the waiting thread directly
        (an object with Event's ``set``/``is_set``/``clear``/``wait``); None: the Event."""
        return None

    def after_steps(self, now_ns: int) -> None:
        """The node's steps of this wake-up are done."""

    def latencies(self) -> Any:
        """Recent transport latencies of what this link received (us), if it measures them."""
        return None

    def close(self) -> None:
        """Release the device (the host calls it once, at shutdown)."""
