"""The work a campaign hands to its Dask workers: pure functions of a trial's config and seed.

A worker needs only this module (and what it imports) and the output folder: it gets the
trial's config fragment (its seed included), writes ``<id>.mcap.part``, renames it ``<id>.mcap``
when the log is complete, and returns what the trial's index row is made of (the analysis of
the log it wrote). Nothing here reads the campaign file, the environment or a clock that
changes a result.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from rig.core.config import ConfigError, TrialConfig, as_dict, load_config


def trial_config(fragment: dict, distributed: bool = False) -> TrialConfig:
    """The trial's full config from its campaign fragment (``RIG_*`` ignored: a campaign is its file)."""
    cfg = load_config(cli=fragment, environ={})
    if distributed:
        from rig.hosts.distributed import distributed_defaults

        cfg = distributed_defaults(cfg, quiet=True)
    return cfg


def config_json(cfg: TrialConfig) -> str:
    """The config as stored in a trial log's metadata: what makes a stored trial the same trial."""
    return json.dumps(as_dict(cfg), sort_keys=True, default=str)


def check_trial_log(path: str, expected_config_json: str) -> tuple[str, Any]:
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
    if log.metadata.get("trial", {}).get("config_json") != expected_config_json:
        return "config changed", None
    return "complete", analyze_log(log).to_dict()


def run_trial_task(trial_id: str, fragment: dict, expected_config_json: str, path: str,
                   distributed: bool = False) -> dict:
    """Run one trial; its MCAP appears under its final name only when finished.

    Returns ``{"id", "ok", "analysis", "sim_s", "trial_wall_s", "wall_s"}``, or ``ok`` False with
    ``error`` (and ``refused``: the rig's reason, when it refused the trial's loop).
    ``distributed``: across the live services, on the rig's clock (the recorder service writes the
    log; an interrupted one is incomplete and is redone on the next run)."""
    from rig.analysis.analyze import analyze_path
    from rig.runners.trial import prepare, run_trial

    t0 = time.perf_counter()
    part = path + ".part"
    try:
        cfg = trial_config(fragment, distributed)
        if config_json(cfg) != expected_config_json:
            raise RuntimeError("config differs between the campaign and the worker (another pts-rig version?)")
        try:
            prepared = prepare(cfg)
        except ConfigError as exc:     # e.g. a Monte-Carlo draw whose sampled loop is unstable
            return {"id": trial_id, "ok": False, "error": f"refused by the rig: {exc}", "refused": str(exc),
                    "wall_s": time.perf_counter() - t0}
        if distributed:
            from rig.hosts.distributed import run_distributed

            # the services' own logs beside the trial's, not on the campaign's terminal
            res = run_distributed(prepared, Path(path), log_dir=Path(path).parent / "service-logs" / trial_id)
        else:
            res = run_trial(prepared, part)
            os.replace(part, path)
        analysis = analyze_path(path).to_dict()
        return {"id": trial_id, "ok": True, "analysis": analysis, "sim_s": cfg.duration_s,
                "trial_wall_s": res.wall_s, "wall_s": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - a failing trial is reported, the campaign goes on
        if not distributed:
            Path(part).unlink(missing_ok=True)
        return {"id": trial_id, "ok": False, "error": f"{type(exc).__name__}: {exc}",
                "wall_s": time.perf_counter() - t0}
