"""Learning curves of results rows: per task, replay ratio and configuration, over the seeds.

A curve is the mean over seeds of `return` (and, on MetaWorld, `success`) at each evaluation point,
with a band of +-1.96 standard errors of that mean (the seeds' spread; zero with one seed). Rows of
stopped agents (NaN values) are left out. The report (`trainer/report.py`) shows one figure per
task and replay ratio and the summary table; `bitterwarp-curves` writes the same figures alone.

    rows = report.load_results(["runs/tiny", "runs/study"])   # train runs, sweeps, Parquet files
    figs, table = curves.write(rows, "out/fig", last=10)
"""

from __future__ import annotations

import pathlib

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

# The configurations a figure shows at most; with more, the best by score and the baseline.
MAX_CONFIGS = 8
_GROUP = ["task", "config", "replay_ratio"]


def _live(rows: pd.DataFrame) -> pd.DataFrame:
  return rows[np.isfinite(rows["return"].to_numpy(dtype=float))]


def curve(rows: pd.DataFrame, metric: str) -> pd.DataFrame:
  """Mean, standard deviation, seed count and standard error of `metric` over the seeds, per
  (task, config, replay_ratio, env_steps)."""
  g = _live(rows).groupby([*_GROUP, "env_steps"])[metric]
  out = g.agg(["mean", "std", "count"]).reset_index()
  out["sem"] = out["std"].fillna(0.0) / np.sqrt(out["count"].clip(lower=1))
  return out


def summary(rows: pd.DataFrame, last: int = 10) -> pd.DataFrame:
  """Per (task, config, replay_ratio): seeds, the last evaluation step that every seed reached, the
  final return and the score (mean of the last `last` points, as the report scores a run), and the
  success score on MetaWorld; each as mean and std over seeds."""
  out = []
  for (task, config, rr), d in _live(rows).groupby(_GROUP):
    per_seed = []
    for _, s in d.groupby("seed"):
      s = s.sort_values("env_steps")
      tail = s.iloc[-last:]
      per_seed.append(
        (s["env_steps"].iloc[-1], s["return"].iloc[-1], tail["return"].mean(), tail["success"].mean())
      )
    a = np.array(per_seed, dtype=float)
    out.append({
      "task": task, "replay_ratio": int(rr), "config": config, "seeds": len(per_seed),
      "last_step": int(a[:, 0].min()),
      "final_return": a[:, 1].mean(), "final_return_std": a[:, 1].std(),
      "score": a[:, 2].mean(), "score_std": a[:, 2].std(),
      "success_score": a[:, 3].mean() if np.isfinite(a[:, 3]).any() else np.nan,
    })  # fmt: skip
  cols = ["task", "replay_ratio", "config", "seeds", "last_step", "final_return", "final_return_std"]
  return pd.DataFrame(out, columns=[*cols, "score", "score_std", "success_score"])


def shown_configs(table: pd.DataFrame, baseline: str, k: int = MAX_CONFIGS) -> list[str]:
  """The configurations of one (task, RR)'s summary `table` that its figure draws: all, or the `k`
  best by score and the baseline."""
  ranked = table.sort_values("score", ascending=False)["config"].tolist()
  if len(ranked) <= k:
    return sorted(ranked)
  top = ranked[:k]
  if baseline in ranked and baseline not in top:
    top.append(baseline)
  return top


def plot(rows: pd.DataFrame, task: str, rr: int, metric: str, configs, path: pathlib.Path) -> pathlib.Path:
  """One figure: `metric` against env steps for `configs` on `task` at replay ratio `rr`."""
  c = curve(
    rows[(rows["task"] == task) & (rows["replay_ratio"] == rr) & rows["config"].isin(configs)], metric
  )
  fig = Figure(figsize=(6.4, 4.0))
  ax = fig.add_subplot()
  for config in configs:
    d = c[c["config"] == config]
    if not len(d):
      continue
    x, m, e = d["env_steps"].to_numpy(), d["mean"].to_numpy(), 1.96 * d["sem"].to_numpy()
    (line,) = ax.plot(
      x, m, marker="o" if len(x) < 8 else None, ms=3, label=f"{config} (n={int(d['count'].max())})"
    )
    ax.fill_between(x, m - e, m + e, alpha=0.2, color=line.get_color(), lw=0)
  ax.set_xlabel("env steps per agent")
  ax.set_ylabel("success rate" if metric == "success" else "evaluation return")
  ax.set_title(f"{task}, RR {rr}: mean over seeds, band 95% CI of the mean", fontsize=10)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  return path


def write(
  rows: pd.DataFrame,
  out: str | pathlib.Path,
  last: int = 10,
  baseline: str = "none+none+none",
  k: int = MAX_CONFIGS,
  prefix: str = "curves_",
) -> tuple[list[tuple[pathlib.Path, str]], pd.DataFrame]:
  """Writes `out/<prefix><task>_rr<RR>_<metric>.png` per task, replay ratio and metric (`success`
  on MetaWorld only); returns the (path, caption) of each figure and the `summary` table."""
  out = pathlib.Path(out)
  table = summary(rows, last)
  figs = []
  for (task, rr), t in table.groupby(["task", "replay_ratio"]):
    d = rows[(rows["task"] == task) & (rows["replay_ratio"] == rr)]
    configs = shown_configs(t, baseline, k)
    which = "" if len(configs) == len(t) else f" (the best {k} of {len(t)} configurations by score, and SAC)"
    metrics = ["return"] + (["success"] if d["success"].notna().any() else [])
    for metric in metrics:
      p = plot(d, task, int(rr), metric, configs, out / f"{prefix}{task}_rr{rr}_{metric}.png")
      figs.append((p, f"Learning curve, {task}, RR {rr}: {metric}{which}"))
  return figs, table
