"""dm_control `quadruped`: run (the study's task) and walk, the `Move` task at two speeds.

Source: dm_control/suite/quadruped.py and quadruped.xml (dm-control 1.0.52). The model is
`make_model(floor_size=time_limit * speed)` (walls, ball, target, terrain and rangefinders
removed; floor 100 m for run, 10 m for walk): built in code, so it is loaded through
`tasks.dmc.reference_env`. Euler at timestep 0.005 s; 20 s at control timestep 0.02 s: 1000
steps of 4 substeps. No early termination.

Observation (78), in dm_control's key order (`_common_observations`):
- egocentric_state (44) = qpos[jnt_qposadr], qvel[jnt_dofadr] of the 16 hinge joints (joint
  order), then act (12: every actuator is a first-order filter, dyntype filter);
- torso_velocity (3) = sensordata[velocimeter] (torso site, its own frame; velocity stage);
- torso_upright (1) = xmat[torso].zz;
- imu (6) = sensordata of the GYRO and ACCELEROMETER sensors in model order, which is
  (imu_accel, imu_gyro): accelerometer first;
- force_torque (24) = arcsinh(sensordata of the FORCE and TORQUE sensors in model order): the
  four toe forces, then the four toe torques.
force_torque and the accelerometer are acceleration-stage sensors: after a step they are those
of the last substep's `mj_step2`, as dm_control's `legacy_step` leaves them (the World keeps
them across `step1`). imu mixes that accelerometer with a velocity-stage gyro; parity tolerances
are per group, so the whole group is marked "force".

Reward (`Move.get_reward`), with tolerance = `rewards.tolerance`:
  upright = tolerance(torso_upright, (cos 0, inf), margin=1 + cos 0, linear, value_at_margin=0)
    = (1 + torso_upright) / 2;
  move = tolerance(torso_velocity[0], (s, inf), margin=s, linear, value_at_margin=0.5),
    s = 5 (run) or 0.5 (walk); 0.5 at rest;
  reward = upright * move.

Initial state (`Move.initialize_episode`): `physics.reset()` (qpos0: every hinge at 0, zero qvel
and act; no joint randomization), root orientation q = n / |n| with n ~ N(0, I_4), then
`_find_non_contacting_height`: the root at (0, 0, z) for z = 0, 0.01, 0.02, ... (each attempt an
mj_resetData + mj_forward, a PhysicsError from a full contact buffer caught) until
`data.ncon == 0`. The first contact-free z is kept. dm_control gives up after 10,000 attempts;
z stays under 1.05 m for every orientation of this model (the farthest geom point is about 1 m
from the torso centre). The reset ends with mj_forward with actuation disabled; at qpos0 every
actuator length is 0 and act is 0, so the affine bias (-1000 * length) and the gain term are 0
and the disabled actuation changes nothing.

`sample_initial` runs that search batched: see `Quadruped.sample_initial`.

Contacts: the World's model runs `bitterwarp.kernels.contacts.install` (a mujoco_warp
`contactfilter`), so plane-capsule friction frames are C MuJoCo's (condim 3 from the floor,
pyramidal cones). mujoco_warp 4.0.0 turns the pyramid of a capsule steeper than 60 degrees (the
back thighs on the floor, in the test's fallen and kicked states), which moved force_torque by up to
55% of its scale in one step; with C's frames the worst state is 7e-5 (docs/mujoco_warp_parity.md).
The model has no boxes, so contact counts (the height search's) are unchanged by it.
"""

import math

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

from bitterwarp.kernels import contacts
from bitterwarp.kernels.rng import world_rng
from bitterwarp.tasks import rewards
from bitterwarp.tasks.dmc import JNT_HINGE, DMCTask, contacts_per_world, launch_initial, reset_to_qpos0

_LINEAR_0 = rewards.tol_args("linear", 0.0)
_LINEAR_HALF = rewards.tol_args("linear", 0.5)
_UPRIGHT_LOWER = math.cos(0.0)  # _upright_reward(deviation_angle=0)

# The height search: dm_control's 1 cm step, and a cap on the height. No orientation needs more
# than ~105 steps; one that does means the model or the collision changed, not bad luck.
HEIGHT_STEP = 0.01
MAX_HEIGHT_STEPS = 300
# A cap on the passes: above MAX_HEIGHT_STEPS only where overflowed passes are retried (a scratch
# contact budget far too small); every pass raises at least one slot, so this is never reached
# with the default budget.
MAX_PASSES = 4 * MAX_HEIGHT_STEPS
# Contacts per scratch world. Embedded at z = 0, C finds at most 30 contacts (300 orientations),
# 21 on average; the count falls as the body rises. The budget is shared by all scratch worlds
# (naconmax = nworld * this), so it overflows only if the pending worlds average above it, and
# even then the search stays exact (see `_advance`).
SEARCH_NCONMAX = 48
# Where the scratch puts worlds that are not searching, so they add no contacts.
_PARK_Z = 5.0


