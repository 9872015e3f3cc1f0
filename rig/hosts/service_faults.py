"""Faults of the services' processes in a distributed trial, as a pure plan.

``rig trial --distributed --fault restart@2s,service=recorder``: the kinds of
:data:`rig.core.faultplan.DISTRIBUTED_KINDS` happen to processes, so the trial runner's
supervisor does them (SIGKILL, SIGSTOP / SIGCONT), and a partition cuts the link between the
rig's two hosts (:mod:`rig.hosts.netns`). :class:`ServiceFaultPlan` decides what is due,
from the rig's time (when a fault starts) and the wall clock (when a stopped process is continued:
while it is stopped its lockstep peers wait, so the rig's time would never get there); the runner
does it and announces each fault as a FAULT_START / FAULT_END event in the log.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from rig.core.config import ConfigError
from rig.core.faultplan import DISTRIBUTED_KINDS, FaultSpec


@dataclass(frozen=True)
class Action:
    """Do ``what`` ("kill", "restart", "stop", "cont"; "cut", "mend" the link between the hosts) to
    ``service`` ("" for a partition); ``start``: the fault begins (else it ends); ``index``: the
    fault's place in the trial's list."""

    what: str
    service: str
    index: int
    fault: FaultSpec
    start: bool


class ServiceFaultPlan:
    def __init__(self, faults: Sequence[FaultSpec], services: Sequence[str]) -> None:
        self.faults = [(i, f) for i, f in enumerate(faults) if f.kind in DISTRIBUTED_KINDS]
        for _, f in self.faults:
            if "service" in f.params and f["service"] not in services:
                raise ConfigError(f"--fault {f.label}: no service {f['service']!r} in this rig "
                                  f"(services: {', '.join(services)})")
        self._started: set[int] = set()
        self._cont_at: dict[int, float] = {}      # index -> wall time to continue a stopped process
        # index -> label of the faults in effect now: a stopped process until it is continued, a
        # killed or restarted one from then on (what follows is its effect: a verdict names it)
        self.active: dict[int, str] = {}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def due(self, t_s: float, wall_s: float) -> list[Action]:
        """What to do now: trial time ``t_s`` (from TRIAL_START), wall time ``wall_s`` (monotonic)."""
        out = []
        for i, f in self.faults:
            if i not in self._started and t_s >= f.at:
                self._started.add(i)
                svc = f.params.get("service", "")
                out.append(Action("cut" if f.kind == "partition" else f.kind, svc, i, f, True))
                self.active[i] = f.label
                if f.duration is not None:
                    self._cont_at[i] = wall_s + f.duration
                # a kill or a restart has no end: what follows it is its effect (to the trial's end)
            elif i in self._cont_at and wall_s >= self._cont_at[i]:
                del self._cont_at[i]
                self.active.pop(i, None)
                out.append(self._end(i, f))
        return out

    @property
    def partitions(self) -> bool:
        """Whether the trial needs two hosts (a partition fault)."""
        return any(f.kind == "partition" for _, f in self.faults)

    @staticmethod
    def _end(i: int, f: FaultSpec) -> Action:
        return Action("mend", "", i, f, False) if f.kind == "partition" else Action("cont", f["service"], i, f, False)

    def finish(self) -> list[Action]:
        """At the trial's end: continue every process still stopped (never leave one frozen)."""
        out = [self._end(i, f) for i, f in self.faults if i in self._cont_at]
        self._cont_at.clear()
        self.active.clear()
        return out
