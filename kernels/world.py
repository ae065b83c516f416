"""The batched world: N MuJoCo worlds of one task, stepped by MuJoCo Warp.

One `World` owns a mujoco_warp Model and Data for N worlds on one Warp device ("cpu" or
"cuda:k"), the task's observation/reward buffers, per-world episode counters, a pool of
initial states, and the captured step. Everything it exposes to PyTorch is a zero-copy view
(`wp.to_torch`) of Warp memory.

Step order. dm_control's default `Physics.step` runs `mj_step2`, then `mj_step` for the remaining
substeps, then `mj_step1` (the `mj_step2` finishes the `mj_step1` of the previous step's end, so
the physics is n full steps). We run `mjw.step` n times, then `mjw.step1`, on every world: the
same physics, plus one position/velocity pass per control step, which buys resets without a
whole-batch `forward` (below). mujoco_warp's `step1` zeroes `sensordata`, while C MuJoCo keeps the
acceleration-stage sensors of the last `mj_step2`; we save them before `step1` and put them back,
so touch/force/accelerometer observations lag exactly as in dm_control.

Resets. mujoco_warp runs `forward` on every world, so a reset cannot be simulated for the
resetting worlds alone, and mujoco_warp's passes allocate scratch memory, which CUDA forbids
inside a conditional graph node. So every reset is precomputed: a pool holds one initial state
per world in its own mujoco_warp Data, refilled outside the step at `sync()` points (sampling,
rejection searches, then one `forward` as dm_control ends a reset, and the task's observation
kernel). A reset inside the captured step is then a masked copy of qpos, qvel, act, sensordata
and the observation from the pool: no branch, no pass over other worlds. The next step's first
`mjw.step` recomputes every derived quantity from the copied state.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from bitterwarp.kernels import rng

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
  worldid, actid = wp.tid()
  a = action_in[worldid, actid]
  if not wp.isfinite(a):
    a = 0.0  # a non-finite action must not poison the physics; the learner sees it anyway
  ctrl_out[worldid, actid] = wp.clamp(a, ctrlrange[actid, 0], ctrlrange[actid, 1])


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
  bad_in: wp.array[bool],
  overflow_in: wp.array[int],
  # Data out:
  steps_out: wp.array[int],
  reward_out: wp.array[float],
  terminated_out: wp.array[bool],
  truncated_out: wp.array[bool],
  done_out: wp.array[bool],
  sticky_overflow_out: wp.array[int],
  counters_out: wp.array[int],
):
  """Time limit, bad-state handling, overflow bookkeeping and the reset mask."""
  worldid = wp.tid()
  steps = steps_out[worldid] + 1
  steps_out[worldid] = steps
  bad = bad_in[worldid]
  terminated = terminated_out[worldid] and not bad
  truncated = steps >= episode_len or bad
  r = reward_out[worldid]
  if bad or not wp.isfinite(r):
    reward_out[worldid] = 0.0
  terminated_out[worldid] = terminated
  truncated_out[worldid] = truncated and not terminated
  done = terminated or truncated
  done_out[worldid] = done
  # Sticky overflow: OR in before any reset clears the world's bits.
  ovf = overflow_in[worldid]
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


@wp.kernel(enable_backward=False)
def _copy_rows_masked(
  # Data in:
  mask_in: wp.array[bool],
  src_in: wp.array2d(dtype=Any),
  # Data out:
  dst_out: wp.array2d(dtype=Any),
):
  worldid, i = wp.tid()
  if mask_in[worldid]:
    dst_out[worldid, i] = src_in[worldid, i]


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
    """
    if nworld < 1:
      raise ValueError(f"nworld must be >= 1, got {nworld}")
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
    self.torch = _TorchViews(self)
    self._graph = None
    self._capture = capture
    self._steps_since_sync = 0
    self.task.prepare(self)
    self._reset_pairs = self._collect_reset_pairs()
    self.reset()
    if self._capture:
      # Compile and load every kernel outside the capture, then start again from a fresh reset.
      self._step_body()
      self.reset()
      with wp.ScopedCapture(device=self.device) as cap:
        self._step_body()
      self._graph = cap.graph

  # -- stepping ------------------------------------------------------------------------------

  def step(self, actions: torch.Tensor | None = None) -> None:
    """Advances every world by one control step; results land in the output buffers.

    Args:
      actions: (N, nu) actions; copied into `self.actions` unless it is that buffer's view.
        None steps with whatever `self.actions` holds.
    """
    if actions is not None:
      view = self.torch.actions
      if actions.data_ptr() != view.data_ptr():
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
    apply_action = getattr(self.task, "apply_action", None)
    if apply_action is not None:
      apply_action(self)  # the task writes ctrl (and mocap) from self.actions
    else:
      nu = self.mjm.nu
      wp.launch(_set_ctrl, dim=(self.nworld, nu), inputs=[self.ctrlrange, self.actions], outputs=[d.ctrl])
    for _ in range(self.n_substeps):
      mjw.step(m, d)
    wp.launch(
      _check_state,
      dim=self.nworld,
      inputs=[self._qpos0, MAX_ABS_QVEL],
      outputs=[d.qpos, d.qvel, self.bad],
    )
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
      inputs=[self.episode_len, self.bad, self.d.overflow],
      outputs=[
        self.steps,
        self.reward,
        self.terminated,
        self.truncated,
        self.done,
        self.sticky_overflow,
        self.counters,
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
    for src, dst in self._reset_pairs:
      wp.launch(_copy_rows_masked, dim=dst.shape, inputs=[mask, src], outputs=[dst])
    self.task.on_reset(self, mask)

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
    # forward runs on every pool world; untouched slots recompute the same values. dm_control's
    # reset ends with Physics.after_reset: mj_forward with actuation disabled, so a reset
    # observation's acceleration-stage sensors carry no actuator force (dog starts with random
    # activations).
    flags = self.m.opt.disableflags
    self.m.opt.disableflags = flags | mjw.DisableBit.ACTUATION
    try:
      mjw.forward(self.m, self.pool.d)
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
      self.sticky_overflow.zero_()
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
    """The host's look at the worlds: refills used pool slots, raises on buffer overflow.

    Returns:
      Counters since the last `reset`: bad-state resets, solver iteration-limit hits, and
      pool reuses (a world that reset twice between two syncs).
    """
    with wp.ScopedDevice(self.device):
      self._refill_pool(self.pool_stale, 1)
      self.pool_stale.zero_()
      self.check_overflow()
    self._steps_since_sync = 0
    return self.stats()

  def stats(self) -> dict[str, int]:
    c = self.counters.numpy()
    return {"bad_resets": int(c[0]), "iteration_limit_hits": int(c[1]), "pool_reuses": int(c[2])}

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
    starts exactly as it would have from the saved state.
    """
    with wp.ScopedDevice(self.device):
      if isinstance(index, torch.Tensor):
        index = index.detach().cpu().numpy()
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
      mjw.forward(self.m, d)
      if self.mjm.nsensordata:
        wp.launch(
          _select_sensors,
          dim=(self.nworld, self.mjm.nsensordata),
          inputs=[_all_false(self), self._sensor_saved],
          outputs=[d.sensordata],
        )
      self.task.observe(self)
      wp.copy(self.final_obs, self.obs)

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
      if set(dst) != set(sd["extra"]):
        raise ValueError(f"checkpoint world buffers {sorted(sd['extra'])} != {sorted(dst)}")
      for k, a in dst.items():
        if a.size:
          wp.copy(a, wp.array(sd["extra"][k], dtype=a.dtype))
    self._steps_since_sync = int(sd["steps_since_sync"])

  def load_mujoco_states(self, datas: list[mujoco.MjData]) -> None:
    """Sets world i to C MuJoCo state `datas[i]` (qpos, qvel, act, ctrl, warm start, sensors).

    The parity tests use this to step both simulators from the same state.
    """
    if len(datas) != self.nworld:
      raise ValueError(f"need {self.nworld} MjData, got {len(datas)}")
    state = self.save()
    host = {k: a.numpy() for k, a in state.arrays.items()}
    for i, dat in enumerate(datas):
      for k in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "sensordata"):
        src = getattr(dat, k)
        if src.size:
          host[k][i] = src
      host["time"][i] = dat.time
      if self.mjm.nmocap:
        host["mocap_pos"][i] = dat.mocap_pos
        host["mocap_quat"][i] = dat.mocap_quat
      host["steps"][i] = 0
    with wp.ScopedDevice(self.device):
      loaded = WorldState({k: wp.array(v, dtype=state.arrays[k].dtype) for k, v in host.items()})
    self.restore(loaded, np.arange(self.nworld))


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
