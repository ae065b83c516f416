"""quadruped-run against dm_control's quadruped.run on the same states."""

import os
import time

import numpy as np
import pytest
import warp as wp
from dm_control.suite.quadruped import _find_non_contacting_height

import parity
import rollout_refs
from bitterwarp import tasks
from bitterwarp.kernels.world import World

NAME = "quadruped-run"

# World episodes (one per world) of the rollout-return check, against 500 recorded dm_control
# episodes (rollout_refs.REFS). The CI's half-width scales with sqrt(1/n_world + 1/n_ref): 60 and 500
# give 0.137 sigma, below the 0.141 sigma of the former 100 live against 100 World episodes, and the
# World side, which dominated (100 worlds: 0.03-0.12 s a step on the 2-core CPU, 1000 steps;
# dm_control ~0.2 s an episode), is 60% of it. BITTERWARP_QUADRUPED_EPISODES sets another count.
ROLLOUT_EPISODES = int(os.environ.get("BITTERWARP_QUADRUPED_EPISODES", "60"))


@pytest.fixture(scope="module")
def task():
  return tasks.make(NAME)


def _kick(rng, physics):
  # Off the scripted path: half the time thrown up and spinning (contact-free, falling), else a
  # kick while standing or lying on the floor (contacts).
  if rng.random() < 0.5:
    physics.data.qpos[2] += rng.uniform(0.5, 1.5)
  physics.data.qvel[:] += rng.normal(0.0, 2.0, physics.model.nv)


def _reseed(env, seed: int):
  """Re-seeds dm_control's task RNG: the env is shared (cached), so states must not depend on
  which tests ran before."""
  env.task.random.seed(seed)
  return env


# Contact states, with C's plane-capsule friction frames (`contacts.install` in tasks/quadruped.py;
# docs/mujoco_warp_parity.md). Measured (run / walk states): next qpos error max 9.0e-8 / 5.6e-7 of
# scale (median 2.3e-8 / 3.7e-8), next qvel max 3.9e-6 / 5.9e-6 (median 3.6e-7 / 5.2e-7); force
# groups max 6.8e-5 / 5.1e-5 (force_torque). With mujoco_warp's own frames, run's worst state was
# 1.2e-4 (qpos), 9.4e-3 (qvel) and 0.55 (force_torque). The bounds keep ~10x margin.
CONTACT_QPOS_BOUND = {"p50": 1e-6, "max": 5e-6}
CONTACT_QVEL_BOUND = {"p50": 5e-6, "max": 5e-5}
FORCE_MAX = 5e-4


def _check_contact_states(report: dict) -> None:
  assert report["known_cause_ncon"] == 0, report  # C's contact count in every substep
  for name, g in report["groups"].items():
    if g["kind"] == "kinematic":
      # Every state, contacts included, meets the contact-free tolerance (measured max 5.9e-6).
      assert g["all_max"] <= parity.KIN_TOL, (name, g)
    else:
      assert g["within_tol"] == 1.0 and g["max"] <= FORCE_MAX, (name, g)
  for key, bound in (("contact_qpos", CONTACT_QPOS_BOUND), ("contact_qvel", CONTACT_QVEL_BOUND)):
    for stat, b in bound.items():
      assert report[key][stat] <= b, (key, report[key])


def _dm_resets(env, n: int) -> list:
  states = []
  for _ in range(n):
    env.reset()
    states.append(parity.snapshot(env.physics.model.ptr, env.physics.data.ptr))
  return states


def test_reset_observation(task):
  env = task.env
  parity.write_report(NAME, {"reset": parity.check_reset_obs(task, env, _dm_resets(_reseed(env, 12), 40))})


