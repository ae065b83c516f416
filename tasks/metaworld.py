"""Shared machinery of the MetaWorld tasks (metaworld 3.1.1, goal-observable v3 environments).

What every task shares with metaworld's `SawyerXYZEnv` (metaworld/sawyer_xyz_env.py):
- model: the task's XML from the installed metaworld package's `assets/` (found with
  `importlib.util.find_spec`, no import, no copied XML), with the mocap weld set as metaworld's
  `reset_mocap_welds` sets it (`set_mocap_welds`, also the reference's shim).
- action (4-dim, in [-1, 1]): `set_xyz_action` clips the first three entries to [-1, 1], adds
  them times `action_scale` = 1/100 to the mocap position, clips that to the task's mocap bounds
  (`hand_low`/`hand_high` unless the task gives `mocap_low`/`mocap_high`) and sets the mocap
  quaternion to (1, 0, 1, 0) (not normalized; MuJoCo normalizes it). The fourth entry goes to the
  finger actuators unclipped as ctrl = (a, -a); MuJoCo clamps ctrl to ctrlrange. Frame skip 5.
- observation (39): hand position (body "hand" xpos), gripper opening
  (clip(|rightclaw - leftclaw| / 0.1, 0, 1)), up to two objects' position and quaternion padded
  to 14, the previous frame's 18 entries, the goal. `step` clips it to the observation space
  (hand to `_HAND_SPACE`, gripper to [-1, 1], goal to the goal space); the reset observation is
  not clipped and carries the current frame twice.
- episodes: 500 steps (`max_path_length`), truncation only, never termination.
- reset (`reset_model`): metaworld's `reset` runs `reset_model`, `mj_resetData`, then `reset_model`
  again, so each episode starts from `mj_resetData`, then `_reset_hand` drives the mocap to
  `hand_init_pos` for 50 x 5 physics steps with the fingers open, then the task places its objects
  from a random vector drawn uniformly on its reset space (with the task's rejection loop), and
  runs `mj_forward` (`set_state`).

`_reset_hand` starts from `mj_resetData` every episode, so its result is the same every episode
of a task (as long as the task changes no model field the hand touches while settling). It is
computed once with C MuJoCo in float64 when the task is built (`settle_hand`, the same loop as
metaworld's) and restored at every reset. The values metaworld reads right after it (`init_tcp`
and the object height from `get_body_com`) are those of the last physics step's kinematics,
one step behind the settled qpos; `settle_hand` keeps them the same way.

Seeding. World w's e-th episode draws its random vector from `world_rng(seed_w, key_w, e, 0)`
(the world's seed and RNG key, `World.rng_seed` and `World.rng_key`; by default the world's seed
and its index): uniform on the task's reset box, redrawn while the task's rejection test holds (at most 64
draws). The numbers differ from metaworld's `np_random` stream; the distribution is the same.
metaworld's goal-observable constructors freeze the vector (`_freeze_rand_vec`); we do not, as is
usual in MetaWorld RL studies: every episode has a new object and goal layout.

Task buffers (per world, for the world and for the reset pool): the previous frame (18), the goal
(3), the object's initial position (3), the random vector, and the task's own episode constants;
they are the task's `state_arrays` and are copied from the pool on reset (`reset_pairs`).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import os
import weakref

import mujoco
import numpy as np
import warp as wp

from bitterwarp.kernels.rng import world_rng
from bitterwarp.tasks import rewards
from bitterwarp.tasks.base import ObsGroup, Task, TaskSpec

FRAME_SKIP = 5
MAX_PATH_LENGTH = 500
ACTION_SCALE = 1.0 / 100.0
RESET_HAND_STEPS = 50
MOCAP_QUAT = (1.0, 0.0, 1.0, 0.0)
# metaworld's reset_mocap_welds row in MuJoCo 3.3's 11-wide eq_data layout: anchor (3), relative
# pose position (3) and quaternion (4), torque scale.
WELD_DATA = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0)
# SawyerXYZEnv._HAND_SPACE: the hand-position bounds of the observation space.
HAND_SPACE_LOW = (-0.525, 0.348, -0.0525)
HAND_SPACE_HIGH = (0.525, 1.025, 0.7)
FRAME_DIM = 18  # hand (3), gripper (1), objects (14)
OBS_DIM = 2 * FRAME_DIM + 3
MAX_REJECT_DRAWS = 64

OBS_GROUPS = (
  ObsGroup("hand_pos", 3),
  ObsGroup("gripper_distance", 1),
  ObsGroup("objects", 14),
  ObsGroup("prev_hand_pos", 3),
  ObsGroup("prev_gripper_distance", 1),
  ObsGroup("prev_objects", 14),
  ObsGroup("goal", 3),
)

# Object-observation sources (`Obj`): where an object's position and quaternion come from.
POS_BODY, POS_SITE = 0, 1
QUAT_BODY, QUAT_BODY_XMAT, QUAT_GEOM_XMAT, QUAT_ZERO = 0, 1, 2, 3


@dataclasses.dataclass(frozen=True)
class Obj:
  """One object of the observation, as the task's `_get_pos_objects`/`_get_quat_objects` read it.

  Attributes:
    pos: ("body", name) for `get_body_com(name)` (body xpos) or ("site", name) for a site's xpos.
    quat: ("body", name) for `data.body(name).xquat` (w, x, y, z); ("body_xmat", name) or
      ("geom_xmat", name) for scipy's `Rotation.from_matrix(xmat).as_quat()` (x, y, z, w, sign as
      scipy picks it); ("zero", "") for four zeros.
  """

  pos: tuple[str, str]
  quat: tuple[str, str]


def assets_dir() -> str:
  """The installed metaworld package's `assets/` folder (metaworld is not imported)."""
  spec = importlib.util.find_spec("metaworld")
  if spec is None or spec.origin is None:
    raise ModuleNotFoundError(
      "metaworld is not installed: run install.sh (README, 'MetaWorld and its mujoco pin')"
    )
  return os.path.join(os.path.dirname(spec.origin), "assets")


