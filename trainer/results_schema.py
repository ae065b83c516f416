"""The results table: one row per (agent, evaluation point), as the loop writes it to Parquet.

This module is the single place that defines the columns. The training loop writes its rows
(`metrics.parquet`) with every column of `SCHEMA` under its final name (`table`), the sweep
gathers the same rows into one Parquet dataset, and the report (`trainer/report.py`) reads either
back (`upgrade` turns files written by older code, with the names in `RENAMED` and without the
config parts or `run_id`, into this schema). A run is one agent of one configuration on one task,
replay ratio and seed; its rows are its evaluation points, ordered by `env_steps`.

    import pyarrow as pa, pyarrow.parquet as pq
    from bitterwarp.trainer import results_schema
    table = pa.Table.from_pylist(rows, schema=results_schema.SCHEMA)   # rows: list of dicts
    pq.write_table(table, "results.parquet")

Column docs are kept on each field (`SCHEMA.field(name).metadata[b"doc"]`) and in `COLUMNS`.
Floats that are undefined for a row are NaN (`success` on DMC, a metric not measured at that
point); a null float, as `pa.Table.from_pandas` writes NaN, is read as NaN.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

# name -> (arrow type, doc). Order is the column order of the files.
COLUMNS: dict[str, tuple[pa.DataType, str]] = {
  "task": (pa.string(), "Task name as registered in `bitterwarp.tasks`, e.g. 'hopper-hop', 'hammer'."),
  "suite": (pa.string(), "Benchmark of the task: 'dmc' (DeepMind Control) or 'metaworld'."),
  "config": (pa.string(), "Configuration name `critic+network+plasticity`, e.g. 'cdq+ln+res'."),
  "critic": (pa.string(), "Critic-target part of `config`: 'none', 'cdq', 'top' or 'gpl'."),
  "network": (pa.string(), "Critic-network part of `config`: 'none', 'ln', 'sn' or 'wd'."),
  "plasticity": (pa.string(), "Plasticity part of `config`: 'none', 'res', 'crelu', 'sam' or 'redo'."),
  "seed": (pa.int64(), "Seed of the run (agent); with task, config and replay_ratio it names the run."),
  "replay_ratio": (pa.int64(), "Gradient updates per environment step of the agent (2 and 16 in the study)."),
  "env_steps": (pa.int64(), "Environment steps of this agent at the evaluation point (after action repeat)."),
  "return": (pa.float64(), "Mean undiscounted return of the evaluation episodes at this point."),
  "success": (
    pa.float64(),
    "MetaWorld: fraction of evaluation episodes that reached success (0..1). NaN on DMC.",
  ),
  # The metric definitions are trainer/evaluator.py's (its module docstring); in short:
  "overestimation": (
    pa.float64(),
    "Mean over K evaluation states s_k (actions a_k ~ pi) of Q(s_k, a_k) - the Monte-Carlo soft return "
    "(entropy term included, as the critic's target) from rollouts after (s_k, a_k); Q is the mean of the "
    "two online critics. trainer/evaluator.py's `overestimation`. NaN if the run measured none "
    "(overest_states = 0).",
  ),
  "overestimation_plain": (
    pa.float64(),
    "As `overestimation`, against the plain discounted return (no entropy term).",
  ),
  "overfitting": (
    pa.float64(),
    "Validation TD error / training TD error (mean squared TD error of both online critics against the "
    "update's own target, on the validation replay and on the training replay).",
  ),
  "dormant_ratio": (
    pa.float64(),
    "Fraction of tau-dormant hidden units of both online critics (Sokar et al. 2023), in 0..1; "
    "trainer/evaluator.py's `dormant_ratio`.",
  ),
  "srank": (
    pa.float64(),
    "srank_delta (delta = 0.01, Kumar et al. 2021) of the last hidden layer's features of each critic, "
    "averaged over the pair; trainer/evaluator.py's `srank`.",
  ),
  "critic_param_norm": (
    pa.float64(),
    "L2 norm over all parameters of the critic pair (LayerNorm gains too).",
  ),
  "critic_grad_norm": (
    pa.float64(),
    "L2 norm of the gradient of the critic loss at the current parameters, on a training batch.",
  ),
  "actor_param_norm": (pa.float64(), "L2 norm over all parameters of the actor."),
  "actor_grad_norm": (
    pa.float64(),
    "L2 norm of the gradient of the actor loss at the current parameters, on a training batch.",
  ),
  "run_id": (
    pa.string(),
    "Identifier of the run, unique per (task, config, replay_ratio, seed): `run_id()`, "
    "'<task>/rr<RR>/<config>/seed<seed>' (the sweep ledger's key too).",
  ),
}

# Key columns are never null. Float columns are nullable only because pyarrow's pandas conversion turns
# NaN into null (`Table.from_pandas`); the report reads null floats back as NaN.
SCHEMA: pa.Schema = pa.schema(
  [
    pa.field(name, typ, nullable=pa.types.is_floating(typ), metadata={"doc": doc})
    for name, (typ, doc) in COLUMNS.items()
  ]
)
"""The Arrow schema of the results; see `COLUMNS` for each column's meaning."""

