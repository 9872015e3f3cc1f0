"""What every ``rig`` command shares: progress bars (tqdm) and option parsing helpers."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


from rig.core.config import ConfigError


class Bar:
    """The one progress bar of the CLI (campaign, trial, replay): tqdm on stderr, drawn only when
    stderr is a terminal (tqdm's ``disable=None``), so logs and pipes stay clean."""

    def __init__(self, total: float, unit: str, desc: str, fmt: str | None = None) -> None:
        from tqdm import tqdm   # here, not at import: it costs every `rig serve` start ~0.1-0.5 s otherwise

        # A terminal that reports no size (a bare pty, some CI consoles) would get no bar at all.
        try:
            sized = os.get_terminal_size(sys.stderr.fileno()).columns > 0
        except (OSError, ValueError, AttributeError):
            sized = False
        self._bar = tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, disable=None, leave=True,
                         bar_format=fmt, dynamic_ncols=sized, ncols=None if sized else 80, nrows=None if sized else 24)

    def to(self, done: float, note: str | None = None, total: float | None = None) -> None:
        """Move the bar to ``done`` (of total, which may be given or corrected here)."""
        if total is not None and total != self._bar.total:
            self._bar.total = total
        self._bar.update(done - self._bar.n)
        if note is not None:
            self._bar.set_postfix_str(note, refresh=False)

    def advance(self, amount: float, note: str | None = None) -> None:
        if note is not None:
            self._bar.set_postfix_str(note, refresh=False)
        self._bar.update(amount)

    def close(self) -> None:
        self._bar.close()


def simulated_progress(total_s: float):
    """A callback ``show(sim_s, total_s)`` for a trial's simulated time, and the bar to close."""
    bar = Bar(total_s, "s", "simulated", "{desc}: {n:.0f}/{total:g} s {bar} [{elapsed}<{remaining}]")

    def show(sim_s: float, _total_s: float) -> None:
        bar.to(min(sim_s, total_s))
    return show, bar


def parse_speed(text: str, option: str = "--speed") -> float | None:
    """``1``, ``10``, ``10x`` -> times real time; ``max`` or zero (``0``, ``0.0``) -> None (as
    fast as possible)."""
    t = text.strip().lower()
    if t == "max":
        return None
    why = f"{option} must be a number > 0 (times real time), or 'max' or 0 (as fast as it goes), got {text!r}"
    try:
        speed = float(t.rstrip("x"))
    except ValueError:
        raise ConfigError(why) from None
    if speed == 0:
        return None
    if not speed > 0 or speed == float("inf"):
        raise ConfigError(why)
    return speed


def check_rig_id(value: str, option: str = "--rig") -> str:
    """``value`` as a rig id, or one line: the rule is the config's own (``rig_id``, one Zenoh key
    segment), applied by building a config with it, so that it lives in one place. An id that is
    a wildcard ('*') would reach every rig's keys: another rig's servo, its e-stop."""
    from rig.core.config import load_config

    try:
        load_config(cli={"rig_id": value}, environ={})
    except ConfigError as exc:
        raise ConfigError(f"{option}: {exc}") from None
    return value


def check_timeout(value: float, option: str = "--timeout") -> float:
    """``value`` as a number of seconds to wait: > 0 and finite, or one line."""
    if not (value > 0 and value != float("inf")):
        raise ConfigError(f"{option} must be a finite number of seconds > 0, got {value:g}")
    return value


def add_live_options(p: argparse.ArgumentParser, when: str = "") -> None:
    """The options of the Foxglove WebSocket server (rig live, rig trial --live, rig up --live)."""
    p.add_argument("--live-host", default="127.0.0.1", metavar="ADDR",
                   help=f"{when}address the Foxglove WebSocket server listens on (default 127.0.0.1: this machine "
                        "only)")
    p.add_argument("--live-port", type=int, default=8765, metavar="N",
                   help=f"{when}its port (default 8765; 0: any free port, printed)")
    p.add_argument("--live-crop", type=int, default=128, metavar="N",
                   help=f"{when}frames served as NxN crops around the spot (default 128; 0: as published)")


def check_live_options(args: argparse.Namespace) -> None:
    if not 0 <= args.live_port <= 65535:
        raise ConfigError(f"--live-port must be 0..65535, got {args.live_port}")
    if args.live_crop < 0:
        raise ConfigError(f"--live-crop must be >= 0 (0: frames as published), got {args.live_crop}")


def writable_dir(path: Path) -> Path:
    """``path`` as an output folder, made if missing and checked by writing to it: a read-only
    or otherwise unwritable folder is one line before any work is done."""
    import tempfile

    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".rig-write-check-"):
            pass
    except OSError as exc:
        blocking = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), None)
        if blocking is not None:        # (mkdir says "File exists" of a file in the way)
            raise ConfigError(f"cannot write to {path}: {blocking} is a file, not a folder") from None
        raise ConfigError(f"cannot write to {path}: {exc.strerror}") from None
    return path


def existing_log(path: str | Path) -> Path:
    """``path`` as a trial log to read, checked in one line: there, and a file."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p} is a directory, not a trial log (give an .mcap file)")
    if not p.exists():
        raise ConfigError(f"no such file: {p}")
    if not p.is_file():
        raise ConfigError(f"{p} is not a regular file (a device, FIFO or socket): give an .mcap file")
    return p


def writable_file(path: Path, force: bool) -> Path:
    """``path`` as an output file, checked before any work is done (in one line): not a folder,
    not there already unless ``force``, in a folder this process can write to (made if missing)."""
    if path.is_dir():
        raise ConfigError(f"{path} is a directory (give a file name, e.g. {path / 'trial.mcap'})")
    if path.exists() and not force:
        raise ConfigError(f"{path} exists (use --force to overwrite)")
    if path.exists() and not path.is_file():
        raise ConfigError(f"{path} is not a regular file (a device, a FIFO or a socket): give a log file's name")
    writable_dir(path.parent)
    return path


def writable_later(path: Path, option: str) -> None:
    """``path`` can be written later (its folder, or the nearest one there, takes a file), checked
    without making anything: one line naming the path if not."""
    import tempfile

    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        if not folder.is_dir():
            raise NotADirectoryError(20, "Not a directory", str(folder))
        if path.exists() and not os.access(path, os.W_OK):
            raise PermissionError(13, "Permission denied", str(path))
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".rig-write-check-"):
            pass
    except OSError as exc:
        where = path if exc.filename == str(path) else folder
        raise ConfigError(f"{option} {path}: cannot write to {where}: {exc.strerror or exc}") from None
