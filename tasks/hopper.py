"""dm_control `hopper`: hop (the study's task) and stand.

Source: dm_control/suite/hopper.py (dm-control 1.0.52).
- observation: position = qpos[1:] (root x dropped), velocity = qvel,
  touch = log1p(sensordata[touch_toe, touch_heel]) (acceleration-stage: lags one substep).
- reward: standing = tolerance(torso.z - foot.z of xipos, (0.6, 2));
  hop: standing * tolerance(torso_subtreelinvel.x, (2, inf), margin=1, value_at_margin=0.5,
  sigmoid="linear"); stand: standing * (4 + mean tolerance(ctrl, margin=1, 0, quadratic)) / 5.
- initial state: randomize_limited_and_rotational_joints, zero velocity.
- 20 s at control timestep 0.02 s: 1000 steps of 4 substeps. No early termination.
"""

import warp as wp

from bitterwarp.tasks import rewards
from bitterwarp.tasks.dmc import DMCTask, JointTable, sample_randomized_joints

_STAND_HEIGHT = 0.6
_HOP_SPEED = 2.0
_LINEAR_HALF = rewards.tol_args("linear", 0.5)
_QUADRATIC_0 = rewards.tol_args("quadratic", 0.0)


@wp.kernel(enable_backward=False)
def _observe(
  # Data in:
  qpos_in: wp.array2d[float],
  qvel_in: wp.array2d[float],
  sensordata_in: wp.array2d[float],
  touch_adr: wp.vec2i,
  # Data out:
  obs_out: wp.array2d[float],
):
  worldid = wp.tid()
  nq = qpos_in.shape[1]
  nv = qvel_in.shape[1]
  for i in range(1, nq):
    obs_out[worldid, i - 1] = qpos_in[worldid, i]
  for i in range(nv):
    obs_out[worldid, nq - 1 + i] = qvel_in[worldid, i]
  for k in range(2):
    obs_out[worldid, nq - 1 + nv + k] = wp.log(1.0 + sensordata_in[worldid, touch_adr[k]])


@wp.kernel(enable_backward=False)
def _reward(
  # Data in:
  hopping: bool,
  torso: int,
  foot: int,
  speed_adr: int,
  xipos_in: wp.array2d[wp.vec3],
  sensordata_in: wp.array2d[float],
  ctrl_in: wp.array2d[float],
  # Data out:
  reward_out: wp.array[float],
):
  worldid = wp.tid()
  height = xipos_in[worldid, torso][2] - xipos_in[worldid, foot][2]
  standing = rewards.tolerance(height, _STAND_HEIGHT, 2.0, 0.0, rewards.GAUSSIAN, 0.0)
  if hopping:
    speed = sensordata_in[worldid, speed_adr]
    hop = rewards.tolerance(
      speed, _HOP_SPEED, wp.inf, _HOP_SPEED / 2.0, wp.static(_LINEAR_HALF[0]), wp.static(_LINEAR_HALF[1])
    )
    reward_out[worldid] = standing * hop
  else:
    nu = ctrl_in.shape[1]
    small = float(0.0)
    for i in range(nu):
      small += rewards.tolerance(
        ctrl_in[worldid, i], 0.0, 0.0, 1.0, wp.static(_QUADRATIC_0[0]), wp.static(_QUADRATIC_0[1])
      )
    small = (small / float(nu) + 4.0) / 5.0
    reward_out[worldid] = standing * small


class Hopper(DMCTask):
  DOMAIN = "hopper"
  FORCE_KEYS = {"touch": "force"}
  NCONMAX = 16
  NJMAX = 64

  def __init__(self, name: str, task: str, **kw):
    self.TASK = task
    self.hopping = task == "hop"
    super().__init__(name, **kw)
    self.torso, self.foot = self.ids("body", "torso", "foot")
    self.touch_adr = wp.vec2i(self.sensor_adr("touch_toe"), self.sensor_adr("touch_heel"))
    self.speed_adr = self.sensor_adr("torso_subtreelinvel")

  def prepare(self, world):
    self.keep(world, joints=JointTable(self.mj_model(), world.device))

  def observe(self, world):
    d = world.d
    wp.launch(
      _observe,
      dim=world.nworld,
      inputs=[d.qpos, d.qvel, d.sensordata, self.touch_adr],
      outputs=[world.obs],
      device=world.device,
    )

  def reward(self, world):
    d = world.d
    wp.launch(
      _reward,
      dim=world.nworld,
      inputs=[self.hopping, self.torso, self.foot, self.speed_adr, d.xipos, d.sensordata, d.ctrl],
      outputs=[world.reward],
      device=world.device,
    )

  def sample_initial(self, world, slots, offset):
    sample_randomized_joints(world, self.kept(world).joints, slots, offset)
