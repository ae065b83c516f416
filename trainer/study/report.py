"""The study report: aggregation of the results table, figures and a self-contained HTML page.

Reads the rows of `results_schema.SCHEMA` (one per agent and evaluation point) and aggregates them
as Nauman et al. (2024) do:

- Score of a run: the mean of its last `last` (10) evaluation points, ordered by `env_steps`. A run
  with fewer points has no score and is listed as excluded. Metrics of a run are the same last-ten
  means (NaN points skipped).
- Scores are normalized per suite: DMC return / 1000 (rewards are in [0, 1] over 1000 steps);
  MetaWorld by success rate (0..1), which is what the study's comparisons use, and, in figures of
  their own, by raw return.
- Groups as in the study: MetaWorld, DMC without dog, dog only (`SCORINGS`).
- IQM (25% trimmed mean over all runs and tasks) with 95% stratified-bootstrap percentile CIs from
  `rliable`, 500 replications as in the study; rliable's performance profiles and probability of
  improvement.
- A pool (one configuration, or a marginal over several) enters a group only through complete rows:
  a (config, seed) pair that has a score on every task of that group at that replay ratio. A
  configuration missing a task of the group is left out of that group and listed as incomplete.
- First-order marginals: each regularizer alone on SAC (`none` in the other two slots) and
  marginalized over all partners (every configuration with it in its slot). Second-order: pairs of
  slot values, marginalized over the third slot. Third-order: every configuration ranked. Each per
  replay ratio.
- Metrics vs score, per group with all replay ratios pooled, on run-level last-ten values:
  Spearman matrices (overestimation on a symmetric log scale, norms on a log scale; Spearman's rho
  is rank-based, so these monotone maps change only how values are listed, not rho; tiles with
  p > 0.05 are left blank), and OLS of the score on each metric, with `symlog` applied to every
  metric but the dormant ratio (beta, se, R^2, p from statsmodels).
- Takeaways: each headline claim of the study is an estimate with a 95% stratified-bootstrap CI
  (independent resampling of each pool's runs within tasks), decided by `decide`:
    * "not enough data": a pool the claim needs is missing or has fewer than `min_runs` complete
      rows, or a claim across groups has fewer than two groups;
    * "replicates": the CI lies strictly on the claimed side of 0;
    * "does not": otherwise (the CI contains 0, or lies on the other side).
  The claims and their estimates are listed in `CLAIMS`.

The page opens with the learning curves (`trainer/study/curves.py`: per task and replay ratio, each
configuration's mean over seeds with the band of a 95% CI of that mean), which every run has, even
one too short for a score. `load_results` reads train runs, sweeps or Parquet files, in any number.

`build_report` writes the folder: `index.html`, `fig/*.png` (matplotlib, Agg) and `tables/*.csv`.
The page loads no external resource, so it opens offline.

rliable draws its bootstrap indices from NumPy's global generator; `_seeded` sets and restores it,
so a report is reproducible for a given `seed`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import html
import itertools
import math
import pathlib
import weakref
from collections.abc import Callable, Sequence

import numpy as np
import pandas as pd
import scipy.stats
import statsmodels.api as sm
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from rliable import library as rly

from bitterwarp.trainer import results_schema
from bitterwarp.trainer.config import CRITIC_CHOICES, NETWORK_CHOICES, PLASTICITY_CHOICES
from bitterwarp.trainer.study import curves

SLOTS = ("critic", "network", "plasticity")
SLOT_CHOICES = {"critic": CRITIC_CHOICES, "network": NETWORK_CHOICES, "plasticity": PLASTICITY_CHOICES}
BASELINE = "none+none+none"
# The study's six metrics (critic side), in the Spearman matrices.
STUDY_METRICS = (
  "overestimation",
  "overfitting",
  "dormant_ratio",
  "srank",
  "critic_param_norm",
  "critic_grad_norm",
)
# How each metric is shown in the Spearman matrix (a monotone map, so rho is unchanged).
SPEARMAN_SCALE = {
  "overestimation": "symlog",
  "overestimation_plain": "symlog",
  "critic_param_norm": "log",
  "critic_grad_norm": "log",
  "actor_param_norm": "log",
  "actor_grad_norm": "log",
}
# OLS regressors: symlog of every metric but the dormant ratio (a fraction in 0..1), as in the study.
OLS_RAW = ("dormant_ratio",)
DMC_RETURN_SCALE = 1000.0


@dataclasses.dataclass(frozen=True)
class Scoring:
  """A group of tasks and how its runs are scored.

  Attributes:
    name: file-safe id.
    title: shown in figures and tables.
    suite: "dmc" or "metaworld".
    dog: True for dog tasks only, False for none of them, None for any.
    column: results column scored ("return" or "success").
    scale: the score is `column / scale`.
    study: whether the study's comparisons (Spearman, OLS, takeaways) use this scoring.
  """

  name: str
  title: str
  suite: str
  dog: bool | None
  column: str
  scale: float
  study: bool

  def has_task(self, task: str, suite: str) -> bool:
    return suite == self.suite and (self.dog is None or is_dog(task) == self.dog)


SCORINGS = (
  Scoring("metaworld_success", "MetaWorld (success rate)", "metaworld", None, "success", 1.0, True),
  Scoring("metaworld_return", "MetaWorld (return)", "metaworld", None, "return", 1.0, False),
  Scoring("dmc", "DMC without dog (return / 1000)", "dmc", False, "return", DMC_RETURN_SCALE, True),
  Scoring("dog", "DMC dog (return / 1000)", "dmc", True, "return", DMC_RETURN_SCALE, True),
)
STUDY_SCORINGS = tuple(s for s in SCORINGS if s.study)
SCORING = {s.name: s for s in SCORINGS}


def is_dog(task: str) -> bool:
  """Whether a task is of the dog domain (the study reports it on its own)."""
  return task.split("-")[0] == "dog"


# ---------------------------------------------------------------------------------------------
# Runs
# ---------------------------------------------------------------------------------------------


def load_results(paths: str | pathlib.Path | Sequence[str | pathlib.Path]) -> pd.DataFrame:
  """The results rows of train runs, sweeps or Parquet files (`results_schema.load`: older files
  upgraded, each evaluation point once), in the columns of `results_schema.SCHEMA`."""
  return results_schema.load(paths).to_pandas()


def run_table(rows: pd.DataFrame, last: int = 10) -> pd.DataFrame:
  """One row per run: its key columns, `n_points`, and the last-`last` means of every value.

  Args:
    rows: results rows (the columns of `results_schema.SCHEMA`).
    last: evaluation points averaged at the end of each run (10 in the study).

  Returns:
    A frame indexed by run_id with the key columns, `n_points`, `scored` (n_points >= last) and
    the mean over the last `last` points (by env_steps) of return, success and each metric.

  Raises:
    ValueError: when a run_id names two different runs, or a run has two run_ids.
  """
  keys = [c for c in results_schema.KEY_COLUMNS if c != "run_id"]
  names = rows.groupby("run_id")[keys].nunique()
  bad = names.index[(names > 1).any(axis=1)].tolist()
  if bad:
    raise ValueError(f"run_id names more than one (task, config, seed, replay_ratio): {bad[:5]}")
  ids = rows.groupby(keys)["run_id"].nunique()
  dup = ids[ids > 1]
  if len(dup):
    raise ValueError(f"runs with several run_ids (a grid point run twice?): {dup.index.tolist()[:5]}")
  values = ["return", "success", *results_schema.METRIC_COLUMNS]
  ordered = rows.sort_values(["run_id", "env_steps"], kind="stable")
  tail = ordered.groupby("run_id", sort=True).tail(last)
  out = rows.groupby("run_id", sort=True)[keys].first()
  out["n_points"] = rows.groupby("run_id", sort=True).size()
  out["last_env_steps"] = ordered.groupby("run_id", sort=True)["env_steps"].last()
  with np.errstate(all="ignore"):
    means = tail.groupby("run_id", sort=True)[values].mean()  # skips NaN; all-NaN gives NaN
  out = out.join(means)
  out["scored"] = out["n_points"] >= last
  return out


def score_of(runs: pd.DataFrame, scoring: Scoring) -> pd.Series:
  """The normalized score of each run under `scoring` (NaN where it is undefined)."""
  return runs[scoring.column] / scoring.scale


def group_runs(runs: pd.DataFrame, scoring: Scoring, rr: int | None = None) -> pd.DataFrame:
  """The scored runs of a group (at replay ratio `rr`, or all), with its score as `score`."""
  mask = np.array([scoring.has_task(t, s) for t, s in zip(runs["task"], runs["suite"], strict=True)], bool)
  mask &= runs["scored"].to_numpy()
  if rr is not None:
    mask &= (runs["replay_ratio"] == rr).to_numpy()
  sel = runs[mask].copy()
  sel["score"] = score_of(sel, scoring)
  return sel[np.isfinite(sel["score"].to_numpy())]


@dataclasses.dataclass(frozen=True)
class Pool:
  """Scores of a set of configurations on the tasks of a group.

  Attributes:
    scores: [rows, tasks]; a row is one (config, seed) with a score on every task.
    tasks: the group's tasks (columns).
    keys: (config, seed) of each row.
  """

  scores: np.ndarray
  tasks: tuple[str, ...]
  keys: tuple[tuple[str, int], ...]

  @property
  def configs(self) -> tuple[str, ...]:
    return tuple(sorted({c for c, _ in self.keys}))


def _wide(runs: pd.DataFrame, scorings: Sequence[Scoring], rr: int) -> tuple[pd.DataFrame, tuple[str, ...]]:
  """Scores of the complete (config, seed) rows over the groups' tasks at `rr`, memoized per `runs`."""
  key = (id(runs), tuple(s.name for s in scorings), rr)
  hit = _WIDE_MEMO.get(key)
  if hit is not None and hit[0]() is runs:
    return hit[1], hit[2]
  parts = [group_runs(runs, s, rr) for s in scorings]
  sel = pd.concat(parts) if parts else runs.iloc[:0]
  tasks = tuple(sorted(sel["task"].unique()))
  if len(sel):
    wide = sel.set_index(["config", "seed", "task"])["score"].unstack("task")
    wide = wide.reindex(columns=list(tasks)).dropna(axis=0, how="any").sort_index()
  else:
    wide = pd.DataFrame(columns=list(tasks), index=pd.MultiIndex.from_tuples([], names=["config", "seed"]))
  if len(_WIDE_MEMO) > 256:
    _WIDE_MEMO.clear()
  _WIDE_MEMO[key] = (weakref.ref(runs), wide, tasks)
  return wide, tasks


