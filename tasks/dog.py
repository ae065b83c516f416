"""dm_control `dog`: trot and run (the study's tasks), the `Move` task at two speeds.

Source: dm_control/suite/dog.py (dm-control 1.0.52). The model is dm_control's `dog.xml` as
`make_model(floor_size=speed * 15, remove_ball=True)` edits it (built in code: loaded through
`tasks.dmc.reference_env`, which caches). 15 s at control timestep 0.015 s: 1000 steps of
3 substeps (timestep 0.005). No early termination.

Observation (223), in dm_control's key order:
- joint_angles (73) = qpos[jnt_qposadr] of every hinge joint (the root free joint skipped);
- joint_velocites (73, dm_control's spelling) = qvel[jnt_dofadr] of every hinge joint;
- torso_pelvis_height (2) = xpos[torso].z, xpos[pelvis].z;
- z_projection (9) = the world-z row of xmat (zx, zy, zz) of skull, torso, pelvis;
- torso_com_velocity (3) = sensordata[torso_linvel] @ xmat[torso] (the torso subtree's linear
  velocity in the torso frame);
- inertial_sensors (9) = sensordata[accelerometer, velocimeter, gyro] (torso site);
- foot_forces (12) = sensordata[foot_L, foot_R, hand_L, hand_R] (3-D force sensors);
- touch_sensors (4) = sensordata[palm_L, palm_R, sole_L, sole_R];
- actuator_state (38) = act (every actuator has first-order filter dynamics, nu == na).
The accelerometer, force and touch readings are acceleration-stage sensors: after a step they
are those of the last substep's `mj_step2`, as dm_control's `legacy_step` leaves them (the
World keeps them across `step1`).

Reward (`Move.get_reward`): the product of seven factors,
- torso = tolerance(torso.z, (h_t, inf), margin=h_t) (gaussian, value_at_margin 0.1);
- pelvis = tolerance(pelvis.z, (h_p, inf), margin=h_p), same sigmoid;
  with (h_t, h_p) = 0.9 * the heights at the default pose qpos0 (`initialize_episode` measures
  them after `physics.reset()`, which runs mj_forward at qpos0: constants of the model);
- upright_k = tolerance(zz_k, (cos 30deg, inf), margin=cos 30deg + 1, linear, value_at_margin 0)
  for k in skull, torso, pelvis;
- touch = tolerance(sum(touch_sensors), (W, inf), margin=W, linear, value_at_margin 0.9) with
  the body weight W = -gravity.z * body_subtreemass[torso];
- forward = (4 * tolerance(v_x, (s, 2 s), margin=max(1, s), linear, value_at_margin 0) + 1) / 5
  with v_x = torso_com_velocity[0] and s = 3 (trot) or 9 (run).

Initial state (`Stand.initialize_episode`): qpos0, zero qvel and act (`physics.reset()`); root
quaternion (cos(a/2), 0, 0, sin(a/2)) with azimuth a ~ U[0, 2 pi); qvel[0], qvel[1], qvel[5]
(root x, y velocity and yaw rate) ~ 2 N(0, 1); act[i] ~ U[ctrlrange[i]]. No height search and no
settling: the dog starts at qpos0's height, and the reset ends with dm_control's mj_forward.

Solver options (from the model): Newton, pyramidal cones, tolerance 1e-8, 100 iterations,
50 line-search iterations, noslip_iterations 4. mujoco_warp 4.0.0 implements the noslip
post-pass (`solver.noslip`: projected Gauss-Seidel over the friction rows with the
unregularized Delassus operator, as C MuJoCo's `mj_solNoSlip`), so it runs as in dm_control.

Contacts: the World's model runs `bitterwarp.kernels.contacts.install` (a mujoco_warp
`contactfilter`): plane-capsule friction frames and plane-box corners as C MuJoCo makes them.
Without it, mujoco_warp 4.0.0 turns the friction pyramid of every steep capsule on the floor (fingers,
toes, legs, head) and adds the top corners of boxes pushed into the floor, which moved dog's
accelerometer by up to 3% of its range in one step (docs/mujoco_warp_parity.md).
"""

