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
    # or, instead of seeds, Monte-Carlo draws (rig/campaigns/montecarlo.py): n noise seeds and dispersions
    # montecarlo = {n = 200, seed = 1, disperse = {"bench.frame_delay_s" = {rel_uniform = 0.2}}}

    [[criteria]]                        # pass/fail; filters: controller, group, variant, seed, freq, axis, where
    controller = "dccc"
    group = "etf"
    freq = 0.1
    metric = "etf_db"                   # etf_db, etf_phase_deg, rms_urad, peak_urad, pred_rms_urad, ...
    min = -76.7
    max = -73.7

    [[faults]]                          # fault scenarios: every group runs once per scenario
    label = "frame-burst"               # (a group's faults = ["frame-burst", ...] picks some, [] none)
    kind = "frame_drop"                 # rig.core.faultplan: kind, at, duration and the kind's parameters
    at = 2.0
    duration = 0.3

or, instead of the ``[[criteria]]`` list, the shorthand table
``[criteria] etf_db_max = {dccc = {"0.5" = -35}}`` (metric_max / metric_min -> controller -> freq -> bound).

A waveform entry is ``name`` plus the waveform's parameters (as ``rig trial --param`` takes them),
and optionally ``label``, ``duration_s`` and ``settle_s`` (they depend on the stimulus). A variant
may carry ``label``, ``controllers`` (restricting the group's list for this variant) and
``expect = "refused"``: the rig must refuse that trial (e.g. gains with an unstable sampled loop)
and the campaign checks that it does. The environment (``RIG_*``) is deliberately ignored: a
campaign is its file.

A ``[[faults]]`` entry without ``kind`` (a ``label`` only) is the fault-free scenario. Criteria may
filter on ``fault`` (a scenario's label) and check ``aborted`` (1 if the trial was aborted),
``recovery_s`` (the slowest recovery from its faults) and ``fault_peak_urad``.

Trial ids are built from the parameters (``<group>-<controller>-<waveform>[-<variant>][-<fault>]-s<seed>``),
so file names are stable; a campaign that changes a trial's config changes its stored
``config_json`` and the trial is redone. A trial is complete when its MCAP reads without warning,
holds the TRIAL_STOP event and stores exactly the trial's config; anything else is redone.
Monte-Carlo trials are ``<group>-<controller>-<waveform>[-<variant>]-mc<draw>``, stable per draw.
Trials run as Dask tasks (:mod:`rig.campaigns.tasks`) on a local cluster or a running scheduler
(:mod:`rig.campaigns.cluster`), one MCAP each, written to ``<id>.mcap.part`` and renamed when
finished; the index (``index.json``, ``index.csv``) holds each trial's parameters, results and
checks (and a Monte-Carlo trial's draw and drawn values).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import re
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, TextIO

from rig.campaigns.cluster import DASHBOARD_DEFAULT, Cluster, ClusterSpec, local_workers
from rig.campaigns.montecarlo import MonteCarlo, noise_seed, parse_montecarlo
from rig.campaigns.tasks import (
    check_trial_log,
    config_json,
    run_trial_task,
    trial_config,
)
from rig.core.config import (
    CONTROLLERS,
    ConfigError,
    TrialConfig,
    as_dict,
    load_config,
    loop_part,
    merge,
    read_text_file,
)
from rig.core.provenance import identification
from rig.signals.waveforms import WaveformError, make_waveform

BUILTIN_DIR = Path(__file__).resolve().parent   # the built-in campaign files sit beside this module
TRIAL_KEYS = tuple(f.name for f in dataclasses.fields(TrialConfig))  # every TrialConfig section
WAVEFORM_RESERVED = ("name", "label", "duration_s", "settle_s")
VARIANT_RESERVED = ("label", "controllers", "expect")
GROUP_KEYS = ("name", "controllers", "controller", "waveforms", "waveform", "variants", "vary", "seeds", "config",
              "expect", "montecarlo", "faults")
AXIS_METRICS = ("rms_urad", "peak_urad", "pred_rms_urad")
POINT_METRICS = ("etf_db", "etf_phase_deg", "pred_gain_db", "pred_phase_deg", "past_phase_deg")
TRIAL_METRICS = ("dropped", "faults", "frame_latency_ms", "command_latency_ms", "tick_jitter_ms", "aborted", "recovery_s",
                 "fault_peak_urad", "mirror_peak_mrad")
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
    fault: str = ""                     # the fault scenario's label ("": none)
    cfg: TrialConfig | None = None
    config_json: str = ""
    axis_freqs: dict[str, list[float]] = field(default_factory=dict)
    refused: str | None = None          # the rig's reason, for an expected refusal
    draw: int | None = None             # Monte-Carlo draw number (None: not a Monte-Carlo trial)
    dispersed: dict[str, Any] = field(default_factory=dict)   # the drawn values, dotted keys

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
    fault: str | None = None

    def describe(self) -> str:
        sel = [f"{k}={getattr(self, k)}" for k in ("controller", "group", "variant", "fault", "seed", "axis")
               if getattr(self, k) is not None]
        sel += [f"{k}={v}" for k, v in self.where.items()]
        at = f" at {self.freq:g} Hz" if self.freq is not None else ""
        bounds = " and ".join(b for b in ((f">= {self.min:g}" if self.min is not None else ""),
                                          (f"<= {self.max:g}" if self.max is not None else "")) if b)
        return f"{self.metric}{at} {bounds}" + (f" [{', '.join(sel)}]" if sel else "")

    def matches(self, spec: TrialSpec) -> bool:
        if spec.expect != "ok":
            return False
        for key in ("controller", "group", "variant", "seed", "fault"):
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
    montecarlo: dict[str, MonteCarlo] = field(default_factory=dict)   # group name -> its draws


def _trial_metric(res: dict, metric: str) -> float | None:
    if metric in ADAPTATION_METRICS:
        v = (res.get("adaptation") or {}).get(metric)
        return None if v is None else float(v)
    tm = res.get("timing", {})
    if metric == "dropped":
        return float(sum(res.get("dropped", {}).values()))
    if metric == "faults":
        return float(sum(res.get("faults", {}).values()))
    if metric == "aborted":
        return float(res.get("verdict") == "aborted")
    if metric == "mirror_peak_mrad":
        return res.get("mirror_peak_mrad")
    if metric in ("recovery_s", "fault_peak_urad"):
        effects = res.get("fault_effects", [])
        if metric == "fault_peak_urad":
            peaks = [e["peak_urad"] for e in effects if e.get("peak_urad") is not None]
            return max(peaks) if peaks else None
        if not effects:
            return 0.0          # nothing to recover from
        ended = [e for e in effects if e.get("end_s") is not None]
        return max((math.inf if e.get("recovery_s") is None else e["recovery_s"]) for e in ended) if ended else None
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
    names = ", ".join(builtin_campaigns())
    if p.is_dir():
        raise ConfigError(f"{p} is a directory: give a campaign file (TOML) or the name of a built-in campaign "
                          f"({names})")
    raise ConfigError(f"campaign file not found: {name_or_path} (built-in campaigns: {names})")


def load_campaign(name_or_path: str, distributed: bool = False, placed: bool = True) -> Campaign:
    """Parse, expand and validate a campaign; any mistake raises ConfigError (one line).

    ``distributed``: the trials are for the live services, with the distributed defaults
    (:func:`rig.distributed.distributed_defaults`) applied to each trial's config. ``placed``:
    a trial whose faults need the other mode (a process's faults in-process, a node's on the
    live services) is refused; False (a listing) takes it as it is."""
    path = resolve_source(name_or_path)
    text = read_text_file(path, "campaign")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"campaign {path}: {exc}") from None
    return build_campaign(data, str(path), text, distributed, placed)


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


def build_campaign(data: dict, source: str = "<campaign>", text: str = "", distributed: bool = False,
                   placed: bool = True) -> Campaign:
    _unknown("campaign file", data, ("campaign", "base", "group", "criteria", "faults"))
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
    scenarios = _fault_scenarios(data.get("faults"))
    trials: list[TrialSpec] = []
    seen_groups: set[str] = set()
    montecarlo: dict[str, MonteCarlo] = {}
    for gi, g in enumerate(groups):
        trials += _expand_group(_table(g, f"group[{gi}]"), gi, base, seen_groups, montecarlo, scenarios)
    _assign_ids(trials)
    _validate_trials(trials, distributed, placed)
    criteria = _parse_criteria(data.get("criteria"))
    for c in criteria:
        if not any(c.matches(t) for t in trials):
            raise ConfigError(f"criteria[{c.index}] ({c.describe()}) matches no trial")
    return Campaign(name, source, text, str(head.get("description", "")), base, trials, criteria, montecarlo)


def _fault_scenarios(raw: Any) -> dict[str, list[dict]]:
    """``[[faults]]``: label -> the faults of that scenario (as config tables), in file order."""
    from rig.core.faultplan import FaultPlanError, fault_from_table

    out: dict[str, list[dict]] = {}
    for i, entry in enumerate(_list(raw, "faults")):
        entry = dict(_table(entry, f"faults[{i}]"))
        label = entry.pop("label", None)
        if "kind" not in entry:
            if label is None or entry:
                raise ConfigError(f"faults[{i}]: give kind and at (and the kind's parameters), or only a label for "
                                  "the fault-free scenario")
            faults = []
        else:
            try:
                spec = fault_from_table(entry)
            except FaultPlanError as exc:
                raise ConfigError(f"faults[{i}]: {exc}") from None
            label = str(label) if label is not None else spec.kind
            faults = [entry]
        if not re.fullmatch(r"[A-Za-z0-9._+-]+", str(label)):
            raise ConfigError(f"faults[{i}]: label {label!r}: use letters, digits, '.', '_', '+' or '-'")
        if label in out:
            raise ConfigError(f"faults[{i}]: duplicate scenario label {label!r}")
        out[str(label)] = faults
    return out


def _expand_group(g: dict, gi: int, base: dict, seen: set[str], montecarlo: dict[str, MonteCarlo],
                  scenarios: dict[str, list[dict]] | None = None) -> list[TrialSpec]:
    where = f"group[{gi}]"
    _unknown(where, g, GROUP_KEYS)
    gname = g.get("name")
    if not isinstance(gname, str) or not re.fullmatch(r"[A-Za-z0-9._+]+", gname):
        raise ConfigError(f"{where}: name must be a string of letters, digits, '.', '_' or '+', got {gname!r}")
    if gname in seen:
        raise ConfigError(f"{where}: duplicate group name {gname!r}")
    seen.add(gname)
    where = f"group {gname!r}"
    for key in ("controllers", "seeds"):
        if g.get(key) == []:      # (left out, the default applies; an empty list is a mistake)
            raise ConfigError(f"{where}.{key}: empty list (leave the key out for the default)")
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
    mc = None
    if "montecarlo" in g:
        if "seeds" in g:
            raise ConfigError(f"{where}: give seeds or montecarlo (which draws the seeds), not both")
        mc = parse_montecarlo(where, g["montecarlo"], base.get("seed", 1))
        expects = [expect] + [v.get("expect", "ok") for v in _list(g.get("variants"), where) if isinstance(v, dict)]
        if any(e != "ok" for e in expects):
            raise ConfigError(f"{where}: a Monte-Carlo group cannot expect refusals (a refused draw is a failed trial)")
        montecarlo[gname] = mc
    variants = [_table(v, f"{where}.variants") for v in _list(g.get("variants"), where)] or [{}]
    vary = _table(g.get("vary", {}), f"{where}.vary")
    scenarios = scenarios or {}
    if "faults" in g:
        picked = [str(x) for x in _list(g["faults"], f"{where}.faults")]
        unknown = [x for x in picked if x not in scenarios]
        if unknown:
            raise ConfigError(f"{where}.faults: no [[faults]] scenario labelled {unknown[0]!r} "
                              f"(scenarios: {', '.join(scenarios) or 'none'})")
        chosen = {x: scenarios[x] for x in picked}
    else:
        chosen = dict(scenarios)
    fault_axis = list(chosen.items()) or [("", None)]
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
                    plain = merge(merge(merge(merge(base, group_cfg), v_frag), c_frag), w_frag)
                    plain = merge(plain, {"controller": {"kind": kind}})
                    for flabel, faults in fault_axis:
                        cell = dict(plain)
                        if faults is not None:   # a scenario's faults join those of the fragments
                            cell["faults"] = _list(plain.get("faults"), "faults") + faults
                        if mc is not None:
                            out += _draws(mc, cell, where, TrialSpec("", gname, kind, 0, label, w_label, cell,
                                                                     fault=flabel))
                            continue
                        for seed in seeds:
                            frag = merge(cell, {"seed": seed})
                            out.append(TrialSpec("", gname, kind, seed, label, w_label, frag, v_expect, flabel))
    return out


def _draws(mc: MonteCarlo, cell: dict, where: str, proto: TrialSpec) -> list[TrialSpec]:
    """The Monte-Carlo trials of one cell (controller x waveform x variant x vary) of a group."""
    nominal: dict[str, Any] = {}
    if any(d.relative for d in mc.disperse):
        try:
            flat = _flatten(as_dict(load_config(cli=cell, environ={})))
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        for d in mc.disperse:
            if d.relative and d.key not in flat:
                raise ConfigError(f"{where}.montecarlo.disperse: no config key {d.key!r}")
        nominal = {d.key: flat[d.key] for d in mc.disperse if d.relative}
    out = []
    for i in range(mc.n):
        values = mc.values(i, nominal)
        seed = noise_seed(mc.seed, i)
        frag = merge(merge(cell, _fragment(values, f"{where}.montecarlo.disperse")), {"seed": seed})
        out.append(dataclasses.replace(proto, seed=seed, fragment=frag, draw=i, dispersed=values))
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
        tail = f"s{t.seed}" if t.draw is None else f"mc{t.draw:03d}"
        parts = ([t.group, t.controller, t.waveform_label] + ([t.variant] if t.variant else [])
                 + ([t.fault] if t.fault else []) + [tail])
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


def _validate_trials(trials: list[TrialSpec], distributed: bool = False, placed: bool = True) -> None:
    """Build every config and waveform; check gains and stability once per loop configuration."""
    from rig.core.faultplan import misplaced
    from rig.runners.trial import prepare

    verdicts = _VERDICTS
    for t in trials:
        try:
            cfg = trial_config(t.fragment, distributed)
            wf = make_waveform(cfg.waveform.name, **dict(cfg.waveform.params))
        except ConfigError as exc:
            raise ConfigError(f"trial {t.id}: {exc}") from None
        except WaveformError as exc:
            raise ConfigError(f"trial {t.id}: waveform: {exc}") from None
        why = misplaced(cfg.faults, distributed)
        if why and placed:
            raise ConfigError(f"trial {t.id}: {why}: run the campaign "
                              + ("without --distributed" if distributed else "with --distributed"))
        t.cfg = cfg
        t.config_json = config_json(cfg)
        t.axis_freqs = {"x": list(wf.x.frequencies()), "y": list(wf.y.frequencies())}
        if t.draw is not None:
            # Each Monte-Carlo draw is its own loop (~0.2 s to check): the worker checks it when it
            # prepares the trial, and a draw the rig refuses is a failed trial, not a mistake in the file.
            continue
        loop = loop_part(as_dict(cfg))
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
    _unknown(where, c, ("metric", "min", "max", "controller", "group", "variant", "seed", "freq", "axis", "where",
                        "fault"))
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
                     nums["freq"], axis, _flatten(_table(c.get("where", {}), f"{where}.where")),
                     None if c.get("fault") is None else str(c["fault"]))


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
    start_s: float = 0.0                 # of wall_s: starting the local cluster, or joining the scheduler

    @property
    def failures(self) -> list[TrialOutcome]:
        return [o for o in self.outcomes if not o.passed]

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)


