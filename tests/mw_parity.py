"""Parity harness: a bitterwarp MetaWorld task against metaworld's own env on the same states.

The reference is metaworld 3.1.1's env code on the project's MuJoCo (`metaworld_ref.make_env`,
with the `eq_data` shim), so both sides run the same physics. A state is everything the next
observation and reward depend on: qpos, qvel, the solver's warm start, ctrl, mocap, the frame the
observation stacks (`_prev_obs`) and the episode's reset quantities (goal, the object's initial
position, `init_tcp`). Every MetaWorld task test calls these helpers, so each task is held to
the same rules (mirroring tests/parity.py):
- observation groups and reward on the same state: <= 1e-4 of scale (the group's, the reward's
  largest |value| over the states); the success flag agrees on every state;
- one step from the same state with the same action: <= 1e-4 of scale on states without a
  robot contact (the resting object-table contact is always there); states where the gripper
  or arm touches something are reported and bounded;
- rollouts of metaworld's scripted policy and of a random policy: mean return and success rate
  agree (bootstrap CI of the difference at alpha = 0.01);
- resets: the settled hand state is metaworld's, object and goal layouts follow the same
  distribution, and a world's reset state equals metaworld's reset from the same random vector.

Set BITTERWARP_PARITY_OUT=<dir> to write the measured errors as JSON (parity.write_report).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable

import mujoco
import numpy as np
import torch

import parity
from bitterwarp.kernels.world import World
from bitterwarp.tasks import metaworld_ref

TOL = 1e-4
TIE = 1e-4  # quaternion branch ties (`align_quat_signs`)


@dataclasses.dataclass
class RefState:
  """One reference state (see the module docstring)."""

  data: mujoco.MjData
  prev_frame: np.ndarray  # (18,) the frame the observation at this state stacks
  episode: dict  # reference attributes that hold the episode's reset quantities
  extra: dict = dataclasses.field(default_factory=dict)  # the task's own (`Layout.ref_episode`)


EPISODE_ATTRS = ("_target_pos", "obj_init_pos", "init_tcp")


@dataclasses.dataclass(frozen=True)
class Layout:
  """Where a task keeps what the harness touches; the defaults are the puck tasks' (reach, push).

  Attributes:
    obj_qpos: first qpos entry of the main object's free joint (displaced off the path).
    obj_dof: its first dof (the one-step classes read its speed and acceleration).
    placed_qpos: the qpos entries `reset_model` sets after `_reset_hand`.
    ref_episode: env -> dict, the task's episode quantities beyond EPISODE_ATTRS (e.g. a model
      field that reset_model moves); captured with each state.
    ref_set_episode: (env, dict) -> None, puts them back into the reference.
    world_episode: (task, host, i, dict) -> None, writes them into world i's saved state
      (`host`: `World.save()` arrays as numpy, by name).
  """

  obj_qpos: int = 9
  obj_dof: int = 9
  placed_qpos: tuple[int, ...] = (9, 10, 11)
  ref_episode: Callable | None = None
  ref_set_episode: Callable | None = None
  world_episode: Callable | None = None


DEFAULT_LAYOUT = Layout()


def ref_capture(env, obs: np.ndarray, layout: Layout = DEFAULT_LAYOUT) -> RefState:
  """The env's current state; `obs` is the observation the env returned at it."""
  ep = {k: copy.deepcopy(getattr(env, k)) for k in EPISODE_ATTRS}
  extra = copy.deepcopy(layout.ref_episode(env)) if layout.ref_episode else {}
  return RefState(parity.snapshot(env.model, env.data), np.array(obs[18:36], dtype=np.float64), ep, extra)


