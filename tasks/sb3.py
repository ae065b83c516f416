"""Stable-Baselines3 adapter: any NumPy gymnasium vector env in SAME_STEP autoreset as an SB3 `VecEnv`.

    from stable_baselines3 import SAC
    from gymnasium.wrappers import vector as vw
    from bitterwarp.tasks.sb3 import SB3VecEnv
    from bitterwarp.tasks.vector_env import VectorEnv

    env = vw.RecordEpisodeStatistics(VectorEnv("cartpole-swingup", num_envs=4, array="numpy"))
    model = SAC("MlpPolicy", SB3VecEnv(env), seed=0).learn(10_000)

SB3's conventions are mapped from gymnasium's: `dones = terminated | truncated`; a finished env's
`infos[i]["terminal_observation"]` is `info["final_obs"][i]` (its obs is already the new episode's
first, as SB3 expects), and `infos[i]["TimeLimit.truncated"]` is `truncated and not terminated`,
so SB3's off-policy algorithms bootstrap from time-limit ends. Where the stack has gymnasium's
`RecordEpisodeStatistics`, a finished env's `infos[i]["episode"]` carries its return, length and
time ({"r", "l", "t"}, the Monitor format SB3 logs as `rollout/ep_rew_mean`).

`stable-baselines3` is an optional dependency (the `dev` extra); importing this module needs it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv


class SB3VecEnv(VecEnv):
  """A gymnasium vector env (NumPy arrays, SAME_STEP autoreset) as a Stable-Baselines3 `VecEnv`.

  Args:
    env: the gymnasium vector env, e.g. `VectorEnv(..., array="numpy")` under gymnasium wrappers.
  """

  def __init__(self, env: gym.vector.VectorEnv):
    mode = env.metadata.get("autoreset_mode")
    if mode != gym.vector.AutoresetMode.SAME_STEP:
      raise ValueError(f"SB3VecEnv needs a SAME_STEP autoreset vector env, got {mode}")
    self.env = env
    self._actions = None
    super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)

  def reset(self) -> np.ndarray:
    seed = self._seeds[0]  # one seed for the batch (`VecEnv.seed` gives seed + i to env i)
    obs, info = self.env.reset(seed=seed)
    self._reset_seeds()
    self._reset_options()
    self.reset_infos = [{} for _ in range(self.num_envs)]
    return _numpy(obs, "observations")

  def step_async(self, actions: np.ndarray) -> None:
    self._actions = actions

  def step_wait(self):
    obs, reward, terminated, truncated, info = self.env.step(self._actions)
    obs = _numpy(obs, "observations")
    terminated = _numpy(terminated, "terminated").astype(bool)
    truncated = _numpy(truncated, "truncated").astype(bool)
    dones = terminated | truncated
    final_obs = _numpy(info["final_obs"], "info['final_obs']")
    episode = info.get("episode")
    has_episode = info.get("_episode", np.zeros(self.num_envs, dtype=bool))
    infos: list[dict[str, Any]] = []
    for i in range(self.num_envs):
      d: dict[str, Any] = {"TimeLimit.truncated": bool(truncated[i] and not terminated[i])}
      if dones[i]:
        d["terminal_observation"] = final_obs[i].copy()
      if episode is not None and has_episode[i]:
        d["episode"] = {k: float(np.asarray(v)[i]) for k, v in episode.items()}
        d["episode"]["l"] = int(d["episode"]["l"])
      infos.append(d)
    return obs, _numpy(reward, "rewards").astype(np.float32), dones, infos

  def close(self) -> None:
    self.env.close()

  # SB3's per-env attribute access: the vector env is one object, so every index answers alike.
  def get_attr(self, attr_name: str, indices=None) -> list[Any]:
    return [getattr(self.env, attr_name) for _ in self._get_indices(indices)]

  def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
    setattr(self.env, attr_name, value)

  def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
    out = getattr(self.env, method_name)(*method_args, **method_kwargs)  # once: one object
    return [out for _ in self._get_indices(indices)]

  def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices=None) -> list[bool]:
    return [False for _ in self._get_indices(indices)]


def _numpy(x, what: str) -> np.ndarray:
  if not isinstance(x, np.ndarray):
    raise TypeError(f"SB3VecEnv needs NumPy {what}, got {type(x).__name__}: build the env with array='numpy'")
  return x
