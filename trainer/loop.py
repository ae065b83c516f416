"""Population training: P = configs x seeds SAC agents on batched worlds, with the study's metrics.

    cfg = TrainConfig(task="hopper-hop", configs=("none+none+none", "cdq+ln+res"), seeds=(0, 1, 2))
    summary = Trainer(cfg).run()          # resumes from the newest valid checkpoint in out_dir

Agents and groups. Configs that share a network builder and gradient step (`config.stack_key`:
e.g. none+none+none, cdq+none+res and gpl+wd+redo) are stacked into one group of the
`Population`, one `SACState` whose critic-target rule, weight decay and schedules are per-agent
values (`stack_configs`; off, each config is a group of its own). A group's update costs about as
much for 40 agents as for 5, so the 16-config study grid runs as 5 groups, not 16. Agents are
ordered group by group, config-major within a group (configs in the order given, each with every
seed): `agent_list`. An agent computes exactly what it would in a group of its own config. Its
learner and replay streams are keyed by its seed alone, so agents of different configs with the
same seed share their random numbers (the same initial weights where the architectures match), and
so are its training worlds' episodes (env_seed, seed, world of the agent): an agent sees the same
episodes alone or in any population.

Worlds, agent-major. Training: P * E worlds, agent p owning worlds [p E, (p + 1) E).
Validation: one world per agent, stepped with the behaviour policy (uniform random during the
random phase, then `learner.act`), whose transitions go to a validation replay that is never
trained on; its steps are not the agent's env steps. With `val_every = 1` the validation worlds
are the last P rows of the training `World` (each side with its own seed and RNG keys, so each
draws exactly what a World of its own would): one world step per iteration serves both.
Otherwise they are a `World` of their own. Its rate: one validation step every
`val_every` iterations, i.e. 1 / (val_every * E) validation transitions per training env step (1
with the defaults, the training buffer's own rate). Evaluation and overestimation rollouts run on
worlds of their own (`evaluator.Evaluator`), reset at every evaluation point.

One iteration steps all P E training worlds once (E env steps per agent):
  1. act: uniform random actions (`World.random_actions`) while the agent's env steps so far are
     below `random_steps`, else `learner.act` (stochastic, noise keyed by (seed, iteration));
     stopped agents act with zeros;
  2. `world.step`; `replay.add` with next_obs = final_obs where the world finished, so a time-limit
     end bootstraps from its true final observation and only termination stops the bootstrap
     (the replay stores the terminated flag; truncated transitions keep terminated = 0);
  3. TOP's bandit: `observe_returns` with each agent's finished episodes' return (the mean over its
     worlds that finished this step; episodes that end during the random phase are not fed);
  4. one validation-world step (every `val_every` iterations);
  5. after the random phase: E x RR updates, each on a fresh `replay.sample`, each followed by the
     plasticity schedules (`Population.after_update`: resets, ReDo). A schedule due after the
     iteration's last update waits until that step's evaluation point (if any) has run, as
     Nikishin et al.'s loop evaluates, then resets: an evaluation never scores a freshly reset
     agent. It still runs before the next iteration acts and before any checkpoint, so training
     is the same whether or not an evaluation falls on the step.
Updates start with the first policy step (env step `random_steps`), as in jaxrl-style SAC; an
agent makes (total_steps - random_steps) * RR updates.

Health. Every `log_interval` env steps and at every evaluation point the loop checks each agent:
all parameters finite, the interval's mean critic and actor losses finite, |mean Q| <= diverge_q.
An agent that fails is flagged and stopped: it acts with zeros, its env steps stop counting, its
evaluation rows carry stopped = True and NaN metrics. It stays in its group's stacked tensors (its
non-finite numbers cannot reach another agent: every op is per agent, and `World` sanitizes
non-finite actions), so its neighbours train on bit-identically. Every stop is counted, warned
about and logged.

Non-finite actions. The world applies a non-finite action entry as 0 and counts the step per world
(`World.nonfinite_actions`); each evaluation row carries the agent's count so far over its
training and validation worlds (`nonfinite_actions`). The replay stores the action as the policy
gave it, NaN included, not the zeroed one: only an agent whose actor is already non-finite emits
one, the health check stops it, and until then its own losses see the fault (its replay is its
own) instead of training on an action it never chose.

Checkpoints (`trainer.checkpoint`, atomic and checksummed) hold the full state: every group's
`SACState` (networks, targets, optimizers, SN vectors, temperature, TOP/GPL state, update/reset/
ReDo counters), both replays (buffers and sample counters), the training and validation worlds
(`World.save` arrays plus the initial-state pool, episode counters and the sync phase), episode
return accumulators, loop counters, the health flags and the rows logged so far. Every random draw
is counter-based, so resuming from a checkpoint continues bit-exactly on the CPU: N steps straight
equal N/2, stop, resume, N/2 (tests/test_loop.py). A pool kept by a task outside the world's
own arrays would need saving too; the DMC tasks here keep none.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import signal
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
import warp as wp

from bitterwarp import tasks
from bitterwarp.kernels.world import World
from bitterwarp.trainer import checkpoint, config, evaluator, graphs, results_schema
from bitterwarp.trainer import run_log as runlog
from bitterwarp.trainer.replay import Replay
from bitterwarp.trainer.sac import Population

log = logging.getLogger(__name__)

_SAC = config.SACConfig()  # the study's SAC values: the one source of TrainConfig's copies below
STUDY_REPLAY_RATIOS = (2, 16)  # the study's two replay ratios
_VAL_COUNTER = 1 << 40  # behaviour noise of the validation worlds
_VAL_SEED_OFFSET = 1 << 32  # validation replay sampling seeds: apart from the training replay's
_BATCH_KEYS = ("obs", "action", "reward", "next_obs", "terminated")
_CHECKPOINT_FORMAT = 1
# Fields that may differ between a checkpoint and the run resuming it.
_RESUME_FREE = (
  "cuda_graphs",
  "shared_val_world",
  "concurrent",
  "out_dir",
  "name",
  "log_interval",
  "checkpoint_interval",
  "keep_checkpoints",
  "progress",
  "tensorboard",
)


@dataclasses.dataclass
class _Side:
  """One world set of the loop (training or validation): rows of a `World`, and their buffers.

  Attributes:
    world: the world that steps them (the training and validation sides share one when the
      validation worlds step with every iteration).
    rows: their rows in that world, P * W of them, agent-major.
    replay: where their transitions go.
    ep_ret: running episode return per world [P W].
    W: worlds per agent.
    counter: offset of the behaviour-noise counter (the env-step counter is added).
    live_agents: the trainer's live mask [P] (the `live` property repeats it per world).
  """

  world: World
  rows: slice
  replay: Replay
  ep_ret: torch.Tensor
  W: int
  counter: int
  live_agents: torch.Tensor

  def __post_init__(self):
    t = self.world.torch
    # Views of the world's buffers: acting writes the world's action rows directly.
    self.act, self.obs, self.final_obs = t.actions[self.rows], t.obs[self.rows], t.final_obs[self.rows]
    self.reward, self.done = t.reward[self.rows], t.done[self.rows]
    self.terminated, self.truncated = t.terminated[self.rows], t.truncated[self.rows]
    self.prev_obs = torch.zeros_like(self.obs)

  @property
  def live(self) -> torch.Tensor:
    return self.live_agents.repeat_interleave(self.W)[:, None]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """One population run. Defaults follow the study (Nauman et al. 2024) where it gives a value."""

  task: str = "hopper-hop"
  """Task name (`bitterwarp.tasks.names()`)."""
  configs: tuple[str, ...] = ("none+none+none",)
  """Agent configurations, `critic+network+plasticity` names or fnmatch patterns such as '*+ln+res'
  (expanded against the 80 names; `--list-configs` prints them)."""
  seeds: tuple[int, ...] = (0,)
  """Seeds; every config runs with every seed: P = len(configs) x len(seeds) agents."""
  replay_ratio: int = _SAC.replay_ratio
  """RR: gradient updates per env step of an agent (the study: 2 and 16)."""
  total_steps: int = 1_000_000
  """Env steps per agent (the study: 1M)."""
  worlds_per_agent: int = 1
  """E training worlds per agent; 1 reproduces the study, more is a labelled departure."""
  eval_interval: int = 10_000
  """Env steps per agent between evaluation points (our choice; the study gives none)."""
  eval_episodes: int = 10
  """Deterministic evaluation episodes per agent and point (our choice)."""
  random_steps: int = _SAC.random_steps
  """Initial uniform-random env steps per agent (the study: 10,000)."""
  replay_capacity: int = 1_000_000
  """Replay slots per agent; capped at what the run can write (total steps plus episode ends)."""
  device: str = "auto"
  """"cpu", "cuda", "cuda:k", or "auto" (CUDA when torch and Warp see one)."""
  name: str = "run"
  """Run name; the run writes to runs/<name>/ unless out_dir is given."""
  out_dir: str = ""
  """Run directory (metrics.parquet, tb/, checkpoints/); empty: runs/<name>."""
  checkpoint_interval: int = 100_000
  """Env steps per agent between checkpoints (one is also written at the end)."""
  log_interval: int = 1_000
  """Env steps per agent between TensorBoard training scalars, the progress line and health checks."""
  val_every: int = 1
  """Training iterations per validation-world step (1: one validation transition per iteration)."""
  shared_val_world: bool = True
  """With `val_every = 1`, the validation worlds are the last rows of the training `World`, so
  one world step per iteration serves both; False gives them a `World` of their own (the same
  numbers, with a second world step per iteration)."""
  val_capacity: int = 100_000
  """Validation replay slots per agent (capped like replay_capacity)."""
  overest_states: int = 5
  """States per agent for the overestimation metric (from the first half of evaluation episodes)."""
  overest_rollouts: int = 5
  """Monte-Carlo rollouts per state (the study: 5)."""
  metric_batch: int = 1024
  """Transitions per agent for the TD-error, dormant, srank and gradient-norm metrics."""
  hidden: tuple[int, ...] = _SAC.hidden
  """Hidden widths of actor and critics (the study: 256, 256; anything else is a departure)."""
  batch_size: int = _SAC.batch_size
  """Transitions per agent per update (the study: 256; anything else is a departure)."""
  episode_len: int = 0
  """Control steps per episode; 0: the task's time limit (anything else is a departure)."""
  env_seed: int = 0
  """Seed of the worlds' initial states and random actions (training: env_seed, validation:
  env_seed + 1, evaluation point i: env_seed + 2 + i)."""
  diverge_q: float = 1e6
  """An agent whose mean Q over a log interval exceeds this in magnitude is stopped as diverged."""
  keep_checkpoints: int = 2
  """Newest checkpoints kept in out_dir/checkpoints."""
  progress: bool = True
  """Show the tqdm progress line."""
  schedule_scale: float = 1.0
  """Multiplies the reset and ReDo intervals (`config.scale_schedules`); the study: 1. A shortened
  run can pass total_steps / 1M to see as many resets as a 1M-step run (a labelled departure)."""
  cuda_graphs: bool = True
  """On CUDA, replay the iteration's parts (acting, storing, each update) as CUDA graphs."""
  concurrent: bool = True
  """On CUDA, run the iteration's independent parts on CUDA streams of their own, so that their
  kernels overlap: each config group's update and acting, and the validation worlds' act, step
  and store beside the training step and the updates. Results are the same either way."""
  overlap_updates: bool = False
  """A labelled departure from the study's order: iteration t's updates sample the replay as it
  was before t's transition is stored, so they run beside t's world step (with `concurrent`,
  on a stream of their own). The newest transition enters the samples one iteration later, and
  TOP's bandit sees t's episode returns after t's updates."""
  compile_update: bool = False
  """Run each group's update (`sac.compiled_update`) and acting through `torch.compile`: far
  fewer kernel launches on CUDA; results equal eager's up to float rounding (not bit for bit). A
  part whose compile fails runs eagerly and is listed in the run summary's `fallbacks`."""
  tf32_matmuls: bool = False
  """A labelled departure: on CUDA, float32 matrix products run on TF32 tensor cores
  (`torch.backends.cuda.matmul.allow_tf32`, set for the whole process). JAX's default precision on
  these GPUs, and so likely what the study's JAX code ran; here the study's strict float32 is the
  default. Several times the matmul rate of a large population, at about 1e-3 relative error per
  product."""
  stack_configs: bool = True
  """Stack configs of one `config.stack_key` into one learner group (same results per agent, far
  fewer kernel launches); False: one group per config."""
  tensorboard: bool = True
  """Write TensorBoard scalars to out_dir/tb."""

  def __post_init__(self):
    # Accept "a,b" as well as separate values (tyro gives tuples; Python callers may give lists).
    names = tuple(s.strip() for c in _as_tuple(self.configs) for s in str(c).split(",") if s.strip())
    if any(config.is_pattern(n) for n in names):
      names = tuple(config.expand_names(list(names)))  # the run (and its checkpoint) holds the names
    object.__setattr__(self, "configs", names)
    object.__setattr__(self, "seeds", tuple(int(s) for s in _as_tuple(self.seeds)))
    object.__setattr__(self, "hidden", tuple(int(h) for h in _as_tuple(self.hidden)))
    if not self.configs:
      raise ValueError("need at least one config name")
    config.parse_many(list(self.configs))  # raises with the valid parts listed
    if self.task not in tasks.names():
      raise ValueError(f"unknown task {self.task!r}; valid tasks: {', '.join(tasks.names())}")
    if not self.seeds:
      raise ValueError("need at least one seed")
    if len(set(self.configs)) != len(self.configs) or len(set(self.seeds)) != len(self.seeds):
      raise ValueError(f"configs and seeds must not repeat: {self.configs}, {self.seeds}")
    for f in (
      "replay_ratio",
      "total_steps",
      "worlds_per_agent",
      "eval_interval",
      "eval_episodes",
      "replay_capacity",
      "checkpoint_interval",
      "log_interval",
      "val_every",
      "val_capacity",
      "metric_batch",
      "batch_size",
      "keep_checkpoints",
    ):
      v = getattr(self, f)
      if not isinstance(v, int) or v < 1:
        raise ValueError(f"{f} must be a positive int, got {v!r}")
    if self.random_steps < 0 or self.episode_len < 0 or self.overest_states < 0 or self.overest_rollouts < 0:
      raise ValueError("random_steps, episode_len, overest_states and overest_rollouts must be >= 0")
    if not self.schedule_scale > 0:
      raise ValueError(f"schedule_scale must be > 0, got {self.schedule_scale}")
    if self.overest_states > self.eval_episodes:
      raise ValueError(
        f"overest_states ({self.overest_states}) must be <= eval_episodes ({self.eval_episodes})"
      )

  @property
  def run_dir(self) -> Path:
    return Path(self.out_dir) if self.out_dir else Path("runs") / self.name

  def agents(self) -> list[tuple[str, int]]:
    """(config, seed) of every agent, config-major (`Trainer.agent_list` orders them by group)."""
    return [(c, s) for c in self.configs for s in self.seeds]

  def departures(self) -> list[str]:
    """Settings that depart from the study, for the logs (the study's values: the field defaults)."""
    out = []
    for f in ("worlds_per_agent", "hidden", "batch_size", "random_steps"):
      study = _CONFIG_DEFAULTS[f]
      if getattr(self, f) != study:
        out.append(f"{f}={getattr(self, f)} (study: {study})")
    if self.episode_len:
      out.append(f"episode_len={self.episode_len} (study: the task's time limit)")
    if self.schedule_scale != 1.0:
      out.append(f"schedule_scale={self.schedule_scale} (study: 1; reset and ReDo intervals scaled)")
    if self.replay_ratio not in STUDY_REPLAY_RATIOS:
      out.append(f"replay_ratio={self.replay_ratio} (study: 2 or 16)")
    if self.overlap_updates:
      out.append("overlap_updates (study: each update samples after the step's transition is stored)")
    if self.tf32_matmuls:
      out.append("tf32_matmuls (here: strict float32 matrix products)")
    return out

  def sac_config(self) -> config.SACConfig:
    return config.SACConfig(
      hidden=self.hidden,
      batch_size=self.batch_size,
      random_steps=self.random_steps,
      replay_ratio=self.replay_ratio,
    )


