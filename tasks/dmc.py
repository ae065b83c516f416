"""Shared machinery of the dm_control tasks: loading the reference, the spec, joint randomizers.

Every DMC task loads its model from the installed dm_control package exactly as
`dm_control.suite.load(domain, task)` builds it (`env.physics.model.ptr`), so models built in
code (quadruped, dog) match too.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import warp as wp

from bitterwarp.kernels.rng import world_rng
from bitterwarp.tasks.base import ObsGroup, Task, TaskSpec

JNT_FREE, JNT_BALL, JNT_SLIDE, JNT_HINGE = 0, 1, 2, 3


@functools.cache
def reference_env(domain: str, task: str, seed: int = 0):
  """The dm_control environment the task mirrors (cached: building dog's XML is slow)."""
  from dm_control import suite

  return suite.load(domain, task, task_kwargs={"random": seed})


def make_spec(name: str, env, kinds: dict[str, str], nconmax: int, njmax: int) -> TaskSpec:
  """A TaskSpec read off the reference env; `kinds` marks force-derived observation keys."""
  groups = tuple(
    ObsGroup(key, int(np.prod(s.shape)) if s.shape else 1, kinds.get(key, "kinematic"))
    for key, s in env.observation_spec().items()
  )
  return TaskSpec(
    name=name,
    obs_groups=groups,
    act_dim=int(env.action_spec().shape[0]),
    n_substeps=int(env._n_sub_steps),
    episode_len=int(round(env._step_limit)),
    nconmax=nconmax,
    njmax=njmax,
  )


class DMCTask(Task):
  """A dm_control suite task. Subclasses set DOMAIN, TASK, FORCE_KEYS and the kernels."""

  SUITE = "dmc"
  DOMAIN: str = ""
  TASK: str = ""
  FORCE_KEYS: dict[str, str] = {}
  NCONMAX: int = 16
  NJMAX: int = 64
  # dm_control's step order: `mj_step2`, n - 1 `mj_step`, `mj_step1` (kernels/world.py).
  split_step: bool = True

  def __init__(self, name: str, nconmax: int | None = None, njmax: int | None = None):
    self.env = reference_env(self.DOMAIN, self.TASK)
    self.spec = make_spec(name, self.env, self.FORCE_KEYS, nconmax or self.NCONMAX, njmax or self.NJMAX)

  def mj_model(self) -> mujoco.MjModel:
    return self.env.physics.model.ptr

  def ids(self, kind: str, *names: str) -> list[int]:
    """Object ids by name, raising on a missing name (the model changed)."""
    m = self.mj_model()
    out = []
    for n in names:
      i = mujoco.mj_name2id(m, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), n)
      if i < 0:
        raise KeyError(f"{self.DOMAIN}: no {kind} named {n!r}")
      out.append(i)
    return out

  def sensor_adr(self, name: str) -> int:
    return int(self.mj_model().sensor_adr[self.ids("sensor", name)[0]])


# ---------------------------------------------------------------------------------------------
# randomizers.randomize_limited_and_rotational_joints
# ---------------------------------------------------------------------------------------------


class JointTable:
  """The joint arrays the randomizer needs, on the world's device.

  Attributes:
    jnt_type: joint type                            (njnt,)
    jnt_limited: joint has limits                   (njnt,)
    jnt_range: joint limits (lower, upper)          (njnt, 2)
    jnt_qposadr: address in qpos                    (njnt,)
    qpos0: reference configuration                  (nq,)
  """

  def __init__(self, mjm: mujoco.MjModel, device):
    self.jnt_type = wp.array(mjm.jnt_type.astype(np.int32), dtype=int, device=device)
    self.jnt_limited = wp.array(mjm.jnt_limited.astype(np.int32), dtype=int, device=device)
    self.jnt_range = wp.array(mjm.jnt_range.astype(np.float32), dtype=float, device=device)
    self.jnt_qposadr = wp.array(mjm.jnt_qposadr.astype(np.int32), dtype=int, device=device)
    self.qpos0 = wp.array(mjm.qpos0.astype(np.float32), dtype=float, device=device)


