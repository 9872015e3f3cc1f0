"""The rig's Zenoh router as a systemd service (deploy/systemd/pts-rig-router.service).

    python router.py [--test] /etc/pts-rig/zenoh/router.json5

Opens a Python Zenoh session in router mode with the given config (TLS listener, usrpwd, ACL),
tells systemd READY=1, pings the watchdog every half period and exits on SIGTERM/SIGINT. A config
or certificate error exits 2 (the unit does not restart on it); a session that closes under us
exits 1 (the unit restarts). The router's own session bypasses the ACL: nothing is published here.
A password dictionary that still holds a password of the shipped example (``EXAMPLE-...``,
published with this repository) is refused, exit 2, unless ``--test`` (a throw-away router).
"""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh

from rig.hosts.sdnotify import Notifier


EXAMPLE_PREFIX = "EXAMPLE-"


def example_users(config: zenoh.Config) -> list[str]:
    """The users of the config's password dictionary whose password is the shipped example's."""
    try:
        path = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
    except Exception:  # noqa: BLE001 - no usrpwd section: nothing to check
        return []
    if not path:
        return []
    with open(path, encoding="utf-8") as f:
        lines = [line.strip() for line in f if line.strip() and not line.startswith("#")]
    return [line.split(":", 1)[0] for line in lines if line.partition(":")[2].startswith(EXAMPLE_PREFIX)]


def main(argv: list[str]) -> int:
    test = bool(argv) and argv[0] == "--test"
    if test:
        argv = argv[1:]
    if len(argv) != 1:
        print("usage: router.py [--test] ROUTER_CONFIG.json5", file=sys.stderr)
        return 2
    zenoh.init_log_from_env_or("warn")  # refusals (bad password, TLS) are only explained in this log
    notifier = Notifier(unset_environment=True)
    try:
        with open(argv[0], encoding="utf-8") as f:
            config = zenoh.Config.from_json5(f.read())
        if json.loads(config.get_json("mode")) != "router":
            raise ValueError(f"{argv[0]}: mode must be \"router\"")
        weak = example_users(config)
        if weak and not test:
            raise ValueError(f"the password dictionary gives {', '.join(weak)} the example password of "
                             "users.example.txt: set real ones (openssl rand -hex 16)")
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