def set_mocap_welds(model: mujoco.MjModel) -> None:
  """metaworld's `reset_mocap_welds` for any `eq_data` width (11 up to MuJoCo 3.3, 12 since).

  The first 11 entries keep their meaning across versions. MuJoCo's 12th entry marks a weld whose
  relative pose `mj_setConst` recomputes from qpos0; metaworld sets the pose explicitly, so the
  mark is cleared.
  """
  if model.nmocap == 0 or model.eq_data is None:
    return
  for i in range(model.neq):
    if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
      model.eq_data[i, : len(WELD_DATA)] = WELD_DATA
      model.eq_data[i, len(WELD_DATA) :] = 0.0


def load_model(xml: str) -> mujoco.MjModel:
  """The task's model from metaworld's assets, welds set as metaworld sets them."""
  model = mujoco.MjModel.from_xml_path(os.path.join(assets_dir(), xml))
  set_mocap_welds(model)
  return model


def settle_hand(model: mujoco.MjModel, hand_init_pos, steps: int = RESET_HAND_STEPS) -> mujoco.MjData:
  """metaworld's `_reset_hand` from `mj_resetData`, in C MuJoCo: the settled reset state.

  The returned data holds the settled qpos/qvel/qacc_warmstart/mocap; its kinematic fields (xpos,
  site_xpos) are those of the last `mj_step`, as metaworld reads them right after.
  """
  data = mujoco.MjData(model)
  mujoco.mj_resetData(model, data)
  mocap_id = model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "mocap")]
  for _ in range(steps):
    data.mocap_pos[mocap_id] = hand_init_pos
    data.mocap_quat[mocap_id] = MOCAP_QUAT
    data.ctrl[:] = (-1.0, 1.0)
    mujoco.mj_step(model, data, nstep=FRAME_SKIP)
    mujoco.mj_rnePostConstraint(model, data)
  return data


# ---------------------------------------------------------------------------------------------
# Warp functions and kernels
# ---------------------------------------------------------------------------------------------


@wp.func
def quat_from_matrix_xyzw(m: wp.mat33) -> wp.vec4:
  """scipy's `Rotation.from_matrix(m).as_quat()` (x, y, z, w): Shepperd's method, scipy's sign.

  The branch is the first maximum of (m00, m11, m22, trace), as numpy's argmax breaks ties.
  """
  tr = m[0, 0] + m[1, 1] + m[2, 2]
  choice = int(0)
  best = m[0, 0]
  if m[1, 1] > best:
    choice = 1
    best = m[1, 1]
  if m[2, 2] > best:
    choice = 2
    best = m[2, 2]
  if tr > best:
    choice = 3
  q = wp.vec4(0.0)
  if choice == 3:
    q = wp.vec4(m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], 1.0 + tr)
  else:
    i = choice
    j = (i + 1) % 3
    k = (j + 1) % 3
    q[i] = 1.0 - tr + 2.0 * m[i, i]
    q[j] = m[j, i] + m[i, j]
    q[k] = m[k, i] + m[i, k]
    q[3] = m[k, j] - m[j, k]
  return wp.normalize(q)


@wp.func
def tcp_center(
  # Model:
  tcp_sites: wp.vec2i,
  # Data in:
  worldid: int,
  site_xpos_in: wp.array2d[wp.vec3],
) -> wp.vec3:
  """`SawyerXYZEnv.tcp_center`: the mean of the two end-effector sites."""
  return 0.5 * (site_xpos_in[worldid, tcp_sites[0]] + site_xpos_in[worldid, tcp_sites[1]])


@wp.func
def hamacher_product(a: float, b: float) -> float:
  """`reward_utils.hamacher_product`: a * b / (a + b - a * b), 0 where the denominator is 0."""
  den = a + b - a * b
  if den > 0.0:
    return a * b / den
  return 0.0


