"""Each regularizer's defining property, the hook order, config names, and the counter RNG (CPU)."""

import math
import re

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bitterwarp.trainer import config, nets, optim, plasticity, prng, sac, targets

torch.set_num_threads(1)

OD, A, B = 5, 2, 64
SMALL = config.SACConfig(hidden=(64, 64), batch_size=B)


def _batch(P, seed):
  g = torch.Generator().manual_seed(seed)
  return dict(
    obs=torch.randn(P, B, OD, generator=g),
    action=torch.rand(P, B, A, generator=g) * 2 - 1,
    reward=torch.randn(P, B, generator=g),
    next_obs=torch.randn(P, B, OD, generator=g),
    terminated=torch.rand(P, B, generator=g) < 0.1,
  )


def _snapshot(d):
  return {k: v.detach().clone() for k, v in d.items()}


# -- configs ---------------------------------------------------------------------------------


def test_config_names():
  names = config.all_config_names()
  assert len(names) == 80 == len(set(names))
  assert names[0] == "none+none+none" and names[-1] == "gpl+wd+redo"
  assert sum(n.endswith("+redo") for n in names) == 16
  assert not any("crelu" in n and "redo" in n for n in names)
  for n in names:
    c = config.parse(n)
    assert c.name == n
  assert config.parse("cdq+ln+res").critic.beta == config.CDQ_BETA == 1.0
  assert config.parse("cdq+ln+res").network.kind == "ln"
  assert config.all_config_names() == names  # stable order


@pytest.mark.parametrize(
  "bad, why",
  [
    ("cdq+ln", "3 parts"),
    ("cdq+bn+res", "network part 'bn'"),
    ("tqc+ln+res", "critic part 'tqc'"),
    ("none+none+dropout", "plasticity part 'dropout'"),
    ("", "3 parts"),
  ],
)
def test_config_rejects(bad, why):
  with pytest.raises(ValueError) as e:
    config.parse(bad)
  msg = str(e.value)
  assert why in msg
  for part in (*config.CRITIC_CHOICES, *config.NETWORK_CHOICES, *config.PLASTICITY_CHOICES):
    assert part in msg


def test_replay_ratio_must_be_int():
  with pytest.raises(ValueError):
    config.SACConfig(replay_ratio=2.5)
  assert config.SACConfig(replay_ratio=16).target_entropy(38) == -19.0


# -- counter-based RNG -----------------------------------------------------------------------


def test_prng_independent_of_population():
  seeds = torch.tensor([3, 7, 11])
  cnt = torch.tensor([5, 9, 2])
  u = prng.uniform(seeds, prng.Stream.ACT, cnt, (10, 3))
  u1 = prng.uniform(seeds[1:2], prng.Stream.ACT, cnt[1:2], (10, 3))
  assert torch.equal(u[1:2], u1)
  z = prng.normal(seeds, prng.Stream.ACT, cnt, (33,))
  assert torch.equal(z[2:3], prng.normal(seeds[2:], prng.Stream.ACT, cnt[2:], (33,)))
  # Different streams and counters give different numbers; distributions are right.
  assert not torch.equal(u, prng.uniform(seeds, prng.Stream.INIT, cnt, (10, 3)))
  assert not torch.equal(u, prng.uniform(seeds, prng.Stream.ACT, cnt + 1, (10, 3)))
  big = prng.uniform(torch.arange(4), 1, 0, (20000,))
  assert (big > 0).all() and (big < 1).all()
  np.testing.assert_allclose(big.mean().item(), 0.5, atol=5e-3)
  zn = prng.normal(torch.arange(4), 1, 0, (20000,))
  np.testing.assert_allclose([zn.mean().item(), zn.std().item()], [0.0, 1.0], atol=1e-2)


