"""MetaWorld `sweep-v3` (goal observable): sweep a block sideways off the table's edge.

Source: metaworld/envs/sawyer_sweep_v3.py (metaworld 3.1.1), reward_function_version "v2"
(the default), as `ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["sweep-v3-goal-observable"]` builds it.
- model: sawyer_xyz/sawyer_sweep_v3.xml; hand_low (-0.5, 0.40, 0.05), hand_high (0.5, 1, 0.5)
  (also the mocap bounds); hand_init_pos (0, 0.6, 0.2).
- reset: random vector on (-0.1, 0.6, 0.02)-(0.1, 0.7, 0.02); the block's free joint (qpos[9:12],
  qvel[9:15] = 0) goes to obj_init = (v0, v1, 0.02), the goal is (0.5, v1, 0.01).
- observation: body "obj" position and quaternion (w, x, y, z); the goal is clipped to
  (0.49, 0.6, 0)-(0.51, 0.7, 0.02) in `step`, not at reset.
- reward (v2): in_place = tolerance(|obj - goal|, (0, 0.05), margin=|obj_init - goal|,
  long_tail); object_grasped = sweep's own `_gripper_caging_reward(action, obj, 0.02)`;
  reward = 2 object_grasped + 6 hamacher(object_grasped, in_place); reward = 10 once
  |obj - goal| < 0.05.
  sweep's caging: per pad, caging = tolerance(d, (0.02, 0.05), margin, long_tail) and gripping =
  tolerance(d, (0.02, 0.03), margin, long_tail) with d = left_pad_y - obj_y (left),
  obj_y - right_pad_y (right) and margin = ||obj_y - init_pad_y| - 0.05|; x_z = tolerance(
  |tcp - obj| in x-z, (0, 0.005), margin=|obj_init - init_tcp| in x-z - 0.005, long_tail);
  caging = hamacher(hamacher(caging_r, caging_l), x_z); gripping = hamacher(gripping_r,
  gripping_l) if caging > 0.95 else 0; object_grasped = (caging + gripping) / 2.
- success: |obj - goal| <= 0.05.

Oddities kept as metaworld has them:
- `init_left_pad`/`init_right_pad` are `get_body_com` results taken in `SawyerXYZEnv.__init__`:
  live views of `data.xpos`, never copied, so the "initial" pads are the current pads and each
  margin is ||obj_y - pad_y| - 0.05|, which moves with the pads (0 where a pad is 5 cm from the
  block, where that pad's terms drop to 0 outside their bounds);
- sweep's caging ignores the gripper action (the grip command never enters the reward), and its
  pad, reach and x-z arguments: the thresholds are hard-coded;
- the goal's x (0.5) and z (0.01) are fixed and its y is the block's; `obj_init`'s z is
  `init_config`'s 0.02, the body origin, which puts the block's bottom 2 cm above the table,
  so it drops at the start of every episode;
- the reward reads the block from the clipped observation (unbounded there), the goal from
  `_target_pos` (unclipped), the tcp and pads from the simulation; `init_tcp` is the tcp of the
  last `_reset_hand` step's kinematics (one step behind the settled qpos);
- success uses `<=`, the reward's override `<`; `objHeight`, `heightTarget`, `maxReachDist`,
  `maxPushDist` and `maxPlacingDist` are for the v1 reward only; moving the "goal" site is
  visual only.
"""

import warp as wp

from bitterwarp.tasks import metaworld as mw

_TARGET_RADIUS = 0.05
_OBJ_RADIUS = 0.02
_PAD_SUCCESS_MARGIN = 0.05
_GRIP_SUCCESS_MARGIN = _OBJ_RADIUS + 0.01
_XZ_SUCCESS_MARGIN = 0.005
_GOAL_X, _GOAL_Z = 0.5, 0.01  # `self.goal`'s x and z
_OBJ_Z = 0.02  # `init_config["obj_init_pos"][2]`


@wp.kernel(enable_backward=False)
def _place(
  # Model:
  obj_qposadr: int,
  obj_dofadr: int,
  # Data in:
  slots_in: wp.array[bool],
  rand_vec_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  goal_out: wp.array[wp.vec3],
  obj_init_out: wp.array[wp.vec3],
):
  """obj_init = (v0, v1, 0.02), goal = (0.5, v1, 0.01); `_set_obj_xyz(obj_init)`."""
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  obj = wp.vec3(rand_vec_in[worldid, 0], rand_vec_in[worldid, 1], _OBJ_Z)
  goal = wp.vec3(_GOAL_X, obj[1], _GOAL_Z)
  mw.set_obj_xyz(obj_qposadr, obj_dofadr, worldid, obj, goal, qpos_out, qvel_out, goal_out, obj_init_out)


