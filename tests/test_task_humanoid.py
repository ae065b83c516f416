"""humanoid-walk / -run / -stand against dm_control's humanoid on the same states."""

import os

import mujoco
import mujoco_warp as mjw
import numpy as np
import pytest
import warp as wp

import parity
import rollout_refs
from bitterwarp import tasks
from bitterwarp.kernels.world import World
from bitterwarp.tasks import humanoid as humanoid_mod
from bitterwarp.tasks.dmc import contacts_per_world

NAME = "humanoid-walk"

# World episodes (one per world) of the rollout-return check, against 500 recorded dm_control
# episodes (rollout_refs.REFS). The CI's half-width scales with sqrt(1/n_world + 1/n_ref): 60 and 500
# give 0.137 sigma, below the 0.141 sigma of the former 100 live against 100 World episodes, and the
# World side, which dominated (100 worlds: ~0.085 s a step on the 2-core CPU, 1000 steps; dm_control
# ~0.4 s an episode), is 60% of it. BITTERWARP_HUMANOID_EPISODES sets another count.
ROLLOUT_EPISODES = int(os.environ.get("BITTERWARP_HUMANOID_EPISODES", "60"))


@pytest.fixture(scope="module")
def task():
  return tasks.make(NAME)


def _fall(rng, physics):
  # Off the scripted path: half the time thrown into the air (contact-free, falling), else a
  # kick while lying or stumbling on the floor (contacts).
  if rng.random() < 0.5:
    physics.data.qpos[2] += rng.uniform(0.5, 1.5)
  physics.data.qvel[:] += rng.normal(0.0, 2.0, physics.model.nv)


def _reseed(env, seed: int):
  """Re-seeds dm_control's task RNG: the env is shared (cached), so states must not depend on
  which tests ran before."""
  env.task.random.seed(seed)
  return env


# Contact states, with C's plane-capsule friction frames (`contacts.install` in tasks/humanoid.py;
# docs/mujoco_warp_parity.md). Next qpos / qvel error relative to scale, measured on the walk states:
# median 6.3e-8 / 6.5e-7, max 1.0e-6 / 2.3e-5 (run and stand: max <= 5.6e-7 / 8.5e-6); with
# mujoco_warp's own frames the max was 2.4e-3 / 7.3e-2. The bounds keep ~10x margin.
CONTACT_QPOS_BOUND = {"p50": 1e-6, "max": 1e-5}
CONTACT_QVEL_BOUND = {"p50": 1e-5, "max": 2e-4}


def _check_contact_states(report: dict) -> None:
  # C's contact count in every substep (2 walk states and 1 run state differed with mujoco_warp's frames).
  assert report["known_cause_ncon"] == 0, report
  # Every state, contacts included, meets the contact-free tolerance (measured max 2.3e-5, velocity).
  for name, g in report["groups"].items():
    assert g["all_max"] <= parity.KIN_TOL, (name, g)
  for key, bound in (("contact_qpos", CONTACT_QPOS_BOUND), ("contact_qvel", CONTACT_QVEL_BOUND)):
    for stat, b in bound.items():
      assert report[key][stat] <= b, (key, report[key])


