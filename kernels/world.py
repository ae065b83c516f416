"""The batched world: N MuJoCo worlds of one task, stepped by MuJoCo Warp.

One `World` owns a mujoco_warp Model and Data for N worlds on one Warp device ("cpu" or
"cuda:k"), the task's observation/reward buffers, per-world episode counters, a pool of
initial states, and the captured step. Everything it exposes to PyTorch is a zero-copy view
(`wp.to_torch`) of Warp memory.

Step order. dm_control's default `Physics.step` runs `mj_step2`, then `mj_step` for the remaining
substeps, then `mj_step1` (the `mj_step2` finishes the `mj_step1` of the previous step's end, so
the physics is n full steps; with RK4, as acrobot's, dm_control runs n `mj_step` and an
`mj_step1`). The dm_control tasks (`task.split_step`) that do not use RK4 step exactly so:
`mjw.step2`, n - 1 `mjw.step`, `mjw.step1`. The other tasks (MetaWorld, whose reference steps
`mj_step` n times) run `mjw.step` n times, then a pass for the observation: `mjw.step1` by default,
one position/velocity pass more. A task whose observation and reward read body, site and geom poses only
(`task.obs_pass = "kinematics"`: acrobot and cartpole, both RK4, and MetaWorld; none has sensors)
gets `mjw.kinematics` there instead: the same values it reads, without the rest of `step1`, which
the next step's first `mjw.step` recomputes anyway. The one thing that step reads from the last
velocity pass is `cvel` and `cdof_dot`, in the rows of connect and weld equalities (MetaWorld's
mocap weld); for such models `mjw.com_pos` and `mjw.com_vel` follow the pose pass, so the physics
stays that of n full steps and a `step1`, bit for bit.

mujoco_warp's `step1` zeroes `sensordata`, while C MuJoCo keeps the acceleration-stage sensors of
the last `mj_step2`; we save them before `step1` and put them back, so touch/force/accelerometer
observations lag exactly as in dm_control (and zero them again before a `step2`, whose touch
sensors accumulate).

A split step starts from the `step1` of the previous step's end, so a world that resets must hold
its new state's `step1` results: the reset copies the whole per-world part of the pool's Data (its
`forward` is a superset of `step1`) and moves the pool world's contacts into the world's contact
list. Models with connect or weld equality constraints keep the n full steps: their position pass
reads the previous velocity pass's `cvel`, which a split step would leave one substep older.

Resets. mujoco_warp runs `forward` on every world, so a reset cannot be simulated for the
resetting worlds alone, and mujoco_warp's passes allocate scratch memory, which CUDA forbids
inside a conditional graph node. So every reset is precomputed: a pool holds one initial state
per world in its own mujoco_warp Data, refilled outside the step at `sync()` points (sampling,
rejection searches, then one `forward` as dm_control ends a reset, and the task's observation
kernel). A reset inside the captured step is then a masked copy of qpos, qvel, act, sensordata
and the observation from the pool (for a split step: of every per-world array and the world's
contacts): no branch, no pass over other worlds.

Non-finite actions. A NaN or infinite entry of an action is applied as 0 (then clamped to the
control range like any action), so a broken policy cannot poison the physics. Each such step is
counted per world (`nonfinite_actions`, summed in `stats()`). The world changes nothing in
`actions` itself: a caller that stores the actions it passed (the training loop's replay does)
stores the raw, non-finite values.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Protocol

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from bitterwarp.kernels import noslip, rng

# Every World's noslip pass factors the inertia matrix with one thread block per world
# (kernels/noslip.py): mujoco_warp's pass to float rounding; dog's step 1.5-2.3x faster on an H200.
noslip.install()

# Overflow bits that mean a buffer was too small: these are errors. The solver's iteration
# limits (ITERATIONS, LS_ITERATIONS) are only statistics.
BUFFER_OVERFLOW = (
  mjw.OverflowType.NEFC
  | mjw.OverflowType.NJMAX_NNZ
  | mjw.OverflowType.BROADPHASE
  | mjw.OverflowType.NARROWPHASE
  | mjw.OverflowType.CCD
  | mjw.OverflowType.EPA_HORIZON
)
ITERATION_OVERFLOW = mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS

# Which setting to raise for each buffer bit, for the error message.
_OVERFLOW_SETTING = {
  mjw.OverflowType.NEFC: "njmax (constraint rows per world)",
  mjw.OverflowType.NJMAX_NNZ: "njmax (constraint Jacobian non-zeros follow njmax * nv)",
  mjw.OverflowType.BROADPHASE: "nconmax (contacts per world)",
  mjw.OverflowType.NARROWPHASE: "nconmax (contacts per world)",
  mjw.OverflowType.CCD: "nconmax (CCD contacts follow nconmax)",
  mjw.OverflowType.EPA_HORIZON: "nconmax / the EPA horizon of mujoco_warp's collision options",
}

# A world whose |qvel| exceeds this is treated as exploded (dm_control raises PhysicsError on
# MuJoCo's own warnings; MuJoCo's badness threshold mjMAXVAL is 1e10).
MAX_ABS_QVEL = 1e6


class OverflowError_(RuntimeError):  # noqa: N801 - named to read as "overflow error"
  """Raised when mujoco_warp reports a contact or constraint buffer overflow."""


class Task(Protocol):
  """What the world needs from a task (see `bitterwarp.tasks.base.Task`)."""

  spec: Any

  def mj_model(self) -> mujoco.MjModel: ...

  def prepare(self, world: World) -> None: ...

  def observe(self, world: World) -> None: ...

  def reward(self, world: World) -> None: ...

  def sample_initial(self, world: World, slots: wp.array, offset: int) -> None: ...

  def on_reset(self, world: World, mask: wp.array) -> None: ...

  def state_arrays(self, world: World) -> dict[str, wp.array]: ...


@dataclasses.dataclass
class WorldState:
  """A saved copy of every world's state: whatever the next observation depends on.

  Attributes:
    arrays: name -> Warp array with a leading world dimension (nworld, ...).
  """

  arrays: dict[str, wp.array]


# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@wp.kernel(enable_backward=False)
def _set_ctrl(
  # Model:
  ctrlrange: wp.array2d[float],
  # Data in:
  action_in: wp.array2d[float],
  # Data out:
  ctrl_out: wp.array2d[float],
):
  """ctrl = the action clamped to ctrlrange; a non-finite entry becomes 0 (`World.step`)."""
  worldid, actid = wp.tid()
  a = action_in[worldid, actid]
  if not wp.isfinite(a):
    a = 0.0  # a non-finite action must not poison the physics (counted by _count_nonfinite_actions)
  ctrl_out[worldid, actid] = wp.clamp(a, ctrlrange[actid, 0], ctrlrange[actid, 1])


@wp.kernel(enable_backward=False)
def _count_nonfinite_actions(
  # Data in:
  action_in: wp.array2d[float],
  # Data out:
  nonfinite_actions_out: wp.array[int],
):
  """Counts, per world, the steps whose action has a non-finite entry (the step zeroes those)."""
  worldid = wp.tid()
  bad = bool(False)
  for i in range(action_in.shape[1]):
    if not wp.isfinite(action_in[worldid, i]):
      bad = True
  if bad:
    nonfinite_actions_out[worldid] = nonfinite_actions_out[worldid] + 1


@wp.kernel(enable_backward=False)
def _check_state(
  # Model:
  qpos0: wp.array2d[float],
  # Data in:
  max_abs_qvel: float,
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  bad_out: wp.array[bool],
):
  """Flags worlds whose state is non-finite or exploded, and makes their state sane.

  The flagged worlds are reset later in the same step; until then they hold qpos0 and zero
  velocity so that the following `step1` computes nothing non-finite.
  """
  worldid = wp.tid()
  bad = bool(False)
  for i in range(qpos_out.shape[1]):
    if not wp.isfinite(qpos_out[worldid, i]):
      bad = True
  for i in range(qvel_out.shape[1]):
    v = qvel_out[worldid, i]
    if not wp.isfinite(v) or wp.abs(v) > max_abs_qvel:
      bad = True
  bad_out[worldid] = bad
  if bad:
    for i in range(qpos_out.shape[1]):
      qpos_out[worldid, i] = qpos0[0, i]
    for i in range(qvel_out.shape[1]):
      qvel_out[worldid, i] = 0.0


@wp.kernel(enable_backward=False)
def _keep_acc_sensors(
  # Model:
  is_acc: wp.array[bool],
  # Data in:
  saved_in: wp.array2d[float],
  # Data out:
  sensordata_out: wp.array2d[float],
):
  """Puts back the acceleration-stage sensors that mujoco_warp's step1 zeroed."""
  worldid, i = wp.tid()
  if is_acc[i]:
    sensordata_out[worldid, i] = saved_in[worldid, i]