def ref_load(env, s: RefState, layout: Layout = DEFAULT_LAYOUT) -> None:
  """Puts a state into the reference env and runs mj_forward, as the env leaves a step."""
  d = env.data
  for k in ("qpos", "qvel", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat"):
    getattr(d, k)[:] = getattr(s.data, k)
  d.time = s.data.time
  for k, v in s.episode.items():
    setattr(env, k, copy.deepcopy(v))
  if layout.ref_set_episode:
    layout.ref_set_episode(env, copy.deepcopy(s.extra))
  env._prev_obs = s.prev_frame.copy()
  env.curr_path_length = 0
  mujoco.mj_forward(env.model, d)


def ref_obs(env) -> np.ndarray:
  """The observation `step` would return at the loaded state (clipped); sets `_prev_obs`."""
  space = env.sawyer_observation_space
  return np.clip(env._get_obs(), space.low, space.high)


def world_load(world: World, states: list[RefState], layout: Layout = DEFAULT_LAYOUT) -> None:
  """Sets world i to reference state i (physics, mocap, task buffers) and recomputes obs."""
  task = world.task
  st = world.save()
  host = {k: a.numpy().copy() for k, a in st.arrays.items()}
  for i, s in enumerate(states):
    for k in ("qpos", "qvel", "ctrl", "qacc_warmstart"):
      host[k][i] = getattr(s.data, k)
    host["time"][i] = s.data.time
    host["mocap_pos"][i] = s.data.mocap_pos
    host["mocap_quat"][i] = s.data.mocap_quat
    host["steps"][i] = 0
    host["mw_prev_frame"][i] = s.prev_frame
    host["mw_goal"][i] = s.episode["_target_pos"]
    host["mw_obj_init"][i] = s.episode["obj_init_pos"]
    if layout.world_episode:
      layout.world_episode(task, host, i, s.extra)
  import warp as wp

  with wp.ScopedDevice(world.device):
    loaded = type(st)({k: wp.array(v, dtype=st.arrays[k].dtype) for k, v in host.items()})
  world.restore(loaded, np.arange(world.nworld))
  # init_tcp is a task constant; a state from another episode of the same task has the same one.
  for s in states:
    np.testing.assert_allclose(s.episode["init_tcp"], task.init_tcp, rtol=0, atol=1e-12)


def collect_states(
  env, pol, n: int, seed: int, every: int = 23, displace: float = 0.3, layout: Layout = DEFAULT_LAYOUT
) -> list[RefState]:
  """n reference states, on and off the scripted path.

  Episodes cycle through: the scripted policy (it reaches the object, closes the gripper on it
  and succeeds), uniform random actions, the scripted policy with N(0, 0.3) action noise, and
  random again. With probability `displace` a captured state (not a reset one) first has its
  object moved by up to 5 cm, lifted by up to 2 cm and its velocity kicked.
  """
  rng = np.random.default_rng(seed)
  states: list[RefState] = []
  episode = 0
  while len(states) < n:
    obs, _ = env.reset()
    mode = episode % 4
    states.append(ref_capture(env, obs, layout))
    for t in range(1, env.max_path_length):
      if mode in (0, 2):
        a = metaworld_ref.scripted_action(pol, obs) + (rng.normal(0.0, 0.3, 4) if mode == 2 else 0.0)
      else:
        a = rng.uniform(-1.0, 1.0, 4)
      obs, _, _, _, _ = env.step(a)
      if t % every == 0 and len(states) < n:
        if rng.random() < displace:
          _displace_object(env, rng, layout)
          obs = ref_obs(env)  # stacks the frame before the displacement, as the next step would
        states.append(ref_capture(env, obs, layout))
    episode += 1
  return states


def _displace_object(env, rng, layout: Layout = DEFAULT_LAYOUT) -> None:
  """Off the path: the main object's free joint moved in xy and lifted, its velocity kicked."""
  d = env.data
  q, v = layout.obj_qpos, layout.obj_dof
  d.qpos[q : q + 2] += rng.uniform(-0.05, 0.05, 2)
  d.qpos[q + 2] += rng.uniform(0.0, 0.02)
  d.qvel[v : v + 6] = rng.normal(0.0, 0.2, 6)
  mujoco.mj_forward(env.model, d)


def _errors(spec, ref: np.ndarray, got: np.ndarray) -> dict[str, np.ndarray]:
  return parity.group_errors(spec, ref, got)


def check_same_state(
  task, env, states: list[RefState], seed: int = 0, layout: Layout = DEFAULT_LAYOUT
) -> dict:
  """Observation, reward and success on the same states with the same actions.

  Object quaternions whose sign the reference sets by rounding (a branch tie, `align_quat_signs`)
  are compared up to sign; their number is reported.
  """
  n = len(states)
  rng = np.random.default_rng(seed)
  actions = rng.uniform(-1.0, 1.0, size=(n, 4))
  actions[::3, 3] = rng.uniform(-1.5, 1.5, size=actions[::3].shape[0])  # the raw grip enters the reward
  ref_o, ref_r, ref_s = [], [], []
  for s, a in zip(states, actions, strict=True):
    ref_load(env, s, layout)
    o = ref_obs(env)
    r, info = env.evaluate_state(o, a)
    ref_o.append(o)
    ref_r.append(float(r))
    ref_s.append(float(info["success"]))
  ref_o, ref_r, ref_s = np.stack(ref_o), np.array(ref_r), np.array(ref_s)
  world = World(task, n, device="cpu", seed=0)
  world_load(world, states, layout)
  world.torch.actions.copy_(torch.as_tensor(actions, dtype=torch.float32))
  task.reward(world)
  got_o = world.torch.obs.numpy().astype(np.float64)
  got_r = world.torch.reward.numpy().astype(np.float64)
  got_s = world.torch.success.numpy().astype(np.float64)
  got_tie = align_quat_signs(ref_o, got_o, tie=TIE)  # a sign set by rounding at a branch tie
  errs = _errors(task.spec, ref_o, got_tie)
  rew_err = np.abs(got_r - ref_r) / max(np.abs(ref_r).max(), 1e-6)
  report = {
    "states": n,
    "success_states": int(ref_s.sum()),
    "quat_sign_ties": int((got_tie != got_o).any(axis=1).sum()),
    "obs": {k: float(v.max()) for k, v in errs.items()},
    "reward_max": float(rew_err.max()),
  }
  for k, v in errs.items():
    assert v.max() <= TOL, f"{task.spec.name} same-state {k}: err {v.max():.2e} (state {int(v.argmax())})"
  assert rew_err.max() <= TOL, f"{task.spec.name} same-state reward err {rew_err.max():.2e}"
  assert (got_s == ref_s).all(), f"{task.spec.name}: success differs on {np.flatnonzero(got_s != ref_s)}"
  return report


def robot_contact(model: mujoco.MjModel, data: mujoco.MjData) -> bool:
  """Any contact involving a body of the robot (the arm's base `right_l0` and below)."""
  robot = _robot_bodies(model)
  for i in range(data.ncon):
    c = data.contact[i]
    if model.geom_bodyid[c.geom1] in robot or model.geom_bodyid[c.geom2] in robot:
      return True
  return False


def _robot_bodies(model: mujoco.MjModel) -> set[int]:
  base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "right_l0")
  out = set()
  for b in range(model.nbody):
    p = b
    while p > 0:
      if p == base:
        out.add(b)
        break
      p = model.body_parentid[p]
  return out


