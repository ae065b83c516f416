"""The population replay: next_obs across episode ends, wrap-around, independence, memory plan."""

import numpy as np
import pytest
import torch

from bitterwarp.trainer import replay as rp

OBS_DIM, ACT_DIM = 6, 4


class FakeWorlds:
  """Auto-resetting worlds whose observations name themselves: [agent, world, episode, t, final, 0].

  Episode lengths are drawn per (agent, world) from that pair's own generator, so agent p's data
  are the same in any population. Like `World`, after a finished step `obs` is the new episode's
  first observation and `final_obs` the true next one (flag `final` = 1).
  """

  def __init__(self, agents, nenv, max_len=5, seed=0):
    self.agents, self.nenv, self.max_len = list(agents), nenv, max_len
    self.gens = [np.random.default_rng([seed, a, e]) for a in self.agents for e in range(nenv)]
    n = len(self.gens)
    self.ep = np.zeros(n, dtype=np.int64)
    self.t = np.zeros(n, dtype=np.int64)
    self.length = np.array([self._draw_len(g) for g in self.gens])
    self.term = np.array([g.random() < 0.5 for g in self.gens])
    self.ids = np.array([(a, e) for a in self.agents for e in range(nenv)], dtype=np.int64)

  def _draw_len(self, g):
    return int(g.integers(1, self.max_len + 1))

  def obs(self, final=False):
    o = np.zeros((len(self.gens), OBS_DIM), dtype=np.float32)
    o[:, :2] = self.ids
    o[:, 2] = self.ep
    o[:, 3] = self.t
    o[:, 4] = float(final)
    return o

  def step(self):
    """One step of every world: returns the add() arguments and the ground-truth labels."""
    obs = self.obs()
    action = obs[:, :4].copy()
    reward = (self.ep * 100 + self.t).astype(np.float32) + 0.5
    self.t += 1
    done = self.t >= self.length
    terminated = done & self.term
    truncated = done & ~self.term
    final = self.obs(final=True)
    for i in np.flatnonzero(done):
      g = self.gens[i]
      self.ep[i] += 1
      self.t[i] = 0
      self.length[i] = self._draw_len(g)
      self.term[i] = g.random() < 0.5
    nxt = np.where(done[:, None], final, self.obs())
    return [torch.from_numpy(x) for x in (obs, action, reward, nxt, terminated, truncated)]


def _check_batch(batch, npop, nenv, agents=None):
  """Every sampled transition carries its own action/reward and its true next observation."""
  obs, nxt = batch["obs"].cpu().numpy(), batch["next_obs"].cpu().numpy()
  agents = np.arange(npop) if agents is None else np.asarray(agents)
  np.testing.assert_array_equal(obs[..., 0], np.broadcast_to(agents[:, None], obs.shape[:2]))
  assert obs[..., 1].min() >= 0 and obs[..., 1].max() < nenv
  np.testing.assert_array_equal(obs[..., 4], 0.0)  # a final observation never starts a transition
  np.testing.assert_array_equal(batch["action"].cpu().numpy(), obs[..., :4])
  np.testing.assert_array_equal(batch["reward"].cpu().numpy(), obs[..., 2] * 100 + obs[..., 3] + 0.5)
  # next_obs: the same (agent, world, episode), one step later; at an episode end the final obs.
  np.testing.assert_array_equal(nxt[..., :3], obs[..., :3])
  np.testing.assert_array_equal(nxt[..., 3], obs[..., 3] + 1)
  term = batch["terminated"].cpu().numpy()
  assert not np.any(term & (nxt[..., 4] == 0)), "terminated transitions end an episode"


def _make(npop, nenv, capacity, device, seeds=None, **kw):
  seeds = list(range(100, 100 + npop)) if seeds is None else seeds
  return rp.Replay(npop, nenv, capacity, OBS_DIM, ACT_DIM, seeds, device=device, **kw)


