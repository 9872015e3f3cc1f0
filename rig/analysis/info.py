"""``rig info FILE.mcap``: what a trial log holds, at a glance (like ``mcap info`` / ``ros2 bag info``).

From the file's summary section (channels, schemas, message counts, time span, compression) and
its metadata (trial config, provenance), plus one pass over the small topics for the
integrity figures: dropped messages (header sequence gaps per topic and source), faults (final
count per source and code) and whether the TRIAL_STOP event is there. The verdict is the one the
TRIAL_STOP event states (in-process and distributed trials both put it there); a log without one
says it is unknown. A damaged file (no summary, truncated) is described as far as it reads, with a
one-line warning; nothing here raises on one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from rig.analysis.analyze import fault_counts, sequence_gaps
from rig.analysis.effects import verdict_of_event
from rig.core import messages as m
from rig.core.topics import CAMERA_FRAME, EVENTS, PLOT
from rig.logs.mcap import TIME_METADATA, read_messages

# Not decoded for the integrity pass: big (frames) or derived from blocks that are (plot/*).
_SKIP = {CAMERA_FRAME.name} | {t.name for t in PLOT}


@dataclass
class ChannelInfo:
    topic: str
    schema: str
    messages: int


@dataclass
class LogInfo:
    path: Path
    size: int
    channels: list[ChannelInfo] = field(default_factory=list)
    start_ns: int | None = None          # log times
    end_ns: int | None = None
    compression: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)
    complete: bool = False
    stop: dict | None = None             # the last TRIAL_STOP event's verdict JSON ({} before verdicts)
    warning: str | None = None

    @property
    def messages(self) -> int:
        return sum(c.messages for c in self.channels)

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9


def log_info(path: str | Path) -> LogInfo:
    """Describe the log at ``path`` (raises OSError only if it cannot be opened at all)."""
    path = Path(path)
    info = LogInfo(path, path.stat().st_size)
    summary = log_summary(path)
    log = read_messages(path, topics=None if summary is None else _small_topics(summary), derived=True)
    info.metadata = log.metadata
    info.warning = log.warning
    if summary is not None:
        stats = summary.statistics
        counts = stats.channel_message_counts if stats else {}
        for cid, ch in sorted(summary.channels.items(), key=lambda kv: kv[1].topic):
            sch = summary.schemas.get(ch.schema_id)
            info.channels.append(ChannelInfo(ch.topic, sch.name if sch else "", counts.get(cid, 0)))
        if stats and stats.message_count:
            info.start_ns, info.end_ns = stats.message_start_time, stats.message_end_time
        info.compression = ", ".join(sorted({c.compression or "none" for c in summary.chunk_indexes})) or "none"
        info.attachments = len(summary.attachment_indexes)
    else:
        # No summary: count what the stream held (times on the log's own clock, shifted back).
        off = log.log_time_offset_ns
        for topic, msgs in sorted(log.messages.items()):
            info.channels.append(ChannelInfo("/" + topic, log.schemas.get(topic, ""), len(msgs)))
        times = [t for ts in log.log_times.values() for t in ts]
        if times:
            info.start_ns, info.end_ns = min(times) + off, max(times) + off
    info.dropped, _ = sequence_gaps(log)
    info.faults = fault_counts(log)
    stops = [e for e in log.messages.get(EVENTS.name, []) if e.kind == m.EventKind.TRIAL_STOP]
    info.complete = bool(stops)
    info.stop = verdict_of_event(stops[-1]) if stops else None
    return info


def log_summary(path: str | Path):
    """The MCAP summary section of ``path`` (channels, statistics), or None for a damaged file."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            return make_reader(fh).get_summary()
    except Exception:  # noqa: BLE001 - any damage: fall back to the streaming reader
        return None


def _small_topics(summary) -> set[str]:
    return {ch.topic.lstrip("/") for ch in summary.channels.values()} - _SKIP


# ----------------------------------------------------------------------------- text

