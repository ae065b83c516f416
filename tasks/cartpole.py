"""dm_control `cartpole`: swingup (a cheap extra for tests and demos) and balance.

Source: dm_control/suite/cartpole.py (dm-control 1.0.52).
- observation: position = (cart x, pole xmat zz, pole xmat xz), velocity = qvel.
- reward (smooth): upright = (cos + 1) / 2; centered = (1 + tolerance(x, margin=2)) / 2;
  small_control = (4 + tolerance(ctrl, margin=1, value_at_margin=0, quadratic)) / 5;
  small_velocity = (1 + tolerance(pole angular velocity, margin=5)) / 2; their product.
- initial state: swingup: slider ~ 0.01 N(0,1), hinge ~ pi + 0.01 N(0,1); balance: slider
  ~ U(-0.1, 0.1), hinge ~ U(-0.034, 0.034); qvel ~ 0.01 N(0,1).
- 10 s at control timestep 0.01 s: 1000 steps of 1 substep. No early termination.
"""

import warp as wp

from bitterwarp.kernels.rng import world_rng
from bitterwarp.tasks import rewards
from bitterwarp.tasks.dmc import DMCTask

_QUADRATIC_0 = rewards.tol_args("quadratic", 0.0)
_GAUSS = rewards.tol_args("gaussian", 0.1)


@wp.kernel(enable_backward=False)
def _observe(
  # Data in:
  qpos_in: wp.array2d[float],
  qvel_in: wp.array2d[float],
  xmat_in: wp.array2d[wp.mat33],
  # Data out:
  obs_out: wp.array2d[float],
):
  worldid = wp.tid()
  pole = xmat_in[worldid, 2]
  obs_out[worldid, 0] = qpos_in[worldid, 0]
  obs_out[worldid, 1] = pole[2, 2]
  obs_out[worldid, 2] = pole[0, 2]
  obs_out[worldid, 3] = qvel_in[worldid, 0]
  obs_out[worldid, 4] = qvel_in[worldid, 1]


@wp.kernel(enable_backward=False)
def _reward(
  # Data in:
  qpos_in: wp.array2d[float],
  qvel_in: wp.array2d[float],
  xmat_in: wp.array2d[wp.mat33],
  ctrl_in: wp.array2d[float],
  # Data out:
  reward_out: wp.array[float],
):
  worldid = wp.tid()
  upright = (xmat_in[worldid, 2][2, 2] + 1.0) / 2.0
  g = wp.static(_GAUSS[0])
  gs = wp.static(_GAUSS[1])
  centered = (1.0 + rewards.tolerance(qpos_in[worldid, 0], 0.0, 0.0, 2.0, g, gs)) / 2.0
  small_control = rewards.tolerance(
    ctrl_in[worldid, 0], 0.0, 0.0, 1.0, wp.static(_QUADRATIC_0[0]), wp.static(_QUADRATIC_0[1])
  )
  small_control = (4.0 + small_control) / 5.0
  small_velocity = (1.0 + rewards.tolerance(qvel_in[worldid, 1], 0.0, 0.0, 5.0, g, gs)) / 2.0
  reward_out[worldid] = upright * small_control * small_velocity * centered


@wp.kernel(enable_backward=False)
def _initial(
  # Data in:
  swing_up: bool,
  seed_in: wp.array[int],
  offset: int,
  slots_in: wp.array[bool],
  episode_in: wp.array[int],
  key_in: wp.array[int],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
):
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  state = world_rng(seed_in[worldid], key_in[worldid], episode_in[worldid] + offset, 0)
  if swing_up:
    qpos_out[worldid, 0] = 0.01 * wp.randn(state)
    qpos_out[worldid, 1] = wp.pi + 0.01 * wp.randn(state)
  else:
    qpos_out[worldid, 0] = -0.1 + 0.2 * wp.randf(state)
    qpos_out[worldid, 1] = -0.034 + 0.068 * wp.randf(state)
  for i in range(qvel_out.shape[1]):
    qvel_out[worldid, i] = 0.01 * wp.randn(state)


class Cartpole(DMCTask):
  DOMAIN = "cartpole"
  NCONMAX = 4
  NJMAX = 16
  # The observation and reward read qpos, qvel, ctrl and body poses (xmat) only.
  obs_pass = "kinematics"

  def __init__(self, name: str, task: str, **kw):
    self.TASK = task
    self.swing_up = task.startswith("swingup")
    super().__init__(name, **kw)

  def observe(self, world):
    d = world.d
    wp.launch(
      _observe, dim=world.nworld, inputs=[d.qpos, d.qvel, d.xmat], outputs=[world.obs], device=world.device
    )

  def reward(self, world):
    d = world.d
    wp.launch(
      _reward,
      dim=world.nworld,
      inputs=[d.qpos, d.qvel, d.xmat, d.ctrl],
      outputs=[world.reward],
      device=world.device,
    )

  def sample_initial(self, world, slots, offset):
    wp.launch(
      _initial,
      dim=world.nworld,
      inputs=[self.swing_up, world.rng_seed, offset, slots, world.episode, world.rng_key],
      outputs=[world.pool_qpos, world.pool_qvel],
      device=world.device,
    )
