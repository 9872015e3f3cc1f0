"""Which node runs which controller kind (in-process trials and the controller service alike)."""

from __future__ import annotations

from rig.core.config import TrialConfig
from rig.nodes.controller import Controller


def make_controller(cfg: TrialConfig, source: str = "controller") -> Controller:
    """The controller node for ``cfg.controller.kind``: the paper's five, or the blend."""
    if cfg.controller.kind == "blend":
        from rig.nodes.blend import BlendController

        return BlendController(cfg.controller, cfg.bench, cfg.log, source, trial=cfg)
    return Controller(cfg.controller, cfg.bench, cfg.log, source)
