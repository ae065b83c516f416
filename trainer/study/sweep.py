"""The study grid: configs x tasks x replay ratios x seeds, packed into populations, run to completion.

    spec = load_spec("grid.toml")                 # or SweepSpec(configs=("*+ln+*",), tasks=(...), ...)
    summary = run_sweep(spec, "runs/study")        # rerun the same call to resume
    table = read_results("runs/study")             # one row per (run, evaluation point)

Runs and populations. A run is one agent: (task, config, replay ratio, seed), named by `run_id`
("<task>/rr<RR>/<config>/seed<seed>"). Runs that share task and RR are packed into populations,
rectangles of configs x seeds, each one `trainer.loop.Trainer` run of P agents. P is at most
`max_pop` and what the memory plan allows on one device (`agent_bytes`: training and
validation replay of one agent; `learner_bytes`: an estimate of its networks, optimizer state and
activations; together against `memory_fraction` of the device's memory). A population's
results depend on its make-up (the loop keys a training world's episodes by the agent's position),
so packing is decided once, when the runs enter the ledger, and never redone: rerunning with
another `max_pop` packs only runs new to the ledger.

Ledger. `out/ledger.sqlite` (stdlib sqlite3, WAL, synchronous=FULL) holds the populations, the
runs and an append-only event log (schema in `LEDGER_SCHEMA`). Only the driver writes it, and
every change is one transaction, so a driver killed at any point leaves the last committed state.
On start the driver takes `out/sweep.lock` (one driver per out dir), turns populations left
`running` by a killed driver back to `pending` (event `interrupted`: no failure counted), and
re-queues done populations whose result file is missing or fails its SHA-256.

Execution. A population runs in `out/pops/<pop_id>/run/` (the loop's checkpoints and Parquet
rows). A worker resumes it from the newest valid checkpoint there (`CheckpointManager.load_latest`
skips corrupt files), so an interrupted population continues where it last checkpointed, and a
finished one that lost only its ledger entry returns at once from its final checkpoint. Each
attempt appends a line to `attempts.jsonl` (pid, the step it resumed from, stray temporaries of
interrupted checkpoint writes, corrupt checkpoints skipped). A failed attempt (an exception, or a
worker that died) counts a failure; the population goes back to `pending` until it has failed
`max_retries + 1` times, then it is `failed` with its error, and the rest of the grid goes on.
SIGINT or SIGTERM makes a worker checkpoint at its current step and exit (128 + the signal), and
the population goes back to `pending` with no failure counted; a driver stopped that way (Ctrl-C
reaches its whole process group) waits for its workers' checkpoints. A driver holds `sweep.lock`
while it lives, so `status_table` tells the populations of a killed driver (`dead`) from running
ones.

Backends. `local`: one worker process per device (each visible GPU, pinned with
CUDA_VISIBLE_DEVICES, else `workers` CPU processes, default 1), a fresh process per population
attempt, no server. `ray`: one Ray task per population (`num_gpus=1`, or 0 on CPU clusters), on
a local Ray instance or a cluster (`ray_address`); results come back through Ray's object store,
so only checkpoint resume after a lost task needs `out` on a filesystem shared by the nodes
(elsewhere such a population restarts from its first step on the node that takes it).

Results. `out/results/<pop_id>.parquet`, one file per population, written atomically with its
SHA-256 in the ledger; the folder is one Parquet dataset with `results_schema.SCHEMA`'s columns
first (the loop's rows carry them, as in a `bitterwarp-train` run's `metrics.parquet`), then
the loop's other row fields (alpha, beta, td_train, td_val, ..., stopped, updates, eval_index,
agent) and `pop_id`. Wall times are dropped, so a result file is a pure function of the spec and
the population: bit-equal on the CPU whether or not the sweep was interrupted.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import hashlib
import inspect
import io
import json
import logging
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import tomllib
import traceback
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Annotated, Any

import pyarrow as pa
import pyarrow.parquet as pq
import tyro

from bitterwarp import tasks
from bitterwarp.trainer import config, results_schema
from bitterwarp.trainer.files import write_atomic as _write_atomic
from bitterwarp.trainer.loop import _RESUME_FREE, TrainConfig
from bitterwarp.trainer.replay import bytes_per_transition, free_device_bytes

log = logging.getLogger(__name__)

LEDGER_NAME = "ledger.sqlite"
LOCK_NAME = "sweep.lock"
RESULTS_DIR = "results"
POPS_DIR = "pops"
EXIT_BUSY = 75  # a worker found its population locked by another live process
EXIT_STOPPED = 76  # a worker stopped at the sweep's deadline, after a checkpoint

# TrainConfig fields the grid sets per population, and those the sweep owns.
_GRID_FIELDS = ("task", "configs", "seeds", "replay_ratio", "total_steps", "eval_interval")
_OWNED_FIELDS = ("name", "out_dir", "progress")
# Loop settings that do not change a run's results (the loop's own list, minus what the sweep owns).
_FREE_FIELDS = tuple(f for f in _RESUME_FREE if f not in _OWNED_FIELDS)
_DROP = ("eval_seconds",)  # wall time: results must be reproducible


class SpecError(ValueError):
  """The sweep spec is invalid; the message names the fix. Raised before any compute."""


# ---------------------------------------------------------------------------------------------
# The spec
# ---------------------------------------------------------------------------------------------


def _field_docs(cls) -> dict[str, str]:
  """Attribute docstrings (the string right after each annotated field) of a dataclass."""
  tree = ast.parse(inspect.getsource(cls))
  body = tree.body[0].body
  docs = {}
  for a, b in zip(body, body[1:], strict=False):
    if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name):
      if isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
        docs[a.target.id] = " ".join(b.value.value.split())
  return docs


def _make_loop_settings():
  """A dataclass of every TrainConfig field the grid does not set, with its default and doc."""
  docs = _field_docs(TrainConfig)
  docs["device"] = (
    'Device of every population: "auto" (a GPU when torch and Warp see one), "cpu" or "cuda"; the sweep '
    "gives each worker its GPU (CUDA_VISIBLE_DEVICES)."
  )
  hints = {f.name: f.type for f in dataclasses.fields(TrainConfig)}
  fields = []
  for f in dataclasses.fields(TrainConfig):
    if f.name in _GRID_FIELDS or f.name in _OWNED_FIELDS:
      continue
    typ = eval(hints[f.name], {"tuple": tuple, "int": int, "str": str, "float": float, "bool": bool})
    fields.append(
      (f.name, Annotated[typ, tyro.conf.arg(help=docs.get(f.name, ""))], dataclasses.field(default=f.default))
    )
  cls = dataclasses.make_dataclass("LoopSettings", fields, frozen=True)
  cls.__module__ = __name__
  cls.__doc__ = "The loop's settings shared by every population (TrainConfig fields; see trainer/loop.py)."
  return cls


LoopSettings = _make_loop_settings()


@dataclasses.dataclass(frozen=True)
class SweepSpec:
  """A grid of runs and how to pack them. TOML: these keys at the top level, loop settings under [loop]."""

  configs: tuple[str, ...] = ("none+none+none",)
  """Config names or fnmatch patterns (e.g. '*+ln+*', 'cdq+*+res'), expanded against the 80 names."""
  # The flags carry the loop's names (--task, --replay-ratio, --total-steps, as bitterwarp-train's);
  # the TOML keys keep the spec's own.
  tasks: Annotated[tuple[str, ...], tyro.conf.arg(name="task")] = ()
  """Task names (bitterwarp.tasks.names()); none by default: a spec or --task names them."""
  replay_ratios: Annotated[tuple[int, ...], tyro.conf.arg(name="replay_ratio")] = (2,)
  """Replay ratios (the study: 2 and 16)."""
  seeds: tuple[int, ...] = (0, 1, 2)
  """Seeds; every config runs on every task and RR with every seed."""
  steps: Annotated[int, tyro.conf.arg(name="total_steps")] = 1_000_000
  """Env steps per agent (the study: 1M)."""
  eval_interval: int = 10_000
  """Env steps per agent between evaluation points (the report's score needs at least 10)."""
  max_pop: int = 0
  """Most agents per population; 0: only the memory plan limits it."""
  split_groups: bool = False
  """One population per learner group (the configs that stack into one set of weights,
  `config.stack_key`) instead of one per task and RR: more, shorter chains of small kernels to co-run
  (`--corun`), each with a world step of its own. Agents compute the same either way."""
  memory_gb: float = 0.0
  """Memory of one device to plan populations for, in GB; 0: measured here (a GPU's free memory, or
  the host's available memory divided among the CPU workers)."""
  memory_fraction: float = 0.5
  """Share of that memory the populations' replays may fill (the rest: worlds, networks, metrics)."""
  loop: LoopSettings = LoopSettings()  # noqa: B008 (frozen dataclass: immutable)
  """Loop settings of every population."""


@dataclasses.dataclass(frozen=True)
class Run:
  """One agent of the grid."""

  task: str
  config: str
  replay_ratio: int
  seed: int

  @property
  def run_id(self) -> str:
    return results_schema.run_id(self.task, self.replay_ratio, self.config, self.seed)


def load_spec(path: str | os.PathLike) -> SweepSpec:
  """Reads a TOML grid spec (top-level `SweepSpec` keys, a [loop] table of loop settings)."""
  path = Path(path)
  try:
    raw = tomllib.loads(path.read_text())
  except FileNotFoundError:
    raise SpecError(f"spec file {path} does not exist") from None
  except tomllib.TOMLDecodeError as exc:
    raise SpecError(f"spec file {path} is not valid TOML: {exc}") from None
  return spec_from_dict(raw, where=str(path))


def spec_from_dict(raw: dict, where: str = "spec") -> SweepSpec:
  """A `SweepSpec` from plain values (lists for tuples); unknown keys raise `SpecError`."""
  raw = dict(raw)
  loop_raw = raw.pop("loop", {})
  top = {f.name for f in dataclasses.fields(SweepSpec)} - {"loop"}
  loop_keys = {f.name for f in dataclasses.fields(LoopSettings)}
  aliases = {"total_steps": "steps", "replay_ratio": "replay_ratios", "rr": "replay_ratios", "task": "tasks"}
  for k in raw:
    if k not in top:
      hint = f"; did you mean {aliases[k]!r}?" if k in aliases else ""
      if k in loop_keys:
        hint = "; it is a loop setting: put it under [loop]"
      raise SpecError(f"{where}: unknown key {k!r}{hint}. Top-level keys: {', '.join(sorted(top))}")
  if not isinstance(loop_raw, dict):
    raise SpecError(f"{where}: 'loop' must be a table of loop settings")
  for k in loop_raw:
    if k not in loop_keys:
      hint = f"; set it at the top level as {aliases.get(k, k)!r}" if k in _GRID_FIELDS else ""
      raise SpecError(
        f"{where}: unknown loop setting {k!r}{hint}. Loop settings: {', '.join(sorted(loop_keys))}"
      )

  def tup(v):
    return tuple(v) if isinstance(v, (list, tuple)) else (v,)

  kw = {k: (tup(v) if k in ("configs", "tasks", "replay_ratios", "seeds") else v) for k, v in raw.items()}
  loop_kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in loop_raw.items()}
  return SweepSpec(**kw, loop=LoopSettings(**loop_kw))