@wp.kernel(enable_backward=False)
def _apply_action(
  # Model:
  mocap_id: int,
  mocap_low: wp.vec3,
  mocap_high: wp.vec3,
  # Data in:
  action_in: wp.array2d[float],
  obs_in: wp.array2d[float],
  # Data out:
  mocap_pos_out: wp.array2d[wp.vec3],
  mocap_quat_out: wp.array2d[wp.quat],
  ctrl_out: wp.array2d[float],
  prev_frame_out: wp.array2d[float],
):
  """`set_xyz_action` and the finger ctrl; the current frame becomes the previous one."""
  worldid = wp.tid()
  pos = mocap_pos_out[worldid, mocap_id]
  for i in range(3):
    a = action_in[worldid, i]
    if not wp.isfinite(a):
      a = 0.0  # a non-finite action must not poison the physics
    pos[i] = wp.clamp(pos[i] + wp.clamp(a, -1.0, 1.0) * ACTION_SCALE, mocap_low[i], mocap_high[i])
  mocap_pos_out[worldid, mocap_id] = pos
  mocap_quat_out[worldid, mocap_id] = wp.quat(1.0, 0.0, 1.0, 0.0)  # MOCAP_QUAT
  g = action_in[worldid, 3]
  if not wp.isfinite(g):
    g = 0.0
  ctrl_out[worldid, 0] = g
  ctrl_out[worldid, 1] = -g
  # The obs of the state this step starts from holds the frame metaworld keeps as `_prev_obs`
  # (clipped, which the next obs clips the same way).
  for i in range(FRAME_DIM):
    prev_frame_out[worldid, i] = obs_in[worldid, i]


@wp.kernel(enable_backward=False)
def _observe(
  # Model:
  hand_body: int,
  claw_bodies: wp.vec2i,
  obj_src: wp.array2d[int],
  obs_low: wp.array[float],
  obs_high: wp.array[float],
  # Data in:
  xpos_in: wp.array2d[wp.vec3],
  xquat_in: wp.array2d[wp.quat],
  xmat_in: wp.array2d[wp.mat33],
  geom_xmat_in: wp.array2d[wp.mat33],
  site_xpos_in: wp.array2d[wp.vec3],
  goal_in: wp.array[wp.vec3],
  is_reset: bool,
  # Data out:
  prev_frame_out: wp.array2d[float],
  obs_out: wp.array2d[float],
):
  """`_get_obs`, clipped as `step` clips it; at reset, unclipped with the frame twice."""
  worldid = wp.tid()
  hand = xpos_in[worldid, hand_body]
  for i in range(3):
    obs_out[worldid, i] = hand[i]
  apart = wp.length(xpos_in[worldid, claw_bodies[0]] - xpos_in[worldid, claw_bodies[1]])
  obs_out[worldid, 3] = wp.clamp(apart / 0.1, 0.0, 1.0)
  for i in range(4, FRAME_DIM):
    obs_out[worldid, i] = 0.0
  for k in range(obj_src.shape[0]):
    pos_kind = obj_src[k, 0]
    pos_id = obj_src[k, 1]
    quat_kind = obj_src[k, 2]
    quat_id = obj_src[k, 3]
    p = wp.vec3(0.0)
    if pos_kind == POS_BODY:
      p = xpos_in[worldid, pos_id]
    else:
      p = site_xpos_in[worldid, pos_id]
    q = wp.vec4(0.0)
    if quat_kind == QUAT_BODY:
      xq = xquat_in[worldid, quat_id]
      q = wp.vec4(xq[0], xq[1], xq[2], xq[3])
    elif quat_kind == QUAT_BODY_XMAT:
      q = quat_from_matrix_xyzw(xmat_in[worldid, quat_id])
    elif quat_kind == QUAT_GEOM_XMAT:
      q = quat_from_matrix_xyzw(geom_xmat_in[worldid, quat_id])
    base = 4 + 7 * k
    for i in range(3):
      obs_out[worldid, base + i] = p[i]
    for i in range(4):
      obs_out[worldid, base + 3 + i] = q[i]
  if is_reset:
    for i in range(FRAME_DIM):
      prev_frame_out[worldid, i] = obs_out[worldid, i]
  for i in range(FRAME_DIM):
    obs_out[worldid, FRAME_DIM + i] = prev_frame_out[worldid, i]
  goal = goal_in[worldid]
  for i in range(3):
    obs_out[worldid, 2 * FRAME_DIM + i] = goal[i]
  if not is_reset:
    for i in range(OBS_DIM):
      obs_out[worldid, i] = wp.clamp(obs_out[worldid, i], obs_low[i], obs_high[i])


@wp.func
def draw_rand_vec(
  # Model:
  low: wp.array[float],
  high: wp.array[float],
  reject_dist: float,
  # Data in:
  state: wp.uint32,
  worldid: int,
  # Data out:
  rand_vec_out: wp.array2d[float],
) -> wp.uint32:
  """`_get_state_rand_vec` with the tasks' rejection loop.

  Redraws while |v[0:2] - v[3:5]| < reject_dist (the object-goal test of reach, push,
  coffee-push, stick-pull and hand-insert; reject_dist 0 draws once).
  """
  for _ in range(MAX_REJECT_DRAWS):
    for i in range(low.shape[0]):
      rand_vec_out[worldid, i] = low[i] + (high[i] - low[i]) * wp.randf(state)
    if reject_dist <= 0.0:
      break
    dx = rand_vec_out[worldid, 0] - rand_vec_out[worldid, 3]
    dy = rand_vec_out[worldid, 1] - rand_vec_out[worldid, 4]
    if wp.sqrt(dx * dx + dy * dy) >= reject_dist:
      break
  return state