@wp.kernel(enable_backward=False)
def _finish_step(
  # Data in:
  episode_len: int,
  reset_on_overflow: bool,
  bad_in: wp.array[bool],
  # Data out:
  overflow_out: wp.array[int],
  steps_out: wp.array[int],
  reward_out: wp.array[float],
  terminated_out: wp.array[bool],
  truncated_out: wp.array[bool],
  done_out: wp.array[bool],
  sticky_overflow_out: wp.array[int],
  counters_out: wp.array[int],
  overflow_resets_out: wp.array[int],
):
  """Time limit, bad-state handling, overflow bookkeeping and the reset mask."""
  worldid = wp.tid()
  steps = steps_out[worldid] + 1
  steps_out[worldid] = steps
  bad = bad_in[worldid]
  # mujoco_warp only ever sets bits of d.overflow: read this step's and clear them.
  ovf = overflow_out[worldid]
  overflow_out[worldid] = 0
  # on_overflow="reset": a world that overflowed a buffer ends its episode as truncated.
  reset_ovf = reset_on_overflow and (ovf & wp.static(int(BUFFER_OVERFLOW))) != 0
  if reset_ovf:
    overflow_resets_out[worldid] = overflow_resets_out[worldid] + 1
    ovf = ovf & ~wp.static(int(BUFFER_OVERFLOW))
  terminated = terminated_out[worldid] and not bad
  truncated = steps >= episode_len or bad or reset_ovf
  r = reward_out[worldid]
  if bad or not wp.isfinite(r):
    reward_out[worldid] = 0.0
  terminated_out[worldid] = terminated
  truncated_out[worldid] = truncated and not terminated
  done = terminated or truncated
  done_out[worldid] = done
  # Sticky overflow: kept until check_overflow() (strict policy) reads it.
  sticky_overflow_out[worldid] = sticky_overflow_out[worldid] | ovf
  if bad:
    wp.atomic_add(counters_out, 0, 1)
  if ovf & wp.static(int(ITERATION_OVERFLOW)):
    wp.atomic_add(counters_out, 1, 1)


@wp.kernel(enable_backward=False)
def _final_obs(
  # Data in:
  done_in: wp.array[bool],
  bad_in: wp.array[bool],
  obs_in: wp.array2d[float],
  # Data out:
  final_obs_out: wp.array2d[float],
):
  """final_obs = the terminal observation; for a bad world, the last finite one."""
  worldid, i = wp.tid()
  if done_in[worldid] and not bad_in[worldid]:
    final_obs_out[worldid, i] = obs_in[worldid, i]


@wp.kernel(enable_backward=False)
def _load_initial(
  # Data in:
  reset_in: wp.array[bool],
  pool_qpos_in: wp.array2d[float],
  pool_qvel_in: wp.array2d[float],
  pool_act_in: wp.array2d[float],
  pool_sensordata_in: wp.array2d[float],
  pool_obs_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  act_out: wp.array2d[float],
  ctrl_out: wp.array2d[float],
  qacc_warmstart_out: wp.array2d[float],
  time_out: wp.array[float],
  sensordata_out: wp.array2d[float],
  obs_out: wp.array2d[float],
  steps_out: wp.array[int],
  episode_out: wp.array[int],
  pool_stale_out: wp.array[bool],
  counters_out: wp.array[int],
):
  """Starts a new episode in each masked world from its pool slot (mj_resetData + the state)."""
  worldid = wp.tid()
  if not reset_in[worldid]:
    return
  for i in range(qpos_out.shape[1]):
    qpos_out[worldid, i] = pool_qpos_in[worldid, i]
  for i in range(qvel_out.shape[1]):
    qvel_out[worldid, i] = pool_qvel_in[worldid, i]
    qacc_warmstart_out[worldid, i] = 0.0
  for i in range(act_out.shape[1]):
    act_out[worldid, i] = pool_act_in[worldid, i]
  for i in range(ctrl_out.shape[1]):
    ctrl_out[worldid, i] = 0.0
  for i in range(sensordata_out.shape[1]):
    sensordata_out[worldid, i] = pool_sensordata_in[worldid, i]
  for i in range(obs_out.shape[1]):
    obs_out[worldid, i] = pool_obs_in[worldid, i]
  time_out[worldid] = 0.0
  steps_out[worldid] = 0
  episode_out[worldid] = episode_out[worldid] + 1
  if pool_stale_out[worldid]:
    # Reset twice between two sync() calls: this episode reuses the previous initial state.
    wp.atomic_add(counters_out, 2, 1)
  pool_stale_out[worldid] = True


@wp.kernel(enable_backward=False)
def _select_sensors(
  # Data in:
  reset_in: wp.array[bool],
  saved_in: wp.array2d[float],
  # Data out:
  sensordata_out: wp.array2d[float],
):
  """After a refresh `forward`: worlds that did not reset get their own sensors back."""
  worldid, i = wp.tid()
  if not reset_in[worldid]:
    sensordata_out[worldid, i] = saved_in[worldid, i]


# Generic over the row dtype (float or int): Warp makes one overload per dtype at first launch.
@wp.kernel(enable_backward=False)
def _gather_rows(
  # Data in:
  index_in: wp.array[int],
  src_in: wp.array2d(dtype=Any),
  # Data out:
  dst_out: wp.array2d(dtype=Any),
):
  worldid, i = wp.tid()
  j = index_in[worldid]
  if j >= 0:
    dst_out[worldid, i] = src_in[j, i]


# Threads per world of the whole-world copies (a reset touches few worlds; rows are short).
_COPY_LANES = 32


@wp.kernel(enable_backward=False)
def _zero_acc_sensors(
  # Model:
  is_acc: wp.array[bool],
  # Data out:
  sensordata_out: wp.array2d[float],
):
  """Clears the acceleration-stage sensors that `_keep_acc_sensors` kept, before a `step2`."""
  worldid, i = wp.tid()
  if is_acc[i]:
    sensordata_out[worldid, i] = 0.0


@wp.kernel(enable_backward=False)
def _copy_world_rows(
  # Data in:
  reset_in: wp.array[bool],
  src_ptr_in: wp.array[wp.uint64],
  dst_ptr_in: wp.array[wp.uint64],
  row_bytes_in: wp.array[int],
):
  """Row `worldid` of every array pair of a copy table, for the masked worlds.

  One launch for all of mujoco_warp's per-world arrays (about a hundred; a split step's reset),
  or for the pairs a reset copies beside the state (`_collect_reset_pairs`): array f is the
  contiguous (nworld, row_bytes[f]) block at src_ptr[f] / dst_ptr[f]; rows of a multiple of 4
  bytes move as 32-bit words, others as bytes.
  """
  worldid, lane = wp.tid()
  if not reset_in[worldid]:
    return
  for f in range(src_ptr_in.shape[0]):
    nbytes = row_bytes_in[f]
    offset = wp.uint64(worldid) * wp.uint64(nbytes)
    if nbytes % 4 == 0:
      nword = nbytes // 4
      src = wp.array(ptr=src_ptr_in[f] + offset, shape=(nword,), dtype=wp.int32)
      dst = wp.array(ptr=dst_ptr_in[f] + offset, shape=(nword,), dtype=wp.int32)
      for k in range(lane, nword, wp.static(_COPY_LANES)):
        dst[k] = src[k]
    else:
      srcb = wp.array(ptr=src_ptr_in[f] + offset, shape=(nbytes,), dtype=wp.uint8)
      dstb = wp.array(ptr=dst_ptr_in[f] + offset, shape=(nbytes,), dtype=wp.uint8)
      for k in range(lane, nbytes, wp.static(_COPY_LANES)):
        dstb[k] = srcb[k]


@wp.kernel(enable_backward=False)
def _drop_contacts(
  # Data in:
  reset_in: wp.array[bool],
  nacon_in: wp.array[int],
  contact_worldid_in: wp.array[int],
  # Data out:
  contact_dist_out: wp.array[float],
  contact_includemargin_out: wp.array[float],
  contact_type_out: wp.array[int],
  contact_efc_address_out: wp.array2d[int],
):
  """Retires the contacts of the masked worlds: no constraint rows, no sensor, out of reach.

  They keep their slots until the next collision pass rebuilds the list; every mujoco_warp
  reader skips a contact without constraint rows or without the CONSTRAINT / SENSOR type bits.
  """
  conid = wp.tid()
  if conid >= nacon_in[0] or not reset_in[contact_worldid_in[conid]]:
    return
  contact_dist_out[conid] = 1.0e10
  contact_includemargin_out[conid] = 0.0
  contact_type_out[conid] = 0
  for k in range(contact_efc_address_out.shape[1]):
    contact_efc_address_out[conid, k] = -1


