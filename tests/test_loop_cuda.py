"""CUDA graphs and group streams change no number (skipped without CUDA).

Three levels (and the fused kernels' checks at the end):
- The learner alone, on fixed batches: a population update replayed as a CUDA graph, with each
  group on its own stream, equals the eager update. Graph replays launch the same kernels, so the
  match is expected to be exact; the tolerance allows only for cuBLAS picking another algorithm
  on another stream.
- The learner with `compile_update`, graphed with streams, against eager: equal to rounding.
- The whole loop, three ways (eager; graphs; graphs and streams) on cartpole-swingup, a task
  without contacts. On the GPU mujoco_warp's contact and constraint assembly uses atomics, so
  the physics of a task with contacts need not repeat bit for bit from run to run, and a few
  hundred steps of training amplify a last-bit difference; cartpole keeps the comparison about
  our graphs. Every hot part must have been captured (a failed capture falls back to eager and
  would hide here), and parameters and returns must agree.
"""

import functools

import numpy as np
import pytest
import torch
import warp as wp

from bitterwarp.trainer import config, graphs
from bitterwarp.trainer.loop import TrainConfig, Trainer
from bitterwarp.trainer.sac import Population

wp.init()
pytestmark = pytest.mark.skipif(not wp.is_cuda_available(), reason="needs CUDA")

CONFIGS = ("none+none+none", "cdq+ln+res", "top+sn+redo", "gpl+wd+none")


def _flat(pop):
  return [
    torch.cat([v.detach().reshape(-1) for v in (*st.actor.values(), *st.critic.values())]).cpu()
    for st in pop.states
  ]


def test_learner_graph_and_streams_match_eager():
  torch.backends.cuda.matmul.allow_tf32 = False
  D, A, B = 7, 3, 64
  sac = config.SACConfig(hidden=(64, 64), batch_size=B)
  gen = torch.Generator().manual_seed(0)
  batches = [
    {
      "obs": torch.randn(4, B, D, generator=gen),
      "action": torch.rand(4, B, A, generator=gen) * 2 - 1,
      "reward": torch.randn(4, B, generator=gen),
      "next_obs": torch.randn(4, B, D, generator=gen),
      "terminated": (torch.rand(4, B, generator=gen) < 0.1).float(),
    }
    for _ in range(3)
  ]
  out = []
  for graphed in (False, True):
    pop = Population([(config.parse(c, sac), [0, 1, 2, 3]) for c in CONFIGS], D, A, "cuda")
    static = [{k: v.cuda() for k, v in batches[0].items()} for _ in CONFIGS]
    streams = graphs.group_streams("cuda", len(CONFIGS)) if graphed else None
    fn = functools.partial(pop.update, static, streams)
    step = graphs.Graphed(fn, "cuda", enabled=graphed, name="update")
    for i in range(12):
      for b in static:
        for k, v in b.items():
          v.copy_(batches[i % 3][k])
      step()
    torch.cuda.synchronize()
    assert step.graph is not None or not graphed, step.error
    out.append(_flat(pop))
  for name, eager, graph in zip(CONFIGS, *out, strict=True):
    assert torch.isfinite(eager).all(), name
    np.testing.assert_allclose(graph.numpy(), eager.numpy(), rtol=1e-5, atol=1e-6, err_msg=name)


