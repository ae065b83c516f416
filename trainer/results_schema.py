"""The results table: one row per (agent, evaluation point), as the loop writes it to Parquet.

This module is the single place that defines the columns. The training loop writes rows with
`SCHEMA`, the sweep appends them to one Parquet dataset, and the report (`trainer/report.py`)
reads them back. A run is one agent of one configuration on one task, replay ratio and seed; its
rows are its evaluation points, ordered by `env_steps`.

    import pyarrow as pa, pyarrow.parquet as pq
    from bitterwarp.trainer import results_schema
    table = pa.Table.from_pylist(rows, schema=results_schema.SCHEMA)   # rows: list of dicts
    pq.write_table(table, "results.parquet")

Column docs are kept on each field (`SCHEMA.field(name).metadata[b"doc"]`) and in `COLUMNS`.
Floats that are undefined for a row are NaN (`success` on DMC, a metric not measured at that
point); a null float, as `pa.Table.from_pandas` writes NaN, is read as NaN.
"""

from __future__ import annotations

import pyarrow as pa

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
    "trainer/evaluator.py's `dormant_critic`.",
  ),
  "srank": (
    pa.float64(),
    "srank_delta (delta = 0.01, Kumar et al. 2021) of the last hidden layer's features of each critic, "
    "averaged over the pair; trainer/evaluator.py's `srank_critic`.",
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
    "Identifier of the run, unique per (task, config, replay_ratio, seed), e.g. the sweep ledger's key.",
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