import mujoco
import numpy as np
import warp as wp

from bitterwarp.kernels import contacts
from bitterwarp.kernels.rng import world_rng
from bitterwarp.tasks import rewards
from bitterwarp.tasks.dmc import JNT_HINGE, DMCTask, launch_initial, reset_to_qpos0

_STAND_HEIGHT_FRACTION = 0.9
_MIN_UPRIGHT_COSINE = float(np.cos(np.deg2rad(30.0)))
_SPEEDS = {"walk": 1.0, "trot": 3.0, "run": 9.0}

_GAUSSIAN_01 = rewards.tol_args("gaussian", 0.1)
_LINEAR_0 = rewards.tol_args("linear", 0.0)
_LINEAR_09 = rewards.tol_args("linear", 0.9)

# Sensor groups of the observation, in dm_control's order.
_INERTIAL = ("accelerometer", "velocimeter", "gyro")
_FOOT = ("foot_L", "foot_R", "hand_L", "hand_R")
_TOUCH = ("palm_L", "palm_R", "sole_L", "sole_R")


@wp.func
def _forward_velocity(
  # Data in:
  worldid: int,
  torso: int,
  linvel_adr: int,
  xmat_in: wp.array2d[wp.mat33],
  sensordata_in: wp.array2d[float],
) -> wp.vec3:
  """torso_linvel @ xmat[torso]: the subtree's velocity in the torso frame."""
  v = wp.vec3(
    sensordata_in[worldid, linvel_adr + 0],
    sensordata_in[worldid, linvel_adr + 1],
    sensordata_in[worldid, linvel_adr + 2],
  )
  return wp.transpose(xmat_in[worldid, torso]) @ v


@wp.kernel(enable_backward=False)
def _observe(
  # Model:
  hinge_qposadr: wp.array[int],
  hinge_dofadr: wp.array[int],
  sensor_adr: wp.array[int],
  bodies: wp.vec3i,
  linvel_adr: int,
  # Data in:
  qpos_in: wp.array2d[float],
  qvel_in: wp.array2d[float],
  xpos_in: wp.array2d[wp.vec3],
  xmat_in: wp.array2d[wp.mat33],
  sensordata_in: wp.array2d[float],
  act_in: wp.array2d[float],
  # Data out:
  obs_out: wp.array2d[float],
):
  """bodies = (skull, torso, pelvis); sensor_adr: sensordata indices of the 25 sensor entries."""
  worldid = wp.tid()
  nh = hinge_qposadr.shape[0]
  for i in range(nh):
    obs_out[worldid, i] = qpos_in[worldid, hinge_qposadr[i]]
    obs_out[worldid, nh + i] = qvel_in[worldid, hinge_dofadr[i]]
  k = 2 * nh
  obs_out[worldid, k + 0] = xpos_in[worldid, bodies[1]][2]
  obs_out[worldid, k + 1] = xpos_in[worldid, bodies[2]][2]
  k += 2
  for b in range(3):
    xmat = xmat_in[worldid, bodies[b]]
    for j in range(3):
      obs_out[worldid, k + 3 * b + j] = xmat[2, j]
  k += 9
  v = _forward_velocity(worldid, bodies[1], linvel_adr, xmat_in, sensordata_in)
  for j in range(3):
    obs_out[worldid, k + j] = v[j]
  k += 3
  for i in range(sensor_adr.shape[0]):
    obs_out[worldid, k + i] = sensordata_in[worldid, sensor_adr[i]]
  k += sensor_adr.shape[0]
  for i in range(act_in.shape[1]):
    obs_out[worldid, k + i] = act_in[worldid, i]


