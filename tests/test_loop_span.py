"""The lifted spans of the velocity loop (rig.nodes.loop_span, rig.runners.scheduler): in-process,
the bench and the servo run whole spans as one matrix product, with the controller stepped ahead
of them. They give the messages the nodes stepped one by one give, in the same order, the
samples to the last bits (their sums run in another order), and the same ETF to 0.001 dB; where
a limit acts inside a span the span is not taken (each case below makes sure its event happens)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from google.protobuf.json_format import MessageToDict

from rig.core import messages as m
from rig.core.topics import BY_NAME
from rig.nodes.graph import in_process_nodes
from rig.runners.trial import prepare, run_trial
from tests.conftest import recorded_schedulers, trial_cfg

# case: (config overrides, a fault the trial must raise or None, whether spans must be refused)
CASES = {
    "default": ({}, None, False),
    "ideal camera, two frequencies": ({"bench": {"camera": {"backend": "ideal"}},
                                       "waveform": {"name": "sine", "params": {"amplitude": "1mrad", "freq": 2,
                                                                               "y_freq": 5}}}, None, False),
    "averaged exposure": ({"bench": {"exposure_s": 0.005}}, None, False),
    "a delay that is not a whole number of frames": ({"bench": {"frame_delay_s": 0.027}}, None, False),
    "the delay shortened mid-trial": ({"bench": {"frame_delay_s": 0.04, "frame_delay_steps": [[0.5, 0.006]]},
                                       "controller": {"delay_source": "stamp"}}, None, False),
    "drive clamped by the servo": ({"servo": {"drive_limit": 0.0005}}, "servo.drive_limited", True),
    "target leaves the field of view": ({"waveform": {"name": "sine", "params": {"amplitude": "9mrad", "freq": 1}}},
                                        "controller.target_lost", True),
    "sp controller": ({"controller": {"kind": "sp"}}, None, False),
    "sp + trajectory prediction": ({"controller": {"kind": "sp_tp"}}, None, False),
    "sp + velocity feedforward": ({"controller": {"kind": "sp_vff"}}, None, False),
    "prediction held for a frame": ({"controller": {"kalman": {"propagate": "frame"}}}, None, False),
    "delay from the frames' stamps": ({"controller": {"delay_source": "stamp"}}, None, False),
    "jittered frames, delay from their stamps": ({"bench": {"frame_jitter_s": 0.001},
                                                  "controller": {"delay_source": "stamp"}}, None, False),
    "dual loop": ({"controller": {"kind": "dual"}}, None, False),
}
REL = 1e-9          # of a signal's largest magnitude in the trial


def _run(over: dict, spans: bool, monkeypatch, duration_s: float = 1.2):
    made = recorded_schedulers(monkeypatch)
    res = run_trial(prepare(trial_cfg(duration_s=duration_s, settle_s=0.2, seed=3, **over)), keep_payloads=True,
                    spans=spans)
    return res, made[0]


def _scales(payloads) -> dict[tuple[str, str], float]:
    """The largest magnitude of every float field of every topic over a trial."""
    scale: dict[tuple[str, str], float] = {}

    def walk(topic, d, key):
        if isinstance(d, dict):
            for k, v in d.items():
                walk(topic, v, f"{key}.{k}")
        elif isinstance(d, list) and d and isinstance(d[0], float):
            scale[topic, key] = max(scale.get((topic, key), 0.0), float(np.nanmax(np.abs(d))))
        elif isinstance(d, float) and math.isfinite(d):
            scale[topic, key] = max(scale.get((topic, key), 0.0), abs(d))

    for topic, _, data in payloads:
        walk(topic, MessageToDict(m.decode(BY_NAME[topic].cls, data)), "")
    return scale


def _close(a, b, topic: str, key: str, scale: dict) -> None:
    """Two decoded messages (as dicts) equal, their floats to REL of the field's magnitude."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), f"{topic}{key}"
        for k in a:
            _close(a[k], b[k], topic, f"{key}.{k}", scale)
    elif isinstance(a, list) and a and isinstance(a[0], float):
        assert len(a) == len(b), f"{topic}{key}"
        assert np.allclose(a, b, rtol=0, atol=REL * scale[topic, key], equal_nan=True), f"{topic}{key}"
    elif isinstance(a, list):
        assert len(a) == len(b), f"{topic}{key}"
        for x, y in zip(a, b):
            _close(x, y, topic, key, scale)
    elif isinstance(a, float) and isinstance(b, float):
        assert a == b or (math.isnan(a) and math.isnan(b)) or abs(a - b) <= REL * scale[topic, key], f"{topic}{key}"
    else:
        assert a == b, f"{topic}{key}: {a!r} != {b!r}"