@wp.kernel(enable_backward=False)
def _append_contacts(
  # Data in:
  reset_in: wp.array[bool],
  pool_nacon_in: wp.array[int],
  pool_contact_worldid_in: wp.array[int],
  pool_contact_efc_address_in: wp.array2d[int],
  naconmax: int,
  src_ptr_in: wp.array[wp.uint64],
  dst_ptr_in: wp.array[wp.uint64],
  elem_words_in: wp.array[int],
  overflow_bit: int,
  # Data out:
  nacon_out: wp.array[int],
  efc_id_out: wp.array2d[int],
  sticky_overflow_out: wp.array[int],
):
  """Appends the pool's contacts of the masked worlds to the world's contact list.

  Contact field f is the contiguous (naconmax, elem_words[f]) block of 32-bit words at
  src_ptr[f] / dst_ptr[f]. The copied constraint rows (`_copy_world_rows`) name their contact in
  `efc.id`; those rows are pointed at the contact's new slot.
  """
  conid = wp.tid()
  if conid >= pool_nacon_in[0]:
    return
  worldid = pool_contact_worldid_in[conid]
  if not reset_in[worldid]:
    return
  newid = wp.atomic_add(nacon_out, 0, 1)
  if newid >= naconmax:
    wp.atomic_or(sticky_overflow_out, worldid, overflow_bit)
    return
  for f in range(src_ptr_in.shape[0]):
    nword = elem_words_in[f]
    src = wp.array(ptr=src_ptr_in[f] + wp.uint64(conid * nword * 4), shape=(nword,), dtype=wp.int32)
    dst = wp.array(ptr=dst_ptr_in[f] + wp.uint64(newid * nword * 4), shape=(nword,), dtype=wp.int32)
    for k in range(nword):
      dst[k] = src[k]
  for k in range(pool_contact_efc_address_in.shape[1]):
    adr = pool_contact_efc_address_in[conid, k]
    if adr >= 0:
      efc_id_out[worldid, adr] = newid


@wp.kernel(enable_backward=False)
def _index_to_mask(index_in: wp.array[int], mask_out: wp.array[bool]):
  worldid = wp.tid()
  mask_out[worldid] = index_in[worldid] >= 0


# ---------------------------------------------------------------------------------------------
# The world
# ---------------------------------------------------------------------------------------------


