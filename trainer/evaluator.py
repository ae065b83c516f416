"""The study's per-agent metrics at an evaluation point (Nauman et al. 2024), population-batched.

Every function works on one group (one `Learner` and its `SACState` of P agents) and returns
tensors [P]; the loop concatenates the groups in agent order. Nothing here changes the learner's
state: the spectral norm's power iteration is not advanced, the replay's own sample counter is not
used (samples are drawn with explicit counters), and noise comes from counter ranges of their own.

Definitions (what each logged column is):

- `return`: mean undiscounted return of `eval_episodes` episodes of the deterministic policy
  tanh(mean) on evaluation worlds that never feed a replay (`return_std`: their population std).
- `success` (MetaWorld; NaN on DMC): the fraction of those episodes that succeeded, the standard
  MetaWorld score. An episode succeeds if `world.torch.success` (metaworld's `info["success"]`)
  was 1 after any of its steps: metaworld 3.1.1's `evaluation.evaluation` ends an evaluation
  episode at its first success (`toggle_terminate_on_success`) and counts that step's flag, and
  the study authors' MetaWorld evaluation (BRO's jaxrl/envs/metaworld_gym.py, `goal > 0`) counts
  any step. The episode is not cut at success here: `return` is over the full time limit, as the
  agent is trained (metaworld's evaluation would stop the return at the first success).
- Overestimation (`Evaluator`): K states per agent are taken from live evaluation episodes, state
  k from episode k at control step t_k = k * (T // 2) // K (the first half of the episode, T the
  time limit). At s_k one action a_k ~ pi(.|s_k) is drawn from the stochastic policy; each state is
  copied (`World.save` / `World.restore(state, index)`) into R rollout worlds, which take a_k first
  and then follow the stochastic policy to the time limit. With tau the step from s_k:
    soft return  G = sum_tau gamma^tau r_tau - alpha sum_{tau >= 1} gamma^tau log pi(a_tau|s_tau)
    plain return G0 = sum_tau gamma^tau r_tau
  (the soft return is what the critic's target estimates: r + gamma (Q(s', a') - alpha log pi)).
  `overestimation` = mean_k [Q(s_k, a_k) - mean_R G], Q the critics' ensemble mean (online
  critics); `overestimation_plain` uses G0. `q_states`, `mc_soft_return`, `mc_return` are the
  three means over k. The rollouts stop at the time limit where the critic would still bootstrap,
  which is why the states come from the first half (gamma^500 < 0.007).
- Overfitting (`learner_metrics`): `td_val` / `td_train`, the mean squared TD error
  (`kernels.metrics.td_error_mean`) of both online critics against the update's own target
  (target critics, the agent's beta, entropy term; a' ~ pi(s')) on `metric_batch` transitions of
  the validation replay and of the training replay. The ratio is `overfitting`.
- `dormant_ratio`: Sokar et al.'s tau-dormant fraction of all hidden units of both online
  critics (`kernels.metrics.dormant_ratio`, tau = `kernels.metrics.DORMANT_TAU` = 0.025) on the
  training batch's (s, a); under CReLU the 2H concatenated outputs are the units.
- `srank`: Kumar et al.'s srank (delta = 0.01) of the last hidden layer's features
  ([batch, width]) of each critic, averaged over the pair.
- `critic_param_norm`, `actor_param_norm`: L2 norm over all parameters of the agent's critic pair
  (LayerNorm gains included) and of its actor (`kernels.metrics.l2_norm`).
- `critic_grad_norm`, `actor_grad_norm`: L2 norm of the gradients of the update's critic loss and
  actor loss at the current parameters, on the training batch (not the last update's batch).
"""

from __future__ import annotations

import numpy as np
import torch

from bitterwarp.kernels import metrics as km
from bitterwarp.kernels.world import World
from bitterwarp.trainer import graphs, prng, targets

# Counter ranges of the metric draws (the loop's own draws use counters < 2^40).
METRIC_COUNTER = 3 << 40
ROLLOUT_COUNTER = 4 << 40
_ROLLOUT_STRIDE = 1 << 24  # counters per evaluation point in the rollout range


