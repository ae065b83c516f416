"""dm_control `humanoid`: walk and run (the study's tasks) and stand.

Source: dm_control/suite/humanoid.py and humanoid.xml (dm-control 1.0.52).
- observation (67), in this order:
  joint_angles = qpos[7:] (21, the free root joint's 7 entries dropped);
  head_height = xpos[head].z (1);
  extremities = (xpos[limb] - xpos[torso]) . R for limb in (left_hand, left_foot, right_hand,
    right_foot), R = xmat[torso] as a row-major 3x3, i.e. R^T (p_limb - p_torso): each limb's
    position in the torso frame (12);
  torso_vertical = xmat[torso] row z = (zx, zy, zz), the world z-axis in torso coordinates (3);
  com_velocity = sensordata[torso_subtreelinvel] (3, velocity stage);
  velocity = qvel (27).
- reward, with tolerance = `rewards.tolerance`:
  standing = tolerance(head_height, (1.4, inf), margin=0.35) (gaussian, value_at_margin 0.1);
  upright = tolerance(xmat[torso].zz, (0.9, inf), margin=1.9, linear, value_at_margin=0);
  small_control = (4 + mean_i tolerance(ctrl_i, (0, 0), margin=1, quadratic, value_at_margin=0)) / 5;
  move_speed = 0 (stand): dont_move = mean_k tolerance(com_velocity_k, (0, 0), margin=2) over
    k in (x, y) (gaussian 0.1); reward = small_control * standing * upright * dont_move;
  move_speed > 0 (walk 1, run 10): v = |com_velocity[x, y]|;
    move = (5 tolerance(v, (speed, inf), margin=speed, linear, value_at_margin=0) + 1) / 6;
    reward = small_control * standing * upright * move.
- initial state: repeat randomize_limited_and_rotational_joints (21 limited hinges uniform in
  range; root orientation = normalized U[0, 1)^4, root position kept at qpos0) until
  `mj_forward` finds no contact (`data.ncon == 0`); zero velocity. dm_control's acceptance
  rate is about 75% (2000 C resets, seed 0). `sample_initial` runs the same rejection sampler
  batched: see `Humanoid.sample_initial`.
- Euler at timestep 0.005 s. 25 s at control timestep 0.025 s: 1000 steps of 5 substeps. No
  early termination.
- contacts: the World's model runs `bitterwarp.kernels.contacts.install` (a mujoco_warp
  `contactfilter`), so plane-capsule friction frames are C MuJoCo's. The limbs are condim-1
  capsules, but the floor's condim 3 wins, so floor contacts have pyramidal friction; mujoco_warp
  4.0.0 turns the pyramid of a capsule steeper than 60 degrees (feet, forearms, a shin or the butt
  on the floor), which moved next-state qvel by up to 7% of its scale in one step. With C's frames the
  worst contact state is 2e-5 (docs/mujoco_warp_parity.md). The model has no boxes, so contact
  counts (the rejection sampler's) are unchanged by it.
"""

import mujoco_warp as mjw
import warp as wp

from bitterwarp.kernels import contacts
from bitterwarp.kernels.rng import world_rng
from bitterwarp.tasks import rewards
from bitterwarp.tasks.dmc import DMCTask, JointTable, contacts_per_world, launch_initial, randomize_joints

_STAND_HEIGHT = 1.4
_SPEEDS = {"stand": 0.0, "walk": 1.0, "run": 10.0}
_GAUSS = rewards.tol_args("gaussian", 0.1)
_LINEAR_0 = rewards.tol_args("linear", 0.0)
_QUADRATIC_0 = rewards.tol_args("quadratic", 0.0)

# Rejection-sampling passes before giving up. One attempt is accepted with probability ~0.75,
# so a slot still pending after this many passes means something is broken, not bad luck.
MAX_ATTEMPTS = 200


@wp.kernel(enable_backward=False)
def _observe(
  # Model:
  torso: int,
  head: int,
  limbs: wp.vec4i,
  subtreelinvel_adr: int,
  # Data in:
  qpos_in: wp.array2d[float],
  qvel_in: wp.array2d[float],
  xpos_in: wp.array2d[wp.vec3],
  xmat_in: wp.array2d[wp.mat33],
  sensordata_in: wp.array2d[float],
  # Data out:
  obs_out: wp.array2d[float],
):
  worldid = wp.tid()
  nq = qpos_in.shape[1]
  o = int(0)  # noqa: UP018 - Warp needs a typed (non-constant) value to mutate it in a loop
  for i in range(7, nq):
    obs_out[worldid, o] = qpos_in[worldid, i]
    o += 1
  obs_out[worldid, o] = xpos_in[worldid, head][2]
  o += 1
  torso_pos = xpos_in[worldid, torso]
  torso_mat = xmat_in[worldid, torso]
  for k in range(4):
    # dm_control's (p - p_torso).dot(R) is R^T (p - p_torso).
    rel = wp.transpose(torso_mat) @ (xpos_in[worldid, limbs[k]] - torso_pos)
    for j in range(3):
      obs_out[worldid, o] = rel[j]
      o += 1
  for j in range(3):
    obs_out[worldid, o] = torso_mat[2, j]
    o += 1
  for j in range(3):
    obs_out[worldid, o] = sensordata_in[worldid, subtreelinvel_adr + j]
    o += 1
  for i in range(qvel_in.shape[1]):
    obs_out[worldid, o] = qvel_in[worldid, i]
    o += 1


