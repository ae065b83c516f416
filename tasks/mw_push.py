"""MetaWorld `push-v3` (goal observable): push a puck to a goal on the table.

Source: metaworld/envs/sawyer_push_v3.py (metaworld 3.1.1), reward_function_version "v2"
(the default), as `ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["push-v3-goal-observable"]` builds it.
- model: sawyer_xyz/sawyer_push_v3.xml; hand_low (-0.5, 0.40, 0.05), hand_high (0.5, 1, 0.5)
  (also the mocap bounds); hand_init_pos (0, 0.6, 0.2).
- reset: random vector on obj (-0.1, 0.6, 0.02)-(0.1, 0.7, 0.02) x goal (-0.1, 0.8, 0.01)-
  (0.1, 0.9, 0.02), redrawn while |obj_xy - goal_xy| < 0.15. The puck goes to (v0, v1, z) and
  the goal is (v3, v4, z), with z the puck's height after `_reset_hand`.
- observation: the puck (body "obj" position, geom "objGeom" orientation through scipy, x-y-z-w);
  the goal is clipped to the goal space (z in [0.01, 0.02]) in `step`, not at reset.
- reward (v2): in_place = tolerance(|obj - goal|, (0, 0.05), margin=|obj_init - goal|,
  long_tail); object_grasped = `_gripper_caging_reward(action, obj, object_reach_radius=0.01,
  obj_radius=0.015, pad_success_thresh=0.05, xz_thresh=0.005, high_density=True)`;
  reward = 2 object_grasped; if |tcp - obj| < 0.02 and the gripper opening > 0:
  reward += 1 + reward + 5 in_place; reward = 10 once |obj - goal| < 0.05. The kernel is shared
  with hand-insert, which combines the terms otherwise (`metaworld.object_to_goal_reward`).
- success: |obj - goal| <= 0.05.

Oddities kept as metaworld has them:
- `reward += 1.0 + reward + 5.0 * in_place` doubles the caging term inside the bonus: 4 og + 1 + 5 ip;
- the random vector's z entries are drawn and ignored; the puck's and the goal's height is
  `get_body_com("obj")[2]` read right after `_reset_hand`, i.e. the last physics step's
  kinematics (one step behind the settled qpos), so the goal sits at the settling puck's height;
- the reward reads the puck from the clipped observation and the goal from `_target_pos`
  (unclipped); the caging term reads the raw gripper action (clamped to [0, 1] inside);
- `init_tcp` (the caging's xz margin) is the tcp of the last `_reset_hand` step's kinematics;
- success uses `<=`, the reward's override `<`.
"""

from bitterwarp.tasks import metaworld as mw

_reward = mw.object_to_goal_reward(mw.COMBINE_PUSH)


class Push(mw.MetaWorldTask):
  ENV = "push-v3"
  XML = "sawyer_xyz/sawyer_push_v3.xml"
  HAND_LOW = (-0.5, 0.40, 0.05)
  HAND_HIGH = (0.5, 1.0, 0.5)
  HAND_INIT_POS = (0.0, 0.6, 0.2)
  RAND_LOW = (-0.1, 0.6, 0.02, -0.1, 0.8, 0.01)
  RAND_HIGH = (0.1, 0.7, 0.02, 0.1, 0.9, 0.02)
  GOAL_LOW = (-0.1, 0.8, 0.01)
  GOAL_HIGH = (0.1, 0.9, 0.02)
  REJECT_DIST = 0.15
  OBJECTS = (mw.Obj(("body", "obj"), ("geom_xmat", "objGeom")),)

  def __init__(self, name: str, **kw):
    super().__init__(name, **kw)
    # `fix_extreme_obj_pos`: the puck's body height as `_reset_hand` leaves it.
    self.obj_z = float(self.settled.xpos[self.ids("body", "obj")[0], 2])

  def place(self, world, slots, b):
    mw.place_puck(world, slots, b, goal_z_from_obj=True, obj_z=self.obj_z)

  def reward(self, world):
    self.launch_reward(world, _reward)