class World:
  """N worlds of one task, stepped together.

  Attributes (Warp arrays; `.torch` holds zero-copy torch views of the same memory):
    obs: observation after the step (auto-reset worlds: the first of the new episode) (N, obs_dim)
    final_obs: terminal observation, valid where `done`                               (N, obs_dim)
    reward: reward of the transition                                                  (N,)
    terminated: the episode ended in a terminal state (no bootstrap)                  (N,)
    truncated: the episode hit its time limit or was reset as bad (bootstrap)         (N,)
    done: terminated | truncated; these worlds were auto-reset                        (N,)
    bad: the world's state was non-finite or exploded this step, and was reset        (N,)
    steps: control steps into the current episode                                     (N,)
    episode: index of the current episode of each world                               (N,)
    rng_key: the key of each world's random streams (kernels.rng.world_rng)          (N,)
    rng_seed: the seed of each world's random streams                                 (N,)
    actions: the action buffer the captured step reads                                (N, act_dim)
    success: the task's success flag after the step (MetaWorld; 0 for DMC tasks)      (N,)
    nonfinite_actions: steps since `reset` whose action had a non-finite entry          (N,)
  """

  def __init__(
    self,
    task: Task,
    nworld: int,
    device: str = "cpu",
    seed: int = 0,
    nconmax: int | None = None,
    njmax: int | None = None,
    sync_every: int | None = None,
    capture: bool = True,
    episode_len: int | None = None,
    rng_keys=None,
    seeds=None,
    on_overflow: str = "reset",
    split_step: bool | None = None,
  ):
    """Builds the worlds and resets them all.

    Args:
      task: the task (from `bitterwarp.tasks.make`).
      nworld: number of worlds.
      device: Warp device, "cpu" or "cuda" / "cuda:k".
      seed: seed of every per-world random stream.
      nconmax: contacts per world; default: the task's.
      njmax: constraint rows per world; default: the task's.
      sync_every: control steps between automatic `sync()` calls (pool refill, overflow check);
        default: the episode length (a world then consumes at most one pool entry per sync).
      capture: capture the step as one Warp graph: a CUDA graph on GPUs, an APIC graph that
        Warp replays in C++ on the CPU (bit-identical to uncaptured steps, and 1.1-91x faster
        there, most where Python's per-launch cost dominates: docs/benchmarks.md).
      episode_len: control steps per episode; default: the task's time limit.
      rng_keys: per-world keys of the random streams (N ints); default: the world indices. A
        caller that lays out many agents gives each world a key derived from its agent's seed,
        so an agent's episodes don't depend on where it sits in the population.
      seeds: per-world seeds of the random streams (N ints); default: `seed` for every world.
        Worlds of two seeds in one `World` (training and validation worlds, say) draw exactly
        what they would in two, and step in one pass.
      on_overflow: what a step that overflows a contact or constraint buffer (`nconmax`,
        `njmax`) does to its world. "reset" (default): the step's result is kept as computed
        (finite, but with the rows that did not fit left out), the world's episode ends as
        truncated (bootstrapped, not terminated) and the world resets; `stats()` counts these
        as `overflow_resets`, and the next `sync()` warns. A rare state past the buffers then
        costs one episode, not a run. "raise": the strict check, the next `sync()` raises
        `OverflowError_` naming the buffer to grow. Loading a state (`restore`,
        `load_mujoco_states`, `set_states`) and refilling the reset pool raise under both.
      split_step: step in dm_control's order (`step2`, n - 1 `step`, `step1`) rather than n
        `step` and a `step1`; the same physics up to float rounding, one position/velocity pass
        fewer. Default: the task's `split_step` (the dm_control tasks), unless the model has
        connect or weld equality constraints (module docstring).
    """
    if nworld < 1:
      raise ValueError(f"nworld must be >= 1, got {nworld}")
    if on_overflow not in ("reset", "raise"):
      raise ValueError(f"on_overflow must be 'reset' or 'raise', got {on_overflow!r}")
    self.on_overflow = on_overflow
    wp.init()
    self.task = task
    self.spec = task.spec
    self.nworld = nworld
    self.device = wp.get_device(device)
    self.seed = int(seed)
    self.nconmax = int(nconmax if nconmax is not None else self.spec.nconmax)
    self.njmax = int(njmax if njmax is not None else self.spec.njmax)
    self.episode_len = int(episode_len or self.spec.episode_len)
    self.sync_every = int(sync_every or self.episode_len)
    self.n_substeps = int(self.spec.n_substeps)
    self.mjm = task.mj_model()
    mjm = self.mjm
    self.split_step = _split_step_default(task, mjm) if split_step is None else bool(split_step)
    # What runs after the substeps for the observation: step1, or the pose pass alone.
    self.obs_pass = str(getattr(task, "obs_pass", "step1"))
    if self.obs_pass not in ("step1", "kinematics"):
      raise ValueError(
        f"task {self.spec.name!r}: obs_pass must be 'step1' or 'kinematics', got {self.obs_pass!r}"
      )
    if self.obs_pass == "kinematics" and (self.split_step or mjm.nsensordata):
      # A split step starts from a full step1; sensors need step1's sensor passes.
      self.obs_pass = "step1"
    self._eq_reads_cvel = _eq_reads_cvel(mjm)
    n = nworld
    with wp.ScopedDevice(self.device):
      # put_model_kwargs(nworld=...): e.g. per-world `batch_sizes` for a model field that a task
      # changes per episode (MetaWorld coffee-push moves the machine body).
      put_kwargs = getattr(task, "put_model_kwargs", None)
      self.m = mjw.put_model(mjm, **(put_kwargs(nworld=n) if put_kwargs is not None else {}))
      # Overflow is read from d.overflow and raised by us with the task's name.
      self.m.opt.warn_overflow = 0
      self.d = mjw.make_data(mjm, nworld=n, nconmax=self.nconmax, njmax=self.njmax)
      obs_dim = int(self.spec.obs_dim)
      self.obs = wp.zeros((n, obs_dim), dtype=float)
      self.final_obs = wp.zeros((n, obs_dim), dtype=float)
      self.reward = wp.zeros(n, dtype=float)
      self.terminated = wp.zeros(n, dtype=bool)
      self.truncated = wp.zeros(n, dtype=bool)
      self.done = wp.zeros(n, dtype=bool)
      self.bad = wp.zeros(n, dtype=bool)
      self.steps = wp.zeros(n, dtype=int)
      self.episode = wp.zeros(n, dtype=int)
      keys = np.arange(n) if rng_keys is None else np.asarray(rng_keys)
      if keys.shape != (n,):
        raise ValueError(f"rng_keys must have {n} entries, got shape {keys.shape}")
      self.rng_key = wp.array(keys.astype(np.int64).astype(np.int32), dtype=int)
      seeds = np.full(n, self.seed) if seeds is None else np.asarray(seeds)
      if seeds.shape != (n,):
        raise ValueError(f"seeds must have {n} entries, got shape {seeds.shape}")
      self.rng_seed = wp.array(seeds.astype(np.int64).astype(np.int32), dtype=int)
      self.actions = wp.zeros((n, int(self.spec.act_dim)), dtype=float)
      self.success = wp.zeros(n, dtype=float)
      self.sticky_overflow = wp.zeros(n, dtype=int)
      self.nonfinite_actions = wp.zeros(n, dtype=int)
      # Episodes each world ended because a step overflowed a buffer (on_overflow="reset").
      self.overflow_resets = wp.zeros(n, dtype=int)
      self._overflow_resets_warned = 0
      # counters: [bad-state resets, solver iteration-limit hits, pool reuses]
      self.counters = wp.zeros(3, dtype=int)
      self._sensor_saved = wp.zeros((n, max(mjm.nsensordata, 1)), dtype=float)
      self._all = wp.ones(n, dtype=bool)
      is_acc = np.zeros(max(mjm.nsensordata, 1), dtype=bool)
      for i in range(mjm.nsensor):
        if mjm.sensor_needstage[i] == mujoco.mjtStage.mjSTAGE_ACC:
          adr, dim = mjm.sensor_adr[i], mjm.sensor_dim[i]
          is_acc[adr : adr + dim] = True
      self._is_acc = wp.array(is_acc, dtype=bool)
      lo_hi = np.tile(np.array([-np.inf, np.inf]), (mjm.nu, 1))
      limited = mjm.actuator_ctrllimited.astype(bool)
      lo_hi[limited] = mjm.actuator_ctrlrange[limited]
      self.ctrlrange = wp.array(lo_hi.astype(np.float32), dtype=float)
      # The action space: ctrlrange, unless the task maps actions itself (MetaWorld's mocap).
      action_range = getattr(task, "action_range", None)
      self.action_range = self.ctrlrange
      if action_range is not None:
        self.action_range = wp.array(np.asarray(action_range(), dtype=np.float32), dtype=float)
      self._qpos0 = wp.array(mjm.qpos0[None].astype(np.float32), dtype=float)
      # The pool of initial states: slot w holds world w's next episode start.
      self.pool = _Pool(self, mjw.make_data(mjm, nworld=n, nconmax=self.nconmax, njmax=self.njmax))
      self.pool_qpos, self.pool_qvel, self.pool_act = self.pool.d.qpos, self.pool.d.qvel, self.pool.d.act
      self.pool_stale = wp.zeros(n, dtype=bool)
      if self.split_step:
        self._world_copy = _world_copy_tables(self.d, self.pool.d, n)
        self._contact_copy = _contact_copy_tables(self.d, self.pool.d)
    self.torch = _TorchViews(self)
    self._graph = None
    self._capture = capture
    self._steps_since_sync = 0
    self.task.prepare(self)
    self._reset_pairs = self._collect_reset_pairs()
    # What a reset copies beside `_load_initial` (and a split step's Data copy), in one launch.
    pairs = [
      (src, dst, int(dst.shape[1] * wp.types.type_size_in_bytes(dst.dtype)))
      for src, dst in self._reset_pairs
      if not (self.split_step and dst.ptr in self._world_copy.dst_ptrs)  # moved with the Data
    ]
    self._pair_copy = _table(pairs, self.d.qpos.device) if pairs else None
    self.reset()
    if self._capture:
      # Compile and load every kernel outside the capture, then start again from a fresh reset.
      self._step_body()
      self.reset()
      with wp.ScopedCapture(device=self.device) as cap:
        self._step_body()
      self._graph = cap.graph

  # -- stepping ------------------------------------------------------------------------------

  def step(self, actions: torch.Tensor | np.ndarray | None = None) -> None:
    """Advances every world by one control step; results land in the output buffers.

    Args:
      actions: (N, act_dim) actions (a tensor, or any array-like torch takes); copied into
        `self.actions` unless it is that buffer's view. Any other shape is refused (no
        broadcasting of one action to every world). A non-finite entry is applied as 0 and
        counted (module docstring). None steps with whatever `self.actions` holds.
    """
    if actions is not None:
      view = self.torch.actions
      if not isinstance(actions, torch.Tensor):
        actions = torch.as_tensor(np.asarray(actions, dtype=np.float32))
      if actions.data_ptr() != view.data_ptr():  # (a view of the buffer is already in place)
        if actions.shape != view.shape:
          raise ValueError(
            f"actions must have shape (N, act_dim) = {tuple(view.shape)} for {self.spec.name!r}, "
            f"got {tuple(actions.shape)}"
          )
        view.copy_(actions)
    with wp.ScopedDevice(self.device):
      if self._graph is not None:
        wp.capture_launch(self._graph)
      else:
        self._step_body()
    self._steps_since_sync += 1
    if self._steps_since_sync >= self.sync_every:
      self.sync()

  def _physics(self) -> None:
    m, d = self.m, self.d
    wp.launch(
      _count_nonfinite_actions, dim=self.nworld, inputs=[self.actions], outputs=[self.nonfinite_actions]
    )
    apply_action = getattr(self.task, "apply_action", None)
    if apply_action is not None:
      apply_action(self)  # the task writes ctrl (and mocap) from self.actions
    else:
      nu = self.mjm.nu
      wp.launch(_set_ctrl, dim=(self.nworld, nu), inputs=[self.ctrlrange, self.actions], outputs=[d.ctrl])
    if self.split_step:
      # d holds the previous step's step1 (or a reset's copy of the pool's forward).
      if self.mjm.nsensordata:
        wp.launch(
          _zero_acc_sensors,
          dim=(self.nworld, self.mjm.nsensordata),
          inputs=[self._is_acc],
          outputs=[d.sensordata],
        )
      mjw.step2(m, d)
      for _ in range(self.n_substeps - 1):
        mjw.step(m, d)
    else:
      for _ in range(self.n_substeps):
        mjw.step(m, d)
    wp.launch(
      _check_state,
      dim=self.nworld,
      inputs=[self._qpos0, MAX_ABS_QVEL],
      outputs=[d.qpos, d.qvel, self.bad],
    )
    if self.obs_pass == "kinematics":
      mjw.kinematics(m, d)
      if self._eq_reads_cvel:  # the next step's connect/weld rows read cvel and cdof_dot
        mjw.com_pos(m, d)
        mjw.com_vel(m, d)
    else:
      self._step1_keep_acc_sensors()

  def _step1_keep_acc_sensors(self) -> None:
    d = self.d
    wp.copy(self._sensor_saved, d.sensordata)
    mjw.step1(self.m, d)
    if self.mjm.nsensordata:
      wp.launch(
        _keep_acc_sensors,
        dim=(self.nworld, self.mjm.nsensordata),
        inputs=[self._is_acc, self._sensor_saved],
        outputs=[d.sensordata],
      )

  def _step_body(self) -> None:
    """The whole control step: physics, task kernels, bookkeeping, masked auto-reset."""
    wp.copy(self.final_obs, self.obs)  # a bad world's final_obs stays its last finite obs
    self.terminated.zero_()
    self._physics()
    self.task.observe(self)
    self.task.reward(self)
    wp.launch(
      _finish_step,
      dim=self.nworld,
      inputs=[self.episode_len, self.on_overflow == "reset", self.bad],
      outputs=[
        self.d.overflow,
        self.steps,
        self.reward,
        self.terminated,
        self.truncated,
        self.done,
        self.sticky_overflow,
        self.counters,
        self.overflow_resets,
      ],
    )
    wp.launch(
      _final_obs,
      dim=self.obs.shape,
      inputs=[self.done, self.bad, self.obs],
      outputs=[self.final_obs],
    )
    self._reset_masked(self.done)

  def _reset_masked(self, mask: wp.array) -> None:
    """Starts a new episode in the masked worlds from their pool slots (graph-safe)."""
    d, p = self.d, self.pool
    if self.split_step:
      self._copy_pool_worlds(mask)
    wp.launch(
      _load_initial,
      dim=self.nworld,
      inputs=[mask, p.d.qpos, p.d.qvel, p.d.act, p.d.sensordata, p.obs],
      outputs=[
        d.qpos,
        d.qvel,
        d.act,
        d.ctrl,
        d.qacc_warmstart,
        d.time,
        d.sensordata,
        self.obs,
        self.steps,
        self.episode,
        self.pool_stale,
        self.counters,
      ],
    )
    pc = self._pair_copy
    if pc is not None:
      wp.launch(
        _copy_world_rows, dim=(self.nworld, _COPY_LANES), inputs=[mask, pc.src_ptr, pc.dst_ptr, pc.row_bytes]
      )
    self.task.on_reset(self, mask)

  def _copy_pool_worlds(self, mask: wp.array) -> None:
    """The masked worlds become their pool worlds, through the pool's `forward` (split step).

    Every per-world array of the pool's Data moves in one launch; the worlds' contacts are
    retired and the pool's appended, with their constraint rows re-pointed.
    """
    d, p = self.d, self.pool.d
    wc, cc = self._world_copy, self._contact_copy
    naconmax = d.contact.worldid.shape[0]
    wp.launch(
      _drop_contacts,
      dim=naconmax,
      inputs=[mask, d.nacon, d.contact.worldid],
      outputs=[d.contact.dist, d.contact.includemargin, d.contact.type, d.contact.efc_address],
    )
    wp.launch(
      _copy_world_rows, dim=(self.nworld, _COPY_LANES), inputs=[mask, wc.src_ptr, wc.dst_ptr, wc.row_bytes]
    )
    wp.launch(
      _append_contacts,
      dim=p.contact.worldid.shape[0],
      inputs=[
        mask,
        p.nacon,
        p.contact.worldid,
        p.contact.efc_address,
        naconmax,
        cc.src_ptr,
        cc.dst_ptr,
        cc.row_bytes,
        int(mjw.OverflowType.NARROWPHASE),
      ],
      outputs=[d.nacon, d.efc.id, self.sticky_overflow],
    )

  def _collect_reset_pairs(self) -> list[tuple[wp.array, wp.array]]:
    """(pool, world) array pairs a reset copies beside the state: mocap, then the task's.

    mj_resetData puts the mocap bodies back, so the pool's mocap (the model's unless the task's
    `sample_initial` writes it) starts every episode. A task's `reset_pairs(world)` adds its own
    per-world buffers (pool side first). Views are made once here, outside any graph capture.

    With equality constraints, mujoco_warp's `make_constraint` (position stage) reads `cvel` and
    `cdof_dot` left by the previous velocity pass. A reset takes them from the pool's reset
    `forward`, as `restore`'s `forward` computes them; otherwise the first step of an episode
    would read the previous episode's, and a resumed run would diverge after a reset. (Appended
    last, so the task pairs keep their `pool_pair_*` checkpoint names.)
    """
    pairs = []
    if self.mjm.nmocap:
      pairs += [(self.pool.d.mocap_pos, self.d.mocap_pos), (self.pool.d.mocap_quat, self.d.mocap_quat)]
    task_pairs = getattr(self.task, "reset_pairs", None)
    if task_pairs is not None:
      pairs += list(task_pairs(self))
    if self.mjm.neq:
      pairs += [(self.pool.d.cvel, self.d.cvel), (self.pool.d.cdof_dot, self.d.cdof_dot)]
    out = []
    for src, dst in pairs:
      if dst.size == 0:
        continue
      src2, dst2 = _rows(src), _rows(dst)
      if src2.shape != dst2.shape or src2.dtype != dst2.dtype:
        raise ValueError(f"reset pair mismatch: {src2.shape} {src2.dtype} -> {dst2.shape} {dst2.dtype}")
      out.append((src2, dst2))
    return out

  def _refill_pool(self, slots: wp.array, offset: int) -> None:
    """New initial states for the pool slots in `slots`, then dm_control's reset `forward`."""
    self.task.sample_initial(self, slots, offset)
    self._pool_forward(slots, offset)

  def _pool_forward(self, slots: wp.array | None = None, offset: int = 0) -> None:
    """dm_control's reset `forward` on every pool world, then the pool's observations.

    Args:
      slots: (nworld,) the slots that took a new initial state, checked against the buffers
        (None: every slot, e.g. a pool restored from a checkpoint).
      offset: episodes ahead of each world's current one that the slots hold (for the message).
    """
    # forward runs on every pool world; untouched slots recompute the same values. dm_control's
    # reset ends with Physics.after_reset: mj_forward with actuation disabled, so a reset
    # observation's acceleration-stage sensors carry no actuator force (dog starts with random
    # activations).
    flags = self.m.opt.disableflags
    self.m.opt.disableflags = flags | mjw.DisableBit.ACTUATION
    episode = self.episode.numpy()
    try:
      self._forward_checked(
        self.pool.d,
        lambda w: f"world {w}'s next initial state (pool slot {w}, episode {int(episode[w]) + offset})",
        mask=slots,
      )
    finally:
      self.m.opt.disableflags = flags
    self.task.observe(self.pool)

  # -- episodes, pool, host checks -----------------------------------------------------------

  def reset(self, seed: int | None = None) -> None:
    """Starts episode 0 in every world (same seed, same episodes)."""
    if seed is not None:
      self.seed = int(seed)
      self.rng_seed.fill_(self.seed)
    with wp.ScopedDevice(self.device):
      self.episode.fill_(-1)  # _load_initial increments to 0
      self.pool_stale.zero_()
      self.counters.zero_()
      self.nonfinite_actions.zero_()
      self.sticky_overflow.zero_()
      self.overflow_resets.zero_()
      self._overflow_resets_warned = 0
      self.done.zero_()
      self.terminated.zero_()
      self.truncated.zero_()
      self.reward.zero_()
      self.success.zero_()
      self._refill_pool(self._all, 1)
      self._reset_masked(self._all)
      self.pool_stale.zero_()
      self._refill_pool(self._all, 1)
      wp.copy(self.final_obs, self.obs)
    self._steps_since_sync = 0

  def sync(self) -> dict[str, int]:
    """The host's look at the worlds: refills used pool slots, raises on buffer overflow
    (on_overflow="raise") or warns of the worlds it reset (on_overflow="reset").

    Returns:
      `stats()`.
    """
    with wp.ScopedDevice(self.device):
      self._refill_pool(self.pool_stale, 1)
      self.pool_stale.zero_()
      self.check_overflow()
      self._warn_overflow_resets()
    self._steps_since_sync = 0
    return self.stats()

  def stats(self) -> dict[str, int]:
    """Counters since the last `reset`, over all worlds.

    Returns:
      bad_resets: worlds reset because their state went non-finite or exploded.
      iteration_limit_hits: world steps whose solver hit its iteration limit.
      pool_reuses: episodes that reused the previous initial state (two resets between syncs).
      nonfinite_actions: world steps whose action had a non-finite entry, applied as 0 (the
        per-world counts are `nonfinite_actions`).
      overflow_resets: episodes ended (as truncated) because a step overflowed a contact or
        constraint buffer (`on_overflow="reset"`; per world: `overflow_resets`).
    """
    c = self.counters.numpy()
    return {
      "bad_resets": int(c[0]),
      "iteration_limit_hits": int(c[1]),
      "pool_reuses": int(c[2]),
      "nonfinite_actions": int(self.nonfinite_actions.numpy().sum()),
      "overflow_resets": int(self.overflow_resets.numpy().sum()),
    }

  def _warn_overflow_resets(self) -> None:
    per_world = self.overflow_resets.numpy()
    total = int(per_world.sum())
    if total <= self._overflow_resets_warned:
      return
    worlds = np.flatnonzero(per_world)
    warnings.warn(
      f"task {self.spec.name!r}: {total - self._overflow_resets_warned} step(s) overflowed a contact or "
      f"constraint buffer (nconmax={self.nconmax}, njmax={self.njmax}) since the last warning; those "
      f"worlds (first: {worlds[:5].tolist()}) ended their episode as truncated and reset "
      f"({total} since reset). Raise World(..., nconmax=..., njmax=...) to keep such states.",
      RuntimeWarning,
      stacklevel=3,
    )
    self._overflow_resets_warned = total

  def check_overflow(self) -> None:
    """Raises if any world overflowed a contact or constraint buffer since the last check."""
    sticky = self.sticky_overflow.numpy()
    bits = int(np.bitwise_or.reduce(sticky)) & int(BUFFER_OVERFLOW)
    if not bits:
      return
    worlds = np.flatnonzero(sticky & int(BUFFER_OVERFLOW))
    names = [t.name for t in mjw.OverflowType if t.value and (bits & t.value) and t in _OVERFLOW_SETTING]
    settings = sorted({_OVERFLOW_SETTING[t] for t in mjw.OverflowType if t in _OVERFLOW_SETTING and bits & t})
    raise OverflowError_(
      f"task {self.spec.name!r}: mujoco_warp buffer overflow ({', '.join(names)}) in {worlds.size} of "
      f"{self.nworld} worlds (first: {worlds[:5].tolist()}) with nconmax={self.nconmax}, "
      f"njmax={self.njmax}. Raise {' and '.join(settings)}: World(..., nconmax=..., njmax=...) or the "
      f"task's defaults in bitterwarp.tasks."
    )

  def random_actions(self, out: torch.Tensor | None = None) -> torch.Tensor:
    """Uniform random actions keyed by (seed, world, episode, step), into `actions` (or `out`,
    an (N, act_dim) float32 tensor on the world's device); returns the tensor written."""
    target = self.actions if out is None else wp.from_torch(out)
    lo_hi = self.action_range
    wp.launch(
      rng.uniform_actions,
      dim=(self.nworld, self.actions.shape[1]),
      inputs=[self.rng_seed, self.episode, self.rng_key, self.steps, lo_hi],
      outputs=[target],
      device=self.device,
    )
    return self.torch.actions if out is None else out

  # -- state save / restore ------------------------------------------------------------------

  def _state_arrays(self) -> dict[str, wp.array]:
    d = self.d
    arrays = {
      "qpos": d.qpos,
      "qvel": d.qvel,
      "act": d.act,
      "ctrl": d.ctrl,
      "qacc_warmstart": d.qacc_warmstart,
      "sensordata": d.sensordata,
      "time": d.time,
      "mocap_pos": d.mocap_pos,
      "mocap_quat": d.mocap_quat,
      "steps": self.steps,
      "episode": self.episode,
    }
    arrays.update(self.task.state_arrays(self))
    return arrays

  def save(self) -> WorldState:
    """Copies the state of every world (cheap: a few device copies)."""
    with wp.ScopedDevice(self.device):
      return WorldState({k: wp.clone(a) for k, a in self._state_arrays().items()})

  def restore(self, state: WorldState, index: np.ndarray | wp.array | torch.Tensor) -> None:
    """World w takes the saved state of world `index[w]`; worlds with index -1 are untouched.

    `restore(state, arange(N))` restores everything; `restore(state, where(mask, src, -1))`
    copies one saved world into many. A `forward` on all worlds follows, so the next step
    starts exactly as it would have from the saved state. If that `forward` needs more
    contacts or constraint rows than the buffers hold, `OverflowError_` names the state and
    the buffer to grow (the rows that did not fit would otherwise be dropped without a word).
    """
    if isinstance(index, torch.Tensor):
      index = index.detach().cpu().numpy()
    host_index = index.numpy() if isinstance(index, wp.array) else np.asarray(index, dtype=np.int64)
    self._restore(state, index, lambda w: f"saved world {int(host_index[w])} (restored into world {w})")

  def _restore(self, state: WorldState, index, label, keep_sensors: bool = True) -> None:
    """`restore`; `label(w)` names the state world w took, for an overflow error. With
    `keep_sensors=False` every world keeps the sensors its `forward` computed."""
    with wp.ScopedDevice(self.device):
      if not isinstance(index, wp.array):
        index = wp.array(np.asarray(index, dtype=np.int32), dtype=int)
      if index.shape[0] != self.nworld:
        raise ValueError(f"index must have {self.nworld} entries, got {index.shape[0]}")
      live = self._state_arrays()
      for name, src in state.arrays.items():
        dst = live[name]
        if dst.size == 0:
          continue
        src2, dst2 = _rows(src), _rows(dst)
        wp.launch(_gather_rows, dim=dst2.shape, inputs=[index, src2], outputs=[dst2])
      # Recompute derived quantities; restored worlds keep the sensors they had when saved.
      mask = wp.zeros(self.nworld, dtype=bool)
      wp.launch(_index_to_mask, dim=self.nworld, inputs=[index], outputs=[mask])
      d = self.d
      wp.copy(self._sensor_saved, d.sensordata)
      self._forward_checked(d, label, mask=mask)
      if self.mjm.nsensordata and keep_sensors:
        wp.launch(
          _select_sensors,
          dim=(self.nworld, self.mjm.nsensordata),
          inputs=[_all_false(self), self._sensor_saved],
          outputs=[d.sensordata],
        )
      self.task.observe(self)
      wp.copy(self.final_obs, self.obs)

  def _forward_checked(self, d, label, mask: wp.array | None = None) -> None:
    """`mjw.forward(m, d)`, then raises if it did not fit the contact or constraint buffers.

    mujoco_warp keeps counting rows and contacts past its buffers (`nefc`, `nacon`,
    `ncollision` go on growing while the rows that did not fit are dropped), but flags the
    row and contact overflows in `d.overflow` only inside a step, so a bare `forward` is
    checked here, on the host.

    Args:
      d: the Data (the world's or the pool's).
      label: world index -> a name of the state it holds, for the message.
      mask: (nworld,) bool, the worlds that took a new state (None: all); the others only
        recompute what they had.
    """
    d.overflow.zero_()  # the worlds' earlier bits went into sticky_overflow at their step's end
    mjw.forward(self.m, d)
    nefc = d.nefc.numpy()
    bits = d.overflow.numpy() & int(BUFFER_OVERFLOW)
    nacon, ncollision = int(d.nacon.numpy()[0]), int(d.ncollision.numpy()[0])
    naconmax = int(d.naconmax)
    over_rows = (nefc > self.njmax) | ((bits & int(mjw.OverflowType.NJMAX_NNZ)) != 0)
    if mask is not None:
      over_rows &= mask.numpy()
    problems = []
    if over_rows.any():
      worlds = np.flatnonzero(over_rows)
      names = "; ".join(f"{label(int(w))}: {int(nefc[w])} rows" for w in worlds[:5])
      problems.append(
        f"{worlds.size} state(s) need more constraint rows than njmax={self.njmax} ({names}); "
        f"raise njmax to at least {int(nefc[worlds].max())}"
      )
    ccd_bits = int(mjw.OverflowType.CCD | mjw.OverflowType.EPA_HORIZON)
    if nacon > naconmax or ncollision > naconmax or (bits & ccd_bits).any():
      # The contact buffer is shared by all worlds: the count is per batch, not per state.
      need = -(-max(nacon, ncollision) // self.nworld)
      problems.append(
        f"the {self.nworld} states together make {max(nacon, ncollision)} contact candidates, over "
        f"naconmax={naconmax} (nconmax={self.nconmax} per world); raise nconmax to at least {need}"
      )
    if problems:
      raise OverflowError_(
        f"task {self.spec.name!r}: loading a state would drop constraints. "
        + " ".join(p + "." for p in problems)
        + " World(..., nconmax=..., njmax=...) or the task's defaults in bitterwarp.tasks."
      )

  def _resume_arrays(self) -> dict[str, wp.array]:
    """Arrays a resumed world needs beyond `save()`: outputs, the pool, counters."""
    p = self.pool
    arrays = {
      "obs": self.obs,
      "final_obs": self.final_obs,
      "pool_qpos": p.d.qpos,
      "pool_qvel": p.d.qvel,
      "pool_act": p.d.act,
      "pool_sensordata": p.d.sensordata,
      "pool_obs": p.obs,
      "pool_stale": self.pool_stale,
      "counters": self.counters,
      "sticky_overflow": self.sticky_overflow,
      "nonfinite_actions": self.nonfinite_actions,
      "overflow_resets": self.overflow_resets,
    }
    # The pool side of every reset pair: mocap and the task's episode buffers.
    arrays.update({f"pool_pair_{i}": src for i, (src, _) in enumerate(self._reset_pairs)})
    return arrays

  def state_dict(self) -> dict:
    """Everything the world's next steps depend on, as host arrays (for checkpoints).

    `load_state_dict` of this on a world of the same task and size continues bit-exactly on
    the CPU: the worlds' state (`save`), the initial-state pool with its task buffers, the
    counters and the sync phase.
    """
    return {
      "arrays": {k: np.array(a.numpy(), copy=True) for k, a in self.save().arrays.items()},
      "extra": {k: np.array(a.numpy(), copy=True) for k, a in self._resume_arrays().items()},
      "steps_since_sync": int(self._steps_since_sync),
      "seed": int(self.seed),
      "seeds": self.rng_seed.numpy().copy(),
      "nworld": int(self.nworld),
    }

  @staticmethod
  def concat_state_dicts(sds: list[dict]) -> dict:
    """`state_dict`s of worlds of one task, end to end: the state of one World of all their worlds
    (each with its own seed), which `load_state_dict` takes. Their sync phases must agree."""
    phases = {sd["steps_since_sync"] for sd in sds}
    if len(phases) != 1:
      raise ValueError(f"worlds at different sync phases {sorted(phases)} cannot be joined")

    def cat(key):
      return {k: np.concatenate([sd[key][k] for sd in sds]) for k in sds[0][key]}

    extra = cat("extra")
    extra["counters"] = sum(sd["extra"]["counters"] for sd in sds)  # per World, not per world
    seeds = [_seeds_of(sd) for sd in sds]
    return {
      "arrays": cat("arrays"),
      "extra": extra,
      "steps_since_sync": phases.pop(),
      "seed": sds[0]["seed"],
      "seeds": np.concatenate(seeds),
      "nworld": sum(sd["nworld"] for sd in sds),
    }

  @staticmethod
  def split_state_dict(sd: dict, n: int) -> list[dict]:
    """A `state_dict` cut into its first n worlds and the rest (`concat_state_dicts` undone; the
    per-World counters stay with the first part)."""

    def part(lo, hi):
      extra = {k: v[lo:hi] for k, v in sd["extra"].items() if k != "counters"}
      extra["counters"] = sd["extra"]["counters"] if lo == 0 else np.zeros_like(sd["extra"]["counters"])
      seeds = _seeds_of(sd)[lo:hi]
      return {
        "arrays": {k: v[lo:hi] for k, v in sd["arrays"].items()},
        "extra": extra,
        "steps_since_sync": sd["steps_since_sync"],
        "seed": int(seeds[0]),
        "seeds": seeds,
        "nworld": hi - lo,
      }

    return [part(0, n), part(n, sd["nworld"])]

  def load_state_dict(self, sd: dict) -> None:
    """Restores `state_dict` output into a world of the same task and size."""
    if sd["nworld"] != self.nworld:
      raise ValueError(f"checkpoint has {sd['nworld']} worlds, this world {self.nworld}")
    self.seed = int(sd["seed"])
    self.rng_seed.assign(_seeds_of(sd).astype(np.int32))
    live = self.save().arrays
    with wp.ScopedDevice(self.device):
      # (empty arrays, e.g. mocap of a model without mocap bodies, are skipped by `restore`)
      ws = WorldState(
        {k: wp.array(v, dtype=live[k].dtype) if v.size else live[k] for k, v in sd["arrays"].items()}
      )
      self.restore(ws, np.arange(self.nworld))
      dst = self._resume_arrays()
      extra = dict(sd["extra"])
      # Checkpoints from before the non-finite action and overflow-reset counts: they start at 0.
      extra.setdefault("nonfinite_actions", np.zeros(self.nworld, dtype=np.int32))
      extra.setdefault("overflow_resets", np.zeros(self.nworld, dtype=np.int32))
      if set(dst) != set(extra):
        raise ValueError(f"checkpoint world buffers {sorted(extra)} != {sorted(dst)}")
      for k, a in dst.items():
        if a.size:
          wp.copy(a, wp.array(extra[k], dtype=a.dtype))
      self._overflow_resets_warned = int(self.overflow_resets.numpy().sum())
      if self.split_step:
        self._pool_forward()  # a split step's reset copies the pool's derived arrays too
    self._steps_since_sync = int(sd["steps_since_sync"])

  def load_mujoco_states(self, datas: list[mujoco.MjData]) -> None:
    """Sets world i to C MuJoCo state `datas[i]` (qpos, qvel, act, ctrl, warm start, sensors).

    The parity tests use this to step both simulators from the same state. The sensors are
    copied from `datas` (the next step's lagging acceleration-stage sensors start as C's);
    `set_states` computes them instead. Raises `OverflowError_` naming `datas[i]` if a state
    needs more contacts or constraint rows than the buffers hold.
    """
    if len(datas) != self.nworld:
      raise ValueError(f"need {self.nworld} MjData, got {len(datas)}")
    state = self.save()
    host = {k: a.numpy() for k, a in state.arrays.items()}
    for i, dat in enumerate(datas):
      for k in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "sensordata"):
        src = getattr(dat, k)
        if src.shape != host[k][i].shape:
          raise ValueError(
            f"datas[{i}].{k} has {src.size} entries, task {self.spec.name!r} expects "
            f"{host[k][i].size} (nq={self.mjm.nq}, nv={self.mjm.nv}, na={self.mjm.na}, nu={self.mjm.nu}): "
            f"a state of another model"
          )
        if src.size:
          host[k][i] = src
      host["time"][i] = dat.time
      if self.mjm.nmocap:
        host["mocap_pos"][i] = dat.mocap_pos
        host["mocap_quat"][i] = dat.mocap_quat
      host["steps"][i] = 0
    with wp.ScopedDevice(self.device):
      loaded = WorldState({k: wp.array(v, dtype=state.arrays[k].dtype) for k, v in host.items()})
    self._restore(loaded, np.arange(self.nworld), lambda w: f"datas[{w}]")

  def set_states(
    self,
    qpos: np.ndarray,
    qvel: np.ndarray,
    act: np.ndarray | None = None,
    ctrl: np.ndarray | None = None,
    time: np.ndarray | None = None,
    *,
    actions: np.ndarray | None = None,
    mocap_pos: np.ndarray | None = None,
    mocap_quat: np.ndarray | None = None,
    qacc_warmstart: np.ndarray | None = None,
    task_state: dict[str, np.ndarray] | None = None,
  ) -> None:
    """Puts physical states into the worlds and evaluates them with bitterwarp's own physics.

    World i takes row i of every array. A `forward` follows (C MuJoCo's `mj_forward` at each
    state, with its ctrl: every sensor, acceleration-stage ones included, is computed at the
    state), then the task's observation and reward kernels: read them from `obs` and `reward`
    (or `torch.obs`, `torch.reward`). Episode counters restart (steps = 0); the next `step`
    continues from these states. No C `MjData` is needed; `load_mujoco_states` copies C's.

    Args:
      qpos: (N, nq) joint positions.
      qvel: (N, nv) joint velocities.
      act: (N, na) actuator activations; default 0.
      ctrl: (N, nu) controls; default 0. A task without its own action mapping (DMC) also
        takes them as the actions its reward reads.
      time: (N,) simulation time; default 0.
      actions: (N, act_dim) the actions the reward reads (MetaWorld's grip effort); default:
        ctrl for DMC tasks, 0 otherwise.
      mocap_pos, mocap_quat: (N, nmocap, 3) / (N, nmocap, 4); default: the worlds' current.
      qacc_warmstart: (N, nv) the solver's warm start; default 0 (it moves the next step's
        solution only within the solver's tolerance).
      task_state: the task's own per-world buffers by name (`task.state_arrays`), each with a
        leading world dimension; unnamed ones keep their current values. MetaWorld's episode
        buffers: `mw_goal` (N, 3) the goal (`_target_pos`); `mw_obj_init` (N, 3) the object's
        start (`obj_init_pos`); `mw_prev_frame` (N, 18) the frame the observation stacks
        (`_prev_obs`; at a reset it is the current frame); `mw_rand_vec` (N, nrand) the
        episode's random vector; `mw_ep` (N, k) the task's own episode constants (its
        `EP_FIELDS`, e.g. stick-pull's stick start). The hand start (`hand_init_pos`,
        `init_tcp`) is one constant per task, not a per-world buffer.

    Raises:
      ValueError: an array of the wrong shape (the message names the expected one, with the
        model's nq/nv/na/nu), or an unknown `task_state` name.
      OverflowError_: a state needs more contacts or constraint rows than the buffers hold.
    """
    n, mjm = self.nworld, self.mjm
    state = self.save()
    host = {k: a.numpy().copy() for k, a in state.arrays.items()}
    sizes = f"nq={mjm.nq}, nv={mjm.nv}, na={mjm.na}, nu={mjm.nu}, nmocap={mjm.nmocap}"

    def put(name: str, value, key: str | None = None) -> None:
      key = key or name
      want = host[key].shape
      arr = np.asarray(value, dtype=np.float64 if host[key].dtype.kind == "f" else host[key].dtype)
      if arr.shape != want:
        raise ValueError(
          f"task {self.spec.name!r}: {name} has shape {arr.shape}, expected {want} ({n} worlds; {sizes})"
        )
      host[key] = arr.astype(host[key].dtype)

    put("qpos", qpos)
    put("qvel", qvel)
    zeros = {k: np.zeros_like(host[k]) for k in ("act", "ctrl", "time", "qacc_warmstart")}
    for name, value in (("act", act), ("ctrl", ctrl), ("time", time), ("qacc_warmstart", qacc_warmstart)):
      put(name, zeros[name] if value is None else value)
    if mocap_pos is not None:
      put("mocap_pos", np.asarray(mocap_pos).reshape(n, -1, 3) if mjm.nmocap else mocap_pos)
    if mocap_quat is not None:
      put("mocap_quat", np.asarray(mocap_quat).reshape(n, -1, 4) if mjm.nmocap else mocap_quat)
    own = set(self.task.state_arrays(self))
    for name, value in (task_state or {}).items():
      if name not in own:
        raise ValueError(f"task {self.spec.name!r} has no per-world buffer {name!r}; it has {sorted(own)}")
      put(f"task_state[{name!r}]", value, key=name)
    host["steps"][:] = 0
    if actions is None:
      own_mapping = getattr(self.task, "action_range", None) is not None
      actions = np.zeros(self.actions.shape) if own_mapping else host["ctrl"]
    acts = np.asarray(actions, dtype=np.float32)
    if acts.shape != tuple(self.actions.shape):
      raise ValueError(
        f"task {self.spec.name!r}: actions has shape {acts.shape}, expected {tuple(self.actions.shape)}"
      )
    with wp.ScopedDevice(self.device):
      loaded = WorldState({k: wp.array(v, dtype=state.arrays[k].dtype) for k, v in host.items()})
      # A state given as arrays has no sensors of its own: it keeps those its forward computes.
      self._restore(loaded, np.arange(n), lambda w: f"state {w}", keep_sensors=False)
      self.actions.assign(acts)
      self.task.reward(self)