@wp.kernel(enable_backward=False)
def _reward(
  # Model:
  move_speed: float,
  torso: int,
  head: int,
  subtreelinvel_adr: int,
  # Data in:
  xpos_in: wp.array2d[wp.vec3],
  xmat_in: wp.array2d[wp.mat33],
  sensordata_in: wp.array2d[float],
  ctrl_in: wp.array2d[float],
  # Data out:
  reward_out: wp.array[float],
):
  worldid = wp.tid()
  g = wp.static(_GAUSS[0])
  gs = wp.static(_GAUSS[1])
  lin = wp.static(_LINEAR_0[0])
  lins = wp.static(_LINEAR_0[1])
  standing = rewards.tolerance(xpos_in[worldid, head][2], _STAND_HEIGHT, wp.inf, _STAND_HEIGHT / 4.0, g, gs)
  upright = rewards.tolerance(xmat_in[worldid, torso][2, 2], 0.9, wp.inf, 1.9, lin, lins)
  nu = ctrl_in.shape[1]
  small_control = float(0.0)  # noqa: UP018 - mutated in a loop (see above)
  for i in range(nu):
    small_control += rewards.tolerance(
      ctrl_in[worldid, i], 0.0, 0.0, 1.0, wp.static(_QUADRATIC_0[0]), wp.static(_QUADRATIC_0[1])
    )
  small_control = (4.0 + small_control / float(nu)) / 5.0
  vx = sensordata_in[worldid, subtreelinvel_adr + 0]
  vy = sensordata_in[worldid, subtreelinvel_adr + 1]
  move = float(0.0)  # noqa: UP018 - assigned in branches
  if move_speed == 0.0:
    # stand: stay put in each horizontal direction
    move = 0.5 * (rewards.tolerance(vx, 0.0, 0.0, 2.0, g, gs) + rewards.tolerance(vy, 0.0, 0.0, 2.0, g, gs))
  else:
    speed = wp.sqrt(vx * vx + vy * vy)
    move = rewards.tolerance(speed, move_speed, wp.inf, move_speed, lin, lins)
    move = (5.0 * move + 1.0) / 6.0
  reward_out[worldid] = small_control * standing * upright * move


@wp.kernel(enable_backward=False)
def _propose(
  # Model:
  jnt_type: wp.array[int],
  jnt_limited: wp.array[int],
  jnt_range: wp.array2d[float],
  jnt_qposadr: wp.array[int],
  qpos0: wp.array[float],
  attempt: int,
  # Data in:
  seed_in: wp.array[int],
  offset: int,
  pending_in: wp.array[bool],
  episode_in: wp.array[int],
  key_in: wp.array[int],
  # Data out:
  qpos_out: wp.array2d[float],
):
  """One randomize_limited_and_rotational_joints draw per pending world, on top of qpos0."""
  worldid = wp.tid()
  if not pending_in[worldid]:
    return
  for i in range(qpos_out.shape[1]):
    qpos_out[worldid, i] = qpos0[i]
  state = world_rng(seed_in[worldid], key_in[worldid], episode_in[worldid] + offset, attempt)
  randomize_joints(jnt_type, jnt_limited, jnt_range, jnt_qposadr, worldid, state, qpos_out)


@wp.kernel(enable_backward=False)
def _accept(
  # Data in:
  ncon_in: wp.array[int],
  qpos_in: wp.array2d[float],
  # Data out:
  pending_out: wp.array[bool],
  pool_qpos_out: wp.array2d[float],
  pool_qvel_out: wp.array2d[float],
  pool_act_out: wp.array2d[float],
  npending_out: wp.array[int],
):
  """Contact-free proposals become pool entries (zero velocity); the others stay pending."""
  worldid = wp.tid()
  if not pending_out[worldid]:
    return
  if ncon_in[worldid] > 0:
    wp.atomic_add(npending_out, 0, 1)
    return
  for i in range(qpos_in.shape[1]):
    pool_qpos_out[worldid, i] = qpos_in[worldid, i]
  for i in range(pool_qvel_out.shape[1]):
    pool_qvel_out[worldid, i] = 0.0
  for i in range(pool_act_out.shape[1]):
    pool_act_out[worldid, i] = 0.0
  pending_out[worldid] = False