def run_campaign(campaign: Campaign, out_dir: str | Path, workers: int | None = None, force: bool = False,
                 progress: Callable[[float, int], Any] | None = None, log: Callable[[str], None] | None = None,
                 distributed: bool = False, scheduler: str | None = None,
                 dashboard: str | None = DASHBOARD_DEFAULT) -> CampaignResult:
    """Run (or resume) ``campaign`` into ``out_dir``; write the index; evaluate the criteria.

    The trials run on a Dask cluster (:mod:`rig.campaigns.cluster`): a local one of ``workers``
    processes (default: one per core, no more than there are trials), or the running scheduler at
    ``scheduler``, whose workers must see ``out_dir`` at the same path. ``dashboard``: the local
    cluster's dashboard address (None: off). ``distributed``: one trial at a time in this process,
    across the live services (they share the machine). An interruption (Ctrl-C) cancels the
    trials, closes the cluster and removes the partial logs.

    ``progress(total_cost, n)`` makes a progress display for the trials to run: an object with
    ``update(cost, trial_id)`` (after each trial; a trial's cost is :attr:`TrialSpec.cost`, so that
    the ETA weighs long trials) and ``close()``.

    A folder that holds another campaign's record (its index.json or campaign.toml names another
    campaign) is refused (ConfigError) unless ``force``: running would replace that record."""
    out = Path(out_dir)
    say = log or (lambda s: None)
    held = held_campaign(out)
    if held is not None and held != campaign.name:
        if not force:
            raise ConfigError(f"{out} holds another campaign, {held!r} (its index and campaign file), not "
                              f"{campaign.name!r}: give another -o DIR, or --force to replace that record")
        say(f"rig: warning: {out}: replacing campaign {held!r}'s index with {campaign.name!r}'s (--force); "
            f"its logs stay, unindexed")
    out.mkdir(parents=True, exist_ok=True)
    where = out.resolve()                # the workers open the same absolute path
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
    engine: Cluster | None = None
    if runnable and not distributed:
        n = None if scheduler else min(workers or local_workers(), len(runnable))
        engine = Cluster(ClusterSpec(scheduler, n, dashboard))
    start_s = time.perf_counter() - t0
    sim_s = 0.0
    todo: list[tuple[TrialSpec, str]] = []
    bar = None
    try:
        if engine is not None:
            if engine.workers == 0:
                say(f"waiting for a worker to join the Dask scheduler at {scheduler} ...")
                engine.wait_for_workers()
            say(engine.describe())
            for note in engine.probe(where):
                say(f"rig: warning: {note}")
        mapper = engine.map if engine is not None else (lambda fn, *its: list(map(fn, *its)))
        # 1. What is complete already (checked on the workers: each check reads a whole log).
        existing = [t for t in runnable if not force and (out / t.file).exists()]
        missing = [t for t in runnable if force or not (out / t.file).exists()]
        checks = mapper(check_trial_log, [str(where / t.file) for t in existing], [t.config_json for t in existing])
        for t, (verdict, analysis) in zip(existing, checks):
            if verdict == "complete":
                outcomes[t.id] = TrialOutcome(t, "skipped", "complete", analysis)
            else:
                todo.append((t, verdict))
        todo += [(t, "forced" if force and (out / t.file).exists() else "missing") for t in missing]
        n_workers = engine.workers if engine is not None else 1
        say(f"campaign {campaign.name}: {len(campaign.trials)} trials, {len(outcomes)} done or refused, "
            f"{len(todo)} to run on {min(n_workers, max(1, len(todo)))} worker(s) -> {out}")
        for t, why in todo:
            if why not in ("missing",):
                say(f"  redo {t.id}: {why}")
        # 2. Run what is left, longest first (better packing on the workers, honest ETA).
        todo.sort(key=lambda x: -x[0].cost)
        bar = progress(sum(t.cost for t, _ in todo), len(todo)) if progress is not None and todo else None
        reasons = {t.id: why for t, why in todo}
        specs = {t.id: t for t, _ in todo}
        for r in _execute(engine, [t for t, _ in todo], where, distributed):
            t = specs[r["id"]]
            if r["ok"] and not (out / t.file).is_file():
                r = {**r, "ok": False, "error": f"a worker wrote {where / t.file} but this machine does not see it "
                                                "(the output folder must be shared storage: deploy/dask.md)"}
            if r["ok"]:
                sim_s += r["sim_s"]
                outcomes[t.id] = TrialOutcome(t, "ran", reasons[t.id], r["analysis"], r["wall_s"])
            else:
                outcomes[t.id] = TrialOutcome(t, "error", r["error"], None, r["wall_s"])
                say(f"  trial {t.id} failed: {r['error']}")
            if bar is not None:
                bar.update(t.cost, t.id)
    finally:
        if bar is not None:
            bar.close()
        if engine is not None:
            engine.close()           # on Ctrl-C too: no worker process outlives the campaign
        if not distributed:
            for t, _ in todo:        # an interrupted trial's partial log
                (out / (t.file + ".part")).unlink(missing_ok=True)
    ordered = [outcomes[t.id] for t in campaign.trials]
    evaluate(campaign, ordered)
    result = CampaignResult(campaign, out, ordered, time.perf_counter() - t0, n_workers, sim_s, start_s)
    write_index(result)
    return result


