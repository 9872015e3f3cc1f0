"""CLI commands around logs and viewers.

    rig info FILE.mcap...    what a trial log holds: config, verdict, duration, channels, drops, faults
    rig schema --out DIR     the message schema as .proto files
    rig live                 watch a running distributed rig in Foxglove (Zenoh -> WebSocket)
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from rig.core.config import ConfigError


def cmd_info(args: argparse.Namespace) -> int:
    from rig.analysis.info import format_info, log_info
    from rig.cli.common import existing_log

    status = 0
    for i, item in enumerate(args.files):
        p = existing_log(item)
        info = log_info(p)
        if info.warning and info.channels:
            print(f"rig: warning: {info.warning}", file=sys.stderr)
        if not info.channels:
            print(f"rig: error: {p}: nothing readable in this file (not an MCAP, or damaged before its first "
                  "record)", file=sys.stderr)
            status = 1
            continue
        if i:
            print()
        print(format_info(info))
    return status


def cmd_schema(args: argparse.Namespace) -> int:
    from rig.core.protofiles import write_proto_files

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} exists and is not a directory")
    for p in write_proto_files(out):
        print(p)
    return 0


def cmd_live(args: argparse.Namespace) -> int:
    from rig.cli.common import check_live_options
    from rig.cli.services import _cfg
    from rig.hosts.live import forward
    from rig.hosts.session import client_config, open_session
    from rig.logs.live import LiveView

    cfg = _cfg(args)
    rig_id = args.rig or cfg.rig_id
    check_live_options(args)
    if args.duration is not None and args.duration <= 0:
        raise ConfigError("--duration must be > 0")
    session = open_session(client_config(args.zenoh_config, cfg.services.base_port))
    stop = threading.Event()

    def terminate(signum, frame):  # noqa: ARG001 - SIGTERM (rig up stopping) ends it like Ctrl-C
        stop.set()
    signal.signal(signal.SIGTERM, terminate)
    try:
        with LiveView(args.live_host, args.live_port, speed=None, frame_crop=args.live_crop,
                      name=f"pts-rig {rig_id}") as live:
            print(f"live view of rig {rig_id!r}: {live.url} (Foxglove: open connection, Foxglove WebSocket; "
                  f"layout deploy/foxglove/pts-rig.json)", file=sys.stderr, flush=True)
            try:
                st = forward(session, rig_id, live, stop, cfg.log.plot_rate_hz, max_s=args.duration)
            except KeyboardInterrupt:
                st = None
    finally:
        session.close()
    if st is not None:
        print(f"rig live: {st.forwarded} messages forwarded"
              + (f", {st.undecodable} undecodable" if st.undecodable else ""), file=sys.stderr)
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="what a trial log holds: config, verdict, duration, channels, drops, faults",
                       description="Summarise MCAP trial logs like `mcap info`: the trial's config, software, "
                                   "verdict (completed, or aborted with the reason, as the TRIAL_STOP event "
                                   "states it; unknown for a trial that did not finish), duration, every channel "
                                   "with its schema, count and rate, dropped messages (header sequence gaps), "
                                   "faults and size. A damaged file is described as far as it reads, with a warning.",
                       epilog="Exit status: 0 described, whatever the trial's verdict (`rig trial` exits 3 for an "
                              "aborted trial; here the verdict line says it); 1 a file held nothing readable; "
                              "2 no such file.")
    p.add_argument("files", nargs="+", metavar="FILE.mcap")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("schema", help="write the message schema as .proto files",
                       description="Write the rig's message schema (the bytes on the wire and in the logs) as "
                                   ".proto files, for decoders in other languages: DIR/rig/messages.proto and "
                                   "DIR/foxglove/RawImage.proto (google/protobuf/timestamp.proto comes with protoc).")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (made if missing)")
    p.set_defaults(func=cmd_schema)

    from rig.cli.common import add_live_options
    from rig.cli.services import _common

    p = sub.add_parser("live", help="watch a running distributed rig in Foxglove (Zenoh client -> WebSocket)",
                       description="Subscribe to a running rig's keys over Zenoh (a client of its services, "
                                   "explicit endpoints) and serve the messages to Foxglove over WebSocket: frames "
                                   "(cropped), boresight, true error, angles, prediction, drive, faults, on the "
                                   "rig's clock (the virtual bench's time in lockstep). `rig up --live` starts it "
                                   "beside the services.")
    _common(p)
    add_live_options(p)
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    p.set_defaults(func=cmd_live)
