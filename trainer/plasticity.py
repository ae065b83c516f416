"""Plasticity schedules: full resets and ReDo, applied per agent between updates.

The other two plasticity choices act at other hook points: CReLU in the network builder
(`nets.MLPSpec.crelu`) and SAM in the gradient step (`optim.SamStep`).

A schedule is host-side arithmetic on the update count (the loop knows it without a device sync):
`due(n_updates)` says whether to call `apply(learner, state, batch, mask)` after update number
n_updates. `apply` changes only the agents where mask [P] is true (all by default).
`run(learner, state, batch, n_updates)` does both; `Mixed` runs the schedules of a stacked group,
each on its own agents' mask.

Intervals are converted to updates once, at construction: a reset interval in environment steps
becomes interval * replay_ratio updates (an agent's env steps advance by 1 per replay_ratio
updates).
"""

from __future__ import annotations

import torch

from bitterwarp.kernels.metrics import DORMANT_TAU
from bitterwarp.trainer.config import AgentConfig


class NoSchedule:
  """none, crelu and sam: nothing between updates."""

  interval_updates = 0

  def due(self, n_updates: int) -> bool:
    return False

  def apply(self, learner, state, batch=None, mask=None) -> dict[str, torch.Tensor]:
    return {}

  def run(self, learner, state, batch, n_updates: int) -> dict[str, torch.Tensor]:
    """`apply` if due after update number n_updates (else nothing)."""
    return self.apply(learner, state, batch) if self.due(n_updates) else {}

  def signature(self) -> tuple:
    return (type(self).__name__, self.interval_updates, getattr(self, "tau", None))


class FullReset(NoSchedule):
  """Full-parameter resets (see `config.ResetConfig`)."""

  def __init__(self, interval_updates: int):
    self.interval_updates = interval_updates

  def due(self, n_updates: int) -> bool:
    return n_updates > 0 and n_updates % self.interval_updates == 0

  def apply(self, learner, state, batch=None, mask=None):
    return learner.reset_agents(state, mask)


class Redo(FullReset):
  """ReDo (see `config.RedoConfig`); needs a batch (obs, action) [P, B, ...] to score units."""

  def __init__(self, interval_updates: int, tau: float):
    super().__init__(interval_updates)
    self.tau = tau

  def apply(self, learner, state, batch=None, mask=None):
    return learner.recycle_dormant(state, batch["obs"], batch["action"], self.tau, mask)


class Mixed(NoSchedule):
  """The schedules of a stacked group: each applies, when due, to its own agents only.

  Args:
    parts: (schedule, agent mask [P] bool) pairs; agents with no schedule are in no mask.
  """

  def __init__(self, parts):
    self.parts = list(parts)
    self.interval_updates = min((s.interval_updates for s, _ in self.parts), default=0)

  def due(self, n_updates: int) -> bool:
    return any(s.due(n_updates) for s, _ in self.parts)

  def apply(self, learner, state, batch=None, mask=None):
    return self._apply(learner, state, batch, mask, lambda s: True)

  def run(self, learner, state, batch, n_updates: int):
    return self._apply(learner, state, batch, None, lambda s: s.due(n_updates))

  def _apply(self, learner, state, batch, mask, due):
    out = {}
    for s, m in self.parts:
      if due(s):
        for k, v in s.apply(learner, state, batch, m if mask is None else m & mask).items():
          out[k] = out[k] + v if k in out else v  # the parts' masks are disjoint
    return out


def build_mixed(cfgs: list[tuple[AgentConfig, int]], device):
  """One schedule for a stacked group of (config, number of agents) parts in agent order.

  Parts with the same schedule (kind and interval) share one mask; a single schedule covering every
  agent is returned as is.
  """
  P = sum(n for _, n in cfgs)
  masks: dict[tuple, tuple] = {}
  start = 0
  for cfg, n in cfgs:
    s = build(cfg)
    if not isinstance(s, FullReset):
      start += n
      continue
    _, m = masks.setdefault(s.signature(), (s, torch.zeros(P, dtype=torch.bool)))
    m[start : start + n] = True
    start += n
  if not masks:
    return NoSchedule()
  if len(masks) == 1:
    s, m = next(iter(masks.values()))
    if bool(m.all()):
      return s
  return Mixed([(s, m.to(device)) for s, m in masks.values()])


def build(cfg: AgentConfig):
  """The schedule of a config's plasticity part, chosen once."""
  p = cfg.plasticity
  if p.kind == "res":
    r = p.reset
    if r.unit not in ("env_steps", "updates"):
      raise ValueError(f"reset unit must be 'env_steps' or 'updates', got {r.unit!r}")
    return FullReset(r.interval * (cfg.sac.replay_ratio if r.unit == "env_steps" else 1))
  if p.kind == "redo":
    return Redo(p.redo.interval, p.redo.tau)
  return NoSchedule()


def dormant_scores(feat: torch.Tensor) -> torch.Tensor:
  """Sokar et al.'s normalized unit scores: feat [M, B, F] -> [M, F].

  score_j = mean_B |h_j| / (mean_j' mean_B |h_j'| + 1e-9): 1 is a layer-average unit.
  """
  s = feat.abs().mean(dim=1)
  return s / (s.mean(dim=-1, keepdim=True) + 1e-9)


def dormant_units(feat: torch.Tensor, tau: float, crelu: bool) -> torch.Tensor:
  """Dormant pre-activation units [M, H] (score <= tau). Under CReLU a unit is dormant when both
  of its halves, relu(x) and relu(-x), are."""
  d = dormant_scores(feat) <= tau
  if crelu:
    H = d.shape[-1] // 2
    d = d[..., :H] & d[..., H:]
  return d


def dormant_fraction(feat: torch.Tensor, tau: float = DORMANT_TAU) -> torch.Tensor:
  """Fraction of tau-dormant features per network, [M] (a torch reference for the metric)."""
  return (dormant_scores(feat) <= tau).to(torch.float32).mean(dim=-1)


def recycle_masks(spec, dormant: list[torch.Tensor]) -> tuple[dict, dict]:
  """Where ReDo writes, per parameter: (take the fresh init, set to 0).

  Incoming weights (columns of w_i) and LayerNorm gain/bias of a dormant unit take fresh values
  from the initial distribution; its bias and its outgoing weights (rows of w_{i+1}) become 0, as
  in google/dopamine's ReDo. Where a weight is both (a dormant unit feeding a dormant unit), 0 wins.

  Args:
    spec: the network's `MLPSpec`.
    dormant: per hidden layer, dormant units [M, H_i].
  """
  incoming, outgoing = {}, {}  # outgoing: every write of 0 (bias included)
  for i, d in enumerate(dormant):
    col = d[:, None, :]  # [M, 1, H]: columns of w_i, entries of b_i, g_i, c_i
    incoming[f"w{i}"] = col
    outgoing[f"b{i}"] = col
    if spec.layer_norm:
      incoming[f"g{i}"] = col
      incoming[f"c{i}"] = col
    rows = torch.cat([d, d], dim=-1) if spec.crelu else d  # features of unit j: j (and j + H)
    outgoing[f"w{i + 1}"] = rows[:, :, None]
  return incoming, outgoing
