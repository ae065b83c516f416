"""The population SAC update: agent independence (bit-exact) and learning on a toy problem (CPU)."""

import numpy as np
import pytest
import torch

from bitterwarp.trainer import config, sac

torch.set_num_threads(1)

OD, A, B = 5, 2, 64
SMALL = config.SACConfig(hidden=(64, 64), batch_size=B)


def _agent_batch(seed, step):
  """One agent's batch, a function of (its seed, the step) only."""
  g = torch.Generator().manual_seed(1000 * seed + step)
  return dict(
    obs=torch.randn(B, OD, generator=g),
    action=torch.rand(B, A, generator=g) * 2 - 1,
    reward=torch.randn(B, generator=g),
    next_obs=torch.randn(B, OD, generator=g),
    terminated=(torch.rand(B, generator=g) < 0.1).float(),
  )


def _stack(seeds, step):
  bs = [_agent_batch(s, step) for s in seeds]
  return {k: torch.stack([b[k] for b in bs]) for k in bs[0]}


def _agent_tensors(state, p):
  """Every tensor of agent p in a state, by name."""
  out = {}
  for name in ("actor", "critic", "critic_target", "critic_buffers", "target_buffers"):
    k = 1 if name == "actor" else 2
    for key, t in getattr(state, name).items():
      out[f"{name}.{key}"] = t[p * k : (p + 1) * k]
  for name in ("actor_opt", "critic_opt", "alpha_opt"):
    ost = getattr(state, name)
    k_of = lambda t: t.shape[0] // state.P  # noqa: E731
    for key, t in {**ost.m, **{f"v.{n}": v for n, v in ost.v.items()}}.items():
      out[f"{name}.{key}"] = t[p * k_of(t) : (p + 1) * k_of(t)]
    out[f"{name}.b1pow"] = ost.b1pow[p]
  out["log_alpha"] = state.log_alpha[p]
  for key, t in state.rule.items():
    if isinstance(t, torch.Tensor):
      out[f"rule.{key}"] = t[p]
  return out


# Mixed configs: every plasticity hook (SAM, reset, ReDo, CReLU) and every target rule.
MIXED = ["cdq+ln+sam", "top+sn+res", "gpl+wd+redo", "none+none+crelu"]


def test_population_independence_bit_exact():
  seeds = [10, 11, 12]
  pop = sac.Population([(config.parse(n, SMALL), seeds) for n in MIXED], OD, A)
  alone = sac.Population([(config.parse(n, SMALL), [11]) for n in MIXED], OD, A)
  for step in range(4):
    pop.update([_stack(seeds, step)] * len(MIXED))
    alone.update([_stack([11], step)] * len(MIXED))
    if step == 1:  # the schedules fire for every agent (mask = all)
      for group in (pop, alone):
        for ln, st in zip(group.learners, group.states, strict=True):
          b = _stack(st.seeds.tolist(), 99)
          if ln.cfg.plasticity.kind in ("res", "redo"):
            ln.schedule.apply(ln, st, b)
    if step in (0, 2):  # TOP's bandit sees returns
      for group in (pop, alone):
        for ln, st in zip(group.learners, group.states, strict=True):
          ret = 10.0 * st.seeds.to(torch.float32) + step
          ln.observe_returns(st, ret, torch.ones(st.P, dtype=torch.bool))
  for name, st_pop, st_one in zip(MIXED, pop.states, alone.states, strict=True):
    a, b = _agent_tensors(st_pop, 1), _agent_tensors(st_one, 0)
    assert a.keys() == b.keys()
    for k in a:
      assert torch.equal(a[k], b[k].reshape(a[k].shape)), f"{name}: {k} differs"
    assert st_pop.updates.tolist() == [4, 4, 4]
  # The agents of a population really differ from each other.
  st = pop.states[0]
  assert not torch.equal(st.actor["w0"][0], st.actor["w0"][1])


def test_stats_are_per_agent_and_finite():
  ln = sac.Learner(config.parse("gpl+sn+sam", SMALL), OD, A)
  st = ln.init_state([0, 1, 2])
  _, stats = ln.update(st, _stack([0, 1, 2], 0))
  for k in ("critic_loss", "actor_loss", "alpha", "q_mean", "beta", "critic_grad_norm", "actor_grad_norm"):
    assert stats[k].shape == (3,), k
    assert torch.isfinite(stats[k]).all(), k
  acts = ln.act(st, torch.randn(3, 4, OD), counter=torch.tensor([0, 1, 2]))
  assert acts.shape == (3, 4, A) and acts.abs().max() <= 1
  assert ln.act_deterministic(st, torch.randn(3, 4, OD)).shape == (3, 4, A)