def _execute(engine: Cluster | None, trials: list[TrialSpec], where: Path, distributed: bool) -> Iterator[dict]:
    """Run the trials (in this order of priority); yield each one's result as it finishes."""
    if engine is None:
        for t in trials:
            yield run_trial_task(t.id, t.fragment, t.config_json, str(where / t.file), distributed)
        return
    from distributed import as_completed

    futures = {engine.submit(run_trial_task, t.id, t.fragment, t.config_json, str(where / t.file),
                             priority=len(trials) - i): t.id for i, t in enumerate(trials)}
    pending = set(futures)
    try:
        for fut in as_completed(list(futures)):
            pending.discard(fut)
            try:
                yield fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. the worker died (KilledWorker): the trial failed
                yield {"id": futures[fut], "ok": False, "error": f"{type(exc).__name__}: {exc}", "wall_s": 0.0}
    finally:
        engine.cancel(pending)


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

INDEX_COLUMNS = ("id", "group", "controller", "variant", "fault", "waveform", "seed", "duration_s", "status", "verdict",
                 "pass",
                 "freq_hz_x", "etf_db_x", "etf_phase_deg_x", "rms_urad_x", "peak_urad_x", "pred_rms_urad_x",
                 "freq_hz_y", "etf_db_y", "etf_phase_deg_y", "rms_urad_y", "peak_urad_y", "pred_rms_urad_y",
                 "frame_latency_ms", "command_latency_ms", "tick_jitter_ms", "dropped", "faults", "recovery_s",
                 "fault_peak_urad", "mirror_peak_mrad", "file", "reason", "verdict_reason",
                 "delay_settle_s", "model_delay_settle_s", "delay_error_ms")