def _lowbias32(v: np.ndarray) -> np.ndarray:
  """lowbias32 on uint64 arrays, in plain uint32 arithmetic: the reference for `prng`."""
  v = v & 0xFFFFFFFF
  v ^= v >> 16
  v = (v * 0x7FEB352D) & 0xFFFFFFFF
  v ^= v >> 15
  v = (v * 0x846CA68B) & 0xFFFFFFFF
  return v ^ (v >> 16)


def test_hash_matches_uint32_reference():
  x = np.array([0, 1, 12345, 2**31 + 7, 2**32 - 1], dtype=np.uint64)
  got = prng.hash32(torch.tensor(x.astype(np.int64))).numpy().astype(np.uint64)
  np.testing.assert_array_equal(got, _lowbias32(x))



def test_bits_match_uint32_reference_and_compile_without_wide_index_constants():
  """`_bits` is lowbias32(k ^ lowbias32(i * 0x9E3779B9 + 1)) in uint32, eager and compiled; and
  inductor's code for the draws has no integer constant >= 2^31 in an index expression.

  Triton evaluates index expressions in int32: `idx * 0x9E3779B9` there failed to compile on an
  H100 (2026-12-13, `--compile-update`). Inductor's C++ code on the CPU shows the same expressions.
  """

  k = np.array([0, 5, 2**32 - 1], dtype=np.uint64)
  i = np.arange(70_000, dtype=np.uint64)  # past 2^31 / 0x9E37: int32 products wrap in Triton
  want = _lowbias32(k[:, None] ^ _lowbias32((i * 0x9E3779B9 + 1) & 0xFFFFFFFF)[None, :])
  got = prng._bits(torch.tensor(k.astype(np.int64)), len(i)).numpy().astype(np.uint64)
  np.testing.assert_array_equal(got, want)

  from torch._inductor.utils import run_and_get_code

  def draws(seed, counter):
    return prng.normal(seed, prng.Stream.ACTOR_NOISE, counter, (256, 38)), prng._bits(seed, 70_000)

  seed, counter = torch.tensor([3, 9]), torch.tensor([4, 1])
  (z, b), code = run_and_get_code(torch.compile(draws, fullgraph=True, dynamic=False), seed, counter)
  z_eager, b_eager = draws(seed, counter)
  assert torch.equal(b, b_eager)  # the integer bits exactly; log and cos to rounding
  np.testing.assert_allclose(z.numpy(), z_eager.numpy(), rtol=1e-5, atol=1e-5)
  text = "\n".join(code)
  consts = [int(c) for c in re.findall(r"\b(\d+)L?\s*\*\s*[xr]\d+\b", text)]
  consts += [int(c) for c in re.findall(r"\b[xr]\d+\s*\*\s*(\d+)L?\b", text)]
  assert consts, "no index arithmetic found: the check would pass vacuously"
  assert max(consts) < 2**31, sorted(set(consts))[-5:]

# -- network builder -------------------------------------------------------------------------


def test_layer_norm_statistics_and_order():
  spec = nets.MLPSpec(OD + A, (64, 64), 1, members=2, layer_norm=True)
  net = nets.StackedMLP(spec)
  p = net.init(torch.tensor([1, 2]), 0)
  x = torch.randn(4, 32, OD + A) * 5 + 3
  pre = torch.baddbmm(p["b0"], x, p["w0"])
  normed = F.layer_norm(pre, (64,), eps=spec.ln_eps)
  np.testing.assert_allclose(normed.mean(-1).numpy(), 0.0, atol=1e-5)
  np.testing.assert_allclose(normed.var(-1, correction=0).numpy(), 1.0, atol=1e-3)
  # linear -> LN -> ReLU, with a per-network gain and bias.
  p["g0"] = torch.rand(4, 1, 64) + 0.5
  p["c0"] = torch.randn(4, 1, 64)
  _, feats = net.forward(p, {}, x, collect=True)
  np.testing.assert_allclose(feats[0].numpy(), F.relu(normed * p["g0"] + p["c0"]).numpy(), atol=1e-5)