@wp.kernel(enable_backward=False)
def _settled_initial(
  # Model:
  settled_qpos: wp.array[float],
  settled_qvel: wp.array[float],
  settled_qacc_warmstart: wp.array[float],
  settled_mocap_pos: wp.array[wp.vec3],
  settled_mocap_quat: wp.array[wp.quat],
  rand_low: wp.array[float],
  rand_high: wp.array[float],
  reject_dist: float,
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
  qacc_warmstart_out: wp.array2d[float],
  mocap_pos_out: wp.array2d[wp.vec3],
  mocap_quat_out: wp.array2d[wp.quat],
  rand_vec_out: wp.array2d[float],
):
  """Pool slots <- the settled `_reset_hand` state and a new random vector."""
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  for i in range(qpos_out.shape[1]):
    qpos_out[worldid, i] = settled_qpos[i]
  for i in range(qvel_out.shape[1]):
    qvel_out[worldid, i] = settled_qvel[i]
    qacc_warmstart_out[worldid, i] = settled_qacc_warmstart[i]
  for i in range(act_out.shape[1]):
    act_out[worldid, i] = 0.0
  for i in range(mocap_pos_out.shape[1]):
    mocap_pos_out[worldid, i] = settled_mocap_pos[i]
    mocap_quat_out[worldid, i] = settled_mocap_quat[i]
  state = world_rng(seed_in[worldid], key_in[worldid], episode_in[worldid] + offset, 0)
  draw_rand_vec(rand_low, rand_high, reject_dist, state, worldid, rand_vec_out)


# ---------------------------------------------------------------------------------------------
# The task
# ---------------------------------------------------------------------------------------------


class Buffers:
  """A MetaWorld task's per-world buffers, for the world or for its reset pool.

  Attributes:
    prev_frame: the previous frame (metaworld's `_prev_obs`)               (nworld, 18)
    goal: the goal (`_target_pos`)                                        (nworld,) vec3
    obj_init: the object's initial position (`obj_init_pos`)              (nworld,) vec3
    rand_vec: the episode's random vector                                 (nworld, nrand)
    ep: the task's own episode constants (layout: the task's EP_FIELDS)   (nworld, max(nep, 1))
    is_reset: these are the pool's (reset observations)

  A world's buffers are part of its saved state under the names of `arrays()` (`mw_goal`,
  `mw_obj_init`, `mw_prev_frame`, `mw_rand_vec`, `mw_ep`); `World.set_states(...,
  task_state={"mw_goal": ..., ...})` takes them by those names.
  """

  def __init__(self, nworld: int, nrand: int, nep: int, device, is_reset: bool):
    self.prev_frame = wp.zeros((nworld, FRAME_DIM), dtype=float, device=device)
    self.goal = wp.zeros(nworld, dtype=wp.vec3, device=device)
    self.obj_init = wp.zeros(nworld, dtype=wp.vec3, device=device)
    self.rand_vec = wp.zeros((nworld, nrand), dtype=float, device=device)
    self.ep = wp.zeros((nworld, max(nep, 1)), dtype=float, device=device)
    self.is_reset = is_reset

  def arrays(self) -> dict[str, wp.array]:
    return {
      "mw_prev_frame": self.prev_frame,
      "mw_goal": self.goal,
      "mw_obj_init": self.obj_init,
      "mw_rand_vec": self.rand_vec,
      "mw_ep": self.ep,
    }


