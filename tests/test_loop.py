"""The population training loop on CPU: an end-to-end run, bit-exact resume, NaN agents, the CLI.

One straight run (A) of 3 configs x 2 seeds on cartpole-swingup with test-only sizes (hidden 32,
batch 64, 30-step episodes, 40 random steps, 2 worlds per agent) serves several tests; B stops it
at N/2 with a checkpoint, C resumes B to N (must equal A bit for bit), D resumes B's checkpoint
with NaN injected into one agent (it must be stopped; everything of the other agents must equal A).
"""

import dataclasses
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bitterwarp.tools import train as train_cli
from bitterwarp.trainer import config
from bitterwarp.trainer import run_log as runlog
from bitterwarp.trainer.loop import TrainConfig, Trainer, _export
from trees import assert_tree_equal

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
N, HALF = 160, 70  # env steps per agent; the stop point (not an eval point, mid log interval)
CONFIGS = ("top+sn+sam", "gpl+wd+crelu", "cdq+ln+res")
SEEDS = (3, 4)
METRICS = (
  "return", "return_std", "overestimation", "overestimation_plain", "q_states", "mc_soft_return",
  "mc_return", "td_train", "td_val", "overfitting", "dormant_ratio", "srank",
  "critic_param_norm", "actor_param_norm", "critic_grad_norm", "actor_grad_norm", "alpha", "beta",
  "train_return",
)  # fmt: skip


def _cfg(out_dir, **kw) -> TrainConfig:
  base = dict(
    task="cartpole-swingup",
    configs=CONFIGS,
    seeds=SEEDS,
    replay_ratio=2,
    total_steps=N,
    worlds_per_agent=2,
    eval_interval=80,
    eval_episodes=2,
    random_steps=40,
    replay_capacity=10_000,
    device="cpu",
    out_dir=str(out_dir),
    checkpoint_interval=1_000,
    log_interval=50,
    val_every=2,
    overest_states=2,
    overest_rollouts=2,
    metric_batch=128,
    hidden=(32, 32),
    batch_size=64,
    episode_len=30,
    progress=False,
  )
  base.update(kw)
  return TrainConfig(**base)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  root = tmp_path_factory.mktemp("loop")
  a = Trainer(_cfg(root / "A"))
  summary_a = a.run()
  b = Trainer(_cfg(root / "B"))
  b.run(until=HALF)
  assert b.steps_done == HALF
  del b
  shutil.copytree(root / "B", root / "D")  # D resumes the same checkpoint later
  c = Trainer(_cfg(root / "B"))
  summary_c = c.run()
  return {"root": root, "A": a, "summary_A": summary_a, "C": c, "summary_C": summary_c}


def _rows_without_timing(rows):
  return [{k: v for k, v in r.items() if k != "eval_seconds"} for r in rows]


