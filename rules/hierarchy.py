"""The rule hierarchy, its rank and its rank-preserving reward (paper eq. (1)).

A hierarchy ``phi = (phi_1, ..., phi_n)`` lists rules most important first. With squashed
robustness ``rho in (-1, 1)^n`` (each rule's ``tanh(scale * rho)``):

- rank (Veer et al. 2022, Definition 1): the satisfaction pattern read as a binary number with
  rule 1 the most significant digit, ``rank = 1 + sum_i [rho_i < 0] 2^(n - i)``; rank 1
  satisfies everything (``rho_i >= 0`` counts as satisfied);
- reward: ``R(rho) = sum_i a^(n - i + 1) step(rho_i) + (1/n) sum_i rho_i`` with ``a > 2``:
  a lower rank always gets a strictly larger reward because each step weight exceeds all less
  important ones plus the range (< 2) of the mean term;
- smooth reward: ``step(r) -> (tanh(k r) + 1) / 2`` (``k = step_sharpness``) for gradients.

Rules can be dropped per sample with a ``rule_mask [..., n]`` (e.g. the lane rules of an agent
with no lane): a dropped rule contributes nothing, the mean runs over the kept ones, and the
kept rules keep their exponents, so the reward still preserves the rank among kept rules.

YAML (``configs/rules/*.yaml``)::

    base: 2.01            # a, must be > 2
    step_sharpness: 30.0  # k of the smooth step
    rules:                # most important first; name from rules.traffic.RULES, then params
      - {name: collision, margin: 0.0, scale: 1.0}
      - {name: lane_keeping, threshold: 1.0, scale: 1.0}
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from rules.traffic import RULES, Rule, TrajectorySignals

# The paper's four rules (= configs/rules/default.yaml). Beyond the rule classes' bare defaults:
# robustness saturates once a rule is comfortably satisfied (collision: 2 m clearance, speed limit:
# 1 m/s under it), so eq. (1)'s mean term stops rewarding ever more margin, which favoured
# standing still; the collision rule leaves out followers and checks the first 2 s (steps 0-3 at
# dt = 0.5 s), where the constant-velocity model of the others holds; the speed limit tolerates
# drivers' personal speed factor (20 %).
DEFAULT_RULES = (
    {"name": "collision", "saturation": 2.0, "ignore_followers": True, "interval": [0, 3]},
    {"name": "lane_keeping"},
    {"name": "lane_heading"},
    {"name": "speed_limit", "saturation": 1.0, "relative_tolerance": 0.2},
)


class RuleHierarchy(nn.Module):
    """Rules most important first, with ``base`` (``a > 2``) and ``step_sharpness`` (``k``)."""

    def __init__(self, rules: Sequence[Rule], base: float = 2.01, step_sharpness: float = 30.0):
        super().__init__()
        if not (base > 2):
            raise ValueError(f"RuleHierarchy: base a must be > 2 for the reward to preserve the rank, got {base}")
        if len(rules) == 0:
            raise ValueError("RuleHierarchy: at least one rule is required")
        names = [r.name for r in rules]
        if len(set(names)) != len(names):
            raise ValueError(f"RuleHierarchy: duplicate rules in {names}")
        self.rules = nn.ModuleList(rules)
        self.base, self.step_sharpness = float(base), float(step_sharpness)
        n = len(rules)
        self.register_buffer("weights", torch.tensor([base ** (n - i) for i in range(n)], dtype=torch.float32),
                             persistent=False)
        self.register_buffer("bits", torch.tensor([2 ** (n - 1 - i) for i in range(n)], dtype=torch.long),
                             persistent=False)
        self.register_buffer("needs_lane", torch.tensor([r.needs_lane for r in rules], dtype=torch.bool),
                             persistent=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, config: Mapping | Sequence) -> "RuleHierarchy":
        """From a mapping ``{base, step_sharpness, rules: [...]}`` or just the list of rules;
        each rule is ``{name: ..., <params>}`` or ``{name: ..., params: {...}}``."""
        if isinstance(config, Mapping):
            unknown = set(config) - {"base", "step_sharpness", "rules"}
            if unknown:
                raise ValueError(f"RuleHierarchy config: unknown keys {sorted(unknown)}")
            entries, base, k = config.get("rules", DEFAULT_RULES), config.get("base", 2.01), config.get("step_sharpness", 30.0)
        else:
            entries, base, k = config, 2.01, 30.0
        rules = []
        for entry in entries:
            entry = dict(entry)
            name = entry.pop("name", None)
            if name not in RULES:
                raise ValueError(f"unknown rule {name!r}; registered: {sorted(RULES)}")
            params = dict(entry.pop("params", None) or {})
            params.update(entry)
            rules.append(RULES[name](**params))
        return cls(rules, base=float(base), step_sharpness=float(k))

    @classmethod
    def from_yaml(cls, path: str | Path) -> "RuleHierarchy":
        import yaml

        with open(path) as f:
            return cls.from_config(yaml.safe_load(f))

    @classmethod
    def default(cls) -> "RuleHierarchy":
        """The paper's four rules with default parameters (= ``configs/rules/default.yaml``)."""
        return cls.from_config({"rules": DEFAULT_RULES})

    # ------------------------------------------------------------------ evaluation
    @property
    def names(self) -> list[str]:
        return [r.name for r in self.rules]

    def __len__(self) -> int:
        return len(self.rules)

    def raw_robustness(self, signals: TrajectorySignals, approx: str = "true", temperature: float = 0.1) -> Tensor:
        """``[B, K, n]`` STL robustness of every rule in its own unit (no parameter enters)."""
        return torch.stack([rule.raw_robustness(signals, approx, temperature) for rule in self.rules], -1)

    def squash(self, raw: Tensor) -> Tensor:
        """``[..., n]`` raw robustness -> squashed into (-1, 1) by each rule's scale."""
        return torch.stack([rule.squash(raw[..., i]) for i, rule in enumerate(self.rules)], -1)

    def robustness(self, signals: TrajectorySignals, approx: str = "true", temperature: float = 0.1) -> Tensor:
        """``[B, K, n]`` squashed robustness of every rule."""
        return self.squash(self.raw_robustness(signals, approx, temperature))

    def step(self, rho: Tensor, smooth: bool = False) -> Tensor:
        if smooth:
            return 0.5 * (torch.tanh(self.step_sharpness * rho) + 1.0)
        return (rho >= 0).to(rho.dtype)

    def reward(self, rho: Tensor, rule_mask: Tensor | None = None, smooth: bool = False) -> Tensor:
        """Eq. (1) on ``rho [..., n]`` -> ``[...]``; ``rule_mask [..., n]`` (bool) keeps rules."""
        step = self.step(rho, smooth)
        if rule_mask is not None:
            step = torch.where(rule_mask, step, torch.zeros_like(step))
        return (step * self.weights).sum(-1) + self.mean_robustness(rho, rule_mask)

    def mean_robustness(self, rho: Tensor, rule_mask: Tensor | None = None) -> Tensor:
        """The tail of eq. (1): the mean of ``rho [..., n]`` over the kept rules ``[...]``."""
        if rule_mask is None:
            return rho.mean(-1)
        kept = rule_mask.to(rho.dtype).sum(-1).clamp_min(1.0)
        return torch.where(rule_mask, rho, torch.zeros_like(rho)).sum(-1) / kept

    def rank(self, rho: Tensor, rule_mask: Tensor | None = None) -> Tensor:
        """Rank ``[...]`` (long, 1 = best) of the satisfaction pattern of ``rho [..., n]``."""
        violated = rho < 0
        if rule_mask is not None:
            violated = violated & rule_mask
        return 1 + (violated.long() * self.bits).sum(-1)

    def extra_repr(self) -> str:
        return f"base={self.base}, step_sharpness={self.step_sharpness}"


__all__ = ["RuleHierarchy", "DEFAULT_RULES"]
