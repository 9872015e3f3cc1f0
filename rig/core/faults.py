"""Counted, logged rejections: every node counts what it refuses and reports it as a Fault.

A fault is published the first time a code fires and then at each power of ten, so a stream of
bad input is visible in the log without flooding it; a FATAL one (an e-stop, the limit switch)
every time: each ends a trial, a rig's second e-stop as much as its first.
:meth:`FaultCounter.summary` publishes the final count of every code when the node finishes.
"""

from __future__ import annotations

from collections import Counter

from rig.core import messages as m
from rig.core.node import Out
from rig.core.topics import FAULTS


# Faults that say a trial did not run quite as it was asked, though it went on: a distributed
# trial's verdict names them ("completed, not as asked", exit 5); the others are in the log and
# its fault table.
TRIAL_START_LATE = "trial_start_late"     # the target got the start after its stamp
LISTED_IN_VERDICT = frozenset({TRIAL_START_LATE})


class FaultCounter:
    def __init__(self, source: str) -> None:
        self.source = source
        self.counts: Counter[str] = Counter()
        self._seq = 0

    def _msg(self, t_ns: int, code: str, text: str, severity: m.Severity) -> Out:
        msg = m.Fault(header=m.header(t_ns, self._seq, self.source), code=code, severity=int(severity),
                      text=text, count=self.counts[code])
        self._seq += 1
        return Out(FAULTS.name, msg)

    def record(self, t_ns: int, code: str, text: str, severity: m.Severity = m.Severity.WARNING) -> Out | None:
        self.counts[code] += 1
        n = self.counts[code]
        if n == 1 or severity >= m.Severity.FATAL or _is_power_of_ten(n):
            return self._msg(t_ns, code, text, severity)
        return None

    def report(self, outs: list[Out], t_ns: int, code: str, text: str,
               severity: m.Severity = m.Severity.WARNING) -> None:
        """Count ``code`` and append its Fault message to ``outs`` when one is due."""
        f = self.record(t_ns, code, text, severity)
        if f is not None:
            outs.append(f)

    def summary(self, t_ns: int) -> list[Out]:
        return [self._msg(t_ns, code, f"{n}{_SUMMARY}", m.Severity.INFO) for code, n in sorted(self.counts.items())]


_SUMMARY = " in total"


def is_summary(fault) -> bool:
    """A node's final count of a code (:meth:`FaultCounter.summary`), not the code firing."""
    return fault.severity == m.Severity.INFO and fault.text.endswith(_SUMMARY)


def _is_power_of_ten(n: int) -> bool:
    while n % 10 == 0 and n > 1:
        n //= 10
    return n == 1
