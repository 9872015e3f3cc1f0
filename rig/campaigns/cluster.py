"""Where a campaign's trials run: a Dask cluster, on this machine or on a lab's machines.

``rig campaign`` starts a :class:`distributed.LocalCluster` sized to the machine (one worker
process per core, one thread each: a trial is CPU-bound Python), or joins a running scheduler
(``--scheduler tcp://host:8786``, workers started with ``dask worker``; see deploy/dask.md).
The same ``submit`` / ``as_completed`` code runs on both. Trials are pure functions of their
config and seed that write their MCAP to the output folder, so on a cluster that folder must be
shared storage mounted at the same path on every worker; :meth:`Cluster.probe` checks it.
"""

from __future__ import annotations

import os
import socket
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from rig.core.config import ConfigError

DASHBOARD_DEFAULT = "127.0.0.1:0"       # a free port on loopback; "off" disables it
CONNECT_TIMEOUT_S = 10                  # reaching a scheduler that is not there fails after this


def local_workers() -> int:
    """The cores this process may run on (the container's share, not the host's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:      # not on Linux
        return max(1, os.cpu_count() or 1)


def scheduler_address(text: str) -> str:
    """``host:port`` or ``tcp://host:port`` -> the scheduler's address; a malformed one is a user mistake."""
    from distributed.comm.addressing import parse_address, parse_host_port

    addr = text if "://" in text else f"tcp://{text}"
    try:
        scheme, loc = parse_address(addr)
        if scheme == "tcp":
            parse_host_port(loc)
    except ValueError as exc:
        raise ConfigError(f"--scheduler {text!r}: {exc} (expected tcp://HOST:PORT)") from None
    return addr


def dashboard_address(text: str | None) -> str | None:
    """``None``/``off`` -> no dashboard; ``:8787`` -> that port on loopback; ``HOST:PORT`` as given."""
    if text is None or text.lower() in ("off", "none", "no", ""):
        return None
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise ConfigError(f"--dashboard {text!r}: expected [HOST]:PORT (port 0: a free one) or 'off'")
    return f"{host or '127.0.0.1'}:{port}"


