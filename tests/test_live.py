"""The live view, through a WebSocket client as Foxglove speaks it (subprotocol foxglove.sdk.v1):
`rig trial --live` serves an in-process trial while it runs; `rig live` forwards a rig's Zenoh
traffic. The client subscribes to every advertised channel and decodes the binary message frames
(opcode 1, subscription id, log time, payload) with the rig's own schema.

Waits are bounded (a test that fails ends), but nothing here depends on how fast the machine is:
`--live-wait` holds the trial until the client has subscribed, and the Zenoh side publishes until
the client has what it checks for.
"""

from __future__ import annotations

import asyncio
import json
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict

import pytest

websockets = pytest.importorskip("websockets")

from rig.core import messages as m  # noqa: E402

SUBPROTOCOL = "foxglove.sdk.v1"
BOUND_S = 300.0          # failure bound of every wait: far above a loaded machine's worst


def live_url(proc: subprocess.Popen) -> str:
    """The ws:// address the process prints on stderr (it chose a free port: --live-port 0)."""
    deadline = time.monotonic() + BOUND_S
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        found = re.search(r"ws://[\d.]+:\d+", line)
        if found:
            return found.group(0)
    proc.kill()
    raise AssertionError(f"no live view address printed: {proc.stderr.read()}")


async def watch(url: str, enough, limit: int = 200_000) -> tuple[dict, dict]:
    """Subscribe to every channel; collect decoded messages by topic until ``enough(msgs)`` or the
    server goes away. Returns ({topic: [(log_time, msg)]}, {"time": [broadcast times]})."""
    msgs: dict[str, list] = defaultdict(list)
    extra: dict[str, list] = {"time": []}
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channels: dict[int, dict] = {}
        subscribed: dict[int, dict] = {}
        seen_info = False
        for _ in range(limit):
            try:
                frame = await asyncio.wait_for(ws.recv(), BOUND_S)
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                doc = json.loads(frame)
                if doc["op"] == "serverInfo":
                    seen_info = True
                elif doc["op"] == "advertise":
                    new = [c for c in doc["channels"] if c["id"] not in channels]
                    channels.update({c["id"]: c for c in new})
                    subs = [{"id": 1000 + c["id"], "channelId": c["id"]} for c in new]
                    subscribed.update({1000 + c["id"]: c for c in new})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if frame[0] == 1:                       # message data
                _, sub_id, log_time = struct.unpack_from("<BIQ", frame)
                ch = subscribed[sub_id]
                assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
                msgs[ch["topic"]].append((log_time, m.decode(ch["schemaName"], frame[13:])))
                if enough(msgs):
                    break
            elif frame[0] == 2:                     # time (the server's clock: the trial's)
                extra["time"].append(struct.unpack_from("<Q", frame, 1)[0])
        assert seen_info
    return msgs, extra


def test_rig_trial_live_serves_frames_and_scalar_channels_while_the_trial_runs(tmp_path):
    started = time.time_ns()
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "trial", "--live", "--live-port", "0", "--live-wait",
                             "--live-speed", "4", "--duration", "4", "--out", str(tmp_path / "t.mcap"), "--quiet",
                             "--frame-crop", "0"],         # whole frames logged: the live view crops them
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        url = live_url(proc)
        assert url.startswith("ws://127.0.0.1:")            # loopback by default

        def enough(msgs) -> bool:
            return len(msgs["/camera/frame"]) >= 20 and len(msgs["/plot/true_error"]) >= 1000   # 2 s of 4

        msgs, extra = asyncio.run(watch(url, enough))
        assert proc.wait(timeout=BOUND_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    frames = [f for _, f in msgs["/camera/frame"]]
    assert len(frames) >= 20
    f = frames[-1]
    assert (f.width, f.height, f.encoding, f.sensor_width) == (128, 128, "mono8", 640)   # crops around the spot
    assert len(f.data) == 128 * 128 and 0 < f.roi_x < 640 - 128
    errors = msgs["/plot/true_error"]
    assert len(errors) >= 1000
    stamps = [e.header.stamp_ns for _, e in errors]
    assert stamps == sorted(stamps) and stamps[1] - stamps[0] == 2_000_000
    assert max(abs(e.x) for _, e in errors) > 1e-5
    # Log times: the simulated time anchored at the trial's real start; the server's clock follows.
    offset = errors[0][0] - errors[0][1].header.stamp_ns
    assert started <= offset <= time.time_ns()
    assert all(t - e.header.stamp_ns == offset for t, e in errors)
    assert extra["time"] and extra["time"] == sorted(extra["time"]) and extra["time"][-1] >= offset
    assert len(msgs["/camera/boresight"]) >= 20


def _free_port_block(n: int) -> int:
    """A base port with ``n`` free consecutive loopback ports (checked by binding each)."""
    for base in range(21000, 60000, 97):
        socks = []
        try:
            for i in range(n):
                s = socket.socket()
                s.bind(("127.0.0.1", base + i))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


def test_rig_live_forwards_a_rigs_zenoh_traffic_with_plot_channels(tmp_path):
    from rig.core.topics import key
    from rig.hosts.session import endpoint, make_config, open_session
    from rig.runners.trial import prepare, run_trial
    from tests.conftest import trial_cfg

    payloads = run_trial(prepare(trial_cfg(duration_s=1.0, settle_s=0.2, log={"frame_crop": 0})),
                         keep_payloads=True).payloads
    base = _free_port_block(6)
    # The test plays the rig: one peer on the bench's endpoint of the loopback port plan.
    session = open_session(make_config(None, listen=[endpoint("bench", base)], connect=[]))
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "live", "--set", f"services.base_port={base}",
                             "--live-port", "0", "--duration", str(BOUND_S)], stderr=subprocess.PIPE, text=True)
    stop = threading.Event()

    def publish() -> None:
        pubs = {}
        for _ in range(200):                            # bounded: 200 replays of a 1 s trial at most
            for topic, _, data in payloads:
                if stop.is_set():
                    return
                pub = pubs.get(topic) or pubs.setdefault(topic, session.declare_publisher(key("sim", topic)))
                pub.put(data)
                time.sleep(0.0001)

    try:
        url = live_url(proc)
        player = threading.Thread(target=publish, daemon=True)
        player.start()

        def enough(msgs) -> bool:
            return len(msgs["/plot/true_error"]) >= 500 and len(msgs["/camera/frame"]) >= 5

        msgs, _ = asyncio.run(watch(url, enough))
    finally:
        stop.set()
        proc.terminate()
        proc.wait(timeout=BOUND_S)
        session.close()
    frames = [f for _, f in msgs["/camera/frame"]]
    assert frames and all((f.width, f.height) == (128, 128) for f in frames)
    errors = msgs["/plot/true_error"]
    assert len(errors) >= 500
    # On the rig's clock: log time = the header stamp (a virtual bench's time in lockstep).
    assert all(t == e.header.stamp_ns for t, e in errors)
