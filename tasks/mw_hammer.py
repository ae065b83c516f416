"""MetaWorld `hammer-v3` (goal observable): pick up a hammer and drive a nail into a box.

Source: metaworld/envs/sawyer_hammer_v3.py (metaworld 3.1.1), reward_function_version "v2"
(the default), as `ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["hammer-v3-goal-observable"]` builds it.
- model: sawyer_xyz/sawyer_hammer.xml; hand_low (-0.5, 0.40, 0.05), hand_high (0.5, 1, 0.5)
  (also the mocap bounds); hand_init_pos (0, 0.4, 0.2).
- reset: random vector on (-0.1, 0.4, 0)-(0.1, 0.5, 0): the hammer's free joint (qpos[9:12],
  qvel[9:15] = 0) goes there, and it is `obj_init_pos`. The goal is the box's site "goal",
  (0.24, 0.74, 0.11), the same every episode.
- observation: body "hammer" position and quaternion (w, x, y, z), then body "nail_link"
  position and quaternion; the goal is clipped to (0.2399, 0.7399, 0.109)-(0.2401, 0.7401, 0.111)
  in `step`, not at reset.
- reward (v2): hammer = obs[4:7]; head = hammer + (0.16, 0.06, 0); the caging term sees the
  hammer with its x snapped to the hand's x when |hammer_x - hand_x| < 0.07 (half the handle);
  quat = max(1 - |obs[7:11] - (1, 0, 0, 0)| / 0.4, 0); grab = `_gripper_caging_reward(action,
  snapped, object_reach_radius=0.01, obj_radius=0.015, pad_success_thresh=0.02, xz_thresh=0.01,
  high_density=True)`; in_place = 0.1 [head_z > 0.02] + 0.9 tolerance(|goal - head|, (0, 0.02),
  margin=0.2, long_tail); reward = (2 grab + 6 in_place) quat; reward = 10 when the nail's slide
  joint qpos > 0.09 and the reward is > 5.
- success: NailSlideJoint qpos > 0.09.

Oddities kept as metaworld has them:
- the head is the hammer's body position plus a fixed world-frame offset, whatever the hammer's
  orientation; `lifted` tests that point's height;
- the orientation term compares the w-x-y-z quaternion to (1, 0, 0, 0) entry by entry, so it is
  sign sensitive (q and -q score differently);
- the caging term's object is the x-snapped hammer, but its margins use `obj_init_pos`, the
  unsnapped random vector with z = 0, and `init_tcp`, the tcp of the last `_reset_hand` step's
  kinematics (one step behind the settled qpos);
- the hammer starts with its body origin at z = 0 (the random vector's z range is [0, 0]), so
  its handle and head sink into the table and the first physics steps push them out; it keeps
  the orientation `_reset_hand` left it in (only qpos[9:12] is set), and the nail keeps its
  settled slide position and velocity;
- success reads the nail's joint from the simulation, not the observation, and the reward's
  override to 10 also needs the shaped reward above 5: success does not always pay 10;
- the reward reads the hand and the hammer from the clipped observation, the goal from
  `_target_pos` (unclipped) and the tcp and pads from the simulation;
- `reset_model` sets the box's `body_pos` to (0.24, 0.85, 0), its XML value (no model change),
  and reads the goal from the last `_reset_hand` step's kinematics (the box is static, so it
  is exact); `nail_init_pos`, `hammerHeight`, `heightTarget` and `maxHammerDist` are for the v1
  reward only.
"""

import numpy as np
import warp as wp

from bitterwarp.tasks import metaworld as mw

_HANDLE_HALF = 0.14 / 2.0  # HAMMER_HANDLE_LENGTH / 2
_HEAD_OFFSET = wp.constant(wp.vec3(0.16, 0.06, 0.0))
_SUCCESS_NAIL = 0.09


@wp.kernel(enable_backward=False)
def _place(
  # Model:
  obj_qposadr: int,
  obj_dofadr: int,
  goal: wp.vec3,
  # Data in:
  slots_in: wp.array[bool],
  rand_vec_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  goal_out: wp.array[wp.vec3],
  obj_init_out: wp.array[wp.vec3],
):
  """`_set_hammer_xyz(rand_vec)`: position only, the settled orientation stays; fixed goal."""
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  obj = wp.vec3(rand_vec_in[worldid, 0], rand_vec_in[worldid, 1], rand_vec_in[worldid, 2])
  mw.set_obj_xyz(obj_qposadr, obj_dofadr, worldid, obj, goal, qpos_out, qvel_out, goal_out, obj_init_out)


