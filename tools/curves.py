"""bitterwarp-curves: learning curves (return, and MetaWorld success) from results Parquet files.

    python -m tools.curves runs/study/results --tasks hopper-hop acrobot-swingup \\
        --configs none+none+none none+ln+res cdq+ln+res --out docs/results

Reads a sweep's results folder, single Parquet files, or a loop run's own `metrics.parquet`
(the rows so far of a population that has not finished), and writes one PNG per task and metric
(the mean over seeds at each evaluation point, with a band of +-1.96 standard errors of that
mean), plus `curves.md`: per task and config the seeds, the last evaluation step, the mean return
there and the study's score (mean of the last ten evaluation points), each as mean +- std over
seeds. Rows are deduplicated on (task, config, replay_ratio, seed, env_steps), so overlapping
inputs (a finished result and the same run's metrics.parquet) count once.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Annotated

import matplotlib
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import tyro

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

_KEYS = ["task", "config", "replay_ratio", "seed", "env_steps"]


@dataclasses.dataclass(frozen=True)
class Args:
  inputs: Annotated[tuple[pathlib.Path, ...], tyro.conf.Positional]
  """Results folders or Parquet files (sweep results/, or a run's metrics.parquet)."""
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


def load(inputs) -> pd.DataFrame:
  """All rows of the inputs, deduplicated; missing `success` / `replay_ratio` are filled in."""
  frames = []
  for path in inputs:
    path = pathlib.Path(path)
    files = sorted(path.rglob("*.parquet")) if path.is_dir() else [path]
    for f in files:
      frames.append(pq.read_table(f).to_pandas())
  if not frames:
    raise SystemExit(f"no Parquet files in {', '.join(map(str, inputs))}")
  df = pd.concat(frames, ignore_index=True)
  if "success" not in df:
    df["success"] = np.nan
  if "replay_ratio" not in df:
    df["replay_ratio"] = 0
  if "stopped" in df:
    df = df[~df["stopped"].astype(bool)]
  return df.drop_duplicates(subset=_KEYS, keep="last").sort_values(_KEYS).reset_index(drop=True)


def curve(df: pd.DataFrame, metric: str) -> pd.DataFrame:
  """Mean, standard error and seed count of `metric` per (task, config, RR, env_steps)."""
  g = df.groupby(["task", "config", "replay_ratio", "env_steps"])[metric]
  out = g.agg(["mean", "std", "count"]).reset_index()
  out["sem"] = out["std"].fillna(0.0) / np.sqrt(out["count"])
  return out


def summary(df: pd.DataFrame, last: int = 10) -> pd.DataFrame:
  """Per (task, config, RR): seeds, last step, final return and last-`last` score, mean and std over seeds."""
  rows = []
  for (task, config, rr), d in df.groupby(["task", "config", "replay_ratio"]):
    per_seed = []
    for _, s in d.groupby("seed"):
      s = s.sort_values("env_steps")
      tail = s.iloc[-last:]
      end = (s["env_steps"].iloc[-1], s["return"].iloc[-1])
      per_seed.append((*end, tail["return"].mean(), tail["success"].mean()))
    a = np.array(per_seed, dtype=float)
    rows.append({
      "task": task, "config": config, "replay_ratio": rr, "seeds": len(per_seed),
      "last_step": int(a[:, 0].min()),
      "final_return": a[:, 1].mean(), "final_return_std": a[:, 1].std(),
      "score": a[:, 2].mean(), "score_std": a[:, 2].std(),
      "success_score": a[:, 3].mean() if np.isfinite(a[:, 3]).any() else np.nan,
    })  # fmt: skip
  return pd.DataFrame(rows)


def plot(df: pd.DataFrame, task: str, rr: int, metric: str, path: pathlib.Path) -> pathlib.Path:
  c = curve(df[(df["task"] == task) & (df["replay_ratio"] == rr)], metric)
  fig, ax = plt.subplots(figsize=(6, 4))
  for config, d in c.groupby("config"):
    x, m, e = d["env_steps"].to_numpy(), d["mean"].to_numpy(), 1.96 * d["sem"].to_numpy()
    ax.plot(x, m, label=f"{config} (n={int(d['count'].max())})")
    ax.fill_between(x, m - e, m + e, alpha=0.2)
  ax.set_xlabel("env steps per agent")
  ax.set_ylabel("success rate" if metric == "success" else "evaluation return")
  ax.set_title(f"{task}, RR {rr}")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def main(argv: list[str] | None = None) -> pd.DataFrame:
  args = tyro.cli(Args, args=argv)
  df = load(args.inputs)
  if args.tasks:
    df = df[df["task"].isin(args.tasks)]
  if args.configs:
    df = df[df["config"].isin(args.configs)]
  if args.replay_ratio:
    df = df[df["replay_ratio"] == args.replay_ratio]
  if df.empty:
    raise SystemExit("no rows match the given tasks, configs and RR")
  lines = []
  for (task, rr), d in df.groupby(["task", "replay_ratio"]):
    metrics = ["return"] + (["success"] if d["success"].notna().any() else [])
    for metric in metrics:
      p = plot(d, task, rr, metric, args.out / f"{task}_rr{rr}_{metric}.png")
      lines.append(f"![{task} RR{rr} {metric}]({p.name})")
  s = summary(df, args.last)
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
  (args.out / "curves.md").write_text("\n".join(table + [""] + lines) + "\n")
  print("\n".join(table))
  return s


if __name__ == "__main__":
  main()