def _agent_rows(tensors, P: int) -> list[torch.Tensor]:
  """Stacked tensors [P * members, ...] as [P, -1] views: agent p's members are contiguous."""
  return [t.detach().reshape(P, -1) for t in tensors]


def _finite_or_zero(f: torch.Tensor) -> torch.Tensor:
  """Features [M, B, W] with non-finite networks zeroed (an SVD of inf/NaN would raise)."""
  ok = torch.isfinite(f).flatten(1).all(dim=1)
  return torch.where(ok[:, None, None], f, 0.0)


def _target(learner, state, batch, counter):
  """The update's critic target y [P, B] (no gradient), with a' noise keyed by `counter`."""
  s = learner.cfg.sac
  obs, nobs = batch["obs"], batch["next_obs"]
  P, B = obs.shape[:2]
  rew = batch["reward"].reshape(P, B).to(obs.dtype)
  not_done = 1.0 - batch["terminated"].reshape(P, B).to(obs.dtype)
  alpha = torch.exp(state.log_alpha)
  beta = learner.rule.beta(state.rule)
  with torch.no_grad():
    eps = prng.normal(state.seeds, prng.Stream.TARGET_NOISE, counter, (B, learner.act_dim))
    a2, logp2 = learner._policy(state.actor, nobs, eps)
    qt = learner.q_values(state.critic_target, state.target_buffers, nobs, a2)
    return rew + s.gamma * not_done * (targets.penalized(qt, beta) - alpha[:, None] * logp2)


def td_errors(learner, state, batch, counter) -> torch.Tensor:
  """TD errors Q(s, a) - y of both online critics, flattened: [P, 2 B]."""
  y = _target(learner, state, batch, counter)
  with torch.no_grad():
    q = learner.q_values(state.critic, state.critic_buffers, batch["obs"], batch["action"])
  return (q - y[:, None, :]).reshape(q.shape[0], -1)


def learner_metrics(learner, state, train_batch, val_batch, counter: int) -> dict[str, torch.Tensor]:
  """Overfitting, dormant ratio, srank, parameter and gradient norms of one group: name -> [P].

  Args:
    learner: the group's `Learner`.
    state: its `SACState`.
    train_batch: transitions from the training replay, [P, B, ...].
    val_batch: transitions from the validation replay, [P, B, ...].
    counter: the evaluation point's noise counter (a' and actor samples).
  """
  P = state.P
  obs, act = train_batch["obs"], train_batch["action"]
  out = {}

  # Critic loss and its gradient, as in the update: sum over the pair of the mean squared TD.
  y = _target(learner, state, train_batch, counter)
  params = list(state.critic.values())
  q = learner.q_values(state.critic, state.critic_buffers, obs, act)
  td = q - y[:, None, :]
  cgrad = torch.autograd.grad(td.pow(2).mean(dim=-1).sum(), params)
  td_train = km.td_error_mean(td.detach().reshape(P, -1))
  td_val = km.td_error_mean(td_errors(learner, state, val_batch, counter))
  out["td_train"], out["td_val"] = td_train, td_val
  out["overfitting"] = td_val / td_train

  # Actor loss: alpha log pi(a|s) - (mean - beta std) Q(s, a), a ~ pi(s).
  alpha = torch.exp(state.log_alpha).detach()
  beta = learner.rule.beta(state.rule)
  eps = prng.normal(state.seeds, prng.Stream.ACTOR_NOISE, counter, (obs.shape[1], learner.act_dim))
  aparams = list(state.actor.values())
  a, logp = learner._policy(state.actor, obs, eps)
  qa = learner.q_values(state.critic, state.critic_buffers, obs, a)
  aloss = (alpha[:, None] * logp - targets.penalized(qa, beta)).mean(dim=-1)
  agrad = torch.autograd.grad(aloss.sum(), aparams)

  out["critic_param_norm"] = km.l2_norm(_agent_rows(params, P))
  out["actor_param_norm"] = km.l2_norm(_agent_rows(aparams, P))
  out["critic_grad_norm"] = km.l2_norm(_agent_rows(cgrad, P))
  out["actor_grad_norm"] = km.l2_norm(_agent_rows(agrad, P))

  # Dormant units of both critics' hidden layers, and srank of the last one (per critic [2P]).
  feats = [_finite_or_zero(f) for f in learner.critic_features(state, obs, act)]
  ratio, _ = km.dormant_ratio(feats, tau=km.DORMANT_TAU)
  out["dormant_ratio"] = ratio.view(P, 2).mean(dim=1)
  out["srank"] = km.srank(feats[-1]).to(torch.float32).view(P, 2).mean(dim=1)
  out["alpha"] = alpha
  out["beta"] = beta.detach().clone()
  return out


