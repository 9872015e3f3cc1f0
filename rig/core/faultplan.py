"""Faults injected on purpose: what they are, when they happen, on the simulated clock.

A :class:`FaultSpec` is one fault: a kind from :data:`KINDS`, a start time, an optional duration
(none: to the end of the trial) and the kind's parameters. A trial's faults are part of its
config (``faults``; ``rig trial --fault``, ``[[faults]]`` in a config or campaign file) and a
:class:`FaultSchedule` answers, for any instant, which of them are active. Everything keys on the
time a node is given, never on a clock, so an in-process trial with faults is as deterministic as
one without: random draws (drop probability, jitter, noise) come from a generator of their own per
fault, seeded from the trial's seed, and never from a node's stream.

The schedule is applied at the nodes' edges by :mod:`rig.nodes.inject` (a wrapper around any
node: the in-process trial uses it, and so can a service host) and announced as FAULT_START /
FAULT_END events by :class:`rig.nodes.inject.FaultAnnouncer`.

Command-line syntax, one fault per ``--fault``::

    KIND@T[:DURATION][,KEY=VALUE...]      e.g.  frame_drop@3s:0.5s,p=0.3   can_busoff@2:100ms,node=servo

Times are seconds, or a number with ``s``, ``ms`` or ``us``.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np


class FaultPlanError(ValueError):
    """A user mistake in a fault specification (one line)."""


# ----------------------------------------------------------------------------- parameters

_TIME_RE = re.compile(r"^\s*([+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)\s*(s|ms|us|µs)?\s*$")
_TIME_UNITS = {None: 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}


def parse_seconds(value: Any, what: str) -> float:
    """A time in seconds from a number or a string like ``"250ms"``."""
    if isinstance(value, bool):
        raise FaultPlanError(f"{what} must be a time, got {value!r}")
    if isinstance(value, (int, float)):
        x = float(value)
    else:
        match = _TIME_RE.match(str(value))
        if not match:
            raise FaultPlanError(f"{what} must be a time in s (or with ms, us), got {value!r}")
        x = float(match.group(1)) * _TIME_UNITS[match.group(2)]
    if not math.isfinite(x):
        raise FaultPlanError(f"{what} must be finite, got {value!r}")
    return x


def _number(value: Any, what: str) -> float:
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise FaultPlanError(f"{what} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise FaultPlanError(f"{what} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Param:
    default: Any
    parse: Callable[[Any, str], Any]
    doc: str


def _probability(v: Any, what: str) -> float:
    p = _number(v, what)
    if not 0.0 < p <= 1.0:
        raise FaultPlanError(f"{what} must be a probability in (0, 1], got {v!r}")
    return p


def _within(lo: float, hi: float, parse=_number) -> Callable[[Any, str], float]:
    def check(v: Any, what: str) -> float:
        x = parse(v, what)
        if not lo <= x <= hi:
            raise FaultPlanError(f"{what} must be in [{lo:g}, {hi:g}], got {v!r}")
        return x
    return check


def _one_of(*choices: str) -> Callable[[Any, str], str]:
    def check(v: Any, what: str) -> str:
        if v not in choices:
            raise FaultPlanError(f"{what} must be one of {', '.join(choices)}, got {v!r}")
        return v
    return check


# The in-process CAN links (the link/* topics stand for these frames) and who sends and receives them.
CAN_LINKS = {"drive": ("link/drive", "servo", "motor_driver"),          # MotorCommand 0x100
             "gyro": ("link/gyro", "gyro", "servo"),                      # GyroRate 0x110
             "target": ("link/target", "target", "target_mirror"),        # TargetSetpoint 0x120
             "motor_status": ("link/motor_status", "motor_driver", "servo")}  # Status_MotorDriver 0x702
CAN_NODES = ("servo", "motor_driver", "gyro", "target", "target_mirror")
STALLABLE = ("camera", "controller", "servo", "target")


@dataclass(frozen=True)
class Kind:
    name: str
    doc: str
    params: Mapping[str, Param] = field(default_factory=dict)
    distributed: bool = False      # a fault of a service's process (rig trial --distributed only)
    needs_duration: bool = False


def _service_name(v: Any, what: str) -> str:
    # The rig's services are known above this layer (rig.nodes.graph); the runner checks the name.
    if not isinstance(v, str) or not re.fullmatch(r"[a-z][a-z0-9_]*", v):
        raise FaultPlanError(f"{what} must be a service name (bench, servo, target, camera, controller, recorder), "
                             f"got {v!r}")
    return v


KINDS: dict[str, Kind] = {k.name: k for k in (
    Kind("frame_drop", "camera frames are lost before the camera node (p < 1: random drops, p = 1: a burst)",
         {"p": Param(1.0, _probability, "probability that each frame is lost")}),
    Kind("frame_delay", "a step in the frame delay: every frame arrives later by `by`",
         {"by": Param(0.03, _within(0.0, 1.0, parse_seconds), "extra delay (s)")}),
    Kind("frame_jitter", "extra Gaussian jitter on every frame's delay (never earlier than exposure)",
         {"std": Param(0.005, _within(0.0, 0.1, parse_seconds), "standard deviation (s)")}),
    Kind("spot_loss", "the laser spot is blocked: frames show the background only (NO_SPOT)"),
    Kind("can_loss", "CAN frames on a link are lost (the in-process link topics stand for the CAN frames)",
         {"link": Param("all", _one_of(*CAN_LINKS, "all"), "drive, gyro, target, motor_status or all"),
          "p": Param(1.0, _probability, "probability that each frame is lost")}),
    Kind("can_busoff", "a CAN node goes bus-off: it neither sends nor receives until the fault ends",
         {"node": Param("servo", _one_of(*CAN_NODES), ", ".join(CAN_NODES))}),
    Kind("gyro_stuck", "the gyro repeats the rate it measured when the fault began"),
    Kind("gyro_bias", "a step in the gyro's bias",
         {"by": Param(0.01, _within(-8.0, 8.0), "bias step (rad/s)")}),
    Kind("gyro_noise", "a burst of white noise on the gyro rate",
         {"std": Param(0.01, _within(0.0, 8.0), "rms per sample (rad/s)")}),
    Kind("target_stall", "the target service stalls: no new setpoints (the target mirror holds the last)"),
    Kind("stall", "a node freezes (takes no step; what arrives meanwhile is lost), then carries on",
         {"node": Param(None, _one_of(*STALLABLE), ", ".join(STALLABLE))}),
    # -- faults of the services' processes (rig trial --distributed): the supervisor does them
    Kind("kill", "--distributed: a service's process is killed (SIGKILL) and not restarted",
         {"service": Param(None, _service_name, "the service")}, distributed=True),
    Kind("restart", "--distributed: a service's process is killed (SIGKILL) and restarted at once",
         {"service": Param(None, _service_name, "the service")}, distributed=True),
    Kind("stop", "--distributed: a service's process is stopped (SIGSTOP) for DURATION seconds of wall time "
         "(its lockstep peers wait meanwhile), then continued (SIGCONT)",
         {"service": Param(None, _service_name, "the service")}, distributed=True, needs_duration=True),
    Kind("partition", "--distributed: the network between the rig's two hosts (bench, servo, target | camera, "
         "controller, recorder: the services then run in two network namespaces; root only) is cut for DURATION "
         "seconds of wall time", distributed=True, needs_duration=True),
)}
DISTRIBUTED_KINDS = tuple(k.name for k in KINDS.values() if k.distributed)


def misplaced(faults: Sequence["FaultSpec"], distributed: bool) -> str | None:
    """Why a fault of ``faults`` cannot run in this kind of trial (None: they all can): a node's
    fault is injected in-process only, a process's fault needs the services' processes. The
    caller adds where (which option, which trial) and what to do."""
    for f in faults:
        if distributed and f.kind not in DISTRIBUTED_KINDS:
            return (f"fault {f.label} is injected in-process only (the services apply no fault schedule; "
                    f"with --distributed: {', '.join(DISTRIBUTED_KINDS)})")
        if not distributed and f.kind in DISTRIBUTED_KINDS:
            return f"fault {f.label} is a fault of a service's process"
    return None


def kinds_help() -> str:
    """Each kind and its parameters (with defaults), for ``--help``."""
    lines = []
    for k in KINDS.values():
        lines.append(f"{k.name}: {k.doc}")
        for n, p in k.params.items():
            lines.append(f"    {n}={p.default if p.default is not None else '(required)'}: {p.doc}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- one fault

@dataclass(frozen=True)
class FaultSpec:
    """One injected fault: ``kind`` from ``at`` (s) for ``duration`` (s; None: to the end)."""

    kind: str
    at: float
    duration: float | None = None
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def start_ns(self) -> int:
        return round(self.at * 1e9)

    @property
    def end_ns(self) -> int | None:
        return None if self.duration is None else round((self.at + self.duration) * 1e9)

    def active(self, t_ns: int) -> bool:
        end = self.end_ns
        return t_ns >= self.start_ns and (end is None or t_ns < end)

    def __getitem__(self, name: str) -> Any:
        return self.params[name]

    @property
    def label(self) -> str:
        """The fault as ``rig trial --fault`` writes it (non-default parameters only)."""
        spec = KINDS[self.kind]
        text = f"{self.kind}@{self.at:g}s" + (f":{self.duration:g}s" if self.duration is not None else "")
        extra = [f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.params.items()
                 if spec.params[k].default != v]
        return ",".join([text] + extra)

    def describe(self) -> dict:
        return {"kind": self.kind, "at_s": self.at, "duration_s": self.duration, "params": dict(self.params),
                "label": self.label}


def make_fault(kind: Any, at: Any, duration: Any = None, params: Mapping[str, Any] | None = None) -> FaultSpec:
    """A validated FaultSpec (parameters defaulted and checked)."""
    if kind not in KINDS:
        raise FaultPlanError(f"unknown fault kind {kind!r} (valid: {', '.join(KINDS)})")
    spec = KINDS[kind]
    at_s = parse_seconds(at, f"{kind}: start time")
    if at_s < 0:
        raise FaultPlanError(f"{kind}: start time must be >= 0, got {at!r}")
    dur = None if duration is None else parse_seconds(duration, f"{kind}: duration")
    if dur is not None and dur <= 0:
        raise FaultPlanError(f"{kind}: duration must be > 0, got {duration!r}")
    if dur is None and spec.needs_duration:
        raise FaultPlanError(f"{kind}: needs a duration ({kind}@T:DURATION)")
    given = dict(params or {})
    unknown = sorted(set(given) - set(spec.params))
    if unknown:
        valid = ", ".join(spec.params) or "none"
        raise FaultPlanError(f"{kind}: unknown parameter {unknown[0]!r} (valid: {valid})")
    out = {}
    for name, p in spec.params.items():
        if name in given:
            out[name] = p.parse(given[name], f"{kind}: {name}")
        elif p.default is None:
            raise FaultPlanError(f"{kind}: missing parameter {name} ({p.doc})")
        else:
            out[name] = p.default
    return FaultSpec(kind, at_s, dur, out)


def parse_fault(text: str) -> FaultSpec:
    """``KIND@T[:DURATION][,KEY=VALUE...]`` (the ``rig trial --fault`` syntax)."""
    head, *pairs = [s.strip() for s in str(text).split(",")]
    if "@" not in head:
        raise FaultPlanError(f"--fault expects KIND@T[:DURATION][,KEY=VALUE...], got {text!r}")
    kind, when = (s.strip() for s in head.split("@", 1))
    at, _, duration = when.partition(":")
    params = {}
    for pair in pairs:
        if "=" not in pair:
            raise FaultPlanError(f"--fault {text!r}: expected KEY=VALUE after the time, got {pair!r}")
        k, v = (s.strip() for s in pair.split("=", 1))
        params[k] = v
    return make_fault(kind, at, duration or None, params)


_TABLE_KEYS = ("kind", "at", "duration", "params")


def fault_from_table(d: Mapping[str, Any]) -> FaultSpec:
    """A ``[[faults]]`` table: ``kind``, ``at``, optional ``duration`` and the kind's parameters
    (at the top level or in a ``params`` table: the form :func:`dataclasses.asdict` writes)."""
    if not isinstance(d, Mapping):
        raise FaultPlanError(f"a fault must be a table or a KIND@T string, got {d!r}")
    if "kind" not in d or "at" not in d:
        raise FaultPlanError(f"a fault needs kind and at (the start time), got {dict(d)!r}")
    params = dict(d.get("params") or {})
    params.update({k: v for k, v in d.items() if k not in _TABLE_KEYS})
    return make_fault(d["kind"], d["at"], d.get("duration"), params)


def parse_faults(value: Any) -> tuple[FaultSpec, ...]:
    """A trial's fault list from a config value: a list of tables, strings or FaultSpecs."""
    if value is None:
        return ()
    if isinstance(value, (str, Mapping, FaultSpec)):
        value = [value]
    if not isinstance(value, (list, tuple)):
        raise FaultPlanError(f"faults must be a list of faults, got {value!r}")
    out = []
    for item in value:
        if isinstance(item, FaultSpec):
            out.append(make_fault(item.kind, item.at, item.duration, item.params))
        elif isinstance(item, str):
            out.append(parse_fault(item))
        else:
            out.append(fault_from_table(item))
    return tuple(out)


