"""The study report: aggregation against hand-computed cases and references, and the page in Chromium."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import os
import pathlib
import re
import shutil
import subprocess
import time
import urllib.request

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import scipy.stats
import statsmodels.api as sm
from rliable import library as rly
from rliable import metrics as rly_metrics

from bitterwarp.tools import report as report_cli
from bitterwarp.trainer import results_schema
from bitterwarp.trainer.study import report

METRICS = results_schema.METRIC_COLUMNS


def _row(task, config, seed, rr, step, ret, success=math.nan, suite=None, **metrics):
  critic, network, plasticity = config.split("+")
  m = {k: float(metrics.get(k, 1.0)) for k in METRICS}
  return {
    "task": task,
    "suite": suite or ("metaworld" if task in ("hammer", "push", "reach") else "dmc"),
    "config": config,
    "critic": critic,
    "network": network,
    "plasticity": plasticity,
    "seed": seed,
    "replay_ratio": rr,
    "env_steps": step,
    "return": float(ret),
    "success": float(success),
    **m,
    "run_id": f"{task}/{config}/rr{rr}/s{seed}",
  }


def _flat_rows(scores: dict, rr: int = 2, points: int = 10, **metric_of):
  """Rows of runs whose every evaluation point has the given return: {(task, config, seed): return}."""
  rows = []
  for (task, config, seed), ret in scores.items():
    for k in range(points):
      extra = {m: f(task, config, seed) for m, f in metric_of.items()}
      rows.append(_row(task, config, seed, rr, (k + 1) * 100, ret, **extra))
  return pd.DataFrame(rows)


# ---------------------------------------------------------------------------------------------
# Schema and run scores
# ---------------------------------------------------------------------------------------------


def test_schema_columns_and_docs():
  names = [
    "task",
    "suite",
    "config",
    "critic",
    "network",
    "plasticity",
    "seed",
    "replay_ratio",
    "env_steps",
    "return",
    "success",
    "overestimation",
    "overestimation_plain",
    "overfitting",
    "dormant_ratio",
    "srank",
    "critic_param_norm",
    "critic_grad_norm",
    "actor_param_norm",
    "actor_grad_norm",
    "run_id",
  ]
  assert results_schema.SCHEMA.names == names
  for f in results_schema.SCHEMA:
    assert f.metadata[b"doc"].decode() == results_schema.doc(f.name) and len(results_schema.doc(f.name)) > 10
  table = pa.Table.from_pylist(
    [_row("hopper-hop", "cdq+ln+res", 0, 2, 100, 5.0)], schema=results_schema.SCHEMA
  )
  results_schema.check(table.schema)
  with pytest.raises(ValueError, match="srank"):
    results_schema.check(table.drop_columns(["srank"]).schema)
  with pytest.raises(ValueError, match="'task' has type"):
    results_schema.check(table.set_column(0, "task", pa.array([1])).schema)


def test_run_score_is_mean_of_last_ten_points():
  rng = np.random.default_rng(3)
  rets = rng.normal(size=13)
  rows = [
    _row("hopper-hop", "none+none+none", 0, 2, (k + 1) * 50, rets[k], srank=(np.nan if k == 12 else k))
    for k in range(13)
  ]
  rows += [_row("hopper-hop", "none+none+none", 1, 2, (k + 1) * 50, 1.0) for k in range(9)]
  df = pd.DataFrame(rows).sample(frac=1.0, random_state=0)  # order must come from env_steps
  runs = report.run_table(df, last=10)
  full = runs.loc["hopper-hop/none+none+none/rr2/s0"]
  np.testing.assert_allclose(full["return"], rets[3:13].mean(), rtol=1e-12)
  np.testing.assert_allclose(full["srank"], np.mean(np.arange(3, 12)), rtol=1e-12)  # the NaN point is skipped
  assert full["n_points"] == 13 and full["scored"] and full["last_env_steps"] == 650
  short = runs.loc["hopper-hop/none+none+none/rr2/s1"]
  assert short["n_points"] == 9 and not short["scored"]
  assert len(report.group_runs(runs, report.SCORING["dmc"], 2)) == 1


def test_run_table_rejects_a_run_id_for_two_runs():
  rows = [_row("hopper-hop", "none+none+none", s, 2, 100, 1.0) for s in (0, 1)]
  rows[1]["run_id"] = rows[0]["run_id"]
  with pytest.raises(ValueError, match="more than one"):
    report.run_table(pd.DataFrame(rows))


# ---------------------------------------------------------------------------------------------
# IQM, probability of improvement, intervals
# ---------------------------------------------------------------------------------------------


def test_iqm_on_known_arrays():
  assert report.iqm(np.arange(1.0, 9.0)) == 4.5  # cut 2 from each end: mean(3, 4, 5, 6)
  assert report.iqm(np.array([[10.0, 0.0], [1.0, 2.0]])) == 1.5  # 4 values, cut 1 each: mean(1, 2)
  rng = np.random.default_rng(0)
  for shape in [(3, 1), (5, 3), (7, 4), (10, 5)]:
    x = rng.normal(size=shape)
    np.testing.assert_allclose(report.iqm(x), rly_metrics.aggregate_iqm(x), rtol=1e-13)


def test_poi_matches_rliable():
  rng = np.random.default_rng(1)
  for nx, ny in [(3, 3), (5, 4)]:
    x, y = (
      rng.integers(0, 4, size=(nx, 3)).astype(float),
      rng.integers(0, 4, size=(ny, 3)).astype(float),
    )  # ties
    np.testing.assert_allclose(report.poi(x, y), rly_metrics.probability_of_improvement(x, y), rtol=1e-12)
  x = rng.normal(size=(4, 2))
  assert report.poi(x, x) == 0.5
  assert report.poi(x + 100, x) == 1.0


def test_interval_is_rliables_stratified_bootstrap_and_reproducible():
  x = np.random.default_rng(2).normal(size=(6, 3))
  got = report.interval(x, report.iqm, reps=200, seed=7)
  np.random.seed(7)
  point, ci = rly.get_interval_estimates(
    {"a": x}, lambda s: np.array([rly_metrics.aggregate_iqm(s)]), reps=200
  )
  np.testing.assert_allclose(got, [point["a"][0], ci["a"][0, 0], ci["a"][1, 0]], rtol=1e-12)
  assert report.interval(x, report.iqm, reps=200, seed=7) == got
  assert got[1] < got[0] < got[2]


# ---------------------------------------------------------------------------------------------
# Marginals on a tiny grid
# ---------------------------------------------------------------------------------------------


def _tiny_grid():
  # Two DMC tasks, two seeds; scores chosen so the pools can be worked out by hand (return / 1000).
  s = {}
  table = {
    "none+none+none": ((100, 200), (300, 400)),  # (task a: seed 0, 1), (task b: seed 0, 1)
    "cdq+none+none": ((150, 250), (350, 450)),
    "none+ln+none": ((500, 600), (700, 800)),
    "cdq+ln+none": ((900, 100), (50, 20)),
  }
  for cfg, (ta, tb) in table.items():
    for seed in (0, 1):
      s[("hopper-hop", cfg, seed)] = ta[seed]
      s[("acrobot-swingup", cfg, seed)] = tb[seed]
  s[("hopper-hop", "none+sn+none", 0)] = 999  # a configuration missing a task: never pooled
  return report.run_table(_flat_rows(s))


def test_first_order_marginal_on_tiny_grid():
  runs = _tiny_grid()
  fo = report.first_order(runs, report.SCORING["dmc"], 2, reps=50, seed=0).set_index(
    ["slot", "value", "kind"]
  )
  # ln marginal: rows (cdq+ln+none, s0) (cdq+ln+none, s1) (none+ln+none, s0) (none+ln+none, s1) x two tasks:
  # 900 50 100 20 500 700 600 800 -> sorted 20 50 100 500 | 600 700 800 900; IQM = mean(100, 500, 600, 700).
  ln = fo.loc[("network", "ln", "marginal")]
  np.testing.assert_allclose(ln["iqm"], np.mean([100, 500, 600, 700]) / 1000, rtol=1e-12)
  assert (ln["n_rows"], ln["n_tasks"], ln["n_configs"]) == (4, 2, 2)
  np.testing.assert_allclose(
    fo.loc[("network", "ln", "alone"), "iqm"], np.mean([600, 700]) / 1000, rtol=1e-12
  )
  # cdq marginal: cdq+none+none and cdq+ln+none: 150 250 350 450 900 100 50 20
  # -> IQM = mean(100, 150, 250, 350).
  np.testing.assert_allclose(fo.loc[("critic", "cdq", "marginal"), "iqm"], 0.2125, rtol=1e-12)
  np.testing.assert_allclose(fo.loc[("", "SAC", "baseline"), "iqm"], 0.25, rtol=1e-12)
  sn = fo.loc[("network", "sn", "marginal")]
  assert sn["n_rows"] == 0 and math.isnan(sn["iqm"])
  so = report.second_order(runs, report.SCORING["dmc"], 2, reps=50, seed=0)
  pair = so[
    (so["slot_a"] == "critic")
    & (so["value_a"] == "cdq")
    & (so["slot_b"] == "network")
    & (so["value_b"] == "ln")
  ]
  np.testing.assert_allclose(pair["iqm"].item(), np.mean([50, 100]) / 1000, rtol=1e-12)  # 20 50 100 900
  rank = report.ranking(runs, report.SCORING["dmc"], 2, reps=50, seed=0)
  assert list(rank["config"]) == ["none+ln+none", "cdq+none+none", "none+none+none", "cdq+ln+none"]


# ---------------------------------------------------------------------------------------------
# Metrics vs score
# ---------------------------------------------------------------------------------------------


def _metric_runs(n=24):
  rng = np.random.default_rng(5)
  vals = {m: rng.lognormal(size=n) for m in METRICS}
  vals["overestimation"] = rng.normal(0, 5, size=n)  # negative values too
  vals["dormant_ratio"] = rng.uniform(size=n)
  ret = 400 + 100 * vals["dormant_ratio"] - 20 * np.sign(vals["overestimation"]) + rng.normal(0, 30, size=n)
  rows = []
  for i in range(n):
    cfg = ["none+none+none", "cdq+ln+res", "none+sn+none"][i % 3]
    rows += [
      _row(
        ["hopper-hop", "acrobot-swingup"][i % 2],
        cfg,
        i,
        [2, 16][i % 2],
        (k + 1) * 10,
        ret[i],
        **{m: vals[m][i] for m in METRICS},
      )
      for k in range(10)
    ]
  return report.run_table(pd.DataFrame(rows)), vals, ret / 1000


def test_spearman_matches_scipy_on_raw_values():
  runs, vals, score = _metric_runs()
  rho, p, n = report.spearman(runs, report.SCORING["dmc"])
  for m in report.STUDY_METRICS:
    ref = scipy.stats.spearmanr(score, vals[m])  # the log / symlog maps are monotone: rho unchanged
    got_r = rho.loc["score", m]
    np.testing.assert_allclose(got_r, ref.statistic, rtol=1e-10)
    np.testing.assert_allclose(p.loc["score", m], ref.pvalue, rtol=1e-8)
  assert int(n.loc["score", "score"]) == 24
  ref = scipy.stats.spearmanr(vals["srank"], vals["critic_grad_norm"])
  np.testing.assert_allclose(rho.loc["srank", "critic_grad_norm"], ref.statistic, rtol=1e-10)


def test_ols_matches_statsmodels():
  runs, vals, score = _metric_runs()
  got = report.ols(runs, report.SCORING["dmc"]).set_index("metric")
  for m in METRICS:
    x = vals[m] if m == "dormant_ratio" else np.sign(vals[m]) * np.log1p(np.abs(vals[m]))
    fit = sm.OLS(score, sm.add_constant(x)).fit()
    np.testing.assert_allclose(
      got.loc[m, ["beta", "se", "r2", "p"]].to_numpy(float),
      [fit.params[1], fit.bse[1], fit.rsquared, fit.pvalues[1]],
      rtol=1e-8,
    )
    assert got.loc[m, "n"] == 24
    assert got.loc[m, "transform"] == ("none" if m == "dormant_ratio" else "symlog")


# ---------------------------------------------------------------------------------------------
# Takeaways
# ---------------------------------------------------------------------------------------------


def test_decide_rule():
  assert report.decide(0.1, 0.3, "greater") == "replicates"
  assert report.decide(-0.1, 0.3, "greater") == "does not"
  assert report.decide(-0.3, -0.1, "greater") == "does not"
  assert report.decide(-0.3, -0.1, "less") == "replicates"
  assert report.decide(-0.3, 0.0, "less") == "does not"  # strictly on the claimed side
  assert report.decide(0.1, 0.3, "greater", enough=False) == "not enough data"
  assert report.decide(math.nan, math.nan, "less") == "not enough data"
  with pytest.raises(ValueError):
    report.decide(0.0, 1.0, "bigger")


def _study_rows(points=12, seeds=3, rrs=(2, 16), metaworld=True, cdq_effect=0.0, seed=0):
  """A synthetic grid with known effects: LN strong on dog, resets help, CDQ effect on MetaWorld given."""
  rng = np.random.default_rng(seed)
  tasks = [("hopper-hop", "dmc"), ("acrobot-swingup", "dmc"), ("dog-run", "dmc")]
  if metaworld:
    tasks += [("hammer", "metaworld"), ("push", "metaworld")]
  configs = [
    "none+none+none",
    "cdq+none+none",
    "none+ln+none",
    "none+ln+res",
    "cdq+ln+res",
    "none+sn+none",
    "none+wd+none",
    "none+none+res",
    "none+wd+res",
  ]
  rows = []
  for (task, suite), cfg, rr, s in (
    (t, c, r, s) for t in tasks for c in configs for r in rrs for s in range(seeds)
  ):
    c, n, p = cfg.split("+")
    q = (
      0.3
      + 0.2 * (n == "ln")
      + 0.1 * (p == "res")
      + (cdq_effect if c == "cdq" and suite == "metaworld" else 0)
    )
    q += 0.02 * rng.standard_normal()
    if task.startswith("dog") and n != "ln":
      q = 0.05 + 0.02 * rng.random()
    for k in range(points):
      frac = (k + 1) / points
      rows.append(
        _row(
          task,
          cfg,
          s,
          rr,
          (k + 1) * 1000,
          1000 * q * frac + rng.normal(0, 5),
          suite=suite,
          success=np.clip(q * frac + 0.02 * rng.standard_normal(), 0, 1) if suite == "metaworld" else np.nan,
          overestimation=rng.normal(10 * (1 - q), 3),
          overfitting=1 + rng.random(),
          dormant_ratio=np.clip(0.5 - q + 0.1 * rng.random(), 0, 1),
          srank=100 * q + rng.normal(0, 5),
          critic_param_norm=50 * np.exp(rng.normal()),
          critic_grad_norm=np.exp(rng.normal()),
          actor_param_norm=30 + rng.random(),
          actor_grad_norm=0.1 + rng.random(),
          overestimation_plain=rng.normal(12, 3),
        )
      )
  return pd.DataFrame(rows)


def test_takeaway_outcomes():
  runs = report.run_table(_study_rows(cdq_effect=-0.3))
  tk = report.takeaways(runs, reps=100, seed=0).set_index(["claim", "rr"])
  assert tk.loc[("ln_dog", 2), "verdict"] == "replicates"  # LN: about +0.3 on dog
  assert tk.loc[("ln_dog", 2), "estimate"] > 0.2
  assert tk.loc[("cdq_metaworld", 16), "verdict"] == "replicates"  # -0.3 built in
  assert tk.loc[("sn_robust", 2), "verdict"] == "does not"  # SN has no effect here; LN is far more robust
  assert tk.loc[("sn_robust", 2), "hi"] < 0
  # No effect of CDQ: the CI straddles 0, so "does not".
  flat = report.takeaways(
    report.run_table(_study_rows(cdq_effect=0.0, seed=1)),
    reps=100,
    seed=0,
    claims=[c for c in report.CLAIMS if c.id == "cdq_metaworld"],
  )
  assert set(flat["verdict"]) == {"does not"}
  assert (flat["lo"] < 0).all() and (flat["hi"] > 0).all()
  # No MetaWorld tasks and a single replay ratio: not enough data.
  dmc = report.takeaways(report.run_table(_study_rows(metaworld=False, rrs=(2,))), reps=50, seed=0)
  by = dmc.set_index("claim")["verdict"]
  assert by["cdq_metaworld"] == by["sn_robust"] == by["res_robust"] == by["ln_res_dmc"] == "not enough data"
  assert by["ln_dog"] == "replicates"
  # Fewer complete rows than min_runs: the LN pool has 3 configurations x 2 seeds = 6 rows.
  few = report.takeaways(
    report.run_table(_study_rows(seeds=2, rrs=(2,))),
    reps=50,
    seed=0,
    min_runs=7,
    claims=[c for c in report.CLAIMS if c.id == "ln_dog"],
  )
  assert list(few["verdict"]) == ["not enough data"]


# ---------------------------------------------------------------------------------------------
# End to end: Parquet -> bitterwarp-report -> the page in headless Chromium
# ---------------------------------------------------------------------------------------------


async def _cdp_session(ws_url: str, page_url: str, shot: pathlib.Path, timeout: float = 60.0) -> dict:
  import websockets

  async with websockets.connect(ws_url, max_size=None) as ws:
    ids, events = iter(range(1, 1_000_000)), []

    async def call(method, **params):
      mid = next(ids)
      await ws.send(json.dumps({"id": mid, "method": method, "params": params}))
      while True:
        msg = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        if msg.get("id") == mid:
          if "error" in msg:
            raise RuntimeError(f"{method}: {msg['error']}")
          return msg.get("result", {})
        events.append(msg)

    for domain in ("Page", "Runtime", "Log"):
      await call(f"{domain}.enable")
    await call("Page.navigate", url=page_url)
    deadline = time.monotonic() + timeout
    while not any(e.get("method") == "Page.loadEventFired" for e in events):
      if time.monotonic() > deadline:
        raise TimeoutError("the page did not finish loading")
      events.append(json.loads(await asyncio.wait_for(ws.recv(), timeout)))
    js = (
      "JSON.stringify(Array.from(document.images).map(i => ({src: i.getAttribute('src'), "
      "complete: i.complete, "
      "w: i.naturalWidth, h: i.naturalHeight})))"
    )
    images = json.loads(
      (await call("Runtime.evaluate", expression=js, returnByValue=True))["result"]["value"]
    )
    size = (await call("Page.getLayoutMetrics"))["cssContentSize"]
    clip = {
      "x": 0,
      "y": 0,
      "width": min(size["width"], 1400),
      "height": min(size["height"], 12000),
      "scale": 1,
    }
    png = await call("Page.captureScreenshot", format="png", captureBeyondViewport=True, clip=clip)
    shot.write_bytes(base64.b64decode(png["data"]))
    await asyncio.sleep(0.2)  # let late console messages arrive
    while True:
      try:
        events.append(json.loads(await asyncio.wait_for(ws.recv(), 0.2)))
      except TimeoutError:
        break
  errors = []
  for e in events:
    m, p = e.get("method"), e.get("params", {})
    if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
      errors.append(p)
    elif m == "Runtime.exceptionThrown" or (m == "Log.entryAdded" and p["entry"]["level"] == "error"):
      errors.append(p)
  return {"images": images, "errors": errors, "height": size["height"]}


def _render(index: pathlib.Path, shot: pathlib.Path, tmp: pathlib.Path) -> dict:
  exe = shutil.which("chromium")
  if exe is None:
    if os.environ.get("CI"):
      pytest.fail("Debian's chromium is missing: .ci/run installs it (apt-get install -y chromium)")
    pytest.skip("needs Debian's chromium (apt-get install -y chromium), as .ci/run installs it")
  profile = tmp / "chromium-profile"
  proc = subprocess.Popen(
    [
      exe,
      "--headless",
      "--no-sandbox",
      "--disable-gpu",
      "--disable-dev-shm-usage",
      "--no-first-run",
      "--no-default-browser-check",
      "--hide-scrollbars",
      "--remote-debugging-address=127.0.0.1",
      "--remote-debugging-port=0",
      f"--user-data-dir={profile}",
      "--window-size=1400,1000",
      "about:blank",
    ],
    stdout=subprocess.DEVNULL,
    stderr=subprocess.DEVNULL,
  )
  try:
    port_file, deadline = profile / "DevToolsActivePort", time.monotonic() + 60
    while not (port_file.exists() and port_file.read_text().count("\n") >= 1):
      if proc.poll() is not None or time.monotonic() > deadline:
        raise RuntimeError(f"chromium did not start (exit code {proc.poll()})")
      time.sleep(0.1)
    port = int(port_file.read_text().split("\n")[0])
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
      target = next(t for t in json.load(r) if t["type"] == "page")
    return asyncio.run(_cdp_session(target["webSocketDebuggerUrl"], index.resolve().as_uri(), shot))
  finally:
    proc.terminate()
    try:
      proc.wait(10)
    except subprocess.TimeoutExpired:
      proc.kill()
      proc.wait()


def test_report_end_to_end_in_chromium(tmp_path):
  rows = _study_rows(points=11, seeds=3, cdq_effect=-0.1)
  parquet = tmp_path / "results.parquet"
  pq.write_table(pa.Table.from_pandas(rows, schema=results_schema.SCHEMA, preserve_index=False), parquet)
  out = tmp_path / "report"
  assert (
    report_cli.main([str(parquet), "--out", str(out), "--reps", "100", "--title", "synthetic study"]) == 0
  )
  index = out / "index.html"
  text = index.read_text()
  # Offline: no resource from outside the folder; every image a PNG of the folder.
  assert not re.search(r"""(src|href)=["']?(https?:)?//""", text)
  srcs = re.findall(r'<img src="([^"]+)"', text)
  pngs = sorted(p.relative_to(out).as_posix() for p in (out / "fig").glob("*.png"))
  # 4 scorings x 2 RRs x 5 kinds + Spearman, and the learning curves: 5 tasks x 2 RRs, + success on 2.
  assert sorted(srcs) == pngs and len(pngs) == 4 * 2 * 5 + 1 + 5 * 2 + 2 * 2
  for needle in (
    "Learning curves",
    "Takeaways",
    "replicates",
    "First order",
    "Second order",
    "Third order",
    "Spearman",
    "OLS",
    "MetaWorld (success rate)",
    "MetaWorld (return)",
    "DMC without dog",
    "DMC dog",
  ):
    assert needle in text
  tk = pd.read_csv(out / "tables" / "takeaways.csv")
  assert set(tk["claim"]) == {c.id for c in report.CLAIMS}
  assert set(tk["verdict"]) <= {"replicates", "does not", "not enough data"}

  shot = tmp_path / "report.png"
  seen = _render(index, shot, tmp_path)
  assert len(seen["images"]) == len(pngs)
  broken = [i for i in seen["images"] if not (i["complete"] and i["w"] > 0 and i["h"] > 0)]
  assert not broken, broken
  assert not seen["errors"], seen["errors"]
  assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 50_000
  assert seen["height"] > 3000  # the whole page laid out, figures included


