"""The gymnasium vector front: spaces, reset(seed=), SAME_STEP autoreset with final_obs."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from bitterwarp.tasks.vector_env import VectorEnv


def test_vector_env_conventions():
  env = VectorEnv("cartpole-swingup", num_envs=3, seed=0, episode_len=4)
  assert isinstance(env, gym.vector.VectorEnv)
  assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
  assert env.observation_space.shape == (3, 5) and env.action_space.shape == (3, 1)
  obs0, info = env.reset(seed=5)
  assert isinstance(obs0, torch.Tensor) and obs0.shape == (3, 5)
  first = obs0.clone()
  for _t in range(4):
    obs, rew, term, trunc, info = env.step(np.full((3, 1), 0.1, dtype=np.float32))
    assert obs.shape == (3, 5) and rew.shape == (3,) and term.dtype == torch.bool
  assert trunc.all() and not term.any() and info["_final_obs"].all()
  assert not torch.equal(info["final_obs"], obs)
  # The same seed gives the same episodes.
  obs_again, _ = env.reset(seed=5)
  assert torch.equal(obs_again, first)
  other, _ = env.reset(seed=6)
  assert not torch.equal(other, first)
  env.close()


def test_vector_env_metaworld_action_space_and_success():
  """mw-reach: metaworld's 4-dim action box (not the 2 finger actuators) and info["success"]."""
  from bitterwarp.tasks import metaworld_ref

  n = 3
  env = VectorEnv("mw-reach", num_envs=n, seed=0)
  assert env.world.mjm.nu == 2
  assert env.single_action_space.shape == (4,) and env.action_space.shape == (n, 4)
  np.testing.assert_array_equal(env.single_action_space.low, -1.0)
  np.testing.assert_array_equal(env.single_action_space.high, 1.0)
  assert env.observation_space.shape == (n, 39)
  obs, _ = env.reset(seed=3)
  pol = metaworld_ref.policy("reach-v3")
  ever = torch.zeros(n, dtype=torch.bool)
  for _t in range(150):
    act = np.stack([metaworld_ref.scripted_action(pol, o) for o in obs.numpy().astype(np.float64)])
    obs, rew, term, trunc, info = env.step(act.astype(np.float32))
    s = info["success"]
    assert s.shape == (n,) and s.dtype == torch.float32
    assert torch.equal(s, env.world.torch.success)
    assert set(s.tolist()) <= {0.0, 1.0}
    # reach-v3: reward 10 exactly where |tcp - goal| <= 0.05, the success test.
    assert torch.equal(s > 0, rew == 10.0)
    ever |= s > 0
    if ever.all():
      break
  assert ever.all() and not term.any() and not trunc.any()  # metaworld's scripted reach succeeds
  # MetaWorld maps actions itself (mocap + fingers): a non-finite entry is still counted.
  assert env.world.stats()["nonfinite_actions"] == 0
  act = np.zeros((n, 4), np.float32)
  act[1, 3] = np.nan
  obs, *_ = env.step(act)
  assert torch.isfinite(obs).all() and env.world.torch.nonfinite_actions.tolist() == [0, 1, 0]
  env.close()


# -- arrays, copies, action shapes, gymnasium's wrappers ------------------------------------------

N, T = 3, 4  # envs; steps per episode (short, so the wrappers see episode ends)


def _env(**kw):
  return VectorEnv("cartpole-swingup", num_envs=N, seed=0, episode_len=T, **kw)


def _run(env, steps=2 * T + 1):
  """Steps with fixed actions; returns every step's 5-tuple."""
  env.reset(seed=1)
  rng = np.random.default_rng(0)
  return [env.step(rng.uniform(-1, 1, (N, 1)).astype(np.float32)) for _ in range(steps)]


def test_numpy_output_equals_torch_output():
  out_t, out_n = _run(_env()), _run(_env(array="numpy"))
  for (ot, rt, tt, ut, it), (on, rn, tn, un, in_) in zip(out_t, out_n, strict=True):
    assert isinstance(on, np.ndarray) and on.dtype == np.float32 and on.shape == (N, 5)
    assert rn.dtype == np.float32 and tn.dtype == np.bool_ and un.dtype == np.bool_
    np.testing.assert_array_equal(on, ot.numpy())
    np.testing.assert_array_equal(rn, rt.numpy())
    np.testing.assert_array_equal(tn, tt.numpy())
    np.testing.assert_array_equal(un, ut.numpy())
    for k in ("final_obs", "_final_obs", "bad", "success"):
      assert isinstance(in_[k], np.ndarray)
      np.testing.assert_array_equal(in_[k], it[k].numpy())
  with pytest.raises(ValueError, match="array must be one of"):
    _env(array="jax")
  with pytest.raises(ValueError, match="zero-copy NumPy output needs a CPU world"):
    _env(array="numpy", copy=False, device="cuda")  # refused before any world is built


