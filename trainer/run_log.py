"""Run outputs: a Parquet file of every evaluation point, TensorBoard scalars.

`metrics.parquet` holds one row per (agent, evaluation point), in the results schema
(`trainer/results_schema.py`: the same columns as a sweep's results), rewritten whole and
atomically (`files.atomic_write`) at every evaluation point, so a reader never sees a partial
file and a resumed run, which restores the rows from its checkpoint, rewrites exactly what the
straight run would have. TensorBoard
event files go to `tb/`; a run resumed from step N opens its writer with `purge_step` N + 1 (the
checkpoint at N follows every event logged at N), so TensorBoard drops the events a killed run
wrote after its last checkpoint and keeps the evaluation point at N.
"""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow.parquet as pq

from bitterwarp.trainer import files, results_schema

PARQUET_NAME = "metrics.parquet"


def write_parquet(path: str | os.PathLike, rows: list[dict]) -> None:
  """Writes results rows (dicts with the same keys) atomically as one Parquet table, with the
  columns of `results_schema.SCHEMA` first (`results_schema.table`)."""
  with files.atomic_write(path) as f:
    pq.write_table(results_schema.table(rows), f)


def read_parquet(path: str | os.PathLike) -> list[dict]:
  """The rows of a Parquet file written by `write_parquet`."""
  return pq.read_table(path).to_pylist()


class RunLogger:
  """Parquet rows and TensorBoard scalars of one run directory.

  Args:
    out_dir: the run directory.
    tensorboard: write TensorBoard event files (needs the `tensorboard` package).
    purge_step: on resume, the step from which earlier event files' scalars are dropped.
  """

  def __init__(self, out_dir: str | os.PathLike, tensorboard: bool = True, purge_step: int | None = None):
    self.out_dir = Path(out_dir)
    self.out_dir.mkdir(parents=True, exist_ok=True)
    self.parquet_path = self.out_dir / PARQUET_NAME
    self.tb = None
    if tensorboard:
      from torch.utils.tensorboard import SummaryWriter

      self.tb = SummaryWriter(log_dir=str(self.out_dir / "tb"), purge_step=purge_step)

  def write_rows(self, rows: list[dict]) -> None:
    if rows:
      write_parquet(self.parquet_path, rows)

  def scalars(self, values: dict[str, float], step: int) -> None:
    """Adds scalars tag -> value at `step` (non-finite values are written as they are)."""
    if self.tb is None:
      return
    for tag, v in values.items():
      self.tb.add_scalar(tag, float(v), global_step=int(step))

  def flush(self) -> None:
    if self.tb is not None:
      self.tb.flush()

  def close(self) -> None:
    if self.tb is not None:
      self.tb.close()
      self.tb = None