class Evaluator:
  """Evaluation returns and overestimation of a population, on worlds of their own.

  Evaluation world: P * n_episodes worlds, agent-major (agent p's episode j is world p n + j),
  reset at every evaluation point with a seed of that point. Rollout world: P * K * R worlds
  (agent p's state k, rollout r is world (p K + k) R + r). Neither ever feeds a replay.

  Args:
    task: the task (`bitterwarp.tasks.make`).
    agent_seeds: the P agents' seeds; they key the evaluation episodes (seed s, episode k: s * n + k).
    n_episodes: evaluation episodes per agent.
    n_states: K, states per agent for the overestimation (<= n_episodes; 0 turns it off).
    n_rollouts: R, Monte-Carlo rollouts per state.
    device: Warp device.
    episode_len: the time limit (None: the task's).
    gamma: discount of the Monte-Carlo returns.
  """

  def __init__(
    self, task, agent_seeds, n_episodes, n_states, n_rollouts, device, episode_len, gamma, cuda_graphs=True
  ):
    if not 0 <= n_states <= n_episodes:
      raise ValueError(f"need 0 <= overestimation states ({n_states}) <= eval episodes ({n_episodes})")
    npop = len(agent_seeds)
    self.P, self.n, self.K, self.R, self.gamma = npop, n_episodes, n_states, n_rollouts, gamma
    self.suite = task.SUITE
    self.cuda_graphs = cuda_graphs
    # Evaluation episodes keyed by (agent seed, episode): independent of the agent's position.
    keys = [s * n_episodes + k for s in agent_seeds for k in range(n_episodes)]
    self.world = World(task, npop * n_episodes, device=device, seed=0, episode_len=episode_len, rng_keys=keys)
    self.T = self.world.episode_len
    if self.K and self.T // 2 < self.K:
      raise ValueError(f"episode length {self.T} too short for {self.K} distinct first-half states")
    self.rollout = None
    if self.K and n_rollouts:
      self.rollout = World(task, npop * self.K * n_rollouts, device=device, seed=0, episode_len=episode_len)
    # t_k: distinct control steps in the first half of the episode.
    self.times = [k * (self.T // 2) // max(self.K, 1) for k in range(self.K)]
    self._bound = None  # (population, groups, streams) the static buffers and graphs were made for

  def _actions(self, population, groups, obs, fn, streams=None) -> torch.Tensor:
    """fn(learner, state, obs_g) -> [P_g, W, A] for each group; obs [P, W, O] -> [P, W, A]."""
    fns = [
      (lambda ln=ln, st=st, o=obs[sl]: fn(ln, st, o))
      for ln, st, sl in zip(population.learners, population.states, groups, strict=True)
    ]
    return torch.cat(graphs.fork(fns, streams), dim=0)

  def _bind(self, population, groups, streams, dev) -> None:
    """Static buffers and the per-step `graphs.Graphed` parts, made once for this population."""
    key = (id(population), tuple((g.start, g.stop) for g in groups))
    if self._bound is not None:
      if self._bound != key:
        raise ValueError("an Evaluator serves one population and grouping")
      return
    self._bound = key
    w, P, n = self.world, self.P, self.n
    f64, on = {"dtype": torch.float64, "device": dev}, self.cuda_graphs
    self._ret = torch.zeros(P * n, **f64)
    self._alive = torch.ones(P * n, dtype=torch.bool, device=dev)
    self._succeeded = torch.zeros(P * n, dtype=torch.bool, device=dev)
    self._live_w = torch.ones(P * n, 1, dtype=torch.bool, device=dev)
    self._act = torch.zeros(P * n, w.spec.act_dim, device=dev)

    def eval_act():
      obs = w.torch.obs.view(P, n, w.spec.obs_dim)
      act = self._actions(population, groups, obs, lambda ln, st, o: ln.act_deterministic(st, o), streams)
      self._act.copy_(torch.where(self._live_w, act.reshape(P * n, -1), 0.0))

    def eval_acc():
      self._ret.add_(w.torch.reward.to(torch.float64) * self._alive)
      self._succeeded.logical_or_((w.torch.success > 0) & self._alive)  # the step's flag, before reset
      self._alive.logical_and_(~w.torch.done)

    self._g_eval_act = graphs.Graphed(eval_act, dev, enabled=on, name="eval_act")
    self._g_eval_acc = graphs.Graphed(eval_acc, dev, enabled=on, name="eval_acc")
    if self.rollout is None:
      return
    rw, K, R = self.rollout, self.K, self.R
    nw, act_dim, obs_dim = P * K * R, rw.spec.act_dim, rw.spec.obs_dim
    self._soft = torch.zeros(nw, **f64)
    self._plain = torch.zeros(nw, **f64)
    self._r_alive = torch.ones(nw, dtype=torch.bool, device=dev)
    self._r_live = torch.ones(nw, 1, dtype=torch.bool, device=dev)
    self._r_act = torch.zeros(nw, act_dim, device=dev)
    self._alpha = torch.zeros(nw, **f64)
    self._disc = torch.ones((), **f64)
    self._ctr = torch.zeros((), dtype=torch.int64, device=dev)

    def roll_policy():
      obs = rw.torch.obs.view(P, K * R, obs_dim)
      fns = [
        (
          lambda ln=ln, st=st, o=obs[sl]: ln._policy(
            st.actor, o, prng.normal(st.seeds, prng.Stream.ACT, self._ctr, (K * R, act_dim))
          )
        )
        for ln, st, sl in zip(population.learners, population.states, groups, strict=True)
      ]
      pairs = graphs.fork(fns, streams)
      act = torch.cat([a for a, _ in pairs]).reshape(nw, act_dim)
      logp = torch.cat([lp for _, lp in pairs]).reshape(nw).to(torch.float64)
      self._soft.sub_(torch.where(self._r_alive, self._alpha * self._disc * logp, 0.0))
      self._r_act.copy_(torch.where(self._r_live, act, 0.0))

    def roll_acc():
      r = rw.torch.reward.to(torch.float64)
      self._soft.add_(torch.where(self._r_alive, self._disc * r, 0.0))
      self._plain.add_(torch.where(self._r_alive, self._disc * r, 0.0))
      self._r_alive.logical_and_(~rw.torch.done)
      self._disc.mul_(self.gamma)
      self._ctr.add_(1)

    self._g_roll_policy = graphs.Graphed(roll_policy, dev, enabled=on, name="rollout_policy")
    self._g_roll_acc = graphs.Graphed(roll_acc, dev, enabled=on, name="rollout_acc")

  def run(self, population, groups, eval_index: int, live: torch.Tensor, seed: int, streams=None):
    """Evaluates every agent; see `run_steps` (this runs it to the end)."""
    return graphs.run_to_end(self.run_steps(population, groups, eval_index, live, seed, streams))

  def run_steps(
    self, population, groups, eval_index: int, live: torch.Tensor, seed: int, streams=None, every: int = 8
  ):
    """Evaluates every agent; agents with live[p] false act with zeros (their metrics are junk).

    A generator: yields every `every` world steps, so a caller can interleave other work (other
    trainers' iterations, `loop.run_together`); returns the metrics.

    Args:
      population: the `Population` (always the same one: buffers and graphs are made for it).
      groups: the slice of agents of each group, in order.
      eval_index: the evaluation point's index (keys the stochastic rollouts' noise).
      live: [P] bool.
      seed: the evaluation worlds' seed for this point.
      streams: one CUDA stream per group (`graphs.group_streams`), or None.

    Returns:
      name -> [P] float32 on the learner device: return, return_std, success (NaN unless
      MetaWorld) and, with K > 0, overestimation, overestimation_plain, q_states, mc_soft_return,
      mc_return.
    """
    # Grad mode is global: no_grad is entered around the work between yields, never across one
    # (the interleaved trainers' updates need autograd).
    return (yield from self._run_steps(population, groups, eval_index, live, seed, streams, every))

  def _run_steps(self, population, groups, eval_index, live, seed, streams, every):
    w, P, n, T = self.world, self.P, self.n, self.T
    self._bind(population, groups, streams, live.device)
    w.reset(seed=seed)
    self._ret.zero_()
    self._alive.fill_(True)
    self._succeeded.fill_(False)
    self._live_w.copy_(live.repeat_interleave(n)[:, None])
    snaps = {}
    for t in range(T):
      with torch.no_grad():
        if t in self.times:
          snaps[t] = w.save()
        self._g_eval_act()
        w.step(self._act)
        self._g_eval_acc()
      if t % every == every - 1:
        yield
    ret = self._ret.view(P, n)
    out = {"return": ret.mean(dim=1), "return_std": ret.std(dim=1, correction=0)}
    if self.suite == "metaworld":
      out["success"] = self._succeeded.view(P, n).to(torch.float64).mean(dim=1)
    else:
      out["success"] = torch.full((P,), float("nan"), dtype=torch.float64, device=ret.device)
    if self.rollout is not None:
      out.update((yield from self._overestimation(population, groups, snaps, eval_index, live, every)))
    return {k: v.to(device=live.device, dtype=torch.float32) for k, v in out.items()}

  def _overestimation(self, population, groups, snaps, eval_index, live, every):
    rw, P, n, K, R, T = self.rollout, self.P, self.n, self.K, self.R, self.T
    nw = P * K * R
    src = np.arange(nw) // R  # (p K + k)
    src = (src // K) * n + src % K  # eval world p n + k
    for k, t in enumerate(self.times):
      index = np.where((np.arange(nw) // R) % K == k, src, -1)
      rw.restore(snaps[t], index)
    dev = live.device
    obs_dim, act_dim = rw.spec.obs_dim, rw.spec.act_dim
    s0 = rw.torch.obs.view(P, K, R, obs_dim)[:, :, 0].to(dev)  # [P, K, O]
    counter0 = ROLLOUT_COUNTER + eval_index * _ROLLOUT_STRIDE
    first, q_sa, alphas = [], [], []
    for ln, st, sl in zip(population.learners, population.states, groups, strict=True):
      with torch.no_grad():
        eps = prng.normal(st.seeds, prng.Stream.ACT, counter0, (K, act_dim))
        a0, _ = ln._policy(st.actor, s0[sl], eps)
        first.append(a0)
        q_sa.append(ln.q_values(st.critic, st.critic_buffers, s0[sl], a0).mean(dim=1))  # [P_g, K]
        alphas.append(torch.exp(st.log_alpha))
    a0 = torch.cat(first)  # [P, K, A]
    q_sa = torch.cat(q_sa).to(torch.float64)
    self._alpha.copy_(torch.cat(alphas).to(torch.float64).repeat_interleave(K * R))  # [P K R]
    self._soft.zero_()
    self._plain.zero_()
    self._r_alive.fill_(True)
    self._r_live.copy_(live.repeat_interleave(K * R)[:, None])
    self._disc.fill_(1.0)
    self._ctr.fill_(counter0)
    for tau in range(T - min(self.times)):
      with torch.no_grad():
        if tau == 0:
          act = a0[:, :, None, :].expand(P, K, R, act_dim).reshape(nw, act_dim)
          self._r_act.copy_(torch.where(self._r_live, act, 0.0))
        else:
          self._g_roll_policy()
        rw.step(self._r_act)
        self._g_roll_acc()
      if tau % every == every - 1:
        yield
    mc_soft = self._soft.view(P, K, R).mean(dim=2)
    mc_plain = self._plain.view(P, K, R).mean(dim=2)
    return {
      "overestimation": (q_sa - mc_soft).mean(dim=1),
      "overestimation_plain": (q_sa - mc_plain).mean(dim=1),
      "q_states": q_sa.mean(dim=1),
      "mc_soft_return": mc_soft.mean(dim=1),
      "mc_return": mc_plain.mean(dim=1),
    }
