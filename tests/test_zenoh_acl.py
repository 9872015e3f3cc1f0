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
import sys
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

from rig.logs.mcap import read_messages  # noqa: E402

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


def test_the_router_refuses_the_example_passwords_unless_told_it_is_a_test(tmp_path):
    conf = tmp_path / "router.json5"
    conf.write_text(json5_text("router.json5").replace("/etc/pts-rig/zenoh/users.txt", str(USERS)))
    run = subprocess.run([sys.executable, str(ZDIR / "router.py"), str(conf)], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2 and "example password" in run.stderr and "Traceback" not in run.stderr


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

    connect.port, connect.certs = port, certs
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


# What each user may write (the router's rules): every other user's put on these keys must fail.
RIG = "acl"
OWNED = {
    f"rig/{RIG}/camera/boresight": {"camera"},
    f"rig/{RIG}/controller/velocity_cmd": {"controller"},
    f"rig/{RIG}/servo/motor": {"servo"},
    f"rig/{RIG}/servo/estop": {"servo", "operator"},
    f"rig/{RIG}/bench/clock": {"bench"},
    f"rig/{RIG}/bench/truth": {"bench"},
    f"rig/{RIG}/target/setpoint": {"target"},
    f"rig/{RIG}/trial/events": {"operator"},
    **{f"rig/{RIG}/rig/status/{u}": {u} for u in ("camera", "servo", "target", "controller", "recorder", "bench")},
    **{f"rig/{RIG}/rig/faults/{u}": {u} for u in ("camera", "servo", "target", "controller", "recorder", "bench")},
    # CAN over Zenoh (drivers/can/pts.dbc): each member its own ids
    f"can/{RIG}/100": {"servo"}, f"can/{RIG}/701": {"servo"},
    f"can/{RIG}/120": {"target"}, f"can/{RIG}/704": {"target"},
    f"can/{RIG}/110": {"bench"}, f"can/{RIG}/702": {"bench"}, f"can/{RIG}/706": {"bench"},
}
USERS_ALL = ("camera", "servo", "target", "controller", "recorder", "bench", "operator")


def test_every_put_on_a_key_that_is_not_the_users_own_is_refused(rig):
    """Each user forges a message on every key it does not own, through a declared publisher (as
    the services publish) and a plain put; the owners' puts arrive (the routes are up), no forgery
    does."""
    sessions = {u: rig(u, host="b" if u in ("servo", "target") else "a") for u in USERS_ALL}
    got: queue.Queue = queue.Queue()
    # Observers: two of each kind (a session does not hear its own puts from the router).
    for u, pattern in (("recorder", f"rig/{RIG}/**"), ("camera", f"rig/{RIG}/**"),
                       ("servo", f"can/{RIG}/*"), ("target", f"can/{RIG}/*")):
        sessions[u].declare_subscriber(pattern, lambda s: got.put((str(s.key_expr), s.payload.to_bytes())),
                                       allowed_origin=zenoh.Locality.REMOTE)
    pubs = {(u, k): sessions[u].declare_publisher(k) for k in OWNED for u in USERS_ALL}
    pending = {(k, f"ok-{owner}".encode()) for k, owners in OWNED.items() for owner in owners}
    seen: list = []
    deadline = time.monotonic() + 10 * WAIT_S
    while pending and time.monotonic() < deadline:
        for (u, k), pub in pubs.items():
            if u in OWNED[k]:
                if (k, f"ok-{u}".encode()) in pending:
                    pub.put(f"ok-{u}".encode())
            else:
                pub.put(f"forged-{u}".encode())
                sessions[u].put(k, f"forged-{u}".encode())
        end = time.monotonic() + 0.1
        while time.monotonic() < end:
            try:
                item = got.get(timeout=0.02)
            except queue.Empty:
                continue
            seen.append(item)
            pending.discard(item)
    assert not pending, f"owners' puts not delivered: {sorted(pending)}"
    time.sleep(0.3)    # stragglers: every forgery was made while the owners' puts got through
    while not got.empty():
        seen.append(got.get_nowait())
    forged = sorted({(k, v.decode()) for k, v in seen if v.startswith(b"forged")})
    assert forged == [], forged


def test_only_the_operator_queries_and_only_the_recorder_serves_its_control(rig):
    sessions = {u: rig(u) for u in USERS_ALL}
    key = f"rig/{RIG}/recorder/control"
    impostors = [sessions[u].declare_queryable(key, lambda q, u=u: q.reply(key, u.encode())) for u in USERS_ALL
                 if u not in ("operator", "recorder")]
    recorder = sessions["recorder"].declare_queryable(key, lambda q: q.reply(key, b"recorder"))
    deadline, replies = time.monotonic() + WAIT_S, []
    while time.monotonic() < deadline and b"recorder" not in replies:
        # ALL queryables and no consolidation: an allowed impostor's reply could not hide
        replies = sorted(r.ok.payload.to_bytes() for r in sessions["operator"].get(
            f"{key}?cmd=stop", target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
            timeout=0.5) if r.ok)
    assert replies == [b"recorder"]  # no other service may serve the recorder's control key
    for qb in impostors:   # (a session would answer its own query locally, not through the router)
        qb.undeclare()
    # Every other user's query (e.g. a camera stopping the recording) is refused at the router.
    asked = {u: sessions[u].get(f"{key}?cmd=stop", target=zenoh.QueryTarget.ALL, timeout=1.0)
             for u in USERS_ALL if u not in ("operator", "recorder")}
    answered = {u: [r.ok.payload.to_bytes() for r in replies if r.ok] for u, replies in asked.items()}
    assert all(a == [] for a in answered.values()), answered
    recorder.undeclare()


def test_liveliness_tokens_follow_the_same_prefixes(rig):
    watcher = rig("operator")
    sessions = {u: rig(u) for u in USERS_ALL if u != "operator"}
    own = {f"rig/{RIG}/{u}" for u in sessions}
    tokens = [s.liveliness().declare_token(f"rig/{RIG}/{u}") for u, s in sessions.items()]
    # every user tries a token under every other service's prefix (an impostor of that service)
    tokens += [s.liveliness().declare_token(f"rig/{RIG}/{other}/impostor-{u}") for u, s in sessions.items()
               for other in sessions if other != u]
    try:
        deadline, alive = time.monotonic() + WAIT_S, set()
        while time.monotonic() < deadline and not own <= alive:
            alive = {str(r.ok.key_expr) for r in watcher.liveliness().get(f"rig/{RIG}/**", timeout=0.5) if r.ok}
        time.sleep(0.2)
        alive = {str(r.ok.key_expr) for r in watcher.liveliness().get(f"rig/{RIG}/**", timeout=0.5) if r.ok}
        assert alive == own  # every impostor's token is filtered
    finally:
        for t in tokens:
            t.undeclare()


def test_the_six_services_run_a_trial_through_the_router_with_the_shipped_acl(rig, tmp_path):
    """The deployment's path: per-service client configs written by make-service-configs.sh from
    the shipped host config, the six services started by `rig trial --distributed` with that folder,
    every message through the router with the shipped ACL (declared publishers, subscribers,
    queryables, liveliness, CAN over Zenoh): the trial completes and every service's data is in the log."""
    host = tmp_path / "host.json5"
    host.write_text(json5_text("host-a.json5").replace("tls/localhost:7447", f"tls/localhost:{rig.port}")
                    .replace("/etc/pts-rig/tls/ca.crt", str(rig.certs / "ca.crt")))
    zdir = tmp_path / "zenoh"
    users = list(USERS_ALL)
    refused = subprocess.run(["bash", str(ZDIR / "make-service-configs.sh"), str(host), str(USERS), str(zdir),
                              *users], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "example password" in refused.stderr   # not without --test
    subprocess.run(["bash", str(ZDIR / "make-service-configs.sh"), "--test", str(host), str(USERS), str(zdir),
                    *users], check=True, capture_output=True, timeout=60)
    out = tmp_path / "acl.mcap"
    run = subprocess.run([sys.executable, "-m", "rig.cli", "trial", "--distributed", "--zenoh-config", str(zdir),
                          "--duration", "1.5", "--set", "settle_s=0.5", "--out", str(out), "--quiet"],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    log = read_messages(out)
    for topic in ("camera/boresight", "controller/velocity_cmd", "servo/motor", "servo/gyro", "target/setpoint",
                  "bench/truth"):
        assert log.count(topic) > 0, topic
    assert {st.service for st in log.messages["rig/status"]} >= {"camera", "servo", "target", "controller", "bench"}
    auth = subprocess.run([sys.executable, "-m", "rig.cli", "status", "--zenoh-config", str(zdir), "--timeout", "1"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert "authenticated as operator" in auth.stdout + auth.stderr


@pytest.mark.parametrize("user,password", [("camera", "wrong-password"), ("eve", "EXAMPLE-NOT-A-SECRET-eve")])
def test_bad_credentials_cannot_connect(rig, user, password):
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):  # refused in the handshake: zenoh.open fails at once
        rig(user, password=password)
    assert time.monotonic() - t0 < 10
