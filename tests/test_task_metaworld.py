"""The MetaWorld tasks against metaworld's own v3 environments (goal observable) on the same states.

Every task runs the same checks of tests/mw_parity.py (spec and constants, settled hand, reset
state and distribution, same state, one step, rollouts), parametrized by `Case`, which holds
what differs between tasks. The checks of one task's own machinery follow the common ones.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import mw_parity
import parity
import rollout_refs
from bitterwarp import tasks
from bitterwarp.tasks import metaworld as mw
from bitterwarp.tasks import metaworld_ref
from bitterwarp.tasks.mw_coffee_push import MACHINE_OFFSET

# -- the tasks' layouts (what the harness touches beyond the puck tasks' defaults) ---------------


def _machine(env) -> dict:
  return {"machine": env.model.body("coffee_machine").pos.copy()}


def _set_machine(env, ep: dict) -> None:
  env.model.body("coffee_machine").pos = ep["machine"]


def _world_machine(task, host: dict, i: int, ep: dict) -> None:
  host["mw_body_pos"][i, task.machine_body] = ep["machine"]


# coffee-push: the machine's body position is an episode quantity kept in the model (a per-world
# model field here), so the states carry it and both sides load it. The mug's free joint is
# qpos[0:7] / qvel[0:6]; reset_model places qpos[0:3].
COFFEE_LAYOUT = mw_parity.Layout(
  obj_qpos=0,
  obj_dof=0,
  placed_qpos=(0, 1, 2),
  ref_episode=_machine,
  ref_set_episode=_set_machine,
  world_episode=_world_machine,
)


def _stick_init(env) -> dict:
  return {"stick_init_pos": env.stick_init_pos.copy()}


def _set_stick_init(env, ep: dict) -> None:
  env.stick_init_pos = ep["stick_init_pos"].copy()


def _world_stick_init(task, host: dict, i: int, ep: dict) -> None:
  j = task.ep_index("stick_init_x")
  host["mw_ep"][i, j : j + 3] = ep["stick_init_pos"]


# stick-pull: the stick's initial position is an episode quantity of the reward (`stick_init_pos`,
# in the task's `Buffers.ep`), so the states carry it and both sides load it. The stick's free
# joint is qpos[9:16] (the default); reset_model also sets the thermos' slides.
STICK_LAYOUT = mw_parity.Layout(
  placed_qpos=(9, 10, 11, 16, 17),
  ref_episode=_stick_init,
  ref_set_episode=_set_stick_init,
  world_episode=_world_stick_init,
)


@dataclasses.dataclass(frozen=True)
class Case:
  """One MetaWorld task and what its checks do differently.

  Attributes:
    name: registry name.
    env: metaworld's environment name.
    layout: where the task keeps what the harness touches (`mw_parity.Layout`).
    reset_draws: resets of the distribution check; support_tol: its support tolerance.
    robot_contact: the fewest one-step states with a robot contact (None: not checked).
    resting_exact: `check_one_step`'s rule for resting states.
    rollout_episodes: World episodes per policy of the rollout check, against the recorded
      metaworld episodes (rollout_refs.REFS: 100 per policy, or, paired by layout, one per world).
      The CI's half-width scales with sqrt(1/n_world + 1/n_ref): 12 against 100 give 0.305 sigma,
      below the 0.316 sigma of the former 20 live against 20 World episodes.
    rollouts_xfail: the reason the rollout comparison is a known, strict failure ("" if none).
  """

  name: str
  env: str
  layout: mw_parity.Layout = mw_parity.DEFAULT_LAYOUT
  reset_draws: int = 300
  support_tol: float = 0.05
  robot_contact: int | None = 10
  resting_exact: bool = True
  rollout_episodes: int = 12
  rollouts_xfail: str = ""


CASES = (
  Case("mw-hand-insert", "hand-insert-v3"),  # the scripted policy closes the gripper on the block
  # The reach policy never needs to touch anything: no robot-contact floor.
  Case("mw-reach", "reach-v3", robot_contact=None),
  Case("mw-push", "push-v3"),  # the scripted policy closes the gripper on the puck
  Case(
    "mw-coffee-push",
    "coffee-push-v3",
    layout=COFFEE_LAYOUT,
    # The rejection (|mug_xy - goal_xy| >= 0.15) thins the mug's y near 0.65: P(y > 0.64) = 0.8%
    # (Monte Carlo), so 300 resets often have no sample within 5% of the edge; 600 and 10%.
    reset_draws=600,
    support_tol=0.1,
    rollouts_xfail=(
      "known physics gap: with the mug held in the closed gripper, the mug slips sideways out of the "
      "fingers in C MuJoCo 4.0.1 for about half of the layouts (robust to 1e-6 layout perturbations) "
      "and stays held in mujoco_warp (float32), so the scripted return differs (world 4418 over 12 "
      "episodes, metaworld 2822 over 100 recorded ones, CI99 of the difference [1084, 2106]); scripted "
      "success (1.0 both) and the random policy (20 episodes each: world 22.5, metaworld 24.2) agree"
    ),
  ),
  Case("mw-stick-pull", "stick-pull-v3", layout=STICK_LAYOUT),  # the scripted policy grasps the stick
  Case(
    "mw-hammer",
    "hammer-v3",
    # The hammer rests on its handle and two head cylinders; mujoco_warp's multiccd finds only one
    # cylinder's table contacts (2-5e-5 m deep; which one alternates) where C finds both, so resting
    # states are held to the contact bounds (the symptom of mujoco_warp issue 1555, not traced further).
    resting_exact=False,
    # Paired by layout (rollout_refs.REFS): the scripted return runs from about 2100 to 3500 with the
    # hammer's start x, so 20 unpaired episodes compare layout draws more than physics.
    rollout_episodes=20,
  ),
  Case("mw-sweep", "sweep-v3"),
)
_BY_NAME = {c.name: c for c in CASES}


def test_cases_cover_every_metaworld_task():
  assert sorted(_BY_NAME) == sorted(n for n in tasks.names() if tasks.suite(n) == "metaworld")
  for c in CASES:  # the recorded rollouts are of the same metaworld env
    assert rollout_refs.REFS[c.name].env == c.env, c.name


@pytest.fixture(scope="module", params=[c.name for c in CASES])
def case(request) -> Case:
  # Module scope with params: pytest runs each task's tests together and builds its task, env and
  # states once. A test of one task's machinery selects its task with `_only` (`indirect=True`),
  # which pytest groups with the first case's tests: hence hand-insert first (its test reuses the
  # 150 states) and its test before the others of that kind, which build only a task and an env.
  return _BY_NAME[request.param]


@pytest.fixture(scope="module")
def task(case):
  return tasks.make(case.name)


@pytest.fixture(scope="module")
def env(case):
  return metaworld_ref.make_env(case.env, seed=0)


@pytest.fixture(scope="module")
def states(case):
  # Its own env, so the states do not depend on which tests ran before.
  env = metaworld_ref.make_env(case.env, seed=1)
  return mw_parity.collect_states(env, metaworld_ref.policy(case.env), 150, seed=0, layout=case.layout)


def _only(name: str):
  """Runs a test on one task's fixtures."""
  return pytest.mark.parametrize("case", [name], indirect=True)


