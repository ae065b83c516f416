"""bitterwarp-curves: the learning curves of `bitterwarp-report` alone (PNGs and curves.md).

    bitterwarp-curves runs/study --tasks hopper-hop acrobot-swingup \\
        --configs none+none+none none+ln+res cdq+ln+res --out docs/results

`bitterwarp-report` draws the same curves at the top of its page; this alias writes only them,
for a quick look at runs in progress or for a docs page. Inputs as the report's: train runs (the
folder or its metrics.parquet), sweep folders, Parquet files; each evaluation point counts once.
The figures and the table come from `bitterwarp.trainer.study.curves`.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
from collections.abc import Sequence
from typing import Annotated

import numpy as np
import tyro

from bitterwarp.trainer.study import curves, report


@dataclasses.dataclass(frozen=True)
class Args:
  inputs: Annotated[tuple[pathlib.Path, ...], tyro.conf.Positional]
  """Train runs (folder or metrics.parquet), sweep folders, or Parquet files of results rows."""
  out: pathlib.Path = pathlib.Path("curves")
  """Output folder (PNGs and curves.md)."""
  tasks: tuple[str, ...] = ()
  """Tasks to plot (default: all in the inputs)."""
  configs: tuple[str, ...] = ()
  """Configs to plot (default: all)."""
  replay_ratio: int = 0
  """Only this RR (0: each RR gets its own curves)."""
  last: int = 10
  """Evaluation points in the score (the study: 10)."""


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point: writes the figures and curves.md, prints the table; returns the exit code."""
  args = tyro.cli(Args, args=argv, prog="bitterwarp-curves", description=__doc__.split("\n\n")[0])
  try:
    df = report.load_results(args.inputs)
  except (FileNotFoundError, ValueError) as exc:
    print(f"bitterwarp-curves: error: {exc}", file=sys.stderr)
    return 2
  if args.tasks:
    df = df[df["task"].isin(args.tasks)]
  if args.configs:
    df = df[df["config"].isin(args.configs)]
  if args.replay_ratio:
    df = df[df["replay_ratio"] == args.replay_ratio]
  if df.empty:
    print("bitterwarp-curves: error: no rows match the given tasks, configs and RR", file=sys.stderr)
    return 2
  # Every configuration in each figure; file names <task>_rr<RR>_<metric>.png, as docs/results.md's.
  figs, s = curves.write(df, args.out, args.last, k=max(df["config"].nunique(), 1), prefix="")
  table = [
    "| task | RR | config | seeds | last step | final return | score (last 10) | success (last 10) |",
    "|---|---|---|---|---|---|---|---|",
  ]
  for r in s.itertuples():
    succ = "" if np.isnan(r.success_score) else f"{r.success_score:.2f}"
    table.append(
      f"| {r.task} | {r.replay_ratio} | {r.config} | {r.seeds} | {r.last_step:,} | "
      f"{r.final_return:.1f} ± {r.final_return_std:.1f} | {r.score:.1f} ± {r.score_std:.1f} | {succ} |"
    )
  lines = [f"![{cap}]({p.name})" for p, cap in figs]
  (args.out / "curves.md").write_text("\n".join(table + [""] + lines) + "\n")
  print("\n".join(table))
  return 0


if __name__ == "__main__":
  sys.exit(main())