@wp.kernel(enable_backward=False)
def _reward(
  # Model:
  bodies: wp.vec3i,
  linvel_adr: int,
  touch_adr: wp.vec4i,
  stand_height: wp.vec2,
  body_weight: float,
  move_speed: float,
  # Data in:
  xpos_in: wp.array2d[wp.vec3],
  xmat_in: wp.array2d[wp.mat33],
  sensordata_in: wp.array2d[float],
  # Data out:
  reward_out: wp.array[float],
):
  worldid = wp.tid()
  gauss = wp.static(_GAUSSIAN_01[0])
  gauss_scale = wp.static(_GAUSSIAN_01[1])
  lin = wp.static(_LINEAR_0[0])
  lin_scale = wp.static(_LINEAR_0[1])
  r = float(1.0)  # noqa: UP018 - Warp needs a dynamic variable to mutate in a loop
  for i in range(2):
    h = xpos_in[worldid, bodies[i + 1]][2]
    r *= rewards.tolerance(h, stand_height[i], wp.inf, stand_height[i], gauss, gauss_scale)
  for b in range(3):
    zz = xmat_in[worldid, bodies[b]][2, 2]
    r *= rewards.tolerance(
      zz, wp.static(_MIN_UPRIGHT_COSINE), wp.inf, wp.static(_MIN_UPRIGHT_COSINE + 1.0), lin, lin_scale
    )
  touch = float(0.0)  # noqa: UP018
  for i in range(4):
    touch += sensordata_in[worldid, touch_adr[i]]
  r *= rewards.tolerance(
    touch, body_weight, wp.inf, body_weight, wp.static(_LINEAR_09[0]), wp.static(_LINEAR_09[1])
  )
  vx = _forward_velocity(worldid, bodies[1], linvel_adr, xmat_in, sensordata_in)[0]
  forward = rewards.tolerance(vx, move_speed, 2.0 * move_speed, wp.max(1.0, move_speed), lin, lin_scale)
  reward_out[worldid] = r * (4.0 * forward + 1.0) / 5.0


@wp.kernel(enable_backward=False)
def _initial(
  # Model:
  qpos0: wp.array[float],
  ctrlrange: wp.array2d[float],
  root_qposadr: int,
  # Data in:
  seed_in: wp.array[int],
  offset: int,
  slots_in: wp.array[bool],
  episode_in: wp.array[int],
  key_in: wp.array[int],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  act_out: wp.array2d[float],
):
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  reset_to_qpos0(qpos0, worldid, qpos_out, qvel_out, act_out)  # act is drawn below
  state = world_rng(seed_in[worldid], key_in[worldid], episode_in[worldid] + offset, 0)
  azimuth = 2.0 * wp.pi * wp.randf(state)
  qpos_out[worldid, root_qposadr + 3] = wp.cos(0.5 * azimuth)
  qpos_out[worldid, root_qposadr + 4] = 0.0
  qpos_out[worldid, root_qposadr + 5] = 0.0
  qpos_out[worldid, root_qposadr + 6] = wp.sin(0.5 * azimuth)
  qvel_out[worldid, 0] = 2.0 * wp.randn(state)
  qvel_out[worldid, 1] = 2.0 * wp.randn(state)
  qvel_out[worldid, 5] = 2.0 * wp.randn(state)
  for i in range(act_out.shape[1]):
    lo = ctrlrange[i, 0]
    hi = ctrlrange[i, 1]
    act_out[worldid, i] = lo + (hi - lo) * wp.randf(state)


