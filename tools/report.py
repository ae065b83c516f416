"""Turns the study's Parquet results into a self-contained report folder (index.html + PNG figures).

The aggregation follows Nauman et al. (2024); `bitterwarp.trainer.report` documents every choice:
a run's score is the mean of its last ten evaluation points, aggregates are IQMs with 95%
stratified-bootstrap CIs from rliable, MetaWorld is scored by success rate (and, in its own
figures, by return), and the groups are MetaWorld, DMC without dog and dog. The takeaway table
decides each headline claim of the study as "replicates", "does not" or "not enough data".

    bitterwarp-report results.parquet --out report/
    python -m tools.report out/sweep/results --out docs/study --reps 500

The folder opens offline: `index.html` loads only its own `fig/*.png`; `tables/*.csv` hold the
numbers behind every figure.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
from collections.abc import Sequence

import tyro

from bitterwarp.trainer import report


@dataclasses.dataclass(frozen=True)
class Args:
  results: tyro.conf.Positional[pathlib.Path]
  """Parquet file or dataset folder of results rows (columns of bitterwarp.trainer.results_schema.SCHEMA)"""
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

  p = args.results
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


def main(argv: Sequence[str] | None = None) -> pathlib.Path:
  """CLI entry point: writes the report and prints the path of its index.html."""
  args = tyro.cli(Args, args=argv, prog="bitterwarp-report", description=__doc__.split("\n\n")[0])
  for name in ("reps", "last", "min_runs", "top_k"):
    if getattr(args, name) < 1:
      raise SystemExit(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
  if not args.results.exists():
    raise SystemExit(
      f"no results at {args.results}: pass the Parquet file or folder that bitterwarp-sweep wrote"
    )
  if err := _input_error(args):
    _fail(err)
  rows = report.load_results(args.results)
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
  index = report.build_report(rows, args.out, opts, source=str(args.results))
  print(index)
  return index


if __name__ == "__main__":
  main()
