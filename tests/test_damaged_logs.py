"""Damaged and wrong files through every reading tool: no traceback, and every loss named.

A bounded fuzz: 200 damaged copies of two real trial logs (truncations, bit flips, zeroed ranges,
combinations, files that are no MCAP at all), made from a fixed seed, each through ``rig analyze``,
``rig resim`` (closed and open loop), ``rig replay`` and, all in one folder with an intact trial,
``rig report``, by the CLI's own entry point. A tool may refuse a file (one line, exit 1 or 2); it
may never raise, and each warning it gives about a damaged log names how many messages were lost
(or that the number is unknown) and over which time span.
"""

from __future__ import annotations

import random
import re
import shutil

import pytest

import rig.runners.trial as trial_runner
from rig.cli.main import main
from rig.logs.mcap import McapRecorder, read_messages
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg

N_LOGS = 200
SEED = 20261216
# A loss as the tools name it: a count (or "an unknown number") and a span, or why nothing was read.
LOSS = re.compile(r"(\d+ messages? lost|an unknown number of messages lost|no messages lost|all of the log from there on "
                  r"is lost)")
SPAN = re.compile(r"(t = -?[\d.]+(-[\d.-]+)? s|log time -?[\d.]+|no messages lost|all of the log from there on)")
NOTHING = re.compile(r"not an MCAP file|nothing read|nothing readable|no such file|Is a directory")


def base_cfg(**over):
    return trial_cfg(duration_s=1.0, settle_s=0.25, seed=3, log={"frame_crop": 24},
                     bench={"camera": {"read_noise_sigma": 2.0}},
                     waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "2"}}, **over)


# The logs' log times start at the trial's wall-clock start, which changes every compressed
# chunk's bytes: pinned, so that the fuzz damages the same bytes on every machine and every run.
WALL_START_NS = 1_797_831_505_960_731_254


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    d = tmp_path_factory.mktemp("orig")
    out = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trial_runner.time, "time_ns", lambda: WALL_START_NS)
        for name, cfg in (("dccc", base_cfg()), ("sp", base_cfg(controller={"kind": "sp"}))):
            run_trial(prepare(cfg), d / f"{name}.mcap")
            out.append((d / f"{name}.mcap").read_bytes())
    return out


