"""Monte-Carlo groups: N draws of a noise seed and of dispersed parameters, from the campaign file.

::

    [[group]]
    name = "mc"
    controllers = ["dccc"]
    waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, axes = "x", duration_s = 3}]
    montecarlo = {n = 200, seed = 1, disperse = {"bench.frame_delay_s" = {rel_uniform = 0.2}}}

Draw ``i`` of a group is a pure function of (``seed``, ``i``, the dotted key): the same in every
run, on every machine and with any numpy, the same for every controller, waveform and variant of
the group (paired comparisons), and unchanged when ``n`` grows or another key is dispersed. So a
trial's id (``...-mc007``), its config and its MCAP stay valid across runs and resume works.
The uniform variates come from SHA-256 of those three, not from a numpy Generator, whose
streams numpy does not promise to keep across versions.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

from rig.core.config import ConfigError

MC_KEYS = ("n", "seed", "disperse")
MAX_DRAWS = 100_000
SEED_KEY = "seed"                   # the stream of the trial's noise seed
DISTRIBUTIONS = {
    "uniform": "[lo, hi]",
    "normal": "[mean, std]",
    "loguniform": "[lo, hi] with 0 < lo",
    "choice": "[value, value, ...]",
    "rel_uniform": "f: nominal x (1 + U(-f, f))",
    "rel_normal": "f: nominal x (1 + N(0, f))",
}


def unit(seed: int, draw: int, key: str) -> float:
    """A uniform variate in (0, 1), a pure function of its arguments."""
    h = hashlib.sha256(f"pts-rig/montecarlo/{seed}/{draw}/{key}".encode()).digest()
    return (int.from_bytes(h[:7], "big") >> 3 | 1) / 2.0 ** 53    # 53 bits, never 0 or 1


def noise_seed(seed: int, draw: int) -> int:
    """The trial seed (noise) of draw ``draw``: in 1 .. 2**31 - 1."""
    return 1 + int(unit(seed, draw, SEED_KEY) * (2 ** 31 - 2))


@dataclass(frozen=True)
class Dispersion:
    key: str                        # dotted trial-config key
    kind: str                       # one of DISTRIBUTIONS
    args: tuple

    @property
    def relative(self) -> bool:
        return self.kind.startswith("rel_")

    def draw(self, seed: int, draw: int, nominal: Any = None) -> Any:
        u = unit(seed, draw, self.key)
        a = self.args
        if self.kind == "uniform":
            v = a[0] + (a[1] - a[0]) * u
        elif self.kind == "normal":
            v = NormalDist(a[0], a[1]).inv_cdf(u)
        elif self.kind == "loguniform":
            v = math.exp(math.log(a[0]) + (math.log(a[1]) - math.log(a[0])) * u)
        elif self.kind == "choice":
            return a[min(int(u * len(a)), len(a) - 1)]
        else:
            if isinstance(nominal, bool) or not isinstance(nominal, (int, float)):
                raise ConfigError(f"montecarlo.disperse.{self.key}: {self.kind} needs a numeric nominal value, "
                                  f"the trial has {nominal!r}")
            dev = (2 * u - 1) * a[0] if self.kind == "rel_uniform" else NormalDist(0.0, a[0]).inv_cdf(u)
            v = nominal * (1 + dev)
        return float(f"{v:.12g}")       # short, exact in the config JSON and the index

    def describe(self) -> str:
        if self.kind == "rel_uniform":
            return f"+-{100 * self.args[0]:g} % uniform"
        if self.kind == "rel_normal":
            return f"{100 * self.args[0]:g} % normal (1 sigma)"
        return f"{self.kind} {list(self.args)}"


@dataclass(frozen=True)
class MonteCarlo:
    n: int
    seed: int
    disperse: tuple[Dispersion, ...]

    def to_dict(self) -> dict:
        """As stored in the campaign's index (``campaign.montecarlo``), for the report."""
        return {"n": self.n, "seed": self.seed,
                "disperse": {d.key: {"kind": d.kind, "args": list(d.args), "describe": d.describe()}
                             for d in self.disperse}}

    def values(self, draw: int, nominal: dict[str, Any]) -> dict[str, Any]:
        """Dotted key -> value of draw ``draw`` (``nominal``: the trial's value of each relative key)."""
        return {d.key: d.draw(self.seed, draw, nominal.get(d.key)) for d in self.disperse}


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _pair(where: str, x: Any, what: str) -> tuple[float, float]:
    if not (isinstance(x, list) and len(x) == 2 and all(_number(v) for v in x)):
        raise ConfigError(f"{where}: expected {what}, got {x!r}")
    return float(x[0]), float(x[1])


