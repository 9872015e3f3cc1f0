"""The shipped Zenoh configs (deploy/zenoh): they load, stay on loopback, and the ACL does its job.

A router is opened from the shipped router.json5 (its access_control and auth untouched; only the
port, the certificate paths and the dictionary path are substituted for this machine) and clients
from the shipped host-a.json5/host-b.json5, over TLS on 127.0.0.1 with certificates made by
deploy/tls/make-certs.sh in a temporary directory. Two facts shape the tests: the router's own
session bypasses the ACL (nothing is published from it), and a session hears its own puts locally
(so every check is between different client sessions).
"""

from __future__ import annotations

import json
import queue
import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

ROOT = Path(__file__).resolve().parents[1]
ZDIR = ROOT / "deploy" / "zenoh"
USERS = ZDIR / "users.example.txt"
SHIPPED = ("router.json5", "host-a.json5", "host-b.json5")
WAIT_S = 3.0  # bound on waiting for routing to settle; it takes ~10-100 ms on loopback


def json5_text(name: str) -> str:
    return (ZDIR / name).read_text()


def passwords() -> dict[str, str]:
    return dict(line.split(":", 1) for line in USERS.read_text().splitlines() if line.strip())


# -- the files themselves ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_config_loads_and_is_loopback(name):
    cfg = zenoh.Config.from_json5(json5_text(name))  # a misspelled key fails here
    get = lambda key: json.loads(cfg.get_json(key))  # noqa: E731
    assert get("scouting/multicast/enabled") is False
    assert get("transport/link/protocols") == ["tls"]
    endpoints = get("listen/endpoints") + get("connect/endpoints")
    assert endpoints and all(re.fullmatch(r"tls/(localhost|127\.0\.0\.1):\d+", e) for e in endpoints), endpoints
    for key in ("listen_certificate", "listen_private_key", "root_ca_certificate"):
        path = get(f"transport/link/tls/{key}")
        assert path is None or path.startswith("/etc/pts-rig/"), path  # absolute: services start elsewhere
    if name == "router.json5":
        assert get("mode") == "router"
        acl = get("access_control")
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
    else:
        assert get("mode") == "client"  # all traffic through the router, where the ACL is
        assert get("transport/auth/usrpwd/user") == "@USER@"


def test_example_users_are_placeholders_for_every_subject():
    users = passwords()
    assert all(pw.startswith("EXAMPLE-NOT-A-SECRET-") for pw in users.values())
    acl = json.loads(zenoh.Config.from_json5(json5_text("router.json5")).get_json("access_control"))
    named = {u for s in acl["subjects"] for u in s.get("usernames", [])}
    assert named == set(users)


# -- a live router with the shipped ACL -----------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    out = tmp_path_factory.mktemp("tls")
    subprocess.run(["bash", str(ROOT / "deploy" / "tls" / "make-certs.sh"), str(out)], check=True,
                   capture_output=True, timeout=60)
    return out


def router_config(port: int, certs: Path) -> zenoh.Config:
    cfg = zenoh.Config.from_json5(json5_text("router.json5"))
    cfg.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    cfg.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(certs / "router.crt")))
    cfg.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(certs / "router.key")))
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(USERS)))
    return cfg


def client_config(host: str, port: int, certs: Path, user: str, password: str) -> zenoh.Config:
    cfg = zenoh.Config.from_json5(json5_text(f"host-{host}.json5"))
    # by name: the certificate's SAN has DNS:localhost, and the name is what rustls checks
    cfg.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
    cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.crt")))
    cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return cfg


@pytest.fixture(scope="module")
def rig(certs):
    """A router with the shipped ACL and a `connect(user, host="a", password=None)` for clients."""
    sessions = []
    for _ in range(3):  # the free port may be taken between probing and listening
        port = free_port()
        try:
            sessions.append(zenoh.open(router_config(port, certs)))
            break
        except zenoh.ZError:
            continue
    else:
        pytest.fail("could not open the router on a loopback port")

    def connect(user: str, host: str = "a", password: str | None = None):
        s = zenoh.open(client_config(host, port, certs, user, passwords()[user] if password is None else password))
        sessions.append(s)
        return s

    try:
        yield connect
    finally:
        for s in reversed(sessions):
            s.close()


def collect(session, key: str) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    # Only remote samples: a session would hear its own puts without asking the router.
    session.declare_subscriber(key, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())),
                               allowed_origin=zenoh.Locality.REMOTE)
    return q


