"""Agent configurations: SAC hyperparameters and the study's 80 regularizer combinations.

A configuration is named `critic+network+plasticity`:

- critic (target rule, both critics of the pair): `none`, `cdq`, `top`, `gpl`;
- network (critic only, as the study says): `none`, `ln`, `sn`, `wd`;
- plasticity (actor and critic): `none`, `res`, `crelu`, `sam`, and the study's extra `redo`.

4 x 4 x 4 combinations of the first four plasticity choices, plus `redo` with each critic and
network choice: 64 + 16 = 80 names, listed by `all_config_names()`. `parse(name)` checks a name
before anything is built.

The study (Nauman et al., "Overestimation, Overfitting, and Plasticity in Actor-Critic: the Bitter
Lesson of Reinforcement Learning", ICML 2024) gives the SAC hyperparameters of `SACConfig`. It
gives none of the regularizers' own hyperparameters; those below come from the paper that
introduced each method, with the paper and value named in each class's docstring. Where we could
not check a value against the paper's text, the docstring says "our reading".

How values were checked (2026-12-13, stored public copies, not the live papers):
- TOP: the bandit below matches a public `ExpWeights` implementation commented as "the bandit of
  the tactical optimism and pessimism paper" (arms [0, 1], lr 0.1, window 5, decay 0.9).
- ReDo: Sokar et al.'s values (SAC: recycle every 200,000 gradient steps, tau = 0; tau = 0.025 for
  DQN) were read from a third-party analysis of google/dopamine `labs/redo` and the paper's tables.
- Reset interval, SAM rho, WD strength, GPL's estimator and initial beta: from memory of the papers,
  not verified here; marked "our reading".
"""

from __future__ import annotations

import dataclasses
import fnmatch
import itertools

CRITIC_CHOICES = ("none", "cdq", "top", "gpl")
NETWORK_CHOICES = ("none", "ln", "sn", "wd")
PLASTICITY_CHOICES = ("none", "res", "crelu", "sam", "redo")

# Clipped double Q-learning (CDQ; Fujimoto et al. 2018) as a critic-target rule: the target is
# mean - beta * std over the critic pair with the population std |q1 - q2| / 2, so beta = 1 gives
# mean - |q1 - q2| / 2 = min(q1, q2), the CDQ target (`trainer.targets.penalized`). With the
# unbiased std (torch.std's default, |q1 - q2| / sqrt(2)) beta = 1 would penalize more than CDQ.
CDQ_BETA = 1.0

# Evaluation points a run's score averages (the study's report: the mean of the last 10); a run
# with fewer is not scored.
SCORE_POINTS = 10


@dataclasses.dataclass(frozen=True)
class SACConfig:
  """The study's SAC hyperparameters (Nauman et al. 2024, appendix table).

  Attributes:
    hidden: hidden layer widths of actor and critics (two layers of 256, ReLU).
    lr: Adam learning rate of actor, critics and temperature.
    batch_size: transitions per agent per update.
    gamma: discount.
    tau: Polyak rate of the target critics (target <- target + tau * (online - target)).
    init_temperature: initial entropy temperature alpha.
    target_entropy_scale: target entropy = target_entropy_scale * |A|. The study's table prints
      "|A|/2"; the negative sign (-|A|/2, as in SAC's -|A| heuristic) is our reading.
    random_steps: initial uniform-random environment steps per agent before learning.
    replay_ratio: gradient updates per environment step of an agent (2 and 16 in the study).
    adam_betas: Adam's (beta1, beta2); torch's defaults, as the study names only "Adam".
    adam_eps: Adam's epsilon; torch's default.
    log_std_bounds: the actor's log-std range, reached through tanh (Yarats & Kostrikov's
      pytorch_sac convention; the study does not state it).
  """

  hidden: tuple[int, ...] = (256, 256)
  lr: float = 3e-4
  batch_size: int = 256
  gamma: float = 0.99
  tau: float = 0.005
  init_temperature: float = 1.0
  target_entropy_scale: float = -0.5
  random_steps: int = 10_000
  replay_ratio: int = 2
  adam_betas: tuple[float, float] = (0.9, 0.999)
  adam_eps: float = 1e-8
  log_std_bounds: tuple[float, float] = (-5.0, 2.0)

  def __post_init__(self):
    if not isinstance(self.replay_ratio, int) or self.replay_ratio < 1:
      raise ValueError(f"replay_ratio must be a positive int, got {self.replay_ratio!r}")

  def target_entropy(self, act_dim: int) -> float:
    return self.target_entropy_scale * act_dim