def check_one_step(
  task,
  env,
  states: list[RefState],
  seed: int = 1,
  bound: float = 0.1,
  layout: Layout = DEFAULT_LAYOUT,
  resting_exact: bool = True,
) -> dict:
  """One step from the same states with the same actions on both sides.

  Classes of states (from the reference's contacts before and after the step):
  - contact-free: no contact at all (object in the air, nothing touching);
  - resting: no robot contact, and the object rests on the table in equilibrium: |qvel| < 1e-2
    and linear |qacc| < 0.1 m/s^2 (1% of g; a puck just placed above its resting height, as
    reach's reset leaves it, accelerates at 0.45 m/s^2 and lands: a contact transient);
  - contact: the rest (the robot touches something, or the object slides, lands or tips).
  `resting_exact=False` holds resting states to the contact class's bounds instead (still
  reported as resting): for a task whose resting contact set mujoco_warp does not reproduce (hammer:
  its multiccd drops one head cylinder's table contacts, 2-5e-5 m deep, from substep to substep).
  Contact-free and resting states agree to <= 1e-4 of scale; contact states are reported
  (errors of obs, reward, next qpos/qvel) and bounded: median <= 1e-3, worst <= `bound`,
  the observation's bound taken with the object quaternions' signs aligned (`align_quat_signs`;
  the raw errors and the number of flips are reported).

  Rewards have ill-conditioned spots (push's caging margin |pad_to_objinit - 0.05| shrinks to 0
  as a pad nears 5 cm from the object's start, so a 1e-7 m difference moves the reward by 1e-3).
  So the world's reward is also checked against metaworld's reward evaluated on the world's own
  next state (<= 1e-4 everywhere: the reward kernel is exact on any trajectory), and an exact-class
  state whose reference reward moves by more than the tolerance between the two next states
  (which agree to <= 1e-4) is counted as ill-conditioned and reported, not failed.
  """
  n = len(states)
  rng = np.random.default_rng(seed)
  actions = rng.uniform(-1.0, 1.0, size=(n, 4))
  ref_o, ref_r, ref_s, touch, ncon, qpos_ref, qvel_ref, obj_acc = [], [], [], [], [], [], [], []
  for s, a in zip(states, actions, strict=True):
    ref_load(env, s, layout)
    before, ncon0 = robot_contact(env.model, env.data), env.data.ncon
    obj_acc.append(np.abs(env.data.qacc[layout.obj_dof : layout.obj_dof + 3]).max())
    ref_obs(env)  # sets _prev_obs to the loaded state's frame, as the step that led here did
    o, r, _, _, info = env.step(a)
    touch.append(before or robot_contact(env.model, env.data))
    ncon.append(ncon0 + env.data.ncon)
    ref_o.append(o)
    ref_r.append(float(r))
    ref_s.append(float(info["success"]))
    qpos_ref.append(env.data.qpos.copy())
    qvel_ref.append(env.data.qvel.copy())
  ref_o, ref_r, ref_s = np.stack(ref_o), np.array(ref_r), np.array(ref_s)
  touch, ncon = np.array(touch), np.array(ncon)
  obj_speed = np.array([np.abs(s.data.qvel[layout.obj_dof : layout.obj_dof + 6]).max() for s in states])
  world = World(task, n, device="cpu", seed=0)
  world_load(world, states, layout)
  world.step(torch.as_tensor(actions, dtype=torch.float32))
  got_o = world.torch.obs.numpy().astype(np.float64)
  got_r = world.torch.reward.numpy().astype(np.float64)
  got_s = world.torch.success.numpy().astype(np.float64)
  got_tie = align_quat_signs(ref_o, got_o, tie=TIE)  # a sign set by rounding at a branch tie
  errs = _errors(task.spec, ref_o, got_tie)
  obs_err = np.max(np.stack(list(errs.values())), axis=0)
  got_aligned = align_quat_signs(ref_o, got_o)
  obs_err_aligned = np.max(np.stack(list(_errors(task.spec, ref_o, got_aligned).values())), axis=0)
  rew_scale = max(np.abs(ref_r).max(), 1e-6)
  rew_err = np.abs(got_r - ref_r) / rew_scale
  # metaworld's reward on the world's next state (its physics, the same episode quantities).
  at_world = np.array(
    [
      _ref_reward_at(env, world, i, s, a, layout)
      for i, (s, a) in enumerate(zip(states, actions, strict=True))
    ]
  )
  kernel_err = np.abs(got_r - at_world[:, 0]) / rew_scale
  assert kernel_err.max() <= TOL, (
    f"{task.spec.name}: reward kernel off metaworld's on the same state by {kernel_err.max():.2e}"
  )
  assert (got_s == at_world[:, 1]).all(), (
    f"{task.spec.name}: success kernel off metaworld's on the same state"
  )
  ill = np.abs(at_world[:, 0] - ref_r) / rew_scale > TOL
  free = ncon == 0
  resting = ~free & ~touch & (obj_speed < 1e-2) & (np.array(obj_acc) < 0.1)
  exact = free | resting if resting_exact else free
  contact = ~exact
  qpos_ref, qvel_ref = np.stack(qpos_ref), np.stack(qvel_ref)
  qp = np.abs(world.d.qpos.numpy() - qpos_ref).max(axis=1) / np.abs(qpos_ref).max()
  qv = np.abs(world.d.qvel.numpy() - qvel_ref).max(axis=1) / np.abs(qvel_ref).max()
  report = {
    "states": n,
    "contact_free": int(free.sum()),
    "resting": int(resting.sum()),
    "contact": int(contact.sum()),
    "robot_contact": int(touch.sum()),
    "obs_free_max": float(obs_err[free].max()) if free.any() else None,
    "obs_resting_max": float(obs_err[resting].max()) if resting.any() else None,
    "reward_exact_max": float(rew_err[exact & ~ill].max()) if (exact & ~ill).any() else None,
    "reward_ill_conditioned": int((exact & ill).sum()),
    "reward_ill_conditioned_max": float(rew_err[exact & ill].max()) if (exact & ill).any() else None,
    "reward_kernel_max": float(kernel_err.max()),
    "obs_contact": parity._dist(obs_err[contact]) if contact.any() else None,
    "obs_contact_sign_aligned": parity._dist(obs_err_aligned[contact]) if contact.any() else None,
    "quat_sign_flips": int((got_aligned != got_o).any(axis=1).sum()),
    "quat_sign_ties": int((got_tie != got_o).any(axis=1).sum()),
    "reward_contact": parity._dist(rew_err[contact]) if contact.any() else None,
    "qpos_contact": parity._dist(qp[contact]) if contact.any() else None,
    "qvel_contact": parity._dist(qv[contact]) if contact.any() else None,
    "success_agree": float((got_s == ref_s).mean()),
  }
  if not resting_exact:
    report["resting_exact"] = False
  assert free.any() and resting.any() and contact.any(), report
  for k, v in errs.items():
    assert v[exact].max() <= TOL, f"{task.spec.name} one-step {k}: err {v[exact].max():.2e} off contact"
  well = exact & ~ill
  assert rew_err[well].max() <= TOL, f"{task.spec.name} one-step reward err {rew_err[well].max():.2e}"
  assert (got_s[well] == ref_s[well]).all(), report
  for x in (obs_err_aligned, qp):
    assert np.median(x[contact]) <= 1e-3 and x[contact].max() <= bound, report
  return report


