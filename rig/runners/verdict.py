"""Every trial ends with a verdict: completed, or aborted with the reason.

:class:`TrialJudge` watches a trial's messages as they are delivered (the same stream the log
gets, so it decides the same way on a live rig or over a log) and decides when it must abort:

* a node reported a FATAL fault: the bench's limit switch (the mirror reached the bench's safe
  angle, ``bench.safe_angle``), an e-stop;
* the drive at the motor (the bench's truth) has been cut, zero on both axes, for
  :data:`CUT_ABORT_S` without a break: the drive was cut and did not come back;
* a node raised an exception (the runner reports it: :meth:`TrialJudge.node_failed`).

A fault the rig rode through is not an abort; its effect (rig.analysis.effects) goes with the
verdict. The verdict is the TRIAL_STOP event's JSON (``verdict``, ``reason``, ``faults``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rig.analysis.effects import FaultEffect, faults_of_events
from rig.core import messages as m
from rig.core.topics import EVENTS, FAULTS, TRUTH

CUT_ABORT_S = 2.0        # the drive cut this long without a break: the trial aborts
COMPLETED, ABORTED = "completed", "aborted"
EXIT_ABORTED = 3         # `rig trial` exit status of an aborted trial
EXIT_DATA_LOST = 4       # a distributed trial that completed but whose log is not whole (the recorder restarted)
EXIT_DEVIATED = 5        # a distributed trial that completed, but not quite as asked (a late start: the verdict says)


@dataclass
class Abort:
    t_ns: int
    source: str                          # the node (service) that failed or reported
    code: str
    text: str
    during: tuple[str, ...] = ()         # the injected faults active then (labels)

    def reason(self) -> str:
        during = f" during {', '.join(self.during)}" if self.during else ""
        return f"{self.source}.{self.code} at {self.t_ns / 1e9:.3f} s: {self.text}{during}"


@dataclass
class Verdict:
    verdict: str
    reason: str
    abort: Abort | None = None
    effects: list[FaultEffect] = field(default_factory=list)

    @property
    def aborted(self) -> bool:
        return self.verdict == ABORTED

    def to_dict(self) -> dict:
        d = {"verdict": self.verdict, "reason": self.reason, "faults": [e.to_dict() for e in self.effects]}
        if self.abort is not None:
            d.update(at_s=self.abort.t_ns / 1e9, source=self.abort.source, code=self.abort.code,
                     during=list(self.abort.during))
        return d

    def line(self) -> str:
        """The one line a trial ends with."""
        if self.aborted:
            return f"verdict: aborted: {self.reason}"
        if self.effects:
            return (f"verdict: completed, rode through {len(self.effects)} fault(s): "
                    + "; ".join(e.summary() for e in self.effects))
        return "verdict: completed"


class TrialJudge:
    def __init__(self, cut_abort_s: float = CUT_ABORT_S) -> None:
        self.cut_abort_ns = round(cut_abort_s * 1e9)
        self.abort: Abort | None = None
        self.events: list = []                       # FAULT_START / FAULT_END seen so far
        self._active: dict[int, str] = {}            # index -> label of the faults active now
        self._cut_since: int | None = None

    def see(self, t_ns: int, topic: str, msg) -> None:
        if self.abort is not None:
            return
        if topic == FAULTS.name:
            if msg.severity == m.Severity.FATAL:
                self._abort(msg.header.stamp_ns, msg.header.source, msg.code, msg.text)
        elif topic == EVENTS.name:
            if msg.kind in (m.EventKind.FAULT_START, m.EventKind.FAULT_END):
                self.events.append(msg)
                self._active = {i: d.get("label", d.get("kind")) for i, d, _, end in faults_of_events(self.events)
                                if end is None}
        elif topic == TRUTH.name and len(msg.drive_x):
            self._drive(msg)

    def _drive(self, block) -> None:
        t0, dt = block.t0_ns, block.dt_ns
        since = self._cut_since
        for i, (dx, dy) in enumerate(zip(block.drive_x, block.drive_y)):
            if dx == 0.0 and dy == 0.0:
                if since is None:
                    since = t0 + i * dt
            else:
                since = None
        self._cut_since = since
        last = t0 + (len(block.drive_x) - 1) * dt
        if since is not None and last - since >= self.cut_abort_ns:
            self._abort(since + self.cut_abort_ns, "bench", "drive_cut",
                        f"no drive at the motor for {self.cut_abort_ns / 1e9:g} s (since {since / 1e9:.3f} s)")

    def node_failed(self, t_ns: int, node: str, exc: BaseException) -> None:
        if self.abort is None:
            self._abort(t_ns, node, "raised", f"{type(exc).__name__}: {exc}")

    def _abort(self, t_ns: int, source: str, code: str, text: str) -> None:
        self.abort = Abort(t_ns, source, code, text, tuple(self._active.values()))

    def verdict(self, effects: list[FaultEffect]) -> Verdict:
        if self.abort is not None:
            return Verdict(ABORTED, self.abort.reason(), self.abort, effects)
        return Verdict(COMPLETED, "the trial ran to its end", None, effects)