def _seeds_of(sd: dict) -> np.ndarray:
  """The per-world seeds of a `World.state_dict` (one from before per-world seeds: the one seed)."""
  return np.asarray(sd.get("seeds", np.full(sd["nworld"], sd["seed"])))


def _all_false(world: World) -> wp.array:
  if not hasattr(world, "_none"):
    world._none = wp.zeros(world.nworld, dtype=bool, device=world.device)
  return world._none


def _rows(a: wp.array) -> wp.array:
  """A (nworld, k) scalar view of a contiguous per-world array (vectors flattened)."""
  scalar = getattr(a.dtype, "_wp_scalar_type_", a.dtype)
  length = wp.types.type_size(a.dtype)
  k = int(a.size // a.shape[0]) * length if a.shape[0] else 0
  if scalar not in (wp.float32, wp.int32):
    raise TypeError(f"unsupported state dtype {a.dtype}; store per-world state as float or int")
  return wp.array(ptr=a.ptr, dtype=scalar, shape=(a.shape[0], max(k, 1)), device=a.device, copy=False)


def _eq_reads_cvel(mjm: mujoco.MjModel) -> bool:
  """Whether the position pass reads the last velocity pass (`cvel`, `cdof_dot`): the rows of
  connect and weld equalities do."""
  return bool(np.isin(np.asarray(mjm.eq_type), [mujoco.mjtEq.mjEQ_CONNECT, mujoco.mjtEq.mjEQ_WELD]).any())


def _split_step_default(task, mjm: mujoco.MjModel) -> bool:
  """The task's `split_step`, except for RK4 (dm_control itself then runs n `mj_step` and an
  `mj_step1`: `Physics._step_with_up_to_date_position_velocity_locations`) and where
  connect/weld equalities make the position pass read `cvel`."""
  if not getattr(task, "split_step", False) or mjm.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
    return False
  return not _eq_reads_cvel(mjm)


@dataclasses.dataclass
class _CopyTable:
  """Pointers and row sizes of array pairs for `_copy_world_rows` / `_append_contacts`.

  Attributes:
    src_ptr: source base addresses          (narray,)
    dst_ptr: destination base addresses     (narray,)
    row_bytes: bytes per row (per world) or 32-bit words per element (contacts)  (narray,)
    dst_ptrs: the destination addresses, on the host
    keep: the arrays, so that the addresses stay valid
  """

  src_ptr: wp.array
  dst_ptr: wp.array
  row_bytes: wp.array
  dst_ptrs: set
  keep: list


def _data_arrays(data, prefix: str = "") -> dict[str, wp.array]:
  """Every Warp array of a mujoco_warp Data (nested dataclasses: `efc.J`, `contact.dist`, ...)."""
  out = {}
  for f in dataclasses.fields(data):
    v = getattr(data, f.name)
    if isinstance(v, wp.array):
      out[prefix + f.name] = v
    elif dataclasses.is_dataclass(v):
      out.update(_data_arrays(v, prefix + f.name + "."))
  return out


def _table(pairs: list[tuple[wp.array, wp.array, int]], device) -> _CopyTable:
  src = [a.ptr for a, _, _ in pairs]
  dst = [b.ptr for _, b, _ in pairs]
  size = [k for _, _, k in pairs]
  return _CopyTable(
    wp.array(np.array(src, dtype=np.uint64), dtype=wp.uint64, device=device),
    wp.array(np.array(dst, dtype=np.uint64), dtype=wp.uint64, device=device),
    wp.array(np.array(size, dtype=np.int32), dtype=int, device=device),
    set(dst),
    [a for a, _, _ in pairs] + [b for _, b, _ in pairs],
  )


# Data arrays that are not per world even where their first dimension happens to be nworld.
_GLOBAL_DATA = ("nacon", "ncollision")


def _world_copy_tables(d, pool_d, nworld: int) -> _CopyTable:
  """Every non-empty per-world array of `d` with its `pool_d` twin (contacts excluded)."""
  dst, src = _data_arrays(d), _data_arrays(pool_d)
  pairs = []
  for name, a in dst.items():
    if name.startswith("contact.") or name in _GLOBAL_DATA or a.size == 0 or a.shape[0] != nworld:
      continue
    b = src[name]
    if not (a.is_contiguous and b.is_contiguous) or a.shape != b.shape or a.dtype != b.dtype:
      raise ValueError(f"mujoco_warp Data.{name}: cannot copy per world ({a.shape}, {b.shape})")
    pairs.append((b, a, int(a.size * wp.types.type_size_in_bytes(a.dtype) // nworld)))
  return _table(pairs, d.qpos.device)


def _contact_copy_tables(d, pool_d) -> _CopyTable:
  """Every non-empty contact array of `pool_d` with its `d` twin, in 32-bit words per contact."""
  dst, src = _data_arrays(d.contact), _data_arrays(pool_d.contact)
  pairs = []
  for name, a in dst.items():
    if a.size == 0:
      continue
    b = src[name]
    nbytes = a.size * wp.types.type_size_in_bytes(a.dtype) // a.shape[0]
    if nbytes % 4 or not (a.is_contiguous and b.is_contiguous) or a.shape != b.shape:
      raise ValueError(f"mujoco_warp Contact.{name}: cannot copy per contact ({a.shape}, {a.dtype})")
    pairs.append((b, a, int(nbytes // 4)))
  return _table(pairs, d.qpos.device)


class _Pool:
  """The initial-state pool: a second Data whose world w holds world w's next episode start.

  It has the fields a task's `observe` kernel reads (d, m, obs, nworld, device), so the pool's
  observations come from the task's own kernel.

  Attributes:
    d: pool Data, reset state after `forward`     (nworld worlds)
    obs: the observation at each pool state       (nworld, obs_dim)
  """

  def __init__(self, world: World, d):
    self.world = world
    self.m = world.m
    self.d = d
    self.mjm = world.mjm
    self.spec = world.spec
    self.nworld = world.nworld
    self.device = world.device
    self.obs = wp.zeros_like(world.obs)


class _TorchViews:
  """Zero-copy torch views of a world's buffers (`wp.to_torch`)."""

  def __init__(self, world: World):
    self.obs = wp.to_torch(world.obs)
    self.final_obs = wp.to_torch(world.final_obs)
    self.reward = wp.to_torch(world.reward)
    self.terminated = wp.to_torch(world.terminated)
    self.truncated = wp.to_torch(world.truncated)
    self.done = wp.to_torch(world.done)
    self.bad = wp.to_torch(world.bad)
    self.steps = wp.to_torch(world.steps)
    self.episode = wp.to_torch(world.episode)
    self.actions = wp.to_torch(world.actions)
    self.success = wp.to_torch(world.success)
    self.nonfinite_actions = wp.to_torch(world.nonfinite_actions)
