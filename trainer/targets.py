"""Critic-target rules: target = ensemble mean - beta * population std of the critic pair.

With two critics the population std is |q1 - q2| / 2 (torch.std's default, the unbiased estimate,
would be |q1 - q2| / sqrt(2)), so beta = 1 gives mean - |q1 - q2| / 2 = min(q1, q2): CDQ
(`config.CDQ_BETA`). The actor's objective uses the same rule and the same beta.

Each rule is one component with three hooks, all tensor-only (no host syncs) and per agent:
  beta(state) -> [P]                  used by the critic target and the actor objective;
  after_critic(state, ctx)            GPL's online beta step (no-op otherwise);
  observe_returns(state, R, mask)     TOP's bandit step at episode ends (no-op otherwise).
"""

from __future__ import annotations

import dataclasses

import torch

from bitterwarp.trainer import prng
from bitterwarp.trainer.config import CriticTargetConfig, GplConfig, TopConfig
from bitterwarp.trainer.optim import Adam


def ensemble_stats(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
  """Mean and population std over the critic axis: q [P, K, B] -> ([P, B], [P, B])."""
  if q.shape[1] == 2:  # the pair, exactly: std = |q1 - q2| / 2
    return 0.5 * (q[:, 0] + q[:, 1]), 0.5 * (q[:, 0] - q[:, 1]).abs()
  return q.mean(dim=1), q.std(dim=1, correction=0)


def penalized(q: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
  """mean - beta * std over the critic pair: q [P, 2, B], beta [P] -> [P, B]."""
  mean, std = ensemble_stats(q)
  return mean - beta[:, None] * std


@dataclasses.dataclass
class CriticContext:
  """What GPL's hook may look at after the critic step (all [P, B, ...], no gradients).

  Attributes:
    q_online: q_online(obs, act) -> [P, 2, B], the online critics.
    obs: s.
    action: a.
    reward: r.
    next_obs: s'.
    next_action: a' ~ pi(s') used in the target.
    next_logp: log pi(a'|s').
    not_done: 1 - terminated.
    alpha: temperature [P].
    gamma: discount.
    restrict: restrict(agent slice) -> q_online of those agents alone (`subset`); None: no subsets.
  """

  q_online: object
  obs: torch.Tensor
  action: torch.Tensor
  reward: torch.Tensor
  next_obs: torch.Tensor
  next_action: torch.Tensor
  next_logp: torch.Tensor
  not_done: torch.Tensor
  alpha: torch.Tensor
  gamma: float
  restrict: object = None

  def subset(self, sl: slice) -> CriticContext:
    """The context of agents [sl] alone: their critics, their batches."""
    if self.restrict is None:
      raise ValueError("this CriticContext has no restrict(): it cannot be split by agent")
    cut = {k: getattr(self, k)[sl] for k in _PER_AGENT}
    return dataclasses.replace(self, q_online=self.restrict(sl), restrict=None, **cut)


_PER_AGENT = ("obs", "action", "reward", "next_obs", "next_action", "next_logp", "not_done", "alpha")


class FixedBeta:
  """none (beta = 0) and cdq (beta = `config.CDQ_BETA` = 1, which makes the target min(q1, q2))."""

  def __init__(self, beta: float):
    self.value = beta

  def init_state(self, seeds: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"beta": torch.full((seeds.shape[0],), self.value, device=seeds.device)}

  def beta(self, st) -> torch.Tensor:
    return st["beta"]

  def after_critic(self, st, ctx: CriticContext) -> dict[str, torch.Tensor]:
    return {}

  def observe_returns(self, st, returns: torch.Tensor, mask: torch.Tensor) -> None:
    return None


class TopBandit(FixedBeta):
  """TOP's exponential-weights bandit over beta, one per agent (see `config.TopConfig`).

  State (per agent): w [P, n_arms] arm weights, arm [P] the current arm, buf [P, window] recent
  raw feedbacks, count [P] feedbacks seen, prev [P] the previous episode's return, episodes [P]
  (the counter of the arm draw's random stream), seeds [P].
  """

  def __init__(self, cfg: TopConfig):
    self.cfg = cfg
    self._arms: dict[torch.device, torch.Tensor] = {}  # the arms' betas, one copy per device

  def _arms_on(self, device) -> torch.Tensor:
    # Made on first use (eagerly, before any CUDA graph capture: a capture cannot copy from host).
    device = torch.device(device)
    if device not in self._arms:
      self._arms[device] = torch.tensor(self.cfg.arms, dtype=torch.float32, device=device)
    return self._arms[device]

  def init_state(self, seeds):
    P, dev, n = seeds.shape[0], seeds.device, len(self.cfg.arms)
    return {
      "w": torch.zeros(P, n, device=dev),
      "arm": torch.zeros(P, dtype=torch.int64, device=dev),
      "buf": torch.zeros(P, self.cfg.window, device=dev),
      "count": torch.zeros(P, dtype=torch.int64, device=dev),
      "prev": torch.zeros(P, device=dev),
      "episodes": torch.zeros(P, dtype=torch.int64, device=dev),
      "seeds": seeds.clone(),
      "beta": torch.full((P,), float(self.cfg.arms[0]), device=dev),
    }

  @torch.no_grad()
  def observe_returns(self, st, returns: torch.Tensor, mask: torch.Tensor) -> None:
    """Bandit step for the agents where mask [P] is true, given their episode returns [P]."""
    c = self.cfg
    W = c.window
    P = returns.shape[0]
    rows = torch.arange(P, device=returns.device)
    fb = returns.to(torch.float32) - st["prev"]
    slot = st["count"] % W
    buf = st["buf"].clone()
    buf[rows, slot] = fb
    n = torch.clamp(st["count"] + 1, max=W)
    valid = (torch.arange(W, device=buf.device)[None, :] < n[:, None]).to(buf.dtype)
    nf = n.to(buf.dtype)
    mean = (buf * valid).sum(1) / nf
    std = torch.sqrt((((buf - mean[:, None]) * valid) ** 2).sum(1) / nf)
    norm = torch.where(n > 1, std, torch.ones_like(std))
    f = (fb - mean) / (norm + 1e-4)
    w_arm = st["w"].gather(1, st["arm"][:, None]).squeeze(1) * c.decay
    w_arm = w_arm + c.lr * f / torch.clamp(prng.lanes(torch.exp, w_arm), min=1e-4)
    w_new = st["w"].scatter(1, st["arm"][:, None], w_arm[:, None])
    # Next arm ~ softmax(w): inverse CDF of one per-agent uniform.
    p = prng.lanes(torch.exp, w_new)
    cdf = torch.cumsum(p, dim=1) / p.sum(1, keepdim=True)
    u = prng.uniform(st["seeds"], prng.Stream.TOP_ARM, st["episodes"], (1,))
    arm_new = torch.clamp((cdf < u).sum(1), max=len(c.arms) - 1)

    m = mask.to(torch.bool)
    st["buf"].copy_(torch.where(m[:, None], buf, st["buf"]))
    st["w"].copy_(torch.where(m[:, None], w_new, st["w"]))
    st["arm"].copy_(torch.where(m, arm_new, st["arm"]))
    st["count"].add_(m.to(torch.int64))
    st["episodes"].add_(m.to(torch.int64))
    st["prev"].copy_(torch.where(m, returns.to(torch.float32), st["prev"]))
    st["beta"].copy_(self._arms_on(returns.device)[st["arm"]])


class Gpl(FixedBeta):
  """GPL's online beta (see `config.GplConfig` for the estimator, our reading of dual TD)."""

  def __init__(self, cfg: GplConfig):
    self.cfg = cfg
    self.opt = Adam(cfg.lr)

  def init_state(self, seeds):
    beta = torch.full((seeds.shape[0],), self.cfg.init_beta, device=seeds.device)
    return {"beta": beta, "opt": self.opt.init({"beta": beta}, seeds.shape[0])}

  @torch.no_grad()
  def after_critic(self, st, ctx: CriticContext) -> dict[str, torch.Tensor]:
    q_sa = ctx.q_online(ctx.obs, ctx.action).mean(dim=1)
    q_next = ctx.q_online(ctx.next_obs, ctx.next_action).mean(dim=1)
    boot = ctx.reward + ctx.gamma * ctx.not_done * (q_next - ctx.alpha[:, None] * ctx.next_logp)
    delta = (q_sa - boot).mean(dim=1)  # [P]
    # Loss -beta * delta: its gradient in beta is -delta.
    self.opt.step({"beta": st["beta"]}, {"beta": -delta}, st["opt"])
    return {"gpl_residual": delta}


class Mixed:
  """Several rules side by side in one stacked group: rule i owns agents [a_i, a_i + n_i).

  Each rule keeps its own state for its own agents; `beta` concatenates theirs. Each hook sees its
  own agents only: their returns, and for `after_critic` (GPL) `CriticContext.subset`, views of
  their critics and batches. Every op is per agent, so an agent's numbers are those it gets in a
  group of its own config.

  Args:
    parts: (rule, number of agents) in agent order.
  """

  def __init__(self, parts):
    self.parts = [(rule, int(n)) for rule, n in parts]
    starts = [0]
    for _, n in self.parts:
      starts.append(starts[-1] + n)
    self.slices = [slice(a, b) for a, b in zip(starts[:-1], starts[1:], strict=True)]

  def _each(self, st):
    return zip(self.parts, self.slices, (st[str(i)] for i in range(len(self.parts))), strict=True)

  def init_state(self, seeds: torch.Tensor) -> dict:
    if seeds.shape[0] != self.slices[-1].stop:
      raise ValueError(f"{seeds.shape[0]} seeds for a mixed rule of {self.slices[-1].stop} agents")
    pairs = enumerate(zip(self.parts, self.slices, strict=True))
    return {str(i): rule.init_state(seeds[sl]) for i, ((rule, _), sl) in pairs}

  def beta(self, st) -> torch.Tensor:
    return torch.cat([rule.beta(s) for (rule, _), _, s in self._each(st)])

  @torch.no_grad()
  def after_critic(self, st, ctx: CriticContext) -> dict[str, torch.Tensor]:
    """Each rule's hook on its own agents' critics and batches; its stats are 0 elsewhere."""
    out = {}
    P = self.slices[-1].stop
    for (rule, _), sl, s in self._each(st):
      if type(rule).after_critic is FixedBeta.after_critic:
        continue  # nothing to do (and no subset to cut)
      for k, v in rule.after_critic(s, ctx.subset(sl)).items():
        if k not in out:
          out[k] = torch.zeros(P, dtype=v.dtype, device=v.device)
        out[k][sl] = v
    return out

  def observe_returns(self, st, returns: torch.Tensor, mask: torch.Tensor) -> None:
    for (rule, _), sl, s in self._each(st):
      rule.observe_returns(s, returns[sl], mask[sl])


def build_mixed(cfgs: list[tuple[CriticTargetConfig, int]]):
  """One rule for a stacked group of (critic config, number of agents) parts in agent order.

  A single part gets its plain rule; consecutive parts with the same fixed beta are merged.
  """
  merged: list[list] = []
  for cfg, n in cfgs:
    if merged and cfg.kind in ("none", "cdq") and merged[-1][0] == cfg:
      merged[-1][1] += n
    else:
      merged.append([cfg, n])
  if len(merged) == 1:
    return build(merged[0][0])
  return Mixed([(build(cfg), n) for cfg, n in merged])


def build(cfg: CriticTargetConfig):
  """The rule for a config's critic part, chosen once."""
  if cfg.kind in ("none", "cdq"):
    return FixedBeta(cfg.beta)
  if cfg.kind == "top":
    return TopBandit(cfg.top)
  if cfg.kind == "gpl":
    return Gpl(cfg.gpl)
  raise ValueError(f"unknown critic target {cfg.kind!r}")