@wp.func
def _asinh(x: float) -> float:
  """numpy's arcsinh in float32: a series near 0, log(2a) far out (a * a would overflow)."""
  a = wp.abs(x)
  if a < 1.0e-2:
    return wp.sign(x) * a * (1.0 - a * a / 6.0)
  if a < 1.0e15:
    return wp.sign(x) * wp.log(a + wp.sqrt(a * a + 1.0))
  return wp.sign(x) * (wp.log(a) + wp.log(2.0))


@wp.kernel(enable_backward=False)
def _observe(
  # Model:
  hinge_qposadr: wp.array[int],
  hinge_dofadr: wp.array[int],
  imu_adr: wp.array[int],
  force_torque_adr: wp.array[int],
  velocimeter_adr: int,
  torso: int,
  # Data in:
  qpos_in: wp.array2d[float],
  qvel_in: wp.array2d[float],
  act_in: wp.array2d[float],
  xmat_in: wp.array2d[wp.mat33],
  sensordata_in: wp.array2d[float],
  # Data out:
  obs_out: wp.array2d[float],
):
  worldid = wp.tid()
  nh = hinge_qposadr.shape[0]
  na = act_in.shape[1]
  for i in range(nh):
    obs_out[worldid, i] = qpos_in[worldid, hinge_qposadr[i]]
    obs_out[worldid, nh + i] = qvel_in[worldid, hinge_dofadr[i]]
  for i in range(na):
    obs_out[worldid, 2 * nh + i] = act_in[worldid, i]
  o = 2 * nh + na
  for i in range(3):
    obs_out[worldid, o + i] = sensordata_in[worldid, velocimeter_adr + i]
  obs_out[worldid, o + 3] = xmat_in[worldid, torso][2, 2]
  nimu = imu_adr.shape[0]
  for i in range(nimu):
    obs_out[worldid, o + 4 + i] = sensordata_in[worldid, imu_adr[i]]
  for i in range(force_torque_adr.shape[0]):
    obs_out[worldid, o + 4 + nimu + i] = _asinh(sensordata_in[worldid, force_torque_adr[i]])


@wp.kernel(enable_backward=False)
def _reward(
  # Model:
  desired_speed: float,
  velocimeter_adr: int,
  torso: int,
  # Data in:
  xmat_in: wp.array2d[wp.mat33],
  sensordata_in: wp.array2d[float],
  # Data out:
  reward_out: wp.array[float],
):
  worldid = wp.tid()
  upright = rewards.tolerance(
    xmat_in[worldid, torso][2, 2],
    wp.static(_UPRIGHT_LOWER),
    wp.inf,
    wp.static(1.0 + _UPRIGHT_LOWER),
    wp.static(_LINEAR_0[0]),
    wp.static(_LINEAR_0[1]),
  )
  move = rewards.tolerance(
    sensordata_in[worldid, velocimeter_adr],
    desired_speed,
    wp.inf,
    desired_speed,
    wp.static(_LINEAR_HALF[0]),
    wp.static(_LINEAR_HALF[1]),
  )
  reward_out[worldid] = upright * move


@wp.kernel(enable_backward=False)
def _draw_orientation(
  # Model:
  qpos0: wp.array[float],
  # Data in:
  seed_in: wp.array[int],
  offset: int,
  slots_in: wp.array[bool],
  episode_in: wp.array[int],
  key_in: wp.array[int],
  # Data out:
  pool_qpos_out: wp.array2d[float],
  pool_qvel_out: wp.array2d[float],
  pool_act_out: wp.array2d[float],
  pending_out: wp.array[bool],
  level_out: wp.array[int],
):
  """Pool slot <- qpos0 with a random root orientation (height still to find), zero qvel/act."""
  worldid = wp.tid()
  pending_out[worldid] = slots_in[worldid]
  level_out[worldid] = 0
  if not slots_in[worldid]:
    return
  reset_to_qpos0(qpos0, worldid, pool_qpos_out, pool_qvel_out, pool_act_out)
  state = world_rng(seed_in[worldid], key_in[worldid], episode_in[worldid] + offset, 0)
  q = wp.normalize(wp.vec4(wp.randn(state), wp.randn(state), wp.randn(state), wp.randn(state)))
  pool_qpos_out[worldid, 0] = 0.0
  pool_qpos_out[worldid, 1] = 0.0
  for k in range(4):
    pool_qpos_out[worldid, 3 + k] = q[k]