@dataclasses.dataclass(frozen=True)
class TopConfig:
  """Tactical Optimism and Pessimism (Moskovitz et al., NeurIPS 2021): a bandit over beta.

  One exponential-weights bandit per agent picks beta for each episode; its feedback is the change
  of episodic return from the previous episode. The study gives arms {0, 1} and lr 0.1; the
  feedback normalization (window, decay) follows the public ExpWeights implementation named in the
  module docstring:
    feedback f = R_k - R_{k-1} (R_0 = 0); keep the last `window` f; f <- (f - mean) / (std + 1e-4)
    (population std, once two are kept; 1 before); w[arm] <- decay * w[arm];
    w[arm] += lr * f / max(exp(w[arm]), 1e-4); next arm ~ softmax(w). The first episode uses arm 0.

  Attributes:
    arms: the beta of each arm (target = mean - beta * std); {0, 1} in the study.
    lr: the bandit's learning rate (study: 0.1).
    window: feedbacks kept for normalization (5).
    decay: multiplicative decay of the pulled arm's weight (0.9).
  """

  arms: tuple[float, ...] = (0.0, 1.0)
  lr: float = 0.1
  window: int = 5
  decay: float = 0.9


@dataclasses.dataclass(frozen=True)
class GplConfig:
  """Generalized Pessimism Learning (Cetin & Celiktutan, AAAI 2023): beta learned online.

  The study gives lr 1e-5. GPL learns beta by "dual TD-learning", an estimate of the bias of the
  target returns. Our reading, implementable inside the update with no extra data: the critics'
  approximation error e = Q - Q^pi obeys e(s,a) = delta(s,a) + gamma E[e(s',a')], where delta is
  the one-step Bellman residual of the online ensemble mean against its own unpenalized bootstrap,
    delta = mean_q(s,a) - (r + gamma (1 - d) (mean_q(s',a') - alpha log pi(a'|s'))),
  so the sign of the batch-mean delta is the sign of the accumulated bias. beta takes one Adam step
  per update on the loss -beta * mean(delta) (stop-gradient on delta): it rises while the critics
  sit above their own bootstraps and falls while they sit below. GPL measures uncertainty as
  |Q1 - Q2|; ours is the population std |Q1 - Q2| / 2, so our beta is twice GPL's.

  Attributes:
    lr: Adam learning rate of beta (study: 1e-5).
    init_beta: initial beta; 1.0 starts at the CDQ target (our reading: GPL starts from the
      twin-critic minimum).
  """

  lr: float = 1e-5
  init_beta: float = 1.0


@dataclasses.dataclass(frozen=True)
class CriticTargetConfig:
  """The critic-target rule: target = ensemble mean - beta * population std of the two critics.

  Attributes:
    kind: "none" (beta = 0), "cdq" (beta = `CDQ_BETA` = 1: equals min(Q1, Q2); Fujimoto et al. 2018),
      "top" (bandit over beta), "gpl" (beta learned online).
    beta: the fixed beta of "none" and "cdq" (unused by "top" and "gpl").
    top: TOP's bandit settings.
    gpl: GPL's settings.
  """

  kind: str = "none"
  beta: float = 0.0
  top: TopConfig = TopConfig()
  gpl: GplConfig = GplConfig()


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
  """Network regularizers, applied to the critics only (the study's rule).

  Attributes:
    kind: "none"; "ln": LayerNorm (Ba et al. 2016, learnable gain and bias, eps 1e-5) after every
      hidden linear, before the activation; "sn": spectral normalization (Miyato et al. 2018) of
      the last hidden linear, one power iteration per forward with a persistent vector per agent
      and critic, as in Gogianu et al. 2021 ("Spectral normalisation for deep RL", penultimate
      layer); "wd": decoupled weight decay (Loshchilov & Hutter, ICLR 2019) on all critic
      parameters.
    weight_decay: the decoupled decay lambda (p <- p - lr * lambda * p per update). Loshchilov &
      Hutter give no value for RL; 0.01 is torch.optim.AdamW's default (our reading).
    ln_eps: LayerNorm's epsilon.
    sn_power_iterations: power iterations per training forward (Miyato et al.: 1).
  """

  kind: str = "none"
  weight_decay: float = 0.01
  ln_eps: float = 1e-5
  sn_power_iterations: int = 1