class MetaWorldTask(Task):
  """A metaworld v3 task. Subclasses set the class constants and `reward`/`place`.

  Class constants (metaworld's names, from the task's `__init__` and `reset_model`):
    ENV: metaworld's environment name, e.g. "reach-v3".
    XML: the model, relative to metaworld's assets folder.
    HAND_LOW, HAND_HIGH: `hand_low`/`hand_high` (also the mocap bounds unless MOCAP_* are set).
    HAND_INIT_POS: `init_config["hand_init_pos"]`.
    RAND_LOW, RAND_HIGH: `_random_reset_space` (the random vector's box).
    GOAL_LOW, GOAL_HIGH: `goal_space` (clips the observed goal).
    REJECT_DIST: the rejection distance of `reset_model`'s loop (0: none).
    OBJECTS: the observed objects (`Obj`), in `_get_pos_objects` order.
    EP_FIELDS: names of the task's own episode constants (columns of `Buffers.ep`).
  """

  SUITE = "metaworld"
  ENV: str = ""
  XML: str = ""
  HAND_LOW: tuple[float, float, float] = (-0.2, 0.55, 0.05)
  HAND_HIGH: tuple[float, float, float] = (0.2, 0.75, 0.3)
  MOCAP_LOW: tuple[float, float, float] | None = None
  MOCAP_HIGH: tuple[float, float, float] | None = None
  HAND_INIT_POS: tuple[float, float, float] = (0.0, 0.6, 0.2)
  RAND_LOW: tuple[float, ...] = ()
  RAND_HIGH: tuple[float, ...] = ()
  GOAL_LOW: tuple[float, float, float] = (0.0, 0.0, 0.0)
  GOAL_HIGH: tuple[float, float, float] = (0.0, 0.0, 0.0)
  REJECT_DIST: float = 0.0
  OBJECTS: tuple[Obj, ...] = ()
  EP_FIELDS: tuple[str, ...] = ()
  NCONMAX: int = 64
  NJMAX: int = 256
  # The observation, reward and success read body, site and geom poses (and qpos/qvel) only, and
  # the models have no sensors: the pose pass replaces step1 after the substeps.
  obs_pass = "kinematics"

  def __init__(self, name: str, nconmax: int | None = None, njmax: int | None = None):
    self.model = load_model(self.XML)
    m = self.model
    self.spec = TaskSpec(
      name=name,
      obs_groups=OBS_GROUPS,
      act_dim=4,
      n_substeps=FRAME_SKIP,
      episode_len=MAX_PATH_LENGTH,
      nconmax=nconmax or self.NCONMAX,
      njmax=njmax or self.NJMAX,
    )
    self.settled = settle_hand(m, np.array(self.HAND_INIT_POS))
    s = self.settled
    self.tcp_sites = wp.vec2i(*self.ids("site", "rightEndEffector", "leftEndEffector"))
    # `init_tcp`, read right after `_reset_hand`: one physics step behind the settled qpos.
    self.init_tcp = 0.5 * (s.site_xpos[self.tcp_sites[0]] + s.site_xpos[self.tcp_sites[1]])
    self.hand_body = self.ids("body", "hand")[0]
    self.claw_bodies = wp.vec2i(*self.ids("body", "rightclaw", "leftclaw"))
    self.pad_bodies = wp.vec2i(*self.ids("body", "leftpad", "rightpad"))
    self.mocap_id = int(m.body_mocapid[self.ids("body", "mocap")[0]])
    mocap_low = self.MOCAP_LOW if self.MOCAP_LOW is not None else self.HAND_LOW
    mocap_high = self.MOCAP_HIGH if self.MOCAP_HIGH is not None else self.HAND_HIGH
    self.mocap_range = np.array([mocap_low, mocap_high], dtype=np.float64)  # (low, high)
    self.mocap_low, self.mocap_high = wp.vec3(*mocap_low), wp.vec3(*mocap_high)
    low = np.full(OBS_DIM, -np.inf)
    high = np.full(OBS_DIM, np.inf)
    for start in (0, FRAME_DIM):
      low[start : start + 3], high[start : start + 3] = HAND_SPACE_LOW, HAND_SPACE_HIGH
      low[start + 3], high[start + 3] = -1.0, 1.0
    low[2 * FRAME_DIM :], high[2 * FRAME_DIM :] = self.GOAL_LOW, self.GOAL_HIGH
    self.obs_low, self.obs_high = low, high
    self.obj_src = np.array([self._obj_src(o) for o in self.OBJECTS], dtype=np.int32).reshape(-1, 4)
    self._buffers: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

  # -- model facts -----------------------------------------------------------------------------

  def mj_model(self) -> mujoco.MjModel:
    return self.model

  def ids(self, kind: str, *names: str) -> list[int]:
    """Object ids by name, raising on a missing name (the model changed)."""
    out = []
    for n in names:
      i = mujoco.mj_name2id(self.model, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), n)
      if i < 0:
        raise KeyError(f"{self.ENV}: no {kind} named {n!r}")
      out.append(int(i))
    return out

  def _obj_src(self, obj: Obj) -> tuple[int, int, int, int]:
    pos_kind, pos_name = obj.pos
    quat_kind, quat_name = obj.quat
    pos = (
      (POS_BODY, self.ids("body", pos_name)[0])
      if pos_kind == "body"
      else (POS_SITE, self.ids("site", pos_name)[0])
    )
    if quat_kind == "body":
      quat = (QUAT_BODY, self.ids("body", quat_name)[0])
    elif quat_kind == "body_xmat":
      quat = (QUAT_BODY_XMAT, self.ids("body", quat_name)[0])
    elif quat_kind == "geom_xmat":
      quat = (QUAT_GEOM_XMAT, self.ids("geom", quat_name)[0])
    else:
      quat = (QUAT_ZERO, 0)
    return (*pos, *quat)

  def ep_index(self, field: str) -> int:
    return self.EP_FIELDS.index(field)

  # -- buffers ---------------------------------------------------------------------------------

  def buffers(self, target) -> Buffers:
    """The task buffers of a world or of its pool (`world.pool`)."""
    return self._buffers[target]

  def prepare(self, world) -> None:
    dev = world.device
    nrand = len(self.RAND_LOW)
    self._buffers[world] = Buffers(world.nworld, nrand, len(self.EP_FIELDS), dev, is_reset=False)
    self._buffers[world.pool] = Buffers(world.nworld, nrand, len(self.EP_FIELDS), dev, is_reset=True)
    self.keep(world, **self._constants(dev))  # per world (`Task.keep`): never replaced under a graph

  def _constants(self, dev) -> dict[str, wp.array]:
    """The task's constant arrays on one device (the settled hand state, ranges, object sources)."""
    m, s = self.model, self.settled
    f32 = lambda x: np.asarray(x, dtype=np.float32)  # noqa: E731
    return {
      "settled_qpos": wp.array(f32(s.qpos), dtype=float, device=dev),
      "settled_qvel": wp.array(f32(s.qvel), dtype=float, device=dev),
      "settled_qacc_warmstart": wp.array(f32(s.qacc_warmstart), dtype=float, device=dev),
      "settled_mocap_pos": wp.array(f32(s.mocap_pos).reshape(m.nmocap, 3), dtype=wp.vec3, device=dev),
      "settled_mocap_quat": wp.array(f32(s.mocap_quat).reshape(m.nmocap, 4), dtype=wp.quat, device=dev),
      "rand_low": wp.array(f32(self.RAND_LOW), dtype=float, device=dev),
      "rand_high": wp.array(f32(self.RAND_HIGH), dtype=float, device=dev),
      "obs_low": wp.array(f32(self.obs_low), dtype=float, device=dev),
      "obs_high": wp.array(f32(self.obs_high), dtype=float, device=dev),
      "obj_src": wp.array(self.obj_src, dtype=int, device=dev),
    }

  def state_arrays(self, world) -> dict[str, wp.array]:
    return self.buffers(world).arrays()

  def reset_pairs(self, world) -> list[tuple[wp.array, wp.array]]:
    """(pool array, world array) pairs that a reset copies for the masked worlds."""
    pool, live = self.buffers(world.pool).arrays(), self.buffers(world).arrays()
    pairs = [(pool[k], live[k]) for k in pool]
    # The solver's warm start after `_reset_hand` (mj_resetData zeroes it, the settling fills it).
    pairs.append((world.pool.d.qacc_warmstart, world.d.qacc_warmstart))
    return pairs

  def action_range(self) -> np.ndarray:
    """metaworld's action space: [-1, 1]^4."""
    return np.tile(np.array([-1.0, 1.0], dtype=np.float32), (4, 1))

  # -- kernels ---------------------------------------------------------------------------------

  def apply_action(self, world) -> None:
    d = world.d
    wp.launch(
      _apply_action,
      dim=world.nworld,
      inputs=[self.mocap_id, self.mocap_low, self.mocap_high, world.actions, world.obs],
      outputs=[d.mocap_pos, d.mocap_quat, d.ctrl, self.buffers(world).prev_frame],
      device=world.device,
    )

  def observe(self, world) -> None:
    d = world.d
    b = self.buffers(world)
    c = vars(self.kept(world))
    wp.launch(
      _observe,
      dim=world.nworld,
      inputs=[
        self.hand_body,
        self.claw_bodies,
        c["obj_src"],
        c["obs_low"],
        c["obs_high"],
        d.xpos,
        d.xquat,
        d.xmat,
        d.geom_xmat,
        d.site_xpos,
        b.goal,
        b.is_reset,
      ],
      outputs=[b.prev_frame, world.obs],
      device=world.device,
    )

  def sample_initial(self, world, slots, offset) -> None:
    p = world.pool.d
    b = self.buffers(world.pool)
    c = vars(self.kept(world))
    wp.launch(
      _settled_initial,
      dim=world.nworld,
      inputs=[
        c["settled_qpos"],
        c["settled_qvel"],
        c["settled_qacc_warmstart"],
        c["settled_mocap_pos"],
        c["settled_mocap_quat"],
        c["rand_low"],
        c["rand_high"],
        float(self.REJECT_DIST),
        world.rng_seed,
        offset,
        slots,
        world.episode,
        world.rng_key,
      ],
      outputs=[p.qpos, p.qvel, p.act, p.qacc_warmstart, p.mocap_pos, p.mocap_quat, b.rand_vec],
      device=world.device,
    )
    self.place(world, slots, b)

  def place(self, world, slots: wp.array, b: Buffers) -> None:
    """The task's part of `reset_model`: objects and goal from `b.rand_vec` into the pool slots."""
    raise NotImplementedError

  def launch_reward(self, world, kernel, model=(), data=(), action: bool = True) -> None:
    """Launches a task's reward kernel over the world with the inputs every reward reads.

    The kernel's parameters are, in order: Model: tcp_sites, pad_bodies, init_tcp, then `model`;
    Data in: xpos, site_xpos, the action (unless `action` is False), obs, goal, obj_init, then
    `data`; Data out: reward, success.
    """
    d, b = world.d, self.buffers(world)
    acts = [world.actions] if action else []
    wp.launch(
      kernel,
      dim=world.nworld,
      inputs=[
        self.tcp_sites,
        self.pad_bodies,
        wp.vec3(*np.asarray(self.init_tcp, dtype=np.float32)),
        *model,
        d.xpos,
        d.site_xpos,
        *acts,
        world.obs,
        b.goal,
        b.obj_init,
        *data,
      ],
      outputs=[world.reward, world.success],
      device=world.device,
    )