def damage(data: bytes, rng: random.Random, i: int) -> tuple[str, bytes]:
    """The ``i``-th damaged file: (what was done, its bytes)."""
    b = bytearray(data)
    n = len(b)
    kind = i % 8
    if kind == 0:
        cut = rng.choice([0, 3, 8, 9, 40, rng.randrange(n), rng.randrange(n), n - 1, n - 30])
        return f"truncated to {cut} of {n} bytes", bytes(b[:cut])
    if kind in (1, 2):
        flips = rng.choice([1, 5, 50, 200])
        for _ in range(flips):
            j = rng.randrange(n)
            b[j] ^= 1 << rng.randrange(8)
        return f"{flips} bit flips", bytes(b)
    if kind == 3:
        size = rng.choice([16, 512, 4096, 65536])
        a = rng.randrange(max(1, n - size))
        b[a:a + size] = bytes(len(b[a:a + size]))
        return f"{size} bytes zeroed at {a}", bytes(b)
    if kind == 4:
        a = rng.randrange(n)
        b[a:] = bytes(n - a)
        return f"zeroed from {a} to the end", bytes(b)
    if kind == 5:
        cut = rng.randrange(n // 4, n)
        for _ in range(20):
            j = rng.randrange(cut)
            b[j] ^= 1 << rng.randrange(8)
        return f"20 bit flips, truncated to {cut}", bytes(b[:cut])
    if kind == 6:
        a, size = rng.randrange(n), rng.randrange(1, 20000)
        junk = bytes(rng.randrange(256) for _ in range(min(size, n - a)))
        b[a:a + len(junk)] = junk
        return f"{len(junk)} random bytes at {a}", bytes(b)
    choices = [b"", b"hello, not a log\n" * 50, bytes(rng.randrange(256) for _ in range(5000)),
               b"\x89MCAP0\r\n" + bytes(rng.randrange(256) for _ in range(3000)), b"\x89PNG\r\n\x1a\n" + bytes(100),
               b"\x89MCAP0\r\n" + bytes(2000)]
    return "not an MCAP log", choices[i // 8 % len(choices)]


@pytest.fixture(scope="module")
def damaged(originals, tmp_path_factory):
    d = tmp_path_factory.mktemp("damaged")
    rng = random.Random(SEED)
    out = []
    for i in range(N_LOGS):
        what, data = damage(originals[i % 2], rng, i)
        p = d / f"d{i:03d}.mcap"
        p.write_bytes(data)
        out.append((p, what))
    return out


def run(capsys, argv) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:   # argparse; never expected here
        code = exc.code
    out = capsys.readouterr()
    return code, out.out + out.err


def check_names_the_loss(text: str, path, what: str) -> None:
    """Every line that warns about ``path`` names the loss (count and span), or why nothing was read."""
    lines = [ln for ln in text.splitlines() if "warning" in ln and ("damaged" in ln or "lost" in ln)]
    for ln in lines:
        for part in ln.split("; "):
            if re.search(r"\blost\b", part):      # (not a key such as lost_ramp_s in a message)
                assert SPAN.search(part), f"{path} ({what}): a loss without its span: {part!r}"
    if lines:
        assert any(LOSS.search(ln) or NOTHING.search(ln) for ln in lines), f"{path} ({what}): {lines!r}"


def test_the_reader_names_every_loss_and_never_raises(damaged):
    unnamed, warned = [], 0
    for p, what in damaged:
        log = read_messages(p)          # raising fails the test
        warned += log.warning is not None
        if log.warning is not None and not (LOSS.search(log.warning) or NOTHING.search(log.warning)):
            unnamed.append((p.name, what, log.warning))
    assert not unnamed, unnamed[:3]
    assert warned > N_LOGS * 0.8


def test_analyze_survives_every_damaged_log(damaged, capsys):
    for p, what in damaged:
        code, text = run(capsys, ["analyze", str(p)])
        assert "Traceback" not in text and code in (0, 1), f"{p.name} ({what}): exit {code}: {text[-500:]}"
        check_names_the_loss(text, p, what)


def test_resim_survives_every_damaged_log(damaged, capsys, tmp_path):
    """Every damaged log open loop; every fourth also closed loop (a short trial run each time:
    what is under test is reading the damaged original, which both do alike)."""
    for i, (p, what) in enumerate(damaged):
        code, text = run(capsys, ["resim", str(p), "--open-loop"])
        assert "Traceback" not in text and code in (0, 1, 2), f"{p.name} ({what}): open loop exit {code}: {text[-500:]}"
        check_names_the_loss(text, p, what)
        if i % 4:
            continue
        # The re-run itself is kept short: what is under test is reading the damaged original.
        code, text = run(capsys, ["resim", str(p), "--controller", "sp", "-o", str(tmp_path / "r.mcap"), "--force",
                                  "--set", "duration_s=0.2", "--set", "log.frames=none"])
        assert "Traceback" not in text and code in (0, 1, 2), f"{p.name} ({what}): closed loop exit {code}: {text[-500:]}"
        check_names_the_loss(text, p, what)
        if code != 0:
            assert text.strip().startswith("rig: error:") and text.strip().count("\n") == 0, text


@pytest.mark.zenoh
def test_replay_survives_every_damaged_log(damaged, capsys):
    """Every damaged log through the replay (one Zenoh session for all: what is under test is the
    reading), and every tenth through `rig replay` itself (a session each, as a user runs it)."""
    from rig.core.config import ConfigError
    from rig.hosts.replay import replay
    from rig.hosts.session import client_config, open_session
    from tests.test_distributed import free_base_port

    base = free_base_port()
    session = open_session(client_config(None, base))
    try:
        for p, what in damaged:
            try:
                res = replay(p, session, f"fuzz{base}", speed=None)
            except ConfigError as exc:          # refused in one line (the CLI's exit 2)
                text = f"rig: error: {exc}"
            else:
                text = f"rig: warning: {res.warning}" if res.warning else ""
            check_names_the_loss(text, p, what)
    finally:
        session.close()
    for p, what in damaged[::10]:
        code, text = run(capsys, ["replay", str(p), "--speed", "max", "--quiet", "--rig", f"fuzz{base}",
                                  "--set", f"services.base_port={base}"])
        assert "Traceback" not in text and code in (0, 2), f"{p.name} ({what}): exit {code}: {text[-500:]}"
        check_names_the_loss(text, p, what)


def test_report_renders_the_intact_trials_and_lists_the_damaged_ones(damaged, originals, tmp_path, capsys):
    d = tmp_path / "campaign"
    d.mkdir()
    (d / "intact.mcap").write_bytes(originals[0])
    for p, _ in damaged:
        shutil.copy(p, d / p.name)
    code, text = run(capsys, ["report", str(d), "-o", str(tmp_path / "report")])
    assert code == 0 and "Traceback" not in text, text[-2000:]
    html = (tmp_path / "report" / "index.html").read_text()
    assert "intact" in html and "Damaged logs" in html
    summary = [ln for ln in text.splitlines() if ln.startswith("report:")][0]
    n_damaged = int(re.search(r"(\d+) damaged", summary).group(1))
    assert n_damaged >= N_LOGS * 0.8, summary
    for p, what in damaged:
        check_names_the_loss("\n".join(ln for ln in text.splitlines() if p.stem in ln), p, what)


def test_a_log_whose_writes_fail_is_sealed_readable_and_says_where_it_ends(tmp_path):
    """A write refused by the system (here the file size limit, as ``ulimit -f``) stops the
    recorder at the next put; the file is a valid MCAP again (the library reads it through) and
    every message of its complete chunks is in it."""
    import resource

    from mcap.reader import make_reader

    from rig.core import messages as m
    from rig.logs.durable import RecordingError

    out = tmp_path / "s.mcap"
    rec = McapRecorder(out)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, hard))
    try:
        with pytest.raises(RecordingError) as err:
            for i in range(100_000):
                rec.put("servo/estop", m.TrialEvent(header=m.header(i * 1_000_000, i, "t"), text="x" * 50),
                        log_ns=i * 1_000_000)
            rec.close()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    rec.close()                                   # already reported: closing again is quiet
    assert "File too large" in str(err.value) and err.value.safe_messages > 0
    with open(out, "rb") as fh:
        n = sum(1 for _ in make_reader(fh).iter_messages())
    log = read_messages(out)
    assert n == log.count("servo/estop") == err.value.safe_messages
    assert [e.header.seq for e in log.messages["servo/estop"]] == list(range(n))
    assert "File too large" in log.warning and re.search(r"at least \d+ messages after log time [\d.]+ s were not "
                                                         r"written", log.warning), log.warning


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, end) of every top-level record of an intact MCAP, in file order."""
    import struct

    out, pos = [], 8
    while pos + 9 <= len(data) - 8:
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        out.append((pos, op, pos + 9 + length))
        pos += 9 + length
    return out


def test_a_damaged_metadata_record_costs_no_messages_and_the_lost_chunk_after_it_keeps_its_span(originals, tmp_path):
    """The fuzz's case d106 on one machine: a bit flip inside the trial's metadata record (its
    framing intact) and the first chunk damaged too. The metadata record is named, with no
    message lost; the chunk's loss is counted and has its span."""
    from mcap.opcode import Opcode

    data = bytearray(originals[0])
    recs = records(bytes(data))
    md = [r for r in recs if r[1] == Opcode.METADATA and r[2] - r[0] > 1000][0]    # the trial's config
    chunk = [r for r in recs if r[1] == Opcode.CHUNK][0]
    data[md[0] + 9 + 3] ^= 0x40          # its name's length, now past its end: the record does not parse
    data[chunk[2] - 100] ^= 0x01         # compressed bytes: the chunk's CRC fails
    p = tmp_path / "d.mcap"
    p.write_bytes(bytes(data))
    log = read_messages(p)
    parts = log.warning.split("; ")
    named = f"damaged metadata record at bytes {md[0]}-{md[2]}"
    assert any(named in x and "no messages lost" in x for x in parts), parts
    lost = [x for x in parts if re.search(r"\d+ messages? lost", x)]
    assert lost and all(SPAN.search(x) for x in lost), parts
    assert "trial" not in log.metadata


