"""MetaWorld `stick-pull-v3` (goal observable): hook a stick into a thermos' handle and pull it.

Source: metaworld/envs/sawyer_stick_pull_v3.py (metaworld 3.1.1), reward_function_version "v2"
(the default), as `ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["stick-pull-v3-goal-observable"]` builds it.
- model: sawyer_xyz/sawyer_stick_obj.xml; hand_low (-0.5, 0.35, 0.05), hand_high (0.5, 1, 0.5)
  (also the mocap bounds); hand_init_pos (0, 0.6, 0.2).
- reset: random vector on stick (-0.1, 0.55, 0)-(0, 0.65, 0.001) x goal (0.35, 0.45, 0.0199)-
  (0.45, 0.55, 0.0201), redrawn while |stick_xy - goal_xy| < 0.1 (never: the boxes are 0.35 apart
  in x). The stick's free joint (qpos[9:12]) goes to stick_init = (v0, v1, 0.02), with qvel[9:15]
  = 0; the thermos' slide joints (qpos[16:18]) go to (0, 0.09); the goal is (v3, v4, 0.02).
- observation: the stick (body "stick" position, its body xmat through scipy, x-y-z-w) and the
  thermos handle (site "insertion" position, quaternion zeros); the goal is clipped to the goal
  space (z in [0.0199, 0.0201]) in `step`, not at reset.
- reward (v2), with container = handle + (0.05, 0, 0) and s = (1, 1, 2):
  stick_in_place = tolerance(|s (stick - container)|, (0, 0.05), margin=|s (stick_init -
  container_init)|), stick_in_place_2 = tolerance(|stick - goal|, (0, 0.05), margin=|stick_init -
  goal|), container_in_place = tolerance(|container - goal|, (0, 0.05), margin=|obj_init - goal|),
  all long_tail; object_grasped = `_gripper_caging_reward(action, stick, obj_radius=0.014,
  pad_success_thresh=0.05, object_reach_radius=0.01, xz_thresh=0.01, high_density=True)`, or 1
  when grasped (|tcp - stick| < 0.02, gripper opening > 0 and stick z - 0.01 > stick_init z);
  reward = hamacher(object_grasped, stick_in_place); when grasped: 1 + that + 5 stick_in_place;
  when grasped and inserted: 1 + that + 5 + 2 stick_in_place_2 + container_in_place, and 10 if
  also |handle - goal| <= 0.12. Inserted: stick_end x >= handle x, |dy| <= 0.04, |dz| <= 0.06
  (site "stick_end" against the handle).
- success: |handle - goal| <= 0.12 and inserted (no grasp needed).

Oddities kept as metaworld has them:
- `obj_init_pos` is `get_body_com("object")`: the thermos' static parent body at (0.2, 0.6, 0),
  not the sliding thermos nor its handle. The caging term's margins (`self.obj_init_pos`) and
  container_init = obj_init + (0.05, 0, 0) use it, although the caging is about the stick;
  container_in_place's margin uses obj_init without the 0.05 offset;
- `_set_obj_xyz` zeroes qvel[16:18], which is only qvel[16] (the y slide; nv = 17): the x slide
  keeps the velocity it settled with during `_reset_hand`;
- the random vector's z entries are drawn and ignored: stick and goal sit at
  `init_config["stick_init_pos"][2]` = 0.02; the stick's orientation is the one it settled with;
- the reward reads stick and handle from the clipped observation (whose object entries have
  infinite bounds), "stick_end" from the data and the goal from `_target_pos` (unclipped); the
  caging term reads the raw gripper action (clamped to [0, 1] inside); `init_tcp` is the tcp of
  the last `_reset_hand` step's kinematics;
- `model.site("goal").pos` follows the goal (and `step` moves the site there); it enters neither
  the observation, the reward nor the physics, so it is not reproduced.
"""

import numpy as np
import warp as wp

from bitterwarp.tasks import metaworld as mw

_TARGET_RADIUS = 0.05
_HANDLE_RADIUS = 0.12
STICK_Z = 0.02  # init_config["stick_init_pos"][2]
THERMOS_QPOS = (0.0, 0.09)  # obj_init_qpos: the thermos' slide joints at reset
EP_STICK_INIT = 0  # columns 0:3 of Buffers.ep: stick_init_pos


@wp.kernel(enable_backward=False)
def _place(
  # Model:
  stick_z: float,
  thermos_qpos: wp.vec2,
  obj_init: wp.vec3,
  # Data in:
  slots_in: wp.array[bool],
  rand_vec_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  goal_out: wp.array[wp.vec3],
  obj_init_out: wp.array[wp.vec3],
  ep_out: wp.array2d[float],
):
  """`reset_model` after `_reset_hand`: `_set_stick_xyz`, `_set_obj_xyz`, goal and episode constants."""
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  stick = wp.vec3(rand_vec_in[worldid, 0], rand_vec_in[worldid, 1], stick_z)
  for i in range(3):
    qpos_out[worldid, 9 + i] = stick[i]
    ep_out[worldid, EP_STICK_INIT + i] = stick[i]
  for i in range(9, 15):
    qvel_out[worldid, i] = 0.0
  qpos_out[worldid, 16] = thermos_qpos[0]
  qpos_out[worldid, 17] = thermos_qpos[1]
  qvel_out[worldid, 16] = 0.0  # metaworld's qvel[16:18] with nv = 17: the y slide only
  goal_out[worldid] = wp.vec3(rand_vec_in[worldid, 3], rand_vec_in[worldid, 4], stick_z)
  obj_init_out[worldid] = obj_init