class Dog(DMCTask):
  DOMAIN = "dog"
  # The accelerometer is one third of inertial_sensors: the whole group is held to force
  # tolerances (its velocimeter and gyro are kinematic and agree far better).
  FORCE_KEYS = {"inertial_sensors": "force", "foot_forces": "force", "touch_sensors": "force"}
  # Random-action episodes in C MuJoCo (420 episodes, every substep): at most 55 contacts and
  # 352 constraint rows per world (p50 of the per-episode max: 26 and ~115); mujoco_warp's counts
  # on the 32 worst states were within 2 of C's, with ~1.3 broadphase pairs per contact.
  NCONMAX = 128
  NJMAX = 512

  def __init__(self, name: str, task: str, **kw):
    if task not in _SPEEDS:
      raise ValueError(f"dog: no move task {task!r}; known: {', '.join(_SPEEDS)}")
    self.TASK = task
    self.move_speed = _SPEEDS[task]
    super().__init__(name, **kw)
    mjm = self.mj_model()
    skull, torso, pelvis = self.ids("body", "skull", "torso", "pelvis")
    self.bodies = wp.vec3i(skull, torso, pelvis)
    hinge = mjm.jnt_type == JNT_HINGE
    self.hinge_qposadr = mjm.jnt_qposadr[hinge].astype(np.int32)
    self.hinge_dofadr = mjm.jnt_dofadr[hinge].astype(np.int32)
    groups = [self._sensor_range(n) for n in _INERTIAL + _FOOT + _TOUCH]
    self.sensor_index = np.concatenate(groups).astype(np.int32)
    self.touch_adr = wp.vec4i(*(self.sensor_adr(n) for n in _TOUCH))
    self.linvel_adr = self.sensor_adr("torso_linvel")
    (root,) = self.ids("joint", "root")
    if mjm.jnt_type[root] != 0 or mjm.jnt_dofadr[root] != 0:
      raise ValueError("dog: expected the root free joint at qvel[0:6]")
    self.root_qposadr = int(mjm.jnt_qposadr[root])
    if mjm.nu != mjm.na:
      raise ValueError("dog: dm_control asserts one activation per actuator")
    # initialize_episode: physics.reset() runs mj_forward at qpos0, then measures these.
    data = mujoco.MjData(mjm)
    mujoco.mj_forward(mjm, data)
    self.stand_height = _STAND_HEIGHT_FRACTION * data.xpos[[torso, pelvis], 2]
    self.body_weight = float(-mjm.opt.gravity[2] * mjm.body_subtreemass[torso])

  def _sensor_range(self, name: str) -> np.ndarray:
    i = self.ids("sensor", name)[0]
    m = self.mj_model()
    return np.arange(m.sensor_adr[i], m.sensor_adr[i] + m.sensor_dim[i])

  def prepare(self, world):
    mjm = self.mj_model()
    dev = world.device
    contacts.install(world)  # C MuJoCo's plane-capsule frames and plane-box corners
    self.keep(
      world,
      hinge_qposadr=wp.array(self.hinge_qposadr, dtype=int, device=dev),
      hinge_dofadr=wp.array(self.hinge_dofadr, dtype=int, device=dev),
      sensor_index=wp.array(self.sensor_index, dtype=int, device=dev),
      qpos0=wp.array(mjm.qpos0.astype(np.float32), dtype=float, device=dev),
      ctrlrange=wp.array(mjm.actuator_ctrlrange.astype(np.float32), dtype=float, device=dev),
    )

  def observe(self, world):
    d, k = world.d, self.kept(world)
    wp.launch(
      _observe,
      dim=world.nworld,
      inputs=[
        k.hinge_qposadr,
        k.hinge_dofadr,
        k.sensor_index,
        self.bodies,
        self.linvel_adr,
        d.qpos,
        d.qvel,
        d.xpos,
        d.xmat,
        d.sensordata,
        d.act,
      ],
      outputs=[world.obs],
      device=world.device,
    )

  def reward(self, world):
    d = world.d
    wp.launch(
      _reward,
      dim=world.nworld,
      inputs=[
        self.bodies,
        self.linvel_adr,
        self.touch_adr,
        wp.vec2(*self.stand_height),
        self.body_weight,
        self.move_speed,
        d.xpos,
        d.xmat,
        d.sensordata,
      ],
      outputs=[world.reward],
      device=world.device,
    )

  def sample_initial(self, world, slots, offset):
    k = self.kept(world)
    launch_initial(world, _initial, [k.qpos0, k.ctrlrange, self.root_qposadr], slots, offset)
