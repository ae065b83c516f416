"""The CUDA-graph loop equals the eager loop on the GPU (skipped without CUDA).

Same run three ways on CUDA: eager and sequential groups, graphs with sequential groups, graphs
with each group on its own stream. Every agent's parameters and the logged returns must agree.
Graph replays launch the same kernels as the eager calls, so the match is expected to be exact;
the tolerance only allows for cuBLAS picking another algorithm for a different stream.
"""

import numpy as np
import pytest
import torch
import warp as wp

from bitterwarp.trainer.loop import TrainConfig, Trainer

wp.init()
pytestmark = pytest.mark.skipif(not wp.is_cuda_available(), reason="needs CUDA")


def _run(tmp_path, name, **kw):
  cfg = TrainConfig(
    task="hopper-hop",
    configs=("none+none+none", "cdq+ln+res", "top+sn+redo"),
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
  params = [
    torch.cat([v.detach().reshape(-1) for v in (*st.actor.values(), *st.critic.values())]).cpu()
    for st in t.population.states
  ]
  graphs_used = {k: g.graph is not None for k, g in t._g.items()}
  return params, [r["return"] for r in t.rows], graphs_used


def test_graphs_and_streams_match_eager(tmp_path):
  torch.backends.cuda.matmul.allow_tf32 = False
  eager, r_eager, _ = _run(tmp_path, "eager", cuda_graphs=False, concurrent_groups=False)
  graph, r_graph, used = _run(tmp_path, "graph", cuda_graphs=True, concurrent_groups=False)
  both, r_both, used2 = _run(tmp_path, "both", cuda_graphs=True, concurrent_groups=True)
  assert used["update"] and used["act_train_policy"] and used["store_train_policy"], used
  assert used2["update"], used2
  for a, b, c in zip(eager, graph, both, strict=True):
    assert torch.isfinite(a).all()
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(c.numpy(), a.numpy(), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(r_graph, r_eager, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(r_both, r_eager, rtol=1e-4, atol=1e-4)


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
  assert prng._fused_ok.get("cuda:0") is True
  assert torch.equal(z.cpu(), prng.normal(seeds.cpu(), prng.Stream.ACT, counters.cpu(), (256, 6)))