def test_spectral_norm_top_singular_value():
  spec = nets.MLPSpec(OD + A, (64, 48), 1, members=2, spectral_norm=True)
  net = nets.StackedMLP(spec)
  seeds = torch.tensor([4, 5])
  p = net.init(seeds, 0)
  p["w1"] = p["w1"] * 10.0
  buf = net.init_buffers(seeds, 0)
  for _ in range(100):
    net.sn_step(p, buf)
  ref = torch.linalg.svdvals(p["w1"])[:, 0]
  np.testing.assert_allclose(net.sigma(p, buf).numpy(), ref.numpy(), rtol=1e-3)
  w_eff = p["w1"] / net.sigma(p, buf)[:, None, None]
  np.testing.assert_allclose(torch.linalg.svdvals(w_eff)[:, 0].numpy(), 1.0, rtol=1e-3)
  # The forward uses W / sigma in the last hidden layer only.
  x = torch.randn(4, 8, OD + A)
  _, feats = net.forward(p, buf, x, collect=True)
  np.testing.assert_allclose(
    feats[1].numpy(), F.relu(torch.baddbmm(p["b1"], feats[0], w_eff)).numpy(), atol=1e-5
  )


def test_crelu_doubles_activations():
  spec = nets.MLPSpec(OD, (32, 32), 3, crelu=True)
  net = nets.StackedMLP(spec)
  p = net.init(torch.tensor([0, 1]), 0)
  assert p["w0"].shape == (2, OD, 32)
  assert p["w1"].shape == (2, 64, 32) and p["w2"].shape == (2, 64, 3)
  x = torch.randn(2, 16, OD)
  out, feats = net.forward(p, {}, x, collect=True)
  assert out.shape == (2, 16, 3) and feats[0].shape == (2, 16, 64)
  z = torch.baddbmm(p["b0"], x, p["w0"])
  torch.testing.assert_close(feats[0], torch.cat([F.relu(z), F.relu(-z)], -1))
  # Exactly one half of each pair carries the magnitude |z|.
  torch.testing.assert_close(feats[0][..., :32] + feats[0][..., 32:], z.abs())


# -- critic targets --------------------------------------------------------------------------


def test_cdq_target_is_min_and_std_is_population():
  q = torch.randn(5, 2, 100)
  cdq = torch.full((5,), config.CDQ_BETA)
  torch.testing.assert_close(targets.penalized(q, cdq), q.min(dim=1).values)
  torch.testing.assert_close(targets.penalized(q, torch.zeros(5)), q.mean(dim=1))
  _, std = targets.ensemble_stats(q)
  torch.testing.assert_close(std, (q[:, 0] - q[:, 1]).abs() / 2)
  np.testing.assert_allclose(std.numpy(), np.std(q.numpy(), axis=1, ddof=0), rtol=1e-5, atol=1e-6)
  assert not torch.allclose(std, q.std(dim=1))  # torch.std's default (unbiased) is sqrt(2) x larger