def launch_place(world, kernel, model, slots: wp.array, b: Buffers, outputs=()) -> None:
  """Launches a task's placement kernel on the pool slots.

  The kernel's parameters are, in order: Model: `model`; Data in: slots, rand_vec; Data out: the
  pool's qpos and qvel, goal, obj_init, then `outputs`.
  """
  wp.launch(
    kernel,
    dim=world.nworld,
    inputs=[*model, slots, b.rand_vec],
    outputs=[world.pool.d.qpos, world.pool.d.qvel, b.goal, b.obj_init, *outputs],
    device=world.device,
  )


# ---------------------------------------------------------------------------------------------
# The puck tasks' placement (reach, push): `_set_obj_xyz` on the free joint at qpos[9:12].
# ---------------------------------------------------------------------------------------------


@wp.func
def set_obj_xyz(
  # Model:
  obj_qposadr: int,
  obj_dofadr: int,
  # Data in:
  worldid: int,
  obj: wp.vec3,
  goal: wp.vec3,
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  goal_out: wp.array[wp.vec3],
  obj_init_out: wp.array[wp.vec3],
):
  """`_set_obj_xyz(obj)` on the free joint at obj_qposadr/obj_dofadr (position only, velocity
  zeroed; the settled orientation stays), then the episode's goal and `obj_init_pos`."""
  for i in range(3):
    qpos_out[worldid, obj_qposadr + i] = obj[i]
  for i in range(6):
    qvel_out[worldid, obj_dofadr + i] = 0.0
  goal_out[worldid] = goal
  obj_init_out[worldid] = obj