# -- every task --------------------------------------------------------------------------------


def test_spec_and_constants(task, env):
  s = task.spec
  assert (s.obs_dim, s.act_dim, s.n_substeps, s.episode_len) == (39, 4, 5, 500)
  mw_parity.check_constants(task, env)


def test_settled_hand(case, task, env):
  mw_parity.check_settled_hand(task, env, layout=case.layout)


def test_reset_state(case, task, env):
  report = mw_parity.check_reset_state(task, env, layout=case.layout)
  parity.write_report(case.name, {"reset_state": report})


def test_reset_distribution(case, task, env):
  report = mw_parity.check_reset_distribution(task, env, case.reset_draws, support_tol=case.support_tol)
  parity.write_report(case.name, {"reset_distribution": report})


def test_same_state(case, task, env, states):
  report = mw_parity.check_same_state(task, env, states, layout=case.layout)
  assert report["success_states"] >= 5
  parity.write_report(case.name, {"same_state": report})


def test_one_step(case, task, env, states):
  report = mw_parity.check_one_step(task, env, states, layout=case.layout, resting_exact=case.resting_exact)
  if case.robot_contact is not None:
    assert report["robot_contact"] >= case.robot_contact
  parity.write_report(case.name, {"one_step": report})


@pytest.mark.slow
def test_rollouts(request, case, task):
  if case.rollouts_xfail:
    request.applymarker(pytest.mark.xfail(strict=True, reason=case.rollouts_xfail))
  pol = metaworld_ref.policy(case.env)
  ref = rollout_refs.load(case.name)
  report = mw_parity.check_rollouts(task, pol, case.rollout_episodes, ref)
  parity.write_report(case.name, {"rollouts": report})


