"""dog-trot / dog-run against dm_control's dog.trot / dog.run on the same states.

Dog is slow on the CPU (dm_control steps ~750 control steps/s; mujoco_warp on 2 CPU cores
about 25 world-steps/s), so the CI sizes below are small. The full versions, for a GPU run:
ONE_STEP_STATES = 400, ROLLOUT_WORLD_EPISODES = ROLLOUT_DM_EPISODES = 100 at ROLLOUT_STEPS = 1000
(whole episodes, then `parity.check_rollout_returns`; the dm_control side is recorded, so its
sizes are `rollout_refs.REFS`'s, recorded by `python -m tools.dev.record_refs`), INITIAL_RESETS = 2000.
"""

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

import parity
import rollout_refs
from bitterwarp import tasks
from bitterwarp.kernels.world import World
from bitterwarp.tasks.dmc import reference_env

NAME = "dog-trot"
ONE_STEP_STATES = 120
ROLLOUT_WORLD_EPISODES = 8
ROLLOUT_DM_EPISODES = rollout_refs.REFS[NAME].episodes  # recorded (tests/rollout_refs.py)
ROLLOUT_STEPS = rollout_refs.REFS[NAME].steps
INITIAL_RESETS = 300
RESET_WORLDS = 16
ONE_STEP_BUFFERS = {"nconmax": 256, "njmax": 1024}


@pytest.fixture(scope="module")
def task():
  return tasks.make(NAME)


def _topple(rng, physics):
  """Off the scripted path: the dog rolled onto its side (or back), low, with random spins."""
  qpos, qvel = physics.data.qpos, physics.data.qvel
  roll = rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 1.0) * np.pi / 2 * rng.choice([1.0, 2.0])
  yaw = rng.uniform(0.0, 2.0 * np.pi)
  q_yaw = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
  q_roll = np.array([np.cos(roll / 2), np.sin(roll / 2), 0.0, 0.0])
  quat = np.empty(4)
  mujoco.mju_mulQuat(quat, q_yaw, q_roll)
  qpos[3:7] = quat
  qpos[2] = rng.uniform(0.15, 0.3)
  qvel[:] += rng.normal(0.0, 1.0, qvel.shape)


def test_reset_observation(task):
  env = task.env
  states = []
  for _ in range(40):
    env.reset()
    states.append(parity.snapshot(env.physics.model.ptr, env.physics.data.ptr))
  parity.write_report(NAME, {"reset": parity.check_reset_obs(task, env, states)})


def test_world_reset_observation(task):
  """The World's own reset (pool load + forward) gives dm_control's reset observation.

  dm_control ends a reset with mj_forward with actuation disabled (`Physics.after_reset`): dog's
  random activations must not show in the first observation's accelerometer and force sensors.
  """
  env = task.env
  world = World(task, RESET_WORLDS, device="cpu", seed=5)
  qpos, qvel, act = (a.numpy().astype(np.float64) for a in (world.d.qpos, world.d.qvel, world.d.act))
  ref = []
  for i in range(RESET_WORLDS):
    env.reset()
    data = env.physics.data.ptr
    data.qpos[:], data.qvel[:], data.act[:] = qpos[i], qvel[i], act[i]
    data.ctrl[:] = 0.0
    data.qacc_warmstart[:] = 0.0
    with env.physics.model.disable("actuation"):
      mujoco.mj_forward(env.physics.model.ptr, data)
    ref.append(parity.flat_obs(env._task.get_observation(env.physics)))
  ref = np.stack(ref)
  assert np.abs(act).max() > 0.5  # activations really are random
  errs = parity.group_errors(task.spec, ref, world.torch.obs.numpy())
  for g in task.spec.obs_groups:
    tol = parity.KIN_TOL if g.kind == "kinematic" else parity.FORCE_TOL
    assert errs[g.name].max() <= tol, f"world reset {g.name}: err {errs[g.name].max():.2e}"
  parity.write_report(NAME, {"world_reset": {k: float(v.max()) for k, v in errs.items()}})


def test_one_step(task):
  env = task.env
  env.task.random.seed(10)  # the env is shared (cached): states must not depend on test order
  states = parity.collect_states(env, ONE_STEP_STATES, seed=0, every=9, perturb=_topple)
  torso = int(task.bodies[1])
  side = sum(abs(s.xmat[torso, 8]) < 0.5 for s in states)  # torso z-axis near horizontal
  # A toppled dog with its head pushed into the floor needs up to ~820 constraint rows (C: 707),
  # beyond the task's default njmax (random-action episodes stay under ~350): larger buffers here.
  report = parity.check_one_step(task, env, states, world_kwargs=ONE_STEP_BUFFERS)
  assert report["states"] == ONE_STEP_STATES
  assert report["contact_free"] > 0 and report["states"] - report["contact_free"] > 0
  assert side > 0, "no state with the dog on its side"
  report["on_side"] = int(side)
  parity.write_report(NAME, {"one_step": report})