@wp.kernel(enable_backward=False)
def _place(
  # Model:
  qpos0: wp.array[float],
  # Data in:
  pending_in: wp.array[bool],
  level_in: wp.array[int],
  pool_qpos_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
):
  """Scratch world <- its slot's candidate at height level * 1 cm; idle worlds parked high."""
  worldid = wp.tid()
  if pending_in[worldid]:
    for i in range(qpos_out.shape[1]):
      qpos_out[worldid, i] = pool_qpos_in[worldid, i]
    qpos_out[worldid, 2] = float(level_in[worldid]) * wp.static(HEIGHT_STEP)
  else:
    for i in range(qpos_out.shape[1]):
      qpos_out[worldid, i] = qpos0[i]
    qpos_out[worldid, 2] = wp.static(_PARK_Z)


@wp.kernel(enable_backward=False)
def _advance(
  # Data in:
  naconmax: int,
  nacon_in: wp.array[int],
  ncollision_in: wp.array[int],
  ncon_in: wp.array[int],
  # Data out:
  pending_out: wp.array[bool],
  level_out: wp.array[int],
  pool_qpos_out: wp.array2d[float],
  status_out: wp.array[int],
):
  """Accepts the contact-free candidates, raises the others by 1 cm.

  If the pass overflowed the shared scratch buffers (more broadphase pairs or contacts than
  naconmax), a world's missing contacts may simply not have been stored: a count of 0 then
  proves nothing, and that world is tried again at the same height. A count above 0 is always
  real, so those worlds still rise, the total falls, and a later pass decides.

  status_out: [slots still pending, slots past MAX_HEIGHT_STEPS, 1 if this pass overflowed].
  """
  worldid = wp.tid()
  overflow = nacon_in[0] > naconmax or ncollision_in[0] > naconmax
  if worldid == 0 and overflow:
    status_out[2] = 1
  if not pending_out[worldid]:
    return
  level = level_out[worldid]
  if ncon_in[worldid] == 0:
    if not overflow:
      pool_qpos_out[worldid, 2] = float(level) * wp.static(HEIGHT_STEP)
      pending_out[worldid] = False
      return
  else:
    level_out[worldid] = level + 1
    if level + 1 > wp.static(MAX_HEIGHT_STEPS):
      wp.atomic_add(status_out, 1, 1)
  wp.atomic_add(status_out, 0, 1)


def _sensor_adrs(mjm: mujoco.MjModel, *types: mujoco.mjtSensor) -> np.ndarray:
  """sensordata addresses of every sensor of these types, in model order (`_get_sensor_names`)."""
  ids = np.flatnonzero(np.isin(mjm.sensor_type, [int(t) for t in types]))
  return np.concatenate([np.arange(mjm.sensor_adr[i], mjm.sensor_adr[i] + mjm.sensor_dim[i]) for i in ids])