# ----------------------------------------------------------------------------- a trial's schedule

class FaultSchedule:
    """The faults of one trial, indexed by kind, with a random generator per fault."""

    def __init__(self, faults: Sequence[FaultSpec], seed: int = 0) -> None:
        self.faults = tuple(faults)
        self.seed = seed
        self._by_kind: dict[str, list[tuple[int, FaultSpec]]] = {}
        for i, f in enumerate(self.faults):
            self._by_kind.setdefault(f.kind, []).append((i, f))
        self._rngs: dict[int, np.random.Generator] = {}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def of(self, *kinds: str) -> list[tuple[int, FaultSpec]]:
        """(index, fault) of every fault of these kinds, in the order given."""
        return [x for k in kinds for x in self._by_kind.get(k, ())]

    def active(self, kind: str, t_ns: int, where: Callable[[FaultSpec], bool] | None = None
               ) -> tuple[int, FaultSpec] | None:
        """The first fault of ``kind`` active at ``t_ns`` (and matching ``where``), or None."""
        for i, f in self._by_kind.get(kind, ()):
            if f.active(t_ns) and (where is None or where(f)):
                return i, f
        return None

    def active_at(self, t_ns: int) -> list[FaultSpec]:
        return [f for f in self.faults if f.active(t_ns)]

    def rng(self, index: int) -> np.random.Generator:
        """Fault ``index``'s own random stream (same seed, same faults -> same draws)."""
        g = self._rngs.get(index)
        if g is None:
            g = self._rngs[index] = np.random.default_rng(np.random.SeedSequence([self.seed, 0xFA, index]))
        return g

    def boundaries(self) -> list[tuple[int, bool, int, FaultSpec]]:
        """(time, is_start, index, fault) of every start and end, in time order (ends first at a tie)."""
        out = []
        for i, f in enumerate(self.faults):
            out.append((f.start_ns, True, i, f))
            if f.end_ns is not None:
                out.append((f.end_ns, False, i, f))
        return sorted(out, key=lambda b: (b[0], b[1], b[2]))


def event_json(index: int, fault: FaultSpec) -> str:
    """The JSON of a FAULT_START / FAULT_END event."""
    return json.dumps({"index": index, **fault.describe()}, sort_keys=True)