@pytest.mark.parametrize("npop,nenv,capacity", [(1, 1, 64), (3, 2, 50), (2, 4, 400)])
def test_next_obs_across_episode_ends(device, npop, nenv, capacity):
  worlds = FakeWorlds(range(npop), nenv, max_len=4)
  buf = _make(npop, nenv, capacity, device)
  seen_final, seen_term, seen_trunc = 0, 0, 0
  for step in range(3 * capacity // nenv):  # wraps the ring a few times
    args = worlds.step()
    buf.add(*[a.to(device) for a in args])
    batch = buf.sample(64)
    _check_batch(batch, npop, nenv)
    final = batch["next_obs"][..., 4] == 1
    seen_final += int(final.sum())
    seen_term += int(batch["terminated"].sum())
    seen_trunc += int((final & ~batch["terminated"]).sum())
    if step == 0:
      # One step in: the only transition of each world, already sampleable.
      np.testing.assert_array_equal(buf.num_transitions().cpu().numpy(), np.full(npop, nenv))
  assert seen_final > 0 and seen_term > 0 and seen_trunc > 0


def _reference_retained(history, nenv, sub):
  """Transitions still stored per (agent, world): the ring's rule written as a list of entries.

  Each world appends a transition entry per step and a final-observation entry per episode end;
  the ring keeps the last `sub` entries, or `sub - 1` plus the pending next observation when the
  last step did not end an episode.
  """
  retained = {}
  for (a, e), steps in history.items():
    entries = []
    for obs_id, done in steps:
      entries.append(("t", obs_id))
      if done:
        entries.append(("f", obs_id))
    keep = sub if steps[-1][1] else sub - 1
    retained[(a, e)] = {i for kind, i in entries[-keep:] if kind == "t"}
  return retained


@pytest.mark.parametrize("nenv", [1, 3])
def test_ring_wraparound_keeps_exactly_the_latest(device, nenv):
  npop, sub = 2, 9
  worlds = FakeWorlds(range(npop), nenv, max_len=3, seed=1)
  buf = _make(npop, nenv, sub * nenv, device)
  history = {(a, e): [] for a in range(npop) for e in range(nenv)}
  for _ in range(40):
    args = worlds.step()
    buf.add(*[x.to(device) for x in args])
    obs, term, trunc = args[0], args[4], args[5]
    for i, (a, e) in enumerate(worlds.ids):
      history[(a, e)].append((tuple(obs[i, 2:4].tolist()), bool(term[i] or trunc[i])))
  expected = _reference_retained(history, nenv, sub)
  counts = {}
  for _ in range(200):
    batch = buf.sample(256)
    _check_batch(batch, npop, nenv)
    o = batch["obs"].cpu().numpy().reshape(-1, OBS_DIM)
    for row in o:
      key = (int(row[0]), int(row[1]), (float(row[2]), float(row[3])))
      counts[key] = counts.get(key, 0) + 1
  for a in range(npop):
    want = set().union(*[{(e, i) for i in expected[(a, e)]} for e in range(nenv)])
    got_keys = {(k[1], k[2]) for k in counts if k[0] == a}
    assert got_keys == want
    assert int(buf.num_transitions()[a]) == len(want)
    # Uniform over the agent's transitions: every count near the mean (200 x 256 draws).
    c = np.array([v for k, v in counts.items() if k[0] == a])
    assert c.sum() == 200 * 256
    np.testing.assert_allclose(c / c.mean(), 1.0, atol=0.25)


def test_agent_samples_do_not_depend_on_population(device):
  nenv, capacity, steps = 2, 40, 70
  seeds = [11, 22, 33, 44]
  big = _make(4, nenv, capacity, device, seeds=seeds)
  small = _make(1, nenv, capacity, device, seeds=[seeds[2]])
  w_big = FakeWorlds(range(4), nenv, seed=3)
  w_small = FakeWorlds([2], nenv, seed=3)
  for step in range(steps):
    buf_args = [a.to(device) for a in w_big.step()]
    big.add(*buf_args)
    small.add(*[a.to(device) for a in w_small.step()])
    if step % 7 == 0:
      b, s = big.sample(32), small.sample(32)  # the internal counters advance together
      for key in b:
        assert torch.equal(b[key][2:3], s[key]), key
      _check_batch(s, 1, nenv, agents=[2])
  # An explicit counter gives the same batch again, and another counter a different one.
  b1, b2, b3 = big.sample(16, counter=5), big.sample(16, counter=5), big.sample(16, counter=6)
  assert torch.equal(b1["index"], b2["index"]) and not torch.equal(b1["index"], b3["index"])


def test_hash_rng_is_keyed_per_agent():
  seeds = torch.tensor([0, 1, 2**40 + 1, -7])
  u = rp.hash_u32(seeds, 3, 1000)
  assert u.shape == (4, 1000) and int(u.min()) >= 0 and int(u.max()) < 2**32
  np.testing.assert_array_equal(rp.hash_u32(seeds[2:3], 3, 1000).numpy(), u[2:3].numpy())
  assert not torch.equal(u[0], u[1]) and not torch.equal(u, rp.hash_u32(seeds, 4, 1000))
  # Roughly uniform: the mean of u / 2^32 is 1/2 within a few standard errors.
  x = u.double() / 2**32
  np.testing.assert_allclose(x.mean(dim=1).numpy(), 0.5, atol=4 * (1 / 12 / 1000) ** 0.5)
  v = rp.uniform_below(u, torch.tensor(7))
  assert int(v.min()) == 0 and int(v.max()) == 6


def test_memory_plan():
  # Dog: 223-dim obs, 38-dim action; ~1 GB per agent for 1M fp32 transitions.
  assert rp.bytes_per_transition(223, 38) == 223 * 4 + 38 * 4 + 4 + 1
  assert rp.bytes_per_transition(223, 38, torch.bfloat16) == 223 * 2 + 38 * 4 + 4 + 1
  per_agent = 1_000_000 * rp.bytes_per_transition(223, 38)
  assert rp.max_agents(1_000_000, 223, 38, 80 * 10**9) == 80 * 10**9 // per_agent
  free = 10 * per_agent + per_agent // 2  # with 10% reserved, 9 agents fit
  with pytest.raises(rp.ReplayMemoryError, match=r"largest population that fits is P=9\b"):
    rp.Replay(12, 1, 1_000_000, 223, 38, list(range(12)), free_bytes=free)
  with pytest.raises(rp.ReplayMemoryError, match="bfloat16"):
    rp.Replay(12, 1, 1_000_000, 223, 38, list(range(12)), free_bytes=free)
  small = rp.Replay(2, 1, 1000, 223, 38, [0, 1], free_bytes=free)
  assert "1049 B per agent per transition" in small.describe()


def test_bf16_observations_round_trip(device):
  gen = torch.Generator().manual_seed(7)
  npop, nenv, n = 2, 3, 30
  buf = _make(npop, nenv, n * nenv + 3 * nenv, device, obs_dtype=torch.bfloat16)
  ref = _make(npop, nenv, n * nenv + 3 * nenv, device)
  for _ in range(n):
    o = torch.randn(npop * nenv, OBS_DIM, generator=gen) * 10
    nx = torch.randn(npop * nenv, OBS_DIM, generator=gen) * 10
    a = torch.rand(npop * nenv, ACT_DIM, generator=gen)
    r = torch.randn(npop * nenv, generator=gen)
    d = torch.rand(npop * nenv, generator=gen) < 0.2
    args = [x.to(device) for x in (o, a, r, nx, d, torch.zeros_like(d))]
    buf.add(*args)
    ref.add(*args)
  b, f = buf.sample(128, counter=1), ref.sample(128, counter=1)
  assert b["obs"].dtype == torch.float32 and buf.obs.dtype == torch.bfloat16
  assert torch.equal(b["index"], f["index"]) and torch.equal(b["action"], f["action"])
  for key in ("obs", "next_obs"):  # bf16 keeps 8 significant bits: relative error <= 2^-9
    np.testing.assert_allclose(b[key].cpu().numpy(), f[key].cpu().numpy(), rtol=2**-8, atol=0)
  assert not torch.equal(b["obs"], f["obs"])


def test_state_dict_round_trip(device):
  worlds = FakeWorlds(range(2), 2, seed=5)
  buf = _make(2, 2, 30, device)
  for _ in range(25):
    buf.add(*[a.to(device) for a in worlds.step()])
  buf.sample(8)
  state = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in buf.state_dict().items()}
  other = _make(2, 2, 30, device)
  other.load_state_dict(state)
  a, b = buf.sample(64), other.sample(64)
  for key in a:
    assert torch.equal(a[key], b[key]), key
  with pytest.raises(ValueError, match="layout differs"):
    _make(2, 2, 32, device).load_state_dict(state)