def test_a_lost_chunk_whose_index_is_damaged_is_counted_from_the_statistics(originals, tmp_path):
    """A chunk lost and one of its message indexes damaged: the indexes that survive undercount
    it, and the file's statistics give the rest to that chunk (not to an uncounted remainder)."""
    import io

    from mcap.opcode import Opcode
    from mcap.reader import make_reader

    data = bytearray(originals[0])
    recs = records(bytes(data))
    i = [k for k, r in enumerate(recs) if r[1] == Opcode.CHUNK][1]
    chunk, index = recs[i], recs[i + 1]
    assert index[1] == Opcode.MESSAGE_INDEX
    data[chunk[2] - 100] ^= 0x01
    data[index[0] + 9 + 2:index[0] + 9 + 6] = b"\xff\xff\xff\x7f"   # its records' length: past its end
    p = tmp_path / "d.mcap"
    p.write_bytes(bytes(data))
    log = read_messages(p)
    parts = log.warning.split("; ")
    assert any("damaged message index record" in x for x in parts), parts
    counted = sum(int(n) for n in re.findall(r"(\d+) messages? lost", log.warning))
    total = make_reader(io.BytesIO(originals[0])).get_summary().statistics.message_count
    assert counted + log.on_disk == total, (counted, log.on_disk, total, parts)
    assert not any("beyond those read" in x for x in parts), parts


def test_a_loss_whose_own_records_give_no_end_ends_where_the_next_loss_begins(originals, tmp_path):
    """A chunk lost with nothing of its own to date it by (its header's times impossible, its
    message indexes wiped), then the next chunk lost too: the first loss ends where the second,
    whose header is intact, begins (as it would end at the next intact chunk)."""
    import struct

    from mcap.opcode import Opcode

    data = bytearray(originals[0])
    recs = records(bytes(data))
    chunks = [k for k, r in enumerate(recs) if r[1] == Opcode.CHUNK]
    first, second = recs[chunks[1]], recs[chunks[2]]
    struct.pack_into("<Q", data, first[0] + 9, 2 ** 64 - 1)      # message_start_time after its end
    data[first[2] - 100] ^= 0x01                                  # and its CRC fails
    indexes_end = recs[chunks[1] + 1:chunks[2]][-1][2]
    data[first[2]:indexes_end] = bytes(indexes_end - first[2])     # its message indexes wiped
    data[second[2] - 100] ^= 0x01
    second_start = struct.unpack_from("<Q", data, second[0] + 9)[0]
    p = tmp_path / "d.mcap"
    p.write_bytes(bytes(data))
    log = read_messages(p)
    origin = log.origin_ns + log.log_time_offset_ns
    parts = log.warning.split("; ")
    lost_first = [x for x in parts if f"chunk at byte {first[0]}" in x]
    assert lost_first and f"-{(second_start - origin) * 1e-9:.3f} s" in lost_first[0], parts