_CONFIG_DEFAULTS = {
  f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING
}


def _upgrade_rows(rows: list[dict]) -> list[dict]:
  """Rows of a checkpoint in the results schema: those of older code get its names and columns."""
  rows = [dict(r) for r in rows]
  if rows and ("run_id" not in rows[0] or any(k in rows[0] for k in results_schema.RENAMED)):
    return results_schema.upgrade(pa.Table.from_pylist(rows)).to_pylist()
  return rows


def _as_tuple(x):
  return tuple(x) if isinstance(x, (list, tuple)) else (x,)


def resolve_device(device: str) -> str:
  """Resolves "auto" to "cuda" when both torch and Warp see a GPU, else "cpu"."""
  if device != "auto":
    return device
  wp.init()
  return "cuda" if torch.cuda.is_available() and wp.is_cuda_available() else "cpu"


# ---------------------------------------------------------------------------------------------
# State export / import (nested dataclasses, dicts and tensors)
# ---------------------------------------------------------------------------------------------


def _export(x):
  if isinstance(x, torch.Tensor):
    return x.detach().clone()
  if dataclasses.is_dataclass(x):
    return {f.name: _export(getattr(x, f.name)) for f in dataclasses.fields(x)}
  if isinstance(x, dict):
    return {k: _export(v) for k, v in x.items()}
  raise TypeError(f"cannot export {type(x).__name__}")


