"""Campaigns: a matrix of trials from a TOML file, run on the virtual rig, indexed and checked.

A campaign file (see ``rig/campaigns/example.toml`` for every key, ``paper.toml`` for Section VI)::

    [campaign]
    name = "paper"                      # default: the file's stem; the output dir is campaign-<name>/

    [base]                              # a trial-config fragment (TrialConfig keys) for every trial
    settle_s = 1.0
    bench.camera.backend = "ideal"

    [[group]]                           # each group is a product controllers x waveforms x variants x vary x seeds
    name = "etf"
    controllers = ["sp", "dccc"]
    waveforms = [{name = "sine", amplitude = "1mrad", freq = 0.1, y_freq = 0.2, duration_s = 11}]
    seeds = [1]
    config = {log = {frames = "none"}}  # fragment for this group
    variants = [{label = "taum30ms", controller = {tau_m_s = 0.03}}]   # zipped settings, one trial each
    vary = {"bench.frame_delay_s" = [0.02, 0.03]}                      # product over dotted keys

    [[criteria]]                        # pass/fail; filters: controller, group, variant, seed, freq, axis, where
    controller = "dccc"
    group = "etf"
    freq = 0.1
    metric = "etf_db"                   # etf_db, etf_phase_deg, rms_urad, peak_urad, pred_rms_urad, ...
    min = -76.7
    max = -73.7

or, instead of the ``[[criteria]]`` list, the shorthand table
``[criteria] etf_db_max = {dccc = {"0.5" = -35}}`` (metric_max / metric_min -> controller -> freq -> bound).

A waveform entry is ``name`` plus the waveform's parameters (as ``rig trial --param`` takes them),
and optionally ``label``, ``duration_s`` and ``settle_s`` (they depend on the stimulus). A variant
may carry ``label``, ``controllers`` (restricting the group's list for this variant) and
``expect = "refused"``: the rig must refuse that trial (e.g. gains with an unstable sampled loop)
and the campaign checks that it does. The environment (``RIG_*``) is deliberately ignored: a
campaign is its file.

Trial ids are built from the parameters (``<group>-<controller>-<waveform>[-<variant>]-s<seed>``),
so file names are stable; a campaign that changes a trial's config changes its stored
``config_json`` and the trial is redone. A trial is complete when its MCAP reads without warning,
holds the TRIAL_STOP event and stores exactly the trial's config; anything else is redone.
Trials run in worker processes (one MCAP each, written to ``<id>.mcap.part`` and renamed when
finished); the index (``index.json``, ``index.csv``) holds each trial's parameters, results and
checks.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import os
import re
import sys
import time
import tomllib
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, TextIO

from rig.core.config import (
    CONTROLLERS,
    ConfigError,
    TrialConfig,
    as_dict,
    load_config,
    merge,
)
from rig.signals.waveforms import WaveformError, make_waveform

BUILTIN_DIR = Path(__file__).resolve().parent   # the built-in campaign files sit beside this module
TRIAL_KEYS = tuple(f.name for f in dataclasses.fields(TrialConfig))  # every TrialConfig section
WAVEFORM_RESERVED = ("name", "label", "duration_s", "settle_s")
VARIANT_RESERVED = ("label", "controllers", "expect")
GROUP_KEYS = ("name", "controllers", "controller", "waveforms", "waveform", "variants", "vary", "seeds", "config",
              "expect")
AXIS_METRICS = ("rms_urad", "peak_urad", "pred_rms_urad")
POINT_METRICS = ("etf_db", "etf_phase_deg", "pred_gain_db", "pred_phase_deg", "past_phase_deg")
TRIAL_METRICS = ("dropped", "faults", "frame_latency_ms", "command_latency_ms", "tick_jitter_ms")
# The blend's delay identification (rig.analysis.analyze.Adaptation): seconds until the estimate /
# the model delay stayed within 1 ms of the true delay after its last change, and the final error.
ADAPTATION_METRICS = ("delay_settle_s", "model_delay_settle_s", "delay_error_ms")
TRIAL_METRICS = TRIAL_METRICS + ADAPTATION_METRICS
METRICS = POINT_METRICS + AXIS_METRICS + TRIAL_METRICS


# ----------------------------------------------------------------------------- model

@dataclass
class TrialSpec:
    id: str
    group: str
    controller: str
    seed: int
    variant: str
    waveform_label: str
    fragment: dict                      # the full config layer (over the defaults) of this trial
    expect: str = "ok"                  # "ok" | "refused"
    cfg: TrialConfig | None = None
    config_json: str = ""
    axis_freqs: dict[str, list[float]] = field(default_factory=dict)
    refused: str | None = None          # the rig's reason, for an expected refusal

    @property
    def file(self) -> str:
        return f"{self.id}.mcap"

    @property
    def cost(self) -> float:
        """Relative wall cost, for the ETA and for scheduling the longest trials first."""
        if self.cfg is None:
            return 0.0
        synthetic = self.cfg.bench.camera.backend == "synthetic"
        return self.cfg.duration_s * (2.0 if synthetic else 1.0)

    def params(self) -> dict[str, Any]:
        """Every parameter given for this trial, as dotted keys (defaults left out)."""
        return _flatten(self.fragment)


@dataclass
class Criterion:
    index: int
    metric: str
    min: float | None = None
    max: float | None = None
    controller: str | None = None
    group: str | None = None
    variant: str | None = None
    seed: int | None = None
    freq: float | None = None
    axis: str | None = None
    where: dict[str, Any] = field(default_factory=dict)

    def describe(self) -> str:
        sel = [f"{k}={getattr(self, k)}" for k in ("controller", "group", "variant", "seed", "axis")
               if getattr(self, k) is not None]
        sel += [f"{k}={v}" for k, v in self.where.items()]
        at = f" at {self.freq:g} Hz" if self.freq is not None else ""
        bounds = " and ".join(b for b in ((f">= {self.min:g}" if self.min is not None else ""),
                                          (f"<= {self.max:g}" if self.max is not None else "")) if b)
        return f"{self.metric}{at} {bounds}" + (f" [{', '.join(sel)}]" if sel else "")

    def matches(self, spec: TrialSpec) -> bool:
        if spec.expect != "ok":
            return False
        for key in ("controller", "group", "variant", "seed"):
            want = getattr(self, key)
            if want is not None and getattr(spec, key) != want:
                return False
        if self.where and spec.cfg is not None:
            flat = _flatten(as_dict(spec.cfg))
            for k, v in self.where.items():
                if k not in flat or not _same(flat[k], v):
                    return False
        if self.freq is not None:
            axes = [self.axis] if self.axis else list(spec.axis_freqs)
            if not any(_has_freq(spec.axis_freqs.get(a, []), self.freq) for a in axes):
                return False
        return True

    def values(self, spec: TrialSpec, res: dict) -> list[tuple[str, float | None]]:
        """(where, value) pairs this criterion checks in one trial's results (``TrialAnalysis.to_dict``)."""
        if self.metric in TRIAL_METRICS:
            return [("", _trial_metric(res, self.metric))]
        axes = res.get("axes", {})
        if self.freq is not None:
            names = [a for a in ([self.axis] if self.axis else ("x", "y"))
                     if _has_freq(spec.axis_freqs.get(a, []), self.freq)]
        elif self.axis:
            names = [self.axis]
        else:
            names = [a for a, r in axes.items() if r.get("driven")]
        out: list[tuple[str, float | None]] = []
        for a in names:
            ar = axes.get(a, {})
            if self.metric in AXIS_METRICS:
                out.append((a, ar.get(self.metric)))
                continue
            pts = [p for p in ar.get("points", []) if self.freq is None or _has_freq([p["freq_hz"]], self.freq)]
            if not pts:
                out.append((f"{a}" + (f" {self.freq:g} Hz" if self.freq is not None else ""), None))
            for p in pts:
                out.append((f"{a} {p['freq_hz']:g} Hz", p.get(self.metric)))
        return out or [("", None)]

    def check(self, value: float | None) -> bool:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return False
        return (self.min is None or value >= self.min) and (self.max is None or value <= self.max)


