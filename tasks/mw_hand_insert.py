"""MetaWorld `hand-insert-v3` (goal observable): push a block into a hole in the table.

Source: metaworld/envs/sawyer_hand_insert_v3.py (metaworld 3.1.1), reward_function_version "v2"
(the default), as `ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["hand-insert-v3-goal-observable"]` builds it.
- model: sawyer_xyz/sawyer_table_with_hole.xml; hand_low (-0.5, 0.40, -0.15), hand_high
  (0.5, 1, 0.5) (also the mocap bounds: the hand may go below the table top, into the hole);
  hand_init_pos (0, 0.6, 0.2) as a float32 array.
- reset: random vector on obj (-0.1, 0.6, 0.05)-(0.1, 0.7, 0.05) x goal (-0.04, 0.8, -0.0201)-
  (0.04, 0.88, -0.0199), redrawn while |obj_xy - goal_xy| < 0.15. The block goes to
  (v0, v1, 0.05) (`_set_obj_xyz`: qpos[9:12], qvel[9:15] = 0), 2 cm below its resting height
  (0.07): every episode starts with the block half sunk into the table top, and the contact
  pushes it up over about 10 steps; the goal is (v3, v4, v5), inside the hole.
- observation: the block (body "obj" position and `xquat`, w-x-y-z); the goal is clipped to the
  goal space in `step`, not at reset.
- reward (v2): in_place = tolerance(|obj - goal|, (0, 0.05), margin=|obj_init - goal|,
  long_tail); object_grasped = `_gripper_caging_reward(action, obj, object_reach_radius=0.01,
  obj_radius=0.015, pad_success_thresh=0.05, xz_thresh=0.005, high_density=True)`;
  reward = hamacher_product(object_grasped, in_place); if |tcp - obj| < 0.02 and the gripper
  opening > 0: reward += 1 + 7 in_place; reward = 10 once |obj - goal| < 0.05. The kernel is
  push's but for that combination (`metaworld.object_to_goal_reward`).
- success: |obj - goal| <= 0.05.

Contacts: the block, the gripper's claws and pads and the table's collision boxes are all boxes.
C MuJoCo collides box-box pairs with `mjc_BoxBox` (up to 4 contacts per face-face pair, whatever
the native-CCD flag); mujoco_warp 4.0.0 sends them to its GJK/EPA path with box multi-contact,
which gave 2 contacts per claw-block pair where C gives 4 (a grasped block then slipped between
the fingers: the gripper opening read 0.30 against C's 0.39, and the scripted policy's success
fell from 0.92 to 0.79 on the same 24 layouts). mujoco_warp uses its port of `mjc_BoxBox` when
`DisableBit.NATIVECCD` is set (the flag changes nothing else in mujoco_warp), so `prepare` sets it
on the world's mujoco_warp model only; the contacts then match C's one for one.

Oddities kept as metaworld has them:
- `hand_init_pos` is a float32 array here (other tasks use float64), so `_reset_hand` drives the
  mocap to (0, 0.6000000238, 0.2000000030); the settled hand state is computed from those values;
- the block's initial height is `self.obj_init_pos[-1]`, i.e. init_config's 0.05 carried over
  from the previous episode's `obj_init_pos`; the random vector's z entry (also 0.05) is ignored;
- `reset_model` also moves the model's "goal" site (`model.site("goal").pos = _target_pos`) and
  `step` moves its `site_xpos`: a marker without physics that no observation or reward reads,
  so it is not reproduced (the world's goal site stays where the XML puts it);
- `objHeight` and `maxReachDist` are computed at reset and unused by the v2 reward;
- the reward reads the block from the clipped observation (the object entries are unbounded) and
  the goal from `_target_pos` (unclipped); the caging term reads the raw gripper action (clamped
  to [0, 1] inside);
- `init_tcp` (the caging's xz margin) is the tcp of the last `_reset_hand` step's kinematics;
- success uses `<=`, the reward's override `<`.
"""

import mujoco_warp as mjw
import numpy as np
import warp as wp

from bitterwarp.tasks import metaworld as mw

# init_config["obj_init_pos"][2]: the block's starting height, every episode.
_OBJ_INIT_Z = 0.05
# `_set_obj_xyz` hard-codes the block's free joint at qpos[9:12] / qvel[9:15].
_OBJ_QPOSADR = 9
_OBJ_DOFADR = 9


@wp.kernel(enable_backward=False)
def _place(
  # Model:
  obj_qposadr: int,
  obj_dofadr: int,
  obj_z: float,
  # Data in:
  slots_in: wp.array[bool],
  rand_vec_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  goal_out: wp.array[wp.vec3],
  obj_init_out: wp.array[wp.vec3],
):
  """obj_init = (v0, v1, obj_z), goal = (v3, v4, v5); `_set_obj_xyz(obj_init)`."""
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  obj = wp.vec3(rand_vec_in[worldid, 0], rand_vec_in[worldid, 1], obj_z)
  goal = wp.vec3(rand_vec_in[worldid, 3], rand_vec_in[worldid, 4], rand_vec_in[worldid, 5])
  mw.set_obj_xyz(obj_qposadr, obj_dofadr, worldid, obj, goal, qpos_out, qvel_out, goal_out, obj_init_out)


_reward = mw.object_to_goal_reward(mw.COMBINE_INSERT)


class HandInsert(mw.MetaWorldTask):
  ENV = "hand-insert-v3"
  XML = "sawyer_xyz/sawyer_table_with_hole.xml"
  HAND_LOW = (-0.5, 0.40, -0.15)
  HAND_HIGH = (0.5, 1.0, 0.5)
  # init_config's float32 array: (0, 0.6, 0.2) rounded to float32, as `_reset_hand` drives the mocap.
  HAND_INIT_POS = tuple(float(x) for x in np.array([0.0, 0.6, 0.2], dtype=np.float32))
  RAND_LOW = (-0.1, 0.6, 0.05, -0.04, 0.8, -0.0201)
  RAND_HIGH = (0.1, 0.7, 0.05, 0.04, 0.88, -0.0199)
  GOAL_LOW = (-0.04, 0.8, -0.0201)
  GOAL_HIGH = (0.04, 0.88, -0.0199)
  REJECT_DIST = 0.15
  OBJECTS = (mw.Obj(("body", "obj"), ("body", "obj")),)

  def prepare(self, world):
    super().prepare(world)
    # C MuJoCo's box-box collider (module docstring); reset's forward keeps the flag.
    world.m.opt.disableflags |= mjw.DisableBit.NATIVECCD

  def place(self, world, slots, b):
    mw.launch_place(world, _place, [_OBJ_QPOSADR, _OBJ_DOFADR, _OBJ_INIT_Z], slots, b)

  def reward(self, world):
    self.launch_reward(world, _reward)