@pytest.mark.parametrize("case", list(CASES))
def test_lifted_spans_give_the_messages_of_the_ticks_stepped_one_by_one(case, monkeypatch):
    over, fault, refused = CASES[case]
    res, sched = _run(over, True, monkeypatch)
    ref, ref_sched = _run(over, False, monkeypatch)
    assert ref_sched.span_ticks == 0 and sched.span_ticks > 0, "it ran in spans, the reference not"
    assert (sched.spans_refused > 0) == refused
    if fault is not None:
        assert res.faults.get(fault), f"{case}: no {fault} among {res.faults}"
    assert res.faults == ref.faults
    assert [p[:2] for p in res.payloads] == [p[:2] for p in ref.payloads], "the same messages in the same order"
    scale = _scales(ref.payloads)
    for (topic, t_ns, a), (_, _, b) in zip(res.payloads, ref.payloads):
        if a != b:
            cls = BY_NAME[topic].cls
            _close(MessageToDict(m.decode(cls, a)), MessageToDict(m.decode(cls, b)), topic, "", scale)
    for axis in ("x", "y"):
        got, want = res.metrics.axes[axis], ref.metrics.axes[axis]
        assert abs(got.rms - want.rms) <= 1e-6 * want.rms
        if want.etf_db is not None:
            assert abs(got.etf_db - want.etf_db) < 0.001


def test_an_ordinary_trial_runs_almost_all_its_ticks_in_spans(monkeypatch):
    _, sched = _run({}, True, monkeypatch)
    # All but the frame instant of each 20 ms (a target-mirror block, a frame delivered).
    assert sched.span_ticks >= 0.95 * 1.2 * 5000
    assert sched.spans_refused == 0


def test_the_blend_controller_is_not_stepped_ahead_and_spans_between_its_ticks_would_not_pay(monkeypatch):
    res, sched = _run({"controller": {"kind": "blend"}}, True, monkeypatch, duration_s=0.5)
    ref, _ = _run({"controller": {"kind": "blend"}}, False, monkeypatch, duration_s=0.5)
    assert sched.span_ticks == 0 and sched.fused_ticks > 0
    assert res.payloads == ref.payloads


def test_a_noisy_gyro_steps_tick_by_tick_the_map_does_not_model_it(monkeypatch):
    _, sched = _run({"bench": {"gyro_noise": 1e-4}}, True, monkeypatch, duration_s=0.3)
    assert sched._fused.kernel is None and sched.span_ticks == 0 and sched.fused_ticks > 0


def test_a_refused_span_undoes_the_controllers_steps_ahead(monkeypatch):
    """Where a span is refused, the controller's steps taken ahead are undone: its commands are
    then exactly those of the reference (the controller hears nothing of the loop between frames)."""
    over = CASES["drive clamped by the servo"][0]
    res, _ = _run(over, True, monkeypatch)
    ref, _ = _run(over, False, monkeypatch)
    seqs = [m.decode(m.VelocityCommand, d).header.seq for t, _, d in res.payloads if t == "controller/velocity_cmd"]
    assert seqs == list(range(len(seqs)))
    assert len(seqs) == sum(t == "controller/velocity_cmd" for t, _, _ in ref.payloads)