@dataclass
class Campaign:
    name: str
    source: str                          # the file it came from
    text: str                            # its text (copied into the output dir and the index)
    description: str
    base: dict
    trials: list[TrialSpec]
    criteria: list[Criterion]


def _trial_metric(res: dict, metric: str) -> float | None:
    if metric in ADAPTATION_METRICS:
        v = (res.get("adaptation") or {}).get(metric)
        return None if v is None else float(v)
    tm = res.get("timing", {})
    if metric == "dropped":
        return float(sum(res.get("dropped", {}).values()))
    if metric == "faults":
        return float(sum(res.get("faults", {}).values()))
    key = {"frame_latency_ms": ("frame_latency", "mean_ms"), "command_latency_ms": ("command_latency", "mean_ms"),
           "tick_jitter_ms": ("tick_interval", "std_ms")}[metric]
    st = tm.get(key[0])
    return st.get(key[1]) if st else None


def _has_freq(freqs: list[float], f: float) -> bool:
    return any(math.isclose(x, f, rel_tol=1e-9, abs_tol=1e-12) for x in freqs)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-15)
    return a == b


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# ----------------------------------------------------------------------------- loading

def builtin_campaigns() -> list[str]:
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def resolve_source(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.is_file():
        return p
    builtin = BUILTIN_DIR / f"{name_or_path}.toml"
    if not p.suffix and builtin.is_file():
        return builtin
    raise ConfigError(f"campaign file not found: {name_or_path} (built-in campaigns: {', '.join(builtin_campaigns())})")


def load_campaign(name_or_path: str, distributed: bool = False) -> Campaign:
    """Parse, expand and validate a campaign; any mistake raises ConfigError (one line).

    ``distributed``: the trials are for the live services, with the distributed defaults
    (:func:`rig.distributed.distributed_defaults`) applied to each trial's config."""
    path = resolve_source(name_or_path)
    text = path.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"campaign {path}: {exc}") from None
    return build_campaign(data, str(path), text, distributed)