@wp.func
def _stick_is_inserted(handle: wp.vec3, end_of_stick: wp.vec3) -> bool:
  return (
    end_of_stick[0] >= handle[0]
    and wp.abs(end_of_stick[1] - handle[1]) <= 0.040
    and wp.abs(end_of_stick[2] - handle[2]) <= 0.060
  )


@wp.kernel(enable_backward=False)
def _reward(
  # Model:
  tcp_sites: wp.vec2i,
  pad_bodies: wp.vec2i,
  init_tcp: wp.vec3,
  stick_end_site: int,
  # Data in:
  xpos_in: wp.array2d[wp.vec3],
  site_xpos_in: wp.array2d[wp.vec3],
  action_in: wp.array2d[float],
  obs_in: wp.array2d[float],
  goal_in: wp.array[wp.vec3],
  obj_init_in: wp.array[wp.vec3],
  ep_in: wp.array2d[float],
  # Data out:
  reward_out: wp.array[float],
  success_out: wp.array[float],
):
  worldid = wp.tid()
  tcp = mw.tcp_center(tcp_sites, worldid, site_xpos_in)
  stick = wp.vec3(obs_in[worldid, 4], obs_in[worldid, 5], obs_in[worldid, 6])
  handle = wp.vec3(obs_in[worldid, 11], obs_in[worldid, 12], obs_in[worldid, 13])
  end_of_stick = site_xpos_in[worldid, stick_end_site]
  offset = wp.vec3(0.05, 0.0, 0.0)
  container = handle + offset
  obj_init = obj_init_in[worldid]
  container_init = obj_init + offset
  stick_init = wp.vec3(
    ep_in[worldid, EP_STICK_INIT], ep_in[worldid, EP_STICK_INIT + 1], ep_in[worldid, EP_STICK_INIT + 2]
  )
  tcp_opened = obs_in[worldid, 3]
  target = goal_in[worldid]
  tcp_to_stick = wp.length(stick - tcp)
  handle_to_target = wp.length(handle - target)
  yz_scaling = wp.vec3(1.0, 1.0, 2.0)
  stick_to_container = wp.length(wp.cw_mul(stick - container, yz_scaling))
  stick_in_place_margin = wp.length(wp.cw_mul(stick_init - container_init, yz_scaling))
  stick_in_place = mw.long_tail(stick_to_container, 0.0, _TARGET_RADIUS, stick_in_place_margin)
  stick_to_target = wp.length(stick - target)
  stick_in_place_2 = mw.long_tail(stick_to_target, 0.0, _TARGET_RADIUS, wp.length(stick_init - target))
  container_to_target = wp.length(container - target)
  container_in_place = mw.long_tail(container_to_target, 0.0, _TARGET_RADIUS, wp.length(obj_init - target))
  object_grasped = mw.gripper_caging_reward(
    action_in[worldid, 3],
    stick,
    obj_init,
    init_tcp,
    tcp,
    xpos_in[worldid, pad_bodies[0]],
    xpos_in[worldid, pad_bodies[1]],
    0.014,
    0.05,
    0.01,
    0.01,
    1.0,
    True,
    False,
  )
  grasp_success = tcp_to_stick < 0.02 and tcp_opened > 0.0 and stick[2] - 0.01 > stick_init[2]
  if grasp_success:
    object_grasped = 1.0
  in_place_and_object_grasped = mw.hamacher_product(object_grasped, stick_in_place)
  reward = in_place_and_object_grasped
  inserted = _stick_is_inserted(handle, end_of_stick)
  if grasp_success:
    reward = 1.0 + in_place_and_object_grasped + 5.0 * stick_in_place
    if inserted:
      reward = 1.0 + in_place_and_object_grasped + 5.0 + 2.0 * stick_in_place_2 + container_in_place
      if handle_to_target <= _HANDLE_RADIUS:
        reward = 10.0
  reward_out[worldid] = reward
  success = float(0.0)
  if handle_to_target <= _HANDLE_RADIUS and inserted:
    success = 1.0
  success_out[worldid] = success


class StickPull(mw.MetaWorldTask):
  ENV = "stick-pull-v3"
  XML = "sawyer_xyz/sawyer_stick_obj.xml"
  HAND_LOW = (-0.5, 0.35, 0.05)
  HAND_HIGH = (0.5, 1.0, 0.5)
  HAND_INIT_POS = (0.0, 0.6, 0.2)
  RAND_LOW = (-0.1, 0.55, 0.0, 0.35, 0.45, 0.0199)
  RAND_HIGH = (0.0, 0.65, 0.001, 0.45, 0.55, 0.0201)
  GOAL_LOW = (0.35, 0.45, 0.0199)
  GOAL_HIGH = (0.45, 0.55, 0.0201)
  REJECT_DIST = 0.1
  OBJECTS = (
    mw.Obj(("body", "stick"), ("body_xmat", "stick")),
    mw.Obj(("site", "insertion"), ("zero", "")),
  )
  EP_FIELDS = ("stick_init_x", "stick_init_y", "stick_init_z")

  def __init__(self, name: str, **kw):
    super().__init__(name, **kw)
    self.stick_end_site = self.ids("site", "stick_end")[0]
    # `get_body_com("object")`: a static body, so the settled kinematics hold it.
    self.obj_init = self.settled.xpos[self.ids("body", "object")[0]].copy()

  def place(self, world, slots, b):
    model = [STICK_Z, wp.vec2(*THERMOS_QPOS), wp.vec3(*self.obj_init.astype(np.float32))]
    mw.launch_place(world, _place, model, slots, b, outputs=[b.ep])

  def reward(self, world):
    self.launch_reward(world, _reward, model=[self.stick_end_site], data=[self.buffers(world).ep])