@pytest.mark.parametrize("array", ["torch", "numpy"])
def test_observations_are_fresh_unless_zero_copy_is_asked_for(array):
  env = _env(array=array)
  obs0, _ = env.reset(seed=1)
  kept0 = obs0.copy() if array == "numpy" else obs0.clone()
  obs1, _, _, _, info1 = env.step(np.full((N, 1), 0.5, np.float32))
  kept1 = obs1.copy() if array == "numpy" else obs1.clone()
  obs2, *_ = env.step(np.full((N, 1), -0.5, np.float32))
  # Step t's arrays keep their values after step t + 1: (obs, next_obs) pairs are two arrays.
  assert not np.shares_memory(np.asarray(obs0), np.asarray(obs1))
  np.testing.assert_array_equal(np.asarray(obs0), np.asarray(kept0))
  np.testing.assert_array_equal(np.asarray(obs1), np.asarray(kept1))
  assert not np.array_equal(np.asarray(obs1), np.asarray(obs2))
  assert not np.shares_memory(np.asarray(info1["final_obs"]), np.asarray(env.world.torch.final_obs))
  # copy=False: the world's buffers themselves, overwritten by the next step.
  view = _env(array=array, copy=False)
  v0, _ = view.reset(seed=1)
  v1, *_ = view.step(np.full((N, 1), 0.5, np.float32))
  assert np.shares_memory(np.asarray(v0), np.asarray(v1))
  assert np.shares_memory(np.asarray(v1), view.world.torch.obs.numpy())


def test_wrong_action_shapes_are_refused_and_lists_are_taken():
  env, ref = _env(), _env()
  env.reset(seed=1)
  ref.reset(seed=1)
  for bad in (np.zeros(1, np.float32), torch.zeros(N), np.zeros((1, N), np.float32), [[0.0]] * (N + 1)):
    with pytest.raises(ValueError, match=r"actions must have shape \(num_envs, act_dim\) = \(3, 1\), got"):
      env.step(bad)
  with pytest.raises(ValueError, match=r"numeric array of shape \(3, 1\)"):
    env.step([[0.0], [0.0, 1.0], [0.0]])  # ragged
  assert (env.world.torch.steps == 0).all()  # nothing was stepped
  a = [[0.25], [-0.5], [1.0]]
  obs, *_ = env.step(a)
  obs_ref, *_ = ref.step(torch.tensor(a))
  assert torch.equal(obs, obs_ref)


def test_nonfinite_actions_are_counted():
  env = _env(array="numpy")
  env.reset(seed=1)
  obs, *_ = env.step(np.array([[np.nan], [0.0], [np.inf]], np.float32))
  assert np.isfinite(obs).all()
  assert env.world.stats()["nonfinite_actions"] == 2
  assert env.world.torch.nonfinite_actions.tolist() == [1, 0, 1]


def _stack(env):
  from gymnasium.wrappers import vector as vw

  env = vw.RecordEpisodeStatistics(env)
  env = vw.NormalizeReward(env, gamma=0.99)
  env = vw.ClipReward(env, -5.0, 5.0)
  env = vw.RescaleAction(env, -2.0, 2.0)
  return vw.ClipAction(env)  # outermost: it unbounds the action space it shows


def test_gymnasium_wrappers_on_numpy_output():
  """gymnasium's NumPy vector wrappers, stacked on `array="numpy"`; episode statistics are right."""
  from gymnasium.wrappers import vector as vw

  base = _env(array="numpy")
  env = vw.DictInfoToList(_stack(base))
  obs, infos = env.reset(seed=1)
  assert obs.shape == (N, 5) and infos == [{}] * N
  returns = np.zeros(N)
  ends = 0
  rng = np.random.default_rng(0)
  for t in range(2 * T):
    obs, rew, term, trunc, infos = env.step(rng.uniform(-2, 2, (N, 1)).astype(np.float32))
    assert isinstance(infos, list) and len(infos) == N
    assert rew.shape == (N,) and np.isfinite(rew).all()
    returns += base.world.torch.reward.numpy()  # the raw reward, before NormalizeReward
    if (t + 1) % T == 0:
      assert trunc.all()
      for i in range(N):
        assert infos[i]["episode"]["l"] == T
        np.testing.assert_allclose(infos[i]["episode"]["r"], returns[i], rtol=1e-5)
        assert infos[i]["final_obs"].shape == (5,)
      returns[:] = 0
      ends += 1
    else:
      assert not trunc.any() and all("episode" not in d for d in infos)
  assert ends == 2
  # gymnasium's observation wrappers refuse SAME_STEP environments (they would miss final_obs).
  with pytest.raises(ValueError, match="NEXT_STEP or DISABLED"):
    vw.NormalizeObservation(_env(array="numpy"))


def test_gymnasium_wrappers_on_torch_output():
  """On torch output: the array-agnostic wrappers directly, and the NumPy-only ones behind
  gymnasium's `ArrayConversion` (array_api_compat), which must equal the NumPy front."""
  from gymnasium.wrappers import vector as vw

  env, ref = vw.ClipAction(vw.RescaleAction(_env(), -2.0, 2.0)), _env()
  env.reset(seed=1)
  ref.reset(seed=1)
  obs, *_ = env.step(np.full((N, 1), 4.0, np.float32))  # clipped to 2, rescaled to 1
  assert isinstance(obs, torch.Tensor)
  assert torch.equal(obs, ref.step(np.ones((N, 1), np.float32))[0])
  converted = _stack(vw.ArrayConversion(_env(), env_xp=torch, target_xp=np))
  direct = _stack(_env(array="numpy"))
  for e in (converted, direct):
    e.reset(seed=1)
  rng = np.random.default_rng(0)
  for _t in range(2 * T):
    a = rng.uniform(-2, 2, (N, 1)).astype(np.float32)
    oc, rc, tc, uc, ic = converted.step(a)
    od, rd, td, ud, id_ = direct.step(a)
    assert isinstance(oc, np.ndarray)
    np.testing.assert_array_equal(oc, od)
    np.testing.assert_allclose(rc, rd, rtol=1e-6)
    np.testing.assert_array_equal(uc, ud)
    assert ("episode" in ic) == ("episode" in id_)
  np.testing.assert_allclose(ic["episode"]["r"], id_["episode"]["r"], rtol=1e-6)