@pytest.mark.parametrize("kind", ["dual", "sp", "sp_tp", "sp_vff", "dccc"])
def test_the_controllers_ticks_ahead_are_its_steps_one_by_one(kind, monkeypatch):
    """ControllerAhead from a tracking controller's state: the commands and telemetry of 19 ticks
    are those its steps give, to the last bits, and so is the state it leaves."""
    import copy

    from rig.nodes.loop_span import ControllerAhead

    made = recorded_schedulers(monkeypatch)
    run_trial(prepare(trial_cfg(duration_s=0.515, seed=3, controller={"kind": kind})), spans=False)
    ctrl = next(s.node for s in made[0]._slots if s.node.name == "controller")
    assert ctrl.have_frame and not ctrl.stale
    times = [made[0].t_ns + k * ctrl.period_ns for k in range(19)]
    stepped = copy.deepcopy(ctrl)
    lifted = ControllerAhead(ctrl)
    assert lifted.ahead(times) is None            # a map is made the second time its key comes
    ahead = lifted.ahead(times)
    assert ahead is not None
    inbox = {t: [] for t in stepped.subscriptions}
    for t_ns, outs in zip(times, ahead):
        want = stepped.step(t_ns, inbox)
        assert [o.topic for o in outs] == [o.topic for o in want]
        for got, ref in zip(outs, want):
            g, r = MessageToDict(got.msg), MessageToDict(ref.msg)
            _close(g, r, got.topic, "", {(got.topic, k): 1e-3 for k in _keys(r)})
    for a in range(2):
        assert np.allclose(ctrl.hist[a], stepped.hist[a], rtol=1e-12, atol=1e-18)
    assert ctrl.seq == stepped.seq and ctrl.telemetry.seq == stepped.telemetry.seq


def _keys(d, key=""):
    if isinstance(d, dict):
        return [k for name, v in d.items() for k in _keys(v, f"{key}.{name}")]
    return [key]


def test_the_controllers_span_state_puts_back_what_its_steps_changed():
    nodes = {n.name: n for n in in_process_nodes(prepare(trial_cfg(duration_s=1.0)).design)}
    ctrl = nodes["controller"]
    inbox = {t: [] for t in ctrl.subscriptions}
    for k in range(30):            # a command history first
        ctrl.step(k * 1_000_000, inbox)
    saved = ctrl.span_state()
    first = [ctrl.step((30 + k) * 1_000_000, inbox) for k in range(25)]
    ctrl.restore_span_state(saved)
    again = [ctrl.step((30 + k) * 1_000_000, inbox) for k in range(25)]
    encode = [[(o.topic, o.msg.SerializeToString()) for o in outs] for outs in first]
    assert encode == [[(o.topic, o.msg.SerializeToString()) for o in outs] for outs in again]


def test_a_block_extended_at_once_is_the_block_added_sample_by_sample():
    rows = [(float(k), -float(k), 0.5 * k, 1.0, 2.0, 3.0) for k in range(23)]
    one, many = (m.BlockBuilder(m.BenchTruthBlock, "bench", 200_000, 5) for _ in range(2))
    singly = [(k, b) for k, r in enumerate(rows) if (b := one.add(1_000_000 + k * 200_000, *r)) is not None]
    together = many.extend(1_000_000, rows[:7]) + [(k + 7, b) for k, b in many.extend(2_400_000, rows[7:])]
    assert [(k, b.SerializeToString()) for k, b in singly] == [(k, b.SerializeToString()) for k, b in together]
    assert one.flush().SerializeToString() == many.flush().SerializeToString()
    # Off the grid (the producer skipped ahead): the open block closes first, as add() does.
    one.add(0, *rows[0]), many.add(0, *rows[0])
    assert [b.SerializeToString() for _, b in many.extend(5_000_000, rows[:6])] == [
        b.SerializeToString() for k, r in enumerate(rows[:6]) if (b := one.add(5_000_000 + k * 200_000, *r))]


def test_the_delivery_horizon_holds_a_frame_that_a_shorter_delay_step_brings_forward():
    """What spans (and the distributed rig's frame barrier) rely on: no frame not yet exposed at
    t is delivered before the bench's horizon, also where a delay step shortens the delay."""
    from rig.nodes.bench import Bench

    cfg = trial_cfg(bench={"frame_delay_s": 0.04, "frame_delay_steps": [[0.5, 0.006]]})
    bench = Bench(cfg.bench, cfg.log, np.random.default_rng(0))
    frame = bench.frame_ns
    for t_ns in range(0, 1_000_000_000, 3_000_000):
        future = range((t_ns // frame + 1) * frame, 1_200_000_000, frame)
        assert bench.delivery_horizon(t_ns) == min(bench.delivery_of(f) for f in future), t_ns
    # Frame 25 (0.50 s) comes with the 6 ms delay, before frame 24 (0.48 s, 40 ms): at 0.47 s the
    # horizon is frame 25's delivery, not frame 24's.
    assert bench.delivery_of(500_000_000) == 506_000_000 < bench.delivery_of(480_000_000) == 520_000_000
    assert bench.delivery_horizon(470_000_000) == 506_000_000