def _unknown(where: str, data: dict, valid: tuple[str, ...]) -> None:
    bad = sorted(set(data) - set(valid))
    if bad:
        raise ConfigError(f"{where}: unknown key {bad[0]!r} (valid: {', '.join(valid)})")


def _table(x: Any, where: str) -> dict:
    if not isinstance(x, dict):
        raise ConfigError(f"{where} must be a table, got {x!r}")
    return x


def _list(x: Any, where: str) -> list:
    if x is None:
        return []
    return list(x) if isinstance(x, list) else [x]


def _fragment(x: Any, where: str, top: bool = True) -> dict:
    """A trial-config fragment; quoted dotted keys ("controller.tau_m_s") are split into tables.

    Only the top-level keys are checked here; load_config checks the rest, naming the key."""
    out: dict = {}
    for k, v in _table(x, where).items():
        keys = k.split(".") if k != "params" else [k]
        d = out
        for part in keys[:-1]:
            d = d.setdefault(part, {})
        nested = isinstance(v, dict) and keys[-1] != "params"
        d[keys[-1]] = merge(d.get(keys[-1], {}), _fragment(v, f"{where}.{k}", False)) if nested else v
    if top:
        _unknown(where, out, TRIAL_KEYS)
    return out


def build_campaign(data: dict, source: str = "<campaign>", text: str = "", distributed: bool = False) -> Campaign:
    _unknown("campaign file", data, ("campaign", "base", "group", "criteria"))
    head = _table(data.get("campaign", {}), "[campaign]")
    _unknown("[campaign]", head, ("name", "description"))
    name = str(head.get("name") or Path(source).stem)
    if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise ConfigError(f"[campaign] name {name!r}: use letters, digits, '.', '_' or '-'")
    base = _fragment(data.get("base", {}), "[base]")
    groups = data.get("group")
    if not groups:
        raise ConfigError("campaign has no [[group]] of trials")
    if not isinstance(groups, list):
        raise ConfigError("group must be an array of tables ([[group]])")
    trials: list[TrialSpec] = []
    seen_groups: set[str] = set()
    for gi, g in enumerate(groups):
        trials += _expand_group(_table(g, f"group[{gi}]"), gi, base, seen_groups)
    _assign_ids(trials)
    _validate_trials(trials, distributed)
    criteria = _parse_criteria(data.get("criteria"))
    for c in criteria:
        if not any(c.matches(t) for t in trials):
            raise ConfigError(f"criteria[{c.index}] ({c.describe()}) matches no trial")
    return Campaign(name, source, text, str(head.get("description", "")), base, trials, criteria)