def _curve_rows():
  """3 seeds x 12 points on hopper-hop and mw-reach: return = seed + k, success = k / 11 on MetaWorld."""
  rows = []
  for seed in (0, 1, 2):
    for k in range(12):
      for task, succ in (("hopper-hop", math.nan), ("mw-reach", k / 11)):
        suite = "metaworld" if task.startswith("mw-") else "dmc"
        run_id = results_schema.run_id(task, 2, "none+none+none", seed)
        row = _row(task, "none+none+none", seed, 2, 1000 * (k + 1), seed + k, succ, suite)
        rows.append({**row, "run_id": run_id})
  return pd.DataFrame(rows)


def test_learning_curves_summary_by_hand():
  """Per-seed last-10 scores and final returns, averaged over seeds; the band is 1.96 SE over seeds."""
  from bitterwarp.trainer.study import curves

  rows = _curve_rows()
  s = curves.summary(rows, last=10)
  hop = s[s["task"] == "hopper-hop"].iloc[0]
  assert hop["seeds"] == 3 and hop["last_step"] == 12_000
  assert hop["final_return"] == pytest.approx(np.mean([11, 12, 13]))
  assert hop["score"] == pytest.approx(np.mean([np.mean(np.arange(2, 12) + s_) for s_ in range(3)]))
  assert hop["score_std"] == pytest.approx(np.std([0, 1, 2]))
  mw = s[s["task"] == "mw-reach"].iloc[0]
  assert mw["success_score"] == pytest.approx(np.mean(np.arange(2, 12) / 11))
  assert np.isnan(hop["success_score"])
  c = curves.curve(rows, "return")
  first = c[(c["task"] == "hopper-hop") & (c["env_steps"] == 1000)].iloc[0]
  assert first["mean"] == pytest.approx(1.0) and first["count"] == 3
  assert first["sem"] == pytest.approx(np.std([0, 1, 2], ddof=1) / np.sqrt(3))
  # More configurations than a figure shows: the best by score, and SAC.
  table = pd.DataFrame(
    {"config": [f"c{i}" for i in range(10)] + ["none+none+none"], "score": [*range(10), -1]}
  )
  assert curves.shown_configs(table, "none+none+none", k=3) == ["c9", "c8", "c7", "none+none+none"]