def _size(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return str(n)


def _utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def _trial_line(md: dict[str, str]) -> str:
    cfg = _json(md.get("config_json")) or {}
    wf = _json(md.get("waveform_json")) or {}
    parts = [md.get("controller") or (cfg.get("controller") or {}).get("kind") or "?"]
    for ax, d in wf.items():
        desc = d.get("type", "?")
        if "freq" in d:
            desc += f" {float(d['freq']):g} Hz"
        if "amplitude" in d:
            desc += f" {float(d['amplitude']) * 1e3:g} mrad"
        parts.append(f"{ax}: {desc}")
    if md.get("duration_s"):
        parts.append(f"{float(md['duration_s']):g} s")
    if "seed" in md:
        parts.append(f"seed {md['seed']}")
    if md.get("mode"):
        parts.append(md["mode"])
    camera = ((cfg.get("bench") or {}).get("camera") or {}).get("backend")
    if camera:
        parts.append(f"{camera} camera")
    log = cfg.get("log") or {}
    if log:
        crop = log.get("frame_crop")
        frames = "full frames" if not crop else f"{crop} px frame crops"
        if crop and log.get("full_frame_s"):
            frames += f" and a full frame every {log['full_frame_s']:g} s"
        if log.get("frame_decimation", 1) != 1:
            frames += f" (every {log['frame_decimation']}th)"
        parts.append("no frames" if log.get("frames") == "none" else frames)
    return ", ".join(parts)


def _json(text):
    try:
        return json.loads(text) if text else None
    except ValueError:
        return None


def verdict_text(info: LogInfo) -> str:
    """``<verdict>: <reason>`` as the TRIAL_STOP event states it (rig.runners.verdict,
    rig.hosts.distributed), or why there is none."""
    stated = info.stop
    if stated and stated.get("verdict"):
        reason = str(stated.get("reason") or "")
        text = str(stated["verdict"]) + (f": {reason}" if reason else "")
        rode = _json(stated.get("faults")) if isinstance(stated.get("faults"), str) else stated.get("faults")
        if isinstance(rode, list) and rode and stated["verdict"] != "aborted":
            text += f" (rode through {len(rode)} fault(s))"
        return text
    if info.complete:                       # a TRIAL_STOP from before verdicts: the trial ran to its end
        return "completed (its TRIAL_STOP event states no verdict: a log from before verdicts)"
    return "unknown (no TRIAL_STOP event: the trial did not finish, e.g. it was killed)"


def format_info(info: LogInfo) -> str:
    md = info.metadata
    lines = [f"file:       {info.path} ({_size(info.size)})"]
    trial = md.get("trial")
    lines.append(f"trial:      {_trial_line(trial) if trial else '(no trial metadata)'}")
    prov = md.get("provenance")
    if prov:
        lines.append(f"software:   {prov.get('package', 'pts-rig')} {prov.get('version', '?')}, git "
                     f"{prov.get('git_revision', '?')}, python {prov.get('python', '?')}")
    design = md.get("design")
    if design and design.get("cp"):
        lines.append(f"design:     C_p {float(design['cp']):.4g}"
                     + (f", T {float(design['ff_T_s']) * 1e3:.4g} ms" if design.get("ff_T_s") else "")
                     + (f", loop spectral radius {float(design['loop_spectral_radius']):.4f}"
                        if design.get("loop_spectral_radius") else ""))
    lines.append(f"verdict:    {verdict_text(info)}")
    lines.append(f"finished:   {'yes (TRIAL_STOP event)' if info.complete else 'NO (no TRIAL_STOP event)'}")
    if info.start_ns is not None:
        anchored = TIME_METADATA in md
        start = _utc(info.start_ns) if info.start_ns > 10**17 else f"t = {info.start_ns * 1e-9:.3f} s"
        lines.append(f"start:      {start}" + (" (simulated time in the headers)" if anchored else ""))
    lines.append(f"duration:   {info.duration_s:.3f} s")
    lines.append(f"messages:   {info.messages} in {len(info.channels)} channels"
                 + (f", chunks {info.compression}" if info.compression else "")
                 + (f", {info.attachments} attachments" if info.attachments else ""))
    rec = md.get("recorder")
    missing = _json(rec.get("missing")) if rec else None
    drops = sum(info.dropped.values())
    lines.append(f"dropped:    {drops}" + (f" ({', '.join(f'{k}={v}' for k, v in sorted(info.dropped.items()))})"
                                           if drops else "")
                 + (f"; recorder counted {missing} missing" if missing else ""))
    nf = sum(info.faults.values())
    lines.append(f"faults:     {nf}" + (f" ({', '.join(f'{k}={v}' for k, v in sorted(info.faults.items()))})"
                                        if nf else ""))
    if info.channels:
        lines.append("channels:")
        width = max(len(c.topic) for c in info.channels)
        swidth = max(len(c.schema) for c in info.channels)
        dur = info.duration_s
        for c in info.channels:
            rate = f"{c.messages / dur:9.1f} Hz" if dur > 0 and c.messages > 1 else f"{'':>12}"
            lines.append(f"  {c.topic:<{width}}  {c.schema:<{swidth}}  {c.messages:8d} msgs {rate}")
    others = sorted(set(md) - {"trial", "provenance", "design", "verdict"})
    if others:
        lines.append("metadata:   " + ", ".join(others))
    return "\n".join(lines)