@wp.kernel(enable_backward=False)
def _place_puck(
  # Model:
  obj_qposadr: int,
  obj_dofadr: int,
  obj_z: float,
  goal_z_from_obj: bool,
  # Data in:
  slots_in: wp.array[bool],
  rand_vec_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  goal_out: wp.array[wp.vec3],
  obj_init_out: wp.array[wp.vec3],
):
  """obj_init = (v0, v1, obj_z or v2), goal = (v3, v4, obj_z or v5); `_set_obj_xyz(obj_init)`."""
  worldid = wp.tid()
  if not slots_in[worldid]:
    return
  obj = wp.vec3(rand_vec_in[worldid, 0], rand_vec_in[worldid, 1], rand_vec_in[worldid, 2])
  goal = wp.vec3(rand_vec_in[worldid, 3], rand_vec_in[worldid, 4], rand_vec_in[worldid, 5])
  if goal_z_from_obj:
    obj[2] = obj_z
    goal[2] = obj_z
  set_obj_xyz(obj_qposadr, obj_dofadr, worldid, obj, goal, qpos_out, qvel_out, goal_out, obj_init_out)


def place_puck(world, slots: wp.array, b: Buffers, goal_z_from_obj: bool, obj_z: float):
  """Launches `_place_puck` on the pool (the joint is metaworld's hard-coded qpos[9:12])."""
  launch_place(world, _place_puck, [9, 9, float(obj_z), goal_z_from_obj], slots, b)


# ---------------------------------------------------------------------------------------------
# Reward pieces shared by the tasks (metaworld/sawyer_xyz_env.py, metaworld/utils/reward_utils.py)
# ---------------------------------------------------------------------------------------------

_LONG_TAIL = rewards.tol_args("long_tail", 0.1)


@wp.func
def long_tail(x: float, lower: float, upper: float, margin: float) -> float:
  """`reward_utils.tolerance(x, (lower, upper), margin, sigmoid="long_tail")` (value 0.1 at margin).

  metaworld raises on a negative margin; no task's ranges reach one.
  """
  return rewards.tolerance(x, lower, upper, margin, wp.static(_LONG_TAIL[0]), wp.static(_LONG_TAIL[1]))


@wp.func
def gripper_caging_reward(
  grip_action: float,
  obj: wp.vec3,
  obj_init: wp.vec3,
  init_tcp: wp.vec3,
  tcp: wp.vec3,
  left_pad: wp.vec3,
  right_pad: wp.vec3,
  obj_radius: float,
  pad_success_thresh: float,
  object_reach_radius: float,
  xz_thresh: float,
  desired_gripper_effort: float,
  high_density: bool,
  medium_density: bool,
) -> float:
  """`SawyerXYZEnv._gripper_caging_reward`, term for term.

  `grip_action` is the raw fourth action entry (the reward sees the unclipped action);
  `left_pad`/`right_pad` are the pads' body positions (`get_body_com`).
  """
  pad_y = wp.vec2(left_pad[1], right_pad[1])
  caging_lr = wp.vec2(0.0)
  for i in range(2):
    pad_to_obj = wp.abs(pad_y[i] - obj[1])
    pad_to_objinit = wp.abs(pad_y[i] - obj_init[1])
    margin = wp.abs(pad_to_objinit - pad_success_thresh)
    caging_lr[i] = long_tail(pad_to_obj, obj_radius, pad_success_thresh, margin)
  caging_y = hamacher_product(caging_lr[0], caging_lr[1])
  dx0 = obj_init[0] - init_tcp[0]
  dz0 = obj_init[2] - init_tcp[2]
  xz_margin = wp.sqrt(dx0 * dx0 + dz0 * dz0) - xz_thresh
  dx = tcp[0] - obj[0]
  dz = tcp[2] - obj[2]
  caging_xz = long_tail(wp.sqrt(dx * dx + dz * dz), 0.0, xz_thresh, xz_margin)
  gripper_closed = wp.min(wp.max(0.0, grip_action), desired_gripper_effort) / desired_gripper_effort
  caging = hamacher_product(caging_y, caging_xz)
  gripping = float(0.0)
  if caging > 0.97:
    gripping = gripper_closed
  caging_and_gripping = hamacher_product(caging, gripping)
  if high_density:
    caging_and_gripping = (caging_and_gripping + caging) / 2.0
  if medium_density:
    tcp_to_obj = wp.length(obj - tcp)
    tcp_to_obj_init = wp.length(obj_init - init_tcp)
    reach_margin = wp.abs(tcp_to_obj_init - object_reach_radius)
    reach = long_tail(tcp_to_obj, 0.0, object_reach_radius, reach_margin)
    caging_and_gripping = (caging_and_gripping + reach) / 2.0
  return caging_and_gripping