_WIDE_MEMO: dict = {}


def pool(runs: pd.DataFrame, scorings: Sequence[Scoring], rr: int, configs: Sequence[str]) -> Pool:
  """The complete rows of `configs` on every task of the groups `scorings` at replay ratio `rr`.

  The group's tasks are all tasks of the groups with a scored run at `rr` (of any configuration),
  so a configuration that lacks one of them contributes no row. `runs` (from `run_table`) must not
  be changed in place: the wide table is memoized per object.
  """
  wide, tasks = _wide(runs, scorings, rr)
  if not len(wide):
    return Pool(np.zeros((0, len(tasks))), tasks, ())
  sel = wide[wide.index.get_level_values("config").isin(list(configs))]
  keys = tuple((str(c), int(s)) for c, s in sel.index)
  return Pool(sel.to_numpy(np.float64), tasks, keys)


def configs_where(runs: pd.DataFrame, **slots: str | Sequence[str]) -> list[str]:
  """Configuration names in `runs` whose slots match, e.g. `configs_where(r, network="ln")`.

  A slot value may be a name or a sequence of names; a name prefixed with "!" excludes it.
  """
  table = runs[["config", *SLOTS]].drop_duplicates()
  mask = np.ones(len(table), bool)
  for slot, want in slots.items():
    if isinstance(want, str) and want.startswith("!"):
      mask &= (table[slot] != want[1:]).to_numpy()
    else:
      mask &= table[slot].isin([want] if isinstance(want, str) else list(want)).to_numpy()
  return sorted(table["config"][mask].unique())


# ---------------------------------------------------------------------------------------------
# Interval estimates (rliable)
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _seeded(seed: int):
  """rliable's bootstrap draws from np.random's global state: seed it, then put it back."""
  saved = np.random.get_state()
  np.random.seed(seed)
  try:
    yield
  finally:
    np.random.set_state(saved)


def iqm(scores: np.ndarray) -> float:
  """Interquartile mean over all runs and tasks.

  The same as rliable's `metrics.aggregate_iqm` (scipy's trim_mean, 25% cut from each end of the
  flattened scores), without scipy's per-call argument handling, which dominates inside bootstraps.
  """
  a = np.asarray(scores, np.float64).ravel()
  cut = int(0.25 * a.size)
  if a.size == 0 or cut >= a.size - cut:
    return math.nan
  part = np.partition(a, (cut, a.size - cut - 1))
  return float(np.mean(part[cut : a.size - cut]))


def poi(x: np.ndarray, y: np.ndarray) -> float:
  """P(X > Y) averaged over tasks, ties counting half: rliable's `metrics.probability_of_improvement`.

  rliable computes each task's Mann-Whitney U / (n_x n_y) with scipy; this counts the pairs directly.
  Args: x [runs_x, tasks], y [runs_y, tasks].
  """
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  gt = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
  eq = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
  return float(np.mean(gt + 0.5 * eq))


def interval(
  pools: np.ndarray | Sequence[np.ndarray], func: Callable[..., float], reps: int, seed: int
) -> tuple[float, float, float]:
  """Point estimate and 95% stratified-bootstrap percentile CI of `func` (rliable).

  Args:
    pools: one score matrix [runs, tasks] (rliable's StratifiedBootstrap), or several, resampled
      independently (StratifiedIndependentBootstrap), each with its own rows and tasks.
    func: the statistic, `func(*pools) -> float`.
    reps: bootstrap replications (500 in the study).
    seed: seed of the bootstrap.

  Returns:
    (estimate, lower, upper).
  """
  wrapped = lambda *a: np.array([func(*a)])
  data = pools if isinstance(pools, np.ndarray) else list(pools)
  with _seeded(seed), np.errstate(all="ignore"):
    point, ci = rly.get_interval_estimates({"x": data}, wrapped, reps=reps)
  return float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