def test_curves_alias_writes_figures_and_table(tmp_path, capsys):
  """bitterwarp-curves: the report's curves alone, from overlapping inputs (duplicates count once)."""
  from bitterwarp.tools import curves as curves_cli

  rows = _curve_rows()
  path = tmp_path / "rows.parquet"
  pq.write_table(pa.Table.from_pandas(rows, schema=results_schema.SCHEMA, preserve_index=False), path)
  pq.write_table(
    pa.Table.from_pandas(rows[:5], schema=results_schema.SCHEMA, preserve_index=False),
    tmp_path / "dup.parquet",
  )
  assert curves_cli.main([str(path), str(tmp_path / "dup.parquet"), "--out", str(tmp_path / "out")]) == 0
  for name in ("hopper-hop_rr2_return", "mw-reach_rr2_return", "mw-reach_rr2_success"):
    assert (tmp_path / "out" / f"{name}.png").stat().st_size > 1000
  table = (tmp_path / "out" / "curves.md").read_text()
  assert "| mw-reach | 2 | none+none+none | 3 | 12,000 | 12.0 ± 0.8 |" in table
  assert "| mw-reach | 2 | none+none+none | 3 | 12,000 |" in capsys.readouterr().out


def _old_train_rows(rows: pd.DataFrame) -> pa.Table:
  """`rows` as bitterwarp-train wrote them before the results schema was its own: the loop's names
  for the dormant ratio and srank, no config parts or run_id, no overestimation columns."""
  old = rows.drop(
    columns=["critic", "network", "plasticity", "run_id", "overestimation", "overestimation_plain"]
  )
  old = old.rename(columns={"dormant_ratio": "dormant_critic", "srank": "srank_critic"})
  return pa.Table.from_pandas(old.assign(agent=0, stopped=False), preserve_index=False)