def _expand_group(g: dict, gi: int, base: dict, seen: set[str]) -> list[TrialSpec]:
    where = f"group[{gi}]"
    _unknown(where, g, GROUP_KEYS)
    gname = g.get("name")
    if not isinstance(gname, str) or not re.fullmatch(r"[A-Za-z0-9._+]+", gname):
        raise ConfigError(f"{where}: name must be a string of letters, digits, '.', '_' or '+', got {gname!r}")
    if gname in seen:
        raise ConfigError(f"{where}: duplicate group name {gname!r}")
    seen.add(gname)
    where = f"group {gname!r}"
    controllers = _list(g.get("controllers", g.get("controller")), f"{where}.controllers")
    if not controllers:
        controllers = [base.get("controller", {}).get("kind", "dccc")]
    waveforms = [_table(w, f"{where}.waveforms") for w in _list(g.get("waveforms", g.get("waveform")), where)]
    if not waveforms:
        raise ConfigError(f"{where}: no waveforms (give waveforms = [{{name = \"sine\", ...}}])")
    seeds = _list(g.get("seeds"), f"{where}.seeds") or [base.get("seed", 1)]
    for s in seeds:
        if not isinstance(s, int) or isinstance(s, bool):
            raise ConfigError(f"{where}.seeds: seeds must be integers, got {s!r}")
    group_cfg = _fragment(g.get("config", {}), f"{where}.config")
    expect = g.get("expect", "ok")
    variants = [_table(v, f"{where}.variants") for v in _list(g.get("variants"), where)] or [{}]
    vary = _table(g.get("vary", {}), f"{where}.vary")
    vary_axes = []
    for key, values in vary.items():
        values = _list(values, f"{where}.vary.{key}")
        if not values:
            raise ConfigError(f"{where}.vary.{key}: empty list")
        vary_axes.append([(key, v) for v in values])
    out = []
    for variant in variants:
        v_ctrl = _list(variant.get("controllers"), f"{where}.variants.controllers") or controllers
        v_expect = variant.get("expect", expect)
        if v_expect not in ("ok", "refused"):
            raise ConfigError(f"{where}: expect must be 'ok' or 'refused', got {v_expect!r}")
        v_frag = _fragment({k: v for k, v in variant.items() if k not in VARIANT_RESERVED}, f"{where}.variants")
        v_label = str(variant["label"]) if "label" in variant else _auto_label(v_frag)
        for combo in itertools.product(*vary_axes) if vary_axes else [()]:
            c_frag = _fragment({k: v for k, v in combo}, f"{where}.vary")
            label = "-".join(s for s in [v_label] + [f"{k.rsplit('.', 1)[-1]}{_fmt(v)}" for k, v in combo] if s)
            for wf in waveforms:
                if "name" not in wf:
                    raise ConfigError(f"{where}.waveforms: every waveform needs a name, got {wf!r}")
                wname = str(wf["name"])
                params = {k: v for k, v in wf.items() if k not in WAVEFORM_RESERVED}
                w_frag = {"waveform": {"name": wname, "params": params}}
                for k in ("duration_s", "settle_s"):
                    if k in wf:
                        w_frag[k] = wf[k]
                w_label = str(wf["label"]) if "label" in wf else _waveform_label(wname, params)
                for kind in v_ctrl:
                    if kind not in CONTROLLERS:
                        raise ConfigError(f"{where}: unknown controller {kind!r} (valid: {', '.join(CONTROLLERS)})")
                    for seed in seeds:
                        frag = merge(merge(merge(merge(base, group_cfg), v_frag), c_frag), w_frag)
                        frag = merge(frag, {"controller": {"kind": kind}, "seed": seed})
                        out.append(TrialSpec("", gname, kind, seed, label, w_label, frag, v_expect))
    return out


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def _auto_label(frag: dict) -> str:
    return "-".join(f"{k.rsplit('.', 1)[-1]}{_fmt(v)}" for k, v in _flatten(frag).items())


def _waveform_label(name: str, p: dict) -> str:
    axes = p.get("axes", "xy")
    suffix = "" if axes == "xy" else f"-{axes}"
    if name == "sine":
        f = _fmt(p.get("freq", ""))
        fy = p.get("y_freq")
        return f"sine{f}" + (f"+{_fmt(fy)}" if fy is not None and _fmt(fy) != f else "") + "hz" + suffix
    if name == "chirp":
        return f"chirp{_fmt(p.get('f0', ''))}-{_fmt(p.get('f1', ''))}hz" + suffix
    if name == "multisine":
        fr = p.get("freqs", "")
        fr = [x.strip() for x in fr.split(",")] if isinstance(fr, str) else [_fmt(x) for x in fr]
        return ("ms" + "+".join(fr) + "hz" if len(fr) <= 3 else f"ms{len(fr)}lines") + suffix
    return name + suffix


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", s).strip("_") or "x"


def _assign_ids(trials: list[TrialSpec]) -> None:
    for t in trials:
        parts = [t.group, t.controller, t.waveform_label] + ([t.variant] if t.variant else []) + [f"s{t.seed}"]
        t.id = "-".join(_safe(p) for p in parts)
    counts: dict[str, int] = {}
    for t in trials:
        counts[t.id] = counts.get(t.id, 0) + 1
    for t in trials:
        if counts[t.id] > 1:  # same readable id, other parameters: the hash of the parameters tells them apart
            digest = hashlib.sha1(json.dumps(t.fragment, sort_keys=True, default=str).encode()).hexdigest()[:8]
            t.id = f"{t.id}-{digest}"
    ids = [t.id for t in trials]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise ConfigError(f"two trials have identical parameters: {dup}")