# Columns that name a run, and the per-point measurements.
KEY_COLUMNS = ("task", "suite", "config", "critic", "network", "plasticity", "seed", "replay_ratio", "run_id")
METRIC_COLUMNS = (
  "overestimation",
  "overestimation_plain",
  "overfitting",
  "dormant_ratio",
  "srank",
  "critic_param_norm",
  "critic_grad_norm",
  "actor_param_norm",
  "actor_grad_norm",
)
SUITES = ("dmc", "metaworld")
# Where results live: a train run's rows (`<run dir>/metrics.parquet`), a sweep's finished
# populations (`<sweep dir>/results/<pop_id>.parquet`) and its populations' rows so far
# (`<sweep dir>/pops/<pop_id>/run/metrics.parquet`).
RUN_FILE = "metrics.parquet"
SWEEP_RESULTS_DIR = "results"
SWEEP_POPS_DIR = "pops"
# Metric columns as older code wrote them (the loop's `metrics.parquet` before it logged the final
# names): old name -> name in `SCHEMA`. `upgrade` applies it.
RENAMED = {"dormant_critic": "dormant_ratio", "srank_critic": "srank"}
# Metric columns a run may not measure (overest_states = 0): NaN when absent.
OPTIONAL_COLUMNS = ("success", "overestimation", "overestimation_plain")


def run_id(task: str, replay_ratio: int, config: str, seed: int) -> str:
  """The `run_id` of a run: '<task>/rr<RR>/<config>/seed<seed>'."""
  return f"{task}/rr{int(replay_ratio)}/{config}/seed{int(seed)}"


def run_columns(task: str, config: str, replay_ratio: int, seed: int) -> dict[str, str]:
  """The columns derived from a run's name: the three parts of `config` and `run_id`."""
  parts = config.split("+")
  if len(parts) != 3:
    raise ValueError(f"config {config!r} is not of the form critic+network+plasticity")
  critic, network, plasticity = parts
  return {
    "critic": critic,
    "network": network,
    "plasticity": plasticity,
    "run_id": run_id(task, replay_ratio, config, seed),
  }


def table(rows: list[dict]) -> pa.Table:
  """Rows (dicts) as a results table: the columns of `SCHEMA` first, cast to its types, then the
  rows' other fields in the order of the first row.

  Raises:
    ValueError: if the rows lack a column of `SCHEMA`.
  """
  raw = pa.Table.from_pylist(rows)
  missing = [n for n in COLUMNS if n not in raw.column_names]
  if missing:
    raise ValueError(f"the rows lack the results columns {missing}")
  extras = [n for n in raw.column_names if n not in COLUMNS]
  fields = list(SCHEMA) + [raw.schema.field(n) for n in extras]
  cols = [raw[n].cast(SCHEMA.field(n).type) for n in COLUMNS] + [raw[n] for n in extras]
  return pa.Table.from_arrays(cols, schema=pa.schema(fields))


