"""The rig's Zenoh router as a systemd service (deploy/systemd/pts-rig-router.service).

    python router.py /etc/pts-rig/zenoh/router.json5

Opens a Python Zenoh session in router mode with the given config (TLS listener, usrpwd, ACL),
tells systemd READY=1, pings the watchdog every half period and exits on SIGTERM/SIGINT. A config
or certificate error exits 2 (the unit does not restart on it); a session that closes under us
exits 1 (the unit restarts). The router's own session bypasses the ACL: nothing is published here.
"""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh

from rig.hosts.sdnotify import Notifier


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: router.py ROUTER_CONFIG.json5", file=sys.stderr)
        return 2
    zenoh.init_log_from_env_or("warn")  # refusals (bad password, TLS) are only explained in this log
    notifier = Notifier(unset_environment=True)
    try:
        with open(argv[0], encoding="utf-8") as f:
            config = zenoh.Config.from_json5(f.read())
        if json.loads(config.get_json("mode")) != "router":
            raise ValueError(f"{argv[0]}: mode must be \"router\"")
        session = zenoh.open(config)
    except Exception as exc:  # a bad file, key, certificate or port: restarting will not help
        print(f"router: error: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    endpoints = ", ".join(json.loads(config.get_json("listen/endpoints")) or [])
    notifier.ready(status=f"listening on {endpoints}")
    period = notifier.watchdog_period_s
    tick = min(period / 2, 1.0) if period else 1.0
    code = 0
    while not stop.wait(tick):
        if session.is_closed():
            print("router: error: session closed", file=sys.stderr)
            code = 1
            break
        notifier.watchdog()
    notifier.stopping()
    session.close()
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