def expand_configs(patterns: Sequence[str]) -> list[str]:
  """Config names of a list of names and fnmatch patterns, in order, without repeats
  (`config.expand_names`, raising `SpecError`)."""
  try:
    return config.expand_names(list(patterns))
  except ValueError as exc:
    hint = "" if "--list-configs" in str(exc) else "; `bitterwarp-sweep --list-configs` prints the 80 names"
    raise SpecError(f"{exc}{hint}") from None


def train_config(spec: SweepSpec, task: str, rr: int, configs: Sequence[str], seeds: Sequence[int]):
  """The `TrainConfig` of one population (without its out_dir)."""
  return TrainConfig(
    task=task,
    configs=tuple(configs),
    seeds=tuple(seeds),
    replay_ratio=rr,
    total_steps=spec.steps,
    eval_interval=spec.eval_interval,
    progress=False,
    **dataclasses.asdict(spec.loop),
  )


def validate(spec: SweepSpec) -> tuple[list[Run], list[str]]:
  """Checks the spec and expands it into runs; returns (runs, warnings). Raises `SpecError`."""
  configs = expand_configs(spec.configs)
  if not configs:
    raise SpecError("no configs given: pass --configs NAME_OR_PATTERN ...")
  if not spec.tasks:
    raise SpecError("no tasks given: pass --task NAME ... (or a spec's tasks = [...])")
  valid = tasks.names()
  for t in spec.tasks:
    if t not in valid:
      raise SpecError(f"unknown task {t!r}; valid tasks: {', '.join(valid)}")
  for name, vals in (("tasks", spec.tasks), ("replay_ratios", spec.replay_ratios), ("seeds", spec.seeds)):
    if not vals:
      raise SpecError(f"{name} is empty: give at least one value")
    if len(set(vals)) != len(vals):
      raise SpecError(f"{name} repeats a value: {list(vals)}; give each once")
  for rr in spec.replay_ratios:
    if not isinstance(rr, int) or rr < 1:
      raise SpecError(f"replay ratio {rr!r} must be a positive int (the study: 2 and 16)")
  for s in spec.seeds:
    if not isinstance(s, int) or s < 0:
      raise SpecError(f"seed {s!r} must be an int >= 0")
  for name in ("steps", "eval_interval"):
    v = getattr(spec, name)
    if not isinstance(v, int) or v < 1:
      raise SpecError(f"{name} must be a positive int, got {v!r}")
  if spec.loop.random_steps >= spec.steps:
    raise SpecError(
      f"loop.random_steps ({spec.loop.random_steps}) >= steps ({spec.steps}): no agent would make a "
      f"single update; raise --total-steps or lower --loop.random-steps"
    )
  if spec.max_pop < 0:
    raise SpecError(f"max_pop must be >= 0 (0: no cap), got {spec.max_pop}")
  if not 0 < spec.memory_fraction <= 1:
    raise SpecError(f"memory_fraction must be in (0, 1], got {spec.memory_fraction}")
  if spec.memory_gb < 0:
    raise SpecError(f"memory_gb must be >= 0 (0: measure), got {spec.memory_gb}")
  if spec.loop.device not in ("auto", "cpu", "cuda"):
    raise SpecError(
      f"loop.device {spec.loop.device!r}: the sweep places populations on devices itself; use auto, "
      f"cpu or cuda (choose GPUs with CUDA_VISIBLE_DEVICES)"
    )
  try:  # the loop's own checks (sizes, overestimation states, ...), on one population
    train_config(spec, spec.tasks[0], spec.replay_ratios[0], configs[:1], spec.seeds[:1])
  except ValueError as exc:
    raise SpecError(f"loop settings: {exc}") from None
  warnings = []
  points = -(-spec.steps // spec.eval_interval)  # every interval, and the last step
  if points < config.SCORE_POINTS:
    warnings.append(
      f"{points} evaluation point(s) per run: the report's score (mean of the last {config.SCORE_POINTS}) "
      f"needs at least {config.SCORE_POINTS}; lower eval_interval to at most "
      f"{max(spec.steps // config.SCORE_POINTS, 1)} for it"
    )
  runs = [
    Run(t, c, rr, s) for t in spec.tasks for rr in spec.replay_ratios for c in configs for s in spec.seeds
  ]
  return runs, warnings


# Loop settings added after ledgers already existed: hashed only when set to something other than
# their default, so that a ledger written before them still matches its spec and resumes.
_HASHED_WHEN_SET = {"overlap_updates": False, "tf32_matmuls": False}


def settings(spec: SweepSpec) -> dict:
  """What decides a run's results besides its key and population (hashed as the spec hash)."""
  loop = {
    k: v
    for k, v in dataclasses.asdict(spec.loop).items()
    if k not in _FREE_FIELDS and not (k in _HASHED_WHEN_SET and v == _HASHED_WHEN_SET[k])
  }
  return {"steps": spec.steps, "eval_interval": spec.eval_interval, "loop": _jsonable(loop)}


def spec_hash(spec: SweepSpec) -> str:
  """SHA-256 (first 16 hex digits) of `settings(spec)`."""
  blob = json.dumps(settings(spec), sort_keys=True, separators=(",", ":"))
  return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _jsonable(x):
  if isinstance(x, dict):
    return {k: _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  return x


# ---------------------------------------------------------------------------------------------
# Packing
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PopulationPlan:
  """One population: configs x seeds on one task and RR."""

  task: str
  replay_ratio: int
  configs: tuple[str, ...]
  seeds: tuple[int, ...]

  @property
  def n_agents(self) -> int:
    return len(self.configs) * len(self.seeds)

  def runs(self) -> list[Run]:
    return [Run(self.task, c, self.replay_ratio, s) for c in self.configs for s in self.seeds]


def agent_bytes(spec: SweepSpec, task: str) -> int:
  """Replay bytes of one agent (training and validation buffers), as the loop sizes them."""
  ts = tasks.make(task).spec
  lp = spec.loop
  E = lp.worlds_per_agent
  T = lp.episode_len or ts.episode_len
  iters = -(-spec.steps // E)
  cap = min(lp.replay_capacity, E * (iters + iters // T + 2))
  cap = -(-cap // E) * E
  val_iters = -(-iters // lp.val_every)
  val_cap = min(lp.val_capacity, val_iters + val_iters // T + 2)
  return (cap + val_cap) * bytes_per_transition(ts.obs_dim, ts.act_dim)


def learner_bytes(spec: SweepSpec, task: str) -> int:
  """An estimate of one agent's learner memory: actor and both critics with gradients and Adam's two
  moments, the target critics, and the activations of the largest batch (update or metrics)."""
  ts = tasks.make(task).spec
  h = list(spec.loop.hidden)

  def mlp(n_in: int, n_out: int) -> int:
    sizes = [n_in, *h, n_out]
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))

  actor, critic = mlp(ts.obs_dim, 2 * ts.act_dim), mlp(ts.obs_dim + ts.act_dim, 1)
  params = 4 * actor + 4 * 2 * critic + 2 * critic  # (param, grad, 2 moments); targets: params only
  # The update: about 12 passes of the batch (online and target critics, actor, their backward); the
  # metrics: a few forward passes of their batch.
  activations = (12 * spec.loop.batch_size + 3 * spec.loop.metric_batch) * sum(h)
  return 4 * (params + activations)


def fmt_bytes(n: float) -> str:
  """Bytes in the unit that shows them (kB to TB, 3 significant digits)."""
  for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
    if n >= size:
      return f"{n / size:.3g} {unit}"
  return f"{int(n)} B"


def _chunks(items: Sequence, size: int) -> list[tuple]:
  """Splits items into ceil(len / size) chunks of near-equal length, in order."""
  n = -(-len(items) // size)
  base, extra = divmod(len(items), n)
  out, i = [], 0
  for k in range(n):
    m = base + (k < extra)
    out.append(tuple(items[i : i + m]))
    i += m
  return out


def _split(
  rects: dict[tuple[int, ...], list[str]], spec: SweepSpec
) -> list[tuple[tuple[int, ...], list[str]]]:
  """(seeds, configs) rectangles, each cut into its learner groups where `spec.split_groups`."""
  if not spec.split_groups:
    return list(rects.items())
  out = []
  for seeds, configs in rects.items():
    stacks = config.stack_groups(config.parse_many(configs), spec.loop.stack_configs)
    out += [(seeds, [configs[i] for i in idx]) for idx in stacks]
  return out


def pack(runs: Sequence[Run], spec: SweepSpec, device_bytes: int) -> list[PopulationPlan]:
  """Packs runs into populations (rectangles configs x seeds of one task and RR).

  Args:
    runs: the runs to pack (any subset of a grid).
    spec: the spec (max_pop, memory_fraction, loop sizes).
    device_bytes: memory of one device.

  Raises:
    SpecError: one agent's replay does not fit.
  """
  plans = []
  groups: dict[tuple[str, int], dict[str, list[int]]] = {}
  for r in runs:
    groups.setdefault((r.task, r.replay_ratio), {}).setdefault(r.config, []).append(r.seed)
  per_agent = {}
  for (task, rr), by_config in groups.items():
    if task not in per_agent:
      per_agent[task] = (agent_bytes(spec, task), learner_bytes(spec, task))
    replay, learner = per_agent[task]
    usable = int(device_bytes * spec.memory_fraction)
    fit = usable // (replay + learner)
    if fit < 1:
      raise SpecError(
        f"one agent on {task} needs {fmt_bytes(replay + learner)} (replay {fmt_bytes(replay)}, networks, "
        f"optimizer and activations about {fmt_bytes(learner)}), more than the {fmt_bytes(usable)} planned "
        f"per device ({spec.memory_fraction:.0%} of {fmt_bytes(device_bytes)}); lower --loop.hidden or "
        f"--loop.replay-capacity, or raise --memory-gb or --memory-fraction"
      )
    cap = min(fit, spec.max_pop) if spec.max_pop else fit
    # Configs with the same seed set form one rectangle (usually all of them).
    rects: dict[tuple[int, ...], list[str]] = {}
    for c, seeds in by_config.items():
      rects.setdefault(tuple(seeds), []).append(c)
    for seeds, configs in _split(rects, spec):
      seed_chunks = _chunks(seeds, cap) if len(seeds) > cap else [seeds]
      per = max(cap // len(seed_chunks[0]), 1)
      for sc in seed_chunks:
        for cc in _chunks(configs, per):
          plans.append(PopulationPlan(task, rr, cc, sc))
  return plans


def device_memory(spec: SweepSpec, n_workers: int) -> int:
  """Bytes of one device to plan for: `memory_gb`, else measured (see `SweepSpec.memory_gb`)."""
  if spec.memory_gb:
    return int(spec.memory_gb * 1e9)
  import torch

  if spec.loop.device != "cpu" and torch.cuda.is_available():
    return free_device_bytes("cuda:0")
  return free_device_bytes("cpu") // max(n_workers, 1)


# ---------------------------------------------------------------------------------------------
# The ledger
# ---------------------------------------------------------------------------------------------

LEDGER_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
  key TEXT PRIMARY KEY,
  value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS populations (
  pop_id TEXT PRIMARY KEY,          -- p0000, p0001, ... in creation order
  spec_hash TEXT NOT NULL,          -- spec_hash() of the settings it was created with
  task TEXT NOT NULL,
  replay_ratio INTEGER NOT NULL,
  configs TEXT NOT NULL,            -- JSON list
  seeds TEXT NOT NULL,              -- JSON list
  n_agents INTEGER NOT NULL,
  train_config TEXT NOT NULL,       -- JSON of its TrainConfig (without out_dir)
  status TEXT NOT NULL CHECK (status IN ('pending', 'running', 'done', 'failed')),
  attempts INTEGER NOT NULL DEFAULT 0,   -- times started
  failures INTEGER NOT NULL DEFAULT 0,   -- attempts that failed (exception or dead worker)
  worker TEXT,                      -- where the current or last attempt ran
  last_checkpoint TEXT,             -- newest checkpoint file seen
  last_step INTEGER NOT NULL DEFAULT 0,  -- its env step per agent
  result_file TEXT,                 -- relative to the out dir
  result_sha256 TEXT,
  error TEXT,                       -- the last failure's error
  created REAL NOT NULL,
  started REAL,
  finished REAL
);
CREATE TABLE IF NOT EXISTS runs (
  run_id TEXT PRIMARY KEY,          -- <task>/rr<RR>/<config>/seed<seed>
  spec_hash TEXT NOT NULL,
  config TEXT NOT NULL,
  task TEXT NOT NULL,
  replay_ratio INTEGER NOT NULL,
  seed INTEGER NOT NULL,
  pop_id TEXT NOT NULL REFERENCES populations(pop_id),
  status TEXT NOT NULL CHECK (status IN ('pending', 'running', 'done', 'failed')),
  attempts INTEGER NOT NULL DEFAULT 0,
  last_checkpoint TEXT,
  result_file TEXT,
  error TEXT,                       -- failure, or for a done run, why the loop stopped the agent
  finished REAL
);
CREATE INDEX IF NOT EXISTS runs_pop ON runs(pop_id);
CREATE TABLE IF NOT EXISTS events (
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  time REAL NOT NULL,
  pop_id TEXT,
  kind TEXT NOT NULL,  -- created, started, checkpoint, done, failure, failed, interrupted, requeued
  detail TEXT
);
"""
_LEDGER_VERSION = "1"
_INC = object()  # `Ledger._set_pop` value: increment the column


class Ledger:
  """The SQLite ledger of a sweep (see the module docstring and `LEDGER_SCHEMA`)."""

  def __init__(self, path: str | os.PathLike):
    self.path = Path(path)
    self.conn = sqlite3.connect(self.path, timeout=60, isolation_level=None)
    self.conn.row_factory = sqlite3.Row
    self.conn.execute("PRAGMA journal_mode=WAL")
    self.conn.execute("PRAGMA synchronous=FULL")
    self.conn.execute("PRAGMA foreign_keys=ON")
    self.conn.executescript(LEDGER_SCHEMA)  # idempotent (IF NOT EXISTS); commits on its own
    with self.tx():
      self.conn.execute("INSERT OR IGNORE INTO meta VALUES ('version', ?)", (_LEDGER_VERSION,))
      self.conn.execute("INSERT OR IGNORE INTO meta VALUES ('created', ?)", (repr(time.time()),))

  def close(self) -> None:
    self.conn.close()

  @contextlib.contextmanager
  def tx(self) -> Iterator[sqlite3.Connection]:
    """One write transaction (BEGIN IMMEDIATE ... COMMIT; rolled back on any exception)."""
    self.conn.execute("BEGIN IMMEDIATE")
    try:
      yield self.conn
    except BaseException:
      self.conn.execute("ROLLBACK")
      raise
    self.conn.execute("COMMIT")

  def _event(self, pop_id: str | None, kind: str, detail: Any = None) -> None:
    d = (
      None if detail is None else (detail if isinstance(detail, str) else json.dumps(detail, sort_keys=True))
    )
    self.conn.execute(
      "INSERT INTO events (time, pop_id, kind, detail) VALUES (?, ?, ?, ?)", (time.time(), pop_id, kind, d)
    )

  # -- reading -------------------------------------------------------------------------------

  def populations(self, status: str | None = None) -> list[sqlite3.Row]:
    q, a = "SELECT * FROM populations", ()
    if status:
      q, a = q + " WHERE status = ?", (status,)
    return self.conn.execute(q + " ORDER BY pop_id", a).fetchall()

  def population(self, pop_id: str) -> sqlite3.Row:
    return self.conn.execute("SELECT * FROM populations WHERE pop_id = ?", (pop_id,)).fetchone()

  def runs(self) -> list[sqlite3.Row]:
    return self.conn.execute("SELECT * FROM runs ORDER BY run_id").fetchall()

  def events(self, kind: str | None = None) -> list[sqlite3.Row]:
    q, a = "SELECT * FROM events", ()
    if kind:
      q, a = q + " WHERE kind = ?", (kind,)
    return self.conn.execute(q + " ORDER BY id", a).fetchall()

  def counts(self) -> dict[str, int]:
    """Runs per status."""
    out = {s: 0 for s in ("pending", "running", "done", "failed")}
    for row in self.conn.execute("SELECT status, COUNT(*) FROM runs GROUP BY status"):
      out[row[0]] = row[1]
    return out

  def settings_of(self, h: str) -> dict | None:
    row = self.conn.execute("SELECT value FROM meta WHERE key = ?", (f"settings:{h}",)).fetchone()
    return json.loads(row[0]) if row else None

  # -- writing -------------------------------------------------------------------------------

  def add(self, spec: SweepSpec, plans: Sequence[PopulationPlan]) -> list[str]:
    """Inserts new populations and their runs (one transaction); returns their ids."""
    h = spec_hash(spec)
    ids = []
    with self.tx() as c:
      c.execute(
        "INSERT OR IGNORE INTO meta VALUES (?, ?)",
        (f"settings:{h}", json.dumps(settings(spec), sort_keys=True)),
      )
      n = c.execute("SELECT COUNT(*) FROM populations").fetchone()[0]
      now = time.time()
      for k, p in enumerate(plans):
        pop_id = f"p{n + k:04d}"
        tc = dataclasses.asdict(train_config(spec, p.task, p.replay_ratio, p.configs, p.seeds))
        tc.pop("out_dir")
        tc.pop("name")
        c.execute(
          "INSERT INTO populations (pop_id, spec_hash, task, replay_ratio, configs, seeds, n_agents, "
          "train_config, status, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'pending', ?)",
          (
            pop_id,
            h,
            p.task,
            p.replay_ratio,
            json.dumps(p.configs),
            json.dumps(p.seeds),
            p.n_agents,
            json.dumps(_jsonable(tc), sort_keys=True),
            now,
          ),
        )
        for r in p.runs():
          c.execute(
            "INSERT INTO runs (run_id, spec_hash, config, task, replay_ratio, seed, pop_id, status) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, 'pending')",
            (r.run_id, h, r.config, r.task, r.replay_ratio, r.seed, pop_id),
          )
        self._event(pop_id, "created", {"n_agents": p.n_agents})
        ids.append(pop_id)
    return ids

  def _set_runs(self, pop_id: str, **cols) -> None:
    sets = ", ".join(f"{k} = ?" for k in cols)
    self.conn.execute(f"UPDATE runs SET {sets} WHERE pop_id = ?", (*cols.values(), pop_id))

  def _set_pop(self, pop_id: str, **cols) -> None:
    """Sets population columns; a value `_INC` increments the column instead."""
    parts, args = [], []
    for k, v in cols.items():
      if v is _INC:
        parts.append(f"{k} = {k} + 1")
      else:
        parts.append(f"{k} = ?")
        args.append(v)
    self.conn.execute(f"UPDATE populations SET {', '.join(parts)} WHERE pop_id = ?", (*args, pop_id))

  def recover(self, out: Path) -> list[str]:
    """After a driver stopped: running -> pending; done with a missing or altered result -> pending."""
    back = []
    with self.tx():
      for p in self.populations("running"):
        self._set_pop(p["pop_id"], status="pending")
        self._set_runs(p["pop_id"], status="pending")
        self._event(p["pop_id"], "interrupted", {"worker": p["worker"], "last_step": p["last_step"]})
        back.append(p["pop_id"])
      for p in self.populations("done"):
        why = _check_result(out, p)
        if why:
          self._set_pop(p["pop_id"], status="pending", result_file=None, result_sha256=None, finished=None)
          self._set_runs(p["pop_id"], status="pending", result_file=None, finished=None)
          self._event(p["pop_id"], "requeued", why)
          log.warning("population %s: %s; it runs again (from its final checkpoint)", p["pop_id"], why)
          back.append(p["pop_id"])
    return back

  def next_pending(self) -> sqlite3.Row | None:
    """The pending population to start next: fewest failures first, then creation order."""
    return self.conn.execute(
      "SELECT * FROM populations WHERE status = 'pending' ORDER BY failures, pop_id LIMIT 1"
    ).fetchone()

  def start(self, pop_id: str, worker: str) -> None:
    with self.tx():
      self._set_pop(pop_id, status="running", attempts=_INC, worker=worker, started=time.time())
      self.conn.execute(
        "UPDATE runs SET status = 'running', attempts = attempts + 1 WHERE pop_id = ?", (pop_id,)
      )
      self._event(pop_id, "started", {"worker": worker})

  def requeue(self, pop_id: str, why: str) -> None:
    """Back to pending without counting a failure (e.g. its directory was locked)."""
    with self.tx():
      self._set_pop(pop_id, status="pending")
      self._set_runs(pop_id, status="pending")
      self._event(pop_id, "requeued", why)

  def checkpoint(self, pop_id: str, path: str, step: int) -> None:
    with self.tx():
      self._set_pop(pop_id, last_checkpoint=path, last_step=step)
      self._set_runs(pop_id, last_checkpoint=path)
      self._event(pop_id, "checkpoint", {"step": step})

  def done(self, pop_id: str, result_file: str, sha: str, stopped: dict[str, str], info: dict) -> None:
    """Marks a population and its runs done (stopped: run_id -> why the loop stopped that agent)."""
    now = time.time()
    with self.tx():
      self._set_pop(
        pop_id, status="done", result_file=result_file, result_sha256=sha, error=None, finished=now
      )
      self._set_runs(pop_id, status="done", result_file=result_file, error=None, finished=now)
      for run_id, why in stopped.items():
        self.conn.execute("UPDATE runs SET error = ? WHERE run_id = ?", (why, run_id))
      self._event(pop_id, "done", info)

  def failure(self, pop_id: str, error: str, max_retries: int) -> bool:
    """Counts a failed attempt; returns True when the population is now failed for good."""
    with self.tx():
      p = self.population(pop_id)
      failures = p["failures"] + 1
      final = failures > max_retries
      status = "failed" if final else "pending"
      self._set_pop(
        pop_id, status=status, failures=failures, error=error, finished=time.time() if final else None
      )
      self._set_runs(pop_id, status=status, error=error)
      self._event(pop_id, "failed" if final else "failure", {"failures": failures, "error": error[-2000:]})
    return final


def _check_result(out: Path, p) -> str:
  """Why a done population's result file cannot be used ('' when it is fine)."""
  if not p["result_file"]:
    return "no result file recorded"
  path = out / p["result_file"]
  if not path.is_file():
    return f"result file {p['result_file']} is missing"
  if _sha256(path.read_bytes()) != p["result_sha256"]:
    return f"result file {p['result_file']} fails its SHA-256 (truncated or altered)"
  return ""


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


def _sha256(data: bytes) -> str:
  return hashlib.sha256(data).hexdigest()


def _append_line(path: Path, obj: dict) -> None:
  with open(path, "a") as f:
    f.write(json.dumps(obj, sort_keys=True) + "\n")
    f.flush()
    os.fsync(f.fileno())


def read_attempts(pop_dir: str | os.PathLike) -> list[dict]:
  """The attempt records of a population directory (a line cut by a kill is skipped)."""
  path = Path(pop_dir) / "attempts.jsonl"
  out = []
  if path.is_file():
    for line in path.read_text().splitlines():
      with contextlib.suppress(json.JSONDecodeError):
        out.append(json.loads(line))
  return out


class _DirLock:
  """An exclusive, non-blocking flock on a file; released when the holder exits, however it exits."""

  def __init__(self, path: Path, record: bool = True):
    import fcntl

    self.path = path
    self.fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
      fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      os.close(self.fd)
      self.fd = None
      raise
    if record:  # the holder's pid and host, for whoever finds the lock taken
      os.ftruncate(self.fd, 0)
      os.write(self.fd, f"{os.getpid()} {socket.gethostname()}\n".encode())

  def release(self) -> None:
    if self.fd is not None:
      os.close(self.fd)
      self.fd = None


def pop_dir(out: str | os.PathLike, pop_id: str) -> Path:
  return Path(out) / POPS_DIR / pop_id


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------


def result_table(rows: Sequence[dict], pop_id: str) -> pa.Table:
  """The loop's rows of one population as results rows: `results_schema.SCHEMA` columns, then extras.

  Sorted by (run_id, env_steps). See the module docstring for the mapping.
  """
  out = [{**{k: v for k, v in r.items() if k not in _DROP}, "pop_id": pop_id} for r in rows]
  out.sort(key=lambda d: (d["run_id"], d["env_steps"]))
  return results_schema.table(out)


def _table_bytes(table: pa.Table) -> bytes:
  buf = io.BytesIO()
  pq.write_table(table, buf)
  return buf.getvalue()


def read_results(out: str | os.PathLike) -> pa.Table:
  """The sweep's results dataset (every done population's file), sorted by (run_id, env_steps)."""
  d = Path(out) / RESULTS_DIR
  files = sorted(d.glob("p*.parquet"))
  if not files:
    return results_schema.SCHEMA.empty_table()
  table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
  return table.sort_by([("run_id", "ascending"), ("env_steps", "ascending")])


# ---------------------------------------------------------------------------------------------
# Workers (run in the worker process: a local subprocess or a Ray worker)
# ---------------------------------------------------------------------------------------------


class PopulationBusy(RuntimeError):
  """Another live process holds the population's directory."""


class _CorruptLog(logging.Handler):
  def __init__(self):
    super().__init__(logging.WARNING)
    self.messages: list[str] = []

  def emit(self, record):
    if "corrupt" in record.getMessage():
      self.messages.append(record.getMessage())


def _open_population(task: dict, directory: Path, threads: int):
  """Locks a population's directory and builds its trainer (resuming its newest valid checkpoint).

  Returns (lock, trainer, attempt record). Raises `PopulationBusy` if another live process holds it.
  """
  import torch

  from bitterwarp.trainer import checkpoint
  from bitterwarp.trainer.loop import Trainer

  directory.mkdir(parents=True, exist_ok=True)
  try:
    lock = _DirLock(directory / "worker.lock")
  except BlockingIOError:
    raise PopulationBusy(f"{directory} is held by another live worker") from None
  try:
    if threads:
      torch.set_num_threads(threads)
    torch.manual_seed(0)  # the loop's draws are counter-based; this only pins anything left global
    run_dir = directory / "run"
    ck = run_dir / "checkpoints"
    stale = sorted(p.name for p in ck.glob(".*.tmp")) if ck.is_dir() else []
    cfg = TrainConfig(**task["train_config"], out_dir=str(run_dir), name=task["pop_id"])
    handler = _CorruptLog()
    loggers = [logging.getLogger(checkpoint.__name__), logging.getLogger("bitterwarp.trainer.loop")]
    for lg in loggers:
      lg.addHandler(handler)
    try:
      trainer = Trainer(cfg)
    finally:
      for lg in loggers:
        lg.removeHandler(handler)
  except BaseException:
    lock.release()
    raise
  attempt = {
    "pid": os.getpid(),
    "host": socket.gethostname(),
    "time": time.time(),
    "resumed_from": trainer.resumed_from,
    "stale_temporaries": stale,
    "corrupt_skipped": handler.messages,
  }
  _append_line(directory / "attempts.jsonl", attempt)
  return lock, trainer, attempt


def _population_result(task: dict, trainer, summary: dict, attempt: dict) -> tuple[bytes, dict]:
  """The finished population's results as Parquet bytes, and its info record."""
  cfg = trainer.cfg
  table = result_table(summary["rows"], task["pop_id"])
  stopped = {}
  for p in range(trainer.P):
    if trainer.stopped[p]:
      c, s = trainer.agent_list[p]
      run = Run(cfg.task, c, cfg.replay_ratio, s)
      stopped[run.run_id] = f"agent stopped at env step {trainer.stopped_at[p]}: {trainer.stop_reasons[p]}"
  info = {
    "attempt": attempt,
    "wall_s": summary["wall_s"],
    "env_steps_per_s": summary["env_steps_per_s"],
    "stopped": stopped,
  }
  return _table_bytes(table), info


class StoppedAtDeadline(RuntimeError):
  """The sweep's deadline (`task["stop_at"]`) came first; the population checkpointed and stopped."""


class StoppedBySignal(StoppedAtDeadline):
  """SIGINT or SIGTERM reached the worker; the population checkpointed and stopped."""

  def __init__(self, signum: int, step: int):
    self.signum = signum
    super().__init__(
      f"{signal.Signals(signum).name} at env step {step}: checkpoint written; rerun the bitterwarp-sweep "
      f"command to resume"
    )


def _stopped(summary: dict, total_steps: int) -> StoppedAtDeadline | None:
  """Why a run ended before its last step (a signal or the deadline), or None if it finished."""
  if summary["env_steps"] >= total_steps:
    return None
  if summary.get("interrupted"):
    return StoppedBySignal(summary["interrupted"], summary["env_steps"])
  return StoppedAtDeadline(f"stopped at env step {summary['env_steps']} (the sweep's deadline)")


def run_population(task: dict, directory: str | os.PathLike, threads: int = 1) -> tuple[bytes, dict]:
  """Trains (or resumes) one population to the end; returns its results as Parquet bytes and info.

  Args:
    task: {"pop_id", "train_config", optional "stop_at"} as the driver sends them; at the wall-clock
      time `stop_at` (epoch seconds) the run checkpoints and raises `StoppedAtDeadline`.
    directory: the population's directory (the loop runs in its run/ subfolder).
    threads: torch CPU threads (0 keeps torch's default).
  """
  from bitterwarp.trainer.loop import stop_on_signals

  lock, trainer, attempt = _open_population(task, Path(directory), threads)
  try:
    with stop_on_signals([trainer], force_on_second=False):
      summary = trainer.run(deadline=task.get("stop_at"))
    stopped = _stopped(summary, trainer.cfg.total_steps)
    if stopped is not None:
      raise stopped
    return _population_result(task, trainer, summary, attempt)
  finally:
    lock.release()


def run_populations(tasks_: Sequence[dict], directories: Sequence[Path], threads: int = 1) -> list:
  """Several populations in one process, co-run with `loop.run_together` (one CUDA stream each).

  Returns, per population, (Parquet bytes, info) or the exception that ended it
  (`StoppedAtDeadline` included); one that cannot even be built (e.g. its directory holds another
  run's checkpoint) gets its exception and the others run. Raises `PopulationBusy` (holding
  nothing) if any directory is held by another live process.
  """
  from bitterwarp.trainer.loop import run_together, stop_on_signals

  out: list = [None] * len(tasks_)
  opened: dict[int, tuple] = {}
  try:
    for k, (task, directory) in enumerate(zip(tasks_, directories, strict=True)):
      try:
        opened[k] = _open_population(task, Path(directory), threads)
      except PopulationBusy:
        raise
      except Exception as exc:  # noqa: BLE001 (this population's outcome; the others go on)
        out[k] = exc
  except BaseException:
    for lock, _, _ in opened.values():
      lock.release()
    raise
  try:
    deadline = min((t["stop_at"] for t in tasks_ if t.get("stop_at")), default=None)
    trainers = [tr for _, tr, _ in opened.values()]
    with stop_on_signals(trainers, force_on_second=False):
      summaries = run_together(trainers, deadline=deadline)
    for (k, (_, trainer, attempt)), summary in zip(opened.items(), summaries, strict=True):
      if isinstance(summary, BaseException):
        out[k] = summary
      elif _stopped(summary, trainer.cfg.total_steps) is not None:
        out[k] = _stopped(summary, trainer.cfg.total_steps)
      else:
        try:
          out[k] = _population_result(tasks_[k], trainer, summary, attempt)
        except Exception as exc:  # noqa: BLE001 (per population)
          out[k] = exc
    return out
  finally:
    for lock, _, _ in opened.values():
      lock.release()


def _die_with_parent(parent: int) -> None:
  """Linux: SIGKILL this process when its parent dies (no orphan keeps training unseen)."""
  with contextlib.suppress(Exception):
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
  if os.getppid() != parent:  # the parent died before prctl took effect
    os._exit(1)


def _write_outcome(directory: Path, outcome) -> int:
  """Writes one population's outcome files; returns its exit code (0, EXIT_STOPPED or 3)."""
  if isinstance(outcome, StoppedAtDeadline):
    _write_atomic(directory / "stopped.json", json.dumps({"reason": str(outcome)}).encode())
    if isinstance(outcome, StoppedBySignal):
      print(f"population {directory.name}: {outcome}", file=sys.stderr)
      return 128 + outcome.signum
    return EXIT_STOPPED
  if isinstance(outcome, BaseException):
    tb = "".join(traceback.format_exception(outcome))
    _write_atomic(
      directory / "error.json",
      json.dumps({"error": f"{type(outcome).__name__}: {outcome}", "traceback": tb}).encode(),
    )
    print(tb, file=sys.stderr)
    return 3
  data, info = outcome
  _write_atomic(directory / "result.parquet", data)
  info["sha256"] = _sha256(data)
  _write_atomic(directory / "result.json", json.dumps(info, sort_keys=True).encode())
  return 0


def worker_main(argv: Sequence[str]) -> int:
  """`python -m bitterwarp.trainer.study.sweep worker POP_DIR [POP_DIR ...] THREADS PARENT_PID` (local).

  Each POP_DIR holds a task.json; several are co-run in this process. Each gets result.* files,
  stopped.json (the deadline came first) or error.json. Exit code: 0 when all finished, EXIT_BUSY
  when a directory was held by another process (nothing ran), else the largest of the outcomes'.
  """
  directories, threads, parent = [Path(a) for a in argv[:-2]], int(argv[-2]), int(argv[-1])
  _die_with_parent(parent)
  logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
  tasks_ = [json.loads((d / "task.json").read_text()) for d in directories]
  try:
    if len(directories) == 1:
      try:
        outcomes = [run_population(tasks_[0], directories[0], threads)]
      except PopulationBusy:
        raise
      except Exception as exc:  # noqa: BLE001 (written to error.json)
        outcomes = [exc]
    else:
      outcomes = run_populations(tasks_, directories, threads)
  except PopulationBusy as exc:
    print(exc, file=sys.stderr)
    return EXIT_BUSY
  codes = [_write_outcome(d, o) for d, o in zip(directories, outcomes, strict=True)]
  return max(codes)


def _ray_task(task: dict, directory: str, threads: int) -> tuple[bytes, dict]:
  """The Ray task body: the worker function, with the loop's logs in the population's worker.log."""
  Path(directory).mkdir(parents=True, exist_ok=True)
  handler = logging.FileHandler(Path(directory) / "worker.log")
  handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
  root = logging.getLogger("bitterwarp")
  root.addHandler(handler)
  root.setLevel(logging.INFO)
  root.propagate = False  # the file has them; the driver's console shows the sweep's progress
  try:
    return run_population(task, directory, threads)
  finally:
    root.removeHandler(handler)
    root.propagate = True
    handler.close()


# ---------------------------------------------------------------------------------------------
# Backends (driver side)
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Outcome:
  """How an attempt ended: ok with (data, info), busy, or an error message."""

  pop_id: str
  ok: bool
  data: bytes = b""
  info: dict = dataclasses.field(default_factory=dict)
  error: str = ""
  busy: bool = False
  stopped: bool = False  # the sweep's deadline came first: back to pending, no failure


def _tail(path: Path, n: int = 3000) -> str:
  try:
    return path.read_bytes()[-n:].decode(errors="replace")
  except OSError:
    return ""


class LocalBackend:
  """One worker process per device; a fresh process per population attempt."""

  name = "local"

  def __init__(self, device: str, workers: int = 0, threads: int = 1, corun: int = 1):
    import torch

    self.threads, self.corun = threads, max(int(corun), 1)
    gpus = []
    if device != "cpu" and torch.cuda.is_available():
      visible = os.environ.get("CUDA_VISIBLE_DEVICES")
      ids = [s.strip() for s in visible.split(",") if s.strip()] if visible else None
      n = torch.cuda.device_count()
      gpus = (ids or [str(i) for i in range(n)])[:n]
    elif device == "cuda":
      raise SpecError("loop.device is cuda but torch sees no GPU here; use auto or cpu")
    if gpus:
      if workers and workers != len(gpus):
        log.warning("local backend: one worker per GPU (%d), not %d", len(gpus), workers)
      self.slots = [f"cuda:{g}" for g in gpus]
    else:
      self.slots = [f"cpu#{k}" for k in range(max(workers, 1))]
    # slot -> (proc, the pop_ids it co-runs, log file)
    self.procs: dict[str, tuple[subprocess.Popen, list[str], Any]] = {}

  def free_slots(self) -> list[str]:
    return [s for s in self.slots if s not in self.procs]

  def submit(self, slot: str, bundle: Sequence[tuple[str, dict, Path]]) -> None:
    """Starts one worker process for the (pop_id, task, directory) items of `bundle` (co-run)."""
    for _, task, directory in bundle:
      directory.mkdir(parents=True, exist_ok=True)
      for name in ("result.parquet", "result.json", "error.json", "stopped.json"):
        (directory / name).unlink(missing_ok=True)
      _write_atomic(directory / "task.json", json.dumps(task, sort_keys=True).encode())
    env = dict(os.environ)
    if slot.startswith("cuda:"):
      env["CUDA_VISIBLE_DEVICES"] = slot.removeprefix("cuda:")
    logf = open(bundle[0][2] / "worker.log", "ab")  # noqa: SIM115 (closed when the process is reaped)
    cmd = [sys.executable, "-m", "bitterwarp.trainer.study.sweep", "worker", *(str(d) for _, _, d in bundle)]
    cmd += [str(self.threads), str(os.getpid())]
    proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
    self.procs[slot] = (proc, [pop_id for pop_id, _, _ in bundle], logf)

  def running(self) -> dict[str, str]:
    return {pop_id: slot for slot, (_, pop_ids, _) in self.procs.items() for pop_id in pop_ids}

  def poll(self, timeout: float, out: Path) -> list[Outcome]:
    deadline = time.monotonic() + timeout
    while True:
      done = []
      for slot, (proc, pop_ids, logf) in list(self.procs.items()):
        rc = proc.poll()
        if rc is None:
          continue
        logf.close()
        del self.procs[slot]
        log_file = pop_dir(out, pop_ids[0]) / "worker.log"
        done.extend(self._outcome(p, rc, pop_dir(out, p), log_file) for p in pop_ids)
      if done or time.monotonic() >= deadline:
        return done
      time.sleep(0.05)

  @staticmethod
  def _outcome(pop_id: str, rc: int, directory: Path, log_file: Path | None = None) -> Outcome:
    """One population's outcome from its files (a co-run worker writes one set per population)."""
    if (directory / "result.json").is_file():
      try:
        info = json.loads((directory / "result.json").read_text())
        data = (directory / "result.parquet").read_bytes()
      except (OSError, json.JSONDecodeError) as exc:
        return Outcome(pop_id, False, error=f"worker exited 0 but its result is unreadable: {exc}")
      if _sha256(data) != info.get("sha256"):
        return Outcome(pop_id, False, error="worker's result.parquet fails its SHA-256")
      return Outcome(pop_id, True, data=data, info=info)
    if rc == EXIT_BUSY:
      return Outcome(pop_id, False, busy=True, error="population directory locked by another process")
    if (directory / "stopped.json").is_file():
      return Outcome(pop_id, False, stopped=True, error="stopped at the sweep's deadline (checkpointed)")
    try:
      err = json.loads((directory / "error.json").read_text())["error"]
    except (OSError, json.JSONDecodeError, KeyError):
      how = f"killed by signal {-rc}" if rc < 0 else f"exited with code {rc}"
      err = f"worker {how}; log tail: {_tail(log_file or directory / 'worker.log', 1500)}"
    return Outcome(pop_id, False, error=err)

  def close(self) -> None:
    """Stops running workers: SIGTERM (each writes a checkpoint, then exits), SIGKILL after 60 s."""
    for proc, _, _ in self.procs.values():
      with contextlib.suppress(ProcessLookupError):
        proc.terminate()
    t0 = time.monotonic()
    for proc, _, logf in self.procs.values():
      try:
        proc.wait(timeout=max(60 - (time.monotonic() - t0), 0.1))
      except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
      logf.close()
    self.procs.clear()


class RayBackend:
  """One Ray task per population (num_gpus=1 on GPU clusters, 0 on CPU), driver-side retries."""

  name = "ray"

  def __init__(self, device: str, address: str = "", num_cpus: int = 0, threads: int = 1):
    try:
      import ray
    except ImportError:
      raise SpecError("the ray backend needs Ray: pip install 'bitterwarp[ray]'") from None
    self.ray = ray
    kw: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING}
    if address:
      kw["address"] = address
    elif num_cpus:
      kw["num_cpus"] = num_cpus
    ray.init(**kw)
    res = ray.cluster_resources()
    gpus = int(res.get("GPU", 0))
    if device == "cuda" and not gpus:
      raise SpecError("loop.device is cuda but the Ray cluster has no GPU; use auto or cpu")
    self.num_gpus = 1 if gpus and device != "cpu" else 0
    cpus = max(threads, 1)  # a task reserves the CPU threads its torch uses
    self.capacity = gpus if self.num_gpus else max(int(res.get("CPU", 1)) // cpus, 1)
    self.threads = threads
    # max_retries=0: the driver retries (and counts) failed attempts itself, through the ledger.
    self.remote = ray.remote(_ray_task).options(num_gpus=self.num_gpus, num_cpus=cpus, max_retries=0)
    self.refs: dict[Any, tuple[str, str]] = {}  # ref -> (pop_id, slot)
    self._n = 0
    log.info("ray: %s, %d slot(s) of %s", res, self.capacity, "1 GPU" if self.num_gpus else "1 CPU")

  def free_slots(self) -> list[str]:
    n = self.capacity - len(self.refs)
    out = []
    for _ in range(max(n, 0)):
      self._n += 1
      out.append(f"ray#{self._n}")
    return out

  corun = 1  # one population per Ray task

  def submit(self, slot: str, bundle: Sequence[tuple[str, dict, Path]]) -> None:
    for pop_id, task, directory in bundle:
      ref = self.remote.remote(task, str(directory), self.threads)
      self.refs[ref] = (pop_id, slot)

  def running(self) -> dict[str, str]:
    return {pop_id: slot for pop_id, slot in self.refs.values()}

  def poll(self, timeout: float, out: Path) -> list[Outcome]:
    if not self.refs:
      time.sleep(timeout)
      return []
    ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
    outcomes = []
    for ref in ready:
      pop_id, _ = self.refs.pop(ref)
      try:
        data, info = self.ray.get(ref)
        outcomes.append(Outcome(pop_id, True, data=data, info=info))
      except self.ray.exceptions.RayTaskError as exc:
        cause = exc.cause if getattr(exc, "cause", None) is not None else exc
        if isinstance(cause, PopulationBusy):
          outcomes.append(Outcome(pop_id, False, busy=True, error=str(cause)))
        elif isinstance(cause, StoppedAtDeadline):
          outcomes.append(Outcome(pop_id, False, stopped=True, error=str(cause)))
        else:
          outcomes.append(Outcome(pop_id, False, error=f"{type(cause).__name__}: {cause}"))
      except self.ray.exceptions.RayError as exc:  # worker or node died, task lost
        outcomes.append(Outcome(pop_id, False, error=f"Ray: {type(exc).__name__}: {str(exc)[:1500]}"))
    return outcomes

  def close(self) -> None:
    for ref in list(self.refs):
      with contextlib.suppress(Exception):
        self.ray.cancel(ref, force=True)
    self.refs.clear()
    self.ray.shutdown()


# ---------------------------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SweepSummary:
  """What a sweep call did and where things are."""

  out: Path
  runs: dict[str, int]
  populations: int
  failed: list[tuple[str, str]]
  results: Path
  wall_s: float


class _Progress:
  """tqdm over agent env steps (rate and ETA), with runs done/running/failed."""

  def __init__(self, enabled: bool, total: int, initial: int):
    self.bar = None
    if enabled:
      from tqdm import tqdm

      self.bar = tqdm(total=total, initial=initial, unit="agent-step", unit_scale=True, dynamic_ncols=True)

  def update(self, n: int, counts: dict[str, int]) -> None:
    if self.bar is None:
      return
    self.bar.update(max(n - self.bar.n, 0))
    total = sum(counts.values())
    self.bar.set_postfix_str(
      f"runs {counts['done']}/{total} done, {counts['running']} running, {counts['failed']} failed",
      refresh=False,
    )
    self.bar.refresh()

  def write(self, msg: str) -> None:
    if self.bar is None:
      print(msg, file=sys.stderr)
    else:
      self.bar.write(msg)

  def close(self) -> None:
    if self.bar is not None:
      self.bar.close()


def _newest_checkpoint(directory: Path) -> tuple[int, str] | None:
  ck = directory / "run" / "checkpoints"
  best = None
  with contextlib.suppress(OSError):
    for e in os.scandir(ck):
      if e.name.startswith("ckpt-") and e.name.endswith(".ckpt"):
        step = int(e.name[5:-5])
        if best is None or step > best[0]:
          best = (step, e.name)
  return best


def plan(
  spec: SweepSpec, out: str | os.PathLike, workers: int = 1
) -> tuple[list[Run], list[PopulationPlan], list[str]]:
  """Validates the spec and packs the runs the ledger at `out` does not hold yet (nothing written).

  Returns (all runs, plans of the new runs, warnings). Raises `SpecError`.
  """
  runs, warnings = validate(spec)
  path = Path(out) / LEDGER_NAME
  known: dict[str, str] = {}
  if path.is_file():
    led = Ledger(path)
    try:
      known = {r["run_id"]: r["spec_hash"] for r in led.runs()}
      h = spec_hash(spec)
      clash = sorted({known[r.run_id] for r in runs if r.run_id in known and known[r.run_id] != h})
      if clash:
        old = led.settings_of(clash[0]) or {}
        new = settings(spec)
        diff = _diff(old, new)
        raise SpecError(
          f"the ledger in {out} ran these runs with other settings ({diff}); rerun with the same settings "
          f"to resume, or give a new --out for a new sweep"
        )
    finally:
      led.close()
  new = [r for r in runs if r.run_id not in known]
  plans = pack(new, spec, device_memory(spec, workers)) if new else []
  return runs, plans, warnings


def _diff(old: dict, new: dict, prefix: str = "") -> str:
  out = []
  for k in sorted(set(old) | set(new)):
    a, b = old.get(k), new.get(k)
    if isinstance(a, dict) and isinstance(b, dict):
      d = _diff(a, b, f"{prefix}{k}.")
      if d:
        out.append(d)
    elif a != b:
      out.append(f"{prefix}{k}: {a!r} then, {b!r} now")
  return "; ".join(out)


def run_sweep(
  spec: SweepSpec,
  out: str | os.PathLike,
  backend: str = "local",
  workers: int = 0,
  ray_address: str = "",
  ray_num_cpus: int = 0,
  max_retries: int = 2,
  threads: int = 1,
  progress: bool = True,
  poll_s: float = 0.5,
  corun: int = 1,
  stop_after: float = 0.0,
) -> SweepSummary:
  """Runs (or resumes) the grid to completion; see the module docstring.

  The steps, in order: check the arguments and plan the new runs (nothing written yet), take the
  out dir's lock, enter the plans into the ledger and recover what a killed driver left, start the
  backend, then start and follow populations until none is left (or the deadline came), and sum up.

  Args:
    spec: the grid.
    out: the sweep's directory (ledger, populations, results).
    backend: "local" or "ray".
    workers: local CPU worker processes (0: 1; ignored with GPUs, one per GPU).
    ray_address: Ray cluster address ("auto", "ray://host:10001", ...); empty: a local instance.
    ray_num_cpus: CPUs of the local Ray instance (0: all).
    max_retries: failed attempts a population may retry before it is marked failed.
    threads: torch CPU threads per worker (0: torch's default).
    progress: show the progress bar.
    poll_s: driver poll interval.
    corun: populations one local worker runs together on its device (`loop.run_together`, one
      CUDA stream each); the Ray backend runs one per task.
    stop_after: seconds (0: no limit) after which running populations checkpoint and stop, no new
      ones start, and the call returns with them pending; rerunning resumes them.

  Raises:
    SpecError: an invalid spec, settings that clash with the ledger's, or another driver on `out`.
  """
  t0 = time.perf_counter()
  out = Path(out)
  _check_driver_args(backend, max_retries)
  runs, plans, warnings = plan(spec, out, max(workers, 1))  # everything checked before anything is written
  for w in warnings:
    log.warning("%s", w)
  lock = _take_lock(out)
  led = Ledger(out / LEDGER_NAME)
  be = None
  bar = None
  try:
    _enter_plans(led, spec, plans, out)
    be = _open_backend(backend, spec.loop.device, workers, threads, corun, ray_address, ray_num_cpus)
    want = {r.run_id for r in runs}
    mine = {r["pop_id"] for r in led.runs() if r["run_id"] in want}
    bar = _Progress(progress, _steps_total(led, mine), _steps_done(led, mine))
    stop_at = time.time() + stop_after if stop_after > 0 else None
    drive = _Drive(out, led, be, bar, want, mine, max_retries, stop_at)
    while True:
      _launch(drive)
      _follow(drive, poll_s)
      bar.update(_steps_done(led, mine), _counts(led, want))
      if _over(drive):
        break
    return _summary(drive, t0)
  finally:
    _shut_down(led, be, bar, lock, out)


def _check_driver_args(backend: str, max_retries: int) -> None:
  """Raises `SpecError` for a backend or a retry count the driver does not take."""
  if backend not in ("local", "ray"):
    raise SpecError(f"unknown backend {backend!r}: use local or ray")
  if max_retries < 0:
    raise SpecError(f"max_retries must be >= 0, got {max_retries}")


def _take_lock(out: Path) -> _DirLock:
  """Makes the out dir and takes its `sweep.lock`; raises `SpecError` naming the driver that holds it."""
  out.mkdir(parents=True, exist_ok=True)
  try:
    return _DirLock(out / LOCK_NAME)
  except BlockingIOError:
    holder = _tail(out / LOCK_NAME, 200).strip()
    raise SpecError(
      f"another bitterwarp-sweep is running on {out} (pid, host: {holder}); wait for it"
    ) from None


def _enter_plans(led: Ledger, spec: SweepSpec, plans: Sequence[PopulationPlan], out: Path) -> None:
  """Adds the new populations, recovers what a killed driver left (`Ledger.recover`), makes results/."""
  if plans:
    led.add(spec, plans)
  led.recover(out)
  (out / RESULTS_DIR).mkdir(exist_ok=True)


def _open_backend(
  backend: str, device: str, workers: int, threads: int, corun: int, ray_address: str, ray_num_cpus: int
) -> LocalBackend | RayBackend:
  """The backend the driver hands populations to ("local" or "ray")."""
  if backend == "local":
    return LocalBackend(device, workers, threads, corun)
  return RayBackend(device, ray_address, ray_num_cpus, threads)


def _steps_total(led: Ledger, mine: set[str]) -> int:
  """Agent env steps of the populations `mine`, all of them run to the end."""
  pops = {p["pop_id"]: p for p in led.populations()}
  return sum(pops[p]["n_agents"] * json.loads(pops[p]["train_config"])["total_steps"] for p in mine)


def _steps_done(led: Ledger, mine: set[str]) -> int:
  """Agent env steps the populations `mine` have made (to their last checkpoint; all when done or failed)."""
  n = 0
  for p in led.populations():
    if p["pop_id"] not in mine:
      continue
    ts = json.loads(p["train_config"])["total_steps"]
    n += p["n_agents"] * (ts if p["status"] in ("done", "failed") else min(p["last_step"], ts))
  return n


@dataclasses.dataclass
class _Drive:
  """What the driver's loop works on: the ledger, the backend, and the populations of this call."""

  out: Path
  led: Ledger
  be: LocalBackend | RayBackend
  bar: _Progress
  want: set[str]  # run ids of the spec
  mine: set[str]  # pop ids of those runs
  max_retries: int
  stop_at: float | None  # epoch seconds of the deadline (`stop_after`)
  attempts_seen: dict[str, int] = dataclasses.field(default_factory=dict)  # `_report_attempts`'s
  busy_until: dict[str, float] = dataclasses.field(default_factory=dict)  # locked by another process

  def past_deadline(self) -> bool:
    return self.stop_at is not None and time.time() >= self.stop_at


def _launch(d: _Drive) -> None:
  """Starts a bundle of pending populations on each free slot (none once the deadline has passed)."""
  for slot in d.be.free_slots() if not d.past_deadline() else []:
    bundle = _worker_tasks(d)
    if not bundle:
      break
    for pop_id, _, _ in bundle:
      d.led.start(pop_id, f"{socket.gethostname()}:{slot}")
    d.be.submit(slot, bundle)


def _worker_tasks(d: _Drive) -> list[tuple[str, dict, Path]]:
  """The next bundle (`_bundle`) as the backend takes it: (pop_id, worker task, directory) each."""
  bundle = []
  for p in _bundle(d.led, d.mine, d.busy_until, set(d.be.running()), d.be.corun):
    task = {"pop_id": p["pop_id"], "train_config": json.loads(p["train_config"])}
    if d.stop_at is not None:
      task["stop_at"] = d.stop_at
    bundle.append((p["pop_id"], task, pop_dir(d.out, p["pop_id"]).resolve()))
  return bundle


def _follow(d: _Drive, poll_s: float) -> None:
  """One poll of the workers (up to `poll_s`): what their attempts met, outcomes, new checkpoints."""
  for pop_id in d.be.running():  # before poll: a worker that ends now reported its start already
    _report_attempts(d.out, pop_id, d.attempts_seen, d.bar)
  for o in d.be.poll(poll_s, d.out):
    _report_attempts(d.out, o.pop_id, d.attempts_seen, d.bar)
    _finish(d.led, d.out, o, d.max_retries, d.busy_until, d.bar)
  for pop_id in d.be.running():
    newest = _newest_checkpoint(pop_dir(d.out, pop_id))
    if newest and newest[0] > d.led.population(pop_id)["last_step"]:
      d.led.checkpoint(pop_id, f"{POPS_DIR}/{pop_id}/run/checkpoints/{newest[1]}", newest[0])


def _over(d: _Drive) -> bool:
  """No worker runs, and no population is left to start (or the deadline has passed)."""
  return not d.be.running() and (_next(d.led, d.mine, {}, set()) is None or d.past_deadline())


def _summary(d: _Drive, t0: float) -> SweepSummary:
  """What the call did: runs per status, its populations, those failed for good (with their errors)."""
  failed = [(p["pop_id"], p["error"]) for p in d.led.populations("failed") if p["pop_id"] in d.mine]
  return SweepSummary(
    out=d.out,
    runs=_counts(d.led, d.want),
    populations=len(d.mine),
    failed=failed,
    results=d.out / RESULTS_DIR,
    wall_s=time.perf_counter() - t0,
  )


def _shut_down(led: Ledger, be, bar: _Progress | None, lock: _DirLock, out: Path) -> None:
  """Closes the bar and the backend (which stops running workers), recovers, closes the ledger, unlocks."""
  if bar is not None:
    bar.close()
  if be is not None:
    be.close()
  # Populations still running here were stopped by close(): back to pending, no failure counted.
  with contextlib.suppress(Exception):
    led.recover(out)
  led.close()
  lock.release()


def _report_attempts(out: Path, pop_id: str, seen: dict[str, int], bar: _Progress) -> None:
  """Writes to the driver's output what the population's new attempts met: corrupt checkpoints skipped."""
  attempts = read_attempts(pop_dir(out, pop_id))
  for a in attempts[seen.get(pop_id, 0) :]:
    for msg in a.get("corrupt_skipped") or []:
      bar.write(f"population {pop_id}: {msg}")
  seen[pop_id] = len(attempts)


def _next(led: Ledger, mine: set[str], busy_until: dict[str, float], running: set[str], retries: bool = True):
  now = time.monotonic()
  for p in led.populations("pending"):
    if p["pop_id"] in mine and p["pop_id"] not in running and busy_until.get(p["pop_id"], 0) <= now:
      if retries or not p["failures"]:
        return p
  return None


def _bundle(led: Ledger, mine: set[str], busy_until: dict[str, float], running: set[str], corun: int) -> list:
  """The next pending populations for one worker, at most `corun` of them.

  A population that has failed before runs alone: co-run populations share one CUDA context, and
  a fault such as an illegal memory access ends it for all of them (2026-12-13), so a retry in a
  bundle would take its healthy partners down again.
  """
  bundle: list = []
  while len(bundle) < corun:
    p = _next(led, mine, busy_until, running | {b["pop_id"] for b in bundle}, retries=not bundle)
    if p is None:
      break
    bundle.append(p)
    if p["failures"]:
      break
  return bundle


def _counts(led: Ledger, want: set[str]) -> dict[str, int]:
  out = {s: 0 for s in ("pending", "running", "done", "failed")}
  for r in led.runs():
    if r["run_id"] in want:
      out[r["status"]] += 1
  return out


def _finish(led: Ledger, out: Path, o: Outcome, max_retries: int, busy_until: dict, bar: _Progress) -> None:
  if o.ok:
    name = f"{RESULTS_DIR}/{o.pop_id}.parquet"
    _write_atomic(out / name, o.data)
    led.done(o.pop_id, name, _sha256(o.data), o.info.get("stopped", {}), {
      "resumed_from": o.info.get("attempt", {}).get("resumed_from"),
      "wall_s": o.info.get("wall_s"),
    })  # fmt: skip
    return
  if o.stopped:
    led.requeue(o.pop_id, o.error)
    return
  if o.busy:
    led.requeue(o.pop_id, o.error)
    busy_until[o.pop_id] = time.monotonic() + 30
    return
  final = led.failure(o.pop_id, o.error, max_retries)
  first = o.error.strip().splitlines()[0] if o.error.strip() else "unknown error"
  bar.write(f"population {o.pop_id} {'failed for good' if final else 'failed, will retry'}: {first[:300]}")


def driver_alive(out: str | os.PathLike) -> str | None:
  """The "pid host" of the live driver holding `out`'s lock, or None when no driver is running there.

  A driver holds an exclusive lock on sweep.lock while it lives (the kernel drops it when the
  process dies, however it dies), so the lock tells a live driver from a killed one.
  """
  path = Path(out) / LOCK_NAME
  if not path.is_file():
    return None
  try:
    probe = _DirLock(path, record=False)
  except BlockingIOError:
    return _tail(path, 200).strip() or "?"
  probe.release()
  return None


def status_table(out: str | os.PathLike) -> str:
  """A text summary of the ledger at `out`: populations with status, attempts, failures, step.

  Populations the ledger holds as running while no driver is alive are shown as `dead`: their
  driver was killed; rerunning the sweep resumes them from their last checkpoint.
  """
  driver = driver_alive(out)
  led = Ledger(Path(out) / LEDGER_NAME)
  try:
    lines = [
      f"{'pop':6} {'task':20} {'rr':>3} {'P':>3} {'status':8} {'att':>3} {'fail':>4} {'step':>9}  error"
    ]
    for p in led.populations():
      err = (p["error"] or "").strip().splitlines()[:1]
      status = p["status"] if p["status"] != "running" or driver else "dead"
      lines.append(
        f"{p['pop_id']:6} {p['task']:20} {p['replay_ratio']:>3} {p['n_agents']:>3} {status:8} "
        f"{p['attempts']:>3} {p['failures']:>4} {p['last_step']:>9}  {(err[0] if err else '')[:80]}"
      )
    c = led.counts()
    if driver:
      lines.append(
        f"runs: {c['done']} done, {c['running']} running, {c['pending']} pending, {c['failed']} failed "
        f"(driver {driver})"
      )
    else:
      lines.append(
        f"runs: {c['done']} done, {c['running'] + c['pending']} pending, {c['failed']} failed; no driver is "
        f"running"
        + (
          f" ({c['running']} were running when it died: rerun the sweep to resume them)"
          if c["running"]
          else ""
        )
      )
    return "\n".join(lines)
  finally:
    led.close()


if __name__ == "__main__":
  if len(sys.argv) >= 2 and sys.argv[1] == "worker":
    sys.exit(worker_main(sys.argv[2:]))
  sys.exit(
    "usage: python -m bitterwarp.trainer.study.sweep worker POP_DIR THREADS PARENT_PID "
    "(bitterwarp-sweep runs it)"
  )
