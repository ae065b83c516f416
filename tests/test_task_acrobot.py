"""acrobot-swingup against dm_control's acrobot.swingup on the same states."""

import numpy as np
import pytest
import torch

import parity
import rollout_refs
from bitterwarp import tasks
from bitterwarp.kernels.world import World

NAME = "acrobot-swingup"


@pytest.fixture(scope="module")
def task():
  return tasks.make(NAME)


def _perturb(rng, physics):
  # Off the start distribution: fast spins, or near the upright target (where the reward lives).
  if rng.random() < 0.5:
    physics.data.qvel[:] += rng.normal(0.0, 10.0, physics.model.nv)
  else:
    physics.data.qpos[:] = rng.normal(0.0, 0.2, physics.model.nq)
    physics.data.qvel[:] = rng.normal(0.0, 1.0, physics.model.nv)


def test_reset_observation(task):
  env = task.env
  states = []
  for _ in range(40):
    env.reset()
    states.append(parity.snapshot(env.physics.model.ptr, env.physics.data.ptr))
  parity.write_report(NAME, {"reset": parity.check_reset_obs(task, env, states)})


def test_one_step(task):
  states = parity.collect_states(task.env, 150, seed=0, every=9, perturb=_perturb)
  speed = np.array([np.abs(s.qvel).max() for s in states])
  assert (speed > 10.0).sum() >= 10, "the states must include fast spins"
  report = parity.check_one_step(task, task.env, states)
  # Constraints are disabled in acrobot.xml: every state is contact-free, so all are held to KIN_TOL.
  assert report["contact_free"] == report["states"]
  report["max_abs_qvel"] = float(speed.max())
  parity.write_report(NAME, {"one_step": report})


def test_one_step_sparse():
  sparse = tasks.make("acrobot-swingup_sparse")
  env = sparse.env
  states = parity.collect_states(env, 120, seed=4, every=5, perturb=_perturb)
  hits = 0
  for s in states:
    parity.dm_load(env, s)
    hits += env._task.get_reward(env.physics) == 1.0
  assert hits >= 5, "the states must include some with the tip inside the target"
  report = parity.check_one_step(sparse, env, states)
  assert report["contact_free"] == report["states"]
  assert report["reward"]["all_max"] == 0.0  # indicator rewards agree exactly


def test_rk4_trajectory(task):
  """Many RK4 steps from the same states with the same actions: errors stay at float32 level."""
  env = task.env
  states = parity.collect_states(env, 32, seed=1, every=13, perturb=_perturb)
  n, horizon = len(states), 50
  actions = np.random.default_rng(0).uniform(-1.0, 1.0, (horizon, n, 1))
  ref = np.zeros((horizon, n, 4))
  for i, s in enumerate(states):
    parity.dm_load(env, s)
    for t in range(horizon):
      parity.dm_step(env, actions[t, i])
      ref[t, i] = np.r_[env.physics.data.qpos, env.physics.data.qvel]
  world = World(task, n, device="cpu", seed=0)
  world.load_mujoco_states(states)
  got = np.zeros_like(ref)
  for t in range(horizon):
    world.step(torch.as_tensor(actions[t], dtype=torch.float32))
    got[t] = np.c_[world.d.qpos.numpy(), world.d.qvel.numpy()]
  scale = np.abs(ref).max(axis=(0, 1))
  err = (np.abs(got - ref) / scale).max(axis=(1, 2))
  np.testing.assert_array_less(err, parity.KIN_TOL)
  parity.write_report(NAME, {"rk4_trajectory": {"states": n, "steps": horizon, "err_step1": float(err[0]),
                                                "err_step10": float(err[9]), "err_last": float(err[-1])}})


def test_rollout_returns(task):
  # Random-policy returns are heavy-tailed (median ~0.03, std ~9, mean ~3): with 300 episodes a side, not
  # 100, the half-width of the 99% CI of the difference (~1.9) falls below the mean return. The 300
  # dm_control episodes are recorded (rollout_refs.REFS): they were most of this test's time.
  report = parity.check_rollout_returns(task, 300, rollout_refs.load(NAME))
  parity.write_report(NAME, {"rollout": report})


def test_rollout_reference_is_live(task):
  rollout_refs.check_live(NAME, task.env)


def test_initial_distribution(task):
  parity.write_report(NAME, {"initial": parity.check_initial_distribution(task, task.env, 400)})


def test_spec(task):
  s = task.spec
  assert (s.obs_dim, s.act_dim, s.n_substeps, s.episode_len) == (6, 1, 1, 1000)
  assert [(g.name, g.size, g.kind) for g in s.obs_groups] == [("orientations", 4, "kinematic"),
                                                              ("velocity", 2, "kinematic")]
  m = task.mj_model()
  assert m.opt.integrator == parity.mujoco.mjtIntegrator.mjINT_RK4
  assert task.target_radius == pytest.approx(0.2)