@pytest.mark.parametrize("name", ["none+none+none", "cdq+ln+res"])
def test_critic_loss_falls_on_toy_problem(name):
  # A one-step problem (every transition terminal): the target is the reward, a smooth function
  # of (s, a): 300 updates bring the loss (two critics, summed) well below the reward variance.
  P = 2
  ln = sac.Learner(config.parse(name, SMALL), OD, A)
  st = ln.init_state([0, 1])
  g = torch.Generator().manual_seed(0)
  N = 2048
  obs = torch.randn(P, N, OD, generator=g)
  act = torch.rand(P, N, A, generator=g) * 2 - 1
  rew = torch.sin(obs[..., 0]) + obs[..., 1] * act[..., 0] - 0.5 * act[..., 1] ** 2
  losses = []
  for _ in range(300):
    idx = torch.randint(0, N, (B,), generator=g)
    batch = dict(
      obs=obs[:, idx],
      action=act[:, idx],
      reward=rew[:, idx],
      next_obs=obs[:, idx],
      terminated=torch.ones(P, B),
    )
    _, stats = ln.update(st, batch)
    losses.append(stats["critic_loss"])
  first = torch.stack(losses[:20]).mean(0)
  last = torch.stack(losses[-20:]).mean(0)
  assert (last < 0.4 * first).all(), (first, last)
  np.testing.assert_array_less(last.numpy(), 0.3 * 2 * rew.var().item())


def test_failed_compile_falls_back_to_eager(monkeypatch, caplog):
  """A compile that fails (here a backend raising what inductor's Triton codegen raised on an H100
  on 2026-12-13) warns, keeps the reason and runs the update eagerly: bit-identical to eager."""

  def failing_backend(gm, example_inputs):
    raise ValueError("Scalar 2654435769 is out of range for type int32")

  real = torch.compile
  monkeypatch.setattr(torch, "compile", lambda fn, **kw: real(fn, backend=failing_backend, fullgraph=True))
  torch._dynamo.reset()
  seeds = [3, 4]
  eager = sac.Population([(config.parse("none+none+none", SMALL), seeds)], OD, A)
  fallback = sac.Population([(config.parse("none+none+none", SMALL), seeds)], OD, A, compile=True)
  with caplog.at_level("WARNING", logger="bitterwarp.trainer.graphs"):
    for step in range(2):
      batch = _stack(seeds, step)
      s_e = eager.update([batch])[0]
      s_f = fallback.update([batch])[0]
      for k in s_e:
        assert torch.equal(s_f[k], s_e[k]), (k, step)
  up = fallback._update[0]
  assert not up.compiled and "out of range for type int32" in up.error, up.error
  assert fallback.compile_errors() == {0: up.error} and eager.compile_errors() == {}
  assert sum("running it eagerly" in r.message for r in caplog.records) == 1
  for p in range(len(seeds)):
    a, b = _agent_tensors(eager.states[0], p), _agent_tensors(fallback.states[0], p)
    for k in a:
      assert torch.equal(a[k], b[k]), (p, k)


def test_stacked_group_rejects_configs_of_another_builder():
  with pytest.raises(ValueError, match="network builder"):
    sac.Learner([(config.parse("none+ln+none", SMALL), 2), (config.parse("cdq+none+res", SMALL), 2)], OD, A)
  ln = sac.Learner(
    [(config.parse("none+none+none", SMALL), 2), (config.parse("gpl+wd+redo", SMALL), 1)], OD, A
  )
  assert ln.n_agents == 3 and ln.critic_opt._per_agent is not None
  with pytest.raises(ValueError, match="3 agents"):
    ln.init_state([0, 1])


def test_compiled_update_matches_eager():
  """`torch.compile` of a stacked group's update (per-agent beta and weight decay): one graph with
  no breaks, and every agent's tensors equal eager's to float rounding after a few updates."""
  seeds = [3, 4]
  group = [([(config.parse(n, SMALL), 2) for n in ("none+none+none", "cdq+wd+none")], seeds * 2)]
  eager = sac.Population(group, OD, A)
  compiled = sac.Population(group, OD, A, compile=True)
  for step in range(3):
    batch = _stack(seeds * 2, step)
    s_e = eager.update([batch])[0]
    s_c = compiled.update([batch])[0]
    for k in s_e:
      got, want = s_c[k].detach().numpy(), s_e[k].detach().numpy()
      np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5, err_msg=f"{k}, step {step}")
  for p in range(4):
    a, b = _agent_tensors(eager.states[0], p), _agent_tensors(compiled.states[0], p)
    for k in a:
      got, want = b[k].detach().numpy(), a[k].detach().numpy()
      np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5, err_msg=f"agent {p}: {k}")
  assert not torch.equal(eager.states[0].critic["w0"], sac.Population(group, OD, A).states[0].critic["w0"])


def test_compiled_parts_of_many_groups_all_compile(monkeypatch):
  """One method compiles once per learner group: all 80 configs are 9 groups, more than dynamo's
  default recompile limit of 8 (a part past it would fall back to eager, or fail)."""
  from bitterwarp.trainer import graphs

  real = torch.compile
  monkeypatch.setattr(torch, "compile", lambda fn, **kw: real(fn, backend="eager", **kw))
  torch._dynamo.reset()

  class Group:  # groups differ in size, as learner groups do: each is a compile of its own
    def __init__(self, k):
      self.w = torch.full((k + 1,), float(k))

    def act(self, x):
      return torch.tanh(x * self.w)

  parts = [graphs.Compiled(Group(k).act, f"group {k}") for k in range(12)]
  for k, part in enumerate(parts):
    x = torch.linspace(-1, 1, k + 1)
    np.testing.assert_allclose(part(x).numpy(), torch.tanh(x * k).numpy(), rtol=1e-6)
  assert all(p.compiled for p in parts), [p.error for p in parts]