def _row(o: TrialOutcome) -> dict:
    t = o.spec
    results: dict = {}
    if o.analysis is not None:
        results = _results_from(o.analysis)
    a = o.analysis or {}
    row = {"id": t.id, "group": t.group, "controller": t.controller, "variant": t.variant, "fault": t.fault,
           "waveform": t.waveform_label, "seed": t.seed, "duration_s": t.cfg.duration_s if t.cfg else None,
           "status": o.status, "verdict": a.get("verdict"), "verdict_reason": a.get("reason"),
           "fault_effects": a.get("fault_effects", []),
           "pass": o.passed, "reason": o.reason, "file": t.file if o.analysis else None,
           "wall_s": o.wall_s, "params": t.params(), "results": results, "checks": o.checks,
           "warnings": a.get("warnings", [])}
    if t.draw is not None:   # only Monte-Carlo rows carry it (the other rows are as they always were)
        row["montecarlo"] = {"draw": t.draw, "values": t.dispersed}
    return row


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
        if k in ADAPTATION_METRICS and not a.get("adaptation"):
            continue                                           # (only the blend adapts)
        v = _trial_metric(a, k)
        out[k] = None if isinstance(v, float) and math.isinf(v) else v   # never recovered: no number
    return out


def write_index(result: CampaignResult) -> tuple[Path, Path]:
    c = result.campaign
    rows = [_row(o) for o in result.outcomes]
    doc = {
        "campaign": {"name": c.name, "source": c.source, "description": c.description, "text": c.text,
                     "sha256": hashlib.sha256(c.text.encode()).hexdigest(),
                     "criteria": [{"index": k.index, "what": k.describe()} for k in c.criteria],
                     **({"montecarlo": {g: mc.to_dict() for g, mc in c.montecarlo.items()}} if c.montecarlo else {})},
        "summary": {"trials": len(rows), "ran": result.count("ran"), "skipped": result.count("skipped"),
                    "refused": result.count("refused"), "errors": result.count("error"),
                    "passed": not result.failures, "failed_trials": [o.spec.id for o in result.failures],
                    "wall_s": result.wall_s, "workers": result.workers, "simulated_s_run": result.sim_s,
                    "cluster_start_s": result.start_s},
        "trials": rows,
        # What ran it: software (package version, git revision, Python) and machine (host, CPUs).
        "provenance": identification(),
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
    table = fault_table(result)
    if table:
        (result.out_dir / "faults.md").write_text("\n".join(table) + "\n")
    return jpath, cpath


def _ms(v: Any) -> str:
    return "-" if v is None else f"{v:.1f}"


def fault_table(result: CampaignResult) -> list[str]:
    """A Markdown table of the injected faults of a campaign: fault, what the rig did, peak error,
    recovery, verdict (empty when no trial injected any)."""
    rows = []
    for o in result.outcomes:
        a = o.analysis or {}
        for e in a.get("fault_effects", []):
            rec = ("to the end" if e.get("end_s") is None else "not recovered" if e.get("recovery_s") is None
                   else f"{e['recovery_s']:.2f} s")
            verdict = a.get("verdict", "-")
            if verdict == "aborted":
                verdict += f": {a.get('reason', '')}"
            peak = "-" if e.get("peak_urad") is None else f"{e['peak_urad']:.0f}"
            rows.append(f"| {o.spec.id} | `{e.get('label')}` | {', '.join(e.get('actions', [])) or '-'} | {peak} | "
                        f"{_ms(e.get('drive_zero_ms'))} | {_ms(e.get('vcmd_zero_ms'))} | {rec} | {verdict} |")
    if not rows:
        return []
    return ["| trial | fault | what the rig did | peak error [urad] | drive 0 after [ms] | v_cmd 0 after [ms] | "
            "recovery | verdict |", "|---|---|---|---|---|---|---|---|"] + rows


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


def held_campaign(out_dir: str | Path) -> str | None:
    """The name of the campaign whose record a folder holds: its index.json's, else the name in its
    copy of the campaign file (None: no record, or none that names it)."""
    out = Path(out_dir)
    index = read_index(out)
    name = ((index or {}).get("campaign") or {}).get("name") if isinstance(index, dict) else None
    if isinstance(name, str) and name:
        return name
    try:
        head = tomllib.loads((out / "campaign.toml").read_text()).get("campaign", {})
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    name = head.get("name") if isinstance(head, dict) else None
    return str(name) if name else None


def read_index(out_dir: str | Path) -> dict | None:
    p = Path(out_dir) / "index.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):      # unreadable, not UTF-8, not JSON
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
    aborted = [o.spec.id for o in result.outcomes if (o.analysis or {}).get("verdict") == "aborted"]
    if aborted:
        stream.write(f"  aborted: {len(aborted)} trial(s): {', '.join(aborted)}\n")
    table = fault_table(result)
    if table:
        stream.write(f"  injected faults ({result.out_dir / 'faults.md'}):\n")
        for line in table:
            stream.write("  " + line + "\n")
    for line in format_failures(result):
        stream.write("  " + line + "\n")
