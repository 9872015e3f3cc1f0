"""A trial recorded in several files: ``trial.mcap``, then ``trial.seg2.mcap``, ``trial.seg3.mcap``...

A recorder that restarts in the middle of a trial (a crash, a kill) does not touch the file it
was writing (sealed as it stands); it continues the trial in the next segment, with the same trial
metadata and a ``segment`` record saying which one it is. Every reading tool takes the first
segment's name for the whole trial (:func:`segments_of`) and a folder's trials without their
later segments (:func:`trial_logs`).
"""

from __future__ import annotations

import re
from pathlib import Path

_SEGMENT = re.compile(r"^(?P<stem>.+)\.seg(?P<n>[0-9]+)\.mcap$")


def segment_path(first: Path, index: int) -> Path:
    """The name of segment ``index`` (1: the first, the trial's own name) of the trial ``first``."""
    first = Path(first)
    if index <= 1:
        return first
    stem = first.name[:-len(".mcap")] if first.name.endswith(".mcap") else first.name
    return first.with_name(f"{stem}.seg{index}.mcap")


def first_segment(path: Path) -> Path | None:
    """The first file of the trial that ``path`` is a later segment of (None: it is no later segment)."""
    m = _SEGMENT.match(Path(path).name)
    return Path(path).with_name(m["stem"] + ".mcap") if m else None


def is_segment(path: Path) -> bool:
    """A later segment of a trial whose first file is there (an orphan counts as a trial of its own)."""
    first = first_segment(path)
    return first is not None and first.is_file()


def segments_of(first: Path) -> list[Path]:
    """Every segment of the trial whose first file is ``first``, in order (``first`` alone when it
    was recorded in one piece). A missing segment ends the chain."""
    out = [Path(first)]
    while True:
        nxt = segment_path(first, len(out) + 1)
        if not nxt.is_file():
            return out
        out.append(nxt)


def trial_logs(folder: Path) -> list[Path]:
    """The trials of a folder: every ``*.mcap`` but the later segments of a trial."""
    return sorted(p for p in Path(folder).glob("*.mcap") if not is_segment(p))
