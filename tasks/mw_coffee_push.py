"""MetaWorld `coffee-push-v3` (goal observable): push a mug across the table under a coffee machine.

Source: metaworld/envs/sawyer_coffee_push_v3.py (metaworld 3.1.1), reward_function_version "v2"
(the default), as `ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["coffee-push-v3-goal-observable"]` builds it.
- model: sawyer_xyz/sawyer_coffee.xml; hand_low (-0.5, 0.40, 0.05), hand_high (0.5, 1, 0.5)
  (also the mocap bounds); hand_init_pos (0, 0.4, 0.2).
- reset: random vector on mug (-0.1, 0.55, -0.001)-(0.1, 0.65, 0.001) x goal (-0.05, 0.7, -0.001)-
  (0.05, 0.75, 0.001), redrawn while |mug_xy - goal_xy| < 0.15. The mug's free joint (qpos[0:3])
  goes to the first three entries, the goal is the last three, and the machine's body moves to
  goal + (0, 0.22, 0): `model.body("coffee_machine").pos`, a model field. Here it is a per-world
  model field (`put_model(batch_sizes={"body_pos": nworld})`); mujoco_warp's kernels read world w's
  row (`body_pos[worldid % batch]`). The pool holds each slot's next table (`Buffers.body_pos`),
  a reset copies it into the world's (a reset pair), and it is part of the world's saved state.
  mujoco_warp computes the poses of geoms welded to the world once, in `make_data`, and its
  kinematics skips them, so the machine's static geoms (all but the button's) would stay at the
  XML position: every step, before the physics, `apply_action` also puts them at the world's
  machine position (a translation of their `make_data` poses). The pool's reset `forward` leaves
  them be: the reset observation does not depend on the machine.
- observation: the mug (body "obj" position, geom "mug" orientation through scipy, x-y-z-w); the
  goal is clipped to the goal space in `step`, not at reset.
- reward (v2), with s = (2, 2, 1): in_place = tolerance(|s (mug - goal)|, (0, 0.05),
  margin=|s (mug_init - goal)|, long_tail); object_grasped = `_gripper_caging_reward(action, mug,
  object_reach_radius=0.04, obj_radius=0.02, pad_success_thresh=0.05, xz_thresh=0.05,
  desired_gripper_effort=0.7, medium_density=True)`; reward = hamacher(object_grasped, in_place);
  if |tcp - mug| < 0.04 and the gripper opening > 0: reward += 1 + 5 in_place; reward = 10 once
  |s (mug - goal)| < 0.05.
- success: |mug - goal| <= 0.07 (unscaled).

Oddities kept as metaworld has them:
- `_set_obj_xyz` zeroes qvel[9:15], which are arm and finger dofs (the mug's free joint owns
  qvel[0:6]): the mug keeps the velocity it settled with during `_reset_hand`, four arm joints
  and the fingers start at rest;
- the mug's initial position `obj_init_pos` is the random vector (z in +-1 mm), not where the mug
  ends up; the caging and in-place margins use it;
- the reward reads the mug from the clipped observation and the goal from `_target_pos`
  (unclipped); the caging term reads the raw gripper action (clamped to [0, 1] inside);
  `init_tcp` is the tcp of the last `_reset_hand` step's kinematics;
- the reward's 10-override uses the xy-doubled distance (< 0.05), success the plain one (<= 0.07);
- metaworld's `reset` runs `reset_model` twice (around `mj_resetData`), so `_reset_hand` settles
  with the machine where the first call put it; the settled state is the same for every machine
  position in its range (nothing touches the machine while the hand settles; the test checks it
  bit for bit), so it is computed once with the XML's machine position;
- `model.site("mug_goal").pos` also follows the goal, and `step` moves site "coffee_goal" to it;
  neither enters the observation, reward or physics, so neither is reproduced.
"""

import numpy as np
import warp as wp

from bitterwarp.tasks import metaworld as mw

_TARGET_RADIUS = 0.05
_SUCCESS_RADIUS = 0.07
MACHINE_OFFSET = (0.0, 0.22, 0.0)  # the machine's body position from the goal


@wp.kernel(enable_backward=False)
def _place(
  # Model:
  machine_body: int,
  machine_offset: wp.vec3,
  # Data in:
  slots_in: wp.array[bool],
  rand_vec_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  goal_out: wp.array[wp.vec3],
  obj_init_out: wp.array[wp.vec3],
  body_pos_out: wp.array2d[wp.vec3],
):
  """`reset_model` after `_reset_hand`: mug to v[0:3] (qpos[0:3]), goal v[3:6], machine behind it."""
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  mug = wp.vec3(rand_vec_in[worldid, 0], rand_vec_in[worldid, 1], rand_vec_in[worldid, 2])
  goal = wp.vec3(rand_vec_in[worldid, 3], rand_vec_in[worldid, 4], rand_vec_in[worldid, 5])
  for i in range(3):
    qpos_out[worldid, i] = mug[i]
  for i in range(9, 15):
    qvel_out[worldid, i] = 0.0  # metaworld's qvel[9:15] (arm and fingers), not the mug's
  goal_out[worldid] = goal
  obj_init_out[worldid] = mug
  body_pos_out[worldid, machine_body] = goal + machine_offset


@wp.kernel(enable_backward=False)
def _machine_geoms(
  # Model:
  machine_body: int,
  body_pos: wp.array2d[wp.vec3],
  geom_ids: wp.array[int],
  geom_offset: wp.array[wp.vec3],
  # Data out:
  geom_xpos_out: wp.array2d[wp.vec3],
):
  """The machine's static geoms at the world's machine position (mujoco_warp's kinematics skips them)."""
  worldid, k = wp.tid()
  geom_xpos_out[worldid, geom_ids[k]] = body_pos[worldid % body_pos.shape[0], machine_body] + geom_offset[k]


