"""Population SAC: P agents of one configuration updated together; mixed configs as a list of groups.

Shapes: P agents; B transitions per agent; O, A observation and action dims. Every learner tensor
leads with P (critic tensors with 2P: agent p's critics at 2p and 2p + 1).

    learner = Learner(config.parse("cdq+ln+res"), obs_dim=O, act_dim=A)
    state = learner.init_state(seeds=[0, 1, 2])            # P = 3
    state, stats = learner.update(state, batch)             # batch: dict of [P, B, ...] tensors
    if learner.schedule.due(n_updates):                     # host-side count of updates so far
      learner.schedule.apply(learner, state, batch)         # reset / ReDo (needs obs, action)
    learner.observe_returns(state, returns, ended)          # TOP's bandit, at episode ends
    action = learner.act(state, obs, counter)               # [P, E, A] behaviour actions

`update` runs, in order: target (a' ~ pi(s'), target critics), critic step, the target rule's
after-critic hook (GPL's beta), actor step, temperature step, Polyak averaging (`lerp_`). It
changes `state` in place (tensors keep their storage; the returned state is the same object) and
returns per-agent stats [P]. It has no host syncs, no data-dependent Python branches and static
shapes, so it can be captured in a CUDA graph; on CPU it runs eagerly. Regularizers were resolved
at construction: the network builder (LN, SN, CReLU), the gradient step (plain or SAM), the
optimizer (decoupled WD), the target rule (beta), the schedule (resets, ReDo).

Random draws come from per-agent counter streams (`prng`): actor noise is keyed by the agent's
seed and update count, initialization by its seed and reset count. With `torch.set_num_threads(1)`
on CPU an agent trained in a population has bit-identical parameters to the same agent trained
alone (tests/test_sac.py). That needs each agent's rows of transcendental ops to have the same
length whatever P, which holds when B * A is a multiple of 64 (B = 256 always is).

Batch keys: obs [P, B, O], action [P, B, A], reward [P, B], next_obs [P, B, O], terminated [P, B]
(float or bool; 1 = no bootstrap; truncation was handled by the replay, so a time-limit end has
terminated = 0).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from bitterwarp.trainer import config as config_lib
from bitterwarp.trainer import graphs, plasticity, prng, targets
from bitterwarp.trainer.config import AgentConfig, parse
from bitterwarp.trainer.nets import MLPSpec, StackedMLP, expand_members
from bitterwarp.trainer.optim import Adam, AdamState, GradStep, SamStep, per_member

log = logging.getLogger(__name__)

_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclasses.dataclass
class SACState:
  """All mutable state of P agents of one configuration.

  Attributes:
    seeds: agent seeds [P] (int64), the key of every random stream.
    actor: actor parameters, [P, ...].
    critic: the critic pair's parameters, [2P, ...].
    critic_target: Polyak-averaged copy of `critic`.
    critic_buffers: spectral norm's vectors of the online critics (empty without SN).
    target_buffers: spectral norm's vectors of the target critics.
    log_alpha: log temperature [P].
    actor_opt: Adam state of the actor.
    critic_opt: Adam state of the critics.
    alpha_opt: Adam state of log_alpha.
    rule: the target rule's state (beta [P]; TOP's bandit or GPL's optimizer when used).
    updates: updates done per agent [P] (int64); the counter of the update's noise streams.
    resets: full resets per agent [P] (int64); the counter of the init stream.
    redos: ReDo steps per agent [P] (int64).
  """

  seeds: torch.Tensor
  actor: dict[str, torch.Tensor]
  critic: dict[str, torch.Tensor]
  critic_target: dict[str, torch.Tensor]
  critic_buffers: dict[str, torch.Tensor]
  target_buffers: dict[str, torch.Tensor]
  log_alpha: torch.Tensor
  actor_opt: AdamState
  critic_opt: AdamState
  alpha_opt: AdamState
  rule: dict
  updates: torch.Tensor
  resets: torch.Tensor
  redos: torch.Tensor

  @property
  def P(self) -> int:
    return self.seeds.shape[0]


class Learner:
  """SAC for a group of agents: one configuration, or several stacked (`config.stack_key`).

  Args:
    cfg: the agents' configuration (`config.parse(name)`; any number of agents), or a stacked
      group: (configuration, number of agents) parts in agent order, all of one `stack_key`.
      Their critic-target rules, weight decays and schedules become per-agent values
      (`targets.build_mixed`, per-agent `Adam` decay, `plasticity.build_mixed`); each agent
      computes exactly what it would in a group of its own config.
    obs_dim: observation size O.
    act_dim: action size A (actions in [-1, 1]).
    device: torch device of every tensor.
  """

  def __init__(self, cfg, obs_dim: int, act_dim: int, device: str | torch.device = "cpu"):
    parts = [(cfg, None)] if isinstance(cfg, AgentConfig) else [(c, int(n)) for c, n in cfg]
    keys = {config_lib.stack_key(c) for c, _ in parts}
    if len(keys) != 1:
      names = ", ".join(c.name for c, _ in parts)
      raise ValueError(f"configs {names} cannot share one learner group: they differ in {_differ(parts)}")
    cfg = parts[0][0]
    self.parts = parts
    self.cfg, self.obs_dim, self.act_dim, self.device = cfg, obs_dim, act_dim, torch.device(device)
    s, net, plast = cfg.sac, cfg.network, cfg.plasticity
    crelu = plast.kind == "crelu"
    # Network regularizers are critic only; CReLU is on both networks.
    self.actor_net = StackedMLP(MLPSpec(obs_dim, s.hidden, 2 * act_dim, members=1, net_id=0, crelu=crelu))
    self.critic_net = StackedMLP(
      MLPSpec(
        obs_dim + act_dim,
        s.hidden,
        1,
        members=2,
        net_id=1,
        layer_norm=net.kind == "ln",
        crelu=crelu,
        spectral_norm=net.kind == "sn",
        ln_eps=net.ln_eps,
      )
    )

    def wd(c):
      return c.network.weight_decay if c.network.kind == "wd" else 0.0

    if len(parts) == 1:
      decay = wd(cfg)
      self.rule = targets.build(cfg.critic)
      self.schedule = plasticity.build(cfg)
    else:
      decay = [wd(c) for c, n in parts for _ in range(n)]
      self.rule = targets.build_mixed([(c.critic, n) for c, n in parts])
      self.schedule = plasticity.build_mixed(parts, self.device)
    self.actor_opt = Adam(s.lr, s.adam_betas, s.adam_eps)
    self.critic_opt = Adam(s.lr, s.adam_betas, s.adam_eps, weight_decay=decay)
    self.alpha_opt = Adam(s.lr, s.adam_betas, s.adam_eps)
    self.grad_step = SamStep(plast.sam.rho) if plast.kind == "sam" else GradStep()
    self.target_entropy = s.target_entropy(act_dim)
    self._log_std_lo, self._log_std_hi = s.log_std_bounds

  @property
  def n_agents(self) -> int | None:
    """Agents of a stacked group (None: a single config, any number)."""
    return None if self.parts[0][1] is None else sum(n for _, n in self.parts)

  # -- state --------------------------------------------------------------------------------

  def init_state(self, seeds: Sequence[int] | torch.Tensor) -> SACState:
    """Fresh agents, one per seed (a stacked group: one per agent, in agent order)."""
    seeds = torch.as_tensor(seeds, dtype=torch.int64, device=self.device).reshape(-1)
    P = seeds.shape[0]
    if self.n_agents is not None and P != self.n_agents:
      raise ValueError(f"{P} seeds for a stacked group of {self.n_agents} agents")
    zero = torch.zeros(P, dtype=torch.int64, device=self.device)
    actor = self.actor_net.init(seeds, zero)
    critic = self.critic_net.init(seeds, zero)
    target = {k: v.clone() for k, v in critic.items()}
    for t in (*actor.values(), *critic.values()):
      t.requires_grad_(True)
    cbuf = self.critic_net.init_buffers(seeds, zero)
    log_alpha = torch.full((P,), math.log(self.cfg.sac.init_temperature), device=self.device)
    return SACState(
      seeds=seeds,
      actor=actor,
      critic=critic,
      critic_target=target,
      critic_buffers=cbuf,
      target_buffers={k: v.clone() for k, v in cbuf.items()},
      log_alpha=log_alpha,
      actor_opt=self.actor_opt.init(actor, P),
      critic_opt=self.critic_opt.init(critic, P),
      alpha_opt=self.alpha_opt.init({"log_alpha": log_alpha}, P),
      rule=self.rule.init_state(seeds),
      updates=zero.clone(),
      resets=zero.clone(),
      redos=zero.clone(),
    )

  # -- networks -----------------------------------------------------------------------------

  def _policy(self, params, obs: torch.Tensor, eps: torch.Tensor):
    """Reparameterized tanh-Gaussian sample and its log-probability: ([P, B, A], [P, B])."""
    out = self.actor_net.forward(params, {}, obs)
    mu, raw = out.split(self.act_dim, dim=-1)
    lo, hi = self._log_std_lo, self._log_std_hi
    log_std = lo + 0.5 * (hi - lo) * (torch.tanh(raw) + 1.0)
    u = mu + torch.exp(log_std) * eps
    logp = (-0.5 * eps.pow(2) - log_std - _HALF_LOG_2PI).sum(-1)
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
    logp = logp - (2.0 * (_LOG2 - u - F.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), logp

  def q_values(self, params, buffers, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Both critics: obs [P, B, O], action [P, B, A] -> [P, 2, B]."""
    P, B = obs.shape[:2]
    x = expand_members(torch.cat([obs, action], dim=-1), 2)
    return self.critic_net.forward(params, buffers, x).view(P, 2, B)

  def critic_features(self, state: SACState, obs: torch.Tensor, action: torch.Tensor):
    """Online critics' hidden activations, for metrics: list of [2P, B, width] (no grad)."""
    with torch.no_grad():
      x = expand_members(torch.cat([obs, action], dim=-1), 2)
      return self.critic_net.forward(state.critic, state.critic_buffers, x, collect=True)[1]

  @torch.no_grad()
  def act(self, state: SACState, obs: torch.Tensor, counter) -> torch.Tensor:
    """Behaviour actions [P, E, A] for obs [P, E, O]; noise keyed by (seed, counter [P] or int)."""
    eps = prng.normal(state.seeds, prng.Stream.ACT, counter, (*obs.shape[1:-1], self.act_dim))
    return self._policy(state.actor, obs, eps)[0]

  @torch.no_grad()
  def act_deterministic(self, state: SACState, obs: torch.Tensor) -> torch.Tensor:
    """Evaluation actions tanh(mean) [P, E, A]."""
    mu = self.actor_net.forward(state.actor, {}, obs)[..., : self.act_dim]
    return torch.tanh(mu)

  # -- the update ---------------------------------------------------------------------------

  def update(self, state: SACState, batch: dict[str, torch.Tensor]):
    """One SAC update of every agent. Returns (state, stats) with stats of shape [P]."""
    s = self.cfg.sac
    obs, act, nobs = batch["obs"], batch["action"], batch["next_obs"]
    P, B = obs.shape[:2]
    rew = batch["reward"].reshape(P, B).to(obs.dtype)
    not_done = 1.0 - batch["terminated"].reshape(P, B).to(obs.dtype)
    alpha = prng.lanes(torch.exp, state.log_alpha)
    beta = self.rule.beta(state.rule).clone()

    # Target: y = r + gamma (1 - d) (mean - beta std of Q_targ(s', a') - alpha log pi(a'|s')).
    with torch.no_grad():
      eps_t = prng.normal(state.seeds, prng.Stream.TARGET_NOISE, state.updates, (B, self.act_dim))
      a2, logp2 = self._policy(state.actor, nobs, eps_t)
      self.critic_net.sn_step(state.critic_target, state.target_buffers)
      qt = self.q_values(state.critic_target, state.target_buffers, nobs, a2)
      y = rew + s.gamma * not_done * (targets.penalized(qt, beta) - alpha[:, None] * logp2)

    # Critic step.
    self.critic_net.sn_step(state.critic, state.critic_buffers)

    def critic_loss(p):
      q = self.q_values(p, state.critic_buffers, obs, act)
      return (q - y[:, None, :]).pow(2).mean(dim=-1).sum(dim=1), q

    closs, q, cg, cnorm = self.grad_step(critic_loss, state.critic, P)
    self.critic_opt.step(state.critic, cg, state.critic_opt)

    ctx = targets.CriticContext(
      q_online=lambda o, a: self.q_values(state.critic, state.critic_buffers, o, a),
      obs=obs,
      action=act,
      reward=rew,
      next_obs=nobs,
      next_action=a2,
      next_logp=logp2,
      not_done=not_done,
      alpha=alpha,
      gamma=s.gamma,
      restrict=lambda sl: functools.partial(
        self.q_values, _member_rows(state.critic, sl), _member_rows(state.critic_buffers, sl)
      ),
    )
    rule_stats = self.rule.after_critic(state.rule, ctx)

    # Actor step: maximize (mean - beta std)(Q(s, a)) - alpha log pi(a|s), a ~ pi(s).
    eps_a = prng.normal(state.seeds, prng.Stream.ACTOR_NOISE, state.updates, (B, self.act_dim))

    def actor_loss(p):
      a, logp = self._policy(p, obs, eps_a)
      qa = self.q_values(state.critic, state.critic_buffers, obs, a)
      return (alpha[:, None] * logp - targets.penalized(qa, beta)).mean(dim=-1), logp

    aloss, logp, ag, anorm = self.grad_step(actor_loss, state.actor, P)
    self.actor_opt.step(state.actor, ag, state.actor_opt)

    # Temperature step on -log_alpha * (log pi + target entropy): gradient -(mean log pi + H).
    logp = logp.detach()
    g_alpha = -(logp.mean(dim=-1) + self.target_entropy)
    self.alpha_opt.step({"log_alpha": state.log_alpha}, {"log_alpha": g_alpha}, state.alpha_opt)

    with torch.no_grad():
      for k, t in state.critic_target.items():
        t.lerp_(state.critic[k], s.tau)
    state.updates.add_(1)

    stats = {
      "critic_loss": closs.detach(),
      "actor_loss": aloss.detach(),
      "alpha": alpha,
      "beta": beta,
      "q_mean": q.detach().mean(dim=(1, 2)),
      "entropy": -logp.mean(dim=-1),
      "critic_grad_norm": cnorm,
      "actor_grad_norm": anorm,
      **rule_stats,
    }
    return state, stats

  # -- hooks for the loop -------------------------------------------------------------------

  def observe_returns(self, state: SACState, returns: torch.Tensor, mask: torch.Tensor) -> None:
    """Episode returns [P] of the agents where mask [P] is true (their episode just ended).

    Drives TOP's bandit; a no-op for the other target rules.
    """
    self.rule.observe_returns(state.rule, returns, mask)

  def _mask(self, state, mask):
    if mask is None:
      return torch.ones(state.P, dtype=torch.bool, device=self.device)
    return mask.to(device=self.device, dtype=torch.bool)

  @torch.no_grad()
  def reset_agents(self, state: SACState, mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Full reset of the agents where mask [P] is true (see `config.ResetConfig`)."""
    mask = self._mask(state, mask)
    cnt = state.resets + mask.to(torch.int64)
    fresh_a = self.actor_net.init(state.seeds, cnt)
    fresh_c = self.critic_net.init(state.seeds, cnt)
    fresh_b = self.critic_net.init_buffers(state.seeds, cnt)
    for cur, fresh in (
      (state.actor, fresh_a),
      (state.critic, fresh_c),
      (state.critic_target, fresh_c),
      (state.critic_buffers, fresh_b),
      (state.target_buffers, fresh_b),
    ):
      for k, t in cur.items():
        t.copy_(torch.where(per_member(mask, t), fresh[k], t))
    init_log_alpha = math.log(self.cfg.sac.init_temperature)
    state.log_alpha.masked_fill_(mask, init_log_alpha)
    self.actor_opt.reset(state.actor_opt, mask)
    self.critic_opt.reset(state.critic_opt, mask)
    self.alpha_opt.reset(state.alpha_opt, mask)
    state.resets.copy_(cnt)
    return {"reset": mask.to(torch.float32)}

  @torch.no_grad()
  def recycle_dormant(self, state, obs, action, tau: float, mask=None) -> dict[str, torch.Tensor]:
    """ReDo on actor and critics of the agents where mask [P] is true, scored on (obs, action)."""
    mask = self._mask(state, mask)
    cnt = (1 << 40) + state.redos  # a counter range of its own, apart from the resets'
    _, fa = self.actor_net.forward(state.actor, {}, obs, collect=True)
    x = expand_members(torch.cat([obs, action], dim=-1), 2)
    _, fc = self.critic_net.forward(state.critic, state.critic_buffers, x, collect=True)
    out = {}
    for name, net, params, feats, opt, ost in (
      ("actor", self.actor_net, state.actor, fa, self.actor_opt, state.actor_opt),
      ("critic", self.critic_net, state.critic, fc, self.critic_opt, state.critic_opt),
    ):
      m = mask.repeat_interleave(net.spec.members)[:, None]
      dormant = [plasticity.dormant_units(f, tau, net.spec.crelu) & m for f in feats]
      fresh = net.init(state.seeds, cnt)
      take, zero = plasticity.recycle_masks(net.spec, dormant)
      for k, mk in take.items():
        params[k].copy_(torch.where(mk, fresh[k], params[k]))
      for k, mk in zero.items():
        params[k].masked_fill_(mk, 0.0)
      touched = dict(take)  # Adam moments of every written weight are zeroed
      for k, mk in zero.items():
        touched[k] = touched[k] | mk if k in touched else mk
      opt.zero_moments(ost, touched)
      n = sum(d.reshape(state.P, -1).sum(dim=1) for d in dormant)
      out[f"recycled_{name}"] = n.to(torch.float32)
    state.redos.add_(mask.to(torch.int64))
    return out


def _member_rows(tensors: dict[str, torch.Tensor], sl: slice, members: int = 2) -> dict[str, torch.Tensor]:
  """Views of agents [sl] in [P * members, ...] stacked tensors (agent p's members at p * members + j)."""
  return {k: t[sl.start * members : sl.stop * members] for k, t in tensors.items()}


def _differ(parts) -> str:
  """The parts of `config.stack_key` in which the configs of parts differ."""
  keys = [config_lib.stack_key(c) for c, _ in parts]
  return ", ".join(name for i, (name, _) in enumerate(keys[0]) if len({k[i][1] for k in keys}) > 1)


def compiled_update(learner: Learner) -> graphs.Compiled:
  """`learner.update` through `torch.compile` (inductor, one graph with no breaks).

  The forward and backward passes, the optimizer steps and the random-number hashing of an update
  are traced as one graph (`torch.autograd.grad` included), and inductor fuses its elementwise
  chains. On CUDA that is far fewer kernel launches than eager's several hundred. Results equal
  eager's to float rounding, not bit for bit. The first call compiles: about a minute on a CPU.
  A compile that fails falls back to the eager update, once and with a warning (`graphs.Compiled`).
  """
  return graphs.Compiled(learner.update, "the update", autograd=True)


class Population:
  """Agents of several configurations: one `Learner` and `SACState` per group.

  Args:
    groups: (config, seeds) per group; config is a name, an AgentConfig, or a stacked group's
      list of (name or AgentConfig, number of agents) parts (`Learner`), seeds then one per agent.
    obs_dim: observation size.
    act_dim: action size.
    device: torch device.
    compile: run each group's update through `compiled_update` (equal to eager up to rounding).
  """

  def __init__(self, groups, obs_dim: int, act_dim: int, device="cpu", compile: bool = False):
    self.learners, self.states = [], []
    for cfg, seeds in groups:
      if isinstance(cfg, str):
        cfg = parse(cfg)
      elif not isinstance(cfg, AgentConfig):
        cfg = [(parse(c) if isinstance(c, str) else c, n) for c, n in cfg]
      learner = Learner(cfg, obs_dim, act_dim, device)
      self.learners.append(learner)
      self.states.append(learner.init_state(seeds))
    self._update = [compiled_update(ln) if compile else ln.update for ln in self.learners]

  def compile_errors(self) -> dict[int, str]:
    """Per group whose `torch.compile` failed (it runs eagerly), the reason (`graphs.Compiled.error`)."""
    return {g: up.error for g, up in enumerate(self._update) if getattr(up, "error", "")}

  def update(self, batches: Sequence[dict[str, torch.Tensor]], streams=None) -> list[dict[str, torch.Tensor]]:
    """One update of every group; batches[g] holds group g's [P_g, B, ...] tensors.

    With `streams` (`graphs.group_streams`), each group's update runs on its own CUDA stream.
    """
    fns = [
      functools.partial(lambda up, st, b: up(st, b)[1], up, st, b)
      for up, st, b in zip(self._update, self.states, batches, strict=True)
    ]
    return graphs.fork(fns, streams)

  def schedules_due(self, n_updates: int) -> bool:
    """Whether any group has a schedule due after update number n_updates."""
    return any(ln.schedule.due(n_updates) for ln in self.learners)

  def after_update(self, n_updates: int, batches) -> list[dict[str, torch.Tensor]]:
    """Runs the schedules due after update number n_updates (resets, ReDo)."""
    return [
      ln.schedule.run(ln, st, b, n_updates)
      for ln, st, b in zip(self.learners, self.states, batches, strict=True)
    ]