# The object quaternions of the observation: two objects, current frame and the stacked one.
QUAT_SLOTS = (slice(7, 11), slice(14, 18), slice(25, 29), slice(32, 36))


def align_quat_signs(ref: np.ndarray, got: np.ndarray, tie: float | None = None) -> np.ndarray:
  """`got` with each object quaternion negated where -q is nearer the reference's q.

  q and -q are one rotation. scipy's `from_matrix` (and the task's kernel) picks the sign by its
  branch, the largest of the matrix diagonal and the trace, which for a unit quaternion is the
  largest of x^2, y^2, z^2, w^2. Where the two largest are equal (an object tipped by 90 degrees
  about one axis: a stick fallen on its side) the branch, and so the sign, is set by rounding,
  float64 on metaworld's side and float32 here. With `tie`, only quaternions whose two largest
  |components| in the reference differ by less than `tie` may flip.
  """
  out = got.copy()
  for sl in QUAT_SLOTS:
    flip = np.abs(got[:, sl] + ref[:, sl]).sum(axis=1) < np.abs(got[:, sl] - ref[:, sl]).sum(axis=1)
    if tie is not None:
      top = np.sort(np.abs(ref[:, sl]), axis=1)
      flip &= top[:, -1] - top[:, -2] < tie
    out[flip, sl] *= -1.0
  return out