def parse_dispersion(where: str, key: str, spec: Any) -> Dispersion:
    where = f"{where}.{key}"
    if key in ("seed", "controller.kind"):
        raise ConfigError(f"{where}: cannot be dispersed (" + ("every draw has its own noise seed)" if key == "seed"
                                                              else "list the controllers in the group)"))
    if not isinstance(spec, dict) or len(spec) != 1:
        raise ConfigError(f"{where}: give one distribution as a table, e.g. {{uniform = [0.016, 0.024]}} "
                          f"({', '.join(f'{k} = {v}' for k, v in DISTRIBUTIONS.items())})")
    (kind, arg), = spec.items()
    if kind not in DISTRIBUTIONS:
        raise ConfigError(f"{where}: unknown distribution {kind!r} (valid: {', '.join(DISTRIBUTIONS)})")
    if kind in ("uniform", "loguniform"):
        lo, hi = _pair(where, arg, f"{kind} = [lo, hi]")
        if lo > hi or (kind == "loguniform" and lo <= 0):
            raise ConfigError(f"{where}: {kind} needs " + ("0 < lo <= hi" if kind == "loguniform" else "lo <= hi")
                              + f", got {arg!r}")
        return Dispersion(key, kind, (lo, hi))
    if kind == "normal":
        mean, std = _pair(where, arg, "normal = [mean, std]")
        if std < 0:
            raise ConfigError(f"{where}: normal needs std >= 0, got {std:g}")
        return Dispersion(key, kind, (mean, std))
    if kind == "choice":
        if not isinstance(arg, list) or not arg:
            raise ConfigError(f"{where}: choice needs a non-empty list, got {arg!r}")
        return Dispersion(key, kind, tuple(arg))
    if not _number(arg) or not 0 <= arg < 1:
        raise ConfigError(f"{where}: {kind} needs a fraction 0 <= f < 1 (0.2 for +-20 %), got {arg!r}")
    return Dispersion(key, kind, (float(arg),))


def parse_montecarlo(where: str, raw: Any, default_seed: int) -> MonteCarlo:
    """The group's ``montecarlo`` table; any mistake is a one-line ConfigError naming the key."""
    where = f"{where}.montecarlo"
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be a table, e.g. {{n = 200, seed = 1, disperse = {{...}}}}")
    bad = sorted(set(raw) - set(MC_KEYS))
    if bad:
        raise ConfigError(f"{where}: unknown key {bad[0]!r} (valid: {', '.join(MC_KEYS)})")
    n, seed = raw.get("n"), raw.get("seed", default_seed)
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_DRAWS:
        raise ConfigError(f"{where}.n: the number of draws, an integer from 1 to {MAX_DRAWS}, got {n!r}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ConfigError(f"{where}.seed must be an integer, got {seed!r}")
    disperse = raw.get("disperse", {})
    if not isinstance(disperse, dict):
        raise ConfigError(f"{where}.disperse must be a table of dotted key = {{distribution}}")
    return MonteCarlo(n, seed, tuple(parse_dispersion(f"{where}.disperse", k, v) for k, v in _dotted(disperse).items()))


def _dotted(d: dict, prefix: str = "") -> dict[str, Any]:
    """Quoted ("bench.frame_delay_s") and nested (bench = {frame_delay_s = ...}) keys alike, down to a
    distribution (the first table whose values are not all tables)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()):
            out.update(_dotted(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