def test_initial_heights(task):
  """Episode-0 and pool states: qpos0 joints, zero qvel/act, and dm_control's own height search
  (`_find_non_contacting_height`, C MuJoCo) finds the same height for the same orientation."""
  n = 64
  world = World(task, n, device="cpu", seed=7)
  env, mjm = task.env, task.mj_model()
  for qpos in (world.d.qpos.numpy(), world.pool_qpos.numpy()):
    qpos = qpos.astype(np.float64)
    np.testing.assert_array_equal(qpos[:, :2], 0.0)
    np.testing.assert_allclose(qpos[:, 7:], np.tile(mjm.qpos0[7:], (n, 1)), atol=0)
    np.testing.assert_allclose(np.linalg.norm(qpos[:, 3:7], axis=1), 1.0, atol=1e-6)
    ref = np.zeros(n)
    for i in range(n):
      with env.physics.reset_context():
        _find_non_contacting_height(env.physics, qpos[i, 3:7])
      ref[i] = env.physics.data.qpos[2]
    np.testing.assert_allclose(qpos[:, 2], ref, rtol=0, atol=1e-6)
  for a in (world.d.qvel, world.d.act, world.pool_qvel, world.pool_act):
    np.testing.assert_array_equal(a.numpy(), 0.0)
  # Each world's first step is free of buffer overflows (the search's own overflows stay in
  # its scratch data).
  world.sync()

  # One full-pool search, timed (steady state: kernels loaded by the World's reset).
  slots = wp.ones(n, dtype=bool, device=world.device)
  t0 = time.perf_counter()
  task.sample_initial(world, slots, 1)
  wp.synchronize_device(world.device)
  seconds = time.perf_counter() - t0
  parity.write_report(
    NAME,
    {
      "height_search": {
        "nworld": n,
        "passes": task.last_passes,
        "overflowed_passes": task.last_overflow_passes,
        "seconds": seconds,
        "max_height": float(ref.max()),
      }
    },
  )


def test_search_is_exact_under_overflow(task):
  """A scratch contact budget far below the embedded contact count still gives the same heights:
  zero counts from an overflowed pass are retried, never accepted."""
  n = 32
  ref_world = World(task, n, device="cpu", seed=9)
  ref = ref_world.pool_qpos.numpy()
  small = tasks.make(NAME, search_nconmax=8)  # embedded at z = 0 each world has ~21 contacts
  world = World(small, n, device="cpu", seed=9)
  assert small.kept(world).scratch.naconmax == 8 * n
  np.testing.assert_array_equal(world.pool_qpos.numpy(), ref)
  assert small.last_overflow_passes > 0 and task.last_overflow_passes == 0


def test_one_step(task):
  env = task.env
  # On the start distribution (fresh resets: in the air, contact-free) and off it (random-action
  # rollouts with kicks: standing, lying, falling).
  # check_one_step follows every substep: a toe grazing the floor in a middle substep only makes a
  # contact state, and contact or iteration differences in any substep are known causes.
  states = _dm_resets(_reseed(env, 10), 30) + parity.collect_states(env, 130, seed=0, every=7, perturb=_kick)
  report = parity.check_one_step(task, env, states)
  assert report["contact_free"] > 0 and report["states"] - report["contact_free"] > 0
  _check_contact_states(report)
  parity.write_report(NAME, {"one_step": report})


def test_one_step_walk():
  # Same physics and observation (floor 10 m instead of 100 m); covers walk's speed 0.5.
  other = tasks.make("quadruped-walk")
  assert other.desired_speed == 0.5
  env = _reseed(other.env, 11)
  states = _dm_resets(env, 10) + parity.collect_states(env, 50, seed=1, every=5, perturb=_kick)
  report = parity.check_one_step(other, env, states, seed=1)
  assert report["contact_free"] > 0 and report["states"] - report["contact_free"] > 0
  _check_contact_states(report)
  parity.write_report("quadruped-walk", {"one_step": report})


def test_rollout_returns(task):
  t0 = time.perf_counter()
  report = parity.check_rollout_returns(task, ROLLOUT_EPISODES, rollout_refs.load(NAME))
  report["seconds"] = time.perf_counter() - t0
  parity.write_report(NAME, {"rollout": report})


def test_rollout_reference_is_live(task):
  rollout_refs.check_live(NAME, task.env)


def test_initial_distribution(task):
  parity.write_report(NAME, {"initial": parity.check_initial_distribution(task, task.env, 400)})


def test_spec(task):
  s = task.spec
  assert (s.obs_dim, s.act_dim, s.n_substeps, s.episode_len) == (78, 12, 4, 1000)
  assert [(g.name, g.size, g.kind) for g in s.obs_groups] == [
    ("egocentric_state", 44, "kinematic"),
    ("torso_velocity", 3, "kinematic"),
    ("torso_upright", 1, "kinematic"),
    ("imu", 6, "force"),
    ("force_torque", 24, "force"),
  ]
  assert task.desired_speed == 5.0
  # The floor dm_control builds for run: time limit 20 s * speed 5 = 100 m.
  np.testing.assert_allclose(task.mj_model().geom_size[0], [100.0, 100.0, 0.5])