def test_compiled_update_graphed_with_streams_matches_eager():
  """`compile_update` on CUDA: the inductor-compiled update of a stacked group and a LayerNorm
  group, replayed as one CUDA graph with a stream per group, stays within rounding of eager."""
  torch.backends.cuda.matmul.allow_tf32 = False
  D, A, B = 7, 3, 64
  sac = config.SACConfig(hidden=(64, 64), batch_size=B)
  groups = [([(config.parse(c, sac), 2) for c in ("none+none+none", "cdq+wd+none")], [0, 1, 0, 1])]
  groups.append((config.parse("none+ln+none", sac), [0, 1]))
  gen = torch.Generator().manual_seed(1)
  batches = [
    [
      {
        "obs": torch.randn(n, B, D, generator=gen),
        "action": torch.rand(n, B, A, generator=gen) * 2 - 1,
        "reward": torch.randn(n, B, generator=gen),
        "next_obs": torch.randn(n, B, D, generator=gen),
        "terminated": (torch.rand(n, B, generator=gen) < 0.1).float(),
      }
      for n in (4, 2)
    ]
    for _ in range(3)
  ]
  out = []
  for compiled in (False, True):
    pop = Population(groups, D, A, "cuda", compile=compiled)
    static = [{k: v.cuda() for k, v in b.items()} for b in batches[0]]
    streams = graphs.group_streams("cuda", 2) if compiled else None
    fn = functools.partial(pop.update, static, streams)
    step = graphs.Graphed(fn, "cuda", enabled=compiled, name="update")
    for i in range(8):
      for dst, src in zip(static, batches[i % 3], strict=True):
        for k, v in dst.items():
          v.copy_(src[k])
      step()
    torch.cuda.synchronize()
    assert step.graph is not None or not compiled, step.error
    out.append(_flat(pop))
  for g, (eager, comp) in enumerate(zip(*out, strict=True)):
    assert torch.isfinite(eager).all(), g
    np.testing.assert_allclose(comp.numpy(), eager.numpy(), rtol=1e-4, atol=1e-5, err_msg=f"group {g}")


def _run(tmp_path, name, **kw):
  cfg = TrainConfig(
    task="cartpole-swingup",
    configs=CONFIGS,
    seeds=(0, 1),
    total_steps=400,
    random_steps=100,
    eval_interval=200,
    eval_episodes=2,
    overest_states=1,
    overest_rollouts=2,
    episode_len=120,
    replay_capacity=1000,
    hidden=(64, 64),
    batch_size=64,
    log_interval=100,
    checkpoint_interval=400,
    device="cuda",
    out_dir=str(tmp_path / name),
    progress=False,
    tensorboard=False,
    **kw,
  )
  t = Trainer(cfg, resume=False)
  t.run()
  graphed = {k: (g.graph is not None, g.error) for k, g in t._g.items()}
  return _flat(t.population), [r["return"] for r in t.rows], graphed


def test_loop_graphs_and_streams_match_eager(tmp_path):
  torch.backends.cuda.matmul.allow_tf32 = False
  eager, r_eager, _ = _run(tmp_path, "eager", cuda_graphs=False, concurrent=False)
  graph, r_graph, used = _run(tmp_path, "graph", cuda_graphs=True, concurrent=False)
  both, r_both, used2 = _run(tmp_path, "both", cuda_graphs=True, concurrent=True)
  for part in ("update", "act_train_policy", "store_train", "store_val"):
    assert used[part][0] and used2[part][0], (part, used[part], used2[part])
  for g, (a, b, c) in enumerate(zip(eager, graph, both, strict=True)):
    assert torch.isfinite(a).all(), g
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-5, atol=1e-6, err_msg=f"graphs, group {g}")
    np.testing.assert_allclose(c.numpy(), a.numpy(), rtol=1e-5, atol=1e-6, err_msg=f"streams, group {g}")
  np.testing.assert_allclose(r_graph, r_eager, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(r_both, r_eager, rtol=1e-4, atol=1e-4)


def test_tf32_matmuls_sets_the_switch_and_stays_close(tmp_path):
  """`tf32_matmuls` turns torch's TF32 switch on for the run; the run stays near strict float32."""
  torch.backends.cuda.matmul.allow_tf32 = False
  strict, r_strict, _ = _run(tmp_path, "strict")
  assert not torch.backends.cuda.matmul.allow_tf32
  tf32, r_tf32, _ = _run(tmp_path, "tf32", tf32_matmuls=True)
  assert torch.backends.cuda.matmul.allow_tf32
  torch.backends.cuda.matmul.allow_tf32 = False
  for g, (a, b) in enumerate(zip(strict, tf32, strict=True)):
    assert torch.isfinite(b).all(), g
    assert not torch.equal(a, b), f"group {g}: TF32 changed nothing"
    assert float((a - b).norm() / a.norm()) < 0.2, g  # 400 steps of training amplify rounding


@pytest.mark.parametrize("kw", [{"overlap_updates": True}, {"val_every": 2}])
def test_loop_branches_on_streams_match_one_stream(tmp_path, kw):
  """The iteration's stream branches change no number: the updates beside the training step
  (`overlap_updates`), and a validation World of its own beside both (val_every 2)."""
  torch.backends.cuda.matmul.allow_tf32 = False
  one, r_one, _ = _run(tmp_path, "one", concurrent=False, **kw)
  many, r_many, _ = _run(tmp_path, "many", concurrent=True, **kw)
  for g, (a, b) in enumerate(zip(one, many, strict=True)):
    assert torch.isfinite(a).all(), g
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-5, atol=1e-6, err_msg=f"group {g}")
  np.testing.assert_allclose(r_many, r_one, rtol=1e-4, atol=1e-4)