def test_rollout_reference_is_live(case):
  rollout_refs.check_live(case.name)


# -- hand-insert: the box-box collider -----------------------------------------------------------


@_only("mw-hand-insert")
def test_box_box_contacts_are_c_mujocos(task, env, states):
  """Every state's contacts (geom pairs and depths) are C MuJoCo's: box-box pairs via mjc_BoxBox.

  Without the task's NATIVECCD flag mujoco_warp makes 2 contacts per claw-block pair where C
  makes 4, and a grasped block slips (tasks/mw_hand_insert.py).
  """
  import mujoco
  import mujoco_warp as mjw

  from bitterwarp.kernels.world import World

  world = World(task, len(states), device="cpu", seed=0)
  mw_parity.world_load(world, states)
  mjw.forward(world.m, world.d)
  n = int(world.d.nacon.numpy()[0])
  c = world.d.contact
  wid, geom, dist = c.worldid.numpy()[:n], c.geom.numpy()[:n], c.dist.numpy()[:n]
  box = int(mujoco.mjtGeom.mjGEOM_BOX)
  boxbox = 0
  for i, s in enumerate(states):
    mine = sorted(
      (int(g[0]), int(g[1]), float(x)) for g, x in zip(geom[wid == i], dist[wid == i], strict=True)
    )
    ref = sorted(
      (int(k.geom1), int(k.geom2), float(k.dist)) for k in map(s.data.contact.__getitem__, range(s.data.ncon))
    )
    assert [k[:2] for k in mine] == [k[:2] for k in ref], f"state {i}: contact pairs differ"
    np.testing.assert_allclose([k[2] for k in mine], [k[2] for k in ref], atol=2e-5, err_msg=f"state {i}")
    boxbox += sum(task.model.geom_type[a] == box and task.model.geom_type[b] == box for a, b, _ in ref)
  assert boxbox >= 100  # claws and pads on the block, the block on the table


# -- coffee-push: the per-world coffee machine ---------------------------------------------------


@_only("mw-coffee-push")
def test_settled_hand_ignores_the_machine(task):
  """metaworld settles the hand with the machine where the reset's first `reset_model` put it:
  the settled state is the same, bit for bit, wherever the machine is in its range."""
  model = mw.load_model(task.XML)
  bodies = np.arange(model.nbody) < task.machine_body  # all but the machine's subtree (the last)
  sites = bodies[model.site_bodyid]
  lo, hi = np.array(task.GOAL_LOW), np.array(task.GOAL_HIGH)
  for corner in ((0, 0, 0), (1, 1, 1), (0, 1, 0), (1, 0, 1)):
    model.body_pos[task.machine_body] = np.where(corner, hi, lo) + MACHINE_OFFSET
    s = mw.settle_hand(model, np.array(task.HAND_INIT_POS))
    for k in ("qpos", "qvel", "qacc_warmstart"):
      np.testing.assert_array_equal(getattr(s, k), getattr(task.settled, k), err_msg=k)
    np.testing.assert_array_equal(s.xpos[bodies], task.settled.xpos[bodies])
    np.testing.assert_array_equal(s.site_xpos[sites], task.settled.site_xpos[sites])