@wp.func
def _caging(
  obj: wp.vec3,
  obj_init: wp.vec3,
  init_tcp: wp.vec3,
  tcp: wp.vec3,
  left_pad: wp.vec3,
  right_pad: wp.vec3,
) -> float:
  """`SawyerSweepEnvV3._gripper_caging_reward`, its "initial" pads being the current ones."""
  d_left = left_pad[1] - obj[1]
  d_right = obj[1] - right_pad[1]
  margin_right = wp.abs(wp.abs(obj[1] - right_pad[1]) - _PAD_SUCCESS_MARGIN)
  margin_left = wp.abs(wp.abs(obj[1] - left_pad[1]) - _PAD_SUCCESS_MARGIN)
  caging_right = mw.long_tail(d_right, _OBJ_RADIUS, _PAD_SUCCESS_MARGIN, margin_right)
  caging_left = mw.long_tail(d_left, _OBJ_RADIUS, _PAD_SUCCESS_MARGIN, margin_left)
  gripping_right = mw.long_tail(d_right, _OBJ_RADIUS, _GRIP_SUCCESS_MARGIN, margin_right)
  gripping_left = mw.long_tail(d_left, _OBJ_RADIUS, _GRIP_SUCCESS_MARGIN, margin_left)
  y_caging = mw.hamacher_product(caging_right, caging_left)
  y_gripping = mw.hamacher_product(gripping_right, gripping_left)
  dx, dz = tcp[0] - obj[0], tcp[2] - obj[2]
  dx0, dz0 = obj_init[0] - init_tcp[0], obj_init[2] - init_tcp[2]
  xz_margin = wp.sqrt(dx0 * dx0 + dz0 * dz0) - _XZ_SUCCESS_MARGIN
  x_z_caging = mw.long_tail(wp.sqrt(dx * dx + dz * dz), 0.0, _XZ_SUCCESS_MARGIN, xz_margin)
  caging = mw.hamacher_product(y_caging, x_z_caging)
  gripping = float(0.0)
  if caging > 0.95:
    gripping = y_gripping
  return (caging + gripping) / 2.0


@wp.kernel(enable_backward=False)
def _reward(
  # Model:
  tcp_sites: wp.vec2i,
  pad_bodies: wp.vec2i,
  init_tcp: wp.vec3,
  # Data in:
  xpos_in: wp.array2d[wp.vec3],
  site_xpos_in: wp.array2d[wp.vec3],
  obs_in: wp.array2d[float],
  goal_in: wp.array[wp.vec3],
  obj_init_in: wp.array[wp.vec3],
  # Data out:
  reward_out: wp.array[float],
  success_out: wp.array[float],
):
  worldid = wp.tid()
  obj = wp.vec3(obs_in[worldid, 4], obs_in[worldid, 5], obs_in[worldid, 6])
  target = goal_in[worldid]
  obj_init = obj_init_in[worldid]
  tcp = mw.tcp_center(tcp_sites, worldid, site_xpos_in)
  obj_to_target = wp.length(obj - target)
  in_place = mw.long_tail(obj_to_target, 0.0, _TARGET_RADIUS, wp.length(obj_init - target))
  object_grasped = _caging(
    obj, obj_init, init_tcp, tcp, xpos_in[worldid, pad_bodies[0]], xpos_in[worldid, pad_bodies[1]]
  )
  reward = 2.0 * object_grasped + 6.0 * mw.hamacher_product(object_grasped, in_place)
  if obj_to_target < _TARGET_RADIUS:
    reward = 10.0
  reward_out[worldid] = reward
  success = float(0.0)
  if obj_to_target <= _TARGET_RADIUS:
    success = 1.0
  success_out[worldid] = success


class Sweep(mw.MetaWorldTask):
  ENV = "sweep-v3"
  XML = "sawyer_xyz/sawyer_sweep_v3.xml"
  HAND_LOW = (-0.5, 0.40, 0.05)
  HAND_HIGH = (0.5, 1.0, 0.5)
  HAND_INIT_POS = (0.0, 0.6, 0.2)
  RAND_LOW = (-0.1, 0.6, 0.02)
  RAND_HIGH = (0.1, 0.7, 0.02)
  GOAL_LOW = (0.49, 0.6, 0.0)
  GOAL_HIGH = (0.51, 0.7, 0.02)
  OBJECTS = (mw.Obj(("body", "obj"), ("body", "obj")),)

  def __init__(self, name: str, **kw):
    super().__init__(name, **kw)
    m = self.model
    jnt = int(m.body_jntadr[self.ids("body", "obj")[0]])
    assert (m.jnt_qposadr[jnt], m.jnt_dofadr[jnt]) == (9, 9), "the block's free joint moved"

  def place(self, world, slots, b):
    mw.launch_place(world, _place, [9, 9], slots, b)

  def reward(self, world):
    self.launch_reward(world, _reward, action=False)  # sweep's caging ignores the gripper action