def test_fused_random_bits_equal_torch_ops():
  """The fused jiterator kernel draws exactly the bits of the torch-op hash, for every stream."""
  from bitterwarp.trainer import prng

  seeds = torch.tensor([0, 1, 7, 2**33 + 5, 2**40 - 1], device="cuda")
  counters = torch.tensor([0, 3, 2**32 + 9, 123456789, 2**45 + 1], device="cuda")
  for stream in prng.Stream:
    for n in (64, 1030):
      ref = prng.draw_bits(seeds, stream, counters, n, fused=False)
      got = prng.draw_bits(seeds, stream, counters, n, fused=True)
      assert torch.equal(got, ref), (stream, n)
  z = prng.normal(seeds, prng.Stream.ACT, counters, (256, 6))  # the default path, checked on use
  assert prng.fused_state("bits", "cuda:0") is True
  # The bits are the CPU's exactly; log/cos/sin of Box-Muller may differ in the last ulp between
  # the devices (2026-12-13, H100: torch.equal failed here).
  bits = prng.draw_bits(seeds, prng.Stream.ACT, counters, 64)
  assert torch.equal(bits.cpu(), prng.draw_bits(seeds.cpu(), prng.Stream.ACT, counters.cpu(), 64))
  z_cpu = prng.normal(seeds.cpu(), prng.Stream.ACT, counters.cpu(), (256, 6))
  np.testing.assert_allclose(z.cpu().numpy(), z_cpu.numpy(), rtol=1e-5, atol=1e-6)


def test_fused_replay_hash_equals_torch_ops():
  """The replay's fused index hash gives exactly the torch ops' bits, and sampling uses it."""
  from bitterwarp.trainer import prng
  from bitterwarp.trainer import replay as rp

  seeds = torch.tensor([0, 1, 7, 2**33 + 5, 2**40 - 1, -3], device="cuda")
  for counter in (0, 5, 2**32 + 9, 2**45 + 1):
    for n in (1, 256, 1030):
      ref = rp.hash_u32(seeds, counter, n, fused=False)
      got = rp.hash_u32(seeds, torch.tensor(counter, device="cuda"), n, fused=True)
      assert torch.equal(got, ref), (counter, n)
  r = rp.Replay(3, 2, 50, 4, 2, seeds=[0, 1, 2], device="cuda")
  rc = rp.Replay(3, 2, 50, 4, 2, seeds=[0, 1, 2], device="cpu")
  g = torch.Generator().manual_seed(0)
  for _ in range(30):
    tr = (torch.randn(6, 4, generator=g), torch.rand(6, 2, generator=g), torch.randn(6, generator=g))
    done = torch.rand(6, generator=g) < 0.1
    for buf, dev in ((r, "cuda"), (rc, "cpu")):
      o, a, rew = (x.to(dev) for x in tr)
      buf.add(o, a, rew, o + 1, done.to(dev), torch.zeros_like(done).to(dev))
  got, ref = r.sample(64), rc.sample(64)  # the default path, checked on use
  assert prng.fused_state("replay_hash", "cuda:0") is True
  assert torch.equal(got["index"].cpu(), ref["index"])
