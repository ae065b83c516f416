"""`World.set_states`: a physical state given as arrays, evaluated with bitterwarp's own physics.

Against the references on the same states: dm_control's observation and reward after
`mj_forward` at the state (quadruped-run: contacts and force sensors; humanoid-run: a reward with
a control term), and metaworld's observation, reward and success at the state with its episode
quantities (mw-push: the reward reads the object's start). Arrays of the wrong shape, states of
another model and unknown task buffers raise, naming what was expected.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from test_parity_states import STATE_KEYS, load_states

import mw_parity
import parity
from bitterwarp import tasks
from bitterwarp.kernels import World
from bitterwarp.tasks import metaworld_ref

N_DMC = 12


def _dm_reference(task, s: dict, n: int) -> tuple[np.ndarray, np.ndarray]:
  env = task.env
  env.reset()
  physics = env.physics
  obs, rew = [], []
  for i in range(n):
    d = physics.data.ptr
    for k in STATE_KEYS:
      getattr(d, k)[:] = s[k][i]
    d.time = float(s["time"][i])
    mujoco.mj_forward(physics.model.ptr, d)
    obs.append(parity.flat_obs(env._task.get_observation(physics)))
    rew.append(float(env._task.get_reward(physics)))
  return np.stack(obs), np.array(rew)


@pytest.mark.parametrize("name", ["quadruped-run", "humanoid-run"])
def test_dmc_state_arrays_give_dm_control_obs_and_reward(name):
  task = tasks.make(name)
  s = {k: v[:N_DMC] for k, v in load_states(name).items() if v.ndim}
  ref_obs, ref_rew = _dm_reference(task, s, N_DMC)
  world = World(task, N_DMC, device="cpu", seed=0, capture=False)
  world.set_states(s["qpos"], s["qvel"], s["act"], s["ctrl"], s["time"])
  got_obs = world.torch.obs.numpy().astype(np.float64)
  errs = parity.group_errors(task.spec, ref_obs, got_obs)
  for g in task.spec.obs_groups:
    tol = parity.KIN_TOL if g.kind == "kinematic" else parity.FORCE_TOL
    assert errs[g.name].max() <= tol, f"{name} {g.name}: err {errs[g.name].max():.2e}"
  np.testing.assert_allclose(
    world.torch.reward.numpy(), ref_rew, atol=1e-4 * max(np.abs(ref_rew).max(), 1e-6)
  )
  assert (world.torch.steps.numpy() == 0).all()
  # The worlds continue from the states: one step runs and stays finite.
  world.random_actions()
  world.step()
  assert np.isfinite(world.torch.obs.numpy()).all()


def test_metaworld_state_arrays_with_episode_buffers():
  task = tasks.make("mw-push")
  env = metaworld_ref.make_env("push-v3", seed=0)
  states = mw_parity.collect_states(
    metaworld_ref.make_env("push-v3", seed=1), metaworld_ref.policy("push-v3"), 24, seed=3
  )
  rng = np.random.default_rng(0)
  actions = rng.uniform(-1.0, 1.0, size=(len(states), 4))
  ref_o, ref_r, ref_s = [], [], []
  for s, a in zip(states, actions, strict=True):
    mw_parity.ref_load(env, s)
    o = mw_parity.ref_obs(env)
    r, info = env.evaluate_state(o, a)
    ref_o.append(o)
    ref_r.append(float(r))
    ref_s.append(float(info["success"]))
  ref_o, ref_r, ref_s = np.stack(ref_o), np.array(ref_r), np.array(ref_s)
  world = World(task, len(states), device="cpu", seed=0, capture=False)
  world.set_states(
    np.stack([s.data.qpos for s in states]),
    np.stack([s.data.qvel for s in states]),
    ctrl=np.stack([s.data.ctrl for s in states]),
    time=np.array([s.data.time for s in states]),
    actions=actions,
    mocap_pos=np.stack([s.data.mocap_pos for s in states]),
    mocap_quat=np.stack([s.data.mocap_quat for s in states]),
    qacc_warmstart=np.stack([s.data.qacc_warmstart for s in states]),
    task_state={
      "mw_goal": np.stack([s.episode["_target_pos"] for s in states]),
      "mw_obj_init": np.stack([s.episode["obj_init_pos"] for s in states]),
      "mw_prev_frame": np.stack([s.prev_frame for s in states]),
    },
  )
  got_o = mw_parity.align_quat_signs(ref_o, world.torch.obs.numpy().astype(np.float64), tie=mw_parity.TIE)
  errs = parity.group_errors(task.spec, ref_o, got_o)
  for k, v in errs.items():
    assert v.max() <= mw_parity.TOL, f"mw-push {k}: err {v.max():.2e}"
  rew = world.torch.reward.numpy().astype(np.float64)
  assert np.abs(rew - ref_r).max() <= mw_parity.TOL * max(np.abs(ref_r).max(), 1e-6)
  np.testing.assert_array_equal(world.torch.success.numpy(), ref_s)


def test_wrong_shapes_and_other_models_raise():
  task = tasks.make("cartpole-swingup")
  world = World(task, 2, device="cpu", seed=0, capture=False)
  nq, nv = world.mjm.nq, world.mjm.nv
  with pytest.raises(ValueError, match=rf"qpos has shape \(2, {nq + 1}\), expected \(2, {nq}\).*nq={nq}"):
    world.set_states(np.zeros((2, nq + 1)), np.zeros((2, nv)))
  with pytest.raises(ValueError, match=rf"qvel has shape \(3, {nv}\), expected \(2, {nv}\)"):
    world.set_states(np.zeros((2, nq)), np.zeros((3, nv)))
  with pytest.raises(ValueError, match=r"time has shape \(1,\), expected \(2,\)"):
    world.set_states(np.zeros((2, nq)), np.zeros((2, nv)), time=np.zeros(1))
  with pytest.raises(ValueError, match="no per-world buffer 'mw_goal'"):
    world.set_states(np.zeros((2, nq)), np.zeros((2, nv)), task_state={"mw_goal": np.zeros((2, 3))})
  other = tasks.make("hopper-hop").mj_model()
  with pytest.raises(ValueError, match=rf"datas\[0\]\.qpos has {other.nq} entries.*expects {nq}.*nq={nq}"):
    world.load_mujoco_states([mujoco.MjData(other), mujoco.MjData(other)])