def iqm_row(p: Pool, reps: int, seed: int, min_runs: int = 1) -> dict:
  """IQM with CI of a pool, or NaNs when it has fewer than `min_runs` rows."""
  n = len(p.keys)
  row = {"n_rows": n, "n_tasks": len(p.tasks), "n_configs": len(p.configs)}
  if n < max(min_runs, 1):
    return {**row, "iqm": math.nan, "lo": math.nan, "hi": math.nan}
  est, lo, hi = interval(p.scores, iqm, reps, seed)
  return {**row, "iqm": est, "lo": lo, "hi": hi}


def replay_ratios(runs: pd.DataFrame) -> list[int]:
  return sorted(int(r) for r in runs["replay_ratio"].unique())


def first_order(
  runs: pd.DataFrame, scoring: Scoring, rr: int, reps: int = 500, seed: int = 0
) -> pd.DataFrame:
  """Each regularizer alone on SAC and marginalized over its partners, plus SAC itself.

  Returns:
    Rows (slot, value, kind in {"alone", "marginal", "baseline"}, iqm, lo, hi, n_rows, n_tasks,
    n_configs); regularizers absent from the data are left out.
  """
  out = []
  base = pool(runs, [scoring], rr, [BASELINE])
  out.append({"slot": "", "value": "SAC", "kind": "baseline", **iqm_row(base, reps, seed)})
  for slot in SLOTS:
    others = [s for s in SLOTS if s != slot]
    for value in SLOT_CHOICES[slot]:
      if value == "none":
        continue
      marg = configs_where(runs, **{slot: value})
      if not marg:
        continue
      alone = configs_where(runs, **{slot: value}, **{o: "none" for o in others})
      for kind, cfgs in (("alone", alone), ("marginal", marg)):
        out.append(
          {"slot": slot, "value": value, "kind": kind, **iqm_row(pool(runs, [scoring], rr, cfgs), reps, seed)}
        )
  return pd.DataFrame(out)


def second_order(
  runs: pd.DataFrame, scoring: Scoring, rr: int, reps: int = 500, seed: int = 0
) -> pd.DataFrame:
  """Every pair of slot values (`none` included), marginalized over the third slot.

  Returns:
    Rows (slot_a, value_a, slot_b, value_b, iqm, lo, hi, n_rows, n_tasks, n_configs) for the pairs
    present in the data.
  """
  out = []
  for a, b in itertools.combinations(SLOTS, 2):
    for va, vb in itertools.product(SLOT_CHOICES[a], SLOT_CHOICES[b]):
      cfgs = configs_where(runs, **{a: va, b: vb})
      if not cfgs:
        continue
      p = pool(runs, [scoring], rr, cfgs)
      out.append({"slot_a": a, "value_a": va, "slot_b": b, "value_b": vb, **iqm_row(p, reps, seed)})
  return pd.DataFrame(
    out,
    columns=["slot_a", "value_a", "slot_b", "value_b", "n_rows", "n_tasks", "n_configs", "iqm", "lo", "hi"],
  )


def ranking(runs: pd.DataFrame, scoring: Scoring, rr: int, reps: int = 500, seed: int = 0) -> pd.DataFrame:
  """Every configuration with complete rows in the group at `rr`, by IQM (best first).

  Returns:
    Rows (rank, config, iqm, lo, hi, n_rows, n_tasks, n_configs).
  """
  out = []
  for cfg in sorted(runs["config"].unique()):
    p = pool(runs, [scoring], rr, [cfg])
    if p.keys:
      out.append({"config": cfg, **iqm_row(p, reps, seed)})
  df = pd.DataFrame(out, columns=["config", "n_rows", "n_tasks", "n_configs", "iqm", "lo", "hi"])
  df = df.sort_values(["iqm", "config"], ascending=[False, True], kind="stable").reset_index(drop=True)
  df.insert(0, "rank", np.arange(1, len(df) + 1))
  return df


def probability_of_improvement(
  runs: pd.DataFrame, scoring: Scoring, rr: int, baseline: str = BASELINE, reps: int = 500, seed: int = 0
) -> pd.DataFrame:
  """P(config > baseline) of every other configuration (rliable), with CIs.

  Returns:
    Rows (config, poi, lo, hi), best first; empty when the baseline has no complete rows.
  """
  cols = ["config", "poi", "lo", "hi"]
  base = pool(runs, [scoring], rr, [baseline])
  if not base.keys:
    return pd.DataFrame(columns=cols)
  out = []
  for cfg in sorted(runs["config"].unique()):
    p = pool(runs, [scoring], rr, [cfg])
    if cfg == baseline or not p.keys:
      continue
    est, lo, hi = interval([p.scores, base.scores], poi, reps, seed)
    out.append({"config": cfg, "poi": est, "lo": lo, "hi": hi})
  return (
    pd.DataFrame(out, columns=cols).sort_values("poi", ascending=False, kind="stable").reset_index(drop=True)
  )


