"""Turns results into a self-contained report folder (index.html, PNG figures): train runs or sweeps.

The aggregation follows Nauman et al. (2024); `bitterwarp.trainer.study.report` documents every choice:
a run's score is the mean of its last ten evaluation points, aggregates are IQMs with 95%
stratified-bootstrap CIs from rliable, MetaWorld is scored by success rate (and, in its own
figures, by return), and the groups are MetaWorld, DMC without dog and dog. The takeaway table
decides each headline claim of the study as "replicates", "does not" or "not enough data".

    bitterwarp-report runs/demo                         # a train run (its folder or metrics.parquet)
    bitterwarp-report runs/study --out docs/study       # a sweep's folder (finished and running populations)
    bitterwarp-report runs/a runs/b/metrics.parquet     # several of either: one report over all rows

The report starts with the learning curves (per task and replay ratio, a curve per configuration
with its seeds' band); the study's aggregates follow for runs with at least `--last` points.

The folder opens offline: `index.html` loads only its own `fig/*.png`; `tables/*.csv` hold the
numbers behind every figure.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
from collections.abc import Sequence

import tyro

from bitterwarp.trainer.study import report


@dataclasses.dataclass(frozen=True)
class Args:
  results: tyro.conf.Positional[tuple[pathlib.Path, ...]]
  """train run folders or their metrics.parquet, sweep folders, or Parquet files of results rows"""
  out: pathlib.Path = pathlib.Path("report")
  """output folder: index.html, fig/*.png, tables/*.csv (created; files of the same name are replaced)"""
  reps: int = 500
  """bootstrap replications of every confidence interval (the study used 500)"""
  seed: int = 0
  """seed of the bootstraps (the report is reproducible for a given seed)"""
  last: int = 10
  """evaluation points averaged into a run's score; runs with fewer points get no score"""
  min_runs: int = 3
  """complete (config, seed) rows that each pool of a takeaway claim needs, else "not enough data\""""
  top_k: int = 5
  """configurations shown in each performance-profile figure, next to SAC"""
  baseline: str = report.BASELINE
  """configuration that the probability of improvement compares every other one with"""
  title: str = "bitterwarp study report"
  """title of the page"""


def _input_error(args: Args) -> str:
  """Why these results cannot make a report, in one line ("" when they can be read)."""
  from bitterwarp.trainer import config

  for p in args.results:
    if not p.exists():
      return f"no results at {p}: pass a train run, a sweep's folder or a results .parquet file"
    if p.is_dir() and not any(p.rglob("*.parquet")):
      return f"{p} holds no Parquet files: pass the results that bitterwarp-sweep or bitterwarp-train wrote"
    if p.is_file():
      with open(p, "rb") as f:
        if f.read(4) != b"PAR1":
          return f"{p} is not a Parquet file: pass a results .parquet file or a folder of them"
  try:
    config.parse(args.baseline)
  except ValueError as exc:
    return f"--baseline: {exc}"
  return ""


def _fail(msg: str):
  print(f"bitterwarp-report: error: {msg}", file=sys.stderr)
  raise SystemExit(2)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point: writes the report and prints the path of its index.html; returns the exit code."""
  args = tyro.cli(Args, args=argv, prog="bitterwarp-report", description=__doc__.split("\n\n")[0])
  for name in ("reps", "last", "min_runs", "top_k"):
    if getattr(args, name) < 1:
      _fail(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
  if not args.results:
    _fail("no results given: pass a train run, a sweep's folder or a results .parquet file")
  if err := _input_error(args):
    _fail(err)
  try:
    rows = report.load_results(args.results)
  except (FileNotFoundError, ValueError) as exc:
    _fail(str(exc))
  if args.baseline not in set(rows["config"]):
    _fail(
      f"--baseline {args.baseline} is not among the results' configs: "
      f"{', '.join(sorted(set(rows['config'])))}"
    )
  opts = report.ReportOptions(
    reps=args.reps,
    seed=args.seed,
    last=args.last,
    min_runs=args.min_runs,
    top_k=args.top_k,
    baseline=args.baseline,
    title=args.title,
  )
  index = report.build_report(rows, args.out, opts, source=" ".join(map(str, args.results)))
  print(index)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
