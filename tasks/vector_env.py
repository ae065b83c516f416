"""A gymnasium-compatible vector front over `kernels.World`, returning torch tensors or NumPy arrays.

    env = VectorEnv("hopper-hop", num_envs=1024, device="cuda")                  # torch tensors
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(actions)
    env = VectorEnv("hopper-hop", num_envs=16, array="numpy")                    # NumPy arrays

It follows `gymnasium.vector.VectorEnv`'s conventions in SAME_STEP autoreset mode (gymnasium
1.x): a finished sub-environment is reset inside the same `step`; the returned `obs` is the
new episode's first observation and `info["final_obs"]` holds the terminal one, valid where
`info["_final_obs"]` is True. Unlike gymnasium's NumPy object array, `final_obs` is one dense
(num_envs, obs_dim) array. `info["bad"]` marks worlds reset because their state blew up,
`info["success"]` is the task's success flag (MetaWorld; 0 on DMC).

Arrays. `array="torch"` (the default) returns tensors on the world's device; `array="numpy"`
returns NumPy arrays (float32 observations and rewards, bool flags), which gymnasium's own vector
wrappers need: `RecordEpisodeStatistics`, `NormalizeReward`, `DictInfoToList` and the other
NumPy-only wrappers fail on tensors; on torch output, gymnasium's `ArrayConversion(env,
env_xp=torch, target_xp=numpy)` (needs `array_api_compat`) gives them NumPy too. gymnasium's
observation wrappers (`NormalizeObservation`, `TransformObservation`, ...) refuse every SAME_STEP
environment. `tasks/sb3.py` adapts the NumPy front to Stable-Baselines3's `VecEnv`.

Copies. By default every `reset` and `step` returns fresh arrays: what a caller keeps from step t
(say `obs` for an `(obs, next_obs)` pair) is not changed by step t + 1. `copy=False` returns
zero-copy views of the world's buffers instead, on the world's device, which the next `step`
overwrites: clone what you keep. Zero-copy NumPy output needs a CPU world.

Actions: an array of shape (num_envs, act_dim) — a tensor (any device), a NumPy array or a nested
sequence. Any other shape is refused (one action is not broadcast to every env). A non-finite
entry is applied as 0 and counted in `env.world.stats()["nonfinite_actions"]`.
"""

from __future__ import annotations

from typing import Literal

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector.utils import batch_space

from bitterwarp import tasks
from bitterwarp.kernels import World

ARRAYS = ("torch", "numpy")


class VectorEnv(gym.vector.VectorEnv):
  """N worlds of one registered task as a gymnasium vector environment."""

  metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP, "render_modes": []}

  def __init__(
    self,
    task: str,
    num_envs: int,
    device: str = "cpu",
    seed: int = 0,
    array: Literal["torch", "numpy"] = "torch",
    copy: bool = True,
    **world_kwargs,
  ):
    """Args:
    task: registered task name (`bitterwarp.tasks.names()`).
    num_envs: number of worlds.
    device: Warp device ("cpu", "cuda", "cuda:k").
    seed: seed of the per-world random streams (reset(seed=...) changes it).
    array: "torch" (tensors on the world's device) or "numpy" (host arrays).
    copy: return fresh arrays from every reset and step (default); False: zero-copy views of
      the world's buffers, overwritten by the next step.
    **world_kwargs: passed to `kernels.World` (nconmax, njmax, sync_every, ...).
    """
    if array not in ARRAYS:
      raise ValueError(f"array must be one of {ARRAYS}, got {array!r}")
    if array == "numpy" and not copy and "cuda" in str(device):
      raise ValueError(f"zero-copy NumPy output needs a CPU world, not {device!r}: use copy=True")
    self.world = World(tasks.make(task), num_envs, device=device, seed=seed, **world_kwargs)
    spec = self.world.spec
    self.num_envs = num_envs
    self.array = array
    self.copy = bool(copy)
    self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
    lo_hi = self.world.action_range.numpy()  # ctrlrange, or the task's own (MetaWorld's mocap)
    self.single_action_space = gym.spaces.Box(lo_hi[:, 0], lo_hi[:, 1], dtype=np.float32)
    self.observation_space = batch_space(self.single_observation_space, num_envs)
    self.action_space = batch_space(self.single_action_space, num_envs)
    self.render_mode = None
    self.spec_ = spec

  def _out(self, t: torch.Tensor):
    """One of the world's buffers as this env returns it (`array`, `copy`)."""
    if self.array == "numpy":
      host = t.cpu()  # a fresh copy from a CUDA world, the buffer itself from a CPU one
      return host.numpy().copy() if self.copy and host.data_ptr() == t.data_ptr() else host.numpy()
    return t.clone() if self.copy else t

  def _actions(self, actions) -> torch.Tensor:
    """`actions` as a float32 tensor on the world's device; one-line errors for the wrong shape."""
    want = self.action_space.shape
    if not isinstance(actions, torch.Tensor):
      try:
        actions = torch.as_tensor(np.asarray(actions, dtype=np.float32))
      except (TypeError, ValueError) as e:
        raise ValueError(
          f"actions must be a numeric array of shape {want}, got {type(actions).__name__}: {e}"
        ) from None
    if tuple(actions.shape) != want:
      raise ValueError(f"actions must have shape (num_envs, act_dim) = {want}, got {tuple(actions.shape)}")
    return actions.to(self.world.torch.actions.device, torch.float32)

  def reset(self, *, seed: int | None = None, options: dict | None = None):
    """Starts episode 0 in every world; the same seed gives the same episodes."""
    self.world.reset(seed=seed)
    return self._out(self.world.torch.obs), {}

  def step(self, actions):
    """Steps every world with `actions` (num_envs, act_dim); returns gymnasium's 5-tuple."""
    self.world.step(self._actions(actions))
    t = self.world.torch
    info = {
      "final_obs": self._out(t.final_obs),
      "_final_obs": self._out(t.done),
      "bad": self._out(t.bad),
      "success": self._out(t.success),
    }
    return self._out(t.obs), self._out(t.reward), self._out(t.terminated), self._out(t.truncated), info

  def close_extras(self, **kwargs):
    self.world = None