def performance_profiles(
  runs: pd.DataFrame, scoring: Scoring, rr: int, configs: Sequence[str], reps: int = 500, seed: int = 0
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
  """rliable's score distributions (fraction of runs with score > tau) with CIs.

  Returns:
    (taus [T], profiles {config: [T]}, cis {config: [2, T]}) for the configs with complete rows.
  """
  data = {c: pool(runs, [scoring], rr, [c]).scores for c in configs}
  data = {c: s for c, s in data.items() if s.size}
  if not data:
    return np.zeros(0), {}, {}
  top = max(float(np.max(s)) for s in data.values())
  taus = np.linspace(0.0, max(top, 1e-6) * 1.02, 41)
  with _seeded(seed), np.errstate(all="ignore"):
    # rliable's default (score_distributions) calls np.vectorize per tau; this is the same fraction.
    dist = lambda scores, t: (np.asarray(scores).reshape(-1, 1) > np.asarray(t)[None, :]).mean(axis=0)
    prof, cis = rly.create_performance_profile(data, taus, custom_profile_func=dist, reps=reps)
  return taus, prof, cis


# ---------------------------------------------------------------------------------------------
# Metrics vs score
# ---------------------------------------------------------------------------------------------


def symlog(x: np.ndarray) -> np.ndarray:
  """Symmetric logarithm sign(x) * log(1 + |x|): monotone, defined for negative values."""
  x = np.asarray(x, np.float64)
  return np.sign(x) * np.log1p(np.abs(x))


def _scaled(values: np.ndarray, how: str | None) -> np.ndarray:
  if how == "symlog":
    return symlog(values)
  if how == "log":
    with np.errstate(all="ignore"):
      return np.where(values > 0, np.log(np.where(values > 0, values, 1.0)), np.nan)
  return np.asarray(values, np.float64)


def metric_runs(runs: pd.DataFrame, scoring: Scoring) -> pd.DataFrame:
  """Scored runs of a group, all replay ratios pooled, with `score` (the study's pooling)."""
  return group_runs(runs, scoring, None)


def spearman(
  runs: pd.DataFrame, scoring: Scoring, metrics: Sequence[str] = STUDY_METRICS
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
  """Spearman's rho between score and metrics over a group's runs (pairwise complete).

  Returns:
    (rho, p, n), each a square frame over ["score", *metrics]; NaN where fewer than 3 pairs.
  """
  sel = metric_runs(runs, scoring)
  names = ["score", *metrics]
  cols = {"score": sel["score"].to_numpy(np.float64)}
  for m in metrics:
    cols[m] = _scaled(sel[m].to_numpy(np.float64), SPEARMAN_SCALE.get(m))
  k = len(names)
  rho, p, n = np.full((k, k), np.nan), np.full((k, k), np.nan), np.zeros((k, k), int)
  for i, j in itertools.product(range(k), range(k)):
    x, y = cols[names[i]], cols[names[j]]
    ok = np.isfinite(x) & np.isfinite(y)
    n[i, j] = int(ok.sum())
    if n[i, j] < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
      continue
    r = scipy.stats.spearmanr(x[ok], y[ok])
    rho[i, j], p[i, j] = float(r.statistic), float(r.pvalue)
  frame = lambda a: pd.DataFrame(a, index=names, columns=names)
  return frame(rho), frame(p), frame(n)


def ols(
  runs: pd.DataFrame, scoring: Scoring, metrics: Sequence[str] = results_schema.METRIC_COLUMNS
) -> pd.DataFrame:
  """OLS of the score on each metric alone (with intercept) over a group's runs.

  The regressor is symlog(metric), except for the dormant ratio (raw), as in the study's appendix.

  Returns:
    Rows (metric, transform, beta, se, r2, p, n); NaN where fewer than 3 runs or a constant metric.
  """
  sel = metric_runs(runs, scoring)
  y_all = sel["score"].to_numpy(np.float64)
  out = []
  for m in metrics:
    how = None if m in OLS_RAW else "symlog"
    x = _scaled(sel[m].to_numpy(np.float64), how)
    ok = np.isfinite(x) & np.isfinite(y_all)
    row = {"metric": m, "transform": how or "none", "n": int(ok.sum())}
    if ok.sum() < 3 or np.ptp(x[ok]) == 0:
      out.append({**row, "beta": math.nan, "se": math.nan, "r2": math.nan, "p": math.nan})
      continue
    fit = sm.OLS(y_all[ok], sm.add_constant(x[ok])).fit()
    out.append(
      {
        **row,
        "beta": float(fit.params[1]),
        "se": float(fit.bse[1]),
        "r2": float(fit.rsquared),
        "p": float(fit.pvalues[1]),
      }
    )
  return pd.DataFrame(out, columns=["metric", "transform", "beta", "se", "r2", "p", "n"])


# ---------------------------------------------------------------------------------------------
# Takeaways
# ---------------------------------------------------------------------------------------------

REPLICATES, DOES_NOT, NOT_ENOUGH = "replicates", "does not", "not enough data"


def decide(lo: float, hi: float, direction: str, enough: bool = True) -> str:
  """The takeaway rule: does a claimed effect replicate?

  Args:
    lo, hi: the 95% CI of the estimate (a difference whose null value is 0).
    direction: "greater" (the claim says estimate > 0) or "less" (estimate < 0).
    enough: False when a pool the claim needs is missing or too small.

  Returns:
    "not enough data" when not `enough` (or the CI is undefined); "replicates" when the CI lies
    strictly on the claimed side of 0; "does not" otherwise.
  """
  if direction not in ("greater", "less"):
    raise ValueError(f"direction must be 'greater' or 'less', got {direction!r}")
  if not enough or not (np.isfinite(lo) and np.isfinite(hi)):
    return NOT_ENOUGH
  ok = lo > 0 if direction == "greater" else hi < 0
  return REPLICATES if ok else DOES_NOT


@dataclasses.dataclass(frozen=True)
class Claim:
  """A headline claim of the study and how we estimate it.

  Attributes:
    id: short id.
    text: the claim as the study makes it.
    direction: "greater" or "less": the sign of the estimate the claim predicts.
    estimate: what is estimated (shown in the table).
    rr: "16" for a fixed replay ratio, "max" for the highest in the data (needs two), "each" for one
      row per replay ratio.
    build: (runs, rr, min_runs) -> (pools, func, note) or (None, None, reason).
  """

  id: str
  text: str
  direction: str
  estimate: str
  rr: str
  build: Callable


def _pools_ok(pools: Sequence[Pool], min_runs: int) -> str | None:
  for p in pools:
    if len(p.keys) < min_runs or not p.tasks:
      cfg = ", ".join(p.configs) or "none"
      return f"a pool has {len(p.keys)} complete rows (< {min_runs}; configs: {cfg})"
  return None


def _best_of(runs, rr, min_runs, scorings, slots: dict[str, Sequence[str]], claimed: tuple[str, ...]):
  """claimed combination's IQM minus the best other combination's, over the given slots."""
  names = list(slots)
  combos = [
    c for c in itertools.product(*slots.values()) if configs_where(runs, **dict(zip(names, c, strict=True)))
  ]
  if claimed not in combos:
    return None, None, f"no configuration with {'+'.join(claimed)}"
  pools = {
    c: pool(runs, scorings, rr, configs_where(runs, **dict(zip(names, c, strict=True)))) for c in combos
  }
  pools = {c: p for c, p in pools.items() if len(p.keys) >= min_runs}
  if claimed not in pools or len(pools) < 2:
    return None, None, f"fewer than {min_runs} complete rows for {'+'.join(claimed)} or for every rival"
  order = [claimed, *[c for c in pools if c != claimed]]
  arrays = [pools[c].scores for c in order]
  func = lambda *a: iqm(a[0]) - max(iqm(x) for x in a[1:])
  return arrays, func, f"{len(order) - 1} rivals: " + ", ".join("+".join(c) for c in order[1:])


def _difference(runs, rr, min_runs, scorings, a: dict, b: dict):
  pa_, pb = (
    pool(runs, scorings, rr, configs_where(runs, **a)),
    pool(runs, scorings, rr, configs_where(runs, **b)),
  )
  why = _pools_ok([pa_, pb], min_runs)
  if why:
    return None, None, why
  return [pa_.scores, pb.scores], lambda x, y: iqm(x) - iqm(y), f"{len(pa_.keys)} vs {len(pb.keys)} rows"


def _most_robust(runs, rr, min_runs, slot: str, claimed: str):
  """Robustness of a slot value: its worst first-order marginal IQM over the study's groups."""
  values = [v for v in SLOT_CHOICES[slot] if configs_where(runs, **{slot: v})]
  if claimed not in values or len(values) < 2:
    return None, None, f"no {slot}={claimed} or no rival"
  groups = [s for s in STUDY_SCORINGS if len(group_runs(runs, s, rr))]
  if len(groups) < 2 or not any(g.suite == "metaworld" for g in groups):
    return None, None, "needs MetaWorld and a DMC group"
  arrays, index = [], {}
  for v in values:
    ps = [pool(runs, [g], rr, configs_where(runs, **{slot: v})) for g in groups]
    if any(len(p.keys) < min_runs for p in ps):
      if v == claimed:
        return None, None, f"fewer than {min_runs} complete rows for {slot}={claimed} in some group"
      continue
    index[v] = list(range(len(arrays), len(arrays) + len(ps)))
    arrays += [p.scores for p in ps]
  if len(index) < 2:
    return None, None, "no rival with complete rows in every group"
  rivals = [v for v in index if v != claimed]

  def func(*a):
    rob = {v: min(iqm(a[i]) for i in idx) for v, idx in index.items()}
    return rob[claimed] - max(rob[v] for v in rivals)

  return arrays, func, f"groups: {', '.join(g.name for g in groups)}; rivals: {', '.join(rivals)}"


def _wd_res(runs, rr, min_runs):
  scorings = list(STUDY_SCORINGS)
  keys = {
    "both": dict(network="wd", plasticity="res"),
    "wd": dict(network="wd", plasticity="none"),
    "res": dict(network="none", plasticity="res"),
  }
  ps = {k: pool(runs, scorings, rr, configs_where(runs, **v)) for k, v in keys.items()}
  why = _pools_ok(list(ps.values()), min_runs)
  if why:
    return None, None, why
  if len({p.tasks for p in ps.values()}) != 1:
    return None, None, "pools cover different tasks"
  func = lambda both, wd, res: min(iqm(both) - iqm(wd), iqm(both) - iqm(res))
  tasks = ps["both"].tasks
  return [ps["both"].scores, ps["wd"].scores, ps["res"].scores], func, f"{len(tasks)} tasks of all groups"


CLAIMS = (
  Claim(
    "ln_res_dmc",
    "LN + resets is the best combination on DMC at RR 16",
    "greater",
    "IQM(network=ln, plasticity=res; over critics) - best other (network, plasticity) pair; DMC without dog",
    "16",
    lambda r, rr, m: _best_of(
      r,
      rr,
      m,
      [SCORING["dmc"]],
      {"network": NETWORK_CHOICES, "plasticity": PLASTICITY_CHOICES},
      ("ln", "res"),
    ),
  ),
  Claim(
    "ln_dog",
    "Layer norm is essential on dog",
    "greater",
    "IQM(network=ln) - IQM(network!=ln); dog",
    "each",
    lambda r, rr, m: _difference(r, rr, m, [SCORING["dog"]], {"network": "ln"}, {"network": "!ln"}),
  ),
  Claim(
    "cdq_metaworld",
    "Clipped double Q hurts on MetaWorld",
    "less",
    "IQM(critic=cdq) - IQM(critic=none); MetaWorld success rate",
    "each",
    lambda r, rr, m: _difference(
      r, rr, m, [SCORING["metaworld_success"]], {"critic": "cdq"}, {"critic": "none"}
    ),
  ),
  Claim(
    "sn_robust",
    "Spectral norm is the most robust across suites",
    "greater",
    "min over groups of IQM(network=sn) - max over other network choices of the same",
    "each",
    lambda r, rr, m: _most_robust(r, rr, m, "network", "sn"),
  ),
  Claim(
    "wd_res",
    "Weight decay pairs well with resets",
    "greater",
    "min(IQM(wd+res) - IQM(wd alone), IQM(wd+res) - IQM(res alone)); pairs over critics; all groups",
    "each",
    _wd_res,
  ),
  Claim(
    "res_robust",
    "Resets are the most robust at high replay ratio",
    "greater",
    "min over groups of IQM(plasticity=res) - max over other plasticity choices of the same; highest RR",
    "max",
    lambda r, rr, m: _most_robust(r, rr, m, "plasticity", "res"),
  ),
)


def takeaways(
  runs: pd.DataFrame, reps: int = 500, seed: int = 0, min_runs: int = 3, claims: Sequence[Claim] = CLAIMS
) -> pd.DataFrame:
  """Evaluates each claim (per replay ratio where it names none) with `decide`.

  Returns:
    Rows (claim, text, rr, direction, estimate_of, estimate, lo, hi, verdict, note).
  """
  rrs = replay_ratios(runs)
  out = []
  for c in claims:
    if c.rr == "each":
      todo = rrs
    elif c.rr == "max":
      todo = [max(rrs)] if len(rrs) > 1 else [None]
    else:
      todo = [int(c.rr)]
    for rr in todo:
      row = {"claim": c.id, "text": c.text, "rr": rr, "direction": c.direction, "estimate_of": c.estimate}
      if rr is None:
        arrays, note = None, "needs a high replay ratio next to a lower one"
      elif rr not in rrs:
        arrays, note = None, f"no runs at RR {rr}"
      else:
        arrays, func, note = c.build(runs, rr, min_runs)
      if arrays is None:
        out.append(
          {**row, "estimate": math.nan, "lo": math.nan, "hi": math.nan, "verdict": NOT_ENOUGH, "note": note}
        )
        continue
      est, lo, hi = interval(arrays, func, reps, seed)
      out.append(
        {**row, "estimate": est, "lo": lo, "hi": hi, "verdict": decide(lo, hi, c.direction), "note": note}
      )
  df = pd.DataFrame(out)
  df["rr"] = df["rr"].astype("Int64")  # <NA> where the data has no high replay ratio
  return df


# ---------------------------------------------------------------------------------------------
# Figures (matplotlib's Figure directly: no pyplot, no global backend; PNG through Agg)
# ---------------------------------------------------------------------------------------------

_SLOT_COLOR = {"critic": "#4c72b0", "network": "#dd8452", "plasticity": "#55a868", "": "#333333"}


def _save(fig: Figure, path: pathlib.Path) -> pathlib.Path:
  fig.savefig(path, dpi=110, bbox_inches="tight")
  return path


def _score_ticks(ax) -> None:
  """At most 6 score ticks, in 3 significant digits: tiny early-training scores (0.00125, ...) must
  not run into each other."""
  ax.xaxis.set_major_locator(MaxNLocator(nbins=6))
  ax.xaxis.set_major_formatter(lambda v, _: f"{v:.3g}")


def _errbar_rows(ax, labels, est, lo, hi, colors, marker="o", offset=0.0, label=None):
  y = np.arange(len(labels)) + offset
  est, lo, hi = (np.asarray(v, np.float64) for v in (est, lo, hi))
  ax.hlines(y, lo, hi, colors=colors, lw=2)
  ax.scatter(est, y, c=colors, marker=marker, zorder=3, label=label, edgecolors="black", linewidths=0.5)


def plot_first_order(df: pd.DataFrame, title: str, path: pathlib.Path) -> pathlib.Path:
  regs = df[df["kind"] != "baseline"][["slot", "value"]].drop_duplicates()
  fig = Figure(figsize=(6.4, 0.45 * max(len(regs), 2) + 1.4))
  ax = fig.add_subplot()
  base = df[df["kind"] == "baseline"].iloc[0] if (df["kind"] == "baseline").any() else None
  if base is not None and np.isfinite(base["iqm"]):
    ax.axvspan(base["lo"], base["hi"], color="0.85", zorder=0)
    ax.axvline(base["iqm"], color="0.3", ls="--", lw=1, label="SAC (none+none+none)")
  labels = [f"{s}: {v}" for s, v in zip(regs["slot"], regs["value"], strict=True)]
  colors = [_SLOT_COLOR[s] for s in regs["slot"]]
  for kind, marker, off in (("alone", "s", -0.17), ("marginal", "o", 0.17)):
    sub = regs.merge(df[df["kind"] == kind], on=["slot", "value"], how="left")
    _errbar_rows(
      ax,
      labels,
      sub["iqm"],
      sub["lo"],
      sub["hi"],
      colors,
      marker,
      off,
      "alone on SAC" if kind == "alone" else "marginalized over partners",
    )
  ax.set_yticks(np.arange(len(labels)), labels)
  ax.invert_yaxis()
  ax.set_xlabel("IQM of score (95% CI)")
  _score_ticks(ax)
  ax.set_title(title, fontsize=10)
  ax.grid(axis="x", alpha=0.3)
  ax.legend(fontsize=7, loc="best")
  return _save(fig, path)


def plot_second_order(df: pd.DataFrame, title: str, path: pathlib.Path) -> pathlib.Path:
  fig = Figure(figsize=(13, 4.0), layout="constrained")
  pairs = list(itertools.combinations(SLOTS, 2))
  finite = df["iqm"].to_numpy(np.float64)
  finite = finite[np.isfinite(finite)]
  vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
  digits = 2 if max(abs(vmin), abs(vmax)) < 10 else 0
  im = None
  for k, (a, b) in enumerate(pairs):
    ax = fig.add_subplot(1, 3, k + 1)
    ra, rb = SLOT_CHOICES[a], SLOT_CHOICES[b]
    grid = np.full((len(ra), len(rb)), np.nan)
    sub = df[(df["slot_a"] == a) & (df["slot_b"] == b)]
    for _, r in sub.iterrows():
      grid[ra.index(r["value_a"]), rb.index(r["value_b"])] = r["iqm"]
    im = ax.imshow(
      np.ma.masked_invalid(grid), cmap="viridis", vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1
    )
    for i, j in itertools.product(range(len(ra)), range(len(rb))):
      if np.isfinite(grid[i, j]):
        light = grid[i, j] < (vmin + vmax) / 2
        ax.text(
          j,
          i,
          f"{grid[i, j]:.{digits}f}",
          ha="center",
          va="center",
          fontsize=8,
          color="white" if light else "black",
        )
    ax.set_xticks(range(len(rb)), rb)
    ax.set_yticks(range(len(ra)), ra)
    ax.set_xlabel(b)
    ax.set_ylabel(a)
    ax.set_facecolor("0.92")
  if im is not None:
    fig.colorbar(im, ax=fig.axes, shrink=0.8, label="IQM of score")
  fig.suptitle(title + " (gray: no complete runs)", fontsize=10)
  return _save(fig, path)


def plot_ranking(df: pd.DataFrame, title: str, path: pathlib.Path) -> pathlib.Path:
  fig = Figure(figsize=(6.4, 0.26 * max(len(df), 3) + 1.2))
  ax = fig.add_subplot()
  colors = ["#c44e52" if c == BASELINE else "#4c72b0" for c in df["config"]]
  _errbar_rows(ax, list(df["config"]), df["iqm"], df["lo"], df["hi"], colors)
  ax.set_yticks(
    np.arange(len(df)), [f"{r}. {c}" for r, c in zip(df["rank"], df["config"], strict=True)], fontsize=8
  )
  ax.invert_yaxis()
  ax.set_xlabel("IQM of score (95% CI); red: SAC")
  _score_ticks(ax)
  ax.set_title(title, fontsize=10)
  ax.grid(axis="x", alpha=0.3)
  return _save(fig, path)


def plot_poi(df: pd.DataFrame, title: str, path: pathlib.Path) -> pathlib.Path:
  fig = Figure(figsize=(6.4, 0.26 * max(len(df), 3) + 1.2))
  ax = fig.add_subplot()
  _errbar_rows(ax, list(df["config"]), df["poi"], df["lo"], df["hi"], ["#8172b3"] * len(df))
  ax.axvline(0.5, color="0.3", ls="--", lw=1)
  ax.set_yticks(np.arange(len(df)), list(df["config"]), fontsize=8)
  ax.invert_yaxis()
  ax.set_xlim(-0.02, 1.02)
  ax.set_xlabel("P(config > SAC) (95% CI)")
  ax.set_title(title, fontsize=10)
  ax.grid(axis="x", alpha=0.3)
  return _save(fig, path)


def plot_profiles(taus, prof, cis, title: str, path: pathlib.Path) -> pathlib.Path:
  fig = Figure(figsize=(6.4, 4.2))
  ax = fig.add_subplot()
  for k, (cfg, p) in enumerate(prof.items()):
    color = f"C{k % 10}"
    ax.plot(taus, p, color=color, label=cfg, lw=1.8)
    ax.fill_between(taus, cis[cfg][0], cis[cfg][1], color=color, alpha=0.2)
  ax.set_xlabel(r"score threshold $\tau$")
  ax.set_ylabel(r"fraction of runs with score > $\tau$")
  ax.set_ylim(-0.02, 1.02)
  ax.set_title(title, fontsize=10)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  return _save(fig, path)


def plot_spearman(
  mats: dict[str, tuple[pd.DataFrame, pd.DataFrame]], path: pathlib.Path, alpha: float = 0.05
) -> pathlib.Path:
  fig = Figure(figsize=(5.6 * len(mats), 5.0), layout="constrained")
  im = None
  for k, (title, (rho, p)) in enumerate(mats.items()):
    ax = fig.add_subplot(1, len(mats), k + 1)
    shown = rho.to_numpy(np.float64).copy()
    shown[~(p.to_numpy(np.float64) <= alpha)] = np.nan
    np.fill_diagonal(shown, np.diag(rho.to_numpy(np.float64)))
    im = ax.imshow(np.ma.masked_invalid(shown), cmap="RdBu_r", vmin=-1, vmax=1)
    for i, j in itertools.product(range(shown.shape[0]), range(shown.shape[1])):
      if np.isfinite(shown[i, j]):
        ax.text(
          j,
          i,
          f"{shown[i, j]:.2f}",
          ha="center",
          va="center",
          fontsize=7,
          color="white" if abs(shown[i, j]) > 0.6 else "black",
        )
    labels = [_short(c) for c in rho.columns]
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.set_title(title, fontsize=10)
  if im is not None:
    fig.colorbar(im, ax=fig.axes, shrink=0.7, label="Spearman rho (blank: p > 0.05)")
  return _save(fig, path)


def _short(name: str) -> str:
  return {
    "overestimation": "overest. (symlog)",
    "critic_param_norm": "param norm (log)",
    "critic_grad_norm": "grad norm (log)",
    "dormant_ratio": "dormant",
    "score": "score",
  }.get(name, name)


# ---------------------------------------------------------------------------------------------
# The page
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ReportOptions:
  """What `build_report` computes.

  Attributes:
    reps: bootstrap replications of every CI (500 in the study).
    seed: seed of the bootstrap.
    last: evaluation points averaged into a run's score (10 in the study).
    min_runs: complete rows a takeaway's pool needs at least.
    top_k: configurations shown in the performance profiles (plus SAC).
    baseline: configuration the probability of improvement compares with.
    title: page title.
  """

  reps: int = 500
  seed: int = 0
  last: int = 10
  min_runs: int = 3
  top_k: int = 5
  baseline: str = BASELINE
  title: str = "bitterwarp study report"


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 1.5em auto;
  max-width: 1400px;
  padding: 0 1em; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; } h2 { border-bottom: 2px solid #ddd; padding-bottom: .2em; margin-top: 1.8em; }
h3 { margin-bottom: .3em; }
table { border-collapse: collapse; margin: .6em 0; font-size: .85em; }
th, td { border: 1px solid #ccc; padding: .25em .55em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
.replicates { background: #d9f2d9; } .does-not { background: #f8d7d7; } .not-enough-data { background: #eee; }
figure { display: inline-block; margin: .4em 1em .8em 0; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: .8em; color: #555; }
.note { color: #555; font-size: .9em; }
code { background: #f4f4f4; padding: 0 .2em; }
"""


def _fmt(x, digits: int = 3) -> str:
  if isinstance(x, float | np.floating):
    if not np.isfinite(x):
      return "–"
    if x != 0 and (abs(x) < 10**-digits or abs(x) >= 1e5):
      return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}f}"
  return html.escape(str(x))


def _table(df: pd.DataFrame, cls_col: str | None = None) -> str:
  head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
  body = []
  for _, r in df.iterrows():
    cls = f' class="{str(r[cls_col]).replace(" ", "-")}"' if cls_col else ""
    cells = []
    for c in df.columns:
      v = r[c]
      num = isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)
      cells.append(f'<td class="num">{_fmt(v)}</td>' if num else f"<td>{_fmt(v)}</td>")
    body.append(f"<tr{cls}>{''.join(cells)}</tr>")
  return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _figure(rel: str, caption: str) -> str:
  return (
    f'<figure><img src="{html.escape(rel)}" alt="{html.escape(caption)}">'
    f"<figcaption>{html.escape(caption)}</figcaption></figure>"
  )


@dataclasses.dataclass
class _Page:
  out: pathlib.Path
  parts: list[str] = dataclasses.field(default_factory=list)
  figures: list[pathlib.Path] = dataclasses.field(default_factory=list)

  def add(self, s: str) -> None:
    self.parts.append(s)

  def fig(self, path: pathlib.Path, caption: str) -> None:
    self.figures.append(path)
    self.add(_figure(path.relative_to(self.out).as_posix(), caption))

  def csv(self, df: pd.DataFrame, name: str) -> str:
    path = self.out / "tables" / f"{name}.csv"
    df.to_csv(path, index=False)
    return f'<a href="tables/{html.escape(name)}.csv">{html.escape(name)}.csv</a>'


def build_report(
  rows: pd.DataFrame, out: str | pathlib.Path, opts: ReportOptions = ReportOptions(), source: str = ""
) -> pathlib.Path:
  """Writes the report folder (`index.html`, `fig/`, `tables/`) and returns index.html's path.

  The page's sections, in order: the data, the learning curves, the takeaways, the third-, first-
  and second-order comparisons per group and replay ratio, and the metrics against the score.
  """
  out = pathlib.Path(out)
  (out / "fig").mkdir(parents=True, exist_ok=True)
  (out / "tables").mkdir(parents=True, exist_ok=True)
  runs = run_table(rows, opts.last)
  page = _Page(out)
  _data_section(page, rows, runs, opts, source)
  _curves_section(page, rows, opts)
  _takeaways_section(page, runs, opts)
  _order_sections(page, runs, opts)
  _metrics_section(page, runs)
  return _write_page(page, opts.title)


def _data_section(
  page: _Page, rows: pd.DataFrame, runs: pd.DataFrame, opts: ReportOptions, source: str
) -> None:
  """The title, the source and what the rows hold; runs without a score; configs missing a task."""
  rrs = replay_ratios(runs)
  r = opts.reps
  page.add(f"<h1>{html.escape(opts.title)}</h1>")
  when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
  page.add(
    f'<p class="note">Source: <code>{html.escape(source or "in-memory rows")}</code>; built {when}.</p>'
  )
  scored = runs[runs["scored"]]
  summary = pd.DataFrame(
    [
      {"item": "evaluation rows", "value": str(len(rows))},
      {"item": "runs (scored / all)", "value": f"{len(scored)} / {len(runs)}"},
      {"item": "configurations", "value": str(runs["config"].nunique())},
      {"item": "tasks", "value": ", ".join(sorted(runs["task"].unique()))},
      {"item": "replay ratios", "value": ", ".join(map(str, rrs))},
      {"item": "seeds", "value": ", ".join(map(str, sorted(runs["seed"].unique())))},
      {
        "item": "env steps at the last point (min / max)",
        "value": f"{int(runs['last_env_steps'].min())} / {int(runs['last_env_steps'].max())}"
        if len(runs)
        else "–",
      },
    ]
  )
  page.add("<h2>Data</h2>" + _table(summary))
  page.add(
    f"<p>The score of a run is the mean of its last {opts.last} evaluation points. DMC is scored by return / "
    "1000; MetaWorld by success rate, which the study's comparisons use (Spearman, OLS and the takeaways "
    "here "
    "too), and, in figures of their own, by return. Groups as in the study: MetaWorld, DMC without dog, dog. "
    f"Aggregates are the IQM with 95% stratified-bootstrap percentile CIs from rliable ({r} replications). "
    "A configuration enters a group at a replay ratio only with seeds that have a score on every task of "
    "that group.</p>"
  )
  excluded = runs[~runs["scored"]]
  if len(excluded):
    page.add(
      f"<p>Runs without a score (fewer than {opts.last} evaluation points): {len(excluded)} — "
      + page.csv(
        excluded.reset_index()[["run_id", "task", "config", "seed", "replay_ratio", "n_points"]],
        "excluded_runs",
      )
      + ".</p>"
    )
  incomplete = []
  for sc in SCORINGS:
    for rr in rrs:
      g = group_runs(runs, sc, rr)
      ntask = g["task"].nunique()
      for cfg, sub in g.groupby("config"):
        if sub["task"].nunique() < ntask:
          incomplete.append(
            {"group": sc.name, "rr": rr, "config": cfg, "tasks": sub["task"].nunique(), "of": ntask}
          )
  if incomplete:
    page.add(
      "<p>Configurations missing a task of a group (left out of it): "
      + page.csv(pd.DataFrame(incomplete), "incomplete_configs")
      + ".</p>"
    )


def _curves_section(page: _Page, rows: pd.DataFrame, opts: ReportOptions) -> None:
  """Learning curves per task and replay ratio, with their summary table."""
  out = page.out
  figs, curve_table = curves.write(rows, out / "fig", opts.last, opts.baseline)
  page.add("<h2>Learning curves</h2>")
  page.add(
    "<p>Per task and replay ratio, each configuration's evaluation return (and success rate on MetaWorld) "
    "at each evaluation point: the mean over its seeds, with a band of 95% CI of that mean (1.96 standard "
    f"errors over the seeds). Figures with more than {curves.MAX_CONFIGS} configurations show the best "
    f"{curves.MAX_CONFIGS} by score and SAC. The table: per configuration, the seeds, the last step every "
    f"seed reached, the final return and the score (last {opts.last} points), mean ± std over seeds.</p>"
  )
  for path, caption in figs:
    page.fig(path, caption)
  page.add(_table(curve_table) + "<p>" + page.csv(curve_table, "curves") + "</p>")


def _takeaways_section(page: _Page, runs: pd.DataFrame, opts: ReportOptions) -> None:
  """The study's headline claims, each with its estimate, interval and verdict."""
  r, s = opts.reps, opts.seed
  tk = takeaways(runs, r, s, opts.min_runs)
  page.add("<h2>Takeaways: the study's headline claims</h2>")
  page.add(
    "<p>Each claim is an estimate with a 95% stratified-bootstrap CI (each pool's runs resampled within "
    "tasks, pools independently). Rule: <b>not enough data</b> when a pool the claim needs is missing or has "
    "fewer than "
    f"{opts.min_runs} complete (config, seed) rows, or a claim across groups has fewer than two groups; "
    "<b>replicates</b> when the CI lies strictly on the claimed side of 0; <b>does not</b> otherwise (the CI "
    "contains 0 or lies on the other side). Claims without a replay ratio are checked at each one.</p>"
  )
  shown = tk[["text", "rr", "direction", "estimate_of", "estimate", "lo", "hi", "verdict", "note"]].copy()
  shown["rr"] = shown["rr"].map(lambda v: "–" if pd.isna(v) else str(int(v)))
  shown["direction"] = shown["direction"].map({"greater": "> 0", "less": "< 0"})
  page.add(
    _table(
      shown.rename(columns={"text": "claim", "direction": "claimed", "lo": "CI lo", "hi": "CI hi"}), "verdict"
    )
  )
  page.add("<p>" + page.csv(tk, "takeaways") + "</p>")


def _order_sections(page: _Page, runs: pd.DataFrame, opts: ReportOptions) -> None:
  """Third, first and second order, per scoring group and replay ratio."""
  rrs = replay_ratios(runs)
  sections = {"third": [], "first": [], "second": []}
  for sc in SCORINGS:
    for rr in rrs:
      tag = f"{sc.name}_rr{rr}"
      head = f"{sc.title}, RR {rr}"
      if not len(group_runs(runs, sc, rr)):
        for k in sections:
          sections[k].append(f"<h3>{html.escape(head)}</h3><p class='note'>No scored runs.</p>")
        continue
      for k, part in zip(sections, _group_sections(page, runs, sc, rr, tag, head, opts), strict=True):
        sections[k].append(part)
  page.add(
    "<h2>Third order: every configuration ranked</h2>"
    "<p>Per group and replay ratio: IQM with CI, probability of improvement over SAC "
    f"(<code>{html.escape(opts.baseline)}</code>), and rliable's performance profiles of the best "
    f"{opts.top_k} configurations and SAC.</p>" + "".join(sections["third"])
  )
  page.add(
    "<h2>First order: each regularizer alone and marginalized</h2>"
    "<p>Squares: the regularizer alone on SAC (<code>none</code> in the other slots). Circles: every "
    "configuration that has it, pooled over partners. Dashed line and gray band: SAC.</p>"
    + "".join(sections["first"])
  )
  page.add("<h2>Second order: pairs, marginalized over the third slot</h2>" + "".join(sections["second"]))


def _group_sections(
  page: _Page, runs: pd.DataFrame, sc: Scoring, rr: int, tag: str, head: str, opts: ReportOptions
) -> tuple[str, str, str]:
  """One group and replay ratio's third-, first- and second-order HTML (figures written)."""
  out, r, s = page.out, opts.reps, opts.seed
  rank = ranking(runs, sc, rr, r, s)
  improve = probability_of_improvement(runs, sc, rr, opts.baseline, r, s)
  cfgs = list(rank["config"][: opts.top_k])
  if opts.baseline in set(rank["config"]) and opts.baseline not in cfgs:
    cfgs.append(opts.baseline)
  taus, prof, cis = performance_profiles(runs, sc, rr, cfgs, r, s)
  sub = _Page(out, figures=page.figures)
  sub.add(f"<h3>{html.escape(head)}</h3>")
  sub.fig(
    plot_ranking(rank, f"Every configuration ranked: {head}", out / "fig" / f"ranking_{tag}.png"),
    f"Third order: IQM of every configuration, {head}",
  )
  if len(improve):
    sub.fig(
      plot_poi(improve, f"Probability of improvement over SAC: {head}", out / "fig" / f"poi_{tag}.png"),
      f"P(config > {opts.baseline}), {head}",
    )
  if prof:
    sub.fig(
      plot_profiles(
        taus,
        prof,
        cis,
        f"Performance profiles (top {opts.top_k} + SAC): {head}",
        out / "fig" / f"profiles_{tag}.png",
      ),
      f"Score distributions, {head}",
    )
  sub.add(
    "<p>"
    + page.csv(rank, f"ranking_{tag}")
    + (" · " + page.csv(improve, f"poi_{tag}") if len(improve) else "")
    + "</p>"
  )
  third = "".join(sub.parts)
  fo = first_order(runs, sc, rr, r, s)
  first = (
    f"<h3>{html.escape(head)}</h3>"
    + _figure(f"fig/first_order_{tag}.png", f"First order, {head}")
    + "<p>"
    + page.csv(fo, f"first_order_{tag}")
    + "</p>"
  )
  page.figures.append(
    plot_first_order(fo, f"First-order marginals: {head}", out / "fig" / f"first_order_{tag}.png")
  )
  so = second_order(runs, sc, rr, r, s)
  second = (
    f"<h3>{html.escape(head)}</h3>"
    + _figure(f"fig/second_order_{tag}.png", f"Second order, {head}")
    + "<p>"
    + page.csv(so, f"second_order_{tag}")
    + "</p>"
  )
  page.figures.append(
    plot_second_order(so, f"Second-order marginals (IQM): {head}", out / "fig" / f"second_order_{tag}.png")
  )
  return third, first, second


def _metrics_section(page: _Page, runs: pd.DataFrame) -> None:
  """Spearman correlations and OLS of the score against each metric."""
  out = page.out
  page.add("<h2>Metrics vs score</h2>")
  page.add(
    "<p>Run-level values (last-ten means), all replay ratios pooled, per group; MetaWorld scored by "
    "success rate. Spearman matrices show overestimation on a symmetric log scale and the norms on a log "
    "scale (rho is rank-based, so these monotone maps do not change it); tiles with p &gt; 0.05 are blank. "
    "OLS regresses the score on one metric at a time with an intercept, using symlog(x) = sign(x) "
    "log(1 + |x|) of every metric but the dormant ratio.</p>"
  )
  mats, ols_parts = {}, []
  for sc in STUDY_SCORINGS:
    if len(metric_runs(runs, sc)) < 3:
      ols_parts.append(f"<h3>{html.escape(sc.title)}</h3><p class='note'>Fewer than 3 scored runs.</p>")
      continue
    rho, p, n = spearman(runs, sc)
    mats[f"{sc.title} (n={int(n.loc['score', 'score'])})"] = (rho, p)
    page.csv(rho.reset_index(names="variable"), f"spearman_rho_{sc.name}")
    page.csv(p.reset_index(names="variable"), f"spearman_p_{sc.name}")
    table = ols(runs, sc)
    ols_parts.append(
      f"<h3>OLS: {html.escape(sc.title)}</h3>"
      + _table(table)
      + "<p>"
      + page.csv(table, f"ols_{sc.name}")
      + "</p>"
    )
  if mats:
    page.fig(plot_spearman(mats, out / "fig" / "spearman.png"), "Spearman correlations of score and metrics")
  page.add("".join(ols_parts))


def _write_page(page: _Page, title: str) -> pathlib.Path:
  """Writes index.html from the page's parts; returns its path."""
  out = page.out
  doc = (
    "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
    "<meta name='viewport' content='width=device-width, initial-scale=1'>"
    f"<link rel='icon' href='data:,'><title>{html.escape(title)}</title><style>{_CSS}</style></head>"
    f"<body>{''.join(page.parts)}</body></html>\n"
  )
  index = out / "index.html"
  index.write_text(doc, encoding="utf-8")
  return index
