"""Population independence through the whole loop: an agent trained inside a mixed population
ends with bit-identical parameters and evaluation rows to the same agent trained alone (CPU, one
torch thread; the soft Monte-Carlo return to an ulp, see the stacking test). World streams are
keyed by agent seed, learner and replay streams by agent seed.
"""

import numpy as np
import torch

from bitterwarp.trainer.loop import TrainConfig, Trainer

torch.set_num_threads(1)


def _cfg(out_dir, configs, seeds) -> TrainConfig:
  return TrainConfig(
    task="cartpole-swingup",
    configs=configs,
    seeds=seeds,
    replay_ratio=2,
    total_steps=120,
    worlds_per_agent=1,
    eval_interval=60,
    eval_episodes=2,
    random_steps=30,
    replay_capacity=5_000,
    device="cpu",
    out_dir=str(out_dir),
    checkpoint_interval=10_000,
    log_interval=40,
    overest_states=1,
    overest_rollouts=2,
    metric_batch=64,
    hidden=(32, 32),
    batch_size=64,
    episode_len=25,
    progress=False,
  )


def test_agent_alone_equals_agent_in_mixed_population(tmp_path):
  pop = Trainer(_cfg(tmp_path / "pop", ("none+none+none", "cdq+ln+res"), (3, 4)))
  pop.run()
  alone = Trainer(_cfg(tmp_path / "alone", ("cdq+ln+res",), (4,)))
  alone.run()
  # In the population, cdq+ln+res is group 1 and seed 4 its agent 1.
  sp, sa = pop.population.states[1], alone.population.states[0]
  for name in sp.actor:
    assert torch.equal(sp.actor[name][1], sa.actor[name][0]), name
  for name in sp.critic:  # critics are [2P, ...]: agent p's pair at 2p, 2p + 1
    assert torch.equal(sp.critic[name][2:4], sa.critic[name][0:2]), name
  assert torch.equal(sp.log_alpha[1], sa.log_alpha[0])
  rows_p = [r for r in pop.rows if r["config"] == "cdq+ln+res" and r["seed"] == 4]
  rows_a = alone.rows
  assert len(rows_p) == len(rows_a) > 0
  for rp, ra in zip(rows_p, rows_a, strict=True):
    assert rp["env_steps"] == ra["env_steps"] and rp["return"] == ra["return"]


def _params(trainer):
  return [
    torch.cat([v.detach().reshape(-1) for v in (*st.actor.values(), *st.critic.values())]).cpu()
    for st in trainer.population.states
  ]


def test_trainers_run_together_equal_their_runs_alone(tmp_path, device):
  """`run_together` interleaves iterations (own CUDA stream each); results equal separate runs."""
  import dataclasses

  from bitterwarp.trainer.loop import run_together

  a = dataclasses.replace(_cfg(tmp_path / "a", ("none+none+none", "cdq+ln+res"), (3, 4)), device=device)
  b = dataclasses.replace(
    _cfg(tmp_path / "b", ("top+sn+redo",), (5,)), device=device, replay_ratio=3, total_steps=90
  )
  ta, tb = Trainer(a), Trainer(b)
  out = run_together([ta, tb])
  assert all(isinstance(o, dict) for o in out), out
  assert out[0]["env_steps"] == 120 and out[1]["env_steps"] == 90
  ra = Trainer(dataclasses.replace(a, out_dir=str(tmp_path / "a2")))
  rb = Trainer(dataclasses.replace(b, out_dir=str(tmp_path / "b2")))
  ra.run()
  rb.run()
  for together, alone in ((ta, ra), (tb, rb)):
    for x, y in zip(_params(together), _params(alone), strict=True):
      assert torch.equal(x, y)
    assert [r["return"] for r in together.rows] == [r["return"] for r in alone.rows]


def _agent(trainer, config, seed):
  """(actor, critic, log_alpha, beta) of one agent, wherever its group put it."""
  p = trainer.agent_list.index((config, seed))
  g = next(i for i, sl in enumerate(trainer.groups) if sl.start <= p < sl.stop)
  st, j = trainer.population.states[g], p - trainer.groups[g].start
  ln = trainer.population.learners[g]
  actor = torch.cat([v.detach()[j].reshape(-1) for v in st.actor.values()])
  critic = torch.cat([v.detach()[2 * j : 2 * j + 2].reshape(-1) for v in st.critic.values()])
  return actor, critic, st.log_alpha[j], ln.rule.beta(st.rule)[j]


def test_stacked_configs_equal_one_group_per_config(tmp_path):
  """Configs of one stack key share a learner group; every agent ends bit-identical to its run
  in a group of its own config: target rules (none, cdq, TOP, GPL), weight decay and the reset
  and ReDo schedules (scaled so both fire) are per-agent values inside the group."""
  import dataclasses

  configs = ("none+none+none", "cdq+wd+res", "none+ln+none", "gpl+none+redo", "top+wd+none", "cdq+ln+res")
  base = dataclasses.replace(_cfg(tmp_path, configs, (3, 4)), schedule_scale=2.5e-4)  # reset/50 steps
  stacked = Trainer(dataclasses.replace(base, out_dir=str(tmp_path / "stacked")))
  apart = Trainer(dataclasses.replace(base, out_dir=str(tmp_path / "apart"), stack_configs=False))
  assert len(stacked.groups) == 2 and len(apart.groups) == 6  # plain-net and LayerNorm groups
  assert [c for c, _ in stacked.agent_list[::2]] == [configs[i] for i in (0, 1, 3, 4, 2, 5)]
  stacked.run()
  apart.run()
  resets = [st.resets.tolist() for st in stacked.population.states]
  assert resets[0] == [0, 0, 1, 1, 0, 0, 0, 0] and stacked.population.states[0].redos.tolist()[4:6] == [3, 3]
  for c in configs:
    for s in (3, 4):
      for a, b in zip(_agent(stacked, c, s), _agent(apart, c, s), strict=True):
        assert torch.equal(a, b), (c, s)
  key = lambda r: (r["config"], r["seed"], r["eval_index"])  # noqa: E731
  rows_s, rows_a = sorted(stacked.rows, key=key), sorted(apart.rows, key=key)
  assert len(rows_s) == len(rows_a) == 6 * 2 * 2
  for rs, ra in zip(rows_s, rows_a, strict=True):
    for k in ("return", "env_steps", "updates", "critic_loss", "mc_return", "q_states", "dormant_ratio"):
      if k in rs:
        assert rs[k] == ra[k] or (rs[k] != rs[k] and ra[k] != ra[k]), (key(rs), k, rs[k], ra[k])
    # The soft return adds the log-probs of a few rollout actions per agent. torch's vectorized
    # softplus and log1p differ from their scalar tail loop by an ulp in some values on some CPUs
    # (seen on an AVX2 AMD EPYC, not on the Intel Xeon before it), and which agents' values fall in
    # the tail depends on the group's size. The plain return and Q above stay bit-identical, as do
    # the parameters (the updates' batch-256 tensors fill whole vectors).
    for k in ("mc_soft_return", "overestimation"):
      np.testing.assert_allclose(rs[k], ra[k], rtol=1e-6, atol=1e-6, err_msg=f"{key(rs)} {k}")