@wp.kernel(enable_backward=False)
def _reward(
  # Model:
  tcp_sites: wp.vec2i,
  pad_bodies: wp.vec2i,
  init_tcp: wp.vec3,
  # Data in:
  xpos_in: wp.array2d[wp.vec3],
  site_xpos_in: wp.array2d[wp.vec3],
  action_in: wp.array2d[float],
  obs_in: wp.array2d[float],
  goal_in: wp.array[wp.vec3],
  obj_init_in: wp.array[wp.vec3],
  # Data out:
  reward_out: wp.array[float],
  success_out: wp.array[float],
):
  worldid = wp.tid()
  obj = wp.vec3(obs_in[worldid, 4], obs_in[worldid, 5], obs_in[worldid, 6])
  tcp_opened = obs_in[worldid, 3]
  tcp = mw.tcp_center(tcp_sites, worldid, site_xpos_in)
  target = goal_in[worldid]
  obj_init = obj_init_in[worldid]
  scale = wp.vec3(2.0, 2.0, 1.0)
  target_to_obj = wp.length(wp.cw_mul(obj - target, scale))
  target_to_obj_init = wp.length(wp.cw_mul(obj_init - target, scale))
  in_place = mw.long_tail(target_to_obj, 0.0, _TARGET_RADIUS, target_to_obj_init)
  tcp_to_obj = wp.length(obj - tcp)
  object_grasped = mw.gripper_caging_reward(
    action_in[worldid, 3],
    obj,
    obj_init,
    init_tcp,
    tcp,
    xpos_in[worldid, pad_bodies[0]],
    xpos_in[worldid, pad_bodies[1]],
    0.02,
    0.05,
    0.04,
    0.05,
    0.7,
    False,
    True,
  )
  reward = mw.hamacher_product(object_grasped, in_place)
  if tcp_to_obj < 0.04 and tcp_opened > 0.0:
    reward += 1.0 + 5.0 * in_place
  if target_to_obj < _TARGET_RADIUS:
    reward = 10.0
  reward_out[worldid] = reward
  success = float(0.0)
  if wp.length(obj - target) <= _SUCCESS_RADIUS:
    success = 1.0
  success_out[worldid] = success


class CoffeePush(mw.MetaWorldTask):
  ENV = "coffee-push-v3"
  XML = "sawyer_xyz/sawyer_coffee.xml"
  HAND_LOW = (-0.5, 0.40, 0.05)
  HAND_HIGH = (0.5, 1.0, 0.5)
  HAND_INIT_POS = (0.0, 0.4, 0.2)
  RAND_LOW = (-0.1, 0.55, -0.001, -0.05, 0.7, -0.001)
  RAND_HIGH = (0.1, 0.65, 0.001, 0.05, 0.75, 0.001)
  GOAL_LOW = (-0.05, 0.7, -0.001)
  GOAL_HIGH = (0.05, 0.75, 0.001)
  REJECT_DIST = 0.15
  OBJECTS = (mw.Obj(("body", "obj"), ("geom_xmat", "mug")),)

  def __init__(self, name: str, **kw):
    super().__init__(name, **kw)
    m, s = self.model, self.settled
    self.machine_body = self.ids("body", "coffee_machine")[0]
    # The machine's geoms that mujoco_warp treats as static (its `_geom_local_to_global` test),
    # with their offsets from the machine body in the XML's layout.
    root = self.machine_body
    static = (m.body_rootid == root) & (m.body_weldid == 0) & (m.body_mocapid[m.body_rootid] == -1)
    self.machine_geoms = np.flatnonzero(static[m.geom_bodyid]).astype(np.int32)
    self.machine_geom_offset = s.geom_xpos[self.machine_geoms] - s.xpos[root]

  def put_model_kwargs(self, nworld: int) -> dict:
    """The machine's body position is a per-world model field."""
    return {"batch_sizes": {"body_pos": nworld}}

  def prepare(self, world) -> None:
    super().prepare(world)
    dev = world.device
    self.keep(
      world,
      machine_geoms=wp.array(self.machine_geoms, dtype=int, device=dev),
      machine_geom_offset=wp.array(self.machine_geom_offset.astype(np.float32), dtype=wp.vec3, device=dev),
    )
    # The world's table is the model's; the pool's holds each slot's next episode.
    self.buffers(world).body_pos = world.m.body_pos
    table = np.tile(self.model.body_pos.astype(np.float32), (world.nworld, 1, 1))
    self.buffers(world.pool).body_pos = wp.array(table, dtype=wp.vec3, device=dev)

  def state_arrays(self, world):
    return {**super().state_arrays(world), "mw_body_pos": world.m.body_pos}

  def reset_pairs(self, world):
    return [*super().reset_pairs(world), (self.buffers(world.pool).body_pos, world.m.body_pos)]

  def apply_action(self, world) -> None:
    super().apply_action(world)
    k = self.kept(world)
    wp.launch(
      _machine_geoms,
      dim=(world.nworld, self.machine_geoms.size),
      inputs=[self.machine_body, world.m.body_pos, k.machine_geoms, k.machine_geom_offset],
      outputs=[world.d.geom_xpos],
      device=world.device,
    )

  def place(self, world, slots, b):
    model = [self.machine_body, wp.vec3(*MACHINE_OFFSET)]
    mw.launch_place(world, _place, model, slots, b, outputs=[b.body_pos])

  def reward(self, world):
    self.launch_reward(world, _reward)
