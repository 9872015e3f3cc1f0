"""Where a service's threads run (Linux CPU affinity): the lockstep's round trip on one CPU.

On the bench's clock the bench and the servo answer each other every servo period (a gyro sample
one way, the motor command the other) and each waits for the other's answer: the pair runs one
at a time, so a second CPU buys it nothing, while every hop to a process on the other CPU costs a
cross-CPU wake-up (an interprocessor interrupt, which on a VM whose other vCPU has halted takes
tens of microseconds on each side). Both on one CPU, a hop is a local context switch. Measured on
this 2-core VM with ``bench/bench_distributed.py`` (README, "Measured on this 2-core VM").

The decision is :func:`loop_cpus` (pure: the config, the service, the CPUs it may use);
:func:`pin` applies it to the calling thread before the service opens its Zenoh session, so
that every thread the service starts afterwards (Zenoh's among them) inherits it.
"""

from __future__ import annotations

import os

from rig.core.config import ConfigError, ServicesConfig, parse_cpu_list
from rig.nodes.graph import FUSED_LOOP

LOOP_PAIR = FUSED_LOOP[:2]     # the two ends of the velocity loop's round trip: bench, servo


def loop_cpus(services: ServicesConfig, service: str, allowed: frozenset[int]) -> frozenset[int] | None:
    """The CPUs ``service`` should run on, or None to leave it where the scheduler puts it.

    ``allowed``: the CPUs the service may use now (its affinity as started, e.g. a unit's
    ``CPUAffinity=``). "auto" pins only where there is a round trip to shorten (the bench's clock
    with a lockstep) and a CPU to spare; a CPU list is taken as given, all of it allowed."""
    if service not in LOOP_PAIR or services.loop_cpus == "off":
        return None
    if services.loop_cpus == "auto":
        if services.clock != "bench" or services.lockstep == "off" or len(allowed) < 2:
            return None
        return frozenset({max(allowed)})
    cpus = parse_cpu_list(services.loop_cpus, "services.loop_cpus")
    if not cpus <= allowed:
        raise ConfigError(f"services.loop_cpus = {services.loop_cpus!r}: {service} may run on CPUs "
                          f"{format_cpus(allowed)} only")
    return cpus


def format_cpus(cpus: frozenset[int] | set[int]) -> str:
    return ",".join(str(c) for c in sorted(cpus))


def pin(services: ServicesConfig, service: str) -> frozenset[int] | None:
    """Pin the calling thread (and every thread it starts later) as :func:`loop_cpus` says;
    the CPUs pinned to, or None. Where the system has no CPU affinity (not Linux), "auto" pins
    nothing and a CPU list is refused."""
    if not hasattr(os, "sched_setaffinity"):
        if service in LOOP_PAIR and services.loop_cpus not in ("auto", "off"):
            raise ConfigError("services.loop_cpus needs CPU affinity (Linux); set it to 'auto' or 'off'")
        return None
    cpus = loop_cpus(services, service, frozenset(os.sched_getaffinity(0)))
    if cpus is not None:
        os.sched_setaffinity(0, cpus)
    return cpus


def current_cpus() -> list[int] | None:
    """The CPUs the calling thread may run on (for a service's status), or None off Linux."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