@dataclasses.dataclass(frozen=True)
class ResetConfig:
  """Full-parameter resets (Nikishin et al., "The Primacy Bias in Deep RL", ICML 2022).

  Nikishin et al. reset SAC on DMC every 2 x 10^5 environment steps; the unit is environment steps,
  so at RR 16 a reset comes after 8x more updates than at RR 2. A reset re-draws actor and critics
  from the initial distribution, copies the new critics into the targets, sets the temperature back
  to its initial value and clears all Adam state (moments and step counts) of the agent: the whole
  learner restarts, the replay buffer stays (our reading of their code, which rebuilds the agent).
  TOP/GPL state (bandit weights, beta) is not reset.

  The schedule counts updates (`plasticity.FullReset`): reset k follows update k x interval x RR,
  which ends env step random_steps + k x interval. Nikishin et al.'s loop counts env steps from 0,
  so their resets come random_steps earlier. As in their loop, an evaluation point at a reset's
  step scores the agent before the reset (`loop`'s module docstring, step 5).

  Attributes:
    interval: environment steps between resets (our reading of Nikishin et al.: 200,000).
    unit: "env_steps" or "updates" (the latter is D'Oro et al. 2023's SR-SAC convention).
  """

  interval: int = 200_000
  unit: str = "env_steps"


@dataclasses.dataclass(frozen=True)
class SamConfig:
  """Sharpness-aware minimization (Foret et al., ICLR 2021), on actor and critics.

  One ascent step w + rho * g / ||g|| (per agent, norm over all parameters of that network), the
  gradient there, then the base Adam step at the restored w. Foret et al. is not an RL paper, so
  nothing restricts SAM to one network: we apply it to actor and critics.

  Attributes:
    rho: the neighbourhood radius (Foret et al.'s default, 0.05; our reading).
  """

  rho: float = 0.05


@dataclasses.dataclass(frozen=True)
class RedoConfig:
  """Recycling dormant neurons (Sokar et al., "The Dormant Neuron Phenomenon in Deep RL", ICML 2023).

  Every `interval` gradient updates, hidden units whose normalized score (batch-mean |activation| /
  layer mean) is <= tau get fresh incoming weights from the initial distribution and a zero bias,
  and their outgoing weights are set to zero; Adam's moments of the touched weights are zeroed and
  the step count kept (as in google/dopamine `labs/redo`). Applied to actor and critics (our
  reading: the paper's SAC experiments recycle both networks); target critics are not touched.

  Attributes:
    interval: gradient updates between recycling steps (Sokar et al., SAC: 200,000).
    tau: recycling threshold (Sokar et al., SAC: 0, i.e. units silent over the whole batch).
  """

  interval: int = 200_000
  tau: float = 0.0


@dataclasses.dataclass(frozen=True)
class PlasticityConfig:
  """Plasticity regularizers, on actor and critics.

  Attributes:
    kind: "none", "res" (full resets), "crelu" (concatenated ReLU, Shang et al. 2016, as used for
      plasticity by Abbas et al. 2023: [relu(x), relu(-x)] doubles the activations, so the next
      layer's fan-in doubles; the hidden widths stay 256 pre-activation), "sam", "redo".
    reset: settings of "res".
    sam: settings of "sam".
    redo: settings of "redo".
  """

  kind: str = "none"
  reset: ResetConfig = ResetConfig()
  sam: SamConfig = SamConfig()
  redo: RedoConfig = RedoConfig()


@dataclasses.dataclass(frozen=True)
class AgentConfig:
  """Everything that decides how one agent learns.

  Attributes:
    name: the `critic+network+plasticity` name.
    sac: SAC hyperparameters.
    critic: the critic-target rule.
    network: the critic's network regularizer.
    plasticity: the plasticity regularizer.
  """

  name: str
  sac: SACConfig
  critic: CriticTargetConfig
  network: NetworkConfig
  plasticity: PlasticityConfig


def all_config_names() -> list[str]:
  """The study's 80 names, in a stable order: the 64 of the 4 x 4 x 4 grid, then the 16 ReDo."""
  grid = [
    f"{c}+{n}+{p}" for c, n, p in itertools.product(CRITIC_CHOICES, NETWORK_CHOICES, PLASTICITY_CHOICES[:4])
  ]
  redo = [f"{c}+{n}+redo" for c, n in itertools.product(CRITIC_CHOICES, NETWORK_CHOICES)]
  return grid + redo


def _invalid(name: str, why: str) -> ValueError:
  return ValueError(
    f"invalid config name {name!r}: {why}. Names are critic+network+plasticity with "
    f"critic in {{{', '.join(CRITIC_CHOICES)}}}, network in {{{', '.join(NETWORK_CHOICES)}}}, "
    f"plasticity in {{{', '.join(PLASTICITY_CHOICES)}}}, e.g. none+none+none or cdq+ln+res"
  )


