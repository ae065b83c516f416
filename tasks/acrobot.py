"""dm_control `acrobot`: swingup (the study's task) and swingup_sparse.

Source: dm_control/suite/acrobot.py and acrobot.xml (dm-control 1.0.52).
- observation: orientations = (xmat[upper_arm].xz, xmat[lower_arm].xz, xmat[upper_arm].zz,
  xmat[lower_arm].zz), i.e. the horizontal then the vertical component of each arm's body z-axis
  (`Physics.horizontal`, `Physics.vertical`); velocity = qvel (shoulder, elbow).
- reward: d = |site_xpos[target] - site_xpos[tip]|, r = site_size[target, 0] (0.2);
  swingup: tolerance(d, bounds=(0, r), margin=1) (gaussian, value_at_margin 0.1), i.e.
  1 if d <= r else exp(-0.5 (sqrt(-2 ln 0.1) (d - r))^2);
  swingup_sparse: tolerance(d, bounds=(0, r), margin=0), i.e. 1 if d <= r else 0.
- initial state: shoulder, elbow ~ U(-pi, pi) (`initialize_episode`), zero velocity. Both hinges
  are unlimited, so this is randomize_limited_and_rotational_joints on this model, and
  `sample_randomized_joints` draws it.
- RK4 at timestep 0.01 s, constraints disabled (no contacts). 10 s at control timestep 0.01 s:
  1000 steps of 1 substep (`mj_step` then `mj_step1`, see `kernels.world`). No early termination.
"""

import warp as wp

from bitterwarp.tasks import rewards
from bitterwarp.tasks.dmc import DMCTask, JointTable, sample_randomized_joints

_GAUSS = rewards.tol_args("gaussian", 0.1)


@wp.kernel(enable_backward=False)
def _observe(
  # Model:
  arms: wp.vec2i,
  # Data in:
  qvel_in: wp.array2d[float],
  xmat_in: wp.array2d[wp.mat33],
  # Data out:
  obs_out: wp.array2d[float],
):
  worldid = wp.tid()
  for k in range(2):
    xmat = xmat_in[worldid, arms[k]]
    obs_out[worldid, k] = xmat[0, 2]  # "xz": x component of the body z-axis
    obs_out[worldid, 2 + k] = xmat[2, 2]  # "zz": z component of the body z-axis
  for i in range(qvel_in.shape[1]):
    obs_out[worldid, 4 + i] = qvel_in[worldid, i]


@wp.kernel(enable_backward=False)
def _reward(
  # Model:
  target: int,
  tip: int,
  target_radius: float,
  margin: float,
  # Data in:
  site_xpos_in: wp.array2d[wp.vec3],
  # Data out:
  reward_out: wp.array[float],
):
  worldid = wp.tid()
  dist = wp.length(site_xpos_in[worldid, target] - site_xpos_in[worldid, tip])
  reward_out[worldid] = rewards.tolerance(
    dist, 0.0, target_radius, margin, wp.static(_GAUSS[0]), wp.static(_GAUSS[1])
  )


class Acrobot(DMCTask):
  DOMAIN = "acrobot"
  NCONMAX = 4  # constraints are disabled in acrobot.xml: no contacts, no constraint rows
  NJMAX = 8
  # The observation (xmat, qvel) and the reward (site_xpos) need body and site poses only.
  obs_pass = "kinematics"

  def __init__(self, name: str, task: str, **kw):
    self.TASK = task
    super().__init__(name, **kw)
    m = self.mj_model()
    self.arms = wp.vec2i(*self.ids("body", "upper_arm", "lower_arm"))
    self.target, self.tip = self.ids("site", "target", "tip")
    self.target_radius = float(m.site_size[self.target, 0])
    self.margin = 0.0 if task == "swingup_sparse" else 1.0

  def prepare(self, world):
    self.keep(world, joints=JointTable(self.mj_model(), world.device))

  def observe(self, world):
    d = world.d
    wp.launch(
      _observe,
      dim=world.nworld,
      inputs=[self.arms, d.qvel, d.xmat],
      outputs=[world.obs],
      device=world.device,
    )

  def reward(self, world):
    wp.launch(
      _reward,
      dim=world.nworld,
      inputs=[self.target, self.tip, self.target_radius, self.margin, world.d.site_xpos],
      outputs=[world.reward],
      device=world.device,
    )

  def sample_initial(self, world, slots, offset):
    sample_randomized_joints(world, self.kept(world).joints, slots, offset)