class Humanoid(DMCTask):
  DOMAIN = "humanoid"
  FORCE_KEYS = {}  # every observation is position- or velocity-stage
  # A random-action humanoid lying on the floor touched it with at most 9 contacts (38 constraint
  # rows, 21 of them joint limits could be) in C; lying flat, each of the 20 geoms may touch.
  NCONMAX = 64
  NJMAX = 128

  def __init__(self, name: str, task: str, **kw):
    if task not in _SPEEDS:
      raise ValueError(f"humanoid task must be one of {sorted(_SPEEDS)}, got {task!r}")
    self.TASK = task
    self.move_speed = _SPEEDS[task]
    super().__init__(name, **kw)
    self.torso, self.head = self.ids("body", "torso", "head")
    self.limbs = wp.vec4i(*self.ids("body", "left_hand", "left_foot", "right_hand", "right_foot"))
    self.subtreelinvel_adr = self.sensor_adr("torso_subtreelinvel")
    # Statistics of the last sample_initial call (host ints), for tests and logs.
    self.last_passes = 0
    self.last_proposals = 0

  def prepare(self, world):
    mjm = self.mj_model()
    contacts.install(world)  # C MuJoCo's plane-capsule friction frames
    with wp.ScopedDevice(world.device):
      self.keep(
        world,
        joints=JointTable(mjm, world.device),
        # Scratch worlds for the rejection sampler: only kinematics and collision run on them, so
        # one constraint row suffices; contacts get the world's per-world budget.
        scratch=mjw.make_data(mjm, nworld=world.nworld, nconmax=world.nconmax, njmax=1),
        pending=wp.zeros(world.nworld, dtype=bool),
        ncon=wp.zeros(world.nworld, dtype=int),
        npending=wp.zeros(1, dtype=int),
      )

  def observe(self, world):
    d = world.d
    wp.launch(
      _observe,
      dim=world.nworld,
      inputs=[
        self.torso,
        self.head,
        self.limbs,
        self.subtreelinvel_adr,
        d.qpos,
        d.qvel,
        d.xpos,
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
      inputs=[
        self.move_speed,
        self.torso,
        self.head,
        self.subtreelinvel_adr,
        d.xpos,
        d.xmat,
        d.sensordata,
        d.ctrl,
      ],
      outputs=[world.reward],
      device=world.device,
    )

  def sample_initial(self, world, slots, offset):
    """dm_control's rejection sampler, batched over the slots to refill.

    Each pass proposes a new draw for every pending slot (attempt k of world w's episode uses
    the RNG stream `world_rng(seed_w, key_w, episode[w] + offset, k)`), runs kinematics and collision
    on the scratch worlds, and accepts the slots with no contact. mujoco_warp's `nacon` counts
    exactly the contacts with dist < margin + gap, as C's `ncon` (humanoid: margin = gap = 0).
    A pass costs one host read; about log(n) / log(4) passes empty n slots.

    Raises:
      RuntimeError: if the scratch contact buffer overflowed, or slots are still pending after
        MAX_ATTEMPTS passes.
    """
    k = self.kept(world)
    t, s, m = k.joints, k.scratch, world.m
    wp.copy(k.pending, slots)
    npending = int(slots.numpy().sum())
    passes = proposals = 0
    while npending > 0:
      if passes >= MAX_ATTEMPTS:
        raise RuntimeError(
          f"{self.spec.name}: {npending} initial states still in contact after {MAX_ATTEMPTS} "
          "rejection-sampling passes (dm_control accepts ~75% of draws): the model or sampler changed"
        )
      proposals += npending
      model = [t.jnt_type, t.jnt_limited, t.jnt_range, t.jnt_qposadr, t.qpos0, passes]
      launch_initial(world, _propose, model, k.pending, offset, outputs=[s.qpos])
      mjw.kinematics(m, s)
      mjw.collision(m, s)
      contacts_per_world(s, k.ncon)
      k.npending.zero_()
      wp.launch(
        _accept,
        dim=world.nworld,
        inputs=[k.ncon, s.qpos],
        outputs=[k.pending, world.pool_qpos, world.pool_qvel, world.pool_act, k.npending],
        device=world.device,
      )
      nacon = int(s.nacon.numpy()[0])
      if nacon > s.naconmax:
        raise RuntimeError(
          f"{self.spec.name}: initial-state contact check overflowed ({nacon} contacts > "
          f"naconmax {s.naconmax}); raise nconmax"
        )
      npending = int(k.npending.numpy()[0])
      passes += 1
    self.last_passes, self.last_proposals = passes, proposals