def test_end_to_end_run_logs_finite_metrics_per_eval_point(runs):
  a, summary = runs["A"], runs["summary_A"]
  P = len(CONFIGS) * len(SEEDS)
  rows = summary["rows"]
  assert len(rows) == 2 * P  # eval points at 80 and 160
  assert [r["env_steps"] for r in rows] == [80] * P + [160] * P
  assert [(r["config"], r["seed"]) for r in rows[:P]] == [(c, s) for c in CONFIGS for s in SEEDS]
  for r in rows:
    assert not r["stopped"] and r["task"] == "cartpole-swingup" and r["replay_ratio"] == 2
    for m in METRICS:
      assert math.isfinite(r[m]), (r["config"], r["seed"], m, r[m])
    assert r["return"] > 0 and r["mc_return"] > 0 and r["critic_param_norm"] > 0
    assert 0 <= r["dormant_ratio"] <= 1 and 1 <= r["srank"] <= 64  # CReLU: 2 x 32 features
    np.testing.assert_allclose(r["overfitting"], r["td_val"] / r["td_train"], rtol=1e-6)
    np.testing.assert_allclose(r["overestimation"], r["q_states"] - r["mc_soft_return"], rtol=1e-5, atol=1e-5)
  # Updates: (N - random_steps) x RR per agent.
  assert summary["updates"] == (N - 40) * 2 and rows[-1]["updates"] == (N - 40) * 2
  # The first policy iteration (graph captures, compiles) is timed apart from the steady pace
  # (2 worlds per agent: (N - 40) / 2 policy iterations).
  assert summary["first_policy_iteration_s"] > 0 and summary["policy_iteration_ms"] > 0
  assert summary["first_policy_iteration_s"] * 1e3 + summary["policy_iteration_ms"] * ((N - 40) // 2 - 1) <= (
    summary["train_s"] * 1e3
  )
  assert summary["fallbacks"] == {}  # the CPU has no graphs to fail and nothing was compiled
  a._g["update"].error = "RuntimeError: capture failed"  # as `graphs.Graphed` records a failure
  assert a.fallbacks() == {"graph:update": "RuntimeError: capture failed"}
  a._g["update"].error = ""
  # The Parquet file holds the same rows; TensorBoard and checkpoints were written.
  out = Path(summary["parquet"])
  assert_tree_equal(runlog.read_parquet(out), rows)
  assert list((out.parent / "tb").glob("events.out.tfevents.*"))
  assert a.ckpt.checkpoints()[-1][0] == N
  # Training replay: one transition per env step; validation: one per val_every iterations.
  np.testing.assert_array_equal(a.replay.num_transitions().numpy(), [N] * P)
  np.testing.assert_array_equal(a.val_replay.num_transitions().numpy(), [N // 2 // 2] * P)
  # TOP's bandit saw the returns of the episodes that ended after the random phase.
  top = a.population.states[0].rule
  assert (top["count"] > 0).all() and torch.isfinite(top["w"]).all()
  # GPL's beta moved.
  assert not torch.equal(a.population.states[1].rule["beta"], torch.ones(len(SEEDS)))


def test_clean_run_counts_no_nonfinite_actions(runs):
  rows = runs["summary_A"]["rows"]
  assert rows and all(r["nonfinite_actions"] == 0 for r in rows)
  assert runs["A"].world.stats()["nonfinite_actions"] == 0


def test_resume_is_bit_exact(runs):
  a, c = runs["A"], runs["C"]
  assert c.resumed_from == HALF
  sa, sc = a.state_dict(), c.state_dict()
  for k in ("config", "rows"):  # the run directory differs; rows are compared below
    del sa[k], sc[k]
  assert_tree_equal(sa, sc)
  assert_tree_equal(_rows_without_timing(runs["summary_A"]["rows"]), _rows_without_timing(c.rows))
  # The resumed run's Parquet file equals the straight run's.
  assert_tree_equal(
    _rows_without_timing(runlog.read_parquet(runs["summary_C"]["parquet"])),
    _rows_without_timing(runs["summary_A"]["rows"]),
  )


def _agent_slices(tree, P, j):
  """Agent j's rows of every tensor of a state tree whose tensors lead with a multiple of P."""
  if isinstance(tree, torch.Tensor):
    k = tree.shape[0] // P
    assert tree.shape[0] == k * P
    return tree[j * k : (j + 1) * k]
  return {key: _agent_slices(v, P, j) for key, v in tree.items()}


def test_nan_agent_is_stopped_and_neighbours_train_on(runs, caplog):
  a = runs["A"]
  d = Trainer(_cfg(runs["root"] / "D"))
  assert d.resumed_from == HALF
  with torch.no_grad():
    d.population.states[0].critic["w0"][0, 0, 0] = float("nan")  # agent 0 = (CONFIGS[0], SEEDS[0])
  with caplog.at_level("WARNING", logger="bitterwarp.trainer.loop"):
    summary = d.run()
  assert summary["stopped"] == [(CONFIGS[0], SEEDS[0])]
  assert d.stopped.tolist() == [True] + [False] * 5
  assert HALF <= d.stopped_at[0] <= 100  # the next health check (log interval 50) after the injection
  assert "agent 0" in caplog.text and "stopped" in caplog.text
  # Its rows after the stop are flagged, with NaN metrics and the frozen env steps.
  late = [r for r in summary["rows"] if r["agent"] == 0 and r["eval_index"] == 1]
  assert late[0]["stopped"] and math.isnan(late[0]["return"]) and late[0]["env_steps"] == d.stopped_at[0]
  # Its NaN actor acted with NaN until the stop: the worlds applied those actions as 0 and counted
  # them, and its replays hold the raw NaN actions, one transition per counted step.
  counts = d.nonfinite_actions()
  assert counts[0] > 0 and (counts[1:] == 0).all()
  assert late[0]["nonfinite_actions"] == counts[0]
  assert all(r["nonfinite_actions"] == 0 for r in summary["rows"] if r["agent"] != 0)
  nan_slots = [int(rp.action.isnan().any(dim=-1).sum(dim=1)[0]) for rp in (d.replay, d.val_replay)]
  assert sum(nan_slots) == counts[0] and nan_slots[0] > 0
  assert not d.replay.action[1:].isnan().any() and not d.val_replay.action[1:].isnan().any()
  # Its neighbour in the same stacked group, and the other groups, equal the clean run exactly.
  S = len(SEEDS)
  for g, (st_d, st_a) in enumerate(zip(d.population.states, a.population.states, strict=True)):
    ea, ed = _export(st_a), _export(st_d)
    for j in range(S):
      if g == 0 and j == 0:
        continue
      assert_tree_equal(_agent_slices(ed, S, j), _agent_slices(ea, S, j), f"group {g} agent {j}")
  clean = {(r["agent"], r["eval_index"]): r for r in _rows_without_timing(runs["summary_A"]["rows"])}
  for r in _rows_without_timing(summary["rows"]):
    if r["agent"] != 0:
      assert_tree_equal(r, clean[(r["agent"], r["eval_index"])])


def test_hopper_run_and_resume_bit_exact(tmp_path):
  """A contact task with touch sensors: the world's warm start, contacts and sensors resume exactly."""
  kw = dict(task="hopper-hop", configs=("none+ln+redo",), seeds=(0,), total_steps=60, eval_interval=30)
  kw.update(random_steps=16, episode_len=20, worlds_per_agent=1, val_every=1)
  a = Trainer(_cfg(tmp_path / "A", **kw))
  rows = a.run()["rows"]
  assert [r["env_steps"] for r in rows] == [30, 60]
  assert all(math.isfinite(r[m]) for r in rows for m in METRICS)
  b = Trainer(_cfg(tmp_path / "B", **kw))
  b.run(until=26)
  c = Trainer(_cfg(tmp_path / "B", **kw))
  assert c.resumed_from == 26
  c.run()
  sa, sc = a.state_dict(), c.state_dict()
  for k in ("config", "rows"):
    del sa[k], sc[k]
  assert_tree_equal(sa, sc)
  assert_tree_equal(_rows_without_timing(rows), _rows_without_timing(c.rows))


def test_resume_refuses_another_runs_checkpoint(runs):
  with pytest.raises(ValueError, match="seeds"):
    Trainer(_cfg(runs["root"] / "A", seeds=(3, 5)))


def test_bad_config_rejected_before_compute(tmp_path, capsys):
  with pytest.raises(ValueError, match=r"critic in \{none, cdq, top, gpl\}"):
    _cfg(tmp_path / "x", configs=("none+none+none", "cdq+bn+res"))
  with pytest.raises(ValueError, match="unknown plasticity part"):
    TrainConfig(configs=("none+ln+dropout",))
  out = tmp_path / "cli"
  with pytest.raises(SystemExit) as e:
    train_cli.main(["--configs", "none+none+none", "top+ln+resets", "--out-dir", str(out)])
  assert e.value.code == 2
  err = capsys.readouterr().err
  assert "resets" in err and "plasticity" in err and "redo" in err
  assert not out.exists()  # nothing was built


def test_list_configs_prints_80_unique_names():
  env = dict(os.environ, PYTHONPATH=str(REPO))
  cmd = [sys.executable, "-m", "tools.train", "--list-configs"]
  proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120, check=True)
  out = proc.stdout.splitlines()
  assert len(out) == 80 and len(set(out)) == 80
  assert out == config.all_config_names()


def test_demo_defaults_are_a_short_labelled_cpu_run():
  demo = train_cli.DEMO
  assert demo.task == "cartpole-swingup" and len(demo.configs) * len(demo.seeds) == 4
  assert demo.total_steps <= 20_000 and demo.total_steps // demo.eval_interval >= 2
  # Study defaults live in TrainConfig; the demo's departures are named.
  study = TrainConfig()
  assert (study.random_steps, study.eval_interval, study.eval_episodes, study.worlds_per_agent) == (
    10_000, 10_000, 10, 1,
  )  # fmt: skip
  assert study.departures() == []
  assert any("hidden" in d for d in demo.departures())
  assert dataclasses.replace(demo, name="x").run_dir == Path("runs") / "x"


def _reset_cfg(out_dir, **kw):
  """none vs res, one seed: a reset after update 80, the last of the iteration ending at step 80.

  E = 2 worlds x RR 2 = 4 updates an iteration, the first at step 42, so update 80 ends step 80.
  The reset interval is 200,000 x 0.0002 = 40 env steps = 80 updates.
  """
  base = dict(configs=("none+none+none", "none+none+res"), seeds=(3,), total_steps=100)
  base.update(random_steps=40, schedule_scale=0.0002, eval_interval=40, log_interval=1_000)
  base.update(kw)
  return _cfg(out_dir, **base)


def test_evaluation_at_a_reset_step_sees_the_agent_before_the_reset(tmp_path):
  """Nikishin et al.'s loop evaluates, then resets: an evaluation point never scores a fresh agent.

  Until its first reset, a `res` agent is the `none` agent of its seed, bit for bit. So the two
  agents' evaluation rows at the reset's step must be equal, and they must differ after it.
  """
  t = Trainer(_reset_cfg(tmp_path / "A"))
  rows = t.run()["rows"]
  st = t.population.states[0]
  assert st.resets.tolist() == [0, 1]  # the reset happened, to the res agent only
  by = {(r["config"], r["env_steps"]): r for r in _rows_without_timing(rows)}
  assert sorted({s for _, s in by}) == [40, 80, 100]
  for step in (40, 80):
    a, b = dict(by[("none+none+none", step)]), dict(by[("none+none+res", step)])
    for r in (a, b):  # the columns that name the agent
      for k in ("config", "critic", "network", "plasticity", "run_id", "agent"):
        del r[k]
    assert_tree_equal(a, b, f"step {step}")
  assert by[("none+none+none", 100)]["return"] != by[("none+none+res", 100)]["return"]


def test_evaluation_timing_does_not_change_training(tmp_path):
  """Schedules held for an evaluation point train on exactly as ones that are not.

  A evaluates at 40, 80 and 100; B at 30, 60, 90 and 100. The reset (after update 80, step 80) is
  held in A only; ReDo (every 200,000 x 0.0002 = 40 updates: steps 60, 80 and 100) is held at 80
  and 100 in A, and at 60 and 100 in B.
  """
  configs = ("none+none+none", "none+none+res", "none+none+redo")
  a = Trainer(_reset_cfg(tmp_path / "A", configs=configs))
  a.run()
  b = Trainer(_reset_cfg(tmp_path / "B", configs=configs, eval_interval=30))
  b.run()
  assert b.population.states[0].resets.tolist() == [0, 1, 0] and a.n_updates == b.n_updates
  assert_tree_equal(_export(a.population.states[0]), _export(b.population.states[0]))