def _c_ncon(mjm: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
  """C MuJoCo's ncon after mj_forward at each qpos row (what dm_control's sampler tests)."""
  data = mujoco.MjData(mjm)
  out = np.zeros(len(qpos), dtype=int)
  for i, q in enumerate(qpos):
    data.qpos[:] = q
    data.qvel[:] = 0.0
    mujoco.mj_forward(mjm, data)
    out[i] = data.ncon
  return out


def test_reset_observation(task):
  env = task.env
  states = []
  for _ in range(40):
    env.reset()
    states.append(parity.snapshot(env.physics.model.ptr, env.physics.data.ptr))
  parity.write_report(NAME, {"reset": parity.check_reset_obs(task, env, states)})


def test_one_step(task):
  states = parity.collect_states(_reseed(task.env, 10), 150, seed=0, every=9, perturb=_fall)
  report = parity.check_one_step(task, task.env, states)
  assert report["contact_free"] > 0 and report["states"] - report["contact_free"] > 0
  _check_contact_states(report)
  parity.write_report(NAME, {"one_step": report})


@pytest.mark.parametrize("name", ["humanoid-run", "humanoid-stand"])
def test_one_step_other_rewards(name):
  # Same physics and observation; covers run's speed 10 and stand's move_speed == 0 branch.
  other = tasks.make(name)
  env = _reseed(other.env, {"humanoid-run": 11, "humanoid-stand": 12}[name])
  states = parity.collect_states(env, 60, seed=1, every=5, perturb=_fall)
  report = parity.check_one_step(other, env, states, seed=1)
  assert report["contact_free"] > 0 and report["states"] - report["contact_free"] > 0
  _check_contact_states(report)
  parity.write_report(name, {"one_step": report})


@pytest.mark.slow
def test_rollout_returns(task):
  report = parity.check_rollout_returns(task, ROLLOUT_EPISODES, rollout_refs.load(NAME))
  parity.write_report(NAME, {"rollout": report})


def test_rollout_reference_is_live(task):
  rollout_refs.check_live(NAME, task.env)


def test_initial_distribution(task):
  parity.write_report(NAME, {"initial": parity.check_initial_distribution(task, task.env, 400)})


def test_contact_count_matches_c(task):
  """The sampler's per-world contact count is C's ncon, proposal by proposal."""
  n = 256
  world = World(task, n, device="cpu", seed=5)
  k = task.kept(world)
  s, t = k.scratch, k.joints
  pending = wp.ones(n, dtype=bool, device=world.device)
  wp.launch(
    humanoid_mod._propose,
    dim=n,
    inputs=[t.jnt_type, t.jnt_limited, t.jnt_range, t.jnt_qposadr, t.qpos0, 7]
    + [world.rng_seed, 0, pending, world.episode, world.rng_key],
    outputs=[s.qpos],
    device=world.device,
  )
  mjw.kinematics(world.m, s)
  mjw.collision(world.m, s)
  got = contacts_per_world(s, wp.zeros(n, dtype=int, device=world.device)).numpy()
  ref = _c_ncon(task.mj_model(), s.qpos.numpy().astype(np.float64))
  # The acceptance test is ncon == 0: it must agree everywhere; the counts themselves too.
  np.testing.assert_array_equal(got == 0, ref == 0)
  np.testing.assert_array_equal(got, ref)
  assert 0 < (ref == 0).sum() < n  # both outcomes occur


def test_rejection_sampler(task):
  """Pool and episode-0 states are contact-free in C; acceptance rate matches dm_control's."""
  n = 512
  world = World(task, n, device="cpu", seed=11)
  passes, proposals = task.last_passes, task.last_proposals  # the pool refill after reset
  for qpos in (world.d.qpos.numpy(), world.pool_qpos.numpy()):
    np.testing.assert_array_equal(_c_ncon(task.mj_model(), qpos.astype(np.float64)), 0)
  np.testing.assert_array_equal(world.pool_qvel.numpy(), 0.0)

  # dm_control's acceptance rate: count its randomizer calls over many resets.
  env = task.env
  calls = [0]
  from dm_control.suite import humanoid as dm_humanoid

  real = dm_humanoid.randomizers.randomize_limited_and_rotational_joints

  def counting(*args, **kwargs):
    calls[0] += 1
    return real(*args, **kwargs)

  dm_humanoid.randomizers.randomize_limited_and_rotational_joints = counting
  try:
    resets = 2000
    for _ in range(resets):
      env.reset()
  finally:
    dm_humanoid.randomizers.randomize_limited_and_rotational_joints = real
  p_dm, p_w = resets / calls[0], n / proposals
  se = np.sqrt(p_dm * (1 - p_dm) / calls[0] + p_w * (1 - p_w) / proposals)
  assert abs(p_dm - p_w) <= 4.5 * se, (p_dm, p_w)
  assert passes <= 20
  parity.write_report(
    NAME,
    {
      "sampler": {
        "slots": n,
        "passes": passes,
        "acceptance_world": p_w,
        "acceptance_dm": p_dm,
        "dm_resets": resets,
      }
    },
  )


def test_spec(task):
  s = task.spec
  assert (s.obs_dim, s.act_dim, s.n_substeps, s.episode_len) == (67, 21, 5, 1000)
  assert [(g.name, g.size) for g in s.obs_groups] == [
    ("joint_angles", 21),
    ("head_height", 1),
    ("extremities", 12),
    ("torso_vertical", 3),
    ("com_velocity", 3),
    ("velocity", 27),
  ]
  assert all(g.kind == "kinematic" for g in s.obs_groups)
  for name, speed in (("humanoid-walk", 1.0), ("humanoid-run", 10.0), ("humanoid-stand", 0.0)):
    t = task if name == NAME else tasks.make(name)
    assert t.move_speed == speed == t.env._task._move_speed