def check_scheduler(address: str) -> None:
    """A Dask scheduler answers at ``address``, or a one-line ConfigError, within about
    CONNECT_TIMEOUT_S + 1 s.

    ``Client(address, timeout=...)`` bounds the TCP connect only: Dask's handshake read after it
    has no timeout (a server that accepts and says nothing hangs it for ever), and a server that
    sends other bytes is read as Dask frames (a garbage frame length: a MemoryError or a
    ValueError of numpy's). So the handshake and an ``identity`` call are tried first, bounded
    as a whole, on a connection of their own."""
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    from distributed.comm import connect
    from distributed.comm.core import CommClosedError

    timeout = CONNECT_TIMEOUT_S

    async def identity() -> dict:
        comm = await connect(address, timeout=timeout)   # (the TCP connect, then the handshake)
        try:
            await comm.write({"op": "identity", "n_workers": 0, "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    async def bounded() -> dict:
        return await asyncio.wait_for(identity(), timeout + 1)

    try:        # (its own thread: an event loop may run in this one)
        with ThreadPoolExecutor(1, thread_name_prefix="rig-dask-probe") as pool:
            answer = pool.submit(asyncio.run, bounded()).result()
    except asyncio.TimeoutError:     # (connect's own timeout is an OSError, 1 s earlier)
        raise ConfigError(f"no Dask scheduler at {address} (a server there accepted the connection but did not "
                          f"answer Dask's handshake within {timeout:g} s)") from None
    except CommClosedError:
        raise ConfigError(f"no Dask scheduler at {address} (a server there closed the connection during Dask's "
                          "handshake)") from None
    except OSError as exc:
        raise ConfigError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - whatever Dask makes of another protocol's bytes
        raise ConfigError(f"no Dask scheduler at {address} (a server there answered, but not in Dask's "
                          "protocol)") from None
    kind = answer.get("type") if isinstance(answer, dict) else None
    if kind != "Scheduler":
        what = f"a Dask {kind}" if isinstance(kind, str) else "a server"
        raise ConfigError(f"no Dask scheduler at {address} ({what} answered there, not a scheduler: give the "
                          "scheduler's address, e.g. tcp://HOST:8786)")


# Everything a trial imports, the lazy imports too: scipy.signal (the designs' discretisation) and
# filterpy (the Kalman filter) are imported when first used, ~1 s of CPU in each worker otherwise.
WARM_MODULES = ("distributed", "rig.campaigns.tasks", "rig.campaigns.worker_setup", "rig.runners.trial",
                "rig.analysis.analyze", "rig.logs.mcap", "scipy.signal", "filterpy.kalman")


def _fork_workers_from_a_warm_server() -> None:
    """Start the local workers from a fork server that has imported Dask and the trial code once.

    Spawned workers (Dask's default) each start a Python and import Dask, numpy, scipy and the
    rig (~2-3 s of CPU a worker on a small machine) before the first trial; forked from a server
    that did it once they are up at once, and every later campaign in the same process reuses it.
    The server is a fresh single-threaded process (not a fork of this one), as Dask's own test
    suite uses it."""
    import dask
    from distributed.utils import get_mp_context

    dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
    get_mp_context().set_forkserver_preload(list(WARM_MODULES))   # (before the server first starts)


@dataclass
class ClusterSpec:
    scheduler: str | None = None            # None: a local cluster on this machine
    workers: int | None = None              # local worker processes (default: the cores)
    dashboard: str | None = DASHBOARD_DEFAULT

    def describe(self) -> str:
        return f"Dask scheduler {self.scheduler}" if self.scheduler else "local Dask cluster"


class Cluster:
    """A Dask client and, for a local run, the cluster it started; closing it ends both.

    Closing a local cluster ends its worker processes (the nannies terminate them, and a worker
    whose parent dies exits at once), so an interrupted campaign leaves none behind."""

    def __init__(self, spec: ClusterSpec) -> None:
        from distributed import Client, LocalCluster

        self.spec = spec
        self.local = None
        try:
            if spec.scheduler:
                check_scheduler(spec.scheduler)     # bounded: a silent or non-Dask server is an error, not a hang
                try:    # bounded: a scheduler that is not there is an error, not a hang
                    self.client = Client(spec.scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
                except (OSError, TimeoutError) as exc:
                    raise ConfigError(f"cannot reach the Dask scheduler at {spec.scheduler}: {exc}") from None
            else:
                _fork_workers_from_a_warm_server()
                # Without a dashboard the scheduler still serves /health on HTTP: a free loopback port,
                # not Dask's default 8787 (taken by any other cluster on the machine, with a warning).
                http = {} if spec.dashboard else {"dashboard": False, "dashboard_address": "127.0.0.1:0"}
                self.local = LocalCluster(n_workers=spec.workers or local_workers(), threads_per_worker=1,
                                          processes=True, host="127.0.0.1", dashboard_address=spec.dashboard,
                                          worker_dashboard_address=None, preload=["rig.campaigns.worker_setup"],
                                          silence_logs=40, scheduler_kwargs=http)
                self.client = Client(self.local)
        except BaseException:
            if self.local is not None:
                self.local.close()
            raise

    # -- information

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1).get("workers", {}))

    @property
    def dashboard_link(self) -> str | None:
        if self.local is not None and self.spec.dashboard is None:
            return None
        try:
            return self.client.dashboard_link
        except (KeyError, AttributeError):   # a scheduler started with --no-dashboard
            return None

    def describe(self) -> str:
        link = self.dashboard_link
        return (f"{self.spec.describe()} ({self.workers} worker(s)), "
                + (f"dashboard {link}" if link else "no dashboard"))

    # -- work

    def wait_for_workers(self) -> None:
        """A remote cluster may have no worker yet: tasks would just queue, so say so and wait."""
        self.client.wait_for_workers(1)

    def submit(self, fn: Callable, *args: Any, priority: int = 0):
        # pure=False: two campaigns on one scheduler never share a trial's future.
        return self.client.submit(fn, *args, pure=False, priority=priority, key=f"{fn.__name__}-{uuid.uuid4().hex}")

    def map(self, fn: Callable, *iterables: Iterable) -> list:
        futures = [self.submit(fn, *args) for args in zip(*iterables)]
        try:
            return self.client.gather(futures)
        finally:
            self.cancel(futures)

    def cancel(self, futures: Iterable) -> None:
        futures = list(futures)
        if futures:
            self.client.cancel(futures, force=True)

    def probe(self, out: Path) -> list[str]:
        """Check that every worker sees ``out`` (shared storage): one line per problem found.

        A worker that cannot write there is a user mistake (ConfigError); one that does not see a
        token file the client just wrote is probably writing to a folder of its own (a warning:
        a network file system may show a new file late)."""
        token = out / f".rig-probe-{uuid.uuid4().hex}"
        try:
            try:
                token.write_text(socket.gethostname())
            except OSError as exc:   # (a full disk: no stray token left behind)
                raise ConfigError(f"cannot write to {out}: {exc.strerror or exc}") from None
            seen = self.client.run(_probe, str(out), token.name)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"a Dask worker cannot import pts-rig ({exc}): install it on every worker "
                              "(deploy/dask.md)") from None
        finally:
            token.unlink(missing_ok=True)
        notes = []
        for worker, r in sorted(seen.items()):
            if not r["writable"]:
                raise ConfigError(f"Dask worker {worker} on {r['host']} cannot write to {out}: the output folder "
                                  "must be shared storage mounted at the same path on every worker (deploy/dask.md)")
            if not r["token"]:
                notes.append(f"Dask worker {worker} on {r['host']} does not see the files written to {out} here: "
                             "is it the same shared storage?")
            if r["version"] != _version():
                notes.append(f"Dask worker {worker} on {r['host']} runs pts-rig {r['version']}, this machine "
                             f"{_version()}")
        return notes

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self.local is not None:
                self.local.close()

    def __enter__(self) -> "Cluster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _version() -> str:
    from rig.core.provenance import git_revision, package_version

    return f"{package_version()} ({git_revision()})"


def _probe(out: str, token: str) -> dict:
    """Runs on each worker: what it sees of the output folder and which pts-rig it has."""
    return {"host": socket.gethostname(), "writable": os.path.isdir(out) and os.access(out, os.W_OK),
            "token": os.path.exists(os.path.join(out, token)), "version": _version()}