def until_received(q: queue.Queue, send, want, timeout: float = WAIT_S) -> list:
    """Call send() every 50 ms until `want` arrives (the subscription takes a moment to reach the
    router); returns everything received on the way."""
    got, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        send()
        try:
            while True:
                item = q.get(timeout=0.05)
                got.append(item)
                if item == want:
                    return got
        except queue.Empty:
            pass
    pytest.fail(f"{want!r} not received within {timeout} s; got {got!r}")


def test_only_the_controller_commands_the_servo(rig):
    servo = rig("servo", host="b")
    controller = rig("controller")
    intruder = rig("camera")  # a valid user of the rig, but not the controller
    q = collect(servo, "rig/**")
    key = "rig/test/controller/velocity_cmd"

    until_received(q, lambda: controller.put(key, b"from-controller"), (key, b"from-controller"))
    # Positive control: the intruder's session is connected and routed (its own topic arrives)...
    boresight = ("rig/test/camera/boresight", b"from-camera")
    got = until_received(q, lambda: (intruder.put(key, b"from-intruder"), intruder.put(*boresight)), boresight)
    # ...and the shared fault topic is open to every service.
    until_received(q, lambda: intruder.put("rig/test/rig/faults", b"fault"), ("rig/test/rig/faults", b"fault"))
    # Every intruder put on the command key was made while its boresight puts got through; give
    # stragglers a last bounded moment, then none may have arrived.
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        try:
            got.append(q.get(timeout=0.05))
        except queue.Empty:
            pass
    assert (key, b"from-intruder") not in got
    # nor may a service write under another service's prefix
    intruder.put("rig/test/servo/gyro", b"forged")
    servo_gyro = until_received(q, lambda: controller.put(key, b"marker"), (key, b"marker"))
    assert ("rig/test/servo/gyro", b"forged") not in servo_gyro


def test_liveliness_tokens_follow_the_same_prefixes(rig):
    watcher = rig("servo", host="b")
    controller, camera = rig("controller"), rig("camera")
    tokens = [controller.liveliness().declare_token("rig/test/controller"),
              camera.liveliness().declare_token("rig/test/camera"),
              camera.liveliness().declare_token("rig/test/controller/impostor")]
    try:
        deadline, alive = time.monotonic() + WAIT_S, set()
        while time.monotonic() < deadline and alive != {"rig/test/controller", "rig/test/camera"}:
            alive = {str(r.ok.key_expr) for r in watcher.liveliness().get("rig/test/**", timeout=0.5) if r.ok}
        assert alive == {"rig/test/controller", "rig/test/camera"}  # the impostor's token is filtered
    finally:
        for t in tokens:
            t.undeclare()


@pytest.mark.parametrize("user,password", [("camera", "wrong-password"), ("eve", "EXAMPLE-NOT-A-SECRET-eve")])
def test_bad_credentials_cannot_connect(rig, user, password):
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):  # refused in the handshake: zenoh.open fails at once
        rig(user, password=password)
    assert time.monotonic() - t0 < 10


def test_operator_queries_the_recorder_and_can_estop(rig):
    operator, recorder, impostor = rig("operator"), rig("recorder"), rig("camera")
    servo = rig("servo", host="b")
    key = "rig/test/recorder/control"
    queryables = [recorder.declare_queryable(key, lambda q: q.reply(key, b"recorder")),
                  impostor.declare_queryable(key, lambda q: q.reply(key, b"impostor"))]
    deadline, replies = time.monotonic() + WAIT_S, []
    while time.monotonic() < deadline and b"recorder" not in replies:
        # ALL queryables and no consolidation: an allowed impostor's reply could not hide
        replies = sorted(r.ok.payload.to_bytes() for r in operator.get(
            f"{key}?cmd=info", target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
            timeout=0.5) if r.ok)
    assert replies == [b"recorder"]  # the camera may not serve the recorder's control key
    q = collect(servo, "rig/test/servo/estop")
    until_received(q, lambda: operator.put("rig/test/servo/estop", b"stop"), ("rig/test/servo/estop", b"stop"))
    for qb in queryables:
        qb.undeclare()


def test_can_bus_over_zenoh_is_for_the_drive_services(rig):
    bench, servo, camera = rig("bench"), rig("servo", host="b"), rig("camera")
    q = collect(servo, "can/pts0")
    got = until_received(q, lambda: (camera.put("can/pts0", b"camera"), bench.put("can/pts0", b"bench")),
                         ("can/pts0", b"bench"))
    time.sleep(0.1)
    while not q.empty():
        got.append(q.get_nowait())
    assert ("can/pts0", b"camera") not in got