def _ref_reward_at(
  env, world: World, i: int, s: RefState, action: np.ndarray, layout: Layout = DEFAULT_LAYOUT
) -> tuple[float, float]:
  """metaworld's reward and success on world i's current state (after a step)."""
  d = mujoco.MjData(env.model)  # what ref_load reads: world i's state at the saved state's time
  d.time = s.data.time
  for k in ("qpos", "qvel", "ctrl", "qacc_warmstart"):
    getattr(d, k)[:] = getattr(world.d, k).numpy()[i]
  d.mocap_pos[:] = world.d.mocap_pos.numpy()[i]
  d.mocap_quat[:] = world.d.mocap_quat.numpy()[i]
  prev = world.task.buffers(world).prev_frame.numpy()[i].astype(np.float64)
  ref_load(env, RefState(d, prev, s.episode, s.extra), layout)
  r, info = env.evaluate_state(ref_obs(env), action)
  return float(r), float(info["success"])


# ---------------------------------------------------------------------------------------------
# Rollouts
# ---------------------------------------------------------------------------------------------


def ref_rollouts(
  env, pol, episodes: int, seed: int, rand_vecs: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
  """Returns and ever-success of reference episodes (scripted policy, or uniform if pol is None).

  With `rand_vecs` (episodes, nrand), episode i starts from layout `rand_vecs[i]` (frozen).
  """
  rng = np.random.default_rng(seed)
  rets, succ = [], []
  frozen = env._freeze_rand_vec
  for i in range(episodes):
    if rand_vecs is not None:
      env._freeze_rand_vec, env._last_rand_vec = True, np.array(rand_vecs[i], dtype=np.float64)
    obs, _ = env.reset()
    env._freeze_rand_vec = frozen
    ret, ok = 0.0, False
    for _ in range(env.max_path_length):
      a = metaworld_ref.scripted_action(pol, obs) if pol is not None else rng.uniform(-1.0, 1.0, 4)
      obs, r, _, trunc, info = env.step(a)
      ret += float(r)
      ok |= bool(info["success"])
      if trunc:
        break
    rets.append(ret)
    succ.append(float(ok))
  return np.array(rets), np.array(succ)


def world_rollouts(
  task, pol, episodes: int, seed: int, layouts_out: list | None = None
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
  """One episode per world: the first `episodes` worlds scripted, the next `episodes` uniform.

  Both policies share one world, so the CPU pays one 500-step loop. Returns, per policy:
  returns, ever-success (metaworld's evaluation counts an episode that succeeded at any step)
  and lengths. `layouts_out`, if given, receives the worlds' random vectors (n, nrand).
  """
  n = 2 * episodes
  world = World(task, n, device="cpu", seed=seed)
  if layouts_out is not None:
    layouts_out.append(task.buffers(world).rand_vec.numpy().astype(np.float64))
  ret, succ = np.zeros(n), np.zeros(n)
  length = np.zeros(n, dtype=int)
  finished = np.zeros(n, dtype=bool)
  while not finished.all():
    a = world.random_actions().numpy().copy()
    obs = world.torch.obs.numpy().astype(np.float64)
    a[:episodes] = np.stack([metaworld_ref.scripted_action(pol, o) for o in obs[:episodes]])
    world.torch.actions.copy_(torch.as_tensor(a, dtype=torch.float32))
    world.step()
    live = ~finished
    ret[live] += world.torch.reward.numpy()[live]
    succ[live] = np.maximum(succ[live], world.torch.success.numpy()[live])
    length[live] += 1
    assert not (world.torch.terminated.numpy() & live).any(), "MetaWorld episodes never terminate"
    finished |= world.torch.done.numpy() & live
  assert world.torch.truncated.numpy().all()
  half = slice(0, episodes), slice(episodes, n)
  return {k: (ret[h], succ[h], length[h]) for k, h in zip(("scripted", "random"), half, strict=True)}


def check_rollouts(task, pol, episodes: int, ref: dict, seed: int = 5) -> dict:
  """Scripted and random policy: mean return and success rate agree (bootstrap CI, alpha 0.01).

  `episodes` World episodes per policy against the recorded metaworld episodes `ref`
  (`rollout_refs.load`). A paired recording (`ref["paired"]`) started its episode i from world i's
  layout, the CI is then a paired bootstrap of the per-episode differences, for tasks whose return
  depends on the layout more than on the physics (hammer: the scripted return runs from about 2100
  to 3500 with the hammer's x); the layout distribution itself is `check_reset_distribution`'s.
  """
  paired = ref["paired"]
  layouts = [] if paired else None
  world = world_rollouts(task, pol, episodes, seed, layouts)
  if paired:
    assert episodes == ref["episodes"] and seed == ref["world_seed"], (episodes, seed, ref["note"])
    recorded = np.concatenate([ref["scripted"]["rand_vecs"], ref["random"]["rand_vecs"]])
    np.testing.assert_array_equal(
      layouts[0], recorded, err_msg=f"the World's layouts are not the recorded ones; {ref['note']}"
    )
  report = {}
  for k in ("scripted", "random"):
    rw, sw, lw = world[k]
    rd, sd = ref[k]["returns"], ref[k]["success"]
    assert (lw == task.spec.episode_len).all()
    rep = {
      "episodes_world": episodes,
      "episodes_ref": int(rd.size),
      "return_world": float(rw.mean()),
      "return_ref": float(rd.mean()),
      "success_world": float(sw.mean()),
      "success_ref": float(sd.mean()),
    }
    ci = parity.paired_diff_ci if paired else parity.bootstrap_diff_ci
    lo, hi = ci(rw, rd)
    rep["return_ci99"] = [lo, hi]
    if paired:
      rep["paired"] = True
    assert lo <= 0.0 <= hi, (k, rep, ref["note"])
    if sw.std() + sd.std() > 0:
      lo, hi = ci(sw, sd)
      rep["success_ci99"] = [lo, hi]
      assert lo <= 0.0 <= hi, (k, rep, ref["note"])
    else:
      assert sw.mean() == sd.mean(), (k, rep, ref["note"])
    report[k] = rep
  return report


# ---------------------------------------------------------------------------------------------
# Resets
# ---------------------------------------------------------------------------------------------


def check_reset_state(task, env, nworld: int = 12, seed: int = 9, layout: Layout = DEFAULT_LAYOUT) -> dict:
  """A world's reset equals metaworld's `reset` from the same random vector.

  metaworld's reset with `_freeze_rand_vec` takes the world's vector as its draw, so qpos, qvel,
  the goal, `obj_init_pos` and the unclipped reset observation (frame twice) must match, and so
  must the task's own episode quantities (`layout.world_episode` writing the reference's into the
  world's saved state changes nothing).
  """
  world = World(task, nworld, device="cpu", seed=seed)
  b = task.buffers(world)
  rv = b.rand_vec.numpy().astype(np.float64)
  saved = {k: a.numpy() for k, a in world.save().arrays.items()}
  frozen = env._freeze_rand_vec
  env._freeze_rand_vec = True
  errs = {"qpos": 0.0, "qvel": 0.0, "obs": 0.0, "goal": 0.0, "obj_init": 0.0, "episode": 0.0}
  try:
    for i in range(nworld):
      if task.REJECT_DIST > 0 and abs(np.linalg.norm(rv[i, 0:2] - rv[i, 3:5]) - task.REJECT_DIST) < 1e-5:
        continue  # float32 vs float64 could disagree on the rejection test (and loop forever)
      env._last_rand_vec = rv[i]
      obs, _ = env.reset()
      errs["qpos"] = max(errs["qpos"], float(np.abs(world.d.qpos.numpy()[i] - env.data.qpos).max()))
      errs["qvel"] = max(errs["qvel"], float(np.abs(world.d.qvel.numpy()[i] - env.data.qvel).max()))
      errs["obs"] = max(errs["obs"], float(np.abs(world.torch.obs.numpy()[i] - obs).max()))
      errs["goal"] = max(errs["goal"], float(np.abs(b.goal.numpy()[i] - env._target_pos).max()))
      errs["obj_init"] = max(errs["obj_init"], float(np.abs(b.obj_init.numpy()[i] - env.obj_init_pos).max()))
      np.testing.assert_allclose(world.d.mocap_pos.numpy()[i], env.data.mocap_pos, atol=1e-6)
      if layout.world_episode:
        host = {k: v.copy() for k, v in saved.items()}
        layout.world_episode(task, host, i, layout.ref_episode(env))
        for k, v in host.items():
          errs["episode"] = max(errs["episode"], float(np.abs(v[i] - saved[k][i]).max(initial=0.0)))
  finally:
    env._freeze_rand_vec = frozen
  # float32 storage of float64 values: 1e-6 absolute on quantities of order 1.
  for k, v in errs.items():
    assert v <= 2e-6, f"{task.spec.name} reset {k}: max err {v:.2e}"
  return errs


def check_reset_distribution(task, env, n: int, seed: int = 11, support_tol: float = 0.05) -> dict:
  """Object and goal layouts of n world resets and n metaworld resets: same distribution.

  Each coordinate of the initial object position and of the goal: two-sample KS test at
  p >= 1e-3, and the same support (min/max within `support_tol` of the range; a rejection loop
  that thins a coordinate's density near an edge needs more); constant coordinates equal.
  """
  from scipy import stats

  world = World(task, n, device="cpu", seed=seed)
  b = task.buffers(world)
  wo, wg = b.obj_init.numpy().astype(np.float64), b.goal.numpy().astype(np.float64)
  ro, rg = [], []
  for _ in range(n):
    env.reset()
    ro.append(np.array(env.obj_init_pos, dtype=np.float64))
    rg.append(np.array(env._target_pos, dtype=np.float64))
  ro, rg = np.stack(ro), np.stack(rg)
  worst_p = 1.0
  for name, a, r in (("obj_init", wo, ro), ("goal", wg, rg)):
    for k in range(3):
      span = r[:, k].max() - r[:, k].min()
      if span < 1e-9:
        np.testing.assert_allclose(a[:, k], r[0, k], atol=1e-6, err_msg=f"{name}[{k}]")
        continue
      p = stats.ks_2samp(a[:, k], r[:, k]).pvalue
      worst_p = min(worst_p, float(p))
      assert p >= 1e-3, f"{task.spec.name} {name}[{k}]: KS p = {p:.1e}"
      assert abs(a[:, k].min() - r[:, k].min()) <= support_tol * span, f"{name}[{k}] min"
      assert abs(a[:, k].max() - r[:, k].max()) <= support_tol * span, f"{name}[{k}] max"
  # metaworld's rejection: no layout has object and goal closer than the task's distance in xy.
  if task.REJECT_DIST > 0:
    rv = b.rand_vec.numpy()
    assert (np.linalg.norm(rv[:, 0:2] - rv[:, 3:5], axis=1) >= task.REJECT_DIST - 1e-6).all()
  return {"resets": n, "min_ks_p": worst_p}


def check_constants(task, env) -> None:
  """The task's class constants are the ones metaworld's env was built with."""
  np.testing.assert_array_equal(task.HAND_INIT_POS, env.hand_init_pos)
  np.testing.assert_array_equal(task.mocap_range, [env.mocap_low, env.mocap_high])
  np.testing.assert_array_equal(np.r_[task.RAND_LOW], env._random_reset_space.low)
  np.testing.assert_array_equal(np.r_[task.RAND_HIGH], env._random_reset_space.high)
  space = env.sawyer_observation_space
  np.testing.assert_array_equal(task.obs_low, space.low)
  np.testing.assert_array_equal(task.obs_high, space.high)
  assert env.frame_skip == task.spec.n_substeps and env.max_path_length == task.spec.episode_len
  assert env.action_scale == 1.0 / 100.0 and not env._partially_observable


def check_settled_hand(task, env, layout: Layout = DEFAULT_LAYOUT) -> dict:
  """The settled `_reset_hand` state computed at task build is metaworld's, to the last bit."""
  env.reset()
  s = task.settled
  obj = list(layout.placed_qpos)  # the objects' positions, placed after the hand settles
  q_ref, q = env.data.qpos.copy(), s.qpos.copy()
  q_ref[obj] = q[obj] = 0.0
  np.testing.assert_array_equal(q, q_ref)
  np.testing.assert_array_equal(s.qvel[:9], env.data.qvel[:9])
  np.testing.assert_array_equal(s.qacc_warmstart, env.data.qacc_warmstart)
  np.testing.assert_array_equal(task.init_tcp, env.init_tcp)
  return {"hand_pos": env.data.body("hand").xpos.tolist()}