def test_sample_before_add_raises(device):
  with pytest.raises(RuntimeError, match="before any add"):
    _make(1, 1, 8, device).sample(4)


@pytest.mark.parametrize("npop,nenv,capacity", [(1, 1, 24), (3, 2, 30)])
def test_snapshot_sample_reads_nothing_the_next_add_writes(device, npop, nenv, capacity):
  """A snapshot sample is the same whether the next add ran before it or not (so the two may run
  at once), never picks the slots that add writes, and is a plain sample until k + 1 wraps."""
  worlds = FakeWorlds(range(npop), nenv, max_len=4)
  buf = _make(npop, nenv, capacity, device)
  c = buf.sub_capacity
  wrapped = False
  for step in range(4 * capacity // nenv):  # wraps the ring a few times
    buf.add(*[a.to(device) for a in worlds.step()])
    wrapped |= bool((buf.head + 2 > c).any())  # k + 1 reaches a slot that holds a transition
    buf.snapshot()
    counter = 1000 + step
    before = buf.sample(64, counter=counter, snapshot=True)
    if not wrapped:
      plain = buf.sample(64, counter=counter)
      for k in before:
        assert torch.equal(before[k], plain[k]), k
    k_next = (buf.head % c).cpu().numpy()  # (P, E): where the next add writes (k and k + 1)
    idx = before["index"].cpu().numpy()
    world, offset = idx // c, idx % c
    k_of = np.take_along_axis(k_next, world, axis=1)
    assert not np.any(offset == k_of) and not np.any(offset == (k_of + 1) % c)
    buf.add(*[a.to(device) for a in worlds.step()])  # the next add, then the same draw
    after = buf.sample(64, counter=counter, snapshot=True)
    for k in before:
      assert torch.equal(before[k], after[k]), k
    _check_batch(before, npop, nenv)
  assert wrapped