class Quadruped(DMCTask):
  DOMAIN = "quadruped"
  # imu mixes the accelerometer (acceleration stage) with the gyro: tolerances are per group.
  FORCE_KEYS = {"imu": "force", "force_torque": "force"}
  # C, random actions (5 episodes): at most 4 contacts and 22 constraint rows (4 tendon
  # equalities, joint limits, condim-1 contacts of 1 row each). Lying on its side or back with
  # kicked legs it touches with more geoms; 16 limited hinges can add 16 rows.
  NCONMAX = 32
  NJMAX = 64

  def __init__(self, name: str, task: str, search_nconmax: int = SEARCH_NCONMAX, **kw):
    """Builds the task from dm_control's quadruped `task` ("run" or "walk").

    Args:
      name: registry name.
      task: dm_control task name; the desired speed is read off its `Move` task.
      search_nconmax: contacts per scratch world in the height search.
      **kw: nconmax, njmax of the stepped worlds (see `DMCTask`).
    """
    self.TASK = task
    self.search_nconmax = int(search_nconmax)
    super().__init__(name, **kw)
    self.desired_speed = float(self.env.task._desired_speed)
    mjm = self.mj_model()
    hinges = np.flatnonzero(mjm.jnt_type == JNT_HINGE)
    self._hinge_qposadr = mjm.jnt_qposadr[hinges].astype(np.int32)
    self._hinge_dofadr = mjm.jnt_dofadr[hinges].astype(np.int32)
    S = mujoco.mjtSensor
    self._imu_adr = _sensor_adrs(mjm, S.mjSENS_GYRO, S.mjSENS_ACCELEROMETER).astype(np.int32)
    self._ft_adr = _sensor_adrs(mjm, S.mjSENS_FORCE, S.mjSENS_TORQUE).astype(np.int32)
    self.velocimeter_adr = self.sensor_adr("velocimeter")
    (self.torso,) = self.ids("body", "torso")
    if mjm.jnt_type[0] != 0 or mjm.jnt_qposadr[0] != 0:
      raise ValueError("quadruped: expected the free root joint first in qpos")
    # Statistics of the last sample_initial call (host ints), for tests and logs.
    self.last_passes = 0
    self.last_overflow_passes = 0

  def prepare(self, world):
    mjm = self.mj_model()
    contacts.install(world)  # C MuJoCo's plane-capsule friction frames
    with wp.ScopedDevice(world.device):
      self.keep(
        world,
        hinge_qposadr=wp.array(self._hinge_qposadr, dtype=int),
        hinge_dofadr=wp.array(self._hinge_dofadr, dtype=int),
        imu_adr=wp.array(self._imu_adr, dtype=int),
        ft_adr=wp.array(self._ft_adr, dtype=int),
        qpos0=wp.array(mjm.qpos0.astype(np.float32), dtype=float),
        # Scratch worlds for the height search, separate from the world's Data: it starts inside
        # the floor on purpose, and its buffer counters never reach the world's overflow checks.
        # Only kinematics and collision run on it, so one constraint row suffices.
        scratch=mjw.make_data(mjm, nworld=world.nworld, nconmax=self.search_nconmax, njmax=1),
        pending=wp.zeros(world.nworld, dtype=bool),
        level=wp.zeros(world.nworld, dtype=int),
        ncon=wp.zeros(world.nworld, dtype=int),
        status=wp.zeros(3, dtype=int),
      )

  def observe(self, world):
    d, k = world.d, self.kept(world)
    wp.launch(
      _observe,
      dim=world.nworld,
      inputs=[
        k.hinge_qposadr,
        k.hinge_dofadr,
        k.imu_adr,
        k.ft_adr,
        self.velocimeter_adr,
        self.torso,
        d.qpos,
        d.qvel,
        d.act,
        d.xmat,
        d.sensordata,
      ],
      outputs=[world.obs],
      device=world.device,
    )

  def reward(self, world):
    d = world.d
    wp.launch(
      _reward,
      dim=world.nworld,
      inputs=[self.desired_speed, self.velocimeter_adr, self.torso, d.xmat, d.sensordata],
      outputs=[world.reward],
      device=world.device,
    )

  def sample_initial(self, world, slots, offset):
    """dm_control's orientation draw and `_find_non_contacting_height`, batched over slots.

    The orientation of world w's episode comes from `world_rng(seed_w, key_w, episode[w] + offset, 0)`.
    Each pass places every pending slot's candidate at its current height on the scratch worlds
    (idle ones parked 5 m up), runs kinematics and collision only (mujoco_warp's `nacon` counts
    the contacts with dist < margin + gap, as C's `ncon`; quadruped: margin = gap = 0), accepts
    the contact-free slots and raises the rest by 1 cm. Passes = the highest slot's steps + 1,
    about 100; each costs one host read.

    Raises:
      RuntimeError: if a slot is still in contact MAX_HEIGHT_STEPS cm up, or the search needs
        more than MAX_PASSES passes (only with a far too small search_nconmax).
    """
    k = self.kept(world)
    s, m = k.scratch, world.m
    if not slots.numpy().any():
      return
    pool = [world.pool_qpos, world.pool_qvel, world.pool_act]
    launch_initial(world, _draw_orientation, [k.qpos0], slots, offset, outputs=[*pool, k.pending, k.level])
    passes = overflow_passes = 0
    while True:
      wp.launch(
        _place,
        dim=world.nworld,
        inputs=[k.qpos0, k.pending, k.level, world.pool_qpos],
        outputs=[s.qpos],
        device=world.device,
      )
      mjw.kinematics(m, s)
      mjw.collision(m, s)
      contacts_per_world(s, k.ncon)
      k.status.zero_()
      wp.launch(
        _advance,
        dim=world.nworld,
        inputs=[s.naconmax, s.nacon, s.ncollision, k.ncon],
        outputs=[k.pending, k.level, world.pool_qpos, k.status],
        device=world.device,
      )
      passes += 1
      npending, ntoo_high, overflowed = (int(v) for v in k.status.numpy())
      overflow_passes += overflowed
      if npending == 0:
        break
      if ntoo_high:
        raise RuntimeError(
          f"{self.spec.name}: {ntoo_high} initial states still touch something "
          f"{MAX_HEIGHT_STEPS * HEIGHT_STEP:.1f} m up; no orientation of dm_control's quadruped "
          "needs more than ~1.05 m: the model or the collision changed"
        )
      if passes >= MAX_PASSES:
        raise RuntimeError(
          f"{self.spec.name}: height search unfinished after {passes} passes ({npending} slots "
          f"pending): overflowed passes were retried too often; raise search_nconmax "
          f"(now {self.search_nconmax})"
        )
    self.last_passes, self.last_overflow_passes = passes, overflow_passes
