"""A third-party trainer on the vector env: Stable-Baselines3's SAC through gymnasium's wrappers.

`VectorEnv(array="numpy")` under gymnasium's RecordEpisodeStatistics, NormalizeReward and
RescaleAction, adapted to SB3's `VecEnv` by `tasks.sb3.SB3VecEnv`, trains SB3's SAC for a few
hundred steps. Checked: SB3 logs the episodes gymnasium recorded, and its replay holds the true
terminal observations with time-limit ends flagged as timeouts (bootstrapped), not terminals.
"""

import numpy as np
import pytest
import torch

sb3 = pytest.importorskip("stable_baselines3")

from gymnasium.wrappers import vector as vw  # noqa: E402

from bitterwarp.tasks.sb3 import SB3VecEnv  # noqa: E402
from bitterwarp.tasks.vector_env import VectorEnv  # noqa: E402

N, T, STEPS = 4, 50, 150  # envs, episode length, vector steps (N * STEPS SB3 timesteps)


def _stack(base):
  env = vw.RecordEpisodeStatistics(base)  # inside NormalizeReward: it records the raw returns
  env = vw.NormalizeReward(env, gamma=0.99)
  return SB3VecEnv(vw.RescaleAction(env, -1.0, 1.0))


def test_sb3_sac_trains_on_the_wrapped_vector_env():
  torch.manual_seed(0)
  base = VectorEnv("cartpole-swingup", num_envs=N, seed=0, episode_len=T, array="numpy")
  venv = _stack(base)
  assert venv.num_envs == N and venv.observation_space.shape == (5,) and venv.action_space.shape == (1,)
  model = sb3.SAC(
    "MlpPolicy", venv, learning_starts=2 * T, batch_size=64, buffer_size=10_000,
    policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu",
  )  # fmt: skip
  actor0 = [p.detach().clone() for p in model.actor.parameters()]
  model.learn(total_timesteps=N * STEPS)
  assert model.num_timesteps == N * STEPS
  assert model._n_updates > 0
  assert any(not torch.equal(a, p) for a, p in zip(actor0, model.actor.parameters(), strict=True))
  assert all(torch.isfinite(p).all() for p in model.policy.parameters())
  # SB3 saw every episode gymnasium recorded: N envs x (STEPS // T) episodes of T steps each.
  eps = list(model.ep_info_buffer)
  assert len(eps) == N * (STEPS // T) and all(e["l"] == T for e in eps)
  assert all(np.isfinite(e["r"]) for e in eps)
  # The replay: transitions in env order, step by step. A time-limit end is a timeout (SB3
  # bootstraps from it) whose next observation is the terminal one, not the reset one.
  rb = model.replay_buffer
  obs, nxt = rb.observations[:STEPS], rb.next_observations[:STEPS]  # [STEPS, N, 5]
  ends = np.arange(T - 1, STEPS, T)
  assert (rb.dones[ends] == 1).all() and (rb.timeouts[ends] == 1).all()
  assert rb.dones[:STEPS].sum() == len(ends) * N
  mid = np.setdiff1d(np.arange(STEPS - 1), ends)
  np.testing.assert_array_equal(nxt[mid], obs[mid + 1])  # fresh arrays: obs t+1 is not obs t
  assert not np.array_equal(obs[mid], obs[mid + 1])
  assert not np.array_equal(nxt[ends[:-1]], obs[ends[:-1] + 1])  # terminal obs != the reset obs
  venv.close()


def test_sb3_adapter_refuses_torch_output():
  venv = SB3VecEnv(VectorEnv("cartpole-swingup", num_envs=2, seed=0))
  with pytest.raises(TypeError, match="array='numpy'"):
    venv.reset()