# Loop configuration -> None (accepted) or the rig's reason to refuse it; prepare() costs ~0.2 s.
_VERDICTS: dict[str, str | None] = {}


def _trial_config(fragment: dict, distributed: bool):
    cfg = load_config(cli=fragment, environ={})
    if distributed:
        from rig.hosts.distributed import distributed_defaults

        cfg = distributed_defaults(cfg, quiet=True)
    return cfg


def _validate_trials(trials: list[TrialSpec], distributed: bool = False) -> None:
    """Build every config and waveform; check gains and stability once per loop configuration."""
    from rig.runners.trial import prepare

    verdicts = _VERDICTS
    for t in trials:
        try:
            cfg = _trial_config(t.fragment, distributed)
            wf = make_waveform(cfg.waveform.name, **dict(cfg.waveform.params))
        except ConfigError as exc:
            raise ConfigError(f"trial {t.id}: {exc}") from None
        except WaveformError as exc:
            raise ConfigError(f"trial {t.id}: waveform: {exc}") from None
        t.cfg = cfg
        t.config_json = json.dumps(as_dict(cfg), sort_keys=True, default=str)
        t.axis_freqs = {"x": list(wf.x.frequencies()), "y": list(wf.y.frequencies())}
        loop = {k: v for k, v in as_dict(cfg).items() if k not in ("waveform", "duration_s", "settle_s", "seed", "log")}
        key = json.dumps(loop, sort_keys=True, default=str)
        if key not in verdicts:
            try:
                prepare(cfg)
                verdicts[key] = None
            except ConfigError as exc:
                verdicts[key] = str(exc)
        reason = verdicts[key]
        if reason is not None and t.expect != "refused":
            raise ConfigError(f"trial {t.id}: {reason}")
        t.refused = reason


def _parse_criteria(raw: Any) -> list[Criterion]:
    if raw is None:
        return []
    out: list[Criterion] = []
    if isinstance(raw, dict):       # shorthand: metric_max = {controller = {freq = bound}}
        for key, table in raw.items():
            metric, _, bound = key.rpartition("_")
            if bound not in ("max", "min") or metric not in METRICS:
                raise ConfigError(f"criteria.{key}: expected <metric>_max or <metric>_min with metric one of "
                                  f"{', '.join(METRICS)}")
            for ctrl, spec in _table(table, f"criteria.{key}").items():
                if isinstance(spec, dict):
                    for fkey, value in _flatten(spec).items():
                        try:
                            f = float(fkey)
                        except ValueError:
                            raise ConfigError(f"criteria.{key}.{ctrl}: {fkey!r} is not a frequency") from None
                        out.append(_criterion(len(out), {"controller": ctrl, "freq": f, "metric": metric, bound: value}))
                else:
                    out.append(_criterion(len(out), {"controller": ctrl, "metric": metric, bound: spec}))
        return out
    if not isinstance(raw, list):
        raise ConfigError("criteria must be a list of tables ([[criteria]]) or a table of <metric>_max/_min")
    return [_criterion(i, _table(c, f"criteria[{i}]")) for i, c in enumerate(raw)]


def _criterion(i: int, c: dict) -> Criterion:
    where = f"criteria[{i}]"
    _unknown(where, c, ("metric", "min", "max", "controller", "group", "variant", "seed", "freq", "axis", "where"))
    metric = c.get("metric")
    if metric not in METRICS:
        raise ConfigError(f"{where}: metric must be one of {', '.join(METRICS)}, got {metric!r}")
    nums = {}
    for k in ("min", "max", "freq"):
        v = c.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ConfigError(f"{where}: {k} must be a number, got {v!r}")
        nums[k] = None if v is None else float(v)
    if nums["min"] is None and nums["max"] is None:
        raise ConfigError(f"{where}: give min and/or max")
    if nums["min"] is not None and nums["max"] is not None and nums["min"] > nums["max"]:
        raise ConfigError(f"{where}: min ({nums['min']:g}) > max ({nums['max']:g})")
    axis = c.get("axis")
    if axis not in (None, "x", "y"):
        raise ConfigError(f"{where}: axis must be 'x' or 'y', got {axis!r}")
    if metric in POINT_METRICS and nums["freq"] is None and axis is None:
        pass  # every stimulus frequency of every matched trial
    ctrl = c.get("controller")
    if ctrl is not None and ctrl not in CONTROLLERS:
        raise ConfigError(f"{where}: unknown controller {ctrl!r} (valid: {', '.join(CONTROLLERS)})")
    return Criterion(i, metric, nums["min"], nums["max"], ctrl, c.get("group"), c.get("variant"), c.get("seed"),
                     nums["freq"], axis, _flatten(_table(c.get("where", {}), f"{where}.where")))