@_only("mw-coffee-push")
def test_machine_is_per_world_and_follows_resets(task):
  """Each world's machine sits at its goal + (0, 0.22, 0): after the first reset, after an
  auto-reset (copied from the pool) and after `restore` from another world's state; its geoms
  are where C MuJoCo puts them for that body position."""
  import mujoco

  from bitterwarp.kernels.world import World

  world = World(task, 3, device="cpu", seed=3, episode_len=2)
  b = task.buffers(world)
  geoms = np.flatnonzero(task.model.geom_bodyid >= task.machine_body)  # the machine's subtree
  model = mw.load_model(task.XML)

  def step_and_check(geoms_too: bool = True):
    world.random_actions()
    world.step()  # ends with the kinematics of its state, unless it reset (the next step's do)
    machine = world.m.body_pos.numpy()[:, task.machine_body].copy()  # numpy() is a view on the CPU
    np.testing.assert_allclose(machine, b.goal.numpy() + MACHINE_OFFSET, atol=1e-7)
    for i in range(world.nworld if geoms_too else 0):
      model.body_pos[task.machine_body] = machine[i]
      data = mujoco.MjData(model)
      data.qpos[:] = world.d.qpos.numpy()[i]
      mujoco.mj_kinematics(model, data)
      np.testing.assert_allclose(world.d.geom_xpos.numpy()[i, geoms], data.geom_xpos[geoms], atol=1e-6)
    return machine

  first = step_and_check()
  step_and_check(geoms_too=False)
  assert world.torch.done.all()  # auto-reset: the pool's machine positions were copied in
  second = step_and_check()
  assert np.abs(second - first).min() > 0.0 and np.abs(second - first).max() > 1e-3  # new layouts
  state = world.save()
  world.restore(state, np.array([2, 0, 1]))
  np.testing.assert_array_equal(world.m.body_pos.numpy()[:, task.machine_body], second[[2, 0, 1]])
  np.testing.assert_array_equal(b.goal.numpy(), state.arrays["mw_goal"].numpy()[[2, 0, 1]])


@_only("mw-coffee-push")
def test_mug_against_the_machine(case, task):
  """The mug pressed 1 mm into the machine's front, in worlds whose machines sit apart: the same
  mug-machine contacts as metaworld's and the same push-out over one step."""
  import mujoco
  import torch

  from bitterwarp.kernels.world import World

  layout = case.layout
  env = metaworld_ref.make_env(case.env, seed=2)
  front = 0.098 + 0.028  # the machine box's half depth + the mug's radius
  machine_geoms = set(task.machine_geoms.tolist())
  states, ref_q, ref_pairs = [], [], []
  for _ in range(6):
    env.reset()
    machine = env.model.body("coffee_machine").pos
    env.data.qpos[0:2] = machine[0], machine[1] - front + 0.001
    mujoco.mj_forward(env.model, env.data)
    states.append(mw_parity.ref_capture(env, mw_parity.ref_obs(env), layout))
  for s in states:
    mw_parity.ref_load(env, s, layout)
    mw_parity.ref_obs(env)
    env.step(np.zeros(4))
    ref_q.append(env.data.qpos[0:3].copy())
    d = env.data
    ref_pairs.append(
      sorted((int(c.geom1), int(c.geom2)) for c in d.contact[: d.ncon] if {c.geom1, c.geom2} & machine_geoms)
    )
  world = World(task, len(states), device="cpu", seed=0)
  mw_parity.world_load(world, states, layout)
  world.step(torch.zeros(len(states), 4))
  got_q = world.d.qpos.numpy()[:, 0:3]
  start = np.stack([s.data.qpos[0:3] for s in states])
  ref_q = np.stack(ref_q)
  assert (ref_q[:, 1] - start[:, 1] < -1e-4).all()  # the machine pushed the mug out
  np.testing.assert_allclose(got_q, ref_q, atol=2e-5)
  nacon = int(world.d.nacon.numpy()[0])
  wid, geom = world.d.contact.worldid.numpy()[:nacon], world.d.contact.geom.numpy()[:nacon]
  for i, pairs in enumerate(ref_pairs):
    mine = sorted((int(a), int(b)) for a, b in geom[wid == i] if {int(a), int(b)} & machine_geoms)
    assert pairs and mine == pairs, (i, mine, pairs)