def parse(name: str, sac: SACConfig | None = None) -> AgentConfig:
  """Checks a `critic+network+plasticity` name and returns its configuration.

  Args:
    name: e.g. "cdq+ln+res".
    sac: SAC hyperparameters (the study's by default).

  Raises:
    ValueError: the name is not one of the 80, with the valid parts listed.
  """
  parts = name.strip().split("+")
  if len(parts) != 3:
    raise _invalid(name, f"expected 3 parts separated by '+', got {len(parts)}")
  c, n, p = parts
  for part, choices, group in (
    (c, CRITIC_CHOICES, "critic"),
    (n, NETWORK_CHOICES, "network"),
    (p, PLASTICITY_CHOICES, "plasticity"),
  ):
    if part not in choices:
      raise _invalid(name, f"unknown {group} part {part!r}")
  beta = {"none": 0.0, "cdq": CDQ_BETA}.get(c, 0.0)
  return AgentConfig(
    name=f"{c}+{n}+{p}",
    sac=sac or SACConfig(),
    critic=CriticTargetConfig(kind=c, beta=beta),
    network=NetworkConfig(kind=n),
    plasticity=PlasticityConfig(kind=p),
  )


def scale_schedules(cfg: AgentConfig, factor: float) -> AgentConfig:
  """The config with its reset and ReDo intervals multiplied by `factor` (at least 1 each).

  The study's intervals are for 1M-step runs; a run of S steps that should see as many resets and
  recycling steps passes factor = S / 1M. Anything but 1 departs from the study.
  """
  if factor == 1.0:
    return cfg
  if not factor > 0:
    raise ValueError(f"schedule scale must be > 0, got {factor}")
  p = cfg.plasticity
  reset = dataclasses.replace(p.reset, interval=max(round(p.reset.interval * factor), 1))
  redo = dataclasses.replace(p.redo, interval=max(round(p.redo.interval * factor), 1))
  return dataclasses.replace(cfg, plasticity=dataclasses.replace(p, reset=reset, redo=redo))


def stack_key(cfg: AgentConfig) -> tuple:
  """What agents must share to be stacked in one learner group (`sac.Learner` with several configs).

  They share the SAC hyperparameters, the network builder (LayerNorm, spectral norm, CReLU) and the
  gradient step (plain or SAM): those decide the tensors' shapes and the update's ops. The
  critic-target rule, the weight decay and the reset / ReDo schedule are per-agent values (a beta,
  a decay factor, a mask) and may differ within a group.
  """
  n, p = cfg.network, cfg.plasticity
  net = n.kind if n.kind in ("ln", "sn") else "plain"
  step = p.kind if p.kind in ("crelu", "sam") else "plain"
  return (
    ("SAC settings", cfg.sac),
    ("network builder", net),
    ("LayerNorm eps", n.ln_eps),
    ("SN iterations", n.sn_power_iterations),
    ("activation / gradient step", step),
    ("SAM settings", p.sam if p.kind == "sam" else None),
  )


def stack_groups(cfgs: list[AgentConfig], stack: bool = True) -> list[list[int]]:
  """Indices of cfgs per learner group: one group per `stack_key` in order of first appearance
  (configs in their given order within it), or one group per config when stack is False."""
  groups: dict = {}
  for i, c in enumerate(cfgs):
    groups.setdefault(stack_key(c) if stack else i, []).append(i)
  return list(groups.values())


def is_pattern(name: str) -> bool:
  """Whether a config name is an fnmatch pattern (`*`, `?` or `[`) rather than one name."""
  return any(ch in name for ch in "*?[")


def expand_names(patterns: list[str] | tuple[str, ...]) -> list[str]:
  """Config names of a list of names and fnmatch patterns (e.g. '*+ln+*'), in order, without repeats.

  Raises:
    ValueError: a pattern matches none of the 80 names, or a name is invalid (its valid parts listed).
  """
  names = all_config_names()
  out: list[str] = []
  for pat in patterns:
    pat = pat.strip()
    if is_pattern(pat):
      hit = [n for n in names if fnmatch.fnmatchcase(n, pat)]
      if not hit:
        raise ValueError(
          f"config pattern {pat!r} matches none of the 80 configs (critic+network+plasticity, e.g. "
          f"'*+ln+*'); `--list-configs` prints them"
        )
    else:
      hit = [parse(pat).name]
    out.extend(n for n in hit if n not in out)
  return out


def parse_many(names: list[str] | str) -> list[AgentConfig]:
  """Parses a list (or comma-separated string) of names; all are checked before any is returned."""
  if isinstance(names, str):
    names = [s for s in names.split(",") if s.strip()]
  return [parse(s) for s in names]