@torch.no_grad()
def _import(live, saved, where: str) -> None:
  """Copies saved values into the live tensors (their storage, hence views, stays)."""
  if isinstance(live, torch.Tensor):
    if live.shape != saved.shape or live.dtype != saved.dtype:
      raise ValueError(
        f"{where}: checkpoint {tuple(saved.shape)} {saved.dtype}, live {tuple(live.shape)} {live.dtype}"
      )
    live.copy_(saved)
    return
  items = (
    {f.name: getattr(live, f.name) for f in dataclasses.fields(live)}
    if dataclasses.is_dataclass(live)
    else live
  )
  if set(items) != set(saved):
    raise ValueError(f"{where}: checkpoint keys {sorted(saved)} != live keys {sorted(items)}")
  for k, v in items.items():
    _import(v, saved[k], f"{where}.{k}")


def world_state_dict(world: World) -> dict:
  """Everything a world's next steps depend on, as host arrays (see `World.state_dict`)."""
  return world.state_dict()


def load_world_state_dict(world: World, sd: dict) -> None:
  """Restores `world_state_dict` output into a world of the same task and size."""
  world.load_state_dict(sd)


# ---------------------------------------------------------------------------------------------
# The trainer
# ---------------------------------------------------------------------------------------------


class Trainer:
  """Builds a population run, resumes it if a checkpoint exists, and runs it (see module docstring).

  Args:
    cfg: the run.
    resume: continue from the newest valid checkpoint in the run's checkpoints/ folder, if any.
  """

  def __init__(self, cfg: TrainConfig, resume: bool = True):
    self.cfg = cfg
    self.device = resolve_device(cfg.device)
    if torch.device(self.device).type == "cuda":
      torch.backends.cuda.matmul.allow_tf32 = cfg.tf32_matmuls
    self.out_dir = cfg.run_dir
    self.task = tasks.make(cfg.task)
    spec = self.task.spec
    self.obs_dim, self.act_dim = spec.obs_dim, spec.act_dim
    S, E = len(cfg.seeds), cfg.worlds_per_agent
    self.E = E
    sac_cfg = cfg.sac_config()
    cfgs = [config.scale_schedules(config.parse(c, sac_cfg), cfg.schedule_scale) for c in cfg.configs]
    stacks = config.stack_groups(cfgs, cfg.stack_configs)  # config indices per learner group
    self.agent_list = [(cfg.configs[i], s) for idx in stacks for i in idx for s in cfg.seeds]
    self.P = P = len(self.agent_list)
    sizes = [len(idx) * S for idx in stacks]
    starts = np.cumsum([0, *sizes]).tolist()
    self.groups = [slice(a, b) for a, b in zip(starts[:-1], starts[1:], strict=True)]
    self.population = Population(
      [
        (cfgs[idx[0]], list(cfg.seeds))
        if len(idx) == 1
        else ([(cfgs[i], S) for i in idx], list(cfg.seeds) * len(idx))
        for idx in stacks
      ],
      self.obs_dim,
      self.act_dim,
      self.device,
      compile=cfg.compile_update,
    )
    ep_len = cfg.episode_len or None
    # World random streams are keyed by (agent seed, world of the agent), not by position, so an
    # agent sees the same episodes alone or in any population (and every config of one seed too).
    agent_seeds = [s for _, s in self.agent_list]
    keys = [s * E + e for s in agent_seeds for e in range(E)]
    if cfg.val_every == 1 and cfg.shared_val_world:
      # The validation worlds step with every iteration: one World holds both sides, training
      # worlds first, each side with its own seed, so each draws what it would in a World alone.
      seeds = [cfg.env_seed] * (P * E) + [cfg.env_seed + 1] * P
      self.world = World(
        self.task, P * E + P, device=self.device, seed=cfg.env_seed, episode_len=ep_len,
        rng_keys=keys + agent_seeds, seeds=seeds,
      )  # fmt: skip
      self.val_world = self.world
      val_rows = slice(P * E, P * E + P)
    else:
      self.world = World(
        self.task, P * E, device=self.device, seed=cfg.env_seed, episode_len=ep_len, rng_keys=keys
      )
      self.val_world = World(
        self.task, P, device=self.device, seed=cfg.env_seed + 1, episode_len=ep_len, rng_keys=agent_seeds
      )
      val_rows = slice(0, P)
    T = self.world.episode_len
    iters = -(-cfg.total_steps // E)
    cap = min(cfg.replay_capacity, E * (iters + iters // T + 2))
    val_iters = -(-iters // cfg.val_every)
    val_cap = min(cfg.val_capacity, val_iters + val_iters // T + 2)
    seeds = torch.tensor([s for _, s in self.agent_list], dtype=torch.int64)
    self.replay = Replay(P, E, cap, self.obs_dim, self.act_dim, seeds, device=self.device)
    self.val_replay = Replay(
      P, 1, val_cap, self.obs_dim, self.act_dim, seeds + _VAL_SEED_OFFSET, device=self.device
    )
    self.evaluator = evaluator.Evaluator(
      self.task,
      agent_seeds,
      cfg.eval_episodes,
      cfg.overest_states,
      cfg.overest_rollouts,
      self.device,
      ep_len,
      sac_cfg.gamma,
      cfg.cuda_graphs,
    )
    dev = self.device
    # Loop counters (host) and per-agent bookkeeping.
    self.iteration = 0
    self.n_updates = 0
    self.eval_index = 0
    self.next_eval = cfg.eval_interval
    self.next_checkpoint = cfg.checkpoint_interval
    self.next_log = cfg.log_interval
    self.last_eval_step = -1
    self._held_schedules = None  # (n_updates, batches) held by `_updates` for an evaluation point
    self.stopped = np.zeros(P, dtype=bool)
    self.stopped_at = np.full(P, -1, dtype=np.int64)
    self.stopped_updates = np.zeros(P, dtype=np.int64)
    self.stop_reasons = [""] * P
    self.rows: list[dict] = []
    self.ep_ret = torch.zeros(P * E, device=dev)
    self.val_ep_ret = torch.zeros(P, device=dev)
    self.last_train_return = torch.full((P,), float("nan"), device=dev)
    self.train_episodes = torch.zeros(P, dtype=torch.int64, device=dev)
    self._live = torch.ones(P, dtype=torch.bool, device=dev)
    self.stat_sums = [dict() for _ in self.groups]
    self._reset_stats()
    # The iteration's static buffers: the env-step counter the behaviour noise is keyed by, and
    # per world set the actions, the observations they were taken in, and the live mask.
    self._iter_t = torch.zeros((), dtype=torch.int64, device=dev)
    # The last store's per-agent mean return of the episodes that ended, and whether any did [P].
    self._mean_ret = torch.zeros(P, device=dev)
    self._ended = torch.zeros(P, dtype=torch.bool, device=dev)
    self._train = _Side(self.world, slice(0, P * E), self.replay, self.ep_ret, E, 0, self._live)
    self._val = _Side(self.val_world, val_rows, self.val_replay, self.val_ep_ret, 1, _VAL_COUNTER, self._live)
    self._random_act = torch.zeros(self.world.nworld, self.act_dim, device=dev)
    self._streams = graphs.group_streams(dev, len(self.groups)) if cfg.concurrent else None
    self._side = graphs.Streams(dev, ("val", "update"), enabled=cfg.concurrent)
    self._acts = [
      graphs.Compiled(ln.act, f"group {g}'s acting") if cfg.compile_update else ln.act
      for g, ln in enumerate(self.population.learners)
    ]
    self._g = self._build_graphs()
    self.stream = None  # `use_own_stream`: set when running beside other trainers
    self.ckpt = checkpoint.CheckpointManager(self.out_dir / "checkpoints", keep=cfg.keep_checkpoints)
    self.resumed_from = None
    self.purged = False  # every checkpoint was corrupt: the run starts again with a clean directory
    self.stop_requested = 0  # a signal number: stop after this iteration, with a checkpoint
    if resume:
      found = self.ckpt.load_latest(map_location="cpu")
      if found is not None:
        self.load_state_dict(found[1])
        self.resumed_from = found[0]
      elif self.ckpt.checkpoints():
        self._purge_corrupt_run()

  def _purge_corrupt_run(self) -> None:
    """Every checkpoint failed its checks: say so, move them aside to checkpoints/corrupt/, and drop
    the rows and TensorBoard events they stood for, so the restarted run logs every point once."""
    bad = [p for _, p in self.ckpt.checkpoints()]
    aside = self.ckpt.directory / "corrupt"
    aside.mkdir(exist_ok=True)
    for p in bad:
      p.replace(aside / p.name)
    (self.out_dir / runlog.PARQUET_NAME).unlink(missing_ok=True)
    tb = self.out_dir / "tb"
    if tb.is_dir():
      for f in tb.glob("events.out.tfevents.*"):
        f.unlink()
    self.purged = True
    log.warning(
      "every checkpoint in %s is corrupt (%d file(s), moved to %s): the run starts again from env step 0, "
      "with its earlier rows and TensorBoard events purged",
      self.ckpt.directory, len(bad), aside,
    )  # fmt: skip

  # -- counters ------------------------------------------------------------------------------

  @property
  def steps_done(self) -> int:
    """Env steps per (live) agent so far."""
    return self.iteration * self.E

  def env_steps(self) -> np.ndarray:
    """Env steps of every agent [P] (a stopped agent's count froze when it stopped)."""
    return np.where(self.stopped, self.stopped_at, self.steps_done)

  def nonfinite_actions(self) -> np.ndarray:
    """Per agent [P]: its world steps (training and validation) whose action the world applied
    as 0 because an entry was non-finite, since the run started (`World.nonfinite_actions`)."""
    out = np.zeros(self.P, dtype=np.int64)
    for side in (self._train, self._val):
      counts = side.world.torch.nonfinite_actions[side.rows].cpu().numpy()
      out += counts.reshape(self.P, side.W).sum(axis=1)
    return out

  def _reset_stats(self):
    # In place: the update graph adds into these tensors.
    for sums in self.stat_sums:
      for v in sums.values():
        v.zero_()
    self.stat_count = 0
    self._t_log = time.perf_counter()
    self._it_log = self.iteration
    self._upd_log = self.n_updates

  # -- one iteration -------------------------------------------------------------------------

  def _policy_actions(self, obs: torch.Tensor, counter) -> torch.Tensor:
    """Behaviour actions [P, W, A] for obs [P, W, O]; counter: an int or a 0-d device tensor."""
    pop = self.population
    fns = [
      functools.partial(act, st, obs[sl], counter)
      for act, st, sl in zip(self._acts, pop.states, self.groups, strict=True)
    ]
    return torch.cat(graphs.fork(fns, self._streams))

  def _act(self, side: _Side, random_phase: bool) -> None:
    """Writes the behaviour actions of one world set into its action rows, and keeps the obs they
    see. Random actions come from the world's own stream (`World.random_actions`)."""
    W = side.W
    side.prev_obs.copy_(side.obs)
    if random_phase:
      act = side.world.random_actions(out=self._random_act[: side.world.nworld])[side.rows]
    else:
      obs = side.obs.view(self.P, W, self.obs_dim)
      act = self._policy_actions(obs, side.counter + self._iter_t).reshape(self.P * W, self.act_dim)
    side.act.copy_(torch.where(side.live, act, 0.0))

  def _store(self, side: _Side) -> torch.Tensor:
    """Stores the step's transitions and episode returns; returns the finished returns [P W]."""
    done = side.done
    next_obs = torch.where(done[:, None], side.final_obs, side.obs)
    side.replay.add(side.prev_obs, side.act, side.reward, next_obs, side.terminated, side.truncated)
    side.ep_ret.add_(side.reward)
    finished = torch.where(done, side.ep_ret, 0.0)
    side.ep_ret.masked_fill_(done, 0.0)
    return finished

  def _store_val(self) -> None:
    self._store(self._val)

  def _store_train(self) -> None:
    """`_store` of the training worlds, then the per-agent episode bookkeeping."""
    P, E = self.P, self.E
    finished = self._store(self._train)
    n_done = self._train.done.view(P, E).sum(dim=1)
    ended = n_done > 0
    self._mean_ret.copy_(finished.view(P, E).sum(dim=1) / n_done.clamp(min=1))
    self._ended.copy_(ended)
    self.last_train_return.copy_(torch.where(ended, self._mean_ret, self.last_train_return))
    self.train_episodes.add_(n_done)

  def _observe_returns(self) -> None:
    """TOP's bandit: each agent's mean return over its worlds whose episode ended at the last store."""
    pop = self.population
    for ln, st, sl in zip(pop.learners, pop.states, self.groups, strict=True):
      ln.observe_returns(st, self._mean_ret[sl], self._ended[sl])

  def _update_once(self) -> list[dict[str, torch.Tensor]]:
    """One replay sample and one update of every group; adds the stats into the running sums."""
    batch = self.replay.sample(self.cfg.batch_size, snapshot=self.cfg.overlap_updates)
    batches = [{k: batch[k][sl] for k in _BATCH_KEYS} for sl in self.groups]
    stats = self.population.update(batches, self._streams)
    for g, st in enumerate(stats):
      sums = self.stat_sums[g]
      for k, v in st.items():
        if k not in sums:  # first update: the sums get their (static) tensors
          sums[k] = torch.zeros_like(v)
        sums[k].add_(v)
    return batches

  def _iteration(self) -> None:
    """One iteration (see the module docstring); on CUDA each hot part replays a CUDA graph.

    With `concurrent`, the validation worlds' act, step and store (when they are a World of their
    own) run on a stream of their own beside the training step and the updates (the updates wait
    only for the validation act, which reads the actor they change), and with `overlap_updates`
    the updates run on another stream beside the training step. The iteration joins its branches
    before it ends, so whatever runs between iterations (evaluation, checkpoints, health checks)
    sees all of its work.
    """
    cfg, E, i = self.cfg, self.E, self.iteration
    random_phase = i * E < cfg.random_steps
    phase = "random" if random_phase else "policy"
    n_updates = 0 if random_phase else E * cfg.replay_ratio
    val = i % cfg.val_every == 0
    overlap = cfg.overlap_updates and n_updates > 0
    g, side = self._g, self._side
    g[f"act_train_{phase}"]()
    branches, val_acted = [], None
    one_world = self.val_world is self.world
    if val and one_world:
      g[f"act_val_{phase}"]()
    elif val:
      with side.on("val"):
        g[f"act_val_{phase}"]()
        val_acted = side.event("val")
        self.val_world.step()
        g["store_val"]()
      branches.append("val")
    if overlap:
      g["snapshot"]()
      with side.on("update"):
        side.wait(val_acted)
        self._updates(n_updates)
      branches.append("update")
    self.world.step()  # both sides' worlds when they share one
    g["store_train"]()
    if val and one_world:
      g["store_val"]()
    if n_updates and not overlap:
      g["observe_returns"]()
      side.wait(val_acted)
      self._updates(n_updates)
    side.join(branches)
    if overlap:
      g["observe_returns"]()
    self._iter_t.add_(1)
    self.iteration += 1

  def _updates(self, n: int) -> None:
    pop = self.population
    for k in range(n):
      batches = self._g["update"]()
      self.n_updates += 1
      if k == n - 1 and pop.schedules_due(self.n_updates):
        # Held for the step's evaluation (module docstring, 5). The batches are the update graph's
        # static outputs, valid until its next replay; ReDo scores a copy, whatever runs between.
        held = [{key: v.clone() for key, v in b.items()} for b in batches]
        self._held_schedules = (self.n_updates, held)
      else:
        pop.after_update(self.n_updates, batches)
      self.stat_count += 1

  def _run_held_schedules(self) -> None:
    """Runs the schedules that `_updates` held for an evaluation point, if any."""
    if self._held_schedules is not None:
      n_updates, batches = self._held_schedules
      self._held_schedules = None
      self.population.after_update(n_updates, batches)

  def _build_graphs(self) -> dict[str, graphs.Graphed]:
    """The iteration's parts, each a `graphs.Graphed` (CUDA graphs on CUDA, plain calls on CPU)."""
    dev, on = self.device, self.cfg.cuda_graphs
    g = {}
    for phase, rnd in (("random", True), ("policy", False)):
      # Random actions are a Warp kernel launch, which stays outside torch's graphs.
      for name, side in (("train", self._train), ("val", self._val)):
        fn = functools.partial(self._act, side, rnd)
        g[f"act_{name}_{phase}"] = graphs.Graphed(fn, dev, enabled=on and not rnd, name=f"act_{name}")
    # The stores stay eager: compiled, their in-place writes into the replay became copies of
    # whole buffers (P = 640 on an H100: 9.1 ms per store against 1.9 eager).
    parts = {
      "store_train": self._store_train,
      "store_val": self._store_val,
      "observe_returns": self._observe_returns,
      "snapshot": self.replay.snapshot,
      "update": self._update_once,
    }
    for name, fn in parts.items():
      g[name] = graphs.Graphed(fn, dev, enabled=on, name=name)
    return g

  # -- health --------------------------------------------------------------------------------

  @torch.no_grad()
  def check_health(self) -> list[int]:
    """Flags and stops agents with non-finite parameters or losses, or |mean Q| > diverge_q.

    Returns the agents stopped by this call.
    """
    ok = []
    pop = self.population
    for g, st in enumerate(pop.states):
      P_g = st.P
      good = torch.isfinite(st.log_alpha)
      for t in (*st.actor.values(), *st.critic.values()):
        good &= torch.isfinite(t.reshape(P_g, -1)).all(dim=1)
      sums = self.stat_sums[g]
      if self.stat_count:
        good &= torch.isfinite(sums["critic_loss"]) & torch.isfinite(sums["actor_loss"])
        good &= (sums["q_mean"] / self.stat_count).abs() <= self.cfg.diverge_q
      ok.append(good.cpu())
    ok = torch.cat(ok).numpy()
    new = np.flatnonzero(~ok & ~self.stopped).tolist()
    for p in new:
      c, s = self.agent_list[p]
      self.stopped[p] = True
      self.stopped_at[p] = self.steps_done
      self.stopped_updates[p] = self.n_updates
      self.stop_reasons[p] = "non-finite or diverged (|mean Q| > diverge_q) parameters or losses"
      log.warning(
        "agent %d (%s, seed %d) stopped at env step %d: %s", p, c, s, self.steps_done, self.stop_reasons[p]
      )
    if new:
      self._live.copy_(torch.from_numpy(~self.stopped).to(self._live.device))
    return new

  # -- evaluation ----------------------------------------------------------------------------

  def evaluate(self) -> list[dict]:
    """Runs the evaluation point: returns, overestimation and learner metrics; appends the rows."""
    return graphs.run_to_end(self.evaluate_steps())

  def evaluate_steps(self):
    """`evaluate` as a generator: yields every few world steps (`run_together` interleaves other
    trainers there), returns the new rows."""
    cfg, pop = self.cfg, self.population
    t0 = time.perf_counter()
    self.check_health()
    live = self._live.clone()
    ev = yield from self.evaluator.run_steps(
      pop, self.groups, self.eval_index, live, seed=cfg.env_seed + 2 + self.eval_index, streams=self._streams
    )
    counter = evaluator.METRIC_COUNTER + self.eval_index
    train = self.replay.sample(cfg.metric_batch, counter=counter)
    val = self.val_replay.sample(cfg.metric_batch, counter=counter)
    lm = {}
    for ln, st, sl in zip(pop.learners, pop.states, self.groups, strict=True):
      m = evaluator.learner_metrics(
        ln, st, {k: train[k][sl] for k in _BATCH_KEYS}, {k: val[k][sl] for k in _BATCH_KEYS}, counter
      )
      for k, v in m.items():
        lm.setdefault(k, []).append(v)
    values = {**ev, **{k: torch.cat(v) for k, v in lm.items()}}
    values["train_return"] = self.last_train_return
    host = {k: v.detach().float().cpu().numpy() for k, v in values.items()}
    env_steps = self.env_steps()
    nonfinite = self.nonfinite_actions()
    wall = time.perf_counter() - t0
    # Training episodes each agent's worlds ended on a buffer overflow (World on_overflow="reset").
    overflow_resets = self.world.overflow_resets.numpy()
    new_rows = []
    for p, (c, s) in enumerate(self.agent_list):
      stopped = bool(self.stopped[p])
      row = {
        "task": cfg.task,
        "suite": self.evaluator.suite,
        "config": c,
        **results_schema.run_columns(cfg.task, c, cfg.replay_ratio, s),
        "seed": int(s),
        "agent": p,
        "replay_ratio": cfg.replay_ratio,
        "worlds_per_agent": cfg.worlds_per_agent,
        "eval_index": self.eval_index,
        "env_steps": int(env_steps[p]),
        "updates": int(self.stopped_updates[p] if stopped else self.n_updates),
        "stopped": stopped,
        "nonfinite_actions": int(nonfinite[p]),
        "overflow_resets": int(overflow_resets[p * self.E : (p + 1) * self.E].sum()),
      }
      for k in sorted(host):
        row[k] = float("nan") if stopped else float(host[k][p])
      for k in results_schema.OPTIONAL_COLUMNS:  # overest_states = 0 measures no overestimation
        row.setdefault(k, float("nan"))
      row["eval_seconds"] = wall
      new_rows.append(row)
    self.rows.extend(new_rows)
    self.eval_index += 1
    self.last_eval_step = self.steps_done
    return new_rows

  # -- checkpoints ---------------------------------------------------------------------------

  def state_dict(self) -> dict:
    """The full run state (see the module docstring)."""
    return {
      "format": _CHECKPOINT_FORMAT,
      "config": dataclasses.asdict(self.cfg),
      "counters": {
        "iteration": self.iteration,
        "n_updates": self.n_updates,
        "eval_index": self.eval_index,
        "next_eval": self.next_eval,
        "next_checkpoint": self.next_checkpoint,
        "next_log": self.next_log,
        "last_eval_step": self.last_eval_step,
        "stat_count": self.stat_count,
      },
      "health": {
        "stopped": self.stopped.copy(),
        "stopped_at": self.stopped_at.copy(),
        "stopped_updates": self.stopped_updates.copy(),
        "reasons": list(self.stop_reasons),
      },
      "population": [_export(st) for st in self.population.states],
      "stats": [_export(s) for s in self.stat_sums],
      "replay": {
        k: (_export(v) if isinstance(v, torch.Tensor) else v) for k, v in self.replay.state_dict().items()
      },
      "val_replay": {
        k: (_export(v) if isinstance(v, torch.Tensor) else v) for k, v in self.val_replay.state_dict().items()
      },
      "world": world_state_dict(self.world),
      "val_world": None if self.val_world is self.world else world_state_dict(self.val_world),
      "episodes": {
        "ep_ret": self.ep_ret.clone(),
        "val_ep_ret": self.val_ep_ret.clone(),
        "last_train_return": self.last_train_return.clone(),
        "train_episodes": self.train_episodes.clone(),
      },
      "rows": [dict(r) for r in self.rows],
      "torch_rng": torch.get_rng_state(),
    }

  def load_state_dict(self, sd: dict) -> None:
    if sd.get("format") != _CHECKPOINT_FORMAT:
      raise checkpoint.CheckpointError(
        f"checkpoint format {sd.get('format')!r}, expected {_CHECKPOINT_FORMAT}"
      )
    mine = dataclasses.asdict(self.cfg)
    saved = {**_CONFIG_DEFAULTS, **sd["config"]}  # a field newer than the checkpoint: its default
    diff = [k for k in mine if k not in _RESUME_FREE and _norm(saved.get(k)) != _norm(mine[k])]
    if diff:
      what = ", ".join(f"{k}={saved.get(k)!r} (now {mine[k]!r})" for k in diff)
      raise ValueError(f"checkpoint in {self.out_dir} is of another run: {what}")
    c = sd["counters"]
    self.iteration, self.n_updates, self.eval_index = c["iteration"], c["n_updates"], c["eval_index"]
    self.next_eval, self.next_checkpoint, self.next_log = c["next_eval"], c["next_checkpoint"], c["next_log"]
    self.last_eval_step = c["last_eval_step"]
    self.stopped = np.asarray(sd["health"]["stopped"], dtype=bool).copy()
    self.stopped_at = np.asarray(sd["health"]["stopped_at"], dtype=np.int64).copy()
    self.stopped_updates = np.asarray(sd["health"]["stopped_updates"], dtype=np.int64).copy()
    self.stop_reasons = list(sd["health"]["reasons"])
    self._live.copy_(torch.from_numpy(~self.stopped))
    for g, st in enumerate(self.population.states):
      _import(st, _to(sd["population"][g], self.device), f"population[{g}]")
    for live, saved in zip(self.stat_sums, sd["stats"], strict=True):
      for v in live.values():
        v.zero_()
      for k, v in saved.items():
        if k in live:
          live[k].copy_(v)
        else:
          live[k] = v.to(self.device).clone()
    self.stat_count = c["stat_count"]
    self.replay.load_state_dict(_to(sd["replay"], self.device))
    self.val_replay.load_state_dict(_to(sd["val_replay"], self.device))
    # Either layout of the validation worlds (`shared_val_world`) resumes into either.
    world_sd, val_sd = sd["world"], sd["val_world"]
    if self.val_world is self.world and val_sd is not None:
      world_sd = World.concat_state_dicts([world_sd, val_sd])
    elif self.val_world is not self.world and val_sd is None:
      world_sd, val_sd = World.split_state_dict(world_sd, self.world.nworld)
    load_world_state_dict(self.world, world_sd)
    if self.val_world is not self.world:
      load_world_state_dict(self.val_world, val_sd)
    e = sd["episodes"]
    for k in ("ep_ret", "val_ep_ret", "last_train_return", "train_episodes"):
      getattr(self, k).copy_(e[k])
    self.rows = _upgrade_rows(sd["rows"])
    self._iter_t.fill_(self.iteration)
    torch.set_rng_state(sd["torch_rng"])
    self._t_log, self._it_log, self._upd_log = time.perf_counter(), self.iteration, self.n_updates

  def save_checkpoint(self) -> Path:
    return self.ckpt.save(self.state_dict(), self.steps_done)

  # -- the run -------------------------------------------------------------------------------

  def _log_train(self, logger: runlog.RunLogger, bar) -> None:
    new = self.check_health()
    now = time.perf_counter()
    dt = max(now - self._t_log, 1e-9)
    env_rate = (self.iteration - self._it_log) * self.P * self.E / dt
    upd_rate = (self.n_updates - self._upd_log) * self.P / dt
    step = self.steps_done
    vals = {
      "speed/env_steps_per_s": env_rate,
      "speed/agent_updates_per_s": upd_rate,
      "population/stopped": float(self.stopped.sum()),
    }
    if self.stat_count:
      for g, sums in enumerate(self.stat_sums):
        host = {k: (v / self.stat_count).float().cpu().numpy() for k, v in sums.items()}
        for j, p in enumerate(range(self.groups[g].start, self.groups[g].stop)):
          c, s = self.agent_list[p]
          for k, v in host.items():
            vals[f"train/{k}/{c}/seed{s}"] = v[j]
    ret = self.last_train_return.cpu().numpy()
    for p, (c, s) in enumerate(self.agent_list):
      vals[f"train/episode_return/{c}/seed{s}"] = ret[p]
    logger.scalars(vals, step)
    if bar is not None:
      bar.set_postfix_str(
        f"env-steps/s {env_rate:,.0f}, agent-updates/s {upd_rate:,.0f}, stopped {int(self.stopped.sum())}"
      )
      for p in new:
        bar.write(f"agent {p} {self.agent_list[p]} stopped at env step {step}: {self.stop_reasons[p]}")
    self._reset_stats()

  def _log_eval(self, logger: runlog.RunLogger, rows: list[dict]) -> None:
    logger.write_rows(self.rows)
    skip = {
      "task",
      "suite",
      "config",
      "critic",
      "network",
      "plasticity",
      "run_id",
      "seed",
      "agent",
      "replay_ratio",
      "worlds_per_agent",
      "eval_index",
      "env_steps",
      "updates",
      "stopped",
      "overflow_resets",
      "eval_seconds",
    }
    vals = {}
    for r in rows:
      for k, v in r.items():
        if k not in skip and not (k == "success" and r["suite"] != "metaworld"):  # NaN off MetaWorld
          vals[f"eval/{k}/{r['config']}/seed{r['seed']}"] = v
    logger.scalars(vals, self.steps_done)
    logger.flush()

  def run(self, until: int | None = None, deadline: float | None = None) -> dict:
    """Trains to `total_steps` env steps per agent, or stops early, writing a checkpoint: after
    `until` env steps, or at the first iteration past `deadline` (wall clock, `time.time()`).

    Returns a summary: env steps, updates, wall time, measured rates, stopped agents, the Parquet
    path and the rows logged so far.
    """
    return graphs.run_to_end(self.steps(until, deadline))

  def fallbacks(self) -> dict[str, str]:
    """The parts that run eagerly after all, by name, with the reason: a failed CUDA graph capture
    (`graphs.Graphed`) or a failed `torch.compile` (`graphs.Compiled`)."""
    out = {f"graph:{k}": g.error for k, g in self._g.items() if g.error}
    out.update({f"compile:group{g}": e for g, e in self.population.compile_errors().items()})
    out.update({f"compile:{a.name}": a.error for a in self._acts if getattr(a, "error", "")})
    return out

  # -- running several trainers together -------------------------------------------------------

  def use_own_stream(self) -> None:
    """On CUDA, puts all of this trainer's later work (torch and Warp) on a stream of its own."""
    if torch.device(self.device).type == "cuda" and self.stream is None:
      torch.cuda.synchronize(self.device)  # whatever construction queued on the default streams
      self.stream = torch.cuda.Stream(device=self.device)
      self._wp_stream = wp.stream_from_torch(self.stream)

  def on_stream(self) -> contextlib.AbstractContextManager:
    """Context of the trainer's own stream (`use_own_stream`); a no-op without one."""
    if self.stream is None:
      return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    stack.enter_context(torch.cuda.stream(self.stream))
    stack.enter_context(wp.ScopedStream(self._wp_stream, sync_enter=False))
    return stack

  def steps(self, until: int | None = None, deadline: float | None = None):
    """`run` as a generator: yields after every iteration; returns `run`'s summary."""
    cfg = self.cfg
    # The checkpoint at step N follows every event logged at N: events of a killed run from N + 1 on
    # are dropped, the evaluation point at N stays.
    logger = runlog.RunLogger(
      self.out_dir, cfg.tensorboard, purge_step=self.steps_done + 1 if self.resumed_from is not None else None
    )
    bar = None
    if cfg.progress:
      from tqdm import tqdm

      bar = tqdm(
        total=cfg.total_steps,
        initial=self.steps_done,
        unit="step",
        desc=f"{cfg.task} P={self.P}",
        dynamic_ncols=True,
      )
      if self.steps_done < cfg.random_steps:
        _random_phase_bar(bar)
    if self.steps_done == 0 and not self.rows:
      log.info("%s: %d agents x %d worlds; %s", cfg.task, self.P, self.E, self.replay.describe())
      for d in cfg.departures():
        log.info("departure from the study: %s", d)
    t0, it0, up0 = time.perf_counter(), self.iteration, self.n_updates
    train_time = policy_time = 0.0
    policy_iters = 0
    # The first policy iteration of a process makes the update's first calls: the compile with
    # `compile_update`, and the graph capture too where it holds >= 3 updates (E x RR; else the
    # capture, far shorter, falls in the next). Timed on its own: `policy_iteration_ms` is the pace.
    first_policy_s = None
    try:
      while self.steps_done < cfg.total_steps:
        ti = time.perf_counter()
        policy = self.steps_done >= cfg.random_steps
        self._iteration()
        dt = time.perf_counter() - ti
        train_time += dt
        if policy and first_policy_s is None:
          first_policy_s = dt
          if bar is not None:
            _policy_phase_bar(bar)
        elif policy:
          policy_time, policy_iters = policy_time + dt, policy_iters + 1
        step = self.steps_done
        if bar is not None:
          bar.update(self.E)
        final = step >= cfg.total_steps
        if step >= self.next_log or final:
          self._log_train(logger, bar)
          while self.next_log <= step:
            self.next_log += cfg.log_interval
        if step >= self.next_eval or (final and self.last_eval_step != step):
          rows = yield from self.evaluate_steps()
          self._log_eval(logger, rows)
          while self.next_eval <= step:
            self.next_eval += cfg.eval_interval
        self._run_held_schedules()  # before the next iteration acts and before any checkpoint
        stop = (
          (until is not None and step >= until)
          or (deadline is not None and time.time() >= deadline)
          or bool(self.stop_requested)
        )
        if step >= self.next_checkpoint or final or stop:
          self.save_checkpoint()
          while self.next_checkpoint <= step:
            self.next_checkpoint += cfg.checkpoint_interval
        if stop:
          break
        yield step
    finally:
      if bar is not None:
        bar.close()
      logger.close()
    wall = time.perf_counter() - t0
    iters, upds = self.iteration - it0, self.n_updates - up0
    return {
      "env_steps": self.steps_done,
      "updates": self.n_updates,
      "wall_s": wall,
      "train_s": train_time,
      "env_steps_per_s": iters * self.P * self.E / max(train_time, 1e-9),
      "agent_updates_per_s": upds * self.P / max(train_time, 1e-9),
      # Host time per iteration after the random phase, the first policy iteration left out (the
      # device runs ahead of the host up to the next sync, so over many iterations this is the
      # device's pace too).
      "policy_iteration_ms": 1e3 * policy_time / policy_iters if policy_iters else float("nan"),
      "first_policy_iteration_s": float("nan") if first_policy_s is None else first_policy_s,
      "fallbacks": self.fallbacks(),
      "stopped": [self.agent_list[p] for p in np.flatnonzero(self.stopped)],
      "interrupted": self.stop_requested,
      "parquet": str(logger.parquet_path.resolve()),
      "rows": list(self.rows),
    }


def _random_phase_bar(bar) -> None:
  """The progress line during the random phase: no ETA, since the policy steps after it run at
  another (far slower) rate than the random steps it would extrapolate."""
  bar.bar_format = (
    "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}, random phase: ETA after it{postfix}]"
  )
  bar.refresh()


def _policy_phase_bar(bar) -> None:
  """Back to tqdm's line, its rate (hence ETA) measured from the first policy step on."""
  from tqdm.std import EMA

  bar.bar_format = None
  bar._ema_dn, bar._ema_dt, bar._ema_miniters = EMA(bar.smoothing), EMA(bar.smoothing), EMA(bar.smoothing)
  bar.start_t = bar.last_print_t = bar._time()
  bar.initial = bar.last_print_n = bar.n


@contextlib.contextmanager
def stop_on_signals(trainers, signals=(signal.SIGINT, signal.SIGTERM), force_on_second: bool = True):
  """Within the block, SIGINT (Ctrl-C) and SIGTERM ask every trainer to stop at the end of its
  iteration, after a checkpoint (`Trainer.stop_requested` holds the signal's number, and so does
  the run summary's "interrupted").

  Args:
    trainers: the trainers to stop.
    signals: the signals caught.
    force_on_second: a second signal raises KeyboardInterrupt at once (a user's second Ctrl-C);
      False: later signals change nothing (a worker that its driver also terminates).

  Outside the main thread (where Python allows no handler) the block runs without one.
  """
  import threading

  if threading.current_thread() is not threading.main_thread():
    yield
    return

  def handler(signum, frame):
    if any(t.stop_requested for t in trainers):
      if force_on_second:
        raise KeyboardInterrupt
      return
    for t in trainers:
      t.stop_requested = signum

  old = {s: signal.signal(s, handler) for s in signals}
  try:
    yield
  finally:
    for s, h in old.items():
      signal.signal(s, h)


def run_together(trainers, until: int | None = None, deadline: float | None = None) -> list:
  """Runs several trainers to the end, one iteration of each in turn, each on its own CUDA stream.

  Their kernels overlap on the GPU: one population of small networks and a few hundred worlds
  leaves most of the chip idle, so co-running populations (other tasks, other RRs) costs little
  more time than one. Every trainer computes exactly what its own `run` would (on the CPU the
  interleaving changes nothing at all). A trainer that raises is dropped and the others go on.

  Returns:
    Per trainer, `run`'s summary, or the exception it raised.
  """
  for t in trainers:
    t.use_own_stream()
  with contextlib.ExitStack() as stack:
    gens = []
    for t in trainers:
      with t.on_stream():
        gens.append(t.steps(until, deadline))
    for g in gens:
      stack.callback(g.close)  # a trainer left behind by an error elsewhere closes its logs
    out: list = [None] * len(trainers)
    active = list(range(len(trainers)))
    while active:
      for k in list(active):
        with trainers[k].on_stream():
          try:
            next(gens[k])
          except StopIteration as done:
            out[k] = done.value
            active.remove(k)
          except Exception as exc:  # noqa: BLE001 (reported to the caller, per trainer)
            log.exception("trainer %d (%s) failed", k, trainers[k].cfg.task)
            out[k] = exc
            active.remove(k)
  return out


def _norm(v):
  """Config values compared after a checkpoint round trip (tuples may come back as lists)."""
  if isinstance(v, (list, tuple)):
    return [_norm(x) for x in v]
  return v


def _to(tree, device):
  if isinstance(tree, torch.Tensor):
    return tree.to(device)
  if isinstance(tree, dict):
    return {k: _to(v, device) for k, v in tree.items()}
  return tree


def train(cfg: TrainConfig, resume: bool = True) -> dict:
  """Builds a `Trainer` and runs it to the end."""
  return Trainer(cfg, resume=resume).run()


__all__ = [
  "TrainConfig",
  "Trainer",
  "load_world_state_dict",
  "resolve_device",
  "run_together",
  "stop_on_signals",
  "train",
  "world_state_dict",
]