# -- reach: the mocap weld and the auto-reset (the machinery every task shares) ----------------


@_only("mw-reach")
def test_eq_data_shim(task, env):
  """The shim lets metaworld's constructor run on mujoco >= 3.17 and sets metaworld's weld."""
  import inspect
  import re
  import types

  import mujoco
  from metaworld import sawyer_xyz_env

  original = sawyer_xyz_env.SawyerMocapBase.reset_mocap_welds.original
  fresh = mujoco.MjModel.from_xml_path(f"{mw.assets_dir()}/{task.XML}")
  if fresh.eq_data.shape[1] != len(mw.WELD_DATA):
    with pytest.raises(ValueError):  # what metaworld's constructor hits without the shim
      original(types.SimpleNamespace(model=fresh))
  # The row metaworld writes, read from its own source, is the shim's first 11 columns.
  row = re.search(r"np\.array\(\s*\[([^\]]*)\]", inspect.getsource(original)).group(1)
  np.testing.assert_array_equal(mw.WELD_DATA, [float(x) for x in row.split(",")])
  weld = env.model.eq_type == mujoco.mjtEq.mjEQ_WELD
  assert weld.sum() == 1
  np.testing.assert_array_equal(env.model.eq_data[weld, : len(mw.WELD_DATA)], [mw.WELD_DATA])
  assert (env.model.eq_data[weld, len(mw.WELD_DATA) :] == 0).all()
  np.testing.assert_array_equal(task.mj_model().eq_data, env.model.eq_data)
  # The weld holds the hand on the mocap: after `_reset_hand`, within 1 cm and 5 degrees of it.
  env.reset()
  hand, mocap_quat = env.data.body("hand"), env.data.mocap_quat[0] / np.linalg.norm(env.data.mocap_quat[0])
  assert np.linalg.norm(hand.xpos - env.data.mocap_pos[0]) < 1e-2
  assert abs(np.dot(hand.xquat, mocap_quat)) > np.cos(np.radians(5.0) / 2)


@_only("mw-reach")
def test_auto_reset_restores_mocap_and_task_buffers(task):
  """A masked reset copies mocap, warm start and the episode buffers from the pool."""
  from bitterwarp.kernels.world import World

  world = World(task, 3, device="cpu", seed=4, episode_len=3)
  pool, live = task.buffers(world.pool), task.buffers(world)
  for t in range(3):
    if t == 2:
      expect = {
        "obs": world.pool.obs.numpy().copy(),
        "goal": pool.goal.numpy().copy(),
        "mocap": world.pool.d.mocap_pos.numpy().copy(),
        "warm": world.pool.d.qacc_warmstart.numpy().copy(),
      }
      assert np.abs(world.d.mocap_pos.numpy() - expect["mocap"]).max() > 1e-3  # the hand moved
    world.random_actions()
    world.step()
  assert world.torch.done.all() and (world.torch.episode == 1).all()
  np.testing.assert_array_equal(world.torch.obs.numpy(), expect["obs"])
  np.testing.assert_array_equal(live.goal.numpy(), expect["goal"])
  np.testing.assert_array_equal(world.d.mocap_pos.numpy(), expect["mocap"])
  np.testing.assert_array_equal(world.d.qacc_warmstart.numpy(), expect["warm"])
  np.testing.assert_array_equal(live.prev_frame.numpy(), expect["obs"][:, :18])
  assert world.torch.success.shape == (3,)