# ----------------------------------------------------------------------------- workers

def _check_task(path: str, config_json: str) -> tuple[str, Any]:
    """('complete', analysis dict) or (the reason to redo it, None) for an existing trial log."""
    from rig.analysis.analyze import analyze_log
    from rig.core import messages as m
    from rig.core.topics import EVENTS
    from rig.logs.mcap import read_messages

    if not os.path.exists(path):
        return "missing", None
    log = read_messages(path)
    if log.warning:
        return "damaged log", None
    if not any(e.kind == m.EventKind.TRIAL_STOP for e in log.messages.get(EVENTS.name, [])):
        return "no TRIAL_STOP event", None
    if log.metadata.get("trial", {}).get("config_json") != config_json:
        return "config changed", None
    return "complete", analyze_log(log).to_dict()


def _run_task(trial_id: str, fragment: dict, config_json: str, path: str, distributed: bool = False) -> dict:
    """Run one trial in a worker; the MCAP appears under its final name only when finished.

    ``distributed``: across the live services, on the rig's clock (the recorder service writes the
    log; an interrupted one is incomplete and is redone on the next run)."""
    from rig.analysis.analyze import analyze_path
    from rig.runners.trial import prepare, run_trial

    t0 = time.perf_counter()
    try:
        cfg = _trial_config(fragment, distributed)
        if json.dumps(as_dict(cfg), sort_keys=True, default=str) != config_json:
            raise RuntimeError("config differs between the campaign and the worker")
        if distributed:
            from rig.hosts.distributed import run_distributed

            res = run_distributed(prepare(cfg), Path(path))
        else:
            part = path + ".part"
            res = run_trial(prepare(cfg), part)
            os.replace(part, path)
        analysis = analyze_path(path).to_dict()
        return {"id": trial_id, "ok": True, "analysis": analysis, "sim_s": cfg.duration_s,
                "trial_wall_s": res.wall_s, "wall_s": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - a failing trial is reported, the campaign goes on
        return {"id": trial_id, "ok": False, "error": f"{type(exc).__name__}: {exc}",
                "wall_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- progress

class Progress:
    """A one-line progress bar with ETA (redrawn on a terminal; a line per trial otherwise)."""

    def __init__(self, stream: TextIO | None, total_cost: float, n: int) -> None:
        self.stream = stream
        self.total = max(total_cost, 1e-9)
        self.n = n
        self.done_cost = 0.0
        self.done = 0
        self.t0 = time.monotonic()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def update(self, cost: float, label: str) -> None:
        self.done_cost += cost
        self.done += 1
        if self.stream is None:
            return
        el = time.monotonic() - self.t0
        frac = self.done_cost / self.total
        eta = el * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(round(24 * frac))
        line = (f"[{bar:<24}] {self.done}/{self.n} trials, {_hms(el)} elapsed, ETA {_hms(eta)}"
                + ("" if self.tty else f"  {label}"))
        if self.tty:
            self.stream.write("\r" + line + ("\n" if self.done == self.n else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _hms(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


# ----------------------------------------------------------------------------- running

@dataclass
class TrialOutcome:
    spec: TrialSpec
    status: str                          # ran | skipped | refused | error
    reason: str = ""                     # why it was (re)run, or the error / refusal
    analysis: dict | None = None
    wall_s: float = 0.0
    checks: list[dict] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        if self.status == "error":
            return False
        return all(c["ok"] for c in self.checks)


@dataclass
class CampaignResult:
    campaign: Campaign
    out_dir: Path
    outcomes: list[TrialOutcome]
    wall_s: float
    workers: int
    sim_s: float                         # simulated seconds actually run

    @property
    def failures(self) -> list[TrialOutcome]:
        return [o for o in self.outcomes if not o.passed]

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)


def run_campaign(campaign: Campaign, out_dir: str | Path, workers: int | None = None, force: bool = False,
                 progress: TextIO | None = None, log: Callable[[str], None] | None = None,
                 distributed: bool = False) -> CampaignResult:
    """Run (or resume) ``campaign`` into ``out_dir``; write the index; evaluate the criteria.

    ``distributed``: one trial at a time across the live services (they share the machine)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda s: None)
    workers = 1 if distributed else max(1, workers or os.cpu_count() or 1)
    t0 = time.perf_counter()
    outcomes: dict[str, TrialOutcome] = {}
    runnable = []
    for t in campaign.trials:
        if t.expect == "refused":
            outcomes[t.id] = TrialOutcome(t, "refused" if t.refused else "error",
                                          t.refused or "the rig accepted a trial the campaign expects it to refuse")
        else:
            runnable.append(t)
    for stale in out.glob("*.mcap.part"):   # left by an interrupted run
        stale.unlink()
    pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 and runnable else None
    sim_s = 0.0
    try:
        # 1. What is complete already (checked in parallel: each check reads a whole log).
        todo: list[tuple[TrialSpec, str]] = []
        existing = [t for t in runnable if not force and (out / t.file).exists()]
        missing = [t for t in runnable if force or not (out / t.file).exists()]
        checks = (pool.map(_check_task, [str(out / t.file) for t in existing], [t.config_json for t in existing])
                  if pool else map(_check_task, [str(out / t.file) for t in existing], [t.config_json for t in existing]))
        for t, (verdict, analysis) in zip(existing, checks):
            if verdict == "complete":
                outcomes[t.id] = TrialOutcome(t, "skipped", "complete", analysis)
            else:
                todo.append((t, verdict))
        todo += [(t, "forced" if force and (out / t.file).exists() else "missing") for t in missing]
        say(f"campaign {campaign.name}: {len(campaign.trials)} trials, {len(outcomes)} done or refused, "
            f"{len(todo)} to run on {min(workers, max(1, len(todo)))} worker(s) -> {out}")
        for t, why in todo:
            if why not in ("missing",):
                say(f"  redo {t.id}: {why}")
        # 2. Run what is left, longest first (better packing on the workers, honest ETA).
        todo.sort(key=lambda x: -x[0].cost)
        bar = Progress(progress, sum(t.cost for t, _ in todo), len(todo)) if todo else None
        reasons = {t.id: why for t, why in todo}
        specs = {t.id: t for t, _ in todo}

        def finished(r: dict) -> None:
            nonlocal sim_s
            t = specs[r["id"]]
            if r["ok"]:
                sim_s += r["sim_s"]
                outcomes[t.id] = TrialOutcome(t, "ran", reasons[t.id], r["analysis"], r["wall_s"])
            else:
                outcomes[t.id] = TrialOutcome(t, "error", r["error"], None, r["wall_s"])
                say(f"  trial {t.id} failed: {r['error']}")
            bar.update(t.cost, t.id)

        if pool is not None and todo:
            futures: set[Future] = {pool.submit(_run_task, t.id, t.fragment, t.config_json, str(out / t.file))
                                    for t, _ in todo}
            while futures:
                done, futures = wait(futures, return_when=FIRST_COMPLETED)
                for f in done:
                    finished(f.result())
        else:
            for t, _ in todo:
                finished(_run_task(t.id, t.fragment, t.config_json, str(out / t.file), distributed))
    except BaseException:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
            pool = None
        raise
    finally:
        if pool is not None:
            pool.shutdown()
    ordered = [outcomes[t.id] for t in campaign.trials]
    evaluate(campaign, ordered)
    result = CampaignResult(campaign, out, ordered, time.perf_counter() - t0, workers, sim_s)
    write_index(result)
    return result


def evaluate(campaign: Campaign, outcomes: list[TrialOutcome]) -> None:
    """Attach every criterion's checks to the trials it matches."""
    for o in outcomes:
        o.checks = []
        if o.status not in ("ran", "skipped") or o.analysis is None:
            continue
        for c in campaign.criteria:
            if not c.matches(o.spec):
                continue
            for where, value in c.values(o.spec, o.analysis):
                o.checks.append({"criterion": c.index, "what": c.describe(), "where": where,
                                 "value": value, "ok": c.check(value)})


# ----------------------------------------------------------------------------- index

INDEX_COLUMNS = ("id", "group", "controller", "variant", "waveform", "seed", "duration_s", "status", "pass",
                 "freq_hz_x", "etf_db_x", "etf_phase_deg_x", "rms_urad_x", "peak_urad_x", "pred_rms_urad_x",
                 "freq_hz_y", "etf_db_y", "etf_phase_deg_y", "rms_urad_y", "peak_urad_y", "pred_rms_urad_y",
                 "frame_latency_ms", "command_latency_ms", "tick_jitter_ms", "dropped", "faults", "file", "reason",
                 "delay_settle_s", "model_delay_settle_s", "delay_error_ms")


def _row(o: TrialOutcome) -> dict:
    t = o.spec
    results: dict = {}
    if o.analysis is not None:
        results = _results_from(o.analysis)
    return {"id": t.id, "group": t.group, "controller": t.controller, "variant": t.variant,
            "waveform": t.waveform_label, "seed": t.seed, "duration_s": t.cfg.duration_s if t.cfg else None,
            "status": o.status, "pass": o.passed, "reason": o.reason, "file": t.file if o.analysis else None,
            "wall_s": o.wall_s, "params": t.params(), "results": results, "checks": o.checks,
            "warnings": (o.analysis or {}).get("warnings", [])}


def _results_from(a: dict) -> dict:
    """The flat results of ``TrialAnalysis.results()`` rebuilt from its dict form."""
    out: dict[str, Any] = {}
    for ax, r in a.get("axes", {}).items():
        pts = r.get("points", [])
        one = len(pts) == 1
        out[f"freq_hz_{ax}"] = pts[0]["freq_hz"] if one else ([p["freq_hz"] for p in pts] or None)
        out[f"etf_db_{ax}"] = pts[0]["etf_db"] if one else ([p["etf_db"] for p in pts] or None)
        out[f"etf_phase_deg_{ax}"] = pts[0]["etf_phase_deg"] if one else ([p["etf_phase_deg"] for p in pts] or None)
        for k in AXIS_METRICS:
            out[f"{k}_{ax}"] = r.get(k)
    for k in TRIAL_METRICS:
        if k not in ADAPTATION_METRICS or a.get("adaptation"):   # (only the blend adapts)
            out[k] = _trial_metric(a, k)
    return out


def write_index(result: CampaignResult) -> tuple[Path, Path]:
    c = result.campaign
    rows = [_row(o) for o in result.outcomes]
    doc = {
        "campaign": {"name": c.name, "source": c.source, "description": c.description, "text": c.text,
                     "sha256": hashlib.sha256(c.text.encode()).hexdigest(),
                     "criteria": [{"index": k.index, "what": k.describe()} for k in c.criteria]},
        "summary": {"trials": len(rows), "ran": result.count("ran"), "skipped": result.count("skipped"),
                    "refused": result.count("refused"), "errors": result.count("error"),
                    "passed": not result.failures, "failed_trials": [o.spec.id for o in result.failures],
                    "wall_s": result.wall_s, "workers": result.workers, "simulated_s_run": result.sim_s},
        "trials": rows,
    }
    jpath = result.out_dir / "index.json"
    jpath.write_text(json.dumps(doc, indent=1, default=_json_default))
    (result.out_dir / "campaign.toml").write_text(c.text)
    param_keys = sorted({k for r in rows for k in r["params"]})
    cpath = result.out_dir / "index.csv"
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(list(INDEX_COLUMNS) + [f"param:{k}" for k in param_keys])
    for r in rows:
        flat = {**r, **r["results"]}
        w.writerow([_cell(flat.get(k)) for k in INDEX_COLUMNS] + [_cell(r["params"].get(k)) for k in param_keys])
    cpath.write_text(buf.getvalue())
    return jpath, cpath


def _json_default(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return ";".join(_cell(x) for x in v)
    return str(v)


def read_index(out_dir: str | Path) -> dict | None:
    p = Path(out_dir) / "index.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None


def format_failures(result: CampaignResult) -> list[str]:
    lines = []
    for o in result.failures:
        if o.status == "error":
            lines.append(f"FAIL {o.spec.id}: {o.reason}")
        for ch in o.checks:
            if not ch["ok"]:
                v = ch["value"]
                vs = "no value" if v is None else f"{v:.4g}"
                lines.append(f"FAIL {o.spec.id}: {ch['what']}" + (f" ({ch['where']})" if ch["where"] else "")
                             + f": got {vs}")
    return lines


def print_summary(result: CampaignResult, stream: TextIO | None = None) -> None:
    stream = stream or sys.stdout
    n_checks = sum(len(o.checks) for o in result.outcomes)
    n_bad = sum(not c["ok"] for o in result.outcomes for c in o.checks)
    rate = ""
    if result.sim_s:
        rate = f", {result.sim_s / result.wall_s:.1f} simulated s per wall s"
    stream.write(f"campaign {result.campaign.name}: {len(result.outcomes)} trials ({result.count('ran')} ran, "
                 f"{result.count('skipped')} complete already, {result.count('refused')} refused as expected, "
                 f"{result.count('error')} errors) in {result.wall_s:.1f} s on {result.workers} worker(s){rate}\n")
    stream.write(f"  criteria: {n_checks - n_bad} of {n_checks} checks passed; index: "
                 f"{result.out_dir / 'index.csv'}, {result.out_dir / 'index.json'}\n")
    for line in format_failures(result):
        stream.write("  " + line + "\n")
