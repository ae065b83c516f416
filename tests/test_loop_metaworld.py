"""MetaWorld in the trainer: the evaluation's success rate against metaworld, and the loop's rows.

The success rate is the standard MetaWorld score: the fraction of evaluation episodes whose
`info["success"]` was 1 after any step (trainer/evaluator.py). The evaluator is checked against
metaworld's own reach-v3 on the same layouts with a scripted and an idle policy; the loop is run
for a few hundred steps of mw-reach and must log `success` (in [0, 1]) and `suite` next to return.
"""

import math
import types

import numpy as np
import pytest
import torch

from bitterwarp import tasks
from bitterwarp.kernels.world import World
from bitterwarp.tasks import metaworld_ref
from bitterwarp.trainer import evaluator
from bitterwarp.trainer import run_log as runlog
from bitterwarp.trainer.loop import TrainConfig, Trainer

torch.set_num_threads(1)


class _Scripted:
  """A stand-in learner whose deterministic action is metaworld's scripted reach policy."""

  def __init__(self):
    self.pol = metaworld_ref.policy("reach-v3")

  def act_deterministic(self, state, obs):
    o = obs.reshape(-1, obs.shape[-1]).double().numpy()
    a = np.stack([metaworld_ref.scripted_action(self.pol, x) for x in o])
    return torch.as_tensor(a, dtype=torch.float32).reshape(*obs.shape[:-1], 4)


class _Idle:
  """A stand-in learner that never moves (no reach goal lies within 5 cm of the hand's start)."""

  def __init__(self, act_dim: int = 4):
    self.act_dim = act_dim

  def act_deterministic(self, state, obs):
    return torch.zeros(*obs.shape[:-1], self.act_dim)


def _ref_episode(env, pol, rand_vec, steps: int) -> tuple[float, bool]:
  """metaworld's return and ever-success over an episode's first `steps` steps on a given layout."""
  env._freeze_rand_vec = True
  env._last_rand_vec = rand_vec
  obs, _ = env.reset()
  ret, ok = 0.0, False
  for _ in range(steps):
    a = metaworld_ref.scripted_action(pol, obs) if pol is not None else np.zeros(4)
    obs, r, _, _, info = env.step(a)
    ret += float(r)
    ok |= bool(info["success"])
  return ret, ok


def test_evaluator_success_rate_is_metaworlds():
  task = tasks.make("mw-reach")
  # Episodes cut at 120 steps (the CPU steps few worlds slowly; the scripted reach takes 30-100).
  n, seed, steps = 3, 7, 120
  ev = evaluator.Evaluator(task, [0, 1], n, 0, 0, "cpu", steps, 0.99)
  assert ev.suite == "metaworld"
  population = types.SimpleNamespace(learners=[_Scripted(), _Idle()], states=[None, None])
  out = ev.run(population, [slice(0, 1), slice(1, 2)], 0, torch.ones(2, dtype=torch.bool), seed=seed)
  # The layouts the evaluation worlds drew: episode 0 of a world with the same seed.
  rand_vec = task.buffers(World(task, 2 * n, device="cpu", seed=seed)).rand_vec.numpy().astype(np.float64)
  env = metaworld_ref.make_env("reach-v3", seed=0)
  pols = [metaworld_ref.policy("reach-v3"), None]
  ref = [[_ref_episode(env, pols[p], rand_vec[p * n + j], steps) for j in range(n)] for p in range(2)]
  ref_success = np.array([np.mean([ok for _, ok in r]) for r in ref])
  ref_return = np.array([np.mean([ret for ret, _ in r]) for r in ref])
  np.testing.assert_array_equal(out["success"].numpy(), ref_success)
  assert ref_success[0] > 0 and ref_success[1] == 0  # both outcomes occur
  # reach is contact-free: the returns agree closely too.
  np.testing.assert_allclose(out["return"].numpy(), ref_return, rtol=1e-3)


def test_evaluator_success_is_nan_off_metaworld():
  ev = evaluator.Evaluator(tasks.make("cartpole-swingup"), [0], 2, 0, 0, "cpu", 5, 0.99)
  assert ev.suite == "dmc"
  out = ev.run(types.SimpleNamespace(learners=[_Idle(1)], states=[None]), [slice(0, 1)], 0,
               torch.ones(1, dtype=torch.bool), seed=0)  # fmt: skip
  assert math.isnan(float(out["success"][0])) and math.isfinite(float(out["return"][0]))


def _reach_cfg(out) -> TrainConfig:
  return TrainConfig(
    task="mw-reach",
    configs=("none+none+none", "none+sn+none"),
    seeds=(0,),
    replay_ratio=1,
    total_steps=200,
    worlds_per_agent=2,
    eval_interval=100,
    eval_episodes=2,
    random_steps=100,
    replay_capacity=1_000,
    device="cpu",
    out_dir=str(out),
    checkpoint_interval=1_000,
    log_interval=100,
    val_every=2,
    overest_states=1,
    overest_rollouts=1,
    metric_batch=32,
    hidden=(32, 32),
    batch_size=32,
    episode_len=50,  # test-only: 500-step evaluation episodes are slow on the CPU
    progress=False,
    tensorboard=False,
  )


@pytest.fixture(scope="module")
def reach_run(tmp_path_factory):
  return Trainer(_reach_cfg(tmp_path_factory.mktemp("mw_loop"))).run()


def test_resume_is_bit_exact_on_metaworld(reach_run, tmp_path):
  # The pool's episode buffers (goal, object start, random vector, mocap) travel in the checkpoint.
  b = Trainer(_reach_cfg(tmp_path))
  b.run(until=120)
  del b
  resumed = Trainer(_reach_cfg(tmp_path)).run()
  assert len(resumed["rows"]) == len(reach_run["rows"])
  for got, want in zip(resumed["rows"], reach_run["rows"], strict=True):
    assert got.keys() == want.keys()
    for k, v in want.items():  # NaN-aware: a NaN metric must stay NaN; timings may differ
      if k.endswith("_seconds"):
        continue
      same = got[k] == v or (isinstance(v, float) and math.isnan(v) and math.isnan(got[k]))
      assert same, (want["env_steps"], want["config"], k, got[k], v)


def test_loop_logs_success_rate_next_to_return(reach_run):
  rows = reach_run["rows"]
  assert [r["env_steps"] for r in rows] == [100, 100, 200, 200]
  for r in rows:
    assert r["suite"] == "metaworld" and r["task"] == "mw-reach"
    assert 0.0 <= r["success"] <= 1.0 and math.isfinite(r["return"])
    # 2 episodes per agent: the rate is a multiple of 1/2.
    assert r["success"] * 2 == round(r["success"] * 2)
  saved = runlog.read_parquet(reach_run["parquet"])
  assert [r["success"] for r in saved] == [r["success"] for r in rows]
  assert [r["suite"] for r in saved] == ["metaworld"] * len(rows)