def upgrade(t: pa.Table) -> pa.Table:
  """Results written by any version of bitterwarp, in this schema (extra columns kept).

  Renames the columns in `RENAMED`, adds NaN `OPTIONAL_COLUMNS` and, where absent, the config parts
  and `run_id` (from task, config, replay_ratio and seed). Tables already in the schema come back
  unchanged. A table that still lacks a column fails `check` afterwards.
  """
  for old, new in RENAMED.items():
    if old in t.column_names and new not in t.column_names:
      t = t.rename_columns([new if n == old else n for n in t.column_names])
  for name in OPTIONAL_COLUMNS:
    if name not in t.column_names:
      t = t.append_column(pa.field(name, pa.float64()), pa.array([float("nan")] * len(t), pa.float64()))
  derived = ("critic", "network", "plasticity", "run_id")
  need = ("task", "config", "replay_ratio", "seed")
  if any(n not in t.column_names for n in derived) and all(n in t.column_names for n in need):
    keys = zip(*(t[n].to_pylist() for n in need), strict=True)
    cols = [run_columns(task, c, rr, s) for task, c, rr, s in keys]
    for name in derived:
      if name not in t.column_names:
        t = t.append_column(pa.field(name, pa.string()), pa.array([c[name] for c in cols], pa.string()))
  return t


def doc(name: str) -> str:
  """The documentation of column `name`."""
  return COLUMNS[name][1]


def check(schema: pa.Schema) -> None:
  """Raises ValueError unless `schema` has every column of `SCHEMA` with a castable type.

  Extra columns are allowed (they are ignored by the report).
  """
  missing = [n for n in COLUMNS if n not in schema.names]
  if missing:
    raise ValueError(
      f"results lack the columns {missing}; write them with bitterwarp.trainer.results_schema.SCHEMA"
    )
  for name, (typ, _) in COLUMNS.items():
    got = schema.field(name).type
    numeric = pa.types.is_integer(typ) or pa.types.is_floating(typ)
    if got != typ and not (numeric and (pa.types.is_integer(got) or pa.types.is_floating(got))):
      raise ValueError(f"column {name!r} has type {got}, expected {typ}")


def result_files(path: str | os.PathLike) -> list[Path]:
  """The Parquet files of results at `path`: a Parquet file, a train run's directory, a sweep's
  directory (its finished populations and the rows so far of the others), or any folder of
  Parquet files (searched recursively).

  Raises:
    FileNotFoundError: when `path` holds no results, with what it expected.
  """
  path = Path(path)
  if path.is_file():
    return [path]
  if not path.is_dir():
    raise FileNotFoundError(f"no results at {path}: it does not exist")
  if (path / RUN_FILE).is_file():
    return [path / RUN_FILE]
  if (path / SWEEP_RESULTS_DIR).is_dir() or (path / SWEEP_POPS_DIR).is_dir():
    # The populations' own rows first: a finished population's result file (later) wins.
    files = sorted((path / SWEEP_POPS_DIR).glob(f"*/run/{RUN_FILE}"))
    files += sorted((path / SWEEP_RESULTS_DIR).glob("*.parquet"))
  else:
    files = sorted(path.rglob("*.parquet"))
  if not files:
    raise FileNotFoundError(
      f"no results in {path}: pass a train run (its folder or metrics.parquet), a sweep's folder, "
      "or Parquet files of results rows"
    )
  return files


def load(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> pa.Table:
  """The results rows of one or several inputs (see `result_files`) in `SCHEMA`, files of older
  code upgraded (`upgrade`), sorted by (run_id, env_steps).

  A run's evaluation point that several inputs hold (a sweep's result file and the same
  population's metrics.parquet, or one run passed twice) counts once: the last input's row.

  Raises:
    FileNotFoundError: an input holds no results.
    ValueError: a file lacks a column of `SCHEMA` (after `upgrade`) or has a wrong type.
  """
  if isinstance(paths, str | os.PathLike):
    paths = [paths]
  tables = []
  for path in paths:
    for f in result_files(path):
      t = upgrade(pq.read_table(f))
      try:
        check(t.schema)
      except ValueError as exc:
        raise ValueError(f"{f}: {exc}") from None
      tables.append(t.select(list(COLUMNS)).cast(SCHEMA))
  if not tables:
    raise FileNotFoundError("no results: pass a train run, a sweep's folder, or Parquet files")
  t = pa.concat_tables(tables)
  # Keep the last row of each (run_id, env_steps).
  t = t.append_column("_order", pa.array(range(len(t)), pa.int64()))
  last = t.group_by(["run_id", "env_steps"]).aggregate([("_order", "max")])["_order_max"]
  t = t.take(last).drop_columns(["_order"])
  return t.sort_by([("run_id", "ascending"), ("env_steps", "ascending")])