@wp.kernel(enable_backward=False)
def _reward(
  # Model:
  tcp_sites: wp.vec2i,
  pad_bodies: wp.vec2i,
  init_tcp: wp.vec3,
  nail_qposadr: int,
  # Data in:
  xpos_in: wp.array2d[wp.vec3],
  site_xpos_in: wp.array2d[wp.vec3],
  action_in: wp.array2d[float],
  obs_in: wp.array2d[float],
  goal_in: wp.array[wp.vec3],
  obj_init_in: wp.array[wp.vec3],
  qpos_in: wp.array2d[float],
  # Data out:
  reward_out: wp.array[float],
  success_out: wp.array[float],
):
  worldid = wp.tid()
  hand_x = obs_in[worldid, 0]
  hammer = wp.vec3(obs_in[worldid, 4], obs_in[worldid, 5], obs_in[worldid, 6])
  head = hammer + _HEAD_OFFSET
  snapped = hammer
  if wp.abs(hammer[0] - hand_x) < _HANDLE_HALF:
    snapped[0] = hand_x
  # `_reward_quat`: distance of the w-x-y-z quaternion to the laid-down (1, 0, 0, 0).
  dq = wp.vec4(obs_in[worldid, 7] - 1.0, obs_in[worldid, 8], obs_in[worldid, 9], obs_in[worldid, 10])
  reward_quat = wp.max(1.0 - wp.length(dq) / 0.4, 0.0)
  reward_grab = mw.gripper_caging_reward(
    action_in[worldid, 3],
    snapped,
    obj_init_in[worldid],
    init_tcp,
    mw.tcp_center(tcp_sites, worldid, site_xpos_in),
    xpos_in[worldid, pad_bodies[0]],
    xpos_in[worldid, pad_bodies[1]],
    0.015,
    0.02,
    0.01,
    0.01,
    1.0,
    True,
    False,
  )
  # `_reward_pos`
  lifted = float(0.0)
  if head[2] > 0.02:
    lifted = 1.0
  in_place = 0.1 * lifted + 0.9 * mw.long_tail(wp.length(goal_in[worldid] - head), 0.0, 0.02, 0.2)
  reward = (2.0 * reward_grab + 6.0 * in_place) * reward_quat
  success = float(0.0)
  if qpos_in[worldid, nail_qposadr] > _SUCCESS_NAIL:
    success = 1.0
    if reward > 5.0:
      reward = 10.0
  reward_out[worldid] = reward
  success_out[worldid] = success


class Hammer(mw.MetaWorldTask):
  ENV = "hammer-v3"
  XML = "sawyer_xyz/sawyer_hammer.xml"
  HAND_LOW = (-0.5, 0.40, 0.05)
  HAND_HIGH = (0.5, 1.0, 0.5)
  HAND_INIT_POS = (0.0, 0.4, 0.2)
  RAND_LOW = (-0.1, 0.4, 0.0)
  RAND_HIGH = (0.1, 0.5, 0.0)
  GOAL_LOW = (0.2399, 0.7399, 0.109)
  GOAL_HIGH = (0.2401, 0.7401, 0.111)
  OBJECTS = (
    mw.Obj(("body", "hammer"), ("body", "hammer")),
    mw.Obj(("body", "nail_link"), ("body", "nail_link")),
  )

  def __init__(self, name: str, **kw):
    super().__init__(name, **kw)
    m = self.model
    # The hammer's free joint is metaworld's hard-coded qpos[9:12] / qvel[9:15].
    jnt = int(m.body_jntadr[self.ids("body", "hammerbody")[0]])
    assert (m.jnt_qposadr[jnt], m.jnt_dofadr[jnt]) == (9, 9), "hammer's free joint moved"
    self.nail_qposadr = int(m.jnt_qposadr[self.ids("joint", "NailSlideJoint")[0]])
    # `_target_pos = _get_site_pos("goal")` right after `_reset_hand`.
    self.goal = self.settled.site_xpos[self.ids("site", "goal")[0]].copy()

  def place(self, world, slots, b):
    mw.launch_place(world, _place, [9, 9, wp.vec3(*self.goal.astype(np.float32))], slots, b)

  def reward(self, world):
    self.launch_reward(world, _reward, model=[self.nail_qposadr], data=[world.d.qpos])