def test_top_bandit_matches_reference():
  cfg = config.TopConfig()
  rule = targets.TopBandit(cfg)
  seeds = torch.tensor([0, 1, 2])
  st = rule.init_state(seeds)
  rng = np.random.default_rng(0)
  # NumPy reference of the ExpWeights update, fed the arms our per-agent stream draws.
  w = np.zeros((3, 2))
  buf = [[] for _ in range(3)]
  prev = np.zeros(3)
  arm = np.zeros(3, dtype=int)
  for _ in range(12):
    ret = rng.normal(100, 30, size=3).astype(np.float32)
    mask = rng.random(3) < 0.7
    rule.observe_returns(st, torch.tensor(ret), torch.tensor(mask))
    for i in np.flatnonzero(mask):
      f = float(ret[i]) - prev[i]
      buf[i] = (buf[i] + [f])[-cfg.window :]
      f -= np.mean(buf[i])
      norm = np.std(buf[i]) if len(buf[i]) > 1 else 1.0
      f /= norm + 1e-4
      w[i, arm[i]] *= cfg.decay
      w[i, arm[i]] += cfg.lr * f / max(np.exp(w[i, arm[i]]), 1e-4)
      prev[i] = ret[i]
      arm[i] = st["arm"][i].item()
    np.testing.assert_allclose(st["w"].numpy(), w, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(st["beta"].numpy(), np.array(cfg.arms)[st["arm"].numpy()])
  assert set(st["arm"].tolist()) <= {0, 1}


def test_gpl_beta_moves_with_residual_sign():
  rule = targets.Gpl(config.GplConfig(lr=1e-2))
  st = rule.init_state(torch.tensor([0, 1]))
  z = torch.zeros(2, 8)
  obs = torch.zeros(2, 8, OD)

  def q_online(o, a):  # agent 0 overestimates (Q above its bootstrap), agent 1 under
    return torch.tensor([5.0, -5.0])[:, None, None].expand(2, 2, 8)

  ctx = targets.CriticContext(
    q_online,
    obs,
    torch.zeros(2, 8, A),
    z,
    obs,
    torch.zeros(2, 8, A),
    z,
    torch.zeros(2, 8),
    torch.ones(2),
    0.99,
  )
  before = st["beta"].clone()
  out = rule.after_critic(st, ctx)
  np.testing.assert_allclose(out["gpl_residual"].numpy(), [5.0, -5.0])
  np.testing.assert_allclose((st["beta"] - before).numpy(), [1e-2, -1e-2], rtol=1e-4)


# -- optimizer hooks -------------------------------------------------------------------------


def _ref_mlp(p, i):
  """A torch.nn reference of agent i of a 2-linear stacked net."""
  m = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
  with torch.no_grad():
    m[0].weight.copy_(p["w0"][i].T)
    m[0].bias.copy_(p["b0"][i, 0])
    m[2].weight.copy_(p["w1"][i].T)
    m[2].bias.copy_(p["b1"][i, 0])
  return m


def _flat(p, i):
  return torch.cat([p["w0"][i].T.flatten(), p["b0"][i, 0], p["w1"][i].T.flatten(), p["b1"][i, 0]])


@pytest.mark.parametrize("use_sam", [False, True])
def test_sam_then_adamw_matches_reference(use_sam):
  lr, wd, rho, P = 1e-2, 0.1, 0.05, 2
  net = nets.StackedMLP(nets.MLPSpec(3, (8,), 1))
  params = {k: v.requires_grad_(True) for k, v in net.init(torch.tensor([1, 2]), 0).items()}
  g = torch.Generator().manual_seed(0)
  xs, ys = torch.randn(P, 16, 3, generator=g), torch.randn(P, 16, 1, generator=g)
  refs = [_ref_mlp(params, i) for i in range(P)]
  ref_opts = [torch.optim.AdamW(r.parameters(), lr=lr, weight_decay=wd) for r in refs]
  adam = optim.Adam(lr, weight_decay=wd)
  st = adam.init(params, P)
  step = optim.SamStep(rho) if use_sam else optim.GradStep()

  def loss_fn(p):
    return (net.forward(p, {}, xs) - ys).pow(2).mean(dim=(1, 2)), None

  for _ in range(3):
    _, _, grads, _ = step(loss_fn, params, P)
    adam.step(params, grads, st)
    for i, (r, o) in enumerate(zip(refs, ref_opts, strict=True)):
      # Hand-written SAM: ascend along g / ||g|| (this agent's norm), gradient there, restore.
      loss = (r(xs[i]) - ys[i]).pow(2).mean()
      gr = torch.autograd.grad(loss, list(r.parameters()))
      if use_sam:
        norm = torch.sqrt(sum((x**2).sum() for x in gr))
        saved = [q.detach().clone() for q in r.parameters()]
        with torch.no_grad():
          for q, gq in zip(r.parameters(), gr, strict=True):
            q.add_(rho * gq / (norm + 1e-12))
        gr = torch.autograd.grad((r(xs[i]) - ys[i]).pow(2).mean(), list(r.parameters()))
        with torch.no_grad():
          for q, s in zip(r.parameters(), saved, strict=True):
            q.copy_(s)
      for q, gq in zip(r.parameters(), gr, strict=True):
        q.grad = gq
      o.step()
  for i, r in enumerate(refs):
    ref = torch.cat([q.detach().flatten() for q in r.parameters()])
    np.testing.assert_allclose(_flat(params, i).detach().numpy(), ref.numpy(), rtol=1e-5, atol=1e-6)


def test_weight_decay_is_decoupled():
  lr, wd = 1e-2, 0.5
  p = {"w": torch.randn(2, 4, 3)}
  adam = optim.Adam(lr, weight_decay=wd)
  st = adam.init(p, 2)
  before = p["w"].clone()
  adam.step(p, {"w": torch.zeros_like(p["w"])}, st)
  # A zero gradient leaves only the decay: p (1 - lr wd), no 1/sqrt(v) scaling as coupled L2 has.
  torch.testing.assert_close(p["w"], before * (1 - lr * wd))
  g = torch.randn(2, 4, 3)
  w_ref = before[0].clone().requires_grad_(True)
  w_l2 = before[0].clone().requires_grad_(True)
  o_ref = torch.optim.AdamW([w_ref], lr=lr, weight_decay=wd)
  o_l2 = torch.optim.Adam([w_l2], lr=lr, weight_decay=wd)
  w_ref.grad, w_l2.grad = torch.zeros(4, 3), torch.zeros(4, 3)
  o_ref.step()  # the same first step as ours (zero gradient), to line up the step counts
  o_l2.step()
  adam.step(p, {"w": g}, st)
  w_ref.grad, w_l2.grad = g[0].clone(), g[0].clone()
  o_ref.step()
  o_l2.step()
  np.testing.assert_allclose(p["w"][0].numpy(), w_ref.detach().numpy(), rtol=1e-5, atol=1e-6)
  assert not np.allclose(p["w"][0].numpy(), w_l2.detach().numpy(), rtol=1e-4, atol=1e-5)


def test_wd_only_on_critic():
  ln = sac.Learner(config.parse("none+wd+none", SMALL), OD, A)
  assert ln.critic_opt.weight_decay == config.NetworkConfig().weight_decay
  assert ln.actor_opt.weight_decay == 0.0 and ln.alpha_opt.weight_decay == 0.0
  assert not ln.actor_net.spec.layer_norm and ln.critic_net.spec.layer_norm is False
  assert sac.Learner(config.parse("none+ln+crelu", SMALL), OD, A).actor_net.spec.crelu


# -- schedules -------------------------------------------------------------------------------


def test_reset_restores_init_distribution_for_reset_agents_only():
  ln = sac.Learner(config.parse("top+none+res", SMALL), OD, A)
  st = ln.init_state([5, 6, 7])
  for i in range(3):
    ln.update(st, _batch(3, i))
  keep = {n: _snapshot(getattr(st, n)) for n in ("actor", "critic", "critic_target")}
  keep_m = _snapshot(st.critic_opt.m)
  keep_rule = _snapshot({k: v for k, v in st.rule.items() if isinstance(v, torch.Tensor)})
  st.log_alpha.fill_(0.3)
  mask = torch.tensor([True, False, True])
  ln.reset_agents(st, mask)
  fresh_a = ln.actor_net.init(st.seeds, torch.tensor([1, 0, 1]))
  fresh_c = ln.critic_net.init(st.seeds, torch.tensor([1, 0, 1]))
  for p in (0, 2):
    for k in st.actor:
      assert torch.equal(st.actor[k][p], fresh_a[k][p])
    for k in st.critic:
      rows = slice(2 * p, 2 * p + 2)
      assert torch.equal(st.critic[k][rows], fresh_c[k][rows])
      assert torch.equal(st.critic_target[k][rows], fresh_c[k][rows])
      assert not torch.equal(st.critic[k][rows], keep["critic"][k][rows])
      assert (st.critic_opt.m[k][rows] == 0).all() and (st.critic_opt.v[k][rows] == 0).all()
    assert st.actor_opt.steps[p] == 0 and st.critic_opt.b1pow[p] == 1.0
  # The initial distribution: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fresh draws (not the first init).
  w = st.critic["w1"][0]
  bound = 1 / math.sqrt(64)
  assert w.abs().max() <= bound
  np.testing.assert_allclose(w.std().item(), bound / math.sqrt(3), rtol=0.05)
  assert not torch.equal(st.critic["w1"][0], ln.critic_net.init(st.seeds, 0)["w1"][0])
  np.testing.assert_allclose(st.log_alpha.numpy(), [0.0, 0.3, 0.0], atol=1e-7)
  # Agent 1 untouched, TOP state kept.
  for n in keep:
    for k, v in getattr(st, n).items():
      rows = slice(2, 4) if n != "actor" else slice(1, 2)
      assert torch.equal(v[rows], keep[n][k][rows])
  for k in st.critic_opt.m:
    assert torch.equal(st.critic_opt.m[k][2:4], keep_m[k][2:4])
  assert st.critic_opt.steps.tolist() == [0, 3, 0]
  for k, v in keep_rule.items():
    assert torch.equal(st.rule[k], v)


def test_reset_interval_units():
  ln = sac.Learner(config.parse("none+none+res", config.SACConfig(replay_ratio=16)), OD, A)
  assert ln.schedule.interval_updates == 200_000 * 16
  assert ln.schedule.due(3_200_000) and not ln.schedule.due(3_199_999) and not ln.schedule.due(0)
  assert sac.Learner(config.parse("none+none+redo"), OD, A).schedule.interval_updates == 200_000
  assert not sac.Learner(config.parse("none+none+sam"), OD, A).schedule.due(200_000)


def test_schedule_scale_shortens_reset_and_redo_intervals():
  sac2 = config.SACConfig(replay_ratio=2)
  res = config.scale_schedules(config.parse("none+none+res", sac2), 0.15)
  assert sac.Learner(res, OD, A).schedule.interval_updates == 30_000 * 2  # env steps x RR
  redo = config.scale_schedules(config.parse("none+none+redo", sac2), 0.15)
  assert sac.Learner(redo, OD, A).schedule.interval_updates == 30_000
  same = config.parse("cdq+ln+none")
  assert config.scale_schedules(same, 1.0) is same
  with pytest.raises(ValueError, match="> 0"):
    config.scale_schedules(same, 0.0)


def test_redo_touches_only_dormant_units():
  ln = sac.Learner(config.parse("none+ln+redo", SMALL), OD, A)
  st = ln.init_state([1, 2])
  b = _batch(2, 0)
  ln.update(st, b)  # non-zero Adam moments everywhere
  # Kill actor units 3 and 10 of layer 0 of agent 0, and critic unit 7 of layer 1 of agent 1's
  # second critic, by large negative biases (post-activation zero over the batch).
  with torch.no_grad():
    st.actor["b0"][0, 0, [3, 10]] = -1e4
    st.critic["c1"][3, 0, 7] = -1e4
  before_a, before_c = _snapshot(st.actor), _snapshot(st.critic)
  m_before = _snapshot(st.actor_opt.m)
  feats = ln.actor_net.forward(st.actor, {}, b["obs"], collect=True)[1]
  natural = plasticity.dormant_units(feats[0], 0.0, False)  # units dead at init as well
  out = ln.recycle_dormant(st, b["obs"], b["action"], tau=0.0, mask=torch.tensor([True, True]))
  fresh_a = ln.actor_net.init(st.seeds, 1 << 40)
  dead = natural[0].nonzero().flatten().tolist()
  assert {3, 10} <= set(dead)
  for j in range(64):
    if j in dead:
      assert torch.equal(st.actor["w0"][0, :, j], fresh_a["w0"][0, :, j])  # incoming: fresh
      assert st.actor["b0"][0, 0, j] == 0  # bias: zero
      assert (st.actor["w1"][0, j, :] == 0).all()  # outgoing: zero
      assert (st.actor_opt.m["w0"][0, :, j] == 0).all() and (st.actor_opt.m["w1"][0, j, :] == 0).all()
    else:
      assert torch.equal(st.actor["w0"][0, :, j], before_a["w0"][0, :, j])
      assert torch.equal(st.actor["b0"][0, 0, j], before_a["b0"][0, 0, j])
      assert torch.equal(st.actor_opt.m["w0"][0, :, j], m_before["w0"][0, :, j])
  # The LN critic: unit 7 of layer 1 in network 3 (agent 1, critic 2): LN gain/bias back to init.
  assert st.critic["c1"][3, 0, 7] == 0 and st.critic["g1"][3, 0, 7] == 1
  assert (st.critic["w2"][3, 7] == 0).all()
  assert torch.equal(st.critic["w0"][3, :, :7], before_c["w0"][3, :, :7])  # other layer untouched
  assert out["recycled_actor"][0] >= 2 and out["recycled_critic"][1] >= 1


def test_dormant_fraction_reference():
  feat = torch.relu(torch.randn(3, 50, 20))
  feat[:, :, :4] = 0.0
  feat[:, :, 4] *= 1e-3
  s = feat.abs().mean(1).numpy()
  s = s / (s.mean(-1, keepdims=True) + 1e-9)
  np.testing.assert_allclose(plasticity.dormant_fraction(feat, 0.025).numpy(), (s <= 0.025).mean(-1))
  assert (plasticity.dormant_fraction(feat, 0.025) >= 0.25).all()


def test_adam_multi_tensor_step_equals_one_tensor_at_a_time(device):
  """The `_foreach` step is the per-tensor Adam(W) update, bit for bit, with per-agent bias terms."""
  P = 3
  gen = torch.Generator().manual_seed(0)
  shapes = {"w": (2 * P, 5, 4), "b": (2 * P, 1, 4), "a": (P,)}
  params = {k: torch.randn(s, generator=gen).to(device) for k, s in shapes.items()}
  grads = [{k: torch.randn(s, generator=gen).to(device) for k, s in shapes.items()} for _ in range(3)]
  opt = optim.Adam(1e-2, weight_decay=0.1)
  st = opt.init(params, P)
  ref = {k: v.clone() for k, v in params.items()}
  m = {k: torch.zeros_like(v) for k, v in ref.items()}
  v2 = {k: torch.zeros_like(v) for k, v in ref.items()}
  b1p, b2p = torch.ones(P, device=device), torch.ones(P, device=device)
  opt.reset(st, torch.tensor([False, True, False], device=device))  # agent 1 restarts: no-op at t=0
  for g in grads:
    opt.step(params, g, st)
    b1p, b2p = b1p * 0.9, b2p * 0.999
    for k in ref:
      p, gk = ref[k], g[k]
      m[k].lerp_(gk, 0.1)
      v2[k].mul_(0.999).addcmul_(gk, gk, value=0.001)
      p.mul_(1.0 - 1e-2 * 0.1)
      denom = (v2[k].sqrt() / optim.per_member(torch.sqrt(1.0 - b2p), p)).add_(1e-8)
      p.sub_(optim.per_member(1e-2 / (1.0 - b1p), p) * m[k] / denom)
  for k in ref:
    torch.testing.assert_close(params[k], ref[k], rtol=0, atol=0)
  assert st.steps.tolist() == [3, 3, 3]
