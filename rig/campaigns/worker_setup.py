"""Preloaded into the local cluster's worker processes (``LocalCluster(preload=[...])``).

Ctrl-C in a terminal reaches every process of the foreground group, the workers too. The
campaign (the client) is the one that handles it: it cancels the trials and closes the cluster,
which ends the workers. A worker that took the SIGINT itself would die with a traceback in the
middle of that and its nanny would start a new one, so the workers ignore it. While the cluster
closes, a worker may still try a heartbeat to the scheduler that has just gone; Dask logs that
with a traceback, which a user would take for a crash: that one message is dropped.
"""

from __future__ import annotations

import logging
import signal
import threading

_CLOSING_NOISE = "Failed to communicate with scheduler during heartbeat"


def _not_closing_noise(record: logging.LogRecord) -> bool:
    return _CLOSING_NOISE not in record.getMessage()


def dask_setup(worker) -> None:  # noqa: ARG001 - the preload protocol passes the worker
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.getLogger("distributed.worker").addFilter(_not_closing_noise)