# ---------------------------------------------------------------------------------------------
# The reward of push and hand-insert: an object to the goal, caged with the same parameters
# ---------------------------------------------------------------------------------------------

# How `object_to_goal_reward` combines the caging term og and the in-place term ip (metaworld's
# `compute_reward` of each task): push's reward = 2 og, then, with the object at the tcp and the
# gripper open, reward += 1 + reward + 5 ip; hand-insert's reward = hamacher(og, ip), then
# reward += 1 + 7 ip.
COMBINE_PUSH, COMBINE_INSERT = "push", "insert"
OBJECT_TO_GOAL_RADIUS = 0.05  # `TARGET_RADIUS`: the reward's override to 10 and the success test


@functools.cache
def object_to_goal_reward(combine: str):
  """The reward kernel of push (`COMBINE_PUSH`) and hand-insert (`COMBINE_INSERT`).

  in_place = long_tail(|obj - goal|, (0, 0.05), margin=|obj_init - goal|); og =
  `_gripper_caging_reward(action, obj, object_reach_radius=0.01, obj_radius=0.015,
  pad_success_thresh=0.05, xz_thresh=0.005, high_density=True)`; the two combine as
  `COMBINE_PUSH`/`COMBINE_INSERT` say; reward = 10 once |obj - goal| < 0.05, success is
  |obj - goal| <= 0.05. The object is read from the clipped observation, the goal from
  `_target_pos`. Parameters as `MetaWorldTask.launch_reward` passes them.
  """
  if combine not in (COMBINE_PUSH, COMBINE_INSERT):
    raise ValueError(f"unknown combine {combine!r}")

  @wp.kernel(module="unique", enable_backward=False)
  def reward_kernel(
    # Model:
    tcp_sites: wp.vec2i,
    pad_bodies: wp.vec2i,
    init_tcp: wp.vec3,
    # Data in:
    xpos_in: wp.array2d[wp.vec3],
    site_xpos_in: wp.array2d[wp.vec3],
    action_in: wp.array2d[float],
    obs_in: wp.array2d[float],
    goal_in: wp.array[wp.vec3],
    obj_init_in: wp.array[wp.vec3],
    # Data out:
    reward_out: wp.array[float],
    success_out: wp.array[float],
  ):
    worldid = wp.tid()
    obj = wp.vec3(obs_in[worldid, 4], obs_in[worldid, 5], obs_in[worldid, 6])
    tcp_opened = obs_in[worldid, 3]
    tcp = tcp_center(tcp_sites, worldid, site_xpos_in)
    target = goal_in[worldid]
    obj_init = obj_init_in[worldid]
    tcp_to_obj = wp.length(obj - tcp)
    target_to_obj = wp.length(obj - target)
    target_to_obj_init = wp.length(obj_init - target)
    in_place = long_tail(target_to_obj, 0.0, wp.static(OBJECT_TO_GOAL_RADIUS), target_to_obj_init)
    object_grasped = gripper_caging_reward(
      action_in[worldid, 3],
      obj,
      obj_init,
      init_tcp,
      tcp,
      xpos_in[worldid, pad_bodies[0]],
      xpos_in[worldid, pad_bodies[1]],
      0.015,
      0.05,
      0.01,
      0.005,
      1.0,
      True,
      False,
    )
    near = tcp_to_obj < 0.02 and tcp_opened > 0.0
    reward = float(0.0)  # noqa: UP018 - assigned in the variant's branch
    if wp.static(combine == COMBINE_PUSH):
      reward = 2.0 * object_grasped
      if near:
        reward += 1.0 + reward + 5.0 * in_place
    else:
      reward = hamacher_product(object_grasped, in_place)
      if near:
        reward += 1.0 + 7.0 * in_place
    if target_to_obj < wp.static(OBJECT_TO_GOAL_RADIUS):
      reward = 10.0
    reward_out[worldid] = reward
    success = float(0.0)
    if target_to_obj <= wp.static(OBJECT_TO_GOAL_RADIUS):
      success = 1.0
    success_out[worldid] = success

  return reward_kernel