@wp.func
def randomize_joints(
  # Model:
  jnt_type: wp.array[int],
  jnt_limited: wp.array[int],
  jnt_range: wp.array2d[float],
  jnt_qposadr: wp.array[int],
  # Data in:
  worldid: int,
  state: wp.uint32,
  # Data out:
  qpos_out: wp.array2d[float],
) -> wp.uint32:
  """dm_control's randomize_limited_and_rotational_joints on one world's qpos row.

  Limited hinges/slides: uniform in range. Unlimited hinges: uniform in [-pi, pi]. Unlimited
  balls: normalized Gaussian 4-vector. Limited balls: random axis, angle uniform in [0, limit).
  Free joints: orientation from a normalized uniform [0, 1)^4 vector, exactly as dm_control
  does it (not uniform on the sphere); position untouched.
  """
  for j in range(jnt_type.shape[0]):
    t = jnt_type[j]
    adr = jnt_qposadr[j]
    if jnt_limited[j] != 0:
      if t == JNT_HINGE or t == JNT_SLIDE:
        lo = jnt_range[j, 0]
        hi = jnt_range[j, 1]
        qpos_out[worldid, adr] = lo + (hi - lo) * wp.randf(state)
      elif t == JNT_BALL:
        axis = wp.normalize(wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)))
        angle = wp.randf(state) * jnt_range[j, 1]
        s = wp.sin(0.5 * angle)
        qpos_out[worldid, adr + 0] = wp.cos(0.5 * angle)
        qpos_out[worldid, adr + 1] = axis[0] * s
        qpos_out[worldid, adr + 2] = axis[1] * s
        qpos_out[worldid, adr + 3] = axis[2] * s
    else:
      if t == JNT_HINGE:
        qpos_out[worldid, adr] = -wp.pi + 2.0 * wp.pi * wp.randf(state)
      elif t == JNT_BALL:
        q = wp.normalize(wp.vec4(wp.randn(state), wp.randn(state), wp.randn(state), wp.randn(state)))
        for k in range(4):
          qpos_out[worldid, adr + k] = q[k]
      elif t == JNT_FREE:
        q = wp.normalize(wp.vec4(wp.randf(state), wp.randf(state), wp.randf(state), wp.randf(state)))
        for k in range(4):
          qpos_out[worldid, adr + 3 + k] = q[k]
  return state


@wp.func
def reset_to_qpos0(
  # Model:
  qpos0: wp.array[float],
  # Data in:
  worldid: int,
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  act_out: wp.array2d[float],
):
  """`physics.reset()` of one world's row: qpos0, zero velocity and activation."""
  for i in range(qpos_out.shape[1]):
    qpos_out[worldid, i] = qpos0[i]
  for i in range(qvel_out.shape[1]):
    qvel_out[worldid, i] = 0.0
  for i in range(act_out.shape[1]):
    act_out[worldid, i] = 0.0


def launch_initial(world, kernel, model, slots: wp.array, offset: int, outputs=None) -> None:
  """Launches an initial-state kernel over the world.

  The kernel's parameters are, in order: Model: `model`; Data in: seed, offset, slots, episode,
  key (the world's, for `world_rng`); Data out: `outputs`, by default the pool's qpos, qvel, act.
  """
  if outputs is None:
    outputs = [world.pool_qpos, world.pool_qvel, world.pool_act]
  wp.launch(
    kernel,
    dim=world.nworld,
    inputs=[*model, world.rng_seed, offset, slots, world.episode, world.rng_key],
    outputs=outputs,
    device=world.device,
  )


@wp.kernel(enable_backward=False)
def _randomized_joints_initial(
  # Model:
  jnt_type: wp.array[int],
  jnt_limited: wp.array[int],
  jnt_range: wp.array2d[float],
  jnt_qposadr: wp.array[int],
  qpos0: wp.array[float],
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
  reset_to_qpos0(qpos0, worldid, qpos_out, qvel_out, act_out)
  state = world_rng(seed_in[worldid], key_in[worldid], episode_in[worldid] + offset, 0)
  randomize_joints(jnt_type, jnt_limited, jnt_range, jnt_qposadr, worldid, state, qpos_out)


def sample_randomized_joints(world, table: JointTable, slots: wp.array, offset: int) -> None:
  """Pool slots <- qpos0 with randomize_limited_and_rotational_joints, zero qvel and act."""
  model = [table.jnt_type, table.jnt_limited, table.jnt_range, table.jnt_qposadr, table.qpos0]
  launch_initial(world, _randomized_joints_initial, model, slots, offset)


@wp.kernel(enable_backward=False)
def _count_contacts(
  # Data in:
  nacon_in: wp.array[int],
  contact_worldid_in: wp.array[int],
  # Data out:
  ncon_out: wp.array[int],
):
  i = wp.tid()
  if i < nacon_in[0]:
    wp.atomic_add(ncon_out, contact_worldid_in[i], 1)


def contacts_per_world(d, out: wp.array) -> wp.array:
  """out[w] = number of contacts of world w after collision (dm_control's `data.ncon`)."""
  out.zero_()
  wp.launch(
    _count_contacts,
    dim=d.contact.worldid.shape[0],
    inputs=[d.nacon, d.contact.worldid],
    outputs=[out],
    device=out.device,
  )
  return out