def test_results_of_older_code_still_load(tmp_path):
  """An old train run's metrics.parquet (old names, fewer columns) reads as the schema says."""
  rows = _curve_rows()
  run = tmp_path / "old-run"
  run.mkdir()
  pq.write_table(_old_train_rows(rows), run / results_schema.RUN_FILE)
  with pytest.raises(ValueError, match="lack the columns"):
    results_schema.check(pq.read_table(run / results_schema.RUN_FILE).schema)
  got = report.load_results(run)
  assert list(got.columns) == list(results_schema.COLUMNS)
  want = rows.sort_values(["run_id", "env_steps"]).reset_index(drop=True)
  want[["overestimation", "overestimation_plain"]] = np.nan
  pd.testing.assert_frame_equal(got, want, check_dtype=False)
  # Old and new files of the same run: each evaluation point once, the later input's row.
  new = tmp_path / "new.parquet"
  pq.write_table(pa.Table.from_pandas(rows.assign(**{"return": -1.0}), schema=results_schema.SCHEMA), new)
  both = report.load_results([run, new])
  assert len(both) == len(rows) and (both["return"] == -1.0).all()


def test_results_inputs_and_bad_inputs(tmp_path):
  """A train run's folder or file, a sweep's folder (results and populations in progress), several."""
  rows = _curve_rows()
  table = pa.Table.from_pandas(rows, schema=results_schema.SCHEMA, preserve_index=False)
  sweep = tmp_path / "sweep"
  (sweep / "results").mkdir(parents=True)
  (sweep / "pops" / "p0001" / "run").mkdir(parents=True)
  hop = pc.equal(table["task"], "hopper-hop")
  pq.write_table(table.filter(hop), sweep / "results" / "p0000.parquet")
  pq.write_table(
    _old_train_rows(rows[rows["task"] == "mw-reach"]), sweep / "pops" / "p0001" / "run" / "metrics.parquet"
  )
  assert len(report.load_results(sweep)) == len(rows)
  assert len(report.load_results([sweep / "results", sweep / "pops"])) == len(rows)
  assert len(report.load_results(sweep / "results" / "p0000.parquet")) == len(rows) // 2
  with pytest.raises(FileNotFoundError, match="does not exist"):
    report.load_results(tmp_path / "nothing")
  (tmp_path / "empty").mkdir()
  with pytest.raises(FileNotFoundError, match="pass a train run"):
    report.load_results(tmp_path / "empty")
  pq.write_table(pa.table({"task": ["hopper-hop"]}), tmp_path / "bad.parquet")
  with pytest.raises(ValueError, match="bad.parquet: results lack the columns"):
    report.load_results(tmp_path / "bad.parquet")