@pytest.mark.parametrize("name", ["dog-trot", "dog-run"])
def test_reward_factors(name):
  """Reward on states spanning every factor's range (speeds around both targets, falls)."""
  task = tasks.make(name)
  env = reference_env("dog", task.TASK)
  rng = np.random.default_rng(4)
  states = parity.collect_states(env, 48, seed=1, every=11, perturb=_topple)
  torso = int(task.bodies[1])
  for s in states:
    # Speeds along the torso's heading across (-3, 20): the speed factor's bounds and margins.
    heading = s.xmat[torso].reshape(3, 3)[:2, 0]
    s.qvel[0:2] = rng.uniform(-3.0, 20.0) * heading / max(np.linalg.norm(heading), 1e-6)
    mujoco.mj_forward(env.physics.model.ptr, s)
  world = World(task, len(states), device="cpu", seed=0)
  world.load_mujoco_states(states)
  task.reward(world)
  got = world.torch.reward.numpy().astype(np.float64)
  ref = []
  for s in states:
    mujoco.mj_copyData(env.physics.data.ptr, env.physics.model.ptr, s)
    env.physics.data.ptr.sensordata[:] = s.sensordata
    ref.append(env._task.get_reward(env.physics))
  ref = np.array(ref)
  assert np.ptp(ref) > 0.3  # the states span the reward's range
  np.testing.assert_allclose(got, ref, atol=1e-4 * max(np.abs(ref).max(), 1e-6))


def _returns_world(task, episodes: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
  world = World(task, episodes, device="cpu", seed=1, episode_len=steps, on_overflow="raise")
  ret = np.zeros(episodes)
  for _ in range(steps):
    world.random_actions()
    world.step()
    ret += world.torch.reward.numpy()
  done, trunc = world.torch.done.numpy(), world.torch.truncated.numpy()
  assert done.all() and trunc.all(), "a time-limit end must be a truncation"
  world.check_overflow()
  return ret, world.torch.episode.numpy()


def test_rollout_returns(task):
  """Mean random-policy return over the first ROLLOUT_STEPS steps (bootstrap CI, 1%).

  The ROLLOUT_DM_EPISODES dm_control episodes are recorded (rollout_refs.REFS).
  """
  ref = rollout_refs.load(NAME)
  rw, episode = _returns_world(task, ROLLOUT_WORLD_EPISODES, ROLLOUT_STEPS)
  assert (episode == 1).all()  # every world ended its episode exactly at the limit and reset
  rd = ref["returns"]
  assert (ref["lengths"] == ROLLOUT_STEPS).all(), ref["note"]
  lo, hi = parity.bootstrap_diff_ci(rw, rd)
  report = {
    "episodes_world": ROLLOUT_WORLD_EPISODES,
    "episodes_dm": ROLLOUT_DM_EPISODES,
    "steps": ROLLOUT_STEPS,
    "mean_world": float(rw.mean()),
    "mean_dm": float(rd.mean()),
    "ci99": [lo, hi],
  }
  assert lo <= 0.0 <= hi, (report, ref["note"])
  parity.write_report(NAME, {"rollout": report})


def test_rollout_reference_is_live(task):
  rollout_refs.check_live(NAME, task.env)


def test_initial_distribution(task):
  report = parity.check_initial_distribution(task, task.env, INITIAL_RESETS)
  parity.write_report(NAME, {"initial": report})


def test_initial_activations(task):
  """Initial act ~ U[ctrlrange] per actuator, as dm_control draws it (means and stds)."""
  n = INITIAL_RESETS
  world = World(task, n, device="cpu", seed=6)
  wa = world.d.act.numpy().astype(np.float64)
  da = []
  for _ in range(n):
    task.env.reset()
    da.append(task.env.physics.data.act.copy())
  da = np.stack(da)
  se = np.sqrt(wa.var(axis=0) / n + da.var(axis=0) / n)
  assert (np.abs(wa.mean(axis=0) - da.mean(axis=0)) <= 4.5 * se).all()
  np.testing.assert_allclose(wa.std(axis=0), da.std(axis=0), rtol=0.15)
  lo, hi = task.mj_model().actuator_ctrlrange.T
  assert (wa >= lo).all() and (wa <= hi).all()


def test_save_restore_act(task):
  """act is part of the saved state: restoring replays the same step."""
  world = World(task, 2, device="cpu", seed=7)
  for _ in range(3):
    world.random_actions()
    world.step()
  state = world.save()
  actions = world.random_actions().clone()
  world.step(actions)
  after = world.torch.obs.numpy().copy()
  world.restore(state, np.arange(2))
  world.step(actions)
  np.testing.assert_allclose(world.torch.obs.numpy(), after, rtol=1e-5, atol=1e-4)
  act = task.spec.obs_slices()["actuator_state"]
  np.testing.assert_array_equal(world.torch.obs.numpy()[:, act], wp.to_torch(world.d.act).numpy())


@pytest.mark.parametrize("name", ["dog-trot", "dog-run"])
def test_spec(name):
  s = tasks.make(name).spec
  assert (s.obs_dim, s.act_dim, s.n_substeps, s.episode_len) == (223, 38, 3, 1000)
  assert [(g.name, g.size) for g in s.obs_groups] == [
    ("joint_angles", 73),
    ("joint_velocites", 73),
    ("torso_pelvis_height", 2),
    ("z_projection", 9),
    ("torso_com_velocity", 3),
    ("inertial_sensors", 9),
    ("foot_forces", 12),
    ("touch_sensors", 4),
    ("actuator_state", 38),
  ]
  forces = {g.name for g in s.obs_groups if g.kind == "force"}
  assert forces == {"inertial_sensors", "foot_forces", "touch_sensors"}
  assert s.nconmax > 0 and s.njmax > 0
  assert torch.isfinite(torch.tensor([s.nconmax, s.njmax], dtype=torch.float32)).all()
